//! The `recell.v1` wire protocol (proto/PROTOCOL.md is its reference): the
//! messages a client sends and how they are parsed, the messages the server
//! sends, PCM decoding of audio messages, the binary pose frame, and the one
//! table that maps every error to its code and WebSocket close code.

use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::audio::wav::mix_to_mono;
use crate::engine::SessionHandle;
use crate::stream::{Pose, RotationFormat, Summary, Warning};
use crate::text::WordSpan;

pub const PROTOCOL: &str = "recell.v1";

/// Every way a session can fail, as the client sees it: the `code` of the
/// `error` message and the close code that follows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorCode {
    BadMessage,
    BadStart,
    NoStart,
    BadAudio,
    BadWords,
    AfterEnd,
    MessageTooLarge,
    SessionTooLong,
    IdleTimeout,
    TooFast,
    SlowReader,
    ServerFull,
    GoingAway,
    Internal,
}

impl ErrorCode {
    pub const ALL: [ErrorCode; 14] = [
        Self::BadMessage,
        Self::BadStart,
        Self::NoStart,
        Self::BadAudio,
        Self::BadWords,
        Self::AfterEnd,
        Self::MessageTooLarge,
        Self::SessionTooLong,
        Self::IdleTimeout,
        Self::TooFast,
        Self::SlowReader,
        Self::ServerFull,
        Self::GoingAway,
        Self::Internal,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::BadMessage => "bad_message",
            Self::BadStart => "bad_start",
            Self::NoStart => "no_start",
            Self::BadAudio => "bad_audio",
            Self::BadWords => "bad_words",
            Self::AfterEnd => "after_end",
            Self::MessageTooLarge => "message_too_large",
            Self::SessionTooLong => "session_too_long",
            Self::IdleTimeout => "idle_timeout",
            Self::TooFast => "too_fast",
            Self::SlowReader => "slow_reader",
            Self::ServerFull => "server_full",
            Self::GoingAway => "going_away",
            Self::Internal => "internal",
        }
    }

    /// The WebSocket close code sent after the error message. Standard codes
    /// where RFC 6455 has one, 4000-4099 for ours.
    pub fn close_code(self) -> u16 {
        match self {
            Self::BadMessage => 4000,
            Self::BadStart => 4001,
            Self::NoStart => 4002,
            Self::BadAudio => 4003,
            Self::BadWords => 4004,
            Self::AfterEnd => 4005,
            Self::SessionTooLong => 4007,
            Self::IdleTimeout => 4008,
            Self::TooFast => 4009,
            Self::SlowReader => 4010,
            Self::ServerFull => 4029,
            Self::MessageTooLarge => 1009,
            Self::GoingAway => 1001,
            Self::Internal => 1011,
        }
    }
}

/// A session-ending problem: what the client is told.
#[derive(Debug, Clone, PartialEq)]
pub struct Fault {
    pub code: ErrorCode,
    pub message: String,
}

impl Fault {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
        }
    }

    pub fn to_json(&self) -> String {
        error_json(self.code.name(), &self.message)
    }
}

/// The `error` message, also the body of a refused upgrade.
pub fn error_json(code: &str, message: &str) -> String {
    json!({"type": "error", "code": code, "message": message}).to_string()
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
pub enum Encoding {
    #[serde(rename = "pcm_s16le")]
    PcmS16le,
    #[serde(rename = "pcm_f32le")]
    PcmF32le,
}

impl Encoding {
    fn bytes_per_sample(self) -> usize {
        match self {
            Self::PcmS16le => 2,
            Self::PcmF32le => 4,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum PoseFormat {
    #[default]
    Json,
    Binary,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Pacing {
    /// Each pose as soon as it is computed.
    #[default]
    Asap,
    /// Poses at wall-clock 30 fps from the first audio on.
    Realtime,
}

impl Pacing {
    /// The wire name, as `start` spells it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Asap => "asap",
            Self::Realtime => "realtime",
        }
    }
}

/// The `start` message.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Start {
    pub sample_rate: u32,
    pub encoding: Encoding,
    #[serde(default = "one_channel")]
    pub channels: u16,
    #[serde(default)]
    pub pose_format: PoseFormat,
    #[serde(default)]
    pub rotation: RotationFormat,
    #[serde(default)]
    pub pacing: Pacing,
    #[serde(default)]
    pub transcript: bool,
    /// The rig to retarget onto: a server target's name, or a skeleton and
    /// joint map (`targets` resolves it).
    #[serde(default)]
    pub target: Option<serde_json::Value>,
    /// The model to serve the session with, by its server name; none: the
    /// server's default.
    #[serde(default)]
    pub model: Option<String>,
}

fn one_channel() -> u16 {
    1
}

/// A text message from the client.
#[derive(Debug, Clone, PartialEq)]
pub enum ClientMessage {
    Start(Start),
    Words(Vec<WordSpan>),
    End,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct WordsMessage {
    words: Vec<WordSpan>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EndMessage {}

impl ClientMessage {
    /// Parses a text message; the error names the field that was wrong.
    pub fn parse(text: &str) -> Result<ClientMessage, Fault> {
        let value: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| Fault::new(ErrorCode::BadMessage, format!("not JSON: {e}")))?;
        let Some(object) = value.as_object() else {
            return Err(Fault::new(
                ErrorCode::BadMessage,
                "a message must be a JSON object",
            ));
        };
        let kind = match object.get("type") {
            Some(serde_json::Value::String(kind)) => kind.clone(),
            Some(other) => {
                return Err(Fault::new(
                    ErrorCode::BadMessage,
                    format!("field `type` must be a string, not {other}"),
                ));
            }
            None => return Err(Fault::new(ErrorCode::BadMessage, "missing field `type`")),
        };
        let mut body = value;
        body.as_object_mut().expect("checked above").remove("type");
        match kind.as_str() {
            "start" => fields(body, ErrorCode::BadStart, "start").map(ClientMessage::Start),
            "words" => {
                let message: WordsMessage = fields(body, ErrorCode::BadWords, "words")?;
                Ok(ClientMessage::Words(message.words))
            }
            "end" => {
                fields::<EndMessage>(body, ErrorCode::BadMessage, "end").map(|_| ClientMessage::End)
            }
            other => Err(Fault::new(
                ErrorCode::BadMessage,
                format!("unknown message type {other:?} (expected start, words or end)"),
            )),
        }
    }
}

/// Reads a message's fields; a mistake is reported with its path.
fn fields<T: serde::de::DeserializeOwned>(
    body: serde_json::Value,
    code: ErrorCode,
    kind: &str,
) -> Result<T, Fault> {
    serde_path_to_error::deserialize(body).map_err(|error| {
        let path = error.path().to_string();
        let inner = error.into_inner();
        let place = if path == "." {
            String::new()
        } else {
            format!(" at `{path}`")
        };
        Fault::new(code, format!("bad `{kind}` message{place}: {inner}"))
    })
}

/// Decodes audio messages of the declared encoding to mono samples.
#[derive(Debug, Clone, Copy)]
pub struct PcmDecoder {
    encoding: Encoding,
    channels: usize,
}

impl PcmDecoder {
    pub fn new(encoding: Encoding, channels: u16) -> Self {
        Self {
            encoding,
            channels: channels as usize,
        }
    }

    /// Bytes of one sample frame (one sample of every channel).
    pub fn frame_bytes(&self) -> usize {
        self.encoding.bytes_per_sample() * self.channels
    }

    /// Mixes the channels down as WAV files are (`read_wav`), so a stream
    /// and a file of the same samples agree exactly; a message must hold
    /// whole sample frames.
    pub fn decode(&self, bytes: &[u8]) -> Result<Vec<f32>, Fault> {
        let frame = self.frame_bytes();
        if !bytes.len().is_multiple_of(frame) {
            return Err(Fault::new(
                ErrorCode::BadAudio,
                format!(
                    "an audio message of {} bytes does not hold whole sample frames of {frame} bytes \
                     ({} channel(s) of {:?})",
                    bytes.len(),
                    self.channels,
                    self.encoding
                ),
            ));
        }
        let interleaved: Vec<f32> = match self.encoding {
            Encoding::PcmS16le => bytes
                .chunks_exact(2)
                .map(|b| i16::from_le_bytes([b[0], b[1]]) as f32 / 32768.0)
                .collect(),
            Encoding::PcmF32le => bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        };
        Ok(mix_to_mono(interleaved, self.channels))
    }
}

/// The `ready` message.
pub fn ready_json(
    session: &str,
    start: &Start,
    model: &str,
    handle: &SessionHandle,
    skeleton: &serde_json::Value,
    target: Option<&str>,
) -> String {
    json!({
        "type": "ready",
        "protocol": PROTOCOL,
        "session": session,
        "model": model,
        "fps": handle.fps(),
        "latency_frames": handle.latency_frames(),
        "latency_ms": handle.latency_ms(),
        "sample_rate": start.sample_rate,
        "pose_format": start.pose_format,
        "rotation": start.rotation,
        "pacing": start.pacing,
        "target": target,
        "skeleton": skeleton,
    })
    .to_string()
}

pub fn warning_json(warning: &Warning) -> String {
    json!({"type": "warning", "code": warning.code.name(), "message": warning.message}).to_string()
}

/// The warning sent to every session when the server starts to shut down.
pub fn going_away_json(grace_seconds: f64) -> String {
    json!({
        "type": "warning",
        "code": "going_away",
        "message": format!(
            "the server is shutting down: input is no longer read, the poses of the audio received \
             are finished within {grace_seconds} s, then the connection closes (1001)"
        ),
    })
    .to_string()
}

pub fn end_json(summary: &Summary) -> String {
    json!({
        "type": "end",
        "frames": summary.frames,
        "audio_seconds": summary.audio_seconds,
        "warnings": summary.warnings,
    })
    .to_string()
}

/// Kind tag of the binary pose frame (its first little-endian u32).
pub const BINARY_POSE_KIND: u32 = 1;

/// The binary pose frame, all little-endian: u32 kind (1), u32 frame,
/// f32 time, f32 root[3], f32 rotations[joints x width].
pub fn pose_binary(pose: &Pose) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(24 + 4 * pose.rotations.len());
    bytes.extend(BINARY_POSE_KIND.to_le_bytes());
    bytes.extend((pose.frame as u32).to_le_bytes());
    bytes.extend((pose.time as f32).to_le_bytes());
    for value in pose.root.iter().chain(&pose.rotations) {
        bytes.extend(value.to_le_bytes());
    }
    bytes
}

/// Reads a binary pose frame back: its frame number and values (root
/// position, then `width` values per joint).
pub fn pose_from_binary(bytes: &[u8]) -> Result<(u64, Vec<f32>), String> {
    if bytes.len() < 24 || !bytes.len().is_multiple_of(4) {
        return Err(format!("a binary pose frame of {} bytes", bytes.len()));
    }
    let word = |at: usize| [bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]];
    if u32::from_le_bytes(word(0)) != BINARY_POSE_KIND {
        return Err("a binary message that is not a pose".into());
    }
    let frame = u32::from_le_bytes(word(4)) as u64;
    let values = bytes[12..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
    Ok((frame, values.collect()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn start_with_defaults() {
        let message =
            ClientMessage::parse(r#"{"type":"start","sample_rate":16000,"encoding":"pcm_s16le"}"#)
                .unwrap();
        let ClientMessage::Start(start) = message else {
            panic!("not a start: {message:?}")
        };
        assert_eq!(start.channels, 1);
        assert_eq!(start.pose_format, PoseFormat::Json);
        assert_eq!(start.pacing, Pacing::Asap);
        assert!(!start.transcript);
    }

    #[test]
    fn errors_name_the_field() {
        let fault =
            ClientMessage::parse(r#"{"type":"start","sample_rate":16000,"encoding":"mp3"}"#)
                .unwrap_err();
        assert_eq!(fault.code, ErrorCode::BadStart);
        assert!(fault.message.contains("`encoding`"), "{}", fault.message);
        let fault = ClientMessage::parse(
            r#"{"type":"words","words":[{"word":"a","start":0,"end":1},{"word":"b","start":"x","end":1}]}"#,
        )
        .unwrap_err();
        assert_eq!(fault.code, ErrorCode::BadWords);
        assert!(
            fault.message.contains("`words[1].start`"),
            "{}",
            fault.message
        );
        let fault = ClientMessage::parse(r#"{"type":"hello"}"#).unwrap_err();
        assert_eq!(fault.code, ErrorCode::BadMessage);
        assert!(fault.message.contains("\"hello\""), "{}", fault.message);
    }

    #[test]
    fn pcm_mixes_channels_and_refuses_partial_frames() {
        let decoder = PcmDecoder::new(Encoding::PcmS16le, 2);
        let bytes: Vec<u8> = [16384i16, -16384, 32767, 32767]
            .iter()
            .flat_map(|s| s.to_le_bytes())
            .collect();
        assert_eq!(
            decoder.decode(&bytes).unwrap(),
            vec![0.0, 32767.0 / 32768.0]
        );
        assert_eq!(
            decoder.decode(&bytes[..3]).unwrap_err().code,
            ErrorCode::BadAudio
        );
        let floats = PcmDecoder::new(Encoding::PcmF32le, 1);
        assert_eq!(floats.decode(&0.25f32.to_le_bytes()).unwrap(), vec![0.25]);
    }

    #[test]
    fn binary_poses_read_back() {
        let pose = Pose::from_features(
            7,
            30.0,
            vec![1.0, 2.0, 3.0, 0.1, 0.2, 0.3],
            RotationFormat::Rotvec,
        );
        let (frame, values) = pose_from_binary(&pose_binary(&pose)).unwrap();
        assert_eq!(frame, 7);
        assert_eq!(values, pose.features);
        assert!(pose_from_binary(&[0; 10]).is_err());
    }

    #[test]
    fn close_codes_are_distinct() {
        let mut codes: Vec<u16> = ErrorCode::ALL.iter().map(|c| c.close_code()).collect();
        codes.sort_unstable();
        codes.dedup();
        assert_eq!(codes.len(), ErrorCode::ALL.len());
    }
}
