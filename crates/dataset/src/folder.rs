//! Plain folders of images as unlabeled domains (`day/`, `night/`, …): every image below a root,
//! recursively, in a stable order, as manifest samples of one condition.
use crate::manifest::{Manifest, Sample};
use crate::Condition;
use std::path::{Path, PathBuf};

/// The file extensions read as images.
pub const IMAGE_EXTENSIONS: [&str; 4] = ["png", "jpg", "jpeg", "bmp"];

pub fn is_image(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

#[derive(Debug, thiserror::Error)]
pub enum FolderError {
    #[error("image folder {0} does not exist")]
    Missing(PathBuf),
    #[error("image folder {0} holds no images (.png, .jpg, .jpeg, .bmp)")]
    Empty(PathBuf),
    #[error("image {path} cannot be read: {cause}")]
    Unreadable { path: PathBuf, cause: String },
    #[error("walking {path}: {cause}")]
    Walk { path: PathBuf, cause: String },
}

/// Every image below `root`, relative to it, sorted.
pub fn images_below(root: &Path) -> Result<Vec<String>, FolderError> {
    if !root.is_dir() {
        return Err(FolderError::Missing(root.into()));
    }
    let mut out = Vec::new();
    for entry in walkdir::WalkDir::new(root).follow_links(true) {
        let entry = entry.map_err(|e| FolderError::Walk { path: root.into(), cause: e.to_string() })?;
        if entry.file_type().is_file() && is_image(entry.path()) {
            let rel = entry.path().strip_prefix(root).expect("below the root");
            out.push(rel.to_string_lossy().replace('\\', "/"));
        }
    }
    out.sort();
    Ok(out)
}

/// A manifest of the images below `root`, all labelled `condition`. Sizes are read from the
/// image headers (an unreadable one is an error naming it).
pub fn manifest(root: &Path, condition: Condition) -> Result<Manifest, FolderError> {
    let files = images_below(root)?;
    if files.is_empty() {
        return Err(FolderError::Empty(root.into()));
    }
    let samples = files
        .into_iter()
        .enumerate()
        .map(|(i, rel)| {
            let path = root.join(&rel);
            let (w, h) = image::image_dimensions(&path)
                .map_err(|e| FolderError::Unreadable { path, cause: e.to_string() })?;
            Ok(unlabeled_sample(rel.clone(), "folder", i as u32, condition, rel, w, h))
        })
        .collect::<Result<Vec<_>, FolderError>>()?;
    Ok(Manifest { root: root.into(), samples })
}

/// A sample of an image without neighbours, poses or depth (a translation domain): its
/// intrinsics are unknown, so a 60°-wide pinhole at the centre stands in (a translator needs
/// none).
pub fn unlabeled_sample(
    id: String,
    sequence: &str,
    frame: u32,
    condition: Condition,
    image: String,
    width: u32,
    height: u32,
) -> Sample {
    let f = width as f64 / 2.0 / (30f64).to_radians().tan();
    Sample {
        id,
        sequence: sequence.into(),
        frame,
        timestamp: 0.0,
        condition,
        image,
        prev: None,
        next: None,
        width,
        height,
        intrinsics: [f, f, width as f64 / 2.0, height as f64 / 2.0],
        translation_prev: None,
        translation_next: None,
        speed: None,
        pose: None,
        depth: None,
        dense_depth: None,
        translations: Default::default(),
    }
}

/// One input of a batch job (translate, predict): its id, its path, the relative path its
/// output keeps, and its condition when a manifest names it.
#[derive(Debug, Clone, PartialEq)]
pub struct Input {
    pub id: String,
    pub path: PathBuf,
    pub rel: String,
    pub condition: Option<crate::Condition>,
}

/// Lists the inputs of a folder (every image below it) or a manifest (its samples' images),
/// with the root their relative paths start from.
pub fn inputs(src: &Path) -> anyhow::Result<(Vec<Input>, PathBuf)> {
    if src.is_dir() {
        let files = images_below(src)?;
        let list = files
            .into_iter()
            .map(|rel| Input { id: rel.clone(), path: src.join(&rel), rel, condition: None })
            .collect();
        return Ok((list, src.to_path_buf()));
    }
    let m = crate::manifest::Manifest::read(src)?;
    let list = m
        .samples
        .iter()
        .map(|s| Input {
            id: s.id.clone(),
            path: m.resolve(&s.image),
            rel: s.image.clone(),
            condition: Some(s.condition),
        })
        .collect();
    Ok((list, m.root.clone()))
}

fn canonical(p: &Path) -> PathBuf {
    std::fs::canonicalize(p).unwrap_or_else(|_| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf()))
}

/// Refuses an output folder inside (or onto) the input folder: outputs never overwrite or mix
/// with their originals.
pub fn check_outside(input_root: &Path, out: &Path) -> anyhow::Result<()> {
    let (i, o) = (canonical(input_root), canonical(out));
    if o.starts_with(&i) {
        anyhow::bail!(
            "--out {} lies inside the input folder {}: outputs never overwrite or mix with their originals",
            out.display(),
            input_root.display()
        );
    }
    Ok(())
}
