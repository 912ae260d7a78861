//! Counter-based randomness for the data pipeline: a stream is a hash of (seed, epoch, index,
//! purpose), so every draw of a sample is fixed by where it sits in the run, whatever the worker
//! thread or the order samples are loaded in, and a resumed run sees the same stream.
use crate::synth::noise::{hash, mix};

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

/// A SplitMix64 stream: one [`mix`] per 64-bit draw, for the long runs of draws one sample
/// needs at once (a noise field holds one value per pixel and channel). It is seeded from a
/// [`SampleRng`] draw, so it is as reproducible as the sample's own stream.
#[derive(Debug, Clone)]
pub struct StreamRng {
    state: u64,
}

impl StreamRng {
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// Uniform in [0, 1) with 53 bits.
    pub fn uniform(&mut self) -> f64 {
        (rand_core::RngCore::next_u64(self) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

impl rand_core::RngCore for StreamRng {
    fn next_u32(&mut self) -> u32 {
        (self.next_u64() >> 32) as u32
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix(self.state)
    }

    fn fill_bytes(&mut self, dest: &mut [u8]) {
        rand_core::impls::fill_bytes_via_next(self, dest)
    }

    fn try_fill_bytes(&mut self, dest: &mut [u8]) -> Result<(), rand_core::Error> {
        self.fill_bytes(dest);
        Ok(())
    }
}
