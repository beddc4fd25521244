//! Replay's `Replay` gRPC service as it is served: `Sample` answered
//! through [`SampleServerCodec`] (a batch's float columns written as whole
//! slices), every other method by the generated server. The bearer token
//! check wraps the whole of it, like every other service.

use std::convert::Infallible;
use std::sync::Arc;
use std::task::{Context, Poll};

use cusgail_proto::cusgail::v1::replay_server::{Replay, ReplayServer};
use cusgail_proto::cusgail::v1::{SampleBatch, SampleRequest};
use cusgail_proto::sample_codec::SampleServerCodec;
use tonic::body::Body;
use tonic::codegen::{BoxFuture, Service, http};
use tonic::server::NamedService;

const SAMPLE_PATH: &str = "/cusgail.v1.Replay/Sample";

pub struct ReplayRoutes<T: Replay> {
    generated: ReplayServer<T>,
    service: Arc<T>,
    max_message_bytes: usize,
}

impl<T: Replay> Clone for ReplayRoutes<T> {
    fn clone(&self) -> Self {
        Self {
            generated: self.generated.clone(),
            service: self.service.clone(),
            max_message_bytes: self.max_message_bytes,
        }
    }
}

impl<T: Replay> ReplayRoutes<T> {
    /// `service` behind every method; no message above `max_message_bytes` either way.
    pub fn new(service: T, max_message_bytes: usize) -> Self {
        let service = Arc::new(service);
        let generated = ReplayServer::from_arc(service.clone())
            .max_decoding_message_size(max_message_bytes)
            .max_encoding_message_size(max_message_bytes);
        Self { generated, service, max_message_bytes }
    }
}

impl<T: Replay> NamedService for ReplayRoutes<T> {
    const NAME: &'static str = <ReplayServer<T> as NamedService>::NAME;
}

impl<T: Replay> Service<http::Request<Body>> for ReplayRoutes<T> {
    type Response = http::Response<Body>;
    type Error = Infallible;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, _: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, request: http::Request<Body>) -> Self::Future {
        if request.uri().path() != SAMPLE_PATH {
            return self.generated.call(request);
        }
        let (method, max) = (SampleMethod(self.service.clone()), self.max_message_bytes);
        Box::pin(async move {
            let mut grpc =
                tonic::server::Grpc::new(SampleServerCodec).apply_max_message_size_config(Some(max), Some(max));
            Ok(grpc.server_streaming(method, request).await)
        })
    }
}

struct SampleMethod<T>(Arc<T>);

impl<T: Replay> tonic::server::ServerStreamingService<SampleRequest> for SampleMethod<T> {
    type Response = SampleBatch;
    type ResponseStream = T::SampleStream;
    type Future = BoxFuture<tonic::Response<Self::ResponseStream>, tonic::Status>;

    fn call(&mut self, request: tonic::Request<SampleRequest>) -> Self::Future {
        let service = self.0.clone();
        Box::pin(async move { service.sample(request).await })
    }
}
