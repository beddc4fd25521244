//! `scripts/gpu-check.sh --device cpu`: every step of the GPU check (the
//! learner's bench, the data-parallel check, a short local-mode run and the
//! JSON summary) on the CPU, so that the script runs the day a GPU machine
//! runs it. With `--prebuilt`: the binaries of `target/release` as the
//! build before the tests made them (scripts/test.sh builds every package's
//! first; a cargo build from inside `cargo test` would build the workspace
//! again under the test's environment).

use std::process::Command;

#[test]
fn the_gpu_check_runs_every_step_on_the_cpu_and_sums_them_up_in_one_json() {
    let dir = tempfile::tempdir().unwrap();
    let output = Command::new("scripts/gpu-check.sh")
        .args(["--prebuilt", "--device", "cpu", "--local-seconds", "20", "--out"])
        .arg(dir.path())
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("scripts/gpu-check.sh runs");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let logs = ["bench.log", "parallel.log", "local.log"]
        .map(|log| format!("--- {log}:\n{}", std::fs::read_to_string(dir.path().join(log)).unwrap_or_default()));
    let context = format!("{stdout}\n{}\n{}", String::from_utf8_lossy(&output.stderr), logs.join("\n"));
    assert!(output.status.success(), "{context}");
    let summary: serde_json::Value = serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{e}: {context}"));
    assert_eq!(summary["ok"], true, "{context}");
    assert_eq!(summary["device"], "cpu");
    assert!(summary["bench"]["rust_combined_samples_per_s"].as_f64().unwrap() > 0.0, "{context}");
    assert_eq!(summary["parallel_check"]["agrees"], true, "{context}");
    assert_eq!(summary["parallel_check"]["devices"].as_array().unwrap().len(), 2, "one device is used twice");
    assert!(summary["local"]["iteration"].as_u64().unwrap() > 0, "{context}");
    assert!(summary["local"]["env_steps_per_training_second"].as_f64().unwrap() > 0.0, "{context}");
    assert!(summary["local"]["test"]["rows"].as_array().is_some_and(|rows| !rows.is_empty()), "{context}");
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap()).unwrap();
    assert_eq!(written, summary);

    let refused = Command::new("scripts/gpu-check.sh")
        .args(["--local-seconds", "soon"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert_eq!(refused.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--local-seconds takes a whole number"));
}
