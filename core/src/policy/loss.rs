//! The behaviour-cloning loss: MSE on the Z-scored joint targets plus BCE on the gripper
//! logit, averaged over the chunk.

use candle_core::{Result, Tensor};

/// MSE on the 7 Z-scored joints + BCE on the gripper logit (target 1 = open).
pub fn bc_loss(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    let joints = candle_nn::loss::mse(&pred.narrow(2, 0, 7)?, &target.narrow(2, 0, 7)?)?;
    joints + bce_with_logits(&pred.narrow(2, 7, 1)?, &target.narrow(2, 7, 1)?)?
}

/// `max(x, 0) − x·y + ln(1 + e^−|x|)`: the overflow-free form. candle's
/// `binary_cross_entropy_with_logit` takes `ln(sigmoid(x))`, which is −∞ once a confident
/// logit saturates the sigmoid in f32, and the loss turns NaN.
fn bce_with_logits(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    let softplus = (x.abs()?.neg()?.exp()? + 1.0)?.log()?;
    ((x.relu()? - (x * y)?)? + softplus)?.mean_all()
}
