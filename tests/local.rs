//! Local mode's process lifecycle with the real binaries: a terminal's
//! Ctrl-C (SIGINT to the whole process group), SIGTERM, SIGHUP, a Ctrl-C
//! before the first policy (while π_exp trains), a second Ctrl-C, SIGKILL
//! of local mode, kill -9 of each child, a bad experiment
//! file, and the shared memory of a run killed outright. Each asserts the
//! exit code, the checkpoint or evaluation table promised, and that no
//! process of the run is left, by PID.
//!
//! The runs are small (1-minute data sets, tiny networks, one actor with two
//! simulations) and one at a time, so that their timing holds on two cores.

mod common;

use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

/// A small PS-GAIL that checkpoints every few iterations and evaluates one
/// episode with one agent.
fn experiment_toml() -> String {
    let keys = "name = \"lifecycle\"\nalgorithm = \"ps-gail\"\niterations = 0\nbc_warm_start_iterations = 2\n";
    let evaluation = "[evaluation]\nagent_counts = [1]\nepisodes = 1\n";
    format!("{keys}checkpoint_every_iterations = 5\n{}{evaluation}", common::SMALL_PS_GAIL_TABLES)
}

/// One run at a time: local mode uses every core it gets.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

struct Inputs {
    _dir: tempfile::TempDir,
    experiment: PathBuf,
    data: [PathBuf; 3],
}

/// The experiment file and 1-minute data sets of the three roads, made once.
fn inputs() -> &'static Inputs {
    static INPUTS: OnceLock<Inputs> = OnceLock::new();
    INPUTS.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let experiment = dir.path().join("lifecycle.toml");
        std::fs::write(&experiment, experiment_toml()).unwrap();
        let data = common::one_minute_data_sets(dir.path());
        Inputs { _dir: dir, experiment, data }
    })
}

/// A `cusgail local` in a process group of its own, as a terminal's
/// foreground job is.
struct Run {
    child: Child,
    out: tempfile::TempDir,
}

impl Run {
    fn start(config: &Path) -> Self {
        let inputs = inputs();
        let out = tempfile::tempdir().unwrap();
        let [train, test, validation] = &inputs.data;
        let child = Command::new(common::binary("cusgail"))
            .arg("local")
            .arg("--config")
            .arg(config)
            .arg("--out")
            .arg(out.path())
            .arg("--train-data")
            .arg(train)
            .arg("--test-data")
            .arg(test)
            .arg("--validation-data")
            .arg(validation)
            .args(["--actors", "1", "--sims", "2", "--history-frames", "2"])
            .env("RUST_LOG", "info")
            .stdout(std::fs::File::create(out.path().join("stdout.txt")).unwrap())
            .stderr(std::fs::File::create(out.path().join("stderr.txt")).unwrap())
            .process_group(0)
            .spawn()
            .unwrap();
        Self { child, out }
    }

    fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    fn checkpoints(&self) -> PathBuf {
        self.out.path().join("experiments/lifecycle/checkpoints")
    }

    fn checkpoint_count(&self) -> usize {
        std::fs::read_dir(self.checkpoints()).map(|d| d.count()).unwrap_or(0)
    }

    /// Waits until the learner has checkpointed (training is under way) and
    /// returns the PIDs of local mode's three children.
    fn wait_for_training(&mut self) -> Vec<i32> {
        let deadline = Instant::now() + Duration::from_secs(180);
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                panic!("local mode ended early ({status}): {}", self.stderr());
            }
            let children = children_of(self.pid());
            if self.checkpoint_count() > 0 && children.len() == 3 {
                return children;
            }
            assert!(Instant::now() < deadline, "no training after 180 s: {}", self.stderr());
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn signal_group(&self, signal: i32) {
        // SAFETY: kill(2) on the process group this test created.
        assert_eq!(unsafe { libc::kill(-self.pid(), signal) }, 0);
    }

    fn signal(&self, signal: i32) {
        // SAFETY: kill(2) on our own child, not yet reaped.
        assert_eq!(unsafe { libc::kill(self.pid(), signal) }, 0);
    }

    fn wait(&mut self, within: Duration) -> ExitStatus {
        let deadline = Instant::now() + within;
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status;
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                panic!("local mode did not exit within {within:?}: {}", self.stderr());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn stdout(&self) -> String {
        std::fs::read_to_string(self.out.path().join("stdout.txt")).unwrap()
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(self.out.path().join("stderr.txt")).unwrap()
    }
}

impl Drop for Run {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// (state, parent) of a process from /proc/PID/stat; None once it is gone.
fn state_and_parent(pid: i32) -> Option<(char, i32)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // "pid (comm) state ppid ...": comm may hold spaces, so split after ')'.
    let mut rest = stat[stat.rfind(')')? + 1..].split_whitespace();
    let state = rest.next()?.chars().next()?;
    Some((state, rest.next()?.parse().ok()?))
}

fn children_of(parent: i32) -> Vec<i32> {
    let mut children: Vec<i32> = std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse().ok())
        .filter(|&pid| state_and_parent(pid).is_some_and(|(state, ppid)| ppid == parent && state != 'Z'))
        .collect();
    children.sort();
    children
}

/// Asserts that every PID has exited (a zombie has) within `within`.
fn assert_gone(pids: &[i32], within: Duration, run: &Run) {
    let deadline = Instant::now() + within;
    loop {
        let alive: Vec<i32> =
            pids.iter().copied().filter(|&pid| state_and_parent(pid).is_some_and(|(state, _)| state != 'Z')).collect();
        if alive.is_empty() {
            return;
        }
        assert!(Instant::now() < deadline, "processes {alive:?} still run {within:?} later: {}", run.stderr());
        std::thread::sleep(Duration::from_millis(100));
    }
}

const STOP_WITHIN: Duration = Duration::from_secs(120);

/// A requested stop: exit 0, the checkpoint, the table, no process left.
fn stops_cleanly(send: impl FnOnce(&Run), signal_name: &str) {
    let _serial = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut run = Run::start(&inputs().experiment);
    let children = run.wait_for_training();
    send(&run);
    let status = run.wait(STOP_WITHIN);
    assert_eq!(status.code(), Some(0), "{}", run.stderr());
    let stderr = run.stderr();
    assert!(stderr.contains(&format!("{signal_name}: stopping the experiment after a checkpoint")), "{stderr}");
    assert!(run.checkpoint_count() > 0);
    let stdout = run.stdout();
    assert!(stdout.contains("Microscopic") && stdout.contains("Macroscopic"), "no table: {stdout}\n{stderr}");
    assert!(stdout.contains("checkpoints:"), "{stdout}");
    assert_gone(&children, Duration::from_secs(5), &run);
    for log in ["learner", "replay"] {
        let text = std::fs::read_to_string(run.out.path().join(format!("logs/{log}.log"))).unwrap();
        assert!(text.contains("stopping"), "{log} did not stop on its signal: {text}");
    }
}

#[test]
fn terminal_ctrl_c_to_the_process_group_checkpoints_and_evaluates() {
    stops_cleanly(|run| run.signal_group(libc::SIGINT), "SIGINT");
}

#[test]
fn sigint_to_local_mode_alone_checkpoints_and_evaluates() {
    stops_cleanly(|run| run.signal(libc::SIGINT), "SIGINT");
}

#[test]
fn sigterm_checkpoints_and_evaluates_within_its_deadline() {
    stops_cleanly(|run| run.signal(libc::SIGTERM), "SIGTERM");
}

#[test]
fn sighup_checkpoints_and_evaluates_within_its_deadline() {
    stops_cleanly(|run| run.signal(libc::SIGHUP), "SIGHUP");
}

#[test]
fn ctrl_c_while_pi_exp_trains_checkpoints_and_skips_the_evaluation() {
    let _serial = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // π_exp trains far longer than the test waits: no policy is published yet.
    let dir = tempfile::tempdir().unwrap();
    let experiment = dir.path().join("lifecycle.toml");
    let avoidance = "[collision_avoidance]\nexpert_iterations = 100000\nlibrary_size = 1000\n";
    std::fs::write(&experiment, format!("{}{avoidance}", experiment_toml())).unwrap();
    let mut run = Run::start(&experiment);
    let log = run.out.path().join("logs/learner.log");
    let deadline = Instant::now() + Duration::from_secs(180);
    while !std::fs::read_to_string(&log).unwrap_or_default().contains("training π_exp") {
        assert!(run.child.try_wait().unwrap().is_none(), "local mode ended early: {}", run.stderr());
        assert!(Instant::now() < deadline, "π_exp did not train within 180 s: {}", run.stderr());
        std::thread::sleep(Duration::from_millis(200));
    }
    let children = children_of(run.pid());
    run.signal_group(libc::SIGINT);
    let status = run.wait(STOP_WITHIN);
    assert_eq!(status.code(), Some(0), "{}", run.stderr());
    let output = format!("{}{}", run.stdout(), run.stderr());
    assert!(output.contains("no evaluation: the experiment stopped before it published a policy"), "{output}");
    assert!(run.checkpoint_count() > 0, "the stop checkpoint holds π_exp's progress");
    assert_gone(&children, Duration::from_secs(5), &run);
}

#[test]
fn a_second_ctrl_c_stops_at_once_and_leaves_no_process() {
    let _serial = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut run = Run::start(&inputs().experiment);
    let children = run.wait_for_training();
    run.signal_group(libc::SIGINT);
    // Apart, so that the two are not merged into one delivery.
    std::thread::sleep(Duration::from_millis(50));
    run.signal_group(libc::SIGINT);
    let status = run.wait(Duration::from_secs(30));
    assert_eq!(status.code(), Some(128 + libc::SIGINT), "{}", run.stderr());
    assert!(run.stderr().contains("SIGINT: stopping every process now"), "{}", run.stderr());
    assert_gone(&children, Duration::from_secs(5), &run);
}

#[test]
fn children_die_with_a_sigkilled_local_mode() {
    let _serial = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut run = Run::start(&inputs().experiment);
    let children = run.wait_for_training();
    run.signal(libc::SIGKILL);
    assert_eq!(run.wait(Duration::from_secs(10)).signal(), Some(libc::SIGKILL));
    // They get SIGTERM from the kernel and stop as they would on their own.
    assert_gone(&children, Duration::from_secs(90), &run);
}

/// kill -9 of one child: exit 1 with one line naming it, how it died and
/// its log; the other children stopped.
fn a_dead_child_ends_the_run(name: &str) {
    let _serial = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut run = Run::start(&inputs().experiment);
    let children = run.wait_for_training();
    let binary = format!("cusgail-{name}");
    let victim = *children
        .iter()
        .find(|&&pid| std::fs::read_to_string(format!("/proc/{pid}/comm")).is_ok_and(|c| binary.starts_with(c.trim())))
        .unwrap_or_else(|| panic!("no {binary} among {children:?}"));
    // SAFETY: kill(2) on a child of our child, alive (found just above).
    assert_eq!(unsafe { libc::kill(victim, libc::SIGKILL) }, 0);
    let status = run.wait(STOP_WITHIN);
    assert_eq!(status.code(), Some(1), "{}", run.stderr());
    let stderr = run.stderr();
    let process = if name == "actor" { "actor-0".to_string() } else { name.to_string() };
    let line =
        format!("error: the {process} process (pid {victim}) was killed by signal 9 (SIGKILL); the end of its log");
    assert!(stderr.contains(&line), "wanted {line:?} in:\n{stderr}");
    assert!(stderr.contains(&format!("logs/{process}.log")), "{stderr}");
    assert!(!stderr.contains("\x1b["), "logs are written without colour codes: {stderr}");
    assert_gone(&children, Duration::from_secs(5), &run);
}

#[test]
fn killed_replay_ends_the_run_with_its_report() {
    a_dead_child_ends_the_run("replay");
}

#[test]
fn killed_learner_ends_the_run_with_its_report() {
    a_dead_child_ends_the_run("learner");
}

#[test]
fn killed_actor_ends_the_run_with_its_report() {
    a_dead_child_ends_the_run("actor");
}

#[test]
fn a_bad_experiment_is_refused_before_any_data_or_process() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    // `cusgail local` with `args`: it must fail at once, generating no data.
    let refused = |args: &[&std::ffi::OsStr]| {
        let output = Command::new(common::binary("cusgail")).arg("local").args(args).arg("--out").arg(&out).output();
        let output = output.unwrap();
        assert_eq!(output.status.code(), Some(1));
        assert!(!out.join("data").exists(), "no data generated for a refused experiment");
        String::from_utf8_lossy(&output.stderr).trim().to_string()
    };
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[ppo]\nclip = 7.0\n").unwrap();
    let started = Instant::now();
    let stderr = refused(&["--config".as_ref(), bad.as_os_str()]);
    assert_eq!(stderr, format!("error: experiment {}: ppo.clip must be in (0, 1)", bad.display()));
    assert!(!out.join("logs/replay.log").exists(), "no process started");
    assert!(started.elapsed() < Duration::from_secs(30));

    // DSD's settings are checked as early, and refused where nothing uses them.
    let dsd = dir.path().join("dsd.toml");
    std::fs::write(&dsd, "max_window = 0.5\n").unwrap();
    let with_dsd = dir.path().join("dsd-experiment.toml");
    std::fs::write(&with_dsd, "[dsd]\nweight = 0.3\n").unwrap();
    let plain = dir.path().join("plain.toml");
    std::fs::write(&plain, "name = \"plain\"\n").unwrap();
    for (experiment, expected) in [
        (&with_dsd, format!("error: {}: dsd.max_window must be in [1, 120] s (got 0.5)", dsd.display())),
        (&plain, "error: --dsd-config: the experiment has no `[dsd] weight`".to_string()),
    ] {
        let stderr = refused(&["--config".as_ref(), experiment.as_os_str(), "--dsd-config".as_ref(), dsd.as_os_str()]);
        assert!(stderr.starts_with(&expected), "{stderr}");
    }
}

/// The iceoryx2 node directories present now.
fn shm_nodes() -> Vec<PathBuf> {
    let mut nodes: Vec<PathBuf> = std::fs::read_dir("/tmp/iceoryx2/nodes")
        .map(|dir| dir.filter_map(|e| Some(e.ok()?.path())).collect())
        .unwrap_or_default();
    nodes.sort();
    nodes
}

#[test]
fn shared_memory_of_a_run_killed_outright_is_removed_at_the_next_start() {
    let _serial = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let before = shm_nodes();
    let mut killed = Run::start(&inputs().experiment);
    let children = killed.wait_for_training();
    // Freeze all first, so that none cleans up after another's death.
    let everyone: Vec<i32> = std::iter::once(killed.pid()).chain(children.iter().copied()).collect();
    for signal in [libc::SIGSTOP, libc::SIGKILL] {
        for &pid in &everyone {
            // SAFETY: kill(2) on our child and its children, alive (found above).
            unsafe { libc::kill(pid, signal) };
        }
    }
    killed.wait(Duration::from_secs(10));
    assert_gone(&children, Duration::from_secs(10), &killed);
    let left: Vec<PathBuf> = shm_nodes().into_iter().filter(|n| !before.contains(n)).collect();
    assert!(!left.is_empty(), "the killed run left no iceoryx2 nodes, so this test checks nothing");

    let mut next = Run::start(&inputs().experiment);
    let children = next.wait_for_training();
    let still: Vec<&PathBuf> = left.iter().filter(|n| n.exists()).collect();
    assert!(still.is_empty(), "stale iceoryx2 nodes of the killed run remain: {still:?}");
    next.signal(libc::SIGINT);
    assert_eq!(next.wait(STOP_WITHIN).code(), Some(0), "{}", next.stderr());
    assert_gone(&children, Duration::from_secs(5), &next);
}
