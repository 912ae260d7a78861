//! md4all's recipes (`pipelines/nuscenes.toml`, `pipelines/robotcar.toml`) run end to end on the
//! synthetic world exported in nuScenes', BDD100K's and RobotCar's on-disk formats, with
//! `tests/fixtures/recipes/tiny.toml` laid over them (tiny presets, two steps a run): every
//! stage of a real recipe runs, so a change to a stage's command line or to the layout a stage
//! writes (a manifest's name, a run folder) fails here. Also: a rerun skips every finished stage,
//! and a dry run without the datasets names each missing root.
use md4all::command;
use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::OnceLock;

struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
}

/// The tiny world exported in the three formats, and ImageNet-format encoder weights.
fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_path_buf();
        let p = |s: &str| root.join(s).display().to_string();
        let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/recipes");
        for world in ["world-16x9", "world-4x3"] {
            let cfg = fixtures.join(format!("{world}.toml")).display().to_string();
            md4all::run_ok("md4all-data", &["synth", "--config", &cfg, "--out", &p(world)]);
        }
        for (format, world) in
            [("nuscenes", "world-16x9"), ("bdd100k", "world-16x9"), ("robotcar", "world-4x3")]
        {
            md4all::run_ok("md4all-data", &["export", format, "--world", &p(world), "--out", &p(format)]);
        }
        write_resnet18(&root.join("resnet18.safetensors"), 8);
        Fixture { _dir: dir, root }
    })
}

/// A ResNet-18 state dict under torchvision's names (what scripts/convert_torchvision_resnet.py
/// writes), `width` channels in the first stage (64 in torchvision's; 8 in the tiny preset).
fn write_resnet18(path: &Path, width: usize) {
    let mut tensors: Vec<(String, Vec<usize>)> = Vec::new();
    let bn = |t: &mut Vec<(String, Vec<usize>)>, name: &str, c: usize| {
        for p in ["weight", "bias", "running_mean", "running_var"] {
            t.push((format!("{name}.{p}"), vec![c]));
        }
    };
    tensors.push(("conv1.weight".into(), vec![width, 3, 7, 7]));
    bn(&mut tensors, "bn1", width);
    let mut cin = width;
    for layer in 1..=4 {
        let c = width << (layer - 1);
        for block in 0..2 {
            let name = format!("layer{layer}.{block}");
            let first_in = if block == 0 { cin } else { c };
            tensors.push((format!("{name}.conv1.weight"), vec![c, first_in, 3, 3]));
            bn(&mut tensors, &format!("{name}.bn1"), c);
            tensors.push((format!("{name}.conv2.weight"), vec![c, c, 3, 3]));
            bn(&mut tensors, &format!("{name}.bn2"), c);
            if block == 0 && layer > 1 {
                tensors.push((format!("{name}.downsample.0.weight"), vec![c, cin, 1, 1]));
                bn(&mut tensors, &format!("{name}.downsample.1"), c);
            }
        }
        cin = c;
    }
    // Small deterministic weights; BatchNorm as initialised (scale 1, shift 0, mean 0, var 1).
    let data: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .into_iter()
        .map(|(name, shape)| {
            let n: usize = shape.iter().product();
            let value = |i: usize| -> f32 {
                match name.rsplit('.').next() {
                    Some("weight") if shape.len() == 1 => 1.0,
                    Some("running_var") => 1.0,
                    Some("bias" | "running_mean") => 0.0,
                    _ => 0.05 * ((i as f32) * 0.7).sin(),
                }
            };
            let bytes = (0..n).flat_map(|i| value(i).to_le_bytes()).collect();
            (name, shape, bytes)
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = data
        .iter()
        .map(|(n, s, b)| {
            (n.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b).unwrap())
        })
        .collect();
    safetensors::tensor::serialize_to_file(views, None, path).unwrap();
}

fn recipe(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines").join(name).display().to_string()
}

fn tiny() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/recipes/tiny.toml").display().to_string()
}

/// `md4all pipeline RECIPE --with tiny.toml [extra]` with the fixture's datasets.
fn pipeline(recipe_file: &str, out: &Path, extra: &[&str]) -> Output {
    let f = fixture();
    command("md4all")
        .args(["pipeline", &recipe(recipe_file), "--with", &tiny()])
        .args(extra)
        .env("MD4ALL_OUT", out)
        .env("MD4ALL_NUSCENES", f.root.join("nuscenes"))
        .env("MD4ALL_BDD100K", f.root.join("bdd100k"))
        .env("MD4ALL_ROBOTCAR", f.root.join("robotcar"))
        .env("MD4ALL_RESNET18", f.root.join("resnet18.safetensors"))
        .output()
        .unwrap()
}

fn ok(o: Output) -> (String, String) {
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "md4all pipeline failed ({}):\n{err}", o.status);
    eprintln!("{}", err.lines().last().unwrap_or_default());
    (String::from_utf8(o.stdout).unwrap(), err)
}

/// The results hold each run's row per condition in every mode; a rerun finds every manifest
/// done and every run finished.
fn check_results(out: &Path, stdout: &str, conditions: &[&str], cap: &str, manifests: usize) {
    let results = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert_eq!(results.trim(), stdout.trim());
    for mode in ["raw", "pp"] {
        assert!(results.contains(&format!("(mode `{mode}`")), "{mode}:\n{results}");
    }
    assert!(results.contains(&format!("cap {cap} m, lidar ground truth")), "{results}");
    for row in ["| baseline |", "| md4all-AD |", "| md4all-DD |"] {
        let rows = results.lines().filter(|l| l.starts_with(row)).count();
        assert_eq!(rows, 2, "{row} in both tables:\n{results}");
    }
    let header = results.lines().find(|l| l.starts_with("| method |")).unwrap();
    let columns: Vec<&str> = header.split(" | ").filter_map(|c| c.strip_suffix(" absRel")).collect();
    assert_eq!(columns, conditions, "{header}");
    assert!(out.join("comparison.png").is_file());
    let stamps = std::fs::read_dir(out.join("logs")).unwrap();
    let done = stamps.filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "done")).count();
    assert_eq!(done, manifests, "one stamp per manifest stage");
}

#[test]
fn the_nuscenes_recipe_runs_end_to_end_on_the_format_exports() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("nuscenes-run");
    let (stdout, err) = ok(pipeline("nuscenes.toml", &out, &[]));
    check_results(&out, &stdout, &["all", "day-clear", "night", "day-rain", "night-rain"], "80", 5);
    // Day→night pre-trained on BDD100K's day and night, then fine-tuned from that run.
    let pre = out.join("runs/forkgan-night-pretrain");
    let bdd = out.join("manifests/bdd100k");
    let pretrain = format!("--data day={0}/day.jsonl,night={0}/night.jsonl", bdd.display());
    assert!(err.contains(&pretrain), "{err}");
    assert!(err.contains(&format!("--init-from {}", pre.display())), "{err}");
    assert!(pre.join("checkpoints").is_dir() && out.join("translated/day-rain/translations.jsonl").is_file());
    assert!(err.contains("--encoder-weights"), "{err}");
    // A rerun: every manifest done before, every run finished, the same tables.
    let (again, err) = ok(pipeline("nuscenes.toml", &out, &[]));
    assert_eq!(err.matches(": done before (").count(), 5, "{err}");
    assert_eq!(again, stdout);
}

#[test]
fn the_robotcar_recipe_runs_end_to_end_on_the_format_exports() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("robotcar-run");
    let (stdout, err) = ok(pipeline("robotcar.toml", &out, &[]));
    check_results(&out, &stdout, &["all", "day-clear", "night"], "50", 6);
    assert!(err.contains("--daytime-stats robotcar"), "{err}");
    // The test set: md4all's day and night test splits of the export (1/4 of each traversal's
    // 22 keyframes), merged.
    let test = std::fs::read_to_string(out.join("manifests/test.jsonl")).unwrap();
    let (day, night) = (
        test.matches("\"condition\":\"day-clear\"").count(),
        test.matches("\"condition\":\"night\"").count(),
    );
    assert_eq!((day, night), (5, 5), "{test}");
}

#[test]
fn a_dry_run_without_the_datasets_names_each_missing_root() {
    let o = command("md4all")
        .args(["pipeline", &recipe("robotcar.toml"), "--dry-run"])
        .env("MD4ALL_ROBOTCAR", "/nonexistent/robotcar")
        .env("MD4ALL_RESNET18", "/nonexistent/resnet18.safetensors")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("[paths] resnet18: /nonexistent/resnet18.safetensors does not exist")
            && err.contains("[paths] robotcar: /nonexistent/robotcar does not exist"),
        "{err}"
    );
    assert!(o.stdout.is_empty(), "nothing is planned");
    // An unset variable is named too.
    let o = command("md4all")
        .args(["pipeline", &recipe("nuscenes.toml"), "--dry-run"])
        .env_remove("MD4ALL_NUSCENES")
        .env_remove("MD4ALL_BDD100K")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    for v in [
        "nuscenes: '${MD4ALL_NUSCENES}': `MD4ALL_NUSCENES`",
        "bdd100k: '${MD4ALL_BDD100K}': `MD4ALL_BDD100K`",
    ] {
        assert!(err.contains(&format!("[paths] {v} is not set")), "{err}");
    }
    // With the datasets there, the dry run prints every stage and runs none.
    let dir = tempfile::tempdir().unwrap();
    let (plan, _) = ok(pipeline("nuscenes.toml", &dir.path().join("dry"), &["--dry-run"]));
    assert_eq!(plan.lines().filter(|l| l.starts_with("md4all-data manifest")).count(), 5, "{plan}");
    assert!(plan.contains("forkgan train") && plan.contains("md4all-depth eval"), "{plan}");
    assert!(!dir.path().join("dry").exists(), "a dry run writes nothing");
}
