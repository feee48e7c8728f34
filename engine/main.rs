//! The `seqrun` binary: everything lives in the library's `cli` module.

fn main() -> std::process::ExitCode {
    // candle asks how many threads to use on every matrix product, and unless RAYON_NUM_THREADS
    // says, counts the physical cores from /proc/cpuinfo each time: about a fifth of a detector
    // fit's CPU time on a 2-core machine went to reading that file. Counted once here instead:
    // the cores this process may use (logical ones, within its affinity and CPU quota, where
    // candle would count physical ones); a fit's bytes came out the same with one thread and two.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        // SAFETY: nothing else runs yet (no thread reads the environment while it is written).
        unsafe { std::env::set_var("RAYON_NUM_THREADS", cores.to_string()) };
    }
    // candle allocates each operation's result afresh; glibc's heap, trimmed back to the system
    // whenever its top is free, faulted those pages in again on every minibatch of a fit (about
    // a fifth of its CPU time, most of it in the kernel). Keeping 64 MiB at the top stops that.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt changes the allocator's tuning only; no allocation is under way here.
    unsafe {
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
    seqrun::cli::main()
}
