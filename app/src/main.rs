fn main() -> std::process::ExitCode {
    // candle allocates a fresh buffer per tensor op; glibc's default hands every buffer over
    // 128 KiB back to the kernel, so each op page-faults its output in again (13 % of an
    // encoder training step). Keep freed memory in the heap instead.
    // SAFETY: mallopt only tunes the allocator, before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
    slotscope::cli::main()
}
