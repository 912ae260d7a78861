//! The batch loader: decodes, crops, resizes, mixes, jitters, noises and flips samples on the
//! rayon pool, and hands batches to the training thread with a bounded prefetch, so the trainer
//! never waits for the disk while the queue is full.
//!
//! The loader's batches are [`HostBatch`]es: images as the augmentation leaves them (8-bit RGB,
//! `[B, 3, H, W]` u8, with md4all's PIL arithmetic) and the normalization of each image as a
//! per-sample, per-channel map. [`HostBatch::to_device`] copies them to the training device and
//! makes the network inputs there, so a GPU receives a quarter of the bytes, and the loader's
//! workers spend no time on float conversion (docs/design/data.md §4.11). What a [`Batch`] holds
//! on its device (B samples, `[B, 3, H, W]` f32 unless said):
//! - `color[f]`: the clean original frames in [0, 1] (f = 0 keyframe, 1 previous, 2 next),
//!   flipped with the sample — the images every loss uses;
//! - `depth_input`: the depth net's keyframe input — the original or (with probability x) a
//!   translation, then jittered, noised, flipped, normalized by its (target) condition;
//! - `pose_inputs[f]`: the pose net's frames — originals with the same jitter and the same noise
//!   pattern per frame as the depth input, normalized by the sample's own condition;
//! - `teacher_input`: the original keyframe, flipped with the sample but never jittered, noised or
//!   translated, normalized by its own condition (md4all-DD's teacher);
//! - `intrinsics` `[B, 4]` (fx, fy, cx, cy at the network size, after crop, resize and flip),
//!   `translation` `[B, 2]` (ego translation to prev and next, NaN when unknown),
//!   `depth` `[B, 1, H, W]` (sparse ground truth at the network size, 0 = invalid) when asked.
use crate::augment::{
    self, Crop, IntrinsicsScaling, Jitter, JitterConfig, LoadError, NoiseConfig, PixelArithmetic, Planar,
    Reduction,
};
use crate::manifest::{Manifest, Sample};
use crate::mix::Mixer;
use crate::normalize::{Accumulator, Affine, Normalization};
use crate::rng::{Purpose, SampleRng};
use crate::Condition;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use tch::Tensor;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoaderConfig {
    /// Network input height and width (px). md4all nuScenes: 320×576.
    pub height: u32,
    pub width: u32,
    /// Samples per batch. md4all: 16.
    pub batch_size: usize,
    /// Load the previous and next frames (self-supervised training).
    pub neighbours: bool,
    /// Load the sparse ground truth at the network size.
    pub depth: bool,
    /// Cut away before resizing (RobotCar: bottom 0.2).
    pub crop: Crop,
    /// How the intrinsics follow the crop and the resize. md4all: md4all.
    #[serde(default)]
    pub intrinsics_scaling: IntrinsicsScaling,
    /// Colour jitter (None: off). md4all: p = 1, ±0.2, hue ±0.05.
    pub jitter: Option<JitterConfig>,
    /// Horizontal flip of the whole sample. 0.5.
    pub flip_probability: f64,
    /// Noise on the network inputs (probability 0: off).
    pub noise: NoiseConfig,
    /// The arithmetic of the jitter and the noise. md4all: pil8.
    #[serde(default)]
    pub arithmetic: PixelArithmetic,
    /// The easy/translated mixer (None: originals only).
    pub mix: Option<Mixer>,
    pub normalization: Normalization,
    /// Shuffle every epoch (deterministically per seed and epoch).
    pub shuffle: bool,
    /// Drop a last, smaller batch.
    pub drop_last: bool,
    /// An epoch lists the samples this many times (md4all's TRAINING.REPEAT = 2).
    pub repeat: usize,
    /// Batches decoded ahead of the trainer.
    pub prefetch: usize,
    /// Skip samples whose files fail to load (counted and logged) instead of stopping.
    pub skip_bad: bool,
    /// A random `[height, width]` crop of every frame after the resize (ForkGAN's load → crop).
    #[serde(default)]
    pub random_crop: Option<[u32; 2]>,
    /// Decoding threads: 0 = the global rayon pool, 1 = the producer thread alone, N = a pool
    /// of N. On a CPU that also trains, 1 keeps the loader from fighting libtorch's OpenMP
    /// threads for the cores (idle rayon workers spin, and OpenMP's barriers then wait on them).
    #[serde(default)]
    pub workers: usize,
    /// How frames and translations reach the network size: one Lanczos-3 resize (md4all), or a
    /// block mean first (faster; within a level or two of it, docs/design/data.md §4.8).
    #[serde(default)]
    pub reduction: Reduction,
    /// Data-parallel training: this process's share of every epoch (docs/design/toolkit.md §5).
    #[serde(default)]
    pub shard: Shard,
}

/// One rank's share of an epoch: global batch `k` is entries `k·B·ranks …` of the epoch's order
/// (`B` the per-rank batch size), and rank `r` takes the `r`-th `B` of them, so the ranks of a
/// step see together exactly the samples one process with a batch of `B·ranks` would, no entry
/// twice and none skipped. With more than one rank a last, partial global batch is dropped
/// (every rank must take part in every step).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shard {
    pub rank: usize,
    pub ranks: usize,
}

impl Default for Shard {
    fn default() -> Self {
        Self { rank: 0, ranks: 1 }
    }
}

impl LoaderConfig {
    /// The size of the images a batch holds: the crop size, else the network size.
    pub fn output_size(&self) -> (u32, u32) {
        match self.random_crop {
            Some([h, w]) => (h.min(self.height), w.min(self.width)),
            None => (self.height, self.width),
        }
    }
}

impl Default for LoaderConfig {
    fn default() -> Self {
        Self {
            height: 320,
            width: 576,
            batch_size: 16,
            neighbours: true,
            depth: false,
            crop: Crop::default(),
            intrinsics_scaling: IntrinsicsScaling::Md4all,
            jitter: Some(JitterConfig::default()),
            flip_probability: 0.5,
            noise: NoiseConfig::default(),
            arithmetic: PixelArithmetic::Pil8,
            mix: None,
            normalization: Normalization::Dataset,
            shuffle: true,
            drop_last: true,
            repeat: 1,
            prefetch: 2,
            skip_bad: false,
            random_crop: None,
            workers: 0,
            reduction: Reduction::None,
            shard: Shard::default(),
        }
    }
}

/// One sample as the networks see it (the fields of a [`Batch`] for one sample, on the CPU):
/// [`Loader::item`], for inspecting what the loader makes.
#[derive(Debug, Clone)]
pub struct Item {
    pub index: usize,
    pub id: String,
    pub color: Vec<Planar>,
    pub depth_input: Planar,
    pub pose_inputs: Vec<Planar>,
    pub teacher_input: Planar,
    pub intrinsics: [f64; 4],
    pub translation: [f64; 2],
    pub depth: Option<Vec<f32>>,
    pub condition: Condition,
    pub depth_condition: Condition,
    pub translated: Option<Condition>,
    pub flipped: bool,
    pub noised: bool,
}

/// A collated batch (see the module docs).
#[derive(Debug)]
pub struct Batch {
    pub epoch: u64,
    /// Position of the batch in its epoch.
    pub batch: usize,
    pub ids: Vec<String>,
    pub color: Vec<Tensor>,
    pub depth_input: Tensor,
    pub pose_inputs: Vec<Tensor>,
    pub teacher_input: Tensor,
    pub intrinsics: Tensor,
    pub translation: Tensor,
    pub depth: Option<Tensor>,
    pub condition: Vec<Condition>,
    pub depth_condition: Vec<Condition>,
    pub translated: Vec<Option<Condition>>,
    pub flipped: Vec<bool>,
    pub noised: Vec<bool>,
}

/// `t` on `device`: to a GPU from pinned (page-locked) host memory with `non_blocking`, so the
/// call returns before the copy ends and the copy runs in the stream's order, ahead of the
/// kernels that use it; on its own device the same tensor (no copy).
fn stage(t: &Tensor, device: tch::Device) -> Tensor {
    if t.device() == device {
        return t.shallow_clone();
    }
    let host = if device.is_cuda() && t.device() == tch::Device::Cpu {
        t.pin_memory(device)
    } else {
        t.shallow_clone()
    };
    host.to_device_(device, host.kind(), true, false)
}

impl Batch {
    /// The batch with its tensors on `device` ([`stage`]: a trainer stages the next batch this
    /// way while it steps on the current one). On the CPU the tensors are the same ones.
    pub fn to_device(&self, device: tch::Device) -> Batch {
        let move_ = |t: &Tensor| stage(t, device);
        Batch {
            epoch: self.epoch,
            batch: self.batch,
            ids: self.ids.clone(),
            color: self.color.iter().map(move_).collect(),
            depth_input: move_(&self.depth_input),
            pose_inputs: self.pose_inputs.iter().map(move_).collect(),
            teacher_input: move_(&self.teacher_input),
            intrinsics: move_(&self.intrinsics),
            translation: move_(&self.translation),
            depth: self.depth.as_ref().map(move_),
            condition: self.condition.clone(),
            depth_condition: self.depth_condition.clone(),
            translated: self.translated.clone(),
            flipped: self.flipped.clone(),
            noised: self.noised.clone(),
        }
    }

    /// Samples `start .. start + len` of the batch (views of its tensors): a micro-batch.
    pub fn narrow(&self, start: usize, len: usize) -> Batch {
        let t = |x: &Tensor| x.narrow(0, start as i64, len as i64);
        let v = |x: &[Condition]| x[start..start + len].to_vec();
        Batch {
            epoch: self.epoch,
            batch: self.batch,
            ids: self.ids[start..start + len].to_vec(),
            color: self.color.iter().map(t).collect(),
            depth_input: t(&self.depth_input),
            pose_inputs: self.pose_inputs.iter().map(t).collect(),
            teacher_input: t(&self.teacher_input),
            intrinsics: t(&self.intrinsics),
            translation: t(&self.translation),
            depth: self.depth.as_ref().map(t),
            condition: v(&self.condition),
            depth_condition: v(&self.depth_condition),
            translated: self.translated[start..start + len].to_vec(),
            flipped: self.flipped[start..start + len].to_vec(),
            noised: self.noised[start..start + len].to_vec(),
        }
    }

    pub fn len(&self) -> usize {
        self.ids.len()
    }
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
}

/// Per-sample normalization maps of one input, `[B, 3]` f32 each: the network input is
/// `(x − mean) · inv` per channel of its [0, 1] image.
#[derive(Debug)]
pub struct Affines {
    pub mean: Tensor,
    pub inv: Tensor,
}

impl Affines {
    fn of(maps: &[Affine]) -> Self {
        let b = maps.len() as i64;
        let mean: Vec<f32> = maps.iter().flat_map(|a| a.mean).collect();
        let inv: Vec<f32> = maps.iter().flat_map(|a| a.inv).collect();
        Self { mean: Tensor::from_slice(&mean).view([b, 3]), inv: Tensor::from_slice(&inv).view([b, 3]) }
    }

    /// `(x − mean) · inv` of the [0, 1] batch `x` `[B, 3, H, W]` on `x`'s device, in place:
    /// elementwise `f32` operations in the order [`Affine::apply`] does them, so the same values
    /// to the bit.
    fn apply_(&self, x: &mut Tensor) {
        let b = x.size()[0];
        let on = |t: &Tensor| stage(t, x.device()).view([b, 3, 1, 1]);
        let (mean, inv) = (on(&self.mean), on(&self.inv));
        let _ = x.g_sub_(&mean).g_mul_(&inv);
    }
}

/// A batch as the loader's workers leave it (see the module docs): the clean frames
/// `[B, 3, H, W]` u8, the augmented inputs `[B, 3, H, W]` u8 (md4all's PIL arithmetic) or f32
/// in [0, 1] (`PixelArithmetic::Float`), and each input's normalization.
/// [`HostBatch::to_device`] makes the [`Batch`] the networks take.
#[derive(Debug)]
pub struct HostBatch {
    pub epoch: u64,
    pub batch: usize,
    pub ids: Vec<String>,
    pub color: Vec<Tensor>,
    pub depth_input: Tensor,
    pub pose_inputs: Vec<Tensor>,
    pub depth_input_affine: Affines,
    pub pose_affines: Vec<Affines>,
    /// The teacher's input is the clean keyframe `color[0]` under this map.
    pub teacher_affine: Affines,
    pub intrinsics: Tensor,
    pub translation: Tensor,
    pub depth: Option<Tensor>,
    pub condition: Vec<Condition>,
    pub depth_condition: Vec<Condition>,
    pub translated: Vec<Option<Condition>>,
    pub flipped: Vec<bool>,
    pub noised: Vec<bool>,
}

/// `[B, 3, H, W]` f32 in [0, 1] of a loader image batch already on its device: 8-bit levels
/// are divided by 255 (by a tensor on the same device: CUDA multiplies by the reciprocal of a
/// host scalar, which differs from `x / 255` for some levels); a float batch is already that.
fn unit(x: &Tensor) -> Tensor {
    if x.kind() != tch::Kind::Uint8 {
        return x.shallow_clone();
    }
    let levels = Tensor::from(255f32).to_device(x.device());
    let mut f = x.to_kind(tch::Kind::Float);
    let _ = f.g_div_(&levels);
    f
}

impl HostBatch {
    /// The batch on `device`, as the networks take it: the bytes are staged there ([`stage`];
    /// a quarter of the floats' size), then converted and normalized there. On the CPU the
    /// conversion runs on the calling thread.
    pub fn to_device(&self, device: tch::Device) -> Batch {
        let color: Vec<Tensor> = self.color.iter().map(|c| unit(&stage(c, device))).collect();
        let normalized = |x: Tensor, a: &Affines| {
            let mut x = x;
            a.apply_(&mut x);
            x
        };
        // A float input is the loader's own tensor: normalize a copy.
        let input = |x: &Tensor, a: &Affines| {
            let x = stage(x, device);
            normalized(if x.kind() == tch::Kind::Uint8 { unit(&x) } else { x.copy() }, a)
        };
        Batch {
            epoch: self.epoch,
            batch: self.batch,
            ids: self.ids.clone(),
            depth_input: input(&self.depth_input, &self.depth_input_affine),
            pose_inputs: self.pose_inputs.iter().zip(&self.pose_affines).map(|(x, a)| input(x, a)).collect(),
            teacher_input: normalized(color[0].copy(), &self.teacher_affine),
            color,
            intrinsics: stage(&self.intrinsics, device),
            translation: stage(&self.translation, device),
            depth: self.depth.as_ref().map(|d| stage(d, device)),
            condition: self.condition.clone(),
            depth_condition: self.depth_condition.clone(),
            translated: self.translated.clone(),
            flipped: self.flipped.clone(),
            noised: self.noised.clone(),
        }
    }

    /// Clean frame `f` on `device`, `[B, 3, H, W]` in [0, 1] (ForkGAN's input), without the rest.
    pub fn frame(&self, f: usize, device: tch::Device) -> Tensor {
        unit(&stage(&self.color[f], device))
    }

    pub fn len(&self) -> usize {
        self.ids.len()
    }
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LoaderError {
    #[error("sample '{id}': {source}")]
    Load { id: String, source: LoadError },
    #[error("sample '{id}': {what}")]
    Sample { id: String, what: String },
}

/// Maps a sparse depth map through the crop `rect` and the resize to the network size: each
/// valid point moves to its new pixel (the nearest wins), so no point is smeared. The map is
/// `depth_size` and covers the same view as the `image_size` image that `rect` is given in (a
/// real dataset's ground truth may stay at the camera's native size while its images are resized:
/// md4all evaluates nuScenes at 1600×900 and RobotCar at 1280×768).
pub(crate) fn transform_sparse_depth(
    depth: &[f32],
    depth_size: (u32, u32),
    image_size: (u32, u32),
    rect: (u32, u32, u32, u32),
    width: u32,
    height: u32,
) -> Vec<f32> {
    let (gx, gy) = (depth_size.0 as f64 / image_size.0 as f64, depth_size.1 as f64 / image_size.1 as f64);
    let (l, t) = (rect.0 as f64 * gx, rect.1 as f64 * gy);
    let (sx, sy) = (width as f64 / (rect.2 as f64 * gx), height as f64 / (rect.3 as f64 * gy));
    let dw = depth_size.0;
    let mut out = vec![0.0f32; (width * height) as usize];
    for (i, &d) in depth.iter().enumerate() {
        if d <= 0.0 {
            continue;
        }
        let (u, v) = ((i as u32 % dw) as f64, (i as u32 / dw) as f64);
        let nu = ((u - l + 0.5) * sx - 0.5).round();
        let nv = ((v - t + 0.5) * sy - 0.5).round();
        if nu < 0.0 || nv < 0.0 || nu >= width as f64 || nv >= height as f64 {
            continue;
        }
        let j = (nv as u32 * width + nu as u32) as usize;
        if out[j] == 0.0 || d < out[j] {
            out[j] = d;
        }
    }
    out
}

/// The loader of one manifest.
pub struct Loader {
    pub manifest: Arc<Manifest>,
    pub config: LoaderConfig,
    pub seed: u64,
    skipped: Arc<AtomicUsize>,
}

impl Loader {
    pub fn new(manifest: Manifest, config: LoaderConfig, seed: u64) -> Self {
        Self { manifest: Arc::new(manifest), config, seed, skipped: Arc::new(AtomicUsize::new(0)) }
    }

    /// Samples skipped so far for failing to load (with `skip_bad`).
    pub fn skipped(&self) -> usize {
        self.skipped.load(Ordering::Relaxed)
    }

    /// Entries of one epoch (samples × repeat).
    pub fn epoch_len(&self) -> usize {
        self.manifest.samples.len() * self.config.repeat.max(1)
    }

    /// This rank's batches per epoch (with one rank, all of them).
    pub fn batches_per_epoch(&self) -> usize {
        let n = self.epoch_len();
        let b = self.config.batch_size.max(1);
        let ranks = self.config.shard.ranks.max(1);
        if self.config.drop_last || ranks > 1 {
            n / (b * ranks)
        } else {
            n.div_ceil(b)
        }
    }

    /// The entries of this rank's batch `batch` in an epoch of `order`.
    fn batch_entries<'o>(&self, order: &'o [usize], batch: usize) -> &'o [usize] {
        let b = self.config.batch_size.max(1);
        let Shard { rank, ranks } = self.config.shard;
        let global = batch * ranks.max(1) + rank;
        &order[(global * b).min(order.len())..((global + 1) * b).min(order.len())]
    }

    /// The order of an epoch's entries (indices into the repeated list).
    pub fn order(&self, epoch: u64) -> Vec<usize> {
        let n = self.epoch_len();
        if self.config.shuffle {
            SampleRng::new(self.seed, epoch, 0, Purpose::Shuffle).permutation(n)
        } else {
            (0..n).collect()
        }
    }

    /// Loads entry `entry` (an index into the repeated list) of `epoch`, as the networks see it:
    /// through a batch of one, so by the same code as every batch.
    pub fn item(&self, epoch: u64, entry: usize) -> Result<Item, LoaderError> {
        let raw = load_item(&self.manifest, &self.config, self.seed, epoch, entry)?;
        let (index, intrinsics, translation, depth) =
            (raw.index, raw.intrinsics, raw.translation, raw.depth.clone());
        let b = collate(epoch, 0, vec![raw], &self.config).to_device(tch::Device::Cpu);
        let (oh, ow) = self.config.output_size();
        let planar = |t: &Tensor| Planar {
            width: ow,
            height: oh,
            data: Vec::<f32>::try_from(t.get(0).flatten(0, -1)).expect("an f32 image"),
        };
        Ok(Item {
            index,
            id: b.ids[0].clone(),
            color: b.color.iter().map(planar).collect(),
            depth_input: planar(&b.depth_input),
            pose_inputs: b.pose_inputs.iter().map(planar).collect(),
            teacher_input: planar(&b.teacher_input),
            intrinsics,
            translation,
            depth,
            condition: b.condition[0],
            depth_condition: b.depth_condition[0],
            translated: b.translated[0],
            flipped: b.flipped[0],
            noised: b.noised[0],
        })
    }

    /// The batches of `epoch` from batch `start` on, produced in the background.
    pub fn epoch(&self, epoch: u64, start: usize) -> BatchIter {
        let order = self.order(epoch);
        let n_batches = self.batches_per_epoch();
        let batches: Vec<Vec<usize>> =
            (start..n_batches).map(|k| self.batch_entries(&order, k).to_vec()).collect();
        let (tx, rx) = sync_channel(self.config.prefetch.max(1));
        let manifest = Arc::clone(&self.manifest);
        let cfg = self.config.clone();
        let seed = self.seed;
        let skipped = Arc::clone(&self.skipped);
        let handle = std::thread::spawn(move || {
            let pool =
                (cfg.workers > 1).then(|| rayon::ThreadPoolBuilder::new().num_threads(cfg.workers).build());
            for (batch, entries) in (start..n_batches).zip(&batches) {
                let load = |&e: &usize| load_item(&manifest, &cfg, seed, epoch, e);
                let items: Vec<Result<RawItem, LoaderError>> = match (&pool, cfg.workers) {
                    (_, 1) => entries.iter().map(load).collect(),
                    (Some(Ok(pool)), _) => pool.install(|| entries.par_iter().map(load).collect()),
                    _ => entries.par_iter().map(load).collect(),
                };
                let mut ok = Vec::with_capacity(items.len());
                let mut failure = None;
                for it in items {
                    match it {
                        Ok(i) => ok.push(i),
                        Err(e) if cfg.skip_bad => {
                            skipped.fetch_add(1, Ordering::Relaxed);
                            tracing::warn!("skipping {e}");
                        }
                        Err(e) => {
                            failure = Some(e);
                            break;
                        }
                    }
                }
                // Items, not tensors, cross the channel: libtorch is only called on the trainer's
                // thread (a libtorch call here would start a second OpenMP team whose idle
                // threads compete with the trainer's for the cores).
                let msg = match failure {
                    Some(e) => Err(e),
                    None if ok.is_empty() => continue,
                    None => Ok((batch, ok)),
                };
                let stop = msg.is_err();
                if tx.send(msg).is_err() || stop {
                    return;
                }
            }
        });
        BatchIter { rx, epoch, cfg: self.config.clone(), _handle: handle }
    }
}

/// The batches of one epoch, as the background producer delivers them (collated into tensors
/// on the calling thread).
pub struct BatchIter {
    rx: Receiver<Result<(usize, Vec<RawItem>), LoaderError>>,
    epoch: u64,
    cfg: LoaderConfig,
    _handle: std::thread::JoinHandle<()>,
}

impl Iterator for BatchIter {
    type Item = Result<HostBatch, LoaderError>;
    fn next(&mut self) -> Option<Self::Item> {
        let msg = self.rx.recv().ok()?;
        Some(msg.map(|(batch, items)| collate(self.epoch, batch, items, &self.cfg)))
    }
}

/// A sample as a worker leaves it: the clean frames as 8-bit RGB, the augmented inputs, and
/// each input's normalization (see [`HostBatch`]).
#[derive(Debug)]
struct RawItem {
    index: usize,
    id: String,
    color: Vec<Vec<u8>>,
    depth_input: Pixels,
    pose_inputs: Vec<Pixels>,
    depth_input_affine: Affine,
    pose_affines: Vec<Affine>,
    teacher_affine: Affine,
    intrinsics: [f64; 4],
    translation: [f64; 2],
    depth: Option<Vec<f32>>,
    condition: Condition,
    depth_condition: Condition,
    translated: Option<Condition>,
    flipped: bool,
    noised: bool,
}

/// An augmented input: 8-bit interleaved RGB (md4all's PIL arithmetic) or planar [0, 1] floats
/// (`PixelArithmetic::Float`).
#[derive(Debug, Clone)]
enum Pixels {
    Rgb8(Vec<u8>),
    Unit(Planar),
}

impl Pixels {
    fn flip(&mut self, width: u32) {
        match self {
            Self::Rgb8(rgb) => flip_rgb8(rgb, width),
            Self::Unit(p) => p.flip_horizontal(),
        }
    }

    /// The image's own statistics over its [0, 1] values (`image` normalization).
    fn stats(&self) -> Accumulator {
        match self {
            Self::Rgb8(rgb) => Accumulator::of_rgb8(rgb),
            Self::Unit(p) => Accumulator::of(&p.data),
        }
    }
}

/// Mirrors interleaved RGB rows of `width` pixels left to right.
fn flip_rgb8(rgb: &mut [u8], width: u32) {
    for row in rgb.chunks_exact_mut(3 * width as usize) {
        let (mut l, mut r) = (0, width as usize - 1);
        while l < r {
            for c in 0..3 {
                row.swap(3 * l + c, 3 * r + c);
            }
            l += 1;
            r -= 1;
        }
    }
}

/// Loads entry `entry` (an index into the repeated list) of `epoch`: decoded, cropped, resized,
/// mixed, jittered, noised and flipped, with the normalization of each input (see the module
/// docs).
fn load_item(
    manifest: &Manifest,
    cfg: &LoaderConfig,
    seed: u64,
    epoch: u64,
    entry: usize,
) -> Result<RawItem, LoaderError> {
    let index = entry % manifest.samples.len();
    let s: &Sample = &manifest.samples[index];
    let (w, h) = (cfg.width, cfg.height);
    let (mut frames, source) = load_frames(manifest, cfg, s)?;
    let rect = cfg.crop.rect(source.0, source.1);
    let mut intrinsics = augment::scale_intrinsics(s.intrinsics, rect, source, w, h, cfg.intrinsics_scaling);
    let (oh, ow) = cfg.output_size();
    let crop_at = crop_offsets(cfg, seed, epoch, entry);
    if let Some((left, top)) = crop_at {
        for f in &mut frames {
            *f = image::imageops::crop_imm(f, left, top, ow, oh).to_image();
        }
        intrinsics[2] -= left as f64;
        intrinsics[3] -= top as f64;
    }
    // The mixer: a translation as the depth input, label = its target condition.
    let available: Vec<Condition> = s.translations.keys().copied().collect();
    let translated = cfg.mix.and_then(|m| m.draw(seed, epoch, entry as u64, &available));
    let translation = match translated {
        Some(c) => {
            let t = load_translation(manifest, cfg, s, c, source)?;
            Some(match crop_at {
                Some((left, top)) => image::imageops::crop_imm(&t, left, top, ow, oh).to_image(),
                None => t,
            })
        }
        None => None,
    };
    let (depth_input, pose_inputs, noised) = jitter_and_noise(cfg, seed, epoch, entry, &frames, translation);
    let flipped = cfg.flip_probability > 0.0
        && SampleRng::new(seed, epoch, entry as u64, Purpose::Flip).uniform() < cfg.flip_probability;
    let depth = if cfg.depth { Some(load_depth(manifest, cfg, s, source, rect, crop_at)?) } else { None };
    let depth_condition = translated.unwrap_or(s.condition);
    let mut item = RawItem {
        index,
        id: s.id.clone(),
        color: frames.into_iter().map(image::RgbImage::into_raw).collect(),
        depth_input,
        pose_inputs,
        depth_input_affine: Affine::IDENTITY,
        pose_affines: Vec::new(),
        teacher_affine: Affine::IDENTITY,
        intrinsics,
        translation: [s.translation_prev.unwrap_or(f64::NAN), s.translation_next.unwrap_or(f64::NAN)],
        depth,
        condition: s.condition,
        depth_condition,
        translated,
        flipped,
        noised,
    };
    if flipped {
        flip_item(&mut item, ow);
    }
    normalize_item(&mut item, &cfg.normalization);
    Ok(item)
}

/// The frames of sample `s` at the network size (the keyframe, then with `cfg.neighbours` the
/// previous and next), and the keyframe's source size, which must be the manifest's.
fn load_frames(
    manifest: &Manifest,
    cfg: &LoaderConfig,
    s: &Sample,
) -> Result<(Vec<image::RgbImage>, (u32, u32)), LoaderError> {
    let (w, h) = (cfg.width, cfg.height);
    let load = |rel: &str| {
        augment::load_rgb8_with(&manifest.resolve(rel), &cfg.crop, w, h, cfg.reduction)
            .map_err(|source| LoaderError::Load { id: s.id.clone(), source })
    };
    let (key, (sw, sh)) = load(&s.image)?;
    if (sw, sh) != (s.width, s.height) {
        return Err(LoaderError::Sample {
            id: s.id.clone(),
            what: format!("{} is {sw}×{sh}, the manifest says {}×{}", s.image, s.width, s.height),
        });
    }
    let mut frames = vec![key];
    if cfg.neighbours {
        for (name, rel) in [("prev", &s.prev), ("next", &s.next)] {
            let rel = rel.as_ref().ok_or_else(|| LoaderError::Sample {
                id: s.id.clone(),
                what: format!("has no {name} frame"),
            })?;
            frames.push(load(rel)?.0);
        }
    }
    Ok((frames, (sw, sh)))
}

/// The random crop's offsets `(left, top)`, one per sample, shared by its frames; `None`
/// without a random crop or when it is the network size.
fn crop_offsets(cfg: &LoaderConfig, seed: u64, epoch: u64, entry: usize) -> Option<(u32, u32)> {
    let (w, h) = (cfg.width, cfg.height);
    let (oh, ow) = cfg.output_size();
    (cfg.random_crop.is_some() && (oh, ow) != (h, w)).then(|| {
        let mut rng = SampleRng::new(seed, epoch, entry as u64, Purpose::Crop);
        (rng.below((w - ow + 1) as usize) as u32, rng.below((h - oh + 1) as usize) as u32)
    })
}

/// The translation of sample `s` into condition `c`, at the network size; `source` is the size
/// of the sample's own image.
fn load_translation(
    manifest: &Manifest,
    cfg: &LoaderConfig,
    s: &Sample,
    c: Condition,
    source: (u32, u32),
) -> Result<image::RgbImage, LoaderError> {
    let rel = &s.translations[&c];
    let path = manifest.resolve(rel);
    let (tw, th) = image::image_dimensions(&path).map_err(|e| LoaderError::Load {
        id: s.id.clone(),
        source: LoadError::Decode { path: path.display().to_string(), cause: e.to_string() },
    })?;
    // A translation at the source size gets the same crop; one at another size (e.g. the
    // network size) is taken whole.
    let crop = if (tw, th) == source { cfg.crop } else { Crop::default() };
    Ok(augment::load_rgb8_with(&path, &crop, cfg.width, cfg.height, cfg.reduction)
        .map_err(|source| LoaderError::Load { id: s.id.clone(), source })?
        .0)
}

/// The depth input and the pose inputs of a sample, from its (cropped) `frames` and, when the
/// mixer chose one, its `translation`: the sample's colour jitter on every one of them, and
/// (with the noise's probability) one noise field per frame, the keyframe's on the depth input
/// too. Returns them with whether they were noised. An untranslated depth
/// input is the keyframe, so it is the keyframe's pose input, which got the same jitter and
/// noise. With [`PixelArithmetic::Pil8`] the images stay 8-bit, as md4all's PIL images do.
fn jitter_and_noise(
    cfg: &LoaderConfig,
    seed: u64,
    epoch: u64,
    entry: usize,
    frames: &[image::RgbImage],
    translation: Option<image::RgbImage>,
) -> (Pixels, Vec<Pixels>, bool) {
    let jitter = cfg
        .jitter
        .as_ref()
        .map(|jc| Jitter::draw(jc, &mut SampleRng::new(seed, epoch, entry as u64, Purpose::Jitter)));
    let mut noise_rng = SampleRng::new(seed, epoch, entry as u64, Purpose::Noise);
    let noised = cfg.noise.probability > 0.0 && noise_rng.uniform() < cfg.noise.probability;
    // One stream per frame's field, drawn in frame order as `augment::noise_field` draws them.
    let seeds: Vec<u64> =
        if noised { frames.iter().map(|_| noise_rng.next_u64()).collect() } else { Vec::new() };
    let jitter = jitter.as_ref();
    let (pose, depth) = match cfg.arithmetic {
        PixelArithmetic::Pil8 => {
            let jittered = |img: &image::RgbImage| {
                let mut rgb = img.as_raw().clone();
                if let Some(j) = jitter {
                    j.apply_rgb8(&mut rgb);
                }
                rgb
            };
            let mut pose: Vec<Vec<u8>> = frames.iter().map(jittered).collect();
            let mut depth = translation.as_ref().map(jittered);
            // Each field is added as it is drawn; the keyframe's goes to the translation too.
            for (f, (&s, p)) in seeds.iter().zip(&mut pose).enumerate() {
                let mut images: Vec<&mut [u8]> = vec![p];
                if let (0, Some(d)) = (f, depth.as_mut()) {
                    images.push(d);
                }
                crate::pil::add_noise_truncating_to(&mut images, augment::noise_values(cfg.noise.kind, s));
            }
            (pose.into_iter().map(Pixels::Rgb8).collect::<Vec<_>>(), depth.map(Pixels::Rgb8))
        }
        PixelArithmetic::Float => {
            let fields: Vec<Vec<f32>> = seeds
                .iter()
                .zip(frames)
                .map(|(&s, f)| augment::noise_values(cfg.noise.kind, s).take(f.as_raw().len()).collect())
                .collect();
            let key_field = fields.first().map(Vec::as_slice);
            let float = |img: &image::RgbImage, field: Option<&[f32]>| {
                let mut p = Planar::from_rgb8(img.width(), img.height(), img.as_raw());
                if let Some(j) = jitter {
                    j.apply(&mut p);
                }
                if let Some(f) = field {
                    augment::add_noise(&mut p, f);
                }
                p
            };
            let pose: Vec<Pixels> = frames
                .iter()
                .enumerate()
                .map(|(f, img)| Pixels::Unit(float(img, fields.get(f).map(Vec::as_slice))))
                .collect();
            (pose, translation.map(|t| Pixels::Unit(float(&t, key_field))))
        }
    };
    let depth = depth.unwrap_or_else(|| pose[0].clone());
    (depth, pose, noised)
}

/// The sparse ground truth of sample `s` at the network size: mapped through the crop `rect` of
/// the `source`-sized image and the resize, then cut at the random crop `crop_at`.
fn load_depth(
    manifest: &Manifest,
    cfg: &LoaderConfig,
    s: &Sample,
    source: (u32, u32),
    rect: (u32, u32, u32, u32),
    crop_at: Option<(u32, u32)>,
) -> Result<Vec<f32>, LoaderError> {
    let (w, h) = (cfg.width, cfg.height);
    let (oh, ow) = cfg.output_size();
    let rel = s
        .depth
        .as_ref()
        .ok_or_else(|| LoaderError::Sample { id: s.id.clone(), what: "has no depth ground truth".into() })?;
    let path = manifest.resolve(rel);
    let (dw, dh, d) = crate::depth_png::read(&path).map_err(|e| LoaderError::Load {
        id: s.id.clone(),
        source: LoadError::Decode { path: path.display().to_string(), cause: e.to_string() },
    })?;
    let mut full = transform_sparse_depth(&d, (dw, dh), source, rect, w, h);
    if let Some((left, top)) = crop_at {
        full = (top..top + oh)
            .flat_map(|y| full[(y * w + left) as usize..(y * w + left + ow) as usize].to_vec())
            .collect();
    }
    Ok(full)
}

/// Flips every image of `item`, its depth map and its intrinsics horizontally (`width`: the
/// images' width).
fn flip_item(item: &mut RawItem, width: u32) {
    for rgb in &mut item.color {
        flip_rgb8(rgb, width);
    }
    for img in item.pose_inputs.iter_mut().chain([&mut item.depth_input]) {
        img.flip(width);
    }
    if let Some(d) = &mut item.depth {
        for row in d.chunks_exact_mut(width as usize) {
            row.reverse();
        }
    }
    item.intrinsics = augment::flip_intrinsics(item.intrinsics, width);
}

/// The normalization of each network input of `item`: the depth input by its (target)
/// condition, the teacher (the clean keyframe) and pose inputs by the sample's own.
fn normalize_item(item: &mut RawItem, normalization: &Normalization) {
    item.depth_input_affine = normalization.affine(item.depth_condition, || item.depth_input.stats());
    item.teacher_affine = normalization.affine(item.condition, || Accumulator::of_rgb8(&item.color[0]));
    item.pose_affines =
        item.pose_inputs.iter().map(|p| normalization.affine(item.condition, || p.stats())).collect();
}

/// A new CPU tensor of `shape` whose elements `write` sets, in the tensor's own memory (no
/// staging buffer).
fn filled<T: tch::kind::Element>(shape: [i64; 4], write: impl FnOnce(&mut [T])) -> Tensor {
    let t = Tensor::empty(shape, (T::KIND, tch::Device::Cpu));
    let n = shape.iter().product::<i64>() as usize;
    // SAFETY: `t` is a new, contiguous tensor of `T` with exactly `n` elements on the CPU, owned
    // here and not shared until it is returned, so its memory is ours to write.
    write(unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut T, n) });
    t
}

/// Planar f32 images as one `[N, 3, H, W]` tensor, copied once.
fn stack(images: &[&[f32]], h: i64, w: i64) -> Tensor {
    let each = (3 * h * w) as usize;
    filled([images.len() as i64, 3, h, w], |dst: &mut [f32]| {
        for (d, i) in dst.chunks_exact_mut(each).zip(images) {
            d.copy_from_slice(&i[..each]);
        }
    })
}

/// Interleaved 8-bit RGB images (`h`×`w` each) as one planar `[N, 3, H, W]` u8 tensor.
fn stack_rgb8(images: &[&[u8]], h: i64, w: i64) -> Tensor {
    let plane = (h * w) as usize;
    filled([images.len() as i64, 3, h, w], |dst: &mut [u8]| {
        for (d, rgb) in dst.chunks_exact_mut(3 * plane).zip(images) {
            let (r, rest) = d.split_at_mut(plane);
            let (g, b) = rest.split_at_mut(plane);
            for (((px, r), g), b) in rgb[..3 * plane].chunks_exact(3).zip(r).zip(g).zip(b) {
                (*r, *g, *b) = (px[0], px[1], px[2]);
            }
        }
    })
}

/// Augmented inputs as one `[N, 3, H, W]` tensor: u8 or f32.
fn stack_pixels(images: &[&Pixels], h: i64, w: i64) -> Tensor {
    match images[0] {
        Pixels::Rgb8(_) => {
            let rgb: Vec<&[u8]> = images
                .iter()
                .map(|p| {
                    if let Pixels::Rgb8(x) = p {
                        x.as_slice()
                    } else {
                        unreachable!("one arithmetic per loader")
                    }
                })
                .collect();
            stack_rgb8(&rgb, h, w)
        }
        Pixels::Unit(_) => {
            let unit: Vec<&[f32]> = images
                .iter()
                .map(|p| {
                    if let Pixels::Unit(x) = p {
                        x.data.as_slice()
                    } else {
                        unreachable!("one arithmetic per loader")
                    }
                })
                .collect();
            stack(&unit, h, w)
        }
    }
}

/// Collates items into a host batch.
fn collate(epoch: u64, batch: usize, items: Vec<RawItem>, cfg: &LoaderConfig) -> HostBatch {
    let (h, w) = cfg.output_size();
    let (h, w) = (h as i64, w as i64);
    let n_frames = items[0].color.len();
    let b = items.len() as i64;
    let color = (0..n_frames)
        .map(|f| stack_rgb8(&items.iter().map(|i| i.color[f].as_slice()).collect::<Vec<_>>(), h, w))
        .collect();
    let pose_inputs = (0..n_frames)
        .map(|f| stack_pixels(&items.iter().map(|i| &i.pose_inputs[f]).collect::<Vec<_>>(), h, w))
        .collect();
    let depth_input = stack_pixels(&items.iter().map(|i| &i.depth_input).collect::<Vec<_>>(), h, w);
    let affines = |f: &dyn Fn(&RawItem) -> Affine| Affines::of(&items.iter().map(f).collect::<Vec<_>>());
    let k: Vec<f32> = items.iter().flat_map(|i| i.intrinsics.map(|v| v as f32)).collect();
    let t: Vec<f32> = items.iter().flat_map(|i| i.translation.map(|v| v as f32)).collect();
    let depth = cfg.depth.then(|| {
        let d: Vec<f32> = items.iter().flat_map(|i| i.depth.clone().unwrap_or_default()).collect();
        Tensor::from_slice(&d).view([b, 1, h, w])
    });
    HostBatch {
        epoch,
        batch,
        ids: items.iter().map(|i| i.id.clone()).collect(),
        color,
        depth_input,
        pose_inputs,
        depth_input_affine: affines(&|i| i.depth_input_affine),
        pose_affines: (0..n_frames).map(|f| affines(&|i| i.pose_affines[f])).collect(),
        teacher_affine: affines(&|i| i.teacher_affine),
        intrinsics: Tensor::from_slice(&k).view([b, 4]),
        translation: Tensor::from_slice(&t).view([b, 2]),
        depth,
        condition: items.iter().map(|i| i.condition).collect(),
        depth_condition: items.iter().map(|i| i.depth_condition).collect(),
        translated: items.iter().map(|i| i.translated).collect(),
        flipped: items.iter().map(|i| i.flipped).collect(),
        noised: items.iter().map(|i| i.noised).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::augment::NoiseKind;

    /// Jitter and noise applied one image and one operation at a time, each converting to 8 bits
    /// and back: the plain reading of md4all's transforms that `jitter_and_noise` must equal.
    fn one_at_a_time(cfg: &LoaderConfig, entry: usize, depth: &mut Planar, pose: &mut [Planar]) -> bool {
        if let Some(jc) = &cfg.jitter {
            let jitter = Jitter::draw(jc, &mut SampleRng::new(3, 1, entry as u64, Purpose::Jitter));
            jitter.apply_with(depth, cfg.arithmetic);
            for p in pose.iter_mut() {
                jitter.apply_with(p, cfg.arithmetic);
            }
        }
        let mut noise_rng = SampleRng::new(3, 1, entry as u64, Purpose::Noise);
        let noised = cfg.noise.probability > 0.0 && noise_rng.uniform() < cfg.noise.probability;
        if noised {
            for (f, p) in pose.iter_mut().enumerate() {
                let field = augment::noise_field(cfg.noise.kind, p.data.len(), &mut noise_rng);
                if f == 0 {
                    augment::add_noise_with(depth, &field, cfg.arithmetic);
                }
                augment::add_noise_with(p, &field, cfg.arithmetic);
            }
        }
        noised
    }

    #[test]
    fn jitter_and_noise_equal_one_operation_at_a_time() {
        let img = |seed: u64| {
            let mut rng = SampleRng::new(seed, 0, 0, Purpose::Noise);
            let rgb: Vec<u8> = (0..3 * 24 * 8).map(|_| rng.below(256) as u8).collect();
            image::RgbImage::from_raw(24, 8, rgb).expect("24×8 RGB")
        };
        let mut checked = 0;
        for arithmetic in [PixelArithmetic::Pil8, PixelArithmetic::Float] {
            for kind in [NoiseKind::Gaussian, NoiseKind::Uniform] {
                let cfg = LoaderConfig {
                    arithmetic,
                    noise: NoiseConfig { probability: 0.5, kind },
                    jitter: Some(JitterConfig::default()),
                    ..LoaderConfig::default()
                };
                for entry in 0..12 {
                    let translated = entry % 3 == 0;
                    let frames: Vec<image::RgbImage> = (0..3).map(|f| img(entry as u64 * 3 + f)).collect();
                    let translation = translated.then(|| img(100 + entry as u64));
                    let planar = |i: &image::RgbImage| Planar::from_rgb8(i.width(), i.height(), i.as_raw());
                    let mut d1 = planar(translation.as_ref().unwrap_or(&frames[0]));
                    let mut p1: Vec<Planar> = frames.iter().map(planar).collect();
                    let n1 = one_at_a_time(&cfg, entry, &mut d1, &mut p1);
                    let (d2, p2, n2) = jitter_and_noise(&cfg, 3, 1, entry, &frames, translation);
                    let data = |p: &Pixels| match p {
                        Pixels::Rgb8(rgb) => Planar::from_rgb8(24, 8, rgb).data,
                        Pixels::Unit(p) => p.data.clone(),
                    };
                    assert_eq!(n1, n2);
                    assert_eq!(d1.data, data(&d2), "{arithmetic:?} {kind:?} entry {entry}: depth input");
                    for (a, b) in p1.iter().zip(&p2) {
                        assert_eq!(a.data, data(b), "{arithmetic:?} {kind:?} entry {entry}: pose input");
                    }
                    checked += n1 as usize;
                }
            }
        }
        assert!(checked > 8, "noise was drawn for {checked} of 48 cases");
    }
}
