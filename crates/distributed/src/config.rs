//! Where a process learns its place in the job: the variables torchrun or Slurm set.

use std::time::Duration;

use thiserror::Error;

/// The collective backend of a [`crate::ProcessGroup`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// Gloo over TCP, for CPU tensors (in `libtorch_cpu.so`).
    Gloo,
    /// NCCL, for CUDA tensors (in `libtorch_cuda.so`; needs the `nccl` feature).
    #[cfg(feature = "nccl")]
    Nccl,
}

/// The default for [`DistConfig::timeout`]: torch.distributed's default for Gloo and the
/// TCPStore, 30 minutes, long enough for a slow first step on a busy node.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(30 * 60);

/// Slurm sets no rendezvous port; deriving one from the job id keeps two jobs that share a node
/// off each other's port (the same idea as PyTorch Lightning's Slurm environment). The range
/// stays below the usual Linux ephemeral ports (32768 and up).
const SLURM_PORT_BASE: u16 = 10000;
const SLURM_PORT_SPAN: u64 = 20000;

/// One process's place in a data-parallel job and the rendezvous that joins them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DistConfig {
    /// This process's rank, `0..world_size`. Rank 0 hosts the TCPStore.
    pub rank: usize,
    /// The number of processes in the job.
    pub world_size: usize,
    /// The rank among the processes on this node, when the launcher says it (torchrun's
    /// `LOCAL_RANK`, Slurm's `SLURM_LOCALID`): the index of the GPU this process should use.
    pub local_rank: Option<usize>,
    /// Where rank 0's TCPStore listens (a host name or address that every rank can reach).
    pub master_addr: String,
    /// The TCPStore's port.
    pub master_port: u16,
    /// How long the rendezvous and each collective may take before they fail.
    pub timeout: Duration,
    /// The collective backend.
    pub backend: Backend,
}

/// A distributed environment that is set only in part, or set to something unusable.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum EnvError {
    /// A variable the launcher always sets together with others is absent.
    #[error("{present} is set but {missing} is not; {hint}")]
    Missing { present: &'static str, missing: &'static str, hint: &'static str },
    /// A variable does not parse as what it should hold.
    #[error("{name}={value:?} is not {expected}")]
    Invalid { name: &'static str, value: String, expected: &'static str },
    /// A rank is not below the world size.
    #[error("{rank_name}={rank} is not below {size_name}={size}")]
    RankOutOfRange { rank_name: &'static str, rank: usize, size_name: &'static str, size: usize },
}

impl DistConfig {
    /// A Gloo configuration with the default timeout, for a launcher of one's own (tests, a
    /// trainer that spawns its workers).
    pub fn new(rank: usize, world_size: usize, master_addr: impl Into<String>, master_port: u16) -> Self {
        Self {
            rank,
            world_size,
            local_rank: None,
            master_addr: master_addr.into(),
            master_port,
            timeout: DEFAULT_TIMEOUT,
            backend: Backend::Gloo,
        }
    }

    /// The backend for a trainer whose tensors live on CUDA (`cuda`) or on the CPU: NCCL for
    /// CUDA when the crate is built with the `nccl` feature, else Gloo (which all-reduces and
    /// broadcasts CUDA tensors too, through host memory: torch.distributed's backend table,
    /// https://pytorch.org/docs/stable/distributed.html#backends).
    pub fn with_backend_for(self, cuda: bool) -> Self {
        #[cfg(feature = "nccl")]
        if cuda {
            return Self { backend: Backend::Nccl, ..self };
        }
        let _ = cuda;
        self
    }

    /// Reads the process environment; see [`DistConfig::from_lookup`].
    pub fn from_env() -> Result<Option<Self>, EnvError> {
        // A variable that is set but not valid Unicode is passed on as-is so that the parser
        // reports it as invalid rather than as missing.
        Self::from_lookup(|name| std::env::var_os(name).map(|v| v.to_string_lossy().into_owned()))
    }

    /// Builds the configuration from the variables `get` returns.
    ///
    /// * torchrun (and any `env://` launcher): `RANK`, `WORLD_SIZE`, `MASTER_ADDR` and
    ///   `MASTER_PORT` are all required once `RANK` or `WORLD_SIZE` is set; `LOCAL_RANK` is
    ///   optional.
    /// * Slurm (`srun`), when neither `RANK` nor `WORLD_SIZE` is set: `SLURM_PROCID` and
    ///   `SLURM_NTASKS` are required once either is set; `SLURM_LOCALID` gives the local rank.
    ///   `MASTER_ADDR` falls back to `SLURM_LAUNCH_NODE_IPADDR` and `MASTER_PORT` to a port
    ///   derived from `SLURM_JOB_ID` (see the crate README for when that fallback is right).
    ///
    /// `Ok(None)` means neither launcher is present: a single, non-distributed process.
    pub fn from_lookup(get: impl Fn(&str) -> Option<String>) -> Result<Option<Self>, EnvError> {
        let get = |name: &str| get(name).filter(|v| !v.trim().is_empty());
        if get("RANK").is_some() || get("WORLD_SIZE").is_some() {
            Self::torchrun(&get).map(Some)
        } else if get("SLURM_PROCID").is_some() || get("SLURM_NTASKS").is_some() {
            Self::slurm(&get).map(Some)
        } else {
            Ok(None)
        }
    }

    fn torchrun(get: &impl Fn(&str) -> Option<String>) -> Result<Self, EnvError> {
        const HINT: &str = "torchrun sets RANK, WORLD_SIZE, MASTER_ADDR and MASTER_PORT together";
        let present = if get("RANK").is_some() { "RANK" } else { "WORLD_SIZE" };
        let required =
            |name: &'static str| get(name).ok_or(EnvError::Missing { present, missing: name, hint: HINT });
        let rank = parse_count("RANK", &required("RANK")?)?;
        let world_size = parse_world_size("WORLD_SIZE", &required("WORLD_SIZE")?)?;
        check_rank("RANK", rank, "WORLD_SIZE", world_size)?;
        let local_rank = match get("LOCAL_RANK") {
            Some(v) => Some(parse_count("LOCAL_RANK", &v)?),
            None => None,
        };
        if let Some(local) = local_rank {
            check_rank("LOCAL_RANK", local, "WORLD_SIZE", world_size)?;
        }
        let master_addr = required("MASTER_ADDR")?.trim().to_owned();
        let master_port = parse_port("MASTER_PORT", &required("MASTER_PORT")?)?;
        Ok(Self { local_rank, ..Self::new(rank, world_size, master_addr, master_port) })
    }

    fn slurm(get: &impl Fn(&str) -> Option<String>) -> Result<Self, EnvError> {
        const HINT: &str = "srun sets SLURM_PROCID, SLURM_NTASKS and SLURM_LOCALID together";
        let present = if get("SLURM_PROCID").is_some() { "SLURM_PROCID" } else { "SLURM_NTASKS" };
        let required =
            |name: &'static str| get(name).ok_or(EnvError::Missing { present, missing: name, hint: HINT });
        let rank = parse_count("SLURM_PROCID", &required("SLURM_PROCID")?)?;
        let world_size = parse_world_size("SLURM_NTASKS", &required("SLURM_NTASKS")?)?;
        check_rank("SLURM_PROCID", rank, "SLURM_NTASKS", world_size)?;
        let local_rank = parse_count("SLURM_LOCALID", &required("SLURM_LOCALID")?)?;
        check_rank("SLURM_LOCALID", local_rank, "SLURM_NTASKS", world_size)?;
        let master_addr = match get("MASTER_ADDR") {
            Some(addr) => addr.trim().to_owned(),
            None => get("SLURM_LAUNCH_NODE_IPADDR")
                .ok_or(EnvError::Missing {
                    present,
                    missing: "MASTER_ADDR",
                    hint: "set MASTER_ADDR to rank 0's host (SLURM_LAUNCH_NODE_IPADDR, the fallback, is unset too)",
                })?
                .trim()
                .to_owned(),
        };
        let master_port = match get("MASTER_PORT") {
            Some(port) => parse_port("MASTER_PORT", &port)?,
            None => {
                let job = get("SLURM_JOB_ID").ok_or(EnvError::Missing {
                    present,
                    missing: "MASTER_PORT",
                    hint: "set MASTER_PORT (SLURM_JOB_ID, which the fallback port is derived from, is unset too)",
                })?;
                let id: u64 = job.trim().parse().map_err(|_| EnvError::Invalid {
                    name: "SLURM_JOB_ID",
                    value: job.clone(),
                    expected: "a non-negative integer",
                })?;
                // The span keeps the sum below u16::MAX, so the narrowing cannot truncate.
                SLURM_PORT_BASE + (id % SLURM_PORT_SPAN) as u16
            }
        };
        Ok(Self { local_rank: Some(local_rank), ..Self::new(rank, world_size, master_addr, master_port) })
    }
}

fn parse_count(name: &'static str, value: &str) -> Result<usize, EnvError> {
    value.trim().parse().map_err(|_| EnvError::Invalid {
        name,
        value: value.to_owned(),
        expected: "a non-negative integer",
    })
}

fn parse_world_size(name: &'static str, value: &str) -> Result<usize, EnvError> {
    match value.trim().parse::<usize>() {
        Ok(n) if n > 0 => Ok(n),
        _ => Err(EnvError::Invalid { name, value: value.to_owned(), expected: "a positive integer" }),
    }
}

fn parse_port(name: &'static str, value: &str) -> Result<u16, EnvError> {
    match value.trim().parse::<u16>() {
        Ok(p) if p > 0 => Ok(p),
        _ => Err(EnvError::Invalid { name, value: value.to_owned(), expected: "a TCP port (1-65535)" }),
    }
}

fn check_rank(
    rank_name: &'static str,
    rank: usize,
    size_name: &'static str,
    size: usize,
) -> Result<(), EnvError> {
    if rank < size {
        Ok(())
    } else {
        Err(EnvError::RankOutOfRange { rank_name, rank, size_name, size })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn parse(vars: &[(&str, &str)]) -> Result<Option<DistConfig>, EnvError> {
        let map: HashMap<String, String> = vars.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        DistConfig::from_lookup(|name| map.get(name).cloned())
    }

    const TORCHRUN: &[(&str, &str)] = &[
        ("RANK", "3"),
        ("WORLD_SIZE", "8"),
        ("LOCAL_RANK", "1"),
        ("MASTER_ADDR", "node-a"),
        ("MASTER_PORT", "29500"),
    ];

    const SRUN: &[(&str, &str)] = &[
        ("SLURM_PROCID", "5"),
        ("SLURM_NTASKS", "8"),
        ("SLURM_LOCALID", "1"),
        ("SLURM_LAUNCH_NODE_IPADDR", "10.0.0.7"),
        ("SLURM_JOB_ID", "123456"),
    ];

    fn without<'a>(vars: &[(&'a str, &'a str)], name: &str) -> Vec<(&'a str, &'a str)> {
        vars.iter().copied().filter(|(k, _)| *k != name).collect()
    }

    fn with<'a>(vars: &[(&'a str, &'a str)], name: &'a str, value: &'a str) -> Vec<(&'a str, &'a str)> {
        let mut out = without(vars, name);
        out.push((name, value));
        out
    }

    #[test]
    fn nothing_set_is_a_single_process() {
        assert_eq!(parse(&[]), Ok(None));
        assert_eq!(parse(&[("PATH", "/bin"), ("LOCAL_RANK", "0")]), Ok(None));
    }

    #[test]
    fn torchrun_variables() {
        let cfg = parse(TORCHRUN).unwrap().unwrap();
        assert_eq!(
            cfg,
            DistConfig {
                rank: 3,
                world_size: 8,
                local_rank: Some(1),
                master_addr: "node-a".into(),
                master_port: 29500,
                timeout: DEFAULT_TIMEOUT,
                backend: Backend::Gloo,
            }
        );
        let cfg = parse(&without(TORCHRUN, "LOCAL_RANK")).unwrap().unwrap();
        assert_eq!(cfg.local_rank, None);
    }

    #[test]
    fn torchrun_wins_over_slurm() {
        let mut vars = TORCHRUN.to_vec();
        vars.extend_from_slice(SRUN);
        let cfg = parse(&vars).unwrap().unwrap();
        assert_eq!((cfg.rank, cfg.master_addr.as_str()), (3, "node-a"));
    }

    #[test]
    fn torchrun_partial_names_the_missing_variable() {
        for missing in ["RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"] {
            let err = parse(&without(TORCHRUN, missing)).unwrap_err();
            match &err {
                EnvError::Missing { missing: m, .. } => assert_eq!(*m, missing),
                other => panic!("{missing}: unexpected {other:?}"),
            }
            assert!(err.to_string().contains(missing), "{err}");
        }
        // An empty value counts as unset.
        let err = parse(&with(TORCHRUN, "MASTER_ADDR", "")).unwrap_err();
        assert!(matches!(err, EnvError::Missing { missing: "MASTER_ADDR", .. }), "{err:?}");
    }

    #[test]
    fn invalid_values_name_variable_and_value() {
        let cases = [
            ("RANK", "two"),
            ("RANK", "-1"),
            ("WORLD_SIZE", "0"),
            ("LOCAL_RANK", "x"),
            ("MASTER_PORT", "0"),
            ("MASTER_PORT", "70000"),
            ("MASTER_PORT", "http"),
        ];
        for (name, value) in cases {
            let err = parse(&with(TORCHRUN, name, value)).unwrap_err();
            assert!(
                matches!(&err, EnvError::Invalid { name: n, value: v, .. } if *n == name && v == value),
                "{name}={value}: unexpected {err:?}"
            );
            let text = err.to_string();
            assert!(text.contains(name) && text.contains(value), "{text}");
        }
    }

    #[test]
    fn rank_must_be_below_world_size() {
        let err = parse(&with(TORCHRUN, "RANK", "8")).unwrap_err();
        assert_eq!(
            err,
            EnvError::RankOutOfRange { rank_name: "RANK", rank: 8, size_name: "WORLD_SIZE", size: 8 }
        );
        let err = parse(&with(SRUN, "SLURM_PROCID", "9")).unwrap_err();
        assert!(err.to_string().contains("SLURM_PROCID=9"), "{err}");
    }

    #[test]
    fn slurm_variables_with_fallbacks() {
        let cfg = parse(SRUN).unwrap().unwrap();
        assert_eq!((cfg.rank, cfg.world_size, cfg.local_rank), (5, 8, Some(1)));
        assert_eq!(cfg.master_addr, "10.0.0.7");
        assert_eq!(cfg.master_port, 10000 + (123456 % 20000) as u16);
    }

    #[test]
    fn slurm_master_variables_win_over_fallbacks() {
        let vars = with(&with(SRUN, "MASTER_ADDR", "node-b"), "MASTER_PORT", "40000");
        let cfg = parse(&vars).unwrap().unwrap();
        assert_eq!((cfg.master_addr.as_str(), cfg.master_port), ("node-b", 40000));
    }

    #[test]
    fn slurm_partial_or_without_rendezvous() {
        for missing in ["SLURM_PROCID", "SLURM_NTASKS", "SLURM_LOCALID"] {
            let err = parse(&without(SRUN, missing)).unwrap_err();
            assert!(matches!(err, EnvError::Missing { missing: m, .. } if m == missing), "{err:?}");
        }
        let err = parse(&without(SRUN, "SLURM_LAUNCH_NODE_IPADDR")).unwrap_err();
        assert!(matches!(err, EnvError::Missing { missing: "MASTER_ADDR", .. }), "{err:?}");
        let err = parse(&without(SRUN, "SLURM_JOB_ID")).unwrap_err();
        assert!(matches!(err, EnvError::Missing { missing: "MASTER_PORT", .. }), "{err:?}");
        let err = parse(&with(SRUN, "SLURM_JOB_ID", "abc")).unwrap_err();
        assert!(err.to_string().contains("SLURM_JOB_ID=\"abc\""), "{err}");
    }
}
