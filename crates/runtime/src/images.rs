//! Tensor ↔ image conversion and sample grids (the PNGs people look at).
use image::{Rgb, RgbImage};
use tch::{Kind, Tensor};

/// An RGB image from a `[3, H, W]` (or `[1, H, W]`, replicated) float tensor in [0, 1].
pub fn tensor_to_rgb(t: &Tensor) -> RgbImage {
    let t = t.detach().to_device(tch::Device::Cpu).to_kind(Kind::Float);
    let t = if t.dim() == 4 { t.squeeze_dim(0) } else { t };
    let t = if t.size()[0] == 1 { t.expand([3, -1, -1], false) } else { t };
    let (h, w) = (t.size()[1] as u32, t.size()[2] as u32);
    let hwc = (t.permute([1, 2, 0]).clamp(0.0, 1.0) * 255.0).round().to_kind(Kind::Uint8).contiguous();
    let mut buf = vec![0u8; (h * w * 3) as usize];
    let numel = buf.len();
    hwc.copy_data(&mut buf, numel);
    RgbImage::from_raw(w, h, buf).expect("buffer matches size")
}

/// A `[3, H, W]` float tensor in [0, 1] from an RGB image.
pub fn rgb_to_tensor(img: &RgbImage) -> Tensor {
    let (w, h) = img.dimensions();
    Tensor::from_slice(img.as_raw()).view([h as i64, w as i64, 3]).permute([2, 0, 1]).to_kind(Kind::Float)
        / 255.0
}

/// Tiles `rows` of images into one picture with a `pad`-pixel dark border; cells are placed at
/// the largest cell size, smaller images top-left in their cell.
pub fn grid(rows: &[Vec<RgbImage>], pad: u32) -> RgbImage {
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0) as u32;
    let cell_w = rows.iter().flatten().map(|i| i.width()).max().unwrap_or(0);
    let cell_h = rows.iter().flatten().map(|i| i.height()).max().unwrap_or(0);
    let width = cols * cell_w + (cols + 1) * pad;
    let height = rows.len() as u32 * cell_h + (rows.len() as u32 + 1) * pad;
    let mut out = RgbImage::from_pixel(width.max(1), height.max(1), Rgb([24, 24, 24]));
    for (r, row) in rows.iter().enumerate() {
        for (c, img) in row.iter().enumerate() {
            let x0 = pad + c as u32 * (cell_w + pad);
            let y0 = pad + r as u32 * (cell_h + pad);
            image::imageops::replace(&mut out, img, x0 as i64, y0 as i64);
        }
    }
    out
}

/// PNG bytes of an RGB image.
pub fn png_bytes(img: &RgbImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).expect("PNG encoding to memory cannot fail");
    out.into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tensor_image_round_trip() {
        let t = Tensor::from_slice(&[0.0f32, 0.5, 1.0, 0.25, 0.75, 2.0]).view([3, 1, 2]);
        let img = tensor_to_rgb(&t);
        assert_eq!(img.dimensions(), (2, 1));
        // pixel (0,0) takes channel values t[:,0,0] = (0, 1, 0.75); 2.0 clamps to 255.
        assert_eq!(img.get_pixel(0, 0).0, [0, 255, 191]);
        assert_eq!(img.get_pixel(1, 0).0, [128, 64, 255]);
        let back = rgb_to_tensor(&img);
        assert_eq!(back.size(), [3, 1, 2]);
        assert!((back.double_value(&[1, 0, 1]) - 64.0 / 255.0).abs() < 1e-6);
    }

    #[test]
    fn grid_places_cells_with_padding() {
        let a = RgbImage::from_pixel(2, 1, Rgb([255, 0, 0]));
        let b = RgbImage::from_pixel(2, 1, Rgb([0, 255, 0]));
        let g = grid(&[vec![a.clone(), b], vec![a]], 1);
        assert_eq!(g.dimensions(), (7, 5));
        assert_eq!(g.get_pixel(1, 1).0, [255, 0, 0]);
        assert_eq!(g.get_pixel(4, 1).0, [0, 255, 0]);
        assert_eq!(g.get_pixel(1, 3).0, [255, 0, 0]);
        assert_eq!(g.get_pixel(0, 0).0, [24, 24, 24]);
        assert_eq!(g.get_pixel(4, 3).0, [24, 24, 24]);
    }
}
