//! A global allocator that keeps freed large blocks for reuse: [`LargeBlockCache`].
//!
//! A training step allocates and frees the same few dozen arrays of 10–100 MB every
//! iteration (`[3V, N]` values and gradients). The system allocator hands each one back to
//! the kernel on free and takes fresh pages on the next allocation, so every step pays a
//! page fault per 4 KiB touched: at the reference size that was half the step. This
//! allocator keeps freed blocks of at least [`MIN_BLOCK`] bytes, up to [`MAX_CACHED`] bytes
//! in all (evicting the oldest first), and gives one back to the next request of exactly
//! the same size and alignment.
//! Everything else goes straight to the system allocator.
//!
//! Binaries opt in with
//! `#[global_allocator] static ALLOC: facefit_autodiff::alloc::LargeBlockCache = LargeBlockCache;`.

#![allow(
    unsafe_code,
    reason = "a global allocator is an unsafe trait; each block is used under the same layout it was allocated with"
)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Smallest block kept on free, in bytes (128 KiB: glibc serves smaller ones from its heap
/// without page faults, and maps larger ones afresh).
pub const MIN_BLOCK: usize = 128 << 10;
/// Most bytes kept in all (2 GiB); blocks freed beyond it go back to the system.
pub const MAX_CACHED: usize = 2 << 30;
/// Most blocks kept.
const SLOTS: usize = 1024;
/// Most blocks evicted by one free (then the freed block itself goes to the system).
const EVICT: usize = 16;

#[derive(Clone, Copy)]
struct Slot {
    size: usize,
    align: usize,
    ptr: *mut u8,
}

struct Cache {
    slots: [Slot; SLOTS],
    len: usize,
    bytes: usize,
}

// SAFETY: the pointers are owned blocks that no one else references while cached.
unsafe impl Send for Cache {}

const EMPTY: Slot = Slot {
    size: 0,
    align: 0,
    ptr: std::ptr::null_mut(),
};

static CACHE: Mutex<Cache> = Mutex::new(Cache {
    slots: [EMPTY; SLOTS],
    len: 0,
    bytes: 0,
});

static HITS: AtomicUsize = AtomicUsize::new(0);
static MISSES: AtomicUsize = AtomicUsize::new(0);

/// The allocator (see the module docs). Zero-sized; use it as a `#[global_allocator]`.
#[derive(Clone, Copy, Debug, Default)]
pub struct LargeBlockCache;

impl LargeBlockCache {
    /// Takes a cached block of exactly this layout, if there is one (the newest).
    fn take(layout: Layout) -> Option<*mut u8> {
        let mut c = CACHE.lock().unwrap_or_else(|e| e.into_inner());
        let len = c.len;
        let Some(i) = c.slots[..len]
            .iter()
            .rposition(|s| s.size == layout.size() && s.align == layout.align())
        else {
            MISSES.fetch_add(1, Ordering::Relaxed);
            return None;
        };
        HITS.fetch_add(1, Ordering::Relaxed);
        let slot = c.slots[i];
        c.slots.copy_within(i + 1..len, i);
        c.len -= 1;
        c.bytes -= slot.size;
        Some(slot.ptr)
    }

    /// Keeps a freed block, first evicting the oldest blocks (at most [`EVICT`]) until it
    /// fits; returns how many slots of `evicted` the caller must free outside the lock
    /// (the block itself is the last one when it still does not fit). Never panics: a
    /// panic here, with the lock held, would deadlock the panic's own allocations.
    fn keep(ptr: *mut u8, layout: Layout, evicted: &mut [Slot; EVICT + 1]) -> usize {
        let mut c = CACHE.lock().unwrap_or_else(|e| e.into_inner());
        let mut n = 0;
        while c.len > 0 && n < EVICT && (c.len == SLOTS || c.bytes + layout.size() > MAX_CACHED) {
            let len = c.len;
            evicted[n] = c.slots[0];
            n += 1;
            c.bytes -= c.slots[0].size;
            c.slots.copy_within(1..len, 0);
            c.len -= 1;
        }
        if c.len == SLOTS || c.bytes + layout.size() > MAX_CACHED {
            evicted[n] = Slot {
                size: layout.size(),
                align: layout.align(),
                ptr,
            };
            return n + 1;
        }
        let len = c.len;
        c.slots[len] = Slot {
            size: layout.size(),
            align: layout.align(),
            ptr,
        };
        c.len += 1;
        c.bytes += layout.size();
        n
    }

    /// Large requests served from the cache and from the system so far: `(hits, misses)`.
    pub fn counts() -> (usize, usize) {
        (HITS.load(Ordering::Relaxed), MISSES.load(Ordering::Relaxed))
    }

    /// Bytes held in the cache now (freed, not yet reused).
    pub fn cached_bytes() -> usize {
        CACHE.lock().unwrap_or_else(|e| e.into_inner()).bytes
    }
}

// SAFETY: every block handed out was allocated by `System` with the same layout it is
// requested or freed with (cache hits match size and alignment exactly).
unsafe impl GlobalAlloc for LargeBlockCache {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() >= MIN_BLOCK
            && let Some(p) = Self::take(layout)
        {
            return p;
        }
        // SAFETY: forwarded contract.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if layout.size() >= MIN_BLOCK
            && let Some(p) = Self::take(layout)
        {
            // SAFETY: `p` is a live block of `layout.size()` bytes.
            unsafe { std::ptr::write_bytes(p, 0, layout.size()) };
            return p;
        }
        // SAFETY: forwarded contract.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if layout.size() < MIN_BLOCK {
            // SAFETY: forwarded contract.
            return unsafe { System.dealloc(ptr, layout) };
        }
        let mut evicted = [EMPTY; EVICT + 1];
        let n = Self::keep(ptr, layout, &mut evicted);
        for s in &evicted[..n] {
            // SAFETY: each evicted block was allocated by `System` with this layout.
            unsafe { System.dealloc(s.ptr, Layout::from_size_align_unchecked(s.size, s.align)) };
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if layout.size() < MIN_BLOCK && new_size < MIN_BLOCK {
            // SAFETY: forwarded contract.
            return unsafe { System.realloc(ptr, layout, new_size) };
        }
        // SAFETY: `new_size` is non-zero and valid for `layout.align()` per the contract.
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        // SAFETY: forwarded contract.
        let new = unsafe { self.alloc(new_layout) };
        if !new.is_null() {
            // SAFETY: both blocks are live and at least `min(old, new)` bytes long.
            unsafe {
                std::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size));
                self.dealloc(ptr, layout);
            }
        }
        new
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reuses_a_freed_block_of_the_same_layout_and_zeroes_it() {
        let a = LargeBlockCache;
        let layout = Layout::from_size_align(MIN_BLOCK + 4096, 64).unwrap();
        // SAFETY: non-zero layout; the block is written within bounds and freed once.
        unsafe {
            let p = a.alloc(layout);
            assert!(!p.is_null());
            std::ptr::write_bytes(p, 0xAB, layout.size());
            a.dealloc(p, layout);
            let q = a.alloc_zeroed(layout);
            assert_eq!(p, q, "the freed block is handed out again");
            let s = std::slice::from_raw_parts(q, layout.size());
            assert!(
                s.iter().all(|&b| b == 0),
                "alloc_zeroed zeroes a reused block"
            );
            let r = a.realloc(q, layout, 2 * MIN_BLOCK);
            assert!(
                std::slice::from_raw_parts(r, layout.size())
                    .iter()
                    .all(|&b| b == 0)
            );
            a.dealloc(r, Layout::from_size_align(2 * MIN_BLOCK, 64).unwrap());
        }
    }

    #[test]
    fn evicts_the_oldest_blocks_when_full_and_never_exceeds_its_bounds() {
        let a = LargeBlockCache;
        let layout = Layout::from_size_align(MIN_BLOCK + 8192, 8).unwrap();
        let n = SLOTS + 2 * EVICT + 3;
        // SAFETY: non-zero layouts; every block is freed once with its own layout.
        unsafe {
            let blocks: Vec<*mut u8> = (0..n).map(|_| a.alloc(layout)).collect();
            assert!(blocks.iter().all(|p| !p.is_null()));
            for &p in &blocks {
                a.dealloc(p, layout);
            }
            assert!(LargeBlockCache::cached_bytes() <= MAX_CACHED);
            // The newest freed block is still cached and comes back first.
            let q = a.alloc(layout);
            assert_eq!(q, blocks[n - 1]);
            a.dealloc(q, layout);
        }
    }
}
