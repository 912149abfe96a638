//! core's neural-network layer, beneath the encoders and the policy: the dense layer, the one
//! LayerNorm, the BLAS products, attention, the differentiable ops training needs, the
//! optimiser and seeded initialisation. Each has a fast inference path on the CPU and a
//! differentiable one (candle 0.11's fused LayerNorm and softmax pass no gradient).

pub mod attention;
pub mod init;
pub mod layer_norm;
pub mod linear;
pub mod matmul;
pub mod ops;
pub mod optim;

use candle_core::{DType, Result, Tensor};

/// Fails, naming the first tensor (in name order) with a NaN or an infinity: a model with
/// non-finite weights still acts (a constant action, an "Idle" episode), so it must be
/// refused where it is loaded. `what` names the file.
pub fn check_finite<'a>(
    tensors: impl IntoIterator<Item = (&'a String, &'a Tensor)>,
    what: &str,
) -> Result<()> {
    let mut named: Vec<_> = tensors.into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(b.0));
    for (name, t) in named {
        if !t.dtype().is_float() {
            continue;
        }
        // x − x is 0 for every finite x and NaN for NaN and ±inf.
        let t = t.to_dtype(DType::F32)?;
        let s = (&t - &t)?.sum_all()?.to_scalar::<f32>()?;
        if s != 0.0 {
            let bad = t
                .flatten_all()?
                .to_vec1::<f32>()?
                .into_iter()
                .filter(|v| !v.is_finite())
                .count();
            candle_core::bail!(
                "{what}: tensor {name} holds {bad} non-finite value(s) (NaN or infinity): the file is corrupt or its training diverged"
            );
        }
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use candle_core::Tensor;

    /// Multi-head attention of `q, k, v [B, T, C]` from candle's tensor ops, with dropout's
    /// multipliers `mask` (`[B, H, T, T]`) on the probabilities: the reference of the training
    /// attention ops.
    pub(crate) fn composed_attention(
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        h: usize,
        causal: bool,
        mask: Option<&Tensor>,
    ) -> Tensor {
        let (b, t, c) = q.dims3().unwrap();
        let heads = |x: &Tensor| {
            x.reshape((b, t, h, c / h))
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        let (q, k, v) = (heads(q), heads(k), heads(v));
        let s = (q.matmul(&k.t().unwrap()).unwrap() * ((c / h) as f64).powf(-0.5)).unwrap();
        let s = if causal {
            let m = super::ops::causal_mask(t, q.device()).unwrap();
            s.broadcast_add(&m).unwrap()
        } else {
            s
        };
        let p = candle_nn::ops::softmax(&s, candle_core::D::Minus1).unwrap();
        let p = match mask {
            Some(m) => (p * m).unwrap(),
            None => p,
        };
        p.matmul(&v)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((b, t, c))
            .unwrap()
    }

    /// max |a − b| (core's tests; the integration tests have `tests/support`'s).
    pub(crate) fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap()
    }
}
