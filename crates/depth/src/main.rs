//! `md4all-depth`: argument parsing and wiring only; the work is in the library.
use anyhow::Context;
use clap::{Parser, Subcommand};
use md4all_dataset::manifest::Manifest;
use md4all_dataset::synth;
use md4all_depth::config::{DepthConfig, Method};
use md4all_depth::eval::{self, Predictor};
use md4all_depth::model::LoadedDepthNet;
use md4all_depth::train::TrainOptions;
use md4all_runtime::cli::{self, InfoArgs, RuntimeArgs};
use std::path::PathBuf;

/// md4all depth: baseline, md4all-AD, md4all-DD and supervised training, evaluation per condition.
#[derive(Debug, Parser)]
#[command(name = "md4all-depth", version, about)]
struct Cli {
    #[command(flatten)]
    runtime: RuntimeArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
#[allow(clippy::large_enum_variant)] // parsed once per process: the size does not matter
enum Command {
    /// The libtorch version, thread counts, whether CUDA loaded, and the devices.
    Info(InfoArgs),
    /// Train the baseline, md4all-AD or md4all-DD (default: on the synthetic world).
    Train(TrainArgs),
    /// Evaluate a checkpoint per condition and distance cap (JSON and Markdown).
    Eval(EvalArgs),
    /// Depth maps of a folder or manifest: 16-bit PNGs, coloured PNGs with a colour bar.
    Predict(PredictArgs),
    /// The trained depth net as TorchScript (tracing), loadable without this toolkit.
    Export(ExportArgs),
    /// Training samples/s and peak memory for a size, batch, method and device, as JSON.
    Bench(BenchArgs),
    /// Compare eval reports in the paper's table shape (absRel, RMSE, δ1 per condition).
    Table(TableArgs),
    /// One row per condition: input | each model's depth | ground truth, as a PNG.
    Picture(PictureArgs),
    /// Run a whole pipeline file (data, ForkGAN, translation, depth runs, eval, tables, picture).
    Pipeline(PipelineArgs),
    /// md4all's checkpoints to and from this toolkit's (the tensor half of
    /// scripts/convert_md4all_checkpoint.py, which reads and writes the .ckpt).
    #[command(subcommand)]
    Convert(ConvertCommand),
}

#[derive(Debug, Subcommand)]
enum ConvertCommand {
    /// md4all's state_dict in safetensors (format md4all-lightning) -> a checkpoint here; an
    /// md4all-DD file's teacher goes to OUT's .teacher.safetensors sibling.
    FromMd4all {
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Default: from md4all's config in the file (DD with a supervised weight, AD with
        /// translations, else the baseline).
        #[arg(long, value_enum)]
        method: Option<Method>,
        /// Default: md4all's NORMALIZE.MODE in the file.
        #[arg(long, value_enum)]
        normalization: Option<md4all_depth::config::NormalizationMode>,
        /// The network input HxW. Default: md4all's RESIZE in the file, else 320x576.
        #[arg(long, value_parser = cli::parse_hw)]
        size: Option<(u32, u32)>,
    },
    /// A checkpoint here -> md4all's complete state_dict in safetensors, for
    /// scripts/convert_md4all_checkpoint.py to save as a Lightning .ckpt.
    ToMd4all {
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// md4all-DD's teacher checkpoint (default: the one its config names).
        #[arg(long)]
        teacher: Option<PathBuf>,
    },
}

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

#[derive(Debug, clap::Args)]
struct PictureArgs {
    /// A run folder or checkpoint per depth column (repeatable, in column order).
    #[arg(long, required = true)]
    run: Vec<PathBuf>,
    /// A manifest with ground truth (default: the synthetic world's test.jsonl).
    #[arg(long)]
    manifest: Option<PathBuf>,
    #[arg(long, default_value = "tiny")]
    synth_preset: String,
    /// Conditions, one row each, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "day-clear,night,day-rain,night-rain,fog,snow")]
    conditions: Vec<md4all_dataset::Condition>,
    #[arg(long, value_enum, default_value = "lidar")]
    ground_truth: eval::GroundTruth,
    /// Multiply each prediction by median(GT)/median(prediction) over the image's ground truth
    /// before colouring it (the eval's `gt` mode): shows the structure of a model whose metric
    /// scale is off.
    #[arg(long)]
    median_scaled: bool,
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, clap::Args)]
struct PipelineArgs {
    /// The pipeline file (pipelines/demo.toml is `make demo`).
    file: PathBuf,
}

#[derive(Debug, clap::Args)]
struct TableArgs {
    /// NAME=REPORT.json, one per row (the JSON `md4all-depth eval` writes).
    #[arg(required = true)]
    reports: Vec<String>,
    /// raw, pp, gt (median-scaled) or pp_gt.
    #[arg(long, default_value = "raw")]
    mode: String,
    #[arg(long, default_value = "80")]
    cap: String,
    /// Conditions, comma-separated.
    #[arg(long, default_value = "day-clear,night,day-rain,night-rain,fog,snow")]
    conditions: String,
    /// Also write the table to this file.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
struct PredictArgs {
    /// A folder (recursively) or a manifest of images.
    #[arg(long = "in")]
    input: PathBuf,
    /// Output folder (mirrors the inputs' relative paths).
    #[arg(long)]
    out: PathBuf,
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long)]
    run: Option<PathBuf>,
    /// The condition label of folder inputs (selects the normalization statistics).
    #[arg(long, default_value = "day-clear")]
    condition: String,
    /// Test-time normalization by the condition label; off = dataset statistics.
    #[arg(long, default_value = "on", value_parser = ["on", "off"])]
    test_time_normalization: String,
    /// The input normalization instead of the checkpoint's own (`image`: md4all's test_simple.py,
    /// for images whose daytime is unknown); overrides --test-time-normalization.
    #[arg(long, value_enum)]
    normalization: Option<md4all_depth::config::NormalizationMode>,
    /// png: 16-bit depth and coloured depth at the input's size; md4all: test_simple.py's
    /// <name>_depth.npy and <name>_inv_depth.jpg at the network size.
    #[arg(long, value_enum, default_value = "png")]
    format: md4all_depth::predict::OutputFormat,
    /// Flip post-processing.
    #[arg(long)]
    post_process: bool,
    /// Also write the input beside its coloured depth.
    #[arg(long)]
    side_by_side: bool,
    #[arg(long, default_value_t = 4)]
    batch: usize,
}

#[derive(Debug, clap::Args)]
struct ExportArgs {
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long)]
    run: Option<PathBuf>,
    /// The TorchScript file to write (e.g. depth.pt).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, clap::Args)]
struct BenchArgs {
    #[arg(long, value_enum, default_value = "baseline")]
    method: Method,
    /// md4all (ResNet-18, width 64), demo or tiny.
    #[arg(long, default_value = "md4all")]
    preset: String,
    /// Size HxW (default: the preset's).
    #[arg(long)]
    size: Option<String>,
    #[arg(long, default_value_t = 2)]
    batch: usize,
    /// ResNet depth (18, 50…) and base width (64 = torchvision), overriding the preset's.
    #[arg(long)]
    layers: Option<u32>,
    #[arg(long)]
    width_mult: Option<i64>,
    /// Timed steps after the warm-up.
    #[arg(long, default_value_t = 5)]
    steps: usize,
    #[arg(long, default_value_t = 1)]
    warmup: usize,
}

#[derive(Debug, clap::Args)]
struct TrainArgs {
    /// baseline (day-clear, Monodepth2 + velocity), ad (md4all-AD), dd (md4all-DD) or
    /// supervised (AdaBins on ground truth; with --mix, supervised md4all-AD). Default: the
    /// method of --config; else dd with --teacher, ad with --mix or --translations, else baseline.
    #[arg(long, value_enum)]
    method: Option<Method>,
    /// Probability x that the depth input is a translation (AD, DD; supervised md4all-AD).
    /// md4all nuScenes: 0.66; supervised default 0 (plain AdaBins).
    #[arg(long)]
    mix: Option<f64>,
    /// Conditions of the training manifest to train on, comma-separated (default day-clear),
    /// e.g. day-clear,day-rain for AdaBins on all weathers (the synthetic world's
    /// train-all.jsonl has every condition, with each condition's own LiDAR).
    #[arg(long, value_delimiter = ',')]
    conditions: Vec<md4all_dataset::Condition>,
    /// Conditions the mixer may translate to, comma-separated (default: night,day-rain;
    /// supervised: day-rain).
    #[arg(long, value_delimiter = ',')]
    mix_conditions: Vec<md4all_dataset::Condition>,
    /// The easy training manifest; without it the synthetic world's train.jsonl (rendered into
    /// data/synth-<synth-preset> on first use).
    #[arg(long)]
    data: Option<PathBuf>,
    #[arg(long, default_value = "tiny")]
    synth_preset: String,
    /// Translations for AD/DD (repeatable): a `forkgan translate` output (folder with
    /// translations.jsonl, or the .jsonl), COND=FOLDER, or `oracle` (the manifest's own).
    #[arg(long)]
    translations: Vec<String>,
    /// md4all-DD's frozen teacher: a baseline checkpoint or run folder (its newest checkpoint).
    #[arg(long)]
    teacher: Option<PathBuf>,
    /// A torchvision ResNet state dict in safetensors for both encoders (see
    /// scripts/convert_torchvision_resnet.py); without it the encoders start from scratch.
    #[arg(long)]
    encoder_weights: Option<PathBuf>,
    /// md4all (the paper: ResNet-18 at 320×576, batch 16, 20 epochs; the default with --data),
    /// demo (narrow, 64×192; the default on the synthetic world) or tiny (tests).
    #[arg(long)]
    preset: Option<String>,
    /// A complete DepthConfig TOML (e.g. a run's config.toml) instead of a preset: its method,
    /// data, translations and teacher are used unless the flags name others.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Training size HxW (multiples of 32).
    #[arg(long)]
    size: Option<String>,
    #[arg(long)]
    epochs: Option<u64>,
    #[arg(long)]
    batch: Option<usize>,
    /// The learning rate (the preset's otherwise; the CPU demo trains its self-supervised
    /// models at 1e-4, where 64×192 frames do not collapse to a flat disparity).
    #[arg(long)]
    lr: Option<f64>,
    /// Share of samples whose network inputs get md4all's noise (md4all: 0.5 for AD and DD on
    /// nuScenes, 0 for its baselines and on RobotCar).
    #[arg(long)]
    noise: Option<f64>,
    /// The day/night statistics of daytime normalization: md4all's nuScenes or RobotCar values,
    /// or computed from the training set when the run starts (default: the preset's; md4all:
    /// nuscenes; the CPU presets: computed).
    #[arg(long, value_parser = ["nuscenes", "robotcar", "computed"])]
    daytime_stats: Option<String>,
    /// Stop after this many steps in total.
    #[arg(long)]
    max_steps: Option<u64>,
    #[arg(long)]
    seed: Option<u64>,
    /// Run folder (default runs/depth-<method>).
    #[arg(long)]
    run: Option<PathBuf>,
    /// Continue the run in --run from its newest checkpoint.
    #[arg(long)]
    resume: bool,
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

#[derive(Debug, clap::Args)]
struct EvalArgs {
    /// The checkpoint (or a run folder: its newest checkpoint).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// The run whose newest checkpoint to evaluate; the report goes to its eval/.
    #[arg(long)]
    run: Option<PathBuf>,
    /// A manifest with ground truth (default: the synthetic world's test.jsonl).
    #[arg(long)]
    manifest: Option<PathBuf>,
    #[arg(long, default_value = "tiny")]
    synth_preset: String,
    /// Test-time normalization by the condition label (md4all); off = dataset statistics.
    #[arg(long, default_value = "on", value_parser = ["on", "off"])]
    test_time_normalization: String,
    /// The input normalization instead of the checkpoint's own (md4all's eval configs:
    /// `eval_md4allDDa_*` = the checkpoint's daytime by the condition label, the default;
    /// `*_wo_daytime_norm_*` = dataset); overrides --test-time-normalization.
    #[arg(long, value_enum)]
    normalization: Option<md4all_depth::config::NormalizationMode>,
    /// Report path stem (writes STEM.json and STEM.md); default <run>/eval/<manifest name>.
    #[arg(long)]
    out: Option<PathBuf>,
    /// The cap (m) of the printed table. nuScenes 80, RobotCar 50.
    #[arg(long, default_value = "80")]
    cap: String,
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// lidar (the samples' `depth`, as a real dataset gives it) or dense (`dense_depth`, the
    /// synthetic world's exact depth: clean in every condition).
    #[arg(long, value_enum, default_value = "lidar")]
    ground_truth: eval::GroundTruth,
    /// The median of median scaling (the `gt` modes) for an even pixel count: lower (md4all's
    /// torch.median) or mean (numpy's).
    #[arg(long, value_enum, default_value = "lower")]
    median: md4all_depth::metrics::MedianRule,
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
    let device = rt.device()?;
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
            (None, p) => (
                DepthConfig::preset(p.as_deref().unwrap_or(default_preset)).map_err(anyhow::Error::msg)?,
                false,
            ),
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
        if let Some(s) = &a.size {
            let (h, w) = cli::parse_hw(s)?;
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
        match a.daytime_stats.as_deref() {
            Some("nuscenes") => {
                cfg.train.daytime_stats = Some(md4all_dataset::normalize::DaytimeStats::nuscenes())
            }
            Some("robotcar") => {
                cfg.train.daytime_stats = Some(md4all_dataset::normalize::DaytimeStats::robotcar())
            }
            Some(_) => cfg.train.daytime_stats = None,
            None => {}
        }
        Some(cfg)
    };
    let opts = TrainOptions { run, resume: a.resume, max_steps: a.max_steps, device, progress: true };
    let report = md4all_depth::train::train(config, &opts)?;
    println!("{}", serde_json::to_string_pretty(&report)?);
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
    let predictor = predictor(model, a.normalization, &a.test_time_normalization, device);
    let run = eval::evaluate(&predictor, manifest, &name, a.batch, true, a.ground_truth, a.median)?;
    let stem_name =
        manifest_path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or("eval".into());
    let out = match (&a.out, &a.run) {
        (Some(o), _) => o.clone(),
        (None, Some(r)) => r.join("eval").join(&stem_name),
        (None, None) => ckpt.parent().unwrap_or(std::path::Path::new(".")).join(format!("eval-{stem_name}")),
    };
    eval::write_report(&run, &out, &a.cap)?;
    println!("{}", md4all_depth::metrics::markdown_conditions(&run.report, "raw", &a.cap));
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
    test_time: &str,
    device: tch::Device,
) -> Predictor {
    match mode {
        Some(m) => Predictor::with_mode(model, Some(m), device),
        None => Predictor::new(model, test_time == "on", device),
    }
}

fn predict_cmd(rt: &RuntimeArgs, a: &PredictArgs) -> anyhow::Result<()> {
    let device = rt.device()?;
    let ckpt = resolve_checkpoint(&a.checkpoint, &a.run)?;
    let model = LoadedDepthNet::load(&ckpt, device)?;
    let predictor = predictor(model, a.normalization, &a.test_time_normalization, device);
    let opts = md4all_depth::predict::PredictOptions {
        input: a.input.clone(),
        format: a.format,
        out: a.out.clone(),
        condition: a.condition.parse()?,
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
    let mut cfg = DepthConfig::preset(&a.preset).map_err(anyhow::Error::msg)?.with_method(a.method);
    if let Some(s) = &a.size {
        let (h, w) = cli::parse_hw(s)?;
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
    cfg.validate().map_err(anyhow::Error::msg)?;
    let report = md4all_depth::bench::bench(&cfg, a.steps, a.warmup, device)?;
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
    let mut rows = Vec::new();
    for spec in &a.reports {
        let (name, path) =
            spec.split_once('=').with_context(|| format!("'{spec}': expected NAME=REPORT.json"))?;
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {path}"))?;
        let run: serde_json::Value = serde_json::from_str(&text).with_context(|| path.to_string())?;
        let report: md4all_depth::metrics::EvalReport = serde_json::from_value(run["report"].clone())
            .with_context(|| format!("{path}: not an `md4all-depth eval` report"))?;
        rows.push((name.to_string(), report));
    }
    let conditions: Vec<&str> = a.conditions.split(',').map(str::trim).collect();
    let refs: Vec<(&str, &md4all_depth::metrics::EvalReport)> =
        rows.iter().map(|(n, r)| (n.as_str(), r)).collect();
    let table = md4all_depth::metrics::markdown_comparison(&refs, &a.mode, &a.cap, &conditions);
    print!("{table}");
    if let Some(out) = &a.out {
        md4all_runtime::fsutil::write_atomic(out, table.as_bytes())
            .with_context(|| format!("writing {}", out.display()))?;
    }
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
            Command::Picture(a) => picture_cmd(&args.runtime, a),
            Command::Convert(c) => convert_cmd(c),
            Command::Pipeline(a) => {
                let p = md4all_depth::pipeline::Pipeline::read(&a.file)?;
                let tables = md4all_depth::pipeline::execute(&p)?;
                println!("{tables}");
                Ok(())
            }
        }
    });
}
