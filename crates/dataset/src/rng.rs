//! Counter-based randomness for the data pipeline: a stream is a hash of (seed, epoch, index,
//! purpose), so every draw of a sample is fixed by where it sits in the run, whatever the worker
//! thread or the order samples are loaded in, and a resumed run sees the same stream.
use crate::synth::noise::hash;

/// One sample's random stream.
#[derive(Debug, Clone)]
pub struct SampleRng {
    key: u64,
    counter: u64,
}

/// What a stream is for, so the mixer, jitter, flip and noise never share draws.
#[derive(Debug, Clone, Copy)]
#[repr(u64)]
pub enum Purpose {
    Mix = 1,
    Jitter = 2,
    Flip = 3,
    Noise = 4,
    Crop = 5,
    Shuffle = 6,
}

impl SampleRng {
    pub fn new(seed: u64, epoch: u64, index: u64, purpose: Purpose) -> Self {
        Self { key: hash(seed, epoch, index, purpose as u64), counter: 0 }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.counter += 1;
        hash(self.key, self.counter, 0, 0)
    }

    /// Uniform in [0, 1) with 53 bits.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform in 0..n.
    pub fn below(&mut self, n: usize) -> usize {
        ((self.uniform() * n as f64) as usize).min(n.saturating_sub(1))
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64) + 0.5 / (1u64 << 53) as f64;
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// A uniformly random permutation of 0..n (Fisher–Yates).
    pub fn permutation(&mut self, n: usize) -> Vec<usize> {
        let mut p: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            let j = self.below(i + 1);
            p.swap(i, j);
        }
        p
    }
}
