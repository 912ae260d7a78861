//! `forkgan`: argument parsing and wiring only; the work is in the library.
use clap::{Parser, Subcommand};
use md4all_runtime::cli::{self, InfoArgs, RuntimeArgs};

/// ForkGAN translators from day-clear to night, rain, fog and snow (md4all).
#[derive(Debug, Parser)]
#[command(name = "forkgan", version, about)]
struct Cli {
    #[command(flatten)]
    runtime: RuntimeArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The libtorch version, thread counts, whether CUDA loaded, and the devices.
    Info(InfoArgs),
}

fn main() {
    let args = Cli::parse();
    cli::exit_on_error(|| {
        args.runtime.start();
        match &args.command {
            Command::Info(a) => cli::info(&args.runtime, "forkgan", a),
        }
    });
}
