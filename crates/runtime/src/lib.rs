//! Runtime glue shared by the md4all trainers (`forkgan`, `md4all-depth`) and tools.
//!
//! One implementation of everything both trainers need around libtorch:
//! - [`device`]: the CUDA start-up hook (a run-time `dlopen` of `libtorch_cuda.so`,
//!   docs/design/libtorch.md §5), `--device auto|cpu|cuda[:N]`, seeding and thread counts, and
//!   the `info` report;
//! - [`checkpoint`]: safetensors checkpoints with PyTorch-style names, atomic writes, and
//!   refusals that name what is wrong;
//! - [`optim`]: Adam and AdamW over tensors, whose moments are saved so a run resumes exactly;
//! - [`schedule`]: the learning-rate schedules of the references;
//! - [`run`]: run folders (`config.toml`, `metrics.jsonl`, TensorBoard events, samples);
//! - [`tensorboard`]: a small TensorBoard event writer and reader;
//! - [`images`]: tensor/image conversion and sample grids;
//! - [`logging`]: `tracing` output that cooperates with indicatif progress bars;
//! - [`cli`]: the arguments and subcommands every binary shares.
pub mod argv;
pub mod checkpoint;
pub mod cli;
pub mod device;
pub mod fsutil;
pub mod images;
pub mod logging;
pub mod optim;
pub mod run;
pub mod schedule;
pub mod tensorboard;
pub mod train_loop;

pub use checkpoint::{Checkpoint, CheckpointError};
pub use device::{DeviceSpec, RuntimeInfo};
pub use optim::{Adam, AdamConfig, GradScaler, ParamGroup};
pub use run::RunDir;
pub use schedule::LrSchedule;
