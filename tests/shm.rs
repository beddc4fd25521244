//! Process-level tests of `cusgail-replay`'s shared-memory ingest: chunks
//! published through `ShmSink` come back exactly as the same chunks sent
//! through `GrpcSink`, and the guard rails refuse the same things (nothing of
//! a refused message is stored).

mod common;

use common::FEATURES;
use cusgail_actor::{GrpcSink, SampleSink, Sent, ShmSink, SinkError};
use cusgail_proto::cusgail::v1::{
    InfoRequest, InfoResponse, SampleRequest, StreamHeader, TrajectoryChunk, replay_client::ReplayClient,
};
use std::time::{Duration, Instant};

const TOKEN: &str = "test-token-shm";
const VERSION: u64 = 3;

/// An iceoryx2 service name no other test (or test run) uses.
fn unique_service(test: &str) -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
    format!("cusgail/test/shm/{test}/{}-{nanos}", std::process::id())
}

/// `cusgail-replay` with shared-memory ingest on `service`.
fn replay(dir: &std::path::Path, service: &str) -> common::Service {
    replay_configured(dir, service, "")
}

/// [`replay`] with more of its configuration (TOML tables) after `[shm]`.
fn replay_configured(dir: &std::path::Path, service: &str, more: &str) -> common::Service {
    let config = dir.join("replay.toml");
    std::fs::write(&config, format!("[shm]\nenabled = true\nservice = \"{service}\"\n{more}")).unwrap();
    common::start(common::binary("cusgail-replay"), &["--config", config.to_str().unwrap()], TOKEN)
}

fn header(hash: u64) -> StreamHeader {
    common::small_header("rollout", hash)
}

/// Sample k carries `first + k` in every column, so that every column of
/// the layout is exercised and every sample is told apart.
fn chunk(first: u32, n: u32) -> TrajectoryChunk {
    let ks = first..first + n;
    let fill = |w: usize| ks.clone().flat_map(|k| (0..w).map(move |j| k as f32 + j as f32 / 8.0)).collect();
    TrajectoryChunk {
        samples: n,
        observation: fill(FEATURES),
        action: fill(2),
        behaviour_log_prob: ks.clone().map(|k| -(k as f32) / 10.0).collect(),
        reward: ks.clone().map(|k| k as f32 * 0.25).collect(),
        done: ks.clone().map(|k| k % 3 == 0).collect(),
        truncated: ks.clone().map(|k| k % 5 == 0).collect(),
        agent_id: ks.clone().collect(),
        episode_id: ks.clone().map(|k| u64::from(k) << 33).collect(),
        style: ks.clone().map(|k| k % 4).collect(),
        command: ks.clone().map(|k| k % 6).collect(),
        policy_version: vec![VERSION; n as usize],
        actor_id: vec![7; n as usize],
        style_distance: ks.clone().map(|k| k as f32 / 16.0).collect(),
        latent: ks.clone().map(|k| k % 3).collect(),
        avoided: ks.clone().map(|k| k % 2 == 1).collect(),
        // Expert samples only: shared memory carries rollouts.
        synthesized: Vec::new(),
    }
}

/// The chunks' samples as one chunk, as replay serves them in FIFO order.
fn concatenated(chunks: &[TrajectoryChunk]) -> TrajectoryChunk {
    let mut all = TrajectoryChunk::default();
    for c in chunks {
        all.samples += c.samples;
        all.observation.extend(&c.observation);
        all.action.extend(&c.action);
        all.behaviour_log_prob.extend(&c.behaviour_log_prob);
        all.reward.extend(&c.reward);
        all.done.extend(&c.done);
        all.truncated.extend(&c.truncated);
        all.agent_id.extend(&c.agent_id);
        all.episode_id.extend(&c.episode_id);
        all.style.extend(&c.style);
        all.command.extend(&c.command);
        all.policy_version.extend(&c.policy_version);
        all.actor_id.extend(&c.actor_id);
        all.style_distance.extend(&c.style_distance);
        all.latent.extend(&c.latent);
        all.avoided.extend(&c.avoided);
    }
    all
}

/// A gRPC view of the replay process for checking what it stored.
struct Probe {
    runtime: tokio::runtime::Runtime,
    address: String,
}

impl Probe {
    fn new(address: &str) -> Self {
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        Self { runtime, address: address.to_string() }
    }

    fn client(
        &self,
    ) -> ReplayClient<
        tonic::service::interceptor::InterceptedService<tonic::transport::Channel, impl tonic::service::Interceptor>,
    > {
        let channel = self
            .runtime
            .block_on(tonic::transport::Channel::from_shared(format!("http://{}", self.address)).unwrap().connect())
            .unwrap();
        let token: tonic::metadata::MetadataValue<_> = format!("Bearer {TOKEN}").parse().unwrap();
        ReplayClient::with_interceptor(channel, move |mut r: tonic::Request<()>| {
            r.metadata_mut().insert("authorization", token.clone());
            Ok(r)
        })
    }

    fn info(&self) -> InfoResponse {
        self.runtime.block_on(self.client().info(InfoRequest {})).unwrap().into_inner()
    }

    fn rollout_size(&self) -> u64 {
        self.info().tables.iter().find(|t| t.name == "rollout").map_or(0, |t| t.size)
    }

    /// Polls `Info` until `done` holds: shared memory has no reply, so this
    /// is how a test knows replay has handled what was published.
    fn wait_for(&self, what: &str, done: impl Fn(&InfoResponse) -> bool) -> InfoResponse {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            let info = self.info();
            if done(&info) {
                return info;
            }
            assert!(Instant::now() < deadline, "timed out waiting for {what}; last Info: {info:?}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Takes `n` rollout samples in one batch.
    fn take(&self, n: u32) -> TrajectoryChunk {
        let request = SampleRequest {
            header: Some(header(42)),
            batch_size: n,
            batches: 1,
            timeout_ms: 5000,
            policy_version: VERSION,
            synthesized_share: None,
        };
        let mut client = self.client();
        self.runtime.block_on(async {
            let mut batches = client.sample(request).await.unwrap().into_inner();
            batches.message().await.unwrap().expect("one batch").samples.expect("samples")
        })
    }
}

/// Stops replay as ctrl-c would and checks that it shut down cleanly,
/// shared-memory ingest included.
fn interrupt(server: &mut common::Service) {
    let pid = server.child.id().to_string();
    assert!(std::process::Command::new("kill").args(["-INT", &pid]).status().unwrap().success());
    let deadline = Instant::now() + Duration::from_secs(10);
    let status = loop {
        if let Some(status) = server.child.try_wait().unwrap() {
            break status;
        }
        assert!(Instant::now() < deadline, "replay did not stop within 10 s of SIGINT");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "replay exited with {status}");
}

fn send_all(sink: &mut dyn SampleSink, chunks: &[TrajectoryChunk]) -> Sent {
    sink.open(&header(42)).unwrap();
    for c in chunks {
        sink.send(c).unwrap();
    }
    sink.finish().unwrap()
}

#[test]
fn the_same_chunks_through_shared_memory_and_grpc_come_back_identical() {
    let dir = tempfile::tempdir().unwrap();
    let service = unique_service("identical");
    let mut server = replay(dir.path(), &service);
    let probe = Probe::new(&server.address);
    let chunks = [chunk(0, 5), chunk(5, 1), chunk(6, 300)];
    let total = 306;

    let mut shm = ShmSink::new(&service).unwrap();
    assert_eq!(send_all(&mut shm, &chunks), Sent { chunks: 3, samples: total });
    probe.wait_for("the shared-memory samples", |i| i.tables.iter().any(|t| t.name == "rollout" && t.size == total));
    let via_shm = probe.take(total as u32);

    let mut grpc =
        GrpcSink::connect(probe.runtime.handle().clone(), &format!("http://{}", server.address), TOKEN, None).unwrap();
    assert_eq!(send_all(&mut grpc, &chunks), Sent { chunks: 3, samples: total }, "as replay stored them");
    assert_eq!(probe.rollout_size(), total);
    let via_grpc = probe.take(total as u32);

    assert_eq!(via_shm, via_grpc, "both transports store the same samples");
    assert_eq!(via_shm, concatenated(&chunks), "every column of every sample survives the trip");
    assert_eq!(probe.info().refused, 0);
    drop(shm);
    interrupt(&mut server);
}

#[test]
fn mismatched_streams_and_nan_chunks_over_shared_memory_are_refused_and_store_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let service = unique_service("refused");
    let mut server = replay(dir.path(), &service);
    let probe = Probe::new(&server.address);

    let mut good = ShmSink::new(&service).unwrap();
    good.open(&header(42)).unwrap();
    good.send(&chunk(0, 3)).unwrap();
    probe.wait_for("the first chunk", |i| i.tables.iter().any(|t| t.name == "rollout" && t.size == 3));

    // Another actor with another observation schema: its header is refused,
    // and so is every chunk it sends on that stream.
    let mut mismatched = ShmSink::new(&service).unwrap();
    mismatched.open(&header(43)).unwrap();
    mismatched.send(&chunk(100, 4)).unwrap();

    let mut nan = chunk(3, 2);
    nan.observation[5] = f32::NAN;
    good.send(&nan).unwrap();
    // A refused chunk does not end the stream (its sender cannot hear back).
    good.send(&chunk(3, 2)).unwrap();

    let info = probe.wait_for("three refusals and the last good chunk", |i| {
        i.refused == 3 && i.tables.iter().any(|t| t.name == "rollout" && t.size == 5)
    });
    let rollout = info.tables.iter().find(|t| t.name == "rollout").unwrap();
    assert_eq!(rollout.inserted, 5, "nothing of the refused chunks was stored");
    assert_eq!(probe.take(5).agent_id, vec![0, 1, 2, 3, 4]);

    // The same guard rail over gRPC ends the call with the reason.
    let mut grpc =
        GrpcSink::connect(probe.runtime.handle().clone(), &format!("http://{}", server.address), TOKEN, None).unwrap();
    grpc.open(&header(43)).unwrap();
    let refused = grpc.send(&chunk(0, 1)).and_then(|()| grpc.finish().map(drop)).unwrap_err();
    assert!(refused.to_string().contains("layout mismatch"), "{refused}");
    assert_eq!(probe.info().refused, 4, "refusals over both transports are counted");
    drop((good, mismatched));
    interrupt(&mut server);
}

/// `cusgail-replay` on `service` whose rate limiter holds inserts back
/// until the learner samples: one sample drawn per sample inserted, at
/// most 20 ahead.
fn held_back_replay(dir: &std::path::Path, service: &str) -> common::Service {
    replay_configured(dir, service, "[rollout]\nsamples_per_insert = 1.0\nmin_size = 10\nerror_buffer = 10.0\n")
}

/// Publishes `chunks` chunks of 10 samples, the first numbered `first`,
/// from a thread of its own (ports are not `Send`).
fn publish_in_background(service: &str, first: u32, chunks: u32) -> std::thread::JoinHandle<Result<Sent, SinkError>> {
    let service = service.to_string();
    std::thread::spawn(move || {
        let mut sink = ShmSink::new(&service)?;
        sink.open(&header(42))?;
        for k in 0..chunks {
            sink.send(&chunk(first + 10 * k, 10))?;
        }
        sink.finish()
    })
}

/// The learner evaluating for minutes holds replay's inserts back: the
/// actors' queues fill and they wait, as long as replay lives, rather than
/// give up, reconnect and lose what sat in replay's queue. An actor that
/// gave up after 30 s reconnected into a replay too busy waiting to connect
/// to its new publisher, whose queue then filled and took nothing: deaf
/// for the rest of the run. A publisher made during the hold (an actor
/// started or reconnected then) waits too.
#[test]
fn publishers_wait_out_a_replay_that_holds_inserts_back_and_nothing_is_lost() {
    let dir = tempfile::tempdir().unwrap();
    let service = unique_service("held-back");
    let mut server = held_back_replay(dir.path(), &service);
    let probe = Probe::new(&server.address);
    let first = publish_in_background(&service, 0, 40);
    probe.wait_for("the first samples", |i| i.tables.iter().any(|t| t.name == "rollout" && t.size >= 10));
    std::thread::sleep(Duration::from_millis(500));
    let second = publish_in_background(&service, 400, 40);
    // Several liveness looks (one a second) pass while both wait.
    std::thread::sleep(Duration::from_secs(3));
    assert!(!first.is_finished() && !second.is_finished(), "replay holds back all but 20 of 800 samples");
    let mut agents = Vec::new();
    while agents.len() < 800 {
        agents.extend(probe.take(10).agent_id);
    }
    for publisher in [first, second] {
        let sent = publisher.join().unwrap().expect("every send went through");
        assert_eq!(sent, Sent { chunks: 40, samples: 400 });
    }
    let ordered: Vec<u32> = agents.iter().copied().filter(|&a| a < 400).collect();
    assert_eq!(ordered, (0..400).collect::<Vec<u32>>(), "the first publisher's samples arrived, once, in order");
    agents.sort_unstable();
    assert_eq!(agents, (0..800).collect::<Vec<u32>>(), "every sample of both arrived once");
    assert_eq!(probe.info().refused, 0);
    interrupt(&mut server);
}

/// A replay killed outright stays subscribed until iceoryx2's dead-node
/// cleanup; a publisher waiting on it must notice its node died.
#[test]
fn a_publisher_waiting_on_a_replay_killed_with_sigkill_fails_within_seconds() {
    let dir = tempfile::tempdir().unwrap();
    let service = unique_service("killed");
    let mut server = held_back_replay(dir.path(), &service);
    let probe = Probe::new(&server.address);
    let publisher = publish_in_background(&service, 0, 1000);
    probe.wait_for("the first samples", |i| i.tables.iter().any(|t| t.name == "rollout" && t.size >= 10));
    std::thread::sleep(Duration::from_secs(2));
    assert!(!publisher.is_finished(), "the publisher must be waiting on the held-back replay");
    server.child.kill().unwrap();
    server.child.wait().unwrap();
    let killed = Instant::now();
    while !publisher.is_finished() {
        assert!(killed.elapsed() < Duration::from_secs(10), "the publisher still waits 10 s after replay was killed");
        std::thread::sleep(Duration::from_millis(50));
    }
    let error = publisher.join().unwrap().expect_err("replay is gone");
    assert!(matches!(error, SinkError::ReplayDied { .. }), "{error}");
    assert!(killed.elapsed() < Duration::from_secs(5), "noticed {:?} after the kill", killed.elapsed());
}
