//! Speech features, the model's input: per frame, the MFCC followed by the
//! one-hot symbol of the transcript (all zeros where no word lies). The frame
//! rate is the MFCC's (30 fps by default); words beyond the audio are outside
//! every frame and so have no effect.

use std::sync::Arc;

use crate::array::Matrix;
use crate::audio::{AudioError, MfccConfig, MfccPlan, Pcm, mfcc_matrix};
use crate::text::{SymbolTrack, Vocabulary, WordSpan};

#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    #[error(transparent)]
    Audio(#[from] AudioError),
    #[error("word {index} ({word:?}): {problem}")]
    Word {
        index: usize,
        word: String,
        problem: String,
    },
}

/// How speech becomes features: the MFCC plan and the text vocabulary.
pub struct SpeechFeatures {
    plan: Arc<MfccPlan>,
    vocabulary: Vocabulary,
}

impl SpeechFeatures {
    pub fn new(config: MfccConfig, vocabulary: Vocabulary) -> Result<Self, AudioError> {
        Ok(Self {
            plan: Arc::new(MfccPlan::new(config)?),
            vocabulary,
        })
    }

    pub fn mfcc_config(&self) -> &MfccConfig {
        self.plan.config()
    }

    pub fn vocabulary(&self) -> &Vocabulary {
        &self.vocabulary
    }

    /// Columns of a feature row: MFCC, then text.
    pub fn width(&self) -> usize {
        self.plan.config().n_mfcc + self.vocabulary.one_hot_width()
    }

    /// The feature matrix (frames × width) of a recording and its words.
    pub fn compute(&self, pcm: &Pcm, words: &[WordSpan]) -> Result<Matrix, FeatureError> {
        let mfcc = mfcc_matrix(pcm, self.plan.clone())?;
        let mut track = SymbolTrack::new(self.plan.config().frames_per_second());
        for (index, word) in words.iter().enumerate() {
            track
                .add(word, &self.vocabulary)
                .map_err(|problem| FeatureError::Word {
                    index,
                    word: word.word.clone(),
                    problem,
                })?;
        }
        Ok(mfcc.hstack(&track.one_hot(0..mfcc.rows(), &self.vocabulary)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::text::read_transcript;
    use std::path::Path;

    #[test]
    fn words_light_up_their_frames_after_the_mfcc() {
        let pcm = crate::audio::read_wav(Path::new("tests/data/speech/bobby.wav")).unwrap();
        let words = read_transcript(Path::new("tests/data/speech/bobby_words.TextGrid")).unwrap();
        let features =
            SpeechFeatures::new(MfccConfig::default(), Vocabulary::default_english()).unwrap();
        let m = features.compute(&pcm, &words).unwrap();
        // 39 characters and UNK get a column each; PAD has none.
        assert_eq!(m.cols(), 26 + 40);
        // "BOBBY" starts at 0.0647 s (frame 1): its "b" is on from frame 1.
        let b_column = 26 + Vocabulary::default_english().encode("b")[0] as usize - 1;
        assert_eq!(m.row(0)[26..].iter().sum::<f32>(), 0.0);
        assert_eq!(m.row(1)[b_column], 1.0);
        for row in 0..m.rows() {
            let hot = m.row(row)[26..].iter().sum::<f32>();
            assert!(hot == 0.0 || hot == 1.0, "row {row}");
        }
    }

    #[test]
    fn a_bad_word_is_named() {
        let pcm = Pcm {
            sample_rate: 24000,
            samples: vec![0.0; 24000],
        };
        let features =
            SpeechFeatures::new(MfccConfig::default(), Vocabulary::default_english()).unwrap();
        let words = [WordSpan {
            word: "late".into(),
            start: 0.5,
            end: 0.2,
        }];
        let err = features.compute(&pcm, &words).unwrap_err().to_string();
        assert!(
            err.contains("word 0 (\"late\")") && err.contains("before start"),
            "{err}"
        );
    }
}
