//! The bearer token that guards every Cusgail service: where it comes from,
//! the server-side check, and the client-side interceptor that sends it
//! (`authorization: Bearer <token>` on every call).

use crate::connections::Connections;
use std::path::Path;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::{Request, Status};

/// Reads the token from a file or, if no file is given, from the
/// environment variable `CUSGAIL_TOKEN`, trimmed either way. Refused: an
/// empty token (every service must be guarded), one with a character that
/// is not visible ASCII (it could not travel in a gRPC header, or would be
/// a space the other end never sends), and a token file that anyone but its
/// owner may write (they could replace the token). A file that others may
/// read is accepted with a warning: in a container the service's user often
/// differs from the owner of a mounted secret.
pub fn load_token(file: Option<&Path>) -> Result<String, String> {
    let (token, source) = match file {
        Some(path) => {
            check_permissions(path)?;
            let text = std::fs::read_to_string(path)
                .map_err(|e| format!("cannot read the token file {}: {e}", path.display()))?;
            (text, format!("the token file {}", path.display()))
        }
        None => (
            std::env::var("CUSGAIL_TOKEN")
                .map_err(|_| "no token: pass --token-file or set CUSGAIL_TOKEN".to_string())?,
            "CUSGAIL_TOKEN".to_string(),
        ),
    };
    let token = token.trim();
    if token.is_empty() {
        return Err(format!("{source}: the token is empty"));
    }
    if let Some((at, c)) = token.char_indices().find(|(_, c)| !c.is_ascii_graphic()) {
        return Err(format!(
            "{source}: the token holds {c:?} at byte {at}; a token is visible ASCII without spaces (e.g. `openssl rand -hex 32`)"
        ));
    }
    Ok(token.to_string())
}

/// Refuses a token file writable by its group or others; warns when others
/// may read it.
#[cfg(unix)]
fn check_permissions(path: &Path) -> Result<(), String> {
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(path)
        .map_err(|e| format!("cannot read the token file {}: {e}", path.display()))?
        .permissions()
        .mode()
        & 0o777;
    if mode & 0o022 != 0 {
        return Err(format!(
            "the token file {} may be written by others (mode {mode:03o}); `chmod go-w` it",
            path.display()
        ));
    }
    if mode & 0o004 != 0 {
        tracing::warn!(path = %path.display(), mode = format!("{mode:03o}"), "the token file may be read by every user of this machine; `chmod o-r` it where the service runs as its owner");
    }
    Ok(())
}

#[cfg(not(unix))]
fn check_permissions(_: &Path) -> Result<(), String> {
    Ok(())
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
    /// The server's connections, told which ones authenticated.
    connections: Option<Connections>,
}

impl BearerToken {
    pub fn new(token: &str) -> Self {
        Self { expected: token.into(), connections: None }
    }

    /// The guard of a server that accepts through `connections`: a
    /// connection whose call it admits is no longer timed out.
    pub fn guarding(token: &str, connections: &Connections) -> Self {
        Self { expected: token.into(), connections: Some(connections.clone()) }
    }

    pub fn check<T>(&self, request: Request<T>) -> Result<Request<T>, Status> {
        let given = request
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match given {
            Some(token) if constant_time_eq(token.as_bytes(), self.expected.as_bytes()) => {
                if let (Some(connections), Some(peer)) = (&self.connections, request.remote_addr()) {
                    connections.authenticated(peer);
                }
                Ok(request)
            }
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

    /// A token file with `text` and `mode` in a fresh directory.
    fn token_file(name: &str, text: &str, mode: u32) -> std::path::PathBuf {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("cusgail-auth-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("token");
        std::fs::write(&path, text).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
        path
    }

    #[test]
    fn token_files_are_trimmed_and_checked() {
        assert_eq!(load_token(Some(&token_file("ok", "  s3cret\n", 0o600))).unwrap(), "s3cret");
        assert_eq!(load_token(Some(&token_file("readable", "s3cret", 0o644))).unwrap(), "s3cret");
        let writable = load_token(Some(&token_file("writable", "s3cret", 0o622))).unwrap_err();
        assert!(writable.contains("may be written by others (mode 622)"), "{writable}");
        let space = load_token(Some(&token_file("space", " \n", 0o600))).unwrap_err();
        assert!(space.contains("the token is empty"), "{space}");
        let inner = load_token(Some(&token_file("inner", "two words", 0o600))).unwrap_err();
        assert!(inner.contains("' ' at byte 3"), "{inner}");
        let control = load_token(Some(&token_file("control", "s3\u{7}cret", 0o600))).unwrap_err();
        assert!(control.contains("at byte 2"), "{control}");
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
