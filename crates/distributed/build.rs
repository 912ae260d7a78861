//! Compiles the c10d shim (`csrc/shim.cpp`) against the libtorch that torch-sys found, and records
//! that libtorch's `lib/` as a RUNPATH like `build/rpath.rs` does for the other crates.
//!
//! The flags follow torch-sys's own build of `torch_api.cpp` (C++17, the CXX11 ABI that the
//! libtorch 2.11 binaries use, glog's export macro), so that the shim and libtorch agree on the
//! layout of `std::string` and friends. On top of that, `USE_C10D_GLOO` switches on the Gloo
//! declarations in `ProcessGroupGloo.hpp`, and `GLOO_STORE_HAS_STORE_V2` matches how PyTorch builds
//! it (the library carries `GlooStore::has_v2_support`).
use std::env;
use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=csrc/shim.cpp");
    println!("cargo:rerun-if-changed=csrc/shim.h");
    println!("cargo:rerun-if-changed=third_party/gloo");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=LIBTORCH_INCLUDE");
    println!("cargo:rerun-if-env-changed=LIBTORCH_CXX11_ABI");

    let lib = env::var("DEP_TCH_LIBTORCH_LIB")
        .map(PathBuf::from)
        .expect("torch-sys did not export DEP_TCH_LIBTORCH_LIB (is torch-sys a direct dependency?)");
    let lib = std::fs::canonicalize(&lib).unwrap_or(lib);
    // Same precedence as torch-sys: LIBTORCH_INCLUDE, then LIBTORCH, then the lib dir's parent.
    let root = env::var("LIBTORCH_INCLUDE")
        .or_else(|_| env::var("LIBTORCH"))
        .map(PathBuf::from)
        .unwrap_or_else(|_| lib.parent().expect("libtorch lib dir has a parent").to_path_buf());
    let include = root.join("include");
    let abi = env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".to_owned());

    let mut build = cc::Build::new();
    build
        .cpp(true)
        .pic(true)
        .warnings(false)
        .include("csrc")
        .include("third_party/gloo")
        .include(&include)
        .include(include.join("torch/csrc/api/include"))
        .flag("-std=c++17")
        .flag(format!("-D_GLIBCXX_USE_CXX11_ABI={abi}"))
        .define("GLOG_USE_GLOG_EXPORT", None)
        .define("USE_C10D_GLOO", None)
        .define("GLOO_STORE_HAS_STORE_V2", None)
        .file("csrc/shim.cpp");
    if env::var_os("CARGO_FEATURE_NCCL").is_some() {
        // ProcessGroupNCCL.hpp is guarded by USE_C10D_NCCL and pulls in nccl.h and the CUDA
        // runtime headers, which a CUDA libtorch does not ship: point CUDA_HOME (or the default
        // /usr/local/cuda) at a toolkit whose NCCL matches the one libtorch was built with.
        let cuda = env::var("CUDA_HOME").unwrap_or_else(|_| "/usr/local/cuda".to_owned());
        println!("cargo:rerun-if-env-changed=CUDA_HOME");
        build
            .define("USE_C10D_NCCL", None)
            .define("MD4ALL_DIST_WITH_NCCL", None)
            .include(PathBuf::from(&cuda).join("include"));
    }
    build.compile("md4all_dist_shim");

    println!("cargo:rustc-link-search=native={}", lib.display());
    // The shim's c10d symbols live in libtorch_cpu (Gloo, TCPStore) and libtorch_cuda (NCCL);
    // listing them after the static shim keeps the link order right under --as-needed.
    println!("cargo:rustc-link-lib=dylib=torch_cpu");
    println!("cargo:rustc-link-lib=dylib=c10");
    if env::var_os("CARGO_FEATURE_NCCL").is_some() {
        println!("cargo:rustc-link-lib=dylib=torch_cuda");
    }

    // RUNPATH, as in build/rpath.rs: binaries start without LD_LIBRARY_PATH here, while an
    // LD_LIBRARY_PATH set on another machine still wins.
    let target_os = env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    if target_os == "linux" {
        println!("cargo:rustc-link-arg=-Wl,--enable-new-dtags");
        println!("cargo:rustc-link-arg=-Wl,-rpath={}", lib.display());
    } else if target_os == "macos" {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    }
}
