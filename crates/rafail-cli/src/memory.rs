//! The process's heap policy: freed memory stays with the process.
//!
//! Training and the baselines allocate and free tensors of tens of megabytes on every step.
//! glibc's defaults hand such blocks to `mmap` and give freed heap tops back to the kernel, so
//! every step pays for fresh zeroed pages: a third of the encoder's training time went to page
//! faults (system time). Keeping freed memory costs a little resident memory (the peak stays the
//! peak) and changes no result: the trained bundles are byte-identical.

/// The largest block glibc still serves from the heap instead of `mmap` (its own ceiling is half
/// a heap arena, 32 MiB on 64-bit targets, and a larger request is refused), and how much free
/// memory at the heap's top is kept rather than trimmed.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const MMAP_THRESHOLD_BYTES: libc::c_int = 32 << 20;
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const TRIM_THRESHOLD_BYTES: libc::c_int = 1 << 30;

/// Sets the heap policy; called first thing in `main`, before any thread exists. On other
/// targets (musl, macOS, Windows) their allocator's defaults stay.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: `mallopt` only changes glibc's allocator parameters; it is called before any other
    // thread exists, so no allocation races with the change.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES);
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES);
    }
}
