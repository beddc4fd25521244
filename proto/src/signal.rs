//! The signals that ask a Cusgail process to stop, one implementation for
//! every binary: SIGINT (Ctrl-C), SIGTERM (`kill`, `docker stop`, systemd,
//! `timeout`) and SIGHUP (a closed terminal). Each process decides what a
//! stop means for it (a checkpoint, flushing samples), and must finish it
//! within a bounded time.

use tokio::signal::unix::{Signal, SignalKind, signal};

/// Makes a write past the process's file-size limit (RLIMIT_FSIZE) fail
/// with EFBIG, as a write to a full disk fails with ENOSPC, instead of
/// killing the process with SIGXFSZ: a checkpoint that does not fit is then
/// an error the service reports while it serves on. Tokio's driver keeps
/// the handler for the life of the process. Needs a running tokio runtime.
pub fn survive_file_size_limit() -> std::io::Result<()> {
    /// SIGXFSZ on Linux (x86-64 and aarch64 alike).
    const SIGXFSZ: i32 = 25;
    signal(SignalKind::from_raw(SIGXFSZ)).map(drop)
}

/// Which stop signal arrived.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StopSignal {
    Interrupt,
    Terminate,
    Hangup,
}

impl StopSignal {
    pub fn name(self) -> &'static str {
        match self {
            Self::Interrupt => "SIGINT",
            Self::Terminate => "SIGTERM",
            Self::Hangup => "SIGHUP",
        }
    }
}

/// Handlers for the three stop signals. Installing them replaces the
/// default action (dying at once), so create this before starting work that
/// must be stopped cleanly; every signal after that is delivered to
/// [`StopSignals::next`], however many arrive.
pub struct StopSignals {
    interrupt: Signal,
    terminate: Signal,
    hangup: Signal,
}

impl StopSignals {
    /// Needs a running tokio runtime (the handlers live in its driver).
    pub fn install() -> std::io::Result<Self> {
        Ok(Self {
            interrupt: signal(SignalKind::interrupt())?,
            terminate: signal(SignalKind::terminate())?,
            hangup: signal(SignalKind::hangup())?,
        })
    }

    /// The next stop signal.
    pub async fn next(&mut self) -> StopSignal {
        tokio::select! {
            _ = self.interrupt.recv() => StopSignal::Interrupt,
            _ = self.terminate.recv() => StopSignal::Terminate,
            _ = self.hangup.recv() => StopSignal::Hangup,
        }
    }
}

/// Returns at the first stop signal (for services, which stop the same
/// way whichever it is).
pub async fn stop_requested(mut signals: StopSignals) -> StopSignal {
    let signal = signals.next().await;
    tracing::info!(signal = signal.name(), "stopping");
    signal
}

/// The bound on a clean stop: a thread that ends the process with exit
/// code 1 (and says so) if it is still running `deadline` after this call.
/// Call it when a stop begins, so that no client, stream or stuck write can
/// keep a stopping process alive.
pub fn exit_after(deadline: std::time::Duration, process: &'static str) {
    std::thread::spawn(move || {
        std::thread::sleep(deadline);
        tracing::error!(process, deadline_s = deadline.as_secs_f64(), "did not stop in time; exiting now");
        std::process::exit(1);
    });
}
