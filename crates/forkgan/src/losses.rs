//! ForkGAN's losses (docs/design/forkgan.md §3), each a named function.
use crate::config::Reduction as Over;
use tch::{Kind, Reduction, Tensor};

/// LSGAN ℓ₁(p) = mean((p − 1)²), summed over the scales (the port's reduction).
pub fn lsgan_real(preds: &[Tensor]) -> Tensor {
    preds.iter().map(|p| (p - 1.0).square().mean(Kind::Float)).sum()
}

/// LSGAN ℓ₀(p) = mean(p²), summed over the scales.
pub fn lsgan_fake(preds: &[Tensor]) -> Tensor {
    preds.iter().map(|p| p.square().mean(Kind::Float)).sum()
}

/// A discriminator's loss L_D = ½[ℓ₁(D(real)) + ℓ₀(D(fake))] (fakes already detached).
pub fn discriminator_loss(real: &[Tensor], fake: &[Tensor]) -> Tensor {
    (lsgan_real(real) + lsgan_fake(fake)) * 0.5
}

/// ℓ₁ over a discriminator's scales, summed (port) or averaged (TF's `mae_criterion_list`).
pub fn lsgan_real_over(preds: &[Tensor], over: Over) -> Tensor {
    match over {
        Over::Sum => lsgan_real(preds),
        Over::Mean => lsgan_real(preds) / preds.len() as f64,
    }
}

/// ℓ₀ over a discriminator's scales, summed or averaged.
pub fn lsgan_fake_over(preds: &[Tensor], over: Over) -> Tensor {
    match over {
        Over::Sum => lsgan_fake(preds),
        Over::Mean => lsgan_fake(preds) / preds.len() as f64,
    }
}

/// L_D = ½[ℓ₁(D(real)) + ℓ₀(D(fake))] with the scale reduction `over`.
pub fn discriminator_loss_over(real: &[Tensor], fake: &[Tensor], over: Over) -> Tensor {
    match over {
        Over::Sum => discriminator_loss(real, fake),
        Over::Mean => (lsgan_real_over(real, over) + lsgan_fake_over(fake, over)) * 0.5,
    }
}

/// ‖a − b‖₁: the mean absolute difference over all elements.
pub fn l1(a: &Tensor, b: &Tensor) -> Tensor {
    (a - b).abs().mean(Kind::Float)
}

/// The pre-activation bound of the saturation guard: tanh(3) = 0.995.
pub const SATURATION_BOUND: f64 = 3.0;

/// The saturation guard of one generator output: mean(relu(|a| − 3)) over its pre-tanh
/// activation `a`, 0 while every |tanh a| ≤ 0.995; its gradient does not vanish where tanh's does.
pub fn saturation(pre: &Tensor) -> Tensor {
    (pre.abs() - SATURATION_BOUND).relu().mean(Kind::Float)
}

/// The channel mean m(z) of a latent: [B, C, h, w] -> [B, 1, h, w].
pub fn channel_mean(z: &Tensor) -> Tensor {
    z.mean_dim([1i64].as_slice(), true, Kind::Float)
}

/// The "perceptual" latent loss ‖m(z) − m(z̃)‖₁ of one direction.
pub fn perceptual_loss(z: &Tensor, z_tilde: &Tensor) -> Tensor {
    l1(&channel_mean(z), &channel_mean(z_tilde))
}

/// Sigmoid cross-entropy of classifier logits against a constant label (0 = X, 1 = Y).
pub fn domain_bce(logits: &Tensor, label: f64) -> Tensor {
    let target = logits.full_like(label);
    logits.binary_cross_entropy_with_logits(&target, None::<Tensor>, None::<Tensor>, Reduction::Mean)
}

/// ¼ Σ over the four latents of BCE(C(z), label): with the classifier's targets this is L_C,
/// with the generator's (flipped) targets L_cls-adv.
pub fn domain_loss(logits: [&Tensor; 4], labels: [f64; 4]) -> Tensor {
    logits.iter().zip(labels).map(|(l, y)| domain_bce(l, y)).sum::<Tensor>() * 0.25
}

/// TF's `sce_criterion` of 2-logit classifier outputs against the one-hot label of domain
/// `label` (0 = X → [1, 0], 1 = Y → [0, 1]): the mean of the two sigmoid cross-entropies.
pub fn domain_bce_one_hot(logits: &Tensor, label: f64) -> Tensor {
    let target = Tensor::from_slice(&[(1.0 - label) as f32, label as f32]).to_device(logits.device());
    let target = target.expand_as(logits);
    logits.binary_cross_entropy_with_logits(&target, None::<Tensor>, None::<Tensor>, Reduction::Mean)
}

/// TF's classifier loss L_C = ¼ Σ over z_x, z_y, z̃_x, z̃_y of BCE(C(z), content label).
pub fn tf_classifier_loss(logits: [&Tensor; 4]) -> Tensor {
    logits.iter().zip(TF_CLASSIFIER_LABELS).map(|(l, y)| domain_bce_one_hot(l, y)).sum::<Tensor>() * 0.25
}

/// TF's generator term L_cls-adv = ½[BCE(C(z̃_y), X) + BCE(C(z̃_x), Y)] (`g_cls_loss`).
pub fn tf_generator_classifier_loss(zt_x: &Tensor, zt_y: &Tensor) -> Tensor {
    (domain_bce_one_hot(zt_y, 0.0) + domain_bce_one_hot(zt_x, 1.0)) * 0.5
}

/// TF's label set (content: the domain the image content came from), for z_x, z_y, z̃_x, z̃_y.
pub const TF_CLASSIFIER_LABELS: [f64; 4] = [0.0, 1.0, 0.0, 1.0];

/// The port's label sets (appearance: which encoder made the latent), for z_x, z_y, z̃_x, z̃_y.
pub const CLASSIFIER_LABELS: [f64; 4] = [0.0, 1.0, 1.0, 0.0];
pub const GENERATOR_LABELS: [f64; 4] = [1.0, 0.0, 0.0, 1.0];

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: &[f32], shape: &[i64]) -> Tensor {
        Tensor::from_slice(v).view(shape)
    }

    fn value(x: &Tensor) -> f64 {
        x.double_value(&[])
    }

    #[test]
    fn lsgan_terms_match_hand_values() {
        // Two scales: [0.5, 1.5] and [0, 2, 1, 1].
        let preds = [t(&[0.5, 1.5], &[1, 1, 1, 2]), t(&[0.0, 2.0, 1.0, 1.0], &[1, 1, 2, 2])];
        // ℓ₁: mean((p−1)²) = (0.25 + 0.25)/2 = 0.25 and (1 + 1 + 0 + 0)/4 = 0.5 → 0.75.
        assert!((value(&lsgan_real(&preds)) - 0.75).abs() < 1e-7);
        // ℓ₀: (0.25 + 2.25)/2 = 1.25 and (0 + 4 + 1 + 1)/4 = 1.5 → 2.75.
        assert!((value(&lsgan_fake(&preds)) - 2.75).abs() < 1e-7);
        // L_D with real = preds, fake = zeros: ½(0.75 + 0).
        let zeros = [t(&[0.0], &[1, 1, 1, 1])];
        assert!((value(&discriminator_loss(&preds, &zeros)) - 0.375).abs() < 1e-7);
        // TF averages over the scales: ℓ₁ 0.75/2, ℓ₀ 2.75/2, L_D ½(0.375 + 0).
        assert!((value(&lsgan_real_over(&preds, Over::Mean)) - 0.375).abs() < 1e-7);
        assert!((value(&lsgan_fake_over(&preds, Over::Mean)) - 1.375).abs() < 1e-7);
        assert!((value(&discriminator_loss_over(&preds, &zeros, Over::Mean)) - 0.1875).abs() < 1e-7);
        assert_eq!(value(&lsgan_real_over(&preds, Over::Sum)), value(&lsgan_real(&preds)));
    }

    #[test]
    fn l1_and_perceptual_match_hand_values() {
        let a = t(&[1.0, 2.0, 3.0, 4.0], &[1, 1, 2, 2]);
        let b = t(&[1.5, 2.0, 2.0, 6.0], &[1, 1, 2, 2]);
        assert!((value(&l1(&a, &b)) - (0.5 + 0.0 + 1.0 + 2.0) / 4.0).abs() < 1e-7);
        // Latents of 2 channels at 1×2: channel means [2, 3] vs [1, 5] → L1 (1 + 2)/2 = 1.5.
        let z = t(&[1.0, 2.0, 3.0, 4.0], &[1, 2, 1, 2]);
        let zt = t(&[0.0, 6.0, 2.0, 4.0], &[1, 2, 1, 2]);
        assert!((value(&perceptual_loss(&z, &zt)) - 1.5).abs() < 1e-7);
    }

    #[test]
    fn the_saturation_guard_matches_hand_values_and_its_gradient_does_not_vanish() {
        // relu(|a| − 3) of [−5, −3, 0, 2.9, 3.5, 10] = [2, 0, 0, 0, 0.5, 7]: mean 9.5/6.
        let a = t(&[-5.0, -3.0, 0.0, 2.9, 3.5, 10.0], &[1, 1, 2, 3]).set_requires_grad(true);
        let g = saturation(&a);
        assert!((value(&g) - 9.5 / 6.0).abs() < 1e-6);
        g.backward();
        // ±1/6 where |a| > 3, whatever tanh′(a) is there (tanh′(10) ≈ 8e-9).
        let grad = Vec::<f32>::try_from(a.grad().flatten(0, -1)).unwrap();
        let want = [-1.0 / 6.0, 0.0, 0.0, 0.0, 1.0 / 6.0, 1.0 / 6.0];
        assert!(grad.iter().zip(want).all(|(g, w)| (*g as f64 - w).abs() < 1e-7), "{grad:?}");
        // Nothing within the bound.
        assert_eq!(value(&saturation(&t(&[-2.99, 0.5, 3.0], &[1, 3]))), 0.0);
    }

    #[test]
    fn domain_losses_match_hand_values() {
        // BCE(logit 0, y) = ln 2 for any y; BCE(ln 3, 1) = ln(4/3); BCE(ln 3, 0) = ln 4.
        let zero = t(&[0.0, 0.0], &[1, 2]);
        assert!((value(&domain_bce(&zero, 1.0)) - 2f64.ln()).abs() < 1e-7);
        let l3 = t(&[3f32.ln()], &[1, 1]);
        assert!((value(&domain_bce(&l3, 1.0)) - (4.0f64 / 3.0).ln()).abs() < 1e-6);
        assert!((value(&domain_bce(&l3, 0.0)) - 4f64.ln()).abs() < 1e-6);
        let four = domain_loss([&l3, &l3, &zero, &zero], CLASSIFIER_LABELS);
        let want = 0.25 * ((4.0f64).ln() + (4.0f64 / 3.0).ln() + 2.0 * 2f64.ln());
        assert!((value(&four) - want).abs() < 1e-6);
        // TF: two logits against one-hot targets. Logits [0, ln 3] vs X = [1, 0]:
        // ½[BCE(0, 1) + BCE(ln 3, 0)] = ½[ln 2 + ln 4].
        let tf = t(&[0.0, 3f32.ln()], &[1, 2]);
        assert!((value(&domain_bce_one_hot(&tf, 0.0)) - 0.5 * (2f64.ln() + 4f64.ln())).abs() < 1e-6);
        // vs Y = [0, 1]: ½[ln 2 + ln(4/3)].
        let want_y = 0.5 * (2f64.ln() + (4.0f64 / 3.0).ln());
        assert!((value(&domain_bce_one_hot(&tf, 1.0)) - want_y).abs() < 1e-6);
        // L_C with content labels (X, Y, X, Y) and G's ½[BCE(z̃_y, X) + BCE(z̃_x, Y)].
        let want = 0.25 * (2.0 * 0.5 * (2f64.ln() + 4f64.ln()) + 2.0 * want_y);
        assert!((value(&tf_classifier_loss([&tf, &tf, &tf, &tf])) - want).abs() < 1e-6);
        let g = tf_generator_classifier_loss(&tf, &tf);
        assert!((value(&g) - 0.5 * (0.5 * (2f64.ln() + 4f64.ln()) + want_y)).abs() < 1e-6);
        // The generator's labels are the classifier's flipped.
        for (c, g) in CLASSIFIER_LABELS.iter().zip(GENERATOR_LABELS) {
            assert_eq!(c + g, 1.0);
        }
    }
}
