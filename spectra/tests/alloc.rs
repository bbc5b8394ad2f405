//! The streaming Welch accumulator allocates nothing per push or per PSD
//! read: a counting global allocator watches this (single-test) binary.

use spectra::{WelchAccumulator, WelchConfig, Window};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: forwards every call to the system allocator unchanged; it only
// counts the allocations made on the calling thread.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        // SAFETY: the caller's contract for `alloc` is passed on.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        // SAFETY: the caller's contract for `realloc` is passed on.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

fn allocations() -> u64 {
    ALLOCATIONS.with(Cell::get)
}

#[test]
fn pushing_and_reading_never_allocate() {
    let cfg = WelchConfig {
        fs_hz: 20_000.0,
        nperseg: 2000, // not a power of two: a mixed-radix plan
        noverlap: 1500,
        window: Window::Hann,
    };
    let mut acc = WelchAccumulator::new(cfg, 8).unwrap();
    let before = allocations();
    let mut segments = 0;
    let mut checksum = 0.0;
    for k in 0..60_000u32 {
        let x = (f64::from(k) * 0.013).sin() + 1e-3 * f64::from(k % 7);
        if acc.push(x) {
            segments += 1;
            checksum += acc.psd().unwrap()[10];
            checksum += acc.rms().unwrap();
        }
    }
    let after = allocations();
    assert_eq!(segments, (60_000 - 1500) / 500);
    assert!(checksum.is_finite());
    assert_eq!(after - before, 0, "allocations while streaming");
    // The counter does count: a snapshot copies the PSD.
    let snapshot = acc.snapshot().unwrap();
    assert!(allocations() > after);
    assert_eq!(snapshot.segments, 8);
}
