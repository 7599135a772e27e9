//! The error of the track-log readers and the scene builder: it names the file and,
//! where it applies, the line and column (CSV) or the byte offset (MCAP).

use std::fmt;
use std::path::{Path, PathBuf};

/// Where in a file something went wrong.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Location {
    /// 1-based line of a text file.
    pub line: Option<u64>,
    /// 1-based column (field) number of a delimited file.
    pub column: Option<usize>,
    /// The column's name, when the file has a header or the layout names it.
    pub column_name: Option<String>,
    /// Byte offset into the file (MCAP records, or the start of a CSV line).
    pub offset: Option<u64>,
}

impl Location {
    pub fn line(line: u64) -> Self {
        Location {
            line: Some(line),
            ..Location::default()
        }
    }

    pub fn cell(line: u64, column: usize, name: impl Into<String>) -> Self {
        let name = name.into();
        Location {
            line: Some(line),
            column: Some(column),
            column_name: (!name.is_empty()).then_some(name),
            offset: None,
        }
    }

    pub fn offset(offset: u64) -> Self {
        Location {
            offset: Some(offset),
            ..Location::default()
        }
    }
}

/// A reader or builder error. `Display` reads like a compiler diagnostic:
/// `path:line:column (column `x`): message`, or `path: byte offset N: message`.
#[derive(Debug)]
pub struct DataError {
    pub path: PathBuf,
    pub at: Location,
    pub message: String,
    pub source: Option<Box<dyn std::error::Error + Send + Sync>>,
}

impl DataError {
    pub fn new(path: &Path, at: Location, message: impl Into<String>) -> Self {
        DataError {
            path: path.to_path_buf(),
            at,
            message: message.into(),
            source: None,
        }
    }

    /// An error about the file as a whole (empty, no usable track, unknown format).
    pub fn file(path: &Path, message: impl Into<String>) -> Self {
        DataError::new(path, Location::default(), message)
    }

    pub fn io(path: &Path, e: std::io::Error) -> Self {
        DataError {
            path: path.to_path_buf(),
            at: Location::default(),
            message: e.to_string(),
            source: Some(Box::new(e)),
        }
    }
}

impl fmt::Display for DataError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.path.display())?;
        let at = &self.at;
        if let Some(line) = at.line {
            write!(f, ":{line}")?;
            if let Some(c) = at.column {
                write!(f, ":{c}")?;
            }
        }
        if let (None, Some(off)) = (at.line, at.offset) {
            write!(f, ": byte offset {off}")?;
        }
        if let Some(name) = &at.column_name {
            write!(f, " (column `{name}`)")?;
        }
        write!(f, ": {}", self.message)
    }
}

impl std::error::Error for DataError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        self.source
            .as_deref()
            .map(|e| e as &(dyn std::error::Error + 'static))
    }
}

pub type DataResult<T> = std::result::Result<T, DataError>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn display_names_file_line_column() {
        let e = DataError::new(
            Path::new("a/b.csv"),
            Location::cell(7, 4, "X"),
            "not a number: `abc`",
        );
        assert_eq!(
            e.to_string(),
            "a/b.csv:7:4 (column `X`): not a number: `abc`"
        );
        let e = DataError::new(Path::new("t.mcap"), Location::offset(1234), "truncated");
        assert_eq!(e.to_string(), "t.mcap: byte offset 1234: truncated");
        assert_eq!(
            DataError::file(Path::new("e.csv"), "empty").to_string(),
            "e.csv: empty"
        );
    }
}
