//! `--nproc N` on one machine: the process starts its N ranks as children of itself, with the
//! variables torchrun would set, and watches them. When a rank fails the others are stopped at
//! once (a collective would otherwise leave them waiting for it until the timeout), and the
//! error names the rank; whatever rank 0 saved before stays as it was.

use std::process::{Child, Command, ExitStatus};
use std::time::Duration;

use thiserror::Error;

/// The data-parallel flags both trainers take.
#[derive(Debug, Clone, clap::Args, serde::Serialize)]
pub struct DistArgs {
    /// Data-parallel training on this machine: start this many ranks (one process each, one GPU
    /// each on CUDA), each with --batch samples per step, joined on 127.0.0.1. Under torchrun or
    /// Slurm (RANK/WORLD_SIZE or SLURM_PROCID/SLURM_NTASKS set) each process is one rank already.
    #[arg(long, default_value_t = 1)]
    pub nproc: usize,
    /// Seconds a data-parallel rank waits for the others (the rendezvous, each gradient average)
    /// before the job stops with an error naming it.
    #[arg(long, default_value_t = 1800)]
    pub dist_timeout: u64,
}

/// What this process is in a job.
#[derive(Debug)]
pub enum Role {
    /// It started the `--nproc` ranks, and they have all ended well.
    Launcher,
    /// It trains: alone (None), or as the rank its launcher's environment names.
    Trainer(Option<crate::DistConfig>),
}

/// Errors of [`DistArgs::role`].
#[derive(Debug, Error)]
pub enum RoleError {
    #[error(transparent)]
    Env(#[from] crate::EnvError),
    #[error(transparent)]
    Launch(#[from] LaunchError),
    #[error("--nproc {nproc}: this process is already rank {rank} of {ranks} (its launcher's)")]
    Nested { nproc: usize, rank: usize, ranks: usize },
}

impl DistArgs {
    /// Reads the environment, and with `--nproc N > 1` runs the job's N ranks and waits for them.
    pub fn role(&self) -> Result<Role, RoleError> {
        let config = crate::DistConfig::from_env()?.map(|mut d| {
            d.timeout = Duration::from_secs(self.dist_timeout);
            d
        });
        if self.nproc > 1 {
            if let Some(d) = &config {
                return Err(RoleError::Nested { nproc: self.nproc, rank: d.rank, ranks: d.world_size });
            }
            run_local(self.nproc)?;
            return Ok(Role::Launcher);
        }
        Ok(Role::Trainer(config))
    }
}

/// A trainer's device and process-group settings: on CUDA the GPU of its local rank (when the
/// launcher names one), and the backend for that device ([`crate::DistConfig::with_backend_for`]).
pub fn place(
    config: Option<crate::DistConfig>,
    device: tch::Device,
) -> (tch::Device, Option<crate::DistConfig>) {
    let device = match (device, config.as_ref().and_then(|d| d.local_rank)) {
        (tch::Device::Cuda(_), Some(local)) => tch::Device::Cuda(local),
        (d, _) => d,
    };
    (device, config.map(|d| d.with_backend_for(device.is_cuda())))
}

/// How a local data-parallel job ended badly.
#[derive(Debug, Error)]
pub enum LaunchError {
    #[error("starting rank {rank}: {source}")]
    Spawn { rank: usize, source: std::io::Error },
    /// `running`: the ranks that had not ended when it failed (a hung rank is among them: its
    /// peers' collectives time out while it still runs).
    #[error("rank {rank} of {ranks} {status}; the other ranks were stopped{}", still_running(running))]
    RankFailed { rank: usize, ranks: usize, status: String, running: Vec<usize> },
    #[error("no free port for the rendezvous on 127.0.0.1: {0}")]
    Port(std::io::Error),
    #[error("--nproc {0}: a job needs at least one rank")]
    NoRanks(usize),
}

fn still_running(ranks: &[usize]) -> String {
    match ranks {
        [] => String::new(),
        [r] => format!(" (rank {r} was still running)"),
        _ => format!(
            " (ranks {} were still running)",
            ranks.iter().map(usize::to_string).collect::<Vec<_>>().join(", ")
        ),
    }
}

/// The command line of a rank: `args` (the launcher's own, program name first) without
/// `--nproc N` or `--nproc=N`.
pub fn rank_args(args: &[String]) -> Vec<String> {
    let mut out = Vec::with_capacity(args.len());
    let mut skip = false;
    for a in args.iter().skip(1) {
        if std::mem::take(&mut skip) {
            continue;
        }
        if a == "--nproc" {
            skip = true;
        } else if !a.starts_with("--nproc=") {
            out.push(a.clone());
        }
    }
    out
}

/// A port for rank 0's store that is free now and that the OS does not hand out on its own.
///
/// Between this choice and rank 0's bind the port is unheld. An ephemeral port (what binding
/// port 0 gives) could be taken in that gap by any listener that binds port 0, Gloo's among
/// them, in this job or a job beside it; the rank that then connects to it waits for a store
/// that is not there. So the port comes from below the OS's ephemeral range
/// (`/proc/sys/net/ipv4/ip_local_port_range`), where only an explicit bind can take it; the
/// search starts at a place that differs by process and call, so that launchers started
/// together try different ports. Where that range leaves no room, the OS's choice is used.
pub fn free_port() -> Result<u16, LaunchError> {
    use std::sync::atomic::{AtomicU64, Ordering};
    static CALLS: AtomicU64 = AtomicU64::new(0);
    let (low, high) = explicit_port_range();
    if high > low {
        let span = u64::from(high - low);
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos() as u64)
            .unwrap_or(0);
        let call = CALLS.fetch_add(1, Ordering::Relaxed);
        // Consecutive calls of one process start 4099 ports apart; the process id and the
        // clock spread processes apart.
        let start = u64::from(std::process::id()).wrapping_mul(7919) + nanos + call * 4099;
        for i in 0..span {
            let port = low + ((start + i) % span) as u16;
            if std::net::TcpListener::bind(("0.0.0.0", port)).is_ok() {
                return Ok(port);
            }
        }
    }
    let l = std::net::TcpListener::bind(("127.0.0.1", 0)).map_err(LaunchError::Port)?;
    l.local_addr().map(|a| a.port()).map_err(LaunchError::Port)
}

/// Ports `[low, high)` that only an explicit bind takes: from 20000 up to the start of the
/// OS's ephemeral range (Linux's default starts at 32768).
fn explicit_port_range() -> (u16, u16) {
    const LOW: u16 = 20000;
    let ephemeral_start = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|p| p.parse::<u16>().ok()))
        .unwrap_or(32768);
    (LOW, ephemeral_start.max(LOW))
}

fn describe(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exited with status {c}"),
        (None, Some(s)) => format!("was killed by signal {s}"),
        _ => format!("ended ({status})"),
    }
}

/// Runs this executable `nproc` times with `rank_args` of this process's arguments, as ranks
/// 0 … nproc − 1 of one job on 127.0.0.1 (`RANK`, `WORLD_SIZE`, `LOCAL_RANK`, `MASTER_ADDR`,
/// `MASTER_PORT`), and waits for all of them. The first rank to fail stops the others.
pub fn run_local(nproc: usize) -> Result<(), LaunchError> {
    if nproc == 0 {
        return Err(LaunchError::NoRanks(nproc));
    }
    let exe = std::env::current_exe().map_err(|source| LaunchError::Spawn { rank: 0, source })?;
    let args = rank_args(&std::env::args().collect::<Vec<_>>());
    let port = free_port()?;
    let mut children: Vec<Option<Child>> = Vec::with_capacity(nproc);
    for rank in 0..nproc {
        let child = Command::new(&exe)
            .args(&args)
            .env("RANK", rank.to_string())
            .env("WORLD_SIZE", nproc.to_string())
            .env("LOCAL_RANK", rank.to_string())
            .env("MASTER_ADDR", "127.0.0.1")
            .env("MASTER_PORT", port.to_string())
            .spawn();
        match child {
            Ok(c) => children.push(Some(c)),
            Err(source) => {
                stop(&mut children);
                return Err(LaunchError::Spawn { rank, source });
            }
        }
    }
    watch(children)
}

/// Waits until every child has ended well, or one has not: then the others are killed. A rank
/// that fails takes its peers' collectives down with it, so one poll may find several ended:
/// the error names a rank killed by a signal first (the peers' own errors follow from it), else
/// the lowest, and lists the others.
fn watch(mut children: Vec<Option<Child>>) -> Result<(), LaunchError> {
    let ranks = children.len();
    loop {
        let mut running = 0;
        let mut failed: Vec<(usize, ExitStatus)> = Vec::new();
        for rank in 0..ranks {
            let Some(child) = children[rank].as_mut() else { continue };
            match child.try_wait() {
                Ok(None) => running += 1,
                Ok(Some(status)) => {
                    children[rank] = None;
                    if !status.success() {
                        failed.push((rank, status));
                    }
                }
                Err(e) => {
                    let running = stop(&mut children);
                    return Err(LaunchError::RankFailed {
                        rank,
                        ranks,
                        status: format!("could not be waited for: {e}"),
                        running,
                    });
                }
            }
        }
        if !failed.is_empty() {
            let running = stop(&mut children);
            failed.sort_by_key(|(rank, status)| (status.code().is_some(), *rank));
            let (rank, status) = failed[0];
            let mut status = describe(status);
            if failed.len() > 1 {
                let others: Vec<String> =
                    failed[1..].iter().map(|(r, s)| format!("rank {r} {}", describe(*s))).collect();
                status = format!("{status} ({})", others.join(", "));
            }
            return Err(LaunchError::RankFailed { rank, ranks, status, running });
        }
        if running == 0 {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Kills the children still running and waits for them; returns their ranks.
fn stop(children: &mut [Option<Child>]) -> Vec<usize> {
    let mut running = Vec::new();
    for (rank, slot) in children.iter_mut().enumerate() {
        if let Some(mut child) = slot.take() {
            if matches!(child.try_wait(), Ok(None)) {
                running.push(rank);
            }
            let _ = child.kill();
            let _ = child.wait();
        }
    }
    running
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn store_ports_are_free_and_outside_the_ephemeral_range() {
        let (low, high) = explicit_port_range();
        let ports: Vec<u16> = (0..4).map(|_| free_port().unwrap()).collect();
        for &p in &ports {
            if high > low {
                assert!((low..high).contains(&p), "port {p} outside [{low}, {high})");
            }
            // Free: the store can bind it.
            std::net::TcpListener::bind(("0.0.0.0", p)).unwrap();
        }
        let mut distinct = ports.clone();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(distinct.len(), ports.len(), "{ports:?}");
    }

    #[test]
    fn a_rank_on_cuda_takes_its_local_gpu() {
        let mut rank = crate::DistConfig::new(3, 4, "127.0.0.1", 29500);
        rank.local_rank = Some(1);
        assert_eq!(place(Some(rank.clone()), tch::Device::Cuda(0)).0, tch::Device::Cuda(1));
        assert_eq!(place(Some(rank.clone()), tch::Device::Cpu).0, tch::Device::Cpu);
        assert_eq!(place(None, tch::Device::Cuda(0)), (tch::Device::Cuda(0), None));
        let (_, kept) = place(Some(rank.clone()), tch::Device::Cpu);
        assert_eq!(kept, Some(rank), "Gloo on the CPU, settings unchanged");
    }

    #[test]
    fn ranks_run_the_launchers_command_without_nproc() {
        let args: Vec<String> =
            ["md4all-depth", "train", "--nproc", "2", "--batch", "4", "--nproc=3", "--run", "r"]
                .map(String::from)
                .into();
        assert_eq!(rank_args(&args), ["train", "--batch", "4", "--run", "r"]);
    }

    #[test]
    fn a_failing_rank_stops_the_others_and_is_named() {
        let sleeper = || Command::new("sleep").arg("30").spawn().map(Some).unwrap();
        let failing = Command::new("sh").args(["-c", "sleep 0.3; exit 3"]).spawn().map(Some).unwrap();
        let t = std::time::Instant::now();
        let e = watch(vec![sleeper(), failing, sleeper()]).unwrap_err();
        assert!(t.elapsed() < Duration::from_secs(10), "the others were stopped, not waited for");
        assert_eq!(
            e.to_string(),
            "rank 1 of 3 exited with status 3; the other ranks were stopped (ranks 0, 2 were still running)"
        );
        let ok = vec![Command::new("true").spawn().map(Some).unwrap()];
        watch(ok).unwrap();
    }
}
