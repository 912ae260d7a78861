//! `md4all-depth`: argument parsing and wiring only; the work is in the library.
use clap::{Parser, Subcommand};
use md4all_runtime::cli::{self, InfoArgs, RuntimeArgs};

/// md4all depth: baseline, md4all-AD, md4all-DD and supervised training, evaluation per condition.
#[derive(Debug, Parser)]
#[command(name = "md4all-depth", version, about)]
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
            Command::Info(a) => cli::info(&args.runtime, "md4all-depth", a),
        }
    });
}
