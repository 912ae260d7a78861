//! `md4all-data prepare` on a small synthetic world: the prepared set gives the raw set's
//! batches (exactly as PNG, within a stated tolerance as JPEG), resumes, names a corrupt input,
//! refuses to write inside its input or over other settings, and `check` verifies it.
use md4all_dataset::augment::{
    Crop, IntrinsicsScaling, JitterConfig, NoiseConfig, NoiseKind, PixelArithmetic,
};
use md4all_dataset::loader::{Item, Loader, LoaderConfig};
use md4all_dataset::manifest::Manifest;
use md4all_dataset::mix::Mixer;
use md4all_dataset::normalize::Normalization;
use md4all_dataset::prepare::{self, ImageFormat, Options};
use md4all_dataset::synth::{self, SynthConfig};
use md4all_dataset::translations::{attach, TranslationSource};
use std::path::{Path, PathBuf};

/// A 48×144 world with the oracle's translations attached, written as `with-translations.jsonl`.
fn world(dir: &Path) -> PathBuf {
    let cfg =
        SynthConfig { train_sequences: 1, train_frames: 8, oracle: true, ..SynthConfig::sized(48, 144) };
    synth::generate(dir, &cfg, 3, &|| {}).unwrap();
    let mut m = Manifest::read(&dir.join("train.jsonl")).unwrap();
    attach(&mut m, &[TranslationSource::Manifest(dir.join("oracle/translations.jsonl"))]).unwrap();
    let path = dir.join("with-translations.jsonl");
    m.write(&path).unwrap();
    path
}

fn options(manifest: &Path, out: &Path, format: ImageFormat) -> Options {
    Options {
        manifest: manifest.into(),
        out: out.into(),
        size: (32, 96),
        crop: Crop { bottom: 0.125, ..Crop::default() },
        intrinsics_scaling: IntrinsicsScaling::Md4all,
        format,
        quality: 95,
        shard: (0, 1),
    }
}

/// Everything a training batch draws on: jitter, noise, flips and translations all on.
fn config(crop: Crop) -> LoaderConfig {
    LoaderConfig {
        height: 32,
        width: 96,
        batch_size: 2,
        depth: true,
        crop,
        jitter: Some(JitterConfig::default()),
        flip_probability: 0.5,
        noise: NoiseConfig { probability: 0.5, kind: NoiseKind::Uniform },
        arithmetic: PixelArithmetic::Pil8,
        mix: Some(Mixer { probability: 0.66 }),
        normalization: Normalization::None,
        ..LoaderConfig::default()
    }
}

fn items(manifest: &Path, crop: Crop) -> Vec<Item> {
    let loader = Loader::new(Manifest::read(manifest).unwrap(), config(crop), 7);
    (0..loader.epoch_len()).map(|e| loader.item(1, e).unwrap()).collect()
}

/// The largest and the mean absolute difference over every image of two items' lists.
fn image_difference(a: &[Item], b: &[Item]) -> (f32, f64) {
    let (mut max, mut sum, mut n) = (0f32, 0f64, 0usize);
    for (x, y) in a.iter().zip(b) {
        let xs = x.color.iter().chain(&x.pose_inputs).chain([&x.depth_input, &x.teacher_input]);
        let ys = y.color.iter().chain(&y.pose_inputs).chain([&y.depth_input, &y.teacher_input]);
        for (p, q) in xs.zip(ys) {
            assert_eq!((p.width, p.height), (q.width, q.height));
            for (u, v) in p.data.iter().zip(&q.data) {
                max = max.max((u - v).abs());
                sum += (u - v).abs() as f64;
                n += 1;
            }
        }
    }
    (max, sum / n as f64)
}

fn assert_same_draws(raw: &[Item], prepared: &[Item]) {
    assert_eq!(raw.len(), prepared.len());
    for (r, p) in raw.iter().zip(prepared) {
        assert_eq!((&r.id, r.translated, r.flipped, r.noised), (&p.id, p.translated, p.flipped, p.noised));
        for (a, b) in r.intrinsics.iter().zip(&p.intrinsics) {
            assert!((a - b).abs() < 1e-9, "{}: intrinsics {:?} vs {:?}", r.id, r.intrinsics, p.intrinsics);
        }
        assert_eq!(r.depth, p.depth, "{}: the ground truth moves exactly", r.id);
    }
    assert!(raw.iter().any(|i| i.translated.is_some()) && raw.iter().any(|i| i.translated.is_none()));
}

#[test]
fn a_png_set_gives_the_raw_batches_exactly_and_jpeg_within_its_tolerance() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = world(&dir.path().join("world"));
    let crop = Crop { bottom: 0.125, ..Crop::default() };
    let raw = items(&manifest, crop);

    let png = dir.path().join("png");
    let report = prepare::prepare(&options(&manifest, &png, ImageFormat::Png)).unwrap();
    let prepared = report.manifest.clone().expect("one shard writes the manifest");
    assert_eq!(prepared, png.join("with-translations.jsonl"));
    assert_eq!((report.written, report.existing, report.missing), (report.files, 0, 0));
    let m = Manifest::read(&prepared).unwrap();
    assert!(
        m.samples.iter().all(|s| (s.width, s.height) == (96, 32) && s.translations.len() == 5),
        "{:?}",
        m.samples[0]
    );
    let from_png = items(&prepared, Crop::default());
    assert_same_draws(&raw, &from_png);
    assert_eq!(image_difference(&raw, &from_png), (0.0, 0.0), "lossless: the same pixels");

    let jpeg = dir.path().join("jpeg");
    let report = prepare::prepare(&options(&manifest, &jpeg, ImageFormat::Jpeg)).unwrap();
    let from_jpeg = items(&report.manifest.unwrap(), Crop::default());
    assert_same_draws(&raw, &from_jpeg);
    let (max, mean) = image_difference(&raw, &from_jpeg);
    eprintln!("JPEG 95 against the raw set: mean |d| {:.4} ({:.2} levels), max {max:.4}", mean, mean * 255.0);
    // Quality 95 (4:2:0) on 96×32 frames of the synthetic world: about 2 levels of 255 on average.
    assert!(mean < 2.5 / 255.0 && max < 0.5, "JPEG 95: mean |d| {mean}, max {max}");
    assert!(mean > 0.0, "JPEG is lossy");

    let check = md4all_dataset::check::check(&png.join("with-translations.jsonl")).unwrap();
    assert!(check.is_ok(), "{:?}", check.problems);
}

#[test]
fn shards_resume_and_skip_what_exists() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = world(&dir.path().join("world"));
    let out = dir.path().join("prepared");
    let first =
        prepare::prepare(&Options { shard: (1, 3), ..options(&manifest, &out, ImageFormat::Png) }).unwrap();
    assert!(first.manifest.is_none() && first.missing == first.files - first.written, "{first:?}");
    // A run killed mid-write leaves a temporary file beside the finished ones.
    let done: Vec<PathBuf> =
        walk(&out).into_iter().filter(|p| p.extension().is_some_and(|e| e == "png")).collect();
    assert_eq!(done.len(), first.written);
    std::fs::write(done[0].with_file_name(".partial.png.tmp-1"), b"half a file").unwrap();
    let stamp = |p: &Path| std::fs::metadata(p).unwrap().modified().unwrap();
    let before: Vec<_> = done.iter().map(|p| stamp(p)).collect();

    let rest = prepare::prepare(&options(&manifest, &out, ImageFormat::Png)).unwrap();
    assert_eq!((rest.written, rest.existing, rest.missing), (first.missing, first.written, 0));
    assert_eq!(done.iter().map(|p| stamp(p)).collect::<Vec<_>>(), before, "finished files are not rewritten");

    let fresh = dir.path().join("fresh");
    let whole = prepare::prepare(&options(&manifest, &fresh, ImageFormat::Png)).unwrap();
    for f in walk(&fresh).iter().filter(|p| p.file_name().unwrap() != "prepare.json") {
        let rel = f.strip_prefix(&fresh).unwrap();
        assert_eq!(std::fs::read(f).unwrap(), std::fs::read(out.join(rel)).unwrap(), "{}", rel.display());
    }
    assert_eq!(whole.files, rest.files);
}

#[test]
fn bad_inputs_and_outputs_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let world_dir = dir.path().join("world");
    let manifest = world(&world_dir);
    let err = |o: &Options| format!("{:#}", prepare::prepare(o).unwrap_err());

    let inside = err(&options(&manifest, &world_dir.join("prepared"), ImageFormat::Png));
    assert!(inside.contains("lies inside the input's folder"), "{inside}");

    let out = dir.path().join("prepared");
    prepare::prepare(&Options { shard: (0, 4), ..options(&manifest, &out, ImageFormat::Png) }).unwrap();
    let other = err(&Options { size: (16, 48), ..options(&manifest, &out, ImageFormat::Png) });
    assert!(other.contains("was prepared with other settings") && other.contains("another --out"), "{other}");

    let m = Manifest::read(&manifest).unwrap();
    let victim = m.resolve(&m.samples[5].image);
    let bytes = std::fs::read(&victim).unwrap();
    std::fs::write(&victim, &bytes[..bytes.len() / 3]).unwrap();
    let corrupt = err(&options(&manifest, &out, ImageFormat::Png));
    assert!(
        corrupt.contains(&victim.display().to_string()) && corrupt.contains(&m.samples[5].id),
        "{corrupt}"
    );
    assert!(out.join("prepare.json").exists() && !out.join("with-translations.jsonl").exists());
}

#[test]
fn check_names_a_prepared_file_of_the_wrong_size() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = world(&dir.path().join("world"));
    let out = dir.path().join("prepared");
    let prepared = prepare::prepare(&options(&manifest, &out, ImageFormat::Png)).unwrap().manifest.unwrap();
    let m = Manifest::read(&prepared).unwrap();
    let night = m.resolve(&m.samples[2].translations[&md4all_dataset::Condition::Night]);
    image::RgbImage::new(144, 48).save(&night).unwrap();
    let report = md4all_dataset::check::check(&prepared).unwrap();
    let what: Vec<&str> = report.problems.iter().map(|p| p.what.as_str()).collect();
    assert_eq!(what.len(), 1, "{what:?}");
    assert!(
        what[0].contains("translations.night") && what[0].contains("144×48") && what[0].contains("96×32"),
        "{what:?}"
    );
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = walkdir::WalkDir::new(dir)
        .into_iter()
        .map(|e| e.unwrap())
        .filter(|e| e.file_type().is_file())
        .map(|e| e.into_path())
        .collect();
    v.sort();
    v
}
