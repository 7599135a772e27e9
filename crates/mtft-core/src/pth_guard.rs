//! Checks a PyTorch checkpoint before candle's reader sees it.
//!
//! candle builds the pickle of `data.pkl` into a tree of objects and then drops, compares
//! and prints it by recursion, and allocates each tensor from the shape the pickle
//! claims before reading its bytes. A forged file could so overflow the stack (a million
//! nested tuples), multiply memory through memo references, or claim a terabyte tensor.
//! Here the same opcodes are walked without building anything: only each stack entry's
//! nesting depth and size (in objects, counting what memo references would copy) are
//! kept, and every length field is checked against the bytes that remain. Then the
//! tensors' claimed sizes are checked against the archive's entries.
//!
//! candle also indexes the tuples of a tensor's rebuild call without checking their
//! length; [`quietly`] runs its reader so that such a panic is an error instead.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read};
use std::path::Path;

/// Deepest object nesting accepted (a state dict nests about 6 deep).
pub const MAX_DEPTH: u32 = 200;

/// Most objects the pickle may build, memo copies included (a model's state dict has
/// some ten per tensor).
pub const MAX_OBJECTS: u64 = 4_000_000;

#[derive(Clone, Copy, PartialEq)]
enum Entry {
    Mark,
    Obj { depth: u32, size: u64 },
}

struct Walk {
    stack: Vec<Entry>,
    memo: HashMap<u32, Entry>,
    built: u64,
}

/// Where a walk stopped: the pickle is refused, or it has a shape this walk does not
/// follow (candle then reports it as it would have).
enum Stop {
    Refuse(String),
    Unfollowed,
}

impl Walk {
    fn pop(&mut self) -> Result<(u32, u64), Stop> {
        match self.stack.pop() {
            Some(Entry::Obj { depth, size }) => Ok((depth, size)),
            _ => Err(Stop::Unfollowed),
        }
    }

    fn pop_to_mark(&mut self) -> Result<(u32, u64), Stop> {
        let at = self
            .stack
            .iter()
            .rposition(|e| *e == Entry::Mark)
            .ok_or(Stop::Unfollowed)?;
        let items = self.stack.split_off(at + 1);
        self.stack.pop();
        Ok(items.iter().fold((0, 0), |(d, s), e| match e {
            Entry::Obj { depth, size } => (d.max(*depth), s.saturating_add(*size)),
            Entry::Mark => (d, s),
        }))
    }

    /// Pushes a new container of children `(depth, size)` (moved into it, not copied).
    fn push(&mut self, (depth, size): (u32, u64)) -> Result<(), Stop> {
        self.push_entry(depth.saturating_add(1), size.saturating_add(1), 1)
    }

    /// Pushes an entry; `new`: the objects it adds to what candle holds.
    fn push_entry(&mut self, depth: u32, size: u64, new: u64) -> Result<(), Stop> {
        self.count(new)?;
        if depth > MAX_DEPTH {
            return Err(Stop::Refuse(format!(
                "data.pkl nests objects more than {MAX_DEPTH} deep"
            )));
        }
        self.stack.push(Entry::Obj { depth, size });
        Ok(())
    }

    fn count(&mut self, new: u64) -> Result<(), Stop> {
        self.built = self.built.saturating_add(new);
        if self.built > MAX_OBJECTS {
            return Err(Stop::Refuse(format!(
                "data.pkl builds more than {MAX_OBJECTS} objects (memo references copy them)"
            )));
        }
        Ok(())
    }

    /// Moves children `(depth, size)` into the container on top (append, set item).
    fn extend_last(&mut self, (d, s): (u32, u64)) -> Result<(), Stop> {
        let Some(Entry::Obj { depth, size }) = self.stack.pop() else {
            return Err(Stop::Unfollowed);
        };
        self.push_entry(depth.max(d.saturating_add(1)), size.saturating_add(s), 0)
    }
}

fn skip<R: Read>(r: &mut R, n: u64, what: &str) -> Result<(), Stop> {
    let got = std::io::copy(&mut r.by_ref().take(n), &mut std::io::sink())
        .map_err(|_| Stop::Unfollowed)?;
    if got < n {
        return Err(Stop::Refuse(format!(
            "data.pkl: {what} claims {n} bytes, only {got} remain"
        )));
    }
    Ok(())
}

fn byte<R: Read>(r: &mut R) -> Result<u8, Stop> {
    let mut b = [0u8; 1];
    r.read_exact(&mut b).map_err(|_| Stop::Unfollowed)?;
    Ok(b[0])
}

fn u32_le<R: Read>(r: &mut R) -> Result<u32, Stop> {
    let mut b = [0u8; 4];
    r.read_exact(&mut b).map_err(|_| Stop::Unfollowed)?;
    Ok(u32::from_le_bytes(b))
}

/// Walks one pickle stream, mirroring candle's opcodes (`candle_core::pickle`).
fn walk<R: BufRead>(r: &mut R) -> Result<(), Stop> {
    let mut w = Walk {
        stack: Vec::new(),
        memo: HashMap::new(),
        built: 0,
    };
    loop {
        match byte(r)? {
            b'.' => return Ok(()),
            0x80 => skip(r, 1, "PROTO")?,
            b'c' => {
                for _ in 0..2 {
                    let mut line = Vec::new();
                    r.by_ref()
                        .take(1 << 16)
                        .read_until(b'\n', &mut line)
                        .map_err(|_| Stop::Unfollowed)?;
                }
                w.push_entry(1, 1, 1)?;
            }
            b'N' | 0x88 | 0x89 | b')' | b'}' | b'd' | b']' => w.push_entry(1, 1, 1)?,
            // BININT1, BININT2, BININT, BINFLOAT and LONG1 (its length byte first).
            op @ (b'K' | b'M' | b'J' | b'G' | 0x8a) => {
                let n = match op {
                    b'K' => 1,
                    b'M' => 2,
                    b'J' => 4,
                    b'G' => 8,
                    _ => u64::from(byte(r)?),
                };
                skip(r, n, "a number")?;
                w.push_entry(1, 1, 1)?;
            }
            // candle allocates the claimed length before reading it.
            b'X' => {
                let n = u32_le(r)?;
                skip(r, u64::from(n), "a string")?;
                w.push_entry(1, 1, 1)?;
            }
            b'(' => {
                w.count(1)?;
                w.stack.push(Entry::Mark);
            }
            b't' => {
                let c = w.pop_to_mark()?;
                w.push(c)?;
            }
            0x85 | b'Q' => {
                let c = w.pop()?;
                w.push(c)?;
            }
            0x86 | b'R' | b'b' | 0x81 => {
                let (d2, s2) = w.pop()?;
                let (d1, s1) = w.pop()?;
                w.push((d1.max(d2), s1.saturating_add(s2)))?;
            }
            0x87 => {
                let (d3, s3) = w.pop()?;
                let (d2, s2) = w.pop()?;
                let (d1, s1) = w.pop()?;
                w.push((d1.max(d2).max(d3), s1.saturating_add(s2).saturating_add(s3)))?;
            }
            b'a' => {
                let c = w.pop()?;
                w.extend_last(c)?;
            }
            b'e' | b'u' => {
                let c = w.pop_to_mark()?;
                w.extend_last(c)?;
            }
            b's' => {
                let (dv, sv) = w.pop()?;
                let (dk, sk) = w.pop()?;
                w.extend_last((dk.max(dv), sk.saturating_add(sv)))?;
            }
            op @ (b'h' | b'j') => {
                let id = if op == b'h' {
                    u32::from(byte(r)?)
                } else {
                    u32_le(r)?
                };
                // A memo reference is a copy of the whole object.
                match w.memo.get(&id).copied() {
                    Some(Entry::Obj { depth, size }) => w.push_entry(depth, size, size)?,
                    _ => return Err(Stop::Unfollowed),
                }
            }
            op @ (b'q' | b'r') => {
                let id = if op == b'q' {
                    u32::from(byte(r)?)
                } else {
                    u32_le(r)?
                };
                let Some(&top @ Entry::Obj { size, .. }) = w.stack.last() else {
                    return Err(Stop::Unfollowed);
                };
                w.count(size)?;
                w.memo.insert(id, top);
            }
            _ => return Err(Stop::Unfollowed),
        }
    }
}

/// Refuses a `.pth` whose pickle nests too deep or builds too much, or whose tensors
/// claim more bytes than the archive holds; the error is the reason. A file this check
/// cannot follow is left to candle, whose own error then applies.
pub fn check(path: &Path) -> Result<(), String> {
    let Ok((file, file_len)) = crate::files::open_regular(path) else {
        return Ok(());
    };
    let Ok(mut zip) = zip::ZipArchive::new(BufReader::new(file)) else {
        return Ok(());
    };
    let mut sizes: HashMap<String, u64> = HashMap::new();
    let mut pickles = Vec::new();
    for i in 0..zip.len() {
        let Ok(entry) = zip.by_index(i) else { continue };
        let Ok(name) = entry.name().map(|n| n.into_owned()) else {
            continue;
        };
        sizes.insert(name.clone(), entry.size().min(file_len));
        if name.ends_with("data.pkl") {
            pickles.push(i);
        }
    }
    for i in pickles {
        let Ok(entry) = zip.by_index(i) else { continue };
        match walk(&mut BufReader::new(entry)) {
            Err(Stop::Refuse(reason)) => return Err(reason),
            Ok(()) | Err(Stop::Unfollowed) => {}
        }
    }
    // The tensors as weights::read_pth looks for them: at the top, or in a nested dict.
    let mut infos = Vec::new();
    for key in [None, Some("state_dict"), Some("model")] {
        match quietly(|| candle_core::pickle::read_pth_tensor_info(path, false, key)) {
            Ok(Ok(found)) => infos.extend(found),
            Ok(Err(_)) => {}
            Err(panic) => {
                return Err(format!(
                    "a tensor's rebuild arguments are malformed ({panic})"
                ))
            }
        }
    }
    for info in infos {
        let l = &info.layout;
        // The bytes from the tensor's offset to its last element, as candle reads them.
        let bytes = l
            .dims()
            .iter()
            .try_fold(info.dtype.size_in_bytes() as u64, |n, &d| {
                n.checked_mul(d as u64)
            })
            .and_then(|n| n.checked_add(l.start_offset() as u64));
        let have = sizes.get(&info.path).copied().unwrap_or(0);
        if bytes.is_none_or(|b| b > have) {
            return Err(format!(
                "tensor `{}` claims shape {:?} ({}), more than the {have} bytes its entry `{}` holds",
                info.name,
                l.dims(),
                bytes.map_or("more than 2^64 bytes".to_string(), |b| format!("{b} bytes")),
                info.path
            ));
        }
    }
    Ok(())
}

thread_local! {
    /// Set while [`quietly`] runs on this thread: its panics are caught, not printed.
    static QUIET: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` (candle's pickle reader), turning a panic into `Err` with its message. The
/// panic hook is wrapped once so that it stays silent for these panics only; every other
/// panic is reported by the hook in place before.
pub fn quietly<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !QUIET.with(|q| q.get()) {
                previous(info);
            }
        }));
    });
    let was = QUIET.with(|q| q.replace(true));
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    QUIET.with(|q| q.set(was));
    result.map_err(|payload| {
        payload
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "the reader failed".into())
    })
}
