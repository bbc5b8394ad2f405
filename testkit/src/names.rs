//! Names no other test, test binary or run uses.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, Ordering};

/// An instance name no other test (or run) uses: `t<tag><pid>x<n>`, so that parallel tests
/// and parallel test binaries never share services. Panics if it is longer than an
/// instance name may be ([`bus::names::MAX_INSTANCE_LEN`]): cutting it could make two equal.
pub fn unique_instance(tag: &str) -> String {
    let name = unique(tag);
    assert!(
        name.len() <= bus::names::MAX_INSTANCE_LEN,
        "instance name {name} is longer than {} bytes: use a shorter tag",
        bus::names::MAX_INSTANCE_LEN
    );
    name
}

/// `t<tag><pid>x<n>`, `n` counting the calls of this process.
fn unique(tag: &str) -> String {
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    format!(
        "t{tag}{}x{}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    )
}

/// A fresh temporary directory for one test, named as [`unique_instance`] names.
pub fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(unique(tag));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}
