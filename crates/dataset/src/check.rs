//! `md4all-data check`: validates a manifest line by line — every file exists and decodes,
//! sizes match, neighbours resolve, depth maps are 16-bit and hold valid depths, the numbers
//! are sane — and reports each bad line with its number. In a prepared set (`prepare.json`
//! beside the manifest) every translation and depth map must be at the images' size too.
use crate::manifest::{Manifest, ManifestError, Sample};
use rayon::prelude::*;
use serde::Serialize;
use std::path::Path;

/// One problem found, on line `line` of the manifest.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Problem {
    pub line: usize,
    pub id: Option<String>,
    pub what: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub manifest: String,
    pub lines: usize,
    pub samples_ok: usize,
    pub problems: Vec<Problem>,
}

impl Report {
    pub fn is_ok(&self) -> bool {
        self.problems.is_empty()
    }
}

fn image_size(path: &Path) -> Result<(u32, u32), String> {
    let img = image::ImageReader::open(path)
        .map_err(|e| e.to_string())?
        .with_guessed_format()
        .map_err(|e| e.to_string())?;
    // Decode the whole image: a truncated file often has a valid header.
    let img = img.decode().map_err(|e| format!("does not decode: {e}"))?;
    Ok((img.width(), img.height()))
}

/// `prepared`: the manifest is a prepared set (`md4all-data prepare`), whose translations and
/// ground truth are all at the images' size.
fn check_sample(root: &Path, s: &Sample, prepared: bool) -> Vec<String> {
    let mut problems = Vec::new();
    let [fx, fy, cx, cy] = s.intrinsics;
    if !(fx > 0.0 && fy > 0.0 && fx.is_finite() && fy.is_finite()) {
        problems.push(format!("intrinsics: focal lengths must be positive, got fx {fx}, fy {fy}"));
    }
    if !(0.0..=s.width as f64).contains(&cx) || !(0.0..=s.height as f64).contains(&cy) {
        problems.push(format!(
            "intrinsics: principal point ({cx}, {cy}) lies outside the {}×{} image",
            s.width, s.height
        ));
    }
    for (field, t) in [
        ("translation_prev", s.translation_prev),
        ("translation_next", s.translation_next),
        ("speed", s.speed),
    ] {
        if let Some(t) = t {
            if !(t.is_finite() && t >= 0.0) {
                problems.push(format!("{field}: must be a finite non-negative number, got {t}"));
            }
        }
    }
    let expect = (s.width, s.height);
    for (field, rel) in [("image", Some(&s.image)), ("prev", s.prev.as_ref()), ("next", s.next.as_ref())] {
        let Some(rel) = rel else { continue };
        let path = root.join(rel);
        let what = if field == "image" { "image" } else { "neighbour" };
        if !path.exists() {
            problems.push(format!("{field}: {what} {} does not exist", path.display()));
            continue;
        }
        match image_size(&path) {
            Err(e) => problems.push(format!("{field}: {} {e}", path.display())),
            Ok(size) if size != expect => problems.push(format!(
                "{field}: {} is {}×{}, the manifest says {}×{}",
                path.display(),
                size.0,
                size.1,
                expect.0,
                expect.1
            )),
            Ok(_) => {}
        }
    }
    for (c, rel) in &s.translations {
        let path = root.join(rel);
        match image_size(&path) {
            Err(e) if !path.exists() => {
                problems.push(format!("translations.{c}: {} does not exist ({e})", path.display()))
            }
            Err(e) => problems.push(format!("translations.{c}: {} {e}", path.display())),
            Ok(size) if prepared && size != expect => problems.push(format!(
                "translations.{c}: {} is {}×{}, the prepared set's images are {}×{}",
                path.display(),
                size.0,
                size.1,
                expect.0,
                expect.1
            )),
            Ok(_) => {}
        }
    }
    for (field, rel) in [("depth", s.depth.as_ref()), ("dense_depth", s.dense_depth.as_ref())] {
        let Some(rel) = rel else { continue };
        let path = root.join(rel);
        if !path.exists() {
            problems.push(format!("{field}: depth map {} does not exist", path.display()));
            continue;
        }
        match crate::depth_png::read(&path) {
            Err(e) => problems.push(format!("{field}: {} {e}", path.display())),
            // Ground truth may keep the camera's native size while the image is resized (md4all
            // evaluates nuScenes at 1600×900): it must show the same view, so the same shape.
            Ok((w, h, _)) if prepared && (w, h) != expect => problems.push(format!(
                "{field}: {} is {w}×{h}, the prepared set's images are {}×{}",
                path.display(),
                expect.0,
                expect.1
            )),
            Ok((w, h, _)) if !same_view((w, h), expect) => problems.push(format!(
                "{field}: {} is {w}×{h}, which is not the view of the {}×{} image (aspect ratios differ by more \
                 than {:.0} %)",
                path.display(),
                expect.0,
                expect.1,
                ASPECT_TOLERANCE * 100.0
            )),
            Ok((_, _, d)) if !d.iter().any(|&v| v > 0.0) => {
                problems.push(format!("{field}: {} holds no valid depth", path.display()))
            }
            Ok(_) => {}
        }
    }
    problems
}

/// How far (relative) the aspect ratio of a ground-truth map may differ from its image's: resizing
/// 1600×900 to 576×320 (nuScenes) changes it by 1.2 %, 1280×768 to 544×320 (RobotCar) by 2 %.
pub const ASPECT_TOLERANCE: f64 = 0.05;

/// Whether a `depth`-sized map can be the ground truth of an `image`-sized image.
fn same_view(depth: (u32, u32), image: (u32, u32)) -> bool {
    let aspect = |(w, h): (u32, u32)| w as f64 / h.max(1) as f64;
    depth == image || (aspect(depth) / aspect(image) - 1.0).abs() <= ASPECT_TOLERANCE
}

/// Checks the manifest at `path`.
pub fn check(path: &Path) -> Result<Report, ManifestError> {
    let (samples, bad) = Manifest::read_numbered(path)?;
    let root = path.parent().unwrap_or(Path::new("."));
    // An unreadable prepare.json is reported as a problem of the set (line 0), which is then
    // checked as a prepared one.
    let settings = crate::prepare::Settings::of_manifest(path);
    let prepared = !matches!(settings, Ok(None));
    let mut problems: Vec<Problem> = bad
        .into_iter()
        .map(|b| Problem { line: b.line, id: None, what: format!("does not parse: {}", b.cause) })
        .collect();
    let per_sample: Vec<Vec<Problem>> = samples
        .par_iter()
        .map(|(line, s)| {
            check_sample(root, s, prepared)
                .into_iter()
                .map(|what| Problem { line: *line, id: Some(s.id.clone()), what })
                .collect()
        })
        .collect();
    let bad_samples = per_sample.iter().filter(|p| !p.is_empty()).count();
    problems.extend(per_sample.into_iter().flatten());
    problems.sort_by_key(|p| p.line);
    let lines = samples.len() + problems.iter().filter(|p| p.id.is_none()).count();
    if let Err(e) = settings {
        problems.insert(0, Problem { line: 0, id: None, what: format!("{e:#}") });
    }
    Ok(Report {
        manifest: path.display().to_string(),
        lines,
        samples_ok: samples.len() - bad_samples,
        problems,
    })
}
