//! Depth maps as 16-bit PNGs, the KITTI convention: value = round(depth·256), 0 = invalid.
use image::{ImageBuffer, Luma};
use std::path::Path;

/// The largest depth a 16-bit PNG can hold (m).
pub const MAX_DEPTH: f32 = 65535.0 / 256.0;

/// Encodes metres (≤ 0, non-finite or beyond [`MAX_DEPTH`] = invalid) to the PNG's values.
pub fn encode(depth: &[f32]) -> Vec<u16> {
    depth
        .iter()
        .map(
            |&d| {
                if d.is_finite() && d > 0.0 && d <= MAX_DEPTH {
                    (d * 256.0).round().max(1.0) as u16
                } else {
                    0
                }
            },
        )
        .collect()
}

/// Writes a `width`×`height` depth map in metres.
pub fn write(path: &Path, width: u32, height: u32, depth: &[f32]) -> image::ImageResult<()> {
    let img: ImageBuffer<Luma<u16>, Vec<u16>> =
        ImageBuffer::from_raw(width, height, encode(depth)).expect("depth buffer matches its size");
    img.save(path)
}

/// Reads a depth PNG into metres (0 = invalid) with its size.
pub fn read(path: &Path) -> image::ImageResult<(u32, u32, Vec<f32>)> {
    let img = image::open(path)?;
    if !matches!(img.color(), image::ColorType::L16) {
        return Err(image::ImageError::Unsupported(image::error::UnsupportedError::from_format_and_kind(
            image::error::ImageFormatHint::Exact(image::ImageFormat::Png),
            image::error::UnsupportedErrorKind::GenericFeature(format!(
                "a depth map must be a 16-bit grey PNG, this one is {:?}",
                img.color()
            )),
        )));
    }
    let img = img.into_luma16();
    let (w, h) = img.dimensions();
    Ok((w, h, img.into_raw().into_iter().map(|v| v as f32 / 256.0).collect()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kitti_encoding_round_trips() {
        assert_eq!(
            encode(&[0.0, -1.0, f32::NAN, f32::INFINITY, 1.0, 12.3456, 300.0]),
            [0, 0, 0, 0, 256, 3160, 0]
        );
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.png");
        write(&p, 2, 1, &[1.5, 0.0]).unwrap();
        let (w, h, d) = read(&p).unwrap();
        assert_eq!((w, h), (2, 1));
        assert_eq!(d, [1.5, 0.0]);
        image::RgbImage::new(2, 1).save(&p).unwrap();
        assert!(read(&p).unwrap_err().to_string().contains("16-bit grey PNG"));
    }
}
