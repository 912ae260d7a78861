//! Plain folders as unlabeled domains (docs/design/data.md §5.4, the simplest input for forkgan):
//! `ROOT/day/`, `ROOT/night/`, `ROOT/rain/`, … each a tree of images, become `OUT/day.jsonl`,
//! `OUT/night.jsonl`, … with the condition the folder's name says (`day`/`clear`/`day-clear`,
//! `night`, `rain`/`day-rain`, `night-rain`, `fog`, `snow`; `_` for `-` is fine). No depth.
use crate::folder::{images_below, unlabeled_sample};
use crate::manifest::Manifest;
use crate::real::{join_rel, relative_path};
use crate::Condition;
use anyhow::{bail, Context};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

#[derive(Debug, Clone, Default, Serialize)]
pub struct Report {
    /// Images per domain folder, and the manifests written.
    pub domains: BTreeMap<String, usize>,
    pub manifests: Vec<String>,
    pub seconds: f64,
}

/// Reads every domain folder of `root` and writes `out/NAME.jsonl` for each.
pub fn read(root: &Path, out: &Path) -> anyhow::Result<(BTreeMap<String, Manifest>, Report)> {
    let start = std::time::Instant::now();
    if !root.is_dir() {
        bail!("{} is not a folder: --root must hold day/, night/, … folders of images", root.display());
    }
    let mut dirs: Vec<(String, Condition)> = Vec::new();
    for e in std::fs::read_dir(root).with_context(|| format!("listing {}", root.display()))? {
        let e = e.with_context(|| format!("listing {}", root.display()))?;
        if !e.path().is_dir() {
            continue;
        }
        let name = e.file_name().to_string_lossy().into_owned();
        let c: Condition = name
            .parse()
            .with_context(|| format!("{}: the folder name says no condition", e.path().display()))?;
        dirs.push((name, c));
    }
    dirs.sort();
    if dirs.is_empty() {
        bail!("{} holds no domain folder (day/, night/, rain/, …)", root.display());
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut manifests = BTreeMap::new();
    let mut report = Report::default();
    for (name, condition) in dirs {
        let dir = root.join(&name);
        let files = images_below(&dir)?;
        if files.is_empty() {
            bail!("domain folder {} holds no images (.png, .jpg, .jpeg, .bmp)", dir.display());
        }
        let base = relative_path(out, &dir)?;
        let samples = files
            .par_iter()
            .enumerate()
            .map(|(i, rel)| {
                let path = dir.join(rel);
                let (w, h) = image::image_dimensions(&path)
                    .with_context(|| format!("image {} cannot be read", path.display()))?;
                Ok(unlabeled_sample(
                    format!("{name}/{rel}"),
                    &name,
                    i as u32,
                    condition,
                    join_rel(&base, rel),
                    w,
                    h,
                ))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        report.domains.insert(name.clone(), samples.len());
        let m = Manifest { root: out.to_path_buf(), samples };
        let path = out.join(format!("{name}.jsonl"));
        m.write(&path)?;
        report.manifests.push(path.display().to_string());
        manifests.insert(name, m);
    }
    report.seconds = start.elapsed().as_secs_f64();
    Ok((manifests, report))
}
