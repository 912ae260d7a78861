//! md4all's mixer: per sample, independently, with probability x the depth net's keyframe input
//! is replaced by one of the sample's translations, chosen uniformly among the conditions it has;
//! otherwise the original stays. Neighbour frames, pose inputs, loss images and the teacher input
//! are never touched. A translated input's label becomes its target condition.
//!
//! x = 0.66 with night and rain translations gives about a third each of day, rain and night,
//! as md4all's nuScenes recipe; x = 0.5 with night only is its RobotCar recipe.
use crate::rng::{Purpose, SampleRng};
use crate::Condition;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mixer {
    /// Probability x that a sample's depth input is a translation. md4all: 0.66 (nuScenes), 0.5 (RobotCar).
    pub probability: f64,
}

impl Mixer {
    /// The condition whose translation replaces the keyframe input of sample `index` in `epoch`,
    /// or `None` for the original. `available` lists the sample's translations.
    pub fn draw(&self, seed: u64, epoch: u64, index: u64, available: &[Condition]) -> Option<Condition> {
        let mut rng = SampleRng::new(seed, epoch, index, Purpose::Mix);
        let translate = rng.uniform() < self.probability;
        let pick = rng.below(available.len().max(1));
        (translate && !available.is_empty()).then(|| available[pick])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn share_of_translated_inputs_is_x_and_conditions_are_uniform() {
        let n = 20_000u64;
        for x in [0.66, 0.5] {
            let m = Mixer { probability: x };
            let conditions = [Condition::Night, Condition::DayRain, Condition::Fog];
            let mut counts = [0usize; 3];
            let mut translated = 0;
            for i in 0..n {
                if let Some(c) = m.draw(42, 3, i, &conditions) {
                    translated += 1;
                    counts[conditions.iter().position(|k| *k == c).unwrap()] += 1;
                }
            }
            let share = translated as f64 / n as f64;
            assert!((share - x).abs() < 0.01, "x = {x}: share {share}");
            for c in counts {
                let frac = c as f64 / translated as f64;
                assert!((frac - 1.0 / 3.0).abs() < 0.015, "x = {x}: condition share {frac}");
            }
        }
    }

    #[test]
    fn one_translation_is_taken_with_probability_x_and_none_never() {
        let m = Mixer { probability: 0.3 };
        let hits = (0..20_000u64)
            .filter(|&i| m.draw(1, 0, i, &[Condition::Night]) == Some(Condition::Night))
            .count();
        assert!((hits as f64 / 20_000.0 - 0.3).abs() < 0.01);
        assert!((0..1000u64).all(|i| m.draw(1, 0, i, &[]).is_none()));
        assert!((0..1000u64).all(|i| Mixer { probability: 0.0 }.draw(1, 0, i, &[Condition::Night]).is_none()));
    }

    #[test]
    fn draws_are_fixed_by_seed_epoch_and_index() {
        let m = Mixer { probability: 0.5 };
        let c = [Condition::Night, Condition::DayRain];
        let a: Vec<_> = (0..64u64).map(|i| m.draw(7, 2, i, &c)).collect();
        let b: Vec<_> =
            (0..64u64).rev().map(|i| m.draw(7, 2, i, &c)).collect::<Vec<_>>().into_iter().rev().collect();
        assert_eq!(a, b);
        let other_epoch: Vec<_> = (0..64u64).map(|i| m.draw(7, 3, i, &c)).collect();
        assert_ne!(a, other_epoch);
    }
}
