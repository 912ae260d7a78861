//! `md4all-depth export`: the eval-mode depth net as TorchScript, through tracing, so a trained
//! model runs in Python (`torch.jit.load`) or C++ (`torch::jit::load`) without this toolkit.
//!
//! The exported `forward(rgb)` takes RGB in [0, 1], `[B, 3, H, W]` at the training size, applies
//! the day-clear input normalization the model was trained with, and returns the depth of
//! scale 0, `[B, 1, H, W]` in metres (TorchScript methods return a single value; the inverse
//! depth is its reciprocal).
use crate::model::LoadedDepthNet;
use crate::train::normalize_batch;
use md4all_dataset::Condition;
use std::path::Path;
use tch::{CModule, Kind, Tensor};

/// Traces the model at batch 1 and its training size.
pub fn trace(model: &LoadedDepthNet) -> anyhow::Result<CModule> {
    let (h, w) = (model.config.train.height as i64, model.config.train.width as i64);
    let normalization = model.config.train.input_normalization();
    let example = Tensor::rand([1, 3, h, w], (Kind::Float, model.vs.device()));
    let net = &model.net;
    let mut forward = |inputs: &[Tensor]| -> Vec<Tensor> {
        let b = inputs[0].size()[0] as usize;
        let x = normalize_batch(&inputs[0], &normalization, &vec![Condition::DayClear; b]);
        // AdaBins predicts at H/2: upsampled (bilinear, align corners) to the input size.
        let depth = net.disparity(&x).reciprocal().upsample_bilinear2d([h, w], true, None, None);
        vec![depth]
    };
    let module =
        tch::no_grad(|| CModule::create_by_tracing("Md4allDepth", "forward", &[example], &mut forward))?;
    Ok(module)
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
