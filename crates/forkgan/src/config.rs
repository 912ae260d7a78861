//! ForkGAN's typed config (docs/design/forkgan.md §5): every hyper-parameter a serde field, its
//! default set by the preset, grouped in parts ([`NetConfig`], [`LossConfig`], [`TrainConfig`],
//! [`ImageConfig`], [`LogConfig`]). The resolved config is written into the run folder and every
//! checkpoint, and `translate` and `--resume` read it back, so a checkpoint never runs with another
//! architecture. The flat form (every field at the top level, as older run folders and checkpoints
//! hold it) still reads ([`ForkGanConfig`], docs/design/forkgan.md §5.2).
use anyhow::bail;
use md4all_dataset::augment::Crop;
use serde::{Deserialize, Serialize};

/// How the residual blocks pad before their two 3×3 convs (docs/design/forkgan.md §1.1). With
/// dilation d: `reflect` pads d + 1 before the first conv and d − 1 before the second (the port,
/// d = 2: 3 and 1; the map grows by 2 and shrinks back); `zeros` pads d and d inside the convs
/// (TF SAME, d = 1: 1 and 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResPadding {
    Reflect,
    Zeros,
}

/// The decoders' ×2 up-sampling stages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Upsample {
    /// Bilinear ×2 (align_corners false), reflect-pad 1, 3×3 conv (the port).
    Bilinear,
    /// 3×3 transposed conv, stride 2, padding 1, output padding 1 (TF "SAME" `deconv2d`).
    Transposed,
}

/// Normalization of the generator's or the discriminators' convs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Norm {
    /// No norm layer. In the generator every conv is then demodulated (docs/design/forkgan.md
    /// §1.2), as the port's `--norm none`.
    None,
    /// Instance norm with a learnable scale (init N(1, 0.02)) and offset (init 0), ε 1e-5, after
    /// every conv but a network's last (TF `instance_norm`); convs have no bias.
    Instance,
}

/// Initialization of conv and transposed-conv weights (biases start at 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightInit {
    /// N(0, 0.02) (the port's `init_weights('normal')`).
    Normal,
    /// N(0, 0.02) truncated at 2σ (TF `truncated_normal_initializer`).
    TruncatedNormal,
}

/// The image discriminators' architecture (docs/design/forkgan.md §2.2, §2.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DiscArch {
    /// The port's `msN`: `disc_scales` PatchGANs (n_layers 3) on an average-pooled pyramid.
    PatchGan,
    /// TF's crossing discriminator over `disc_scales` bicubic scales, width ndf/n_d.
    Crossing,
}

/// How per-scale (or per-domain) terms are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reduction {
    Sum,
    Mean,
}

/// The domain classifier on latent codes (docs/design/forkgan.md §2.4): its layers, reduction
/// and label sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClassifierForm {
    /// The port's `DomainClassifier`: 1 logit, mean over channel and height (one logit per
    /// column), appearance labels (which encoder made the latent), ¼ Σ over four latents for G.
    Port,
    /// TF's `domain_agnostic_classifier`: 2 logits, mean over batch and space, one-hot content
    /// labels; the generator term ½[BCE(C(z̃_y), X) + BCE(C(z̃_x), Y)].
    Tf,
}

/// The learning-rate schedule over `n_epochs` + `n_epochs_decay` epochs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrScheduleKind {
    /// The port's rule: constant for `n_epochs`, then 1 − max(0, e + 1 − n_epochs)/(n_epochs_decay + 1).
    Linear,
    /// TF's rule with epoch_step = `n_epochs` and E = `n_epochs + n_epochs_decay`: constant while
    /// e < epoch_step, then lr·(E − e)/(E − epoch_step).
    TfLinear,
}

/// What one epoch is, in steps of one batch from each domain (docs/design/forkgan.md §4.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpochLength {
    /// max(|X|, |Y|)/batch (CycleGAN's unaligned loader, the port).
    Longer,
    /// min(|X|, |Y|)/batch (TF).
    Shorter,
}

/// Which decoder gets the latent noise (σ = `noise_std`, before and after its first residual block).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NoiseBranch {
    /// The port (md4all): its `model_rec`, the translation decoder, in training and at inference
    /// alike (the translations md4all trained its depth models on were made with it). So the
    /// translations and the cycle images are noisy, the reconstructions and refinements clean.
    Translation,
    /// The TF original: the reconstruction decoder, so the reconstructions and refinements.
    Reconstruction,
}

/// When the port's GradScaler updates its scale under `amp`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AmpUpdate {
    /// The port: after each of its five optimizer steps (G, the three discriminator kinds, the
    /// classifier), so an inf in one step lowers the scale for the next, and the growth interval
    /// counts optimizer steps.
    PerOptimizer,
    /// Once per iteration, after all five steps.
    PerIteration,
}

/// Serde defaults of the fields added for md4all parity: what checkpoints written before them were
/// trained with, so their configs still read back (and resume) unchanged.
mod earlier {
    use super::*;
    pub fn noise_branch() -> NoiseBranch {
        NoiseBranch::Reconstruction
    }
    pub fn amp_update() -> AmpUpdate {
        AmpUpdate::PerIteration
    }
}

/// Defaults of the fields added after the first md4all checkpoints were written: the md4all
/// preset's values, so those checkpoints' configs still read back (and compare) unchanged.
mod md4all_default {
    use super::*;
    pub fn res_dilation() -> i64 {
        2
    }
    pub fn res_padding() -> ResPadding {
        ResPadding::Reflect
    }
    pub fn upsample() -> Upsample {
        Upsample::Bilinear
    }
    pub fn norm() -> Norm {
        Norm::None
    }
    pub fn init() -> WeightInit {
        WeightInit::Normal
    }
    pub fn n_d() -> i64 {
        1
    }
    pub fn disc_arch() -> DiscArch {
        DiscArch::PatchGan
    }
    pub fn disc_norm() -> Norm {
        Norm::None
    }
    pub fn sum() -> Reduction {
        Reduction::Sum
    }
    pub fn classifier() -> ClassifierForm {
        ClassifierForm::Port
    }
    pub fn lr_schedule() -> LrScheduleKind {
        LrScheduleKind::Linear
    }
    pub fn epoch_length() -> EpochLength {
        EpochLength::Longer
    }
}

/// A whole ForkGAN configuration, in parts: the networks ([`NetConfig`]), the objective
/// ([`LossConfig`]), the optimization ([`TrainConfig`]), the training images ([`ImageConfig`]) and
/// the outputs ([`LogConfig`]), plus the preset's name and the run's seed. Written as TOML, each
/// part is a table (`[net]`, `[loss]`, `[train]`, `[image]`, `[log]`).
///
/// Older run folders and checkpoints list every field at the top level (the flat form), and
/// `--config` files may too: a field's name is the same in both forms, and reading moves each flat
/// field into its part (docs/design/forkgan.md §5.2). A name that no part has is refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "toml::Table")]
pub struct ForkGanConfig {
    /// The preset these values started from (`md4all`, `official`, or a narrow CPU preset).
    pub preset: String,
    /// Seeds the run: weight init, the loaders' order and augmentation, the pools, the noise.
    pub seed: u64,
    pub net: NetConfig,
    pub loss: LossConfig,
    pub train: TrainConfig,
    pub image: ImageConfig,
    pub log: LogConfig,
}

/// The networks: the two fork generators, the image discriminators and the latent domain
/// classifier (docs/design/forkgan.md §1, §2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetConfig {
    /// Generator base width. 64.
    pub ngf: i64,
    /// Discriminator base width. 64 (under `official` split over the n_d copies: 32 each).
    pub ndf: i64,
    /// Residual blocks of a resnet_9blocks generator: ⌈n/2⌉ in the encoder, ⌊n/2⌋ per decoder. 9.
    pub n_blocks: i64,
    /// Dilation of both residual-block convs. md4all: 2, official: 1.
    #[serde(default = "md4all_default::res_dilation")]
    pub res_dilation: i64,
    /// Residual-block padding. md4all: reflect (3, 1), official: zeros (1, 1).
    #[serde(default = "md4all_default::res_padding")]
    pub res_padding: ResPadding,
    /// Decoder up-sampling. md4all: bilinear, official: transposed.
    #[serde(default = "md4all_default::upsample")]
    pub upsample: Upsample,
    /// Generator norm. md4all: none (demodulated convs), official: instance (affine). Conv
    /// biases follow from it: none anywhere, except (norm none, the port's layout) the
    /// reconstruction decoder's final 7×7.
    #[serde(default = "md4all_default::norm")]
    pub norm: Norm,
    /// Weight init of every network. md4all: normal, official: truncated_normal.
    #[serde(default = "md4all_default::init")]
    pub init: WeightInit,
    /// Latent noise σ before and after the first residual block of the `noise_branch` decoder. 0.02.
    pub noise_std: f64,
    /// Which decoder the latent noise goes into. md4all (the port): translation; official (TF):
    /// reconstruction.
    #[serde(default = "earlier::noise_branch")]
    pub noise_branch: NoiseBranch,
    /// With `noise_branch = "translation"`: translate at inference with the noise too, as the port
    /// does (md4all's translated training sets were made so). Off: inference draws no random
    /// numbers, the same input always gives the same translation. Default off.
    #[serde(default)]
    pub inference_noise: bool,
    /// Our departure from both references, off in every preset: the translation decoder
    /// predicts a change to its input image in tanh's pre-activation space,
    /// t = tanh(d + gain·atanh(0.99·x) + offset) instead of t = tanh(d), with a per-channel gain
    /// and offset (`model_skip.weight`, `.bias`) that a new run starts at the tone match of its
    /// two training sets (up to 1,024 images of each), and the decoder's final conv plain and
    /// started at zero, so a new translator is exactly that tone curve and d grows from 0. So
    /// the scene's fine structure need not pass the ¼-size latent (a global skip, as in
    /// EnlightenGAN). The reconstruction decoders keep the plain form, so the encoder still has
    /// to encode the scene. The port has no skip: such checkpoints do not convert to it.
    #[serde(default)]
    pub translation_residual: bool,
    /// Discriminator scales. md4all: 3 (PatchGAN pyramid), official: 2 (crossing).
    pub disc_scales: i64,
    /// Independent copies of each of the 6 image discriminators, each ndf/n_d wide, all fed
    /// from the kind's one pool. md4all: 1, official: 2 (12 networks).
    #[serde(default = "md4all_default::n_d")]
    pub n_d: i64,
    /// md4all: patch_gan, official: crossing.
    #[serde(default = "md4all_default::disc_arch")]
    pub disc_arch: DiscArch,
    /// Discriminator norm. md4all: none, official: instance (every layer but the heads).
    #[serde(default = "md4all_default::disc_norm")]
    pub disc_norm: Norm,
    /// The domain classifier's layers, reduction and label sets. md4all: port, official: tf.
    #[serde(default = "md4all_default::classifier")]
    pub classifier: ClassifierForm,
}

/// The objective: the loss weights and how the terms are combined (docs/design/forkgan.md §3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// λ of the cycle L1. 10.
    pub lambda_cycle: f64,
    /// λ of the reconstruction L1. 10.
    pub lambda_rec: f64,
    /// λ of the channel-mean perceptual L1 on latents. md4all (port): 20, official: 1.
    pub lambda_perc: f64,
    /// λ of the domain-classifier adversarial term. 1.
    pub lambda_cls: f64,
    /// λ of the identity L1 (CycleGAN form, × λ_cycle). 0 (off).
    pub lambda_identity: f64,
    /// With `translation_residual` (our departure, 0 in every preset): λ of the L1 between each
    /// translation of a real image and its input's tone match alone, tanh(gain·atanh(0.99·x) +
    /// offset) detached. The translation then stays at the global tone curve wherever the
    /// discriminators do not pay for a change, and a large painted area (a lit facade, a glowing
    /// sky) costs in proportion to its size. 0 (off).
    #[serde(default)]
    pub lambda_change: f64,
    /// Our departure, 0 in the paper presets: λ of the saturation guard, the mean of
    /// relu(|a| − 3) over every generator output's pre-tanh activation a (translations,
    /// reconstructions, cycles, refinements). Without normalization a decoder's activations can
    /// jump so far that its tanh output is one flat colour (the night reconstruction went black
    /// within 110 demo steps), its gradient vanishes and Adam's long memory of earlier gradients
    /// keeps it dead. The guard is 0 while |a| ≤ 3 (|tanh a| ≤ 0.995) and pulls a saturated
    /// output back at a rate that does not vanish. 0 (off).
    #[serde(default)]
    pub lambda_saturation: f64,
    /// Whether the perceptual loss and the classifier see the noisy latent z ⊕ ν (TF) instead of
    /// the clean one (the port); docs/design/forkgan.md §1.3. md4all: false, official: true.
    #[serde(default)]
    pub losses_on_noisy_latent: bool,
    /// The LSGAN terms over a discriminator's scales. md4all: sum (port), official: mean (TF).
    #[serde(default = "md4all_default::sum")]
    pub disc_scale_reduction: Reduction,
    /// The generator's adversarial terms over the two domains of a kind. md4all: sum (the port's
    /// plain sum of 6), official: mean (TF's ½ per kind).
    #[serde(default = "md4all_default::sum")]
    pub adv_domain_reduction: Reduction,
}

/// The optimization: Adam, the learning-rate schedule, what an epoch is, batches, history pools
/// and mixed precision (docs/design/forkgan.md §4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Adam learning rate. md4all (port README with --norm none): 1e-4, official: 2e-4.
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    /// Adam ε. md4all (the port): 1e-4, official: 1e-8.
    pub adam_eps: f64,
    /// md4all: linear, official: tf_linear.
    #[serde(default = "md4all_default::lr_schedule")]
    pub lr_schedule: LrScheduleKind,
    /// The port steps its scheduler at the start of every epoch, so the k-th epoch (from 1) runs
    /// at the schedule's value for k and the last one at lr 0; false evaluates it at k − 1 (TF's
    /// 0-based loop). md4all: true, official: false.
    #[serde(default)]
    pub lr_stepped_at_epoch_start: bool,
    /// Epochs at the constant rate, then epochs of decay. 10 + 10 (official: epoch_step 10, E 20).
    pub n_epochs: u64,
    pub n_epochs_decay: u64,
    /// md4all: longer, official: shorter.
    #[serde(default = "md4all_default::epoch_length")]
    pub epoch_length: EpochLength,
    /// History pool per image kind and domain (6 pools; the n_d copies of a kind share its
    /// pool; TF's one pool for all kinds is not reproduced). 50.
    pub pool_size: usize,
    pub batch_size: usize,
    /// fp16 autocast with dynamic loss scaling (`--amp`, the port's `--amp`): the forward passes
    /// run in mixed precision, each loss is scaled before backward and unscaled before its
    /// optimizer's step, and a step with an inf/NaN gradient is skipped. CUDA only. Default off.
    #[serde(default)]
    pub amp: bool,
    /// When the loss scale updates under `amp`. md4all (the port): per_optimizer.
    #[serde(default = "earlier::amp_update")]
    pub amp_update: AmpUpdate,
}

/// What the loader makes of each training image: cut, resized to `load_*`, randomly cropped to
/// the training size, flipped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageConfig {
    /// Probability of a horizontal flip. 0.5.
    pub flip_probability: f64,
    /// Images are resized to `load_*`, then randomly cropped to the training size.
    pub load_height: u32,
    pub load_width: u32,
    /// Training (crop) size. md4all: 320×576 (nuScenes), no crop; official: 256×512 from 286×572.
    pub height: u32,
    pub width: u32,
    /// Cut away from every training image before it is resized (md4all on RobotCar: the bottom
    /// 20 %, the top 1280×768 of 1280×960 kept). `forkgan translate` cuts the same by default.
    /// None by default.
    #[serde(default)]
    pub crop: Crop,
}

/// Steps between logged scalars, sample grids and checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogConfig {
    pub log_every: u64,
    pub sample_every: u64,
    pub checkpoint_every: u64,
}

/// The field names of each part, as TOML writes them: where a flat field belongs. A test checks
/// them against what each part serializes.
const PARTS: [(&str, &[&str]); 5] = [
    (
        "net",
        &[
            "ngf",
            "ndf",
            "n_blocks",
            "res_dilation",
            "res_padding",
            "upsample",
            "norm",
            "init",
            "noise_std",
            "noise_branch",
            "inference_noise",
            "translation_residual",
            "disc_scales",
            "n_d",
            "disc_arch",
            "disc_norm",
            "classifier",
        ],
    ),
    (
        "loss",
        &[
            "lambda_cycle",
            "lambda_rec",
            "lambda_perc",
            "lambda_cls",
            "lambda_identity",
            "lambda_change",
            "lambda_saturation",
            "losses_on_noisy_latent",
            "disc_scale_reduction",
            "adv_domain_reduction",
        ],
    ),
    (
        "train",
        &[
            "lr",
            "beta1",
            "beta2",
            "adam_eps",
            "lr_schedule",
            "lr_stepped_at_epoch_start",
            "n_epochs",
            "n_epochs_decay",
            "epoch_length",
            "pool_size",
            "batch_size",
            "amp",
            "amp_update",
        ],
    ),
    ("image", &["flip_probability", "load_height", "load_width", "height", "width", "crop"]),
    ("log", &["log_every", "sample_every", "checkpoint_every"]),
];

/// The fields outside the parts.
const TOP: [&str; 2] = ["preset", "seed"];

/// The part a flat field belongs in.
fn part_of(field: &str) -> Option<&'static str> {
    PARTS.iter().find(|(_, fields)| fields.contains(&field)).map(|(part, _)| *part)
}

/// The form [`ForkGanConfig`] is read in once [`nest`] has moved the flat fields.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Nested {
    preset: String,
    seed: u64,
    net: NetConfig,
    loss: LossConfig,
    train: TrainConfig,
    image: ImageConfig,
    log: LogConfig,
}

/// A config table in the nested form: each flat field moved into its part (a part absent is an
/// empty table, so a missing field is named). Refused: a name that is neither a part, nor
/// `preset`/`seed`, nor a field of a part; a field in the wrong part; a field given twice (flat
/// and in its part).
fn nest(table: toml::Table) -> anyhow::Result<toml::Table> {
    let mut out = toml::Table::new();
    for (part, _) in PARTS {
        out.insert(part.into(), toml::Value::Table(toml::Table::new()));
    }
    let mut flat = Vec::new();
    for (key, value) in table {
        if TOP.contains(&key.as_str()) {
            out.insert(key, value);
        } else if let Some(part) = PARTS.iter().map(|(p, _)| p).find(|p| **p == key) {
            let toml::Value::Table(given) = value else {
                // Not a table: serde names the type it expected.
                out.insert(key, value);
                continue;
            };
            let misplaced = given.keys().find_map(|k| part_of(k).filter(|home| home != part).map(|h| (k, h)));
            if let Some((k, home)) = misplaced {
                bail!("field `{k}` belongs in [{home}], not [{part}]");
            }
            out.insert(key, toml::Value::Table(given));
        } else if let Some(part) = part_of(&key) {
            flat.push((part, key, value));
        } else {
            bail!("unknown field `{key}`: a ForkGAN config has no such field");
        }
    }
    for (part, key, value) in flat {
        let Some(toml::Value::Table(t)) = out.get_mut(part) else {
            bail!("field `{key}` is given flat, but `{part}` is not a table");
        };
        if t.contains_key(&key) {
            bail!("field `{key}` is given twice: flat and in [{part}]");
        }
        t.insert(key, value);
    }
    Ok(out)
}

impl TryFrom<toml::Table> for ForkGanConfig {
    type Error = anyhow::Error;

    /// Reads the nested form, the flat one, or a mix of both (see [`nest`]).
    fn try_from(table: toml::Table) -> anyhow::Result<Self> {
        let n: Nested =
            nest(table)?.try_into().map_err(|e: toml::de::Error| anyhow::anyhow!("{}", e.message()))?;
        Ok(Self {
            preset: n.preset,
            seed: n.seed,
            net: n.net,
            loss: n.loss,
            train: n.train,
            image: n.image,
            log: n.log,
        })
    }
}

impl ForkGanConfig {
    /// md4all's translators: the PyTorch port with `--norm none` (demodulated convs), dilated
    /// residual blocks, bilinear up-sampling, ms3 PatchGAN discriminators, λ 10/10/20/1.
    pub fn md4all() -> Self {
        Self {
            preset: "md4all".into(),
            seed: 0,
            net: NetConfig {
                ngf: 64,
                ndf: 64,
                n_blocks: 9,
                res_dilation: 2,
                res_padding: ResPadding::Reflect,
                upsample: Upsample::Bilinear,
                norm: Norm::None,
                init: WeightInit::Normal,
                noise_std: 0.02,
                noise_branch: NoiseBranch::Translation,
                inference_noise: false,
                translation_residual: false,
                disc_scales: 3,
                n_d: 1,
                disc_arch: DiscArch::PatchGan,
                disc_norm: Norm::None,
                classifier: ClassifierForm::Port,
            },
            loss: LossConfig {
                lambda_cycle: 10.0,
                lambda_rec: 10.0,
                lambda_perc: 20.0,
                lambda_cls: 1.0,
                lambda_identity: 0.0,
                lambda_change: 0.0,
                lambda_saturation: 0.0,
                losses_on_noisy_latent: false,
                disc_scale_reduction: Reduction::Sum,
                adv_domain_reduction: Reduction::Sum,
            },
            train: TrainConfig {
                lr: 1e-4,
                beta1: 0.5,
                beta2: 0.999,
                adam_eps: 1e-4,
                lr_schedule: LrScheduleKind::Linear,
                lr_stepped_at_epoch_start: true,
                n_epochs: 10,
                n_epochs_decay: 10,
                epoch_length: EpochLength::Longer,
                pool_size: 50,
                batch_size: 1,
                amp: false,
                amp_update: AmpUpdate::PerOptimizer,
            },
            image: ImageConfig {
                flip_probability: 0.5,
                load_height: 320,
                load_width: 576,
                height: 320,
                width: 576,
                crop: Crop::default(),
            },
            log: LogConfig { log_every: 50, sample_every: 500, checkpoint_every: 2000 },
        }
    }

    /// The TF original (docs/design/forkgan.md §5.1, `official` column): instance norm with affine,
    /// plain dilation-1 zero-padded residual blocks, transposed-conv up-sampling, truncated-normal
    /// init, 2-scale crossing discriminators × n_d = 2 copies (width 32), scale and domain means,
    /// the TF classifier with content labels on noisy latents, λ 10/10/1/1, Adam 2e-4 with ε 1e-8,
    /// TF's schedule (epoch_step 10, E 20), epochs of min(|X|, |Y|), 286 → 256×512 crops.
    ///
    /// Not reproduced (docs/design/forkgan.md §10.1): TF's asymmetric SAME padding of the stride-2
    /// generator convs (symmetric 1), its one pool shared by all kinds, its legacy resize sampling
    /// for the ½ discriminator scale (libtorch's half-pixel bicubic here), N(0, 0.02) instead of
    /// the truncated init for its atrous convs (truncated for every conv here), and one crop offset
    /// and flip shared by the X/Y pair (the two domains are loaded independently).
    pub fn official() -> Self {
        let mut c = Self::md4all();
        c.preset = "official".into();
        let n = &mut c.net;
        n.res_dilation = 1;
        n.res_padding = ResPadding::Zeros;
        n.upsample = Upsample::Transposed;
        n.norm = Norm::Instance;
        n.init = WeightInit::TruncatedNormal;
        n.noise_branch = NoiseBranch::Reconstruction;
        n.disc_scales = 2;
        n.n_d = 2;
        n.disc_arch = DiscArch::Crossing;
        n.disc_norm = Norm::Instance;
        n.classifier = ClassifierForm::Tf;
        let l = &mut c.loss;
        l.losses_on_noisy_latent = true;
        l.disc_scale_reduction = Reduction::Mean;
        l.adv_domain_reduction = Reduction::Mean;
        l.lambda_perc = 1.0;
        let t = &mut c.train;
        t.lr = 2e-4;
        t.adam_eps = 1e-8;
        t.lr_schedule = LrScheduleKind::TfLinear;
        t.lr_stepped_at_epoch_start = false;
        t.n_epochs = 10;
        t.n_epochs_decay = 10;
        t.epoch_length = EpochLength::Shorter;
        c.image.set_size(286, 572, 256, 512);
        c
    }

    /// The official architecture at test size: ngf 4, ndf 8 (4 per copy), 3 residual blocks,
    /// 64×128 (the crossing discriminator and the TF classifier pad "SAME", so any size works).
    pub fn official_tiny() -> Self {
        let mut c = Self::official();
        c.preset = "official-tiny".into();
        (c.net.ngf, c.net.ndf, c.net.n_blocks) = (4, 8, 3);
        c.image.set_size(64, 128, 64, 128);
        c.train.pool_size = 4;
        (c.train.n_epochs, c.train.n_epochs_decay) = (1, 1);
        c.log = LogConfig { log_every: 1, sample_every: 5, checkpoint_every: 5 };
        c
    }

    /// The md4all architecture narrowed for the CPU demo (docs/design/forkgan.md §5.3): ngf/ndf 16,
    /// 64×192, 2 discriminator scales, md4all's Adam 1e-4. (At 2e-4 the night encoder's latent
    /// scale swung up to ×6 from one step to the next, its reconstruction saturated to one flat
    /// image at some step of all 4 runs of 150 demo steps, for good in one, and the decoder's
    /// change added less.)
    pub fn demo() -> Self {
        let mut c = Self::md4all();
        c.preset = "demo".into();
        (c.net.ngf, c.net.ndf, c.net.disc_scales) = (16, 16, 2);
        c.image.set_size(64, 192, 64, 192);
        (c.train.n_epochs, c.train.n_epochs_decay) = (4, 4);
        c.log = LogConfig { log_every: 10, sample_every: 100, checkpoint_every: 200 };
        c
    }

    /// The smallest working network, for tests: ngf/ndf 4, 3 residual blocks, 64×128 (the
    /// classifier's three unpadded stride-2 convs need a latent of 15, i.e. 60 px; a PatchGAN
    /// needs 32 px on its coarsest scale), two discriminator scales.
    pub fn tiny() -> Self {
        let mut c = Self::md4all();
        c.preset = "tiny".into();
        (c.net.ngf, c.net.ndf, c.net.n_blocks, c.net.disc_scales) = (4, 4, 3, 2);
        c.image.set_size(64, 128, 64, 128);
        c.train.pool_size = 4;
        (c.train.n_epochs, c.train.n_epochs_decay) = (1, 1);
        c.log = LogConfig { log_every: 1, sample_every: 5, checkpoint_every: 5 };
        c
    }

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "md4all" => Some(Self::md4all()),
            "demo" => Some(Self::demo()),
            "tiny" => Some(Self::tiny()),
            "official" => Some(Self::official()),
            "official-tiny" => Some(Self::official_tiny()),
            _ => None,
        }
    }

    /// The preset names [`Self::preset`] knows.
    pub const PRESETS: [&'static str; 5] = ["md4all", "demo", "tiny", "official", "official-tiny"];

    /// This config changed by `f` (for one-line variants: `ForkGanConfig::tiny().with(|c| c.train.pool_size = 2)`).
    pub fn with(mut self, f: impl FnOnce(&mut Self)) -> Self {
        f(&mut self);
        self
    }

    /// This config with the fields of `overrides` (a `--config` file) set; the rest kept. The
    /// file may name fields flat (`lr = 2e-4`), in their parts (`[train]` `lr = 2e-4`), or both;
    /// a part's table sets only the fields it names.
    pub fn with_overrides(&self, overrides: toml::Table) -> anyhow::Result<Self> {
        let mut table = nest(toml::Table::try_from(self)?)?;
        for (key, value) in nest(overrides)? {
            match (table.get_mut(&key), value) {
                (Some(toml::Value::Table(base)), toml::Value::Table(set)) => base.extend(set),
                (_, value) => {
                    table.insert(key, value);
                }
            }
        }
        Self::try_from(table)
    }

    /// Refuses combinations no reference defines (and this crate does not build).
    pub fn validate(&self) -> anyhow::Result<()> {
        let (n, l) = (&self.net, &self.loss);
        if n.norm == Norm::None && n.upsample == Upsample::Transposed {
            bail!(
                "upsample = \"transposed\" needs norm = \"instance\" (there is no demodulated \
                        transposed conv)"
            );
        }
        if n.disc_arch == DiscArch::PatchGan && n.disc_norm != Norm::None {
            bail!("disc_norm = \"instance\" is built for disc_arch = \"crossing\" only");
        }
        if n.res_dilation < 1 {
            bail!("res_dilation = {}: must be at least 1", n.res_dilation);
        }
        if n.n_d < 1 || n.ndf % n.n_d != 0 {
            bail!("n_d = {} must be at least 1 and divide ndf = {}", n.n_d, n.ndf);
        }
        if l.lambda_change < 0.0 || (l.lambda_change > 0.0 && !n.translation_residual) {
            bail!(
                "lambda_change = {} needs translation_residual = true and must not be negative (it \
                 measures a translation against the residual skip's tone match)",
                l.lambda_change
            );
        }
        if l.lambda_saturation < 0.0 || l.lambda_saturation.is_nan() {
            bail!("lambda_saturation = {}: must not be negative", l.lambda_saturation);
        }
        if n.disc_scales < 1 {
            bail!("disc_scales = {}: must be at least 1", n.disc_scales);
        }
        if n.inference_noise && n.noise_branch != NoiseBranch::Translation {
            bail!(
                "inference_noise = true needs noise_branch = \"translation\" (the port's noisy \
                        translation decoder)"
            );
        }
        Ok(())
    }
}

impl NetConfig {
    /// The base width of one discriminator copy: ndf/n_d.
    pub fn disc_width(&self) -> i64 {
        self.ndf / self.n_d
    }

    pub fn encoder_blocks(&self) -> i64 {
        (self.n_blocks + 1) / 2
    }
    pub fn decoder_blocks(&self) -> i64 {
        self.n_blocks / 2
    }
}

impl ImageConfig {
    /// Sets the load size and the training (crop) size.
    pub fn set_size(&mut self, load_height: u32, load_width: u32, height: u32, width: u32) {
        (self.load_height, self.load_width, self.height, self.width) =
            (load_height, load_width, height, width);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fields the official preset added; configs written before them lack them.
    const ADDED: [&str; 14] = [
        "res_dilation",
        "res_padding",
        "upsample",
        "norm",
        "init",
        "losses_on_noisy_latent",
        "n_d",
        "disc_arch",
        "disc_norm",
        "disc_scale_reduction",
        "adv_domain_reduction",
        "classifier",
        "lr_schedule",
        "epoch_length",
    ];

    /// `cfg`'s TOML table in the flat form (every field at the top level).
    fn flat(cfg: &ForkGanConfig) -> toml::Table {
        let mut flat = toml::Table::new();
        for (k, v) in toml::Table::try_from(cfg).unwrap() {
            match v {
                toml::Value::Table(part) if PARTS.iter().any(|(p, _)| *p == k) => flat.extend(part),
                v => {
                    flat.insert(k, v);
                }
            }
        }
        flat
    }

    #[test]
    fn each_part_lists_the_fields_it_serializes() {
        let cfg = ForkGanConfig::official();
        let table = toml::Table::try_from(&cfg).unwrap();
        let sorted = |keys: Vec<&str>| {
            let mut keys: Vec<String> = keys.into_iter().map(String::from).collect();
            keys.sort();
            keys
        };
        let mut want: Vec<&str> = TOP.to_vec();
        want.extend(PARTS.iter().map(|(p, _)| *p));
        assert_eq!(sorted(table.keys().map(String::as_str).collect()), sorted(want));
        for (part, fields) in PARTS {
            let keys = table[part].as_table().unwrap().keys().map(String::as_str).collect();
            assert_eq!(sorted(keys), sorted(fields.to_vec()), "[{part}]");
        }
    }

    #[test]
    fn configs_written_before_the_official_preset_read_back_as_md4all() {
        for cfg in [ForkGanConfig::md4all(), ForkGanConfig::demo(), ForkGanConfig::tiny()] {
            // Flat, as those configs were written.
            let mut table = flat(&cfg);
            for k in ADDED {
                assert!(table.remove(k).is_some(), "{k}");
            }
            let old: ForkGanConfig = toml::from_str(&toml::to_string(&table).unwrap()).unwrap();
            assert_eq!(old, cfg);
            // And in the nested form.
            let mut table = toml::Table::try_from(&cfg).unwrap();
            for k in ADDED {
                let part = table[part_of(k).unwrap()].as_table_mut().unwrap();
                assert!(part.remove(k).is_some(), "{k}");
            }
            let old: ForkGanConfig = toml::from_str(&toml::to_string(&table).unwrap()).unwrap();
            assert_eq!(old, cfg);
        }
        // Every preset round-trips through TOML and is valid; official differs in every added field.
        for name in ForkGanConfig::PRESETS {
            let cfg = ForkGanConfig::preset(name).unwrap();
            cfg.validate().unwrap();
            assert_eq!(toml::from_str::<ForkGanConfig>(&toml::to_string(&cfg).unwrap()).unwrap(), cfg);
        }
        let (m, o) = (flat(&ForkGanConfig::md4all()), flat(&ForkGanConfig::official()));
        for k in ADDED {
            assert_ne!(m[k], o[k], "{k}");
        }
        let text = toml::to_string(&ForkGanConfig::official()).unwrap();
        assert!(
            text.contains("[net]")
                && text.contains("upsample = \"transposed\"")
                && text.contains("lr_schedule = \"tf_linear\""),
            "{text}"
        );
    }

    #[test]
    fn impossible_combinations_are_refused() {
        let md = ForkGanConfig::md4all();
        let e =
            md.clone().with(|c| c.net.upsample = Upsample::Transposed).validate().unwrap_err().to_string();
        assert!(e.contains("transposed"), "{e}");
        let e = md.clone().with(|c| c.net.disc_norm = Norm::Instance).validate().unwrap_err().to_string();
        assert!(e.contains("crossing"), "{e}");
        let e = ForkGanConfig::official().with(|c| c.net.n_d = 3).validate().unwrap_err().to_string();
        assert!(e.contains("divide ndf"), "{e}");
        // The other axes combine freely, e.g. the md4all generator with TF discriminators.
        md.with(|c| (c.net.disc_arch, c.net.n_d) = (DiscArch::Crossing, 2)).validate().unwrap();
    }
}
