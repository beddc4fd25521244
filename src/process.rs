//! The CLI's child processes (local mode's services and actors, the
//! transport bench's replay and producers): one type that starts a
//! workspace binary so that it cannot outlive the CLI, reports how it died,
//! and is stopped and reaped on every path.

use std::io::{BufRead, BufReader};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, ExitStatus};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};

/// The workspace binary `name` beside this executable.
pub fn sibling(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the cusgail executable")?;
    let path = exe.with_file_name(name);
    if !path.exists() {
        bail!("{} is missing: build the workspace (cargo build --release --workspace)", path.display());
    }
    Ok(path)
}

/// A fresh bearer token (192 bits from the kernel); a failure to read
/// randomness is an error, never a guessable token.
pub fn random_token() -> Result<String> {
    let mut bytes = [0u8; 24];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut bytes))
        .context("reading /dev/urandom for the run's token")?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// A running child. It has a process group of its own, so a terminal's
/// Ctrl-C (sent to the foreground group) reaches only the CLI, which stops
/// its children in order; and the kernel sends it SIGTERM when the CLI dies,
/// however it dies (`PR_SET_PDEATHSIG`), so none is ever orphaned. Dropped
/// while running, it is stopped with SIGTERM and then killed.
pub struct ChildProcess {
    name: String,
    child: Child,
    /// Where its stderr goes, for reports of its death.
    log: Option<PathBuf>,
    /// Its stdout, once read from (when piped).
    stdout: Option<BufReader<ChildStdout>>,
    /// Its status, once reaped.
    exited: Option<ExitStatus>,
}

/// How long a dropped child gets between SIGTERM and SIGKILL.
const DROP_GRACE: Duration = Duration::from_secs(5);

impl ChildProcess {
    /// Spawns `command` from the calling thread, which must outlive the
    /// child (the death signal follows the thread that forked: call this on
    /// the main thread). `log` names the file its stderr was pointed at.
    pub fn spawn(name: impl Into<String>, command: &mut Command, log: Option<&Path>) -> Result<Self> {
        let name = name.into();
        let parent = std::process::id() as libc::pid_t;
        command.process_group(0);
        // SAFETY: the closure runs in the forked child before exec and calls
        // only async-signal-safe functions (prctl, getppid), allocating
        // nothing; it captures a plain integer.
        unsafe {
            command.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The CLI died between fork and prctl: no death signal will come.
                if libc::getppid() != parent {
                    return Err(std::io::Error::other("the parent process exited"));
                }
                Ok(())
            })
        };
        let mut child = command.spawn().with_context(|| format!("starting {name}"))?;
        let stdout = child.stdout.take().map(BufReader::new);
        Ok(Self { name, child, log: log.map(Path::to_path_buf), stdout, exited: None })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// CPU seconds (user and system) the process has used so far, from
    /// `/proc/PID/stat`; None where that cannot be read (it has exited).
    pub fn cpu_seconds(&self) -> Option<f64> {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", self.pid())).ok()?;
        // Fields after the command name, which is in parentheses and may hold spaces.
        let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
        let ticks: u64 = fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
        // SAFETY: sysconf only reads a system constant.
        let per_second = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
        (per_second > 0).then(|| ticks as f64 / per_second as f64)
    }

    pub fn take_stdin(&mut self) -> Option<ChildStdin> {
        self.child.stdin.take()
    }

    /// Its exit status if it has exited (reaping it), without waiting.
    pub fn try_exited(&mut self) -> Option<ExitStatus> {
        if self.exited.is_none() {
            self.exited = self.child.try_wait().ok().flatten();
        }
        self.exited
    }

    /// Sends `signal` unless it has exited.
    pub fn signal(&mut self, signal: libc::c_int) {
        if self.try_exited().is_none() {
            // SAFETY: kill(2) on our own child, not reaped yet (checked
            // just above), so its pid cannot name another process.
            unsafe { libc::kill(self.child.id() as libc::pid_t, signal) };
        }
    }

    /// Waits up to `grace` for it to exit; then kills it. Returns its status
    /// and whether it had to be killed.
    pub fn wait_or_kill(&mut self, grace: Duration) -> (ExitStatus, bool) {
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline {
            if let Some(status) = self.try_exited() {
                return (status, false);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let status = self.child.wait().unwrap_or_else(|_| ExitStatus::from_raw(libc::SIGKILL));
        self.exited = Some(status);
        (status, true)
    }

    /// Sends `signal`, then waits up to `grace` before killing it.
    pub fn stop(&mut self, signal: libc::c_int, grace: Duration) -> (ExitStatus, bool) {
        self.signal(signal);
        self.wait_or_kill(grace)
    }

    /// Reads the next line of its stdout, waiting at most `timeout` (a
    /// child that prints nothing cannot hang the caller); when it closed its
    /// stdout instead, the error says how the child ended.
    pub fn read_line(&mut self, timeout: Duration) -> Result<String> {
        let mut stdout = self.stdout.take().with_context(|| format!("{}: stdout is not piped", self.name))?;
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut line = String::new();
            let read = stdout.read_line(&mut line).map(|_| line);
            let _ = tx.send((read, stdout));
        });
        match rx.recv_timeout(timeout) {
            Ok((Ok(line), stdout)) if !line.is_empty() => {
                self.stdout = Some(stdout);
                Ok(line)
            }
            Ok(_) => {
                // It closed its stdout: give it a moment to exit, then report.
                let status = self.wait_or_kill(Duration::from_secs(2)).0;
                bail!("{} ended before printing: {}", self.name, self.death(status))
            }
            Err(_) => bail!("{} printed nothing within {} s{}", self.name, timeout.as_secs(), self.log_note()),
        }
    }

    /// One line on how it ended, with the last lines of its log.
    pub fn death(&self, status: ExitStatus) -> String {
        let how = match (status.code(), status.signal()) {
            (Some(code), _) => format!("exited with code {code}"),
            (None, Some(signal)) => format!("was killed by signal {signal} ({})", signal_name(signal)),
            _ => format!("ended ({status})"),
        };
        format!("{how}{}", self.log_note())
    }

    /// "; its log …: last lines", or nothing without a log.
    fn log_note(&self) -> String {
        let Some(log) = &self.log else { return String::new() };
        let tail = std::fs::read_to_string(log).map(|text| last_lines(&text, 5)).unwrap_or_default();
        if tail.is_empty() {
            format!("; its log {} is empty", log.display())
        } else {
            format!("; the end of its log {}:\n{tail}", log.display())
        }
    }
}

impl Drop for ChildProcess {
    fn drop(&mut self) {
        if self.try_exited().is_none() {
            let (_, killed) = self.stop(libc::SIGTERM, DROP_GRACE);
            if killed {
                tracing::warn!(process = %self.name, "did not stop on SIGTERM; killed it");
            }
        }
    }
}

/// The last `n` non-empty lines of `text`, indented.
fn last_lines(text: &str, n: usize) -> String {
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    lines[lines.len().saturating_sub(n)..].iter().map(|l| format!("    {l}")).collect::<Vec<_>>().join("\n")
}

fn signal_name(signal: i32) -> &'static str {
    match signal {
        libc::SIGHUP => "SIGHUP",
        libc::SIGINT => "SIGINT",
        libc::SIGKILL => "SIGKILL",
        libc::SIGSEGV => "SIGSEGV",
        libc::SIGABRT => "SIGABRT",
        libc::SIGTERM => "SIGTERM",
        libc::SIGBUS => "SIGBUS",
        _ => "another signal",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::process::Stdio;

    #[test]
    fn death_reports_the_code_or_signal_and_the_log_tail() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("child.log");
        let file = std::fs::File::create(&log).unwrap();
        let mut command = Command::new("sh");
        command.args(["-c", "echo one >&2; echo two >&2; exit 3"]).stderr(file);
        let mut child = ChildProcess::spawn("shell", &mut command, Some(&log)).unwrap();
        let status = child.wait_or_kill(Duration::from_secs(10)).0;
        let report = child.death(status);
        assert!(report.starts_with("exited with code 3"), "{report}");
        assert!(report.contains("child.log") && report.ends_with("    one\n    two"), "{report}");

        let mut sleeper = ChildProcess::spawn("sleeper", Command::new("sleep").arg("60"), None).unwrap();
        let (status, killed) = sleeper.stop(libc::SIGTERM, Duration::from_secs(10));
        assert!(!killed);
        assert_eq!(sleeper.death(status), "was killed by signal 15 (SIGTERM)");
    }

    #[test]
    fn lines_are_read_in_turn_and_a_child_that_dies_says_how() {
        let mut command = Command::new("sh");
        command.args(["-c", "echo one; echo two; exit 7"]).stdout(Stdio::piped());
        let mut child = ChildProcess::spawn("quitter", &mut command, None).unwrap();
        assert_eq!(child.read_line(Duration::from_secs(10)).unwrap(), "one\n");
        assert_eq!(child.read_line(Duration::from_secs(10)).unwrap(), "two\n");
        let error = child.read_line(Duration::from_secs(10)).unwrap_err().to_string();
        assert_eq!(error, "quitter ended before printing: exited with code 7");
    }

    #[test]
    fn a_child_has_its_own_process_group() {
        let mut child = ChildProcess::spawn("sleeper", Command::new("sleep").arg("60"), None).unwrap();
        // SAFETY: getpgid(2) on a pid we own; no memory is touched.
        let group = unsafe { libc::getpgid(child.pid() as libc::pid_t) };
        assert_eq!(group, child.pid() as libc::pid_t);
        child.stop(libc::SIGKILL, Duration::from_secs(10));
    }
}
