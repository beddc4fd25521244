//! TLS across hosts, with the real binaries on 127.0.0.1: `cusgail tls
//! make-ca` makes a CA and a server certificate; replay and the learner
//! serve TLS with it, the learner reaches replay and an actor reaches both
//! over `https://`, and `cusgail exp` follows the experiment through TLS
//! with the bearer token inside. A client that trusts another CA, one that
//! gives no CA for an https:// address, a wrong token and a half-configured
//! server are refused with errors that say what is wrong.

mod common;

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const TOKEN: &str = "tls-test-token";

fn cusgail(args: &[&str]) -> Output {
    Command::new(common::binary("cusgail")).args(args).env("CUSGAIL_TOKEN", TOKEN).output().expect("running cusgail")
}

fn make_ca(dir: &Path) {
    let out = cusgail(&["tls", "make-ca", "--out", dir.to_str().unwrap(), "--names", "localhost,127.0.0.1"]);
    assert!(out.status.success(), "make-ca: {}", String::from_utf8_lossy(&out.stderr));
}

fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

#[test]
fn replay_learner_and_actors_train_over_tls_and_wrong_trust_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let (tls, other) = (dir.path().join("tls"), dir.path().join("other"));
    make_ca(&tls);
    make_ca(&other);
    let again = cusgail(&["tls", "make-ca", "--out", tls.to_str().unwrap()]);
    assert!(!again.status.success() && text(&again).contains("--force"), "nothing is overwritten: {}", text(&again));
    let mode =
        |file: &str| std::os::unix::fs::PermissionsExt::mode(&std::fs::metadata(tls.join(file)).unwrap().permissions());
    assert_eq!(mode("server-key.pem") & 0o077, 0, "keys are the owner's alone");
    let path = |name: &str| tls.join(name).to_str().unwrap().to_string();
    let (cert, key, ca) = (path("server.pem"), path("server-key.pem"), path("ca.pem"));

    // A server given half of its identity does not start.
    let half = Command::new(common::binary("cusgail-replay"))
        .args(["--listen", "127.0.0.1:0", "--tls-cert", &cert])
        .env("CUSGAIL_TOKEN", TOKEN)
        .output()
        .unwrap();
    assert!(!half.status.success() && text(&half).contains("--tls-key"), "{}", text(&half));

    let data = dir.path().join("merge.mcap");
    let generated = cusgail(&[
        "data",
        "generate",
        "--scenario",
        "merge",
        "--minutes",
        "1",
        "--seed",
        "3",
        "--warmup-s",
        "60",
        "--no-scene",
        "--out",
        data.to_str().unwrap(),
    ]);
    assert!(generated.status.success(), "{}", text(&generated));
    let replay_config = dir.path().join("replay.toml");
    std::fs::write(&replay_config, "[expert]\nhistory_frames = 2\n[rollout]\nmax_policy_lag = 2\nsamples_per_insert = 1.0\nmin_size = 256\nerror_buffer = 256.0\n").unwrap();
    let replay = common::start(
        common::binary("cusgail-replay"),
        &[
            "--config",
            replay_config.to_str().unwrap(),
            "--expert",
            data.to_str().unwrap(),
            "--tls-cert",
            &cert,
            "--tls-key",
            &key,
        ],
        TOKEN,
    );
    let replay_url = format!("https://{}", replay.address);

    let experiment = dir.path().join("tls.toml");
    let keys = "name = \"tls\"\nalgorithm = \"ps-gail\"\niterations = 0\nbc_warm_start_iterations = 1\n";
    std::fs::write(&experiment, format!("{keys}{}", common::SMALL_PS_GAIL_TABLES)).unwrap();
    let out = dir.path().join("out");
    let learner = common::serve_learner_with(
        &replay_url,
        &out,
        &experiment,
        &["--tls-ca", &ca, "--tls-cert", &cert, "--tls-key", &key],
        TOKEN,
    );
    let learner_url = format!("https://{}", learner.address);

    let mut actor = Command::new(common::binary("cusgail-actor"))
        .args(["run", "--learner", &learner_url, "--replay", &replay_url, "--tls-ca", &ca, "--transport", "grpc"])
        .arg("--data")
        .arg(&data)
        .args(["--actor-id", "1", "--sims", "2", "--history-frames", "2", "--chunk-steps", "20"])
        .env("CUSGAIL_TOKEN", TOKEN)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();

    // Samples flow through TLS into replay, and the learner trains on them.
    let status = |trust: &str| cusgail(&["exp", "--learner", &learner_url, "--tls-ca", trust, "status", "tls"]);
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        let answer = text(&status(&ca));
        let iteration = answer
            .split("iteration ")
            .nth(1)
            .and_then(|rest| rest.split(',').next())
            .and_then(|n| n.trim().parse::<u64>().ok())
            .unwrap_or(0);
        if iteration >= 4 {
            break;
        }
        assert!(Instant::now() < deadline, "the experiment did not reach iteration 4 over TLS: {answer}");
        std::thread::sleep(Duration::from_millis(500));
    }
    let health = cusgail(&["health", &replay_url, "--tls-ca", &ca]);
    assert!(health.status.success(), "{}", text(&health));

    // Trusting another CA, trusting none, plain HTTP and a wrong token.
    let stranger = text(&status(other.join("ca.pem").to_str().unwrap()));
    assert!(stranger.contains("invalid peer certificate"), "another CA's certificate is not trusted: {stranger}");
    let no_ca = text(&cusgail(&["exp", "--learner", &learner_url, "status", "tls"]));
    assert!(no_ca.contains("--tls-ca"), "an https:// address needs a CA: {no_ca}");
    let plain = cusgail(&["health", &format!("http://{}", replay.address)]);
    assert!(!plain.status.success(), "a TLS server does not answer plain HTTP/2: {}", text(&plain));
    let wrong_token = Command::new(common::binary("cusgail"))
        .args(["health", &replay_url, "--tls-ca", &ca])
        .env("CUSGAIL_TOKEN", "not-the-token")
        .output()
        .unwrap();
    assert!(text(&wrong_token).contains("wrong bearer token"), "the token is still checked: {}", text(&wrong_token));

    let _ = actor.kill();
    let _ = actor.wait();
}
