//! Oxford RobotCar (docs/design/data.md §5.2): one traversal's `stereo/left` images, VO and
//! LMS-front scans → a manifest of triplets, following the RobotCar SDK's conventions.
//!
//! Layout (as downloaded, with the SDK's `models/` and `extrinsics/`):
//! `TRAVERSAL/stereo/left/T.png` (8-bit Bayer GBRG, T in µs), `TRAVERSAL/stereo.timestamps`,
//! `TRAVERSAL/vo/vo.csv`, `TRAVERSAL/lms_front/T.bin` (float64 x, y, reflectance in the laser
//! frame), `TRAVERSAL/lms_front.timestamps`, `models/stereo_wide_left.txt` (fx fy cx cy, then
//! the 4×4 G_camera_image) and `models/stereo_wide_left_distortion_lut.bin` (float64: the
//! source x of every output pixel, then the source y), `extrinsics/stereo.txt` and
//! `extrinsics/lms_front.txt` (x y z roll pitch yaw).
//!
//! - Images: bilinear demosaicing of the GBRG mosaic (the SDK's `colour_demosaicing` bilinear
//!   kernels, reflected borders; values rounded, where the SDK truncates), the camera model's
//!   undistortion LUT (bilinear, 0 outside, as `map_coordinates(order=1)`), the bottom 20 %
//!   cut (1280×960 → the top 1280×768, dropping the bonnet), resized (Lanczos-3) to the
//!   training size, 320×544 by default; intrinsics by `scale_intrinsics`: md4all's rule scales
//!   fy and cy by 320/960 (the uncropped height), `--intrinsics-scaling pixel-centre` by the
//!   crop's 320/768 (docs/parity.md).
//! - Triplets: each image with the one before and after it in `stereo.timestamps` (or only the
//!   keyframes a WSGD-style split file names).
//! - Ego motion: VO poses accumulated along `vo.csv` (each row the source frame's pose in the
//!   destination frame) and interpolated (linear translation, slerp rotation) at any time.
//! - Ground truth: every LMS-front scan within ±4 s of the keyframe, through the VO poses into
//!   the keyframe's camera (stored as float32, as md4all's `precompute_depth_gt.py` does), then
//!   projected by the camera model at the native 1280×960 and rasterized as md4all does (the
//!   SDK's bounds, rounded pixels, the nearest point wins; `crate::real::Rasterizer`) and cut to
//!   the same top 1280×768 as the images: md4all evaluates there. `--gt-size images` projects
//!   at the images' size instead.
//! - Filters: triplets with a translation below 1e-3 m to either neighbour (static), with a
//!   keyframe mean ≥ 0.9 or a neighbour mean differing from it by more than 0.05 (md4all).
use crate::augment::{scale_intrinsics, Crop, IntrinsicsScaling};
use crate::manifest::{Manifest, Sample};
use crate::real::{project, write_resized, GroundTruthSize, Rasterizer, Rigid};
use crate::Condition;
use anyhow::{bail, Context};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The camera model of `stereo/left`.
pub const CAMERA_MODEL: &str = "stereo_wide_left";
/// LMS scans within this many µs of a keyframe make its ground truth.
pub const SCAN_WINDOW_US: i64 = 4_000_000;
/// Static triplets: a translation below this (m) to either neighbour.
pub const STATIC_TRANSLATION: f64 = 1e-3;
/// Overexposed keyframes: a mean intensity (0–1) at or above this.
pub const MAX_MEAN: f64 = 0.9;
/// Flickering triplets: a neighbour's mean differing from the keyframe's by more than this.
pub const MAX_MEAN_DIFFERENCE: f64 = 0.05;
/// The two md4all traversals and their conditions.
pub const KNOWN_TRAVERSALS: [(&str, Condition); 2] =
    [("2014-12-09-13-21-02", Condition::DayClear), ("2014-12-16-18-44-24", Condition::Night)];

/// The SDK's `euler_to_so3`: R = Rz(yaw)·Ry(pitch)·Rx(roll).
pub fn euler_to_so3([r, p, y]: [f64; 3]) -> [[f64; 3]; 3] {
    let (sr, cr) = r.sin_cos();
    let (sp, cp) = p.sin_cos();
    let (sy, cy) = y.sin_cos();
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

/// The SDK's `so3_to_euler` (the solution with cos(pitch) ≥ 0): `[roll, pitch, yaw]`.
pub fn so3_to_euler(m: &[[f64; 3]; 3]) -> [f64; 3] {
    let roll = m[2][1].atan2(m[2][2]);
    let yaw = m[1][0].atan2(m[0][0]);
    let pitch = (-m[2][0]).atan2((m[0][0] * m[0][0] + m[1][0] * m[1][0]).sqrt());
    [roll, pitch, yaw]
}

/// The SDK's `build_se3_transform([x, y, z, roll, pitch, yaw])`.
pub fn se3(xyzrpy: [f64; 6]) -> Rigid {
    Rigid { r: euler_to_so3([xyzrpy[3], xyzrpy[4], xyzrpy[5]]), t: [xyzrpy[0], xyzrpy[1], xyzrpy[2]] }
}

/// `[x, y, z, roll, pitch, yaw]` of a transform.
pub fn xyzrpy(t: &Rigid) -> [f64; 6] {
    let [r, p, y] = so3_to_euler(&t.r);
    [t.t[0], t.t[1], t.t[2], r, p, y]
}

/// Bilinear demosaicing of an 8-bit GBRG mosaic (row 0: G B G B …, row 1: R G R G …) into
/// linear RGB floats (0–255): `colour_demosaicing`'s bilinear kernels, reflected borders.
pub fn demosaic_gbrg(raw: &[u8], width: u32, height: u32) -> Vec<[f32; 3]> {
    let (w, h) = (width as i64, height as i64);
    // Channel sampled at (x, y): 0 R, 1 G, 2 B.
    let channel = |x: i64, y: i64| match (y & 1, x & 1) {
        (0, 0) | (1, 1) => 1,
        (0, _) => 2,
        _ => 0,
    };
    let reflect = |i: i64, n: i64| {
        if i < 0 {
            -i - 1
        } else if i >= n {
            2 * n - i - 1
        } else {
            i
        }
    };
    const G: [[f32; 3]; 3] = [[0.0, 0.25, 0.0], [0.25, 1.0, 0.25], [0.0, 0.25, 0.0]];
    const RB: [[f32; 3]; 3] = [[0.25, 0.5, 0.25], [0.5, 1.0, 0.5], [0.25, 0.5, 0.25]];
    let mut out = vec![[0.0f32; 3]; (width * height) as usize];
    out.par_chunks_mut(width as usize).enumerate().for_each(|(y, row)| {
        let y = y as i64;
        for (x, px) in row.iter_mut().enumerate() {
            let x = x as i64;
            let mut acc = [0.0f32; 3];
            for dy in -1..=1i64 {
                for dx in -1..=1i64 {
                    let (qx, qy) = (reflect(x + dx, w), reflect(y + dy, h));
                    let c = channel(qx, qy);
                    let k = if c == 1 { G } else { RB };
                    acc[c] += k[(dy + 1) as usize][(dx + 1) as usize] * raw[(qy * w + qx) as usize] as f32;
                }
            }
            *px = acc;
        }
    });
    out
}

/// The camera model: intrinsics, G_camera_image and the undistortion LUT.
#[derive(Debug, Clone)]
pub struct CameraModel {
    pub focal_length: [f64; 2],
    pub principal_point: [f64; 2],
    pub g_camera_image: Rigid,
    /// Source (x, y) of every output pixel, row-major.
    pub lut: Vec<[f64; 2]>,
}

impl CameraModel {
    /// Reads `models/NAME.txt` and `models/NAME_distortion_lut.bin`.
    pub fn read(models: &Path, name: &str) -> anyhow::Result<Self> {
        let path = models.join(format!("{name}.txt"));
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("camera model {} is missing or unreadable", path.display()))?;
        let rows: Vec<Vec<f64>> = text
            .lines()
            .filter(|l| !l.trim().is_empty())
            .enumerate()
            .map(|(i, l)| {
                l.split_whitespace()
                    .map(|v| v.parse::<f64>())
                    .collect::<Result<Vec<_>, _>>()
                    .with_context(|| format!("{}:{}: not a row of numbers", path.display(), i + 1))
            })
            .collect::<anyhow::Result<_>>()?;
        if rows.len() != 5 || rows[0].len() != 4 || rows[1..].iter().any(|r| r.len() != 4) {
            bail!("camera model {}: expected 'fx fy cx cy' and a 4×4 G_camera_image", path.display());
        }
        let g = Rigid {
            r: [0, 1, 2].map(|i| [rows[i + 1][0], rows[i + 1][1], rows[i + 1][2]]),
            t: [rows[1][3], rows[2][3], rows[3][3]],
        };
        let lut_path = models.join(format!("{name}_distortion_lut.bin"));
        let bytes = std::fs::read(&lut_path)
            .with_context(|| format!("camera model LUT {} is missing or unreadable", lut_path.display()))?;
        if bytes.len() % 16 != 0 {
            bail!(
                "camera model LUT {}: {} bytes is not a whole number of float64 pairs",
                lut_path.display(),
                bytes.len()
            );
        }
        let v: Vec<f64> = bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect();
        let n = v.len() / 2;
        let lut = (0..n).map(|i| [v[i], v[n + i]]).collect();
        Ok(Self {
            focal_length: [rows[0][0], rows[0][1]],
            principal_point: [rows[0][2], rows[0][3]],
            g_camera_image: g,
            lut,
        })
    }

    /// `[fx, fy, cx, cy]`.
    pub fn intrinsics(&self) -> [f64; 4] {
        [self.focal_length[0], self.focal_length[1], self.principal_point[0], self.principal_point[1]]
    }

    /// Undistorts a demosaiced image through the LUT (bilinear; 0 outside the source).
    pub fn undistort(&self, img: &[[f32; 3]], width: u32, height: u32) -> anyhow::Result<Vec<[f32; 3]>> {
        if self.lut.len() != (width * height) as usize {
            bail!("the camera model's LUT has {} pixels, the image {width}×{height}", self.lut.len());
        }
        let (w, h) = (width as i64, height as i64);
        let at = |x: i64, y: i64| {
            if x < 0 || y < 0 || x >= w || y >= h {
                [0.0; 3]
            } else {
                img[(y * w + x) as usize]
            }
        };
        Ok(self
            .lut
            .par_iter()
            .map(|&[sx, sy]| {
                let (x0, y0) = (sx.floor(), sy.floor());
                let (fx, fy) = ((sx - x0) as f32, (sy - y0) as f32);
                let (x0, y0) = (x0 as i64, y0 as i64);
                let (a, b, c, d) = (at(x0, y0), at(x0 + 1, y0), at(x0, y0 + 1), at(x0 + 1, y0 + 1));
                [0, 1, 2].map(|k| {
                    (a[k] * (1.0 - fx) + b[k] * fx) * (1.0 - fy) + (c[k] * (1.0 - fx) + d[k] * fx) * fy
                })
            })
            .collect())
    }
}

/// The SDK's `load_image(path, model)`: a Bayer PNG, demosaiced and undistorted, as RGB8.
pub fn load_image(path: &Path, model: &CameraModel) -> anyhow::Result<image::RgbImage> {
    let img = image::open(path).with_context(|| format!("image {} cannot be read", path.display()))?;
    if img.color() != image::ColorType::L8 {
        bail!("image {} is {:?}; a RobotCar image is an 8-bit Bayer (grey) PNG", path.display(), img.color());
    }
    let grey = img.into_luma8();
    let (w, h) = grey.dimensions();
    let rgb = model
        .undistort(&demosaic_gbrg(grey.as_raw(), w, h), w, h)
        .with_context(|| format!("undistorting {}", path.display()))?;
    let raw = rgb.iter().flat_map(|p| p.map(|v| v.round().clamp(0.0, 255.0) as u8)).collect();
    Ok(image::RgbImage::from_raw(w, h, raw).expect("one pixel per LUT entry"))
}

/// Reads a `*.timestamps` file (`T CHUNK` a line): the timestamps, in order.
pub fn read_timestamps(path: &Path) -> anyhow::Result<Vec<i64>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{} is missing or unreadable", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            l.split_whitespace()
                .next()
                .and_then(|t| t.parse().ok())
                .with_context(|| format!("{}:{}: not a timestamp line '{l}'", path.display(), i + 1))
        })
        .collect()
}

/// Reads an extrinsics file (`x y z roll pitch yaw`).
pub fn read_extrinsics(path: &Path) -> anyhow::Result<Rigid> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("extrinsics {} are missing or unreadable", path.display()))?;
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|v| v.parse())
        .collect::<Result<_, _>>()
        .with_context(|| format!("extrinsics {}: not numbers", path.display()))?;
    let v: [f64; 6] = v
        .try_into()
        .map_err(|_| anyhow::anyhow!("extrinsics {}: expected x y z roll pitch yaw", path.display()))?;
    Ok(se3(v))
}

/// The VO trajectory: absolute poses (the first row's destination frame is the origin).
#[derive(Debug, Clone)]
pub struct Trajectory {
    pub timestamps: Vec<i64>,
    pub poses: Vec<Rigid>,
}

impl Trajectory {
    /// Reads `vo.csv`: `source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw`, each row
    /// the source frame's pose in the destination frame, the destination the previous source.
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("VO {} is missing or unreadable", path.display()))?;
        let mut timestamps = Vec::new();
        let mut poses = Vec::new();
        for (i, line) in text.lines().enumerate().skip(1) {
            if line.trim().is_empty() {
                continue;
            }
            let at = || format!("{}:{}", path.display(), i + 1);
            let f: Vec<&str> = line.split(',').map(str::trim).collect();
            if f.len() != 8 {
                bail!(
                    "{}: expected 8 fields (source, destination, x, y, z, roll, pitch, yaw), found {}",
                    at(),
                    f.len()
                );
            }
            let (src, dst): (i64, i64) = (
                f[0].parse().with_context(|| format!("{}: source timestamp '{}'", at(), f[0]))?,
                f[1].parse().with_context(|| format!("{}: destination timestamp '{}'", at(), f[1]))?,
            );
            let mut v = [0.0; 6];
            for (k, s) in f[2..].iter().enumerate() {
                v[k] =
                    s.parse().with_context(|| format!("{}: field {} '{s}' is not a number", at(), k + 3))?;
            }
            if timestamps.is_empty() {
                timestamps.push(dst);
                poses.push(Rigid::IDENTITY);
            }
            if *timestamps.last().unwrap() != dst {
                bail!(
                    "{}: destination {dst} is not the previous row's source {} (rows must chain)",
                    at(),
                    timestamps.last().unwrap()
                );
            }
            let abs = poses.last().unwrap().compose(&se3(v));
            timestamps.push(src);
            poses.push(abs);
        }
        if timestamps.len() < 2 {
            bail!("VO {} holds no rows", path.display());
        }
        Ok(Self { timestamps, poses })
    }

    /// The pose of the last VO row at or before `t`, the last row's after the end; `None` before
    /// the start. This is what the SDK's `interpolate_poses` returns for a time between two rows:
    /// its interpolation fraction is an integer division (`//`), so it is 0.
    pub fn at_floor(&self, t: i64) -> Option<Rigid> {
        let k = self.timestamps.partition_point(|&s| s <= t);
        (k > 0).then(|| self.poses[k - 1])
    }

    /// The pose at `t` (linear in translation, slerp in rotation); `None` outside the trajectory.
    pub fn at(&self, t: i64) -> Option<Rigid> {
        let k = self.timestamps.partition_point(|&s| s < t);
        if k < self.timestamps.len() && self.timestamps[k] == t {
            return Some(self.poses[k]);
        }
        if k == 0 || k == self.timestamps.len() {
            return None;
        }
        let (t0, t1) = (self.timestamps[k - 1], self.timestamps[k]);
        let a = (t - t0) as f64 / (t1 - t0) as f64;
        let (p, q) = (&self.poses[k - 1], &self.poses[k]);
        let tr = [0, 1, 2].map(|i| p.t[i] + a * (q.t[i] - p.t[i]));
        Some(Rigid::from_quaternion(slerp(p.quaternion(), q.quaternion(), a), tr))
    }
}

/// Spherical linear interpolation of unit quaternions.
pub fn slerp(a: [f64; 4], mut b: [f64; 4], t: f64) -> [f64; 4] {
    let mut dot: f64 = (0..4).map(|i| a[i] * b[i]).sum();
    if dot < 0.0 {
        b = b.map(|v| -v);
        dot = -dot;
    }
    if dot > 0.9995 {
        return [0, 1, 2, 3].map(|i| a[i] + t * (b[i] - a[i]));
    }
    let th = dot.acos();
    let (wa, wb) = (((1.0 - t) * th).sin() / th.sin(), (t * th).sin() / th.sin());
    [0, 1, 2, 3].map(|i| wa * a[i] + wb * b[i])
}

/// Reads an LMS scan (`float64 x, y, reflectance` per point, laser frame).
pub fn read_scan(path: &Path) -> anyhow::Result<Vec<[f64; 3]>> {
    let bytes = std::fs::read(path)
        .with_context(|| format!("LMS scan {} is missing or unreadable", path.display()))?;
    if bytes.len() % 24 != 0 {
        bail!(
            "LMS scan {} is truncated: {} bytes is not a whole number of 3-float64 points",
            path.display(),
            bytes.len()
        );
    }
    let f = |c: &[u8]| f64::from_le_bytes(c.try_into().unwrap());
    Ok(bytes.chunks_exact(24).map(|p| [f(&p[0..8]), f(&p[8..16]), f(&p[16..24])]).collect())
}

/// One keyframe a split file names: its timestamp, and the neighbours' when the line gives them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SplitLine {
    pub keyframe: i64,
    pub neighbours: Option<[i64; 2]>,
}

/// The keyframes of a split file. md4all's `<traversal>_train_stride_1.txt` and `_val_` lines
/// are `prev keyframe next` (space-separated timestamps), its `_test.txt` lines one keyframe
/// (`data/robotcar/robotcar_dataset.py`); WSGD-style lines name one 16-digit timestamp as a field
/// or in a path (`2014-12-09-13-21-02/stereo/left/1418132504537582.png`), and lines naming
/// another traversal are skipped.
pub fn read_split_file(path: &Path, traversal: &str) -> anyhow::Result<Vec<SplitLine>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("split file {} is missing or unreadable", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() || line.trim_start().starts_with('#') {
            continue;
        }
        let tokens: Vec<&str> =
            line.split(|c: char| c.is_whitespace() || c == '/' || c == ',' || c == '.').collect();
        let dated = |t: &&&str| t.len() == 19 && t.chars().filter(|c| *c == '-').count() == 5;
        if let Some(other) = tokens.iter().find(dated) {
            if *other != traversal {
                continue;
            }
        }
        let stamps: Vec<i64> = tokens
            .iter()
            .filter(|t| t.len() == 16 && t.chars().all(|c| c.is_ascii_digit()))
            .map(|t| t.parse().expect("16 digits parse"))
            .collect();
        let at = || format!("{}:{}", path.display(), i + 1);
        out.push(match stamps[..] {
            [t] => SplitLine { keyframe: t, neighbours: None },
            [p, t, n] => SplitLine { keyframe: t, neighbours: Some([p, n]) },
            [] => bail!("{}: no 16-digit timestamp in '{line}'", at()),
            _ => bail!(
                "{}: '{line}' names {} timestamps (one keyframe, or prev keyframe next)",
                at(),
                stamps.len()
            ),
        });
    }
    Ok(out)
}

#[derive(Debug, Clone)]
pub struct Options {
    /// The traversal folder (e.g. `…/2014-12-09-13-21-02`).
    pub root: PathBuf,
    /// The SDK's `models/` and `extrinsics/`.
    pub models: PathBuf,
    pub extrinsics: PathBuf,
    pub out: PathBuf,
    /// `(height, width)`; md4all: 320×544.
    pub size: (u32, u32),
    /// The traversal's condition; `None`: known for md4all's two traversals.
    pub condition: Option<Condition>,
    pub split_file: Option<PathBuf>,
    /// How the intrinsics follow the crop and resize. md4all: md4all (fy, cy × 320/960).
    pub intrinsics_scaling: IntrinsicsScaling,
    /// The ground truth's size. md4all: native (the top 1280×768 of the camera's 1280×960).
    pub gt_size: GroundTruthSize,
    /// How LiDAR points become the depth map. md4all: the SDK's.
    pub rasterizer: Rasterizer,
    /// Which pose moves each LMS scan into the keyframe. md4all: the SDK's.
    pub scan_poses: ScanPoses,
}

/// Which pose moves each LMS scan of the ±4 s window into the keyframe's camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ScanPoses {
    /// What md4all's ground truth got from the SDK's `build_pointcloud`: `interpolate_poses`
    /// inserts the keyframe time at the front of the caller's own list of scan times, so the
    /// scan loop reads the file of the keyframe time (skipped when no scan has that time) with the
    /// first scan's pose and each scan t(i−1) with the pose of t(i); the last scan is never read.
    /// And the poses are not interpolated: the SDK's fraction is an integer division, so a scan
    /// gets the pose of the last VO row at or before its time (`Trajectory::at_floor`).
    Sdk,
    /// Each scan with the VO pose interpolated at its own time.
    Interpolated,
}

impl Options {
    /// md4all's rules for the traversal `root` with the SDK's `models/` and `extrinsics/` beside
    /// it, written to `out` at `size` (height, width).
    pub fn new(root: &Path, out: &Path, size: (u32, u32)) -> Self {
        let parent = root.parent().map(Path::to_path_buf).unwrap_or_default();
        Self {
            root: root.into(),
            models: parent.join("models"),
            extrinsics: parent.join("extrinsics"),
            out: out.into(),
            size,
            condition: None,
            split_file: None,
            intrinsics_scaling: IntrinsicsScaling::Md4all,
            gt_size: GroundTruthSize::Native,
            rasterizer: Rasterizer::RobotcarSdk,
            scan_poses: ScanPoses::Sdk,
        }
    }
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Report {
    pub manifest: String,
    pub candidates: usize,
    pub samples: usize,
    pub dropped_static: usize,
    pub dropped_illumination: usize,
    pub scans_used: usize,
    pub seconds: f64,
}

/// One processed image: its manifest path and mean intensity (0–1).
struct Processed {
    rel: String,
    mean: f64,
}

/// One traversal's name, condition, camera model, extrinsics, timestamps and VO.
struct Traversal {
    name: String,
    condition: Condition,
    model: CameraModel,
    g_camera_vehicle: Rigid,
    g_vehicle_laser: Rigid,
    /// `stereo.timestamps`.
    stamps: Vec<i64>,
    /// `lms_front.timestamps`.
    scans: Vec<i64>,
    vo: Trajectory,
}

/// Where a traversal's images and ground truth land: the intrinsics at the output size, the
/// crop of the native image, and the ground truth's intrinsics and size.
struct Geometry {
    k: [f64; 4],
    /// The bottom-cut rect of the native image.
    rect: (u32, u32, u32, u32),
    gt_k: [f64; 4],
    gt_size: (u32, u32),
    image_of_camera: Rigid,
}

impl Traversal {
    /// Reads what the traversal `opts.root` and the SDK's `models/` and `extrinsics/` hold,
    /// apart from the images and scans.
    fn open(opts: &Options) -> anyhow::Result<Self> {
        if !opts.root.is_dir() {
            bail!(
                "{} is not a folder: --root must be a traversal (stereo/left/, vo/, lms_front/)",
                opts.root.display()
            );
        }
        let name = opts
            .root
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .with_context(|| format!("{}: the traversal folder needs a name", opts.root.display()))?;
        let condition = match opts.condition {
            Some(c) => c,
            None => KNOWN_TRAVERSALS.iter().find(|(n, _)| *n == name).map(|k| k.1).with_context(|| {
                format!("traversal {name} is not one of md4all's two; say its condition with --condition")
            })?,
        };
        Ok(Self {
            name,
            condition,
            model: CameraModel::read(&opts.models, CAMERA_MODEL)?,
            g_camera_vehicle: read_extrinsics(&opts.extrinsics.join("stereo.txt"))?,
            g_vehicle_laser: read_extrinsics(&opts.extrinsics.join("lms_front.txt"))?,
            stamps: read_timestamps(&opts.root.join("stereo.timestamps"))?,
            scans: read_timestamps(&opts.root.join("lms_front.timestamps"))?,
            vo: Trajectory::read(&opts.root.join("vo/vo.csv"))?,
        })
    }

    /// The indices (into `stamps`) of the keyframes: every image with a neighbour on both
    /// sides, or those the split file names.
    fn keyframes(&self, opts: &Options) -> anyhow::Result<Vec<usize>> {
        let stamps = &self.stamps;
        Ok(match &opts.split_file {
            None => (1..stamps.len().saturating_sub(1)).collect(),
            Some(f) => read_split_file(f, &self.name)?
                .into_iter()
                .map(|line| {
                    let t = line.keyframe;
                    let i = stamps.binary_search(&t).map_err(|_| {
                        anyhow::anyhow!(
                            "split file {}: timestamp {t} is not in {}",
                            f.display(),
                            opts.root.join("stereo.timestamps").display()
                        )
                    })?;
                    if i == 0 || i + 1 == stamps.len() {
                        bail!("split file {}: keyframe {t} has no neighbour on both sides", f.display());
                    }
                    if let Some([p, n]) = line.neighbours {
                        if [p, n] != [stamps[i - 1], stamps[i + 1]] {
                            bail!(
                                "split file {}: keyframe {t}'s neighbours {p} and {n} are not the frames \
                                 beside it (only stride-1 split files are read)",
                                f.display()
                            );
                        }
                    }
                    Ok(i)
                })
                .collect::<anyhow::Result<_>>()?,
        })
    }

    /// The image of timestamp `t`.
    fn image_path(&self, opts: &Options, t: i64) -> PathBuf {
        opts.root.join(format!("stereo/left/{t}.png"))
    }

    /// The VO pose at `t`; an error outside the trajectory.
    fn pose(&self, opts: &Options, t: i64) -> anyhow::Result<Rigid> {
        self.vo.at(t).with_context(|| {
            format!("{}: timestamp {t} lies outside the VO trajectory", opts.root.join("vo/vo.csv").display())
        })
    }

    /// The static filter (it needs no pixels): the keyframes with a translation of at least
    /// `STATIC_TRANSLATION` to both neighbours, as `(index, to prev, to next)`; the others are
    /// counted in `report`.
    fn moving_triplets(
        &self,
        opts: &Options,
        keyframes: &[usize],
        report: &mut Report,
    ) -> anyhow::Result<Vec<(usize, f64, f64)>> {
        let stamps = &self.stamps;
        let mut triplets = Vec::new();
        for &i in keyframes {
            let tk = self.pose(opts, stamps[i])?;
            let dist = |j: usize| -> anyhow::Result<f64> {
                let rel = tk.inverse().compose(&self.pose(opts, stamps[j])?);
                Ok(rel.t.iter().map(|v| v * v).sum::<f64>().sqrt())
            };
            let (dp, dn) = (dist(i - 1)?, dist(i + 1)?);
            if dp < STATIC_TRANSLATION || dn < STATIC_TRANSLATION {
                report.dropped_static += 1;
                continue;
            }
            triplets.push((i, dp, dn));
        }
        Ok(triplets)
    }

    /// Every image a triplet needs, processed once: demosaiced, undistorted, cut and resized
    /// into `opts.out`, with its mean intensity.
    fn process_images(
        &self,
        opts: &Options,
        triplets: &[(usize, f64, f64)],
    ) -> anyhow::Result<BTreeMap<usize, Processed>> {
        let stamps = &self.stamps;
        let needed: BTreeSet<usize> = triplets.iter().flat_map(|&(i, _, _)| [i - 1, i, i + 1]).collect();
        let (h, w) = opts.size;
        needed
            .par_iter()
            .map(|&j| -> anyhow::Result<(usize, Processed)> {
                let src = self.image_path(opts, stamps[j]);
                if !src.is_file() {
                    bail!(
                        "image {} (timestamp {} of stereo.timestamps) does not exist",
                        src.display(),
                        stamps[j]
                    );
                }
                let img = load_image(&src, &self.model)?;
                let rect = Crop { bottom: 0.2, ..Crop::default() }.rect(img.width(), img.height());
                let rel = format!("images/{}/{}.png", self.name, stamps[j]);
                let dst = opts.out.join(&rel);
                write_resized(img, rect, w, h, &dst)?;
                let out = crate::real::read_rgb(&dst)?;
                let mean =
                    out.as_raw().iter().map(|&v| v as f64).sum::<f64>() / out.as_raw().len() as f64 / 255.0;
                Ok((j, Processed { rel, mean }))
            })
            .collect()
    }

    /// The intrinsics and sizes of the output, from the native size of the first keyframe's
    /// image (of image 0 without keyframes).
    fn geometry(&self, opts: &Options, keyframes: &[usize]) -> anyhow::Result<Geometry> {
        let (h, w) = opts.size;
        let model = &self.model;
        let first = self.image_path(opts, self.stamps[keyframes.first().copied().unwrap_or(0)]);
        let native = image::image_dimensions(first).with_context(|| {
            format!("reading the size of the images in {}", opts.root.join("stereo/left").display())
        })?;
        let rect = Crop { bottom: 0.2, ..Crop::default() }.rect(native.0, native.1);
        let k = scale_intrinsics(model.intrinsics(), rect, native, w, h, opts.intrinsics_scaling);
        let image_of_camera = model.g_camera_image.inverse();
        // Where the ground truth is projected: the native image (then cut to `rect`) or the output.
        let (gt_k, gt_size) = match opts.gt_size {
            GroundTruthSize::Native => (model.intrinsics(), native),
            GroundTruthSize::Images => (k, (w, h)),
        };
        Ok(Geometry { k, rect, gt_k, gt_size, image_of_camera })
    }

    /// The LMS-front points around keyframe time `t` in the keyframe's camera (image frame), and
    /// the number of scans read.
    fn scan_points(&self, opts: &Options, geo: &Geometry, t: i64) -> anyhow::Result<(Vec<[f64; 3]>, usize)> {
        let vo = &self.vo;
        let window = scan_window(&self.scans, t);
        // (the scan file to read, the time of its pose), as `ScanPoses` says.
        let to_key = match opts.scan_poses {
            ScanPoses::Interpolated => self.pose(opts, t)?.inverse(),
            ScanPoses::Sdk => vo
                .at_floor(t)
                .with_context(|| {
                    format!(
                        "{}: timestamp {t} lies before the VO trajectory",
                        opts.root.join("vo/vo.csv").display()
                    )
                })?
                .inverse(),
        };
        let pairs = scan_schedule(window, t, opts.scan_poses);
        let pose_at = |s: i64| match opts.scan_poses {
            ScanPoses::Interpolated => vo.at(s),
            ScanPoses::Sdk => vo.at_floor(s),
        };
        let mut points = Vec::new();
        let mut used = 0;
        for (k, &(file, at)) in pairs.iter().enumerate() {
            let Some(ps) = pose_at(at) else { continue };
            let path = opts.root.join(format!("lms_front/{file}.bin"));
            // The SDK skips a scan file that does not exist; only the keyframe time's may be
            // missing here, every listed scan must be read.
            if opts.scan_poses == ScanPoses::Sdk && k == 0 && !path.is_file() {
                continue;
            }
            used += 1;
            let scan = read_scan(&path)?;
            let laser_to_camera =
                self.g_camera_vehicle.compose(&to_key.compose(&ps)).compose(&self.g_vehicle_laser);
            // md4all stores the camera-frame cloud as float32 before projecting it.
            points.extend(scan.iter().map(|p| {
                let c = laser_to_camera.apply([p[0], p[1], 0.0]).map(|v| v as f32 as f64);
                geo.image_of_camera.apply(c)
            }));
        }
        Ok((points, used))
    }

    /// Projects `points` into the depth map of keyframe time `t` (cut to the images' rect at
    /// the native size) and writes it: its path in the manifest.
    fn write_depth(
        &self,
        opts: &Options,
        geo: &Geometry,
        points: &[[f64; 3]],
        t: i64,
    ) -> anyhow::Result<String> {
        let mut depth = project(points, geo.gt_k, geo.gt_size.0, geo.gt_size.1, opts.rasterizer);
        let (mut dw, mut dh) = geo.gt_size;
        if opts.gt_size == GroundTruthSize::Native {
            depth = cut(&depth, dw, geo.rect);
            (dw, dh) = (geo.rect.2, geo.rect.3);
        }
        let rel = format!("depth/{}/{t}.png", self.name);
        let path = opts.out.join(&rel);
        if let Some(d) = path.parent() {
            std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
        }
        crate::depth_png::write(&path, dw, dh, &depth)
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(rel)
    }

    /// Writes the ground truth of triplet `(i, dp, dn)` (keyframe index, translations to its
    /// neighbours) and returns its manifest line and the number of scans used.
    fn write_sample(
        &self,
        opts: &Options,
        geo: &Geometry,
        processed: &BTreeMap<usize, Processed>,
        (i, dp, dn): (usize, f64, f64),
    ) -> anyhow::Result<(Sample, usize)> {
        let stamps = &self.stamps;
        let t = stamps[i];
        let (points, used) = self.scan_points(opts, geo, t)?;
        let rel = self.write_depth(opts, geo, &points, t)?;
        let dt = |j: usize| (stamps[j] - t).abs() as f64 * 1e-6;
        let (h, w) = opts.size;
        Ok((
            Sample {
                id: format!("{}/{t}", self.name),
                sequence: self.name.clone(),
                frame: i as u32,
                timestamp: t as f64 * 1e-6,
                condition: self.condition,
                image: processed[&i].rel.clone(),
                prev: Some(processed[&(i - 1)].rel.clone()),
                next: Some(processed[&(i + 1)].rel.clone()),
                width: w,
                height: h,
                intrinsics: geo.k,
                translation_prev: Some(dp),
                translation_next: Some(dn),
                speed: Some(0.5 * (dp / dt(i - 1) + dn / dt(i + 1))),
                pose: Some(self.pose(opts, t)?.matrix()),
                depth: Some(rel),
                dense_depth: None,
                translations: BTreeMap::new(),
            },
            used,
        ))
    }
}

/// md4all's illumination filter: a keyframe of mean intensity `mean` (0–1) is kept when it is
/// below `MAX_MEAN` and its neighbours' means `prev` and `next` differ from it by at most
/// `MAX_MEAN_DIFFERENCE`.
fn evenly_lit(mean: f64, prev: f64, next: f64) -> bool {
    mean < MAX_MEAN
        && (prev - mean).abs() <= MAX_MEAN_DIFFERENCE
        && (next - mean).abs() <= MAX_MEAN_DIFFERENCE
}

/// The LMS scan times within `SCAN_WINDOW_US` of keyframe time `t` (`scans` sorted).
fn scan_window(scans: &[i64], t: i64) -> &[i64] {
    let lo = scans.partition_point(|&s| s < t - SCAN_WINDOW_US);
    let hi = scans.partition_point(|&s| s <= t + SCAN_WINDOW_US);
    &scans[lo..hi]
}

/// The scans of `window` (around keyframe time `t`) to read, as (the scan file to read, the
/// time of its pose), as `ScanPoses` says.
fn scan_schedule(window: &[i64], t: i64, poses: ScanPoses) -> Vec<(i64, i64)> {
    match poses {
        ScanPoses::Interpolated => window.iter().map(|&s| (s, s)).collect(),
        ScanPoses::Sdk => {
            let files = std::iter::once(t).chain(window.iter().copied());
            files.zip(window.iter().copied()).collect()
        }
    }
}

/// The `rect` `(left, top, width, height)` of a row-major map `width` wide.
fn cut(map: &[f32], width: u32, (l, top, cw, ch): (u32, u32, u32, u32)) -> Vec<f32> {
    (top..top + ch)
        .flat_map(|y| map[(y * width + l) as usize..(y * width + l + cw) as usize].to_vec())
        .collect()
}

/// Reads the traversal and writes images, depth and `out/TRAVERSAL.jsonl`.
pub fn read(opts: &Options) -> anyhow::Result<(Manifest, Report)> {
    let start = std::time::Instant::now();
    let trav = Traversal::open(opts)?;
    let keyframes = trav.keyframes(opts)?;
    let mut report = Report { candidates: keyframes.len(), ..Report::default() };
    let triplets = trav.moving_triplets(opts, &keyframes, &mut report)?;
    let processed = trav.process_images(opts, &triplets)?;
    let geo = trav.geometry(opts, &keyframes)?;
    let kept: Vec<&(usize, f64, f64)> = triplets
        .iter()
        .filter(|(i, _, _)| {
            let ok = evenly_lit(processed[i].mean, processed[&(i - 1)].mean, processed[&(i + 1)].mean);
            if !ok {
                report.dropped_illumination += 1;
            }
            ok
        })
        .collect();
    let results: Vec<anyhow::Result<(Sample, usize)>> =
        kept.par_iter().map(|&&triplet| trav.write_sample(opts, &geo, &processed, triplet)).collect();
    let mut samples = Vec::new();
    for r in results {
        let (s, used) = r?;
        report.scans_used += used;
        samples.push(s);
    }
    report.samples = samples.len();
    let manifest = Manifest { root: opts.out.clone(), samples };
    let path = opts.out.join(format!("{}.jsonl", trav.name));
    manifest.write(&path)?;
    report.manifest = path.display().to_string();
    report.seconds = start.elapsed().as_secs_f64();
    Ok((manifest, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_angles_round_trip() {
        let rpy = [0.1, -0.2, 2.5];
        let back = so3_to_euler(&euler_to_so3(rpy));
        assert!((0..3).all(|i| (back[i] - rpy[i]).abs() < 1e-12), "{back:?}");
    }

    #[test]
    fn bilinear_demosaicing_is_exact_on_linear_ramps_inside() {
        // A colour ramp linear in x and y: bilinear interpolation reproduces it away from borders.
        let (w, h) = (10u32, 8u32);
        let rgb =
            |x: u32, y: u32| [(3 * x + 2 * y) as f32, (5 * x + y + 20) as f32, (2 * x + 7 * y + 9) as f32];
        let channel = |x: u32, y: u32| match (y % 2, x % 2) {
            (0, 0) | (1, 1) => 1,
            (0, _) => 2,
            _ => 0,
        };
        let raw: Vec<u8> = (0..h).flat_map(|y| (0..w).map(move |x| rgb(x, y)[channel(x, y)] as u8)).collect();
        let out = demosaic_gbrg(&raw, w, h);
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                assert_eq!(out[(y * w + x) as usize], rgb(x, y), "({x}, {y})");
            }
        }
    }

    #[test]
    fn the_lut_moves_pixels_bilinearly() {
        let img: Vec<[f32; 3]> = (0..6).map(|i| [i as f32 * 10.0; 3]).collect();
        let lut = (0..6).map(|i| [(i % 3) as f64 + 0.5, (i / 3) as f64]).collect();
        let m = CameraModel {
            focal_length: [1.0; 2],
            principal_point: [0.0; 2],
            g_camera_image: Rigid::IDENTITY,
            lut,
        };
        let u = m.undistort(&img, 3, 2).unwrap();
        assert_eq!(u[0][0], 5.0);
        assert_eq!(u[2][0], 10.0, "half of pixel 2, half of the zero outside");
    }

    #[test]
    fn split_files_name_keyframes_by_timestamp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("split.txt");
        std::fs::write(
            &p,
            "2014-12-09-13-21-02/stereo/left/1418132504537582.png\n2014-12-16-18-44-24 1418756721422679\n1418132504600000\n",
        )
        .unwrap();
        let keyframes = |p: &Path, t: &str| -> Vec<i64> {
            read_split_file(p, t).unwrap().iter().map(|l| l.keyframe).collect()
        };
        assert_eq!(keyframes(&p, "2014-12-09-13-21-02"), [1418132504537582, 1418132504600000]);
        // md4all's train and val lines: prev keyframe next.
        std::fs::write(&p, "1418132504475101 1418132504537582 1418132504600000\n").unwrap();
        assert_eq!(
            read_split_file(&p, "x").unwrap(),
            [SplitLine {
                keyframe: 1418132504537582,
                neighbours: Some([1418132504475101, 1418132504600000])
            }]
        );
        std::fs::write(&p, "no timestamp here\n").unwrap();
        assert!(read_split_file(&p, "x").unwrap_err().to_string().contains("split.txt:1"));
        std::fs::write(&p, "1418132504475101 1418132504537582\n").unwrap();
        assert!(read_split_file(&p, "x").unwrap_err().to_string().contains("names 2 timestamps"));
    }

    #[test]
    fn vo_interpolates_between_rows() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("vo.csv");
        std::fs::write(
            &p,
            "source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw\n200,100,1.0,0,0,0,0,0.2\n300,200,1.0,0,0,0,0,0\n",
        )
        .unwrap();
        let vo = Trajectory::read(&p).unwrap();
        assert_eq!(vo.timestamps, [100, 200, 300]);
        let mid = vo.at(150).unwrap();
        assert!((mid.t[0] - 0.5).abs() < 1e-12);
        assert!((so3_to_euler(&mid.r)[2] - 0.1).abs() < 1e-12);
        assert!(vo.at(99).is_none() && vo.at(301).is_none());
        std::fs::write(&p, "h\n200,100,1,0,0,0,0,0\n300,250,1,0,0,0,0,0\n").unwrap();
        assert!(Trajectory::read(&p).unwrap_err().to_string().contains("vo.csv:3"));
    }

    #[test]
    fn the_illumination_filter_drops_bright_and_flickering_triplets() {
        assert!(evenly_lit(0.5, 0.52, 0.46));
        assert!(!evenly_lit(0.9, 0.9, 0.9), "overexposed");
        assert!(!evenly_lit(0.5, 0.56, 0.5), "the previous frame is brighter by 0.06");
        assert!(!evenly_lit(0.5, 0.5, 0.44), "the next frame is darker by 0.06");
    }

    #[test]
    fn scans_within_the_window_are_read_as_the_sdk_or_interpolated() {
        let s = SCAN_WINDOW_US;
        let scans = [0, 100, 100 + s, 200 + s, 101 + 2 * s];
        let t = 100 + s;
        assert_eq!(scan_window(&scans, t), [100, 100 + s, 200 + s]);
        let window = [10, 20, 30];
        assert_eq!(scan_schedule(&window, 15, ScanPoses::Interpolated), [(10, 10), (20, 20), (30, 30)]);
        // The SDK reads the keyframe time's file with the first scan's pose, each scan with the
        // next one's, and never the last.
        assert_eq!(scan_schedule(&window, 15, ScanPoses::Sdk), [(15, 10), (10, 20), (20, 30)]);
    }

    #[test]
    fn a_cut_keeps_the_rect_row_by_row() {
        let map: Vec<f32> = (0..12).map(|v| v as f32).collect();
        // 4 wide, 3 high; the 2×2 at (1, 1).
        assert_eq!(cut(&map, 4, (1, 1, 2, 2)), [5.0, 6.0, 9.0, 10.0]);
        assert_eq!(cut(&map, 4, (0, 0, 4, 1)), [0.0, 1.0, 2.0, 3.0]);
    }
}
