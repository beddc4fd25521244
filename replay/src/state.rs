//! What replay holds: the three tables ([`Table`]) and the layout every
//! stream must match, behind the service's one lock ([`State`]).

use crate::rate_limiter::RateLimiter;
use crate::store::Layout;
use crate::tables::{ExpertSampling, ExpertTable, GeneratedTable, IndexRng, Lag, RolloutTable};
use cusgail_proto::cusgail::v1::{StreamHeader, TrajectoryChunk};
use std::sync::Arc;

impl std::fmt::Display for Table {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The three tables, named once here: the wire and checkpoints carry
/// their names, which are parsed into this at the edge.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Table {
    /// Static expert samples, sampled with replacement.
    Expert,
    /// On-policy rollouts, each served once.
    Rollout,
    /// Bounded generated samples, sampled uniformly.
    Generated,
}

impl Table {
    pub const ALL: [Table; 3] = [Table::Expert, Table::Rollout, Table::Generated];

    pub fn name(self) -> &'static str {
        match self {
            Self::Expert => "expert",
            Self::Rollout => "rollout",
            Self::Generated => "generated",
        }
    }

    /// The table called `name`, if it is one of `allowed`; otherwise an
    /// error that lists them.
    pub fn parse(name: &str, allowed: &[Table]) -> Result<Table, String> {
        allowed.iter().copied().find(|t| t.name() == name).ok_or_else(|| {
            let names: Vec<&str> = allowed.iter().map(|t| t.name()).collect();
            format!("unknown table {name:?}; this call takes {}", names.join(", "))
        })
    }
}

/// Sizes and policies of the tables.
#[derive(Clone, Debug)]
pub struct TablesConfig {
    pub rollout_capacity: usize,
    pub max_policy_lag: u64,
    pub rollout_limiter: RateLimiter,
    pub generated_capacity: usize,
    pub expert_sampling: ExpertSampling,
    pub seed: u64,
    /// Most bytes the rollout and generated tables may take together; a
    /// layout that would need more is refused before anything is allocated.
    pub memory_limit_bytes: u64,
}

/// Why a stream's layout cannot be adopted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LayoutError {
    #[error("the stream header needs an observation schema and an action width")]
    Missing,
    #[error("{what} is {got}, more than the {limit} replay accepts")]
    OutOfBounds { what: &'static str, got: u64, limit: usize },
    #[error(
        "the layout ({observation_len} floats of observation, {action_width} of action) needs {needed_mib} MiB for \
         {samples} samples (rollout.capacity + generated.capacity), more than memory_limit_mb = {limit_mib}"
    )]
    TooLarge { observation_len: usize, action_width: usize, samples: usize, needed_mib: u64, limit_mib: u64 },
}

/// Everything the service holds, behind one lock (operations are short:
/// copies of a batch at most).
pub struct State {
    /// The layout every stream must match; fixed by the expert data or the
    /// first stream.
    pub header: Option<StreamHeader>,
    /// Shared, so that a checkpoint's snapshot takes it without a copy
    /// (it never changes once loaded).
    pub expert: Option<Arc<ExpertTable>>,
    pub rollout: Option<RolloutTable>,
    pub generated: Option<GeneratedTable>,
    pub(crate) rng: IndexRng,
    /// Policy lag of every rollout sample served so far.
    pub(crate) lag: Lag,
    /// Samples served from the expert table (it is static, so only these count).
    pub(crate) expert_sampled: u64,
    pub(crate) config: TablesConfig,
}

impl State {
    pub fn new(config: TablesConfig) -> Self {
        Self {
            header: None,
            expert: None,
            rollout: None,
            generated: None,
            rng: IndexRng::new(config.seed),
            lag: Lag::NONE,
            expert_sampled: 0,
            config,
        }
    }

    /// Fixes the layout and creates the rollout and generated tables for
    /// it, once the layout is within bounds and the tables within
    /// `memory_limit_bytes`.
    pub fn adopt(&mut self, header: &StreamHeader) -> Result<(), LayoutError> {
        let layout = bounded_layout_of(header)?;
        let c = &self.config;
        let samples = c.rollout_capacity.saturating_add(c.generated_capacity);
        let needed = (samples as u64).saturating_mul(layout.sample_bytes() as u64);
        if needed > c.memory_limit_bytes {
            return Err(LayoutError::TooLarge {
                observation_len: layout.observation_len,
                action_width: layout.action_width,
                samples,
                needed_mib: needed.div_ceil(1 << 20),
                limit_mib: c.memory_limit_bytes >> 20,
            });
        }
        self.rollout = Some(RolloutTable::new(layout, c.rollout_capacity, c.max_policy_lag, c.rollout_limiter));
        self.generated = Some(GeneratedTable::new(layout, c.generated_capacity));
        self.header = Some(StreamHeader { sender: 0, table: String::new(), ..header.clone() });
        Ok(())
    }

    pub fn set_expert(&mut self, header: &StreamHeader, chunks: &[TrajectoryChunk]) -> anyhow::Result<usize> {
        let table = ExpertTable::new(bounded_layout_of(header)?, chunks, self.config.expert_sampling)?;
        let n = table.len();
        if self.header.is_none() {
            self.adopt(header)?;
        }
        self.expert = Some(Arc::new(table));
        Ok(n)
    }

    /// (inserts, samples) of each table so far, by [`Table`] order.
    pub(crate) fn counts(&self) -> [(u64, u64); 3] {
        Table::ALL.map(|table| match table {
            Table::Expert => (0, self.expert_sampled),
            Table::Rollout => self.rollout.as_ref().map_or((0, 0), |r| (r.inserts, r.samples)),
            Table::Generated => self.generated.as_ref().map_or((0, 0), |g| (g.inserts, g.samples)),
        })
    }
}

/// The layout a header describes, if every size in it is within the
/// bounds of [`crate::store`].
pub fn bounded_layout_of(header: &StreamHeader) -> Result<Layout, LayoutError> {
    use crate::store::{MAX_ACTION_WIDTH, MAX_FEATURES, MAX_HISTORY_FRAMES};
    let schema = header.schema.as_ref().filter(|s| !s.features.is_empty()).ok_or(LayoutError::Missing)?;
    if header.action_width == 0 {
        return Err(LayoutError::Missing);
    }
    let bounds = [
        ("the number of features", schema.features.len() as u64, MAX_FEATURES),
        ("history_frames", schema.history_frames as u64, MAX_HISTORY_FRAMES),
        ("action_width", header.action_width as u64, MAX_ACTION_WIDTH),
    ];
    for (what, got, limit) in bounds {
        if got > limit as u64 {
            return Err(LayoutError::OutOfBounds { what, got, limit });
        }
    }
    Ok(layout_of(header))
}

pub fn layout_of(header: &StreamHeader) -> Layout {
    let schema = header.schema.as_ref();
    let features = schema.map_or(0, |s| s.features.len());
    let frames = schema.map_or(1, |s| s.history_frames.max(1) as usize);
    Layout { observation_len: features * frames, action_width: header.action_width as usize }
}
