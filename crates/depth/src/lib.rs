//! md4all depth estimation (Gasperini, Morbitzer et al., "Robust Monocular Depth Estimation
//! under Challenging Conditions", ICCV 2023): the scale-aware self-supervised baseline
//! (Monodepth2 + weak velocity supervision), md4all-AD and md4all-DD, evaluation per condition,
//! prediction and TorchScript export; and supervised AdaBins, with its md4all-AD variant. The
//! design, with every deliberate departure from the references, is `docs/design/depth.md`.
//!
//! - [`resnet`], [`decoder`]: the networks, with the reference parameter names;
//! - [`adabins`]: the supervised AdaBins network (encoder, `DecoderBN`, mini-ViT, bins);
//! - [`geometry`]: disparity to depth, poses, back-projection, projection, warping;
//! - [`losses`]: SSIM, photometric, min-reprojection, smoothness, velocity, distillation, SILog,
//!   bin-centre chamfer;
//! - [`config`]: the typed run configuration and its presets;
//! - [`model`]: the depth and pose nets, checkpoints, torchvision weights;
//! - [`md4all_checkpoint`]: md4all's released checkpoints, to and from this toolkit's;
//! - [`train`]: the trainer of every method (baseline, md4all-AD, md4all-DD, supervised);
//! - [`metrics`], [`eval`]: the evaluation protocol and its report;
//! - [`curve`]: a run's test metrics over its checkpoints, beside its training scalars;
//! - [`predict`]: `md4all-depth predict`, depth maps of a folder or manifest;
//! - [`export`]: `md4all-depth export`, the depth net as TorchScript;
//! - [`cli`]: the command line's argument structs (the pipeline builds its stages from them);
//! - [`picture`]: the README's comparison picture;
//! - [`bench`](mod@bench): `md4all-depth bench`, training throughput and memory.
pub mod adabins;
pub mod bench;
pub mod cli;
pub mod config;
pub mod curve;
pub mod decoder;
pub mod eval;
pub mod export;
pub mod flow;
pub mod geometry;
pub mod losses;
pub mod md4all_checkpoint;
pub mod metrics;
pub mod model;
pub mod picture;
pub mod predict;
pub mod resnet;
pub mod train;
