// Each test crate uses a part of this module.
#![allow(dead_code)]

//! Starting the workspace's real binaries for process-level tests.

use cusgail_proto::cusgail::v1::{ObservationFeature, ObservationSchema, StreamHeader};
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};

/// Path of a workspace binary next to the test executable (`cargo test
/// --workspace` builds every package's binaries into the same directory).
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe.parent().and_then(|deps| deps.parent()).expect("target/<profile>/deps");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is missing: build the workspace first (cargo test --workspace builds it)",
        path.display()
    );
    path
}

/// A running service process; killed when dropped.
pub struct Service {
    pub child: Child,
    pub address: String,
}

impl Drop for Service {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One-minute data sets (seed 3, no scene) of the training, test and
/// validation roads (`merge`, `offramp`, `arterial`) in `dir`.
pub fn one_minute_data_sets(dir: &std::path::Path) -> [PathBuf; 3] {
    ["merge", "offramp", "arterial"].map(|scenario| {
        let out = dir.join(format!("{scenario}.mcap"));
        let status = Command::new(binary("cusgail"))
            .args(["data", "generate", "--scenario", scenario, "--minutes", "1", "--seed", "3"])
            .args(["--warmup-s", "60", "--no-scene", "--out"])
            .arg(&out)
            .stderr(Stdio::null())
            .status()
            .unwrap();
        assert!(status.success(), "generating {scenario}");
        out
    })
}

/// `cusgail-actor run` streaming over gRPC to replay at the URL `replay`
/// with weights from the learner at `learner`: 2 simulations on `data`, 2
/// history frames, 20-step chunks, seeded by its id.
pub fn grpc_actor(learner: &str, replay: &str, data: &std::path::Path, id: u32, token: &str) -> Child {
    Command::new(binary("cusgail-actor"))
        .args(["run", "--learner", learner, "--replay", replay, "--transport", "grpc"])
        .arg("--data")
        .arg(data)
        .args(["--actor-id", &id.to_string(), "--sims", "2", "--history-frames", "2", "--seed", &id.to_string()])
        .args(["--chunk-steps", "20"])
        .env("CUSGAIL_TOKEN", token)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("starting an actor")
}

/// The iteration of the newest checkpoint the learner wrote under `dir`
/// (its `checkpoint-<iteration>` directories), if any.
pub fn newest_learner_checkpoint(dir: &std::path::Path) -> Option<u64> {
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok()?.file_name().to_str()?.strip_prefix("checkpoint-")?.parse().ok())
        .max()
}

/// Arguments for `bash` that run `binary` with every file it writes limited
/// to `limit_kib` KiB (as a full disk would refuse more) and its standard
/// error appended to `log`, which the caller makes larger than the limit so
/// that nothing can be logged either; the binary's own arguments follow.
pub fn file_size_limited(binary: &std::path::Path, limit_kib: usize, log: &std::path::Path) -> Vec<String> {
    let script = format!("exec 2>>{log:?}; ulimit -f {limit_kib} && exec \"$0\" \"$@\"");
    vec!["-c".into(), script, binary.to_str().expect("a UTF-8 path").into()]
}

/// Sends SIGTERM to `child` and waits up to `within` for its exit status.
pub fn terminate(child: &mut Child, within: std::time::Duration) -> std::process::ExitStatus {
    // SAFETY: kill(2) on our own child, not yet reaped.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let deadline = std::time::Instant::now() + within;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        assert!(std::time::Instant::now() < deadline, "no exit within {within:?} of SIGTERM");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

/// Starts `binary` with `args` on 127.0.0.1 port 0 and waits for its
/// `listening on ADDR` line.
pub fn start(binary: PathBuf, args: &[&str], token: &str) -> Service {
    start_at(binary, args, token, "127.0.0.1:0")
}

/// [`start`] listening on `address` (a restart on the address a crashed
/// process had).
pub fn start_at(binary: PathBuf, args: &[&str], token: &str, address: &str) -> Service {
    let mut child = Command::new(&binary)
        .args(args)
        .args(["--listen", address])
        .env("CUSGAIL_TOKEN", token)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", binary.display()));
    let stdout = child.stdout.take().expect("piped stdout");
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line).expect("reading the listening line");
    let address = line
        .trim()
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_string();
    Service { child, address }
}

/// `cusgail-learner serve` on 127.0.0.1 for replay at `replay` (host:port),
/// writing under `out` and training `experiment`.
pub fn serve_learner(replay: &str, out: &std::path::Path, experiment: &std::path::Path, token: &str) -> Service {
    serve_learner_with(&format!("http://{replay}"), out, experiment, &[], token)
}

/// [`serve_learner`] for replay at the URL `replay`, with `extra` flags
/// (TLS, devices).
pub fn serve_learner_with(
    replay: &str,
    out: &std::path::Path,
    experiment: &std::path::Path,
    extra: &[&str],
    token: &str,
) -> Service {
    let (out, experiment) = (out.to_str().expect("a UTF-8 path"), experiment.to_str().expect("a UTF-8 path"));
    let mut args = vec!["serve", "--replay", replay, "--out", out, "--experiment", experiment];
    args.extend_from_slice(extra);
    start(binary("cusgail-learner"), &args, token)
}

/// Features per observation in the tests' small layout.
pub const FEATURES: usize = 4;

/// A stream header for `table` with a small made-up schema of [`FEATURES`]
/// features (hash `hash`), one frame and 2-wide actions, from sender 7.
pub fn small_header(table: &str, hash: u64) -> StreamHeader {
    let features = (0..FEATURES)
        .map(|i| ObservationFeature { name: format!("f{i}"), unit: "1".into(), group: "g".into() })
        .collect();
    StreamHeader {
        schema: Some(ObservationSchema { features, history_frames: 1, hash }),
        action_width: 2,
        sender: 7,
        table: table.into(),
    }
}

/// The tables of a small, quick PS-GAIL: tiny networks, small batches, a
/// curriculum of 1 then 2 agents. Tests put their own top-level keys (name,
/// checkpoint period, ...) before it and tables of their own after it.
pub const SMALL_PS_GAIL_TABLES: &str = r#"
[curriculum]
agents = [1, 2]
iterations_per_stage = 2
[rollout]
batch = 256
[network]
hidden = [32]
value_hidden = [32]
discriminator_hidden = [32]
[ppo]
epochs = 1
minibatch = 128
[discriminator]
minibatch = 128
[bc]
minibatch = 128
"#;
