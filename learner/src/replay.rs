//! The learner's client of the replay service: the table layout, and
//! blocking batch sampling for the training thread (the calls run on the
//! process's tokio runtime; the training thread waits for them).

use cusgail_proto::auth::Bearer;
use cusgail_proto::cusgail::v1::{
    InfoRequest, SampleRequest, StreamHeader, TrajectoryChunk, replay_client::ReplayClient,
};
use tokio::runtime::Handle;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

type Client = ReplayClient<InterceptedService<Channel, Bearer>>;

pub struct ReplayConnection {
    runtime: Handle,
    client: Client,
    /// `Sample` through the whole-column codec (the generated client's
    /// prost codec decodes a float at a time).
    sampler: tonic::client::Grpc<InterceptedService<Channel, Bearer>>,
}

/// Largest message the learner accepts from replay (a batch of samples).
const MAX_MESSAGE_BYTES: usize = 1 << 30;

/// A batch and the policy lag replay measured on it.
pub struct Batch {
    pub samples: TrajectoryChunk,
    pub policy_lag_mean: f64,
}

impl ReplayConnection {
    /// Connects to replay at `endpoint` (its TLS, if any, already set:
    /// `cusgail_proto::tls::endpoint`).
    pub fn connect(runtime: Handle, endpoint: &tonic::transport::Endpoint, token: &str) -> anyhow::Result<Self> {
        let bearer = Bearer::new(token).map_err(anyhow::Error::msg)?;
        let channel =
            runtime.block_on(async {
                let uri = endpoint.uri().to_string();
                endpoint.clone().tcp_nodelay(true).connect().await.map_err(|e| {
                    anyhow::anyhow!("cannot connect to replay at {uri}: {}", cusgail_proto::tls::chain(&e))
                })
            })?;
        let sampler = tonic::client::Grpc::new(InterceptedService::new(channel.clone(), bearer.clone()))
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let client = ReplayClient::with_interceptor(channel, bearer)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        Ok(Self { runtime, client, sampler })
    }

    /// The layout replay's tables hold (None while replay holds no data yet).
    pub fn layout(&self) -> anyhow::Result<Option<StreamHeader>> {
        let mut client = self.client.clone();
        let info = self.runtime.block_on(async move { client.info(InfoRequest {}).await })?.into_inner();
        Ok(info.layout)
    }

    /// One batch of `samples` from `table`, replay waiting up to `timeout`
    /// for it, fetched on the runtime while the caller goes on (the
    /// learner's update); [`PendingBatch::wait`] takes it.
    pub fn sample_ahead(
        &self,
        layout: &StreamHeader,
        table: &str,
        samples: u32,
        synthesized_share: Option<f64>,
        timeout: std::time::Duration,
        policy_version: u64,
    ) -> PendingBatch {
        let request = SampleRequest {
            header: Some(StreamHeader { table: table.to_string(), sender: 0, ..layout.clone() }),
            batch_size: samples,
            batches: 1,
            timeout_ms: timeout.as_millis().min(u32::MAX as u128) as u32,
            policy_version,
            synthesized_share,
        };
        PendingBatch { runtime: self.runtime.clone(), task: self.runtime.spawn(self.fetch(request)) }
    }

    fn fetch(&self, request: SampleRequest) -> impl Future<Output = Result<Batch, tonic::Status>> + Send + 'static {
        let mut sampler = self.sampler.clone();
        let fetch = async move {
            sampler.ready().await.map_err(|e| tonic::Status::unavailable(format!("replay: {e}")))?;
            let path = tonic::codegen::http::uri::PathAndQuery::from_static("/cusgail.v1.Replay/Sample");
            let mut stream = sampler
                .server_streaming(tonic::Request::new(request), path, cusgail_proto::sample_codec::SampleClientCodec)
                .await?
                .into_inner();
            let batch = stream.message().await?.ok_or_else(|| tonic::Status::unavailable("replay ended the stream"))?;
            Ok(Batch { samples: batch.samples.unwrap_or_default(), policy_lag_mean: batch.policy_lag_mean })
        };
        async move { fetch.await.map_err(connection_status) }
    }
}

/// A batch on its way ([`ReplayConnection::sample_ahead`]).
pub struct PendingBatch {
    runtime: Handle,
    task: tokio::task::JoinHandle<Result<Batch, tonic::Status>>,
}

impl PendingBatch {
    /// Waits for the batch; errors as replay or the connection gave them.
    pub fn wait(self) -> Result<Batch, tonic::Status> {
        let fetched = self.runtime.block_on(self.task);
        fetched.map_err(|e| tonic::Status::internal(format!("fetching a batch ahead: {e}")))?
    }
}

/// `status`, as Unavailable where the connection to replay broke.
fn connection_status(status: tonic::Status) -> tonic::Status {
    if connection_lost(&status) {
        tonic::Status::unavailable(format!("the connection to replay broke: {}", status.message()))
    } else {
        status
    }
}

/// Whether `status` reports the connection to replay breaking (replay
/// crashed or restarted mid-call) rather than an answer replay sent. tonic
/// reports a connection reset while a response is awaited as code Unknown,
/// with the transport's error, ending in an I/O error, as its source; a
/// status replay sent has no source.
fn connection_lost(status: &tonic::Status) -> bool {
    if status.code() == tonic::Code::Unavailable {
        return true;
    }
    let mut source = std::error::Error::source(status);
    while let Some(error) = source {
        if error.is::<std::io::Error>()
            || error.downcast_ref::<h2::Error>().is_some_and(|h2| h2.is_io() || h2.is_go_away())
        {
            return true;
        }
        source = error.source();
    }
    false
}

#[cfg(test)]
mod tests {
    use super::connection_lost;

    /// An error wrapping an I/O error, as hyper's wraps the socket's.
    #[derive(Debug)]
    struct Transport(std::io::Error);

    impl std::fmt::Display for Transport {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("transport error")
        }
    }

    impl std::error::Error for Transport {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            Some(&self.0)
        }
    }

    #[test]
    fn a_reset_connection_is_lost_but_an_answer_from_replay_is_not() {
        let reset = std::io::Error::from(std::io::ErrorKind::ConnectionReset);
        let status = tonic::Status::from_error(Box::new(Transport(reset)));
        assert_eq!(status.code(), tonic::Code::Unknown, "as tonic reports a reset mid-call");
        assert!(connection_lost(&status));
        assert!(connection_lost(&tonic::Status::unavailable("connecting")));
        assert!(!connection_lost(&tonic::Status::unknown("replay panicked")));
        assert!(!connection_lost(&tonic::Status::invalid_argument("layout differs")));
    }
}
