//! AdaBins against PyTorch: `tests/fixtures/adabins_reference.json`, made by
//! `scripts/fixtures/adabins_reference.py` (the reference `UnetAdaptiveBins` / `DecoderBN` /
//! `mViT` / `SILogLoss` / bin-centre chamfer re-implemented on a torchvision ResNet-18, formula
//! weights), plus hand values and brute force.
use md4all_depth::adabins::{bins, AdaBins, AdaBinsConfig};
use md4all_depth::losses;
use md4all_depth::resnet::ResNetConfig;
use serde_json::Value;
use std::sync::OnceLock;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

mod common;
use common::*;

fn fixture() -> &'static Value {
    static F: OnceLock<Value> = OnceLock::new();
    F.get_or_init(|| serde_json::from_str(include_str!("fixtures/adabins_reference.json")).expect("fixture"))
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

/// The fixture's small settings: ResNet-18, decoder 512 → 32, C = E = Q = 16, patch 4,
/// 2 layers × 4 heads, feed-forward 64, 32 bins.
fn small(positional_table: i64) -> AdaBinsConfig {
    AdaBinsConfig {
        encoder: ResNetConfig { layers: 18, width: 64 },
        decoder_features: Some(512),
        decoder_out: 16,
        embedding_dim: 16,
        n_queries: 16,
        patch_size: 4,
        num_heads: 4,
        num_layers: 2,
        dim_feedforward: 64,
        positional_table,
        n_bins: 32,
        ..AdaBinsConfig::default()
    }
}

fn network(cfg: &AdaBinsConfig) -> (VarStore, AdaBins) {
    let vs = VarStore::new(Device::Cpu);
    let net = AdaBins::new(&vs.root(), cfg).unwrap();
    formula_weights(&vs);
    (vs, net)
}

fn fixture_input() -> Tensor {
    formula_input(&[2, 3, 64, 96], |i| 0.5 + 0.5 * (0.13 * i).sin())
}

#[test]
fn adabins_matches_the_reference_network_block_by_block() {
    let c = "adabins_resnet18_eval";
    let (vs, net) = network(&small(500));
    check_state_dict_names(&vs, case(c), c);
    let out = &case(c)["outputs"];
    tch::no_grad(|| {
        let x = fixture_input();
        let taps = net.encoder.forward_t(&x, false);
        for (k, t) in taps.iter().enumerate() {
            assert_summary(t, &out[format!("f{k}")], &format!("f{k}"));
        }
        let decoded = net.decoder.forward_t(&taps, false);
        assert_summary(&decoded, &out["decoder_out"], "decoder_out");
        let o = net.head_t(&decoded, false);
        assert_close(&o.widths, &output(c, "bin_widths_normed"), 1e-5, "bin widths");
        assert_close(&o.edges, &output(c, "bin_edges"), 2e-4, "bin edges");
        assert_close(&o.centres, &output(c, "bin_centres"), 2e-4, "bin centres");
        assert_close(&o.depth, &output(c, "pred"), 2e-4, "depth");
        let full = net.forward_t(&x, false);
        assert_close(&full.depth, &o.depth, 0.0, "forward = encoder + decoder + head");
    });
}

#[test]
fn the_mini_vit_head_matches_on_a_varied_input() {
    // With formula weights the full network's depth is nearly flat (std 0.014 m); this input to
    // the head alone spreads it over 34–49 m, so the range-attention path is really checked.
    let c = "adabins_head_eval";
    let (_vs, net) = network(&small(500));
    let decoded = formula_input(&[2, 16, 32, 48], |i| 2.0 * (0.013 * i + 0.3).sin() * (0.0021 * i).cos());
    let o = tch::no_grad(|| net.head_t(&decoded, false));
    assert_close(&o.widths, &output(c, "bin_widths_normed"), 1e-5, "bin widths");
    assert_close(&o.edges, &output(c, "bin_edges"), 2e-4, "bin edges");
    assert_close(&o.depth, &output(c, "pred"), 1e-3, "depth");
    assert!(o.depth.std(false).double_value(&[]) > 1.0, "the case is not flat");
}

#[test]
fn positional_table_is_resampled_above_its_length_and_shapes_hold_at_three_sizes() {
    // S = 96 tokens > L = 40 rows: resampled linearly (docs/design/depth.md §6.2), as the
    // reference script does.
    let c = "adabins_resnet18_eval_pos_resampled";
    let (_vs, net) = network(&small(40));
    let o = tch::no_grad(|| net.forward_t(&fixture_input(), false));
    assert_close(&o.edges, &output(c, "bin_edges"), 2e-4, "bin edges");
    assert_close(&o.depth, &output(c, "pred"), 2e-4, "depth");
    // Three sizes below, at and above the table length (here L = 40 rows, 4-px patches on H/2).
    for (h, w, tokens) in [(64, 96, 96), (96, 128, 192), (160, 256, 640)] {
        let cfg = small(500);
        assert_eq!(cfg.tokens(h, w), tokens);
        cfg.validate(h, w).unwrap();
        let o =
            tch::no_grad(|| net.forward_t(&Tensor::rand([1, 3, h, w], (Kind::Float, Device::Cpu)), false));
        assert_eq!(o.depth.size(), [1, 1, h / 2, w / 2], "{h}×{w}");
        assert_eq!(o.edges.size(), [1, 33]);
        assert_eq!(o.centres.size(), [1, 32]);
    }
}

#[test]
fn too_few_tokens_is_refused_with_a_clear_message() {
    let cfg = small(500);
    let e = cfg.validate(32, 32).unwrap_err().to_string();
    assert!(e.contains("16 tokens") && e.contains("17"), "{e}");
    let paper = AdaBinsConfig::default();
    // 320×576 gives 10×18 = 180 tokens (docs/design/depth.md §1.7); 352×704 242; 128×128 only 16.
    assert_eq!(paper.tokens(320, 576), 180);
    assert_eq!(paper.tokens(352, 704), 242);
    assert!(paper.validate(320, 576).is_ok());
    assert!(paper.validate(128, 128).is_err());
}

#[test]
fn the_paper_sized_mini_vit_has_the_reference_parameter_count() {
    let vs = VarStore::new(Device::Cpu);
    let _net = AdaBins::new(&vs.root(), &AdaBinsConfig::default()).unwrap();
    let count: i64 = vs
        .variables()
        .iter()
        .filter(|(n, _)| n.starts_with("adaptive_bins_layer."))
        .map(|(_, t)| t.numel() as i64)
        .sum();
    let want = case("adabins_param_count_paper")["params"]["n_params_adaptive_bins_layer"].as_i64().unwrap();
    assert_eq!(count, want, "5.89 M, the paper's 5.8 M");
}

#[test]
fn bin_edges_and_centres_of_a_known_width_vector() {
    // Widths (0.1, 0.2, 0.3, 0.4) over [1, 11]: edges 1, 2, 4, 7, 11; centres 1.5, 3, 5.5, 9.
    let w = Tensor::from_slice(&[0.1f32, 0.2, 0.3, 0.4]).view([1, 4]);
    let (edges, centres) = bins(&w, 1.0, 11.0);
    assert_close(&edges, &Tensor::from_slice(&[1.0f32, 2.0, 4.0, 7.0, 11.0]).view([1, 5]), 1e-6, "edges");
    assert_close(&centres, &Tensor::from_slice(&[1.5f32, 3.0, 5.5, 9.0]).view([1, 4]), 1e-6, "centres");
}

#[test]
fn silog_matches_the_reference_and_guards_the_log() {
    for c in ["silog_dense", "silog_clamp", "silog_scaled"] {
        let pred = input(c, "pred").set_requires_grad(true);
        let l = losses::silog(&pred, &input(c, "gt"), 1e-3, 10.0, 0.85);
        assert_close(&l, &output(c, "loss"), 1e-5, c);
        assert!(l.double_value(&[]).is_finite());
        if c != "silog_scaled" {
            l.backward();
            assert_close(&pred.grad(), &output(c, "grad_pred"), 1e-5, &format!("{c} gradient"));
        }
    }
    let want = case("silog_scaled")["params"]["expected_analytic"].as_f64().unwrap();
    assert!((want - 10.0 * 0.15f64.sqrt() * 1.5f64.ln()).abs() < 1e-9);
    // Hand value: p = (2, 4), g = (1, 1): gₑ = (ln 2, ln 4), mean 1.5 ln 2, unbiased var
    // (ln 2)²/2, L = 10·√((ln 2)²/2 + 0.15·2.25·(ln 2)²).
    let p = Tensor::from_slice(&[2.0f32, 4.0]).view([1, 1, 1, 2]);
    let g = Tensor::from_slice(&[1.0f32, 1.0]).view([1, 1, 1, 2]);
    let l = losses::silog(&p, &g, 1e-3, 10.0, 0.85).double_value(&[]);
    let ln2 = 2f64.ln();
    let want = 10.0 * (ln2 * ln2 / 2.0 + 0.15 * 2.25 * ln2 * ln2).sqrt();
    assert!((l - want).abs() < 1e-5, "{l} vs {want}");
    // Zero ground truth everywhere: no valid pixel, a zero loss (not NaN) that still backpropagates.
    let p = Tensor::ones([1, 1, 2, 2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let l = losses::silog(&p, &Tensor::zeros([1, 1, 4, 4], (Kind::Float, Device::Cpu)), 1e-3, 10.0, 0.85);
    assert_eq!(l.double_value(&[]), 0.0);
    l.backward();
    assert_eq!(p.grad().abs().sum(Kind::Float).double_value(&[]), 0.0);
}

/// The all-pairs chamfer, for comparison.
fn brute_force_chamfer(centres: &Tensor, gt: &Tensor, threshold: f64) -> f64 {
    let b = centres.size()[0];
    let mut terms = Vec::new();
    for i in 0..b {
        let g: Vec<f32> = Vec::try_from(gt.get(i).flatten(0, -1)).unwrap();
        let g: Vec<f64> = g.into_iter().map(f64::from).filter(|v| *v >= threshold as f32 as f64).collect();
        if g.is_empty() {
            continue;
        }
        let c: Vec<f64> = Vec::<f32>::try_from(centres.get(i)).unwrap().into_iter().map(f64::from).collect();
        let near = |x: f64, set: &[f64]| set.iter().map(|y| (x - y) * (x - y)).fold(f64::INFINITY, f64::min);
        let a = c.iter().map(|x| near(*x, &g)).sum::<f64>() / c.len() as f64;
        let b = g.iter().map(|x| near(*x, &c)).sum::<f64>() / g.len() as f64;
        terms.push(a + b);
    }
    terms.iter().sum::<f64>() / terms.len() as f64
}

#[test]
fn chamfer_matches_the_reference_and_brute_force() {
    for c in ["chamfer_basic", "chamfer_ragged"] {
        let centres = input(c, "centres").set_requires_grad(true);
        let gt = input(c, "gt");
        let l = losses::bin_chamfer(&centres, &gt, 1e-3);
        assert_close(&l, &output(c, "loss"), 1e-4, c);
        let bf = brute_force_chamfer(&centres.detach(), &gt, 1e-3);
        assert!(
            (l.double_value(&[]) - bf).abs() < 1e-4 * bf.max(1.0),
            "{c}: {} vs brute force {bf}",
            l.double_value(&[])
        );
        if c == "chamfer_basic" {
            l.backward();
            assert_close(&centres.grad(), &output(c, "grad_centres"), 1e-4, "chamfer gradient");
        }
    }
    // Random sets of varied sizes, unsorted centres, some images without ground truth.
    tch::manual_seed(3);
    for (b, nb, h, w) in [(3, 7, 5, 9), (2, 64, 16, 24), (4, 3, 2, 2)] {
        let centres = Tensor::rand([b, nb], (Kind::Float, Device::Cpu)) * 80.0;
        let gt = Tensor::rand([b, 1, h, w], (Kind::Float, Device::Cpu)) * 80.0;
        let keep = Tensor::rand([b, 1, h, w], (Kind::Float, Device::Cpu)).gt(0.6).to_kind(Kind::Float);
        let gt = gt * keep;
        let _ = gt.get(0).fill_(0.0); // image 0 has no ground truth: left out of the mean
        let l = losses::bin_chamfer(&centres, &gt, 1e-3).double_value(&[]);
        let bf = brute_force_chamfer(&centres, &gt, 1e-3);
        assert!((l - bf).abs() < 1e-4 * bf.max(1.0), "{b}×{nb} on {h}×{w}: {l} vs {bf}");
    }
}

#[test]
fn the_total_adabins_loss_matches_with_its_gradients() {
    let c = "adabins_total_loss";
    let pred = input(c, "pred").set_requires_grad(true);
    let edges = input(c, "bin_edges").set_requires_grad(true);
    let gt = input(c, "gt");
    let nb = edges.size()[1] - 1;
    let centres = (edges.narrow(1, 0, nb) + edges.narrow(1, 1, nb)) * 0.5;
    let s = losses::silog(&pred, &gt, 1e-3, 10.0, 0.85);
    let ch = losses::bin_chamfer(&centres, &gt, 1e-3);
    let total = &s + &ch * 0.1;
    assert_close(&s, &output(c, "silog"), 1e-5, "silog");
    assert_close(&ch, &output(c, "chamfer"), 1e-3, "chamfer");
    assert_close(&total, &output(c, "total"), 1e-4, "total");
    total.backward();
    assert_close(&pred.grad(), &output(c, "grad_pred"), 1e-5, "d total / d pred");
    assert_close(&edges.grad(), &output(c, "grad_bin_edges"), 1e-4, "d total / d edges");
}
