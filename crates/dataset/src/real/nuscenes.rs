//! nuScenes (docs/design/data.md §5.1): the devkit's JSON tables → a manifest of CAM_FRONT
//! keyframes, by md4all's rules (`data/nuscenes_dataset.py` of github.com/md4all/md4all) unless an
//! option says otherwise (docs/parity.md).
//!
//! - Samples: the CAM_FRONT key frame of every sample of the split's scenes; its neighbours are
//!   the previous and next CAM_FRONT sample_data (the 12 Hz sweeps), as md4all uses them.
//! - Scenes: the official split (`nuscenes_splits.txt`, the devkit's `splits.py`): `train` and
//!   `val` of v1.0-trainval, `mini_train` and `mini_val` of v1.0-mini.
//! - Condition: the scene description containing "night" and/or "rain".
//! - Ego motion (the weak velocity supervision's target): the camera centre's displacement
//!   between frames, through the ego pose and the calibrated sensor of each sample_data, as
//!   md4all's `get_pose`.
//! - Static filter (train): md4all's `is_velocity_above_thresh` drops keyframes whose mean speed
//!   of the ego origin (the `ego_pose` translations) to the prev and next sample_data is below
//!   0.5 m/s, and keyframes missing a neighbour; `--static-speed camera` measures the camera
//!   centre instead (it differs from the ego origin by the lever arm when the car turns).
//!   `speed` in the manifest is the speed the filter measured.
//! - Intrinsics: each sample's own calibrated_sensor (md4all takes the first CAM_FRONT record
//!   for every sample, `--calibration first`; the logs of different cars have different ones).
//! - Ground truth: the sample's one LIDAR_TOP sweep (`.pcd.bin`, float32 x, y, z, intensity,
//!   ring in the LiDAR frame) through LiDAR → ego (at the LiDAR's time) → global → ego (at the
//!   camera's time) → camera, rasterized as the devkit and md4all do (`Rasterizer`), as a 16-bit
//!   depth PNG at the camera's native size (md4all evaluates there), whatever `size` says.
//! - `size`: images resized (Lanczos-3) to the training size, intrinsics scaled
//!   (`scale_intrinsics`); `--gt-size images` projects the LiDAR at that size instead.
use crate::augment::{scale_intrinsics, IntrinsicsScaling};
use crate::manifest::{Manifest, Sample};
use crate::real::{project, read_rgb, relative_path, write_resized, GroundTruthSize, Rasterizer, Rigid};
use crate::Condition;
use anyhow::{bail, Context};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

/// `scene.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub token: String,
    pub log_token: String,
    pub nbr_samples: u32,
    pub first_sample_token: String,
    pub last_sample_token: String,
    pub name: String,
    pub description: String,
}

/// `sample.json`: one annotated keyframe time (2 Hz).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleRecord {
    pub token: String,
    pub timestamp: i64,
    pub prev: String,
    pub next: String,
    pub scene_token: String,
}

/// `sample_data.json`: one file of one sensor (a key frame or a sweep).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleData {
    pub token: String,
    pub sample_token: String,
    pub ego_pose_token: String,
    pub calibrated_sensor_token: String,
    pub timestamp: i64,
    pub fileformat: String,
    pub is_key_frame: bool,
    pub height: u32,
    pub width: u32,
    pub filename: String,
    pub prev: String,
    pub next: String,
}

/// `calibrated_sensor.json`: sensor → ego, and a camera's intrinsic matrix (empty otherwise).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibratedSensor {
    pub token: String,
    pub sensor_token: String,
    pub translation: [f64; 3],
    /// `[w, x, y, z]`.
    pub rotation: [f64; 4],
    pub camera_intrinsic: Vec<Vec<f64>>,
}

/// `ego_pose.json`: ego → global at one sample_data's time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EgoPose {
    pub token: String,
    pub timestamp: i64,
    pub rotation: [f64; 4],
    pub translation: [f64; 3],
}

/// `sensor.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sensor {
    pub token: String,
    pub channel: String,
    pub modality: String,
}

/// `log.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Log {
    pub token: String,
    pub logfile: String,
    pub vehicle: String,
    pub date_captured: String,
    pub location: String,
}

pub const CAMERA: &str = "CAM_FRONT";
pub const LIDAR: &str = "LIDAR_TOP";
/// Train keyframes slower than this (m/s) are static and dropped.
pub const STATIC_SPEED: f64 = 0.5;
/// Floats per point of a `.pcd.bin`: x, y, z, intensity, ring.
pub const POINT_FLOATS: usize = 5;

/// The official scene names of a split (`train`, `val`, `mini_train`, `mini_val`).
pub fn official_split(name: &str) -> Option<Vec<String>> {
    include_str!("nuscenes_splits.txt")
        .lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| l.split_once(':'))
        .find(|(k, _)| k.trim() == name)
        .map(|(_, v)| {
            v.split_whitespace().map(|n| format!("scene-{:04}", n.parse::<u32>().unwrap())).collect()
        })
}

/// The split list of `split` (`train` or `val`) in `version` (`v1.0-trainval` or `v1.0-mini`).
pub fn split_scenes(version: &str, split: &str) -> anyhow::Result<Vec<String>> {
    let list = match (version, split) {
        ("v1.0-trainval", "train" | "val") => split.to_string(),
        ("v1.0-mini", "train" | "val") => format!("mini_{split}"),
        (v, "train" | "val") => bail!("unknown nuScenes version '{v}': use v1.0-trainval or v1.0-mini"),
        (_, s) => bail!("unknown nuScenes split '{s}': use train or val"),
    };
    Ok(official_split(&list).expect("the embedded split lists name train, val, mini_train and mini_val"))
}

/// A scene description's condition: "night" and/or "rain" in it (case-insensitive).
pub fn condition_of(description: &str) -> Condition {
    let d = description.to_ascii_lowercase();
    match (d.contains("night"), d.contains("rain")) {
        (true, true) => Condition::NightRain,
        (true, false) => Condition::Night,
        (false, true) => Condition::DayRain,
        (false, false) => Condition::DayClear,
    }
}

/// The tables the reader needs, as loaded from `ROOT/VERSION/*.json`.
#[derive(Debug, Clone, Default)]
pub struct Tables {
    pub scene: Vec<Scene>,
    pub sample: Vec<SampleRecord>,
    pub sample_data: Vec<SampleData>,
    pub calibrated_sensor: Vec<CalibratedSensor>,
    pub ego_pose: Vec<EgoPose>,
    pub sensor: Vec<Sensor>,
    pub log: Vec<Log>,
}

fn load_table<T: serde::de::DeserializeOwned + Send>(dir: &Path, name: &str) -> anyhow::Result<Vec<T>> {
    let path = dir.join(format!("{name}.json"));
    let bytes = std::fs::read(&path).with_context(|| {
        format!("nuScenes table {} is missing or unreadable (is --root/--version right?)", path.display())
    })?;
    serde_json::from_slice(&bytes)
        .with_context(|| format!("nuScenes table {} does not parse", path.display()))
}

impl Tables {
    pub fn load(root: &Path, version: &str) -> anyhow::Result<Self> {
        let dir = root.join(version);
        if !dir.is_dir() {
            bail!("{} is not a folder: --root must hold the {version}/ folder of JSON tables", dir.display());
        }
        // The big tables parse in parallel with the small ones.
        let ((sample_data, ego_pose), rest) = rayon::join(
            || rayon::join(|| load_table(&dir, "sample_data"), || load_table(&dir, "ego_pose")),
            || -> anyhow::Result<_> {
                Ok((
                    load_table(&dir, "scene")?,
                    load_table(&dir, "sample")?,
                    load_table(&dir, "calibrated_sensor")?,
                    load_table(&dir, "sensor")?,
                    load_table(&dir, "log")?,
                ))
            },
        );
        let (scene, sample, calibrated_sensor, sensor, log) = rest?;
        Ok(Self {
            scene,
            sample,
            sample_data: sample_data?,
            calibrated_sensor,
            ego_pose: ego_pose?,
            sensor,
            log,
        })
    }
}

fn index<T>(items: &[T], token: impl Fn(&T) -> &str) -> HashMap<&str, &T> {
    items.iter().map(|t| (token(t), t)).collect()
}

/// A token lookup that names the table, the record and the field on a dangling token.
fn lookup<'a, T>(
    map: &HashMap<&str, &'a T>,
    token: &str,
    table: &str,
    from: &dyn Fn() -> String,
) -> anyhow::Result<&'a T> {
    map.get(token).copied().with_context(|| format!("{}: token {token} is not in {table}.json", from()))
}

/// What to read.
#[derive(Debug, Clone)]
pub struct Options {
    pub root: PathBuf,
    /// `v1.0-trainval` or `v1.0-mini`.
    pub version: String,
    /// `train` or `val`.
    pub split: String,
    /// Where the manifest (`SPLIT.jsonl`), the depth maps and resized images go.
    pub out: PathBuf,
    /// Resize to this `(height, width)` (e.g. md4all's 320×576); `None` keeps 1600×900.
    pub size: Option<(u32, u32)>,
    /// The conditions kept; `None`: day-clear for train (md4all's easy set), all for val.
    pub conditions: Option<Vec<Condition>>,
    /// Drop static train keyframes (mean speed < 0.5 m/s). Default true.
    pub static_filter: bool,
    /// Whose speed the static filter measures. md4all: the ego origin's.
    pub static_speed: StaticSpeed,
    /// Which CAM_FRONT calibration gives a sample's intrinsics. Default: its own.
    pub calibration: Calibration,
    /// How the intrinsics follow `size`. md4all: md4all.
    pub intrinsics_scaling: IntrinsicsScaling,
    /// The ground truth's size. md4all: native.
    pub gt_size: GroundTruthSize,
    /// How LiDAR points become the depth map. md4all: the devkit's.
    pub rasterizer: Rasterizer,
}

impl Options {
    /// md4all's rules (with each sample's own calibration, docs/parity.md) for `split` of
    /// `version` under `root`, written to `out` at the native size.
    pub fn new(root: &Path, version: &str, split: &str, out: &Path) -> Self {
        Self {
            root: root.into(),
            version: version.into(),
            split: split.into(),
            out: out.into(),
            size: None,
            conditions: None,
            static_filter: true,
            static_speed: StaticSpeed::Ego,
            calibration: Calibration::Own,
            intrinsics_scaling: IntrinsicsScaling::Md4all,
            gt_size: GroundTruthSize::Native,
            rasterizer: Rasterizer::NuscenesDevkit,
        }
    }
}

/// Whose mean speed to the neighbours the static filter thresholds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum StaticSpeed {
    /// md4all's `is_velocity_above_thresh`: the ego origin (`ego_pose` translations).
    Ego,
    /// The camera centre (ego pose composed with the calibrated sensor).
    Camera,
}

/// Which CAM_FRONT calibration gives a sample's intrinsics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Calibration {
    /// The sample's own calibrated_sensor record (the one its image was taken with).
    Own,
    /// md4all's `get_cam_intrinsics`: the first CAM_FRONT record of `calibrated_sensor.json`,
    /// for every sample.
    First,
}

/// What the reader found and kept.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Report {
    pub manifest: String,
    pub scenes: usize,
    pub keyframes: usize,
    pub samples: usize,
    pub dropped_condition: usize,
    pub dropped_static: usize,
    pub dropped_no_neighbour: usize,
    pub per_condition: BTreeMap<Condition, usize>,
    pub lidar_points: usize,
    /// Loading and indexing the tables.
    pub seconds_tables: f64,
    pub seconds: f64,
}

/// One keyframe before its files are written.
struct Keyframe<'a> {
    scene: &'a Scene,
    frame: u32,
    condition: Condition,
    cam: &'a SampleData,
    prev: Option<&'a SampleData>,
    next: Option<&'a SampleData>,
    lidar: &'a SampleData,
    cam_pose: Rigid,
    translation_prev: Option<f64>,
    translation_next: Option<f64>,
    speed: Option<f64>,
}

/// Reads the LiDAR points (x, y, z in the LiDAR frame) of a `.pcd.bin`.
pub fn read_points(path: &Path, token: &str) -> anyhow::Result<Vec<[f32; 3]>> {
    let bytes = std::fs::read(path)
        .with_context(|| format!("point cloud {} of sample_data {token} cannot be read", path.display()))?;
    let stride = POINT_FLOATS * 4;
    if bytes.len() % stride != 0 {
        bail!(
            "point cloud {} of sample_data {token} is truncated: {} bytes is not a whole number of \
             {POINT_FLOATS}-float32 points ({stride} bytes each)",
            path.display(),
            bytes.len()
        );
    }
    let f = |c: &[u8]| f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
    Ok(bytes.chunks_exact(stride).map(|p| [f(&p[0..4]), f(&p[4..8]), f(&p[8..12])]).collect())
}

/// Reads the split, writes its depth maps (and resized images) under `out`, and the manifest
/// `out/SPLIT.jsonl`.
pub fn read(opts: &Options) -> anyhow::Result<(Manifest, Report)> {
    let start = std::time::Instant::now();
    let names = split_scenes(&opts.version, &opts.split)?;
    let train = opts.split == "train";
    let keep: Vec<Condition> = opts.conditions.clone().unwrap_or_else(|| {
        if train {
            vec![Condition::DayClear]
        } else {
            Condition::ALL.to_vec()
        }
    });
    let tables = Tables::load(&opts.root, &opts.version)?;
    let dir = opts.root.join(&opts.version);
    let samples = index(&tables.sample, |s| &s.token);
    let sds = index(&tables.sample_data, |s| &s.token);
    let calibs = index(&tables.calibrated_sensor, |s| &s.token);
    let poses = index(&tables.ego_pose, |s| &s.token);
    let sensors = index(&tables.sensor, |s| &s.token);
    let logs = index(&tables.log, |s| &s.token);
    let sd_table = dir.join("sample_data.json").display().to_string();

    let channel_of = |sd: &SampleData| -> anyhow::Result<&str> {
        let from = || format!("{sd_table}: sample_data {} ({})", sd.token, sd.filename);
        let cs = lookup(&calibs, &sd.calibrated_sensor_token, "calibrated_sensor", &from)?;
        let from_cs =
            || format!("{}: calibrated_sensor {}", dir.join("calibrated_sensor.json").display(), cs.token);
        Ok(lookup(&sensors, &cs.sensor_token, "sensor", &from_cs)?.channel.as_str())
    };
    // The key frames of every sample, per channel.
    let mut key: HashMap<(&str, &str), &SampleData> = HashMap::new();
    for sd in &tables.sample_data {
        if sd.is_key_frame {
            let ch = channel_of(sd)?;
            if ch == CAMERA || ch == LIDAR {
                key.insert((sd.sample_token.as_str(), ch), sd);
            }
        }
    }
    let pose_of = |sd: &SampleData| -> anyhow::Result<Rigid> {
        let from = || format!("{sd_table}: sample_data {} ({})", sd.token, sd.filename);
        let cs = lookup(&calibs, &sd.calibrated_sensor_token, "calibrated_sensor", &from)?;
        let ego = lookup(&poses, &sd.ego_pose_token, "ego_pose", &from)?;
        Ok(Rigid::from_quaternion(ego.rotation, ego.translation)
            .compose(&Rigid::from_quaternion(cs.rotation, cs.translation)))
    };
    let neighbour = |sd: &SampleData, token: &str, field: &str| -> anyhow::Result<Option<&SampleData>> {
        if token.is_empty() {
            return Ok(None);
        }
        let from = || format!("{sd_table}: sample_data {} ({}), field {field}", sd.token, sd.filename);
        Ok(Some(lookup(&sds, token, "sample_data", &from)?))
    };

    let wanted: HashSet<&str> = names.iter().map(String::as_str).collect();
    let split_scenes: Vec<&Scene> =
        tables.scene.iter().filter(|s| wanted.contains(s.name.as_str())).collect();
    if split_scenes.is_empty() {
        bail!(
            "{} holds no scene of the official {} {} split ({} scenes): is --version right?",
            dir.join("scene.json").display(),
            opts.version,
            opts.split,
            names.len()
        );
    }
    let mut report = Report {
        scenes: split_scenes.len(),
        seconds_tables: start.elapsed().as_secs_f64(),
        ..Report::default()
    };
    let mut frames: Vec<Keyframe> = Vec::new();
    for scene in &split_scenes {
        let scene_from =
            || format!("{}: scene {} ({})", dir.join("scene.json").display(), scene.token, scene.name);
        lookup(&logs, &scene.log_token, "log", &scene_from)?;
        let condition = condition_of(&scene.description);
        let first = lookup(&samples, &scene.first_sample_token, "sample", &scene_from)?;
        // The scene's CAM_FRONT chain, for frame indices.
        let cam0 = key.get(&(first.token.as_str(), CAMERA)).copied().with_context(|| {
            format!("{}: sample {} has no {CAMERA} key frame in {sd_table}", scene.name, first.token)
        })?;
        let mut chain_start = cam0;
        let mut guard = 0usize;
        while let Some(p) = neighbour(chain_start, &chain_start.prev, "prev")? {
            chain_start = p;
            guard += 1;
            if guard > tables.sample_data.len() {
                bail!("{sd_table}: the prev links of sample_data {} form a cycle", cam0.token);
            }
        }
        let mut frame_of: HashMap<&str, u32> = HashMap::new();
        let mut cur = Some(chain_start);
        while let Some(sd) = cur {
            if frame_of.insert(sd.token.as_str(), frame_of.len() as u32).is_some() {
                bail!("{sd_table}: the next links of sample_data {} form a cycle", sd.token);
            }
            cur = neighbour(sd, &sd.next, "next")?;
        }
        let mut token = scene.first_sample_token.as_str();
        let mut seen = 0usize;
        while !token.is_empty() {
            let sample = lookup(&samples, token, "sample", &scene_from)?;
            seen += 1;
            if seen > tables.sample.len() {
                bail!(
                    "{}: the next links of scene {}'s samples form a cycle",
                    dir.join("sample.json").display(),
                    scene.name
                );
            }
            token = sample.next.as_str();
            report.keyframes += 1;
            if !keep.contains(&condition) {
                report.dropped_condition += 1;
                continue;
            }
            let missing = |ch: &str| {
                format!(
                    "{}: sample {} of scene {} has no {ch} key frame in {sd_table}",
                    dir.join("sample.json").display(),
                    sample.token,
                    scene.name
                )
            };
            let cam = *key.get(&(sample.token.as_str(), CAMERA)).with_context(|| missing(CAMERA))?;
            let lidar = *key.get(&(sample.token.as_str(), LIDAR)).with_context(|| missing(LIDAR))?;
            let prev = neighbour(cam, &cam.prev, "prev")?;
            let next = neighbour(cam, &cam.next, "next")?;
            if train && (prev.is_none() || next.is_none()) {
                report.dropped_no_neighbour += 1;
                continue;
            }
            let cam_pose = pose_of(cam)?;
            let ego_of = |sd: &SampleData| -> anyhow::Result<[f64; 3]> {
                let from = || format!("{sd_table}: sample_data {} ({})", sd.token, sd.filename);
                Ok(lookup(&poses, &sd.ego_pose_token, "ego_pose", &from)?.translation)
            };
            let cam_ego = ego_of(cam)?;
            // The camera centre's displacement (the velocity target) and the filter's: the
            // camera's or, as md4all, the ego origin's.
            let motion = |n: Option<&SampleData>| -> anyhow::Result<Option<(f64, f64, f64)>> {
                let Some(n) = n else { return Ok(None) };
                let dist =
                    |a: [f64; 3], b: [f64; 3]| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt();
                let d = dist(pose_of(n)?.t, cam_pose.t);
                let filtered = match opts.static_speed {
                    StaticSpeed::Camera => d,
                    StaticSpeed::Ego => dist(ego_of(n)?, cam_ego),
                };
                Ok(Some((d, filtered, (n.timestamp - cam.timestamp).abs() as f64 * 1e-6)))
            };
            let (mp, mn) = (motion(prev)?, motion(next)?);
            let rates: Vec<f64> =
                [mp, mn].into_iter().flatten().filter(|m| m.2 > 0.0).map(|(_, d, dt)| d / dt).collect();
            let speed = (!rates.is_empty()).then(|| rates.iter().sum::<f64>() / rates.len() as f64);
            if train && opts.static_filter && speed.unwrap_or(0.0) < STATIC_SPEED {
                report.dropped_static += 1;
                continue;
            }
            let frame = *frame_of.get(cam.token.as_str()).expect("a key frame lies on its scene's chain");
            frames.push(Keyframe {
                scene,
                frame,
                condition,
                cam,
                prev,
                next,
                lidar,
                cam_pose,
                translation_prev: mp.map(|m| m.0),
                translation_next: mn.map(|m| m.0),
                speed,
            });
        }
    }

    // md4all's `get_cam_intrinsics`: the first sensor named CAM_FRONT, its first calibration.
    let first_calibration = match opts.calibration {
        Calibration::Own => None,
        Calibration::First => {
            let sensor =
                tables.sensor.iter().find(|s| s.channel == CAMERA).with_context(|| {
                    format!("{}: no sensor is {CAMERA}", dir.join("sensor.json").display())
                })?;
            let cs = tables.calibrated_sensor.iter().find(|c| c.sensor_token == sensor.token).with_context(
                || format!("{}: no record of sensor {CAMERA}", dir.join("calibrated_sensor.json").display()),
            )?;
            Some(cs)
        }
    };
    let intrinsics_of = |cs: &CalibratedSensor| -> anyhow::Result<[f64; 4]> {
        let m = &cs.camera_intrinsic;
        if m.len() != 3 || m.iter().any(|r| r.len() != 3) {
            bail!(
                "{}: calibrated_sensor {} of {CAMERA} has no 3×3 camera_intrinsic",
                dir.join("calibrated_sensor.json").display(),
                cs.token
            );
        }
        Ok([m[0][0], m[1][1], m[0][2], m[1][2]])
    };
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let image_of = |sd: &SampleData| -> anyhow::Result<(PathBuf, String)> {
        let path = opts.root.join(&sd.filename);
        if !path.is_file() {
            bail!("image {} of sample_data {} ({sd_table}) does not exist", path.display(), sd.token);
        }
        let rel = match opts.size {
            None => relative_path(&opts.out, &path)?,
            Some(_) => format!("images/{}", sd.filename),
        };
        Ok((path, rel))
    };
    let results: Vec<anyhow::Result<(Sample, usize)>> = frames
        .par_iter()
        .map(|kf| -> anyhow::Result<(Sample, usize)> {
            let (native_w, native_h) = (kf.cam.width, kf.cam.height);
            let from = || format!("{sd_table}: sample_data {} ({})", kf.cam.token, kf.cam.filename);
            let cs = lookup(&calibs, &kf.cam.calibrated_sensor_token, "calibrated_sensor", &from)?;
            // The devkit projects with the image's own calibration; the manifest's intrinsics
            // may come from md4all's first record.
            let own_k = intrinsics_of(cs)?;
            let native_k = match first_calibration {
                Some(first) => intrinsics_of(first)?,
                None => own_k,
            };
            let rect = (0, 0, native_w, native_h);
            let scale =
                |k, w, h| scale_intrinsics(k, rect, (native_w, native_h), w, h, opts.intrinsics_scaling);
            let (w, h, k) = match opts.size {
                None => (native_w, native_h, native_k),
                Some((h, w)) => (w, h, scale(native_k, w, h)),
            };
            let (gw, gh, gk) = match opts.gt_size {
                GroundTruthSize::Native => (native_w, native_h, own_k),
                GroundTruthSize::Images => (w, h, scale(own_k, w, h)),
            };
            let (image_path, image) = image_of(kf.cam)?;
            let prev = kf.prev.map(image_of).transpose()?;
            let next = kf.next.map(image_of).transpose()?;
            if opts.size.is_some() {
                for (src, rel) in [Some((image_path.clone(), image.clone())), prev.clone(), next.clone()]
                    .into_iter()
                    .flatten()
                {
                    let dst = opts.out.join(&rel);
                    if !dst.exists() {
                        write_resized(read_rgb(&src)?, (0, 0, native_w, native_h), w, h, &dst)?;
                    }
                }
            }
            // Ground truth: LiDAR → global at the LiDAR's time → camera at the camera's time.
            let lidar_to_global = pose_of(kf.lidar)?;
            let lidar_to_cam = kf.cam_pose.inverse().compose(&lidar_to_global);
            let pcd = opts.root.join(&kf.lidar.filename);
            let points = read_points(&pcd, &kf.lidar.token)?;
            let cam_points: Vec<[f64; 3]> =
                points.iter().map(|p| lidar_to_cam.apply([p[0] as f64, p[1] as f64, p[2] as f64])).collect();
            let depth = project(&cam_points, gk, gw, gh, opts.rasterizer);
            let depth_rel = format!("depth/{}/{}.png", kf.scene.name, kf.cam.token);
            let depth_path = opts.out.join(&depth_rel);
            if let Some(d) = depth_path.parent() {
                std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
            }
            crate::depth_png::write(&depth_path, gw, gh, &depth)
                .with_context(|| format!("writing {}", depth_path.display()))?;
            Ok((
                Sample {
                    id: format!("{}/{}", kf.scene.name, kf.cam.sample_token),
                    sequence: kf.scene.name.clone(),
                    frame: kf.frame,
                    timestamp: kf.cam.timestamp as f64 * 1e-6,
                    condition: kf.condition,
                    image,
                    prev: prev.map(|p| p.1),
                    next: next.map(|n| n.1),
                    width: w,
                    height: h,
                    intrinsics: k,
                    translation_prev: kf.translation_prev,
                    translation_next: kf.translation_next,
                    speed: kf.speed,
                    pose: Some(kf.cam_pose.matrix()),
                    depth: Some(depth_rel),
                    dense_depth: None,
                    translations: BTreeMap::new(),
                },
                points.len(),
            ))
        })
        .collect();
    let mut out = Vec::with_capacity(results.len());
    for r in results {
        let (s, n) = r?;
        *report.per_condition.entry(s.condition).or_default() += 1;
        report.lidar_points += n;
        out.push(s);
    }
    report.samples = out.len();
    let manifest = Manifest { root: opts.out.clone(), samples: out };
    let path = opts.out.join(format!("{}.jsonl", opts.split));
    manifest.write(&path)?;
    report.manifest = path.display().to_string();
    report.seconds = start.elapsed().as_secs_f64();
    Ok((manifest, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn official_splits_have_the_devkit_sizes() {
        assert_eq!(split_scenes("v1.0-trainval", "train").unwrap().len(), 700);
        assert_eq!(split_scenes("v1.0-trainval", "val").unwrap().len(), 150);
        assert_eq!(split_scenes("v1.0-mini", "train").unwrap().len(), 8);
        assert_eq!(split_scenes("v1.0-mini", "val").unwrap(), ["scene-0103", "scene-0916"]);
        assert_eq!(split_scenes("v1.0-trainval", "train").unwrap()[0], "scene-0001");
        assert!(split_scenes("v1.0-test", "train").unwrap_err().to_string().contains("v1.0-trainval"));
        assert!(split_scenes("v1.0-mini", "test").is_err());
    }

    #[test]
    fn conditions_come_from_the_description() {
        assert_eq!(condition_of("Night, big street, bus stop"), Condition::Night);
        assert_eq!(condition_of("Rain, parking lot"), Condition::DayRain);
        assert_eq!(condition_of("night, Rain, peds"), Condition::NightRain);
        assert_eq!(condition_of("Parked cars, jaywalker"), Condition::DayClear);
    }
}
