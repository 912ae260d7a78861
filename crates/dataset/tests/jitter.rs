//! Colour jitter against torchvision's own functions (fixture made by
//! scripts/fixtures/jitter_torchvision.py with torch 2.11 / torchvision 0.26).
use md4all_dataset::augment::{
    adjust_brightness, adjust_contrast, adjust_hue, adjust_saturation, Jitter, Planar,
};

fn fixture() -> serde_json::Value {
    serde_json::from_str(include_str!("fixtures/jitter.json")).unwrap()
}

fn input(f: &serde_json::Value) -> Planar {
    let data: Vec<f32> = f["input"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
    Planar { width: 5, height: 4, data }
}

fn assert_close(name: &str, got: &Planar, f: &serde_json::Value) {
    let want = f["cases"][name].as_array().unwrap();
    assert_eq!(want.len(), got.data.len());
    for (i, (g, w)) in got.data.iter().zip(want).enumerate() {
        let w = w.as_f64().unwrap() as f32;
        assert!((g - w).abs() < 2e-6, "{name}[{i}]: {g} vs torchvision {w}");
    }
}

#[test]
fn single_operations_match_torchvision() {
    let f = fixture();
    type Op = fn(&mut Planar, f32);
    let ops: [(&str, Op, f32); 8] = [
        ("brightness_1.15", adjust_brightness, 1.15),
        ("brightness_0.8", adjust_brightness, 0.8),
        ("contrast_0.85", adjust_contrast, 0.85),
        ("contrast_1.2", adjust_contrast, 1.2),
        ("saturation_1.2", adjust_saturation, 1.2),
        ("saturation_0.8", adjust_saturation, 0.8),
        ("hue_0.05", adjust_hue, 0.05),
        ("hue_-0.04", adjust_hue, -0.04),
    ];
    for (name, op, factor) in ops {
        let mut img = input(&f);
        op(&mut img, factor);
        assert_close(name, &img, &f);
    }
}

#[test]
fn composed_jitter_in_a_given_order_matches_torchvision() {
    let f = fixture();
    let mut img = input(&f);
    Jitter { order: [2, 0, 3, 1], brightness: 1.1, contrast: 0.9, saturation: 1.15, hue: -0.03 }
        .apply(&mut img);
    assert_close("jitter_2031", &img, &f);
    let mut img = input(&f);
    Jitter { order: [3, 1, 2, 0], brightness: 0.85, contrast: 1.18, saturation: 0.82, hue: 0.045 }
        .apply(&mut img);
    assert_close("jitter_3120", &img, &f);
}
