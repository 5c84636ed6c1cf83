//! The binary's global allocator: mimalloc (with [`retain_freed_memory`]) under counters of
//! live and peak heap bytes, so that the benchmarks can say where a step's memory goes. The
//! counters cost two relaxed atomic adds per allocation.

use std::alloc::{GlobalAlloc, Layout};

// The allocator underneath the counters.
use mimalloc::MiMalloc as Inner;
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};

pub struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

fn grew(n: usize) {
    let now = LIVE.fetch_add(n, Relaxed) + n;
    PEAK.fetch_max(now, Relaxed);
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let p = unsafe { Inner.alloc(l) };
        if !p.is_null() {
            grew(l.size());
        }
        p
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        let p = unsafe { Inner.alloc_zeroed(l) };
        if !p.is_null() {
            grew(l.size());
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { Inner.dealloc(p, l) };
        LIVE.fetch_sub(l.size(), Relaxed);
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        let q = unsafe { Inner.realloc(p, l, new) };
        if !q.is_null() {
            LIVE.fetch_sub(l.size(), Relaxed);
            grew(new);
        }
        q
    }
}

/// Heap bytes allocated and not yet freed (0 when the counting allocator is not installed).
pub fn live() -> usize {
    LIVE.load(Relaxed)
}

/// The most `live` has been since the last [`reset_peak`].
pub fn peak() -> usize {
    PEAK.load(Relaxed)
}

pub fn reset_peak() {
    PEAK.store(live(), Relaxed);
}

/// mimalloc's `mi_option_purge_delay` (mimalloc.h of v3, which libmimalloc-sys builds; the
/// crate does not name it).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps freed memory in the process: prepare allocates and frees several MB per frame, the
/// network tens of MB per tensor, and handing them back to the kernel each time cost ~10 %
/// of prepare's CPU and ~20 % of a forward pass in page faults and zeroing. Peak RSS then
/// stays the heap's peak.
pub fn retain_freed_memory() {
    // SAFETY: sets an allocator option; mimalloc reads it when it next purges.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_purge_delay_option_is_the_one_set() {
        use libmimalloc_sys::{mi_option_get, mi_option_t};
        // It and its neighbours by their defaults (v3 options.c): eager_commit_delay (14) = 1,
        // purge_delay (15) = 1000 ms, use_numa_nodes (16) = 0. MIMALLOC_* variables in the
        // environment would change them: the check is skipped then.
        if std::env::vars().any(|(k, _)| k.starts_with("MIMALLOC_")) {
            eprintln!("skipped: MIMALLOC_* variables are set");
            return;
        }
        // SAFETY: reads an allocator option.
        let get = |o: mi_option_t| unsafe { mi_option_get(o) };
        assert_eq!((get(14), get(15), get(16)), (1, 1000, 0));
        super::retain_freed_memory();
        assert_eq!(get(super::MI_OPTION_PURGE_DELAY), -1);
    }
}
