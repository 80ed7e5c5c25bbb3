//! Test side of the server tests: a server on 127.0.0.1:0 that the test
//! stops, a tokio-tungstenite client that records everything it receives,
//! a bare HTTP GET, audio helpers, and the default model's server that most
//! tests start.

// Each test crate that includes this module uses a part of it.
#![allow(dead_code)]

use std::net::SocketAddr;
use std::path::Path;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::{self, Message};
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

use recell::audio::Pcm;
use recell::model::Model;
use recell::server::{NamedModel, ServerConfig};
use recell::stream::{RotationFormat, generate};

pub struct TestServer {
    pub addr: SocketAddr,
    shutdown: oneshot::Sender<()>,
    task: JoinHandle<anyhow::Result<()>>,
}

impl TestServer {
    /// A server of one model, under its bundle's name.
    pub async fn start(config: ServerConfig, model: Arc<Model>) -> TestServer {
        Self::serving(config, vec![model.into()]).await
    }

    /// A server of several models, the first the default.
    pub async fn serving(config: ServerConfig, models: Vec<NamedModel>) -> TestServer {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (shutdown, signal) = oneshot::channel::<()>();
        let task = tokio::spawn(recell::server::run(config, models, listener, async {
            let _ = signal.await;
        }));
        TestServer {
            addr,
            shutdown,
            task,
        }
    }

    pub fn url(&self) -> String {
        format!("ws://{}/v1/stream", self.addr)
    }

    pub async fn metrics(&self) -> String {
        http_get(self.addr, "/metrics").await.1
    }

    /// The value of one sample (`name{labels}`) of /metrics; 0 if absent.
    pub async fn metric(&self, name: &str) -> f64 {
        self.metrics()
            .await
            .lines()
            .find_map(|line| line.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
            .unwrap_or(0.0)
    }

    /// Waits until the metric reads `value` (the server acts on its own
    /// time after a client vanishes); fails after 10 s.
    pub async fn wait_for_metric(&self, name: &str, value: f64) {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            let current = self.metric(name).await;
            if current == value {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "{name} is {current}, not {value}"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Signals shutdown and waits for the server to exit.
    pub async fn stop(self) {
        self.stop_in_background().await.unwrap().unwrap();
    }

    pub fn stop_in_background(self) -> JoinHandle<anyhow::Result<()>> {
        let _ = self.shutdown.send(());
        self.task
    }
}

/// How the connection ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Closed {
    Code(u16),
    /// No close frame: the connection dropped.
    Dropped,
}

#[derive(Debug, Clone)]
pub enum Received {
    Text(String),
    Binary(Vec<u8>),
    Closed(Closed),
}

impl Received {
    pub fn text(&self) -> String {
        match self {
            Received::Text(text) => text.clone(),
            other => panic!("expected a text message, got {other:?}"),
        }
    }
}

/// Everything a connection received until it closed.
pub struct Transcript {
    /// Text messages, parsed.
    pub messages: Vec<Value>,
    texts: Vec<(String, Instant)>,
    binaries: Vec<Vec<u8>>,
    pub closed: Closed,
}

impl Transcript {
    /// The `pose` messages as sent.
    pub fn pose_lines(&self) -> Vec<String> {
        self.texts
            .iter()
            .filter(|(text, _)| text.starts_with("{\"type\":\"pose\""))
            .map(|(text, _)| text.clone())
            .collect()
    }

    pub fn poses_with_arrival(&self) -> Vec<(Value, Instant)> {
        self.texts
            .iter()
            .filter(|(text, _)| text.starts_with("{\"type\":\"pose\""))
            .map(|(text, at)| (serde_json::from_str(text).unwrap(), *at))
            .collect()
    }

    pub fn binary_frames(&self) -> &[Vec<u8>] {
        &self.binaries
    }

    fn of_type(&self, kind: &str) -> Option<&Value> {
        self.messages.iter().find(|m| m["type"] == kind)
    }

    pub fn error(&self) -> Option<&Value> {
        self.of_type("error")
    }

    pub fn end(&self) -> Option<&Value> {
        self.of_type("end")
    }
}

pub struct Client {
    ws: WebSocketStream<MaybeTlsStream<TcpStream>>,
}

impl Client {
    pub async fn connect(url: &str) -> Client {
        Self::connect_with(url, &[]).await
    }

    pub async fn connect_with(url: &str, headers: &[(&str, &str)]) -> Client {
        let (ws, _) = tokio_tungstenite::connect_async(request(url, headers))
            .await
            .unwrap();
        Client { ws }
    }

    /// Connects and sends `start`; returns the client and its `ready`.
    pub async fn open(url: &str, start: Value) -> (Client, Value) {
        Self::open_with(url, &[], start).await
    }

    /// As `open`, with extra request headers.
    pub async fn open_with(url: &str, headers: &[(&str, &str)], start: Value) -> (Client, Value) {
        let mut client = Self::connect_with(url, headers).await;
        client.send_json(start).await;
        let ready = client.json().await;
        assert_eq!(ready["type"], "ready", "{ready}");
        (client, ready)
    }

    /// The HTTP status and body of a refused upgrade.
    pub async fn refused(url: &str, headers: &[(&str, &str)]) -> (u16, String) {
        match tokio_tungstenite::connect_async(request(url, headers)).await {
            Err(tungstenite::Error::Http(response)) => {
                let body = response.body().clone().unwrap_or_default();
                (response.status().as_u16(), String::from_utf8(body).unwrap())
            }
            Err(other) => panic!("refused with {other}"),
            Ok(_) => panic!("the upgrade was accepted"),
        }
    }

    pub async fn send_text(&mut self, text: &str) {
        self.ws.send(Message::text(text)).await.unwrap();
    }

    pub async fn send_json(&mut self, value: Value) {
        self.send_text(&value.to_string()).await;
    }

    /// Sends a file of proto/examples as it is.
    pub async fn send_example(&mut self, file: &str) {
        self.send_json(example(file)).await;
    }

    pub async fn send_audio(&mut self, bytes: &[u8]) {
        assert!(
            self.try_send_audio(bytes).await,
            "the server closed the connection"
        );
    }

    /// Whether the audio could be sent.
    pub async fn try_send_audio(&mut self, bytes: &[u8]) -> bool {
        self.ws.send(Message::binary(bytes.to_vec())).await.is_ok()
    }

    /// Sends `bytes` in chunks at `bytes_per_second`, on schedule.
    pub async fn send_paced(&mut self, bytes: &[u8], chunk: usize, bytes_per_second: usize) {
        let started = Instant::now();
        for (index, part) in bytes.chunks(chunk).enumerate() {
            let due =
                started + Duration::from_secs_f64((index * chunk) as f64 / bytes_per_second as f64);
            tokio::time::sleep_until(due).await;
            self.send_audio(part).await;
        }
    }

    /// Waits for the server's keepalive ping, skipping data messages.
    pub async fn wait_for_ping(&mut self) {
        loop {
            match self.ws.next().await {
                Some(Ok(Message::Ping(_))) => return,
                Some(Ok(_)) => continue,
                other => panic!("no ping before {other:?}"),
            }
        }
    }

    /// The next data message or the close.
    pub async fn next(&mut self) -> Received {
        loop {
            match self.ws.next().await {
                Some(Ok(Message::Text(text))) => return Received::Text(text.to_string()),
                Some(Ok(Message::Binary(bytes))) => return Received::Binary(bytes.to_vec()),
                Some(Ok(Message::Close(frame))) => {
                    let code = frame.map_or(Closed::Dropped, |f| Closed::Code(f.code.into()));
                    return Received::Closed(code);
                }
                Some(Ok(_)) => continue,
                Some(Err(_)) | None => return Received::Closed(Closed::Dropped),
            }
        }
    }

    /// The next message, which must be JSON text.
    pub async fn json(&mut self) -> Value {
        serde_json::from_str(&self.next().await.text()).unwrap()
    }

    pub async fn until_closed(&mut self) -> Transcript {
        let mut transcript = Transcript {
            messages: Vec::new(),
            texts: Vec::new(),
            binaries: Vec::new(),
            closed: Closed::Dropped,
        };
        loop {
            match self.next().await {
                Received::Text(text) => {
                    transcript
                        .messages
                        .push(serde_json::from_str(&text).unwrap());
                    transcript.texts.push((text, Instant::now()));
                }
                Received::Binary(bytes) => transcript.binaries.push(bytes),
                Received::Closed(closed) => {
                    transcript.closed = closed;
                    return transcript;
                }
            }
        }
    }
}

/// A message of proto/examples.
pub fn example(file: &str) -> Value {
    let text = std::fs::read_to_string(Path::new("proto/examples").join(file)).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn request(url: &str, headers: &[(&str, &str)]) -> tungstenite::handshake::client::Request {
    let mut request = url.into_client_request().unwrap();
    for (name, value) in headers {
        let name: tungstenite::http::HeaderName = name.parse().unwrap();
        request.headers_mut().insert(name, value.parse().unwrap());
    }
    request
}

/// GET over a fresh connection: status and body.
pub async fn http_get(addr: SocketAddr, path: &str) -> (u16, String) {
    let (status, _, body) = http_get_with(addr, path, &[]).await;
    (status, body)
}

/// GET with extra request headers: status, response headers (lower-cased
/// names) and body.
pub async fn http_get_with(
    addr: SocketAddr,
    path: &str,
    headers: &[(&str, &str)],
) -> (u16, Vec<(String, String)>, String) {
    let mut stream = TcpStream::connect(addr).await.unwrap();
    let extra: String = headers
        .iter()
        .map(|(name, value)| format!("{name}: {value}\r\n"))
        .collect();
    let request =
        format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\n{extra}Connection: close\r\n\r\n");
    stream.write_all(request.as_bytes()).await.unwrap();
    let mut response = String::new();
    stream.read_to_string(&mut response).await.unwrap();
    let status = response[9..12].parse().unwrap();
    let (head, body) = response.split_once("\r\n\r\n").unwrap_or((&response, ""));
    let response_headers = head
        .lines()
        .skip(1)
        .filter_map(|line| line.split_once(':'))
        .map(|(name, value)| (name.trim().to_lowercase(), value.trim().to_string()))
        .collect();
    (status, response_headers, body.to_string())
}

/// Streams a 16-bit WAV's samples in 20 ms chunks (at 48 kHz) after
/// `start`, then `end`; returns `ready` and what followed.
pub async fn stream_wav(server: &TestServer, wav: &str, start: Value) -> (Value, Transcript) {
    let (mut client, ready) = Client::open(&server.url(), start).await;
    for chunk in wav_bytes(wav).chunks(1920) {
        client.send_audio(chunk).await;
    }
    client.send_json(serde_json::json!({"type": "end"})).await;
    (ready, client.until_closed().await)
}

/// The samples of a 16-bit WAV file as little-endian bytes.
pub fn wav_bytes(path: &str) -> Vec<u8> {
    let mut reader = hound::WavReader::open(path).unwrap();
    assert_eq!(reader.spec().bits_per_sample, 16);
    reader
        .samples::<i16>()
        .flat_map(|s| s.unwrap().to_le_bytes())
        .collect()
}

/// `seconds` of 16-bit mono silence.
pub fn silence_s16(rate: u32, seconds: f64) -> Vec<u8> {
    vec![0; 2 * (rate as f64 * seconds).round() as usize]
}

/// The JSON lines `recell generate --format jsonl` writes.
pub fn generated_lines(wav: &str, words: Option<&str>, rotation: &str) -> Vec<String> {
    let out = tempfile::tempdir().unwrap();
    let path = out.path().join("poses.jsonl");
    let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_recell"));
    command
        .args(["generate", wav, "--rotation", rotation, "-o"])
        .arg(&path);
    if let Some(words) = words {
        command.args(["--words", words]);
    }
    let status = command.status().unwrap();
    assert!(status.success());
    read_lines(&path)
}

/// The lines of a text file.
pub fn read_lines(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect()
}

/// `recell serve` as a child process on a free port; killed when dropped
/// (a failing test leaves no server behind).
pub struct ServerProcess {
    pub child: std::process::Child,
    /// `ws://127.0.0.1:PORT/v1/stream`
    pub url: String,
}

impl ServerProcess {
    /// Starts the binary with `args` after `serve --addr 127.0.0.1:0` and
    /// reads the URL it prints once it serves; stderr is piped.
    pub fn start(args: &[&str]) -> Self {
        use std::io::BufRead;
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_recell"))
            .args(["serve", "--addr", "127.0.0.1:0"])
            .args(args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let mut line = String::new();
        std::io::BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let url = line
            .split_whitespace()
            .find(|word| word.starts_with("ws://"))
            .unwrap_or_else(|| panic!("no URL in {line:?}"))
            .trim_end_matches(')')
            .to_string();
        Self { child, url }
    }

    /// Sends `signal` (`-TERM`, `-INT`) to the server.
    pub fn signal(&self, signal: &str) {
        let status = std::process::Command::new("kill")
            .args([signal, &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(status.success());
    }

    /// Waits for the server to exit; whether it exited with status 0.
    pub fn exits_cleanly(&mut self) -> bool {
        self.child.wait().unwrap().success()
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The default model, loaded once per test binary, planned for the batch
/// sizes the tests' servers use.
pub fn default_model() -> Arc<Model> {
    static MODEL: OnceLock<Arc<Model>> = OnceLock::new();
    MODEL
        .get_or_init(|| {
            Arc::new(Model::load(Path::new("models/default"), &[1, 8, 32, 128]).unwrap())
        })
        .clone()
}

/// The JSON pose lines that offline generation with the default model gives
/// a recording without a transcript.
pub fn offline_lines(pcm: &Pcm) -> Vec<String> {
    let generation = generate(
        &default_model(),
        pcm,
        None,
        RotationFormat::EulerZxyDeg,
        None,
    );
    generation
        .unwrap()
        .poses
        .iter()
        .map(|p| p.to_json())
        .collect()
}

/// A server of the default model in this process, beside the other tests'
/// servers: its CPU time is theirs too, so admission by measured load is off
/// unless a test sets it.
pub async fn server(flags: &[&str]) -> TestServer {
    let mut flags = flags.to_vec();
    if !flags.contains(&"--max-cpu-load") {
        flags.extend(["--max-cpu-load", "0"]);
    }
    let config = ServerConfig::from_flags(flags).unwrap();
    TestServer::start(config, default_model()).await
}

/// A start for 16-bit mono audio at 48 kHz without a transcript.
pub fn no_transcript() -> Value {
    json!({"type": "start", "sample_rate": 48000, "encoding": "pcm_s16le"})
}

/// Equal line lists; on failure says where they part, without printing
/// thousands of numbers.
pub fn assert_same_lines(actual: &[String], expected: &[String]) {
    let short = |line: Option<&String>| line.map(|l| l.chars().take(160).collect::<String>());
    if let Some(at) =
        (0..actual.len().max(expected.len())).find(|&i| actual.get(i) != expected.get(i))
    {
        panic!(
            "{} lines, {} expected; first difference at line {at}:\n  got      {:?}\n  expected {:?}",
            actual.len(),
            expected.len(),
            short(actual.get(at)),
            short(expected.get(at))
        );
    }
}
