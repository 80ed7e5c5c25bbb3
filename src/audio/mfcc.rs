//! MFCC at the model's frame rate, computed incrementally. Frame t is the
//! centred window of `n_fft` samples around sample t·hop (zeros before the
//! start), Hann-windowed, power spectrum, Slaney mel filterbank, log power with
//! a fixed floor, DCT-II (orthonormal). These are librosa's `mfcc` semantics
//! (centre = True, power 2, Slaney mel, top_db = None) except for the dB clip
//! relative to a whole file's maximum, which a stream cannot know.
//!
//! With `level` set, each frame's first coefficient then carries the slow
//! automatic gain of [`super::level`].
//!
//! Frame t needs samples up to (t + 1)·hop, so a recording of n samples has
//! ⌊n / hop⌋ frames, one per hop of audio, and no frame ever waits for the
//! end of the stream.

use std::sync::Arc;

use realfft::{RealFftPlanner, RealToComplex, num_complex::Complex};
use serde::{Deserialize, Serialize};

use super::AudioError;
use super::level::{LevelConfig, LevelNormaliser};

/// The MFCC settings a model was trained with (the bundle carries them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MfccConfig {
    /// The rate every input is resampled to, in Hz.
    pub sample_rate: u32,
    pub n_fft: usize,
    /// Samples between frames: sample_rate / hop_length is the frame rate.
    pub hop_length: usize,
    pub n_mels: usize,
    pub fmin: f64,
    pub fmax: f64,
    pub n_mfcc: usize,
    /// Mel power below this is clamped before taking 10·log10.
    pub power_floor: f64,
    /// The input's level normalisation, if any (`recell dataset
    /// --normalise-level`; absent from bundles made without it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub level: Option<LevelConfig>,
}

impl Default for MfccConfig {
    fn default() -> Self {
        Self {
            sample_rate: 24000,
            n_fft: 1600,
            hop_length: 800,
            n_mels: 64,
            fmin: 0.0,
            fmax: 8000.0,
            n_mfcc: 26,
            power_floor: 1e-10,
            level: None,
        }
    }
}

impl MfccConfig {
    pub fn frames_per_second(&self) -> f64 {
        self.sample_rate as f64 / self.hop_length as f64
    }

    fn validate(&self) -> Result<(), AudioError> {
        let bad = |message: String| Err(AudioError::Config(message));
        super::check_sample_rate(self.sample_rate)?;
        if self.n_fft < 2 || !self.n_fft.is_multiple_of(2) {
            return bad(format!(
                "n_fft must be an even number of at least 2, not {}",
                self.n_fft
            ));
        }
        if self.hop_length == 0 || self.hop_length > self.n_fft / 2 {
            return bad(format!(
                "hop_length must lie in 1..={} (n_fft / 2), not {}",
                self.n_fft / 2,
                self.hop_length
            ));
        }
        let nyquist = self.sample_rate as f64 / 2.0;
        if !(0.0 <= self.fmin && self.fmin < self.fmax && self.fmax <= nyquist) {
            return bad(format!(
                "need 0 <= fmin < fmax <= {nyquist} Hz, not fmin {} and fmax {}",
                self.fmin, self.fmax
            ));
        }
        if self.n_mels == 0 || self.n_mfcc == 0 || self.n_mfcc > self.n_mels {
            return bad(format!(
                "need 1 <= n_mfcc <= n_mels, not n_mfcc {} and n_mels {}",
                self.n_mfcc, self.n_mels
            ));
        }
        if self.power_floor.is_nan() || self.power_floor <= 0.0 {
            return bad(format!(
                "power_floor must be positive, not {}",
                self.power_floor
            ));
        }
        match &self.level {
            Some(level) => level.validate(self.frames_per_second()),
            None => Ok(()),
        }
    }
}

/// One triangular mel filter: weights for the FFT bins from `first_bin` on.
struct MelFilter {
    first_bin: usize,
    weights: Vec<f32>,
}

/// Everything that does not change from frame to frame; shared by sessions.
pub struct MfccPlan {
    config: MfccConfig,
    window: Vec<f32>,
    fft: Arc<dyn RealToComplex<f32>>,
    filters: Vec<MelFilter>,
    /// n_mfcc × n_mels, row-major.
    dct: Vec<f32>,
}

impl MfccPlan {
    pub fn new(config: MfccConfig) -> Result<Self, AudioError> {
        config.validate()?;
        let fft = RealFftPlanner::<f32>::new().plan_fft_forward(config.n_fft);
        Ok(Self {
            window: periodic_hann(config.n_fft),
            filters: slaney_mel_filters(&config),
            dct: orthonormal_dct_ii(config.n_mfcc, config.n_mels),
            fft,
            config,
        })
    }

    pub fn config(&self) -> &MfccConfig {
        &self.config
    }

    /// The coefficients of one window of `n_fft` samples; returns the
    /// window's level, the mean mel power in dB.
    fn frame(&self, samples: &[f32], scratch: &mut Scratch, out: &mut [f32]) -> f64 {
        for ((w, s), x) in scratch.windowed.iter_mut().zip(samples).zip(&self.window) {
            *w = s * x;
        }
        self.fft
            .process_with_scratch(
                &mut scratch.windowed,
                &mut scratch.spectrum,
                &mut scratch.fft,
            )
            .expect("buffers come from the plan");
        let floor = self.config.power_floor as f32;
        let mut total_power = 0.0f64;
        for (log_mel, filter) in scratch.log_mel.iter_mut().zip(&self.filters) {
            let bins = &scratch.spectrum[filter.first_bin..filter.first_bin + filter.weights.len()];
            let power: f32 = bins
                .iter()
                .zip(&filter.weights)
                .map(|(c, w)| c.norm_sqr() * w)
                .sum();
            let power = power.max(floor);
            total_power += power as f64;
            *log_mel = 10.0 * power.log10();
        }
        for (k, coefficient) in out.iter_mut().enumerate() {
            let row = &self.dct[k * self.config.n_mels..(k + 1) * self.config.n_mels];
            *coefficient = row.iter().zip(&scratch.log_mel).map(|(d, m)| d * m).sum();
        }
        10.0 * (total_power / self.config.n_mels as f64).log10()
    }
}

struct Scratch {
    windowed: Vec<f32>,
    spectrum: Vec<Complex<f32>>,
    fft: Vec<Complex<f32>>,
    log_mel: Vec<f32>,
}

/// MFCC frames from samples at the plan's rate, pushed in chunks of any size.
pub struct MfccStream {
    plan: Arc<MfccPlan>,
    /// Samples from the start of the next frame's window on.
    window_samples: Vec<f32>,
    scratch: Scratch,
    level: Option<LevelNormaliser>,
}

impl MfccStream {
    pub fn new(plan: Arc<MfccPlan>) -> Self {
        let n_fft = plan.config.n_fft;
        let scratch = Scratch {
            windowed: plan.fft.make_input_vec(),
            spectrum: plan.fft.make_output_vec(),
            fft: plan.fft.make_scratch_vec(),
            log_mel: vec![0.0; plan.config.n_mels],
        };
        let config = &plan.config;
        let level = config
            .level
            .clone()
            .map(|level| LevelNormaliser::new(level, config.frames_per_second(), config.n_mels));
        Self {
            // The first window is centred on sample 0: half of it lies before the start.
            window_samples: vec![0.0; n_fft / 2],
            plan,
            scratch,
            level,
        }
    }

    /// Appends `n_mfcc` values to `out` for every frame that `samples` completes.
    pub fn push(&mut self, samples: &[f32], out: &mut Vec<f32>) {
        let MfccConfig {
            n_fft,
            hop_length,
            n_mfcc,
            ..
        } = self.plan.config;
        self.window_samples.extend_from_slice(samples);
        let mut start = 0;
        while self.window_samples.len() - start >= n_fft {
            let at = out.len();
            out.resize(at + n_mfcc, 0.0);
            let frame_db = self.plan.frame(
                &self.window_samples[start..start + n_fft],
                &mut self.scratch,
                &mut out[at..],
            );
            if let Some(level) = &mut self.level {
                level.apply(frame_db, &mut out[at..]);
            }
            start += hop_length;
        }
        self.window_samples.drain(..start);
    }
}

fn periodic_hann(n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| (0.5 - 0.5 * (std::f64::consts::TAU * i as f64 / n as f64).cos()) as f32)
        .collect()
}

/// Slaney's mel scale: linear (200/3 Hz a mel) below 1 kHz, logarithmic above,
/// 27 mels for each factor of 6.4 in frequency.
const MEL_LINEAR_HZ: f64 = 200.0 / 3.0;
const MEL_KNEE_HZ: f64 = 1000.0;

fn mel_log_step() -> f64 {
    6.4f64.ln() / 27.0
}

fn hz_to_mel(hz: f64) -> f64 {
    if hz < MEL_KNEE_HZ {
        hz / MEL_LINEAR_HZ
    } else {
        MEL_KNEE_HZ / MEL_LINEAR_HZ + (hz / MEL_KNEE_HZ).ln() / mel_log_step()
    }
}

fn mel_to_hz(mel: f64) -> f64 {
    let knee = MEL_KNEE_HZ / MEL_LINEAR_HZ;
    if mel < knee {
        mel * MEL_LINEAR_HZ
    } else {
        MEL_KNEE_HZ * (mel_log_step() * (mel - knee)).exp()
    }
}

/// Triangular filters on the Slaney mel scale with Slaney area normalisation,
/// as librosa.filters.mel(htk=False, norm="slaney") builds them.
fn slaney_mel_filters(config: &MfccConfig) -> Vec<MelFilter> {
    let bins = config.n_fft / 2 + 1;
    let bin_hz = |k: usize| k as f64 * config.sample_rate as f64 / config.n_fft as f64;
    let (low, high) = (hz_to_mel(config.fmin), hz_to_mel(config.fmax));
    let edges: Vec<f64> = (0..config.n_mels + 2)
        .map(|i| mel_to_hz(low + (high - low) * i as f64 / (config.n_mels + 1) as f64))
        .collect();
    (0..config.n_mels)
        .map(|m| {
            let (left, centre, right) = (edges[m], edges[m + 1], edges[m + 2]);
            let area_norm = 2.0 / (right - left);
            let weight = |k: usize| {
                let hz = bin_hz(k);
                let rising = (hz - left) / (centre - left);
                let falling = (right - hz) / (right - centre);
                (rising.min(falling).max(0.0) * area_norm) as f32
            };
            let nonzero: Vec<usize> = (0..bins).filter(|&k| weight(k) > 0.0).collect();
            let first_bin = nonzero.first().copied().unwrap_or(0);
            let last_bin = nonzero.last().copied().unwrap_or(0);
            MelFilter {
                first_bin,
                weights: (first_bin..=last_bin).map(weight).collect(),
            }
        })
        .collect()
}

/// The first `n_out` rows of the orthonormal DCT-II of size `n_in`.
fn orthonormal_dct_ii(n_out: usize, n_in: usize) -> Vec<f32> {
    let n = n_in as f64;
    (0..n_out)
        .flat_map(|k| {
            let scale = if k == 0 {
                (1.0 / n).sqrt()
            } else {
                (2.0 / n).sqrt()
            };
            (0..n_in).map(move |i| {
                (scale * (std::f64::consts::PI * k as f64 * (2 * i + 1) as f64 / (2.0 * n)).cos())
                    as f32
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slaney_mel_scale_round_trips() {
        for hz in [0.0, 300.0, 999.0, 1000.0, 4000.0, 8000.0] {
            assert!((mel_to_hz(hz_to_mel(hz)) - hz).abs() < 1e-9);
        }
        assert!((hz_to_mel(1000.0) - 15.0).abs() < 1e-12);
    }

    #[test]
    fn dct_rows_are_orthonormal() {
        let d = orthonormal_dct_ii(8, 8);
        for a in 0..8 {
            for b in 0..8 {
                let dot: f32 = (0..8).map(|i| d[a * 8 + i] * d[b * 8 + i]).sum();
                assert!((dot - if a == b { 1.0 } else { 0.0 }).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn frame_count_is_one_per_hop() {
        let plan = Arc::new(MfccPlan::new(MfccConfig::default()).unwrap());
        for n in [0, 799, 800, 1599, 24000, 24799] {
            let mut stream = MfccStream::new(plan.clone());
            let mut out = Vec::new();
            stream.push(&vec![0.01; n], &mut out);
            assert_eq!(out.len(), n / 800 * 26, "{n} samples");
        }
    }

    #[test]
    fn silence_gives_the_floor() {
        let plan = Arc::new(MfccPlan::new(MfccConfig::default()).unwrap());
        let mut out = Vec::new();
        MfccStream::new(plan).push(&[0.0; 1600], &mut out);
        // All mel bands at -100 dB: only the DC coefficient is non-zero.
        assert!(
            (out[0] - (-100.0 * 64f32.sqrt())).abs() < 1e-2,
            "{}",
            out[0]
        );
        assert!(out[1..26].iter().all(|c| c.abs() < 1e-3));
    }

    #[test]
    fn bad_configurations_name_the_field() {
        let cases = [
            MfccConfig {
                n_fft: 1601,
                ..Default::default()
            },
            MfccConfig {
                hop_length: 0,
                ..Default::default()
            },
            MfccConfig {
                fmax: 20000.0,
                ..Default::default()
            },
            MfccConfig {
                n_mfcc: 65,
                ..Default::default()
            },
            MfccConfig {
                power_floor: 0.0,
                ..Default::default()
            },
        ];
        for (config, field) in
            cases
                .into_iter()
                .zip(["n_fft", "hop_length", "fmax", "n_mfcc", "power_floor"])
        {
            let err = MfccPlan::new(config).err().unwrap().to_string();
            assert!(err.contains(field), "{err}");
        }
    }
}
