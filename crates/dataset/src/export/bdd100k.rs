//! The synthetic world as a BDD100K-format folder: `images/100k/{train,val}/NAME.jpg` and the
//! 100k release's label files `labels/bdd100k_labels_images_{train,val}.json`, whose frames carry
//! `attributes.timeofday` / `weather` / `scene` (and an empty box list).
//!
//! Train: the day-clear train frames (daytime; weather clear, partly cloudy or overcast in turn;
//! every 7th frame from the 4th labelled `dawn/dusk` and every 11th from the 6th `undefined`, as
//! BDD100K has both), and the GAN frames of each adverse condition (night: night/clear,
//! day-rain: daytime/rainy, night-rain: night/rainy, fog: daytime/foggy, snow: daytime/snowy).
//! Val: the validation frames in all six conditions, labelled the same way.
use super::{claim_empty, read_world};
use crate::real::bdd100k::{Attributes, Frame};
use crate::real::{encode_rgb, read_rgb, write_file};
use crate::synth::{image_path, noise::hash, Split};
use crate::Condition;
use anyhow::{bail, Context};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

/// One exported image.
#[derive(Debug, Clone, Serialize)]
pub struct ExportedImage {
    pub split: String,
    pub name: String,
    pub world_image: String,
    pub timeofday: String,
    pub weather: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct Export {
    pub images: Vec<ExportedImage>,
    /// Label files written, per split.
    pub labels: BTreeMap<String, String>,
    pub seconds: f64,
}

/// A condition's (timeofday, weather) labels.
pub fn attributes_of(c: Condition) -> (&'static str, &'static str) {
    match c {
        Condition::DayClear => ("daytime", "clear"),
        Condition::Night => ("night", "clear"),
        Condition::DayRain => ("daytime", "rainy"),
        Condition::NightRain => ("night", "rainy"),
        Condition::Fog => ("daytime", "foggy"),
        Condition::Snow => ("daytime", "snowy"),
    }
}

/// Writes the world at `world_dir` into `out` in BDD100K's layout.
pub fn export(world_dir: &Path, out: &Path) -> anyhow::Result<Export> {
    let start = std::time::Instant::now();
    let world = read_world(world_dir)?;
    let cfg = &world.config;
    let ext = cfg.image_ext();
    let mut plan: Vec<(Split, Condition, &str)> = vec![(Split::Train, Condition::DayClear, "train")];
    for c in Condition::ADVERSE {
        plan.push((Split::Gan(c), c, "train"));
    }
    for c in Condition::ALL {
        plan.push((Split::Val, c, "val"));
    }
    claim_empty(out)?;
    let mut images = Vec::new();
    let mut day_index = 0usize;
    for (p, (split, condition, bdd_split)) in plan.into_iter().enumerate() {
        for (s, seq) in world.sequences(split).iter().enumerate() {
            for f in 0..seq.cameras.len() {
                let (mut timeofday, mut weather) = attributes_of(condition);
                if split == Split::Train {
                    weather = ["clear", "partly cloudy", "overcast"][day_index % 3];
                    if day_index % 7 == 3 {
                        timeofday = "dawn/dusk";
                    } else if day_index % 11 == 5 {
                        timeofday = "undefined";
                    }
                    day_index += 1;
                }
                let h = hash(world.seed, p as u64, s as u64, f as u64);
                images.push(ExportedImage {
                    split: bdd_split.into(),
                    name: format!("{:08x}-{:08x}.jpg", (h >> 32) as u32, h as u32),
                    world_image: image_path(split, condition, &seq.name, f, ext),
                    timeofday: timeofday.into(),
                    weather: weather.into(),
                });
            }
        }
    }
    if images.is_empty() {
        bail!("{} holds no train, GAN or val frames to export", world_dir.display());
    }
    images
        .par_iter()
        .map(|im| -> anyhow::Result<()> {
            let src = world_dir.join(&im.world_image);
            let dst = out.join("images/100k").join(&im.split).join(&im.name);
            if ext == "jpg" {
                write_file(&dst, &std::fs::read(&src).with_context(|| format!("reading {}", src.display()))?)
            } else {
                write_file(&dst, &encode_rgb(&read_rgb(&src)?, true, 95)?)
            }
        })
        .collect::<anyhow::Result<Vec<()>>>()?;
    let mut labels = BTreeMap::new();
    for split in ["train", "val"] {
        let frames: Vec<Frame> = images
            .iter()
            .filter(|im| im.split == split)
            .map(|im| Frame {
                name: im.name.clone(),
                attributes: Attributes {
                    weather: im.weather.clone(),
                    scene: "city street".into(),
                    timeofday: im.timeofday.clone(),
                },
                timestamp: Some(10000),
                labels: Vec::new(),
            })
            .collect();
        if frames.is_empty() {
            continue;
        }
        let path = out.join(format!("labels/bdd100k_labels_images_{split}.json"));
        write_file(&path, &serde_json::to_vec(&frames).expect("frames serialize"))?;
        labels.insert(split.to_string(), path.display().to_string());
    }
    Ok(Export { images, labels, seconds: start.elapsed().as_secs_f64() })
}
