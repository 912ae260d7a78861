//! What every binary shares on its command line: the runtime options, the `info` subcommand,
//! and the exit path (a one-line cause and a non-zero status on error).
use crate::device::{self, DeviceSpec, RuntimeInfo};
use clap::Args;

/// Options every device-using command takes.
#[derive(Debug, Clone, Args)]
pub struct RuntimeArgs {
    /// auto (CUDA when present), cpu, cuda or cuda:N.
    #[arg(long, default_value = "auto", global = true)]
    pub device: DeviceSpec,
    /// libtorch intra-op threads (default: libtorch's own choice).
    #[arg(long, global = true)]
    pub threads: Option<usize>,
    /// More log output (RUST_LOG overrides).
    #[arg(long, short, global = true)]
    pub verbose: bool,
}

/// `info`: the libtorch version, thread counts, whether CUDA loaded, and the devices.
#[derive(Debug, Clone, Args)]
pub struct InfoArgs {
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

impl RuntimeArgs {
    /// Logging, then the CUDA hook and thread count; call before anything touches a device.
    pub fn start(&self) -> &'static device::CudaLoad {
        crate::logging::init(self.verbose);
        device::startup(self.threads, None)
    }

    /// The device to run on, after [`RuntimeArgs::start`].
    pub fn device(&self) -> anyhow::Result<tch::Device> {
        Ok(self.device.resolve()?)
    }
}

/// Runs `info` for `binary`; it also resolves `--device`, so `info --device cuda` is the quick
/// check that a machine's GPU is usable.
pub fn info(runtime: &RuntimeArgs, binary: &str, args: &InfoArgs) -> anyhow::Result<()> {
    let device = runtime.device()?;
    let mut info = RuntimeInfo::gather(binary);
    info.device = format!("{device:?}");
    if args.json {
        println!("{}", serde_json::to_string_pretty(&info)?);
    } else {
        print!("{}", info.to_text());
    }
    Ok(())
}

/// The `main` of every binary: runs `body`, and on error prints `error: <cause chain>` on one
/// line and exits with status 1.
pub fn exit_on_error(body: impl FnOnce() -> anyhow::Result<()>) {
    if let Err(e) = body() {
        crate::logging::bars().clear().ok();
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
