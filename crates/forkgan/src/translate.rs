//! `forkgan translate`: a folder (recursively) or a manifest in, translations out under the same
//! relative paths, plus a translations manifest for the depth trainer.
//!
//! - as md4all's `translate_simple.py`: the translator's crop (RobotCar: the top 1280×768), a
//!   Lanczos resize to the network size (by default the translator's training size, md4all's
//!   576×320 or 544×320), translated and written at that size, which is what the depth loader
//!   reads; `--size native` translates at the input's own (cropped) size, fully convolutionally
//!   (reflect-pad to multiples of 4, crop back); `--resize-back` resizes the translation to the
//!   input's (cropped) size;
//! - `--shard I/N` takes every N-th input from the I-th (a job array covers each input once);
//! - resumable: finished outputs are skipped; every write is atomic, so a killed run leaves no
//!   partial file;
//! - never writes inside the input folder;
//! - an undecodable input stops the run naming its path, or with `--skip-bad` is counted.
use crate::model::Translator;
use anyhow::{bail, Context};
use md4all_dataset::augment::{self, Crop, Planar};
use md4all_dataset::manifest::{write_jsonl, Translation};
use md4all_dataset::Condition;
use md4all_runtime::fsutil::write_atomic;
use serde::Serialize;
use std::path::{Path, PathBuf};
use tch::{Kind, Tensor};

pub use md4all_dataset::folder::{check_outside, inputs, Input};

/// `I/N`: this job's share of the inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl std::str::FromStr for Shard {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        let (i, n) = s.split_once('/').with_context(|| format!("--shard '{s}': expected I/N, e.g. 0/8"))?;
        let index: usize = i.trim().parse().with_context(|| format!("--shard '{s}': bad index"))?;
        let count: usize = n.trim().parse().with_context(|| format!("--shard '{s}': bad count"))?;
        if count == 0 || index >= count {
            bail!("--shard '{s}': need 0 ≤ I < N");
        }
        Ok(Self { index, count })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

md4all_runtime::serialize_as_display!(Shard);

impl Shard {
    pub const ALL: Shard = Shard { index: 0, count: 1 };
    pub fn take<T: Clone>(&self, items: &[T]) -> Vec<T> {
        items.iter().skip(self.index).step_by(self.count).cloned().collect()
    }
    /// The translations manifest of this shard.
    pub fn manifest_name(&self) -> String {
        if self.count == 1 {
            "translations.jsonl".into()
        } else {
            format!("translations.shard-{}-of-{}.jsonl", self.index, self.count)
        }
    }
}

/// The size translations are made at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TranslateSize {
    /// The translator's training size (md4all: the depth network's).
    Train,
    /// `(height, width)`.
    Fixed(u32, u32),
    /// The input's own size after the crop.
    Native,
}

impl std::str::FromStr for TranslateSize {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "train" => Ok(Self::Train),
            "native" => Ok(Self::Native),
            _ => md4all_runtime::cli::parse_hw(s)
                .map(|(h, w)| Self::Fixed(h, w))
                .with_context(|| format!("--size '{s}': HxW, `train` or `native`")),
        }
    }
}

impl std::fmt::Display for TranslateSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Train => write!(f, "train"),
            Self::Native => write!(f, "native"),
            Self::Fixed(h, w) => write!(f, "{h}x{w}"),
        }
    }
}

md4all_runtime::serialize_as_display!(TranslateSize);

pub struct TranslateOptions {
    pub input: PathBuf,
    pub out: PathBuf,
    pub condition: Condition,
    pub batch: usize,
    pub shard: Shard,
    /// The size the inputs are resized to and translated at.
    pub size: TranslateSize,
    /// Resize each translation back to its input's (cropped) size before writing it.
    pub resize_back: bool,
    /// Cut from every input before the resize; None = the translator's training crop.
    pub crop: Option<Crop>,
    pub skip_bad: bool,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct TranslateReport {
    pub inputs: usize,
    pub translated: usize,
    pub skipped_existing: usize,
    pub skipped_bad: usize,
    pub seconds: f64,
    pub images_per_second: f64,
    pub manifest: String,
}

fn planar_to_tensor(p: &Planar) -> Tensor {
    Tensor::from_slice(&p.data).view([1, 3, p.height as i64, p.width as i64])
}

fn encode(rgb: &image::RgbImage, path: &Path) -> anyhow::Result<Vec<u8>> {
    let mut bytes = std::io::Cursor::new(Vec::new());
    let format = image::ImageFormat::from_path(path).unwrap_or(image::ImageFormat::Png);
    let format = if matches!(format, image::ImageFormat::Jpeg) { format } else { image::ImageFormat::Png };
    rgb.write_to(&mut bytes, format).with_context(|| format!("encoding {}", path.display()))?;
    Ok(bytes.into_inner())
}

/// Translates the inputs with `tr`; `on_image` ticks a progress bar.
pub fn translate(
    tr: &Translator,
    opts: &TranslateOptions,
    on_image: &dyn Fn(),
) -> anyhow::Result<TranslateReport> {
    let (all, root) = inputs(&opts.input)?;
    check_outside(&root, &opts.out)?;
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let mine = opts.shard.take(&all);
    let mut report = TranslateReport { inputs: mine.len(), ..Default::default() };
    let t0 = std::time::Instant::now();
    let crop = opts.crop.unwrap_or(tr.cfg.image.crop);
    let (tw, th) = (tr.cfg.image.width, tr.cfg.image.height);
    let mut pending: Vec<Input> = Vec::new();
    for inp in &mine {
        if opts.out.join(&inp.rel).exists() {
            report.skipped_existing += 1;
            on_image();
        } else {
            pending.push(inp.clone());
        }
    }
    for chunk in pending.chunks(opts.batch.max(1)) {
        // One failure either stops the run or is skipped.
        let mut ok: Vec<Decoded> = Vec::new();
        for (inp, r) in decode(chunk, &crop, opts.size, (tw, th)) {
            match r {
                Ok((p, size)) => ok.push((inp, p, size)),
                Err(e) if opts.skip_bad => {
                    tracing::warn!("skipping {e:#}");
                    report.skipped_bad += 1;
                    on_image();
                }
                Err(e) => return Err(e),
            }
        }
        // Same-size images go through the network together.
        let mut i = 0;
        while i < ok.len() {
            let (w, h) = (ok[i].1.width, ok[i].1.height);
            let j = (i..ok.len()).find(|&k| (ok[k].1.width, ok[k].1.height) != (w, h)).unwrap_or(ok.len());
            translate_group(tr, opts, &ok[i..j], &mut report, on_image)?;
            i = j;
        }
    }
    // The manifest lists every output of this shard that exists now.
    let records: Vec<Translation> = mine
        .iter()
        .filter(|inp| opts.out.join(&inp.rel).exists())
        .map(|inp| Translation { id: inp.id.clone(), condition: opts.condition, image: inp.rel.clone() })
        .collect();
    let manifest = opts.out.join(opts.shard.manifest_name());
    write_jsonl(&manifest, &records)?;
    report.manifest = manifest.display().to_string();
    report.seconds = t0.elapsed().as_secs_f64();
    report.images_per_second = report.translated as f64 / report.seconds.max(1e-9);
    Ok(report)
}

/// An input decoded for the network: the planar image and its size after the crop.
type Decoded = (Input, Planar, (u32, u32));

/// One input's decoding: the planar image and its size after the crop, or why it failed.
type Decoding = (Input, anyhow::Result<(Planar, (u32, u32))>);

/// Decodes `chunk` in parallel: each input cropped and resized to the translation size.
fn decode(chunk: &[Input], crop: &augment::Crop, size: TranslateSize, (tw, th): (u32, u32)) -> Vec<Decoding> {
    use rayon::prelude::*;
    chunk
        .par_iter()
        .map(|inp| {
            let r = image::image_dimensions(&inp.path)
                .map_err(|e| anyhow::anyhow!("{}: cannot read image: {e}", inp.path.display()))
                .and_then(|(w, h)| {
                    let (_, _, cw, ch) = crop.rect(w, h);
                    let (lw, lh) = match size {
                        TranslateSize::Train => (tw, th),
                        TranslateSize::Fixed(h, w) => (w, h),
                        TranslateSize::Native => (cw, ch),
                    };
                    let (p, _) = augment::load(&inp.path, crop, lw, lh)?;
                    Ok((p, (cw, ch)))
                });
            (inp.clone(), r)
        })
        .collect()
}

/// Translates a group of same-size inputs in one batch and writes each translation.
fn translate_group(
    tr: &Translator,
    opts: &TranslateOptions,
    group: &[Decoded],
    report: &mut TranslateReport,
    on_image: &dyn Fn(),
) -> anyhow::Result<()> {
    let (w, h) = (group[0].1.width, group[0].1.height);
    if (w as i64) < crate::generator::MIN_SIDE || (h as i64) < crate::generator::MIN_SIDE {
        bail!(
            "{}: {w}×{h} is smaller than the {} px the generator needs",
            group[0].0.path.display(),
            crate::generator::MIN_SIDE
        );
    }
    let batch = Tensor::cat(&group.iter().map(|(_, p, _)| planar_to_tensor(p)).collect::<Vec<_>>(), 0)
        .to_device(tr.device);
    if tr.cfg.net.inference_noise {
        // The port's noise at inference: a draw fixed by the batch's first input, so a resumed
        // or sharded run writes what an unbroken one would.
        tch::manual_seed(md4all_runtime::device::step_seed(tr.cfg.seed, fnv1a(&group[0].0.rel)) as i64);
    }
    let out = tch::no_grad(|| crate::generator::translate_any_size(&tr.generator, &(batch * 2.0 - 1.0)));
    let out = ((out + 1.0) / 2.0).clamp(0.0, 1.0).to_device(tch::Device::Cpu).to_kind(Kind::Float);
    for (k, (inp, _, (sw, sh))) in group.iter().enumerate() {
        let mut rgb = md4all_runtime::images::tensor_to_rgb(&out.get(k as i64));
        if opts.resize_back && (rgb.width(), rgb.height()) != (*sw, *sh) {
            rgb = image::imageops::resize(&rgb, *sw, *sh, image::imageops::FilterType::Lanczos3);
        }
        let dst = opts.out.join(&inp.rel);
        if let Some(d) = dst.parent() {
            std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
        }
        write_atomic(&dst, &encode(&rgb, &dst)?).with_context(|| format!("writing {}", dst.display()))?;
        report.translated += 1;
        on_image();
    }
    Ok(())
}

/// FNV-1a of a path: a stable seed per input.
fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_every_input_exactly_once() {
        let items: Vec<usize> = (0..23).collect();
        for n in [1, 2, 3, 8, 30] {
            let mut seen: Vec<usize> =
                (0..n).flat_map(|i| Shard { index: i, count: n }.take(&items)).collect();
            seen.sort();
            assert_eq!(seen, items, "{n} shards");
        }
        assert_eq!("2/8".parse::<Shard>().unwrap(), Shard { index: 2, count: 8 });
        assert!("8/8".parse::<Shard>().is_err());
        assert!("x".parse::<Shard>().is_err());
        assert_eq!(Shard::ALL.manifest_name(), "translations.jsonl");
    }
}
