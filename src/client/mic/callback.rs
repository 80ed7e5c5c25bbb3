//! The audio callback's side of the microphone: it runs on the sound
//! system's thread, so it only mixes each block to mono, pushes the frames
//! into a lock-free ring (rtrb) and notes in a second ring when the block's
//! first frame was captured (cpal's capture timestamp). No lock, allocation
//! or blocking call here; a frame that finds the ring full is dropped and
//! counted.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use cpal::{FromSample, Sample};
use rtrb::{Consumer, Producer, RingBuffer};

/// Capture notes the ring holds: the callback and the capture thread both
/// run every few milliseconds; a note that finds no room is skipped (the
/// next one says as much).
const MARK_QUEUE: usize = 64;

/// The callback's and the capture thread's ends of a ring of `frames` frames
/// and of its capture notes; frames the callback finds no room for are
/// counted in `dropped`.
pub(super) fn rings(frames: usize, dropped: Arc<AtomicU64>) -> (RingInput, Rings) {
    let (producer, consumer) = RingBuffer::new(frames);
    let (marks_out, marks) = RingBuffer::new(MARK_QUEUE);
    let input = RingInput {
        ring: producer,
        marks: marks_out,
        pushed: 0,
        dropped,
    };
    (
        input,
        Rings {
            frames: consumer,
            marks,
        },
    )
}

/// The capture thread's ends of the callback's rings.
pub(super) struct Rings {
    pub(super) frames: Consumer<f32>,
    /// When the frames were captured, a note per callback.
    pub(super) marks: Consumer<CaptureMark>,
}

/// When the ring's frame `frame` (counted from the first frame pushed) was
/// at the microphone.
#[derive(Debug, Clone, Copy)]
pub(super) struct CaptureMark {
    frame: u64,
    at: Instant,
}

impl CaptureMark {
    /// When frame `frame` (fractional) was at the microphone, counting on
    /// from this note at the device's rate.
    pub(super) fn instant_of(&self, frame: f64, rate: u32) -> Instant {
        let seconds = (frame - self.frame as f64) / rate as f64;
        let offset = Duration::from_secs_f64(seconds.abs());
        if seconds >= 0.0 {
            self.at + offset
        } else {
            self.at.checked_sub(offset).unwrap_or(self.at)
        }
    }
}

/// What the audio callback owns: the rings it fills.
pub(super) struct RingInput {
    ring: Producer<f32>,
    marks: Producer<CaptureMark>,
    /// Frames pushed into the ring so far.
    pushed: u64,
    dropped: Arc<AtomicU64>,
}

impl RingInput {
    /// The audio callback's whole work: notes when the block's first frame
    /// was captured (before its frames, so the capture thread never reads a
    /// frame without its note), then pushes the frames.
    pub(super) fn push<T>(&mut self, data: &[T], channels: usize, info: &cpal::InputCallbackInfo)
    where
        T: Sample,
        f32: FromSample<T>,
    {
        let stamp = info.timestamp();
        let age = stamp.callback.duration_since(stamp.capture);
        let now = Instant::now();
        let mark = CaptureMark {
            frame: self.pushed,
            at: now.checked_sub(age).unwrap_or(now),
        };
        // A full note ring only loses precision: the last note still holds.
        let _ = self.marks.push(mark);
        self.pushed += push_mono(data, channels, &mut self.ring, &self.dropped);
    }
}

/// Each frame mixed to mono (the mean of its channels, as WAV files are
/// read) and pushed into the ring; a frame that finds the ring full is
/// dropped and counted. Returns the frames pushed.
fn push_mono<T>(data: &[T], channels: usize, ring: &mut Producer<f32>, dropped: &AtomicU64) -> u64
where
    T: Sample,
    f32: FromSample<T>,
{
    let mut lost = 0;
    let mut pushed = 0;
    for frame in data.chunks_exact(channels) {
        let sum: f32 = frame.iter().map(|&s| f32::from_sample(s)).sum();
        if ring.push(sum / channels as f32).is_ok() {
            pushed += 1;
        } else {
            lost += 1;
        }
    }
    if lost > 0 {
        dropped.fetch_add(lost, Ordering::Relaxed);
    }
    pushed
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::Ordering;
    use std::time::Duration;

    use super::*;

    #[test]
    fn the_callback_mixes_to_mono_and_counts_what_a_full_ring_drops() {
        let (mut producer, mut consumer) = RingBuffer::new(3);
        let dropped = AtomicU64::new(0);
        // Four stereo frames of i16 into a ring of three.
        let data: [i16; 8] = [16384, 0, -16384, -16384, 32767, 32767, 0, 0];
        assert_eq!(push_mono(&data, 2, &mut producer, &dropped), 3);
        let mono: Vec<f32> = std::iter::from_fn(|| consumer.pop().ok()).collect();
        assert_eq!(mono, vec![0.25, -0.5, 32767.0 / 32768.0]);
        assert_eq!(dropped.load(Ordering::Relaxed), 1);
    }

    #[test]
    fn a_capture_note_dates_the_frames_before_and_after_it_at_the_device_rate() {
        let at = Instant::now() + Duration::from_secs(10);
        let mark = CaptureMark { frame: 4800, at };
        assert_eq!(mark.instant_of(4800.0, 48000), at);
        assert_eq!(
            mark.instant_of(9600.0, 48000),
            at + Duration::from_millis(100)
        );
        assert_eq!(
            mark.instant_of(2400.0, 48000),
            at - Duration::from_millis(50)
        );
    }
}
