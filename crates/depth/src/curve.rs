//! `md4all-depth curve`: a run's test metrics over its training steps. Every checkpoint of the
//! run is evaluated (raw and median-scaled absRel, and the mean median ratio gt/prediction, per
//! condition) and set beside what the trainer logged around that step (the predicted translation
//! against the velocity target, the rotation, the automask share, the median flow), with the
//! score of a constant depth as the floor a model has to beat. It writes `STEM.json`, `STEM.md`
//! and `STEM.svg` (docs/experiments/metric-scale.md shows what it is for).
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use md4all_dataset::manifest::Manifest;
use serde::Serialize;

use crate::eval::{self, Predictor, Scoring};
use crate::metrics::{cap_key, image_metrics, Aggregator, BucketSummary, EvalProtocol};

/// The training scalars a curve point averages over the logged steps since the previous point.
pub const TRAIN_KEYS: [&str; 7] = [
    "train/translation_norm",
    "train/translation_target",
    "train/translation_forward_cos",
    "train/rotation_deg",
    "train/automask_share",
    "train/median_flow_px",
    "loss/photometric",
];

/// One condition bucket of one checkpoint.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct BucketPoint {
    pub images: usize,
    /// absRel without scaling (metric).
    pub abs_rel_raw: f64,
    /// absRel after per-image median scaling.
    pub abs_rel_scaled: f64,
    /// The mean per-image median ratio gt/prediction: 1 is metric, below 1 too far.
    pub median_ratio: Option<f64>,
}

/// One checkpoint: its step, its buckets and the training scalars logged up to it.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CurvePoint {
    pub step: u64,
    pub checkpoint: PathBuf,
    pub buckets: BTreeMap<String, BucketPoint>,
    /// The mean of each of [`TRAIN_KEYS`] over the records logged after the previous point and up
    /// to this step (the ones the run has).
    pub train: BTreeMap<String, f64>,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Curve {
    pub run: PathBuf,
    pub manifest: PathBuf,
    pub ground_truth: String,
    pub cap: String,
    /// The median-scaled absRel of a constant depth per bucket: what a flat disparity scores.
    pub constant_depth: BTreeMap<String, f64>,
    pub points: Vec<CurvePoint>,
}

/// The median-scaled metrics of a constant prediction on every sample of `manifest` with the
/// chosen ground truth, per bucket: median scaling turns any constant into each image's median
/// ground truth, so this is the floor below which a model has learned nothing about structure.
pub fn constant_depth(
    manifest: &Manifest,
    scoring: Scoring,
    cap: f32,
) -> anyhow::Result<BTreeMap<String, BucketSummary>> {
    let Scoring { ground_truth, median } = scoring;
    let protocol = EvalProtocol::new(cap, true).with_median(median);
    let mut agg = Aggregator::default();
    for s in &manifest.samples {
        let Some((_, _, gt)) = ground_truth.read(&manifest.root, s)? else { continue };
        let pred = vec![1.0f32; gt.len()];
        let condition = s.condition.to_string();
        agg.add_result(&condition, image_metrics(&pred, &gt, &protocol).as_ref())
    }
    Ok(agg.finish())
}

/// The means of [`TRAIN_KEYS`] per window `(after, up_to]` of steps, from a run's `metrics.jsonl`
/// (a missing file gives empty windows; a malformed line is an error naming it).
pub fn train_windows(metrics: &Path, steps: &[u64]) -> anyhow::Result<Vec<BTreeMap<String, f64>>> {
    let mut sums: Vec<BTreeMap<String, (f64, usize)>> = vec![BTreeMap::new(); steps.len()];
    if metrics.exists() {
        let text =
            std::fs::read_to_string(metrics).with_context(|| format!("reading {}", metrics.display()))?;
        for (n, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let v: serde_json::Value = serde_json::from_str(line)
                .with_context(|| format!("{}: line {}: not JSON", metrics.display(), n + 1))?;
            let Some(step) = v.get("step").and_then(|s| s.as_u64()) else { continue };
            // The first point whose step is at or after this record's, and after the previous one.
            let Some(i) = steps.iter().position(|&s| step <= s) else { continue };
            if i > 0 && step <= steps[i - 1] {
                continue;
            }
            for key in TRAIN_KEYS {
                if let Some(x) = v.get(key).and_then(|x| x.as_f64()) {
                    let e = sums[i].entry(key.to_string()).or_insert((0.0, 0));
                    e.0 += x;
                    e.1 += 1;
                }
            }
        }
    }
    Ok(sums.into_iter().map(|m| m.into_iter().map(|(k, (s, n))| (k, s / n as f64)).collect()).collect())
}

/// Options of [`curve`].
pub struct CurveOptions {
    pub scoring: Scoring,
    pub cap: f32,
    pub batch: usize,
    /// Evaluate every n-th checkpoint (the newest always).
    pub every: usize,
    pub device: tch::Device,
}

/// Evaluates the checkpoints of `run` on `manifest` (every `opts.every`-th and the newest, in
/// step order).
pub fn curve(run: &Path, manifest_path: &Path, opts: &CurveOptions) -> anyhow::Result<Curve> {
    let all = md4all_runtime::checkpoint::list_in(&run.join("checkpoints"));
    if all.is_empty() {
        anyhow::bail!(
            "{} holds no checkpoint: train first (md4all-depth train --run {})",
            run.display(),
            run.display()
        );
    }
    let every = opts.every.max(1);
    let last = all.len() - 1;
    let chosen: Vec<(u64, PathBuf)> = all
        .into_iter()
        .enumerate()
        .filter(|(i, _)| (i + 1) % every == 0 || *i == last)
        .map(|(_, c)| c)
        .collect();
    let manifest =
        Manifest::read(manifest_path).with_context(|| format!("reading {}", manifest_path.display()))?;
    let cap = cap_key(opts.cap);
    let constant = constant_depth(&manifest, opts.scoring, opts.cap)?
        .into_iter()
        .map(|(b, s)| (b, s.metrics.abs_rel))
        .collect();
    let steps: Vec<u64> = chosen.iter().map(|(s, _)| *s).collect();
    let windows = train_windows(&run.join("metrics.jsonl"), &steps)?;
    let bar = md4all_runtime::logging::progress(chosen.len() as u64, "checkpoints");
    let mut points = Vec::new();
    for ((step, ckpt), train) in chosen.into_iter().zip(windows) {
        let model = crate::model::LoadedDepthNet::load(&ckpt, opts.device)?;
        let predictor = Predictor::new(model, true, opts.device);
        let name = ckpt.display().to_string();
        let r = eval::evaluate(&predictor, manifest.clone(), &name, opts.batch, false, opts.scoring)
            .with_context(|| format!("evaluating {}", ckpt.display()))?
            .report;
        let mut buckets = BTreeMap::new();
        for bucket in crate::metrics::BUCKETS {
            let (Some(raw), Some(scaled)) = (r.summary("raw", &cap, bucket), r.summary("gt", &cap, bucket))
            else {
                continue;
            };
            buckets.insert(
                bucket.to_string(),
                BucketPoint {
                    images: raw.images,
                    abs_rel_raw: raw.metrics.abs_rel,
                    abs_rel_scaled: scaled.metrics.abs_rel,
                    median_ratio: scaled.median_ratio_mean,
                },
            );
        }
        points.push(CurvePoint { step, checkpoint: ckpt, buckets, train });
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(Curve {
        run: run.to_path_buf(),
        manifest: manifest_path.to_path_buf(),
        ground_truth: opts.scoring.ground_truth.name().to_string(),
        cap,
        constant_depth: constant,
        points,
    })
}

fn cell(v: Option<f64>, decimals: usize) -> String {
    v.map_or("–".to_string(), |x| format!("{x:.decimals$}"))
}

/// The curve of one bucket as a Markdown table, with the constant-depth score above it.
pub fn markdown(c: &Curve, bucket: &str) -> String {
    let mut md = format!(
        "# {} on {} ({} ground truth, cap {} m), {bucket}\n\nA constant depth scores median-scaled absRel {}.\n\n",
        c.run.display(),
        c.manifest.display(),
        c.ground_truth,
        c.cap,
        cell(c.constant_depth.get(bucket).copied(), 4)
    );
    md.push_str(
        "| step | absRel raw | absRel median-scaled | median ratio | translation (m) | target (m) | forward cos | rotation (°) | automask | median flow (px) |\n",
    );
    md.push_str("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n");
    for p in &c.points {
        let b = p.buckets.get(bucket);
        let t = |k: &str| p.train.get(k).copied();
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            p.step,
            cell(b.map(|b| b.abs_rel_raw), 4),
            cell(b.map(|b| b.abs_rel_scaled), 4),
            cell(b.and_then(|b| b.median_ratio), 3),
            cell(t("train/translation_norm"), 3),
            cell(t("train/translation_target"), 3),
            cell(t("train/translation_forward_cos"), 3),
            cell(t("train/rotation_deg"), 3),
            cell(t("train/automask_share"), 3),
            cell(t("train/median_flow_px"), 2),
        );
    }
    md
}

/// One line of a chart: its legend, colour, dash pattern and points.
pub struct Series {
    pub name: String,
    pub color: &'static str,
    pub dashed: bool,
    pub points: Vec<(f64, f64)>,
}

/// A "nice" tick spacing for a span: 1, 2 or 5 times a power of ten, about `n` ticks.
fn tick_step(span: f64, n: f64) -> f64 {
    let raw = (span / n).max(1e-12);
    let p = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * p).find(|&s| s >= raw).unwrap_or(10.0 * p)
}

/// An SVG line chart (560×260, at `origin`) of `series`, the y axis from 0 to the largest value
/// or to `y_cap`, where larger values are drawn on the top edge.
pub fn svg_chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    origin: (f64, f64),
    y_cap: Option<f64>,
) -> String {
    let (w, h) = (560.0, 260.0);
    let (left, right, top, bottom) = (56.0, 150.0, 28.0, 40.0);
    let (pw, ph) = (w - left - right, h - top - bottom);
    let xs = series.iter().flat_map(|s| s.points.iter().map(|p| p.0));
    let ys = series.iter().flat_map(|s| s.points.iter().map(|p| p.1));
    let x_max = xs.fold(1.0f64, f64::max);
    let y_max = ys.fold(0.0f64, f64::max).max(1e-6) * 1.05;
    let y_max = y_cap.map_or(y_max, |c| y_max.min(c));
    let (xt, yt) = (tick_step(x_max, 5.0), tick_step(y_max, 5.0));
    let x_end = (x_max / xt).ceil() * xt;
    let y_end = (y_max / yt).ceil() * yt;
    let px = |x: f64| left + pw * x / x_end;
    let py = |y: f64| top + ph * (1.0 - y / y_end);
    let mut s = format!(
        "<g transform=\"translate({} {})\" font-family=\"sans-serif\" font-size=\"11\">\n",
        origin.0, origin.1
    );
    let _ = writeln!(s, "<text x=\"{left}\" y=\"16\" font-size=\"13\">{}</text>", escape(title));
    let _ = writeln!(
        s,
        "<rect x=\"{left}\" y=\"{top}\" width=\"{pw}\" height=\"{ph}\" fill=\"none\" stroke=\"#888\"/>"
    );
    let mut x = 0.0;
    while x <= x_end + 1e-9 {
        let _ = writeln!(s, "<line x1=\"{0:.1}\" y1=\"{1}\" x2=\"{0:.1}\" y2=\"{2}\" stroke=\"#ddd\"/><text x=\"{0:.1}\" y=\"{3}\" text-anchor=\"middle\">{4}</text>", px(x), top, top + ph, top + ph + 14.0, trim(x));
        x += xt;
    }
    let mut y = 0.0;
    while y <= y_end + 1e-9 {
        let _ = writeln!(s, "<line x1=\"{0}\" y1=\"{1:.1}\" x2=\"{2}\" y2=\"{1:.1}\" stroke=\"#ddd\"/><text x=\"{3}\" y=\"{4:.1}\" text-anchor=\"end\">{5}</text>", left, py(y), left + pw, left - 4.0, py(y) + 4.0, trim(y));
        y += yt;
    }
    let _ = writeln!(
        s,
        "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">{}</text>",
        left + pw / 2.0,
        h - 6.0,
        escape(x_label)
    );
    let _ = writeln!(
        s,
        "<text transform=\"translate(14 {:.1}) rotate(-90)\" text-anchor=\"middle\">{}</text>",
        top + ph / 2.0,
        escape(y_label)
    );
    for (i, se) in series.iter().enumerate() {
        let pts: Vec<String> =
            se.points.iter().map(|&(x, y)| format!("{:.1},{:.1}", px(x), py(y.min(y_end)))).collect();
        let dash = if se.dashed { " stroke-dasharray=\"5 4\"" } else { "" };
        let _ = writeln!(
            s,
            "<polyline points=\"{}\" fill=\"none\" stroke=\"{}\" stroke-width=\"1.8\"{dash}/>",
            pts.join(" "),
            se.color
        );
        let ly = top + 12.0 + 16.0 * i as f64;
        let _ = writeln!(s, "<line x1=\"{0}\" y1=\"{1}\" x2=\"{2}\" y2=\"{1}\" stroke=\"{3}\" stroke-width=\"1.8\"{dash}/><text x=\"{4}\" y=\"{5}\">{6}</text>", left + pw + 8.0, ly, left + pw + 28.0, se.color, left + pw + 32.0, ly + 4.0, escape(&se.name));
    }
    s.push_str("</g>\n");
    s
}

fn trim(v: f64) -> String {
    let s = format!("{v:.3}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// Two stacked charts of one bucket: absRel raw and median-scaled with the constant-depth score;
/// and the predicted translation against its target with the median ratio.
pub fn svg(c: &Curve, bucket: &str) -> String {
    let series =
        |name: &str, color: &'static str, dashed: bool, f: &dyn Fn(&CurvePoint) -> Option<f64>| Series {
            name: name.to_string(),
            color,
            dashed,
            points: c.points.iter().filter_map(|p| f(p).map(|y| (p.step as f64, y))).collect(),
        };
    let mut top = vec![
        series("absRel raw", "#d62728", false, &|p| p.buckets.get(bucket).map(|b| b.abs_rel_raw)),
        series("median-scaled", "#1f77b4", false, &|p| p.buckets.get(bucket).map(|b| b.abs_rel_scaled)),
    ];
    if let Some(&k) = c.constant_depth.get(bucket) {
        let (first, last) = (c.points.first().map_or(0, |p| p.step), c.points.last().map_or(0, |p| p.step));
        top.push(Series {
            name: "constant depth".into(),
            color: "#7f7f7f",
            dashed: true,
            points: vec![(first as f64, k), (last as f64, k)],
        });
    }
    let bottom = vec![
        series("translation / target", "#2ca02c", false, &|p| {
            Some(p.train.get("train/translation_norm")? / p.train.get("train/translation_target")?)
        }),
        series("median ratio gt/pred", "#9467bd", false, &|p| p.buckets.get(bucket)?.median_ratio),
        Series {
            name: "1 (metric)".into(),
            color: "#7f7f7f",
            dashed: true,
            points: c
                .points
                .first()
                .zip(c.points.last())
                .map_or(vec![], |(a, b)| vec![(a.step as f64, 1.0), (b.step as f64, 1.0)]),
        },
    ];
    let mut s = String::from("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"560\" height=\"520\" viewBox=\"0 0 560 520\">\n<rect width=\"560\" height=\"520\" fill=\"white\"/>\n");
    let run = c.run.file_name().map_or(String::new(), |n| format!("{}: ", n.to_string_lossy()));
    s.push_str(&svg_chart(
        &format!("{run}{bucket} absRel ({}, {} m cap)", c.ground_truth, c.cap),
        "training step",
        "absRel (above 3 on the top edge)",
        &top,
        (0.0, 0.0),
        Some(3.0),
    ));
    s.push_str(&svg_chart(
        "scale: translation and depth",
        "training step",
        "ratio (above 3 on the top edge)",
        &bottom,
        (0.0, 260.0),
        Some(3.0),
    ));
    s.push_str("</svg>\n");
    s
}

/// Writes `STEM.json`, `STEM.md` and `STEM.svg` (the tables and charts of `bucket`).
pub fn write(c: &Curve, stem: &Path, bucket: &str) -> anyhow::Result<()> {
    if let Some(dir) = stem.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    for (ext, text) in
        [("json", serde_json::to_string_pretty(c)?), ("md", markdown(c, bucket)), ("svg", svg(c, bucket))]
    {
        let p = stem.with_extension(ext);
        md4all_runtime::fsutil::write_atomic(&p, text.as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::MedianRule;

    fn sample(id: &str, condition: &str, depth: &str) -> md4all_dataset::manifest::Sample {
        serde_json::from_value(serde_json::json!({
            "id": id, "sequence": "s", "frame": 0, "timestamp": 0.0, "condition": condition,
            "image": "unused.png", "width": 4, "height": 1, "intrinsics": [1.0, 1.0, 2.0, 0.5],
            "depth": depth,
        }))
        .unwrap()
    }

    #[test]
    fn a_constant_depth_scores_each_image_against_its_own_median() {
        let dir = tempfile::tempdir().unwrap();
        // Day: valid 2, 4, 8 m → median 4 → |4−2|/2, 0, |4−8|/8 → absRel 0.5. Night: valid 1, 3 m,
        // the lower middle value 1 → 0, 2/3 → absRel 1/3. All: the mean of the two images.
        md4all_dataset::depth_png::write(&dir.path().join("a.png"), 4, 1, &[2.0, 0.0, 4.0, 8.0]).unwrap();
        md4all_dataset::depth_png::write(&dir.path().join("b.png"), 4, 1, &[0.0, 1.0, 3.0, 0.0]).unwrap();
        let m = Manifest {
            root: dir.path().to_path_buf(),
            samples: vec![sample("a", "day-clear", "a.png"), sample("b", "night", "b.png")],
        };
        let c = constant_depth(&m, Scoring::default(), 80.0).unwrap();
        let abs_rel = |b: &str| c[b].metrics.abs_rel;
        assert!((abs_rel("day-clear") - 0.5).abs() < 1e-6, "{c:?}");
        assert!((abs_rel("night") - 1.0 / 3.0).abs() < 1e-6, "{c:?}");
        assert!((abs_rel("all") - (0.5 + 1.0 / 3.0) / 2.0).abs() < 1e-6, "{c:?}");
        // numpy's median of 1 and 3 is 2: |2−1|/1, |2−3|/3 → 2/3.
        let mean =
            constant_depth(&m, Scoring { median: MedianRule::Mean, ..Scoring::default() }, 80.0).unwrap();
        assert!((mean["night"].metrics.abs_rel - 2.0 / 3.0).abs() < 1e-6);
    }

    #[test]
    fn training_scalars_are_averaged_between_points() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        let lines = [
            r#"{"step":10,"train/translation_norm":0.1,"loss/photometric":0.5}"#,
            r#"{"step":20,"train/translation_norm":0.3}"#,
            r#"{"step":30,"train/translation_norm":1.0,"train/rotation_deg":2.0}"#,
            r#"{"step":40,"other":1.0}"#,
            r#"{"step":50,"train/translation_norm":2.0,"train/rotation_deg":4.0}"#,
            r#"{"step":60,"train/translation_norm":9.0}"#,
        ];
        std::fs::write(&p, lines.join("\n")).unwrap();
        let w = train_windows(&p, &[20, 50]).unwrap();
        assert_eq!(w.len(), 2);
        assert!((w[0]["train/translation_norm"] - 0.2).abs() < 1e-12);
        assert_eq!(w[0]["loss/photometric"], 0.5);
        assert!(!w[0].contains_key("train/rotation_deg"));
        assert!((w[1]["train/translation_norm"] - 1.5).abs() < 1e-12);
        assert_eq!(w[1]["train/rotation_deg"], 3.0);
        // No metrics file: empty windows; a broken line: an error naming it.
        assert!(train_windows(&dir.path().join("none.jsonl"), &[5]).unwrap()[0].is_empty());
        std::fs::write(&p, format!("{}\n{{broken\n", lines[0])).unwrap();
        let e = format!("{:#}", train_windows(&p, &[20]).unwrap_err());
        assert!(e.contains("metrics.jsonl: line 2"), "{e}");
    }

    #[test]
    fn ticks_are_one_two_or_five_times_a_power_of_ten() {
        assert_eq!(tick_step(550.0, 5.0), 200.0);
        assert_eq!(tick_step(2000.0, 5.0), 500.0);
        assert!((tick_step(0.9, 5.0) - 0.2).abs() < 1e-12);
        assert!((tick_step(1.2, 5.0) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn the_chart_maps_points_into_its_plot_area() {
        let s = Series {
            name: "a<b".into(),
            color: "#000",
            dashed: false,
            points: vec![(0.0, 0.0), (100.0, 1.0)],
        };
        let svg = svg_chart("t", "x", "y", &[s], (0.0, 0.0), None);
        // Plot area x 56..410, y 28..220; x ticks of 20 up to 100; the y axis to 1.05 × the
        // maximum, in ticks of 0.5 up to 1.5, so y = 1 sits a third below the top: 28 + 192/3.
        assert!(svg.contains("points=\"56.0,220.0 410.0,92.0\""), "{svg}");
        assert!(svg.contains("a&lt;b"), "{svg}");
        // Capped at 0.5 (ticks of 0.1): the point at 1 is drawn on the top edge.
        let s =
            Series { name: "c".into(), color: "#000", dashed: false, points: vec![(0.0, 0.0), (100.0, 1.0)] };
        let svg = svg_chart("t", "x", "y", &[s], (0.0, 0.0), Some(0.5));
        assert!(svg.contains("points=\"56.0,220.0 410.0,28.0\""), "{svg}");
    }
}
