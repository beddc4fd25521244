//! Process-level security checks: every RPC of every service that Cusgail's
//! servers serve refuses a call without the bearer token or with a wrong
//! one. The methods are enumerated from the contract's descriptors, so an
//! RPC added to a `.proto` file is checked without touching this test; a
//! service added to the contract fails the test until it is given a server
//! here.

mod common;

use cusgail_proto::prost::Message;
use cusgail_proto::prost_types::FileDescriptorSet;
use std::collections::BTreeMap;
use tonic::Code;
use tonic::codegen::http::uri::PathAndQuery;
use tonic::transport::Channel;

const TOKEN: &str = "security-test-token";

/// Which binary serves each service of the contract.
const SERVERS: [(&str, &str); 3] =
    [("cusgail.v1.Replay", "replay"), ("cusgail.v1.Weights", "learner"), ("cusgail.v1.Control", "learner")];

/// What every server serves besides the contract (not in its descriptors).
const STANDARD_METHODS: [&str; 4] = [
    "/grpc.health.v1.Health/Check",
    "/grpc.health.v1.Health/Watch",
    "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
    "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
];

/// `/package.Service/Method` of every RPC in the contract, by service.
fn contract_methods() -> BTreeMap<String, Vec<String>> {
    let set = FileDescriptorSet::decode(cusgail_proto::DESCRIPTORS).expect("the contract's descriptors decode");
    let mut methods = BTreeMap::new();
    for file in set.file {
        for service in &file.service {
            let name = format!("{}.{}", file.package(), service.name());
            let paths = service.method.iter().map(|m| format!("/{name}/{}", m.name())).collect();
            methods.insert(name, paths);
        }
    }
    methods
}

/// Calls `path` with an empty message (a client stream of one) and the
/// given authorization header; the answer's status code.
async fn call(address: &str, path: &str, authorization: Option<&str>) -> Code {
    let channel = Channel::from_shared(format!("http://{address}")).unwrap().connect().await.expect("connect");
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.unwrap();
    let mut request = tonic::Request::new(tonic::codegen::tokio_stream::iter(vec![()]));
    if let Some(value) = authorization {
        request.metadata_mut().insert("authorization", value.parse().unwrap());
    }
    let codec = tonic_prost::ProstCodec::<(), ()>::default();
    let path = PathAndQuery::try_from(path.to_string()).unwrap();
    match grpc.streaming(request, path, codec).await {
        Ok(response) => {
            let mut stream = response.into_inner();
            match stream.message().await {
                Ok(_) => Code::Ok,
                Err(status) => status.code(),
            }
        }
        Err(status) => status.code(),
    }
}

#[tokio::test]
async fn every_rpc_of_every_service_refuses_a_missing_or_wrong_token() {
    let dir = tempfile::tempdir().unwrap();
    let replay = common::start(common::binary("cusgail-replay"), &[], TOKEN);
    let out = dir.path().to_str().unwrap();
    let replay_url = format!("http://{}", replay.address);
    let learner =
        common::start(common::binary("cusgail-learner"), &["serve", "--replay", &replay_url, "--out", out], TOKEN);
    let address_of = |server: &str| if server == "replay" { &replay.address } else { &learner.address };

    let mut checked = 0;
    for (service, methods) in contract_methods() {
        let server = SERVERS
            .iter()
            .find(|(name, _)| *name == service)
            .unwrap_or_else(|| panic!("{service} is in the contract but has no server in this test"))
            .1;
        for path in methods {
            for authorization in [None, Some("Bearer wrong"), Some(TOKEN)] {
                let code = call(address_of(server), &path, authorization).await;
                assert_eq!(code, Code::Unauthenticated, "{path} on {server} with {authorization:?}");
            }
            checked += 1;
        }
    }
    for server in ["replay", "learner"] {
        for path in STANDARD_METHODS {
            for authorization in [None, Some("Bearer wrong")] {
                let code = call(address_of(server), path, authorization).await;
                assert_eq!(code, Code::Unauthenticated, "{path} on {server} with {authorization:?}");
            }
            checked += 1;
        }
    }
    assert!(checked >= 12, "the contract lost its services? {checked} methods checked");
    // The right token gets past the guard: the health check answers.
    let right = format!("Bearer {TOKEN}");
    assert_eq!(call(&replay.address, "/grpc.health.v1.Health/Check", Some(&right)).await, Code::Ok);
}

/// Connections that never authenticate cannot hold a server: beyond
/// `MAX_CONNECTIONS` they are closed as they come, and the rest within
/// `AUTH_TIMEOUT`; then a client with the token is served.
#[test]
fn connections_that_never_authenticate_are_capped_and_closed() {
    use cusgail_proto::connections::{AUTH_TIMEOUT, MAX_CONNECTIONS};
    use std::io::Read;
    use std::time::{Duration, Instant};
    raise_open_file_limit(2 * MAX_CONNECTIONS as u64);
    let replay = common::start(common::binary("cusgail-replay"), &[], TOKEN);
    let extra = 40;
    let mut idle: Vec<std::net::TcpStream> =
        (0..MAX_CONNECTIONS + extra).map(|_| std::net::TcpStream::connect(&replay.address).unwrap()).collect();
    let started = Instant::now();
    // When each connection was seen closed, polling all of them in rounds.
    let mut closed_at: Vec<Option<Duration>> = vec![None; idle.len()];
    for stream in &idle {
        stream.set_nonblocking(true).unwrap();
    }
    while closed_at.iter().any(Option::is_none) {
        assert!(started.elapsed() < AUTH_TIMEOUT + Duration::from_secs(20), "a connection stays open");
        for (stream, closed) in idle.iter_mut().zip(&mut closed_at).filter(|(_, c)| c.is_none()) {
            let mut buf = [0u8; 256];
            match stream.read(&mut buf) {
                Ok(0) => *closed = Some(started.elapsed()),
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                Err(_) => *closed = Some(started.elapsed()), // reset
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let closed_at: Vec<Duration> = closed_at.into_iter().flatten().collect();
    let at_once = closed_at.iter().filter(|t| **t < AUTH_TIMEOUT / 2).count();
    assert!(at_once >= extra, "{at_once} closed at once; at least the {extra} over the limit should be");
    assert!(at_once < MAX_CONNECTIONS, "the ones within the limit wait for their timeout");
    let health = std::process::Command::new(common::binary("cusgail"))
        .args(["health", &format!("http://{}", replay.address)])
        .env("CUSGAIL_TOKEN", TOKEN)
        .output()
        .unwrap();
    assert!(health.status.success(), "{}", String::from_utf8_lossy(&health.stderr));
}

/// Raises this process's soft limit on open files to at least `wanted`
/// (within the hard limit), for it and the servers it starts: a machine
/// whose default is low must not fail the test on the client's side.
fn raise_open_file_limit(wanted: u64) {
    let mut limit = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit and setrlimit only read and write the struct given.
    unsafe {
        assert_eq!(libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit), 0);
        if limit.rlim_cur < wanted {
            limit.rlim_cur = wanted.min(limit.rlim_max);
            assert_eq!(libc::setrlimit(libc::RLIMIT_NOFILE, &limit), 0);
        }
    }
    assert!(limit.rlim_cur >= wanted, "the hard limit on open files ({}) is below {wanted}", limit.rlim_max);
}
