//! Text: the symbol vocabulary (`vocabulary`), transcripts in GENEA TSV and
//! Praat TextGrid word tiers (`transcript`) and the per-frame symbol track
//! with its one-hot matrix (`track`), which the model's text columns are.

mod track;
mod transcript;
mod vocabulary;

pub use track::SymbolTrack;
pub use transcript::{WordSpan, parse_textgrid, parse_tsv, read_transcript};
pub use vocabulary::{PAD, UNK, Vocabulary};
