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

/// Images side by side, each at its own width (top-aligned), `pad` pixels apart.
pub fn hstack(images: &[RgbImage], pad: u32) -> RgbImage {
    let width = images.iter().map(|i| i.width()).sum::<u32>() + pad * images.len().saturating_sub(1) as u32;
    let height = images.iter().map(|i| i.height()).max().unwrap_or(0);
    let mut out = RgbImage::from_pixel(width.max(1), height.max(1), Rgb([24, 24, 24]));
    let mut x = 0;
    for img in images {
        image::imageops::replace(&mut out, img, x as i64, 0);
        x += img.width() + pad;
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
    fn hstack_keeps_each_width() {
        let a = RgbImage::from_pixel(3, 2, Rgb([255, 0, 0]));
        let b = RgbImage::from_pixel(1, 1, Rgb([0, 255, 0]));
        let h = hstack(&[a, b], 1);
        assert_eq!(h.dimensions(), (5, 2));
        assert_eq!(h.get_pixel(2, 1).0, [255, 0, 0]);
        assert_eq!(h.get_pixel(3, 0).0, [24, 24, 24]);
        assert_eq!(h.get_pixel(4, 0).0, [0, 255, 0]);
        assert_eq!(h.get_pixel(4, 1).0, [24, 24, 24]);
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

/// Magma-like colour map control points (dark purple → orange → pale yellow).
const MAGMA: [[f32; 3]; 9] = [
    [0.001, 0.000, 0.014],
    [0.113, 0.065, 0.277],
    [0.316, 0.071, 0.485],
    [0.512, 0.128, 0.504],
    [0.710, 0.212, 0.478],
    [0.894, 0.310, 0.386],
    [0.985, 0.522, 0.382],
    [0.996, 0.752, 0.524],
    [0.987, 0.991, 0.750],
];

/// The colour of `t` in [0, 1] on the magma-like map.
pub fn magma(t: f32) -> [u8; 3] {
    let x = t.clamp(0.0, 1.0) * (MAGMA.len() - 1) as f32;
    let i = (x.floor() as usize).min(MAGMA.len() - 2);
    let f = x - i as f32;
    let (a, b) = (MAGMA[i], MAGMA[i + 1]);
    [0, 1, 2].map(|k| ((a[k] + (b[k] - a[k]) * f) * 255.0).round() as u8)
}

/// A depth map (metres, 0 = invalid) coloured by inverse depth, near = bright, scaled so the
/// 95th percentile of inverse depth is the top of the map (as Monodepth2 shows disparity);
/// invalid pixels are black. `dilate` > 0 grows sparse points to squares.
pub fn colorize_depth(depth: &[f32], width: u32, height: u32, dilate: u32) -> RgbImage {
    colorize_depth_scaled(depth, width, height, dilate).0
}

/// [`colorize_depth`], also returning the inverse depth (1/m) that maps to the top of the map
/// (0 when nothing is valid), for a [`colour_bar`].
pub fn colorize_depth_scaled(depth: &[f32], width: u32, height: u32, dilate: u32) -> (RgbImage, f32) {
    let mut inv: Vec<f32> = depth.iter().filter(|d| **d > 0.0 && d.is_finite()).map(|d| 1.0 / d).collect();
    if inv.is_empty() {
        return (RgbImage::new(width, height), 0.0);
    }
    let k = ((inv.len() - 1) as f32 * 0.95) as usize;
    let (_, p95, _) = inv.select_nth_unstable_by(k, f32::total_cmp);
    let vmax = p95.max(1e-6);
    (colorize_depth_vmax(depth, width, height, dilate, vmax), vmax)
}

/// [`colorize_depth`] on a given scale: inverse depth `vmax` (1/m) is the top of the map, so
/// several maps (a prediction and its ground truth) share one colour scale.
pub fn colorize_depth_vmax(depth: &[f32], width: u32, height: u32, dilate: u32, vmax: f32) -> RgbImage {
    let mut img = RgbImage::new(width, height);
    let vmax = vmax.max(1e-6);
    let r = dilate as i64;
    for v in 0..height as i64 {
        for u in 0..width as i64 {
            let d = depth[(v * width as i64 + u) as usize];
            if !(d > 0.0 && d.is_finite()) {
                continue;
            }
            let c = Rgb(magma(1.0 / d / vmax));
            for dv in -r..=r {
                for du in -r..=r {
                    let (x, y) = (u + du, v + dv);
                    if x >= 0 && y >= 0 && x < width as i64 && y < height as i64 {
                        img.put_pixel(x as u32, y as u32, c);
                    }
                }
            }
        }
    }
    img
}

/// 3×5 glyphs of the digits, '.', 'm' and '∞' (as '~'), one row per 3 bits (MSB left).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        'm' => [0, 0, 7, 7, 5],
        '~' => [0, 0, 5, 2, 5],
        _ => return None,
    })
}

/// Draws `text` (digits, '.', 'm') at (x, y) with pixel size `scale`.
pub fn draw_text(img: &mut RgbImage, x: u32, y: u32, text: &str, scale: u32, colour: [u8; 3]) {
    let mut cx = x;
    for c in text.chars() {
        if let Some(g) = glyph(c) {
            for (row, bits) in g.iter().enumerate() {
                for col in 0..3u32 {
                    if bits & (4 >> col) != 0 {
                        for dy in 0..scale {
                            for dx in 0..scale {
                                let (px, py) = (cx + col * scale + dx, y + row as u32 * scale + dy);
                                if px < img.width() && py < img.height() {
                                    img.put_pixel(px, py, Rgb(colour));
                                }
                            }
                        }
                    }
                }
            }
        }
        cx += 4 * scale;
    }
}

/// A vertical colour bar for a map of [`colorize_depth_scaled`] with top inverse depth `vmax`:
/// the magma ramp from near (top) to infinity (bottom), labelled with the depth in metres at
/// 1, 1/2, 1/4 and 1/8 of the ramp.
pub fn colour_bar(height: u32, vmax: f32) -> RgbImage {
    let scale = if height >= 160 { 2 } else { 1 };
    let (bar_w, label_w) = (12, 6 * 4 * scale + 4);
    let mut img = RgbImage::from_pixel(bar_w + label_w, height, Rgb([255, 255, 255]));
    for y in 0..height {
        let t = 1.0 - y as f32 / (height - 1).max(1) as f32;
        for x in 0..bar_w {
            img.put_pixel(x, y, Rgb(magma(t)));
        }
    }
    if vmax > 0.0 {
        for frac in [1.0f32, 0.5, 0.25, 0.125] {
            let y = ((1.0 - frac) * (height - 1) as f32) as u32;
            let metres = 1.0 / (vmax * frac);
            let text = if metres < 10.0 { format!("{metres:.1}m") } else { format!("{metres:.0}m") };
            let ty = y
                .saturating_sub(if frac < 1.0 { 2 * scale } else { 0 })
                .min(height.saturating_sub(5 * scale));
            draw_text(&mut img, bar_w + 2, ty, &text, scale, [0, 0, 0]);
        }
    }
    img
}

#[cfg(test)]
mod colormap_tests {
    use super::*;

    #[test]
    fn colormap_ends_and_depth_scaling() {
        assert_eq!(magma(0.0), [0, 0, 4]);
        assert_eq!(magma(1.0), [252, 253, 191]);
        assert_eq!(magma(2.0), magma(1.0));
        // 20 pixels at 1..20 m: the 95th percentile of inverse depth is 1/2 m (index 18 of 19
        // ascending), so 2 m and nearer saturate, 4 m sits at 0.5, invalid stays black.
        let mut depth: Vec<f32> = (1..=20).map(|d| d as f32).collect();
        depth.push(0.0);
        let img = colorize_depth(&depth, 21, 1, 0);
        assert_eq!(img.get_pixel(0, 0).0, magma(1.0));
        assert_eq!(img.get_pixel(1, 0).0, magma(1.0));
        assert_eq!(img.get_pixel(3, 0).0, magma(0.5));
        assert_eq!(img.get_pixel(20, 0).0, [0, 0, 0]);
        let (_, vmax) = colorize_depth_scaled(&depth, 21, 1, 0);
        assert_eq!(vmax, 0.5);
    }

    #[test]
    fn colour_bar_ramps_from_near_to_far_and_is_labelled() {
        let bar = colour_bar(100, 0.5);
        assert_eq!(bar.get_pixel(0, 0).0, magma(1.0));
        assert_eq!(bar.get_pixel(0, 99).0, magma(0.0));
        // The label area holds dark text pixels (the "2.0m" at the top).
        let dark = (12..bar.width())
            .flat_map(|x| (0..6).map(move |y| (x, y)))
            .filter(|&(x, y)| bar.get_pixel(x, y).0 == [0, 0, 0])
            .count();
        assert!(dark > 10, "{dark} text pixels");
    }
}
