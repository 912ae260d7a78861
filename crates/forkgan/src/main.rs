//! `forkgan`: argument parsing and wiring only; the work is in the library.
use anyhow::{bail, Context};
use clap::Parser;
use md4all_dataset::synth;
use md4all_dataset::Condition;
use md4all_distributed::launch::Role;
use md4all_forkgan::cli::{BenchArgs, Cli, Command, EvalArgs, TrainArgs, TranslateArgs};
use md4all_forkgan::model::{ForkGan, Translator};
use md4all_forkgan::train::{DataConfig, RunConfig, TrainOptions};
use md4all_forkgan::translate::TranslateOptions;
use md4all_forkgan::ForkGanConfig;
use md4all_runtime::cli::{self, InfoArgs, RuntimeArgs, Size};
use std::path::PathBuf;

fn train_cmd(rt: &RuntimeArgs, a: &TrainArgs) -> anyhow::Result<()> {
    let domain = a.domain;
    let run = a.run.clone().unwrap_or_else(|| PathBuf::from(format!("runs/forkgan-{domain}")));
    let distributed = match a.dist.role()? {
        Role::Launcher => return Ok(()),
        Role::Trainer(d) => d,
    };
    let (device, distributed) = md4all_distributed::launch::place(distributed, rt.device()?);
    let rank = distributed.as_ref().map_or(0, |d| d.rank);
    let opts = TrainOptions {
        run,
        resume: a.resume,
        init_from: a.init_from.clone(),
        max_steps: a.max_steps,
        device,
        progress: true,
        distributed,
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
        let mut model = resolve_model(preset, a.config.as_deref(), a.size)?;
        if let Some(e) = a.epochs {
            model.train.n_epochs = e.div_ceil(2);
            model.train.n_epochs_decay = e - model.train.n_epochs;
        }
        if let Some(s) = a.seed {
            model.seed = s;
        }
        model.train.amp |= a.amp;
        Some(RunConfig { model, data: DataConfig { domain, day, adverse } })
    };
    let report = md4all_forkgan::train::train(config, &opts)?;
    // Rank 0 reports for the job (the same run; the other ranks wrote nothing).
    if rank == 0 {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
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

/// A preset with a `--config` file's fields (flat or in their parts, [`ForkGanConfig::with_overrides`])
/// and a `--size` applied (train and config).
fn resolve_model(
    preset: &str,
    config: Option<&std::path::Path>,
    size: Option<Size>,
) -> anyhow::Result<ForkGanConfig> {
    let mut model = preset_config(preset)?;
    if let Some(p) = &config {
        let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        let overrides: toml::Table =
            toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
        model = model
            .with_overrides(overrides)
            .map_err(|e| anyhow::anyhow!("{}: not a ForkGAN config: {e}", p.display()))?;
    }
    if let Some(s) = size {
        let (h, w) = s.hw();
        model.image.set_size(h, w, h, w);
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
    if let Some(s) = a.size {
        let (h, w) = s.hw();
        cfg.image.set_size(h, w, h, w);
    }
    cfg.train.amp = a.amp;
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
                let cfg = resolve_model(&a.preset, a.config.as_deref(), a.size)?;
                cfg.validate()?;
                print!("{}", toml::to_string(&cfg)?);
                Ok(())
            }
        }
    });
}
