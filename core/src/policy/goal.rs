//! The goal token's inputs: the 3D goal projected on both cameras (`2d-exact` with the
//! simulator's cameras, `2d-approx` with hand-calibration-like perturbed ones,
//! `assets/config/calibration_approx.toml`), or the world position (`3d-oracle`).

use crate::geometry::{quat_to_mat, Camera, Rigid};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// One camera's calibration error.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationError {
    pub focal_scale: [f64; 2],
    pub principal_offset_px: [f64; 2],
    pub rotation_deg: [f64; 3],
    pub translation_m: [f64; 3],
}

/// Camera name → its calibration error.
pub type ApproxCalibration = BTreeMap<String, CalibrationError>;

impl CalibrationError {
    /// The camera as the (imperfect) calibration believes it to be. Errors are applied in
    /// the camera's own frame: a small rotation and offset of the camera body.
    pub fn apply(&self, cam: &Camera) -> Camera {
        let mut k = cam.intrinsics;
        k[0][0] *= self.focal_scale[0];
        k[1][1] *= self.focal_scale[1];
        k[0][2] += self.principal_offset_px[0] * cam.width as f64 / 224.0;
        k[1][2] += self.principal_offset_px[1] * cam.height as f64 / 224.0;
        let [rx, ry, rz] = self.rotation_deg.map(f64::to_radians);
        let q = small_rotation(rx, ry, rz);
        let delta = Rigid {
            rotation: quat_to_mat(q),
            translation: self.translation_m,
        };
        Camera {
            width: cam.width,
            height: cam.height,
            intrinsics: k,
            world_to_camera: delta.compose(&cam.world_to_camera),
        }
    }
}

/// The rotation with these x-y-z Euler angles (radians), as a quaternion `[w, x, y, z]`.
fn small_rotation(rx: f64, ry: f64, rz: f64) -> [f64; 4] {
    let (cx, sx) = ((rx / 2.0).cos(), (rx / 2.0).sin());
    let (cy, sy) = ((ry / 2.0).cos(), (ry / 2.0).sin());
    let (cz, sz) = ((rz / 2.0).cos(), (rz / 2.0).sin());
    [
        cx * cy * cz + sx * sy * sz,
        sx * cy * cz - cx * sy * sz,
        cx * sy * cz + sx * cy * sz,
        cx * cy * sz - sx * sy * cz,
    ]
}

/// `[u_b, v_b, u_s, v_s]`: the goal's pixel position over the image size on each camera.
/// Off-image (or behind-camera) goals are clamped into [0, 1] so the token stays bounded.
pub fn goal_2d(cameras: [&Camera; 2], goal: [f64; 3]) -> [f32; 4] {
    let mut out = [0f32; 4];
    for (i, cam) in cameras.iter().enumerate() {
        let uv = cam.project_normalized(goal).unwrap_or([0.5, 0.5]);
        out[2 * i] = uv[0].clamp(0.0, 1.0) as f32;
        out[2 * i + 1] = uv[1].clamp(0.0, 1.0) as f32;
    }
    out
}

/// All three goal inputs of one observation; [`GoalInputs::for_mode`] picks the policy's.
#[derive(Clone, Debug, PartialEq)]
pub struct GoalInputs {
    /// `2d-exact`: the simulator's cameras.
    pub exact_2d: [f32; 4],
    /// `2d-approx`: the cameras as the approximate calibration believes them.
    pub approx_2d: [f32; 4],
    /// `3d-oracle`: world coordinates (privileged).
    pub world: [f32; 3],
}

impl GoalInputs {
    /// From the observation's first two cameras (base, then side). Fails when the
    /// calibration has no entry for one of them.
    pub fn of(obs: &crate::Observation, calibration: &ApproxCalibration) -> Result<Self, String> {
        let [b, s] = match obs.cameras.as_slice() {
            [b, s, ..] => [b, s],
            _ => {
                return Err(format!(
                    "the goal token needs two cameras, the observation has {}",
                    obs.cameras.len()
                ))
            }
        };
        let approx = |f: &crate::CameraFrame| {
            calibration
                .get(&f.name)
                .map(|e| e.apply(&f.camera))
                .ok_or_else(|| format!("the approximate calibration has no [{}]", f.name))
        };
        let goal = obs.goal.map(f64::from);
        Ok(GoalInputs {
            exact_2d: goal_2d([&b.camera, &s.camera], goal),
            approx_2d: goal_2d([&approx(b)?, &approx(s)?], goal),
            world: obs.goal,
        })
    }

    /// The goal token's input for `mode`; `None` without a goal token.
    pub fn for_mode(&self, mode: super::GoalMode) -> Option<Vec<f32>> {
        use super::GoalMode as G;
        match mode {
            G::None => None,
            G::TwoDApprox => Some(self.approx_2d.to_vec()),
            G::TwoDExact => Some(self.exact_2d.to_vec()),
            G::ThreeDOracle => Some(self.world.to_vec()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cams() -> [Camera; 2] {
        [
            Camera::look_at(
                [0.3, 0.0, 0.6],
                [-0.1, 0.0, 0.1],
                std::f64::consts::FRAC_PI_2,
                224,
                224,
            ),
            Camera::look_at(
                [0.3, 0.35, 0.35],
                [0.0, 0.0, 0.1],
                std::f64::consts::FRAC_PI_2,
                224,
                224,
            ),
        ]
    }

    #[test]
    fn exact_goal_token_is_the_normalised_projection() {
        let [b, s] = cams();
        let g = [0.05, -0.02, 0.2];
        let t = goal_2d([&b, &s], g);
        let pb = b.project(g).unwrap().pixel;
        assert!(
            (t[0] as f64 - pb[0] / 224.0).abs() < 1e-6
                && (t[1] as f64 - pb[1] / 224.0).abs() < 1e-6
        );
    }

    #[test]
    fn the_committed_approximate_calibration_is_a_few_pixels_off() {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../assets/config/calibration_approx.toml"
        ))
        .unwrap();
        let approx: ApproxCalibration = toml::from_str(&text).unwrap();
        let [b, s] = cams();
        for (name, cam) in [("base_camera", &b), ("side_camera", &s)] {
            let off = approx[name].apply(cam);
            let mut worst: f64 = 0.0;
            for g in [
                [0.0, 0.0, 0.02],
                [0.1, 0.1, 0.3],
                [-0.1, -0.1, 0.1],
                [0.08, -0.06, 0.25],
            ] {
                let (p, q) = (cam.project(g).unwrap().pixel, off.project(g).unwrap().pixel);
                worst = worst.max(((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt());
            }
            // Off, but by a hand calibration's few pixels, not tens.
            assert!(
                worst > 1.0 && worst < 15.0,
                "{name}: worst error {worst:.2} px"
            );
        }
    }
}
