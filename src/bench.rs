//! `cusgail bench …`: performance figures beside a peer, in one run.
//!
//! `bench sim` measures vehicle-steps per second of the built-in training
//! segment on one thread — (a) dynamics with the expert drivers, (b) the same
//! plus the full observation of every vehicle every step, written into one
//! batch buffer as an actor would — and runs SUMO (`python/sumo_peer.py`) on
//! the same road and demand right after, reporting both and the ratios.
//!
//! `bench transport` ([`transport`]) measures samples/s and MB/s from actor
//! processes through replay's rollout table to a learner, over iceoryx2 and
//! over gRPC on loopback.

mod transport;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use cusgail_sim::observation::{OBSERVATION_LEN, Terminal, observe};
use cusgail_sim::road::LaneKind;
use cusgail_sim::scenario::{Entry, Scenario};
use cusgail_sim::traffic::{DT, Simulation};
use serde::Serialize;
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Simulation speed against SUMO on the training segment.
    Sim(SimArgs),
    /// Sample throughput from actor processes through replay to a learner, iceoryx2 beside gRPC.
    Transport(transport::TransportArgs),
    /// One producer process of `bench transport` (started by it).
    #[command(hide = true)]
    TransportProducer(transport::ProducerArgs),
    /// One flooder process of `bench transport --flooders` (started by it).
    #[command(hide = true)]
    TransportFlooder(transport::FlooderArgs),
}

#[derive(Args)]
pub struct SimArgs {
    /// Simulated seconds before measuring, so the road is full.
    #[arg(long, default_value_t = 120.0)]
    warmup_s: f64,
    /// Simulated seconds measured per repetition.
    #[arg(long, default_value_t = 300.0)]
    measure_s: f64,
    /// Repetitions of each measurement; the median is reported.
    #[arg(long, default_value_t = 5)]
    repeat: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Skip the SUMO side.
    #[arg(long)]
    no_sumo: bool,
    /// Python with the `eclipse-sumo` package (default: the project's .venv).
    #[arg(long, env = "CUSGAIL_PYTHON")]
    python: Option<PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

pub fn run(command: BenchCommand) -> Result<()> {
    match command {
        BenchCommand::Sim(args) => bench_sim(&args),
        BenchCommand::Transport(args) => transport::run(&args),
        BenchCommand::TransportProducer(args) => transport::produce(&args),
        BenchCommand::TransportFlooder(args) => transport::flood(&args),
    }
}

#[derive(Serialize)]
struct SimReport {
    scenario: String,
    measure_s: f64,
    repeat: usize,
    mean_vehicles: f64,
    observation_len: usize,
    dynamics_vehicle_steps_per_s: f64,
    observe_vehicle_steps_per_s: f64,
    sumo: Option<serde_json::Value>,
    dynamics_over_sumo: Option<f64>,
    observe_over_sumo: Option<f64>,
}

/// Median vehicle-steps per second of `repeat` runs of `steps` from the same
/// warmed-up state; `per_step` is called after every step.
fn measure(warm: &Simulation, steps: u64, repeat: usize, mut per_step: impl FnMut(&Simulation)) -> (f64, f64) {
    let mut rates = Vec::with_capacity(repeat);
    let mut vehicles = 0.0;
    for _ in 0..repeat {
        let mut sim = warm.clone();
        let mut vehicle_steps = 0u64;
        let started = Instant::now();
        for _ in 0..steps {
            sim.step();
            sim.drain_departures().for_each(drop);
            vehicle_steps += sim.vehicles().len() as u64;
            per_step(&sim);
        }
        rates.push(vehicle_steps as f64 / started.elapsed().as_secs_f64());
        vehicles = vehicle_steps as f64 / steps as f64;
    }
    rates.sort_by(f64::total_cmp);
    (rates[rates.len() / 2], vehicles)
}

fn bench_sim(args: &SimArgs) -> Result<()> {
    if args.repeat == 0
        || args.measure_s.is_nan()
        || args.measure_s <= 0.0
        || args.warmup_s.is_nan()
        || args.warmup_s < 0.0
    {
        bail!("--repeat must be at least 1 and --measure-s positive");
    }
    let scenario = Scenario::load("merge")?;
    let mut warm = Simulation::new(&scenario, args.seed);
    for _ in 0..(args.warmup_s / DT).round() as u64 {
        warm.step();
        warm.drain_departures().for_each(drop);
    }
    let steps = (args.measure_s / DT).round() as u64;
    let (dynamics, mean_vehicles) = measure(&warm, steps, args.repeat, |_| {});
    let mut batch = Vec::new();
    let (observed, _) = measure(&warm, steps, args.repeat, |sim| {
        batch.resize(sim.vehicles().len() * OBSERVATION_LEN, 0.0f32);
        for (i, out) in batch.chunks_exact_mut(OBSERVATION_LEN).enumerate() {
            observe(sim, i, Terminal::default(), out);
        }
    });
    let sumo = if args.no_sumo { None } else { Some(run_sumo(args, &scenario)?) };
    let ups = sumo.as_ref().and_then(|s| s["ups"].as_f64());
    let report = SimReport {
        scenario: scenario.name.clone(),
        measure_s: args.measure_s,
        repeat: args.repeat,
        mean_vehicles,
        observation_len: OBSERVATION_LEN,
        dynamics_vehicle_steps_per_s: dynamics,
        observe_vehicle_steps_per_s: observed,
        dynamics_over_sumo: ups.map(|u| dynamics / u),
        observe_over_sumo: ups.map(|u| observed / u),
        sumo,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "training segment \"{}\", {:.0} vehicles on the road on average, one thread",
        report.scenario, mean_vehicles
    );
    println!("{:<44}{:>16}", "", "vehicle-steps/s");
    println!("{:<44}{:>16.0}", "cusgail: dynamics + expert drivers", dynamics);
    println!("{:<44}{:>16.0}", format!("cusgail: + {OBSERVATION_LEN}-feature observation, all"), observed);
    if let (Some(sumo), Some(ups)) = (&report.sumo, ups) {
        let version = sumo["sumo_version"].as_str().unwrap_or("?");
        let vehicles = sumo["mean_vehicles"].as_f64().unwrap_or(f64::NAN);
        println!("{:<44}{:>16.0}", format!("SUMO {version} (UPS, {vehicles:.0} vehicles)"), ups);
        println!("ratios: dynamics {:.1}x SUMO, with observations {:.1}x SUMO", dynamics / ups, observed / ups);
    }
    Ok(())
}

/// Runs the SUMO peer on the scenario's demand and returns its JSON report.
fn run_sumo(args: &SimArgs, scenario: &Scenario) -> Result<serde_json::Value> {
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let python = args.python.clone().unwrap_or_else(|| repo.join(".venv/bin/python"));
    let flow_of = |keep: &dyn Fn(&Entry) -> bool| -> f64 {
        scenario.demand.entries.iter().filter(|e| keep(e)).map(|e| e.rate * 3600.0).sum()
    };
    let on_ramp = |e: &Entry| scenario.road.lanes[e.lane].kind == LaneKind::Acceleration;
    let output = Command::new(&python)
        .arg(repo.join("python/sumo_peer.py"))
        .args(["--warmup-s", &args.warmup_s.to_string(), "--measure-s", &args.measure_s.to_string()])
        .args(["--seed", &args.seed.to_string()])
        .args(["--main-flow-vph", &flow_of(&|e| !on_ramp(e)).to_string()])
        .args(["--ramp-flow-vph", &flow_of(&on_ramp).to_string()])
        .output()
        .with_context(|| {
            format!("cannot run {} (set --python or CUSGAIL_PYTHON, or pass --no-sumo)", python.display())
        })?;
    if !output.status.success() {
        bail!("the SUMO peer failed: {}", String::from_utf8_lossy(&output.stderr).trim());
    }
    serde_json::from_slice(&output.stdout).context("the SUMO peer printed no JSON report")
}
