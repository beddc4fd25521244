//! The limits on the connections a server holds, so that clients that
//! connect and never authenticate cannot take its file descriptors from
//! real ones: at most [`MAX_CONNECTIONS`] open at once (one more is closed
//! as it is accepted), and a connection that has made no call with the
//! right bearer token within [`AUTH_TIMEOUT`] is closed. Every server
//! accepts through [`Connections::incoming`], and its [`BearerToken`]
//! (`crate::auth`) tells [`Connections`] which connections authenticated.
//!
//! [`BearerToken`]: crate::auth::BearerToken

use std::collections::HashMap;
use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio_stream::{Stream, StreamExt};
use tonic::transport::server::{Connected, TcpConnectInfo};

/// Connections one server holds at most.
pub const MAX_CONNECTIONS: usize = 512;

/// Time a new connection has to make its first authenticated call.
pub const AUTH_TIMEOUT: Duration = Duration::from_secs(10);

/// The open connections of one server and which of them have yet to
/// authenticate.
#[derive(Clone, Default)]
pub struct Connections {
    open: Arc<AtomicUsize>,
    /// Connections not yet authenticated, by peer address: the flag their
    /// [`Guarded`] stream reads.
    unauthenticated: Arc<Mutex<HashMap<SocketAddr, Arc<AtomicBool>>>>,
}

impl Connections {
    /// The connections `listener` accepts, within the limits (Nagle's
    /// algorithm off: left on, it held back HTTP/2 window updates and gRPC
    /// inserts ran several times slower on loopback).
    pub fn incoming(&self, listener: TcpListener) -> impl Stream<Item = io::Result<Guarded>> + use<> {
        let connections = self.clone();
        tokio_stream::wrappers::TcpListenerStream::new(listener).filter_map(move |accepted| match accepted {
            Ok(stream) => connections.admit(stream).map(Ok),
            Err(e) => Some(Err(e)),
        })
    }

    /// Wraps an accepted connection, or closes it when the server holds
    /// [`MAX_CONNECTIONS`] already.
    fn admit(&self, stream: TcpStream) -> Option<Guarded> {
        let peer = stream.peer_addr().ok()?;
        if self.open.fetch_add(1, Ordering::AcqRel) >= MAX_CONNECTIONS {
            self.open.fetch_sub(1, Ordering::AcqRel);
            tracing::warn!(%peer, limit = MAX_CONNECTIONS, "refused a connection: the server holds its limit of connections");
            return None;
        }
        let _ = stream.set_nodelay(true);
        let authenticated = Arc::new(AtomicBool::new(false));
        self.lock().insert(peer, authenticated.clone());
        Some(Guarded {
            stream,
            authenticated,
            deadline: Box::pin(tokio::time::sleep(AUTH_TIMEOUT)),
            _open: Open { connections: self.clone(), peer },
        })
    }

    /// Marks the connection from `peer` as authenticated (the bearer token
    /// admitted a call on it).
    pub fn authenticated(&self, peer: SocketAddr) {
        if let Some(flag) = self.lock().remove(&peer) {
            flag.store(true, Ordering::Release);
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<SocketAddr, Arc<AtomicBool>>> {
        self.unauthenticated.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

/// Counts a connection as open until it is dropped.
struct Open {
    connections: Connections,
    peer: SocketAddr,
}

impl Drop for Open {
    fn drop(&mut self) {
        self.connections.lock().remove(&self.peer);
        self.connections.open.fetch_sub(1, Ordering::AcqRel);
    }
}

/// An accepted connection that fails (and so is closed by the server) once
/// [`AUTH_TIMEOUT`] passes before its first authenticated call.
pub struct Guarded {
    stream: TcpStream,
    authenticated: Arc<AtomicBool>,
    deadline: Pin<Box<tokio::time::Sleep>>,
    _open: Open,
}

impl Guarded {
    fn check(&mut self, cx: &mut Context<'_>) -> io::Result<()> {
        if !self.authenticated.load(Ordering::Acquire) && self.deadline.as_mut().poll(cx).is_ready() {
            return Err(io::Error::new(
                io::ErrorKind::TimedOut,
                format!("no authenticated call within {} s", AUTH_TIMEOUT.as_secs()),
            ));
        }
        Ok(())
    }
}

impl Connected for Guarded {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.stream.connect_info()
    }
}

impl AsyncRead for Guarded {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        self.check(cx)?;
        Pin::new(&mut self.stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for Guarded {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}
