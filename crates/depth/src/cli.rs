//! The `md4all-depth` command line: its clap argument structs, here in the library so that the
//! pipeline (`md4all pipeline`) builds its stages' command lines from them
//! (`md4all_runtime::argv`).
use crate::config::{Method, NormalizationMode};
use crate::eval::{GroundTruth, Scoring};
use crate::metrics::{Cap, EvalMode};
use clap::{Parser, Subcommand};
use md4all_dataset::Condition;
use md4all_runtime::cli::{parse_hw, InfoArgs, RuntimeArgs, Size};
use serde::Serialize;
use std::path::PathBuf;

/// `on` or `off` (`--test-time-normalization`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum OnOff {
    #[default]
    On,
    Off,
}

impl OnOff {
    pub fn on(self) -> bool {
        self == Self::On
    }
}

/// The day/night statistics of daytime normalization (`--daytime-stats`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum DaytimeStatsChoice {
    /// md4all's nuScenes values.
    Nuscenes,
    /// md4all's RobotCar values.
    Robotcar,
    /// Computed from the training set when the run starts.
    Computed,
}

/// The order in which the pose net sees a keyframe and a neighbour (`--pose-order`,
/// docs/design/depth.md §1.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum PoseOrder {
    /// md4all: always [key, neighbour], the transform used as it comes; the net has to tell a
    /// previous frame from a next one by the images alone.
    KeyFirst,
    /// Monodepth2: [earlier, later] frame, the transform inverted for the previous frame, so the
    /// net always sees forward motion.
    Temporal,
}

/// md4all depth: baseline, md4all-AD, md4all-DD and supervised training, evaluation per condition.
#[derive(Debug, Parser)]
#[command(name = "md4all-depth", version, about)]
pub struct Cli {
    #[command(flatten)]
    pub runtime: RuntimeArgs,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
#[allow(clippy::large_enum_variant)] // parsed once per process: the size does not matter
pub enum Command {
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
    /// The true optical flow of a manifest's frames (recorded poses and depth), as JSON: how
    /// many pixels the photometric loss has to explain.
    Flow(FlowArgs),
    /// Every checkpoint of a run evaluated on a test manifest, beside what training logged up to
    /// it (translation against the velocity target, rotation, automask, flow): JSON, Markdown and
    /// an SVG chart.
    Curve(CurveArgs),
    /// One row per condition: input | each model's depth | ground truth, as a PNG.
    Picture(PictureArgs),
    /// Run a whole pipeline file: the same as `md4all pipeline FILE`.
    Pipeline(PipelineArgs),
    /// md4all's checkpoints to and from this toolkit's (the tensor half of
    /// scripts/convert_md4all_checkpoint.py, which reads and writes the .ckpt).
    #[command(subcommand)]
    Convert(ConvertCommand),
}

#[derive(Debug, Subcommand)]
pub enum ConvertCommand {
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
        normalization: Option<NormalizationMode>,
        /// The network input HxW. Default: md4all's RESIZE in the file, else 320x576.
        #[arg(long, value_parser = parse_hw)]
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

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct PictureArgs {
    /// A run folder or checkpoint per depth column (repeatable, in column order).
    #[arg(long, required = true)]
    pub run: Vec<PathBuf>,
    /// A manifest with ground truth (default: the synthetic world's test.jsonl).
    #[arg(long)]
    pub manifest: Option<PathBuf>,
    #[arg(long, default_value = "tiny")]
    pub synth_preset: String,
    /// Conditions, one row each, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "day-clear,night,day-rain,night-rain,fog,snow")]
    pub conditions: Vec<Condition>,
    #[arg(long, value_enum, default_value = "lidar")]
    pub ground_truth: GroundTruth,
    /// Multiply each prediction by median(GT)/median(prediction) over the image's ground truth
    /// before colouring it (the eval's `gt` mode): shows the structure of a model whose metric
    /// scale is off.
    #[arg(long)]
    pub median_scaled: bool,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct PipelineArgs {
    /// `md4all pipeline`'s arguments: the pipeline file (pipelines/demo.toml is `make demo`),
    /// then its options (`--dry-run`, `--with OVERRIDES.toml`).
    #[arg(required = true, trailing_var_arg = true, allow_hyphen_values = true)]
    pub args: Vec<String>,
}

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct TableArgs {
    /// NAME=REPORT.json, one per run (the JSON `md4all-depth eval` writes). A NAME given several
    /// times (one per training seed) is one row whose cells are mean ± sd over its runs.
    #[arg(required = true)]
    pub reports: Vec<String>,
    /// raw, pp, gt (median-scaled) or pp_gt.
    #[arg(long, value_enum, default_value = "raw")]
    pub mode: EvalMode,
    #[arg(long, default_value = "80")]
    pub cap: Cap,
    /// Conditions, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "day-clear,night,day-rain,night-rain,fog,snow")]
    pub conditions: Vec<Condition>,
    /// Put the column of all test images first (md4all's "all").
    #[arg(long)]
    pub all: bool,
    /// Also write the table to this file.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Add a last row: the median-scaled score of a constant depth on this manifest (the
    /// runs' test split), the floor a model that learned no structure scores (a flat disparity).
    #[arg(long)]
    pub constant_depth: Option<PathBuf>,
    /// The ground truth and median rule of the constant-depth row (those of the runs' reports).
    #[command(flatten)]
    #[serde(flatten)]
    pub scoring: Scoring,
}

#[derive(Debug, clap::Args)]
pub struct FlowArgs {
    /// A manifest whose samples have poses and depth (default: the training set of the
    /// synthetic world of --synth-preset, rendered on first use).
    #[arg(long)]
    pub manifest: Option<PathBuf>,
    #[arg(long, default_value = "tiny")]
    pub synth_preset: String,
    /// Report the flow at this image width (a network's input width); default the images' own.
    #[arg(long)]
    pub width: Option<u32>,
    /// At most this many keyframes, evenly spread over the manifest.
    #[arg(long, default_value = "64")]
    pub samples: usize,
}

#[derive(Debug, clap::Args)]
pub struct CurveArgs {
    /// The run whose checkpoints to evaluate.
    #[arg(long)]
    pub run: PathBuf,
    /// A manifest with ground truth (default: the synthetic world's test.jsonl).
    #[arg(long)]
    pub manifest: Option<PathBuf>,
    #[arg(long, default_value = "tiny")]
    pub synth_preset: String,
    /// Output stem (writes STEM.json, STEM.md, STEM.svg); default <run>/eval/curve-<manifest name>.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The condition bucket of the Markdown table and the chart (the JSON has every bucket).
    #[arg(long, default_value = "day-clear")]
    pub bucket: String,
    /// Evaluate every n-th checkpoint (and the newest).
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    #[arg(long, default_value = "80")]
    pub cap: Cap,
    #[command(flatten)]
    pub scoring: Scoring,
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
}

#[derive(Debug, clap::Args)]
pub struct PredictArgs {
    /// A folder (recursively) or a manifest of images.
    #[arg(long = "in")]
    pub input: PathBuf,
    /// Output folder (mirrors the inputs' relative paths).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// The condition label of folder inputs (selects the normalization statistics).
    #[arg(long, default_value = "day-clear")]
    pub condition: Condition,
    /// Test-time normalization by the condition label; off = dataset statistics.
    #[arg(long, value_enum, default_value = "on")]
    pub test_time_normalization: OnOff,
    /// The input normalization instead of the checkpoint's own (`image`: md4all's test_simple.py,
    /// for images whose daytime is unknown); overrides --test-time-normalization.
    #[arg(long, value_enum)]
    pub normalization: Option<NormalizationMode>,
    /// png: 16-bit depth and coloured depth at the input's size; md4all: test_simple.py's
    /// <name>_depth.npy and <name>_inv_depth.jpg at the network size.
    #[arg(long, value_enum, default_value = "png")]
    pub format: crate::predict::OutputFormat,
    /// Flip post-processing.
    #[arg(long)]
    pub post_process: bool,
    /// Also write the input beside its coloured depth.
    #[arg(long)]
    pub side_by_side: bool,
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
}

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// The TorchScript file to write (e.g. depth.pt).
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[arg(long, value_enum, default_value = "baseline")]
    pub method: Method,
    /// md4all (ResNet-18, width 64), demo or tiny.
    #[arg(long, default_value = "md4all")]
    pub preset: String,
    /// Size HxW (default: the preset's).
    #[arg(long)]
    pub size: Option<Size>,
    #[arg(long, default_value_t = 2)]
    pub batch: usize,
    /// ResNet depth (18, 50…) and base width (64 = torchvision), overriding the preset's.
    #[arg(long)]
    pub layers: Option<u32>,
    #[arg(long)]
    pub width_mult: Option<i64>,
    /// Timed steps after the warm-up.
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Take the batches from this manifest through the training loader (staged a step ahead,
    /// as in training) and report how long each step waited for its batch; without it, one
    /// random batch times the step alone.
    #[arg(long)]
    pub manifest: Option<PathBuf>,
    /// Loader threads with --manifest (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub workers: usize,
}

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct TrainArgs {
    /// baseline (day-clear, Monodepth2 + velocity), ad (md4all-AD), dd (md4all-DD) or
    /// supervised (AdaBins on ground truth; with --mix, supervised md4all-AD). Default: the
    /// method of --config; else dd with --teacher, ad with --mix or --translations, else baseline.
    #[arg(long, value_enum)]
    pub method: Option<Method>,
    /// Probability x that the depth input is a translation (AD, DD; supervised md4all-AD).
    /// md4all nuScenes: 0.66; supervised default 0 (plain AdaBins).
    #[arg(long)]
    pub mix: Option<f64>,
    /// Conditions of the training manifest to train on, comma-separated (default day-clear),
    /// e.g. day-clear,day-rain for AdaBins on all weathers (the synthetic world's
    /// train-all.jsonl has every condition, with each condition's own LiDAR).
    #[arg(long, value_delimiter = ',')]
    pub conditions: Vec<Condition>,
    /// Conditions the mixer may translate to, comma-separated (default: night,day-rain;
    /// supervised: day-rain).
    #[arg(long, value_delimiter = ',')]
    pub mix_conditions: Vec<Condition>,
    /// The easy training manifest; without it the synthetic world's train.jsonl (rendered into
    /// data/synth-<synth-preset> on first use).
    #[arg(long)]
    pub data: Option<PathBuf>,
    #[arg(long, default_value = "tiny")]
    pub synth_preset: String,
    /// Translations for AD/DD (repeatable): a `forkgan translate` output (folder with
    /// translations.jsonl, or the .jsonl), COND=FOLDER, or `oracle` (the manifest's own).
    #[arg(long)]
    pub translations: Vec<String>,
    /// md4all-DD's frozen teacher: a baseline checkpoint or run folder (its newest checkpoint).
    #[arg(long)]
    pub teacher: Option<PathBuf>,
    /// A torchvision ResNet state dict in safetensors for both encoders (see
    /// scripts/convert_torchvision_resnet.py); without it the encoders start from scratch.
    #[arg(long)]
    pub encoder_weights: Option<PathBuf>,
    /// md4all (the paper: ResNet-18 at 320×576, batch 16, 20 epochs; the default with --data),
    /// demo (narrow, 64×192; the default on the synthetic world) or tiny (tests).
    #[arg(long)]
    pub preset: Option<String>,
    /// A complete DepthConfig TOML (e.g. a run's config.toml) instead of a preset: its method,
    /// data, translations and teacher are used unless the flags name others.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Training size HxW (multiples of 32).
    #[arg(long)]
    pub size: Option<Size>,
    #[arg(long)]
    pub epochs: Option<u64>,
    #[arg(long)]
    pub batch: Option<usize>,
    /// The learning rate (the preset's otherwise; the CPU demo trains its self-supervised
    /// models at 1e-4, where 64×192 frames do not collapse to a flat disparity).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Share of samples whose network inputs get md4all's noise (md4all: 0.5 for AD and DD on
    /// nuScenes, 0 for its baselines and on RobotCar).
    #[arg(long)]
    pub noise: Option<f64>,
    /// How frames reach the network size: none (one Lanczos-3 resize, md4all) or box (a block
    /// mean first; faster on full-size images, docs/design/data.md §4.8).
    #[arg(long, value_enum)]
    pub reduction: Option<md4all_dataset::augment::Reduction>,
    /// The day/night statistics of daytime normalization: md4all's nuScenes or RobotCar values,
    /// or computed from the training set when the run starts (default: the preset's; md4all:
    /// nuscenes; the CPU presets: computed).
    #[arg(long, value_enum)]
    pub daytime_stats: Option<DaytimeStatsChoice>,
    /// How the pose net's input pairs are ordered: key-first (md4all, the md4all preset) or
    /// temporal (Monodepth2; the CPU presets, where key-first does not reach metric scale in
    /// their budget: docs/experiments/metric-scale.md).
    #[arg(long, value_enum)]
    pub pose_order: Option<PoseOrder>,
    /// The weight of the weak velocity supervision (md4all 0.02, PackNet 0.1; the preset's
    /// otherwise).
    #[arg(long)]
    pub velocity_weight: Option<f64>,
    /// How the pose net's last layer starts: torch (md4all's default init) or identity (zeroed,
    /// so every pair starts at the identity transform; the preset's otherwise).
    #[arg(long, value_enum)]
    pub pose_init: Option<crate::config::PoseInit>,
    /// Grow the velocity weight linearly from 0 over this many steps (0: md4all's full weight
    /// from the first step; the preset's otherwise).
    #[arg(long)]
    pub velocity_warmup: Option<u64>,
    /// Write a checkpoint every this many steps (the preset's otherwise; `md4all-depth curve`
    /// evaluates each).
    #[arg(long)]
    pub checkpoint_every: Option<u64>,
    /// Stop after this many steps in total.
    #[arg(long)]
    pub max_steps: Option<u64>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Run folder (default runs/depth-<method>).
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// Continue the run in --run from its newest checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Micro-batches per step: --batch is split into this many parts, each forward and backward
    /// on its own, and the step takes the mean of their gradients (a batch that does not fit in
    /// memory at once; what data-parallel ranks compute together).
    #[arg(long)]
    pub accumulate: Option<usize>,
    #[command(flatten)]
    #[serde(flatten)]
    pub dist: md4all_distributed::launch::DistArgs,
}

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct EvalArgs {
    /// The checkpoint (or a run folder: its newest checkpoint).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// The run whose newest checkpoint to evaluate; the report goes to its eval/.
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// A manifest with ground truth (default: the synthetic world's test.jsonl).
    #[arg(long)]
    pub manifest: Option<PathBuf>,
    #[arg(long, default_value = "tiny")]
    pub synth_preset: String,
    /// Test-time normalization by the condition label (md4all); off = dataset statistics.
    #[arg(long, value_enum, default_value = "on")]
    pub test_time_normalization: OnOff,
    /// The input normalization instead of the checkpoint's own (md4all's eval configs:
    /// `eval_md4allDDa_*` = the checkpoint's daytime by the condition label, the default;
    /// `*_wo_daytime_norm_*` = dataset); overrides --test-time-normalization.
    #[arg(long, value_enum)]
    pub normalization: Option<NormalizationMode>,
    /// Report path stem (writes STEM.json and STEM.md); default <run>/eval/<manifest name>.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The cap (m) of the printed table. nuScenes 80, RobotCar 50.
    #[arg(long, default_value = "80")]
    pub cap: Cap,
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    #[command(flatten)]
    #[serde(flatten)]
    pub scoring: Scoring,
}

impl PictureArgs {
    /// One depth column per run, written to `out`; every other argument at its default.
    pub fn new(runs: &[PathBuf], out: PathBuf) -> Self {
        let mut words: Vec<String> =
            runs.iter().flat_map(|r| ["--run".into(), r.display().to_string()]).collect();
        words.extend(["--out".into(), out.display().to_string()]);
        md4all_runtime::argv::parse(&words).expect("--run and --out are the only required arguments")
    }
}

impl TableArgs {
    /// One row per `NAME=REPORT.json`; every other argument at its default.
    pub fn new(reports: Vec<String>) -> Self {
        md4all_runtime::argv::parse(&reports).expect("the reports are the only required argument")
    }
}
