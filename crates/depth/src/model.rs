//! The depth and pose networks and their checkpoints. Names follow md4all's Lightning
//! checkpoints (docs/design/depth.md §1.2): `depth_model.encoder.encoder.<torchvision name>`,
//! `depth_model.decoder.decoder.<k>…`, `pose_model.encoder.encoder.…`, `pose_model.decoder.net.<k>…`;
//! the supervised AdaBins model keeps the reference's own layout at the root (`encoder.*`,
//! `decoder.*`, `adaptive_bins_layer.*`, `conv_out.*`; see [`crate::adabins`]).
use crate::adabins::AdaBins;
use crate::config::{DepthConfig, ModelConfig};
use crate::decoder::{DepthDecoder, PoseDecoder};
use crate::geometry::{disp_to_depth, transformation_from_parameters};
use crate::resnet::ResNet;
use md4all_runtime::checkpoint::{Checkpoint, CheckpointError};
use std::path::Path;
use tch::nn::{self, VarStore};
use tch::{Device, Tensor};

/// The model kind written into depth checkpoints.
pub const KIND: &str = "md4all-depth";
pub const DEPTH_PREFIX: &str = "depth_model";
pub const POSE_PREFIX: &str = "pose_model";

/// DepthNet: ResNet encoder and the Monodepth2 decoder; outputs the sigmoid disparities.
#[derive(Debug)]
pub struct DepthNet {
    pub encoder: ResNet,
    pub decoder: DepthDecoder,
    pub min_depth: f64,
    pub max_depth: f64,
}

impl DepthNet {
    pub fn new(p: &nn::Path, cfg: &ModelConfig) -> anyhow::Result<Self> {
        let encoder = ResNet::new(&(p / "encoder" / "encoder"), cfg.encoder, 3)?;
        let mut decoder =
            DepthDecoder::new(&(p / "decoder"), cfg.encoder.tap_channels(), cfg.decoder_channels);
        if let Some(d) = cfg.initial_depth {
            // σ with disp_to_depth(σ) = d: the sigmoid of the disparity convs' bias.
            let sigma = (1.0 / d - 1.0 / cfg.max_depth) / (1.0 / cfg.min_depth - 1.0 / cfg.max_depth);
            let sigma = sigma.clamp(1e-4, 1.0 - 1e-4);
            decoder.set_disparity_bias((sigma / (1.0 - sigma)).ln());
        }
        Ok(Self { encoder, decoder, min_depth: cfg.min_depth, max_depth: cfg.max_depth })
    }

    /// Shapes: normalized image [B, 3, H, W] -> σ_s [B, 1, H/2^s, W/2^s], s = 0…3.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Vec<Tensor> {
        self.decoder.forward(&self.encoder.forward_t(x, train))
    }

    /// The scaled inverse depths d_s (what md4all calls "disp") of σ_s.
    pub fn scaled_disparities(&self, sigmas: &[Tensor]) -> Vec<Tensor> {
        sigmas.iter().map(|s| disp_to_depth(s, self.min_depth, self.max_depth).0).collect()
    }
}

/// PoseNet: a 6-channel ResNet and the pose decoder.
#[derive(Debug)]
pub struct PoseNet {
    pub encoder: ResNet,
    pub decoder: PoseDecoder,
}

impl PoseNet {
    pub fn new(p: &nn::Path, cfg: &ModelConfig) -> anyhow::Result<Self> {
        let encoder = ResNet::new(&(p / "encoder" / "encoder"), cfg.pose_encoder, 6)?;
        let mut decoder = PoseDecoder::new(&(p / "decoder"), cfg.pose_encoder.tap_channels()[4], 2);
        if cfg.pose_init == crate::config::PoseInit::Identity {
            decoder.zero_last_layer();
        }
        Ok(Self { encoder, decoder })
    }

    /// Shapes: two normalized frames [B, 3, H, W] -> the 6-vector [B, 6].
    pub fn forward_t(&self, a: &Tensor, b: &Tensor, train: bool) -> Tensor {
        let taps = self.encoder.forward_t(&Tensor::cat(&[a, b], 1), train);
        self.decoder.forward(&taps[4])
    }

    /// The key→ref camera transform [B, 4, 4] for the pair (key, reference) as the config
    /// orders it (md4all: [key, ref] used directly; Monodepth2: temporal order, inverted for a
    /// previous frame).
    pub fn transform(
        &self,
        key: &Tensor,
        reference: &Tensor,
        previous: bool,
        cfg: &ModelConfig,
        train: bool,
    ) -> (Tensor, Tensor) {
        let (v, invert) = if cfg.pose_key_first || !previous {
            (self.forward_t(key, reference, train), false)
        } else {
            (self.forward_t(reference, key, train), true)
        };
        let m = transformation_from_parameters(&v, cfg.pose_parameterization, invert);
        let t = m.narrow(1, 0, 3).select(2, 3);
        (m, t)
    }
}

/// The network that maps an image to depth: the self-supervised Monodepth2 pair's depth net
/// (under `depth_model.*`), or AdaBins (at the root, in the reference's own layout).
#[derive(Debug)]
#[allow(clippy::large_enum_variant)] // one per process: the size does not matter
pub enum DepthModel {
    Monodepth(DepthNet),
    AdaBins(AdaBins),
}

impl DepthModel {
    /// The depth model of `cfg` (AdaBins for `--method supervised`) under `root`.
    pub fn new(root: &nn::Path, cfg: &DepthConfig) -> anyhow::Result<Self> {
        Ok(if cfg.train.method.supervised() {
            Self::AdaBins(AdaBins::new(root, &cfg.model.adabins)?)
        } else {
            Self::Monodepth(DepthNet::new(&(root / DEPTH_PREFIX), &cfg.model)?)
        })
    }

    /// Inverse depth (1/m) of the finest output, eval mode: Monodepth2's scaled disparity of
    /// scale 0 [B, 1, H, W]; AdaBins' 1/D [B, 1, H/2, W/2].
    pub fn disparity(&self, x: &Tensor) -> Tensor {
        match self {
            Self::Monodepth(net) => net.scaled_disparities(&net.forward_t(x, false)).swap_remove(0),
            Self::AdaBins(net) => net.forward_t(x, false).depth.reciprocal(),
        }
    }

    /// Combines the disparity `d` of an image with `flipped`, the flipped-back disparity of its
    /// mirror: md4all/Monodepth2's ramped blend, or AdaBins' plain average of the depths
    /// (docs/design/depth.md §5.1 step 2, §5.4).
    pub fn post_process(&self, d: &Tensor, flipped: &Tensor) -> Tensor {
        match self {
            Self::Monodepth(_) => crate::geometry::flip_post_process(d, flipped),
            Self::AdaBins(_) => ((d.reciprocal() + flipped.reciprocal()) * 0.5).reciprocal(),
        }
    }

    /// The Monodepth2 depth net, if this is one (md4all-DD's teacher must be).
    pub fn monodepth(&self) -> Option<&DepthNet> {
        match self {
            Self::Monodepth(net) => Some(net),
            Self::AdaBins(_) => None,
        }
    }
}

/// Builds a depth model alone (teacher, evaluation) in a fresh VarStore.
pub fn depth_model(cfg: &DepthConfig, device: Device) -> anyhow::Result<(VarStore, DepthModel)> {
    let vs = VarStore::new(device);
    let net = DepthModel::new(&vs.root(), cfg)?;
    Ok((vs, net))
}

/// The resolved config stored in a depth checkpoint.
pub fn checkpoint_config(ck: &Checkpoint) -> Result<DepthConfig, CheckpointError> {
    ck.config()
}

/// A trained depth net loaded for inference (frozen), with its config.
pub struct LoadedDepthNet {
    pub vs: VarStore,
    pub net: DepthModel,
    pub config: DepthConfig,
    pub step: u64,
}

impl LoadedDepthNet {
    pub fn load(path: &Path, device: Device) -> Result<Self, CheckpointError> {
        let ck = Checkpoint::load(path, Some(KIND))?;
        let config = checkpoint_config(&ck)?;
        let (mut vs, net) = depth_model(&config, device).map_err(|cause| CheckpointError::Metadata {
            path: path.into(),
            key: "config".into(),
            cause: format!("{cause:#}"),
        })?;
        // The `depth_model.*` tensors; a full training checkpoint also holds pose and optimizer.
        ck.load_into(&vs)?;
        // Inference and the DD teacher: no gradient ever reaches these weights.
        vs.freeze();
        Ok(Self { vs, net, config, step: ck.step })
    }
}

#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("cannot read encoder weights {path}: {cause}")]
    Read { path: String, cause: String },
    #[error("{path}: lacks '{name}' — is it a torchvision ResNet state dict converted with scripts/convert_torchvision_resnet.py?")]
    Missing { path: String, name: String },
    #[error("{path}: '{name}' has shape {found:?}, the encoder expects {expected:?} (another ResNet depth or width?)")]
    Shape { path: String, name: String, expected: Vec<i64>, found: Vec<i64> },
}

/// Loads a torchvision ResNet state dict (safetensors, torchvision names, `fc.*` and
/// `num_batches_tracked` ignored) into the encoder variables of `vs` under `prefix` (e.g.
/// `depth_model.encoder.encoder`). A 6-channel `conv1` (the pose encoder) gets the RGB filters
/// repeated along the input channels and divided by 2 (docs/design/depth.md §1.1), so two identical
/// frames respond like one. Returns how many tensors were loaded.
pub fn load_torchvision_encoder(path: &Path, vs: &VarStore, prefix: &str) -> Result<usize, WeightsError> {
    let shown = path.display().to_string();
    let bytes =
        std::fs::read(path).map_err(|e| WeightsError::Read { path: shown.clone(), cause: e.to_string() })?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| WeightsError::Read { path: shown.clone(), cause: e.to_string() })?;
    let mut targets: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .filter_map(|(n, t)| n.strip_prefix(&format!("{prefix}.")).map(|s| (s.to_string(), t)))
        .collect();
    targets.sort_by(|a, b| a.0.cmp(&b.0));
    let mut sources = Vec::with_capacity(targets.len());
    for (name, var) in &targets {
        let view =
            st.tensor(name).map_err(|_| WeightsError::Missing { path: shown.clone(), name: name.clone() })?;
        let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        let kind = match view.dtype() {
            safetensors::Dtype::F32 => tch::Kind::Float,
            safetensors::Dtype::F16 => tch::Kind::Half,
            safetensors::Dtype::BF16 => tch::Kind::BFloat16,
            safetensors::Dtype::F64 => tch::Kind::Double,
            d => {
                return Err(WeightsError::Read {
                    path: shown.clone(),
                    cause: format!("'{name}' has dtype {d:?}"),
                })
            }
        };
        let mut t = Tensor::f_from_data_size(view.data(), &shape, kind)
            .map_err(|e| WeightsError::Read { path: shown.clone(), cause: e.to_string() })?
            .to_kind(tch::Kind::Float);
        let expected = var.size();
        if name == "conv1.weight" && shape.len() == 4 && expected.len() == 4 && expected[1] == 2 * shape[1] {
            t = Tensor::cat(&[&t, &t], 1) / 2.0;
        }
        if t.size() != expected {
            return Err(WeightsError::Shape {
                path: shown.clone(),
                name: name.clone(),
                expected,
                found: t.size(),
            });
        }
        sources.push(t);
    }
    tch::no_grad(|| {
        for ((_, var), src) in targets.iter_mut().zip(&sources) {
            var.copy_(&src.to_device(var.device()));
        }
    });
    Ok(targets.len())
}
