//! Device choice and the CUDA start-up hook (docs/design/libtorch.md §5).
//!
//! libtorch registers its CUDA backend from static initialisers in `libtorch_cuda.so`. Rust code
//! never calls a symbol of that library, so a linker with `--as-needed` (the Debian/Ubuntu
//! default) drops it and `tch::Cuda::is_available()` says false
//! (<https://github.com/LaurentMazare/tch-rs/issues/177>). Linking it with `--no-as-needed`
//! would make every start-up need the whole CUDA stack; loading it at run time does not.
//!
//! Our binaries are linked against a CPU-only libtorch `lib/` and carry no `DT_NEEDED` entry for
//! `libtorch_cuda.so`. So every binary calls [`startup`] first: it `dlopen`s `libtorch_cuda.so`
//! from the libtorch it runs against and keeps it loaded, which registers libtorch's CUDA backend.
//! The same binary then sees the GPU on a machine whose libtorch 2.11 has CUDA.
use serde::Serialize;
use std::ffi::{CStr, CString};
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::OnceLock;

/// The libtorch version this build was checked against by torch-sys.
pub const LIBTORCH_BUILD_VERSION: &str = "2.11.0";

/// What the start-up hook achieved.
#[derive(Debug, Clone, Serialize)]
pub struct CudaLoad {
    /// `libtorch_cuda.so` is loaded and its CUDA backend registered.
    pub loaded: bool,
    /// Which file was loaded.
    pub library: Option<String>,
    /// Why loading failed (every attempt, `; `-joined).
    pub reason: Option<String>,
}

static CUDA_LOAD: OnceLock<CudaLoad> = OnceLock::new();

/// The folder holding the `libtorch_cpu.so` this process has mapped (from `/proc/self/maps`).
pub fn libtorch_lib_dir() -> Option<PathBuf> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    maps.lines()
        .filter_map(|line| line.split_whitespace().nth(5))
        .find(|p| p.ends_with("/libtorch_cpu.so"))
        .and_then(|p| Path::new(p).parent().map(Path::to_path_buf))
}

fn dlopen_global(name: &str) -> Result<(), String> {
    let c_name = CString::new(name).map_err(|e| e.to_string())?;
    // SAFETY: dlopen with a valid NUL-terminated name. The handle is intentionally never closed:
    // the library's static initialisers registered the CUDA backend for the whole process.
    let handle = unsafe { libc::dlopen(c_name.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
    if handle.is_null() {
        // SAFETY: dlerror returns a thread-local C string or null.
        let err = unsafe { libc::dlerror() };
        let msg = if err.is_null() {
            "unknown dlopen error".to_string()
        } else {
            unsafe { CStr::from_ptr(err) }.to_string_lossy().into_owned()
        };
        return Err(msg);
    }
    Ok(())
}

/// Loads `libtorch_cuda.so` once per process: first by name (`LD_LIBRARY_PATH`, then the
/// binary's RUNPATH), then next to the `libtorch_cpu.so` already mapped. Never fails: on a CPU
/// machine it records why and the process stays on CPU.
pub fn load_cuda() -> &'static CudaLoad {
    CUDA_LOAD.get_or_init(|| {
        // Touch libtorch so `libtorch_cpu.so` is mapped before we look for its folder.
        let _ = tch::utils::get_num_threads();
        let mut candidates = vec!["libtorch_cuda.so".to_string()];
        if let Some(dir) = libtorch_lib_dir() {
            let beside = dir.join("libtorch_cuda.so");
            if beside.exists() {
                candidates.push(beside.display().to_string());
            }
        }
        let mut reasons = Vec::new();
        for candidate in &candidates {
            match dlopen_global(candidate) {
                Ok(()) => return CudaLoad { loaded: true, library: Some(candidate.clone()), reason: None },
                Err(e) => reasons.push(e),
            }
        }
        let load = CudaLoad { loaded: false, library: None, reason: Some(reasons.join("; ")) };
        tracing::debug!(
            "staying on CPU: libtorch_cuda.so did not load ({})",
            load.reason.as_deref().unwrap_or("")
        );
        load
    })
}

/// Flushes denormal floats to zero (FTZ and DAZ in MXCSR, what `torch.set_flush_denormal(True)`
/// does) on this thread and every thread it creates afterwards — libtorch's OpenMP pool among
/// them. GAN training on CPU otherwise slows down several-fold once gradients underflow.
/// Returns whether the CPU supports it.
pub fn flush_denormals() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: SSE is baseline on x86_64; setting bits 15 (FTZ) and 6 (DAZ) of MXCSR only
        // changes how this thread rounds tiny floats.
        #[allow(deprecated)]
        unsafe {
            use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
            _mm_setcsr(_mm_getcsr() | 0x8040);
        }
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Start-up of every binary and GPU test: denormals flushed, the CUDA hook, then the torch
/// thread count (if given), then the seeds. The order matters: libtorch seeds CUDA generators only if CUDA is
/// available when `manual_seed` runs.
pub fn startup(threads: Option<usize>, seed: Option<u64>) -> &'static CudaLoad {
    flush_denormals();
    let load = load_cuda();
    if let Some(n) = threads {
        tch::set_num_threads(n.max(1) as i32);
    }
    if let Some(seed) = seed {
        seed_all(seed);
    }
    load
}

/// Seeds libtorch's CPU and (when loaded) CUDA generators.
pub fn seed_all(seed: u64) {
    load_cuda();
    tch::manual_seed(seed as i64);
    if tch::Cuda::is_available() {
        tch::Cuda::manual_seed_all(seed);
    }
}

/// Waits for the device's queued work (a no-op on the CPU), so wall-clock timings are real.
pub fn synchronize(device: tch::Device) {
    if let tch::Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// The seed of training step `step` of a run seeded with `seed`: every random draw of a step is
/// made after reseeding with it, so a resumed run draws exactly what an unbroken one would.
/// (SplitMix64 finaliser; the result fits libtorch's non-negative i64 seeds.)
pub fn step_seed(seed: u64, step: u64) -> u64 {
    let mut z = seed.wrapping_add(step.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) >> 1
}

/// `--device auto|cpu|cuda[:N]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DeviceSpec {
    /// CUDA device 0 when CUDA loaded and a GPU is visible, else the CPU, silently.
    #[default]
    Auto,
    Cpu,
    Cuda(usize),
}

/// A device that was asked for but cannot be had.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error("unknown device '{0}': use auto, cpu, cuda or cuda:N")]
    Parse(String),
    #[error(
        "--device {asked} needs CUDA, but libtorch_cuda.so did not load ({reason}); build with the \
         CUDA libtorch (`MD4ALL_TORCH=cu130 make build`, the README's GPU section) or point \
         LD_LIBRARY_PATH at a CUDA libtorch 2.11's lib folder"
    )]
    CudaMissing { asked: String, reason: String },
    #[error("--device {asked}: libtorch's CUDA backend loaded, but {reason}; use --device cpu or auto")]
    NoGpu { asked: String, reason: String },
    #[error("--device cuda:{index} asked, but only {count} CUDA device(s) are visible")]
    NoSuchGpu { index: usize, count: usize },
}

impl FromStr for DeviceSpec {
    type Err = DeviceError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "cpu" => Ok(Self::Cpu),
            "cuda" | "gpu" => Ok(Self::Cuda(0)),
            other => other
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Self::Cuda)
                .ok_or_else(|| DeviceError::Parse(s.to_string())),
        }
    }
}

impl TryFrom<String> for DeviceSpec {
    type Error = DeviceError;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl From<DeviceSpec> for String {
    fn from(d: DeviceSpec) -> Self {
        d.to_string()
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Auto => f.write_str("auto"),
            Self::Cpu => f.write_str("cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceSpec {
    /// The libtorch device this spec names on this machine.
    pub fn resolve(self) -> Result<tch::Device, DeviceError> {
        let load = load_cuda();
        let available = load.loaded && tch::Cuda::is_available();
        match self {
            Self::Cpu => Ok(tch::Device::Cpu),
            Self::Auto if available => Ok(tch::Device::Cuda(0)),
            Self::Auto => Ok(tch::Device::Cpu),
            Self::Cuda(index) => {
                if !available {
                    let asked = self.to_string();
                    return Err(match (&load.reason, cuda_unavailable(load)) {
                        (Some(reason), _) => DeviceError::CudaMissing { asked, reason: reason.clone() },
                        (None, reason) => {
                            DeviceError::NoGpu { asked, reason: reason.unwrap_or_else(|| "no GPU".into()) }
                        }
                    });
                }
                let count = tch::Cuda::device_count() as usize;
                if index >= count {
                    return Err(DeviceError::NoSuchGpu { index, count });
                }
                Ok(tch::Device::Cuda(index))
            }
        }
    }
}

/// Why CUDA is unavailable although `libtorch_cuda.so` loaded: no NVIDIA driver (its
/// `libcuda.so.1` does not load), or a driver that shows no GPU. `None` when CUDA works, or when
/// `libtorch_cuda.so` itself did not load (then `CudaLoad::reason` says why).
pub fn cuda_unavailable(load: &CudaLoad) -> Option<String> {
    if !load.loaded || tch::Cuda::is_available() {
        return None;
    }
    Some(match dlopen_global("libcuda.so.1") {
        Err(e) => format!("there is no NVIDIA driver on this machine ({e})"),
        Ok(()) => "the NVIDIA driver shows no GPU (check nvidia-smi and CUDA_VISIBLE_DEVICES)".into(),
    })
}

/// The variant of the libtorch in `lib_dir`: its `../variant` file (the setup step writes
/// `cu130`), else `cuda` when `libtorch_cuda.so` lies beside `libtorch_cpu.so`, else `cpu`.
pub fn libtorch_variant_at(lib_dir: &Path) -> String {
    if let Some(v) = lib_dir.parent().and_then(|r| std::fs::read_to_string(r.join("variant")).ok()) {
        return v.trim().to_string();
    }
    if lib_dir.join("libtorch_cuda.so").exists() { "cuda" } else { "cpu" }.to_string()
}

/// What `info` prints.
#[derive(Debug, Clone, Serialize)]
pub struct RuntimeInfo {
    pub binary: String,
    pub toolkit_version: String,
    /// cpu, cu130 (the setup step's variants) or cuda (another CUDA libtorch).
    pub libtorch_variant: String,
    /// The version of the libtorch loaded at run time (its `build-version` or `version.py`),
    /// else the version this binary was built against.
    pub libtorch: String,
    pub libtorch_built_against: String,
    pub libtorch_lib_dir: Option<String>,
    pub torch_threads: i32,
    pub torch_interop_threads: i32,
    pub rayon_threads: usize,
    pub cuda: bool,
    pub cuda_library: Option<String>,
    /// Why `libtorch_cuda.so` did not load.
    pub cuda_reason: Option<String>,
    /// Why CUDA is unavailable although it loaded (no driver, no GPU).
    pub cuda_unavailable: Option<String>,
    pub cuda_devices: i64,
    pub cudnn: bool,
    pub mkldnn: bool,
    pub openmp: bool,
    pub auto_device: String,
    /// What `--device` resolved to.
    pub device: String,
}

/// Reads the version of the libtorch in `lib_dir`: `../build-version` (a libtorch tree) or
/// `../version.py` (a PyTorch wheel's `torch/`).
fn libtorch_version_at(lib_dir: &Path) -> Option<String> {
    let root = lib_dir.parent()?;
    if let Ok(v) = std::fs::read_to_string(root.join("build-version")) {
        return Some(v.trim().to_string());
    }
    let py = std::fs::read_to_string(root.join("version.py")).ok()?;
    py.lines().find_map(|l| {
        let rest = l.trim().strip_prefix("__version__")?;
        let v = rest.trim_start_matches([' ', ':', '=']).trim();
        let v = v.split('=').next_back().unwrap_or(v).trim();
        Some(v.trim_matches(|c| c == '\'' || c == '"').to_string())
    })
}

impl RuntimeInfo {
    pub fn gather(binary: &str) -> Self {
        let load = load_cuda();
        let lib_dir = libtorch_lib_dir();
        let cuda = load.loaded && tch::Cuda::is_available();
        let libtorch = lib_dir
            .as_deref()
            .and_then(libtorch_version_at)
            .unwrap_or_else(|| LIBTORCH_BUILD_VERSION.to_string());
        Self {
            binary: binary.to_string(),
            toolkit_version: env!("CARGO_PKG_VERSION").to_string(),
            libtorch_variant: lib_dir.as_deref().map(libtorch_variant_at).unwrap_or_else(|| "?".into()),
            libtorch,
            libtorch_built_against: LIBTORCH_BUILD_VERSION.to_string(),
            libtorch_lib_dir: lib_dir.map(|d| d.display().to_string()),
            torch_threads: tch::get_num_threads(),
            torch_interop_threads: tch::get_num_interop_threads(),
            rayon_threads: rayon_threads(),
            cuda,
            cuda_library: load.library.clone(),
            cuda_reason: load.reason.clone(),
            cuda_unavailable: cuda_unavailable(load),
            cuda_devices: if cuda { tch::Cuda::device_count() } else { 0 },
            cudnn: cuda && tch::Cuda::cudnn_is_available(),
            mkldnn: tch::utils::has_mkldnn(),
            openmp: tch::utils::has_openmp(),
            auto_device: format!("{:?}", DeviceSpec::Auto.resolve().unwrap_or(tch::Device::Cpu)),
            device: format!("{:?}", DeviceSpec::Auto.resolve().unwrap_or(tch::Device::Cpu)),
        }
    }

    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let mut line = |k: &str, v: String| s.push_str(&format!("{k:<22} {v}\n"));
        line("binary", format!("{} {}", self.binary, self.toolkit_version));
        line("libtorch", format!("{} (built against {})", self.libtorch, self.libtorch_built_against));
        line("libtorch lib", self.libtorch_lib_dir.clone().unwrap_or_else(|| "?".into()));
        line("libtorch variant", self.libtorch_variant.clone());
        line(
            "threads",
            format!(
                "{} torch, {} interop, {} rayon",
                self.torch_threads, self.torch_interop_threads, self.rayon_threads
            ),
        );
        line("cuda", self.cuda.to_string());
        match (&self.cuda_library, &self.cuda_reason) {
            (Some(lib), _) => line("cuda library", lib.clone()),
            (None, Some(why)) => line("cuda not loaded", why.clone()),
            _ => {}
        }
        if let Some(why) = &self.cuda_unavailable {
            line("cuda unavailable", why.clone());
        }
        line("cuda devices", self.cuda_devices.to_string());
        line("cudnn", self.cudnn.to_string());
        line("mkldnn / openmp", format!("{} / {}", self.mkldnn, self.openmp));
        line("--device auto", self.auto_device.clone());
        line("--device", self.device.clone());
        s
    }
}

/// Threads of the global rayon pool, without building it early.
fn rayon_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .filter(|&n| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_device_specs() {
        assert_eq!("auto".parse::<DeviceSpec>().unwrap(), DeviceSpec::Auto);
        assert_eq!("CPU".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cpu);
        assert_eq!("cuda".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cuda(0));
        assert_eq!("cuda:3".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cuda(3));
        assert!("cuda:x".parse::<DeviceSpec>().is_err());
        assert!("tpu".parse::<DeviceSpec>().is_err());
        assert_eq!(DeviceSpec::Cuda(2).to_string(), "cuda:2");
    }

    #[test]
    fn step_seeds_differ_and_are_stable() {
        assert_eq!(step_seed(7, 3), step_seed(7, 3));
        assert_ne!(step_seed(7, 3), step_seed(7, 4));
        assert_ne!(step_seed(7, 3), step_seed(8, 3));
        assert!(step_seed(u64::MAX, u64::MAX) <= i64::MAX as u64);
    }

    #[test]
    fn reads_version_from_wheel_layout() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("lib")).unwrap();
        std::fs::write(
            dir.path().join("version.py"),
            "from typing import Optional\n__version__ = '2.11.0+cu130'\ngit_version = 'x'\n",
        )
        .unwrap();
        assert_eq!(libtorch_version_at(&dir.path().join("lib")).as_deref(), Some("2.11.0+cu130"));
        std::fs::write(dir.path().join("build-version"), "2.11.0\n").unwrap();
        assert_eq!(libtorch_version_at(&dir.path().join("lib")).as_deref(), Some("2.11.0"));
    }

    #[test]
    fn the_variant_is_the_setup_step_s_file_else_what_the_lib_folder_holds() {
        let dir = tempfile::tempdir().unwrap();
        let lib = dir.path().join("lib");
        std::fs::create_dir(&lib).unwrap();
        assert_eq!(libtorch_variant_at(&lib), "cpu");
        std::fs::write(lib.join("libtorch_cuda.so"), "").unwrap();
        assert_eq!(libtorch_variant_at(&lib), "cuda");
        std::fs::write(dir.path().join("variant"), "cu130\n").unwrap();
        assert_eq!(libtorch_variant_at(&lib), "cu130");
    }
}
