//! The allocator, and how soon it gives freed memory back.

/// mimalloc keeps freed memory for reuse: with the system allocator the buffers allocated
/// on every call (gemm's packing buffers, most likely) came from fresh pages, and
/// `mtft predict` was markedly slower, though it used less memory (issue 7).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay`: mimalloc.h (v3, what libmimalloc-sys 0.1.49 builds) lists it
/// right before `mi_option_use_numa_nodes`, and the crate names only the latter. The test
/// below checks the index by the option's default.
const PURGE_DELAY: libmimalloc_sys::mi_option_t = libmimalloc_sys::mi_option_use_numa_nodes - 1;

/// mimalloc returns freed memory to the OS only after a delay (1 s, 10 s for its arenas),
/// so the model's load-time copies and each chunk's buffers stayed resident and raised
/// `mtft predict`'s peak memory. Returned at once, the peak is lower; the price is
/// re-faulting the pages of buffers freed and allocated again (more page faults and system
/// time; a short delay lies in between on both counts). For `predict` and `eval`;
/// `MIMALLOC_PURGE_DELAY` in the environment, if set, is left to rule (issue 7).
pub fn release_freed_memory_promptly() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        set_option(PURGE_DELAY, 0);
    }
}

#[allow(unsafe_code)]
fn set_option(option: libmimalloc_sys::mi_option_t, value: i64) {
    // SAFETY: mi_option_set stores a number in mimalloc's option table; it may be called at
    // any time from any thread, and an option it does not know is ignored.
    unsafe { libmimalloc_sys::mi_option_set(option, value as _) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[allow(unsafe_code)]
    fn get_option(option: libmimalloc_sys::mi_option_t) -> i64 {
        // SAFETY: reads mimalloc's option table, as set_option writes it.
        unsafe { libmimalloc_sys::mi_option_get(option) as i64 }
    }

    #[test]
    fn the_purge_delay_is_the_option_set() {
        // 1000 ms is the purge delay's default in mimalloc v3 (no other option has it):
        // if a new libmimalloc-sys moved the option, this fails instead of setting another.
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
            assert_eq!(get_option(PURGE_DELAY), 1000);
        }
        set_option(PURGE_DELAY, 0);
        assert_eq!(get_option(PURGE_DELAY), 0);
    }
}
