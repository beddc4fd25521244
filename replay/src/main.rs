//! `cusgail-replay`: the replay service as a process.
//!
//! ```text
//! cusgail-replay [--config replay.toml] [--listen 127.0.0.1:50051] [--token-file FILE]
//!                [--tls-cert CERT.pem --tls-key KEY.pem]
//! ```
//! Binds to loopback unless told otherwise, prints `listening on ADDR` once
//! it serves, and guards every RPC (replay, health, reflection) with the
//! bearer token from `--token-file` or `CUSGAIL_TOKEN`. With `[shm] enabled
//! = true` it also takes samples from actors on this host over shared
//! memory (the service named by `shm.service`).

#![forbid(unsafe_code)]

use anyhow::{Context, Result};
use clap::Parser;
use cusgail_proto::auth::{BearerToken, load_token};
use cusgail_proto::connections::Connections;
use cusgail_proto::cusgail::v1::replay_server::ReplayServer;
use cusgail_replay::checkpoint;
use cusgail_replay::config::Config;
use cusgail_replay::routes::ReplayRoutes;
use cusgail_replay::service::ReplayService;
use cusgail_replay::shm::ShmIngest;
use cusgail_replay::state::State;
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "cusgail-replay", version, about = "Cusgail's replay service")]
struct Args {
    /// TOML configuration (see replay/src/config.rs for keys and defaults).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Address to serve on; overrides the config's `listen`.
    #[arg(long)]
    listen: Option<std::net::SocketAddr>,
    /// File holding the bearer token; otherwise CUSGAIL_TOKEN is used.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// TLS: this server's certificate (PEM; with --tls-key), for actors and
    /// learners on other hosts; without it replay speaks plain HTTP/2.
    #[arg(long)]
    tls_cert: Option<PathBuf>,
    /// TLS: the certificate's private key (PEM).
    #[arg(long)]
    tls_key: Option<PathBuf>,
    /// Checkpoint directory; overrides the config's `checkpoint_dir`.
    #[arg(long)]
    checkpoint_dir: Option<PathBuf>,
    /// Expert data set (MCAP); repeatable; adds to the config's `expert.files`.
    #[arg(long)]
    expert: Vec<PathBuf>,
}

#[tokio::main]
async fn main() -> std::process::ExitCode {
    cusgail_proto::logging::init();
    match serve(Args::parse()).await {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// Builds the expert table from data sets: every recorded vehicle-frame
/// observed on its recorded scene (the dataset crate computes observations;
/// replay only stores them).
fn load_expert(state: &mut State, files: &[PathBuf], history_frames: usize) -> Result<()> {
    let mut chunks = Vec::new();
    for file in files {
        let data = cusgail_dataset::read(file)?;
        let origin = file.display().to_string();
        chunks.extend(cusgail_dataset::expert_samples(&data, &origin, history_frames)?);
    }
    let header = cusgail_dataset::stream_header(history_frames, "");
    if let Some(expected) = &state.header {
        anyhow::ensure!(
            cusgail_replay::state::layout_of(expected) == cusgail_replay::state::layout_of(&header),
            "the expert data's layout differs from the checkpoint's"
        );
    }
    let samples = state.set_expert(&header, &chunks).context("building the expert table")?;
    let synthesized = state.expert.as_ref().map_or(0, |e| e.synthesized());
    tracing::info!(samples, synthesized, files = files.len(), "expert table loaded");
    Ok(())
}

/// How long replay may take from a stop signal to its exit: open streams
/// finishing, the shared-memory ingest closing and the final checkpoint.
const STOP_DEADLINE: std::time::Duration = std::time::Duration::from_secs(60);

/// What a client may send on one stream before replay reads it (HTTP/2
/// flow control; hyper's default is 1 MiB): also the most of a message
/// replay takes in before it refuses it for its size, which made refusing
/// an oversized message cost replay 1.0 ms instead of 0.4 ms. Loopback
/// ingest at full speed pays about 2 % for it (RELIABILITY.md).
const STREAM_WINDOW_BYTES: u32 = 256 << 10;

async fn serve(args: Args) -> Result<()> {
    let mut config = match &args.config {
        Some(path) => Config::load(path)?,
        None => Config::default(),
    };
    if let Some(listen) = args.listen {
        config.listen = listen;
    }
    if let Some(dir) = args.checkpoint_dir {
        config.checkpoint_dir = Some(dir);
    }
    let token = load_token(args.token_file.as_deref().or(config.token_file.as_deref())).map_err(anyhow::Error::msg)?;
    let mut server = cusgail_proto::tls::server(args.tls_cert.as_deref(), args.tls_key.as_deref())
        .map_err(anyhow::Error::msg)?
        .initial_stream_window_size(STREAM_WINDOW_BYTES);
    cusgail_proto::signal::survive_file_size_limit().context("installing the SIGXFSZ handler")?;
    let mut state = State::new(config.tables()?);
    if let Some(dir) = &config.checkpoint_dir {
        cusgail_dataset::atomic::remove_abandoned_temporaries(dir);
        let (restored, bad) = checkpoint::latest(dir);
        for error in bad {
            tracing::warn!(%error, "skipping a bad checkpoint; trying an older one");
        }
        if let Some(restored) = restored {
            restored.restore_into(&mut state).with_context(|| format!("restoring {}", restored.path.display()))?;
            tracing::info!(path = %restored.path.display(), samples = restored.samples, "restored checkpoint");
        }
    }
    config.expert.files.extend(args.expert);
    if state.expert.is_none() && !config.expert.files.is_empty() {
        load_expert(&mut state, &config.expert.files, config.expert.history_frames)?;
    }
    let service = ReplayService::new(state, config.checkpoint_dir.as_deref());
    if config.checkpoint_dir.is_some() && config.checkpoint_every_s > 0.0 {
        let periodic = service.clone();
        let every = std::time::Duration::from_secs_f64(config.checkpoint_every_s);
        tokio::spawn(async move {
            let mut ticks = tokio::time::interval(every);
            ticks.tick().await;
            loop {
                ticks.tick().await;
                if periodic.holds_data() {
                    // A failure is logged and counted by checkpoint_now.
                    let _ = periodic.checkpoint_now().await;
                }
            }
        });
    }

    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<ReplayServer<ReplayService>>().await;
    let served = [<ReplayServer<ReplayService> as tonic::server::NamedService>::NAME];
    let reflection = cusgail_proto::reflection_service(&served).context("building the reflection service")?;
    let reflection_v1alpha =
        cusgail_proto::reflection_service_v1alpha(&served).context("building the v1alpha reflection service")?;
    let connections = Connections::default();
    let guard = BearerToken::guarding(&token, &connections);
    let check = move |r| guard.check(r);

    let shm = if config.shm.enabled {
        Some(ShmIngest::start(service.clone(), &config.shm.service).context("starting the shared-memory ingest")?)
    } else {
        None
    };
    let listener =
        tokio::net::TcpListener::bind(config.listen).await.with_context(|| format!("cannot bind {}", config.listen))?;
    let address = listener.local_addr()?;
    let stopping = service.clone();
    let final_checkpoint = config.checkpoint_dir.is_some().then(|| service.clone());
    let replay = ReplayRoutes::new(service, config.max_message_bytes);
    let incoming = connections.incoming(listener);
    let signals = cusgail_proto::signal::StopSignals::install().context("installing the signal handlers")?;
    println!("listening on {address}");
    tracing::info!(%address, "replay serving");
    server
        .add_service(tonic::service::interceptor::InterceptedService::new(replay, check.clone()))
        .add_service(tonic::service::interceptor::InterceptedService::new(health_service, check.clone()))
        .add_service(tonic::service::interceptor::InterceptedService::new(reflection, check.clone()))
        .add_service(tonic::service::interceptor::InterceptedService::new(reflection_v1alpha, check))
        .serve_with_incoming_shutdown(incoming, async {
            cusgail_proto::signal::stop_requested(signals).await;
            cusgail_proto::signal::exit_after(STOP_DEADLINE, "cusgail-replay");
            stopping.close_streams();
        })
        .await
        .context("serving")?;
    // New connections are refused from here on; the last samples are taken
    // in before the final checkpoint.
    if let Some(shm) = shm {
        shm.stop()?;
    }
    if let Some(service) = final_checkpoint.filter(ReplayService::holds_data) {
        let written =
            service.checkpoint_now().await.map_err(|s| anyhow::anyhow!("final checkpoint: {}", s.message()))?;
        tracing::info!(path = %written.path, samples = written.samples, "final checkpoint written");
    }
    Ok(())
}
