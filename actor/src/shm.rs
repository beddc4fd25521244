//! The shared-memory sink: an iceoryx2 publisher on replay's ingest service.

use crate::{SampleSink, Sent, SinkError};
use cusgail_proto::cusgail::v1::{StreamHeader, TrajectoryChunk};
use cusgail_proto::shm::{self, ShmError};
use cusgail_proto::shm_service::IngestServices;
use iceoryx2::identifiers::UniqueNodeId;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::{BackpressureAction, BackpressureInfo, SendError};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as SampleService;
use std::cell::Cell;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Bytes a publisher's memory is first sized for; larger messages make it
/// grow (in powers of two), so this only saves early reallocations.
const INITIAL_MESSAGE_BYTES: usize = 64 << 10;
/// How often a publisher waiting for room looks whether replay still lives.
const LIVENESS_EVERY: Duration = Duration::from_secs(1);
/// How often a message that replay is not connected for yet is sent again.
const UNCONNECTED_RETRY: Duration = Duration::from_millis(10);
/// Where iceoryx2 keeps its segments (POSIX shared memory on Linux).
const SHARED_MEMORY: &str = "/dev/shm";
/// Less free space there than this is warned about when a sink opens: an
/// actor's segment takes about 40 MB, and one that cannot grow dies of
/// SIGBUS without a word (a container gets 64 MB unless given more).
const SHARED_MEMORY_WARNING: u64 = 128 << 20;

/// The warning for `free` bytes of shared memory, if they are too few.
fn shortage(free: u64) -> Option<String> {
    (free < SHARED_MEMORY_WARNING).then(|| {
        format!(
            "{SHARED_MEMORY} has only {} MB free: the shared-memory transport may die of SIGBUS when its segment grows; \
             give it more (docker run --shm-size, compose `shm_size`) or use --transport grpc",
            free >> 20
        )
    })
}

/// The stream being published: its sender id and what went out on it.
struct Open {
    sender: u32,
    sent: Sent,
}

/// One iceoryx2 publisher (with its event notifier) on replay's ingest
/// service: it publishes whatever bytes it is given, so the messages'
/// layout is its caller's business ([`ShmSink`] writes valid ones; the
/// transport bench's flooders write invalid ones on purpose).
///
/// Not `Send` (iceoryx2 ports are not): create it on the thread that uses it.
/// A full queue at replay (replay waiting on its rate limiter while the
/// learner evaluates, say) makes `publish` wait as long as replay lives,
/// as a gRPC insert waits: a deadline would drop the publisher while its
/// messages sit in replay's queue, and iceoryx2 then loses them. It fails
/// once replay's node has died (kill -9: iceoryx2 cannot tell it from a
/// slow one otherwise) or `give_up` says so; a message that reaches no
/// subscriber is an error, never a silent loss.
pub struct ShmPublisher {
    service: String,
    publisher: Publisher<ipc::Service, [u8], ()>,
    notifier: Notifier<ipc::Service>,
    messages: SampleService<ipc::Service, [u8], ()>,
    give_up: Arc<dyn Fn() -> bool + Send + Sync>,
    /// The nodes subscribed (replay's) when the message being sent was
    /// loaned, for the backpressure handler, which cannot reach the service.
    replay_nodes: Arc<Mutex<Vec<UniqueNodeId>>>,
    // Declared last so that it is dropped after the ports it made.
    _node: Node<ipc::Service>,
}

/// Retries of a full queue that only yield, then sleeps doubling from
/// [`FIRST_PAUSE`] to [`LONGEST_PAUSE`]: a queue of
/// `shm::SUBSCRIBER_BUFFER` chunks drains in more than a millisecond.
const YIELDING_RETRIES: u64 = 64;
const FIRST_PAUSE: Duration = Duration::from_micros(10);
const LONGEST_PAUSE: Duration = Duration::from_millis(1);

/// How long to sleep before the retry after `retries` of a full queue.
fn backoff(retries: u64) -> Option<Duration> {
    let doublings = retries.checked_sub(YIELDING_RETRIES)?.min(16) as u32;
    Some((FIRST_PAUSE * 2u32.pow(doublings)).min(LONGEST_PAUSE))
}

fn failed(what: &str, service: &str, e: impl std::fmt::Display) -> SinkError {
    SinkError::Shm(format!("{what} on {service:?}: {e}"))
}

/// Whether any of `nodes` may still be alive: a node that is listed and not
/// dead (one whose state cannot be read, for lack of permissions say, may
/// be). A node list that cannot be read at all tells nothing: yes.
fn any_alive(nodes: &[UniqueNodeId]) -> bool {
    let mut alive = false;
    let listed = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if nodes.contains(state.node_id()) && !matches!(state, NodeState::Dead(_)) {
            alive = true;
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    });
    alive || listed.is_err()
}

/// The nodes of `nodes`, locked (nothing panics while they are).
fn locked(nodes: &Mutex<Vec<UniqueNodeId>>) -> MutexGuard<'_, Vec<UniqueNodeId>> {
    nodes.lock().expect("never poisoned: nothing panics under it")
}

impl ShmPublisher {
    /// Opens (or creates) replay's ingest services named `service` (replay's
    /// `shm.service`, by default [`shm::DEFAULT_SERVICE`]) and a publisher
    /// that waits for room as long as a subscriber of the service (replay)
    /// lives, and fails the message once none does or as soon as `give_up`
    /// says so (a stopping actor does not wait for a
    /// replay that no longer makes room).
    pub fn new(service: &str, give_up: impl Fn() -> bool + Send + Sync + 'static) -> Result<Self, SinkError> {
        if let Ok(space) = rustix::fs::statvfs(SHARED_MEMORY)
            && let Some(warning) = shortage(space.f_bavail * space.f_frsize)
        {
            tracing::warn!("{warning}");
        }
        let IngestServices { messages, events, node } =
            cusgail_proto::shm_service::open(service).map_err(SinkError::Shm)?;
        let give_up: Arc<dyn Fn() -> bool + Send + Sync> = Arc::new(give_up);
        let replay_nodes = Arc::new(Mutex::new(Vec::new()));
        let subscribed = Arc::clone(&replay_nodes);
        let handler_gives_up = Arc::clone(&give_up);
        let next_look = Cell::new(Duration::ZERO);
        let publisher = messages
            .publisher_builder()
            .initial_max_slice_len(INITIAL_MESSAGE_BYTES)
            // Chunks vary in size; the default (static) strategy would refuse
            // any larger than the initial slice.
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            // Wait for room in a full queue rather than drop, while replay
            // lives: a killed replay stays subscribed until iceoryx2's
            // dead-node cleanup, so its node's liveness is looked at.
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            // It fails a message for these two reasons only, which `publish`
            // tells apart by asking `give_up` again.
            .set_backpressure_handler(move |info: &BackpressureInfo| {
                if handler_gives_up() {
                    return BackpressureAction::DiscardDataAndFail;
                }
                if info.elapsed_time >= next_look.get() {
                    next_look.set(info.elapsed_time + LIVENESS_EVERY);
                    if !any_alive(&locked(&subscribed)) {
                        return BackpressureAction::DiscardDataAndFail;
                    }
                }
                // Still full after a few retries: replay's intake (or its
                // rate limiter) is holding back. Sleep rather than let
                // iceoryx2 yield in a loop, which on a small host takes the
                // CPU replay needs to make room.
                if let Some(pause) = backoff(info.retries) {
                    std::thread::sleep(pause);
                }
                BackpressureAction::Retry
            })
            .create()
            .map_err(|e| failed("cannot create a publisher", service, e))?;
        let notifier =
            events.notifier_builder().create().map_err(|e| failed("cannot create a notifier", service, e))?;
        Ok(Self { service: service.to_string(), publisher, notifier, messages, give_up, replay_nodes, _node: node })
    }

    /// Publishes one message of `len` bytes that `write` lays out in the
    /// loaned memory, then wakes replay.
    ///
    /// Replay connects to a new publisher only when it next receives, which
    /// waits while it holds an insert back; until then iceoryx2 queues this
    /// publisher's messages for it and, once that queue is full, delivers
    /// none. Such a message is laid out again and sent once more, as long
    /// as replay (a subscriber of the service) lives.
    pub fn publish(&self, len: usize, write: impl Fn(&mut [u8]) -> Result<(), ShmError>) -> Result<(), SinkError> {
        let mut next_look = Instant::now();
        loop {
            self.note_subscribers();
            let mut sample =
                self.publisher.loan_slice(len).map_err(|e| failed("cannot loan a message", &self.service, e))?;
            write(sample.payload_mut())?;
            let delivered = sample.send().map_err(|e| match e {
                SendError::UnableToDeliver if !(self.give_up)() => {
                    SinkError::ReplayDied { service: self.service.clone() }
                }
                e => failed("cannot send a message", &self.service, e),
            })?;
            // Wakes replay to take the message, or to connect.
            self.notifier.notify().map_err(|e| failed("cannot notify replay", &self.service, e))?;
            if delivered > 0 {
                return Ok(());
            }
            if Instant::now() >= next_look {
                next_look = Instant::now() + LIVENESS_EVERY;
                let replay = locked(&self.replay_nodes);
                if replay.is_empty() {
                    return Err(SinkError::NoSubscriber { service: self.service.clone() });
                }
                if !any_alive(&replay) {
                    return Err(SinkError::ReplayDied { service: self.service.clone() });
                }
            }
            if (self.give_up)() {
                return Err(SinkError::Shm(format!(
                    "the actor stopped before replay on {:?} connected to take the message",
                    self.service
                )));
            }
            std::thread::sleep(UNCONNECTED_RETRY);
        }
    }

    /// Notes the nodes of the service's subscribers (replay's) now.
    fn note_subscribers(&self) {
        let mut nodes = locked(&self.replay_nodes);
        nodes.clear();
        self.messages.dynamic_config().list_subscribers(|subscriber| {
            nodes.push(subscriber.node_id);
            CallbackProgression::Continue
        });
    }
}

/// Publishes chunks to replay over iceoryx2 shared memory, from the replay
/// host. Each message is written straight into memory loaned from iceoryx2
/// in the layout of [`cusgail_proto::shm`]; replay reads it from there.
/// Delivery waits as [`ShmPublisher`] says.
pub struct ShmSink {
    port: ShmPublisher,
    open: Option<Open>,
}

impl ShmSink {
    /// A sink on replay's ingest services named `service`.
    pub fn new(service: &str) -> Result<Self, SinkError> {
        Self::giving_up_when(service, || false)
    }

    /// Like [`Self::new`], with the `give_up` of [`ShmPublisher::new`].
    pub fn giving_up_when(
        service: &str,
        give_up: impl Fn() -> bool + Send + Sync + 'static,
    ) -> Result<Self, SinkError> {
        Ok(Self { port: ShmPublisher::new(service, give_up)?, open: None })
    }
}

impl SampleSink for ShmSink {
    fn open(&mut self, header: &StreamHeader) -> Result<(), SinkError> {
        if self.open.is_some() {
            return Err(SinkError::AlreadyOpen);
        }
        self.port.publish(shm::stream_header_len(header), |out| shm::encode_stream_header_into(header, out))?;
        self.open = Some(Open { sender: header.sender, sent: Sent::default() });
        Ok(())
    }

    fn send(&mut self, chunk: &TrajectoryChunk) -> Result<(), SinkError> {
        let sender = self.open.as_ref().ok_or(SinkError::NotOpen)?.sender;
        self.port.publish(shm::chunk_len(chunk)?, |out| shm::encode_chunk_into(chunk, sender, out))?;
        let sent = &mut self.open.as_mut().expect("checked above").sent;
        sent.chunks += 1;
        sent.samples += chunk.samples as u64;
        Ok(())
    }

    /// Ends the stream; the publisher stays, and the next `open` starts a
    /// new stream on it (replay takes a new header as a new stream).
    fn finish(&mut self) -> Result<Sent, SinkError> {
        self.open.take().map(|open| open.sent).ok_or(SinkError::NotOpen)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cusgail_proto::shm::Message;

    /// A service name no other test (or test run) uses.
    fn unique_service(test: &str) -> String {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
        format!("cusgail/test/actor/{test}/{}-{nanos}", std::process::id())
    }

    fn header() -> StreamHeader {
        StreamHeader { action_width: 2, sender: 3, table: "rollout".into(), ..Default::default() }
    }

    #[test]
    fn too_little_shared_memory_is_warned_about_with_the_remedy() {
        assert_eq!(shortage(1 << 30), None);
        let warning = shortage(60 << 20).expect("64 MB, Docker's default, is too little");
        assert!(warning.contains("/dev/shm has only 60 MB free") && warning.contains("shm_size"), "{warning}");
    }

    #[test]
    fn a_message_nobody_subscribes_to_is_an_error() {
        let mut sink = ShmSink::new(&unique_service("nobody")).unwrap();
        assert!(matches!(sink.send(&TrajectoryChunk::default()), Err(SinkError::NotOpen)));
        let err = sink.open(&header()).unwrap_err();
        assert!(matches!(err, SinkError::NoSubscriber { .. }), "{err}");
        assert!(err.to_string().contains("no replay subscribes"), "{err}");
    }

    #[test]
    fn a_full_queue_makes_send_wait_until_told_to_give_up() {
        let service = unique_service("stalled");
        let patience = Duration::from_millis(1500);
        let give_up_at = Instant::now() + patience;
        let mut sink = ShmSink::giving_up_when(&service, move || Instant::now() >= give_up_at).unwrap();
        let node =
            NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled).create::<ipc::Service>().unwrap();
        let pubsub =
            node.service_builder(&service.as_str().try_into().unwrap()).publish_subscribe::<[u8]>().open().unwrap();
        let _never_reads = pubsub.subscriber_builder().create().unwrap();
        sink.open(&header()).unwrap();
        let chunk = TrajectoryChunk { samples: 1, observation: vec![], action: vec![0.0, 0.0], ..Default::default() };
        let (wall, cpu) = (Instant::now(), thread_cpu_time());
        let failed = (0..4 * shm::SUBSCRIBER_BUFFER).find_map(|_| sink.send(&chunk).err());
        let failed = failed.expect("a full queue that never drains must end in an error once told to give up");
        assert!(matches!(failed, SinkError::Shm(_)), "the chunk is fine and its replay alive: {failed}");
        assert!(Instant::now() >= give_up_at, "it waited, past a liveness look, until told to give up");
        // Waiting sleeps: a spinning wait would take a whole core.
        let (wall, cpu) = (wall.elapsed(), thread_cpu_time() - cpu);
        assert!(cpu < wall / 5, "waiting {wall:?} for room took {cpu:?} of CPU");
    }

    fn thread_cpu_time() -> Duration {
        let t = rustix::time::clock_gettime(rustix::time::ClockId::ThreadCPUTime);
        Duration::new(t.tv_sec as u64, t.tv_nsec as u32)
    }

    #[test]
    fn the_backoff_yields_first_then_sleeps_doubling_to_a_millisecond() {
        assert_eq!(backoff(0), None);
        assert_eq!(backoff(YIELDING_RETRIES - 1), None);
        assert_eq!(backoff(YIELDING_RETRIES), Some(FIRST_PAUSE));
        assert_eq!(backoff(YIELDING_RETRIES + 3), Some(FIRST_PAUSE * 8));
        assert_eq!(backoff(YIELDING_RETRIES + 40), Some(LONGEST_PAUSE));
        assert_eq!(backoff(u64::MAX), Some(LONGEST_PAUSE));
    }

    #[test]
    fn messages_arrive_in_the_documented_layout_whatever_their_size() {
        let service = unique_service("layout");
        let mut sink = ShmSink::new(&service).unwrap();
        let node =
            NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled).create::<ipc::Service>().unwrap();
        let pubsub =
            node.service_builder(&service.as_str().try_into().unwrap()).publish_subscribe::<[u8]>().open().unwrap();
        let subscriber = pubsub.subscriber_builder().create().unwrap();
        let received = || shm::decode(subscriber.receive().unwrap().expect("a message").payload()).unwrap();

        sink.open(&header()).unwrap();
        assert_eq!(received(), Message::StreamHeader(header()));
        // Far beyond the initial slice: the publisher's memory must grow.
        let n = 40_000;
        let big = TrajectoryChunk {
            samples: n,
            observation: (0..n * 8).map(|v| v as f32).collect(),
            action: vec![0.5; 2 * n as usize],
            done: (0..n).map(|k| k % 7 == 0).collect(),
            ..Default::default()
        };
        assert!(shm::chunk_len(&big).unwrap() > 16 * INITIAL_MESSAGE_BYTES);
        sink.send(&big).unwrap();
        assert_eq!(received(), Message::Chunk(big.clone()));
        assert_eq!(sink.finish().unwrap(), Sent { chunks: 1, samples: n as u64 });
        assert!(matches!(sink.finish(), Err(SinkError::NotOpen)));

        let mut ragged = big;
        ragged.done.pop();
        assert!(matches!(sink.open(&header()).and_then(|()| sink.send(&ragged)), Err(SinkError::Layout(_))));
    }
}
