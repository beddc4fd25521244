//! The replay service's TOML configuration, validated with errors that name
//! the key.

use crate::rate_limiter::RateLimiter;
use crate::state::TablesConfig;
use crate::tables::ExpertSampling;
use serde::Deserialize;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Address to serve on; loopback unless told otherwise.
    pub listen: SocketAddr,
    /// File with the bearer token (else the CUSGAIL_TOKEN variable).
    pub token_file: Option<PathBuf>,
    /// Largest gRPC message accepted or sent, bytes.
    pub max_message_bytes: usize,
    /// Most memory the rollout and generated tables may take together, MiB:
    /// a stream whose layout would need more at the configured capacities
    /// is refused (RESOURCE_EXHAUSTED) before anything is allocated.
    pub memory_limit_mb: u64,
    pub seed: u64,
    /// Where checkpoints go; none: no checkpoints. On start the newest good
    /// one found there is restored.
    pub checkpoint_dir: Option<PathBuf>,
    /// Seconds between periodic checkpoints (0: only on request).
    pub checkpoint_every_s: f64,
    pub rollout: RolloutConfig,
    pub generated: GeneratedConfig,
    pub expert: ExpertConfig,
    pub shm: ShmConfig,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RolloutConfig {
    pub capacity: usize,
    /// Samples more than this many policy versions old are dropped.
    pub max_policy_lag: u64,
    /// Samples the learner may draw per inserted sample; absent: no ratio,
    /// only `min_size`.
    pub samples_per_insert: Option<f64>,
    pub min_size: u64,
    /// Slack around the ratio, in samples.
    pub error_buffer: f64,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeneratedConfig {
    pub capacity: usize,
}

/// Ingest over iceoryx2 shared memory, for actors on this host.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ShmConfig {
    pub enabled: bool,
    /// Name of the publish–subscribe and event services actors publish on.
    pub service: String,
}

#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SamplingName {
    Uniform,
    Stratified,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExpertConfig {
    pub sampling: SamplingName,
    /// Data sets (MCAP, `cusgail data generate` or an importer) whose
    /// samples form the expert table, unless a checkpoint already holds one.
    pub files: Vec<PathBuf>,
    /// Frames stacked per observation (1 = no history).
    pub history_frames: usize,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:50051".parse().expect("a valid address"),
            token_file: None,
            max_message_bytes: 64 << 20,
            memory_limit_mb: 8192,
            seed: 1,
            checkpoint_dir: None,
            checkpoint_every_s: 60.0,
            rollout: RolloutConfig::default(),
            generated: GeneratedConfig::default(),
            expert: ExpertConfig::default(),
            shm: ShmConfig::default(),
        }
    }
}

impl Default for RolloutConfig {
    fn default() -> Self {
        Self { capacity: 1 << 20, max_policy_lag: 2, samples_per_insert: None, min_size: 1, error_buffer: 0.0 }
    }
}

impl Default for GeneratedConfig {
    fn default() -> Self {
        Self { capacity: 1 << 18 }
    }
}

impl Default for ShmConfig {
    fn default() -> Self {
        Self { enabled: false, service: cusgail_proto::shm::DEFAULT_SERVICE.into() }
    }
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self { sampling: SamplingName::Stratified, files: Vec::new(), history_frames: 1 }
    }
}

impl Config {
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
        let config: Config =
            toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.to_string().trim_end()))?;
        config.tables().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        crate::shm::service_name(&config.shm.service)
            .map_err(|e| anyhow::anyhow!("{}: shm.service: {e}", path.display()))?;
        Ok(config)
    }

    /// The tables' settings, checked.
    pub fn tables(&self) -> anyhow::Result<TablesConfig> {
        let r = &self.rollout;
        anyhow::ensure!(r.capacity > 0, "rollout.capacity: must be at least 1");
        anyhow::ensure!(self.generated.capacity > 0, "generated.capacity: must be at least 1");
        anyhow::ensure!(self.max_message_bytes >= 1 << 16, "max_message_bytes: must be at least 65536");
        anyhow::ensure!((1..=1 << 24).contains(&self.memory_limit_mb), "memory_limit_mb: must be 1..=16777216 (MiB)");
        anyhow::ensure!((1..=64).contains(&self.expert.history_frames), "expert.history_frames: must be 1..=64");
        anyhow::ensure!(
            self.checkpoint_every_s.is_finite() && self.checkpoint_every_s >= 0.0,
            "checkpoint_every_s: must be a number of seconds >= 0"
        );
        let rollout_limiter = match r.samples_per_insert {
            None => RateLimiter::min_size(r.min_size),
            Some(spi) => {
                anyhow::ensure!(
                    spi.is_finite() && spi > 0.0,
                    "rollout.samples_per_insert: must be a positive number, got {spi}"
                );
                anyhow::ensure!(
                    r.error_buffer.is_finite() && r.error_buffer >= 0.0,
                    "rollout.error_buffer: must be >= 0"
                );
                RateLimiter { samples_per_insert: spi, min_size: r.min_size, error_buffer: r.error_buffer }
            }
        };
        Ok(TablesConfig {
            rollout_capacity: r.capacity,
            max_policy_lag: r.max_policy_lag,
            rollout_limiter,
            generated_capacity: self.generated.capacity,
            expert_sampling: match self.expert.sampling {
                SamplingName::Uniform => ExpertSampling::Uniform,
                SamplingName::Stratified => ExpertSampling::Stratified,
            },
            seed: self.seed,
            memory_limit_bytes: self.memory_limit_mb << 20,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_bind_loopback_and_errors_name_the_key() {
        assert!(Config::default().listen.ip().is_loopback());
        let dir = std::env::temp_dir().join(format!("cusgail-replay-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("r.toml");
        std::fs::write(&path, "[rollout]\ncapacity = 0\n").unwrap();
        assert!(Config::load(&path).unwrap_err().to_string().contains("rollout.capacity"));
        std::fs::write(&path, "[rollout]\nsize = 3\n").unwrap();
        assert!(Config::load(&path).unwrap_err().to_string().contains("unknown field `size`"));
        std::fs::write(&path, "[rollout]\nsamples_per_insert = -1.0\n").unwrap();
        assert!(Config::load(&path).unwrap_err().to_string().contains("rollout.samples_per_insert"));
        std::fs::write(&path, "[shm]\nenabled = true\nservice = \"\"\n").unwrap();
        assert!(Config::load(&path).unwrap_err().to_string().contains("shm.service"));
        std::fs::write(&path, "[shm]\nenabled = true\n").unwrap();
        let shm = Config::load(&path).unwrap().shm;
        assert!(shm.enabled && shm.service == cusgail_proto::shm::DEFAULT_SERVICE);
        assert!(!Config::default().shm.enabled, "shared memory is off unless configured");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
