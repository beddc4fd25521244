//! Lock-step mode with the real binaries: `cusgail local --lockstep` twice
//! with one seed gives the same published weights and the same evaluations,
//! byte for byte, although the two actors' timing differs from run to run;
//! a third run with another seed gives other weights (so the comparison can
//! fail).

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// A small PS-GAIL: two BC warm-start iterations, then adversarial ones
/// over a two-stage curriculum, validated every other iteration.
fn experiment_toml() -> String {
    let keys = "name = \"lockstep\"\nalgorithm = \"ps-gail\"\niterations = 6\nbc_warm_start_iterations = 2\n";
    let evaluation = "[evaluation]\nagent_counts = [1]\nepisodes = 1\nevery_iterations = 2\n";
    format!("{keys}checkpoint_every_iterations = 3\n{}{evaluation}", common::SMALL_PS_GAIL_TABLES)
}

/// Runs local mode in lock-step to its end in `out` (on its own copies of
/// the data sets); returns the experiment's directory.
fn run(data: &[PathBuf; 3], out: &Path, seed: u64) -> PathBuf {
    let inputs = out.join("inputs");
    std::fs::create_dir_all(&inputs).unwrap();
    let copies = data.clone().map(|file| {
        let copy = inputs.join(file.file_name().unwrap());
        std::fs::copy(&file, &copy).unwrap();
        copy
    });
    let config = inputs.join("lockstep.toml");
    std::fs::write(&config, experiment_toml()).unwrap();
    let output = Command::new(common::binary("cusgail"))
        .arg("local")
        .arg("--lockstep")
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(out.join("run"))
        .arg("--train-data")
        .arg(&copies[0])
        .arg("--test-data")
        .arg(&copies[1])
        .arg("--validation-data")
        .arg(&copies[2])
        .args(["--actors", "2", "--sims", "2", "--history-frames", "2", "--seed", &seed.to_string()])
        .output()
        .unwrap();
    let log = |name: &str| std::fs::read_to_string(out.join("run/logs").join(name)).unwrap_or_default();
    assert!(
        output.status.success(),
        "local --lockstep failed: {}\nlearner: {}\nactor-0: {}",
        String::from_utf8_lossy(&output.stderr),
        log("learner.log"),
        log("actor-0.log")
    );
    out.join("run/experiments/lockstep")
}

/// The files of a run that its seed must decide: the published weights and
/// every evaluation (JSON), by name.
fn decided_by_the_seed(experiment: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut files = BTreeMap::new();
    for entry in std::fs::read_dir(experiment).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let weights = name.starts_with("weights-") && name.ends_with(".pb");
        let evaluation = name.starts_with("evaluation-") && name.ends_with(".json");
        if weights || evaluation {
            files.insert(name, std::fs::read(&path).unwrap());
        }
    }
    files
}

#[test]
fn one_seed_gives_the_same_weights_and_evaluations_on_every_run() {
    let dir = tempfile::tempdir().unwrap();
    let data = common::one_minute_data_sets(dir.path());
    let first = decided_by_the_seed(&run(&data, &dir.path().join("a"), 1));
    let second = decided_by_the_seed(&run(&data, &dir.path().join("b"), 1));
    assert!(first.contains_key("weights-latest.pb"), "the run published weights: {:?}", first.keys());
    assert!(first.keys().any(|name| name.starts_with("evaluation-")), "the run evaluated: {:?}", first.keys());
    assert_eq!(first.keys().collect::<Vec<_>>(), second.keys().collect::<Vec<_>>());
    for (name, bytes) in &first {
        assert!(bytes == &second[name], "{name} differs between two runs of one seed");
    }
    let other_seed = decided_by_the_seed(&run(&data, &dir.path().join("c"), 2));
    assert_ne!(first["weights-latest.pb"], other_seed["weights-latest.pb"], "another seed trains other weights");
}
