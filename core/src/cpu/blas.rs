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
    sgemm_t(m, n, k, alpha, (a, false), (b, trans_b), beta, c, ldc)
}

/// [`sgemm`] with `op(a)` too: `a` k×m when its flag is set (a gradient's `gᵀ·x` without a
/// transposed copy of `g`).
#[allow(clippy::too_many_arguments)]
pub fn sgemm_t(
    m: usize,
    n: usize,
    k: usize,
    alpha: f32,
    (a, trans_a): (Mat<f32>, bool),
    (b, trans_b): (Mat<f32>, bool),
    beta: f32,
    c: &mut [f32],
    ldc: usize,
) {
    #[cfg(feature = "mkl")]
    crate::cpu::mkl::init();
    if trans_a {
        check("sgemm a", a, k, m);
    } else {
        check("sgemm a", a, m, k);
    }
    if trans_b {
        check("sgemm b", b, n, k);
    } else {
        check("sgemm b", b, k, n);
    }
    assert!(ldc >= n && (m == 0 || c.len() >= (m - 1) * ldc + n));
    // SAFETY: every operand's extent was checked against its shape and leading dimension.
    unsafe {
        cblas_sys::cblas_sgemm(
            cblas_sys::CBLAS_LAYOUT::CblasRowMajor,
            op(trans_a),
            op(trans_b),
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
