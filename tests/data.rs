//! `md4all-data synth` and `md4all-data check` end to end, through the binary.
use md4all::{run, run_ok};
use std::path::Path;

const MINI: &str = "height = 32\nwidth = 96\nhfov_deg = 64.6\ncamera_height = 1.5\nframe_rate = 10.0\n\
train_sequences = 1\ntrain_frames = 10\ngan_sequences = 1\ngan_frames = 2\nval_sequences = 1\nval_frames = 2\n\
test_sequences = 0\ntest_frames = 0\noracle = true\n";

fn synth(dir: &Path) -> serde_json::Value {
    let cfg = dir.join("mini.toml");
    std::fs::write(&cfg, MINI).unwrap();
    let out = dir.join("world");
    let stdout = run_ok(
        "md4all-data",
        &[
            "synth",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--seed",
            "3",
            "--preview",
        ],
    );
    serde_json::from_str(&stdout).unwrap()
}

#[test]
fn synth_writes_a_world_that_check_accepts_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let summary = synth(dir.path());
    let splits = summary["splits"].as_array().unwrap();
    assert_eq!(splits[0]["split"], "train");
    assert_eq!(splits[0]["rendered"], 10);
    assert!(splits[0]["frames_per_second"].as_f64().unwrap() > 0.0);
    let world = dir.path().join("world");
    for m in ["train.jsonl", "val.jsonl", "gan-night.jsonl", "gan-fog.jsonl"] {
        let out = run_ok("md4all-data", &["check", world.join(m).to_str().unwrap()]);
        assert!(out.contains("0 problems"), "{m}: {out}");
    }
    let sheet = image::open(world.join("contact-sheet.png")).unwrap();
    assert_eq!((sheet.width(), sheet.height()), (2 * 96 + 3 * 4, 5 * 32 + 6 * 4));
    // A second run finds everything done.
    let again = synth(dir.path());
    assert!(again["splits"].as_array().unwrap().iter().all(|s| s["rendered"] == 0));
    // The preset names are checked.
    let bad =
        run("md4all-data", &["synth", "--preset", "huge", "--out", dir.path().join("x").to_str().unwrap()]);
    assert_eq!(bad.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown synthetic preset 'huge'"));
}

#[test]
fn check_reports_each_bad_line_with_its_number() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path());
    let world = dir.path().join("world");
    let manifest = world.join("train.jsonl");
    let text = std::fs::read_to_string(&manifest).unwrap();
    let mut lines: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 8, "frames 1..=8 have both neighbours");
    // Line 1: a missing file (its LiDAR depth map).
    std::fs::remove_file(world.join(lines[0]["depth"].as_str().unwrap())).unwrap();
    // Line 3: an image that does not decode.
    std::fs::write(world.join(lines[2]["image"].as_str().unwrap()), b"\x89PNG\r\n\x1a\n garbage").unwrap();
    // Line 6: a dangling neighbour.
    lines[5]["prev"] = "images/train/s000/999999.png".into();
    let mut out: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
    // Line 8: a line that is not JSON.
    out[7] = "{\"id\": \"broken".into();
    std::fs::write(&manifest, out.join("\n") + "\n").unwrap();

    let res = run("md4all-data", &["check", manifest.to_str().unwrap()]);
    assert_eq!(res.status.code(), Some(1));
    let stdout = String::from_utf8_lossy(&res.stdout);
    let m = manifest.display().to_string();
    let has = |line: usize, parts: &[&str]| {
        stdout.lines().any(|l| l.starts_with(&format!("{m}:{line}: ")) && parts.iter().all(|p| l.contains(p)))
    };
    assert!(has(1, &["depth:", "does not exist"]), "{stdout}");
    assert!(has(3, &["image:", "does not decode"]), "{stdout}");
    assert!(has(6, &["prev:", "999999.png", "does not exist"]), "{stdout}");
    assert!(has(8, &["does not parse"]), "{stdout}");
    // The neighbours of the broken image report it too; lines 5 and 7 are clean.
    assert!(has(2, &["next:", "does not decode"]) && has(4, &["prev:", "does not decode"]), "{stdout}");
    assert!(!stdout.contains(&format!("{m}:5:")) && !stdout.contains(&format!("{m}:7:")), "{stdout}");
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(stderr.starts_with("error: ") && stderr.contains("the first on line 1"), "{stderr}");

    let json = run("md4all-data", &["check", "--json", manifest.to_str().unwrap()]);
    let report: serde_json::Value = serde_json::from_slice(&json.stdout).unwrap();
    assert_eq!(report["samples_ok"], 2);
}

#[test]
fn stats_and_bench_run_and_a_corrupt_image_is_named_or_skipped() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path());
    let world = dir.path().join("world");
    let train = world.join("train.jsonl");
    let oracle = world.join("oracle/translations.jsonl");
    let out = dir.path().join("stats.toml");
    let text = run_ok(
        "md4all-data",
        &[
            "stats",
            train.to_str().unwrap(),
            "--translations",
            oracle.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
    );
    let stats: toml::Value = toml::from_str(&text).unwrap();
    let (day, night) = (stats["day"]["mean"].as_float().unwrap(), stats["night"]["mean"].as_float().unwrap());
    assert!(night < 0.5 * day, "night {night} vs day {day}");
    assert_eq!(stats["night"]["images"].as_integer(), Some(16), "8 samples × (night + night-rain)");
    assert_eq!(std::fs::read_to_string(&out).unwrap(), text);
    // The fog set has no night image to measure: a clear error.
    let res = run("md4all-data", &["stats", world.join("gan-fog.jsonl").to_str().unwrap()]);
    assert_eq!(res.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&res.stderr).contains("no night images"));

    let bench = |extra: &[&str]| {
        let mut args = vec![
            "bench",
            "--manifest",
            train.to_str().unwrap(),
            "--size",
            "16x48",
            "--batch",
            "2",
            "--batches",
            "3",
        ];
        args.extend_from_slice(if extra.is_empty() { &["--mode", "raw"] } else { extra });
        run("md4all-data", &args)
    };
    // Every mode: raw, raw with the block mean, and the set prepared once as PNG and as JPEG.
    let ok =
        bench(&["--mode", "raw", "--mode", "raw-box", "--mode", "prepared-png", "--mode", "prepared-jpeg"]);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let report: serde_json::Value = serde_json::from_slice(&ok.stdout).unwrap();
    let results = report["results"].as_array().unwrap();
    let modes: Vec<&str> = results.iter().map(|r| r["mode"].as_str().unwrap()).collect();
    assert_eq!(modes, ["raw", "raw-box", "prepared-png", "prepared-jpeg"]);
    for r in results {
        assert!(r["samples_per_second"].as_f64().unwrap() > 0.0, "{r}");
        assert_eq!(r["frames_per_sample"], 3);
    }
    assert!(results[2]["prepared_files_written"].as_u64().unwrap() > 0, "{}", results[2]);
    assert!(results[2]["manifest"].as_str().unwrap().contains("world-prepared-16x48-png"), "{}", results[2]);

    // A corrupt JPEG as one keyframe.
    let text = std::fs::read_to_string(&train).unwrap();
    let mut first: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    std::fs::write(world.join("broken.jpg"), b"\xff\xd8\xff\xe0 not really a jpeg").unwrap();
    first["image"] = "broken.jpg".into();
    let rest: Vec<&str> = text.lines().skip(1).collect();
    std::fs::write(&train, format!("{first}\n{}\n", rest.join("\n"))).unwrap();
    let failed = bench(&[]);
    assert_eq!(failed.status.code(), Some(1));
    let err = String::from_utf8_lossy(&failed.stderr);
    assert!(err.contains("broken.jpg") && err.contains("cannot read image"), "{err}");
    let skipped = bench(&["--skip-bad", "--mode", "raw"]);
    assert!(skipped.status.success(), "{}", String::from_utf8_lossy(&skipped.stderr));
    let report: serde_json::Value = serde_json::from_slice(&skipped.stdout).unwrap();
    assert!(report["results"][0]["skipped"].as_u64().unwrap() >= 1, "{report}");
}

#[test]
fn real_dataset_exports_read_back_through_the_binary() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path());
    let world = dir.path().join("world");
    let p = |s: &str| dir.path().join(s).to_str().unwrap().to_string();
    // nuScenes: export the world in the devkit's format, read the val split back.
    run_ok("md4all-data", &["export", "nuscenes", "--world", world.to_str().unwrap(), "--out", &p("nus")]);
    let report = run_ok(
        "md4all-data",
        &["manifest", "nuscenes", "--root", &p("nus"), "--split", "val", "--out", &p("nus-m")],
    );
    assert!(report.contains('{'), "a JSON report: {report}");
    let val = std::fs::read_to_string(dir.path().join("nus-m/val.jsonl")).unwrap();
    assert!(val.lines().count() > 0);
    let out = run_ok("md4all-data", &["check", &p("nus-m/val.jsonl")]);
    assert!(out.contains("0 problems"), "{out}");
    // BDD100K: one manifest per domain.
    run_ok("md4all-data", &["export", "bdd100k", "--world", world.to_str().unwrap(), "--out", &p("bdd")]);
    run_ok("md4all-data", &["manifest", "bdd100k", "--root", &p("bdd"), "--out", &p("bdd-m")]);
    for d in ["day", "night"] {
        assert!(dir.path().join(format!("bdd-m/{d}.jsonl")).exists(), "{d}.jsonl");
    }
    // A missing table is an error naming the file, with a non-zero exit.
    std::fs::remove_file(dir.path().join("nus/v1.0-trainval/sample_data.json")).unwrap();
    let bad = run(
        "md4all-data",
        &["manifest", "nuscenes", "--root", &p("nus"), "--split", "val", "--out", &p("nus-x")],
    );
    assert_eq!(bad.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("sample_data.json"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
}
