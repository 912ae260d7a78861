//! Bit-exact emulation of md4all's colour jitter and Gaussian noise on 8-bit PIL images.
//!
//! md4all ([`data/transforms.py`]) jitters PIL images, not tensors: `RandomColorJitter` calls
//! torchvision's `adjust_brightness`, `adjust_contrast`, `adjust_saturation` and `adjust_hue`, always
//! in that order, and for a PIL image those dispatch to torchvision's [`_functional_pil.py`]
//! ([`functional_pil.py`] in torchvision 0.14.1, the version md4all pinned): Pillow's
//! [`ImageEnhance`] `Brightness`, `Contrast` and `Color`, and a round trip through Pillow's `"HSV"`
//! mode. Pillow's C code rounds or truncates every one of those steps to 8 bits, so the same jitter
//! done in `f32` (torchvision's tensor path, which `augment` follows) gives different bytes: over all
//! 2^24 colours, md4all's factor sets change most channel values, by 1 to 2 levels on average and by
//! up to 18. The functions here redo Pillow's arithmetic in the same float widths (`f32` where Pillow
//! computes in C `float`, `f64` where it mixes in `double` literals) with the same truncations and
//! roundings, and reproduce Pillow byte for byte.
//!
//! Images are interleaved 8-bit RGB, `[r, g, b, r, g, b, ...]`, any number of pixels; a trailing
//! partial pixel is left as it is.
//!
//! The factors are `f32` because that loses nothing: Pillow's `Image.blend` narrows its `alpha` to a
//! C `float`, and md4all's factors come from torchvision's `ColorJitter.get_params`, which draws them
//! as `float32` (`float(torch.empty(1).uniform_(..))`).
//!
//! Checked byte for byte against Pillow 13.0 and torchvision 0.26 on x86-64 by `tests/jitter_pil.rs`.
//! The Pillow routines involved ([`Blend.c`], [`Convert.c`], `ImageEnhance.py`, `ImageStat.py`) have
//! the same arithmetic in Pillow 9.4 ([`Convert.c` at 9.4.0]), the Pillow of md4all's time.
//!
//! [`data/transforms.py`]: https://github.com/md4all/md4all/blob/main/data/transforms.py
//! [`_functional_pil.py`]: https://github.com/pytorch/vision/blob/main/torchvision/transforms/_functional_pil.py
//! [`functional_pil.py`]: https://github.com/pytorch/vision/blob/v0.14.1/torchvision/transforms/functional_pil.py
//! [`ImageEnhance`]: https://github.com/python-pillow/Pillow/blob/main/src/PIL/ImageEnhance.py
//! [`Blend.c`]: https://github.com/python-pillow/Pillow/blob/main/src/libImaging/Blend.c
//! [`Convert.c`]: https://github.com/python-pillow/Pillow/blob/main/src/libImaging/Convert.c
//! [`Convert.c` at 9.4.0]: https://github.com/python-pillow/Pillow/blob/9.4.0/src/libImaging/Convert.c

/// Pillow's `ImagingBlend` (`Blend.c`) for one channel value: `in1 + alpha * (in2 - in1)` in C
/// `float`, then cast to `UINT8`.
///
/// Pillow has two loops: for `alpha` in [0, 1] it casts straight to `UINT8` (truncation; the value
/// cannot leave [0, 255]), outside it clips to [0, 255] first and then truncates. Rust's saturating
/// float-to-int cast does both at once. Rust never fuses the multiply-add into an FMA, and neither do
/// Pillow's x86-64 wheels (checked on every input pair for 512 factors), so the `float` roundings
/// match; a Pillow build that contracts it to an FMA could differ by one level now and then.
#[inline]
fn blend(in1: u8, in2: u8, alpha: f32) -> u8 {
    let diff = f32::from(i16::from(in2) - i16::from(in1));
    (f32::from(in1) + alpha * diff) as u8
}

/// Pillow's `rgb2l` (the `L24` macro in `Convert.c`): ITU-R 601-2 luma in 16.16 fixed point, rounded
/// by the `0x8000` term.
#[inline]
fn luma(r: u8, g: u8, b: u8) -> u8 {
    ((u32::from(r) * 19595 + u32::from(g) * 38470 + u32::from(b) * 7471 + 0x8000) >> 16) as u8
}

/// Pillow's `CLIP8` macro.
#[inline]
pub(crate) fn clip8(v: i32) -> u8 {
    v.clamp(0, 255) as u8
}

/// Pillow's `rgb2hsv_row` (`Convert.c`), the `"RGB"` → `"HSV"` conversion.
///
/// The C code keeps `h`, `s` and the channel ratios in `float` but adds `double` literals (`2.0`,
/// `4.0`, `/ 6.0 + 1.0`, `* 255.0`), so those sums are formed in `f64` and narrowed back to `f32`
/// where Pillow assigns them to a `float`. H and S are truncated (`(int)`), not rounded.
fn rgb_to_hsv(r: u8, g: u8, b: u8) -> [u8; 3] {
    let maxc = r.max(g).max(b);
    let minc = r.min(g).min(b);
    if maxc == minc {
        return [0, 0, maxc];
    }
    let cr = f32::from(maxc - minc);
    let s = cr / f32::from(maxc);
    let ratio = |c: u8| f32::from(maxc - c) / cr;
    // Pillow's `2.0` and `4.0` are `double` literals, so those two sums are formed in f64 and rounded
    // to f32 only once, when assigned to the `float` h.
    let h = if r == maxc {
        ratio(b) - ratio(g)
    } else if g == maxc {
        (2.0 + f64::from(ratio(r)) - f64::from(ratio(b))) as f32
    } else {
        (4.0 + f64::from(ratio(g)) - f64::from(ratio(r))) as f32
    };
    // `fmod(h / 6.0 + 1.0, 1.0)`. h lies in [−1, 5], so the sum lies in [5/6, 11/6]: fmod is the
    // sum itself below 1 and the sum − 1 from 1 on, which is exact there (Sterbenz), so the
    // branch gives C's fmod without its libm call.
    let x = f64::from(h) / 6.0 + 1.0;
    let h = (if x >= 1.0 { x - 1.0 } else { x }) as f32;
    [clip8((f64::from(h) * 255.0) as i32), clip8((f64::from(s) * 255.0) as i32), maxc]
}

/// C's `round` (half away from zero) of a value in [0, 2^31), without the libm call that
/// x86-64's baseline instruction set needs: `x − trunc(x)` is exact there.
#[inline]
fn round_nonnegative(x: f64) -> i32 {
    let t = x as i32;
    t + (x - f64::from(t) >= 0.5) as i32
}

/// torchvision's `adjust_brightness` on a PIL image: Pillow's
/// `ImageEnhance.Brightness(img).enhance(factor)`, i.e. `Image.blend(black, img, factor)`.
///
/// Each channel becomes `factor * x` in `f32`, truncated toward zero (and clipped to 255 for
/// `factor > 1`), not rounded as torchvision's tensor path would. For example 0.8 · 255 = 204 but
/// 0.8 · 3 = 2.4 → 2.
pub fn adjust_brightness(rgb: &mut [u8], factor: f32) {
    let table = blend_table(0, factor);
    for x in rgb.chunks_exact_mut(3).flatten() {
        *x = table[*x as usize];
    }
}

/// `blend(from, x, alpha)` for every 8-bit `x`: with `from` and `alpha` fixed, a blend is a map
/// of 256 values, and looking it up gives the same bytes as computing it.
fn blend_table(from: u8, alpha: f32) -> [u8; 256] {
    std::array::from_fn(|x| blend(from, x as u8, alpha))
}

/// torchvision's `adjust_contrast` on a PIL image: Pillow's
/// `ImageEnhance.Contrast(img).enhance(factor)`.
///
/// Pillow's degenerate image is a flat grey whose level is the mean of the image's `"L"` conversion
/// (`rgb2l`, itself rounded to 8 bits per pixel), taken from `ImageStat.Stat(..).mean` (histogram sum
/// over count, in `double`) and rounded by `int(mean + 0.5)`. The image is then blended towards that
/// grey level with `Image.blend`'s `float` arithmetic and truncation. Needs the whole image, since the
/// mean is global.
pub fn adjust_contrast(rgb: &mut [u8], factor: f32) {
    let pixels = rgb.len() / 3;
    if pixels == 0 {
        return;
    }
    let sum: u64 = rgb.chunks_exact(3).map(|p| u64::from(luma(p[0], p[1], p[2]))).sum();
    let mean = sum as f64 / pixels as f64;
    // `int(mean + 0.5)` truncates; the mean is never negative, so `as u8` is the same cast.
    let grey = (mean + 0.5) as u8;
    let table = blend_table(grey, factor);
    for x in rgb.chunks_exact_mut(3).flatten() {
        *x = table[*x as usize];
    }
}

/// torchvision's `adjust_saturation` on a PIL image: Pillow's
/// `ImageEnhance.Color(img).enhance(factor)`.
///
/// The degenerate image is `img.convert("L").convert("RGB")`: each pixel's 8-bit luma (`rgb2l`,
/// rounded) copied to all three channels (`l2rgb`). Each channel is then blended from that grey
/// towards its own value with `Image.blend`'s `float` arithmetic and truncation.
pub fn adjust_saturation(rgb: &mut [u8], factor: f32) {
    // blend(grey, x, factor) for every (grey, x): 65 536 blends, a third of one 576×320 image's.
    let table: Vec<u8> = (0..=255u8).flat_map(|grey| blend_table(grey, factor)).collect();
    for p in rgb.chunks_exact_mut(3) {
        let row = &table[luma(p[0], p[1], p[2]) as usize * 256..][..256];
        for x in p.iter_mut() {
            *x = row[*x as usize];
        }
    }
}

/// torchvision's `adjust_hue` on a PIL image: `img.convert("HSV")` (Pillow's `rgb2hsv`), add
/// `int(hue_factor * 255)` to the 8-bit H channel with uint8 wrap-around, then
/// `Image.merge("HSV", ..).convert("RGB")` (Pillow's `hsv2rgb`).
///
/// The shift is `hue_factor * 255` in `double` truncated toward zero and wrapped modulo 256
/// (torchvision ≥ 0.19 writes `np.int32(..).astype(np.uint8)`; 0.14.1's `np.uint8(..)` gives the same
/// value with numpy 1.x on x86-64, e.g. −0.05 → −12 → 244). H and S are truncated to 8 bits on the
/// way in and R, G, B rounded on the way out, so even `hue_factor = 0` is not an identity: the round
/// trip alone moves some colours. Grey pixels (S = 0) come back unchanged.
///
/// # Panics
///
/// If `hue_factor` is not in [−0.5, 0.5] (or is NaN), where torchvision raises a `ValueError`.
pub fn adjust_hue(rgb: &mut [u8], hue_factor: f32) {
    assert!((-0.5..=0.5).contains(&hue_factor), "hue_factor ({hue_factor}) is not in [-0.5, 0.5]");
    let shift = (f64::from(hue_factor) * 255.0) as i32 as u8;
    let t = HsvTables::get();
    for p in rgb.chunks_exact_mut(3) {
        p.copy_from_slice(&t.shift_hue([p[0], p[1], p[2]], shift));
    }
}

/// Pillow's two HSV conversions as tables, made once from [`rgb_to_hsv`] and from the
/// arithmetic of Pillow's `hsv2rgb` (`Convert.c`), so they give the same bytes (checked on every
/// colour by the tests, against both conversions written as the C reads) at about a third of the
/// cost per pixel: no divisions and no data-dependent float chains.
///
/// In `hsv2rgb` the sector and remainder come from `h * 6.0 / 255.0` in `double`; the remainder
/// `f` and `fs = s / 255.0` are stored as `float`, and `fs * f` is a `float` product, while the
/// other products are `double`. `p`, `q` and `t` are rounded half away from zero (C `round`);
/// `h = 255` gives sector 6, which Pillow folds onto sector 0 with `i % 6`.
///
/// RGB → H depends only on which channel is the largest and which the smallest (6 cases, in
/// Pillow's order of ties), on `cr` = max − min and on `d` = max − the middle channel: the
/// smallest channel's ratio `(max − min) / cr` is exactly 1, and the other ratio is `d / cr`.
/// S depends on `cr` and max, V is max. On the way back the sector and the remainder depend on
/// H alone, `p` on S and V, and the sector's one other value (`q` in odd sectors, `t` in even
/// ones) is V times a factor that depends on H and S.
struct HsvTables {
    /// H by `(case · 256 + d) · 256 + cr`.
    hue: Vec<u8>,
    /// S by `cr · 256 + max`.
    sat: Vec<u8>,
    /// hsv → rgb: the sector (`i % 6`) by H.
    sector: [u8; 256],
    /// `1 − fs` by S (p = round(V · it)).
    p: [f64; 256],
    /// By `H · 256 + S`: `1 − fs · (1 − f)` (t) in even sectors, `1 − fs · f` (q) in odd ones.
    qt: Vec<f64>,
}

impl HsvTables {
    fn get() -> &'static Self {
        static TABLES: std::sync::OnceLock<HsvTables> = std::sync::OnceLock::new();
        TABLES.get_or_init(Self::build)
    }

    /// The colour of `case` with max 255, min `255 − cr` and middle channel `255 − d`; the
    /// cases follow [`rgb_to_hsv`]'s branches (R is the max, else G, else B) and, within each,
    /// which of the two others is the min (ties go to the first named).
    fn colour(case: usize, d: u8, cr: u8) -> [u8; 3] {
        let (max, min, mid) = (255, 255 - cr, 255 - d);
        match case {
            0 => [max, mid, min], // R max, B min
            1 => [max, min, mid], // R max, G min
            2 => [min, max, mid], // G max, R min
            3 => [mid, max, min], // G max, B min
            4 => [min, mid, max], // B max, R min
            _ => [mid, min, max], // B max, G min
        }
    }

    /// The case and `d` of a colour whose max and min differ.
    #[inline]
    fn case_of([r, g, b]: [u8; 3], max: u8) -> (usize, u8) {
        if r == max {
            if b <= g {
                (0, max - g)
            } else {
                (1, max - b)
            }
        } else if g == max {
            if r <= b {
                (2, max - b)
            } else {
                (3, max - r)
            }
        } else if r <= g {
            (4, max - g)
        } else {
            (5, max - r)
        }
    }

    fn build() -> Self {
        let mut hue = vec![0u8; 6 * 256 * 256];
        for case in 0..6 {
            for cr in 1..=255u8 {
                for d in 0..=cr {
                    hue[(case * 256 + d as usize) * 256 + cr as usize] = {
                        let [r, g, b] = Self::colour(case, d, cr);
                        rgb_to_hsv(r, g, b)[0]
                    };
                }
            }
        }
        let mut sat = vec![0u8; 256 * 256];
        for max in 1..=255u8 {
            for cr in 1..=max {
                sat[cr as usize * 256 + max as usize] = rgb_to_hsv(max, max - cr, max - cr)[1];
            }
        }
        let mut sector = [0u8; 256];
        let mut p = [0f64; 256];
        let mut qt = vec![0f64; 256 * 256];
        for h in 0..256 {
            let h6 = h as f64 * 6.0 / 255.0;
            let i = h6 as i32;
            let f = (h6 - f64::from(i)) as f32;
            sector[h] = (i % 6) as u8;
            for s in 0..256 {
                let fs = (s as f64 / 255.0) as f32;
                p[s] = 1.0 - f64::from(fs);
                qt[h * 256 + s] = if i % 2 == 0 {
                    1.0 - f64::from(fs) * (1.0 - f64::from(f))
                } else {
                    1.0 - f64::from(fs * f)
                };
            }
        }
        Self { hue, sat, sector, p, qt }
    }

    /// Pillow's `hsv2rgb(h + shift, s, v)` of `rgb_to_hsv(rgb)`, by table.
    #[inline]
    fn shift_hue(&self, rgb: [u8; 3], shift: u8) -> [u8; 3] {
        let max = rgb[0].max(rgb[1]).max(rgb[2]);
        let min = rgb[0].min(rgb[1]).min(rgb[2]);
        if max == min {
            return rgb; // S = 0: grey comes back as it was
        }
        let cr = max - min;
        let (case, d) = Self::case_of(rgb, max);
        let h = self.hue[(case * 256 + d as usize) * 256 + cr as usize].wrapping_add(shift) as usize;
        let s = self.sat[cr as usize * 256 + max as usize] as usize;
        let v = f64::from(max);
        let p = clip8(round_nonnegative(v * self.p[s]));
        let x = clip8(round_nonnegative(v * self.qt[h * 256 + s]));
        match self.sector[h] {
            0 => [max, x, p],
            1 => [x, max, p],
            2 => [p, max, x],
            3 => [p, x, max],
            4 => [x, p, max],
            _ => [max, p, x],
        }
    }
}

/// md4all's `RandomColorJitter` inner `color_jitter` with all four factors set: brightness,
/// contrast, saturation, hue, in that fixed order (md4all does not shuffle them the way
/// torchvision's `ColorJitter` does), each one rounded to 8 bits before the next.
///
/// To leave out a blend-based step pass 1.0 (Pillow's `Image.blend` copies the image for
/// `alpha == 1`); hue 0.0 still costs the lossy HSV round trip, as it does in md4all, so call the
/// single functions when md4all would skip hue (`hue: None`).
///
/// # Panics
///
/// If `hue` is not in [−0.5, 0.5], as [`adjust_hue`].
pub fn jitter(rgb: &mut [u8], brightness: f32, contrast: f32, saturation: f32, hue: f32) {
    adjust_brightness(rgb, brightness);
    adjust_contrast(rgb, contrast);
    adjust_saturation(rgb, saturation);
    adjust_hue(rgb, hue);
}

/// md4all's `RandomGaussianNoise` inner `gaussian_noise` on a PIL image, given its noise field:
/// `to_pil_image(clamp(to_tensor(img) + noise, 0, 1))`.
///
/// `noise` is the field md4all adds, `min_rand + (max_rand - min_rand) * randn`, already formed in
/// `float32`, laid out planar per channel like the `[3, H, W]` tensor it is: `noise[c * n + i]`
/// is channel `c` of pixel `i` (row-major, `i = y * W + x`), with `n = rgb.len() / 3` pixels.
///
/// Every step is `f32`, as torch does it on the CPU: `to_tensor` divides by 255 (a true division;
/// torch's CPU kernel does not multiply by 1/255, which would differ for some values), then add,
/// clamp to [0, 1], multiply by 255 and truncate toward zero (`pic.mul(255).byte()` in torchvision
/// 0.14.1, `(npimg * 255).astype(np.uint8)` in 0.26). The result is ⌊255 · clamp(x/255 + n, 0, 1)⌋:
/// a zero field gives the image back (for every 8-bit x the `f32` round trip x/255 · 255 is x again),
/// but a positive shift of less than one level is dropped, not rounded.
///
/// # Panics
///
/// If `noise.len() != rgb.len()` or `rgb.len()` is not a multiple of 3.
pub fn add_noise_truncating(rgb: &mut [u8], noise: &[f32]) {
    assert_eq!(noise.len(), rgb.len(), "noise must hold one value per channel and pixel");
    add_noise_truncating_to(&mut [rgb], noise.iter().copied());
}

/// [`add_noise_truncating`] of one noise field, given as its values in planar order (channel
/// by channel, pixels row-major within each), on every image of `images` (all of one size):
/// the field is used as it is made, without being stored.
///
/// # Panics
///
/// If the images differ in size or do not hold whole RGB pixels, or `noise` ends early.
pub fn add_noise_truncating_to(images: &mut [&mut [u8]], mut noise: impl Iterator<Item = f32>) {
    let Some(len) = images.first().map(|i| i.len()) else { return };
    assert!(len.is_multiple_of(3), "rgb holds {len} bytes, not whole RGB pixels");
    assert!(images.iter().all(|i| i.len() == len), "the images of one noise field differ in size");
    for c in 0..3 {
        for i in (c..len).step_by(3) {
            let n = noise.next().expect("noise must hold one value per channel and pixel");
            for img in images.iter_mut() {
                let v = (f32::from(img[i]) / 255.0 + n).clamp(0.0, 1.0);
                img[i] = (v * 255.0) as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn brightness_truncates() {
        // 0.8 · 3 = 2.4 → 2, 0.8 · 255 = 204.0000030 → 204, 0.8 · 100 = 80.0000012 → 80;
        // 1.2 · 250 = 300 → clipped to 255, 1.2 · 7 = 8.4 → 8.
        let mut px = [3, 255, 100];
        adjust_brightness(&mut px, 0.8);
        assert_eq!(px, [2, 204, 80]);
        let mut px = [250, 7, 0];
        adjust_brightness(&mut px, 1.2);
        assert_eq!(px, [255, 8, 0]);
    }

    /// Pillow's HSV conversions written as the C reads, with libm's `fmod`, `floor` and
    /// `round`: the reference that `rgb_to_hsv` and the tables must equal.
    fn rgb_to_hsv_libm(r: u8, g: u8, b: u8) -> [u8; 3] {
        let (maxc, minc) = (r.max(g).max(b), r.min(g).min(b));
        if maxc == minc {
            return [0, 0, maxc];
        }
        let cr = f32::from(maxc - minc);
        let s = cr / f32::from(maxc);
        let (rc, gc, bc) = (f32::from(maxc - r) / cr, f32::from(maxc - g) / cr, f32::from(maxc - b) / cr);
        let h = if r == maxc {
            bc - gc
        } else if g == maxc {
            (2.0 + f64::from(rc) - f64::from(bc)) as f32
        } else {
            (4.0 + f64::from(gc) - f64::from(rc)) as f32
        };
        let h = ((f64::from(h) / 6.0 + 1.0) % 1.0) as f32;
        [clip8((f64::from(h) * 255.0) as i32), clip8((f64::from(s) * 255.0) as i32), maxc]
    }

    fn hsv_to_rgb_libm(h: u8, s: u8, v: u8) -> [u8; 3] {
        if s == 0 {
            return [v, v, v];
        }
        let h6 = f64::from(h) * 6.0 / 255.0;
        let i = h6.floor() as i32;
        let f = (h6 - f64::from(i)) as f32;
        let fs = (f64::from(s) / 255.0) as f32;
        let vf = f64::from(v);
        let p = clip8((vf * (1.0 - f64::from(fs))).round() as i32);
        let q = clip8((vf * (1.0 - f64::from(fs * f))).round() as i32);
        let t = clip8((vf * (1.0 - f64::from(fs) * (1.0 - f64::from(f)))).round() as i32);
        match i % 6 {
            0 => [v, t, p],
            1 => [q, v, p],
            2 => [p, v, t],
            3 => [p, q, v],
            4 => [t, p, v],
            _ => [v, p, q],
        }
    }

    #[test]
    fn rgb_to_hsv_equals_the_libm_formula_on_every_colour() {
        // All 2^24 inputs in release builds; every 13th (a stride coprime to 256) in debug ones.
        let step = if cfg!(debug_assertions) { 13 } else { 1 };
        for c in (0u32..1 << 24).step_by(step) {
            let [a, b, d] = [(c >> 16) as u8, (c >> 8) as u8, c as u8];
            assert_eq!(rgb_to_hsv(a, b, d), rgb_to_hsv_libm(a, b, d), "rgb {a} {b} {d}");
        }
    }

    #[test]
    fn hue_tables_equal_the_two_conversions_on_every_colour() {
        // All 2^24 colours in release builds, every 13th (a stride coprime to 256) in debug
        // ones; shifts of 0, ±12 (md4all's ±0.05 at its ends), 127 and 128 (±0.5), and one that
        // wraps H past 255 (debug builds: 0, −12 and 128).
        let t = HsvTables::get();
        let (step, shifts): (usize, &[u8]) =
            if cfg!(debug_assertions) { (13, &[0, 244, 128]) } else { (1, &[0, 12, 244, 127, 128, 200]) };
        for &shift in shifts {
            for c in (0u32..1 << 24).step_by(step) {
                let rgb = [(c >> 16) as u8, (c >> 8) as u8, c as u8];
                let [h, s, v] = rgb_to_hsv_libm(rgb[0], rgb[1], rgb[2]);
                assert_eq!(
                    t.shift_hue(rgb, shift),
                    hsv_to_rgb_libm(h.wrapping_add(shift), s, v),
                    "{rgb:?} {shift}"
                );
            }
        }
    }

    #[test]
    fn luma_rounds() {
        // 255·19595 + 0·38470 + 0·7471 + 32768 = 5029493 → >> 16 = 76 (0.299 · 255 = 76.2).
        assert_eq!(luma(255, 0, 0), 76);
        assert_eq!(luma(0, 255, 0), 150);
        assert_eq!(luma(0, 0, 255), 29);
        // The three weights add up to 65536, so grey is kept exactly.
        assert!((0..=255).all(|v| luma(v, v, v) == v));
    }

    #[test]
    fn contrast_uses_rounded_mean_of_luma() {
        // Lumas 76 and 0: mean 38, int(38.5) = 38. Red: 38 + 0.5 · (255 − 38) = 146.5 → 146,
        // 38 + 0.5 · (0 − 38) = 19; black: 19.
        let mut px = [255, 0, 0, 0, 0, 0];
        adjust_contrast(&mut px, 0.5);
        assert_eq!(px, [146, 19, 19, 19, 19, 19]);
    }

    #[test]
    fn saturation_blends_towards_luma() {
        // Red's luma is 76: 76 + 1.5 · (255 − 76) = 344.5 → 255, 76 + 1.5 · (0 − 76) = −38 → 0.
        let mut px = [255, 0, 0];
        adjust_saturation(&mut px, 1.5);
        assert_eq!(px, [255, 0, 0]);
        // 0.5: 76 + 0.5 · 179 = 165.5 → 165 and 76 − 38 = 38.
        let mut px = [255, 0, 0];
        adjust_saturation(&mut px, 0.5);
        assert_eq!(px, [165, 38, 38]);
    }

    #[test]
    fn grey_is_unchanged_by_hue() {
        let mut px = [128, 128, 128, 0, 0, 0, 255, 255, 255];
        adjust_hue(&mut px, 0.37);
        assert_eq!(px, [128, 128, 128, 0, 0, 0, 255, 255, 255]);
    }

    #[test]
    fn hue_shift_of_primaries() {
        // Green is H = int(1/3 · 255) = 85; 0.05 · 255 = 12.75 → +12: H = 97, sector
        // floor(97 · 6 / 255) = 2, f = 0.28235, t = round(255 · (1 − (1 − f))) = 72.
        assert_eq!(rgb_to_hsv(0, 255, 0), [85, 255, 255]);
        let mut px = [0, 255, 0];
        adjust_hue(&mut px, 0.05);
        assert_eq!(px, [0, 255, 72]);
        // Red (H = 0) shifted by −0.05 wraps to H = 244: sector 5, f = 0.74118,
        // q = round(255 · (1 − f)) = 66.
        let mut px = [255, 0, 0];
        adjust_hue(&mut px, -0.05);
        assert_eq!(px, [255, 0, 66]);
    }

    #[test]
    fn hue_zero_is_a_lossy_round_trip() {
        // (255, 128, 0): H = int(128/255/6 · 255) = 21, back to G = round(255 · 21 · 6 / 255) = 126.
        let mut px = [255, 128, 0];
        adjust_hue(&mut px, 0.0);
        assert_eq!(px, [255, 126, 0]);
    }

    #[test]
    #[should_panic(expected = "not in [-0.5, 0.5]")]
    fn hue_out_of_range_panics() {
        adjust_hue(&mut [1, 2, 3], 0.6);
    }

    #[test]
    fn noise_truncates_and_is_planar() {
        // Zero noise is an identity; 100/255 + 0.003 = 0.3951569 → · 255 = 100.765 → 100, not 101.
        let src: Vec<u8> = (0..=255).collect::<Vec<u8>>().repeat(3);
        let mut px = src.clone();
        add_noise_truncating(&mut px, &vec![0.0; src.len()]);
        assert_eq!(px, src);
        let mut px = [100, 100, 100];
        add_noise_truncating(&mut px, &[0.003, 0.004, -0.003]);
        assert_eq!(px, [100, 101, 99]);
        // Two pixels; channel 0's values come first, then channel 1's, then channel 2's.
        let mut px = [0, 0, 0, 255, 255, 255];
        add_noise_truncating(&mut px, &[0.5, -1.0, 0.25, 0.1, 0.0, -0.5]);
        assert_eq!(px, [127, 63, 0, 0, 255, 127]);
    }

    #[test]
    fn unit_factors_keep_blends_exact() {
        let src: Vec<u8> = (0..=255).collect::<Vec<u8>>().repeat(3);
        let mut px = src.clone();
        adjust_brightness(&mut px, 1.0);
        adjust_contrast(&mut px, 1.0);
        adjust_saturation(&mut px, 1.0);
        assert_eq!(px, src);
    }
}
