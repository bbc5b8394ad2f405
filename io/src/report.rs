//! One-time reports from inside the loop, without heap allocation.
//!
//! `eprintln!` on the unbuffered stderr issues one `write(2)` per formatted
//! piece; [`report`] formats the whole line into a fixed stack buffer and
//! writes it with a single `write_all`. Formatting integers, floats and `&str`
//! with `core::fmt` does not allocate, so a report made between two ticks costs
//! a syscall (a few µs) but no allocation. Reports are made only on state
//! changes (entering / leaving the safe state, the first refused command), never
//! per sample.

use std::fmt::{self, Write as _};
use std::io::Write as _;

/// Capacity of one report line; longer lines are truncated (and end in `...`).
pub const LINE_CAPACITY: usize = 256;

/// A fixed-capacity, stack-allocated text buffer.
#[derive(Debug)]
pub struct StackLine {
    buf: [u8; LINE_CAPACITY],
    len: usize,
    truncated: bool,
}

impl Default for StackLine {
    fn default() -> Self {
        Self::new()
    }
}

impl StackLine {
    /// An empty line.
    pub const fn new() -> Self {
        Self {
            buf: [0; LINE_CAPACITY],
            len: 0,
            truncated: false,
        }
    }

    /// The text so far (always valid UTF-8: truncation happens on char boundaries).
    pub fn as_str(&self) -> &str {
        std::str::from_utf8(&self.buf[..self.len]).unwrap_or("")
    }

    /// Whether something did not fit.
    pub fn truncated(&self) -> bool {
        self.truncated
    }
}

impl fmt::Write for StackLine {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        // Keep 4 bytes for "...\n".
        let room = LINE_CAPACITY - 4 - self.len;
        let mut n = s.len().min(room);
        while !s.is_char_boundary(n) {
            n -= 1;
        }
        self.buf[self.len..self.len + n].copy_from_slice(&s.as_bytes()[..n]);
        self.len += n;
        if n < s.len() {
            self.truncated = true;
        }
        Ok(())
    }
}

/// The program name the reports start with (set once at start-up by
/// [`set_program_name`]; `plant-sim` if never set).
static PROGRAM: std::sync::OnceLock<&'static str> = std::sync::OnceLock::new();

/// Names the I/O process in its reports (`io-replay`, a hardware driver...).
/// Call it once before the loop; later calls are ignored.
pub fn set_program_name(name: &'static str) {
    let _ = PROGRAM.set(name);
}

/// The program name of the reports.
pub fn program_name() -> &'static str {
    PROGRAM.get().copied().unwrap_or("plant-sim")
}

/// Writes `<program>: <args>\n` to stderr with one `write_all`, no allocation.
pub fn report(args: fmt::Arguments<'_>) {
    let mut line = StackLine::new();
    let _ = line.write_str(program_name());
    let _ = line.write_str(": ");
    let _ = line.write_fmt(args);
    if line.truncated {
        line.buf[line.len..line.len + 3].copy_from_slice(b"...");
        line.len += 3;
    }
    line.buf[line.len] = b'\n';
    line.len += 1;
    let _ = std::io::stderr().write_all(&line.buf[..line.len]);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_and_truncates() {
        let mut l = StackLine::new();
        write!(l, "seq {} current {:.3} A", 42, 1.5).unwrap();
        assert_eq!(l.as_str(), "seq 42 current 1.500 A");
        let mut l = StackLine::new();
        let long = "é".repeat(400);
        l.write_str(&long).unwrap();
        assert!(l.truncated());
        assert!(l.as_str().len() <= LINE_CAPACITY - 4);
        assert!(l.as_str().chars().all(|c| c == 'é'));
    }
}
