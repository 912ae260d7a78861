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

/// A `width`×`height` depth map in metres as PNG file bytes (16-bit grey; the encoder stores
/// the samples big-endian, as PNG requires).
pub fn png_bytes(width: u32, height: u32, depth: &[f32]) -> image::ImageResult<Vec<u8>> {
    let img: ImageBuffer<Luma<u16>, Vec<u16>> =
        ImageBuffer::from_raw(width, height, encode(depth)).expect("depth buffer matches its size");
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png)?;
    Ok(bytes.into_inner())
}

/// Writes a `width`×`height` depth map in metres, atomically.
pub fn write(path: &Path, width: u32, height: u32, depth: &[f32]) -> image::ImageResult<()> {
    let bytes = png_bytes(width, height, depth)?;
    md4all_runtime::fsutil::write_atomic(path, &bytes).map_err(image::ImageError::IoError)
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

    /// 1.5 m = 384 = 0x0180 reads back as 384 (a byte swap would give 0x8001 = 128 m).
    #[test]
    fn samples_are_stored_big_endian() {
        let bytes = png_bytes(1, 1, &[1.5]).unwrap();
        let img = image::load_from_memory(&bytes).unwrap().into_luma16();
        assert_eq!(img.get_pixel(0, 0).0[0], 384);
    }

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
