//! Admission by measured load. What a session costs depends on the machine,
//! the model and how many sessions share a batch, so the server measures it
//! instead of trusting a fixed `--max-sessions`. Every quarter second it
//! samples its own CPU time (every thread: the engine's and the runtime's);
//! over the last two seconds that is its load, CPU time per second as a
//! share of the CPUs it may use. What one more session adds to that load is
//! the share of one session in a full tick, because a busy server's ticks
//! are full and each further session costs one row of a full tick; a quarter
//! more covers its work on the runtime's threads (reading audio, writing
//! poses). The full tick is the median of the engine's own full ticks
//! (`--max-batch` steps) of the last ten seconds once there are enough of
//! them, since a VM's speed drifts (here by 2x within minutes), and until
//! then one timed at startup (`--max-batch` real sessions through the whole
//! pipeline, fed 48 kHz audio, which is resampled). The engine's ticks are
//! wall-clock times, so on a core it shares with the runtime they include
//! what the runtime's threads took meanwhile, which the quarter counts again:
//! the live price errs high, on the safe side. A session at low counts
//! costs more (its ticks are part-empty), but that is in the measured load,
//! which is what the prediction starts from.
//!
//! A new session is admitted only while the load measured now, plus that
//! share for every session the measurement does not yet show (the new one,
//! and those opened too recently to have run a whole window past their
//! lookahead), stays within `--max-cpu-load`, and while the load measured now
//! is below it. Otherwise the client gets `server_full` and `/readyz`
//! answers 503, so that a load balancer sends the next client elsewhere;
//! admission resumes as soon as the load falls. A burst of clients at a
//! fresh server is admitted up to the limit at the startup share.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::audio::Pcm;
use crate::model::{Model, ModelError};

/// How far back the load is measured.
const WINDOW: Duration = Duration::from_secs(2);
/// How long a new session costs less than it will: its first steps wait for
/// its lookahead (about a second for the default model), so its load shows
/// in a whole window only this long after it opened.
const SETTLING: Duration = Duration::from_millis(1500);
/// What a session costs outside the engine (reading its audio, writing its
/// poses: the runtime's threads), as a part of its engine cost. Measured:
/// at 56 sessions of 48 kHz input and JSON poses on one core of the 2-core
/// AMD EPYC VM, the runtime's threads used 0.12 of the core and the engine
/// thread 0.67, with 0.0099 CPU seconds per second timed at startup per
/// session in a full tick: 0.0021 per session, 0.21 of that (a quarter with
/// room to spare, benches/BENCHMARKS.md).
const RUNTIME_PART: f64 = 0.25;
/// How far back the engine's full ticks price a session.
const TICK_MEMORY: Duration = Duration::from_secs(10);
/// Full ticks within `TICK_MEMORY` before they, not the startup timing,
/// price a session: a third of a second of a busy engine.
const FULL_TICKS_TO_PRICE: usize = 50;
/// How long the startup timing of a session runs.
const BENCH_BUDGET: Duration = Duration::from_millis(200);
/// How often the server samples its CPU time.
pub const SAMPLE_INTERVAL: Duration = Duration::from_millis(250);

pub struct LoadMeter {
    /// CPUs the process may use (its affinity mask and cgroup quota).
    cpus: f64,
    /// The most load admitted, as a share of `cpus`; 0: admission by load is off.
    max_load: f64,
    /// What one more session adds to the load, as a share of `cpus`, by the
    /// startup timing.
    startup_share: f64,
    full_ticks: Arc<FullTicks>,
    window: Mutex<Window>,
}

/// The engine's recent full ticks, and so what a session costs in the ticks
/// the server runs now.
pub struct FullTicks {
    batch: usize,
    fps: f64,
    recent: Mutex<VecDeque<(Instant, Duration)>>,
}

impl FullTicks {
    /// Ticks of `batch` steps (`--max-batch`), at `fps` steps per session-second.
    pub fn new(batch: usize, fps: f64) -> Self {
        Self {
            batch,
            fps,
            recent: Mutex::default(),
        }
    }

    /// Counts a tick of `steps` that took `duration`, if it was full.
    pub fn record(&self, steps: usize, duration: Duration) {
        self.record_at(Instant::now(), steps, duration);
    }

    fn record_at(&self, at: Instant, steps: usize, duration: Duration) {
        if steps != self.batch {
            return;
        }
        let mut recent = self.recent.lock().expect("no panic while locked");
        recent.push_back((at, duration));
        while recent.front().is_some_and(|&(t, _)| at - t > TICK_MEMORY) {
            recent.pop_front();
        }
    }

    /// CPU seconds per second a session adds by the median full tick of the
    /// last `TICK_MEMORY` before `now`, if there were enough.
    fn session_seconds_at(&self, now: Instant) -> Option<f64> {
        let recent = self.recent.lock().expect("no panic while locked");
        let mut durations: Vec<Duration> = (recent.iter())
            .filter(|&&(t, _)| now.saturating_duration_since(t) <= TICK_MEMORY)
            .map(|&(_, d)| d)
            .collect();
        if durations.len() < FULL_TICKS_TO_PRICE {
            return None;
        }
        let middle = durations.len() / 2;
        let (_, median, _) = durations.select_nth_unstable(middle);
        Some(priced(*median, self.batch, self.fps))
    }
}

#[derive(Default)]
struct Window {
    /// The samples of the last `WINDOW + SETTLING`.
    samples: VecDeque<Sample>,
    load: f64,
    /// Sessions open throughout the last `WINDOW + SETTLING`: those whose
    /// whole cost the load shows.
    counted: usize,
}

#[derive(Debug, Clone, Copy)]
struct Sample {
    at: Instant,
    cpu: Duration,
    sessions: usize,
}

/// What the meter knows now, for `/metrics` and `server_full`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// CPU time per second over the window, as a share of the CPUs.
    pub load: f64,
    /// Sessions whose whole cost that load includes.
    pub counted: usize,
    /// What one more session adds, as a share of the CPUs (by the recent
    /// full ticks, or timed at startup).
    pub share: f64,
    /// Sessions that fit within the load limit: those counted, and as many
    /// more as the room left holds at that share.
    pub capacity: usize,
}

impl LoadMeter {
    /// `session_seconds`: CPU seconds per second one more session adds, by
    /// the startup timing; `full_ticks` take over from it.
    pub fn new(max_load: f64, session_seconds: f64, full_ticks: Arc<FullTicks>) -> Self {
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
        Self::with_cpus(cpus, max_load, session_seconds, full_ticks)
    }

    fn with_cpus(
        cpus: f64,
        max_load: f64,
        session_seconds: f64,
        full_ticks: Arc<FullTicks>,
    ) -> Self {
        Self {
            cpus,
            max_load,
            startup_share: session_seconds / cpus,
            full_ticks,
            window: Mutex::new(Window::default()),
        }
    }

    pub fn cpus(&self) -> f64 {
        self.cpus
    }

    pub fn max_load(&self) -> f64 {
        self.max_load
    }

    /// Takes one sample of the process's CPU time with `sessions` open.
    pub fn sample(&self, sessions: usize) {
        self.record(Instant::now(), process_cpu_time(), sessions);
    }

    fn record(&self, at: Instant, cpu: Duration, sessions: usize) {
        let mut window = self.window.lock().expect("no panic while locked");
        let samples = &mut window.samples;
        samples.push_back(Sample { at, cpu, sessions });
        while samples
            .front()
            .is_some_and(|s| at - s.at > WINDOW + SETTLING)
        {
            samples.pop_front();
        }
        let Some(first) = samples.iter().find(|s| at - s.at <= WINDOW).copied() else {
            return;
        };
        let span = (at - first.at).as_secs_f64();
        if span < WINDOW.as_secs_f64() / 2.0 {
            return;
        }
        let counted = samples.iter().map(|s| s.sessions).min().unwrap_or(0);
        window.load = cpu.saturating_sub(first.cpu).as_secs_f64() / span / self.cpus;
        window.counted = counted;
    }

    /// Whether one more session fits beside `open` ones.
    pub fn admits(&self, open: usize) -> bool {
        if open == 0 || self.max_load == 0.0 {
            return true;
        }
        let reading = self.reading();
        open < reading.capacity && reading.load < self.max_load
    }

    pub fn reading(&self) -> Reading {
        self.reading_at(Instant::now())
    }

    fn reading_at(&self, now: Instant) -> Reading {
        let share = (self.full_ticks.session_seconds_at(now))
            .map_or(self.startup_share, |seconds| seconds / self.cpus);
        let window = self.window.lock().expect("no panic while locked");
        let capacity = if self.max_load == 0.0 {
            usize::MAX
        } else {
            // The epsilon keeps 0.7 / 0.0125 at 56, not 55.99... floored.
            let room = (self.max_load - window.load) / share + 1e-9;
            (window.counted as f64 + room).max(0.0).floor() as usize
        };
        Reading {
            load: window.load,
            counted: window.counted,
            share,
            capacity,
        }
    }
}

/// CPU seconds per second that one more session adds once ticks are full:
/// the median tick of `batch` real sessions through the whole pipeline, fed
/// 48 kHz audio (`bench::pipeline`), per session, one tick per frame, and
/// the runtime's part on top (`RUNTIME_PART`). The median, so that a moment
/// of a busy machine at startup does not make sessions look dearer than
/// they are.
pub fn session_seconds(model: &Arc<Model>, batch: usize) -> Result<f64, ModelError> {
    const RATE: u32 = 48_000;
    let speech = Pcm {
        sample_rate: RATE,
        samples: crate::bench::filler(RATE as usize * 4, 5),
    };
    let timing = crate::bench::pipeline(model, &speech, batch, BENCH_BUDGET)?;
    Ok(priced(timing.p50, batch, model.bundle.fps))
}

/// CPU seconds per second of a session whose steps run in ticks of `batch`
/// taking `tick`, one step per frame, with the runtime's part on top.
fn priced(tick: Duration, batch: usize, fps: f64) -> f64 {
    tick.as_secs_f64() / batch as f64 * fps * (1.0 + RUNTIME_PART)
}

/// CPU time used by every thread of this process so far.
fn process_cpu_time() -> Duration {
    // SAFETY: getrusage only writes the struct it is given.
    let usage = unsafe {
        let mut usage = std::mem::zeroed::<libc::rusage>();
        libc::getrusage(libc::RUSAGE_SELF, &mut usage);
        usage
    };
    let time = |t: libc::timeval| Duration::new(t.tv_sec as u64, t.tv_usec as u32 * 1000);
    time(usage.ru_utime) + time(usage.ru_stime)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Samples every quarter second from `from` to `to` seconds after
    /// `origin`, the process having used `cpu_per_second` CPU seconds per
    /// second since `origin`, with `sessions` open.
    fn feed(
        meter: &LoadMeter,
        origin: Instant,
        (from, to): (f64, f64),
        cpu_per_second: f64,
        sessions: usize,
    ) {
        for quarter in (from * 4.0) as u32..=(to * 4.0) as u32 {
            let elapsed = quarter as f64 / 4.0;
            let at = origin + Duration::from_secs_f64(elapsed);
            meter.record(
                at,
                Duration::from_secs_f64(elapsed * cpu_per_second),
                sessions,
            );
        }
    }

    /// A meter with no full tick seen yet (ticks of 8 steps at 30 fps).
    fn fresh_meter(cpus: f64, max_load: f64, session_seconds: f64) -> LoadMeter {
        let full_ticks = Arc::new(FullTicks::new(8, 30.0));
        LoadMeter::with_cpus(cpus, max_load, session_seconds, full_ticks)
    }

    #[test]
    fn a_fresh_server_admits_by_the_startup_share() {
        // One CPU, a limit of 70 %, a session adding 1.25 % of it: 56 fit.
        let meter = fresh_meter(1.0, 0.7, 0.0125);
        assert_eq!(meter.reading().capacity, 56);
        assert!(meter.admits(0) && meter.admits(55));
        assert!(!meter.admits(56));
    }

    #[test]
    fn the_room_left_by_the_measured_load_holds_more_at_the_share() {
        // Two CPUs, 20 sessions using 0.6 CPU seconds per second (30 %): the
        // remaining 40 % holds 40 more at 1 % (2 % of one CPU) each.
        let meter = fresh_meter(2.0, 0.7, 0.02);
        feed(&meter, Instant::now(), (0.0, 4.0), 0.6, 20);
        let reading = meter.reading();
        assert!((reading.load - 0.3).abs() < 1e-9, "{reading:?}");
        assert_eq!((reading.counted, reading.capacity), (20, 60), "{reading:?}");
        assert!(meter.admits(59) && !meter.admits(60));
    }

    #[test]
    fn sessions_opened_within_the_settling_time_are_charged_in_full() {
        // 20 sessions for 4 s, then 30 for the last second: the load does
        // not show the 10 new ones yet, so they count at the startup share.
        let meter = fresh_meter(1.0, 0.7, 0.01);
        let origin = Instant::now();
        feed(&meter, origin, (0.0, 4.0), 0.3, 20);
        feed(&meter, origin, (4.25, 5.0), 0.3, 30);
        assert_eq!(meter.reading().counted, 20);
        assert_eq!(meter.reading().capacity, 60);
        feed(&meter, origin, (5.25, 8.5), 0.4, 30);
        let settled = meter.reading();
        assert_eq!((settled.counted, settled.capacity), (30, 60), "{settled:?}");
    }

    #[test]
    fn a_load_over_the_limit_holds_fewer_than_are_open() {
        let meter = fresh_meter(1.0, 0.7, 0.01);
        feed(&meter, Instant::now(), (0.0, 4.0), 0.9, 50);
        assert_eq!(meter.reading().capacity, 30);
        assert!(!meter.admits(30) && !meter.admits(49));
    }

    #[test]
    fn no_session_is_admitted_while_the_load_is_at_the_limit() {
        // Ten sessions loaded the CPU to 72 % and eight of them have just
        // ended: the two left are under the capacity of 8, but the load of
        // the window is still over the limit.
        let meter = fresh_meter(1.0, 0.7, 0.01);
        feed(&meter, Instant::now(), (0.0, 4.0), 0.72, 10);
        let reading = meter.reading();
        assert_eq!(reading.capacity, 8, "{reading:?}");
        assert!(!meter.admits(2), "{reading:?}");
        assert!(meter.admits(0), "an idle server always takes one");
    }

    #[test]
    fn enough_full_ticks_price_a_session_instead_of_the_startup_timing() {
        // Ticks of 8 steps taking 4 ms at 30 fps: 15 ms of CPU per second per
        // session, 18.75 ms with the runtime's part; on one CPU at 70 %, 37
        // sessions fit, where the startup timing (1 %) let 70 in.
        let meter = fresh_meter(1.0, 0.7, 0.01);
        let origin = Instant::now();
        let tick = Duration::from_millis(4);
        for index in 0..FULL_TICKS_TO_PRICE {
            let at = origin + Duration::from_millis(7 * index as u64);
            meter.full_ticks.record_at(at, 8, tick);
            meter.full_ticks.record_at(at, 5, 4 * tick);
        }
        let at = |seconds: u64| origin + Duration::from_secs(seconds);
        let priced = meter.reading_at(at(1));
        assert!((priced.share - 0.01875).abs() < 1e-12, "{priced:?}");
        assert_eq!(priced.capacity, 37);
        // Ten seconds without a full tick: the startup timing again.
        assert_eq!(meter.reading_at(at(11)).capacity, 70);
    }

    #[test]
    fn fewer_full_ticks_than_enough_leave_the_startup_timing() {
        let meter = fresh_meter(1.0, 0.7, 0.01);
        let origin = Instant::now();
        for index in 1..FULL_TICKS_TO_PRICE {
            let at = origin + Duration::from_millis(7 * index as u64);
            meter.full_ticks.record_at(at, 8, Duration::from_millis(4));
        }
        assert_eq!(
            meter.reading_at(origin + Duration::from_secs(1)).share,
            0.01
        );
    }

    #[test]
    fn zero_turns_admission_by_load_off() {
        let meter = fresh_meter(1.0, 0.0, 0.06);
        feed(&meter, Instant::now(), (0.0, 3.0), 1.0, 10);
        assert!(meter.admits(100_000));
    }

    #[test]
    fn the_process_cpu_time_grows_with_work() {
        let (before, started) = (process_cpu_time(), Instant::now());
        let mut x = 0u64;
        while process_cpu_time() - before < Duration::from_millis(10) {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            assert!(
                started.elapsed() < Duration::from_secs(60),
                "CPU time stood still"
            );
        }
    }
}
