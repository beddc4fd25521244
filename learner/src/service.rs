//! The learner's gRPC face: `Weights` (actors fetch and watch the newest
//! policy) and `Control` (start, watch and steer experiments). One
//! experiment trains at a time; finished ones stay listed.

use std::path::PathBuf;
use std::pin::Pin;
use std::sync::{Arc, Mutex};

use cusgail_proto::cusgail::v1::{
    CheckpointNowResponse, EvaluateRequest, EvaluateResponse, ExperimentRef, ExperimentState, ExperimentStatus,
    ListExperimentsRequest, ListExperimentsResponse, MetricsUpdate, PolicyWeights, StartExperimentRequest,
    WeightsRequest, control_server::Control, weights_server::Weights,
};
use cusgail_proto::weights_stream::ExpertSent;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use crate::experiment::ExperimentConfig;
use crate::handle::{ExperimentHandle, WeightsHub};

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

/// Set once the process stops: long-lived streams (weights watch,
/// metrics) end and new experiments are refused, so that the server's
/// graceful shutdown never waits on its clients.
pub type Closing = tokio::sync::watch::Sender<bool>;

/// Resolves once `closing` is set.
async fn closed(closing: &Closing) {
    let mut receiver = closing.subscribe();
    let _ = receiver.wait_for(|closing| *closing).await;
}

/// Serves the newest weights from the hub the training loop publishes into.
#[derive(Clone)]
pub struct WeightsService {
    hub: WeightsHub,
    closing: Closing,
}

impl WeightsService {
    pub fn new(hub: WeightsHub, closing: Closing) -> Self {
        Self { hub, closing }
    }
}

#[tonic::async_trait]
impl Weights for WeightsService {
    async fn latest(&self, _: Request<WeightsRequest>) -> Result<Response<PolicyWeights>, Status> {
        let latest = self.hub.borrow().clone();
        latest.map(|w| Response::new((*w).clone())).ok_or_else(|| Status::not_found("no weights published yet"))
    }

    type WatchStream = BoxStream<PolicyWeights>;

    async fn watch(&self, request: Request<WeightsRequest>) -> Result<Response<Self::WatchStream>, Status> {
        let mut after = request.into_inner().after_version;
        let mut receiver = self.hub.subscribe();
        let closing = self.closing.clone();
        let stream = channel_stream(move |tx| async move {
            let mut expert_sent = ExpertSent::default();
            let follow = async {
                loop {
                    let newest = receiver.borrow_and_update().clone();
                    if let Some(weights) = newest.filter(|w| w.version > after) {
                        after = weights.version;
                        if tx.send(Ok(expert_sent.thin(&weights))).await.is_err() {
                            return;
                        }
                    }
                    if receiver.changed().await.is_err() {
                        return;
                    }
                }
            };
            tokio::select! {
                _ = follow => {}
                _ = closed(&closing) => {}
            }
        });
        Ok(Response::new(stream))
    }
}

/// A stream fed by a task writing into a channel.
fn channel_stream<T: Send + 'static, F>(
    body: impl FnOnce(tokio::sync::mpsc::Sender<Result<T, Status>>) -> F,
) -> BoxStream<T>
where
    F: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tokio::spawn(body(tx));
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
}

/// What a new experiment needs from the process: where replay is, where
/// outputs go, and the weights hub.
#[derive(Clone)]
pub struct LearnerContext {
    /// Replay, with its TLS if any.
    pub replay_endpoint: tonic::transport::Endpoint,
    pub token: String,
    pub out_root: PathBuf,
    pub hub: WeightsHub,
    pub runtime: tokio::runtime::Handle,
    pub closing: Closing,
    /// `serve --devices`: the devices every experiment trains on here,
    /// whatever its own `devices` says (the cluster knows its hardware).
    pub devices: Option<String>,
}

#[derive(Clone)]
pub struct ControlService {
    context: LearnerContext,
    experiments: Arc<Mutex<Vec<Arc<ExperimentHandle>>>>,
}

impl ControlService {
    pub fn new(context: LearnerContext) -> Self {
        Self { context, experiments: Arc::default() }
    }

    /// Validates `config`, then trains it on a thread of its own.
    pub fn start(&self, config: ExperimentConfig) -> Result<Arc<ExperimentHandle>, Status> {
        if *self.context.closing.borrow() {
            return Err(Status::unavailable("the learner is stopping"));
        }
        // Connect before taking the registry's lock: no network wait under it.
        let replay = crate::replay::ReplayConnection::connect(
            self.context.runtime.clone(),
            &self.context.replay_endpoint,
            &self.context.token,
        )
        .map_err(|e| Status::unavailable(format!("{e:#}")))?;
        let mut experiments = self.experiments.lock().unwrap();
        if let Some(running) = experiments.iter().find(|e| !e.is_finished()) {
            return Err(Status::failed_precondition(format!(
                "experiment {} is still running: stop it first (one experiment trains at a time)",
                running.id
            )));
        }
        let id = unique_id(&config.name, &experiments);
        let out_dir = self.context.out_root.join(&id);
        let experiment = ExperimentHandle::new(id, config, out_dir);
        let (run, hub) = (experiment.clone(), self.context.hub.clone());
        std::thread::Builder::new()
            .name(format!("train-{}", experiment.id))
            .spawn(move || crate::run::run(run, replay, hub))
            .map_err(|e| Status::internal(format!("cannot start the training thread: {e}")))?;
        experiments.push(experiment.clone());
        tracing::info!(id = %experiment.id, algorithm = experiment.config.algorithm.name(), "experiment started");
        Ok(experiment)
    }

    /// Stops every experiment (each checkpoints first) and waits for them.
    pub fn stop_all_and_wait(&self) {
        let experiments = self.experiments.lock().unwrap().clone();
        for experiment in &experiments {
            experiment.stop();
        }
        while !experiments.iter().all(|e| e.is_finished()) {
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }

    fn find(&self, id: &str) -> Result<Arc<ExperimentHandle>, Status> {
        let experiments = self.experiments.lock().unwrap();
        let found = if id.is_empty() { experiments.last() } else { experiments.iter().find(|e| e.id == id) };
        found.cloned().ok_or_else(|| Status::not_found(format!("no experiment {id:?}")))
    }

    /// Applies `command` (pause, resume, stop) to the named experiment and
    /// answers once it holds: the state is one of `reached` (or the
    /// experiment has ended), or [`STEER_WAIT`] has passed (the loop obeys
    /// between iterations; one waiting for samples obeys when they come).
    async fn steer(
        &self,
        request: Request<ExperimentRef>,
        command: fn(&ExperimentHandle),
        reached: &[ExperimentState],
    ) -> Result<Response<ExperimentStatus>, Status> {
        let experiment = self.find(&request.into_inner().id)?;
        command(&experiment);
        let deadline = tokio::time::Instant::now() + STEER_WAIT;
        while !reached.contains(&experiment.state())
            && !experiment.is_finished()
            && tokio::time::Instant::now() < deadline
        {
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
        Ok(Response::new(experiment.status()))
    }
}

/// How long Pause, Resume and Stop wait for the state they ask for.
const STEER_WAIT: std::time::Duration = std::time::Duration::from_secs(30);

/// The name, or the name with the first free `-N` suffix.
fn unique_id(name: &str, experiments: &[Arc<ExperimentHandle>]) -> String {
    let taken = |id: &str| experiments.iter().any(|e| e.id == id);
    if !taken(name) {
        return name.to_string();
    }
    (2..).map(|n| format!("{name}-{n}")).find(|id| !taken(id)).expect("a free suffix")
}

#[tonic::async_trait]
impl Control for ControlService {
    async fn start_experiment(
        &self,
        request: Request<StartExperimentRequest>,
    ) -> Result<Response<ExperimentStatus>, Status> {
        let request = request.into_inner();
        let mut config =
            ExperimentConfig::from_toml_on(&request.config_toml, "in the request", self.context.devices.as_deref())
                .map_err(Status::invalid_argument)?;
        if !request.name.is_empty() {
            config.name = request.name;
            config.validate().map_err(Status::invalid_argument)?;
        }
        let this = self.clone();
        let experiment = tokio::task::spawn_blocking(move || this.start(config))
            .await
            .map_err(|e| Status::internal(e.to_string()))??;
        Ok(Response::new(experiment.status()))
    }

    async fn get_status(&self, request: Request<ExperimentRef>) -> Result<Response<ExperimentStatus>, Status> {
        Ok(Response::new(self.find(&request.into_inner().id)?.status()))
    }

    async fn list_experiments(
        &self,
        _: Request<ListExperimentsRequest>,
    ) -> Result<Response<ListExperimentsResponse>, Status> {
        let experiments = self.experiments.lock().unwrap().iter().map(|e| e.status()).collect();
        Ok(Response::new(ListExperimentsResponse { experiments }))
    }

    async fn pause(&self, request: Request<ExperimentRef>) -> Result<Response<ExperimentStatus>, Status> {
        self.steer(request, ExperimentHandle::pause, &[ExperimentState::Paused]).await
    }

    async fn resume(&self, request: Request<ExperimentRef>) -> Result<Response<ExperimentStatus>, Status> {
        self.steer(request, ExperimentHandle::resume, &[ExperimentState::Running]).await
    }

    async fn stop(&self, request: Request<ExperimentRef>) -> Result<Response<ExperimentStatus>, Status> {
        self.steer(request, ExperimentHandle::stop, &[ExperimentState::Stopped]).await
    }

    async fn checkpoint_now(&self, request: Request<ExperimentRef>) -> Result<Response<CheckpointNowResponse>, Status> {
        let experiment = self.find(&request.into_inner().id)?;
        if experiment.is_finished() {
            return Err(Status::failed_precondition(format!("experiment {} has finished", experiment.id)));
        }
        let reply = experiment.request_checkpoint();
        let answer = tokio::task::spawn_blocking(move || reply.recv())
            .await
            .map_err(|e| Status::internal(e.to_string()))?
            .map_err(|_| Status::aborted("the experiment ended before the checkpoint"))?;
        let (path, iteration) = answer.map_err(Status::internal)?;
        Ok(Response::new(CheckpointNowResponse { path: path.display().to_string(), iteration }))
    }

    async fn evaluate(&self, request: Request<EvaluateRequest>) -> Result<Response<EvaluateResponse>, Status> {
        let request = request.into_inner();
        let experiment = self.find(&request.id)?;
        let weights = self
            .context
            .hub
            .borrow()
            .clone()
            .filter(|w| w.experiment == experiment.id)
            .ok_or_else(|| Status::failed_precondition("the experiment has published no weights yet"))?;
        let response =
            tokio::task::spawn_blocking(move || crate::validation::evaluate_request(&experiment, &weights, &request))
                .await
                .map_err(|e| Status::internal(e.to_string()))?
                .map_err(|e| Status::invalid_argument(format!("{e:#}")))?;
        Ok(Response::new(response))
    }

    type StreamMetricsStream = BoxStream<MetricsUpdate>;

    async fn stream_metrics(
        &self,
        request: Request<ExperimentRef>,
    ) -> Result<Response<Self::StreamMetricsStream>, Status> {
        let experiment = self.find(&request.into_inner().id)?;
        let mut updates = experiment.metrics.subscribe();
        let closing = self.context.closing.clone();
        let stream = channel_stream(move |tx| async move {
            let follow = async {
                loop {
                    // Wake up now and then to notice that the experiment ended.
                    match tokio::time::timeout(std::time::Duration::from_secs(1), updates.recv()).await {
                        Ok(Ok(update)) => {
                            if tx.send(Ok(update)).await.is_err() {
                                return;
                            }
                        }
                        // A slow reader skips what it missed.
                        Ok(Err(tokio::sync::broadcast::error::RecvError::Lagged(_))) => {}
                        Ok(Err(tokio::sync::broadcast::error::RecvError::Closed)) => return,
                        Err(_) if experiment.is_finished() => return,
                        Err(_) => {}
                    }
                }
            };
            tokio::select! {
                _ = follow => {}
                _ = closed(&closing) => {}
            }
        });
        Ok(Response::new(stream))
    }
}
