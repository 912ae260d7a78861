//! The Monodepth2 depth decoder and pose decoder (docs/design/depth.md §1.2, §1.4; Godard et al.,
//! "Digging Into Self-Supervised Monocular Depth Estimation", ICCV 2019,
//! <https://arxiv.org/abs/1806.01260>), identical in md4all, with the reference `state_dict`
//! layout: `decoder.{0..9}.conv.conv` (the upconvs (4,0), (4,1), (3,0) … (0,1)),
//! `decoder.{10..13}.conv` (dispconv 0…3); pose `net.{0..3}`.
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::Tensor;

/// A conv initialised like PyTorch's default (weight and bias U(±1/√fan_in)).
pub fn torch_conv(p: &nn::Path, c_in: i64, c_out: i64, k: i64, padding: i64) -> nn::Conv2D {
    let bound = 1.0 / ((c_in * k * k) as f64).sqrt();
    let init = nn::Init::Uniform { lo: -bound, up: bound };
    let cfg = nn::ConvConfig { padding, ws_init: init, bs_init: init, ..Default::default() };
    nn::conv2d(p, c_in, c_out, k, cfg)
}

/// Conv3x3: reflection-pad 1, then a 3×3 conv with bias. Stored as `<p>.conv`.
#[derive(Debug)]
struct Conv3x3(nn::Conv2D);

impl Conv3x3 {
    fn set_bias(&mut self, value: f64) {
        if let Some(b) = &mut self.0.bs {
            let _ = tch::no_grad(|| b.fill_(value));
        }
    }
}

impl Conv3x3 {
    fn new(p: &nn::Path, c_in: i64, c_out: i64) -> Self {
        Self(torch_conv(&(p / "conv"), c_in, c_out, 3, 0))
    }
}

impl Module for Conv3x3 {
    fn forward(&self, x: &Tensor) -> Tensor {
        x.reflection_pad2d([1, 1, 1, 1]).apply(&self.0)
    }
}

/// ConvBlock: Conv3x3 then ELU. Stored as `<p>.conv.conv`.
#[derive(Debug)]
struct ConvBlock(Conv3x3);

impl ConvBlock {
    fn new(p: &nn::Path, c_in: i64, c_out: i64) -> Self {
        Self(Conv3x3::new(&(p / "conv"), c_in, c_out))
    }
}

impl Module for ConvBlock {
    fn forward(&self, x: &Tensor) -> Tensor {
        self.0.forward(x).elu()
    }
}

/// Decoder channels per level. Monodepth2: [16, 32, 64, 128, 256].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct DecoderChannels(pub [i64; 5]);

impl Default for DecoderChannels {
    fn default() -> Self {
        Self([16, 32, 64, 128, 256])
    }
}

/// The depth decoder: 4 sigmoid disparity scales.
#[derive(Debug)]
pub struct DepthDecoder {
    /// upconv(i, 0) and upconv(i, 1) for i = 4…0.
    upconvs: Vec<(ConvBlock, ConvBlock)>,
    dispconvs: Vec<Conv3x3>,
}

impl DepthDecoder {
    /// `enc` = the encoder's tap channels, `dec` = the decoder channels.
    pub fn new(p: &nn::Path, enc: [i64; 5], dec: DecoderChannels) -> Self {
        let d = p / "decoder";
        let dec = dec.0;
        let mut upconvs = Vec::new();
        let mut k = 0;
        for i in (0..5).rev() {
            let c_in = if i == 4 { enc[4] } else { dec[i + 1] };
            let up0 = ConvBlock::new(&(&d / k), c_in, dec[i]);
            let c_in1 = dec[i] + if i > 0 { enc[i - 1] } else { 0 };
            let up1 = ConvBlock::new(&(&d / (k + 1)), c_in1, dec[i]);
            upconvs.push((up0, up1));
            k += 2;
        }
        let dispconvs = (0..4).map(|s| Conv3x3::new(&(&d / (10 + s)), dec[s], 1)).collect();
        Self { upconvs, dispconvs }
    }

    /// Sets the bias of every disparity conv to `logit` (all pixels start near σ(logit)).
    pub fn set_disparity_bias(&mut self, logit: f64) {
        for c in &mut self.dispconvs {
            c.set_bias(logit);
        }
    }

    /// Shapes: taps [B, c_k, H/2^(k+1), W/2^(k+1)] -> sigmoid disparities σ_s [B, 1, H/2^s, W/2^s],
    /// s = 0…3 (index = scale).
    pub fn forward(&self, taps: &[Tensor]) -> Vec<Tensor> {
        let mut x = taps[4].shallow_clone();
        let mut out: Vec<Option<Tensor>> = vec![None, None, None, None];
        for (n, (up0, up1)) in self.upconvs.iter().enumerate() {
            let i = 4 - n;
            x = up0.forward(&x);
            // Monodepth2's `F.interpolate(x, scale_factor=2, mode="nearest")`: by the factor, so a
            // traced net runs at any input size.
            x = x.upsample_nearest2d_vec(None::<&[i64]>, [2.0, 2.0].as_slice());
            if i > 0 {
                x = Tensor::cat(&[&x, &taps[i - 1]], 1);
            }
            x = up1.forward(&x);
            if i < 4 {
                out[i] = Some(self.dispconvs[i].forward(&x).sigmoid());
            }
        }
        out.into_iter().map(|t| t.expect("all four scales")).collect()
    }
}

/// The pose decoder on the pose encoder's last tap: squeeze 1×1 → 256, two 3×3, 1×1 → 6·F,
/// spatial mean ×0.01.
#[derive(Debug)]
pub struct PoseDecoder {
    net: Vec<nn::Conv2D>,
    frames: i64,
}

impl PoseDecoder {
    pub fn new(p: &nn::Path, c_in: i64, frames: i64) -> Self {
        let n = p / "net";
        let net = vec![
            torch_conv(&(&n / 0), c_in, 256, 1, 0),
            torch_conv(&(&n / 1), 256, 256, 3, 1),
            torch_conv(&(&n / 2), 256, 256, 3, 1),
            torch_conv(&(&n / 3), 256, 6 * frames, 1, 0),
        ];
        Self { net, frames }
    }

    /// Zeroes the last 1×1 conv (weights and bias): every input then maps to the identity
    /// transform until training moves it.
    pub fn zero_last_layer(&mut self) {
        let last = self.net.last_mut().expect("four convs");
        tch::no_grad(|| {
            let _ = last.ws.zero_();
            if let Some(b) = &mut last.bs {
                let _ = b.zero_();
            }
        });
    }

    /// Shapes: [B, C, h, w] -> [B, 6] (the first frame's 6-vector: channels 0–2 rotation,
    /// 3–5 translation; the reference predicts F = 2 and uses only the first).
    pub fn forward(&self, f4: &Tensor) -> Tensor {
        self.forward_all(f4).select(1, 0)
    }

    /// Shapes: [B, C, h, w] -> every predicted frame's 6-vector [B, F, 6].
    pub fn forward_all(&self, f4: &Tensor) -> Tensor {
        let mut x = f4.apply(&self.net[0]).relu();
        x = x.apply(&self.net[1]).relu();
        x = x.apply(&self.net[2]).relu();
        x = x.apply(&self.net[3]);
        let out = x.mean_dim([2i64, 3].as_slice(), false, tch::Kind::Float) * 0.01;
        out.view([-1, self.frames, 6])
    }
}
