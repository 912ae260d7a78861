//! Image decoding, cropping, resizing and md4all's augmentations.
//!
//! Images are planar f32 RGB in [0, 1] (`[3, H, W]`, the layout tensors take). Colour jitter
//! follows torchvision's tensor definitions (`transforms/_functional_tensor.py`): one parameter
//! set and one order of the four operations per sample, shared by all its frames.
use crate::rng::{SampleRng, StreamRng};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A planar RGB image, `data[c·H·W + y·W + x]`, values in [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct Planar {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl Planar {
    pub fn plane(&self) -> usize {
        (self.width * self.height) as usize
    }

    pub fn from_rgb8(width: u32, height: u32, rgb: &[u8]) -> Self {
        let n = (width * height) as usize;
        let mut data = vec![0.0f32; 3 * n];
        let (r, rest) = data.split_at_mut(n);
        let (g, b) = rest.split_at_mut(n);
        for (((px, r), g), b) in rgb.chunks_exact(3).zip(r).zip(g).zip(b) {
            *r = px[0] as f32 / 255.0;
            *g = px[1] as f32 / 255.0;
            *b = px[2] as f32 / 255.0;
        }
        Self { width, height, data }
    }

    /// The `width`×`height` window at (`left`, `top`).
    pub fn crop(&self, left: u32, top: u32, width: u32, height: u32) -> Self {
        let mut data = Vec::with_capacity((3 * width * height) as usize);
        for c in 0..3 {
            for y in top..top + height {
                let row = (c * self.height + y) * self.width;
                data.extend_from_slice(&self.data[(row + left) as usize..(row + left + width) as usize]);
            }
        }
        Self { width, height, data }
    }

    /// The image as interleaved 8-bit RGB; values are rounded, so an image decoded from 8 bits
    /// comes back exactly.
    pub fn to_rgb8(&self) -> Vec<u8> {
        let n = self.plane();
        let (r, g, b) = (&self.data[..n], &self.data[n..2 * n], &self.data[2 * n..3 * n]);
        let mut out = vec![0u8; 3 * n];
        for (((px, r), g), b) in out.chunks_exact_mut(3).zip(r).zip(g).zip(b) {
            px[0] = to_level(*r);
            px[1] = to_level(*g);
            px[2] = to_level(*b);
        }
        out
    }

    /// Replaces the pixels by interleaved 8-bit RGB of the same size (x/255, as `to_tensor`).
    pub fn set_rgb8(&mut self, rgb: &[u8]) {
        *self = Self::from_rgb8(self.width, self.height, rgb);
    }

    /// Mirrors the image left to right.
    pub fn flip_horizontal(&mut self) {
        let w = self.width as usize;
        for row in self.data.chunks_exact_mut(w) {
            row.reverse();
        }
    }
}

/// Pinhole intrinsics `[fx, fy, cx, cy]` in pixels, pixel centres at integer coordinates.
pub type Intrinsics = [f64; 4];

/// The intrinsics of the mirrored image: u′ = W − 1 − u, so cx′ = W − 1 − cx.
pub fn flip_intrinsics(k: Intrinsics, width: u32) -> Intrinsics {
    [k[0], k[1], width as f64 - 1.0 - k[2], k[3]]
}

/// Fractions of the source image cut away on each side before resizing (RobotCar: bottom 0.2).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Crop {
    pub top: f64,
    pub bottom: f64,
    pub left: f64,
    pub right: f64,
}

impl Crop {
    /// Parses `none` or `SIDE=FRACTION,…` (sides top, bottom, left, right), e.g. `bottom=0.2`.
    pub fn parse(s: &str) -> Result<Self, String> {
        let mut c = Self::default();
        if s.trim() == "none" {
            return Ok(c);
        }
        for part in s.split(',') {
            let (side, v) =
                part.split_once('=').ok_or_else(|| format!("crop '{part}': expected SIDE=FRACTION"))?;
            let v: f64 = v.trim().parse().map_err(|_| format!("crop '{part}': '{v}' is not a number"))?;
            if !(0.0..1.0).contains(&v) {
                return Err(format!("crop '{part}': a fraction in [0, 1) is expected"));
            }
            match side.trim() {
                "top" => c.top = v,
                "bottom" => c.bottom = v,
                "left" => c.left = v,
                "right" => c.right = v,
                other => {
                    return Err(format!("crop '{part}': unknown side '{other}' (top, bottom, left, right)"))
                }
            }
        }
        Ok(c)
    }

    /// The kept rectangle `(left, top, width, height)` of a `w`×`h` source, whole pixels.
    pub fn rect(&self, w: u32, h: u32) -> (u32, u32, u32, u32) {
        let l = (self.left * w as f64).round() as u32;
        let t = (self.top * h as f64).round() as u32;
        let r = (self.right * w as f64).round() as u32;
        let b = (self.bottom * h as f64).round() as u32;
        (l, t, w.saturating_sub(l + r).max(1), h.saturating_sub(t + b).max(1))
    }
}

/// How pinhole intrinsics follow an image that is cropped and resized to the network size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum IntrinsicsScaling {
    /// md4all (`data/transforms.py`, `Crop` then `Resize`): the crop shifts the principal point by
    /// its offset, then both rows of K are multiplied by the network size over the *source* image
    /// size, f′ = f·W′/W and c′ = (c − offset)·W′/W, with no half-pixel term. With a crop the scale
    /// is still the uncropped one: on RobotCar (1280×960, top 1280×768 kept, 544×320) fy and cy
    /// are multiplied by 320/960 although the image rows shrink by 320/768 (docs/parity.md).
    #[default]
    Md4all,
    /// Pixel centres at integer coordinates and the crop's own scale:
    /// f′ = f·s, c′ = (c − offset + ½)·s − ½ with s = W′/crop width (rows: H′/crop height).
    PixelCentre,
}

/// Intrinsics after cropping `rect` out of a `source`-sized image and resizing the crop to
/// `width`×`height`, by `mode`.
pub fn scale_intrinsics(
    k: Intrinsics,
    rect: (u32, u32, u32, u32),
    source: (u32, u32),
    width: u32,
    height: u32,
    mode: IntrinsicsScaling,
) -> Intrinsics {
    match mode {
        IntrinsicsScaling::PixelCentre => crop_resize_intrinsics(k, rect, width, height),
        IntrinsicsScaling::Md4all => {
            let (l, t, _, _) = rect;
            let (sx, sy) = (width as f64 / source.0 as f64, height as f64 / source.1 as f64);
            [k[0] * sx, k[1] * sy, (k[2] - l as f64) * sx, (k[3] - t as f64) * sy]
        }
    }
}

/// Intrinsics after cropping `rect` out of the source and resizing it to `width`×`height`:
/// f′ = f·s, c′ = (c − offset + ½)·s − ½ ([`IntrinsicsScaling::PixelCentre`]).
pub fn crop_resize_intrinsics(
    k: Intrinsics,
    rect: (u32, u32, u32, u32),
    width: u32,
    height: u32,
) -> Intrinsics {
    let (l, t, w, h) = rect;
    let (sx, sy) = (width as f64 / w as f64, height as f64 / h as f64);
    [k[0] * sx, k[1] * sy, (k[2] - l as f64 + 0.5) * sx - 0.5, (k[3] - t as f64 + 0.5) * sy - 0.5]
}

#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error("{path}: cannot read image: {cause}")]
    Decode { path: String, cause: String },
    #[error("{path}: resize failed: {cause}")]
    Resize { path: String, cause: String },
}

/// Decodes an image, crops it and resizes it to `width`×`height` with a Lanczos-3 filter;
/// returns it with its source size.
pub fn load(path: &Path, crop: &Crop, width: u32, height: u32) -> Result<(Planar, (u32, u32)), LoadError> {
    let (img, source) = load_rgb8(path, crop, width, height)?;
    Ok((Planar::from_rgb8(width, height, img.as_raw()), source))
}

/// [`load`]'s pixels as 8-bit RGB, before they become floats (what `md4all-data prepare` writes).
pub fn load_rgb8(
    path: &Path,
    crop: &Crop,
    width: u32,
    height: u32,
) -> Result<(image::RgbImage, (u32, u32)), LoadError> {
    load_rgb8_with(path, crop, width, height, Reduction::None)
}

/// How a decoded image reaches the network size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Reduction {
    /// One Lanczos-3 resize from the decoded size (md4all's one PIL resize).
    #[default]
    None,
    /// First the mean of f×f pixel blocks, with the largest f of 2, 4, 8 that keeps the crop at
    /// least the network size, then the Lanczos-3 resize: what a JPEG decoder's DCT scaling gives
    /// (libjpeg's 1/f output is close to the block mean), at a quarter or less of the resize's
    /// cost. docs/design/data.md §4.8 measures both.
    Box,
}

/// The block size of [`Reduction::Box`] for a `rect` (`left, top, width, height`) brought to
/// `width`×`height`: 8, 4, 2 or 1.
pub fn box_factor(rect: (u32, u32, u32, u32), width: u32, height: u32) -> u32 {
    [8, 4, 2].into_iter().find(|f| rect.2 / f >= width && rect.3 / f >= height).unwrap_or(1)
}

/// The mean of `f`×`f` blocks of `img` (a last partial row or column of blocks is dropped),
/// rounded half up.
pub fn box_reduce(img: &image::RgbImage, f: u32) -> image::RgbImage {
    let (w, h) = img.dimensions();
    let (ow, oh) = (w / f, h / f);
    let src = img.as_raw();
    assert!(f.is_power_of_two(), "box_reduce takes a block size of 1, 2, 4 or 8, not {f}");
    // n = f² is a power of two: the rounded mean is a shift, not a division per value.
    let (f, n) = (f as usize, f * f);
    let shift = n.trailing_zeros();
    let (stride, used) = (w as usize * 3, ow as usize * f * 3);
    let mut out = vec![0u8; ow as usize * oh as usize * 3];
    // Column sums of f rows first (a straight, vectorizable add over the row), then the sums of
    // f neighbouring columns.
    if f == 2 {
        // The common case (nuScenes' 1600×900 to 576×320), written out: four values per output.
        for (y, row) in out.chunks_exact_mut(ow as usize * 3).enumerate() {
            let (a, b) = (&src[2 * y * stride..][..used], &src[(2 * y + 1) * stride..][..used]);
            for ((o, a), b) in row.chunks_exact_mut(3).zip(a.chunks_exact(6)).zip(b.chunks_exact(6)) {
                for c in 0..3 {
                    let sum = u16::from(a[c]) + u16::from(a[c + 3]) + u16::from(b[c]) + u16::from(b[c + 3]);
                    o[c] = ((sum + 2) >> 2) as u8;
                }
            }
        }
        return image::RgbImage::from_raw(ow, oh, out).expect("the reduced buffer matches its size");
    }
    let mut cols = vec![0u16; used];
    for (y, row) in out.chunks_exact_mut(ow as usize * 3).enumerate() {
        for (c, &v) in cols.iter_mut().zip(&src[y * f * stride..][..used]) {
            *c = u16::from(v);
        }
        for r in 1..f {
            for (c, &v) in cols.iter_mut().zip(&src[(y * f + r) * stride..][..used]) {
                *c += u16::from(v);
            }
        }
        for (o, block) in row.chunks_exact_mut(3).zip(cols.chunks_exact(3 * f)) {
            let mut sum = [0u32; 3];
            for px in block.chunks_exact(3) {
                sum[0] += u32::from(px[0]);
                sum[1] += u32::from(px[1]);
                sum[2] += u32::from(px[2]);
            }
            for (o, s) in o.iter_mut().zip(sum) {
                *o = ((s + n / 2) >> shift) as u8;
            }
        }
    }
    image::RgbImage::from_raw(ow, oh, out).expect("the reduced buffer matches its size")
}

/// [`load_rgb8`] with a choice of [`Reduction`].
pub fn load_rgb8_with(
    path: &Path,
    crop: &Crop,
    width: u32,
    height: u32,
    reduction: Reduction,
) -> Result<(image::RgbImage, (u32, u32)), LoadError> {
    let decode = |cause: String| LoadError::Decode { path: path.display().to_string(), cause };
    let img = image::ImageReader::open(path)
        .map_err(|e| decode(e.to_string()))?
        .with_guessed_format()
        .map_err(|e| decode(e.to_string()))?
        .decode()
        .map_err(|e| decode(e.to_string()))?
        .into_rgb8();
    let (sw, sh) = img.dimensions();
    let rect = crop.rect(sw, sh);
    if rect == (0, 0, sw, sh) && (sw, sh) == (width, height) {
        return Ok((img, (sw, sh)));
    }
    let f = match reduction {
        Reduction::None => 1,
        Reduction::Box => box_factor(rect, width, height),
    };
    let resized = if f == 1 {
        crop_resize_rgb(img, rect, width, height)
    } else {
        crop_resize_reduced(&box_reduce(&img, f), rect, f, width, height)
    }
    .map_err(|cause| LoadError::Resize { path: path.display().to_string(), cause })?;
    Ok((resized, (sw, sh)))
}

/// Cuts `rect` (`left, top, width, height`) out of `img` and resizes it to `width`×`height`
/// with Pillow's Lanczos filter, as md4all's `Crop` then `Resize` do: the filter reads no pixel
/// outside the cut (the intrinsics follow [`crop_resize_intrinsics`]).
pub fn crop_resize_rgb(
    img: image::RgbImage,
    rect: (u32, u32, u32, u32),
    width: u32,
    height: u32,
) -> Result<image::RgbImage, String> {
    let (sw, sh) = img.dimensions();
    let (l, t, w, h) = rect;
    if w == 0 || h == 0 || l + w > sw || t + h > sh || width == 0 || height == 0 {
        return Err(format!("cannot cut {w}x{h}+{l}+{t} out of {sw}x{sh} and resize it to {width}x{height}"));
    }
    Ok(crate::resample::resize(&img, rect, (0.0, 0.0, w as f64, h as f64), width, height))
}

/// The crop `rect` (in the pixels of the full image) of an image box-reduced by `f`, resized to
/// `width`×`height`: the rectangle falls between the reduced pixels, so it is Pillow's `box`
/// on the whole reduced image.
fn crop_resize_reduced(
    img: &image::RgbImage,
    rect: (u32, u32, u32, u32),
    f: u32,
    width: u32,
    height: u32,
) -> Result<image::RgbImage, String> {
    let (rw, rh) = img.dimensions();
    let f = f as f64;
    let (l, t) = (rect.0 as f64 / f, rect.1 as f64 / f);
    let (r, b) =
        (((rect.0 + rect.2) as f64 / f).min(rw as f64), ((rect.1 + rect.3) as f64 / f).min(rh as f64));
    if r <= l || b <= t || width == 0 || height == 0 {
        return Err(format!(
            "cannot resize the crop {rect:?} of a {rw}x{rh} image reduced by {f} to {width}x{height}"
        ));
    }
    Ok(crate::resample::resize(img, (0, 0, rw, rh), (l, t, r, b), width, height))
}

/// `(v · 255).round().clamp(0, 255) as u8` (half away from zero, NaN → 0), without the libm
/// `roundf` call that x86-64's baseline instruction set needs: the truncation and the exact
/// difference `x − trunc(x)` (Sterbenz) give the same level for every `f32`.
#[inline]
fn to_level(v: f32) -> u8 {
    let x = v * 255.0;
    if x.is_nan() || x <= 0.0 {
        return 0;
    }
    let t = x as i32; // truncates; saturates above i32::MAX
    let up = (x - t as f32 >= 0.5) as i32;
    t.saturating_add(up).min(255) as u8
}

/// The order of the four jitter operations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum JitterOrder {
    /// md4all's `RandomColorJitter`: brightness, contrast, saturation, hue, always.
    Fixed,
    /// torchvision's `ColorJitter`: a random permutation per sample.
    Random,
}

/// A config written before `order` existed drew a random order.
fn random_order() -> JitterOrder {
    JitterOrder::Random
}

/// Colour-jitter ranges (md4all: brightness, contrast, saturation ∈ [0.8, 1.2], hue ∈ ±0.05).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JitterConfig {
    pub brightness: f64,
    pub contrast: f64,
    pub saturation: f64,
    pub hue: f64,
    /// md4all: fixed (brightness, contrast, saturation, hue); torchvision's `ColorJitter`: random.
    #[serde(default = "random_order")]
    pub order: JitterOrder,
}

impl Default for JitterConfig {
    fn default() -> Self {
        Self { brightness: 0.2, contrast: 0.2, saturation: 0.2, hue: 0.05, order: JitterOrder::Fixed }
    }
}

/// The arithmetic of the colour jitter and the noise.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PixelArithmetic {
    /// md4all: its augmentations run on 8-bit PIL images, so every jitter operation and the
    /// noise are rounded or truncated to 8 bits as Pillow and torchvision do (`crate::pil`).
    Pil8,
    /// f32 throughout, as torchvision's tensor functions.
    #[default]
    Float,
}

/// One sample's jitter: the order of the four operations and their factors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Jitter {
    /// 0 brightness, 1 contrast, 2 saturation, 3 hue (torchvision's `fn_idx`).
    pub order: [usize; 4],
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub hue: f32,
}

impl Jitter {
    /// Draws like torchvision's `ColorJitter.get_params`: a random order (kept only with
    /// [`JitterOrder::Random`]; drawn either way, so both orders see the same factors), factors
    /// uniform in [1 − b, 1 + b] and hue in [−h, h].
    pub fn draw(cfg: &JitterConfig, rng: &mut SampleRng) -> Self {
        let p = rng.permutation(4);
        let order = match cfg.order {
            JitterOrder::Random => [p[0], p[1], p[2], p[3]],
            JitterOrder::Fixed => [0, 1, 2, 3],
        };
        let brightness = rng.range(1.0 - cfg.brightness, 1.0 + cfg.brightness) as f32;
        let contrast = rng.range(1.0 - cfg.contrast, 1.0 + cfg.contrast) as f32;
        let saturation = rng.range(1.0 - cfg.saturation, 1.0 + cfg.saturation) as f32;
        let hue = rng.range(-cfg.hue, cfg.hue) as f32;
        Self { order, brightness, contrast, saturation, hue }
    }

    /// Applies the jitter in f32 ([`PixelArithmetic::Float`]).
    pub fn apply(&self, img: &mut Planar) {
        for op in self.order {
            match op {
                0 => adjust_brightness(img, self.brightness),
                1 => adjust_contrast(img, self.contrast),
                2 => adjust_saturation(img, self.saturation),
                _ => adjust_hue(img, self.hue),
            }
        }
    }

    /// Applies the jitter in `arithmetic`.
    pub fn apply_with(&self, img: &mut Planar, arithmetic: PixelArithmetic) {
        if arithmetic == PixelArithmetic::Float {
            return self.apply(img);
        }
        let mut rgb = img.to_rgb8();
        self.apply_rgb8(&mut rgb);
        img.set_rgb8(&rgb);
    }

    /// The 8-bit (PIL) jitter on interleaved RGB.
    pub fn apply_rgb8(&self, rgb: &mut [u8]) {
        for op in self.order {
            match op {
                0 => crate::pil::adjust_brightness(rgb, self.brightness),
                1 => crate::pil::adjust_contrast(rgb, self.contrast),
                2 => crate::pil::adjust_saturation(rgb, self.saturation),
                _ => crate::pil::adjust_hue(rgb, self.hue),
            }
        }
    }
}

fn grayscale(r: f32, g: f32, b: f32) -> f32 {
    0.2989 * r + 0.587 * g + 0.114 * b
}

/// torchvision `_blend`: (ratio·a + (1 − ratio)·b) clamped to [0, 1].
fn blend(a: f32, b: f32, ratio: f32) -> f32 {
    (ratio * a + (1.0 - ratio) * b).clamp(0.0, 1.0)
}

pub fn adjust_brightness(img: &mut Planar, f: f32) {
    for x in &mut img.data {
        *x = blend(*x, 0.0, f);
    }
}

/// Blends towards the mean of the image's greyscale.
pub fn adjust_contrast(img: &mut Planar, f: f32) {
    let n = img.plane();
    let (r, rest) = img.data.split_at(n);
    let (g, b) = rest.split_at(n);
    let sum: f64 = (0..n).map(|i| grayscale(r[i], g[i], b[i]) as f64).sum();
    let mean = (sum / n as f64) as f32;
    for x in &mut img.data {
        *x = blend(*x, mean, f);
    }
}

/// Blends each pixel towards its own greyscale.
pub fn adjust_saturation(img: &mut Planar, f: f32) {
    let n = img.plane();
    for i in 0..n {
        let gray = grayscale(img.data[i], img.data[n + i], img.data[2 * n + i]);
        for c in 0..3 {
            let x = &mut img.data[c * n + i];
            *x = blend(*x, gray, f);
        }
    }
}

/// Rotates the hue by `f` turns through torchvision's RGB→HSV→RGB.
pub fn adjust_hue(img: &mut Planar, f: f32) {
    let n = img.plane();
    for i in 0..n {
        let (r, g, b) = (img.data[i], img.data[n + i], img.data[2 * n + i]);
        let maxc = r.max(g).max(b);
        let minc = r.min(g).min(b);
        let eqc = maxc == minc;
        let cr = maxc - minc;
        let s = cr / if eqc { 1.0 } else { maxc };
        let div = if eqc { 1.0 } else { cr };
        let (rc, gc, bc) = ((maxc - r) / div, (maxc - g) / div, (maxc - b) / div);
        let h = if maxc == r {
            bc - gc
        } else if maxc == g {
            2.0 + rc - bc
        } else {
            4.0 + gc - rc
        };
        let h = (h / 6.0 + 1.0) % 1.0;
        let h = (h + f).rem_euclid(1.0);
        let v = maxc;
        let i6 = (h * 6.0).floor();
        let fr = h * 6.0 - i6;
        let p = (v * (1.0 - s)).clamp(0.0, 1.0);
        let q = (v * (1.0 - s * fr)).clamp(0.0, 1.0);
        let t = (v * (1.0 - s * (1.0 - fr))).clamp(0.0, 1.0);
        let (nr, ng, nb) = match (i6 as i32).rem_euclid(6) {
            0 => (v, t, p),
            1 => (q, v, p),
            2 => (p, v, t),
            3 => (p, q, v),
            4 => (t, p, v),
            _ => (v, p, q),
        };
        img.data[i] = nr;
        img.data[n + i] = ng;
        img.data[2 * n + i] = nb;
    }
}

/// md4all's noise augmentation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseConfig {
    /// Share of samples whose inputs get noise. md4all: 0.5 for md4all-DD on nuScenes; 0 for its
    /// baselines and for RobotCar.
    pub probability: f64,
    /// md4all's code: gaussian; the paper's text: uniform.
    pub kind: NoiseKind,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NoiseKind {
    /// The paper's text: per pixel and channel, u ~ U(0.005, 0.05).
    Uniform,
    /// md4all's code (`RandomGaussianNoise`): 0.005 + 0.045·n, n ~ N(0, 1).
    Gaussian,
}

impl Default for NoiseConfig {
    fn default() -> Self {
        Self { probability: 0.5, kind: NoiseKind::Gaussian }
    }
}

/// A noise field for one frame (`len` values), added to every input copy of that frame.
///
/// One draw of `rng` seeds a [`StreamRng`] that gives the field's values; normals come from
/// the ziggurat method (`rand_distr`'s `StandardNormal`), about one 64-bit draw each. md4all's
/// `torch.randn` values cannot be reproduced by any other generator, so only the distribution
/// is md4all's (docs/design/data.md §4.3).
pub fn noise_field(kind: NoiseKind, len: usize, rng: &mut SampleRng) -> Vec<f32> {
    noise_values(kind, rng.next_u64()).take(len).collect()
}

/// The values of the noise field whose stream `seed` is (the `rng` draw of [`noise_field`]),
/// one at a time.
pub fn noise_values(kind: NoiseKind, seed: u64) -> impl Iterator<Item = f32> {
    use rand_distr::Distribution;
    let mut stream = StreamRng::new(seed);
    std::iter::repeat_with(move || match kind {
        NoiseKind::Uniform => (0.005 + 0.045 * stream.uniform()) as f32,
        NoiseKind::Gaussian => {
            let n: f64 = rand_distr::StandardNormal.sample(&mut stream);
            (0.005 + 0.045 * n) as f32
        }
    })
}

/// Adds a noise field and clamps to [0, 1].
pub fn add_noise(img: &mut Planar, field: &[f32]) {
    for (x, n) in img.data.iter_mut().zip(field) {
        *x = (*x + n).clamp(0.0, 1.0);
    }
}

/// Adds a noise field in `arithmetic`: clamped to [0, 1], and with [`PixelArithmetic::Pil8`]
/// truncated back to 8 bits as md4all's `to_pil_image` does.
pub fn add_noise_with(img: &mut Planar, field: &[f32], arithmetic: PixelArithmetic) {
    match arithmetic {
        PixelArithmetic::Float => add_noise(img, field),
        PixelArithmetic::Pil8 => {
            let mut rgb = img.to_rgb8();
            crate::pil::add_noise_truncating(&mut rgb, field);
            img.set_rgb8(&rgb);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Purpose;

    #[test]
    fn flip_mirrors_pixels_and_the_principal_point() {
        let mut img = Planar { width: 4, height: 1, data: (0..12).map(|v| v as f32).collect() };
        img.flip_horizontal();
        assert_eq!(img.data[..4], [3.0, 2.0, 1.0, 0.0]);
        // A point at u = 1 (cx = 1 means it sits on the optical axis) lands at u′ = 2 = W − 1 − 1.
        assert_eq!(flip_intrinsics([2.0, 2.0, 1.0, 0.5], 4), [2.0, 2.0, 2.0, 0.5]);
        // The centre of a symmetric camera, (W − 1)/2, stays put.
        assert_eq!(flip_intrinsics([2.0, 2.0, 1.5, 0.5], 4)[2], 1.5);
    }

    #[test]
    fn box_reduction_averages_blocks_and_picks_the_largest_factor_that_fits() {
        // 5×2 pixels: the 2×2 blocks of columns 0–1 and 2–3; column 4 is dropped.
        let px: Vec<u8> = [[0, 10, 20], [2, 10, 21], [4, 0, 0], [6, 0, 1], [99, 99, 99]]
            .iter()
            .chain(&[[1, 10, 20], [1, 11, 20], [4, 0, 255], [6, 1, 255], [99, 99, 99]])
            .flatten()
            .copied()
            .collect();
        let img = image::RgbImage::from_raw(5, 2, px).unwrap();
        let half = box_reduce(&img, 2);
        assert_eq!(half.dimensions(), (2, 1));
        // (0+2+1+1)/4 = 1, (10+10+10+11)/4 = 10.25 → 10, (20+21+20+20)/4 = 20.25 → 20;
        // (4+6+4+6)/4 = 5, (0+0+0+1)/4 → 0, (0+1+255+255)/4 = 127.75 → 128 (half up).
        assert_eq!(half.as_raw(), &[1, 10, 20, 5, 0, 128]);
        assert_eq!(box_factor((0, 0, 1600, 900), 576, 320), 2);
        assert_eq!(box_factor((0, 0, 1280, 768), 544, 320), 2);
        assert_eq!(box_factor((0, 0, 1600, 900), 192, 108), 8);
        assert_eq!(box_factor((0, 0, 1600, 900), 201, 112), 4);
        assert_eq!(box_factor((0, 0, 1000, 600), 576, 320), 1);
    }

    #[test]
    fn box_reduction_equals_the_plain_block_mean_for_every_factor() {
        let mut rng = SampleRng::new(5, 0, 0, Purpose::Noise);
        let img =
            image::RgbImage::from_fn(37, 21, |_, _| image::Rgb([0; 3].map(|_: u8| rng.below(256) as u8)));
        for f in [2u32, 4, 8] {
            let got = box_reduce(&img, f);
            assert_eq!(got.dimensions(), (37 / f, 21 / f));
            for (x, y, px) in got.enumerate_pixels() {
                for c in 0..3 {
                    let sum: u32 =
                        (0..f * f).map(|k| img.get_pixel(x * f + k % f, y * f + k / f)[c] as u32).sum();
                    assert_eq!(px[c] as u32, (sum + f * f / 2) / (f * f), "f {f} at ({x}, {y}) channel {c}");
                }
            }
        }
    }

    #[test]
    fn box_reduction_stays_within_two_levels_of_one_resize_on_average() {
        // A smooth picture with edges, 4× the network size: both paths see the same scene.
        let (w, h) = (384u32, 128u32);
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            let edge = if (x / 37 + y / 23) % 2 == 0 { 60 } else { 0 };
            image::Rgb([(x * 255 / w) as u8, (y * 255 / h) as u8 / 2 + edge, ((x + y) % 256) as u8 / 2])
        });
        let dir = std::env::temp_dir().join(format!("md4all-box-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("frame.png");
        img.save(&path).unwrap();
        let crop = Crop { bottom: 0.25, ..Crop::default() };
        let full = load_rgb8_with(&path, &crop, 96, 24, Reduction::None).unwrap().0;
        let boxed = load_rgb8_with(&path, &crop, 96, 24, Reduction::Box).unwrap().0;
        std::fs::remove_dir_all(&dir).unwrap();
        let d: Vec<i32> =
            full.as_raw().iter().zip(boxed.as_raw()).map(|(a, b)| (*a as i32 - *b as i32).abs()).collect();
        let mean = d.iter().sum::<i32>() as f64 / d.len() as f64;
        assert!(mean < 2.0 && mean > 0.0, "mean |d| {mean}");
        assert!(*d.iter().max().unwrap() <= 64, "max |d| {}", d.iter().max().unwrap());
    }

    #[test]
    fn levels_round_as_f32_round_does() {
        let reference = |v: f32| (v * 255.0).round().clamp(0.0, 255.0) as u8;
        // A dense grid over [−2, 2], and around every half level the value and its 8 nearest
        // f32 neighbours on each side, where rounding turns.
        for k in 0..=400_000 {
            let v = -2.0 + 4.0 * k as f32 / 400_000.0;
            assert_eq!(to_level(v), reference(v), "{v}");
        }
        for level in 0..=256 {
            let half = (level as f32 - 0.5) / 255.0;
            for d in -8i32..=8 {
                let v = f32::from_bits(half.abs().to_bits().wrapping_add_signed(d)).copysign(half);
                assert_eq!(to_level(v), reference(v), "{v}");
            }
        }
        for v in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30, 0.5 / 255.0, 254.5 / 255.0, -0.0] {
            assert_eq!(to_level(v), reference(v), "{v}");
        }
        for level in 0..=255u8 {
            assert_eq!(to_level(level as f32 / 255.0), level);
        }
    }

    #[test]
    fn crops_parse() {
        assert_eq!(Crop::parse("none").unwrap(), Crop::default());
        assert_eq!(Crop::parse("bottom=0.2").unwrap(), Crop { bottom: 0.2, ..Default::default() });
        assert_eq!(
            Crop::parse("top=0.1, left=0.05").unwrap(),
            Crop { top: 0.1, left: 0.05, ..Default::default() }
        );
        assert!(Crop::parse("bottom").unwrap_err().contains("SIDE=FRACTION"));
        assert!(Crop::parse("middle=0.1").unwrap_err().contains("unknown side"));
        assert!(Crop::parse("top=1.5").unwrap_err().contains("[0, 1)"));
    }

    #[test]
    fn crop_and_resize_move_the_intrinsics() {
        // RobotCar: 1280×960, drop the bottom 20 % (192 rows), resize 1280×768 → 544×320.
        let crop = Crop { bottom: 0.2, ..Default::default() };
        let rect = crop.rect(1280, 960);
        assert_eq!(rect, (0, 0, 1280, 768));
        let k = crop_resize_intrinsics([983.0, 983.0, 643.6, 484.4], rect, 544, 320);
        assert!((k[0] - 983.0 * 544.0 / 1280.0).abs() < 1e-9);
        assert!((k[1] - 983.0 * 320.0 / 768.0).abs() < 1e-9, "fy scales by 320/768, not 320/960");
        assert!((k[3] - ((484.4 + 0.5) * 320.0 / 768.0 - 0.5)).abs() < 1e-9);
        // Cropping the left 10 px shifts cx by 10 at scale 1.
        let k = crop_resize_intrinsics([1.0, 1.0, 50.0, 20.0], (10, 0, 90, 40), 90, 40);
        assert_eq!(k, [1.0, 1.0, 40.0, 20.0]);
    }

    #[test]
    fn noise_range_and_kinds() {
        let mut rng = SampleRng::new(1, 0, 0, Purpose::Noise);
        let u = noise_field(NoiseKind::Uniform, 30_000, &mut rng);
        assert!(u.iter().all(|&x| (0.005..0.05).contains(&x)));
        let mean = u.iter().map(|&x| x as f64).sum::<f64>() / u.len() as f64;
        assert!((mean - 0.0275).abs() < 5e-4, "{mean}");
        let g = noise_field(NoiseKind::Gaussian, 30_000, &mut rng);
        let gm = g.iter().map(|&x| x as f64).sum::<f64>() / g.len() as f64;
        let gs = (g.iter().map(|&x| (x as f64 - gm).powi(2)).sum::<f64>() / g.len() as f64).sqrt();
        assert!((gm - 0.005).abs() < 1e-3 && (gs - 0.045).abs() < 1e-3, "{gm} {gs}");
        // The tails of N(0.005, 0.045²): P(|z| > k) for k = 1, 2, 3 is 0.3173, 0.0455, 0.0027
        // (binomial standard errors at 200 000 draws: 0.0010, 0.0005, 0.0001).
        let z: Vec<f64> = noise_field(NoiseKind::Gaussian, 200_000, &mut rng)
            .iter()
            .map(|&x| (x as f64 - 0.005) / 0.045)
            .collect();
        for (k, p) in [(1.0, 0.3173), (2.0, 0.0455), (3.0, 0.0027)] {
            let share = z.iter().filter(|v| v.abs() > k).count() as f64 / z.len() as f64;
            assert!(
                (share - p).abs() < 5.0 * (p * (1.0 - p) / z.len() as f64).sqrt(),
                "P(|z| > {k}) = {share}"
            );
        }
        let above = z.iter().filter(|&&v| v > 0.0).count() as f64 / z.len() as f64;
        assert!((above - 0.5).abs() < 0.006, "P(z > 0) = {above}");
        let mut img = Planar { width: 2, height: 1, data: vec![0.99, 0.0, 0.5, 0.5, 0.2, 0.2] };
        add_noise(&mut img, &[0.04, -0.01, 0.01, 0.0, 0.0, 0.0]);
        assert_eq!(img.data[..3], [1.0, 0.0, 0.51]);
    }
}
