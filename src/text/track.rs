//! The per-frame symbol track of a transcript and its one-hot matrix.
//!
//! A word spanning frames [⌊fps·start⌋, ⌊fps·end⌋) of length L with n
//! characters gives character i the frames [ws + ⌊i·L/n⌋, ws + ⌊(i+1)·L/n⌋);
//! frames between words are PAD, whose one-hot vector is all zeros (PAD has
//! no column). Where words overlap, the one that starts later (then ends
//! later) wins, so the frames do not depend on the order words arrive in.

use std::ops::Range;

use super::{PAD, Vocabulary, WordSpan};
use crate::array::Matrix;

/// A word's symbols over its frames.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
struct SymbolSpan {
    frames: (usize, usize),
    symbols: Vec<u32>,
}

impl SymbolSpan {
    /// The symbol at `frame`, which lies inside the span.
    fn symbol_at(&self, frame: usize) -> Option<u32> {
        let (start, end) = self.frames;
        let (length, n) = (end - start, self.symbols.len());
        // Character i covers [start + ⌊i·L/n⌋, start + ⌊(i+1)·L/n⌋): find the
        // last i whose first frame is at or before `frame`.
        let offset = frame - start;
        let i = ((offset + 1) * n)
            .div_ceil(length)
            .saturating_sub(1)
            .min(n - 1);
        let first = start + i * length / n;
        let last = start + (i + 1) * length / n;
        (first <= frame && frame < last).then(|| self.symbols[i])
    }
}

/// The per-frame symbols of a transcript; words may be added in any order.
#[derive(Debug, Clone)]
pub struct SymbolTrack {
    fps: f64,
    spans: Vec<SymbolSpan>,
}

impl SymbolTrack {
    pub fn new(fps: f64) -> Self {
        Self {
            fps,
            spans: Vec::new(),
        }
    }

    /// Adds a word; a word too short to cover a frame, or empty, adds nothing.
    pub fn add(&mut self, word: &WordSpan, vocabulary: &Vocabulary) -> Result<(), String> {
        if let Some(problem) = word.problem() {
            return Err(problem);
        }
        let span = SymbolSpan {
            frames: (
                self.first_frame(word),
                (word.end * self.fps).floor() as usize,
            ),
            symbols: vocabulary.encode(&word.word),
        };
        if span.frames.0 < span.frames.1 && !span.symbols.is_empty() {
            let at = self.spans.partition_point(|s| s <= &span);
            self.spans.insert(at, span);
        }
        Ok(())
    }

    /// Forgets the words that end at or before `frame`: frames before it
    /// will not be asked for again.
    pub fn forget_before(&mut self, frame: usize) {
        self.spans.retain(|s| s.frames.1 > frame);
    }

    /// Words held (those that cover at least one frame).
    pub fn len(&self) -> usize {
        self.spans.len()
    }

    pub fn is_empty(&self) -> bool {
        self.spans.is_empty()
    }

    /// Words that start at or after `frame`.
    pub fn starting_from(&self, frame: usize) -> usize {
        self.spans.iter().filter(|s| s.frames.0 >= frame).count()
    }

    /// The first frame of `word` on this track's clock.
    pub fn first_frame(&self, word: &WordSpan) -> usize {
        (word.start * self.fps).floor() as usize
    }

    /// The symbols of `frames`, PAD where no word lies.
    pub fn symbols(&self, frames: Range<usize>) -> Vec<u32> {
        let mut out = vec![PAD; frames.len()];
        let starting_before_end = self.spans.partition_point(|s| s.frames.0 < frames.end);
        for span in &self.spans[..starting_before_end] {
            let covered = span.frames.0.max(frames.start)..span.frames.1.min(frames.end);
            for frame in covered {
                if let Some(symbol) = span.symbol_at(frame) {
                    out[frame - frames.start] = symbol;
                }
            }
        }
        out
    }

    /// One row per frame, one column per non-PAD symbol.
    pub fn one_hot(&self, frames: Range<usize>, vocabulary: &Vocabulary) -> Matrix {
        let symbols = self.symbols(frames);
        let mut matrix = Matrix::zeros(symbols.len(), vocabulary.one_hot_width());
        for (row, &symbol) in symbols.iter().enumerate() {
            if symbol != PAD {
                matrix.row_mut(row)[symbol as usize - 1] = 1.0;
            }
        }
        matrix
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn word(w: &str, start: f64, end: f64) -> WordSpan {
        WordSpan {
            word: w.into(),
            start,
            end,
        }
    }

    #[test]
    fn characters_share_the_word_frames() {
        let vocab = Vocabulary::build(["abc"]);
        let mut track = SymbolTrack::new(30.0);
        // Frames 3..10 (L = 7) for three characters: 3..5, 5..7, 7..10.
        track
            .add(&word("ABC", 0.1, 1.0 / 3.0 + 0.001), &vocab)
            .unwrap();
        let (a, b, c) = (2, 3, 4);
        assert_eq!(
            track.symbols(0..12),
            vec![0, 0, 0, a, a, b, b, c, c, c, 0, 0]
        );
    }

    #[test]
    fn words_longer_than_their_frames_drop_characters() {
        let vocab = Vocabulary::build(["abcd"]);
        let mut track = SymbolTrack::new(30.0);
        track
            .add(&word("abcd", 0.0, 2.0 / 30.0 + 1e-9), &vocab)
            .unwrap();
        // L = 2, n = 4: characters 1 and 3 get frames 0 and 1.
        assert_eq!(track.symbols(0..3), vec![3, 5, 0]);
    }

    #[test]
    fn a_late_word_changes_only_the_frames_it_covers() {
        let vocab = Vocabulary::default_english();
        let early = word("hello", 0.0, 0.5);
        let late = word("there", 1.0, 1.5);
        let mut all_at_once = SymbolTrack::new(30.0);
        all_at_once.add(&early, &vocab).unwrap();
        all_at_once.add(&late, &vocab).unwrap();
        let mut streamed = SymbolTrack::new(30.0);
        streamed.add(&early, &vocab).unwrap();
        let before_late_word = streamed.symbols(0..30);
        streamed.add(&late, &vocab).unwrap();
        assert_eq!(before_late_word, all_at_once.symbols(0..30));
        assert_eq!(streamed.symbols(30..60), all_at_once.symbols(30..60));
        assert!(streamed.symbols(30..45).iter().all(|&s| s != PAD));
    }

    proptest! {
        /// Words added in any order give the same frames.
        #[test]
        fn word_order_does_not_matter(
            spans in prop::collection::vec((0.0..5.0f64, 0.0..1.0f64, "[a-z]{1,6}"), 1..12),
            seed in any::<u64>(),
        ) {
            let vocab = Vocabulary::default_english();
            let words: Vec<WordSpan> = spans.iter().map(|(s, d, w)| word(w, *s, s + d)).collect();
            let mut forward = SymbolTrack::new(30.0);
            words.iter().for_each(|w| forward.add(w, &vocab).unwrap());
            let mut shuffled = words.clone();
            let mut state = seed;
            for i in (1..shuffled.len()).rev() {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                shuffled.swap(i, (state >> 33) as usize % (i + 1));
            }
            let mut reordered = SymbolTrack::new(30.0);
            shuffled.iter().for_each(|w| reordered.add(w, &vocab).unwrap());
            prop_assert_eq!(forward.symbols(0..200), reordered.symbols(0..200));
        }

        /// A single word's symbols follow the spreading rule exactly.
        #[test]
        fn symbol_at_matches_the_rule(start in 0usize..50, length in 1usize..40, n in 1usize..12) {
            let span = SymbolSpan { frames: (start, start + length), symbols: (0..n as u32).collect() };
            for frame in start..start + length {
                let expected = (0..n).find(|&i| start + i * length / n <= frame && frame < start + (i + 1) * length / n);
                prop_assert_eq!(span.symbol_at(frame), expected.map(|i| i as u32));
            }
        }
    }
}
