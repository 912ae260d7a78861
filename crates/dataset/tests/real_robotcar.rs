//! The RobotCar reader on the synthetic world exported as a RobotCar traversal: demosaicing
//! within a stated tolerance, the world's intrinsics and ego translations back, LMS ground
//! truth that agrees with the world's dense depth, the filters, and errors that name the file.
use md4all_dataset::augment::{crop_resize_intrinsics, crop_resize_rgb, Crop, IntrinsicsScaling};
use md4all_dataset::export::robotcar::{export, Export};
use md4all_dataset::manifest::Manifest;
use md4all_dataset::real::robotcar::{
    load_image, read, CameraModel, Options, ScanPoses, Trajectory, CAMERA_MODEL,
};
use md4all_dataset::real::{GroundTruthSize, Rasterizer};
use md4all_dataset::synth::{self, SynthConfig};
use md4all_dataset::{depth_png, Condition};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Bilinear demosaicing of the world's procedural textures (2×2 supersampled, 160×120),
/// against the original RGB: mean absolute error per channel value (0–255) at most this, PSNR
/// at least this. Measured on this fixture: whole frames MAE 4.3–5.3, PSNR 25.6–26.8 dB; the
/// 84 cut frames of the triplets MAE 4.6–5.9, PSNR 24.7–26.4 dB (bilinear demosaicing blurs
/// and fringes the fine procedural textures; linear ramps come back exactly, see the unit test).
const DEMOSAIC_MAE: f64 = 6.5;
const DEMOSAIC_PSNR_DB: f64 = 24.0;

struct Fixture {
    world: PathBuf,
    root: PathBuf,
    export: Export,
}

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("real_robotcar").join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let cfg = SynthConfig {
            hfov_deg: 66.0,
            train_sequences: 1,
            train_frames: 30,
            ..SynthConfig::sized(120, 160)
        };
        let world = tmp("world");
        synth::generate(&world, &cfg, 5, &|| {}).unwrap();
        let root = tmp("robotcar");
        let export = export(&world, &root).unwrap();
        Fixture { world, root, export }
    })
}

/// The reader with the rules of the world it is compared with: each scan at its own
/// interpolated pose, the nearest pixel, the crop's own intrinsics scale, ground truth at the
/// output size.
fn options(root: &Path, out: &Path, size: (u32, u32)) -> Options {
    Options {
        intrinsics_scaling: IntrinsicsScaling::PixelCentre,
        gt_size: GroundTruthSize::Images,
        rasterizer: Rasterizer::Nearest,
        scan_poses: ScanPoses::Interpolated,
        ..Options::new(&root.join("2014-12-09-13-21-02"), out, size)
    }
}

fn errors(a: &image::RgbImage, b: &image::RgbImage) -> (f64, f64) {
    let d: Vec<f64> = a.as_raw().iter().zip(b.as_raw()).map(|(&x, &y)| (x as f64 - y as f64).abs()).collect();
    let mae = d.iter().sum::<f64>() / d.len() as f64;
    let mse = d.iter().map(|v| v * v).sum::<f64>() / d.len() as f64;
    (mae, 10.0 * (255.0f64 * 255.0 / mse).log10())
}

#[test]
fn demosaicing_matches_the_world_within_tolerance() {
    let f = fixture();
    let t = &f.export.traversals[0];
    let model = CameraModel::read(&f.root.join("models"), CAMERA_MODEL).unwrap();
    for i in [0, 13, 29] {
        let ours =
            load_image(&f.root.join(format!("{}/stereo/left/{}.png", t.name, t.timestamps[i])), &model)
                .unwrap();
        let world = image::open(f.world.join(&t.world_images[i])).unwrap().into_rgb8();
        let (mae, psnr) = errors(&ours, &world);
        assert!(
            mae <= DEMOSAIC_MAE && psnr >= DEMOSAIC_PSNR_DB,
            "frame {i}: MAE {mae:.2}, PSNR {psnr:.1} dB"
        );
    }
}

#[test]
fn triplets_round_trip_to_the_world() {
    let f = fixture();
    let t = &f.export.traversals[0];
    assert_eq!(t.condition, Condition::DayClear);
    // At the cut size (160×96): no resampling, so pixels and depths compare one to one.
    let out = tmp("native");
    let (m, r) = read(&options(&f.root, &out, (96, 160))).unwrap();
    assert_eq!((r.candidates, r.samples, r.dropped_static, r.dropped_illumination), (28, 28, 0, 0), "{r:?}");
    let world = Manifest::read(&f.world.join("train.jsonl")).unwrap();
    let mut own_row = (0usize, 0usize);
    let mut rel_errors = Vec::new();
    let mut bracketed = (0usize, 0usize);
    for (s, w) in m.samples.iter().zip(&world.samples) {
        assert_eq!(s.frame, w.frame);
        assert_eq!(s.intrinsics, w.intrinsics, "the top cut keeps fx, fy, cx, cy");
        assert!((s.translation_prev.unwrap() - w.translation_prev.unwrap()).abs() < 1e-5, "{}", s.id);
        assert!((s.translation_next.unwrap() - w.translation_next.unwrap()).abs() < 1e-5, "{}", s.id);
        let i = s.frame as usize;
        for (rel, j) in [(&s.image, i), (s.prev.as_ref().unwrap(), i - 1), (s.next.as_ref().unwrap(), i + 1)]
        {
            let ours = image::open(m.resolve(rel)).unwrap().into_rgb8();
            let original = image::open(f.world.join(&t.world_images[j])).unwrap().into_rgb8();
            let cut = image::imageops::crop_imm(&original, 0, 0, 160, 96).to_image();
            let (mae, psnr) = errors(&ours, &cut);
            assert!(mae <= DEMOSAIC_MAE && psnr >= DEMOSAIC_PSNR_DB, "{rel}: MAE {mae:.2}, PSNR {psnr:.1}");
        }
        let (_, _, gt) = depth_png::read(&m.resolve(s.depth.as_ref().unwrap())).unwrap();
        let (_, _, dense) = depth_png::read(&f.world.join(&t.world_dense_depth[i])).unwrap();
        assert!(gt.iter().filter(|&&d| d > 0.0).count() > 300, "{}: sparse GT", s.id);
        // The keyframe's own scan lands on its own row at the world's depths.
        let row = t.scan_row as usize;
        for u in 0..160 {
            let (g, d) = (gt[row * 160 + u], dense[row * 160 + u]);
            if d >= 1.0 {
                own_row.0 += 1;
                own_row.1 += (g == d) as usize;
            }
        }
        // Points of the other scans land at rounded pixels: their depth lies between the
        // world's depths around that pixel (a continuous surface seen off-centre).
        for y in 1..95usize {
            for x in 1..159usize {
                let g = gt[y * 160 + x];
                if g <= 0.0 {
                    continue;
                }
                let around: Vec<f32> = (0..9).map(|k| dense[(y + k / 3 - 1) * 160 + x + k % 3 - 1]).collect();
                if around.iter().any(|&d| d <= 0.0) {
                    continue;
                }
                let (lo, hi) = around.iter().fold((f32::MAX, 0f32), |(a, b), &d| (a.min(d), b.max(d)));
                bracketed.0 += 1;
                bracketed.1 += (g >= lo * 0.99 && g <= hi * 1.01) as usize;
                rel_errors.push(((g - dense[y * 160 + x]) / dense[y * 160 + x]).abs());
            }
        }
    }
    assert!(own_row.1 as f64 >= 0.98 * own_row.0 as f64, "own-row depths equal: {own_row:?}");
    rel_errors.sort_by(f32::total_cmp);
    let median = rel_errors[rel_errors.len() / 2];
    let p90 = rel_errors[rel_errors.len() * 9 / 10];
    assert!(median < 0.02 && p90 < 0.06, "accumulated GT vs dense depth: median {median}, p90 {p90}");
    assert!(
        bracketed.1 as f64 >= 0.95 * bracketed.0 as f64,
        "GT within its 3×3 dense neighbourhood: {bracketed:?}"
    );
    eprintln!("own row {own_row:?}, bracketed {bracketed:?}, median {median}, p90 {p90}");
    let check = md4all_dataset::check::check(&out.join("2014-12-09-13-21-02.jsonl")).unwrap();
    assert!(check.is_ok(), "{:?}", check.problems);

    // md4all's size ratio: 160×96 → 68×40 scales fy by 40/96 (= 320/768), not 40/120.
    let (m, _) = read(&options(&f.root, &tmp("small"), (40, 68))).unwrap();
    let k = crop_resize_intrinsics(world.samples[0].intrinsics, (0, 0, 160, 96), 68, 40);
    assert_eq!(m.samples[0].intrinsics, k);
    assert!((k[1] / world.samples[0].intrinsics[1] - 320.0 / 768.0).abs() < 1e-12);
    let model = CameraModel::read(&f.root.join("models"), CAMERA_MODEL).unwrap();
    let full =
        load_image(&f.root.join(format!("{}/stereo/left/{}.png", t.name, t.timestamps[1])), &model).unwrap();
    let expect =
        crop_resize_rgb(full, Crop { bottom: 0.2, ..Crop::default() }.rect(160, 120), 68, 40).unwrap();
    assert_eq!(image::open(m.resolve(&m.samples[0].image)).unwrap().into_rgb8(), expect);
}

/// md4all's ground truth on this export, made once with the RobotCar SDK and md4all's own
/// functions (scripts/fixtures/md4all_gt_reference.py; layout in tests/fixtures/md4all_gt.md).
#[test]
fn md4all_rules_reproduce_the_sdk_and_md4alls_code() {
    let f = fixture();
    let reference: serde_json::Value = serde_json::from_str(include_str!("fixtures/md4all_gt.json")).unwrap();
    let reference = &reference["robotcar"];
    let (m, _) = read(&Options::new(&f.root.join("2014-12-09-13-21-02"), &tmp("md4all"), (40, 68))).unwrap();
    // md4all scales K by the output over the uncropped size: fy and cy by 40/120, not 40/96.
    let k = &reference["md4all_K_after_crop"];
    let kf = |r: usize, c: usize| k[r][c].as_f64().unwrap() as f32 as f64;
    let want =
        [kf(0, 0) * 68.0 / 160.0, kf(1, 1) * 40.0 / 120.0, kf(0, 2) * 68.0 / 160.0, kf(1, 2) * 40.0 / 120.0];
    for (a, b) in m.samples[0].intrinsics.iter().zip(want) {
        assert!((a - b).abs() < 1e-4, "intrinsics {:?} vs md4all {want:?}", m.samples[0].intrinsics);
    }
    let crop_rows = reference["crop"]["height"].as_u64().unwrap() as usize;
    let mut compared = 0;
    for t in reference["keyframes_with_depth_gt"].as_array().unwrap() {
        let t = t.as_str().unwrap().to_string();
        let s = m.samples.iter().find(|s| s.id.ends_with(&t)).unwrap_or_else(|| panic!("no keyframe {t}"));
        // md4all evaluates at the camera's size, cut like the images (here the top 96 of 120 rows).
        let (w, h, ours) = depth_png::read(&m.resolve(s.depth.as_ref().unwrap())).unwrap();
        assert_eq!((w as usize, h as usize), (160, crop_rows));
        let full = dense(&reference["keyframes"][&t]["depth_gt"], 160, 120);
        for (i, (a, b)) in ours.iter().zip(&full[..160 * crop_rows]).enumerate() {
            assert!(
                (*a == 0.0) == (*b == 0.0) && (a - b).abs() <= 0.5 / 256.0 + 1e-5,
                "{t}: pixel ({}, {}): ours {a}, md4all {b}",
                i / 160,
                i % 160
            );
        }
        compared += 1;
    }
    assert_eq!(compared, 10);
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

/// The SDK's pose lookup between VO rows snaps to the earlier row (its fraction is an integer
/// division); `at` interpolates.
#[test]
fn sdk_poses_snap_to_the_earlier_vo_row() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("vo.csv");
    std::fs::write(
        &p,
        "source,destination,x,y,z,roll,pitch,yaw\n200,100,1.0,0,0,0,0,0\n300,200,1.0,0,0,0,0,0\n",
    )
    .unwrap();
    let vo = Trajectory::read(&p).unwrap();
    assert!(vo.at_floor(99).is_none());
    assert_eq!(vo.at_floor(100).unwrap().t[0], 0.0);
    assert_eq!(vo.at_floor(199).unwrap().t[0], 0.0);
    assert_eq!(vo.at_floor(250).unwrap().t[0], 1.0);
    assert_eq!(vo.at(250).unwrap().t[0], 1.5);
    assert_eq!(vo.at_floor(900).unwrap().t[0], 2.0, "after the last row: the last pose");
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

#[test]
fn split_files_and_filters_choose_the_triplets() {
    let f = fixture();
    let t = &f.export.traversals[0];
    let root = tmp("filters");
    copy_dir(&f.root, &root);
    let split = root.join("split.txt");
    std::fs::write(
        &split,
        format!(
            "{0}/stereo/left/{1}.png\n2014-12-16-18-44-24 1418755488100000\n{0} {2}\n{3} {4} {5}\n",
            t.name, t.timestamps[5], t.timestamps[9], t.timestamps[14], t.timestamps[15], t.timestamps[16]
        ),
    )
    .unwrap();
    let mut o = options(&root, &root.join("out-split"), (40, 68));
    o.split_file = Some(split.clone());
    let (m, _) = read(&o).unwrap();
    assert_eq!(m.samples.iter().map(|s| s.frame).collect::<Vec<_>>(), [5, 9, 15]);
    // A stride-2 line of md4all's format: its neighbours are not the frames beside the keyframe.
    std::fs::write(&split, format!("{} {} {}\n", t.timestamps[13], t.timestamps[15], t.timestamps[17]))
        .unwrap();
    let e = read(&o).unwrap_err().to_string();
    assert!(e.contains("split.txt") && e.contains("only stride-1"), "{e}");

    // An overexposed frame 12: its triplet (mean ≥ 0.9) and its neighbours' (mean jump) go.
    let white = image::GrayImage::from_pixel(160, 120, image::Luma([255]));
    white.save(root.join(format!("{}/stereo/left/{}.png", t.name, t.timestamps[12]))).unwrap();
    // A stop between frames 20 and 21: VO row 21 says no motion.
    let vo = root.join(format!("{}/vo/vo.csv", t.name));
    let text = std::fs::read_to_string(&vo).unwrap();
    let lines: Vec<String> = text
        .lines()
        .map(|l| {
            if l.starts_with(&t.timestamps[21].to_string()) {
                format!("{},{},0,0,0,0,0,0", t.timestamps[21], t.timestamps[20])
            } else {
                l.to_string()
            }
        })
        .collect();
    std::fs::write(&vo, lines.join("\n")).unwrap();
    let (m, r) = read(&options(&root, &root.join("out-filtered"), (40, 68))).unwrap();
    assert_eq!((r.dropped_illumination, r.dropped_static), (3, 2), "{r:?}");
    let frames: Vec<u32> = m.samples.iter().map(|s| s.frame).collect();
    for gone in [11, 12, 13, 20, 21] {
        assert!(!frames.contains(&gone), "{gone}: {frames:?}");
    }
    assert_eq!(frames.len(), 23);
}

#[test]
fn malformed_inputs_name_the_file() {
    let f = fixture();
    let t = &f.export.traversals[0];
    let damaged = |name: &str, damage: &dyn Fn(&Path)| -> String {
        let root = tmp(&format!("damaged-{name}"));
        copy_dir(&f.root, &root);
        damage(&root);
        format!("{:#}", read(&options(&root, &root.join("out"), (40, 68))).unwrap_err())
    };
    let img = format!("{}/stereo/left/{}.png", t.name, t.timestamps[7]);
    let e = damaged("image", &|r| std::fs::remove_file(r.join(&img)).unwrap());
    assert!(
        e.contains(&img) && e.contains("does not exist") && e.contains(&t.timestamps[7].to_string()),
        "{e}"
    );
    let scan = format!("{}/lms_front/{}.bin", t.name, t.timestamps[3]);
    let e = damaged("scan", &|r| {
        let b = std::fs::read(r.join(&scan)).unwrap();
        std::fs::write(r.join(&scan), &b[..b.len() - 5]).unwrap();
    });
    assert!(e.contains(&scan) && e.contains("truncated"), "{e}");
    let e = damaged("vo", &|r| std::fs::remove_file(r.join(format!("{}/vo/vo.csv", t.name))).unwrap());
    assert!(e.contains("vo.csv") && e.contains("missing"), "{e}");
    let e = damaged("lut", &|r| {
        std::fs::write(r.join(format!("models/{CAMERA_MODEL}_distortion_lut.bin")), [0u8; 32]).unwrap()
    });
    assert!(e.contains("LUT") && e.contains("160×120"), "{e}");
    let e = damaged("bayer", &|r| image::RgbImage::new(160, 120).save(r.join(&img)).unwrap());
    assert!(e.contains(&img) && e.contains("Bayer"), "{e}");
}

#[test]
fn the_export_s_md4all_split_files_give_disjoint_train_and_test_keyframes() {
    let f = fixture();
    let t = &f.export.traversals[0];
    let splits = f.root.join("splits");
    let train_file = splits.join(format!("{}_train_stride_1.txt", t.name));
    let first = std::fs::read_to_string(&train_file).unwrap().lines().next().unwrap().to_string();
    let ts = &t.timestamps;
    assert_eq!(first, format!("{} {} {}", ts[0], ts[1], ts[2]), "md4all's `prev keyframe next`");
    let frames = |file: &str, out: &str| -> Vec<u32> {
        let mut o = options(&f.root, &tmp(out), (40, 68));
        o.split_file = Some(splits.join(format!("{}_{file}.txt", t.name)));
        let (m, r) = read(&o).unwrap();
        assert_eq!(r.candidates, m.samples.len() + r.dropped_static + r.dropped_illumination, "{r:?}");
        m.samples.iter().map(|s| s.frame).collect()
    };
    let (train, test) = (frames("train_stride_1", "split-train"), frames("test", "split-test"));
    // 28 inner frames of 30: 21 train (3/4), 7 test; none in both.
    assert_eq!((train.len(), test.len()), (21, 7), "{train:?} {test:?}");
    assert!(train.iter().all(|f| !test.contains(f)));
    assert_eq!((train[0], test[0], *test.last().unwrap()), (1, 22, 28));
}
