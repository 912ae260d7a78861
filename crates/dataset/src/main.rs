//! `md4all-data`: argument parsing and wiring only; the work is in the library.
use anyhow::{bail, Context};
use clap::Parser;
use md4all_dataset::cli::*;
use md4all_dataset::synth::{self, SynthConfig};
use md4all_runtime::cli;
use std::path::PathBuf;

fn manifest_cmd(c: &ManifestCommand) -> anyhow::Result<()> {
    use md4all_dataset::real;
    let report = match c {
        ManifestCommand::Nuscenes(a) => {
            let opts = real::nuscenes::Options {
                root: a.root.clone(),
                version: a.version.clone(),
                split: a.split.clone(),
                out: a.out.clone(),
                size: a.size.map(|s| s.hw()),
                conditions: a.conditions.clone(),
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
                size: a.size.hw(),
                condition: a.condition,
                split_file: a.split_file.clone(),
                intrinsics_scaling: a.gt.intrinsics_scaling,
                gt_size: a.gt.gt_size,
                rasterizer: a.gt.rasterizer.unwrap_or(real::Rasterizer::RobotcarSdk),
                scan_poses: a.scan_poses,
            };
            serde_json::to_value(real::robotcar::read(&opts)?.1)?
        }
        ManifestCommand::Merge(a) => {
            serde_json::to_value(md4all_dataset::merge::merge(&a.manifests, &a.out)?.1)?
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

fn synth_cmd(a: &SynthArgs) -> anyhow::Result<()> {
    let cfg = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str::<SynthConfig>(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => SynthConfig::preset(a.preset.as_deref().unwrap_or("tiny"))?,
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

fn prepare_cmd(a: &PrepareArgs) -> anyhow::Result<()> {
    use md4all_dataset::prepare;
    let opts = prepare::Options {
        manifest: a.manifest.clone(),
        out: a.out.clone(),
        size: a.size.hw(),
        crop: a.crop,
        intrinsics_scaling: a.intrinsics_scaling,
        format: a.format,
        quality: a.quality,
        shard: a.shard,
    };
    let report = prepare::prepare(&opts)?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

fn bench_cmd(a: &BenchArgs, device: tch::Device) -> anyhow::Result<()> {
    use md4all_dataset::augment::Reduction;
    use md4all_dataset::prepare::{self, ImageFormat};
    if let Some(n) = a.workers {
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().context("setting the worker count")?;
    }
    let (h, w) = a.size.hw();
    let manifest = match &a.manifest {
        Some(m) => m.clone(),
        None => bench_world(a)?,
    };
    let modes = if a.mode.is_empty() {
        vec![BenchMode::Raw, BenchMode::RawBox, BenchMode::PreparedPng, BenchMode::PreparedJpeg]
    } else {
        a.mode.clone()
    };
    let workers = rayon::current_num_threads();
    let mut results = Vec::new();
    for mode in modes {
        let (path, reduction, prepared) = match mode {
            BenchMode::Raw => (manifest.clone(), Reduction::None, None),
            BenchMode::RawBox => (manifest.clone(), Reduction::Box, None),
            BenchMode::PreparedPng | BenchMode::PreparedJpeg => {
                let format =
                    if mode == BenchMode::PreparedPng { ImageFormat::Png } else { ImageFormat::Jpeg };
                let root = manifest.parent().unwrap_or(std::path::Path::new("."));
                let name = root.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                let out = root.with_file_name(format!(
                    "{name}-prepared-{h}x{w}-{}",
                    serde_json::to_value(format)?.as_str().unwrap_or("")
                ));
                let opts = prepare::Options {
                    manifest: manifest.clone(),
                    out: out.clone(),
                    size: (h, w),
                    crop: Default::default(),
                    intrinsics_scaling: Default::default(),
                    format,
                    quality: 95,
                    shard: (0, 1),
                };
                let report = prepare::prepare(&opts)?;
                let bytes: u64 = walkdir::WalkDir::new(&out)
                    .into_iter()
                    .filter_map(Result::ok)
                    .filter_map(|e| e.metadata().ok())
                    .filter(|m| m.is_file())
                    .map(|m| m.len())
                    .sum();
                let m = report.manifest.context("the bench set was not prepared completely")?;
                (m, Reduction::None, Some((report.seconds, report.written, bytes)))
            }
        };
        let t = time_loader(a, &path, reduction, device)?;
        // What the faster modes change in the pixels: their keyframes against the raw mode's.
        let difference = match mode {
            BenchMode::Raw => None,
            _ => Some(keyframe_difference(&manifest, &path, reduction, (h, w))?),
        };
        let mut r = serde_json::json!({
            "mode": mode,
            "manifest": path.display().to_string(),
            "samples_in_manifest": t.samples_in_manifest,
            "frames_per_sample": t.frames,
            "samples_per_second": t.samples_per_second,
            "samples_per_second_per_worker": t.samples_per_second / workers as f64,
            "projected_16_workers": t.samples_per_second / workers as f64 * 16.0,
            "to_device_ms_per_batch": t.to_device_ms,
            "to_cpu_inputs_ms_per_batch": t.to_cpu_ms,
            "skipped": t.skipped,
        });
        if let Some((mean, max, frames)) = difference {
            r["levels_from_raw"] = serde_json::json!({"mean_abs": mean, "max_abs": max, "keyframes": frames});
        }
        if let Some((secs, written, bytes)) = prepared {
            r["prepare_seconds"] = serde_json::json!(secs);
            r["prepared_files_written"] = serde_json::json!(written);
            r["prepared_bytes"] = serde_json::json!(bytes);
        }
        results.push(r);
    }
    let report = serde_json::json!({
        "size": [h, w],
        "batch": a.batch,
        "batches_timed": a.batches,
        "workers": workers,
        "augmentation": if a.no_augmentation { "none" } else { "md4all (8-bit jitter on every sample, Gaussian noise on half)" },
        "device": format!("{device:?}"),
        "projection": "per-worker rate × 16: assumes the loader scales linearly with cores, as it does \
                       while workers decode independent samples",
        "timing": "samples_per_second: host batches delivered, each staged on --device and, on a GPU, \
                   converted to the network inputs there (to_device_ms_per_batch: the host time that \
                   took); to_cpu_inputs_ms_per_batch: the same conversion on this CPU, measured apart, \
                   which a CPU trainer does on its own thread",
        "results": results,
        "peak_rss_mb": md4all_runtime::fsutil::peak_rss_bytes().map(|b| b as f64 / 1048576.0),
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

/// The bench's synthetic set of --source-size JPEG triplets, rendered once.
fn bench_world(a: &BenchArgs) -> anyhow::Result<PathBuf> {
    let (sh, sw) = a.source_size.hw();
    let dir = PathBuf::from(format!("data/bench-loader-{sh}x{sw}"));
    // One training sequence of JPEGs at the tiny world's frame rate.
    let cfg = SynthConfig {
        train_sequences: 1,
        train_frames: 50,
        jpeg: true,
        frame_rate: SynthConfig::preset("tiny")?.frame_rate,
        ..SynthConfig::sized(sh, sw)
    };
    let bar = md4all_runtime::logging::progress(synth::frame_count(&cfg), "bench set");
    synth::generate(&dir, &cfg, 0, &|| bar.inc(1))?;
    bar.finish_and_clear();
    Ok(dir.join("train.jsonl"))
}

/// The mean and largest absolute difference, in 8-bit levels, between the keyframes of up to 8
/// samples of `other` (loaded with `reduction`) and the same samples of `raw` (one resize), and
/// how many keyframes were compared.
fn keyframe_difference(
    raw: &std::path::Path,
    other: &std::path::Path,
    reduction: md4all_dataset::augment::Reduction,
    (h, w): (u32, u32),
) -> anyhow::Result<(f64, u8, usize)> {
    use md4all_dataset::augment::{load_rgb8_with, Crop, Reduction};
    let (raw, other) = (md4all_dataset::Manifest::read(raw)?, md4all_dataset::Manifest::read(other)?);
    let (mut sum, mut count, mut max, mut frames) = (0u64, 0u64, 0u8, 0);
    for s in other.samples.iter().take(8) {
        let Some(r) = raw.samples.iter().find(|r| r.id == s.id) else { continue };
        let (a, _) = load_rgb8_with(&raw.resolve(&r.image), &Crop::default(), w, h, Reduction::None)?;
        let (b, _) = load_rgb8_with(&other.resolve(&s.image), &Crop::default(), w, h, reduction)?;
        for (x, y) in a.as_raw().iter().zip(b.as_raw()) {
            let d = x.abs_diff(*y);
            sum += u64::from(d);
            max = max.max(d);
        }
        count += a.as_raw().len() as u64;
        frames += 1;
    }
    Ok((sum as f64 / count.max(1) as f64, max, frames))
}

/// What `time_loader` measured.
struct LoaderTiming {
    samples_per_second: f64,
    frames: usize,
    skipped: usize,
    samples_in_manifest: usize,
    to_device_ms: f64,
    to_cpu_ms: f64,
}

/// md4all's training loader on `manifest`, after one warm-up batch: every host batch is staged
/// on `device` and, on a GPU, made into network inputs there (as `md4all-depth train` does); the
/// same conversion on the CPU is timed apart, on the warm-up batch.
fn time_loader(
    a: &BenchArgs,
    manifest: &std::path::Path,
    reduction: md4all_dataset::augment::Reduction,
    device: tch::Device,
) -> anyhow::Result<LoaderTiming> {
    use md4all_dataset::loader::{Loader, LoaderConfig};
    use md4all_dataset::normalize::{DaytimeStats, Normalization};
    let (h, w) = a.size.hw();
    let m = md4all_dataset::Manifest::read(manifest)?;
    let cfg = LoaderConfig {
        height: h,
        width: w,
        batch_size: a.batch,
        normalization: Normalization::Daytime { stats: DaytimeStats::nuscenes() },
        repeat: (a.batch * (a.batches + 1)).div_ceil(m.samples.len().max(1)),
        skip_bad: a.skip_bad,
        reduction,
        ..LoaderConfig::default()
    };
    let cfg = if a.no_augmentation {
        LoaderConfig {
            jitter: None,
            noise: md4all_dataset::augment::NoiseConfig { probability: 0.0, ..cfg.noise },
            ..cfg
        }
    } else {
        cfg
    };
    let n_samples = m.samples.len();
    let loader = Loader::new(m, cfg, 0);
    let mut batches = loader.epoch(0, 0);
    let first = batches.next().context("the manifest yields no batch")??;
    let start = std::time::Instant::now();
    let (mut timed, mut to_device, mut batches_timed) = (0usize, 0.0, 0usize);
    for b in batches.by_ref().take(a.batches) {
        let b = b?;
        let t = std::time::Instant::now();
        if device.is_cuda() {
            let _on_device = b.to_device(device);
        }
        to_device += t.elapsed().as_secs_f64();
        timed += b.len();
        batches_timed += 1;
    }
    if let tch::Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
    let secs = start.elapsed().as_secs_f64();
    let reps = 3;
    let t = std::time::Instant::now();
    for _ in 0..reps {
        let _inputs = first.to_device(tch::Device::Cpu);
    }
    Ok(LoaderTiming {
        samples_per_second: timed as f64 / secs.max(1e-9),
        frames: first.color.len(),
        skipped: loader.skipped(),
        samples_in_manifest: n_samples,
        to_device_ms: 1e3 * to_device / batches_timed.max(1) as f64,
        to_cpu_ms: 1e3 * t.elapsed().as_secs_f64() / reps as f64,
    })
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
            Command::Bench(a) => bench_cmd(a, args.runtime.device()?),
            Command::Prepare(a) => prepare_cmd(a),
            Command::Manifest(c) => manifest_cmd(c),
            Command::Export(c) => export_cmd(c),
        }
    });
}
