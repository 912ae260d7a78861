//! Readers of real datasets (docs/design/data.md §5): each turns a dataset in its own on-disk
//! format into our manifests (`md4all-data manifest nuscenes|robotcar|bdd100k|folder`). Every
//! reader is tested on a fixture the matching exporter (`crate::export`) writes from the synthetic
//! world.
pub mod bdd100k;
pub mod folder_domains;
pub mod nuscenes;
pub mod robotcar;

use anyhow::Context;
use serde::{Deserialize, Serialize};
use std::path::{Component, Path, PathBuf};

/// A rigid transform `p ↦ R·p + t` (f64; R row-major).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    pub r: [[f64; 3]; 3],
    pub t: [f64; 3],
}

impl Rigid {
    pub const IDENTITY: Rigid = Rigid { r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], t: [0.0; 3] };

    /// From a unit quaternion `[w, x, y, z]` (the nuScenes and pyquaternion order) and a translation.
    pub fn from_quaternion([w, x, y, z]: [f64; 4], t: [f64; 3]) -> Self {
        let n = (w * w + x * x + y * y + z * z).sqrt();
        let (w, x, y, z) = (w / n, x / n, y / n, z / n);
        Rigid {
            r: [
                [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
                [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
                [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
            ],
            t,
        }
    }

    /// The rotation as a unit quaternion `[w, x, y, z]` with w ≥ 0 (Shepperd's method).
    pub fn quaternion(&self) -> [f64; 4] {
        let m = &self.r;
        let tr = m[0][0] + m[1][1] + m[2][2];
        let q = if tr > 0.0 {
            let s = (tr + 1.0).sqrt() * 2.0;
            [0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s]
        } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
            let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
            [(m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s]
        } else if m[1][1] > m[2][2] {
            let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
            [(m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s]
        } else {
            let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
            [(m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s]
        };
        if q[0] < 0.0 {
            q.map(|v| -v)
        } else {
            q
        }
    }

    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.r;
        [0, 1, 2].map(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + self.t[i])
    }

    /// `self ∘ other`: first `other`, then `self`.
    pub fn compose(&self, other: &Rigid) -> Rigid {
        let (a, b) = (&self.r, &other.r);
        let r =
            [0, 1, 2].map(|i| [0, 1, 2].map(|j| a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j]));
        Rigid { r, t: self.apply(other.t) }
    }

    pub fn inverse(&self) -> Rigid {
        let r = [0, 1, 2].map(|i| [0, 1, 2].map(|j| self.r[j][i]));
        let t = [0, 1, 2].map(|i| -(r[i][0] * self.t[0] + r[i][1] * self.t[1] + r[i][2] * self.t[2]));
        Rigid { r, t }
    }

    /// 4×4 row-major, the manifest's `pose` layout.
    pub fn matrix(&self) -> [f64; 16] {
        let (r, t) = (&self.r, &self.t);
        [
            r[0][0], r[0][1], r[0][2], t[0], r[1][0], r[1][1], r[1][2], t[1], r[2][0], r[2][1], r[2][2],
            t[2], 0.0, 0.0, 0.0, 1.0,
        ]
    }
}

/// Points nearer than this to the camera (z, m) are dropped from LiDAR ground truth (the
/// nuScenes devkit's `min_dist`).
pub const MIN_DEPTH: f64 = 1.0;

/// How points in the camera frame become a sparse depth map (z, m), docs/parity.md.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Rasterizer {
    /// md4all on nuScenes: the devkit's `map_pointcloud_to_image` (depth > 1 m, 1 < u < W − 1,
    /// 1 < v < H − 1, so a one-pixel border stays empty) and md4all's `generate_image_from_points`
    /// (`astype(int32)`: truncated coordinates; a later point overwrites an earlier one).
    NuscenesDevkit,
    /// md4all on RobotCar: the SDK's `CameraModel.project` (z ≥ 0, 0.5 ≤ u ≤ W − 1,
    /// 0.5 ≤ v ≤ H − 1) and md4all's rasterizer (`np.round`, ties to even; the nearest point wins).
    RobotcarSdk,
    /// The nearest pixel (ties away from zero) inside the image, depth ≥ 1 m, the nearest point
    /// wins.
    Nearest,
}

/// Projects points given in the camera frame into a `width`×`height` depth map (z, m) by the
/// rules of `rasterizer`, in the points' order (which matters for [`Rasterizer::NuscenesDevkit`]).
pub fn project(
    points_cam: &[[f64; 3]],
    k: [f64; 4],
    width: u32,
    height: u32,
    rasterizer: Rasterizer,
) -> Vec<f32> {
    let (w, h) = (width as f64, height as f64);
    let mut d = vec![0.0f32; (width * height) as usize];
    for p in points_cam {
        let (u, v) = (k[0] * p[0] / p[2] + k[2], k[1] * p[1] / p[2] + k[3]);
        let (pu, pv, nearest) = match rasterizer {
            Rasterizer::NuscenesDevkit => {
                if !(p[2] > MIN_DEPTH && u > 1.0 && u < w - 1.0 && v > 1.0 && v < h - 1.0) {
                    continue;
                }
                (u.trunc(), v.trunc(), false)
            }
            Rasterizer::RobotcarSdk => {
                if !(p[2] >= 0.0 && (0.5..=w - 1.0).contains(&u) && (0.5..=h - 1.0).contains(&v)) {
                    continue;
                }
                (u.round_ties_even(), v.round_ties_even(), true)
            }
            Rasterizer::Nearest => {
                let (u, v) = (u.round(), v.round());
                if p[2] < MIN_DEPTH || !(u >= 0.0 && v >= 0.0 && u < w && v < h) {
                    continue;
                }
                (u, v, true)
            }
        };
        let i = (pv as u32 * width + pu as u32) as usize;
        let z = p[2] as f32;
        if !nearest || d[i] == 0.0 || z < d[i] {
            d[i] = z;
        }
    }
    d
}

/// Which size a reader writes the ground truth at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum GroundTruthSize {
    /// The camera's native size (after the reader's crop), whatever size the images are
    /// written at: md4all evaluates there, with the prediction upsampled (nuScenes 1600×900,
    /// RobotCar 1280×768).
    #[default]
    Native,
    /// The size the images are written at (projected with the resized intrinsics).
    Images,
}

/// `target` relative to the folder `base` (both made absolute first), with `/` separators, as
/// manifest paths are written: a manifest may name files in the dataset's own tree.
pub fn relative_path(base: &Path, target: &Path) -> anyhow::Result<String> {
    let abs = |p: &Path| -> anyhow::Result<PathBuf> {
        let p = std::fs::canonicalize(p)
            .or_else(|_| std::path::absolute(p))
            .with_context(|| format!("resolving {}", p.display()))?;
        Ok(p.components().filter(|c| !matches!(c, Component::CurDir)).collect())
    };
    let (b, t) = (abs(base)?, abs(target)?);
    let (bc, tc): (Vec<_>, Vec<_>) = (b.components().collect(), t.components().collect());
    let common = bc.iter().zip(&tc).take_while(|(x, y)| x == y).count();
    let mut parts: Vec<String> = vec!["..".into(); bc.len() - common];
    parts.extend(tc[common..].iter().map(|c| c.as_os_str().to_string_lossy().into_owned()));
    Ok(parts.join("/"))
}

/// `base/rel`, or `rel` when `base` is empty (the manifest sits in the folder itself).
pub fn join_rel(base: &str, rel: &str) -> String {
    if base.is_empty() {
        rel.into()
    } else {
        format!("{base}/{rel}")
    }
}

/// Decodes `src`, cuts `rect` out of it, resizes it to `width`×`height` (Lanczos-3) and writes it
/// to `dst` (JPEG quality 95 for `.jpg`/`.jpeg`, PNG otherwise), atomically.
pub fn write_resized(
    img: image::RgbImage,
    rect: (u32, u32, u32, u32),
    width: u32,
    height: u32,
    dst: &Path,
) -> anyhow::Result<()> {
    let resized = crate::augment::crop_resize_rgb(img, rect, width, height)
        .map_err(|e| anyhow::anyhow!("resizing for {}: {e}", dst.display()))?;
    write_rgb(dst, &resized)
}

/// Writes an RGB image to `dst` (JPEG quality 95 for `.jpg`/`.jpeg`, PNG otherwise), atomically.
pub fn write_rgb(dst: &Path, img: &image::RgbImage) -> anyhow::Result<()> {
    let jpeg = dst
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("jpg") || e.eq_ignore_ascii_case("jpeg"));
    let bytes = encode_rgb(img, jpeg, 95).with_context(|| format!("encoding {}", dst.display()))?;
    write_file(dst, &bytes)
}

/// An RGB image as JPEG (`quality`) or PNG file bytes.
pub fn encode_rgb(img: &image::RgbImage, jpeg: bool, quality: u8) -> image::ImageResult<Vec<u8>> {
    use image::ImageEncoder;
    let mut bytes = Vec::new();
    if jpeg {
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality).write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )?;
    } else {
        bytes = md4all_runtime::images::png_bytes(img);
    }
    Ok(bytes)
}

/// Writes `bytes` to `path` atomically, creating its folder.
pub fn write_file(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    md4all_runtime::fsutil::write_atomic(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// Decodes an image file as RGB, naming the file on failure.
pub fn read_rgb(path: &Path) -> anyhow::Result<image::RgbImage> {
    Ok(image::ImageReader::open(path)
        .with_context(|| format!("cannot open image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read image {}", path.display()))?
        .decode()
        .with_context(|| format!("image {} does not decode", path.display()))?
        .into_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternions_round_trip_and_compose() {
        let a = Rigid::from_quaternion([0.5, -0.5, 0.5, -0.5], [1.7, 0.0, 1.5]);
        // nuScenes' CAM_FRONT: camera z (forward) is ego x, camera x (right) is ego −y.
        let fwd = a.apply([0.0, 0.0, 1.0]);
        assert!((fwd[0] - 2.7).abs() < 1e-12 && fwd[1].abs() < 1e-12 && (fwd[2] - 1.5).abs() < 1e-12);
        let q = a.quaternion();
        for (x, y) in q.iter().zip([0.5, -0.5, 0.5, -0.5]) {
            assert!((x - y).abs() < 1e-12, "{q:?}");
        }
        let b = Rigid::from_quaternion([0.3f64.cos(), 0.0, 0.0, 0.3f64.sin()], [4.0, -2.0, 0.5]);
        let id = b.compose(&b.inverse());
        for i in 0..3 {
            for j in 0..3 {
                assert!((id.r[i][j] - (i == j) as u8 as f64).abs() < 1e-12);
            }
            assert!(id.t[i].abs() < 1e-12);
        }
        let p = [0.3, -1.2, 7.0];
        let (x, y) = (a.compose(&b).apply(p), a.apply(b.apply(p)));
        assert!((0..3).all(|i| (x[i] - y[i]).abs() < 1e-12));
        for q in [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.1, 0.7, -0.7, 0.1]] {
            let r = Rigid::from_quaternion(q, [0.0; 3]);
            let back = Rigid::from_quaternion(r.quaternion(), [0.0; 3]);
            assert!((0..3).all(|i| (0..3).all(|j| (r.r[i][j] - back.r[i][j]).abs() < 1e-12)), "{q:?}");
        }
    }

    #[test]
    fn projection_drops_near_points_and_keeps_the_nearest() {
        let k = [10.0, 10.0, 2.0, 1.0];
        let pts = [[0.0, 0.0, 5.0], [0.0, 0.0, 4.0], [0.0, 0.0, 0.9], [100.0, 0.0, 2.0]];
        let d = project(&pts, k, 4, 3, Rasterizer::Nearest);
        assert_eq!(d[4 + 2], 4.0);
        assert_eq!(d.iter().filter(|&&v| v > 0.0).count(), 1);
    }

    /// Hand-worked pixels of the three rules on a 6×5 image with K = (10, 10, 0, 0): a point
    /// (x, y, z) lands at (u, v) = (10x/z, 10y/z).
    #[test]
    fn rasterizers_truncate_round_and_order_as_their_references() {
        let k = [10.0, 10.0, 0.0, 0.0];
        let at = |d: &[f32], u: usize, v: usize| d[v * 6 + u];
        // (2.7, 3.5) at 2 m, then (2.2, 3.4) at 4 m: the devkit truncates both to (2, 3) and
        // keeps the later point; the SDK rounds them to (3, 4) (3.5 → 4, ties to even) and
        // (2, 3), the nearest rounding rule to (3, 4) and (2, 3).
        let pts = [[0.54, 0.70, 2.0], [0.88, 1.36, 4.0]];
        let devkit = project(&pts, k, 6, 5, Rasterizer::NuscenesDevkit);
        assert_eq!(at(&devkit, 2, 3), 4.0);
        assert_eq!(devkit.iter().filter(|&&v| v > 0.0).count(), 1);
        let sdk = project(&pts, k, 6, 5, Rasterizer::RobotcarSdk);
        assert_eq!((at(&sdk, 3, 4), at(&sdk, 2, 3)), (2.0, 4.0));
        // Ties: u = 2.5 rounds to 2 in the SDK (half to even) and to 3 in ours.
        let tie = [[1.25, 0.5, 5.0]];
        assert_eq!(at(&project(&tie, k, 6, 5, Rasterizer::RobotcarSdk), 2, 1), 5.0);
        assert_eq!(at(&project(&tie, k, 6, 5, Rasterizer::Nearest), 3, 1), 5.0);
        // Two points on one devkit pixel: the later one wins even when it is farther.
        let order = [[0.3, 0.3, 2.0], [0.6, 0.6, 4.0]];
        assert_eq!(at(&project(&order, k, 6, 5, Rasterizer::NuscenesDevkit), 1, 1), 4.0);
        assert_eq!(at(&project(&order, k, 6, 5, Rasterizer::RobotcarSdk), 2, 2), 2.0);
        // Borders: u = 0.9 and u = 5.2 (W − 1 = 5) fall outside the devkit's (1, W − 1); the SDK
        // keeps u = 0.5 and drops 5.2; the SDK keeps a point at 0.5 m, the others need ≥ 1 m.
        let edge = [[0.09, 0.2, 1.0 + 1e-9], [0.52, 0.2, 1.0 + 1e-9], [0.025, 0.1, 0.5]];
        assert!(project(&edge[..2], k, 6, 5, Rasterizer::NuscenesDevkit).iter().all(|&v| v == 0.0));
        let sdk = project(&edge, k, 6, 5, Rasterizer::RobotcarSdk);
        assert_eq!(sdk.iter().filter(|&&v| v > 0.0).count(), 2, "{sdk:?}");
        assert_eq!((at(&sdk, 1, 2), at(&sdk, 0, 2)), (1.0, 0.5));
        // z = 1 exactly: the devkit needs depth > 1 m, ours keeps it.
        let one = [[0.25, 0.25, 1.0]];
        assert!(project(&one, k, 6, 5, Rasterizer::NuscenesDevkit).iter().all(|&v| v == 0.0));
        assert_eq!(at(&project(&one, k, 6, 5, Rasterizer::Nearest), 3, 3), 1.0);
    }

    #[test]
    fn relative_paths_climb_out_of_the_manifest_folder() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("out/m")).unwrap();
        std::fs::create_dir_all(dir.path().join("data/samples")).unwrap();
        let rel = relative_path(&dir.path().join("out/m"), &dir.path().join("data/samples/a.jpg")).unwrap();
        assert_eq!(rel, "../../data/samples/a.jpg");
        assert_eq!(
            relative_path(&dir.path().join("out"), &dir.path().join("out/m/x.png")).unwrap(),
            "m/x.png"
        );
    }
}
