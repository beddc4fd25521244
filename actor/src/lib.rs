//! `cusgail-actor`: the actor process's side of the system.
//!
//! An actor steps its microsimulations ([`cusgail_policy::rollout`]),
//! chooses its vehicles' actions with the learner's latest policy, and
//! streams what they did (observations, actions, log-probabilities, flags,
//! ids, style, command, policy version) to replay as `TrajectoryChunk`s. The
//! binary `cusgail-actor` is [`run`] (that loop: weights watched from the
//! learner, samples to replay) and `evaluate` (the metric tables of
//! [`cusgail_policy::evaluate`]); the library is [`run`] and the
//! [`SampleSink`] trait with its two transports, which replay treats
//! identically (the same handshake, checks, refusals and back-pressure):
//!
//! - [`GrpcSink`]: client streaming to `Replay/Insert`, from any host.
//! - [`ShmSink`]: iceoryx2 publish–subscribe in the layout of
//!   [`cusgail_proto::shm`], from the replay host, without copies through
//!   the kernel.
//!
//! Sinks are synchronous, so the step loop stays plain code; both block when
//! replay holds inserts back (its rate limiter), which is how actors are
//! kept in step with the learner.
//!
//! What this crate must not do: link libtorch or any other tensor runtime
//! (policy inference in actors is pure Rust; libtorch belongs to the learner
//! alone), depend on `cusgail-replay` or the learner (actors share only the
//! wire contract in `cusgail-proto` with them), or serve anything (actors
//! are clients).

#![forbid(unsafe_code)]

mod grpc;
pub mod run;
mod shm;

pub use grpc::GrpcSink;
pub use shm::{ShmPublisher, ShmSink};

use cusgail_proto::cusgail::v1::{StreamHeader, TrajectoryChunk};

/// Where an actor's samples go: one stream at a time, opened with the
/// layout of the samples and the table they go into.
pub trait SampleSink {
    /// Opens a stream into `header.table` with the layout `header`
    /// describes. Replay checks the layout against its own: a mismatch
    /// refuses the stream (over gRPC the refusal is returned by the next
    /// call; over shared memory it is only logged and counted by replay).
    fn open(&mut self, header: &StreamHeader) -> Result<(), SinkError>;

    /// Sends one chunk on the open stream, waiting while replay holds
    /// inserts back.
    fn send(&mut self, chunk: &TrajectoryChunk) -> Result<(), SinkError>;

    /// Ends the stream and says what was sent on it.
    fn finish(&mut self) -> Result<Sent, SinkError>;

    /// The actor is stopping: from now on `send` and `finish` wait on
    /// replay until `deadline` at most, and what replay has not taken in by
    /// then is dropped ([`SinkError::Hurried`]) — a stop must not wait on a
    /// replay that holds inserts back. The shared-memory sink already gives
    /// up on the actor's stop signal, so this is for the gRPC sink.
    fn hurry(&mut self, _deadline: std::time::Instant) {}
}

/// What one stream carried: for [`GrpcSink`] as replay stored it, for
/// [`ShmSink`] as published (replay's answer cannot come back).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Sent {
    pub chunks: u64,
    pub samples: u64,
}

/// Why a sink could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum SinkError {
    #[error("no stream is open: call open first")]
    NotOpen,
    #[error("a stream is already open: finish it first")]
    AlreadyOpen,
    #[error("bad replay endpoint {endpoint:?}: {reason}")]
    Endpoint { endpoint: String, reason: String },
    #[error("cannot connect to replay at {endpoint}: {source}")]
    Connect { endpoint: String, source: tonic::transport::Error },
    /// Replay ended the stream: the status says why (layout mismatch,
    /// malformed chunk, ...); nothing of the refused message was stored.
    #[error("replay refused the stream: {0}")]
    Refused(tonic::Status),
    #[error("the background insert call failed: {0}")]
    Task(#[from] tokio::task::JoinError),
    #[error("this chunk cannot be sent over shared memory: {0}")]
    Layout(#[from] cusgail_proto::shm::ShmError),
    /// An iceoryx2 operation failed; the message says which and on what.
    #[error("shared memory: {0}")]
    Shm(String),
    #[error("no replay subscribes to the shared-memory service {service:?}; the message was not delivered")]
    NoSubscriber { service: String },
    #[error(
        "replay on the shared-memory service {service:?} died while this actor waited for room; the message was not delivered"
    )]
    ReplayDied { service: String },
    #[error("replay did not take the stream's last messages in before the actor's stop deadline; they were dropped")]
    Hurried,
}
