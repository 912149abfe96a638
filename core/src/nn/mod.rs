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
