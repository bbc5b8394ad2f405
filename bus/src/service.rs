//! The iceoryx2 service flavour used by every nanotrack process: [`RtIpc`].
//!
//! # Why not `iceoryx2::service::ipc::Service`?
//!
//! In iceoryx2 0.10.0 every `Publisher::loan_uninit()` (and therefore `loan()` and
//! `send_copy()`, and the same for `Client`/`ActiveRequest` loans) ends in
//! `ChunkMutSharedState::new()` (`iceoryx2-0.10.0/src/port/details/chunk_mut_shared_state.rs`,
//! line 102), which wraps a small bookkeeping struct in `Service::ArcThreadSafetyPolicy::new()`.
//! For `ipc::Service` that policy is `SingleThreaded`, whose `new()` is `Rc::new(value)`
//! (`iceoryx2-cal-0.10.0/src/arc_sync_policy/single_threaded.rs`, line 69): one heap
//! allocation of ~48 bytes per loan, freed again when the sample is sent or dropped.
//! (`ipc_threadsafe::Service` uses `MutexProtected`, which does `Arc::new(MutexHandle::new())`
//! at `mutex_protected.rs` line 84: the same problem.) The upstream `main` branch still does
//! this.
//!
//! [`RtIpc`] is `ipc::Service` with exactly the same communication concepts (same shared
//! memory, same files, same naming, so it interoperates with `ipc::Service` processes and
//! tools), but with [`RecyclingRc`] as its thread-safety policy: a single-threaded reference
//! count like `Rc`, whose memory block is kept in a small per-thread cache when the last
//! reference is dropped and handed out again for the next `new()` of the same layout. After the
//! first loan (start-up / warm-up) a publish loop therefore makes no heap allocation at all.
//!
//! The cost is that `RtIpc` implements a `#[doc(hidden)]` iceoryx2 trait
//! (`service::internal::ServiceInternal`), which is why `iceoryx2-cal` and
//! `iceoryx2-bb-elementary-traits` are pinned with `=0.10.0` in the workspace.

use core::alloc::Layout;
use core::cell::{Cell, RefCell};
use core::fmt::Debug;
use core::marker::PhantomData;
use core::ops::Deref;
use core::ptr::NonNull;

use iceoryx2::prelude::ZeroCopySend;
use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
use iceoryx2_cal::arc_sync_policy::{ArcSyncPolicy, ArcSyncPolicyCreationError, LockGuard};
use iceoryx2_cal::shm_allocator::bump_allocator::BumpAllocator;
use iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator;
use iceoryx2_cal::{
    bag, dynamic_storage, event, hash, monitoring, reactor, resizable_shared_memory, serialize,
    shared_memory, static_storage, zero_copy_connection,
};

/// `ipc::Service` with an allocation-recycling thread-safety policy ([`RecyclingRc`]).
///
/// Ports created from it are, like those of `ipc::Service`, neither `Send` nor `Sync`: create
/// them on the thread that uses them (the real-time thread creates its own [`crate::Bus`]).
#[derive(Debug, Clone)]
pub struct RtIpc {}

impl iceoryx2::service::Service for RtIpc {
    type StaticStorage = static_storage::recommended::Ipc;
    type ConfigSerializer = serialize::recommended::Recommended;
    type PersistentDynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::PersistentIpc<T>;
    type Bag = bag::recommended::Recommended;
    type DynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<T>;
    type ServiceNameHasher = hash::recommended::Recommended;
    type SharedMemory = shared_memory::recommended::Ipc<PoolAllocator>;
    type ResizableSharedMemory = resizable_shared_memory::recommended::Ipc<PoolAllocator>;
    type Connection = zero_copy_connection::recommended::Ipc;
    type Event = event::recommended::Ipc;
    type Monitoring = monitoring::recommended::Ipc;
    type Reactor = reactor::recommended::Ipc;
    type ArcThreadSafetyPolicy<T: Send + Debug + Abandonable> = RecyclingRc<T>;
    type BlackboardMgmt<KeyType: Send + Sync + Debug + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<KeyType>;
    type BlackboardPayload = shared_memory::recommended::Ipc<BumpAllocator>;
    type UniqueId = iceoryx2::unique_id_generator::unique_system_id::UniqueSystemId;
}

impl iceoryx2::service::internal::ServiceInternal<RtIpc> for RtIpc {}

#[repr(C)]
struct RcBox<T> {
    strong: Cell<usize>,
    value: T,
}

/// A single-threaded reference-counted pointer (semantically `Rc<T>`) whose memory block is
/// recycled through a per-thread cache instead of being returned to the global allocator.
///
/// * Not `Send`, not `Sync` (like `Rc`): all clones live on one thread.
/// * A block is only ever reused for exactly the same [`Layout`] it was allocated with, and
///   it is released with that layout, so handing blocks between the cache and the global
///   allocator is sound; if the cache is full, unavailable (thread teardown) or re-entered,
///   the block simply goes back to the global allocator.
pub struct RecyclingRc<T: Send + Debug + Abandonable> {
    ptr: NonNull<RcBox<T>>,
    _owns: PhantomData<RcBox<T>>,
    _not_send_sync: PhantomData<*const ()>,
}

impl<T: Send + Debug + Abandonable> RecyclingRc<T> {
    const LAYOUT: Layout = Layout::new::<RcBox<T>>();

    fn inner(&self) -> &RcBox<T> {
        // SAFETY: `ptr` points to an initialised RcBox for as long as a RecyclingRc exists.
        unsafe { self.ptr.as_ref() }
    }
}

impl<T: Send + Debug + Abandonable> Clone for RecyclingRc<T> {
    fn clone(&self) -> Self {
        let strong = &self.inner().strong;
        match strong.get().checked_add(1) {
            Some(n) => strong.set(n),
            None => std::process::abort(),
        }
        Self {
            ptr: self.ptr,
            _owns: PhantomData,
            _not_send_sync: PhantomData,
        }
    }
}

impl<T: Send + Debug + Abandonable> Drop for RecyclingRc<T> {
    fn drop(&mut self) {
        let strong = &self.inner().strong;
        let remaining = strong.get() - 1;
        strong.set(remaining);
        if remaining == 0 {
            // SAFETY: this was the last reference; the value is dropped exactly once and the
            // block (allocated with Self::LAYOUT) is released exactly once afterwards.
            unsafe {
                core::ptr::drop_in_place(&raw mut (*self.ptr.as_ptr()).value);
                block_cache::release(self.ptr.cast::<u8>(), Self::LAYOUT);
            }
        }
    }
}

impl<T: Send + Debug + Abandonable> Debug for RecyclingRc<T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("RecyclingRc")
            .field("strong", &self.inner().strong.get())
            .field("value", &self.inner().value)
            .finish()
    }
}

impl<T: Send + Debug + Abandonable> Abandonable for RecyclingRc<T> {
    unsafe fn abandon_in_place(this: NonNull<Self>) {
        // Mirrors iceoryx2's SingleThreaded policy: the last owner abandons the value (and
        // leaks its block), any other owner just gives up its reference.
        let ptr = unsafe { this.as_ref() }.ptr;
        if unsafe { ptr.as_ref() }.strong.get() == 1 {
            unsafe { T::abandon_in_place(NonNull::new_unchecked(&raw mut (*ptr.as_ptr()).value)) };
        } else {
            unsafe { core::ptr::drop_in_place(this.as_ptr()) };
        }
    }
}

/// Guard returned by [`RecyclingRc::lock`]: a plain shared borrow.
#[derive(Debug)]
pub struct RecyclingGuard<'parent, T> {
    value: &'parent T,
}

impl<T> Deref for RecyclingGuard<'_, T> {
    type Target = T;
    fn deref(&self) -> &T {
        self.value
    }
}

impl<'parent, T: Send + Debug + Abandonable> LockGuard<'parent, T> for RecyclingGuard<'parent, T> {}

impl<T: Send + Debug + Abandonable> ArcSyncPolicy<T> for RecyclingRc<T> {
    type LockGuard<'parent>
        = RecyclingGuard<'parent, T>
    where
        Self: 'parent,
        T: 'parent;

    fn new(value: T) -> Result<Self, ArcSyncPolicyCreationError> {
        let raw = match block_cache::acquire(Self::LAYOUT) {
            Some(block) => block.as_ptr(),
            // SAFETY: the layout has a non-zero size (it contains a usize).
            None => unsafe { std::alloc::alloc(Self::LAYOUT) },
        };
        let Some(ptr) = NonNull::new(raw.cast::<RcBox<T>>()) else {
            return Err(ArcSyncPolicyCreationError::InsufficientResources);
        };
        // SAFETY: the block is valid for writes of RcBox<T> (size and alignment match).
        unsafe {
            ptr.as_ptr().write(RcBox {
                strong: Cell::new(1),
                value,
            })
        };
        Ok(Self {
            ptr,
            _owns: PhantomData,
            _not_send_sync: PhantomData,
        })
    }

    fn lock(&self) -> Self::LockGuard<'_> {
        RecyclingGuard {
            value: &self.inner().value,
        }
    }
}

/// Number of memory blocks currently parked in the calling thread's recycling cache
/// (diagnostics and tests).
pub fn recycled_blocks_on_this_thread() -> usize {
    block_cache::len()
}

mod block_cache {
    use super::*;

    /// Blocks kept per thread. A publishing loop needs one block per sample in flight, a
    /// handful at most; the rest goes back to the global allocator.
    const SLOTS: usize = 64;

    struct Cache {
        len: usize,
        blocks: [(Layout, *mut u8); SLOTS],
    }

    impl Drop for Cache {
        fn drop(&mut self) {
            for &(layout, ptr) in &self.blocks[..self.len] {
                // SAFETY: every parked block was allocated by the global allocator with `layout`.
                unsafe { std::alloc::dealloc(ptr, layout) };
            }
            self.len = 0;
        }
    }

    thread_local! {
        static CACHE: RefCell<Cache> = const {
            RefCell::new(Cache { len: 0, blocks: [(Layout::new::<u8>(), core::ptr::null_mut()); SLOTS] })
        };
    }

    pub(super) fn acquire(layout: Layout) -> Option<NonNull<u8>> {
        CACHE
            .try_with(|cache| {
                let mut cache = cache.try_borrow_mut().ok()?;
                let len = cache.len;
                let idx = (0..len).rev().find(|&i| cache.blocks[i].0 == layout)?;
                let block = cache.blocks[idx].1;
                cache.blocks[idx] = cache.blocks[len - 1];
                cache.len = len - 1;
                NonNull::new(block)
            })
            .ok()
            .flatten()
    }

    /// # Safety
    /// `block` must have been allocated by the global allocator with `layout` and must not be
    /// used by the caller afterwards.
    pub(super) unsafe fn release(block: NonNull<u8>, layout: Layout) {
        let parked = CACHE
            .try_with(|cache| {
                let Ok(mut cache) = cache.try_borrow_mut() else {
                    return false;
                };
                if cache.len == SLOTS {
                    return false;
                }
                let len = cache.len;
                cache.blocks[len] = (layout, block.as_ptr());
                cache.len = len + 1;
                true
            })
            .unwrap_or(false);
        if !parked {
            // SAFETY: guaranteed by the caller.
            unsafe { std::alloc::dealloc(block.as_ptr(), layout) };
        }
    }

    pub(super) fn len() -> usize {
        CACHE
            .try_with(|c| c.try_borrow().map(|c| c.len).unwrap_or(0))
            .unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug)]
    struct Probe<'a>(&'a Cell<u32>, u64);
    impl Drop for Probe<'_> {
        fn drop(&mut self) {
            self.0.set(self.0.get() + 1);
        }
    }
    impl Abandonable for Probe<'_> {
        unsafe fn abandon_in_place(_this: NonNull<Self>) {}
    }
    // SAFETY (test only): the probe never leaves the test thread.
    unsafe impl Send for Probe<'_> {}

    #[test]
    fn drops_value_once_and_recycles_block() {
        let drops = Cell::new(0);
        let before = recycled_blocks_on_this_thread();
        let a = RecyclingRc::new(Probe(&drops, 7)).unwrap();
        let b = a.clone();
        assert_eq!(b.lock().1, 7);
        drop(a);
        assert_eq!(drops.get(), 0);
        drop(b);
        assert_eq!(drops.get(), 1);
        assert_eq!(recycled_blocks_on_this_thread(), before + 1);
        let c = RecyclingRc::new(Probe(&drops, 9)).unwrap();
        assert_eq!(recycled_blocks_on_this_thread(), before);
        assert_eq!(c.lock().1, 9);
        drop(c);
        assert_eq!(drops.get(), 2);
    }

    #[test]
    fn cache_is_bounded() {
        let drops = Cell::new(0);
        let many: Vec<_> = (0..200)
            .map(|i| RecyclingRc::new(Probe(&drops, i)).unwrap())
            .collect();
        drop(many);
        assert_eq!(drops.get(), 200);
        assert!(recycled_blocks_on_this_thread() <= 64);
    }
}
