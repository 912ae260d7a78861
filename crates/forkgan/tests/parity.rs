//! The md4all preset against the PyTorch port md4all trained its translators with
//! (github.com/seawee1/ForkGAN-pytorch; docs/parity.md): where the latent noise goes, the
//! schedule's epoch offset, the serde defaults that keep older checkpoints as they were trained,
//! and translation at the network size with the RobotCar crop.
mod common;

use common::rng_lock;
use md4all_dataset::augment::Crop;
use md4all_dataset::Condition;
use md4all_forkgan::config::{AmpUpdate, NoiseBranch};
use md4all_forkgan::generator::Generator;
use md4all_forkgan::model::{ForkGan, Translator};
use md4all_forkgan::train::epoch_lr;
use md4all_forkgan::translate::{translate, Shard, TranslateOptions, TranslateSize};
use md4all_forkgan::ForkGanConfig;
use std::collections::BTreeMap;
use tch::{nn::Module, nn::VarStore, Device, Kind, Tensor};

#[test]
fn the_md4all_preset_is_the_ports_and_official_tfs() {
    let m = ForkGanConfig::md4all();
    assert_eq!(
        (m.net.noise_branch, m.net.noise_std, m.net.inference_noise),
        (NoiseBranch::Translation, 0.02, false)
    );
    assert!(m.train.lr_stepped_at_epoch_start);
    assert_eq!(m.train.amp_update, AmpUpdate::PerOptimizer);
    assert_eq!(m.image.crop, Crop::default());
    let o = ForkGanConfig::official();
    assert_eq!(o.net.noise_branch, NoiseBranch::Reconstruction);
    assert!(!o.train.lr_stepped_at_epoch_start);
    // Checkpoints written before these fields keep what they were trained with.
    let mut table = toml::Table::try_from(&m).unwrap();
    for (part, k) in [
        ("net", "noise_branch"),
        ("net", "inference_noise"),
        ("train", "lr_stepped_at_epoch_start"),
        ("image", "crop"),
        ("train", "amp_update"),
    ] {
        assert!(table[part].as_table_mut().unwrap().remove(k).is_some(), "{k}");
    }
    let old: ForkGanConfig = toml::from_str(&toml::to_string(&table).unwrap()).unwrap();
    assert_eq!((old.net.noise_branch, old.net.inference_noise), (NoiseBranch::Reconstruction, false));
    assert!(!old.train.lr_stepped_at_epoch_start);
    assert_eq!(old.train.amp_update, AmpUpdate::PerIteration);
    let e = o.with(|c| c.net.inference_noise = true).validate().unwrap_err().to_string();
    assert!(e.contains("noise_branch"), "{e}");
}

/// The port's `get_scheduler('linear')` is stepped at the start of every epoch (`train.py`), so
/// the k-th epoch (from 1) runs at 1 − max(0, k + 1 − n_epochs)/(n_epochs_decay + 1) and the
/// last one at 0. With 2 + 2 epochs: 1, 2/3, 1/3, 0.
#[test]
fn the_ports_schedule_runs_the_kth_epoch_at_lambda_k() {
    let cfg = ForkGanConfig::md4all().with(|c| {
        c.train.lr = 3e-4;
        c.train.n_epochs = 2;
        c.train.n_epochs_decay = 2;
    });
    let got: Vec<f64> = (0..4).map(|e| epoch_lr(&cfg, e)).collect();
    for (g, w) in got.iter().zip([3e-4, 2e-4, 1e-4, 0.0]) {
        assert!((g - w).abs() < 1e-15, "{got:?}");
    }
    // md4all's 10 + 10: nine epochs at the full rate, the tenth already at 10/11, the last at 0.
    let cfg = ForkGanConfig::md4all().with(|c| c.train.lr = 1.0);
    assert_eq!(epoch_lr(&cfg, 8), 1.0);
    assert!((epoch_lr(&cfg, 9) - 10.0 / 11.0).abs() < 1e-15);
    assert_eq!(epoch_lr(&cfg, 19), 0.0);
    // Evaluated at the epoch itself (the earlier behaviour): 1, 1, 2/3, 1/3.
    let earlier = cfg.with(|c| {
        c.train.lr_stepped_at_epoch_start = false;
        c.train.n_epochs = 2;
        c.train.n_epochs_decay = 2;
    });
    let got: Vec<f64> = (0..4).map(|e| epoch_lr(&earlier, e)).collect();
    for (g, w) in got.iter().zip([1.0, 1.0, 2.0 / 3.0, 1.0 / 3.0]) {
        assert!((g - w).abs() < 1e-15, "{got:?}");
    }
}

/// The port's `model_rec` (our translation decoder) adds σ = 0.02 noise to its input latent and
/// after its first block, in training and at inference; `model_dec` (the reconstruction) has none.
#[test]
fn the_latent_noise_is_on_the_ports_translation_branch() {
    let _g = rng_lock();
    for (branch, inference) in [
        (NoiseBranch::Translation, false),
        (NoiseBranch::Translation, true),
        (NoiseBranch::Reconstruction, false),
    ] {
        let cfg = ForkGanConfig::tiny().with(|c| {
            c.net.noise_branch = branch;
            c.net.inference_noise = inference;
        });
        tch::manual_seed(3);
        let vs = VarStore::new(Device::Cpu);
        let g = Generator::new(&vs.root(), &cfg);
        let x = Tensor::rand([1, 3, 64, 128], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let z = g.encoder.forward(&x);
        // The decoders' noisy input minus the latent: the noise itself (σ 0.02) or nothing.
        let noise_of = |d: &md4all_forkgan::generator::Decoder, train: bool| {
            let (input, _) = d.pre_tanh(&z, train);
            (input - &z).std(false).double_value(&[])
        };
        let (t_train, r_train) = (noise_of(&g.translation, true), noise_of(&g.reconstruction, true));
        let (t_eval, r_eval) = (noise_of(&g.translation, false), noise_of(&g.reconstruction, false));
        let near = |s: f64| (s - 0.02).abs() < 2e-3;
        match branch {
            NoiseBranch::Translation => {
                assert!(near(t_train) && r_train == 0.0, "{branch:?}: {t_train} {r_train}");
                assert_eq!(near(t_eval), inference, "{branch:?} inference noise {inference}: {t_eval}");
            }
            NoiseBranch::Reconstruction => {
                assert!(t_train == 0.0 && near(r_train), "{branch:?}: {t_train} {r_train}");
                assert_eq!(t_eval, 0.0);
            }
        }
        assert_eq!(r_eval, 0.0, "the reconstruction draws nothing at inference");
        // Inference is deterministic unless the port's noise is asked for.
        let (a, b) = tch::no_grad(|| (g.translate(&x), g.translate(&x)));
        assert_eq!(a.equal(&b), !inference, "{branch:?} {inference}");
    }
}

/// md4all's `translate_simple.py`: crop (RobotCar's top 80 %), Lanczos resize to the network size,
/// translate, write at that size; `native` keeps the (cropped) input size, `resize_back` returns
/// to it.
#[test]
fn translations_are_written_at_the_network_size_after_the_crop() {
    let _g = rng_lock();
    let dir = tempfile::tempdir().unwrap();
    common::world(dir.path(), 3, 1);
    tch::manual_seed(0);
    let cfg = ForkGanConfig::tiny().with(|c| c.image.set_size(32, 64, 32, 64));
    let model = ForkGan::new(&cfg, Device::Cpu);
    let ck = dir.path().join("g.safetensors");
    model.save(&ck, 0, &BTreeMap::from([("domain".to_string(), "night".to_string())])).unwrap();
    let tr = Translator::load(&ck, Device::Cpu).unwrap();
    let input = dir.path().join("images/train");
    let rel = md4all_dataset::folder::images_below(&input).unwrap()[0].clone();
    let size_of = |size: TranslateSize, resize_back: bool, crop: Option<Crop>, name: &str| {
        let out = dir.path().join(name);
        let opts = TranslateOptions {
            input: input.clone(),
            out: out.clone(),
            condition: Condition::Night,
            batch: 2,
            shard: Shard::ALL,
            size,
            resize_back,
            crop,
            skip_bad: false,
        };
        translate(&tr, &opts, &|| {}).unwrap();
        image::image_dimensions(out.join(&rel)).unwrap()
    };
    // The world's frames are 128×64; the translator trained at 64×32.
    let bottom = Some(Crop { bottom: 0.25, ..Crop::default() });
    assert_eq!(size_of(TranslateSize::Train, false, None, "train"), (64, 32));
    assert_eq!(size_of(TranslateSize::Fixed(16, 40), false, bottom, "fixed"), (40, 16));
    assert_eq!(size_of(TranslateSize::Native, false, None, "native"), (128, 64));
    assert_eq!(size_of(TranslateSize::Native, false, bottom, "native-crop"), (128, 48));
    assert_eq!(size_of(TranslateSize::Train, true, bottom, "back"), (128, 48));
    // A translator trained on cut images cuts its inputs by default.
    let cut = cfg.with(|c| c.image.crop = Crop { bottom: 0.25, ..Crop::default() });
    let model = ForkGan::new(&cut, Device::Cpu);
    model.save(&ck, 0, &BTreeMap::from([("domain".to_string(), "night".to_string())])).unwrap();
    let tr = Translator::load(&ck, Device::Cpu).unwrap();
    let out = dir.path().join("default-crop");
    let opts = TranslateOptions {
        input: input.clone(),
        out: out.clone(),
        condition: Condition::Night,
        batch: 2,
        shard: Shard::ALL,
        size: TranslateSize::Native,
        resize_back: false,
        crop: None,
        skip_bad: false,
    };
    translate(&tr, &opts, &|| {}).unwrap();
    assert_eq!(image::image_dimensions(out.join(&rel)).unwrap(), (128, 48));
    assert_eq!("native".parse::<TranslateSize>().unwrap(), TranslateSize::Native);
    assert_eq!("320x576".parse::<TranslateSize>().unwrap(), TranslateSize::Fixed(320, 576));
    assert!("big".parse::<TranslateSize>().is_err());
}
