//! The nuScenes reader on the synthetic world exported in nuScenes' format: the round trip gives
//! back the world's intrinsics, neighbours, ego translations and LiDAR depth, and malformed
//! inputs give errors that name the file and the record.
use md4all_dataset::augment::{scale_intrinsics, IntrinsicsScaling};
use md4all_dataset::export::nuscenes::{export, Export, ExportedScene};
use md4all_dataset::manifest::{Manifest, Sample};
use md4all_dataset::real::nuscenes::{read, Calibration, Options, Report, StaticSpeed};
use md4all_dataset::real::{GroundTruthSize, Rasterizer};
use md4all_dataset::synth::{self, SynthConfig};
use md4all_dataset::{depth_png, Condition};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

struct Fixture {
    world: PathBuf,
    nuscenes: PathBuf,
    export: Export,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("real_nuscenes");
        let _ = std::fs::remove_dir_all(&dir);
        let cfg = SynthConfig {
            train_sequences: 2,
            train_frames: 12,
            gan_sequences: 1,
            gan_frames: 11,
            val_sequences: 1,
            val_frames: 11,
            jpeg: true,
            supersample: 1,
            ..SynthConfig::sized(40, 120)
        };
        let world = dir.join("world");
        synth::generate(&world, &cfg, 7, &|| {}).unwrap();
        let nuscenes = dir.join("nuscenes");
        let export = export(&world, &nuscenes, "v1.0-trainval").unwrap();
        Fixture { world, nuscenes, export }
    })
}

/// The reader with the world's own rules for what it is compared with: ground truth rasterized
/// by the nearest pixel (as the world's LiDAR maps are) and the camera's speed in the filter.
fn options(root: &Path, split: &str, out: &Path) -> Options {
    Options {
        rasterizer: Rasterizer::Nearest,
        static_speed: StaticSpeed::Camera,
        ..Options::new(root, "v1.0-trainval", split, out)
    }
}

fn out_dir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("real_nuscenes_out").join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn scene<'a>(f: &'a Fixture, name: &str) -> &'a ExportedScene {
    f.export.scenes.iter().find(|s| s.name == name).unwrap()
}

/// The world's manifest line of an exported scene's frame.
fn world_sample(f: &Fixture, sc: &ExportedScene, frame: u32) -> Sample {
    let m = Manifest::read(&f.world.join(format!("{}.jsonl", sc.world_split))).unwrap();
    m.samples
        .into_iter()
        .find(|s| {
            s.sequence == format!("{}/{}", sc.world_split, sc.sequence)
                && s.frame == frame
                && s.condition == sc.condition
        })
        .unwrap_or_else(|| panic!("no world sample for {} frame {frame}", sc.name))
}

fn bytes(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Every sample against the world it came from.
fn assert_round_trip(f: &Fixture, m: &Manifest) {
    for s in &m.samples {
        let sc = scene(f, &s.sequence);
        assert_eq!(s.condition, sc.condition, "{}", s.id);
        let w = world_sample(f, sc, s.frame);
        assert_eq!(s.intrinsics, w.intrinsics, "{}", s.id);
        assert_eq!((s.width, s.height), (w.width, w.height));
        for (ours, theirs) in
            [(s.translation_prev, w.translation_prev), (s.translation_next, w.translation_next)]
        {
            match (ours, theirs) {
                (Some(a), Some(b)) => {
                    assert!((a - b).abs() < 1e-5, "{}: translation {a} vs the world's {b}", s.id)
                }
                (a, b) => assert_eq!(a.is_some(), b.is_some(), "{}", s.id),
            }
        }
        // Neighbours: the exported files are the world's frames f − 1, f, f + 1, byte for byte.
        let i = s.frame as usize;
        assert_eq!(bytes(&m.resolve(&s.image)), bytes(&f.world.join(&sc.frames[i].world_image)));
        match &s.prev {
            Some(p) => assert_eq!(bytes(&m.resolve(p)), bytes(&f.world.join(&sc.frames[i - 1].world_image))),
            None => assert_eq!(i, 0),
        }
        match &s.next {
            Some(n) => assert_eq!(bytes(&m.resolve(n)), bytes(&f.world.join(&sc.frames[i + 1].world_image))),
            None => assert_eq!(i + 1, sc.frames.len()),
        }
        // LiDAR: equal to the world's map at every pixel it holds at ≥ 1 m, empty elsewhere.
        let (_, _, ours) = depth_png::read(&m.resolve(s.depth.as_ref().unwrap())).unwrap();
        let (_, _, theirs) = depth_png::read(&f.world.join(w.depth.as_ref().unwrap())).unwrap();
        let valid = theirs.iter().filter(|&&d| d >= 1.0).count();
        assert!(valid > 50, "{}: only {valid} LiDAR pixels", s.id);
        for (k, (a, b)) in ours.iter().zip(&theirs).enumerate() {
            let expect = if *b >= 1.0 { *b } else { 0.0 };
            assert_eq!(*a, expect, "{}: pixel {k}: {a} vs the world's {b}", s.id);
        }
        let speed = s.speed.unwrap();
        assert!((speed - w.speed.unwrap()).abs() < 0.05 * speed, "{}: speed {speed} vs {:?}", s.id, w.speed);
    }
}

#[test]
fn train_and_val_round_trip_to_the_world() {
    let f = fixture();
    let out = out_dir("round-trip");
    let (train, r): (Manifest, Report) = read(&options(&f.nuscenes, "train", &out)).unwrap();
    // Two day-clear train scenes of 12 frames: key frames 0, 5, 10; frame 0 has no prev.
    assert_eq!(r.scenes, 5, "2 day-clear + 3 GAN train scenes");
    assert_eq!(train.samples.len(), 4, "{r:?}");
    assert_eq!((r.dropped_no_neighbour, r.dropped_static), (2, 0));
    assert!(train.samples.iter().all(|s| s.condition == Condition::DayClear && s.prev.is_some()));
    assert_eq!(train.samples.iter().map(|s| s.frame).collect::<Vec<_>>(), [5, 10, 5, 10]);
    assert_round_trip(f, &train);
    let written = Manifest::read(&out.join("train.jsonl")).unwrap();
    let ids = |m: &Manifest| m.samples.iter().map(|s| (s.id.clone(), s.image.clone())).collect::<Vec<_>>();
    assert_eq!(ids(&written), ids(&train));
    let check = md4all_dataset::check::check(&out.join("train.jsonl")).unwrap();
    assert!(check.is_ok(), "{:?}", check.problems);

    let (val, r) = read(&options(&f.nuscenes, "val", &out)).unwrap();
    assert_eq!(r.scenes, 4);
    assert_eq!(val.samples.len(), 12, "key frames 0, 5, 10 of one sequence in 4 conditions");
    for c in [Condition::DayClear, Condition::Night, Condition::DayRain, Condition::NightRain] {
        assert_eq!(r.per_condition[&c], 3, "{c}");
    }
    assert_round_trip(f, &val);

    // The night train scenes (ForkGAN's nuScenes night domain).
    let mut o = options(&f.nuscenes, "train", &out_dir("night"));
    o.conditions = Some(vec![Condition::Night]);
    let (night, _) = read(&o).unwrap();
    // One 11-frame GAN sequence: key frame 0 has no prev, key frame 10 no next.
    assert_eq!(night.samples.len(), 1);
    assert!(night.samples.iter().all(|s| s.condition == Condition::Night));
    assert_round_trip(f, &night);
}

#[test]
fn resizing_scales_images_and_intrinsics_and_keeps_native_ground_truth() {
    let f = fixture();
    let (full, _) = read(&options(&f.nuscenes, "val", &out_dir("full"))).unwrap();
    for (scaling, gt_size) in [
        (IntrinsicsScaling::Md4all, GroundTruthSize::Native),
        (IntrinsicsScaling::PixelCentre, GroundTruthSize::Images),
    ] {
        let out = out_dir(&format!("resized-{scaling:?}"));
        let mut o = options(&f.nuscenes, "val", &out);
        (o.size, o.intrinsics_scaling, o.gt_size) = (Some((20, 60)), scaling, gt_size);
        let (m, _) = read(&o).unwrap();
        for (s, g) in m.samples.iter().zip(&full.samples) {
            assert_eq!((s.width, s.height), (60, 20));
            assert_eq!(image::image_dimensions(m.resolve(&s.image)).unwrap(), (60, 20));
            let k = scale_intrinsics(g.intrinsics, (0, 0, 120, 40), (120, 40), 60, 20, scaling);
            assert_eq!(s.intrinsics, k);
            let (w, h, d) = depth_png::read(&m.resolve(s.depth.as_ref().unwrap())).unwrap();
            match gt_size {
                // md4all evaluates nuScenes at the native size, whatever the network's.
                GroundTruthSize::Native => {
                    assert_eq!((w, h), (120, 40));
                    let (_, _, native) = depth_png::read(&full.resolve(g.depth.as_ref().unwrap())).unwrap();
                    assert_eq!(d, native, "{}", s.id);
                }
                GroundTruthSize::Images => assert_eq!((w, h), (60, 20)),
            }
            assert!(d.iter().filter(|&&v| v > 0.0).count() > 20);
        }
        let check = md4all_dataset::check::check(&out.join("val.jsonl")).unwrap();
        assert!(check.is_ok(), "{:?}", check.problems);
    }
    // md4all's scaling is K times the size ratio; the pixel-centre rule shifts c by ½ − ½·s.
    let k = [94.9, 94.9, 60.0, 20.0];
    let md = scale_intrinsics(k, (0, 0, 120, 40), (120, 40), 60, 20, IntrinsicsScaling::Md4all);
    assert_eq!(md, [47.45, 47.45, 30.0, 10.0]);
    let pc = scale_intrinsics(k, (0, 0, 120, 40), (120, 40), 60, 20, IntrinsicsScaling::PixelCentre);
    assert_eq!(pc, [47.45, 47.45, 29.75, 9.75]);
}

/// md4all's ground truth, static filter and velocity targets on this export, made once with the
/// official nuScenes devkit and md4all's own functions (scripts/fixtures/md4all_gt_reference.py;
/// the layout is in tests/fixtures/md4all_gt.md).
fn md4all_reference() -> &'static serde_json::Value {
    static R: OnceLock<serde_json::Value> = OnceLock::new();
    R.get_or_init(|| serde_json::from_str(include_str!("fixtures/md4all_gt.json")).unwrap())
}

/// A sparse fixture map `[[row, col, depth], …]` as a dense `width`×`height` one.
fn dense(sparse: &serde_json::Value, width: usize, height: usize) -> Vec<f32> {
    let mut d = vec![0.0f32; width * height];
    for p in sparse.as_array().unwrap() {
        let (r, c) = (p[0].as_u64().unwrap() as usize, p[1].as_u64().unwrap() as usize);
        d[r * width + c] = p[2].as_f64().unwrap() as f32;
    }
    d
}

#[test]
fn md4all_rules_reproduce_the_devkit_and_md4alls_code() {
    let f = fixture();
    let reference = &md4all_reference()["nuscenes"];
    let mut compared = 0;
    for split in ["train", "val"] {
        let mut o = Options::new(&f.nuscenes, "v1.0-trainval", split, &out_dir(&format!("md4all-{split}")));
        (o.conditions, o.static_filter) = (Some(Condition::ALL.to_vec()), false);
        let (m, _) = read(&o).unwrap();
        for s in &m.samples {
            let token = s.id.rsplit('/').next().unwrap();
            let r = &reference["samples"][token];
            assert!(r.is_object(), "{}: not in the fixture", s.id);
            // Ground truth: the devkit's projection, truncated pixels, the last point of a pixel.
            let (w, h, ours) = depth_png::read(&m.resolve(s.depth.as_ref().unwrap())).unwrap();
            assert_eq!([h, w], [40, 120]);
            let theirs = dense(&r["depth_gt"], 120, 40);
            for (k, (a, b)) in ours.iter().zip(&theirs).enumerate() {
                // The PNG holds depth·256 rounded; the devkit's f32 point chain moves a depth
                // by at most 1.5e-5 m against ours in f64.
                assert!(
                    (*a == 0.0) == (*b == 0.0) && (a - b).abs() <= 0.5 / 256.0 + 2e-5,
                    "{}: pixel ({}, {}): ours {a}, md4all {b}",
                    s.id,
                    k / 120,
                    k % 120
                );
            }
            // The static filter's speed (the ego origin's) and the velocity targets (the camera's).
            let v = &r["velocity"]["vel_mean"];
            match s.speed {
                Some(speed) if v.is_f64() => {
                    let want = v.as_f64().unwrap();
                    assert!((speed - want).abs() <= 1e-6 * want, "{}: speed {speed} vs md4all {want}", s.id)
                }
                _ => assert!(s.prev.is_none() || s.next.is_none(), "{}: md4all has no speed", s.id),
            }
            for (ours, key) in [(s.translation_prev, "-1"), (s.translation_next, "1")] {
                let want = r["pose_gt"][key]["translation_norm"].as_f64();
                assert_eq!(ours.is_some(), want.is_some(), "{} {key}", s.id);
                if let (Some(a), Some(b)) = (ours, want) {
                    assert!((a - b).abs() <= 1e-6 * b, "{} {key}: translation {a} vs md4all {b}", s.id);
                }
            }
            compared += 1;
        }
    }
    assert_eq!(compared, 19, "the 12 val key frames and the 7 train key frames with both neighbours");
}

#[test]
fn md4alls_calibration_is_the_first_cam_front_record() {
    let f = fixture();
    let root = out_dir("calibration");
    copy_dir(&f.nuscenes, &root);
    // Give the first CAM_FRONT record another focal length: md4all's rule puts it on every sample.
    let sensors: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(root.join("v1.0-trainval/sensor.json")).unwrap()).unwrap();
    let cam = sensors.iter().find(|s| s["channel"] == "CAM_FRONT").unwrap()["token"].clone();
    edit_json(&root.join("v1.0-trainval/calibrated_sensor.json"), |v| {
        let first = v.iter_mut().find(|c| c["sensor_token"] == cam).unwrap();
        first["camera_intrinsic"][0][0] = 50.0.into();
    });
    let mut o = Options::new(&root, "v1.0-trainval", "val", &root.join("own"));
    let (own, _) = read(&o).unwrap();
    (o.calibration, o.out) = (Calibration::First, root.join("first"));
    let (first, _) = read(&o).unwrap();
    assert!(first.samples.iter().all(|s| s.intrinsics[0] == 50.0));
    assert!(own.samples.iter().filter(|s| s.intrinsics[0] != 50.0).count() >= 9, "own records differ");
    for (a, b) in own.samples.iter().zip(&first.samples) {
        assert_eq!(a.intrinsics[1..], b.intrinsics[1..]);
        // The ground truth is projected with each image's own calibration either way.
        assert_eq!(
            bytes(&own.resolve(a.depth.as_ref().unwrap())),
            bytes(&first.resolve(b.depth.as_ref().unwrap()))
        );
    }
}

fn copy_dir(src: &Path, dst: &Path) {
    for e in walkdir::WalkDir::new(src) {
        let e = e.unwrap();
        let to = dst.join(e.path().strip_prefix(src).unwrap());
        if e.file_type().is_dir() {
            std::fs::create_dir_all(&to).unwrap();
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
}

/// A copy of the fixture with `damage` applied, read as `split`: the error message.
fn damaged(name: &str, split: &str, damage: impl FnOnce(&Path)) -> String {
    let f = fixture();
    let root = out_dir(&format!("damaged-{name}"));
    copy_dir(&f.nuscenes, &root);
    damage(&root);
    let e = read(&options(&root, split, &root.join("out"))).unwrap_err();
    format!("{e:#}")
}

fn edit_json(path: &Path, edit: impl FnOnce(&mut Vec<serde_json::Value>)) {
    let mut v: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(path, serde_json::to_vec(&v).unwrap()).unwrap();
}

#[test]
fn malformed_inputs_name_the_file_and_the_record() {
    let f = fixture();
    let e =
        damaged("table", "train", |r| std::fs::remove_file(r.join("v1.0-trainval/ego_pose.json")).unwrap());
    assert!(e.contains("ego_pose.json") && e.contains("missing"), "{e}");

    // A dangling ego_pose token in a day-clear train key frame's sample_data.
    let day =
        f.export.scenes.iter().find(|s| s.split == "train" && s.condition == Condition::DayClear).unwrap();
    let file = day.frames[5].camera.clone();
    let mut victim = String::new();
    let e = damaged("token", "train", |r| {
        edit_json(&r.join("v1.0-trainval/sample_data.json"), |v| {
            let sd = v.iter_mut().find(|sd| sd["filename"] == file.as_str()).unwrap();
            victim = sd["token"].as_str().unwrap().to_string();
            sd["ego_pose_token"] = "0123456789abcdef0123456789abcdef".into();
        })
    });
    assert!(
        e.contains("0123456789abcdef0123456789abcdef")
            && e.contains("ego_pose.json")
            && e.contains(&victim)
            && e.contains("sample_data.json"),
        "{e}"
    );

    let lidar = day.frames[5].lidar.clone();
    let e = damaged("pcd", "train", |r| {
        let p = r.join(&lidar);
        let b = std::fs::read(&p).unwrap();
        std::fs::write(&p, &b[..b.len() - 7]).unwrap();
    });
    assert!(e.contains(&lidar) && e.contains("truncated") && e.contains("sample_data"), "{e}");

    let camera = day.frames[10].camera.clone();
    let e = damaged("image", "train", |r| std::fs::remove_file(r.join(&camera)).unwrap());
    assert!(e.contains(&camera) && e.contains("does not exist") && e.contains("sample_data"), "{e}");

    let sweep = day.frames[4].camera.clone();
    let e = damaged("neighbour", "train", |r| std::fs::remove_file(r.join(&sweep)).unwrap());
    assert!(e.contains(&sweep) && e.contains("does not exist"), "{e}");

    let e = damaged("scene-split", "val", |r| {
        edit_json(&r.join("v1.0-trainval/scene.json"), |v| {
            for s in v.iter_mut() {
                s["name"] = "scene-9999".into();
            }
        })
    });
    assert!(e.contains("scene.json") && e.contains("no scene of the official"), "{e}");
}

#[test]
fn static_scenes_leave_the_train_split() {
    let f = fixture();
    let root = out_dir("static");
    copy_dir(&f.nuscenes, &root);
    // Park the first train scene: every ego pose of its sample_data at its first one.
    let day = f.export.scenes.iter().find(|s| s.split == "train").unwrap();
    let prefix = day.frames[0].camera.split("__").next().unwrap().rsplit('/').next().unwrap().to_string();
    let sd: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(root.join("v1.0-trainval/sample_data.json")).unwrap()).unwrap();
    let tokens: std::collections::HashSet<String> = sd
        .iter()
        .filter(|s| s["filename"].as_str().unwrap().contains(&prefix))
        .map(|s| s["ego_pose_token"].as_str().unwrap().to_string())
        .collect();
    edit_json(&root.join("v1.0-trainval/ego_pose.json"), |v| {
        let first = v.iter().find(|p| tokens.contains(p["token"].as_str().unwrap())).unwrap().clone();
        for p in v.iter_mut().filter(|p| tokens.contains(p["token"].as_str().unwrap())) {
            p["translation"] = first["translation"].clone();
        }
    });
    let (m, r) = read(&options(&root, "train", &root.join("out"))).unwrap();
    assert_eq!(r.dropped_static, 2, "{r:?}");
    assert_eq!(m.samples.len(), 2);
    assert!(m.samples.iter().all(|s| s.sequence != day.name));
    let mut o = options(&root, "train", &root.join("out-all"));
    o.static_filter = false;
    assert_eq!(read(&o).unwrap().0.samples.len(), 4);
}

/// What the official devkit's `NuScenes()` (nuscenes-devkit 1.2.0, `nuscenes/nuscenes.py` and
/// `nuscenes/utils/map_mask.py`) needs to load the export beyond the reader's tables: its 13
/// tables, a map record whose `log_tokens` cover every log, and for each map record an existing
/// mask PNG, which `MapMask` opens with Pillow and compares against 0 and 255 (8-bit grey).
/// `scripts/check_nuscenes_devkit.py` loads the export in the devkit itself.
#[test]
fn every_map_record_has_a_mask_the_devkit_can_read() {
    let f = fixture();
    let tables = f.nuscenes.join("v1.0-trainval");
    let table = |name: &str| -> Vec<serde_json::Value> {
        serde_json::from_slice(&std::fs::read(tables.join(format!("{name}.json"))).unwrap()).unwrap()
    };
    for name in [
        "category",
        "attribute",
        "visibility",
        "instance",
        "sensor",
        "calibrated_sensor",
        "ego_pose",
        "log",
        "scene",
        "sample",
        "sample_data",
        "sample_annotation",
        "map",
    ] {
        table(name);
    }
    let maps = table("map");
    assert!(!maps.is_empty());
    let mut covered = std::collections::HashSet::new();
    for m in &maps {
        for t in m["log_tokens"].as_array().expect("map records have log_tokens") {
            assert!(covered.insert(t.as_str().unwrap().to_string()), "log {t} is in two maps");
        }
        let path = f.nuscenes.join(m["filename"].as_str().unwrap());
        let mask = image::open(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert_eq!(mask.color(), image::ColorType::L8, "{}", path.display());
        assert!(mask.width() > 0 && mask.height() > 0);
    }
    for log in table("log") {
        assert!(covered.contains(log["token"].as_str().unwrap()), "log {} has no map", log["token"]);
    }
}
