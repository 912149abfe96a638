//! The 3D view without the cameras: the task's cubes as boxes at their poses, the robot as
//! its link frames and a skeleton (base → hand → TCP, and the fingers), beside the goal, the
//! TCP trail and the camera frusta that `EpisodeLog` logs already.

use super::episode::EpisodeLog;
use anyhow::Result;
use rerun::{Boxes3D, LineStrips3D, Points3D, Quaternion, Rgba32};
use slotscope_core::Observation;

/// PickCube's and StackCube's cubes: 4 cm.
const CUBE_HALF: f32 = 0.02;
/// ManiSkill's Panda links up to `panda_hand_tcp` form the arm chain; the finger pads
/// (indices 13, 14) hang off the hand (9).
const ARM_CHAIN: usize = 11;
const HAND: usize = 9;
const PADS: [usize; 2] = [13, 14];

impl EpisodeLog {
    pub(super) fn log_scene(&self, obs: &Observation) -> Result<()> {
        let rec = &self.rec;
        if !obs.objects.is_empty() {
            let colors = [Rgba32::from_rgb(220, 50, 40), Rgba32::from_rgb(40, 160, 60)];
            rec.log(
                "world/objects",
                &Boxes3D::from_centers_and_half_sizes(
                    obs.objects.iter().map(|o| o.p),
                    obs.objects.iter().map(|_| [CUBE_HALF; 3]),
                )
                .with_quaternions(obs.objects.iter().map(|o| {
                    // SAPIEN's [w, x, y, z] → Rerun's [x, y, z, w].
                    Quaternion::from_xyzw([o.q[1], o.q[2], o.q[3], o.q[0]])
                }))
                .with_colors(obs.objects.iter().enumerate().map(|(i, _)| colors[i % 2]))
                .with_fill_mode(rerun::components::FillMode::Solid),
            )?;
        }
        if obs.links.len() > ARM_CHAIN {
            let p: Vec<[f32; 3]> = obs.links.iter().map(|l| l.p).collect();
            let mut strips = vec![p[..ARM_CHAIN].to_vec()];
            for pad in PADS.into_iter().filter(|&i| i < p.len()) {
                strips.push(vec![p[HAND], p[pad]]);
            }
            rec.log(
                "world/robot/skeleton",
                &LineStrips3D::new(strips)
                    .with_radii([0.008])
                    .with_colors([Rgba32::from_rgb(230, 170, 40)]),
            )?;
            rec.log(
                "world/robot/links",
                &Points3D::new(p)
                    .with_radii([0.012])
                    .with_colors([Rgba32::from_rgb(120, 120, 130)]),
            )?;
        }
        Ok(())
    }
}
