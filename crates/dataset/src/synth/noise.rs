//! Stateless randomness: every random quantity of the world is a hash of (seed, indices), so a
//! frame renders to the same bytes whatever the thread count or rendering order.

/// SplitMix64's finaliser.
pub fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A hash of a seed and up to three indices.
pub fn hash(seed: u64, a: u64, b: u64, c: u64) -> u64 {
    mix(seed
        ^ mix(a.wrapping_add(0x9E37_79B9_7F4A_7C15) ^ mix(b.wrapping_add(0x632B_E59B_D9B4_E019) ^ mix(c))))
}

/// Uniform in [0, 1) from a hash.
pub fn unit(h: u64) -> f32 {
    (h >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
}

/// Uniform in [lo, hi) from (seed, a, b, c).
pub fn uniform(seed: u64, a: u64, b: u64, c: u64, lo: f32, hi: f32) -> f32 {
    lo + (hi - lo) * unit(hash(seed, a, b, c))
}

/// A standard normal from (seed, a, b, c) (Box–Muller).
pub fn normal(seed: u64, a: u64, b: u64, c: u64) -> f32 {
    let h = hash(seed, a, b, c);
    let u1 = ((h >> 40) as f32 + 0.5) * (1.0 / (1u64 << 24) as f32);
    let u2 = ((h & 0xFF_FFFF) as f32) * (1.0 / (1u64 << 24) as f32);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

fn lattice(seed: u64, x: i32, y: i32) -> f32 {
    unit(hash(seed, x as u32 as u64, y as u32 as u64, 0x5EED))
}

/// Smooth 2-D value noise in [0, 1].
pub fn value2(seed: u64, x: f32, y: f32) -> f32 {
    let (xf, yf) = (x.floor(), y.floor());
    let (ix, iy) = (xf as i32, yf as i32);
    let (fx, fy) = (x - xf, y - yf);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let a = lattice(seed, ix, iy);
    let b = lattice(seed, ix + 1, iy);
    let c = lattice(seed, ix, iy + 1);
    let d = lattice(seed, ix + 1, iy + 1);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

/// Fractal value noise (`octaves` octaves, gain ½, lacunarity 2) in [0, 1].
pub fn fbm2(seed: u64, x: f32, y: f32, octaves: u32) -> f32 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0);
    for o in 0..octaves {
        sum += amp * value2(seed.wrapping_add(o as u64 * 7919), x * f, y * f);
        norm += amp;
        amp *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_stable_bounded_and_spread() {
        assert_eq!(hash(1, 2, 3, 4), hash(1, 2, 3, 4));
        assert_ne!(hash(1, 2, 3, 4), hash(1, 2, 4, 3));
        let mut sum = 0.0;
        let mut sq = 0.0;
        for i in 0..20_000u64 {
            let u = unit(hash(9, i, 0, 0));
            assert!((0.0..1.0).contains(&u));
            let n = normal(9, i, 1, 0);
            sum += n as f64;
            sq += (n * n) as f64;
            let v = fbm2(3, i as f32 * 0.37, i as f32 * 0.11, 3);
            assert!((0.0..=1.0).contains(&v));
        }
        assert!((sum / 20_000.0).abs() < 0.03, "mean {}", sum / 20_000.0);
        assert!((sq / 20_000.0 - 1.0).abs() < 0.05, "var {}", sq / 20_000.0);
    }
}
