//! ForkGAN end to end at tiny sizes: a short training run whose cycle and reconstruction losses
//! fall, resume from the run folder, and `translate` on folders with bad and finished files.
mod common;

use md4all_dataset::Condition;
use md4all_forkgan::model::{ForkGan, Translator};
use md4all_forkgan::train::train;
use md4all_forkgan::translate::{translate, Shard, TranslateOptions, TranslateSize};
use md4all_forkgan::ForkGanConfig;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use tch::Device;

fn world(dir: &Path) {
    common::world(dir, 10, 8);
}

fn metric(run: &Path, key: &str) -> Vec<f64> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()[key].as_f64().unwrap())
        .collect()
}

#[test]
fn a_short_run_learns_and_resumes_from_its_folder() {
    let _g = common::rng_lock();
    let dir = tempfile::tempdir().unwrap();
    world(dir.path());
    let model = ForkGanConfig::tiny().with(|c| {
        c.train.lr = 5e-4;
        c.train.n_epochs = 20;
        c.train.n_epochs_decay = 10;
        c.log.sample_every = 100;
        c.log.checkpoint_every = 150;
    });
    let rc = common::night_run(dir.path(), model);
    let run = dir.path().join("run");
    let opts = |resume: bool, max: u64| common::train_options(&run, resume, None, max);
    let report = train(Some(rc.clone()), &opts(false, 150)).unwrap();
    assert_eq!(report.steps_per_epoch, 8, "max(8 day, 8 night) batches of 1");
    assert_eq!(report.steps_done, 150);
    // A second `train` without --resume refuses the folder.
    let e = train(Some(rc), &opts(false, 10)).unwrap_err().to_string();
    assert!(e.contains("already holds a run"), "{e}");
    // Resume continues from step 150 to 240.
    let report = train(None, &opts(true, 240)).unwrap();
    assert_eq!(report.steps_done, 90);
    assert!(run.join("checkpoints/step-00000240.safetensors").exists());
    assert!(run.join("samples").read_dir().unwrap().count() >= 2);

    let cycle = metric(&run, "loss/cycle");
    let rec = metric(&run, "loss/reconstruction");
    assert_eq!(cycle.len(), 240, "one record per step, none duplicated by the resume");
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (c0, c1) = (mean(&cycle[..20]), mean(&cycle[220..]));
    let (r0, r1) = (mean(&rec[..20]), mean(&rec[220..]));
    // On one libtorch thread (the test lock) the run is the same on every machine: cycle
    // 7.24 → 2.92 (−60 %), reconstruction 5.50 → 2.85 (−48 %) over these 240 steps. (At lr 2e-3
    // the day→night translation died at step 71, and `train` now stops such a run.)
    eprintln!("cycle {c0} → {c1}, reconstruction {r0} → {r1}");
    assert!(c1 < 0.8 * c0, "cycle loss {c0} → {c1}");
    assert!(r1 < 0.8 * r0, "reconstruction loss {r0} → {r1}");
}

#[test]
fn translate_skips_finished_outputs_names_bad_inputs_and_shards() {
    let _g = common::rng_lock();
    let dir = tempfile::tempdir().unwrap();
    world(dir.path());
    // A translator straight from a fresh tiny model: what it outputs does not matter here.
    tch::manual_seed(0);
    let model = ForkGan::new(&ForkGanConfig::tiny(), Device::Cpu);
    let ck = dir.path().join("g.safetensors");
    model.save(&ck, 0, &BTreeMap::from([("domain".to_string(), "night".to_string())])).unwrap();
    let tr = Translator::load(&ck, Device::Cpu).unwrap();
    assert_eq!(tr.domain, Some(Condition::Night));

    let input = dir.path().join("images/train");
    let out = dir.path().join("night");
    let opts = |shard: Shard, skip_bad: bool| TranslateOptions {
        input: input.clone(),
        out: out.clone(),
        condition: Condition::Night,
        batch: 3,
        shard,
        size: TranslateSize::Native,
        resize_back: false,
        crop: None,
        skip_bad,
    };
    // One output finished before, and the temporary file of a killed write.
    let finished = out.join("s000/000004.png");
    std::fs::create_dir_all(finished.parent().unwrap()).unwrap();
    std::fs::write(&finished, b"finished earlier").unwrap();
    std::fs::write(out.join("s000/.000005.png.tmp-999"), b"partial").unwrap();
    // A corrupt input.
    std::fs::write(input.join("s000/000007.png"), b"\x89PNG broken").unwrap();

    let e = translate(&tr, &opts(Shard::ALL, false), &|| {}).unwrap_err().to_string();
    assert!(e.contains("000007.png") && e.contains("cannot read image"), "{e}");
    // The batches before the bad one were written (atomically): the rerun skips them.
    let written = md4all_dataset::folder::images_below(&out).unwrap().len();
    assert!(written > 1, "{written}");
    let r = translate(&tr, &opts(Shard::ALL, true), &|| {}).unwrap();
    assert_eq!((r.inputs, r.skipped_existing, r.skipped_bad), (10, written, 1));
    assert_eq!(r.translated + r.skipped_existing, 9);
    assert_eq!(std::fs::read(&finished).unwrap(), b"finished earlier", "finished outputs are kept");
    let t5 = image::open(out.join("s000/000005.png")).unwrap();
    assert_eq!((t5.width(), t5.height()), (128, 64));
    let records: Vec<md4all_dataset::manifest::Translation> =
        md4all_dataset::manifest::read_jsonl(&out.join("translations.jsonl")).unwrap();
    assert_eq!(records.len(), 9, "every existing output is listed");
    assert!(records.iter().all(|r| r.condition == Condition::Night && out.join(&r.image).exists()));
    // A second run does nothing new.
    let again = translate(&tr, &opts(Shard::ALL, true), &|| {}).unwrap();
    assert_eq!(again.translated, 0);

    // Shards split a fresh output folder without overlap.
    let out2 = dir.path().join("sharded");
    let mut total = 0;
    for i in 0..3 {
        let o = TranslateOptions { out: out2.clone(), ..opts(Shard { index: i, count: 3 }, true) };
        let r = translate(&tr, &o, &|| {}).unwrap();
        total += r.translated + r.skipped_bad;
        assert_eq!(r.skipped_existing, 0, "shard {i} found another shard's output");
    }
    assert_eq!(total, 10);
    // Never inside the input folder.
    let inside = TranslateOptions { out: input.join("sub"), ..opts(Shard::ALL, true) };
    let e = translate(&tr, &inside, &|| {}).unwrap_err().to_string();
    assert!(e.contains("lies inside the input folder"), "{e}");
}

/// Saves `dir/dead.safetensors`: a night translator (seed 0) whose generator variables that
/// `zero` picks (exactly `count` of them) are all zero.
fn dead_checkpoint(
    dir: &Path,
    cfg: &ForkGanConfig,
    count: usize,
    zero: impl Fn(&str, &tch::Tensor) -> bool,
) -> PathBuf {
    tch::manual_seed(0);
    let dead = ForkGan::new(cfg, Device::Cpu);
    let picked: Vec<(String, tch::Tensor)> = md4all_runtime::checkpoint::named_variables(&dead.vs_g)
        .into_iter()
        .filter(|(n, t)| zero(n, t))
        .collect();
    assert_eq!(picked.len(), count, "{:?}", picked.iter().map(|(n, _)| n).collect::<Vec<_>>());
    tch::no_grad(|| picked.iter().for_each(|(_, t)| drop(t.shallow_clone().zero_())));
    let ck = dir.join("dead.safetensors");
    dead.save(&ck, 0, &BTreeMap::from([("domain".to_string(), "night".to_string())])).unwrap();
    ck
}

#[test]
fn a_dead_translator_stops_the_run_and_names_the_last_good_checkpoint() {
    let _g = common::rng_lock();
    let dir = tempfile::tempdir().unwrap();
    world(dir.path());
    // A learning rate too small to move anything, so a constant translator stays constant, as a
    // saturated one does in a real run (its tanh passes no gradient back).
    let cfg = ForkGanConfig::tiny().with(|c| {
        c.log.checkpoint_every = 10;
        c.train.n_epochs = 4;
        c.train.lr = 1e-12;
    });
    // A dead day→night translator: its final 7×7 conv all zero, so the demodulated weight is zero
    // and the translation is tanh(0) = 0 (grey) at every pixel of every input.
    let ck = dead_checkpoint(dir.path(), &cfg, 1, |n, t| {
        n.starts_with("netG_A.model_rec.") && t.size() == [1, 3, cfg.net.ngf, 7, 7]
    });

    let rc = common::night_run(dir.path(), cfg);
    let run = dir.path().join("run");
    let opts = common::train_options(&run, false, Some(ck), 60);
    let e = train(Some(rc), &opts).unwrap_err().to_string();
    assert!(
        e.contains("step 19: the day-clear→night translation has been one constant image since step 0")
            && e.contains("cannot recover"),
        "{e}"
    );
    // The checkpoints saved during the streak are dead ones: none is named as the one before.
    assert!(
        !e.contains("The newest checkpoint from before") && e.contains("Start again with a lower --lr"),
        "{e}"
    );
    assert!(run.join("checkpoints/step-00000010.safetensors").exists());
    // The spread is logged, so a dashboard shows the collapse coming.
    let spread = metric(&run, "train/translation_std");
    assert!(!spread.is_empty() && spread.iter().all(|s| *s < 1e-3), "{spread:?}");
    assert!(metric(&run, "train/translation_std_back").iter().all(|s| *s > 1e-2));
}

#[test]
fn a_dead_reconstruction_is_logged_but_does_not_stop_the_run() {
    let _g = common::rng_lock();
    let dir = tempfile::tempdir().unwrap();
    world(dir.path());
    // As above, a rate too small to move anything: a constant reconstruction stays constant.
    let cfg = ForkGanConfig::tiny().with(|c| {
        c.log.checkpoint_every = 10;
        c.train.n_epochs = 4;
        c.train.lr = 1e-12;
    });
    // A dead day reconstruction decoder: its final 7×7 conv (plain, with bias) all zero, so the
    // reconstruction is tanh(0) = 0 at every pixel. It can recover in a real run (the encoder
    // still learns from the translations), so the run goes on past the translation watch's 20 steps.
    let head = format!("netG_A.model_dec.{}.", cfg.net.decoder_blocks() + 11);
    let ck = dead_checkpoint(dir.path(), &cfg, 2, |n, _| n.starts_with(&head));

    let rc = common::night_run(dir.path(), cfg);
    let run = dir.path().join("run");
    let report = train(Some(rc), &common::train_options(&run, false, Some(ck), 25)).unwrap();
    assert_eq!(report.steps_done, 25);
    let spread = metric(&run, "train/reconstruction_std");
    assert!(spread.len() == 25 && spread.iter().all(|s| *s < 1e-3), "{spread:?}");
    assert!(metric(&run, "train/reconstruction_std_back").iter().all(|s| *s > 1e-2));
}

#[test]
fn a_residual_run_starts_at_the_tone_match_of_its_two_sets_and_resumes_without_redoing_it() {
    let _g = common::rng_lock();
    let dir = tempfile::tempdir().unwrap();
    world(dir.path());
    // A learning rate too small to move the skip, so the checkpoints hold its starting values.
    let cfg = ForkGanConfig::tiny().with(|c| {
        c.net.translation_residual = true;
        c.log.checkpoint_every = 2;
        c.train.lr = 1e-12;
    });
    let rc = common::night_run(dir.path(), cfg);
    let run = dir.path().join("run");
    let opts = |resume: bool, max: u64| common::train_options(&run, resume, None, max);
    train(Some(rc), &opts(false, 2)).unwrap();
    let skip = |step: u64| {
        let ck = md4all_runtime::Checkpoint::load(
            &run.join(format!("checkpoints/step-{step:08}.safetensors")),
            Some("forkgan"),
        )
        .unwrap();
        let v = |n: &str| Vec::<f64>::try_from(ck.tensors[n].flatten(0, -1)).unwrap();
        [
            v("netG_A.model_skip.weight"),
            v("netG_A.model_skip.bias"),
            v("netG_B.model_skip.weight"),
            v("netG_B.model_skip.bias"),
        ]
    };
    let [ga, oa, gb, ob] = skip(2);
    for c in 0..3 {
        // The world's night frames are darker than its day frames: a negative offset.
        assert!(
            oa[c] < -0.2 && (ga[c] - 1.0).abs() > 1e-3,
            "day→night channel {c}: gain {ga:?}, offset {oa:?}"
        );
        // The night→day skip is the inverse map: gain_B = 1 / gain_A, offset_B = −offset_A / gain_A.
        assert!((ga[c] * gb[c] - 1.0).abs() < 1e-5, "{ga:?} {gb:?}");
        assert!((ob[c] + oa[c] / ga[c]).abs() < 1e-5, "{oa:?} {ob:?}");
    }
    // A resumed run keeps its trained skip: it does not match tones again. (The checkpoint's
    // offset is moved to a value the tone match would not give.)
    let path = run.join("checkpoints/step-00000002.safetensors");
    let ck = md4all_runtime::Checkpoint::load(&path, Some("forkgan")).unwrap();
    let moved: Vec<(String, tch::Tensor)> = ck
        .tensors
        .iter()
        .map(|(n, t)| {
            (n.clone(), if n == "netG_A.model_skip.bias" { t.full_like(0.25) } else { t.shallow_clone() })
        })
        .collect();
    md4all_runtime::Checkpoint::save(&path, "forkgan", ck.step, &ck.config, &ck.metadata, &moved).unwrap();
    train(None, &opts(true, 4)).unwrap();
    let [ga4, oa4, gb4, ob4] = skip(4);
    assert!(oa4.iter().all(|o| (o - 0.25).abs() < 1e-6), "{oa4:?}");
    for (a, b) in [(&ga4, &ga), (&gb4, &gb), (&ob4, &ob)] {
        assert!(a.iter().zip(b.iter()).all(|(p, q)| (p - q).abs() < 1e-6), "{a:?} vs {b:?}");
    }
}
