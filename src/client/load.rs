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

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use serde_json::json;
use tokio::time::{Instant, sleep_until};
use tokio_tungstenite::tungstenite::Message;

use super::connection::{
    ConnectionError, Received, Schedule, Writer, open, receive_until_end, send, send_end,
    send_words,
};
use crate::server::protocol::{PoseFormat, pose_from_binary};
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
    /// `json` or `binary` poses.
    pub pose_format: PoseFormat,
    /// A server target (rig) name to retarget onto, if any.
    pub target: Option<String>,
    /// The server model to ask for; none: the server's default.
    pub model: Option<String>,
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
    /// Finished by a server shutdown (`going_away`) before its audio was all sent.
    drained: bool,
}

/// The totals of a run.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LoadReport {
    pub sessions: usize,
    pub duration_seconds: f64,
    pub completed: usize,
    /// Sessions refused (connection refused, HTTP error, `server_full`).
    pub rejected: usize,
    /// Sessions a shutting-down server finished early (`going_away`, then
    /// `end`): not failures; their expected frames are the ones `end` says
    /// were sent for the audio the server received.
    #[serde(default)]
    pub drained: usize,
    /// What went wrong with the failed and refused sessions: each distinct
    /// message once, with how many sessions it ended, most frequent first.
    pub errors: Vec<ErrorGroup>,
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

/// Sessions that ended with the same error message.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct ErrorGroup {
    pub message: String,
    pub sessions: usize,
}

impl LoadReport {
    /// Sessions that failed or were refused.
    pub fn failed_sessions(&self) -> usize {
        self.errors.iter().map(|group| group.sessions).sum()
    }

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
             tail: {} frames, up to {:.0} ms after end; {} drained, {} rejected, {} errors{}",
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
            self.drained,
            self.rejected,
            self.failed_sessions(),
            self.errors.first().map_or(String::new(), |group| format!(
                " (most: {} x {})",
                group.sessions, group.message
            ))
        )
    }
}

/// Live counters for progress lines.
#[derive(Debug, Default)]
pub struct Progress {
    pub frames: AtomicU64,
    pub sessions_done: AtomicU64,
    /// Live frames timed so far, those later than 33 ms, and the largest
    /// added latency seen, in microseconds.
    pub live_frames: AtomicU64,
    pub late_frames: AtomicU64,
    pub max_latency_micros: AtomicU64,
}

impl Progress {
    fn record_latency(&self, seconds: f64) {
        self.live_frames.fetch_add(1, Ordering::Relaxed);
        if seconds > ON_TIME_SECONDS {
            self.late_frames.fetch_add(1, Ordering::Relaxed);
        }
        let micros = (seconds.max(0.0) * 1e6) as u64;
        self.max_latency_micros.fetch_max(micros, Ordering::Relaxed);
    }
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
    let quantile = |q: f64| super::quantile(&latencies, q).map_or(0.0, |l| l * 1000.0);
    let sum = |f: fn(&SessionResult) -> u64| results.iter().map(f).sum::<u64>();
    let expected = sum(|r| r.expected_frames);
    let distinct = sum(|r| r.received - r.duplicated);
    LoadReport {
        sessions: plan.sessions,
        duration_seconds: plan.duration.as_secs_f64(),
        completed: results
            .iter()
            .filter(|r| r.error.is_none() && !r.rejected && !r.drained)
            .count(),
        rejected: results.iter().filter(|r| r.rejected).count(),
        drained: results.iter().filter(|r| r.drained).count(),
        errors: grouped(results.iter().filter_map(|r| r.error.as_deref())),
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

/// Each distinct message with its count, most frequent first (then by message).
fn grouped<'a>(messages: impl Iterator<Item = &'a str>) -> Vec<ErrorGroup> {
    let mut counts = BTreeMap::<&str, usize>::new();
    for message in messages {
        *counts.entry(message).or_default() += 1;
    }
    let mut groups: Vec<ErrorGroup> = counts
        .into_iter()
        .map(|(message, sessions)| ErrorGroup {
            message: message.to_owned(),
            sessions,
        })
        .collect();
    groups.sort_by_key(|group| std::cmp::Reverse(group.sessions));
    groups
}

async fn run_session(plan: &LoadPlan, progress: &Progress) -> SessionResult {
    let mut result = SessionResult::default();
    let mut start = json!({"type": "start", "sample_rate": plan.sample_rate, "encoding": "pcm_s16le",
                           "transcript": plan.words.is_some(), "pose_format": plan.pose_format});
    if let Some(target) = &plan.target {
        start["target"] = json!(target);
    }
    if let Some(model) = &plan.model {
        start["model"] = json!(model);
    }
    let (writer, mut reader, ready) = match open(&plan.url, plan.api_key.as_deref(), &start).await {
        Ok(opened) => opened,
        Err(error) => {
            result.rejected = error.is_refusal();
            return failed(result, error);
        }
    };
    let fps = ready.fps.unwrap_or(30.0);
    let latency_frames = ready.latency_frames.unwrap_or(0);
    let schedule = schedule(plan);
    result.expected_frames = schedule.frames(fps);
    let started = Instant::now();
    let sender = tokio::spawn(send_audio(plan.clone(), started, writer));
    let mut seen = BTreeSet::new();
    let mut last_frame = None;
    let received = receive_until_end(&mut reader, |message, arrived| {
        let frame = match message {
            Received::Json(pose) => pose.frame.filter(|_| pose.kind == "pose"),
            Received::Binary(bytes) => pose_from_binary(&bytes).ok().map(|(frame, _)| frame),
        };
        let Some(frame) = frame else {
            return;
        };
        result.received += 1;
        progress.frames.fetch_add(1, Ordering::Relaxed);
        if !seen.insert(frame) {
            result.duplicated += 1;
        }
        if last_frame.is_some_and(|last| frame <= last) {
            result.out_of_order += 1;
        }
        last_frame = Some(frame);
        match schedule.frame_computable_at(started, frame, latency_frames, fps) {
            Some(due) => {
                let latency = (arrived - due).as_secs_f64();
                progress.record_latency(latency);
                result.latencies.push(latency);
            }
            None => result.tail_frames += 1,
        }
    })
    .await;
    let ended = Instant::now();
    match received {
        Ok(finished) if finished.going_away => {
            // The server stopped reading: the frames it says it sent for the
            // audio it received are what must have arrived, each once.
            sender.abort();
            result.drained = true;
            result.expected_frames = finished.end.frames.unwrap_or_default();
            result
        }
        Ok(_) => {
            if let Ok(Ok(end_sent)) = sender.await {
                result.tail_seconds = (ended - end_sent).as_secs_f64();
            }
            result
        }
        Err(error) => {
            sender.abort();
            failed(result, error)
        }
    }
}

fn schedule(plan: &LoadPlan) -> Schedule {
    let total = (plan.sample_rate as f64 * plan.duration.as_secs_f64()) as usize;
    Schedule::new(plan.sample_rate, total, plan.chunk)
}

fn failed(mut result: SessionResult, error: ConnectionError) -> SessionResult {
    result.error = Some(error.to_string());
    result
}

/// Sends the audio on schedule, the words of each loop as it begins, then
/// `end`; returns when `end` went out.
async fn send_audio(
    plan: LoadPlan,
    started: Instant,
    mut writer: Writer,
) -> Result<Instant, ConnectionError> {
    let schedule = schedule(&plan);
    let clip = plan.samples.len();
    let clip_seconds = clip as f64 / plan.sample_rate as f64;
    for index in 0..schedule.chunks() {
        sleep_until(schedule.due(started, index)).await;
        let samples = schedule.range(index);
        if let Some(words) = &plan.words
            && let Some(pass) = samples.clone().find(|s| s % clip == 0).map(|s| s / clip)
        {
            let shift = pass as f64 * clip_seconds;
            let words: Vec<WordSpan> = words
                .iter()
                .map(|w| WordSpan {
                    word: w.word.clone(),
                    start: w.start + shift,
                    end: w.end + shift,
                })
                .collect();
            send_words(&mut writer, &words).await?;
        }
        let bytes: Vec<u8> = samples
            .flat_map(|s| plan.samples[s % clip].to_le_bytes())
            .collect();
        send(&mut writer, Message::binary(bytes)).await?;
    }
    send_end(&mut writer).await?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_are_grouped_by_message_most_frequent_first() {
        let messages = [
            "full",
            "timed out",
            "full",
            "bad audio",
            "timed out",
            "full",
        ];
        let groups = grouped(messages.into_iter());
        let summary: Vec<(&str, usize)> = groups
            .iter()
            .map(|g| (g.message.as_str(), g.sessions))
            .collect();
        assert_eq!(summary, [("full", 3), ("timed out", 2), ("bad audio", 1)]);
    }
}
