//! md4all datasets: the manifest, the synthetic world, and (later) the easy/translated mixer and
//! loaders. The binary `md4all-data` is a thin CLI over this library.
pub mod check;
pub mod condition;
pub mod depth_png;
pub mod manifest;
pub mod synth;

pub use condition::Condition;
pub use manifest::{Manifest, Sample};
