//! md4all's released depth checkpoints, both ways (docs/md4all-checkpoints.md).
//!
//! References: md4all's Lightning module `Md4All` (`trainer.py`: `depth_model`, `pose_model`,
//! and in md4all-DD `loss.supervised_loss.teacher_net`), `models/depth_net.py`,
//! `models/pose_net.py`, `models/md2/*.py`, `losses/SupervisedLoss.py`, `config/config.py`
//! (<https://github.com/md4all/md4all>, commit 1cb9300).
//!
//! md4all's parameter names are this toolkit's (see [`crate::model`]), so a conversion moves
//! tensors, checks them and builds the config. The pickle side (a Lightning `.ckpt`) is
//! `scripts/convert_md4all_checkpoint.py`, which writes and reads the *raw* layout: md4all's
//! `state_dict` as a safetensors file, tagged `format = md4all-lightning`, with md4all's config
//! as JSON (`md4all_cfg`).
//! - [`import`]: raw → a checkpoint here with a complete [`DepthConfig`] (encoder depth and
//!   width, decoder channels, depth range, normalization and its statistics, network size,
//!   method); md4all-DD's teacher becomes a checkpoint of its own beside it.
//! - [`export`]: a checkpoint here → raw with every key md4all's strict `load_from_checkpoint`
//!   asks for: the encoders' unused `fc` (zeros), the BatchNorm `num_batches_tracked` buffers
//!   (the step), and for md4all-DD the teacher and a pose net.
use crate::config::{DepthConfig, Method, NormalizationMode};
use crate::decoder::DecoderChannels;
use crate::model::{DepthNet, PoseNet, DEPTH_PREFIX, KIND, POSE_PREFIX};
use crate::resnet::ResNetConfig;
use md4all_dataset::normalize::{DaytimeStats, MeanStd};
use md4all_runtime::checkpoint::{read_safetensors, write_safetensors, Checkpoint, CheckpointError};
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

/// The metadata `format` of md4all's layout as a safetensors file.
pub const RAW_FORMAT: &str = "md4all-lightning";
/// Where md4all-DD keeps its frozen teacher inside the Lightning module.
pub const TEACHER_PREFIX: &str = "loss.supervised_loss.teacher_net";
const NBT: &str = "num_batches_tracked";
/// The encoder head md4all's ResNets keep (torchvision's ImageNet classifier, never used).
const FC_CLASSES: i64 = 1000;

#[derive(Debug, thiserror::Error)]
pub enum ConvertError {
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(
        "{path}: not md4all's layout (metadata format '{found}', expected '{RAW_FORMAT}'); \
         convert a .ckpt with scripts/convert_md4all_checkpoint.py"
    )]
    NotRaw { path: PathBuf, found: String },
    #[error(
        "{path}: unknown key '{key}' (md4all's model holds depth_model.*, pose_model.* and, in \
         md4all-DD, {TEACHER_PREFIX}.*)"
    )]
    UnknownKey { path: PathBuf, key: String },
    #[error("{path}: missing key '{key}'")]
    MissingKey { path: PathBuf, key: String },
    #[error("{path}: '{key}' has shape {found:?}, but the network needs {expected:?}")]
    Shape { path: PathBuf, key: String, expected: Vec<i64>, found: Vec<i64> },
    #[error(
        "{path}: the {net} is a ResNet with {blocks:?} blocks per stage ({block} blocks), which is \
         none of ResNet-18/34/50/101/152"
    )]
    Depth { path: PathBuf, net: String, blocks: Vec<usize>, block: &'static str },
    #[error("{path}: md4all config '{key}': {cause}")]
    Config { path: PathBuf, key: String, cause: String },
    #[error("{path}: {cause}")]
    Unsupported { path: PathBuf, cause: String },
    #[error("{path} exists; refusing to overwrite it")]
    Exists { path: PathBuf },
}

/// What [`import`] may be told where md4all's config is absent or is to be overridden.
#[derive(Debug, Clone, Default)]
pub struct ImportOptions {
    /// Default: md4all-DD when the config has a supervised weight (or, without a config, the
    /// file holds a teacher), md4all-AD when it translates, else the baseline.
    pub method: Option<Method>,
    /// Default: the config's `DATASET.AUGMENTATION.NORMALIZE.MODE`, else the method's.
    pub normalization: Option<NormalizationMode>,
    /// Network input (height, width). Default: the config's `RESIZE`, else 320×576.
    pub size: Option<(u32, u32)>,
}

/// What [`import`] wrote.
#[derive(Debug)]
pub struct Imported {
    pub config: DepthConfig,
    pub step: u64,
    pub tensors: usize,
    /// md4all-DD's teacher, written beside the checkpoint.
    pub teacher: Option<PathBuf>,
}

/// What [`export`] wrote.
#[derive(Debug)]
pub struct Exported {
    pub tensors: usize,
    pub notes: Vec<String>,
}

/// The teacher checkpoint written beside `out`: `X.safetensors` → `X.teacher.safetensors`.
pub fn teacher_path(out: &Path) -> PathBuf {
    let stem = out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    out.with_file_name(format!("{stem}.teacher.safetensors"))
}

fn refuse_existing(path: &Path) -> Result<(), ConvertError> {
    if path.exists() {
        return Err(ConvertError::Exists { path: path.into() });
    }
    Ok(())
}

/// The value at a dotted path of md4all's config (`MODEL.DEPTH.MIN_DEPTH`).
fn at<'a>(cfg: Option<&'a Value>, key: &str) -> Option<&'a Value> {
    key.split('.').try_fold(cfg?, |v, k| v.get(k))
}

struct Md4allCfg<'a> {
    path: &'a Path,
    value: Option<Value>,
}

impl Md4allCfg<'_> {
    fn f64(&self, key: &str) -> Result<Option<f64>, ConvertError> {
        match at(self.value.as_ref(), key) {
            None => Ok(None),
            Some(v) => v.as_f64().map(Some).ok_or_else(|| self.bad(key, format!("{v} is not a number"))),
        }
    }
    fn str(&self, key: &str) -> Result<Option<&str>, ConvertError> {
        match at(self.value.as_ref(), key) {
            None => Ok(None),
            Some(v) => v.as_str().map(Some).ok_or_else(|| self.bad(key, format!("{v} is not a string"))),
        }
    }
    fn bad(&self, key: &str, cause: String) -> ConvertError {
        ConvertError::Config { path: self.path.into(), key: key.into(), cause }
    }
}

/// Which ResNet the encoder under `prefix` is: the blocks per stage, the block type
/// (`conv3` present: bottleneck) and the width (`conv1`'s output channels).
fn infer_resnet(
    path: &Path,
    t: &BTreeMap<String, Tensor>,
    prefix: &str,
    net: &str,
) -> Result<ResNetConfig, ConvertError> {
    let conv1 = format!("{prefix}.conv1.weight");
    let width = t
        .get(&conv1)
        .ok_or_else(|| ConvertError::MissingKey { path: path.into(), key: conv1.clone() })?
        .size()[0];
    let blocks: Vec<usize> = (1..=4)
        .map(|s| (0..).take_while(|i| t.contains_key(&format!("{prefix}.layer{s}.{i}.conv1.weight"))).count())
        .collect();
    let bottleneck = t.contains_key(&format!("{prefix}.layer1.0.conv3.weight"));
    let layers = [18u32, 34, 50, 101, 152]
        .into_iter()
        .find(|&l| {
            let (b, bn) = ResNetConfig { layers: l, width }.blocks().expect("a ResNet we build");
            b.as_slice() == blocks.as_slice() && bn == bottleneck
        })
        .ok_or_else(|| ConvertError::Depth {
            path: path.into(),
            net: net.into(),
            blocks: blocks.clone(),
            block: if bottleneck { "bottleneck" } else { "basic" },
        })?;
    Ok(ResNetConfig { layers, width })
}

/// The decoder channels of the depth decoder under `prefix` (upconv(i, 0) is `decoder.{8 − 2i}`).
fn infer_decoder(
    path: &Path,
    t: &BTreeMap<String, Tensor>,
    prefix: &str,
) -> Result<DecoderChannels, ConvertError> {
    let mut dec = [0i64; 5];
    for (i, d) in dec.iter_mut().enumerate() {
        let key = format!("{prefix}.decoder.decoder.{}.conv.conv.weight", 8 - 2 * i);
        *d = t.get(&key).ok_or_else(|| ConvertError::MissingKey { path: path.into(), key })?.size()[0];
    }
    Ok(DecoderChannels(dec))
}

/// md4all's config, read into ours: depth range, pose convention, normalization and its
/// statistics, size, method.
fn config_from_md4all(
    cfg: &Md4allCfg,
    opts: &ImportOptions,
    has_teacher: bool,
) -> Result<DepthConfig, ConvertError> {
    let method = match opts.method {
        Some(m) => m,
        None if cfg.value.is_none() => {
            if has_teacher {
                Method::Dd
            } else {
                Method::Baseline
            }
        }
        None => {
            let translates = cfg
                .f64("DATASET.AUGMENTATION.DAY_NIGHT_TRANSLATION.PROBABILITY")?
                .unwrap_or(0.0)
                > 0.0
                || cfg.f64("DATASET.AUGMENTATION.DAY_CLEAR_DAY_RAIN_TRANSLATION.PROBABILITY")?.unwrap_or(0.0)
                    > 0.0;
            if cfg.f64("LOSS.SUPERVISED.WEIGHT")?.unwrap_or(0.0) > 0.0 {
                Method::Dd
            } else if translates {
                Method::Ad
            } else {
                Method::Baseline
            }
        }
    };
    let mut c = DepthConfig::md4all().with_method(method);
    if let Some(v) = cfg.f64("MODEL.DEPTH.MIN_DEPTH")? {
        c.model.min_depth = v;
    }
    if let Some(v) = cfg.f64("MODEL.DEPTH.MAX_DEPTH")? {
        c.model.max_depth = v;
    }
    if let Some(mode) = cfg.str("MODEL.POSE.ROTATION_MODE")? {
        if mode != "euler" {
            return Err(
                cfg.bad("MODEL.POSE.ROTATION_MODE", format!("'{mode}': only md4all's 'euler' is built here"))
            );
        }
    }
    // md4all's TEMPORAL_ORDERING true feeds [previous, key] and uses the transform as it comes
    // (models/pose_net.py); this toolkit's temporal order is Monodepth2's, which also inverts it,
    // so only md4all's released false has an equivalent here: the md4all preset's key-first order.
    if let Some(true) = at(cfg.value.as_ref(), "MODEL.POSE.TEMPORAL_ORDERING").and_then(|v| v.as_bool()) {
        return Err(cfg.bad(
            "MODEL.POSE.TEMPORAL_ORDERING",
            "true: md4all then pairs [previous, key] without inverting the transform, which is not built here \
             (--pose-order temporal is Monodepth2's order, with the inversion)"
                .into(),
        ));
    }
    let mode = match cfg.str("DATASET.AUGMENTATION.NORMALIZE.MODE")? {
        None => None,
        Some("Dataset") => {
            let mean = cfg.f64("DATASET.AUGMENTATION.NORMALIZE.DATASET.MEAN")?.unwrap_or(0.45);
            let std = cfg.f64("DATASET.AUGMENTATION.NORMALIZE.DATASET.STD")?.unwrap_or(0.225);
            if (mean - 0.45).abs() > 1e-9 || (std - 0.225).abs() > 1e-9 {
                return Err(cfg.bad(
                    "DATASET.AUGMENTATION.NORMALIZE.DATASET",
                    format!("mean {mean} / std {std}: the dataset mode here is md4all's 0.45 / 0.225"),
                ));
            }
            Some(NormalizationMode::Dataset)
        }
        Some("Daytime") => Some(NormalizationMode::Daytime),
        Some("Image") => Some(NormalizationMode::Image),
        Some(other) => {
            return Err(cfg.bad("DATASET.AUGMENTATION.NORMALIZE.MODE", format!("unknown mode '{other}'")))
        }
    };
    if let Some(mode) = opts.normalization.or(mode) {
        c.train.normalization = mode;
    }
    let p = "DATASET.AUGMENTATION.NORMALIZE.DAYTIME";
    if let (Some(dm), Some(ds), Some(nm), Some(ns)) = (
        cfg.f64(&format!("{p}.DAY.MEAN"))?,
        cfg.f64(&format!("{p}.DAY.STD"))?,
        cfg.f64(&format!("{p}.NIGHT.MEAN"))?,
        cfg.f64(&format!("{p}.NIGHT.STD"))?,
    ) {
        c.train.daytime_stats = Some(DaytimeStats {
            day: MeanStd { mean: dm, std: ds, images: 0 },
            night: MeanStd { mean: nm, std: ns, images: 0 },
        });
    }
    let resized =
        (cfg.f64("DATASET.AUGMENTATION.RESIZE.HEIGHT")?, cfg.f64("DATASET.AUGMENTATION.RESIZE.WIDTH")?);
    if let Some((h, w)) = opts.size.or(match resized {
        (Some(h), Some(w)) => Some((h as u32, w as u32)),
        _ => None,
    }) {
        c.train.height = h;
        c.train.width = w;
    }
    Ok(c)
}

/// Copies the tensors of `src` named `from_prefix.X` into a fresh VarStore holding `build`'s
/// variables `to_prefix.X`, checking every variable's presence and shape, and returns them in
/// the order [`Checkpoint::save`] writes.
fn take_vars(
    path: &Path,
    src: &BTreeMap<String, Tensor>,
    vs: &VarStore,
    from_prefix: &str,
    to_prefix: &str,
) -> Result<Vec<(String, Tensor)>, ConvertError> {
    let mut out = Vec::new();
    for (name, var) in md4all_runtime::checkpoint::named_variables(vs) {
        let Some(rest) = name.strip_prefix(to_prefix) else { continue };
        let key = format!("{from_prefix}{rest}");
        let t =
            src.get(&key).ok_or_else(|| ConvertError::MissingKey { path: path.into(), key: key.clone() })?;
        if t.size() != var.size() {
            return Err(ConvertError::Shape {
                path: path.into(),
                key,
                expected: var.size(),
                found: t.size(),
            });
        }
        out.push((name, t.to_kind(var.kind())));
    }
    Ok(out)
}

/// The keys of a group that nothing here holds: not a variable, not `fc.*` or a
/// `num_batches_tracked` buffer.
fn first_unused(
    group: &[&String],
    used: &std::collections::BTreeSet<String>,
    encoder_prefixes: &[String],
) -> Option<String> {
    group
        .iter()
        .find(|k| {
            let ignorable = k.ends_with(NBT)
                || encoder_prefixes
                    .iter()
                    .any(|p| ***k == format!("{p}.fc.weight") || ***k == format!("{p}.fc.bias"));
            !used.contains(k.as_str()) && !ignorable
        })
        .map(|k| k.to_string())
}

/// md4all's raw layout (see the module doc) → a checkpoint at `out` (and md4all-DD's teacher at
/// [`teacher_path`]`(out)`).
pub fn import(raw: &Path, out: &Path, opts: &ImportOptions) -> Result<Imported, ConvertError> {
    refuse_existing(out)?;
    let (meta, tensors) = read_safetensors(raw)?;
    let format = meta.get("format").cloned().unwrap_or_default();
    if format != RAW_FORMAT {
        return Err(ConvertError::NotRaw { path: raw.into(), found: format });
    }
    let groups = |prefix: &str| -> Vec<&String> {
        tensors.keys().filter(|k| k.starts_with(&format!("{prefix}."))).collect()
    };
    let (depth_keys, pose_keys, teacher_keys) =
        (groups(DEPTH_PREFIX), groups(POSE_PREFIX), groups(TEACHER_PREFIX));
    if let Some(k) = tensors.keys().find(|k| {
        ![DEPTH_PREFIX, POSE_PREFIX, TEACHER_PREFIX].iter().any(|p| k.starts_with(&format!("{p}.")))
    }) {
        return Err(ConvertError::UnknownKey { path: raw.into(), key: k.clone() });
    }
    let cfg = Md4allCfg { path: raw, value: md4all_cfg_of(raw, &meta)? };
    let mut config = config_from_md4all(&cfg, opts, !teacher_keys.is_empty())?;
    let enc = |p: &str| format!("{p}.encoder.encoder");
    config.model.encoder = infer_resnet(raw, &tensors, &enc(DEPTH_PREFIX), "depth encoder")?;
    config.model.decoder_channels = infer_decoder(raw, &tensors, DEPTH_PREFIX)?;
    let has_pose = !pose_keys.is_empty();
    config.model.pose_encoder = if has_pose {
        infer_resnet(raw, &tensors, &enc(POSE_PREFIX), "pose encoder")?
    } else {
        config.model.encoder
    };
    let teacher_config = if teacher_keys.is_empty() {
        None
    } else {
        let mut t = config.clone().with_method(Method::Baseline);
        t.model.encoder = infer_resnet(raw, &tensors, &enc(TEACHER_PREFIX), "teacher encoder")?;
        t.model.decoder_channels = infer_decoder(raw, &tensors, TEACHER_PREFIX)?;
        // Its own config says what md4all's teacher was trained with (the baseline's dataset
        // statistics); md4all-DD feeds it the DD run's normalization, which our DD does with
        // `teacher_normalization = student` (the default).
        Some(t)
    };
    if config.train.method == Method::Dd && teacher_config.is_none() && opts.method.is_none() {
        return Err(ConvertError::Unsupported {
            path: raw.into(),
            cause: format!("an md4all-DD config without {TEACHER_PREFIX}.* tensors"),
        });
    }
    let invalid = |cause: anyhow::Error| invalid_config(raw, cause);
    config.validate().map_err(invalid)?;

    let vs = VarStore::new(Device::Cpu);
    DepthNet::new(&(vs.root() / DEPTH_PREFIX), &config.model).map_err(invalid)?;
    if has_pose {
        PoseNet::new(&(vs.root() / POSE_PREFIX), &config.model).map_err(invalid)?;
    }
    // Every key first (a stray key is named before any shape), then each variable's shape.
    let used: std::collections::BTreeSet<String> = vs.variables().into_keys().collect();
    let encoders = [enc(DEPTH_PREFIX), enc(POSE_PREFIX)];
    let mut both = depth_keys.clone();
    both.extend(pose_keys.iter().copied());
    if let Some(key) = first_unused(&both, &used, &encoders) {
        return Err(ConvertError::UnknownKey { path: raw.into(), key });
    }
    let mut ours = take_vars(raw, &tensors, &vs, &format!("{DEPTH_PREFIX}."), &format!("{DEPTH_PREFIX}."))?;
    if has_pose {
        ours.extend(take_vars(raw, &tensors, &vs, &format!("{POSE_PREFIX}."), &format!("{POSE_PREFIX}."))?);
    }
    let step: u64 = meta.get("global_step").and_then(|s| s.parse().ok()).unwrap_or(0);
    let source = meta.get("source").cloned().unwrap_or_else(|| raw.display().to_string());
    let extra = BTreeMap::from([("converted_from".to_string(), format!("md4all {source}"))]);

    let teacher = match teacher_config {
        None => None,
        Some(tc) => {
            let tp = teacher_path(out);
            write_teacher(raw, &tensors, &teacher_keys, &tc, &tp, step, &extra)?;
            config.data.teacher = Some(tp.clone());
            Some(tp)
        }
    };
    let text = toml::to_string(&config).map_err(|e| invalid(e.into()))?;
    Checkpoint::save(out, KIND, step, &text, &extra, &ours)?;
    Ok(Imported { config, step, tensors: ours.len(), teacher })
}

/// md4all's config (JSON) stored in the raw file's metadata, if there is one.
fn md4all_cfg_of(raw: &Path, meta: &BTreeMap<String, String>) -> Result<Option<Value>, ConvertError> {
    meta.get("md4all_cfg")
        .map(|text| {
            serde_json::from_str::<Value>(text).map_err(|e| ConvertError::Config {
                path: raw.into(),
                key: "md4all_cfg".into(),
                cause: e.to_string(),
            })
        })
        .transpose()
}

/// A resolved config that fails to validate or to build its networks.
fn invalid_config(raw: &Path, cause: anyhow::Error) -> ConvertError {
    ConvertError::Config { path: raw.into(), key: "(resolved)".into(), cause: format!("{cause:#}") }
}

/// md4all-DD's teacher (`teacher.*` tensors) as a baseline checkpoint of its own at `tp`.
fn write_teacher(
    raw: &Path,
    tensors: &BTreeMap<String, Tensor>,
    teacher_keys: &[&String],
    tc: &DepthConfig,
    tp: &Path,
    step: u64,
    extra: &BTreeMap<String, String>,
) -> Result<(), ConvertError> {
    let tvs = VarStore::new(Device::Cpu);
    DepthNet::new(&(tvs.root() / DEPTH_PREFIX), &tc.model).map_err(|e| invalid_config(raw, e))?;
    let used: std::collections::BTreeSet<String> =
        tvs.variables().into_keys().map(|n| n.replacen(DEPTH_PREFIX, TEACHER_PREFIX, 1)).collect();
    if let Some(key) = first_unused(teacher_keys, &used, &[format!("{TEACHER_PREFIX}.encoder.encoder")]) {
        return Err(ConvertError::UnknownKey { path: raw.into(), key });
    }
    let t = take_vars(raw, tensors, &tvs, &format!("{TEACHER_PREFIX}."), &format!("{DEPTH_PREFIX}."))?;
    refuse_existing(tp)?;
    let text = toml::to_string(tc).map_err(|e| invalid_config(raw, e.into()))?;
    Checkpoint::save(tp, KIND, step, &text, extra, &t)?;
    Ok(())
}

/// A BatchNorm's five entries in torchvision's order.
fn bn_keys(p: &str) -> Vec<String> {
    ["weight", "bias", "running_mean", "running_var", NBT].iter().map(|k| format!("{p}.{k}")).collect()
}

/// A torchvision ResNet's state_dict keys under `p`, in its order (`fc` last).
pub fn resnet_keys(p: &str, cfg: ResNetConfig) -> Vec<String> {
    let (blocks, bottleneck) = cfg.blocks().expect("a ResNet we build");
    let mut k = vec![format!("{p}.conv1.weight")];
    k.extend(bn_keys(&format!("{p}.bn1")));
    for (s, &n) in blocks.iter().enumerate() {
        for i in 0..n {
            let b = format!("{p}.layer{}.{i}", s + 1);
            let convs = if bottleneck { 3 } else { 2 };
            for c in 1..=convs {
                k.push(format!("{b}.conv{c}.weight"));
                k.extend(bn_keys(&format!("{b}.bn{c}")));
            }
            // torchvision: a projection where the stride or the channel count changes.
            if i == 0 && (s > 0 || bottleneck) {
                k.push(format!("{b}.downsample.0.weight"));
                k.extend(bn_keys(&format!("{b}.downsample.1")));
            }
        }
    }
    k.push(format!("{p}.fc.weight"));
    k.push(format!("{p}.fc.bias"));
    k
}

/// md4all's DepthNet keys under `p` (encoder, then the decoder's 10 ConvBlocks and 4 Conv3x3).
pub fn depth_net_keys(p: &str, cfg: ResNetConfig) -> Vec<String> {
    let mut k = resnet_keys(&format!("{p}.encoder.encoder"), cfg);
    for i in 0..14 {
        let conv = if i < 10 { "conv.conv" } else { "conv" };
        k.push(format!("{p}.decoder.decoder.{i}.{conv}.weight"));
        k.push(format!("{p}.decoder.decoder.{i}.{conv}.bias"));
    }
    k
}

/// md4all's PoseNet keys under `p`.
pub fn pose_net_keys(p: &str, cfg: ResNetConfig) -> Vec<String> {
    let mut k = resnet_keys(&format!("{p}.encoder.encoder"), cfg);
    for i in 0..4 {
        k.push(format!("{p}.decoder.net.{i}.weight"));
        k.push(format!("{p}.decoder.net.{i}.bias"));
    }
    k
}

/// Refuses an architecture md4all's code does not build: torchvision widths, Monodepth2's
/// decoder, a two-image pose encoder of 18 or 50 layers (`resnet_multiimage_input`).
fn check_md4all_architecture(path: &Path, c: &DepthConfig, what: &str) -> Result<(), ConvertError> {
    let unsupported = |cause: String| ConvertError::Unsupported { path: path.into(), cause };
    if c.train.method.supervised() {
        return Err(unsupported(format!("{what} is an AdaBins model, which md4all's code does not have")));
    }
    for (net, e) in [("depth", c.model.encoder), ("pose", c.model.pose_encoder)] {
        if e.width != 64 {
            return Err(unsupported(format!(
                "{what}'s {net} encoder is {} channels wide; md4all builds torchvision's ResNets (64)",
                e.width
            )));
        }
    }
    if c.model.decoder_channels != DecoderChannels::default() {
        return Err(unsupported(format!(
            "{what}'s decoder channels are {:?}; md4all builds Monodepth2's [16, 32, 64, 128, 256]",
            c.model.decoder_channels.0
        )));
    }
    if ![18, 50].contains(&c.model.pose_encoder.layers) {
        return Err(unsupported(format!(
            "{what}'s pose encoder is a ResNet-{}; md4all's two-image encoder is ResNet-18 or -50",
            c.model.pose_encoder.layers
        )));
    }
    Ok(())
}

/// md4all's config (`config/config.py` names) for what `c` trained.
fn md4all_cfg(c: &DepthConfig) -> anyhow::Result<Value> {
    let mode = match c.train.normalization {
        NormalizationMode::Dataset => "Dataset",
        NormalizationMode::Daytime => "Daytime",
        NormalizationMode::Image => "Image",
        NormalizationMode::Imagenet => {
            return Err(anyhow::anyhow!("ImageNet normalization has no md4all equivalent"))
        }
    };
    let stats = c.train.daytime_stats.unwrap_or_else(DaytimeStats::nuscenes);
    let version = |e: ResNetConfig| format!("resnet-{}", e.layers);
    Ok(json!({
        "MODEL": {
            "DEPTH": {
                "ENCODER": {"VERSION": version(c.model.encoder), "PRETRAINED": false},
                "MIN_DEPTH": c.model.min_depth, "MAX_DEPTH": c.model.max_depth,
            },
            "POSE": {
                "ROTATION_MODE": "euler", "TEMPORAL_ORDERING": false,
                "ENCODER": {"VERSION": version(c.model.pose_encoder), "PRETRAINED": false, "NUM_INPUT_IMAGES": 2},
                "DECODER": {"NUM_INPUT_FEATURES": 1, "NUM_FRAMES_TO_PREDICT_FOR": 2},
            },
        },
        "DATASET": {"AUGMENTATION": {
            "RESIZE": {"HEIGHT": c.train.height, "WIDTH": c.train.width},
            "NORMALIZE": {
                "MODE": mode,
                "DATASET": {"MEAN": 0.45, "STD": 0.225},
                "DAYTIME": {
                    "DAY": {"MEAN": stats.day.mean, "STD": stats.day.std},
                    "NIGHT": {"MEAN": stats.night.mean, "STD": stats.night.std},
                },
            },
        }},
        "LOSS": {
            "PHOTOMETRIC": {"WEIGHT": c.loss.photometric_weight},
            "SMOOTHNESS_WEIGHT": c.loss.smoothness_weight,
            "VELOCITY_WEIGHT": c.loss.velocity_weight,
            "SUPERVISED": {"WEIGHT": c.loss.distillation_weight, "METHOD": "abs_rel"},
        },
    }))
}

/// md4all's tensor for `key`: ours under `from`'s name, or the entries md4all has and we do
/// not (`fc` as zeros, `num_batches_tracked` as the step).
fn md4all_tensor(
    ck: &Checkpoint,
    key: &str,
    md4all_prefix: &str,
    our_prefix: &str,
    encoder: ResNetConfig,
) -> Result<Tensor, ConvertError> {
    if key.ends_with(NBT) {
        return Ok(Tensor::from(ck.step as i64));
    }
    let features = encoder.tap_channels()[4];
    if key.ends_with(".encoder.encoder.fc.weight") {
        return Ok(Tensor::zeros([FC_CLASSES, features], (Kind::Float, Device::Cpu)));
    }
    if key.ends_with(".encoder.encoder.fc.bias") {
        return Ok(Tensor::zeros([FC_CLASSES], (Kind::Float, Device::Cpu)));
    }
    let ours = key.replacen(md4all_prefix, our_prefix, 1);
    ck.tensors
        .get(&ours)
        .map(|t| t.to_kind(Kind::Float))
        .ok_or_else(|| ConvertError::MissingKey { path: ck.path.clone(), key: ours })
}

/// A checkpoint here → md4all's raw layout with every key of md4all's `Md4All` for the method:
/// depth and pose nets, and for md4all-DD the teacher (from `teacher`, else the checkpoint's
/// config) and, since our DD trains no pose net, the teacher's pose net (md4all-DD never uses
/// its own).
pub fn export(ours: &Path, out: &Path, teacher: Option<&Path>) -> Result<Exported, ConvertError> {
    refuse_existing(out)?;
    let ck = Checkpoint::load(ours, Some(KIND))?;
    let c: DepthConfig = ck.config()?;
    check_md4all_architecture(ours, &c, "the checkpoint")?;
    let mut notes = Vec::new();
    if c.loss.velocity_warmup > 0 {
        notes.push(format!(
            "the velocity weight grew from 0 over the first {} steps (--velocity-warmup), which md4all's \
             config cannot express; VELOCITY_WEIGHT is written as the final weight",
            c.loss.velocity_warmup
        ));
    }
    let mut keys: Vec<(String, Tensor)> = Vec::new();
    for key in depth_net_keys(DEPTH_PREFIX, c.model.encoder) {
        let t = md4all_tensor(&ck, &key, DEPTH_PREFIX, DEPTH_PREFIX, c.model.encoder)?;
        keys.push((key, t));
    }
    let teacher_ck = if c.train.method == Method::Dd {
        let path = teacher.map(Path::to_path_buf).or_else(|| c.data.teacher.clone()).ok_or_else(|| {
            ConvertError::Unsupported {
                path: ours.into(),
                cause:
                    "an md4all-DD checkpoint needs its teacher (md4all's DD module holds it): pass --teacher"
                        .into(),
            }
        })?;
        let t = Checkpoint::load(&path, Some(KIND))?;
        check_md4all_architecture(&path, &t.config()?, "the teacher")?;
        Some(t)
    } else {
        None
    };
    let has_pose =
        |c: &Checkpoint| c.tensors.contains_key(&format!("{POSE_PREFIX}.encoder.encoder.conv1.weight"));
    let pose_source = match &teacher_ck {
        _ if has_pose(&ck) => &ck,
        Some(t) if has_pose(t) => {
            notes.push(format!(
                "pose_model.* from the teacher {} (md4all-DD never runs its pose net; md4all's loader needs one)",
                t.path.display()
            ));
            t
        }
        _ => {
            return Err(ConvertError::Unsupported {
                path: ours.into(),
                cause:
                    "neither the checkpoint nor its teacher holds a pose net, and md4all's loader needs one"
                        .into(),
            })
        }
    };
    let pose_encoder: DepthConfig = pose_source.config()?;
    if !pose_encoder.model.pose_key_first {
        notes.push(
            "the pose net was trained in Monodepth2's temporal order (--pose-order temporal), which md4all's \
             TEMPORAL_ORDERING cannot express; it is written false, so md4all would misread the previous \
             frame's pose if it trained on (its evaluation uses the depth net alone)"
                .into(),
        );
    }
    for key in pose_net_keys(POSE_PREFIX, pose_encoder.model.pose_encoder) {
        let t = md4all_tensor(pose_source, &key, POSE_PREFIX, POSE_PREFIX, pose_encoder.model.pose_encoder)?;
        keys.push((key, t));
    }
    if let Some(t) = &teacher_ck {
        let tc: DepthConfig = t.config()?;
        for key in depth_net_keys(TEACHER_PREFIX, tc.model.encoder) {
            let v = md4all_tensor(t, &key, TEACHER_PREFIX, DEPTH_PREFIX, tc.model.encoder)?;
            keys.push((key, v));
        }
    }
    let cfg = md4all_cfg(&c)
        .map_err(|cause| ConvertError::Unsupported { path: ours.into(), cause: format!("{cause:#}") })?;
    let order: Vec<&String> = keys.iter().map(|(k, _)| k).collect();
    let metadata = HashMap::from([
        ("format".to_string(), RAW_FORMAT.to_string()),
        ("md4all_cfg".to_string(), cfg.to_string()),
        ("key_order".to_string(), serde_json::to_string(&order).expect("strings")),
        ("global_step".to_string(), ck.step.to_string()),
        ("source".to_string(), ours.display().to_string()),
    ]);
    write_safetensors(out, metadata, &keys)?;
    Ok(Exported { tensors: keys.len(), notes })
}
