//! Supervised AdaBins and supervised md4all-AD end to end on the tiny synthetic world: training
//! with real parameter groups, clipping and exact resume; the mixer's translated inputs keep the
//! easy sample's ground truth; evaluation, predict and export of the AdaBins model.
use md4all_dataset::loader::Loader;
use md4all_dataset::Condition;
use md4all_depth::config::{DepthConfig, Method, NormalizationMode};
use md4all_depth::eval::{evaluate, Predictor, Scoring};
use md4all_depth::model::LoadedDepthNet;
use md4all_depth::train::{loader_config, train, training_manifest, DepthTrainer};
use std::sync::Mutex;
use tch::{Device, Kind, Tensor};

mod common;
use common::{opts, tensors, world};

/// Model construction draws from libtorch's global RNG: tests that build models take turns.
static RNG: Mutex<()> = Mutex::new(());

fn lock() -> std::sync::MutexGuard<'static, ()> {
    RNG.lock().unwrap_or_else(|e| e.into_inner())
}

/// AdaBins (tiny) on day-clear and day-rain rows of `train-all.jsonl`, rain with its own LiDAR.
fn config() -> DepthConfig {
    let mut c = DepthConfig::tiny().with_method(Method::Supervised);
    c.data.train = world().join("train-all.jsonl");
    c.train.conditions = vec![Condition::DayClear, Condition::DayRain];
    c.train.epochs = 50;
    c
}

fn first_batch(cfg: &DepthConfig) -> md4all_dataset::loader::Batch {
    let loader = Loader::new(training_manifest(cfg).unwrap(), loader_config(cfg), cfg.train.seed);
    loader.epoch(0, 0).next().unwrap().unwrap().to_device(tch::Device::Cpu)
}

#[test]
fn adabins_trains_and_resumes_exactly() {
    let _g = lock();
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let ra = train(Some(config()), &opts(&a, false, 4)).unwrap();
    assert_eq!(ra.steps_per_epoch, 6, "6 samples (frames with both neighbours) × 2 conditions, batch 2");
    assert!(ra.first_losses.silog > 0.0 && ra.first_losses.chamfer > 0.0, "{:?}", ra.first_losses);
    assert_eq!(ra.first_losses.photometric, 0.0);
    let expected = ra.first_losses.silog + 0.1 * ra.first_losses.chamfer;
    assert!((ra.first_losses.total - expected).abs() < 1e-4 * expected, "L = SILog + 0.1·chamfer");
    assert_eq!(ra.translated_share, 0.0, "plain AdaBins mixes nothing");
    let saved: DepthConfig =
        toml::from_str(&std::fs::read_to_string(a.join("config.toml")).unwrap()).unwrap();
    assert_eq!(saved.train.normalization, NormalizationMode::Imagenet);
    assert_eq!(
        saved.train.noise.probability, 0.0,
        "no noise for supervised models (docs/design/depth.md §3.5)"
    );
    train(Some(config()), &opts(&b, false, 2)).unwrap();
    let rb = train(None, &opts(&b, true, 4)).unwrap();
    assert_eq!(rb.steps_done, 2);
    let (ta, tb) = (
        tensors(&a.join("checkpoints/step-00000004.safetensors")),
        tensors(&b.join("checkpoints/step-00000004.safetensors")),
    );
    assert_eq!(ta.len(), tb.len());
    assert!(ta.iter().any(|(n, _)| n.starts_with("adaptive_bins_layer.")));
    assert!(ta.iter().any(|(n, _)| n.starts_with("optimizer.encoder.")), "AdamW moments are saved");
    for ((na, x), (nb, y)) in ta.iter().zip(&tb) {
        assert_eq!(na, nb);
        assert!(x.equal(y), "{na} differs after resume");
    }
    // The one-cycle schedule and the β₁ cycle are logged per step.
    let log = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
    let lrs: Vec<f64> = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter_map(|v| v["lr"].as_f64())
        .collect();
    assert!(lrs.len() >= 4 && lrs.windows(2).all(|w| w[1] > w[0]), "warming up: {lrs:?}");
    assert!((lrs[0] - 3.57e-4 / 25.0).abs() < 1e-7, "one-cycle starts at max/25: {}", lrs[0]);
}

#[test]
fn gradients_reach_every_parameter_of_both_groups_and_are_clipped() {
    let _g = lock();
    tch::manual_seed(1);
    let cfg = config();
    let mut trainer = DepthTrainer::new(&cfg, Device::Cpu).unwrap();
    let batch = first_batch(&cfg);
    assert!(batch.depth.is_some(), "the loader brings the sparse ground truth");
    let out = trainer.forward(&batch, false, 0).unwrap();
    trainer.opt.zero_grad();
    out.loss.backward();
    let vars = trainer.vs.variables();
    let trainable: Vec<_> = vars.iter().filter(|(_, t)| t.requires_grad()).collect();
    assert!(trainable.len() > 100);
    for (name, t) in &trainable {
        let g = t.grad();
        assert!(g.defined(), "{name}: no gradient");
        assert!(g.abs().sum(Kind::Float).double_value(&[]) > 0.0, "{name}: zero gradient");
    }
    assert!(trainable.iter().any(|(n, _)| n.starts_with("encoder.")));
    assert!(trainable.iter().any(|(n, _)| n.starts_with("adaptive_bins_layer.patch_transformer.")));
    // Real groups: the encoder at lr × 0.1 (docs/design/depth.md §6.3).
    trainer.opt.set_lr(1e-3);
    let lrs = trainer.opt.lrs();
    assert_eq!(lrs.len(), 2);
    assert_eq!(lrs[0].0, "encoder");
    assert!((lrs[0].1 - 1e-4).abs() < 1e-12 && (lrs[1].1 - 1e-3).abs() < 1e-12, "{lrs:?}");
    // A step clips the global gradient norm to 0.1 before the update.
    assert!(trainer.opt.grad_norm() > 0.1, "the test needs a gradient above the clip");
    trainer.step(&batch, 1e-3, 0).unwrap();
    assert!(trainer.opt.grad_norm() <= 0.1 + 1e-5, "{}", trainer.opt.grad_norm());
}

#[test]
fn supervised_md4all_ad_feeds_translations_with_the_easy_ground_truth() {
    let _g = lock();
    // Day-clear and real night rows; day-clear rows are translated to rain with p = 1, night
    // rows have no translation (their LiDAR is reliable, so they stay as they are).
    let mut cfg = config();
    cfg.train.conditions = vec![Condition::DayClear, Condition::Night];
    cfg.data.translations = vec!["oracle".into()];
    cfg.train.mix_probability = 1.0;
    cfg.train.flip_probability = 0.0;
    cfg.train.jitter = None;
    let mut plain = cfg.clone();
    plain.train.mix_probability = 0.0;
    plain.data.translations.clear();
    let (mixed, easy) = (first_batch(&cfg), first_batch(&plain));
    assert_eq!(mixed.ids, easy.ids);
    let mut translated = 0;
    for (i, t) in mixed.translated.iter().enumerate() {
        let i = i as i64;
        let (dm, de) = (mixed.depth.as_ref().unwrap().get(i), easy.depth.as_ref().unwrap().get(i));
        assert!(dm.equal(&de), "{}: the target is the easy sample's ground truth", mixed.ids[i as usize]);
        if *t == Some(Condition::DayRain) {
            translated += 1;
            assert!(
                !mixed.depth_input.get(i).equal(&easy.depth_input.get(i)),
                "the input is the translation"
            );
        } else {
            assert_eq!(mixed.condition[i as usize], Condition::Night, "only night rows stay untranslated");
        }
    }
    assert!(translated > 0);
    let dir = tempfile::tempdir().unwrap();
    let r = train(Some(cfg), &opts(&dir.path().join("ad"), false, 4)).unwrap();
    assert!(r.translated_share > 0.0 && r.translated_share < 1.0, "{}", r.translated_share);
}

#[test]
fn eval_predict_and_export_work_for_adabins() {
    let ck = {
        let _g = lock();
        let run = tempfile::tempdir().unwrap().keep().join("run");
        train(Some(config()), &opts(&run, false, 2)).unwrap();
        run.join("checkpoints/step-00000002.safetensors")
    };
    let manifest = md4all_dataset::manifest::Manifest::read(&world().join("test.jsonl")).unwrap();
    let n = manifest.samples.len();
    let predictor = Predictor::new(LoadedDepthNet::load(&ck, Device::Cpu).unwrap(), true, Device::Cpu);
    let run = evaluate(&predictor, manifest, "adabins", 4, false, Scoring::default()).unwrap();
    assert_eq!(run.report.images, n);
    for mode in ["raw", "pp", "gt", "pp_gt"] {
        let m = &run.report.results[mode]["80"]["all"].metrics;
        assert!(m.abs_rel.is_finite() && m.abs_rel > 0.0 && m.rmse.is_finite(), "{mode}");
    }
    // Post-processing averages the depths of the image and its mirror (docs/design/depth.md §5.4).
    let x = Tensor::rand([1, 3, 64, 96], (Kind::Float, Device::Cpu));
    let c = [Condition::DayClear];
    let (d, pp) = predictor.disparities(&x, &c, true);
    assert_eq!(d.size(), [1, 1, 32, 48], "AdaBins predicts at H/2");
    let (df, _) = predictor.disparities(&x.flip([3]), &c, false);
    let want = ((d.reciprocal() + df.flip([3]).reciprocal()) * 0.5).reciprocal();
    assert!(pp.unwrap().allclose(&want, 1e-5, 1e-7, false));

    let out = tempfile::tempdir().unwrap();
    let o = md4all_depth::predict::PredictOptions {
        input: world().join("test.jsonl"),
        format: md4all_depth::predict::OutputFormat::Png,
        out: out.path().join("pred"),
        condition: Condition::DayClear,
        post_process: false,
        side_by_side: false,
        batch: 2,
        progress: false,
    };
    let r = md4all_depth::predict::predict(&predictor, &o).unwrap();
    assert_eq!(r.predicted, r.images);
    let m = md4all_dataset::manifest::Manifest::read(&world().join("test.jsonl")).unwrap();
    let (dp, _, _) = md4all_depth::predict::output_paths(&o.out, &m.samples[0].image);
    let (w, h, depth) = md4all_dataset::depth_png::read(&dp).unwrap();
    assert_eq!((w, h), (128, 64), "depth at the input's resolution");
    assert!(depth.iter().all(|v| (1e-3..=80.01).contains(v)));

    // Export: the traced module gives the library's depth, upsampled to the input size.
    let model = LoadedDepthNet::load(&ck, Device::Cpu).unwrap();
    let pt = out.path().join("adabins.pt");
    md4all_depth::export::export(&model, &pt).unwrap();
    let module = tch::CModule::load(&pt).unwrap();
    let x = Tensor::rand([2, 3, 64, 96], (Kind::Float, Device::Cpu));
    let ours = predictor.disparity(&x, &[Condition::DayClear; 2], false).reciprocal();
    let ours = md4all_depth::eval::upsample_depth(&ours, 64, 96);
    let (traced, disp) =
        md4all_depth::export::run(&module, &x, &Tensor::zeros([2], (tch::Kind::Float, tch::Device::Cpu)))
            .unwrap();
    assert_eq!(traced.size(), [2, 1, 64, 96]);
    assert!(disp.allclose(&traced.reciprocal(), 1e-5, 1e-7, false));
    let err = ((&traced - &ours).abs() / &ours).max().double_value(&[]);
    assert!(err < 1e-5, "traced vs library depth, relative {err}: {traced} {ours}");
}

#[test]
fn a_teacher_must_be_self_supervised() {
    let ck = {
        let _g = lock();
        let run = tempfile::tempdir().unwrap().keep().join("run");
        train(Some(config()), &opts(&run, false, 1)).unwrap();
        run.join("checkpoints/step-00000001.safetensors")
    };
    let _g = lock();
    let mut dd = DepthConfig::tiny().with_method(Method::Dd);
    dd.data.train = world().join("train.jsonl");
    dd.data.translations = vec!["oracle".into()];
    dd.data.teacher = Some(ck);
    let e = DepthTrainer::new(&dd, Device::Cpu).err().unwrap().to_string();
    assert!(e.contains("supervised") && e.contains("self-supervised baseline"), "{e}");
}
