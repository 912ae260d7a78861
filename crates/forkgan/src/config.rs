//! ForkGAN's typed config (forkgan.md §9): every hyper-parameter a serde field, its default set
//! by the preset. The resolved config is written into the run folder and every checkpoint, and
//! `translate` and `--resume` read it back, so a checkpoint never runs with another architecture.
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ForkGanConfig {
    /// The preset these values started from (`md4all`, or a narrow CPU preset).
    pub preset: String,
    /// Generator base width. md4all: 64.
    pub ngf: i64,
    /// Discriminator base width. md4all: 64.
    pub ndf: i64,
    /// Residual blocks of a resnet_9blocks generator: ⌈n/2⌉ in the encoder, ⌊n/2⌋ per decoder. 9.
    pub n_blocks: i64,
    /// Latent noise σ before and after the reconstruction decoder's first block (training only). 0.02.
    pub noise_std: f64,
    /// Discriminator scales (PatchGAN copies on an average-pooled pyramid). 3.
    pub disc_scales: i64,
    /// λ of the cycle L1. 10.
    pub lambda_cycle: f64,
    /// λ of the reconstruction L1. 10.
    pub lambda_rec: f64,
    /// λ of the channel-mean perceptual L1 on latents. md4all (port): 20.
    pub lambda_perc: f64,
    /// λ of the domain-classifier adversarial term. 1.
    pub lambda_cls: f64,
    /// λ of the identity L1 (CycleGAN form, × λ_cycle). 0 (off).
    pub lambda_identity: f64,
    /// Adam learning rate. md4all (port README with --norm none): 1e-4.
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    /// Adam ε. The port: 1e-4.
    pub adam_eps: f64,
    /// Epochs at the constant rate, then epochs of linear decay to 0. 10 + 10.
    pub n_epochs: u64,
    pub n_epochs_decay: u64,
    /// History pool per image kind and domain. 50.
    pub pool_size: usize,
    pub batch_size: usize,
    pub flip_probability: f64,
    /// Images are resized to `load_*`, then randomly cropped to the training size.
    pub load_height: u32,
    pub load_width: u32,
    /// Training (crop) size. md4all: 320×576 (nuScenes), no crop.
    pub height: u32,
    pub width: u32,
    /// Steps between logged scalars, sample grids and checkpoints.
    pub log_every: u64,
    pub sample_every: u64,
    pub checkpoint_every: u64,
    pub seed: u64,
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
            noise_std: 0.02,
            disc_scales: 3,
            lambda_cycle: 10.0,
            lambda_rec: 10.0,
            lambda_perc: 20.0,
            lambda_cls: 1.0,
            lambda_identity: 0.0,
            lr: 1e-4,
            beta1: 0.5,
            beta2: 0.999,
            adam_eps: 1e-4,
            n_epochs: 10,
            n_epochs_decay: 10,
            pool_size: 50,
            batch_size: 1,
            flip_probability: 0.5,
            load_height: 320,
            load_width: 576,
            height: 320,
            width: 576,
            log_every: 50,
            sample_every: 500,
            checkpoint_every: 2000,
            seed: 0,
        }
    }

    /// The md4all architecture narrowed for the CPU demo (compute-budget.md): ngf/ndf 16,
    /// 64×192, 2 discriminator scales.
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
            lr: 2e-4,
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
            _ => None,
        }
    }

    pub fn encoder_blocks(&self) -> i64 {
        (self.n_blocks + 1) / 2
    }
    pub fn decoder_blocks(&self) -> i64 {
        self.n_blocks / 2
    }
}
