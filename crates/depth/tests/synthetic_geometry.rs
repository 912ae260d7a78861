//! Our loader, intrinsics, flip and warp agree with the synthetic world's exact geometry: a
//! neighbour warped into the key view with the true depth and the true relative pose matches the
//! key frame better than the unwarped neighbour does, for flipped and unflipped samples alike.
use md4all_dataset::loader::{Loader, LoaderConfig};
use md4all_dataset::manifest::Manifest;
use md4all_dataset::synth::{self, SynthConfig};
use md4all_depth::geometry::{intrinsics_matrix, warp, Padding};
use md4all_depth::losses::{min_reprojection, photometric};
use tch::{Kind, Tensor};

fn pose(p: &[f64; 16]) -> Tensor {
    let v: Vec<f32> = p.iter().map(|&x| x as f32).collect();
    Tensor::from_slice(&v).view([4, 4])
}

#[test]
fn true_depth_and_pose_reconstruct_the_key_frame() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SynthConfig { train_sequences: 1, train_frames: 6, ..SynthConfig::sized(64, 128) };
    synth::generate(dir.path(), &cfg, 9, &|| {}).unwrap();
    let manifest = Manifest::read(&dir.path().join("train.jsonl")).unwrap();
    let by_image: std::collections::BTreeMap<_, _> =
        manifest.samples.iter().map(|s| (s.image.clone(), s.clone())).collect();
    for flip in [0.0, 1.0] {
        let lc = LoaderConfig {
            height: 64,
            width: 128,
            batch_size: 1,
            jitter: None,
            noise: md4all_dataset::augment::NoiseConfig { probability: 0.0, ..Default::default() },
            flip_probability: flip,
            shuffle: false,
            ..LoaderConfig::default()
        };
        let loader = Loader::new(manifest.clone(), lc, 0);
        let item = loader.item(0, 1).unwrap();
        assert_eq!(item.flipped, flip == 1.0);
        let s = &manifest.samples[item.index];
        let (_, _, dense) =
            md4all_dataset::depth_png::read(&manifest.resolve(s.dense_depth.as_ref().unwrap())).unwrap();
        let mut depth = Tensor::from_slice(&dense).view([1, 1, 64, 128]);
        // Sky (0) far away, so it samples the sky of the neighbour.
        depth = depth.where_self(&depth.gt(0.0), &Tensor::from(1000f32));
        let k = intrinsics_matrix(&Tensor::from_slice(&item.intrinsics.map(|v| v as f32)).view([1, 4]));
        let mirror = Tensor::from_slice(&[-1f32, 1.0, 1.0, 1.0]).diag(0);
        if item.flipped {
            depth = depth.flip([3]);
        }
        let key = Tensor::from_slice(&item.color[0].data).view([1, 3, 64, 128]);
        for (f, rel) in [(1usize, s.prev.as_ref().unwrap()), (2, s.next.as_ref().unwrap())] {
            let other = &by_image[rel];
            // Key camera → neighbour camera: inv(P_other)·P_key (camera-to-world poses).
            let mut m = pose(&other.pose.unwrap()).inverse().matmul(&pose(&s.pose.unwrap()));
            if item.flipped {
                m = mirror.matmul(&m).matmul(&mirror);
            }
            let src = Tensor::from_slice(&item.color[f].data).view([1, 3, 64, 128]);
            let warped = warp(&src, &depth, &k, &m.unsqueeze(0), Padding::Border, 0.0);
            let err_warp = photometric(&warped, &key).mean(Kind::Float).double_value(&[]);
            let err_id = photometric(&src, &key).mean(Kind::Float).double_value(&[]);
            assert!(err_warp < 0.75 * err_id, "flip {flip}, frame {f}: warp {err_warp} vs identity {err_id}");
            // The min-reprojection objective prefers the true depth to a constant or an inverted one.
            let objective = |d: &Tensor| {
                let w = warp(&src, d, &k, &m.unsqueeze(0), Padding::Zeros, 0.0);
                min_reprojection(&[photometric(&w, &key), photometric(&src, &key)]).0.double_value(&[])
            };
            let truth = objective(&depth);
            let constant = objective(&depth.full_like(10.0));
            let inverted = objective(&(depth.clamp(1.0, 80.0).reciprocal() * 100.0));
            // The depth at its true scale explains the motion better than the same depth nearer
            // or farther: the intrinsics and poses agree on the metric scale the velocity term
            // is meant to carry into the depth.
            let sky = depth.ge(1000.0);
            for sc in [0.5, 0.8, 1.25, 2.0] {
                let scaled = objective(&(&depth * sc).where_self(&sky.logical_not(), &depth));
                eprintln!("  depth × {sc}: {scaled:.4}");
                assert!(
                    truth < scaled,
                    "flip {flip}, frame {f}: depth × {sc} gives {scaled}, the true depth {truth}"
                );
            }
            eprintln!("flip {flip} frame {f}: true {truth:.4} constant {constant:.4} inverted {inverted:.4} identity {err_id:.4}");
            assert!(
                truth < constant && truth < inverted,
                "true {truth}, constant {constant}, inverted {inverted}"
            );
            // With the true depth, descending the photometric error from a zero pose finds the
            // true translation (the gradient through projection and sampling points the right way).
            // Only for the previous frame: driving forward, every key pixel is inside it, while
            // the next frame loses the key's borders, which the min over both frames handles.
            if f != 1 {
                continue;
            }
            let v = Tensor::zeros([1, 6], (Kind::Float, tch::Device::Cpu)).set_requires_grad(true);
            let mut opt = md4all_runtime::Adam::new(
                md4all_runtime::AdamConfig::adam(0.01, 0.9, 0.999),
                vec![md4all_runtime::ParamGroup {
                    name: "pose".into(),
                    lr_scale: 1.0,
                    params: vec![("v".into(), v.shallow_clone())],
                }],
            );
            for _ in 0..150 {
                let mv = md4all_depth::geometry::transformation_from_parameters(
                    &v,
                    md4all_depth::geometry::PoseParameterization::Euler,
                    false,
                );
                let w = warp(&src, &depth, &k, &mv, Padding::Zeros, 0.0);
                let l = photometric(&w, &key).mean(Kind::Float);
                opt.zero_grad();
                l.backward();
                opt.step();
            }
            let t_true = m.narrow(0, 0, 3).select(1, 3);
            let t_found = v.detach().narrow(1, 3, 3).squeeze_dim(0);
            let cos = (t_true.dot(&t_found) / (t_true.norm() * t_found.norm())).double_value(&[]);
            eprintln!(
                "  pose from zero: found {:?} true {:?} cos {cos:.3}",
                Vec::<f32>::try_from(&t_found).unwrap(),
                Vec::<f32>::try_from(&t_true).unwrap()
            );
            assert!(cos > 0.9, "found translation points {cos} away from the true one");
        }
    }
}
