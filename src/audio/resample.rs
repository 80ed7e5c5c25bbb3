//! Streaming sample-rate conversion to the feature rate with rubato's FFT
//! resampler. Input is queued and resampled in fixed-size chunks, so the output
//! depends only on the samples, never on how they were split into pushes: a
//! stream fed in any chunking gives exactly the samples of the whole file. The
//! resampler's delay is trimmed, so output sample n sits at time n / rate_out.

use audioadapter_buffers::direct::InterleavedSlice;
use rubato::{Fft, FixedSync, Indexing, Resampler};

use super::AudioError;

/// Input chunk length: 10 ms keeps the added latency small.
const CHUNK_SECONDS_INVERSE: u32 = 100;

pub struct StreamResampler {
    converter: Option<Fft<f32>>,
    pending: Vec<f32>,
    input_rate: u32,
    output_rate: u32,
    input_total: u64,
    output: OutputTrim,
}

/// Drops the converter's leading delay and counts what was emitted.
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
            let chunk = (input_rate / CHUNK_SECONDS_INVERSE).max(1) as usize;
            let fft = Fft::<f32>::new(
                input_rate as usize,
                output_rate as usize,
                chunk,
                1,
                FixedSync::Input,
            )
            .map_err(|_| AudioError::SampleRate(input_rate))?;
            Some(fft)
        };
        let delay_left = converter.as_ref().map_or(0, |c| c.output_delay());
        Ok(Self {
            converter,
            pending: Vec::new(),
            input_rate,
            output_rate,
            input_total: 0,
            output: OutputTrim {
                delay_left,
                emitted: 0,
            },
        })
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
            let produced = run_chunk(converter, &self.pending[consumed..consumed + chunk], None);
            consumed += chunk;
            self.output.emit(&produced, out, u64::MAX);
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
            let produced = run_chunk(&mut converter, &tail, Some(valid));
            tail.clear();
            self.output.emit(&produced, out, expected);
        }
    }
}

fn run_chunk(converter: &mut Fft<f32>, input: &[f32], valid: Option<usize>) -> Vec<f32> {
    let frames = input.len();
    let adapter = InterleavedSlice::new(input, 1, frames).expect("one channel of `frames` samples");
    let indexing = valid.map(|v| Indexing::new().partial_len(v));
    converter
        .process(&adapter, indexing.as_ref())
        .expect("buffers are sized by the resampler itself")
        .take_data()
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

    #[test]
    fn a_sine_keeps_its_level_and_timing() {
        for (rate_in, freq) in [
            (44100, 440.0),
            (48000, 3000.0),
            (16000, 440.0),
            (8000, 1000.0),
            (22050, 7000.0),
        ] {
            let input: Vec<f32> = (0..rate_in)
                .map(|n| (std::f64::consts::TAU * freq * n as f64 / rate_in as f64).sin() as f32)
                .collect();
            let (amplitude, offset) =
                fit_sine(&resample_all(rate_in, 24000, &input), freq, 24000.0);
            assert!(
                (amplitude - 1.0).abs() < 1e-3,
                "{rate_in} Hz: amplitude {amplitude}"
            );
            // rubato reports its delay in whole output samples; with an odd
            // FFT block (44.1 kHz) the true delay is half an input sample off.
            assert!(
                offset.abs() <= 0.5 / rate_in as f64 + 1e-7,
                "{rate_in} Hz: offset {offset} s"
            );
        }
    }

    #[test]
    fn same_rate_passes_through() {
        assert_eq!(resample_all(24000, 24000, &[0.5, -0.5]), vec![0.5, -0.5]);
    }
}
