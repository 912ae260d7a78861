//! `md4all-data prepare`: a training set at the network size, made once and read many times.
//!
//! Twenty epochs read every frame of a training set about sixty times (keyframe, neighbour of
//! two others, md4all's repeat of 2); decoding a 1600×900 JPEG and resizing it each time costs
//! more than the rest of the sample. `prepare` does the decode, crop and Lanczos-3 resize of
//! every file a training run reads once (keyframes, neighbours, translations, the sparse ground
//! truth), writes them at the network size, and writes a manifest whose samples are that size
//! with the intrinsics already scaled, so the loader reads them without resizing. With lossless
//! PNG the loader's batches are the raw set's, bit for bit; JPEG is smaller and faster to decode
//! and moves a pixel by a level or two (docs/design/data.md §4.9).
//!
//! Layout of `OUT`: `prepare.json` (the settings; a second run with others is refused),
//! `frames/`, `translations/CONDITION/`, `depth/`, `dense_depth/` (each mirroring the manifest's
//! relative paths, `..` written as `__`), and `NAME.jsonl` (the input manifest's name), written
//! once every file of every shard exists. Each file is written atomically, so a killed run
//! resumes by skipping the files that exist; `--shard I/N` prepares every N-th file.
use crate::augment::{self, Crop, IntrinsicsScaling};
use crate::depth_png;
use crate::loader::transform_sparse_depth;
use crate::manifest::{Manifest, Sample};
use anyhow::{bail, Context};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};

/// How prepared images are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ImageFormat {
    /// Lossless: the loader's pixels exactly.
    Png,
    /// Baseline JPEG at `--quality`, 4:2:0 chroma (the image crate's encoder).
    Jpeg,
}

/// What a prepared folder was made with (`OUT/prepare.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Settings {
    /// The input manifest, absolute.
    pub source: PathBuf,
    pub height: u32,
    pub width: u32,
    pub crop: Crop,
    pub intrinsics_scaling: IntrinsicsScaling,
    pub format: ImageFormat,
    /// JPEG quality (1–100); ignored for PNG.
    pub quality: u8,
}

/// The file in a prepared folder that records its [`Settings`].
pub const SETTINGS_FILE: &str = "prepare.json";

impl Settings {
    /// The settings of the prepared folder that holds `manifest`, if it is one.
    pub fn of_manifest(manifest: &Path) -> anyhow::Result<Option<Self>> {
        let path = manifest.parent().unwrap_or(Path::new(".")).join(SETTINGS_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        Ok(Some(
            serde_json::from_str(&text)
                .with_context(|| format!("{}: not prepare settings", path.display()))?,
        ))
    }

    fn extension(&self) -> &'static str {
        match self.format {
            ImageFormat::Png => "png",
            ImageFormat::Jpeg => "jpg",
        }
    }
}

#[derive(Debug, Clone)]
pub struct Options {
    pub manifest: PathBuf,
    pub out: PathBuf,
    /// Network `(height, width)`.
    pub size: (u32, u32),
    pub crop: Crop,
    pub intrinsics_scaling: IntrinsicsScaling,
    pub format: ImageFormat,
    pub quality: u8,
    /// `(index, count)`: prepare files `index`, `index + count`, … of the sorted file list.
    pub shard: (usize, usize),
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub samples: usize,
    /// Distinct files of the whole set.
    pub files: usize,
    /// Files of this shard written now, and found already written.
    pub written: usize,
    pub existing: usize,
    pub bytes_written: u64,
    /// The prepared manifest, once every shard's files exist.
    pub manifest: Option<PathBuf>,
    /// Files of other shards still missing.
    pub missing: usize,
    pub seconds: f64,
}

/// What one output file is made from.
#[derive(Debug, Clone, PartialEq)]
enum Source {
    /// A frame (keyframe or neighbour): cropped and resized.
    Frame,
    /// A translation of a sample whose image is `image_size`: cropped like the frames when it has
    /// that size, else taken whole.
    Translation { image_size: (u32, u32) },
    /// A sparse (or dense) depth map of a sample whose image is `image_size`.
    Depth { image_size: (u32, u32) },
}

#[derive(Debug, Clone, PartialEq)]
struct Job {
    src: PathBuf,
    source: Source,
    /// The sample that first names it (for errors).
    id: String,
}

/// `rel` as a path below a prefix: components kept, `.` dropped, `..` written as `__`, a root
/// dropped; the extension replaced by `ext`.
fn output_rel(prefix: &str, rel: &str, ext: &str) -> String {
    let mut parts = vec![prefix.to_string()];
    for c in Path::new(rel).components() {
        match c {
            Component::Normal(p) => parts.push(p.to_string_lossy().into_owned()),
            Component::ParentDir => parts.push("__".into()),
            Component::CurDir | Component::RootDir | Component::Prefix(_) => {}
        }
    }
    let mut out = parts.join("/");
    if let Some(dot) = out.rfind('.').filter(|&d| d > out.rfind('/').unwrap_or(0)) {
        out.truncate(dot);
    }
    format!("{out}.{ext}")
}

/// The prepared samples and the jobs that make their files, keyed by output path.
fn plan(m: &Manifest, s: &Settings) -> anyhow::Result<(Vec<Sample>, BTreeMap<String, Job>)> {
    let (h, w) = (s.height, s.width);
    let ext = s.extension();
    let mut jobs: BTreeMap<String, Job> = BTreeMap::new();
    let mut add = |dst: String, src: PathBuf, source: Source, id: &str| -> anyhow::Result<String> {
        let job = Job { src, source, id: id.into() };
        match jobs.get(&dst) {
            Some(j) if j.src != job.src || j.source != job.source => bail!(
                "samples '{}' and '{id}': {} and {} would both be prepared as {dst}",
                j.id,
                j.src.display(),
                job.src.display()
            ),
            Some(_) => {}
            None => {
                jobs.insert(dst.clone(), job);
            }
        }
        Ok(dst)
    };
    let mut samples = Vec::with_capacity(m.samples.len());
    for smp in &m.samples {
        let mut p = smp.clone();
        let frame = |rel: &str| (output_rel("frames", rel, ext), m.resolve(rel));
        let (dst, src) = frame(&smp.image);
        p.image = add(dst, src, Source::Frame, &smp.id)?;
        for f in [&mut p.prev, &mut p.next].into_iter().flatten() {
            let (dst, src) = frame(f);
            *f = add(dst, src, Source::Frame, &smp.id)?;
        }
        let image_size = (smp.width, smp.height);
        for (c, rel) in p.translations.iter_mut() {
            let dst = output_rel(&format!("translations/{}", c.name()), rel, ext);
            *rel = add(dst, m.resolve(rel), Source::Translation { image_size }, &smp.id)?;
        }
        for (prefix, f) in [("depth", &mut p.depth), ("dense_depth", &mut p.dense_depth)] {
            if let Some(rel) = f {
                let dst = output_rel(prefix, rel, "png");
                *rel = add(dst, m.resolve(rel), Source::Depth { image_size }, &smp.id)?;
            }
        }
        let rect = s.crop.rect(smp.width, smp.height);
        p.intrinsics =
            augment::scale_intrinsics(smp.intrinsics, rect, image_size, w, h, s.intrinsics_scaling);
        (p.width, p.height) = (w, h);
        samples.push(p);
    }
    Ok((samples, jobs))
}

fn encode_rgb(img: &image::RgbImage, s: &Settings) -> anyhow::Result<Vec<u8>> {
    let mut bytes = Vec::new();
    match s.format {
        ImageFormat::Png => img.write_with_encoder(image::codecs::png::PngEncoder::new(&mut bytes))?,
        ImageFormat::Jpeg => {
            img.write_with_encoder(image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, s.quality))?
        }
    }
    Ok(bytes)
}

/// Makes one output file's bytes.
fn make(job: &Job, s: &Settings) -> anyhow::Result<Vec<u8>> {
    let (h, w) = (s.height, s.width);
    let ctx = || format!("sample '{}': {}", job.id, job.src.display());
    // A decoding error names its file itself.
    let id = || format!("sample '{}'", job.id);
    match &job.source {
        Source::Frame => {
            let (img, _) = augment::load_rgb8(&job.src, &s.crop, w, h).with_context(id)?;
            encode_rgb(&img, s)
        }
        Source::Translation { image_size } => {
            // The loader's rule (`load_translation`): the frames' crop only at the sample's size.
            let dims = image::image_dimensions(&job.src).with_context(ctx)?;
            let crop = if dims == *image_size { s.crop } else { Crop::default() };
            let (img, _) = augment::load_rgb8(&job.src, &crop, w, h).with_context(id)?;
            encode_rgb(&img, s)
        }
        Source::Depth { image_size } => {
            let (dw, dh, d) = depth_png::read(&job.src).with_context(ctx)?;
            let rect = s.crop.rect(image_size.0, image_size.1);
            let out = transform_sparse_depth(&d, (dw, dh), *image_size, rect, w, h);
            Ok(depth_png::png_bytes(w, h, &out).with_context(ctx)?)
        }
    }
}

/// Refuses an output folder inside the input's (the manifest's folder), and settings that differ
/// from those an earlier run wrote to `out`; writes them on the first run.
fn open_output(opts: &Options, settings: &Settings, input_root: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating --out {}", opts.out.display()))?;
    let out = opts.out.canonicalize().with_context(|| format!("--out {}", opts.out.display()))?;
    if out.starts_with(input_root) {
        bail!(
            "--out {} lies inside the input's folder {}: prepared files would mix with the originals",
            opts.out.display(),
            input_root.display()
        );
    }
    let path = opts.out.join(SETTINGS_FILE);
    if path.exists() {
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let earlier: Settings = serde_json::from_str(&text)
            .with_context(|| format!("{}: not prepare settings", path.display()))?;
        if earlier != *settings {
            bail!(
                "{} was prepared with other settings ({}); this run asks for {}: use another --out",
                opts.out.display(),
                serde_json::to_string(&earlier)?,
                serde_json::to_string(settings)?
            );
        }
    } else {
        md4all_runtime::fsutil::write_atomic(&path, serde_json::to_string_pretty(settings)?.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// Parses `--shard I/N` (0 ≤ I < N).
pub fn parse_shard(s: &str) -> Result<(usize, usize), String> {
    let (i, n) = s.split_once('/').ok_or_else(|| format!("--shard {s}: expected I/N, e.g. 0/4"))?;
    let (i, n): (usize, usize) = (
        i.trim().parse().map_err(|_| format!("--shard {s}: '{i}' is not a number"))?,
        n.trim().parse().map_err(|_| format!("--shard {s}: '{n}' is not a number"))?,
    );
    if n == 0 || i >= n {
        return Err(format!("--shard {s}: I must lie in 0..N"));
    }
    Ok((i, n))
}

/// Prepares `opts.manifest` into `opts.out` (see the module docs), with a progress bar.
pub fn prepare(opts: &Options) -> anyhow::Result<Report> {
    let t0 = std::time::Instant::now();
    let m = Manifest::read(&opts.manifest)?;
    let input_root =
        m.root.canonicalize().with_context(|| format!("the folder of {}", opts.manifest.display()))?;
    let settings = Settings {
        source: opts.manifest.canonicalize()?,
        height: opts.size.0,
        width: opts.size.1,
        crop: opts.crop,
        intrinsics_scaling: opts.intrinsics_scaling,
        format: opts.format,
        quality: opts.quality,
    };
    if opts.format == ImageFormat::Jpeg && !(1..=100).contains(&opts.quality) {
        bail!("--quality {}: a JPEG quality lies in 1..=100", opts.quality);
    }
    let (samples, jobs) = plan(&m, &settings)?;
    open_output(opts, &settings, &input_root)?;
    let (index, count) = opts.shard;
    let mine: Vec<(&String, &Job)> =
        jobs.iter().enumerate().filter(|(i, _)| i % count == index).map(|(_, j)| j).collect();
    let bar = md4all_runtime::logging::progress(mine.len() as u64, "prepare");
    let written = std::sync::atomic::AtomicUsize::new(0);
    let bytes = std::sync::atomic::AtomicU64::new(0);
    mine.par_iter().try_for_each(|(dst, job)| -> anyhow::Result<()> {
        let path = opts.out.join(dst);
        if !path.exists() {
            let data = make(job, &settings)?;
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            }
            md4all_runtime::fsutil::write_atomic(&path, &data)
                .with_context(|| format!("writing {}", path.display()))?;
            written.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            bytes.fetch_add(data.len() as u64, std::sync::atomic::Ordering::Relaxed);
        }
        bar.inc(1);
        Ok(())
    })?;
    bar.finish_and_clear();
    let written = written.into_inner();
    let missing = jobs.keys().filter(|dst| !opts.out.join(dst).exists()).count();
    let manifest = (missing == 0)
        .then(|| -> anyhow::Result<PathBuf> {
            let name = opts.manifest.file_name().context("the manifest has no file name")?;
            let path = opts.out.join(name);
            Manifest { root: opts.out.clone(), samples }.write(&path)?;
            Ok(path)
        })
        .transpose()?;
    Ok(Report {
        samples: m.samples.len(),
        files: jobs.len(),
        written,
        existing: mine.len() - written,
        bytes_written: bytes.into_inner(),
        manifest,
        missing,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_paths_stay_below_their_prefix() {
        assert_eq!(output_rel("frames", "images/a/001.jpg", "png"), "frames/images/a/001.png");
        assert_eq!(output_rel("frames", "./x.y/001", "jpg"), "frames/x.y/001.jpg");
        assert_eq!(
            output_rel("translations/night", "../tr/night/001.png", "png"),
            "translations/night/__/tr/night/001.png"
        );
        assert_eq!(output_rel("depth", "/abs/d.png", "png"), "depth/abs/d.png");
    }

    #[test]
    fn shards_parse() {
        assert_eq!(parse_shard("1/4"), Ok((1, 4)));
        assert!(parse_shard("4/4").unwrap_err().contains("0..N"));
        assert!(parse_shard("2").unwrap_err().contains("I/N"));
    }
}
