//! The `md4all-data` command line: its clap argument structs, here in the library so that the
//! pipeline (`md4all pipeline`) builds its stages' command lines from them
//! (`md4all_runtime::argv`).
use crate::Condition;
use clap::{Parser, Subcommand};
use md4all_runtime::cli::{InfoArgs, RuntimeArgs, Size};
use serde::Serialize;
use std::path::PathBuf;

/// md4all datasets: manifests, the synthetic world, normalization statistics.
#[derive(Debug, Parser)]
#[command(name = "md4all-data", version, about)]
pub struct Cli {
    #[command(flatten)]
    pub runtime: RuntimeArgs,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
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
    /// A training set resized once to the network size (frames, translations, ground truth),
    /// with its manifest: read many times without decoding full-size images.
    Prepare(PrepareArgs),
    /// Manifests of a real dataset: nuscenes, robotcar, bdd100k or folder.
    #[command(subcommand)]
    Manifest(ManifestCommand),
    /// The synthetic world written in a real dataset's on-disk format (the readers' fixtures).
    #[command(subcommand)]
    Export(ExportCommand),
}

#[derive(Debug, Subcommand)]
pub enum ManifestCommand {
    /// nuScenes: CAM_FRONT keyframes of the official train or val scenes, LiDAR depth GT.
    Nuscenes(NuscenesArgs),
    /// BDD100K: one manifest per domain (day, night, rain, night-rain, snow, fog) from the labels.
    Bdd100k(Bdd100kArgs),
    /// Folders: ROOT/day/, ROOT/night/, … of images, one manifest per folder (no depth).
    Folder(FolderArgs),
    /// Oxford RobotCar: one traversal's stereo/left triplets, VO, LMS-front depth GT.
    Robotcar(RobotcarArgs),
    /// One manifest from several (RobotCar's day and night test traversals), paths rebased.
    Merge(MergeArgs),
}

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct MergeArgs {
    /// The manifests, in order; sample ids must be unique across them.
    #[arg(required = true)]
    pub manifests: Vec<PathBuf>,
    /// The merged manifest (its folder need not exist).
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct RobotcarArgs {
    /// The traversal folder (e.g. …/2014-12-09-13-21-02): stereo/left/, stereo.timestamps, vo/, lms_front/.
    #[arg(long)]
    pub root: PathBuf,
    /// The SDK's models/ folder; default ROOT/../models.
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// The SDK's extrinsics/ folder; default ROOT/../extrinsics.
    #[arg(long)]
    pub extrinsics: Option<PathBuf>,
    /// Output folder: TRAVERSAL.jsonl, images/, depth/.
    #[arg(long)]
    pub out: PathBuf,
    /// Training size HxW.
    #[arg(long, default_value = "320x544")]
    pub size: Size,
    /// The traversal's condition (known for md4all's day and night traversals).
    #[arg(long)]
    pub condition: Option<Condition>,
    /// A WSGD-style split file naming the keyframes (one timestamp or image path a line).
    #[arg(long)]
    pub split_file: Option<PathBuf>,
    /// The pose of each LMS scan: sdk (md4all's ground truth, the SDK's pairing and no
    /// interpolation) or interpolated (each scan at its own time).
    #[arg(long, value_enum, default_value = "sdk")]
    pub scan_poses: crate::real::robotcar::ScanPoses,
    #[command(flatten)]
    #[serde(flatten)]
    pub gt: GroundTruthArgs,
}

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct Bdd100kArgs {
    /// The bdd100k/ folder: holds images/100k/SPLIT/ and labels/.
    #[arg(long)]
    pub root: PathBuf,
    /// train or val.
    #[arg(long, default_value = "train")]
    pub split: String,
    /// The label JSON; default labels/bdd100k_labels_images_SPLIT.json or labels/det_20/det_SPLIT.json.
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// Output folder: DOMAIN.jsonl.
    #[arg(long)]
    pub out: PathBuf,
    /// Take every image as 1280x720 instead of reading its header.
    #[arg(long)]
    pub assume_size: bool,
}

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct FolderArgs {
    /// Holds day/, night/, rain/, … folders of images.
    #[arg(long)]
    pub root: PathBuf,
    /// Output folder: NAME.jsonl per domain folder.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Subcommand)]
pub enum ExportCommand {
    /// A nuScenes-format dataset (JSON tables, samples/, sweeps/, LIDAR_TOP .pcd.bin).
    Nuscenes(ExportArgs),
    /// A BDD100K-format folder (images/100k/SPLIT/*.jpg, labels with timeofday and weather).
    Bdd100k(ExportArgs),
    /// RobotCar-format traversals (Bayer GBRG PNGs, timestamps, VO csv, LMS-front scans, models).
    Robotcar(ExportArgs),
}

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct NuscenesArgs {
    /// The dataset root: holds VERSION/ (the JSON tables), samples/ and sweeps/.
    #[arg(long)]
    pub root: PathBuf,
    /// v1.0-trainval or v1.0-mini.
    #[arg(long, default_value = "v1.0-trainval")]
    pub version: String,
    /// train or val (the official scene split; mini_train / mini_val with v1.0-mini).
    #[arg(long)]
    pub split: String,
    /// Output folder: SPLIT.jsonl, depth/, and images/ when resizing.
    #[arg(long)]
    pub out: PathBuf,
    /// Resize the images to HxW (md4all trains at 320x576); default: native 900x1600. The ground
    /// truth stays at 900x1600 unless --gt-size images.
    #[arg(long)]
    pub size: Option<Size>,
    /// Conditions to keep (comma-separated); default day-clear for train, all for val.
    #[arg(long, value_delimiter = ',')]
    pub conditions: Option<Vec<Condition>>,
    /// Keep static train keyframes (mean speed < 0.5 m/s).
    #[arg(long)]
    pub keep_static: bool,
    /// Whose speed the static filter measures: ego (md4all) or camera.
    #[arg(long, value_enum, default_value = "ego")]
    pub static_speed: crate::real::nuscenes::StaticSpeed,
    /// Intrinsics from each sample's own calibration, or md4all's first CAM_FRONT record.
    #[arg(long, value_enum, default_value = "own")]
    pub calibration: crate::real::nuscenes::Calibration,
    #[command(flatten)]
    #[serde(flatten)]
    pub gt: GroundTruthArgs,
}

/// How a reader resizes intrinsics and writes ground truth (docs/parity.md).
#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct GroundTruthArgs {
    /// How the intrinsics follow the resize: md4all (K·scale) or pixel-centre.
    #[arg(long, value_enum, default_value = "md4all")]
    pub intrinsics_scaling: crate::augment::IntrinsicsScaling,
    /// Ground truth at the camera's native size (md4all) or at the images' size.
    #[arg(long, value_enum, default_value = "native")]
    pub gt_size: crate::real::GroundTruthSize,
    /// How LiDAR points become pixels (default: md4all's rule for the dataset).
    #[arg(long, value_enum)]
    pub rasterizer: Option<crate::real::Rasterizer>,
}

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// A synthetic world (`md4all-data synth --out DIR`).
    #[arg(long)]
    pub world: PathBuf,
    /// A new or empty output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// nuScenes only: v1.0-trainval or v1.0-mini (ignored by the others).
    #[arg(long, default_value = "v1.0-trainval")]
    pub version: String,
}

#[derive(Debug, clap::Args)]
pub struct StatsArgs {
    pub manifest: PathBuf,
    /// Translations to include (CONDITION=FOLDER or a translations .jsonl); repeatable.
    #[arg(long)]
    pub translations: Vec<String>,
    /// Where to write the statistics (TOML); printed to stdout as well.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// A manifest to load; without one, a synthetic set of --source-size JPEGs is rendered once
    /// into data/bench-loader-HxW and reused.
    #[arg(long)]
    pub manifest: Option<PathBuf>,
    /// Source image size HxW for the generated set.
    #[arg(long, default_value = "900x1600")]
    pub source_size: Size,
    /// Network input size HxW.
    #[arg(long, default_value = "320x576")]
    pub size: Size,
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Batches to time (after one warm-up batch).
    #[arg(long, default_value_t = 12)]
    pub batches: usize,
    /// Decoding threads (the rayon pool); compare with a DataLoader's num_workers.
    #[arg(long)]
    pub workers: Option<usize>,
    /// Skip samples whose files fail to load, and report how many.
    #[arg(long)]
    pub skip_bad: bool,
    /// What to time (repeatable; default all): raw (full-size images, one resize), raw-box
    /// (a block mean before the resize), prepared-png, prepared-jpeg (the set prepared once at
    /// --size, into a folder beside the manifest's).
    #[arg(long, value_enum)]
    pub mode: Vec<BenchMode>,
    /// Time decoding, resizing, normalizing and collating alone: no colour jitter and no noise
    /// (by default md4all's: 8-bit jitter on every sample, Gaussian noise on half).
    #[arg(long)]
    pub no_augmentation: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum BenchMode {
    Raw,
    RawBox,
    PreparedPng,
    PreparedJpeg,
}

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct PrepareArgs {
    /// The training manifest (with its translations attached, as the trainer reads it).
    pub manifest: PathBuf,
    /// Network size HxW (md4all nuScenes: 320x576).
    #[arg(long)]
    pub size: Size,
    /// Output folder, outside the manifest's folder; an earlier run with the same settings is
    /// resumed.
    #[arg(long)]
    pub out: PathBuf,
    /// Cut away before resizing, as the trainer would (`none` or e.g. `bottom=0.2`).
    #[arg(long, default_value = "none", value_parser = crate::augment::Crop::parse)]
    #[serde(skip)]
    pub crop: crate::augment::Crop,
    /// How the intrinsics follow the crop and resize (the trainer's setting).
    #[arg(long, value_enum, default_value = "md4all")]
    pub intrinsics_scaling: crate::augment::IntrinsicsScaling,
    /// png (lossless: the raw set's batches exactly) or jpeg (smaller, faster to decode).
    #[arg(long, value_enum, default_value = "png")]
    pub format: crate::prepare::ImageFormat,
    /// JPEG quality.
    #[arg(long, default_value_t = 95)]
    pub quality: u8,
    /// Prepare every N-th file from the I-th (0-based), e.g. one task of a job array.
    #[arg(long, default_value = "0/1", value_parser = crate::prepare::parse_shard)]
    #[serde(skip)]
    pub shard: (usize, usize),
}

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct SynthArgs {
    /// Output folder (new or empty; an earlier run of the same preset and seed is resumed).
    #[arg(long, default_value = "data/synth-tiny")]
    pub out: PathBuf,
    /// tiny (tests; the default), demo (`make demo`), small (CPU benchmarks) or bench (renderer
    /// throughput at 192×640).
    #[arg(long)]
    pub preset: Option<String>,
    /// A config file (TOML, the fields of data_manifests/synth-*.toml) instead of a preset.
    #[arg(long, conflicts_with = "preset")]
    pub config: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write OUT/contact-sheet.png: one frame in all six conditions, its depth and LiDAR.
    #[arg(long)]
    pub preview: bool,
}

#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct CheckArgs {
    pub manifest: PathBuf,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}
