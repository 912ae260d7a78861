//! The `forkgan` command line: its clap argument structs, here in the library so that the
//! pipeline (`md4all pipeline`) builds its stages' command lines from them
//! (`md4all_runtime::argv`).
use crate::translate::{Shard, TranslateSize};
use anyhow::Context;
use clap::{Parser, Subcommand};
use md4all_dataset::Condition;
use md4all_runtime::cli::{InfoArgs, RuntimeArgs, Size};
use serde::Serialize;
use std::path::PathBuf;

/// ForkGAN translators from day-clear to night, rain, fog and snow (md4all).
#[derive(Debug, Parser)]
#[command(name = "forkgan", version, about)]
pub struct Cli {
    #[command(flatten)]
    pub runtime: RuntimeArgs,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// The libtorch version, thread counts, whether CUDA loaded, and the devices.
    Info {
        #[command(flatten)]
        args: InfoArgs,
        /// Also print each network's parameter count for a preset.
        #[arg(long)]
        model: bool,
        #[arg(long, default_value = "md4all")]
        preset: String,
    },
    /// Train a day→adverse translator (default: on the synthetic world).
    Train(TrainArgs),
    /// Translate a folder or a manifest with a trained translator.
    Translate(TranslateArgs),
    /// Training steps/s and translate images/s with peak memory, as JSON.
    Bench(BenchArgs),
    /// PSNR/SSIM against the synthetic world's oracle translations, with two baselines.
    Eval(EvalArgs),
    /// Print a preset's resolved config (TOML), with --size and --config applied as `train`
    /// applies them: what a checkpoint of such a run stores (scripts/convert_forkgan_pth.py).
    Config(ConfigArgs),
}

#[derive(Debug, clap::Args)]
pub struct ConfigArgs {
    #[arg(long, default_value = "md4all")]
    pub preset: String,
    /// A TOML file of ForkGanConfig fields overriding the preset, flat (`lr = 2e-4`) or in their
    /// tables (`[train]` with `lr = 2e-4`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Training size HxW (also the load size).
    #[arg(long)]
    pub size: Option<Size>,
}

/// Which translator: a checkpoint, or the newest checkpoint of a run.
#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct CheckpointArgs {
    /// The checkpoint (default: the newest of --run).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// The run (default runs/forkgan-<domain>).
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// The adverse domain, when the checkpoint does not record it.
    #[arg(long, default_value = "night")]
    pub domain: Condition,
}

impl CheckpointArgs {
    /// `(checkpoint, run folder, domain)`.
    pub fn resolve(&self) -> anyhow::Result<(PathBuf, PathBuf, Condition)> {
        let domain = self.domain;
        let run = self.run.clone().unwrap_or_else(|| PathBuf::from(format!("runs/forkgan-{domain}")));
        let ckpt = match &self.checkpoint {
            Some(c) => c.clone(),
            None => md4all_runtime::RunDir::latest_checkpoint(&run).with_context(|| {
                format!(
                    "{} holds no checkpoint: train first (forkgan train --run {}) or pass --checkpoint",
                    run.display(),
                    run.display()
                )
            })?,
        };
        Ok((ckpt, run, domain))
    }
}

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct EvalArgs {
    /// The synthetic world (rendered with oracle translations).
    #[arg(long, default_value = "data/synth-tiny")]
    pub world: PathBuf,
    /// The report goes to the run's eval/.
    #[command(flatten)]
    #[serde(flatten)]
    pub translator: CheckpointArgs,
    /// At most this many oracle pairs.
    #[arg(long, default_value_t = 200)]
    pub pairs: usize,
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[arg(long, default_value = "md4all")]
    pub preset: String,
    /// Size HxW (default: the preset's training size).
    #[arg(long)]
    pub size: Option<Size>,
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Timed steps (after one warm-up).
    #[arg(long, default_value_t = 3)]
    pub steps: usize,
    /// fp16 autocast with loss scaling (CUDA only).
    #[arg(long)]
    pub amp: bool,
}

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct TrainArgs {
    /// The adverse domain: night, rain (= day-rain), night-rain, fog or snow.
    #[arg(long, default_value = "night")]
    pub domain: Condition,
    /// `day=DIR_OR_MANIFEST,<domain>=DIR_OR_MANIFEST`; without it the synthetic world is used
    /// (rendered into data/synth-<synth-preset> on first use).
    #[arg(long)]
    pub data: Option<String>,
    /// The synthetic world's preset when no --data is given.
    #[arg(long, default_value = "tiny")]
    pub synth_preset: String,
    /// md4all (the port md4all used: ngf 64 at 320×576; the default with --data), official (the
    /// TF original: instance norm, transposed convs, 12 crossing discriminators, 256×512 crops),
    /// demo (md4all narrow, 64×192; the default on the synthetic world), tiny or official-tiny
    /// (tests).
    #[arg(long)]
    pub preset: Option<String>,
    /// A TOML file of ForkGanConfig fields overriding the preset, flat (`lr = 2e-4`) or in their
    /// tables (`[train]` with `lr = 2e-4`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Training size HxW (also the load size: no random crop).
    #[arg(long)]
    pub size: Option<Size>,
    /// Total epochs, half at the constant rate and half decaying (official: E, with the decay
    /// starting at epoch_step = ⌈E/2⌉).
    #[arg(long)]
    pub epochs: Option<u64>,
    /// Stop after this many steps in total.
    #[arg(long)]
    pub max_steps: Option<u64>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// fp16 autocast with dynamic loss scaling, as the port's --amp (CUDA only).
    #[arg(long)]
    pub amp: bool,
    /// Run folder (default runs/forkgan-<domain>).
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// Continue the run in --run from its newest checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Start from a pre-trained translator's weights (fine-tuning): a checkpoint, or a run
    /// folder (its newest checkpoint).
    #[arg(long)]
    pub init_from: Option<PathBuf>,
    #[command(flatten)]
    #[serde(flatten)]
    pub dist: md4all_distributed::launch::DistArgs,
}

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct TranslateArgs {
    /// A folder (recursively) or a manifest of images.
    #[arg(long = "in")]
    pub input: PathBuf,
    /// Output folder: translations under the inputs' relative paths, plus translations.jsonl.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    #[serde(flatten)]
    pub translator: CheckpointArgs,
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// I/N: translate every N-th input from the I-th (for job arrays).
    #[arg(long, default_value = "0/1")]
    pub shard: Shard,
    /// Translate at HxW, `train` (the translator's training size: md4all's network size) or
    /// `native` (each input's own size after the crop). md4all writes at the network size.
    #[arg(long, default_value = "train")]
    pub size: TranslateSize,
    /// Resize each translation back to its input's (cropped) size.
    #[arg(long)]
    pub resize_back: bool,
    /// Cut from each input before resizing, as fractions (`bottom=0.2`: RobotCar's top 80 %;
    /// `none`); default: the translator's training crop.
    #[arg(long)]
    pub crop: Option<String>,
    /// Skip (and count) inputs that fail to decode instead of stopping.
    #[arg(long)]
    pub skip_bad: bool,
}

impl TranslateArgs {
    /// `--in INPUT --out OUT` with every other argument at its default.
    pub fn new(input: PathBuf, out: PathBuf) -> Self {
        let words =
            [String::from("--in"), input.display().to_string(), "--out".into(), out.display().to_string()];
        md4all_runtime::argv::parse(&words).expect("--in and --out are the only required arguments")
    }
}
