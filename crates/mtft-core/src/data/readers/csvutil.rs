//! Shared pieces of the CSV readers: the header and the loop over data rows that every
//! reader goes through (from a CSV reader, or from the lines of a header-less text table
//! whose fields a reader splits itself), a header index, and typed cell access whose
//! errors name the file, line and column.

use std::path::Path;

use csv::{ByteRecord, Position};

use crate::data::MAX_COORD;
use crate::error::data::{DataError, DataResult, Location};

/// A reader over in-memory CSV bytes with its header row read: the start of every CSV
/// reader. Trims cells, accepts ragged rows (the readers check the field count
/// themselves, to name the line), skips a UTF-8 BOM.
pub(crate) fn open<'b>(
    path: &Path,
    bytes: &'b [u8],
    delimiter: u8,
) -> DataResult<(csv::Reader<&'b [u8]>, ByteRecord, Header)> {
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let mut rdr = csv::ReaderBuilder::new()
        .delimiter(delimiter)
        .has_headers(false)
        .flexible(true)
        .trim(csv::Trim::All)
        .from_reader(bytes);
    let mut rec = ByteRecord::new();
    let h = header(path, &mut rdr, &mut rec)?;
    Ok((rdr, rec, h))
}

/// Where records come from: a CSV reader, or [`Lines`].
pub(crate) trait Records {
    /// Reads the next record into `rec` (with its position); false at the end. An error
    /// names the file and line.
    fn read(&mut self, path: &Path, rec: &mut ByteRecord) -> DataResult<bool>;
}

impl<R: std::io::Read> Records for csv::Reader<R> {
    fn read(&mut self, path: &Path, rec: &mut ByteRecord) -> DataResult<bool> {
        self.read_byte_record(rec).map_err(|e| csv_error(path, e))
    }
}

/// The lines of a header-less text table (UTF-8 BOM skipped, `\n` or `\r\n` endings),
/// each split into fields by `split`: for layouts the csv crate cannot read, such as
/// columns separated by runs of spaces.
pub(crate) struct Lines<'a> {
    rest: Option<&'a [u8]>,
    line: u64,
    byte: u64,
    split: fn(&[u8]) -> Vec<&[u8]>,
}

impl<'a> Lines<'a> {
    pub fn new(bytes: &'a [u8], split: fn(&[u8]) -> Vec<&[u8]>) -> Self {
        Lines {
            rest: Some(bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes)),
            line: 0,
            byte: 0,
            split,
        }
    }
}

impl Records for Lines<'_> {
    fn read(&mut self, _path: &Path, rec: &mut ByteRecord) -> DataResult<bool> {
        let Some(rest) = self.rest else {
            return Ok(false);
        };
        let (line, next) = match rest.iter().position(|&c| c == b'\n') {
            Some(i) => (&rest[..i], Some(&rest[i + 1..])),
            None => (rest, None),
        };
        self.rest = next;
        self.line += 1;
        let mut pos = Position::new();
        pos.set_line(self.line).set_byte(self.byte);
        self.byte += line.len() as u64 + 1;
        let line = line.strip_suffix(b"\r").unwrap_or(line);
        rec.clear();
        for f in (self.split)(line) {
            rec.push_field(f);
        }
        rec.set_position(Some(pos));
        Ok(true)
    }
}

/// Reads the header row; an empty file is an error that says so.
pub(crate) fn header(
    path: &Path,
    rdr: &mut impl Records,
    rec: &mut ByteRecord,
) -> DataResult<Header> {
    if !rdr.read(path, rec)? {
        return Err(DataError::file(path, "the file is empty"));
    }
    Ok(Header::new(rec))
}

/// Reads the next data row into `rec`, blank lines skipped; false at the end. Only I/O
/// can fail in the reading itself (byte records, ragged rows allowed): that error names
/// the file and line.
pub(crate) fn next_record(
    path: &Path,
    rdr: &mut impl Records,
    rec: &mut ByteRecord,
) -> DataResult<bool> {
    while rdr.read(path, rec)? {
        let blank = rec.is_empty() || (rec.len() == 1 && rec.get(0).is_some_and(|c| c.is_empty()));
        if !blank {
            return Ok(true);
        }
    }
    Ok(false)
}

/// Hands every data row after the header to `each` ([`next_record`]); the first error
/// ends the loop.
pub(crate) fn for_each_record(
    path: &Path,
    rdr: &mut impl Records,
    rec: &mut ByteRecord,
    mut each: impl FnMut(&ByteRecord) -> DataResult<()>,
) -> DataResult<()> {
    while next_record(path, rdr, rec)? {
        each(rec)?;
    }
    Ok(())
}

/// True when the header line (comma-separated) has every one of `names`, in any case.
pub(crate) fn header_has(line: &[u8], names: &[&str]) -> bool {
    let l = String::from_utf8_lossy(line);
    let cols: Vec<&str> = l.split(',').map(str::trim).collect();
    names
        .iter()
        .all(|n| cols.iter().any(|c| c.eq_ignore_ascii_case(n)))
}

/// Turns a csv crate error into ours (its position, when it has one).
pub(crate) fn csv_error(path: &Path, e: csv::Error) -> DataError {
    let line = e.position().map(|p| p.line());
    let msg = match e.kind() {
        csv::ErrorKind::Io(io) => io.to_string(),
        _ => e.to_string(),
    };
    DataError::new(
        path,
        Location {
            line,
            ..Location::default()
        },
        msg,
    )
}

/// The header row, lower-cased, with lookups by any of several names.
#[derive(Debug)]
pub(crate) struct Header {
    pub names: Vec<String>,
}

impl Header {
    pub fn new(rec: &ByteRecord) -> Self {
        Header {
            names: rec
                .iter()
                .map(|c| String::from_utf8_lossy(c).trim().to_ascii_lowercase())
                .collect(),
        }
    }

    /// Index of the first column named any of `names` (case-insensitive).
    pub fn find(&self, names: &[&str]) -> Option<usize> {
        names
            .iter()
            .find_map(|n| self.names.iter().position(|h| h.eq_ignore_ascii_case(n)))
    }

    /// The header for a message: at most 20 names, each cut to 40 characters (a
    /// "header" may be a 200 MB line without a newline).
    fn listed(&self) -> String {
        let mut names: Vec<String> = self
            .names
            .iter()
            .take(20)
            .map(|n| format!("`{}`", truncate(n)))
            .collect();
        if self.names.len() > 20 {
            names.push(format!("... ({} columns)", self.names.len()));
        }
        names.join(", ")
    }

    /// Like [`Header::find`], failing with an error that lists the header.
    pub fn require(&self, path: &Path, what: &str, names: &[&str]) -> DataResult<usize> {
        self.find(names).ok_or_else(|| {
            DataError::new(
                path,
                Location::line(1),
                format!(
                    "no {what} column: expected one named {}; the header has {}",
                    names
                        .iter()
                        .map(|n| format!("`{n}`"))
                        .collect::<Vec<_>>()
                        .join(" or "),
                    self.listed()
                ),
            )
        })
    }
}

/// Cells of one record, with the names used in errors.
pub(crate) struct Cells<'a> {
    pub path: &'a Path,
    pub rec: &'a ByteRecord,
    pub line: u64,
    pub names: &'a [String],
}

impl<'a> Cells<'a> {
    pub fn new(path: &'a Path, rec: &'a ByteRecord, names: &'a [String]) -> Self {
        let line = rec.position().map_or(0, |p| p.line());
        Cells {
            path,
            rec,
            line,
            names,
        }
    }

    fn name(&self, i: usize) -> String {
        self.names.get(i).map(|n| truncate(n)).unwrap_or_default()
    }

    pub fn err(&self, i: usize, msg: impl Into<String>) -> DataError {
        DataError::new(
            self.path,
            Location::cell(self.line, i + 1, self.name(i)),
            msg,
        )
    }

    /// Fails unless the row has at least `n` fields (the columns the reader uses) and
    /// no more than the header names: a longer row is misaligned or two rows run together.
    pub fn expect_len(&self, n: usize) -> DataResult<()> {
        let found = self.rec.len();
        if !self.names.is_empty() && found > self.names.len() {
            return Err(DataError::new(
                self.path,
                Location::cell(self.line, self.names.len() + 1, ""),
                format!(
                    "the row has {found} fields, more than the {} columns of the header",
                    self.names.len()
                ),
            ));
        }
        if found < n {
            return Err(DataError::new(
                self.path,
                Location::cell(self.line, found + 1, self.name(found)),
                format!("the row has {found} fields, expected {n}"),
            ));
        }
        Ok(())
    }

    pub fn bytes(&self, i: usize) -> DataResult<&'a [u8]> {
        self.rec.get(i).ok_or_else(|| {
            self.err(
                i,
                format!(
                    "the row has {} fields, column {} is missing",
                    self.rec.len(),
                    i + 1
                ),
            )
        })
    }

    pub fn str(&self, i: usize) -> DataResult<&'a str> {
        let b = self.bytes(i)?;
        std::str::from_utf8(b).map_err(|_| self.err(i, "not valid UTF-8"))
    }

    /// A non-empty identifier (valid UTF-8, as every cell a reader uses).
    pub fn id(&self, i: usize) -> DataResult<&'a [u8]> {
        let b = self.str(i)?.as_bytes();
        if b.is_empty() {
            return Err(self.err(i, "empty id"));
        }
        check_id(b).map_err(|m| self.err(i, m))?;
        Ok(b)
    }

    /// A finite number (times, frame numbers).
    pub fn finite(&self, i: usize) -> DataResult<f64> {
        let s = self.str(i)?;
        if s.is_empty() {
            return Err(self.err(i, "empty value, expected a number"));
        }
        match parse_f64(s) {
            Some(v) if v.is_finite() => Ok(v),
            Some(v) => Err(self.err(i, format!("expected a finite number, found {v}"))),
            None => Err(self.err(i, format!("not a number: `{}`", truncate(s)))),
        }
    }

    /// A coordinate: NaN, infinities and empty cells are missing (returned as NaN); a
    /// finite value beyond [`MAX_COORD`] is an error (a malformed row).
    pub fn coord(&self, i: usize) -> DataResult<f64> {
        let s = self.str(i)?;
        if s.is_empty() {
            return Ok(f64::NAN);
        }
        let v =
            parse_f64(s).ok_or_else(|| self.err(i, format!("not a number: `{}`", truncate(s))))?;
        check_coord(v).map_err(|m| self.err(i, m))
    }

    /// An integer (possibly written as `3.0`), or `None` for an empty cell.
    pub fn opt_int(&self, i: usize) -> DataResult<Option<i64>> {
        let s = self.str(i)?;
        if s.is_empty() {
            return Ok(None);
        }
        if let Ok(v) = s.parse::<i64>() {
            return Ok(Some(v));
        }
        match parse_f64(s) {
            Some(v) if v.is_finite() && v.fract() == 0.0 && v.abs() < 9.0e15 => Ok(Some(v as i64)),
            _ => Err(self.err(i, format!("expected an integer, found `{}`", truncate(s)))),
        }
    }
}

/// `v` unless it is a finite number too large to be a coordinate (NaN and infinities
/// pass: they mean "missing").
pub(crate) fn check_coord(v: f64) -> Result<f64, String> {
    if v.is_finite() && v.abs() > MAX_COORD {
        Err(format!(
            "{v:e} is out of range for a coordinate (more than {MAX_COORD:e} from the origin)"
        ))
    } else {
        Ok(v)
    }
}

/// Parses a decimal number; accepts `nan`, `inf` in any case.
pub(crate) fn parse_f64(s: &str) -> Option<f64> {
    s.parse::<f64>().ok()
}

/// The longest track id a reader takes, in bytes. Real ids are short; a longer one is
/// a damaged file, and would be copied into every scene, row id and output line.
pub const MAX_ID_BYTES: usize = 256;

/// Refuses an id longer than [`MAX_ID_BYTES`] (every reader's ids pass here).
pub(crate) fn check_id(id: &[u8]) -> Result<(), String> {
    if id.len() <= MAX_ID_BYTES {
        return Ok(());
    }
    Err(format!(
        "an id of {} bytes (`{}`): ids are at most {MAX_ID_BYTES} bytes",
        id.len(),
        truncate(&String::from_utf8_lossy(&id[..id.len().min(160)]))
    ))
}

pub(crate) fn truncate(s: &str) -> String {
    if s.chars().count() > 40 {
        format!("{}...", s.chars().take(40).collect::<String>())
    } else {
        s.to_string()
    }
}

/// The first line of `bytes` (without BOM and line ending), at most 64 KiB.
pub(crate) fn first_line(bytes: &[u8]) -> &[u8] {
    let b = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let b = &b[..b.len().min(65536)];
    let end = b.iter().position(|&c| c == b'\n').unwrap_or(b.len());
    let line = &b[..end];
    line.strip_suffix(b"\r").unwrap_or(line)
}
