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
    // The bench on the training loader: each timed step's wait for its batch is reported.
    let bench = run_ok(
        "md4all-depth",
        &[
            "bench",
            "--preset",
            "tiny",
            "--size",
            "64x96",
            "--batch",
            "2",
            "--steps",
            "3",
            "--manifest",
            &train,
        ],
    );
    let b: serde_json::Value = serde_json::from_str(&bench).unwrap();
    let waits = b["data_wait_s_all"].as_array().unwrap();
    assert_eq!(waits.len(), 3, "{bench}");
    assert!(waits.iter().all(|w| w.as_f64().unwrap() >= 0.0), "{bench}");
    let share = b["data_wait_share"].as_f64().unwrap();
    assert!((0.0..1.0).contains(&share) && b["samples_per_s_with_data"].as_f64().unwrap() > 0.0, "{bench}");
    assert_eq!(b["data"].as_str(), Some(train.as_str()));
    let table = run_ok("md4all-depth", &["eval", "--run", &d("base"), "--manifest", &d("world/test.jsonl")]);
    for c in
        ["| all |", "| day-clear |", "| night |", "| day-rain |", "| night-rain |", "| fog |", "| snow |"]
    {
        assert!(table.contains(c), "{c} missing:\n{table}");
    }
    // The curve over the run's checkpoints: its one point is the eval report's numbers, beside
    // what training logged, with the constant-depth floor.
    run_ok("md4all-depth", &["curve", "--run", &d("base"), "--manifest", &d("world/test.jsonl")]);
    let eval: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("base/eval/test.json")).unwrap())
            .unwrap();
    let curve: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("base/eval/curve-test.json")).unwrap())
            .unwrap();
    let point = &curve["points"][0];
    assert_eq!(point["step"], 2, "{curve}");
    let r = &eval["report"]["results"];
    assert_eq!(
        point["buckets"]["day-clear"]["abs_rel_raw"],
        r["raw"]["80"]["day-clear"]["metrics"]["abs_rel"]
    );
    assert_eq!(point["buckets"]["night"]["abs_rel_scaled"], r["gt"]["80"]["night"]["metrics"]["abs_rel"]);
    assert!(point["train"]["train/translation_target"].as_f64().unwrap() > 0.0, "{curve}");
    assert!(curve["constant_depth"]["day-clear"].as_f64().unwrap() > 0.0, "{curve}");
    let md = std::fs::read_to_string(dir.path().join("base/eval/curve-test.md")).unwrap();
    assert!(md.contains("A constant depth scores") && md.contains("\n| 2 | "), "{md}");
    assert!(std::fs::read_to_string(dir.path().join("base/eval/curve-test.svg"))
        .unwrap()
        .contains("<polyline"));
    let o = run("md4all-depth", &["curve", "--run", &d("nothing-here")]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("nothing-here holds no checkpoint"), "{}", stderr(&o));
    let cmp = run_ok(
        "md4all-depth",
        &["table", &format!("baseline={}", d("base/eval/test.json")), "--conditions", "day-clear,night"],
    );
    assert!(cmp.starts_with("| method | day-clear absRel |") && cmp.contains("| baseline |"), "{cmp}");
    // With --constant-depth the last row is a constant depth's median-scaled score on that
    // split: the curve's floor, whatever the table's mode.
    let floor = format!("{:.4}", curve["constant_depth"]["day-clear"].as_f64().unwrap());
    for mode in ["raw", "gt"] {
        let cmp = run_ok(
            "md4all-depth",
            &[
                "table",
                &format!("baseline={}", d("base/eval/test.json")),
                "--conditions",
                "day-clear,night",
                "--mode",
                mode,
                "--constant-depth",
                &d("world/test.jsonl"),
            ],
        );
        let last = cmp.trim_end().lines().last().unwrap();
        assert!(last.starts_with(&format!("| constant depth, median-scaled | {floor} |")), "{cmp}");
    }
    run_ok(
        "md4all-depth",
        &["predict", "--run", &d("base"), "--in", &d("world/test.jsonl"), "--out", &d("pred")],
    );
    assert!(dir.path().join("pred/images/test/night/s000/000000_depth.png").exists());
    run_ok("md4all-depth", &["export", "--run", &d("base"), "--out", &d("depth.pt")]);
    assert!(std::fs::metadata(dir.path().join("depth.pt")).unwrap().len() > 10_000);

    // A run's config.toml as --config: its data and method stay (not the default world's), and
    // a flag still overrides.
    let cfg = d("base/config.toml");
    run_ok("md4all-depth", &["train", "--config", &cfg, "--max-steps", "1", "--run", &d("again")]);
    let again = std::fs::read_to_string(dir.path().join("again/config.toml")).unwrap();
    assert!(again.contains(&format!("train = \"{train}\"")), "{again}");
    assert!(again.contains("method = \"baseline\""), "{again}");
    // The pose order and start, the velocity weight and warm-up and the checkpoint interval from
    // the command line.
    let flags = [
        "--pose-order",
        "temporal",
        "--pose-init",
        "identity",
        "--velocity-weight",
        "0.1",
        "--velocity-warmup",
        "200",
        "--checkpoint-every",
        "1",
    ];
    run_ok(
        "md4all-depth",
        &[&["train", "--config", &cfg, "--max-steps", "1", "--run", &d("flags")][..], &flags].concat(),
    );
    let flagged = std::fs::read_to_string(dir.path().join("flags/config.toml")).unwrap();
    for line in [
        "pose_key_first = false",
        "pose_init = \"identity\"",
        "velocity_weight = 0.1",
        "velocity_warmup = 200",
        "checkpoint_every = 1",
    ] {
        assert!(flagged.contains(line), "{line}: {flagged}");
    }
    assert!(again.contains("pose_key_first = true"), "the preset's md4all order: {again}");
    let o = run("md4all-depth", &["train", "--config", &cfg, "--velocity-weight=-1", "--run", &d("neg")]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--velocity-weight -1: must be a number ≥ 0"), "{}", stderr(&o));
    assert!(!dir.path().join("neg/config.toml").exists(), "nothing written for a refused run");
    let o = run(
        "md4all-depth",
        &["train", "--config", &cfg, "--method", "ad", "--max-steps", "1", "--run", &d("ad-cfg")],
    );
    assert!(stderr(&o).contains("--translations"), "the flag's method applies: {}", stderr(&o));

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
    // `train --mix 0.66` alone is md4all-AD (which then asks for its translations), never a
    // baseline that ignores the mix; the baseline with a mix is refused.
    let o = run("md4all-depth", &[&["train", "--mix", "0.66", "--run", &d("mix")][..], &common].concat());
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--translations"), "{}", stderr(&o));
    let o = run(
        "md4all-depth",
        &[&["train", "--method", "baseline", "--mix", "0.5", "--run", &d("bm")][..], &common].concat(),
    );
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--mix: the baseline trains on the easy images alone"), "{}", stderr(&o));
    assert!(!dir.path().join("bm/config.toml").exists());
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

/// A pipeline test's files in `dir`: `world.toml` (one short sequence per split) and `p.toml`,
/// whose output goes to `dir/out`, on that world, with `stages` after its `[world]` table.
fn write_pipeline(dir: &std::path::Path, stages: &str) {
    let world = "height = 64\nwidth = 128\nhfov_deg = 64.6\ncamera_height = 1.5\nframe_rate = 30.0\n\
        train_sequences = 1\ntrain_frames = 6\ngan_sequences = 1\ngan_frames = 4\nval_sequences = 0\n\
        val_frames = 0\ntest_sequences = 1\ntest_frames = 2\noracle = true\nsupersample = 1\n";
    std::fs::write(dir.join("world.toml"), world).unwrap();
    let pipeline = format!(
        "out = \"{}\"\n[world]\nconfig = \"{}\"\n{stages}",
        dir.join("out").display(),
        dir.join("world.toml").display()
    );
    std::fs::write(dir.join("p.toml"), pipeline).unwrap();
}

#[test]
fn a_pipeline_file_runs_every_stage_and_a_second_run_skips_them() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    write_pipeline(
        dir.path(),
        "[forkgan]\ndomains = [\"night\"]\npreset = \"tiny\"\nsteps = 2\n\
         [[depth]]\nname = \"baseline\"\nmethod = \"baseline\"\npreset = \"tiny\"\nsteps = 2\n\
         [[depth]]\nname = \"md4all-DD\"\nmethod = \"dd\"\npreset = \"tiny\"\ntranslations = \"forkgan\"\nteacher = \"baseline\"\nsteps = 2\n\
         [[depth]]\nname = \"AdaBins\"\nmethod = \"supervised\"\npreset = \"tiny\"\ndata = \"all\"\nsteps = 2\nargs = [\"--conditions\", \"day-clear,day-rain\"]\n\
         [report]\nground_truth = [\"lidar\", \"dense\"]\n",
    );
    let t0 = std::time::Instant::now();
    let tables = run_ok("md4all", &["pipeline", &d("p.toml")]);
    let first = t0.elapsed().as_secs_f64();
    for row in [
        "| baseline |",
        "| md4all-DD |",
        "| AdaBins |",
        "lidar ground truth",
        "dense ground truth",
        "each depth median-scaled to the ground truth",
        "| constant depth, median-scaled |",
    ] {
        assert!(tables.contains(row), "{row} missing:\n{tables}");
    }
    assert_eq!(std::fs::read_to_string(dir.path().join("out/results.md")).unwrap().trim(), tables.trim());
    let png = image::open(dir.path().join("out/comparison.png")).unwrap();
    assert!(png.height() > 6 * 64 && png.width() > 4 * 128, "6 rows × (input, 2 models, GT)");
    assert!(dir.path().join("out/translated/night/translations.jsonl").exists());
    // A second run redoes nothing: the runs resume finished, the evaluations are current.
    let eval = dir.path().join("out/eval/baseline-lidar.json");
    let stamp = std::fs::metadata(&eval).unwrap().modified().unwrap();
    let gan_eval = dir.path().join("out/runs/forkgan-night/eval/translation-night.md");
    let gan_stamp = std::fs::metadata(&gan_eval).unwrap().modified().unwrap();
    // (`md4all-depth pipeline` is an alias of `md4all pipeline`.)
    let t1 = std::time::Instant::now();
    let again = run_ok("md4all-depth", &["pipeline", &d("p.toml")]);
    assert_eq!(again, tables);
    assert_eq!(std::fs::metadata(&eval).unwrap().modified().unwrap(), stamp, "no evaluation was redone");
    assert_eq!(
        std::fs::metadata(&gan_eval).unwrap().modified().unwrap(),
        gan_stamp,
        "the translator's evaluation was not redone"
    );
    assert!(t1.elapsed().as_secs_f64() < first, "the second run is faster");
    // A teacher that comes later is refused before anything runs.
    let bad = "out = \"x\"\n[world]\n[[depth]]\nname = \"dd\"\nmethod = \"dd\"\nteacher = \"later\"\n";
    std::fs::write(dir.path().join("bad.toml"), bad).unwrap();
    let o = run("md4all", &["pipeline", &d("bad.toml")]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("bad.toml") && stderr(&o).contains("earlier run"), "{}", stderr(&o));
}

#[test]
fn a_pipeline_with_seeds_trains_each_run_per_seed_and_tables_mean_and_sd() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    write_pipeline(
        dir.path(),
        "[[depth]]\nname = \"baseline\"\nmethod = \"baseline\"\npreset = \"tiny\"\nsteps = 2\n\
         [[depth]]\nname = \"md4all-DD\"\nmethod = \"dd\"\npreset = \"tiny\"\ntranslations = \"oracle\"\nteacher = \"baseline\"\nsteps = 2\n\
         [report]\nconditions = [\"day-clear\", \"night\"]\n",
    );
    let text = std::fs::read_to_string(dir.path().join("p.toml")).unwrap();
    std::fs::write(dir.path().join("p.toml"), format!("seeds = [1, 2]\n{text}")).unwrap();
    let tables = run_ok("md4all", &["pipeline", "--threads", "1", &d("p.toml")]);
    // --threads reaches every tool: the trainer reports the thread count it ran with.
    let log = std::fs::read_to_string(dir.path().join("out/logs/depth-baseline-seed-2.json")).unwrap();
    let report: serde_json::Value = serde_json::from_str(&log).unwrap();
    assert_eq!(report["torch_threads"], 1, "{log}");
    let abs_rel = |seed: u64| {
        let path = dir.path().join(format!("out/eval/baseline-seed-{seed}-lidar.json"));
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        v["report"]["results"]["raw"]["80"]["day-clear"]["metrics"]["abs_rel"].as_f64().unwrap()
    };
    let (a, b) = (abs_rel(1), abs_rel(2));
    assert_ne!(a, b, "the seeds trained the same model");
    let mean = (a + b) / 2.0;
    // The sample sd of two values is |a − b| / √2.
    let sd = (a - b).abs() / 2f64.sqrt();
    let row =
        tables.lines().find(|l| l.starts_with("| baseline (n = 2) |")).unwrap_or_else(|| panic!("{tables}"));
    assert!(row.starts_with(&format!("| baseline (n = 2) | {mean:.4} ± {sd:.4} |")), "{row}");
    assert!(tables.contains("| md4all-DD (n = 2) |"), "{tables}");
    // The students learnt from the teacher of their own seed.
    for seed in [1, 2] {
        let config = std::fs::read_to_string(
            dir.path().join(format!("out/runs/depth-md4all-dd-seed-{seed}/config.toml")),
        )
        .unwrap();
        assert!(config.contains(&format!("depth-baseline-seed-{seed}")), "{config}");
    }
}

#[test]
fn the_pipeline_finds_its_tools_beside_it_or_on_path_and_names_a_missing_one() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    write_pipeline(dir.path(), "");
    // `md4all` alone in a folder: its tools are neither beside it nor on PATH.
    std::fs::create_dir(dir.path().join("bin")).unwrap();
    let lone = dir.path().join("bin/md4all");
    std::fs::copy(md4all::bin_path("md4all"), &lone).unwrap();
    let o = std::process::Command::new(&lone)
        .args(["pipeline", &d("p.toml")])
        .env("PATH", "")
        .env_remove("LD_LIBRARY_PATH")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(e.contains("`md4all-data` is neither beside") && e.contains("nor on PATH"), "{e}");
    // With the tools' folder on PATH it runs (this file only renders and checks the world).
    let tools = md4all::bin_path("md4all-data").parent().unwrap().to_path_buf();
    let o = std::process::Command::new(&lone)
        .args(["pipeline", &d("p.toml")])
        .env("PATH", tools)
        .env_remove("LD_LIBRARY_PATH")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(dir.path().join("out/world/test.jsonl").exists());
    // --dry-run prints the stages and runs none.
    let plan = run_ok("md4all", &["pipeline", "--dry-run", &d("p.toml")]);
    assert!(plan.starts_with("md4all-data synth --out ") && plan.contains("md4all-data check "), "{plan}");
}

#[test]
fn a_pipeline_killed_halfway_resumes_and_completes() {
    use std::os::unix::process::CommandExt;
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    // The translator checkpoints every 5 of its 200 steps (50 epochs of 4 pairs): the kill
    // lands inside its training.
    write_pipeline(
        dir.path(),
        "[forkgan]\ndomains = [\"night\"]\npreset = \"tiny\"\nsteps = 200\nargs = [\"--epochs\", \"50\"]\n\
         [[depth]]\nname = \"baseline\"\nmethod = \"baseline\"\npreset = \"tiny\"\nsteps = 2\n",
    );
    // Its own process group, killed as a whole (as Ctrl-C kills the pipeline and its stage); one
    // libtorch thread per process, as the suite runs tests side by side.
    let mut child = md4all::command("md4all")
        .env("OMP_NUM_THREADS", "1")
        .args(["pipeline", &d("p.toml")])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .process_group(0)
        .spawn()
        .unwrap();
    let ck = dir.path().join("out/runs/forkgan-night/checkpoints/step-00000050.safetensors");
    let t0 = std::time::Instant::now();
    while !ck.exists() {
        assert!(t0.elapsed().as_secs() < 300, "no checkpoint after 300 s");
        assert!(child.try_wait().unwrap().is_none(), "the pipeline ended before it was killed");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let killed =
        std::process::Command::new("kill").args(["-s", "KILL", "--", &format!("-{}", child.id())]).status();
    assert!(killed.unwrap().success());
    child.wait().unwrap();
    let at = t0.elapsed().as_secs_f64();
    assert!(!dir.path().join("out/results.md").exists(), "killed before the end (at {at:.1} s)");
    let done = std::fs::read_dir(dir.path().join("out/runs/forkgan-night/checkpoints")).unwrap().count();
    assert!(done < 40, "killed inside the translator's training ({done} checkpoints)");
    // Rerun: the translator resumes from its last checkpoint, then every later stage runs.
    let again = md4all::command("md4all")
        .env("OMP_NUM_THREADS", "1")
        .args(["pipeline", &d("p.toml")])
        .output()
        .unwrap();
    assert!(again.status.success(), "{}", stderr(&again));
    let tables = String::from_utf8_lossy(&again.stdout);
    assert!(tables.contains("| baseline |"), "{tables}");
    assert!(dir.path().join("out/runs/forkgan-night/checkpoints/step-00000200.safetensors").exists());
    let steps: Vec<u64> = std::fs::read_to_string(dir.path().join("out/runs/forkgan-night/metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["step"].as_u64().unwrap())
        .collect();
    assert!(steps.windows(2).all(|w| w[0] < w[1]), "no step logged twice across the kill");
    assert_eq!(steps.last(), Some(&200));
    assert!(dir.path().join("out/comparison.png").exists());
}
