//! CycleGAN's image history pool (size 50): until full, store and return each new image; then,
//! with probability ½, return a random stored image and keep the new one in its place, else
//! return the new image. One pool per image kind and domain (md4all preset). Its draws come from
//! the counter-based RNG, and its contents are saved in checkpoints, so resume stays exact.
use md4all_dataset::rng::{Purpose, SampleRng};
use tch::Tensor;

pub struct ImagePool {
    pub size: usize,
    pub images: Vec<Tensor>,
}

impl ImagePool {
    pub fn new(size: usize) -> Self {
        Self { size, images: Vec::new() }
    }

    /// The images a discriminator sees for the batch `fakes` ([B, 3, H, W], detached) at `step`;
    /// `salt` tells the pools apart.
    pub fn query(&mut self, fakes: &Tensor, seed: u64, step: u64, salt: u64) -> Tensor {
        if self.size == 0 {
            return fakes.shallow_clone();
        }
        let mut rng = SampleRng::new(seed ^ salt.wrapping_mul(0x9E37_79B9), step, salt, Purpose::Crop);
        let mut out = Vec::new();
        for i in 0..fakes.size()[0] {
            let img = fakes.get(i).detach().copy();
            if self.images.len() < self.size {
                self.images.push(img.shallow_clone());
                out.push(img);
            } else if rng.uniform() < 0.5 {
                let j = rng.below(self.size);
                let old = std::mem::replace(&mut self.images[j], img);
                out.push(old);
            } else {
                out.push(img);
            }
        }
        Tensor::stack(&out, 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fills_then_swaps_half_the_time() {
        let mut pool = ImagePool::new(3);
        let img = |v: f64| Tensor::full([1, 1, 1, 1], v, (tch::Kind::Float, tch::Device::Cpu));
        for (step, v) in [1.0, 2.0, 3.0].into_iter().enumerate() {
            let out = pool.query(&img(v), 0, step as u64, 1);
            assert_eq!(out.double_value(&[0, 0, 0, 0]), v, "a filling pool returns the new image");
        }
        assert_eq!(pool.images.len(), 3);
        let mut swapped = 0;
        for step in 3..403u64 {
            let v = step as f64;
            let out = pool.query(&img(v), 0, step, 1).double_value(&[0, 0, 0, 0]);
            if out != v {
                swapped += 1;
                assert!(out < v, "a returned image was stored earlier");
            }
            assert_eq!(pool.images.len(), 3);
        }
        assert!((150..250).contains(&swapped), "{swapped} of 400 swapped");
    }
}
