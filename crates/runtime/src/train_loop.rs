//! The skeleton both trainers share (`forkgan train`, `md4all-depth train`): opening a run
//! (new, or resumed from its newest checkpoint with the same config), the step loop with its
//! progress bar, metrics and TensorBoard scalars every `log_every` steps, a sample grid every
//! `sample_every`, a checkpoint every `checkpoint_every` and at the end, the time split between
//! data, steps and I/O, and the refusal of non-finite values. Each trainer supplies its step
//! ([`Steps`]); the loop owns everything around it, so a resumed run logs and saves exactly what
//! an unbroken one would (docs/design/libtorch.md, "Run folders").
use crate::checkpoint::Checkpoint;
use crate::run::RunDir;
use anyhow::{bail, Context};
use serde::de::DeserializeOwned;
use std::path::Path;
use std::time::Instant;

/// What a trainer does per step; the loop calls [`Steps::batch`], then [`Steps::step`], then
/// the reporting methods for the steps that log, sample or save.
pub trait Steps {
    type Batch;
    type Output;
    /// The next batch (its time counts as data time).
    fn batch(&mut self) -> anyhow::Result<Self::Batch>;
    /// One update on `batch` as step `step` (from 0); an error stops the run before anything of
    /// this step is logged or saved.
    fn step(&mut self, batch: &Self::Batch, step: u64) -> anyhow::Result<Self::Output>;
    /// The progress bar's prefix after a step (e.g. the loss).
    fn progress(&self, out: &Self::Output) -> String;
    /// The scalars logged after step `step` (metrics.jsonl and TensorBoard).
    fn scalars(&self, out: &Self::Output, step: u64) -> Vec<(&'static str, f64)>;
    /// The sample grid's tag and image after a step.
    fn sample(&self, batch: &Self::Batch, out: &Self::Output) -> (&'static str, image::RgbImage);
    /// Writes a checkpoint of the state after `steps` steps.
    fn save(&mut self, path: &Path, steps: u64) -> anyhow::Result<()>;
}

/// How often the loop logs, samples and saves (in steps; each also happens after the last step).
#[derive(Debug, Clone, Copy)]
pub struct Every {
    pub log: u64,
    pub sample: u64,
    pub checkpoint: u64,
}

/// Where a run starts and ends.
#[derive(Debug, Clone, Copy)]
pub struct Span {
    /// Steps already done (a resumed run's checkpoint step).
    pub start: u64,
    /// The step count to reach.
    pub total: u64,
}

/// What the loop measured.
#[derive(Debug, Clone, Default)]
pub struct LoopReport {
    pub steps_done: u64,
    pub seconds: f64,
    /// Waiting for batches, inside the steps, and writing logs, samples and checkpoints.
    pub data_seconds: f64,
    pub step_seconds: f64,
    pub io_seconds: f64,
    /// The newest checkpoint of the run (written by this call, or found in the folder).
    pub last_checkpoint: Option<String>,
}

impl LoopReport {
    pub fn steps_per_second(&self) -> f64 {
        self.steps_done as f64 / self.seconds.max(1e-9)
    }
}

/// Runs `steps` from `span.start` to `span.total` in `run`, with a progress bar named `name`
/// (hidden unless `progress`). Without a run folder (a data-parallel rank other than 0) the
/// steps run and nothing is logged, sampled or saved: rank 0 writes for all.
pub fn run_steps<S: Steps>(
    steps: &mut S,
    mut run: Option<&mut RunDir>,
    span: Span,
    every: Every,
    name: &str,
    progress: bool,
) -> anyhow::Result<LoopReport> {
    let bar = crate::logging::progress(span.total, name);
    if !progress {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    bar.set_position(span.start);
    let t0 = Instant::now();
    let mut report = LoopReport::default();
    for step in span.start..span.total {
        let t_data = Instant::now();
        let batch = steps.batch()?;
        let t_step = Instant::now();
        report.data_seconds += (t_step - t_data).as_secs_f64();
        let out = steps.step(&batch, step)?;
        let t_io = Instant::now();
        report.step_seconds += (t_io - t_step).as_secs_f64();
        let done = step + 1;
        let last = done == span.total;
        bar.inc(1);
        bar.set_prefix(steps.progress(&out));
        if let Some(run) = run.as_deref_mut() {
            if done % every.log == 0 || last {
                run.log(done, &steps.scalars(&out, step))?;
            }
            if done % every.sample == 0 || last {
                let (tag, img) = steps.sample(&batch, &out);
                run.log_image(done, tag, &img)?;
            }
            if done % every.checkpoint == 0 || last {
                let path = run.checkpoint_path(done);
                steps.save(&path, done)?;
                report.last_checkpoint = Some(path.display().to_string());
            }
        }
        report.io_seconds += t_io.elapsed().as_secs_f64();
    }
    bar.finish_and_clear();
    report.seconds = t0.elapsed().as_secs_f64();
    report.steps_done = span.total.saturating_sub(span.start);
    if let (None, Some(run)) = (&report.last_checkpoint, run) {
        report.last_checkpoint = RunDir::latest_checkpoint(run.root()).map(|p| p.display().to_string());
    }
    Ok(report)
}

/// A resumed run's config (its `config.toml`) and its newest checkpoint of `kind`, if it has one.
pub fn read_resumed<C: DeserializeOwned>(run: &Path, kind: &str) -> anyhow::Result<(C, Option<Checkpoint>)> {
    let latest = RunDir::latest_checkpoint(run);
    let text = RunDir::read_config(run)?;
    let config: C = toml::from_str(&text).with_context(|| format!("{}/config.toml", run.display()))?;
    let ck = latest.map(|p| Checkpoint::load(&p, Some(kind))).transpose()?;
    Ok((config, ck))
}

/// Refuses to resume from a checkpoint whose config (`saved`) differs from the run's.
pub fn check_same_config<C: PartialEq>(ck: &Checkpoint, saved: &C, run_config: &C) -> anyhow::Result<()> {
    if saved != run_config {
        bail!("{}: the checkpoint's config differs from the run's config.toml", ck.path.display());
    }
    Ok(())
}

/// Stops a run at `step` when a named value is not finite; `what` says what is kept.
pub fn ensure_finite(step: u64, values: &[(&str, f64)], what: &str) -> anyhow::Result<()> {
    if let Some((name, v)) = values.iter().find(|(_, v)| !v.is_finite()) {
        bail!("step {step}: the {name} is not finite ({v}); {what}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Counts its steps; saves a checkpoint file naming the step.
    struct Counter {
        batches: u64,
        fail_at: Option<u64>,
    }

    impl Steps for Counter {
        type Batch = u64;
        type Output = f64;
        fn batch(&mut self) -> anyhow::Result<u64> {
            self.batches += 1;
            Ok(self.batches)
        }
        fn step(&mut self, batch: &u64, step: u64) -> anyhow::Result<f64> {
            if self.fail_at == Some(step) {
                ensure_finite(step, &[("loss", f64::NAN)], "the last good checkpoint is kept")?;
            }
            Ok(*batch as f64)
        }
        fn progress(&self, out: &f64) -> String {
            format!("{out}")
        }
        fn scalars(&self, out: &f64, step: u64) -> Vec<(&'static str, f64)> {
            vec![("value", *out), ("at", step as f64)]
        }
        fn sample(&self, _: &u64, _: &f64) -> (&'static str, image::RgbImage) {
            ("samples/x", image::RgbImage::new(2, 2))
        }
        fn save(&mut self, path: &Path, steps: u64) -> anyhow::Result<()> {
            std::fs::create_dir_all(path.parent().unwrap())?;
            std::fs::write(path, steps.to_string())?;
            Ok(())
        }
    }

    fn metrics_steps(root: &Path) -> Vec<u64> {
        std::fs::read_to_string(root.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["step"].as_u64().unwrap())
            .collect()
    }

    #[test]
    fn the_loop_logs_samples_and_saves_on_schedule_and_after_the_last_step() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("run");
        let mut run = RunDir::create(&root, "x = 1\n").unwrap();
        let mut c = Counter { batches: 0, fail_at: None };
        let every = Every { log: 2, sample: 3, checkpoint: 4 };
        let r = run_steps(&mut c, Some(&mut run), Span { start: 0, total: 7 }, every, "t", false).unwrap();
        assert_eq!((r.steps_done, c.batches), (7, 7));
        assert_eq!(metrics_steps(&root), [2, 4, 6, 7]);
        let cks: Vec<String> = std::fs::read_dir(root.join("checkpoints"))
            .unwrap()
            .map(|e| std::fs::read_to_string(e.unwrap().path()).unwrap())
            .collect();
        let mut cks: Vec<u64> = cks.iter().map(|s| s.parse().unwrap()).collect();
        cks.sort();
        assert_eq!(cks, [4, 7]);
        assert!(r.last_checkpoint.unwrap().ends_with(&run.checkpoint_path(7).display().to_string()));
        let samples = std::fs::read_dir(root.join("samples")).unwrap().count();
        assert_eq!(samples, 3, "after steps 3, 6 and 7");
    }

    #[test]
    fn a_resumed_span_continues_the_schedule_and_a_failing_step_stops_it() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("run");
        let mut run = RunDir::create(&root, "x = 1\n").unwrap();
        let mut c = Counter { batches: 0, fail_at: Some(5) };
        let every = Every { log: 2, sample: 100, checkpoint: 100 };
        let e =
            run_steps(&mut c, Some(&mut run), Span { start: 3, total: 9 }, every, "t", false).unwrap_err();
        assert_eq!(e.to_string(), "step 5: the loss is not finite (NaN); the last good checkpoint is kept");
        assert_eq!(metrics_steps(&root), [4], "step 4 logged, nothing of the failed step");
        assert_eq!(c.batches, 3);
    }
}
