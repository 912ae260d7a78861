//! `forkgan train`: the training loop around [`ForkGan::train_step`] — unpaired day and adverse
//! loaders, the learning-rate schedule (the port's or TF's), logs, sample grids, checkpoints, exact resume.
use crate::config::{EpochLength, ForkGanConfig, LrScheduleKind};
use crate::model::{checkpoint_config, ForkGan, Visuals, KIND};
use anyhow::{bail, Context};
use md4all_dataset::loader::{BatchIter, Loader, LoaderConfig};
use md4all_dataset::manifest::Manifest;
use md4all_dataset::normalize::Normalization;
use md4all_dataset::Condition;
use md4all_runtime::checkpoint::Checkpoint;
use md4all_runtime::images::{grid, tensor_to_rgb};
use md4all_runtime::{LrSchedule, RunDir};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use tch::{Device, Tensor};

/// What a run trains on, as its `config.toml` records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// The adverse condition Y.
    pub domain: Condition,
    /// Manifests (or image folders) of the day (X) and adverse (Y) domains.
    pub day: PathBuf,
    pub adverse: PathBuf,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    pub model: ForkGanConfig,
    pub data: DataConfig,
}

/// A translation whose pixels spread less than this (std in [−1, 1]) is one constant image.
pub const COLLAPSE_STD: f64 = 1e-3;
/// Steps in a row a direction's translation must stay constant before the run is stopped.
pub const COLLAPSE_STEPS: u64 = 20;

/// Watches for a dead translator. Without normalization (the md4all preset's `norm = none`) the
/// translation decoder's activations can blow up within a few dozen steps; its tanh output then
/// saturates to one colour (all black, as measured on the demo world after 1,400 steps) and no
/// gradient passes back, so it never recovers. Real images of any domain spread far more than
/// [`COLLAPSE_STD`], so [`COLLAPSE_STEPS`] constant translations in a row stop the run rather than
/// let it train a dead model. The count starts afresh on `--resume`.
#[derive(Debug, Default)]
pub struct CollapseWatch {
    /// Per direction (day→adverse, adverse→day): the step its constant streak began.
    since: [Option<u64>; 2],
}

impl CollapseWatch {
    /// Records `spread` (the std of each direction's translation) at `step`; returns the direction
    /// that has now been constant for [`COLLAPSE_STEPS`] steps, and the step its streak began.
    pub fn observe(&mut self, step: u64, spread: [f64; 2]) -> Option<(usize, u64)> {
        for (since, s) in self.since.iter_mut().zip(spread) {
            // NaN counts as collapsed too (it cannot be a translation).
            *since = if s < COLLAPSE_STD || s.is_nan() { Some(since.unwrap_or(step)) } else { None };
        }
        (0..2).find_map(|d| self.since[d].filter(|&b| step + 1 - b >= COLLAPSE_STEPS).map(|b| (d, b)))
    }

    /// Whether a direction is constant right now (a checkpoint saved now may be a dead one).
    pub fn collapsing(&self) -> bool {
        self.since.iter().any(Option::is_some)
    }
}

/// Reads a domain: a manifest (`.jsonl`) or a folder of images.
pub fn read_domain(path: &Path, condition: Condition) -> anyhow::Result<Manifest> {
    if path.is_dir() {
        return Ok(md4all_dataset::folder::manifest(path, condition)?);
    }
    Ok(Manifest::read(path)?)
}

fn loader_config(cfg: &ForkGanConfig) -> LoaderConfig {
    LoaderConfig {
        height: cfg.image.load_height,
        width: cfg.image.load_width,
        batch_size: cfg.train.batch_size,
        neighbours: false,
        depth: false,
        crop: cfg.image.crop,
        jitter: None,
        flip_probability: cfg.image.flip_probability,
        noise: md4all_dataset::augment::NoiseConfig { probability: 0.0, ..Default::default() },
        mix: None,
        normalization: Normalization::None,
        shuffle: true,
        drop_last: true,
        random_crop: Some([cfg.image.height, cfg.image.width]),
        // A batch of one or two images decodes in the producer thread alone, leaving the cores
        // to libtorch (see `LoaderConfig::workers`).
        workers: if cfg.train.batch_size <= 2 { 1 } else { 0 },
        ..LoaderConfig::default()
    }
}

/// One domain's endless stream of batches: it moves to the next epoch when one runs out, and
/// can start anywhere (resume).
struct Stream {
    loader: Loader,
    epoch: u64,
    iter: BatchIter,
}

impl Stream {
    fn new(manifest: Manifest, cfg: &ForkGanConfig, seed: u64, step: u64) -> anyhow::Result<Self> {
        let loader = Loader::new(manifest, loader_config(cfg), seed);
        let n = loader.batches_per_epoch() as u64;
        if n == 0 {
            bail!(
                "{} has fewer images than one batch ({})",
                loader.manifest.root.display(),
                cfg.train.batch_size
            );
        }
        let (epoch, batch) = (step / n, (step % n) as usize);
        let iter = loader.epoch(epoch, batch);
        Ok(Self { loader, epoch, iter })
    }

    fn next(&mut self) -> anyhow::Result<Tensor> {
        loop {
            match self.iter.next() {
                Some(b) => return Ok(b?.color[0].shallow_clone()),
                None => {
                    self.epoch += 1;
                    self.iter = self.loader.epoch(self.epoch, 0);
                }
            }
        }
    }
}

/// Images a residual translator's initial tone match reads from each domain: the whole set when
/// it is smaller (a 64-image sample moved the start's PSNR by 0.2 dB between seeds).
const TONE_IMAGES: usize = 1024;

/// Per-channel mean and std of atanh(0.99·x) (x in [−1, 1]) over up to [`TONE_IMAGES`] of a
/// domain's training crops, read one at a time: what the residual translation's skip starts from.
fn tone_stats(m: &Manifest, cfg: &ForkGanConfig) -> anyhow::Result<[[f64; 3]; 2]> {
    let one = cfg.clone().with(|c| (c.train.batch_size, c.image.flip_probability) = (1, 0.0));
    let mut s = Stream::new(m.clone(), &one, cfg.seed ^ 0x70E, 0)?;
    let mut sums = ToneSums::default();
    for _ in 0..m.samples.len().min(TONE_IMAGES) {
        sums.add(&s.next()?);
    }
    Ok(sums.stats())
}

/// Running per-channel count, sum and sum of squares of atanh(0.99·(2u − 1)), in f64.
#[derive(Debug, Default)]
struct ToneSums {
    n: f64,
    sum: [f64; 3],
    squares: [f64; 3],
}

impl ToneSums {
    /// Adds a batch `u` of images in [0, 1], [B, 3, H, W].
    fn add(&mut self, u: &Tensor) {
        let t = (u * 2.0 - 1.0).clamp(-1.0, 1.0) * crate::generator::RESIDUAL_GAIN;
        let t = t.to_kind(tch::Kind::Double).atanh().transpose(0, 1).reshape([3, -1]);
        let (sum, squares) = (t.sum_dim_intlist(1, false, None), t.square().sum_dim_intlist(1, false, None));
        self.n += t.size()[1] as f64;
        for c in 0..3 {
            self.sum[c] += sum.double_value(&[c as i64]);
            self.squares[c] += squares.double_value(&[c as i64]);
        }
    }

    /// [[mean; 3], [std; 3]] (population std).
    fn stats(&self) -> [[f64; 3]; 2] {
        let mean = self.sum.map(|s| s / self.n);
        let std = [0, 1, 2].map(|c| (self.squares[c] / self.n - mean[c] * mean[c]).max(0.0).sqrt());
        [mean, std]
    }
}

/// Per-channel [mean, std] (population std) of atanh(0.99·(2u − 1)) over a batch `u` of
/// images in [0, 1]. Shapes: [B, 3, H, W] -> [[mean; 3], [std; 3]].
pub fn tone_stats_of(u: &Tensor) -> [[f64; 3]; 2] {
    let mut sums = ToneSums::default();
    sums.add(u);
    sums.stats()
}

/// Options of one `forkgan train` call.
pub struct TrainOptions {
    pub run: PathBuf,
    pub resume: bool,
    pub init_from: Option<PathBuf>,
    /// Stop after this many steps in total (benchmarks, tests); None = the configured epochs.
    pub max_steps: Option<u64>,
    pub device: Device,
    pub progress: bool,
}

/// What a finished (or stopped) call did.
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub run: String,
    pub steps_done: u64,
    pub total_steps: u64,
    pub steps_per_epoch: u64,
    pub seconds: f64,
    pub steps_per_second: f64,
    /// Time spent waiting for data, in the training step itself, and on logs/samples/checkpoints.
    pub data_seconds: f64,
    pub step_seconds: f64,
    pub io_seconds: f64,
    pub last_checkpoint: Option<String>,
    pub first_losses: BTreeMap<String, f64>,
    pub last_losses: BTreeMap<String, f64>,
}

/// The learning rate of the epoch `epoch` (from 0): the configured schedule at `epoch`, or at
/// `epoch + 1` when it is stepped at each epoch's start (the port).
pub fn epoch_lr(cfg: &ForkGanConfig, epoch: u64) -> f64 {
    lr_schedule(cfg).lr(cfg.train.lr, epoch + cfg.train.lr_stepped_at_epoch_start as u64)
}

/// The configured schedule over `n_epochs` + `n_epochs_decay` epochs (TF: epoch_step = n_epochs).
pub fn lr_schedule(cfg: &ForkGanConfig) -> LrSchedule {
    match cfg.train.lr_schedule {
        LrScheduleKind::Linear => {
            LrSchedule::Linear { n_epochs: cfg.train.n_epochs, n_epochs_decay: cfg.train.n_epochs_decay }
        }
        LrScheduleKind::TfLinear => LrSchedule::TfLinear {
            epoch_step: cfg.train.n_epochs,
            epochs: cfg.train.n_epochs + cfg.train.n_epochs_decay,
        },
    }
}

fn visuals_grid(v: &Visuals) -> image::RgbImage {
    let rows: Vec<Vec<image::RgbImage>> =
        v.rows.iter().map(|r| r.iter().map(|t| tensor_to_rgb(&((t + 1.0) / 2.0))).collect()).collect();
    grid(&rows, 2)
}

/// fp16 autocast (`amp`) needs CUDA: libtorch's CPU autocast is bfloat16, not the port's fp16.
pub fn check_amp(cfg: &ForkGanConfig, device: tch::Device) -> anyhow::Result<()> {
    if cfg.train.amp && !device.is_cuda() {
        bail!("--amp (fp16 autocast with loss scaling) needs a CUDA device; this run is on {device:?}");
    }
    Ok(())
}

/// Trains (or resumes) a run.
pub fn train(config: Option<RunConfig>, opts: &TrainOptions) -> anyhow::Result<TrainReport> {
    if let Some(rc) = &config {
        check_amp(&rc.model, opts.device)?; // before the run folder is written
    }
    let (rc, mut run, start_ck) = if opts.resume {
        let latest = RunDir::latest_checkpoint(&opts.run);
        let text = RunDir::read_config(&opts.run)?;
        let rc: RunConfig =
            toml::from_str(&text).with_context(|| format!("{}/config.toml", opts.run.display()))?;
        let ck = match latest {
            Some(p) => Some(Checkpoint::load(&p, Some(KIND))?),
            None => None,
        };
        let step = ck.as_ref().map_or(0, |c| c.step);
        (rc, RunDir::resume(&opts.run, step)?, ck)
    } else {
        let rc = config.context("a new run needs a config")?;
        let text = toml::to_string(&rc)?;
        (rc.clone(), RunDir::create(&opts.run, &text)?, None)
    };
    let cfg = rc.model.clone();
    cfg.validate().map_err(|e| anyhow::anyhow!("{}: {e}", opts.run.join("config.toml").display()))?;
    check_amp(&cfg, opts.device)?;
    md4all_runtime::device::seed_all(cfg.seed);
    let mut model = ForkGan::new(&cfg, opts.device);
    let start = match &start_ck {
        Some(ck) => {
            let saved = checkpoint_config(ck)?;
            if saved != cfg {
                bail!("{}: the checkpoint's config differs from the run's config.toml", ck.path.display());
            }
            model.load(ck)?;
            tracing::info!("resuming {} from step {}", opts.run.display(), ck.step);
            ck.step
        }
        None => {
            if let Some(init) = &opts.init_from {
                let ck = Checkpoint::load(init, Some(KIND))?;
                model.load_weights(&ck).with_context(|| format!("--init-from {}", init.display()))?;
                tracing::info!("initialised from {}", init.display());
            }
            0
        }
    };
    let day = read_domain(&rc.data.day, Condition::DayClear)?;
    let adverse = read_domain(&rc.data.adverse, rc.data.domain)?;
    let batches = |n: usize| (n / cfg.train.batch_size.max(1)) as u64;
    let (n_day, n_adverse) = (batches(day.samples.len()), batches(adverse.samples.len()));
    let steps_per_epoch = match cfg.train.epoch_length {
        EpochLength::Longer => n_day.max(n_adverse),
        EpochLength::Shorter => n_day.min(n_adverse),
    };
    if steps_per_epoch == 0 {
        bail!("the day and adverse sets hold fewer images than one batch");
    }
    let epoch_total = steps_per_epoch * (cfg.train.n_epochs + cfg.train.n_epochs_decay);
    let total = opts.max_steps.map_or(epoch_total, |m| m.min(epoch_total));
    if cfg.net.translation_residual && start_ck.is_none() && opts.init_from.is_none() {
        let (sx, sy) = (tone_stats(&day, &cfg)?, tone_stats(&adverse, &cfg)?);
        model.init_tone_match(sx, sy);
        tracing::info!(
            "residual translation: the skip starts at the tone match day-clear → {} (per-channel \
             atanh mean {:.3?} → {:.3?}, std {:.3?} → {:.3?})",
            rc.data.domain.name(),
            sx[0],
            sy[0],
            sx[1],
            sy[1]
        );
    }
    let mut xs = Stream::new(day, &cfg, cfg.seed ^ 0xD4, start)?;
    let mut ys = Stream::new(adverse, &cfg, cfg.seed ^ 0xAD, start)?;
    let bar = md4all_runtime::logging::progress(total, "forkgan");
    if !opts.progress {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    bar.set_position(start);
    let t0 = std::time::Instant::now();
    let mut first = BTreeMap::new();
    let mut last = BTreeMap::new();
    let mut last_ck = None;
    let mut last_good = None;
    let mut watch = CollapseWatch::default();
    let mut rec_watch = CollapseWatch::default();
    let (mut data_s, mut step_s, mut io_s) = (0.0, 0.0, 0.0);
    for step in start..total {
        let epoch = step / steps_per_epoch;
        let lr = epoch_lr(&cfg, epoch);
        let t_data = std::time::Instant::now();
        let x = (xs.next()? * 2.0 - 1.0).to_device(opts.device);
        let y = (ys.next()? * 2.0 - 1.0).to_device(opts.device);
        let t_step = std::time::Instant::now();
        data_s += (t_step - t_data).as_secs_f64();
        let (losses, visuals) = model.train_step(&x, &y, step, lr);
        let t_io = std::time::Instant::now();
        step_s += (t_io - t_step).as_secs_f64();
        if !losses.g_total.is_finite() || !losses.d_translation.is_finite() {
            bail!("step {step}: the losses are not finite ({losses:?}); the last good checkpoint is kept");
        }
        let spread = [&visuals.rows[0][1], &visuals.rows[1][1]].map(|t| t.std(false).double_value(&[]));
        let rec_spread = [&visuals.rows[0][2], &visuals.rows[1][2]].map(|t| t.std(false).double_value(&[]));
        // A constant reconstruction is reported once per streak; it can recover, so it does not stop the run.
        if let Some((d, since)) = rec_watch.observe(step, rec_spread) {
            if step + 1 - since == COLLAPSE_STEPS {
                let domain = [Condition::DayClear, rc.data.domain][d];
                tracing::warn!(
                    "step {step}: the {domain} reconstruction has been one constant image since step {since} \
                     (std {:.1e}; its tanh saturated), so the encoder gets no reconstruction gradient while it \
                     lasts. If it stays so (train/reconstruction_std{} in the logs), train with a lower --lr or \
                     set lambda_saturation.",
                    rec_spread[d],
                    ["", "_back"][d]
                );
            }
        }
        if let Some((direction, since)) = watch.observe(step, spread) {
            let names = [format!("day-clear→{}", rc.data.domain), format!("{}→day-clear", rc.data.domain)];
            let advice = match &last_good {
                Some(p) => format!(
                    "The newest checkpoint from before: {p}. Start a new run from it with --init-from \
                     and a lower --lr, or start again with another --seed."
                ),
                None => "Start again with a lower --lr or another --seed.".to_string(),
            };
            bail!(
                "step {step}: the {} translation has been one constant image since step {since} (std {:.1e} \
                 in [-1, 1]; the generator's tanh output saturated) and cannot recover, so training stops. \
                 {advice}",
                names[direction],
                spread[direction],
            );
        }
        let named: BTreeMap<String, f64> = losses.named().iter().map(|(k, v)| (k.to_string(), *v)).collect();
        if first.is_empty() {
            first = named.clone();
        }
        last = named;
        let done = step + 1;
        bar.inc(1);
        bar.set_prefix(format!(
            "G {:.3} cyc {:.3} rec {:.3} D {:.3}",
            losses.g_total, losses.cycle, losses.reconstruction, losses.d_translation
        ));
        if done % cfg.log.log_every == 0 || done == total {
            let mut values: Vec<(&str, f64)> = losses.named().to_vec();
            values.push(("lr", lr));
            values.push(("epoch", epoch as f64));
            values.push(("train/translation_std", spread[0]));
            values.push(("train/translation_std_back", spread[1]));
            values.push(("train/reconstruction_std", rec_spread[0]));
            values.push(("train/reconstruction_std_back", rec_spread[1]));
            run.log(done, &values)?;
        }
        if done % cfg.log.sample_every == 0 || done == total {
            run.log_image(done, "samples/x_translation_reconstruction_cycle", &visuals_grid(&visuals))?;
        }
        if done % cfg.log.checkpoint_every == 0 || done == total {
            let path = run.checkpoint_path(done);
            let meta = BTreeMap::from([("domain".to_string(), rc.data.domain.to_string())]);
            model.save(&path, done, &meta)?;
            last_ck = Some(path.display().to_string());
            if !watch.collapsing() {
                last_good.clone_from(&last_ck);
            }
        }
        io_s += t_io.elapsed().as_secs_f64();
    }
    bar.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    let done = total.saturating_sub(start);
    Ok(TrainReport {
        run: opts.run.display().to_string(),
        steps_done: done,
        total_steps: total,
        steps_per_epoch,
        seconds: secs,
        steps_per_second: done as f64 / secs.max(1e-9),
        data_seconds: data_s,
        step_seconds: step_s,
        io_seconds: io_s,
        last_checkpoint: last_ck
            .or_else(|| RunDir::latest_checkpoint(&opts.run).map(|p| p.display().to_string())),
        first_losses: first,
        last_losses: last,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn training_images_are_cut_before_the_resize() {
        // md4all's RobotCar translators saw the top 1280×768 of 1280×960, resized to 544×320.
        let crop = md4all_dataset::augment::Crop { bottom: 0.2, ..Default::default() };
        let cfg = ForkGanConfig::md4all().with(|c| {
            c.image.crop = crop;
            c.image.set_size(320, 544, 320, 544);
        });
        let l = loader_config(&cfg);
        assert_eq!((l.crop, l.height, l.width), (crop, 320, 544));
        assert_eq!(l.crop.rect(1280, 960), (0, 0, 1280, 768));
        assert_eq!(loader_config(&ForkGanConfig::md4all()).crop, md4all_dataset::augment::Crop::default());
    }

    #[test]
    fn collapse_watch_stops_after_a_streak_of_constant_translations_only() {
        let mut w = CollapseWatch::default();
        // Healthy, then the adverse→day direction goes constant at step 5 for COLLAPSE_STEPS steps.
        for step in 0..5 {
            assert_eq!(w.observe(step, [0.3, 0.2]), None);
        }
        assert!(!w.collapsing());
        for step in 5..5 + COLLAPSE_STEPS - 1 {
            assert_eq!(w.observe(step, [0.3, 1e-9]), None, "step {step}");
            assert!(w.collapsing());
        }
        assert_eq!(w.observe(5 + COLLAPSE_STEPS - 1, [0.3, 1e-9]), Some((1, 5)));
        // A streak broken by one healthy step starts again; NaN counts as constant.
        let mut w = CollapseWatch::default();
        for step in 0..COLLAPSE_STEPS - 1 {
            assert_eq!(w.observe(step, [0.0, 0.2]), None);
        }
        assert_eq!(w.observe(COLLAPSE_STEPS - 1, [0.01, 0.2]), None);
        assert!(!w.collapsing());
        for step in COLLAPSE_STEPS..2 * COLLAPSE_STEPS - 1 {
            assert_eq!(w.observe(step, [f64::NAN, 0.2]), None);
        }
        assert_eq!(w.observe(2 * COLLAPSE_STEPS - 1, [5e-4, 0.2]), Some((0, COLLAPSE_STEPS)));
    }
    #[test]
    fn tone_stats_are_the_per_channel_atanh_mean_and_std() {
        // Channel 0: 0.5 (x = 0); channel 1: half 0.75, half 0.25 (x = ±0.5); channel 2: 1.
        let u = Tensor::zeros([2, 3, 2, 2], (tch::Kind::Float, tch::Device::Cpu));
        let _ = u.get(0).get(0).fill_(0.5);
        let _ = u.get(1).get(0).fill_(0.5);
        let _ = u.get(0).get(1).fill_(0.75);
        let _ = u.get(1).get(1).fill_(0.25);
        let _ = u.narrow(1, 2, 1).fill_(1.0);
        let [mean, std] = tone_stats_of(&u);
        // atanh(0.99 · 0.5) = 0.5426615282747135 and atanh(0.99) = 2.6466524123622457 (Python).
        let want = [[0.0, 0.0, 2.6466524123622457], [0.0, 0.5426615282747135, 0.0]];
        for c in 0..3 {
            assert!((mean[c] - want[0][c]).abs() < 1e-6, "mean {c}: {mean:?}");
            assert!((std[c] - want[1][c]).abs() < 1e-6, "std {c}: {std:?}");
        }
        // One image at a time, as `tone_stats` reads a set, gives the same.
        let mut sums = ToneSums::default();
        sums.add(&u.get(0).unsqueeze(0));
        sums.add(&u.get(1).unsqueeze(0));
        let [m1, s1] = sums.stats();
        for c in 0..3 {
            assert!((m1[c] - want[0][c]).abs() < 1e-6 && (s1[c] - want[1][c]).abs() < 1e-6, "{m1:?} {s1:?}");
        }
    }
}
