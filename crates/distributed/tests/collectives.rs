//! Collectives between ranks that are threads of this process, each with its own TCPStore
//! client and Gloo process group, talking over loopback TCP as separate processes would.

mod common;

use std::thread;
use std::time::{Duration, Instant};

use common::{config, free_port, run_ranks};
use md4all_distributed::ProcessGroup;
use tch::{Device, Kind, Tensor};

const TIMEOUT: Duration = Duration::from_secs(60);

fn values(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(t.to_kind(Kind::Double).reshape([-1])).unwrap()
}

#[test]
fn all_reduce_sum_adds_every_rank() {
    let results = run_ranks(2, TIMEOUT, |pg| {
        let r = pg.rank() as f32;
        // Different shapes and dtypes in one call: each tensor is its own collective.
        let mut tensors = vec![
            Tensor::from_slice(&[1.0f32 + r, 2.0, 3.0 * (r + 1.0)]),
            Tensor::from_slice(&[10i64 * (pg.rank() as i64 + 1); 4]).reshape([2, 2]),
            Tensor::from_slice(&[0.5f64 * (r as f64)]),
        ];
        pg.all_reduce_sum(&mut tensors).unwrap();
        (pg.rank(), pg.world_size(), tensors.iter().map(values).collect::<Vec<_>>())
    });
    for (rank, (r, world, got)) in results.into_iter().enumerate() {
        assert_eq!((r, world), (rank, 2));
        assert_eq!(got, vec![vec![3.0, 4.0, 9.0], vec![30.0; 4], vec![0.5]], "rank {rank}");
    }
}

#[test]
fn all_reduce_mean_and_broadcast() {
    let results = run_ranks(3, TIMEOUT, |pg| {
        let r = pg.rank() as f32;
        let mut mean = vec![Tensor::from_slice(&[r, 2.0 * r])];
        pg.all_reduce_mean(&mut mean).unwrap();
        let mut from_root =
            vec![Tensor::from_slice(&[100.0f32 + r, -r]), Tensor::from_slice(&[pg.rank() as i32 * 7; 3])];
        pg.broadcast(&mut from_root, 1).unwrap();
        let mut ints = vec![Tensor::from_slice(&[1i32])];
        let mean_err = pg.all_reduce_mean(&mut ints).unwrap_err();
        pg.barrier().unwrap();
        (values(&mean[0]), from_root.iter().map(values).collect::<Vec<_>>(), mean_err.to_string())
    });
    for (rank, (mean, from_root, mean_err)) in results.into_iter().enumerate() {
        assert_eq!(mean, vec![1.0, 2.0], "rank {rank}");
        assert_eq!(from_root, vec![vec![101.0, -1.0], vec![7.0; 3]], "rank {rank}");
        assert!(
            mean_err.contains("all_reduce_mean") && mean_err.contains(&format!("rank {rank} of 3")),
            "{mean_err}"
        );
    }
}

/// Parameters with gradients that differ by rank, in two dtypes and over several buckets; one
/// has no gradient on any rank and must be left alone.
fn model(rank: usize) -> Vec<Tensor> {
    let shapes: [(&[i64], Kind); 5] = [
        (&[3, 4], Kind::Float),
        (&[5], Kind::Double),
        (&[2, 2, 2], Kind::Float),
        (&[7], Kind::Float),
        (&[6], Kind::Float),
    ];
    let params: Vec<Tensor> = shapes
        .iter()
        .map(|(shape, kind)| Tensor::zeros(*shape, (*kind, Device::Cpu)).set_requires_grad(true))
        .collect();
    let weight = (rank + 1) as f64;
    let mut loss = Tensor::zeros([], (Kind::Double, Device::Cpu));
    for (i, p) in params.iter().enumerate() {
        if i == 3 {
            continue; // unused parameter: no gradient on any rank
        }
        let n = p.numel() as i64;
        let ramp = Tensor::arange(n, (Kind::Double, Device::Cpu)).reshape(p.size()) + i as f64;
        // d loss / d p = weight * ramp, so each rank's gradient is known exactly.
        loss += (p.to_kind(Kind::Double) * ramp * weight).sum(Kind::Double);
    }
    loss.backward();
    params
}

#[test]
fn average_gradients_matches_the_hand_mean() {
    let world = 2;
    let results = run_ranks(world, TIMEOUT, move |pg| {
        let params = model(pg.rank());
        // 48 bytes: the 12-float and 8-float gradients land in separate f32 buckets, next to
        // the f64 one; a larger limit packs them together. Both must give the same mean.
        pg.average_gradients(&params, 48).unwrap();
        let small: Vec<Vec<f64>> =
            params.iter().filter(|p| p.grad().defined()).map(|p| values(&p.grad())).collect();
        let params = model(pg.rank());
        pg.average_gradients(&params, 1 << 20).unwrap();
        let large: Vec<Vec<f64>> =
            params.iter().filter(|p| p.grad().defined()).map(|p| values(&p.grad())).collect();
        let undefined = !params[3].grad().defined();
        let kinds: Vec<Kind> =
            params.iter().filter(|p| p.grad().defined()).map(|p| p.grad().kind()).collect();
        (small, large, undefined, kinds)
    });
    // Mean over ranks of (rank + 1) * ramp is 1.5 * ramp for two ranks.
    let mean_weight = (1..=world).sum::<usize>() as f64 / world as f64;
    let expected: Vec<Vec<f64>> = [(12, 0), (5, 1), (8, 2), (6, 4)]
        .iter()
        .map(|&(n, i)| (0..n).map(|k| mean_weight * (k + i) as f64).collect())
        .collect();
    for (rank, (small, large, undefined, kinds)) in results.into_iter().enumerate() {
        assert_eq!(small, expected, "rank {rank}, small buckets");
        assert_eq!(large, expected, "rank {rank}, one bucket per dtype");
        assert!(undefined, "rank {rank}: the unused parameter gained a gradient");
        assert_eq!(kinds, vec![Kind::Float, Kind::Double, Kind::Float, Kind::Float]);
    }
}

#[test]
fn gradient_on_some_ranks_only_is_an_error_on_all() {
    let results = run_ranks(2, TIMEOUT, |pg| {
        let p = Tensor::zeros([3], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        if pg.rank() == 1 {
            (&p * 2.0).sum(Kind::Float).backward();
        }
        pg.average_gradients(&[p], 1024).unwrap_err().to_string()
    });
    for (rank, err) in results.into_iter().enumerate() {
        assert!(err.contains("parameter 0 has a gradient on 1 of 2 ranks"), "rank {rank}: {err}");
    }
}

#[test]
fn broadcast_parameters_copies_rank_0() {
    let results = run_ranks(2, TIMEOUT, |pg| {
        let r = pg.rank() as f32;
        let params = vec![
            Tensor::from_slice(&[1.0f32 + r, 2.0 + r]).set_requires_grad(true),
            Tensor::from_slice(&[5.0f64 * (r as f64 + 1.0)]).set_requires_grad(true),
        ];
        pg.broadcast_parameters(&params).unwrap();
        // Still leaves that train: the broadcast wrote them without recording a graph.
        let leaves = params.iter().all(|p| p.requires_grad() && p.is_leaf());
        (params.iter().map(values).collect::<Vec<_>>(), leaves)
    });
    for (rank, (got, leaves)) in results.into_iter().enumerate() {
        assert_eq!(got, vec![vec![1.0, 2.0], vec![5.0]], "rank {rank}");
        assert!(leaves, "rank {rank}");
    }
}

#[test]
fn invalid_arguments_are_errors_not_crashes() {
    let results = run_ranks(2, TIMEOUT, |pg| {
        let strided = Tensor::arange(6, (Kind::Float, Device::Cpu)).reshape([2, 3]).transpose(0, 1);
        let not_contiguous = pg.all_reduce_sum(&mut [strided]).unwrap_err().to_string();
        let bad_root =
            pg.broadcast(&mut [Tensor::zeros([1], (Kind::Float, Device::Cpu))], 2).unwrap_err().to_string();
        let zero_bucket = pg.average_gradients(&[], 0).unwrap_err().to_string();
        // The group still works: none of the errors reached the peers.
        let mut ok = [Tensor::from_slice(&[1.0f32])];
        pg.all_reduce_sum(&mut ok).unwrap();
        (not_contiguous, bad_root, zero_bucket, values(&ok[0]))
    });
    for (rank, (not_contiguous, bad_root, zero_bucket, ok)) in results.into_iter().enumerate() {
        assert!(
            not_contiguous.contains("not contiguous") && not_contiguous.contains(&format!("rank {rank}")),
            "{not_contiguous}"
        );
        assert!(bad_root.contains("root 2 is not a rank"), "{bad_root}");
        assert!(zero_bucket.contains("bucket_bytes"), "{zero_bucket}");
        assert_eq!(ok, vec![2.0]);
    }
}

const SHORT: Duration = Duration::from_secs(3);

#[test]
fn a_rank_that_never_joins_times_out() {
    let start = Instant::now();
    let err = match ProcessGroup::new(&config(0, 2, free_port(), SHORT)) {
        Ok(_) => panic!("rank 0 joined a world of 2 alone"),
        Err(e) => e,
    };
    let elapsed = start.elapsed();
    assert!(elapsed >= Duration::from_secs(2), "gave up after {elapsed:?}, before the timeout");
    assert!(elapsed < Duration::from_secs(20), "took {elapsed:?} for a 3 s timeout");
    assert_eq!((err.rank, err.world_size), (0, 2));
    assert_eq!(err.op, "TCPStore rendezvous", "{err}");
}

#[test]
fn a_rank_that_skips_a_collective_times_out() {
    let port = free_port();
    let peer = thread::spawn(move || {
        let pg = ProcessGroup::new(&config(1, 2, port, SHORT)).unwrap();
        // Joins the group but never all-reduces; stays alive past rank 0's timeout, so that the
        // failure is the timeout and not a closed connection.
        thread::sleep(SHORT + Duration::from_secs(2));
        drop(pg);
    });
    let pg = ProcessGroup::new(&config(0, 2, port, SHORT)).unwrap();
    let start = Instant::now();
    let err = pg.all_reduce_sum(&mut [Tensor::ones([4], (Kind::Float, Device::Cpu))]).unwrap_err();
    let elapsed = start.elapsed();
    assert!(elapsed >= Duration::from_secs(2) && elapsed < Duration::from_secs(20), "{elapsed:?}");
    assert_eq!((err.op, err.rank), ("all_reduce_sum", 0), "{err}");
    assert!(err.message.to_lowercase().contains("timed out"), "{err}");
    drop(pg);
    peer.join().unwrap();
}

/// Several process groups in one process, each starting its collectives at the same moment as
/// the others. libtorch's flight recorder, shared by every group of a process, registers a
/// group on its first collective without a lock (`recordWithResetEnabled` in
/// torch/csrc/distributed/c10d/FlightRecorderDetail.hpp); the shim serializes the launches so
/// that the registrations cannot corrupt the recorder's map and crash the process.
#[test]
fn groups_in_one_process_launch_side_by_side() {
    let groups = 8;
    for round in 0..ROUNDS {
        // Every rank of every group waits here once its group is built, so that the first
        // collectives, which register the groups, start together.
        let start = std::sync::Arc::new(std::sync::Barrier::new(2 * groups));
        let handles: Vec<_> = (0..groups)
            .map(|g| {
                let start = start.clone();
                thread::spawn(move || {
                    run_ranks(2, TIMEOUT, move |pg| {
                        start.wait();
                        let mut t = [Tensor::from_slice(&[(g * 100 + pg.rank()) as f32])];
                        pg.all_reduce_sum(&mut t).unwrap();
                        values(&t[0])[0]
                    })
                })
            })
            .collect();
        for (g, h) in handles.into_iter().enumerate() {
            let expected = (2 * g * 100 + 1) as f64;
            assert_eq!(h.join().unwrap(), vec![expected; 2], "round {round}, group {g}");
        }
    }
}

const ROUNDS: usize = 5;
