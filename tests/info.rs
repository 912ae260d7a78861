//! Every binary starts without LD_LIBRARY_PATH, reports libtorch 2.11.0, and on this CPU machine
//! says CUDA is absent; asking for CUDA anyway is a clear error with a non-zero exit.
use md4all::{run, run_ok};

const BINARIES: [&str; 3] = ["forkgan", "md4all-data", "md4all-depth"];

#[test]
fn info_json_reports_libtorch_and_cpu() {
    for bin in BINARIES {
        let out = run_ok(bin, &["info", "--json"]);
        let v: serde_json::Value = serde_json::from_str(&out).unwrap_or_else(|e| panic!("{bin}: {e}: {out}"));
        assert_eq!(v["binary"], bin);
        assert!(v["libtorch"].as_str().unwrap().starts_with("2.11.0"), "{bin}: {out}");
        assert_eq!(v["libtorch_built_against"], "2.11.0");
        assert!(v["torch_threads"].as_i64().unwrap() >= 1);
        if !cfg!(feature = "cuda-tests") {
            assert_eq!(v["cuda"], false, "{bin}: {out}");
            assert_eq!(v["device"], "Cpu");
        }
    }
}

#[test]
fn info_text_is_readable() {
    let out = run_ok("forkgan", &["info"]);
    assert!(out.contains("libtorch               2.11.0"), "{out}");
    assert!(out.contains("cuda"), "{out}");
}

#[test]
#[cfg_attr(feature = "cuda-tests", ignore = "this machine has CUDA")]
fn device_cuda_without_cuda_is_a_clear_error() {
    let out = run("md4all-depth", &["info", "--device", "cuda"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.starts_with("error: --device cuda:0 needs CUDA"), "{err}");
    assert!(err.contains("libtorch_cuda.so") && err.contains("LD_LIBRARY_PATH"), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one-line cause: {err}");

    let out = run("forkgan", &["info", "--device", "tpu"]);
    assert_eq!(out.status.code(), Some(2), "clap rejects a bad --device");
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown device 'tpu'"));
}

#[test]
fn forkgan_info_prints_parameter_counts() {
    let out = run_ok("forkgan", &["info", "--model", "--preset", "md4all"]);
    assert!(out.contains("netG_A.model_enc") && out.contains("6276288"), "{out}");
    assert!(out.contains("netDC") && out.contains("1032833"), "{out}");
}
