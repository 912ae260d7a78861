//! The true optical flow of a manifest: how far each pixel of known depth moves into its
//! previous and next frames under the recorded camera poses. The photometric loss has to explain
//! this motion (docs/design/depth.md §2.2): a world whose median flow is about a pixel gives it,
//! and the velocity term that sets the scale through the pose, little to work with, while real
//! driving data at md4all's 320×576 moves most pixels several. `md4all-depth flow` prints it.
use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context};
use md4all_dataset::manifest::{Manifest, Sample};
use serde::Serialize;
use tch::{Kind, Tensor};

use crate::geometry::{backproject, flow_magnitude, intrinsics_matrix, project, rotation_degrees};

/// Flow statistics over every key pixel of known depth, both neighbours, at `at_width` pixels of
/// image width (flow scales with the image).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct FlowReport {
    pub manifest: String,
    /// Keyframes measured, and keyframe–neighbour pairs among them.
    pub samples: usize,
    pub pairs: usize,
    pub pixels: usize,
    pub at_width: u32,
    pub median_px: f64,
    pub p10_px: f64,
    pub p90_px: f64,
    /// Share of the pixels that move less than one pixel.
    pub below_1px: f64,
    /// Mean camera translation (m) and rotation angle (degrees) between a keyframe and a
    /// neighbour.
    pub mean_translation_m: f64,
    pub mean_rotation_deg: f64,
}

fn matrix(p: &[f64; 16]) -> Tensor {
    Tensor::from_slice(p).view([4, 4])
}

/// The flow of up to `max_samples` keyframes of `manifest` (evenly spread), each pixel with
/// depth (the dense depth where the manifest has it, else the LiDAR's) moved into each neighbour
/// that has a pose; `at_width` rescales the pixels (default: the images' own width).
pub fn true_flow(
    path: &Path,
    manifest: &Manifest,
    at_width: Option<u32>,
    max_samples: usize,
) -> anyhow::Result<FlowReport> {
    let by_image: HashMap<&str, &Sample> = manifest.samples.iter().map(|s| (s.image.as_str(), s)).collect();
    let usable: Vec<&Sample> = manifest
        .samples
        .iter()
        .filter(|s| s.pose.is_some() && (s.dense_depth.is_some() || s.depth.is_some()))
        .collect();
    if usable.is_empty() {
        bail!("{}: no sample has both a pose and depth, so its flow is unknown", path.display());
    }
    let stride = usable.len().div_ceil(max_samples.max(1));
    let (mut flows, mut translations, mut rotations) =
        (Vec::<f32>::new(), Vec::<f64>::new(), Vec::<f64>::new());
    let (mut samples, mut pairs, mut width) = (0, 0, None);
    for s in usable.iter().step_by(stride) {
        let file = s.dense_depth.as_ref().or(s.depth.as_ref()).expect("filtered on depth");
        let (w, h, data) = md4all_dataset::depth_png::read(&manifest.resolve(file))
            .with_context(|| format!("{}: sample {}: reading {file}", path.display(), s.id))?;
        let depth = Tensor::from_slice(&data).view([1, 1, h as i64, w as i64]).to_kind(Kind::Double);
        let valid = depth.gt(0.0).view([1, h as i64, w as i64]);
        // The intrinsics are the image's; the depth map may have another size.
        let (sx, sy) = (w as f64 / s.width as f64, h as f64 / s.height as f64);
        let [fx, fy, cx, cy] = s.intrinsics;
        let k = intrinsics_matrix(&Tensor::from_slice(&[fx * sx, fy * sy, cx * sx, cy * sy]).view([1, 4]));
        let points = backproject(&depth, &k);
        let key = matrix(s.pose.as_ref().expect("filtered on pose"));
        let scale = at_width.map_or(1.0, |a| a as f64 / w as f64);
        width.get_or_insert(at_width.unwrap_or(w));
        let mut paired = false;
        for neighbour in [&s.prev, &s.next].into_iter().flatten() {
            let Some(other) = by_image.get(neighbour.as_str()).and_then(|o| o.pose) else { continue };
            // Key camera → neighbour camera: inv(P_neighbour)·P_key (camera-to-world poses).
            let m = matrix(&other).inverse().matmul(&key);
            translations.push(m.narrow(0, 0, 3).select(1, 3).norm().double_value(&[]));
            rotations.push(rotation_degrees(&m).double_value(&[]));
            let grid = project(&points, &k, &m.unsqueeze(0), h as i64, w as i64, 0.0);
            let f = (flow_magnitude(&grid) * scale).masked_select(&valid);
            let f = f.masked_select(&f.isfinite()).to_kind(Kind::Float);
            flows.extend(Vec::<f32>::try_from(&f)?);
            (pairs, paired) = (pairs + 1, true);
        }
        samples += usize::from(paired);
    }
    if flows.is_empty() {
        bail!("{}: no sample with depth has a neighbour with a pose in the manifest", path.display());
    }
    flows.sort_unstable_by(f32::total_cmp);
    let quantile = |q: f64| flows[((flows.len() - 1) as f64 * q).round() as usize] as f64;
    let below = flows.partition_point(|&f| f < 1.0) as f64 / flows.len() as f64;
    Ok(FlowReport {
        manifest: path.display().to_string(),
        samples,
        pairs,
        pixels: flows.len(),
        at_width: width.unwrap_or(0),
        median_px: quantile(0.5),
        p10_px: quantile(0.1),
        p90_px: quantile(0.9),
        below_1px: below,
        mean_translation_m: translations.iter().sum::<f64>() / translations.len() as f64,
        mean_rotation_deg: rotations.iter().sum::<f64>() / rotations.len() as f64,
    })
}
