//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod counting_alloc;

use std::sync::atomic::{AtomicU32, Ordering};

/// A unique instance name per call: `t<pid>x<n><tag>`, so that parallel tests and parallel
/// test binaries never share services.
pub fn unique_instance(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    let n = N.fetch_add(1, Ordering::Relaxed);
    let name = format!("t{}x{n}{tag}", std::process::id());
    name.chars().take(bus::names::MAX_INSTANCE_LEN).collect()
}
