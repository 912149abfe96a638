//! The expert's counterfactual at each prediction (`record --counterfactual`): the motion
//! planner's next H actions from the same state beside the policy's chunk, per joint
//! (`counterfactual/{expert,policy}/{joint}` over the chunk's steps), their divergence, and
//! both TCP paths in 3D (`world/counterfactual/…`) and in each camera; and, for every
//! prediction, the path its chunk's joint targets trace (`world/chunk_tcp`).

use super::camera_entity;
use super::episode::{EpisodeLog, JOINTS};
use anyhow::Result;
use rerun::{LineStrips2D, LineStrips3D, Rgba32, Scalars};
use slotscope_core::{Action, Observation};

const EXPERT: Rgba32 = Rgba32::from_rgb(40, 200, 80);
const POLICY: Rgba32 = Rgba32::from_rgb(230, 60, 200);
/// The policy's predicted chunk (its joint targets).
const CHUNK: Rgba32 = Rgba32::from_rgb(60, 170, 255);

/// The joint-space distance between two chunks: the RMS over their common steps of each
/// step's L2 distance over the 7 arm joints (rad).
pub fn divergence(policy: &[Action], expert: &[Action]) -> Option<f64> {
    let n = policy.len().min(expert.len());
    (n > 0).then(|| {
        let sq: f64 = (0..n)
            .map(|h| {
                (0..7)
                    .map(|j| (policy[h][j] as f64 - expert[h][j] as f64).powi(2))
                    .sum::<f64>()
            })
            .sum();
        (sq / n as f64).sqrt()
    })
}

impl EpisodeLog {
    /// Where a new action chunk sends the TCP: its joint targets through the Panda's
    /// forward kinematics ([`crate::sim::Sim::chunk_tcp`]), in 3D and in each camera.
    pub fn log_chunk_path(
        &mut self,
        step: u32,
        obs: &Observation,
        path: &[[f32; 3]],
    ) -> Result<()> {
        self.rec.set_time_sequence("step", step as i64);
        self.log_tcp_path(obs, "chunk", path, CHUNK)
    }

    /// A TCP path from the current TCP through `path`, as `world/{name}_tcp` and
    /// `world/cameras/{cam}/{name}`.
    fn log_tcp_path(
        &self,
        obs: &Observation,
        name: &str,
        path: &[[f32; 3]],
        color: Rgba32,
    ) -> Result<()> {
        if path.is_empty() {
            return Ok(());
        }
        let rec = &self.rec;
        let strip: Vec<[f32; 3]> = std::iter::once(obs.tcp.p)
            .chain(path.iter().copied())
            .collect();
        rec.log(
            format!("world/{name}_tcp"),
            &LineStrips3D::new([strip.clone()])
                .with_radii([0.003])
                .with_colors([color]),
        )?;
        for cam in &obs.cameras {
            let px: Vec<[f32; 2]> = strip
                .iter()
                .filter_map(|p| cam.camera.project(p.map(f64::from)))
                .map(|p| [p.pixel[0] as f32, p.pixel[1] as f32])
                .collect();
            if px.len() >= 2 {
                rec.log(
                    format!("world/cameras/{}/{name}", camera_entity(&cam.name)),
                    &LineStrips2D::new([px])
                        .with_colors([color])
                        .with_radii([1.5]),
                )?;
            }
        }
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    pub fn log_counterfactual(
        &mut self,
        step: u32,
        obs: &Observation,
        chunk: &[Action],
        expert: &[Action],
        expert_tcp: &[[f32; 3]],
        policy_tcp: &[[f32; 3]],
    ) -> Result<Option<f64>> {
        let rec = &self.rec;
        for (who, actions) in [("expert", expert), ("policy", chunk)] {
            for (h, a) in actions.iter().enumerate() {
                rec.set_time_sequence("step", step as i64 + h as i64);
                for (j, name) in JOINTS.iter().enumerate() {
                    rec.log(
                        format!("counterfactual/{who}/{name}"),
                        &Scalars::single(a[j] as f64),
                    )?;
                }
            }
        }
        rec.set_time_sequence("step", step as i64);
        let d = divergence(chunk, expert);
        if let Some(d) = d {
            rec.log("counterfactual/divergence", &Scalars::single(d))?;
        }
        for (who, path, color) in [
            ("expert", expert_tcp, EXPERT),
            ("policy", policy_tcp, POLICY),
        ] {
            self.log_tcp_path(obs, &format!("counterfactual/{who}"), path, color)?;
        }
        Ok(d)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn divergence_is_the_rms_joint_distance() {
        let a = [[0.0f32; 8]; 2];
        let mut b = a;
        b[0][0] = 3.0;
        b[0][1] = 4.0; // 5 rad at step 0, 0 at step 1: RMS 5/√2
        b[1][7] = 1.0; // the gripper does not count
        let d = super::divergence(&a, &b).unwrap();
        assert!((d - 5.0 / 2f64.sqrt()).abs() < 1e-12, "{d}");
        assert_eq!(super::divergence(&a, &[]), None);
    }
}
