//! Input normalization (docs/design/depth.md §4): one scalar mean and std for all three channels of
//! RGB in [0, 1].
//! - `dataset`: 0.45 / 0.225 for every image (the baseline);
//! - `daytime`: md4all's time-dependent statistics, day or night by the input's condition label
//!   (a translated night input gets night statistics, translated rain day statistics);
//! - `image`: per-image standardization over all pixels and channels (unbiased std, as md4all's
//!   `Image` mode), for unknown conditions;
//! - `none`: the raw [0, 1] image (inference can switch normalization off).
//!
//! `md4all-data stats` computes the daytime statistics of a training set.
use crate::Condition;
use serde::{Deserialize, Serialize};
use tch::Tensor;

/// A group's scalar mean and standard deviation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
    /// Images the statistics were computed over (0 for fixed values).
    #[serde(default)]
    pub images: u64,
}

/// Day and night statistics, as `md4all-data stats` writes them and a run's config embeds them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaytimeStats {
    pub day: MeanStd,
    pub night: MeanStd,
}

impl DaytimeStats {
    /// md4all's published nuScenes values (`config/config.py`).
    pub fn nuscenes() -> Self {
        Self {
            day: MeanStd { mean: 0.4130, std: 0.2093, images: 0 },
            night: MeanStd { mean: 0.1652, std: 0.1728, images: 0 },
        }
    }
    /// md4all's published RobotCar values.
    pub fn robotcar() -> Self {
        Self {
            day: MeanStd { mean: 0.5758, std: 0.319, images: 0 },
            night: MeanStd { mean: 0.2471, std: 0.2627, images: 0 },
        }
    }
    pub fn of(&self, condition: Condition) -> MeanStd {
        if condition.is_night() {
            self.night
        } else {
            self.day
        }
    }
}

/// ImageNet's per-channel RGB statistics (torchvision).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case", deny_unknown_fields)]
pub enum Normalization {
    /// 0.45 / 0.225 for every image.
    Dataset,
    /// Day or night statistics by the condition label.
    Daytime { stats: DaytimeStats },
    /// Per-image (x − mean)/std over all pixels and channels.
    Image,
    /// ImageNet's per-channel mean (0.485, 0.456, 0.406) and std (0.229, 0.224, 0.225) on planar
    /// RGB (AdaBins, docs/design/depth.md §4.1).
    Imagenet,
    /// No normalization.
    None,
}

/// The map `(x − mean) · inv` per channel that a normalization applies to [0, 1] values: what
/// the loader computes per image on the CPU and the device applies to the batch
/// (`loader::HostBatch::to_device`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Affine {
    pub mean: [f32; 3],
    pub inv: [f32; 3],
}

impl Affine {
    /// The identity (`none`): `(x − 0) · 1` is `x` exactly.
    pub const IDENTITY: Self = Self { mean: [0.0; 3], inv: [1.0; 3] };

    fn scalar(mean: f64, std: f64) -> Self {
        let (mean, inv) = (mean as f32, 1.0 / std as f32);
        Self { mean: [mean; 3], inv: [inv; 3] }
    }

    /// Applies the map in place: per plane of planar RGB, or to every value of any layout when
    /// the three channels share it.
    ///
    /// # Panics
    ///
    /// If the channels differ and `pixels` is not whole planes of RGB.
    pub fn apply(&self, pixels: &mut [f32]) {
        let shared =
            self.mean.iter().all(|m| *m == self.mean[0]) && self.inv.iter().all(|i| *i == self.inv[0]);
        let plane = if shared {
            pixels.len().max(1)
        } else {
            assert_eq!(pixels.len() % 3, 0, "per-channel normalization needs planar RGB");
            (pixels.len() / 3).max(1)
        };
        for (c, chunk) in pixels.chunks_mut(plane).enumerate() {
            let (mean, inv) = (self.mean[c], self.inv[c]);
            for p in chunk {
                *p = (*p - mean) * inv;
            }
        }
    }
}

impl Normalization {
    /// The map this normalization applies to an input labelled `condition`; `stats` gives the
    /// image's own statistics over its [0, 1] values, and only `image` asks for them.
    pub fn affine(&self, condition: Condition, stats: impl FnOnce() -> Accumulator) -> Affine {
        match self {
            Self::None => Affine::IDENTITY,
            Self::Imagenet => Affine { mean: IMAGENET_MEAN, inv: IMAGENET_STD.map(|s| 1.0 / s) },
            Self::Dataset => Affine::scalar(0.45, 0.225),
            Self::Daytime { stats } => {
                let s = stats.of(condition);
                Affine::scalar(s.mean, s.std)
            }
            Self::Image => {
                // md4all's `img.std()`: torch's unbiased (n − 1) std.
                let s = stats();
                Affine::scalar(s.mean(), s.sample_std().max(1e-6))
            }
        }
    }

    /// Normalizes an image (planar RGB, or any layout for the modes that treat all channels
    /// alike) in place, for an input labelled `condition`.
    pub fn apply(&self, pixels: &mut [f32], condition: Condition) {
        let a = self.affine(condition, || Accumulator::of(pixels));
        a.apply(pixels);
    }

    /// [`Normalization::apply`] on a batch of [0, 1] images [B, 3, H, W] as a tensor op (training,
    /// evaluation, the exported model), each sample by its own condition label.
    pub fn apply_batch(&self, x: &Tensor, conditions: &[Condition]) -> Tensor {
        match self {
            Self::None => x.shallow_clone(),
            Self::Dataset => (x - 0.45) / 0.225,
            Self::Imagenet => {
                // Scalar ops per channel: a traced module (export) records them as it should, where
                // a tensor built from a slice would be captured as a bad constant.
                let planes: Vec<Tensor> = (0..3)
                    .map(|c| {
                        (x.narrow(1, c, 1) - IMAGENET_MEAN[c as usize] as f64)
                            / IMAGENET_STD[c as usize] as f64
                    })
                    .collect();
                Tensor::cat(&planes, 1)
            }
            Self::Image => {
                let mean = x.mean_dim([1i64, 2, 3].as_slice(), true, tch::Kind::Float);
                // md4all's `(img - img.mean()) / img.std()` (data/transforms.py): torch's unbiased std.
                let std = x.std_dim([1i64, 2, 3].as_slice(), true, true).clamp_min(1e-6);
                (x - mean) / std
            }
            Self::Daytime { stats }
                if conditions.iter().all(|c| c.is_night() == conditions[0].is_night()) =>
            {
                // One statistic for the batch: scalar ops (also what a traced export needs).
                let s = stats.of(conditions[0]);
                (x - s.mean) / s.std
            }
            Self::Daytime { stats } => {
                let (mean, std): (Vec<f32>, Vec<f32>) = conditions
                    .iter()
                    .map(|c| {
                        let s = stats.of(*c);
                        (s.mean as f32, s.std as f32)
                    })
                    .unzip();
                let b = conditions.len() as i64;
                let mean = Tensor::from_slice(&mean).view([b, 1, 1, 1]).to_device(x.device());
                let std = Tensor::from_slice(&std).view([b, 1, 1, 1]).to_device(x.device());
                (x - mean) / std
            }
        }
    }
}

/// Exact running sums for a mean and a population std (√(E[x²] − E[x]²)), in f64.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Accumulator {
    pub n: u64,
    pub sum: f64,
    pub sum_sq: f64,
    pub images: u64,
}

impl Accumulator {
    pub fn of(pixels: &[f32]) -> Self {
        let mut a = Self::default();
        a.add_image(pixels);
        a
    }
    /// [`Accumulator::of`] the planar [0, 1] image (x/255) of interleaved 8-bit RGB: the same
    /// values added in the same order (channel by channel), so the same sums to the bit.
    pub fn of_rgb8(rgb: &[u8]) -> Self {
        let mut a = Self::default();
        for c in 0..3 {
            for &x in rgb.iter().skip(c).step_by(3) {
                let p = (f32::from(x) / 255.0) as f64;
                a.sum += p;
                a.sum_sq += p * p;
            }
        }
        a.n = rgb.len() as u64;
        a.images = 1;
        a
    }
    pub fn add_image(&mut self, pixels: &[f32]) {
        for &p in pixels {
            let p = p as f64;
            self.sum += p;
            self.sum_sq += p * p;
        }
        self.n += pixels.len() as u64;
        self.images += 1;
    }
    pub fn merge(mut self, o: Self) -> Self {
        self.n += o.n;
        self.sum += o.sum;
        self.sum_sq += o.sum_sq;
        self.images += o.images;
        self
    }
    pub fn mean(&self) -> f64 {
        self.sum / self.n.max(1) as f64
    }
    pub fn std(&self) -> f64 {
        let m = self.mean();
        (self.sum_sq / self.n.max(1) as f64 - m * m).max(0.0).sqrt()
    }
    /// The unbiased std √(Σ(x − mean)²/(n − 1)), torch's default.
    pub fn sample_std(&self) -> f64 {
        let n = self.n as f64;
        if self.n < 2 {
            return 0.0;
        }
        self.std() * (n / (n - 1.0)).sqrt()
    }
    pub fn mean_std(&self) -> MeanStd {
        MeanStd { mean: self.mean(), std: self.std(), images: self.images }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_of_a_constant_image_are_exact_and_modes_apply() {
        let img = vec![0.25f32; 3 * 4 * 5];
        let a = Accumulator::of(&img);
        assert_eq!(a.mean(), 0.25);
        assert_eq!(a.std(), 0.0);
        // Two-valued image: mean 0.5, std 0.5 exactly.
        let two: Vec<f32> = (0..8).map(|i| if i % 2 == 0 { 0.0 } else { 1.0 }).collect();
        let a = Accumulator::of(&two);
        assert_eq!((a.mean(), a.std()), (0.5, 0.5));

        let mut x = vec![0.45f32 + 0.225];
        Normalization::Dataset.apply(&mut x, Condition::DayClear);
        assert!((x[0] - 1.0).abs() < 1e-6);
        let stats = DaytimeStats::nuscenes();
        let mut day = vec![0.4130f32];
        let mut night = vec![0.1652f32 + 0.1728];
        let n = Normalization::Daytime { stats };
        n.apply(&mut day, Condition::DayRain);
        n.apply(&mut night, Condition::NightRain);
        assert!(day[0].abs() < 1e-6 && (night[0] - 1.0).abs() < 1e-5);
        let mut img = two.clone();
        Normalization::Image.apply(&mut img, Condition::Fog);
        // 0, 1, 0, 1, …: mean 0.5, unbiased std 0.5·√(8/7), so ∓√(7/8).
        let h = (7.0f32 / 8.0).sqrt();
        assert!((img[0] + h).abs() < 1e-6 && (img[1] - h).abs() < 1e-6, "{img:?}");
        let mut raw = two.clone();
        Normalization::None.apply(&mut raw, Condition::Night);
        assert_eq!(raw, two);
        // Planar RGB, two pixels per plane: each plane by its own channel's statistics.
        let mut rgb = vec![0.485f32, 0.485 + 0.229, 0.456, 0.456 - 0.224, 0.406, 0.406 + 2.0 * 0.225];
        Normalization::Imagenet.apply(&mut rgb, Condition::Night);
        for (got, want) in rgb.iter().zip([0.0f32, 1.0, 0.0, -1.0, 0.0, 2.0]) {
            assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        }
    }
}
