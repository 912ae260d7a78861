//! The synthetic world (docs/design/data.md §2): a procedural street, ray-cast per pixel, in six
//! conditions from the same geometry, with exact dense depth, a simulated LiDAR, poses, speeds
//! and intrinsics; and the splits and manifests `md4all-data synth` writes.
//!
//! Everything is a pure function of (seed, sequence, frame, pixel): the same seed gives the same
//! bytes whatever the thread count, and an interrupted run resumes by skipping finished files.
pub mod camera;
pub mod lidar;
pub mod math;
pub mod noise;
pub mod render;
pub mod scene;

use crate::manifest::{write_jsonl, Manifest, Sample, Translation};
use crate::Condition;
use camera::Camera;
use math::v3;
use render::{FrameContext, Look};
use scene::World;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A synthetic world's sizes and splits (`data_manifests/synth-*.toml` are the presets).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthConfig {
    /// Image height (px). tiny: 64.
    pub height: u32,
    /// Image width (px). tiny: 192.
    pub width: u32,
    /// Horizontal field of view (degrees); 64.6 is nuScenes' CAM_FRONT.
    pub hfov_deg: f32,
    /// Camera height above the road (m). 1.5.
    pub camera_height: f32,
    /// Frames per second. 10 (nuScenes' keyframes are 2 Hz, its sweeps 12 Hz).
    pub frame_rate: f32,
    /// Easy (day-clear) training sequences and frames per sequence.
    pub train_sequences: u32,
    pub train_frames: u32,
    /// Unpaired adverse sequences per condition (other seeds), and their frames.
    pub gan_sequences: u32,
    pub gan_frames: u32,
    /// Validation and test sequences, rendered in every condition.
    pub val_sequences: u32,
    pub val_frames: u32,
    pub test_sequences: u32,
    pub test_frames: u32,
    /// Render the oracle translations (the train frames in every adverse condition).
    pub oracle: bool,
    /// Write the camera images as JPEG (quality 92) instead of PNG. Default false.
    #[serde(default)]
    pub jpeg: bool,
    /// Camera samples per pixel along each axis (s×s, box-filtered), as a real sensor
    /// integrates over its pixel area. 1 = one ray per pixel, which aliases the procedural
    /// textures at small sizes: the photometric loss of self-supervised depth then has basins
    /// about one pixel wide (a pose descended from zero with the true depth stalls). Depth and
    /// LiDAR ground truth are always taken at the pixel centres. tiny and small: 2.
    #[serde(default = "one")]
    pub supersample: u32,
    /// How often the rain LiDAR is wrong on the wet road (the artifacts supervised models learn).
    /// Default: 25 % of road returns false far, 20 % dropped.
    #[serde(default)]
    pub rain_lidar: lidar::RainLidar,
}

fn one() -> u32 {
    1
}

pub const PRESETS: [(&str, &str); 4] = [
    ("tiny", include_str!("../../../../data_manifests/synth-tiny.toml")),
    ("demo", include_str!("../../../../data_manifests/synth-demo.toml")),
    ("small", include_str!("../../../../data_manifests/synth-small.toml")),
    ("bench", include_str!("../../../../data_manifests/synth-bench.toml")),
];

#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("unknown synthetic preset '{0}': use tiny, demo, small or bench")]
    UnknownPreset(String),
    #[error("{path}: {cause}")]
    Config { path: PathBuf, cause: String },
    #[error("{path} already holds a synthetic world of another config or seed; choose another --out (nothing was overwritten)")]
    Mismatch { path: PathBuf },
    #[error(
        "{path} is not empty and holds no synthetic world (no world.toml); choose an empty or new --out"
    )]
    NotEmpty { path: PathBuf },
    #[error("{path} holds a world rendered from another version of the '{preset}' preset (its world.toml differs from data_manifests/synth-{preset}.toml); delete the folder to render it again")]
    StalePreset { path: PathBuf, preset: String },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Manifest(#[from] crate::manifest::ManifestError),
    #[error("encoding {path}: {source}")]
    Image { path: PathBuf, source: image::ImageError },
}

impl SynthConfig {
    pub fn preset(name: &str) -> Result<Self, SynthError> {
        let (_, text) =
            PRESETS.iter().find(|(n, _)| *n == name).ok_or_else(|| SynthError::UnknownPreset(name.into()))?;
        toml::from_str(text).map_err(|e| SynthError::Config {
            path: format!("data_manifests/synth-{name}.toml").into(),
            cause: e.to_string(),
        })
    }

    /// `[fx, fy, cx, cy]`: square pixels, principal point at the centre.
    pub fn intrinsics(&self) -> [f32; 4] {
        let fx = self.width as f32 / 2.0 / (self.hfov_deg.to_radians() / 2.0).tan();
        [fx, fx, self.width as f32 / 2.0, self.height as f32 / 2.0]
    }
}

/// The right lane's centre, where the ego car drives (m right of the centre line).
pub const LANE_OFFSET: f32 = 1.625;

/// One sequence: its world and the camera of every frame.
pub struct Sequence {
    pub name: String,
    pub seed: u64,
    pub world: World,
    pub look: Look,
    pub cameras: Vec<Camera>,
    /// Commanded speed at each frame (m/s).
    pub speeds: Vec<f32>,
    pub frame_rate: f32,
    /// Camera samples per pixel along each axis (see [`SynthConfig::supersample`]).
    pub supersample: u32,
    /// The rain LiDAR's wet-road corruption (see [`SynthConfig::rain_lidar`]).
    pub rain_lidar: lidar::RainLidar,
}

impl Sequence {
    /// Drives `frames` frames along the right lane at 4–12 m/s, `frame_rate` Hz.
    pub fn new(name: &str, seed: u64, frames: u32, cfg: &SynthConfig) -> Self {
        let dt = 1.0 / cfg.frame_rate;
        let v0 = noise::uniform(seed, 60, 0, 0, 4.5, 11.5);
        let phase = noise::uniform(seed, 61, 0, 0, 0.0, std::f32::consts::TAU);
        let speeds: Vec<f32> = (0..frames)
            .map(|i| {
                (v0 * (1.0 + 0.1 * (std::f32::consts::TAU * i as f32 / 60.0 + phase).sin())).clamp(4.0, 12.0)
            })
            .collect();
        let travel: f32 = speeds.iter().map(|v| v * dt).sum();
        let world = World::generate(seed, -30.0, travel + scene::MAX_DIST + 30.0);
        let road = world.road;
        // Arc length of the lane line X = c(Z) + offset, tabulated in 2 cm steps, inverted by
        // interpolation: frame i sits at arc length Σ v·dt.
        let step = 0.02f64;
        let n = ((travel as f64 + 10.0) / step).ceil() as usize + 2;
        let mut arc = Vec::with_capacity(n);
        let mut s = 0.0f64;
        arc.push(0.0);
        for k in 1..n {
            let (za, zb) = ((k - 1) as f64 * step, k as f64 * step);
            let ga = (1.0 + (road.slope(za as f32) as f64).powi(2)).sqrt();
            let gb = (1.0 + (road.slope(zb as f32) as f64).powi(2)).sqrt();
            s += 0.5 * (ga + gb) * step;
            arc.push(s);
        }
        let z_at = |target: f64| -> f32 {
            let k = arc.partition_point(|&a| a < target).clamp(1, arc.len() - 1);
            let f = (target - arc[k - 1]) / (arc[k] - arc[k - 1]);
            ((k - 1) as f64 * step + f * step) as f32
        };
        let k = cfg.intrinsics();
        let mut cameras = Vec::with_capacity(frames as usize);
        let mut s = 0.0f64;
        for i in 0..speeds.len() {
            if i > 0 {
                s += (speeds[i - 1] * dt) as f64;
            }
            let z = z_at(s);
            let pos = v3(road.center_x(z) + LANE_OFFSET, cfg.camera_height, z);
            cameras.push(Camera::level(pos, road.heading(z), k, cfg.width, cfg.height));
        }
        Self {
            name: name.into(),
            seed,
            world,
            look: Look::of_sequence(seed),
            cameras,
            speeds,
            frame_rate: cfg.frame_rate,
            supersample: cfg.supersample.max(1),
            rain_lidar: cfg.rain_lidar,
        }
    }

    pub fn frame_seed(&self, frame: usize) -> u64 {
        noise::hash(self.seed, frame as u64, 0xF7, 0)
    }
}

/// A rendered frame.
pub struct Frame {
    pub images: BTreeMap<Condition, image::RgbImage>,
    /// Dense z-depth (m), 0 for sky.
    pub dense_depth: Vec<f32>,
    /// Sparse LiDAR depth per condition.
    pub lidar: BTreeMap<Condition, Vec<f32>>,
}

/// Renders frame `i` of `seq` in `conditions`, with the LiDAR of `lidar_conditions`.
pub fn render_frame(
    seq: &Sequence,
    i: usize,
    conditions: &[Condition],
    lidar_conditions: &[Condition],
) -> Frame {
    let cam = &seq.cameras[i];
    let ss = seq.supersample.max(1);
    let hi = cam.supersampled(ss);
    let primary = render::gbuffer(&seq.world, &hi);
    let reflected =
        conditions.iter().any(|c| c.is_rain()).then(|| render::reflections(&seq.world, &hi, &primary));
    let ctx = FrameContext {
        world: &seq.world,
        cam: &hi,
        look: seq.look,
        frame_seed: seq.frame_seed(i),
        primary: &primary,
        reflected: reflected.as_deref(),
    };
    let day = render::day_clear(&ctx);
    let images = conditions
        .iter()
        .map(|&c| {
            let lin = render::box_downsample(&render::shade(&ctx, c, &day), hi.width, hi.height, ss);
            (c, render::quantize(&lin, cam.width, cam.height))
        })
        .collect();
    let lidar = lidar_conditions
        .iter()
        .map(|&c| {
            let returns = lidar::scan(&seq.world, cam, &seq.look, c, ctx.frame_seed, &seq.rain_lidar);
            (c, lidar::depth_map(&returns, cam.width, cam.height))
        })
        .collect();
    let dense_depth = if ss == 1 {
        primary.iter().map(|s| s.z).collect()
    } else {
        render::gbuffer(&seq.world, cam).iter().map(|s| s.z).collect()
    };
    Frame { images, dense_depth, lidar }
}

/// Which split a sequence belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    Train,
    Gan(Condition),
    Val,
    Test,
}

impl Split {
    pub fn name(self) -> String {
        match self {
            Split::Train => "train".into(),
            Split::Gan(c) => format!("gan-{c}"),
            Split::Val => "val".into(),
            Split::Test => "test".into(),
        }
    }
    /// The conditions rendered for this split's manifest.
    pub fn conditions(self) -> Vec<Condition> {
        match self {
            Split::Train => vec![Condition::DayClear],
            Split::Gan(c) => vec![c],
            Split::Val | Split::Test => Condition::ALL.to_vec(),
        }
    }
    pub(crate) fn seed(self, base: u64, sequence: u32) -> u64 {
        let tag = match self {
            Split::Train => 1,
            Split::Gan(c) => 10 + c as u64,
            Split::Val => 2,
            Split::Test => 3,
        };
        noise::hash(base, tag, sequence as u64, 0x5E0)
    }
}

fn frame_file(frame: usize) -> String {
    format!("{frame:06}.png")
}

impl SynthConfig {
    /// An empty `height`×`width` world (the presets' camera: 64.6° hfov, 1.5 m high; 10 Hz;
    /// supersampling 2; no split, no oracle, PNG): the base of the small worlds of tests and
    /// fixtures, which set the splits they need (`SynthConfig { train_frames: 8, ..sized(64, 128) }`).
    pub fn sized(height: u32, width: u32) -> Self {
        Self {
            height,
            width,
            hfov_deg: 64.6,
            camera_height: 1.5,
            frame_rate: 10.0,
            train_sequences: 0,
            train_frames: 0,
            gan_sequences: 0,
            gan_frames: 0,
            val_sequences: 0,
            val_frames: 0,
            test_sequences: 0,
            test_frames: 0,
            oracle: false,
            jpeg: false,
            supersample: 2,
            rain_lidar: lidar::RainLidar::default(),
        }
    }

    /// The camera images' file extension.
    pub fn image_ext(&self) -> &'static str {
        if self.jpeg {
            "jpg"
        } else {
            "png"
        }
    }
}

/// Relative paths of one frame's files.
pub(crate) fn image_path(split: Split, condition: Condition, seq: &str, frame: usize, ext: &str) -> String {
    let file = format!("{frame:06}.{ext}");
    match split {
        Split::Train | Split::Gan(_) => format!("images/{}/{seq}/{file}", split.name()),
        _ => format!("images/{}/{condition}/{seq}/{file}", split.name()),
    }
}
pub(crate) fn lidar_path(split: Split, condition: Condition, seq: &str, frame: usize) -> String {
    match split {
        // The train split's adverse LiDAR (of its oracle twins) sits beside the day-clear one.
        Split::Train if condition != Condition::DayClear => {
            format!("lidar/train/{condition}/{seq}/{}", frame_file(frame))
        }
        Split::Train | Split::Gan(_) => format!("lidar/{}/{seq}/{}", split.name(), frame_file(frame)),
        _ => format!("lidar/{}/{condition}/{seq}/{}", split.name(), frame_file(frame)),
    }
}
pub(crate) fn dense_path(split: Split, seq: &str, frame: usize) -> String {
    format!("depth/{}/{seq}/{}", split.name(), frame_file(frame))
}
/// An oracle translation keeps its original's relative path under `oracle/<condition>/`.
pub fn oracle_path(condition: Condition, original: &str) -> String {
    format!("{condition}/{original}")
}

/// The manifest lines of one sequence (frames with both neighbours for train, all otherwise).
fn samples(split: Split, seq: &Sequence, oracle: bool, ext: &str) -> Vec<Sample> {
    let n = seq.cameras.len();
    let dt = 1.0 / seq.frame_rate as f64;
    let mut out = Vec::new();
    let frames: Vec<usize> =
        if split == Split::Train { (1..n.saturating_sub(1)).collect() } else { (0..n).collect() };
    for condition in split.conditions() {
        for &i in &frames {
            let cam = &seq.cameras[i];
            let dist = |j: usize| (seq.cameras[j].pos - cam.pos).len() as f64;
            let image = image_path(split, condition, &seq.name, i, ext);
            let mut translations = BTreeMap::new();
            if split == Split::Train && oracle {
                for c in Condition::ADVERSE {
                    translations.insert(c, format!("oracle/{}", oracle_path(c, &image)));
                }
            }
            let id = match split {
                Split::Train | Split::Gan(_) => format!("{}/{}/{i:06}", split.name(), seq.name),
                _ => format!("{}/{condition}/{}/{i:06}", split.name(), seq.name),
            };
            out.push(Sample {
                id,
                sequence: format!("{}/{}", split.name(), seq.name),
                frame: i as u32,
                timestamp: i as f64 * dt,
                condition,
                prev: (i > 0).then(|| image_path(split, condition, &seq.name, i - 1, ext)),
                next: (i + 1 < n).then(|| image_path(split, condition, &seq.name, i + 1, ext)),
                image,
                width: cam.width,
                height: cam.height,
                intrinsics: [cam.fx, cam.fy, cam.cx, cam.cy].map(|v| v as f64),
                translation_prev: (i > 0).then(|| dist(i - 1)),
                translation_next: (i + 1 < n).then(|| dist(i + 1)),
                speed: Some(seq.speeds[i] as f64),
                pose: Some(cam.pose()),
                depth: Some(lidar_path(split, condition, &seq.name, i)),
                dense_depth: Some(dense_path(split, &seq.name, i)),
                translations,
            });
        }
    }
    out
}

/// `train-all.jsonl`: the train split in every condition, as a real dataset recorded in all
/// weathers would give it — the day-clear rows of `train.jsonl` (with their oracle translations),
/// then each oracle twin as a sample of its own condition, with its neighbours' twins and that
/// condition's LiDAR (corrupted in rain, fog and snow), and no translations.
fn all_conditions(day: &[Sample]) -> Vec<Sample> {
    let mut out = day.to_vec();
    for c in Condition::ADVERSE {
        for s in day {
            let seq = s.sequence.trim_start_matches("train/");
            let twin = |p: &Option<String>| p.as_ref().map(|p| format!("oracle/{}", oracle_path(c, p)));
            out.push(Sample {
                id: format!("train/{c}/{seq}/{:06}", s.frame),
                condition: c,
                image: format!("oracle/{}", oracle_path(c, &s.image)),
                prev: twin(&s.prev),
                next: twin(&s.next),
                depth: Some(lidar_path(Split::Train, c, seq, s.frame as usize)),
                translations: BTreeMap::new(),
                ..s.clone()
            });
        }
    }
    out
}

/// What one split took.
#[derive(Debug, Clone, Serialize)]
pub struct SplitReport {
    pub split: String,
    pub frames: usize,
    /// Frames rendered now (the rest existed already).
    pub rendered: usize,
    pub images: usize,
    pub seconds: f64,
    pub frames_per_second: f64,
}

/// A resolved synthetic world: its config and seed, as `world.toml` records them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldFile {
    pub seed: u64,
    pub config: SynthConfig,
}

/// Encodes raw pixels as PNG (fast compression) or JPEG (quality 92) and writes them atomically.
pub(crate) fn write_encoded(
    path: &Path,
    raw: &[u8],
    w: u32,
    h: u32,
    color: image::ExtendedColorType,
    jpeg: bool,
) -> Result<(), SynthError> {
    use image::codecs::{jpeg::JpegEncoder, png};
    use image::ImageEncoder;
    let mut bytes = Vec::new();
    let encoded = if jpeg {
        JpegEncoder::new_with_quality(&mut bytes, 92).write_image(raw, w, h, color)
    } else {
        png::PngEncoder::new_with_quality(&mut bytes, png::CompressionType::Fast, png::FilterType::Sub)
            .write_image(raw, w, h, color)
    };
    encoded.map_err(|source| SynthError::Image { path: path.into(), source })?;
    write_file(path, &bytes)
}

fn write_image(root: &Path, rel: &str, img: &image::RgbImage, jpeg: bool) -> Result<(), SynthError> {
    write_encoded(
        &root.join(rel),
        img.as_raw(),
        img.width(),
        img.height(),
        image::ExtendedColorType::Rgb8,
        jpeg,
    )
}

/// A 16-bit depth PNG (the KITTI convention of [`crate::depth_png`]).
fn write_depth(root: &Path, rel: &str, w: u32, h: u32, depth: &[f32]) -> Result<(), SynthError> {
    let path = root.join(rel);
    let bytes = crate::depth_png::png_bytes(w, h, depth)
        .map_err(|source| SynthError::Image { path: path.clone(), source })?;
    write_file(&path, &bytes)
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), SynthError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|source| SynthError::Io { path: dir.into(), source })?;
    }
    md4all_runtime::fsutil::write_atomic(path, bytes)
        .map_err(|source| SynthError::Io { path: path.into(), source })
}

/// Checks `out` is empty, new, or a world of the same config and seed (then resumes it).
fn claim(out: &Path, world: &WorldFile) -> Result<(), SynthError> {
    let wf = out.join("world.toml");
    if wf.exists() {
        let text =
            std::fs::read_to_string(&wf).map_err(|source| SynthError::Io { path: wf.clone(), source })?;
        let found: WorldFile = toml::from_str(&text)
            .map_err(|e| SynthError::Config { path: wf.clone(), cause: e.to_string() })?;
        return if &found == world { Ok(()) } else { Err(SynthError::Mismatch { path: out.into() }) };
    }
    if out.exists()
        && std::fs::read_dir(out)
            .map_err(|source| SynthError::Io { path: out.into(), source })?
            .next()
            .is_some()
    {
        return Err(SynthError::NotEmpty { path: out.into() });
    }
    std::fs::create_dir_all(out).map_err(|source| SynthError::Io { path: out.into(), source })?;
    let text = toml::to_string(world).expect("a world file serializes");
    write_file(&wf, text.as_bytes())
}

/// Refuses a rain LiDAR whose false-far and dropout shares are not shares of the road's returns.
fn check_rain_lidar(out: &Path, cfg: &SynthConfig) -> Result<(), SynthError> {
    let wet = cfg.rain_lidar;
    if !(wet.false_far >= 0.0 && wet.dropout >= 0.0 && wet.false_far + wet.dropout <= 1.0) {
        return Err(SynthError::Config {
            path: out.join("world.toml"),
            cause: format!(
                "rain_lidar: false_far ({}) and dropout ({}) are shares of the road's returns: each \
                 at least 0, together at most 1",
                wet.false_far, wet.dropout
            ),
        });
    }
    Ok(())
}

/// The splits in the order `generate` renders them, with their sequence and frame counts.
fn split_plan(cfg: &SynthConfig) -> Vec<(Split, u32, u32)> {
    let mut splits: Vec<(Split, u32, u32)> = vec![(Split::Train, cfg.train_sequences, cfg.train_frames)];
    for c in Condition::ADVERSE {
        splits.push((Split::Gan(c), cfg.gan_sequences, cfg.gan_frames));
    }
    splits.push((Split::Val, cfg.val_sequences, cfg.val_frames));
    splits.push((Split::Test, cfg.test_sequences, cfg.test_frames));
    splits
}

/// The oracle twin of a train frame's image in condition `c`: its path under `oracle/`.
fn oracle_image(split: Split, c: Condition, seq: &str, frame: usize, ext: &str) -> String {
    format!("oracle/{}", oracle_path(c, &image_path(split, Condition::DayClear, seq, frame, ext)))
}

/// One split as `generate` renders it: its sequences, the conditions of its manifest and those
/// it renders (the oracle twins' too, for train with the oracle).
struct SplitRender {
    split: Split,
    sequences: Vec<Sequence>,
    conditions: Vec<Condition>,
    render_conditions: Vec<Condition>,
    /// The train split of a world with the oracle.
    oracle: bool,
}

impl SplitRender {
    /// The sequences and conditions of `split` of `world`.
    fn new(world: &WorldFile, split: Split) -> Self {
        let sequences = world.sequences(split);
        let conditions = split.conditions();
        let oracle = split == Split::Train && world.config.oracle;
        let mut render_conditions = conditions.clone();
        if oracle {
            render_conditions.extend(Condition::ADVERSE);
        }
        Self { split, sequences, conditions, render_conditions, oracle }
    }

    /// The conditions the LiDAR is cast in.
    fn lidar_conditions(&self) -> &[Condition] {
        // The oracle twins get their own condition's LiDAR too (rain's false returns, fog's
        // clutter): the supervised benchmark trains on it (`train-all.jsonl`).
        if self.oracle {
            &self.render_conditions
        } else {
            &self.conditions
        }
    }

    /// The files frame `f` of `seq` leaves: its images, LiDAR maps, dense depth and oracle twins.
    fn frame_files(&self, seq: &Sequence, f: usize, ext: &str) -> Vec<String> {
        let split = self.split;
        let mut files: Vec<String> = Vec::new();
        for &c in &self.conditions {
            files.push(image_path(split, c, &seq.name, f, ext));
        }
        for &c in self.lidar_conditions() {
            files.push(lidar_path(split, c, &seq.name, f));
        }
        files.push(dense_path(split, &seq.name, f));
        if self.oracle {
            for c in Condition::ADVERSE {
                files.push(oracle_image(split, c, &seq.name, f, ext));
            }
        }
        files
    }

    /// Renders frame `f` of sequence `s` and writes its files, unless they all exist already:
    /// whether it was rendered, and the number of images it holds.
    fn write_frame(
        &self,
        out: &Path,
        cfg: &SynthConfig,
        (s, f): (usize, usize),
        on_frame: &(dyn Fn() + Sync),
    ) -> Result<(bool, usize), SynthError> {
        let (split, ext) = (self.split, cfg.image_ext());
        let seq = &self.sequences[s];
        let n_images = self.render_conditions.len();
        if self.frame_files(seq, f, ext).iter().all(|p| out.join(p).exists()) {
            on_frame();
            return Ok((false, n_images));
        }
        let frame = render_frame(seq, f, &self.render_conditions, self.lidar_conditions());
        for (c, img) in &frame.images {
            let rel = if self.conditions.contains(c) {
                image_path(split, *c, &seq.name, f, ext)
            } else {
                oracle_image(split, *c, &seq.name, f, ext)
            };
            write_image(out, &rel, img, cfg.jpeg)?;
        }
        for (c, d) in &frame.lidar {
            write_depth(out, &lidar_path(split, *c, &seq.name, f), cfg.width, cfg.height, d)?;
        }
        write_depth(out, &dense_path(split, &seq.name, f), cfg.width, cfg.height, &frame.dense_depth)?;
        on_frame();
        Ok((true, n_images))
    }

    /// Writes the split's manifest (and, with the oracle, `train-all.jsonl`) and adds the oracle
    /// twins' translation records to `oracle_records`.
    fn write_manifests(
        &self,
        out: &Path,
        cfg: &SynthConfig,
        oracle_records: &mut Vec<Translation>,
    ) -> Result<(), SynthError> {
        let split = self.split;
        let manifest_samples: Vec<Sample> =
            self.sequences.iter().flat_map(|s| samples(split, s, cfg.oracle, cfg.image_ext())).collect();
        if self.oracle {
            for s in &manifest_samples {
                for c in Condition::ADVERSE {
                    oracle_records.push(Translation {
                        id: s.id.clone(),
                        condition: c,
                        image: oracle_path(c, &s.image),
                    });
                }
            }
        }
        if self.oracle {
            Manifest { root: out.into(), samples: all_conditions(&manifest_samples) }
                .write(&out.join("train-all.jsonl"))?;
        }
        Manifest { root: out.into(), samples: manifest_samples }
            .write(&out.join(format!("{}.jsonl", split.name())))?;
        Ok(())
    }
}

/// Renders the `n_frames` frames of every sequence of `split` into `out` (skipping finished
/// ones) and writes its manifests.
fn render_split(
    out: &Path,
    world: &WorldFile,
    split: Split,
    n_frames: u32,
    on_frame: &(dyn Fn() + Sync),
    oracle_records: &mut Vec<Translation>,
) -> Result<SplitReport, SynthError> {
    use rayon::prelude::*;
    let cfg = &world.config;
    let start = std::time::Instant::now();
    let job = SplitRender::new(world, split);
    let jobs: Vec<(usize, usize)> =
        (0..job.sequences.len()).flat_map(|s| (0..n_frames as usize).map(move |f| (s, f))).collect();
    let rendered: Vec<Result<(bool, usize), SynthError>> =
        jobs.par_iter().map(|&sf| job.write_frame(out, cfg, sf, on_frame)).collect();
    let mut n_rendered = 0;
    let mut n_images = 0;
    for r in rendered {
        let (fresh, images) = r?;
        n_rendered += fresh as usize;
        n_images += images;
    }
    job.write_manifests(out, cfg, oracle_records)?;
    let seconds = start.elapsed().as_secs_f64();
    Ok(SplitReport {
        split: split.name(),
        frames: jobs.len(),
        rendered: n_rendered,
        images: n_images,
        seconds,
        frames_per_second: n_rendered as f64 / seconds.max(1e-9),
    })
}

/// Renders the whole world into `out`, split by split; `on_frame` is called after every frame
/// (for a progress bar). Finished files are kept and skipped, so a killed run resumes.
pub fn generate(
    out: &Path,
    cfg: &SynthConfig,
    seed: u64,
    on_frame: &(dyn Fn() + Sync),
) -> Result<Vec<SplitReport>, SynthError> {
    check_rain_lidar(out, cfg)?;
    let world = WorldFile { seed, config: cfg.clone() };
    claim(out, &world)?;
    let mut reports = Vec::new();
    let mut oracle_records = Vec::new();
    for (split, n_seq, n_frames) in split_plan(cfg) {
        if n_seq == 0 || n_frames == 0 {
            continue;
        }
        reports.push(render_split(out, &world, split, n_frames, on_frame, &mut oracle_records)?);
    }
    if !oracle_records.is_empty() {
        write_jsonl(&out.join("oracle/translations.jsonl"), &oracle_records)?;
    }
    Ok(reports)
}

impl WorldFile {
    /// Reads `DIR/world.toml`, the record `generate` leaves of a world's config and seed.
    pub fn read(dir: &Path) -> Result<Self, SynthError> {
        let path = dir.join("world.toml");
        let text =
            std::fs::read_to_string(&path).map_err(|source| SynthError::Io { path: path.clone(), source })?;
        toml::from_str(&text).map_err(|e| SynthError::Config { path, cause: e.to_string() })
    }

    /// The sequences (worlds, cameras, speeds) of `split`, exactly as `generate` rendered them.
    pub fn sequences(&self, split: Split) -> Vec<Sequence> {
        let cfg = &self.config;
        let (n_seq, n_frames) = match split {
            Split::Train => (cfg.train_sequences, cfg.train_frames),
            Split::Gan(_) => (cfg.gan_sequences, cfg.gan_frames),
            Split::Val => (cfg.val_sequences, cfg.val_frames),
            Split::Test => (cfg.test_sequences, cfg.test_frames),
        };
        if n_frames == 0 {
            return Vec::new();
        }
        use rayon::prelude::*;
        (0..n_seq)
            .into_par_iter()
            .map(|j| Sequence::new(&format!("s{j:03}"), split.seed(self.seed, j), n_frames, cfg))
            .collect()
    }
}

/// Total frames `generate` renders for `cfg` (for a progress bar).
pub fn frame_count(cfg: &SynthConfig) -> u64 {
    let adverse = Condition::ADVERSE.len() as u64;
    (cfg.train_sequences * cfg.train_frames) as u64
        + adverse * (cfg.gan_sequences * cfg.gan_frames) as u64
        + (cfg.val_sequences * cfg.val_frames) as u64
        + (cfg.test_sequences * cfg.test_frames) as u64
}

/// A contact sheet of frame `frame` of a sequence of seed `seed`: the six conditions, then the
/// dense depth and the LiDAR of day-clear, day-rain and fog.
pub fn contact_sheet(cfg: &SynthConfig, seed: u64, frame: usize) -> image::RgbImage {
    use md4all_runtime::images::{colorize_depth, grid};
    let seq = Sequence::new("preview", noise::hash(seed, 0x9E, 0, 0), frame as u32 + 1, cfg);
    let lidar_c = [Condition::DayClear, Condition::DayRain, Condition::Fog];
    let f = render_frame(&seq, frame, &Condition::ALL, &lidar_c);
    let (w, h) = (cfg.width, cfg.height);
    let dilate = (h / 96).max(1);
    let mut cells: Vec<image::RgbImage> = Condition::ALL.iter().map(|c| f.images[c].clone()).collect();
    cells.push(colorize_depth(&f.dense_depth, w, h, 0));
    for c in lidar_c {
        cells.push(colorize_depth(&f.lidar[&c], w, h, dilate));
    }
    let rows: Vec<Vec<image::RgbImage>> = cells.chunks(2).map(|c| c.to_vec()).collect();
    grid(&rows, 4)
}

#[cfg(test)]
mod tests;

/// The default data of every command: the synthetic world of `preset` in
/// `data/synth-<preset>`, rendered (resumably, with a progress bar) on first use.
pub fn default_world(preset: &str) -> Result<PathBuf, SynthError> {
    let dir = PathBuf::from(format!("data/synth-{preset}"));
    let cfg = SynthConfig::preset(preset)?;
    if dir.join("test.jsonl").exists() {
        let found = WorldFile::read(&dir)?;
        if found != (WorldFile { seed: 0, config: cfg.clone() }) {
            return Err(SynthError::StalePreset { path: dir, preset: preset.into() });
        }
    } else {
        tracing::info!("rendering the synthetic world ({preset}) into {}", dir.display());
        let bar = md4all_runtime::logging::progress(frame_count(&cfg), "synth");
        generate(&dir, &cfg, 0, &|| bar.inc(1))?;
        bar.finish_and_clear();
    }
    Ok(dir)
}
