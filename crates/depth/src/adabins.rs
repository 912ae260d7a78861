//! AdaBins (docs/design/depth.md §1.6–§1.7, §2.7, §3.5; Bhat et al., "AdaBins: Depth Estimation
//! using Adaptive Bins", CVPR 2021, <https://arxiv.org/abs/2011.14141>):
//! an encoder, the UNet-style `DecoderBN` to H/2, the mini-ViT that predicts adaptive bin widths
//! from its first output token and range-attention maps from the next `n_queries`, and the hybrid
//! regression D = Σ softmax(conv(R))·centres at H/2.
//!
//! The state-dict layout is the reference's (`models/unet_adaptive_bins.py`, `models/miniViT.py`,
//! `models/layers.py`): `encoder.<torchvision ResNet names>` (the reference's EfficientNet would
//! sit under `encoder.original_model.*`; ours is the ResNet of docs/design/depth.md §1.1, see
//! §6.1), `decoder.conv2`, `decoder.up{1..4}._net.{0,1,3,4}`, `decoder.conv3`,
//! `adaptive_bins_layer.patch_transformer.{embedding_convPxP, positional_encodings,
//! transformer_encoder.layers.<k>.{self_attn.in_proj_weight, self_attn.in_proj_bias,
//! self_attn.out_proj, linear1, linear2, norm1, norm2}}`, `adaptive_bins_layer.conv3x3`,
//! `adaptive_bins_layer.regressor.{0,2,4}`, `conv_out.0`.
//!
//! The positional table (docs/design/depth.md §1.7, §6.2): the learned L×E table is kept; with
//! S ≤ L tokens its first S rows are added exactly as the reference does, with S > L it is
//! resampled linearly (align corners) along the token axis to S rows, so any input size works.
//! S < n_queries + 1 is refused with a clear message (the reference would fail inside a
//! convolution).
use crate::decoder::torch_conv;
use crate::resnet::{batch_norm, ResNet, ResNetConfig};
use serde::{Deserialize, Serialize};
use tch::nn;
use tch::{Kind, Tensor};

/// How the regressor's output becomes normalized bin widths (docs/design/depth.md §1.7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BinNorm {
    /// ReLU(y) + 0.1, then divided by the sum (the reference default).
    #[default]
    Linear,
    /// softmax(y).
    Softmax,
    /// σ(y), divided by the sum.
    Sigmoid,
}

/// The AdaBins network. Defaults are the reference's (`n_bins` 256, E = 128, patch 16, 4 heads,
/// 4 layers, feed-forward 1024, L = 500, 1e-3–80 m) on a ResNet-50 encoder, whose 2048-channel
/// bottleneck gives the reference `DecoderBN` widths (2048 → 1024 → 512 → 256 → 128).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdaBinsConfig {
    pub encoder: ResNetConfig,
    /// `DecoderBN`'s `features`; None = the encoder's last tap width.
    pub decoder_features: Option<i64>,
    /// Channels of the decoder output, the mini-ViT's input. 128.
    pub decoder_out: i64,
    /// Transformer width E. 128.
    pub embedding_dim: i64,
    /// Range-attention queries (tokens 1…Q). 128.
    pub n_queries: i64,
    /// Patch size of the embedding conv (kernel = stride). 16.
    pub patch_size: i64,
    pub num_heads: i64,
    pub num_layers: i64,
    pub dim_feedforward: i64,
    /// Transformer dropout (training only). 0.1.
    pub dropout: f64,
    /// Rows L of the learned positional table. 500.
    pub positional_table: i64,
    pub n_bins: i64,
    pub bin_norm: BinNorm,
    pub min_depth: f64,
    pub max_depth: f64,
}

impl Default for AdaBinsConfig {
    fn default() -> Self {
        Self {
            encoder: ResNetConfig { layers: 50, width: 64 },
            decoder_features: None,
            decoder_out: 128,
            embedding_dim: 128,
            n_queries: 128,
            patch_size: 16,
            num_heads: 4,
            num_layers: 4,
            dim_feedforward: 1024,
            dropout: 0.1,
            positional_table: 500,
            n_bins: 256,
            bin_norm: BinNorm::Linear,
            min_depth: 1e-3,
            max_depth: 80.0,
        }
    }
}

impl AdaBinsConfig {
    /// Tokens of an `height`×`width` input: ⌊(H/2)/P⌋·⌊(W/2)/P⌋.
    pub fn tokens(&self, height: i64, width: i64) -> i64 {
        (height / 2 / self.patch_size) * (width / 2 / self.patch_size)
    }

    /// Checks the sizes the network needs, for an input of `height`×`width`.
    pub fn validate(&self, height: i64, width: i64) -> anyhow::Result<()> {
        self.encoder.blocks()?;
        if self.embedding_dim % self.num_heads != 0 {
            return Err(anyhow::anyhow!(
                "AdaBins: the embedding width {} is not divisible by {} heads",
                self.embedding_dim,
                self.num_heads
            ));
        }
        let s = self.tokens(height, width);
        if s < self.n_queries + 1 {
            return Err(anyhow::anyhow!(
                "AdaBins: a {height}×{width} input gives {s} tokens (⌊H/2/{p}⌋·⌊W/2/{p}⌋), fewer than the {} \
                 the mini-ViT needs (1 bins token + {} queries): use a larger input or a smaller patch_size",
                self.n_queries + 1,
                self.n_queries,
                p = self.patch_size
            ));
        }
        if !(self.min_depth > 0.0 && self.max_depth > self.min_depth) {
            return Err(anyhow::anyhow!("AdaBins: bad depth range {}–{} m", self.min_depth, self.max_depth));
        }
        Ok(())
    }
}

/// PyTorch's default Linear init (weight and bias U(±1/√fan_in)).
fn torch_linear(p: nn::Path, c_in: i64, c_out: i64) -> nn::Linear {
    let bound = 1.0 / (c_in as f64).sqrt();
    let init = nn::Init::Uniform { lo: -bound, up: bound };
    nn::linear(p, c_in, c_out, nn::LinearConfig { ws_init: init, bs_init: Some(init), bias: true })
}

/// `UpSampleBN`: bilinear (align corners) to the skip's size, concatenate, then
/// [3×3 conv → BN → LeakyReLU(0.01)] ×2.
#[derive(Debug)]
struct UpSampleBn {
    conv1: nn::Conv2D,
    bn1: nn::BatchNorm,
    conv2: nn::Conv2D,
    bn2: nn::BatchNorm,
}

impl UpSampleBn {
    fn new(p: &nn::Path, c_in: i64, c_out: i64) -> Self {
        let net = p / "_net";
        Self {
            conv1: torch_conv(&(&net / 0), c_in, c_out, 3, 1),
            bn1: batch_norm(&(&net / 1), c_out),
            conv2: torch_conv(&(&net / 3), c_out, c_out, 3, 1),
            bn2: batch_norm(&(&net / 4), c_out),
        }
    }

    fn forward_t(&self, x: &Tensor, skip: &Tensor, train: bool) -> Tensor {
        let (h, w) = (skip.size()[2], skip.size()[3]);
        let up = x.upsample_bilinear2d([h, w], true, None, None);
        Tensor::cat(&[&up, skip], 1)
            .apply(&self.conv1)
            .apply_t(&self.bn1, train)
            .leaky_relu()
            .apply(&self.conv2)
            .apply_t(&self.bn2, train)
            .leaky_relu()
    }
}

/// `DecoderBN` (docs/design/depth.md §1.6) on the taps f0…f4 (H/2 … H/32).
#[derive(Debug)]
pub struct DecoderBn {
    conv2: nn::Conv2D,
    ups: Vec<UpSampleBn>,
    conv3: nn::Conv2D,
}

impl DecoderBn {
    pub fn new(p: &nn::Path, taps: [i64; 5], features: i64, c_out: i64) -> Self {
        // The 1×1 entry conv has padding 1 (a reference quirk: the map grows by 2 px per side,
        // the next block resizes it to the skip anyway).
        let conv2 = torch_conv(&(p / "conv2"), taps[4], features, 1, 1);
        let mut ups = Vec::new();
        let mut c = features;
        for (k, skip) in [taps[3], taps[2], taps[1], taps[0]].into_iter().enumerate() {
            ups.push(UpSampleBn::new(&(p / format!("up{}", k + 1)), c + skip, c / 2));
            c /= 2;
        }
        let conv3 = torch_conv(&(p / "conv3"), c, c_out, 3, 1);
        Self { conv2, ups, conv3 }
    }

    /// Shapes: taps -> [B, c_out, H/2, W/2].
    pub fn forward_t(&self, taps: &[Tensor], train: bool) -> Tensor {
        let mut x = taps[4].apply(&self.conv2);
        for (up, skip) in self.ups.iter().zip([&taps[3], &taps[2], &taps[1], &taps[0]]) {
            x = up.forward_t(&x, skip, train);
        }
        x.apply(&self.conv3)
    }
}

/// `nn.TransformerEncoderLayer` (post-norm, ReLU): x ← LN₁(x + SA(x)); x ← LN₂(x + FF(x)).
#[derive(Debug)]
struct EncoderLayer {
    in_proj_weight: Tensor,
    in_proj_bias: Tensor,
    out_proj: nn::Linear,
    linear1: nn::Linear,
    linear2: nn::Linear,
    norm1: nn::LayerNorm,
    norm2: nn::LayerNorm,
    heads: i64,
    dropout: f64,
}

impl EncoderLayer {
    fn new(p: &nn::Path, e: i64, heads: i64, ff: i64, dropout: f64) -> Self {
        let sa = p / "self_attn";
        // nn.MultiheadAttention: Xavier-uniform in_proj, zero biases.
        let bound = (6.0 / (e + 3 * e) as f64).sqrt();
        let in_proj_weight =
            sa.var("in_proj_weight", &[3 * e, e], nn::Init::Uniform { lo: -bound, up: bound });
        let in_proj_bias = sa.var("in_proj_bias", &[3 * e], nn::Init::Const(0.0));
        let mut out_proj = torch_linear(&sa / "out_proj", e, e);
        if let Some(b) = &mut out_proj.bs {
            let _ = tch::no_grad(|| b.zero_());
        }
        let ln = nn::LayerNormConfig { eps: 1e-5, ..Default::default() };
        Self {
            in_proj_weight,
            in_proj_bias,
            out_proj,
            linear1: torch_linear(p / "linear1", e, ff),
            linear2: torch_linear(p / "linear2", ff, e),
            norm1: nn::layer_norm(p / "norm1", vec![e], ln),
            norm2: nn::layer_norm(p / "norm2", vec![e], ln),
            heads,
            dropout,
        }
    }

    /// Shapes: [S, N, E] -> [S, N, E].
    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        // Shapes from sizes: the batch stays -1 so a traced module takes any batch.
        let (s, _, e) = x.size3().expect("tokens [S, N, E]");
        let hd = e / self.heads;
        let qkv = x.matmul(&self.in_proj_weight.tr()) + &self.in_proj_bias;
        let heads = |t: &Tensor| t.contiguous().view([s, -1, hd]).transpose(0, 1);
        let parts = qkv.chunk(3, -1);
        let q = heads(&parts[0]) * (hd as f64).powf(-0.5);
        let (k, v) = (heads(&parts[1]), heads(&parts[2]));
        let attn = q.bmm(&k.transpose(1, 2)).softmax(-1, Kind::Float).dropout(self.dropout, train);
        let out = attn.bmm(&v).transpose(0, 1).contiguous().view([s, -1, e]).apply(&self.out_proj);
        let x = (x + out.dropout(self.dropout, train)).apply(&self.norm1);
        let ff = x
            .apply(&self.linear1)
            .relu()
            .dropout(self.dropout, train)
            .apply(&self.linear2)
            .dropout(self.dropout, train);
        (x + ff).apply(&self.norm2)
    }
}

/// `PatchTransformerEncoder`: P×P patch embedding, learned positions, the transformer.
#[derive(Debug)]
struct PatchTransformer {
    embedding: nn::Conv2D,
    positional_encodings: Tensor,
    layers: Vec<EncoderLayer>,
}

impl PatchTransformer {
    fn new(p: &nn::Path, cfg: &AdaBinsConfig) -> Self {
        let e = cfg.embedding_dim;
        let embedding = {
            let bound = 1.0 / ((cfg.decoder_out * cfg.patch_size * cfg.patch_size) as f64).sqrt();
            let init = nn::Init::Uniform { lo: -bound, up: bound };
            let c =
                nn::ConvConfig { stride: cfg.patch_size, ws_init: init, bs_init: init, ..Default::default() };
            nn::conv2d(p / "embedding_convPxP", cfg.decoder_out, e, cfg.patch_size, c)
        };
        let positional_encodings =
            p.var("positional_encodings", &[cfg.positional_table, e], nn::Init::Uniform { lo: 0.0, up: 1.0 });
        let layers_path = p / "transformer_encoder" / "layers";
        let layers = (0..cfg.num_layers)
            .map(|k| {
                EncoderLayer::new(&(&layers_path / k), e, cfg.num_heads, cfg.dim_feedforward, cfg.dropout)
            })
            .collect();
        Self { embedding, positional_encodings, layers }
    }

    /// The positional rows for `s` tokens [S, E] (docs/design/depth.md §1.7, §6.2).
    fn positions(&self, s: i64) -> Tensor {
        let l = self.positional_encodings.size()[0];
        if s <= l {
            self.positional_encodings.narrow(0, 0, s)
        } else {
            self.positional_encodings
                .transpose(0, 1)
                .unsqueeze(0)
                .upsample_linear1d([s], true, None)
                .squeeze_dim(0)
                .transpose(0, 1)
        }
    }

    /// Shapes: [N, C, h, w] -> tokens [S, N, E].
    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let emb = x.apply(&self.embedding).flatten(2, -1);
        let s = emb.size()[2];
        let mut t = (emb + self.positions(s).transpose(0, 1).unsqueeze(0)).permute([2, 0, 1]);
        for layer in &self.layers {
            t = layer.forward_t(&t, train);
        }
        t
    }
}

/// `mViT`: bin widths from token 0, range-attention maps from tokens 1…Q.
#[derive(Debug)]
struct MiniVit {
    patch_transformer: PatchTransformer,
    conv3x3: nn::Conv2D,
    regressor: [nn::Linear; 3],
    n_queries: i64,
    norm: BinNorm,
}

impl MiniVit {
    fn new(p: &nn::Path, cfg: &AdaBinsConfig) -> Self {
        let e = cfg.embedding_dim;
        let r = p / "regressor";
        Self {
            patch_transformer: PatchTransformer::new(&(p / "patch_transformer"), cfg),
            conv3x3: torch_conv(&(p / "conv3x3"), cfg.decoder_out, e, 3, 1),
            regressor: [
                torch_linear(&r / 0, e, 256),
                torch_linear(&r / 2, 256, 256),
                torch_linear(&r / 4, 256, cfg.n_bins),
            ],
            n_queries: cfg.n_queries,
            norm: cfg.bin_norm,
        }
    }

    /// Shapes: [N, C, h, w] -> (normalized widths [N, n_bins], range attention [N, Q, h, w]).
    fn forward_t(&self, x: &Tensor, train: bool) -> (Tensor, Tensor) {
        let tgt = self.patch_transformer.forward_t(x, train);
        let s = tgt.size()[0];
        assert!(
            s > self.n_queries,
            "AdaBins: {s} tokens for {} queries + 1 (AdaBinsConfig::validate names the fix)",
            self.n_queries
        );
        let xc = x.apply(&self.conv3x3);
        let head = tgt.get(0);
        let queries = tgt.narrow(0, 1, self.n_queries).permute([1, 0, 2]);
        let (_, _, h, w) = xc.size4().expect("[N, E, h, w]");
        let ram = xc
            .flatten(2, -1)
            .permute([0, 2, 1])
            .bmm(&queries.permute([0, 2, 1]))
            .permute([0, 2, 1])
            .view([-1, self.n_queries, h, w]);
        let y = head
            .apply(&self.regressor[0])
            .leaky_relu()
            .apply(&self.regressor[1])
            .leaky_relu()
            .apply(&self.regressor[2]);
        let widths = match self.norm {
            BinNorm::Linear => {
                let y = y.relu() + 0.1;
                &y / y.sum_dim_intlist(1, true, Kind::Float)
            }
            BinNorm::Softmax => y.softmax(1, Kind::Float),
            BinNorm::Sigmoid => {
                let y = y.sigmoid();
                &y / y.sum_dim_intlist(1, true, Kind::Float)
            }
        };
        (widths, ram)
    }
}

/// What one AdaBins forward pass gives.
#[derive(Debug)]
pub struct AdaBinsOutput {
    /// Normalized widths [N, n_bins] (sum 1).
    pub widths: Tensor,
    /// Bin edges [N, n_bins + 1], from min to max depth.
    pub edges: Tensor,
    /// Bin centres [N, n_bins].
    pub centres: Tensor,
    /// Depth [N, 1, H/2, W/2] in metres.
    pub depth: Tensor,
}

/// Edges and centres of the bins of normalized widths `widths` [N, n_bins] over [min, max]
/// (docs/design/depth.md §1.7): e₀ = min, eᵢ = min + Σ_{j≤i} (max − min)·bⱼ, cᵢ = (eᵢ₋₁ + eᵢ)/2.
pub fn bins(widths: &Tensor, min_depth: f64, max_depth: f64) -> (Tensor, Tensor) {
    let nb = widths.size()[1];
    let w = widths * (max_depth - min_depth);
    let first = widths.narrow(1, 0, 1).ones_like() * min_depth;
    let edges = Tensor::cat(&[&first, &w], 1).cumsum(1, widths.kind());
    let centres = (edges.narrow(1, 0, nb) + edges.narrow(1, 1, nb)) * 0.5;
    (edges, centres)
}

/// `UnetAdaptiveBins`.
#[derive(Debug)]
pub struct AdaBins {
    pub encoder: ResNet,
    pub decoder: DecoderBn,
    vit: MiniVit,
    conv_out: nn::Conv2D,
    pub config: AdaBinsConfig,
}

impl AdaBins {
    /// Builds the network under `p` (`encoder`, `decoder`, `adaptive_bins_layer`, `conv_out`).
    pub fn new(p: &nn::Path, cfg: &AdaBinsConfig) -> anyhow::Result<Self> {
        let encoder = ResNet::new(&(p / "encoder"), cfg.encoder, 3)?;
        let taps = cfg.encoder.tap_channels();
        let features = cfg.decoder_features.unwrap_or(taps[4]);
        if features % 16 != 0 {
            return Err(anyhow::anyhow!("AdaBins: decoder_features {features} must be a multiple of 16"));
        }
        let decoder = DecoderBn::new(&(p / "decoder"), taps, features, cfg.decoder_out);
        let vit = MiniVit::new(&(p / "adaptive_bins_layer"), cfg);
        let conv_out = torch_conv(&(p / "conv_out" / 0), cfg.n_queries, cfg.n_bins, 1, 0);
        Ok(Self { encoder, decoder, vit, conv_out, config: cfg.clone() })
    }

    /// The head after the decoder. Shapes: [N, decoder_out, h, w] -> output at h×w.
    pub fn head_t(&self, decoded: &Tensor, train: bool) -> AdaBinsOutput {
        let (widths, ram) = self.vit.forward_t(decoded, train);
        let p = ram.apply(&self.conv_out).softmax(1, Kind::Float);
        let (edges, centres) = bins(&widths, self.config.min_depth, self.config.max_depth);
        let nb = self.config.n_bins;
        let depth = (p * centres.view([-1, nb, 1, 1])).sum_dim_intlist(1, true, Kind::Float);
        AdaBinsOutput { widths, edges, centres, depth }
    }

    /// Shapes: normalized image [N, 3, H, W] -> output at H/2×W/2.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> AdaBinsOutput {
        let taps = self.encoder.forward_t(x, train);
        self.head_t(&self.decoder.forward_t(&taps, train), train)
    }
}
