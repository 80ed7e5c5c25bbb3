//! `recell stream`: one recording streamed to a server, at real-time pace
//! (20 ms chunks on a fixed schedule) or as fast as the server takes it,
//! with its words sent first, or live audio (the microphone) sent as it
//! comes; the poses that come back, as BVH and/or JSON lines.
//!
//! The client asks for binary rotation-vector poses: those are the model's
//! own numbers as f32, so the JSON lines (in any rotation format) and the
//! BVH made from them here are exactly what `recell generate` writes for the
//! same input.

use std::collections::VecDeque;
use std::time::Duration;

use serde_json::json;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio::time::{Instant, sleep_until};
use tokio_tungstenite::tungstenite::Message;

use super::connection::{
    ConnectionError, Received, Schedule, Writer, open, receive_until_end, samples_to_compute, send,
    send_end, send_words,
};
use crate::motion::Skeleton;
use crate::stream::{Pose, RotationFormat};
use crate::text::WordSpan;

/// How fast the client sends a recording's audio (the protocol's `pacing`,
/// when the server releases poses, is another matter).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SendSpeed {
    /// 20 ms of audio every 20 ms, as a live source would.
    Realtime,
    /// As fast as the server reads it.
    Fastest,
}

#[derive(Debug, Clone)]
pub struct StreamPlan {
    pub url: String,
    pub api_key: Option<String>,
    pub sample_rate: u32,
    pub words: Option<Vec<WordSpan>>,
    /// Rotation format of the poses returned.
    pub rotation: RotationFormat,
    /// The server model to ask for; none: the server's default.
    pub model: Option<String>,
}

/// Where the audio comes from (mono samples at the plan's rate).
pub enum Audio {
    /// A whole recording, sent at `pace`.
    Recording { samples: Vec<f32>, speed: SendSpeed },
    /// Live audio, each chunk sent as it comes; the stream ends when the
    /// sending side closes.
    Live {
        chunks: mpsc::Receiver<LiveChunk>,
        /// Starts the source once the server is ready, so that nothing it
        /// captures waits for the connection. Called on the runtime, it may
        /// block while the device opens (a few milliseconds).
        start: Box<dyn FnOnce() + Send>,
    },
}

/// Live audio and when it was heard.
#[derive(Debug, Clone)]
pub struct LiveChunk {
    pub samples: Vec<f32>,
    /// When the sound of its first sample reached the microphone (by the
    /// device's capture timestamps).
    pub heard_at: std::time::Instant,
}

/// What a finished stream gave.
#[derive(Debug, Clone)]
pub struct Streamed {
    /// The model that served the stream (`ready.model`), and how many frames
    /// its poses trail their audio by.
    pub model: String,
    pub latency_frames: u64,
    pub poses: Vec<Pose>,
    pub skeleton: Skeleton,
    pub fps: f64,
    pub warnings: Vec<String>,
    pub audio_seconds: f64,
    /// The server shut down during the stream (`going_away`): the poses
    /// cover the `audio_seconds` it received, which may be less than the
    /// audio there was to send.
    pub cut_short: bool,
    /// Added latency of each live frame (real-time pace and live audio),
    /// seconds.
    pub latencies: Vec<f64>,
    /// Live audio only: for each live frame, the time from the end of its
    /// sound at the microphone to its pose here, seconds: the model's
    /// latency, the capture path, the network and what the server adds.
    pub heard_latencies: Vec<f64>,
}

/// Live counts for a status line.
#[derive(Debug, Clone, Copy, Default)]
pub struct Status {
    pub frames: u64,
    /// Added latency of the latest live frame (real-time pace).
    pub latency: Option<Duration>,
}

const CHUNK: Duration = Duration::from_millis(20);

/// Streams the audio and collects its poses; `on_status` is told of every
/// pose.
pub async fn stream(
    plan: &StreamPlan,
    audio: Audio,
    mut on_status: impl FnMut(Status),
) -> Result<Streamed, ConnectionError> {
    let start = json!({"type": "start", "sample_rate": plan.sample_rate, "encoding": "pcm_f32le",
                       "pose_format": "binary", "rotation": "rotvec",
                       "transcript": plan.words.is_some(), "model": plan.model});
    let (mut writer, mut reader, ready) = open(&plan.url, plan.api_key.as_deref(), &start).await?;
    let fps = ready.fps.unwrap_or(30.0);
    let latency_frames = ready.latency_frames.unwrap_or(0);
    let skeleton = ready
        .skeleton
        .as_ref()
        .and_then(|s| Skeleton::from_json(&s.to_string()).ok())
        .ok_or_else(|| ConnectionError::Protocol("`ready` has no usable skeleton".into()))?;
    if let Some(words) = &plan.words {
        send_words(&mut writer, words).await?;
    }
    let (mut clock, sender) = start_sending(audio, plan.sample_rate, writer);
    let mut streamed = Streamed {
        model: ready.model.clone().unwrap_or_default(),
        latency_frames,
        poses: Vec::new(),
        skeleton,
        fps,
        warnings: Vec::new(),
        audio_seconds: 0.0,
        cut_short: false,
        latencies: Vec::new(),
        heard_latencies: Vec::new(),
    };
    let mut problem = None;
    let end = receive_until_end(&mut reader, |message, arrived| match message {
        Received::Binary(bytes) => match pose_from_binary(&bytes, fps, plan.rotation) {
            Ok(pose) => {
                let times = clock.times_of(pose.frame, latency_frames, fps);
                let latency = times.computable.map(|due| arrived - due);
                streamed.latencies.extend(latency.map(|l| l.as_secs_f64()));
                let heard = times.heard.map(|heard| arrived.into_std() - heard);
                streamed
                    .heard_latencies
                    .extend(heard.map(|l| l.as_secs_f64()));
                streamed.poses.push(pose);
                on_status(Status {
                    frames: streamed.poses.len() as u64,
                    latency,
                });
            }
            Err(error) => problem = problem.take().or(Some(error)),
        },
        Received::Json(warning) if warning.kind == "warning" => streamed.warnings.push(format!(
            "{}: {}",
            warning.code.unwrap_or_default(),
            warning.message.unwrap_or_default()
        )),
        Received::Json(_) => {}
    })
    .await;
    // A session the server ended early, or finished because it shut down,
    // no longer reads the audio the sender still has.
    let finished_early = end.as_ref().map_or(true, |ended| ended.going_away);
    if finished_early {
        sender.abort();
    }
    let ended = end?;
    if let Some(problem) = problem {
        return Err(problem);
    }
    if !finished_early {
        sender.await.map_err(|_| ConnectionError::Closed)??;
    }
    streamed.audio_seconds = ended.end.audio_seconds.unwrap_or_default();
    streamed.cut_short = ended.going_away;
    Ok(streamed)
}

/// Starts the task that sends the audio, then `end`; returns the clock that
/// says when each frame's audio went out.
fn start_sending(
    audio: Audio,
    sample_rate: u32,
    writer: Writer,
) -> (SendClock, JoinHandle<Result<(), ConnectionError>>) {
    match audio {
        Audio::Recording { samples, speed } => {
            let schedule = Schedule::new(sample_rate, samples.len(), CHUNK);
            let started = Instant::now();
            let clock = match speed {
                SendSpeed::Realtime => SendClock::Schedule { schedule, started },
                SendSpeed::Fastest => SendClock::Untimed,
            };
            let sender = send_recording(samples, speed, schedule, started, writer);
            (clock, tokio::spawn(sender))
        }
        Audio::Live { chunks, start } => {
            start();
            let (sent_out, sent) = mpsc::unbounded_channel();
            let clock = SendClock::Sent {
                sent,
                pending: VecDeque::new(),
                sample_rate,
            };
            (clock, tokio::spawn(send_live(chunks, sent_out, writer)))
        }
    }
}

/// When the audio that made a frame computable went out, and for live audio
/// when the end of the frame's own sound was heard (live frames only).
struct FrameTimes {
    computable: Option<Instant>,
    heard: Option<std::time::Instant>,
}

/// A live chunk as sent: samples `start..end` of the stream.
#[derive(Debug, Clone, Copy)]
struct SentChunk {
    start: u64,
    end: u64,
    sent_at: Instant,
    heard_at: std::time::Instant,
}

/// When each frame's audio was heard and went out.
enum SendClock {
    /// A recording at real-time pace: its fixed schedule.
    Schedule {
        schedule: Schedule,
        started: Instant,
    },
    /// Live audio: every chunk, as sent.
    Sent {
        sent: mpsc::UnboundedReceiver<SentChunk>,
        pending: VecDeque<SentChunk>,
        sample_rate: u32,
    },
    /// As fast as the server reads: no latency to speak of.
    Untimed,
}

impl SendClock {
    /// Nothing for the tail, which only the end of the stream made computable.
    fn times_of(&mut self, frame: u64, latency_frames: u64, fps: f64) -> FrameTimes {
        match self {
            Self::Schedule { schedule, started } => FrameTimes {
                computable: schedule.frame_computable_at(*started, frame, latency_frames, fps),
                heard: None,
            },
            Self::Sent {
                sent,
                pending,
                sample_rate,
            } => {
                while let Ok(chunk) = sent.try_recv() {
                    pending.push_back(chunk);
                }
                let needed = samples_to_compute(frame, latency_frames, *sample_rate, fps);
                let sound_end = samples_to_compute(frame, 0, *sample_rate, fps);
                // Poses come in frame order: chunks that end before this
                // frame's own sound does are done with.
                while pending.front().is_some_and(|chunk| chunk.end < sound_end) {
                    pending.pop_front();
                }
                let computable = pending
                    .iter()
                    .find(|chunk| chunk.end >= needed)
                    .map(|chunk| chunk.sent_at);
                let heard = pending
                    .front()
                    .filter(|_| computable.is_some())
                    .map(|chunk| {
                        let into_chunk = (sound_end - chunk.start) as f64 / *sample_rate as f64;
                        chunk.heard_at + Duration::from_secs_f64(into_chunk)
                    });
                FrameTimes { computable, heard }
            }
            Self::Untimed => FrameTimes {
                computable: None,
                heard: None,
            },
        }
    }
}

/// Sends the recording (realtime: chunk k at k x 20 ms), then `end`.
async fn send_recording(
    samples: Vec<f32>,
    speed: SendSpeed,
    schedule: Schedule,
    started: Instant,
    mut writer: Writer,
) -> Result<(), ConnectionError> {
    for index in 0..schedule.chunks() {
        if speed == SendSpeed::Realtime {
            sleep_until(schedule.due(started, index)).await;
        }
        send_samples(&mut writer, &samples[schedule.range(index)]).await?;
    }
    send_end(&mut writer).await
}

/// Sends each live chunk as it comes, noting when, then `end` once the
/// source closes.
async fn send_live(
    mut chunks: mpsc::Receiver<LiveChunk>,
    sent_out: mpsc::UnboundedSender<SentChunk>,
    mut writer: Writer,
) -> Result<(), ConnectionError> {
    let mut sent = 0;
    while let Some(chunk) = chunks.recv().await {
        let start = sent;
        sent += chunk.samples.len() as u64;
        // Noted before the send, so the note is there before any pose the
        // chunk makes computable can come back.
        let _ = sent_out.send(SentChunk {
            start,
            end: sent,
            sent_at: Instant::now(),
            heard_at: chunk.heard_at,
        });
        send_samples(&mut writer, &chunk.samples).await?;
    }
    send_end(&mut writer).await
}

async fn send_samples(writer: &mut Writer, samples: &[f32]) -> Result<(), ConnectionError> {
    let bytes: Vec<u8> = samples.iter().flat_map(|s| s.to_le_bytes()).collect();
    send(writer, Message::binary(bytes)).await
}

/// A binary pose frame (proto/PROTOCOL.md) of rotation vectors, as a pose
/// in the rotation format wanted.
fn pose_from_binary(
    bytes: &[u8],
    fps: f64,
    rotation: RotationFormat,
) -> Result<Pose, ConnectionError> {
    let (frame, features) =
        crate::server::protocol::pose_from_binary(bytes).map_err(ConnectionError::Protocol)?;
    if !features.len().is_multiple_of(3) {
        return Err(ConnectionError::Protocol(format!(
            "a pose frame of {} values: not rotation vectors",
            features.len()
        )));
    }
    Ok(Pose::from_features(frame, fps, features, rotation))
}
