//! Every binary starts without LD_LIBRARY_PATH, reports libtorch 2.11.0 and its variant, and on a
//! machine without a GPU says why CUDA is absent (no libtorch_cuda.so in the cpu variant, no
//! driver in the cu130 one); asking for CUDA anyway is a clear error with a non-zero exit.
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
            // Built against the cpu variant, libtorch_cuda.so is absent; against cu130 (on a
            // machine without a driver, `MD4ALL_TORCH=cu130 make test`) it loads and the driver
            // is what is missing.
            match v["libtorch_variant"].as_str().unwrap() {
                "cpu" => {
                    assert!(v["cuda_library"].is_null(), "{bin}: {out}");
                    assert!(v["cuda_reason"].as_str().unwrap().contains("libtorch_cuda.so"), "{bin}: {out}");
                }
                "cu130" => {
                    assert!(
                        v["cuda_library"].as_str().unwrap().ends_with("libtorch_cuda.so"),
                        "{bin}: {out}"
                    );
                    let why = v["cuda_unavailable"].as_str().unwrap();
                    assert!(why.contains("no NVIDIA driver") && why.contains("libcuda.so.1"), "{bin}: {out}");
                }
                other => panic!("{bin}: libtorch variant {other}: {out}"),
            }
        }
    }
}

/// The variant the binaries were built against (info --json).
fn variant() -> String {
    let v: serde_json::Value = serde_json::from_str(&run_ok("md4all-depth", &["info", "--json"])).unwrap();
    v["libtorch_variant"].as_str().unwrap().to_string()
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
    if variant() == "cpu" {
        assert!(err.starts_with("error: --device cuda:0 needs CUDA"), "{err}");
        assert!(err.contains("libtorch_cuda.so") && err.contains("MD4ALL_TORCH=cu130"), "{err}");
    } else {
        let want = "error: --device cuda:0: libtorch's CUDA backend loaded, but there is no NVIDIA driver";
        assert!(err.starts_with(want) && err.contains("libcuda.so.1"), "{err}");
    }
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
