//! When an engine thread runs a tick and which due steps it takes: the
//! batching policy, kept apart from the thread so that it is a pure function
//! of the moment and the queue.
//!
//! A tick's graphs cost almost the same for a few sessions as for a full
//! tile of tract's matrix kernel (8 rows on AVX2: batches of 2 to 8 all cost
//! two to three times batch 1, benches/BENCHMARKS.md), and every tile past
//! it as much again. So a tick takes at most `max_batch` steps, oldest first, and
//! under load a due step may wait a little for others to join its batch;
//! it waits only when steps are falling due fast enough to bring it to half
//! a batch before the window closes (a tick of half a batch costs little
//! more than a tick of two), and from half on only while the whole batch can
//! still fill in time; so a lightly loaded server steps at once.

use std::time::{Duration, Instant};

/// How an engine thread batches due steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchPolicy {
    /// The most steps one tick runs, and the batch a due step may wait for.
    pub max_batch: usize,
    /// How long the oldest due step may wait for the batch to fill.
    pub window: Duration,
}

impl Default for BatchPolicy {
    /// A tile of the AVX2 kernel, and a wait of a quarter of a frame.
    fn default() -> Self {
        Self {
            max_batch: 8,
            window: Duration::from_millis(8),
        }
    }
}

/// What the thread does next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Next {
    /// Run a tick now.
    Tick,
    /// Apply input until this moment (or until the batch fills), then ask again.
    Gather(Instant),
}

/// The queue as the policy sees it.
#[derive(Debug, Clone, Copy)]
pub struct Queue {
    /// Steps due now (at most one per session counts: a tick steps each
    /// session once).
    pub due: usize,
    /// When the step that has waited longest fell due.
    pub oldest: Instant,
    /// Whether another step can still join: some session has none due and
    /// input is still coming.
    pub more_can_join: bool,
    /// Steps falling due per second, lately ([`DueRate`]).
    pub rate: f64,
}

impl BatchPolicy {
    pub fn next(&self, queue: &Queue, now: Instant) -> Next {
        if queue.due >= self.max_batch || !queue.more_can_join || queue.rate <= 0.0 {
            return Next::Tick;
        }
        let deadline = queue.oldest + self.window;
        // In seconds, not as a Duration: after a long idle the rate is so
        // small that the time to fill would overflow one.
        // Below half a batch, half is worth a wait; from there on only a
        // full batch is, since a tick of 5 costs what a tick of 8 does.
        let half = self.max_batch.div_ceil(2);
        let target = if queue.due < half {
            half
        } else {
            self.max_batch
        };
        let seconds_to_fill = (target - queue.due) as f64 / queue.rate;
        let seconds_left = deadline.saturating_duration_since(now).as_secs_f64();
        if seconds_to_fill <= seconds_left {
            Next::Gather(deadline)
        } else {
            Next::Tick
        }
    }
}

/// A session's due step, as [`Choice`] ranks it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct DueStep {
    /// Only the end of its stream made it due: part of the tail, which no
    /// live listener is waiting on, so it yields to steps of live input.
    pub after_end: bool,
    pub since: Instant,
}

/// Which sessions a tick steps: at most `max_batch` of those with a step
/// due, live input before tails, oldest first. Keeps its buffers from tick
/// to tick, so that choosing allocates nothing once warm.
#[derive(Debug, Default)]
pub struct Choice {
    ranked: Vec<(DueStep, usize)>,
    chosen: Vec<bool>,
}

impl Choice {
    /// `due[i]` is session i's due step, if any; returns one flag per
    /// session, set for those the tick takes.
    pub fn choose(&mut self, due: &[Option<DueStep>], max_batch: usize) -> &[bool] {
        self.ranked.clear();
        self.ranked.extend(
            due.iter()
                .enumerate()
                .filter_map(|(index, step)| step.map(|step| (step, index))),
        );
        self.ranked.sort_unstable();
        self.chosen.clear();
        self.chosen.resize(due.len(), false);
        for &(_, index) in self.ranked.iter().take(max_batch) {
            self.chosen[index] = true;
        }
        &self.chosen
    }

    /// The flags of the last choice.
    pub fn chosen(&self) -> &[bool] {
        &self.chosen
    }
}

/// Steps falling due per second, over the last few tenths of a second.
#[derive(Debug, Clone)]
pub struct DueRate {
    counted: usize,
    since: Instant,
    rate: f64,
}

/// How often the rate is brought up to date; each period weighs as much as
/// everything before it.
const RATE_PERIOD: Duration = Duration::from_millis(200);

impl DueRate {
    pub fn new(now: Instant) -> Self {
        Self {
            counted: 0,
            since: now,
            rate: 0.0,
        }
    }

    /// `steps` more fell due at `now`.
    pub fn note(&mut self, steps: usize, now: Instant) {
        self.roll(now);
        self.counted += steps;
    }

    pub fn per_second(&mut self, now: Instant) -> f64 {
        self.roll(now);
        self.rate
    }

    fn roll(&mut self, now: Instant) {
        let elapsed = now.saturating_duration_since(self.since);
        if elapsed < RATE_PERIOD {
            return;
        }
        let fresh = self.counted as f64 / elapsed.as_secs_f64();
        self.rate = (self.rate + fresh) / 2.0;
        self.counted = 0;
        self.since = now;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    fn policy() -> BatchPolicy {
        BatchPolicy {
            max_batch: 8,
            window: 8 * MS,
        }
    }

    fn queue(due: usize, oldest: Instant, rate: f64) -> Queue {
        Queue {
            due,
            oldest,
            more_can_join: true,
            rate,
        }
    }

    #[test]
    fn a_due_step_waits_only_while_half_the_batch_is_expected_in_the_window() {
        let now = Instant::now();
        // 3 more make half of 8; at 400 a second they come in 7.5 ms, within 8.
        assert_eq!(
            policy().next(&queue(1, now, 400.0), now),
            Next::Gather(now + 8 * MS)
        );
        // At 360 a second the 3 take 8.3 ms: step at once.
        assert_eq!(policy().next(&queue(1, now, 360.0), now), Next::Tick);
        // 3 ms into the window with 4 due (half already), only the full
        // batch is worth the wait: 4 more within the 5 ms left.
        let oldest = now - 3 * MS;
        assert_eq!(
            policy().next(&queue(4, oldest, 1000.0), now),
            Next::Gather(oldest + 8 * MS)
        );
        assert_eq!(policy().next(&queue(4, oldest, 700.0), now), Next::Tick);
        // The window closed.
        assert_eq!(policy().next(&queue(7, now - 8 * MS, 1e9), now), Next::Tick);
    }

    #[test]
    fn a_full_batch_a_closed_input_or_an_idle_server_steps_at_once() {
        let now = Instant::now();
        assert_eq!(policy().next(&queue(8, now, 1e6), now), Next::Tick);
        assert_eq!(policy().next(&queue(20, now, 1e6), now), Next::Tick);
        assert_eq!(policy().next(&queue(1, now, 0.0), now), Next::Tick);
        assert_eq!(policy().next(&queue(1, now, 1e-300), now), Next::Tick);
        let no_one_else = Queue {
            more_can_join: false,
            ..queue(1, now, 1e6)
        };
        assert_eq!(policy().next(&no_one_else, now), Next::Tick);
        let no_window = BatchPolicy {
            window: Duration::ZERO,
            ..policy()
        };
        assert_eq!(no_window.next(&queue(1, now, 1e9), now), Next::Tick);
    }

    #[test]
    fn a_tick_takes_live_steps_before_tails_and_the_oldest_first() {
        let t0 = Instant::now();
        let live = |ms| {
            Some(DueStep {
                after_end: false,
                since: t0 + ms * MS,
            })
        };
        let tail = |ms| {
            Some(DueStep {
                after_end: true,
                since: t0 + ms * MS,
            })
        };
        let due = [tail(0), live(5), None, live(2), live(9), tail(1)];
        let mut choice = Choice::default();
        let expected: [(usize, [bool; 6]); 4] = [
            (3, [false, true, false, true, true, false]),
            (4, [true, true, false, true, true, false]),
            (100, [true, true, false, true, true, true]),
            (1, [false, false, false, true, false, false]),
        ];
        for (max_batch, chosen) in expected {
            assert_eq!(choice.choose(&due, max_batch), chosen, "{max_batch}");
        }
    }

    #[test]
    fn the_due_rate_follows_the_steps_falling_due() {
        let t0 = Instant::now();
        let mut rate = DueRate::new(t0);
        assert_eq!(rate.per_second(t0), 0.0);
        // 100 steps in each 200 ms: 500 a second, approached by halves.
        for period in 1..=12 {
            for step in 0..100 {
                rate.note(1, t0 + (period - 1) * 200 * MS + step * MS);
            }
        }
        let steady = rate.per_second(t0 + 2400 * MS);
        assert!((steady - 500.0).abs() < 1.0, "{steady}");
        // Then nothing for a second: the rate falls.
        let idle = rate.per_second(t0 + 3400 * MS);
        assert!(idle < 300.0, "{idle}");
    }
}
