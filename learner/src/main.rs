//! `cusgail-learner`: the learner process.

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "cusgail-learner", version, about = "Cusgail's learner: trains the policy with libtorch")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Samples/s of the PPO and discriminator updates beside Python PyTorch,
    /// and of the actors' pure-Rust inference beside libtorch.
    Bench(cusgail_learner::bench::BenchArgs),
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Bench(args) => cusgail_learner::bench::run(&args),
    }
}
