//! `cusgail exp …`: the experiment client of the learner's `Control` service.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use cusgail_proto::auth::Bearer;
use cusgail_proto::cusgail::v1::{
    EvaluateRequest, EvaluateResponse, ExperimentRef, ExperimentState, ExperimentStatus, ListExperimentsRequest,
    StartExperimentRequest, control_client::ControlClient,
};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

pub type Control = ControlClient<InterceptedService<Channel, Bearer>>;

#[derive(Args)]
pub struct ExpArgs {
    /// The learner's address.
    #[arg(long, default_value = "http://127.0.0.1:50052", global = true)]
    learner: String,
    /// File holding the bearer token; otherwise CUSGAIL_TOKEN is used.
    #[arg(long, global = true)]
    token_file: Option<PathBuf>,
    /// The CA certificate (PEM) that signed the learner's TLS certificate
    /// (for an https:// address).
    #[arg(long, global = true)]
    tls_ca: Option<PathBuf>,
    #[command(subcommand)]
    command: ExpCommand,
}

#[derive(Subcommand)]
enum ExpCommand {
    /// Start an experiment from its TOML config.
    Start {
        config: PathBuf,
        #[arg(long)]
        name: Option<String>,
    },
    /// Status of one experiment (default: the newest).
    Status {
        id: Option<String>,
    },
    List,
    Pause {
        id: String,
    },
    Resume {
        id: String,
    },
    /// Stop after a last checkpoint.
    Stop {
        id: String,
    },
    Checkpoint {
        id: String,
    },
    /// Evaluate the newest weights (or the best on validation) on the test segment and print the table.
    Evaluate {
        id: String,
        #[arg(long, value_delimiter = ',')]
        agents: Vec<u32>,
        #[arg(long, default_value_t = 0)]
        episodes: u32,
        /// The run's best policy on validation instead of the newest.
        #[arg(long)]
        best: bool,
        /// Rollouts per episode for the realism score (default: the
        /// experiment's `evaluation.realism_rollouts`; 0: not measured).
        #[arg(long)]
        realism_rollouts: Option<u32>,
    },
    /// Follow the metrics as they are logged.
    Metrics {
        id: String,
    },
}

pub async fn connect(endpoint: &str, token: &str, tls_ca: Option<&Path>) -> Result<Control> {
    let bearer = Bearer::new(token).map_err(anyhow::Error::msg)?;
    let channel = cusgail_proto::tls::endpoint(endpoint, tls_ca)
        .map_err(|e| anyhow::anyhow!("the learner's address: {e}"))?
        .connect()
        .await
        .with_context(|| format!("cannot connect to the learner at {endpoint}"))?;
    Ok(ControlClient::with_interceptor(channel, bearer).max_decoding_message_size(64 << 20))
}

pub fn run(args: ExpArgs) -> Result<()> {
    let token = cusgail_proto::auth::load_token(args.token_file.as_deref()).map_err(anyhow::Error::msg)?;
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async {
        let mut control = connect(&args.learner, &token, args.tls_ca.as_deref()).await?;
        let id = |id: String| ExperimentRef { id };
        match args.command {
            ExpCommand::Start { config, name } => {
                let config_toml =
                    std::fs::read_to_string(&config).with_context(|| format!("reading {}", config.display()))?;
                let request = StartExperimentRequest { config_toml, name: name.unwrap_or_default() };
                print_status(&control.start_experiment(request).await?.into_inner());
            }
            ExpCommand::Status { id: which } => {
                print_status(&control.get_status(id(which.unwrap_or_default())).await?.into_inner())
            }
            ExpCommand::List => {
                for status in control.list_experiments(ListExperimentsRequest {}).await?.into_inner().experiments {
                    print_status(&status);
                }
            }
            ExpCommand::Pause { id: which } => print_status(&control.pause(id(which)).await?.into_inner()),
            ExpCommand::Resume { id: which } => print_status(&control.resume(id(which)).await?.into_inner()),
            ExpCommand::Stop { id: which } => print_status(&control.stop(id(which)).await?.into_inner()),
            ExpCommand::Checkpoint { id: which } => {
                let done = control.checkpoint_now(id(which)).await?.into_inner();
                println!("checkpoint at iteration {}: {}", done.iteration, done.path);
            }
            ExpCommand::Evaluate { id: which, agents, episodes, best, realism_rollouts } => {
                let request = EvaluateRequest {
                    id: which,
                    scenario: String::new(),
                    agent_counts: agents,
                    episodes,
                    best,
                    realism_rollouts,
                };
                print_evaluation(&control.evaluate(request).await?.into_inner());
            }
            ExpCommand::Metrics { id: which } => {
                let mut updates = control.stream_metrics(id(which)).await?.into_inner();
                while let Some(update) = updates.message().await? {
                    let scalars: Vec<String> =
                        update.scalars.iter().map(|s| format!("{}={:.4}", s.tag, s.value)).collect();
                    println!("iteration {}: {}", update.iteration, scalars.join(" "));
                }
            }
        }
        Ok(())
    })
}

pub fn state_name(status: &ExperimentStatus) -> &'static str {
    match ExperimentState::try_from(status.state).unwrap_or(ExperimentState::Unspecified) {
        ExperimentState::Unspecified => "unknown",
        ExperimentState::Starting => "starting",
        ExperimentState::Running => "running",
        ExperimentState::Paused => "paused",
        ExperimentState::Stopping => "stopping",
        ExperimentState::Stopped => "stopped",
        ExperimentState::Failed => "failed",
    }
}

fn print_status(s: &ExperimentStatus) {
    println!(
        "{} ({}): {} — iteration {}, policy v{}, {} agents/sim, {} env steps ({:.0}/s){}{}{}",
        s.id,
        s.algorithm,
        state_name(s),
        s.iteration,
        s.policy_version,
        s.controlled_agents,
        s.env_steps,
        s.env_steps_per_second,
        if s.best_policy_version == 0 {
            String::new()
        } else {
            format!(", best on validation v{} (loss {:.3})", s.best_policy_version, s.best_validation_loss)
        },
        if s.write_failures == 0 {
            String::new()
        } else {
            format!("; {} files not written, the last: {}", s.write_failures, s.last_write_error)
        },
        if s.error.is_empty() { String::new() } else { format!("; error: {}", s.error) }
    );
}

/// The evaluation table (rows with `agents` 0 are the expert oracle), in
/// the shape of seed 000's Tables 3–6.
pub fn print_evaluation(e: &EvaluateResponse) {
    let which = if e.best_on_validation { " (the run's best on validation)" } else { "" };
    println!("evaluation of policy v{}{which} on {}:", e.policy_version, e.scenario);
    let (oracle, rows): (Vec<_>, Vec<_>) = e.rows.iter().cloned().partition(|r| r.agents == 0);
    print!("{}", cusgail_policy::evaluate::table(&rows, oracle.first()));
    if !e.recording.is_empty() {
        println!("recording of the evaluation rollouts (open in Foxglove): {}", e.recording);
    }
}
