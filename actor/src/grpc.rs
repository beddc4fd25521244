//! The gRPC sink: one client-streaming `Replay/Insert` call per stream.

use crate::{SampleSink, Sent, SinkError};
use cusgail_proto::auth::Bearer;
use cusgail_proto::cusgail::v1::{
    InsertRequest, InsertResponse, StreamHeader, TrajectoryChunk, insert_request::Item, replay_client::ReplayClient,
};
use std::path::Path;
use std::time::Instant;
use tokio::runtime::{Handle, RuntimeFlavor};
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Status;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

/// Chunks queued for the call before `send` blocks. A few are enough to keep
/// the connection busy; more would only hide back-pressure from the actor.
const QUEUED_CHUNKS: usize = 4;

/// The open stream: a background task runs the call and reads chunks from
/// a bounded channel, so `send` blocks when replay (or the network) does.
struct Call {
    chunks: mpsc::Sender<InsertRequest>,
    task: JoinHandle<Result<InsertResponse, Status>>,
}

/// Streams chunks to replay over gRPC, from any host.
///
/// The runtime handed to [`GrpcSink::connect`] runs the connection and the
/// calls; the sink's methods block the calling thread, so call them from
/// the actor's step loop, not from inside that runtime's tasks.
pub struct GrpcSink {
    runtime: Handle,
    client: ReplayClient<InterceptedService<Channel, Bearer>>,
    call: Option<Call>,
    /// Set by [`SampleSink::hurry`]: no wait on replay past it.
    deadline: Option<Instant>,
    /// Set by [`GrpcSink::stopping_on`]: a send held back by replay gives
    /// up when it turns true.
    stop: Option<watch::Receiver<bool>>,
}

impl GrpcSink {
    /// Connects to replay at `endpoint` (e.g. `http://127.0.0.1:50051`, or
    /// `https://` trusting the CA certificate `tls_ca`) with bearer `token`.
    /// `runtime` must be multi-threaded: a current-thread runtime would not
    /// run the call while the sink blocks on it.
    pub fn connect(runtime: Handle, endpoint: &str, token: &str, tls_ca: Option<&Path>) -> Result<Self, SinkError> {
        let bad = |reason: String| SinkError::Endpoint { endpoint: endpoint.to_string(), reason };
        if runtime.runtime_flavor() == RuntimeFlavor::CurrentThread {
            return Err(bad("GrpcSink needs a multi-threaded tokio runtime".into()));
        }
        let bearer = Bearer::new(token).map_err(bad)?;
        let channel = cusgail_proto::tls::endpoint(endpoint, tls_ca).map_err(bad)?;
        let channel = runtime
            .block_on(channel.connect())
            .map_err(|source| SinkError::Connect { endpoint: endpoint.to_string(), source })?;
        tracing::debug!(endpoint, "connected to replay");
        Ok(Self {
            runtime,
            client: ReplayClient::with_interceptor(channel, bearer),
            call: None,
            deadline: None,
            stop: None,
        })
    }

    /// A send that replay holds back gives up ([`SinkError::Hurried`]) as
    /// soon as `stop` turns true, so that a stopping actor is not held up
    /// by a replay waiting for the learner.
    pub fn stopping_on(mut self, stop: watch::Receiver<bool>) -> Self {
        self.stop = Some(stop);
        self
    }

    /// Ends the call: waits for replay's answer (until the deadline, if hurried).
    fn end(&mut self, call: Call) -> Result<InsertResponse, SinkError> {
        drop(call.chunks); // closes the request stream
        let mut task = call.task;
        let answer = match self.deadline {
            None => self.runtime.block_on(&mut task),
            // The timer is made inside the runtime: it needs its clock.
            Some(deadline) => {
                match self.runtime.block_on(async { tokio::time::timeout_at(deadline.into(), &mut task).await }) {
                    Ok(answer) => answer,
                    Err(_) => {
                        task.abort();
                        return Err(SinkError::Hurried);
                    }
                }
            }
        };
        answer?.map_err(SinkError::Refused)
    }
}

impl SampleSink for GrpcSink {
    fn open(&mut self, header: &StreamHeader) -> Result<(), SinkError> {
        if self.call.is_some() {
            return Err(SinkError::AlreadyOpen);
        }
        let (chunks, queued) = mpsc::channel(QUEUED_CHUNKS);
        chunks.try_send(InsertRequest { item: Some(Item::Header(header.clone())) }).expect("a new channel has room");
        let mut client = self.client.clone();
        let task =
            self.runtime.spawn(async move { client.insert(ReceiverStream::new(queued)).await.map(|r| r.into_inner()) });
        self.call = Some(Call { chunks, task });
        Ok(())
    }

    fn send(&mut self, chunk: &TrajectoryChunk) -> Result<(), SinkError> {
        let call = self.call.as_ref().ok_or(SinkError::NotOpen)?;
        let request = InsertRequest { item: Some(Item::Chunk(chunk.clone())) };
        let queued = match (self.deadline, self.stop.clone()) {
            (None, None) => call.chunks.blocking_send(request).is_ok(),
            (None, Some(mut stop)) => self.runtime.block_on(async {
                tokio::select! {
                    sent = call.chunks.send(request) => Ok(sent.is_ok()),
                    _ = stop.wait_for(|stopping| *stopping) => Err(SinkError::Hurried),
                }
            })?,
            (Some(deadline), _) => {
                let send = async { tokio::time::timeout_at(deadline.into(), call.chunks.send(request)).await };
                self.runtime.block_on(send).map_err(|_| SinkError::Hurried)?.is_ok()
            }
        };
        if queued {
            return Ok(());
        }
        // The call has ended before its stream did: replay refused something.
        let call = self.call.take().expect("checked above");
        self.end(call)?;
        Err(SinkError::Refused(Status::aborted("replay ended the insert stream before it was finished")))
    }

    fn finish(&mut self) -> Result<Sent, SinkError> {
        let call = self.call.take().ok_or(SinkError::NotOpen)?;
        let response = self.end(call)?;
        Ok(Sent { chunks: response.chunks, samples: response.samples })
    }

    fn hurry(&mut self, deadline: Instant) {
        self.deadline = Some(deadline);
    }
}
