//! Elementwise passes and short reductions on plain `f32` slices: what runs between the
//! BLAS products at inference. The crate builds for baseline x86-64 (SSE2), so each public
//! kernel also has copies compiled for AVX-512 and AVX2 + FMA, picked at run time
//! ([`simd_dispatch`]); the code is plain loops that the compiler vectorises.

// Without MKL only LayerNorm and softmax take these passes (the dense layers are candle's).
#![cfg_attr(not(feature = "mkl"), allow(dead_code))]

/// The body of a public kernel: `$kernel($args)` through its widest copy the CPU runs.
macro_rules! simd_dispatch {
    ($kernel:ident $(<$g:ident: $b:path>)? ($($a:ident: $t:ty),*) $(-> $r:ty)?) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
            unsafe fn avx512$(<$g: $b>)?($($a: $t),*) $(-> $r)? { $kernel($($a),*) }
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2$(<$g: $b>)?($($a: $t),*) $(-> $r)? { $kernel($($a),*) }
            if $crate::cpu::kernels::avx512() {
                // SAFETY: this CPU has the features the copy was compiled for.
                return unsafe { avx512($($a),*) };
            }
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                // SAFETY: as above.
                return unsafe { avx2($($a),*) };
            }
        }
        $kernel($($a),*)
    }};
}
pub(crate) use simd_dispatch;

/// Whether [`simd_dispatch`] takes the AVX-512 copies on this CPU.
pub(crate) fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512vl");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// `erf(x)` in f32: the rational minimax approximation that Eigen and XLA use for f32
/// (odd degree-13 numerator over even degree-8 denominator, inputs clamped to ±4 where erf is
/// ±1 in f32): 9e-8 from erf in exact arithmetic, ≤ 4e-7 evaluated in f32 (tested against
/// f64; VML's low-accuracy CdfNorm it replaces allows 4 ulp), and branch-free, so a loop of
/// it vectorises.
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let p = [
        2.770_681_4e-8,
        -2.101_024e-6,
        -5.692_506_4e-5,
        -7.349_906e-4,
        -2.954_6e-3,
        -1.609_603_3e-2,
    ]
    .iter()
    .fold(-2.726_142_3e-10_f32, |p, c| p.mul_add(x2, *c));
    let q = [-2.133_740_6e-4, -1.682_827e-3, -7.373_329e-3, -1.426_474e-2]
        .iter()
        .fold(-1.456_607_2e-5_f32, |q, c| q.mul_add(x2, *c));
    x * p / q
}

/// `x ← gelu(x + b)` with the exact-erf GELU (`½·v·(1 + erf(v/√2))`, PyTorch's default),
/// `b` added per column of each `b.len()`-long row (none: `b` empty): a dense layer's bias
/// and activation in one pass over its output.
pub fn bias_gelu_inplace(x: &mut [f32], b: &[f32]) {
    simd_dispatch!(bias_gelu(x: &mut [f32], b: &[f32]))
}

#[inline(always)]
fn bias_gelu(x: &mut [f32], b: &[f32]) {
    const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
    let g = |v: f32| 0.5 * v * (1.0 + erf(v * FRAC_1_SQRT_2));
    if b.is_empty() {
        x.iter_mut().for_each(|v| *v = g(*v));
        return;
    }
    assert!(
        x.len().is_multiple_of(b.len()),
        "{} values in rows of {}",
        x.len(),
        b.len()
    );
    for row in x.chunks_exact_mut(b.len()) {
        row.iter_mut().zip(b).for_each(|(v, b)| *v = g(*v + b));
    }
}

/// `x ← x + b` for each `b.len()`-long row of `x` (a bias over a batch of rows).
pub fn add_rows_inplace(x: &mut [f32], b: &[f32]) {
    simd_dispatch!(add_rows(x: &mut [f32], b: &[f32]))
}

#[inline(always)]
fn add_rows(x: &mut [f32], b: &[f32]) {
    assert!(!b.is_empty() && x.len().is_multiple_of(b.len()));
    for row in x.chunks_exact_mut(b.len()) {
        row.iter_mut().zip(b).for_each(|(v, b)| *v += b);
    }
}

/// LayerNorm of each `w.len()`-long row of `x` into `out` (`(v − mean) / √(var + eps) · w + b`,
/// the biased variance as PyTorch's): the mean, then the centred variance, then the output,
/// three passes over a row that stays in L1.
pub fn layer_norm_rows(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
    simd_dispatch!(layer_norm(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]))
}

#[inline(always)]
fn layer_norm(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
    let n = w.len();
    assert!(b.len() == n && x.len() == out.len() && x.len().is_multiple_of(n));
    for (xr, o) in x.chunks_exact(n).zip(out.chunks_exact_mut(n)) {
        let mean = sum_lanes(xr, |v| v) / n as f32;
        let var = sum_lanes(xr, |v| (v - mean) * (v - mean)) / n as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for (o, (v, (w, b))) in o.iter_mut().zip(xr.iter().zip(w.iter().zip(b))) {
            *o = (v - mean) * inv * w + b;
        }
    }
}

/// The gradients of [`layer_norm_rows`] for the output gradient `g` (rows of `w.len()`):
/// `dx` per row, and `dw`, `db` summed over the rows (added to what they hold). With
/// `x̂ = (x − mean)·r`, `r = 1/√(var + eps)`: `dx = r·(g·w − mean(g·w) − x̂·mean(g·w·x̂))`,
/// `dw = Σ g·x̂`, `db = Σ g`.
pub fn layer_norm_backward_rows(
    x: &[f32],
    g: &[f32],
    w: &[f32],
    eps: f32,
    grads: (&mut [f32], &mut [f32], &mut [f32]),
) {
    simd_dispatch!(layer_norm_backward(
        x: &[f32],
        g: &[f32],
        w: &[f32],
        eps: f32,
        grads: (&mut [f32], &mut [f32], &mut [f32])
    ))
}

#[inline(always)]
fn layer_norm_backward(
    x: &[f32],
    g: &[f32],
    w: &[f32],
    eps: f32,
    (dx, dw, db): (&mut [f32], &mut [f32], &mut [f32]),
) {
    let n = w.len();
    assert!(x.len() == g.len() && x.len() == dx.len() && x.len().is_multiple_of(n));
    assert!(dw.len() == n && db.len() == n);
    for ((xr, gr), dr) in x
        .chunks_exact(n)
        .zip(g.chunks_exact(n))
        .zip(dx.chunks_exact_mut(n))
    {
        let mean = sum_lanes(xr, |v| v) / n as f32;
        let var = sum_lanes(xr, |v| (v - mean) * (v - mean)) / n as f32;
        let r = 1.0 / (var + eps).sqrt();
        // dr holds g·w for the two means, then the gradient.
        for ((d, g), w) in dr.iter_mut().zip(gr).zip(w) {
            *d = g * w;
        }
        let a = sum_lanes(dr, |v| v) / n as f32;
        let mut acc = [0f32; 16];
        for (cx, cd) in xr.chunks(16).zip(dr.chunks(16)) {
            for ((a, x), d) in acc.iter_mut().zip(cx).zip(cd) {
                *a += d * (x - mean) * r;
            }
        }
        let b = acc.iter().sum::<f32>() / n as f32;
        for (((d, x), g), (dw, db)) in dr
            .iter_mut()
            .zip(xr)
            .zip(gr)
            .zip(dw.iter_mut().zip(db.iter_mut()))
        {
            let xh = (x - mean) * r;
            *d = r * (*d - a - xh * b);
            *dw += g * xh;
            *db += g;
        }
    }
}

/// Softmax of each `row`-long row of `x` in place, over its first `len(i)` entries (row `i`);
/// the rest of the row becomes exactly 0 (a causal row's masked keys, as exp(−∞) would give).
/// Three passes per row (max, exponentials and their sum, scale), each over the whole row
/// with the masked entries selected away, so no pass has a scalar tail.
pub fn softmax_rows_inplace<F: Fn(usize) -> usize>(x: &mut [f32], row: usize, len: F) {
    let lse: &mut [f32] = &mut [];
    simd_dispatch!(softmax_rows<F: Fn(usize) -> usize>(x: &mut [f32], row: usize, len: F, lse: &mut [f32]))
}

/// [`softmax_rows_inplace`] that also writes each row's log-sum-exp `max + ln Σ eˣ⁻ᵐᵃˣ`
/// into `lse` (one per row), from which [`exp_rows_shifted`] gives the probabilities again.
pub fn softmax_rows_lse<F: Fn(usize) -> usize>(x: &mut [f32], row: usize, len: F, lse: &mut [f32]) {
    assert_eq!(lse.len() * row, x.len());
    simd_dispatch!(softmax_rows<F: Fn(usize) -> usize>(x: &mut [f32], row: usize, len: F, lse: &mut [f32]))
}

#[inline(always)]
fn softmax_rows<F: Fn(usize) -> usize>(x: &mut [f32], row: usize, len: F, lse: &mut [f32]) {
    assert!(row > 0 && x.len().is_multiple_of(row));
    const NEG: f32 = f32::NEG_INFINITY;
    let larger = |a: f32, b: f32| if b > a { b } else { a };
    for (i, r) in x.chunks_exact_mut(row).enumerate() {
        let len = len(i).clamp(1, row);
        // Whole 16-value chunks up to the one holding the last live entry; the rest is 0.
        let (live, masked) = r.split_at_mut(len.next_multiple_of(16).min(row));
        masked.fill(0.0);
        // The whole live chunks as 16-lane arrays and the part-live last one through a
        // 16-lane copy `t` (its first `n` live), so that every pass vectorises; each lane's
        // max and Σ eˣ⁻ᵐᵃˣ run in key order, so the result does not depend on the ISA.
        let (full, tail) = live.split_at_mut(len / 16 * 16);
        let n = len - full.len();
        let mut t = [0f32; 16];
        t[..tail.len()].copy_from_slice(tail);
        let mut m = [NEG; 16];
        for c in full.chunks_exact(16) {
            let c: &[f32; 16] = c.try_into().expect("16 values");
            for k in 0..16 {
                m[k] = larger(m[k], c[k]);
            }
        }
        for k in 0..16 {
            m[k] = larger(m[k], if k < n { t[k] } else { NEG });
        }
        let max = m.iter().copied().fold(NEG, larger);
        let mut acc = [0f32; 16];
        for c in full.chunks_exact_mut(16) {
            let c: &mut [f32; 16] = c.try_into().expect("16 values");
            for k in 0..16 {
                c[k] = exp(c[k] - max);
                acc[k] += c[k];
            }
        }
        if !tail.is_empty() {
            for k in 0..16 {
                let e = exp(if k < n { t[k] - max } else { 0.0 });
                t[k] = if k < n { e } else { 0.0 };
                acc[k] += t[k];
            }
            let m = tail.len();
            tail.copy_from_slice(&t[..m]);
        }
        let sum = acc.iter().sum::<f32>();
        if let Some(l) = lse.get_mut(i) {
            *l = max + sum.ln();
        }
        let inv = 1.0 / sum;
        live.iter_mut().for_each(|v| *v *= inv);
    }
}

/// `x ← exp(x − lse[i])` over the first `len(i)` entries of each `row`-long row `i`, 0 after:
/// the probabilities [`softmax_rows_lse`] gave, again from the scores and the log-sum-exp.
pub fn exp_rows_shifted<F: Fn(usize) -> usize>(x: &mut [f32], row: usize, len: F, lse: &[f32]) {
    assert!(row > 0 && lse.len() * row == x.len());
    simd_dispatch!(exp_shifted<F: Fn(usize) -> usize>(x: &mut [f32], row: usize, len: F, lse: &[f32]))
}

#[inline(always)]
fn exp_shifted<F: Fn(usize) -> usize>(x: &mut [f32], row: usize, len: F, lse: &[f32]) {
    for (i, (r, l)) in x.chunks_exact_mut(row).zip(lse).enumerate() {
        let len = len(i).clamp(1, row);
        let (live, masked) = r.split_at_mut(len.next_multiple_of(16).min(row));
        masked.fill(0.0);
        // The whole 16-value chunks in one plain loop, and the last, part-live chunk through a
        // fixed 16-lane copy: both vectorise (a loop over slice chunks of unknown length runs
        // scalar; here that was a quarter of the dense arm's training time).
        let (full, tail) = live.split_at_mut(len / 16 * 16);
        full.iter_mut().for_each(|v| *v = exp(*v - l));
        if !tail.is_empty() {
            let n = len - full.len();
            let mut t = [0f32; 16];
            t[..tail.len()].copy_from_slice(tail);
            for (k, v) in t.iter_mut().enumerate() {
                // Masked lanes go through exp(0), never through whatever the scores left there.
                let e = exp(if k < n { *v - l } else { 0.0 });
                *v = if k < n { e } else { 0.0 };
            }
            let m = tail.len();
            tail.copy_from_slice(&t[..m]);
        }
    }
}

/// One row of inverted-dropout multipliers from a counter-based hash: entry `j` is 0 where
/// `fmix32(key ⊕ j·φ)` (MurmurHash3's finaliser, φ the 32-bit golden ratio) is below
/// `threshold`, else `scale`. A row is drawn again from its key alone, so the backward pass
/// of an op need not keep the forward pass's mask.
pub fn dropout_row(key: u32, threshold: u32, scale: f32, out: &mut [f32]) {
    simd_dispatch!(dropout_hash(key: u32, threshold: u32, scale: f32, out: &mut [f32]))
}

#[inline(always)]
fn dropout_hash(key: u32, threshold: u32, scale: f32, out: &mut [f32]) {
    for (j, v) in out.iter_mut().enumerate() {
        let mut h = key ^ (j as u32).wrapping_mul(0x9e37_79b9);
        h ^= h >> 16;
        h = h.wrapping_mul(0x85eb_ca6b);
        h ^= h >> 13;
        h = h.wrapping_mul(0xc2b2_ae35);
        h ^= h >> 16;
        *v = if h >= threshold { scale } else { 0.0 };
    }
}

/// Attention's softmax gradient with dropout, in place of `g = dY·Vᵀ` (one row per query):
/// `g ← p·(g·m − d[i])`, from the probabilities `p`, the dropout multipliers `m` and
/// `d[i] = dYᵢ·Yᵢ` (which equals `Σⱼ pᵢⱼ·mᵢⱼ·gᵢⱼ`, so no pass over the row computes it).
pub fn softmax_dropout_backward_rows(p: &[f32], m: &[f32], g: &mut [f32], d: &[f32]) {
    assert!(p.len() == g.len() && m.len() == g.len() && !d.is_empty());
    assert!(g.len().is_multiple_of(d.len()));
    simd_dispatch!(softmax_dropout_backward(p: &[f32], m: &[f32], g: &mut [f32], d: &[f32]))
}

#[inline(always)]
fn softmax_dropout_backward(p: &[f32], m: &[f32], g: &mut [f32], d: &[f32]) {
    let row = g.len() / d.len();
    for (((g, p), m), d) in g
        .chunks_exact_mut(row)
        .zip(p.chunks_exact(row))
        .zip(m.chunks_exact(row))
        .zip(d)
    {
        for ((g, p), m) in g.iter_mut().zip(p).zip(m) {
            *g = p * (*g * m - d);
        }
    }
}

/// `out ← a ⊙ b`.
pub fn mul_into(a: &[f32], b: &[f32], out: &mut [f32]) {
    assert!(a.len() == out.len() && b.len() == out.len());
    simd_dispatch!(mul(a: &[f32], b: &[f32], out: &mut [f32]))
}

#[inline(always)]
fn mul(a: &[f32], b: &[f32], out: &mut [f32]) {
    for ((o, a), b) in out.iter_mut().zip(a).zip(b) {
        *o = a * b;
    }
}

/// The gradient of [`softmax_rows_inplace`] in place of its output gradient `g`, from the
/// probabilities `y` (rows of `row`): `g ← y·(g − Σ g·y)`, 0 at the masked entries.
pub fn softmax_backward_rows(y: &[f32], g: &mut [f32], row: usize) {
    simd_dispatch!(softmax_backward(y: &[f32], g: &mut [f32], row: usize))
}

#[inline(always)]
fn softmax_backward(y: &[f32], g: &mut [f32], row: usize) {
    assert!(row > 0 && y.len() == g.len() && y.len().is_multiple_of(row));
    for (yr, gr) in y.chunks_exact(row).zip(g.chunks_exact_mut(row)) {
        let mut acc = [0f32; 16];
        for (cy, cg) in yr.chunks(16).zip(gr.chunks(16)) {
            for ((a, y), g) in acc.iter_mut().zip(cy).zip(cg) {
                *a += y * g;
            }
        }
        let dot = acc.iter().sum::<f32>();
        gr.iter_mut().zip(yr).for_each(|(g, y)| *g = y * (*g - dot));
    }
}

/// `x ← g·gelu′(x)` for the exact-erf GELU: `gelu′(v) = Φ(v) + v·φ(v)`, in place of the
/// input `x` with the output gradient `g`.
pub fn gelu_backward_inplace(x: &mut [f32], g: &[f32]) {
    simd_dispatch!(gelu_backward(x: &mut [f32], g: &[f32]))
}

#[inline(always)]
fn gelu_backward(x: &mut [f32], g: &[f32]) {
    use std::f32::consts::{FRAC_1_SQRT_2, PI};
    let inv_sqrt_2pi = 1.0 / (2.0 * PI).sqrt();
    assert_eq!(x.len(), g.len());
    for (v, g) in x.iter_mut().zip(g) {
        let cdf = 0.5 * (1.0 + erf(*v * FRAC_1_SQRT_2));
        let pdf = exp(-0.5 * *v * *v) * inv_sqrt_2pi;
        *v = g * (cdf + *v * pdf);
    }
}

/// `eˣ` in f32, Cephes' `expf`: `x = n·ln 2 + r` with `|r| ≤ ½ ln 2`, a degree-5 polynomial
/// for `eʳ`, and `2ⁿ` built in the exponent bits; within 2.5 ulp on [−87, 88) (tested against
/// f64), flushing to 0 below. Branch-free, so a loop of it vectorises.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    // ln 2 in two parts, so n·ln 2 is exact to f32 rounding.
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = [
        1.398_199_9e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        1.666_666_5e-1,
        5e-1,
    ]
    .iter()
    .fold(1.987_569_1e-4_f32, |p, c| p.mul_add(r, *c));
    let e = (p * r).mul_add(r, r) + 1.0;
    // SAFETY: n is an integer in [−126, 127] after the clamp (no saturating cast, which
    // does not vectorise).
    let n: i32 = unsafe { n.to_int_unchecked() };
    e * f32::from_bits(((n + 127) as u32) << 23)
}

/// `Σ g(v)` over 16 independent lanes, which the compiler keeps in one vector register (a
/// plain fold is one serial chain).
#[inline(always)]
fn sum_lanes(r: &[f32], g: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; 16];
    let chunks = r.chunks_exact(16);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += g(*v);
        }
    }
    tail.iter().map(|v| g(*v)).chain(acc).sum()
}

/// A buffer of `n` values that the next pass or BLAS call (`beta = 0`) overwrites whole: no
/// zero-fill pass.
#[allow(clippy::uninit_vec)] // see the SAFETY note
pub fn scratch(n: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(n);
    // SAFETY: f32 has no invalid bit patterns, and every caller writes all n values (a
    // `beta = 0` product over the whole buffer) before any is read.
    unsafe { v.set_len(n) };
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn erf_is_within_f32_rounding_of_f64() {
        let mut worst = 0f64;
        for i in -100_000..=100_000 {
            let x = i as f32 * 6e-5; // [-6, 6]
            let want = candle_core::cpu::erf::erf_f64(x as f64);
            let got = erf(x) as f64;
            worst = worst.max((got - want).abs());
        }
        // f32's spacing near 1 is 6e-8: a few ulp of f32 rounding in the evaluation.
        assert!(worst < 5e-7, "max |Δ| = {worst:e}");
    }

    #[test]
    fn layer_norm_matches_f64_on_rows_with_a_tail() {
        let n = 37; // two 16-value chunks and a 5-value tail
        let x: Vec<f32> = (0..3 * n)
            .map(|i| ((i * 7919) % 113) as f32 * 0.1 + 3.0)
            .collect();
        let w: Vec<f32> = (0..n).map(|i| 0.5 + i as f32 * 0.03).collect();
        let b: Vec<f32> = (0..n).map(|i| i as f32 * -0.01).collect();
        let mut out = vec![0f32; x.len()];
        layer_norm_rows(&x, &w, &b, 1e-5, &mut out);
        for (xr, o) in x.chunks(n).zip(out.chunks(n)) {
            let mean = xr.iter().map(|v| *v as f64).sum::<f64>() / n as f64;
            let var = xr.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / n as f64;
            for j in 0..n {
                let want = (xr[j] as f64 - mean) / (var + 1e-5).sqrt() * w[j] as f64 + b[j] as f64;
                assert!((o[j] as f64 - want).abs() < 1e-5, "{j}: {} vs {want}", o[j]);
            }
        }
    }

    #[test]
    fn exp_is_within_a_few_ulp_of_f64() {
        for i in -87_000..=87_900 {
            let x = i as f32 * 1e-3 + 0.000_37;
            let want = (x as f64).exp();
            let got = exp(x) as f64;
            assert!(
                (got - want).abs() <= 2.5 * want * f32::EPSILON as f64,
                "exp({x}) = {got}, not {want}"
            );
        }
        assert_eq!(exp(-200.0), exp(-87.0));
        assert!(exp(-200.0) < 1e-37);
    }

    #[test]
    fn softmax_masks_each_prefix() {
        let row = 37;
        let x: Vec<f32> = (0..4 * row)
            .map(|i| ((i * 31) % 17) as f32 * 0.7 - 5.0)
            .collect();
        let len = |i: usize| [1, 16, 17, 37][i];
        let mut y = x.clone();
        softmax_rows_inplace(&mut y, row, len);
        for i in 0..4 {
            let (r, got) = (&x[i * row..(i + 1) * row], &y[i * row..(i + 1) * row]);
            let live = &r[..len(i)];
            let max = live.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as f64;
            let sum: f64 = live.iter().map(|v| (*v as f64 - max).exp()).sum();
            for j in 0..row {
                let p = if j < len(i) {
                    (r[j] as f64 - max).exp() / sum
                } else {
                    0.0
                };
                assert!(
                    (got[j] as f64 - p).abs() < 1e-6,
                    "row {i}, key {j}: {} vs {p}",
                    got[j]
                );
                if j >= len(i) {
                    assert_eq!(got[j], 0.0);
                }
            }
        }
    }

    #[test]
    fn exp_rows_shifted_is_exp_of_each_live_entry_and_0_after() {
        // Rows of 37 (a part-live tail chunk cut at the row's end) and 48 (whole chunks), live
        // prefixes on and off chunk edges, and NaN where the mask is, which must not leak.
        for row in [37, 48] {
            let lens = [1, 15, 16, 17, 33, row];
            let lse: Vec<f32> = (0..lens.len()).map(|i| i as f32 * 0.3 - 0.5).collect();
            let x: Vec<f32> = (0..lens.len() * row)
                .map(|i| {
                    let (r, j) = (i / row, i % row);
                    if j < lens[r] {
                        ((i * 29) % 23) as f32 * 0.4 - 6.0
                    } else {
                        f32::NAN
                    }
                })
                .collect();
            let mut y = x.clone();
            exp_rows_shifted(&mut y, row, |i| lens[i], &lse);
            for (i, (got, want)) in y.iter().zip(&x).enumerate() {
                let (r, j) = (i / row, i % row);
                let want = if j < lens[r] { exp(want - lse[r]) } else { 0.0 };
                // Bit for bit: the vector path runs the same operations as the scalar `exp`.
                assert_eq!(got.to_bits(), want.to_bits(), "row {row}, {r}, key {j}");
            }
        }
    }

    #[test]
    fn bias_gelu_matches_the_formula() {
        let x: Vec<f32> = (0..64).map(|i| (i as f32 - 32.0) * 0.21).collect();
        let b = [0.5f32, -0.25, 0.0, 1.0];
        let mut y = x.clone();
        bias_gelu_inplace(&mut y, &b);
        for (i, (x, y)) in x.iter().zip(&y).enumerate() {
            let v = (*x + b[i % 4]) as f64;
            let want = 0.5 * v * (1.0 + candle_core::cpu::erf::erf_f64(v / 2f64.sqrt()));
            assert!(
                (*y as f64 - want).abs() < 1e-6 * (1.0 + want.abs()),
                "{v}: {y} vs {want}"
            );
        }
    }
}
