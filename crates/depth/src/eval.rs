//! `md4all-depth eval`: the evaluation protocol of docs/design/depth.md §5 on a manifest with
//! ground truth — predict (test-time normalization by the condition label, or `dataset` statistics
//! when it is off), optional flip post-processing on inverse depth, bilinear (align corners)
//! upsampling of depth to the GT resolution, then [`crate::metrics`] per image and per condition
//! bucket, for every mode (raw, pp, gt = median-scaled, pp_gt) and cap (40/50/60/80 m).
use crate::metrics::{
    cap_key, image_metrics, mode_name, Aggregator, EvalProtocol, EvalReport, MedianRule, CAPS,
};
use crate::model::LoadedDepthNet;
use anyhow::Context;
use md4all_dataset::loader::{Loader, LoaderConfig};
use md4all_dataset::manifest::{Manifest, Sample};
use md4all_dataset::normalize::Normalization;
use md4all_dataset::Condition;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;
use tch::{Device, Tensor};

/// A trained depth net ready for inference at its training size.
pub struct Predictor {
    pub model: LoadedDepthNet,
    /// Test-time normalization by the condition label (on) or `dataset` statistics (off).
    pub normalization: Normalization,
    pub device: Device,
}

impl Predictor {
    pub fn new(model: LoadedDepthNet, test_time_normalization: bool, device: Device) -> Self {
        let normalization = if test_time_normalization {
            model.config.train.input_normalization()
        } else {
            Normalization::Dataset
        };
        Self { model, normalization, device }
    }

    /// With the normalization `mode` (the model's statistics) instead of the model's own; None:
    /// the model's own (what [`Predictor::new`] with test-time normalization on uses).
    pub fn with_mode(
        model: LoadedDepthNet,
        mode: Option<crate::config::NormalizationMode>,
        device: Device,
    ) -> Self {
        let mut train = model.config.train.clone();
        if let Some(m) = mode {
            train.normalization = m;
        }
        let normalization = train.input_normalization();
        Self { model, normalization, device }
    }

    /// The network input size (height, width).
    pub fn size(&self) -> (u32, u32) {
        (self.model.config.train.height, self.model.config.train.width)
    }

    /// Inverse depth at the model's finest output, optionally flip post-processed.
    /// Shapes: RGB in [0, 1] [B, 3, H, W] -> [B, 1, H, W] (AdaBins: [B, 1, H/2, W/2]).
    pub fn disparity(&self, rgb: &Tensor, conditions: &[Condition], post_process: bool) -> Tensor {
        let (d, pp) = self.disparities(rgb, conditions, post_process);
        pp.unwrap_or(d)
    }

    /// The raw disparity and (with `post_process`) its flip post-processed version, sharing the
    /// unflipped forward pass. Shapes: [B, 3, H, W] -> [B, 1, H, W] each.
    pub fn disparities(
        &self,
        rgb: &Tensor,
        conditions: &[Condition],
        post_process: bool,
    ) -> (Tensor, Option<Tensor>) {
        let x = self.normalization.apply_batch(rgb, conditions).to_device(self.device);
        tch::no_grad(|| {
            let net = &self.model.net;
            let d = net.disparity(&x);
            let pp = post_process.then(|| net.post_process(&d, &net.disparity(&x.flip([3])).flip([3])));
            (d, pp)
        })
    }
}

/// Depth [B, 1, h, w] to `height`×`width`, bilinear with align corners (docs/design/depth.md §5.1
/// step 3).
pub fn upsample_depth(depth: &Tensor, height: i64, width: i64) -> Tensor {
    depth.upsample_bilinear2d([height, width], true, None, None)
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalRun {
    pub report: EvalReport,
    pub seconds: f64,
    pub images_per_second: f64,
}

/// Which ground truth of a manifest's samples the metrics compare with.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum GroundTruth {
    /// `depth`: the sparse LiDAR-like map, as a real dataset gives it (in the synthetic world's
    /// rain, fog and snow it carries that condition's artifacts).
    #[default]
    Lidar,
    /// `dense_depth`: the exact dense depth (synthetic world only), the clean reference.
    Dense,
}

impl GroundTruth {
    /// The name on the command line and in pipeline files (`lidar`, `dense`).
    pub fn name(self) -> &'static str {
        match self {
            GroundTruth::Lidar => "lidar",
            GroundTruth::Dense => "dense",
        }
    }

    /// Reads this ground truth of `s` (metres, 0 = invalid; paths relative to `root`) as
    /// (width, height, depth); None when the sample has none.
    pub fn read(&self, root: &Path, s: &Sample) -> anyhow::Result<Option<(u32, u32, Vec<f32>)>> {
        let file = match self {
            GroundTruth::Lidar => &s.depth,
            GroundTruth::Dense => &s.dense_depth,
        };
        let Some(rel) = file else { return Ok(None) };
        let path = root.join(rel);
        let depth = md4all_dataset::depth_png::read(&path)
            .map_err(|e| anyhow::anyhow!("sample '{}': ground truth {}: {e}", s.id, path.display()))?;
        Ok(Some(depth))
    }
}

/// What a score is computed against: the ground truth and the median rule of median scaling.
/// `md4all-depth eval`, `curve` and `table --constant-depth` share these two options.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::Args, Serialize)]
pub struct Scoring {
    /// lidar (the samples' `depth`, as a real dataset gives it) or dense (`dense_depth`, the
    /// synthetic world's exact depth: clean in every condition).
    #[arg(long, value_enum, default_value = "lidar")]
    pub ground_truth: GroundTruth,
    /// The median of median scaling (the `gt` modes) for an even pixel count: lower (md4all's
    /// torch.median) or mean (numpy's).
    #[arg(long, value_enum, default_value = "lower")]
    pub median: MedianRule,
}

/// Evaluates `predictor` on every sample of `manifest` that has the ground truth of `scoring`,
/// median scaling by its rule (md4all: [`MedianRule::Lower`]).
pub fn evaluate(
    predictor: &Predictor,
    manifest: Manifest,
    name: &str,
    batch: usize,
    progress: bool,
    scoring: Scoring,
) -> anyhow::Result<EvalRun> {
    let Scoring { ground_truth, median } = scoring;
    let (h, w) = predictor.size();
    let samples: BTreeMap<String, md4all_dataset::manifest::Sample> =
        manifest.samples.iter().map(|s| (s.id.clone(), s.clone())).collect();
    let root = manifest.root.clone();
    let cfg = LoaderConfig {
        height: h,
        width: w,
        batch_size: batch.max(1),
        neighbours: false,
        depth: false,
        jitter: None,
        flip_probability: 0.0,
        noise: md4all_dataset::augment::NoiseConfig { probability: 0.0, ..Default::default() },
        mix: None,
        normalization: Normalization::None,
        shuffle: false,
        drop_last: false,
        ..LoaderConfig::default()
    };
    let loader = Loader::new(manifest, cfg, 0);
    let bar = md4all_runtime::logging::progress(loader.epoch_len() as u64, "eval");
    if !progress {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let t0 = std::time::Instant::now();
    let mut aggregators: BTreeMap<(String, String), Aggregator> = BTreeMap::new();
    let mut images = 0;
    for b in loader.epoch(0, 0) {
        let b = b?;
        let (raw, pp) = predictor.disparities(&b.frame(0, Device::Cpu), &b.condition, true);
        let (raw, pp) = (raw.to_device(Device::Cpu), pp.expect("post-processed").to_device(Device::Cpu));
        for (i, id) in b.ids.iter().enumerate() {
            let s = &samples[id];
            let condition = s.condition.to_string();
            let Some((gw, gh, gt)) = ground_truth.read(&root, s)? else { continue };
            images += 1;
            for (post, disp) in [(false, &raw), (true, &pp)] {
                let depth =
                    upsample_depth(&disp.get(i as i64).unsqueeze(0).reciprocal(), gh as i64, gw as i64);
                let pred: Vec<f32> = Vec::try_from(depth.flatten(0, -1)).context("depth to f32")?;
                for median_scaling in [false, true] {
                    for cap in CAPS {
                        let protocol = EvalProtocol::new(cap, median_scaling).with_median(median);
                        let key = (mode_name(post, median_scaling).to_string(), cap_key(cap));
                        let agg = aggregators.entry(key).or_default();
                        agg.add_result(&condition, image_metrics(&pred, &gt, &protocol).as_ref())
                    }
                }
            }
        }
        bar.inc(b.len() as u64);
    }
    bar.finish_and_clear();
    let mut results: BTreeMap<String, BTreeMap<String, BTreeMap<String, _>>> = BTreeMap::new();
    for ((mode, cap), agg) in aggregators {
        results.entry(mode).or_default().insert(cap, agg.finish());
    }
    let secs = t0.elapsed().as_secs_f64();
    Ok(EvalRun {
        report: EvalReport { model: name.to_string(), images, results },
        seconds: secs,
        images_per_second: images as f64 / secs.max(1e-9),
    })
}

/// Writes `<stem>.json` and `<stem>.md` (the per-condition table of every mode at `cap`).
pub fn write_report(run: &EvalRun, out_stem: &Path, cap: &str) -> anyhow::Result<()> {
    if let Some(dir) = out_stem.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let json = serde_json::to_string_pretty(run)?;
    let jp = out_stem.with_extension("json");
    md4all_runtime::fsutil::write_atomic(&jp, json.as_bytes())
        .with_context(|| format!("writing {}", jp.display()))?;
    let mut md = format!("# {} — {} images, cap {cap} m\n", run.report.model, run.report.images);
    for mode in crate::metrics::MODES {
        md.push_str(&format!("\n## mode `{mode}`\n\n"));
        md.push_str(&crate::metrics::markdown_conditions(&run.report, mode, cap));
    }
    let mp = out_stem.with_extension("md");
    md4all_runtime::fsutil::write_atomic(&mp, md.as_bytes())
        .with_context(|| format!("writing {}", mp.display()))?;
    Ok(())
}
