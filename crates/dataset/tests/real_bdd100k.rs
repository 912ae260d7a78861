//! The BDD100K reader on the synthetic world exported in BDD100K's layout: exact domain counts,
//! the images the world rendered, and errors that name the file and the frame.
use md4all_dataset::export::bdd100k::export;
use md4all_dataset::real::bdd100k::{read, Options};
use md4all_dataset::synth::{self, SynthConfig};
use md4all_dataset::Condition;
use std::path::{Path, PathBuf};

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("real_bdd100k").join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn options(root: &Path, split: &str, out: &Path) -> Options {
    Options { root: root.into(), split: split.into(), labels: None, out: out.into(), read_sizes: true }
}

#[test]
fn domains_are_counted_exactly_and_errors_name_the_frame() {
    let cfg = SynthConfig {
        train_sequences: 1,
        train_frames: 8,
        gan_sequences: 1,
        gan_frames: 6,
        val_sequences: 1,
        val_frames: 4,
        jpeg: true,
        supersample: 1,
        ..SynthConfig::sized(24, 64)
    };
    let world = tmp("world");
    synth::generate(&world, &cfg, 3, &|| {}).unwrap();
    let root = tmp("bdd100k");
    let e = export(&world, &root).unwrap();
    assert_eq!(e.images.len(), 8 + 5 * 6 + 6 * 4);

    let out = tmp("out");
    let (m, r) = read(&options(&root, "train", &out)).unwrap();
    // Train: 8 day-clear frames, of which frame 3 is dawn/dusk and frame 5 undefined; 6 GAN
    // frames per adverse condition. Daytime: 6 + rain 6 + fog 6 + snow 6; night: 6 + 6.
    let expect = [("day", 24), ("night", 12), ("rain", 6), ("night-rain", 6), ("snow", 6), ("fog", 6)];
    for (d, n) in expect {
        assert_eq!(r.domains[d], n, "{d}: {r:?}");
        assert_eq!(m[d].samples.len(), n);
    }
    assert_eq!((r.frames, r.unassigned), (38, 2));
    // The same counts straight from the label file.
    let labels: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(root.join("labels/bdd100k_labels_images_train.json")).unwrap())
            .unwrap();
    let count = |t: &str| labels.iter().filter(|f| f["attributes"]["timeofday"] == t).count();
    assert_eq!((count("daytime"), count("night")), (24, 12));
    assert!(m["day"].samples.iter().all(|s| s.condition == Condition::DayClear));
    assert!(m["night-rain"].samples.iter().all(|s| s.condition == Condition::NightRain));
    // Every image is the world's, byte for byte.
    for (name, manifest) in &m {
        for s in &manifest.samples {
            let file = s.image.rsplit('/').next().unwrap();
            let im = e.images.iter().find(|i| i.name == file).unwrap();
            assert_eq!(
                std::fs::read(manifest.resolve(&s.image)).unwrap(),
                std::fs::read(world.join(&im.world_image)).unwrap()
            );
            assert_eq!((s.width, s.height), (64, 24), "{name}");
        }
        let check = md4all_dataset::check::check(&out.join(format!("{name}.jsonl"))).unwrap();
        assert!(check.is_ok(), "{name}: {:?}", check.problems);
    }
    let (v, r) = read(&options(&root, "val", &tmp("val"))).unwrap();
    // Val: 4 frames in each of the six conditions.
    assert_eq!((r.domains["day"], r.domains["night"], r.domains["fog"]), (16, 8, 4));
    assert_eq!(v["rain"].samples.len(), 4);

    // Malformed: an image missing on disk, labels that do not parse, no labels at all.
    let gone = m["night"].samples[2].image.rsplit('/').next().unwrap().to_string();
    std::fs::remove_file(root.join("images/100k/train").join(&gone)).unwrap();
    let err = format!("{:#}", read(&options(&root, "train", &tmp("bad"))).unwrap_err());
    assert!(
        err.contains(&gone)
            && err.contains("does not exist")
            && err.contains("bdd100k_labels_images_train.json"),
        "{err}"
    );
    std::fs::write(root.join("labels/bdd100k_labels_images_val.json"), b"[{\"name\": 3}]").unwrap();
    let err = format!("{:#}", read(&options(&root, "val", &tmp("bad"))).unwrap_err());
    assert!(err.contains("bdd100k_labels_images_val.json") && err.contains("do not parse"), "{err}");
    std::fs::remove_file(root.join("labels/bdd100k_labels_images_val.json")).unwrap();
    let err = format!("{:#}", read(&options(&root, "val", &tmp("bad"))).unwrap_err());
    assert!(err.contains("det_20/det_val.json") && err.contains("--labels"), "{err}");
}
