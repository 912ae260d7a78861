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

/// Parses a size `HxW` (e.g. `320x576`).
pub fn parse_hw(s: &str) -> anyhow::Result<(u32, u32)> {
    use anyhow::Context;
    let (h, w) =
        s.split_once(['x', 'X']).with_context(|| format!("size '{s}': expected HxW, e.g. 320x576"))?;
    let h = h.trim().parse().with_context(|| format!("size '{s}': bad height"))?;
    let w = w.trim().parse().with_context(|| format!("size '{s}': bad width"))?;
    Ok((h, w))
}

/// A size `HxW` on a command line (`--size 320x576`), checked when the line is parsed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Size {
    pub height: u32,
    pub width: u32,
}

impl Size {
    /// `(height, width)`.
    pub fn hw(self) -> (u32, u32) {
        (self.height, self.width)
    }
}

impl std::str::FromStr for Size {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        let (height, width) = parse_hw(s)?;
        Ok(Self { height, width })
    }
}

impl std::fmt::Display for Size {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}", self.height, self.width)
    }
}

crate::serialize_as_display!(Size);
crate::deserialize_from_str!(Size);

/// One line for an error and its causes, `: `-joined; a cause already spelled out by the message
/// before it (library errors often include their source) is not repeated.
pub fn one_line(e: &anyhow::Error) -> String {
    let mut msg = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !msg.contains(&c) {
            msg.push_str(": ");
            msg.push_str(&c);
        }
    }
    msg.replace('\n', " ")
}

/// The `main` of every binary: runs `body`, and on error prints `error: <cause chain>` on one
/// line and exits with status 1.
pub fn exit_on_error(body: impl FnOnce() -> anyhow::Result<()>) {
    if let Err(e) = body() {
        crate::logging::bars().clear().ok();
        eprintln!("error: {}", one_line(&e));
        std::process::exit(1);
    }
}

#[cfg(test)]
mod tests {
    #[derive(Debug, thiserror::Error)]
    #[error("reading {path}: {source}")]
    struct Read {
        path: String,
        source: std::io::Error,
    }

    #[test]
    fn sizes_parse() {
        assert_eq!(super::parse_hw("320x576").unwrap(), (320, 576));
        assert_eq!(super::parse_hw(" 64 X 192").unwrap(), (64, 192));
        assert!(super::parse_hw("320").unwrap_err().to_string().contains("expected HxW"));
        assert!(super::parse_hw("ax5").is_err());
        let s: super::Size = " 64 X 192".parse().unwrap();
        assert_eq!((s.hw(), s.to_string()), ((64, 192), "64x192".to_string()));
    }

    #[test]
    fn one_line_drops_repeated_causes() {
        let inner = Read { path: "a.png".into(), source: std::io::Error::other("gone") };
        let e = anyhow::Error::new(inner).context("loading sample 3");
        assert_eq!(super::one_line(&e), "loading sample 3: reading a.png: gone");
    }
}
