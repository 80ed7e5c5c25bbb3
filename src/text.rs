//! Text: the symbol vocabulary, transcripts (GENEA TSV and Praat TextGrid word
//! tiers) and the per-frame symbol track with its one-hot matrix.
//!
//! A word spanning frames [⌊fps·start⌋, ⌊fps·end⌋) of length L with n
//! characters gives character i the frames [ws + ⌊i·L/n⌋, ws + ⌊(i+1)·L/n⌋);
//! frames between words are PAD, whose one-hot vector is all zeros (PAD has
//! no column). Where words overlap, the one that starts later (then ends
//! later) wins, so the frames do not depend on the order words arrive in.
//!
//! Words are lower-cased before lookup, so a transcript's capitalisation (or
//! an ASR system's) does not turn letters into UNK.

use std::collections::HashMap;
use std::ops::Range;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::array::Matrix;
use crate::error::{FileError, SyntaxError, create_file, read_text};

/// Symbol of frames without a word; its one-hot vector is all zeros.
pub const PAD: u32 = 0;
/// Symbol of characters the vocabulary does not hold.
pub const UNK: u32 = 1;
const PAD_NAME: &str = "<pad>";
const UNK_NAME: &str = "<unk>";
const VOCAB_FORMAT: &str = "recell.vocab.v1";

/// The symbols of the text features, in a fixed order that a trained model
/// depends on: PAD, UNK, then one character per symbol.
#[derive(Debug, Clone, PartialEq)]
pub struct Vocabulary {
    characters: Vec<char>,
    index: HashMap<char, u32>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct VocabularyJson {
    format: String,
    symbols: Vec<String>,
}

impl Vocabulary {
    fn from_characters(characters: Vec<char>) -> Self {
        let index = characters
            .iter()
            .enumerate()
            .map(|(i, &c)| (c, i as u32 + 2))
            .collect();
        Self { characters, index }
    }

    /// Every character of `words` (lower-cased), in code-point order.
    pub fn build<'a>(words: impl IntoIterator<Item = &'a str>) -> Self {
        let mut characters: Vec<char> = words
            .into_iter()
            .flat_map(|w| w.to_lowercase().chars().collect::<Vec<_>>())
            .collect();
        characters.sort_unstable();
        characters.dedup();
        Self::from_characters(characters)
    }

    /// The vocabulary used when none is given: space, apostrophe, hyphen,
    /// digits and the 26 letters.
    pub fn default_english() -> Self {
        Self::build([" '-0123456789abcdefghijklmnopqrstuvwxyz"])
    }

    /// All symbols, PAD and UNK included.
    pub fn symbol_count(&self) -> usize {
        self.characters.len() + 2
    }

    /// Columns of the one-hot matrix: one per symbol but PAD.
    pub fn one_hot_width(&self) -> usize {
        self.symbol_count() - 1
    }

    /// The symbol of an already lower-cased character.
    fn symbol(&self, character: char) -> u32 {
        self.index.get(&character).copied().unwrap_or(UNK)
    }

    /// The symbols of a word, after lower-casing.
    pub fn encode(&self, word: &str) -> Vec<u32> {
        word.to_lowercase()
            .chars()
            .map(|c| self.symbol(c))
            .collect()
    }

    /// The distinct characters of `words` (lower-cased) that this vocabulary
    /// lacks, which become UNK, in order of first appearance.
    pub fn unknown_characters<'a>(&self, words: impl IntoIterator<Item = &'a str>) -> Vec<char> {
        let mut unknown = Vec::new();
        for word in words {
            for c in word.to_lowercase().chars() {
                if !self.index.contains_key(&c) && !unknown.contains(&c) {
                    unknown.push(c);
                }
            }
        }
        unknown
    }

    /// Every symbol's name, in index order: PAD, UNK, then the characters.
    pub fn symbols(&self) -> Vec<String> {
        [PAD_NAME.to_string(), UNK_NAME.to_string()]
            .into_iter()
            .chain(self.characters.iter().map(|c| c.to_string()))
            .collect()
    }

    pub fn to_json(&self) -> String {
        let file = VocabularyJson {
            format: VOCAB_FORMAT.into(),
            symbols: self.symbols(),
        };
        serde_json::to_string_pretty(&file).expect("a vocabulary serialises")
    }

    pub fn from_json(text: &str) -> Result<Self, SyntaxError> {
        let file: VocabularyJson =
            serde_json::from_str(text).map_err(|e| SyntaxError::new(e.line(), e.to_string()))?;
        if file.format != VOCAB_FORMAT {
            return Err(SyntaxError::new(
                1,
                format!("format is '{}', expected '{VOCAB_FORMAT}'", file.format),
            ));
        }
        Self::from_symbols(&file.symbols).map_err(|message| SyntaxError::new(1, message))
    }

    /// The vocabulary of a symbol list in one-hot order, PAD and UNK first
    /// (the `symbols` of vocab.json, the `text.vocabulary` of a bundle).
    pub fn from_symbols(symbols: &[String]) -> Result<Self, String> {
        if symbols.len() < 2 || symbols[0] != PAD_NAME || symbols[1] != UNK_NAME {
            return Err(format!(
                "symbols must start with \"{PAD_NAME}\", \"{UNK_NAME}\""
            ));
        }
        let mut characters = Vec::with_capacity(symbols.len() - 2);
        for (i, symbol) in symbols.iter().enumerate().skip(2) {
            let mut chars = symbol.chars();
            let (Some(c), None) = (chars.next(), chars.next()) else {
                return Err(format!(
                    "symbols[{i}] = {symbol:?} is not a single character"
                ));
            };
            if characters.contains(&c) {
                return Err(format!("symbols[{i}] = {symbol:?} appears twice"));
            }
            characters.push(c);
        }
        Ok(Self::from_characters(characters))
    }

    pub fn load(path: &Path) -> Result<Self, FileError> {
        Self::from_json(&read_text(path)?).map_err(|e| FileError::syntax(path, e))
    }

    pub fn save(&self, path: &Path) -> Result<(), FileError> {
        use std::io::Write;
        let mut out = create_file(path)?;
        writeln!(out, "{}", self.to_json())
            .and_then(|()| out.flush())
            .map_err(|e| FileError::io(path, e))
    }
}

/// A word and its time span in seconds on the audio clock.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WordSpan {
    pub word: String,
    pub start: f64,
    pub end: f64,
}

impl WordSpan {
    /// Why this span cannot be used, if it cannot.
    pub fn problem(&self) -> Option<String> {
        if !self.start.is_finite() || !self.end.is_finite() {
            return Some(format!(
                "times must be finite numbers, not start {} and end {}",
                self.start, self.end
            ));
        }
        if self.start < 0.0 {
            return Some(format!("start time {} is negative", self.start));
        }
        if self.end < self.start {
            return Some(format!(
                "end time {} is before start time {}",
                self.end, self.start
            ));
        }
        None
    }
}

/// Splits a row of several tokens into one span per token, dividing the time
/// evenly; a row without text becomes a single space (GENEA's two-field rows).
fn split_row(text: &str, start: f64, end: f64) -> Vec<WordSpan> {
    let tokens: Vec<&str> = text.split_whitespace().collect();
    if tokens.is_empty() {
        return vec![WordSpan {
            word: " ".into(),
            start,
            end,
        }];
    }
    let share = (end - start) / tokens.len() as f64;
    tokens
        .iter()
        .enumerate()
        .map(|(i, token)| WordSpan {
            word: (*token).to_string(),
            start: start + share * i as f64,
            end: if i + 1 == tokens.len() {
                end
            } else {
                start + share * (i + 1) as f64
            },
        })
        .collect()
}

/// Parses a GENEA transcript: `start<TAB>end<TAB>text` per line, no header.
pub fn parse_tsv(text: &str) -> Result<Vec<WordSpan>, SyntaxError> {
    let mut words = Vec::new();
    for (index, line) in text.lines().enumerate() {
        let line_number = index + 1;
        if line.trim().is_empty() {
            continue;
        }
        let mut fields = line.splitn(3, '\t');
        let mut time = |name: &str| -> Result<f64, SyntaxError> {
            let field = fields.next().unwrap_or("").trim();
            field
                .parse::<f64>()
                .ok()
                .filter(|t| t.is_finite())
                .ok_or_else(|| {
                    SyntaxError::new(
                        line_number,
                        format!("{name} time '{field}' is not a number"),
                    )
                })
        };
        let (start, end) = (time("start")?, time("end")?);
        let row_text = fields.next().unwrap_or("");
        let span = WordSpan {
            word: row_text.into(),
            start,
            end,
        };
        if let Some(problem) = span.problem() {
            return Err(SyntaxError::new(line_number, problem));
        }
        words.extend(split_row(row_text, start, end));
    }
    Ok(words)
}

/// The tokens of a TextGrid that carry values, in order, with their lines.
/// The long ("ooTextFile" with `key = value`) and short formats hold the same
/// value sequence, so one reader serves both.
fn textgrid_values(text: &str) -> Result<Vec<(usize, TextGridValue)>, SyntaxError> {
    let mut values = Vec::new();
    let mut chars = text.char_indices().peekable();
    let mut line = 1;
    while let Some((_, c)) = chars.next() {
        match c {
            '\n' => line += 1,
            '"' => {
                let start_line = line;
                let mut s = String::new();
                loop {
                    match chars.next() {
                        Some((_, '"')) if chars.peek().map(|p| p.1) == Some('"') => {
                            chars.next();
                            s.push('"');
                        }
                        Some((_, '"')) => break,
                        Some((_, ch)) => {
                            line += usize::from(ch == '\n');
                            s.push(ch);
                        }
                        None => {
                            return Err(SyntaxError::new(
                                start_line,
                                "a text in quotes is never closed",
                            ));
                        }
                    }
                }
                values.push((start_line, TextGridValue::Text(s)));
            }
            '[' => {
                // `item [1]:` and `intervals [2]:` label what follows.
                for (_, ch) in chars.by_ref() {
                    if ch == ']' {
                        break;
                    }
                }
            }
            c if c.is_whitespace() => {}
            _ => {
                let mut word = String::from(c);
                while let Some(&(_, ch)) = chars.peek() {
                    if ch.is_whitespace() || ch == '"' || ch == '[' {
                        break;
                    }
                    word.push(ch);
                    chars.next();
                }
                if let Ok(number) = word.parse::<f64>() {
                    values.push((line, TextGridValue::Number(number)));
                } else if word == "<exists>" {
                    values.push((line, TextGridValue::Exists));
                }
            }
        }
    }
    Ok(values)
}

#[derive(Debug, Clone, PartialEq)]
enum TextGridValue {
    Number(f64),
    Text(String),
    Exists,
}

struct TextGridReader {
    values: std::vec::IntoIter<(usize, TextGridValue)>,
    last_line: usize,
}

impl TextGridReader {
    fn next(&mut self, what: &str) -> Result<(usize, TextGridValue), SyntaxError> {
        let item = self.values.next().ok_or_else(|| {
            SyntaxError::new(
                self.last_line,
                format!("the file ends where {what} was expected"),
            )
        })?;
        self.last_line = item.0;
        Ok(item)
    }

    fn number(&mut self, what: &str) -> Result<f64, SyntaxError> {
        match self.next(what)? {
            (_, TextGridValue::Number(n)) if n.is_finite() => Ok(n),
            (line, other) => Err(SyntaxError::new(
                line,
                format!("expected {what} (a number), found {other:?}"),
            )),
        }
    }

    fn text(&mut self, what: &str) -> Result<String, SyntaxError> {
        match self.next(what)? {
            (_, TextGridValue::Text(s)) => Ok(s),
            (line, other) => Err(SyntaxError::new(
                line,
                format!("expected {what} (a text in quotes), found {other:?}"),
            )),
        }
    }

    fn count(&mut self, what: &str) -> Result<usize, SyntaxError> {
        let line = self.last_line;
        let n = self.number(what)?;
        if n < 0.0 || n.fract() != 0.0 {
            return Err(SyntaxError::new(
                line,
                format!("{what} {n} is not a whole number"),
            ));
        }
        Ok(n as usize)
    }
}

struct Tier {
    name: String,
    intervals: Option<Vec<WordSpan>>,
}

/// Parses a Praat TextGrid (long or short format) and returns the words of
/// its word tier: the interval tier named "word" or "words" (any case), or the
/// only interval tier. Empty intervals are gaps between words.
pub fn parse_textgrid(text: &str) -> Result<Vec<WordSpan>, SyntaxError> {
    let mut reader = TextGridReader {
        values: textgrid_values(text)?.into_iter(),
        last_line: 1,
    };
    if reader.text("the file type")? != "ooTextFile" {
        return Err(SyntaxError::new(
            1,
            "not a Praat text file (expected File type = \"ooTextFile\")",
        ));
    }
    if reader.text("the object class")? != "TextGrid" {
        return Err(SyntaxError::new(
            2,
            "not a TextGrid (expected Object class = \"TextGrid\")",
        ));
    }
    reader.number("xmin")?;
    reader.number("xmax")?;
    match reader.next("tiers? <exists>")? {
        (_, TextGridValue::Exists) => {}
        (line, _) => return Err(SyntaxError::new(line, "the TextGrid has no tiers")),
    }
    let tier_count = reader.count("the tier count")?;
    let mut tiers = Vec::with_capacity(tier_count);
    for _ in 0..tier_count {
        tiers.push(read_tier(&mut reader)?);
    }
    pick_word_tier(tiers)
}

fn read_tier(reader: &mut TextGridReader) -> Result<Tier, SyntaxError> {
    let class = reader.text("the tier class")?;
    let name = reader.text("the tier name")?;
    reader.number("the tier xmin")?;
    reader.number("the tier xmax")?;
    let count = reader.count("the interval count")?;
    match class.as_str() {
        "IntervalTier" => {
            let mut words = Vec::new();
            for _ in 0..count {
                let start = reader.number("xmin")?;
                let end = reader.number("xmax")?;
                let line = reader.last_line;
                let label = reader.text("an interval text")?;
                let span = WordSpan {
                    word: label.clone(),
                    start,
                    end,
                };
                if let Some(problem) = span.problem() {
                    return Err(SyntaxError::new(line, format!("tier '{name}': {problem}")));
                }
                if !label.trim().is_empty() {
                    words.extend(split_row(&label, start, end));
                }
            }
            Ok(Tier {
                name,
                intervals: Some(words),
            })
        }
        "TextTier" => {
            for _ in 0..count {
                reader.number("a point time")?;
                reader.text("a point mark")?;
            }
            Ok(Tier {
                name,
                intervals: None,
            })
        }
        other => Err(SyntaxError::new(
            reader.last_line,
            format!("unknown tier class '{other}'"),
        )),
    }
}

fn pick_word_tier(tiers: Vec<Tier>) -> Result<Vec<WordSpan>, SyntaxError> {
    let names: Vec<String> = tiers.iter().map(|t| t.name.clone()).collect();
    let mut interval_tiers: Vec<Tier> = tiers
        .into_iter()
        .filter(|t| t.intervals.is_some())
        .collect();
    let named = interval_tiers
        .iter()
        .position(|t| ["word", "words"].contains(&t.name.to_lowercase().as_str()));
    let chosen = match (named, interval_tiers.len()) {
        (Some(index), _) => index,
        (None, 1) => 0,
        _ => {
            return Err(SyntaxError::new(
                1,
                format!("no interval tier named \"word\" or \"words\" among the tiers {names:?}"),
            ));
        }
    };
    Ok(interval_tiers
        .swap_remove(chosen)
        .intervals
        .expect("interval tier"))
}

/// Reads a transcript by its extension: `.tsv` (GENEA) or `.TextGrid` (Praat).
pub fn read_transcript(path: &Path) -> Result<Vec<WordSpan>, FileError> {
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_lowercase();
    let parse = match extension.as_str() {
        "tsv" => parse_tsv,
        "textgrid" => parse_textgrid,
        _ => {
            return Err(FileError::invalid(
                path,
                "unknown transcript format: expected a .tsv or .TextGrid file",
            ));
        }
    };
    parse(&read_text(path)?).map_err(|e| FileError::syntax(path, e))
}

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
    fn unknown_characters_are_unk_and_case_is_folded() {
        let vocab = Vocabulary::default_english();
        assert_eq!(vocab.encode("Hé"), vec![vocab.encode("h")[0], UNK]);
    }

    #[test]
    fn unknown_characters_are_listed_once() {
        let vocab = Vocabulary::build(["abc"]);
        assert_eq!(
            vocab.unknown_characters(["Cab", "déjà", "vu"]),
            vec!['d', 'é', 'j', 'à', 'v', 'u']
        );
    }

    #[test]
    fn vocabulary_json_round_trips_and_rejects_bad_files() {
        let vocab = Vocabulary::default_english();
        assert_eq!(Vocabulary::from_json(&vocab.to_json()).unwrap(), vocab);
        let err =
            Vocabulary::from_json(r#"{"format":"recell.vocab.v1","symbols":["<unk>","<pad>"]}"#)
                .unwrap_err();
        assert!(err.message.contains("must start with"), "{err}");
        let err = Vocabulary::from_json(
            r#"{"format":"recell.vocab.v1","symbols":["<pad>","<unk>","ab"]}"#,
        )
        .unwrap_err();
        assert!(err.message.contains("symbols[2]"), "{err}");
    }

    #[test]
    fn tsv_rows_split_evenly_and_two_field_rows_are_a_space() {
        let words = parse_tsv("0.0\t1.0\thello big world\n1.5\t2.0\n").unwrap();
        let spans: Vec<(&str, f64, f64)> = words
            .iter()
            .map(|w| (w.word.as_str(), w.start, w.end))
            .collect();
        assert_eq!(spans[0], ("hello", 0.0, 1.0 / 3.0));
        assert_eq!(spans[2], ("world", 2.0 / 3.0, 1.0));
        assert_eq!(spans[3], (" ", 1.5, 2.0));
    }

    #[test]
    fn tsv_errors_name_line_and_value() {
        let err = parse_tsv("0\t1\ta\n0.5\tsoon\tb\n").unwrap_err();
        assert_eq!(
            (err.line, err.message.as_str()),
            (2, "end time 'soon' is not a number")
        );
        let err = parse_tsv("2.0\t1.0\tb\n").unwrap_err();
        assert_eq!(
            (err.line, err.message.as_str()),
            (1, "end time 1 is before start time 2")
        );
        let err = parse_tsv("-1\t1.0\tb\n").unwrap_err();
        assert!(err.message.contains("negative"), "{err}");
    }

    #[test]
    fn reads_both_textgrid_formats() {
        let long = read_transcript(Path::new("tests/data/speech/bobby_words.TextGrid")).unwrap();
        let names: Vec<&str> = long.iter().map(|w| w.word.as_str()).collect();
        assert_eq!(names, ["BOBBY", "RIPPED", "THE", "LEDGER"]);
        let short = read_transcript(Path::new("tests/data/speech/mary.TextGrid")).unwrap();
        let names: Vec<&str> = short.iter().map(|w| w.word.as_str()).collect();
        assert_eq!(names, ["mary", "rolled", "the", "barrel"]);
        assert!((short[3].end - 1.5182538944627297).abs() < 1e-12);
    }

    #[test]
    fn textgrid_errors_have_lines() {
        let text = std::fs::read_to_string("tests/data/speech/bobby_words.TextGrid").unwrap();
        let err =
            parse_textgrid(&text.replacen("xmax = 0.41156462585", "xmax = 0.01", 1)).unwrap_err();
        assert!(
            err.message.contains("end time 0.01 is before start time"),
            "{err}"
        );
        assert_eq!(err.line, 21);
        let err = parse_textgrid(&text[..text.len() / 2]).unwrap_err();
        assert!(err.message.contains("the file ends"), "{err}");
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
