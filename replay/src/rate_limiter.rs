//! Samples-per-insert rate limiting, after Reverb's `SampleToInsertRatio`.
//!
//! With `spi` samples per insert, the limiter keeps the excess
//! `inserts·spi − samples` within `[spi·min_size − error_buffer,
//! spi·min_size + error_buffer]` once `min_size` items are in: inserts wait
//! when actors run ahead of the learner, samples wait when the learner runs
//! ahead of the actors, and `error_buffer` is the slack either side may take.
//! Until `min_size` items have been inserted, sampling waits and inserting
//! is free.
//!
//! Items here are chunks of many samples, where Reverb's are single ones:
//! while the excess is below its centre `spi·min_size` (the learner is
//! short of samples), an insert goes in whatever its size. Otherwise a
//! chunk larger than the slack left would wait for a sample that waits for
//! it (the learner asks for a batch the table does not hold yet), and
//! both ends would wait forever. The excess may so pass its upper bound by
//! at most one chunk.

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RateLimiter {
    pub samples_per_insert: f64,
    pub min_size: u64,
    pub error_buffer: f64,
}

impl RateLimiter {
    /// No limit beyond a minimum size: inserting and sampling never wait
    /// once `min_size` items are in.
    pub fn min_size(min_size: u64) -> Self {
        Self { samples_per_insert: 1.0, min_size, error_buffer: f64::INFINITY }
    }

    fn bounds(&self) -> (f64, f64) {
        let centre = self.samples_per_insert * self.min_size as f64;
        (centre - self.error_buffer, centre + self.error_buffer)
    }

    /// May `n` more items be inserted, given the counts so far?
    pub fn may_insert(&self, inserts: u64, samples: u64, n: u64) -> bool {
        if inserts + n <= self.min_size {
            return true;
        }
        let excess = inserts as f64 * self.samples_per_insert - samples as f64;
        if excess < self.samples_per_insert * self.min_size as f64 {
            return true;
        }
        let (_, max) = self.bounds();
        (inserts + n) as f64 * self.samples_per_insert - samples as f64 <= max
    }

    /// May `n` more items be sampled, given the counts so far?
    pub fn may_sample(&self, inserts: u64, samples: u64, n: u64) -> bool {
        if inserts < self.min_size {
            return false;
        }
        let (min, _) = self.bounds();
        inserts as f64 * self.samples_per_insert - (samples + n) as f64 >= min
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_waits_for_min_size_then_follows_the_ratio() {
        // spi 2, min size 10, buffer 4: excess must stay within [16, 24].
        let limiter = RateLimiter { samples_per_insert: 2.0, min_size: 10, error_buffer: 4.0 };
        assert!(!limiter.may_sample(9, 0, 1));
        assert!(limiter.may_sample(10, 0, 4)); // 20 − 4 = 16 ≥ 16
        assert!(!limiter.may_sample(10, 0, 5)); // 20 − 5 = 15 < 16
        // Inserting beyond min size: 12·2 − 0 = 24 ≤ 24, 13·2 = 26 > 24.
        assert!(limiter.may_insert(11, 0, 1));
        assert!(!limiter.may_insert(12, 0, 1));
        assert!(limiter.may_insert(12, 2, 1)); // 26 − 2 = 24
    }

    #[test]
    fn a_chunk_larger_than_the_slack_goes_in_while_the_learner_is_short() {
        // Local mode's limiter at batch B = 2 048: min size B, buffer B. The
        // learner took 3 batches and 1 700 samples wait: it needs 2 048 to
        // take the next, so a chunk of 2 560 must go in, past 2B.
        let limiter = RateLimiter { samples_per_insert: 1.0, min_size: 2048, error_buffer: 2048.0 };
        let (inserts, samples) = (3 * 2048 + 1700, 3 * 2048);
        assert!(limiter.may_insert(inserts, samples, 2560));
        assert!(limiter.may_sample(inserts + 2560, samples, 2048));
        // With the learner's batch waiting, the bound holds again.
        assert!(!limiter.may_insert(inserts + 2560, samples, 2560));
    }

    #[test]
    fn min_size_only_never_blocks_after_filling() {
        let limiter = RateLimiter::min_size(3);
        assert!(!limiter.may_sample(2, 0, 1));
        assert!(limiter.may_sample(3, 1_000_000, 1_000));
        assert!(limiter.may_insert(1_000_000, 0, 1_000));
    }
}
