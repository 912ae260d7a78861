//! The manifest: JSON Lines, one sample a line, paths relative to the manifest's own folder.
//! This module is the one place that defines, reads and writes it.
//!
//! A line (fields in order; `?` = optional, omitted when absent):
//!
//! | field | meaning |
//! |---|---|
//! | `id` | unique sample id, e.g. `train/s000/000012` |
//! | `sequence`, `frame`, `timestamp` | sequence name, frame index in it, seconds |
//! | `condition` | `day-clear`, `night`, `day-rain`, `night-rain`, `fog` or `snow` |
//! | `image` | the keyframe image |
//! | `prev`?, `next`? | the neighbour frames' images (the self-supervised source frames) |
//! | `width`, `height` | the image size in pixels |
//! | `intrinsics` | `[fx, fy, cx, cy]` in pixels at that size |
//! | `translation_prev`?, `translation_next`? | ego translation (m) to each neighbour, for weak velocity supervision |
//! | `speed`? | ego speed (m/s) |
//! | `pose`? | camera-to-world, 4×4 row-major |
//! | `depth`? | sparse ground truth (LiDAR-like), 16-bit PNG, depth·256, 0 = invalid |
//! | `dense_depth`? | dense z-depth, same encoding (synthetic world only) |
//! | `translations`? | condition → translated image of this sample |
use crate::Condition;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sample {
    pub id: String,
    pub sequence: String,
    pub frame: u32,
    pub timestamp: f64,
    pub condition: Condition,
    pub image: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prev: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub next: Option<String>,
    pub width: u32,
    pub height: u32,
    pub intrinsics: [f64; 4],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub translation_prev: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub translation_next: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose: Option<[f64; 16]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dense_depth: Option<String>,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub translations: BTreeMap<Condition, String>,
}

impl Sample {
    /// Every file this sample names, with the field that names it.
    pub fn files(&self) -> Vec<(&'static str, &str)> {
        let mut v = vec![("image", self.image.as_str())];
        for (field, f) in [
            ("prev", &self.prev),
            ("next", &self.next),
            ("depth", &self.depth),
            ("dense_depth", &self.dense_depth),
        ] {
            if let Some(f) = f {
                v.push((field, f.as_str()));
            }
        }
        for f in self.translations.values() {
            v.push(("translations", f.as_str()));
        }
        v
    }
}

/// A sample and its 1-based line number.
pub type NumberedSample = (usize, Sample);

/// A manifest in memory: its samples and the folder their paths are relative to.
#[derive(Debug, Clone, PartialEq)]
pub struct Manifest {
    pub root: PathBuf,
    pub samples: Vec<Sample>,
}

#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error("cannot read manifest {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}:{line}: {cause}")]
    Line { path: PathBuf, line: usize, cause: String },
    #[error("cannot write manifest {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
}

/// One line of a manifest that did not parse.
#[derive(Debug, Clone, PartialEq)]
pub struct BadLine {
    pub line: usize,
    pub cause: String,
}

impl Manifest {
    /// Reads a manifest; the first bad line is an error naming the file and the line number.
    pub fn read(path: &Path) -> Result<Self, ManifestError> {
        let (m, bad) = Self::read_lenient(path)?;
        match bad.into_iter().next() {
            Some(b) => Err(ManifestError::Line { path: path.into(), line: b.line, cause: b.cause }),
            None => Ok(m),
        }
    }

    /// Reads every line that parses, and lists those that do not.
    pub fn read_lenient(path: &Path) -> Result<(Self, Vec<BadLine>), ManifestError> {
        let (lines, bad) = Self::read_numbered(path)?;
        let root = path.parent().map(Path::to_path_buf).unwrap_or_default();
        Ok((Self { root, samples: lines.into_iter().map(|(_, s)| s).collect() }, bad))
    }

    /// Every sample that parses with its 1-based line number, and the lines that do not
    /// (unparsable JSON, unknown or missing fields, duplicate ids).
    pub fn read_numbered(path: &Path) -> Result<(Vec<NumberedSample>, Vec<BadLine>), ManifestError> {
        let file =
            std::fs::File::open(path).map_err(|source| ManifestError::Io { path: path.into(), source })?;
        let mut samples = Vec::new();
        let mut bad = Vec::new();
        let mut ids = std::collections::HashSet::new();
        for (i, line) in BufReader::new(file).lines().enumerate() {
            let line = line.map_err(|source| ManifestError::Io { path: path.into(), source })?;
            if line.trim().is_empty() {
                continue;
            }
            match serde_json::from_str::<Sample>(&line) {
                Ok(s) if !ids.insert(s.id.clone()) => {
                    bad.push(BadLine { line: i + 1, cause: format!("duplicate id '{}'", s.id) })
                }
                Ok(s) => samples.push((i + 1, s)),
                Err(e) => bad.push(BadLine { line: i + 1, cause: e.to_string() }),
            }
        }
        Ok((samples, bad))
    }

    /// Writes the manifest atomically to `path`; sample paths must already be relative to its folder.
    pub fn write(&self, path: &Path) -> Result<(), ManifestError> {
        write_jsonl(path, &self.samples)
    }

    /// The absolute (root-joined) path of a manifest-relative path.
    pub fn resolve(&self, rel: &str) -> PathBuf {
        self.root.join(rel)
    }
}

/// One translated image: sample `id` rendered or translated into `condition`. A translations
/// manifest (`translations.jsonl`, written by `forkgan translate` and by the synthetic world's
/// oracle) holds one per line, `image` relative to the manifest's folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Translation {
    pub id: String,
    pub condition: Condition,
    pub image: String,
}

/// Reads a JSON Lines file of `T`, naming the file and line of the first bad line.
pub fn read_jsonl<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>, ManifestError> {
    let file = std::fs::File::open(path).map_err(|source| ManifestError::Io { path: path.into(), source })?;
    let mut out = Vec::new();
    for (i, line) in BufReader::new(file).lines().enumerate() {
        let line = line.map_err(|source| ManifestError::Io { path: path.into(), source })?;
        if line.trim().is_empty() {
            continue;
        }
        out.push(serde_json::from_str(&line).map_err(|e| ManifestError::Line {
            path: path.into(),
            line: i + 1,
            cause: e.to_string(),
        })?);
    }
    Ok(out)
}

/// Writes `items` as JSON Lines, atomically.
pub fn write_jsonl<T: Serialize>(path: &Path, items: &[T]) -> Result<(), ManifestError> {
    let mut buf = Vec::new();
    for item in items {
        serde_json::to_writer(&mut buf, item).expect("manifest records always serialize");
        buf.push(b'\n');
    }
    md4all_runtime::fsutil::write_atomic(path, &buf)
        .map_err(|source| ManifestError::Write { path: path.into(), source })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn sample(id: &str) -> Sample {
        Sample {
            id: id.into(),
            sequence: "s".into(),
            frame: 1,
            timestamp: 0.1,
            condition: Condition::DayClear,
            image: format!("{id}.png"),
            prev: Some("p.png".into()),
            next: None,
            width: 8,
            height: 4,
            intrinsics: [4.0, 4.0, 4.0, 2.0],
            translation_prev: Some(0.8),
            translation_next: None,
            speed: Some(8.0),
            pose: None,
            depth: None,
            dense_depth: None,
            translations: BTreeMap::from([(Condition::Night, "n.png".into())]),
        }
    }

    #[test]
    fn round_trip_and_bad_lines_are_numbered() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.jsonl");
        let m = Manifest { root: dir.path().into(), samples: vec![sample("a"), sample("b")] };
        m.write(&path).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.lines().next().unwrap().starts_with(r#"{"id":"a","sequence":"s","frame":1"#), "{text}");
        assert!(text.contains(r#""translations":{"night":"n.png"}"#), "{text}");
        assert!(!text.contains("dense_depth"), "absent optionals are omitted: {text}");
        assert_eq!(Manifest::read(&path).unwrap(), m);

        std::fs::write(
            &path,
            format!("{}\n{{not json\n\n{}\n", text.lines().next().unwrap(), text.lines().next().unwrap()),
        )
        .unwrap();
        let (ok, bad) = Manifest::read_lenient(&path).unwrap();
        assert_eq!(ok.samples.len(), 1);
        assert_eq!(bad.len(), 2);
        assert_eq!(bad[0].line, 2);
        assert_eq!((bad[1].line, bad[1].cause.as_str()), (4, "duplicate id 'a'"));
        let e = Manifest::read(&path).unwrap_err().to_string();
        assert!(e.contains("m.jsonl:2:"), "{e}");
    }
}
