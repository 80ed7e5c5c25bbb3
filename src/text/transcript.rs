//! Transcripts: word spans on the audio clock, read from GENEA TSV files and
//! Praat TextGrid word tiers (both the long and the short text format), with
//! errors that name the line and the value.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{FileError, SyntaxError, read_text};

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

#[cfg(test)]
mod tests {
    use super::*;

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
}
