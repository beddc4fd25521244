//! The gRPC replay service over the tables: schema handshakes, guard rails,
//! back-pressure from the rate limiter, blocking sampling with deadlines.
//!
//! Opening a stream ([`ReplayService::open_stream`]) and inserting a chunk
//! ([`ReplayService::insert_chunk`]) are the one ingest path: the gRPC
//! `Insert` and the shared-memory subscriber ([`crate::shm`]) both call
//! them, so both transports check, refuse, count and wait identically.

use crate::backoff::RefusalBackoff;
use crate::state::{LayoutError, State, Table};
use crate::store::ChunkError;
use crate::tables::Lag;
use cusgail_proto::cusgail::v1::{
    self as pb, InsertRequest, InsertResponse, SampleBatch, SampleRequest, StreamHeader, TableInfo, TrajectoryChunk,
    insert_request::Item, replay_server::Replay,
};
use std::pin::pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{Notify, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

/// Refuses a stream whose layout differs from the table's.
fn check_header(expected: &StreamHeader, got: &StreamHeader) -> Result<(), Status> {
    static NO_SCHEMA: pb::ObservationSchema =
        pb::ObservationSchema { hash: 0, history_frames: 0, features: Vec::new() };
    fn schema(h: &StreamHeader) -> &pb::ObservationSchema {
        h.schema.as_ref().unwrap_or(&NO_SCHEMA)
    }
    let describe = |h: &StreamHeader| {
        let s = schema(h);
        format!(
            "schema {:016x} ({} features × {} frames), action width {}",
            s.hash,
            s.features.len(),
            s.history_frames,
            h.action_width
        )
    };
    let (e, g) = (schema(expected), schema(got));
    let same = e.hash == g.hash
        && e.history_frames == g.history_frames
        && e.features.len() == g.features.len()
        && expected.action_width == got.action_width;
    if same {
        Ok(())
    } else {
        Err(Status::failed_precondition(format!(
            "layout mismatch: replay holds {}, the stream sends {}",
            describe(expected),
            describe(got)
        )))
    }
}

/// Whether an insert stream ended in a refusal: `replay.proto` answers each
/// with one of these codes (a wrong layout, a malformed or an oversized
/// message); the others are a stream broken off or replay stopping.
fn is_refusal(status: &Status) -> bool {
    matches!(
        status.code(),
        tonic::Code::FailedPrecondition | tonic::Code::InvalidArgument | tonic::Code::ResourceExhausted
    )
}

fn chunk_status(index: u64, e: ChunkError) -> Status {
    let message = format!("chunk {index}: {e}; nothing of it was stored");
    match e {
        ChunkError::TooLarge { .. } => Status::resource_exhausted(message),
        _ => Status::invalid_argument(message),
    }
}

/// Inserts/samples counted at the last `Info`, for rates.
#[derive(Clone, Copy)]
struct Snapshot {
    at: Instant,
    counts: [(u64, u64); 3],
}

#[derive(Clone)]
pub struct ReplayService {
    state: Arc<Mutex<State>>,
    checkpoint_dir: Option<Arc<std::path::Path>>,
    inserted: Arc<Notify>,
    sampled: Arc<Notify>,
    snapshot: Arc<Mutex<Snapshot>>,
    /// Messages refused since start, any transport (`InfoResponse.refused`).
    refused: Arc<AtomicU64>,
    /// gRPC connections whose insert streams were refused, slowed.
    backoff: RefusalBackoff,
    /// Failed checkpoints since start, and the last one's error.
    checkpoint_failures: Arc<Mutex<(u64, String)>>,
    /// Set when the process stops: open insert and sample streams end, so
    /// that the server's graceful shutdown does not wait on its clients.
    closing: tokio::sync::watch::Sender<bool>,
}

impl ReplayService {
    pub fn new(state: State, checkpoint_dir: Option<&std::path::Path>) -> Self {
        Self {
            state: Arc::new(Mutex::new(state)),
            checkpoint_dir: checkpoint_dir.map(Into::into),
            inserted: Arc::new(Notify::new()),
            sampled: Arc::new(Notify::new()),
            snapshot: Arc::new(Mutex::new(Snapshot { at: Instant::now(), counts: [(0, 0); 3] })),
            refused: Arc::new(AtomicU64::new(0)),
            backoff: RefusalBackoff::default(),
            checkpoint_failures: Arc::default(),
            closing: tokio::sync::watch::Sender::new(false),
        }
    }

    /// Ends every open stream with UNAVAILABLE (what an insert stream sent
    /// before stays stored) and refuses new ones.
    pub fn close_streams(&self) {
        self.closing.send_replace(true);
    }

    /// Resolves once [`Self::close_streams`] was called.
    async fn closed(&self) -> Status {
        let mut closing = self.closing.subscribe();
        let _ = closing.wait_for(|closing| *closing).await;
        Status::unavailable("replay is stopping")
    }

    pub fn state(&self) -> &Arc<Mutex<State>> {
        &self.state
    }

    /// Whether replay holds anything to checkpoint (its layout is known).
    pub fn holds_data(&self) -> bool {
        self.lock().header.is_some()
    }

    /// Writes a checkpoint now (the tables are copied under the lock and
    /// written without it). A failure is logged and counted for `Info`;
    /// the previous checkpoints stay as they were.
    pub async fn checkpoint_now(&self) -> Result<pb::CheckpointResponse, Status> {
        let dir = self
            .checkpoint_dir
            .clone()
            .ok_or_else(|| Status::failed_precondition("no checkpoint_dir is configured"))?;
        let snapshot = crate::checkpoint::Snapshot::of(&self.lock());
        let written = tokio::task::spawn_blocking(move || crate::checkpoint::write(&snapshot, &dir))
            .await
            .map_err(|e| Status::internal(format!("checkpoint task failed: {e}")))?;
        written.map_err(|error| {
            tracing::error!(%error, "checkpoint failed; the previous ones are kept");
            let mut failures = self.checkpoint_failures.lock().unwrap_or_else(|p| p.into_inner());
            *failures = (failures.0 + 1, error.to_string());
            Status::internal(error.to_string())
        })
    }

    /// The chunks of one insert stream, after its header.
    async fn insert_stream(&self, mut stream: Streaming<InsertRequest>) -> Result<InsertResponse, Status> {
        let header = match self.received(stream.message().await, 0)? {
            Some(InsertRequest { item: Some(Item::Header(h)) }) => h,
            _ => return Err(self.refuse(Status::invalid_argument("an insert stream must open with a StreamHeader"))),
        };
        let table = self.open_stream(&header)?;
        let mut response = InsertResponse::default();
        while let Some(message) = self.received(stream.message().await, response.chunks + 1)? {
            let chunk = match message.item {
                Some(Item::Chunk(c)) => c,
                _ => {
                    let index = response.chunks + 1;
                    return Err(
                        self.refuse(Status::invalid_argument(format!("message {index} of the stream is not a chunk")))
                    );
                }
            };
            self.insert_chunk(table, response.chunks, &chunk).await?;
            response.chunks += 1;
            response.samples += chunk.samples as u64;
        }
        Ok(response)
    }

    /// Message `index` of an insert stream as tonic delivered it. One larger
    /// than `max_message_bytes` (tonic: OUT_OF_RANGE) or one that does not
    /// decode (tonic: INTERNAL without an HTTP/2 cause) is a refusal, counted
    /// and answered RESOURCE_EXHAUSTED / INVALID_ARGUMENT as `replay.proto`
    /// says; a stream the client broke off passes on as it came.
    fn received<T>(&self, message: Result<Option<T>, Status>, index: u64) -> Result<Option<T>, Status> {
        message.map_err(|status| {
            let what = format!("message {index} of the stream: {}; nothing of it was stored", status.message());
            match status.code() {
                tonic::Code::OutOfRange => self.refuse(Status::resource_exhausted(what)),
                tonic::Code::Internal if std::error::Error::source(&status).is_none() => {
                    self.refuse(Status::invalid_argument(what))
                }
                _ => status,
            }
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Counts a message refused (nothing of it stored).
    pub(crate) fn count_refusal(&self) {
        self.refused.fetch_add(1, Ordering::Relaxed);
    }

    /// Counts a refused message and passes its error on.
    fn refuse<E>(&self, error: E) -> E {
        self.count_refusal();
        error
    }

    /// Opens an insert stream: checks the table and the header against (or
    /// adopts it as) the layout, and returns the table to insert into.
    pub fn open_stream(&self, header: &StreamHeader) -> Result<Table, Status> {
        let table = table_of(header, &[Table::Rollout, Table::Generated]).map_err(|e| self.refuse(e))?;
        self.handshake(header).map_err(|e| self.refuse(e))?;
        Ok(table)
    }

    /// Checks an opening header against (or adopts it as) the layout.
    fn handshake(&self, header: &StreamHeader) -> Result<(), Status> {
        let mut state = self.lock();
        match &state.header {
            Some(expected) => check_header(expected, header),
            None => state.adopt(header).map_err(|e| match e {
                LayoutError::TooLarge { .. } => Status::resource_exhausted(e.to_string()),
                _ => Status::invalid_argument(e.to_string()),
            }),
        }
    }

    /// Inserts chunk `index` of a stream into `table` (as returned by
    /// [`Self::open_stream`]), waiting while the rate limiter says so.
    pub async fn insert_chunk(&self, table: Table, index: u64, chunk: &TrajectoryChunk) -> Result<(), Status> {
        loop {
            let mut wake = pin!(self.sampled.notified());
            wake.as_mut().enable();
            {
                let mut state = self.lock();
                let result = match table {
                    Table::Rollout => {
                        let rollout = state.rollout.as_mut().expect("tables exist after the handshake");
                        if !rollout.may_insert(chunk.samples as u64) { None } else { Some(rollout.insert(chunk)) }
                    }
                    Table::Generated => {
                        Some(state.generated.as_mut().expect("tables exist after the handshake").insert(chunk))
                    }
                    Table::Expert => unreachable!("open_stream refuses inserts into the expert table"),
                };
                if let Some(result) = result {
                    result.map_err(|e| self.refuse(chunk_status(index, e)))?;
                    self.inserted.notify_waiters();
                    return Ok(());
                }
            }
            wake.await;
        }
    }

    /// One batch from `table`, waiting up to `timeout` for enough samples.
    async fn next_batch(
        &self,
        table: Table,
        n: usize,
        version: u64,
        synthesized_share: Option<f64>,
        timeout: Duration,
    ) -> Result<SampleBatch, Status> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let mut wake = pin!(self.inserted.notified());
            wake.as_mut().enable();
            {
                let mut state = self.lock();
                let state = &mut *state;
                let found = match table {
                    Table::Expert => match &state.expert {
                        Some(expert) => {
                            let batch = expert
                                .sample(n, synthesized_share, &mut state.rng)
                                .map_err(|e| Status::failed_precondition(e.to_string()))?;
                            state.expert_sampled += n as u64;
                            batch.map(|s| (s, None))
                        }
                        None => return Err(Status::failed_precondition("no expert data is loaded")),
                    },
                    Table::Rollout => {
                        let taken = state.rollout.as_mut().and_then(|r| r.take(n, version));
                        // Even a failed take drops stale samples, which makes
                        // room: inserts held back by the rate limiter re-check.
                        self.sampled.notify_waiters();
                        taken.map(|(s, lag)| (s, Some(lag)))
                    }
                    Table::Generated => {
                        state.generated.as_mut().and_then(|g| g.sample(n, &mut state.rng)).map(|s| (s, None))
                    }
                };
                if let Some((samples, lag)) = found {
                    let lag = lag.unwrap_or(Lag::NONE);
                    state.lag = state.lag.merge(lag);
                    self.sampled.notify_waiters();
                    return Ok(SampleBatch {
                        samples: Some(samples),
                        policy_lag_min: lag.min_or_zero(),
                        policy_lag_max: lag.max,
                        policy_lag_mean: lag.mean(),
                    });
                }
            }
            if tokio::time::timeout_at(deadline, wake).await.is_err() {
                return Err(Status::deadline_exceeded(format!(
                    "no batch of {n} from `{}` within {} ms",
                    table.name(),
                    timeout.as_millis()
                )));
            }
        }
    }
}

/// The table a header names, parsed once at the edge.
fn table_of(header: &StreamHeader, allowed: &[Table]) -> Result<Table, Status> {
    Table::parse(&header.table, allowed).map_err(Status::invalid_argument)
}

#[tonic::async_trait]
impl Replay for ReplayService {
    async fn insert(&self, request: Request<Streaming<InsertRequest>>) -> Result<Response<InsertResponse>, Status> {
        let peer = request.remote_addr();
        let turn = peer.map_or(Duration::ZERO, |peer| self.backoff.turn(peer, Instant::now()));
        let inserted = tokio::select! {
            inserted = async {
                tokio::time::sleep(turn).await;
                self.insert_stream(request.into_inner()).await
            } => inserted,
            closed = self.closed() => Err(closed),
        };
        if let Some(peer) = peer {
            match &inserted {
                Ok(_) => self.backoff.accepted(peer),
                Err(status) if is_refusal(status) => self.backoff.refused(peer, Instant::now()),
                Err(_) => {}
            }
        }
        inserted.map(Response::new)
    }

    type SampleStream = ReceiverStream<Result<SampleBatch, Status>>;

    async fn sample(&self, request: Request<SampleRequest>) -> Result<Response<Self::SampleStream>, Status> {
        let request = request.into_inner();
        let header =
            request.header.clone().ok_or_else(|| Status::invalid_argument("a sample request needs a StreamHeader"))?;
        let table = table_of(&header, &Table::ALL)?;
        {
            let state = self.lock();
            let expected =
                state.header.as_ref().ok_or_else(|| Status::failed_precondition("replay holds no data yet"))?;
            check_header(expected, &header)?;
        }
        if request.batch_size == 0 || request.batch_size > crate::store::MAX_CHUNK_SAMPLES {
            return Err(Status::invalid_argument(format!(
                "batch_size must be 1..={}",
                crate::store::MAX_CHUNK_SAMPLES
            )));
        }
        if request.synthesized_share.is_some() && table != Table::Expert {
            return Err(Status::invalid_argument("synthesized_share applies to the expert table only"));
        }
        let timeout = Duration::from_millis(if request.timeout_ms == 0 { 10_000 } else { request.timeout_ms as u64 });
        let (tx, rx) = mpsc::channel(2);
        let service = self.clone();
        tokio::spawn(async move {
            let mut sent = 0u32;
            while request.batches == 0 || sent < request.batches {
                let batch = tokio::select! {
                    batch = service.next_batch(
                        table,
                        request.batch_size as usize,
                        request.policy_version,
                        request.synthesized_share,
                        timeout,
                    ) => batch,
                    closed = service.closed() => Err(closed),
                };
                let failed = batch.is_err();
                if tx.send(batch).await.is_err() || failed {
                    break;
                }
                sent += 1;
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn info(&self, _: Request<pb::InfoRequest>) -> Result<Response<pb::InfoResponse>, Status> {
        let state = self.lock();
        let counts = state.counts();
        let mut snapshot = self.snapshot.lock().unwrap_or_else(|p| p.into_inner());
        let elapsed = snapshot.at.elapsed().as_secs_f64().max(1e-9);
        // (inserts/s, samples/s) of `table` since the last Info.
        let rate = |table: Table| {
            let (now, before) = (counts[table as usize], snapshot.counts[table as usize]);
            ((now.0 - before.0) as f64 / elapsed, (now.1 - before.1) as f64 / elapsed)
        };
        let lag = state.lag;
        let mut tables = Vec::new();
        if let Some(e) = &state.expert {
            tables.push(TableInfo {
                name: Table::Expert.name().into(),
                size: e.len() as u64,
                capacity: e.len() as u64,
                inserted: e.len() as u64,
                sampled: state.expert_sampled,
                samples_per_second: rate(Table::Expert).1,
                ..Default::default()
            });
        }
        if let Some(r) = &state.rollout {
            let (ins, smp) = rate(Table::Rollout);
            tables.push(TableInfo {
                name: Table::Rollout.name().into(),
                size: r.len() as u64,
                capacity: state.config.rollout_capacity as u64,
                inserted: r.inserts,
                sampled: r.samples,
                inserts_per_second: ins,
                samples_per_second: smp,
                policy_lag_min: lag.min_or_zero(),
                policy_lag_max: lag.max,
                policy_lag_mean: lag.mean(),
                dropped_stale: r.dropped_stale,
            });
        }
        if let Some(g) = &state.generated {
            let (ins, smp) = rate(Table::Generated);
            tables.push(TableInfo {
                name: Table::Generated.name().into(),
                size: g.len() as u64,
                capacity: state.config.generated_capacity as u64,
                inserted: g.inserts,
                sampled: g.samples,
                inserts_per_second: ins,
                samples_per_second: smp,
                ..Default::default()
            });
        }
        *snapshot = Snapshot { at: Instant::now(), counts };
        let refused = self.refused.load(Ordering::Relaxed);
        let (checkpoint_failures, last_checkpoint_error) =
            self.checkpoint_failures.lock().unwrap_or_else(|p| p.into_inner()).clone();
        Ok(Response::new(pb::InfoResponse {
            layout: state.header.clone(),
            tables,
            refused,
            checkpoint_failures,
            last_checkpoint_error,
        }))
    }

    async fn checkpoint(&self, _: Request<pb::CheckpointRequest>) -> Result<Response<pb::CheckpointResponse>, Status> {
        self.checkpoint_now().await.map(Response::new)
    }
}
