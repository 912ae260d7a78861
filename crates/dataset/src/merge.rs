//! `md4all-data manifest merge A.jsonl B.jsonl --out C.jsonl`: one manifest from several, e.g.
//! RobotCar's day and night test traversals, which md4all evaluates as one test set. Every path
//! is rebased onto the output's folder, so the inputs stay where they are; ids must be unique
//! across the inputs.
use crate::manifest::{Manifest, Sample};
use crate::real::relative_path;
use anyhow::{bail, Context};
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Default, Serialize)]
pub struct Report {
    /// Samples taken from each input, in order.
    pub inputs: Vec<(String, usize)>,
    pub samples: usize,
    pub manifest: String,
}

/// `rel` (relative to `from`) relative to `to`; an absolute path stays as it is.
fn rebase(rel: &str, from: &Path, to: &Path) -> anyhow::Result<String> {
    if Path::new(rel).is_absolute() {
        return Ok(rel.to_string());
    }
    relative_path(to, &from.join(rel))
}

/// The sample with every file path rebased from the folder `from` onto `to`.
fn rebased(mut s: Sample, from: &Path, to: &Path) -> anyhow::Result<Sample> {
    let r = |p: &str| rebase(p, from, to);
    s.image = r(&s.image)?;
    for p in [&mut s.prev, &mut s.next, &mut s.depth, &mut s.dense_depth].into_iter().flatten() {
        *p = r(p)?;
    }
    for p in s.translations.values_mut() {
        *p = r(p)?;
    }
    Ok(s)
}

/// Reads `inputs` in order and writes their samples to `out` (atomically).
pub fn merge(inputs: &[PathBuf], out: &Path) -> anyhow::Result<(Manifest, Report)> {
    if inputs.is_empty() {
        bail!("name at least one manifest to merge");
    }
    let dir = out.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut seen: HashMap<String, PathBuf> = HashMap::new();
    let mut samples = Vec::new();
    let mut report = Report::default();
    for input in inputs {
        if std::fs::canonicalize(input).ok() == std::fs::canonicalize(out).ok() && out.exists() {
            bail!("{}: the output is one of the inputs; write the merge elsewhere", out.display());
        }
        let m = Manifest::read(input)?;
        report.inputs.push((input.display().to_string(), m.samples.len()));
        for s in m.samples {
            if let Some(first) = seen.insert(s.id.clone(), input.clone()) {
                bail!("sample id '{}' is in both {} and {}", s.id, first.display(), input.display());
            }
            samples.push(rebased(s, &m.root, dir).with_context(|| format!("{}", input.display()))?);
        }
    }
    let m = Manifest { root: dir.to_path_buf(), samples };
    m.write(out)?;
    report.samples = m.samples.len();
    report.manifest = out.display().to_string();
    Ok((m, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::manifest::tests::sample;

    #[test]
    fn paths_are_rebased_onto_the_output_folder_and_ids_must_be_unique() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("day"), dir.path().join("night/test"));
        std::fs::create_dir_all(&a).unwrap();
        std::fs::create_dir_all(&b).unwrap();
        let mut s = sample("d1");
        s.depth = Some("depth/d1.png".into());
        s.translations.insert(crate::Condition::Night, "/abs/t.png".into());
        Manifest { root: a.clone(), samples: vec![s] }.write(&a.join("day.jsonl")).unwrap();
        Manifest { root: b.clone(), samples: vec![sample("n1")] }.write(&b.join("night.jsonl")).unwrap();
        let out = dir.path().join("test/test.jsonl");
        let (m, r) = merge(&[a.join("day.jsonl"), b.join("night.jsonl")], &out).unwrap();
        assert_eq!(r.samples, 2);
        let back = Manifest::read(&out).unwrap();
        assert_eq!(back, m);
        assert_eq!(back.samples[0].image, "../day/d1.png");
        assert_eq!(back.samples[0].prev.as_deref(), Some("../day/p.png"));
        assert_eq!(back.samples[0].depth.as_deref(), Some("../day/depth/d1.png"));
        assert_eq!(back.samples[0].translations[&crate::Condition::Night], "/abs/t.png");
        assert_eq!(back.samples[1].image, "../night/test/n1.png");
        let e = merge(&[a.join("day.jsonl"), a.join("day.jsonl")], &dir.path().join("x.jsonl"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("'d1' is in both"), "{e}");
        let e = merge(std::slice::from_ref(&out), &out).unwrap_err().to_string();
        assert!(e.contains("the output is one of the inputs"), "{e}");
        let e = format!("{:#}", merge(&[dir.path().join("none.jsonl")], &out).unwrap_err());
        assert!(e.contains("none.jsonl"), "{e}");
    }
}
