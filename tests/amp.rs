//! `forkgan train --amp` / `forkgan bench --amp` (fp16 autocast with loss scaling): refused on a
//! CPU before anything is written; on CUDA (`--features cuda-tests`) a run trains, checkpoints
//! its loss scale and resumes.
use md4all::{run, run_ok};

fn world(dir: &std::path::Path) -> String {
    let d = |p: &str| dir.join(p).display().to_string();
    let world = "height = 64\nwidth = 128\nhfov_deg = 64.6\ncamera_height = 1.5\nframe_rate = 30.0\n\
        train_sequences = 1\ntrain_frames = 4\ngan_sequences = 1\ngan_frames = 4\nval_sequences = 0\n\
        val_frames = 0\ntest_sequences = 0\ntest_frames = 0\noracle = false\nsupersample = 1\n";
    std::fs::write(dir.join("world.toml"), world).unwrap();
    run_ok("md4all-data", &["synth", "--config", &d("world.toml"), "--out", &d("world")]);
    format!("day={},night={}", d("world/train.jsonl"), d("world/gan-night.jsonl"))
}

#[test]
#[cfg_attr(feature = "cuda-tests", ignore = "this machine has CUDA")]
fn amp_is_refused_on_the_cpu_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let data = world(dir.path());
    let run_dir = dir.path().join("run").display().to_string();
    let o = run(
        "forkgan",
        &["train", "--amp", "--preset", "tiny", "--data", &data, "--max-steps", "2", "--run", &run_dir],
    );
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--amp") && err.contains("needs a CUDA device"), "{err}");
    assert!(!dir.path().join("run").exists(), "no run folder for a refused run");
    let o = run("forkgan", &["bench", "--amp", "--preset", "tiny"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("needs a CUDA device"));
}

#[cfg(feature = "cuda-tests")]
#[test]
fn amp_trains_checkpoints_its_scale_and_resumes_on_cuda() {
    let dir = tempfile::tempdir().unwrap();
    let data = world(dir.path());
    let run_dir = dir.path().join("run").display().to_string();
    let common = ["--device", "cuda", "--amp", "--preset", "tiny"];
    let first = run_ok(
        "forkgan",
        &[&["train"][..], &common, &["--data", &data, "--max-steps", "5", "--run", &run_dir]].concat(),
    );
    let v: serde_json::Value = serde_json::from_str(&first).unwrap();
    assert_eq!(v["steps_done"], 5, "{first}");
    for (k, x) in v["last_losses"].as_object().unwrap() {
        assert!(x.as_f64().unwrap().is_finite(), "{k}: {x}");
    }
    let ck = std::fs::read(dir.path().join("run/checkpoints/step-00000005.safetensors")).unwrap();
    let header_len = u64::from_le_bytes(ck[..8].try_into().unwrap()) as usize;
    let header = String::from_utf8_lossy(&ck[8..8 + header_len]);
    assert!(header.contains("\"scaler.scale\"") && header.contains("\"scaler.growth_tracker\""), "{header}");
    let again =
        run_ok("forkgan", &["train", "--device", "cuda", "--resume", "--max-steps", "8", "--run", &run_dir]);
    let v: serde_json::Value = serde_json::from_str(&again).unwrap();
    assert_eq!(v["steps_done"], 3, "{again}");
    let bench =
        run_ok("forkgan", &["bench", "--device", "cuda", "--amp", "--preset", "demo", "--steps", "2"]);
    assert!(bench.contains("train_samples_per_second"), "{bench}");
}
