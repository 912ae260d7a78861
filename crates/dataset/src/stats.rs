//! `md4all-data stats`: md4all's time-dependent normalization statistics of a training set — a
//! scalar mean and std over all pixels and channels of RGB in [0, 1], per group (day: every
//! condition but night; night: night and night-rain), over the originals and, when attached,
//! their translations (a translation counts in its target condition's group).
use crate::manifest::Manifest;
use crate::normalize::{Accumulator, DaytimeStats, MeanStd};
use crate::Condition;
use rayon::prelude::*;
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum StatsError {
    #[error("{path}: cannot read image: {cause}")]
    Decode { path: PathBuf, cause: String },
    #[error("no {0} images to compute statistics from (attach night translations with --translations?)")]
    Empty(&'static str),
}

/// Accumulates one image file.
fn accumulate(path: PathBuf) -> Result<Accumulator, StatsError> {
    let img = image::open(&path)
        .map_err(|e| StatsError::Decode { path: path.clone(), cause: e.to_string() })?
        .into_rgb8();
    let px: Vec<f32> = img.as_raw().iter().map(|&v| v as f32 / 255.0).collect();
    Ok(Accumulator::of(&px))
}

/// Day and night statistics of `manifest` (and its attached translations). A group without
/// images falls back to `fallback` for that group when given, else is an error.
pub fn compute(manifest: &Manifest, fallback: Option<DaytimeStats>) -> Result<DaytimeStats, StatsError> {
    let mut jobs: Vec<(bool, PathBuf)> = Vec::new();
    for s in &manifest.samples {
        jobs.push((s.condition.is_night(), manifest.resolve(&s.image)));
        for (c, rel) in &s.translations {
            jobs.push((c.is_night(), manifest.resolve(rel)));
        }
    }
    let parts: Vec<(bool, Accumulator)> =
        jobs.into_par_iter().map(|(night, p)| accumulate(p).map(|a| (night, a))).collect::<Result<_, _>>()?;
    let (mut day, mut night) = (Accumulator::default(), Accumulator::default());
    for (is_night, a) in parts {
        if is_night {
            night = night.merge(a);
        } else {
            day = day.merge(a);
        }
    }
    let group = |a: Accumulator, name: &'static str, fb: Option<MeanStd>| -> Result<MeanStd, StatsError> {
        if a.images > 0 {
            Ok(a.mean_std())
        } else {
            fb.ok_or(StatsError::Empty(name))
        }
    };
    Ok(DaytimeStats {
        day: group(day, "day", fallback.map(|f| f.day))?,
        night: group(night, "night", fallback.map(|f| f.night))?,
    })
}

/// How a condition is grouped.
pub fn group_of(c: Condition) -> &'static str {
    if c.is_night() {
        "night"
    } else {
        "day"
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::manifest::tests::sample;

    #[test]
    fn constant_images_give_exact_statistics_per_group() {
        let dir = tempfile::tempdir().unwrap();
        image::RgbImage::from_pixel(4, 2, image::Rgb([51, 51, 51])).save(dir.path().join("day.png")).unwrap();
        // Night: half the pixels 0, half 255 → mean 0.5, std 0.5.
        let mut night = image::RgbImage::new(4, 2);
        for (i, p) in night.pixels_mut().enumerate() {
            *p = if i % 2 == 0 { image::Rgb([0, 0, 0]) } else { image::Rgb([255, 255, 255]) };
        }
        night.save(dir.path().join("night.png")).unwrap();
        let mut a = sample("a");
        a.image = "day.png".into();
        a.translations = [(Condition::Night, "night.png".to_string())].into();
        let m = Manifest { root: dir.path().into(), samples: vec![a] };
        let s = compute(&m, None).unwrap();
        assert!((s.day.mean - 0.2).abs() < 1e-7 && s.day.std < 1e-6, "{s:?}");
        assert!((s.night.mean - 0.5).abs() < 1e-12 && (s.night.std - 0.5).abs() < 1e-12, "{s:?}");
        assert_eq!((s.day.images, s.night.images), (1, 1));
        let mut no_night = m.clone();
        no_night.samples[0].translations.clear();
        assert!(matches!(compute(&no_night, None), Err(StatsError::Empty("night"))));
        let fb = compute(&no_night, Some(DaytimeStats::nuscenes())).unwrap();
        assert_eq!(fb.night, DaytimeStats::nuscenes().night);
    }
}
