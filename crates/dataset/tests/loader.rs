//! The loader on a small synthetic world: what the mixer replaces and what it never touches,
//! flips, noise, batching, resume, and bad inputs.
use md4all_dataset::augment::{
    self, Crop, IntrinsicsScaling, Jitter, JitterConfig, JitterOrder, NoiseConfig, NoiseKind,
    PixelArithmetic, Planar,
};
use md4all_dataset::loader::{Loader, LoaderConfig};
use md4all_dataset::manifest::Manifest;
use md4all_dataset::mix::Mixer;
use md4all_dataset::normalize::Normalization;
use md4all_dataset::rng::{Purpose, SampleRng};
use md4all_dataset::synth::{self, SynthConfig};
use md4all_dataset::translations::{attach, TranslationSource};
use md4all_dataset::Condition;
use std::path::Path;
use tch::Tensor;

fn world(dir: &Path) -> Manifest {
    let cfg =
        SynthConfig { train_sequences: 1, train_frames: 10, oracle: true, ..SynthConfig::sized(32, 96) };
    synth::generate(dir, &cfg, 1, &|| {}).unwrap();
    let mut m = Manifest::read(&dir.join("train.jsonl")).unwrap();
    // Attach two of the oracle's conditions.
    let report =
        attach(&mut m, &[TranslationSource::Manifest(dir.join("oracle/translations.jsonl"))]).unwrap();
    assert_eq!(report.attached[&Condition::Night], 8);
    for s in &mut m.samples {
        s.translations.retain(|c, _| matches!(c, Condition::Night | Condition::DayRain));
    }
    m
}

/// Originals at the network size (the world is rendered at it: no resize).
fn original(m: &Manifest, rel: &str) -> Planar {
    augment::load(&m.resolve(rel), &Crop::default(), 96, 32).unwrap().0
}

fn plain() -> LoaderConfig {
    LoaderConfig {
        height: 32,
        width: 96,
        batch_size: 3,
        jitter: None,
        flip_probability: 0.0,
        noise: NoiseConfig { probability: 0.0, kind: NoiseKind::Uniform },
        arithmetic: PixelArithmetic::Float,
        normalization: Normalization::None,
        depth: true,
        ..LoaderConfig::default()
    }
}

#[test]
fn translated_inputs_replace_only_the_depth_input() {
    let dir = tempfile::tempdir().unwrap();
    let m = world(dir.path());
    let loader = Loader::new(m.clone(), LoaderConfig { mix: Some(Mixer { probability: 1.0 }), ..plain() }, 5);
    let mut seen = std::collections::BTreeSet::new();
    for entry in 0..8 {
        let it = loader.item(0, entry).unwrap();
        let s = &m.samples[it.index];
        let c = it.translated.expect("x = 1 always translates");
        seen.insert(c);
        assert_eq!(it.depth_condition, c, "a translated input carries its target condition");
        assert_eq!(it.condition, Condition::DayClear);
        assert_eq!(it.depth_input, original(&m, &s.translations[&c]));
        // Everything else is the original easy sample.
        let frames = [&s.image, s.prev.as_ref().unwrap(), s.next.as_ref().unwrap()];
        for (f, rel) in frames.iter().enumerate() {
            assert_eq!(it.color[f], original(&m, rel), "loss image {f}");
            assert_eq!(it.pose_inputs[f], original(&m, rel), "pose input {f}");
        }
        assert_eq!(it.teacher_input, original(&m, &s.image));
        assert!(it.depth.as_ref().unwrap().iter().any(|d| *d > 0.0));
        assert_eq!(it.intrinsics, s.intrinsics, "no crop, no resize: intrinsics unchanged");
    }
    assert_eq!(seen.len(), 2, "both conditions drawn");
    let originals =
        Loader::new(m.clone(), LoaderConfig { mix: Some(Mixer { probability: 0.0 }), ..plain() }, 5);
    let it = originals.item(0, 2).unwrap();
    assert_eq!((it.translated, it.depth_condition), (None, Condition::DayClear));
    assert_eq!(it.depth_input, it.color[0]);
}

#[test]
fn jitter_noise_and_flip_follow_their_settings() {
    let dir = tempfile::tempdir().unwrap();
    let m = world(dir.path());
    let cfg = LoaderConfig {
        jitter: Some(JitterConfig::default()),
        noise: NoiseConfig { probability: 0.5, kind: NoiseKind::Uniform },
        flip_probability: 0.5,
        repeat: 25,
        ..plain()
    };
    let loader = Loader::new(m.clone(), cfg, 9);
    let (mut noised, mut flipped, n) = (0, 0, 200);
    for entry in 0..n {
        let it = loader.item(0, entry).unwrap();
        let s = &m.samples[it.index];
        let mut clean = original(&m, &s.image);
        if it.flipped {
            flipped += 1;
            clean.flip_horizontal();
            assert_eq!(it.intrinsics[2], 96.0 - 1.0 - s.intrinsics[2], "flip mirrors cx");
        } else {
            assert_eq!(it.intrinsics, s.intrinsics);
        }
        assert_eq!(it.color[0], clean, "the loss image is the clean original (flipped with the sample)");
        assert_eq!(it.teacher_input, clean, "the teacher sees the clean original");
        // The depth and pose copies of the keyframe share jitter and noise: identical here.
        assert_eq!(it.depth_input, it.pose_inputs[0]);
        if it.noised {
            noised += 1;
            // Re-jitter the clean image the same way (noise off) and compare: the difference is
            // the noise pattern, within [0.005, 0.05] wherever no clamping happened.
            let quiet = LoaderConfig {
                noise: NoiseConfig { probability: 0.0, kind: NoiseKind::Uniform },
                ..loader.config.clone()
            };
            let q = Loader::new(m.clone(), quiet, 9).item(0, entry).unwrap();
            for (a, b) in it.depth_input.data.iter().zip(&q.depth_input.data) {
                let d = a - b;
                if *a < 1.0 && *a > 0.0 {
                    assert!((0.005 - 1e-6..=0.05 + 1e-6).contains(&d), "noise {d}");
                }
            }
        }
    }
    let share = |k: usize| k as f64 / n as f64;
    assert!((share(noised) - 0.5).abs() < 0.1, "noised share {}", share(noised));
    assert!((share(flipped) - 0.5).abs() < 0.1, "flipped share {}", share(flipped));
}

#[test]
fn epochs_batch_deterministically_and_resume_mid_epoch() {
    let dir = tempfile::tempdir().unwrap();
    let m = world(dir.path());
    let loader = Loader::new(
        m,
        LoaderConfig { mix: Some(Mixer { probability: 0.5 }), noise: NoiseConfig::default(), ..plain() },
        3,
    );
    assert_eq!(loader.batches_per_epoch(), 2, "8 samples, batch 3, drop last");
    let a: Vec<_> = loader.epoch(4, 0).map(|b| b.unwrap()).collect();
    let b: Vec<_> = loader.epoch(4, 1).map(|b| b.unwrap()).collect();
    assert_eq!(a.len(), 2);
    assert_eq!(b.len(), 1);
    assert_eq!(a[1].ids, b[0].ids);
    assert!(a[1].depth_input.equal(&b[0].depth_input), "a resumed epoch sees the same batch");
    assert_eq!(a[0].depth_input.size(), [3, 3, 32, 96]);
    assert_eq!(a[0].color.len(), 3);
    assert_eq!(a[0].intrinsics.size(), [3, 4]);
    assert_eq!(a[0].translation.size(), [3, 2]);
    assert_eq!(a[0].depth.as_ref().unwrap().size(), [3, 1, 32, 96]);
    let other: Vec<_> = loader.epoch(5, 0).map(|b| b.unwrap().ids).collect();
    assert_ne!(other, a.iter().map(|b| b.ids.clone()).collect::<Vec<_>>(), "epochs shuffle differently");
}

#[test]
fn a_corrupt_jpeg_stops_the_run_unless_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = world(dir.path());
    // Replace sample 3's keyframe by a JPEG cut short.
    let png = m.resolve(&m.samples[3].image);
    let mut jpeg = Vec::new();
    image::open(&png)
        .unwrap()
        .write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg)
        .unwrap();
    let bad = dir.path().join("broken.jpg");
    std::fs::write(&bad, &jpeg[..jpeg.len() / 3]).unwrap();
    m.samples[3].image = "broken.jpg".into();
    let cfg = LoaderConfig { batch_size: 4, shuffle: false, ..plain() };
    let loader = Loader::new(m.clone(), cfg.clone(), 0);
    let results: Vec<_> = loader.epoch(0, 0).collect();
    assert_eq!(results.len(), 1, "the run stops at the bad batch");
    let e = results[0].as_ref().unwrap_err().to_string();
    assert!(e.contains("broken.jpg") && e.contains(&m.samples[3].id), "{e}");

    let skipping = Loader::new(m, LoaderConfig { skip_bad: true, ..cfg }, 0);
    let batches: Vec<_> = skipping.epoch(0, 0).map(|b| b.unwrap()).collect();
    assert_eq!(batches.iter().map(|b| b.len()).sum::<usize>(), 7);
    assert_eq!(skipping.skipped(), 1);
}

#[test]
fn random_crops_share_one_offset_per_sample() {
    let dir = tempfile::tempdir().unwrap();
    let m = world(dir.path());
    let cfg = LoaderConfig { random_crop: Some([16, 40]), ..plain() };
    let loader = Loader::new(m.clone(), cfg, 2);
    let mut offsets = std::collections::BTreeSet::new();
    for entry in 0..8 {
        let it = loader.item(0, entry).unwrap();
        let s = &m.samples[it.index];
        let (left, top) = (s.intrinsics[2] - it.intrinsics[2], s.intrinsics[3] - it.intrinsics[3]);
        offsets.insert((left as u32, top as u32));
        let full = original(&m, &s.image);
        assert_eq!(it.color[0], full.crop(left as u32, top as u32, 40, 16));
        let prev = original(&m, s.prev.as_ref().unwrap());
        assert_eq!(it.color[1], prev.crop(left as u32, top as u32, 40, 16), "neighbours share the crop");
        assert_eq!(it.depth.as_ref().unwrap().len(), 40 * 16);
    }
    assert!(offsets.len() > 3, "offsets vary: {offsets:?}");
    let b = loader.epoch(0, 0).next().unwrap().unwrap();
    assert_eq!(b.color[0].size(), [3, 3, 16, 40]);
}

#[test]
fn resize_and_crop_reach_the_network_size() {
    let dir = tempfile::tempdir().unwrap();
    let m = world(dir.path());
    for scaling in [IntrinsicsScaling::Md4all, IntrinsicsScaling::PixelCentre] {
        let cfg = LoaderConfig {
            height: 16,
            width: 40,
            crop: Crop { bottom: 0.25, ..Default::default() },
            intrinsics_scaling: scaling,
            ..plain()
        };
        let it = Loader::new(m.clone(), cfg, 0).item(0, 0).unwrap();
        assert_eq!((it.color[0].width, it.color[0].height), (40, 16));
        let k = m.samples[it.index].intrinsics;
        // 96×32 → crop to 96×24 → 40×16: md4all scales row 1 by the uncropped 16/32 with no
        // half-pixel term, the pixel-centre rule by the crop's 16/24 about pixel centres.
        let (sy, half) = match scaling {
            IntrinsicsScaling::Md4all => (16.0 / 32.0, 0.0),
            IntrinsicsScaling::PixelCentre => (16.0 / 24.0, 0.5),
        };
        assert!((it.intrinsics[0] - k[0] * 40.0 / 96.0).abs() < 1e-9);
        assert!((it.intrinsics[1] - k[1] * sy).abs() < 1e-9);
        assert!((it.intrinsics[3] - ((k[3] + half) * sy - half)).abs() < 1e-9);
        let d = it.depth.unwrap();
        assert_eq!(d.len(), 40 * 16);
        assert!(d.iter().filter(|v| **v > 0.0).count() > 20, "sparse points survive the resize");
    }
}

#[test]
fn ground_truth_at_another_size_maps_onto_the_network_input() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = world(dir.path());
    // The first sample's ground truth at twice the image's size (a native-size map of a resized
    // image): each point at (2u, 2v) of the big map lands on (u, v), the same as from the image-size map.
    let s = &m.samples[0];
    let (w, h, small) = md4all_dataset::depth_png::read(&m.resolve(s.depth.as_ref().unwrap())).unwrap();
    let mut big = vec![0.0f32; (4 * w * h) as usize];
    for (i, &d) in small.iter().enumerate() {
        let (u, v) = (i as u32 % w, i as u32 / w);
        big[((2 * v) * 2 * w + 2 * u) as usize] = d;
    }
    let path = dir.path().join("big.png");
    md4all_dataset::depth_png::write(&path, 2 * w, 2 * h, &big).unwrap();
    let want =
        Loader::new(m.clone(), LoaderConfig { shuffle: false, ..plain() }, 0).item(0, 0).unwrap().depth;
    m.samples[0].depth = Some("big.png".into());
    let got = Loader::new(m, LoaderConfig { shuffle: false, ..plain() }, 0).item(0, 0).unwrap().depth;
    assert_eq!(got, want);
}

/// md4all jitters and noises PIL images: each operation rounds or truncates to 8 bits
/// (`md4all_dataset::pil`, checked against Pillow byte for byte in tests/jitter_pil.rs), in the
/// fixed order brightness, contrast, saturation, hue.
#[test]
fn md4alls_augmentation_runs_in_8_bit_in_a_fixed_order() {
    let dir = tempfile::tempdir().unwrap();
    let m = world(dir.path());
    let jc = JitterConfig::default();
    assert_eq!(jc.order, JitterOrder::Fixed);
    let cfg = LoaderConfig {
        jitter: Some(jc),
        noise: NoiseConfig { probability: 1.0, kind: NoiseKind::Gaussian },
        arithmetic: PixelArithmetic::Pil8,
        ..plain()
    };
    let loader = Loader::new(m.clone(), cfg.clone(), 4);
    for entry in 0..3usize {
        let it = loader.item(0, entry).unwrap();
        let s = &m.samples[it.index];
        let jitter = Jitter::draw(&jc, &mut SampleRng::new(4, 0, entry as u64, Purpose::Jitter));
        assert_eq!(jitter.order, [0, 1, 2, 3]);
        let mut noise_rng = SampleRng::new(4, 0, entry as u64, Purpose::Noise);
        noise_rng.uniform(); // the draw that decides whether the sample is noised
        let clean = original(&m, &s.image);
        let field = augment::noise_field(NoiseKind::Gaussian, clean.data.len(), &mut noise_rng);
        let mut rgb = clean.to_rgb8();
        md4all_dataset::pil::jitter(
            &mut rgb,
            jitter.brightness,
            jitter.contrast,
            jitter.saturation,
            jitter.hue,
        );
        md4all_dataset::pil::add_noise_truncating(&mut rgb, &field);
        assert_eq!(it.depth_input, Planar::from_rgb8(96, 32, &rgb), "entry {entry}");
        assert!(it.depth_input.data.iter().all(|v| (v * 255.0 - (v * 255.0).round()).abs() < 1e-3));
        // The f32 arithmetic of the same draws is off the 8-bit grid.
        let float =
            Loader::new(m.clone(), LoaderConfig { arithmetic: PixelArithmetic::Float, ..cfg.clone() }, 4);
        let f = float.item(0, entry).unwrap().depth_input;
        assert!(f.data.iter().any(|v| (v * 255.0 - (v * 255.0).round()).abs() > 1e-2));
    }
    // torchvision's random order draws the same factors, in another order.
    let random = JitterConfig { order: JitterOrder::Random, ..jc };
    let a = Jitter::draw(&jc, &mut SampleRng::new(1, 2, 3, Purpose::Jitter));
    let b = Jitter::draw(&random, &mut SampleRng::new(1, 2, 3, Purpose::Jitter));
    assert_eq!(
        (a.brightness, a.contrast, a.saturation, a.hue),
        (b.brightness, b.contrast, b.saturation, b.hue)
    );
    let orders: std::collections::BTreeSet<[usize; 4]> =
        (0..64).map(|i| Jitter::draw(&random, &mut SampleRng::new(1, 0, i, Purpose::Jitter)).order).collect();
    assert!(orders.len() > 10, "random orders vary: {}", orders.len());
}

/// The host batch holds 8-bit images and each input's normalization; on the device they become
/// exactly what normalizing the 8-bit images' [0, 1] values on the CPU gives, per sample: by its
/// (target) condition, or by its own statistics.
#[test]
fn host_batches_become_the_cpu_normalized_inputs_on_the_device() {
    use md4all_dataset::normalize::DaytimeStats;
    let dir = tempfile::tempdir().unwrap();
    let m = world(dir.path());
    let planar = |t: &Tensor| -> Vec<f32> {
        let levels = Vec::<u8>::try_from(t.flatten(0, -1)).unwrap();
        levels.iter().map(|x| f32::from(*x) / 255.0).collect()
    };
    let values = |t: &Tensor| Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
    let stats = DaytimeStats::nuscenes();
    for normalization in
        [Normalization::Daytime { stats }, Normalization::Image, Normalization::Imagenet, Normalization::None]
    {
        let cfg = LoaderConfig {
            batch_size: 4,
            shuffle: false,
            mix: Some(Mixer { probability: 0.5 }),
            jitter: Some(JitterConfig::default()),
            noise: NoiseConfig::default(),
            flip_probability: 0.5,
            arithmetic: PixelArithmetic::Pil8,
            normalization,
            ..plain()
        };
        let loader = Loader::new(m.clone(), cfg, 11);
        let host = loader.epoch(0, 0).next().unwrap().unwrap();
        assert_eq!(host.depth_input.kind(), tch::Kind::Uint8);
        assert_eq!(host.color[0].size(), [4, 3, 32, 96]);
        let b = host.to_device(tch::Device::Cpu);
        let translated = host.translated.iter().filter(|t| t.is_some()).count();
        assert!((1..4).contains(&translated), "{normalization:?}: {translated} of 4 translated");
        for i in 0..4 {
            let reference = |x: &Tensor, c: Condition| {
                let mut v = planar(&x.get(i));
                normalization.apply(&mut v, c);
                v
            };
            let (own, target) = (host.condition[i as usize], host.depth_condition[i as usize]);
            assert_eq!(
                values(&b.depth_input.get(i)),
                reference(&host.depth_input, target),
                "{normalization:?} {i}"
            );
            assert_eq!(values(&b.teacher_input.get(i)), reference(&host.color[0], own));
            for f in 0..3 {
                assert_eq!(values(&b.pose_inputs[f].get(i)), reference(&host.pose_inputs[f], own));
                assert_eq!(values(&b.color[f].get(i)), planar(&host.color[f].get(i)));
            }
            // Loader::item is the same sample through a batch of one.
            let it = loader.item(0, i as usize).unwrap();
            assert_eq!(it.depth_input.data, values(&b.depth_input.get(i)));
        }
    }
}

/// Data-parallel shards: in every epoch each rank's batch k is its share of global batch k of
/// the one-process epoch with a batch of B·ranks, so the ranks together cover the epoch's entries
/// once each (the last partial global batch dropped), and an entry's augmentation does not
/// depend on the rank that loads it.
#[test]
fn epoch_shards_cover_the_set_exactly_once() {
    use md4all_dataset::loader::Shard;
    let dir = tempfile::tempdir().unwrap();
    let m = world(dir.path());
    let cfg = LoaderConfig { batch_size: 2, repeat: 3, noise: NoiseConfig::default(), ..plain() };
    for ranks in [2usize, 3] {
        let whole =
            Loader::new(m.clone(), LoaderConfig { batch_size: 2 * ranks, drop_last: true, ..cfg.clone() }, 4);
        let shards: Vec<Loader> = (0..ranks)
            .map(|rank| {
                Loader::new(m.clone(), LoaderConfig { shard: Shard { rank, ranks }, ..cfg.clone() }, 4)
            })
            .collect();
        let per_epoch = whole.batches_per_epoch();
        assert_eq!(per_epoch, 24 / (2 * ranks));
        for epoch in [0u64, 3] {
            let global: Vec<_> = whole.epoch(epoch, 0).map(|b| b.unwrap()).collect();
            let parts: Vec<Vec<_>> =
                shards.iter().map(|s| s.epoch(epoch, 0).map(|b| b.unwrap()).collect()).collect();
            let mut seen = Vec::new();
            for (k, g) in global.iter().enumerate() {
                let ids: Vec<String> = parts.iter().flat_map(|p| p[k].ids.clone()).collect();
                assert_eq!(ids, g.ids, "ranks {ranks}, epoch {epoch}, batch {k}");
                let inputs: Vec<Tensor> = parts.iter().map(|p| p[k].depth_input.shallow_clone()).collect();
                assert!(Tensor::cat(&inputs, 0).equal(&g.depth_input), "the same augmented samples");
                seen.extend(ids);
            }
            assert_eq!(parts.iter().map(Vec::len).collect::<Vec<_>>(), vec![per_epoch; ranks]);
            let order = whole.order(epoch);
            let expected: Vec<String> = order[..per_epoch * 2 * ranks]
                .iter()
                .map(|&e| m.samples[e % m.samples.len()].id.clone())
                .collect();
            assert_eq!(seen, expected, "every entry of the epoch once, in order");
        }
    }
}
