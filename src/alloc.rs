//! The binary's global allocator: mimalloc (with [`retain_freed_memory`]) under counters of
//! live and peak heap bytes, so that the benchmarks can say where a step's memory goes. The
//! counters cost two relaxed atomic adds per allocation. Large zeroed blocks can come from
//! the kernel's zero pages instead ([`with_zero_pages`]); frees of 4 MB and more then also
//! look the block up in a table of those mappings.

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
        let mapped = if zero_pages::wanted(l) { zero_pages::map(l.size()) } else { None };
        // SAFETY: the caller's contract.
        let p = mapped.unwrap_or_else(|| unsafe { Inner.alloc_zeroed(l) });
        if !p.is_null() {
            grew(l.size());
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: p is live with layout l, made by whichever allocator the table names.
        match zero_pages::slot(p, l.size()) {
            Some(slot) => unsafe {
                zero_pages::release(slot);
                zero_pages::unmap(p, l.size())
            },
            None => unsafe { Inner.dealloc(p, l) },
        }
        LIVE.fetch_sub(l.size(), Relaxed);
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        if let Some(slot) = zero_pages::slot(p, l.size()) {
            // A mapping of ours moves into mimalloc.
            // SAFETY: the new size with l's alignment is a valid layout (GlobalAlloc's contract).
            let q = unsafe { self.alloc(Layout::from_size_align_unchecked(new, l.align())) };
            if !q.is_null() {
                zero_pages::release(slot);
                // SAFETY: both blocks hold the smaller size and are distinct; p is dead after.
                unsafe {
                    std::ptr::copy_nonoverlapping(p, q, l.size().min(new));
                    zero_pages::unmap(p, l.size());
                }
                LIVE.fetch_sub(l.size(), Relaxed);
            }
            return q;
        }
        let q = unsafe { Inner.realloc(p, l, new) };
        if !q.is_null() {
            LIVE.fetch_sub(l.size(), Relaxed);
            grew(new);
        }
        q
    }
}

/// Large zeroed blocks as fresh anonymous mappings with transparent huge pages, on threads
/// inside [`with_zero_pages`]. candle's backward accumulates each gradient into a new
/// `zeros_like` and adds to it (about 9 GB per training step): from mimalloc's retained
/// memory every one is a memset, while untouched anonymous memory reads as the kernel's
/// huge zero page, which stays in cache, so neither the memset nor the add's reads of the
/// zeros go to DRAM. A block that is written instead takes page faults that cost about what
/// the memset did, or more: our kernels' scratch, hence the opt-in per thread. (candle's own
/// ops that write a zeroed output, such as `index_add`, are inside the scope too: the
/// measured gain includes them.)
mod zero_pages {
    use std::alloc::Layout;
    use std::cell::Cell;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering::Relaxed};

    /// Smallest block mapped: two huge pages.
    const MIN: usize = 4 << 20;
    /// The huge page the mappings are aligned to (checked against the kernel's).
    pub const HUGE: usize = 2 << 20;
    /// Mappings live at once; beyond, blocks come from mimalloc.
    const SLOTS: usize = 4096;

    /// Whether the kernel maps untouched memory to a huge zero page (`super::probe_zero_pages`).
    pub static AVAILABLE: AtomicBool = AtomicBool::new(false);
    /// The live mappings' addresses (0: free). A slot is cleared before its mapping goes,
    /// so mimalloc can only be handed that address again after it has left the table.
    static TABLE: [AtomicUsize; SLOTS] = [const { AtomicUsize::new(0) }; SLOTS];
    /// Slots in use or being claimed, so that frees skip the scan while there are none.
    pub static USED: AtomicUsize = AtomicUsize::new(0);

    thread_local! {
        pub static HERE: Cell<bool> = const { Cell::new(false) };
    }

    pub fn wanted(l: Layout) -> bool {
        // try_with: an allocator must not panic, not even after this thread's TLS is gone.
        l.size() >= MIN && l.align() <= HUGE && AVAILABLE.load(Relaxed) && HERE.try_with(Cell::get).unwrap_or(false)
    }

    fn span(size: usize) -> usize {
        size.next_multiple_of(HUGE)
    }

    /// A zeroed mapping of `size` bytes aligned to a huge page, or None.
    #[cfg(any(target_os = "linux", target_os = "android"))]
    pub fn map(size: usize) -> Option<*mut u8> {
        let len = span(size);
        // SAFETY: a fresh private anonymous mapping, trimmed to an aligned part of itself.
        unsafe {
            let raw = libc::mmap(
                std::ptr::null_mut(),
                len + HUGE,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                -1,
                0,
            );
            if raw == libc::MAP_FAILED {
                return None;
            }
            let base = raw as usize;
            let p = base.next_multiple_of(HUGE);
            // A failed trim leaks address space only.
            if p > base {
                let rc = libc::munmap(raw, p - base);
                debug_assert_eq!(rc, 0, "munmap of a mapping's head");
            }
            let rc = libc::munmap((p + len) as *mut libc::c_void, base + HUGE - p);
            debug_assert_eq!(rc, 0, "munmap of a mapping's tail");
            // Advice only: without it the zeros are 4 KB pages, still correct.
            libc::madvise(p as *mut libc::c_void, len, libc::MADV_HUGEPAGE);
            let p = p as *mut u8;
            if put(p) {
                return Some(p);
            }
            unmap(p, size);
            None
        }
    }

    /// No transparent huge pages to ask for elsewhere.
    #[cfg(not(any(target_os = "linux", target_os = "android")))]
    pub fn map(_size: usize) -> Option<*mut u8> {
        None
    }

    /// Records p as a mapping; false when the table is full. Loads before the exchanges, so
    /// that a scan costs plain reads.
    fn put(p: *mut u8) -> bool {
        USED.fetch_add(1, Relaxed);
        let put =
            TABLE.iter().any(|s| s.load(Relaxed) == 0 && s.compare_exchange(0, p as usize, Relaxed, Relaxed).is_ok());
        if !put {
            USED.fetch_sub(1, Relaxed);
        }
        put
    }

    /// Clears a slot found by [`slot`].
    pub fn release(s: &AtomicUsize) {
        s.store(0, Relaxed);
        USED.fetch_sub(1, Relaxed);
    }

    /// The table's slot of p (a block of `size` bytes) if p is a mapping. Only p's owner
    /// frees it, so the slot stays p's until the owner clears it.
    pub fn slot(p: *mut u8, size: usize) -> Option<&'static AtomicUsize> {
        let p = p as usize;
        (size >= MIN && USED.load(Relaxed) > 0).then(|| TABLE.iter().find(|s| s.load(Relaxed) == p)).flatten()
    }

    /// # Safety
    /// p must be a block of `size` bytes from [`map`], no longer used, its slot cleared.
    pub unsafe fn unmap(p: *mut u8, size: usize) {
        // SAFETY: the caller's contract.
        let rc = unsafe { libc::munmap(p as *mut libc::c_void, span(size)) };
        debug_assert_eq!(rc, 0, "munmap of a mapping");
    }
}

/// Runs f with this thread's large zeroed allocations (4 MB and up) taken from the kernel's
/// zero pages (`on`) or from mimalloc (`off`, as outside any scope). For code that reads
/// most of the zeros it asks for, such as candle's backward pass; kernels that write zeroed
/// scratch run inside `with_zero_pages(false, ..)`. It changes nothing until
/// [`probe_zero_pages`] has found the kernel's huge zero page.
pub fn with_zero_pages<R>(on: bool, f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            zero_pages::HERE.with(|h| h.set(self.0));
        }
    }
    let _restore = Restore(zero_pages::HERE.with(|h| h.replace(on)));
    f()
}

/// Enables [`with_zero_pages`] where the kernel maps untouched memory to a huge zero page of
/// the size the mappings are aligned to (transparent huge pages on, or on request, 2 MB
/// pages, the huge zero page in use); elsewhere zero pages would be read faults per 4 KB
/// page or real pages cleared.
pub fn probe_zero_pages() {
    let sys = |f: &str| std::fs::read_to_string(format!("/sys/kernel/mm/transparent_hugepage/{f}")).unwrap_or_default();
    let enabled = sys("enabled");
    let on = (enabled.contains("[always]") || enabled.contains("[madvise]"))
        && sys("hpage_pmd_size").trim() == zero_pages::HUGE.to_string()
        && sys("use_zero_page").trim() == "1";
    zero_pages::AVAILABLE.store(on, Relaxed);
}

/// Heap bytes allocated and not yet freed (0 when the counting allocator is not installed).
/// Zero-page mappings count in full, resident or not.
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
    use super::{with_zero_pages, zero_pages, Counting};
    use std::alloc::{GlobalAlloc, Layout};

    /// A large zeroed block is a mapping inside `with_zero_pages(true, ..)` only (a nested
    /// `false`, as the kernels use, wins; not for small blocks or alignments over a huge
    /// page), holds zeros, keeps its contents through a realloc into mimalloc either way,
    /// leaves the table when freed, and the heap count ends where it began. The only test
    /// that calls `Counting` or sets the flag, so the counters are this test's.
    #[test]
    fn large_zeroed_blocks_map_zero_pages_only_where_asked() {
        zero_pages::AVAILABLE.store(true, std::sync::atomic::Ordering::Relaxed);
        let layout = |size: usize, align: usize| Layout::from_size_align(size, align).unwrap();
        let (a, big, small, base) = (Counting, layout(5 << 20, 64), layout(4096, 8), super::live());
        let mapped = |p: *mut u8, l: Layout| zero_pages::slot(p, l.size()).is_some();
        // SAFETY: blocks are used within their layouts and freed once with them.
        unsafe {
            let outside = a.alloc_zeroed(big);
            assert!(!mapped(outside, big), "mapped outside the scope");
            let inside = with_zero_pages(true, || a.alloc_zeroed(big));
            assert!(mapped(inside, big), "not mapped inside the scope");
            let in_kernel = with_zero_pages(true, || with_zero_pages(false, || a.alloc_zeroed(big)));
            assert!(!mapped(in_kernel, big), "mapped in a kernel's scope");
            let tiny = with_zero_pages(true, || a.alloc_zeroed(small));
            assert!(!mapped(tiny, small), "a small block mapped");
            let (huge, wide) = (layout(big.size(), 2 << 20), layout(big.size(), 4 << 20));
            let (aligned, too_wide) = with_zero_pages(true, || (a.alloc_zeroed(huge), a.alloc_zeroed(wide)));
            assert!(mapped(aligned, huge) && !mapped(too_wide, wide), "alignment rule");
            assert_eq!(super::live(), base + 5 * big.size() + small.size());
            assert_eq!(inside as usize % (2 << 20), 0, "a mapping starts on a huge page");
            for (p, shrunk) in [(inside, false), (aligned, true)] {
                let block = std::slice::from_raw_parts_mut(p, big.size());
                assert!(block.iter().all(|&b| b == 0));
                for (i, b) in block.iter_mut().enumerate() {
                    *b = (i % 251) as u8;
                }
                let new = if shrunk { 1 << 20 } else { 7 << 20 };
                let l = if shrunk { huge } else { big };
                let moved = a.realloc(p, l, new);
                assert!(!moved.is_null() && !mapped(moved, layout(new, l.align())));
                let kept = std::slice::from_raw_parts(moved, new.min(big.size()));
                assert!(kept.iter().enumerate().all(|(i, &b)| b == (i % 251) as u8), "realloc lost the contents");
                a.dealloc(moved, layout(new, l.align()));
            }
            let again = with_zero_pages(true, || a.alloc_zeroed(big));
            assert!(mapped(again, big));
            a.dealloc(again, big);
            assert!(!mapped(again, big), "a freed mapping is still in the table");
            for (p, l) in [(outside, big), (in_kernel, big), (tiny, small), (too_wide, wide)] {
                a.dealloc(p, l);
            }
        }
        assert_eq!(super::live(), base, "heap count after freeing everything");
        assert_eq!(zero_pages::USED.load(std::sync::atomic::Ordering::Relaxed), 0, "table slots left in use");
        // The scope is restored when its closure panics.
        let _ = std::panic::catch_unwind(|| with_zero_pages(true, || panic!("inside")));
        assert!(!zero_pages::HERE.with(std::cell::Cell::get));
    }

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
