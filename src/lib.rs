//! Helpers for the end-to-end tests in `tests/`, which drive the toolkit's built binaries
//! (`forkgan`, `md4all-data`, `md4all-depth`) the way a user does.
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::SystemTime;

/// The newest modification time of the sources under `dir` (recursively).
fn newest_source(dir: &Path) -> Option<SystemTime> {
    let mut newest = None;
    for entry in std::fs::read_dir(dir).ok()?.flatten() {
        let path = entry.path();
        let t = if path.is_dir() {
            newest_source(&path)
        } else if path.extension().is_some_and(|e| e == "rs" || e == "toml") {
            entry.metadata().and_then(|m| m.modified()).ok()
        } else {
            None
        };
        newest = newest.max(t);
    }
    newest
}

/// The path of a workspace binary. Cargo builds another package's binaries only for that
/// package's own tests, so `make test` builds them first (`cargo build --workspace --bins`);
/// this refuses a missing binary, or one older than the crates' sources, rather than testing
/// stale code. Integration tests live in `target/<profile>/deps/`, the binaries one folder up.
pub fn bin_path(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe.parent().and_then(|d| d.parent()).expect("target/<profile>");
    let path = dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    let built = std::fs::metadata(&path).and_then(|m| m.modified()).unwrap_or_else(|_| {
        panic!("{} is not built: run `make test` (or `cargo build --workspace --bins` first)", path.display())
    });
    let crates = Path::new(env!("CARGO_MANIFEST_DIR")).join("crates");
    if let Some(source) = newest_source(&crates) {
        assert!(
            built >= source,
            "{} is older than the sources in {}: run `make test` (or `cargo build --workspace --bins` first)",
            path.display(),
            crates.display()
        );
    }
    path
}

/// A command for binary `name` with the library path cleared, as a user's shell would have it.
pub fn command(name: &str) -> Command {
    let mut c = Command::new(bin_path(name));
    c.env_remove("LD_LIBRARY_PATH");
    c
}

/// Runs `name args…` and returns its output.
pub fn run(name: &str, args: &[&str]) -> Output {
    command(name).args(args).output().unwrap_or_else(|e| panic!("cannot start {name}: {e}"))
}

/// Stdout of a run that must succeed; panics with stderr otherwise.
pub fn run_ok(name: &str, args: &[&str]) -> String {
    let out = run(name, args);
    assert!(
        out.status.success(),
        "{name} {args:?} failed ({}):\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("utf-8 stdout")
}
