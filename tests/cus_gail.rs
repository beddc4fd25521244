//! Cus-GAIL end to end with the real binaries on 127.0.0.1: two training
//! roads (`merge`, `interchange`) labelled by the driver classifier fitted
//! on the first, `cusgail-replay` with both as its expert table,
//! `cusgail-learner serve` training a small Cus-GAIL (DC and CIL on), one
//! `cusgail-actor run` on both roads. Checks that the iterations advance,
//! that the DC discriminator's three expert classes all get samples, that
//! the agents' distances from their styles' centres (which weigh the
//! reward) vary, and that CIL branches only one of the roads gives train.

mod common;

use std::collections::BTreeMap;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use cusgail_proto::auth::Bearer;
use cusgail_proto::cusgail::v1::{ExperimentRef, control_client::ControlClient};

const TOKEN: &str = "cus-gail-test-token";

fn cusgail(args: &[&str]) {
    let output = Command::new(common::binary("cusgail")).args(args).stdout(Stdio::null()).output().unwrap();
    assert!(output.status.success(), "cusgail {args:?}: {}", String::from_utf8_lossy(&output.stderr));
}

const EXPERIMENT: &str = "name = \"cus\"\nalgorithm = \"cus-gail\"\niterations = 0\nbc_warm_start_iterations = 2\n\
    [cus_gail]\ndriver_classes = true\ncil = true\n";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cus_gail_trains_end_to_end_with_driver_classes_and_cil_branches() {
    let dir = tempfile::tempdir().unwrap();
    let data = |scenario: &str| dir.path().join(format!("{scenario}.mcap")).to_str().unwrap().to_string();
    let (merge, interchange) = (data("merge"), data("interchange"));
    for (scenario, out) in [("merge", &merge), ("interchange", &interchange)] {
        cusgail(&[
            "data",
            "generate",
            "--scenario",
            scenario,
            "--minutes",
            "1.5",
            "--seed",
            "3",
            "--no-scene",
            "--out",
            out,
        ]);
    }
    cusgail(&["data", "classify", &merge]);
    cusgail(&["data", "classify", &interchange, "--model-from", &merge]);

    let replay_config = dir.path().join("replay.toml");
    let replay_toml = format!(
        "[expert]\nfiles = [{merge:?}, {interchange:?}]\nhistory_frames = 2\n\
         [rollout]\nmax_policy_lag = 2\nsamples_per_insert = 1.0\nmin_size = 256\nerror_buffer = 256.0\n"
    );
    std::fs::write(&replay_config, replay_toml).unwrap();
    let replay = common::start(common::binary("cusgail-replay"), &["--config", replay_config.to_str().unwrap()], TOKEN);
    let experiment = dir.path().join("cus.toml");
    std::fs::write(&experiment, format!("{EXPERIMENT}{}", common::SMALL_PS_GAIL_TABLES)).unwrap();
    let out = dir.path().join("out");
    let replay_url = format!("http://{}", replay.address);
    let learner = common::start(
        common::binary("cusgail-learner"),
        &[
            "serve",
            "--replay",
            &replay_url,
            "--out",
            out.to_str().unwrap(),
            "--experiment",
            experiment.to_str().unwrap(),
        ],
        TOKEN,
    );
    let learner_url = format!("http://{}", learner.address);
    let mut actor = Command::new(common::binary("cusgail-actor"))
        .args(["run", "--learner", &learner_url, "--replay", &replay_url, "--transport", "grpc"])
        .args(["--data", &merge, "--data", &interchange])
        .args(["--actor-id", "1", "--sims", "2", "--history-frames", "2", "--chunk-steps", "20"])
        .env("CUSGAIL_TOKEN", TOKEN)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .unwrap();

    let channel = tonic::transport::Endpoint::from_shared(learner_url).unwrap().connect().await.unwrap();
    let mut control = ControlClient::with_interceptor(channel, Bearer::new(TOKEN).unwrap());
    let mut metrics = control.stream_metrics(ExperimentRef { id: "cus".into() }).await.unwrap().into_inner();
    // The newest value of every scalar, once 6 adversarial iterations passed.
    let mut latest: BTreeMap<String, f64> = BTreeMap::new();
    let (start, mut adversarial) = (Instant::now(), 0);
    while adversarial < 6 {
        assert!(start.elapsed() < Duration::from_secs(300), "6 adversarial iterations in 5 minutes; got {latest:?}");
        let update = tokio::time::timeout(Duration::from_secs(120), metrics.message())
            .await
            .expect("a metrics update within 2 minutes")
            .unwrap()
            .expect("the metrics stream stays open");
        if update.scalars.iter().any(|s| s.tag == "dc/style_distance_mean") {
            adversarial += 1;
        }
        latest.extend(update.scalars.into_iter().map(|s| (s.tag, s.value)));
    }
    for style in ["conservative", "normal", "aggressive"] {
        let share = latest[&format!("dc/expert_share_{style}")];
        assert!(share > 0.0, "the DC discriminator sees {style} experts: {latest:?}");
    }
    assert!(latest["dc/style_distance_std"] > 0.0, "distances from the style centres vary: {latest:?}");
    // Merge zones come from `merge` only, diverge zones and signals from
    // `interchange` only: both roads train their branches.
    for branch in ["merge_zone", "diverge_zone", "signal_approach", "main_road"] {
        assert!(latest[&format!("cil/samples_{branch}")] > 0.0, "branch {branch} trained: {latest:?}");
    }
    let status = control.get_status(ExperimentRef { id: "cus".into() }).await.unwrap().into_inner();
    assert!(status.iteration >= 8, "{status:?}");
    let _ = actor.kill();
    let _ = actor.wait();
}
