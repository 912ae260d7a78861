//! `flow::true_flow` on a hand-made manifest whose flow is known: a fronto-parallel plane 10 m
//! away seen with fx = fy = 40 px, the previous camera 0.5 m to the right and the next 0.5 m
//! below, so every pixel moves fx·0.5/10 = 2 px into either neighbour.
use md4all_dataset::manifest::{Manifest, Sample};
use md4all_depth::flow::true_flow;

fn sample(id: &str, x: f64, y: f64, depth: bool) -> Sample {
    // Camera-to-world pose: the identity rotation, the camera at (x, y, 0).
    let pose = [1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, y, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    let mut v = serde_json::json!({
        "id": id, "sequence": "s", "frame": 0, "timestamp": 0.0, "condition": "day-clear",
        "image": format!("{id}.png"), "width": 12, "height": 4, "intrinsics": [40.0, 40.0, 5.5, 1.5],
        "pose": pose,
    });
    if depth {
        v["prev"] = "a.png".into();
        v["next"] = "c.png".into();
        v["dense_depth"] = "depth.png".into();
    }
    serde_json::from_value(v).unwrap()
}

#[test]
fn a_plane_seen_from_shifted_cameras_moves_by_its_disparity() {
    let dir = tempfile::tempdir().unwrap();
    let mut depth = vec![10.0f32; 48];
    depth[0] = 0.0; // no depth here: left out
    md4all_dataset::depth_png::write(&dir.path().join("depth.png"), 12, 4, &depth).unwrap();
    let manifest = Manifest {
        root: dir.path().to_path_buf(),
        samples: vec![
            sample("a", 0.5, 0.0, false),
            sample("k", 0.0, 0.0, true),
            sample("c", 0.0, 0.5, false),
        ],
    };
    let path = dir.path().join("m.jsonl");
    let r = true_flow(&path, &manifest, None, 10).unwrap();
    assert_eq!((r.samples, r.pairs, r.pixels, r.at_width), (1, 2, 2 * 47, 12));
    for (what, v) in [("median", r.median_px), ("p10", r.p10_px), ("p90", r.p90_px)] {
        assert!((v - 2.0).abs() < 1e-3, "{what} {v}");
    }
    assert_eq!(r.below_1px, 0.0);
    assert!((r.mean_translation_m - 0.5).abs() < 1e-9);
    assert!(r.mean_rotation_deg.abs() < 1e-6, "{}", r.mean_rotation_deg);
    // At twice the width every flow doubles.
    let r = true_flow(&path, &manifest, Some(24), 10).unwrap();
    assert!((r.median_px - 4.0).abs() < 1e-3 && r.at_width == 24, "{r:?}");
    // Without poses there is nothing to measure, and the error says so.
    let no_pose = Manifest {
        samples: manifest.samples.iter().cloned().map(|s| Sample { pose: None, ..s }).collect(),
        ..manifest
    };
    let e = true_flow(&path, &no_pose, None, 10).unwrap_err().to_string();
    assert!(e.contains("m.jsonl") && e.contains("no sample has both a pose and depth"), "{e}");
}

#[test]
fn rotation_degrees_of_known_rotations() {
    use md4all_depth::geometry::rotation_degrees;
    use tch::Tensor;
    let about_y = |deg: f64| {
        let (c, s) = (deg.to_radians().cos(), deg.to_radians().sin());
        Tensor::from_slice(&[c, 0.0, s, 1.0, 0.0, 1.0, 0.0, 2.0, -s, 0.0, c, 3.0, 0.0, 0.0, 0.0, 1.0])
            .view([4, 4])
    };
    let m = Tensor::stack(&[about_y(0.0), about_y(3.0), about_y(-30.0)], 0);
    let got = Vec::<f64>::try_from(rotation_degrees(&m)).unwrap();
    for (g, e) in got.iter().zip([0.0, 3.0, 30.0]) {
        assert!((g - e).abs() < 1e-4, "{got:?}");
    }
}

#[test]
fn forward_cosine_of_known_translations() {
    use md4all_depth::geometry::forward_cosine;
    use tch::Tensor;
    // Into the previous frame a forward-driving camera moves +z, into the next −z.
    let t =
        Tensor::from_slice(&[0.0f32, 0.0, 0.5, 3.0, 0.0, 0.0, 0.0, 0.0, -2.0, 1.0, 0.0, 1.0]).view([4, 3]);
    let prev = Vec::<f32>::try_from(forward_cosine(&t, true)).unwrap();
    let next = Vec::<f32>::try_from(forward_cosine(&t, false)).unwrap();
    let h = std::f32::consts::FRAC_1_SQRT_2;
    for (g, e) in prev.iter().zip([1.0, 0.0, -1.0, h]).chain(next.iter().zip([-1.0, 0.0, 1.0, -h])) {
        assert!((g - e).abs() < 1e-6, "{prev:?} {next:?}");
    }
}
