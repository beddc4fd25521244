//! `cusgail study PLAN.toml`: a grid of local-mode runs (methods, ablation
//! rows, seeds, balance-penalty values; `plan`), made one after another or
//! `parallel` at a time, then `results.json` (every run's evaluations on
//! the test and training roads, and its training curves) and `report.md`
//! with the papers' tables and figures (`report`, `plot`).
//!
//! Resumable: each run lives in `OUT/runs/<id>/`, and `finished.json` there
//! marks it done. A study started again skips finished runs and starts
//! over every other one (its directory cut short by a kill is removed), so
//! each result comes from one uninterrupted run — what lock-step mode's
//! guarantee covers. Run ids hold a digest of what the run trains: a plan
//! changed since leaves the old runs aside rather than mixing them in.

mod plan;
mod plot;
mod report;

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::process::{ChildProcess, sibling};
pub use plan::{Group, Plan, Run};

#[derive(Args)]
pub struct StudyArgs {
    /// The study plan (TOML; see studies/quick.toml).
    plan: PathBuf,
    /// Where the runs, results.json and report.md go (default: out/study-<plan name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write results.json and report.md from the runs finished so far, and run nothing.
    #[arg(long)]
    report_only: bool,
}

/// The scalars of a run's training kept in results.json: what the report
/// plots and what a collapse is judged by.
const CURVES: [&str; 4] = ["discriminator/accuracy", "rollout/reward_mean", "validation/loss", "perf/iteration_s"];

/// `runs/<id>/finished.json`: written when the run's local mode exited 0.
#[derive(Serialize, Deserialize)]
struct Finished {
    wall_s: f64,
}

/// One run's entry in results.json.
#[derive(Serialize, Deserialize, Clone)]
pub struct RunRecord {
    pub id: String,
    /// (table, row label) for each table it is in.
    pub rows: Vec<(Group, String)>,
    pub seed: u64,
    pub gamma: Option<f64>,
    /// finished | failed | not run
    pub status: String,
    pub wall_s: Option<f64>,
    pub error: Option<String>,
    /// Local mode's result.json: the evaluations on the test and training roads.
    pub result: Option<serde_json::Value>,
    /// [`CURVES`] by tag, as (iteration, value).
    pub curves: Curves,
}

/// Scalars by tag, as (iteration, value).
pub type Curves = BTreeMap<String, Vec<(i64, f64)>>;

pub fn run(args: StudyArgs) -> Result<ExitCode> {
    let plan = Plan::load(&args.plan)?;
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from(format!("out/study-{}", plan::slug(&plan.name))));
    let runs_dir = out.join("runs");
    std::fs::create_dir_all(&runs_dir).with_context(|| format!("creating {}", runs_dir.display()))?;
    // The plots need a font; a study must not find that out after hours.
    plot::load_font()?;
    let mut failures = BTreeMap::new();
    if !args.report_only {
        let pending: Vec<&Run> =
            plan.runs.iter().filter(|r| !runs_dir.join(&r.id).join("finished.json").exists()).collect();
        eprintln!(
            "study {}: {} runs, {} finished before, {} to run, {} at a time; in {}",
            plan.name,
            plan.runs.len(),
            plan.runs.len() - pending.len(),
            pending.len(),
            plan.parallel,
            out.display()
        );
        prepare(&plan, &out, &runs_dir, &pending)?;
        failures = execute(&plan, &out, &runs_dir, &pending)?;
    }
    let records: Vec<RunRecord> = plan.runs.iter().map(|r| record(&runs_dir, r, failures.get(&r.id))).collect();
    let results = out.join("results.json");
    let json = serde_json::json!({ "study": plan.name, "plan": args.plan.display().to_string(), "runs": records });
    cusgail_dataset::atomic::write_file(&results, &serde_json::to_vec_pretty(&json).expect("serialisable"))
        .with_context(|| format!("writing {}", results.display()))?;
    let command = format!("cusgail study {}", args.plan.display());
    let report = report::write(&plan, &records, &out, &command)?;
    let finished = records.iter().filter(|r| r.status == "finished").count();
    eprintln!(
        "{finished} of {} runs finished; results: {}; report: {}",
        records.len(),
        results.display(),
        report.display()
    );
    Ok(if finished == records.len() { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}

/// Removes what runs cut short left, writes each pending run's experiment
/// and has the learner check it (every run of the grid is refused before
/// the first trains), and makes the shared data sets once.
fn prepare(plan: &Plan, out: &Path, runs_dir: &Path, pending: &[&Run]) -> Result<()> {
    let learner = sibling("cusgail-learner")?;
    for run in pending {
        if runs_dir.join(&run.id).exists() {
            eprintln!("{}: cut short or failed before; starting it over", run.id);
        }
        let path = reset_run(runs_dir, run)?;
        crate::local::check_experiment(&learner, &path)
            .with_context(|| format!("run {} ({})", run.id, path.display()))?;
    }
    if !pending.is_empty() && plan.data.is_none() {
        crate::local::prepare_default_data(&out.join("data"))?;
    }
    Ok(())
}

/// Empties a run's directory but for its experiment file; returns that file.
fn reset_run(runs_dir: &Path, run: &Run) -> Result<PathBuf> {
    let dir = runs_dir.join(&run.id);
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = experiment_path(runs_dir, run);
    std::fs::write(&path, &run.experiment).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

fn experiment_path(runs_dir: &Path, run: &Run) -> PathBuf {
    runs_dir.join(&run.id).join("study-experiment.toml")
}

/// Runs `pending`, at most `plan.parallel` at a time, with a progress bar
/// over the whole study; returns why each failed run failed. A stop signal
/// ends the runs in flight (they start over next time) and the study.
fn execute(plan: &Plan, out: &Path, runs_dir: &Path, pending: &[&Run]) -> Result<BTreeMap<String, String>> {
    let runtime = tokio::runtime::Runtime::new()?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let _entered = runtime.enter();
        let mut signals = cusgail_proto::signal::StopSignals::install()?;
        let stop = stop.clone();
        runtime.spawn(async move {
            signals.next().await;
            stop.store(true, Ordering::SeqCst);
        });
    }
    let binary = std::env::current_exe().context("finding the cusgail binary")?;
    let mut durations = Durations::read(plan, runs_dir);
    let bar = ProgressBar::new(plan.runs.len() as u64).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} runs [{elapsed}] {msg}").expect("a valid template"),
    );
    bar.set_position((plan.runs.len() - pending.len()) as u64);
    let mut queue: VecDeque<(&Run, u32)> = pending.iter().map(|&run| (run, 0)).collect();
    let mut running: Vec<InFlight> = Vec::new();
    let mut failures = BTreeMap::new();
    loop {
        while running.len() < plan.parallel as usize && !stop.load(Ordering::SeqCst) {
            let Some((run, attempt)) = queue.pop_front() else { break };
            if attempt > 0 {
                reset_run(runs_dir, run)?;
            }
            let child = start(&binary, plan, out, runs_dir, run)?;
            let log = runs_dir.join(&run.id).join("local.log");
            bar.suspend(|| eprintln!("{}: started (log: {})", run.id, log.display()));
            running.push(InFlight { run, child, started: Instant::now(), attempt, progress: Progress::new() });
        }
        if running.is_empty() {
            break;
        }
        if stop.load(Ordering::SeqCst) {
            bar.abandon_with_message("stopped: the runs in flight start over next time");
            for flight in &mut running {
                flight.child.stop(libc::SIGKILL, Duration::from_secs(5));
            }
            bail!("stopped by a signal; `cusgail study` with the same plan and --out goes on from the finished runs");
        }
        let mut k = 0;
        while k < running.len() {
            let dir = runs_dir.join(&running[k].run.id);
            let status = match running[k].child.try_exited() {
                Some(status) => Ok(status),
                None if running[k].progress.stalled(&dir, plan.stall) => Err(format!(
                    "stalled: nothing written under {} for {} (see its local.log and logs/); stopped",
                    dir.display(),
                    clock(plan.stall.as_secs_f64())
                )),
                None => {
                    k += 1;
                    continue;
                }
            };
            let InFlight { run, mut child, started, attempt, .. } = running.swap_remove(k);
            let wall_s = started.elapsed().as_secs_f64();
            let why = match status {
                Ok(status) if status.success() && dir.join("result.json").exists() => None,
                Ok(status) if status.success() => {
                    Some("exited 0 without a result.json (it stopped before its evaluation)".to_string())
                }
                Ok(status) => Some(child.death(status)),
                Err(stalled) => {
                    child.stop(libc::SIGKILL, Duration::from_secs(5));
                    Some(stalled)
                }
            };
            match why {
                None => {
                    let marker = serde_json::to_vec(&Finished { wall_s }).expect("serialisable");
                    cusgail_dataset::atomic::write_file(&dir.join("finished.json"), &marker)?;
                    durations.add(run, wall_s);
                    // Read outside `suspend`, which holds the bar's lock.
                    let (done, total) = (bar.position() + 1, plan.runs.len());
                    let left = estimate(&durations, &running, queue.iter().map(|q| q.0), plan.parallel);
                    bar.suspend(|| {
                        eprintln!("{}: finished in {} ({done} of {total} done; {left})", run.id, clock(wall_s))
                    });
                    bar.inc(1);
                }
                Some(why) if attempt < plan.retries => {
                    bar.suspend(|| eprintln!("{}: failed: {why}; it goes again at the end of the queue", run.id));
                    queue.push_back((run, attempt + 1));
                }
                Some(why) => {
                    bar.suspend(|| eprintln!("{}: failed: {why}", run.id));
                    failures.insert(run.id.clone(), why);
                    bar.inc(1);
                }
            }
        }
        let now: Vec<&str> = running.iter().map(|f| f.run.id.as_str()).collect();
        let left = estimate(&durations, &running, queue.iter().map(|q| q.0), plan.parallel);
        bar.set_message(format!("{} · {left}", now.join(", ")));
        std::thread::sleep(Duration::from_millis(500));
    }
    bar.finish_with_message(format!("{} failed", failures.len()));
    Ok(failures)
}

/// A run being made.
struct InFlight<'a> {
    run: &'a Run,
    child: ChildProcess,
    started: Instant,
    /// Earlier tries of this run in this study.
    attempt: u32,
    progress: Progress,
}

/// Whether a run still writes: the newest change under its directory but
/// its logs, which a stuck run keeps writing (its learner logs that it
/// waits for samples), looked at every [`PROGRESS_EVERY`].
struct Progress {
    newest: Option<std::time::SystemTime>,
    changed: Instant,
    looked: Instant,
}

const PROGRESS_EVERY: Duration = Duration::from_secs(20);

impl Progress {
    fn new() -> Self {
        Self { newest: None, changed: Instant::now(), looked: Instant::now() }
    }

    /// True once nothing under `dir` but logs has changed for `stall`.
    fn stalled(&mut self, dir: &Path, stall: Duration) -> bool {
        if self.looked.elapsed() < PROGRESS_EVERY {
            return false;
        }
        self.looked = Instant::now();
        let newest = newest_change(dir);
        if newest > self.newest {
            self.newest = newest;
            self.changed = Instant::now();
        }
        self.changed.elapsed() > stall
    }
}

/// The newest modification time of the files under `dir`, leaving out
/// `logs/` and `local.log`.
fn newest_change(dir: &Path) -> Option<std::time::SystemTime> {
    let mut newest = None;
    let mut folders = vec![dir.to_path_buf()];
    while let Some(folder) = folders.pop() {
        for entry in std::fs::read_dir(&folder).into_iter().flatten().flatten() {
            let name = entry.file_name();
            if folder == dir && (name == "logs" || name == "local.log") {
                continue;
            }
            match entry.metadata() {
                Ok(meta) if meta.is_dir() => folders.push(entry.path()),
                Ok(meta) => newest = newest.max(meta.modified().ok()),
                Err(_) => {}
            }
        }
    }
    newest
}

/// "about 1 h 05 m left", from the finished runs' times.
fn estimate<'a>(
    durations: &Durations,
    running: &[InFlight<'_>],
    waiting: impl Iterator<Item = &'a Run>,
    parallel: u32,
) -> String {
    let waiting: Vec<&Run> = waiting.collect();
    let left = durations.left(running.iter().map(|f| (f.run, f.started.elapsed().as_secs_f64())), &waiting);
    left.map_or_else(
        || "time left: known after the first run".into(),
        |s| format!("about {} left", clock(s / f64::from(parallel))),
    )
}

/// Starts one run's local mode, its stdout and stderr in `runs/<id>/local.log`.
fn start(binary: &Path, plan: &Plan, out: &Path, runs_dir: &Path, run: &Run) -> Result<ChildProcess> {
    let dir = runs_dir.join(&run.id);
    let log = dir.join("local.log");
    let log_file = std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
    let mut command = Command::new(binary);
    command
        .arg("local")
        .arg("--config")
        .arg(experiment_path(runs_dir, run))
        .args(["--seed", &run.seed.to_string(), "--actors", &run.actors.to_string()])
        .arg("--out")
        .arg(&dir)
        .args(["--sims", &plan.sims.to_string(), "--history-frames", &plan.history_frames.to_string()])
        .arg("--data-dir")
        .arg(out.join("data"))
        .arg("--evaluate-training")
        .stdin(Stdio::null())
        .stdout(log_file.try_clone()?)
        .stderr(log_file);
    if run.lockstep {
        command.arg("--lockstep");
    }
    if let Some(data) = &plan.data {
        for train in &data.train {
            command.arg("--train-data").arg(train);
        }
        command.arg("--test-data").arg(&data.test).arg("--validation-data").arg(&data.validation);
    }
    ChildProcess::spawn(run.id.clone(), &mut command, Some(&log))
}

/// Wall time of finished runs, for the estimate of what is left: a run is
/// expected to take as long as the finished runs of its first row did, or
/// the mean of all finished runs where none of its row has finished.
struct Durations {
    by_row: BTreeMap<String, Vec<f64>>,
}

impl Durations {
    fn read(plan: &Plan, runs_dir: &Path) -> Self {
        let mut durations = Self { by_row: BTreeMap::new() };
        for run in &plan.runs {
            let marker = std::fs::read(runs_dir.join(&run.id).join("finished.json")).ok();
            if let Some(finished) = marker.and_then(|bytes| serde_json::from_slice::<Finished>(&bytes).ok()) {
                durations.add(run, finished.wall_s);
            }
        }
        durations
    }

    fn add(&mut self, run: &Run, wall_s: f64) {
        self.by_row.entry(row_key(run)).or_default().push(wall_s);
    }

    /// Seconds of work left (not divided among parallel runs); None before any run finished.
    fn left<'a>(&self, running: impl Iterator<Item = (&'a Run, f64)>, waiting: &[&Run]) -> Option<f64> {
        let all: Vec<f64> = self.by_row.values().flatten().copied().collect();
        if all.is_empty() {
            return None;
        }
        let overall = all.iter().sum::<f64>() / all.len() as f64;
        let expected =
            |run: &Run| self.by_row.get(&row_key(run)).map_or(overall, |d| d.iter().sum::<f64>() / d.len() as f64);
        let in_flight: f64 = running.map(|(run, elapsed)| (expected(run) - elapsed).max(0.0)).sum();
        Some(in_flight + waiting.iter().map(|run| expected(run)).sum::<f64>())
    }
}

fn row_key(run: &Run) -> String {
    let (group, label) = &run.rows[0];
    format!("{group:?}/{label}")
}

/// `1 h 05 m`, `4 m 10 s`, `12 s`.
fn clock(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match s {
        0..60 => format!("{s} s"),
        60..3600 => format!("{} m {:02} s", s / 60, s % 60),
        _ => format!("{} h {:02} m", s / 3600, s % 3600 / 60),
    }
}

/// A run's entry from what its directory holds.
fn record(runs_dir: &Path, run: &Run, failure: Option<&String>) -> RunRecord {
    let dir = runs_dir.join(&run.id);
    let mut record = RunRecord {
        id: run.id.clone(),
        rows: run.rows.clone(),
        seed: run.seed,
        gamma: run.gamma,
        status: "not run".into(),
        wall_s: None,
        error: failure.cloned(),
        result: None,
        curves: BTreeMap::new(),
    };
    if failure.is_some() {
        record.status = "failed".into();
        return record;
    }
    let marker = std::fs::read(dir.join("finished.json")).ok();
    let Some(finished) = marker.and_then(|bytes| serde_json::from_slice::<Finished>(&bytes).ok()) else {
        return record;
    };
    let read = || -> Result<(serde_json::Value, Curves)> {
        let path = dir.join("result.json");
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let result: serde_json::Value =
            serde_json::from_slice(&bytes).with_context(|| format!("{}: not JSON", path.display()))?;
        let name = result["experiment"].as_str().context("result.json names no experiment")?;
        let events = dir.join("experiments").join(name).join("tensorboard");
        let mut scalars = cusgail_proto::tensorboard::records::read_scalars(&events).map_err(anyhow::Error::msg)?;
        let curves = CURVES.iter().filter_map(|tag| scalars.remove_entry(*tag)).collect();
        Ok((result, curves))
    };
    match read() {
        Ok((result, curves)) => {
            record.status = "finished".into();
            record.wall_s = Some(finished.wall_s);
            record.result = Some(result);
            record.curves = curves;
        }
        Err(error) => {
            record.status = "failed".into();
            record.error = Some(format!("{error:#}"));
        }
    }
    record
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn progress_is_what_a_run_writes_but_its_logs() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("logs")).unwrap();
        std::fs::write(dir.path().join("logs/learner.log"), "waiting for samples").unwrap();
        std::fs::write(dir.path().join("local.log"), "started").unwrap();
        assert_eq!(newest_change(dir.path()), None, "logs are not progress");
        let events = dir.path().join("experiments/x/tensorboard");
        std::fs::create_dir_all(&events).unwrap();
        std::fs::write(events.join("events.out.tfevents.1"), b"x").unwrap();
        assert!(newest_change(dir.path()).is_some());
        let mut progress = Progress::new();
        progress.looked -= PROGRESS_EVERY;
        assert!(!progress.stalled(dir.path(), Duration::from_secs(60)), "it just wrote");
        progress.looked -= PROGRESS_EVERY;
        progress.changed -= Duration::from_secs(61);
        assert!(progress.stalled(dir.path(), Duration::from_secs(60)), "nothing new for over a minute");
    }
}
