//! `forkgan`: argument parsing and wiring only; the work is in the library.
use anyhow::{bail, Context};
use clap::{Parser, Subcommand};
use md4all_dataset::synth;
use md4all_dataset::Condition;
use md4all_forkgan::model::{ForkGan, Translator};
use md4all_forkgan::train::{DataConfig, RunConfig, TrainOptions};
use md4all_forkgan::translate::{Shard, TranslateOptions};
use md4all_forkgan::ForkGanConfig;
use md4all_runtime::cli::{self, InfoArgs, RuntimeArgs};
use std::path::PathBuf;

/// ForkGAN translators from day-clear to night, rain, fog and snow (md4all).
#[derive(Debug, Parser)]
#[command(name = "forkgan", version, about)]
struct Cli {
    #[command(flatten)]
    runtime: RuntimeArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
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
struct ConfigArgs {
    #[arg(long, default_value = "md4all")]
    preset: String,
    /// A TOML file of ForkGanConfig fields overriding the preset.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Training size HxW (also the load size).
    #[arg(long)]
    size: Option<String>,
}

/// Which translator: a checkpoint, or the newest checkpoint of a run.
#[derive(Debug, clap::Args)]
struct CheckpointArgs {
    /// The checkpoint (default: the newest of --run).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// The run (default runs/forkgan-<domain>).
    #[arg(long)]
    run: Option<PathBuf>,
    /// The adverse domain, when the checkpoint does not record it.
    #[arg(long, default_value = "night")]
    domain: String,
}

impl CheckpointArgs {
    /// `(checkpoint, run folder, domain)`.
    fn resolve(&self) -> anyhow::Result<(PathBuf, PathBuf, Condition)> {
        let domain: Condition = self.domain.parse()?;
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

#[derive(Debug, clap::Args)]
struct EvalArgs {
    /// The synthetic world (rendered with oracle translations).
    #[arg(long, default_value = "data/synth-tiny")]
    world: PathBuf,
    /// The report goes to the run's eval/.
    #[command(flatten)]
    translator: CheckpointArgs,
    /// At most this many oracle pairs.
    #[arg(long, default_value_t = 200)]
    pairs: usize,
}

#[derive(Debug, clap::Args)]
struct BenchArgs {
    #[arg(long, default_value = "md4all")]
    preset: String,
    /// Size HxW (default: the preset's training size).
    #[arg(long)]
    size: Option<String>,
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// Timed steps (after one warm-up).
    #[arg(long, default_value_t = 3)]
    steps: usize,
    /// fp16 autocast with loss scaling (CUDA only).
    #[arg(long)]
    amp: bool,
}

#[derive(Debug, clap::Args)]
struct TrainArgs {
    /// The adverse domain: night, rain (= day-rain), night-rain, fog or snow.
    #[arg(long, default_value = "night")]
    domain: String,
    /// `day=DIR_OR_MANIFEST,<domain>=DIR_OR_MANIFEST`; without it the synthetic world is used
    /// (rendered into data/synth-<synth-preset> on first use).
    #[arg(long)]
    data: Option<String>,
    /// The synthetic world's preset when no --data is given.
    #[arg(long, default_value = "tiny")]
    synth_preset: String,
    /// md4all (the port md4all used: ngf 64 at 320×576; the default with --data), official (the
    /// TF original: instance norm, transposed convs, 12 crossing discriminators, 256×512 crops),
    /// demo (md4all narrow, 64×192; the default on the synthetic world), tiny or official-tiny
    /// (tests).
    #[arg(long)]
    preset: Option<String>,
    /// A TOML file of ForkGanConfig fields overriding the preset.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Training size HxW (also the load size: no random crop).
    #[arg(long)]
    size: Option<String>,
    /// Total epochs, half at the constant rate and half decaying (official: E, with the decay
    /// starting at epoch_step = ⌈E/2⌉).
    #[arg(long)]
    epochs: Option<u64>,
    /// Stop after this many steps in total.
    #[arg(long)]
    max_steps: Option<u64>,
    #[arg(long)]
    seed: Option<u64>,
    /// fp16 autocast with dynamic loss scaling, as the port's --amp (CUDA only).
    #[arg(long)]
    amp: bool,
    /// Run folder (default runs/forkgan-<domain>).
    #[arg(long)]
    run: Option<PathBuf>,
    /// Continue the run in --run from its newest checkpoint.
    #[arg(long)]
    resume: bool,
    /// Start from a pre-trained translator's weights (fine-tuning).
    #[arg(long)]
    init_from: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
struct TranslateArgs {
    /// A folder (recursively) or a manifest of images.
    #[arg(long = "in")]
    input: PathBuf,
    /// Output folder: translations under the inputs' relative paths, plus translations.jsonl.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    translator: CheckpointArgs,
    #[arg(long, default_value_t = 4)]
    batch: usize,
    /// I/N: translate every N-th input from the I-th (for job arrays).
    #[arg(long, default_value = "0/1")]
    shard: Shard,
    /// Translate at HxW, `train` (the translator's training size: md4all's network size) or
    /// `native` (each input's own size after the crop). md4all writes at the network size.
    #[arg(long, default_value = "train")]
    size: md4all_forkgan::translate::TranslateSize,
    /// Resize each translation back to its input's (cropped) size.
    #[arg(long)]
    resize_back: bool,
    /// Cut from each input before resizing, as fractions (`bottom=0.2`: RobotCar's top 80 %;
    /// `none`); default: the translator's training crop.
    #[arg(long)]
    crop: Option<String>,
    /// Skip (and count) inputs that fail to decode instead of stopping.
    #[arg(long)]
    skip_bad: bool,
}

fn train_cmd(rt: &RuntimeArgs, a: &TrainArgs) -> anyhow::Result<()> {
    let domain: Condition = a.domain.parse()?;
    let run = a.run.clone().unwrap_or_else(|| PathBuf::from(format!("runs/forkgan-{domain}")));
    let device = rt.device()?;
    let opts = TrainOptions {
        run,
        resume: a.resume,
        init_from: a.init_from.clone(),
        max_steps: a.max_steps,
        device,
        progress: true,
    };
    let config = if a.resume {
        None
    } else {
        let (day, adverse, default_preset) = match &a.data {
            None => {
                let world = synth::default_world(&a.synth_preset)?;
                (world.join("train.jsonl"), world.join(format!("gan-{domain}.jsonl")), "demo")
            }
            Some(spec) => {
                let mut day = None;
                let mut adverse = None;
                for part in spec.split(',') {
                    let (k, v) = part
                        .split_once('=')
                        .with_context(|| format!("--data '{part}': expected NAME=PATH"))?;
                    let c: Condition = k.parse()?;
                    if c == Condition::DayClear {
                        day = Some(PathBuf::from(v));
                    } else if c == domain {
                        adverse = Some(PathBuf::from(v));
                    } else {
                        bail!("--data names {c}, but --domain is {domain}");
                    }
                }
                (
                    day.context("--data needs day=…")?,
                    adverse.with_context(|| format!("--data needs {domain}=…"))?,
                    "md4all",
                )
            }
        };
        let preset = a.preset.as_deref().unwrap_or(default_preset);
        let mut model = resolve_model(preset, a.config.as_deref(), a.size.as_deref())?;
        if let Some(e) = a.epochs {
            model.n_epochs = e.div_ceil(2);
            model.n_epochs_decay = e - model.n_epochs;
        }
        if let Some(s) = a.seed {
            model.seed = s;
        }
        model.amp |= a.amp;
        Some(RunConfig { model, data: DataConfig { domain, day, adverse } })
    };
    let report = md4all_forkgan::train::train(config, &opts)?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

fn translate_cmd(rt: &RuntimeArgs, a: &TranslateArgs) -> anyhow::Result<()> {
    let (ckpt, _, domain) = a.translator.resolve()?;
    let tr = Translator::load(&ckpt, rt.device()?)?;
    let condition = tr.domain.unwrap_or(domain);
    let opts = TranslateOptions {
        input: a.input.clone(),
        out: a.out.clone(),
        condition,
        batch: a.batch,
        shard: a.shard,
        size: a.size,
        resize_back: a.resize_back,
        crop: a
            .crop
            .as_deref()
            .map(md4all_dataset::augment::Crop::parse)
            .transpose()
            .map_err(anyhow::Error::msg)?,
        skip_bad: a.skip_bad,
    };
    let n = md4all_forkgan::translate::inputs(&a.input)?.0.len();
    let bar = md4all_runtime::logging::progress(a.shard.take(&vec![(); n]).len() as u64, "translate");
    let report = md4all_forkgan::translate::translate(&tr, &opts, &|| bar.inc(1))?;
    bar.finish_and_clear();
    tracing::info!(
        "{} translated, {} already there, {} bad, {:.1} images/s; manifest {}",
        report.translated,
        report.skipped_existing,
        report.skipped_bad,
        report.images_per_second,
        report.manifest
    );
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

/// A preset with a `--config` file's fields and a `--size` applied (train and config).
fn resolve_model(
    preset: &str,
    config: Option<&std::path::Path>,
    size: Option<&str>,
) -> anyhow::Result<ForkGanConfig> {
    let mut model = preset_config(preset)?;
    if let Some(p) = &config {
        let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        let mut table: toml::Table = toml::Table::try_from(&model)?;
        let overrides: toml::Table =
            toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
        table.extend(overrides);
        model = table.try_into().with_context(|| format!("{}: not a ForkGAN config", p.display()))?;
    }
    if let Some(s) = &size {
        let (h, w) = cli::parse_hw(s)?;
        (model.height, model.width, model.load_height, model.load_width) = (h, w, h, w);
    }
    Ok(model)
}

fn preset_config(name: &str) -> anyhow::Result<ForkGanConfig> {
    ForkGanConfig::preset(name)
        .with_context(|| format!("unknown preset '{name}': use one of {}", ForkGanConfig::PRESETS.join(", ")))
}

fn info_cmd(rt: &RuntimeArgs, args: &InfoArgs, model: bool, preset: &str) -> anyhow::Result<()> {
    cli::info(rt, "forkgan", args)?;
    if model {
        let cfg = preset_config(preset)?;
        let m = ForkGan::new(&cfg, tch::Device::Cpu);
        let counts = m.parameter_counts();
        if args.json {
            println!("{}", serde_json::to_string_pretty(&counts)?);
        } else {
            println!("parameters ({preset} preset):");
            for (k, v) in &counts {
                println!("  {k:<24} {v:>12}");
            }
        }
    }
    Ok(())
}

fn bench_cmd(rt: &RuntimeArgs, a: &BenchArgs) -> anyhow::Result<()> {
    let mut cfg = preset_config(&a.preset)?;
    if let Some(s) = &a.size {
        let (h, w) = cli::parse_hw(s)?;
        (cfg.height, cfg.width, cfg.load_height, cfg.load_width) = (h, w, h, w);
    }
    cfg.amp = a.amp;
    let device = rt.device()?;
    md4all_forkgan::train::check_amp(&cfg, device)?;
    let report = md4all_forkgan::bench::bench(&cfg, a.batch, a.steps, device);
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

fn eval_cmd(rt: &RuntimeArgs, a: &EvalArgs) -> anyhow::Result<()> {
    let (ckpt, run, domain) = a.translator.resolve()?;
    let tr = Translator::load(&ckpt, rt.device()?)?;
    let condition = tr.domain.unwrap_or(domain);
    let report = md4all_forkgan::eval::evaluate(&tr, &a.world, condition, a.pairs)?;
    let md = report.markdown();
    if run.join("config.toml").exists() {
        let dir = run.join("eval");
        std::fs::create_dir_all(&dir)?;
        md4all_runtime::fsutil::write_atomic(
            &dir.join(format!("translation-{condition}.json")),
            serde_json::to_string_pretty(&report)?.as_bytes(),
        )?;
        md4all_runtime::fsutil::write_atomic(
            &dir.join(format!("translation-{condition}.md")),
            md.as_bytes(),
        )?;
    }
    print!("{md}");
    Ok(())
}

fn main() {
    let args = Cli::parse();
    cli::exit_on_error(|| {
        args.runtime.start();
        match &args.command {
            Command::Info { args: a, model, preset } => info_cmd(&args.runtime, a, *model, preset),
            Command::Train(a) => train_cmd(&args.runtime, a),
            Command::Translate(a) => translate_cmd(&args.runtime, a),
            Command::Bench(a) => bench_cmd(&args.runtime, a),
            Command::Eval(a) => eval_cmd(&args.runtime, a),
            Command::Config(a) => {
                let cfg = resolve_model(&a.preset, a.config.as_deref(), a.size.as_deref())?;
                cfg.validate().map_err(anyhow::Error::msg)?;
                print!("{}", toml::to_string(&cfg)?);
                Ok(())
            }
        }
    });
}
