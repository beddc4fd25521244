//! `cusgail data …`: generate, import, inspect, classify and synthesize expert data sets.

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use cusgail_dataset::import::{ImportOptions, ImportReport, highd, ngsim, sumo_fcd};
use cusgail_dataset::styles::{self, FitOptions, StyleModel, StyleReport};
use cusgail_dataset::synthesis::{SynthesisConfig, SynthesisReport};
use cusgail_dataset::{GenerateOptions, Summary};
use cusgail_proto::cusgail::v1::DriverStyle;
use cusgail_sim::driver::Style;
use cusgail_sim::scenario::Scenario;
use cusgail_sim::style::StyleFeature;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};

/// Formats `cusgail data import` reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ImportFormat {
    /// NGSIM trajectory CSVs (US-101, I-80, Lankershim, Peachtree).
    Ngsim,
    /// highD recordings (give XX_tracks.csv; its meta files sit beside it).
    Highd,
    /// SUMO floating car data (`sumo --fcd-output`).
    SumoFcd,
}

/// Formats `cusgail data export` writes.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum ExportFormat {
    /// NGSIM's 18-column trajectory CSV (feet, front bumpers).
    Ngsim,
    /// SUMO floating car data XML.
    SumoFcd,
}

/// highD's carriageways (`--direction`).
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum HighdDirection {
    /// drivingDirection 1: the upper lanes.
    Upper,
    /// drivingDirection 2: the lower lanes.
    Lower,
}

/// `cusgail data import`.
#[derive(clap::Args)]
pub struct ImportArgs {
    #[arg(long, value_enum)]
    format: ImportFormat,
    /// Input files, read in order as parts of one recording.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    #[arg(long)]
    out: PathBuf,
    /// The road the tracks drive on, in their coordinates: a built-in
    /// scenario name or a scenario TOML file. Where it is not given, one
    /// is fitted to the data (written beside OUT as OUT's stem +
    /// `.road.toml`; sumo-fcd needs the `lane` attribute for it).
    #[arg(long)]
    road: Option<String>,
    /// Passes of the [1 2 1]/4 position filter before actions are derived
    /// (default: 40 for ngsim, whose positions are noisy; none otherwise).
    #[arg(long)]
    smoothing: Option<usize>,
    /// ngsim: the location to keep from a file that holds several
    /// (the Location column: us-101, i-80, lankershim, peachtree).
    #[arg(long)]
    location: Option<String>,
    /// highd: the carriageway to import (one data set each).
    #[arg(long, value_enum)]
    direction: Option<HighdDirection>,
    /// The driving style a source class stands for, e.g.
    /// `cautious=conservative,standard=normal,sporty=aggressive`: the
    /// vehicles' ground truth, which only scores the driver classifier
    /// (`cusgail data styles`).
    #[arg(long, value_delimiter = ',')]
    class_styles: Vec<String>,
    /// Length and width (m) of vehicles the file gives no size.
    #[arg(long, value_delimiter = ',', default_values_t = [5.0, 1.8])]
    vehicle_size: Vec<f64>,
    /// Leave out the Foxglove scene channel.
    #[arg(long)]
    no_scene: bool,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand)]
pub enum DataCommand {
    /// Record the built-in expert drivers on a scenario into an MCAP data set.
    Generate {
        /// Built-in scenario name (merge, interchange, offramp, arterial) or a scenario TOML file.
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
    /// Run the driver classifier (k-means over per-moment style features) on
    /// a data set and store each vehicle's style in it.
    Classify {
        file: PathBuf,
        /// Label with the classifier stored in this (training) data set
        /// instead of fitting one on FILE.
        #[arg(long)]
        model_from: Option<PathBuf>,
        /// Style features to cluster, comma-separated (`paper` for the
        /// paper's eight); default: calibrated_time_gap,calibrated_max_acceleration.
        #[arg(long, value_delimiter = ',')]
        features: Vec<String>,
        /// Length of a moment, s; default 20.
        #[arg(long)]
        window_s: Option<f64>,
        /// Time between moments, s; default 1.
        #[arg(long)]
        stride_s: Option<f64>,
        /// Seeds k-means' initialisations.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// DSD: synthesize more samples of the rare behaviours in FILE
    /// (overtaking, cutting in, continuous lane changes, restricted area,
    /// red-light running, wrong way, hard braking into a queue) into a data
    /// set of their own, and print the report (seed 000 Table 1's shape).
    Synthesize {
        file: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Synthesis settings (TOML, top-level keys; every key has a default).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Import recorded trajectories into a data set on a given road, and
    /// print what was kept and dropped: NGSIM CSVs, highD recordings, SUMO
    /// FCD XML (streamed).
    Import(ImportArgs),
    /// Write a data set's frames in another format (NGSIM CSV, SUMO FCD XML).
    Export {
        file: PathBuf,
        #[arg(long, value_enum)]
        format: ExportFormat,
        #[arg(long)]
        out: PathBuf,
    },
    /// Score a data set's driver-style classification against the
    /// simulator's ground truth: confusion matrix, accuracy per class and
    /// overall, moments that disagree with their vehicle's label.
    Styles {
        file: PathBuf,
        #[arg(long)]
        json: bool,
    },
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
        DataCommand::Classify { file, model_from, features, window_s, stride_s, seed } => {
            let fit = fit_options(&features, window_s, stride_s, seed)?;
            classify(&file, model_from.as_deref(), &fit)?;
            let report = StyleReport::of(&cusgail_dataset::read(&file)?).context("the classification just written")?;
            println!("{report}");
            Ok(())
        }
        DataCommand::Synthesize { file, out, config, json } => {
            let config = match &config {
                Some(path) => {
                    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
                    SynthesisConfig::from_toml(&text, &path.display().to_string()).map_err(anyhow::Error::msg)?
                }
                None => SynthesisConfig::default(),
            };
            let report = synthesize(&file, &out, &config)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report).context("encoding the report")?);
            } else {
                println!("{report}");
            }
            Ok(())
        }
        DataCommand::Import(args) => {
            let report = import(&args)?;
            if args.json {
                println!("{}", serde_json::to_string_pretty(&report).context("encoding the report")?);
            } else {
                println!("wrote {}\n{report}", args.out.display());
            }
            Ok(())
        }
        DataCommand::Export { file, format, out } => {
            check_out(&out)?;
            let data = cusgail_dataset::read(&file)?;
            match format {
                ExportFormat::Ngsim => ngsim::export(&data, &out),
                ExportFormat::SumoFcd => sumo_fcd::export(&data, &out),
            }
            .with_context(|| format!("writing {}", out.display()))?;
            println!("wrote {}: {} frames of {} vehicles", out.display(), data.frames.len(), data.vehicles.len());
            Ok(())
        }
        DataCommand::Styles { file, json } => {
            let data = cusgail_dataset::read(&file)?;
            let Some(report) = StyleReport::of(&data) else {
                bail!(
                    "{}: no driver-style classification; run `cusgail data classify {}` first",
                    file.display(),
                    file.display()
                );
            };
            if json {
                println!("{}", serde_json::to_string_pretty(&report).context("encoding the report")?);
            } else {
                println!("{report}");
            }
            Ok(())
        }
    }
}

/// Refuses an `--out` that cannot be written before any work is done.
fn check_out(out: &Path) -> Result<()> {
    cusgail_dataset::atomic::check_destination(out).map_err(|e| anyhow::anyhow!("--out {}: {e}", out.display()))
}

/// `cusgail data import`: parses, builds and writes (nothing is written
/// when any input is bad).
fn import(args: &ImportArgs) -> Result<ImportReport> {
    let ImportArgs { format, inputs, out, class_styles, vehicle_size, no_scene, .. } = args;
    if inputs.iter().any(|input| input == out) {
        bail!("--out {} is one of the inputs: write the data set elsewhere", out.display());
    }
    check_out(out)?;
    // NGSIM's positions are noisy; the other formats' are exact.
    let (default_smoothing, standing_speed) = match format {
        ImportFormat::Ngsim => (ngsim::DEFAULT_SMOOTHING_PASSES, ngsim::STANDING_SPEED),
        _ => (cusgail_dataset::import::DEFAULT_SMOOTHING_PASSES, cusgail_sim::kinematics::STANDING_SPEED),
    };
    let smoothing = args.smoothing.unwrap_or(default_smoothing);
    if smoothing > 200 {
        bail!("--smoothing must be at most 200 passes, got {smoothing}");
    }
    let [length, width] = vehicle_size[..] else { bail!("--vehicle-size takes LENGTH,WIDTH") };
    if !(length.is_finite() && width.is_finite() && length > 0.0 && width > 0.0) {
        bail!("--vehicle-size {length},{width}: both must be above 0 m");
    }
    let refuse = |flag: &str, only: &str| bail!("{flag} is for --format {only} only");
    if args.location.is_some() && *format != ImportFormat::Ngsim {
        return refuse("--location", "ngsim");
    }
    if args.direction.is_some() && *format != ImportFormat::Highd {
        return refuse("--direction", "highd");
    }
    let options =
        ImportOptions { smoothing_passes: smoothing, standing_speed, class_styles: class_styles_of(class_styles)? };
    let paths: Vec<&Path> = inputs.iter().map(PathBuf::as_path).collect();
    let started = std::time::Instant::now();
    // The parsed tracks, the format's name and the road it fitted (if any).
    let (parsed, format_name, fitted) = match format {
        ImportFormat::SumoFcd => {
            let sizes = sumo_fcd::FcdOptions { default_length: length, default_width: width };
            let data = sumo_fcd::parse(&paths, &sizes)?;
            let fitted = if args.road.is_none() { Some(data.fitted_road(&paths)?) } else { None };
            (data.parsed, "sumo-fcd", fitted)
        }
        ImportFormat::Ngsim => {
            let data = ngsim::parse(&paths, args.location.as_deref())?;
            if data.duplicate_rows > 0 {
                eprintln!("dropped {} rows repeated exactly", data.duplicate_rows);
            }
            let fitted = if args.road.is_none() { Some(data.fitted_road(&paths)) } else { None };
            (data.parsed, "ngsim", fitted)
        }
        ImportFormat::Highd => {
            let [tracks] = paths[..] else { bail!("--format highd reads one recording: give its XX_tracks.csv") };
            let direction = match args.direction {
                Some(HighdDirection::Upper) => highd::Direction::Upper,
                Some(HighdDirection::Lower) => highd::Direction::Lower,
                None => bail!(
                    "a highD recording holds two carriageways: give --direction upper (drivingDirection 1) or lower (2), one data set each"
                ),
            };
            let recording = highd::parse(tracks, direction)?;
            (recording.parsed, "highd", Some(recording.road_toml))
        }
    };
    let scenario = match &args.road {
        Some(road) => Scenario::load(road)?,
        None => {
            let toml = fitted.expect("every format fits a road where --road is not given");
            let road_file = out.with_extension("road.toml");
            cusgail_dataset::atomic::write_file(&road_file, toml.as_bytes())
                .with_context(|| format!("writing the fitted road {}", road_file.display()))?;
            // On stderr: stdout holds the report alone (`--json`).
            eprintln!("fitted road written to {} (pass it back with --road after fixing it)", road_file.display());
            Scenario::from_toml(&toml, &road_file.display().to_string())
                .with_context(|| format!("the road fitted to {}", inputs[0].display()))?
        }
    };
    let meta = cusgail_proto::cusgail::v1::Import {
        format: format_name.into(),
        files: inputs.iter().map(|p| p.display().to_string()).collect(),
        source_dt: parsed.source_dt,
        smoothing_passes: smoothing as u32,
    };
    let parsed_in = started.elapsed();
    let (data, report) = cusgail_dataset::import::build(&scenario, parsed, meta, &options);
    let built_in = started.elapsed() - parsed_in;
    if data.vehicles.is_empty() {
        bail!("no track of {} could be imported on the road {}:\n{report}", inputs[0].display(), scenario.name);
    }
    if *no_scene {
        cusgail_dataset::write_dataset(out, &data)?;
    } else {
        cusgail_dataset::write_dataset_with_scene(out, &data, &scenario.road)?;
    }
    let written_in = started.elapsed() - parsed_in - built_in;
    tracing::info!(
        "import of {} rows: parsed in {:.2} s, built in {:.2} s, written in {:.2} s",
        report.rows,
        parsed_in.as_secs_f64(),
        built_in.as_secs_f64(),
        written_in.as_secs_f64()
    );
    Ok(report)
}

/// `--class-styles CLASS=STYLE,...`.
fn class_styles_of(pairs: &[String]) -> Result<std::collections::BTreeMap<String, DriverStyle>> {
    let mut styles = std::collections::BTreeMap::new();
    for pair in pairs {
        let Some((class, style)) = pair.split_once('=') else {
            bail!("--class-styles {pair:?}: give CLASS=STYLE (conservative, normal or aggressive)");
        };
        let Some(style) = Style::ALL.into_iter().find(|s| s.name() == style) else {
            bail!("--class-styles {pair:?}: unknown style {style:?} (conservative, normal or aggressive)");
        };
        // The simulator's styles carry the wire values.
        styles.insert(class.to_string(), DriverStyle::try_from(style as i32).expect("a style's wire value"));
    }
    Ok(styles)
}

fn fit_options(features: &[String], window_s: Option<f64>, stride_s: Option<f64>, seed: u64) -> Result<FitOptions> {
    let defaults = FitOptions::default();
    let frames = |seconds: Option<f64>, flag: &str, default: usize| -> Result<usize> {
        let Some(seconds) = seconds else { return Ok(default) };
        let frames = (seconds / cusgail_sim::traffic::DT).round();
        if !(seconds.is_finite() && (1.0..=36_000.0).contains(&frames)) {
            bail!("{flag} must be between 0.1 and 3600 s, got {seconds}");
        }
        Ok(frames as usize)
    };
    let mut options = FitOptions {
        window_frames: frames(window_s, "--window-s", defaults.window_frames)?,
        stride_frames: frames(stride_s, "--stride-s", defaults.stride_frames)?,
        seed,
        ..defaults
    };
    if !features.is_empty() {
        options.features = Vec::new();
        for name in features {
            match (name.as_str(), StyleFeature::from_name(name)) {
                ("paper", _) => options.features.extend(StyleFeature::paper()),
                (_, Some(feature)) => options.features.push(feature),
                _ => bail!(
                    "--features: unknown style feature {name:?}; known: paper, {}",
                    StyleFeature::ALL.map(StyleFeature::name).join(", ")
                ),
            }
        }
    }
    Ok(options)
}

/// Classifies the data set at `file` (fitting on it, or with the model
/// stored in `model_from`) and stores the labels in it.
fn classify(file: &Path, model_from: Option<&Path>, options: &FitOptions) -> Result<()> {
    let data = cusgail_dataset::read(file)?;
    let origin = file.display().to_string();
    let classification = match model_from {
        None => styles::fit(&data, &origin, options)?,
        Some(source) => {
            let trained = cusgail_dataset::read(source)?;
            let model = trained.styles.and_then(|s| s.model).with_context(|| {
                format!(
                    "{}: no driver classifier to label with; run `cusgail data classify` on it first",
                    source.display()
                )
            })?;
            StyleModel::from_proto(&model).map_err(anyhow::Error::msg)?.classify(&data, &origin)?
        }
    };
    styles::write_classification(file, &classification)?;
    Ok(())
}

/// Synthesizes rare samples of the data set at `file` into `out` (which must
/// not be `file`: nothing stored is overwritten by its own synthesis).
pub fn synthesize(file: &Path, out: &Path, config: &SynthesisConfig) -> Result<SynthesisReport> {
    if out.exists() && std::fs::canonicalize(out).ok() == std::fs::canonicalize(file).ok() {
        bail!("--out {} is the input data set; write the synthesized samples to a file of their own", out.display());
    }
    check_out(out)?;
    synthesize_data(&cusgail_dataset::read(file)?, &file.display().to_string(), out, config)
}

/// [`synthesize`] from a data set already read from `origin`.
pub fn synthesize_data(
    data: &cusgail_dataset::Dataset,
    origin: &str,
    out: &Path,
    config: &SynthesisConfig,
) -> Result<SynthesisReport> {
    let started = std::time::Instant::now();
    let synthesized = cusgail_dataset::synthesis::synthesize(data, origin, config)?;
    cusgail_dataset::write_dataset(out, &synthesized.dataset)?;
    eprintln!(
        "wrote {} ({} windows, {} frames) in {:.1} s",
        out.display(),
        synthesized.dataset.info.synthesis.as_ref().map_or(0, |s| s.window_frames.len()),
        synthesized.dataset.frames.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(synthesized.report)
}
