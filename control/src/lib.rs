//! Pure control mathematics for nanotrack.
#![forbid(unsafe_code)]
