//! The client side of a `recell.v1` connection, shared by `recell stream`
//! and `recell load`: connecting (API key, no Nagle), the `start`/`ready`
//! exchange, reading the server's messages, and the 20 ms audio schedule
//! that added latency is measured against.

use std::time::Duration;

use futures_util::stream::{SplitSink, SplitStream};
use futures_util::{SinkExt, StreamExt};
use serde::Deserialize;
use tokio::net::TcpStream;
use tokio::time::Instant;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

use crate::text::WordSpan;

pub type Socket = WebSocketStream<MaybeTlsStream<TcpStream>>;
pub type Writer = SplitSink<Socket, Message>;
pub type Reader = SplitStream<Socket>;

/// Why a session did not run to its `end`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConnectionError {
    #[error("cannot connect to {url}: {reason}")]
    Refused { url: String, reason: String },
    #[error("the server ended the session: {code}: {message}")]
    Server { code: String, message: String },
    #[error("the connection closed before the session ended")]
    Closed,
    #[error("{0}")]
    Protocol(String),
}

impl ConnectionError {
    /// Whether the server turned the session away rather than failing it.
    pub fn is_refusal(&self) -> bool {
        match self {
            Self::Refused { .. } => true,
            Self::Server { code, .. } => code == "server_full",
            _ => false,
        }
    }
}

/// The fields of server messages that clients here read.
#[derive(Debug, Clone, Deserialize)]
pub struct Incoming {
    #[serde(rename = "type")]
    pub kind: String,
    pub model: Option<String>,
    pub frame: Option<u64>,
    pub latency_frames: Option<u64>,
    pub fps: Option<f64>,
    pub skeleton: Option<serde_json::Value>,
    pub code: Option<String>,
    pub message: Option<String>,
    pub frames: Option<u64>,
    pub audio_seconds: Option<f64>,
    pub warnings: Option<u64>,
}

impl Incoming {
    fn into_error(self) -> ConnectionError {
        ConnectionError::Server {
            code: self.code.unwrap_or_default(),
            message: self.message.unwrap_or_default(),
        }
    }
}

/// A server message: JSON text, or a binary pose frame.
#[derive(Debug, Clone)]
pub enum Received {
    Json(Incoming),
    Binary(Vec<u8>),
}

/// Connects, sends `start`, and returns the halves and the `ready` message.
pub async fn open(
    url: &str,
    api_key: Option<&str>,
    start: &serde_json::Value,
) -> Result<(Writer, Reader, Incoming), ConnectionError> {
    let refused = |reason: String| ConnectionError::Refused {
        url: url.to_string(),
        reason,
    };
    let mut request = url
        .into_client_request()
        .map_err(|e| refused(e.to_string()))?;
    if let Some(key) = api_key {
        let value = format!("Bearer {key}")
            .parse()
            .map_err(|_| refused("the API key is not valid header text".into()))?;
        request.headers_mut().insert("authorization", value);
    }
    // Nagle's algorithm would hold small messages back for the peer's
    // delayed ACK (see the server).
    let (socket, _) = tokio_tungstenite::connect_async_with_config(request, None, true)
        .await
        .map_err(|e| refused(e.to_string()))?;
    let (mut writer, mut reader) = socket.split();
    writer
        .send(Message::text(start.to_string()))
        .await
        .map_err(|_| ConnectionError::Closed)?;
    match next(&mut reader).await {
        Some(Received::Json(ready)) if ready.kind == "ready" => Ok((writer, reader, ready)),
        Some(Received::Json(other)) if other.kind == "error" => Err(other.into_error()),
        Some(_) => Err(ConnectionError::Protocol(
            "the first reply was not `ready`".into(),
        )),
        None => Err(ConnectionError::Closed),
    }
}

/// The next message; `None` once the connection is closed.
pub async fn next(reader: &mut Reader) -> Option<Received> {
    while let Some(message) = reader.next().await {
        match message {
            Ok(Message::Text(text)) => {
                if let Ok(incoming) = serde_json::from_str(&text) {
                    return Some(Received::Json(incoming));
                }
            }
            Ok(Message::Binary(bytes)) => return Some(Received::Binary(bytes.to_vec())),
            Ok(Message::Close(_)) | Err(_) => return None,
            Ok(_) => {}
        }
    }
    None
}

/// How a session reached its `end`.
#[derive(Debug, Clone)]
pub struct Ended {
    /// The `end` message: frames sent, seconds of audio the server received.
    pub end: Incoming,
    /// The server was shutting down (`going_away`): it stopped reading the
    /// audio and finished the poses of what it had, so the session covers
    /// `end.audio_seconds`, possibly less than the client meant to send.
    pub going_away: bool,
}

/// Reads until `end`: passes every pose and warning on, returns how the
/// session ended, or the error that ended it.
pub async fn receive_until_end(
    reader: &mut Reader,
    mut on_message: impl FnMut(Received, Instant),
) -> Result<Ended, ConnectionError> {
    let mut going_away = false;
    while let Some(message) = next(reader).await {
        let arrived = Instant::now();
        match message {
            Received::Json(end) if end.kind == "end" => return Ok(Ended { end, going_away }),
            Received::Json(error) if error.kind == "error" => return Err(error.into_error()),
            Received::Json(warning)
                if warning.kind == "warning" && warning.code.as_deref() == Some("going_away") =>
            {
                going_away = true;
                on_message(Received::Json(warning), arrived);
            }
            message => on_message(message, arrived),
        }
    }
    Err(ConnectionError::Closed)
}

/// Audio cut into chunks of a fixed duration, chunk k due at k chunks
/// after the start.
#[derive(Debug, Clone, Copy)]
pub struct Schedule {
    pub chunk_samples: usize,
    pub total_samples: usize,
    pub chunk: Duration,
    pub sample_rate: u32,
}

impl Schedule {
    pub fn new(sample_rate: u32, total_samples: usize, chunk: Duration) -> Self {
        let chunk_samples = (sample_rate as f64 * chunk.as_secs_f64()).round().max(1.0) as usize;
        Self {
            chunk_samples,
            total_samples,
            chunk,
            sample_rate,
        }
    }

    pub fn chunks(&self) -> usize {
        self.total_samples.div_ceil(self.chunk_samples)
    }

    /// Sample range of chunk `index`.
    pub fn range(&self, index: usize) -> std::ops::Range<usize> {
        let first = index * self.chunk_samples;
        first..(first + self.chunk_samples).min(self.total_samples)
    }

    pub fn due(&self, start: Instant, index: usize) -> Instant {
        start + self.chunk * index as u32
    }

    /// When the audio that makes the pose of `frame` computable was due:
    /// the chunk that completes the audio up to the end of frame
    /// `frame + latency_frames`. `None` for the tail, which only the end of
    /// the stream makes computable.
    pub fn frame_computable_at(
        &self,
        start: Instant,
        frame: u64,
        latency_frames: u64,
        fps: f64,
    ) -> Option<Instant> {
        let samples = samples_to_compute(frame, latency_frames, self.sample_rate, fps) as usize;
        (samples <= self.total_samples).then(|| {
            self.due(
                start,
                samples.div_ceil(self.chunk_samples).saturating_sub(1),
            )
        })
    }

    /// Frames the whole stream gives (`floor(fps * samples / rate)`).
    pub fn frames(&self, fps: f64) -> u64 {
        (self.total_samples as f64 * fps / self.sample_rate as f64) as u64
    }
}

/// Samples the stream must have for the pose of `frame` to be computable:
/// the audio up to the end of frame `frame + latency_frames`.
pub fn samples_to_compute(frame: u64, latency_frames: u64, sample_rate: u32, fps: f64) -> u64 {
    ((frame + 1 + latency_frames) as f64 * sample_rate as f64 / fps).ceil() as u64
}

/// Sends a `words` message.
pub async fn send_words(writer: &mut Writer, words: &[WordSpan]) -> Result<(), ConnectionError> {
    let message = serde_json::json!({"type": "words", "words": words}).to_string();
    send(writer, Message::text(message)).await
}

/// Sends `end`.
pub async fn send_end(writer: &mut Writer) -> Result<(), ConnectionError> {
    writer
        .send(Message::text(r#"{"type":"end"}"#))
        .await
        .map_err(|_| ConnectionError::Closed)
}

/// Sends one message.
pub async fn send(writer: &mut Writer, message: Message) -> Result<(), ConnectionError> {
    writer
        .send(message)
        .await
        .map_err(|_| ConnectionError::Closed)
}
