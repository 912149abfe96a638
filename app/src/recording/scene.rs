//! The 3D view without the cameras: the task's cubes as boxes at their poses, the robot as
//! its link meshes moved by the link poses, its link points and a skeleton (base → hand →
//! TCP, and the fingers), beside the goal, the TCP trail and the camera frusta that
//! `EpisodeLog` logs already.

use super::episode::EpisodeLog;
use anyhow::{Context, Result};
use rerun::{Asset3D, Boxes3D, LineStrips3D, Points3D, Quaternion, Rgba32, Transform3D};
use slotscope_core::{Observation, RobotMesh};

/// PickCube's and StackCube's cubes: 4 cm.
const CUBE_HALF: f32 = 0.02;
/// ManiSkill's Panda links up to `panda_hand_tcp` form the arm chain; the finger pads
/// (indices 13, 14) hang off the hand (9).
const ARM_CHAIN: usize = 11;
const HAND: usize = 9;
const PADS: [usize; 2] = [13, 14];

/// SAPIEN's `[w, x, y, z]` → Rerun's `[x, y, z, w]`.
fn quaternion(q: [f32; 4]) -> Quaternion {
    Quaternion::from_xyzw([q[1], q[2], q[3], q[0]])
}

impl EpisodeLog {
    /// Each link's mesh, once, at `world/robot/{link}/mesh` (its offset in the link frame);
    /// [`EpisodeLog::log_scene`] moves `world/robot/{link}`.
    pub(super) fn log_robot_meshes(&self, meshes: &[RobotMesh]) -> Result<()> {
        for m in meshes {
            let entity = format!("world/robot/{}/mesh", m.name);
            self.rec.log_static(
                entity.as_str(),
                &Transform3D::from_translation_rotation(
                    m.offset,
                    Quaternion::from_xyzw(m.rotation),
                ),
            )?;
            self.rec.log_static(
                entity.as_str(),
                &Asset3D::from_file_path(&m.path)
                    .with_context(|| format!("reading the robot mesh {}", m.path.display()))?,
            )?;
        }
        Ok(())
    }

    pub(super) fn log_scene(&self, obs: &Observation) -> Result<()> {
        let rec = &self.rec;
        for m in &self.robot_meshes {
            if let Some(l) = obs.links.get(m.link) {
                rec.log(
                    format!("world/robot/{}", m.name),
                    &Transform3D::from_translation_rotation(l.p, quaternion(l.q)),
                )?;
            }
        }
        if !obs.objects.is_empty() {
            let colors = [Rgba32::from_rgb(220, 50, 40), Rgba32::from_rgb(40, 160, 60)];
            rec.log(
                "world/objects",
                &Boxes3D::from_centers_and_half_sizes(
                    obs.objects.iter().map(|o| o.p),
                    obs.objects.iter().map(|_| [CUBE_HALF; 3]),
                )
                .with_quaternions(obs.objects.iter().map(|o| quaternion(o.q)))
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
