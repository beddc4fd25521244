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
}

/// Largest message the learner accepts from replay (a batch of samples).
const MAX_MESSAGE_BYTES: usize = 1 << 30;

/// A batch and the policy lag replay measured on it.
pub struct Batch {
    pub samples: TrajectoryChunk,
    pub policy_lag_mean: f64,
}

impl ReplayConnection {
    pub fn connect(runtime: Handle, endpoint: &str, token: &str) -> anyhow::Result<Self> {
        let bearer = Bearer::new(token).map_err(anyhow::Error::msg)?;
        let endpoint = endpoint.to_string();
        let channel = runtime.block_on(async {
            tonic::transport::Endpoint::from_shared(endpoint.clone())
                .map_err(|e| anyhow::anyhow!("bad replay endpoint {endpoint:?}: {e}"))?
                .tcp_nodelay(true)
                .connect()
                .await
                .map_err(|e| anyhow::anyhow!("cannot connect to replay at {endpoint}: {e}"))
        })?;
        let client = ReplayClient::with_interceptor(channel, bearer)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        Ok(Self { runtime, client })
    }

    /// The layout replay's tables hold (None while replay holds no data yet).
    pub fn layout(&self) -> anyhow::Result<Option<StreamHeader>> {
        let mut client = self.client.clone();
        let info = self.runtime.block_on(async move { client.info(InfoRequest {}).await })?.into_inner();
        Ok(info.layout)
    }

    /// One batch of `samples` from `table`, waiting up to `timeout` for it.
    pub fn sample(
        &self,
        layout: &StreamHeader,
        table: &str,
        samples: u32,
        timeout: std::time::Duration,
        policy_version: u64,
    ) -> Result<Batch, tonic::Status> {
        let request = SampleRequest {
            header: Some(StreamHeader { table: table.to_string(), sender: 0, ..layout.clone() }),
            batch_size: samples,
            batches: 1,
            timeout_ms: timeout.as_millis().min(u32::MAX as u128) as u32,
            policy_version,
        };
        let mut client = self.client.clone();
        self.runtime.block_on(async move {
            let mut stream = client.sample(request).await?.into_inner();
            let batch = stream.message().await?.ok_or_else(|| tonic::Status::unavailable("replay ended the stream"))?;
            Ok(Batch { samples: batch.samples.unwrap_or_default(), policy_lag_mean: batch.policy_lag_mean })
        })
    }
}
