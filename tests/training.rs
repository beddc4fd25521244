//! End-to-end training with the real binaries on 127.0.0.1: `cusgail-replay`
//! with an expert data set, `cusgail-learner serve` training a small
//! PS-GAIL experiment, two `cusgail-actor run`s. Checks that the learner's
//! iterations advance on rollouts of several weight versions, that training
//! goes on after `kill -9` of an actor and of replay (mid-call), that pause,
//! resume, checkpoint and stop work over gRPC control, and that a call
//! without the token is refused.

mod common;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use cusgail_proto::auth::Bearer;
use cusgail_proto::cusgail::v1::{
    EvaluateRequest, ExperimentRef, ExperimentState, ExperimentStatus, InfoRequest, ListExperimentsRequest,
    control_client::ControlClient, replay_client::ReplayClient,
};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

const TOKEN: &str = "training-test-token";

type Control = ControlClient<InterceptedService<Channel, Bearer>>;

fn generate(dir: &Path, name: &str, scenario: &str, minutes: &str) -> std::path::PathBuf {
    let out = dir.join(name);
    let status = Command::new(common::binary("cusgail"))
        .args(["data", "generate", "--scenario", scenario, "--minutes", minutes, "--seed", "3", "--warmup-s", "60"])
        .arg("--no-scene")
        .arg("--out")
        .arg(&out)
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success(), "generating {name}");
    out
}

/// Replay as local mode runs it: actors at most a batch ahead of the learner
/// (samples per insert 1), so stale rollouts must make room when dropped.
const REPLAY_CONFIG: &str = "[expert]\nhistory_frames = 2\n\
    [rollout]\nmax_policy_lag = 2\nsamples_per_insert = 1.0\nmin_size = 256\nerror_buffer = 256.0\n";

/// A small, quick PS-GAIL, trained until stopped.
fn experiment_toml() -> String {
    let keys = "name = \"e2e\"\nalgorithm = \"ps-gail\"\niterations = 0\nbc_warm_start_iterations = 3\n";
    format!("{keys}checkpoint_every_iterations = 2\n{}", common::SMALL_PS_GAIL_TABLES)
}

fn actor(learner: &str, replay: &str, data: &Path, id: u32) -> Child {
    common::grpc_actor(learner, replay, data, id, TOKEN)
}

async fn control(address: &str, token: &str) -> Control {
    let channel =
        tonic::transport::Endpoint::from_shared(format!("http://{address}")).unwrap().connect().await.unwrap();
    ControlClient::with_interceptor(channel, Bearer::new(token).unwrap())
}

async fn status(control: &mut Control) -> ExperimentStatus {
    control.get_status(ExperimentRef { id: "e2e".into() }).await.unwrap().into_inner()
}

/// Waits until `done` holds for the experiment's status, or panics after `limit`.
async fn wait_for(
    control: &mut Control,
    what: &str,
    limit: Duration,
    done: impl Fn(&ExperimentStatus) -> bool,
) -> ExperimentStatus {
    let start = Instant::now();
    loop {
        let s = status(control).await;
        if done(&s) {
            return s;
        }
        assert!(s.state != ExperimentState::Failed as i32, "the experiment failed: {}", s.error);
        assert!(start.elapsed() < limit, "timed out waiting for {what}; last status {s:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ps_gail_trains_end_to_end_and_obeys_control() {
    let dir = tempfile::tempdir().unwrap();
    let train = generate(dir.path(), "train.mcap", "merge", "1");
    let replay = common::start(
        common::binary("cusgail-replay"),
        &[
            "--expert",
            train.to_str().unwrap(),
            "--config",
            write(dir.path(), "replay.toml", REPLAY_CONFIG).to_str().unwrap(),
        ],
        TOKEN,
    );
    // Validated (and evaluated) on the training data itself: this checks the
    // mechanics of keeping the best policy, not generalisation.
    let data = format!("{:?}", train.display().to_string());
    let evaluation = format!(
        "[evaluation]\ndata = {data}\nvalidation_data = {data}\nevery_iterations = 2\nagent_counts = [1, 2]\nepisodes = 1\n"
    );
    let experiment = write(dir.path(), "e2e.toml", &format!("{}{evaluation}", experiment_toml()));
    let learner = common::serve_learner(&replay.address, &dir.path().join("out"), &experiment, TOKEN);
    let learner_url = format!("http://{}", learner.address);
    let replay_url = format!("http://{}", replay.address);
    let mut actors = [actor(&learner_url, &replay_url, &train, 1), actor(&learner_url, &replay_url, &train, 2)];

    // Without the token: refused.
    let mut intruder = control(&learner.address, "wrong").await;
    let refused = intruder.list_experiments(ListExperimentsRequest {}).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::Unauthenticated);

    let mut control = control(&learner.address, TOKEN).await;
    let started = Instant::now();
    // Several weight versions reach the actors: the iterations advance only on
    // rollouts no more than 2 versions old, and each iteration publishes one.
    let running = wait_for(&mut control, "5 iterations", Duration::from_secs(240), |s| s.iteration >= 5).await;
    assert!(running.policy_version >= 5, "{running:?}");
    assert_eq!(running.controlled_agents, 2, "the curriculum moved to its second stage: {running:?}");
    // Each actor makes at most a batch (256) with each version that trains
    // on rollouts (those after the 3 of BC), and once more when a version
    // is late (its patience, at least a second), a step's samples beyond.
    let inserted = rollouts_inserted(&replay.address).await;
    let versions = status(&mut control).await.policy_version.saturating_sub(2);
    let late = started.elapsed().as_secs() + 1;
    assert!(
        inserted <= 2 * (256 + 8) * (versions + late),
        "{inserted} rollout samples in for {versions} versions in {late} s"
    );

    // kill -9 one actor: training goes on with the other.
    actors[0].kill().unwrap();
    actors[0].wait().unwrap();
    let before = status(&mut control).await.iteration;
    wait_for(&mut control, "progress after kill -9", Duration::from_secs(120), |s| s.iteration >= before + 3).await;

    // Pause holds the iteration count; resume lets it advance again.
    // Pause answers once the pause holds.
    let paused = control.pause(ExperimentRef { id: "e2e".into() }).await.unwrap().into_inner();
    assert_eq!(paused.state, ExperimentState::Paused as i32, "{paused:?}");
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert_eq!(status(&mut control).await.iteration, paused.iteration, "no iteration while paused");
    let checkpoint = control.checkpoint_now(ExperimentRef { id: "e2e".into() }).await.unwrap().into_inner();
    assert!(Path::new(&checkpoint.path).join("tensors.ot").exists(), "{checkpoint:?}");
    let resumed = control.resume(ExperimentRef { id: "e2e".into() }).await.unwrap().into_inner();
    assert_eq!(resumed.state, ExperimentState::Running as i32, "{resumed:?}");
    wait_for(&mut control, "progress after resume", Duration::from_secs(120), |s| s.iteration > paused.iteration).await;

    // Stop: a last checkpoint, then stopped.
    // Stop answers once stopped, after the last checkpoint.
    let stopped = control.stop(ExperimentRef { id: "e2e".into() }).await.unwrap().into_inner();
    assert_eq!(stopped.state, ExperimentState::Stopped as i32, "{stopped:?}");
    let checkpoints: Vec<_> = std::fs::read_dir(&stopped.checkpoint_dir).unwrap().filter_map(|e| e.ok()).collect();
    assert!(checkpoints.len() >= 2, "checkpoints in {}", stopped.checkpoint_dir);
    // Validation kept a best policy from the adversarial phase, and evaluation can pick it.
    assert!(stopped.best_policy_version > 3 && stopped.best_validation_loss.is_finite(), "{stopped:?}");
    assert!(dir.path().join("out/e2e/weights-best.pb").exists());
    let request = EvaluateRequest { id: "e2e".into(), best: true, ..Default::default() };
    let evaluated = control.evaluate(request).await.unwrap().into_inner();
    assert!(evaluated.best_on_validation, "{evaluated:?}");
    assert_eq!(evaluated.policy_version, stopped.best_policy_version);
    // The CLI client sees the same.
    let cli = Command::new(common::binary("cusgail"))
        .args(["exp", "--learner", &learner_url, "status", "e2e"])
        .env("CUSGAIL_TOKEN", TOKEN)
        .output()
        .unwrap();
    let printed = String::from_utf8_lossy(&cli.stdout);
    assert!(cli.status.success() && printed.starts_with("e2e (PS-GAIL): stopped"), "{printed}");
    let events = std::fs::read_dir(dir.path().join("out/e2e/tensorboard")).unwrap().count();
    assert_eq!(events, 1, "one TensorBoard event file");
    for actor in &mut actors[1..] {
        let _ = actor.kill();
        let _ = actor.wait();
    }
}

/// Rollout samples replay has taken in so far.
async fn rollouts_inserted(address: &str) -> u64 {
    let channel =
        tonic::transport::Endpoint::from_shared(format!("http://{address}")).unwrap().connect().await.unwrap();
    let mut replay = ReplayClient::with_interceptor(channel, Bearer::new(TOKEN).unwrap());
    let info = replay.info(InfoRequest {}).await.unwrap().into_inner();
    info.tables.iter().find(|t| t.name == "rollout").map_or(0, |t| t.inserted)
}

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// SIGTERM to each service while an actor holds its long-lived streams
/// (the learner's weights watch, replay's insert stream): each checkpoints,
/// ends the streams and exits 0 promptly; then the actor exits 0 too.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn services_stop_on_sigterm_with_a_checkpoint_while_actors_hold_streams() {
    let dir = tempfile::tempdir().unwrap();
    let train = generate(dir.path(), "train.mcap", "merge", "1");
    let replay_checkpoints = dir.path().join("replay-checkpoints");
    let mut replay = common::start(
        common::binary("cusgail-replay"),
        &[
            "--expert",
            train.to_str().unwrap(),
            "--config",
            write(dir.path(), "replay.toml", REPLAY_CONFIG).to_str().unwrap(),
            "--checkpoint-dir",
            replay_checkpoints.to_str().unwrap(),
        ],
        TOKEN,
    );
    let experiment = write(dir.path(), "e2e.toml", &experiment_toml());
    let out = dir.path().join("out");
    let mut learner = common::serve_learner(&replay.address, &out, &experiment, TOKEN);
    let mut actor = actor(&format!("http://{}", learner.address), &format!("http://{}", replay.address), &train, 1);
    let mut control = control(&learner.address, TOKEN).await;
    let running = wait_for(&mut control, "5 iterations", Duration::from_secs(240), |s| s.iteration >= 5).await;
    drop(control);

    let status = common::terminate(&mut learner.child, Duration::from_secs(60));
    assert_eq!(status.code(), Some(0), "the learner's exit on SIGTERM");
    let newest = common::newest_learner_checkpoint(&out.join("e2e/checkpoints")).expect("a checkpoint");
    assert!(
        newest >= running.iteration,
        "the stop's checkpoint ({newest}) is at or after iteration {}",
        running.iteration
    );

    let status = common::terminate(&mut replay.child, Duration::from_secs(60));
    assert_eq!(status.code(), Some(0), "replay's exit on SIGTERM");
    let written = std::fs::read_dir(&replay_checkpoints).unwrap().filter_map(|e| e.ok()).count();
    assert!(written >= 1, "replay's final checkpoint");

    let status = common::terminate(&mut actor, Duration::from_secs(30));
    assert_eq!(status.code(), Some(0), "the actor's exit on SIGTERM");
}

/// kill -9 of replay while the learner waits inside a sample call (no actor
/// feeds it, so it always is): the learner's experiment does not fail, and
/// once replay serves again on its address and an actor streams, it trains on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_learner_rides_out_a_replay_crash_in_the_middle_of_a_sample_call() {
    let dir = tempfile::tempdir().unwrap();
    let train = generate(dir.path(), "train.mcap", "merge", "1");
    let replay_config = write(dir.path(), "replay.toml", REPLAY_CONFIG);
    let replay_args = ["--expert", train.to_str().unwrap(), "--config", replay_config.to_str().unwrap()];
    let mut replay = common::start(common::binary("cusgail-replay"), &replay_args, TOKEN);
    let replay_url = format!("http://{}", replay.address);
    let experiment = write(dir.path(), "e2e.toml", &experiment_toml());
    let out = dir.path().join("out");
    let learner = common::serve_learner(&replay.address, &out, &experiment, TOKEN);
    let learner_url = format!("http://{}", learner.address);
    let mut control = control(&learner.address, TOKEN).await;
    let mut first_actor = actor(&learner_url, &replay_url, &train, 1);
    wait_for(&mut control, "4 iterations", Duration::from_secs(240), |s| s.iteration >= 4).await;
    first_actor.kill().unwrap();
    first_actor.wait().unwrap();
    // What the actor had inserted is trained on; then the learner waits.
    tokio::time::sleep(Duration::from_secs(4)).await;
    let stalled = status(&mut control).await.iteration;

    replay.child.kill().unwrap();
    replay.child.wait().unwrap();
    tokio::time::sleep(Duration::from_secs(3)).await;
    let during = status(&mut control).await;
    assert_ne!(during.state, ExperimentState::Failed as i32, "failed on replay's crash: {}", during.error);

    let address = replay.address.clone();
    drop(replay);
    let _replay = common::start_at(common::binary("cusgail-replay"), &replay_args, TOKEN, &address);
    let mut second_actor = actor(&learner_url, &replay_url, &train, 2);
    wait_for(&mut control, "training after replay's restart", Duration::from_secs(240), |s| s.iteration >= stalled + 2)
        .await;
    second_actor.kill().unwrap();
    second_actor.wait().unwrap();
}

/// A learner whose every file write fails (a file-size limit of 1 KiB, as a
/// full disk): its periodic checkpoints, weights file and TensorBoard events
/// fail, it counts and names them in its status and trains on, and leaves
/// no temporary; only the checkpoint of its stop, which cannot be written
/// either, fails the experiment, with the reason.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learner_on_a_full_disk_trains_on_and_reports_what_it_could_not_write() {
    let dir = tempfile::tempdir().unwrap();
    let train = generate(dir.path(), "train.mcap", "merge", "1");
    let replay_config = write(dir.path(), "replay.toml", REPLAY_CONFIG);
    let replay_args = ["--expert", train.to_str().unwrap(), "--config", replay_config.to_str().unwrap()];
    let replay = common::start(common::binary("cusgail-replay"), &replay_args, TOKEN);
    let experiment = write(dir.path(), "e2e.toml", &experiment_toml());
    let out = dir.path().join("out");
    std::fs::create_dir(&out).unwrap();
    // Its log is a file past the limit too: the errors it logs are lost.
    let log = dir.path().join("learner.log");
    std::fs::write(&log, vec![b'.'; 2048]).unwrap();
    let replay_url = format!("http://{}", replay.address);
    let mut args = common::file_size_limited(&common::binary("cusgail-learner"), 1, &log);
    let serve = ["serve", "--replay", &replay_url, "--out", out.to_str().unwrap(), "--experiment"];
    args.extend(serve.into_iter().chain([experiment.to_str().unwrap()]).map(String::from));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let learner = common::start("bash".into(), &args, TOKEN);
    let mut control = control(&learner.address, TOKEN).await;
    let mut actor = actor(&format!("http://{}", learner.address), &replay_url, &train, 1);
    let running = wait_for(&mut control, "6 iterations", Duration::from_secs(240), |s| s.iteration >= 6).await;
    assert!(running.write_failures >= 3, "checkpoints at 2, 4 and 6, the weights and events: {running:?}");
    assert!(running.last_write_error.contains("too large"), "the reason is given: {running:?}");
    let checkpoints = out.join("e2e/checkpoints");
    let left: Vec<_> =
        std::fs::read_dir(&checkpoints).map(|d| d.flatten().map(|e| e.path()).collect()).unwrap_or_default();
    assert_eq!(left, Vec::<std::path::PathBuf>::new(), "no checkpoint and no temporary");

    // Stop answers once the experiment has ended.
    let status = control.stop(ExperimentRef { id: "e2e".into() }).await.unwrap().into_inner();
    assert_eq!(status.state, ExperimentState::Failed as i32, "the stop's checkpoint cannot be written: {status:?}");
    assert!(status.error.contains("too large"), "{status:?}");
    actor.kill().unwrap();
    actor.wait().unwrap();
}
