//! ForkGAN's networks and training step: parameter counts of the md4all preset against the port's
//! (docs/design/forkgan.md §1.4, §2.2, §2.4), any-size deterministic translation, exact resume.
mod common;

use common::rng_lock;
use md4all_forkgan::generator::Generator;
use md4all_forkgan::model::{ForkGan, Translator};
use md4all_forkgan::ForkGanConfig;
use tch::{nn::VarStore, Device, Kind, Tensor};

#[test]
fn md4all_preset_parameter_counts_match_the_port() {
    let cfg = ForkGanConfig::md4all();
    let _g = rng_lock();
    let model = ForkGan::new(&cfg, Device::Cpu);
    let c = model.parameter_counts();
    assert_eq!(c["netG_A.model_enc"], 6_276_288);
    assert_eq!(c["netG_A.model_rec"], 5_096_640, "translation decoder");
    assert_eq!(c["netG_A.model_dec"], 5_096_643, "reconstruction decoder (final conv with bias)");
    assert_eq!(c["netG_A.model_enc"] + c["netG_A.model_rec"] + c["netG_A.model_dec"], 16_469_571);
    for d in md4all_forkgan::model::DISCRIMINATORS {
        assert_eq!(c[d], 8_291_523, "{d}: ms3 = 3 × 2,763,841");
    }
    assert_eq!(c["netDC"], 1_032_833);
    // Port key layout (docs/design/forkgan.md §1.4).
    let vars = model.vs_g.variables();
    for (k, shape) in [
        ("netG_A.model_enc.1.weight", vec![1, 64, 3, 7, 7]),
        ("netG_A.model_enc.14.conv_block.5.weight", vec![1, 256, 256, 3, 3]),
        ("netG_A.model_rec.1.conv_block.1.weight", vec![1, 256, 256, 3, 3]),
        ("netG_A.model_rec.5.conv_block.5.weight", vec![1, 256, 256, 3, 3]),
        ("netG_A.model_rec.13.weight", vec![1, 64, 128, 3, 3]),
        ("netG_A.model_rec.17.weight", vec![1, 3, 64, 7, 7]),
        ("netG_A.model_dec.3.conv_block.1.weight", vec![1, 256, 256, 3, 3]),
        ("netG_A.model_dec.15.weight", vec![3, 64, 7, 7]),
        ("netG_A.model_dec.15.bias", vec![3]),
    ] {
        assert_eq!(vars.get(k).map(|t| t.size()), Some(shape), "{k}");
    }
    assert_eq!(vars.keys().filter(|k| k.starts_with("netG_A.")).count(), 36, "36 tensors per generator");
    // ms3 output sizes at 320×576: 38×70, 18×34, 8×16.
    let x = Tensor::zeros([1, 3, 320, 576], (Kind::Float, Device::Cpu));
    let maps: Vec<Vec<i64>> = tch::no_grad(|| model.d[0][0].forward(&x)).iter().map(|t| t.size()).collect();
    assert_eq!(maps, [vec![1, 1, 38, 70], vec![1, 1, 18, 34], vec![1, 1, 8, 16]]);
    // The classifier keeps one logit per column: [B, 17] at 320×576 (latent 80×144).
    let z = Tensor::zeros([1, 256, 80, 144], (Kind::Float, Device::Cpu));
    assert_eq!(tch::no_grad(|| tch::nn::Module::forward(&model.c, &z)).size(), [1, 17]);
}

#[test]
fn translation_works_at_odd_sizes_and_is_deterministic() {
    let cfg = ForkGanConfig::tiny();
    let _g = rng_lock();
    tch::manual_seed(1);
    let vs = VarStore::new(Device::Cpu);
    let g = Generator::new(&(vs.root() / "netG_A"), &cfg);
    common::assert_translation_handles_odd_sizes(&g);
}

#[test]
fn a_residual_translation_is_the_tone_matched_input_plus_the_decoders_change() {
    let cfg = ForkGanConfig::tiny().with(|c| c.net.translation_residual = true);
    let _g = rng_lock();
    tch::manual_seed(1);
    let vs = VarStore::new(Device::Cpu);
    let g = Generator::new(&(vs.root() / "netG_A"), &cfg);
    let vars = vs.variables();
    assert_eq!(vars["netG_A.model_skip.weight"].size(), [1, 3, 1, 1]);
    assert_eq!(vars["netG_A.model_skip.bias"].size(), [1, 3, 1, 1]);
    common::assert_translation_handles_odd_sizes(&g);
    // Without the option the port's layout has no skip.
    let plain = VarStore::new(Device::Cpu);
    let pg = Generator::new(&(plain.root() / "netG_A"), &ForkGanConfig::tiny());
    assert!(plain.variables().keys().all(|k| !k.contains("model_skip")));
    assert!(pg.tone_curve(&Tensor::zeros([1, 3, 4, 4], (Kind::Float, Device::Cpu))).is_none());

    // The translation decoder's final conv starts at zero: d = 0, so a new translator is its
    // skip alone, at init t = tanh(atanh(0.99·x)) = 0.99·x, whatever the seed.
    let heads: Vec<&Tensor> = vars
        .iter()
        .filter(|(n, t)| n.starts_with("netG_A.model_rec.") && t.size()[0] == 3)
        .map(|(_, t)| t)
        .collect();
    assert_eq!(heads.len(), 1);
    assert_eq!(heads[0].size(), [3, 4, 7, 7], "a plain head, not demodulated");
    assert_eq!(heads[0].abs().max().double_value(&[]), 0.0);
    let x = Tensor::full([1, 3, 16, 16], 0.5, (Kind::Float, Device::Cpu));
    let _ = x.narrow(2, 8, 8).fill_(-0.25);
    let t = tch::no_grad(|| g.translate(&x));
    assert!((t - &x * 0.99).abs().max().double_value(&[]) < 1e-6);
    // The tone match from [mean, std] to [mean, std]: gain = std_to / std_from,
    // offset = mean_to − gain · mean_from, per channel.
    g.set_tone_match([[0.1, 0.2, 0.3], [0.5, 0.5, 1.0]], [[-1.0, -1.2, -1.5], [0.25, 1.0, 0.5]]);
    let gain: Vec<f64> = Vec::try_from(vars["netG_A.model_skip.weight"].flatten(0, -1)).unwrap();
    let offset: Vec<f64> = Vec::try_from(vars["netG_A.model_skip.bias"].flatten(0, -1)).unwrap();
    assert!(gain.iter().zip([0.5, 2.0, 0.5]).all(|(a, b)| (a - b).abs() < 1e-6), "{gain:?}");
    assert!(offset.iter().zip([-1.05, -1.6, -1.65]).all(|(a, b)| (a - b).abs() < 1e-6), "{offset:?}");
    // tanh(gain · atanh(0.99 x) + offset) for x = 0.5 (top) and −0.25 (bottom), from Python.
    let want = [
        [-0.6519422184240004, -0.8263047976296899],
        [-0.4735812283186379, -0.9707702198457794],
        [-0.8806529272892205, -0.9443038318890759],
    ];
    let t = tch::no_grad(|| g.translate(&x));
    for (c, [top, bottom]) in want.iter().enumerate() {
        let c = c as i64;
        for (row, v) in [(0, top), (15, bottom)] {
            let got = t.double_value(&[0, c, row, 3]);
            assert!((got - v).abs() < 1e-5, "channel {c} row {row}: {got} vs {v}");
        }
    }
    // With its decoder still at zero, the translator is its own tone curve.
    let curve = tch::no_grad(|| g.tone_curve(&x)).expect("a residual generator has a tone curve");
    assert!((curve - t).abs().max().double_value(&[]) < 1e-7);
}

#[test]
fn the_change_loss_is_the_l1_from_each_translation_to_its_inputs_tone_match() {
    use tch::nn::Module;
    let cfg = ForkGanConfig::tiny().with(|c| {
        c.net.translation_residual = true;
        c.loss.lambda_change = 2.5;
        c.train.pool_size = 2;
    });
    assert!(cfg.validate().is_ok());
    let e = ForkGanConfig::tiny().with(|c| c.loss.lambda_change = 1.0).validate().unwrap_err().to_string();
    assert!(e.contains("lambda_change") && e.contains("translation_residual"), "{e}");
    let (h, w) = (cfg.image.height as i64, cfg.image.width as i64);
    let _g = rng_lock();
    let set = |model: &ForkGan, prefix: &str, value: f64| {
        tch::no_grad(|| {
            for (n, t) in model.vs_g.variables() {
                if n.contains(prefix) {
                    let _ = t.shallow_clone().fill_(value);
                }
            }
        })
    };
    let (x, y) = common::images(5, 1, h, w);

    // The skip at 0 (gain 0, offset 0): each tone match is tanh(0) = 0, so the loss is
    // λ · (mean |x→y| + mean |y→x|), read off the step's own translations. The decoders' final
    // convs (which start at zero) get random weights, so that the translations are not 0.
    tch::manual_seed(3);
    let mut model = ForkGan::new(&cfg, Device::Cpu);
    set(&model, ".model_skip.", 0.0);
    tch::no_grad(|| {
        for (n, t) in model.vs_g.variables() {
            if n.contains(".model_rec.") && t.size()[0] == 3 {
                t.shallow_clone().copy_(&(t.randn_like() * 0.05));
            }
        }
    });
    let (losses, v) = model.train_step(&x, &y, 0, 1e-3);
    let mean_abs = |t: &Tensor| t.abs().mean(Kind::Double).double_value(&[]);
    let want = 2.5 * (mean_abs(&v.rows[0][1]) + mean_abs(&v.rows[1][1]));
    assert!(want > 0.1, "{want}");
    assert!((losses.change - want).abs() < 1e-5 * want, "{} vs {want}", losses.change);
    assert_eq!(losses.named()[7], ("loss/change", losses.change));

    // Both translation decoders at 0 (d = 0): each translation is its tone match, tanh(0.5·atanh(0.99x) − 0.3)
    // here, far from 0, and the loss vanishes.
    tch::manual_seed(3);
    let mut model = ForkGan::new(&cfg, Device::Cpu);
    set(&model, ".model_rec.", 0.0);
    set(&model, ".model_skip.weight", 0.5);
    set(&model, ".model_skip.bias", -0.3);
    let z = model.g_xy.encoder.forward(&x);
    let (t, tone) = tch::no_grad(|| model.g_xy.translation_and_tone_match(&x, &z, true));
    let tone = tone.expect("a residual generator has a tone match");
    assert!((&t - &tone).abs().max().double_value(&[]) < 1e-7);
    let expect = ((&x * 0.99).atanh() * 0.5 - 0.3).tanh();
    assert!((&tone - expect).abs().max().double_value(&[]) < 1e-6);
    let (losses, v) = model.train_step(&x, &y, 0, 1e-3);
    assert!(mean_abs(&v.rows[0][1]) > 0.1 && mean_abs(&v.rows[1][1]) > 0.1);
    assert!(losses.change.abs() < 1e-7, "{}", losses.change);

    // The tone match is detached: the loss moves the decoder, not the skip.
    let z = model.g_xy.encoder.forward(&x);
    let (t, tone) = model.g_xy.translation_and_tone_match(&x, &z, true);
    assert!(t.requires_grad() && !tone.unwrap().requires_grad());
    // Without the option there is no tone match to measure against.
    let plain = VarStore::new(Device::Cpu);
    let g = Generator::new(&(plain.root() / "netG_A"), &ForkGanConfig::tiny());
    assert!(g.translation_and_tone_match(&x, &g.encoder.forward(&x), false).1.is_none());
}

#[test]
fn the_saturation_guard_is_lambda_times_every_outputs_overshoot_beyond_3() {
    use md4all_forkgan::losses::saturation;
    use tch::nn::Module;
    // No latent noise, so that the reconstructions are reproducible outside the step.
    let cfg = ForkGanConfig::tiny().with(|c| {
        c.loss.lambda_saturation = 0.5;
        c.net.noise_std = 0.0;
        c.train.pool_size = 2;
    });
    assert!(cfg.validate().is_ok());
    let e =
        ForkGanConfig::tiny().with(|c| c.loss.lambda_saturation = -1.0).validate().unwrap_err().to_string();
    assert!(e.contains("lambda_saturation"), "{e}");
    let (h, w) = (cfg.image.height as i64, cfg.image.width as i64);
    let _g = rng_lock();
    let (x, y) = common::images(7, 1, h, w);
    tch::manual_seed(4);
    let mut model = ForkGan::new(&cfg, Device::Cpu);
    // The day reconstruction decoder's final bias at +20: its outputs (x's reconstruction and
    // the refinement of y's translation) saturate at +1 everywhere.
    tch::no_grad(|| {
        for (n, t) in model.vs_g.variables() {
            if n.starts_with("netG_A.model_dec.") && n.ends_with(".bias") {
                let _ = t.shallow_clone().fill_(20.0);
            }
        }
    });
    // Every output's pre-activation, as the step computes it (before its update).
    let want = tch::no_grad(|| {
        let (gx, gy) = (&model.g_xy, &model.g_yx);
        let (z_x, z_y) = (gx.encoder.forward(&x), gy.encoder.forward(&y));
        let a_fy = gx.translation_pre(&x, &z_x, true).0;
        let a_fx = gy.translation_pre(&y, &z_y, true).0;
        let (fy, fx) = (a_fy.tanh(), a_fx.tanh());
        let (zt_x, zt_y) = (gy.encoder.forward(&fy), gx.encoder.forward(&fx));
        let pre = [
            gx.reconstruction.pre_tanh(&z_x, true).1,
            gy.reconstruction.pre_tanh(&z_y, true).1,
            gy.translation_pre(&fy, &zt_x, true).0,
            gx.translation_pre(&fx, &zt_y, true).0,
            gy.reconstruction.pre_tanh(&zt_x, true).1,
            gx.reconstruction.pre_tanh(&zt_y, true).1,
            a_fy,
            a_fx,
        ];
        0.5 * pre.iter().map(|a| saturation(a).double_value(&[])).sum::<f64>()
    });
    // Two saturated outputs of about 20 − 3 each, halved.
    assert!(want > 10.0, "{want}");
    let (losses, v) = model.train_step(&x, &y, 0, 1e-3);
    assert!((losses.saturation - want).abs() < 1e-4 * want, "{} vs {want}", losses.saturation);
    assert_eq!(losses.named()[8], ("loss/saturation", losses.saturation));
    assert!(v.rows[0][2].min().double_value(&[]) > 0.999, "the reconstruction is saturated at +1");
    // It enters the generator's total; without the option it is 0.
    assert!(losses.g_total > losses.saturation);
    tch::manual_seed(4);
    let mut plain = ForkGan::new(&cfg.with(|c| c.loss.lambda_saturation = 0.0), Device::Cpu);
    assert_eq!(plain.train_step(&x, &y, 0, 1e-3).0.saturation, 0.0);
}

#[test]
fn stopped_and_resumed_training_is_bit_identical() {
    let cfg = ForkGanConfig::tiny().with(|c| c.train.pool_size = 2);
    let _g = rng_lock();
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = common::assert_stop_and_resume_is_bit_identical(&cfg, dir.path());
    // The translator loads from the same checkpoint; a checkpoint of another width is refused.
    let ck = md4all_runtime::Checkpoint::load(&path, Some("forkgan")).unwrap();
    let tr = Translator::load(&path, Device::Cpu).unwrap();
    assert_eq!(tr.cfg.net.ngf, 4);
    let wide = cfg.clone().with(|c| c.net.ngf = 8);
    let mut other = ForkGan::new(&wide, Device::Cpu);
    let e = other.load(&ck).unwrap_err().to_string();
    assert!(e.contains("has shape") && e.contains("another model width or size"), "{e}");
}

#[test]
fn checkpoints_with_the_old_discriminator_names_still_resume() {
    use md4all_runtime::checkpoint::{named_variables, Checkpoint};
    let cfg = ForkGanConfig::tiny().with(|c| c.train.pool_size = 2);
    let (h, w) = (cfg.image.height as i64, cfg.image.width as i64);
    let _g = rng_lock();
    let dir = tempfile::tempdir().unwrap();
    // A checkpoint after three steps (optimizer moments and pools filled), with today's names.
    tch::manual_seed(7);
    let mut trained = ForkGan::new(&cfg, Device::Cpu);
    for step in 0..3 {
        let (x, y) = common::images(100 + step as i64, 1, h, w);
        trained.train_step(&x, &y, step, 1e-3);
    }
    let path = dir.path().join("step-00000003.safetensors");
    trained.save(&path, 3, &std::collections::BTreeMap::new()).unwrap();
    drop(trained);
    let ck = Checkpoint::load(&path, Some("forkgan")).unwrap();
    // The port's names: each scale's Sequential is `layer{i}` itself.
    assert!(ck.tensors.contains_key("netD_A.layer0.0.weight"));
    assert!(ck.tensors.contains_key("optimizer.D.netD_A.layer1.11.bias.exp_avg"), "{:?}", {
        ck.tensors.keys().filter(|k| k.starts_with("optimizer.D.")).take(3).collect::<Vec<_>>()
    });
    // The same checkpoint as written before the rename: `netD_A.layer0.model.0.weight`.
    let mut renamed = 0;
    let legacy: Vec<(String, Tensor)> = ck
        .tensors
        .iter()
        .map(|(n, t)| {
            let mut name = n.clone();
            for i in 0..cfg.net.disc_scales {
                let (new, old) = (format!(".layer{i}."), format!(".layer{i}.model."));
                if name.contains("netD_") && name.contains(&new) {
                    name = name.replace(&new, &old);
                    renamed += 1;
                }
            }
            (name, t.shallow_clone())
        })
        .collect();
    assert!(renamed > 6 * 2 * 7, "variables and their moments: {renamed}");
    let old_path = dir.path().join("old-names.safetensors");
    Checkpoint::save(&old_path, "forkgan", ck.step, &ck.config, &ck.metadata, &legacy).unwrap();
    let old = Checkpoint::load(&old_path, Some("forkgan")).unwrap();
    assert!(old.tensors.contains_key("netD_B.layer1.model.5.weight"));

    let mut a = ForkGan::new(&cfg, Device::Cpu);
    a.load(&ck).unwrap();
    tch::manual_seed(1);
    let mut b = ForkGan::new(&cfg, Device::Cpu);
    b.load(&old).unwrap();
    let va: Vec<(String, Tensor)> = named_variables(&a.vs_d);
    let vb: std::collections::BTreeMap<String, Tensor> = named_variables(&b.vs_d).into_iter().collect();
    for (n, t) in &va {
        assert!(t.equal(&vb[n]), "{n} differs after loading the old names");
    }
    // Optimizer moments came along: the next step is the same.
    let (x, y) = common::images(300, 1, h, w);
    tch::manual_seed(5);
    let la = a.train_step(&x, &y, 3, 1e-3).0;
    tch::manual_seed(5);
    let lb = b.train_step(&x, &y, 3, 1e-3).0;
    assert_eq!(la, lb);
    // Loading the weights only (`--init-from`) takes the old names too.
    let mut c = ForkGan::new(&cfg, Device::Cpu);
    c.load_weights(&old).unwrap();
}
