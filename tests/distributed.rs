//! Data-parallel training from the command line (`train --nproc 2`, Gloo on the CPU): two depth
//! ranks give the weights of one process that averages the same two halves of each batch
//! (`--accumulate 2`: BatchNorm takes each half's statistics, as each rank does), two ForkGAN
//! ranks the weights of one process with the doubled batch, rank 0 alone writes the run, and a
//! rank that dies stops the job, named, with the last checkpoint left to resume from.
use md4all::{command, run_ok};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

/// Every f32 tensor of a checkpoint but BatchNorm's running statistics (each rank keeps its
/// own; rank 0's are saved, as DistributedDataParallel broadcasts rank 0's).
fn trained_state(path: &Path) -> BTreeMap<String, Vec<f32>> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .filter(|(name, t)| t.dtype() == safetensors::Dtype::F32 && !name.contains("running_"))
        .map(|(name, t)| {
            let v = t.data().chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
            (name, v)
        })
        .collect()
}

#[test]
fn two_ranks_train_as_one_process_averaging_the_two_halves() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    let common = ["--preset", "tiny", "--max-steps", "3"];
    let two = run_ok(
        "md4all-depth",
        &[&["--threads", "1", "train", "--batch", "2", "--nproc", "2", "--run", &d("two")][..], &common]
            .concat(),
    );
    let one = run_ok(
        "md4all-depth",
        &[&["--threads", "1", "train", "--batch", "4", "--accumulate", "2", "--run", &d("one")][..], &common]
            .concat(),
    );
    let (t, o): (serde_json::Value, serde_json::Value) =
        (serde_json::from_str(&two).unwrap(), serde_json::from_str(&one).unwrap());
    assert_eq!((t["ranks"].as_u64(), t["global_batch"].as_u64()), (Some(2), Some(4)), "{two}");
    assert_eq!((o["ranks"].as_u64(), o["global_batch"].as_u64()), (Some(1), Some(4)), "{one}");
    let ck = "checkpoints/step-00000003.safetensors";
    let (a, b) =
        (trained_state(&dir.path().join("two").join(ck)), trained_state(&dir.path().join("one").join(ck)));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    assert!(a.keys().any(|k| k.starts_with("optimizer.")), "the optimizer's moments are compared too");
    let mut worst = (0.0f32, String::new());
    for (name, x) in &a {
        for (p, q) in x.iter().zip(&b[name]) {
            if (p - q).abs() > worst.0 {
                worst = ((p - q).abs(), name.clone());
            }
        }
    }
    assert!(worst.0 <= 1e-6, "largest difference {} in {}", worst.0, worst.1);
    // Rank 0 wrote the one run folder: every step logged once.
    let lines = std::fs::read_to_string(dir.path().join("two/metrics.jsonl")).unwrap().lines().count();
    let alone = std::fs::read_to_string(dir.path().join("one/metrics.jsonl")).unwrap().lines().count();
    assert_eq!(lines, alone);
}

/// ForkGAN's networks normalize per image (instance norm, or none) and its losses are means over
/// the batch, so two ranks of one image pair each give the weights of one process with both pairs,
/// up to the rounding of the means and of the convolutions at another batch size. The history
/// pools (each rank keeps its own fakes) and the latent noise (each rank draws its own, for its
/// own batch shape) are off here: they cannot match one process's draws.
#[test]
fn two_forkgan_ranks_train_as_one_process_with_the_doubled_batch() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    for (name, batch) in [("one.toml", 2), ("two.toml", 1)] {
        std::fs::write(
            dir.path().join(name),
            format!("batch_size = {batch}\npool_size = 0\nnoise_std = 0.0\n"),
        )
        .unwrap();
    }
    let common = ["--preset", "tiny", "--max-steps", "3"];
    let two = run_ok(
        "forkgan",
        &[
            &["--threads", "1", "train", "--config", &d("two.toml"), "--nproc", "2", "--run", &d("two")][..],
            &common,
        ]
        .concat(),
    );
    run_ok(
        "forkgan",
        &[&["--threads", "1", "train", "--config", &d("one.toml"), "--run", &d("one")][..], &common].concat(),
    );
    let t: serde_json::Value = serde_json::from_str(&two).unwrap();
    assert_eq!((t["ranks"].as_u64(), t["global_batch"].as_u64()), (Some(2), Some(2)), "{two}");
    let ck = "checkpoints/step-00000003.safetensors";
    let (a, b) =
        (trained_state(&dir.path().join("two").join(ck)), trained_state(&dir.path().join("one").join(ck)));
    let mut worst = (0.0f32, String::new());
    let mut compared = 0;
    for (name, x) in a.iter().filter(|(n, _)| !n.starts_with("optimizer.")) {
        compared += x.len();
        for (p, q) in x.iter().zip(&b[name]) {
            if (p - q).abs() > worst.0 {
                worst = ((p - q).abs(), name.clone());
            }
        }
    }
    assert!(compared > 10_000, "{compared} weights compared");
    assert!(worst.0 <= 1e-6, "largest difference {} in {}", worst.0, worst.1);
}

/// The children of `pid` (Linux).
fn children(pid: u32) -> Vec<u32> {
    std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children"))
        .unwrap_or_default()
        .split_whitespace()
        .map(|p| p.parse().unwrap())
        .collect()
}

fn rank_of(pid: u32) -> Option<String> {
    let env = std::fs::read(format!("/proc/{pid}/environ")).ok()?;
    env.split(|b| *b == 0)
        .find_map(|kv| kv.strip_prefix(b"RANK="))
        .map(|v| String::from_utf8_lossy(v).into_owned())
}

#[test]
fn a_killed_rank_stops_the_job_by_name_and_the_run_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let args = ["--threads", "1", "train", "--preset", "tiny", "--batch", "2", "--nproc", "2"];
    let mut job = command("md4all-depth")
        .args(args)
        .args(["--epochs", "1000", "--max-steps", "100000", "--run", &run.display().to_string()])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let second = run.join("checkpoints/step-00000004.safetensors");
    while !second.exists() {
        assert!(t0.elapsed() < Duration::from_secs(300), "no checkpoint after 300 s");
        assert!(job.try_wait().unwrap().is_none(), "the job ended early");
        std::thread::sleep(Duration::from_millis(50));
    }
    let ranks = children(job.id());
    assert_eq!(ranks.len(), 2, "two ranks: {ranks:?}");
    let victim = *ranks.iter().find(|p| rank_of(**p).as_deref() == Some("1")).expect("rank 1");
    // SAFETY: plain kill(2) of a process this test started (through the launcher).
    assert_eq!(unsafe { libc::kill(victim as i32, libc::SIGKILL) }, 0);
    let t_kill = Instant::now();
    let out = job.wait_with_output().unwrap();
    assert!(t_kill.elapsed() < Duration::from_secs(30), "the job stopped within the timeout");
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("rank 1 of 2 was killed by signal 9") && err.contains("the other ranks were stopped"),
        "{err}"
    );
    for p in ranks {
        assert!(!Path::new(&format!("/proc/{p}")).exists() || rank_of(p).is_none(), "rank {p} still runs");
    }
    // The newest checkpoint is whole: the run resumes from it, on two ranks again.
    let latest = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .filter_map(|e| e.unwrap().file_name().into_string().ok())
        .filter(|n| n.ends_with(".safetensors"))
        .max()
        .unwrap();
    let step: u64 = latest.trim_start_matches("step-").trim_end_matches(".safetensors").parse().unwrap();
    let resumed = run_ok(
        "md4all-depth",
        &[
            &args[..],
            &["--resume", "--max-steps", &(step + 2).to_string(), "--run", &run.display().to_string()],
        ]
        .concat(),
    );
    let v: serde_json::Value = serde_json::from_str(&resumed).unwrap();
    assert_eq!(v["steps_done"], 2, "{resumed}");
}
