//! The policy's attention at each prediction: shares per token kind as scalars and a bar
//! chart (`policy/attention/…`: the last block; `policy/attention_mean/…`: the mean over
//! blocks), and each camera's slots (or pooled cells) painted with their weight
//! (`world/cameras/{cam}/attention`, a 14×14 tensor).

use super::camera_entity;
use super::episode::{CameraEncoding, EpisodeLog};
use anyhow::Result;
use rerun::{BarChart, Scalars};
use slotscope_core::policy::attention::Shares;

impl EpisodeLog {
    /// `cameras`: the camera names in the policy's order (empty for `state` tokens).
    pub fn log_attention(
        &mut self,
        step: u32,
        last: &Shares,
        mean: &Shares,
        heads: &[Shares],
        cameras: &[String],
        encodings: &[CameraEncoding],
    ) -> Result<()> {
        self.rec.set_time_sequence("step", step as i64);
        let mut kinds = vec![
            ("policy/attention".to_owned(), last),
            ("policy/attention_mean".to_owned(), mean),
        ];
        if self.attention_heads {
            kinds.extend(
                heads
                    .iter()
                    .enumerate()
                    .map(|(h, s)| (format!("policy/attention_heads/{h}"), s)),
            );
        }
        for (root, s) in kinds {
            let mut bars = Vec::new();
            for (c, tokens) in s.visual.iter().enumerate() {
                let cam = cameras.get(c).map_or("state", |n| camera_entity(n));
                for (k, w) in tokens.iter().enumerate() {
                    self.rec.log(
                        format!("{root}/{cam}/slot_{k}"),
                        &Scalars::single(*w as f64),
                    )?;
                    bars.push(*w as f64);
                }
            }
            for (name, w) in [
                ("proprio", Some(s.proprio)),
                ("goal", s.goal),
                ("action", Some(s.action)),
                ("older_frames", Some(s.older_frames)),
            ] {
                if let Some(w) = w {
                    self.rec
                        .log(format!("{root}/{name}"), &Scalars::single(w as f64))?;
                    bars.push(w as f64);
                }
            }
            self.rec.log(format!("{root}/bars"), &BarChart::new(bars))?;
        }
        // Each patch takes the weight of the token that covers it: its winning slot, or its
        // pooled cell (1, 4×4 or 14×14 per camera).
        for ((name, enc), weights) in cameras.iter().zip(encodings).zip(&last.visual) {
            let g = enc.grid;
            let side = (weights.len() as f64).sqrt().round() as usize;
            let heat: Option<Vec<f32>> = match &enc.winners {
                Some(w) => Some(w.iter().map(|&k| weights[k as usize]).collect()),
                None if side * side == weights.len() && side > 0 => Some(
                    (0..g * g)
                        .map(|p| weights[(p / g) * side / g * side + (p % g) * side / g])
                        .collect(),
                ),
                None => None,
            };
            if let Some(heat) = heat {
                let t = rerun::Tensor::new(rerun::datatypes::TensorData::new(
                    vec![g as u64, g as u64],
                    rerun::datatypes::TensorBuffer::F32(heat.into()),
                ));
                self.rec.log(
                    format!("world/cameras/{}/attention", camera_entity(name)),
                    &t,
                )?;
            }
        }
        Ok(())
    }
}
