//! The counting allocator counts what this thread allocates, and only that.

use testkit::alloc::{CountingAllocator, count_allocations, start_counting, stop_counting};

#[global_allocator]
static A: CountingAllocator = CountingAllocator::new();

#[test]
fn vec_push_is_counted() {
    start_counting();
    let mut v: Vec<u64> = Vec::new();
    for i in 0..100 {
        v.push(i);
    }
    drop(v);
    let s = stop_counting();
    assert!(s.allocations >= 1, "{s:?}");
    assert!(s.deallocations >= 1, "{s:?}");
    assert!(s.bytes >= 100 * 8, "{s:?}");

    let (_, s) = count_allocations(|| Box::new(42u32));
    assert_eq!(s.allocations, 1);
    assert_eq!(s.bytes, 4);
}

#[test]
fn counting_is_per_thread() {
    start_counting();
    std::thread::spawn(|| {
        let v: Vec<u8> = Vec::with_capacity(1 << 20);
        drop(v);
    })
    .join()
    .unwrap();
    let s = stop_counting();
    // The spawn itself allocates on this thread (thread handle), but the 1 MiB
    // buffer was allocated on the other thread and must not be counted here.
    assert!(s.bytes < 1 << 20, "{s:?}");
}
