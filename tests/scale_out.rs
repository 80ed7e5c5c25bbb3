//! Scale-out on one machine: three `recell serve` replicas behind HAProxy
//! (least connections, WebSocket upgrade, health checks on `/readyz`),
//! `recell load` through the balancer, and one replica stopped with SIGTERM
//! in the middle of the load. Its sessions are drained (`going_away`, every
//! pose of the audio they sent, `end`), new sessions go to the other
//! replicas, and no frame is lost or duplicated anywhere. Loopback only;
//! needs Debian's `haproxy` (scripts/setup-system installs it).

mod client;

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use client::ServerProcess;
use serde_json::Value;

const BINARY: &str = env!("CARGO_BIN_EXE_recell");

/// host:port of a replica, from its stream URL.
fn address(server: &ServerProcess) -> String {
    server
        .url
        .trim_start_matches("ws://")
        .trim_end_matches("/v1/stream")
        .to_string()
}

/// One metric of a server's `/metrics` (0 when absent or unreachable).
fn metric(address: &str, name: &str) -> f64 {
    let Ok(mut stream) = TcpStream::connect(address) else {
        return 0.0;
    };
    let request = format!("GET /metrics HTTP/1.0\r\nHost: {address}\r\n\r\n");
    let mut text = String::new();
    if stream.write_all(request.as_bytes()).is_err() || stream.read_to_string(&mut text).is_err() {
        return 0.0;
    }
    text.lines()
        .find_map(|line| line.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
        .unwrap_or(0.0)
}

/// Polls `condition` until it holds; fails after `patience`.
fn wait_until(what: &str, patience: Duration, mut condition: impl FnMut() -> bool) {
    let deadline = Instant::now() + patience;
    while !condition() {
        assert!(Instant::now() < deadline, "timed out waiting until {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// HAProxy in front of `replicas` on 127.0.0.1:`port`: least connections,
/// a replica answering 503 on `/readyz` (draining, full) takes no new
/// sessions, a refused connection is retried on another replica, and open
/// WebSockets may last an hour.
fn haproxy(port: u16, replicas: &[String], folder: &Path) -> Balancer {
    let servers: String = replicas
        .iter()
        .enumerate()
        .map(|(i, address)| format!("  server replica{i} {address} check\n"))
        .collect();
    let config = format!(
        "global\n  maxconn 1000\n\
         defaults\n  mode http\n  timeout connect 2s\n  timeout client 30s\n  timeout server 30s\n\
         \x20 timeout tunnel 1h\n  option redispatch\n  retries 3\n\
         frontend recell\n  bind 127.0.0.1:{port}\n  default_backend replicas\n\
         backend replicas\n  balance leastconn\n  option httpchk GET /readyz\n\
         \x20 http-check expect status 200\n  default-server inter 300ms fall 1 rise 2\n{servers}"
    );
    let path = folder.join("haproxy.cfg");
    std::fs::write(&path, config).unwrap();
    let balancer = Command::new("haproxy")
        .args(["-db", "-f"])
        .arg(&path)
        .stdout(Stdio::null())
        .spawn()
        .map(Balancer)
        .expect("haproxy is not installed (scripts/setup-system installs it)");
    let address = format!("127.0.0.1:{port}");
    wait_until("HAProxy listens", Duration::from_secs(10), || {
        TcpStream::connect(&address).is_ok()
    });
    balancer
}

/// The HAProxy process, stopped when dropped.
struct Balancer(Child);

impl Drop for Balancer {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `recell load` through the balancer, its report written to `report`.
fn load(url: &str, sessions: usize, seconds: u32, report: &Path) -> Child {
    Command::new(BINARY)
        .args(["load", "--url", url, "--sessions", &sessions.to_string()])
        .args(["--duration", &seconds.to_string(), "--json"])
        .arg(report)
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

fn report(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn assert_every_frame_once(report: &Value) {
    assert_eq!(report["errors"].as_array().unwrap().len(), 0, "{report:#}");
    assert_eq!(report["rejected"], 0, "{report:#}");
    assert_eq!(report["frames_missing"], 0, "{report:#}");
    assert_eq!(report["frames_duplicated"], 0, "{report:#}");
    assert_eq!(report["frames_out_of_order"], 0, "{report:#}");
    assert_eq!(
        report["frames_received"], report["frames_expected"],
        "{report:#}"
    );
}

#[test]
fn a_replica_drains_behind_haproxy_without_losing_a_frame() {
    let mut replicas: Vec<ServerProcess> = (0..3).map(|_| ServerProcess::start(&[])).collect();
    let addresses: Vec<String> = replicas.iter().map(address).collect();
    let scratch = tempfile::tempdir().unwrap();
    let port = free_port();
    let _balancer = haproxy(port, &addresses, scratch.path());
    let url = format!("ws://127.0.0.1:{port}/v1/stream");

    let first_report = scratch.path().join("first.json");
    let mut first = load(&url, 6, 20, &first_report);
    wait_until(
        "every replica holds sessions",
        Duration::from_secs(30),
        || {
            addresses
                .iter()
                .all(|a| metric(a, "recell_sessions_active") >= 1.0)
        },
    );
    let on_stopped = metric(&addresses[0], "recell_sessions_active");
    replicas[0].signal("-TERM");
    assert!(
        replicas[0].exits_cleanly(),
        "the replica drains and exits 0"
    );

    // Sessions opened after the drain land on the replicas still up.
    let second_report = scratch.path().join("second.json");
    assert!(load(&url, 3, 3, &second_report).wait().unwrap().success());
    assert!(first.wait().unwrap().success());

    let first = report(&first_report);
    assert_every_frame_once(&first);
    assert_eq!(first["drained"], on_stopped, "{first:#}");
    assert_eq!(
        first["completed"].as_f64().unwrap(),
        6.0 - on_stopped,
        "{first:#}"
    );
    let second = report(&second_report);
    assert_every_frame_once(&second);
    assert_eq!(second["completed"], 3, "{second:#}");
    let started: f64 = addresses[1..]
        .iter()
        .map(|a| metric(a, "recell_sessions_started_total"))
        .sum();
    assert_eq!(started, 6.0 - on_stopped + 3.0);

    for replica in &mut replicas[1..] {
        replica.signal("-TERM");
        assert!(replica.exits_cleanly());
    }
}
