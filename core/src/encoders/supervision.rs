//! The small encoder's training objective: slot-mask supervision from the simulator
//! segmentation (privileged information, used only to train the encoder; the frozen encoder
//! sees RGB alone).
//!
//! Slot attention with a learned initialisation gives every slot a fixed identity, so each
//! slot is given one role, [`SLOT_ROLES`], and the last iteration's attention (softmax over
//! the slots, the masks the debugger shows) is trained with a class-weighted cross-entropy
//! against the patch labels of [`crate::binding::pool_segmentation`] — the labels the
//! binding IoU is measured on. The weights lift the rare, small objects (the cube covers
//! 1–3 of 196 patches).
//!
//! Masks alone say *which* patches a slot holds, not *where* its object is to the centimetre a
//! grasp needs: the mask-trained slots place the cube within ~3.7 cm (a ridge probe). So an
//! optional second term, [`position_loss`], asks a linear read-out of the cube's and the goal's
//! slot for the object's world position (privileged too, training only; the read-out is
//! discarded), which the frozen ViT of DINO brings from its pre-training and this 3-block one
//! cannot learn from masks.

use crate::segmentation::ObjectClass;
use candle_core::{bail, DType, Result, Tensor, D};

/// What slot k is trained to hold. `Other` patches go to the background slot.
pub const SLOT_ROLES: [ObjectClass; 7] = [
    ObjectClass::Background,
    ObjectClass::Cube,
    ObjectClass::Target,
    ObjectClass::Goal,
    ObjectClass::Robot,
    ObjectClass::Table,
    ObjectClass::Ground,
];

/// The slot trained to hold `class`.
pub fn slot_of(class: ObjectClass) -> usize {
    SLOT_ROLES.iter().position(|c| *c == class).unwrap_or(0)
}

/// Per-role weights `(mean count / count)^½` from patch counts per role (absent roles: 0),
/// scaled so that the weighted patches average 1.
pub fn class_weights(counts: &[u64; 7]) -> [f32; 7] {
    let present: Vec<f64> = counts
        .iter()
        .filter(|&&c| c > 0)
        .map(|&c| c as f64)
        .collect();
    if present.is_empty() {
        return [0.0; 7];
    }
    let mean = present.iter().sum::<f64>() / present.len() as f64;
    let raw: [f64; 7] = std::array::from_fn(|k| {
        if counts[k] == 0 {
            0.0
        } else {
            (mean / counts[k] as f64).sqrt()
        }
    });
    let total: f64 = counts.iter().map(|&c| c as f64).sum();
    let weighted: f64 = (0..7).map(|k| raw[k] * counts[k] as f64).sum();
    std::array::from_fn(|k| (raw[k] * total / weighted) as f32)
}

/// Class-weighted cross-entropy of the slot masks against the patch roles:
/// `masks [B, N, K]` (rows sum to 1), `roles [B, N]` (u32 slot indices), `weights [K]`.
pub fn mask_loss(masks: &Tensor, roles: &Tensor, weights: &Tensor) -> Result<Tensor> {
    let (b, n, k) = masks.dims3()?;
    if roles.dims() != [b, n] || weights.dims() != [k] {
        bail!(
            "mask_loss: masks {:?}, roles {:?}, weights {:?}",
            masks.dims(),
            roles.dims(),
            weights.dims()
        );
    }
    let picked = masks
        .gather(&roles.unsqueeze(D::Minus1)?, D::Minus1)?
        .squeeze(D::Minus1)?;
    let nll = (picked + 1e-6)?.log()?.neg()?;
    let w = weights
        .index_select(&roles.flatten_all()?, 0)?
        .reshape((b, n))?
        .to_dtype(DType::F32)?;
    (nll * &w)?.sum_all()? / w.sum_all()?.to_scalar::<f32>()? as f64
}

/// Mean squared error over the images where the object is in view: `pred, target [B, 3]`
/// (z-scored positions), `present [B]` (1 or 0). Zero when it is nowhere in view.
pub fn position_loss(pred: &Tensor, target: &Tensor, present: &Tensor) -> Result<Tensor> {
    let (b, c) = pred.dims2()?;
    if target.dims() != [b, c] || present.dims() != [b] {
        bail!(
            "position_loss: pred {:?}, target {:?}, present {:?}",
            pred.dims(),
            target.dims(),
            present.dims()
        );
    }
    let n = present.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64;
    let sq = (pred - target)?.sqr()?.sum(D::Minus1)?;
    (sq * present)?.sum_all()? / (n * c as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn weights_lift_rare_roles_and_average_one() {
        let counts = [100, 1, 0, 4, 30, 50, 15];
        let w = class_weights(&counts);
        assert_eq!(w[2], 0.0);
        assert!(w[1] > w[3] && w[3] > w[4] && w[4] > w[0]);
        let avg: f64 = (0..7).map(|k| w[k] as f64 * counts[k] as f64).sum::<f64>()
            / counts.iter().sum::<u64>() as f64;
        assert!((avg - 1.0).abs() < 1e-5, "{avg}");
    }

    #[test]
    fn loss_is_the_weighted_nll_of_the_right_slot() {
        let d = Device::Cpu;
        // Two patches, two slots: p(role) = 0.8 and 0.25, weights 1 and 3.
        let masks = Tensor::new(&[[[0.8f32, 0.2], [0.75, 0.25]]], &d).unwrap();
        let roles = Tensor::new(&[[0u32, 1]], &d).unwrap();
        let w = Tensor::new(&[1f32, 3.0], &d).unwrap();
        let got = mask_loss(&masks, &roles, &w)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let want = (-(0.8f64 + 1e-6).ln() - 3.0 * (0.25f64 + 1e-6).ln()) / 4.0;
        assert!((got as f64 - want).abs() < 1e-5, "{got} vs {want}");
    }

    #[test]
    fn position_loss_averages_the_images_in_view_only() {
        let d = Device::Cpu;
        let pred = Tensor::new(&[[1f32, 0.0, 0.0], [0.0, 0.0, 0.0], [5.0, 5.0, 5.0]], &d).unwrap();
        let target =
            Tensor::new(&[[0f32, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 0.0]], &d).unwrap();
        let present = Tensor::new(&[1f32, 1.0, 0.0], &d).unwrap();
        let got = position_loss(&pred, &target, &present)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        // (1 + 4) over 2 images × 3 axes; the third image is out of view.
        assert!((got - 5.0 / 6.0).abs() < 1e-6, "{got}");
        let none = Tensor::zeros(3, DType::F32, &d).unwrap();
        let zero = position_loss(&pred, &target, &none).unwrap();
        assert_eq!(zero.to_scalar::<f32>().unwrap(), 0.0);
    }
}
