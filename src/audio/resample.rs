//! Streaming sample-rate conversion to the feature rate with rubato's FFT
//! resampler. Input is queued and resampled in fixed-size blocks, so the output
//! depends only on the samples, never on how they were split into pushes: a
//! stream fed in any chunking gives exactly the samples of the whole file.
//!
//! Downsampling (44.1 and 48 kHz, the rates live audio comes at) is causal, so
//! that a feature frame never waits for audio past its end: blocks of 3.3 ms
//! that divide 10 ms, and the FFT filter's delay (half an output block, 1.7 ms)
//! left in. After every 10 ms of input, every sample up to its end is out;
//! output sample n stands for time n / rate_out - 1.7 ms, a twentieth of a
//! frame. A linear-phase filter whose delay was trimmed would need that much
//! audio past a frame's end, and when frame and chunk ends coincide (every
//! third frame with 10 or 20 ms chunks) the frame would wait a whole chunk.
//! Upsampling (16 kHz speech) keeps 10 ms blocks with the delay trimmed, so
//! output sample n sits at time n / rate_out (benches/BENCHMARKS.md, "A
//! low-delay resampler").

use std::time::Duration;

use audioadapter_buffers::direct::InterleavedSlice;
use rubato::{Fft, FixedSync, Indexing, Resampler};

use super::AudioError;

/// The shortest block when downsampling: the FFT filter is as long as the
/// block, and from about 144 input samples on its cutoff (near the output's
/// 12 kHz Nyquist) leaves the 8 kHz the MFCC reads alone.
const MIN_DOWNSAMPLING_BLOCK: u32 = 144;
/// When upsampling, the filter's cutoff is the input's own Nyquist, the top
/// of the MFCC's band, where a shorter filter would change the highest mel
/// bands: 10 ms, as the default model was trained with.
const UPSAMPLING_BLOCK_SECONDS_INVERSE: u32 = 100;

/// The block, a whole number of the rate pair's smallest block (rate_in / gcd
/// samples: 2 at 48 kHz, 147 at 44.1 kHz). Downsampling: the shortest one of
/// at least `MIN_DOWNSAMPLING_BLOCK` that divides 10 ms of input, where 10 ms
/// is a whole number of samples (160 samples at 48 kHz, 147 at 44.1 kHz).
/// Upsampling: 10 ms (160 samples at 16 kHz).
fn block_samples(input_rate: u32, output_rate: u32) -> usize {
    let smallest = input_rate / greatest_common_divisor(input_rate, output_rate);
    let whole_blocks = |wanted: u32| wanted.div_ceil(smallest).max(1) * smallest;
    let block = if input_rate > output_rate {
        let shortest = whole_blocks(MIN_DOWNSAMPLING_BLOCK);
        // 10 ms is then a whole number of the smallest block (100 divides the gcd).
        let ten_ms = input_rate.is_multiple_of(100).then_some(input_rate / 100);
        ten_ms
            .and_then(|ten_ms| {
                (shortest..=ten_ms)
                    .step_by(smallest as usize)
                    .find(|&block| ten_ms.is_multiple_of(block))
            })
            .unwrap_or(shortest)
    } else {
        whole_blocks(input_rate / UPSAMPLING_BLOCK_SECONDS_INVERSE)
    };
    block as usize
}

fn greatest_common_divisor(a: u32, b: u32) -> u32 {
    if b == 0 {
        a
    } else {
        greatest_common_divisor(b, a % b)
    }
}

pub struct StreamResampler {
    converter: Option<Fft<f32>>,
    pending: Vec<f32>,
    /// One block's output, reused: a stream allocates nothing per block.
    block_out: Vec<f32>,
    input_rate: u32,
    output_rate: u32,
    input_total: u64,
    output: OutputTrim,
}

/// Drops the converter's leading delay (when upsampling) and counts what was emitted.
struct OutputTrim {
    delay_left: usize,
    emitted: u64,
}

impl OutputTrim {
    /// Appends `produced` to `out` after the delay, never past `limit` samples in all.
    fn emit(&mut self, produced: &[f32], out: &mut Vec<f32>, limit: u64) {
        let skip = self.delay_left.min(produced.len());
        self.delay_left -= skip;
        let room = (limit - self.emitted).min((produced.len() - skip) as u64) as usize;
        out.extend_from_slice(&produced[skip..skip + room]);
        self.emitted += room as u64;
    }
}

impl StreamResampler {
    pub fn new(input_rate: u32, output_rate: u32) -> Result<Self, AudioError> {
        super::check_sample_rate(input_rate)?;
        let converter = if input_rate == output_rate {
            None
        } else {
            let fft = Fft::<f32>::new(
                input_rate as usize,
                output_rate as usize,
                block_samples(input_rate, output_rate),
                1,
                FixedSync::Input,
            )
            .map_err(|_| AudioError::SampleRate(input_rate))?;
            Some(fft)
        };
        let delay_left = match &converter {
            Some(converter) if input_rate < output_rate => converter.output_delay(),
            _ => 0,
        };
        let block_out = vec![0.0; converter.as_ref().map_or(0, |c| c.output_frames_max())];
        Ok(Self {
            converter,
            pending: Vec::new(),
            block_out,
            input_rate,
            output_rate,
            input_total: 0,
            output: OutputTrim {
                delay_left,
                emitted: 0,
            },
        })
    }

    /// How far the output trails its input: output sample n stands for the
    /// input at time n / rate_out - lag (the filter's delay, left in when
    /// downsampling; zero otherwise).
    pub fn lag(&self) -> Duration {
        match &self.converter {
            Some(converter) if self.input_rate > self.output_rate => {
                Duration::from_secs_f64(converter.output_delay() as f64 / self.output_rate as f64)
            }
            _ => Duration::ZERO,
        }
    }

    /// Resamples what `input` completes and appends it to `out`.
    pub fn push(&mut self, input: &[f32], out: &mut Vec<f32>) {
        self.input_total += input.len() as u64;
        let Some(converter) = self.converter.as_mut() else {
            self.output.emit(input, out, u64::MAX);
            return;
        };
        self.pending.extend_from_slice(input);
        let chunk = converter.input_frames_next();
        let mut consumed = 0;
        while self.pending.len() - consumed >= chunk {
            let block = &self.pending[consumed..consumed + chunk];
            let produced = run_block(converter, block, None, &mut self.block_out);
            consumed += chunk;
            self.output.emit(produced, out, u64::MAX);
        }
        self.pending.drain(..consumed);
    }

    /// Flushes the tail: exactly ⌊n_in · rate_out / rate_in⌋ samples come out in all.
    pub fn finish(mut self, out: &mut Vec<f32>) {
        let expected = self.input_total * self.output_rate as u64 / self.input_rate as u64;
        let Some(mut converter) = self.converter.take() else {
            return;
        };
        let chunk = converter.input_frames_next();
        let mut tail = std::mem::take(&mut self.pending);
        while self.output.emitted < expected {
            let valid = tail.len();
            tail.resize(chunk, 0.0);
            let produced = run_block(&mut converter, &tail, Some(valid), &mut self.block_out);
            self.output.emit(produced, out, expected);
            tail.clear();
        }
    }
}

/// Resamples one block into `block_out`; returns the samples it produced.
fn run_block<'a>(
    converter: &mut Fft<f32>,
    input: &[f32],
    valid: Option<usize>,
    block_out: &'a mut [f32],
) -> &'a [f32] {
    let adapter = InterleavedSlice::new(input, 1, input.len()).expect("one channel of the block");
    let frames_out = block_out.len();
    let mut output =
        InterleavedSlice::new_mut(block_out, 1, frames_out).expect("one channel, sized by rubato");
    let indexing = valid.map(|v| Indexing::new().partial_len(v));
    let (_, produced) = converter
        .process_into_buffer(&adapter, &mut output, indexing.as_ref())
        .expect("buffers are sized by the resampler itself");
    &block_out[..produced]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resample_all(rate_in: u32, rate_out: u32, input: &[f32]) -> Vec<f32> {
        let mut r = StreamResampler::new(rate_in, rate_out).unwrap();
        let mut out = Vec::new();
        r.push(input, &mut out);
        r.finish(&mut out);
        out
    }

    #[test]
    fn output_length_follows_the_rate_ratio() {
        for (rate_in, n) in [
            (48000, 48000),
            (44100, 12345),
            (8000, 801),
            (16000, 1),
            (22050, 0),
        ] {
            let out = resample_all(rate_in, 24000, &vec![0.1; n]);
            assert_eq!(
                out.len() as u64,
                n as u64 * 24000 / rate_in as u64,
                "{rate_in} Hz, {n} samples"
            );
        }
    }

    /// Amplitude and time offset (seconds) of a resampled sine, by least squares.
    fn fit_sine(out: &[f32], freq: f64, rate: f64) -> (f64, f64) {
        let (mut ss, mut sc, mut cc, mut ys, mut yc) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for (n, &y) in out.iter().enumerate().skip(2000).take(out.len() - 4000) {
            let (s, c) = (std::f64::consts::TAU * freq * n as f64 / rate).sin_cos();
            let y = y as f64;
            (ss, sc, cc, ys, yc) = (ss + s * s, sc + s * c, cc + c * c, ys + y * s, yc + y * c);
        }
        let det = ss * cc - sc * sc;
        let (a, b) = ((ys * cc - yc * sc) / det, (yc * ss - ys * sc) / det);
        (
            (a * a + b * b).sqrt(),
            b.atan2(a) / (std::f64::consts::TAU * freq),
        )
    }

    fn sine(rate: u32, freq: f64) -> Vec<f32> {
        (0..rate)
            .map(|n| (std::f64::consts::TAU * freq * n as f64 / rate as f64).sin() as f32)
            .collect()
    }

    #[test]
    fn a_sine_keeps_its_level() {
        for (rate_in, freq) in [
            (44100, 440.0),
            (48000, 3000.0),
            (48000, 7500.0),
            (16000, 440.0),
            (8000, 1000.0),
            (22050, 7000.0),
        ] {
            let out = resample_all(rate_in, 24000, &sine(rate_in, freq));
            let (amplitude, _) = fit_sine(&out, freq, 24000.0);
            assert!(
                (amplitude - 1.0).abs() < 1e-3,
                "{rate_in} Hz, {freq} Hz: amplitude {amplitude}"
            );
        }
    }

    /// Output sample n stands for time n / 24000 - lag: the filter's delay
    /// (40 output samples, 1.7 ms) when downsampling, none when upsampling.
    /// A 100 Hz sine's phase shows it, within the half input sample that
    /// rubato's whole-sample delay is off by with an odd block (44.1 kHz).
    #[test]
    fn the_output_lags_by_the_filter_delay_only_when_downsampling() {
        for (rate_in, lag) in [
            (44100, 40.0 / 24000.0),
            (48000, 40.0 / 24000.0),
            (16000, 0.0),
            (22050, 0.0),
            (8000, 0.0),
        ] {
            let out = resample_all(rate_in, 24000, &sine(rate_in, 100.0));
            let (_, offset) = fit_sine(&out, 100.0, 24000.0);
            let said = StreamResampler::new(rate_in, 24000).unwrap().lag();
            assert!(
                (said.as_secs_f64() - lag).abs() < 1e-9,
                "{rate_in} Hz: lag() {said:?}"
            );
            assert!(
                (offset + lag).abs() <= 0.5 / rate_in as f64 + 1e-7,
                "{rate_in} Hz: offset {offset} s, expected {} s",
                -lag
            );
        }
    }

    /// Downsampling is causal: after each 10 ms of input every sample up to
    /// its end is out, and after any other push all but less than one block.
    #[test]
    fn downsampled_output_keeps_up_with_the_input() {
        for rate_in in [44100, 48000, 96000] {
            let ten_ms = rate_in as usize / 100;
            let block = block_samples(rate_in, 24000);
            let mut resampler = StreamResampler::new(rate_in, 24000).unwrap();
            let (mut out, mut pushed) = (Vec::new(), 0);
            for size in [ten_ms, 2 * ten_ms, 7, 480, 1, 333, 960, 64]
                .into_iter()
                .cycle()
                .take(200)
            {
                resampler.push(&vec![0.1; size], &mut out);
                pushed += size;
                let behind = pushed - out.len() * rate_in as usize / 24000;
                match pushed % ten_ms {
                    0 => assert_eq!(behind, 0, "{rate_in} Hz after {pushed} samples"),
                    _ => assert!(behind < block, "{rate_in} Hz: {behind} samples behind"),
                }
            }
        }
    }

    #[test]
    fn blocks_are_short_where_live_audio_comes_from() {
        assert_eq!(block_samples(48000, 24000), 160);
        assert_eq!(block_samples(44100, 24000), 147);
        assert_eq!(block_samples(96000, 24000), 160);
        assert_eq!(block_samples(16000, 24000), 160);
        assert_eq!(block_samples(8000, 24000), 80);
    }

    #[test]
    fn same_rate_passes_through() {
        assert_eq!(resample_all(24000, 24000, &[0.5, -0.5]), vec![0.5, -0.5]);
    }
}
