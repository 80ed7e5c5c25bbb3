//! `recell stream`: one recording streamed to a server, at real-time pace
//! (20 ms chunks on a fixed schedule) or as fast as the server takes it,
//! with its words sent first; the poses that come back, as BVH and/or JSON
//! lines.
//!
//! The client asks for binary rotation-vector poses: those are the model's
//! own numbers as f32, so the JSON lines (in any rotation format) and the
//! BVH made from them here are exactly what `recell generate` writes for the
//! same input.

use std::time::Duration;

use serde_json::json;
use tokio::time::{Instant, sleep_until};
use tokio_tungstenite::tungstenite::Message;

use super::connection::{
    ConnectionError, Received, Schedule, Writer, open, receive_until_end, send, send_end,
};
use crate::motion::Skeleton;
use crate::stream::{Pose, RotationFormat};
use crate::text::WordSpan;

/// How fast the audio goes out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Pace {
    /// 20 ms of audio every 20 ms, as a live source would.
    Realtime,
    /// As fast as the server reads it.
    Asap,
}

#[derive(Debug, Clone)]
pub struct StreamPlan {
    pub url: String,
    pub api_key: Option<String>,
    /// Mono samples.
    pub samples: Vec<f32>,
    pub sample_rate: u32,
    pub words: Option<Vec<WordSpan>>,
    pub pace: Pace,
    /// Rotation format of the poses returned.
    pub rotation: RotationFormat,
}

/// What a finished stream gave.
#[derive(Debug, Clone)]
pub struct Streamed {
    pub poses: Vec<Pose>,
    pub skeleton: Skeleton,
    pub fps: f64,
    pub warnings: Vec<String>,
    pub audio_seconds: f64,
    /// Added latency of each live frame (real-time pace only), seconds.
    pub latencies: Vec<f64>,
}

/// Live counts for a status line.
#[derive(Debug, Clone, Copy, Default)]
pub struct Status {
    pub frames: u64,
    /// Added latency of the latest live frame (real-time pace).
    pub latency: Option<Duration>,
}

const CHUNK: Duration = Duration::from_millis(20);

/// Streams the recording and collects its poses; `on_status` is told of
/// every pose.
pub async fn stream(
    plan: &StreamPlan,
    mut on_status: impl FnMut(Status),
) -> Result<Streamed, ConnectionError> {
    let start = json!({"type": "start", "sample_rate": plan.sample_rate, "encoding": "pcm_f32le",
                       "pose_format": "binary", "rotation": "rotvec",
                       "transcript": plan.words.is_some()});
    let (mut writer, mut reader, ready) = open(&plan.url, plan.api_key.as_deref(), &start).await?;
    let fps = ready.fps.unwrap_or(30.0);
    let latency_frames = ready.latency_frames.unwrap_or(0);
    let skeleton = ready
        .skeleton
        .as_ref()
        .and_then(|s| Skeleton::from_json(&s.to_string()).ok())
        .ok_or_else(|| ConnectionError::Protocol("`ready` has no usable skeleton".into()))?;
    if let Some(words) = &plan.words {
        let message = json!({"type": "words", "words": words}).to_string();
        send(&mut writer, Message::text(message)).await?;
    }
    let schedule = Schedule::new(plan.sample_rate, plan.samples.len(), CHUNK);
    let started = Instant::now();
    let sender = tokio::spawn(send_audio(plan.clone(), schedule, started, writer));
    let mut streamed = Streamed {
        poses: Vec::new(),
        skeleton,
        fps,
        warnings: Vec::new(),
        audio_seconds: 0.0,
        latencies: Vec::new(),
    };
    let mut problem = None;
    let end = receive_until_end(&mut reader, |message, arrived| match message {
        Received::Binary(bytes) => match pose_from_binary(&bytes, fps, plan.rotation) {
            Ok(pose) => {
                let due = (plan.pace == Pace::Realtime)
                    .then(|| schedule.frame_computable_at(started, pose.frame, latency_frames, fps))
                    .flatten();
                let latency = due.map(|due| arrived - due);
                streamed.latencies.extend(latency.map(|l| l.as_secs_f64()));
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
    .await?;
    if let Some(problem) = problem {
        return Err(problem);
    }
    sender.await.map_err(|_| ConnectionError::Closed)??;
    streamed.audio_seconds = end.audio_seconds.unwrap_or_default();
    Ok(streamed)
}

/// Sends the audio (realtime: chunk k at k x 20 ms), then `end`.
async fn send_audio(
    plan: StreamPlan,
    schedule: Schedule,
    started: Instant,
    mut writer: Writer,
) -> Result<(), ConnectionError> {
    for index in 0..schedule.chunks() {
        if plan.pace == Pace::Realtime {
            sleep_until(schedule.due(started, index)).await;
        }
        let bytes: Vec<u8> = plan.samples[schedule.range(index)]
            .iter()
            .flat_map(|s| s.to_le_bytes())
            .collect();
        send(&mut writer, Message::binary(bytes)).await?;
    }
    send_end(&mut writer).await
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
