//! The libtorch variant the setup step picks (scripts/torch-variant.sh, the Makefile): what
//! `MD4ALL_TORCH` says, else cu130 exactly when an NVIDIA driver is loaded; nothing is downloaded.
use std::path::Path;
use std::process::Command;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// `scripts/torch-variant.sh` with `MD4ALL_TORCH` (None: unset) and the driver file present or not.
fn variant(torch: Option<&str>, driver: bool) -> (bool, String, String) {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("version");
    if driver {
        std::fs::write(&file, "NVRM version: NVIDIA UNIX x86_64 Kernel Module  580.95.05\n").unwrap();
    }
    let mut c = Command::new(root().join("scripts/torch-variant.sh"));
    c.env("MD4ALL_DRIVER_FILE", &file).env_remove("MD4ALL_TORCH");
    if let Some(t) = torch {
        c.env("MD4ALL_TORCH", t);
    }
    let o = c.output().unwrap();
    let text = |b: &[u8]| String::from_utf8_lossy(b).trim().to_string();
    (o.status.success(), text(&o.stdout), text(&o.stderr))
}

#[test]
fn the_variant_follows_md4all_torch_then_the_driver() {
    let ok = |v: &str| (true, v.to_string(), String::new());
    assert_eq!(variant(None, false), ok("cpu"));
    assert_eq!(variant(None, true), ok("cu130"));
    assert_eq!(variant(Some("auto"), true), ok("cu130"));
    assert_eq!(variant(Some("cpu"), true), ok("cpu"), "MD4ALL_TORCH wins over the driver");
    assert_eq!(variant(Some("cu130"), false), ok("cu130"), "… and builds CUDA without one");
    let (success, out, err) = variant(Some("rocm"), false);
    assert!(!success && out.is_empty() && err.contains("MD4ALL_TORCH=rocm: use cpu, cu130 or auto"), "{err}");
}

#[test]
fn the_makefile_provisions_and_builds_the_chosen_variant() {
    let make = |torch: &str| {
        let o = Command::new("make")
            .args(["--no-print-directory", "-n", "build"])
            .current_dir(root())
            .env("MD4ALL_TORCH", torch)
            .env_remove("LIBTORCH")
            .env_remove("CARGO_TARGET_DIR")
            .env_remove("MAKEFLAGS")
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8(o.stdout).unwrap()
    };
    let cpu = make("cpu");
    assert!(cpu.starts_with("scripts/setup-libtorch.sh cpu\n"), "{cpu}");
    let cuda = make("cu130");
    // The Makefile's own LIBTORCH (the cache's cu130 root) is provisioned, not taken as the user's.
    assert!(cuda.starts_with("env -u LIBTORCH scripts/setup-libtorch.sh cu130\n"), "{cuda}");
    // The roots the two variants build against, side by side in one cache.
    let root_of = |v: &str| {
        let o = Command::new(root().join("scripts/setup-libtorch.sh"))
            .args(["--root", v])
            .env("MD4ALL_CACHE", "/cache")
            .output()
            .unwrap();
        String::from_utf8(o.stdout).unwrap().trim().to_string()
    };
    assert_eq!(root_of("cpu"), "/cache/libtorch-2.11.0-cpu");
    assert_eq!(root_of("cu130"), "/cache/libtorch-2.11.0-cu130/torch");
}
