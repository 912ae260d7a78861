//! md4all's released checkpoints, both ways, against md4all's own model code: the fixture
//! `fixtures/md4all_checkpoint.json` (made by `scripts/fixtures/md4all_checkpoint.py` from md4all's
//! `Md4All` module with its nuScenes md4all-DD config) lists every key, shape and dtype of md4all's
//! state_dict and md4all's outputs for formula weights. Here the same formula rebuilds md4all's
//! file in its raw layout (what `scripts/convert_md4all_checkpoint.py` writes from the `.ckpt`),
//! which is converted, loaded and run; and converted back, key for key.
mod common;

use common::formula_input;
use md4all_dataset::normalize::{DaytimeStats, Normalization};
use md4all_dataset::Condition;
use md4all_depth::config::{DepthConfig, Method, NormalizationMode};
use md4all_depth::md4all_checkpoint::{export, import, teacher_path, ImportOptions, RAW_FORMAT};
use md4all_depth::model::{LoadedDepthNet, PoseNet, KIND, POSE_PREFIX};
use md4all_runtime::checkpoint::{read_safetensors, write_safetensors, Checkpoint};
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

fn fixture() -> &'static Value {
    static F: OnceLock<Value> = OnceLock::new();
    F.get_or_init(|| {
        let text = include_str!("fixtures/md4all_checkpoint.json");
        serde_json::from_str(text).unwrap()
    })
}

/// The fixture script's weight formula: s_i = f32(sin(0.37 i + 0.011 n + salt)), mapped by role.
fn formula(name: &str, shape: &[i64], salt: f64) -> Tensor {
    let n: i64 = shape.iter().product();
    let s = (0..n).map(|i| (0.37 * i as f64 + 0.011 * n as f64 + salt).sin() as f32 as f64);
    let v: Vec<f32> = if name.ends_with("running_var") {
        s.map(|s| (1.0 + 0.5 * s) as f32).collect()
    } else if name.ends_with("running_mean") || name.ends_with("bias") {
        s.map(|s| (0.1 * s) as f32).collect()
    } else if shape.len() == 1 {
        s.map(|s| (1.0 + 0.1 * s) as f32).collect()
    } else {
        let a = (3.0 / shape[1..].iter().product::<i64>() as f64).sqrt();
        s.map(|s| (s * a) as f32).collect()
    };
    Tensor::from_slice(&v).view(shape)
}

struct Key {
    name: String,
    shape: Vec<i64>,
    dtype: String,
}

fn keys() -> Vec<Key> {
    fixture()["keys"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| Key {
            name: k["name"].as_str().unwrap().into(),
            shape: k["shape"].as_array().unwrap().iter().map(|d| d.as_i64().unwrap()).collect(),
            dtype: k["dtype"].as_str().unwrap().into(),
        })
        .collect()
}

fn salt(name: &str) -> f64 {
    let salts = fixture()["salt"].as_object().unwrap();
    salts.iter().find(|(p, _)| name.starts_with(p.as_str())).map(|(_, s)| s.as_f64().unwrap()).unwrap()
}

/// md4all's tensor `k` as the fixture script filled it.
fn md4all_value(k: &Key) -> Tensor {
    if k.dtype == "int64" {
        Tensor::from(fixture()["num_batches_tracked"].as_i64().unwrap())
    } else {
        formula(&k.name, &k.shape, salt(&k.name))
    }
}

fn metadata() -> HashMap<String, String> {
    fixture()["metadata"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_str().unwrap().into()))
        .collect()
}

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("md4all_checkpoint").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// md4all's nuScenes md4all-DD checkpoint in the raw layout, converted once per test binary.
struct Converted {
    dir: PathBuf,
    ours: PathBuf,
}

fn converted() -> &'static Converted {
    static C: OnceLock<Converted> = OnceLock::new();
    C.get_or_init(|| {
        let dir = tmp("converted");
        let raw = dir.join("md4allDDa.md4all.safetensors");
        let tensors: Vec<(String, Tensor)> =
            keys().iter().map(|k| (k.name.clone(), md4all_value(k))).collect();
        write_safetensors(&raw, metadata(), &tensors).unwrap();
        let ours = dir.join("md4allDDa.safetensors");
        import(&raw, &ours, &ImportOptions::default()).unwrap();
        Converted { dir, ours }
    })
}

fn input(f: impl Fn(f64) -> f64) -> Tensor {
    let hw = fixture()["input_size"].as_array().unwrap();
    let (h, w) = (hw[0].as_i64().unwrap(), hw[1].as_i64().unwrap());
    formula_input(&[1, 3, h, w], f)
}

fn key_frame() -> Tensor {
    input(|i| 0.5 + 0.5 * (0.13 * i).sin())
}

/// md4all's values to 1e-5: the first 16 values, the mean and the std of each tensor.
#[track_caller]
fn assert_md4alls(got: &Tensor, want: &Value, what: &str) {
    common::assert_summary_tol(got, want, what, 1e-5);
}

fn scaled_disparities(net: &LoadedDepthNet, x: &Tensor) -> Vec<Tensor> {
    let d = net.net.monodepth().expect("a Monodepth2 net");
    tch::no_grad(|| d.scaled_disparities(&d.forward_t(x, false)))
}

#[test]
fn md4alls_dd_checkpoint_converts_with_its_config_and_gives_md4alls_outputs() {
    let c = converted();
    let net = LoadedDepthNet::load(&c.ours, Device::Cpu).unwrap();
    let cfg = &net.config;
    assert_eq!(cfg.train.method, Method::Dd);
    assert_eq!((cfg.model.encoder.layers, cfg.model.encoder.width), (18, 64));
    assert_eq!((cfg.model.pose_encoder.layers, cfg.model.pose_encoder.width), (18, 64));
    assert_eq!((cfg.train.height, cfg.train.width), (320, 576));
    assert_eq!((cfg.model.min_depth, cfg.model.max_depth), (0.1, 80.0));
    assert_eq!(cfg.train.normalization, NormalizationMode::Daytime);
    assert_eq!(cfg.train.daytime_stats, Some(DaytimeStats::nuscenes()));
    assert!(cfg.model.pose_key_first, "md4all: TEMPORAL_ORDERING false");
    assert_eq!(net.step, 100000);
    assert_eq!(cfg.data.teacher.as_deref(), Some(teacher_path(&c.ours).as_path()));

    let out = &fixture()["outputs"];
    let x = key_frame();
    let stats = DaytimeStats::nuscenes();
    for (label, cond) in [("day", Condition::DayClear), ("night", Condition::Night)] {
        let xn = Normalization::Daytime { stats }.apply_batch(&x, &[cond]);
        for (s, d) in scaled_disparities(&net, &xn).iter().enumerate() {
            assert_md4alls(d, &out[format!("depth_{label}")][s], &format!("depth ({label}) scale {s}"));
        }
    }
    // md4all's `Image` mode (test_simple.py): the unbiased std of the whole image.
    let xi = Normalization::Image.apply_batch(&x, &[Condition::DayClear]);
    for (s, d) in scaled_disparities(&net, &xi).iter().enumerate() {
        assert_md4alls(d, &out["depth_image"][s], &format!("depth (image normalization) scale {s}"));
    }
    // The teacher: its own checkpoint, normalized as md4all-DD normalizes it (the day statistics).
    let teacher = LoadedDepthNet::load(&teacher_path(&c.ours), Device::Cpu).unwrap();
    assert_eq!(teacher.config.train.method, Method::Baseline);
    let xd = Normalization::Daytime { stats }.apply_batch(&x, &[Condition::DayClear]);
    for (s, d) in scaled_disparities(&teacher, &xd).iter().enumerate() {
        assert_md4alls(d, &out["teacher_day"][s], &format!("teacher scale {s}"));
    }
}

#[test]
fn the_converted_pose_net_gives_md4alls_poses() {
    let c = converted();
    let ck = Checkpoint::load(&c.ours, Some(KIND)).unwrap();
    let cfg: DepthConfig = ck.config().unwrap();
    let mut vs = VarStore::new(Device::Cpu);
    let pose = PoseNet::new(&(vs.root() / POSE_PREFIX), &cfg.model).unwrap();
    ck.load_into(&vs).unwrap();
    vs.freeze();
    let stats = DaytimeStats::nuscenes();
    let n = |t: &Tensor| Normalization::Daytime { stats }.apply_batch(t, &[Condition::DayClear]);
    let key = n(&key_frame());
    let refs =
        [n(&input(|i| 0.5 + 0.5 * (0.07 * i).cos())), n(&input(|i| 0.5 + 0.5 * (0.05 * i + 1.0).sin()))];
    let want = common::tensor(&fixture()["outputs"]["pose_day"]);
    for (f, r) in refs.iter().enumerate() {
        // Ours: [rotation, translation]; md4all's PoseNet: [translation, rotation].
        let v = tch::no_grad(|| pose.forward_t(&key, r, false));
        let md4all_order = Tensor::cat(&[v.narrow(1, 3, 3), v.narrow(1, 0, 3)], 1);
        common::assert_close(
            &md4all_order,
            &want.select(1, f as i64),
            1e-6,
            &format!("pose of reference {f}"),
        );
    }
}

#[test]
fn converting_back_writes_every_key_md4alls_strict_loader_needs() {
    let c = converted();
    let back = c.dir.join("back.md4all.safetensors");
    let _ = std::fs::remove_file(&back);
    let r = export(&c.ours, &back, None).unwrap();
    assert_eq!(r.tensors, keys().len());
    assert!(r.notes.is_empty(), "md4all's own pose net came along: {:?}", r.notes);
    let (meta, tensors) = read_safetensors(&back).unwrap();
    assert_eq!(meta["format"], RAW_FORMAT);
    let order: Vec<String> = serde_json::from_str(&meta["key_order"]).unwrap();
    let want: Vec<String> = keys().iter().map(|k| k.name.clone()).collect();
    assert_eq!(order, want, "md4all's keys, in md4all's order");
    let step = meta["global_step"].parse::<i64>().unwrap();
    for k in keys() {
        let t = &tensors[&k.name];
        assert_eq!(t.size(), k.shape, "{}", k.name);
        let kind = if k.dtype == "int64" { Kind::Int64 } else { Kind::Float };
        assert_eq!(t.kind(), kind, "{}", k.name);
        if k.name.ends_with("num_batches_tracked") {
            assert_eq!(t.int64_value(&[]), step, "{}", k.name);
        } else if k.name.contains(".fc.") {
            assert_eq!(t.abs().sum(Kind::Double).double_value(&[]), 0.0, "{}: md4all never uses fc", k.name);
        } else {
            assert!(t.equal(&md4all_value(&k)), "{}: the value round-trips", k.name);
        }
    }
    // md4all's config in the file reads back to the same model.
    let again = c.dir.join("again.safetensors");
    let _ = std::fs::remove_file(&again);
    let _ = std::fs::remove_file(teacher_path(&again));
    let a = import(&back, &again, &ImportOptions::default()).unwrap();
    let first: DepthConfig = Checkpoint::load(&c.ours, Some(KIND)).unwrap().config().unwrap();
    assert_eq!(a.config.model, first.model);
    assert_eq!(a.config.train, first.train);
    assert_eq!(a.config.loss, first.loss);
}

/// A raw file holding `keys` with placeholder values: infer_* read only the names and `conv1`'s
/// and the decoder's output channels, so the refusals below need no real weights.
fn skeleton(dir: &Path, edit: impl FnOnce(&mut BTreeMap<String, Tensor>)) -> PathBuf {
    let mut t: BTreeMap<String, Tensor> = keys()
        .iter()
        .map(|k| {
            let keep = k.name.ends_with("conv1.weight") || k.name.contains(".decoder.decoder.");
            let v = if keep {
                Tensor::zeros(k.shape.as_slice(), (Kind::Float, Device::Cpu))
            } else {
                Tensor::zeros([1], (Kind::Float, Device::Cpu))
            };
            (k.name.clone(), v)
        })
        .collect();
    edit(&mut t);
    let path = dir.join("raw.safetensors");
    let _ = std::fs::remove_file(&path);
    let list: Vec<(String, Tensor)> = t.into_iter().collect();
    write_safetensors(&path, metadata(), &list).unwrap();
    path
}

#[track_caller]
fn refused(raw: &Path, out: &Path, want: &[&str]) {
    let err = import(raw, out, &ImportOptions::default()).unwrap_err().to_string();
    for w in want {
        assert!(err.contains(w), "'{w}' missing from: {err}");
    }
    assert!(!out.exists(), "nothing written on a refusal");
}

#[test]
fn what_does_not_fit_is_refused_naming_the_key() {
    let dir = tmp("refusals");
    let out = dir.join("out.safetensors");
    let raw = skeleton(&dir, |t| {
        t.insert("depth_model.extra.weight".into(), Tensor::zeros([1], (Kind::Float, Device::Cpu)));
    });
    // An unknown key inside the depth net, found after the architecture is read.
    refused(&raw, &out, &["unknown key 'depth_model.extra.weight'"]);
    let raw = skeleton(&dir, |t| {
        t.insert("optimizer.0.exp_avg".into(), Tensor::zeros([1], (Kind::Float, Device::Cpu)));
    });
    refused(&raw, &out, &["unknown key 'optimizer.0.exp_avg'"]);
    let raw = skeleton(&dir, |t| {
        t.remove("depth_model.decoder.decoder.0.conv.conv.bias");
    });
    refused(&raw, &out, &["missing key 'depth_model.decoder.decoder.0.conv.conv.bias'"]);
    let raw = skeleton(&dir, |t| {
        t.insert(
            "depth_model.decoder.decoder.0.conv.conv.bias".into(),
            Tensor::zeros([7], (Kind::Float, Device::Cpu)),
        );
    });
    refused(&raw, &out, &["'depth_model.decoder.decoder.0.conv.conv.bias' has shape [7]", "needs [256]"]);
    // A ResNet with 2, 2, 2, 1 blocks: no torchvision depth.
    let raw = skeleton(&dir, |t| {
        t.retain(|k, _| !k.starts_with("depth_model.encoder.encoder.layer4.1."));
    });
    refused(
        &raw,
        &out,
        &["depth encoder is a ResNet with [2, 2, 2, 1] blocks", "none of ResNet-18/34/50/101/152"],
    );
    // A file that is not md4all's layout (e.g. one of ours, or a torchvision state dict).
    let plain = dir.join("plain.safetensors");
    write_safetensors(
        &plain,
        HashMap::new(),
        &[("conv1.weight".into(), Tensor::zeros([1], (Kind::Float, Device::Cpu)))],
    )
    .unwrap();
    refused(&plain, &out, &["not md4all's layout", "scripts/convert_md4all_checkpoint.py"]);
    // A config md4all's code would not have written.
    let mut bad = metadata();
    let mut cfg: Value = serde_json::from_str(&bad["md4all_cfg"]).unwrap();
    cfg["MODEL"]["POSE"]["ROTATION_MODE"] = "axis-angle".into();
    bad.insert("md4all_cfg".into(), cfg.to_string());
    let raw = dir.join("bad-cfg.safetensors");
    write_safetensors(&raw, bad, &[("depth_model.x".into(), Tensor::zeros([1], (Kind::Float, Device::Cpu)))])
        .unwrap();
    refused(&raw, &out, &["MODEL.POSE.ROTATION_MODE", "'axis-angle'"]);
    // md4all's temporal ordering (no inversion) is not Monodepth2's, the only one built here.
    let mut temporal = metadata();
    let mut cfg: Value = serde_json::from_str(&temporal["md4all_cfg"]).unwrap();
    cfg["MODEL"]["POSE"]["TEMPORAL_ORDERING"] = true.into();
    temporal.insert("md4all_cfg".into(), cfg.to_string());
    let raw_t = dir.join("temporal.safetensors");
    write_safetensors(
        &raw_t,
        temporal,
        &[("depth_model.x".into(), Tensor::zeros([1], (Kind::Float, Device::Cpu)))],
    )
    .unwrap();
    refused(&raw_t, &out, &["MODEL.POSE.TEMPORAL_ORDERING", "without inverting"]);
    // An existing output is never overwritten.
    std::fs::write(&out, b"keep").unwrap();
    let err = import(&raw, &out, &ImportOptions::default()).unwrap_err().to_string();
    assert!(err.contains("exists; refusing to overwrite"), "{err}");
    assert_eq!(std::fs::read(&out).unwrap(), b"keep");
}

#[test]
fn a_model_md4alls_code_cannot_build_is_refused_on_the_way_back() {
    let dir = tmp("export-refusals");
    let cfg = DepthConfig::tiny();
    let vs = VarStore::new(Device::Cpu);
    md4all_depth::model::DepthModel::new(&vs.root(), &cfg).unwrap();
    PoseNet::new(&(vs.root() / POSE_PREFIX), &cfg.model).unwrap();
    let ours = dir.join("tiny.safetensors");
    let text = toml::to_string(&cfg).unwrap();
    Checkpoint::save(
        &ours,
        KIND,
        3,
        &text,
        &BTreeMap::new(),
        &md4all_runtime::checkpoint::named_variables(&vs),
    )
    .unwrap();
    let out = dir.join("back.safetensors");
    let err = export(&ours, &out, None).unwrap_err().to_string();
    assert!(err.contains("8 channels wide; md4all builds torchvision's ResNets (64)"), "{err}");
    assert!(!out.exists());
    // md4all-DD without a teacher cannot become md4all's DD module.
    let mut dd = DepthConfig::md4all().with_method(Method::Dd);
    dd.data.teacher = None;
    let vs = VarStore::new(Device::Cpu);
    md4all_depth::model::DepthModel::new(&vs.root(), &dd).unwrap();
    let ours = dir.join("dd.safetensors");
    Checkpoint::save(
        &ours,
        KIND,
        3,
        &toml::to_string(&dd).unwrap(),
        &BTreeMap::new(),
        &md4all_runtime::checkpoint::named_variables(&vs),
    )
    .unwrap();
    let err = export(&ours, &out, None).unwrap_err().to_string();
    assert!(err.contains("needs its teacher") && err.contains("--teacher"), "{err}");
}

fn md4all_depth(args: &[&str]) -> String {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_md4all-depth")).args(args).output().unwrap();
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "md4all-depth {args:?} failed:\n{out}\n{err}");
    out.into_owned()
}

/// Reads a float32 `.npy` written by `predict --format md4all`: (shape, values).
fn read_npy(path: &Path) -> (Vec<i64>, Vec<f32>) {
    let b = std::fs::read(path).unwrap();
    assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
    let n = u16::from_le_bytes([b[8], b[9]]) as usize;
    let header = std::str::from_utf8(&b[10..10 + n]).unwrap();
    assert!(
        header.contains("'descr': '<f4'") && header.ends_with('\n') && (10 + n).is_multiple_of(64),
        "{header}"
    );
    let dims = header.split("'shape': (").nth(1).unwrap().split(')').next().unwrap();
    let shape = dims.split(',').filter(|d| !d.trim().is_empty()).map(|d| d.trim().parse().unwrap()).collect();
    let data = b[10 + n..].chunks(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    (shape, data)
}

#[test]
fn md4alls_test_simple_is_predict_with_image_normalization_and_md4alls_format() {
    let c = converted();
    let dir = tmp("test_simple");
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    let ts = &fixture()["test_simple"];
    let name = ts["image"].as_str().unwrap();
    std::fs::copy(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name), images.join(name))
        .unwrap();
    let out = dir.join("depth");
    let (ck, i, o) = (c.ours.to_str().unwrap(), images.to_str().unwrap(), out.to_str().unwrap());
    md4all_depth(&[
        "predict",
        "--checkpoint",
        ck,
        "--in",
        i,
        "--out",
        o,
        "--format",
        "md4all",
        "--normalization",
        "image",
    ]);
    let stem = name.split('.').next().unwrap();
    let (shape, depth) = read_npy(&out.join(format!("{stem}_depth.npy")));
    assert_eq!(shape, [1, 320, 576], "md4all writes the network size");
    assert!(out.join(format!("{stem}_inv_depth.jpg")).exists());
    // md4all's depth from the same image. The resize gives Pillow's bytes, so what is left is
    // float summation order; measured: mean 6e-10, the first 16 values 3e-7 apart (relative).
    let got = Tensor::from_slice(&depth).view([1, 320, 576]);
    let want = &ts["depth_npy"];
    let mean = got.mean(Kind::Double).double_value(&[]);
    let wmean = want["mean"].as_f64().unwrap();
    assert!((mean - wmean).abs() < 1e-8 * wmean, "mean depth {mean} vs md4all's {wmean}");
    let (std, wstd) = (got.std(false).double_value(&[]), want["std"].as_f64().unwrap());
    assert!((std - wstd).abs() < 1e-2 * wstd, "depth std {std} vs md4all's {wstd}");
    let head: Vec<f64> = want["head"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    for (k, w) in head.iter().enumerate() {
        let g = depth[k] as f64;
        assert!((g - w).abs() < 2e-6 * w, "depth[{k}] {g} vs md4all's {w}");
    }
}

#[test]
fn a_converted_checkpoint_evaluates_on_a_nuscenes_format_export() {
    use md4all_dataset::real::nuscenes::{read, Options};
    use md4all_dataset::synth::{self, SynthConfig};
    let c = converted();
    let dir = tmp("eval_nuscenes");
    let cfg = SynthConfig {
        train_sequences: 1,
        train_frames: 4,
        gan_sequences: 0,
        gan_frames: 0,
        val_sequences: 1,
        val_frames: 6,
        supersample: 1,
        ..SynthConfig::sized(40, 120)
    };
    synth::generate(&dir.join("world"), &cfg, 3, &|| {}).unwrap();
    md4all_dataset::export::nuscenes::export(&dir.join("world"), &dir.join("nuscenes"), "v1.0-trainval")
        .unwrap();
    let (manifest, _) =
        read(&Options::new(&dir.join("nuscenes"), "v1.0-trainval", "val", &dir.join("val"))).unwrap();
    let val = dir.join("val/val.jsonl");
    let stem = dir.join("eval/val");
    let table = md4all_depth(&[
        "eval",
        "--checkpoint",
        c.ours.to_str().unwrap(),
        "--manifest",
        val.to_str().unwrap(),
        "--out",
        stem.to_str().unwrap(),
    ]);
    assert!(table.contains("| all |"), "{table}");
    let conditions: std::collections::BTreeSet<String> =
        manifest.samples.iter().map(|s| s.condition.to_string()).collect();
    for cond in &conditions {
        assert!(table.contains(&format!("| {cond} |")), "{cond} row missing:\n{table}");
    }
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(stem.with_extension("json")).unwrap()).unwrap();
    assert_eq!(report["report"]["images"].as_u64().unwrap() as usize, manifest.samples.len(), "{report}");
}

#[test]
fn md4alls_teacher_teaches_our_dd() {
    use md4all_depth::train::{train, TrainOptions};
    let c = converted();
    let run = tmp("dd_with_md4alls_teacher").join("run");
    let mut dd = DepthConfig::tiny().with_method(Method::Dd);
    dd.data.train = common::world().join("train.jsonl");
    dd.data.translations = vec!["oracle".into()];
    dd.data.teacher = Some(teacher_path(&c.ours));
    let r = train(
        Some(dd),
        &TrainOptions {
            run: run.clone(),
            resume: false,
            max_steps: Some(2),
            device: Device::Cpu,
            progress: false,
            distributed: None,
        },
    )
    .unwrap();
    assert!(r.first_losses.distillation > 0.0 && r.first_losses.distillation.is_finite(), "{r:?}");
    assert!(run.join("checkpoints/step-00000002.safetensors").exists());
}

#[test]
fn convert_torchvision_resnets_output_loads_into_both_md4all_encoders() {
    use md4all_depth::model::{load_torchvision_encoder, DepthNet, DEPTH_PREFIX};
    let dir = tmp("torchvision");
    let names: Vec<(String, Vec<i64>)> = fixture()["torchvision_resnet18"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| {
            assert_eq!(k["dtype"], "F32");
            let shape = k["shape"].as_array().unwrap().iter().map(|d| d.as_i64().unwrap()).collect();
            (k["name"].as_str().unwrap().to_string(), shape)
        })
        .collect();
    let tensors: Vec<(String, Tensor)> = names.iter().map(|(n, s)| (n.clone(), formula(n, s, 3.0))).collect();
    let file = dir.join("resnet18.safetensors");
    write_safetensors(&file, HashMap::new(), &tensors).unwrap();
    let cfg = DepthConfig::md4all();
    let vs = VarStore::new(Device::Cpu);
    DepthNet::new(&(vs.root() / DEPTH_PREFIX), &cfg.model).unwrap();
    PoseNet::new(&(vs.root() / POSE_PREFIX), &cfg.model).unwrap();
    let depth_enc = format!("{DEPTH_PREFIX}.encoder.encoder");
    let pose_enc = format!("{POSE_PREFIX}.encoder.encoder");
    assert_eq!(load_torchvision_encoder(&file, &vs, &depth_enc).unwrap(), names.len());
    assert_eq!(load_torchvision_encoder(&file, &vs, &pose_enc).unwrap(), names.len());
    let vars = vs.variables();
    for (name, t) in &tensors {
        assert!(vars[&format!("{depth_enc}.{name}")].equal(t), "depth encoder {name}");
        let pose = &vars[&format!("{pose_enc}.{name}")];
        if name == "conv1.weight" {
            // md4all's resnet_multiimage_input: torch.cat([w] * 2, 1) / 2.
            let want = Tensor::cat(&[t, t], 1) / 2.0;
            assert!(
                pose.allclose(&want, 0.0, 0.0, false),
                "the pose conv1 is the RGB filters repeated and halved"
            );
        } else {
            assert!(pose.equal(t), "pose encoder {name}");
        }
    }
}
