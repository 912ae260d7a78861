//! `md4all-depth train`: one trainer for the baseline (Monodepth2 + weak velocity supervision),
//! md4all-AD and md4all-DD (docs/design/depth.md §2, §3.1–§3.4) — Adam with a depth and a pose
//! group, StepLR at epoch ends — and for supervised AdaBins and supervised md4all-AD (§3.5, §3.6) —
//! AdamW with an encoder and a decoder group, one-cycle per iteration, gradient clipping. Both
//! share the loader with the mixer, the loop, logs, depth grids, checkpoints and exact resume.
use crate::adabins::AdaBins;
use crate::config::{
    DepthConfig, DisparityUpsampling, FlipMode, Method, TeacherBatchNorm, TeacherNormalization,
};
use crate::geometry::{
    disp_to_depth, forward_cosine, intrinsics_matrix, median_flow, rotation_degrees, warp_with_grid,
};
use crate::losses::{
    bin_chamfer, day_distillation, min_reprojection, photometric, silog, smoothness, velocity,
};
use crate::model::{self, DepthNet, LoadedDepthNet, PoseNet, DEPTH_PREFIX, KIND, POSE_PREFIX};
use anyhow::{bail, Context};
use md4all_dataset::loader::{Batch, HostBatch, Loader, LoaderConfig};
use md4all_dataset::manifest::Manifest;
use md4all_dataset::mix::Mixer;
use md4all_dataset::rng::{Purpose, SampleRng};
use md4all_dataset::translations::{attach, TranslationSource};
use md4all_runtime::checkpoint::{named_variables, Checkpoint};
use md4all_runtime::images::{colorize_depth, grid, tensor_to_rgb};
use md4all_runtime::train_loop::{
    check_same_config, ensure_finite, read_resumed, run_steps, Every, Span, Steps,
};
use md4all_runtime::{Adam, AdamConfig, LrSchedule, ParamGroup, RunDir};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

/// Reads the training manifest and attaches the translations the config names, keeping only the
/// conditions the mixer may pick.
pub fn training_manifest(cfg: &DepthConfig) -> anyhow::Result<Manifest> {
    let path = &cfg.data.train;
    let mut manifest =
        Manifest::read(path).with_context(|| format!("training manifest {}", path.display()))?;
    let conditions = &cfg.train.conditions;
    let before = manifest.samples.len();
    manifest.samples.retain(|s| conditions.contains(&s.condition));
    if manifest.samples.is_empty() {
        bail!(
            "{}: none of its {before} samples is of the conditions the run trains on ({:?})",
            path.display(),
            conditions.iter().map(|c| c.to_string()).collect::<Vec<_>>()
        );
    }
    let keep_embedded = cfg.data.translations.iter().any(|t| t == "oracle");
    if !keep_embedded {
        for s in &mut manifest.samples {
            s.translations.clear();
        }
    }
    let sources: Vec<TranslationSource> = cfg
        .data
        .translations
        .iter()
        .filter(|t| *t != "oracle")
        .map(|t| TranslationSource::parse(t))
        .collect::<Result<_, _>>()?;
    if !sources.is_empty() {
        let report = attach(&mut manifest, &sources)?;
        tracing::info!("translations: {}", report.summary());
    }
    let allowed = &cfg.train.mix_conditions;
    for s in &mut manifest.samples {
        s.translations.retain(|c, _| allowed.contains(c));
    }
    if cfg.train.mixes() {
        let with = manifest.samples.iter().filter(|s| !s.translations.is_empty()).count();
        if with == 0 {
            bail!(
                "{} needs translations of {:?} for its training samples: pass --translations (a \
                 `forkgan translate` output, COND=FOLDER, or `oracle` for the translations the manifest embeds)",
                cfg.train.method.name(),
                allowed.iter().map(|c| c.to_string()).collect::<Vec<_>>()
            );
        }
    }
    if !cfg.train.mixes() {
        for s in &mut manifest.samples {
            s.translations.clear();
        }
    }
    Ok(manifest)
}

/// The loader of a training run.
pub fn loader_config(cfg: &DepthConfig) -> LoaderConfig {
    let t = &cfg.train;
    LoaderConfig {
        height: t.height,
        width: t.width,
        batch_size: t.batch_size,
        neighbours: !matches!(t.method, Method::Dd | Method::Supervised),
        depth: t.method.supervised(),
        jitter: t.jitter,
        // md4all's flip happens in the trainer, once per batch (`DepthTrainer::flips`).
        flip_probability: if t.flip == FlipMode::Sample { t.flip_probability } else { 0.0 },
        intrinsics_scaling: t.intrinsics_scaling,
        noise: t.noise,
        arithmetic: t.pixel_arithmetic,
        mix: t.mixes().then_some(Mixer { probability: t.mix_probability }),
        normalization: t.input_normalization(),
        shuffle: true,
        drop_last: t.drop_last,
        repeat: t.epoch_repeat.max(1),
        workers: t.workers,
        reduction: t.reduction,
        ..LoaderConfig::default()
    }
}

/// The losses of one step, by name.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Losses {
    pub total: f64,
    pub photometric: f64,
    pub smoothness: f64,
    pub velocity: f64,
    pub distillation: f64,
    /// Supervised: SILog and the bin-centre chamfer.
    pub silog: f64,
    pub chamfer: f64,
    /// Share of pixels whose minimum is an identity term (the automask).
    pub automask: f64,
    /// Mean predicted translation norm to the neighbours (m) and the target's.
    pub translation_norm: f64,
    pub translation_target: f64,
    /// Median over the key pixels of how far the predicted depth and pose move them into each
    /// neighbour (pixels, full resolution; the mean of the two neighbours' medians).
    pub median_flow_px: f64,
    /// Mean predicted rotation angle to the neighbours (degrees): rotation moves pixels whatever
    /// their depth, so it can stand in for the translation the depth should explain.
    pub rotation_deg: f64,
    /// Mean cosine between the predicted translation and the optical axis, signed so that a
    /// camera driving forward gives 1 (+z into the previous frame, −z into the next), sideways 0
    /// and backwards −1: the velocity term fixes the length only, not where it points.
    pub translation_forward_cos: f64,
}

impl Losses {
    /// The scalars a run of `method` logs (the terms it has).
    pub fn named(&self, method: Method) -> Vec<(&'static str, f64)> {
        match method {
            Method::Supervised => {
                vec![("loss/total", self.total), ("loss/silog", self.silog), ("loss/chamfer", self.chamfer)]
            }
            Method::Dd => vec![("loss/total", self.total), ("loss/distillation", self.distillation)],
            Method::Baseline | Method::Ad => vec![
                ("loss/total", self.total),
                ("loss/photometric", self.photometric),
                ("loss/smoothness", self.smoothness),
                ("loss/velocity", self.velocity),
                ("train/automask_share", self.automask),
                ("train/translation_norm", self.translation_norm),
                ("train/translation_target", self.translation_target),
                ("train/median_flow_px", self.median_flow_px),
                ("train/rotation_deg", self.rotation_deg),
                ("train/translation_forward_cos", self.translation_forward_cos),
            ],
        }
    }
}

/// What one forward pass produced, for logging and grids.
pub struct StepOutput {
    pub loss: Tensor,
    pub losses: Losses,
    /// Full-resolution depth [B, 1, H, W], and what it is compared with: the teacher's depth
    /// (DD) or the ground truth (supervised).
    pub depth: Tensor,
    pub reference_depth: Option<Tensor>,
}

impl StepOutput {
    /// One output of a step's micro-batches: the mean of their losses (equal sizes), their depths
    /// in batch order.
    fn merge(mut outs: Vec<StepOutput>) -> StepOutput {
        if outs.len() == 1 {
            return outs.remove(0);
        }
        let n = outs.len() as f64;
        let mean = |f: fn(&Losses) -> f64| outs.iter().map(|o| f(&o.losses)).sum::<f64>() / n;
        let losses = Losses {
            total: mean(|l| l.total),
            photometric: mean(|l| l.photometric),
            smoothness: mean(|l| l.smoothness),
            velocity: mean(|l| l.velocity),
            distillation: mean(|l| l.distillation),
            silog: mean(|l| l.silog),
            chamfer: mean(|l| l.chamfer),
            automask: mean(|l| l.automask),
            translation_norm: mean(|l| l.translation_norm),
            translation_target: mean(|l| l.translation_target),
            median_flow_px: mean(|l| l.median_flow_px),
            rotation_deg: mean(|l| l.rotation_deg),
            translation_forward_cos: mean(|l| l.translation_forward_cos),
        };
        let losses_t: Vec<Tensor> = outs.iter().map(|o| o.loss.detach()).collect();
        let depth: Vec<Tensor> = outs.iter().map(|o| o.depth.shallow_clone()).collect();
        let reference: Option<Vec<Tensor>> =
            outs.iter().map(|o| o.reference_depth.as_ref().map(Tensor::shallow_clone)).collect();
        StepOutput {
            loss: Tensor::stack(&losses_t, 0).mean(tch::Kind::Float),
            losses,
            depth: Tensor::cat(&depth, 0),
            reference_depth: reference.map(|r| Tensor::cat(&r, 0)),
        }
    }
}

/// The trained networks of a run.
#[allow(clippy::large_enum_variant)] // one per run: the size does not matter
pub enum Networks {
    /// Baseline, AD, DD. The pose net is None in DD, where no loss uses it
    /// (docs/design/depth.md §6.6); the teacher is DD's.
    SelfSupervised { depth: DepthNet, pose: Option<PoseNet>, teacher: Option<LoadedDepthNet> },
    /// AdaBins (supervised, supervised md4all-AD).
    Supervised(AdaBins),
}

/// The networks and the optimizer of a run.
pub struct DepthTrainer {
    pub cfg: DepthConfig,
    pub vs: VarStore,
    pub nets: Networks,
    pub opt: Adam,
    pub device: Device,
    /// Data-parallel training: the process group whose ranks average their gradients every step
    /// (docs/design/toolkit.md §5); None alone.
    pub group: Option<md4all_distributed::ProcessGroup>,
    /// Seconds spent averaging gradients across the ranks so far.
    pub allreduce_seconds: f64,
}

impl DepthTrainer {
    pub fn new(cfg: &DepthConfig, device: Device) -> anyhow::Result<Self> {
        cfg.validate()?;
        if cfg.train.method.supervised() {
            return Self::supervised(cfg, device);
        }
        let vs = VarStore::new(device);
        let depth = DepthNet::new(&(vs.root() / DEPTH_PREFIX), &cfg.model)?;
        let pose = (cfg.train.method != Method::Dd)
            .then(|| PoseNet::new(&(vs.root() / POSE_PREFIX), &cfg.model))
            .transpose()?;
        if let Some(w) = &cfg.data.encoder_weights {
            let n = model::load_torchvision_encoder(w, &vs, &format!("{DEPTH_PREFIX}.encoder.encoder"))?;
            if pose.is_some() {
                model::load_torchvision_encoder(w, &vs, &format!("{POSE_PREFIX}.encoder.encoder"))?;
            }
            tracing::info!("encoders initialised from {} ({n} tensors)", w.display());
        }
        let teacher = match (cfg.train.method, &cfg.data.teacher) {
            (Method::Dd, Some(p)) => {
                let mut t =
                    LoadedDepthNet::load(p, device).with_context(|| format!("teacher {}", p.display()))?;
                if t.net.monodepth().is_none() {
                    bail!(
                        "teacher {}: a {} model; md4all-DD distils a self-supervised baseline",
                        p.display(),
                        t.config.train.method.name()
                    );
                }
                t.vs.freeze();
                Some(t)
            }
            (Method::Dd, None) => bail!(
                "md4all-DD needs a frozen baseline: pass --teacher CHECKPOINT (or a baseline run folder)"
            ),
            _ => None,
        };
        let groups = vec![
            ParamGroup::from_var_store("depth", &vs, 1.0, |n| n.starts_with(DEPTH_PREFIX)),
            ParamGroup::from_var_store("pose", &vs, 1.0, |n| n.starts_with(POSE_PREFIX)),
        ];
        let opt = Adam::new(AdamConfig::adam(cfg.train.lr, 0.9, 0.999), groups);
        let nets = Networks::SelfSupervised { depth, pose, teacher };
        Ok(Self { cfg: cfg.clone(), vs, nets, opt, device, group: None, allreduce_seconds: 0.0 })
    }

    /// AdaBins with AdamW over an encoder group (lr × `encoder_lr_factor`, docs/design/depth.md
    /// §6.3) and a group of everything else.
    fn supervised(cfg: &DepthConfig, device: Device) -> anyhow::Result<Self> {
        let vs = VarStore::new(device);
        let net = AdaBins::new(&vs.root(), &cfg.model.adabins)?;
        if let Some(w) = &cfg.data.encoder_weights {
            let n = model::load_torchvision_encoder(w, &vs, "encoder")?;
            tracing::info!("encoder initialised from {} ({n} tensors)", w.display());
        }
        let st = &cfg.train.supervised;
        let groups = vec![
            ParamGroup::from_var_store("encoder", &vs, st.encoder_lr_factor, |n| n.starts_with("encoder.")),
            ParamGroup::from_var_store("decoder", &vs, 1.0, |n| !n.starts_with("encoder.")),
        ];
        let mut opt = Adam::new(AdamConfig::adamw(cfg.train.lr, st.weight_decay), groups);
        opt.set_beta1(st.max_momentum);
        Ok(Self {
            cfg: cfg.clone(),
            vs,
            nets: Networks::Supervised(net),
            opt,
            device,
            group: None,
            allreduce_seconds: 0.0,
        })
    }

    /// AdaBins' forward pass and losses: L = SILog + w·chamfer against the batch's sparse ground
    /// truth (always the easy sample's, also when the input is a translation).
    fn supervised_forward(&self, net: &AdaBins, batch: &Batch) -> anyhow::Result<StepOutput> {
        let dev = self.device;
        let lc = &self.cfg.loss.supervised;
        let min_depth = self.cfg.model.adabins.min_depth;
        let gt = batch.depth.as_ref().context("supervised training needs the samples' depth ground truth")?;
        let gt = gt.to_device(dev);
        let o = net.forward_t(&batch.depth_input.to_device(dev), true);
        let si = silog(&o.depth, &gt, min_depth, lc.silog_alpha, lc.silog_lambda);
        let ch = bin_chamfer(&o.centres, &gt, min_depth);
        let loss = &si + &ch * lc.chamfer_weight;
        let (h, w) = (gt.size()[2], gt.size()[3]);
        let losses = Losses {
            total: loss.double_value(&[]),
            silog: si.double_value(&[]),
            chamfer: ch.double_value(&[]),
            ..Default::default()
        };
        let depth = o.depth.detach().upsample_bilinear2d([h, w], true, None, None);
        Ok(StepOutput { loss, losses, depth, reference_depth: Some(gt) })
    }

    /// Whether step `step` flips its batch's depth input (md4all's per-batch flip, `FlipMode::
    /// DepthInput`): one draw per step, fixed by the seed and the step, so a resumed run flips
    /// the batches an unbroken one would.
    pub fn flips(&self, step: u64) -> bool {
        let t = &self.cfg.train;
        t.flip == FlipMode::DepthInput
            && !t.method.supervised()
            && t.flip_probability > 0.0
            && SampleRng::new(t.seed, 0, step, Purpose::Flip).uniform() < t.flip_probability
    }

    /// Forward pass and losses of one batch (train mode), without the update: the supervised,
    /// the distillation (md4all-DD) or the self-supervised forward. With `flip` the depth net
    /// sees its input mirrored and its outputs are mirrored back (md4all's `depth_estimation`),
    /// so every loss compares in the original geometry. `step` (0-based) sets the velocity
    /// term's weight during its warm-up.
    pub fn forward(&self, batch: &Batch, flip: bool, step: u64) -> anyhow::Result<StepOutput> {
        match &self.nets {
            Networks::Supervised(net) => self.supervised_forward(net, batch),
            Networks::SelfSupervised { depth, teacher, .. } if self.cfg.train.method == Method::Dd => self
                .distillation_forward(depth, teacher.as_ref().context("DD without a teacher")?, batch, flip),
            Networks::SelfSupervised { depth, pose, .. } => {
                let w_v = self.cfg.loss.velocity_weight_at(step + 1);
                self.self_supervised_forward(depth, pose.as_ref().context("a pose net")?, batch, flip, w_v)
            }
        }
    }

    /// The depth net's sigmoid outputs and scaled disparities per scale, on the batch's depth
    /// input (mirrored and back with `flip`).
    fn depth_forward(&self, depth_net: &DepthNet, batch: &Batch, flip: bool) -> (Vec<Tensor>, Vec<Tensor>) {
        let input = batch.depth_input.to_device(self.device);
        let sigmas = if flip {
            depth_net.forward_t(&input.flip([3]), true).iter().map(|s| s.flip([3])).collect()
        } else {
            depth_net.forward_t(&input, true)
        };
        let disps = depth_net.scaled_disparities(&sigmas);
        (sigmas, disps)
    }

    /// md4all-DD: the student's disparities on the (possibly translated) input against the frozen
    /// teacher's on the easy key frame (docs/design/depth.md §3.4).
    fn distillation_forward(
        &self,
        depth_net: &DepthNet,
        teacher: &LoadedDepthNet,
        batch: &Batch,
        flip: bool,
    ) -> anyhow::Result<StepOutput> {
        let dev = self.device;
        let (_, disps) = self.depth_forward(depth_net, batch, flip);
        let full_depth = disps[0].reciprocal();
        let tnet = teacher.net.monodepth().context("a self-supervised teacher")?;
        let tc = &self.cfg.train;
        let norm = match tc.teacher_normalization {
            TeacherNormalization::Student => tc.input_normalization(),
            TeacherNormalization::Own => teacher.config.train.input_normalization(),
        };
        let input = norm.apply_batch(&batch.color[0], &batch.condition).to_device(dev);
        let train_bn = tc.teacher_bn == TeacherBatchNorm::Train;
        let teacher_disps = tch::no_grad(|| tnet.scaled_disparities(&tnet.forward_t(&input, train_bn)));
        let l = day_distillation(&disps, &teacher_disps);
        let loss = &l * self.cfg.loss.distillation_weight;
        let losses =
            Losses { total: loss.double_value(&[]), distillation: l.double_value(&[]), ..Default::default() };
        Ok(StepOutput {
            loss,
            losses,
            depth: full_depth,
            reference_depth: Some(teacher_disps[0].reciprocal()),
        })
    }

    /// The baseline and md4all-AD: Monodepth2's min-reprojection photometric loss with the
    /// automask, edge-aware smoothness and the weak velocity supervision (docs/design/depth.md
    /// §2).
    fn self_supervised_forward(
        &self,
        depth_net: &DepthNet,
        pose: &PoseNet,
        batch: &Batch,
        flip: bool,
        velocity_weight: f64,
    ) -> anyhow::Result<StepOutput> {
        let dev = self.device;
        let lc = &self.cfg.loss;
        let mc = &self.cfg.model;
        let (sigmas, disps) = self.depth_forward(depth_net, batch, flip);
        let (h, w) = (self.cfg.train.height as i64, self.cfg.train.width as i64);
        let full_depth = disps[0].reciprocal();
        let zero = || Tensor::zeros([], (Kind::Float, dev));
        let color: Vec<Tensor> = batch.color.iter().map(|c| c.to_device(dev)).collect();
        let pose_in: Vec<Tensor> = batch.pose_inputs.iter().map(|c| c.to_device(dev)).collect();
        let k = intrinsics_matrix(&batch.intrinsics.to_device(dev));
        let mut transforms = Vec::new();
        let mut translations = Vec::new();
        for (f, previous) in [(1usize, true), (2usize, false)] {
            let (m, t) = pose.transform(&pose_in[0], &pose_in[f], previous, mc, true);
            transforms.push(m);
            translations.push(t);
        }
        let n_scales = disps.len();
        let (mut photo, mut smooth) = (zero(), zero());
        let mut automask = 0.0;
        let mut flow = 0.0;
        // The identity terms of the automask do not depend on the scale: computed once.
        let identity: Vec<Tensor> = [1usize, 2].iter().map(|f| photometric(&color[*f], &color[0])).collect();
        for (s, (d, sigma)) in disps.iter().zip(&sigmas).enumerate() {
            let d_full = match lc.disparity_upsampling {
                DisparityUpsampling::Nearest => d.upsample_nearest2d([h, w], None, None),
                DisparityUpsampling::Bilinear => {
                    let sig = sigma.upsample_bilinear2d([h, w], false, None, None);
                    disp_to_depth(&sig, mc.min_depth, mc.max_depth).0
                }
            };
            let depth = d_full.reciprocal();
            let mut errors = Vec::with_capacity(4);
            for (i, f) in [1usize, 2].iter().enumerate() {
                let (warped, grid) =
                    warp_with_grid(&color[*f], &depth, &k, &transforms[i], lc.padding, lc.projection_eps);
                if s == 0 {
                    flow += median_flow(&grid) / 2.0;
                }
                errors.push(photometric(&warped, &color[0]));
                errors.push(identity[i].shallow_clone());
            }
            let (l, _, argmin) = min_reprojection(&errors);
            photo += l;
            automask += (argmin.remainder(2).eq(1)).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
            smooth += smoothness(&d_full, &color[0]) / 2f64.powi(s as i32);
        }
        let photo = photo / n_scales as f64;
        let smooth = smooth / n_scales as f64;
        let target = batch.translation.to_device(dev);
        let vel = velocity(&translations, &target);
        let loss = &photo * lc.photometric_weight + &smooth * lc.smoothness_weight + &vel * velocity_weight;
        // Each of these diagnostics is the mean over the two neighbours (previous, next).
        let over_neighbours =
            |f: &dyn Fn(usize) -> Tensor| (0..2).map(|i| f(i).double_value(&[])).sum::<f64>() / 2.0;
        let norms = over_neighbours(&|i| {
            translations[i].norm_scalaropt_dim(2, [1i64].as_slice(), false).mean(Kind::Float)
        });
        let rotation = over_neighbours(&|i| rotation_degrees(&transforms[i].detach()).mean(Kind::Float));
        let forward =
            over_neighbours(&|i| forward_cosine(&translations[i].detach(), i == 0).mean(Kind::Float));
        let known = target.isfinite();
        let target_mean = target.masked_select(&known).mean(Kind::Float).double_value(&[]);
        let losses = Losses {
            total: loss.double_value(&[]),
            photometric: photo.double_value(&[]),
            smoothness: smooth.double_value(&[]),
            velocity: vel.double_value(&[]),
            automask: automask / n_scales as f64,
            translation_norm: norms,
            translation_target: target_mean,
            median_flow_px: flow,
            rotation_deg: rotation,
            translation_forward_cos: forward,
            ..Default::default()
        };
        Ok(StepOutput { loss, losses, depth: full_depth, reference_depth: None })
    }

    /// One training step at learning rate `lr`. A loss or gradient that is not finite stops it
    /// before the update, naming `step` (docs/design/depth.md §2.8): the weights stay as they were.
    pub fn step(&mut self, batch: &Batch, lr: f64, step: u64) -> anyhow::Result<StepOutput> {
        // Every random draw of a step (AdaBins' dropout) follows from the step alone, so a
        // resumed run draws what an unbroken one would.
        tch::manual_seed(md4all_runtime::device::step_seed(self.cfg.train.seed, step) as i64);
        const KEPT: &str = "the run stops before the update, the last good checkpoint is kept";
        let k = self.cfg.train.accumulate.max(1);
        let size = batch.len() / k;
        let flip = self.flips(step);
        let mut outs = Vec::with_capacity(k);
        for j in 0..k {
            let part;
            let micro = if k == 1 {
                batch
            } else {
                part = batch.narrow(j * size, size);
                &part
            };
            let out = self.forward(micro, flip, step)?;
            ensure_finite(step, &[("loss", out.losses.total)], KEPT)?;
            if j == 0 {
                self.opt.backward(&out.loss);
            } else {
                self.opt.backward_add(&out.loss);
            }
            outs.push(out);
        }
        if k > 1 {
            self.opt.divide_grads(k as f64);
        }
        if let Some(group) = &self.group {
            let t = std::time::Instant::now();
            group
                .average_gradient_tensors(&self.opt.gradients(), md4all_distributed::DEFAULT_BUCKET_BYTES)?;
            self.allreduce_seconds += t.elapsed().as_secs_f64();
        }
        let out = StepOutput::merge(outs);
        self.opt.set_lr(lr);
        let norm = match self.nets {
            Networks::Supervised(_) => self.opt.clip_grad_norm(self.cfg.train.supervised.grad_clip),
            Networks::SelfSupervised { .. } => self.opt.grad_norm(),
        };
        ensure_finite(step, &[("gradient norm", norm)], KEPT)?;
        self.opt.step();
        Ok(out)
    }

    fn state(&self) -> Vec<(String, Tensor)> {
        let mut t = named_variables(&self.vs);
        t.extend(self.opt.state_tensors("optimizer"));
        t
    }

    /// Saves weights, optimizer moments, step and config.
    pub fn save(&self, path: &Path, step: u64) -> anyhow::Result<()> {
        let config = toml::to_string(&self.cfg)?;
        let meta = BTreeMap::from([("method".to_string(), self.cfg.train.method.name().to_string())]);
        Checkpoint::save(path, KIND, step, &config, &meta, &self.state())?;
        Ok(())
    }

    /// Restores weights and optimizer state.
    pub fn load(&mut self, ck: &Checkpoint) -> anyhow::Result<()> {
        ck.load_into(&self.vs)?;
        self.opt.load_state(ck, "optimizer")?;
        Ok(())
    }
}

/// Options of one `md4all-depth train` call.
pub struct TrainOptions {
    pub run: PathBuf,
    pub resume: bool,
    /// Stop after this many steps in total; None = the configured epochs.
    pub max_steps: Option<u64>,
    pub device: Device,
    pub progress: bool,
    /// Data-parallel training: this process's rank and the rendezvous (from the environment
    /// torchrun or Slurm sets, or `--nproc`); None trains alone.
    pub distributed: Option<md4all_distributed::DistConfig>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub run: String,
    pub method: String,
    /// Data-parallel ranks (1 alone), and the samples of one step over all of them: the
    /// configured (per-rank) batch times the ranks. The learning rate is the configured one, not
    /// scaled with the ranks (as md4all's).
    pub ranks: usize,
    pub global_batch: usize,
    /// This rank's mean time per step in the gradient average (0 alone).
    pub allreduce_s_per_step: f64,
    /// libtorch's intra-op threads (`--threads`): float reductions, and so the trained model,
    /// depend on it.
    pub torch_threads: i32,
    pub steps_done: u64,
    pub total_steps: u64,
    pub steps_per_epoch: u64,
    pub seconds: f64,
    pub samples_per_second: f64,
    pub data_seconds: f64,
    pub step_seconds: f64,
    pub last_checkpoint: Option<String>,
    pub first_losses: Losses,
    pub last_losses: Losses,
    pub translated_share: f64,
}

/// A grid row per sample (up to 4): clean key | depth input | predicted depth | teacher depth.
fn depth_grid(batch: &Batch, out: &StepOutput) -> image::RgbImage {
    let n = batch.len().min(4);
    let mut rows = Vec::new();
    for i in 0..n as i64 {
        let key = tensor_to_rgb(&batch.color[0].get(i));
        let input = batch.depth_input.get(i);
        let (lo, hi) = (input.min(), input.max());
        let shown = tensor_to_rgb(&((&input - &lo) / (hi - &lo).clamp_min(1e-6)));
        let mut row = vec![key, shown];
        for d in std::iter::once(&out.depth).chain(out.reference_depth.as_ref()) {
            let d = d.get(i).get(0).detach().to_device(Device::Cpu).contiguous();
            let (h, w) = (d.size()[0] as u32, d.size()[1] as u32);
            let v: Vec<f32> = Vec::try_from(d.flatten(0, -1)).expect("f32 depth");
            row.push(colorize_depth(&v, w, h, 0));
        }
        rows.push(row);
    }
    grid(&rows, 2)
}

/// The depth trainer's steps for the shared loop (`md4all_runtime::train_loop`): batches from
/// the loader epoch after epoch, the learning rate of each step, and what the report counts.
struct DepthSteps<'a> {
    trainer: DepthTrainer,
    feed: Feed<'a>,
    per_epoch: u64,
    schedule: LrSchedule,
    lr: f64,
    first: Option<Losses>,
    last: Losses,
    translated: usize,
    seen: usize,
}

/// A loader's batches, epoch after epoch, each one staged on `device` a step ahead: while a
/// step runs on the current batch, the next one is already on its way (`HostBatch::to_device`:
/// pinned memory and a non-blocking copy of the 8-bit images to a GPU, which makes the network
/// inputs; on the CPU the conversion runs here).
pub struct Feed<'a> {
    loader: &'a Loader,
    iter: md4all_dataset::loader::BatchIter,
    epoch: u64,
    device: Device,
    staged: Option<Batch>,
}

impl<'a> Feed<'a> {
    /// The batches of `loader` from batch `start` of `epoch` on.
    pub fn new(loader: &'a Loader, epoch: u64, start: usize, device: Device) -> Self {
        Self { loader, iter: loader.epoch(epoch, start), epoch, device, staged: None }
    }

    /// The loader's next batch on the host, moving to the next epoch when one runs out.
    fn next_host(&mut self) -> anyhow::Result<HostBatch> {
        loop {
            match self.iter.next() {
                Some(b) => return Ok(b?),
                None => {
                    self.epoch += 1;
                    self.iter = self.loader.epoch(self.epoch, 0);
                }
            }
        }
    }

    /// The staged batch, and the one after it staged: its copy to the GPU is queued now and
    /// needs no wait by the host.
    pub fn next_batch(&mut self) -> anyhow::Result<Batch> {
        let current = match self.staged.take() {
            Some(b) => b,
            None => self.next_host()?.to_device(self.device),
        };
        self.staged = Some(self.next_host()?.to_device(self.device));
        Ok(current)
    }
}

impl Steps for DepthSteps<'_> {
    type Batch = Batch;
    type Output = StepOutput;

    fn batch(&mut self) -> anyhow::Result<Batch> {
        self.feed.next_batch()
    }

    fn step(&mut self, batch: &Batch, step: u64) -> anyhow::Result<StepOutput> {
        let t = &self.trainer.cfg.train;
        self.lr = if t.method.supervised() {
            let s = &t.supervised;
            let (lr, beta1) = self.schedule.one_cycle(t.lr, s.base_momentum, s.max_momentum, step);
            self.trainer.opt.set_beta1(beta1);
            lr
        } else {
            self.schedule.lr(t.lr, step / self.per_epoch)
        };
        let out = self.trainer.step(batch, self.lr, step)?;
        self.translated += batch.translated.iter().filter(|t| t.is_some()).count();
        self.seen += batch.len();
        if self.first.is_none() {
            self.first = Some(out.losses.clone());
        }
        self.last = out.losses.clone();
        Ok(out)
    }

    fn progress(&self, out: &StepOutput) -> String {
        format!("loss {:.4}", out.losses.total)
    }

    fn scalars(&self, out: &StepOutput, step: u64) -> Vec<(&'static str, f64)> {
        let mut values = out.losses.named(self.trainer.cfg.train.method);
        values.push(("lr", self.lr));
        values.push(("epoch", ((step + 1) / self.per_epoch) as f64));
        values
    }

    fn sample(&self, batch: &Batch, out: &StepOutput) -> (&'static str, image::RgbImage) {
        ("samples/key_input_depth", depth_grid(batch, out))
    }

    fn save(&mut self, path: &Path, steps: u64) -> anyhow::Result<()> {
        self.trainer.save(path, steps)
    }
}

/// The configured learning-rate schedule: one-cycle per iteration for the supervised methods
/// (over the configured length, not --max-steps, so a resumed run keeps it), StepLR at epoch
/// ends for the self-supervised ones.
fn lr_schedule(cfg: &DepthConfig, epoch_total: u64) -> LrSchedule {
    let supervised = &cfg.train.supervised;
    if cfg.train.method.supervised() {
        LrSchedule::OneCycle {
            total_steps: epoch_total,
            pct_start: supervised.pct_start,
            div_factor: supervised.div_factor,
            final_div_factor: supervised.final_div_factor,
        }
    } else {
        LrSchedule::Step { step_size: cfg.train.lr_step_epochs, gamma: cfg.train.lr_gamma }
    }
}

/// A new run's config, validated, with the daytime statistics of its training set computed when
/// the config asks for them; and the training manifest.
fn new_run_config(mut cfg: DepthConfig) -> anyhow::Result<(DepthConfig, Manifest)> {
    cfg.validate()?;
    let manifest = training_manifest(&cfg)?;
    if cfg.train.normalization == crate::config::NormalizationMode::Daytime
        && cfg.train.daytime_stats.is_none()
    {
        let stats = md4all_dataset::stats::compute(
            &manifest,
            Some(md4all_dataset::normalize::DaytimeStats::nuscenes()),
        )?;
        tracing::info!(
            "daytime statistics: day {:.4}/{:.4}, night {:.4}/{:.4}",
            stats.day.mean,
            stats.day.std,
            stats.night.mean,
            stats.night.std
        );
        cfg.train.daytime_stats = Some(stats);
    }
    Ok((cfg, manifest))
}

/// Trains (or resumes) a run. A new run computes the daytime statistics of its training set
/// (for AD and DD) and writes the resolved config.
pub fn train(config: Option<DepthConfig>, opts: &TrainOptions) -> anyhow::Result<TrainReport> {
    let (cfg, manifest, resumed) = if opts.resume {
        let (cfg, ck) = read_resumed::<DepthConfig>(&opts.run, KIND)?;
        let manifest = training_manifest(&cfg)?;
        (cfg, manifest, Some(ck))
    } else {
        let (cfg, manifest) = new_run_config(config.context("a new run needs a config")?)?;
        (cfg, manifest, None)
    };
    md4all_runtime::device::seed_all(cfg.train.seed);
    // Built before the run folder is written or resumed, so a run that cannot train (DD
    // without a readable teacher, a bad config) leaves nothing behind.
    let mut trainer = DepthTrainer::new(&cfg, opts.device)?;
    let start = match &resumed {
        Some(Some(ck)) => {
            check_same_config(ck, &model::checkpoint_config(ck)?, &cfg)?;
            trainer.load(ck)?;
            tracing::info!("resuming {} from step {}", opts.run.display(), ck.step);
            ck.step
        }
        _ => 0,
    };
    // Every rank joins before anything is written; rank 0 alone keeps the run folder.
    let group = opts.distributed.as_ref().map(md4all_distributed::ProcessGroup::new).transpose()?;
    let (rank, ranks) = group.as_ref().map_or((0, 1), |g| (g.rank(), g.world_size()));
    if let Some(g) = &group {
        // In name order, the same on every rank (a VarStore's map has none).
        let vars: Vec<Tensor> = named_variables(&trainer.vs).into_iter().map(|(_, t)| t).collect();
        g.broadcast_parameters(&vars)?;
        tracing::info!("rank {rank} of {ranks}: global batch {}", cfg.train.batch_size * ranks);
    }
    trainer.group = group;
    let mut run = match (rank, resumed.is_some()) {
        (0, true) => Some(RunDir::resume(&opts.run, start)?),
        (0, false) => Some(RunDir::create(&opts.run, &toml::to_string(&cfg)?)?),
        _ => None,
    };
    let mut lc = loader_config(&cfg);
    lc.shard = md4all_dataset::loader::Shard { rank, ranks };
    let loader = Loader::new(manifest, lc, cfg.train.seed);
    let per_epoch = loader.batches_per_epoch() as u64;
    if per_epoch == 0 {
        bail!("{} has fewer samples than one batch ({})", cfg.data.train.display(), cfg.train.batch_size);
    }
    let epoch_total = per_epoch * cfg.train.epochs;
    let total = opts.max_steps.map_or(epoch_total, |m| m.min(epoch_total));
    let epoch = start / per_epoch;
    let mut steps = DepthSteps {
        feed: Feed::new(&loader, epoch, (start % per_epoch) as usize, trainer.device),
        trainer,
        per_epoch,
        schedule: lr_schedule(&cfg, epoch_total),
        lr: 0.0,
        first: None,
        last: Losses::default(),
        translated: 0,
        seen: 0,
    };
    let t = &cfg.train;
    let every = Every { log: t.log_every, sample: t.sample_every, checkpoint: t.checkpoint_every };
    let progress = opts.progress && rank == 0;
    let r = run_steps(&mut steps, run.as_mut(), Span { start, total }, every, t.method.name(), progress)?;
    Ok(TrainReport {
        run: opts.run.display().to_string(),
        method: t.method.name().into(),
        ranks,
        global_batch: t.batch_size * ranks,
        allreduce_s_per_step: steps.trainer.allreduce_seconds / r.steps_done.max(1) as f64,
        torch_threads: tch::get_num_threads(),
        steps_done: r.steps_done,
        total_steps: total,
        steps_per_epoch: per_epoch,
        seconds: r.seconds,
        samples_per_second: r.steps_per_second() * (t.batch_size * ranks) as f64,
        data_seconds: r.data_seconds,
        step_seconds: r.step_seconds,
        last_checkpoint: r.last_checkpoint,
        first_losses: steps.first.unwrap_or_default(),
        last_losses: steps.last,
        translated_share: steps.translated as f64 / steps.seen.max(1) as f64,
    })
}
