//! Learning-rate schedules of the reference systems, as pure functions of the epoch or step.
//!
//! Each returns the learning rate for a base (or maximum) rate, so a resumed run gets its
//! schedule back from the step count alone: nothing to save.
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// A learning-rate schedule. `t` is the epoch for the per-epoch schedules and the optimizer step
/// for `OneCycle`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum LrSchedule {
    /// The base rate throughout.
    Constant,
    /// CycleGAN / the ForkGAN PyTorch port: constant for `n_epochs`, then linear towards 0 over
    /// `n_epochs_decay`: multiplier 1 − max(0, e + 1 − n_epochs)/(n_epochs_decay + 1).
    Linear { n_epochs: u64, n_epochs_decay: u64 },
    /// The ForkGAN TF original: constant while e < `epoch_step`, then lr·(E − e)/(E − epoch_step).
    TfLinear { epoch_step: u64, epochs: u64 },
    /// Monodepth2 / md4all StepLR: lr·γ^⌊e/step_size⌋, stepped at the end of each epoch.
    Step { step_size: u64, gamma: f64 },
    /// AdaBins' one-cycle (PyTorch `OneCycleLR`, two cosine phases): from max/div_factor up to
    /// max over the first `pct_start` of `total_steps`, then down to max/(div_factor·final_div_factor).
    OneCycle { total_steps: u64, pct_start: f64, div_factor: f64, final_div_factor: f64 },
}

/// Cosine interpolation from `start` (pct 0) to `end` (pct 1), as PyTorch's `_annealing_cos`.
fn annealing_cos(start: f64, end: f64, pct: f64) -> f64 {
    end + (start - end) / 2.0 * ((PI * pct).cos() + 1.0)
}

impl LrSchedule {
    /// The learning rate at epoch or step `t` for base (or, for one-cycle, maximum) rate `base`.
    pub fn lr(&self, base: f64, t: u64) -> f64 {
        match *self {
            Self::Constant => base,
            Self::Linear { n_epochs, n_epochs_decay } => {
                let past = (t as f64 + 1.0 - n_epochs as f64).max(0.0);
                base * (1.0 - past / (n_epochs_decay as f64 + 1.0)).max(0.0)
            }
            Self::TfLinear { epoch_step, epochs } => {
                if t < epoch_step || epochs <= epoch_step {
                    base
                } else {
                    base * (epochs as f64 - t as f64) / (epochs - epoch_step) as f64
                }
            }
            Self::Step { step_size, gamma } => base * gamma.powi((t / step_size.max(1)) as i32),
            Self::OneCycle { .. } => self.one_cycle(base, 0.85, 0.95, t).0,
        }
    }

    /// One-cycle learning rate and momentum (β₁) at step `t`: momentum moves opposite to the
    /// rate, from `max_momentum` down to `base_momentum` at the peak and back. Other schedules
    /// return `max_momentum` unchanged.
    pub fn one_cycle(&self, max_lr: f64, base_momentum: f64, max_momentum: f64, t: u64) -> (f64, f64) {
        let Self::OneCycle { total_steps, pct_start, div_factor, final_div_factor } = *self else {
            return (self.lr(max_lr, t), max_momentum);
        };
        let initial_lr = max_lr / div_factor;
        let min_lr = initial_lr / final_div_factor;
        let warm_end = pct_start * total_steps as f64 - 1.0;
        let last = total_steps as f64 - 1.0;
        let t = t as f64;
        if t <= warm_end {
            let pct = t / warm_end;
            (annealing_cos(initial_lr, max_lr, pct), annealing_cos(max_momentum, base_momentum, pct))
        } else {
            let pct = (t - warm_end) / (last - warm_end);
            (annealing_cos(max_lr, min_lr, pct), annealing_cos(base_momentum, max_momentum, pct))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() <= 1e-12 * b.abs().max(1.0), "{a} != {b}");
    }

    #[test]
    fn linear_decay_matches_hand_values() {
        // 2 constant + 2 decay epochs: multipliers 1, 1, 1 - 1/3, 1 - 2/3.
        let s = LrSchedule::Linear { n_epochs: 2, n_epochs_decay: 2 };
        let lrs: Vec<f64> = (0..4).map(|e| s.lr(3e-4, e)).collect();
        for (got, want) in lrs.iter().zip([3e-4, 3e-4, 2e-4, 1e-4]) {
            close(*got, want);
        }
    }

    #[test]
    fn tf_linear_matches_hand_values() {
        // E = 20, epoch_step = 10: epoch 19 runs at lr·1/10 (the Alderley script).
        let s = LrSchedule::TfLinear { epoch_step: 10, epochs: 20 };
        close(s.lr(2e-4, 9), 2e-4);
        close(s.lr(2e-4, 10), 2e-4);
        close(s.lr(2e-4, 15), 1e-4);
        close(s.lr(2e-4, 19), 2e-5);
        // E = 10, epoch_step = 10: no decay (the BDD script).
        let s = LrSchedule::TfLinear { epoch_step: 10, epochs: 10 };
        close(s.lr(2e-4, 9), 2e-4);
    }

    #[test]
    fn step_matches_md4all() {
        let s = LrSchedule::Step { step_size: 5, gamma: 0.5 };
        let want = [
            2e-4, 2e-4, 2e-4, 2e-4, 2e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 5e-5, 5e-5, 5e-5, 5e-5, 5e-5, 2.5e-5,
        ];
        for (e, w) in want.iter().enumerate() {
            close(s.lr(2e-4, e as u64), *w);
        }
    }

    #[test]
    fn one_cycle_matches_hand_values() {
        // total 11 steps, pct 0.3: warm-up ends at step 2.3, annealing ends at step 10.
        let s = LrSchedule::OneCycle {
            total_steps: 11,
            pct_start: 0.3,
            div_factor: 25.0,
            final_div_factor: 100.0,
        };
        let max = 1.0;
        let initial = 0.04;
        let min = 0.0004;
        let (lr0, m0) = s.one_cycle(max, 0.85, 0.95, 0);
        close(lr0, initial);
        close(m0, 0.95);
        // step 1: pct = 1/2.3, lr = max + (initial - max)/2·(1 + cos(π/2.3)).
        let want1 = max + (initial - max) / 2.0 * (1.0 + (PI / 2.3).cos());
        close(s.one_cycle(max, 0.85, 0.95, 1).0, want1);
        // step 3: pct = 0.7/7.7 of the annealing phase.
        let want3 = min + (max - min) / 2.0 * (1.0 + (PI * 0.7 / 7.7).cos());
        let (lr3, m3) = s.one_cycle(max, 0.85, 0.95, 3);
        close(lr3, want3);
        close(m3, 0.95 + (0.85 - 0.95) / 2.0 * (1.0 + (PI * 0.7 / 7.7).cos()));
        // the last step lands on the minimum with the momentum back at its maximum.
        let (lr10, m10) = s.one_cycle(max, 0.85, 0.95, 10);
        close(lr10, min);
        close(m10, 0.95);
        close(s.lr(max, 10), min);
    }
}
