//! Exporters: the synthetic world written in a real dataset's exact on-disk format
//! (`md4all-data export nuscenes|robotcar|bdd100k --world DIR --out DIR`). They are the fixtures
//! of the readers in `crate::real`: a world exported and read back must give the world again.
pub mod bdd100k;
pub mod nuscenes;
pub mod robotcar;

use crate::synth::WorldFile;
use anyhow::{bail, Context};
use std::path::Path;

/// Reads the world at `dir` (its `world.toml`), naming the folder when it holds none.
pub fn read_world(dir: &Path) -> anyhow::Result<WorldFile> {
    WorldFile::read(dir).with_context(|| {
        format!("{} holds no synthetic world (render one with `md4all-data synth --out DIR`)", dir.display())
    })
}

/// Refuses an output folder that exists and is not empty: an export never overwrites.
pub fn claim_empty(out: &Path) -> anyhow::Result<()> {
    if out.exists()
        && std::fs::read_dir(out).with_context(|| format!("reading {}", out.display()))?.next().is_some()
    {
        bail!("{} is not empty; choose an empty or new --out (nothing was overwritten)", out.display());
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))
}

/// A 32-hex-digit token, as nuScenes' look, from a hash of its parts.
pub fn token(seed: u64, kind: u64, a: u64, b: u64) -> String {
    use crate::synth::noise::hash;
    format!("{:016x}{:016x}", hash(seed, kind, a, b), hash(seed ^ 0x70CE, kind, a, b))
}
