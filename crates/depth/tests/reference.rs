//! The depth networks, geometry and losses against PyTorch: `tests/fixtures/depth_reference.json`,
//! made by `scripts/fixtures/depth_reference.py` (Monodepth2 / md4all / torchvision code on
//! fixed inputs). Network weights follow a formula both sides compute, so no weights are stored.
use md4all_depth::decoder::{DecoderChannels, DepthDecoder, PoseDecoder};
use md4all_depth::geometry::{self, Padding, PoseParameterization};
use md4all_depth::losses;
use md4all_depth::resnet::{ResNet, ResNetConfig};
use serde_json::Value;

mod common;
use common::*;
use std::sync::OnceLock;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

fn fixture() -> &'static Value {
    static F: OnceLock<Value> = OnceLock::new();
    F.get_or_init(|| serde_json::from_str(include_str!("fixtures/depth_reference.json")).expect("fixture"))
}

fn case(name: &str) -> &'static Value {
    &fixture()["cases"][name]
}

fn input(c: &str, k: &str) -> Tensor {
    tensor(&case(c)["inputs"][k])
}

fn output(c: &str, k: &str) -> Tensor {
    tensor(&case(c)["outputs"][k])
}

#[test]
fn ssim_and_photometric_match_monodepth2() {
    let s = losses::ssim(&input("ssim", "x"), &input("ssim", "y"));
    assert_close(&s, &output("ssim", "dssim"), 1e-5, "ssim");
    let e = losses::photometric(&input("photometric", "pred"), &input("photometric", "target"));
    assert_close(&e, &output("photometric", "error"), 1e-5, "photometric");
}

#[test]
fn min_reprojection_is_the_minimum_with_the_identity_automask() {
    let c = "min_reprojection";
    let key = input(c, "key");
    let pe = |x: &str| losses::photometric(&input(c, x), &key);
    let errors = [pe("warped_prev"), pe("prev"), pe("warped_next"), pe("next")];
    let (loss, min, argmin) = losses::min_reprojection(&errors);
    assert_close(&loss, &output(c, "loss"), 1e-6, "loss");
    assert_close(&min, &output(c, "min_error"), 1e-6, "min");
    assert_close(&argmin.to_kind(Kind::Float), &output(c, "argmin"), 0.0, "argmin");
    let identity = argmin.remainder(2).eq(1).to_kind(Kind::Float);
    assert_close(&identity, &output(c, "identity_selected"), 0.0, "automask");
    assert!(identity.sum(Kind::Float).double_value(&[]) > 0.0, "the fixture exercises the automask");
}

#[test]
fn smoothness_velocity_and_distillation_match_the_references() {
    let l = losses::smoothness(&input("smoothness", "disp"), &input("smoothness", "img"));
    assert_close(&l, &output("smoothness", "loss"), 1e-6, "smoothness");
    let t = input("velocity", "translation");
    let frames = [t.select(1, 0), t.select(1, 1)];
    let v = losses::velocity(&frames, &input("velocity", "gt_norm"));
    assert_close(&v, &output("velocity", "loss"), 1e-6, "velocity");
    let c = "distillation";
    let s: Vec<Tensor> = (0..4).map(|k| input(c, &format!("student_{k}"))).collect();
    let te: Vec<Tensor> = (0..4).map(|k| input(c, &format!("teacher_{k}"))).collect();
    assert_close(&losses::day_distillation(&s, &te), &output(c, "loss"), 1e-6, "distillation");
}

#[test]
fn velocity_by_hand_and_unknown_targets_are_left_out() {
    // ‖(3, 4, 0)‖ = 5 vs 4 → 1; ‖(0, 0, 2)‖ = 2 vs 2 → 0; frame +1: 1 vs NaN (left out), 1 vs 3 → 2.
    let prev = Tensor::from_slice(&[3.0f32, 4.0, 0.0, 0.0, 0.0, 2.0]).view([2, 3]);
    let next = Tensor::from_slice(&[1.0f32, 0.0, 0.0, 0.0, 1.0, 0.0]).view([2, 3]);
    let target = Tensor::from_slice(&[4.0f32, f32::NAN, 2.0, 3.0]).view([2, 2]);
    let v = losses::velocity(&[prev, next], &target).double_value(&[]);
    assert!((v - (0.5 + 2.0) / 2.0).abs() < 1e-6, "{v}");
}

#[test]
fn distillation_of_identical_depths_is_zero_and_scales_as_absrel() {
    let d = Tensor::full([1, 1, 2, 2], 0.5, (Kind::Float, Device::Cpu));
    assert_eq!(losses::day_distillation(&[d.shallow_clone()], &[d.shallow_clone()]).double_value(&[]), 0.0);
    // Student depth 2 m, teacher 2.5 m: |1/2 − 1/2.5| / (1/2) = 0.2 = |2.5 − 2|/2.5.
    let t = Tensor::full([1, 1, 2, 2], 0.4, (Kind::Float, Device::Cpu));
    let l = losses::day_distillation(&[d], &[t]).double_value(&[]);
    assert!((l - 0.2).abs() < 1e-6, "{l}");
}

#[test]
fn disp_to_depth_and_poses_match() {
    let (scaled, depth) = geometry::disp_to_depth(&input("disp_to_depth", "sigma"), 0.1, 80.0);
    assert_close(&scaled, &output("disp_to_depth", "scaled_disp"), 1e-5, "scaled disparity");
    assert_close(&depth, &output("disp_to_depth", "depth"), 1e-4, "depth");
    let v = input("pose_euler", "vec");
    let m = geometry::transformation_from_parameters(&v, PoseParameterization::Euler, false);
    assert_close(&m, &output("pose_euler", "matrix"), 1e-6, "euler");
    let m = geometry::transformation_from_parameters(&v, PoseParameterization::AxisAngle, false);
    assert_close(&m, &output("pose_axisangle", "matrix"), 1e-6, "axis-angle");
    let m = geometry::transformation_from_parameters(&v, PoseParameterization::AxisAngle, true);
    assert_close(&m, &output("pose_axisangle", "matrix_inverted"), 1e-6, "axis-angle inverted");
}

#[test]
fn warping_matches_grid_sample_with_align_corners() {
    let c = "warp";
    let (depth, k, t, src) = (input(c, "depth"), input(c, "K"), input(c, "T"), input(c, "source"));
    let grid = geometry::project(&geometry::backproject(&depth, &k), &k, &t, 6, 8, 0.0);
    assert_close(&grid, &output(c, "grid"), 1e-5, "grid");
    let grid_eps = geometry::project(&geometry::backproject(&depth, &k), &k, &t, 6, 8, 1e-7);
    assert_close(&grid_eps, &output(c, "grid_eps"), 1e-5, "grid with eps");
    let w = geometry::warp(&src, &depth, &k, &t, Padding::Zeros, 0.0);
    assert_close(&w, &output(c, "warped_zeros"), 1e-5, "zeros padding");
    let w = geometry::warp(&src, &depth, &k, &t, Padding::Border, 0.0);
    assert_close(&w, &output(c, "warped_border"), 1e-5, "border padding");
}

#[test]
fn identity_pose_warp_returns_the_image_for_any_depth() {
    tch::manual_seed(3);
    let src = Tensor::rand([2, 3, 6, 8], (Kind::Float, Device::Cpu));
    let depth = Tensor::rand([2, 1, 6, 8], (Kind::Float, Device::Cpu)) * 50.0 + 0.5;
    let k = geometry::intrinsics_matrix(
        &Tensor::from_slice(&[5.0f32, 5.5, 3.3, 2.4, 4.0, 4.0, 4.0, 3.0]).view([2, 4]),
    );
    let eye = Tensor::eye(4, (Kind::Float, Device::Cpu)).unsqueeze(0).repeat([2, 1, 1]);
    let w = geometry::warp(&src, &depth, &k, &eye, Padding::Zeros, 0.0);
    assert_close(&w, &src, 1e-5, "identity warp");
}

#[test]
fn a_known_translation_shifts_a_fronto_parallel_plane_by_its_disparity() {
    // A plane at Z = 10 m, the source camera 0.5 m to the right (x′ = x − 0.5): every pixel moves
    // by fx·0.5/10 = 2 px to the left, so the warped key pixel u reads source column u − 2.
    let (h, w) = (4i64, 12i64);
    let cols = Tensor::arange(w, (Kind::Float, Device::Cpu)).view([1, 1, 1, w]).expand([1, 3, h, w], true);
    let depth = Tensor::full([1, 1, h, w], 10.0, (Kind::Float, Device::Cpu));
    let k = geometry::intrinsics_matrix(&Tensor::from_slice(&[40.0f32, 40.0, 5.5, 1.5]).view([1, 4]));
    let v = Tensor::from_slice(&[0.0f32, 0.0, 0.0, -0.5, 0.0, 0.0]).view([1, 6]);
    let m = geometry::transformation_from_parameters(&v, PoseParameterization::Euler, false);
    let warped = geometry::warp(&cols, &depth, &k, &m, Padding::Zeros, 0.0);
    let expect = (cols.narrow(3, 2, w - 2) - 2.0).shallow_clone();
    assert_close(&warped.narrow(3, 2, w - 2), &expect, 1e-4, "shift of 2 px");
    // Columns 0 and 1 sample outside the image: zeros padding gives black.
    assert_close(
        &warped.narrow(3, 0, 1),
        &Tensor::zeros([1, 3, h, 1], (Kind::Float, Device::Cpu)),
        1e-6,
        "outside",
    );
    // The flow is those 2 px at every pixel, in the grid warp sampled with.
    let (again, grid) = geometry::warp_with_grid(&cols, &depth, &k, &m, Padding::Zeros, 0.0);
    assert_close(&again, &warped, 0.0, "warp_with_grid warps as warp does");
    let two = Tensor::full([1, h, w], 2.0, (Kind::Float, Device::Cpu));
    assert_close(&geometry::flow_magnitude(&grid), &two, 1e-4, "flow of 2 px");
    assert!((geometry::median_flow(&grid) - 2.0).abs() < 1e-4);
    // Also 0.25 m down (y′ = y − 0.25): fy·0.25/10 = 1 px up, so ‖(−2, −1)‖ = √5 px.
    let v = Tensor::from_slice(&[0.0f32, 0.0, 0.0, -0.5, -0.25, 0.0]).view([1, 6]);
    let m = geometry::transformation_from_parameters(&v, PoseParameterization::Euler, false);
    let (_, grid) = geometry::warp_with_grid(&cols, &depth, &k, &m, Padding::Zeros, 0.0);
    assert!((geometry::median_flow(&grid) - 5f64.sqrt()).abs() < 1e-4, "{}", geometry::median_flow(&grid));
    // No motion, no flow.
    let eye = Tensor::eye(4, (Kind::Float, Device::Cpu)).unsqueeze(0);
    let (_, grid) = geometry::warp_with_grid(&cols, &depth, &k, &eye, Padding::Zeros, 0.0);
    assert!(geometry::median_flow(&grid).abs() < 1e-4);
}

#[test]
fn flip_post_processing_matches() {
    let c = "flip_post_process";
    let pp = geometry::flip_post_process(&input(c, "disp"), &input(c, "disp_flipped_back"));
    assert_close(&pp, &output(c, "pp"), 1e-6, "pp");
    // Equal predictions stay unchanged.
    let d = input(c, "disp");
    assert_close(&geometry::flip_post_process(&d, &d), &d, 1e-6, "pp of equal maps");
}

fn check_resnet(case_name: &str, layers: u32, in_ch: i64, batch: i64, h: i64, w: i64, train: bool) {
    let vs = VarStore::new(Device::Cpu);
    let net = ResNet::new(&vs.root(), ResNetConfig { layers, width: 64 }, in_ch).unwrap();
    check_state_dict_names(&vs, case(case_name), case_name);
    formula_weights(&vs);
    let x1 = formula_input(&[1, in_ch, h, w], |i| 0.5 + 0.5 * (0.13 * i).sin());
    let x = if batch == 2 {
        Tensor::cat(&[x1, formula_input(&[1, in_ch, h, w], |i| 0.5 + 0.5 * (0.07 * i).cos())], 0)
    } else {
        x1
    };
    let taps = tch::no_grad(|| net.forward_t(&x, train));
    // Train mode normalizes by batch statistics, and with these formula weights some channels
    // are nearly constant: perturbing the weights by 1e-7 relative moves PyTorch's own f2 by
    // 1e-3 and f4 by 0.2 (measured). So train mode is compared where it is well conditioned
    // (f0, f1); eval mode is compared at every tap.
    let checked = if train { 2 } else { 5 };
    for (k, t) in taps.iter().enumerate().take(checked) {
        let rel = if train { 1e-3 } else { 1e-4 };
        assert_summary_tol(
            t,
            &case(case_name)["outputs"][format!("f{k}")],
            &format!("{case_name} f{k}"),
            rel,
        );
    }
}

#[test]
fn resnet18_matches_torchvision_in_eval_and_train_mode() {
    check_resnet("resnet18_eval", 18, 3, 1, 64, 96, false);
    check_resnet("resnet18_train", 18, 3, 2, 64, 96, true);
}

#[test]
fn resnet50_and_the_six_channel_pose_encoder_match() {
    check_resnet("resnet50_eval", 50, 3, 1, 64, 64, false);
    check_resnet("resnet18_pose6_eval", 18, 6, 1, 64, 96, false);
}

#[test]
fn depth_and_pose_decoders_match_monodepth2() {
    let vs = VarStore::new(Device::Cpu);
    let enc = [64, 64, 128, 256, 512];
    let dec = DepthDecoder::new(&vs.root(), enc, DecoderChannels::default());
    check_state_dict_names(&vs, case("depth_decoder"), "depth_decoder");
    formula_weights(&vs);
    let sizes = [(32, 48), (16, 24), (8, 12), (4, 6), (2, 3)];
    let taps: Vec<Tensor> = (0..5)
        .map(|k| formula_input(&[1, enc[k], sizes[k].0, sizes[k].1], |i| (0.05 * i + k as f64).sin()))
        .collect();
    let disps = tch::no_grad(|| dec.forward(&taps));
    for (s, d) in disps.iter().enumerate() {
        assert_summary(d, &case("depth_decoder")["outputs"][format!("disp{s}")], &format!("disp{s}"));
    }
    let vs = VarStore::new(Device::Cpu);
    let pose = PoseDecoder::new(&vs.root(), 512, 2);
    check_state_dict_names(&vs, case("pose_decoder"), "pose_decoder");
    formula_weights(&vs);
    let f4 = formula_input(&[1, 512, 2, 3], |i| (0.05 * i + 4.0).sin());
    let out = tch::no_grad(|| pose.forward_all(&f4));
    assert_close(&out.view([1, 2, 1, 6]), &output("pose_decoder", "pose"), 1e-6, "pose");
}
