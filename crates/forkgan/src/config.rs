//! ForkGAN's typed config (docs/design/forkgan.md §5): every hyper-parameter a serde field, its
//! default set by the preset. The resolved config is written into the run folder and every
//! checkpoint, and `translate` and `--resume` read it back, so a checkpoint never runs with another
//! architecture.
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

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ForkGanConfig {
    /// The preset these values started from (`md4all`, `official`, or a narrow CPU preset).
    pub preset: String,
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
    /// Whether the perceptual loss and the classifier see the noisy latent z ⊕ ν (TF) instead of
    /// the clean one (the port); docs/design/forkgan.md §1.3. md4all: false, official: true.
    #[serde(default)]
    pub losses_on_noisy_latent: bool,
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
    /// The LSGAN terms over a discriminator's scales. md4all: sum (port), official: mean (TF).
    #[serde(default = "md4all_default::sum")]
    pub disc_scale_reduction: Reduction,
    /// The generator's adversarial terms over the two domains of a kind. md4all: sum (the port's
    /// plain sum of 6), official: mean (TF's ½ per kind).
    #[serde(default = "md4all_default::sum")]
    pub adv_domain_reduction: Reduction,
    /// md4all: port, official: tf.
    #[serde(default = "md4all_default::classifier")]
    pub classifier: ClassifierForm,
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
    pub flip_probability: f64,
    /// Cut away from every training image before it is resized (md4all on RobotCar: the bottom
    /// 20 %, the top 1280×768 of 1280×960 kept). `forkgan translate` cuts the same by default.
    /// None by default.
    #[serde(default)]
    pub crop: Crop,
    /// Images are resized to `load_*`, then randomly cropped to the training size.
    pub load_height: u32,
    pub load_width: u32,
    /// Training (crop) size. md4all: 320×576 (nuScenes), no crop; official: 256×512 from 286×572.
    pub height: u32,
    pub width: u32,
    /// Steps between logged scalars, sample grids and checkpoints.
    pub log_every: u64,
    pub sample_every: u64,
    pub checkpoint_every: u64,
    pub seed: u64,
    /// fp16 autocast with dynamic loss scaling (`--amp`, the port's `--amp`): the forward passes
    /// run in mixed precision, each loss is scaled before backward and unscaled before its
    /// optimizer's step, and a step with an inf/NaN gradient is skipped. CUDA only. Default off.
    #[serde(default)]
    pub amp: bool,
    /// When the loss scale updates under `amp`. md4all (the port): per_optimizer.
    #[serde(default = "earlier::amp_update")]
    pub amp_update: AmpUpdate,
}

impl ForkGanConfig {
    /// md4all's translators: the PyTorch port with `--norm none` (demodulated convs), dilated
    /// residual blocks, bilinear up-sampling, ms3 PatchGAN discriminators, λ 10/10/20/1.
    pub fn md4all() -> Self {
        Self {
            preset: "md4all".into(),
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
            losses_on_noisy_latent: false,
            disc_scales: 3,
            n_d: 1,
            disc_arch: DiscArch::PatchGan,
            disc_norm: Norm::None,
            disc_scale_reduction: Reduction::Sum,
            adv_domain_reduction: Reduction::Sum,
            classifier: ClassifierForm::Port,
            lambda_cycle: 10.0,
            lambda_rec: 10.0,
            lambda_perc: 20.0,
            lambda_cls: 1.0,
            lambda_identity: 0.0,
            lambda_change: 0.0,
            lambda_saturation: 0.0,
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
            flip_probability: 0.5,
            crop: Crop::default(),
            load_height: 320,
            load_width: 576,
            height: 320,
            width: 576,
            log_every: 50,
            sample_every: 500,
            checkpoint_every: 2000,
            seed: 0,
            amp: false,
            amp_update: AmpUpdate::PerOptimizer,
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
        Self {
            preset: "official".into(),
            res_dilation: 1,
            res_padding: ResPadding::Zeros,
            upsample: Upsample::Transposed,
            norm: Norm::Instance,
            init: WeightInit::TruncatedNormal,
            noise_branch: NoiseBranch::Reconstruction,
            losses_on_noisy_latent: true,
            disc_scales: 2,
            n_d: 2,
            disc_arch: DiscArch::Crossing,
            disc_norm: Norm::Instance,
            disc_scale_reduction: Reduction::Mean,
            adv_domain_reduction: Reduction::Mean,
            classifier: ClassifierForm::Tf,
            lambda_perc: 1.0,
            lr: 2e-4,
            adam_eps: 1e-8,
            lr_schedule: LrScheduleKind::TfLinear,
            lr_stepped_at_epoch_start: false,
            n_epochs: 10,
            n_epochs_decay: 10,
            epoch_length: EpochLength::Shorter,
            load_height: 286,
            load_width: 572,
            height: 256,
            width: 512,
            ..Self::md4all()
        }
    }

    /// The official architecture at test size: ngf 4, ndf 8 (4 per copy), 3 residual blocks,
    /// 64×128 (the crossing discriminator and the TF classifier pad "SAME", so any size works).
    pub fn official_tiny() -> Self {
        Self {
            preset: "official-tiny".into(),
            ngf: 4,
            ndf: 8,
            n_blocks: 3,
            load_height: 64,
            load_width: 128,
            height: 64,
            width: 128,
            pool_size: 4,
            n_epochs: 1,
            n_epochs_decay: 1,
            log_every: 1,
            sample_every: 5,
            checkpoint_every: 5,
            ..Self::official()
        }
    }

    /// The md4all architecture narrowed for the CPU demo (docs/design/forkgan.md §5.3): ngf/ndf 16,
    /// 64×192, 2 discriminator scales, md4all's Adam 1e-4. (At 2e-4 the night encoder's latent
    /// scale swung up to ×6 from one step to the next, its reconstruction saturated to one flat
    /// image at some step of all 4 runs of 150 demo steps, for good in one, and the decoder's
    /// change added less.)
    pub fn demo() -> Self {
        Self {
            preset: "demo".into(),
            ngf: 16,
            ndf: 16,
            disc_scales: 2,
            load_height: 64,
            load_width: 192,
            height: 64,
            width: 192,
            n_epochs: 4,
            n_epochs_decay: 4,
            log_every: 10,
            sample_every: 100,
            checkpoint_every: 200,
            ..Self::md4all()
        }
    }

    /// The smallest working network, for tests: ngf/ndf 4, 3 residual blocks, 64×128 (the
    /// classifier's three unpadded stride-2 convs need a latent of 15, i.e. 60 px; a PatchGAN
    /// needs 32 px on its coarsest scale), two discriminator scales.
    pub fn tiny() -> Self {
        Self {
            preset: "tiny".into(),
            ngf: 4,
            ndf: 4,
            n_blocks: 3,
            disc_scales: 2,
            load_height: 64,
            load_width: 128,
            height: 64,
            width: 128,
            pool_size: 4,
            n_epochs: 1,
            n_epochs_decay: 1,
            log_every: 1,
            sample_every: 5,
            checkpoint_every: 5,
            ..Self::md4all()
        }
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

    /// Refuses combinations no reference defines (and this crate does not build).
    pub fn validate(&self) -> Result<(), String> {
        if self.norm == Norm::None && self.upsample == Upsample::Transposed {
            return Err("upsample = \"transposed\" needs norm = \"instance\" (there is no demodulated \
                        transposed conv)"
                .into());
        }
        if self.disc_arch == DiscArch::PatchGan && self.disc_norm != Norm::None {
            return Err("disc_norm = \"instance\" is built for disc_arch = \"crossing\" only".into());
        }
        if self.res_dilation < 1 {
            return Err(format!("res_dilation = {}: must be at least 1", self.res_dilation));
        }
        if self.n_d < 1 || self.ndf % self.n_d != 0 {
            return Err(format!("n_d = {} must be at least 1 and divide ndf = {}", self.n_d, self.ndf));
        }
        if self.lambda_change < 0.0 || (self.lambda_change > 0.0 && !self.translation_residual) {
            return Err(format!(
                "lambda_change = {} needs translation_residual = true and must not be negative (it \
                 measures a translation against the residual skip's tone match)",
                self.lambda_change
            ));
        }
        if self.lambda_saturation < 0.0 || self.lambda_saturation.is_nan() {
            return Err(format!("lambda_saturation = {}: must not be negative", self.lambda_saturation));
        }
        if self.disc_scales < 1 {
            return Err(format!("disc_scales = {}: must be at least 1", self.disc_scales));
        }
        if self.inference_noise && self.noise_branch != NoiseBranch::Translation {
            return Err("inference_noise = true needs noise_branch = \"translation\" (the port's noisy \
                        translation decoder)"
                .into());
        }
        Ok(())
    }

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

    #[test]
    fn configs_written_before_the_official_preset_read_back_as_md4all() {
        for cfg in [ForkGanConfig::md4all(), ForkGanConfig::demo(), ForkGanConfig::tiny()] {
            let mut table = toml::Table::try_from(&cfg).unwrap();
            for k in ADDED {
                assert!(table.remove(k).is_some(), "{k}");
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
        let (m, o) = (
            toml::Table::try_from(ForkGanConfig::md4all()).unwrap(),
            toml::Table::try_from(ForkGanConfig::official()).unwrap(),
        );
        for k in ADDED {
            assert_ne!(m[k], o[k], "{k}");
        }
        let text = toml::to_string(&ForkGanConfig::official()).unwrap();
        assert!(
            text.contains("upsample = \"transposed\"") && text.contains("lr_schedule = \"tf_linear\""),
            "{text}"
        );
    }

    #[test]
    fn impossible_combinations_are_refused() {
        let md = ForkGanConfig::md4all();
        let e = ForkGanConfig { upsample: Upsample::Transposed, ..md.clone() }.validate().unwrap_err();
        assert!(e.contains("transposed"), "{e}");
        let e = ForkGanConfig { disc_norm: Norm::Instance, ..md.clone() }.validate().unwrap_err();
        assert!(e.contains("crossing"), "{e}");
        let e = ForkGanConfig { n_d: 3, ..ForkGanConfig::official() }.validate().unwrap_err();
        assert!(e.contains("divide ndf"), "{e}");
        // The other axes combine freely, e.g. the md4all generator with TF discriminators.
        ForkGanConfig { disc_arch: DiscArch::Crossing, n_d: 2, ..md }.validate().unwrap();
    }
}
