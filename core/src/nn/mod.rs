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
