//! The ForkGAN generator (md4all preset = the PyTorch port with `--norm none`, forkgan.md §1):
//! one encoder and two decoders, a translation decoder and a reconstruction decoder, with the
//! port's parameter names (`model_enc`, `model_rec` = the translation decoder, `model_dec` = the
//! reconstruction decoder; Sequential indices as in §1.5), so weights convert both ways.
//!
//! Every conv is a demodulated convolution without bias (weights stored `[1, Cout, Cin, k, k]`)
//! except the reconstruction decoder's final 7×7, a plain conv with bias. Residual blocks use
//! dilation 2 (reflect-pad 3, conv, ReLU, reflect-pad 1, conv, add). Up-sampling is bilinear ×2
//! then reflect-pad 1 and a 3×3 conv.
use crate::config::ForkGanConfig;
use tch::nn::{self, Init, Module};
use tch::{Kind, Tensor};

const INIT: Init = Init::Randn { mean: 0.0, stdev: 0.02 };

/// StyleGAN2-style weight demodulation without a style (§1.3): each output filter is scaled to
/// unit L2 norm, w′ₒ = wₒ/√(Σ wₒ² + 1e-8), at every forward.
#[derive(Debug)]
pub struct DemodConv {
    weight: Tensor,
    stride: i64,
    padding: i64,
    dilation: i64,
}

impl DemodConv {
    pub fn new(
        p: &nn::Path,
        c_in: i64,
        c_out: i64,
        k: i64,
        stride: i64,
        padding: i64,
        dilation: i64,
    ) -> Self {
        let weight = p.var("weight", &[1, c_out, c_in, k, k], INIT);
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

/// Dilated residual block: `conv_block.1` and `conv_block.5` are its convs.
#[derive(Debug)]
pub struct ResBlock {
    conv1: DemodConv,
    conv2: DemodConv,
}

impl ResBlock {
    pub fn new(p: &nn::Path, dim: i64) -> Self {
        let b = p / "conv_block";
        Self {
            conv1: DemodConv::new(&(&b / 1), dim, dim, 3, 1, 0, 2),
            conv2: DemodConv::new(&(&b / 5), dim, dim, 3, 1, 0, 2),
        }
    }
}

impl Module for ResBlock {
    /// Shapes: [B, C, H, W] -> [B, C, H, W] (pad 3 grows by 2, pad 1 shrinks back).
    fn forward(&self, x: &Tensor) -> Tensor {
        let h = self.conv1.forward(&x.reflection_pad2d([3, 3, 3, 3])).relu();
        let h = self.conv2.forward(&h.reflection_pad2d([1, 1, 1, 1]));
        x + h
    }
}

/// The encoder `model_enc`: stem, two stride-2 convs, ⌈n/2⌉ residual blocks.
#[derive(Debug)]
pub struct Encoder {
    stem: DemodConv,
    down1: DemodConv,
    down2: DemodConv,
    blocks: Vec<ResBlock>,
}

impl Encoder {
    pub fn new(p: &nn::Path, cfg: &ForkGanConfig) -> Self {
        let g = cfg.ngf;
        let blocks = (0..cfg.encoder_blocks()).map(|i| ResBlock::new(&(p / (10 + i)), 4 * g)).collect();
        Self {
            stem: DemodConv::new(&(p / 1), 3, g, 7, 1, 0, 1),
            down1: DemodConv::new(&(p / 4), g, 2 * g, 3, 2, 1, 1),
            down2: DemodConv::new(&(p / 7), 2 * g, 4 * g, 3, 2, 1, 1),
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

/// A decoder: ⌊n/2⌋ residual blocks, two bilinear up-sampling stages, a 7×7 conv and tanh.
#[derive(Debug)]
pub struct Decoder {
    blocks: Vec<ResBlock>,
    up1: DemodConv,
    up2: DemodConv,
    final_demod: Option<DemodConv>,
    final_plain: Option<nn::Conv2D>,
    /// σ of the latent noise before and after the first block, in training (reconstruction only).
    noise_std: f64,
}

impl Decoder {
    /// The translation decoder, port layout `model_rec`: noise slots at 0 and 2, blocks at 1 and
    /// 3…, then the up-sampling stages; a demodulated final conv without bias.
    pub fn translation(p: &nn::Path, cfg: &ForkGanConfig) -> Self {
        let k = cfg.decoder_blocks();
        let g = cfg.ngf;
        let mut blocks = vec![ResBlock::new(&(p / 1), 4 * g)];
        blocks.extend((1..k).map(|i| ResBlock::new(&(p / (2 + i)), 4 * g)));
        let base = 2 + k;
        Self {
            blocks,
            up1: DemodConv::new(&(p / (base + 2)), 4 * g, 2 * g, 3, 1, 0, 1),
            up2: DemodConv::new(&(p / (base + 7)), 2 * g, g, 3, 1, 0, 1),
            final_demod: Some(DemodConv::new(&(p / (base + 11)), g, 3, 7, 1, 0, 1)),
            final_plain: None,
            noise_std: 0.0,
        }
    }

    /// The reconstruction decoder, port layout `model_dec`: blocks at 0…, the up-sampling
    /// stages, a plain final conv with bias; latent noise in training (our decision (b)).
    pub fn reconstruction(p: &nn::Path, cfg: &ForkGanConfig) -> Self {
        let k = cfg.decoder_blocks();
        let g = cfg.ngf;
        let blocks = (0..k).map(|i| ResBlock::new(&(p / i), 4 * g)).collect();
        let conv = nn::ConvConfig { ws_init: INIT, bs_init: Init::Const(0.0), ..Default::default() };
        Self {
            blocks,
            up1: DemodConv::new(&(p / (k + 2)), 4 * g, 2 * g, 3, 1, 0, 1),
            up2: DemodConv::new(&(p / (k + 7)), 2 * g, g, 3, 1, 0, 1),
            final_demod: None,
            final_plain: Some(nn::conv2d(p / (k + 11), g, 3, 7, conv)),
            noise_std: cfg.noise_std,
        }
    }

    /// Shapes: [B, 4·ngf, H/4, W/4] -> [B, 3, H, W] in [−1, 1].
    pub fn forward_t(&self, z: &Tensor, train: bool) -> Tensor {
        let noisy = train && self.noise_std > 0.0;
        let noise = |t: Tensor| if noisy { &t + t.randn_like() * self.noise_std } else { t };
        let mut h = noise(z.shallow_clone());
        for (i, b) in self.blocks.iter().enumerate() {
            h = b.forward(&h);
            if i == 0 {
                h = noise(h);
            }
        }
        for up in [&self.up1, &self.up2] {
            let (hh, ww) = (h.size()[2], h.size()[3]);
            h = h.upsample_bilinear2d([2 * hh, 2 * ww], false, 2.0, 2.0);
            h = up.forward(&h.reflection_pad2d([1, 1, 1, 1])).relu();
        }
        let h = h.reflection_pad2d([3, 3, 3, 3]);
        let out = match (&self.final_demod, &self.final_plain) {
            (Some(c), _) => c.forward(&h),
            (None, Some(c)) => c.forward(&h),
            _ => unreachable!("a decoder has one final conv"),
        };
        out.tanh()
    }
}

/// One fork generator G_{X→Y} = (E_X, T_Y, R_X).
#[derive(Debug)]
pub struct Generator {
    pub encoder: Encoder,
    pub translation: Decoder,
    pub reconstruction: Decoder,
}

impl Generator {
    pub fn new(p: &nn::Path, cfg: &ForkGanConfig) -> Self {
        Self {
            encoder: Encoder::new(&(p / "model_enc"), cfg),
            translation: Decoder::translation(&(p / "model_rec"), cfg),
            reconstruction: Decoder::reconstruction(&(p / "model_dec"), cfg),
        }
    }

    /// The translation of `x` (inference: no noise, deterministic).
    /// Shapes: [B, 3, H, W] -> [B, 3, H, W], H and W multiples of 4.
    pub fn translate(&self, x: &Tensor) -> Tensor {
        self.translation.forward_t(&self.encoder.forward(x), false)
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
