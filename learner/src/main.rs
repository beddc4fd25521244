//! `cusgail-learner`: the learner process.
//!
//! ```text
//! cusgail-learner serve --replay http://127.0.0.1:50051 [--listen 127.0.0.1:50052] [--token-file FILE]
//!                       [--out DIR] [--experiment FILE.toml]
//!                       [--tls-cert CERT.pem --tls-key KEY.pem] [--tls-ca CA.pem]
//! cusgail-learner check --experiment FILE.toml
//! cusgail-learner bench [--json] ...
//! ```
//!
//! `serve` hosts the `Weights` and `Control` services (and health and
//! reflection, all behind the bearer token), binds to loopback unless told
//! otherwise, prints `listening on ADDR` once it serves, and starts the
//! experiment of `--experiment` right away if one is given. On SIGINT,
//! SIGTERM or SIGHUP it refuses new experiments, lets the running one finish
//! its iteration and write its checkpoint, ends the weights and metrics
//! streams, and exits 0 (within [`STOP_DEADLINE`], or exits 1). `check`
//! validates an experiment file and prints the error that `serve` would.

#![forbid(unsafe_code)]

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use cusgail_learner::experiment::ExperimentConfig;
use cusgail_learner::service::{Closing, ControlService, LearnerContext, WeightsService};
use cusgail_proto::auth::{BearerToken, load_token};
use cusgail_proto::connections::Connections;
use cusgail_proto::cusgail::v1::{control_server::ControlServer, weights_server::WeightsServer};
use cusgail_proto::signal::{StopSignals, exit_after, stop_requested};
use tonic::service::interceptor::InterceptedService;

#[derive(Parser)]
#[command(name = "cusgail-learner", version, about = "Cusgail's learner: trains the policy with libtorch")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the Weights and Control services and train experiments.
    Serve(ServeArgs),
    /// Validate an experiment file (keys, values) without training it.
    Check {
        #[arg(long)]
        experiment: PathBuf,
    },
    /// Samples/s of the PPO and discriminator updates beside Python PyTorch,
    /// and of the actors' pure-Rust inference beside libtorch.
    Bench(cusgail_learner::bench::BenchArgs),
    /// The data-parallel update on --devices against the same update on one
    /// CPU replica (default networks, synthetic batch); fails where they differ.
    ParallelCheck(cusgail_learner::parallel_check::ParallelCheckArgs),
}

#[derive(clap::Args)]
struct ServeArgs {
    /// Replay's address.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    replay: String,
    #[arg(long, default_value = "127.0.0.1:50052")]
    listen: SocketAddr,
    /// File holding the bearer token; otherwise CUSGAIL_TOKEN is used.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// TLS: this server's certificate (PEM; with --tls-key), for clients on
    /// other hosts; without it the server speaks plain HTTP/2.
    #[arg(long)]
    tls_cert: Option<PathBuf>,
    /// TLS: the certificate's private key (PEM).
    #[arg(long)]
    tls_key: Option<PathBuf>,
    /// TLS: the CA certificate that signed replay's, for an https:// --replay.
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    /// Devices every experiment trains on here (`cpu`, `cuda:0,cuda:1`),
    /// instead of the `devices` of its file.
    #[arg(long)]
    devices: Option<String>,
    /// Experiments write their checkpoints, weights and TensorBoard logs under DIR/<id>/.
    #[arg(long, default_value = "out/experiments")]
    out: PathBuf,
    /// Start this experiment (TOML) at once.
    #[arg(long)]
    experiment: Option<PathBuf>,
    /// Largest gRPC message served (weights), bytes.
    #[arg(long, default_value_t = 256 << 20)]
    max_message_bytes: usize,
}

fn main() -> std::process::ExitCode {
    cusgail_proto::logging::init();
    let result = match Cli::parse().command {
        Command::Bench(args) => cusgail_learner::bench::run(&args),
        Command::ParallelCheck(args) => cusgail_learner::parallel_check::run(&args),
        Command::Check { experiment } => load_experiment(&experiment, None).map(|config| {
            println!("experiment {}: {} is valid", experiment.display(), config.algorithm.name());
        }),
        Command::Serve(args) => {
            tokio::runtime::Runtime::new().context("starting the tokio runtime").and_then(|r| r.block_on(serve(args)))
        }
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn load_experiment(path: &std::path::Path, devices: Option<&str>) -> anyhow::Result<ExperimentConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    ExperimentConfig::from_toml_on(&text, &path.display().to_string(), devices).map_err(anyhow::Error::msg)
}

/// How long a stopping learner may take: the iteration in flight, the
/// checkpoint, and the server's last responses.
const STOP_DEADLINE: std::time::Duration = std::time::Duration::from_secs(60);

async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let token = load_token(args.token_file.as_deref()).map_err(anyhow::Error::msg)?;
    cusgail_proto::signal::survive_file_size_limit().context("installing the SIGXFSZ handler")?;
    if let Some(devices) = &args.devices {
        cusgail_learner::parallel::parse_devices(devices).map_err(|e| anyhow::anyhow!("--devices {devices:?}: {e}"))?;
    }
    let experiment =
        args.experiment.as_deref().map(|path| load_experiment(path, args.devices.as_deref())).transpose()?;
    let hub = tokio::sync::watch::channel(None).0;
    let closing = Closing::new(false);
    let replay_endpoint = cusgail_proto::tls::endpoint(&args.replay, args.tls_ca.as_deref())
        .map_err(|e| anyhow::anyhow!("--replay: {e}"))?;
    let mut server =
        cusgail_proto::tls::server(args.tls_cert.as_deref(), args.tls_key.as_deref()).map_err(anyhow::Error::msg)?;
    let context = LearnerContext {
        devices: args.devices.clone(),
        replay_endpoint,
        token: token.clone(),
        out_root: args.out.clone(),
        hub: hub.clone(),
        runtime: tokio::runtime::Handle::current(),
        closing: closing.clone(),
    };
    let control = ControlService::new(context);
    let listener =
        tokio::net::TcpListener::bind(args.listen).await.with_context(|| format!("cannot bind {}", args.listen))?;
    let address = listener.local_addr()?;
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<ControlServer<ControlService>>().await;
    health.set_serving::<WeightsServer<WeightsService>>().await;
    let served = [
        <ControlServer<ControlService> as tonic::server::NamedService>::NAME,
        <WeightsServer<WeightsService> as tonic::server::NamedService>::NAME,
    ];
    let reflection = cusgail_proto::reflection_service(&served).context("building the reflection service")?;
    let reflection_v1alpha =
        cusgail_proto::reflection_service_v1alpha(&served).context("building the v1alpha reflection service")?;
    let connections = Connections::default();
    let guard = BearerToken::guarding(&token, &connections);
    let check = move |r| guard.check(r);
    let weights =
        WeightsServer::new(WeightsService::new(hub, closing.clone())).max_encoding_message_size(args.max_message_bytes);
    let incoming = connections.incoming(listener);
    if let Some(config) = experiment {
        let control = control.clone();
        tokio::task::spawn_blocking(move || control.start(config))
            .await?
            .map_err(|s| anyhow::anyhow!("{}", s.message()))?;
    }
    let signals = StopSignals::install().context("installing the signal handlers")?;
    println!("listening on {address}");
    tracing::info!(%address, "learner serving");
    let stopping = control.clone();
    // The streams end and new experiments are refused at once; the running
    // experiment stops after its checkpoint while the server still answers
    // status calls; then the server drains.
    let shutdown = async move {
        stop_requested(signals).await;
        exit_after(STOP_DEADLINE, "cusgail-learner");
        closing.send_replace(true);
        if let Err(error) = tokio::task::spawn_blocking(move || stopping.stop_all_and_wait()).await {
            tracing::error!(%error, "stopping the experiments");
        }
    };
    server
        .add_service(InterceptedService::new(ControlServer::new(control), check.clone()))
        .add_service(InterceptedService::new(weights, check.clone()))
        .add_service(InterceptedService::new(health_service, check.clone()))
        .add_service(InterceptedService::new(reflection, check.clone()))
        .add_service(InterceptedService::new(reflection_v1alpha, check))
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await
        .context("serving")?;
    tracing::info!("stopped");
    Ok(())
}
