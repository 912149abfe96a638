//! The one safe `sgemm` over CBLAS (MKL or OpenBLAS, whichever core links): shapes and
//! leading dimensions checked against the slices before the call.

/// A row-major matrix view: `rows × cols` with leading dimension `ld` (≥ cols).
#[derive(Clone, Copy)]
pub struct Mat<'a, T> {
    pub data: &'a [T],
    pub ld: usize,
}

fn check<T>(name: &str, m: Mat<T>, rows: usize, cols: usize) {
    assert!(
        m.ld >= cols && (rows == 0 || m.data.len() >= (rows - 1) * m.ld + cols),
        "{name}: {} values for {rows}×{cols} with leading dimension {}",
        m.data.len(),
        m.ld
    );
}

/// CBLAS's transpose flag.
fn op(trans: bool) -> cblas_sys::CBLAS_TRANSPOSE {
    if trans {
        cblas_sys::CBLAS_TRANSPOSE::CblasTrans
    } else {
        cblas_sys::CBLAS_TRANSPOSE::CblasNoTrans
    }
}

/// `c = alpha · a · op(b) + beta · c`, `a` m×k, `op(b)` k×n (`b` n×k when `trans_b`),
/// `c` m×n with leading dimension `ldc`.
#[allow(clippy::too_many_arguments)]
pub fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    alpha: f32,
    a: Mat<f32>,
    b: Mat<f32>,
    trans_b: bool,
    beta: f32,
    c: &mut [f32],
    ldc: usize,
) {
    #[cfg(feature = "mkl")]
    super::mkl::init();
    check("sgemm a", a, m, k);
    if trans_b {
        check("sgemm b", b, n, k);
    } else {
        check("sgemm b", b, k, n);
    }
    assert!(ldc >= n && (m == 0 || c.len() >= (m - 1) * ldc + n));
    let tb = op(trans_b);
    // SAFETY: every operand's extent was checked against its shape and leading dimension.
    unsafe {
        cblas_sys::cblas_sgemm(
            cblas_sys::CBLAS_LAYOUT::CblasRowMajor,
            cblas_sys::CBLAS_TRANSPOSE::CblasNoTrans,
            tb,
            m as i32,
            n as i32,
            k as i32,
            alpha,
            a.data.as_ptr(),
            a.ld as i32,
            b.data.as_ptr(),
            b.ld as i32,
            beta,
            c.as_mut_ptr(),
            ldc as i32,
        );
    }
}

/// `c_i = alpha · a_i · op(b_i) + beta · c_i` for `i < batch`, each operand `i · stride` values
/// into its slice (`a` and `b` may interleave, such as the heads' column blocks of a qkv
/// buffer; the `c_i` are whole matrices apart): the heads of one attention in one MKL call,
/// which spreads them over its own threads (no second thread pool beside OpenMP's).
#[cfg(feature = "mkl")]
#[allow(clippy::too_many_arguments)]
pub fn sgemm_batch_strided(
    (m, n, k): (usize, usize, usize),
    alpha: f32,
    (a, stride_a): (Mat<f32>, usize),
    (b, stride_b): (Mat<f32>, usize),
    trans_b: bool,
    beta: f32,
    (c, ldc, stride_c): (&mut [f32], usize, usize),
    batch: usize,
) {
    extern "C" {
        fn cblas_sgemm_batch_strided(
            layout: cblas_sys::CBLAS_LAYOUT,
            transa: cblas_sys::CBLAS_TRANSPOSE,
            transb: cblas_sys::CBLAS_TRANSPOSE,
            m: i32,
            n: i32,
            k: i32,
            alpha: f32,
            a: *const f32,
            lda: i32,
            stridea: i32,
            b: *const f32,
            ldb: i32,
            strideb: i32,
            beta: f32,
            c: *mut f32,
            ldc: i32,
            stridec: i32,
            batch_size: i32,
        );
    }
    super::mkl::init();
    if batch == 0 || m == 0 || n == 0 {
        return;
    }
    // The last entry reaches furthest: checking it bounds them all.
    fn last<'a>(x: Mat<'a, f32>, stride: usize, batch: usize, name: &str) -> Mat<'a, f32> {
        let at = (batch - 1) * stride;
        assert!(
            x.data.len() >= at,
            "{name}: entry {batch} starts past the slice"
        );
        Mat {
            data: &x.data[at..],
            ld: x.ld,
        }
    }
    check("batch a", last(a, stride_a, batch, "batch a"), m, k);
    let lb = last(b, stride_b, batch, "batch b");
    if trans_b {
        check("batch b", lb, n, k);
    } else {
        check("batch b", lb, k, n);
    }
    assert!(ldc >= n && c.len() >= (batch - 1) * stride_c + (m - 1) * ldc + n);
    // MKL takes the outputs as whole matrices apart (it writes them in parallel).
    assert!(
        batch == 1 || stride_c >= m * ldc,
        "batch c: entries {stride_c} apart overlap {m}×{ldc} matrices"
    );
    let tb = op(trans_b);
    // SAFETY: every entry's extent was checked above (the last one reaches furthest), and
    // the outputs are disjoint.
    unsafe {
        cblas_sgemm_batch_strided(
            cblas_sys::CBLAS_LAYOUT::CblasRowMajor,
            cblas_sys::CBLAS_TRANSPOSE::CblasNoTrans,
            tb,
            m as i32,
            n as i32,
            k as i32,
            alpha,
            a.data.as_ptr(),
            a.ld as i32,
            stride_a as i32,
            b.data.as_ptr(),
            b.ld as i32,
            stride_b as i32,
            beta,
            c.as_mut_ptr(),
            ldc as i32,
            stride_c as i32,
            batch as i32,
        );
    }
}
