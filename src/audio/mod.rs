//! Audio: WAV decoding, resampling to the feature rate, MFCC and the input's
//! level normalisation, all incremental. [`SpeechAudio`] is the one path from
//! samples at any rate to MFCC frames; offline feature extraction pushes a
//! whole file through it, so a live stream and a file give the same frames.

pub mod level;
pub mod mfcc;
pub mod resample;
pub mod wav;

use std::sync::Arc;

pub use level::LevelConfig;
pub use mfcc::{MfccConfig, MfccPlan, MfccStream};
pub use resample::StreamResampler;
pub use wav::{Pcm, read_wav};

use crate::array::Matrix;

/// Lowest and highest input sample rates accepted, in Hz.
pub const SAMPLE_RATE_RANGE: std::ops::RangeInclusive<u32> = 4000..=384_000;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AudioError {
    #[error("sample rate {0} Hz is not supported (it must lie between 4000 and 384000 Hz)")]
    SampleRate(u32),
    #[error("invalid MFCC configuration: {0}")]
    Config(String),
}

fn check_sample_rate(rate: u32) -> Result<(), AudioError> {
    if SAMPLE_RATE_RANGE.contains(&rate) {
        Ok(())
    } else {
        Err(AudioError::SampleRate(rate))
    }
}

/// Mono samples at any rate in, MFCC frames out.
pub struct SpeechAudio {
    resampler: StreamResampler,
    mfcc: MfccStream,
    resampled: Vec<f32>,
}

impl SpeechAudio {
    pub fn new(input_rate: u32, plan: Arc<MfccPlan>) -> Result<Self, AudioError> {
        Ok(Self {
            resampler: StreamResampler::new(input_rate, plan.config().sample_rate)?,
            mfcc: MfccStream::new(plan),
            resampled: Vec::new(),
        })
    }

    /// Appends the coefficients of every frame that `samples` completes.
    pub fn push(&mut self, samples: &[f32], out: &mut Vec<f32>) {
        self.resampled.clear();
        self.resampler.push(samples, &mut self.resampled);
        self.mfcc.push(&self.resampled, out);
    }

    /// Ends the stream: the resampler's tail yields the last frames.
    pub fn finish(mut self, out: &mut Vec<f32>) {
        self.resampled.clear();
        self.resampler.finish(&mut self.resampled);
        self.mfcc.push(&self.resampled, out);
    }
}

/// The MFCC matrix (frames × n_mfcc) of a whole recording.
pub fn mfcc_matrix(pcm: &Pcm, plan: Arc<MfccPlan>) -> Result<Matrix, AudioError> {
    let width = plan.config().n_mfcc;
    let mut audio = SpeechAudio::new(pcm.sample_rate, plan)?;
    let mut out = Vec::new();
    audio.push(&pcm.samples, &mut out);
    audio.finish(&mut out);
    Ok(Matrix::from_vec(out.len() / width, width, out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::path::Path;
    use std::sync::OnceLock;

    fn speech() -> &'static Pcm {
        static SPEECH: OnceLock<Pcm> = OnceLock::new();
        SPEECH.get_or_init(|| read_wav(Path::new("tests/data/speech/mary.wav")).unwrap())
    }

    fn plan() -> Arc<MfccPlan> {
        Arc::new(MfccPlan::new(MfccConfig::default()).unwrap())
    }

    fn levelled_plan() -> Arc<MfccPlan> {
        let config = MfccConfig {
            level: Some(LevelConfig::default()),
            ..Default::default()
        };
        Arc::new(MfccPlan::new(config).unwrap())
    }

    #[test]
    fn frames_are_one_per_thirtieth_of_a_second() {
        let pcm = speech();
        let m = mfcc_matrix(pcm, plan()).unwrap();
        assert_eq!(
            m.rows() as u64,
            pcm.samples.len() as u64 * 30 / pcm.sample_rate as u64
        );
        assert_eq!(m.cols(), 26);
    }

    #[test]
    fn a_quiet_voice_is_heard_at_the_level_of_a_loud_one() {
        // 37 s of real speech (the recording twenty times over), and a copy 26 dB quieter.
        let once = speech();
        let loud = Pcm {
            sample_rate: once.sample_rate,
            samples: once.samples.repeat(20),
        };
        let quiet = Pcm {
            samples: loud.samples.iter().map(|s| s * 0.05).collect(),
            ..loud.clone()
        };
        let [loud_mfcc, quiet_mfcc] =
            [&loud, &quiet].map(|pcm| mfcc_matrix(pcm, levelled_plan()).unwrap());
        let raw = mfcc_matrix(&loud, plan()).unwrap();
        // Only the first coefficient changes. Once the voice's level is learnt
        // (the speech level remembers 10 s of speech), the quiet copy's frames
        // well above the mel floor are heard within half a dB of the loud one's.
        let c0_per_db = 8.0;
        let mut compared = 0;
        for frame in 0..raw.rows() {
            assert_eq!(loud_mfcc.row(frame)[1..], raw.row(frame)[1..]);
            if frame >= raw.rows() - 300 && raw.row(frame)[0] / c0_per_db > -60.0 {
                let (a, b) = (loud_mfcc.row(frame)[0], quiet_mfcc.row(frame)[0]);
                assert!(
                    (a - b).abs() / c0_per_db < 0.5,
                    "frame {frame}: {a} against {b}"
                );
                compared += 1;
            }
        }
        assert!(compared > 100, "{compared} frames compared");
    }

    #[test]
    fn unsupported_rates_are_refused() {
        assert_eq!(
            SpeechAudio::new(1000, plan()).err(),
            Some(AudioError::SampleRate(1000))
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        /// The real recording, declared at several rates, pushed in random
        /// chunk sizes, gives exactly the frames of the whole-file computation
        /// (level normalisation included).
        #[test]
        fn chunked_equals_whole(
            rate in prop::sample::select(vec![8000u32, 11025, 16000, 22050, 24000, 44100, 48000, 96000]),
            chunks in prop::collection::vec(1usize..5000, 1..40),
        ) {
            let samples = &speech().samples;
            let whole = mfcc_matrix(&Pcm { sample_rate: rate, samples: samples.clone() }, levelled_plan()).unwrap();
            let mut audio = SpeechAudio::new(rate, levelled_plan()).unwrap();
            let mut out = Vec::new();
            let mut at = 0;
            for size in chunks.iter().cycle() {
                if at == samples.len() { break; }
                let end = (at + size).min(samples.len());
                audio.push(&samples[at..end], &mut out);
                at = end;
            }
            audio.finish(&mut out);
            prop_assert_eq!(out.as_slice(), whole.as_slice());
        }
    }
}
