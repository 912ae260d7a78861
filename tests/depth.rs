//! `md4all-depth` from the command line: train → eval → table → predict → export on a tiny
//! synthetic world, and clear one-line errors with a non-zero exit for bad input.
use md4all::{run, run_ok};

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn train_eval_table_predict_export_from_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    let world = "height = 64\nwidth = 96\nhfov_deg = 64.6\ncamera_height = 1.5\nframe_rate = 10.0\n\
        train_sequences = 1\ntrain_frames = 6\ngan_sequences = 0\ngan_frames = 0\nval_sequences = 0\n\
        val_frames = 0\ntest_sequences = 1\ntest_frames = 2\noracle = true\nsupersample = 2\n";
    std::fs::write(dir.path().join("world.toml"), world).unwrap();
    run_ok("md4all-data", &["synth", "--config", &d("world.toml"), "--out", &d("world")]);
    let train = d("world/train.jsonl");
    let common = ["--data", train.as_str(), "--preset", "tiny", "--max-steps", "2"];
    let report = run_ok(
        "md4all-depth",
        &[&["train", "--method", "baseline", "--run", &d("base")][..], &common].concat(),
    );
    let v: serde_json::Value = serde_json::from_str(&report).unwrap();
    assert_eq!(v["steps_done"], 2, "{report}");
    let table = run_ok("md4all-depth", &["eval", "--run", &d("base"), "--manifest", &d("world/test.jsonl")]);
    for c in
        ["| all |", "| day-clear |", "| night |", "| day-rain |", "| night-rain |", "| fog |", "| snow |"]
    {
        assert!(table.contains(c), "{c} missing:\n{table}");
    }
    let cmp = run_ok(
        "md4all-depth",
        &["table", &format!("baseline={}", d("base/eval/test.json")), "--conditions", "day-clear,night"],
    );
    assert!(cmp.starts_with("| method | day-clear absRel |") && cmp.contains("| baseline |"), "{cmp}");
    run_ok(
        "md4all-depth",
        &["predict", "--run", &d("base"), "--in", &d("world/test.jsonl"), "--out", &d("pred")],
    );
    assert!(dir.path().join("pred/images/test/night/s000/000000_depth.png").exists());
    run_ok("md4all-depth", &["export", "--run", &d("base"), "--out", &d("depth.pt")]);
    assert!(std::fs::metadata(dir.path().join("depth.pt")).unwrap().len() > 10_000);

    // DD without a teacher, AD without translations: refused before anything is written.
    let o = run(
        "md4all-depth",
        &[&["train", "--method", "dd", "--translations", "oracle", "--run", &d("dd")][..], &common].concat(),
    );
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--teacher"), "{}", stderr(&o));
    assert!(!dir.path().join("dd/config.toml").exists(), "nothing written for a refused run");
    let o = run("md4all-depth", &[&["train", "--method", "ad", "--run", &d("ad")][..], &common].concat());
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--translations"), "{}", stderr(&o));
}

#[test]
fn bad_inputs_name_the_file() {
    let o = run("md4all-depth", &["eval", "--checkpoint", "/nonexistent/ck.safetensors"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("/nonexistent/ck.safetensors"), "{}", stderr(&o));
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("train.jsonl");
    std::fs::write(&bad, "{\"id\": 1}\n").unwrap();
    let o = run(
        "md4all-depth",
        &["train", "--data", bad.to_str().unwrap(), "--run", dir.path().join("r").to_str().unwrap()],
    );
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(e.contains("train.jsonl") && e.contains("line 1"), "{e}");
    let o = run(
        "md4all-depth",
        &[
            "train",
            "--size",
            "100x200",
            "--data",
            bad.to_str().unwrap(),
            "--run",
            dir.path().join("r2").to_str().unwrap(),
        ],
    );
    assert!(stderr(&o).contains("multiple of 32"), "{}", stderr(&o));
}
