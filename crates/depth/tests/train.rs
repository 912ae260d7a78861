//! The depth trainer, evaluation, prediction, export and weights loading end to end on a tiny
//! synthetic world.
use md4all_depth::config::{DepthConfig, Method};
use md4all_depth::eval::{evaluate, write_report, Predictor, Scoring};
use md4all_depth::model::LoadedDepthNet;
use md4all_depth::predict::{output_paths, predict, PredictOptions};
use md4all_depth::train::train;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use tch::{Device, Kind, Tensor};

mod common;
use common::{opts, tensors, world};

/// Model construction draws from libtorch's global RNG: tests that build models take turns.
static RNG: Mutex<()> = Mutex::new(());

fn config(method: Method) -> DepthConfig {
    let mut c = DepthConfig::tiny().with_method(method);
    c.data.train = world().join("train.jsonl");
    c.train.epochs = 50;
    c
}

#[test]
fn baseline_trains_and_resumes_exactly() {
    let _g = RNG.lock().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let ra = train(Some(config(Method::Baseline)), &opts(&a, false, 4)).unwrap();
    assert_eq!(ra.steps_per_epoch, 3, "6 samples with both neighbours, batch 2");
    assert_eq!(ra.translated_share, 0.0, "the baseline never sees translations");
    assert!(ra.first_losses.photometric > 0.0 && ra.first_losses.velocity > 0.0);
    train(Some(config(Method::Baseline)), &opts(&b, false, 2)).unwrap();
    let e = train(Some(config(Method::Baseline)), &opts(&b, false, 2)).unwrap_err().to_string();
    assert!(e.contains("already holds a run"), "{e}");
    let rb = train(None, &opts(&b, true, 4)).unwrap();
    assert_eq!(rb.steps_done, 2);
    let (ta, tb) = (
        tensors(&a.join("checkpoints/step-00000004.safetensors")),
        tensors(&b.join("checkpoints/step-00000004.safetensors")),
    );
    assert_eq!(ta.len(), tb.len());
    assert!(ta.iter().any(|(n, _)| n.starts_with("optimizer.")), "optimizer moments are saved");
    for ((na, x), (nb, y)) in ta.iter().zip(&tb) {
        assert_eq!(na, nb);
        assert!(x.equal(y), "{na} differs after stop + resume");
    }
    let bytes = |r: &std::path::Path| std::fs::read(r.join("checkpoints/step-00000004.safetensors")).unwrap();
    assert!(bytes(&a) == bytes(&b), "the resumed run's checkpoint is the same file, byte for byte");
    let metrics = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), 4, "one line per step (log_every 1)");
    assert!(metrics.contains("loss/velocity") && metrics.contains("train/automask_share"));
    assert!(std::fs::read_dir(a.join("samples")).unwrap().count() >= 1, "depth grids written");
}

#[test]
fn ad_mixes_translations_and_dd_learns_from_a_frozen_teacher() {
    let _g = RNG.lock().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("base");
    train(Some(config(Method::Baseline)), &opts(&base, false, 2)).unwrap();
    // AD without translations is refused with a hint.
    let e = train(Some(config(Method::Ad)), &opts(&dir.path().join("x"), false, 1)).unwrap_err().to_string();
    assert!(e.contains("--translations"), "{e}");
    let mut ad = config(Method::Ad);
    ad.data.translations = vec!["oracle".into()];
    ad.train.mix_probability = 1.0;
    let r = train(Some(ad), &opts(&dir.path().join("ad"), false, 3)).unwrap();
    assert_eq!(r.translated_share, 1.0, "x = 1 translates every depth input");
    let saved: DepthConfig =
        toml::from_str(&std::fs::read_to_string(dir.path().join("ad/config.toml")).unwrap()).unwrap();
    let stats = saved.train.daytime_stats.expect("daytime statistics stored with the run");
    assert!(stats.night.mean < stats.day.mean, "night translations are darker: {stats:?}");

    let teacher_ck = base.join("checkpoints/step-00000002.safetensors");
    let mut dd = config(Method::Dd);
    dd.data.translations = vec!["oracle".into()];
    dd.data.teacher = Some(teacher_ck.clone());
    let run = dir.path().join("dd");
    let r = train(Some(dd), &opts(&run, false, 3)).unwrap();
    assert!(r.first_losses.distillation > 0.0);
    assert_eq!(r.first_losses.photometric, 0.0, "DD has no other loss");
    assert_eq!(r.first_losses.total, r.first_losses.distillation);
    let student = tensors(&run.join("checkpoints/step-00000003.safetensors"));
    assert!(student.iter().all(|(n, _)| !n.starts_with("pose_model")), "DD trains no pose net");
    // The teacher's file is untouched and, loaded in eval mode, unchanged by the student's steps.
    let teacher = LoadedDepthNet::load(&teacher_ck, Device::Cpu).unwrap();
    let t0 = tensors(&teacher_ck);
    for (n, t) in &t0 {
        if let Some(v) = teacher.vs.variables().get(n) {
            assert!(v.equal(t), "{n}");
        }
    }
    let changed = student.iter().filter(|(n, t)| t0.iter().any(|(m, u)| m == n && !u.equal(t))).count();
    assert!(changed > 0, "the student moved away from its own init");
}

#[test]
fn dd_without_a_teacher_is_refused() {
    let _g = RNG.lock().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut dd = config(Method::Dd);
    dd.data.translations = vec!["oracle".into()];
    let e = train(Some(dd), &opts(&dir.path().join("dd"), false, 1)).unwrap_err().to_string();
    assert!(e.contains("--teacher"), "{e}");
}

fn trained(dir: &Path) -> PathBuf {
    let run = dir.join("run");
    train(Some(config(Method::Baseline)), &opts(&run, false, 2)).unwrap();
    run.join("checkpoints/step-00000002.safetensors")
}

#[test]
fn eval_reports_every_condition_mode_and_cap() {
    let ck = {
        let _g = RNG.lock().unwrap();
        trained(&tempfile::tempdir().unwrap().keep())
    };
    let manifest = md4all_dataset::manifest::Manifest::read(&world().join("test.jsonl")).unwrap();
    let n = manifest.samples.len();
    let predictor = Predictor::new(LoadedDepthNet::load(&ck, Device::Cpu).unwrap(), true, Device::Cpu);
    let run = evaluate(&predictor, manifest, "tiny", 4, false, Scoring::default()).unwrap();
    assert_eq!(run.report.images, n, "every test sample has LiDAR ground truth");
    for mode in ["raw", "pp", "gt", "pp_gt"] {
        for cap in ["40", "50", "60", "80"] {
            let buckets = &run.report.results[mode][cap];
            for b in ["all", "day-clear", "night", "day-rain", "night-rain", "fog", "snow"] {
                let s = &buckets[b];
                assert!(s.metrics.abs_rel.is_finite() && s.metrics.abs_rel > 0.0, "{mode}/{cap}/{b}");
                assert_eq!(
                    s.median_ratio_mean.is_some(),
                    mode.ends_with("gt"),
                    "ratios only when median-scaled"
                );
            }
            assert_eq!(
                buckets["night"].images,
                buckets["night-rain"].images * 2,
                "night includes night-rain"
            );
        }
    }
    let out = tempfile::tempdir().unwrap();
    write_report(&run, &out.path().join("test"), "80").unwrap();
    let md = std::fs::read_to_string(out.path().join("test.md")).unwrap();
    assert!(md.contains("| night-rain |") && md.contains("mode `pp_gt`"), "{md}");
    assert!(out.path().join("test.json").exists());
}

#[test]
fn predict_writes_depth_pngs_resumes_and_export_reproduces_the_model() {
    let ck = {
        let _g = RNG.lock().unwrap();
        trained(&tempfile::tempdir().unwrap().keep())
    };
    let model = LoadedDepthNet::load(&ck, Device::Cpu).unwrap();
    let predictor = Predictor::new(model, true, Device::Cpu);
    let out = tempfile::tempdir().unwrap();
    let o = PredictOptions {
        input: world().join("test.jsonl"),
        format: md4all_depth::predict::OutputFormat::Png,
        out: out.path().join("pred"),
        condition: md4all_dataset::Condition::DayClear,
        post_process: true,
        side_by_side: true,
        batch: 3,
        progress: false,
    };
    let r = predict(&predictor, &o).unwrap();
    assert_eq!(r.predicted, r.images);
    let m = md4all_dataset::manifest::Manifest::read(&world().join("test.jsonl")).unwrap();
    let (d, c, s) = output_paths(&o.out, &m.samples[0].image);
    let (w, h, depth) = md4all_dataset::depth_png::read(&d).unwrap();
    assert_eq!((w, h), (128, 64), "depth at the input's resolution");
    assert!(depth.iter().all(|v| (0.1..=80.1).contains(v)), "metres within the model's range");
    let colour = image::open(&c).unwrap();
    assert!(colour.width() > 128, "the colour bar is appended");
    assert!(image::open(&s).unwrap().width() > 2 * 128);
    let again = predict(&predictor, &o).unwrap();
    assert_eq!((again.predicted, again.skipped_existing), (0, r.images), "finished images are skipped");
    // Refuses to write inside the input folder.
    let inside = PredictOptions { input: world().to_path_buf(), out: world().join("pred"), ..o };
    assert!(predict(&predictor, &inside).unwrap_err().to_string().contains("inside the input folder"));

    // Export: the traced module gives the library's depth and disparity, at the training size and
    // at another, by day and by night.
    let model = LoadedDepthNet::load(&ck, Device::Cpu).unwrap();
    let pt = out.path().join("depth.pt");
    md4all_depth::export::export(&model, &pt).unwrap();
    let module = tch::CModule::load(&pt).unwrap();
    for (h, w) in [(64, 96), (128, 160)] {
        let x = Tensor::rand([2, 3, h, w], (Kind::Float, Device::Cpu));
        for (night, cond) in
            [(0.0, md4all_dataset::Condition::DayClear), (1.0, md4all_dataset::Condition::Night)]
        {
            let ours = predictor.disparity(&x, &[cond; 2], false);
            let (depth, disp) =
                md4all_depth::export::run(&module, &x, &Tensor::full([2], night, (Kind::Float, Device::Cpu)))
                    .unwrap();
            let err = ((&depth - ours.reciprocal()).abs() / ours.reciprocal()).max().double_value(&[]);
            assert!(err < 1e-5, "{h}x{w} {cond:?}: traced vs library depth, relative {err}");
            let err = ((&disp - &ours).abs() / &ours).max().double_value(&[]);
            assert!(err < 1e-5, "{h}x{w} {cond:?}: traced vs library disparity, relative {err}");
        }
    }
}

#[test]
fn torchvision_weights_load_into_both_encoders_and_the_pose_conv1_is_halved() {
    let _g = RNG.lock().unwrap();
    // A torchvision-named ResNet state dict of the tiny width, with fc and num_batches_tracked.
    let cfg = config(Method::Baseline);
    let src = tch::nn::VarStore::new(Device::Cpu);
    let _net = md4all_depth::resnet::ResNet::new(&src.root(), cfg.model.encoder, 3).unwrap();
    let mut named: Vec<(String, Tensor)> = md4all_runtime::checkpoint::named_variables(&src);
    named.push(("fc.weight".into(), Tensor::zeros([10, 64], (Kind::Float, Device::Cpu))));
    named.push(("bn1.num_batches_tracked".into(), Tensor::from(7i64)));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("resnet.safetensors");
    let views: Vec<(String, Tensor)> = named.iter().map(|(n, t)| (n.clone(), t.shallow_clone())).collect();
    Tensor::write_safetensors(&views, &path).unwrap();
    let mut with = cfg.clone();
    with.data.encoder_weights = Some(path.clone());
    let trainer = md4all_depth::train::DepthTrainer::new(&with, Device::Cpu).unwrap();
    let vars = trainer.vs.variables();
    let src_vars = src.variables();
    let conv = &src_vars["conv1.weight"];
    assert!(vars["depth_model.encoder.encoder.conv1.weight"].equal(conv));
    assert!(vars["depth_model.encoder.encoder.layer4.1.bn2.running_var"]
        .equal(&src_vars["layer4.1.bn2.running_var"]));
    let pose = &vars["pose_model.encoder.encoder.conv1.weight"];
    assert_eq!(pose.size()[1], 6);
    assert!(pose.narrow(1, 0, 3).allclose(&(conv / 2.0), 1e-7, 1e-7, false));
    assert!(pose.narrow(1, 3, 3).allclose(&(conv / 2.0), 1e-7, 1e-7, false));
    // Another width is refused naming the tensor.
    let mut wide = cfg;
    wide.model.encoder.width = 16;
    wide.data.encoder_weights = Some(path);
    let e = md4all_depth::train::DepthTrainer::new(&wide, Device::Cpu).err().unwrap().to_string();
    assert!(e.contains("resnet.safetensors") && e.contains("has shape [8]") && e.contains("width"), "{e}");
}

#[test]
fn a_non_finite_loss_stops_the_run_naming_the_step_and_keeps_the_last_checkpoint() {
    let _g = RNG.lock().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("nan");
    // Adam's first update moves every weight by about lr: 1e38 overflows the next forward pass
    // (f32 convolutions of ±1e38 weights give inf, batch norm of inf gives NaN).
    let mut cfg = config(Method::Baseline);
    cfg.train.lr = 1e38;
    cfg.train.checkpoint_every = 1;
    let e = train(Some(cfg), &opts(&run, false, 3)).unwrap_err().to_string();
    assert!(e.contains("step 1:") && e.contains("not finite"), "{e}");
    assert!(run.join("checkpoints/step-00000001.safetensors").exists(), "the step before is kept");
    assert!(!run.join("checkpoints/step-00000002.safetensors").exists());
}

#[test]
fn export_of_a_daytime_normalized_model_reproduces_it() {
    // md4all-AD normalizes by day/night statistics; the traced module must record them as
    // operations (a tensor built from a slice became a NaN constant in the trace once).
    let ck = {
        let _g = RNG.lock().unwrap();
        let dir = tempfile::tempdir().unwrap().keep();
        let mut ad = config(Method::Ad);
        ad.data.translations = vec!["oracle".into()];
        train(Some(ad), &opts(&dir.join("ad"), false, 1)).unwrap();
        dir.join("ad/checkpoints/step-00000001.safetensors")
    };
    let model = LoadedDepthNet::load(&ck, Device::Cpu).unwrap();
    let module = md4all_depth::export::trace(&model).unwrap();
    let predictor = Predictor::new(model, true, Device::Cpu);
    let x = Tensor::rand([2, 3, 64, 96], (Kind::Float, Device::Cpu));
    use md4all_dataset::Condition::{DayClear, Night};
    // Per image: the first by day, the second by night.
    let ours = Tensor::cat(
        &[
            predictor.disparity(&x.narrow(0, 0, 1), &[DayClear], false),
            predictor.disparity(&x.narrow(0, 1, 1), &[Night], false),
        ],
        0,
    )
    .reciprocal();
    let night = Tensor::from_slice(&[0.0f32, 1.0]);
    let (traced, _) = md4all_depth::export::run(&module, &x, &night).unwrap();
    let err = ((&traced - &ours).abs() / &ours).max().double_value(&[]);
    assert!(err < 1e-5, "traced vs library depth, relative {err}");
    let day_only =
        md4all_depth::export::run(&module, &x, &Tensor::zeros([2], (Kind::Float, Device::Cpu))).unwrap().0;
    assert!(
        !day_only.get(1).allclose(&traced.get(1), 1e-4, 1e-6, false),
        "the night statistics change the input"
    );
}

#[test]
fn an_identity_pose_init_starts_every_pair_at_the_identity_and_still_learns() {
    let _g = RNG.lock().unwrap();
    let mut cfg = config(Method::Baseline);
    cfg.model.pose_init = md4all_depth::config::PoseInit::Identity;
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let pose = md4all_depth::model::PoseNet::new(&vs.root(), &cfg.model).unwrap();
    let a = Tensor::randn([2, 3, 64, 64], (Kind::Float, Device::Cpu));
    let b = Tensor::rand_like(&a);
    let eye = Tensor::eye(4, (Kind::Float, Device::Cpu)).expand([2, 4, 4], false);
    for order_key_first in [true, false] {
        cfg.model.pose_key_first = order_key_first;
        for previous in [true, false] {
            let (m, t) = pose.transform(&a, &b, previous, &cfg.model, true);
            assert!(m.equal(&eye), "key-first {order_key_first}, previous {previous}: {m}");
            assert_eq!(t.abs().max().double_value(&[]), 0.0);
        }
    }
    // The zeroed layer still gets gradients: the first step sees no translation, the second does.
    let dir = tempfile::tempdir().unwrap();
    let r = train(Some(cfg), &opts(&dir.path().join("id"), false, 2)).unwrap();
    assert_eq!(r.first_losses.translation_norm, 0.0);
    assert!(r.last_losses.translation_norm > 0.0, "{:?}", r.last_losses);
}

#[test]
fn the_velocity_warm_up_scales_the_velocity_term_in_the_loss() {
    let _g = RNG.lock().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(Method::Baseline);
    cfg.loss.velocity_weight = 0.1;
    cfg.loss.velocity_warmup = 4;
    let (w_ph, w_s) = (cfg.loss.photometric_weight, cfg.loss.smoothness_weight);
    let r = train(Some(cfg), &opts(&dir.path().join("warm"), false, 2)).unwrap();
    // Step 1 of a 4-step warm-up trains with w_v = 0.1 · 1/4; step 2 with 0.1 · 2/4.
    for (l, w_v) in [(&r.first_losses, 0.025), (&r.last_losses, 0.05)] {
        let total = w_ph * l.photometric + w_s * l.smoothness + w_v * l.velocity;
        assert!((l.total - total).abs() < 1e-6 * total.abs(), "w_v {w_v}: {} against {total}", l.total);
    }
}
