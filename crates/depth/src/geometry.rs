//! Geometry of self-supervised depth (docs/design/depth.md §1.3–§1.5): disparity to depth, the pose
//! network's 6-vector to a 4×4 camera transform, back-projection, projection and bilinear
//! warping.
//!
//! Convention (docs/design/depth.md §1.5): pixel u runs over columns 0…W−1, v over rows 0…H−1;
//! projected pixels are normalized with align-corners-true (g = 2u/(W−1) − 1) **and** sampled with
//! align-corners-true, so a pixel that projects onto itself samples itself exactly.
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

/// The integer codes of libtorch's `grid_sampler` (docs/design/libtorch.md §7): interpolation
/// 0 = bilinear; padding 0 = zeros, 1 = border.
const BILINEAR: i64 = 0;
const PADDING_ZEROS: i64 = 0;
const PADDING_BORDER: i64 = 1;

/// md4all's depth range (nuScenes and RobotCar): 0.1–80 m.
pub const MIN_DEPTH: f64 = 0.1;
pub const MAX_DEPTH: f64 = 80.0;

/// d = 1/d_max + (1/d_min − 1/d_max)·σ and D = 1/d (docs/design/depth.md §1.3). Returns (scaled
/// disparity d, depth D).
pub fn disp_to_depth(sigma: &Tensor, min_depth: f64, max_depth: f64) -> (Tensor, Tensor) {
    let (min_disp, max_disp) = (1.0 / max_depth, 1.0 / min_depth);
    let scaled = sigma * (max_disp - min_disp) + min_disp;
    let depth = scaled.reciprocal();
    (scaled, depth)
}

/// How the pose net's rotation channels 0–2 are read (docs/design/depth.md §1.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PoseParameterization {
    /// md4all (PackNet `euler2mat`): R = R_x(x)·R_y(y)·R_z(z).
    #[default]
    Euler,
    /// Monodepth2: axis-angle through Rodrigues' formula, θ = ‖v‖, axis = v/(θ + 1e-7).
    AxisAngle,
}

/// Builds [B, 3, 3] from nine [B] tensors in row-major order.
fn mat3(m: [Tensor; 9]) -> Tensor {
    Tensor::stack(&m, 1).view([-1, 3, 3])
}

/// Shapes: [B, 3] Euler angles (x, y, z) -> [B, 3, 3], R = R_x·R_y·R_z (PackNet `euler2mat`).
pub fn euler_to_rotation(angles: &Tensor) -> Tensor {
    let (x, y, z) = (angles.select(1, 0), angles.select(1, 1), angles.select(1, 2));
    let (zero, one) = (x.zeros_like(), x.ones_like());
    let (cz, sz, cy, sy, cx, sx) = (z.cos(), z.sin(), y.cos(), y.sin(), x.cos(), x.sin());
    let zmat = mat3([
        cz.shallow_clone(),
        -&sz,
        zero.shallow_clone(),
        sz,
        cz,
        zero.shallow_clone(),
        zero.shallow_clone(),
        zero.shallow_clone(),
        one.shallow_clone(),
    ]);
    let ymat = mat3([
        cy.shallow_clone(),
        zero.shallow_clone(),
        sy.shallow_clone(),
        zero.shallow_clone(),
        one.shallow_clone(),
        zero.shallow_clone(),
        -sy,
        zero.shallow_clone(),
        cy,
    ]);
    let xmat = mat3([
        one,
        zero.shallow_clone(),
        zero.shallow_clone(),
        zero.shallow_clone(),
        cx.shallow_clone(),
        -&sx,
        zero.shallow_clone(),
        sx,
        cx,
    ]);
    xmat.matmul(&ymat).matmul(&zmat)
}

/// Shapes: [B, 3] axis-angle -> [B, 3, 3] (Monodepth2 `rot_from_axisangle`).
pub fn axisangle_to_rotation(v: &Tensor) -> Tensor {
    let angle = v.norm_scalaropt_dim(2, [1i64].as_slice(), true);
    let axis = v / (&angle + 1e-7);
    let angle = angle.squeeze_dim(1);
    let (ca, sa) = (angle.cos(), angle.sin());
    let c = 1.0 - &ca;
    let (x, y, z) = (axis.select(1, 0), axis.select(1, 1), axis.select(1, 2));
    let (xs, ys, zs) = (&x * &sa, &y * &sa, &z * &sa);
    let (x_c, y_c, z_c) = (&x * &c, &y * &c, &z * &c);
    let (xy_c, yz_c, zx_c) = (&x * &y_c, &y * &z_c, &z * &x_c);
    mat3([
        &x * &x_c + &ca,
        &xy_c - &zs,
        &zx_c + &ys,
        &xy_c + &zs,
        &y * &y_c + &ca,
        &yz_c - &xs,
        &zx_c - &ys,
        &yz_c + &xs,
        &z * &z_c + &ca,
    ])
}

/// [B, 3, 3] rotation and [B, 3] translation -> [B, 4, 4] homogeneous [R | t].
fn homogeneous(r: &Tensor, t: &Tensor) -> Tensor {
    let b = r.size()[0];
    let top = Tensor::cat(&[r, &t.unsqueeze(2)], 2);
    let bottom = Tensor::from_slice(&[0.0f32, 0.0, 0.0, 1.0])
        .to_device(r.device())
        .to_kind(r.kind())
        .view([1, 1, 4])
        .expand([b, 1, 4], false);
    Tensor::cat(&[top, bottom], 1)
}

/// The pose net's 6-vector (channels 0–2 rotation, 3–5 translation) to the key→ref camera
/// transform M = T(t)·R, or with `invert` (Monodepth2's frame −1) M⁻¹ = Rᵀ·T(−t).
/// Shapes: [B, 6] -> [B, 4, 4].
pub fn transformation_from_parameters(v: &Tensor, param: PoseParameterization, invert: bool) -> Tensor {
    let rot = v.narrow(1, 0, 3);
    let t = v.narrow(1, 3, 3);
    let r = match param {
        PoseParameterization::Euler => euler_to_rotation(&rot),
        PoseParameterization::AxisAngle => axisangle_to_rotation(&rot),
    };
    if invert {
        let rt = r.transpose(1, 2);
        let t_inv = -rt.matmul(&t.unsqueeze(2)).squeeze_dim(2);
        homogeneous(&rt, &t_inv)
    } else {
        homogeneous(&r, &t)
    }
}

/// [B, 4] (fx, fy, cx, cy) -> K [B, 4, 4].
pub fn intrinsics_matrix(k: &Tensor) -> Tensor {
    let b = k.size()[0];
    let z = Tensor::zeros([b], (k.kind(), k.device()));
    let o = Tensor::ones([b], (k.kind(), k.device()));
    let (fx, fy, cx, cy) = (k.select(1, 0), k.select(1, 1), k.select(1, 2), k.select(1, 3));
    Tensor::stack(&[&fx, &z, &cx, &z, &z, &fy, &cy, &z, &z, &z, &o, &z, &z, &z, &z, &o], 1).view([b, 4, 4])
}

/// Back-projection X = D(p)·K⁻¹p, homogeneous. Shapes: depth [B, 1, H, W], K [B, 4, 4] ->
/// [B, 4, H·W].
pub fn backproject(depth: &Tensor, k: &Tensor) -> Tensor {
    let (b, h, w) = (depth.size()[0], depth.size()[2], depth.size()[3]);
    let opts = (depth.kind(), depth.device());
    let u = Tensor::arange(w, opts).view([1, w]).expand([h, w], false);
    let v = Tensor::arange(h, opts).view([h, 1]).expand([h, w], false);
    let pix = Tensor::stack(&[u, v, Tensor::ones([h, w], opts)], 0)
        .view([1, 3, h * w])
        .expand([b, 3, h * w], false);
    let k_inv = k.narrow(1, 0, 3).narrow(2, 0, 3).inverse();
    let rays = k_inv.matmul(&pix);
    let cam = rays * depth.view([b, 1, h * w]);
    Tensor::cat(&[cam, Tensor::ones([b, 1, h * w], opts)], 1)
}

/// Projection into the source view and normalization for sampling: X′ = (K·M)[:3]·X,
/// (u′, v′) = X′_xy / (X′_z + eps) (md4all: eps 0; Monodepth2: 1e-7), then align-corners-true
/// normalization. Shapes: points [B, 4, H·W], K, M [B, 4, 4] -> grid [B, H, W, 2] (x, y).
pub fn project(points: &Tensor, k: &Tensor, m: &Tensor, h: i64, w: i64, eps: f64) -> Tensor {
    let b = points.size()[0];
    let p = k.matmul(m).narrow(1, 0, 3);
    let cam = p.matmul(points);
    let z = cam.narrow(1, 2, 1) + eps;
    let uv = cam.narrow(1, 0, 2) / z;
    let scale = Tensor::from_slice(&[2.0 / (w - 1).max(1) as f32, 2.0 / (h - 1).max(1) as f32])
        .to_device(points.device())
        .to_kind(points.kind())
        .view([1, 2, 1]);
    let g = uv * scale - 1.0;
    g.view([b, 2, h, w]).permute([0, 2, 3, 1])
}

/// How far each key pixel moves to where [`project`] samples it in the source view, in pixels:
/// ‖(u′, v′) − (u, v)‖ with (u′, v′) the grid undone from its align-corners normalization.
/// Shapes: grid [B, H, W, 2] -> [B, H, W]. The optical flow the photometric loss has to explain
/// (docs/design/depth.md §2.2); a point behind the camera gives a non-finite or huge value.
pub fn flow_magnitude(grid: &Tensor) -> Tensor {
    let (h, w) = (grid.size()[1], grid.size()[2]);
    let opts = (grid.kind(), grid.device());
    let u = Tensor::arange(w, opts).view([1, 1, w]);
    let v = Tensor::arange(h, opts).view([1, h, 1]);
    let gx = grid.select(3, 0);
    let gy = grid.select(3, 1);
    let du = (gx + 1.0) * ((w - 1).max(1) as f64 / 2.0) - u;
    let dv = (gy + 1.0) * ((h - 1).max(1) as f64 / 2.0) - v;
    (du.square() + dv.square()).sqrt()
}

/// What a sample that projects outside the source image reads (docs/design/depth.md §1.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Padding {
    /// md4all: black.
    #[default]
    Zeros,
    /// Monodepth2: the edge colour.
    Border,
}

/// Bilinear sampling of `source` [B, C, H, W] at `grid` [B, H, W, 2], align corners true.
pub fn sample(source: &Tensor, grid: &Tensor, padding: Padding) -> Tensor {
    let code = match padding {
        Padding::Zeros => PADDING_ZEROS,
        Padding::Border => PADDING_BORDER,
    };
    source.grid_sampler(grid, BILINEAR, code, true)
}

/// Warps `source` into the key view given the key depth, K and the key→source transform M.
/// Shapes: source [B, C, H, W], depth [B, 1, H, W], K, M [B, 4, 4] -> [B, C, H, W].
pub fn warp(source: &Tensor, depth: &Tensor, k: &Tensor, m: &Tensor, padding: Padding, eps: f64) -> Tensor {
    warp_with_grid(source, depth, k, m, padding, eps).0
}

/// [`warp`], and the sampling grid it used ([`flow_magnitude`] turns it into pixels).
pub fn warp_with_grid(
    source: &Tensor,
    depth: &Tensor,
    k: &Tensor,
    m: &Tensor,
    padding: Padding,
    eps: f64,
) -> (Tensor, Tensor) {
    let (h, w) = (depth.size()[2], depth.size()[3]);
    let grid = project(&backproject(depth, k), k, m, h, w, eps);
    (sample(source, &grid, padding), grid)
}

/// The cosine between key → neighbour translations [B, 3] and the motion of a camera driving
/// forward along its optical axis [B]: seen from the key camera, the previous camera is behind it
/// (+z) and the next ahead (−z), so 1 is forward, 0 sideways and −1 backwards.
pub fn forward_cosine(t: &Tensor, previous: bool) -> Tensor {
    let sign = if previous { 1.0 } else { -1.0 };
    t.select(1, 2) * sign / t.norm_scalaropt_dim(2, [1i64].as_slice(), false).clamp_min(1e-12)
}

/// The rotation angle of each transform's rotation part, in degrees: acos((tr R − 1)/2).
/// Shapes: [B, 4, 4] (or [4, 4]) -> [B] (or []).
pub fn rotation_degrees(m: &Tensor) -> Tensor {
    let r = m.narrow(-2, 0, 3).narrow(-1, 0, 3);
    let trace = r.diagonal(0, -2, -1).sum_dim_intlist([-1i64].as_slice(), false, r.kind());
    ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos() * (180.0 / std::f64::consts::PI)
}

/// The median over finite values of [`flow_magnitude`] of `grid` (pixels; NaN if none is finite).
pub fn median_flow(grid: &Tensor) -> f64 {
    let f = flow_magnitude(&grid.detach()).reshape([-1]);
    let f = f.masked_select(&f.isfinite());
    if f.numel() == 0 {
        return f64::NAN;
    }
    f.median().double_value(&[])
}

/// Flip post-processing on inverse depth (docs/design/depth.md §5.1 step 2; Monodepth2
/// `batch_post_process_disparity`):
/// d_pp = m̂·d + m·d̂ + (1 − m − m̂)·½(d + d̂), with m(ξ) = 1 − clamp(20(ξ − 0.05), 0, 1) over the
/// column coordinate ξ ∈ [0, 1] and m̂ its mirror. `d_hat` is the prediction on the flipped
/// image, already flipped back. Shapes: [..., W] -> [..., W].
pub fn flip_post_process(d: &Tensor, d_hat: &Tensor) -> Tensor {
    let w = *d.size().last().expect("a width");
    let xi = Tensor::linspace(0.0, 1.0, w, (Kind::Float, d.device()));
    let m: Tensor = 1.0 - ((xi - 0.05) * 20.0).clamp(0.0, 1.0);
    let m_hat = m.flip([0]);
    let mean = (d + d_hat) * 0.5;
    &m_hat * d + &m * d_hat + (1.0 - &m - &m_hat) * mean
}
