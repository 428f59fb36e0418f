//! Transparent huge pages for the large buffers: the weights and the activations.
//!
//! Linux backs anonymous memory with 4 KiB pages unless a region asks for more, where
//! transparent huge pages are in `madvise` mode (`/sys/kernel/mm/transparent_hugepage/enabled`,
//! the default of Debian and Ubuntu kernels). Every first touch of a page is then a fault that
//! clears it: the f32 3B model alone is 3.7 M faults at load, and every large intermediate of a
//! prefill is a fresh mapping faulted in again. [`HugePageSystem`] is the system allocator that
//! asks for 2 MiB pages (`madvise(MADV_HUGEPAGE)`) over each block of at least
//! [`HUGE_PAGE_MIN`] bytes before anything touches it, as glibc does for every block with its
//! `glibc.malloc.hugetlb=1` tunable (glibc 2.35+) — which a program cannot set for itself once
//! started. Where the mode is `always` or `never`, or off Linux, the advice changes nothing.
//! Memory is only advised inside a block, so no page is taken that the block does not cover.
//!
//! [`crate::chat::memory::TemplateMemoryLimit`], the `maxv1` binary's allocator, allocates
//! through it.

use std::alloc::{GlobalAlloc, Layout, System};

/// Blocks at least this large are advised: smaller ones rarely hold a whole aligned 2 MiB page.
pub const HUGE_PAGE_MIN: usize = 4 << 20;

/// The system allocator, asking for huge pages over blocks of at least [`HUGE_PAGE_MIN`].
pub struct HugePageSystem;

/// Advises the 2 MiB pages that lie wholly inside `size` bytes at `ptr`.
#[cfg_attr(not(target_os = "linux"), allow(unused_variables))]
fn advise(ptr: *mut u8, size: usize) {
    #[cfg(target_os = "linux")]
    if size >= HUGE_PAGE_MIN && !ptr.is_null() {
        const HUGE_PAGE: usize = 2 << 20;
        let start = (ptr as usize).next_multiple_of(HUGE_PAGE);
        let end = (ptr as usize + size) / HUGE_PAGE * HUGE_PAGE;
        if end > start {
            // SAFETY: `start..end` lies inside the block just handed out. MADV_HUGEPAGE only
            // changes how the kernel backs the range, never its contents, and a refusal
            // (EINVAL on a kernel without THP) leaves the memory as it was.
            unsafe { libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE) };
        }
    }
}

// SAFETY: every call is forwarded to `System` with the caller's arguments; `advise` only
// advises memory inside the block returned.
unsafe impl GlobalAlloc for HugePageSystem {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: the caller's contract is `System.alloc`'s.
        let ptr = unsafe { System.alloc(layout) };
        advise(ptr, layout.size());
        ptr
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // SAFETY: as above.
        let ptr = unsafe { System.alloc_zeroed(layout) };
        advise(ptr, layout.size());
        ptr
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: as above.
        let ptr = unsafe { System.realloc(ptr, layout, new_size) };
        advise(ptr, new_size);
        ptr
    }
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    /// The `VmFlags` of the mapping that holds `addr` (`/proc/self/smaps`): `hg` marks a range
    /// advised with MADV_HUGEPAGE. (Whether the kernel then finds free 2 MiB pages depends on
    /// the machine's fragmentation, so the advice is what is checked.)
    fn flags_at(addr: usize) -> Vec<String> {
        let smaps = std::fs::read_to_string("/proc/self/smaps").expect("smaps");
        let mut inside = false;
        for line in smaps.lines() {
            let range = line.split_whitespace().next().and_then(|r| r.split_once('-'));
            let bounds =
                range.and_then(|(a, b)| Some((usize::from_str_radix(a, 16).ok()?, usize::from_str_radix(b, 16).ok()?)));
            if let Some((a, b)) = bounds {
                inside = (a..b).contains(&addr);
            } else if inside && let Some(flags) = line.strip_prefix("VmFlags:") {
                return flags.split_whitespace().map(String::from).collect();
            }
        }
        panic!("no mapping holds {addr:#x}");
    }

    #[test]
    fn a_large_block_is_advised_for_huge_pages_and_a_small_one_is_not() {
        if !std::path::Path::new("/sys/kernel/mm/transparent_hugepage/enabled").exists() {
            eprintln!("this kernel has no transparent huge pages: nothing to advise");
            return;
        }
        let advised = |alloc: &dyn GlobalAlloc, size: usize| {
            let layout = Layout::from_size_align(size, 64).unwrap();
            // SAFETY: a non-zero layout; the block is written within its size and freed with
            // the allocator that made it.
            unsafe {
                let block = alloc.alloc_zeroed(layout);
                assert!(!block.is_null());
                std::ptr::write_bytes(block, 1, size);
                let flags = flags_at(block as usize + size / 2);
                alloc.dealloc(block, layout);
                flags.iter().any(|f| f == "hg")
            }
        };
        assert!(advised(&HugePageSystem, 32 << 20), "a 32 MiB block");
        // The system allocator alone does not ask; nor is a block under HUGE_PAGE_MIN advised.
        assert!(!advised(&System, 32 << 20));
        assert!(!advised(&HugePageSystem, HUGE_PAGE_MIN - 4096));
    }
}
