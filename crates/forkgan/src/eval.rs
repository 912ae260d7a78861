//! `forkgan eval`: translation quality on the synthetic world's oracle pairs — PSNR and SSIM of
//! each translation against its physically rendered twin — next to two baselines computed in the
//! same run: the untranslated day image, and a per-channel histogram match of the day image to
//! the target domain. A translator that cannot beat the histogram match has learned nothing.
//! A residual translator (`translation_residual`) is also scored with its decoder switched off
//! (its own tone curve alone), so the report shows what the GAN's change adds to that curve.
use crate::model::Translator;
use anyhow::{bail, Context};
use md4all_dataset::augment::{self, Crop, Planar};
use md4all_dataset::manifest::Manifest;
use md4all_dataset::Condition;
use serde::Serialize;
use std::path::Path;
use tch::{Kind, Tensor};

/// PSNR (dB) of two images in [0, 1].
pub fn psnr(a: &Tensor, b: &Tensor) -> f64 {
    let mse = (a - b).square().mean(Kind::Float).double_value(&[]);
    if mse <= 0.0 {
        f64::INFINITY
    } else {
        10.0 * (1.0 / mse).log10()
    }
}

/// A normalised 1-D Gaussian of `size` taps.
fn gaussian(size: i64, sigma: f64) -> Vec<f64> {
    let c = (size - 1) as f64 / 2.0;
    let w: Vec<f64> = (0..size).map(|i| (-((i as f64 - c).powi(2)) / (2.0 * sigma * sigma)).exp()).collect();
    let s: f64 = w.iter().sum();
    w.iter().map(|v| v / s).collect()
}

/// SSIM (Wang et al. 2004) of two `[3, H, W]` images in [0, 1]: an 11-tap Gaussian window with
/// σ 1.5, C₁ = 0.01², C₂ = 0.03², population (co)variances, averaged over the valid (unpadded)
/// window positions and the channels — scikit-image's `gaussian_weights=True` definition.
/// Computed in f64: in f32, E[x²] − μ² cancels to ±1e-7, which against C₂ = 9e-4 moves SSIM by 2e-4.
/// The 11×11 window is the outer product of the 1-D Gaussian, so the five local means (x, y, x²,
/// y², xy per channel) are one vertical and one horizontal 11-tap pass over all fifteen maps at
/// once: 22 multiplies per pixel instead of 121, the same sums up to f64 rounding.
pub fn ssim(a: &Tensor, b: &Tensor) -> f64 {
    let (a, b) = (&a.to_kind(Kind::Double), &b.to_kind(Kind::Double));
    let k = Tensor::from_slice(&gaussian(11, 1.5));
    let maps = Tensor::cat(&[a, b, &(a * a), &(b * b), &(a * b)], 0).unsqueeze(0);
    let groups = maps.size()[1];
    let (kv, kh) =
        (k.view([1, 1, 11, 1]).repeat([groups, 1, 1, 1]), k.view([1, 1, 1, 11]).repeat([groups, 1, 1, 1]));
    let means =
        maps.conv2d(&kv, None::<Tensor>, 1, 0, 1, groups).conv2d(&kh, None::<Tensor>, 1, 0, 1, groups);
    let m = means.squeeze_dim(0).chunk(5, 0);
    let (mu_a, mu_b) = (&m[0], &m[1]);
    let saa = &m[2] - mu_a * mu_a;
    let sbb = &m[3] - mu_b * mu_b;
    let sab = &m[4] - mu_a * mu_b;
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let num = (mu_a * mu_b * 2.0 + c1) * (sab * 2.0 + c2);
    let den = (mu_a.square() + mu_b.square() + c1) * (saa + sbb + c2);
    (num / den).mean(Kind::Double).double_value(&[])
}

/// Per-channel 256-bin histograms of 8-bit images.
#[derive(Debug, Clone)]
pub struct Histograms([[u64; 256]; 3]);

impl Histograms {
    pub fn new() -> Self {
        Self([[0; 256]; 3])
    }
    pub fn add(&mut self, img: &Planar) {
        let n = img.plane();
        for c in 0..3 {
            for v in &img.data[c * n..(c + 1) * n] {
                self.0[c][(v * 255.0).round().clamp(0.0, 255.0) as usize] += 1;
            }
        }
    }
    fn cdf(h: &[u64; 256]) -> [f64; 256] {
        let total: u64 = h.iter().sum::<u64>().max(1);
        let mut acc = 0u64;
        let mut out = [0.0; 256];
        for (i, v) in h.iter().enumerate() {
            acc += v;
            out[i] = acc as f64 / total as f64;
        }
        out
    }
    /// Maps `img` so that each channel's histogram follows this one (classic CDF matching).
    pub fn match_image(&self, img: &Planar) -> Planar {
        let mut own = Histograms::new();
        own.add(img);
        let n = img.plane();
        let mut out = img.clone();
        for c in 0..3 {
            let (src, dst) = (Self::cdf(&own.0[c]), Self::cdf(&self.0[c]));
            let lut: Vec<f32> = (0..256)
                .map(|v| dst.iter().position(|&q| q >= src[v]).unwrap_or(255) as f32 / 255.0)
                .collect();
            for x in &mut out.data[c * n..(c + 1) * n] {
                *x = lut[(*x * 255.0).round().clamp(0.0, 255.0) as usize];
            }
        }
        out
    }
}

impl Default for Histograms {
    fn default() -> Self {
        Self::new()
    }
}

#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Scores {
    pub psnr: f64,
    pub ssim: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub condition: Condition,
    pub pairs: usize,
    pub forkgan: Scores,
    pub untranslated: Scores,
    pub histogram_match: Scores,
    /// A residual translator's own tone curve alone (its skip, the decoder's change off).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tone_curve: Option<Scores>,
    pub beats_baselines: bool,
    pub verdict: String,
}

impl EvalReport {
    pub fn markdown(&self) -> String {
        let row = |name: &str, s: &Scores| format!("| {name} | {:.2} | {:.4} |\n", s.psnr, s.ssim);
        let tone = self
            .tone_curve
            .as_ref()
            .map_or(String::new(), |t| row("its own tone curve alone (decoder off)", t));
        format!(
            "Translation quality day-clear → {} on {} oracle pairs of the synthetic world\n\n| translation | PSNR (dB) ↑ | SSIM ↑ |\n|---|---|---|\n{}{}{}{}\n{}\n",
            self.condition,
            self.pairs,
            row("ForkGAN", &self.forkgan),
            tone,
            row("untranslated day image", &self.untranslated),
            row("histogram match to the domain", &self.histogram_match),
            self.verdict
        )
    }
}

/// Whether the translator `g` beats both baselines (untranslated `u`, histogram match `h`) on
/// PSNR and SSIM, and the report's verdict; with a residual translator's own tone curve, also
/// what its decoder's change adds to it.
pub fn verdict(g: &Scores, u: &Scores, h: &Scores, tone: Option<&Scores>) -> (bool, String) {
    let beats = g.psnr > u.psnr.max(h.psnr) && g.ssim > u.ssim.max(h.ssim);
    let mut v = if beats {
        "ForkGAN beats both baselines on PSNR and SSIM.".to_string()
    } else {
        "ForkGAN does NOT beat both baselines: as a translator it has learned nothing a histogram match does not give (train longer, or wider).".to_string()
    };
    if let Some(t) = tone {
        let (dp, ds) = (g.psnr - t.psnr, g.ssim - t.ssim);
        v.push_str(&if dp > 0.0 && ds > 0.0 {
            format!(" Its decoder's change adds {dp:+.2} dB and {ds:+.4} SSIM to its own tone curve.")
        } else {
            format!(" Its decoder's change moves it from its own tone curve by {dp:+.2} dB and {ds:+.4} SSIM: it does NOT improve both.")
        });
    }
    (beats, v)
}

fn to_tensor(p: &Planar) -> Tensor {
    Tensor::from_slice(&p.data).view([3, p.height as i64, p.width as i64])
}

/// Evaluates `tr` on the oracle pairs of the synthetic world in `world` for `condition`.
pub fn evaluate(
    tr: &Translator,
    world: &Path,
    condition: Condition,
    max_pairs: usize,
) -> anyhow::Result<EvalReport> {
    let train = Manifest::read(&world.join("train.jsonl"))?;
    let domain = Manifest::read(&world.join(format!("gan-{condition}.jsonl")))
        .with_context(|| format!("the world in {} has no unpaired {condition} set", world.display()))?;
    let mut target = Histograms::new();
    for s in &domain.samples {
        let p = domain.resolve(&s.image);
        let (img, _) = augment::load(&p, &Crop::default(), s.width, s.height)?;
        target.add(&img);
    }
    let pairs: Vec<_> =
        train.samples.iter().filter(|s| s.translations.contains_key(&condition)).take(max_pairs).collect();
    if pairs.is_empty() {
        bail!(
            "{}: no sample has an oracle {condition} translation (render the world with oracle = true)",
            world.display()
        );
    }
    let residual = tr.cfg.net.translation_residual;
    let (mut g, mut u, mut h, mut c) =
        (Scores::default(), Scores::default(), Scores::default(), Scores::default());
    // The 8-bit image `translate` would write, [3, H, W] in [0, 1], from [1, 3, H, W] in [−1, 1].
    let eight_bit = |t: Tensor| {
        let t = ((t + 1.0) / 2.0).clamp(0.0, 1.0).squeeze_dim(0).to_device(tch::Device::Cpu);
        (t * 255.0).round() / 255.0
    };
    for s in &pairs {
        let (day, _) = augment::load(&train.resolve(&s.image), &Crop::default(), s.width, s.height)?;
        let (oracle, _) =
            augment::load(&train.resolve(&s.translations[&condition]), &Crop::default(), s.width, s.height)?;
        let (d, o) = (to_tensor(&day), to_tensor(&oracle));
        let x = d.unsqueeze(0).to_device(tr.device) * 2.0 - 1.0;
        let t = eight_bit(tch::no_grad(|| crate::generator::translate_any_size(&tr.generator, &x)));
        let m = to_tensor(&target.match_image(&day));
        for (acc, img) in [(&mut g, &t), (&mut u, &d), (&mut h, &m)] {
            acc.psnr += psnr(img, &o);
            acc.ssim += ssim(img, &o);
        }
        if let Some(tone) = tch::no_grad(|| tr.generator.tone_curve(&x)) {
            let tone = eight_bit(tone);
            c.psnr += psnr(&tone, &o);
            c.ssim += ssim(&tone, &o);
        }
    }
    let n = pairs.len() as f64;
    for acc in [&mut g, &mut u, &mut h, &mut c] {
        acc.psnr /= n;
        acc.ssim /= n;
    }
    let tone_curve = residual.then_some(c);
    let (beats, verdict) = verdict(&g, &u, &h, tone_curve.as_ref());
    Ok(EvalReport {
        condition,
        pairs: pairs.len(),
        forkgan: g,
        untranslated: u,
        histogram_match: h,
        tone_curve,
        beats_baselines: beats,
        verdict,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The pair and values of scripts/fixtures/ssim_skimage.py (scikit-image 0.26's
    /// `structural_similarity` with the same window, covariances and data range).
    #[test]
    fn ssim_matches_scikit_image_on_a_textured_pair() {
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for c in 0..3 {
            for y in 0..20 {
                for x in 0..24 {
                    let (c, y, x) = (c as f64, y as f64, x as f64);
                    let v = 0.5 + 0.4 * (0.37 * x + 0.23 * y * (c + 1.0) + c).sin();
                    a.push(v);
                    b.push((0.8 * v + 0.1 * (0.5 * x - 0.3 * y + c).cos() + 0.05).clamp(0.0, 1.0));
                }
            }
        }
        let (a, b) = (Tensor::from_slice(&a).view([3, 20, 24]), Tensor::from_slice(&b).view([3, 20, 24]));
        assert!((ssim(&a, &b) - 0.917604277624).abs() < 1e-9, "{}", ssim(&a, &b));
        assert!((ssim(&a, &(1.0 - &a)) - -0.743882831165).abs() < 1e-9, "{}", ssim(&a, &(1.0 - &a)));
    }

    #[test]
    fn psnr_and_ssim_match_hand_values() {
        let a = Tensor::full([3, 16, 16], 0.5, (Kind::Float, tch::Device::Cpu));
        let b = Tensor::full([3, 16, 16], 0.6, (Kind::Float, tch::Device::Cpu));
        // MSE 0.01 → 20 dB.
        assert!((psnr(&a, &b) - 20.0).abs() < 1e-4);
        assert_eq!(psnr(&a, &a), f64::INFINITY);
        // Constant images: σ terms vanish, SSIM = (2μaμb + C1)/(μa² + μb² + C1).
        let c1 = 1e-4;
        let want = (2.0 * 0.5 * 0.6 + c1) / (0.25 + 0.36 + c1);
        assert!((ssim(&a, &b) - want).abs() < 1e-5, "{} vs {want}", ssim(&a, &b));
        let x = Tensor::rand([3, 20, 24], (Kind::Float, tch::Device::Cpu));
        assert!((ssim(&x, &x) - 1.0).abs() < 1e-5);
        assert!(ssim(&x, &(1.0 - &x)) < 0.0, "an inverted image anti-correlates");
    }

    #[test]
    fn the_verdict_compares_with_both_baselines_and_a_residual_translators_own_tone_curve() {
        let sc = |psnr, ssim| Scores { psnr, ssim };
        let (u, h) = (sc(11.0, 0.33), sc(15.4, 0.47));
        let (beats, v) = verdict(&sc(16.0, 0.50), &u, &h, None);
        assert!(beats && v == "ForkGAN beats both baselines on PSNR and SSIM.", "{v}");
        // Better PSNR than both but not SSIM: not beaten.
        let (beats, v) = verdict(&sc(16.0, 0.46), &u, &h, None);
        assert!(!beats && v.contains("does NOT beat both baselines"), "{v}");
        // The decoder's share over its own tone curve, signed.
        let (beats, v) = verdict(&sc(16.0, 0.50), &u, &h, Some(&sc(15.5, 0.49)));
        assert!(beats && v.ends_with("adds +0.50 dB and +0.0100 SSIM to its own tone curve."), "{v}");
        let (beats, v) = verdict(&sc(16.0, 0.50), &u, &h, Some(&sc(16.25, 0.49)));
        assert!(
            beats && v.ends_with("own tone curve by -0.25 dB and +0.0100 SSIM: it does NOT improve both."),
            "{v}"
        );
    }

    #[test]
    fn histogram_matching_moves_a_histogram_onto_the_target() {
        // Target: all channels at 200; a source at any level maps onto it.
        let target_img = Planar { width: 2, height: 2, data: vec![200.0 / 255.0; 12] };
        let mut t = Histograms::new();
        t.add(&target_img);
        let src = Planar { width: 2, height: 1, data: vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6] };
        let m = t.match_image(&src);
        assert!(m.data.iter().all(|v| (v - 200.0 / 255.0).abs() < 1e-6), "{:?}", m.data);
        // Identity when source and target share the histogram.
        let mut own = Histograms::new();
        own.add(&src);
        let same = own.match_image(&src);
        for (a, b) in same.data.iter().zip(&src.data) {
            assert!((a - (b * 255.0).round() / 255.0).abs() < 1e-6);
        }
    }
}
