//! Helpers shared by the fixture tests: JSON tensors, tolerances, the formula weights both the
//! oracle scripts (`scripts/fixtures/*.py`) and these tests compute.
#![allow(dead_code)]
use md4all_dataset::synth::{self, SynthConfig};
use md4all_depth::model;
use md4all_depth::train::TrainOptions;
use md4all_runtime::checkpoint::Checkpoint;
use serde_json::Value;
use std::path::Path;
use std::sync::OnceLock;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

/// A full tensor of a fixture: `{"shape", "data"}`.
pub fn tensor(v: &Value) -> Tensor {
    let shape: Vec<i64> = v["shape"].as_array().unwrap().iter().map(|d| d.as_i64().unwrap()).collect();
    let data: Vec<f32> = v["data"].as_array().unwrap().iter().map(|d| d.as_f64().unwrap() as f32).collect();
    Tensor::from_slice(&data).view(shape.as_slice())
}

#[track_caller]
pub fn assert_close(got: &Tensor, want: &Tensor, tol: f64, what: &str) {
    assert_eq!(got.size(), want.size(), "{what}: shape");
    let err = (got - want).abs().max().double_value(&[]);
    assert!(err <= tol, "{what}: max |error| {err:e} > {tol:e}");
}

/// Fills every variable with the fixture's formula: s_i = sin(0.37·i + 0.011·n) (running
/// variance 1 + 0.5s, running mean, biases 0.1s, 1-D weights 1 + 0.1s, others s·√(3/fan_in),
/// AdaBins' positional table 0.5 + 0.5s).
pub fn formula_weights(vs: &VarStore) {
    tch::no_grad(|| {
        for (name, mut var) in vs.variables() {
            let n = var.numel();
            let shape = var.size();
            let s: Vec<f64> = (0..n).map(|i| (0.37 * i as f64 + 0.011 * n as f64).sin()).collect();
            let vals: Vec<f32> = if name.ends_with("positional_encodings") {
                s.iter().map(|v| (0.5 + 0.5 * v) as f32).collect()
            } else if name.ends_with("running_var") {
                s.iter().map(|v| (1.0 + 0.5 * v) as f32).collect()
            } else if name.ends_with("running_mean") {
                s.iter().map(|v| (0.1 * v) as f32).collect()
            } else if name.ends_with("bias") {
                s.iter().map(|v| (0.1 * v) as f32).collect()
            } else if shape.len() == 1 {
                s.iter().map(|v| (1.0 + 0.1 * v) as f32).collect()
            } else {
                let fan_in = shape[1..].iter().product::<i64>() as f64;
                let a = (3.0 / fan_in).sqrt();
                s.iter().map(|v| (v * a) as f32).collect()
            };
            var.copy_(&Tensor::from_slice(&vals).view(shape.as_slice()));
        }
    });
}

pub fn formula_input(shape: &[i64], f: impl Fn(f64) -> f64) -> Tensor {
    let n: i64 = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|i| f(i as f64) as f32).collect();
    Tensor::from_slice(&v).view(shape)
}

#[track_caller]
pub fn assert_summary(t: &Tensor, want: &Value, what: &str) {
    assert_summary_tol(t, want, what, 1e-4)
}

/// `rel`: relative tolerance. Batch statistics (train mode) divide by small per-channel standard
/// deviations, which amplify float rounding, so train mode is checked at 1e-3.
#[track_caller]
pub fn assert_summary_tol(t: &Tensor, want: &Value, what: &str, rel: f64) {
    let shape: Vec<i64> = want["shape"].as_array().unwrap().iter().map(|d| d.as_i64().unwrap()).collect();
    assert_eq!(t.size(), shape, "{what}: shape");
    let t64 = t.to_kind(Kind::Double);
    let mean = t64.mean(Kind::Double).double_value(&[]);
    let std = t64.std(false).double_value(&[]);
    let scale = want["std"].as_f64().unwrap().abs().max(want["mean"].as_f64().unwrap().abs()).max(1e-3);
    assert!(
        (mean - want["mean"].as_f64().unwrap()).abs() < rel * scale,
        "{what}: mean {mean} vs {}",
        want["mean"]
    );
    assert!(
        (std - want["std"].as_f64().unwrap()).abs() < rel * scale,
        "{what}: std {std} vs {}",
        want["std"]
    );
    let head: Vec<f64> = want["head"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let got: Vec<f64> = Vec::try_from(t64.flatten(0, -1).narrow(0, 0, head.len() as i64)).unwrap();
    for (i, (g, w)) in got.iter().zip(&head).enumerate() {
        assert!((g - w).abs() <= 1e-5 + rel * w.abs(), "{what}[{i}]: {g} vs {w}");
    }
}

pub fn check_state_dict_names(vs: &VarStore, case: &Value, case_name: &str) {
    let keys = case["params"]["state_dict_keys"].as_array().unwrap();
    let mut want: Vec<(String, Vec<i64>)> = keys
        .iter()
        .map(|k| {
            let name = k[0].as_str().or_else(|| k["name"].as_str()).unwrap().to_string();
            let shape = k[1].as_array().or_else(|| k["shape"].as_array()).unwrap();
            (name, shape.iter().map(|d| d.as_i64().unwrap()).collect())
        })
        .collect();
    want.sort();
    let mut got: Vec<(String, Vec<i64>)> = vs.variables().into_iter().map(|(n, t)| (n, t.size())).collect();
    got.sort();
    assert_eq!(got, want, "{case_name}: parameter names and shapes follow the reference");
}

/// The tiny synthetic world of the training tests (64×128, oracle translations), rendered once
/// per test binary.
pub fn world() -> &'static Path {
    static W: OnceLock<tempfile::TempDir> = OnceLock::new();
    W.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let cfg = SynthConfig {
            train_sequences: 1,
            train_frames: 8,
            test_sequences: 1,
            test_frames: 3,
            oracle: true,
            ..SynthConfig::sized(64, 128)
        };
        synth::generate(dir.path(), &cfg, 5, &|| {}).unwrap();
        dir
    })
    .path()
}

pub fn opts(run: &Path, resume: bool, max: u64) -> TrainOptions {
    TrainOptions {
        run: run.into(),
        resume,
        max_steps: Some(max),
        device: Device::Cpu,
        progress: false,
        distributed: None,
    }
}

pub fn tensors(path: &Path) -> Vec<(String, Tensor)> {
    Checkpoint::load(path, Some(model::KIND)).unwrap().tensors.into_iter().collect()
}
