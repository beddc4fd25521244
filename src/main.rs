//! `cusgail`: the command line of Cusgail — local mode, studies, expert data
//! sets, benchmarks and the experiment client.

mod bench;
mod data;
mod exp;
mod health;
mod local;
mod process;
mod study;
mod tls;

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::process::ExitCode;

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
    /// Whether a Cusgail service serves (gRPC health, with the token): a container healthcheck.
    Health(health::HealthArgs),
    /// TLS certificates for services reached from other hosts.
    #[command(subcommand)]
    Tls(tls::TlsCommand),
    /// A grid of local-mode runs and the papers' tables and figures from them (resumable).
    Study(study::StudyArgs),
    /// Benchmarks, each beside the peer a user would pick instead.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

fn main() -> ExitCode {
    cusgail_proto::logging::init();
    let cli = Cli::parse();
    let result: Result<ExitCode> = match cli.command {
        Command::Local(args) => local::run(args),
        Command::Study(args) => study::run(args),
        Command::Exp(args) => exp::run(args).map(|()| ExitCode::SUCCESS),
        Command::Health(args) => health::run(args).map(|()| ExitCode::SUCCESS),
        Command::Data(command) => data::run(command).map(|()| ExitCode::SUCCESS),
        Command::Bench(command) => bench::run(command).map(|()| ExitCode::SUCCESS),
        Command::Tls(command) => tls::run(command).map(|()| ExitCode::SUCCESS),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
