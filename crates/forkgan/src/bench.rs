//! `forkgan bench`: training steps/s and translate images/s at a given size, batch, preset and
//! device, with peak memory, as JSON. Inputs are random images (the loader has its own bench).
use crate::config::ForkGanConfig;
use crate::generator::translate_any_size;
use crate::model::ForkGan;
use md4all_runtime::device::synchronize;
use serde::Serialize;
use tch::{Device, Kind, Tensor};

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub preset: String,
    pub size: [u32; 2],
    pub batch: usize,
    pub device: String,
    pub train_steps: usize,
    pub train_seconds_per_step: f64,
    pub train_steps_per_second: f64,
    pub train_samples_per_second: f64,
    pub translate_images_per_second: f64,
    pub peak_rss_mb: Option<f64>,
    pub cuda_peak_note: Option<String>,
}

/// Times `steps` training steps (after one warm-up) and `steps` translate batches.
pub fn bench(cfg: &ForkGanConfig, batch: usize, steps: usize, device: Device) -> BenchReport {
    tch::manual_seed(0);
    let mut model = ForkGan::new(cfg, device);
    let (h, w) = (cfg.image.height as i64, cfg.image.width as i64);
    let x = Tensor::rand([batch as i64, 3, h, w], (Kind::Float, device)) * 2.0 - 1.0;
    let y = Tensor::rand([batch as i64, 3, h, w], (Kind::Float, device)) * 2.0 - 1.0;
    model.train_step(&x, &y, 0, cfg.train.lr);
    synchronize(device);
    let t0 = std::time::Instant::now();
    for s in 0..steps {
        model.train_step(&x, &y, s as u64 + 1, cfg.train.lr);
    }
    synchronize(device);
    let train = t0.elapsed().as_secs_f64() / steps.max(1) as f64;
    let _ = tch::no_grad(|| translate_any_size(&model.g_xy, &x));
    synchronize(device);
    let t1 = std::time::Instant::now();
    for _ in 0..steps {
        let _ = tch::no_grad(|| translate_any_size(&model.g_xy, &x));
    }
    synchronize(device);
    let translate = t1.elapsed().as_secs_f64() / steps.max(1) as f64;
    BenchReport {
        preset: cfg.preset.clone(),
        size: [cfg.image.height, cfg.image.width],
        batch,
        device: format!("{device:?}"),
        train_steps: steps,
        train_seconds_per_step: train,
        train_steps_per_second: 1.0 / train,
        train_samples_per_second: batch as f64 / train,
        translate_images_per_second: batch as f64 / translate,
        peak_rss_mb: md4all_runtime::fsutil::peak_rss_bytes().map(|b| b as f64 / 1048576.0),
        cuda_peak_note: matches!(device, Device::Cuda(_))
            .then(|| "peak RSS is host memory; GPU memory is not reported by tch".to_string()),
    }
}
