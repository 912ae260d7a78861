//! Translated images attached to the easy samples (md4all-AD, -DD).
//!
//! A translation set is either a translations manifest (`translations.jsonl`, written by
//! `forkgan translate` and by the synthetic world's oracle: `{id, condition, image}` per line)
//! or a folder that mirrors the originals' relative paths (`--translations night=DIR`): the
//! translation of `images/train/s000/000012.png` is `DIR/images/train/s000/000012.png`.
//! Samples without a translation for a condition are counted and reported, never dropped.
use crate::manifest::{read_jsonl, Manifest, ManifestError, Translation};
use crate::Condition;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Where translations come from.
#[derive(Debug, Clone, PartialEq)]
pub enum TranslationSource {
    /// A translations manifest (any conditions it lists).
    Manifest(PathBuf),
    /// A folder mirroring the originals' relative paths, all of one condition.
    Folder { condition: Condition, root: PathBuf },
}

#[derive(Debug, thiserror::Error)]
pub enum TranslationError {
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    #[error("--translations {0}: expected a translations .jsonl manifest, or CONDITION=FOLDER (e.g. night=translated/night)")]
    Spec(String),
    #[error("--translations {spec}: {cause}")]
    Condition { spec: String, cause: String },
    #[error("translations folder {0} does not exist")]
    MissingFolder(PathBuf),
}

impl TranslationSource {
    /// Parses `--translations`: `COND=FOLDER`, or a path to a `.jsonl` manifest, or a folder
    /// holding `translations.jsonl`.
    pub fn parse(spec: &str) -> Result<Self, TranslationError> {
        if let Some((cond, dir)) = spec.split_once('=') {
            let condition = cond
                .parse::<Condition>()
                .map_err(|e| TranslationError::Condition { spec: spec.into(), cause: e.to_string() })?;
            return Ok(Self::Folder { condition, root: dir.into() });
        }
        let p = PathBuf::from(spec);
        if p.extension().is_some_and(|e| e == "jsonl") {
            return Ok(Self::Manifest(p));
        }
        if p.join("translations.jsonl").exists() {
            return Ok(Self::Manifest(p.join("translations.jsonl")));
        }
        Err(TranslationError::Spec(spec.into()))
    }
}

/// How many samples got a translation per condition, and how many lack one.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct AttachReport {
    pub samples: usize,
    pub attached: BTreeMap<Condition, usize>,
    pub missing: BTreeMap<Condition, usize>,
    /// Entries of translation manifests whose id is not in the sample manifest.
    pub unknown_ids: usize,
}

impl AttachReport {
    pub fn summary(&self) -> String {
        let parts: Vec<String> = self
            .attached
            .iter()
            .map(|(c, n)| {
                format!("{c}: {n}/{} ({} missing)", self.samples, self.missing.get(c).copied().unwrap_or(0))
            })
            .collect();
        parts.join(", ")
    }
}

/// A path from `base` to `target`, both absolute or both relative to the same folder.
fn relative_to(target: &Path, base: &Path) -> String {
    let t: Vec<_> = target.components().collect();
    let b: Vec<_> = base.components().collect();
    let common = t.iter().zip(&b).take_while(|(x, y)| x == y).count();
    let mut out = PathBuf::new();
    for _ in common..b.len() {
        out.push("..");
    }
    for c in &t[common..] {
        out.push(c);
    }
    out.to_string_lossy().into_owned()
}

fn absolute(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}

/// Attaches every source's translations to `manifest`'s samples (paths rewritten relative to the
/// manifest's root); existing translations of the same condition are replaced.
pub fn attach(
    manifest: &mut Manifest,
    sources: &[TranslationSource],
) -> Result<AttachReport, TranslationError> {
    let root = absolute(&manifest.root);
    let mut report = AttachReport { samples: manifest.samples.len(), ..Default::default() };
    let index: BTreeMap<String, usize> =
        manifest.samples.iter().enumerate().map(|(i, s)| (s.id.clone(), i)).collect();
    let mut conditions = Vec::new();
    for source in sources {
        match source {
            TranslationSource::Manifest(path) => {
                let records: Vec<Translation> = read_jsonl(path)?;
                let base = absolute(path.parent().unwrap_or(Path::new(".")));
                for r in records {
                    let Some(&i) = index.get(&r.id) else {
                        report.unknown_ids += 1;
                        continue;
                    };
                    let image = relative_to(&base.join(&r.image), &root);
                    manifest.samples[i].translations.insert(r.condition, image);
                    conditions.push(r.condition);
                }
            }
            TranslationSource::Folder { condition, root: dir } => {
                if !dir.is_dir() {
                    return Err(TranslationError::MissingFolder(dir.clone()));
                }
                let dir = absolute(dir);
                for s in &mut manifest.samples {
                    let candidate = dir.join(&s.image);
                    if candidate.exists() {
                        s.translations.insert(*condition, relative_to(&candidate, &root));
                    }
                }
                conditions.push(*condition);
            }
        }
    }
    conditions.sort();
    conditions.dedup();
    for c in conditions {
        let n = manifest.samples.iter().filter(|s| s.translations.contains_key(&c)).count();
        report.attached.insert(c, n);
        report.missing.insert(c, manifest.samples.len() - n);
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::manifest::tests::sample;

    #[test]
    fn attaches_from_a_manifest_and_a_mirrored_folder_and_counts_the_missing() {
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        std::fs::create_dir_all(data.join("img")).unwrap();
        let mut a = sample("a");
        a.image = "img/a.png".into();
        a.translations.clear();
        let mut b = a.clone();
        b.id = "b".into();
        b.image = "img/b.png".into();
        let mut m = Manifest { root: data.clone(), samples: vec![a, b] };
        // A translations manifest elsewhere: night for a and for an unknown id.
        let tr = dir.path().join("fk/translations.jsonl");
        std::fs::create_dir_all(tr.parent().unwrap()).unwrap();
        let recs = vec![
            Translation { id: "a".into(), condition: Condition::Night, image: "night/img/a.png".into() },
            Translation { id: "zzz".into(), condition: Condition::Night, image: "night/img/z.png".into() },
        ];
        crate::manifest::write_jsonl(&tr, &recs).unwrap();
        // A mirrored folder with day-rain for b only.
        let rain = dir.path().join("rain");
        std::fs::create_dir_all(rain.join("img")).unwrap();
        std::fs::write(rain.join("img/b.png"), b"x").unwrap();
        let sources = [
            TranslationSource::Manifest(tr.clone()),
            TranslationSource::parse(&format!("rain={}", rain.display())).unwrap(),
        ];
        let report = attach(&mut m, &sources).unwrap();
        assert_eq!(m.samples[0].translations[&Condition::Night], "../fk/night/img/a.png");
        assert_eq!(m.samples[1].translations[&Condition::DayRain], "../rain/img/b.png");
        assert!(m.resolve(&m.samples[1].translations[&Condition::DayRain]).exists());
        assert_eq!(report.attached, BTreeMap::from([(Condition::Night, 1), (Condition::DayRain, 1)]));
        assert_eq!(report.missing, BTreeMap::from([(Condition::Night, 1), (Condition::DayRain, 1)]));
        assert_eq!(report.unknown_ids, 1);
        assert!(TranslationSource::parse("hail=x").is_err());
        assert!(TranslationSource::parse("nowhere").is_err());
    }
}
