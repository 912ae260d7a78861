//! BDD100K (docs/design/data.md §5.3): the label JSON's `attributes.timeofday` and
//! `attributes.weather` → one manifest per ForkGAN training domain (md4all pre-trains its night
//! translator on BDD100K's day and night images).
//!
//! Layout: `ROOT/images/100k/SPLIT/NAME.jpg` and the labels, either the 100k release's
//! `ROOT/labels/bdd100k_labels_images_SPLIT.json` or the 2020 `ROOT/labels/det_20/det_SPLIT.json`
//! (both a list of frames with `name` and `attributes`), or any file given by `labels`.
//!
//! Domains (a frame may be in two: a rainy day is in `day` and `rain`):
//! | domain | condition | frames |
//! |---|---|---|
//! | `day` | day-clear | timeofday `daytime` (train: 36,728) |
//! | `night` | night | timeofday `night` (train: 27,971) |
//! | `rain` | day-rain | weather `rainy`, daytime |
//! | `night-rain` | night-rain | weather `rainy`, night |
//! | `snow` | snow | weather `snowy`, daytime |
//! | `fog` | fog | weather `foggy`, daytime |
//!
//! `dawn/dusk` and `undefined` frames are in no domain.
use crate::folder::unlabeled_sample;
use crate::manifest::{Manifest, Sample};
use crate::real::{join_rel, relative_path};
use crate::Condition;
use anyhow::{bail, Context};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One frame of the label file (the fields the reader needs; the boxes are ignored).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    pub name: String,
    #[serde(default)]
    pub attributes: Attributes,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timestamp: Option<i64>,
    #[serde(default)]
    pub labels: Vec<serde_json::Value>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Attributes {
    #[serde(default)]
    pub weather: String,
    #[serde(default)]
    pub scene: String,
    #[serde(default)]
    pub timeofday: String,
}

/// The domains, in the order the manifests are written: (name, condition).
pub const DOMAINS: [(&str, Condition); 6] = [
    ("day", Condition::DayClear),
    ("night", Condition::Night),
    ("rain", Condition::DayRain),
    ("night-rain", Condition::NightRain),
    ("snow", Condition::Snow),
    ("fog", Condition::Fog),
];

/// The domains a frame's attributes put it in.
pub fn domains_of(a: &Attributes) -> Vec<&'static str> {
    let mut d = Vec::new();
    let (day, night) = (a.timeofday == "daytime", a.timeofday == "night");
    if day {
        d.push("day");
    }
    if night {
        d.push("night");
    }
    match a.weather.as_str() {
        "rainy" if day => d.push("rain"),
        "rainy" if night => d.push("night-rain"),
        "snowy" if day => d.push("snow"),
        "foggy" if day => d.push("fog"),
        _ => {}
    }
    d
}

#[derive(Debug, Clone)]
pub struct Options {
    /// The `bdd100k/` folder: holds `images/` and `labels/`.
    pub root: PathBuf,
    /// `train` or `val`.
    pub split: String,
    /// The label file; default: found under `ROOT/labels/`.
    pub labels: Option<PathBuf>,
    /// Where `DOMAIN.jsonl` go.
    pub out: PathBuf,
    /// Read each image's size from its header (default); otherwise assume 1280×720.
    pub read_sizes: bool,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Report {
    pub labels: String,
    pub frames: usize,
    /// Frames in each domain, and the manifests written.
    pub domains: BTreeMap<String, usize>,
    pub manifests: Vec<String>,
    /// Frames in no domain (dawn/dusk, undefined).
    pub unassigned: usize,
    pub seconds: f64,
}

/// The label file of `split`: `labels` if given, else the 100k or det_20 file under `root`.
pub fn label_file(root: &Path, split: &str, labels: Option<&Path>) -> anyhow::Result<PathBuf> {
    if let Some(l) = labels {
        return Ok(l.to_path_buf());
    }
    let candidates = [
        root.join(format!("labels/bdd100k_labels_images_{split}.json")),
        root.join(format!("labels/det_20/det_{split}.json")),
    ];
    candidates.iter().find(|p| p.is_file()).cloned().with_context(|| {
        format!(
            "no BDD100K label file for split {split}: looked for {} and {} (or pass --labels)",
            candidates[0].display(),
            candidates[1].display()
        )
    })
}

/// Reads the split's labels and writes one manifest per non-empty domain.
pub fn read(opts: &Options) -> anyhow::Result<(BTreeMap<String, Manifest>, Report)> {
    let start = std::time::Instant::now();
    if !matches!(opts.split.as_str(), "train" | "val") {
        bail!("unknown BDD100K split '{}': use train or val (the test split has no labels)", opts.split);
    }
    let labels = label_file(&opts.root, &opts.split, opts.labels.as_deref())?;
    let bytes =
        std::fs::read(&labels).with_context(|| format!("cannot read BDD100K labels {}", labels.display()))?;
    let frames: Vec<Frame> = serde_json::from_slice(&bytes).with_context(|| {
        format!("BDD100K labels {} do not parse (expected a list of frames)", labels.display())
    })?;
    let images = opts.root.join("images/100k").join(&opts.split);
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let base = relative_path(&opts.out, &images)?;
    let sized: Vec<anyhow::Result<(u32, u32)>> = frames
        .par_iter()
        .enumerate()
        .map(|(i, f)| {
            if domains_of(&f.attributes).is_empty() {
                return Ok((0, 0));
            }
            let path = images.join(&f.name);
            let record = || format!("frame {i} ('{}') of {}", f.name, labels.display());
            if !path.is_file() {
                bail!("image {} of {} does not exist", path.display(), record());
            }
            if opts.read_sizes {
                image::image_dimensions(&path)
                    .with_context(|| format!("image {} of {} cannot be read", path.display(), record()))
            } else {
                Ok((1280, 720))
            }
        })
        .collect();
    let mut by_domain: BTreeMap<&str, Vec<Sample>> = BTreeMap::new();
    let mut report =
        Report { labels: labels.display().to_string(), frames: frames.len(), ..Report::default() };
    for (i, (f, size)) in frames.iter().zip(sized).enumerate() {
        let (w, h) = size?;
        let domains = domains_of(&f.attributes);
        if domains.is_empty() {
            report.unassigned += 1;
        }
        for d in domains {
            let condition = DOMAINS.iter().find(|(n, _)| *n == d).expect("a known domain").1;
            let stem = f.name.rsplit_once('.').map_or(f.name.as_str(), |(s, _)| s);
            let mut s = unlabeled_sample(
                format!("bdd100k/{}/{stem}", opts.split),
                &format!("bdd100k/{}", opts.split),
                i as u32,
                condition,
                join_rel(&base, &f.name),
                w,
                h,
            );
            s.timestamp = f.timestamp.unwrap_or(0) as f64 * 1e-3;
            by_domain.entry(d).or_default().push(s);
        }
    }
    let mut out = BTreeMap::new();
    for (name, _) in DOMAINS {
        let Some(samples) = by_domain.remove(name) else { continue };
        report.domains.insert(name.into(), samples.len());
        let m = Manifest { root: opts.out.clone(), samples };
        let path = opts.out.join(format!("{name}.jsonl"));
        m.write(&path)?;
        report.manifests.push(path.display().to_string());
        out.insert(name.to_string(), m);
    }
    if out.is_empty() {
        bail!("{}: no frame is day or night ({} frames read)", labels.display(), frames.len());
    }
    report.seconds = start.elapsed().as_secs_f64();
    Ok((out, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn attributes_pick_the_domains() {
        let a =
            |t: &str, w: &str| Attributes { timeofday: t.into(), weather: w.into(), scene: String::new() };
        assert_eq!(domains_of(&a("daytime", "clear")), ["day"]);
        assert_eq!(domains_of(&a("daytime", "rainy")), ["day", "rain"]);
        assert_eq!(domains_of(&a("night", "rainy")), ["night", "night-rain"]);
        assert_eq!(domains_of(&a("night", "snowy")), ["night"]);
        assert_eq!(domains_of(&a("daytime", "foggy")), ["day", "fog"]);
        assert_eq!(domains_of(&a("daytime", "snowy")), ["day", "snow"]);
        assert!(domains_of(&a("dawn/dusk", "clear")).is_empty());
        assert!(domains_of(&a("undefined", "rainy")).is_empty());
    }
}
