//! The blocked training attention's products, for blocks of [`ROWS`] query rows against a
//! (batch, head) pair's keys, with the head width padded to whole 16-lane chunks.
//!
//! At 16 rows and a 16-wide reduction a general sgemm spends about as long packing its
//! operands as multiplying them (a perf profile of the dense arm's training: 38 % of its time
//! in MKL's sgemm kernel, 17 % more in its copy routines). These loops broadcast one operand
//! over 16-lane loads of the other, without packing (README, "The blocked attention's own
//! products" and "The products without bounds checks"). Plain loops that the compiler
//! vectorises, through [`simd_dispatch`] like the other kernels, reading unchecked inside
//! extents checked once per call.

use super::kernels::{avx512, simd_dispatch};

/// Query rows per block: three `[ROWS, T]` buffers of a block stay in a core's L2 (384 KB at
/// T = 2,000).
pub const ROWS: usize = 16;
/// Lanes of one 512-bit vector; every width and column count here is a multiple of it.
const L: usize = 16;

fn check(x: &[f32], rows: usize, cols: usize, ld: usize, name: &str) {
    assert!(
        cols.is_multiple_of(L) && ld >= cols && x.len() >= (rows - 1) * ld + cols,
        "{name}: {} values for {rows}×{cols} (ld {ld}; columns in whole 16s)",
        x.len()
    );
}

/// `c[i][j] = Σ_d x[i][d] · yt[d][j]`, `j < n`: the block's scores from its rows `x`
/// (`[ROWS, w]`) and the keys transposed, `yt` (`[w, ≥ n]`, leading dimension `ldy`);
/// `c` is `[ROWS, n]`.
pub fn scores(x: &[f32], w: usize, yt: &[f32], ldy: usize, n: usize, c: &mut [f32]) {
    products(x, w, yt, ldy, n, c)
}

/// `o[i][l] = Σ_j p[i][j] · y[j][l]`, `j < n`: the block's rows of `p` (`[ROWS, n]`, values
/// or gradients over keys) times the pair's values or keys as rows (`y`, `[≥ n, w]`): the
/// scores' product with the keys as its reduction. `o` is `[ROWS, w]`.
pub fn mix(p: &[f32], n: usize, y: &[f32], w: usize, o: &mut [f32]) {
    products(p, n, y, w, w, o)
}

/// [`product`] with as many rows at a time as leave 8 vector registers of independent sums
/// (4 rows of two 8-lane halves on AVX2, 8 rows of one 16-lane vector on AVX-512): enough to
/// keep two FMA units busy through their latency, with room for the operand's load and the
/// rows' broadcasts, which are the only other loads. (The AVX-512 count is from that register
/// budget, not measured: the machines of this change had AVX2 only.)
fn products(x: &[f32], k: usize, b: &[f32], ldb: usize, n: usize, c: &mut [f32]) {
    if avx512() {
        simd_dispatch!(product8(x: &[f32], k: usize, b: &[f32], ldb: usize, n: usize, c: &mut [f32]))
    } else {
        simd_dispatch!(product4(x: &[f32], k: usize, b: &[f32], ldb: usize, n: usize, c: &mut [f32]))
    }
}

#[inline(always)]
fn product4(x: &[f32], k: usize, b: &[f32], ldb: usize, n: usize, c: &mut [f32]) {
    product::<4>(x, k, b, ldb, n, c)
}

#[inline(always)]
fn product8(x: &[f32], k: usize, b: &[f32], ldb: usize, n: usize, c: &mut [f32]) {
    product::<8>(x, k, b, ldb, n, c)
}

/// `c = x · b` for `x` `[ROWS, k]` and `b` `[k, ≥ n]` (leading dimension `ldb`), `c`
/// `[ROWS, n]`: `R` rows at a time broadcast their `k` values over 16 columns of `b`, one
/// sum after another in `k`'s order (so `R` does not change the bits).
#[inline(always)]
fn product<const R: usize>(x: &[f32], k: usize, b: &[f32], ldb: usize, n: usize, c: &mut [f32]) {
    // The bounds the unchecked reads rely on: bounds-checked reads cost half the speed
    // (six compare-and-branch pairs beside every eight FMAs).
    check(x, ROWS, k, k, "product x");
    check(b, k, n, ldb, "product b");
    check(c, ROWS, n, n, "product c");
    for j in (0..n).step_by(L) {
        for i0 in (0..ROWS).step_by(R) {
            let mut acc = [[0f32; L]; R];
            for d in 0..k {
                // SAFETY: d < k and j + L ≤ n (n is whole 16s): inside b, checked above.
                let bv: [f32; L] =
                    std::array::from_fn(|l| unsafe { *b.get_unchecked(d * ldb + j + l) });
                for (r, a) in acc.iter_mut().enumerate() {
                    // SAFETY: i0 + r < ROWS and d < k: inside x, checked above.
                    let xv = unsafe { *x.get_unchecked((i0 + r) * k + d) };
                    for l in 0..L {
                        a[l] = xv.mul_add(bv[l], a[l]);
                    }
                }
            }
            for (r, a) in acc.iter().enumerate() {
                c[(i0 + r) * n + j..][..L].copy_from_slice(a);
            }
        }
    }
}

/// The first 16 values of `x`, as one vector.
#[inline(always)]
fn lanes(x: &[f32]) -> [f32; L] {
    x[..L].try_into().expect("16 values")
}

/// `acc[j][l] += Σ_i p[i][j] · x[i][l]`, `j < n`: the pair's key or value gradients (`acc`,
/// `[≥ n, w]`) from a block's `p` (`[ROWS, n]`) and its rows `x` (`[ROWS, w]`), which stay in
/// registers while each key's column of `p` is broadcast over them.
pub fn gather(p: &[f32], n: usize, x: &[f32], w: usize, acc: &mut [f32]) {
    simd_dispatch!(gather_loop(p: &[f32], n: usize, x: &[f32], w: usize, acc: &mut [f32]))
}

#[inline(always)]
fn gather_loop(p: &[f32], n: usize, x: &[f32], w: usize, acc: &mut [f32]) {
    check(p, ROWS, n, n, "gather p");
    check(x, ROWS, w, w, "gather x");
    check(acc, n, w, w, "gather acc");
    // Four keys at a time share each load of the rows' values (a quarter faster on AVX2).
    const C: usize = 4;
    for l0 in (0..w).step_by(L) {
        let xs: [[f32; L]; ROWS] = std::array::from_fn(|i| lanes(&x[i * w + l0..]));
        for j0 in (0..n).step_by(C) {
            let mut s = [[0f32; L]; C];
            for (i, xi) in xs.iter().enumerate() {
                for (c, sc) in s.iter_mut().enumerate() {
                    // SAFETY: i < ROWS and j0 + c < n: inside p, checked above.
                    let pij = unsafe { *p.get_unchecked(i * n + j0 + c) };
                    for l in 0..L {
                        sc[l] = pij.mul_add(xi[l], sc[l]);
                    }
                }
            }
            for (c, sc) in s.iter().enumerate() {
                let a = &mut acc[(j0 + c) * w + l0..][..L];
                for l in 0..L {
                    a[l] += sc[l];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, k: f32) -> Vec<f32> {
        (0..n).map(|i| (i as f32 * k).sin()).collect()
    }

    /// Each product against its sum written out in f64, at two head widths (16 and 32) and a
    /// leading dimension past the columns used.
    #[test]
    fn the_products_equal_their_sums() {
        for w in [16, 32] {
            let (n, ldy) = (48, 64);
            let (x, yt) = (values(ROWS * w, 0.37), values(w * ldy, 0.11));
            let mut c = vec![0f32; ROWS * n];
            scores(&x, w, &yt, ldy, n, &mut c);
            // The values as rows, one more than the keys used.
            let y = values((n + 1) * w, 0.13);
            let mut o = vec![0f32; ROWS * w];
            mix(&c, n, &y, w, &mut o);
            let mut acc = values(n * w, 0.05);
            let before = acc.clone();
            gather(&c, n, &x, w, &mut acc);
            let mut worst = 0f64;
            for i in 0..ROWS {
                for j in 0..n {
                    let s: f64 = (0..w)
                        .map(|d| x[i * w + d] as f64 * yt[d * ldy + j] as f64)
                        .sum();
                    worst = worst.max((s - c[i * n + j] as f64).abs());
                }
                for l in 0..w {
                    let s: f64 = (0..n)
                        .map(|j| c[i * n + j] as f64 * y[j * w + l] as f64)
                        .sum();
                    worst = worst.max((s - o[i * w + l] as f64).abs() / n as f64);
                }
            }
            for j in 0..n {
                for l in 0..w {
                    let s: f64 = (0..ROWS)
                        .map(|i| c[i * n + j] as f64 * x[i * w + l] as f64)
                        .sum();
                    worst = worst.max((before[j * w + l] as f64 + s - acc[j * w + l] as f64).abs());
                }
            }
            assert!(worst < 1e-5, "width {w}: Δ {worst}");
        }
    }

    /// The row count per pass is the CPU's choice; each output's sum runs in the same order
    /// whatever it is.
    #[test]
    fn both_row_counts_give_the_same_bits() {
        let (k, n, ldb) = (48, 32, 40);
        let (x, b) = (values(ROWS * k, 0.37), values(k * ldb, 0.11));
        let (mut c4, mut c8) = (vec![0f32; ROWS * n], vec![0f32; ROWS * n]);
        product::<4>(&x, k, &b, ldb, n, &mut c4);
        product::<8>(&x, k, &b, ldb, n, &mut c8);
        assert_eq!(c4, c8);
        let mut c = vec![0f32; ROWS * n];
        scores(&x, k, &b, ldb, n, &mut c);
        assert_eq!(c, c4, "this CPU's copy");
    }

    /// The products read without bounds checks, so an operand too short for its extents
    /// must stop them before the first read.
    #[test]
    #[should_panic(expected = "product b")]
    fn a_short_operand_is_refused() {
        let (w, n) = (16, 32);
        let x = values(ROWS * w, 0.37);
        let keys = values(w * n - 1, 0.11);
        scores(&x, w, &keys, n, n, &mut vec![0f32; ROWS * n]);
    }
}
