//! The terms of a session: what a client declares when it opens one (its
//! options and the limits on what it may send) and what the session reports
//! besides poses (warnings that do not stop it, input it refuses, the totals
//! of a finished stream). The protocol layer maps each onto the wire.

use std::sync::Arc;

use crate::motion::retarget::Retargeter;

use super::pose::RotationFormat;

/// What a client declares when it opens a stream.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionOptions {
    /// Rate of the audio pushed, in Hz.
    pub sample_rate: u32,
    /// Whether words will come. With a transcript, speech without words can
    /// be someone else talking; without one, all speech is the speaker's.
    pub transcript: bool,
    pub rotation: RotationFormat,
    /// The client's own rig, if its poses are to be retargeted onto one.
    pub target: Option<Arc<Retargeter>>,
    pub limits: SessionLimits,
}

impl SessionOptions {
    pub fn new(sample_rate: u32, transcript: bool) -> Self {
        Self {
            sample_rate,
            transcript,
            rotation: RotationFormat::default(),
            target: None,
            limits: SessionLimits::default(),
        }
    }
}

/// Per-session bounds on what a client may send.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SessionLimits {
    /// Longest word accepted, in characters.
    pub max_word_characters: usize,
    /// Most words held that still lie ahead of the frames computed.
    pub max_pending_words: usize,
}

impl Default for SessionLimits {
    fn default() -> Self {
        Self {
            max_word_characters: 100,
            max_pending_words: 10_000,
        }
    }
}

/// Something the client should know that does not stop the stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Warning {
    pub code: WarningCode,
    pub message: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WarningCode {
    /// A word arrived after some of its frames were computed without it.
    LateWords,
    /// Characters outside the model's vocabulary were read as unknown.
    UnknownCharacters,
    /// NaN or infinite samples were read as silence.
    NonFiniteAudio,
    /// Words lie after the end of the audio and were not used.
    WordsBeyondAudio,
    /// The recording was shorter than the three frames one latent decodes.
    TooShort,
}

impl WarningCode {
    pub fn name(self) -> &'static str {
        match self {
            Self::LateWords => "late_words",
            Self::UnknownCharacters => "unknown_characters",
            Self::NonFiniteAudio => "non_finite_audio",
            Self::WordsBeyondAudio => "words_beyond_audio",
            Self::TooShort => "too_short",
        }
    }
}

/// Input the session refuses; the session itself carries on unharmed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SessionError {
    #[error("word {index} ({word:?}): {problem}")]
    BadWord {
        index: usize,
        word: String,
        problem: String,
    },
    #[error("words were sent, but the stream was opened without a transcript (transcript: false)")]
    WordsWithoutTranscript,
    #[error("more than {limit} words are waiting for their audio")]
    TooManyWords { limit: usize },
    #[error("input after the end of the stream")]
    AfterEnd,
}

/// Totals of a finished stream.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub frames: u64,
    pub audio_seconds: f64,
    pub warnings: usize,
}
