//! The three tables of design §2: `expert` (static, uniform or stratified),
//! `rollout` (on-policy FIFO with a maximum policy lag, each sample served
//! once) and `generated` (recent generated pairs, uniform with replacement).
//!
//! Tables are plain data structures; waiting, deadlines and transports live
//! in the service around them.

use crate::rate_limiter::RateLimiter;
use crate::store::{ChunkError, Layout, Store, validate};
use cusgail_proto::cusgail::v1::TrajectoryChunk;

/// A small deterministic generator for sampling indices (splitmix64).
#[derive(Clone, Debug)]
pub struct IndexRng(u64);

impl IndexRng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// Uniform in `0..n` (n > 0), by Lemire's multiply-shift.
    pub fn below(&mut self, n: usize) -> usize {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        ((z as u128 * n as u128) >> 64) as usize
    }
}

/// How the expert table draws samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExpertSampling {
    Uniform,
    /// Each (driver style, CIL command) stratum present is equally likely,
    /// then uniform within it: rare styles and branches are not drowned out.
    Stratified,
}

/// Static expert samples.
#[derive(Clone, Debug)]
pub struct ExpertTable {
    store: Store,
    sampling: ExpertSampling,
    all: Partition,
    /// (recorded, synthesized) samples apart, where DSD's are present.
    split: Option<(Partition, Partition)>,
}

/// Some of the expert table's samples, by position and by stratum.
#[derive(Clone, Debug, Default)]
struct Partition {
    positions: Vec<usize>,
    /// Sample positions of each (style, command) stratum, in key order.
    strata: Vec<((u32, u32), Vec<usize>)>,
}

impl Partition {
    fn of(store: &Store, keep: impl Fn(usize) -> bool) -> Self {
        let mut partition = Self::default();
        for i in (0..store.len()).filter(|&i| keep(i)) {
            partition.positions.push(i);
            let key = (store.style(i), store.command(i));
            match partition.strata.binary_search_by(|(k, _)| k.cmp(&key)) {
                Ok(at) => partition.strata[at].1.push(i),
                Err(at) => partition.strata.insert(at, (key, vec![i])),
            }
        }
        partition
    }

    /// One position (the partition is not empty).
    fn draw(&self, sampling: ExpertSampling, rng: &mut IndexRng) -> usize {
        match sampling {
            ExpertSampling::Uniform => self.positions[rng.below(self.positions.len())],
            ExpertSampling::Stratified => {
                let stratum = &self.strata[rng.below(self.strata.len())].1;
                stratum[rng.below(stratum.len())]
            }
        }
    }
}

/// Why the expert table cannot serve a batch with the share asked for.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ShareError {
    #[error("synthesized_share must be in [0, 1] (got {0})")]
    OutOfRange(f64),
    #[error(
        "a synthesized share of {0} was asked for, but the expert table holds no synthesized samples \
         (give replay a data set made by `cusgail data synthesize`)"
    )]
    NoSynthesized(f64),
    #[error("a synthesized share of {0} was asked for, but the expert table holds only synthesized samples")]
    NoRecorded(f64),
}

impl ExpertTable {
    /// Builds the table from validated chunks (all of them, or an error).
    pub fn new(layout: Layout, chunks: &[TrajectoryChunk], sampling: ExpertSampling) -> Result<Self, ChunkError> {
        for chunk in chunks {
            validate(chunk, layout)?;
        }
        let total: usize = chunks.iter().map(|c| c.samples as usize).sum();
        let mut store = Store::new(layout, total.max(1));
        for chunk in chunks {
            store.push(chunk);
        }
        let all = Partition::of(&store, |_| true);
        let split = (0..store.len()).any(|i| store.synthesized(i)).then(|| {
            (Partition::of(&store, |i| !store.synthesized(i)), Partition::of(&store, |i| store.synthesized(i)))
        });
        Ok(Self { store, sampling, all, split })
    }

    /// How many of the samples DSD synthesized.
    pub fn synthesized(&self) -> usize {
        self.split.as_ref().map_or(0, |(_, synthesized)| synthesized.positions.len())
    }

    pub fn len(&self) -> usize {
        self.store.len()
    }

    pub fn is_empty(&self) -> bool {
        self.store.is_empty()
    }

    /// The (style, command) strata and their sizes.
    pub fn strata(&self) -> impl Iterator<Item = ((u32, u32), usize)> + '_ {
        self.all.strata.iter().map(|(k, v)| (*k, v.len()))
    }

    /// `n` samples with replacement; None if the table is empty. With a
    /// `synthesized_share`, each sample is a synthesized one with that
    /// probability and a recorded one otherwise (each drawn as `sampling`
    /// says among its own kind); without, all samples are drawn alike.
    pub fn sample(
        &self,
        n: usize,
        synthesized_share: Option<f64>,
        rng: &mut IndexRng,
    ) -> Result<Option<TrajectoryChunk>, ShareError> {
        if self.is_empty() {
            return Ok(None);
        }
        let sampling = self.sampling;
        let indices: Vec<usize> = match (synthesized_share, &self.split) {
            (Some(share), _) if !(0.0..=1.0).contains(&share) => return Err(ShareError::OutOfRange(share)),
            (None, _) | (Some(0.0), None) => (0..n).map(|_| self.all.draw(sampling, rng)).collect(),
            (Some(share), None) => return Err(ShareError::NoSynthesized(share)),
            (Some(share), Some((recorded, _))) if share < 1.0 && recorded.positions.is_empty() => {
                return Err(ShareError::NoRecorded(share));
            }
            (Some(share), Some((recorded, synthesized))) => {
                // Exact in 2⁻⁵³ steps: a share of 1 always draws synthesized.
                const STEPS: usize = 1 << 53;
                let threshold = (share * STEPS as f64) as usize;
                (0..n)
                    .map(|_| {
                        let kind = if rng.below(STEPS) < threshold { synthesized } else { recorded };
                        kind.draw(sampling, rng)
                    })
                    .collect()
            }
        };
        Ok(Some(self.store.gather(&indices)))
    }

    pub fn store(&self) -> &Store {
        &self.store
    }
}

/// Policy lag of served samples, in weight versions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Lag {
    pub min: u64,
    pub max: u64,
    pub sum: u64,
    pub samples: u64,
}

impl Lag {
    /// No samples yet.
    pub const NONE: Lag = Lag { min: u64::MAX, max: 0, sum: 0, samples: 0 };

    /// Both sets of samples together.
    pub fn merge(self, other: Lag) -> Lag {
        Lag {
            min: self.min.min(other.min),
            max: self.max.max(other.max),
            sum: self.sum + other.sum,
            samples: self.samples + other.samples,
        }
    }

    /// The smallest lag, 0 when there are no samples.
    pub fn min_or_zero(&self) -> u64 {
        if self.samples == 0 { 0 } else { self.min }
    }

    /// The mean lag, 0 when there are no samples.
    pub fn mean(&self) -> f64 {
        self.sum as f64 / self.samples.max(1) as f64
    }
}

/// On-policy FIFO: samples are served once, oldest first; samples more than
/// `max_policy_lag` versions behind the learner are dropped unserved.
#[derive(Clone, Debug)]
pub struct RolloutTable {
    store: Store,
    pub max_policy_lag: u64,
    pub limiter: RateLimiter,
    pub inserts: u64,
    pub samples: u64,
    pub dropped_stale: u64,
    pub dropped_full: u64,
}

impl RolloutTable {
    pub fn new(layout: Layout, capacity: usize, max_policy_lag: u64, limiter: RateLimiter) -> Self {
        Self {
            store: Store::new(layout, capacity),
            max_policy_lag,
            limiter,
            inserts: 0,
            samples: 0,
            dropped_stale: 0,
            dropped_full: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.store.len()
    }

    pub fn is_empty(&self) -> bool {
        self.store.is_empty()
    }

    pub fn store(&self) -> &Store {
        &self.store
    }

    /// May a chunk of `n` samples go in now (rate limiter)?
    pub fn may_insert(&self, n: u64) -> bool {
        self.limiter.may_insert(self.inserts, self.consumed(), n)
    }

    /// Samples that left the table: served, or dropped (stale or full). The
    /// rate limiter counts them all, or actors whose samples went stale
    /// would wait for a learner that will never take them.
    fn consumed(&self) -> u64 {
        self.samples + self.dropped_stale + self.dropped_full
    }

    /// Stores a validated chunk. A full table drops its oldest samples.
    pub fn insert(&mut self, chunk: &TrajectoryChunk) -> Result<(), ChunkError> {
        validate(chunk, self.store.layout())?;
        self.dropped_full += self.store.push(chunk) as u64;
        self.inserts += chunk.samples as u64;
        Ok(())
    }

    /// Drops samples too old for the learner at `current_version`.
    fn drop_stale(&mut self, current_version: u64) {
        let oldest_allowed = current_version.saturating_sub(self.max_policy_lag);
        // FIFO order is insertion order; versions can interleave across
        // actors, so scan the whole queue front and stop at the first fresh one.
        let mut stale = 0;
        while stale < self.store.len() && self.store.policy_version(stale) < oldest_allowed {
            stale += 1;
        }
        self.store.pop_front(stale);
        self.dropped_stale += stale as u64;
    }

    /// Takes the `n` oldest fresh samples if there are that many and the rate
    /// limiter allows; otherwise None (the caller waits and retries).
    pub fn take(&mut self, n: usize, current_version: u64) -> Option<(TrajectoryChunk, Lag)> {
        self.drop_stale(current_version);
        if self.store.len() < n || !self.limiter.may_sample(self.inserts, self.consumed(), n as u64) {
            return None;
        }
        let indices: Vec<usize> = (0..n).collect();
        let chunk = self.store.gather(&indices);
        self.store.pop_front(n);
        self.samples += n as u64;
        let lags = chunk.policy_version.iter().map(|v| current_version.saturating_sub(*v));
        let lag = lags.fold(Lag::NONE, |l, x| l.merge(Lag { min: x, max: x, sum: x, samples: 1 }));
        Some((chunk, lag))
    }
}

/// Recent generated pairs for the discriminator: a bounded ring, sampled
/// uniformly with replacement.
#[derive(Clone, Debug)]
pub struct GeneratedTable {
    store: Store,
    pub inserts: u64,
    pub samples: u64,
}

impl GeneratedTable {
    pub fn new(layout: Layout, capacity: usize) -> Self {
        Self { store: Store::new(layout, capacity), inserts: 0, samples: 0 }
    }

    pub fn len(&self) -> usize {
        self.store.len()
    }

    pub fn is_empty(&self) -> bool {
        self.store.is_empty()
    }

    pub fn insert(&mut self, chunk: &TrajectoryChunk) -> Result<(), ChunkError> {
        validate(chunk, self.store.layout())?;
        self.store.push(chunk);
        self.inserts += chunk.samples as u64;
        Ok(())
    }

    pub fn store(&self) -> &Store {
        &self.store
    }

    pub fn sample(&mut self, n: usize, rng: &mut IndexRng) -> Option<TrajectoryChunk> {
        if self.store.is_empty() {
            return None;
        }
        let indices: Vec<usize> = (0..n).map(|_| rng.below(self.store.len())).collect();
        self.samples += n as u64;
        Some(self.store.gather(&indices))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::tests::{LAYOUT, chunk};

    #[test]
    fn stratified_sampling_balances_rare_strata() {
        // 100 samples of stratum (0, 0) and 2 of (1, 1).
        let mut common = chunk(0, 100, 1);
        common.style = vec![0; 100];
        common.command = vec![0; 100];
        let mut rare = chunk(100, 2, 1);
        rare.style = vec![1; 2];
        rare.command = vec![1; 2];
        let chunks = [common, rare];
        let stratified = ExpertTable::new(LAYOUT, &chunks, ExpertSampling::Stratified).unwrap();
        let uniform = ExpertTable::new(LAYOUT, &chunks, ExpertSampling::Uniform).unwrap();
        assert_eq!(stratified.strata().collect::<Vec<_>>(), vec![((0, 0), 100), ((1, 1), 2)]);
        let mut rng = IndexRng::new(9);
        let share = |t: &ExpertTable, rng: &mut IndexRng| {
            let s = t.sample(10_000, None, rng).unwrap().unwrap();
            s.style.iter().filter(|&&x| x == 1).count() as f64 / 10_000.0
        };
        let (st, un) = (share(&stratified, &mut rng), share(&uniform, &mut rng));
        assert!((st - 0.5).abs() < 0.03, "stratified share {st}");
        assert!((un - 2.0 / 102.0).abs() < 0.01, "uniform share {un}");
    }

    #[test]
    fn a_synthesized_share_sets_the_batch_mix_and_is_refused_without_synthesized_samples() {
        let recorded = chunk(0, 90, 1);
        let mut synthesized = chunk(90, 10, 1);
        synthesized.synthesized = vec![true; 10];
        let table = ExpertTable::new(LAYOUT, &[recorded.clone(), synthesized], ExpertSampling::Uniform).unwrap();
        assert_eq!(table.synthesized(), 10);
        let mut rng = IndexRng::new(3);
        let share_of = |batch: TrajectoryChunk| batch.synthesized.iter().filter(|&&s| s).count() as f64 / 10_000.0;
        for (asked, expected) in [(None, 0.1), (Some(0.0), 0.0), (Some(0.3), 0.3), (Some(1.0), 1.0)] {
            let batch = table.sample(10_000, asked, &mut rng).unwrap().unwrap();
            let got = share_of(batch);
            assert!((got - expected).abs() < 0.02, "asked {asked:?}: {got}");
        }
        let plain = ExpertTable::new(LAYOUT, &[recorded], ExpertSampling::Uniform).unwrap();
        assert!(plain.sample(8, Some(0.0), &mut rng).unwrap().is_some());
        assert_eq!(plain.sample(8, Some(0.2), &mut rng).unwrap_err(), ShareError::NoSynthesized(0.2));
        assert_eq!(table.sample(8, Some(1.5), &mut rng).unwrap_err(), ShareError::OutOfRange(1.5));
    }

    #[test]
    fn a_bad_chunk_leaves_the_expert_table_unbuilt() {
        let mut bad = chunk(0, 3, 1);
        bad.action[0] = f32::NAN;
        assert!(ExpertTable::new(LAYOUT, &[chunk(0, 3, 1), bad], ExpertSampling::Uniform).is_err());
    }

    #[test]
    fn rollout_serves_each_sample_once_in_order_and_drops_stale_ones() {
        let mut table = RolloutTable::new(LAYOUT, 100, 2, RateLimiter::min_size(1));
        table.insert(&chunk(0, 4, 1)).unwrap(); // version 1
        table.insert(&chunk(4, 4, 5)).unwrap(); // version 5
        // Learner at version 5 with max lag 2: version 1 is stale.
        let (batch, lag) = table.take(3, 5).unwrap();
        assert_eq!(batch.agent_id, vec![4, 5, 6]);
        assert_eq!((lag.min, lag.max, lag.sum), (0, 0, 0));
        assert_eq!(table.dropped_stale, 4);
        assert!(table.take(3, 5).is_none(), "only one sample left");
        let (batch, lag) = table.take(1, 6).unwrap();
        assert_eq!((batch.agent_id[0], lag.max), (7, 1));
        assert!(table.is_empty());
    }

    #[test]
    fn rollout_sampling_respects_the_rate_limiter() {
        let limiter = RateLimiter { samples_per_insert: 1.0, min_size: 4, error_buffer: 2.0 };
        let mut table = RolloutTable::new(LAYOUT, 100, 10, limiter);
        table.insert(&chunk(0, 3, 1)).unwrap();
        assert!(table.take(1, 1).is_none(), "below min size");
        table.insert(&chunk(3, 3, 1)).unwrap();
        assert!(table.take(4, 1).is_some()); // 6 − 4 = 2 ≥ 4 − 2
        assert!(table.take(1, 1).is_none()); // 6 − 5 = 1 < 2
        // Short of samples (2 wait, 4 make a batch), any chunk goes in.
        assert!(table.may_insert(5));
        table.insert(&chunk(6, 2, 1)).unwrap();
        // 4 wait: inserting may run ahead of sampling by min_size + buffer = 6.
        assert!(table.may_insert(2)); // 10 − 4 = 6
        assert!(!table.may_insert(3)); // 11 − 4 = 7
    }

    #[test]
    fn stale_rollouts_make_room_like_served_ones() {
        // Actors may run 4 + 2 = 6 ahead; 6 samples of version 1 fill that.
        let limiter = RateLimiter { samples_per_insert: 1.0, min_size: 4, error_buffer: 2.0 };
        let mut table = RolloutTable::new(LAYOUT, 100, 1, limiter);
        table.insert(&chunk(0, 6, 1)).unwrap();
        assert!(!table.may_insert(1));
        // The learner is at version 5: the attempt drops all 6 as stale and
        // serves nothing, yet inserts may go on.
        assert!(table.take(4, 5).is_none());
        assert_eq!(table.dropped_stale, 6);
        assert!(table.may_insert(6));
    }

    #[test]
    fn generated_table_is_bounded() {
        let mut table = GeneratedTable::new(LAYOUT, 5);
        table.insert(&chunk(0, 8, 1)).unwrap();
        assert_eq!(table.len(), 5);
        let s = table.sample(50, &mut IndexRng::new(1)).unwrap();
        assert!(s.agent_id.iter().all(|&id| (3..8).contains(&id)), "only the newest 5 remain");
    }
}
