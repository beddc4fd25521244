//! `cusgail data …`: generate and inspect expert data sets.

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use cusgail_dataset::{GenerateOptions, Summary};
use cusgail_sim::scenario::Scenario;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum DataCommand {
    /// Record the built-in expert drivers on a scenario into an MCAP data set.
    Generate {
        /// Built-in scenario name (merge, offramp, arterial) or a scenario TOML file.
        #[arg(long, default_value = "merge")]
        scenario: String,
        /// Recorded minutes (after the warm-up).
        #[arg(long, default_value_t = 10.0)]
        minutes: f64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Simulated seconds before recording starts, so the road is full.
        #[arg(long, default_value_t = 120.0)]
        warmup_s: f64,
        /// Leave out the Foxglove scene channel (a much smaller file).
        #[arg(long)]
        no_scene: bool,
        #[arg(long)]
        out: PathBuf,
    },
    /// Summarise a data set: vehicles, frames, styles, behaviours, speed and headway.
    Info {
        file: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Print the observation vector's table (Markdown).
    Schema,
}

pub fn run(command: DataCommand) -> Result<()> {
    match command {
        DataCommand::Generate { scenario, minutes, seed, warmup_s, no_scene, out } => {
            if !(minutes.is_finite() && minutes > 0.0 && minutes <= 24.0 * 60.0) {
                bail!("--minutes must be more than 0 and at most 1440, got {minutes}");
            }
            if !(warmup_s.is_finite() && (0.0..=3600.0).contains(&warmup_s)) {
                bail!("--warmup-s must be between 0 and 3600, got {warmup_s}");
            }
            let scenario = Scenario::load(&scenario)?;
            let options = GenerateOptions { minutes, seed, warmup_s, scene: !no_scene };
            let bar = ProgressBar::new(0).with_style(
                ProgressStyle::with_template("{msg:>10} [{bar:40}] {pos}/{len} ({eta})")
                    .expect("valid template")
                    .progress_chars("=> "),
            );
            let started = std::time::Instant::now();
            let generated = cusgail_dataset::generate(&scenario, &options, &out, &mut |p| {
                bar.set_message(p.phase);
                bar.set_length(p.total);
                bar.set_position(p.done);
            })?;
            bar.finish_and_clear();
            println!(
                "wrote {} ({:.1} MB): {} frames, {} vehicles, scenario {}, seed {seed}, in {:.1} s",
                out.display(),
                generated.bytes as f64 / 1e6,
                generated.frames,
                generated.vehicles,
                scenario.name,
                started.elapsed().as_secs_f64()
            );
            Ok(())
        }
        DataCommand::Info { file, json } => {
            let data = cusgail_dataset::read(&file)?;
            let summary = Summary::of(&data);
            if json {
                println!("{}", serde_json::to_string_pretty(&summary).context("encoding the summary")?);
            } else {
                print!("{summary}");
            }
            Ok(())
        }
        DataCommand::Schema => {
            print!("{}", cusgail_sim::observation::markdown_table());
            Ok(())
        }
    }
}
