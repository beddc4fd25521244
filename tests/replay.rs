//! Process-level tests of `cusgail-replay` over gRPC on 127.0.0.1: insert and
//! sample back, guard rails that store nothing, and the bearer token.

mod common;

use cusgail_proto::cusgail::v1::{
    InfoRequest, InsertRequest, SampleRequest, StreamHeader, TrajectoryChunk, insert_request::Item,
    replay_client::ReplayClient,
};
use tonic::Code;
use tonic::metadata::MetadataValue;
use tonic::transport::Channel;

const TOKEN: &str = "test-token-123";

use common::{FEATURES, small_header as header};

/// Sample k of the chunk carries `first + k` in every observation and action slot.
fn chunk(first: u32, n: u32, version: u64) -> TrajectoryChunk {
    let fill = |w: usize| (0..n).flat_map(|k| std::iter::repeat_n((first + k) as f32, w)).collect();
    TrajectoryChunk {
        samples: n,
        observation: fill(FEATURES),
        action: fill(2),
        behaviour_log_prob: fill(1),
        agent_id: (first..first + n).collect(),
        policy_version: vec![version; n as usize],
        ..Default::default()
    }
}

/// Adds the bearer token (if any) to every request.
type AddToken = Box<dyn FnMut(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> + Send>;
type Client = ReplayClient<tonic::service::interceptor::InterceptedService<Channel, AddToken>>;

async fn client(address: &str, token: Option<&str>) -> Client {
    let channel = Channel::from_shared(format!("http://{address}")).unwrap().connect().await.expect("connect");
    let value: Option<MetadataValue<_>> = token.map(|t| format!("Bearer {t}").parse().unwrap());
    let add_token: AddToken = Box::new(move |mut r| {
        if let Some(v) = &value {
            r.metadata_mut().insert("authorization", v.clone());
        }
        Ok(r)
    });
    ReplayClient::with_interceptor(channel, add_token)
}

async fn insert(client: &mut Client, header: StreamHeader, chunks: Vec<TrajectoryChunk>) -> Result<u64, tonic::Status> {
    let messages: Vec<InsertRequest> = std::iter::once(InsertRequest { item: Some(Item::Header(header)) })
        .chain(chunks.into_iter().map(|c| InsertRequest { item: Some(Item::Chunk(c)) }))
        .collect();
    client.insert(tokio_stream_iter(messages)).await.map(|r| r.into_inner().samples)
}

fn tokio_stream_iter<T: Send + 'static>(
    items: Vec<T>,
) -> impl tonic::codegen::tokio_stream::Stream<Item = T> + Send + 'static {
    tonic::codegen::tokio_stream::iter(items)
}

async fn table_size(client: &mut Client, table: &str) -> u64 {
    let info = client.info(InfoRequest {}).await.unwrap().into_inner();
    info.tables.iter().find(|t| t.name == table).map_or(0, |t| t.size)
}

fn replay() -> common::Service {
    common::start(common::binary("cusgail-replay"), &[], TOKEN)
}

#[tokio::test]
async fn grpc_insert_then_sample_returns_the_same_samples() {
    let server = replay();
    let mut c = client(&server.address, Some(TOKEN)).await;
    let inserted = insert(&mut c, header("rollout", 42), vec![chunk(0, 5, 3), chunk(5, 5, 3)]).await.unwrap();
    assert_eq!(inserted, 10);
    assert_eq!(table_size(&mut c, "rollout").await, 10);
    let request = SampleRequest {
        header: Some(header("rollout", 42)),
        batch_size: 4,
        batches: 2,
        timeout_ms: 2000,
        policy_version: 4,
        synthesized_share: None,
    };
    let mut stream = c.sample(request).await.unwrap().into_inner();
    let first = stream.message().await.unwrap().unwrap();
    let second = stream.message().await.unwrap().unwrap();
    assert!(stream.message().await.unwrap().is_none(), "two batches were asked for");
    let samples = first.samples.unwrap();
    assert_eq!(samples.agent_id, vec![0, 1, 2, 3], "FIFO order");
    assert_eq!(samples.observation, (0..4).flat_map(|k| [k as f32; FEATURES]).collect::<Vec<_>>());
    assert_eq!(samples.action[6..], [3.0, 3.0]);
    assert_eq!((first.policy_lag_min, first.policy_lag_max), (1, 1));
    assert_eq!(second.samples.unwrap().agent_id, vec![4, 5, 6, 7]);
    assert_eq!(table_size(&mut c, "rollout").await, 2, "each rollout sample is served once");
    // Two left: a batch of four waits and times out.
    let request = SampleRequest {
        header: Some(header("rollout", 42)),
        batch_size: 4,
        batches: 1,
        timeout_ms: 300,
        policy_version: 4,
        synthesized_share: None,
    };
    let err = c.sample(request.clone()).await.unwrap().into_inner().message().await.unwrap_err();
    assert_eq!(err.code(), Code::DeadlineExceeded);
    let mixed = SampleRequest { synthesized_share: Some(0.5), ..request };
    let err = c.sample(mixed).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "a synthesized share is for the expert table: {err}");
}

#[tokio::test]
async fn bad_schema_and_bad_tensors_are_refused_and_nothing_is_stored() {
    let server = replay();
    let mut c = client(&server.address, Some(TOKEN)).await;
    insert(&mut c, header("rollout", 42), vec![chunk(0, 3, 1)]).await.unwrap();

    let err = insert(&mut c, header("rollout", 43), vec![chunk(0, 3, 1)]).await.unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{err}");
    assert!(err.message().contains("layout mismatch"), "{err}");

    let mut nan = chunk(10, 3, 1);
    nan.observation[5] = f32::NAN;
    let err = insert(&mut c, header("rollout", 42), vec![nan]).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("observation") && err.message().contains("sample 1"), "{err}");

    let mut short = chunk(10, 3, 1);
    short.action.pop();
    let err = insert(&mut c, header("rollout", 42), vec![short]).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("action"), "{err}");

    let huge = TrajectoryChunk { samples: 70_000, ..Default::default() };
    let err = insert(&mut c, header("rollout", 42), vec![huge]).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{err}");

    let err = insert(&mut c, header("nonsense", 42), vec![chunk(0, 1, 1)]).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);

    assert_eq!(table_size(&mut c, "rollout").await, 3, "only the first, valid chunk is stored");
}

/// What replay holds on the wire is bounded before anything is allocated:
/// a header claiming billions of frames, too many features or a layout
/// beyond `memory_limit_mb` is refused (it once aborted replay allocating
/// exabytes), and so are a message over `max_message_bytes` and one that
/// does not decode — each answered as `replay.proto` says and counted, with
/// replay serving on and its layout still free for a real stream.
#[tokio::test]
async fn hostile_layouts_and_messages_are_refused_counted_and_replay_serves_on() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("replay.toml");
    std::fs::write(
        &config,
        "max_message_bytes = 65536\nmemory_limit_mb = 64\n[rollout]\ncapacity = 10000\n[generated]\ncapacity = 10000\n",
    )
    .unwrap();
    let server = common::start(common::binary("cusgail-replay"), &["--config", config.to_str().unwrap()], TOKEN);
    let mut c = client(&server.address, Some(TOKEN)).await;
    let with_schema = |features: usize, frames: u32| {
        let mut h = header("rollout", 42);
        let schema = h.schema.as_mut().unwrap();
        schema.features = (0..features).map(|i| schema.features[i % FEATURES].clone()).collect();
        schema.history_frames = frames;
        h
    };
    let refusals = [
        (with_schema(FEATURES, 4_000_000_000), Code::InvalidArgument, "history_frames is 4000000000, more than the 64"),
        (with_schema(5000, 1), Code::InvalidArgument, "the number of features is 5000, more than the 4096"),
        (with_schema(4096, 64), Code::ResourceExhausted, "more than memory_limit_mb = 64"),
    ];
    for (hostile, code, message) in refusals {
        let err = insert(&mut c, hostile, vec![]).await.unwrap_err();
        assert_eq!(err.code(), code, "{err}");
        assert!(err.message().contains(message), "{err}");
    }
    insert(&mut c, header("rollout", 42), vec![chunk(0, 3, 1)]).await.expect("the layout was never taken");
    let oversized = chunk(3, 5000, 1); // above 100 KB encoded
    let err = insert(&mut c, header("rollout", 42), vec![oversized]).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{err}");
    assert!(err.message().contains("message 1 of the stream") && err.message().contains("nothing of it was stored"));

    // `InsertRequest` field 1 is the header (a message); a varint there
    // does not decode.
    #[derive(Clone, PartialEq, prost::Message)]
    struct NotAnInsert {
        #[prost(uint64, tag = "1")]
        header: u64,
    }
    let channel = Channel::from_shared(format!("http://{}", server.address)).unwrap().connect().await.unwrap();
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.unwrap();
    let mut request = tonic::Request::new(tokio_stream_iter(vec![NotAnInsert { header: 7 }]));
    request.metadata_mut().insert("authorization", format!("Bearer {TOKEN}").parse().unwrap());
    let codec = tonic_prost::ProstCodec::<NotAnInsert, cusgail_proto::cusgail::v1::InsertResponse>::default();
    let path = tonic::codegen::http::uri::PathAndQuery::from_static("/cusgail.v1.Replay/Insert");
    let err = grpc.client_streaming(request, path, codec).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{err}");

    let info = c.info(InfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.refused, 5, "three layouts, one oversized and one undecodable message");
    assert_eq!(table_size(&mut c, "rollout").await, 3, "only the valid chunk is stored");
}

/// `cusgail_replay::backoff`: the waits before the 2nd..=nth stream of a
/// client refused n − 1 times in a row (1 ms, doubling).
fn backoff_waits(n: u32) -> std::time::Duration {
    std::time::Duration::from_millis((1u64 << (n - 1)) - 1)
}

#[tokio::test]
async fn a_client_that_keeps_being_refused_is_slowed_and_a_valid_producer_is_not() {
    let server = replay();
    let mut producer = client(&server.address, Some(TOKEN)).await;
    insert(&mut producer, header("rollout", 42), vec![chunk(0, 3, 1)]).await.expect("the layout is taken");
    let wrong_layout = || {
        let mut h = header("rollout", 42);
        h.action_width = 3;
        h
    };
    // One connection, refused again and again: each stream waits longer.
    let mut offender = client(&server.address, Some(TOKEN)).await;
    let started = std::time::Instant::now();
    for _ in 0..8 {
        let err = insert(&mut offender, wrong_layout(), vec![]).await.unwrap_err();
        assert_eq!(err.code(), Code::FailedPrecondition, "{err}");
    }
    assert!(started.elapsed() >= backoff_waits(8), "8 refusals in {:?}", started.elapsed());
    // A new connection for each message shares the count of connections
    // never accepted, so reconnecting does not escape it.
    let started = std::time::Instant::now();
    for _ in 0..3 {
        let mut fresh = client(&server.address, Some(TOKEN)).await;
        assert_eq!(insert(&mut fresh, wrong_layout(), vec![]).await.unwrap_err().code(), Code::FailedPrecondition);
    }
    assert!(started.elapsed() >= backoff_waits(11) - backoff_waits(8), "3 more in {:?}", started.elapsed());
    // Now the offender's streams take turns of about a second, three opened
    // at once one after another; the producer, whose stream was accepted
    // before, is not held up by them.
    let mut waiting = Vec::new();
    for _ in 0..3 {
        let mut fresh = client(&server.address, Some(TOKEN)).await;
        waiting.push(tokio::spawn(async move { insert(&mut fresh, wrong_layout(), vec![]).await }));
    }
    insert(&mut producer, header("rollout", 42), vec![chunk(3, 2, 1)]).await.expect("the producer inserts");
    assert!(!waiting[2].is_finished(), "the offender's last stream still waits its turn");
    for refused in waiting {
        assert_eq!(refused.await.unwrap().unwrap_err().code(), Code::FailedPrecondition);
    }
    let info = producer.info(InfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.refused, 14, "every refusal is still answered and counted");
    assert_eq!(table_size(&mut producer, "rollout").await, 5, "only the producer's samples are stored");
}

#[tokio::test]
async fn a_missing_or_wrong_token_is_refused_on_every_service() {
    let server = replay();
    for token in [None, Some("wrong")] {
        let mut c = client(&server.address, token).await;
        let err = c.info(InfoRequest {}).await.unwrap_err();
        assert_eq!(err.code(), Code::Unauthenticated, "token {token:?}");
        let err = insert(&mut c, header("rollout", 42), vec![chunk(0, 1, 1)]).await.unwrap_err();
        assert_eq!(err.code(), Code::Unauthenticated);
    }
    let channel = Channel::from_shared(format!("http://{}", server.address)).unwrap().connect().await.unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let check = tonic_health::pb::HealthCheckRequest { service: String::new() };
    assert_eq!(health.check(check.clone()).await.unwrap_err().code(), Code::Unauthenticated);
    let mut request = tonic::Request::new(check);
    request.metadata_mut().insert("authorization", format!("Bearer {TOKEN}").parse().unwrap());
    let status = health.check(request).await.unwrap().into_inner().status;
    assert_eq!(status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
}

#[tokio::test]
async fn kill_9_and_restart_resumes_from_the_newest_good_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoints = dir.path().join("checkpoints");
    let args = ["--checkpoint-dir", checkpoints.to_str().unwrap()];
    let mut server = common::start(common::binary("cusgail-replay"), &args, TOKEN);
    let mut c = client(&server.address, Some(TOKEN)).await;
    insert(&mut c, header("rollout", 42), vec![chunk(0, 6, 1)]).await.unwrap();
    insert(&mut c, header("generated", 42), vec![chunk(100, 3, 1)]).await.unwrap();
    let written = c.checkpoint(cusgail_proto::cusgail::v1::CheckpointRequest {}).await.unwrap().into_inner();
    assert_eq!(written.samples, 3, "the generated samples; rollouts are served once and not kept");
    insert(&mut c, header("generated", 42), vec![chunk(103, 2, 1)]).await.unwrap(); // after the checkpoint: lost
    server.child.kill().unwrap(); // SIGKILL: no chance to write anything more
    server.child.wait().unwrap();

    // A newer checkpoint that was cut short must be detected and skipped.
    let good = std::fs::read(&written.path).unwrap();
    let newer = checkpoints.join("replay-9999999999999999.mcap");
    std::fs::write(&newer, &good[..good.len() * 2 / 3]).unwrap();

    let restarted = common::start(common::binary("cusgail-replay"), &args, TOKEN);
    let mut c = client(&restarted.address, Some(TOKEN)).await;
    assert_eq!(table_size(&mut c, "rollout").await, 0, "rollouts are not restored");
    assert_eq!(table_size(&mut c, "generated").await, 3);
    let request = SampleRequest {
        header: Some(header("generated", 42)),
        batch_size: 5,
        batches: 1,
        timeout_ms: 2000,
        policy_version: 1,
        synthesized_share: None,
    };
    let batch = c.sample(request).await.unwrap().into_inner().message().await.unwrap().unwrap();
    assert!(batch.samples.unwrap().agent_id.iter().all(|id| (100..103).contains(id)));
    let err = insert(&mut c, header("rollout", 43), vec![chunk(0, 1, 1)]).await.unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "the restored layout still guards the tables");
}

/// A checkpoint that does not fit (a file-size limit here, as a full disk)
/// fails with the reason, is counted and named in `Info`, leaves the
/// previous checkpoint as it was and no temporary, and replay serves on.
#[tokio::test]
async fn a_checkpoint_that_does_not_fit_is_reported_and_the_previous_one_kept() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoints = dir.path().join("checkpoints");
    let args = ["--checkpoint-dir", checkpoints.to_str().unwrap()];
    let first = {
        let server = common::start(common::binary("cusgail-replay"), &args, TOKEN);
        let mut c = client(&server.address, Some(TOKEN)).await;
        insert(&mut c, header("generated", 42), vec![chunk(0, 6, 1)]).await.unwrap();
        c.checkpoint(cusgail_proto::cusgail::v1::CheckpointRequest {}).await.unwrap().into_inner()
    };
    let first_bytes = std::fs::read(&first.path).unwrap();
    // bash's `ulimit -f` counts KiB: room for the first checkpoint and a
    // little more, not for 20 000 samples more. Replay's log is a file
    // already past the limit, so that it cannot log either (a log that
    // could not be written once made the checkpoint call panic).
    let limit_kib = first_bytes.len() / 1024 + 16;
    let log = dir.path().join("replay.log");
    std::fs::write(&log, vec![b'.'; (limit_kib + 1) * 1024]).unwrap();
    let mut limited = common::file_size_limited(&common::binary("cusgail-replay"), limit_kib, &log);
    limited.extend(args.map(String::from));
    let limited: Vec<&str> = limited.iter().map(String::as_str).collect();
    let server = common::start("bash".into(), &limited, TOKEN);
    let mut c = client(&server.address, Some(TOKEN)).await;
    assert_eq!(table_size(&mut c, "generated").await, 6, "restored from the first checkpoint");
    insert(&mut c, header("generated", 42), vec![chunk(6, 20_000, 1)]).await.unwrap();
    let err = c.checkpoint(cusgail_proto::cusgail::v1::CheckpointRequest {}).await.unwrap_err();
    assert_eq!(err.code(), Code::Internal, "{err}");
    assert!(err.message().contains("too large"), "the reason is given: {err}");
    let info = c.info(InfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.checkpoint_failures, 1);
    assert!(info.last_checkpoint_error.contains("too large"), "{}", info.last_checkpoint_error);
    let files: Vec<_> = std::fs::read_dir(&checkpoints).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(files, [std::path::PathBuf::from(&first.path)], "the first checkpoint alone, no temporary");
    assert_eq!(std::fs::read(&first.path).unwrap(), first_bytes, "the first checkpoint is as it was");
    // Serving on: inserts and samples.
    insert(&mut c, header("generated", 42), vec![chunk(20_006, 2, 1)]).await.unwrap();
    assert_eq!(table_size(&mut c, "generated").await, 20_008);
    assert_eq!(std::fs::metadata(&log).unwrap().len() as usize, (limit_kib + 1) * 1024, "nothing could be logged");
}

/// Resident memory of process `pid`, bytes (Linux).
fn rss_bytes(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kib = status.lines().find_map(|l| l.strip_prefix("VmRSS:")).unwrap().trim().trim_end_matches(" kB");
    kib.trim().parse::<u64>().unwrap() * 1024
}

/// A learner that stalls while actors stream: replay's memory stays within
/// its rollout table's capacity (a full table drops its oldest samples),
/// measured as the process's resident memory after ten capacities of
/// inserts.
#[tokio::test]
async fn a_stalled_consumer_leaves_replays_memory_within_its_tables() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("replay.toml");
    let capacity = 100_000u32;
    std::fs::write(&config, format!("[rollout]\ncapacity = {capacity}\n[generated]\ncapacity = 1\n")).unwrap();
    let server = common::start(common::binary("cusgail-replay"), &["--config", config.to_str().unwrap()], TOKEN);
    let mut c = client(&server.address, Some(TOKEN)).await;
    let chunks = |round: u32| (0..10).map(move |k| chunk((round * 10 + k) * 10_000, 10_000, 1)).collect::<Vec<_>>();
    insert(&mut c, header("rollout", 42), chunks(0)).await.unwrap(); // one capacity: the table is full
    let full = rss_bytes(server.child.id());
    for round in 1..10 {
        insert(&mut c, header("rollout", 42), chunks(round)).await.unwrap();
    }
    let after = rss_bytes(server.child.id());
    assert_eq!(table_size(&mut c, "rollout").await, capacity as u64);
    // Growth past the full table must stay below one more table's worth
    // (nine more capacities went in).
    let layout = cusgail_replay::store::Layout { observation_len: FEATURES, action_width: 2 };
    let stored_once = capacity as u64 * layout.sample_bytes() as u64;
    assert!(
        after <= full + stored_once,
        "RSS {full} B with a full table, {after} B after nine more capacities (one is {stored_once} B)"
    );
}

fn expert_header(table: &str) -> StreamHeader {
    cusgail_dataset::stream_header(1, table)
}

#[tokio::test]
async fn the_expert_table_loads_from_a_data_set_and_survives_kill_9() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("expert.mcap");
    let generated = std::process::Command::new(common::binary("cusgail"))
        .args([
            "data",
            "generate",
            "--minutes",
            "0.3",
            "--warmup-s",
            "60",
            "--no-scene",
            "--out",
            data.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(generated.status.success(), "{}", String::from_utf8_lossy(&generated.stderr));
    // Driver styles come from the classifier stored in the data set.
    let classified =
        std::process::Command::new(common::binary("cusgail")).args(["data", "classify"]).arg(&data).output().unwrap();
    assert!(classified.status.success(), "{}", String::from_utf8_lossy(&classified.stderr));
    let checkpoints = dir.path().join("checkpoints");
    let mut server = common::start(
        common::binary("cusgail-replay"),
        &["--expert", data.to_str().unwrap(), "--checkpoint-dir", checkpoints.to_str().unwrap()],
        TOKEN,
    );
    let mut c = client(&server.address, Some(TOKEN)).await;
    let size = table_size(&mut c, "expert").await;
    assert!(size > 1000, "a few thousand vehicle-frames, got {size}");
    let request = SampleRequest {
        header: Some(expert_header("expert")),
        batch_size: 512,
        batches: 1,
        timeout_ms: 2000,
        policy_version: 0,
        synthesized_share: None,
    };
    let batch =
        c.sample(request.clone()).await.unwrap().into_inner().message().await.unwrap().unwrap().samples.unwrap();
    assert_eq!(batch.samples, 512);
    assert_eq!(batch.observation.len(), 512 * cusgail_sim::observation::OBSERVATION_LEN);
    let styles: std::collections::BTreeSet<u32> = batch.style.iter().copied().collect();
    assert_eq!(styles.len(), 3, "stratified sampling draws every style: {styles:?}");
    let info = c.info(InfoRequest {}).await.unwrap().into_inner();
    let expert = info.tables.iter().find(|t| t.name == "expert").unwrap();
    assert_eq!(expert.sampled, 512, "served expert samples are counted");
    // Actors must match the expert layout.
    let err = insert(&mut c, header("rollout", 42), vec![chunk(0, 1, 1)]).await.unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition);
    c.checkpoint(cusgail_proto::cusgail::v1::CheckpointRequest {}).await.unwrap();
    server.child.kill().unwrap();
    server.child.wait().unwrap();

    // Restarted without the data set: the checkpoint alone restores the table.
    let restarted =
        common::start(common::binary("cusgail-replay"), &["--checkpoint-dir", checkpoints.to_str().unwrap()], TOKEN);
    let mut c = client(&restarted.address, Some(TOKEN)).await;
    assert_eq!(table_size(&mut c, "expert").await, size);
    let again = c.sample(request).await.unwrap().into_inner().message().await.unwrap().unwrap().samples.unwrap();
    assert_eq!(again.samples, 512);
}

/// `cusgail health`, the containers' healthcheck: SERVING with the token,
/// a clear error (and exit 1) without it or with a wrong one.
#[test]
fn cusgail_health_reports_serving_only_with_the_token() {
    let replay = replay();
    let address = format!("http://{}", replay.address);
    let health = |token: &str| {
        std::process::Command::new(common::binary("cusgail"))
            .args(["health", &address, "--service", "cusgail.v1.Replay"])
            .env("CUSGAIL_TOKEN", token)
            .output()
            .unwrap()
    };
    let serving = health(TOKEN);
    assert!(serving.status.success(), "{}", String::from_utf8_lossy(&serving.stderr));
    assert_eq!(String::from_utf8_lossy(&serving.stdout).trim(), format!("{address}: SERVING"));
    let refused = health("wrong");
    assert_eq!(refused.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(stderr.contains("health check") && stderr.contains("token"), "{stderr}");
}

/// Stock clients that speak only `grpc.reflection.v1alpha` (PyPI's
/// `grpcio-reflection`) list the services too, with the token: the ones
/// replay serves, not the learner's `Weights` and `Control`.
#[test]
fn a_stock_v1alpha_reflection_client_lists_the_services() {
    let replay = replay();
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let python = std::env::var_os("CUSGAIL_PYTHON")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| repo.join(".venv/bin/python"));
    let output = std::process::Command::new(&python)
        .arg(repo.join("python/reflection_check.py"))
        .args([&replay.address, TOKEN])
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e} (scripts/setup.sh makes .venv)", python.display()));
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let services: Vec<String> = serde_json::from_slice(&output.stdout).unwrap();
    assert!(services.iter().any(|s| s == "cusgail.v1.Replay"), "{services:?}");
    assert!(services.iter().all(|s| s == "cusgail.v1.Replay" || s.starts_with("grpc.reflection.")), "{services:?}");
}

/// `bench transport --flooders`: flooder processes send replay only
/// messages it must refuse (a wrong layout, corrupt bytes, oversized) over
/// iceoryx2 and over gRPC beside valid producers; the bench itself fails
/// unless replay refused and counted every flood message and stored and
/// served exactly the valid samples. Only that is checked here: the
/// throughput figures are RELIABILITY.md's, from an idle machine.
#[test]
fn a_flood_of_bad_messages_on_both_transports_is_refused_counted_and_the_valid_samples_get_through() {
    let output = std::process::Command::new(env!("CARGO_BIN_EXE_cusgail"))
        .args(["bench", "transport", "--json", "--flooders", "2", "--flood-rate", "200"])
        .args(["--shm-samples", "200000", "--grpc-samples", "100000", "--timeout-s", "120"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "the flooded bench failed: {stderr}");
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let runs = report["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 4, "each transport alone and flooded: {report}");
    for run in runs.iter().filter(|r| r["flooders"] == 2) {
        assert!(
            run["flood_messages"].as_u64().unwrap() >= 3,
            "every kind of flood message went out at least once: {run}"
        );
    }
}
