//! Process-level tests of the `cusgail-learner` binary: it starts without
//! manual library paths (rpath to its libtorch), keeps libtorch_cuda linked
//! where the libtorch has it, its bench runs end to end, and `serve
//! --devices` replaces the devices of the experiments it trains.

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
    for figure in ["episode_moment_us", "cold_20s_moment_us"] {
        assert!(report["dc_moments"][figure].as_f64().is_some_and(|us| us > 0.0), "the DC moment part: {report}");
    }
    // The roofline's iteration in the learner's schedule (on a CPU with the
    // bench's two threads, the discriminator beside two PPO epochs), and
    // sequentially, in turn.
    let roofline = &report["roofline"];
    assert_eq!(roofline["schedule"], serde_json::json!({"overlapped": {"ppo_epochs": 2}}), "{report}");
    for figure in ["iteration_s", "sequential_iteration_s"] {
        assert!(roofline[figure].as_f64().is_some_and(|s| s > 0.0), "{figure}: {report}");
    }
    let copies = &report["column_copies"];
    assert!(copies["seconds"].as_f64().is_some_and(|s| s > 0.0), "the column-copies part: {report}");
    assert!(copies["share_of_iteration"].as_f64().is_some_and(|f| f > 0.0 && f < 1.0), "{report}");
}

#[test]
fn serve_devices_replaces_every_experiments_own_devices() {
    let dir = tempfile::tempdir().unwrap();
    let experiment = dir.path().join("on-a-gpu.toml");
    std::fs::write(&experiment, "name = \"gpu\"\ndevices = \"cuda:99\"\n").unwrap();
    let (experiment, out) = (experiment.to_str().unwrap(), dir.path().join("out"));
    let replay = common::start(common::binary("cusgail-replay"), &[], "devices-token");
    let replay_url = format!("http://{}", replay.address);
    let serve = |devices: &[&str]| {
        Command::new(common::binary("cusgail-learner"))
            .args(["serve", "--listen", "127.0.0.1:0", "--replay", &replay_url, "--experiment", experiment])
            .args(devices)
            .arg("--out")
            .arg(&out)
            .env("CUSGAIL_TOKEN", "devices-token")
            .output()
            .unwrap()
    };
    // The file's cuda:99 is what a learner without --devices trains on, and
    // this machine has no such GPU.
    let own = serve(&[]);
    assert!(!own.status.success() && String::from_utf8_lossy(&own.stderr).contains("cuda:99"));
    let refused = serve(&["--devices", "tpu:0"]);
    assert!(!refused.status.success() && String::from_utf8_lossy(&refused.stderr).contains("--devices \"tpu:0\""));
    // With --devices cpu the same file starts (and trains on the CPU).
    let learner = common::serve_learner_with(
        &replay_url,
        &out,
        std::path::Path::new(experiment),
        &["--devices", "cpu"],
        "devices-token",
    );
    drop(learner);
}
