//! Process-level tests of the `cusgail-learner` binary: it starts without
//! manual library paths (rpath to its libtorch), keeps libtorch_cuda linked
//! where the libtorch has it, and its bench runs end to end.

mod common;

use std::process::Command;

#[test]
fn starts_without_library_path_exports() {
    let output = Command::new(common::binary("cusgail-learner"))
        .arg("--version")
        .env_remove("LD_LIBRARY_PATH")
        .output()
        .expect("cusgail-learner runs");
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert!(String::from_utf8_lossy(&output.stdout).starts_with("cusgail-learner "));
}

#[test]
fn keeps_libtorch_cuda_linked_when_libtorch_has_it() {
    let binary = common::binary("cusgail-learner");
    let ldd = Command::new("ldd").arg(&binary).output().expect("ldd runs");
    let libraries = String::from_utf8_lossy(&ldd.stdout);
    let torch_lib = libraries
        .lines()
        .find(|l| l.contains("libtorch_cpu.so"))
        .and_then(|l| l.split("=>").nth(1))
        .and_then(|p| std::path::Path::new(p.trim().split(' ').next()?).parent().map(|d| d.to_path_buf()))
        .unwrap_or_else(|| panic!("libtorch_cpu.so not resolved by ldd:\n{libraries}"));
    if torch_lib.join("libtorch_cuda.so").exists() {
        assert!(libraries.contains("libtorch_cuda.so"), "as-needed linking dropped libtorch_cuda:\n{libraries}");
    }
}

#[test]
fn bench_reports_every_part() {
    let output = Command::new(common::binary("cusgail-learner"))
        .args(["bench", "--json", "--no-python", "--batch", "512", "--minibatch", "128", "--repeats", "1"])
        .args(["--inference-batch", "64", "--rollout-steps", "40"])
        .output()
        .expect("cusgail-learner runs");
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).expect("JSON report");
    for key in [
        "rust_ppo_samples_per_s",
        "rust_discriminator_samples_per_s",
        "pure_rust_inference_samples_per_s",
        "libtorch_inference_samples_per_s",
    ] {
        assert!(report[key].as_f64().is_some_and(|v| v > 0.0), "{key} in {report}");
    }
    // Rollouts with collision avoidance off, at its default (π_exp large and
    // small), and acting always.
    let rollouts = report["rollouts"].as_array().expect("the rollout part");
    assert_eq!(rollouts.len(), 4, "{report}");
    assert!(rollouts.iter().all(|r| r["agent_steps_per_s"].as_f64().is_some_and(|v| v > 0.0)), "{report}");
    assert_eq!(rollouts[0]["trigger_rate"], 0.0);
    assert_eq!(rollouts[3]["trigger_rate"], 1.0, "the lowest threshold hands every step to the library");
}
