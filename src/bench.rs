//! `recell bench`: what one inference thread costs per frame, at each batch
//! size. Two measurements per batch size B, both on one thread:
//!
//! - **graphs**: one engine tick's graph calls for B sessions that each
//!   advance one frame (encode one frame, one step, one decode), on fixed
//!   inputs;
//! - **pipeline**: B real sessions, each fed 1/30 s of real speech per tick
//!   (resampling, MFCC, text, graphs, overlap averaging, smoothing, pose
//!   assembly), through the same `Batcher` the engine uses.
//!
//! Real-time sessions per core = (1 / fps) / (tick time / B): how many
//! sessions one core keeps up with while each needs a frame every 1/30 s.
//! With `--target`, also what retargeting one frame onto each rig costs.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::audio::Pcm;
use crate::model::{Model, ModelError};
use crate::motion::retarget::Retargeter;
use crate::stream::{Batcher, Session, SessionOptions};

/// Timings of one batch size.
#[derive(Debug, Clone)]
pub struct BatchTiming {
    pub batch: usize,
    pub ticks: usize,
    pub mean: Duration,
    pub p50: Duration,
    pub p99: Duration,
}

impl BatchTiming {
    fn from_samples(batch: usize, mut samples: Vec<Duration>) -> Self {
        samples.sort_unstable();
        let at = |q: f64| samples[((samples.len() - 1) as f64 * q).round() as usize];
        BatchTiming {
            batch,
            ticks: samples.len(),
            mean: samples.iter().sum::<Duration>() / samples.len() as u32,
            p50: at(0.5),
            p99: at(0.99),
        }
    }

    /// Cost of one session's frame.
    pub fn per_session_frame(&self) -> Duration {
        self.mean / self.batch as u32
    }

    /// Sessions one core keeps in real time at `fps`.
    pub fn sessions_per_core(&self, fps: f64) -> f64 {
        1.0 / fps / self.per_session_frame().as_secs_f64()
    }
}

/// Deterministic filler in [-1, 1) for graph inputs (benchmarks and tests).
pub fn filler(count: usize, seed: u32) -> Vec<f32> {
    let mut state = seed.wrapping_mul(0x9E37_79B9) | 1;
    (0..count)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            (state as f32 / u32::MAX as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Repeats `tick` for at least `budget` (and 20 ticks), timing each.
fn time_ticks(
    budget: Duration,
    mut tick: impl FnMut() -> Result<(), ModelError>,
) -> Result<Vec<Duration>, ModelError> {
    let mut samples = Vec::new();
    let started = Instant::now();
    while samples.len() < 20 || started.elapsed() < budget {
        let t = Instant::now();
        tick()?;
        samples.push(t.elapsed());
    }
    Ok(samples)
}

/// The graph calls of one tick of `batch` sessions.
pub fn graphs(model: &Model, batch: usize, budget: Duration) -> Result<BatchTiming, ModelError> {
    let b = &model.bundle;
    let mut inference = model.inference()?;
    let frames = filler(batch * b.input.width, 1);
    let past = filler(batch * (b.past + 1) * b.encoding.past, 2);
    let future = filler(batch * (b.future + 1) * b.encoding.future, 3);
    let previous = filler(batch * b.latent_size, 4);
    let mut out = Vec::new();
    let samples = time_ticks(budget, || {
        out.clear();
        inference.encode(&frames, batch, &mut out)?;
        out.clear();
        inference.step(&past, &future, &previous, batch, &mut out)?;
        let latents = out.clone();
        out.clear();
        inference.decode(&latents, batch, &mut out)
    })?;
    Ok(BatchTiming::from_samples(batch, samples))
}

/// Retargeting of one frame, timed frame by frame over `poses` (pose
/// features on the retargeter's source skeleton), looped for `budget`.
pub fn retarget(retargeter: &Retargeter, poses: &[Vec<f32>], budget: Duration) -> BatchTiming {
    let mut frames = poses.iter().cycle();
    let samples = time_ticks(budget, || {
        let frame = frames.next().expect("poses to retarget");
        std::hint::black_box(retargeter.apply(std::hint::black_box(frame)));
        Ok(())
    })
    .expect("retargeting cannot fail");
    BatchTiming::from_samples(1, samples)
}

/// Ticks of `batch` real sessions fed one frame of `speech` each per tick,
/// after they have filled their lookahead. Sessions start at staggered
/// offsets into the recording and loop over it.
pub fn pipeline(
    model: &Arc<Model>,
    speech: &Pcm,
    batch: usize,
    budget: Duration,
) -> Result<BatchTiming, ModelError> {
    let mut inference = model.inference()?;
    let per_frame = (speech.sample_rate as f64 / model.bundle.fps).round() as usize;
    let mut sessions: Vec<Session> = (0..batch)
        .map(|_| {
            Session::new(
                model.clone(),
                SessionOptions::new(speech.sample_rate, false),
            )
        })
        .collect::<Result<_, _>>()
        .map_err(|e| ModelError::run("pipeline", e))?;
    let length = speech.samples.len();
    let mut cursors: Vec<usize> = (0..batch)
        .map(|i| (i * 7919 * per_frame) % length)
        .collect();
    let mut batcher = Batcher::default();
    let mut feed = |sessions: &mut Vec<Session>| {
        for (session, cursor) in sessions.iter_mut().zip(&mut cursors) {
            let end = (*cursor + per_frame).min(length);
            // A session fed real samples at its declared rate cannot refuse them.
            let _ = session.push_audio(&speech.samples[*cursor..end]);
            *cursor = if end == length { 0 } else { end };
        }
    };
    let lookahead = model.bundle.latency_frames() + 2;
    for _ in 0..lookahead {
        feed(&mut sessions);
        batcher.run_until_idle(&mut sessions, &mut inference)?;
    }
    let samples = time_ticks(budget, || {
        feed(&mut sessions);
        batcher.tick(&mut sessions, &mut inference)?;
        for session in &mut sessions {
            session.take_poses().for_each(drop);
        }
        Ok(())
    })?;
    Ok(BatchTiming::from_samples(batch, samples))
}

/// The table of `recell bench`, in Markdown.
pub fn table(fps: f64, rows: &[(BatchTiming, BatchTiming)]) -> String {
    let ms = |d: Duration| format!("{:.3}", d.as_secs_f64() * 1e3);
    let us = |d: Duration| format!("{:.1}", d.as_secs_f64() * 1e6);
    let mut out = String::from(
        "| batch | graphs: tick mean / p99 (ms) | graphs: µs per session-frame | graphs: sessions/core \
         | pipeline: tick mean / p99 (ms) | pipeline: µs per session-frame | pipeline: sessions/core |\n\
         |---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for (graphs, pipeline) in rows {
        out += &format!(
            "| {} | {} / {} | {} | {:.0} | {} / {} | {} | {:.0} |\n",
            graphs.batch,
            ms(graphs.mean),
            ms(graphs.p99),
            us(graphs.per_session_frame()),
            graphs.sessions_per_core(fps),
            ms(pipeline.mean),
            ms(pipeline.p99),
            us(pipeline.per_session_frame()),
            pipeline.sessions_per_core(fps),
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_and_rates_follow_the_samples() {
        let samples = (1..=100).map(Duration::from_millis).collect();
        let timing = BatchTiming::from_samples(10, samples);
        assert_eq!(timing.p50, Duration::from_millis(51));
        assert_eq!(timing.p99, Duration::from_millis(99));
        assert_eq!(timing.per_session_frame(), Duration::from_micros(5050));
        // 1/30 s per frame / 5.05 ms per session-frame.
        assert!((timing.sessions_per_core(30.0) - 6.6).abs() < 0.01);
    }
}
