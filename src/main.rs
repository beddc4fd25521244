//! `cusgail`: the command line of Cusgail — local mode, expert data sets,
//! benchmarks and the experiment client.

mod bench;
mod data;
mod exp;
mod local;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "cusgail", version, about = "Human-like driving from trajectory data with GAIL, PS-GAIL and Cus-GAIL")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train on this host: replay, learner and actors as child processes.
    Local(local::LocalArgs),
    /// Control experiments on a running learner.
    Exp(exp::ExpArgs),
    /// Expert trajectory data sets (MCAP).
    #[command(subcommand)]
    Data(data::DataCommand),
    /// Benchmarks, each beside the peer a user would pick instead.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result: Result<()> = match cli.command {
        Command::Local(args) => local::run(args),
        Command::Exp(args) => exp::run(args),
        Command::Data(command) => data::run(command),
        Command::Bench(command) => bench::run(command),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
