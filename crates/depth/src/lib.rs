//! md4all depth estimation (Gasperini, Morbitzer et al., "Robust Monocular Depth Estimation
//! under Challenging Conditions", ICCV 2023): the scale-aware self-supervised baseline
//! (Monodepth2 + weak velocity supervision), md4all-AD and md4all-DD, evaluation per condition,
//! prediction and TorchScript export. The spec is `shared/spec/depth.md`.
//!
//! - [`resnet`], [`decoder`]: the networks, with the reference parameter names;
//! - [`geometry`]: disparity to depth, poses, back-projection, projection, warping;
//! - [`losses`]: SSIM, photometric, min-reprojection, smoothness, velocity, distillation;
//! - [`config`]: the typed run configuration and its presets;
//! - [`model`]: the depth and pose nets, checkpoints, torchvision weights;
//! - [`md4all_checkpoint`]: md4all's released checkpoints, to and from this toolkit's;
//! - [`train`]: the trainer of all three methods;
//! - [`metrics`], [`eval`]: the evaluation protocol and its report.
pub mod adabins;
pub mod bench;
pub mod config;
pub mod decoder;
pub mod eval;
pub mod export;
pub mod geometry;
pub mod losses;
pub mod md4all_checkpoint;
pub mod metrics;
pub mod model;
pub mod picture;
pub mod pipeline;
pub mod predict;
pub mod resnet;
pub mod train;
