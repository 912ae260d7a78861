//! Adam and AdamW over tensors, with per-group learning rates.
//!
//! libtorch's optimizers keep their moments in C++ where tch cannot save them, so a resumed run
//! would restart its moments at zero. Ours keep them as tensors, saved into the checkpoint under
//! `{prefix}.{param}.exp_avg` / `.exp_avg_sq` / `.step`. The update is libtorch's own
//! (`torch/csrc/api/src/optim/adam.cpp`, `adamw.cpp`), so both agree step by step:
//! - Adam: g ← g + wd·p (L2); AdamW: p ← p·(1 − lr·wd) (decoupled);
//! - m ← β₁m + (1 − β₁)g; v ← β₂v + (1 − β₂)g²;
//! - p ← p − lr/(1 − β₁ᵗ) · m / (√v / √(1 − β₂ᵗ) + ε).
use crate::checkpoint::{Checkpoint, CheckpointError};
use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Kind, Tensor};

/// Hyper-parameters of Adam / AdamW.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamConfig {
    /// Base learning rate (the schedule scales it). Default 1e-3, PyTorch's.
    pub lr: f64,
    /// First-moment decay β₁. Default 0.9.
    pub beta1: f64,
    /// Second-moment decay β₂. Default 0.999.
    pub beta2: f64,
    /// Added to the denominator. Default 1e-8.
    pub eps: f64,
    /// Weight decay: L2 on the gradient (Adam) or decoupled (AdamW). Default 0.
    pub weight_decay: f64,
    /// `true` for AdamW's decoupled weight decay. Default false.
    pub decoupled: bool,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0, decoupled: false }
    }
}

impl AdamConfig {
    pub fn adam(lr: f64, beta1: f64, beta2: f64) -> Self {
        Self { lr, beta1, beta2, ..Self::default() }
    }
    pub fn adamw(lr: f64, weight_decay: f64) -> Self {
        Self { lr, weight_decay, decoupled: true, ..Self::default() }
    }
}

/// Parameters that share a learning rate: `lr = base_lr · lr_scale`.
pub struct ParamGroup {
    pub name: String,
    pub lr_scale: f64,
    pub params: Vec<(String, Tensor)>,
}

impl ParamGroup {
    /// The trainable variables of `vs` whose names satisfy `keep`, sorted by name.
    pub fn from_var_store(name: &str, vs: &VarStore, lr_scale: f64, keep: impl Fn(&str) -> bool) -> Self {
        let mut params: Vec<(String, Tensor)> =
            vs.variables().into_iter().filter(|(n, t)| t.requires_grad() && keep(n)).collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        Self { name: name.into(), lr_scale, params }
    }
}

struct ParamState {
    name: String,
    var: Tensor,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    /// Updates this parameter received (PyTorch counts per parameter: one without a gradient
    /// in a step is skipped and its count does not advance).
    step: i64,
}

struct Group {
    name: String,
    lr_scale: f64,
    lr: f64,
    params: Vec<ParamState>,
}

/// Adam or AdamW (see the module docs) over named parameter groups.
pub struct Adam {
    config: AdamConfig,
    groups: Vec<Group>,
    /// Gradients of the last [`Adam::backward`], one per parameter in group order (undefined
    /// where the loss does not reach); None = the parameters' accumulated `.grad`.
    fresh: Option<Vec<Tensor>>,
}

impl Adam {
    pub fn new(config: AdamConfig, groups: Vec<ParamGroup>) -> Self {
        let groups = groups
            .into_iter()
            .map(|g| Group {
                lr: config.lr * g.lr_scale,
                name: g.name,
                lr_scale: g.lr_scale,
                params: g
                    .params
                    .into_iter()
                    .map(|(name, var)| ParamState {
                        exp_avg: var.zeros_like().detach(),
                        exp_avg_sq: var.zeros_like().detach(),
                        name,
                        var,
                        step: 0,
                    })
                    .collect(),
            })
            .collect();
        Self { config, groups, fresh: None }
    }

    /// Backpropagates `loss` into fresh gradients for this optimizer's parameters, the way
    /// PyTorch's `zero_grad(set_to_none=True)` + `backward()` does: nothing is zeroed and nothing
    /// accumulated into `.grad` (two passes over every gradient saved). The next
    /// [`Adam::grad_norm`], [`Adam::clip_grad_norm`] and [`Adam::step`] use them.
    pub fn backward(&mut self, loss: &Tensor) {
        let params: Vec<&Tensor> = self.groups.iter().flat_map(|g| g.params.iter().map(|p| &p.var)).collect();
        self.fresh = Some(Tensor::run_backward(&[loss], &params, false, false));
    }

    /// [`Adam::backward`] of another micro-batch's `loss`, added to the fresh gradients the
    /// previous call left (gradient accumulation: the sum of the micro-batches' gradients, in
    /// their order).
    pub fn backward_add(&mut self, loss: &Tensor) {
        let Some(previous) = self.fresh.take() else {
            return self.backward(loss);
        };
        self.backward(loss);
        let _guard = tch::no_grad_guard();
        let fresh = self.fresh.as_mut().expect("backward sets the fresh gradients");
        for (g, p) in fresh.iter_mut().zip(previous) {
            *g = match (p.defined(), g.defined()) {
                (true, true) => p + &*g,
                (true, false) => p,
                _ => g.shallow_clone(),
            };
        }
    }

    /// Divides every gradient by `k` in place (the mean of `k` accumulated micro-batches; a
    /// true division, as a data-parallel average divides by the ranks).
    pub fn divide_grads(&mut self, k: f64) {
        let _guard = tch::no_grad_guard();
        for g in self.gradients() {
            if g.defined() {
                let _ = g.shallow_clone().g_div_scalar_(k);
            }
        }
    }

    /// Every parameter's gradient in group order (undefined where it has none), sharing the
    /// gradients' memory: writing one writes the gradient the next [`Adam::step`] uses (a
    /// data-parallel average).
    pub fn gradients(&self) -> Vec<Tensor> {
        self.groups
            .iter()
            .flat_map(|g| g.params.iter())
            .enumerate()
            .map(|(i, p)| Self::grad(&self.fresh, i, &p.var))
            .collect()
    }

    /// The gradient of parameter `i` (group order): the fresh one, or the accumulated `.grad`.
    fn grad(fresh: &Option<Vec<Tensor>>, i: usize, var: &Tensor) -> Tensor {
        match fresh {
            Some(g) => g[i].shallow_clone(),
            None => var.grad(),
        }
    }

    /// One group holding every trainable variable of `vs`.
    pub fn for_var_store(config: AdamConfig, vs: &VarStore) -> Self {
        Self::new(config, vec![ParamGroup::from_var_store("all", vs, 1.0, |_| true)])
    }

    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    /// Sets every group's learning rate to `base_lr · lr_scale`.
    pub fn set_lr(&mut self, base_lr: f64) {
        for g in &mut self.groups {
            g.lr = base_lr * g.lr_scale;
        }
    }

    /// Sets β₁ (one-cycle schedules cycle it like SGD momentum).
    pub fn set_beta1(&mut self, beta1: f64) {
        self.config.beta1 = beta1;
    }

    /// `(group name, learning rate)` of every group.
    pub fn lrs(&self) -> Vec<(&str, f64)> {
        self.groups.iter().map(|g| (g.name.as_str(), g.lr)).collect()
    }

    pub fn zero_grad(&mut self) {
        self.fresh = None;
        for p in self.groups.iter_mut().flat_map(|g| g.params.iter_mut()) {
            let mut grad = p.var.grad();
            if grad.defined() {
                let _ = grad.detach_();
                let _ = grad.zero_();
            }
        }
    }

    /// The global L2 norm of all gradients (`torch.nn.utils.clip_grad_norm_`'s total norm);
    /// 0 when no parameter has a gradient. Not finite when any gradient is not.
    pub fn grad_norm(&self) -> f64 {
        let _guard = tch::no_grad_guard();
        // One device sync: the per-parameter norms are stacked, as PyTorch does.
        let norms: Vec<Tensor> = self
            .groups
            .iter()
            .flat_map(|g| g.params.iter())
            .enumerate()
            .map(|(i, p)| Self::grad(&self.fresh, i, &p.var))
            .filter(|g| g.defined())
            .map(|g| g.to_kind(Kind::Float).norm())
            .collect();
        if norms.is_empty() {
            return 0.0;
        }
        Tensor::stack(&norms, 0).norm().double_value(&[])
    }

    /// Scales every gradient by `max_norm / (norm + 1e-6)` when the global norm exceeds
    /// `max_norm`, exactly as `clip_grad_norm_`; returns the norm before clipping.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        let norm = self.grad_norm();
        let coef = max_norm / (norm + 1e-6);
        if coef < 1.0 {
            self.scale_grads(coef);
        }
        norm
    }

    /// Multiplies every gradient by `coef` in place (gradient unscaling, clipping).
    pub fn scale_grads(&mut self, coef: f64) {
        let _guard = tch::no_grad_guard();
        for (i, p) in self.groups.iter().flat_map(|g| g.params.iter()).enumerate() {
            let mut grad = Self::grad(&self.fresh, i, &p.var);
            if grad.defined() {
                let _ = grad.g_mul_scalar_(coef);
            }
        }
    }

    /// Applies one update to every parameter that has a gradient.
    pub fn step(&mut self) {
        let AdamConfig { beta1, beta2, eps, weight_decay, decoupled, .. } = self.config;
        let _guard = tch::no_grad_guard();
        let fresh = self.fresh.take();
        let mut i = 0;
        for g in &mut self.groups {
            let lr = g.lr;
            for p in &mut g.params {
                let grad = Self::grad(&fresh, i, &p.var);
                i += 1;
                if !grad.defined() {
                    continue;
                }
                p.step += 1;
                let bias_correction1 = 1.0 - beta1.powi(p.step as i32);
                let bias_correction2 = 1.0 - beta2.powi(p.step as i32);
                let grad =
                    if weight_decay != 0.0 && !decoupled { &grad + &p.var * weight_decay } else { grad };
                if weight_decay != 0.0 && decoupled {
                    let _ = p.var.g_mul_scalar_(1.0 - lr * weight_decay);
                }
                // In place where libtorch is (m and v as lerps: βm + (1 − β)g = m + (1 − β)(g − m)),
                // so a step allocates two temporaries instead of eight.
                let _ = p.exp_avg.lerp_(&grad, 1.0 - beta1);
                let _ = p.exp_avg_sq.lerp_(&grad.square(), 1.0 - beta2);
                let mut update = p.exp_avg_sq.sqrt();
                let _ = update.g_div_scalar_(bias_correction2.sqrt());
                let _ = update.g_add_scalar_(eps);
                let _ = update.reciprocal_();
                let _ = update.g_mul_(&p.exp_avg);
                let _ = p.var.g_sub_(&(update.g_mul_scalar_(lr / bias_correction1)));
            }
        }
        self.fresh = fresh;
    }

    /// The optimizer state as named tensors for a checkpoint.
    pub fn state_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for p in self.groups.iter().flat_map(|g| g.params.iter()) {
            out.push((format!("{prefix}.{}.exp_avg", p.name), p.exp_avg.shallow_clone()));
            out.push((format!("{prefix}.{}.exp_avg_sq", p.name), p.exp_avg_sq.shallow_clone()));
            out.push((format!("{prefix}.{}.step", p.name), Tensor::from(p.step)));
        }
        out
    }

    /// Restores the state written by [`Adam::state_tensors`]; every tensor is checked first.
    pub fn load_state(&mut self, ck: &Checkpoint, prefix: &str) -> Result<(), CheckpointError> {
        for p in self.groups.iter().flat_map(|g| g.params.iter()) {
            let shape = p.var.size();
            ck.tensor(&format!("{prefix}.{}.exp_avg", p.name), Some(&shape))?;
            ck.tensor(&format!("{prefix}.{}.exp_avg_sq", p.name), Some(&shape))?;
            ck.tensor(&format!("{prefix}.{}.step", p.name), Some(&[]))?;
        }
        let _guard = tch::no_grad_guard();
        for p in self.groups.iter_mut().flat_map(|g| g.params.iter_mut()) {
            let device = p.var.device();
            let kind = p.exp_avg.kind();
            let m = &ck.tensors[&format!("{prefix}.{}.exp_avg", p.name)];
            let v = &ck.tensors[&format!("{prefix}.{}.exp_avg_sq", p.name)];
            p.exp_avg.copy_(&m.to_kind(kind).to_device(device));
            p.exp_avg_sq.copy_(&v.to_kind(kind).to_device(device));
            p.step = ck.tensors[&format!("{prefix}.{}.step", p.name)].to_kind(Kind::Int64).int64_value(&[]);
        }
        Ok(())
    }
}

/// Dynamic loss scaling for fp16 autocast, as `torch.amp.GradScaler` does it: the loss is
/// multiplied by `scale` before backward so small fp16 gradients do not flush to zero; each
/// optimizer's gradients are unscaled before its step, and a step whose gradients hold an inf
/// or NaN is skipped. After the iteration, [`GradScaler::update`] halves the scale if any step
/// was skipped and doubles it after `growth_interval` clean iterations. PyTorch's defaults: scale
/// 2¹⁶, growth 2, backoff 0.5, interval 2000.
#[derive(Debug, Clone, PartialEq)]
pub struct GradScaler {
    pub scale: f64,
    pub growth_factor: f64,
    pub backoff_factor: f64,
    pub growth_interval: u64,
    /// Clean iterations since the scale last changed.
    pub growth_tracker: u64,
    found_inf: bool,
}

impl Default for GradScaler {
    fn default() -> Self {
        Self {
            scale: 65536.0,
            growth_factor: 2.0,
            backoff_factor: 0.5,
            growth_interval: 2000,
            growth_tracker: 0,
            found_inf: false,
        }
    }
}

impl GradScaler {
    /// `loss · scale`, to backpropagate instead of `loss`.
    pub fn scale(&self, loss: &Tensor) -> Tensor {
        loss * self.scale
    }

    /// Unscales `opt`'s gradients and steps it unless one is not finite; returns whether it
    /// stepped. A skipped step leaves the parameters and the moments untouched.
    pub fn step(&mut self, opt: &mut Adam) -> bool {
        opt.scale_grads(1.0 / self.scale);
        if opt.grad_norm().is_finite() {
            opt.step();
            true
        } else {
            self.found_inf = true;
            opt.zero_grad();
            false
        }
    }

    /// Ends an iteration (after every optimizer's [`GradScaler::step`]): backoff on an inf,
    /// growth after `growth_interval` clean iterations.
    pub fn update(&mut self) {
        if std::mem::take(&mut self.found_inf) {
            self.scale *= self.backoff_factor;
            self.growth_tracker = 0;
        } else {
            self.growth_tracker += 1;
            if self.growth_tracker == self.growth_interval {
                self.scale *= self.growth_factor;
                self.growth_tracker = 0;
            }
        }
    }

    /// The scale and the growth tracker, for a checkpoint (an exact resume continues both).
    pub fn state_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        vec![
            (format!("{prefix}.scale"), Tensor::from(self.scale)),
            (format!("{prefix}.growth_tracker"), Tensor::from(self.growth_tracker as i64)),
        ]
    }

    /// Restores the state written by [`GradScaler::state_tensors`].
    pub fn load_state(&mut self, ck: &Checkpoint, prefix: &str) -> Result<(), CheckpointError> {
        let scale = ck.tensor(&format!("{prefix}.scale"), Some(&[]))?.to_kind(Kind::Double).double_value(&[]);
        let tracker =
            ck.tensor(&format!("{prefix}.growth_tracker"), Some(&[]))?.to_kind(Kind::Int64).int64_value(&[]);
        self.scale = scale;
        self.growth_tracker = tracker as u64;
        self.found_inf = false;
        Ok(())
    }
}
