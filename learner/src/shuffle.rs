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
}
