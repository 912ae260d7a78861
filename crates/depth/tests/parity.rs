//! The md4all preset against md4all's released code (docs/parity.md): the preset's values, the
//! serde defaults that keep older run configs as they were trained, md4all's per-batch flip of
//! the depth input with its outputs flipped back, and md4all-DD's teacher in train-mode BatchNorm
//! with the student's normalization.
use md4all_dataset::augment::{IntrinsicsScaling, JitterOrder, NoiseKind, PixelArithmetic};
use md4all_dataset::loader::{Batch, Loader};
use md4all_dataset::normalize::DaytimeStats;
use md4all_depth::config::{
    DepthConfig, FlipMode, Method, NormalizationMode, TeacherBatchNorm, TeacherNormalization,
};
use md4all_depth::model::LoadedDepthNet;
use md4all_depth::train::{loader_config, train, training_manifest, DepthTrainer, Networks};
use std::sync::Mutex;
use tch::{Device, Tensor};

mod common;
use common::{assert_close, opts, world};

/// Model construction draws from libtorch's global RNG: tests that build models take turns.
static RNG: Mutex<()> = Mutex::new(());

#[test]
fn the_md4all_preset_is_md4alls_code() {
    let md = DepthConfig::md4all();
    let t = &md.train;
    // config/config.py and data/transforms.py.
    assert_eq!(t.noise.kind, NoiseKind::Gaussian);
    assert_eq!(t.jitter.unwrap().order, JitterOrder::Fixed);
    assert_eq!((t.flip, t.flip_probability), (FlipMode::DepthInput, 0.5));
    assert_eq!(t.daytime_stats, Some(DaytimeStats::nuscenes()));
    assert_eq!(t.intrinsics_scaling, IntrinsicsScaling::Md4all);
    assert_eq!(t.pixel_arithmetic, PixelArithmetic::Pil8);
    assert!(!t.drop_last, "md4all's DataLoader keeps the last batch");
    assert_eq!(
        (t.teacher_bn, t.teacher_normalization),
        (TeacherBatchNorm::Train, TeacherNormalization::Student)
    );
    // The baseline has no noise and dataset statistics; AD and DD add noise at p = 0.5 and daytime.
    let base = md.clone().with_method(Method::Baseline).train;
    assert_eq!((base.noise.probability, base.normalization), (0.0, NormalizationMode::Dataset));
    for m in [Method::Ad, Method::Dd] {
        let c = md.clone().with_method(m).train;
        assert_eq!((c.noise.probability, c.normalization), (0.5, NormalizationMode::Daytime), "{m:?}");
    }
    // The supervised model flips the image and its ground truth together, without noise.
    let sup = md.clone().with_method(Method::Supervised).train;
    assert_eq!((sup.flip, sup.noise.probability), (FlipMode::Sample, 0.0));
    // The CPU presets keep md4all's rules but compute the synthetic world's statistics.
    let demo = DepthConfig::demo().train;
    assert_eq!(demo.daytime_stats, None);
    assert_eq!(
        (demo.flip, demo.pixel_arithmetic, demo.teacher_bn),
        (t.flip, t.pixel_arithmetic, t.teacher_bn)
    );
}

#[test]
fn configs_without_the_parity_fields_keep_their_earlier_behaviour() {
    let mut table = toml::Table::try_from(DepthConfig::md4all().with_method(Method::Dd)).unwrap();
    let train = table.get_mut("train").unwrap().as_table_mut().unwrap();
    for k in
        ["flip", "drop_last", "intrinsics_scaling", "pixel_arithmetic", "teacher_bn", "teacher_normalization"]
    {
        assert!(train.remove(k).is_some(), "{k}");
    }
    train.get_mut("jitter").unwrap().as_table_mut().unwrap().remove("order").unwrap();
    let old: DepthConfig = toml::from_str(&toml::to_string(&table).unwrap()).unwrap();
    let t = &old.train;
    assert_eq!(t.flip, FlipMode::Sample);
    assert!(t.drop_last);
    assert_eq!(t.intrinsics_scaling, IntrinsicsScaling::PixelCentre);
    assert_eq!(t.pixel_arithmetic, PixelArithmetic::Float);
    assert_eq!((t.teacher_bn, t.teacher_normalization), (TeacherBatchNorm::Eval, TeacherNormalization::Own));
    assert_eq!(t.jitter.unwrap().order, JitterOrder::Random);
}

fn tiny(method: Method) -> DepthConfig {
    let mut c = DepthConfig::tiny().with_method(method);
    c.data.train = world().join("train.jsonl");
    c
}

fn first_batch(cfg: &DepthConfig) -> Batch {
    let loader = Loader::new(training_manifest(cfg).unwrap(), loader_config(cfg), cfg.train.seed);
    loader.epoch(0, 0).next().unwrap().unwrap().to_device(tch::Device::Cpu)
}

/// md4all's `depth_estimation`: the depth net sees the flipped input and its outputs are flipped
/// back, while the loader flips nothing (the loss images, pose inputs and intrinsics stay as they are).
#[test]
fn the_flip_mirrors_the_depth_input_and_flips_its_outputs_back() {
    let _g = RNG.lock().unwrap();
    let cfg = tiny(Method::Baseline);
    assert_eq!(loader_config(&cfg).flip_probability, 0.0, "the loader leaves the flip to the trainer");
    let trainer = DepthTrainer::new(&cfg, Device::Cpu).unwrap();
    let batch = first_batch(&cfg);
    assert!(batch.flipped.iter().all(|f| !f));
    let Networks::SelfSupervised { depth, .. } = &trainer.nets else { unreachable!() };
    let flipped = trainer.forward(&batch, true, 0).unwrap();
    let plain = trainer.forward(&batch, false, 0).unwrap();
    // By hand: the net on the mirrored input, each scale's sigmoid mirrored back.
    let sigmas: Vec<Tensor> =
        depth.forward_t(&batch.depth_input.flip([3]), true).iter().map(|s| s.flip([3])).collect();
    let want = depth.scaled_disparities(&sigmas)[0].reciprocal();
    assert_close(&flipped.depth, &want, 1e-6, "flipped-back depth");
    let diff = (&flipped.depth - &plain.depth).abs().max().double_value(&[]);
    assert!(diff > 1e-4, "the net is not mirror-symmetric, so the flip matters ({diff})");
    assert_ne!(flipped.losses.photometric, plain.losses.photometric);
    // One draw per step, fixed by the seed and the step, about half of the steps.
    let draws: Vec<bool> = (0..400).map(|s| trainer.flips(s)).collect();
    assert_eq!(draws, (0..400).map(|s| trainer.flips(s)).collect::<Vec<_>>());
    let share = draws.iter().filter(|f| **f).count() as f64 / 400.0;
    assert!((share - 0.5).abs() < 0.08, "flip share {share}");
    // The per-sample mode flips in the loader and never in the trainer.
    let mut sample = cfg.clone();
    sample.train.flip = FlipMode::Sample;
    assert_eq!(loader_config(&sample).flip_probability, 0.5);
    let t = DepthTrainer::new(&sample, Device::Cpu).unwrap();
    assert!((0..100).all(|s| !t.flips(s)));
}

/// md4all-DD's teacher (`losses/SupervisedLoss.py`): a submodule of the training module, so in
/// train-mode BatchNorm, built from the DD config, so normalized with the student's statistics by
/// the original (day) label.
#[test]
fn the_teacher_runs_in_train_mode_with_the_students_normalization() {
    let _g = RNG.lock().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("base");
    train(Some(tiny(Method::Baseline)), &opts(&base, false, 1)).unwrap();
    let ck = base.join("checkpoints/step-00000001.safetensors");
    let mut dd = tiny(Method::Dd);
    dd.data.translations = vec!["oracle".into()];
    dd.data.teacher = Some(ck.clone());
    let batch = first_batch(&dd);
    let mut seen = Vec::new();
    for (bn, norm) in [
        (TeacherBatchNorm::Train, TeacherNormalization::Student),
        (TeacherBatchNorm::Eval, TeacherNormalization::Own),
        (TeacherBatchNorm::Train, TeacherNormalization::Own),
    ] {
        let mut cfg = dd.clone();
        (cfg.train.teacher_bn, cfg.train.teacher_normalization) = (bn, norm);
        let trainer = DepthTrainer::new(&cfg, Device::Cpu).unwrap();
        let out = trainer.forward(&batch, false, 0).unwrap();
        // A fresh copy: a train-mode forward updates the running statistics it holds.
        let teacher = LoadedDepthNet::load(&ck, Device::Cpu).unwrap();
        let tnet = teacher.net.monodepth().unwrap();
        let normalization = match norm {
            TeacherNormalization::Student => cfg.train.input_normalization(),
            TeacherNormalization::Own => teacher.config.train.input_normalization(),
        };
        let input = normalization.apply_batch(&batch.color[0], &batch.condition);
        let want = tch::no_grad(|| {
            tnet.scaled_disparities(&tnet.forward_t(&input, bn == TeacherBatchNorm::Train))[0].reciprocal()
        });
        let got = out.reference_depth.unwrap();
        assert_close(&got, &want, 1e-5, &format!("teacher depth {bn:?} {norm:?}"));
        seen.push(got);
    }
    let differ = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]) > 1e-4;
    assert!(
        differ(&seen[0], &seen[2]),
        "the student's daytime statistics are not the teacher's dataset ones"
    );
    assert!(differ(&seen[1], &seen[2]), "batch statistics are not the running ones");
}
