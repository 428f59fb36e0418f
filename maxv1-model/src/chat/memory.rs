//! A bound on the memory one chat-template rendering may take.
//!
//! minijinja's fuel counts instructions, not bytes: `{% set ns.s = ns.s ~ ns.s %}` thirty times
//! asks for a gigabyte in thirty instructions, and no engine option limits it. The bound is
//! kept by the allocator instead. Each rendering runs on a thread of its own whose allocations
//! [`TemplateMemoryLimit`] charges to a meter; a thread that goes over
//! [`CHAT_TEMPLATE_MEMORY`] is put to sleep inside the allocation (the only safe way to stop
//! it: an allocator may not unwind, and a failed allocation aborts the process), and the
//! caller returns an error naming the template. The sleeping thread keeps what it took, at
//! most the limit, until the process ends; a template that does this is refused anyway.
//!
//! The bound holds in a program that installs the allocator (the `maxv1` binary does):
//!
//! ```ignore
//! #[global_allocator]
//! static ALLOC: maxv1_model::chat::memory::TemplateMemoryLimit = maxv1_model::chat::memory::TemplateMemoryLimit;
//! ```
//!
//! Without it rendering behaves the same, with no memory bound.

use std::alloc::{GlobalAlloc, Layout};
use std::cell::Cell;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::Duration;

use crate::huge_pages::HugePageSystem;

/// Bytes one rendering may hold at once. A driving prompt renders in a few kilobytes; the
/// longest hub templates (tool schemas, many turns) in well under a megabyte.
pub const CHAT_TEMPLATE_MEMORY: usize = 64 << 20;

/// The global allocator that keeps [`CHAT_TEMPLATE_MEMORY`]: the system allocator (through
/// [`HugePageSystem`], huge pages for large blocks), plus a thread-local meter that only
/// rendering threads switch on.
pub struct TemplateMemoryLimit;

/// A rendering thread's account; `over` is shared with the thread waiting for it.
#[derive(Clone, Copy)]
struct Meter {
    held: usize,
    limit: usize,
    over: *const AtomicBool,
}

impl Meter {
    const OFF: Meter = Meter { held: 0, limit: 0, over: std::ptr::null() };
}

thread_local! {
    // `const` and free of destructors, so reading it never allocates and works at any time
    // in a thread's life.
    static METER: Cell<Meter> = const { Cell::new(Meter::OFF) };
}

fn charge(bytes: usize) {
    let _ = METER.try_with(|cell| {
        let mut m = cell.get();
        if m.over.is_null() {
            return;
        }
        m.held = m.held.saturating_add(bytes);
        cell.set(m);
        if m.held > m.limit {
            // SAFETY: `over` points into an `Arc` this thread's closure owns (see `bounded`),
            // alive for as long as the thread is.
            unsafe { &*m.over }.store(true, Ordering::Release);
            loop {
                // `sleep` makes a system call and allocates nothing.
                std::thread::sleep(Duration::from_secs(3600));
            }
        }
    });
}

fn refund(bytes: usize) {
    let _ = METER.try_with(|cell| {
        let mut m = cell.get();
        // Memory made before the meter started (the moved-in arguments) may be freed here.
        m.held = m.held.saturating_sub(bytes);
        cell.set(m);
    });
}

// SAFETY: every call is forwarded to `HugePageSystem` with the caller's arguments; the meter only
// reads and writes a thread-local `Cell` and never allocates.
unsafe impl GlobalAlloc for TemplateMemoryLimit {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        charge(layout.size());
        // SAFETY: the caller's contract is `HugePageSystem.alloc`'s.
        unsafe { HugePageSystem.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        charge(layout.size());
        // SAFETY: as above.
        unsafe { HugePageSystem.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        refund(layout.size());
        // SAFETY: as above.
        unsafe { HugePageSystem.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > layout.size() {
            charge(new_size - layout.size());
        } else {
            refund(layout.size() - new_size);
        }
        // SAFETY: as above.
        unsafe { HugePageSystem.realloc(ptr, layout, new_size) }
    }
}

/// Why a bounded piece of work did not finish.
pub(crate) enum Stopped {
    /// It went over the limit and sleeps (under [`TemplateMemoryLimit`]).
    OverLimit,
    /// It panicked, or no thread could be started (a process at its thread limit).
    Failed(String),
}

impl Stopped {
    /// The reason, for an error message; `limit` is the bound that was in force.
    pub(crate) fn why(self, limit: usize) -> String {
        match self {
            Stopped::OverLimit => {
                let bound = if limit >= 1 << 20 && limit.is_multiple_of(1 << 20) {
                    format!("{} MiB", limit >> 20)
                } else {
                    format!("{limit} bytes")
                };
                format!("stopped when it held more than {bound} (a string that keeps doubling?)")
            }
            Stopped::Failed(why) => why,
        }
    }
}

/// `work` run on its own thread with at most `limit` bytes held at once. With a global
/// allocator other than [`TemplateMemoryLimit`] it always runs to the end.
pub(crate) fn bounded<T: Send + 'static>(
    limit: usize,
    work: impl FnOnce() -> T + Send + 'static,
) -> Result<T, Stopped> {
    let over = Arc::new(AtomicBool::new(false));
    let flag = Arc::clone(&over);
    let (tx, rx) = mpsc::sync_channel(1);
    std::thread::Builder::new()
        .name("chat-template".into())
        .spawn(move || {
            METER.with(|m| m.set(Meter { held: 0, limit, over: Arc::as_ptr(&flag) }));
            let out = work();
            METER.with(|m| m.set(Meter::OFF));
            let _ = tx.send(out);
            drop(flag);
        })
        .map_err(|e| Stopped::Failed(format!("no thread to render on: {e}")))?;
    loop {
        match rx.recv_timeout(Duration::from_millis(2)) {
            Ok(out) => return Ok(out),
            Err(mpsc::RecvTimeoutError::Timeout) if over.load(Ordering::Acquire) => return Err(Stopped::OverLimit),
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => return Err(Stopped::Failed("rendering panicked".into())),
        }
    }
}
