//! The load generator (`recell load`): N concurrent sessions stream a WAV at
//! real-time pace in 20 ms chunks and measure what the server adds.
//!
//! Each chunk is sent at its scheduled time whatever the replies (the writer
//! and the reader of a connection are separate tasks), and latency is taken
//! from the schedule, not from when a send completed, so a server that
//! stalls its clients cannot hide the stall (no coordinated omission). The
//! added latency of frame t is the arrival of its pose minus the scheduled
//! send time of the chunk that completed the audio frame t needs (up to the
//! end of frame t + `latency_frames`, see proto/PROTOCOL.md). Frames of the
//! tail, which only `end` makes computable, are counted but reported apart:
//! they come in one burst after `end`, not at the pace of the audio.

use std::collections::BTreeSet;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serde::{Deserialize, Serialize};
use serde_json::json;
use tokio::time::{Instant, sleep_until};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

use crate::text::WordSpan;

/// Latency a live frame may add and still count as on time: 33 ms, one
/// frame at 30 fps rounded down.
pub const ON_TIME_SECONDS: f64 = 0.033;

/// One load run.
#[derive(Debug, Clone)]
pub struct LoadPlan {
    pub url: String,
    pub api_key: Option<String>,
    pub sessions: usize,
    pub duration: Duration,
    /// Mono 16-bit samples, looped to fill `duration`.
    pub samples: Arc<Vec<i16>>,
    pub sample_rate: u32,
    /// Words of one pass of `samples`, repeated with each loop.
    pub words: Option<Arc<Vec<WordSpan>>>,
    pub chunk: Duration,
}

/// What one session saw.
#[derive(Debug, Clone, Default)]
struct SessionResult {
    /// Added latency of each live frame, seconds.
    latencies: Vec<f64>,
    expected_frames: u64,
    received: u64,
    duplicated: u64,
    out_of_order: u64,
    tail_frames: u64,
    /// From `end` to the last pose.
    tail_seconds: f64,
    error: Option<String>,
    rejected: bool,
}

/// The totals of a run.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LoadReport {
    pub sessions: usize,
    pub duration_seconds: f64,
    pub completed: usize,
    /// Sessions refused (connection refused, HTTP error, `server_full`).
    pub rejected: usize,
    /// What went wrong, one line per failed or refused session.
    pub errors: Vec<String>,
    pub frames_expected: u64,
    pub frames_received: u64,
    pub frames_missing: u64,
    pub frames_duplicated: u64,
    pub frames_out_of_order: u64,
    /// Added latency of the live frames, milliseconds.
    pub live_frames: u64,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    /// Live frames that added more than one frame (33.3 ms).
    pub late_frames: u64,
    pub tail_frames: u64,
    /// The longest wait from `end` to a session's last pose.
    pub tail_max_ms: f64,
}

impl LoadReport {
    /// No errors or refusals, nothing lost, p99 within one frame.
    pub fn holds(&self) -> bool {
        self.errors.is_empty()
            && self.frames_missing == 0
            && self.frames_duplicated == 0
            && self.p99_ms < ON_TIME_SECONDS * 1000.0
    }

    pub fn summary_line(&self) -> String {
        format!(
            "{} sessions x {:.0} s: p50 {:.1} ms, p90 {:.1} ms, p99 {:.1} ms, max {:.1} ms, \
             {} of {} live frames late (> 33 ms); {} received of {} ({} missing, {} duplicated); \
             tail: {} frames, up to {:.0} ms after end; {} rejected, {} errors{}",
            self.sessions,
            self.duration_seconds,
            self.p50_ms,
            self.p90_ms,
            self.p99_ms,
            self.max_ms,
            self.late_frames,
            self.live_frames,
            self.frames_received,
            self.frames_expected,
            self.frames_missing,
            self.frames_duplicated,
            self.tail_frames,
            self.tail_max_ms,
            self.rejected,
            self.errors.len(),
            self.errors
                .first()
                .map_or(String::new(), |e| format!(" (first: {e})"))
        )
    }
}

/// Live counters for progress lines.
#[derive(Debug, Default)]
pub struct Progress {
    pub frames: AtomicU64,
    pub sessions_done: AtomicU64,
}

/// Runs every session of `plan` to its end.
pub async fn run(plan: &LoadPlan, progress: Arc<Progress>) -> LoadReport {
    let plan = Arc::new(plan.clone());
    let tasks: Vec<_> = (0..plan.sessions)
        .map(|index| {
            let (plan, progress) = (plan.clone(), progress.clone());
            tokio::spawn(async move {
                // Spread the starts over one chunk so that the sessions'
                // chunks do not all arrive in the same instant.
                let offset = plan.chunk.mul_f64(index as f64 / plan.sessions as f64);
                tokio::time::sleep(offset).await;
                let result = run_session(&plan, &progress).await;
                progress.sessions_done.fetch_add(1, Ordering::Relaxed);
                result
            })
        })
        .collect();
    let mut results = Vec::with_capacity(tasks.len());
    for task in tasks {
        results.push(task.await.unwrap_or_else(|panic| SessionResult {
            error: Some(format!("session task failed: {panic}")),
            ..SessionResult::default()
        }));
    }
    report(&plan, results)
}

fn report(plan: &LoadPlan, results: Vec<SessionResult>) -> LoadReport {
    let mut latencies: Vec<f64> = results
        .iter()
        .flat_map(|r| r.latencies.iter().copied())
        .collect();
    latencies.sort_by(f64::total_cmp);
    let quantile = |q: f64| {
        if latencies.is_empty() {
            return 0.0;
        }
        let rank = ((q * latencies.len() as f64).ceil() as usize).clamp(1, latencies.len());
        latencies[rank - 1] * 1000.0
    };
    let sum = |f: fn(&SessionResult) -> u64| results.iter().map(f).sum::<u64>();
    let expected = sum(|r| r.expected_frames);
    let distinct = sum(|r| r.received - r.duplicated);
    LoadReport {
        sessions: plan.sessions,
        duration_seconds: plan.duration.as_secs_f64(),
        completed: results
            .iter()
            .filter(|r| r.error.is_none() && !r.rejected)
            .count(),
        rejected: results.iter().filter(|r| r.rejected).count(),
        errors: results.iter().filter_map(|r| r.error.clone()).collect(),
        frames_expected: expected,
        frames_received: sum(|r| r.received),
        frames_missing: expected.saturating_sub(distinct),
        frames_duplicated: sum(|r| r.duplicated),
        frames_out_of_order: sum(|r| r.out_of_order),
        live_frames: latencies.len() as u64,
        p50_ms: quantile(0.50),
        p90_ms: quantile(0.90),
        p99_ms: quantile(0.99),
        max_ms: latencies.last().map_or(0.0, |l| l * 1000.0),
        late_frames: latencies.iter().filter(|&&l| l > ON_TIME_SECONDS).count() as u64,
        tail_frames: sum(|r| r.tail_frames),
        tail_max_ms: results
            .iter()
            .map(|r| r.tail_seconds * 1000.0)
            .fold(0.0, f64::max),
    }
}

#[derive(Deserialize)]
struct Incoming {
    #[serde(rename = "type")]
    kind: String,
    frame: Option<u64>,
    latency_frames: Option<u64>,
    fps: Option<f64>,
    code: Option<String>,
    message: Option<String>,
}

/// The audio schedule of one session.
struct Schedule {
    chunk_samples: usize,
    chunks: usize,
    total_samples: usize,
    chunk: Duration,
}

impl Schedule {
    fn new(plan: &LoadPlan) -> Self {
        let chunk_samples = (plan.sample_rate as f64 * plan.chunk.as_secs_f64())
            .round()
            .max(1.0) as usize;
        let total_samples = (plan.sample_rate as f64 * plan.duration.as_secs_f64()) as usize;
        Self {
            chunk_samples,
            chunks: total_samples.div_ceil(chunk_samples),
            total_samples,
            chunk: plan.chunk,
        }
    }

    /// The scheduled send time of the chunk that completes `samples`.
    fn completed_at(&self, start: Instant, samples: usize) -> Option<Instant> {
        (samples <= self.total_samples).then(|| {
            let chunk = samples.div_ceil(self.chunk_samples).saturating_sub(1);
            start + self.chunk * chunk as u32
        })
    }
}

async fn run_session(plan: &LoadPlan, progress: &Progress) -> SessionResult {
    let mut result = SessionResult::default();
    let schedule = Schedule::new(plan);
    let mut request = match plan.url.as_str().into_client_request() {
        Ok(request) => request,
        Err(error) => return failed(result, format!("bad URL {}: {error}", plan.url)),
    };
    if let Some(key) = &plan.api_key {
        let value = format!("Bearer {key}")
            .parse()
            .expect("a key is header text");
        request.headers_mut().insert("authorization", value);
    }
    // Nagle's algorithm would hold 20 ms chunks back (see the server).
    let socket = match tokio_tungstenite::connect_async_with_config(request, None, true).await {
        Ok((socket, _)) => socket,
        Err(error) => {
            result.rejected = true;
            return failed(result, format!("connection refused: {error}"));
        }
    };
    let (mut writer, mut reader) = socket.split();
    let start = json!({"type": "start", "sample_rate": plan.sample_rate, "encoding": "pcm_s16le",
                       "transcript": plan.words.is_some()});
    if writer.send(Message::text(start.to_string())).await.is_err() {
        return failed(result, "the server closed before `start`".into());
    }
    let ready = match next_message(&mut reader).await {
        Some(message) if message.kind == "ready" => message,
        Some(message) => {
            result.rejected = message.code.as_deref() == Some("server_full");
            return failed(result, describe(&message));
        }
        None => return failed(result, "closed before `ready`".into()),
    };
    let fps = ready.fps.unwrap_or(30.0);
    let latency_frames = ready.latency_frames.unwrap_or(0);
    result.expected_frames = (schedule.total_samples as f64 * fps / plan.sample_rate as f64) as u64;
    let started = Instant::now();
    let sender = tokio::spawn(send_audio(plan.clone(), started, writer));
    let needed_samples = |frame: u64| {
        ((frame + 1 + latency_frames) as f64 * plan.sample_rate as f64 / fps).ceil() as usize
    };
    let mut seen = BTreeSet::new();
    let mut last_frame = None;
    while let Some(message) = next_message(&mut reader).await {
        let arrived = Instant::now();
        match message.kind.as_str() {
            "pose" => {
                let frame = message.frame.unwrap_or(0);
                result.received += 1;
                progress.frames.fetch_add(1, Ordering::Relaxed);
                if !seen.insert(frame) {
                    result.duplicated += 1;
                }
                if last_frame.is_some_and(|last| frame <= last) {
                    result.out_of_order += 1;
                }
                last_frame = Some(frame);
                match schedule.completed_at(started, needed_samples(frame)) {
                    Some(sent) => result.latencies.push((arrived - sent).as_secs_f64()),
                    None => result.tail_frames += 1,
                }
            }
            "end" => {
                if let Ok(Ok(end_sent)) = sender.await {
                    result.tail_seconds = (arrived - end_sent).as_secs_f64();
                }
                return result;
            }
            "error" => return failed(result, describe(&message)),
            _ => {}
        }
    }
    failed(result, "the connection closed before `end`".into())
}

fn failed(mut result: SessionResult, error: String) -> SessionResult {
    result.error = Some(error);
    result
}

fn describe(message: &Incoming) -> String {
    format!(
        "{} {}: {}",
        message.kind,
        message.code.as_deref().unwrap_or("?"),
        message.message.as_deref().unwrap_or("")
    )
}

type Reader = futures_util::stream::SplitStream<
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>,
>;
type Writer = futures_util::stream::SplitSink<
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>,
    Message,
>;

/// The next JSON message; `None` once the connection is closed.
async fn next_message(reader: &mut Reader) -> Option<Incoming> {
    while let Some(message) = reader.next().await {
        match message {
            Ok(Message::Text(text)) => {
                if let Ok(incoming) = serde_json::from_str(&text) {
                    return Some(incoming);
                }
            }
            Ok(Message::Close(_)) | Err(_) => return None,
            Ok(_) => {}
        }
    }
    None
}

/// Sends the audio on schedule, the words of each loop as it begins, then
/// `end`; returns when `end` went out.
async fn send_audio(plan: LoadPlan, started: Instant, mut writer: Writer) -> Result<Instant, ()> {
    let schedule = Schedule::new(&plan);
    let clip = plan.samples.len();
    let clip_seconds = clip as f64 / plan.sample_rate as f64;
    let mut bytes = Vec::with_capacity(2 * schedule.chunk_samples);
    for index in 0..schedule.chunks {
        sleep_until(started + schedule.chunk * index as u32).await;
        let first = index * schedule.chunk_samples;
        let last = (first + schedule.chunk_samples).min(schedule.total_samples);
        if let Some(words) = &plan.words
            && let Some(pass) = (first..last).find(|s| s % clip == 0).map(|s| s / clip)
        {
            let shift = pass as f64 * clip_seconds;
            let words: Vec<_> = words
                .iter()
                .map(|w| json!({"word": w.word, "start": w.start + shift, "end": w.end + shift}))
                .collect();
            let message = json!({"type": "words", "words": words}).to_string();
            writer.send(Message::text(message)).await.map_err(|_| ())?;
        }
        bytes.clear();
        bytes.extend((first..last).flat_map(|s| plan.samples[s % clip].to_le_bytes()));
        writer
            .send(Message::binary(bytes.clone()))
            .await
            .map_err(|_| ())?;
    }
    writer
        .send(Message::text(r#"{"type":"end"}"#))
        .await
        .map_err(|_| ())?;
    Ok(Instant::now())
}

/// The ramp: the largest session count whose run holds (see
/// `LoadReport::holds`), found by doubling from `plan.sessions` and then
/// bisecting to within `resolution` sessions. Returns every run made.
pub async fn ramp(
    plan: &LoadPlan,
    resolution: usize,
    mut on_run: impl FnMut(&LoadReport),
) -> (Option<usize>, Vec<LoadReport>) {
    let mut runs = Vec::new();
    let (mut good, mut bad): (Option<usize>, Option<usize>) = (None, None);
    let mut sessions = plan.sessions.max(1);
    loop {
        let trial = LoadPlan {
            sessions,
            ..plan.clone()
        };
        let report = run(&trial, Arc::new(Progress::default())).await;
        on_run(&report);
        let holds = report.holds();
        runs.push(report);
        if holds {
            good = Some(sessions);
        } else {
            bad = Some(sessions);
        }
        sessions = match (good, bad) {
            (Some(g), None) => g * 2,
            (None, Some(b)) if b > 1 => b / 2,
            (Some(g), Some(b)) if b - g > resolution.max(1) => (g + b) / 2,
            _ => return (good, runs),
        };
    }
}
