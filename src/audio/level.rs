//! Input level normalisation: a slow, causal automatic gain on the speech
//! level the model hears, so that a quiet microphone and a loud one give it
//! the same loudness. The synthetic corpus speaks at −22 to −16 dBFS RMS and
//! its motion grows with the level; the real recordings of the validation
//! set (recell_train.voices) lie between −50 and −22 dBFS.
//!
//! Per frame: the short-term level is the mean power of the last
//! `window_seconds` of frames. A frame is speech when its own level is above
//! `floor_db` and within `gate_db` of the loudest recent short-term level
//! (which is forgotten at `release_db_per_second`), so that pauses, noise and
//! a quieter partner heard between the speaker's turns are not speech. The
//! speech level is the mean level of the speech frames, weighted down with
//! age over `time_constant_seconds` of speech; the gain, within
//! ±`max_gain_db`, brings it to `target_db`, and is 0 dB until the first
//! speech. Loudness that changes from phrase to phrase, which the
//! corpus's gestures follow, passes; only the level of the voice as a whole
//! is normalised.
//!
//! A frame's level is its mean mel power in dB: loudness, whatever the
//! spectrum's shape (the mean of the log-mel bands, which c0 carries, lies far
//! lower for a far-field or band-limited voice than for a close one at the
//! same loudness, and normalising it would over-boost such voices). A gain on
//! the waveform adds the same number of dB to every mel band, which with the
//! orthonormal DCT-II moves only the first coefficient, by √n_mels per dB; the
//! gain is applied there, after the mel floor.

use serde::{Deserialize, Serialize};

use super::AudioError;

/// How a bundle's input level is normalised (`audio.level` in bundle.json).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LevelConfig {
    /// The speech level is brought to this mean mel power, in dB.
    pub target_db: f64,
    /// Span of the short-term level, in seconds.
    pub window_seconds: f64,
    /// How long the speech level remembers, in seconds of speech.
    pub time_constant_seconds: f64,
    /// Frames this far below the loudest recent short-term level are not speech.
    pub gate_db: f64,
    /// How fast the loudest recent short-term level is forgotten, in dB per second.
    pub release_db_per_second: f64,
    /// Frames below this level are never speech.
    pub floor_db: f64,
    /// The largest boost or cut, in dB.
    pub max_gain_db: f64,
}

impl Default for LevelConfig {
    fn default() -> Self {
        Self {
            target_db: -2.0,
            window_seconds: 1.0,
            time_constant_seconds: 10.0,
            gate_db: 10.0,
            release_db_per_second: 0.5,
            floor_db: -75.0,
            max_gain_db: 45.0,
        }
    }
}

impl LevelConfig {
    pub(super) fn validate(&self, frames_per_second: f64) -> Result<(), AudioError> {
        let bad = |field: &str, rule: String, value: f64| {
            Err(AudioError::Config(format!(
                "level.{field} must be {rule}, not {value}"
            )))
        };
        let one_frame = 1.0 / frames_per_second;
        for (field, value) in [
            ("window_seconds", self.window_seconds),
            ("time_constant_seconds", self.time_constant_seconds),
        ] {
            if !(one_frame <= value && value <= 600.0) {
                return bad(
                    field,
                    format!("between one frame ({one_frame:.4} s) and 600 s"),
                    value,
                );
            }
        }
        for (field, value) in [("target_db", self.target_db), ("floor_db", self.floor_db)] {
            if !value.is_finite() {
                return bad(field, "a finite number".into(), value);
            }
        }
        for (field, value) in [
            ("gate_db", self.gate_db),
            ("release_db_per_second", self.release_db_per_second),
            ("max_gain_db", self.max_gain_db),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return bad(field, "a finite number of at least 0".into(), value);
            }
        }
        Ok(())
    }
}

/// One stream's gain state, fed the MFCC frames in order.
pub struct LevelNormaliser {
    config: LevelConfig,
    /// c0 units per dB of gain: √n_mels.
    c0_per_db: f64,
    /// Linear powers of the last frames, oldest overwritten first; zeros
    /// stand for frames before the start and are not counted.
    recent_powers: Vec<f64>,
    frames_seen: usize,
    loudest_recent_db: f64,
    release_per_frame_db: f64,
    /// Age weighting of the speech level: sum of weighted levels and of weights.
    speech_level_sum: f64,
    speech_weight: f64,
    decay_per_speech_frame: f64,
}

impl LevelNormaliser {
    /// `config` must have passed `validate` for `frames_per_second`.
    pub(super) fn new(config: LevelConfig, frames_per_second: f64, n_mels: usize) -> Self {
        let window = (config.window_seconds * frames_per_second).round() as usize;
        Self {
            c0_per_db: (n_mels as f64).sqrt(),
            recent_powers: vec![0.0; window.max(1)],
            frames_seen: 0,
            loudest_recent_db: f64::NEG_INFINITY,
            release_per_frame_db: config.release_db_per_second / frames_per_second,
            speech_level_sum: 0.0,
            speech_weight: 0.0,
            decay_per_speech_frame: (-1.0 / (config.time_constant_seconds * frames_per_second))
                .exp(),
            config,
        }
    }

    /// Applies the gain of a frame of level `frame_db` (its mean mel power in
    /// dB) to its coefficients (`coefficients[0]` is c0).
    pub fn apply(&mut self, frame_db: f64, coefficients: &mut [f32]) {
        let gain_db = self.gain_db(frame_db);
        coefficients[0] += (gain_db * self.c0_per_db) as f32;
    }

    /// The gain for a frame of level `frame_db`, updating the state.
    fn gain_db(&mut self, frame_db: f64) -> f64 {
        let short_term_db = self.short_term_db(frame_db);
        self.loudest_recent_db =
            short_term_db.max(self.loudest_recent_db - self.release_per_frame_db);
        let is_speech = frame_db >= self.config.floor_db
            && frame_db >= self.loudest_recent_db - self.config.gate_db;
        if is_speech {
            self.speech_level_sum = self.decay_per_speech_frame * self.speech_level_sum + frame_db;
            self.speech_weight = self.decay_per_speech_frame * self.speech_weight + 1.0;
        }
        if self.speech_weight == 0.0 {
            return 0.0;
        }
        let speech_db = self.speech_level_sum / self.speech_weight;
        (self.config.target_db - speech_db).clamp(-self.config.max_gain_db, self.config.max_gain_db)
    }

    /// Mean power of the last window of frames, this one included, in dB.
    fn short_term_db(&mut self, frame_db: f64) -> f64 {
        let window = self.recent_powers.len();
        self.recent_powers[self.frames_seen % window] = 10f64.powf(frame_db / 10.0);
        self.frames_seen += 1;
        let counted = self.frames_seen.min(window);
        10.0 * (self.recent_powers.iter().sum::<f64>() / counted as f64).log10()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FPS: f64 = 30.0;

    fn normaliser() -> LevelNormaliser {
        LevelNormaliser::new(LevelConfig::default(), FPS, 64)
    }

    /// Gains for `frames` frames at `level` dB.
    fn gains(normaliser: &mut LevelNormaliser, level: f64, frames: usize) -> Vec<f64> {
        (0..frames).map(|_| normaliser.gain_db(level)).collect()
    }

    #[test]
    fn steady_speech_is_brought_to_the_target_whatever_its_level() {
        for level in [-40.0, -25.0, -2.0, 5.0] {
            let mut n = normaliser();
            let last = *gains(&mut n, level, 90).last().unwrap();
            assert!(
                (level + last - -2.0).abs() < 1e-9,
                "{level} dB got {last} dB"
            );
        }
    }

    #[test]
    fn nothing_is_boosted_before_the_first_speech() {
        let mut n = normaliser();
        assert!(gains(&mut n, -90.0, 90).iter().all(|&g| g == 0.0));
        // Then speech far too quiet and far too loud: the gain stops at its limit.
        assert_eq!(*gains(&mut n, -70.0, 600).last().unwrap(), 45.0);
        assert_eq!(*gains(&mut n, 50.0, 3000).last().unwrap(), -45.0);
    }

    #[test]
    fn a_quiet_partner_and_pauses_between_turns_are_not_speech() {
        let mut n = normaliser();
        let speaker = *gains(&mut n, -30.0, 90).last().unwrap();
        // Five seconds of a partner 18 dB below the speaker, then silence.
        let partner = gains(&mut n, -48.0, 150);
        let pause = gains(&mut n, -100.0, 150);
        assert!(
            partner.iter().chain(&pause).all(|&g| g == speaker),
            "{partner:?}"
        );
    }

    #[test]
    fn a_louder_phrase_passes_and_a_louder_voice_is_followed() {
        let mut n = normaliser();
        gains(&mut n, -40.0, 600);
        // One louder second moves the gain by well under its 6 dB ...
        let phrase = gains(&mut n, -34.0, 30);
        assert!(38.0 - phrase[29] < 1.0, "{}", phrase[29]);
        // ... a voice that stays 6 dB louder is followed within the time constant.
        let voice = gains(&mut n, -34.0, 900);
        assert!((voice[899] - 32.0).abs() < 0.5, "{}", voice[899]);
    }

    #[test]
    fn bad_settings_name_the_field() {
        let cases = [
            (
                LevelConfig {
                    window_seconds: 0.01,
                    ..Default::default()
                },
                "level.window_seconds",
            ),
            (
                LevelConfig {
                    time_constant_seconds: 1e4,
                    ..Default::default()
                },
                "level.time_constant_seconds",
            ),
            (
                LevelConfig {
                    gate_db: -1.0,
                    ..Default::default()
                },
                "level.gate_db",
            ),
            (
                LevelConfig {
                    max_gain_db: f64::INFINITY,
                    ..Default::default()
                },
                "level.max_gain_db",
            ),
            (
                LevelConfig {
                    target_db: f64::NAN,
                    ..Default::default()
                },
                "level.target_db",
            ),
        ];
        for (config, field) in cases {
            let err = config.validate(FPS).unwrap_err().to_string();
            assert!(err.contains(field), "{err}");
        }
    }
}
