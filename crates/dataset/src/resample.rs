//! Pillow's Lanczos resampling of 8-bit RGB images, byte for byte.
//!
//! md4all's data pipeline crops and resizes camera images with Pillow
//! (`Image.resize(size, Image.LANCZOS)` through torchvision's `Resize`), so the `md4all` presets
//! resize the same way. This is Pillow's algorithm (`src/libImaging/Resample.c`, Pillow 13):
//! separable filters whose weights are computed in f64, normalised to sum 1 and rounded to 22
//! fraction bits; a horizontal pass into an 8-bit image over the rows the vertical filter reads,
//! then the vertical pass; each sum starts at one half, is shifted down and clipped to 0..=255.
//! `tests/lanczos_pil.rs` compares it with Pillow's own output
//! (`scripts/fixtures/lanczos_pil.py`).

use image::RgbImage;
use rayon::prelude::*;

/// Fraction bits of the fixed-point weights for 8-bit images (`32 - 8 - 2` in Pillow).
const PRECISION_BITS: u32 = 22;
/// 1.0 in those fixed-point weights.
const ONE: f64 = (1u32 << PRECISION_BITS) as f64;

/// Pillow's Lanczos window: `sinc(x)·sinc(x/3)` on `[-3, 3)`.
fn lanczos(x: f64) -> f64 {
    fn sinc(x: f64) -> f64 {
        if x == 0.0 {
            return 1.0;
        }
        let x = x * std::f64::consts::PI;
        x.sin() / x
    }
    if (-3.0..3.0).contains(&x) {
        sinc(x) * sinc(x / 3.0)
    } else {
        0.0
    }
}
const SUPPORT: f64 = 3.0;

/// One output pixel's filter: the first source pixel it reads and its fixed-point weights.
struct Taps {
    start: usize,
    weights: Vec<i32>,
}

/// Pillow's `precompute_coeffs` and `normalize_coeffs_8bpc`: the filters that bring
/// `[in0, in1)` of a line of `in_size` pixels to `out_size` pixels.
fn filters(in_size: usize, in0: f64, in1: f64, out_size: usize) -> Vec<Taps> {
    let scale = (in1 - in0) / out_size as f64;
    let filter_scale = scale.max(1.0);
    let support = SUPPORT * filter_scale;
    let ss = 1.0 / filter_scale;
    (0..out_size)
        .map(|xx| {
            let center = in0 + (xx as f64 + 0.5) * scale;
            // C casts truncate toward zero; a negative start is clamped to 0 either way.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).clamp(0, in_size as i64) as usize;
            let k: Vec<f64> =
                (xmin..xmax.max(xmin)).map(|x| lanczos((x as f64 - center + 0.5) * ss)).collect();
            let ww: f64 = k.iter().sum();
            let weights = k
                .iter()
                .map(|&w| {
                    let w = if ww != 0.0 { w / ww } else { w };
                    (if w < 0.0 { -0.5 + w * ONE } else { 0.5 + w * ONE }) as i32
                })
                .collect();
            Taps { start: xmin, weights }
        })
        .collect()
}

/// Resample.c's `clip8`: a fixed-point sum back to 8 bits, clipped (Pillow's `CLIP8`).
#[inline]
fn clip8(sum: i32) -> u8 {
    crate::pil::clip8(sum >> PRECISION_BITS)
}

const HALF: i32 = 1 << (PRECISION_BITS - 1);

/// Writes the `h` rows of `w` RGB pixels that `row(y)` gives as `w` rows of `h` pixels
/// (`dst[x][y] = row(y)[x]`), in tiles that stay in the cache.
fn transpose<'a>(row: impl Fn(usize) -> &'a [u8], w: usize, h: usize, dst: &mut [u8]) {
    const TILE: usize = 32;
    for y0 in (0..h).step_by(TILE) {
        let rows: Vec<&[u8]> = (y0..(y0 + TILE).min(h)).map(&row).collect();
        for x0 in (0..w).step_by(TILE) {
            for x in x0..(x0 + TILE).min(w) {
                let out = &mut dst[(x * h + y0) * 3..][..rows.len() * 3];
                for (o, r) in out.chunks_exact_mut(3).zip(&rows) {
                    o.copy_from_slice(&r[x * 3..x * 3 + 3]);
                }
            }
        }
    }
}

/// One output row of the vertical pass: `lines` holds the rows the filter reads, one after
/// another; the sums run along the row, which the compiler turns into vector code.
fn vertical_row(dst: &mut [u8], lines: &[u8], weights: &[i32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU was just found to have AVX2.
        return unsafe { vertical_row_avx2(dst, lines, weights) };
    }
    vertical_row_body(dst, lines, weights)
}

/// [`vertical_row_body`] compiled for AVX2 (x86-64's baseline, SSE2, has no 32-bit vector
/// multiply); the integer arithmetic, and so every byte, is the same.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn vertical_row_avx2(dst: &mut [u8], lines: &[u8], weights: &[i32]) {
    vertical_row_body(dst, lines, weights)
}

#[inline(always)]
fn vertical_row_body(dst: &mut [u8], lines: &[u8], weights: &[i32]) {
    let n = dst.len();
    let mut sums = vec![HALF; n];
    for (line, &k) in lines.chunks_exact(n).zip(weights) {
        for (s, &p) in sums.iter_mut().zip(line) {
            *s += i32::from(p) * k;
        }
    }
    for (d, s) in dst.iter_mut().zip(sums) {
        *d = clip8(s);
    }
}

/// Pillow's `Image.resize((width, height), LANCZOS, box)` of the `region` (`left, top, width,
/// height`) of `img`, as if the region had been cut out first (`Image.crop`), with `bx`
/// (`left, top, right, bottom`) in the region's pixels.
pub fn resize(
    img: &RgbImage,
    region: (u32, u32, u32, u32),
    bx: (f64, f64, f64, f64),
    width: u32,
    height: u32,
) -> RgbImage {
    let (rx, ry, rw, rh) = (region.0 as usize, region.1 as usize, region.2 as usize, region.3 as usize);
    let (w, h) = (width as usize, height as usize);
    let stride = img.width() as usize * 3;
    let src = img.as_raw();
    assert!(
        rx + rw <= img.width() as usize && ry + rh <= img.height() as usize,
        "the region lies inside the image"
    );
    // Pillow's `need_horizontal` / `need_vertical`.
    let need_h = w != rw || bx.0 != 0.0 || bx.2 != w as f64;
    let need_v = h != rh || bx.1 != 0.0 || bx.3 != h as f64;
    let horiz = filters(rw, bx.0, bx.2, w);
    let vert = filters(rh, bx.1, bx.3, h);
    // The rows of the region the vertical pass reads.
    let first = vert.first().map_or(0, |t| t.start);
    let last = vert.last().map_or(0, |t| t.start + t.weights.len());
    let row = |y: usize| &src[(ry + y) * stride + rx * 3..][..rw * 3];

    // Horizontal pass (or the region itself), rows `first..last` when the vertical pass follows.
    let (rows, row0, width0): (Vec<u8>, usize, usize) = if need_h {
        let (y0, y1) = if need_v { (first, last) } else { (0, rh) };
        // The horizontal filter as a vertical one over the transposed band: each output column
        // is then a sum of whole source columns, the vector code of `vertical_row`, instead of
        // short strided dot products per pixel (three times slower here).
        let ny = y1 - y0;
        let mut columns = vec![0u8; rw * ny * 3];
        transpose(|y| row(y0 + y), rw, ny, &mut columns);
        let mut filtered = vec![0u8; w * ny * 3];
        filtered.par_chunks_mut(ny * 3).zip(&horiz).for_each(|(dst, taps)| {
            vertical_row(dst, &columns[taps.start * ny * 3..][..taps.weights.len() * ny * 3], &taps.weights)
        });
        let mut out = vec![0u8; ny * w * 3];
        transpose(|x| &filtered[x * ny * 3..][..ny * 3], ny, w, &mut out);
        (out, y0, w)
    } else {
        let mut out = Vec::with_capacity(rw * rh * 3);
        for y in 0..rh {
            out.extend_from_slice(row(y));
        }
        (out, 0, rw)
    };
    if !need_v {
        return RgbImage::from_raw(width, height, rows).expect("the pass fills the image");
    }
    // Vertical pass over the horizontal pass's rows (shifted by the first one it kept).
    let n = width0 * 3;
    let mut out = vec![0u8; h * n];
    out.par_chunks_mut(n).zip(&vert).for_each(|(dst, taps)| {
        let lines = &rows[(taps.start - row0) * n..][..taps.weights.len() * n];
        vertical_row(dst, lines, &taps.weights);
    });
    RgbImage::from_raw(width0 as u32, height, out).expect("the pass fills the image")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filters_are_pillows_windows_and_sum_to_one() {
        // 2:1: support 6; output 5 is centred on 11 and reads trunc(11 − 6 + 0.5) = 5 up to
        // trunc(11 + 6 + 0.5) = 17; output 0 is cut at the line's start (7 taps, from 0).
        let f = filters(40, 0.0, 40.0, 20);
        assert_eq!((f[5].start, f[5].weights.len()), (5, 12));
        assert_eq!((f[0].start, f[0].weights.len()), (0, 7));
        // 2.5:1, support 7.5, output 5 centred on 13.75: from trunc(6.75) = 6 to trunc(21.75) = 21.
        let f = filters(40, 0.0, 40.0, 16);
        assert_eq!((f[5].start, f[5].weights.len()), (6, 15));
        for t in &f {
            let sum: i32 = t.weights.iter().sum();
            assert!((sum - (1 << PRECISION_BITS)).abs() <= t.weights.len() as i32, "{sum}");
        }
        // Upscaling: the window is the filter's own support, three pixels each side.
        let f = filters(10, 0.0, 10.0, 25);
        assert_eq!((f[12].start, f[12].weights.len()), (2, 6));
        assert_eq!(lanczos(0.0), 1.0);
        assert_eq!(lanczos(3.0), 0.0);
        assert!((lanczos(0.5) - 0.6079271018540267).abs() < 1e-15);
    }

    #[test]
    fn the_vector_and_the_plain_code_give_the_same_bytes() {
        // Ringing weights over a fast pattern: the sums reach both clip ends.
        let lines: Vec<u8> = (0..7 * 45).map(|i| (i * 91 % 256) as u8).collect();
        let weights = [-300_000, 900_000, 1_800_000, 1_500_000, 900_000, -400_000, -200_000];
        let (mut a, mut b) = (vec![0u8; 45], vec![0u8; 45]);
        vertical_row(&mut a, &lines, &weights);
        vertical_row_body(&mut b, &lines, &weights);
        assert_eq!(a, b);
        assert!(a.contains(&0) && a.contains(&255), "{a:?}");
    }

    #[test]
    fn the_horizontal_pass_is_each_pixels_own_sum() {
        // An upscale of alternating bright and dark pixels (ringing, clipped at both ends), by
        // the transposed pass, against each output pixel's sum written out.
        let img = RgbImage::from_fn(20, 3, |x, y| {
            let v = if x % 4 < 2 { 255 } else { ((x * 37 + y) % 16) as u8 };
            image::Rgb([v, 255 - v, (x * 13) as u8])
        });
        let out = resize(&img, (0, 0, 20, 3), (0.25, 0.0, 19.5, 3.0), 57, 3);
        let taps = filters(20, 0.25, 19.5, 57);
        for (y, x) in (0..3).flat_map(|y| (0..57).map(move |x| (y, x))) {
            let t = &taps[x];
            for c in 0..3 {
                let sum: i32 = HALF
                    + (t.weights.iter().enumerate())
                        .map(|(j, k)| i32::from(img.get_pixel((t.start + j) as u32, y).0[c]) * k)
                        .sum::<i32>();
                assert_eq!(out.get_pixel(x as u32, y).0[c], clip8(sum), "pixel {x},{y} channel {c}");
            }
        }
        assert!(out.as_raw().contains(&0) && out.as_raw().contains(&255));
    }

    #[test]
    fn transposing_twice_gives_the_image_back() {
        let (w, h) = (45, 70);
        let img: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
        let mut t = vec![0u8; img.len()];
        transpose(|y| &img[y * w * 3..][..w * 3], w, h, &mut t);
        assert_eq!(&t[(3 * h + 5) * 3..][..3], &img[(5 * w + 3) * 3..][..3]);
        let mut back = vec![0u8; img.len()];
        transpose(|x| &t[x * h * 3..][..h * 3], h, w, &mut back);
        assert_eq!(back, img);
    }

    #[test]
    fn same_size_and_no_box_is_a_copy_and_a_constant_image_stays_constant() {
        let img = RgbImage::from_fn(9, 7, |x, y| image::Rgb([x as u8 * 20, y as u8 * 30, 7]));
        assert_eq!(resize(&img, (0, 0, 9, 7), (0.0, 0.0, 9.0, 7.0), 9, 7), img);
        let cut = resize(&img, (2, 1, 5, 4), (0.0, 0.0, 5.0, 4.0), 5, 4);
        assert_eq!(cut, image::imageops::crop_imm(&img, 2, 1, 5, 4).to_image());
        let flat = RgbImage::from_pixel(31, 17, image::Rgb([200, 3, 128]));
        for (w, h) in [(12, 5), (50, 40), (31, 9)] {
            let out = resize(&flat, (0, 0, 31, 17), (0.0, 0.0, 31.0, 17.0), w, h);
            assert!(out.pixels().all(|p| p.0 == [200, 3, 128]), "{w}x{h}");
        }
    }
}
