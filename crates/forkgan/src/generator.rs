//! The ForkGAN generator (docs/design/forkgan.md §1): one encoder and two decoders, a
//! translation decoder and a reconstruction decoder, with the port's parameter names
//! (`model_enc`, `model_rec` = the translation decoder, `model_dec` = the reconstruction
//! decoder; Sequential indices as in §1.4), so weights convert both ways.
//!
//! md4all preset (the PyTorch port with `--norm none`): every conv is a demodulated convolution
//! without bias (weights stored `[1, Cout, Cin, k, k]`) except the reconstruction decoder's
//! final 7×7, a plain conv with bias. Residual blocks use dilation 2 (reflect-pad 3, conv, ReLU,
//! reflect-pad 1, conv, add). Up-sampling is bilinear ×2 then reflect-pad 1 and a 3×3 conv.
//!
//! official preset (the TF original): plain convs without bias, each but the final one followed
//! by an affine instance norm at the next Sequential index (the layout CycleGAN's
//! conv–norm–ReLU Sequentials give: stem 1/2, down 4/5 and 7/8, blocks `conv_block.1/.2` and
//! `.5/.6`, up convs at the bilinear layout's conv index, norm one after); zero-padded
//! dilation-1 residual blocks; 3×3 stride-2 transposed convs for up-sampling.
use crate::config::{ForkGanConfig, NoiseBranch, Norm, ResPadding, Upsample, WeightInit};
use crate::layers::{self, Conv, ConvTranspose, InstanceNorm, Padding, INIT_STD};
use tch::nn::{self, Init, Module};
use tch::{Kind, Tensor};

const INIT: Init = Init::Randn { mean: 0.0, stdev: INIT_STD };

/// StyleGAN2-style weight demodulation without a style (docs/design/forkgan.md §1.2): each output
/// filter is scaled to unit L2 norm, w′ₒ = wₒ/√(Σ wₒ² + 1e-8), at every forward.
#[derive(Debug)]
pub struct DemodConv {
    weight: Tensor,
    stride: i64,
    padding: i64,
    dilation: i64,
}

impl DemodConv {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        p: &nn::Path,
        c_in: i64,
        c_out: i64,
        k: i64,
        stride: i64,
        padding: i64,
        dilation: i64,
        init: WeightInit,
    ) -> Self {
        let weight = layers::weight(p, &[1, c_out, c_in, k, k], init);
        Self { weight, stride, padding, dilation }
    }

    /// The demodulated 4-D weight.
    pub fn demodulated(&self) -> Tensor {
        let w = self.weight.squeeze_dim(0);
        let norm = (w.square().sum_dim_intlist([1i64, 2, 3].as_slice(), true, Kind::Float) + 1e-8).rsqrt();
        w * norm
    }
}

impl Module for DemodConv {
    /// Shapes: [B, Cin, H, W] -> [B, Cout, H', W'].
    fn forward(&self, x: &Tensor) -> Tensor {
        x.conv2d(&self.demodulated(), None::<Tensor>, self.stride, self.padding, self.dilation, 1)
    }
}

/// One conv stage of the generator: the conv (demodulated under norm none, else plain without
/// bias) and, under norm instance, its affine instance norm at the next Sequential index.
#[derive(Debug)]
struct Stage {
    conv: StageConv,
    norm: Option<InstanceNorm>,
}

#[derive(Debug)]
enum StageConv {
    Demod(DemodConv),
    Plain(Conv),
    /// The port's plain final conv with bias (reconstruction decoder, norm none).
    PlainBias(nn::Conv2D),
    Transposed(ConvTranspose),
}

impl Stage {
    /// The conv at `p / index` (and its norm at `p / (index + 1)`): k×k, `stride`, `dilation`,
    /// zero padding `padding` inside the conv.
    #[allow(clippy::too_many_arguments)]
    fn conv(
        p: &nn::Path,
        index: i64,
        cfg: &ForkGanConfig,
        c_in: i64,
        c_out: i64,
        k: i64,
        stride: i64,
        padding: i64,
        dilation: i64,
    ) -> Self {
        let at = p / index;
        match cfg.net.norm {
            Norm::None => Self {
                conv: StageConv::Demod(DemodConv::new(
                    &at,
                    c_in,
                    c_out,
                    k,
                    stride,
                    padding,
                    dilation,
                    cfg.net.init,
                )),
                norm: None,
            },
            Norm::Instance => Self {
                conv: StageConv::Plain(Conv::new(
                    &at,
                    c_in,
                    c_out,
                    k,
                    stride,
                    dilation,
                    Padding::Zeros(padding),
                    cfg.net.init,
                )),
                norm: Some(InstanceNorm::new(&(p / (index + 1)), c_out)),
            },
        }
    }

    /// A decoder's ×2 up-sampling conv at `p / index`: 3×3 after bilinear + reflect-pad 1, or
    /// the transposed conv.
    fn up(p: &nn::Path, index: i64, cfg: &ForkGanConfig, c_in: i64, c_out: i64) -> Self {
        match cfg.net.upsample {
            Upsample::Bilinear => Self::conv(p, index, cfg, c_in, c_out, 3, 1, 0, 1),
            Upsample::Transposed => Self {
                conv: StageConv::Transposed(ConvTranspose::new(&(p / index), c_in, c_out, cfg.net.init)),
                norm: match cfg.net.norm {
                    Norm::Instance => Some(InstanceNorm::new(&(p / (index + 1)), c_out)),
                    Norm::None => None,
                },
            },
        }
    }

    /// A decoder's final 7×7 conv to RGB (no norm): demodulated, or plain (with the port's bias
    /// when `port_bias` and norm none).
    fn head(p: &nn::Path, index: i64, cfg: &ForkGanConfig, c_in: i64, port_bias: bool) -> Self {
        let conv = match (cfg.net.norm, port_bias) {
            (Norm::None, false) => {
                StageConv::Demod(DemodConv::new(&(p / index), c_in, 3, 7, 1, 0, 1, cfg.net.init))
            }
            (Norm::None, true) => {
                let conv = nn::ConvConfig { ws_init: INIT, bs_init: Init::Const(0.0), ..Default::default() };
                let conv = nn::conv2d(p / index, c_in, 3, 7, conv);
                layers::reinit(&conv.ws, cfg.net.init);
                StageConv::PlainBias(conv)
            }
            (Norm::Instance, _) => {
                StageConv::Plain(Conv::new(&(p / index), c_in, 3, 7, 1, 1, Padding::Valid, cfg.net.init))
            }
        };
        Self { conv, norm: None }
    }

    /// The residual translation's final 7×7 conv to RGB: plain, no bias, started at zero, so a
    /// new translator is exactly its skip's tone match and the decoder's change d grows from 0
    /// (a demodulated conv normalizes its weight and cannot start at zero).
    fn zero_head(p: &nn::Path, index: i64, cfg: &ForkGanConfig, c_in: i64) -> Self {
        let conv = Conv::new(&(p / index), c_in, 3, 7, 1, 1, Padding::Valid, cfg.net.init).zeroed();
        Self { conv: StageConv::Plain(conv), norm: None }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let y = match &self.conv {
            StageConv::Demod(c) => c.forward(x),
            StageConv::Plain(c) => c.forward(x),
            StageConv::PlainBias(c) => c.forward(x),
            StageConv::Transposed(c) => c.forward(x),
        };
        match &self.norm {
            Some(n) => n.forward(&y),
            None => y,
        }
    }
}

/// Residual block: `conv_block.1` and `conv_block.5` are its convs (norms at `.2` and `.6`).
/// md4all: dilation 2, reflect-pad 3 and 1; official: dilation 1, zero padding 1 and 1.
#[derive(Debug)]
pub struct ResBlock {
    conv1: Stage,
    conv2: Stage,
    /// Reflect padding before each conv (`res_padding = reflect`), else none.
    reflect: Option<(i64, i64)>,
}

impl ResBlock {
    pub fn new(p: &nn::Path, dim: i64, cfg: &ForkGanConfig) -> Self {
        let b = p / "conv_block";
        let d = cfg.net.res_dilation;
        let (zeros, reflect) = match cfg.net.res_padding {
            ResPadding::Reflect => (0, Some((d + 1, d - 1))),
            ResPadding::Zeros => (d, None),
        };
        Self {
            conv1: Stage::conv(&b, 1, cfg, dim, dim, 3, 1, zeros, d),
            conv2: Stage::conv(&b, 5, cfg, dim, dim, 3, 1, zeros, d),
            reflect,
        }
    }
}

fn reflect(x: &Tensor, p: i64) -> Tensor {
    if p == 0 {
        x.shallow_clone()
    } else {
        x.reflection_pad2d([p, p, p, p])
    }
}

impl Module for ResBlock {
    /// Shapes: [B, C, H, W] -> [B, C, H, W] (reflect: pad d + 1 grows by 2, pad d − 1 shrinks back).
    fn forward(&self, x: &Tensor) -> Tensor {
        let (p1, p2) = self.reflect.unwrap_or((0, 0));
        let h = self.conv1.forward(&reflect(x, p1)).relu();
        let h = self.conv2.forward(&reflect(&h, p2));
        x + h
    }
}

/// The encoder `model_enc`: stem, two stride-2 convs, ⌈n/2⌉ residual blocks.
#[derive(Debug)]
pub struct Encoder {
    stem: Stage,
    down1: Stage,
    down2: Stage,
    blocks: Vec<ResBlock>,
}

impl Encoder {
    pub fn new(p: &nn::Path, cfg: &ForkGanConfig) -> Self {
        let g = cfg.net.ngf;
        let blocks =
            (0..cfg.net.encoder_blocks()).map(|i| ResBlock::new(&(p / (10 + i)), 4 * g, cfg)).collect();
        Self {
            stem: Stage::conv(p, 1, cfg, 3, g, 7, 1, 0, 1),
            down1: Stage::conv(p, 4, cfg, g, 2 * g, 3, 2, 1, 1),
            down2: Stage::conv(p, 7, cfg, 2 * g, 4 * g, 3, 2, 1, 1),
            blocks,
        }
    }
}

impl Module for Encoder {
    /// Shapes: [B, 3, H, W] -> [B, 4·ngf, H/4, W/4] (H, W multiples of 4).
    fn forward(&self, x: &Tensor) -> Tensor {
        let h = self.stem.forward(&x.reflection_pad2d([3, 3, 3, 3])).relu();
        let h = self.down1.forward(&h).relu();
        let mut h = self.down2.forward(&h).relu();
        for b in &self.blocks {
            h = b.forward(&h);
        }
        h
    }
}

/// A decoder: ⌊n/2⌋ residual blocks, two ×2 up-sampling stages, a 7×7 conv and tanh.
#[derive(Debug)]
pub struct Decoder {
    blocks: Vec<ResBlock>,
    up1: Stage,
    up2: Stage,
    head: Stage,
    upsample: Upsample,
    /// σ of the latent noise before and after the first block (0 on the branch without it).
    noise_std: f64,
    /// Whether the noise is also drawn outside training (the port's translation decoder).
    noise_at_inference: bool,
}

impl Decoder {
    /// The translation decoder, port layout `model_rec`: noise slots at 0 and 2, blocks at 1 and
    /// 3…, then the up-sampling stages; a final conv without bias. It gets the latent noise with
    /// `noise_branch = "translation"` (the port's).
    pub fn translation(p: &nn::Path, cfg: &ForkGanConfig) -> Self {
        let k = cfg.net.decoder_blocks();
        let g = cfg.net.ngf;
        let mut blocks = vec![ResBlock::new(&(p / 1), 4 * g, cfg)];
        blocks.extend((1..k).map(|i| ResBlock::new(&(p / (2 + i)), 4 * g, cfg)));
        let base = 2 + k;
        Self {
            blocks,
            up1: Stage::up(p, base + 2, cfg, 4 * g, 2 * g),
            up2: Stage::up(p, base + 7, cfg, 2 * g, g),
            head: if cfg.net.translation_residual {
                Stage::zero_head(p, base + 11, cfg, g)
            } else {
                Stage::head(p, base + 11, cfg, g, false)
            },
            upsample: cfg.net.upsample,
            noise_std: if cfg.net.noise_branch == NoiseBranch::Translation { cfg.net.noise_std } else { 0.0 },
            noise_at_inference: cfg.net.inference_noise,
        }
    }

    /// The reconstruction decoder, port layout `model_dec`: blocks at 0…, the up-sampling
    /// stages, a final conv (the port's: plain with bias); the latent noise in training with
    /// `noise_branch = "reconstruction"` (TF's).
    pub fn reconstruction(p: &nn::Path, cfg: &ForkGanConfig) -> Self {
        let k = cfg.net.decoder_blocks();
        let g = cfg.net.ngf;
        let blocks = (0..k).map(|i| ResBlock::new(&(p / i), 4 * g, cfg)).collect();
        Self {
            blocks,
            up1: Stage::up(p, k + 2, cfg, 4 * g, 2 * g),
            up2: Stage::up(p, k + 7, cfg, 2 * g, g),
            head: Stage::head(p, k + 11, cfg, g, true),
            upsample: cfg.net.upsample,
            noise_std: if cfg.net.noise_branch == NoiseBranch::Reconstruction {
                cfg.net.noise_std
            } else {
                0.0
            },
            noise_at_inference: false,
        }
    }

    fn noise(&self, t: Tensor, train: bool) -> Tensor {
        if (train || self.noise_at_inference) && self.noise_std > 0.0 {
            &t + t.randn_like() * self.noise_std
        } else {
            t
        }
    }

    /// Shapes: [B, 4·ngf, H/4, W/4] -> [B, 3, H, W] in [−1, 1].
    pub fn forward_t(&self, z: &Tensor, train: bool) -> Tensor {
        self.forward_noisy(z, train).1
    }

    /// The decoder's input latent z ⊕ ν (z itself outside training or without noise) and its
    /// output. TF's losses read this noisy latent (`losses_on_noisy_latent`).
    /// Shapes: [B, 4·ngf, h, w] -> ([B, 4·ngf, h, w], [B, 3, 4h, 4w]).
    pub fn forward_noisy(&self, z: &Tensor, train: bool) -> (Tensor, Tensor) {
        let (input, pre) = self.pre_tanh(z, train);
        (input, pre.tanh())
    }

    /// [`Self::forward_noisy`] before the final tanh: the noisy input and the pre-activation.
    pub fn pre_tanh(&self, z: &Tensor, train: bool) -> (Tensor, Tensor) {
        let input = self.noise(z.shallow_clone(), train);
        let mut h = input.shallow_clone();
        for (i, b) in self.blocks.iter().enumerate() {
            h = b.forward(&h);
            if i == 0 {
                h = self.noise(h, train);
            }
        }
        for up in [&self.up1, &self.up2] {
            h = match self.upsample {
                Upsample::Bilinear => {
                    let (hh, ww) = (h.size()[2], h.size()[3]);
                    let h = h.upsample_bilinear2d([2 * hh, 2 * ww], false, 2.0, 2.0);
                    up.forward(&h.reflection_pad2d([1, 1, 1, 1])).relu()
                }
                Upsample::Transposed => up.forward(&h).relu(),
            };
        }
        let out = self.head.forward(&h.reflection_pad2d([3, 3, 3, 3]));
        (input, out)
    }
}

/// One fork generator G_{X→Y} = (E_X, T_Y, R_X).
#[derive(Debug)]
pub struct Generator {
    pub encoder: Encoder,
    pub translation: Decoder,
    pub reconstruction: Decoder,
    /// `translation_residual`: the per-channel gain and offset of the skip,
    /// t = tanh(d + gain·atanh(0.99·x) + offset) (`model_skip.weight`, `model_skip.bias`).
    skip: Option<(Tensor, Tensor)>,
}

/// The input's share in a residual translation, below 1 so that atanh stays finite at ±1.
pub const RESIDUAL_GAIN: f64 = 0.99;

impl Generator {
    pub fn new(p: &nn::Path, cfg: &ForkGanConfig) -> Self {
        Self {
            encoder: Encoder::new(&(p / "model_enc"), cfg),
            translation: Decoder::translation(&(p / "model_rec"), cfg),
            reconstruction: Decoder::reconstruction(&(p / "model_dec"), cfg),
            skip: cfg.net.translation_residual.then(|| {
                let q = p / "model_skip";
                (q.ones("weight", &[1, 3, 1, 1]), q.zeros("bias", &[1, 3, 1, 1]))
            }),
        }
    }

    /// The translation decoder's output for the image `x` whose latent is `z = E(x)`: tanh(d),
    /// or tanh(d + gain·atanh(0.99·x) + offset) with `translation_residual` (a learned
    /// per-channel tone curve plus the decoder's local change). Shapes: x [B, 3, H, W],
    /// z [B, 4·ngf, H/4, W/4] -> [B, 3, H, W] in [−1, 1].
    pub fn translation_of(&self, x: &Tensor, z: &Tensor, train: bool) -> Tensor {
        self.translation_and_tone_match(x, z, train).0
    }

    /// [`Self::translation_of`] and, with `translation_residual`, the tone match alone,
    /// tanh(gain·atanh(0.99·x) + offset), detached: what `lambda_change` measures the
    /// translation against. Both [B, 3, H, W].
    pub fn translation_and_tone_match(
        &self,
        x: &Tensor,
        z: &Tensor,
        train: bool,
    ) -> (Tensor, Option<Tensor>) {
        let (pre, tone) = self.translation_pre(x, z, train);
        (pre.tanh(), tone)
    }

    /// [`Self::translation_and_tone_match`] before the translation's tanh: the pre-activation
    /// d (+ the skip's gain·atanh(0.99·x) + offset) and the detached tone match.
    pub fn translation_pre(&self, x: &Tensor, z: &Tensor, train: bool) -> (Tensor, Option<Tensor>) {
        let (_, d) = self.translation.pre_tanh(z, train);
        match self.skip_of(x) {
            Some(skip) => {
                let skip = skip.to_kind(d.kind());
                let tone = skip.detach().tanh();
                (d + skip, Some(tone))
            }
            None => (d, None),
        }
    }

    /// With `translation_residual`, the skip's pre-activation gain·atanh(0.99·x) + offset.
    fn skip_of(&self, x: &Tensor) -> Option<Tensor> {
        self.skip.as_ref().map(|(gain, offset)| (x * RESIDUAL_GAIN).atanh() * gain + offset)
    }

    /// With `translation_residual`, the skip alone, tanh(gain·atanh(0.99·x) + offset): the
    /// translator's own global tone curve with its decoder's change switched off (what
    /// `forkgan eval` scores the decoder against). None for the plain form. [B, 3, H, W].
    pub fn tone_curve(&self, x: &Tensor) -> Option<Tensor> {
        self.skip_of(x).map(|skip| skip.tanh())
    }

    /// Sets the residual skip to the affine map in atanh space that takes the per-channel
    /// [mean, std] `from` to `to`. No-op without `translation_residual`.
    pub fn set_tone_match(&self, from: [[f64; 3]; 2], to: [[f64; 3]; 2]) {
        if let Some((gain, offset)) = &self.skip {
            let g = [0, 1, 2].map(|c| to[1][c] / from[1][c].max(1e-6));
            let o = [0, 1, 2].map(|c| to[0][c] - g[c] * from[0][c]);
            let t = |v: [f64; 3]| {
                Tensor::from_slice(&v.map(|x| x as f32)).view([1, 3, 1, 1]).to_device(gain.device())
            };
            tch::no_grad(|| {
                gain.shallow_clone().copy_(&t(g));
                offset.shallow_clone().copy_(&t(o));
            });
        }
    }

    /// The translation of `x` at inference: deterministic, unless the config's `inference_noise`
    /// asks for the port's latent noise.
    /// Shapes: [B, 3, H, W] -> [B, 3, H, W], H and W multiples of 4.
    pub fn translate(&self, x: &Tensor) -> Tensor {
        self.translation_of(x, &self.encoder.forward(x), false)
    }
}

/// Reflect-pads the bottom and right edges of `x` to multiples of 4 (ForkGAN's sides), returning
/// the padded image and the original size to crop back to.
pub fn pad_to_multiple_of_4(x: &Tensor) -> (Tensor, (i64, i64)) {
    let (h, w) = (x.size()[2], x.size()[3]);
    let (ph, pw) = ((4 - h % 4) % 4, (4 - w % 4) % 4);
    if ph == 0 && pw == 0 {
        return (x.shallow_clone(), (h, w));
    }
    (x.reflection_pad2d([0, pw, 0, ph]), (h, w))
}

/// The smallest side the generator takes: its latent (¼ size) must outgrow the residual
/// blocks' reflect padding of 3.
pub const MIN_SIDE: i64 = 16;

/// Translates an image of any size of at least [`MIN_SIDE`]: pad to multiples of 4, translate,
/// crop back. Shapes: [B, 3, H, W] -> [B, 3, H, W].
pub fn translate_any_size(g: &Generator, x: &Tensor) -> Tensor {
    let (padded, (h, w)) = pad_to_multiple_of_4(x);
    g.translate(&padded).narrow(2, 0, h).narrow(3, 0, w)
}
