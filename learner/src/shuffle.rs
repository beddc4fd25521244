//! Minibatch order: a seeded SplitMix64 whose whole state is one `u64`, so a
//! checkpoint resumes the same permutations (bit-identical resume needs it).

use tch::{Device, Tensor};

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Shuffler {
    pub state: u64,
}

impl Shuffler {
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    fn next(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// A second stream, seeded from this one's next draw: for work that runs
    /// beside this stream's, so that neither's draws depend on when the
    /// other takes them.
    pub fn fork(&mut self) -> Self {
        Self::new(self.next())
    }

    /// `n` draws from U[0, 1) as f32 (24 random bits each).
    pub fn uniform(&mut self, n: usize, device: Device) -> Tensor {
        let draws: Vec<f32> = (0..n).map(|_| (self.next() >> 40) as f32 / (1u64 << 24) as f32).collect();
        Tensor::from_slice(&draws).to_device(device)
    }

    /// A uniform random permutation of 0..n (Fisher–Yates), as i64 indices.
    pub fn permutation(&mut self, n: usize, device: Device) -> Tensor {
        let mut order: Vec<i64> = (0..n as i64).collect();
        for i in (1..n).rev() {
            let j = (self.next() % (i as u64 + 1)) as usize;
            order.swap(i, j);
        }
        Tensor::from_slice(&order).to_device(device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn permutations_are_permutations_and_reproducible() {
        let mut a = Shuffler::new(7);
        let p: Vec<i64> = Vec::try_from(&a.permutation(50, Device::Cpu)).unwrap();
        let mut sorted = p.clone();
        sorted.sort();
        assert_eq!(sorted, (0..50).collect::<Vec<_>>());
        assert_ne!(p, sorted);
        let q: Vec<i64> = Vec::try_from(&Shuffler::new(7).permutation(50, Device::Cpu)).unwrap();
        assert_eq!(p, q);
    }

    #[test]
    fn uniform_draws_lie_in_the_unit_interval_and_fill_it() {
        let draws: Vec<f32> = Vec::try_from(&Shuffler::new(3).uniform(10_000, Device::Cpu)).unwrap();
        assert!(draws.iter().all(|&u| (0.0..1.0).contains(&u)));
        let mean = draws.iter().sum::<f32>() / draws.len() as f32;
        assert!((mean - 0.5).abs() < 0.01, "mean {mean}");
        assert!(draws.iter().any(|&u| u < 0.01) && draws.iter().any(|&u| u > 0.99));
    }
}
