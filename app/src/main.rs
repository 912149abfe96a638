fn main() -> std::process::ExitCode {
    // candle allocates a fresh buffer per tensor op; glibc's default hands every buffer over
    // 128 KiB back to the kernel, so each op page-faults its output in again (13 % of an
    // encoder training step). Keep freed memory in the heap instead.
    // SAFETY: mallopt only tunes the allocator, before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
    // MKL's threads (GNU OpenMP) spin ~300k iterations after each product by default,
    // holding both cores while candle's elementwise ops want them (a 2× slowdown of the
    // residual adds and LayerNorms between a ViT's products). A short spin keeps the
    // wake-up cheap for back-to-back products without starving the ops in between.
    // SAFETY: before any other thread exists; libgomp reads it when MKL first loads it.
    if std::env::var_os("GOMP_SPINCOUNT").is_none() && std::env::var_os("OMP_WAIT_POLICY").is_none()
    {
        unsafe { std::env::set_var("GOMP_SPINCOUNT", "10000") };
    }
    // Likewise candle's own pool (its elementwise ops): 25k spins by default after each op,
    // a core taken from MKL's products in a training step's backward pass (its gradient
    // sums); 1k measured 6 % faster at a paper-policy training step here.
    // SAFETY: as above; candle reads it when its pool starts.
    if std::env::var_os("CANDLE_BARRIER_POOL_SPIN_LIMIT").is_none() {
        unsafe { std::env::set_var("CANDLE_BARRIER_POOL_SPIN_LIMIT", "1000") };
    }
    // candle captures a backtrace into every error when RUST_BACKTRACE is set, and prints
    // it with the error (pages of frames after a one-line cause). RUST_LIB_BACKTRACE governs
    // those captures alone: off by default, so RUST_BACKTRACE=1 still shows real panics'.
    // SAFETY: as above.
    if std::env::var_os("RUST_LIB_BACKTRACE").is_none() {
        unsafe { std::env::set_var("RUST_LIB_BACKTRACE", "0") };
    }
    slotscope::cli::main()
}
