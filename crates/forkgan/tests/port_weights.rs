//! Checkpoints of the PyTorch port md4all used (github.com/seawee1/ForkGAN-pytorch;
//! docs/design/forkgan.md §1.4, §9), converted by `scripts/convert_forkgan_pth.py`, load into our
//! ForkGAN with every tensor in its place and translate as the port does.
//!
//! The fixture (`tests/fixtures/port_tiny*`, rebuilt by `scripts/fixtures/forkgan_port_fixture.py`)
//! is the conversion of seeded tiny-preset port state dicts: G_A, G_B and DC (the six tiny
//! discriminators would add 550 KB; their names and shapes from the script's full conversion
//! are in the JSON), the port side's shape, sum and first values per tensor, and the port
//! networks' outputs with the latent noise off.
mod common;

use common::rng_lock;
use md4all_forkgan::model::{checkpoint_config, ForkGan, Translator, KIND};
use md4all_forkgan::ForkGanConfig;
use md4all_runtime::checkpoint::{named_variables, Checkpoint, CheckpointError};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use tch::nn::Module;
use tch::{Device, Kind, Tensor};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

fn record() -> Value {
    let text = std::fs::read_to_string(fixture("port_tiny.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn shape_of(v: &Value) -> Vec<i64> {
    v.as_array().unwrap().iter().map(|d| d.as_i64().unwrap()).collect()
}

fn checkpoint() -> Checkpoint {
    Checkpoint::load(&fixture("port_tiny.safetensors"), Some(KIND)).unwrap()
}

/// The largest absolute difference of two tensors of the same shape.
fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    (a - b).abs().max().double_value(&[])
}

#[test]
fn converted_tensors_match_the_port_side_shapes_sums_and_first_values() {
    let _g = rng_lock();
    let ck = checkpoint();
    let rec = record();
    let tensors = rec["tensors"].as_array().unwrap();
    // 36 tensors per md4all generator (docs/design/forkgan.md §1.4); the tiny one (3 blocks):
    // encoder 7, translation decoder 5, reconstruction decoder 6; DC 8.
    assert_eq!(tensors.len(), 2 * 18 + 8);
    let mut names = BTreeSet::new();
    for t in tensors {
        let name = t["name"].as_str().unwrap();
        let port = format!("{} '{}'", t["file"].as_str().unwrap(), t["port_key"].as_str().unwrap());
        assert!(names.insert(name.to_string()), "{name} listed twice");
        let ours = ck.tensors.get(name).unwrap_or_else(|| panic!("{port}: no '{name}' in the checkpoint"));
        assert_eq!(ours.kind(), Kind::Float, "{name}");
        assert_eq!(ours.size(), shape_of(&t["shape"]), "{port} -> {name}: shape");
        let want = t["sum"].as_f64().unwrap();
        let got = ours.to_kind(Kind::Double).sum(Kind::Double).double_value(&[]);
        assert!((got - want).abs() <= 1e-5 * want.abs().max(1e-3), "{port} -> {name}: sum {got} vs {want}");
        let first: Vec<f32> =
            Vec::try_from(ours.flatten(0, -1).narrow(0, 0, ours.numel().min(4) as i64)).unwrap();
        // The JSON holds each float32 exactly as a double; serde_json's default parser may miss
        // that double by an ulp, which the rounding to f32 cannot carry: compare bit for bit in f32.
        let want: Vec<f32> =
            t["first"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
        assert_eq!(
            first.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            "{port} -> {name}: first values {first:?} vs {want:?}"
        );
    }
    let stored: BTreeSet<String> = ck.tensors.keys().cloned().collect();
    assert_eq!(stored, names, "the checkpoint holds exactly the converted tensors");
    // The port's demodulated weights stay 5-D; its reconstruction head is a plain conv with bias.
    assert_eq!(ck.tensors["netG_A.model_enc.1.weight"].size(), [1, 4, 3, 7, 7]);
    assert_eq!(ck.tensors["netG_A.model_rec.14.weight"].size(), [1, 3, 4, 7, 7]);
    assert_eq!(ck.tensors["netG_B.model_dec.12.bias"].size(), [3]);
}

#[test]
fn converted_checkpoint_carries_our_metadata_and_the_tiny_config() {
    let _g = rng_lock();
    let ck = checkpoint();
    assert_eq!((ck.kind.as_str(), ck.step), (KIND, 0));
    assert_eq!(ck.metadata.get("domain").map(String::as_str), Some("night"));
    assert_eq!(checkpoint_config(&ck).unwrap(), ForkGanConfig::tiny());
    let from = &ck.metadata["converted_from"];
    assert!(from.contains("latest_net_G_A.pth") && from.contains("latest_net_DC.pth"), "{from}");
}

#[test]
fn every_converted_tensor_fills_one_variable_of_our_model_and_the_discriminator_names_are_ours() {
    let _g = rng_lock();
    let ck = checkpoint();
    tch::manual_seed(0);
    let gan = ForkGan::new(&ForkGanConfig::tiny(), Device::Cpu);
    ck.load_into(&gan.vs_g).unwrap();
    ck.load_into(&gan.vs_c).unwrap();
    let mut vars: BTreeMap<String, Tensor> = named_variables(&gan.vs_g).into_iter().collect();
    vars.extend(named_variables(&gan.vs_c));
    let stored: BTreeSet<&String> = ck.tensors.keys().collect();
    assert_eq!(vars.keys().collect::<BTreeSet<_>>(), stored, "no variable left out, no tensor unused");
    for (name, var) in &vars {
        assert!(var.equal(&ck.tensors[name]), "{name} was not loaded as converted");
    }
    // The converter's names and shapes for the six discriminators (its full conversion) are
    // exactly our discriminators' variables.
    let want: BTreeMap<String, Vec<i64>> = record()["discriminators"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| (d["name"].as_str().unwrap().to_string(), shape_of(&d["shape"])))
        .collect();
    let ours: BTreeMap<String, Vec<i64>> =
        named_variables(&gan.vs_d).into_iter().map(|(n, t)| (n, t.size())).collect();
    assert_eq!(ours.len(), 6 * 2 * 7);
    assert_eq!(ours, want);
    // Without them, the weights serve translation but not `--init-from`, which says why.
    let mut gan = gan;
    match gan.load_weights(&ck) {
        Err(CheckpointError::MissingTensor { name, .. }) => assert!(name.starts_with("netD_"), "{name}"),
        other => panic!("expected a missing discriminator tensor, got {other:?}"),
    }
}

#[test]
fn converted_translator_reproduces_the_port_networks_outputs() {
    let _g = rng_lock();
    let io: BTreeMap<String, Tensor> =
        Tensor::read_safetensors(fixture("port_tiny_io.safetensors")).unwrap().into_iter().collect();
    let x = &io["input"];
    assert_eq!(x.size(), [1, 3, 16, 24]);
    let tr = Translator::load(&fixture("port_tiny.safetensors"), Device::Cpu).unwrap();
    assert_eq!(tr.domain.map(|d| d.to_string()).as_deref(), Some("night"));
    let t = tch::no_grad(|| tr.generator.translate(x));
    let d = max_diff(&t, &io["translation_A"]);
    assert!(d < 1e-5, "G_A translation (the port's model_rec, noise off) differs by {d}");
    assert!(t.std(true).double_value(&[]) > 1e-3, "a constant translation proves nothing");

    // The other decoder and the other generator, through the whole model.
    let ck = checkpoint();
    let gan = ForkGan::new(&ForkGanConfig::tiny(), Device::Cpu);
    ck.load_into(&gan.vs_g).unwrap();
    tch::no_grad(|| {
        let z = gan.g_xy.encoder.forward(x);
        let rec = gan.g_xy.reconstruction.forward_t(&z, false);
        let d = max_diff(&rec, &io["reconstruction_A"]);
        assert!(d < 1e-5, "G_A reconstruction (the port's model_dec, plain head with bias) differs by {d}");
        let d = max_diff(&gan.g_yx.translate(x), &io["translation_B"]);
        assert!(d < 1e-5, "G_B translation differs by {d}");
    });
}

#[test]
fn the_fixture_scripts_round_trip_and_refusals_passed() {
    let rt = &record()["round_trip"];
    assert_eq!(rt["ours_to_port_to_ours_identical"], Value::Bool(true));
    assert_eq!(rt["ours_to_port_strict_loads"], 9);
    assert_eq!(rt["port_to_ours_tensors"], 2 * 18 + 8 + 6 * 2 * 7);
    let refusals: Vec<&str> =
        rt["refusals"].as_array().unwrap().iter().map(|m| m.as_str().unwrap()).collect();
    assert_eq!(refusals.len(), 5);
    for (m, what) in refusals.iter().zip([
        "missing key",
        "unexpected key",
        "has shape",
        "architecture",
        "unexpected tensor",
    ]) {
        assert!(m.starts_with("error: ") && m.contains(what), "{m}");
    }
}
