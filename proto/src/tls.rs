//! Cusgail's gRPC connections: TLS (rustls, through tonic) for processes
//! on other hosts: a server presents a certificate and its key (PEM files),
//! a client trusts the CA certificate that signed it. The bearer token
//! ([`crate::auth`]) still travels, now inside the encrypted stream, and is
//! still checked. Without TLS a connection is plain HTTP/2, which is what
//! loopback and one host's private network use.
//!
//! A URL says which: `https://` needs a CA and `http://` refuses one, so a
//! TLS setting is never silently left unused. Clients ([`endpoint`]) and
//! servers ([`server`]) made here also ping each other ([`KEEPALIVE`]), so
//! that a connection a network cut broke is dropped and made anew.

use std::path::Path;
use std::time::Duration;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity, ServerTlsConfig};

fn read(path: &Path, what: &str) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("cannot read the {what} {}: {e}", path.display()))
}

/// A server's TLS from its `--tls-cert` and `--tls-key`: both or neither
/// (`None`: plain HTTP/2).
fn server_config(cert: Option<&Path>, key: Option<&Path>) -> Result<Option<ServerTlsConfig>, String> {
    match (cert, key) {
        (None, None) => Ok(None),
        (Some(cert), Some(key)) => {
            let identity =
                Identity::from_pem(read(cert, "TLS certificate")?, read(key, "TLS private key (--tls-key)")?);
            Ok(Some(ServerTlsConfig::new().identity(identity)))
        }
        (Some(_), None) => Err("--tls-cert needs --tls-key, the certificate's private key".into()),
        (None, Some(_)) => Err("--tls-key needs --tls-cert, the certificate it belongs to".into()),
    }
}

/// Every Cusgail server: [`KEEPALIVE`] pings to its clients (a client cut
/// off by the network lets go of its streams), and TLS with `cert` and
/// `key` when given (both or neither), the certificate file named if rustls
/// refuses it or its key (a key that is not PEM, a certificate that does
/// not parse).
pub fn server(cert: Option<&Path>, key: Option<&Path>) -> Result<tonic::transport::Server, String> {
    let tls = server_config(cert, key)?;
    let builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(KEEPALIVE.0))
        .http2_keepalive_timeout(Some(KEEPALIVE.1));
    match tls {
        None => Ok(builder),
        Some(config) => builder.tls_config(config).map_err(|e| {
            let cert = cert.map_or_else(String::new, |c| format!(" {}", c.display()));
            format!("the TLS certificate{cert} or its key is unusable: {}", chain(&e))
        }),
    }
}

/// How often a client pings its server on an HTTP/2 connection, and how
/// long it waits for the answer: a connection that a network cut broke is
/// noticed within their sum (without pings, a stream held open — an
/// actor's insert, a weights watch — would wait on it for TCP's
/// retransmission timeout, a quarter of an hour).
pub const KEEPALIVE: (Duration, Duration) = (Duration::from_secs(10), Duration::from_secs(10));

/// The endpoint of every Cusgail client for `url`: trusting the CA
/// certificate in `ca` for an `https://` URL, with [`KEEPALIVE`] pings and
/// a bounded connect.
pub fn endpoint(url: &str, ca: Option<&Path>) -> Result<Endpoint, String> {
    let endpoint = Endpoint::from_shared(url.to_string())
        .map_err(|e| format!("bad URL {url:?}: {e}"))?
        .connect_timeout(Duration::from_secs(10))
        .http2_keep_alive_interval(KEEPALIVE.0)
        .keep_alive_timeout(KEEPALIVE.1)
        .keep_alive_while_idle(true);
    let https = url.starts_with("https://");
    match (https, ca) {
        (false, None) => Ok(endpoint),
        (false, Some(ca)) => Err(format!(
            "{url} is plain http:// but the TLS CA {} is given: use https:// or drop --tls-ca",
            ca.display()
        )),
        (true, None) => {
            Err(format!("{url} is https://: give --tls-ca FILE, the CA certificate that signed the server's"))
        }
        (true, Some(ca)) => {
            let config = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read(ca, "TLS CA certificate")?));
            endpoint
                .tls_config(config)
                .map_err(|e| format!("TLS for {url} with the CA {}: {}", ca.display(), chain(&e)))
        }
    }
}

/// An error and its sources on one line: tonic's own message alone is only
/// "transport error", and the cause (an unknown issuer, a wrong name) is
/// what a user needs. A cause that says what its error said already (hyper's
/// DNS errors wrap one another: "dns error: dns error: ...") is said once.
pub fn chain(error: &dyn std::error::Error) -> String {
    let mut text = error.to_string();
    let mut source = error.source();
    while let Some(cause) = source {
        let said = cause.to_string();
        if !text.ends_with(&said) {
            text.push_str(": ");
            text.push_str(&said);
        }
        source = cause.source();
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_url_and_a_ca_must_agree() {
        assert!(endpoint("http://127.0.0.1:1", None).is_ok());
        let no_ca = endpoint("https://127.0.0.1:1", None).unwrap_err();
        assert!(no_ca.contains("--tls-ca"), "{no_ca}");
        let unused = endpoint("http://127.0.0.1:1", Some(Path::new("ca.pem"))).unwrap_err();
        assert!(unused.contains("ca.pem") && unused.contains("https://"), "{unused}");
        let missing = endpoint("https://127.0.0.1:1", Some(Path::new("/nonexistent/ca.pem"))).unwrap_err();
        assert!(missing.contains("/nonexistent/ca.pem"), "{missing}");
    }

    #[test]
    fn a_server_needs_both_its_certificate_and_key() {
        assert!(server_config(None, None).unwrap().is_none());
        assert!(server_config(Some(Path::new("c.pem")), None).unwrap_err().contains("--tls-key"));
        assert!(server_config(None, Some(Path::new("k.pem"))).unwrap_err().contains("--tls-cert"));
        let missing = server_config(Some(Path::new("/nonexistent/c.pem")), Some(Path::new("k.pem"))).unwrap_err();
        assert!(missing.contains("/nonexistent/c.pem"), "{missing}");
    }

    #[derive(Debug)]
    struct Wrapping(&'static str, Option<Box<Wrapping>>);

    impl std::fmt::Display for Wrapping {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str(self.0)
        }
    }

    impl std::error::Error for Wrapping {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            self.1.as_deref().map(|e| e as _)
        }
    }

    #[test]
    fn a_chain_says_each_cause_once() {
        let lookup = Wrapping("dns error", Some(Box::new(Wrapping("failed to lookup address", None))));
        let error = Wrapping("transport error", Some(Box::new(Wrapping("dns error", Some(Box::new(lookup))))));
        assert_eq!(chain(&error), "transport error: dns error: failed to lookup address");
    }
}
