//! Discriminators (docs/design/forkgan.md §2). md4all preset: the port's `ms3` — N PatchGAN
//! (`NLayerDiscriminator`, 3 layers, no norm) copies judging an average-pooled pyramid, the full
//! resolution going to the last-named copy `layer{N-1}` — and the port's domain classifier on
//! latents. official preset: TF's crossing multi-scale discriminator and TF's
//! `domain_agnostic_classifier`.
use crate::config::{ClassifierForm, DiscArch, ForkGanConfig, Norm, WeightInit};
use crate::layers::{self, Conv, InstanceNorm, Padding, INIT_STD};
use tch::nn::{self, Init, Module};
use tch::Tensor;

const INIT: Init = Init::Randn { mean: 0.0, stdev: INIT_STD };

/// LeakyReLU with slope 0.2 (tch's `leaky_relu` is fixed at 0.01).
pub fn lrelu(x: &Tensor) -> Tensor {
    x.maximum(&(x * 0.2))
}

#[allow(clippy::too_many_arguments)]
fn conv(
    p: nn::Path,
    c_in: i64,
    c_out: i64,
    k: i64,
    stride: i64,
    padding: i64,
    bias: bool,
    init: WeightInit,
) -> nn::Conv2D {
    let c = nn::conv2d(
        p,
        c_in,
        c_out,
        k,
        nn::ConvConfig {
            stride,
            padding,
            bias,
            ws_init: INIT,
            bs_init: Init::Const(0.0),
            ..Default::default()
        },
    );
    layers::reinit(&c.ws, init);
    c
}

/// CycleGAN's `NLayerDiscriminator` (n_layers 3, norm none): Sequential indices 0, 2, 5, 8, 11
/// are its convs; the first and last have a bias. The port's `MultiscaleDiscriminator` stores
/// each scale's Sequential itself as `layer{i}`, so the convs sit right under `p`
/// (`netD_A.layer0.0.weight`), as in its state dict.
#[derive(Debug)]
pub struct PatchGan {
    convs: Vec<nn::Conv2D>,
}

impl PatchGan {
    pub fn new(p: &nn::Path, ndf: i64, init: WeightInit) -> Self {
        Self {
            convs: vec![
                conv(p / 0, 3, ndf, 4, 2, 1, true, init),
                conv(p / 2, ndf, 2 * ndf, 4, 2, 1, false, init),
                conv(p / 5, 2 * ndf, 4 * ndf, 4, 2, 1, false, init),
                conv(p / 8, 4 * ndf, 8 * ndf, 4, 1, 1, false, init),
                conv(p / 11, 8 * ndf, 1, 4, 1, 1, true, init),
            ],
        }
    }
}

impl Module for PatchGan {
    /// Shapes: [B, 3, H, W] -> [B, 1, H/8 − 2, W/8 − 2].
    fn forward(&self, x: &Tensor) -> Tensor {
        let last = self.convs.len() - 1;
        let mut h = x.shallow_clone();
        for (i, c) in self.convs.iter().enumerate() {
            h = c.forward(&h);
            if i < last {
                h = lrelu(&h);
            }
        }
        h
    }
}

/// The multi-scale discriminator: one patch map per scale, full resolution first.
#[derive(Debug)]
pub struct MultiScale {
    scales: Vec<PatchGan>,
}

impl MultiScale {
    pub fn new(p: &nn::Path, ndf: i64, n_scales: i64, init: WeightInit) -> Self {
        Self { scales: (0..n_scales).map(|i| PatchGan::new(&(p / format!("layer{i}")), ndf, init)).collect() }
    }

    /// Shapes: [B, 3, H, W] -> N × [B, 1, h_s, w_s].
    pub fn forward(&self, x: &Tensor) -> Vec<Tensor> {
        let mut out = Vec::with_capacity(self.scales.len());
        let mut input = x.shallow_clone();
        for (i, d) in self.scales.iter().rev().enumerate() {
            out.push(d.forward(&input));
            if i + 1 < self.scales.len() {
                input = input.avg_pool2d([3, 3], [2, 2], [1, 1], false, false, None::<i64>);
            }
        }
        out
    }
}

/// One body conv of the crossing discriminator or the TF classifier: conv, optional affine
/// instance norm, LReLU(0.2).
#[derive(Debug)]
pub struct ConvNormAct {
    conv: Conv,
    norm: Option<InstanceNorm>,
}

impl ConvNormAct {
    fn forward(&self, x: &Tensor) -> Tensor {
        let y = self.conv.forward(x);
        lrelu(&match &self.norm {
            Some(n) => n.forward(&y),
            None => y,
        })
    }
}

/// TF's crossing multi-scale discriminator (`discriminator` with `dis_down` × 4 and
/// `final_conv`, docs/design/forkgan.md §2.3), for N scales: the image resized (bicubic) to
/// H/2ⁱ × W/2ⁱ, i < N. At each of 4 levels of width w·2ˡ (w = ndf/n_d) the streams swap roles:
/// stream i < N − 1 becomes one 4×4 s1 conv of stream i + 1 (the coarser), and stream N − 1
/// becomes N 4×4 s2 convs of stream 0 (the finest); every conv is TF "SAME" padded, has no bias
/// and is followed by IN (affine, `disc_norm`) and LReLU(0.2). Heads: a 4×4 s1 conv to 1 channel
/// per stream.
///
/// Names (no PyTorch reference exists): `h{l}.scale{i}.conv{j}` / `.norm{j}` for TF's
/// `d_h{l}_conv_scale_{i}_first_c` / `_first_bn` (j = 0) and `_c_{j}` / `_bn_{j}`, and
/// `pred.scale{i}` for `d_pred_scale_{i}`.
#[derive(Debug)]
pub struct Crossing {
    /// levels[l][i]: the convs that make stream i at level l.
    levels: Vec<Vec<Vec<ConvNormAct>>>,
    heads: Vec<Conv>,
}

impl Crossing {
    pub fn new(p: &nn::Path, width: i64, n_scales: i64, norm: Norm, init: WeightInit) -> Self {
        let mut c_in = 3;
        let mut levels = Vec::new();
        for l in 0..4 {
            let ch = width << l;
            let streams = (0..n_scales)
                .map(|i| {
                    let at = p / format!("h{l}") / format!("scale{i}");
                    let (n_convs, stride) = if i + 1 < n_scales { (1, 1) } else { (n_scales, 2) };
                    (0..n_convs)
                        .map(|j| ConvNormAct {
                            conv: Conv::new(
                                &(&at / format!("conv{j}")),
                                if j == 0 { c_in } else { ch },
                                ch,
                                4,
                                stride,
                                1,
                                Padding::Same,
                                init,
                            ),
                            norm: (norm == Norm::Instance)
                                .then(|| InstanceNorm::new(&(&at / format!("norm{j}")), ch)),
                        })
                        .collect()
                })
                .collect();
            levels.push(streams);
            c_in = ch;
        }
        let heads = (0..n_scales)
            .map(|i| Conv::new(&(p / "pred" / format!("scale{i}")), c_in, 1, 4, 1, 1, Padding::Same, init))
            .collect();
        Self { levels, heads }
    }

    /// Shapes: [B, 3, H, W] -> N × [B, 1, h_i, w_i], the finest first (H/16 × W/16 and
    /// H/32 × W/32 for N = 2 and sides multiple of 32).
    pub fn forward(&self, x: &Tensor) -> Vec<Tensor> {
        let n = self.heads.len();
        let (h, w) = (x.size()[2], x.size()[3]);
        let mut streams: Vec<Tensor> = (0..n)
            .map(|i| {
                if i == 0 {
                    x.shallow_clone()
                } else {
                    x.upsample_bicubic2d([(h >> i).max(1), (w >> i).max(1)], false, None, None)
                }
            })
            .collect();
        for level in &self.levels {
            let next = level
                .iter()
                .enumerate()
                .map(|(i, convs)| {
                    let mut t =
                        if i + 1 < n { streams[i + 1].shallow_clone() } else { streams[0].shallow_clone() };
                    for c in convs {
                        t = c.forward(&t);
                    }
                    t
                })
                .collect();
            streams = next;
        }
        streams.iter().zip(&self.heads).map(|(s, head)| head.forward(s)).collect()
    }
}

/// An image discriminator of either preset: one patch map per scale, the finest first.
#[derive(Debug)]
pub enum Discriminator {
    PatchGan(MultiScale),
    Crossing(Crossing),
}

impl Discriminator {
    /// One copy, ndf/n_d wide (`disc_arch`, `disc_scales`, `disc_norm`, `init`).
    pub fn new(p: &nn::Path, cfg: &ForkGanConfig) -> Self {
        match cfg.net.disc_arch {
            DiscArch::PatchGan => {
                Self::PatchGan(MultiScale::new(p, cfg.net.disc_width(), cfg.net.disc_scales, cfg.net.init))
            }
            DiscArch::Crossing => Self::Crossing(Crossing::new(
                p,
                cfg.net.disc_width(),
                cfg.net.disc_scales,
                cfg.net.disc_norm,
                cfg.net.init,
            )),
        }
    }

    /// Shapes: [B, 3, H, W] -> N × [B, 1, h_s, w_s].
    pub fn forward(&self, x: &Tensor) -> Vec<Tensor> {
        match self {
            Self::PatchGan(d) => d.forward(x),
            Self::Crossing(d) => d.forward(x),
        }
    }
}

/// The domain classifier on latent codes (docs/design/forkgan.md §2.4), `classifier` = port or tf.
///
/// port (`DomainClassifier`): three 3×3 stride-2 convs (no padding) with non-affine instance
/// norm and LReLU(0.2), a 1×1 conv to one logit, then the mean over channel and height (the
/// port's reduction, kept: one logit per column). Convs have biases.
///
/// tf (`domain_agnostic_classifier`): three 4×4 stride-2 "SAME" convs to 4w, 2w, 2w channels
/// (w = ndf/n_d) with affine IN and LReLU(0.2), a 4×4 s1 conv to 2 logits, the mean over batch
/// and space; no biases. Same Sequential layout: convs `model.{0,3,6,9}`, norms `model.{1,4,7}`.
#[derive(Debug)]
pub enum DomainClassifier {
    Port(Vec<nn::Conv2D>),
    Tf { body: Vec<ConvNormAct>, head: Conv },
}

impl DomainClassifier {
    pub fn new(p: &nn::Path, cfg: &ForkGanConfig) -> Self {
        let m = p / "model";
        let latent = 4 * cfg.net.ngf;
        match cfg.net.classifier {
            ClassifierForm::Port => {
                let (ngf, init) = (cfg.net.ngf, cfg.net.init);
                Self::Port(vec![
                    conv(&m / 0, latent, 4 * ngf, 3, 2, 0, true, init),
                    conv(&m / 3, 4 * ngf, 2 * ngf, 3, 2, 0, true, init),
                    conv(&m / 6, 2 * ngf, 2 * ngf, 3, 2, 0, true, init),
                    conv(&m / 9, 2 * ngf, 1, 1, 1, 0, true, init),
                ])
            }
            ClassifierForm::Tf => {
                let w = cfg.net.disc_width();
                let widths = [(latent, 4 * w), (4 * w, 2 * w), (2 * w, 2 * w)];
                let body = widths
                    .iter()
                    .enumerate()
                    .map(|(i, &(c_in, c_out))| {
                        let i = 3 * i as i64;
                        ConvNormAct {
                            conv: Conv::new(&(&m / i), c_in, c_out, 4, 2, 1, Padding::Same, cfg.net.init),
                            norm: Some(InstanceNorm::new(&(&m / (i + 1)), c_out)),
                        }
                    })
                    .collect();
                let head = Conv::new(&(&m / 9), 2 * w, 2, 4, 1, 1, Padding::Same, cfg.net.init);
                Self::Tf { body, head }
            }
        }
    }
}

impl Module for DomainClassifier {
    /// Shapes: port [B, 4·ngf, h, w] -> [B, w′] logits; tf [B, 4·ngf, h, w] -> [1, 2] logits.
    fn forward(&self, z: &Tensor) -> Tensor {
        match self {
            Self::Port(convs) => {
                let mut h = z.shallow_clone();
                for c in &convs[..3] {
                    let y = c.forward(&h);
                    h = lrelu(&y.instance_norm(
                        None::<Tensor>,
                        None::<Tensor>,
                        None::<Tensor>,
                        None::<Tensor>,
                        true,
                        0.1,
                        1e-5,
                        false,
                    ));
                }
                convs[3].forward(&h).mean_dim([1i64, 2].as_slice(), false, tch::Kind::Float)
            }
            Self::Tf { body, head } => {
                let mut h = z.shallow_clone();
                for b in body {
                    h = b.forward(&h);
                }
                head.forward(&h).mean_dim([0i64, 2, 3].as_slice(), false, tch::Kind::Float).unsqueeze(0)
            }
        }
    }
}
