//! The server's Prometheus metrics (served as text at `/metrics`): sessions
//! active, started, rejected and failed by reason, frames emitted, the added
//! per-frame latency and where it goes (a histogram per [`Stage`] of a frame's
//! path), and the engine's step batch sizes and durations. Every reason a
//! session can be refused or fail for, and every stage, is exported from the
//! start, at 0, so that dashboards and alerts see the series before the first
//! event.

use std::sync::atomic::AtomicU64;
use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

use super::admission::Refusal;
use super::capacity::Reading;
use super::protocol::ErrorCode;
use crate::engine::TickObserver;

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct Reason {
    reason: &'static str,
}

/// The stages of one frame's path through the server, in order: its audio
/// reaches the engine and makes its step due, the step waits for and runs in
/// a tick, the pose reaches the session's task, waits for its release time,
/// is encoded and written. A frame's added latency is the sum of its stages
/// (`InputQueue`, counted per chunk, is part of `AudioHold`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// An audio chunk between the session's task and the engine thread applying it.
    InputQueue,
    /// The audio that made the frame computable arrived until its step fell
    /// due: the input queue, and the audio the resampler holds back (its
    /// delay) when the client sends another rate than the model's.
    AudioHold,
    /// The step due (its input applied) until the tick that runs it starts:
    /// the batch window and ticks running before it.
    WaitForTick,
    /// The same for the steps that only `end` makes due, the session's last
    /// frames, which then run one per tick: kept apart, so that the waits of
    /// live frames are not hidden among them.
    WaitAfterEnd,
    /// The tick that ran the step (every session of its batch).
    Tick,
    /// The tick's end until the session's task has the pose.
    Delivery,
    /// Held for its release time (`pacing: realtime`); about 0 under `asap`.
    PacingHold,
    /// JSON or binary encoding.
    Encode,
    /// Writing the message to the socket.
    Write,
}

impl Stage {
    pub const ALL: [Stage; 9] = [
        Stage::InputQueue,
        Stage::AudioHold,
        Stage::WaitForTick,
        Stage::WaitAfterEnd,
        Stage::Tick,
        Stage::Delivery,
        Stage::PacingHold,
        Stage::Encode,
        Stage::Write,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Stage::InputQueue => "input_queue",
            Stage::AudioHold => "audio_hold",
            Stage::WaitForTick => "wait_for_tick",
            Stage::WaitAfterEnd => "wait_after_end",
            Stage::Tick => "tick",
            Stage::Delivery => "delivery",
            Stage::PacingHold => "pacing_hold",
            Stage::Encode => "encode",
            Stage::Write => "write",
        }
    }
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StageLabel {
    stage: &'static str,
}

type StageHistograms = Family<StageLabel, Histogram, fn() -> Histogram>;

/// 20 µs .. 0.66 s: the stages of a frame that keeps to its 33 ms budget are
/// mostly well under a millisecond.
fn stage_buckets() -> Histogram {
    Histogram::new(exponential_buckets(0.00002, 2.0, 16))
}

pub struct Metrics {
    registry: Registry,
    pub active: Gauge,
    started: Counter,
    rejected: Family<Reason, Counter>,
    failed: Family<Reason, Counter>,
    completed: Counter,
    pub frames: Counter,
    pub added_latency: Histogram,
    batch_size: Histogram,
    step_duration: Histogram,
    stages: StageHistograms,
    cpu_load: Gauge<f64, AtomicU64>,
    session_capacity: Gauge,
}

impl Metrics {
    pub fn new() -> Self {
        let mut metrics = Metrics {
            registry: Registry::with_prefix("recell"),
            active: Gauge::default(),
            started: Counter::default(),
            rejected: Family::default(),
            failed: Family::default(),
            completed: Counter::default(),
            frames: Counter::default(),
            // 0.5 ms .. 8 s.
            added_latency: Histogram::new(exponential_buckets(0.0005, 2.0, 15)),
            batch_size: Histogram::new(exponential_buckets(1.0, 2.0, 10)),
            step_duration: Histogram::new(exponential_buckets(0.0001, 2.0, 14)),
            stages: Family::new_with_constructor(stage_buckets),
            cpu_load: Gauge::default(),
            session_capacity: Gauge::default(),
        };
        metrics.register();
        metrics.start_every_reason_at_zero();
        metrics
    }

    fn start_every_reason_at_zero(&self) {
        let refusals = [
            Refusal::BadKey,
            Refusal::Origin(String::new()),
            Refusal::GoingAway,
        ];
        let rejected = refusals.iter().map(Refusal::reason);
        for reason in rejected.chain([ErrorCode::ServerFull.name()]) {
            create_series(&self.rejected, reason);
        }
        for code in ErrorCode::ALL {
            if code != ErrorCode::ServerFull {
                create_series(&self.failed, code.name());
            }
        }
        for stage in Stage::ALL {
            let _series = self.stages.get_or_create(&StageLabel {
                stage: stage.name(),
            });
        }
    }

    fn register(&mut self) {
        let registry = &mut self.registry;
        registry.register("sessions_active", "Sessions open now", self.active.clone());
        let started = "Sessions that received `ready`";
        registry.register("sessions_started", started, self.started.clone());
        let rejected = "Connections refused before a session began, by reason";
        registry.register("sessions_rejected", rejected, self.rejected.clone());
        let failed = "Sessions ended by an error, by its code";
        registry.register("sessions_failed", failed, self.failed.clone());
        let completed = "Sessions that ended normally with `end`";
        registry.register("sessions_completed", completed, self.completed.clone());
        registry.register("frames_emitted", "Poses sent", self.frames.clone());
        let latency = "Per frame: pose sent minus arrival of the audio that made it computable";
        registry.register("added_latency_seconds", latency, self.added_latency.clone());
        let batch = "Sessions stepped together in one engine tick";
        registry.register("step_batch_size", batch, self.batch_size.clone());
        let step = "Duration of one engine tick that stepped at least one session";
        registry.register("step_duration_seconds", step, self.step_duration.clone());
        let stages =
            "Per frame: time spent in each stage of its path (input_queue per audio chunk)";
        registry.register("frame_stage_seconds", stages, self.stages.clone());
        let load =
            "CPU time per second over the last 2 s, as a share of the CPUs the server may use";
        registry.register("cpu_load", load, self.cpu_load.clone());
        let capacity = "Sessions the measured load admits (--max-cpu-load, each further one at its row of a full tick)";
        registry.register("session_capacity", capacity, self.session_capacity.clone());
    }

    pub fn started(&self) {
        self.started.inc();
    }

    pub fn completed(&self) {
        self.completed.inc();
    }

    pub fn rejected(&self, reason: &'static str) {
        self.rejected.get_or_create(&Reason { reason }).inc();
    }

    pub fn failed(&self, reason: &'static str) {
        self.failed.get_or_create(&Reason { reason }).inc();
    }

    pub fn stage(&self, stage: Stage, duration: Duration) {
        let label = StageLabel {
            stage: stage.name(),
        };
        self.stages
            .get_or_create(&label)
            .observe(duration.as_secs_f64());
    }

    pub fn load(&self, reading: Reading) {
        self.cpu_load.set(reading.load);
        self.session_capacity
            .set(reading.capacity.min(i64::MAX as usize) as i64);
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        let mut text = String::new();
        prometheus_client::encoding::text::encode(&mut text, &self.registry)
            .expect("writing to a String cannot fail");
        text
    }
}

/// A counter of `family` for `reason`, at 0 until it counts.
fn create_series(family: &Family<Reason, Counter>, reason: &'static str) {
    let _series = family.get_or_create(&Reason { reason });
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl TickObserver for Metrics {
    fn tick(&self, steps: usize, duration: Duration) {
        self.batch_size.observe(steps as f64);
        self.step_duration.observe(duration.as_secs_f64());
    }

    fn audio_applied(&self, queued: Duration) {
        self.stage(Stage::InputQueue, queued);
    }
}
