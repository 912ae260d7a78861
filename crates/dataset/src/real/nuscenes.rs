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
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum StaticSpeed {
    /// md4all's `is_velocity_above_thresh`: the ego origin (`ego_pose` translations).
    Ego,
    /// The camera centre (ego pose composed with the calibrated sensor).
    Camera,
}

/// Which CAM_FRONT calibration gives a sample's intrinsics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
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

/// The tables indexed by token, with the error context every lookup names.
struct Index<'a> {
    tables: &'a Tables,
    /// `ROOT/VERSION`, the folder of the tables.
    dir: PathBuf,
    /// `sample_data.json`'s path, as errors name it.
    sd_table: String,
    samples: HashMap<&'a str, &'a SampleRecord>,
    sds: HashMap<&'a str, &'a SampleData>,
    calibs: HashMap<&'a str, &'a CalibratedSensor>,
    poses: HashMap<&'a str, &'a EgoPose>,
    sensors: HashMap<&'a str, &'a Sensor>,
    logs: HashMap<&'a str, &'a Log>,
    /// The key frames of every sample, per channel (CAM_FRONT and LIDAR_TOP only).
    key: HashMap<(&'a str, &'a str), &'a SampleData>,
}

impl<'a> Index<'a> {
    /// Indexes `tables` (loaded from `dir`) by token and finds every sample's key frames.
    fn new(tables: &'a Tables, dir: PathBuf) -> anyhow::Result<Self> {
        let mut index = Self {
            tables,
            sd_table: dir.join("sample_data.json").display().to_string(),
            dir,
            samples: index(&tables.sample, |s| &s.token),
            sds: index(&tables.sample_data, |s| &s.token),
            calibs: index(&tables.calibrated_sensor, |s| &s.token),
            poses: index(&tables.ego_pose, |s| &s.token),
            sensors: index(&tables.sensor, |s| &s.token),
            logs: index(&tables.log, |s| &s.token),
            key: HashMap::new(),
        };
        // The key frames of every sample, per channel.
        for sd in &tables.sample_data {
            if sd.is_key_frame {
                let ch = index.channel_of(sd)?;
                if ch == CAMERA || ch == LIDAR {
                    index.key.insert((sd.sample_token.as_str(), ch), sd);
                }
            }
        }
        Ok(index)
    }

    /// The start of an error about `sd`: the table, its token and its file.
    fn sd_from(&self, sd: &SampleData) -> String {
        format!("{}: sample_data {} ({})", self.sd_table, sd.token, sd.filename)
    }

    /// The channel (`CAM_FRONT`, `LIDAR_TOP`, …) of `sd`'s sensor.
    fn channel_of(&self, sd: &SampleData) -> anyhow::Result<&'a str> {
        let from = || self.sd_from(sd);
        let cs = lookup(&self.calibs, &sd.calibrated_sensor_token, "calibrated_sensor", &from)?;
        let from_cs = || {
            format!("{}: calibrated_sensor {}", self.dir.join("calibrated_sensor.json").display(), cs.token)
        };
        Ok(lookup(&self.sensors, &cs.sensor_token, "sensor", &from_cs)?.channel.as_str())
    }

    /// Sensor → global at `sd`'s time: its ego pose composed with its calibrated sensor.
    fn pose_of(&self, sd: &SampleData) -> anyhow::Result<Rigid> {
        let from = || self.sd_from(sd);
        let cs = lookup(&self.calibs, &sd.calibrated_sensor_token, "calibrated_sensor", &from)?;
        let ego = lookup(&self.poses, &sd.ego_pose_token, "ego_pose", &from)?;
        Ok(Rigid::from_quaternion(ego.rotation, ego.translation)
            .compose(&Rigid::from_quaternion(cs.rotation, cs.translation)))
    }

    /// The ego origin (global) at `sd`'s time.
    fn ego_of(&self, sd: &SampleData) -> anyhow::Result<[f64; 3]> {
        let from = || self.sd_from(sd);
        Ok(lookup(&self.poses, &sd.ego_pose_token, "ego_pose", &from)?.translation)
    }

    /// The sample_data `token` that `sd`'s `field` (prev or next) links to; `None` when empty.
    fn neighbour(&self, sd: &SampleData, token: &str, field: &str) -> anyhow::Result<Option<&'a SampleData>> {
        if token.is_empty() {
            return Ok(None);
        }
        let from = || format!("{}, field {field}", self.sd_from(sd));
        Ok(Some(lookup(&self.sds, token, "sample_data", &from)?))
    }

    /// The scenes of the split list `names`; an error naming `scene.json` when it holds none.
    fn split_scenes(&self, names: &[String], opts: &Options) -> anyhow::Result<Vec<&'a Scene>> {
        let wanted: HashSet<&str> = names.iter().map(String::as_str).collect();
        let split_scenes: Vec<&Scene> =
            self.tables.scene.iter().filter(|s| wanted.contains(s.name.as_str())).collect();
        if split_scenes.is_empty() {
            bail!(
                "{} holds no scene of the official {} {} split ({} scenes): is --version right?",
                self.dir.join("scene.json").display(),
                opts.version,
                opts.split,
                names.len()
            );
        }
        Ok(split_scenes)
    }

    /// The frame index of every sample_data on the chain through `cam0` (a scene's first
    /// CAM_FRONT key frame): its prev links followed to the chain's start, then its next links
    /// counted from there.
    fn chain_frames(&self, cam0: &'a SampleData) -> anyhow::Result<HashMap<&'a str, u32>> {
        let sd_table = &self.sd_table;
        let mut chain_start = cam0;
        let mut guard = 0usize;
        while let Some(p) = self.neighbour(chain_start, &chain_start.prev, "prev")? {
            chain_start = p;
            guard += 1;
            if guard > self.tables.sample_data.len() {
                bail!("{sd_table}: the prev links of sample_data {} form a cycle", cam0.token);
            }
        }
        let mut frame_of: HashMap<&str, u32> = HashMap::new();
        let mut cur = Some(chain_start);
        while let Some(sd) = cur {
            if frame_of.insert(sd.token.as_str(), frame_of.len() as u32).is_some() {
                bail!("{sd_table}: the next links of sample_data {} form a cycle", sd.token);
            }
            cur = self.neighbour(sd, &sd.next, "next")?;
        }
        Ok(frame_of)
    }

    /// Walks the samples of `scene` and pushes the keyframes `opts` keeps onto `frames`,
    /// counting the others in `report`.
    fn scene_keyframes(
        &self,
        scene: &'a Scene,
        opts: &Options,
        keep: &[Condition],
        report: &mut Report,
        frames: &mut Vec<Keyframe<'a>>,
    ) -> anyhow::Result<()> {
        let dir = &self.dir;
        let scene_from =
            || format!("{}: scene {} ({})", dir.join("scene.json").display(), scene.token, scene.name);
        lookup(&self.logs, &scene.log_token, "log", &scene_from)?;
        let condition = condition_of(&scene.description);
        let first = lookup(&self.samples, &scene.first_sample_token, "sample", &scene_from)?;
        // The scene's CAM_FRONT chain, for frame indices.
        let cam0 = self.key.get(&(first.token.as_str(), CAMERA)).copied().with_context(|| {
            format!("{}: sample {} has no {CAMERA} key frame in {}", scene.name, first.token, self.sd_table)
        })?;
        let frame_of = self.chain_frames(cam0)?;
        let mut token = scene.first_sample_token.as_str();
        let mut seen = 0usize;
        while !token.is_empty() {
            let sample = lookup(&self.samples, token, "sample", &scene_from)?;
            seen += 1;
            if seen > self.tables.sample.len() {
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
            if let Some(kf) = self.keyframe(scene, sample, condition, &frame_of, opts, report)? {
                frames.push(kf);
            }
        }
        Ok(())
    }

    /// The keyframe of `sample` (of `scene`, in `condition`), or `None` when the train split's
    /// neighbour or static filter drops it (counted in `report`).
    fn keyframe(
        &self,
        scene: &'a Scene,
        sample: &SampleRecord,
        condition: Condition,
        frame_of: &HashMap<&str, u32>,
        opts: &Options,
        report: &mut Report,
    ) -> anyhow::Result<Option<Keyframe<'a>>> {
        let train = opts.split == "train";
        let missing = |ch: &str| {
            format!(
                "{}: sample {} of scene {} has no {ch} key frame in {}",
                self.dir.join("sample.json").display(),
                sample.token,
                scene.name,
                self.sd_table
            )
        };
        let cam = *self.key.get(&(sample.token.as_str(), CAMERA)).with_context(|| missing(CAMERA))?;
        let lidar = *self.key.get(&(sample.token.as_str(), LIDAR)).with_context(|| missing(LIDAR))?;
        let prev = self.neighbour(cam, &cam.prev, "prev")?;
        let next = self.neighbour(cam, &cam.next, "next")?;
        if train && (prev.is_none() || next.is_none()) {
            report.dropped_no_neighbour += 1;
            return Ok(None);
        }
        let cam_pose = self.pose_of(cam)?;
        let cam_ego = self.ego_of(cam)?;
        let mp = self.motion(cam, &cam_pose, cam_ego, prev, opts.static_speed)?;
        let mn = self.motion(cam, &cam_pose, cam_ego, next, opts.static_speed)?;
        let speed = mean_speed([mp, mn]);
        if train && opts.static_filter && speed.unwrap_or(0.0) < STATIC_SPEED {
            report.dropped_static += 1;
            return Ok(None);
        }
        let frame = *frame_of.get(cam.token.as_str()).expect("a key frame lies on its scene's chain");
        Ok(Some(Keyframe {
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
        }))
    }

    /// The motion from `cam` (its pose `cam_pose`, its ego origin `cam_ego`) to the neighbour
    /// `n`: `(camera centre displacement, the displacement the static filter measures, seconds
    /// between them)`; `None` without a neighbour.
    fn motion(
        &self,
        cam: &SampleData,
        cam_pose: &Rigid,
        cam_ego: [f64; 3],
        n: Option<&SampleData>,
        static_speed: StaticSpeed,
    ) -> anyhow::Result<Option<(f64, f64, f64)>> {
        // The camera centre's displacement (the velocity target) and the filter's: the
        // camera's or, as md4all, the ego origin's.
        let Some(n) = n else { return Ok(None) };
        let dist = |a: [f64; 3], b: [f64; 3]| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt();
        let d = dist(self.pose_of(n)?.t, cam_pose.t);
        let filtered = match static_speed {
            StaticSpeed::Camera => d,
            StaticSpeed::Ego => dist(self.ego_of(n)?, cam_ego),
        };
        Ok(Some((d, filtered, (n.timestamp - cam.timestamp).abs() as f64 * 1e-6)))
    }

    /// The image of `sd`: its path, and its path in the manifest (relative to `opts.out`, or
    /// the resized copy's under `images/` when `opts.size` is set).
    fn image_of(&self, sd: &SampleData, opts: &Options) -> anyhow::Result<(PathBuf, String)> {
        let path = opts.root.join(&sd.filename);
        if !path.is_file() {
            bail!("image {} of sample_data {} ({}) does not exist", path.display(), sd.token, self.sd_table);
        }
        let rel = match opts.size {
            None => relative_path(&opts.out, &path)?,
            Some(_) => format!("images/{}", sd.filename),
        };
        Ok((path, rel))
    }

    /// Writes the files of keyframe `kf` (its resized images and its depth map) and returns its
    /// manifest line and the LiDAR point count.
    fn write_sample(
        &self,
        kf: &Keyframe,
        opts: &Options,
        first_calibration: Option<&CalibratedSensor>,
    ) -> anyhow::Result<(Sample, usize)> {
        let native = (kf.cam.width, kf.cam.height);
        let from = || self.sd_from(kf.cam);
        let cs = lookup(&self.calibs, &kf.cam.calibrated_sensor_token, "calibrated_sensor", &from)?;
        // The devkit projects with the image's own calibration; the manifest's intrinsics
        // may come from md4all's first record.
        let own_k = intrinsics_of(cs, &self.dir)?;
        let native_k = match first_calibration {
            Some(first) => intrinsics_of(first, &self.dir)?,
            None => own_k,
        };
        let ((w, h, k), (gw, gh, gk)) = geometry(own_k, native_k, native, opts);
        let (image_path, image) = self.image_of(kf.cam, opts)?;
        let prev = kf.prev.map(|sd| self.image_of(sd, opts)).transpose()?;
        let next = kf.next.map(|sd| self.image_of(sd, opts)).transpose()?;
        if opts.size.is_some() {
            let images = [Some((image_path.clone(), image.clone())), prev.clone(), next.clone()];
            write_resized_images(images.into_iter().flatten(), native, (w, h), &opts.out)?;
        }
        let (depth, points) = self.write_ground_truth(kf, (gw, gh, gk), opts)?;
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
                depth: Some(depth),
                dense_depth: None,
                translations: BTreeMap::new(),
            },
            points,
        ))
    }

    /// Projects the LiDAR sweep of `kf` into its camera with the intrinsics `k` at `width`×`height`
    /// and writes the depth PNG: its path in the manifest and the sweep's point count.
    fn write_ground_truth(
        &self,
        kf: &Keyframe,
        (width, height, k): Raster,
        opts: &Options,
    ) -> anyhow::Result<(String, usize)> {
        // Ground truth: LiDAR → global at the LiDAR's time → camera at the camera's time.
        let lidar_to_global = self.pose_of(kf.lidar)?;
        let lidar_to_cam = kf.cam_pose.inverse().compose(&lidar_to_global);
        let pcd = opts.root.join(&kf.lidar.filename);
        let points = read_points(&pcd, &kf.lidar.token)?;
        let cam_points: Vec<[f64; 3]> =
            points.iter().map(|p| lidar_to_cam.apply([p[0] as f64, p[1] as f64, p[2] as f64])).collect();
        let depth = project(&cam_points, k, width, height, opts.rasterizer);
        let depth_rel = format!("depth/{}/{}.png", kf.scene.name, kf.cam.token);
        let depth_path = opts.out.join(&depth_rel);
        if let Some(d) = depth_path.parent() {
            std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
        }
        crate::depth_png::write(&depth_path, width, height, &depth)
            .with_context(|| format!("writing {}", depth_path.display()))?;
        Ok((depth_rel, points.len()))
    }
}

/// The conditions kept: `opts.conditions`, else day-clear for train (md4all's easy set) and
/// all for val.
fn kept_conditions(opts: &Options) -> Vec<Condition> {
    opts.conditions.clone().unwrap_or_else(|| {
        if opts.split == "train" {
            vec![Condition::DayClear]
        } else {
            Condition::ALL.to_vec()
        }
    })
}

/// The mean speed (m/s) over the neighbours' motions (see `Index::motion`) that have a
/// positive time step, measured by the static filter's displacement; `None` when none has.
fn mean_speed(motions: [Option<(f64, f64, f64)>; 2]) -> Option<f64> {
    let rates: Vec<f64> =
        motions.into_iter().flatten().filter(|m| m.2 > 0.0).map(|(_, d, dt)| d / dt).collect();
    (!rates.is_empty()).then(|| rates.iter().sum::<f64>() / rates.len() as f64)
}

/// md4all's `get_cam_intrinsics`: the first sensor named CAM_FRONT, its first calibration;
/// `None` for `Calibration::Own`.
fn first_calibration<'a>(
    tables: &'a Tables,
    calibration: Calibration,
    dir: &Path,
) -> anyhow::Result<Option<&'a CalibratedSensor>> {
    Ok(match calibration {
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
    })
}

/// `[fx, fy, cx, cy]` of a CAM_FRONT calibration; an error naming `dir`'s
/// `calibrated_sensor.json` when it holds no 3×3 matrix.
fn intrinsics_of(cs: &CalibratedSensor, dir: &Path) -> anyhow::Result<[f64; 4]> {
    let m = &cs.camera_intrinsic;
    if m.len() != 3 || m.iter().any(|r| r.len() != 3) {
        bail!(
            "{}: calibrated_sensor {} of {CAMERA} has no 3×3 camera_intrinsic",
            dir.join("calibrated_sensor.json").display(),
            cs.token
        );
    }
    Ok([m[0][0], m[1][1], m[0][2], m[1][2]])
}

/// A raster: its width, height and intrinsics `[fx, fy, cx, cy]` at that size.
type Raster = (u32, u32, [f64; 4]);

/// The images' raster and the ground truth's, for a camera of `native` `(width, height)` whose
/// own calibration is `own_k` and whose manifest intrinsics start from `native_k`: the images at
/// `opts.size` (else native) with `native_k` scaled; the ground truth at the native size with
/// `own_k`, or with `--gt-size images` at the images' size with `own_k` scaled.
fn geometry(own_k: [f64; 4], native_k: [f64; 4], native: (u32, u32), opts: &Options) -> (Raster, Raster) {
    let (native_w, native_h) = native;
    let rect = (0, 0, native_w, native_h);
    let scale = |k, w, h| scale_intrinsics(k, rect, (native_w, native_h), w, h, opts.intrinsics_scaling);
    let (w, h, k) = match opts.size {
        None => (native_w, native_h, native_k),
        Some((h, w)) => (w, h, scale(native_k, w, h)),
    };
    let (gw, gh, gk) = match opts.gt_size {
        GroundTruthSize::Native => (native_w, native_h, own_k),
        GroundTruthSize::Images => (w, h, scale(own_k, w, h)),
    };
    ((w, h, k), (gw, gh, gk))
}

/// Writes each `(source, manifest path)` image, resized from `native` to `size` (both
/// `(width, height)`), under `out`; images already there are kept.
fn write_resized_images(
    images: impl Iterator<Item = (PathBuf, String)>,
    (native_w, native_h): (u32, u32),
    (w, h): (u32, u32),
    out: &Path,
) -> anyhow::Result<()> {
    for (src, rel) in images {
        let dst = out.join(&rel);
        if !dst.exists() {
            write_resized(read_rgb(&src)?, (0, 0, native_w, native_h), w, h, &dst)?;
        }
    }
    Ok(())
}

/// Collects the samples written (the first error, in keyframe order, wins), counts them in
/// `report` and writes the manifest `out/SPLIT.jsonl`.
fn write_manifest(
    opts: &Options,
    results: Vec<anyhow::Result<(Sample, usize)>>,
    report: &mut Report,
) -> anyhow::Result<Manifest> {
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
    Ok(manifest)
}

/// Reads the split, writes its depth maps (and resized images) under `out`, and the manifest
/// `out/SPLIT.jsonl`.
pub fn read(opts: &Options) -> anyhow::Result<(Manifest, Report)> {
    let start = std::time::Instant::now();
    let names = split_scenes(&opts.version, &opts.split)?;
    let keep = kept_conditions(opts);
    let tables = Tables::load(&opts.root, &opts.version)?;
    let index = Index::new(&tables, opts.root.join(&opts.version))?;
    let split_scenes = index.split_scenes(&names, opts)?;
    let mut report = Report {
        scenes: split_scenes.len(),
        seconds_tables: start.elapsed().as_secs_f64(),
        ..Report::default()
    };
    let mut frames: Vec<Keyframe> = Vec::new();
    for scene in &split_scenes {
        index.scene_keyframes(scene, opts, &keep, &mut report, &mut frames)?;
    }
    let first_calibration = first_calibration(&tables, opts.calibration, &index.dir)?;
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let results: Vec<anyhow::Result<(Sample, usize)>> =
        frames.par_iter().map(|kf| index.write_sample(kf, opts, first_calibration)).collect();
    let manifest = write_manifest(opts, results, &mut report)?;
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

    #[test]
    fn the_mean_speed_skips_missing_neighbours_and_zero_time_steps() {
        // (camera displacement, filtered displacement, seconds): the filtered one counts.
        assert_eq!(mean_speed([Some((9.0, 1.0, 0.5)), Some((9.0, 3.0, 0.5))]), Some(4.0));
        assert_eq!(mean_speed([None, Some((9.0, 3.0, 0.5))]), Some(6.0));
        assert_eq!(mean_speed([Some((9.0, 1.0, 0.0)), Some((9.0, 3.0, 0.25))]), Some(12.0));
        assert_eq!(mean_speed([Some((9.0, 1.0, 0.0)), None]), None);
        assert_eq!(mean_speed([None, None]), None);
    }

    #[test]
    fn intrinsics_come_from_the_3x3_matrix() {
        let mut cs = CalibratedSensor {
            token: "c".into(),
            sensor_token: "s".into(),
            translation: [0.0; 3],
            rotation: [1.0, 0.0, 0.0, 0.0],
            camera_intrinsic: vec![vec![1266.4, 0.0, 816.3], vec![0.0, 1260.1, 491.5], vec![0.0, 0.0, 1.0]],
        };
        assert_eq!(intrinsics_of(&cs, Path::new("v")).unwrap(), [1266.4, 1260.1, 816.3, 491.5]);
        cs.camera_intrinsic.pop();
        let e = intrinsics_of(&cs, Path::new("v")).unwrap_err().to_string();
        assert!(e.contains("calibrated_sensor.json") && e.contains("no 3×3"), "{e}");
    }

    #[test]
    fn images_take_the_manifest_intrinsics_and_the_ground_truth_its_own() {
        let (own, first) = ([1200.0, 1200.0, 800.0, 450.0], [1000.0, 1000.0, 790.0, 440.0]);
        let mut opts = Options::new(Path::new("r"), "v1.0-mini", "val", Path::new("o"));
        let native = (1600, 900);
        assert_eq!(geometry(own, first, native, &opts), ((1600, 900, first), (1600, 900, own)));
        opts.size = Some((450, 800));
        let half_first = [500.0, 500.0, 395.0, 220.0];
        assert_eq!(geometry(own, first, native, &opts), ((800, 450, half_first), (1600, 900, own)));
        opts.gt_size = GroundTruthSize::Images;
        let half_own = [600.0, 600.0, 400.0, 225.0];
        assert_eq!(geometry(own, first, native, &opts), ((800, 450, half_first), (800, 450, half_own)));
    }
}
