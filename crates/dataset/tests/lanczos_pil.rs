//! The port of Pillow's Lanczos resampling (`resample::resize`) and the loaders' crop and resize
//! (`augment::crop_resize_rgb`) against Pillow itself, byte for byte.
//!
//! The fixture comes from `scripts/fixtures/lanczos_pil.py` (Pillow 13.0): one 40×30 RGB image
//! with ramps and sharp wraps; crops resized as md4all's `Crop` and `Resize` transforms do
//! (`Image.crop`, then `Image.resize(size, LANCZOS)`), and fractional boxes
//! (`Image.resize(size, LANCZOS, box=...)`).

use md4all_dataset::{augment::crop_resize_rgb, resample};
use serde_json::Value;

const FIXTURE: &str = include_str!("fixtures/lanczos_pil.json");

fn source(w: u32, h: u32) -> image::RgbImage {
    image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            ((7 * x + 3 * y) % 256) as u8,
            ((5 * x * y + 11) % 256) as u8,
            ((255 + 256 - 4 * x - 2 * y) % 256) as u8,
        ])
    })
}

fn numbers(v: &Value) -> Vec<f64> {
    v.as_array().expect("an array").iter().map(|x| x.as_f64().expect("a number")).collect()
}

/// Panics with the differing bytes, so a failure shows how far off and where.
fn assert_bytes_eq(got: &[u8], want: &[f64], name: &str) {
    assert_eq!(got.len(), want.len(), "{name}");
    let off: Vec<(usize, u8, f64)> = (got.iter().zip(want).enumerate())
        .filter(|(_, (g, w))| f64::from(**g) != **w)
        .map(|(i, (g, w))| (i, *g, *w))
        .collect();
    assert!(
        off.is_empty(),
        "{name}: {} bytes differ (index, ours, Pillow): {:?}",
        off.len(),
        &off[..off.len().min(12)]
    );
}

#[test]
fn crops_resize_to_pillows_bytes() {
    let fixture: Value = serde_json::from_str(FIXTURE).expect("fixture is valid JSON");
    let wh = numbers(&fixture["source"]);
    let img = source(wh[0] as u32, wh[1] as u32);
    let cases = fixture["cases"].as_array().expect("cases");
    assert_eq!(cases.len(), 5);
    for case in cases {
        let name = case["name"].as_str().expect("a name");
        let r: Vec<u32> = numbers(&case["rect"]).into_iter().map(|v| v as u32).collect();
        let size = numbers(&case["size"]);
        let got = crop_resize_rgb(img.clone(), (r[0], r[1], r[2], r[3]), size[0] as u32, size[1] as u32)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(got.dimensions(), (size[0] as u32, size[1] as u32), "{name}");
        assert_bytes_eq(got.as_raw(), &numbers(&case["rgb"]), name);
    }
}

#[test]
fn fractional_boxes_resize_to_pillows_bytes() {
    let fixture: Value = serde_json::from_str(FIXTURE).expect("fixture is valid JSON");
    let wh = numbers(&fixture["source"]);
    let (w, h) = (wh[0] as u32, wh[1] as u32);
    let img = source(w, h);
    let boxes = fixture["boxes"].as_array().expect("boxes");
    assert_eq!(boxes.len(), 2);
    for case in boxes {
        let name = case["name"].as_str().expect("a name");
        let b = numbers(&case["box"]);
        let size = numbers(&case["size"]);
        let got =
            resample::resize(&img, (0, 0, w, h), (b[0], b[1], b[2], b[3]), size[0] as u32, size[1] as u32);
        assert_bytes_eq(got.as_raw(), &numbers(&case["rgb"]), name);
    }
}

#[test]
fn a_bad_crop_is_an_error_not_a_panic() {
    let err = crop_resize_rgb(source(40, 30), (30, 0, 20, 30), 10, 10).unwrap_err();
    assert!(err.contains("20x30+30+0") && err.contains("40x30"), "{err}");
}
