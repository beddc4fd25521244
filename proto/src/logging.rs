//! Logging, one set-up for every binary: `tracing` events to standard
//! error, filtered by `RUST_LOG` (default `info`), coloured only on a
//! terminal (local mode and containers send logs to files).

use tracing_subscriber::EnvFilter;

/// Installs the process's subscriber. A log line that cannot be written
/// (standard error a file on a full disk, or past the process's file-size
/// limit) is lost and nothing else: tracing-subscriber would report the
/// failure with `eprintln!`, which panics when standard error fails — in
/// whichever task logged, a gRPC call or the process's main thread.
pub fn init() {
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .log_internal_errors(false)
        .init();
}
