//! The symbol vocabulary of the text features: PAD, UNK, then one character
//! per symbol, in the order a trained model depends on, with its JSON file.
//! Words are lower-cased before lookup, so a transcript's capitalisation (or
//! an ASR system's) does not turn letters into UNK.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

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

#[cfg(test)]
mod tests {
    use super::*;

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
}
