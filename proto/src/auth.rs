//! The bearer token that guards every Cusgail service: where it comes from,
//! the server-side check, and the client-side interceptor that sends it
//! (`authorization: Bearer <token>` on every call).

use std::path::Path;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::{Request, Status};

/// Reads the token from a file (trimmed) or, if no file is given, from the
/// environment variable `CUSGAIL_TOKEN`. An empty token is refused: every
/// service must be guarded.
pub fn load_token(file: Option<&Path>) -> Result<String, String> {
    let token = match file {
        Some(path) => std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read the token file {}: {e}", path.display()))?
            .trim()
            .to_string(),
        None => std::env::var("CUSGAIL_TOKEN")
            .map_err(|_| "no token: pass --token-file or set CUSGAIL_TOKEN".to_string())?,
    };
    if token.is_empty() {
        return Err("the token is empty".into());
    }
    Ok(token)
}

/// Client side: adds `authorization: Bearer <token>` to every request.
#[derive(Clone)]
pub struct Bearer(MetadataValue<Ascii>);

impl Bearer {
    pub fn new(token: &str) -> Result<Self, String> {
        format!("Bearer {token}").parse().map(Self).map_err(|_| "the token is not valid in a gRPC header".to_string())
    }
}

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        request.metadata_mut().insert("authorization", self.0.clone());
        Ok(request)
    }
}

/// A tonic interceptor that admits requests carrying `authorization: Bearer <token>`.
#[derive(Clone)]
pub struct BearerToken {
    expected: std::sync::Arc<str>,
}

impl BearerToken {
    pub fn new(token: &str) -> Self {
        Self { expected: token.into() }
    }

    pub fn check<T>(&self, request: Request<T>) -> Result<Request<T>, Status> {
        let given = request
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match given {
            Some(token) if constant_time_eq(token.as_bytes(), self.expected.as_bytes()) => Ok(request),
            Some(_) => Err(Status::unauthenticated("wrong bearer token")),
            None => Err(Status::unauthenticated("missing `authorization: Bearer <token>` metadata")),
        }
    }
}

/// Compares without an early exit, so timing does not reveal the token.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(header: Option<&str>) -> Request<()> {
        let mut r = Request::new(());
        if let Some(h) = header {
            r.metadata_mut().insert("authorization", h.parse().unwrap());
        }
        r
    }

    #[test]
    fn only_the_right_token_passes() {
        let guard = BearerToken::new("s3cret");
        assert!(guard.check(request(Some("Bearer s3cret"))).is_ok());
        assert_eq!(guard.check(request(Some("Bearer nope"))).unwrap_err().code(), tonic::Code::Unauthenticated);
        assert_eq!(guard.check(request(Some("s3cret"))).unwrap_err().code(), tonic::Code::Unauthenticated);
        assert_eq!(guard.check(request(None)).unwrap_err().code(), tonic::Code::Unauthenticated);
    }
}
