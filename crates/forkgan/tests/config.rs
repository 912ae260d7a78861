//! The config's two TOML forms (docs/design/forkgan.md §5.2). `fixtures/flat-*.toml` are
//! `forkgan config` outputs in the flat form, every field at the top level, as older run folders
//! and checkpoints hold it: `flat-<preset>.toml` of each of the five presets,
//! `flat-demo+<file>.toml` of `--preset demo --config <file>`
//! (pipelines/demo-forkgan.toml, benches/forkgan-128x384-crop.toml), and `flat-run-config.toml` a
//! run folder's `config.toml` (`forkgan train --preset tiny --seed 1` on the synthetic world).
mod common;

use md4all_dataset::Condition;
use md4all_forkgan::train::{train, RunConfig};
use md4all_forkgan::ForkGanConfig;
use md4all_runtime::checkpoint::read_safetensors;
use std::collections::HashMap;
use std::path::Path;

const FLAT_PRESETS: [(&str, &str); 5] = [
    ("md4all", include_str!("fixtures/flat-md4all.toml")),
    ("demo", include_str!("fixtures/flat-demo.toml")),
    ("tiny", include_str!("fixtures/flat-tiny.toml")),
    ("official", include_str!("fixtures/flat-official.toml")),
    ("official-tiny", include_str!("fixtures/flat-official-tiny.toml")),
];

/// The part tables of the nested form.
const PARTS: [&str; 5] = ["net", "loss", "train", "image", "log"];

/// A ForkGanConfig table in the flat form: every part's fields moved to the top level.
fn flatten(nested: toml::Table) -> toml::Table {
    let mut flat = toml::Table::new();
    for (k, v) in nested {
        match v {
            toml::Value::Table(part) if PARTS.contains(&k.as_str()) => flat.extend(part),
            v => {
                flat.insert(k, v);
            }
        }
    }
    flat
}

fn parse(text: &str) -> Result<ForkGanConfig, String> {
    toml::from_str(text).map_err(|e| e.to_string())
}

#[test]
fn flat_configs_read_back_as_their_preset() {
    for (name, text) in FLAT_PRESETS {
        let preset = ForkGanConfig::preset(name).unwrap();
        assert_eq!(parse(text).unwrap(), preset, "{name}");
        // Written again, it is nested, and reads back the same.
        let nested = toml::to_string(&preset).unwrap();
        let table: toml::Table = toml::from_str(&nested).unwrap();
        assert!(!table.contains_key("ngf") && table["net"].get("ngf").is_some(), "{nested}");
        assert_eq!(parse(&nested).unwrap(), preset, "{name}");
        // The flat form has exactly the nested form's fields.
        let flat: toml::Table = toml::from_str(text).unwrap();
        assert_eq!(flatten(table), flat, "{name}");
    }
}

#[test]
fn a_flat_run_config_reads_back_and_is_written_nested() {
    let text = include_str!("fixtures/flat-run-config.toml");
    let rc: RunConfig = toml::from_str(text).unwrap();
    assert_eq!(rc.model, ForkGanConfig::tiny().with(|c| c.seed = 1));
    assert_eq!(rc.data.domain, Condition::Night);
    assert_eq!(rc.data.day, Path::new("data/synth-tiny/train.jsonl"));
    let nested = toml::to_string(&rc).unwrap();
    for table in
        ["[model]", "[model.net]", "[model.loss]", "[model.train]", "[model.image]", "[model.log]", "[data]"]
    {
        assert!(nested.lines().any(|l| l == table), "{table} in {nested}");
    }
    assert_eq!(toml::from_str::<RunConfig>(&nested).unwrap(), rc);
}

#[test]
fn a_nested_config_round_trips() {
    let cfg = ForkGanConfig::official_tiny().with(|c| {
        c.seed = 7;
        c.net.translation_residual = true;
        c.loss.lambda_change = 0.25;
        c.train.amp = true;
        c.image.crop.bottom = 0.2;
        c.log.sample_every = 3;
    });
    let text = toml::to_string(&cfg).unwrap();
    assert_eq!(parse(&text).unwrap(), cfg);
    assert!(text.lines().any(|l| l == "[image.crop]"), "{text}");
    // A mix of both forms reads too: one part's fields flat, the others nested.
    let mut table: toml::Table = toml::from_str(&text).unwrap();
    let loss = table.remove("loss").unwrap();
    table.extend(loss.as_table().unwrap().clone());
    assert_eq!(parse(&toml::to_string(&table).unwrap()).unwrap(), cfg);
}

#[test]
fn unknown_and_misplaced_fields_are_refused_by_name() {
    let flat = FLAT_PRESETS[2].1;
    let e = parse(&format!("lr_decay = 0.5\n{flat}")).unwrap_err();
    assert!(e.contains("unknown field `lr_decay`"), "{e}");
    let nested = toml::to_string(&ForkGanConfig::tiny()).unwrap();
    let e = parse(&nested.replace("[net]\n", "[net]\nwidht = 3\n")).unwrap_err();
    assert!(e.contains("unknown field `widht`"), "{e}");
    let e = parse(&nested.replace("[net]\n", "[net]\nlr = 3.0\n")).unwrap_err();
    assert!(e.contains("field `lr` belongs in [train], not [net]"), "{e}");
    let e = parse(&format!("ngf = 8\n{nested}")).unwrap_err();
    assert!(e.contains("field `ngf` is given twice"), "{e}");
    let e = parse(&flat.replace("ngf = 4\n", "")).unwrap_err();
    assert!(e.contains("missing field `ngf`"), "{e}");
    // In a run's config.toml too.
    let run = include_str!("fixtures/flat-run-config.toml");
    let e = toml::from_str::<RunConfig>(&run.replace("[model]\n", "[model]\nbogus = 1\n"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("unknown field `bogus`"), "{e}");
}

#[test]
fn flat_and_nested_override_files_apply() {
    let overrides = |text: &str| toml::from_str::<toml::Table>(text).unwrap();
    let want = parse(include_str!("fixtures/flat-demo+demo-forkgan.toml")).unwrap();
    let flat = overrides(include_str!("../../../pipelines/demo-forkgan.toml"));
    assert_eq!(ForkGanConfig::demo().with_overrides(flat).unwrap(), want);
    let nested = overrides("[net]\ntranslation_residual = true\n[loss]\nlambda_identity = 0.0\n");
    assert_eq!(ForkGanConfig::demo().with_overrides(nested).unwrap(), want);
    let want = parse(include_str!("fixtures/flat-demo+forkgan-128x384-crop.toml")).unwrap();
    let flat = overrides(include_str!("../../../benches/forkgan-128x384-crop.toml"));
    assert_eq!(ForkGanConfig::demo().with_overrides(flat).unwrap(), want);
    // A part's table sets only the fields it names; a crop is set whole.
    let got = ForkGanConfig::md4all()
        .with_overrides(overrides("seed = 3\n[train]\nlr = 2e-4\n[image.crop]\nbottom = 0.2\n"))
        .unwrap();
    let want = ForkGanConfig::md4all().with(|c| {
        c.seed = 3;
        c.train.lr = 2e-4;
        c.image.crop.bottom = 0.2;
    });
    assert_eq!(got, want);
    let e = ForkGanConfig::md4all().with_overrides(overrides("lamda_cycle = 1.0")).unwrap_err().to_string();
    assert!(e.contains("unknown field `lamda_cycle`"), "{e}");
}

#[test]
fn forkgan_config_applies_a_flat_file_and_prints_the_nested_form() {
    let dir = tempfile::tempdir().unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let run = |file: &Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_forkgan"))
            .args(["config", "--preset", "demo", "--config"])
            .arg(file)
            .output()
            .unwrap()
    };
    let out = run(&root.join("pipelines/demo-forkgan.toml"));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("\n[net]\n"), "{text}");
    assert_eq!(parse(&text).unwrap(), parse(include_str!("fixtures/flat-demo+demo-forkgan.toml")).unwrap());
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "lambda_cycle = 1.0\nlamda_rec = 2.0\n").unwrap();
    let out = run(&bad);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("unknown field `lamda_rec`"), "{err}");
}

/// Rewrites a run folder's `config.toml` and its checkpoints' config in the flat form.
fn flatten_run(run: &Path) {
    let text = std::fs::read_to_string(run.join("config.toml")).unwrap();
    let mut table: toml::Table = toml::from_str(&text).unwrap();
    let model = flatten(table.remove("model").unwrap().as_table().unwrap().clone());
    let data = table.remove("data").unwrap();
    let flat =
        toml::to_string(&toml::Table::from_iter([("model".into(), model.into()), ("data".into(), data)]))
            .unwrap();
    assert!(flat.contains("\nngf = 4\n"), "{flat}");
    std::fs::write(run.join("config.toml"), flat).unwrap();
    for entry in std::fs::read_dir(run.join("checkpoints")).unwrap() {
        let path = entry.unwrap().path();
        let (metadata, tensors) = read_safetensors(&path).unwrap();
        let mut metadata: HashMap<String, String> = metadata.into_iter().collect();
        let cfg = flatten(toml::from_str(&metadata["config"]).unwrap());
        metadata.insert("config".into(), toml::to_string(&cfg).unwrap());
        let tensors: Vec<_> = tensors.into_iter().collect();
        md4all_runtime::checkpoint::write_safetensors(&path, metadata, &tensors).unwrap();
    }
}

#[test]
fn a_run_written_in_the_flat_form_resumes() {
    let _g = common::rng_lock();
    let dir = tempfile::tempdir().unwrap();
    common::world(dir.path(), 3, 3);
    let rc = common::night_run(dir.path(), ForkGanConfig::tiny().with(|c| c.log.checkpoint_every = 2));
    let run = dir.path().join("run");
    train(Some(rc), &common::train_options(&run, false, None, 2)).unwrap();
    flatten_run(&run);
    let report = train(None, &common::train_options(&run, true, None, 3)).unwrap();
    assert_eq!(report.steps_done, 1);
    // A flat checkpoint whose config differs from the run's is still refused.
    let copy = dir.path().join("other");
    std::fs::create_dir_all(copy.join("checkpoints")).unwrap();
    let text = std::fs::read_to_string(run.join("config.toml")).unwrap();
    std::fs::write(copy.join("config.toml"), text.replace("\nlr = 0.0001\n", "\nlr = 0.0002\n")).unwrap();
    std::fs::copy(
        run.join("checkpoints/step-00000002.safetensors"),
        copy.join("checkpoints/step-00000002.safetensors"),
    )
    .unwrap();
    let e = train(None, &common::train_options(&copy, true, None, 3)).unwrap_err().to_string();
    assert!(e.contains("the checkpoint's config differs"), "{e}");
}
