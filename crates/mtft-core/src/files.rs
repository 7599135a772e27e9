//! Opening input files. Every reader goes through here, so that a FIFO, a socket or a
//! device given (or found in a folder) as input is refused by name instead of blocking
//! on open or being read without end (`/dev/zero`), and a regular file is read no
//! further than the size it had when opened.

use std::fs::{File, Metadata};
use std::io::{self, Read};
use std::path::Path;

/// What a non-regular file is, for messages.
fn kind(meta: &Metadata) -> &'static str {
    let ft = meta.file_type();
    if ft.is_dir() {
        return "a folder";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if ft.is_fifo() {
            return "a FIFO";
        } else if ft.is_socket() {
            return "a socket";
        } else if ft.is_char_device() {
            return "a character device";
        } else if ft.is_block_device() {
            return "a block device";
        }
    }
    "a special file"
}

/// The error for a path that exists but is not a regular file.
fn not_regular(meta: &Metadata) -> io::Error {
    let what = kind(meta);
    let kind = if meta.is_dir() {
        io::ErrorKind::IsADirectory
    } else {
        io::ErrorKind::InvalidInput
    };
    io::Error::new(
        kind,
        format!("{what}, not a regular file: only regular files are read"),
    )
}

/// Whether `path` (after symbolic links) is a regular file; the error says what it is.
pub fn check_regular(path: &Path) -> io::Result<Metadata> {
    let meta = std::fs::metadata(path)?;
    if meta.is_file() {
        Ok(meta)
    } else {
        Err(not_regular(&meta))
    }
}

/// Opens a regular file for reading. The type is checked before opening (opening a
/// FIFO blocks until a writer appears) and again on the open file (the path may have
/// been replaced in between).
pub fn open_regular(path: &Path) -> io::Result<(File, u64)> {
    check_regular(path)?;
    let f = File::open(path)?;
    let meta = f.metadata()?;
    if !meta.is_file() {
        return Err(not_regular(&meta));
    }
    Ok((f, meta.len()))
}

/// A regular file's bytes, at most as many as its size when opened.
pub fn read_regular(path: &Path) -> io::Result<Vec<u8>> {
    let (f, len) = open_regular(path)?;
    let mut bytes = Vec::new();
    bytes
        .try_reserve_exact(usize::try_from(len).unwrap_or(usize::MAX))
        .map_err(|_| {
            io::Error::new(
                io::ErrorKind::OutOfMemory,
                format!("{len} bytes do not fit in memory"),
            )
        })?;
    f.take(len).read_to_end(&mut bytes)?;
    Ok(bytes)
}

/// At most the first `n` bytes of a regular file (fewer when it is shorter).
pub fn read_head(path: &Path, n: u64) -> io::Result<Vec<u8>> {
    let (f, len) = open_regular(path)?;
    let mut head = Vec::new();
    f.take(n.min(len)).read_to_end(&mut head)?;
    Ok(head)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_and_folders_are_refused_and_regular_files_read() {
        let e = read_regular(Path::new("/dev/zero")).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::InvalidInput);
        assert!(e.to_string().contains("a character device"), "{e}");
        let e = read_regular(Path::new("/")).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::IsADirectory);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.csv");
        std::fs::write(&p, b"abc").unwrap();
        assert_eq!(read_regular(&p).unwrap(), b"abc");
        assert_eq!(read_head(&p, 2).unwrap(), b"ab");
    }
}
