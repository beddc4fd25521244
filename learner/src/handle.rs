//! The handle of one experiment: what the control service reads and
//! steers (status, pause, resume, stop, checkpoint requests, the metrics
//! broadcast) and the training loop (`run`) obeys; and the hub through which
//! the loop publishes weights.

use std::path::PathBuf;
use std::sync::{Arc, Condvar, Mutex, OnceLock};

use cusgail_policy::avoidance::StateLibrary;

use cusgail_proto::cusgail::v1::{ExperimentState, ExperimentStatus, MetricsUpdate, PolicyWeights};

use crate::experiment::ExperimentConfig;

/// The newest policy weights, shared between the training loop (the only
/// writer) and the weights service.
pub type WeightsHub = tokio::sync::watch::Sender<Option<Arc<PolicyWeights>>>;

/// A checkpoint asked for by the control service, answered with its path.
pub(crate) type CheckpointReply = std::sync::mpsc::Sender<Result<(PathBuf, u64), String>>;

#[derive(Default)]
pub(crate) struct Commands {
    pub paused: bool,
    pub stop: bool,
    pub checkpoints: Vec<CheckpointReply>,
}

/// One experiment: its configuration, where its outputs go, and the state
/// that the control service reads and steers.
pub struct ExperimentHandle {
    pub id: String,
    pub config: ExperimentConfig,
    pub out_dir: PathBuf,
    pub(crate) status: Mutex<ExperimentStatus>,
    pub(crate) commands: Mutex<Commands>,
    pub(crate) changed: Condvar,
    pub metrics: tokio::sync::broadcast::Sender<MetricsUpdate>,
    /// The collision-avoidance mechanism's state library, once the training
    /// loop has built it (evaluations drive with it).
    pub avoidance_library: OnceLock<Arc<StateLibrary>>,
}

impl ExperimentHandle {
    pub fn new(id: String, config: ExperimentConfig, out_dir: PathBuf) -> Arc<Self> {
        let status = ExperimentStatus {
            id: id.clone(),
            name: config.name.clone(),
            algorithm: config.algorithm.name().to_string(),
            state: ExperimentState::Starting as i32,
            started_at_unix_s: unix_now(),
            checkpoint_dir: out_dir.join("checkpoints").display().to_string(),
            ..Default::default()
        };
        Arc::new(Self {
            id,
            config,
            out_dir,
            status: Mutex::new(status),
            commands: Mutex::default(),
            changed: Condvar::new(),
            metrics: tokio::sync::broadcast::channel(256).0,
            avoidance_library: OnceLock::new(),
        })
    }

    pub fn status(&self) -> ExperimentStatus {
        self.status.lock().unwrap().clone()
    }

    pub fn state(&self) -> ExperimentState {
        ExperimentState::try_from(self.status.lock().unwrap().state).unwrap_or(ExperimentState::Unspecified)
    }

    pub fn is_finished(&self) -> bool {
        matches!(self.state(), ExperimentState::Stopped | ExperimentState::Failed)
    }

    pub(crate) fn set_state(&self, state: ExperimentState) {
        self.status.lock().unwrap().state = state as i32;
    }

    pub fn pause(&self) {
        self.command(|c| c.paused = true);
    }

    pub fn resume(&self) {
        self.command(|c| c.paused = false);
    }

    /// Asks the loop to stop after a last checkpoint.
    pub fn stop(&self) {
        self.command(|c| c.stop = true);
        if !self.is_finished() {
            self.set_state(ExperimentState::Stopping);
        }
    }

    /// Asks for a checkpoint at the next iteration boundary.
    pub fn request_checkpoint(&self) -> std::sync::mpsc::Receiver<Result<(PathBuf, u64), String>> {
        let (tx, rx) = std::sync::mpsc::channel();
        self.command(|c| c.checkpoints.push(tx));
        rx
    }

    fn command(&self, change: impl FnOnce(&mut Commands)) {
        change(&mut self.commands.lock().unwrap());
        self.changed.notify_all();
    }

    pub(crate) fn stop_requested(&self) -> bool {
        self.commands.lock().unwrap().stop
    }

    /// Where the newest published weights are written (what `cusgail-actor
    /// evaluate --weights` reads).
    pub fn weights_path(&self) -> PathBuf {
        self.out_dir.join("weights-latest.pb")
    }
}

pub(crate) fn unix_now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}
