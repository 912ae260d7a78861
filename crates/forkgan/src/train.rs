//! `forkgan train`: the training loop around [`ForkGan::train_step`] — unpaired day and adverse
//! loaders, the learning-rate schedule (the port's or TF's), logs, sample grids, checkpoints, exact resume.
use crate::config::{EpochLength, ForkGanConfig, LrScheduleKind};
use crate::model::{checkpoint_config, ForkGan, StepLosses, Visuals, KIND};
use anyhow::{bail, Context};
use md4all_dataset::loader::{BatchIter, Loader, LoaderConfig, Shard};
use md4all_dataset::manifest::Manifest;
use md4all_dataset::normalize::Normalization;
use md4all_dataset::Condition;
use md4all_runtime::checkpoint::Checkpoint;
use md4all_runtime::images::{grid, tensor_to_rgb};
use md4all_runtime::train_loop::{
    check_same_config, ensure_finite, read_resumed, run_steps, Every, Span, Steps,
};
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
    fn new(
        manifest: Manifest,
        cfg: &ForkGanConfig,
        seed: u64,
        step: u64,
        shard: Shard,
    ) -> anyhow::Result<Self> {
        let loader = Loader::new(manifest, LoaderConfig { shard, ..loader_config(cfg) }, seed);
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
                Some(b) => return Ok(b?.frame(0, tch::Device::Cpu)),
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
    let mut s = Stream::new(m.clone(), &one, cfg.seed ^ 0x70E, 0, Shard::default())?;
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
    /// Data-parallel training: this process's rank and the rendezvous (from the environment
    /// torchrun or Slurm sets, or `--nproc`); None trains alone.
    pub distributed: Option<md4all_distributed::DistConfig>,
}

/// What a finished (or stopped) call did.
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub run: String,
    /// Data-parallel ranks (1 alone), and the image pairs of one step over all of them (the
    /// configured per-rank batch times the ranks; the learning rate is not scaled).
    pub ranks: usize,
    pub global_batch: usize,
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

/// What one ForkGAN step produced: its losses and sample images, the learning rate and epoch,
/// and the pixel spread of each direction's translation and reconstruction.
pub struct StepOutput {
    pub losses: StepLosses,
    pub visuals: Visuals,
    pub lr: f64,
    pub epoch: u64,
    pub spread: [f64; 2],
    pub rec_spread: [f64; 2],
}

/// ForkGAN's steps for the shared loop (`md4all_runtime::train_loop`): unpaired day and adverse
/// batches, one generator and discriminator update, the collapse watches, and the names the
/// report keeps.
struct GanSteps {
    model: ForkGan,
    cfg: ForkGanConfig,
    domain: Condition,
    device: Device,
    steps_per_epoch: u64,
    xs: Stream,
    ys: Stream,
    watch: CollapseWatch,
    rec_watch: CollapseWatch,
    /// The newest checkpoint saved while no direction was collapsing.
    last_good: Option<String>,
    first: BTreeMap<String, f64>,
    last: BTreeMap<String, f64>,
}

impl GanSteps {
    /// A constant reconstruction is reported once per streak; it can recover, so it does not
    /// stop the run.
    fn watch_reconstruction(&mut self, step: u64, rec_spread: [f64; 2]) {
        if let Some((d, since)) = self.rec_watch.observe(step, rec_spread) {
            if step + 1 - since == COLLAPSE_STEPS {
                let domain = [Condition::DayClear, self.domain][d];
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
    }

    /// A translation constant for [`COLLAPSE_STEPS`] steps cannot recover: the run stops, naming
    /// the newest checkpoint from before.
    fn watch_translation(&mut self, step: u64, spread: [f64; 2]) -> anyhow::Result<()> {
        if let Some((direction, since)) = self.watch.observe(step, spread) {
            let names = [format!("day-clear→{}", self.domain), format!("{}→day-clear", self.domain)];
            let advice = match &self.last_good {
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
        Ok(())
    }
}

impl Steps for GanSteps {
    type Batch = (Tensor, Tensor);
    type Output = StepOutput;

    fn batch(&mut self) -> anyhow::Result<(Tensor, Tensor)> {
        let x = (self.xs.next()? * 2.0 - 1.0).to_device(self.device);
        let y = (self.ys.next()? * 2.0 - 1.0).to_device(self.device);
        Ok((x, y))
    }

    fn step(&mut self, (x, y): &(Tensor, Tensor), step: u64) -> anyhow::Result<StepOutput> {
        let epoch = step / self.steps_per_epoch;
        let lr = epoch_lr(&self.cfg, epoch);
        let (losses, visuals) = self.model.try_train_step(x, y, step, lr)?;
        ensure_finite(
            step,
            &[("generator loss", losses.g_total), ("translation discriminator loss", losses.d_translation)],
            "the last good checkpoint is kept",
        )?;
        let spread = [&visuals.rows[0][1], &visuals.rows[1][1]].map(|t| t.std(false).double_value(&[]));
        let rec_spread = [&visuals.rows[0][2], &visuals.rows[1][2]].map(|t| t.std(false).double_value(&[]));
        self.watch_reconstruction(step, rec_spread);
        self.watch_translation(step, spread)?;
        let named: BTreeMap<String, f64> = losses.named().iter().map(|(k, v)| (k.to_string(), *v)).collect();
        if self.first.is_empty() {
            self.first = named.clone();
        }
        self.last = named;
        Ok(StepOutput { losses, visuals, lr, epoch, spread, rec_spread })
    }

    fn progress(&self, out: &StepOutput) -> String {
        let l = &out.losses;
        format!("G {:.3} cyc {:.3} rec {:.3} D {:.3}", l.g_total, l.cycle, l.reconstruction, l.d_translation)
    }

    fn scalars(&self, out: &StepOutput, _step: u64) -> Vec<(&'static str, f64)> {
        let mut values: Vec<(&str, f64)> = out.losses.named().to_vec();
        values.push(("lr", out.lr));
        values.push(("epoch", out.epoch as f64));
        values.push(("train/translation_std", out.spread[0]));
        values.push(("train/translation_std_back", out.spread[1]));
        values.push(("train/reconstruction_std", out.rec_spread[0]));
        values.push(("train/reconstruction_std_back", out.rec_spread[1]));
        values
    }

    fn sample(&self, _: &(Tensor, Tensor), out: &StepOutput) -> (&'static str, image::RgbImage) {
        ("samples/x_translation_reconstruction_cycle", visuals_grid(&out.visuals))
    }

    fn save(&mut self, path: &Path, steps: u64) -> anyhow::Result<()> {
        let meta = BTreeMap::from([("domain".to_string(), self.domain.to_string())]);
        self.model.save(path, steps, &meta)?;
        if !self.watch.collapsing() {
            self.last_good = Some(path.display().to_string());
        }
        Ok(())
    }
}

/// The run's config and folder: a new run writes its config, a resumed one reads it and its
/// newest checkpoint. Only the `writer` (rank 0) opens the folder for writing.
fn open_run(
    config: Option<RunConfig>,
    opts: &TrainOptions,
    writer: bool,
) -> anyhow::Result<(RunConfig, Option<RunDir>, Option<Checkpoint>)> {
    if opts.resume {
        let (rc, ck) = read_resumed::<RunConfig>(&opts.run, KIND)?;
        let step = ck.as_ref().map_or(0, |c| c.step);
        let run = writer.then(|| RunDir::resume(&opts.run, step)).transpose()?;
        Ok((rc, run, ck))
    } else {
        let rc = config.context("a new run needs a config")?;
        let text = toml::to_string(&rc)?;
        let run = writer.then(|| RunDir::create(&opts.run, &text)).transpose()?;
        Ok((rc, run, None))
    }
}

/// Loads the run's checkpoint (or the `--init-from` weights) into `model`; returns the steps done.
fn restore(
    model: &mut ForkGan,
    cfg: &ForkGanConfig,
    ck: Option<&Checkpoint>,
    opts: &TrainOptions,
) -> anyhow::Result<u64> {
    match ck {
        Some(ck) => {
            check_same_config(ck, &checkpoint_config(ck)?, cfg)?;
            model.load(ck)?;
            tracing::info!("resuming {} from step {}", opts.run.display(), ck.step);
            Ok(ck.step)
        }
        None => {
            if let Some(init) = &opts.init_from {
                // A run folder stands for its newest checkpoint (a pipeline's pre-training run).
                let init = &match init.is_dir() {
                    true => md4all_runtime::RunDir::latest_checkpoint(init).with_context(|| {
                        format!("--init-from {}: a run folder without checkpoints", init.display())
                    })?,
                    false => init.clone(),
                };
                let ck = Checkpoint::load(init, Some(KIND))?;
                model.load_weights(&ck).with_context(|| format!("--init-from {}", init.display()))?;
                tracing::info!("initialised from {}", init.display());
            }
            Ok(0)
        }
    }
}

/// Trains (or resumes) a run.
pub fn train(config: Option<RunConfig>, opts: &TrainOptions) -> anyhow::Result<TrainReport> {
    if let Some(rc) = &config {
        check_amp(&rc.model, opts.device)?; // before the run folder is written
    }
    let rank = opts.distributed.as_ref().map_or(0, |d| d.rank);
    let (rc, mut run, start_ck) = open_run(config, opts, rank == 0)?;
    let cfg = rc.model.clone();
    cfg.validate().with_context(|| format!("{}", opts.run.join("config.toml").display()))?;
    check_amp(&cfg, opts.device)?;
    md4all_runtime::device::seed_all(cfg.seed);
    let mut model = ForkGan::new(&cfg, opts.device);
    let start = restore(&mut model, &cfg, start_ck.as_ref(), opts)?;
    let day = read_domain(&rc.data.day, Condition::DayClear)?;
    let adverse = read_domain(&rc.data.adverse, rc.data.domain)?;
    let ranks = opts.distributed.as_ref().map_or(1, |d| d.world_size);
    let batches = |n: usize| (n / (cfg.train.batch_size.max(1) * ranks)) as u64;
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
    // Every rank joins once its model is built and restored; rank 0's weights become everyone's.
    model.group = opts.distributed.as_ref().map(md4all_distributed::ProcessGroup::new).transpose()?;
    if let Some(g) = &model.group {
        g.broadcast_parameters(&model.variables_in_order())?;
        tracing::info!("rank {rank} of {ranks}: global batch {}", cfg.train.batch_size * ranks);
    }
    let shard = md4all_dataset::loader::Shard { rank, ranks };
    let mut steps = GanSteps {
        xs: Stream::new(day, &cfg, cfg.seed ^ 0xD4, start, shard)?,
        ys: Stream::new(adverse, &cfg, cfg.seed ^ 0xAD, start, shard)?,
        model,
        domain: rc.data.domain,
        device: opts.device,
        steps_per_epoch,
        watch: CollapseWatch::default(),
        rec_watch: CollapseWatch::default(),
        last_good: None,
        first: BTreeMap::new(),
        last: BTreeMap::new(),
        cfg,
    };
    let every = Every {
        log: steps.cfg.log.log_every,
        sample: steps.cfg.log.sample_every,
        checkpoint: steps.cfg.log.checkpoint_every,
    };
    let progress = opts.progress && rank == 0;
    let r = run_steps(&mut steps, run.as_mut(), Span { start, total }, every, "forkgan", progress)?;
    Ok(TrainReport {
        run: opts.run.display().to_string(),
        ranks,
        global_batch: steps.cfg.train.batch_size * ranks,
        steps_done: r.steps_done,
        total_steps: total,
        steps_per_epoch,
        seconds: r.seconds,
        steps_per_second: r.steps_per_second(),
        data_seconds: r.data_seconds,
        step_seconds: r.step_seconds,
        io_seconds: r.io_seconds,
        last_checkpoint: r.last_checkpoint,
        first_losses: steps.first,
        last_losses: steps.last,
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
