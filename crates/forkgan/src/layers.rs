//! Building blocks of the `official` preset (the TF original, docs/design/forkgan.md §1.1, §2.3,
//! §2.4): plain convs without bias and their transposed form, TF's affine instance norm, TF "SAME"
//! padding, and the truncated-normal init. Parameter names follow PyTorch (`weight`, `bias`).
use crate::config::WeightInit;
use tch::nn::{self, Init};
use tch::Tensor;

/// σ of every conv init in both references.
pub const INIT_STD: f64 = 0.02;

/// erf(2/√2): the mass of N(0, 1) within ±2σ, so that u ~ U(−ERF_2, ERF_2) maps through
/// √2·erfinv(u) onto N(0, 1) truncated at ±2 (PyTorch's `trunc_normal_` construction).
const ERF_2: f64 = 0.954_499_736_103_641_6;

/// A conv weight of `dims` under `init`: N(0, 0.02), or N(0, 0.02) truncated at 2σ as TF's
/// `truncated_normal_initializer` (which redraws outside 2σ; the inverse-CDF draw has the same law).
pub fn weight(p: &nn::Path, dims: &[i64], init: WeightInit) -> Tensor {
    let w = p.var("weight", dims, Init::Randn { mean: 0.0, stdev: INIT_STD });
    reinit(&w, init);
    w
}

/// Redraws a weight made with N(0, 0.02) under `init` (nothing to do for `Normal`), e.g. the
/// weight of a `tch::nn::conv2d` with a bias.
pub fn reinit(w: &Tensor, init: WeightInit) {
    if init == WeightInit::TruncatedNormal {
        let draw = (w.empty_like().uniform_(-ERF_2, ERF_2).erfinv() * (INIT_STD * std::f64::consts::SQRT_2))
            .clamp(-2.0 * INIT_STD, 2.0 * INIT_STD);
        tch::no_grad(|| w.shallow_clone().copy_(&draw));
    }
}

/// TF's "SAME" padding of one side of length `n` for kernel `k`, stride `s`: the output has
/// ⌈n/s⌉ entries, and the odd pixel of padding goes after (4×4 s1: 1 before, 2 after).
pub fn same_padding(n: i64, k: i64, s: i64) -> (i64, i64) {
    let out = (n + s - 1) / s;
    let total = ((out - 1) * s + k - n).max(0);
    (total / 2, total - total / 2)
}

/// TF's `instance_norm`: per-sample, per-channel standardization (ε 1e-5) with a learnable
/// scale `weight` (init N(1, 0.02)) and offset `bias` (init 0), PyTorch's affine names.
#[derive(Debug)]
pub struct InstanceNorm {
    weight: Tensor,
    bias: Tensor,
}

impl InstanceNorm {
    pub fn new(p: &nn::Path, channels: i64) -> Self {
        Self {
            weight: p.var("weight", &[channels], Init::Randn { mean: 1.0, stdev: INIT_STD }),
            bias: p.var("bias", &[channels], Init::Const(0.0)),
        }
    }

    /// Shapes: [B, C, H, W] -> [B, C, H, W].
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.instance_norm(
            Some(&self.weight),
            Some(&self.bias),
            None::<&Tensor>,
            None::<&Tensor>,
            true,
            0.1,
            1e-5,
            false,
        )
    }
}

/// How a [`Conv`] pads its input.
#[derive(Debug, Clone, Copy)]
pub enum Padding {
    /// Zeros on every side, inside the conv.
    Zeros(i64),
    /// TF "SAME" (zeros, the odd pixel after), computed per input size.
    Same,
    /// None (the caller pads, e.g. reflect).
    Valid,
}

/// A convolution without bias (TF's `conv2d`, `dilated_conv2d`), weight [C_out, C_in, k, k].
#[derive(Debug)]
pub struct Conv {
    weight: Tensor,
    k: i64,
    stride: i64,
    dilation: i64,
    padding: Padding,
}

impl Conv {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        p: &nn::Path,
        c_in: i64,
        c_out: i64,
        k: i64,
        stride: i64,
        dilation: i64,
        padding: Padding,
        init: WeightInit,
    ) -> Self {
        Self { weight: weight(p, &[c_out, c_in, k, k], init), k, stride, dilation, padding }
    }

    /// The same conv with its weight set to zero (a residual branch that starts silent).
    pub fn zeroed(self) -> Self {
        tch::no_grad(|| {
            let _ = self.weight.shallow_clone().zero_();
        });
        self
    }

    /// Shapes: [B, C_in, H, W] -> [B, C_out, H', W'] (⌈H/s⌉ × ⌈W/s⌉ under `Same`).
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let (x, pad) = match self.padding {
            Padding::Zeros(p) => (x.shallow_clone(), p),
            Padding::Valid => (x.shallow_clone(), 0),
            Padding::Same => {
                let span = self.dilation * (self.k - 1) + 1;
                let (t, b) = same_padding(x.size()[2], span, self.stride);
                let (l, r) = same_padding(x.size()[3], span, self.stride);
                (x.constant_pad_nd([l, r, t, b]), 0)
            }
        };
        x.conv2d(&self.weight, None::<Tensor>, self.stride, pad, self.dilation, 1)
    }
}

/// TF's `deconv2d` with k 3, s 2, "SAME" as PyTorch's ConvTranspose2d(padding 1,
/// output_padding 1): exactly doubles each side. No bias; weight [C_in, C_out, 3, 3].
#[derive(Debug)]
pub struct ConvTranspose {
    weight: Tensor,
}

impl ConvTranspose {
    pub fn new(p: &nn::Path, c_in: i64, c_out: i64, init: WeightInit) -> Self {
        Self { weight: weight(p, &[c_in, c_out, 3, 3], init) }
    }

    /// Shapes: [B, C_in, H, W] -> [B, C_out, 2H, 2W].
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.conv_transpose2d(&self.weight, None::<Tensor>, 2, 1, 1, 1, 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::VarStore;
    use tch::{Device, Kind};

    #[test]
    fn same_padding_matches_tf() {
        // 4×4 s1: 1 before, 2 after; 4×4 s2 on even sides: 1 and 1; on 5: out 3, total 3.
        assert_eq!(same_padding(16, 4, 1), (1, 2));
        assert_eq!(same_padding(16, 4, 2), (1, 1));
        assert_eq!(same_padding(5, 4, 2), (1, 2));
        assert_eq!(same_padding(7, 3, 2), (1, 1));
    }

    #[test]
    fn truncated_init_stays_within_two_sigma_with_the_right_spread() {
        tch::manual_seed(0);
        let vs = VarStore::new(Device::Cpu);
        let w = weight(&vs.root(), &[256, 64, 3, 3], WeightInit::TruncatedNormal);
        let max = w.abs().max().double_value(&[]);
        assert!(max <= 2.0 * INIT_STD + 1e-9 && max > 1.9 * INIT_STD, "max |w| {max}");
        // The std of N(0, 1) truncated at ±2 is 0.8796.
        let std = w.std(true).double_value(&[]);
        assert!((std / INIT_STD - 0.8796).abs() < 0.01, "std {std}");
        assert!(w.mean(Kind::Float).double_value(&[]).abs() < 1e-3 * INIT_STD * 10.0);
    }

    #[test]
    fn instance_norm_standardizes_then_scales_and_offsets() {
        tch::manual_seed(0);
        let vs = VarStore::new(Device::Cpu);
        let n = InstanceNorm::new(&vs.root(), 2);
        tch::no_grad(|| {
            n.weight.shallow_clone().copy_(&Tensor::from_slice(&[2.0f32, 1.0]));
            n.bias.shallow_clone().copy_(&Tensor::from_slice(&[0.5f32, -1.0]));
        });
        // Channel 0: [1, 3] → mean 2, var 1 → ±1/√(1 + 1e-5), ×2 + 0.5.
        let x = Tensor::from_slice(&[1.0f32, 3.0, 5.0, 5.0]).view([1, 2, 1, 2]);
        let y = Vec::<f32>::try_from(n.forward(&x).flatten(0, -1)).unwrap();
        let a = 1.0 / (1.0f32 + 1e-5).sqrt();
        for (got, want) in y.iter().zip([0.5 - 2.0 * a, 0.5 + 2.0 * a, -1.0, -1.0]) {
            // (libtorch's one-pass moments leave ~3e-5 of rounding on the constant channel)
            assert!((got - want).abs() < 1e-4, "{y:?}");
        }
    }
}
