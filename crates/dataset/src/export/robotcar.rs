//! The synthetic world as Oxford RobotCar traversals, in the layout and formats the RobotCar SDK
//! reads (see `crate::real::robotcar`): each day-clear train sequence a day traversal
//! (`2014-12-09-13-21-02`, then `…-03`, …), each night GAN sequence a night traversal
//! (`2014-12-16-18-44-24`, …), with the SDK's `models/` and `extrinsics/` beside them.
//!
//! - Images: the world's RGB frames mosaicked to 8-bit Bayer GBRG (each pixel keeps the one
//!   channel its filter passes), written as grey PNGs. Render the world at 4:3 (RobotCar:
//!   1280×960) so the reader's 20 % bottom cut keeps the same share of the view.
//! - Camera model: the world's intrinsics, the SDK's G_camera_image, and an identity
//!   undistortion LUT (the world is a pinhole).
//! - VO: each row the frame's camera pose in the previous frame's, in the VO frame (x forward,
//!   y right, z down), as x, y, z, roll, pitch, yaw.
//! - Split files: md4all's `splits/<traversal>_train_stride_1.txt` (`prev keyframe next`
//!   timestamps a line) and `splits/<traversal>_test.txt` (one keyframe a line): the first 3/4 of
//!   each traversal's keyframes train, the rest test.
//! - LMS-front scans: synthesised from the world's dense depth along a scan plane, one scan a
//!   frame at the frame's timestamp. The laser sits at the camera centre, its plane tilted 8°
//!   down, so the plane meets the image in one pixel row; each valid pixel of that row in the
//!   dense depth PNG becomes a point (x, y in the laser frame, reflectance = luma). Real
//!   LMS-front is mounted on the bumper; what matters for the reader is the format and the
//!   chain laser → VO → camera, which this exercises with a rotated laser frame.
use super::{claim_empty, read_world};
use crate::real::robotcar::{xyzrpy, CAMERA_MODEL};
use crate::real::{read_rgb, write_file, Rigid};
use crate::synth::{camera::Camera, dense_path, image_path, Sequence, Split, SynthConfig, WorldFile};
use crate::Condition;
use anyhow::{bail, Context};
use rayon::prelude::*;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::Path;

/// The laser plane's downward tilt (degrees).
pub const SCAN_TILT_DEG: f64 = 8.0;
const DAY_BASE_US: i64 = 1_418_132_416_737_115;
const NIGHT_BASE_US: i64 = 1_418_755_488_000_000;
/// The SDK camera frame (x forward, y right, z down) from the image frame (x right, y down,
/// z forward): G_camera_image.
const G: [[f64; 3]; 3] = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];

#[derive(Debug, Clone, Serialize)]
pub struct ExportedTraversal {
    pub name: String,
    pub condition: Condition,
    pub world_split: String,
    pub sequence: String,
    pub timestamps: Vec<i64>,
    /// The world's image of every frame.
    pub world_images: Vec<String>,
    pub world_dense_depth: Vec<String>,
    /// The pixel row each scan came from.
    pub scan_row: u32,
}

#[derive(Debug, Clone, Serialize)]
pub struct Export {
    pub traversals: Vec<ExportedTraversal>,
    pub seconds: f64,
}

fn camera_to_world(cam: &Camera) -> Rigid {
    let p = cam.pose();
    Rigid { r: [0, 1, 2].map(|i| [0, 1, 2].map(|j| p[i * 4 + j])), t: [p[3], p[7], p[11]] }
}

/// A transform in image-frame coordinates expressed in the SDK camera (VO) frame: G·T·Gᵀ.
fn to_vo(t: &Rigid) -> Rigid {
    let g = Rigid { r: G, t: [0.0; 3] };
    g.compose(t).compose(&g.inverse())
}

/// Mosaics RGB into GBRG Bayer.
pub fn mosaic_gbrg(img: &image::RgbImage) -> image::GrayImage {
    image::GrayImage::from_fn(img.width(), img.height(), |x, y| {
        let c = match (y % 2, x % 2) {
            (0, 0) | (1, 1) => 1,
            (0, _) => 2,
            _ => 0,
        };
        image::Luma([img.get_pixel(x, y).0[c]])
    })
}

/// One traversal to write: its name, condition, world split and sequence, and its first
/// timestamp (µs).
type Planned = (String, Condition, Split, Sequence, i64);

/// The traversals of the world: each day-clear train sequence a day traversal, then each night
/// GAN sequence a night traversal.
fn plan(world: &WorldFile) -> Vec<Planned> {
    let mut plan = Vec::new();
    for (j, seq) in world.sequences(Split::Train).into_iter().enumerate() {
        plan.push((
            format!("2014-12-09-13-21-{:02}", 2 + j),
            Condition::DayClear,
            Split::Train,
            seq,
            DAY_BASE_US,
        ));
    }
    for (j, seq) in world.sequences(Split::Gan(Condition::Night)).into_iter().enumerate() {
        plan.push((
            format!("2014-12-16-18-44-{:02}", 24 + j),
            Condition::Night,
            Split::Gan(Condition::Night),
            seq,
            NIGHT_BASE_US,
        ));
    }
    plan
}

/// Writes the SDK's camera model of intrinsics `k` (`models/stereo_wide_left.txt`) and an
/// identity undistortion LUT of a `w`×`h` image.
fn write_camera_model(out: &Path, k: [f64; 4], w: u32, h: u32) -> anyhow::Result<()> {
    // The camera model and an identity LUT.
    let mut model = format!("{} {} {} {}\n", k[0], k[1], k[2], k[3]);
    for row in [[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]] {
        writeln!(model, "{:.6} {:.6} {:.6} {:.6}", row[0], row[1], row[2], row[3]).unwrap();
    }
    write_file(&out.join(format!("models/{CAMERA_MODEL}.txt")), model.as_bytes())?;
    let mut lut = Vec::with_capacity((w * h * 16) as usize);
    for axis in 0..2 {
        for y in 0..h {
            for x in 0..w {
                lut.extend_from_slice(&(if axis == 0 { x } else { y } as f64).to_le_bytes());
            }
        }
    }
    write_file(&out.join(format!("models/{CAMERA_MODEL}_distortion_lut.bin")), &lut)
}

/// The pixel row the laser plane meets, for intrinsics `k` and an image `h` high: the row
/// `SCAN_TILT_DEG` below the principal point, within the image.
fn scan_row(k: [f64; 4], h: u32) -> u32 {
    (k[3] + k[1] * SCAN_TILT_DEG.to_radians().tan()).round().clamp(0.0, (h - 1) as f64) as u32
}

/// Writes the extrinsics of the stereo camera and of the laser scanning image row `row` of a
/// camera of intrinsics `k`; returns the laser frame → image frame transform.
fn write_extrinsics(out: &Path, k: [f64; 4], row: u32) -> anyhow::Result<Rigid> {
    // The laser: at the camera centre, its x axis 8° below the camera's forward, y to the right.
    let tilt = ((row as f64 - k[3]) / k[1]).atan();
    let (s, c) = tilt.sin_cos();
    let laser_in_image = Rigid { r: [[0.0, 1.0, 0.0], [s, 0.0, c], [c, 0.0, -s]], t: [0.0; 3] };
    let laser_in_vo = Rigid { r: G, t: [0.0; 3] }.compose(&laser_in_image);
    let line = |v: [f64; 6]| v.map(|x| x.to_string()).join(" ");
    write_file(&out.join("extrinsics/stereo.txt"), b"0 0 0 0 0 0\n")?;
    write_file(
        &out.join("extrinsics/lms_front.txt"),
        format!("{}\n", line(xyzrpy(&laser_in_vo))).as_bytes(),
    )?;
    Ok(laser_in_image.inverse())
}

/// `vo.csv` of frames at `ts` with `cameras`: each row a frame's camera pose in the previous
/// frame's, in the VO frame.
fn vo_csv(ts: &[i64], cameras: &[Camera]) -> String {
    let mut vo = String::from("source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw\n");
    for f in 1..cameras.len() {
        let rel = camera_to_world(&cameras[f - 1]).inverse().compose(&camera_to_world(&cameras[f]));
        let v = xyzrpy(&to_vo(&rel));
        writeln!(vo, "{},{},{}", ts[f], ts[f - 1], v.map(|x| x.to_string()).join(",")).unwrap();
    }
    vo
}

/// The LMS-front scan of one frame: each valid pixel of row `row` of the dense `depth` (`dw`
/// wide) as a point in the laser frame (x, y, reflectance = the luma of `img`), float64.
fn scan_of_row(
    depth: &[f32],
    dw: u32,
    row: u32,
    k: [f64; 4],
    image_from_laser: &Rigid,
    img: &image::RgbImage,
) -> Vec<u8> {
    let mut scan = Vec::new();
    for u in 0..dw {
        let z = depth[(row * dw + u) as usize] as f64;
        if z <= 0.0 {
            continue;
        }
        let p = [(u as f64 - k[2]) / k[0] * z, (row as f64 - k[3]) / k[1] * z, z];
        let l = image_from_laser.apply(p);
        let px = img.get_pixel(u, row).0;
        let luma = 0.299 * px[0] as f64 + 0.587 * px[1] as f64 + 0.114 * px[2] as f64;
        for v in [l[0], l[1], luma] {
            scan.extend_from_slice(&v.to_le_bytes());
        }
    }
    scan
}

/// What writing a traversal's frames needs: the camera's intrinsics, the laser's row and pose.
struct Rig {
    k: [f64; 4],
    row: u32,
    image_from_laser: Rigid,
}

/// Writes the frame of timestamp `t` of a traversal into `dir`: its Bayer image and its
/// LMS-front scan, from the world's image and dense depth.
fn write_frame(
    world_dir: &Path,
    dir: &Path,
    rig: &Rig,
    (world_image, world_dense): (&str, &str),
    t: i64,
) -> anyhow::Result<()> {
    let img = read_rgb(&world_dir.join(world_image))?;
    let png = mosaic_gbrg(&img);
    let mut bytes = std::io::Cursor::new(Vec::new());
    png.write_to(&mut bytes, image::ImageFormat::Png).context("encoding a Bayer PNG")?;
    write_file(&dir.join(format!("stereo/left/{t}.png")), &bytes.into_inner())?;
    let dp = world_dir.join(world_dense);
    let (dw, _, depth) =
        crate::depth_png::read(&dp).with_context(|| format!("reading the world's depth {}", dp.display()))?;
    let scan = scan_of_row(&depth, dw, rig.row, rig.k, &rig.image_from_laser, &img);
    write_file(&dir.join(format!("lms_front/{t}.bin")), &scan)
}

/// Writes one traversal into `out/NAME/`: its timestamps (at the world's frame rate from its
/// base), its VO and its frames.
fn write_traversal(
    world_dir: &Path,
    out: &Path,
    cfg: &SynthConfig,
    rig: &Rig,
    (name, condition, split, seq, base): Planned,
) -> anyhow::Result<ExportedTraversal> {
    let ext = cfg.image_ext();
    let frame_us = 1e6 / cfg.frame_rate as f64;
    let dir = out.join(&name);
    let n = seq.cameras.len();
    let ts: Vec<i64> = (0..n).map(|f| base + (f as f64 * frame_us).round() as i64).collect();
    let world_images: Vec<String> = (0..n).map(|f| image_path(split, condition, &seq.name, f, ext)).collect();
    let world_dense: Vec<String> = (0..n).map(|f| dense_path(split, &seq.name, f)).collect();
    let mut stamps = String::new();
    for t in &ts {
        writeln!(stamps, "{t} 1").unwrap();
    }
    write_file(&dir.join("stereo.timestamps"), stamps.as_bytes())?;
    write_file(&dir.join("lms_front.timestamps"), stamps.as_bytes())?;
    write_file(&dir.join("vo/vo.csv"), vo_csv(&ts, &seq.cameras).as_bytes())?;
    (0..n)
        .into_par_iter()
        .map(|f| write_frame(world_dir, &dir, rig, (&world_images[f], &world_dense[f]), ts[f]))
        .collect::<anyhow::Result<Vec<()>>>()?;
    Ok(ExportedTraversal {
        name,
        condition,
        world_split: split.name(),
        sequence: seq.name.clone(),
        timestamps: ts,
        world_images,
        world_dense_depth: world_dense,
        scan_row: rig.row,
    })
}

/// Writes the world's traversals into `out`: `out/TRAVERSAL/…`, `out/models/`, `out/extrinsics/`.
pub fn export(world_dir: &Path, out: &Path) -> anyhow::Result<Export> {
    let start = std::time::Instant::now();
    let world = read_world(world_dir)?;
    let cfg = &world.config;
    claim_empty(out)?;
    let plan = plan(&world);
    if plan.is_empty() {
        bail!("{} holds no train or night GAN sequences to export", world_dir.display());
    }
    let cam0 = plan[0].3.cameras[0];
    let k = [cam0.fx, cam0.fy, cam0.cx, cam0.cy].map(|v| v as f64);
    let (w, h) = (cam0.width, cam0.height);
    write_camera_model(out, k, w, h)?;
    let row = scan_row(k, h);
    let image_from_laser = write_extrinsics(out, k, row)?;
    let rig = Rig { k, row, image_from_laser };
    let traversals: Vec<ExportedTraversal> = plan
        .into_iter()
        .map(|planned| write_traversal(world_dir, out, cfg, &rig, planned))
        .collect::<anyhow::Result<_>>()?;
    for t in &traversals {
        write_split_files(out, t)?;
    }
    Ok(Export { traversals, seconds: start.elapsed().as_secs_f64() })
}

/// The share of each traversal's keyframes in its train split file; the rest are its test split.
pub const TRAIN_SHARE: f64 = 0.75;

/// md4all's split files of a traversal (`splits/<traversal>_train_stride_1.txt`: one
/// `prev keyframe next` line of timestamps per training triplet; `splits/<traversal>_test.txt`:
/// one keyframe a line). Every frame with a neighbour on both sides is a keyframe; the first
/// [`TRAIN_SHARE`] of them train, the rest test.
fn write_split_files(out: &Path, t: &ExportedTraversal) -> anyhow::Result<()> {
    let ts = &t.timestamps;
    let inner: Vec<usize> = (1..ts.len().saturating_sub(1)).collect();
    let n_train = (inner.len() as f64 * TRAIN_SHARE).round() as usize;
    let (train, test) = inner.split_at(n_train.min(inner.len()));
    let train: String = train.iter().map(|&i| format!("{} {} {}\n", ts[i - 1], ts[i], ts[i + 1])).collect();
    let test: String = test.iter().map(|&i| format!("{}\n", ts[i])).collect();
    write_file(&out.join(format!("splits/{}_train_stride_1.txt", t.name)), train.as_bytes())?;
    write_file(&out.join(format!("splits/{}_test.txt", t.name)), test.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_laser_row_lies_8_degrees_below_the_principal_point_within_the_image() {
        // tan 8° = 0.1405: 32 + 100 · 0.1405 = 46.05.
        assert_eq!(scan_row([100.0, 100.0, 96.0, 32.0], 64), 46);
        // 32 + 1000 · 0.1405 = 172.5 lies below a 64-row image: its last row.
        assert_eq!(scan_row([1000.0, 1000.0, 96.0, 32.0], 64), 63);
    }
}
