//! The ResNet encoder of Monodepth2 and md4all (docs/design/depth.md §1.1; He et al., "Deep
//! Residual Learning for Image Recognition", CVPR 2016), with torchvision's parameter names
//! (`conv1`, `bn1`, `layer{1..4}.{i}.{conv1,bn1,conv2,bn2[,conv3,bn3]}`,
//! `layer{k}.0.downsample.{0,1}`), so a converted torchvision checkpoint loads unchanged. `fc` is
//! dropped; the forward returns the five feature taps f0…f4 at H/2 … H/32.
//!
//! `width` scales every stage (64 = torchvision); narrower encoders are the CPU presets.
//! `in_channels` is 3 for the depth net and 6 for the pose net (two stacked frames).
use serde::{Deserialize, Serialize};
use tch::nn::{self, ModuleT};
use tch::Tensor;

/// Which ResNet and how wide.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResNetConfig {
    /// 18, 34, 50, 101 or 152. md4all: 18.
    pub layers: u32,
    /// Channels of the stem and of the first stage; the stages double it. torchvision: 64.
    pub width: i64,
}

impl Default for ResNetConfig {
    fn default() -> Self {
        Self { layers: 18, width: 64 }
    }
}

impl ResNetConfig {
    /// Blocks per stage and whether the block is a bottleneck (expansion 4).
    pub fn blocks(&self) -> anyhow::Result<([usize; 4], bool)> {
        Ok(match self.layers {
            18 => ([2, 2, 2, 2], false),
            34 => ([3, 4, 6, 3], false),
            50 => ([3, 4, 6, 3], true),
            101 => ([3, 4, 23, 3], true),
            152 => ([3, 8, 36, 3], true),
            n => return Err(anyhow::anyhow!("ResNet-{n} does not exist (use 18, 34, 50, 101 or 152)")),
        })
    }

    /// Channels of the taps f0…f4 (R18: 64, 64, 128, 256, 512; R50: 64, 256, 512, 1024, 2048).
    pub fn tap_channels(&self) -> [i64; 5] {
        let (_, bottleneck) = self.blocks().expect("validated ResNet depth");
        let e = if bottleneck { 4 } else { 1 };
        let w = self.width;
        [w, w * e, 2 * w * e, 4 * w * e, 8 * w * e]
    }
}

/// A conv without bias, initialised like torchvision (Kaiming normal, fan_out, ReLU).
fn conv(p: &nn::Path, c_in: i64, c_out: i64, k: i64, stride: i64, padding: i64) -> nn::Conv2D {
    let fan_out = (c_out * k * k) as f64;
    let cfg = nn::ConvConfig {
        stride,
        padding,
        bias: false,
        ws_init: nn::Init::Randn { mean: 0.0, stdev: (2.0 / fan_out).sqrt() },
        ..Default::default()
    };
    nn::conv2d(p, c_in, c_out, k, cfg)
}

/// BatchNorm initialised like PyTorch (weight 1, bias 0; tch's default weight is U(0, 1)).
pub fn batch_norm(p: &nn::Path, c: i64) -> nn::BatchNorm {
    let cfg = nn::BatchNormConfig {
        ws_init: nn::Init::Const(1.0),
        bs_init: nn::Init::Const(0.0),
        ..Default::default()
    };
    nn::batch_norm2d(p, c, cfg)
}

#[derive(Debug)]
struct Block {
    convs: Vec<(nn::Conv2D, nn::BatchNorm)>,
    downsample: Option<(nn::Conv2D, nn::BatchNorm)>,
}

impl Block {
    /// A basic block (two 3×3) or a bottleneck (1×1, 3×3 with the stride — v1.5 — and 1×1 ×4).
    fn new(p: &nn::Path, c_in: i64, planes: i64, stride: i64, bottleneck: bool) -> Self {
        let (c_out, convs) = if bottleneck {
            let c_out = planes * 4;
            let convs = vec![
                (conv(&(p / "conv1"), c_in, planes, 1, 1, 0), batch_norm(&(p / "bn1"), planes)),
                (conv(&(p / "conv2"), planes, planes, 3, stride, 1), batch_norm(&(p / "bn2"), planes)),
                (conv(&(p / "conv3"), planes, c_out, 1, 1, 0), batch_norm(&(p / "bn3"), c_out)),
            ];
            (c_out, convs)
        } else {
            let convs = vec![
                (conv(&(p / "conv1"), c_in, planes, 3, stride, 1), batch_norm(&(p / "bn1"), planes)),
                (conv(&(p / "conv2"), planes, planes, 3, 1, 1), batch_norm(&(p / "bn2"), planes)),
            ];
            (planes, convs)
        };
        let downsample = (stride != 1 || c_in != c_out).then(|| {
            let d = p / "downsample";
            (conv(&(&d / 0), c_in, c_out, 1, stride, 0), batch_norm(&(&d / 1), c_out))
        });
        Self { convs, downsample }
    }
}

impl ModuleT for Block {
    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let mut h = x.shallow_clone();
        let last = self.convs.len() - 1;
        for (i, (c, bn)) in self.convs.iter().enumerate() {
            h = h.apply(c).apply_t(bn, train);
            if i < last {
                h = h.relu();
            }
        }
        let identity = match &self.downsample {
            Some((c, bn)) => x.apply(c).apply_t(bn, train),
            None => x.shallow_clone(),
        };
        (h + identity).relu()
    }
}

/// The encoder: stem and four stages, returning the five taps.
#[derive(Debug)]
pub struct ResNet {
    conv1: nn::Conv2D,
    bn1: nn::BatchNorm,
    stages: Vec<Vec<Block>>,
    pub config: ResNetConfig,
}

impl ResNet {
    /// Builds the encoder under `p` (torchvision names directly below it).
    pub fn new(p: &nn::Path, config: ResNetConfig, in_channels: i64) -> anyhow::Result<Self> {
        let (blocks, bottleneck) = config.blocks()?;
        if config.width < 1 {
            return Err(anyhow::anyhow!("ResNet width must be positive, got {}", config.width));
        }
        let w = config.width;
        let expansion = if bottleneck { 4 } else { 1 };
        let conv1 = conv(&(p / "conv1"), in_channels, w, 7, 2, 3);
        let bn1 = batch_norm(&(p / "bn1"), w);
        let mut c_in = w;
        let mut stages = Vec::new();
        for (s, &n) in blocks.iter().enumerate() {
            let planes = w << s;
            let stage_path = p / format!("layer{}", s + 1);
            let stride = if s == 0 { 1 } else { 2 };
            let stage: Vec<Block> = (0..n)
                .map(|i| {
                    let b = Block::new(
                        &(&stage_path / i),
                        c_in,
                        planes,
                        if i == 0 { stride } else { 1 },
                        bottleneck,
                    );
                    c_in = planes * expansion;
                    b
                })
                .collect();
            stages.push(stage);
        }
        Ok(Self { conv1, bn1, stages, config })
    }

    /// Shapes: [B, C_in, H, W] -> taps [B, c_k, H/2^(k+1), W/2^(k+1)] for k = 0…4.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Vec<Tensor> {
        let f0 = x.apply(&self.conv1).apply_t(&self.bn1, train).relu();
        let mut taps = vec![f0.shallow_clone()];
        let mut h = f0.max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        for stage in &self.stages {
            for b in stage {
                h = b.forward_t(&h, train);
            }
            taps.push(h.shallow_clone());
        }
        taps
    }
}
