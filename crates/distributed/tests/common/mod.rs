//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::thread;
use std::time::Duration;

use md4all_distributed::{DistConfig, ProcessGroup};

/// A free port outside the OS's ephemeral range, as the launcher picks one for rank 0's
/// store (`md4all_distributed::launch::free_port`, which says why).
pub fn free_port() -> u16 {
    md4all_distributed::launch::free_port().expect("a free port for the store")
}

pub fn config(rank: usize, world_size: usize, port: u16, timeout: Duration) -> DistConfig {
    DistConfig { timeout, ..DistConfig::new(rank, world_size, "127.0.0.1", port) }
}

/// Runs `body` on `world_size` threads, each with its own store client and process group,
/// and returns their results in rank order.
pub fn run_ranks<T, F>(world_size: usize, timeout: Duration, body: F) -> Vec<T>
where
    T: Send + 'static,
    F: Fn(ProcessGroup) -> T + Send + Sync + 'static,
{
    let port = free_port();
    let body = std::sync::Arc::new(body);
    let handles: Vec<_> = (0..world_size)
        .map(|rank| {
            let body = body.clone();
            thread::spawn(move || {
                let pg = ProcessGroup::new(&config(rank, world_size, port, timeout))
                    .unwrap_or_else(|e| panic!("rank {rank}: {e}"));
                body(pg)
            })
        })
        .collect();
    handles.into_iter().map(|h| h.join().expect("rank thread panicked")).collect()
}
