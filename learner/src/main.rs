//! `cusgail-learner`: the learner process.
//!
//! ```text
//! cusgail-learner serve --replay http://127.0.0.1:50051 [--listen 127.0.0.1:50052] [--token-file FILE]
//!                       [--out DIR] [--experiment FILE.toml]
//! cusgail-learner bench [--json] ...
//! ```
//!
//! `serve` hosts the `Weights` and `Control` services (and health and
//! reflection, all behind the bearer token), binds to loopback unless told
//! otherwise, prints `listening on ADDR` once it serves, and starts the
//! experiment of `--experiment` right away if one is given.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use cusgail_learner::experiment::ExperimentConfig;
use cusgail_learner::service::{ControlService, LearnerContext, WeightsService};
use cusgail_proto::auth::{BearerToken, load_token};
use cusgail_proto::cusgail::v1::{control_server::ControlServer, weights_server::WeightsServer};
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
    /// Samples/s of the PPO and discriminator updates beside Python PyTorch,
    /// and of the actors' pure-Rust inference beside libtorch.
    Bench(cusgail_learner::bench::BenchArgs),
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

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Bench(args) => cusgail_learner::bench::run(&args),
        Command::Serve(args) => {
            let runtime = tokio::runtime::Runtime::new().context("starting the tokio runtime")?;
            runtime.block_on(serve(args))
        }
    }
}

async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let token = load_token(args.token_file.as_deref()).map_err(anyhow::Error::msg)?;
    let experiment = match &args.experiment {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            Some(ExperimentConfig::from_toml(&text, &path.display().to_string()).map_err(anyhow::Error::msg)?)
        }
        None => None,
    };
    let hub = tokio::sync::watch::channel(None).0;
    let context = LearnerContext {
        replay_endpoint: args.replay.clone(),
        token: token.clone(),
        out_root: args.out.clone(),
        hub: hub.clone(),
        runtime: tokio::runtime::Handle::current(),
    };
    let control = ControlService::new(context);
    let listener =
        tokio::net::TcpListener::bind(args.listen).await.with_context(|| format!("cannot bind {}", args.listen))?;
    let address = listener.local_addr()?;
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<ControlServer<ControlService>>().await;
    health.set_serving::<WeightsServer<WeightsService>>().await;
    let reflection = cusgail_proto::reflection_service().context("building the reflection service")?;
    let guard = BearerToken::new(&token);
    let check = move |r| guard.check(r);
    let weights = WeightsServer::new(WeightsService::new(hub)).max_encoding_message_size(args.max_message_bytes);
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    if let Some(config) = experiment {
        let control = control.clone();
        tokio::task::spawn_blocking(move || control.start(config))
            .await?
            .map_err(|s| anyhow::anyhow!("{}", s.message()))?;
    }
    println!("listening on {address}");
    tracing::info!(%address, "learner serving");
    let stopping = control.clone();
    tonic::transport::Server::builder()
        .add_service(InterceptedService::new(ControlServer::new(control), check.clone()))
        .add_service(InterceptedService::new(weights, check.clone()))
        .add_service(InterceptedService::new(health_service, check.clone()))
        .add_service(InterceptedService::new(reflection, check))
        .serve_with_incoming_shutdown(incoming, shutdown_signal())
        .await
        .context("serving")?;
    // Ctrl-C or SIGTERM: the running experiment checkpoints, then stops.
    tokio::task::spawn_blocking(move || stopping.stop_all_and_wait()).await?;
    Ok(())
}

async fn shutdown_signal() {
    let mut terminate = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .expect("installing a SIGTERM handler");
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = terminate.recv() => {}
    }
}
