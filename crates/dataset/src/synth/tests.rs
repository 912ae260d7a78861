//! The synthetic world's ground truth checked against analytic values.
use super::lidar::{self, ReturnKind};
use super::render::{self, koschmieder, FrameContext, AIRLIGHT};
use super::*;

/// A small world: 48×128, one sequence per split, few frames.
fn cfg() -> SynthConfig {
    SynthConfig {
        train_sequences: 1,
        train_frames: 4,
        gan_sequences: 1,
        gan_frames: 2,
        val_sequences: 1,
        val_frames: 2,
        oracle: true,
        ..SynthConfig::sized(48, 128)
    }
}

#[test]
fn flat_road_depth_matches_the_analytic_value() {
    let cfg = cfg();
    let seq = Sequence::new("s", 7, 3, &cfg);
    let cam = &seq.cameras[1];
    let g = render::gbuffer(&seq.world, cam);
    // The bottom rows straight ahead are the ego lane: a level camera at height h sees the road
    // at z = h·fy/(v − cy).
    let mut checked = 0;
    for v in [cfg.height - 1, cfg.height - 3, cfg.height - 8] {
        for u in [cam.cx as u32 - 2, cam.cx as u32, cam.cx as u32 + 3] {
            let s = &g[(v * cfg.width + u) as usize];
            assert!(s.mat.is_road(), "pixel ({u}, {v}) should see the road, sees {:?}", s.mat);
            let want = cfg.camera_height * cam.fy / (v as f32 - cam.cy);
            assert!(((s.z - want) / want).abs() < 1e-4, "({u}, {v}): {} vs {want}", s.z);
            checked += 1;
        }
    }
    assert_eq!(checked, 9);
    // Sky has no depth; the top row straight ahead looks above every building far down the road
    // or hits one: either way the depth is 0 (sky) or positive and finite.
    assert!(g.iter().all(|s| s.z == 0.0 || (s.z > 0.0 && s.z.is_finite())));
    assert!(g.iter().any(|s| s.mat == scene::Mat::Sky));
}

#[test]
fn poses_follow_the_commanded_speed_and_frame_rate() {
    let cfg = cfg();
    let seq = Sequence::new("s", 3, 30, &cfg);
    let dt = 1.0 / cfg.frame_rate;
    for i in 0..29 {
        let step = (seq.cameras[i + 1].pos - seq.cameras[i].pos).len();
        let want = seq.speeds[i] * dt;
        assert!(((step - want) / want).abs() < 1e-3, "frame {i}: moved {step} m, commanded {want} m");
        assert!((4.0..=12.0).contains(&seq.speeds[i]));
        // The camera looks along the road.
        let heading = seq.world.road.heading(seq.cameras[i].pos.z);
        assert!((seq.cameras[i].forward.x - heading.sin()).abs() < 1e-5);
    }
    let samples = samples(Split::Train, &seq, false, "png");
    assert_eq!(samples.len(), 28, "train keeps frames with both neighbours");
    let s = &samples[4];
    assert_eq!(s.frame, 5);
    assert!((s.timestamp - 0.5).abs() < 1e-9);
    let t_next = s.translation_next.unwrap();
    assert!((t_next - seq.speeds[5] as f64 * 0.1).abs() < 1e-3 * t_next);
    assert_eq!(s.prev.as_deref(), Some("images/train/s/000004.png"));
}

#[test]
fn lidar_points_project_back_onto_their_pixels_and_agree_with_dense_depth() {
    let cfg = cfg();
    let seq = Sequence::new("s", 11, 3, &cfg);
    let cam = &seq.cameras[1];
    let returns =
        lidar::scan(&seq.world, cam, &seq.look, Condition::DayClear, seq.frame_seed(1), &seq.rain_lidar);
    assert!(returns.len() > 500, "{} returns", returns.len());
    let all: Vec<u32> = (0..seq.world.objects.len() as u32).collect();
    let mut agree = 0;
    for r in &returns {
        assert_eq!(r.kind, ReturnKind::Clean);
        let (u, v) = cam.project(r.camera);
        assert!((u - r.u as f32).abs() <= 0.5 + 1e-3 && (v - r.v as f32).abs() <= 0.5 + 1e-3);
        // Back-projecting the pixel with the return's depth lands within half a pixel of it.
        let x = (r.u as f32 - cam.cx) / cam.fx * r.camera.z;
        let y = (r.v as f32 - cam.cy) / cam.fy * r.camera.z;
        assert!((x - r.camera.x).abs() <= 0.5 / cam.fx * r.camera.z + 1e-4);
        assert!((y - r.camera.y).abs() <= 0.5 / cam.fy * r.camera.z + 1e-4);
        // The camera ray through the return's exact sub-pixel position meets the same surface,
        // unless something the LiDAR (mounted higher) sees past hides it from the camera.
        let seen = render::trace(&seq.world, &cam.ray(u, v), &all, 1e-4).z;
        if seen > 0.0 && ((seen - r.camera.z) / r.camera.z).abs() < 1e-3 {
            agree += 1;
        }
    }
    // The LiDAR sits above the camera: only returns near occlusion edges may disagree.
    assert!(agree as f32 > 0.95 * returns.len() as f32, "{agree} of {} agree", returns.len());
    let map = lidar::depth_map(&returns, cfg.width, cfg.height);
    assert!(map.iter().filter(|d| **d > 0.0).count() > 300);
}

#[test]
fn lidar_corruptions_show_up_where_they_should() {
    let cfg = cfg();
    let seq = Sequence::new("s", 5, 3, &cfg);
    let cam = &seq.cameras[1];
    let fs = seq.frame_seed(1);
    let scan = |c| lidar::scan(&seq.world, cam, &seq.look, c, fs, &seq.rain_lidar);
    let clean = scan(Condition::DayClear);
    for c in [Condition::DayClear, Condition::Night] {
        assert!(scan(c).iter().all(|r| r.kind == ReturnKind::Clean), "{c} must be clean");
    }
    for c in [Condition::DayRain, Condition::NightRain] {
        let rain = scan(c);
        let false_far: Vec<_> = rain.iter().filter(|r| r.kind == ReturnKind::FalseFar).collect();
        assert!(!false_far.is_empty(), "{c}: no false far returns");
        assert!(
            false_far.iter().all(|r| r.surface.is_road()),
            "{c}: false returns only through the wet road"
        );
        assert!(rain.iter().all(|r| r.kind != ReturnKind::SpuriousNear));
        let road = |v: &Vec<lidar::Return>| {
            v.iter().filter(|r| r.surface.is_road() && r.kind == ReturnKind::Clean).count()
        };
        assert!(
            road(&rain) * 10 < road(&clean) * 8,
            "{c}: road drop-outs ({} vs {})",
            road(&rain),
            road(&clean)
        );
        // A false return lies beyond the road surface it came through.
        let g = render::gbuffer(&seq.world, cam);
        let beyond =
            false_far.iter().filter(|r| r.camera.z > g[(r.v * cfg.width + r.u) as usize].z * 1.02).count();
        assert!(beyond * 10 >= false_far.len() * 9, "{beyond} of {}", false_far.len());
        // A wetter road: the same beams, more of them false (0.25 → 0.6 of the road's), the same
        // drop-out share, so about 2.4× the false returns and no more true road returns.
        let wet = lidar::RainLidar { false_far: 0.6, dropout: 0.2 };
        let heavy = lidar::scan(&seq.world, cam, &seq.look, c, fs, &wet);
        let heavy_far = heavy.iter().filter(|r| r.kind == ReturnKind::FalseFar).count();
        assert!(
            heavy_far * 10 >= false_far.len() * 18 && heavy_far * 10 <= false_far.len() * 30,
            "{c}: {heavy_far} false returns at 0.6 vs {} at 0.25",
            false_far.len()
        );
        assert!(road(&heavy) * 10 < road(&rain) * 7, "{c}: {} vs {}", road(&heavy), road(&rain));
    }
    for (c, near_max) in [(Condition::Fog, 8.0), (Condition::Snow, 12.0)] {
        let r = scan(c);
        let near: Vec<_> = r.iter().filter(|r| r.kind == ReturnKind::SpuriousNear).collect();
        assert!(!near.is_empty(), "{c}: no spurious near returns");
        assert!(near.iter().all(|r| r.camera.z < near_max + 0.5));
        assert!(r.iter().all(|r| r.kind != ReturnKind::FalseFar));
        let far = |v: &Vec<lidar::Return>| v.iter().map(|r| r.camera.z).fold(0.0f32, f32::max);
        assert!(far(&r) < far(&clean), "{c}: shorter range");
    }
}

#[test]
fn supersampling_averages_sub_pixels_centred_on_the_pixel() {
    let cam = Sequence::new("s", 3, 2, &cfg()).cameras[1];
    let hi = cam.supersampled(2);
    assert_eq!((hi.width, hi.height), (2 * cam.width, 2 * cam.height));
    // The image-plane coordinates of a pixel's 2×2 sub-samples average to the pixel's own.
    for (u, v) in [(0u32, 0u32), (17, 5), (cam.width - 1, cam.height - 1)] {
        let (mut x, mut y) = (0.0, 0.0);
        for (du, dv) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let (uu, vv) = ((2 * u + du) as f32, (2 * v + dv) as f32);
            x += (uu - hi.cx) / hi.fx / 4.0;
            y += (vv - hi.cy) / hi.fy / 4.0;
        }
        assert!((x - (u as f32 - cam.cx) / cam.fx).abs() < 1e-6);
        assert!((y - (v as f32 - cam.cy) / cam.fy).abs() < 1e-6);
    }
    // The box filter takes each 2×2 block's mean.
    let img: render::Linear = (0..8).map(|i| v3(i as f32, 0.0, 1.0)).collect();
    let small = render::box_downsample(&img, 4, 2, 2);
    assert_eq!(small.len(), 2);
    assert_eq!(
        (small[0].x, small[1].x, small[1].z),
        ((0.0 + 1.0 + 4.0 + 5.0) / 4.0, (2.0 + 3.0 + 6.0 + 7.0) / 4.0, 1.0)
    );
}

#[test]
fn fog_is_koschmieder_on_the_day_frame() {
    // Per pixel, so one sample per pixel (the box filter of supersampling mixes depths at edges).
    let cfg = SynthConfig { supersample: 1, ..cfg() };
    let seq = Sequence::new("s", 9, 3, &cfg);
    let f = render_frame(&seq, 1, &[Condition::DayClear, Condition::Fog], &[]);
    let cam = &seq.cameras[1];
    let (day, fog) = (&f.images[&Condition::DayClear], &f.images[&Condition::Fog]);
    let beta = seq.look.fog_beta;
    assert!((0.03..=0.1).contains(&beta));
    let mut max_err = 0i32;
    for v in 0..cfg.height {
        for u in 0..cfg.width {
            let z = f.dense_depth[(v * cfg.width + u) as usize];
            // Distance along the ray = z·|K⁻¹(u, v, 1)|; sky (z = 0) is at infinity.
            let ray = v3((u as f32 - cam.cx) / cam.fx, (v as f32 - cam.cy) / cam.fy, 1.0);
            let dist = if z > 0.0 { z * ray.len() } else { f32::INFINITY };
            let j = day.get_pixel(u, v).0.map(|x| x as f32 / 255.0);
            let want = koschmieder(v3(j[0], j[1], j[2]), dist, beta, AIRLIGHT);
            let got = fog.get_pixel(u, v).0;
            for (g, w) in got.iter().zip([want.x, want.y, want.z]) {
                max_err = max_err.max((*g as i32 - (w * 255.0).round() as i32).abs());
            }
        }
    }
    assert!(max_err <= 1, "fog differs from Koschmieder by {max_err}/255");
}

fn luminance(img: &image::RgbImage) -> Vec<f32> {
    img.pixels().map(|p| (0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32) / 255.0).collect()
}

#[test]
fn night_is_dark_with_pools_of_light_and_rain_mirrors_the_road() {
    let cfg = SynthConfig { height: 96, width: 320, ..cfg() };
    let seq = Sequence::new("s", 2, 8, &cfg);
    let f = render_frame(&seq, 6, &Condition::ALL, &[]);
    let mean = |l: &Vec<f32>| l.iter().sum::<f32>() / l.len() as f32;
    let day = luminance(&f.images[&Condition::DayClear]);
    let mut night = luminance(&f.images[&Condition::Night]);
    night.sort_by(f32::total_cmp);
    let p50 = night[night.len() / 2];
    let p995 = night[night.len() * 995 / 1000];
    assert!(mean(&night) < 0.35 * mean(&day), "night {} vs day {}", mean(&night), mean(&day));
    assert!(p50 < 0.1, "most of the night frame is dark: median {p50}");
    assert!(p995 > 0.5, "but lamps, windows and headlights make pools of light: 99.5th percentile {p995}");
    // A dimmed day frame would keep the day's ordering of bright and dark; night's light comes
    // from elsewhere, so the two correlate weakly.
    let n = luminance(&f.images[&Condition::Night]);
    let (md, mn) = (mean(&day), mean(&n));
    let cov: f32 = day.iter().zip(&n).map(|(a, b)| (a - md) * (b - mn)).sum();
    let sd = |l: &Vec<f32>, m: f32| l.iter().map(|a| (a - m).powi(2)).sum::<f32>().sqrt();
    let corr = cov / (sd(&day, md) * sd(&n, mn));
    assert!(corr < 0.6, "night correlates {corr} with day");
    // The wet road mirrors: day-rain differs from day-clear most on the road.
    let g = render::gbuffer(&seq.world, &seq.cameras[6]);
    let refl = render::reflections(&seq.world, &seq.cameras[6], &g);
    assert!(
        refl.iter().filter(|r| r.is_some_and(|s| s.mat != scene::Mat::Sky)).count() > 100,
        "the road reflects objects"
    );
    let ctx = FrameContext {
        world: &seq.world,
        cam: &seq.cameras[6],
        look: seq.look,
        frame_seed: 1,
        primary: &g,
        reflected: Some(&refl),
    };
    let snow = render::snow(&ctx);
    // Uncovered asphalt under the snow frame's light stays below 0.5; covered ground is brighter.
    let ground = g.iter().filter(|s| s.normal.y > 0.9).count();
    let snowy_ground = g.iter().zip(&snow).filter(|(s, c)| s.normal.y > 0.9 && c.x > 0.62).count();
    assert!(snowy_ground * 4 > ground, "snow covers up-facing surfaces: {snowy_ground} of {ground}");
    // The cover is patchy: the road shows both snow and bare asphalt.
    let road: Vec<f32> =
        g.iter().zip(&snow).filter(|(s, _)| s.mat == scene::Mat::Road).map(|(_, c)| c.x).collect();
    let covered = road.iter().filter(|&&c| c > 0.62).count();
    let bare = road.iter().filter(|&&c| c < 0.5).count();
    assert!(
        covered * 10 > road.len() && bare * 10 > road.len(),
        "{covered} covered, {bare} bare of {}",
        road.len()
    );
}

#[test]
fn same_seed_gives_identical_bytes_with_one_and_two_threads() {
    let cfg = cfg();
    let dirs: Vec<tempfile::TempDir> = (0..3).map(|_| tempfile::tempdir().unwrap()).collect();
    for (dir, threads, seed) in [(&dirs[0], 1, 4u64), (&dirs[1], 2, 4), (&dirs[2], 2, 5)] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| generate(dir.path(), &cfg, seed, &|| {})).unwrap();
    }
    let files = |root: &Path| -> BTreeMap<String, Vec<u8>> {
        let mut out = BTreeMap::new();
        let mut stack = vec![root.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap().flatten() {
                let p = e.path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    out.insert(
                        p.strip_prefix(root).unwrap().display().to_string(),
                        std::fs::read(&p).unwrap(),
                    );
                }
            }
        }
        out
    };
    let (a, b, c) = (files(dirs[0].path()), files(dirs[1].path()), files(dirs[2].path()));
    // 4 train frames × ((1 + 5 oracle) images + 6 LiDAR + depth), 5 gan sets × 2 × 3,
    // val 2 × (6 + 6 + 1), 9 manifests (train-all.jsonl too), world.toml.
    assert_eq!(a.len(), 4 * 13 + 5 * 2 * 3 + 2 * 13 + 10, "{:?}", a.keys().collect::<Vec<_>>());
    assert!(a == b, "1 and 2 threads differ");
    assert!(a != c, "another seed must give another world");
    // The oracle translations are listed for every train sample and every adverse condition.
    let records: Vec<crate::manifest::Translation> =
        crate::manifest::read_jsonl(&dirs[0].path().join("oracle/translations.jsonl")).unwrap();
    assert_eq!(records.len(), 2 * 5);
    assert!(records.iter().all(|r| dirs[0].path().join("oracle").join(&r.image).exists()));
    // Resuming a finished world renders nothing; another seed in the same folder is refused.
    let reports = generate(dirs[0].path(), &cfg, 4, &|| {}).unwrap();
    assert!(reports.iter().all(|r| r.rendered == 0));
    let e = generate(dirs[0].path(), &cfg, 6, &|| {}).unwrap_err().to_string();
    assert!(e.contains("another config or seed"), "{e}");
    // The written manifests pass `check`.
    for name in ["train.jsonl", "train-all.jsonl", "val.jsonl", "gan-night.jsonl"] {
        let report = crate::check::check(&dirs[0].path().join(name)).unwrap();
        assert!(report.is_ok(), "{name}: {:?}", report.problems);
    }
    // train-all: the 2 day-clear train samples, then their twins in the 5 adverse conditions
    // with that condition's LiDAR: clean at night, corrupted in rain.
    let all = Manifest::read(&dirs[0].path().join("train-all.jsonl")).unwrap();
    let day = Manifest::read(&dirs[0].path().join("train.jsonl")).unwrap();
    assert_eq!(all.samples.len(), 6 * day.samples.len());
    assert_eq!(all.samples[..day.samples.len()], day.samples[..]);
    let lidar = |m: &Manifest, id: &str| {
        let s = m.samples.iter().find(|s| s.id == id).unwrap();
        crate::depth_png::read(&m.resolve(s.depth.as_ref().unwrap())).unwrap().2
    };
    let id = &day.samples[0].id;
    let clean = lidar(&all, id);
    let twin = |c: Condition| id.replacen("train/", &format!("train/{c}/"), 1);
    assert_eq!(lidar(&all, &twin(Condition::Night)), clean, "night LiDAR is as clean as day");
    assert_ne!(lidar(&all, &twin(Condition::DayRain)), clean, "rain LiDAR is corrupted");
    let rain = all.samples.iter().find(|s| s.id == twin(Condition::DayRain)).unwrap();
    assert_eq!(rain.condition, Condition::DayRain);
    assert_eq!(Some(&rain.image), day.samples[0].translations.get(&Condition::DayRain));
    assert!(rain.translations.is_empty());
}

/// The depth files on disk hold metres as PNG stores 16-bit samples (big-endian): the bottom
/// centre pixel of a train frame is the flat road, at z = h·f_y/(v − c_y). (A byte-swapped writer
/// once stored 35 m for an 8 m road pixel here.)
#[test]
fn depth_files_read_back_in_metres() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = cfg();
    generate(dir.path(), &cfg, 4, &|| {}).unwrap();
    let m = Manifest::read(&dir.path().join("train.jsonl")).unwrap();
    let s = &m.samples[0];
    let (w, h, depth) = crate::depth_png::read(&m.resolve(s.dense_depth.as_ref().unwrap())).unwrap();
    let [_, fy, _, cy] = s.intrinsics;
    let v = (h - 1) as f64;
    let road = cfg.camera_height as f64 * fy / (v - cy);
    let got = depth[((h - 1) * w + w / 2) as usize] as f64;
    assert!((got - road).abs() < 0.1 * road, "bottom centre {got} m, flat road {road} m");
}

#[test]
fn the_rain_lidar_corruption_must_be_shares_of_the_road_returns() {
    let out = Path::new("w");
    let with =
        |false_far, dropout| SynthConfig { rain_lidar: lidar::RainLidar { false_far, dropout }, ..cfg() };
    assert!(check_rain_lidar(out, &with(0.25, 0.2)).is_ok());
    assert!(check_rain_lidar(out, &with(0.0, 1.0)).is_ok());
    assert!(check_rain_lidar(out, &with(0.8, 0.3)).is_err(), "together more than 1");
    assert!(check_rain_lidar(out, &with(-0.1, 0.0)).is_err(), "a negative share");
    assert!(check_rain_lidar(out, &with(f32::NAN, 0.0)).is_err(), "not a number");
}

#[test]
fn a_frame_lists_the_files_it_leaves() {
    let world = WorldFile { seed: 2, config: cfg() };
    let train = SplitRender::new(&world, Split::Train);
    let mut expected = vec!["images/train/s000/000003.png".to_string(), "lidar/train/s000/000003.png".into()];
    for c in Condition::ADVERSE {
        expected.push(format!("lidar/train/{c}/s000/000003.png"));
    }
    expected.push("depth/train/s000/000003.png".into());
    for c in Condition::ADVERSE {
        expected.push(format!("oracle/{c}/images/train/s000/000003.png"));
    }
    assert_eq!(train.frame_files(&train.sequences[0], 3, "png"), expected);
    let val = SplitRender::new(&world, Split::Val);
    let mut expected: Vec<String> =
        Condition::ALL.iter().map(|c| format!("images/val/{c}/s000/000001.jpg")).collect();
    expected.extend(Condition::ALL.iter().map(|c| format!("lidar/val/{c}/s000/000001.png")));
    expected.push("depth/val/s000/000001.png".into());
    assert_eq!(val.frame_files(&val.sequences[0], 1, "jpg"), expected);
}
