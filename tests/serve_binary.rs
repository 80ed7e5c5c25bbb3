//! `recell serve` as a process: an installed copy finds the model beside
//! itself, JSON logs say how long the model took to load and carry one span
//! per session, and SIGTERM drains and exits 0.

mod client;

use std::io::Read;
use std::path::Path;
use std::process::Command;

use client::{Client, Closed, ServerProcess, example, wav_bytes};
use serde_json::Value;

const BINARY: &str = env!("CARGO_BIN_EXE_recell");

#[test]
fn an_installed_binary_serves_the_model_beside_it() {
    let install = tempfile::tempdir().unwrap();
    let bundle = install.path().join("models/default");
    std::fs::create_dir_all(&bundle).unwrap();
    for file in [
        "bundle.json",
        "vocab.json",
        "frame_encoder.onnx",
        "step.onnx",
        "decoder.onnx",
    ] {
        std::fs::copy(Path::new("models/default").join(file), bundle.join(file)).unwrap();
    }
    let binary = install.path().join("recell");
    std::fs::copy(BINARY, &binary).unwrap();
    let output = Command::new(&binary)
        .args(["serve", "--check"])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let said = String::from_utf8(output.stdout).unwrap();
    assert!(said.contains(&bundle.display().to_string()), "{said}");
}

#[test]
fn a_bad_configuration_is_refused_by_check() {
    let output = Command::new(BINARY)
        .args(["serve", "--check", "--outbound-queue", "3"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let said = String::from_utf8(output.stderr).unwrap();
    assert!(
        said.contains("--outbound-queue must be at least 16"),
        "{said}"
    );
}

#[test]
fn limits_are_read_from_the_environment_too() {
    let output = Command::new(BINARY)
        .args(["serve", "--check"])
        .env("RECELL_MAX_SESSIONS", "0")
        .output()
        .unwrap();
    assert!(!output.status.success());
    let said = String::from_utf8(output.stderr).unwrap();
    assert!(said.contains("--max-sessions must be at least 1"), "{said}");
}

#[test]
fn a_cpu_limit_outside_zero_to_one_is_refused() {
    for limit in ["1.01", "-0.1"] {
        let output = Command::new(BINARY)
            .args(["serve", "--check", &format!("--max-cpu-load={limit}")])
            .output()
            .unwrap();
        assert!(!output.status.success());
        let said = String::from_utf8(output.stderr).unwrap();
        assert!(
            said.contains(&format!("--max-cpu-load {limit} must lie within 0..=1")),
            "{said}"
        );
    }
}

#[test]
fn batching_limits_are_checked_at_their_edges() {
    let check = |flag: &str| {
        let output = Command::new(BINARY)
            .args(["serve", "--check", flag])
            .output()
            .unwrap();
        (
            output.status.success(),
            String::from_utf8(output.stderr).unwrap(),
        )
    };
    for accepted in [
        "--max-batch=1",
        "--batch-window-ms=0",
        "--batch-window-ms=1000",
    ] {
        let (ok, said) = check(accepted);
        assert!(ok, "{accepted}: {said}");
    }
    let (ok, said) = check("--max-batch=0");
    assert!(
        !ok && said.contains("--max-batch must be at least 1"),
        "{said}"
    );
    let (ok, said) = check("--batch-window-ms=1000.5");
    assert!(
        !ok && said.contains("--batch-window-ms 1000.5 must lie within 0..=1000"),
        "{said}"
    );
}

#[test]
fn serve_check_loads_the_target_rigs_and_refuses_bad_ones() {
    let check = |args: &[&str]| {
        let mut all = vec!["serve", "--check"];
        all.extend(args);
        let output = Command::new(BINARY).args(all).output().unwrap();
        (
            output.status.success(),
            String::from_utf8(output.stderr).unwrap(),
        )
    };
    let (ok, said) = check(&["--target", "unity=models/rigs/unity-apose.bvh"]);
    assert!(ok, "{said}");
    let (ok, said) = check(&["--target", "unity=models/rigs/no-such.bvh"]);
    assert!(
        !ok && said.contains("--target unity") && said.contains("no-such.bvh"),
        "{said}"
    );
    let (ok, said) = check(&["--target", "models/rigs/unity-apose.bvh"]);
    assert!(!ok && said.contains("is not NAME=RIG"), "{said}");
    let (ok, said) = check(&["--max-target-joints", "0"]);
    assert!(
        !ok && said.contains("--max-target-joints must be at least 1"),
        "{said}"
    );
}

#[tokio::test]
async fn json_logs_carry_a_span_per_session_and_sigterm_drains() {
    let mut server = ServerProcess::start(&["--log-format", "json"]);
    let (mut session, ready) = Client::open(&server.url, example("start.json")).await;
    session
        .send_audio(&wav_bytes("tests/data/speech/bobby.wav"))
        .await;
    session.send_example("end.json").await;
    assert_eq!(session.until_closed().await.closed, Closed::Code(1000));

    server.signal("-TERM");
    assert!(server.exits_cleanly());
    let mut logs = String::new();
    server
        .child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut logs)
        .unwrap();
    let lines: Vec<Value> = logs
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    let ended = lines
        .iter()
        .find(|l| l["fields"]["message"] == "session ended")
        .unwrap_or_else(|| panic!("no `session ended` in\n{logs}"));
    assert_eq!(ended["span"]["name"], "session");
    assert_eq!(ended["span"]["id"], ready["session"]);
    assert!(
        ended["span"]["peer"]
            .as_str()
            .unwrap()
            .starts_with("127.0.0.1:")
    );
    assert!(lines.iter().any(|l| l["fields"]["message"] == "stopped"));
    // The seconds of planning before the listener opens are not silent.
    let ready = lines
        .iter()
        .find(|l| l["fields"]["message"] == "model ready")
        .unwrap_or_else(|| panic!("no `model ready` in\n{logs}"));
    assert!(
        ready["fields"]["seconds"]
            .as_str()
            .unwrap()
            .parse::<f64>()
            .unwrap()
            > 0.0
    );
}
