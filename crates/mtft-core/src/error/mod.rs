//! The typed error of the data and config boundary: it says which file, tensor or
//! value is wrong. Tensor code inside the model returns `candle_core::Result`.

pub mod data;

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: not a safetensors file: {reason}", path.display())]
    Safetensors { path: PathBuf, reason: String },
    #[error("{}: not a readable PyTorch checkpoint: {reason}", path.display())]
    Pickle { path: PathBuf, reason: String },
    #[error("{}: tensor `{name}` is missing (expected shape {expected:?})", path.display())]
    MissingTensor {
        path: PathBuf,
        name: String,
        expected: Vec<usize>,
    },
    #[error("{}: unexpected tensor `{name}` with shape {found:?} (not part of the {variant} model)", path.display())]
    UnexpectedTensor {
        path: PathBuf,
        name: String,
        found: Vec<usize>,
        variant: String,
    },
    #[error("{}: tensor `{name}` has shape {found:?}, expected {expected:?}", path.display())]
    WrongShape {
        path: PathBuf,
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("{}: tensor `{name}` has dtype {found}, expected {expected}", path.display())]
    WrongDtype {
        path: PathBuf,
        name: String,
        expected: String,
        found: String,
    },
    #[error("{}: tensor `{name}` holds {what}: weights must be finite", path.display())]
    NonFiniteTensor {
        path: PathBuf,
        name: String,
        what: String,
    },
    #[error("{}: metadata `{key}`: {reason}", path.display())]
    Metadata {
        path: PathBuf,
        key: String,
        reason: String,
    },
    #[error("invalid config: {0}")]
    Config(String),
    #[error("invalid input: {0}")]
    Input(String),
    /// An allocation an input asks for failed: the input is too large for the memory
    /// available (Python raises `MemoryError`).
    #[error("out of memory: could not allocate {bytes} bytes for {what}")]
    Memory { bytes: usize, what: String },
    /// A track log could not be read (names the file, line and column or offset).
    #[error(transparent)]
    Data(#[from] data::DataError),
    #[error("{}", candle_text(.0))]
    Candle(#[from] candle_core::Error),
}

/// A candle error's message without the backtrace candle appends to it when
/// `RUST_BACKTRACE` is set (dozens of lines for an ordinary bad file), and on one line.
pub fn candle_text(e: &candle_core::Error) -> String {
    use candle_core::Error as E;
    match e {
        E::WithBacktrace { inner, .. } => candle_text(inner),
        E::Context { inner, context } => format!("{context}: {}", candle_text(inner)),
        E::WithPath { inner, path } => format!("{}: {}", path.display(), candle_text(inner)),
        other => other.to_string().replace('\n', "; "),
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// `text` safe to print on a terminal: control characters (C0, DEL, C1: escape
/// sequences, carriage returns, newlines) and the bidirectional overrides that reorder
/// what is shown are written as `\x1b` or `\u{202e}`. For every message that may hold
/// text from a file (ids, cells, paths, names); the CLI and the Python binding pass
/// their error messages through it.
pub fn printable(text: &str) -> std::borrow::Cow<'_, str> {
    fn hidden(c: char) -> bool {
        c.is_control()
            || matches!(c, '\u{200e}' | '\u{200f}' | '\u{061c}' | '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}')
    }
    if !text.contains(hidden) {
        return std::borrow::Cow::Borrowed(text);
    }
    let mut out = String::with_capacity(text.len() + 8);
    for c in text.chars() {
        match c {
            c if hidden(c) && (c as u32) < 0x80 => out.push_str(&format!("\\x{:02x}", c as u32)),
            c if hidden(c) => out.push_str(&format!("\\u{{{:x}}}", c as u32)),
            c => out.push(c),
        }
    }
    std::borrow::Cow::Owned(out)
}

/// An empty vector with room for `len` elements, or [`Error::Memory`] naming `what`: for
/// the buffers whose size an input decides, so that a huge input is an error, not an
/// abort of the process.
pub fn reserve<T>(len: usize, what: &str) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(len).map_err(|_| Error::Memory {
        bytes: len.saturating_mul(std::mem::size_of::<T>()),
        what: what.into(),
    })?;
    Ok(v)
}

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::printable;

    #[test]
    fn control_characters_are_escaped_for_the_terminal() {
        assert_eq!(printable("a/b.csv:3: id `7`"), "a/b.csv:3: id `7`");
        assert_eq!(
            printable("id `\x1b[31mred\x07` \r\n\u{9b}2J \u{202e}txt.exe"),
            "id `\\x1b[31mred\\x07` \\x0d\\x0a\\u{9b}2J \\u{202e}txt.exe"
        );
    }
}
