//! `md4all-depth`: argument parsing and wiring only; the work is in the library.
use anyhow::Context;
use clap::Parser;
use md4all_dataset::manifest::Manifest;
use md4all_dataset::synth;
use md4all_depth::cli::{
    BenchArgs, Cli, Command, ConvertCommand, DaytimeStatsChoice, EvalArgs, ExportArgs, FlowArgs, OnOff,
    PictureArgs, PredictArgs, TableArgs, TrainArgs,
};
use md4all_depth::config::{DepthConfig, Method};
use md4all_depth::eval::{self, Predictor};
use md4all_depth::model::LoadedDepthNet;
use md4all_depth::train::TrainOptions;
use md4all_distributed::launch::Role;
use md4all_runtime::cli::{self, RuntimeArgs};
use std::path::PathBuf;

fn convert_cmd(c: &ConvertCommand) -> anyhow::Result<()> {
    use md4all_depth::md4all_checkpoint as m;
    match c {
        ConvertCommand::FromMd4all { input, out, method, normalization, size } => {
            let opts = m::ImportOptions { method: *method, normalization: *normalization, size: *size };
            let r = m::import(input, out, &opts)?;
            let t = &r.config.train;
            println!(
                "wrote {}: {} tensors, step {}, {} ResNet-{} at {}x{}, {:?} normalization, depth {}-{} m",
                out.display(),
                r.tensors,
                r.step,
                t.method.name(),
                r.config.model.encoder.layers,
                t.height,
                t.width,
                t.normalization,
                r.config.model.min_depth,
                r.config.model.max_depth
            );
            if let Some(teacher) = r.teacher {
                println!("wrote {}: the md4all-DD teacher", teacher.display());
            }
        }
        ConvertCommand::ToMd4all { input, out, teacher } => {
            let r = m::export(input, out, teacher.as_deref())?;
            for note in &r.notes {
                println!("note: {note}");
            }
            println!("wrote {}: {} tensors in md4all's layout", out.display(), r.tensors);
        }
    }
    Ok(())
}

/// A checkpoint, or the newest checkpoint of a run.
fn resolve_checkpoint(checkpoint: &Option<PathBuf>, run: &Option<PathBuf>) -> anyhow::Result<PathBuf> {
    match (checkpoint, run) {
        (Some(c), _) if c.is_dir() => md4all_runtime::RunDir::latest_checkpoint(c)
            .with_context(|| format!("{} holds no checkpoint", c.display())),
        (Some(c), _) => Ok(c.clone()),
        (None, Some(r)) => md4all_runtime::RunDir::latest_checkpoint(r).with_context(|| {
            format!(
                "{} holds no checkpoint: train first (md4all-depth train --run {})",
                r.display(),
                r.display()
            )
        }),
        (None, None) => anyhow::bail!("pass --checkpoint FILE or --run DIR"),
    }
}

/// The method the flags ask for: `--method`, else md4all-DD with a teacher, md4all-AD with a mix
/// or translations (`md4all-depth train --mix 0.66` is md4all-AD), else none (the config's or the
/// baseline).
fn implied_method(a: &TrainArgs) -> Option<Method> {
    a.method.or(if a.teacher.is_some() {
        Some(Method::Dd)
    } else if a.mix.is_some() || !a.translations.is_empty() {
        Some(Method::Ad)
    } else {
        None
    })
}

fn train_cmd(rt: &RuntimeArgs, a: &TrainArgs) -> anyhow::Result<()> {
    let distributed = match a.dist.role()? {
        Role::Launcher => return Ok(()),
        Role::Trainer(d) => d,
    };
    let (device, distributed) = md4all_distributed::launch::place(distributed, rt.device()?);
    let method = implied_method(a);
    let run = a.run.clone().unwrap_or_else(|| {
        PathBuf::from(format!("runs/depth-{:?}", method.unwrap_or(Method::Baseline)).to_lowercase())
    });
    let config = if a.resume {
        None
    } else {
        let default_preset = if a.data.is_some() { "md4all" } else { "demo" };
        let (mut cfg, from_file) = match (&a.config, &a.preset) {
            (Some(path), _) => {
                let text =
                    std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
                let cfg: DepthConfig =
                    toml::from_str(&text).with_context(|| format!("{}", path.display()))?;
                (cfg, true)
            }
            (None, p) => (DepthConfig::preset(p.as_deref().unwrap_or(default_preset))?, false),
        };
        // A config file keeps its own method and data unless a flag names others; a preset takes
        // the flags' (or their defaults).
        match method {
            Some(m) if !from_file || m != cfg.train.method => cfg = cfg.with_method(m),
            None if !from_file => cfg = cfg.with_method(Method::Baseline),
            _ => {}
        }
        if cfg.train.method == Method::Baseline && a.mix.is_some() {
            anyhow::bail!(
                "--mix: the baseline trains on the easy images alone; mixing is md4all-AD \
                 (--method ad), md4all-DD (--method dd) or supervised md4all-AD (--method supervised)"
            );
        }
        match &a.data {
            Some(d) => cfg.data.train = d.clone(),
            None if !from_file || cfg.data.train.as_os_str().is_empty() => {
                cfg.data.train = synth::default_world(&a.synth_preset)?.join("train.jsonl")
            }
            None => {}
        }
        if !from_file || !a.translations.is_empty() {
            cfg.data.translations = a.translations.clone();
        }
        if let Some(t) = &a.teacher {
            cfg.data.teacher = Some(resolve_checkpoint(&Some(t.clone()), &None)?);
        } else if !from_file {
            cfg.data.teacher = None;
        }
        if let Some(w) = &a.encoder_weights {
            cfg.data.encoder_weights = Some(w.clone());
        } else if !from_file {
            cfg.data.encoder_weights = None;
        }
        if let Some(x) = a.mix {
            cfg.train.mix_probability = x;
        }
        if !a.conditions.is_empty() {
            cfg.train.conditions = a.conditions.clone();
        }
        if !a.mix_conditions.is_empty() {
            cfg.train.mix_conditions = a.mix_conditions.clone();
        }
        if let Some(s) = a.size {
            let (h, w) = s.hw();
            cfg.train.height = h;
            cfg.train.width = w;
        }
        if let Some(e) = a.epochs {
            cfg.train.epochs = e;
        }
        if let Some(b) = a.batch {
            cfg.train.batch_size = b;
        }
        if let Some(lr) = a.lr {
            cfg.train.lr = lr;
        }
        if let Some(s) = a.seed {
            cfg.train.seed = s;
        }
        if let Some(p) = a.noise {
            cfg.train.noise.probability = p;
        }
        if let Some(r) = a.reduction {
            cfg.train.reduction = r;
        }
        if let Some(k) = a.accumulate {
            cfg.train.accumulate = k;
        }
        if let Some(v) = a.velocity_weight {
            if !(v >= 0.0 && v.is_finite()) {
                anyhow::bail!("--velocity-weight {v}: must be a number ≥ 0");
            }
            cfg.loss.velocity_weight = v;
        }
        if let Some(i) = a.pose_init {
            cfg.model.pose_init = i;
        }
        if let Some(n) = a.velocity_warmup {
            cfg.loss.velocity_warmup = n;
        }
        if let Some(n) = a.checkpoint_every {
            cfg.train.checkpoint_every = n;
        }
        if let Some(o) = a.pose_order {
            cfg.model.pose_key_first = o == md4all_depth::cli::PoseOrder::KeyFirst;
        }
        match a.daytime_stats {
            Some(DaytimeStatsChoice::Nuscenes) => {
                cfg.train.daytime_stats = Some(md4all_dataset::normalize::DaytimeStats::nuscenes())
            }
            Some(DaytimeStatsChoice::Robotcar) => {
                cfg.train.daytime_stats = Some(md4all_dataset::normalize::DaytimeStats::robotcar())
            }
            Some(DaytimeStatsChoice::Computed) => cfg.train.daytime_stats = None,
            None => {}
        }
        Some(cfg)
    };
    let rank = distributed.as_ref().map_or(0, |d| d.rank);
    let opts =
        TrainOptions { run, resume: a.resume, max_steps: a.max_steps, device, progress: true, distributed };
    let report = md4all_depth::train::train(config, &opts)?;
    // Rank 0 reports for the job (the same run; the other ranks wrote nothing).
    if rank == 0 {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    Ok(())
}

/// `--manifest`, or the synthetic world's test split (rendered on first use).
fn test_manifest(manifest: &Option<PathBuf>, synth_preset: &str) -> anyhow::Result<PathBuf> {
    Ok(match manifest {
        Some(m) => m.clone(),
        None => synth::default_world(synth_preset)?.join("test.jsonl"),
    })
}

fn eval_cmd(rt: &RuntimeArgs, a: &EvalArgs) -> anyhow::Result<()> {
    let device = rt.device()?;
    let ckpt = resolve_checkpoint(&a.checkpoint, &a.run)?;
    let manifest_path = test_manifest(&a.manifest, &a.synth_preset)?;
    let manifest = Manifest::read(&manifest_path)?;
    let model = LoadedDepthNet::load(&ckpt, device)?;
    let name = format!("{} ({})", model.config.train.method.name(), ckpt.display());
    let predictor = predictor(model, a.normalization, a.test_time_normalization, device);
    let run = eval::evaluate(&predictor, manifest, &name, a.batch, true, a.scoring)?;
    let stem_name =
        manifest_path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or("eval".into());
    let out = match (&a.out, &a.run) {
        (Some(o), _) => o.clone(),
        (None, Some(r)) => r.join("eval").join(&stem_name),
        (None, None) => ckpt.parent().unwrap_or(std::path::Path::new(".")).join(format!("eval-{stem_name}")),
    };
    eval::write_report(&run, &out, &a.cap.key())?;
    println!("{}", md4all_depth::metrics::markdown_conditions(&run.report, "raw", &a.cap.key()));
    eprintln!(
        "wrote {}.json and {}.md ({} images, {:.1} images/s)",
        out.display(),
        out.display(),
        run.report.images,
        run.images_per_second
    );
    Ok(())
}

/// `--normalization` if given, else the checkpoint's own (`--test-time-normalization on`) or the
/// dataset statistics (`off`).
fn predictor(
    model: LoadedDepthNet,
    mode: Option<md4all_depth::config::NormalizationMode>,
    test_time: OnOff,
    device: tch::Device,
) -> Predictor {
    match mode {
        Some(m) => Predictor::with_mode(model, Some(m), device),
        None => Predictor::new(model, test_time.on(), device),
    }
}

fn predict_cmd(rt: &RuntimeArgs, a: &PredictArgs) -> anyhow::Result<()> {
    let device = rt.device()?;
    let ckpt = resolve_checkpoint(&a.checkpoint, &a.run)?;
    let model = LoadedDepthNet::load(&ckpt, device)?;
    let predictor = predictor(model, a.normalization, a.test_time_normalization, device);
    let opts = md4all_depth::predict::PredictOptions {
        input: a.input.clone(),
        format: a.format,
        out: a.out.clone(),
        condition: a.condition,
        post_process: a.post_process,
        side_by_side: a.side_by_side,
        batch: a.batch,
        progress: true,
    };
    let report = md4all_depth::predict::predict(&predictor, &opts)?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

fn export_cmd(rt: &RuntimeArgs, a: &ExportArgs) -> anyhow::Result<()> {
    let device = rt.device()?;
    let ckpt = resolve_checkpoint(&a.checkpoint, &a.run)?;
    let model = LoadedDepthNet::load(&ckpt, device)?;
    md4all_depth::export::export(&model, &a.out)?;
    let (h, w) = (model.config.train.height, model.config.train.width);
    eprintln!(
        "wrote {}: forward(rgb [B, 3, {h}, {w}] in [0, 1]) -> depth in metres [B, 1, {h}, {w}]",
        a.out.display()
    );
    Ok(())
}

fn bench_cmd(rt: &RuntimeArgs, a: &BenchArgs) -> anyhow::Result<()> {
    let device = rt.device()?;
    let mut cfg = DepthConfig::preset(&a.preset)?.with_method(a.method);
    if let Some(s) = a.size {
        let (h, w) = s.hw();
        cfg.train.height = h;
        cfg.train.width = w;
    }
    cfg.train.batch_size = a.batch;
    if let Some(l) = a.layers {
        cfg.model.encoder.layers = l;
        cfg.model.pose_encoder.layers = l;
        cfg.model.adabins.encoder.layers = l;
    }
    if let Some(w) = a.width_mult {
        cfg.model.encoder.width = w;
        cfg.model.pose_encoder.width = w;
        cfg.model.adabins.encoder.width = w;
    }
    cfg.validate()?;
    let data = md4all_depth::bench::BenchData { manifest: a.manifest.clone(), workers: a.workers };
    let report = md4all_depth::bench::bench(&cfg, a.steps, a.warmup, device, &data)?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

fn picture_cmd(rt: &RuntimeArgs, a: &PictureArgs) -> anyhow::Result<()> {
    let device = rt.device()?;
    let manifest_path = test_manifest(&a.manifest, &a.synth_preset)?;
    let manifest = Manifest::read(&manifest_path)?;
    let predictors = a
        .run
        .iter()
        .map(|r| {
            let ck = resolve_checkpoint(&Some(r.clone()), &None)?;
            Ok(Predictor::new(LoadedDepthNet::load(&ck, device)?, true, device))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let img = md4all_depth::picture::comparison(
        &predictors,
        &manifest,
        &a.conditions,
        a.ground_truth,
        a.median_scaled,
    )?;
    if let Some(d) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    md4all_runtime::fsutil::write_atomic(&a.out, &md4all_runtime::images::png_bytes(&img))
        .with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!("wrote {} ({}×{})", a.out.display(), img.width(), img.height());
    Ok(())
}

fn table_cmd(a: &TableArgs) -> anyhow::Result<()> {
    // A NAME given several times is one row over those runs (seeds): mean ± sd.
    let mut rows: Vec<(String, Vec<md4all_depth::metrics::EvalReport>)> = Vec::new();
    for spec in &a.reports {
        let (name, path) =
            spec.split_once('=').with_context(|| format!("'{spec}': expected NAME=REPORT.json"))?;
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {path}"))?;
        let run: serde_json::Value = serde_json::from_str(&text).with_context(|| path.to_string())?;
        let report: md4all_depth::metrics::EvalReport = serde_json::from_value(run["report"].clone())
            .with_context(|| format!("{path}: not an `md4all-depth eval` report"))?;
        match rows.iter_mut().find(|(n, _)| n == name) {
            Some((_, runs)) => runs.push(report),
            None => rows.push((name.to_string(), vec![report])),
        }
    }
    let all = a.all.then_some("all");
    let conditions: Vec<&str> = all.into_iter().chain(a.conditions.iter().map(|c| c.name())).collect();
    if let Some(path) = &a.constant_depth {
        // A constant's median-scaled score, in the table's mode column whatever the mode: with
        // median scaling a constant becomes each image's median ground truth.
        let m = Manifest::read(path).with_context(|| format!("reading {}", path.display()))?;
        let buckets = md4all_depth::curve::constant_depth(&m, a.scoring, a.cap.0)?;
        let report = md4all_depth::metrics::EvalReport {
            model: "constant depth".into(),
            images: m.samples.len(),
            results: [(a.mode.as_str().to_string(), [(a.cap.key(), buckets)].into())].into(),
        };
        rows.push(("constant depth, median-scaled".into(), vec![report]));
    }
    let refs: Vec<(&str, Vec<&md4all_depth::metrics::EvalReport>)> =
        rows.iter().map(|(n, r)| (n.as_str(), r.iter().collect())).collect();
    let table = md4all_depth::metrics::markdown_comparison(&refs, a.mode.as_str(), &a.cap.key(), &conditions);
    print!("{table}");
    if let Some(out) = &a.out {
        md4all_runtime::fsutil::write_atomic(out, table.as_bytes())
            .with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(())
}

fn flow_cmd(a: &FlowArgs) -> anyhow::Result<()> {
    let path = match &a.manifest {
        Some(m) => m.clone(),
        None => synth::default_world(&a.synth_preset)?.join("train.jsonl"),
    };
    let m = md4all_dataset::manifest::Manifest::read(&path)
        .with_context(|| format!("reading {}", path.display()))?;
    let report = md4all_depth::flow::true_flow(&path, &m, a.width, a.samples)?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

fn curve_cmd(rt: &RuntimeArgs, a: &md4all_depth::cli::CurveArgs) -> anyhow::Result<()> {
    use md4all_depth::curve;
    if !md4all_depth::metrics::BUCKETS.contains(&a.bucket.as_str()) {
        anyhow::bail!("--bucket {}: not one of {}", a.bucket, md4all_depth::metrics::BUCKETS.join(", "));
    }
    let manifest = test_manifest(&a.manifest, &a.synth_preset)?;
    let opts = curve::CurveOptions {
        scoring: a.scoring,
        cap: a.cap.0,
        batch: a.batch,
        every: a.every,
        device: rt.device()?,
    };
    let c = curve::curve(&a.run, &manifest, &opts)?;
    let name = manifest.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or("eval".into());
    let out = a.out.clone().unwrap_or_else(|| a.run.join("eval").join(format!("curve-{name}")));
    curve::write(&c, &out, &a.bucket)?;
    println!("{}", curve::markdown(&c, &a.bucket));
    eprintln!("wrote {0}.json, {0}.md and {0}.svg ({1} checkpoints)", out.display(), c.points.len());
    Ok(())
}

fn main() {
    let args = Cli::parse();
    cli::exit_on_error(|| {
        args.runtime.start();
        match &args.command {
            Command::Info(a) => cli::info(&args.runtime, "md4all-depth", a),
            Command::Train(a) => train_cmd(&args.runtime, a),
            Command::Eval(a) => eval_cmd(&args.runtime, a),
            Command::Predict(a) => predict_cmd(&args.runtime, a),
            Command::Export(a) => export_cmd(&args.runtime, a),
            Command::Bench(a) => bench_cmd(&args.runtime, a),
            Command::Table(a) => table_cmd(a),
            Command::Flow(a) => flow_cmd(a),
            Command::Curve(a) => curve_cmd(&args.runtime, a),
            Command::Picture(a) => picture_cmd(&args.runtime, a),
            Command::Convert(c) => convert_cmd(c),
            Command::Pipeline(a) => {
                // The pipeline runner is the `md4all` binary; this alias runs it.
                let md4all = md4all_runtime::argv::find_tool("md4all")?;
                let status = std::process::Command::new(&md4all)
                    .arg("pipeline")
                    .args(&a.args)
                    .status()
                    .with_context(|| format!("starting {}", md4all.display()))?;
                if !status.success() {
                    anyhow::bail!("md4all pipeline failed ({status})");
                }
                Ok(())
            }
        }
    });
}
