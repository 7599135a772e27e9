//! The allocator, and how soon it gives freed memory back.

/// mimalloc keeps freed memory for reuse: with the system allocator the buffers allocated
/// on every call (gemm's packing buffers, most likely) came from fresh pages, and a
/// 1,000-scene `mtft predict` took 6.9-7.7 s instead of 5.2-6.1 s in the same hour, though at
/// 146 MB (issue 7).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay`: mimalloc.h (v3, what libmimalloc-sys 0.1.49 builds) lists it
/// right before `mi_option_use_numa_nodes`, and the crate names only the latter. The test
/// below checks the index by the option's default.
const PURGE_DELAY: libmimalloc_sys::mi_option_t = libmimalloc_sys::mi_option_use_numa_nodes - 1;

/// mimalloc returns freed memory to the OS only after a delay (1 s, 10 s for its arenas),
/// so the model's load-time copies and each chunk's buffers stayed resident: a 1,000-scene
/// `mtft predict` peaked at 198-229 MB. Returned at once, it peaks at 155-161 MB; the price
/// is re-faulting the pages of buffers freed and allocated again (65k page faults instead of
/// 4k, 0.58 s of system time instead of 0.12 s in a 5 s run; a 10 ms delay: 176-186 MB,
/// 33k faults). For `predict` and `eval`; `MIMALLOC_PURGE_DELAY` in the environment, if
/// set, is left to rule (issue 7).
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
