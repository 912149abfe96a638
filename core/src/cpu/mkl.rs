//! Intel MKL beyond the CBLAS that `cblas-sys` declares (FFI): the threading layer, packed
//! weights, and the bf16 × bf16 → f32 product that runs on the CPU's AMX units. The thread
//! team MKL runs on is [`super::team`].
//!
//! Everything here works on plain row-major `f32` slices; `linear.rs` and `vit.rs` check
//! shapes and wrap the results in tensors.

use std::sync::OnceLock;

const MKL_THREADING_GNU: i32 = 3;

extern "C" {
    fn MKL_Set_Threading_Layer(code: i32) -> i32;
    pub(crate) fn MKL_Get_Max_Threads() -> i32;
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
/// [`super::team::rows_in_parallel`] can run our own passes on. Returns whether MKL runs on it.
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
