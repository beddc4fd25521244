//! `cusgail study` with the real binaries: a small grid (BC and GAIL over
//! two seeds, GAIL shared by two tables, two balance-penalty values) runs
//! to its report; started again it runs nothing; a run cut short by a stop
//! signal is made again from the start on the next start, and only it.

mod common;

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Tiny BC and GAIL experiments: small networks and batches.
fn write_experiments(dir: &Path) {
    let tables = common::SMALL_PS_GAIL_TABLES;
    std::fs::write(dir.join("bc.toml"), format!("name = \"bc\"\nalgorithm = \"bc\"\n{tables}")).unwrap();
    let gail = format!("name = \"gail\"\nalgorithm = \"gail\"\nbc_warm_start_iterations = 1\n{tables}");
    std::fs::write(dir.join("gail.toml"), gail).unwrap();
}

fn plan(extra: &str) -> String {
    format!(
        "name = \"small\"\nseeds = [1, 2]\nactors = 1\nsims = 2\nhistory_frames = 2\n\
         agent_counts = [1, 2]\nepisodes = 1\ntable_agents = 2\n\
         [data]\ntrain = [\"merge.mcap\"]\ntest = \"offramp.mcap\"\nvalidation = \"arterial.mcap\"\n\
         [set]\niterations = 4\ncheckpoint_every_iterations = 2\n\"evaluation.every_iterations\" = 2\n\
         [[method]]\nlabel = \"BC\"\nexperiment = \"bc.toml\"\n\
         [[method]]\nlabel = \"GAIL\"\nexperiment = \"gail.toml\"\n\
         {extra}\
         [[ablation]]\nlabel = \"GAIL\"\nexperiment = \"gail.toml\"\n\
         [balance_penalty]\nexperiment = \"gail.toml\"\nvalues = [0.0, 1.5]\nseeds = [1]\ncollapse_iterations = 2\n"
    )
}

fn study(plan: &Path, out: &Path) -> Command {
    let mut command = Command::new(common::binary("cusgail"));
    command.arg("study").arg(plan).arg("--out").arg(out).stdin(Stdio::null());
    command
}

fn read_results(out: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap()
}

#[test]
fn a_study_runs_its_grid_to_a_report_and_a_restart_makes_only_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    common::one_minute_data_sets(dir.path());
    write_experiments(dir.path());
    let plan_path = dir.path().join("plan.toml");
    std::fs::write(&plan_path, plan("")).unwrap();
    let out = dir.path().join("out");

    let output = study(&plan_path, &out).output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    assert!(stderr.contains("6 runs, 0 finished before, 6 to run"), "{stderr}");
    let results = read_results(&out);
    let runs = results["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 6, "BC and GAIL × 2 seeds (GAIL in two tables, made once), 2 γ × 1 seed");
    for run in runs {
        assert_eq!(run["status"], "finished", "{run}");
        for road in ["test", "training"] {
            let rows = run["result"][road]["rows"].as_array().unwrap_or_else(|| panic!("{road} of {run}"));
            assert_eq!(rows.iter().map(|r| r["agents"].as_u64().unwrap()).collect::<Vec<_>>(), [1, 2]);
            assert!(rows[1]["rmse_episode_normalised"].as_f64().is_some(), "{}", rows[1]);
            assert!(
                rows[1]["realism"].as_f64().is_some() && rows[1]["realism_ceiling"].as_f64().is_some(),
                "{}",
                rows[1]
            );
        }
    }
    let shared = runs.iter().find(|r| r["id"].as_str().unwrap().starts_with("gail-seed1-")).unwrap();
    assert_eq!(shared["rows"].as_array().unwrap().len(), 2, "{shared}");
    let gamma = runs.iter().find(|r| r["gamma"] == 0.0).unwrap();
    let accuracy = gamma["curves"]["discriminator/accuracy"].as_array().unwrap();
    assert!(!accuracy.is_empty(), "the γ runs' discriminator curves are read back: {gamma}");

    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for expected in [
        "## Methods (seed 000, Tables 3 and 4)",
        "| BC | 2 |",
        "| oracle |",
        "## Ablation (seed 000, Tables 5 and 6)",
        "## Balance penalty (seed 001, §3)",
        "| 0 | 1 |",
        "figures/agent-counts.png",
        "## The papers' claims on these numbers",
        "GAIL below BC, nRMSE:",
    ] {
        assert!(report.contains(expected), "{expected:?} not in the report:\n{report}");
    }
    assert!(report.contains(" ± "), "two seeds give an interval:\n{report}");
    for figure in ["agent-counts.png", "balance-penalty.png"] {
        let bytes = std::fs::read(out.join("figures").join(figure)).unwrap();
        assert_eq!(&bytes[..4], b"\x89PNG", "{figure}");
    }

    // Started again, it runs nothing and writes the same results.
    let output = study(&plan_path, &out).output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success() && stderr.contains("6 finished before, 0 to run"), "{stderr}");
    assert_eq!(read_results(&out)["runs"], results["runs"]);

    // A plan grown by one row: stopped while that row's first run trains,
    // it makes that run again from the start next time, and nothing else.
    let grown = plan("[[method]]\nlabel = \"GAIL again\"\nexperiment = \"gail.toml\"\nset = { \"ppo.epochs\" = 2 }\n");
    std::fs::write(&plan_path, grown).unwrap();
    let mut child = study(&plan_path, &out).stderr(Stdio::piped()).spawn().unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let started =
        lines.by_ref().map(|l| l.unwrap()).find(|l| l.starts_with("gail-again-seed1-") && l.contains("started"));
    assert!(started.is_some(), "the new row's first run started");
    std::thread::sleep(Duration::from_secs(2));
    let stopped = common::terminate(&mut child, Duration::from_secs(30));
    assert!(!stopped.success(), "a stopped study exits with an error");
    let cut = std::fs::read_dir(out.join("runs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_string_lossy().starts_with("gail-again-seed1-"))
        .expect("the cut run's directory");
    assert!(!cut.join("finished.json").exists());

    let begun = Instant::now();
    let output = study(&plan_path, &out).output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    assert!(stderr.contains("8 runs, 6 finished before, 2 to run"), "{stderr}");
    assert!(stderr.contains("cut short or failed before; starting it over"), "{stderr}");
    let finished = read_results(&out)["runs"].as_array().unwrap().iter().filter(|r| r["status"] == "finished").count();
    assert_eq!(finished, 8, "after {:?}", begun.elapsed());
}

#[test]
fn a_plan_with_a_bad_key_is_refused_before_anything_runs() {
    let dir = tempfile::tempdir().unwrap();
    write_experiments(dir.path());
    let plan_path = dir.path().join("plan.toml");
    std::fs::write(&plan_path, "name = \"x\"\nseeds = [1]\nagent_counts = [1]\ntable_agents = 1\n[[method]]\nlabel = \"BC\"\nexperiment = \"bc.toml\"\nset = { \"ppo.epoch\" = 3 }\n").unwrap();
    let out = dir.path().join("out");
    let output = study(&plan_path, &out).output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "{stderr}");
    assert!(stderr.contains("bc-seed1-") && stderr.contains("epoch"), "the run and the key are named: {stderr}");
    assert!(!out.join("data").exists(), "no data was generated");
}
