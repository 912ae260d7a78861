//! The synthetic world as a nuScenes-format dataset: the devkit's 13 JSON tables in
//! `OUT/VERSION/`, CAM_FRONT images in `samples/` (key frames) and `sweeps/`, and LIDAR_TOP
//! `.pcd.bin` point clouds (float32 x, y, z, intensity, ring, in the LiDAR frame).
//!
//! - Scenes: every day-clear train sequence, the night / day-rain / night-rain GAN sequences
//!   (train scenes in those conditions, as nuScenes has), and each validation sequence in those
//!   four conditions (fog and snow have no nuScenes counterpart); named by the official
//!   train / val lists in order, so the official split gives back the world's.
//! - Frames: every world frame is a CAM_FRONT and a LIDAR_TOP sample_data (its own ego pose,
//!   same timestamp); every `frame_rate/2`-th (2 Hz, as nuScenes) is a key frame with a sample.
//! - Frames of reference: global = (world Z, −X, Y) (x forward, y left, z up: the world is
//!   x right, y up, z forward); ego x forward, y left, z up on the road below the rear axle,
//!   1.70 m behind the camera; CAM_FRONT x right, y down, z forward; LIDAR_TOP x right,
//!   y forward, z up, mounted where the world's LiDAR is (0.4 m above, 0.3 m behind the camera).
//! - LiDAR points: the world LiDAR's own returns (`synth::lidar::scan`, re-cast from the
//!   world's seed in the scene's condition: rain's false far returns included), the beams that
//!   land in the camera's view, moved from the camera frame into the LiDAR frame and stored as
//!   float32. Ring: the beam nearest the point's elevation; intensity: the image's luma at the
//!   return's pixel.
use super::{claim_empty, read_world, token};
use crate::real::nuscenes::{
    CalibratedSensor, EgoPose, Log, SampleData, SampleRecord, Scene, Sensor, CAMERA, LIDAR,
};
use crate::real::{read_rgb, write_file, Rigid};
use crate::synth::{camera::Camera, image_path, lidar, lidar_path, Sequence, Split, SynthConfig};
use crate::Condition;
use anyhow::{bail, Context};
use rayon::prelude::*;
use serde::Serialize;
use std::path::Path;

/// CAM_FRONT's position in the ego frame (m; nuScenes': 1.70, 0.02, 1.51).
pub const CAMERA_FORWARD: f64 = 1.70;
/// The first timestamp (µs), nuScenes-like.
const BASE_TIMESTAMP: i64 = 1_532_402_927_612_460;
/// Scenes are this far apart in time (µs).
const SCENE_GAP: i64 = 1_000_000_000;

const K_SCENE: u64 = 1;
const K_SAMPLE: u64 = 2;
const K_SD_CAM: u64 = 3;
const K_SD_LIDAR: u64 = 4;
const K_EGO_CAM: u64 = 5;
const K_EGO_LIDAR: u64 = 6;
const K_CALIB_CAM: u64 = 7;
const K_CALIB_LIDAR: u64 = 8;
const K_LOG: u64 = 9;
const K_SENSOR: u64 = 10;
const K_MAP: u64 = 11;

/// One exported frame: where the world keeps it and where the export put it.
#[derive(Debug, Clone, Serialize)]
pub struct ExportedFrame {
    pub world_image: String,
    pub world_lidar: String,
    pub camera: String,
    pub lidar: String,
    pub key_frame: bool,
    pub timestamp: i64,
    pub points: usize,
}

/// One exported scene.
#[derive(Debug, Clone, Serialize)]
pub struct ExportedScene {
    pub name: String,
    /// The official split it lands in: `train` or `val`.
    pub split: String,
    /// The world's split and sequence it came from.
    pub world_split: String,
    pub sequence: String,
    pub condition: Condition,
    pub frames: Vec<ExportedFrame>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Export {
    pub version: String,
    pub scenes: Vec<ExportedScene>,
    pub sample_data: usize,
    pub points: usize,
    pub seconds: f64,
}

fn description(c: Condition) -> String {
    let prefix = match c {
        Condition::Night => "Night, ",
        Condition::DayRain => "Rain, ",
        Condition::NightRain => "Night, rain, ",
        _ => "",
    };
    format!("{prefix}synthetic street, parked cars, trees, street lamps")
}

/// The world's camera-to-world pose as camera → global (x forward, y left, z up).
pub fn camera_to_global(cam: &Camera) -> Rigid {
    let p = cam.pose();
    // global = M · world, M = [[0,0,1],[−1,0,0],[0,1,0]]: a relabelling (the world's axes are
    // left-handed, the camera's and the global ones right-handed).
    let m = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
    let r_w = [0, 1, 2].map(|i| [0, 1, 2].map(|j| p[i * 4 + j]));
    let t_w = [p[3], p[7], p[11]];
    let r = [0, 1, 2].map(|i| [0, 1, 2].map(|j| (0..3).map(|k| m[i][k] * r_w[k][j]).sum::<f64>()));
    let t = [0, 1, 2].map(|i| (0..3).map(|k| m[i][k] * t_w[k]).sum::<f64>());
    Rigid { r, t }
}

/// CAM_FRONT → ego.
pub fn camera_to_ego(camera_height: f64) -> Rigid {
    Rigid {
        r: [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]],
        t: [CAMERA_FORWARD, 0.0, camera_height],
    }
}

/// LIDAR_TOP → ego.
pub fn lidar_to_ego(camera_height: f64) -> Rigid {
    Rigid {
        r: [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
        t: [CAMERA_FORWARD - lidar::MOUNT_BACK as f64, 0.0, camera_height + lidar::MOUNT_UP as f64],
    }
}

/// The world LiDAR's returns moved into the LiDAR frame, as `.pcd.bin` bytes (x, y, z,
/// intensity, ring; float32 little-endian), and their count.
fn point_cloud(returns: &[lidar::Return], image: &image::RgbImage, cam_to_lidar: &Rigid) -> (Vec<u8>, usize) {
    let mut bytes = Vec::with_capacity(returns.len() * 20);
    let (e0, e1) = (lidar::ELEVATION_MIN_DEG as f64, lidar::ELEVATION_MAX_DEG as f64);
    for r in returns {
        let p = cam_to_lidar.apply([r.camera.x as f64, r.camera.y as f64, r.camera.z as f64]);
        let elevation = p[2].atan2(p[0].hypot(p[1])).to_degrees();
        let ring = ((elevation - e0) / (e1 - e0) * (lidar::BEAMS - 1) as f64).round().clamp(0.0, 31.0);
        let px = image.get_pixel(r.u, r.v).0;
        let luma = 0.299 * px[0] as f64 + 0.587 * px[1] as f64 + 0.114 * px[2] as f64;
        for f in [p[0], p[1], p[2], luma, ring] {
            bytes.extend_from_slice(&(f as f32).to_le_bytes());
        }
    }
    (bytes, returns.len())
}

/// The world's splits in export order: (world split, condition, official split).
fn plan() -> Vec<(Split, Condition, &'static str)> {
    let mut plan: Vec<(Split, Condition, &str)> = vec![(Split::Train, Condition::DayClear, "train")];
    for c in [Condition::Night, Condition::DayRain, Condition::NightRain] {
        plan.push((Split::Gan(c), c, "train"));
    }
    for c in [Condition::DayClear, Condition::Night, Condition::DayRain, Condition::NightRain] {
        plan.push((Split::Val, c, "val"));
    }
    plan
}

/// What every scene of an export shares: the world's seed and camera, the sensors' mounts and
/// the key frame step.
struct Rig {
    seed: u64,
    width: u32,
    height: u32,
    /// The world's image extension.
    ext: &'static str,
    cam_ego: Rigid,
    lidar_ego: Rigid,
    /// Every `every`-th frame is a key frame (2 Hz).
    every: usize,
    /// µs per frame.
    frame_us: f64,
}

impl Rig {
    /// The rig of a world of `seed` rendered with `cfg`.
    fn new(seed: u64, cfg: &SynthConfig) -> Self {
        let h = cfg.camera_height as f64;
        Self {
            seed,
            width: cfg.width,
            height: cfg.height,
            ext: cfg.image_ext(),
            cam_ego: camera_to_ego(h),
            lidar_ego: lidar_to_ego(h),
            every: (cfg.frame_rate / 2.0).round().max(1.0) as usize,
            frame_us: 1e6 / cfg.frame_rate as f64,
        }
    }

    /// The timestamp (µs) of frame `f` of scene `idx`.
    fn timestamp(&self, idx: u64, f: usize) -> i64 {
        BASE_TIMESTAMP + idx as i64 * SCENE_GAP + (f as f64 * self.frame_us).round() as i64
    }
}

/// The frame whose sample a sweep `f` belongs to: the nearest key frame of `keys` (every
/// `every`-th frame from 0); at equal distances, which an even `every` allows, the later one.
fn nearest_key(keys: &[usize], every: usize, f: usize) -> usize {
    keys[((f + every / 2) / every).min(keys.len() - 1)]
}

/// One frame's files to write: (scene index, frame, world image, camera file, lidar file).
type Job = (usize, usize, String, String, String);

/// The devkit's tables as the scenes fill them, the exported scenes, their sequences and the
/// frame files to write.
#[derive(Default)]
struct Records {
    sensors: Vec<Sensor>,
    scenes: Vec<Scene>,
    samples: Vec<SampleRecord>,
    sample_data: Vec<SampleData>,
    ego_poses: Vec<EgoPose>,
    calibs: Vec<CalibratedSensor>,
    logs: Vec<Log>,
    exported: Vec<ExportedScene>,
    /// The sequence of each exported scene.
    sequences: Vec<Sequence>,
    /// Its frames' files to write.
    jobs: Vec<Job>,
}

/// What the frames of one scene share.
struct SceneFrames<'s> {
    /// The scene's index.
    idx: u64,
    seq: &'s Sequence,
    split: Split,
    condition: Condition,
    /// Its key frames.
    keys: Vec<usize>,
    logfile: String,
    /// The tokens of its CAM_FRONT and LIDAR_TOP calibrations.
    calib_cam: String,
    calib_lidar: String,
}

impl Records {
    /// No scene yet; the two sensors.
    fn new(seed: u64) -> Self {
        let sensors = vec![
            Sensor { token: token(seed, K_SENSOR, 0, 0), channel: CAMERA.into(), modality: "camera".into() },
            Sensor { token: token(seed, K_SENSOR, 1, 0), channel: LIDAR.into(), modality: "lidar".into() },
        ];
        Self { sensors, ..Self::default() }
    }

    /// Adds sequence `seq` (of the world's `split`, in `condition`) as the scene `name` of the
    /// `official` split: its log, scene, samples, calibrations and frames.
    fn add_scene(
        &mut self,
        rig: &Rig,
        (split, condition, official): (Split, Condition, &str),
        seq: Sequence,
        name: String,
    ) {
        let seed = rig.seed;
        let idx = self.scenes.len() as u64;
        let n = seq.cameras.len();
        let keys: Vec<usize> = (0..n).step_by(rig.every).collect();
        let (log_token, logfile) = self.add_log(seed, idx);
        let scene_token = token(seed, K_SCENE, idx, 0);
        let sample_tok = |f: usize| token(seed, K_SAMPLE, idx, f as u64);
        self.scenes.push(Scene {
            token: scene_token.clone(),
            log_token,
            nbr_samples: keys.len() as u32,
            first_sample_token: sample_tok(keys[0]),
            last_sample_token: sample_tok(*keys.last().expect("a sequence has frames")),
            name: name.clone(),
            description: description(condition),
        });
        for (j, &f) in keys.iter().enumerate() {
            self.samples.push(SampleRecord {
                token: sample_tok(f),
                timestamp: rig.timestamp(idx, f),
                prev: if j > 0 { sample_tok(keys[j - 1]) } else { String::new() },
                next: keys.get(j + 1).map(|&g| sample_tok(g)).unwrap_or_default(),
                scene_token: scene_token.clone(),
            });
        }
        let (calib_cam, calib_lidar) = self.add_calibrations(rig, idx, &seq.cameras[0]);
        let scene = SceneFrames { idx, seq: &seq, split, condition, keys, logfile, calib_cam, calib_lidar };
        let frames = (0..n).map(|f| self.add_frame(rig, &scene, f)).collect();
        self.exported.push(ExportedScene {
            name,
            split: official.into(),
            world_split: split.name(),
            sequence: seq.name.clone(),
            condition,
            frames,
        });
        self.sequences.push(seq);
    }

    /// Adds the log of scene `idx`: its token and logfile.
    fn add_log(&mut self, seed: u64, idx: u64) -> (String, String) {
        let log_token = token(seed, K_LOG, idx, 0);
        let logfile = format!("n015-2018-07-24-{:02}-{:02}-45+0800", (idx / 60) % 24, idx % 60);
        self.logs.push(Log {
            token: log_token.clone(),
            logfile: logfile.clone(),
            vehicle: "n015".into(),
            date_captured: "2018-07-24".into(),
            location: "singapore-onenorth".into(),
        });
        (log_token, logfile)
    }

    /// Adds the CAM_FRONT (intrinsics of `cam`) and LIDAR_TOP calibrations of scene `idx`:
    /// their tokens.
    fn add_calibrations(&mut self, rig: &Rig, idx: u64, cam: &Camera) -> (String, String) {
        let seed = rig.seed;
        let (calib_cam, calib_lidar) = (token(seed, K_CALIB_CAM, idx, 0), token(seed, K_CALIB_LIDAR, idx, 0));
        let k = cfg_k(cam);
        self.calibs.push(CalibratedSensor {
            token: calib_cam.clone(),
            sensor_token: self.sensors[0].token.clone(),
            translation: rig.cam_ego.t,
            rotation: rig.cam_ego.quaternion(),
            camera_intrinsic: vec![vec![k[0], 0.0, k[2]], vec![0.0, k[1], k[3]], vec![0.0, 0.0, 1.0]],
        });
        self.calibs.push(CalibratedSensor {
            token: calib_lidar.clone(),
            sensor_token: self.sensors[1].token.clone(),
            translation: rig.lidar_ego.t,
            rotation: rig.lidar_ego.quaternion(),
            camera_intrinsic: Vec::new(),
        });
        (calib_cam, calib_lidar)
    }

    /// Adds frame `f` of `scene`: a CAM_FRONT and a LIDAR_TOP sample_data, each with its ego
    /// pose, and the frame's files to write.
    fn add_frame(&mut self, rig: &Rig, scene: &SceneFrames, f: usize) -> ExportedFrame {
        let SceneFrames { idx, seq, split, condition, ref keys, ref logfile, ref calib_cam, ref calib_lidar } =
            *scene;
        let seed = rig.seed;
        let n = seq.cameras.len();
        let key_frame = f.is_multiple_of(rig.every);
        let folder = if key_frame { "samples" } else { "sweeps" };
        let t = rig.timestamp(idx, f);
        let camera_file = format!("{folder}/{CAMERA}/{logfile}__{CAMERA}__{t}.jpg");
        let lidar_file = format!("{folder}/{LIDAR}/{logfile}__{LIDAR}__{t}.pcd.bin");
        let nearest = nearest_key(keys, rig.every, f);
        let ego = camera_to_global(&seq.cameras[f]).compose(&rig.cam_ego.inverse());
        for (sd_kind, ego_kind, calib, file, format, (w, hh)) in [
            (K_SD_CAM, K_EGO_CAM, calib_cam, &camera_file, "jpg", (rig.width, rig.height)),
            (K_SD_LIDAR, K_EGO_LIDAR, calib_lidar, &lidar_file, "pcd", (0, 0)),
        ] {
            let ego_token = token(seed, ego_kind, idx, f as u64);
            self.ego_poses.push(EgoPose {
                token: ego_token.clone(),
                timestamp: t,
                rotation: ego.quaternion(),
                translation: ego.t,
            });
            let sd_tok = |g: usize| token(seed, sd_kind, idx, g as u64);
            self.sample_data.push(SampleData {
                token: sd_tok(f),
                sample_token: token(seed, K_SAMPLE, idx, nearest as u64),
                ego_pose_token: ego_token,
                calibrated_sensor_token: calib.clone(),
                timestamp: t,
                fileformat: format.into(),
                is_key_frame: key_frame,
                height: hh,
                width: w,
                filename: file.clone(),
                prev: if f > 0 { sd_tok(f - 1) } else { String::new() },
                next: if f + 1 < n { sd_tok(f + 1) } else { String::new() },
            });
        }
        let world_image = image_path(split, condition, &seq.name, f, rig.ext);
        let world_lidar = lidar_path(split, condition, &seq.name, f);
        self.jobs.push((
            self.exported.len(),
            f,
            world_image.clone(),
            camera_file.clone(),
            lidar_file.clone(),
        ));
        ExportedFrame {
            world_image,
            world_lidar,
            camera: camera_file,
            lidar: lidar_file,
            key_frame,
            timestamp: t,
            points: 0,
        }
    }

    /// Writes every frame's camera image and LiDAR point cloud into `out`, in parallel, records
    /// each frame's point count and returns their total.
    fn write_frames(&mut self, world_dir: &Path, out: &Path, rig: &Rig) -> anyhow::Result<usize> {
        let cam_to_lidar = rig.lidar_ego.inverse().compose(&rig.cam_ego);
        // The files, in parallel.
        let counts: Vec<anyhow::Result<(usize, usize, usize)>> = self
            .jobs
            .par_iter()
            .map(|(s, f, world_image, camera_file, lidar_file)| {
                let src = world_dir.join(world_image);
                let img = read_rgb(&src)?;
                let dst = out.join(camera_file);
                if rig.ext == "jpg" {
                    let bytes = std::fs::read(&src).with_context(|| format!("reading {}", src.display()))?;
                    write_file(&dst, &bytes)?;
                } else {
                    write_file(&dst, &crate::real::encode_rgb(&img, true, 95)?)?;
                }
                // The world's own LiDAR returns of this frame (in the scene's condition), as the
                // world's LiDAR map was made from them.
                let seq = &self.sequences[*s];
                let returns = lidar::scan(
                    &seq.world,
                    &seq.cameras[*f],
                    &seq.look,
                    self.exported[*s].condition,
                    seq.frame_seed(*f),
                    &seq.rain_lidar,
                );
                let (bytes, n) = point_cloud(&returns, &img, &cam_to_lidar);
                write_file(&out.join(lidar_file), &bytes)?;
                Ok((*s, *f, n))
            })
            .collect();
        let mut points = 0;
        for c in counts {
            let (s, f, n) = c?;
            self.exported[s].frames[f].points = n;
            points += n;
        }
        Ok(points)
    }

    /// Writes the 13 tables into `out/VERSION/`, and the blank map mask the map table names.
    fn write_tables(&self, out: &Path, version: &str, seed: u64) -> anyhow::Result<()> {
        let tables = out.join(version);
        let write_table = |name: &str, value: &dyn erased::Table| -> anyhow::Result<()> {
            write_file(&tables.join(format!("{name}.json")), &value.json())
        };
        let map_file = format!("maps/{}.png", token(seed, K_MAP, 0, 0));
        let map = serde_json::json!([{
            "token": token(seed, K_MAP, 0, 0),
            "log_tokens": self.logs.iter().map(|l| l.token.clone()).collect::<Vec<_>>(),
            "category": "semantic_prior",
            "filename": map_file,
        }]);
        // The devkit's `NuScenes()` asserts that every map's mask file exists, and `MapMask`
        // (nuscenes/utils/map_mask.py of nuscenes-devkit) reads it with Pillow as an 8-bit grey
        // image, 255 drivable and 0 not: a blank semantic prior (nothing drivable).
        let mut mask = std::io::Cursor::new(Vec::new());
        image::GrayImage::new(16, 16).write_to(&mut mask, image::ImageFormat::Png)?;
        write_file(&out.join(&map_file), mask.get_ref())?;
        let empty: Vec<serde_json::Value> = Vec::new();
        write_table("scene", &self.scenes)?;
        write_table("sample", &self.samples)?;
        write_table("sample_data", &self.sample_data)?;
        write_table("ego_pose", &self.ego_poses)?;
        write_table("calibrated_sensor", &self.calibs)?;
        write_table("sensor", &self.sensors)?;
        write_table("log", &self.logs)?;
        write_table("map", &map)?;
        for name in ["attribute", "category", "instance", "sample_annotation", "visibility"] {
            write_table(name, &empty)?;
        }
        Ok(())
    }
}

/// The next unused name of the `official` split's list `names` (`used` of them are taken); an
/// error when `version` has too few.
fn scene_name(names: &[String], used: &mut usize, official: &str, version: &str) -> anyhow::Result<String> {
    let name = names.get(*used).cloned().with_context(|| {
        format!(
            "the world has more {official} scenes than nuScenes {version} has names for ({}); \
             export as v1.0-trainval",
            names.len()
        )
    })?;
    *used += 1;
    Ok(name)
}

/// Writes the world at `world_dir` into `out` as nuScenes `version` (`v1.0-trainval` or
/// `v1.0-mini`; the mini has room for 8 train and 2 val scenes).
pub fn export(world_dir: &Path, out: &Path, version: &str) -> anyhow::Result<Export> {
    let start = std::time::Instant::now();
    let world = read_world(world_dir)?;
    let (train_names, val_names) = match version {
        "v1.0-trainval" | "v1.0-mini" => (
            crate::real::nuscenes::split_scenes(version, "train")?,
            crate::real::nuscenes::split_scenes(version, "val")?,
        ),
        v => bail!("unknown nuScenes version '{v}': use v1.0-trainval or v1.0-mini"),
    };
    let plan = plan();
    claim_empty(out)?;
    let rig = Rig::new(world.seed, &world.config);
    let mut records = Records::new(world.seed);
    let (mut n_train, mut n_val) = (0usize, 0usize);
    for entry in plan {
        let (split, _, official) = entry;
        for seq in world.sequences(split) {
            let name = if official == "train" {
                scene_name(&train_names, &mut n_train, official, version)?
            } else {
                scene_name(&val_names, &mut n_val, official, version)?
            };
            records.add_scene(&rig, entry, seq, name);
        }
    }
    if records.exported.is_empty() {
        bail!("{} holds no train, GAN or val sequences to export", world_dir.display());
    }
    let points = records.write_frames(world_dir, out, &rig)?;
    records.write_tables(out, version, world.seed)?;
    Ok(Export {
        version: version.into(),
        sample_data: records.sample_data.len(),
        scenes: records.exported,
        points,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// `[fx, fy, cx, cy]` of a world camera.
fn cfg_k(cam: &Camera) -> [f64; 4] {
    [cam.fx, cam.fy, cam.cx, cam.cy].map(|v| v as f64)
}

/// Any table as pretty JSON (the devkit's files are indented).
mod erased {
    pub trait Table {
        fn json(&self) -> Vec<u8>;
    }
    impl<T: serde::Serialize> Table for T {
        fn json(&self) -> Vec<u8> {
            serde_json::to_vec_pretty(self).expect("tables serialize")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sweep_belongs_to_the_nearest_key_frame() {
        // 12 frames, a key frame every 5th.
        let keys = [0, 5, 10];
        let owner: Vec<usize> = (0..12).map(|f| nearest_key(&keys, 5, f)).collect();
        assert_eq!(owner, [0, 0, 0, 5, 5, 5, 5, 5, 10, 10, 10, 10]);
        // An even step has ties (frame 2 lies 2 from key 0 and from key 4): the later wins.
        let owner: Vec<usize> = (0..6).map(|f| nearest_key(&[0, 4], 4, f)).collect();
        assert_eq!(owner, [0, 0, 4, 4, 4, 4]);
    }
}
