//! `md4all-depth picture`: the comparison picture of the README — one row per condition, the
//! columns the input, each model's depth and the ground truth, every depth of a row coloured on
//! the ground truth's scale (inverse depth, near = bright). With median scaling, each prediction
//! is first multiplied by median(GT)/median(prediction) over the image's valid ground truth (the
//! eval's `gt` mode), so a model whose metric scale is off still shows its structure.
//!
//! The rows show the same place where the manifest has it in every condition (the synthetic
//! world: the same `sequence` and `frame`), otherwise the middle sample of each condition.
use crate::eval::{upsample_depth, GroundTruth, Predictor};
use crate::metrics::{image_metrics, EvalProtocol};
use anyhow::Context;
use md4all_dataset::augment::{self, Crop};
use md4all_dataset::manifest::{Manifest, Sample};
use md4all_dataset::Condition;
use md4all_runtime::images::{colorize_depth_scaled, colorize_depth_vmax, grid};
use tch::{Device, Tensor};

/// The sample of each condition a picture shows (conditions the manifest lacks are left out).
pub fn pick<'a>(manifest: &'a Manifest, conditions: &[Condition]) -> Vec<&'a Sample> {
    let of = |c: Condition| manifest.samples.iter().filter(move |s| s.condition == c);
    let Some(anchor) = conditions.iter().find_map(|c| {
        let all: Vec<&Sample> = of(*c).collect();
        all.get(all.len() / 2).copied()
    }) else {
        return Vec::new();
    };
    conditions
        .iter()
        .filter_map(|c| {
            of(*c).find(|s| s.sequence == anchor.sequence && s.frame == anchor.frame).or_else(|| {
                let all: Vec<&Sample> = of(*c).collect();
                all.get(all.len() / 2).copied()
            })
        })
        .collect()
}

/// `pred` multiplied by the eval's median ratio median(gt)/median(pred) over the valid ground
/// truth (0 < g < 80 m); unchanged when no pixel is valid.
pub fn median_scaled(pred: &[f32], gt: &[f32]) -> Vec<f32> {
    let ratio = image_metrics(pred, gt, &EvalProtocol::new(80.0, true)).and_then(|r| r.median_ratio);
    match ratio {
        Some(r) => pred.iter().map(|p| (f64::from(*p) * r) as f32).collect(),
        None => pred.to_vec(),
    }
}

/// The picture: rows = the picked samples, columns = input | each predictor's depth | ground
/// truth, at the ground truth's resolution; each prediction median-scaled to the ground truth
/// first when `median_scaling` is set.
pub fn comparison(
    predictors: &[Predictor],
    manifest: &Manifest,
    conditions: &[Condition],
    ground_truth: GroundTruth,
    median_scaling: bool,
) -> anyhow::Result<image::RgbImage> {
    let mut rows = Vec::new();
    for s in pick(manifest, conditions) {
        let (gw, gh, gt) = ground_truth
            .read(&manifest.root, s)?
            .with_context(|| format!("sample '{}' has no {ground_truth:?} ground truth", s.id))?;
        let input_path = manifest.resolve(&s.image);
        let input = image::open(&input_path)
            .with_context(|| format!("sample '{}': {}", s.id, input_path.display()))?
            .resize_exact(gw, gh, image::imageops::FilterType::Triangle)
            .into_rgb8();
        // Sparse ground truth grows to 2×2+ squares to be visible; the scale is the GT's.
        let dilate = if gt.iter().filter(|d| **d > 0.0).count() * 4 < gt.len() { 1 } else { 0 };
        let (gt_img, vmax) = colorize_depth_scaled(&gt, gw, gh, dilate);
        let mut row = vec![input];
        for p in predictors {
            let (h, w) = p.size();
            let (planar, _) = augment::load(&input_path, &Crop::default(), w, h)?;
            let x = Tensor::from_slice(&planar.data).view([1, 3, h as i64, w as i64]);
            let disp = p.disparity(&x, &[s.condition], false).to_device(Device::Cpu);
            let depth = upsample_depth(&disp.reciprocal(), gh as i64, gw as i64);
            let mut values: Vec<f32> = Vec::try_from(depth.flatten(0, -1))?;
            if median_scaling {
                values = median_scaled(&values, &gt);
            }
            row.push(colorize_depth_vmax(&values, gw, gh, 0, vmax));
        }
        row.push(gt_img);
        rows.push(row);
    }
    anyhow::ensure!(!rows.is_empty(), "the manifest has no sample of {conditions:?}");
    Ok(grid(&rows, 2))
}

#[cfg(test)]
mod tests {
    use super::median_scaled;

    #[test]
    fn median_scaling_multiplies_by_the_ratio_of_the_medians_over_valid_ground_truth() {
        // Valid GT (0 < g < 80): 10, 20, 30 → median 20; the predictions there: 1, 3, 2 →
        // median 2; ratio 10. The pixels without ground truth (0, 90) are scaled too.
        let gt = [10.0, 0.0, 20.0, 30.0, 90.0];
        let pred = [1.0, 5.0, 3.0, 2.0, 7.0];
        assert_eq!(median_scaled(&pred, &gt), vec![10.0, 50.0, 30.0, 20.0, 70.0]);
        // No valid ground truth: unchanged.
        assert_eq!(median_scaled(&pred, &[0.0; 5]), pred.to_vec());
    }
}
