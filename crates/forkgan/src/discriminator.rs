//! Discriminators of the md4all preset (forkgan.md §2): the port's `ms3` — N PatchGAN
//! (`NLayerDiscriminator`, 3 layers, no norm) copies judging an average-pooled pyramid, the full
//! resolution going to the last-named copy `layer{N-1}` — and the domain classifier on latents.
use tch::nn::{self, Init, Module};
use tch::Tensor;

const INIT: Init = Init::Randn { mean: 0.0, stdev: 0.02 };

/// LeakyReLU with slope 0.2 (tch's `leaky_relu` is fixed at 0.01).
pub fn lrelu(x: &Tensor) -> Tensor {
    x.maximum(&(x * 0.2))
}

fn conv(p: nn::Path, c_in: i64, c_out: i64, k: i64, stride: i64, padding: i64, bias: bool) -> nn::Conv2D {
    nn::conv2d(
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
    )
}

/// CycleGAN's `NLayerDiscriminator` (n_layers 3, norm none): Sequential indices 0, 2, 5, 8, 11
/// are its convs; the first and last have a bias.
#[derive(Debug)]
pub struct PatchGan {
    convs: Vec<nn::Conv2D>,
}

impl PatchGan {
    pub fn new(p: &nn::Path, ndf: i64) -> Self {
        let m = p / "model";
        Self {
            convs: vec![
                conv(&m / 0, 3, ndf, 4, 2, 1, true),
                conv(&m / 2, ndf, 2 * ndf, 4, 2, 1, false),
                conv(&m / 5, 2 * ndf, 4 * ndf, 4, 2, 1, false),
                conv(&m / 8, 4 * ndf, 8 * ndf, 4, 1, 1, false),
                conv(&m / 11, 8 * ndf, 1, 4, 1, 1, true),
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
    pub fn new(p: &nn::Path, ndf: i64, n_scales: i64) -> Self {
        Self { scales: (0..n_scales).map(|i| PatchGan::new(&(p / format!("layer{i}")), ndf)).collect() }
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

/// The port's `DomainClassifier` on a latent: three 3×3 stride-2 convs (no padding) with
/// non-affine instance norm and LReLU(0.2), a 1×1 conv to one logit, then the mean over channel
/// and height (the port's reduction, kept: one logit per column).
#[derive(Debug)]
pub struct DomainClassifier {
    convs: Vec<nn::Conv2D>,
}

impl DomainClassifier {
    pub fn new(p: &nn::Path, latent: i64, ngf: i64) -> Self {
        let m = p / "model";
        Self {
            convs: vec![
                conv(&m / 0, latent, 4 * ngf, 3, 2, 0, true),
                conv(&m / 3, 4 * ngf, 2 * ngf, 3, 2, 0, true),
                conv(&m / 6, 2 * ngf, 2 * ngf, 3, 2, 0, true),
                conv(&m / 9, 2 * ngf, 1, 1, 1, 0, true),
            ],
        }
    }
}

impl Module for DomainClassifier {
    /// Shapes: [B, 4·ngf, h, w] -> [B, w′] logits.
    fn forward(&self, z: &Tensor) -> Tensor {
        let mut h = z.shallow_clone();
        for c in &self.convs[..3] {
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
        self.convs[3].forward(&h).mean_dim([1i64, 2].as_slice(), false, tch::Kind::Float)
    }
}
