//! Clients of a server that shuts down mid-stream: the server finishes each
//! session (`going_away`, the poses of the audio it received, `end`, close
//! 1001), `recell stream` saves those poses and exits with the cut-short
//! status, and `recell load` counts such sessions as drained, not failed,
//! with every frame of the audio the server received.

mod client;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use client::ServerProcess;
use recell::motion::bvh::Motion;
use serde_json::Value;

const BINARY: &str = env!("CARGO_BIN_EXE_recell");
/// 53 s of speech: far longer than the part streamed before the shutdown.
const LONG_SPEECH: &str = "../shared/data/speech-real/librivox_sonnet001.wav";

/// Reads the client's stderr until a line satisfies `flowing`, stops the
/// server with SIGINT, and returns all the client said.
fn shut_down_while(
    server: &ServerProcess,
    client: &mut std::process::Child,
    flowing: impl Fn(&str) -> bool,
) -> String {
    let lines = BufReader::new(client.stderr.take().unwrap())
        .lines()
        .map_while(Result::ok);
    let mut said = String::new();
    let mut stopped = false;
    for line in lines {
        said.push_str(&line);
        said.push('\n');
        if !stopped && flowing(&line) {
            server.signal("-INT");
            stopped = true;
        }
    }
    assert!(
        stopped,
        "the client ended before the server was stopped:\n{said}"
    );
    said
}

#[test]
fn a_stream_cut_by_a_shutdown_saves_its_poses_and_exits_3() {
    let mut server = ServerProcess::start(&[]);
    let out = tempfile::tempdir().unwrap();
    let bvh = out.path().join("cut.bvh");
    let mut stream = Command::new(BINARY)
        .args(["stream", LONG_SPEECH, "--url", &server.url, "--bvh"])
        .arg(&bvh)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Progress lines come once poses flow (the first after about 1.2 s of audio).
    let said = shut_down_while(&server, &mut stream, |line| line.contains("added latency"));
    let status = stream.wait().unwrap();
    assert_eq!(status.code(), Some(3), "{said}");
    assert!(
        said.contains("cut short: the server shut down during the stream"),
        "{said}"
    );
    assert!(said.contains("going_away"), "the warning is shown: {said}");
    assert!(
        said.contains(&format!("poses saved to {}", bvh.display())),
        "{said}"
    );
    let motion = Motion::read(&bvh).unwrap();
    let frames = motion.frame_count();
    assert!(
        said.contains(&format!(": {frames} frames for the ")),
        "{said}"
    );
    assert!(
        (30..53 * 30).contains(&frames),
        "some poses, not the whole recording: {frames}"
    );
    assert!(server.exits_cleanly());
}

#[test]
fn load_counts_sessions_a_shutdown_finished_as_drained() {
    let mut server = ServerProcess::start(&[]);
    let out = tempfile::tempdir().unwrap();
    let report_path = out.path().join("load.json");
    let mut load = Command::new(BINARY)
        .args([
            "load",
            "--url",
            &server.url,
            "--sessions",
            "3",
            "--duration",
            "60",
            "--json",
        ])
        .arg(&report_path)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The first progress line with poses in it.
    let said = shut_down_while(&server, &mut load, |line| {
        line.contains(" poses (") && !line.contains(": 0 poses")
    });
    assert!(load.wait().unwrap().success(), "{said}");
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(&report_path).unwrap()).unwrap();
    assert_eq!(report["drained"], 3, "{report:#}");
    assert_eq!(report["completed"], 0, "{report:#}");
    assert_eq!(report["errors"].as_array().unwrap().len(), 0, "{report:#}");
    assert_eq!(report["frames_missing"], 0, "{report:#}");
    assert_eq!(report["frames_duplicated"], 0, "{report:#}");
    let received = report["frames_received"].as_u64().unwrap();
    assert_eq!(received, report["frames_expected"].as_u64().unwrap());
    assert!(received > 0 && received < 3 * 60 * 30, "{report:#}");
    assert!(server.exits_cleanly());
}
