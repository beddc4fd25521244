//! Shared-memory ingest: actors on this host publish samples over iceoryx2
//! instead of gRPC, with the same semantics.
//!
//! Messages are `[u8]` slices in the layout of [`cusgail_proto::shm`] on a
//! publish–subscribe service; publishers also notify an event service of the
//! same name, so this subscriber sleeps until there is something to read.
//! Each publisher is one stream: its first message must be a stream header,
//! which goes through [`ReplayService::open_stream`] exactly like the opening
//! `StreamHeader` of a gRPC `Insert`; each chunk then goes through
//! [`ReplayService::insert_chunk`], the gRPC path itself: the same checks, the
//! same refusals (counted in `InfoResponse.refused`), and the same wait while
//! the rate limiter holds inserts back. While this subscriber waits, the
//! publishers' queues fill and they wait in turn; nothing is dropped.
//!
//! Where pub–sub differs from gRPC, because a publisher never hears back:
//! a refused chunk does not end its stream (later chunks are judged on their
//! own), and a refused stream header does not end the publisher: its chunks
//! are refused until it sends a header that is accepted. Refusals are logged
//! (the first of a refused stream at `warn`, the rest at `debug`) and counted.
//!
//! iceoryx2 ports are not `Send`, so the node and its ports live on one
//! thread of their own; chunks held back by the rate limiter wait on the
//! tokio runtime that serves gRPC.

use crate::service::ReplayService;
use crate::state::Table;
use anyhow::{Context, Result, anyhow};
use cusgail_proto::cusgail::v1::TrajectoryChunk;
use cusgail_proto::shm::{self, Message};
use cusgail_proto::shm_service::IngestServices;
use iceoryx2::identifiers::UniquePublisherId;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSub;
use std::collections::{HashMap, HashSet};
use std::fmt::Display;
use std::hash::Hash;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tokio::sync::watch;
use tonic::Status;

/// Longest sleep between looks at the stop flag when no message arrives.
const WAKE_EVERY: Duration = Duration::from_millis(100);
/// How often streams of departed publishers are forgotten.
const FORGET_EVERY: Duration = Duration::from_secs(2);

/// Checks an iceoryx2 service name (used for the config key, too).
pub fn service_name(name: &str) -> Result<ServiceName> {
    ServiceName::new(name).map_err(|e| anyhow!("{name:?} is not a valid iceoryx2 service name ({e:?})"))
}

/// The running subscriber thread.
pub struct ShmIngest {
    stop: watch::Sender<bool>,
    thread: JoinHandle<()>,
}

impl ShmIngest {
    /// Opens (or creates) the ingest services named `name` and starts
    /// subscribing on a thread of its own; returns once it is subscribed.
    /// Call it inside the tokio runtime that serves replay.
    pub fn start(replay: ReplayService, name: &str) -> Result<Self> {
        let name = service_name(name)?;
        let runtime = tokio::runtime::Handle::current();
        let (stop, stopped) = watch::channel(false);
        let (ready, started) = std::sync::mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("shm-ingest".into())
            .spawn(move || match Ports::open(&name) {
                Ok(ports) => {
                    let _ = ready.send(Ok(()));
                    tracing::info!(service = %name, "shared-memory ingest subscribed");
                    ports.run(Streams::new(replay), &Waiter { runtime, stopped });
                }
                Err(e) => {
                    let _ = ready.send(Err(e));
                }
            })
            .context("cannot start the shared-memory ingest thread")?;
        started.recv().context("the shared-memory ingest thread ended while starting")??;
        Ok(Self { stop, thread })
    }

    /// Stops subscribing and closes the ports (which removes their files).
    /// Dropping it stops the thread too, without waiting for it.
    pub fn stop(self) -> Result<()> {
        let _ = self.stop.send(true);
        self.thread.join().map_err(|_| anyhow!("the shared-memory ingest thread panicked"))
    }
}

/// The node and ports of the subscriber thread.
struct Ports {
    pubsub: PubSub<ipc::Service, [u8], ()>,
    subscriber: Subscriber<ipc::Service, [u8], ()>,
    listener: Listener<ipc::Service>,
    // Declared last so that it is dropped after the ports it made.
    _node: Node<ipc::Service>,
}

impl Ports {
    /// Opens both services with the settings of [`cusgail_proto::shm`],
    /// which every publisher uses too (iceoryx2 refuses a mismatch).
    fn open(name: &ServiceName) -> Result<Self> {
        let IngestServices { messages: pubsub, events, node } =
            cusgail_proto::shm_service::open(name.as_str()).map_err(anyhow::Error::msg)?;
        let subscriber = pubsub
            .subscriber_builder()
            .buffer_size(shm::SUBSCRIBER_BUFFER)
            .create()
            .map_err(|e| anyhow!("cannot subscribe to {name}: {e}"))?;
        let listener = events.listener_builder().create().map_err(|e| anyhow!("cannot listen on {name}: {e}"))?;
        Ok(Self { pubsub, subscriber, listener, _node: node })
    }

    fn run(self, mut streams: Streams<UniquePublisherId>, waiter: &Waiter) {
        let mut forget_at = Instant::now() + FORGET_EVERY;
        while !waiter.stopped() {
            if let Err(error) = self.listener.timed_wait(|_| {}, WAKE_EVERY) {
                tracing::warn!(%error, "waiting for shared-memory notifications failed");
                std::thread::sleep(WAKE_EVERY);
            }
            self.drain(&mut streams, waiter);
            if Instant::now() >= forget_at {
                let mut live = HashSet::new();
                self.pubsub.dynamic_config().list_publishers(|p| {
                    live.insert(p.publisher_id);
                    CallbackProgression::Continue
                });
                streams.forget_departed(&live);
                forget_at = Instant::now() + FORGET_EVERY;
            }
        }
    }

    /// Handles every message queued now.
    fn drain(&self, streams: &mut Streams<UniquePublisherId>, waiter: &Waiter) {
        while !waiter.stopped() {
            match self.subscriber.receive() {
                Ok(Some(sample)) => {
                    let publisher = sample.header().publisher_id();
                    // Decoding copies the message; dropping the sample then
                    // returns its memory to the publisher before any wait.
                    let message = shm::decode(sample.payload());
                    drop(sample);
                    streams.handle(publisher, message, waiter);
                }
                Ok(None) => return,
                Err(error) => {
                    tracing::warn!(%error, "receiving from the shared-memory service failed");
                    std::thread::sleep(WAKE_EVERY);
                    return;
                }
            }
        }
    }
}

/// Lets the subscriber thread wait on the runtime, until told to stop.
struct Waiter {
    runtime: tokio::runtime::Handle,
    stopped: watch::Receiver<bool>,
}

impl Waiter {
    /// Told to stop, or the [`ShmIngest`] was dropped.
    fn stopped(&self) -> bool {
        *self.stopped.borrow() || self.stopped.has_changed().is_err()
    }

    /// Inserts as gRPC does, waiting on the rate limiter; None if replay is
    /// stopping first.
    fn insert(
        &self,
        replay: &ReplayService,
        table: Table,
        index: u64,
        chunk: &TrajectoryChunk,
    ) -> Option<Result<(), Status>> {
        let mut stopped = self.stopped.clone();
        self.runtime.block_on(async {
            tokio::select! {
                inserted = replay.insert_chunk(table, index, chunk) => Some(inserted),
                _ = stopped.wait_for(|stop| *stop) => None,
            }
        })
    }
}

/// Where one publisher's stream stands.
enum State {
    /// Its header was accepted: chunks go into `table`.
    Open { table: Table },
    /// Its header was refused for `reason`; chunks are refused until a
    /// header is accepted.
    Refused { reason: String },
}

/// At most one warning per [`Throttle::PERIOD`] for a stream of refusals,
/// saying how many went unlogged since the last: a producer that sends bad
/// chunks by the thousand a second must not turn replay into a log writer.
#[derive(Default)]
struct Throttle {
    last: Option<std::time::Instant>,
    unlogged: u64,
}

impl Throttle {
    const PERIOD: std::time::Duration = std::time::Duration::from_secs(10);

    /// Some(refusals not logged since the last warning) if this one is to be
    /// logged; None (and counted) if not.
    fn warn_now(&mut self) -> Option<u64> {
        if self.last.is_some_and(|last| last.elapsed() < Self::PERIOD) {
            self.unlogged += 1;
            return None;
        }
        self.last = Some(std::time::Instant::now());
        Some(std::mem::take(&mut self.unlogged))
    }
}

struct Stream {
    state: State,
    warnings: Throttle,
    /// Chunks received on the stream so far, stored or not (the index of
    /// the next, as in gRPC's refusal messages).
    chunks: u64,
    refused: u64,
    /// Absent from the service's publishers at the last look.
    departed: bool,
}

/// The streams of all publishers, keyed by iceoryx2's publisher id.
struct Streams<P> {
    replay: ReplayService,
    streams: HashMap<P, Stream>,
    /// Refusals of messages that belong to no open stream.
    warnings: Throttle,
}

impl<P: Copy + Eq + Hash + Display> Streams<P> {
    fn new(replay: ReplayService) -> Self {
        Self { replay, streams: HashMap::new(), warnings: Throttle::default() }
    }

    fn handle(&mut self, publisher: P, message: Result<Message, shm::ShmError>, waiter: &Waiter) {
        match message {
            Err(error) => {
                self.replay.count_refusal();
                if let Some(unlogged) = self.warnings.warn_now() {
                    tracing::warn!(%publisher, %error, unlogged, "refused an undecodable shared-memory message; nothing was stored");
                }
            }
            Ok(Message::StreamHeader(header)) => {
                let state = match self.replay.open_stream(&header) {
                    Ok(table) => {
                        tracing::info!(%publisher, sender = header.sender, %table, "shared-memory stream opened");
                        State::Open { table }
                    }
                    Err(status) => {
                        tracing::warn!(%publisher, sender = header.sender, code = ?status.code(), error = status.message(), "refused a shared-memory stream");
                        State::Refused { reason: status.message().to_string() }
                    }
                };
                // A new header opens a new stream, as a new gRPC call would.
                let stream = Stream { state, warnings: Throttle::default(), chunks: 0, refused: 0, departed: false };
                self.streams.insert(publisher, stream);
            }
            Ok(Message::Chunk(chunk)) => self.chunk(publisher, &chunk, waiter),
        }
    }

    fn chunk(&mut self, publisher: P, chunk: &TrajectoryChunk, waiter: &Waiter) {
        let Some(stream) = self.streams.get_mut(&publisher) else {
            self.replay.count_refusal();
            if let Some(unlogged) = self.warnings.warn_now() {
                tracing::warn!(%publisher, unlogged, "refused a shared-memory chunk sent before any stream header; nothing was stored");
            }
            return;
        };
        let index = stream.chunks;
        stream.chunks += 1;
        match &stream.state {
            State::Refused { reason } => {
                self.replay.count_refusal();
                stream.refused += 1;
                // The header's refusal was logged at warn; its chunks' are noise.
                tracing::debug!(%publisher, index, %reason, "refused a chunk of a refused shared-memory stream");
            }
            State::Open { table } => match waiter.insert(&self.replay, *table, index, chunk) {
                Some(Ok(())) => {}
                Some(Err(status)) => {
                    stream.refused += 1;
                    if let Some(unlogged) = stream.warnings.warn_now() {
                        tracing::warn!(%publisher, %table, code = ?status.code(), error = status.message(), unlogged, "refused a shared-memory chunk");
                    }
                }
                None => {
                    tracing::info!(%publisher, index, "replay is stopping: a held-back shared-memory chunk was not stored")
                }
            },
        }
    }

    /// Forgets the streams of publishers absent from `live` at this look and
    /// the previous one. Waiting one look long means every message such a
    /// publisher sent before leaving has been drained in between.
    fn forget_departed(&mut self, live: &HashSet<P>) {
        self.streams.retain(|publisher, stream| {
            if live.contains(publisher) {
                stream.departed = false;
                return true;
            }
            if !stream.departed {
                stream.departed = true;
                return true;
            }
            tracing::info!(%publisher, chunks = stream.chunks, refused = stream.refused, "shared-memory publisher left");
            false
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rate_limiter::RateLimiter;
    use crate::state::{State as Tables, TablesConfig};
    use crate::store::tests::chunk;
    use crate::tables::ExpertSampling;
    use cusgail_proto::cusgail::v1::{
        InfoRequest, ObservationFeature, ObservationSchema, StreamHeader, replay_server::Replay,
    };

    #[test]
    fn refusals_are_logged_once_a_period_with_the_count_left_unlogged() {
        let mut throttle = Throttle::default();
        assert_eq!(throttle.warn_now(), Some(0), "the first is logged");
        assert_eq!((0..999).filter_map(|_| throttle.warn_now()).count(), 0, "the rest of the period is not");
        throttle.last = Some(std::time::Instant::now() - Throttle::PERIOD);
        assert_eq!(throttle.warn_now(), Some(999), "the next warning counts them");
        assert_eq!(throttle.warn_now(), None);
    }

    fn header(hash: u64) -> StreamHeader {
        let features = (0..3).map(|i| ObservationFeature { name: format!("f{i}"), ..Default::default() }).collect();
        StreamHeader {
            schema: Some(ObservationSchema { features, history_frames: 1, hash }),
            action_width: 2,
            sender: 1,
            table: "rollout".into(),
        }
    }

    fn header_bytes(h: &StreamHeader) -> Vec<u8> {
        let mut out = vec![0; shm::stream_header_len(h)];
        shm::encode_stream_header_into(h, &mut out).unwrap();
        out
    }

    fn chunk_bytes(c: &TrajectoryChunk) -> Vec<u8> {
        let mut out = vec![0; shm::chunk_len(c).unwrap()];
        shm::encode_chunk_into(c, 1, &mut out).unwrap();
        out
    }

    struct Fixture {
        runtime: tokio::runtime::Runtime,
        replay: ReplayService,
        streams: Streams<u32>,
        waiter: Waiter,
        _stop: watch::Sender<bool>,
    }

    impl Fixture {
        fn new() -> Self {
            Self::limited(RateLimiter::min_size(1))
        }

        fn limited(rollout_limiter: RateLimiter) -> Self {
            let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
            let config = TablesConfig {
                rollout_capacity: 100,
                max_policy_lag: 10,
                rollout_limiter,
                generated_capacity: 100,
                expert_sampling: ExpertSampling::Uniform,
                seed: 1,
                memory_limit_bytes: 1 << 30,
            };
            let replay = ReplayService::new(Tables::new(config), None);
            let (stop, stopped) = watch::channel(false);
            let waiter = Waiter { runtime: runtime.handle().clone(), stopped };
            Self { streams: Streams::new(replay.clone()), replay, runtime, waiter, _stop: stop }
        }

        fn send(&mut self, publisher: u32, bytes: &[u8]) {
            self.streams.handle(publisher, shm::decode(bytes), &self.waiter);
        }

        /// (rollout size, refused) as `Info` reports them.
        fn info(&self) -> (u64, u64) {
            let info =
                self.runtime.block_on(self.replay.info(tonic::Request::new(InfoRequest {}))).unwrap().into_inner();
            (info.tables.iter().find(|t| t.name == "rollout").map_or(0, |t| t.size), info.refused)
        }
    }

    #[test]
    fn each_publisher_must_open_its_stream_and_refusals_are_counted() {
        let mut f = Fixture::new();
        f.send(1, &chunk_bytes(&chunk(0, 2, 1)));
        assert_eq!(f.info(), (0, 1), "a chunk before any header is refused");
        f.send(1, &header_bytes(&header(42)));
        f.send(1, &chunk_bytes(&chunk(0, 2, 1)));
        assert_eq!(f.info(), (2, 1));
        // Another publisher with another schema: its header and its chunks
        // are refused, the first publisher's stream is untouched.
        f.send(2, &header_bytes(&header(43)));
        f.send(2, &chunk_bytes(&chunk(2, 2, 1)));
        f.send(1, &chunk_bytes(&chunk(2, 2, 1)));
        assert_eq!(f.info(), (4, 3));
        // A bad chunk is refused alone; the stream goes on.
        let mut nan = chunk(4, 2, 1);
        nan.action[1] = f32::NAN;
        f.send(1, &chunk_bytes(&nan));
        f.send(1, &[0; 40]);
        f.send(1, &chunk_bytes(&chunk(4, 2, 1)));
        assert_eq!(f.info(), (6, 5));
        // A header that is accepted reopens a refused stream.
        f.send(2, &header_bytes(&header(42)));
        f.send(2, &chunk_bytes(&chunk(6, 1, 1)));
        assert_eq!(f.info(), (7, 5));
    }

    #[test]
    fn a_held_back_chunk_waits_for_the_learner_and_is_then_stored() {
        // Inserts may run at most min_size + error_buffer = 4 samples ahead
        // of sampling: the first chunk fills that, the second must wait.
        let mut f = Fixture::limited(RateLimiter { samples_per_insert: 1.0, min_size: 2, error_buffer: 2.0 });
        f.send(1, &header_bytes(&header(42)));
        f.send(1, &chunk_bytes(&chunk(0, 4, 1)));
        let held = chunk_bytes(&chunk(2, 2, 1));
        let Fixture { runtime, replay, mut streams, waiter, _stop: stop } = f;
        // Nothing may panic while the subscriber thread waits: the scope
        // would wait for it forever. Check, release, then assert.
        let (waited, sampled) = std::thread::scope(|scope| {
            let subscriber = scope.spawn(|| streams.handle(1, shm::decode(&held), &waiter));
            std::thread::sleep(Duration::from_millis(200));
            let waited = !subscriber.is_finished();
            let request = cusgail_proto::cusgail::v1::SampleRequest {
                header: Some(header(42)),
                batch_size: 2,
                batches: 1,
                timeout_ms: 1000,
                policy_version: 1,
                synthesized_share: None,
            };
            let sampled = runtime.block_on(async {
                use tokio_stream::StreamExt;
                let mut batches = replay.sample(tonic::Request::new(request)).await?.into_inner();
                batches.next().await.unwrap_or_else(|| Err(Status::internal("no batch")))
            });
            if sampled.is_err() {
                let _ = stop.send(true);
            }
            subscriber.join().unwrap();
            (waited, sampled)
        });
        assert!(waited, "the second chunk must wait for the learner");
        assert!(sampled.is_ok(), "{sampled:?}");
        let info = runtime.block_on(replay.info(tonic::Request::new(InfoRequest {}))).unwrap().into_inner();
        assert_eq!((info.tables[0].inserted, info.tables[0].size, info.refused), (6, 4, 0));
    }

    #[test]
    fn departed_publishers_are_forgotten_after_two_looks() {
        let mut f = Fixture::new();
        f.send(1, &header_bytes(&header(42)));
        f.send(2, &header_bytes(&header(42)));
        let live: HashSet<u32> = [2].into();
        f.streams.forget_departed(&live);
        assert_eq!(f.streams.streams.len(), 2, "a publisher gone at one look may still have messages queued");
        f.streams.forget_departed(&live);
        assert_eq!(f.streams.streams.keys().collect::<Vec<_>>(), vec![&2]);
    }
}
