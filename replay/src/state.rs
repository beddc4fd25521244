//! What replay holds: the three tables ([`Table`]) and the layout every
//! stream must match, behind the service's one lock ([`State`]).

use crate::rate_limiter::RateLimiter;
use crate::store::{ChunkError, Layout};
use crate::tables::{ExpertSampling, ExpertTable, GeneratedTable, IndexRng, Lag, RolloutTable};
use cusgail_proto::cusgail::v1::{StreamHeader, TrajectoryChunk};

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
}

/// Everything the service holds, behind one lock (operations are short:
/// copies of a batch at most).
pub struct State {
    /// The layout every stream must match; fixed by the expert data or the
    /// first stream.
    pub header: Option<StreamHeader>,
    pub expert: Option<ExpertTable>,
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

    /// Fixes the layout and creates the rollout and generated tables for it.
    pub fn adopt(&mut self, header: &StreamHeader) {
        let layout = layout_of(header);
        let c = &self.config;
        self.rollout = Some(RolloutTable::new(layout, c.rollout_capacity, c.max_policy_lag, c.rollout_limiter));
        self.generated = Some(GeneratedTable::new(layout, c.generated_capacity));
        self.header = Some(StreamHeader { sender: 0, table: String::new(), ..header.clone() });
    }

    pub fn set_expert(&mut self, header: &StreamHeader, chunks: &[TrajectoryChunk]) -> Result<usize, ChunkError> {
        let table = ExpertTable::new(layout_of(header), chunks, self.config.expert_sampling)?;
        let n = table.len();
        if self.header.is_none() {
            self.adopt(header);
        }
        self.expert = Some(table);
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

pub fn layout_of(header: &StreamHeader) -> Layout {
    let schema = header.schema.as_ref();
    let features = schema.map_or(0, |s| s.features.len());
    let frames = schema.map_or(1, |s| s.history_frames.max(1) as usize);
    Layout { observation_len: features * frames, action_width: header.action_width as usize }
}
