//! Run folders, one implementation for every trainer:
//!
//! ```text
//! RUN/config.toml      the resolved config, every default written out
//! RUN/metrics.jsonl    one JSON record per logged step
//! RUN/events.out.tfevents.*   TensorBoard scalars and images
//! RUN/samples/         image grids, `{tag}-{step:08}.png`
//! RUN/checkpoints/     `step-{step:08}.safetensors`
//! RUN/eval/            evaluation tables
//! ```
//! A new run refuses a folder that already holds one (nothing is overwritten); a resumed run
//! continues the folder, first dropping metric records of steps past its checkpoint so the log
//! reads as if the run had never stopped.
use crate::fsutil::write_atomic;
use crate::images::png_bytes;
use crate::tensorboard::EventWriter;
use image::RgbImage;
use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("run folder {0} already holds a run (config.toml exists): pass --resume to continue it, or choose another --run")]
    Exists(PathBuf),
    #[error("cannot resume {0}: it holds no config.toml (is it a run folder?)")]
    NotARun(PathBuf),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: io::Error },
    #[error("{path}: the config does not serialize to TOML: {cause}")]
    Config { path: PathBuf, cause: String },
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> RunError + '_ {
    move |source| RunError::Io { path: path.into(), source }
}

/// An open run folder.
pub struct RunDir {
    root: PathBuf,
    metrics: File,
    events: EventWriter,
}

/// The resolved config as TOML.
pub fn config_toml<T: serde::Serialize>(config: &T) -> Result<String, toml::ser::Error> {
    toml::to_string(config)
}

impl RunDir {
    /// Starts a new run in `root` (created if missing; refused if it already holds a run).
    pub fn create(root: &Path, config_toml: &str) -> Result<Self, RunError> {
        let config = root.join("config.toml");
        if config.exists() {
            return Err(RunError::Exists(root.into()));
        }
        for sub in ["checkpoints", "samples", "eval"] {
            let d = root.join(sub);
            std::fs::create_dir_all(&d).map_err(io_err(&d))?;
        }
        write_atomic(&config, config_toml.as_bytes()).map_err(io_err(&config))?;
        Self::open(root)
    }

    /// Continues the run in `root` from a checkpoint taken after `step` steps.
    pub fn resume(root: &Path, step: u64) -> Result<Self, RunError> {
        if !root.join("config.toml").exists() {
            return Err(RunError::NotARun(root.into()));
        }
        let metrics = root.join("metrics.jsonl");
        if metrics.exists() {
            let text = std::fs::read_to_string(&metrics).map_err(io_err(&metrics))?;
            let kept: String = text
                .lines()
                .filter(|line| {
                    let step_of = serde_json::from_str::<serde_json::Value>(line)
                        .ok()
                        .and_then(|v| v.get("step").and_then(|s| s.as_u64()));
                    step_of.is_none_or(|s| s <= step) && !line.trim().is_empty()
                })
                .flat_map(|line| [line, "\n"])
                .collect();
            write_atomic(&metrics, kept.as_bytes()).map_err(io_err(&metrics))?;
        }
        let mut run = Self::open(root)?;
        // TensorBoard keeps only events of steps below a START's step: those up to `step` stay.
        run.events.session_start(step as i64 + 1).map_err(io_err(root))?;
        Ok(run)
    }

    fn open(root: &Path) -> Result<Self, RunError> {
        let metrics_path = root.join("metrics.jsonl");
        let metrics = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&metrics_path)
            .map_err(io_err(&metrics_path))?;
        let events = EventWriter::create(root).map_err(io_err(root))?;
        Ok(Self { root: root.into(), metrics, events })
    }

    /// The saved config of the run in `root`.
    pub fn read_config(root: &Path) -> Result<String, RunError> {
        let p = root.join("config.toml");
        if !p.exists() {
            return Err(RunError::NotARun(root.into()));
        }
        std::fs::read_to_string(&p).map_err(io_err(&p))
    }

    pub fn root(&self) -> &Path {
        &self.root
    }
    pub fn checkpoints_dir(&self) -> PathBuf {
        self.root.join("checkpoints")
    }
    pub fn samples_dir(&self) -> PathBuf {
        self.root.join("samples")
    }
    pub fn eval_dir(&self) -> PathBuf {
        self.root.join("eval")
    }
    pub fn events_path(&self) -> &Path {
        self.events.path()
    }

    /// Where the checkpoint taken after `step` steps goes.
    pub fn checkpoint_path(&self, step: u64) -> PathBuf {
        self.checkpoints_dir().join(crate::checkpoint::file_name(step))
    }

    /// The newest checkpoint of the run in `root`, if any.
    pub fn latest_checkpoint(root: &Path) -> Option<PathBuf> {
        crate::checkpoint::latest_in(&root.join("checkpoints"))
    }

    /// Logs scalars of a step to `metrics.jsonl` and TensorBoard.
    pub fn log(&mut self, step: u64, values: &[(&str, f64)]) -> Result<(), RunError> {
        let mut record = serde_json::Map::new();
        record.insert("step".into(), step.into());
        let wall = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        record.insert("wall_time".into(), wall.into());
        for (k, v) in values {
            record.insert((*k).into(), (*v).into());
        }
        let path = self.root.join("metrics.jsonl");
        writeln!(self.metrics, "{}", serde_json::Value::Object(record)).map_err(io_err(&path))?;
        self.metrics.flush().map_err(io_err(&path))?;
        self.events.scalars(step as i64, values).map_err(io_err(&self.root))?;
        self.events.flush().map_err(io_err(&self.root))
    }

    /// Writes `samples/{tag}-{step:08}.png` and the same image to TensorBoard.
    pub fn log_image(&mut self, step: u64, tag: &str, img: &RgbImage) -> Result<PathBuf, RunError> {
        let png = png_bytes(img);
        let safe_tag: String = tag
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
            .collect();
        let path = self.samples_dir().join(format!("{safe_tag}-{step:08}.png"));
        write_atomic(&path, &png).map_err(io_err(&path))?;
        self.events
            .image_png(step as i64, tag, img.height(), img.width(), 3, &png)
            .map_err(io_err(&self.root))?;
        self.events.flush().map_err(io_err(&self.root))?;
        Ok(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensorboard::read_events;

    #[test]
    fn new_run_refuses_an_existing_one_and_resume_trims_metrics() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("run");
        let mut run = RunDir::create(&root, "lr = 0.1\n").unwrap();
        for step in [10, 20, 30] {
            run.log(step, &[("loss", step as f64 / 10.0)]).unwrap();
        }
        let img = RgbImage::from_pixel(4, 2, image::Rgb([1, 2, 3]));
        let png = run.log_image(20, "samples/grid", &img).unwrap();
        assert!(png.ends_with("samples/samples_grid-00000020.png"));
        let events_path = run.events_path().to_path_buf();
        drop(run);

        let e = RunDir::create(&root, "lr = 0.2\n").err().unwrap().to_string();
        assert!(e.contains("already holds a run") && e.contains("--resume"), "{e}");
        assert_eq!(RunDir::read_config(&root).unwrap(), "lr = 0.1\n");

        let events = read_events(&events_path).unwrap();
        assert_eq!(events.iter().filter(|e| !e.scalars.is_empty()).count(), 3);
        assert_eq!(events.iter().filter(|e| !e.images.is_empty()).count(), 1);

        let mut run = RunDir::resume(&root, 20).unwrap();
        run.log(30, &[("loss", 3.5)]).unwrap();
        let text = std::fs::read_to_string(root.join("metrics.jsonl")).unwrap();
        let losses: Vec<(u64, f64)> = text
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .map(|v| (v["step"].as_u64().unwrap(), v["loss"].as_f64().unwrap()))
            .collect();
        assert_eq!(losses, [(10, 1.0), (20, 2.0), (30, 3.5)]);
        let resumed = read_events(run.events_path()).unwrap();
        assert!(resumed.iter().any(|e| e.session_start && e.step == 21));

        let e = RunDir::resume(&dir.path().join("nothing"), 0).err().unwrap().to_string();
        assert!(e.contains("holds no config.toml"), "{e}");
    }
}
