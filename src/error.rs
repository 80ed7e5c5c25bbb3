//! Errors that point at a place in an input file. Every reader of a text
//! format (BVH, transcripts, TextGrids, JSON) reports the file and the line, so
//! that a user can open the file and see what was wrong.

use std::fmt;
use std::path::{Path, PathBuf};

/// A problem found while parsing text: the line (1-based) and what was wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("line {line}: {message}")]
pub struct SyntaxError {
    pub line: usize,
    pub message: String,
}

impl SyntaxError {
    pub fn new(line: usize, message: impl Into<String>) -> Self {
        Self {
            line,
            message: message.into(),
        }
    }
}

/// A failure to read or write a file, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    #[error("{path}: {error}")]
    Io {
        path: DisplayPath,
        error: std::io::Error,
    },
    #[error("{path}:{}: {}", .error.line, .error.message)]
    Syntax {
        path: DisplayPath,
        error: SyntaxError,
    },
    #[error("{path}: {message}")]
    Invalid { path: DisplayPath, message: String },
}

impl FileError {
    pub fn io(path: &Path, error: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            error,
        }
    }

    pub fn syntax(path: &Path, error: SyntaxError) -> Self {
        Self::Syntax {
            path: path.into(),
            error,
        }
    }

    pub fn invalid(path: &Path, message: impl Into<String>) -> Self {
        Self::Invalid {
            path: path.into(),
            message: message.into(),
        }
    }
}

/// A path as it is shown in error messages.
#[derive(Debug, Clone, PartialEq)]
pub struct DisplayPath(PathBuf);

impl From<&Path> for DisplayPath {
    fn from(path: &Path) -> Self {
        Self(path.to_path_buf())
    }
}

impl fmt::Display for DisplayPath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0.display())
    }
}

/// Reads a whole text file, naming the file if that fails.
pub fn read_text(path: &Path) -> Result<String, FileError> {
    std::fs::read_to_string(path).map_err(|e| FileError::io(path, e))
}

/// Creates a file for writing, naming the file if that fails.
pub fn create_file(path: &Path) -> Result<std::io::BufWriter<std::fs::File>, FileError> {
    std::fs::File::create(path)
        .map(std::io::BufWriter::new)
        .map_err(|e| FileError::io(path, e))
}
