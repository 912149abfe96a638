//! Intel MKL beyond the CBLAS that `cblas-sys` declares: the threading layer, packed
//! weights, and the bf16 × bf16 → f32 product that runs on the CPU's AMX units.
//!
//! Everything here works on plain row-major `f32` slices; `linear.rs` and `vit.rs` check
//! shapes and wrap the results in tensors.

use std::ffi::c_void;
use std::sync::OnceLock;

const MKL_THREADING_GNU: i32 = 3;

extern "C" {
    fn MKL_Set_Threading_Layer(code: i32) -> i32;
    fn MKL_Get_Max_Threads() -> i32;
    fn MKL_malloc(size: usize, align: i32) -> *mut u8;
    fn MKL_free(p: *mut u8);
    fn cblas_sgemm_pack_get_size(id: i32, m: i32, n: i32, k: i32) -> usize;
    fn cblas_gemm_bf16bf16f32_pack_get_size(id: i32, m: i32, n: i32, k: i32) -> usize;
    #[allow(clippy::too_many_arguments)]
    fn cblas_sgemm_pack(
        layout: cblas_sys::CBLAS_LAYOUT,
        id: i32,
        trans: cblas_sys::CBLAS_TRANSPOSE,
        m: i32,
        n: i32,
        k: i32,
        alpha: f32,
        src: *const f32,
        ld: i32,
        dest: *mut u8,
    );
    #[allow(clippy::too_many_arguments)]
    fn cblas_gemm_bf16bf16f32_pack(
        layout: cblas_sys::CBLAS_LAYOUT,
        id: i32,
        trans: cblas_sys::CBLAS_TRANSPOSE,
        m: i32,
        n: i32,
        k: i32,
        src: *const u16,
        ld: i32,
        dest: *mut u8,
    );
    #[allow(clippy::too_many_arguments)]
    fn cblas_sgemm_compute(
        layout: cblas_sys::CBLAS_LAYOUT,
        transa: i32,
        transb: i32,
        m: i32,
        n: i32,
        k: i32,
        a: *const f32,
        lda: i32,
        b: *const u8,
        ldb: i32,
        beta: f32,
        c: *mut f32,
        ldc: i32,
    );
    #[allow(clippy::too_many_arguments)]
    fn cblas_gemm_bf16bf16f32_compute(
        layout: cblas_sys::CBLAS_LAYOUT,
        transa: i32,
        transb: i32,
        m: i32,
        n: i32,
        k: i32,
        alpha: f32,
        a: *const u16,
        lda: i32,
        b: *const u8,
        ldb: i32,
        beta: f32,
        c: *mut f32,
        ldc: i32,
    );
    #[allow(clippy::too_many_arguments)]
    fn cblas_gemm_bf16bf16f32(
        layout: cblas_sys::CBLAS_LAYOUT,
        transa: cblas_sys::CBLAS_TRANSPOSE,
        transb: cblas_sys::CBLAS_TRANSPOSE,
        m: i32,
        n: i32,
        k: i32,
        alpha: f32,
        a: *const u16,
        lda: i32,
        b: *const u16,
        ldb: i32,
        beta: f32,
        c: *mut f32,
        ldc: i32,
    );
}

/// GNU OpenMP (the system libgomp) instead of MKL's default Intel OpenMP: no second
/// libiomp5 to load, measured as fast or faster on these products here, and a team that
/// [`rows_in_parallel`] can run our own passes on. Returns whether MKL runs on it.
pub fn init() -> bool {
    static GNU: OnceLock<bool> = OnceLock::new();
    *GNU.get_or_init(|| match std::env::var("MKL_THREADING_LAYER") {
        Err(_) => {
            // SAFETY: a plain setter, called once before any other MKL call of ours.
            unsafe { MKL_Set_Threading_Layer(MKL_THREADING_GNU) };
            true
        }
        Ok(layer) => layer.eq_ignore_ascii_case("gnu"),
    })
}

/// GNU OpenMP's entry points, looked up in the libgomp that MKL's GNU threading layer runs on
/// (`dlopen` finds the loaded copy). Not linked: a linked libgomp starts before `main` and
/// would miss the spin setting (`GOMP_SPINCOUNT`) that the binary sets first.
struct Gomp {
    parallel: GompParallel,
    barrier: unsafe extern "C" fn(),
    thread_num: OmpGetter,
    num_threads: OmpGetter,
}

type GompParallel = unsafe extern "C" fn(extern "C" fn(*mut c_void), *mut c_void, u32, u32);
type OmpGetter = unsafe extern "C" fn() -> i32;

fn gomp() -> Option<&'static Gomp> {
    static GOMP: OnceLock<Option<Gomp>> = OnceLock::new();
    GOMP.get_or_init(|| {
        // SAFETY: dlopen/dlsym on a C library by name; each symbol is cast to the signature
        // libgomp declares for it (GOMP_parallel since GOMP_4.0).
        unsafe {
            let lib = libc::dlopen(c"libgomp.so.1".as_ptr(), libc::RTLD_NOW);
            if lib.is_null() {
                return None;
            }
            let sym = |name: &std::ffi::CStr| {
                let p = libc::dlsym(lib, name.as_ptr());
                (!p.is_null()).then_some(p)
            };
            Some(Gomp {
                parallel: std::mem::transmute::<*mut c_void, GompParallel>(sym(c"GOMP_parallel")?),
                barrier: std::mem::transmute::<*mut c_void, unsafe extern "C" fn()>(sym(
                    c"GOMP_barrier",
                )?),
                thread_num: std::mem::transmute::<*mut c_void, OmpGetter>(sym(
                    c"omp_get_thread_num",
                )?),
                num_threads: std::mem::transmute::<*mut c_void, OmpGetter>(sym(
                    c"omp_get_num_threads",
                )?),
            })
        }
    })
    .as_ref()
}

/// `f(range, chunks)` over `rows` rows of each buffer in `outs` (a buffer's rows are its
/// length / `rows` long), split in contiguous ranges over the threads of MKL's OpenMP team
/// (the calling thread takes the first): the passes between products (LayerNorm, bias +
/// GELU, softmax, attention heads) on the threads that run the products, which are still
/// spinning from the last one — no second pool, no wake-up. MKL called inside runs on its
/// calling thread. Serial when the work is small, MKL runs one thread, or MKL is on another
/// OpenMP than GNU's.
pub fn rows_in_parallel<const N: usize, F>(rows: usize, outs: [&mut [f32]; N], f: F)
where
    F: Fn(std::ops::Range<usize>, [&mut [f32]; N]) + Sync,
{
    if rows == 0 {
        return f(0..0, outs);
    }
    assert!(outs.iter().all(|o| o.len() % rows == 0));
    let values: usize = outs.iter().map(|o| o.len()).sum();
    // Under ~4k values a thread, a fork costs more than the pass it splits.
    let threads = team_size().min(rows).min(values / 4096).max(1);
    if threads == 1 {
        return f(0..rows, outs);
    }
    /// Each buffer's start and row length, shared by the team's threads.
    struct Outs<const N: usize>([(*mut f32, usize); N]);
    // SAFETY: each thread makes slices of its own rows only (below).
    unsafe impl<const N: usize> Sync for Outs<N> {}
    let ptrs = &Outs(outs.map(|o| (o.as_mut_ptr(), o.len() / rows)));
    on_team(threads, |i, n| {
        let range = rows * i / n..rows * (i + 1) / n;
        // SAFETY: each thread's rows are disjoint and inside their buffer, which outlives
        // the region.
        let chunks = ptrs.0.map(|(p, row)| unsafe {
            std::slice::from_raw_parts_mut(p.add(range.start * row), range.len() * row)
        });
        f(range, chunks)
    });
}

/// The threads [`on_team`] runs on: MKL's, where MKL runs on GNU OpenMP; else 1.
pub fn team_size() -> usize {
    match init().then(gomp).flatten() {
        // SAFETY: a plain getter.
        Some(_) => unsafe { MKL_Get_Max_Threads() }.max(1) as usize,
        None => 1,
    }
}

/// `f(i, n)` on each thread `i` of `n` (≤ `threads`; the caller is thread 0) of MKL's OpenMP
/// team, which may call [`barrier`] between phases: one fork for work that would otherwise
/// fork once per pass. MKL called inside runs on its calling thread. Without the team,
/// `f(0, 1)` on the caller.
pub fn on_team<F: Fn(usize, usize) + Sync>(threads: usize, f: F) {
    let Some(gomp) = init().then(gomp).flatten().filter(|_| threads > 1) else {
        return f(0, 1);
    };
    struct Job<'a, F> {
        gomp: &'static Gomp,
        f: &'a F,
    }
    extern "C" fn run<F: Fn(usize, usize) + Sync>(data: *mut c_void) {
        // SAFETY: `data` is the `Job` below, alive until GOMP_parallel returns.
        let job = unsafe { &*(data as *const Job<F>) };
        // SAFETY: plain getters inside the region.
        let (i, n) = unsafe { ((job.gomp.thread_num)(), (job.gomp.num_threads)()) };
        // A panic must not unwind into C.
        let ok = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            (job.f)(i as usize, n as usize)
        }));
        if ok.is_err() {
            std::process::abort();
        }
    }
    let job = Job { gomp, f: &f };
    // SAFETY: `run` reads `job` only during the call, which joins every thread.
    unsafe {
        (gomp.parallel)(
            run::<F>,
            &job as *const Job<F> as *mut c_void,
            threads as u32,
            0,
        )
    };
}

/// Waits for every thread of the [`on_team`] region it is called in (nothing outside one).
pub fn barrier() {
    if let Some(gomp) = init().then(gomp).flatten() {
        // SAFETY: GOMP_barrier outside a region is a team of one: it returns at once.
        unsafe { (gomp.barrier)() }
    }
}

const CBLAS_B_MATRIX: i32 = 162;
const CBLAS_NO_TRANS: i32 = 111;
const CBLAS_PACKED: i32 = 151;

/// A layer's weights `w [n, k]` as the B operand of `x · wᵀ`, in MKL's internal packed
/// layout for one row count `m`: packing a weight matrix once instead of inside every call
/// saves the copy that otherwise costs up to a sixth of a small product (the policy's 85
/// rows). MKL documents a packed matrix for the `m, n, k` it was packed with, so a layer
/// keeps one per row count it meets.
pub struct PackedB {
    ptr: *mut u8,
    m: usize,
    n: usize,
    k: usize,
    bf16: bool,
}

// SAFETY: the buffer is written once by the pack call, then only read.
unsafe impl Send for PackedB {}
unsafe impl Sync for PackedB {}

impl Drop for PackedB {
    fn drop(&mut self) {
        // SAFETY: allocated by MKL_malloc in pack_f32/pack_bf16, freed once here.
        unsafe { MKL_free(self.ptr) }
    }
}

impl std::fmt::Debug for PackedB {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "PackedB({}×{}×{}, bf16: {})",
            self.m, self.n, self.k, self.bf16
        )
    }
}

fn alloc(size: usize) -> *mut u8 {
    // SAFETY: a plain aligned allocation; checked for failure below.
    let p = unsafe { MKL_malloc(size.max(64), 64) };
    assert!(!p.is_null(), "MKL_malloc({size}) failed");
    p
}

impl PackedB {
    pub fn rows(&self) -> usize {
        self.m
    }

    /// `n`: the product's output columns.
    pub fn cols(&self) -> usize {
        self.n
    }

    /// Packs f32 weights `w [n, k]` for products with `m` rows.
    pub fn f32(w: &[f32], m: usize, n: usize, k: usize) -> PackedB {
        init();
        assert!(w.len() >= n * k);
        // SAFETY: the buffer has the size MKL asks for; w holds n·k values.
        unsafe {
            let size = cblas_sgemm_pack_get_size(CBLAS_B_MATRIX, m as i32, n as i32, k as i32);
            let ptr = alloc(size);
            cblas_sgemm_pack(
                cblas_sys::CBLAS_LAYOUT::CblasRowMajor,
                CBLAS_B_MATRIX,
                cblas_sys::CBLAS_TRANSPOSE::CblasTrans,
                m as i32,
                n as i32,
                k as i32,
                1.0,
                w.as_ptr(),
                k as i32,
                ptr,
            );
            PackedB {
                ptr,
                m,
                n,
                k,
                bf16: false,
            }
        }
    }

    /// Packs bf16 weights `w [n, k]` for products with `m` rows.
    pub fn bf16(w: &[u16], m: usize, n: usize, k: usize) -> PackedB {
        init();
        assert!(w.len() >= n * k);
        // SAFETY: as in `f32`.
        unsafe {
            let size =
                cblas_gemm_bf16bf16f32_pack_get_size(CBLAS_B_MATRIX, m as i32, n as i32, k as i32);
            let ptr = alloc(size);
            cblas_gemm_bf16bf16f32_pack(
                cblas_sys::CBLAS_LAYOUT::CblasRowMajor,
                CBLAS_B_MATRIX,
                cblas_sys::CBLAS_TRANSPOSE::CblasTrans,
                m as i32,
                n as i32,
                k as i32,
                w.as_ptr(),
                k as i32,
                ptr,
            );
            PackedB {
                ptr,
                m,
                n,
                k,
                bf16: true,
            }
        }
    }

    /// `c = x · wᵀ + beta · c` for f32 `x [m, k]` (f32 weights) or its bf16 rounding
    /// `xb` (bf16 weights); `c [m, n]` contiguous.
    pub fn compute(&self, x: &[f32], xb: &[u16], beta: f32, c: &mut [f32]) {
        let (m, n, k) = (self.m, self.n, self.k);
        assert!(c.len() >= m * n);
        let layout = cblas_sys::CBLAS_LAYOUT::CblasRowMajor;
        // SAFETY: operands of the packed shape, checked here.
        unsafe {
            if self.bf16 {
                assert!(xb.len() >= m * k);
                cblas_gemm_bf16bf16f32_compute(
                    layout,
                    CBLAS_NO_TRANS,
                    CBLAS_PACKED,
                    m as i32,
                    n as i32,
                    k as i32,
                    1.0,
                    xb.as_ptr(),
                    k as i32,
                    self.ptr,
                    k as i32,
                    beta,
                    c.as_mut_ptr(),
                    n as i32,
                );
            } else {
                assert!(x.len() >= m * k);
                cblas_sgemm_compute(
                    layout,
                    CBLAS_NO_TRANS,
                    CBLAS_PACKED,
                    m as i32,
                    n as i32,
                    k as i32,
                    x.as_ptr(),
                    k as i32,
                    self.ptr,
                    k as i32,
                    beta,
                    c.as_mut_ptr(),
                    n as i32,
                );
            }
        }
    }
}

/// `c = a · bᵀ + beta · c` in bf16 with f32 accumulation (AMX where the CPU has it):
/// `a` m×k, `b` n×k, `c` m×n contiguous.
pub fn gemm_bf16_wt(m: usize, n: usize, k: usize, a: &[u16], b: &[u16], beta: f32, c: &mut [f32]) {
    init();
    assert!(a.len() >= m * k && b.len() >= n * k && c.len() >= m * n);
    // SAFETY: contiguous operands of the checked sizes.
    unsafe {
        cblas_gemm_bf16bf16f32(
            cblas_sys::CBLAS_LAYOUT::CblasRowMajor,
            cblas_sys::CBLAS_TRANSPOSE::CblasNoTrans,
            cblas_sys::CBLAS_TRANSPOSE::CblasTrans,
            m as i32,
            n as i32,
            k as i32,
            1.0,
            a.as_ptr(),
            k as i32,
            b.as_ptr(),
            k as i32,
            beta,
            c.as_mut_ptr(),
            n as i32,
        );
    }
}

/// f32 → bf16, round to nearest even (what PyTorch's `.to(torch.bfloat16)` does for finite
/// values). A plain loop over bits that the compiler vectorises.
pub fn to_bf16(x: &[f32], out: &mut Vec<u16>) {
    out.resize(x.len(), 0);
    to_bf16_into(x, out);
}

/// [`to_bf16`] into a slice of `x`'s length.
pub fn to_bf16_into(x: &[f32], out: &mut [u16]) {
    assert_eq!(x.len(), out.len());
    for (o, v) in out.iter_mut().zip(x) {
        let b = v.to_bits();
        *o = (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_in_parallel_hands_every_row_to_one_thread() {
        // 101 rows over however many threads MKL runs (uneven ranges), two buffers.
        let (rows, wa, wb) = (101, 256, 3); // enough values to split
        let mut a = vec![0f32; rows * wa];
        let mut b = vec![0f32; rows * wb];
        let calls = std::sync::atomic::AtomicUsize::new(0);
        rows_in_parallel(rows, [&mut a, &mut b], |range, [a, b]| {
            calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            assert_eq!((a.len(), b.len()), (range.len() * wa, range.len() * wb));
            for (i, r) in range.enumerate() {
                a[i * wa..(i + 1) * wa]
                    .iter_mut()
                    .for_each(|v| *v += r as f32);
                b[i * wb..(i + 1) * wb].iter_mut().for_each(|v| *v += 1.0);
            }
        });
        for r in 0..rows {
            assert!(
                a[r * wa..(r + 1) * wa].iter().all(|v| *v == r as f32),
                "row {r}"
            );
            assert!(b[r * wb..(r + 1) * wb].iter().all(|v| *v == 1.0), "row {r}");
        }
        let threads = unsafe { MKL_Get_Max_Threads() } as usize;
        let expect = if gomp().is_some() {
            threads.min(rows)
        } else {
            1
        };
        assert_eq!(calls.into_inner(), expect.max(1));
    }

    #[test]
    fn a_team_barrier_orders_its_phases() {
        use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
        // Three threads (more than this machine's cores, if it must): each writes its slot,
        // waits, then must see every other thread's write; 50 rounds to give a race a chance.
        let slots: Vec<AtomicUsize> = (0..3).map(|_| AtomicUsize::new(0)).collect();
        let seen = AtomicUsize::new(0);
        on_team(3, |i, n| {
            for round in 1..=50 {
                slots[i].store(round, Relaxed);
                barrier();
                if (0..n).all(|j| slots[j].load(Relaxed) >= round) {
                    seen.fetch_add(1, Relaxed);
                }
                barrier();
            }
        });
        let threads = if gomp().is_some() { 3 } else { 1 };
        assert_eq!(seen.into_inner(), 50 * threads);
    }
}
