//! Cus-GAIL and InfoGAIL end to end with the real binaries on 127.0.0.1:
//! two training roads (`merge`, `interchange`) labelled by the driver
//! classifier fitted on the first, `cusgail-replay` with both as its expert
//! table, `cusgail-learner serve` training a small experiment, one
//! `cusgail-actor run` on both roads.
//!
//! Cus-GAIL: the iterations advance, the DC discriminator's three expert
//! classes all get samples, the agents' distances from their styles'
//! centres (which weigh the reward) vary, and CIL branches that only one of
//! the roads gives train. InfoGAIL: every latent code reaches the learner,
//! the posterior trains, and evaluation reports the agents per code.
//! Collision avoidance: the actor's mechanism (given by flags, or by the
//! experiment's `[collision_avoidance]`, whose π_exp the learner trains
//! first) acts on some of the agents' steps, the learner sees those samples
//! flagged, and the learner's evaluation drives with it. Stability: the
//! discriminator skips its steps while it is ahead, σ keeps its floor. DSD: `cusgail data
//! synthesize`'s samples reach the learner in the share `[dsd] weight` asks.

mod common;

use std::collections::BTreeMap;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use cusgail_proto::auth::Bearer;
use cusgail_proto::cusgail::v1::{
    EvaluateRequest, ExperimentRef, WeightsRequest, control_client::ControlClient, weights_client::WeightsClient,
};

const TOKEN: &str = "cus-gail-test-token";

fn cusgail(args: &[&str]) {
    let output = Command::new(common::binary("cusgail")).args(args).stdout(Stdio::null()).output().unwrap();
    assert!(output.status.success(), "cusgail {args:?}: {}", String::from_utf8_lossy(&output.stderr));
}

/// Replay, learner and one actor on the two training roads, with the
/// experiment `experiment` and its tables `tables` (TOML), evaluated on
/// the `merge` data.
struct Training {
    control: ControlClient<tonic::service::interceptor::InterceptedService<tonic::transport::Channel, Bearer>>,
    actor: std::process::Child,
    // Fields drop in order: the services stop before their files go.
    learner: common::Service,
    _replay: common::Service,
    _dir: tempfile::TempDir,
    /// Every metrics update seen so far, oldest first.
    updates: Vec<BTreeMap<String, f64>>,
}

impl Drop for Training {
    fn drop(&mut self) {
        let _ = self.actor.kill();
        let _ = self.actor.wait();
    }
}

impl Training {
    /// `actor_args(dir)` adds arguments to the actor's command line; with
    /// `synthesize`, replay's expert table also holds DSD's samples of `merge`.
    async fn start(
        experiment: &str,
        tables: &str,
        actor_args: impl Fn(&std::path::Path) -> Vec<String>,
        synthesize: bool,
    ) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let data = |scenario: &str| dir.path().join(format!("{scenario}.mcap")).to_str().unwrap().to_string();
        let (merge, interchange) = (data("merge"), data("interchange"));
        for (scenario, out) in [("merge", &merge), ("interchange", &interchange)] {
            let generate = ["data", "generate", "--scenario", scenario, "--minutes", "1.5", "--seed", "3"];
            cusgail(&[&generate[..], &["--no-scene", "--out", out]].concat());
        }
        cusgail(&["data", "classify", &merge]);
        cusgail(&["data", "classify", &interchange, "--model-from", &merge]);
        let mut files = vec![merge.clone(), interchange.clone()];
        if synthesize {
            files.push(data("merge-dsd"));
            cusgail(&["data", "synthesize", &merge, "--out", &files[2]]);
        }

        let replay_config = dir.path().join("replay.toml");
        let replay_toml = format!(
            "[expert]\nfiles = {files:?}\nhistory_frames = 2\n\
             [rollout]\nmax_policy_lag = 2\nsamples_per_insert = 1.0\nmin_size = 256\nerror_buffer = 256.0\n"
        );
        std::fs::write(&replay_config, replay_toml).unwrap();
        let replay =
            common::start(common::binary("cusgail-replay"), &["--config", replay_config.to_str().unwrap()], TOKEN);
        let experiment_path = dir.path().join("experiment.toml");
        let evaluation = format!("[evaluation]\ndata = {merge:?}\nagent_counts = [3]\nepisodes = 2\n");
        std::fs::write(&experiment_path, format!("{experiment}{tables}{evaluation}")).unwrap();
        let out = dir.path().join("out");
        let replay_url = format!("http://{}", replay.address);
        let learner = common::serve_learner(&replay.address, &out, &experiment_path, TOKEN);
        let learner_url = format!("http://{}", learner.address);
        let actor = Command::new(common::binary("cusgail-actor"))
            .args(["run", "--learner", &learner_url, "--replay", &replay_url, "--transport", "grpc"])
            .args(["--data", &merge, "--data", &interchange])
            .args(["--actor-id", "1", "--sims", "2", "--history-frames", "2", "--chunk-steps", "20"])
            .args(actor_args(dir.path()))
            .env("CUSGAIL_TOKEN", TOKEN)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        let channel = tonic::transport::Endpoint::from_shared(learner_url).unwrap().connect().await.unwrap();
        let control = ControlClient::with_interceptor(channel, Bearer::new(TOKEN).unwrap());
        Self { control, actor, updates: Vec::new(), learner, _replay: replay, _dir: dir }
    }

    /// The newest value of every scalar once `iterations` updates carried
    /// `tag` (each update's scalars are kept in `updates`).
    async fn metrics_after(&mut self, id: &str, tag: &str, iterations: usize) -> BTreeMap<String, f64> {
        let mut metrics = self.control.stream_metrics(ExperimentRef { id: id.into() }).await.unwrap().into_inner();
        let mut latest: BTreeMap<String, f64> = BTreeMap::new();
        let (start, mut seen) = (Instant::now(), 0);
        while seen < iterations {
            assert!(start.elapsed() < Duration::from_secs(300), "{iterations} × {tag} in 5 minutes; got {latest:?}");
            let update = tokio::time::timeout(Duration::from_secs(120), metrics.message())
                .await
                .expect("a metrics update within 2 minutes")
                .unwrap()
                .expect("the metrics stream stays open");
            seen += update.scalars.iter().any(|s| s.tag == tag) as usize;
            self.updates.push(update.scalars.iter().map(|s| (s.tag.clone(), s.value)).collect());
            latest.extend(update.scalars.into_iter().map(|s| (s.tag, s.value)));
        }
        latest
    }
}

const CUS_GAIL: &str = "name = \"cus\"\nalgorithm = \"cus-gail\"\niterations = 0\nbc_warm_start_iterations = 2\n\
    [cus_gail]\ndriver_classes = true\ncil = true\n";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cus_gail_trains_end_to_end_with_driver_classes_and_cil_branches() {
    let mut training = Training::start(CUS_GAIL, common::SMALL_PS_GAIL_TABLES, |_| Vec::new(), false).await;
    let latest = training.metrics_after("cus", "dc/style_distance_mean", 6).await;
    for style in ["conservative", "normal", "aggressive"] {
        let share = latest[&format!("dc/expert_share_{style}")];
        assert!(share > 0.0, "the DC discriminator sees {style} experts: {latest:?}");
    }
    // One batch may hold only agents whose moments show none of the style
    // features (all placed on the fill values, so at one distance); over
    // the run the distances must vary.
    let spread = training.updates.iter().filter_map(|u| u.get("dc/style_distance_std")).copied();
    assert!(spread.fold(0.0, f64::max) > 0.0, "distances from the style centres vary: {:?}", training.updates);
    // Merge zones come from `merge` only, diverge zones and signals from
    // `interchange` only: both roads train their branches.
    for branch in ["merge_zone", "diverge_zone", "signal_approach", "main_road"] {
        assert!(latest[&format!("cil/samples_{branch}")] > 0.0, "branch {branch} trained: {latest:?}");
    }
    let status = training.control.get_status(ExperimentRef { id: "cus".into() }).await.unwrap().into_inner();
    assert!(status.iteration >= 8, "{status:?}");
}

const INFOGAIL: &str = "name = \"info\"\nalgorithm = \"infogail\"\niterations = 0\nbc_warm_start_iterations = 2\n\
    [infogail]\nmutual_information_weight = 0.5\n";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn infogail_trains_its_posterior_on_the_codes_the_agents_drove_with() {
    let tables = common::SMALL_PS_GAIL_TABLES.replace("[network]\n", "[network]\nlatent_codes = 2\n");
    let mut training = Training::start(INFOGAIL, &tables, |_| Vec::new(), false).await;
    let latest = training.metrics_after("info", "infogail/posterior_loss", 6).await;
    for code in 0..2 {
        assert!(latest[&format!("infogail/share_code_{code}")] > 0.0, "code {code} reaches the learner: {latest:?}");
    }
    assert!(latest["infogail/posterior_loss"].is_finite() && latest["infogail/mutual_information_bonus"] < 0.0);
    let request = EvaluateRequest { id: "info".into(), ..Default::default() };
    let evaluated = training.control.evaluate(request).await.unwrap().into_inner();
    let per_code = &evaluated.rows[0].agents_per_latent_code;
    assert_eq!(per_code.len(), 2, "{evaluated:?}");
    assert_eq!(per_code.iter().sum::<u32>(), 3 * 2, "every agent of 2 episodes of 3 drove with a code: {per_code:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn collision_avoidance_in_the_actors_flags_the_samples_it_drove_for_the_learner() {
    // A calm π_exp and a low threshold, so the generator's actions often stray.
    let expert_args = |dir: &std::path::Path| {
        use cusgail_proto::prost::Message;
        let expert = dir.join("expert.pb");
        std::fs::write(&expert, cusgail_policy::testing::random_weights(2, 0.01, 7).encode_to_vec()).unwrap();
        ["--avoidance-expert", expert.to_str().unwrap(), "--avoidance-threshold", "0.5"].map(String::from).to_vec()
    };
    let mut training = Training::start(CUS_GAIL, common::SMALL_PS_GAIL_TABLES, expert_args, false).await;
    let latest = training.metrics_after("cus", "avoidance/trigger_rate", 6).await;
    let rate = latest["avoidance/trigger_rate"];
    assert!(rate > 0.0 && rate <= 1.0, "the mechanism's samples reach the learner flagged: {latest:?}");
    assert!(latest["ppo/policy_loss"].is_finite(), "{latest:?}");
    // Where an iteration's time went, and its own rate: the time since the
    // previous report holds at least the sampling and the update.
    let (sample_s, update_s) = (latest["perf/sample_s"], latest["perf/update_s"]);
    assert!(sample_s >= 0.0 && update_s > 0.0 && latest["perf/publish_s"] >= 0.0, "{latest:?}");
    let own_rate = latest["perf/iteration_env_steps_per_s"];
    assert!(own_rate > 0.0 && own_rate <= 256.0 / (sample_s + update_s), "256 samples an iteration: {latest:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_experiments_collision_avoidance_trains_pi_exp_first_then_drives_the_actors_and_evaluation() {
    // π_exp after 3 BC iterations and a low threshold: the generator often strays from it.
    let experiment =
        format!("{CUS_GAIL}[collision_avoidance]\nexpert_iterations = 3\nthreshold = 0.5\nlibrary_size = 4000\n");
    let mut training = Training::start(&experiment, common::SMALL_PS_GAIL_TABLES, |_| Vec::new(), false).await;
    let latest = training.metrics_after("cus", "avoidance/trigger_rate", 6).await;
    let rate = latest["avoidance/trigger_rate"];
    assert!(rate > 0.0 && rate <= 1.0, "the experiment's mechanism drives the actor, flagged: {latest:?}");
    let status = training.control.get_status(ExperimentRef { id: "cus".into() }).await.unwrap().into_inner();
    let expert = std::path::Path::new(&status.checkpoint_dir).parent().unwrap().join("expert-policy.pb");
    let expert = {
        use cusgail_proto::prost::Message;
        cusgail_proto::cusgail::v1::PolicyWeights::decode(std::fs::read(&expert).unwrap().as_slice()).unwrap()
    };
    assert_eq!(expert.version, 3, "π_exp is the BC net after its 3 iterations");
    let request = EvaluateRequest { id: "cus".into(), ..Default::default() };
    let evaluated = training.control.evaluate(request).await.unwrap().into_inner();
    let evaluated_rate = evaluated.rows[0].avoidance_trigger_rate;
    assert!(evaluated_rate.is_some_and(|r| r > 0.0), "evaluation drives with the mechanism: {evaluated:?}");

    // A weights stream carries π_exp once: with its first version, not with the next.
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", training.learner.address))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut weights = WeightsClient::with_interceptor(channel, Bearer::new(TOKEN).unwrap());
    let mut stream = weights.watch(WeightsRequest { after_version: 0 }).await.unwrap().into_inner();
    let mut next = async || {
        let message = tokio::time::timeout(Duration::from_secs(120), stream.message()).await;
        *message.expect("a version within 2 minutes").unwrap().unwrap().collision_avoidance.unwrap()
    };
    let (first, second) = (next().await, next().await);
    assert_eq!(first.expert_policy.as_ref().map(|e| e.version), Some(3), "the first message carries π_exp");
    assert!(second.expert_policy.is_none(), "the next one leaves it out");
    assert_eq!((first.expert_version, second.expert_version), (3, 3), "both name its version");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_discriminator_skips_its_steps_while_it_is_ahead_and_sigma_keeps_its_floor() {
    // Any accuracy above chance counts as ahead; σ may not fall below its start.
    let tables = common::SMALL_PS_GAIL_TABLES
        .replace("[discriminator]\n", "[discriminator]\nmax_accuracy = 0.5\n")
        .replace("[network]\n", "[network]\ninitial_std = [0.5, 0.2]\nmin_std = [0.5, 0.2]\n");
    let mut training = Training::start(CUS_GAIL, &tables, |_| Vec::new(), false).await;
    training.metrics_after("cus", "discriminator/skipped", 8).await;
    let (skipped, updated): (Vec<_>, Vec<_>) = (training.updates.iter())
        .filter_map(|u| Some((u.get("discriminator/skipped")?, u["discriminator/accuracy"])))
        .partition(|(skipped, _)| **skipped == 1.0);
    assert!(!skipped.is_empty(), "some steps skipped: {:?}", training.updates);
    assert!(skipped.iter().all(|(_, accuracy)| *accuracy > 0.5), "only while ahead: {skipped:?}");
    assert!(updated.iter().all(|(s, _)| **s == 0.0));
    // A policy whose σ is at its floor from the start keeps it: entropy stays
    // that of N(·, 0.5²) × N(·, 0.2²), ln(2πe·0.5·0.2) ≈ 0.535 per sample.
    let entropy = training.updates.iter().filter_map(|u| u.get("ppo/entropy")).copied().collect::<Vec<_>>();
    assert!(!entropy.is_empty() && entropy.iter().all(|e| *e >= 0.534), "σ floor: {entropy:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_gradient_penalty_and_reward_normalisation_act_on_the_dc_discriminator_and_its_rewards() {
    let tables = common::SMALL_PS_GAIL_TABLES
        .replace("[discriminator]\n", "[discriminator]\ngradient_penalty = 10.0\n")
        + "[reward]\nnormalize = true\n";
    let mut training = Training::start(CUS_GAIL, &tables, |_| Vec::new(), false).await;
    training.metrics_after("cus", "ppo/policy_loss", 6).await;
    let adversarial: Vec<_> = training.updates.iter().filter(|u| u.contains_key("rollout/reward_scale")).collect();
    assert!(adversarial.len() >= 4, "{:?}", training.updates);
    for update in adversarial {
        let (penalty, divisor) = (update["discriminator/gradient_penalty"], update["rollout/reward_scale"]);
        assert!(penalty > 0.0 && penalty.is_finite(), "the penalty is paid: {update:?}");
        assert!(divisor > 0.0 && divisor.is_finite(), "{update:?}");
        // Divided by the run's running spread, a batch's spread is near 1.
        assert!((0.2..5.0).contains(&update["rollout/reward_std"]), "rewards on a unit scale: {update:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dsd_samples_reach_the_learner_in_the_share_its_experiment_asks() {
    let experiment = format!("{CUS_GAIL}[dsd]\nweight = 0.5\n");
    let mut training = Training::start(&experiment, common::SMALL_PS_GAIL_TABLES, |_| Vec::new(), true).await;
    let latest = training.metrics_after("cus", "ppo/policy_loss", 3).await;
    let share = latest["dsd/synthesized_share"];
    // 256 samples a batch: 0.5 ± 0.15 is five standard deviations.
    assert!((share - 0.5).abs() < 0.15, "half of each expert batch is synthesized: {latest:?}");
    assert!(latest["discriminator/accuracy"].is_finite(), "{latest:?}");
}
