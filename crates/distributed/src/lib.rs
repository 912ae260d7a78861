//! Data-parallel collectives for the md4all trainers, on PyTorch's own distributed engine
//! (c10d): a TCPStore for the rendezvous and a Gloo (CPU) or NCCL (CUDA, feature `nccl`)
//! process group for the collectives, one process per device.
//!
//! The collectives are reached through a small C++ shim (`csrc/shim.cpp`) compiled against the
//! libtorch headers. `ProcessGroupGloo.hpp` includes Gloo's own headers, which libtorch does not
//! ship; the crate vendors the seventeen it needs, unmodified, from the Gloo commit built into
//! libtorch 2.11.0 (`third_party/gloo`, BSD licence). Declaring the classes by hand instead would
//! have the shim guess `sizeof(ProcessGroupGloo)` and the layout of its `Options`, which it
//! allocates and fills; with the real headers the compiler knows them. See the README for the
//! details and for how the NCCL build differs.
//!
//! ```no_run
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! use md4all_distributed::{DistConfig, ProcessGroup};
//! let Some(config) = DistConfig::from_env()? else {
//!     return Ok(()); // not launched by torchrun or srun: train alone
//! };
//! let pg = ProcessGroup::new(&config)?;
//! # let params: Vec<tch::Tensor> = vec![];
//! pg.broadcast_parameters(&params)?;
//! // ... forward, backward ...
//! pg.average_gradients(&params, 25 << 20)?;
//! // ... optimizer step ...
//! # Ok(()) }
//! ```

mod config;
pub mod launch;

use std::ffi::{c_char, c_int, CStr, CString};
use std::ptr;

use tch::{Kind, Tensor};
use thiserror::Error;
use torch_sys::C_tensor;

pub use config::{Backend, DistConfig, EnvError, DEFAULT_TIMEOUT};

/// The gradient buckets' size both trainers average in: PyTorch DDP's default, 25 MiB.
pub const DEFAULT_BUCKET_BYTES: usize = 25 << 20;

/// A failed distributed operation: which one, on which rank, and what c10d said.
#[derive(Debug, Error)]
#[error("{op} failed on rank {rank} of {world_size}: {message}")]
pub struct DistError {
    pub op: &'static str,
    pub rank: usize,
    pub world_size: usize,
    pub message: String,
}

mod ffi {
    use super::*;

    #[repr(C)]
    pub struct Store {
        _private: [u8; 0],
    }
    #[repr(C)]
    pub struct Group {
        _private: [u8; 0],
    }

    pub const GLOO: c_int = 0;
    #[cfg(feature = "nccl")]
    pub const NCCL: c_int = 1;

    extern "C" {
        pub fn md4all_dist_free_error(error: *mut c_char);
        pub fn md4all_dist_store_new(
            host: *const c_char,
            port: u16,
            is_server: c_int,
            world_size: c_int,
            timeout_ms: i64,
            out: *mut *mut Store,
        ) -> *mut c_char;
        pub fn md4all_dist_store_free(store: *mut Store);
        pub fn md4all_dist_group_new(
            store: *mut Store,
            backend: c_int,
            rank: c_int,
            world_size: c_int,
            timeout_ms: i64,
            out: *mut *mut Group,
        ) -> *mut c_char;
        pub fn md4all_dist_group_free(group: *mut Group);
        pub fn md4all_dist_all_reduce_sum(
            group: *mut Group,
            tensors: *const *mut C_tensor,
            count: usize,
        ) -> *mut c_char;
        pub fn md4all_dist_broadcast(
            group: *mut Group,
            tensors: *const *mut C_tensor,
            count: usize,
            root: c_int,
        ) -> *mut c_char;
        pub fn md4all_dist_barrier(group: *mut Group) -> *mut c_char;
    }
}

/// Takes ownership of a shim error string; `Ok` for the null pointer that means success.
fn check(error: *mut c_char) -> Result<(), String> {
    if error.is_null() {
        return Ok(());
    }
    // SAFETY: a non-null result is a NUL-terminated malloc'd string that the shim hands over.
    let message = unsafe { CStr::from_ptr(error) }.to_string_lossy().into_owned();
    unsafe { ffi::md4all_dist_free_error(error) };
    Err(message)
}

/// One member of a process group: a TCPStore client (the server too, on rank 0) and a c10d
/// backend on it. Every rank must issue the same collectives in the same order.
///
/// After an error the group's peers may be out of step (a timed-out collective may still be
/// pending on the others), so the group should be dropped rather than used again. It is `Send`
/// but not `Sync`: c10d orders collectives by issue order, which threads sharing one group
/// would make racy.
pub struct ProcessGroup {
    store: *mut ffi::Store,
    group: *mut ffi::Group,
    rank: usize,
    world_size: usize,
}

// SAFETY: the c10d objects behind the pointers are not tied to the creating thread; only
// concurrent use (Sync) is ruled out, see the type's documentation.
unsafe impl Send for ProcessGroup {}

impl ProcessGroup {
    /// Joins the job: connects to (on rank 0: hosts) the TCPStore, then runs the backend's
    /// rendezvous. Returns once all `world_size` ranks have joined, or an error after
    /// `config.timeout`.
    pub fn new(config: &DistConfig) -> Result<Self, DistError> {
        let DistConfig { rank, world_size, timeout, .. } = *config;
        let fail = |op: &'static str, message: String| DistError { op, rank, world_size, message };
        let as_int = |v: usize, what: &str| {
            c_int::try_from(v)
                .map_err(|_| fail("ProcessGroup::new", format!("{what} {v} does not fit a C int")))
        };
        let (c_rank, c_world) = (as_int(rank, "rank")?, as_int(world_size, "world size")?);
        if rank >= world_size {
            return Err(fail("ProcessGroup::new", format!("rank {rank} is not below the world size")));
        }
        let timeout_ms = i64::try_from(timeout.as_millis()).ok().filter(|&ms| ms > 0).ok_or_else(|| {
            fail("ProcessGroup::new", format!("timeout {timeout:?} is not a positive number of ms"))
        })?;
        let host = CString::new(config.master_addr.as_str()).map_err(|_| {
            fail("ProcessGroup::new", format!("master address {:?} has a NUL", config.master_addr))
        })?;
        let backend = match config.backend {
            Backend::Gloo => ffi::GLOO,
            #[cfg(feature = "nccl")]
            Backend::Nccl => ffi::NCCL,
        };

        let mut store = ptr::null_mut();
        // SAFETY: the arguments are valid for the call; `store` is written only on success.
        check(unsafe {
            ffi::md4all_dist_store_new(
                host.as_ptr(),
                config.master_port,
                c_int::from(rank == 0),
                c_world,
                timeout_ms,
                &mut store,
            )
        })
        .map_err(|m| {
            fail("TCPStore rendezvous", format!("{}:{}: {m}", config.master_addr, config.master_port))
        })?;
        let mut group = ptr::null_mut();
        // SAFETY: `store` is live; `group` is written only on success.
        if let Err(m) = check(unsafe {
            ffi::md4all_dist_group_new(store, backend, c_rank, c_world, timeout_ms, &mut group)
        }) {
            unsafe { ffi::md4all_dist_store_free(store) };
            return Err(fail("process group creation", m));
        }
        Ok(Self { store, group, rank, world_size })
    }

    pub fn rank(&self) -> usize {
        self.rank
    }

    pub fn world_size(&self) -> usize {
        self.world_size
    }

    fn error(&self, op: &'static str, message: impl Into<String>) -> DistError {
        DistError { op, rank: self.rank, world_size: self.world_size, message: message.into() }
    }

    /// Sums each tensor over all ranks, in place. The tensors must be contiguous and may differ
    /// in shape and dtype (each is its own collective); all ranks must pass matching lists.
    pub fn all_reduce_sum(&self, tensors: &mut [Tensor]) -> Result<(), DistError> {
        let ptrs: Vec<*mut C_tensor> = tensors.iter_mut().map(|t| t.as_mut_ptr()).collect();
        // SAFETY: the pointers are live `at::Tensor`s borrowed mutably for the call, which
        // returns only once every collective on them has finished.
        check(unsafe { ffi::md4all_dist_all_reduce_sum(self.group, ptrs.as_ptr(), ptrs.len()) })
            .map_err(|m| self.error("all_reduce_sum", m))
    }

    /// Averages each floating-point tensor over all ranks, in place.
    pub fn all_reduce_mean(&self, tensors: &mut [Tensor]) -> Result<(), DistError> {
        if let Some((i, t)) = tensors.iter().enumerate().find(|(_, t)| !t.is_floating_point()) {
            return Err(self.error(
                "all_reduce_mean",
                format!("tensor {i} has dtype {:?}; a mean needs a floating-point dtype", t.kind()),
            ));
        }
        self.all_reduce_sum(tensors).map_err(|e| DistError { op: "all_reduce_mean", ..e })?;
        let n = self.world_size as f64;
        tch::no_grad(|| {
            for t in tensors.iter_mut() {
                let _ = t.f_div_scalar_(n).map_err(|e| self.error("all_reduce_mean", e.to_string()))?;
            }
            Ok(())
        })
    }

    /// Overwrites each tensor with rank `root`'s, in place (contiguous tensors, matching shapes
    /// and dtypes on all ranks).
    pub fn broadcast(&self, tensors: &mut [Tensor], root: usize) -> Result<(), DistError> {
        if root >= self.world_size {
            return Err(self.error("broadcast", format!("root {root} is not a rank")));
        }
        let ptrs: Vec<*mut C_tensor> = tensors.iter_mut().map(|t| t.as_mut_ptr()).collect();
        // SAFETY: as in all_reduce_sum; `root` fits a C int because world_size does.
        check(unsafe { ffi::md4all_dist_broadcast(self.group, ptrs.as_ptr(), ptrs.len(), root as c_int) })
            .map_err(|m| self.error("broadcast", m))
    }

    /// Returns once every rank has entered the barrier.
    pub fn barrier(&self) -> Result<(), DistError> {
        // SAFETY: the group is live.
        check(unsafe { ffi::md4all_dist_barrier(self.group) }).map_err(|m| self.error("barrier", m))
    }

    /// Makes every rank's parameters rank 0's (call once before training, so that all replicas
    /// start from the same weights).
    pub fn broadcast_parameters(&self, params: &[Tensor]) -> Result<(), DistError> {
        // shallow_clone shares the parameter's storage, so writing the clone writes the parameter.
        let mut handles: Vec<Tensor> = params.iter().map(Tensor::shallow_clone).collect();
        tch::no_grad(|| self.broadcast(&mut handles, 0))
            .map_err(|e| DistError { op: "broadcast_parameters", ..e })
    }

    /// Replaces each parameter's gradient by its mean over all ranks, as data-parallel training
    /// needs after the backward pass.
    ///
    /// The gradients are packed into flat buckets of at most `bucket_bytes` (one gradient larger
    /// than that gets a bucket of its own), one run of buckets per dtype and device, so that a
    /// model with many small tensors costs a few large collectives instead of many small ones.
    ///
    /// Parameters without a gradient are skipped. So that every rank packs the same buckets, the
    /// ranks first sum a mask of which parameters have one; a parameter that has a gradient on
    /// some ranks only is an error, reported on every rank alike (data-parallel replicas run
    /// the same graph, so it points to a model whose control flow depends on the data).
    pub fn average_gradients(&self, params: &[Tensor], bucket_bytes: usize) -> Result<(), DistError> {
        let grads: Vec<Tensor> = params.iter().map(Tensor::grad).collect();
        self.average_gradient_tensors(&grads, bucket_bytes)
    }

    /// [`ProcessGroup::average_gradients`] of gradients held apart from their parameters (an
    /// optimizer's own, as `torch.autograd.grad` returns them), in place; an undefined tensor is
    /// a parameter without a gradient.
    pub fn average_gradient_tensors(&self, grads: &[Tensor], bucket_bytes: usize) -> Result<(), DistError> {
        const OP: &str = "average_gradients";
        if bucket_bytes == 0 {
            return Err(self.error(OP, "bucket_bytes must be positive"));
        }
        let torch = |e: tch::TchError| self.error(OP, e.to_string());
        tch::no_grad(|| {
            let grads: Vec<Tensor> = grads.iter().map(Tensor::shallow_clone).collect();
            let mask: Vec<i32> = grads.iter().map(|g| i32::from(g.defined())).collect();
            let mut counts = [Tensor::f_from_slice(&mask).map_err(torch)?];
            if let Some(first) = grads.iter().find(|g| g.defined()) {
                // The mask goes where the gradients are, as NCCL reduces only CUDA tensors.
                counts[0] = counts[0].f_to_device(first.device()).map_err(torch)?;
            }
            self.all_reduce_sum(&mut counts).map_err(|e| DistError { op: OP, ..e })?;
            let counts: Vec<i32> =
                Vec::<i32>::try_from(&counts[0].f_to_device(tch::Device::Cpu).map_err(torch)?)
                    .map_err(torch)?;
            let world = self.world_size as i32;
            if let Some(i) = counts.iter().position(|&c| c != 0 && c != world) {
                return Err(
                    self.error(OP, format!("parameter {i} has a gradient on {} of {world} ranks", counts[i]))
                );
            }
            let present: Vec<Tensor> = grads.into_iter().filter(Tensor::defined).collect();
            let buckets = plan_buckets(&present, bucket_bytes);
            let mut flats = buckets
                .iter()
                .map(|bucket| {
                    let parts: Vec<Tensor> = bucket.iter().map(|&i| present[i].reshape([-1])).collect();
                    Tensor::f_cat(&parts, 0)
                })
                .collect::<Result<Vec<_>, _>>()
                .map_err(torch)?;
            self.all_reduce_sum(&mut flats).map_err(|e| DistError { op: OP, ..e })?;
            for (bucket, flat) in buckets.iter().zip(flats.iter_mut()) {
                let _ = flat.f_div_scalar_(self.world_size as f64).map_err(torch)?;
                let mut offset = 0;
                for &i in bucket {
                    let mut grad = present[i].shallow_clone();
                    let n = grad.numel() as i64;
                    let part = flat.f_narrow(0, offset, n).and_then(|p| p.f_view_as(&grad)).map_err(torch)?;
                    grad.f_copy_(&part).map_err(torch)?;
                    offset += n;
                }
            }
            Ok(())
        })
    }
}

impl Drop for ProcessGroup {
    fn drop(&mut self) {
        // SAFETY: both were created by the shim and are freed once; the backend goes first as
        // it may still use the store while it drains its queue.
        unsafe {
            ffi::md4all_dist_group_free(self.group);
            ffi::md4all_dist_store_free(self.store);
        }
    }
}

/// Groups tensor indices into buckets: one run per (dtype, device) in order of first
/// appearance, each bucket filled in parameter order up to `bucket_bytes`. The plan depends only
/// on shapes, dtypes and devices, which all ranks share, so all ranks pack the same buckets.
fn plan_buckets(tensors: &[Tensor], bucket_bytes: usize) -> Vec<Vec<usize>> {
    let mut groups: Vec<((Kind, tch::Device), Vec<usize>)> = Vec::new();
    for (i, t) in tensors.iter().enumerate() {
        let key = (t.kind(), t.device());
        match groups.iter_mut().find(|(k, _)| *k == key) {
            Some((_, members)) => members.push(i),
            None => groups.push((key, vec![i])),
        }
    }
    let mut buckets = Vec::new();
    for ((kind, _), members) in groups {
        let mut current: Vec<usize> = Vec::new();
        let mut bytes = 0;
        for i in members {
            let size = tensors[i].numel() * kind.elt_size_in_bytes();
            if !current.is_empty() && bytes + size > bucket_bytes {
                buckets.push(std::mem::take(&mut current));
                bytes = 0;
            }
            current.push(i);
            bytes += size;
        }
        if !current.is_empty() {
            buckets.push(current);
        }
    }
    buckets
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_split_by_size_and_dtype() {
        let t = |n: i64, kind: Kind| Tensor::zeros([n], (kind, tch::Device::Cpu));
        // f32: 4, 4, 8 elements = 16, 16, 32 bytes; f64: 2 elements = 16 bytes.
        let tensors = [t(4, Kind::Float), t(2, Kind::Double), t(4, Kind::Float), t(8, Kind::Float)];
        assert_eq!(plan_buckets(&tensors, 32), vec![vec![0, 2], vec![3], vec![1]]);
        // A tensor over the limit still gets a bucket, alone.
        assert_eq!(plan_buckets(&tensors, 8), vec![vec![0], vec![2], vec![3], vec![1]]);
        assert_eq!(plan_buckets(&tensors, 1 << 20), vec![vec![0, 2, 3], vec![1]]);
        assert!(plan_buckets(&[], 64).is_empty());
    }
}
