//! `md4all-data`: argument parsing and wiring only; the work is in the library.
use anyhow::{bail, Context};
use clap::{Parser, Subcommand};
use md4all_dataset::synth::{self, SynthConfig};
use md4all_runtime::cli::{self, InfoArgs, RuntimeArgs};
use std::path::PathBuf;

/// md4all datasets: manifests, the synthetic world, normalization statistics.
#[derive(Debug, Parser)]
#[command(name = "md4all-data", version, about)]
struct Cli {
    #[command(flatten)]
    runtime: RuntimeArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The libtorch version, thread counts, whether CUDA loaded, and the devices.
    Info(InfoArgs),
    /// Render the synthetic world: images in six conditions, depth, LiDAR, manifests.
    Synth(SynthArgs),
    /// Validate a manifest: files exist and decode, sizes match, neighbours resolve.
    Check(CheckArgs),
}

#[derive(Debug, clap::Args)]
struct SynthArgs {
    /// Output folder (new or empty; an earlier run of the same preset and seed is resumed).
    #[arg(long, default_value = "data/synth-tiny")]
    out: PathBuf,
    /// tiny (tests, demo), small (CPU benchmarks) or bench (renderer throughput at 192×640).
    #[arg(long, default_value = "tiny")]
    preset: String,
    /// A config file (TOML, the fields of data_manifests/synth-*.toml) instead of a preset.
    #[arg(long, conflicts_with = "preset")]
    config: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also write OUT/contact-sheet.png: one frame in all six conditions, its depth and LiDAR.
    #[arg(long)]
    preview: bool,
}

#[derive(Debug, clap::Args)]
struct CheckArgs {
    manifest: PathBuf,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

fn synth_cmd(a: &SynthArgs) -> anyhow::Result<()> {
    let cfg = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str::<SynthConfig>(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => SynthConfig::preset(&a.preset)?,
    };
    let bar = md4all_runtime::logging::progress(synth::frame_count(&cfg), "synth");
    let reports = synth::generate(&a.out, &cfg, a.seed, &|| bar.inc(1))?;
    bar.finish_and_clear();
    for r in &reports {
        tracing::info!(
            "{:<16} {:>5} frames ({} rendered, {} images) in {:.1} s: {:.1} frames/s",
            r.split,
            r.frames,
            r.rendered,
            r.images,
            r.seconds,
            r.frames_per_second
        );
    }
    if a.preview {
        let sheet = synth::contact_sheet(&cfg, a.seed, 5);
        let path = a.out.join("contact-sheet.png");
        md4all_runtime::fsutil::write_atomic(&path, &md4all_runtime::images::png_bytes(&sheet))
            .with_context(|| format!("writing {}", path.display()))?;
        tracing::info!("contact sheet: {}", path.display());
    }
    let summary = serde_json::json!({
        "out": a.out.display().to_string(),
        "seed": a.seed,
        "size": [cfg.height, cfg.width],
        "splits": reports,
    });
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

fn check_cmd(a: &CheckArgs) -> anyhow::Result<()> {
    let report = md4all_dataset::check::check(&a.manifest)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        for p in &report.problems {
            println!("{}:{}: {}", report.manifest, p.line, p.what);
        }
        println!("{}: {} samples ok, {} problems", report.manifest, report.samples_ok, report.problems.len());
    }
    if !report.is_ok() {
        bail!(
            "{} has {} problem(s); the first on line {}",
            report.manifest,
            report.problems.len(),
            report.problems[0].line
        );
    }
    Ok(())
}

fn main() {
    let args = Cli::parse();
    cli::exit_on_error(|| {
        args.runtime.start();
        match &args.command {
            Command::Info(a) => cli::info(&args.runtime, "md4all-data", a),
            Command::Synth(a) => synth_cmd(a),
            Command::Check(a) => check_cmd(a),
        }
    });
}
