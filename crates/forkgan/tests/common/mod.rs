//! Helpers shared by the ForkGAN integration tests (each test binary uses a subset).
#![allow(dead_code)]
use md4all_dataset::synth::{self, SynthConfig};
use md4all_dataset::Condition;
use md4all_forkgan::model::ForkGan;
use md4all_forkgan::train::{DataConfig, RunConfig, TrainOptions};
use md4all_forkgan::ForkGanConfig;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use tch::{Device, Kind, Tensor};

/// libtorch's generator is process-global; tests that seed it take turns.
pub static RNG: Mutex<()> = Mutex::new(());

/// Takes the turn, on one libtorch thread: the tests run one at a time anyway, and on a busy
/// 2-core machine libtorch's spinning thread pool makes a tiny step 20–50× slower.
pub fn rng_lock() -> std::sync::MutexGuard<'static, ()> {
    let guard = RNG.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    guard
}

/// Translation at odd sizes (reflect-padded to a multiple of 4, cropped back) keeps the size
/// and the range and is deterministic (inference draws no random numbers).
pub fn assert_translation_handles_odd_sizes(g: &md4all_forkgan::generator::Generator) {
    use md4all_forkgan::generator::translate_any_size;
    for (h, w) in [(32, 64), (33, 61), (30, 47), (17, 21)] {
        let x = Tensor::rand([2, 3, h, w], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let a = tch::no_grad(|| translate_any_size(g, &x));
        assert_eq!(a.size(), [2, 3, h, w]);
        assert!(a.abs().max().double_value(&[]) <= 1.0);
        tch::manual_seed(99);
        let b = tch::no_grad(|| translate_any_size(g, &x));
        assert!(a.equal(&b), "{h}×{w}: translation must be deterministic");
    }
}

/// A day-like and an adverse-like (darker) batch in [−1, 1].
pub fn images(seed: i64, b: i64, h: i64, w: i64) -> (Tensor, Tensor) {
    tch::manual_seed(seed);
    let x = Tensor::rand([b, 3, h, w], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let y = (Tensor::rand([b, 3, h, w], (Kind::Float, Device::Cpu)) * 0.5 - 1.0).clamp(-1.0, 1.0);
    (x, y)
}

/// A synthetic world of 64×128 frames: `train_frames` day frames and `gan_frames` per condition.
pub fn world(dir: &Path, train_frames: u32, gan_frames: u32) {
    let cfg = SynthConfig {
        train_sequences: 1,
        train_frames,
        gan_sequences: 1,
        gan_frames,
        ..SynthConfig::sized(64, 128)
    };
    synth::generate(dir, &cfg, 2, &|| {}).unwrap();
}

/// A day-clear → night run on the world rendered in `dir` (its `train.jsonl` and
/// `gan-night.jsonl`).
pub fn night_run(dir: &Path, model: ForkGanConfig) -> RunConfig {
    RunConfig {
        model,
        data: DataConfig {
            domain: Condition::Night,
            day: dir.join("train.jsonl"),
            adverse: dir.join("gan-night.jsonl"),
        },
    }
}

/// `train`'s options for a test: the CPU, no progress bar, at most `max_steps` in all.
pub fn train_options(run: &Path, resume: bool, init_from: Option<PathBuf>, max_steps: u64) -> TrainOptions {
    TrainOptions {
        run: run.to_path_buf(),
        resume,
        init_from,
        max_steps: Some(max_steps),
        device: Device::Cpu,
        progress: false,
        distributed: None,
    }
}

/// Trains 6 steps straight, and 3 steps + save + load into a differently seeded model + 3 steps,
/// and asserts that the losses of the last step and every weight are bit-identical. Returns the
/// step-3 checkpoint and the losses of all 6 straight steps.
pub fn assert_stop_and_resume_is_bit_identical(
    cfg: &ForkGanConfig,
    dir: &Path,
) -> (PathBuf, Vec<md4all_forkgan::model::StepLosses>) {
    let (h, w) = (cfg.image.height as i64, cfg.image.width as i64);
    let batches: Vec<(Tensor, Tensor)> = (0..6).map(|i| images(100 + i, 1, h, w)).collect();

    tch::manual_seed(7);
    let mut full = ForkGan::new(cfg, Device::Cpu);
    let mut all = Vec::new();
    for (s, (x, y)) in batches.iter().enumerate() {
        all.push(full.train_step(x, y, s as u64, 1e-3).0);
    }

    tch::manual_seed(7);
    let mut a = ForkGan::new(cfg, Device::Cpu);
    for (s, (x, y)) in batches.iter().take(3).enumerate() {
        a.train_step(x, y, s as u64, 1e-3);
    }
    let path = dir.join("step-00000003.safetensors");
    a.save(&path, 3, &BTreeMap::new()).unwrap();
    drop(a);

    tch::manual_seed(12345);
    let mut b = ForkGan::new(cfg, Device::Cpu);
    let ck = md4all_runtime::Checkpoint::load(&path, Some("forkgan")).unwrap();
    assert_eq!(ck.step, 3);
    assert_eq!(&md4all_forkgan::model::checkpoint_config(&ck).unwrap(), cfg);
    b.load(&ck).unwrap();
    let mut resumed = Default::default();
    for (s, (x, y)) in batches.iter().enumerate().skip(3) {
        resumed = b.train_step(x, y, s as u64, 1e-3).0;
    }
    assert_eq!(resumed, all[5], "losses after resume");
    for vs in [(&full.vs_g, &b.vs_g), (&full.vs_d, &b.vs_d), (&full.vs_c, &b.vs_c)] {
        let other = vs.1.variables();
        for (n, t) in vs.0.variables() {
            assert!(t.equal(&other[&n]), "{n} differs after resume");
        }
    }
    (path, all)
}
