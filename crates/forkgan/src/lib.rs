//! ForkGAN (Zheng et al., "ForkGAN: Seeing into the Rainy Night", ECCV 2020) for md4all: the
//! day→adverse translators whose outputs md4all-AD and md4all-DD train on. The design is
//! described in `docs/design/forkgan.md`; this crate implements its two presets, `md4all` (the
//! PyTorch port's architecture and losses, with the departures listed in its §10) and `official`
//! (the TF original), chosen field by field in [`ForkGanConfig`].
pub mod bench;
pub mod cli;
pub mod config;
pub mod discriminator;
pub mod eval;
pub mod generator;
pub mod layers;
pub mod losses;
pub mod model;
pub mod pool;
pub mod train;
pub mod translate;

pub use config::ForkGanConfig;
