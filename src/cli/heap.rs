//! glibc heap settings for the training loop.
//!
//! A training step allocates and frees the same few hundred MB of tensors every step. By
//! default glibc hands large blocks back to the kernel (mmap above its threshold, trimming at
//! the heap top), so every step faults them in again: ~640k page faults in `bench dnet`'s
//! runs, with TLB shootdowns between the two threads. With the settings below (the same as
//! `MALLOC_MMAP_THRESHOLD_=1073741824 MALLOC_TRIM_THRESHOLD_=2147483647
//! MALLOC_TOP_PAD_=268435456`) freed memory stays in the process for the next step. Only the
//! training commands use them: the service's resident memory should shrink again after a
//! large request.

/// Keeps freed memory in the process (glibc only; elsewhere a no-op). Returns whether every
/// setting was accepted.
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes allocator parameters, under the allocator's own lock.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX) == 1
                && libc::mallopt(libc::M_TOP_PAD, 256 << 20) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}
