//! One speaker's stream: audio and words in, poses out, frame by frame.
//!
//! The session owns everything that is per stream and nothing that runs a
//! graph: it turns audio into feature frames, says which frames need encoding
//! and which step is due, and takes back the encodings and latents that a
//! driver (the offline loop or the engine's batches, see `batch`) computed.
//! With frames numbered from 0 at the first sample, and the default model's
//! window (P = 30 past and F = 30 future frames) and smoothing (4 frames
//! ahead):
//!
//! - feature frame f exists once the MFCC of f has its whole window; its text
//!   columns are read from the words known when f is encoded, which is when
//!   the first step that needs it is due;
//! - step t (latent t, t = 0 .. N-3) needs the encodings of frames t-P ..
//!   t+F (zero frames outside the recording) and latent t-1, so it is due
//!   once frame t+F exists (t+2 at least, see below), or the stream has
//!   ended; one step at a time;
//! - latent t decodes to poses t, t+1, t+2; pose t is final after latent t,
//!   then smoothed once pose t+4 is final; then de-normalised and sent. A
//!   window of F < 2 still waits for frame t+2: only then is latent t known
//!   to be one that offline generation has (`Bundle::step_reach`).
//!
//! So the pose of frame t leaves once the audio up to the end of frame
//! t + 34 is in: [`Session::latency_frames`]. At the end of the stream the
//! future is padded with zero frames, as in training, and every frame of the
//! recording gets its pose.

use std::collections::VecDeque;
use std::sync::Arc;

use crate::audio::{MfccPlan, SpeechAudio};
use crate::model::Model;
use crate::model::decode::{OverlapAverage, SmoothingStream};
use crate::text::{PAD, SymbolTrack, WordSpan};

use super::pose::Pose;
use super::terms::{SessionError, SessionOptions, Summary, Warning, WarningCode};

pub struct Session {
    model: Arc<Model>,
    options: SessionOptions,
    audio: Option<SpeechAudio>,
    track: SymbolTrack,
    /// MFCC rows of the frames computed but not yet encoded.
    unencoded_mfcc: VecDeque<f32>,
    /// Feature frames computed so far, and all of them once the stream ends.
    frames: usize,
    ended: bool,
    /// Encodings of the last `window` frames, frame f in slot f % window.
    encodings: Vec<f32>,
    encoded: usize,
    next_step: usize,
    step_in_flight: bool,
    previous_latent: Vec<f32>,
    overlap: OverlapAverage,
    smoothing: SmoothingStream,
    poses: VecDeque<Pose>,
    emitted: u64,
    warnings: VecDeque<Warning>,
    warnings_total: usize,
    samples_in: u64,
    non_finite_samples: u64,
}

impl Session {
    pub fn new(
        model: Arc<Model>,
        options: SessionOptions,
    ) -> Result<Session, crate::audio::AudioError> {
        let bundle = &model.bundle;
        let plan = Arc::new(MfccPlan::new(bundle.audio.clone())?);
        let audio = SpeechAudio::new(options.sample_rate, plan)?;
        let window = bundle.past + 1 + bundle.future;
        Ok(Session {
            track: SymbolTrack::new(bundle.fps),
            unencoded_mfcc: VecDeque::new(),
            frames: 0,
            ended: false,
            encodings: vec![0.0; window * bundle.encoding.size],
            encoded: 0,
            next_step: 0,
            step_in_flight: false,
            previous_latent: vec![0.0; bundle.latent_size],
            overlap: OverlapAverage::new(bundle.codec.kept()),
            smoothing: SmoothingStream::new(&bundle.smoothing),
            poses: VecDeque::new(),
            emitted: 0,
            warnings: VecDeque::new(),
            warnings_total: 0,
            samples_in: 0,
            non_finite_samples: 0,
            audio: Some(audio),
            options,
            model,
        })
    }

    pub fn options(&self) -> &SessionOptions {
        &self.options
    }

    /// Frames between a frame's own audio and its pose: the pose of frame t
    /// can be computed once the audio up to the end of frame t +
    /// latency_frames is in.
    pub fn latency_frames(&self) -> usize {
        self.model.bundle.latency_frames()
    }

    /// Mono samples at the declared rate. NaN and infinite samples are read
    /// as silence (with one warning), so that they cannot poison the model's
    /// state for the rest of the stream.
    pub fn push_audio(&mut self, samples: &[f32]) -> Result<(), SessionError> {
        let Some(audio) = self.audio.as_mut() else {
            return Err(SessionError::AfterEnd);
        };
        self.samples_in += samples.len() as u64;
        let mut mfcc = Vec::new();
        if samples.iter().all(|s| s.is_finite()) {
            audio.push(samples, &mut mfcc);
        } else {
            let bad = samples.iter().filter(|s| !s.is_finite()).count() as u64;
            let cleaned: Vec<f32> = samples
                .iter()
                .map(|&s| if s.is_finite() { s } else { 0.0 })
                .collect();
            audio.push(&cleaned, &mut mfcc);
            if self.non_finite_samples == 0 {
                self.warn(
                    WarningCode::NonFiniteAudio,
                    format!("{bad} NaN or infinite samples were read as silence"),
                );
            }
            self.non_finite_samples += bad;
        }
        self.add_mfcc(&mfcc);
        Ok(())
    }

    fn add_mfcc(&mut self, mfcc: &[f32]) {
        self.frames += mfcc.len() / self.model.bundle.audio.n_mfcc;
        self.unencoded_mfcc.extend(mfcc);
    }

    /// Adds transcript words, in any order. A word's characters light up
    /// the frames it spans that are not yet computed; a word that comes after
    /// some of its frames were computed is used for the rest, with a warning.
    /// A bad word is refused with its index in `words`; the words before it
    /// are kept.
    pub fn add_words(&mut self, words: &[WordSpan]) -> Result<(), SessionError> {
        if self.audio.is_none() {
            return Err(SessionError::AfterEnd);
        }
        if !self.options.transcript && !words.is_empty() {
            return Err(SessionError::WordsWithoutTranscript);
        }
        let limits = self.options.limits;
        let mut late = Vec::new();
        for (index, word) in words.iter().enumerate() {
            let bad = |problem: String| SessionError::BadWord {
                index,
                word: word.word.clone(),
                problem,
            };
            let characters = word.word.chars().count();
            if characters > limits.max_word_characters {
                return Err(bad(format!(
                    "{characters} characters, more than the limit of {}",
                    limits.max_word_characters
                )));
            }
            if self.track.len() >= limits.max_pending_words {
                return Err(SessionError::TooManyWords {
                    limit: limits.max_pending_words,
                });
            }
            let vocabulary = &self.model.bundle.vocabulary;
            self.track.add(word, vocabulary).map_err(bad)?;
            if self.track.first_frame(word) < self.encoded && word.end > word.start {
                late.push(word.word.clone());
            }
        }
        self.warn_unknown_characters(words);
        if !late.is_empty() {
            self.warn(
                WarningCode::LateWords,
                format!(
                    "{} word(s) arrived after frames they cover were computed (first: {:?}); \
                     send words no later than their audio",
                    late.len(),
                    late[0]
                ),
            );
        }
        Ok(())
    }

    fn warn_unknown_characters(&mut self, words: &[WordSpan]) {
        let vocabulary = &self.model.bundle.vocabulary;
        let unknown = vocabulary.unknown_characters(words.iter().map(|w| w.word.as_str()));
        if !unknown.is_empty() {
            let list: String = unknown.iter().collect();
            self.warn(
                WarningCode::UnknownCharacters,
                format!(
                    "characters {list:?} are not in the model's vocabulary and were read as unknown"
                ),
            );
        }
    }

    /// No more input: the remaining frames are computed with zero-padded
    /// future.
    pub fn finish(&mut self) -> Result<(), SessionError> {
        let audio = self.audio.take().ok_or(SessionError::AfterEnd)?;
        let mut mfcc = Vec::new();
        audio.finish(&mut mfcc);
        self.add_mfcc(&mfcc);
        self.ended = true;
        let beyond = self.track.starting_from(self.frames);
        if beyond > 0 {
            self.warn(
                WarningCode::WordsBeyondAudio,
                format!(
                    "{beyond} word(s) start after the audio ends ({:.3} s) and were not used",
                    self.frames as f64 / self.model.bundle.fps
                ),
            );
        }
        if self.frames < self.model.bundle.poses_per_latent {
            self.warn(
                WarningCode::TooShort,
                format!(
                    "the audio gives {} frame(s); at least {} are needed for a pose",
                    self.frames, self.model.bundle.poses_per_latent
                ),
            );
        }
        self.flush_if_done();
        Ok(())
    }

    fn warn(&mut self, code: WarningCode, message: String) {
        self.warnings_total += 1;
        self.warnings.push_back(Warning { code, message });
    }

    /// Latents the whole recording has, once its length is known.
    fn total_steps(&self) -> Option<usize> {
        let span = self.model.bundle.poses_per_latent - 1;
        self.ended.then(|| self.frames.saturating_sub(span))
    }

    /// The frames the next step needs that exist, if the step is due.
    fn due_step_frames(&self) -> Option<std::ops::Range<usize>> {
        if self.step_in_flight {
            return None;
        }
        let bundle = &self.model.bundle;
        let t = self.next_step;
        let window_end = (t + bundle.future + 1).min(self.frames);
        (self.due_steps() > 0).then(|| t.saturating_sub(bundle.past)..window_end)
    }

    /// Appends the feature rows of the frames the due step needs that are
    /// not yet encoded; returns how many. Their text columns are fixed now.
    pub fn frames_to_encode(&mut self, out: &mut Vec<f32>) -> usize {
        let Some(needed) = self.due_step_frames() else {
            return 0;
        };
        let frames = self.encoded..needed.end.max(self.encoded);
        let bundle = &self.model.bundle;
        let n_mfcc = bundle.audio.n_mfcc;
        let symbols = self.track.symbols(frames.clone());
        for (row, symbol) in symbols.into_iter().enumerate() {
            let start = out.len();
            out.extend(self.unencoded_mfcc.iter().skip(row * n_mfcc).take(n_mfcc));
            out.resize(start + bundle.input.width, 0.0);
            if symbol != PAD {
                out[start + bundle.input.text.start + symbol as usize - 1] = 1.0;
            }
            if self.options.transcript {
                out[start + bundle.input.transcript_flag] = 1.0;
            }
        }
        frames.len()
    }

    /// Takes the encodings of the rows `frames_to_encode` gave, in order.
    pub fn accept_encodings(&mut self, encodings: &[f32]) {
        let size = self.model.bundle.encoding.size;
        let n_mfcc = self.model.bundle.audio.n_mfcc;
        let slots = self.encodings.len() / size;
        for encoding in encodings.chunks_exact(size) {
            let slot = self.encoded % slots;
            self.encodings[slot * size..(slot + 1) * size].copy_from_slice(encoding);
            self.encoded += 1;
            self.unencoded_mfcc.drain(..n_mfcc);
        }
        self.track.forget_before(self.encoded);
    }

    /// Appends the inputs of the due step (past window, future window
    /// reversed, previous latent) if every frame it needs is encoded; the
    /// step is then in flight until `complete_step`.
    pub fn step_inputs(
        &mut self,
        past: &mut Vec<f32>,
        future_reversed: &mut Vec<f32>,
        previous: &mut Vec<f32>,
    ) -> bool {
        let Some(needed) = self.due_step_frames() else {
            return false;
        };
        if self.encoded < needed.end {
            return false;
        }
        let bundle = &self.model.bundle;
        let t = self.next_step as isize;
        let (before, after) = (bundle.past as isize, bundle.future as isize);
        let layout = bundle.encoding;
        for f in t - before..=t {
            past.extend_from_slice(&self.encoding(f)[..layout.past]);
        }
        for f in (t..=t + after).rev() {
            future_reversed.extend_from_slice(&self.encoding(f)[layout.size - layout.future..]);
        }
        previous.extend_from_slice(&self.previous_latent);
        self.step_in_flight = true;
        true
    }

    /// The encoding of frame f; zero frames outside the recording.
    fn encoding(&self, f: isize) -> &[f32] {
        let size = self.model.bundle.encoding.size;
        let outside = f < 0 || (self.ended && f as usize >= self.frames);
        if outside {
            return self.model.padding_encoding();
        }
        let slot = f as usize % (self.encodings.len() / size);
        &self.encodings[slot * size..(slot + 1) * size]
    }

    /// Takes the latent of the step in flight and its decoded poses.
    pub fn complete_step(&mut self, latent: &[f32], decoded: &[f32]) {
        assert!(self.step_in_flight, "a step was begun");
        self.step_in_flight = false;
        self.previous_latent.copy_from_slice(latent);
        self.next_step += 1;
        let unit = self.overlap.push(decoded);
        self.smooth(unit);
        self.flush_if_done();
    }

    fn smooth(&mut self, unit: Vec<f32>) {
        if let Some(smoothed) = self.smoothing.push(unit) {
            self.emit(smoothed);
        }
    }

    /// Once the last latent is in, the frames still held are final.
    fn flush_if_done(&mut self) {
        if self.total_steps() != Some(self.next_step) || self.step_in_flight {
            return;
        }
        for unit in self.overlap.finish() {
            self.smooth(unit);
        }
        for smoothed in self.smoothing.finish() {
            self.emit(smoothed);
        }
    }

    fn emit(&mut self, unit: Vec<f32>) {
        let bundle = &self.model.bundle;
        let unit: Vec<f64> = unit.into_iter().map(f64::from).collect();
        let mut features = vec![0.0; bundle.codec.channels()];
        bundle.codec.decode(&unit, &mut features);
        if let Some(target) = &self.options.target {
            features = target
                .apply(&features)
                .into_iter()
                .map(|v| v as f32)
                .collect();
        }
        let pose = Pose::from_features(self.emitted, bundle.fps, features, self.options.rotation);
        self.emitted += 1;
        self.poses.push_back(pose);
    }

    /// The poses computed since the last call, in frame order.
    pub fn take_poses(&mut self) -> impl Iterator<Item = Pose> + '_ {
        self.poses.drain(..)
    }

    /// The warnings raised since the last call.
    pub fn take_warnings(&mut self) -> impl Iterator<Item = Warning> + '_ {
        self.warnings.drain(..)
    }

    /// Whether the due step is one that only the end of input made due: its
    /// window reaches past the audio, where zeros stand in for the future.
    pub fn due_step_needs_end(&self) -> bool {
        self.due_step_frames().is_some()
            && self.next_step + self.model.bundle.step_reach() >= self.frames
    }

    /// Whether the stream has ended and every pose has been computed.
    pub fn is_complete(&self) -> bool {
        self.total_steps() == Some(self.next_step)
    }

    /// Whether a step could be run now (its frames may still need encoding).
    pub fn has_due_step(&self) -> bool {
        self.due_step_frames().is_some()
    }

    /// How many steps the input so far makes due, from the next one on: those
    /// whose window's frames all exist, or after the end every step left.
    pub fn due_steps(&self) -> usize {
        let runnable = match self.total_steps() {
            Some(total) => total,
            None => self.frames.saturating_sub(self.model.bundle.step_reach()),
        };
        runnable.saturating_sub(self.next_step)
    }

    pub fn summary(&self) -> Summary {
        Summary {
            frames: self.emitted,
            audio_seconds: self.samples_in as f64 / self.options.sample_rate as f64,
            warnings: self.warnings_total,
        }
    }
}

#[cfg(test)]
mod tests;
