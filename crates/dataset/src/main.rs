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
    /// Day and night normalization statistics of a training set (md4all's time-dependent norm).
    Stats(StatsArgs),
    /// Loader throughput (samples/s) and peak memory, as JSON.
    Bench(BenchArgs),
    /// Manifests of a real dataset: nuscenes, robotcar, bdd100k or folder.
    #[command(subcommand)]
    Manifest(ManifestCommand),
    /// The synthetic world written in a real dataset's on-disk format (the readers' fixtures).
    #[command(subcommand)]
    Export(ExportCommand),
}

#[derive(Debug, Subcommand)]
enum ManifestCommand {
    /// nuScenes: CAM_FRONT keyframes of the official train or val scenes, LiDAR depth GT.
    Nuscenes(NuscenesArgs),
    /// BDD100K: one manifest per domain (day, night, rain, night-rain, snow, fog) from the labels.
    Bdd100k(Bdd100kArgs),
    /// Folders: ROOT/day/, ROOT/night/, … of images, one manifest per folder (no depth).
    Folder(FolderArgs),
    /// Oxford RobotCar: one traversal's stereo/left triplets, VO, LMS-front depth GT.
    Robotcar(RobotcarArgs),
}

#[derive(Debug, clap::Args)]
struct RobotcarArgs {
    /// The traversal folder (e.g. …/2014-12-09-13-21-02): stereo/left/, stereo.timestamps, vo/, lms_front/.
    #[arg(long)]
    root: PathBuf,
    /// The SDK's models/ folder; default ROOT/../models.
    #[arg(long)]
    models: Option<PathBuf>,
    /// The SDK's extrinsics/ folder; default ROOT/../extrinsics.
    #[arg(long)]
    extrinsics: Option<PathBuf>,
    /// Output folder: TRAVERSAL.jsonl, images/, depth/.
    #[arg(long)]
    out: PathBuf,
    /// Training size HxW.
    #[arg(long, default_value = "320x544")]
    size: String,
    /// The traversal's condition (known for md4all's day and night traversals).
    #[arg(long)]
    condition: Option<String>,
    /// A WSGD-style split file naming the keyframes (one timestamp or image path a line).
    #[arg(long)]
    split_file: Option<PathBuf>,
    /// The pose of each LMS scan: sdk (md4all's ground truth, the SDK's pairing and no
    /// interpolation) or interpolated (each scan at its own time).
    #[arg(long, value_enum, default_value = "sdk")]
    scan_poses: md4all_dataset::real::robotcar::ScanPoses,
    #[command(flatten)]
    gt: GroundTruthArgs,
}

#[derive(Debug, clap::Args)]
struct Bdd100kArgs {
    /// The bdd100k/ folder: holds images/100k/SPLIT/ and labels/.
    #[arg(long)]
    root: PathBuf,
    /// train or val.
    #[arg(long, default_value = "train")]
    split: String,
    /// The label JSON; default labels/bdd100k_labels_images_SPLIT.json or labels/det_20/det_SPLIT.json.
    #[arg(long)]
    labels: Option<PathBuf>,
    /// Output folder: DOMAIN.jsonl.
    #[arg(long)]
    out: PathBuf,
    /// Take every image as 1280x720 instead of reading its header.
    #[arg(long)]
    assume_size: bool,
}

#[derive(Debug, clap::Args)]
struct FolderArgs {
    /// Holds day/, night/, rain/, … folders of images.
    #[arg(long)]
    root: PathBuf,
    /// Output folder: NAME.jsonl per domain folder.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, Subcommand)]
enum ExportCommand {
    /// A nuScenes-format dataset (JSON tables, samples/, sweeps/, LIDAR_TOP .pcd.bin).
    Nuscenes(ExportArgs),
    /// A BDD100K-format folder (images/100k/SPLIT/*.jpg, labels with timeofday and weather).
    Bdd100k(ExportArgs),
    /// RobotCar-format traversals (Bayer GBRG PNGs, timestamps, VO csv, LMS-front scans, models).
    Robotcar(ExportArgs),
}

#[derive(Debug, clap::Args)]
struct NuscenesArgs {
    /// The dataset root: holds VERSION/ (the JSON tables), samples/ and sweeps/.
    #[arg(long)]
    root: PathBuf,
    /// v1.0-trainval or v1.0-mini.
    #[arg(long, default_value = "v1.0-trainval")]
    version: String,
    /// train or val (the official scene split; mini_train / mini_val with v1.0-mini).
    #[arg(long)]
    split: String,
    /// Output folder: SPLIT.jsonl, depth/, and images/ when resizing.
    #[arg(long)]
    out: PathBuf,
    /// Resize the images to HxW (md4all trains at 320x576); default: native 900x1600. The ground
    /// truth stays at 900x1600 unless --gt-size images.
    #[arg(long)]
    size: Option<String>,
    /// Conditions to keep (comma-separated); default day-clear for train, all for val.
    #[arg(long, value_delimiter = ',')]
    conditions: Option<Vec<String>>,
    /// Keep static train keyframes (mean speed < 0.5 m/s).
    #[arg(long)]
    keep_static: bool,
    /// Whose speed the static filter measures: ego (md4all) or camera.
    #[arg(long, value_enum, default_value = "ego")]
    static_speed: md4all_dataset::real::nuscenes::StaticSpeed,
    /// Intrinsics from each sample's own calibration, or md4all's first CAM_FRONT record.
    #[arg(long, value_enum, default_value = "own")]
    calibration: md4all_dataset::real::nuscenes::Calibration,
    #[command(flatten)]
    gt: GroundTruthArgs,
}

/// How a reader resizes intrinsics and writes ground truth (docs/parity.md).
#[derive(Debug, clap::Args)]
struct GroundTruthArgs {
    /// How the intrinsics follow the resize: md4all (K·scale) or pixel-centre.
    #[arg(long, value_enum, default_value = "md4all")]
    intrinsics_scaling: md4all_dataset::augment::IntrinsicsScaling,
    /// Ground truth at the camera's native size (md4all) or at the images' size.
    #[arg(long, value_enum, default_value = "native")]
    gt_size: md4all_dataset::real::GroundTruthSize,
    /// How LiDAR points become pixels (default: md4all's rule for the dataset).
    #[arg(long, value_enum)]
    rasterizer: Option<md4all_dataset::real::Rasterizer>,
}

#[derive(Debug, clap::Args)]
struct ExportArgs {
    /// A synthetic world (`md4all-data synth --out DIR`).
    #[arg(long)]
    world: PathBuf,
    /// A new or empty output folder.
    #[arg(long)]
    out: PathBuf,
    /// nuScenes only: v1.0-trainval or v1.0-mini (ignored by the others).
    #[arg(long, default_value = "v1.0-trainval")]
    version: String,
}

fn parse_conditions(list: &Option<Vec<String>>) -> anyhow::Result<Option<Vec<md4all_dataset::Condition>>> {
    list.as_ref()
        .map(|l| l.iter().map(|c| c.parse().map_err(anyhow::Error::from)).collect::<anyhow::Result<Vec<_>>>())
        .transpose()
}

fn manifest_cmd(c: &ManifestCommand) -> anyhow::Result<()> {
    use md4all_dataset::real;
    let report = match c {
        ManifestCommand::Nuscenes(a) => {
            let opts = real::nuscenes::Options {
                root: a.root.clone(),
                version: a.version.clone(),
                split: a.split.clone(),
                out: a.out.clone(),
                size: a.size.as_deref().map(md4all_runtime::cli::parse_hw).transpose()?,
                conditions: parse_conditions(&a.conditions)?,
                static_filter: !a.keep_static,
                static_speed: a.static_speed,
                calibration: a.calibration,
                intrinsics_scaling: a.gt.intrinsics_scaling,
                gt_size: a.gt.gt_size,
                rasterizer: a.gt.rasterizer.unwrap_or(real::Rasterizer::NuscenesDevkit),
            };
            serde_json::to_value(real::nuscenes::read(&opts)?.1)?
        }
        ManifestCommand::Bdd100k(a) => {
            let opts = real::bdd100k::Options {
                root: a.root.clone(),
                split: a.split.clone(),
                labels: a.labels.clone(),
                out: a.out.clone(),
                read_sizes: !a.assume_size,
            };
            serde_json::to_value(real::bdd100k::read(&opts)?.1)?
        }
        ManifestCommand::Folder(a) => serde_json::to_value(real::folder_domains::read(&a.root, &a.out)?.1)?,
        ManifestCommand::Robotcar(a) => {
            let parent = a.root.parent().map(|p| p.to_path_buf()).unwrap_or_default();
            let opts = real::robotcar::Options {
                root: a.root.clone(),
                models: a.models.clone().unwrap_or_else(|| parent.join("models")),
                extrinsics: a.extrinsics.clone().unwrap_or_else(|| parent.join("extrinsics")),
                out: a.out.clone(),
                size: md4all_runtime::cli::parse_hw(&a.size)?,
                condition: a.condition.as_deref().map(str::parse).transpose()?,
                split_file: a.split_file.clone(),
                intrinsics_scaling: a.gt.intrinsics_scaling,
                gt_size: a.gt.gt_size,
                rasterizer: a.gt.rasterizer.unwrap_or(real::Rasterizer::RobotcarSdk),
                scan_poses: a.scan_poses,
            };
            serde_json::to_value(real::robotcar::read(&opts)?.1)?
        }
    };
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

fn export_cmd(c: &ExportCommand) -> anyhow::Result<()> {
    use md4all_dataset::export;
    let summary = match c {
        ExportCommand::Nuscenes(a) => {
            let e = export::nuscenes::export(&a.world, &a.out, &a.version)?;
            serde_json::json!({
                "out": a.out.display().to_string(),
                "version": e.version,
                "scenes": e.scenes.len(),
                "sample_data": e.sample_data,
                "points": e.points,
                "seconds": e.seconds,
            })
        }
        ExportCommand::Bdd100k(a) => {
            let e = export::bdd100k::export(&a.world, &a.out)?;
            serde_json::json!({
                "out": a.out.display().to_string(),
                "images": e.images.len(),
                "labels": e.labels,
                "seconds": e.seconds,
            })
        }
        ExportCommand::Robotcar(a) => {
            let e = export::robotcar::export(&a.world, &a.out)?;
            serde_json::json!({
                "out": a.out.display().to_string(),
                "traversals": e.traversals.iter().map(|t| &t.name).collect::<Vec<_>>(),
                "seconds": e.seconds,
            })
        }
    };
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

#[derive(Debug, clap::Args)]
struct StatsArgs {
    manifest: PathBuf,
    /// Translations to include (CONDITION=FOLDER or a translations .jsonl); repeatable.
    #[arg(long)]
    translations: Vec<String>,
    /// Where to write the statistics (TOML); printed to stdout as well.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
struct BenchArgs {
    /// A manifest to load; without one, a synthetic set of --source-size JPEGs is rendered once
    /// into data/bench-loader-HxW and reused.
    #[arg(long)]
    manifest: Option<PathBuf>,
    /// Source image size HxW for the generated set.
    #[arg(long, default_value = "900x1600")]
    source_size: String,
    /// Network input size HxW.
    #[arg(long, default_value = "320x576")]
    size: String,
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Batches to time (after one warm-up batch).
    #[arg(long, default_value_t = 12)]
    batches: usize,
    /// Decoding threads (the rayon pool); compare with a DataLoader's num_workers.
    #[arg(long)]
    workers: Option<usize>,
    /// Skip samples whose files fail to load, and report how many.
    #[arg(long)]
    skip_bad: bool,
}

#[derive(Debug, clap::Args)]
struct SynthArgs {
    /// Output folder (new or empty; an earlier run of the same preset and seed is resumed).
    #[arg(long, default_value = "data/synth-tiny")]
    out: PathBuf,
    /// tiny (tests), demo (`make demo`), small (CPU benchmarks) or bench (renderer throughput at
    /// 192×640).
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

fn stats_cmd(a: &StatsArgs) -> anyhow::Result<()> {
    use md4all_dataset::translations::{attach, TranslationSource};
    let mut m = md4all_dataset::Manifest::read(&a.manifest)?;
    let sources =
        a.translations.iter().map(|t| TranslationSource::parse(t)).collect::<Result<Vec<_>, _>>()?;
    if !sources.is_empty() {
        let report = attach(&mut m, &sources)?;
        tracing::info!("translations: {}", report.summary());
    }
    let stats = md4all_dataset::stats::compute(&m, None)?;
    let text = toml::to_string(&stats)?;
    if let Some(out) = &a.out {
        md4all_runtime::fsutil::write_atomic(out, text.as_bytes())
            .with_context(|| format!("writing {}", out.display()))?;
    }
    print!("{text}");
    Ok(())
}

fn bench_cmd(a: &BenchArgs) -> anyhow::Result<()> {
    use md4all_dataset::loader::{Loader, LoaderConfig};
    use md4all_dataset::normalize::{DaytimeStats, Normalization};
    if let Some(n) = a.workers {
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().context("setting the worker count")?;
    }
    let (h, w) = cli::parse_hw(&a.size)?;
    let manifest = match &a.manifest {
        Some(m) => m.clone(),
        None => {
            let (sh, sw) = cli::parse_hw(&a.source_size)?;
            let dir = PathBuf::from(format!("data/bench-loader-{sh}x{sw}"));
            let cfg = SynthConfig {
                height: sh,
                width: sw,
                train_sequences: 1,
                train_frames: 50,
                gan_sequences: 0,
                gan_frames: 0,
                val_sequences: 0,
                val_frames: 0,
                test_sequences: 0,
                test_frames: 0,
                oracle: false,
                jpeg: true,
                ..SynthConfig::preset("tiny")?
            };
            let bar = md4all_runtime::logging::progress(synth::frame_count(&cfg), "bench set");
            synth::generate(&dir, &cfg, 0, &|| bar.inc(1))?;
            bar.finish_and_clear();
            dir.join("train.jsonl")
        }
    };
    let m = md4all_dataset::Manifest::read(&manifest)?;
    let cfg = LoaderConfig {
        height: h,
        width: w,
        batch_size: a.batch,
        normalization: Normalization::Daytime { stats: DaytimeStats::nuscenes() },
        repeat: (a.batch * (a.batches + 1)).div_ceil(m.samples.len().max(1)),
        skip_bad: a.skip_bad,
        ..LoaderConfig::default()
    };
    let n_samples = m.samples.len();
    let loader = Loader::new(m, cfg, 0);
    let mut batches = loader.epoch(0, 0);
    let first = batches.next().context("the manifest yields no batch")??;
    let start = std::time::Instant::now();
    let mut timed = 0usize;
    for b in batches.by_ref().take(a.batches) {
        timed += b?.len();
    }
    let secs = start.elapsed().as_secs_f64();
    let report = serde_json::json!({
        "manifest": manifest.display().to_string(),
        "samples_in_manifest": n_samples,
        "frames_per_sample": first.color.len(),
        "size": [h, w],
        "batch": a.batch,
        "batches_timed": a.batches,
        "workers": rayon::current_num_threads(),
        "samples_per_second": timed as f64 / secs.max(1e-9),
        "seconds": secs,
        "skipped": loader.skipped(),
        "peak_rss_mb": md4all_runtime::fsutil::peak_rss_bytes().map(|b| b as f64 / 1048576.0),
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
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
            Command::Stats(a) => stats_cmd(a),
            Command::Bench(a) => bench_cmd(a),
            Command::Manifest(c) => manifest_cmd(c),
            Command::Export(c) => export_cmd(c),
        }
    });
}
