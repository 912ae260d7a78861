//! Our Adam/AdamW against libtorch's own (tch `nn::Adam` / `nn::AdamW`), and exact resume.
use md4all_runtime::checkpoint::{named_variables, Checkpoint};
use md4all_runtime::device::{seed_all, step_seed};
use md4all_runtime::{Adam, AdamConfig, LrSchedule, ParamGroup};
use std::collections::BTreeMap;
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};

/// libtorch's generator is global to the process and the test harness runs tests on parallel
/// threads: every test here seeds it, so they take turns.
static GLOBAL_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn rng_lock() -> std::sync::MutexGuard<'static, ()> {
    GLOBAL_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

struct Toy {
    conv: nn::Conv2D,
    bn: nn::BatchNorm,
    head: nn::Linear,
}

/// A small conv net; `head` sits in optimizer group 1 (for per-group learning rates).
fn toy(vs: &nn::Path) -> Toy {
    let conv =
        nn::conv2d(vs / "features" / "conv", 3, 4, 3, nn::ConvConfig { padding: 1, ..Default::default() });
    let bn = nn::batch_norm2d(vs / "features" / "bn", 4, Default::default());
    let head = nn::linear((vs / "head").set_group(1), 4, 2, Default::default());
    Toy { conv, bn, head }
}

impl Toy {
    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let h = x.apply(&self.conv).apply_t(&self.bn, train).relu().dropout(0.2, train);
        h.mean_dim([2i64, 3].as_slice(), false, Kind::Float).apply(&self.head)
    }
}

fn copy_vars(from: &nn::VarStore, to: &nn::VarStore) {
    let src = from.variables();
    tch::no_grad(|| {
        for (name, mut v) in to.variables() {
            v.copy_(&src[&name]);
        }
    });
}

fn batch(step: u64) -> (Tensor, Tensor) {
    tch::manual_seed(step_seed(11, step) as i64);
    let x = Tensor::randn([4, 3, 6, 6], (Kind::Float, Device::Cpu));
    let y = Tensor::randn([4, 2], (Kind::Float, Device::Cpu));
    (x, y)
}

fn loss(model: &Toy, step: u64) -> Tensor {
    let (x, y) = batch(step);
    (model.forward(&x, false) - y).square().mean(Kind::Float)
}

fn max_param_diff(a: &nn::VarStore, b: &nn::VarStore) -> f64 {
    let bv = b.variables();
    a.variables().iter().map(|(n, t)| (t - &bv[n]).abs().max().double_value(&[])).fold(0.0, f64::max)
}

/// Runs 12 steps with tch's optimizer on one copy and ours on another; returns the largest
/// parameter difference seen after any step.
fn compare(ours_cfg: AdamConfig, theirs: impl OptimizerConfig, head_lr_scale: f64) -> f64 {
    tch::manual_seed(3);
    let vs_ref = nn::VarStore::new(Device::Cpu);
    let m_ref = toy(&vs_ref.root());
    let vs = nn::VarStore::new(Device::Cpu);
    let m = toy(&vs.root());
    copy_vars(&vs_ref, &vs);
    let mut opt_ref = theirs.build(&vs_ref, ours_cfg.lr).unwrap();
    opt_ref.set_lr_group(1, ours_cfg.lr * head_lr_scale);
    let mut opt = Adam::new(
        ours_cfg,
        vec![
            ParamGroup::from_var_store("features", &vs, 1.0, |n| n.starts_with("features.")),
            ParamGroup::from_var_store("head", &vs, head_lr_scale, |n| n.starts_with("head.")),
        ],
    );
    let mut worst: f64 = 0.0;
    for step in 0..12 {
        opt_ref.backward_step(&loss(&m_ref, step));
        opt.zero_grad();
        loss(&m, step).backward();
        opt.step();
        worst = worst.max(max_param_diff(&vs_ref, &vs));
    }
    // The comparison is meaningful only if the parameters actually moved.
    tch::manual_seed(3);
    let vs0 = nn::VarStore::new(Device::Cpu);
    let _m0 = toy(&vs0.root());
    assert!(max_param_diff(&vs0, &vs) > 1e-3, "parameters did not move");
    worst
}

#[test]
fn adam_matches_libtorch_step_by_step() {
    let _rng = rng_lock();
    let cfg =
        AdamConfig { lr: 1e-2, beta1: 0.5, beta2: 0.999, eps: 1e-8, weight_decay: 0.0, decoupled: false };
    let d = compare(cfg, nn::Adam { beta1: 0.5, beta2: 0.999, wd: 0.0, eps: 1e-8, amsgrad: false }, 0.1);
    assert!(d < 1e-6, "max difference {d}");
}

#[test]
fn adam_with_l2_weight_decay_matches_libtorch() {
    let _rng = rng_lock();
    let cfg = AdamConfig { lr: 5e-3, weight_decay: 0.05, ..AdamConfig::default() };
    let d = compare(cfg, nn::Adam { wd: 0.05, ..Default::default() }, 1.0);
    assert!(d < 1e-6, "max difference {d}");
}

#[test]
fn adamw_matches_libtorch_step_by_step() {
    let _rng = rng_lock();
    let cfg = AdamConfig::adamw(1e-2, 0.1);
    let d = compare(cfg, nn::AdamW { wd: 0.1, ..Default::default() }, 0.1);
    assert!(d < 1e-6, "max difference {d}");
}

/// Trains `steps` steps from `start`, with a step schedule, dropout and batch norm in train mode,
/// each step's randomness drawn after reseeding with its step seed.
fn train(model: &Toy, opt: &mut Adam, start: u64, steps: u64) {
    let schedule = LrSchedule::Step { step_size: 3, gamma: 0.5 };
    for step in start..start + steps {
        opt.set_lr(schedule.lr(1e-2, step));
        let (x, y) = batch(step);
        tch::manual_seed(step_seed(99, step) as i64);
        let l = (model.forward(&x, true) - y).square().mean(Kind::Float);
        opt.zero_grad();
        l.backward();
        opt.step();
    }
}

#[test]
fn stopped_and_resumed_training_is_bit_identical() {
    let _rng = rng_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = AdamConfig::adamw(1e-2, 0.01);
    let groups = |vs: &nn::VarStore| vec![ParamGroup::from_var_store("all", vs, 1.0, |_| true)];

    seed_all(5);
    let vs_full = nn::VarStore::new(Device::Cpu);
    let m_full = toy(&vs_full.root());
    let mut opt_full = Adam::new(cfg, groups(&vs_full));
    train(&m_full, &mut opt_full, 0, 10);

    seed_all(5);
    let vs_a = nn::VarStore::new(Device::Cpu);
    let m_a = toy(&vs_a.root());
    let mut opt_a = Adam::new(cfg, groups(&vs_a));
    train(&m_a, &mut opt_a, 0, 4);
    let mut tensors = named_variables(&vs_a);
    tensors.extend(opt_a.state_tensors("optimizer"));
    let path = dir.path().join("step-00000004.safetensors");
    Checkpoint::save(&path, "toy", 4, "", &BTreeMap::new(), &tensors).unwrap();
    drop((m_a, opt_a, vs_a));

    // A fresh process would build the model with other random weights: the checkpoint must
    // restore everything (weights, batch-norm statistics, moments, step counts).
    seed_all(1234);
    let vs_b = nn::VarStore::new(Device::Cpu);
    let m_b = toy(&vs_b.root());
    let mut opt_b = Adam::new(cfg, groups(&vs_b));
    let ck = Checkpoint::load(&path, Some("toy")).unwrap();
    ck.load_into(&vs_b).unwrap();
    opt_b.load_state(&ck, "optimizer").unwrap();
    train(&m_b, &mut opt_b, ck.step, 6);

    let full = vs_full.variables();
    for (name, t) in vs_b.variables() {
        assert!(t.equal(&full[&name]), "{name} differs after resume by {}", (&t - &full[&name]).abs().max());
    }
    let full_state = opt_full.state_tensors("optimizer");
    for ((n1, a), (n2, b)) in full_state.iter().zip(opt_b.state_tensors("optimizer").iter()) {
        assert_eq!(n1, n2);
        assert!(a.equal(b), "{n1} differs after resume");
    }

    // Without the optimizer state the run diverges: the test can tell.
    seed_all(1234);
    let vs_c = nn::VarStore::new(Device::Cpu);
    let m_c = toy(&vs_c.root());
    let mut opt_c = Adam::new(cfg, groups(&vs_c));
    ck.load_into(&vs_c).unwrap();
    train(&m_c, &mut opt_c, ck.step, 6);
    assert!(max_param_diff(&vs_full, &vs_c) > 1e-4);
}

#[test]
fn optimizer_state_of_another_model_is_refused() {
    let _rng = rng_lock();
    let dir = tempfile::tempdir().unwrap();
    let vs = nn::VarStore::new(Device::Cpu);
    let _m = toy(&vs.root());
    let opt = Adam::for_var_store(AdamConfig::default(), &vs);
    let path = dir.path().join("c.safetensors");
    Checkpoint::save(&path, "toy", 0, "", &BTreeMap::new(), &opt.state_tensors("optimizer")).unwrap();
    let ck = Checkpoint::load(&path, None).unwrap();
    let other = nn::VarStore::new(Device::Cpu);
    let _l = nn::linear(other.root() / "features" / "conv", 5, 4, Default::default());
    let mut opt2 = Adam::for_var_store(AdamConfig::default(), &other);
    let e = opt2.load_state(&ck, "optimizer").unwrap_err().to_string();
    assert!(
        e.contains("optimizer.features.conv.bias.exp_avg")
            || e.contains("optimizer.features.conv.weight.exp_avg"),
        "{e}"
    );
}

#[test]
fn gradient_norm_clipping_matches_hand_values() {
    // Two parameters with gradients (3, 4) and (12): global norm √(9 + 16 + 144) = 13.
    let a = Tensor::from_slice(&[1.0f32, 2.0]).set_requires_grad(true);
    let b = Tensor::from_slice(&[5.0f32]).set_requires_grad(true);
    let group = ParamGroup {
        name: "all".into(),
        lr_scale: 1.0,
        params: vec![("a".into(), a.shallow_clone()), ("b".into(), b.shallow_clone())],
    };
    let mut opt = Adam::new(AdamConfig::adamw(1e-3, 0.0), vec![group]);
    assert_eq!(opt.grad_norm(), 0.0, "no gradients yet");
    let loss = (&a * Tensor::from_slice(&[3.0f32, 4.0])).sum(Kind::Float) + (&b * 12.0).sum(Kind::Float);
    loss.backward();
    assert!((opt.grad_norm() - 13.0).abs() < 1e-5);
    // Below the threshold nothing changes; above it the gradients scale by max/(norm + 1e-6).
    assert!((opt.clip_grad_norm(20.0) - 13.0).abs() < 1e-5);
    assert_eq!(Vec::<f32>::try_from(a.grad()).unwrap(), vec![3.0, 4.0]);
    let before = opt.clip_grad_norm(0.1);
    assert!((before - 13.0).abs() < 1e-5);
    let coef = 0.1 / (13.0 + 1e-6);
    let ga = Vec::<f32>::try_from(a.grad()).unwrap();
    let gb = Vec::<f32>::try_from(b.grad()).unwrap();
    for (got, want) in ga.iter().chain(&gb).zip([3.0, 4.0, 12.0]) {
        assert!((*got as f64 - want * coef).abs() < 1e-7, "{got} vs {}", want * coef);
    }
    assert!((opt.grad_norm() - 0.1).abs() < 1e-6);
    // A non-finite gradient makes the norm non-finite (the trainers' guard relies on it).
    let _ = a.grad().fill_(f64::NAN);
    assert!(!opt.grad_norm().is_finite());
}

#[test]
fn fresh_gradients_give_the_same_steps_as_accumulated_ones() {
    let _g = rng_lock();
    seed_all(5);
    let (va, vb) = (nn::VarStore::new(Device::Cpu), nn::VarStore::new(Device::Cpu));
    let (ma, mb) = (toy(&va.root()), toy(&vb.root()));
    copy_vars(&va, &vb);
    let cfg = AdamConfig::adamw(1e-2, 0.1);
    let (mut oa, mut ob) = (Adam::for_var_store(cfg, &va), Adam::for_var_store(cfg, &vb));
    for step in 0..5 {
        tch::manual_seed(step_seed(5, step) as i64);
        let la = loss(&ma, step);
        oa.zero_grad();
        la.backward();
        let na = oa.clip_grad_norm(0.5);
        oa.step();
        tch::manual_seed(step_seed(5, step) as i64);
        let lb = loss(&mb, step);
        ob.backward(&lb);
        let nb = ob.clip_grad_norm(0.5);
        ob.step();
        assert_eq!(na, nb, "step {step}: gradient norms");
        assert!(ob.grad_norm() <= 0.5 + 1e-6, "the clipped fresh gradients stay readable after the step");
    }
    assert_eq!(max_param_diff(&va, &vb), 0.0, "bit-identical");
}

#[test]
fn the_grad_scaler_unscales_skips_non_finite_steps_and_adapts_its_scale() {
    let _g = rng_lock();
    seed_all(9);
    // A scaled backward, unscaled, gives the plain gradients, so the step equals an unscaled one.
    let (va, vb) = (nn::VarStore::new(Device::Cpu), nn::VarStore::new(Device::Cpu));
    let (ma, mb) = (toy(&va.root()), toy(&vb.root()));
    copy_vars(&va, &vb);
    let cfg = AdamConfig::adam(1e-2, 0.5, 0.999);
    let (mut oa, mut ob) = (Adam::for_var_store(cfg, &va), Adam::for_var_store(cfg, &vb));
    let mut scaler = md4all_runtime::GradScaler::default();
    (scaler.scale, scaler.growth_interval) = (1024.0, 2);
    for step in 0..2 {
        oa.backward(&loss(&ma, step));
        oa.step();
        ob.backward(&scaler.scale(&loss(&mb, step)));
        assert!(scaler.step(&mut ob), "finite gradients step");
        scaler.update();
    }
    assert!(max_param_diff(&va, &vb) < 1e-6, "{}", max_param_diff(&va, &vb));
    // Two clean iterations at interval 2: the scale doubles and the tracker restarts.
    assert_eq!((scaler.scale, scaler.growth_tracker), (2048.0, 0));
    // An overflowing loss: the step is skipped (parameters unchanged), the scale halves.
    let before: Vec<Tensor> = vb.trainable_variables().iter().map(|t| t.detach().copy()).collect();
    ob.backward(&scaler.scale(&(loss(&mb, 2) * 1e38)));
    assert!(!scaler.step(&mut ob), "an inf gradient is not applied");
    scaler.update();
    assert_eq!((scaler.scale, scaler.growth_tracker), (1024.0, 0));
    for (b, a) in before.iter().zip(vb.trainable_variables()) {
        assert_eq!((b - &a).abs().max().double_value(&[]), 0.0, "a skipped step changes nothing");
    }
    // The next clean step goes through and counts towards growth again.
    ob.backward(&scaler.scale(&loss(&mb, 3)));
    assert!(scaler.step(&mut ob));
    scaler.update();
    assert_eq!(scaler.growth_tracker, 1);
    // The scaler's state round-trips through a checkpoint.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.safetensors");
    Checkpoint::save(&path, "toy", 4, "", &BTreeMap::new(), &scaler.state_tensors("scaler")).unwrap();
    let mut back = md4all_runtime::GradScaler::default();
    back.load_state(&Checkpoint::load(&path, Some("toy")).unwrap(), "scaler").unwrap();
    assert_eq!((back.scale, back.growth_tracker), (1024.0, 1));
}

/// Accumulated micro-batches: the gradient of each loss added in order, then divided by their
/// count, as `loss₁.backward(); loss₂.backward(); grad /= 2` does in PyTorch; a parameter
/// outside one loss keeps the other's gradient.
#[test]
fn accumulated_gradients_are_the_mean_of_the_micro_batches() {
    let vs = nn::VarStore::new(Device::Cpu);
    let w = vs.root().var("w", &[3], nn::Init::Const(1.0));
    let v = vs.root().var("v", &[1], nn::Init::Const(1.0));
    let mut opt = Adam::for_var_store(AdamConfig::default(), &vs);
    let x1 = Tensor::from_slice(&[1.0f32, 2.0, 3.0]);
    let x2 = Tensor::from_slice(&[0.5f32, -1.0, 4.0]);
    opt.backward(&(&w * &x1).sum(Kind::Float));
    opt.backward_add(&((&w * &x2).sum(Kind::Float) + (&v * 3.0).sum(Kind::Float)));
    opt.divide_grads(2.0);
    let grads: BTreeMap<Vec<i64>, Vec<f32>> =
        opt.gradients().iter().map(|g| (g.size(), Vec::<f32>::try_from(g).unwrap())).collect();
    assert_eq!(grads[&vec![3]], [0.75, 0.5, 3.5]);
    assert_eq!(grads[&vec![1]], [1.5]);
}
