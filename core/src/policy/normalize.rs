//! Action and proprioception normalisation, stored with the checkpoint.
//!
//! The 7 joint dimensions are Z-scored with the training set's mean and (population) std;
//! the gripper bypasses normalisation: the head emits a logit, decoded by a hard step to ±1.
//! Visual tokens pass through unchanged (the paper's encoders), except the `state`
//! tokenizer's metres and quaternions, Z-scored per token and component (`visual`).

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

/// Smallest std used: a joint that never moved in the data would otherwise be scaled by up to 1e8.
pub const MIN_STD: f32 = 1e-3;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ZScore {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl ZScore {
    /// Statistics of `rows` (each of the same width), std floored at [`MIN_STD`].
    pub fn fit(rows: &[&[f32]]) -> ZScore {
        let d = rows.first().map_or(0, |r| r.len());
        let n = rows.len().max(1) as f64;
        let mean: Vec<f64> = (0..d)
            .map(|j| rows.iter().map(|r| r[j] as f64).sum::<f64>() / n)
            .collect();
        let std = (0..d)
            .map(|j| {
                let v = rows
                    .iter()
                    .map(|r| (r[j] as f64 - mean[j]).powi(2))
                    .sum::<f64>()
                    / n;
                (v.sqrt() as f32).max(MIN_STD)
            })
            .collect();
        ZScore {
            mean: mean.into_iter().map(|m| m as f32).collect(),
            std,
        }
    }

    pub fn normalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .zip(&self.mean)
            .zip(&self.std)
            .map(|((v, m), s)| (v - m) / s)
            .collect()
    }

    /// `x` whose trailing dimensions flatten to this statistic's width, Z-scored.
    pub fn normalize_tensor(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let tail: usize = dims.iter().skip(dims.len().saturating_sub(2)).product();
        if tail != self.mean.len() {
            candle_core::bail!(
                "normalising {:?} with statistics of width {}",
                dims,
                self.mean.len()
            );
        }
        let tail_shape = &dims[dims.len() - 2..];
        let mean = Tensor::from_slice(&self.mean, tail_shape, x.device())?;
        let std = Tensor::from_slice(&self.std, tail_shape, x.device())?;
        x.broadcast_sub(&mean)?.broadcast_div(&std)
    }

    pub fn denormalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .zip(&self.mean)
            .zip(&self.std)
            .map(|((v, m), s)| v * s + m)
            .collect()
    }
}

/// What a checkpoint stores beside its weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    /// The 7 joint targets of the actions.
    pub action_joints: ZScore,
    /// The 7 joint positions of the proprioception token.
    pub proprio: ZScore,
    /// Per token and component of a frame's `[V, D]` visual tokens (flattened `V·D`), for
    /// the `state` tokenizer; `None`: tokens enter the policy as the encoder made them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub visual: Option<ZScore>,
}

/// Decodes a raw chunk `[H, 8]` (normalised joints, gripper logit) into executable actions.
pub fn decode_chunk(raw: &Tensor, norm: &Normalization) -> Result<Vec<[f32; 8]>> {
    let rows = raw.to_dtype(candle_core::DType::F32)?.to_vec2::<f32>()?;
    rows.iter()
        .map(|r| {
            if r.len() != 8 {
                candle_core::bail!("expected 8-dim actions, got {}", r.len());
            }
            if let Some(v) = r.iter().find(|v| !v.is_finite()) {
                candle_core::bail!(
                    "the policy's action chunk holds {v}: the checkpoint's weights or its inputs are not finite"
                );
            }
            let joints = norm.action_joints.denormalize(&r[..7]);
            let mut a = [0f32; 8];
            a[..7].copy_from_slice(&joints);
            a[7] = if r[7] > 0.0 { 1.0 } else { -1.0 };
            Ok(a)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn zscore_round_trip_and_floor() {
        let data: Vec<Vec<f32>> = vec![vec![1.0, 5.0], vec![3.0, 5.0]];
        let rows: Vec<&[f32]> = data.iter().map(|r| r.as_slice()).collect();
        let z = ZScore::fit(&rows);
        assert_eq!(z.mean, vec![2.0, 5.0]);
        assert_eq!(z.std, vec![1.0, MIN_STD]); // population std; the constant joint is floored
        let x = [2.5, 5.0];
        assert_eq!(z.denormalize(&z.normalize(&x)), x.to_vec());
    }

    #[test]
    fn visual_tokens_are_zscored_per_token_and_component() {
        let z = ZScore {
            mean: vec![1.0, 2.0, 3.0, 4.0],
            std: vec![1.0, 2.0, 1.0, 0.5],
        };
        let x = Tensor::new(&[[[1.0f32, 4.0], [3.0, 5.0]]], &Device::Cpu).unwrap(); // [1, 2, 2]
        let y = z.normalize_tensor(&x).unwrap().to_vec3::<f32>().unwrap();
        assert_eq!(y, vec![vec![vec![0.0, 1.0], vec![0.0, 2.0]]]);
        assert!(z
            .normalize_tensor(
                &Tensor::zeros((2, 3), candle_core::DType::F32, &Device::Cpu).unwrap()
            )
            .is_err());
    }

    #[test]
    fn gripper_is_a_hard_step_and_joints_are_denormalised() {
        let norm = Normalization {
            action_joints: ZScore {
                mean: vec![1.0; 7],
                std: vec![2.0; 7],
            },
            proprio: ZScore {
                mean: vec![0.0; 7],
                std: vec![1.0; 7],
            },
            visual: None,
        };
        let raw = Tensor::new(
            &[
                [0.5f32, 0., 0., 0., 0., 0., -1., 0.3],
                [0.0, 0., 0., 0., 0., 0., 0., -2.0],
            ],
            &Device::Cpu,
        )
        .unwrap();
        let a = decode_chunk(&raw, &norm).unwrap();
        let nan = Tensor::new(
            &[[0.5f32, 0., f32::NAN, 0., 0., 0., -1., 0.3]],
            &Device::Cpu,
        )
        .unwrap();
        assert!(decode_chunk(&nan, &norm)
            .unwrap_err()
            .to_string()
            .contains("NaN"));
        assert_eq!(a[0][0], 2.0);
        assert_eq!(a[0][6], -1.0);
        assert_eq!((a[0][7], a[1][7]), (1.0, -1.0));
    }
}
