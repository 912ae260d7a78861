//! Helpers for the end-to-end tests in `tests/`, which drive the toolkit's built binaries
//! (`md4all`, `forkgan`, `md4all-data`, `md4all-depth`) the way a user does. The `md4all`
//! binary itself (`md4all pipeline FILE`) is `src/main.rs` with `src/pipeline.rs`.
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::SystemTime;

/// The sources a binary was built from, as cargo's dep-info file beside it lists them
/// (`target/<profile>/<name>.d`: `binary: src1 src2 …`, spaces in paths escaped by `\`).
fn dep_info_sources(dep_info: &Path) -> Vec<PathBuf> {
    let Ok(text) = std::fs::read_to_string(dep_info) else { return Vec::new() };
    let Some((_, deps)) = text.lines().next().and_then(|l| l.split_once(": ")) else { return Vec::new() };
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut chars = deps.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '\\' if chars.peek() == Some(&' ') => cur.push(chars.next().unwrap()),
            ' ' => out.extend((!cur.is_empty()).then(|| PathBuf::from(std::mem::take(&mut cur)))),
            c => cur.push(c),
        }
    }
    out.extend((!cur.is_empty()).then(|| PathBuf::from(cur)));
    out
}

/// The path of a workspace binary. Cargo builds another package's binaries only for that
/// package's own tests, so `make test` builds them first (`cargo build --workspace --bins`);
/// this refuses a missing binary, or one older than any source it was built from (per cargo's
/// dep-info), rather than testing stale code. Integration tests live in
/// `target/<profile>/deps/`, the binaries one folder up.
pub fn bin_path(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe.parent().and_then(|d| d.parent()).expect("target/<profile>");
    let path = dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    let built = std::fs::metadata(&path).and_then(|m| m.modified()).unwrap_or_else(|_| {
        panic!("{} is not built: run `make test` (or `cargo build --workspace --bins` first)", path.display())
    });
    for source in dep_info_sources(&dir.join(format!("{name}.d"))) {
        let changed = std::fs::metadata(&source).and_then(|m| m.modified()).unwrap_or(SystemTime::UNIX_EPOCH);
        assert!(
            changed <= built,
            "{} is older than its source {}: run `make test` (or `cargo build --workspace --bins` first)",
            path.display(),
            source.display()
        );
    }
    path
}

/// A command for binary `name` with the library path cleared, as a user's shell would have it
/// (the binaries find libtorch through their rpath). With `cuda-tests` it is kept: on a GPU
/// machine the binaries find that machine's CUDA libtorch only through `LD_LIBRARY_PATH`
/// (benches/gpu_check.sh sets it; docs/design/libtorch.md §6).
///
/// The tests run side by side, each starting binaries with libtorch's OpenMP pool, so the cores
/// are oversubscribed; OpenMP threads that spin while they wait then take the cores from the
/// threads with work (two recipe runs side by side on 2 cores: 26.7 s, with passive waiting
/// 14.4 s; one alone: 12–13 s either way). Waiting passively changes no result.
pub fn command(name: &str) -> Command {
    let mut c = Command::new(bin_path(name));
    c.env("OMP_WAIT_POLICY", "PASSIVE");
    if !cfg!(feature = "cuda-tests") {
        c.env_remove("LD_LIBRARY_PATH");
    }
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
