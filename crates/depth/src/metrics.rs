//! Depth-evaluation metrics: the md4all protocol (docs/design/depth.md §5.1, steps 4-7).
//!
//! Per image: the valid mask min_depth < g < max_depth, optional per-image median scaling, the clamp
//! to [min_depth, max_depth], then Monodepth2's `compute_errors` (absRel, sqRel, RMSE, RMSElog,
//! δ1..δ3) with AdaBins' log10 and SILog. Per condition bucket: the mean over images. The report
//! holds every eval mode (raw, `pp`, `gt`, `pp_gt`) at every cap, because which mode md4all's tables
//! use is not published (docs/design/depth.md §5.2; <https://github.com/md4all/md4all/issues/8>,
//! <https://github.com/md4all/md4all/issues/27>).
//!
//! Pure Rust on plain slices, so the numbers can be checked without libtorch; sums are in f64.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// The condition buckets, in table order. An image belongs to `all` and to every other bucket whose
/// name is a substring of its condition label, so `night` includes `night-rain`
/// (docs/design/depth.md §5.3).
pub const BUCKETS: [&str; 7] = ["all", "day-clear", "night", "day-rain", "night-rain", "fog", "snow"];

/// The eval modes, as in md4all's CSV: raw (metric), flip post-processed, median-scaled ("gt"), both.
pub const MODES: [&str; 4] = ["raw", "pp", "gt", "pp_gt"];

/// The depth caps of the protocol, in metres (docs/design/depth.md §5.2).
pub const CAPS: [f32; 4] = [40.0, 50.0, 60.0, 80.0];

/// The name of an eval mode: `raw`, `pp` (flip post-processing, docs/design/depth.md §5.1 step 2),
/// `gt` (median scaling, step 5) or `pp_gt` (both).
pub fn mode_name(post_process: bool, median_scaling: bool) -> &'static str {
    match (post_process, median_scaling) {
        (false, false) => "raw",
        (true, false) => "pp",
        (false, true) => "gt",
        (true, true) => "pp_gt",
    }
}

/// An eval mode on the command line and in pipeline files (the keys of [`MODES`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
pub enum EvalMode {
    /// Metric depth, as the network predicts it.
    #[default]
    #[serde(rename = "raw")]
    #[value(name = "raw")]
    Raw,
    /// Flip post-processed.
    #[serde(rename = "pp")]
    #[value(name = "pp")]
    Pp,
    /// Median-scaled per image.
    #[serde(rename = "gt")]
    #[value(name = "gt")]
    Gt,
    /// Flip post-processed and median-scaled.
    #[serde(rename = "pp_gt")]
    #[value(name = "pp_gt")]
    PpGt,
}

impl EvalMode {
    /// The mode's key in [`EvalReport::results`].
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Raw => "raw",
            Self::Pp => "pp",
            Self::Gt => "gt",
            Self::PpGt => "pp_gt",
        }
    }
}

/// One of the protocol's depth caps ([`CAPS`]), e.g. `--cap 80`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cap(pub f32);

impl Cap {
    /// The cap's key in [`EvalReport::results`] ("80").
    pub fn key(self) -> String {
        cap_key(self.0)
    }
}

impl Default for Cap {
    fn default() -> Self {
        Self(80.0)
    }
}

impl std::str::FromStr for Cap {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        let caps = || CAPS.iter().map(|c| cap_key(*c)).collect::<Vec<_>>().join(", ");
        let m: f32 = s
            .trim()
            .parse()
            .map_err(|_| anyhow::anyhow!("cap '{s}': not a number of metres ({})", caps()))?;
        if !CAPS.contains(&m) {
            return Err(anyhow::anyhow!("cap '{s}': the protocol's caps are {} m", caps()));
        }
        Ok(Self(m))
    }
}

impl std::fmt::Display for Cap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.key())
    }
}

md4all_runtime::serialize_as_display!(Cap);

impl<'de> Deserialize<'de> for Cap {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Number(f32),
            Text(String),
        }
        match Raw::deserialize(d)? {
            Raw::Number(m) => m.to_string().parse(),
            Raw::Text(t) => t.parse(),
        }
        .map_err(serde::de::Error::custom)
    }
}

/// The key of a cap in [`EvalReport::results`]: the metres without a trailing `.0` ("80", "37.5").
pub fn cap_key(max_depth: f32) -> String {
    format!("{max_depth}")
}

/// Which value is the median of an even number of values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum MedianRule {
    /// md4all's `torch.median`: the lower of the two middle values.
    #[default]
    Lower,
    /// numpy's `median` (Monodepth2's evaluation): the mean of the two middle values.
    Mean,
}

/// The protocol's fixed numbers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalProtocol {
    /// GT at or below this is invalid; predictions are clamped up to it. Default 0.1 m.
    pub min_depth: f32,
    /// The cap: GT at or beyond it is invalid; predictions are clamped down to it (40, 50, 60, 80 m).
    pub max_depth: f32,
    /// Per-image median scaling, p ← p·median(g)/median(p) (docs/design/depth.md §5.1 step 5; the
    /// `gt` modes).
    pub median_scaling: bool,
    /// The median of median scaling. md4all: lower.
    #[serde(default)]
    pub median: MedianRule,
}

impl EvalProtocol {
    /// min_depth 0.1 m with the given cap and scaling, md4all's median.
    pub fn new(max_depth: f32, median_scaling: bool) -> Self {
        Self { min_depth: 0.1, max_depth, median_scaling, median: MedianRule::Lower }
    }

    /// The same protocol with another median rule.
    pub fn with_median(self, median: MedianRule) -> Self {
        Self { median, ..self }
    }

    /// nuScenes: 80 m cap, metric (docs/design/depth.md §5.2).
    pub fn nuscenes() -> Self {
        Self::new(80.0, false)
    }

    /// RobotCar: 50 m cap, metric (docs/design/depth.md §5.2).
    pub fn robotcar() -> Self {
        Self::new(50.0, false)
    }

    /// Whether the depth `g` is valid ground truth: min_depth < g < max_depth
    /// (docs/design/depth.md §5.1 step 4).
    /// NaN is invalid.
    pub fn is_valid_gt(&self, g: f32) -> bool {
        self.min_depth < g && g < self.max_depth
    }

    fn check(&self) {
        assert!(
            self.min_depth.is_finite()
                && self.max_depth.is_finite()
                && 0.0 < self.min_depth
                && self.min_depth < self.max_depth,
            "EvalProtocol needs 0 < min_depth < max_depth, both finite (got min_depth = {}, max_depth = {})",
            self.min_depth,
            self.max_depth
        );
    }
}

/// The per-image metrics of docs/design/depth.md §5.1 step 7 (δ as fractions in [0, 1], SILog
/// ×100 as AdaBins).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct DepthMetrics {
    /// absRel = mean(|g − p|/g)
    pub abs_rel: f64,
    /// sqRel = mean((g − p)²/g)
    pub sq_rel: f64,
    /// RMSE = √mean((g − p)²)
    pub rmse: f64,
    /// RMSElog = √mean((ln g − ln p)²)
    pub rmse_log: f64,
    /// δ1 = mean(max(g/p, p/g) < 1.25)
    pub a1: f64,
    /// δ2 = mean(max(g/p, p/g) < 1.25²)
    pub a2: f64,
    /// δ3 = mean(max(g/p, p/g) < 1.25³)
    pub a3: f64,
    /// log10 = mean|log₁₀ g − log₁₀ p| (AdaBins)
    pub log10: f64,
    /// SILog = 100·√(mean(e²) − mean(e)²), e = ln p − ln g (AdaBins)
    pub silog: f64,
}

impl DepthMetrics {
    fn to_array(self) -> [f64; 9] {
        [
            self.abs_rel,
            self.sq_rel,
            self.rmse,
            self.rmse_log,
            self.a1,
            self.a2,
            self.a3,
            self.log10,
            self.silog,
        ]
    }

    fn from_array(a: [f64; 9]) -> Self {
        let [abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3, log10, silog] = a;
        Self { abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3, log10, silog }
    }
}

/// The result of one image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageResult {
    pub metrics: DepthMetrics,
    /// Pixels inside the valid mask.
    pub valid_pixels: usize,
    /// median(g)/median(p) over the valid pixels, when median scaling is on.
    pub median_ratio: Option<f64>,
}

/// The metrics of one image (docs/design/depth.md §5.1 steps 4-7).
///
/// `pred` and `gt` are depths in metres of the same size (pred already upsampled to the GT
/// resolution, step 3), row-major; a GT of 0 means no measurement.
///
/// 4. Valid mask: min_depth < g < max_depth.
/// 5. If `median_scaling`: p ← p·median(g)/median(p) over the valid pixels, on the unclamped
///    prediction (the ratio is reported). For an even count the median is the lower middle value
///    (md4all's `torch.median`) or the mean of the two ([`MedianRule`]).
/// 6. Clamp p to [min_depth, max_depth].
/// 7. The metrics of [`DepthMetrics`] (Monodepth2's `compute_errors`, AdaBins' log10 and SILog).
///
/// Non-finite predictions get AdaBins' cleanup before step 5 (docs/design/depth.md §5.1 step 5):
/// NaN → min_depth, +∞ → max_depth, −∞ → min_depth, so one bad pixel cannot turn a bucket's mean
/// into NaN.
///
/// Returns `None` when no pixel is valid (the image is skipped, step 4).
///
/// # Panics
/// If the sizes differ, the protocol is not 0 < min_depth < max_depth, or median scaling meets a
/// median prediction that is not positive (depth, not disparity or log-depth, is expected).
pub fn image_metrics(pred: &[f32], gt: &[f32], protocol: &EvalProtocol) -> Option<ImageResult> {
    assert_eq!(
        pred.len(),
        gt.len(),
        "image_metrics: the prediction has {} pixels but the GT has {}; upsample the prediction to the \
         GT resolution first (docs/design/depth.md §5.1 step 3)",
        pred.len(),
        gt.len()
    );
    protocol.check();
    let min_depth = f64::from(protocol.min_depth);
    let max_depth = f64::from(protocol.max_depth);

    let (mut valid_gt, mut valid_pred) = (Vec::new(), Vec::new());
    for (&p, &g) in pred.iter().zip(gt) {
        if protocol.is_valid_gt(g) {
            valid_gt.push(f64::from(g));
            valid_pred.push(clean_prediction(f64::from(p), min_depth, max_depth));
        }
    }
    if valid_gt.is_empty() {
        return None;
    }

    let median_ratio = protocol.median_scaling.then(|| {
        // median() reorders its input, so it works on copies: the pairs (g, p) must stay aligned.
        let median_gt = median_by(&mut valid_gt.clone(), protocol.median);
        let median_pred = median_by(&mut valid_pred.clone(), protocol.median);
        assert!(
            median_pred > 0.0,
            "image_metrics: median scaling needs a positive depth prediction, but the median over the \
             {} valid pixels is {median_pred}",
            valid_pred.len()
        );
        median_gt / median_pred
    });
    for p in &mut valid_pred {
        if let Some(ratio) = median_ratio {
            *p *= ratio;
        }
        *p = p.clamp(min_depth, max_depth);
    }

    Some(ImageResult {
        metrics: compute_errors(&valid_gt, &valid_pred),
        valid_pixels: valid_gt.len(),
        median_ratio,
    })
}

/// AdaBins' cleanup (docs/design/depth.md §5.1 step 5): NaN → min_depth, ±∞ → the nearer bound.
fn clean_prediction(p: f64, min_depth: f64, max_depth: f64) -> f64 {
    if p.is_nan() {
        min_depth
    } else if p.is_infinite() {
        if p > 0.0 {
            max_depth
        } else {
            min_depth
        }
    } else {
        p
    }
}

/// The standard median, as numpy.median: the middle value, or for an even count the mean of the two
/// middle values. Reorders `values` (selection, not a full sort).
///
/// # Panics
/// On an empty slice.
pub fn median(values: &mut [f64]) -> f64 {
    median_by(values, MedianRule::Mean)
}

/// The median by `rule`: for an even count the lower middle value (torch.median) or the mean of
/// the two middle values (numpy.median). Reorders `values`.
///
/// # Panics
/// On an empty slice.
pub fn median_by(values: &mut [f64], rule: MedianRule) -> f64 {
    assert!(!values.is_empty(), "median of an empty set of values");
    let n = values.len();
    if rule == MedianRule::Lower {
        return *values.select_nth_unstable_by((n - 1) / 2, f64::total_cmp).1;
    }
    let (lower, &mut upper_middle, _) = values.select_nth_unstable_by(n / 2, f64::total_cmp);
    if n % 2 == 1 {
        upper_middle
    } else {
        // After the selection, the lower middle value is the largest of the lower part.
        let lower_middle = lower.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        (lower_middle + upper_middle) / 2.0
    }
}

/// docs/design/depth.md §5.1 step 7 on paired valid depths, both > 0: Monodepth2's `compute_errors`
/// (`evaluate_depth.py`) and AdaBins' log10 and SILog (`utils.py`), in one pass with f64 sums.
fn compute_errors(gt: &[f64], pred: &[f64]) -> DepthMetrics {
    debug_assert_eq!(gt.len(), pred.len());
    let [mut abs_rel, mut sq_rel, mut sq, mut log_error, mut log_sq, mut log10] = [0.0f64; 6];
    let [mut a1, mut a2, mut a3] = [0usize; 3];
    for (&g, &p) in gt.iter().zip(pred) {
        let diff = g - p;
        abs_rel += diff.abs() / g;
        sq_rel += diff * diff / g;
        sq += diff * diff;
        // e = ln p − ln g: RMSElog uses e², SILog both e and e².
        let e = p.ln() - g.ln();
        log_error += e;
        log_sq += e * e;
        log10 += (g.log10() - p.log10()).abs();
        let thresh = (g / p).max(p / g);
        a1 += usize::from(thresh < 1.25);
        a2 += usize::from(thresh < 1.25 * 1.25);
        a3 += usize::from(thresh < 1.25 * 1.25 * 1.25);
    }
    let n = gt.len() as f64;
    let mean_log_error = log_error / n;
    DepthMetrics {
        abs_rel: abs_rel / n,
        sq_rel: sq_rel / n,
        rmse: (sq / n).sqrt(),
        rmse_log: (log_sq / n).sqrt(),
        a1: a1 as f64 / n,
        a2: a2 as f64 / n,
        a3: a3 as f64 / n,
        log10: log10 / n,
        // A constant log error gives mean(e²) − mean(e)² = 0 up to rounding, which may fall just below
        // zero; max(0) keeps SILog at 0 instead of NaN (no NaN from the metrics,
        // docs/design/depth.md §2.8).
        silog: 100.0 * (log_sq / n - mean_log_error * mean_log_error).max(0.0).sqrt(),
    }
}

/// One bucket of a report: the mean over its evaluated images (docs/design/depth.md §5.1 step 7).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct BucketSummary {
    /// Images evaluated (with at least one valid pixel).
    pub images: usize,
    /// Images skipped because no pixel was valid.
    pub skipped: usize,
    /// The mean over the evaluated images of each per-image metric.
    pub metrics: DepthMetrics,
    /// The mean of the per-image median ratios (median-scaled modes only).
    pub median_ratio_mean: Option<f64>,
    /// The population standard deviation (as numpy.std) of the per-image median ratios.
    pub median_ratio_std: Option<f64>,
}

#[derive(Default)]
struct BucketSums {
    images: usize,
    skipped: usize,
    metric_sums: [f64; 9],
    median_ratios: Vec<f64>,
}

/// Collects per-image results into the condition buckets of [`BUCKETS`].
#[derive(Default)]
pub struct Aggregator {
    buckets: BTreeMap<&'static str, BucketSums>,
}

impl Aggregator {
    /// The buckets an image with this condition label belongs to: `all`, and every other bucket
    /// whose name is a substring of the label (so "night-rain" is in `night` and `night-rain`).
    pub fn buckets_of(condition: &str) -> impl Iterator<Item = &'static str> + '_ {
        BUCKETS.into_iter().filter(move |&bucket| bucket == "all" || condition.contains(bucket))
    }

    /// Adds an evaluated image with its condition label ("day-clear", "night-rain", ...).
    pub fn add(&mut self, condition: &str, result: &ImageResult) {
        let metrics = result.metrics.to_array();
        for bucket in Self::buckets_of(condition) {
            let sums = self.buckets.entry(bucket).or_default();
            sums.images += 1;
            for (sum, value) in sums.metric_sums.iter_mut().zip(metrics) {
                *sum += value;
            }
            sums.median_ratios.extend(result.median_ratio);
        }
    }

    /// Adds what [`image_metrics`] gave for an image: its result, or a skipped image for `None`.
    pub fn add_result(&mut self, condition: &str, result: Option<&ImageResult>) {
        match result {
            Some(r) => self.add(condition, r),
            None => self.add_skipped(condition),
        }
    }

    /// Counts an image skipped because no pixel was valid ([`image_metrics`] returned `None`).
    pub fn add_skipped(&mut self, condition: &str) {
        for bucket in Self::buckets_of(condition) {
            self.buckets.entry(bucket).or_default().skipped += 1;
        }
    }

    /// The summary of each bucket with at least one evaluated image. Buckets without one are left
    /// out, including those with skipped images only (their mean is undefined); those skipped
    /// images still count in `all`.
    pub fn finish(self) -> BTreeMap<String, BucketSummary> {
        self.buckets
            .into_iter()
            .filter(|(_, sums)| sums.images > 0)
            .map(|(bucket, sums)| {
                let n = sums.images as f64;
                let (median_ratio_mean, median_ratio_std) = mean_and_std(&sums.median_ratios).unzip();
                let summary = BucketSummary {
                    images: sums.images,
                    skipped: sums.skipped,
                    metrics: DepthMetrics::from_array(sums.metric_sums.map(|sum| sum / n)),
                    median_ratio_mean,
                    median_ratio_std,
                };
                (bucket.to_string(), summary)
            })
            .collect()
    }
}

/// The mean and the population standard deviation (ddof 0, as numpy.std), two-pass.
fn mean_and_std(values: &[f64]) -> Option<(f64, f64)> {
    if values.is_empty() {
        return None;
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let variance = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    Some((mean, variance.sqrt()))
}

/// An eval report: every mode at every cap (docs/design/depth.md §5.2, §6.8).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct EvalReport {
    pub model: String,
    /// Images in the eval split (evaluated and skipped).
    pub images: usize,
    /// mode ("raw", "pp", "gt", "pp_gt") -> cap in metres as a string ("40", "50", "60", "80", see
    /// [`cap_key`]) -> bucket -> summary
    pub results: BTreeMap<String, BTreeMap<String, BTreeMap<String, BucketSummary>>>,
}

impl EvalReport {
    /// The summary of one bucket at one mode and cap, if the report has it.
    pub fn summary(&self, mode: &str, cap: &str, bucket: &str) -> Option<&BucketSummary> {
        self.results.get(mode)?.get(cap)?.get(bucket)
    }
}

/// An error metric with 4 decimals (RMSE: 3), as the paper's tables.
fn error_cell(value: f64, decimals: usize) -> String {
    format!("{value:.decimals$}")
}

/// A δ fraction in percent with 2 decimals, as the paper's tables.
fn delta_cell(fraction: f64) -> String {
    format!("{:.2}", 100.0 * fraction)
}

/// Markdown: one table for one mode and cap; rows are the buckets present, in [`BUCKETS`] order.
/// Columns | condition | images | absRel | sqRel | RMSE | RMSElog | δ1 | δ2 | δ3 |; errors with 4
/// decimals (RMSE 3), δ in percent with 2, as the paper's tables. A report without results for this
/// mode and cap gives the header and no rows.
pub fn markdown_conditions(report: &EvalReport, mode: &str, cap: &str) -> String {
    let header = ["condition", "images", "absRel", "sqRel", "RMSE", "RMSElog", "δ1", "δ2", "δ3"];
    let mut table = markdown_header(&header.map(String::from));
    for bucket in BUCKETS {
        let Some(summary) = report.summary(mode, cap, bucket) else { continue };
        let m = &summary.metrics;
        let cells = [
            bucket.to_string(),
            summary.images.to_string(),
            error_cell(m.abs_rel, 4),
            error_cell(m.sq_rel, 4),
            error_cell(m.rmse, 3),
            error_cell(m.rmse_log, 4),
            delta_cell(m.a1),
            delta_cell(m.a2),
            delta_cell(m.a3),
        ];
        table.push_str(&markdown_row(&cells));
    }
    table
}

/// Markdown in the paper's comparison shape: one row per method, and for each of `conditions`
/// the columns absRel | RMSE | δ1. A method without that mode, cap or condition gets "–" in
/// those cells. A row holds one or several runs (training seeds): a row of one run prints its
/// numbers; a row of several prints `mean ± sd` per cell (the sample standard deviation, n − 1),
/// over the runs that have that condition, and its name gains `(n = k)`. A cell that only some
/// of the row's runs have is marked with the count it is over (`0.1234 ± 0.0100 (2)`).
pub fn markdown_comparison(
    rows: &[(&str, Vec<&EvalReport>)],
    mode: &str,
    cap: &str,
    conditions: &[&str],
) -> String {
    let mut header = vec!["method".to_string()];
    for condition in conditions {
        header.extend(["absRel", "RMSE", "δ1"].map(|metric| format!("{condition} {metric}")));
    }
    let mut table = markdown_header(&header);
    for (method, reports) in rows {
        let mut cells = vec![if reports.len() > 1 {
            format!("{method} (n = {})", reports.len())
        } else {
            method.to_string()
        }];
        for condition in conditions {
            let found: Vec<&DepthMetrics> =
                reports.iter().filter_map(|r| r.summary(mode, cap, condition)).map(|s| &s.metrics).collect();
            if found.is_empty() {
                cells.extend(["–", "–", "–"].map(String::from));
                continue;
            }
            let partial = (found.len() < reports.len()).then(|| format!(" ({})", found.len()));
            let cell = |values: Vec<f64>, scale: f64, decimals: usize| {
                let mut c = spread_cell(&values, scale, decimals);
                c.push_str(partial.as_deref().unwrap_or(""));
                c
            };
            cells.push(cell(found.iter().map(|m| m.abs_rel).collect(), 1.0, 4));
            cells.push(cell(found.iter().map(|m| m.rmse).collect(), 1.0, 3));
            cells.push(cell(found.iter().map(|m| m.a1).collect(), 100.0, 2));
        }
        table.push_str(&markdown_row(&cells));
    }
    table
}

/// One value as it is; several as `mean ± sd` (sample standard deviation), each times `scale`.
fn spread_cell(values: &[f64], scale: f64, decimals: usize) -> String {
    let (mean, sd) = mean_sd(values);
    match sd {
        None => format!("{:.decimals$}", scale * mean),
        Some(sd) => format!("{:.decimals$} ± {:.decimals$}", scale * mean, scale * sd),
    }
}

/// The mean, and the sample standard deviation (n − 1) where there are at least two values.
pub fn mean_sd(values: &[f64]) -> (f64, Option<f64>) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    if values.len() < 2 {
        return (mean, None);
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, Some(var.sqrt()))
}

/// The header row and the alignment row: the first column left, the numbers right.
fn markdown_header(names: &[String]) -> String {
    let alignment: Vec<String> =
        (0..names.len()).map(|i| if i == 0 { "---" } else { "---:" }.to_string()).collect();
    markdown_row(names) + &markdown_row(&alignment)
}

fn markdown_row(cells: &[String]) -> String {
    format!("| {} |\n", cells.join(" | "))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assert_close(actual: f64, expected: f64, what: &str) {
        let tolerance = 1e-6 * expected.abs().max(actual.abs()) + 1e-12;
        assert!((actual - expected).abs() <= tolerance, "{what}: got {actual}, expected {expected}");
    }

    fn assert_metrics_close(actual: &DepthMetrics, expected: &DepthMetrics, what: &str) {
        let names = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "log10", "silog"];
        for ((name, a), e) in names.iter().zip(actual.to_array()).zip(expected.to_array()) {
            assert_close(a, e, &format!("{what} {name}"));
        }
    }

    /// The 2×3 example worked by hand. Cap 80, min_depth 0.1:
    ///   gt   = [2, 0, 4,  10, 100,  50]
    ///   pred = [1, 7, 4,  20,   3, 100]
    /// Pixel 1 (g = 0) and pixel 4 (g = 100 ≥ 80) are invalid; the pairs (g, p) are
    /// (2, 1), (4, 4), (10, 20), (50, 100 → clamped to 80).
    const GT: [f32; 6] = [2.0, 0.0, 4.0, 10.0, 100.0, 50.0];
    const PRED: [f32; 6] = [1.0, 7.0, 4.0, 20.0, 3.0, 100.0];

    #[test]
    fn hand_worked_raw() {
        let result = image_metrics(&PRED, &GT, &EvalProtocol::new(80.0, false)).unwrap();
        assert_eq!(result.valid_pixels, 4);
        assert_eq!(result.median_ratio, None);
        let m = result.metrics;
        let ln2 = 2f64.ln();
        // absRel: (1/2 + 0 + 10/10 + 30/50)/4 = 2.1/4 = 0.525
        assert_close(m.abs_rel, 0.525, "abs_rel");
        // sqRel: (1/2 + 0 + 100/10 + 900/50)/4 = 28.5/4 = 7.125
        assert_close(m.sq_rel, 7.125, "sq_rel");
        // RMSE: √((1 + 0 + 100 + 900)/4) = √250.25 ≈ 15.81929
        assert_close(m.rmse, 250.25f64.sqrt(), "rmse");
        // ln g − ln p = ln 2, 0, −ln 2, ln 0.625; RMSElog = √((2 ln²2 + ln²0.625)/4) ≈ 0.543555
        let mean_sq = (2.0 * ln2 * ln2 + 0.625f64.ln().powi(2)) / 4.0;
        assert_close(m.rmse_log, mean_sq.sqrt(), "rmse_log");
        assert_close(m.rmse_log, 0.543555, "rmse_log by hand");
        // max(g/p, p/g) = 2, 1, 2, 1.6: δ1 (< 1.25) = 1/4, δ2 (< 1.5625) = 1/4, δ3 (< 1.953125) = 2/4
        assert_eq!((m.a1, m.a2, m.a3), (0.25, 0.25, 0.5));
        // log10: (log 2 + 0 + log 2 + log 1.6)/4 ≈ (0.30103·2 + 0.20412)/4 ≈ 0.201545
        assert_close(m.log10, (2.0 * 2f64.log10() + 1.6f64.log10()) / 4.0, "log10");
        assert_close(m.log10, 0.2015449, "log10 by hand");
        // e = ln p − ln g = −ln 2, 0, ln 2, ln 1.6: mean(e) = ln 1.6/4 ≈ 0.117501, mean(e²) as
        // above ≈ 0.295452; SILog = 100·√(0.295452 − 0.013806) ≈ 53.0704
        let mean_e = 1.6f64.ln() / 4.0;
        assert_close(m.silog, 100.0 * (mean_sq - mean_e * mean_e).sqrt(), "silog");
        assert!((m.silog - 53.0704).abs() < 1e-3, "silog by hand: {}", m.silog);
    }

    #[test]
    fn hand_worked_median_scaled() {
        let protocol = EvalProtocol::new(80.0, true).with_median(MedianRule::Mean);
        let result = image_metrics(&PRED, &GT, &protocol).unwrap();
        // The median uses the unclamped prediction: median(2, 4, 10, 50) = (4 + 10)/2 = 7 and
        // median(1, 4, 20, 100) = (4 + 20)/2 = 12, so the ratio is 7/12.
        assert_close(result.median_ratio.unwrap(), 7.0 / 12.0, "median_ratio");
        // p = 7/12, 7/3, 35/3, 175/3 (all inside [0.1, 80], no clamp).
        // absRel: (17/24 + 5/12 + 1/6 + 1/6)/4 = (35/24)/4 = 35/96 ≈ 0.364583
        let m = result.metrics;
        assert_close(m.abs_rel, 35.0 / 96.0, "abs_rel");
        // max(g/p, p/g) = 24/7, 12/7, 7/6, 7/6: δ1 = δ2 = 2/4 (12/7 ≈ 1.714 > 1.5625), δ3 = 3/4
        assert_eq!((m.a1, m.a2, m.a3), (0.5, 0.5, 0.75));
    }

    #[test]
    fn median_is_numpys() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&mut [5.0]), 5.0);
        assert_eq!(median(&mut [9.0, 9.0, 1.0, 1.0, 5.0, 7.0]), 6.0);
    }

    #[test]
    fn lower_median_is_torchs() {
        // torch.median([4, 1, 3, 2]) = 2, torch.median([9, 9, 1, 1, 5, 7]) = 5: the lower middle.
        assert_eq!(median_by(&mut [4.0, 1.0, 3.0, 2.0], MedianRule::Lower), 2.0);
        assert_eq!(median_by(&mut [9.0, 9.0, 1.0, 1.0, 5.0, 7.0], MedianRule::Lower), 5.0);
        assert_eq!(median_by(&mut [3.0, 1.0, 2.0], MedianRule::Lower), 2.0);
        assert_eq!(median_by(&mut [5.0], MedianRule::Lower), 5.0);
        // Median scaling by the lower medians: gt (1, 4, 20, 100) → 4, pred (2, 4, 10, 50) → 4.
        let gt = [1.0f32, 4.0, 20.0, 100.0];
        let pred = [2.0f32, 4.0, 10.0, 50.0];
        let r = image_metrics(&pred, &gt, &EvalProtocol::new(200.0, true)).unwrap();
        assert_close(r.median_ratio.unwrap(), 1.0, "lower ratio");
        let r = image_metrics(&pred, &gt, &EvalProtocol::new(200.0, true).with_median(MedianRule::Mean));
        assert_close(r.unwrap().median_ratio.unwrap(), 12.0 / 7.0, "mean ratio");
    }

    #[derive(Deserialize)]
    struct Fixture {
        min_depth: f64,
        height: usize,
        width: usize,
        images: Vec<FixtureImage>,
        cases: Vec<FixtureCase>,
    }

    #[derive(Deserialize)]
    struct FixtureImage {
        condition: String,
        gt: Vec<serde_json::Value>,
        pred: Vec<serde_json::Value>,
    }

    #[derive(Deserialize)]
    struct FixtureCase {
        max_depth: f32,
        median_scaling: bool,
        /// "mean" (numpy) or "lower" (torch.median).
        median: String,
        per_image: Vec<Option<FixtureResult>>,
        mean: DepthMetrics,
        median_ratio_mean: Option<f64>,
        median_ratio_std: Option<f64>,
    }

    #[derive(Deserialize)]
    struct FixtureResult {
        valid_pixels: usize,
        median_ratio: Option<f64>,
        metrics: DepthMetrics,
    }

    /// A fixture value: a number, or "nan" / "inf" / "-inf" (JSON has no non-finite numbers).
    fn fixture_f32(value: &serde_json::Value) -> f32 {
        match value {
            serde_json::Value::Number(n) => n.as_f64().unwrap() as f32,
            serde_json::Value::String(s) => s.parse().unwrap_or_else(|_| panic!("bad fixture value {s:?}")),
            other => panic!("bad fixture value {other}"),
        }
    }

    /// Against numpy: Monodepth2's `compute_errors` + AdaBins' log10/SILog with the protocol's
    /// mask, median and clamp, on 4 random 7×9 images at caps 40 and 80, with and without median
    /// scaling (scripts/fixtures/depth_metrics.py).
    #[test]
    fn matches_numpy_fixture() {
        let fixture: Fixture = serde_json::from_str(include_str!("../tests/fixtures/metrics.json")).unwrap();
        assert_eq!(fixture.min_depth, f64::from(0.1f32));
        assert_eq!(fixture.cases.len(), 6);
        let images: Vec<(Vec<f32>, Vec<f32>)> = fixture
            .images
            .iter()
            .map(|im| (im.pred.iter().map(fixture_f32).collect(), im.gt.iter().map(fixture_f32).collect()))
            .collect();
        assert!(images.iter().any(|(pred, _)| pred.iter().any(|p| p.is_nan())), "fixture lacks a NaN");
        for case in &fixture.cases {
            let rule = match case.median.as_str() {
                "lower" => MedianRule::Lower,
                "mean" => MedianRule::Mean,
                other => panic!("fixture median rule {other}"),
            };
            let protocol = EvalProtocol::new(case.max_depth, case.median_scaling).with_median(rule);
            let mut aggregator = Aggregator::default();
            for (i, ((pred, gt), expected)) in images.iter().zip(&case.per_image).enumerate() {
                assert_eq!(pred.len(), fixture.height * fixture.width);
                let what = format!("cap {} median {} image {i}", case.max_depth, case.median_scaling);
                let result = image_metrics(pred, gt, &protocol);
                let (Some(result), Some(expected)) = (result, expected) else {
                    assert_eq!(result.is_none(), expected.is_none(), "{what}: validity");
                    continue;
                };
                assert_eq!(result.valid_pixels, expected.valid_pixels, "{what}: valid pixels");
                assert_eq!(result.median_ratio.is_some(), expected.median_ratio.is_some(), "{what}");
                if let (Some(a), Some(e)) = (result.median_ratio, expected.median_ratio) {
                    assert_close(a, e, &format!("{what} median_ratio"));
                }
                assert_metrics_close(&result.metrics, &expected.metrics, &what);
                aggregator.add(&fixture.images[i].condition, &result);
            }
            let summaries = aggregator.finish();
            let all = &summaries["all"];
            let what = format!("cap {} median {} mean", case.max_depth, case.median_scaling);
            assert_eq!(all.images, images.len());
            assert_metrics_close(&all.metrics, &case.mean, &what);
            assert_eq!(all.median_ratio_mean.is_some(), case.median_ratio_mean.is_some(), "{what}");
            if let (Some(a), Some(e)) = (all.median_ratio_mean, case.median_ratio_mean) {
                assert_close(a, e, &format!("{what} median_ratio_mean"));
            }
            if let (Some(a), Some(e)) = (all.median_ratio_std, case.median_ratio_std) {
                assert_close(a, e, &format!("{what} median_ratio_std"));
            }
        }
    }

    fn perfect_gt() -> Vec<f32> {
        vec![1.0, 0.0, 2.5, 7.0, 30.0, 0.0, 12.0, 79.0, 95.0, 0.05, 4.0, 16.0]
    }

    fn report_with(
        model: &str,
        mode: &str,
        cap: &str,
        summaries: BTreeMap<String, BucketSummary>,
    ) -> EvalReport {
        let images = summaries.get("all").map_or(0, |s| s.images + s.skipped);
        let results = BTreeMap::from([(mode.to_string(), BTreeMap::from([(cap.to_string(), summaries)]))]);
        EvalReport { model: model.to_string(), images, results }
    }

    #[test]
    fn perfect_prediction_has_no_error() {
        let gt = perfect_gt();
        let result = image_metrics(&gt, &gt, &EvalProtocol::nuscenes()).unwrap();
        // 0, 0, 95 (≥ 80) and 0.05 (≤ 0.1) are invalid.
        assert_eq!(result.valid_pixels, 8);
        let expected = DepthMetrics { a1: 1.0, a2: 1.0, a3: 1.0, ..DepthMetrics::default() };
        assert_eq!(result.metrics, expected);

        let mut aggregator = Aggregator::default();
        aggregator.add("day-clear", &result);
        aggregator.add("night", &result);
        let summaries = aggregator.finish();
        assert_eq!(summaries["all"].metrics, expected);
        assert_eq!(summaries["all"].images, 2);
        assert_eq!(summaries["night"].metrics, expected);

        let report = report_with("oracle", "raw", "80", summaries);
        let table = markdown_conditions(&report, "raw", "80");
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(lines[0], "| condition | images | absRel | sqRel | RMSE | RMSElog | δ1 | δ2 | δ3 |");
        assert_eq!(lines[2], "| all | 2 | 0.0000 | 0.0000 | 0.000 | 0.0000 | 100.00 | 100.00 | 100.00 |");
        assert_eq!(
            lines[3],
            "| day-clear | 1 | 0.0000 | 0.0000 | 0.000 | 0.0000 | 100.00 | 100.00 | 100.00 |"
        );
        assert_eq!(lines[4], "| night | 1 | 0.0000 | 0.0000 | 0.000 | 0.0000 | 100.00 | 100.00 | 100.00 |");
        assert_eq!(lines.len(), 5, "{table}");
        // Another mode or cap has no rows.
        assert_eq!(markdown_conditions(&report, "pp", "80").lines().count(), 2);
    }

    #[test]
    fn no_valid_pixel_is_none() {
        let gt = [0.0, 0.0, 0.1, 80.0, 120.0, f32::NAN];
        let pred = [5.0; 6];
        assert_eq!(image_metrics(&pred, &gt, &EvalProtocol::new(80.0, true)), None);
        assert_eq!(image_metrics(&[], &[], &EvalProtocol::nuscenes()), None);
    }

    #[test]
    #[should_panic(expected = "upsample the prediction")]
    fn size_mismatch_panics() {
        image_metrics(&[1.0; 4], &[1.0; 6], &EvalProtocol::nuscenes());
    }

    #[test]
    #[should_panic(expected = "0 < min_depth < max_depth")]
    fn bad_protocol_panics() {
        image_metrics(
            &[1.0],
            &[1.0],
            &EvalProtocol {
                min_depth: 0.1,
                max_depth: 0.05,
                median_scaling: false,
                median: MedianRule::Lower,
            },
        );
    }

    #[test]
    fn median_scaling_of_three_times_gt() {
        let gt = perfect_gt();
        let pred: Vec<f32> = gt.iter().map(|g| 3.0 * g).collect();
        let result = image_metrics(&pred, &gt, &EvalProtocol::new(80.0, true)).unwrap();
        assert_close(result.median_ratio.unwrap(), 1.0 / 3.0, "median_ratio");
        let m = result.metrics;
        for (name, error) in [
            ("abs_rel", m.abs_rel),
            ("sq_rel", m.sq_rel),
            ("rmse", m.rmse),
            ("rmse_log", m.rmse_log),
            ("log10", m.log10),
            ("silog", m.silog),
        ] {
            assert!(error.abs() < 1e-9, "{name} = {error}");
        }
        assert_eq!((m.a1, m.a2, m.a3), (1.0, 1.0, 1.0));
        // Without median scaling the same prediction is 3× too far (and clamped at 80 m).
        let raw = image_metrics(&pred, &gt, &EvalProtocol::nuscenes()).unwrap();
        assert!(raw.metrics.abs_rel > 1.0 && raw.metrics.a3 < 1.0);
    }

    #[test]
    fn non_finite_predictions_are_cleaned() {
        let gt = [10.0, 10.0, 10.0];
        let pred = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY];
        let m = image_metrics(&pred, &gt, &EvalProtocol::nuscenes()).unwrap().metrics;
        // p = 0.1, 80, 0.1: all finite.
        assert!(m.to_array().iter().all(|v| v.is_finite()), "{m:?}");
        assert_close(m.abs_rel, ((10.0 - f64::from(0.1f32)) * 2.0 / 10.0 + 7.0) / 3.0, "abs_rel");
    }

    #[test]
    fn bucket_membership() {
        let names: Vec<&str> = Aggregator::buckets_of("night-rain").collect();
        assert_eq!(names, ["all", "night", "night-rain"]);
        assert_eq!(Aggregator::buckets_of("day-rain").collect::<Vec<_>>(), ["all", "day-rain"]);
        assert_eq!(Aggregator::buckets_of("day-clear").collect::<Vec<_>>(), ["all", "day-clear"]);
        assert_eq!(Aggregator::buckets_of("all").collect::<Vec<_>>(), ["all"]);

        let at = |abs_rel: f64, median_ratio: Option<f64>| ImageResult {
            metrics: DepthMetrics { abs_rel, ..DepthMetrics::default() },
            valid_pixels: 1,
            median_ratio,
        };
        let mut aggregator = Aggregator::default();
        aggregator.add("night-rain", &at(0.4, Some(2.0)));
        aggregator.add("day-rain", &at(0.2, Some(4.0)));
        aggregator.add("day-clear", &at(0.1, Some(6.0)));
        aggregator.add_skipped("night");
        aggregator.add_skipped("fog");
        let summaries = aggregator.finish();
        let keys: Vec<&str> = summaries.keys().map(String::as_str).collect();
        // fog has a skipped image only, so it is left out; snow has nothing.
        assert_eq!(keys, ["all", "day-clear", "day-rain", "night", "night-rain"]);
        assert_eq!((summaries["all"].images, summaries["all"].skipped), (3, 2));
        assert_eq!((summaries["night"].images, summaries["night"].skipped), (1, 1));
        assert_eq!((summaries["night-rain"].images, summaries["night-rain"].skipped), (1, 0));
        assert_eq!(summaries["night"].metrics.abs_rel, 0.4);
        assert_eq!(summaries["day-rain"].metrics.abs_rel, 0.2);
        assert_close(summaries["all"].metrics.abs_rel, 0.7 / 3.0, "all abs_rel");
        // Ratios 2, 4, 6: mean 4, population std √(8/3).
        assert_close(summaries["all"].median_ratio_mean.unwrap(), 4.0, "ratio mean");
        assert_close(summaries["all"].median_ratio_std.unwrap(), (8.0f64 / 3.0).sqrt(), "ratio std");
        assert_eq!(summaries["night"].median_ratio_std, Some(0.0));
    }

    #[test]
    fn raw_mode_has_no_ratio() {
        let gt = perfect_gt();
        let result = image_metrics(&gt, &gt, &EvalProtocol::nuscenes()).unwrap();
        let mut aggregator = Aggregator::default();
        aggregator.add("snow", &result);
        let summaries = aggregator.finish();
        assert_eq!(summaries["snow"].median_ratio_mean, None);
        assert_eq!(summaries["snow"].median_ratio_std, None);
    }

    #[test]
    fn comparison_table_and_report_round_trip() {
        let summary = |abs_rel: f64, rmse: f64, a1: f64| BucketSummary {
            images: 10,
            skipped: 0,
            metrics: DepthMetrics { abs_rel, rmse, a1, ..DepthMetrics::default() },
            median_ratio_mean: None,
            median_ratio_std: None,
        };
        let md4all = report_with(
            "md4all-DD",
            "raw",
            "80",
            BTreeMap::from([
                ("day-clear".to_string(), summary(0.1366, 6.452, 0.8461)),
                ("night".to_string(), summary(0.1921, 8.507, 0.7107)),
            ]),
        );
        let baseline = report_with(
            "monodepth2",
            "raw",
            "80",
            BTreeMap::from([("day-clear".to_string(), summary(0.1374, 6.5, 0.84))]),
        );
        let table = markdown_comparison(
            &[("md4all-DD", vec![&md4all]), ("Monodepth2", vec![&baseline])],
            "raw",
            "80",
            &["day-clear", "night"],
        );
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(
            lines[0],
            "| method | day-clear absRel | day-clear RMSE | day-clear δ1 | night absRel | night RMSE | night δ1 |"
        );
        assert_eq!(lines[1], "| --- | ---: | ---: | ---: | ---: | ---: | ---: |");
        assert_eq!(lines[2], "| md4all-DD | 0.1366 | 6.452 | 84.61 | 0.1921 | 8.507 | 71.07 |");
        assert_eq!(lines[3], "| Monodepth2 | 0.1374 | 6.500 | 84.00 | – | – | – |");

        let json = serde_json::to_string(&md4all).unwrap();
        let back: EvalReport = serde_json::from_str(&json).unwrap();
        assert_eq!(back, md4all);

        // Three seeds of one row: absRel 0.1366, 0.1374, 0.1420 have mean 0.138667 and sample
        // sd sqrt(((−0.002067)² + (−0.001267)² + 0.003333²)/2) = 0.0029143; RMSE 6.452, 6.5, 6.4
        // → 6.450667 ± 0.050013; δ1 0.8461, 0.84, 0.85 → 84.5367 ± 0.5040 (in %). Night is in
        // one run of the three.
        let third = report_with(
            "seed 2",
            "raw",
            "80",
            BTreeMap::from([("day-clear".to_string(), summary(0.1420, 6.4, 0.85))]),
        );
        let table = markdown_comparison(
            &[("md4all-DD", vec![&md4all, &baseline, &third])],
            "raw",
            "80",
            &["day-clear", "night"],
        );
        assert_eq!(
            table.lines().nth(2).unwrap(),
            "| md4all-DD (n = 3) | 0.1387 ± 0.0029 | 6.451 ± 0.050 | 84.54 ± 0.50 | 0.1921 (1) | 8.507 (1) | 71.07 (1) |"
        );
        let (mean, sd) = mean_sd(&[0.1366, 0.1374, 0.1420]);
        assert!((mean - 0.1386667).abs() < 1e-6 && (sd.unwrap() - 0.0029143).abs() < 1e-6, "{mean} {sd:?}");
        assert_eq!(mean_sd(&[2.5]), (2.5, None));
    }

    #[test]
    fn mode_and_cap_names() {
        assert_eq!(
            MODES.map(|m| m.to_string()),
            [(false, false), (true, false), (false, true), (true, true)]
                .map(|(pp, gt)| mode_name(pp, gt).to_string())
        );
        assert_eq!(CAPS.map(cap_key), ["40", "50", "60", "80"]);
        assert_eq!(cap_key(37.5), "37.5");
        let protocol = EvalProtocol::robotcar();
        assert_eq!((protocol.min_depth, protocol.max_depth, protocol.median_scaling), (0.1, 50.0, false));
    }
}
