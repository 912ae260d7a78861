//! The `official` preset (the TF original, docs/design/forkgan.md §5.1): parameter counts derived
//! by hand from the layer list, shapes at odd sizes, a few finite training steps, bit-identical
//! resume, a short run through `train` (TF epochs and schedule), and `forkgan info --model`.
mod common;

use common::rng_lock;
use md4all_forkgan::config::{ClassifierForm, DiscArch, EpochLength, Norm, Reduction, Upsample};
use md4all_forkgan::discriminator::Discriminator;
use md4all_forkgan::generator::Generator;
use md4all_forkgan::model::{discriminator_name, ForkGan, Translator, DISCRIMINATORS};
use md4all_forkgan::train::{lr_schedule, train};
use md4all_forkgan::ForkGanConfig;
use tch::nn::{Module, VarStore};
use tch::{Device, Kind, Tensor};

fn zeros(shape: &[i64]) -> Tensor {
    Tensor::zeros(shape, (Kind::Float, Device::Cpu))
}

#[test]
fn official_parameter_counts_match_the_layer_list() {
    let cfg = ForkGanConfig::official();
    let _g = rng_lock();
    let model = ForkGan::new(&cfg, Device::Cpu);
    let c = model.parameter_counts();
    // No conv has a bias; every instance norm holds a scale and an offset (2·C).
    // Encoder: stem 3·64·7·7 = 9,408 + IN 128; down 1 64·128·3·3 = 73,728 + 256;
    // down 2 128·256·9 = 294,912 + 512; 5 blocks × (2 × 256·256·9 = 1,179,648 + 2 × 512)
    // = 5 × 1,180,672 = 5,903,360. Sum 6,282,304.
    assert_eq!(c["netG_A.model_enc"], 6_282_304);
    // A decoder: 4 blocks × 1,180,672 = 4,722,688; up 1 (transposed) 256·128·9 = 294,912 + 256;
    // up 2 128·64·9 = 73,728 + 128; final 64·3·49 = 9,408 (no bias, no norm). Sum 5,101,120.
    for part in ["netG_A.model_rec", "netG_A.model_dec", "netG_B.model_rec", "netG_B.model_dec"] {
        assert_eq!(c[part], 5_101_120, "{part}");
    }
    assert_eq!(c["netG_A.model_enc"] + c["netG_A.model_rec"] + c["netG_A.model_dec"], 16_484_544);
    // A crossing discriminator of width 32 (ndf 64 / n_d 2), 4×4 convs, IN after each body conv:
    // level 0 (32): s1 3·32·16 = 1,536, s2 3·32·16 = 1,536, s2 32·32·16 = 16,384, 3 IN × 64
    //   → 19,648;
    // level 1 (64): 32·64·16 = 32,768 twice, 64·64·16 = 65,536, 3 × 128 → 131,456;
    // level 2 (128): 64·128·16 = 131,072 twice, 128·128·16 = 262,144, 3 × 256 → 525,056;
    // level 3 (256): 128·256·16 = 524,288 twice, 256·256·16 = 1,048,576, 3 × 512 → 2,098,688;
    // heads 2 × 256·16 = 8,192. Sum 2,783,040; 12 networks (6 kinds × n_d 2).
    let mut networks = 0;
    for i in 0..DISCRIMINATORS.len() {
        for copy in 0..2 {
            assert_eq!(c[&discriminator_name(i, copy, 2)], 2_783_040, "{}", discriminator_name(i, copy, 2));
            networks += 1;
        }
    }
    assert_eq!(networks, 12);
    assert!(!c.contains_key("netD_A"), "copies are named netD_A_0, netD_A_1");
    // TF classifier on the 256-channel latent, widths 4·32, 2·32, 2·32, 4×4 convs, no bias:
    // 256·128·16 = 524,288 + 256; 128·64·16 = 131,072 + 128; 64·64·16 = 65,536 + 128;
    // 64·2·16 = 2,048. Sum 723,456.
    assert_eq!(c["netDC"], 723_456);

    // The port's Sequential layout where the layers correspond, norms one index after their conv.
    let vars = model.vs_g.variables();
    for (k, shape) in [
        ("netG_A.model_enc.1.weight", vec![64, 3, 7, 7]),
        ("netG_A.model_enc.2.weight", vec![64]),
        ("netG_A.model_enc.8.bias", vec![256]),
        ("netG_A.model_enc.14.conv_block.5.weight", vec![256, 256, 3, 3]),
        ("netG_A.model_enc.14.conv_block.6.weight", vec![256]),
        ("netG_A.model_rec.1.conv_block.1.weight", vec![256, 256, 3, 3]),
        ("netG_A.model_rec.8.weight", vec![256, 128, 3, 3]),
        ("netG_A.model_rec.9.weight", vec![128]),
        ("netG_A.model_rec.13.weight", vec![128, 64, 3, 3]),
        ("netG_A.model_rec.17.weight", vec![3, 64, 7, 7]),
        ("netG_A.model_dec.3.conv_block.2.bias", vec![256]),
        ("netG_A.model_dec.6.weight", vec![256, 128, 3, 3]),
        ("netG_A.model_dec.15.weight", vec![3, 64, 7, 7]),
    ] {
        assert_eq!(vars.get(k).map(|t| t.size()), Some(shape), "{k}");
    }
    assert!(!vars.contains_key("netG_A.model_dec.15.bias"), "no conv bias under official");
    // Encoder 3 stages × 3 tensors + 5 blocks × 6; each decoder 4 × 6 + 2 × 3 + 1.
    assert_eq!(vars.keys().filter(|k| k.starts_with("netG_A.")).count(), 39 + 2 * 31);
    // All conv weights within TF's 2σ truncation.
    let max = vars["netG_A.model_enc.10.conv_block.1.weight"].abs().max().double_value(&[]);
    assert!(max <= 0.04 + 1e-9, "{max}");

    // Patch maps at 256×512: H/16 × W/16 and H/32 × W/32; the classifier gives one 2-vector.
    let maps: Vec<Vec<i64>> =
        tch::no_grad(|| model.d[0][1].forward(&zeros(&[1, 3, 256, 512]))).iter().map(|t| t.size()).collect();
    assert_eq!(maps, [vec![1, 1, 16, 32], vec![1, 1, 8, 16]]);
    assert_eq!(tch::no_grad(|| model.c.forward(&zeros(&[2, 256, 64, 128]))).size(), [1, 2]);
}

#[test]
fn official_networks_handle_odd_sizes() {
    let cfg = ForkGanConfig::official_tiny();
    let _g = rng_lock();
    tch::manual_seed(3);
    let vs = VarStore::new(Device::Cpu);
    let g = Generator::new(&(vs.root() / "netG_A"), &cfg);
    common::assert_translation_handles_odd_sizes(&g);
    // Training forward at a multiple of 4 keeps the size through the transposed convs.
    let z = g.encoder.forward(&zeros(&[1, 3, 36, 44]));
    assert_eq!(z.size(), [1, 4 * cfg.net.ngf, 9, 11]);
    let (noisy, rec) = g.reconstruction.forward_noisy(&z, true);
    assert_eq!(rec.size(), [1, 3, 36, 44]);
    assert!(!noisy.equal(&z), "training draws latent noise");

    // TF "SAME" padding: every conv gives ⌈n/s⌉. 37×53: scales 37×53 and 18×26;
    // level 0 fine = s1(18×26), coarse = s2·s2(37×53) = 10×14; level 1 fine 10×14,
    // coarse s2·s2(18×26) = 5×7; level 2 fine 5×7, coarse 3×4; level 3 fine 3×4, coarse 2×2.
    let d = Discriminator::new(&(vs.root() / "netD_A_0"), &cfg);
    let maps = |h, w| -> Vec<Vec<i64>> {
        tch::no_grad(|| d.forward(&zeros(&[2, 3, h, w]))).iter().map(|t| t.size()).collect()
    };
    assert_eq!(maps(37, 53), [vec![2, 1, 3, 4], vec![2, 1, 2, 2]]);
    assert_eq!(maps(64, 128), [vec![2, 1, 4, 8], vec![2, 1, 2, 4]]);
    let c = md4all_forkgan::discriminator::DomainClassifier::new(&(vs.root() / "netDC"), &cfg);
    assert_eq!(tch::no_grad(|| c.forward(&zeros(&[3, 16, 9, 15]))).size(), [1, 2]);
}

#[test]
fn official_preset_values_follow_the_spec_table() {
    let o = ForkGanConfig::official();
    assert_eq!(
        (o.net.ngf, o.net.ndf, o.net.n_blocks, o.net.res_dilation, o.net.n_d, o.net.disc_scales),
        (64, 64, 9, 1, 2, 2)
    );
    assert_eq!(
        (o.net.upsample, o.net.norm, o.net.disc_arch, o.net.disc_norm),
        (Upsample::Transposed, Norm::Instance, DiscArch::Crossing, Norm::Instance)
    );
    assert_eq!(
        (o.loss.disc_scale_reduction, o.loss.adv_domain_reduction),
        (Reduction::Mean, Reduction::Mean)
    );
    assert_eq!((o.net.classifier, o.train.epoch_length), (ClassifierForm::Tf, EpochLength::Shorter));
    assert_eq!(
        (o.loss.lambda_cycle, o.loss.lambda_rec, o.loss.lambda_perc, o.loss.lambda_cls),
        (10.0, 10.0, 1.0, 1.0)
    );
    assert_eq!((o.train.lr, o.train.beta1, o.train.beta2, o.train.adam_eps), (2e-4, 0.5, 0.999, 1e-8));
    assert!(o.loss.losses_on_noisy_latent);
    assert_eq!(
        (o.image.height, o.image.width, o.image.load_height, o.image.load_width),
        (256, 512, 286, 572)
    );
    // TF's schedule, E = 20, epoch_step = 10: constant, then lr·(20 − e)/10.
    let s = lr_schedule(&o);
    let lrs: Vec<f64> = [0, 9, 10, 15, 19].iter().map(|&e| s.lr(o.train.lr, e)).collect();
    for (got, want) in lrs.iter().zip([2e-4, 2e-4, 2e-4, 1e-4, 2e-5]) {
        assert!((got - want).abs() < 1e-15, "{lrs:?}");
    }
}

#[test]
fn official_training_is_finite_and_resumes_bit_identically() {
    let cfg = ForkGanConfig::official_tiny().with(|c| c.train.pool_size = 2);
    let _g = rng_lock();
    let dir = tempfile::tempdir().unwrap();
    let (path, losses) = common::assert_stop_and_resume_is_bit_identical(&cfg, dir.path());
    for l in &losses {
        for (name, v) in l.named() {
            assert!(v.is_finite(), "{name} = {v}");
        }
        assert!(l.g_adv > 0.0 && l.classifier > 0.0 && l.d_translation > 0.0, "{l:?}");
    }
    let tr = Translator::load(&path, Device::Cpu).unwrap();
    assert_eq!(tr.cfg, cfg);

    // On one fixed pair the L1 terms fall within a few steps.
    tch::manual_seed(5);
    let mut m = ForkGan::new(&cfg, Device::Cpu);
    let (x, y) = common::images(11, 1, 64, 128);
    let rec: Vec<f64> = (0..12).map(|s| m.train_step(&x, &y, s, 2e-3).0.reconstruction).collect();
    let (first, last) = (rec[..3].iter().sum::<f64>(), rec[9..].iter().sum::<f64>());
    assert!(last < 0.8 * first, "reconstruction loss {rec:?}");
}

#[test]
fn an_official_run_uses_tf_epochs_and_resumes_from_its_folder() {
    let _g = rng_lock();
    let dir = tempfile::tempdir().unwrap();
    common::world(dir.path(), 6, 4);
    let rc =
        common::night_run(dir.path(), ForkGanConfig::official_tiny().with(|c| c.log.checkpoint_every = 4));
    let run = dir.path().join("run");
    let opts = |resume: bool, max: u64| common::train_options(&run, resume, None, max);
    let report = train(Some(rc), &opts(false, 4)).unwrap();
    assert_eq!(report.steps_per_epoch, 4, "TF: min(6 day, 4 night) batches of 1");
    assert_eq!(report.total_steps, 4);
    let report = train(None, &opts(true, 6)).unwrap();
    assert_eq!((report.steps_done, report.total_steps), (2, 6));
    assert!(report.last_losses.values().all(|v| v.is_finite()), "{:?}", report.last_losses);
    assert!(run.join("checkpoints/step-00000006.safetensors").exists());
    // An invalid combination is refused before anything is written.
    let bad = common::night_run(dir.path(), ForkGanConfig::official_tiny().with(|c| c.net.norm = Norm::None));
    let e = train(Some(bad), &common::train_options(&dir.path().join("bad"), false, None, 1)).unwrap_err();
    assert!(format!("{e:#}").contains("transposed"), "{e:#}");
}

#[test]
fn info_prints_the_official_parameter_counts() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_forkgan"))
        .args(["info", "--model", "--preset", "official"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("parameters (official preset):"), "{text}");
    let count = |name: &str| -> i64 {
        let line = text
            .lines()
            .find(|l| l.split_whitespace().next() == Some(name))
            .unwrap_or_else(|| panic!("{name}: {text}"));
        line.split_whitespace().nth(1).unwrap().parse().unwrap()
    };
    assert_eq!(count("netG_B.model_enc"), 6_282_304);
    assert_eq!(count("netG_B.model_dec"), 5_101_120);
    assert_eq!(count("netD_rec_fake_A_1"), 2_783_040);
    assert_eq!(count("netDC"), 723_456);
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_forkgan"))
        .args(["info", "--model", "--preset", "tf"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("official"), "the error lists the presets");
}
