//! `cusgail health ADDR`: asks a Cusgail service (replay or the learner)
//! whether it serves, through the standard gRPC health service and the
//! bearer token; exits 0 when it answers SERVING. Containers use it as
//! their healthcheck; it needs no other tool in the image.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use cusgail_proto::auth::Bearer;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

#[derive(Args)]
pub struct HealthArgs {
    /// The service's address, e.g. http://127.0.0.1:50051 (https:// with --tls-ca).
    address: String,
    /// The CA certificate (PEM) that signed the service's TLS certificate.
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    /// One service's status (e.g. cusgail.v1.Replay); default: the server's.
    #[arg(long, default_value = "")]
    service: String,
    /// File holding the bearer token; otherwise CUSGAIL_TOKEN is used.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Seconds to wait for the answer.
    #[arg(long, default_value_t = 5.0)]
    timeout_s: f64,
}

pub fn run(args: HealthArgs) -> Result<()> {
    let token = cusgail_proto::auth::load_token(args.token_file.as_deref()).map_err(anyhow::Error::msg)?;
    let bearer = Bearer::new(&token).map_err(anyhow::Error::msg)?;
    let timeout = Duration::try_from_secs_f64(args.timeout_s).context("--timeout-s must be a positive number")?;
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let status = runtime.block_on(async {
        let channel = cusgail_proto::tls::endpoint(&args.address, args.tls_ca.as_deref())
            .map_err(anyhow::Error::msg)?
            .connect_timeout(timeout)
            .timeout(timeout)
            .connect()
            .await
            .with_context(|| format!("cannot connect to {}", args.address))?;
        let mut client = HealthClient::with_interceptor(channel, bearer);
        let answer = client
            .check(HealthCheckRequest { service: args.service.clone() })
            .await
            .with_context(|| format!("{}: health check", args.address))?;
        Ok::<_, anyhow::Error>(answer.into_inner().status())
    })?;
    if status != ServingStatus::Serving {
        bail!("{}: {}", args.address, status.as_str_name());
    }
    println!("{}: SERVING", args.address);
    Ok(())
}
