//! The self-supervised losses and md4all-DD's distillation loss (docs/design/depth.md §2), each a
//! named function over tensors, tested against PyTorch values
//! (`tests/fixtures/depth_reference.json`).
use tch::{Kind, Tensor};

const C1: f64 = 0.01 * 0.01;
const C2: f64 = 0.03 * 0.03;

/// SSIM dissimilarity clamp((1 − SSIM)/2, 0, 1) per channel (docs/design/depth.md §2.1): reflection
/// pad 1, 3×3 average pooling, C1 = 0.01², C2 = 0.03². Shapes: [B, C, H, W] ×2 -> [B, C, H, W].
pub fn ssim(x: &Tensor, y: &Tensor) -> Tensor {
    let pool = |t: &Tensor| t.avg_pool2d([3, 3], [1, 1], [0, 0], false, true, None::<i64>);
    let x = x.reflection_pad2d([1, 1, 1, 1]);
    let y = y.reflection_pad2d([1, 1, 1, 1]);
    let mu_x = pool(&x);
    let mu_y = pool(&y);
    let sigma_x = pool(&(&x * &x)) - &mu_x * &mu_x;
    let sigma_y = pool(&(&y * &y)) - &mu_y * &mu_y;
    let sigma_xy = pool(&(&x * &y)) - &mu_x * &mu_y;
    let n = (&mu_x * &mu_y * 2.0 + C1) * (sigma_xy * 2.0 + C2);
    let d = (&mu_x * &mu_x + &mu_y * &mu_y + C1) * (sigma_x + sigma_y + C2);
    let dssim: Tensor = (1.0 - n / d) / 2.0;
    dssim.clamp(0.0, 1.0)
}

/// Photometric error pe(I, Î) = 0.85·mean_c[(1 − SSIM)/2] + 0.15·mean_c|I − Î|
/// (docs/design/depth.md §2.2).
/// Shapes: [B, 3, H, W] ×2 -> [B, 1, H, W].
pub fn photometric(pred: &Tensor, target: &Tensor) -> Tensor {
    let l1 = (target - pred).abs().mean_dim([1i64].as_slice(), true, Kind::Float);
    let s = ssim(pred, target).mean_dim([1i64].as_slice(), true, Kind::Float);
    s * 0.85 + l1 * 0.15
}

/// Per-pixel minimum reprojection with the identity automask (docs/design/depth.md §2.2): the
/// minimum over the stacked errors (md4all order: warp(−1), identity(−1), warp(+1), identity(+1)).
/// A pixel whose minimum is an identity term — static, or moving with the camera — gets that error,
/// which has no gradient: the mask is implicit in the minimum. The mean runs over all pixels.
/// Returns (loss, the per-pixel minimum [B, 1, H, W], the argmin [B, 1, H, W] as i64).
pub fn min_reprojection(errors: &[Tensor]) -> (Tensor, Tensor, Tensor) {
    let stacked = Tensor::cat(errors, 1);
    let (min, argmin) = stacked.min_dim(1, true);
    (min.mean(Kind::Float), min, argmin)
}

/// Edge-aware smoothness (docs/design/depth.md §2.3):
/// mean|∂_x d*|·e^{−mean_c|∂_x I|} + mean|∂_y d*|·e^{−mean_c|∂_y I|}
/// with d* = d/(mean_{h,w} d + 1e-7). Shapes: disp [B, 1, H, W], image [B, 3, H, W] -> scalar.
pub fn smoothness(disp: &Tensor, image: &Tensor) -> Tensor {
    let mean = disp.mean_dim([2i64, 3].as_slice(), true, Kind::Float);
    let d = disp / (mean + 1e-7);
    let (h, w) = (d.size()[2], d.size()[3]);
    let dx = |t: &Tensor| (t.narrow(3, 0, w - 1) - t.narrow(3, 1, w - 1)).abs();
    let dy = |t: &Tensor| (t.narrow(2, 0, h - 1) - t.narrow(2, 1, h - 1)).abs();
    let ix = dx(image).mean_dim([1i64].as_slice(), true, Kind::Float);
    let iy = dy(image).mean_dim([1i64].as_slice(), true, Kind::Float);
    (dx(&d) * (-ix).exp()).mean(Kind::Float) + (dy(&d) * (-iy).exp()).mean(Kind::Float)
}

/// Weak velocity supervision (docs/design/depth.md §2.5; PackNet-SfM,
/// <https://arxiv.org/abs/1905.02693>): L_v = (1/|C|) Σ_c mean_batch |‖t̂_c‖₂ − ‖t_c‖₂|.
/// `predicted` holds one [B, 3] translation per source frame c; `target_norm` is [B, |C|]
/// (NaN where the ego translation is unknown: those terms are left out of the mean).
pub fn velocity(predicted: &[Tensor], target_norm: &Tensor) -> Tensor {
    let mut total = Tensor::zeros([], (Kind::Float, target_norm.device()));
    for (c, t) in predicted.iter().enumerate() {
        let norm = t.norm_scalaropt_dim(2, [1i64].as_slice(), false);
        let target = target_norm.select(1, c as i64);
        let known = target.isfinite();
        let diff = (norm - target.nan_to_num(0.0, None, None)).abs() * known.to_kind(Kind::Float);
        let count = known.to_kind(Kind::Float).sum(Kind::Float).clamp_min(1.0);
        total += diff.sum(Kind::Float) / count;
    }
    total / predicted.len() as f64
}

/// md4all-DD's distillation loss (docs/design/depth.md §2.6):
/// L_DD = (1/S) Σ_s mean(|d_s − d_s^T| / d_s) over the student's and teacher's scaled inverse
/// depths at each native scale — the absRel of the student depth against the teacher depth
/// (|D^T − D|/D^T), with no mask and no scale alignment.
pub fn day_distillation(student: &[Tensor], teacher: &[Tensor]) -> Tensor {
    assert_eq!(student.len(), teacher.len(), "one teacher disparity per student scale");
    let terms: Vec<Tensor> =
        student.iter().zip(teacher).map(|(s, t)| ((s - t).abs() / s).mean(Kind::Float)).collect();
    Tensor::stack(&terms, 0).mean(Kind::Float)
}

/// AdaBins' scale-invariant log loss (docs/design/depth.md §2.7, with the guards of §2.8): the
/// prediction [B, 1, h, w] is upsampled bilinearly (align corners) to the ground truth
/// [B, 1, H, W]; over the pixels with g > `min_depth`, jointly over the batch,
/// gₑ = ln max(p, min_depth) − ln g and L = α·√(Var(gₑ) + (1 − λ)·mean(gₑ)²) with the unbiased
/// variance (α 10, λ 0.85). Fewer than two valid pixels give 0 (still attached to the graph):
/// there is nothing to fit.
pub fn silog(pred: &Tensor, gt: &Tensor, min_depth: f64, alpha: f64, lambda: f64) -> Tensor {
    let (h, w) = (gt.size()[2], gt.size()[3]);
    let up = pred.upsample_bilinear2d([h, w], true, None, None);
    let mask = gt.gt(min_depth);
    let n = mask.sum(Kind::Int64).int64_value(&[]);
    if n < 2 {
        return up.sum(Kind::Float) * 0.0;
    }
    let g = up.clamp_min(min_depth).masked_select(&mask).log() - gt.masked_select(&mask).log();
    let var = g.var(true);
    (var + g.mean(Kind::Float).square() * (1.0 - lambda)).sqrt() * alpha
}

/// Squared distance from each value of `x` [n] to its nearest value in `sorted` [m] (ascending,
/// m ≥ 1), by binary search: O((n + m) log m) instead of the all-pairs n·m matrix.
/// Differentiable in both inputs through the chosen neighbours.
fn nearest_sq(x: &Tensor, sorted: &Tensor) -> Tensor {
    let m = sorted.size()[0];
    let idx = x.detach().contiguous().searchsorted(
        &sorted.detach().contiguous(),
        false,
        false,
        "left",
        None::<Tensor>,
    );
    let hi = idx.clamp(0, m - 1);
    let lo = (&idx - 1).clamp(0, m - 1);
    let d_hi = (x - sorted.index_select(0, &hi)).square();
    let d_lo = (x - sorted.index_select(0, &lo)).square();
    d_hi.minimum(&d_lo)
}

/// AdaBins' bin-centre loss (docs/design/depth.md §2.7): per image, the 1-D bidirectional chamfer
/// distance with squared distances between the bin centres `centres` [B, n_bins] and the image's
/// valid ground truth depths (g ≥ `threshold`, any count) of `gt` [B, 1, H, W]:
/// mean_c min_g (c − g)² + mean_g min_c (c − g)², averaged over the images that have ground truth
/// (0, attached to the graph, when none has).
pub fn bin_chamfer(centres: &Tensor, gt: &Tensor, threshold: f64) -> Tensor {
    let b = centres.size()[0];
    let mut terms = Vec::new();
    for i in 0..b {
        let g = gt.get(i).flatten(0, -1);
        let g = g.masked_select(&g.ge(threshold));
        if g.numel() == 0 {
            continue;
        }
        let (g_sorted, _) = g.sort(0, false);
        let c = centres.get(i);
        let (c_sorted, _) = c.sort(0, false);
        let to_gt = nearest_sq(&c, &g_sorted).mean(Kind::Float);
        let to_centres = nearest_sq(&g_sorted, &c_sorted).mean(Kind::Float);
        terms.push(to_gt + to_centres);
    }
    if terms.is_empty() {
        return centres.sum(Kind::Float) * 0.0;
    }
    Tensor::stack(&terms, 0).mean(Kind::Float)
}
