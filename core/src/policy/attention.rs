//! Where a policy step looked: the current frame's action token's attention over the window,
//! summed per token kind — each camera's visual tokens (slots) of the current frame, the
//! proprioception token, the goal token, the action token itself, and all older frames.

use super::config::{GoalMode, PolicyConfig};
use candle_core::{bail, Result, Tensor};
use serde::Serialize;

/// One step's attention shares (they sum to 1).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Shares {
    /// `[camera][token]`: the current frame's visual tokens, each camera's half in order.
    pub visual: Vec<Vec<f32>>,
    pub proprio: f32,
    pub goal: Option<f32>,
    /// The action token attending to itself.
    pub action: f32,
    /// Every token of the T − 1 earlier frames.
    pub older_frames: f32,
}

impl Shares {
    /// From one attention row over the window (`T·tokens_per_frame` weights), for a policy
    /// whose visual tokens are `cameras` equal halves.
    pub fn of(row: &[f32], cfg: &PolicyConfig, cameras: usize) -> Result<Shares> {
        let n = cfg.tokens_per_frame();
        if row.len() != cfg.block_size() {
            bail!(
                "an attention row of {} weights for a window of {}",
                row.len(),
                cfg.block_size()
            );
        }
        if cameras == 0 || cfg.visual_tokens % cameras != 0 {
            bail!(
                "{} visual tokens do not split over {cameras} cameras",
                cfg.visual_tokens
            );
        }
        let cur = &row[(cfg.frames - 1) * n..];
        let per = cfg.visual_tokens / cameras;
        let goal = cfg.goal != GoalMode::None;
        Ok(Shares {
            visual: (0..cameras)
                .map(|c| cur[c * per..(c + 1) * per].to_vec())
                .collect(),
            proprio: cur[cfg.visual_tokens],
            goal: goal.then(|| cur[cfg.visual_tokens + 1]),
            action: cur[n - 1],
            older_frames: row[..(cfg.frames - 1) * n].iter().sum(),
        })
    }

    /// `[n_layer, n_head, T]` of one sample → (the last layer's shares, the mean over layers),
    /// each averaged over the heads.
    pub fn last_and_mean(
        att: &Tensor,
        cfg: &PolicyConfig,
        cameras: usize,
    ) -> Result<(Shares, Shares)> {
        let per_layer = att.mean(1)?.to_vec2::<f32>()?; // [L, T]
        let Some(last) = per_layer.last() else {
            bail!("an attention tensor without layers");
        };
        let t = last.len();
        let mean: Vec<f32> = (0..t)
            .map(|i| per_layer.iter().map(|r| r[i]).sum::<f32>() / per_layer.len() as f32)
            .collect();
        Ok((
            Shares::of(last, cfg, cameras)?,
            Shares::of(&mean, cfg, cameras)?,
        ))
    }

    /// `[n_layer, n_head, T]` of one sample → the last layer's shares of each head.
    pub fn heads_of_last(att: &Tensor, cfg: &PolicyConfig, cameras: usize) -> Result<Vec<Shares>> {
        let n_layer = att.dim(0)?;
        if n_layer == 0 {
            bail!("an attention tensor without layers");
        }
        att.get(n_layer - 1)?
            .to_vec2::<f32>()?
            .iter()
            .map(|row| Shares::of(row, cfg, cameras))
            .collect()
    }

    pub fn total(&self) -> f32 {
        self.visual.iter().flatten().sum::<f32>()
            + self.proprio
            + self.goal.unwrap_or(0.0)
            + self.action
            + self.older_frames
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_split_the_row_by_token_kind() {
        let mut cfg = PolicyConfig::paper(GoalMode::TwoDExact);
        cfg.frames = 2; // 2 frames × (14 + proprio + goal + action) = 34 tokens
        let row: Vec<f32> = (0..34).map(|i| i as f32).collect();
        let s = Shares::of(&row, &cfg, 2).unwrap();
        assert_eq!(s.older_frames, (0..17).sum::<i32>() as f32);
        assert_eq!(s.visual[0], (17..24).map(|i| i as f32).collect::<Vec<_>>());
        assert_eq!(s.visual[1], (24..31).map(|i| i as f32).collect::<Vec<_>>());
        assert_eq!((s.proprio, s.goal, s.action), (31.0, Some(32.0), 33.0));
        assert_eq!(s.total(), (0..34).sum::<i32>() as f32);
        cfg.goal = GoalMode::None;
        assert!(
            Shares::of(&row, &cfg, 2).is_err(),
            "33 tokens per window now"
        );
    }

    #[test]
    fn the_heads_of_the_last_layer_average_to_its_shares() {
        let mut cfg = PolicyConfig::paper(GoalMode::TwoDExact);
        cfg.frames = 2;
        cfg.n_layer = 2;
        cfg.n_head = 3;
        // [2 layers, 3 heads, 34]: each head's row a different softmax-like profile.
        let data: Vec<f32> = (0..2 * 3 * 34)
            .map(|i| 1.0 + ((i * 7) % 11) as f32)
            .collect();
        let att = Tensor::from_vec(data, (2, 3, 34), &candle_core::Device::Cpu).unwrap();
        let att = att.broadcast_div(&att.sum_keepdim(2).unwrap()).unwrap();
        let heads = Shares::heads_of_last(&att, &cfg, 2).unwrap();
        assert_eq!(heads.len(), 3);
        let (last, _) = Shares::last_and_mean(&att, &cfg, 2).unwrap();
        for h in &heads {
            assert!((h.total() - 1.0).abs() < 1e-5, "{}", h.total());
        }
        let mean_older: f32 = heads.iter().map(|h| h.older_frames).sum::<f32>() / 3.0;
        assert!((mean_older - last.older_frames).abs() < 1e-5);
        let mean_slot: f32 = heads.iter().map(|h| h.visual[1][3]).sum::<f32>() / 3.0;
        assert!((mean_slot - last.visual[1][3]).abs() < 1e-6);
    }
}
