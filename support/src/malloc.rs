//! Keeps glibc's allocator from handing large buffers back to the kernel after every tensor op.
//!
//! candle's CPU ops (and our convolutions' patch matrices) allocate a fresh buffer of up to tens
//! of megabytes per op and free it at once. glibc serves every block above its `mmap` threshold
//! (128 KiB, rising to at most 32 MiB) with a fresh `mmap` and returns it with `munmap`, and
//! trims the heap's free top back to the kernel too, so each op's buffer is faulted in again
//! page by page: training V at paper sizes spent a third of its CPU time in the kernel, 165,000
//! page faults a second. Raising the threshold to glibc's ceiling and never trimming keeps freed
//! blocks for reuse; the process then holds on to its peak heap (a few GiB when training V).

/// Tunes the process's allocator as above; call it first thing in `main`. Returns whether the
/// allocator took the settings (always false off glibc, where there is nothing to tune).
pub fn keep_large_blocks() -> bool {
    imp::keep_large_blocks()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
mod imp {
    /// glibc's `mallopt` refuses an `mmap` threshold above half its 64 MiB heap size.
    const MMAP_THRESHOLD: libc::c_int = 32 << 20;

    pub fn keep_large_blocks() -> bool {
        // SAFETY: mallopt only sets allocator parameters; glibc applies them under its own lock.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX) == 1
        }
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
mod imp {
    pub fn keep_large_blocks() -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_takes_the_settings() {
        // mallopt answers 0 for a value it refuses (an mmap threshold above 32 MiB, say).
        assert!(super::keep_large_blocks());
    }
}
