//! `md4all`: the toolkit's front door. `md4all pipeline FILE` runs a whole pipeline file
//! (`pipelines/demo.toml` is `make demo`); the three tools it drives are `md4all-data`, `forkgan`
//! and `md4all-depth`.
mod pipeline;

use clap::{Parser, Subcommand};
use pipeline::Pipeline;
use std::path::PathBuf;

/// md4all: robust monocular depth at night and in rain, fog and snow.
#[derive(Debug, Parser)]
#[command(name = "md4all", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run a whole pipeline file: data, ForkGAN translators and translations, depth runs,
    /// evaluation, tables and the picture (each stage skips finished work).
    Pipeline {
        /// The pipeline file (pipelines/demo.toml is `make demo`; the format: pipelines/README.md).
        file: PathBuf,
        /// Print every stage's command line without running any (after checking that the
        /// file's inputs exist).
        #[arg(long)]
        dry_run: bool,
        /// Files laid over FILE in order (tables merged key by key, `[[depth]]` and
        /// `[[manifest]]` entries by name): e.g. a recipe's tiny settings for a fixture run.
        #[arg(long = "with", value_name = "OVERRIDES")]
        overrides: Vec<PathBuf>,
        /// libtorch intra-op threads of every stage (each tool's `--threads`; default:
        /// libtorch's own choice). Float reductions depend on it, as on the CPU.
        #[arg(long)]
        threads: Option<usize>,
    },
}

fn main() {
    let args = Cli::parse();
    md4all_runtime::cli::exit_on_error(|| {
        md4all_runtime::logging::init(false);
        match &args.command {
            Command::Pipeline { file, dry_run, overrides, threads } => {
                let p = Pipeline::read_with(file, overrides)?;
                if *dry_run {
                    print!("{}", pipeline::dry_run(&p)?);
                } else {
                    println!("{}", pipeline::execute(&p, *threads)?);
                }
                Ok(())
            }
        }
    });
}
