//! `md4all-depth bench`: training samples/s and peak memory for a size, batch, method and
//! device, as JSON. By default the batch is random, so this times the step alone, like
//! `benches/depth_pytorch.py` (the loader has its own bench, `md4all-data bench`). With a
//! manifest the batches come from the training loader, staged a step ahead as in training
//! (`train::Feed`), and the report adds how long each step waited for its batch.
use crate::config::{DepthConfig, Method};
use crate::train::{DepthTrainer, Feed};
use md4all_dataset::loader::{Batch, Loader};
use md4all_dataset::Condition;
use md4all_runtime::device::synchronize;
use serde::Serialize;
use tch::{Device, Kind, Tensor};

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub framework: &'static str,
    pub method: String,
    pub device: String,
    pub threads: i32,
    pub height: u32,
    pub width: u32,
    pub batch: usize,
    pub layers: u32,
    pub width_mult: i64,
    pub step_s_median: f64,
    pub step_s_all: Vec<f64>,
    pub samples_per_s: f64,
    pub peak_rss_mib: Option<f64>,
    pub params_depth: i64,
    pub params_pose: i64,
    pub loss_first: f64,
    pub loss_last: f64,
    /// The manifest the batches came from (none: one random batch, reused).
    pub data: Option<String>,
    /// Loader threads (with `data`).
    pub workers: Option<usize>,
    /// Seconds each timed step waited for its batch (with `data`).
    pub data_wait_s_all: Vec<f64>,
    pub data_wait_s_median: Option<f64>,
    /// Waiting's share of the timed wall-clock time (with `data`): 0 when the loader keeps up.
    pub data_wait_share: Option<f64>,
    /// Samples per second over the timed steps, waits included (with `data`).
    pub samples_per_s_with_data: Option<f64>,
}

/// Where `bench` takes its batches from: `manifest` through the training loader with
/// `workers` decoding threads (0: rayon's pool), or one random batch.
#[derive(Debug, Clone, Default)]
pub struct BenchData {
    pub manifest: Option<std::path::PathBuf>,
    pub workers: usize,
}

/// A random batch at the config's size: frames in [0, 1], plausible intrinsics and speeds.
pub fn random_batch(cfg: &DepthConfig) -> Batch {
    let b = cfg.train.batch_size as i64;
    let (h, w) = (cfg.train.height as i64, cfg.train.width as i64);
    let img = || Tensor::rand([b, 3, h, w], (Kind::Float, Device::Cpu));
    let color = vec![img(), img(), img()];
    let k: Vec<f32> =
        (0..b).flat_map(|_| [0.58 * w as f32, 1.92 * h as f32, w as f32 / 2.0, h as f32 / 2.0]).collect();
    let n = b as usize;
    Batch {
        epoch: 0,
        batch: 0,
        ids: (0..n).map(|i| format!("bench-{i}")).collect(),
        depth_input: (&color[0] - 0.45) / 0.225,
        pose_inputs: color.iter().map(|c| (c - 0.45) / 0.225).collect(),
        teacher_input: (&color[0] - 0.45) / 0.225,
        color,
        intrinsics: Tensor::from_slice(&k).view([b, 4]),
        translation: Tensor::rand([b, 2], (Kind::Float, Device::Cpu)) * 1.2 + 0.3,
        // Supervised: LiDAR-like sparse ground truth, about 10 % of the pixels in 1–80 m.
        depth: cfg.train.method.supervised().then(|| {
            let keep = Tensor::rand([b, 1, h, w], (Kind::Float, Device::Cpu)).lt(0.1).to_kind(Kind::Float);
            (Tensor::rand([b, 1, h, w], (Kind::Float, Device::Cpu)) * 79.0 + 1.0) * keep
        }),
        condition: vec![Condition::DayClear; n],
        depth_condition: vec![Condition::DayClear; n],
        translated: vec![None; n],
        flipped: vec![false; n],
        noised: vec![false; n],
    }
}

/// Times `steps` training steps after `warmup` untimed ones. DD gets a randomly initialised
/// teacher of the same architecture (written to a temporary checkpoint and loaded back).
pub fn bench(
    cfg: &DepthConfig,
    steps: usize,
    warmup: usize,
    device: Device,
    data: &BenchData,
) -> anyhow::Result<BenchReport> {
    tch::manual_seed(0);
    let mut cfg = cfg.clone();
    let loader = match &data.manifest {
        Some(m) => {
            cfg.data.train = m.clone();
            let mut lc = crate::train::loader_config(&cfg);
            lc.workers = data.workers;
            Some(Loader::new(crate::train::training_manifest(&cfg)?, lc, cfg.train.seed))
        }
        None => None,
    };
    if loader.as_ref().is_some_and(|l| l.batches_per_epoch() == 0) {
        anyhow::bail!(
            "{} has fewer samples than one batch ({})",
            cfg.data.train.display(),
            cfg.train.batch_size
        );
    }
    let mut feed = loader.as_ref().map(|l| Feed::new(l, 0, 0, device));
    let _teacher_dir;
    if cfg.train.method == Method::Dd {
        let dir = tempfile::tempdir()?;
        let base = DepthTrainer::new(&cfg.clone().with_method(Method::Baseline), device)?;
        let path = dir.path().join("teacher.safetensors");
        base.save(&path, 0)?;
        cfg.data.teacher = Some(path);
        _teacher_dir = dir;
    }
    let mut trainer = DepthTrainer::new(&cfg, device)?;
    let random = random_batch(&cfg).to_device(device);
    // The next batch and how long the step waited for it.
    let next = |feed: &mut Option<Feed>| -> anyhow::Result<(Batch, f64)> {
        let t = std::time::Instant::now();
        let b = match feed {
            Some(f) => f.next_batch()?,
            None => random.to_device(device),
        };
        Ok((b, t.elapsed().as_secs_f64()))
    };
    let count = |prefix: &str| -> i64 {
        trainer
            .vs
            .variables()
            .iter()
            .filter(|(n, t)| n.starts_with(prefix) && t.requires_grad())
            .map(|(_, t)| t.numel() as i64)
            .sum()
    };
    let supervised = cfg.train.method.supervised();
    let params_depth = if supervised { count("") } else { count(crate::model::DEPTH_PREFIX) };
    let params_pose = count(crate::model::POSE_PREFIX);
    let mut losses = Vec::new();
    for step in 0..warmup as u64 {
        let (batch, _) = next(&mut feed)?;
        losses.push(trainer.step(&batch, cfg.train.lr, step)?.losses.total);
    }
    synchronize(device);
    let (mut times, mut waits) = (Vec::new(), Vec::new());
    let wall = std::time::Instant::now();
    for step in warmup as u64..(warmup + steps.max(1)) as u64 {
        let (batch, wait) = next(&mut feed)?;
        let t = std::time::Instant::now();
        losses.push(trainer.step(&batch, cfg.train.lr, step)?.losses.total);
        synchronize(device);
        times.push(t.elapsed().as_secs_f64());
        waits.push(wait);
    }
    let wall = wall.elapsed().as_secs_f64();
    let median = median_of(&times);
    let fed = data.manifest.is_some();
    Ok(BenchReport {
        framework: "md4all (tch)",
        method: cfg.train.method.name().into(),
        device: format!("{device:?}"),
        threads: tch::get_num_threads(),
        height: cfg.train.height,
        width: cfg.train.width,
        batch: cfg.train.batch_size,
        layers: if supervised { cfg.model.adabins.encoder.layers } else { cfg.model.encoder.layers },
        width_mult: if supervised { cfg.model.adabins.encoder.width } else { cfg.model.encoder.width },
        step_s_median: median,
        step_s_all: times.clone(),
        samples_per_s: cfg.train.batch_size as f64 / median,
        peak_rss_mib: md4all_runtime::fsutil::peak_rss_bytes().map(|b| b as f64 / 1048576.0),
        params_depth,
        params_pose,
        loss_first: losses[0],
        loss_last: *losses.last().expect("a step"),
        data: data.manifest.as_ref().map(|m| m.display().to_string()),
        workers: fed.then_some(data.workers),
        data_wait_s_median: fed.then(|| median_of(&waits)),
        data_wait_share: fed.then(|| waits.iter().sum::<f64>() / wall),
        samples_per_s_with_data: fed.then(|| (times.len() * cfg.train.batch_size) as f64 / wall),
        data_wait_s_all: if fed { waits } else { Vec::new() },
    })
}

/// The median of a non-empty list (the upper one of an even count).
fn median_of(values: &[f64]) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    sorted[sorted.len() / 2]
}
