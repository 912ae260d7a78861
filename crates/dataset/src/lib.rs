//! md4all datasets: the manifest, the synthetic world, and (later) the easy/translated mixer and
//! loaders. The binary `md4all-data` is a thin CLI over this library.
pub mod augment;
pub mod check;
pub mod condition;
pub mod depth_png;
pub mod export;
pub mod folder;
pub mod loader;
pub mod manifest;
pub mod mix;
pub mod normalize;
pub mod pil;
pub mod real;
pub mod rng;
pub mod stats;
pub mod synth;
pub mod translations;

pub use condition::Condition;
pub use manifest::{Manifest, Sample};
