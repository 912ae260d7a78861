//! Two real processes, launched the way torchrun launches them: this binary re-executes
//! itself once per rank with `RANK`, `WORLD_SIZE`, `LOCAL_RANK`, `MASTER_ADDR` and
//! `MASTER_PORT` set, and each child finds its place through `DistConfig::from_env`.

mod common;

use std::process::{Command, ExitCode, Stdio};
use std::thread;
use std::time::{Duration, Instant};

use md4all_distributed::{DistConfig, ProcessGroup};
use tch::{Device, Kind, Tensor};

/// Marks a child process; its value is irrelevant.
const CHILD: &str = "MD4ALL_DIST_TEST_CHILD";
const WORLD: usize = 2;

fn main() -> ExitCode {
    if std::env::var_os(CHILD).is_some() {
        return match child() {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("child: {e}");
                ExitCode::FAILURE
            }
        };
    }
    match parent() {
        Ok(()) => {
            println!("multiprocess: {WORLD} ranks agreed");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("multiprocess: {e}");
            ExitCode::FAILURE
        }
    }
}

fn parent() -> Result<(), String> {
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let port = common::free_port();
    let mut children = Vec::new();
    for rank in 0..WORLD {
        let child = Command::new(&exe)
            .env(CHILD, "1")
            .env("RANK", rank.to_string())
            .env("WORLD_SIZE", WORLD.to_string())
            .env("LOCAL_RANK", rank.to_string())
            .env("MASTER_ADDR", "127.0.0.1")
            .env("MASTER_PORT", port.to_string())
            // A Slurm job running this test must not leak its own rank into the children.
            .env_remove("SLURM_PROCID")
            .env_remove("SLURM_NTASKS")
            .stdout(Stdio::inherit())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| format!("spawn rank {rank}: {e}"))?;
        children.push(child);
    }
    // The children time out on their own (30 s); the deadline only guards against a hang in
    // the rendezvous code itself.
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut failures = Vec::new();
    for (rank, mut child) in children.into_iter().enumerate() {
        loop {
            match child.try_wait().map_err(|e| e.to_string())? {
                Some(status) if status.success() => break,
                Some(status) => {
                    failures.push(format!("rank {rank} exited with {status}"));
                    break;
                }
                None if Instant::now() > deadline => {
                    let _ = child.kill();
                    let _ = child.wait();
                    failures.push(format!("rank {rank} hung past the deadline"));
                    break;
                }
                None => thread::sleep(Duration::from_millis(50)),
            }
        }
    }
    if failures.is_empty() {
        Ok(())
    } else {
        Err(failures.join("; "))
    }
}

fn child() -> Result<(), String> {
    let mut config = DistConfig::from_env()
        .map_err(|e| e.to_string())?
        .ok_or("no distributed environment in the child")?;
    config.timeout = Duration::from_secs(30);
    let rank = config.rank;
    let pg = ProcessGroup::new(&config).map_err(|e| e.to_string())?;
    if (pg.rank(), pg.world_size(), config.local_rank) != (rank, WORLD, Some(rank)) {
        return Err(format!(
            "rank {rank}: wrong place {:?}",
            (pg.rank(), pg.world_size(), config.local_rank)
        ));
    }
    let r = rank as f32;

    let mut sum = [Tensor::from_slice(&[1.0f32 + r, 10.0 * r, -2.0])];
    pg.all_reduce_sum(&mut sum).map_err(|e| e.to_string())?;
    expect(rank, "all_reduce_sum", &sum[0], &[3.0, 10.0, -4.0])?;

    let mut from_root = [Tensor::from_slice(&[42.0f32 + r; 4])];
    pg.broadcast(&mut from_root, 0).map_err(|e| e.to_string())?;
    expect(rank, "broadcast", &from_root[0], &[42.0; 4])?;

    // Gradient (rank + 1) * [0, 1, ..., 9], averaged over buckets of 16 bytes (4 floats).
    let p = Tensor::zeros([10], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let ramp = Tensor::arange(10, (Kind::Float, Device::Cpu));
    (&p * ramp * f64::from(r + 1.0)).sum(Kind::Float).backward();
    let q = Tensor::zeros([3], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    (&q * f64::from(r + 1.0)).sum(Kind::Float).backward();
    pg.average_gradients(&[p.shallow_clone(), q.shallow_clone()], 16).map_err(|e| e.to_string())?;
    let mean: Vec<f64> = (0..10).map(|k| 1.5 * k as f64).collect();
    expect(rank, "average_gradients", &p.grad(), &mean)?;
    expect(rank, "average_gradients", &q.grad(), &[1.5; 3])?;

    pg.barrier().map_err(|e| e.to_string())
}

fn expect(rank: usize, op: &str, got: &Tensor, want: &[f64]) -> Result<(), String> {
    let got = Vec::<f64>::try_from(got.to_kind(Kind::Double)).map_err(|e| e.to_string())?;
    if got == want {
        Ok(())
    } else {
        Err(format!("rank {rank}: {op} gave {got:?}, expected {want:?}"))
    }
}
