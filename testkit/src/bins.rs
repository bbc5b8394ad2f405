//! The workspace and its built binaries, located, never built: a test that builds would
//! race the other test binaries for the target directory and measure a loaded machine.

use std::path::{Path, PathBuf};

/// The workspace root.
pub fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("testkit/ lives in the workspace")
        .to_path_buf()
}

/// The directory of the binaries under test: `NANOTRACK_BIN_DIR` when set (as run.sh
/// takes it), else `target/<profile>` of the running test executable
/// (`target/<profile>/deps/<test>`): `cargo test --release` tests the release binaries.
pub fn bin_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("NANOTRACK_BIN_DIR").filter(|d| !d.is_empty()) {
        return PathBuf::from(dir);
    }
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(Path::parent)
        .expect("the test executable lives in target/<profile>/deps")
        .to_path_buf()
}

/// The workspace binary `name` in [`bin_dir`]; panics, naming the build command, when it
/// is missing.
pub fn bin(name: &str) -> PathBuf {
    let path = bin_dir().join(name);
    assert!(
        path.exists(),
        "{} is missing: build the binaries first (./test.sh does: \
         cargo build --workspace --release --bins), or name their directory in NANOTRACK_BIN_DIR",
        path.display()
    );
    path
}
