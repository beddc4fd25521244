//! Columnar sample storage with a fixed capacity (a ring: the oldest samples
//! go first), and the checks every incoming chunk must pass.

use cusgail_proto::cusgail::v1::TrajectoryChunk;

/// Why a chunk was refused; nothing of a refused chunk is stored.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ChunkError {
    #[error("column `{column}` has {got} values, expected {expected} for {samples} samples")]
    Shape { column: &'static str, got: usize, expected: usize, samples: u32 },
    #[error("column `{column}` holds a non-finite value ({value}) at sample {sample}")]
    NotFinite { column: &'static str, sample: usize, value: f32 },
    #[error("chunk of {samples} samples exceeds the limit of {limit}")]
    TooLarge { samples: u32, limit: u32 },
}

/// Layout of one table's samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    /// Floats per observation (history frames × features).
    pub observation_len: usize,
    pub action_width: usize,
}

/// Largest chunk accepted in one message.
pub const MAX_CHUNK_SAMPLES: u32 = 65_536;

/// Bounds of a layout taken from the wire or a checkpoint, checked before
/// anything is allocated for it (the default observation has 72 features,
/// 1–4 frames, 2 actions).
pub const MAX_FEATURES: usize = 4096;
pub const MAX_HISTORY_FRAMES: usize = 64;
pub const MAX_ACTION_WIDTH: usize = 64;

/// Bytes of the per-sample columns besides observation and action (see
/// [`Store`]'s fields).
const SCALAR_COLUMN_BYTES: usize = 4 + 4 + 1 + 1 + 4 + 8 + 4 + 4 + 8 + 4 + 4 + 4 + 1 + 1 + 1 + 1;

impl Layout {
    /// Bytes one sample takes in a [`Store`] of this layout.
    pub fn sample_bytes(self) -> usize {
        4 * (self.observation_len + self.action_width) + SCALAR_COLUMN_BYTES
    }
}

/// Checks shapes and values: observation and action blocks are required;
/// every per-sample column is either absent (empty) or one value per sample.
pub fn validate(chunk: &TrajectoryChunk, layout: Layout) -> Result<(), ChunkError> {
    let n = chunk.samples;
    if n > MAX_CHUNK_SAMPLES {
        return Err(ChunkError::TooLarge { samples: n, limit: MAX_CHUNK_SAMPLES });
    }
    let samples = n as usize;
    let exact = |column, got: usize, expected| {
        if got == expected { Ok(()) } else { Err(ChunkError::Shape { column, got, expected, samples: n }) }
    };
    exact("observation", chunk.observation.len(), samples * layout.observation_len)?;
    exact("action", chunk.action.len(), samples * layout.action_width)?;
    let optional = [
        ("behaviour_log_prob", chunk.behaviour_log_prob.len()),
        ("reward", chunk.reward.len()),
        ("done", chunk.done.len()),
        ("truncated", chunk.truncated.len()),
        ("agent_id", chunk.agent_id.len()),
        ("episode_id", chunk.episode_id.len()),
        ("style", chunk.style.len()),
        ("command", chunk.command.len()),
        ("policy_version", chunk.policy_version.len()),
        ("actor_id", chunk.actor_id.len()),
        ("style_distance", chunk.style_distance.len()),
        ("latent", chunk.latent.len()),
        ("avoided", chunk.avoided.len()),
        ("synthesized", chunk.synthesized.len()),
    ];
    for (column, got) in optional {
        if got != 0 {
            exact(column, got, samples)?;
        }
    }
    let floats: [(&'static str, &[f32], usize); 5] = [
        ("observation", &chunk.observation, layout.observation_len.max(1)),
        ("action", &chunk.action, layout.action_width.max(1)),
        ("behaviour_log_prob", &chunk.behaviour_log_prob, 1),
        ("reward", &chunk.reward, 1),
        ("style_distance", &chunk.style_distance, 1),
    ];
    for (column, values, width) in floats {
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(ChunkError::NotFinite { column, sample: i / width, value: values[i] });
        }
    }
    Ok(())
}

/// A ring of samples, column by column. Absent optional columns read as 0.
#[derive(Clone, Debug)]
pub struct Store {
    layout: Layout,
    capacity: usize,
    /// Index of the oldest sample.
    head: usize,
    len: usize,
    observation: Vec<f32>,
    action: Vec<f32>,
    behaviour_log_prob: Vec<f32>,
    reward: Vec<f32>,
    done: Vec<bool>,
    truncated: Vec<bool>,
    agent_id: Vec<u32>,
    episode_id: Vec<u64>,
    style: Vec<u32>,
    command: Vec<u32>,
    policy_version: Vec<u64>,
    actor_id: Vec<u32>,
    style_distance: Vec<f32>,
    latent: Vec<u32>,
    /// Whether each slot's sample came with a style distance / latent code:
    /// a sampled batch has the column only if all its samples had it, so a
    /// learner that needs one can tell that an actor sent none.
    has_style_distance: Vec<bool>,
    has_latent: Vec<bool>,
    /// Absent reads as false: an actor without the mechanism never avoided.
    avoided: Vec<bool>,
    /// Expert samples made by DSD; absent reads as recorded.
    synthesized: Vec<bool>,
}

impl Store {
    pub fn new(layout: Layout, capacity: usize) -> Self {
        assert!(capacity > 0, "a store holds at least one sample");
        Self {
            layout,
            capacity,
            head: 0,
            len: 0,
            observation: vec![0.0; capacity * layout.observation_len],
            action: vec![0.0; capacity * layout.action_width],
            behaviour_log_prob: vec![0.0; capacity],
            reward: vec![0.0; capacity],
            done: vec![false; capacity],
            truncated: vec![false; capacity],
            agent_id: vec![0; capacity],
            episode_id: vec![0; capacity],
            style: vec![0; capacity],
            command: vec![0; capacity],
            policy_version: vec![0; capacity],
            actor_id: vec![0; capacity],
            style_distance: vec![0.0; capacity],
            latent: vec![0; capacity],
            has_style_distance: vec![false; capacity],
            has_latent: vec![false; capacity],
            avoided: vec![false; capacity],
            synthesized: vec![false; capacity],
        }
    }

    pub fn layout(&self) -> Layout {
        self.layout
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Physical slot of the `i`-th oldest sample.
    fn slot(&self, i: usize) -> usize {
        (self.head + i) % self.capacity
    }

    /// Appends a validated chunk; when full, the oldest samples make room.
    /// Returns how many old samples were overwritten.
    pub fn push(&mut self, chunk: &TrajectoryChunk) -> usize {
        let (o, a) = (self.layout.observation_len, self.layout.action_width);
        let mut evicted = 0;
        for k in 0..chunk.samples as usize {
            let slot = if self.len < self.capacity {
                self.len += 1;
                self.slot(self.len - 1)
            } else {
                let slot = self.head;
                self.head = (self.head + 1) % self.capacity;
                evicted += 1;
                slot
            };
            self.observation[slot * o..(slot + 1) * o].copy_from_slice(&chunk.observation[k * o..(k + 1) * o]);
            self.action[slot * a..(slot + 1) * a].copy_from_slice(&chunk.action[k * a..(k + 1) * a]);
            let or_zero = |v: &[f32]| v.get(k).copied().unwrap_or(0.0);
            self.behaviour_log_prob[slot] = or_zero(&chunk.behaviour_log_prob);
            self.reward[slot] = or_zero(&chunk.reward);
            self.done[slot] = chunk.done.get(k).copied().unwrap_or(false);
            self.truncated[slot] = chunk.truncated.get(k).copied().unwrap_or(false);
            self.agent_id[slot] = chunk.agent_id.get(k).copied().unwrap_or(0);
            self.episode_id[slot] = chunk.episode_id.get(k).copied().unwrap_or(0);
            self.style[slot] = chunk.style.get(k).copied().unwrap_or(0);
            self.command[slot] = chunk.command.get(k).copied().unwrap_or(0);
            self.policy_version[slot] = chunk.policy_version.get(k).copied().unwrap_or(0);
            self.actor_id[slot] = chunk.actor_id.get(k).copied().unwrap_or(0);
            self.style_distance[slot] = or_zero(&chunk.style_distance);
            self.latent[slot] = chunk.latent.get(k).copied().unwrap_or(0);
            self.has_style_distance[slot] = !chunk.style_distance.is_empty();
            self.has_latent[slot] = !chunk.latent.is_empty();
            self.avoided[slot] = chunk.avoided.get(k).copied().unwrap_or(false);
            self.synthesized[slot] = chunk.synthesized.get(k).copied().unwrap_or(false);
        }
        evicted
    }

    /// Drops the `n` oldest samples.
    pub fn pop_front(&mut self, n: usize) {
        let n = n.min(self.len);
        self.head = (self.head + n) % self.capacity;
        self.len -= n;
    }

    /// Policy version of the `i`-th oldest sample.
    pub fn policy_version(&self, i: usize) -> u64 {
        self.policy_version[self.slot(i)]
    }

    pub fn style(&self, i: usize) -> u32 {
        self.style[self.slot(i)]
    }

    pub fn command(&self, i: usize) -> u32 {
        self.command[self.slot(i)]
    }

    pub fn synthesized(&self, i: usize) -> bool {
        self.synthesized[self.slot(i)]
    }

    /// The samples at logical positions `indices` (0 = oldest) as one chunk.
    pub fn gather(&self, indices: &[usize]) -> TrajectoryChunk {
        let (o, a) = (self.layout.observation_len, self.layout.action_width);
        let slots: Vec<usize> = indices.iter().map(|&i| self.slot(i)).collect();
        let column = |values: &[f32], width: usize| -> Vec<f32> {
            let mut out = Vec::with_capacity(slots.len() * width);
            for &s in &slots {
                out.extend_from_slice(&values[s * width..(s + 1) * width]);
            }
            out
        };
        fn pick<T: Copy>(values: &[T], slots: &[usize]) -> Vec<T> {
            slots.iter().map(|&s| values[s]).collect()
        }
        fn pick_if_all<T: Copy>(values: &[T], present: &[bool], slots: &[usize]) -> Vec<T> {
            if slots.iter().all(|&s| present[s]) { pick(values, slots) } else { Vec::new() }
        }
        TrajectoryChunk {
            samples: slots.len() as u32,
            observation: column(&self.observation, o),
            action: column(&self.action, a),
            behaviour_log_prob: pick(&self.behaviour_log_prob, &slots),
            reward: pick(&self.reward, &slots),
            done: pick(&self.done, &slots),
            truncated: pick(&self.truncated, &slots),
            agent_id: pick(&self.agent_id, &slots),
            episode_id: pick(&self.episode_id, &slots),
            style: pick(&self.style, &slots),
            command: pick(&self.command, &slots),
            policy_version: pick(&self.policy_version, &slots),
            actor_id: pick(&self.actor_id, &slots),
            style_distance: pick_if_all(&self.style_distance, &self.has_style_distance, &slots),
            latent: pick_if_all(&self.latent, &self.has_latent, &slots),
            // Sent only where the mechanism acted on some sample of the batch.
            avoided: if slots.iter().any(|&s| self.avoided[s]) { pick(&self.avoided, &slots) } else { Vec::new() },
            synthesized: if slots.iter().any(|&s| self.synthesized[s]) {
                pick(&self.synthesized, &slots)
            } else {
                Vec::new()
            },
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub const LAYOUT: Layout = Layout { observation_len: 3, action_width: 2 };

    /// A chunk whose sample k carries the value `first + k` everywhere.
    pub fn chunk(first: u32, n: u32, version: u64) -> TrajectoryChunk {
        let values = |width: usize| (0..n).flat_map(|k| std::iter::repeat_n((first + k) as f32, width)).collect();
        TrajectoryChunk {
            samples: n,
            observation: values(3),
            action: values(2),
            behaviour_log_prob: values(1),
            agent_id: (first..first + n).collect(),
            style: (first..first + n).map(|k| k % 4).collect(),
            command: (first..first + n).map(|k| k % 5).collect(),
            policy_version: vec![version; n as usize],
            ..Default::default()
        }
    }

    #[test]
    fn validation_names_the_column_and_sample() {
        assert_eq!(validate(&chunk(0, 4, 1), LAYOUT), Ok(()));
        let mut bad = chunk(0, 4, 1);
        bad.action.pop();
        assert_eq!(
            validate(&bad, LAYOUT),
            Err(ChunkError::Shape { column: "action", got: 7, expected: 8, samples: 4 })
        );
        let mut bad = chunk(0, 4, 1);
        bad.observation[7] = f32::NAN;
        assert!(matches!(validate(&bad, LAYOUT), Err(ChunkError::NotFinite { column: "observation", sample: 2, .. })));
        let mut bad = chunk(0, 4, 1);
        bad.reward = vec![0.0, 1.0, f32::INFINITY, 0.0];
        assert!(matches!(validate(&bad, LAYOUT), Err(ChunkError::NotFinite { column: "reward", sample: 2, .. })));
        let mut bad = chunk(0, 4, 1);
        bad.episode_id = vec![1];
        assert!(matches!(validate(&bad, LAYOUT), Err(ChunkError::Shape { column: "episode_id", .. })));
        let huge = TrajectoryChunk { samples: MAX_CHUNK_SAMPLES + 1, ..Default::default() };
        assert!(matches!(validate(&huge, LAYOUT), Err(ChunkError::TooLarge { .. })));
    }

    #[test]
    fn a_batch_has_distances_and_codes_only_if_all_its_samples_had_them() {
        let mut store = Store::new(LAYOUT, 8);
        let mut with = chunk(0, 3, 1);
        (with.style_distance, with.latent) = (vec![0.5, 1.0, 1.5], vec![2, 0, 1]);
        store.push(&with);
        store.push(&chunk(3, 2, 1));
        let first = store.gather(&[0, 2]);
        assert_eq!((first.style_distance, first.latent), (vec![0.5, 1.5], vec![2, 1]));
        let mixed = store.gather(&[1, 3]);
        assert!(mixed.style_distance.is_empty() && mixed.latent.is_empty(), "sample 3 had neither");
    }

    #[test]
    fn avoided_samples_stay_marked_and_a_batch_without_any_carries_no_column() {
        let mut store = Store::new(LAYOUT, 8);
        let mut avoiding = chunk(0, 3, 1);
        avoiding.avoided = vec![false, true, false];
        store.push(&avoiding);
        store.push(&chunk(3, 2, 1)); // an actor without the mechanism
        assert_eq!(store.gather(&[1, 3]).avoided, vec![true, false]);
        assert!(store.gather(&[0, 2, 4]).avoided.is_empty());
        let mut bad = chunk(0, 3, 1);
        bad.avoided = vec![true];
        assert!(matches!(validate(&bad, LAYOUT), Err(ChunkError::Shape { column: "avoided", .. })));
    }

    #[test]
    fn ring_keeps_the_newest_and_gathers_them_in_order() {
        let mut store = Store::new(LAYOUT, 5);
        assert_eq!(store.push(&chunk(0, 3, 1)), 0);
        assert_eq!(store.push(&chunk(3, 4, 2)), 2); // 7 pushed into 5 slots: 0 and 1 go
        assert_eq!(store.len(), 5);
        let all = store.gather(&[0, 1, 2, 3, 4]);
        assert_eq!(all.agent_id, vec![2, 3, 4, 5, 6]);
        assert_eq!(all.observation[..3], [2.0, 2.0, 2.0]);
        assert_eq!(all.action[8..], [6.0, 6.0]);
        assert_eq!(all.policy_version, vec![1, 2, 2, 2, 2]);
        store.pop_front(2);
        assert_eq!(store.gather(&[0]).agent_id, vec![4]);
        assert_eq!(store.len(), 3);
        assert!(store.gather(&[0]).reward == vec![0.0], "absent columns read as zero");
    }
}
