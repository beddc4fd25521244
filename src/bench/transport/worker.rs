//! A process the transport bench starts beside replay (a producer or a
//! flooder): it prints `ready` once its stream is open, starts on `go`,
//! prints its report as one JSON line, and exits when its input closes.

use super::consumer::ReplayProcess;
use super::{START_TIMEOUT, Transport};
use crate::process::ChildProcess;
use anyhow::{Context, Result, ensure};
use clap::ValueEnum;
use serde::de::DeserializeOwned;
use std::io::Write;
use std::path::Path;
use std::process::{ChildStdin, Command, Stdio};

pub(super) struct Worker {
    process: ChildProcess,
    stdin: Option<ChildStdin>,
}

/// `BINARY bench SUBCOMMAND` with what every worker is told: the transport
/// and where replay is on both (its gRPC address, its iceoryx2 service).
pub(super) fn command(binary: &Path, subcommand: &str, transport: Transport, replay: &ReplayProcess) -> Command {
    let mut command = Command::new(binary);
    command
        .args(["bench", subcommand, "--transport"])
        .arg(transport.to_possible_value().expect("no skipped variants").get_name())
        .args(["--address", &replay.address, "--service", &replay.service]);
    command
}

impl Worker {
    /// Starts `command` (from [`command`], with the worker's own flags)
    /// with replay's token.
    pub(super) fn spawn(name: String, mut command: Command, replay: &ReplayProcess) -> Result<Self> {
        command
            .env("CUSGAIL_TOKEN", &replay.token)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped());
        let mut process = ChildProcess::spawn(name, &mut command, None)?;
        let stdin = process.take_stdin();
        Ok(Self { process, stdin })
    }

    pub(super) fn name(&self) -> &str {
        self.process.name()
    }

    /// Waits until the worker has opened its stream.
    pub(super) fn ready(&mut self) -> Result<()> {
        let name = self.name().to_string();
        let line = self.process.read_line(START_TIMEOUT).with_context(|| format!("waiting for {name} to be ready"))?;
        ensure!(line.trim() == "ready", "{name} printed {line:?} instead of `ready`");
        Ok(())
    }

    /// Sends the worker a line (`go`, `stop`).
    pub(super) fn tell(&mut self, word: &str) -> Result<()> {
        let stdin = self.stdin.as_mut().expect("piped stdin");
        writeln!(stdin, "{word}")
            .and_then(|()| stdin.flush())
            .with_context(|| format!("cannot tell {} to {word}", self.process.name()))
    }

    /// The worker's exit status, if it has exited.
    pub(super) fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.process.try_exited()
    }

    /// CPU seconds the worker has used so far (0 where unreadable).
    pub(super) fn cpu_seconds(&self) -> f64 {
        self.process.cpu_seconds().unwrap_or(0.0)
    }

    /// Reads the worker's report, then lets it exit (closes its input) and
    /// waits for it.
    pub(super) fn report<T: DeserializeOwned>(mut self) -> Result<T> {
        let what = self.name().to_string();
        let line = self.process.read_line(START_TIMEOUT).with_context(|| format!("reading {what}'s report"))?;
        drop(self.stdin.take());
        let (status, killed) = self.process.wait_or_kill(START_TIMEOUT);
        ensure!(!killed && status.success(), "{what} exited with {status}");
        serde_json::from_str(&line).with_context(|| format!("{what} printed {line:?} instead of its report"))
    }
}
