//! md4all datasets (design: `docs/design/data.md`). The binary `md4all-data` is a thin CLI over
//! this library.
//!
//! - [`manifest`]: the JSON Lines manifest, the one definition of a sample;
//! - [`condition`]: the six conditions and their names;
//! - [`depth_png`]: depth maps as 16-bit PNGs (depth·256, 0 = invalid);
//! - [`check`]: `md4all-data check`, a manifest validated line by line;
//! - [`synth`]: the synthetic world, its splits, oracle translations and manifests;
//! - [`translations`]: translation sets attached to the easy samples;
//! - [`mix`]: the easy/translated mixer (probability x);
//! - [`augment`]: decoding, crop, resize, intrinsics, colour jitter, noise, flip;
//! - [`pil`]: byte-exact emulation of md4all's 8-bit PIL jitter and noise;
//! - [`normalize`]: input normalization (dataset, daytime, image, ImageNet);
//! - [`stats`]: `md4all-data stats`, the daytime normalization statistics;
//! - [`rng`]: counter-based randomness, fixed by seed, epoch, sample and purpose;
//! - [`loader`]: parallel loading into `tch` batches;
//! - [`prepare`]: `md4all-data prepare`, a training set resized once to the network size;
//! - [`real`]: readers of nuScenes, Oxford RobotCar, BDD100K and plain folders;
//! - [`folder`]: plain folders of images as manifests of one condition;
//! - [`export`]: the synthetic world written in real datasets' on-disk formats (the readers'
//!   fixtures).
pub mod augment;
pub mod check;
pub mod cli;
pub mod condition;
pub mod depth_png;
pub mod export;
pub mod folder;
pub mod loader;
pub mod manifest;
pub mod merge;
pub mod mix;
pub mod normalize;
pub mod pil;
pub mod prepare;
pub mod real;
pub mod resample;
pub mod rng;
pub mod stats;
pub mod synth;
pub mod translations;

pub use condition::Condition;
pub use manifest::{Manifest, Sample};
