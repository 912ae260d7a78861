//! The whole ForkGAN: two fork generators, six discriminators (translation, reconstruction and
//! refinement, for each domain; n_d independent copies of each under `official`), the domain
//! classifier, their optimizers and history pools, and one training step in the order of
//! docs/design/forkgan.md §4.1: one forward; the generator step with discriminators and
//! classifier frozen; each discriminator kind on pooled, detached fakes; the classifier on
//! detached latents.
//!
//! X is the easy (day-clear) domain, Y the adverse one. Names follow the port: `netG_A` =
//! G_{X→Y} (day→adverse, the translator `translate` uses), `netG_B` = G_{Y→X}.
use crate::config::{AmpUpdate, ClassifierForm, ForkGanConfig, Reduction};
use crate::discriminator::{Discriminator, DomainClassifier};
use crate::generator::Generator;
use crate::losses::{self, CLASSIFIER_LABELS, GENERATOR_LABELS};
use crate::pool::ImagePool;
use md4all_runtime::checkpoint::{named_variables, Checkpoint, CheckpointError};
use md4all_runtime::device::step_seed;
use md4all_runtime::{Adam, AdamConfig, GradScaler, ParamGroup};
use std::collections::BTreeMap;
use std::path::Path;
use tch::nn::{Module, VarStore};
use tch::{Device, Tensor};

/// The checkpoint kind of a ForkGAN run.
pub const KIND: &str = "forkgan";

/// The six discriminators: (name, what it judges). Index 2k and 2k + 1 share kind k's optimizer.
pub const DISCRIMINATORS: [&str; 6] =
    ["netD_A", "netD_B", "netD_rec_B", "netD_rec_A", "netD_rec_fake_B", "netD_rec_fake_A"];
const D_KINDS: [&str; 3] = ["D", "D_rec", "D_rec_fake"];

/// The variable prefix of copy `c` of discriminator `i`: the port's name when there is one copy,
/// else `{name}_{c}` (TF's `{c}_discriminatorA` scopes).
pub fn discriminator_name(i: usize, c: i64, n_d: i64) -> String {
    if n_d == 1 {
        DISCRIMINATORS[i].to_string()
    } else {
        format!("{}_{c}", DISCRIMINATORS[i])
    }
}

/// The losses of one step (weighted, as they enter the totals).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepLosses {
    pub g_total: f64,
    pub g_adv: f64,
    pub cycle: f64,
    pub reconstruction: f64,
    pub perceptual: f64,
    pub classifier_adv: f64,
    pub identity: f64,
    pub change: f64,
    pub saturation: f64,
    pub d_translation: f64,
    pub d_reconstruction: f64,
    pub d_refinement: f64,
    pub classifier: f64,
}

impl StepLosses {
    pub fn named(&self) -> [(&'static str, f64); 13] {
        [
            ("loss/g_total", self.g_total),
            ("loss/g_adv", self.g_adv),
            ("loss/cycle", self.cycle),
            ("loss/reconstruction", self.reconstruction),
            ("loss/perceptual", self.perceptual),
            ("loss/classifier_adv", self.classifier_adv),
            ("loss/identity", self.identity),
            ("loss/change", self.change),
            ("loss/saturation", self.saturation),
            ("loss/d_translation", self.d_translation),
            ("loss/d_reconstruction", self.d_reconstruction),
            ("loss/d_refinement", self.d_refinement),
            ("loss/classifier", self.classifier),
        ]
    }
}

/// The images of one forward, kept for sample grids (first batch element).
pub struct Visuals {
    pub rows: [[Tensor; 4]; 2],
}

pub struct ForkGan {
    pub cfg: ForkGanConfig,
    pub device: Device,
    pub vs_g: VarStore,
    pub vs_d: VarStore,
    pub vs_c: VarStore,
    pub g_xy: Generator,
    pub g_yx: Generator,
    /// d[i]: the n_d copies of discriminator i (of [`DISCRIMINATORS`]).
    pub d: Vec<Vec<Discriminator>>,
    pub c: DomainClassifier,
    opt_g: Adam,
    opt_d: Vec<Adam>,
    opt_c: Adam,
    pools: Vec<ImagePool>,
    /// The loss scaler of fp16 autocast (`cfg.train.amp`); None = fp32.
    scaler: Option<GradScaler>,
    /// Data-parallel training: every optimizer's gradients are averaged over the group's ranks
    /// before its step (docs/design/toolkit.md §5); None alone.
    pub group: Option<md4all_distributed::ProcessGroup>,
}

/// The port's name of a discriminator tensor stored under the names of checkpoints written
/// before our scales took them: `…netD_A.layer0.model.0.weight` (variables and their optimizer
/// moments) is now `…netD_A.layer0.0.weight`. `None` for every other name.
fn port_name(name: &str) -> Option<String> {
    let d = name.find("netD_")?;
    let layer = d + name[d..].find(".layer")? + ".layer".len();
    let digits = name[layer..].bytes().take_while(u8::is_ascii_digit).count();
    let rest = &name[layer + digits..];
    (digits > 0 && rest.starts_with(".model."))
        .then(|| format!("{}{}", &name[..layer + digits], &rest[".model".len()..]))
}

/// `ck` with the old discriminator names replaced by the port's ([`port_name`]), or `None`
/// when it holds none.
fn with_port_names(ck: &Checkpoint) -> Option<Checkpoint> {
    if !ck.tensors.keys().any(|n| port_name(n).is_some()) {
        return None;
    }
    let tensors = ck
        .tensors
        .iter()
        .map(|(n, t)| (port_name(n).unwrap_or_else(|| n.clone()), t.shallow_clone()))
        .collect();
    Some(Checkpoint {
        path: ck.path.clone(),
        kind: ck.kind.clone(),
        step: ck.step,
        config: ck.config.clone(),
        metadata: ck.metadata.clone(),
        tensors,
    })
}

impl ForkGan {
    /// A fresh model (weights drawn from libtorch's generator: seed it first). `cfg` must pass
    /// [`ForkGanConfig::validate`].
    pub fn new(cfg: &ForkGanConfig, device: Device) -> Self {
        let vs_g = VarStore::new(device);
        let vs_d = VarStore::new(device);
        let vs_c = VarStore::new(device);
        let g_xy = Generator::new(&(vs_g.root() / "netG_A"), cfg);
        let g_yx = Generator::new(&(vs_g.root() / "netG_B"), cfg);
        let d = (0..DISCRIMINATORS.len())
            .map(|i| {
                (0..cfg.net.n_d)
                    .map(|c| Discriminator::new(&(vs_d.root() / discriminator_name(i, c, cfg.net.n_d)), cfg))
                    .collect()
            })
            .collect();
        let c = DomainClassifier::new(&(vs_c.root() / "netDC"), cfg);
        let adam = AdamConfig {
            lr: cfg.train.lr,
            beta1: cfg.train.beta1,
            beta2: cfg.train.beta2,
            eps: cfg.train.adam_eps,
            weight_decay: 0.0,
            decoupled: false,
        };
        let opt_g = Adam::for_var_store(adam, &vs_g);
        let opt_d = (0..3)
            .map(|k| {
                // Both domains and every copy of kind k (Adam is per parameter, so one optimizer
                // per kind and copy, as TF has, updates the same way).
                let prefixes: Vec<String> = [2 * k, 2 * k + 1]
                    .iter()
                    .flat_map(|&i| {
                        (0..cfg.net.n_d).map(move |c| format!("{}.", discriminator_name(i, c, cfg.net.n_d)))
                    })
                    .collect();
                let group = ParamGroup::from_var_store(D_KINDS[k], &vs_d, 1.0, |n| {
                    prefixes.iter().any(|p| n.starts_with(p.as_str()))
                });
                Adam::new(adam, vec![group])
            })
            .collect();
        let opt_c = Adam::for_var_store(adam, &vs_c);
        let pools = (0..6).map(|_| ImagePool::new(cfg.train.pool_size)).collect();
        let scaler = cfg.train.amp.then(GradScaler::default);
        Self {
            cfg: cfg.clone(),
            device,
            vs_g,
            vs_d,
            vs_c,
            g_xy,
            g_yx,
            d,
            c,
            opt_g,
            opt_d,
            opt_c,
            pools,
            scaler,
            group: None,
        }
    }

    /// Every variable of the three networks in name order, the same on every rank (what rank 0
    /// broadcasts when data-parallel training starts).
    pub fn variables_in_order(&self) -> Vec<Tensor> {
        [&self.vs_g, &self.vs_d, &self.vs_c]
            .iter()
            .flat_map(|vs| md4all_runtime::checkpoint::named_variables(vs).into_iter().map(|(_, t)| t))
            .collect()
    }

    /// Trainable parameters per network, for `forkgan info --model`.
    pub fn parameter_counts(&self) -> BTreeMap<String, i64> {
        let mut counts = BTreeMap::new();
        for vs in [&self.vs_g, &self.vs_d, &self.vs_c] {
            for (name, t) in vs.variables() {
                let net = name.split('.').next().unwrap_or("").to_string();
                let part = match name.split('.').nth(1) {
                    Some(p @ ("model_enc" | "model_rec" | "model_dec")) if net.starts_with("netG") => {
                        format!("{net}.{p}")
                    }
                    _ => net,
                };
                *counts.entry(part).or_insert(0) += t.numel() as i64;
            }
        }
        counts
    }

    fn set_lr(&mut self, lr: f64) {
        self.opt_g.set_lr(lr);
        for o in &mut self.opt_d {
            o.set_lr(lr);
        }
        self.opt_c.set_lr(lr);
    }

    /// One training step on day images `x` and adverse images `y` (both [B, 3, H, W] in
    /// [−1, 1]) at learning rate `lr`. All randomness is drawn after reseeding with the step's seed.
    pub fn train_step(&mut self, x: &Tensor, y: &Tensor, step: u64, lr: f64) -> (StepLosses, Visuals) {
        assert!(self.group.is_none(), "a data-parallel step can fail: use try_train_step");
        self.try_train_step(x, y, step, lr).expect("a step of one process does not fail")
    }

    /// [`ForkGan::train_step`], which fails only when averaging the gradients over the ranks
    /// fails (a rank that died or hangs).
    pub fn try_train_step(
        &mut self,
        x: &Tensor,
        y: &Tensor,
        step: u64,
        lr: f64,
    ) -> Result<(StepLosses, Visuals), md4all_distributed::DistError> {
        let cfg = self.cfg.clone();
        tch::manual_seed(step_seed(cfg.seed, step) as i64);
        self.set_lr(lr);
        let amp = self.scaler.is_some();
        self.vs_d.freeze();
        self.vs_c.freeze();
        let pass = tch::autocast(amp, || self.generator_pass(x, y));
        let GeneratorPass {
            fake_y,
            fake_x,
            rec_x,
            rec_y,
            cyc_x,
            cyc_y,
            refine_x,
            refine_y,
            latents: [l_x, l_y, lt_x, lt_y],
            g_adv,
            cycle,
            reconstruction,
            perceptual,
            classifier_adv,
            identity,
            change,
            saturation,
            g_total,
        } = pass;
        let fakes = [&fake_y, &fake_x, &rec_y, &rec_x, &refine_y, &refine_x];
        let scales = cfg.loss.disc_scale_reduction;
        self.opt_g.zero_grad();
        backward_step(
            &mut self.scaler,
            cfg.train.amp_update,
            &mut self.opt_g,
            &g_total,
            self.group.as_ref(),
        )?;
        self.vs_d.unfreeze();
        self.vs_c.unfreeze();

        // Discriminator steps on pooled, detached fakes; reals are (y, x, y, x, y, x).
        let reals = [y, x, y, x, y, x];
        let mut d_losses = [0.0f64; 3];
        for (k, d_loss) in d_losses.iter_mut().enumerate() {
            let mut loss = Tensor::zeros([], (tch::Kind::Float, self.device));
            for i in [2 * k, 2 * k + 1] {
                // One pool per kind and domain, shared by the kind's copies (one draw feeds all).
                let pooled = self.pools[i].query(&fakes[i].detach(), cfg.seed, step, i as u64 + 1);
                for d in &self.d[i] {
                    loss += tch::autocast(amp, || {
                        losses::discriminator_loss_over(&d.forward(reals[i]), &d.forward(&pooled), scales)
                    });
                }
            }
            self.opt_d[k].zero_grad();
            backward_step(
                &mut self.scaler,
                cfg.train.amp_update,
                &mut self.opt_d[k],
                &loss,
                self.group.as_ref(),
            )?;
            *d_loss = loss.double_value(&[]);
        }

        // Classifier step on detached latents.
        let classifier = tch::autocast(amp, || {
            let logits = [&l_x, &l_y, &lt_x, &lt_y].map(|z| self.c.forward(&z.detach()));
            let logits = [&logits[0], &logits[1], &logits[2], &logits[3]];
            match cfg.net.classifier {
                ClassifierForm::Port => losses::domain_loss(logits, CLASSIFIER_LABELS),
                ClassifierForm::Tf => losses::tf_classifier_loss(logits),
            }
        });
        self.opt_c.zero_grad();
        backward_step(
            &mut self.scaler,
            cfg.train.amp_update,
            &mut self.opt_c,
            &classifier,
            self.group.as_ref(),
        )?;
        if let Some(scaler) = self.scaler.as_mut().filter(|_| cfg.train.amp_update == AmpUpdate::PerIteration)
        {
            scaler.update();
        }

        let v = |t: &Tensor| t.get(0).detach().shallow_clone();
        let visuals = Visuals {
            rows: [[v(x), v(&fake_y), v(&rec_x), v(&cyc_x)], [v(y), v(&fake_x), v(&rec_y), v(&cyc_y)]],
        };
        let s = |t: &Tensor| t.double_value(&[]);
        let losses = StepLosses {
            g_total: s(&g_total),
            g_adv: s(&g_adv),
            cycle: s(&cycle),
            reconstruction: s(&reconstruction),
            perceptual: s(&perceptual),
            classifier_adv: s(&classifier_adv),
            identity: s(&identity),
            change: s(&change),
            saturation: s(&saturation),
            d_translation: d_losses[0],
            d_reconstruction: d_losses[1],
            d_refinement: d_losses[2],
            classifier: s(&classifier),
        };
        Ok((losses, visuals))
    }

    /// Starts both residual translations at the tone match between the domains' per-channel
    /// atanh statistics ([mean, std] of day `x`, adverse `y`). No-op without `translation_residual`.
    pub fn init_tone_match(&self, x: [[f64; 3]; 2], y: [[f64; 3]; 2]) {
        self.g_xy.set_tone_match(x, y);
        self.g_yx.set_tone_match(y, x);
    }

    /// The generators' adversarial loss over the six fakes (translations, reconstructions,
    /// refinements): each kind's two domains summed (port) or averaged (TF), summed over the
    /// discriminator copies and kinds (docs/design/forkgan.md §3.2).
    fn generator_adversarial(&self, fakes: &[&Tensor; 6]) -> Tensor {
        let (scales, domain_half) =
            (self.cfg.loss.disc_scale_reduction, self.cfg.loss.adv_domain_reduction == Reduction::Mean);
        fakes
            .iter()
            .zip(&self.d)
            .flat_map(|(f, copies)| {
                copies.iter().map(move |d| {
                    let t = losses::lsgan_real_over(&d.forward(f), scales);
                    if domain_half {
                        t * 0.5
                    } else {
                        t
                    }
                })
            })
            .sum()
    }

    /// The generators' loss against the domain classifier on the latents `[x, y, x̃, ỹ]` (the
    /// port's four-way labels, or TF's form), before its weight.
    fn classifier_adversarial(&self, latents: [&Tensor; 4]) -> Tensor {
        let [l_x, l_y, lt_x, lt_y] = latents;
        match self.cfg.net.classifier {
            ClassifierForm::Port => {
                let logits = [l_x, l_y, lt_x, lt_y].map(|z| self.c.forward(z));
                losses::domain_loss([&logits[0], &logits[1], &logits[2], &logits[3]], GENERATOR_LABELS)
            }
            ClassifierForm::Tf => {
                losses::tf_generator_classifier_loss(&self.c.forward(lt_x), &self.c.forward(lt_y))
            }
        }
    }

    /// The generator side of a step: both directions' translations, reconstructions, cycles and
    /// refinements, and the generator losses (weighted). Runs under autocast with `cfg.train.amp`.
    fn generator_pass(&self, x: &Tensor, y: &Tensor) -> GeneratorPass {
        let cfg = &self.cfg;
        // Forward, both directions. The reconstruction decoders also return their input latent,
        // noisy with TF's `noise_branch = "reconstruction"` (what TF's losses read).
        // Every output is kept before its tanh too, for the saturation guard.
        let z_x = self.g_xy.encoder.forward(x);
        let (a_fake_y, tone_y) = self.g_xy.translation_pre(x, &z_x, true);
        let fake_y = a_fake_y.tanh();
        let (zn_x, a_rec_x) = self.g_xy.reconstruction.pre_tanh(&z_x, true);
        let z_y = self.g_yx.encoder.forward(y);
        let (a_fake_x, tone_x) = self.g_yx.translation_pre(y, &z_y, true);
        let fake_x = a_fake_x.tanh();
        let (zn_y, a_rec_y) = self.g_yx.reconstruction.pre_tanh(&z_y, true);
        let zt_x = self.g_yx.encoder.forward(&fake_y);
        let (a_cyc_x, _) = self.g_yx.translation_pre(&fake_y, &zt_x, true);
        let (ztn_x, a_refine_y) = self.g_yx.reconstruction.pre_tanh(&zt_x, true);
        let zt_y = self.g_xy.encoder.forward(&fake_x);
        let (a_cyc_y, _) = self.g_xy.translation_pre(&fake_x, &zt_y, true);
        let (ztn_y, a_refine_x) = self.g_xy.reconstruction.pre_tanh(&zt_y, true);
        let pre = [&a_fake_y, &a_fake_x, &a_rec_x, &a_rec_y, &a_cyc_x, &a_cyc_y, &a_refine_y, &a_refine_x];
        let [rec_x, rec_y, cyc_x, cyc_y, refine_y, refine_x] =
            [&a_rec_x, &a_rec_y, &a_cyc_x, &a_cyc_y, &a_refine_y, &a_refine_x].map(|a| a.tanh());
        // The latents the perceptual loss and the classifier see: clean (port) or z ⊕ ν (TF).
        let [l_x, l_y, lt_x, lt_y] =
            if cfg.loss.losses_on_noisy_latent { [zn_x, zn_y, ztn_x, ztn_y] } else { [z_x, z_y, zt_x, zt_y] };

        // The generator losses (the caller froze the discriminators and the classifier).
        let fakes = [&fake_y, &fake_x, &rec_y, &rec_x, &refine_y, &refine_x];
        let g_adv = self.generator_adversarial(&fakes);
        let cycle = (losses::l1(&cyc_x, x) + losses::l1(&cyc_y, y)) * cfg.loss.lambda_cycle;
        let reconstruction = (losses::l1(&rec_x, x) + losses::l1(&rec_y, y)) * cfg.loss.lambda_rec;
        let perceptual = (losses::perceptual_loss(&l_x, &lt_x) + losses::perceptual_loss(&l_y, &lt_y))
            * cfg.loss.lambda_perc;
        let classifier_adv = self.classifier_adversarial([&l_x, &l_y, &lt_x, &lt_y]) * cfg.loss.lambda_cls;
        let identity = if cfg.loss.lambda_identity > 0.0 {
            (losses::l1(&self.g_xy.translation_of(y, &self.g_xy.encoder.forward(y), true), y)
                + losses::l1(&self.g_yx.translation_of(x, &self.g_yx.encoder.forward(x), true), x))
                * (cfg.loss.lambda_identity * cfg.loss.lambda_cycle)
        } else {
            Tensor::zeros([], (tch::Kind::Float, self.device))
        };
        let change = match (&tone_y, &tone_x) {
            (Some(ty), Some(tx)) if cfg.loss.lambda_change > 0.0 => {
                (losses::l1(&fake_y, ty) + losses::l1(&fake_x, tx)) * cfg.loss.lambda_change
            }
            _ => Tensor::zeros([], (tch::Kind::Float, self.device)),
        };
        let saturation = if cfg.loss.lambda_saturation > 0.0 {
            pre.iter().map(|a| losses::saturation(a)).sum::<Tensor>() * cfg.loss.lambda_saturation
        } else {
            Tensor::zeros([], (tch::Kind::Float, self.device))
        };
        let g_total = &g_adv
            + &cycle
            + &reconstruction
            + &perceptual
            + &classifier_adv
            + &identity
            + &change
            + &saturation;
        GeneratorPass {
            fake_y,
            fake_x,
            rec_x,
            rec_y,
            cyc_x,
            cyc_y,
            refine_x,
            refine_y,
            latents: [l_x, l_y, lt_x, lt_y],
            g_adv,
            cycle,
            reconstruction,
            perceptual,
            classifier_adv,
            identity,
            change,
            saturation,
            g_total,
        }
    }

    /// Every tensor a checkpoint holds: weights, optimizer moments, pools.
    fn state(&self) -> Vec<(String, Tensor)> {
        let mut t = named_variables(&self.vs_g);
        t.extend(named_variables(&self.vs_d));
        t.extend(named_variables(&self.vs_c));
        t.extend(self.opt_g.state_tensors("optimizer.G"));
        for (k, o) in self.opt_d.iter().enumerate() {
            t.extend(o.state_tensors(&format!("optimizer.{}", D_KINDS[k])));
        }
        t.extend(self.opt_c.state_tensors("optimizer.DC"));
        if let Some(scaler) = &self.scaler {
            t.extend(scaler.state_tensors("scaler"));
        }
        for (i, p) in self.pools.iter().enumerate() {
            for (j, img) in p.images.iter().enumerate() {
                t.push((format!("pool.{}.{j:03}", DISCRIMINATORS[i]), img.shallow_clone()));
            }
        }
        t
    }

    /// Saves after `step` steps (atomic write), with the resolved config and `metadata`.
    pub fn save(
        &self,
        path: &Path,
        step: u64,
        metadata: &BTreeMap<String, String>,
    ) -> Result<(), CheckpointError> {
        let config = toml::to_string(&self.cfg).expect("the config serializes");
        Checkpoint::save(path, KIND, step, &config, metadata, &self.state())
    }

    /// Restores weights, optimizer state and pools from a checkpoint of the same architecture.
    pub fn load(&mut self, ck: &Checkpoint) -> Result<(), CheckpointError> {
        let renamed = with_port_names(ck);
        let ck = renamed.as_ref().unwrap_or(ck);
        ck.load_into(&self.vs_g)?;
        ck.load_into(&self.vs_d)?;
        ck.load_into(&self.vs_c)?;
        self.opt_g.load_state(ck, "optimizer.G")?;
        for (k, o) in self.opt_d.iter_mut().enumerate() {
            o.load_state(ck, &format!("optimizer.{}", D_KINDS[k]))?;
        }
        self.opt_c.load_state(ck, "optimizer.DC")?;
        if let Some(scaler) = &mut self.scaler {
            scaler.load_state(ck, "scaler")?;
        }
        for (i, p) in self.pools.iter_mut().enumerate() {
            let prefix = format!("pool.{}.", DISCRIMINATORS[i]);
            p.images = ck
                .tensors
                .iter()
                .filter(|(n, _)| n.starts_with(&prefix))
                .map(|(_, t)| t.to_device(self.device))
                .collect();
        }
        Ok(())
    }

    /// Loads only the weights (`--init-from`: fine-tune a pre-trained translator with fresh
    /// optimizers and pools).
    pub fn load_weights(&mut self, ck: &Checkpoint) -> Result<(), CheckpointError> {
        let renamed = with_port_names(ck);
        let ck = renamed.as_ref().unwrap_or(ck);
        ck.load_into(&self.vs_g)?;
        ck.load_into(&self.vs_d)?;
        ck.load_into(&self.vs_c)
    }
}

/// The tensors of [`ForkGan::generator_pass`].
struct GeneratorPass {
    fake_y: Tensor,
    fake_x: Tensor,
    rec_x: Tensor,
    rec_y: Tensor,
    cyc_x: Tensor,
    cyc_y: Tensor,
    refine_x: Tensor,
    refine_y: Tensor,
    /// What the perceptual loss and the classifier see: l_x, l_y, lt_x, lt_y.
    latents: [Tensor; 4],
    g_adv: Tensor,
    cycle: Tensor,
    reconstruction: Tensor,
    perceptual: Tensor,
    classifier_adv: Tensor,
    identity: Tensor,
    change: Tensor,
    saturation: Tensor,
    g_total: Tensor,
}

/// Backward and step: plain in fp32; under autocast the scaled loss, and the step skipped when
/// the unscaled gradients are not finite; with [`AmpUpdate::PerOptimizer`] the scale updates right
/// after the step, as the port's `scaler.update()` after each of its optimizers. With a process
/// group the gradients are averaged over its ranks between the backward and the step, as
/// DistributedDataParallel does during the backward (scaled ones under autocast, so a rank with
/// an overflow makes every rank skip the step).
fn backward_step(
    scaler: &mut Option<GradScaler>,
    update: AmpUpdate,
    opt: &mut Adam,
    loss: &Tensor,
    group: Option<&md4all_distributed::ProcessGroup>,
) -> Result<(), md4all_distributed::DistError> {
    match scaler {
        Some(s) => s.scale(loss).backward(),
        None => loss.backward(),
    }
    if let Some(g) = group {
        g.average_gradient_tensors(&opt.gradients(), md4all_distributed::DEFAULT_BUCKET_BYTES)?;
    }
    match scaler {
        Some(s) => {
            s.step(opt);
            if update == AmpUpdate::PerOptimizer {
                s.update();
            }
        }
        None => opt.step(),
    }
    Ok(())
}

/// The config a checkpoint was trained with.
pub fn checkpoint_config(ck: &Checkpoint) -> Result<ForkGanConfig, CheckpointError> {
    ck.config()
}

/// The day→adverse translator of a checkpoint, ready for inference.
pub struct Translator {
    pub cfg: ForkGanConfig,
    /// The adverse condition it translates into (from the checkpoint's metadata).
    pub domain: Option<md4all_dataset::Condition>,
    pub generator: Generator,
    pub device: Device,
    _vs: VarStore,
}

impl Translator {
    pub fn load(path: &Path, device: Device) -> Result<Self, CheckpointError> {
        let ck = Checkpoint::load(path, Some(KIND))?;
        let cfg = checkpoint_config(&ck)?;
        cfg.validate().map_err(|cause| CheckpointError::Metadata {
            path: path.to_path_buf(),
            key: "config".into(),
            cause: format!("{cause:#}"),
        })?;
        let vs = VarStore::new(device);
        let generator = Generator::new(&(vs.root() / "netG_A"), &cfg);
        ck.load_into(&vs)?;
        let domain = ck.metadata.get("domain").and_then(|d| d.parse().ok());
        Ok(Self { cfg, domain, generator, device, _vs: vs })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    /// The scale each of one iteration's five optimizer steps multiplied its loss by, the scale
    /// and growth tracker after it, when the second step's gradient is infinite.
    fn iteration(update: AmpUpdate) -> (Vec<f64>, f64, u64) {
        let vs = VarStore::new(Device::Cpu);
        let w = vs.root().ones("w", &[2]);
        let groups = vec![ParamGroup::from_var_store("g", &vs, 1.0, |_| true)];
        let mut opt = Adam::new(AdamConfig::adam(1e-3, 0.5, 0.999), groups);
        let mut s = GradScaler::default();
        (s.scale, s.growth_interval) = (1024.0, 3);
        let mut scaler = Some(s);
        let mut seen = Vec::new();
        for k in 0..5 {
            opt.zero_grad();
            let loss = if k == 1 { (&w * f64::INFINITY).sum(Kind::Float) } else { w.sum(Kind::Float) };
            seen.push(scaler.as_ref().unwrap().scale);
            backward_step(&mut scaler, update, &mut opt, &loss, None).unwrap();
        }
        let mut s = scaler.unwrap();
        if update == AmpUpdate::PerIteration {
            s.update();
        }
        (seen, s.scale, s.growth_tracker)
    }

    /// The port calls `scaler.update()` after each of its five `scaler.step`s
    /// (`fork_gan_model.py`, `optimize_parameters`): the inf of step 2 halves the scale for steps
    /// 3–5, whose three clean updates then reach the growth interval (3) and double it again.
    #[test]
    fn the_ports_scaler_updates_after_every_optimizer_step() {
        assert_eq!(
            iteration(AmpUpdate::PerOptimizer),
            (vec![1024.0, 1024.0, 512.0, 512.0, 512.0], 1024.0, 0)
        );
        // Once per iteration: every step at 1024, then one backoff for the inf.
        assert_eq!(iteration(AmpUpdate::PerIteration), (vec![1024.0; 5], 512.0, 0));
    }
}
