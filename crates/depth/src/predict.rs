//! `md4all-depth predict`: a folder (recursively) or a manifest in; for every image, under its
//! relative path in `--out`:
//! - `<stem>_depth.png`: 16-bit depth at the input's resolution (metres × 256, the KITTI
//!   convention our ground truth uses);
//! - `<stem>_depth_color.png`: the depth coloured by inverse depth, with a labelled colour bar;
//! - `<stem>_side.png` (with `--side-by-side`): the input beside the coloured depth.
//!
//! With `--format md4all`, what md4all's `test_simple.py` writes (`trainer.py`, `predict_step`;
//! <https://github.com/md4all/md4all>): `<name>_depth.npy`, the depth (1 / scaled disparity) at the
//! network size as float32 `[1, H, W]`, and `<name>_inv_depth.jpg`, the inverse depth divided by
//! its 95th percentile and coloured (magma here, plasma there), `<name>` being the file name up to
//! its first dot.
//!
//! Finished images are skipped (resumable), every write is atomic, and `--out` may not lie
//! inside the input folder.
use crate::eval::{upsample_depth, Predictor};
use anyhow::Context;
use md4all_dataset::augment::{self, Crop};
use md4all_dataset::folder::{check_outside, inputs, Input};
use md4all_dataset::Condition;
use md4all_runtime::fsutil::write_atomic;
use md4all_runtime::images::{colorize_depth_scaled, colour_bar, hstack, png_bytes};
use serde::Serialize;
use std::path::{Path, PathBuf};
use tch::{Device, Tensor};

/// What `predict` writes per image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum OutputFormat {
    /// 16-bit depth PNG at the input's size and the coloured depth with its colour bar.
    #[default]
    Png,
    /// md4all's `test_simple.py`: `<name>_depth.npy` at the network size and `<name>_inv_depth.jpg`.
    Md4all,
}

pub struct PredictOptions {
    pub input: PathBuf,
    pub format: OutputFormat,
    pub out: PathBuf,
    /// The condition label of folder inputs (manifests carry their own).
    pub condition: Condition,
    pub post_process: bool,
    pub side_by_side: bool,
    pub batch: usize,
    pub progress: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct PredictReport {
    pub images: usize,
    pub predicted: usize,
    pub skipped_existing: usize,
    pub seconds: f64,
    pub images_per_second: f64,
}

/// The output paths of one input: (16-bit depth, coloured, side by side).
pub fn output_paths(out: &Path, rel: &str) -> (PathBuf, PathBuf, PathBuf) {
    let rel = Path::new(rel);
    let stem = rel.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let dir = out.join(rel.parent().unwrap_or(Path::new("")));
    (
        dir.join(format!("{stem}_depth.png")),
        dir.join(format!("{stem}_depth_color.png")),
        dir.join(format!("{stem}_side.png")),
    )
}

/// md4all's output paths of one input: (`<name>_depth.npy`, `<name>_inv_depth.jpg`), `<name>`
/// being the file name up to its first dot (`os.path.basename(p).split('.')[0]`).
pub fn md4all_output_paths(out: &Path, rel: &str) -> (PathBuf, PathBuf) {
    let rel = Path::new(rel);
    let file = rel.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let name = file.split('.').next().unwrap_or_default().to_string();
    let dir = out.join(rel.parent().unwrap_or(Path::new("")));
    (dir.join(format!("{name}_depth.npy")), dir.join(format!("{name}_inv_depth.jpg")))
}

/// A float32 array as NumPy's `.npy` (format 1.0, little endian, C order).
pub fn npy_bytes(shape: &[usize], data: &[f32]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let dims = if dims.len() == 1 { format!("{},", dims[0]) } else { dims.join(", ") };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({dims}), }}");
    // Magic (6) + version (2) + length (2) + header + '\n', padded to a multiple of 64.
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// md4all's `viz_inv_depth`: the inverse depth over its 95th percentile (numpy's linear
/// interpolation), clipped to [0, 1], coloured.
pub fn md4all_inv_depth_image(disparity: &[f32], width: u32, height: u32) -> image::RgbImage {
    let mut sorted: Vec<f32> = disparity.to_vec();
    sorted.sort_by(f32::total_cmp);
    let pos = 0.95 * (sorted.len().max(1) - 1) as f64;
    let (lo, frac) = (pos.floor() as usize, pos - pos.floor());
    let hi = (lo + 1).min(sorted.len() - 1);
    let p95 = sorted[lo] as f64 + frac * (sorted[hi] as f64 - sorted[lo] as f64);
    image::RgbImage::from_fn(width, height, |x, y| {
        let v = disparity[(y * width + x) as usize] as f64 / (p95 + 1e-6);
        image::Rgb(md4all_runtime::images::magma(v.clamp(0.0, 1.0) as f32))
    })
}

/// Writes `bytes` to `path` atomically, creating its folder.
fn write_file(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    write_atomic(path, bytes).with_context(|| format!("writing {}", path.display()))
}

fn write_png(path: &Path, img: &image::RgbImage) -> anyhow::Result<()> {
    write_file(path, &png_bytes(img))
}

fn write_depth16(path: &Path, width: u32, height: u32, depth: &[f32]) -> anyhow::Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    md4all_dataset::depth_png::write(path, width, height, depth)
        .with_context(|| format!("writing {}", path.display()))
}

/// The coloured depth with its colour bar on the right.
pub fn coloured_with_bar(depth: &[f32], width: u32, height: u32) -> image::RgbImage {
    let (img, vmax) = colorize_depth_scaled(depth, width, height, 0);
    let bar = colour_bar(height, vmax);
    hstack(&[img, bar], 0)
}

/// Runs the prediction over every input.
pub fn predict(predictor: &Predictor, opts: &PredictOptions) -> anyhow::Result<PredictReport> {
    let (all, root) = inputs(&opts.input)?;
    check_outside(&root, &opts.out)?;
    let todo: Vec<&Input> = all
        .iter()
        .filter(|i| match opts.format {
            OutputFormat::Png => {
                let (d, c, s) = output_paths(&opts.out, &i.rel);
                !(d.exists() && c.exists() && (!opts.side_by_side || s.exists()))
            }
            OutputFormat::Md4all => {
                let (n, j) = md4all_output_paths(&opts.out, &i.rel);
                !(n.exists() && j.exists())
            }
        })
        .collect();
    let (h, w) = predictor.size();
    let bar = md4all_runtime::logging::progress(todo.len() as u64, "predict");
    if !opts.progress {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let t0 = std::time::Instant::now();
    for chunk in todo.chunks(opts.batch.max(1)) {
        let mut planes = Vec::new();
        let mut sizes = Vec::new();
        for i in chunk {
            let (p, size) = augment::load(&i.path, &Crop::default(), w, h)?;
            planes.push(Tensor::from_slice(&p.data).view([1, 3, h as i64, w as i64]));
            sizes.push(size);
        }
        let x = Tensor::cat(&planes, 0);
        let conditions: Vec<Condition> =
            chunk.iter().map(|i| i.condition.unwrap_or(opts.condition)).collect();
        let disp = predictor.disparity(&x, &conditions, opts.post_process).to_device(Device::Cpu);
        for (k, i) in chunk.iter().enumerate() {
            if opts.format == OutputFormat::Md4all {
                let d = disp.get(k as i64);
                let (dh, dw) = (d.size()[1] as usize, d.size()[2] as usize);
                let inv: Vec<f32> = Vec::try_from(d.flatten(0, -1))?;
                let depth: Vec<f32> = inv.iter().map(|v| 1.0 / v).collect();
                let (np, jp) = md4all_output_paths(&opts.out, &i.rel);
                write_file(&np, &npy_bytes(&[1, dh, dw], &depth))?;
                let img = md4all_inv_depth_image(&inv, dw as u32, dh as u32);
                let mut jpg = Vec::new();
                image::DynamicImage::ImageRgb8(img)
                    .write_to(&mut std::io::Cursor::new(&mut jpg), image::ImageFormat::Jpeg)?;
                write_file(&jp, &jpg)?;
                bar.inc(1);
                continue;
            }
            let (sw, sh) = sizes[k];
            let depth = upsample_depth(&disp.get(k as i64).unsqueeze(0).reciprocal(), sh as i64, sw as i64);
            let values: Vec<f32> = Vec::try_from(depth.flatten(0, -1))?;
            let (dp, cp, sp) = output_paths(&opts.out, &i.rel);
            write_depth16(&dp, sw, sh, &values)?;
            let coloured = coloured_with_bar(&values, sw, sh);
            write_png(&cp, &coloured)?;
            if opts.side_by_side {
                let input =
                    image::open(&i.path).with_context(|| format!("{}", i.path.display()))?.into_rgb8();
                write_png(&sp, &hstack(&[input, coloured], 2))?;
            }
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    Ok(PredictReport {
        images: all.len(),
        predicted: todo.len(),
        skipped_existing: all.len() - todo.len(),
        seconds: secs,
        images_per_second: todo.len() as f64 / secs.max(1e-9),
    })
}
