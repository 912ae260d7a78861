//! The PIL-exact jitter and noise against Pillow + torchvision, byte for byte.
//!
//! The fixture comes from `scripts/fixtures/jitter_pil.py` (Pillow 13.0, torchvision 0.26): one
//! 8×6 RGB image, each single operation at several factors, the composed md4all jitter for three
//! factor sets and md4all's Gaussian noise step with a fixed float32 field.

use md4all_dataset::pil;
use serde_json::Value;

const FIXTURE: &str = include_str!("fixtures/jitter_pil.json");

fn fixture() -> Value {
    serde_json::from_str(FIXTURE).expect("fixture is valid JSON")
}

fn bytes(v: &Value) -> Vec<u8> {
    v.as_array()
        .expect("an array of bytes")
        .iter()
        .map(|x| u8::try_from(x.as_u64().expect("an integer")).expect("a byte"))
        .collect()
}

/// The factors are stored as float32 bit patterns too, so no decimal parsing is involved.
fn f32_bits(v: &Value) -> f32 {
    f32::from_bits(u32::try_from(v.as_u64().expect("an integer")).expect("32 bits"))
}

/// Panics with every differing byte, so a failure shows how far off and where.
fn assert_bytes_eq(got: &[u8], want: &[u8], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let diffs: Vec<String> = got
        .iter()
        .zip(want)
        .enumerate()
        .filter(|(_, (g, w))| g != w)
        .map(|(i, (g, w))| format!("pixel {} channel {}: got {g}, want {w}", i / 3, i % 3))
        .collect();
    assert!(diffs.is_empty(), "{what}: {} bytes differ:\n{}", diffs.len(), diffs.join("\n"));
}

#[test]
fn fixture_shape() {
    let fx = fixture();
    let (w, h) = (fx["width"].as_u64().unwrap() as usize, fx["height"].as_u64().unwrap() as usize);
    assert_eq!(bytes(&fx["image"]).len(), w * h * 3);
    assert_eq!(fx["single"].as_array().unwrap().len(), 13);
    assert_eq!(fx["jitter"].as_array().unwrap().len(), 3);
    assert_eq!(fx["noise"]["cases"].as_array().unwrap().len(), 2);
}

#[test]
fn single_operations_match_pillow() {
    let fx = fixture();
    let image = bytes(&fx["image"]);
    for case in fx["single"].as_array().unwrap() {
        let op = case["op"].as_str().unwrap();
        let factor = f32_bits(&case["factor_bits"]);
        // serde_json's default float parsing may be an f64 ulp off, which narrowing to f32 absorbs.
        assert_eq!(factor, case["factor"].as_f64().unwrap() as f32, "{op}: factor bits");
        let mut got = image.clone();
        match op {
            "brightness" => pil::adjust_brightness(&mut got, factor),
            "contrast" => pil::adjust_contrast(&mut got, factor),
            "saturation" => pil::adjust_saturation(&mut got, factor),
            "hue" => pil::adjust_hue(&mut got, factor),
            other => panic!("unknown op {other}"),
        }
        assert_bytes_eq(&got, &bytes(&case["out"]), &format!("{op} {factor}"));
    }
}

#[test]
fn composed_jitter_matches_md4all() {
    let fx = fixture();
    let image = bytes(&fx["image"]);
    for case in fx["jitter"].as_array().unwrap() {
        let [b, c, s, h] =
            ["brightness", "contrast", "saturation", "hue"].map(|k| f32_bits(&case[format!("{k}_bits")]));
        let mut got = image.clone();
        pil::jitter(&mut got, b, c, s, h);
        assert_bytes_eq(&got, &bytes(&case["out"]), &format!("jitter b={b} c={c} s={s} h={h}"));
    }
}

#[test]
fn gaussian_noise_matches_md4all() {
    let fx = fixture();
    let noise = &fx["noise"];
    let field: Vec<f32> = noise["field_bits"].as_array().unwrap().iter().map(f32_bits).collect();
    for case in noise["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let mut got = bytes(&case["in"]);
        pil::add_noise_truncating(&mut got, &field);
        assert_bytes_eq(&got, &bytes(&case["out"]), &format!("noise on {name}"));
    }
}

#[test]
fn noise_input_is_the_first_jitter_output() {
    let fx = fixture();
    assert_eq!(bytes(&fx["noise"]["cases"][0]["in"]), bytes(&fx["image"]));
    assert_eq!(bytes(&fx["noise"]["cases"][1]["in"]), bytes(&fx["jitter"][0]["out"]));
}
