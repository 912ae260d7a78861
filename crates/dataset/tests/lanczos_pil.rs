//! The loaders' Lanczos-3 crop and resize (`augment::crop_resize_rgb`) against Pillow's
//! `Image.resize(size, LANCZOS, box=...)`, the resize md4all's data pipeline uses.
//!
//! The fixture comes from `scripts/fixtures/lanczos_pil.py` (Pillow 13.0): one 40×30 RGB image,
//! a downscale, a crop then downscale, an upscale and a bottom crop. Both run Pillow's order of
//! passes (horizontal, then vertical, through an 8-bit image); with fast_image_resize's own order
//! the downscale is up to 5 levels off at the image's sharp wraps. What is left comes from the
//! filter windows: Pillow starts a window at `trunc(centre − support + 0.5)` and so leaves out
//! the first pixel whose weight is not zero when the scale is an even integer (the bottom crop's
//! 2:1), which fast_image_resize keeps; and Pillow's weights have 22 fraction bits where
//! fast_image_resize's 8-bit path uses 16-bit ones (the upscale's rare 1-level steps). At most 2
//! levels.

use md4all_dataset::augment::crop_resize_rgb;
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

fn u32s(v: &Value) -> Vec<u32> {
    v.as_array().expect("an array").iter().map(|x| x.as_u64().expect("an integer") as u32).collect()
}

#[test]
fn crop_resize_gives_pillows_lanczos_bytes_or_within_two_levels() {
    let fixture: Value = serde_json::from_str(FIXTURE).expect("fixture is valid JSON");
    let wh = u32s(&fixture["source"]);
    let cases = fixture["cases"].as_array().expect("cases");
    assert_eq!(cases.len(), 4);
    for case in cases {
        let name = case["name"].as_str().expect("a name");
        let r = u32s(&case["rect"]);
        let size = u32s(&case["size"]);
        let want: Vec<u8> = u32s(&case["rgb"]).into_iter().map(|b| b as u8).collect();
        let got = crop_resize_rgb(source(wh[0], wh[1]), (r[0], r[1], r[2], r[3]), size[0], size[1])
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(got.dimensions(), (size[0], size[1]), "{name}");
        let got = got.into_raw();
        assert_eq!(got.len(), want.len(), "{name}");
        let tolerance = match name {
            "downscale" | "crop_then_downscale" => 0,
            _ => 2,
        };
        let off: Vec<(usize, u8, u8)> = (got.iter().zip(&want).enumerate())
            .filter(|(_, (g, w))| g.abs_diff(**w) > tolerance)
            .map(|(i, (g, w))| (i, *g, *w))
            .collect();
        assert!(
            off.is_empty(),
            "{name}: {} bytes off by more than {tolerance} (index, ours, Pillow): {:?}",
            off.len(),
            &off[..off.len().min(12)]
        );
    }
}
