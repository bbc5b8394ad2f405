//! A counting global allocator for the allocation tests.
//!
//! ```ignore
//! #[global_allocator]
//! static A: testkit::alloc::CountingAllocator = testkit::alloc::CountingAllocator::new();
//!
//! testkit::alloc::start_counting();
//! hot_path();
//! let stats = testkit::alloc::stop_counting();
//! assert_eq!(stats.allocations, 0);
//! ```
//!
//! Counting is per thread: `start_counting` / `stop_counting` only see
//! allocations made by the calling thread, so other test threads do not disturb
//! the count. The per-thread state is a `const`-initialised `thread_local!` of
//! `Cell`s without destructors, so accessing it never allocates or registers a
//! destructor (which would recurse into the allocator). Without the allocator
//! installed as `#[global_allocator]`, the counters stay at 0.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// Allocation counts of one counting window on one thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct AllocStats {
    /// `alloc`, `alloc_zeroed` and `realloc` calls.
    pub allocations: u64,
    /// `dealloc` and `realloc` calls (a realloc frees the old block).
    pub deallocations: u64,
    /// Bytes requested by allocations (for `realloc`, the new size).
    pub bytes: u64,
}

struct State {
    counting: Cell<bool>,
    allocations: Cell<u64>,
    deallocations: Cell<u64>,
    bytes: Cell<u64>,
}

thread_local! {
    static STATE: State = const {
        State {
            counting: Cell::new(false),
            allocations: Cell::new(0),
            deallocations: Cell::new(0),
            bytes: Cell::new(0),
        }
    };
}

#[inline]
fn note(alloc: bool, dealloc: bool, bytes: usize) {
    // try_with: never fails for a const, destructor-free TLS, but be safe during
    // thread teardown.
    let _ = STATE.try_with(|s| {
        if s.counting.get() {
            if alloc {
                s.allocations.set(s.allocations.get() + 1);
                s.bytes.set(s.bytes.get() + bytes as u64);
            }
            if dealloc {
                s.deallocations.set(s.deallocations.get() + 1);
            }
        }
    });
}

/// Starts (and resets) counting on the current thread.
pub fn start_counting() {
    STATE.with(|s| {
        s.allocations.set(0);
        s.deallocations.set(0);
        s.bytes.set(0);
        s.counting.set(true);
    });
}

/// Stops counting on the current thread and returns the counts since
/// [`start_counting`].
pub fn stop_counting() -> AllocStats {
    STATE.with(|s| {
        s.counting.set(false);
        AllocStats {
            allocations: s.allocations.get(),
            deallocations: s.deallocations.get(),
            bytes: s.bytes.get(),
        }
    })
}

/// Runs `f` with counting on and returns its result and the counts.
pub fn count_allocations<R>(f: impl FnOnce() -> R) -> (R, AllocStats) {
    start_counting();
    let r = f();
    (r, stop_counting())
}

/// [`System`] plus per-thread counting (see module docs).
#[derive(Debug, Default, Clone, Copy)]
pub struct CountingAllocator;

impl CountingAllocator {
    /// For `#[global_allocator] static A: CountingAllocator = CountingAllocator::new();`.
    pub const fn new() -> Self {
        CountingAllocator
    }
}

// SAFETY: every method forwards to `System` with the caller's arguments unchanged,
// so `System`'s guarantees (and the caller's obligations) carry over; the counting
// touches only thread-local `Cell`s and never allocates.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(true, false, layout.size());
        // SAFETY: forwarded unchanged; the caller upholds `GlobalAlloc::alloc`'s contract.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(true, false, layout.size());
        // SAFETY: forwarded unchanged; the caller upholds the contract.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note(false, true, 0);
        // SAFETY: `ptr` was allocated by `System` (via this allocator) with `layout`.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(true, true, new_size);
        // SAFETY: `ptr`/`layout` come from this allocator (i.e. `System`); forwarded.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}
