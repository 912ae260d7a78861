//! The typed configuration of a depth run: every hyperparameter is a field with md4all's value as
//! its default (docs/design/depth.md §3; the deliberate departures are §6), written into the run's
//! `config.toml` and reloaded with the checkpoint. Presets: [`DepthConfig::md4all`] (the paper:
//! ResNet-18 at 320×576, batch 16, 20 epochs — GPU work), [`DepthConfig::demo`] and
//! [`DepthConfig::tiny`] (narrow CPU presets, docs/design/depth.md §3.7).
use crate::adabins::AdaBinsConfig;
use crate::decoder::DecoderChannels;
use crate::geometry::{Padding, PoseParameterization};
use crate::resnet::ResNetConfig;
use md4all_dataset::augment::{IntrinsicsScaling, JitterConfig, NoiseConfig, PixelArithmetic};
use md4all_dataset::normalize::{DaytimeStats, Normalization};
use md4all_dataset::Condition;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Which model and objective a run trains (docs/design/depth.md §3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Monodepth2 + weak velocity supervision on day-clear samples only.
    Baseline,
    /// md4all-AD: translated keyframes into the depth net with probability `mix`, every loss on
    /// the original easy frames.
    Ad,
    /// md4all-DD: a frozen day-trained teacher on the original image supervises the student on
    /// the mixed one; absRel between their depths is the only loss.
    Dd,
    /// AdaBins on sparse ground truth (docs/design/depth.md §3.5); with `--mix x` supervised
    /// md4all-AD (§3.6): the input is the easy image or its translation, the target always the easy
    /// sample's ground truth.
    Supervised,
}

impl Method {
    pub fn name(&self) -> &'static str {
        match self {
            Self::Baseline => "baseline",
            Self::Ad => "md4all-AD",
            Self::Dd => "md4all-DD",
            Self::Supervised => "supervised",
        }
    }
    /// Whether the method always mixes translations into the depth input (supervised mixes
    /// when its mix probability is above 0: [`TrainConfig::mixes`]).
    pub fn mixes(&self) -> bool {
        matches!(self, Self::Ad | Self::Dd)
    }
    /// Whether the model is AdaBins (trained on ground truth) rather than the Monodepth2 pair.
    pub fn supervised(&self) -> bool {
        matches!(self, Self::Supervised)
    }
}

/// How the disparity of scale s reaches the full resolution (docs/design/depth.md §2.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DisparityUpsampling {
    /// md4all: the scaled disparity d_s, nearest.
    #[default]
    Nearest,
    /// Monodepth2: the sigmoid σ_s, bilinear (align corners false), before disp_to_depth.
    Bilinear,
}

/// How the pose net's last layer starts (`--pose-init`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum PoseInit {
    /// md4all/Monodepth2: PyTorch's default init; the first transform is small but already
    /// points somewhere.
    #[default]
    Torch,
    /// The last 1×1 conv zeroed (weights and bias): every pair starts at the identity
    /// transform and the photometric loss picks the translation's direction. With the default
    /// init that direction comes from the random weights (forward cosine 0.81, −0.72 and −0.55
    /// at the first step of three seeds of the demo preset), and the velocity term lengthens it
    /// wherever it points (docs/experiments/metric-scale.md).
    Identity,
}

/// The networks (docs/design/depth.md §1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Depth encoder. md4all: ResNet-18, width 64.
    pub encoder: ResNetConfig,
    /// Pose encoder (a separate ResNet with a 6-channel input). md4all: ResNet-18, width 64.
    pub pose_encoder: ResNetConfig,
    /// Depth decoder channels. Monodepth2: [16, 32, 64, 128, 256].
    pub decoder_channels: DecoderChannels,
    /// Depth range of disp_to_depth. md4all: 0.1–80 m.
    pub min_depth: f64,
    pub max_depth: f64,
    /// md4all: Euler; Monodepth2: axis-angle.
    pub pose_parameterization: PoseParameterization,
    /// md4all: pose pairs always [key, ref], M used directly. false = Monodepth2's temporal
    /// order ([prev, key] for frame −1, inverted).
    pub pose_key_first: bool,
    /// Start every pixel near this depth (m) by setting the disparity convs' bias; None =
    /// PyTorch's default init (σ ≈ 0.5, i.e. about 0.2 m with the 0.1–80 m range). From 0.2 m
    /// the photometric loss first pulls the pose net's translations towards zero, against the
    /// velocity term, which a 20-epoch GPU run outgrows but a CPU demo of a few hundred steps
    /// does not; the CPU presets start at 10 m.
    #[serde(default)]
    pub initial_depth: Option<f64>,
    /// How the pose net's last layer starts. md4all: torch.
    #[serde(default)]
    pub pose_init: PoseInit,
    /// The supervised model (`--method supervised`).
    #[serde(default)]
    pub adabins: AdaBinsConfig,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            encoder: ResNetConfig::default(),
            pose_encoder: ResNetConfig::default(),
            decoder_channels: DecoderChannels::default(),
            min_depth: crate::geometry::MIN_DEPTH,
            max_depth: crate::geometry::MAX_DEPTH,
            pose_parameterization: PoseParameterization::Euler,
            pose_key_first: true,
            initial_depth: None,
            pose_init: PoseInit::Torch,
            adabins: AdaBinsConfig::default(),
        }
    }
}

/// Loss weights and the conventions where the references differ (docs/design/depth.md §2; each
/// difference is a field whose default is md4all's, §6.10).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// w_ph. 1 (baseline, AD); DD: 0.
    pub photometric_weight: f64,
    /// w_s, divided by 2^s at scale s. 1e-3.
    pub smoothness_weight: f64,
    /// w_v (weak velocity supervision). md4all: 0.02 (PackNet 0.1).
    pub velocity_weight: f64,
    /// Steps over which w_v grows linearly from 0 to `velocity_weight` (step s trains with
    /// w_v·min(1, s/N)); 0 = md4all's full weight from the first step. The velocity term fixes the
    /// translation's length, not its direction: at full weight from the start it can fix the
    /// length before the photometric loss has set a direction, and the pose net stays sideways or
    /// backwards (docs/experiments/metric-scale.md).
    #[serde(default)]
    pub velocity_warmup: u64,
    /// w_sup of the distillation loss (DD). 1.
    pub distillation_weight: f64,
    pub disparity_upsampling: DisparityUpsampling,
    /// Warping padding. md4all: zeros; Monodepth2: border.
    pub padding: Padding,
    /// Epsilon added to the projected z. md4all: 0; Monodepth2: 1e-7.
    pub projection_eps: f64,
    /// The supervised losses (docs/design/depth.md §2.7).
    #[serde(default)]
    pub supervised: SupervisedLoss,
}

/// AdaBins' objective: L = SILog + w_chamfer·chamfer (docs/design/depth.md §2.7).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SupervisedLoss {
    /// α and λ of SILog: α·√(Var(gₑ) + (1 − λ)·mean(gₑ)²). 10, 0.85.
    pub silog_alpha: f64,
    pub silog_lambda: f64,
    /// Weight of the bin-centre chamfer loss. 0.1.
    pub chamfer_weight: f64,
}

impl Default for SupervisedLoss {
    fn default() -> Self {
        Self { silog_alpha: 10.0, silog_lambda: 0.85, chamfer_weight: 0.1 }
    }
}

/// AdaBins' optimisation (docs/design/depth.md §3.5, §6.3): AdamW, one-cycle per iteration with β₁
/// cycling, real encoder/decoder parameter groups, gradient-norm clipping.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SupervisedTraining {
    /// AdamW's decoupled weight decay. 0.1.
    pub weight_decay: f64,
    /// The encoder's max lr = factor × `lr` (docs/design/depth.md §6.3; 1.0 = what the reference
    /// ran). 0.1.
    pub encoder_lr_factor: f64,
    /// One-cycle: warm-up share, start = max/div_factor, end = start/final_div_factor. 0.3, 25, 100.
    pub pct_start: f64,
    pub div_factor: f64,
    pub final_div_factor: f64,
    /// β₁ cycles from `max_momentum` to `base_momentum` at peak lr and back. 0.85, 0.95.
    pub base_momentum: f64,
    pub max_momentum: f64,
    /// Global gradient-norm clip. 0.1.
    pub grad_clip: f64,
}

impl Default for SupervisedTraining {
    fn default() -> Self {
        Self {
            weight_decay: 0.1,
            encoder_lr_factor: 0.1,
            pct_start: 0.3,
            div_factor: 25.0,
            final_div_factor: 100.0,
            base_momentum: 0.85,
            max_momentum: 0.95,
            grad_clip: 0.1,
        }
    }
}

impl LossConfig {
    /// w_v at `step` (1-based), after the warm-up's linear ramp.
    pub fn velocity_weight_at(&self, step: u64) -> f64 {
        match self.velocity_warmup {
            0 => self.velocity_weight,
            n => self.velocity_weight * (step as f64 / n as f64).min(1.0),
        }
    }
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            photometric_weight: 1.0,
            smoothness_weight: 1e-3,
            velocity_weight: 0.02,
            velocity_warmup: 0,
            distillation_weight: 1.0,
            disparity_upsampling: DisparityUpsampling::Nearest,
            padding: Padding::Zeros,
            projection_eps: 0.0,
            supervised: SupervisedLoss::default(),
        }
    }
}

/// How the depth input is normalized (docs/design/depth.md §4). The statistics of `daytime` are
/// md4all's fixed values or computed from the training set (`md4all-data stats`), and are
/// written into the run's config.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum NormalizationMode {
    /// 0.45 / 0.225 (the baseline).
    Dataset,
    /// Day or night statistics by the (target) condition label (md4all-AD/-DD).
    Daytime,
    /// ImageNet's per-channel statistics (AdaBins, docs/design/depth.md §4.1).
    Imagenet,
    /// Each image by its own mean and (unbiased) std over all pixels and channels: md4all's
    /// `Image` mode, which its `test_simple.py` uses where the daytime is unknown.
    Image,
}

/// Where the horizontal flip augmentation happens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FlipMode {
    /// md4all (`trainer.py`, `depth_estimation`): one draw per batch; the depth net's input is
    /// flipped and its outputs flipped back, so warping, the pose net and the teacher always see
    /// the original geometry.
    DepthInput,
    /// Monodepth2-style, per sample: every frame of the sample is mirrored (the pose net sees the
    /// mirrored pair) and cx becomes W − 1 − cx.
    Sample,
}

/// BatchNorm of md4all-DD's frozen teacher.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TeacherBatchNorm {
    /// md4all: the teacher is a submodule of the training module, so it runs in train mode:
    /// batch statistics (its running statistics are updated and never used).
    Train,
    /// The teacher's running statistics, as at inference.
    Eval,
}

/// The normalization of md4all-DD's teacher input (the original day keyframe).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TeacherNormalization {
    /// md4all (`losses/SupervisedLoss.py`): the teacher is built from the DD run's config, so
    /// the student's normalization with the sample's own (day) label.
    Student,
    /// The normalization recorded in the teacher checkpoint's own config.
    Own,
}

/// Serde defaults of the fields added for md4all parity: the behaviour of configs written before
/// them, so an older run resumes (and an older checkpoint loads) as it was trained.
mod earlier {
    use super::*;
    pub fn flip() -> FlipMode {
        FlipMode::Sample
    }
    pub fn teacher_bn() -> TeacherBatchNorm {
        TeacherBatchNorm::Eval
    }
    pub fn teacher_normalization() -> TeacherNormalization {
        TeacherNormalization::Own
    }
    pub fn accumulate() -> usize {
        1
    }
    pub fn drop_last() -> bool {
        true
    }
    pub fn intrinsics_scaling() -> IntrinsicsScaling {
        IntrinsicsScaling::PixelCentre
    }
    pub fn arithmetic() -> PixelArithmetic {
        PixelArithmetic::Float
    }
}

/// The training recipe (docs/design/depth.md §3.1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub method: Method,
    /// Network input size. md4all nuScenes: 320×576.
    pub height: u32,
    pub width: u32,
    /// md4all: 16.
    pub batch_size: usize,
    /// md4all: 20.
    pub epochs: u64,
    /// The conditions of the training manifest a run trains on (rows of other conditions are
    /// left out). md4all: day-clear; supervised AdaBins on all weathers: e.g. day-clear, day-rain.
    #[serde(default = "day_clear_only")]
    pub conditions: Vec<Condition>,
    /// Each epoch lists the training set this many times (md4all `TRAINING.REPEAT` = 2).
    pub epoch_repeat: usize,
    /// Adam, both groups (depth, pose). md4all: 2e-4.
    pub lr: f64,
    /// StepLR at each epoch end: ×`lr_gamma` every `lr_step_epochs`. md4all: 5, 0.5.
    pub lr_step_epochs: u64,
    pub lr_gamma: f64,
    /// Probability x that the depth input is a translation (AD, DD). md4all nuScenes: 0.66.
    pub mix_probability: f64,
    /// Conditions whose translations the mixer may pick. md4all nuScenes: night, day-rain.
    pub mix_conditions: Vec<Condition>,
    pub normalization: NormalizationMode,
    /// Colour jitter (p = 1, ±0.2, hue ±0.05), one draw per sample.
    pub jitter: Option<JitterConfig>,
    /// Noise on the network inputs. md4all: 0.005 + 0.045·N(0, 1) with p = 0.5 for md4all-AD
    /// and -DD on nuScenes; p = 0 for its baselines and on RobotCar.
    pub noise: NoiseConfig,
    /// Horizontal flip probability. 0.5.
    pub flip_probability: f64,
    /// md4all: depth-input (per batch, outputs flipped back); sample (per sample, all frames).
    #[serde(default = "earlier::flip")]
    pub flip: FlipMode,
    /// The last, smaller batch of an epoch is trained on (md4all's DataLoader keeps it) or
    /// dropped. md4all: false.
    #[serde(default = "earlier::drop_last")]
    pub drop_last: bool,
    /// Micro-batches per step: the batch is split into this many equal parts, each forward and
    /// backward on its own (with its own BatchNorm statistics), and the step takes the mean of
    /// their gradients, as data-parallel ranks do with their shares (docs/design/toolkit.md §5).
    /// 1: the whole batch at once (md4all).
    #[serde(default = "earlier::accumulate")]
    pub accumulate: usize,
    /// How the intrinsics follow the crop and resize to the network size. md4all: md4all
    /// (K·scale, no half-pixel term); pixel-centre.
    #[serde(default = "earlier::intrinsics_scaling")]
    pub intrinsics_scaling: IntrinsicsScaling,
    /// The arithmetic of the jitter and the noise. md4all: pil8 (its augmentations run on 8-bit
    /// PIL images); float.
    #[serde(default = "earlier::arithmetic")]
    pub pixel_arithmetic: PixelArithmetic,
    /// md4all-DD's teacher BatchNorm. md4all: train (batch statistics); eval.
    #[serde(default = "earlier::teacher_bn")]
    pub teacher_bn: TeacherBatchNorm,
    /// md4all-DD's teacher input normalization. md4all: student (the DD run's normalization, by
    /// the original sample's label); own (the teacher checkpoint's).
    #[serde(default = "earlier::teacher_normalization")]
    pub teacher_normalization: TeacherNormalization,
    pub seed: u64,
    /// Metrics every N steps, depth grids every M, a checkpoint every K (and at the end).
    pub log_every: u64,
    pub sample_every: u64,
    pub checkpoint_every: u64,
    /// Loader threads (see `LoaderConfig::workers`); 0 = the global pool.
    pub workers: usize,
    /// How the loader brings frames to the network size (`LoaderConfig::reduction`). md4all:
    /// none.
    #[serde(default)]
    pub reduction: md4all_dataset::augment::Reduction,
    /// The day and night statistics of `daytime` normalization. md4all: its fixed nuScenes
    /// values (day 0.4130/0.2093, night 0.1652/0.1728; RobotCar's are `DaytimeStats::robotcar`);
    /// none = computed from the training set (with its translations) when the run is created
    /// (the CPU presets, whose synthetic world is not nuScenes).
    #[serde(default)]
    pub daytime_stats: Option<DaytimeStats>,
    /// The supervised recipe (`--method supervised`); `lr` is its max lr.
    #[serde(default)]
    pub supervised: SupervisedTraining,
}

fn day_clear_only() -> Vec<Condition> {
    vec![Condition::DayClear]
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            method: Method::Baseline,
            height: 320,
            width: 576,
            batch_size: 16,
            epochs: 20,
            conditions: day_clear_only(),
            epoch_repeat: 2,
            lr: 2e-4,
            lr_step_epochs: 5,
            lr_gamma: 0.5,
            mix_probability: 0.66,
            mix_conditions: vec![Condition::Night, Condition::DayRain],
            normalization: NormalizationMode::Dataset,
            jitter: Some(JitterConfig::default()),
            noise: NoiseConfig { probability: 0.0, ..NoiseConfig::default() },
            flip_probability: 0.5,
            flip: FlipMode::DepthInput,
            drop_last: false,
            accumulate: 1,
            intrinsics_scaling: IntrinsicsScaling::Md4all,
            pixel_arithmetic: PixelArithmetic::Pil8,
            teacher_bn: TeacherBatchNorm::Train,
            teacher_normalization: TeacherNormalization::Student,
            seed: 42,
            log_every: 50,
            sample_every: 500,
            checkpoint_every: 2000,
            workers: 0,
            reduction: md4all_dataset::augment::Reduction::None,
            daytime_stats: Some(DaytimeStats::nuscenes()),
            supervised: SupervisedTraining::default(),
        }
    }
}

impl TrainConfig {
    /// The normalization of the network inputs (docs/design/depth.md §4).
    pub fn input_normalization(&self) -> Normalization {
        match (self.normalization, self.daytime_stats) {
            (NormalizationMode::Daytime, Some(stats)) => Normalization::Daytime { stats },
            (NormalizationMode::Daytime, None) => Normalization::Daytime { stats: DaytimeStats::nuscenes() },
            (NormalizationMode::Dataset, _) => Normalization::Dataset,
            (NormalizationMode::Imagenet, _) => Normalization::Imagenet,
            (NormalizationMode::Image, _) => Normalization::Image,
        }
    }

    /// Whether the loader mixes translations into the depth input: always in AD and DD, in
    /// supervised training when the mix probability is above 0 (supervised md4all-AD).
    pub fn mixes(&self) -> bool {
        self.method.mixes() || (self.method.supervised() && self.mix_probability > 0.0)
    }
}

/// What a run trains on.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// The easy training manifest (day-clear samples with prev/next frames).
    pub train: PathBuf,
    /// Translation sources for AD/DD: translation manifests, `COND=FOLDER`, or `oracle` (the
    /// translations the manifest embeds, e.g. the synthetic world's physically rendered twins).
    #[serde(default)]
    pub translations: Vec<String>,
    /// md4all-DD's frozen teacher (a baseline checkpoint).
    #[serde(default)]
    pub teacher: Option<PathBuf>,
    /// A torchvision ResNet state dict (safetensors) for both encoders; none = from scratch.
    #[serde(default)]
    pub encoder_weights: Option<PathBuf>,
}

/// A whole depth configuration: networks, losses, training, data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthConfig {
    pub model: ModelConfig,
    pub loss: LossConfig,
    pub train: TrainConfig,
    #[serde(default)]
    pub data: DataConfig,
}

impl DepthConfig {
    /// The paper's recipe (md4all on nuScenes): ResNet-18 at 320×576, batch 16, 20 epochs.
    pub fn md4all() -> Self {
        Self {
            model: ModelConfig::default(),
            loss: LossConfig::default(),
            train: TrainConfig::default(),
            data: DataConfig::default(),
        }
    }

    /// The CPU demo: ResNet-18 at width 16 on 64×192 frames, batch 4.
    pub fn demo() -> Self {
        let mut c = Self::md4all();
        c.model.encoder.width = 16;
        c.model.pose_encoder.width = 16;
        c.model.initial_depth = Some(10.0);
        c.train.height = 64;
        c.train.width = 192;
        c.train.batch_size = 4;
        c.train.epochs = 30;
        c.train.epoch_repeat = 1;
        c.train.lr = 5e-4;
        c.train.lr_step_epochs = 10;
        c.train.log_every = 10;
        c.train.sample_every = 100;
        c.train.checkpoint_every = 200;
        c.train.workers = 1;
        // The synthetic world is not nuScenes: its statistics are computed.
        c.train.daytime_stats = None;
        c.model.adabins = AdaBinsConfig {
            encoder: ResNetConfig { layers: 18, width: 16 },
            decoder_features: None,
            decoder_out: 32,
            embedding_dim: 32,
            n_queries: 32,
            patch_size: 4,
            num_heads: 4,
            num_layers: 2,
            dim_feedforward: 128,
            n_bins: 64,
            ..AdaBinsConfig::default()
        };
        c
    }

    /// Tests: width 8 on 64×96 frames, batch 2.
    pub fn tiny() -> Self {
        let mut c = Self::demo();
        c.model.encoder.width = 8;
        c.model.pose_encoder.width = 8;
        c.model.decoder_channels = DecoderChannels([8, 8, 16, 16, 32]);
        c.train.height = 64;
        c.train.width = 96;
        c.train.batch_size = 2;
        c.train.epochs = 1;
        c.train.log_every = 1;
        c.train.sample_every = 2;
        c.train.checkpoint_every = 2;
        c.model.adabins.encoder.width = 8;
        c.model.adabins.decoder_out = 16;
        c.model.adabins.embedding_dim = 16;
        c.model.adabins.n_queries = 16;
        c.model.adabins.dim_feedforward = 32;
        c.model.adabins.n_bins = 32;
        c
    }

    pub fn preset(name: &str) -> anyhow::Result<Self> {
        match name {
            "md4all" => Ok(Self::md4all()),
            "demo" => Ok(Self::demo()),
            "tiny" => Ok(Self::tiny()),
            other => Err(anyhow::anyhow!("unknown depth preset '{other}' (md4all, demo, tiny)")),
        }
    }

    /// Sets the method and what md4all's configs set with it: the baseline normalizes by the
    /// dataset statistics without noise (`config/config.py`), AD and DD by daytime with noise at
    /// p = 0.5 (`train_md4allDDa_nuscenes.yaml`), DD trains on the distillation loss alone.
    pub fn with_method(mut self, method: Method) -> Self {
        self.train.method = method;
        match method {
            Method::Baseline => {
                self.train.normalization = NormalizationMode::Dataset;
                self.train.noise.probability = 0.0;
            }
            Method::Ad => {
                self.train.normalization = NormalizationMode::Daytime;
                self.train.noise.probability = 0.5;
            }
            Method::Dd => {
                self.train.normalization = NormalizationMode::Daytime;
                self.train.noise.probability = 0.5;
                self.loss.photometric_weight = 0.0;
                self.loss.smoothness_weight = 0.0;
                self.loss.velocity_weight = 0.0;
                self.loss.distillation_weight = 1.0;
            }
            Method::Supervised => {
                // AdaBins (docs/design/depth.md §3.5: ImageNet normalization, no noise for
                // supervised models); no mixing unless `--mix` asks for supervised md4all-AD,
                // which translates to rain (§3.6).
                self.train.normalization = NormalizationMode::Imagenet;
                self.train.noise.probability = 0.0;
                // AdaBins flips the image and its ground truth together.
                self.train.flip = FlipMode::Sample;
                self.train.lr = 3.57e-4;
                self.train.mix_probability = 0.0;
                self.train.mix_conditions = vec![Condition::DayRain];
            }
        }
        self
    }

    /// Checks what a config must satisfy before anything is built.
    pub fn validate(&self) -> anyhow::Result<()> {
        self.model.encoder.blocks()?;
        self.model.pose_encoder.blocks()?;
        let (h, w) = (self.train.height, self.train.width);
        if h % 32 != 0 || w % 32 != 0 || h < 64 || w < 64 {
            return Err(anyhow::anyhow!(
                "the input size {h}×{w} must be a multiple of 32 and at least 64 in both sides \
                 (the decoder pads the 1/32 map by reflection, which needs 2 pixels)"
            ));
        }
        if !(self.train.lr > 0.0 && self.train.lr.is_finite()) || self.train.batch_size == 0 {
            return Err(anyhow::anyhow!(
                "the learning rate ({}) must be a positive number and the batch ({}) at least 1",
                self.train.lr,
                self.train.batch_size
            ));
        }
        let t = &self.train;
        if t.log_every == 0 || t.sample_every == 0 || t.checkpoint_every == 0 {
            return Err(anyhow::anyhow!(
                "log_every ({}), sample_every ({}) and checkpoint_every ({}) must be at least 1 step",
                t.log_every,
                t.sample_every,
                t.checkpoint_every
            ));
        }
        let k = self.train.accumulate;
        if k == 0 || !self.train.batch_size.is_multiple_of(k) {
            return Err(anyhow::anyhow!(
                "the batch ({}) must split into --accumulate {k} equal micro-batches",
                self.train.batch_size
            ));
        }
        if !(0.0..=1.0).contains(&self.train.mix_probability) {
            return Err(anyhow::anyhow!("mix probability {} is not in [0, 1]", self.train.mix_probability));
        }
        if !(0.0..=1.0).contains(&self.train.noise.probability) {
            return Err(anyhow::anyhow!(
                "noise probability {} is not in [0, 1]",
                self.train.noise.probability
            ));
        }
        if self.model.min_depth <= 0.0 || self.model.max_depth <= self.model.min_depth {
            return Err(anyhow::anyhow!(
                "bad depth range {}–{} m",
                self.model.min_depth,
                self.model.max_depth
            ));
        }
        if self.train.conditions.is_empty() {
            return Err(anyhow::anyhow!("train.conditions is empty: name the conditions to train on"));
        }
        if self.train.method.supervised() {
            self.model.adabins.validate(h as i64, w as i64)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_step_intervals_and_uneven_micro_batches_are_refused() {
        assert!(DepthConfig::tiny().validate().is_ok());
        let mut c = DepthConfig::tiny();
        c.train.checkpoint_every = 0;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("checkpoint_every (0) must be at least 1"), "{e}");
        let mut c = DepthConfig::tiny();
        c.train.accumulate = 3;
        assert!(c.validate().unwrap_err().to_string().contains("--accumulate 3"));
    }

    #[test]
    fn the_velocity_weight_ramps_over_its_warm_up() {
        let mut l = LossConfig { velocity_weight: 0.1, ..LossConfig::default() };
        assert_eq!(l.velocity_weight_at(1), 0.1, "no warm-up: full weight from step 1");
        l.velocity_warmup = 200;
        // 0.1 · s/200 for s = 1, 50, 200, 201, 1000.
        for (s, w) in [(1, 0.0005), (50, 0.025), (200, 0.1), (201, 0.1), (1000, 0.1)] {
            assert!((l.velocity_weight_at(s) - w).abs() < 1e-12, "step {s}: {}", l.velocity_weight_at(s));
        }
    }
}
