//! The client commands of `recell`: `stream` (a file or the microphone) and
//! `load`, with their progress lines, summaries and saved outputs.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;

use super::MicArgs;
use super::offline::write_jsonl;
use super::serve::async_runtime;
use crate::audio::read_wav;
use crate::client::load::{LoadPlan, Progress as LoadProgress};
use crate::client::stream::{Audio, StreamPlan};
use crate::motion::Motion;
use crate::motion::pose::frame_from_pose_features;
use crate::text::read_transcript;

/// The exit status of `recell stream` when a server shutdown cut the stream
/// short (0: completed, 1: failed).
pub const CUT_SHORT_STATUS: u8 = 3;

/// `recell stream` saved the poses of a stream that a server shutdown ended
/// early (`going_away`): not a failure, not a complete stream either.
#[derive(Debug, thiserror::Error)]
#[error(
    "the server shut down during the stream: {frames} frames for the {audio_seconds:.2} s of audio \
     it received were saved"
)]
pub struct CutShort {
    pub frames: usize,
    pub audio_seconds: f64,
}

/// Where `recell stream` writes the poses.
pub(super) struct StreamOutputs {
    pub(super) bvh: Option<PathBuf>,
    pub(super) jsonl: Option<PathBuf>,
}

impl StreamOutputs {
    /// Where the poses went, or that they went nowhere.
    fn describe(&self) -> String {
        let saved: Vec<String> = [&self.bvh, &self.jsonl]
            .into_iter()
            .flatten()
            .map(|path| path.display().to_string())
            .collect();
        if saved.is_empty() {
            "poses not saved (give --bvh FILE or --jsonl FILE to keep them)".into()
        } else {
            format!("poses saved to {}", saved.join(" and "))
        }
    }
}

/// `n` and the noun, plural unless one.
fn count(n: u64, noun: &str) -> String {
    if n == 1 {
        format!("1 {noun}")
    } else {
        format!("{n} {noun}s")
    }
}

/// "34 frames (1133 ms)".
fn frames_as_time(frames: u64, fps: f64) -> String {
    format!(
        "{} ({:.0} ms)",
        count(frames, "frame"),
        1000.0 * frames as f64 / fps
    )
}

/// Streams, with a status line every second, writes the outputs and prints
/// a summary.
pub(super) fn stream_and_save(
    runtime: &tokio::runtime::Runtime,
    plan: &StreamPlan,
    audio: Audio,
    outputs: &StreamOutputs,
) -> anyhow::Result<()> {
    let mut last_report = std::time::Instant::now();
    let streamed = runtime.block_on(crate::client::stream::stream(plan, audio, |status| {
        if last_report.elapsed() >= std::time::Duration::from_secs(1) {
            last_report = std::time::Instant::now();
            let latency = status.latency.map_or(String::new(), |l| {
                format!(", added latency {:.1} ms", l.as_secs_f64() * 1e3)
            });
            eprintln!("{}{latency}", count(status.frames, "frame"));
        }
    }))?;
    for warning in &streamed.warnings {
        eprintln!("warning ({warning})");
    }
    if let Some(path) = &outputs.jsonl {
        write_jsonl(&streamed.poses, path)?;
    }
    if let Some(path) = &outputs.bvh {
        let frames = streamed
            .poses
            .iter()
            .flat_map(|p| frame_from_pose_features(&streamed.skeleton, &p.features))
            .collect();
        Motion::new(streamed.skeleton.clone(), 1.0 / streamed.fps, frames).write(path)?;
    }
    let latency =
        quantiles(&streamed.latencies).map_or(String::new(), |q| format!("; added latency {q}"));
    eprintln!(
        "streamed {:.2} s of audio with model {} (poses {} after their audio): {}, {}{latency}",
        streamed.audio_seconds,
        streamed.model,
        frames_as_time(streamed.latency_frames, streamed.fps),
        count(streamed.poses.len() as u64, "frame"),
        count(streamed.warnings.len() as u64, "warning"),
    );
    if let Some(heard) = quantiles(&streamed.heard_latencies) {
        eprintln!(
            "from a sound at the microphone to its pose here: {heard} (the model's {} included)",
            frames_as_time(streamed.latency_frames, streamed.fps)
        );
    }
    eprintln!("{}", outputs.describe());
    if streamed.cut_short {
        return Err(CutShort {
            frames: streamed.poses.len(),
            audio_seconds: streamed.audio_seconds,
        }
        .into());
    }
    Ok(())
}

/// "p50 2.3 ms, p99 4.1 ms, max 27.8 ms" of latencies in seconds; none
/// when there are none.
fn quantiles(latencies: &[f64]) -> Option<String> {
    let mut sorted = latencies.to_vec();
    sorted.sort_by(f64::total_cmp);
    let at = |q: f64| crate::client::quantile(&sorted, q);
    let (p50, p99, max) = (at(0.5)?, at(0.99)?, sorted.last()?);
    Some(format!(
        "p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
        p50 * 1e3,
        p99 * 1e3,
        max * 1e3
    ))
}

#[cfg(not(feature = "mic"))]
const NO_MIC: &str = "this recell was built without microphone support: \
                      build it with `cargo build --release --features mic`";

#[cfg(not(feature = "mic"))]
pub(super) fn list_input_devices() -> anyhow::Result<()> {
    anyhow::bail!(NO_MIC)
}

#[cfg(not(feature = "mic"))]
pub(super) fn stream_microphone(
    _: StreamPlan,
    _: &MicArgs,
    _: &StreamOutputs,
) -> anyhow::Result<()> {
    anyhow::bail!(NO_MIC)
}

#[cfg(feature = "mic")]
pub(super) fn list_input_devices() -> anyhow::Result<()> {
    let devices = crate::client::mic::input_devices()?;
    if devices.is_empty() {
        println!("no input devices");
    }
    for device in devices {
        let default = if device.is_default { " (default)" } else { "" };
        println!(
            "{}{default}\n    {}; {}",
            device.id, device.name, device.config
        );
    }
    Ok(())
}

/// `recell stream --mic`: captures until --duration or Ctrl-C, then lets
/// the server finish the poses of what was sent.
#[cfg(feature = "mic")]
pub(super) fn stream_microphone(
    plan: StreamPlan,
    args: &MicArgs,
    outputs: &StreamOutputs,
) -> anyhow::Result<()> {
    use crate::client::mic;
    let duration = args.duration.map(duration_flag).transpose()?;
    let options = mic::MicOptions {
        device: args.device.clone(),
        send_rate: args.send_rate,
        duration,
        record: args.record.clone(),
    };
    let runtime = async_runtime()?;
    let (capture, chunks) = mic::start(options)?;
    let chosen = &capture.chosen;
    eprintln!(
        "microphone {} ({} ch, {} Hz, {}), sending mono at {} Hz; connecting",
        chosen.device, chosen.channels, chosen.sample_rate, chosen.sample_format, args.send_rate
    );
    let starter = capture.starter();
    let device = chosen.device.clone();
    let start = Box::new(move || {
        // A device that failed to open ends the chunks; finish says why.
        if starter.start() {
            eprintln!("capturing from {device}; Ctrl-C ends the stream");
        }
    });
    let stopper = capture.stopper();
    runtime.spawn(async move {
        if tokio::signal::ctrl_c().await.is_ok() {
            eprintln!("stopping: waiting for the poses of the audio sent (Ctrl-C again quits)");
            stopper.stop();
            if tokio::signal::ctrl_c().await.is_ok() {
                std::process::exit(130);
            }
        }
    });
    let streamed = stream_and_save(&runtime, &plan, Audio::Live { chunks, start }, outputs);
    // A failed session dropped the chunk receiver, which stops the capture.
    let captured = capture.finish();
    streamed?;
    let captured = captured?;
    eprintln!("captured {:.2} s from the microphone", captured.seconds);
    anyhow::ensure!(
        captured.dropped_frames == 0,
        "{} captured frames were lost: the capture fell more than 2 s behind",
        captured.dropped_frames
    );
    Ok(())
}

/// The `--duration` of `recell load` and `recell stream --mic`.
fn duration_flag(seconds: f64) -> anyhow::Result<std::time::Duration> {
    anyhow::ensure!(
        seconds.is_finite() && seconds > 0.0,
        "--duration must be a positive number of seconds, not {seconds}"
    );
    Ok(std::time::Duration::from_secs_f64(seconds))
}

pub(super) fn load_plan(
    url: String,
    sessions: usize,
    duration: f64,
    wav: &Path,
    words: Option<&Path>,
    api_key: Option<String>,
) -> anyhow::Result<LoadPlan> {
    anyhow::ensure!(sessions > 0, "--sessions must be at least 1");
    let duration = duration_flag(duration)?;
    let pcm = read_wav(wav)?;
    let samples = pcm
        .samples
        .iter()
        .map(|s| (s.clamp(-1.0, 1.0) * 32767.0).round() as i16)
        .collect();
    Ok(LoadPlan {
        url,
        api_key,
        sessions,
        duration,
        samples: Arc::new(samples),
        sample_rate: pcm.sample_rate,
        words: words.map(read_transcript).transpose()?.map(Arc::new),
        chunk: std::time::Duration::from_millis(20),
        pose_format: crate::server::protocol::PoseFormat::Json,
        target: None,
        model: None,
    })
}

pub(super) fn load(plan: LoadPlan, ramp: bool, json: Option<&Path>) -> anyhow::Result<()> {
    let runtime = async_runtime()?;
    let output = runtime.block_on(async {
        if ramp {
            let (largest, runs) = crate::client::load::ramp(&plan, 1, |report| {
                eprintln!("{}", report.summary_line());
            })
            .await;
            match largest {
                Some(n) => eprintln!("largest session count holding p99 < 33 ms: {n}"),
                None => eprintln!("no session count held p99 < 33 ms"),
            }
            serde_json::json!({"largest_holding": largest, "runs": runs})
        } else {
            let progress = Arc::new(LoadProgress::default());
            let ticker = tokio::spawn(report_progress(progress.clone(), plan.sessions));
            let report = crate::client::load::run(&plan, progress).await;
            ticker.abort();
            eprintln!("{}", report.summary_line());
            serde_json::to_value(&report).expect("a report serialises")
        }
    });
    if let Some(path) = json {
        std::fs::write(path, format!("{output:#}\n"))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// A progress line every two seconds.
async fn report_progress(progress: Arc<LoadProgress>, sessions: usize) {
    use std::sync::atomic::Ordering;
    let started = tokio::time::Instant::now();
    let mut ticks = tokio::time::interval(std::time::Duration::from_secs(2));
    ticks.tick().await;
    loop {
        ticks.tick().await;
        let frames = progress.frames.load(Ordering::Relaxed);
        let done = progress.sessions_done.load(Ordering::Relaxed);
        let live = progress.live_frames.load(Ordering::Relaxed);
        let late = progress.late_frames.load(Ordering::Relaxed);
        let max = progress.max_latency_micros.load(Ordering::Relaxed) as f64 / 1000.0;
        let seconds = started.elapsed().as_secs_f64();
        eprintln!(
            "{seconds:5.0} s: {frames} poses ({:.0}/s), {late} of {live} live frames later than 33 ms, \
             max added latency {max:.1} ms; {done} of {sessions} sessions done",
            frames as f64 / seconds
        );
    }
}
