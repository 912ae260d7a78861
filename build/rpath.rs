//! Build script shared by every package that builds a binary, test or example on libtorch.
//!
//! torch-sys's own `-Wl,-rpath` reaches only its C++ shim, and `rustc-link-arg` only reaches the
//! targets of the package that emits it, so each such package runs this script
//! (docs/design/libtorch.md §4). It records the canonical libtorch `lib/` as a RUNPATH, so the
//! binaries start without `LD_LIBRARY_PATH` on the build machine, while an `LD_LIBRARY_PATH` set on
//! another machine (a GPU box with its own libtorch 2.11) still wins. It deliberately does *not*
//! add `--no-as-needed -ltorch`: CUDA is loaded at run time instead (`md4all_runtime::device`).
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let target_os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        let lib = std::fs::canonicalize(&lib).unwrap_or_else(|_| lib.into());
        if target_os == "linux" {
            println!("cargo:rustc-link-arg=-Wl,--enable-new-dtags");
            println!("cargo:rustc-link-arg=-Wl,-rpath={}", lib.display());
        } else if target_os == "macos" {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
        }
    }
}
