//! Admission by measured load. What a session costs depends on the machine,
//! the model and how many sessions share a batch, so the server measures it
//! instead of trusting a fixed `--max-sessions`: every quarter second it
//! samples its own CPU time (every thread: the engine's and the runtime's),
//! and over the last two seconds it knows its load (CPU time per second, as a
//! share of the CPUs it may use) and the share of one session. A new session
//! is admitted only while the sessions open plus one, at that share, stay
//! within `--max-cpu-load`; otherwise the client gets `server_full` and
//! `/readyz` answers 503, so that a load balancer sends the next client
//! elsewhere, and admission resumes as soon as the load falls.
//!
//! The share of a session falls as sessions are added (a batch shares the
//! graph calls), so the load is not the session count times one share: once
//! the server has held two session counts at least two apart, each for a
//! whole window, it fits the load as a fixed part plus a marginal share per
//! session (least squares over the counts it has held) and admits while that
//! line, at one more session, stays within the limit. Until then it uses the
//! mean share, which errs on the safe side. A fresh server, with nothing
//! measured yet, takes the share of a lone session from one model step at
//! batch 1, timed at startup: dearer than a session among many, so a burst of
//! clients at start is admitted cautiously too. Whatever the estimate, no
//! session is admitted while the measured load is at the limit.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::model::{Model, ModelError};

/// How far back the load is measured.
const WINDOW: Duration = Duration::from_secs(2);
/// How often the server samples its CPU time.
pub const SAMPLE_INTERVAL: Duration = Duration::from_millis(250);
/// Session counts whose load is remembered for the fit.
const REMEMBERED_COUNTS: usize = 32;
/// Weight of a new window in a count's remembered load.
const NEW_WINDOW_WEIGHT: f64 = 0.3;
/// The fitted marginal share is taken as at least this part of the mean
/// share at the largest count held, so that noise cannot make sessions look
/// nearly free.
const LEAST_MARGINAL_PART: f64 = 0.5;

pub struct LoadMeter {
    /// CPUs the process may use (its affinity mask and cgroup quota).
    cpus: f64,
    /// The most load admitted, as a share of `cpus`; 0: admission by load is off.
    max_load: f64,
    /// One session's share of `cpus` until one is measured.
    initial_share: f64,
    window: Mutex<Window>,
}

#[derive(Default)]
struct Window {
    samples: VecDeque<Sample>,
    load: f64,
    /// One session's share, once a window with sessions throughout was measured.
    share: Option<f64>,
    /// Load by session count, of windows that held that count throughout,
    /// with when each was last seen (a sample number), for forgetting.
    held: BTreeMap<usize, (f64, u64)>,
    windows: u64,
}

#[derive(Debug, Clone, Copy)]
struct Sample {
    at: Instant,
    cpu: Duration,
    sessions: usize,
}

/// What the meter knows now, for `/metrics`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// CPU time per second over the window, as a share of the CPUs.
    pub load: f64,
    /// What one more session costs, as a share of the CPUs (the marginal
    /// share of the fit, else the mean share), over a fixed part of the load
    /// (0 without a fit), and whether it was measured (else it is the
    /// startup estimate).
    pub share: f64,
    pub fixed: f64,
    pub measured: bool,
    /// Sessions that fit within the load limit at that share.
    pub capacity: usize,
}

impl LoadMeter {
    /// `initial_session_seconds`: CPU seconds a lone session costs per second.
    pub fn new(max_load: f64, initial_session_seconds: f64) -> Self {
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
        Self::with_cpus(cpus, max_load, initial_session_seconds)
    }

    fn with_cpus(cpus: f64, max_load: f64, initial_session_seconds: f64) -> Self {
        Self {
            cpus,
            max_load,
            initial_share: initial_session_seconds / cpus,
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
        while samples.front().is_some_and(|s| at - s.at > WINDOW) {
            samples.pop_front();
        }
        let first = *samples.front().expect("just pushed");
        let span = (at - first.at).as_secs_f64();
        if span < WINDOW.as_secs_f64() / 2.0 {
            return;
        }
        let load = cpu.saturating_sub(first.cpu).as_secs_f64() / span / self.cpus;
        let fewest = samples.iter().map(|s| s.sessions).min().unwrap_or(0);
        let mean = samples.iter().map(|s| s.sessions).sum::<usize>() as f64 / samples.len() as f64;
        let most = samples.iter().map(|s| s.sessions).max().unwrap_or(0);
        window.load = load;
        // A window with idle moments would make a session look cheaper than it is.
        if fewest > 0 {
            window.share = Some(load / mean);
        }
        if fewest > 0 && fewest == most {
            window.remember(fewest, load);
        }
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
        let window = self.window.lock().expect("no panic while locked");
        let (fixed, share) = match window.fit() {
            Some(line) => line,
            None => (0.0, window.share.unwrap_or(self.initial_share)),
        };
        let capacity = if self.max_load == 0.0 {
            usize::MAX
        } else {
            // The epsilon keeps 0.7 / 0.0125 at 56, not 55.99... floored.
            ((self.max_load - fixed).max(0.0) / share + 1e-9).floor() as usize
        };
        Reading {
            load: window.load,
            share,
            fixed,
            measured: window.share.is_some(),
            capacity,
        }
    }
}

impl Window {
    fn remember(&mut self, sessions: usize, load: f64) {
        self.windows += 1;
        let seen = self.windows;
        let entry = self.held.entry(sessions).or_insert((load, seen));
        *entry = (entry.0 + NEW_WINDOW_WEIGHT * (load - entry.0), seen);
        if self.held.len() > REMEMBERED_COUNTS {
            let oldest = (self.held.iter())
                .min_by_key(|(_, (_, seen))| *seen)
                .map(|(count, _)| *count)
                .expect("not empty");
            self.held.remove(&oldest);
        }
    }

    /// The load as (fixed part, marginal share per session), fitted by least
    /// squares over the session counts held, if they span two sessions or
    /// more; the marginal share is kept to at least `LEAST_MARGINAL_PART` of
    /// the mean share at the largest count.
    fn fit(&self) -> Option<(f64, f64)> {
        let (&fewest, _) = self.held.first_key_value()?;
        let (&most, &(load_at_most, _)) = self.held.last_key_value()?;
        if most < fewest + 2 {
            return None;
        }
        let n = self.held.len() as f64;
        let mean_x = self.held.keys().map(|&x| x as f64).sum::<f64>() / n;
        let mean_y = self.held.values().map(|(y, _)| y).sum::<f64>() / n;
        let (mut covariance, mut variance) = (0.0, 0.0);
        for (&x, &(y, _)) in &self.held {
            let dx = x as f64 - mean_x;
            covariance += dx * (y - mean_y);
            variance += dx * dx;
        }
        let least = LEAST_MARGINAL_PART * load_at_most / most as f64;
        let marginal = (covariance / variance).max(least);
        let fixed = (mean_y - marginal * mean_x).max(0.0);
        Some((fixed, marginal))
    }
}

/// CPU seconds per second that one session costs alone: the CPU time of
/// model steps at batch 1 (the dearest a step gets per session), 30 of them
/// a second. CPU time rather than wall time, so that a machine busy at
/// startup does not make sessions look dearer than they are.
pub fn lone_session_seconds(model: &Model) -> Result<f64, ModelError> {
    let before = thread_cpu_time();
    let timing = crate::bench::graphs(model, 1, Duration::from_millis(100))?;
    let per_step = (thread_cpu_time() - before).as_secs_f64() / timing.ticks as f64;
    Ok(per_step * model.bundle.fps)
}

/// CPU time used by every thread of this process so far.
fn process_cpu_time() -> Duration {
    cpu_time(libc::RUSAGE_SELF)
}

/// CPU time used by the calling thread so far (the process's elsewhere).
fn thread_cpu_time() -> Duration {
    #[cfg(target_os = "linux")]
    return cpu_time(libc::RUSAGE_THREAD);
    #[cfg(not(target_os = "linux"))]
    return cpu_time(libc::RUSAGE_SELF);
}

fn cpu_time(who: libc::c_int) -> Duration {
    // SAFETY: getrusage only writes the struct it is given.
    let usage = unsafe {
        let mut usage = std::mem::zeroed::<libc::rusage>();
        libc::getrusage(who, &mut usage);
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

    /// A one-CPU meter (limit 70 %, a lone session 6 %) that held `first`
    /// and then `second` (load, sessions) for three seconds each.
    fn held_two_counts(first: (f64, usize), second: (f64, usize)) -> Reading {
        let meter = LoadMeter::with_cpus(1.0, 0.7, 0.06);
        let origin = Instant::now();
        feed(&meter, origin, (0.0, 3.0), first.0, first.1);
        feed(&meter, origin, (3.25, 6.25), second.0, second.1);
        meter.reading()
    }

    #[test]
    fn a_fresh_server_admits_by_the_share_of_a_lone_session() {
        // One CPU, a limit of 70 %, a lone session costing 6 % of it: 11 fit.
        let meter = LoadMeter::with_cpus(1.0, 0.7, 0.06);
        assert_eq!(meter.reading().capacity, 11);
        assert!(meter.admits(0) && meter.admits(10));
        assert!(!meter.admits(11));
    }

    #[test]
    fn the_measured_share_replaces_the_initial_one() {
        // Two CPUs, 20 sessions using 0.5 CPU seconds per second: 1.25 % each.
        let meter = LoadMeter::with_cpus(2.0, 0.7, 0.06);
        feed(&meter, Instant::now(), (0.0, 3.0), 0.5, 20);
        let reading = meter.reading();
        assert!((reading.load - 0.25).abs() < 1e-9, "{reading:?}");
        assert_eq!(reading.capacity, 56);
        assert!(meter.admits(55) && !meter.admits(56));
    }

    #[test]
    fn idle_moments_in_the_window_leave_the_share_as_it_was() {
        let meter = LoadMeter::with_cpus(1.0, 0.7, 0.06);
        let origin = Instant::now();
        feed(&meter, origin, (0.0, 1.0), 0.01, 0);
        feed(&meter, origin, (1.25, 2.25), 0.01, 5);
        assert_eq!(
            meter.reading().capacity,
            11,
            "a window with no session counts nothing"
        );
    }

    #[test]
    fn a_line_through_the_counts_held_admits_by_the_marginal_share() {
        // One CPU: 10 sessions load it 25 %, 20 sessions 35 %: a base of 15 %
        // and 1 % per session, so 55 fit in 70 % (the mean share at 20, 1.75 %,
        // would admit only 40).
        let reading = held_two_counts((0.25, 10), (0.35, 20));
        assert!((reading.share - 0.01).abs() < 1e-9, "{reading:?}");
        assert!((reading.fixed - 0.15).abs() < 1e-9, "{reading:?}");
        assert_eq!(reading.capacity, 55);
    }

    #[test]
    fn counts_too_close_together_are_not_fitted() {
        let reading = held_two_counts((0.25, 10), (0.26, 11));
        assert_eq!((reading.fixed, reading.capacity), (0.0, 29), "{reading:?}");
    }

    #[test]
    fn noise_cannot_make_sessions_nearly_free() {
        // The same load at 10 and 12 sessions: the marginal share is held at
        // half the mean share at 12 (0.40 / 12 / 2).
        let reading = held_two_counts((0.40, 10), (0.40, 12));
        assert!((reading.share - 0.4 / 24.0).abs() < 1e-9, "{reading:?}");
        assert_eq!(reading.capacity, 29);
    }

    #[test]
    fn no_session_is_admitted_while_the_load_is_at_the_limit() {
        // A lone session estimated at 0.1 %, but the process busy at 70 %
        // (sessions coming and going, so no share is measured).
        let meter = LoadMeter::with_cpus(1.0, 0.7, 0.001);
        let origin = Instant::now();
        for second in 0..3 {
            let from = second as f64;
            feed(&meter, origin, (from, from + 0.5), 0.7, 1);
            feed(&meter, origin, (from + 0.75, from + 0.75), 0.7, 0);
        }
        let reading = meter.reading();
        assert_eq!(reading.capacity, 700, "{reading:?}");
        assert!(meter.admits(0), "an idle server always takes one");
        assert!(!meter.admits(1), "{reading:?}");
    }

    #[test]
    fn zero_turns_admission_by_load_off() {
        let meter = LoadMeter::with_cpus(1.0, 0.0, 0.06);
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
