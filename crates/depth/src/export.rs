//! `md4all-depth export`: the eval-mode depth net as TorchScript, through tracing, so a trained
//! model runs in Python (`torch.jit.load`) or C++ (`torch::jit::load`) without this toolkit.
//!
//! The exported module's `forward(rgb, night)`:
//! - `rgb`: RGB in [0, 1], `[B, 3, H, W]`;
//! - `night`: `[B]`, 1 for a night image and 0 for a day image: which of md4all's daytime
//!   statistics normalize it (a model normalized by the dataset statistics or per image ignores
//!   it);
//! - returns `[B, 2, H, W]`: channel 0 the depth in metres, channel 1 its inverse, the scaled
//!   disparity md4all calls `disp` (one tensor: a TorchScript method returns one value, and
//!   tracing through libtorch's C++ API cannot build a tuple).
//!
//! The Monodepth2 nets of the self-supervised methods run at any H and W that are multiples of
//! 32 (traced at the training size; every upsampling is by a scale factor); AdaBins runs at its
//! training size only (its transformer is traced with that size's patch count).
use crate::model::LoadedDepthNet;
use md4all_dataset::normalize::Normalization;
use md4all_dataset::Condition;
use std::path::Path;
use tch::{CModule, Kind, Tensor};

/// The input normalization with the day/night choice as a tensor `night` [B] (1 = night).
fn normalize(x: &Tensor, night: &Tensor, normalization: &Normalization) -> Tensor {
    match normalization {
        Normalization::Daytime { stats } => {
            let (d, n) = (stats.day, stats.night);
            let night = night.to_kind(Kind::Float).view([-1, 1, 1, 1]);
            let mean = &night * (n.mean - d.mean) + d.mean;
            let std = &night * (n.std - d.std) + d.std;
            (x - mean) / std
        }
        other => {
            let b = x.size()[0] as usize;
            other.apply_batch(x, &vec![Condition::DayClear; b])
        }
    }
}

/// Traces the model at batch 1 and its training size.
pub fn trace(model: &LoadedDepthNet) -> anyhow::Result<CModule> {
    let (h, w) = (model.config.train.height as i64, model.config.train.width as i64);
    let normalization = model.config.train.input_normalization();
    let device = model.vs.device();
    let example =
        [Tensor::rand([1, 3, h, w], (Kind::Float, device)), Tensor::zeros([1], (Kind::Float, device))];
    let net = &model.net;
    let mut forward = |inputs: &[Tensor]| -> Vec<Tensor> {
        let x = normalize(&inputs[0], &inputs[1], &normalization);
        let mut disparity = net.disparity(&x);
        if net.monodepth().is_none() {
            // AdaBins predicts at H/2: upsampled (bilinear, align corners) to the input size.
            disparity =
                disparity.reciprocal().upsample_bilinear2d_vec(None::<&[i64]>, true, [2.0, 2.0].as_slice());
            disparity = disparity.reciprocal();
        }
        vec![Tensor::cat(&[disparity.reciprocal(), disparity], 1)]
    };
    let module =
        tch::no_grad(|| CModule::create_by_tracing("Md4allDepth", "forward", &example, &mut forward))?;
    Ok(module)
}

/// Runs an exported module: (depth, disparity) `[B, 1, H, W]` each of `rgb` with `night` [B].
pub fn run(module: &CModule, rgb: &Tensor, night: &Tensor) -> anyhow::Result<(Tensor, Tensor)> {
    let out = module.forward_ts(&[rgb, night])?;
    Ok((out.narrow(1, 0, 1), out.narrow(1, 1, 1)))
}

/// Traces and saves to `out` (a `.pt` TorchScript archive).
pub fn export(model: &LoadedDepthNet, out: &Path) -> anyhow::Result<()> {
    let module = trace(model)?;
    if let Some(d) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d)?;
    }
    let tmp = out.with_extension("pt.partial");
    module.save(&tmp)?;
    std::fs::rename(&tmp, out)?;
    Ok(())
}
