//! The server's Prometheus metrics (served as text at `/metrics`): sessions
//! active, started, rejected and failed by reason, frames emitted, the added
//! per-frame latency, and the engine's step batch sizes and durations. Every
//! reason a session can be refused or fail for is exported from the start, at
//! 0, so that dashboards and alerts see the series before the first event.

use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

use super::admission::Refusal;
use super::protocol::ErrorCode;
use crate::engine::TickObserver;

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct Reason {
    reason: &'static str,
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
}
