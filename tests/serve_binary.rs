//! `recell serve` as a process: an installed copy finds the model beside
//! itself, JSON logs carry one span per session, and SIGTERM drains and
//! exits 0.

mod client;

use std::io::{BufRead, BufReader, Read};
use std::path::Path;
use std::process::{Command, Stdio};

use client::{Client, Closed, example, wav_bytes};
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

#[tokio::test]
async fn json_logs_carry_a_span_per_session_and_sigterm_drains() {
    let mut server = Command::new(BINARY)
        .args(["serve", "--addr", "127.0.0.1:0", "--log-format", "json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(server.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let url = line
        .split_whitespace()
        .find(|word| word.starts_with("ws://"))
        .unwrap_or_else(|| panic!("no URL in {line:?}"))
        .trim_end_matches(')')
        .to_string();
    let (mut session, ready) = Client::open(&url, example("start.json")).await;
    session
        .send_audio(&wav_bytes("tests/data/speech/bobby.wav"))
        .await;
    session.send_example("end.json").await;
    assert_eq!(session.until_closed().await.closed, Closed::Code(1000));

    let status = Command::new("kill")
        .args(["-TERM", &server.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    assert!(server.wait().unwrap().success());
    let mut logs = String::new();
    server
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
}
