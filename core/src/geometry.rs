//! Pinhole camera geometry in the simulator's conventions.
//!
//! ManiSkill hands us, per camera, an OpenCV intrinsic matrix `K` and a 3×4 extrinsic
//! `[R|t]` mapping world points to camera coordinates (x right, y down, z forward).
//! Projection is `[u·w, v·w, w] = K · (R·X + t)`, pixel (0,0) at the top-left corner of
//! the first pixel, principal point at (W/2, H/2). The 2D goal token is this projection
//! normalised by the image size, so the math lives here and nowhere else.

use serde::{Deserialize, Serialize};

pub type Vec3 = [f64; 3];
pub type Mat3 = [[f64; 3]; 3];

/// A rigid transform `p' = R·p + t` (row-major `R`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rigid {
    pub rotation: Mat3,
    pub translation: Vec3,
}

impl Rigid {
    pub const IDENTITY: Rigid = Rigid {
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation: [0.0; 3],
    };

    /// From a row-major 3×4 `[R|t]`, the layout of ManiSkill's `extrinsic_cv`.
    pub fn from_3x4(m: &[[f64; 4]; 3]) -> Rigid {
        let mut rotation = [[0.0; 3]; 3];
        let mut translation = [0.0; 3];
        for r in 0..3 {
            rotation[r] = [m[r][0], m[r][1], m[r][2]];
            translation[r] = m[r][3];
        }
        Rigid {
            rotation,
            translation,
        }
    }

    pub fn to_3x4(&self) -> [[f64; 4]; 3] {
        let mut m = [[0.0; 4]; 3];
        for r in 0..3 {
            m[r] = [
                self.rotation[r][0],
                self.rotation[r][1],
                self.rotation[r][2],
                self.translation[r],
            ];
        }
        m
    }

    /// From a position and a unit quaternion in SAPIEN's `[w, x, y, z]` order.
    pub fn from_pose(p: Vec3, q_wxyz: [f64; 4]) -> Rigid {
        Rigid {
            rotation: quat_to_mat(q_wxyz),
            translation: p,
        }
    }

    pub fn apply(&self, p: Vec3) -> Vec3 {
        let r = &self.rotation;
        let t = &self.translation;
        [
            r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + t[0],
            r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + t[1],
            r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + t[2],
        ]
    }

    /// The inverse transform (assumes `R` is a rotation).
    pub fn inverse(&self) -> Rigid {
        let rt = transpose(&self.rotation);
        let t = mat_vec(&rt, self.translation);
        Rigid {
            rotation: rt,
            translation: [-t[0], -t[1], -t[2]],
        }
    }

    pub fn compose(&self, inner: &Rigid) -> Rigid {
        Rigid {
            rotation: mat_mul(&self.rotation, &inner.rotation),
            translation: self.apply(inner.translation),
        }
    }

    /// The rotation as a unit quaternion `[w, x, y, z]`.
    pub fn quaternion_wxyz(&self) -> [f64; 4] {
        mat_to_quat(&self.rotation)
    }
}

/// A camera as the simulator reports it: image size, `K`, and world→camera (OpenCV axes).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    /// Row-major OpenCV intrinsics.
    pub intrinsics: Mat3,
    /// World → camera, OpenCV axes (x right, y down, z forward).
    pub world_to_camera: Rigid,
}

/// A world point's image: pixel coordinates and depth along the optical axis (metres).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    pub pixel: [f64; 2],
    pub depth: f64,
}

impl Projection {
    /// Whether the pixel falls inside a `width`×`height` image.
    pub fn in_image(&self, width: u32, height: u32) -> bool {
        let [u, v] = self.pixel;
        self.depth > 0.0 && u >= 0.0 && v >= 0.0 && u < width as f64 && v < height as f64
    }
}

impl Camera {
    /// A camera at `eye` looking at `target` with the world z axis up, vertical field of
    /// view `fov_y` (radians): the same construction as ManiSkill's `look_at` + `CameraConfig`.
    pub fn look_at(eye: Vec3, target: Vec3, fov_y: f64, width: u32, height: u32) -> Camera {
        let forward = normalize(sub(target, eye));
        let right = normalize(cross(forward, [0.0, 0.0, 1.0]));
        let down = cross(forward, right);
        // Rows of R are the camera axes (right, down, forward) in world coordinates.
        let rotation = [right, down, forward];
        let t = mat_vec(&rotation, eye);
        let f = (height as f64 / 2.0) / (fov_y / 2.0).tan();
        Camera {
            width,
            height,
            intrinsics: [
                [f, 0.0, width as f64 / 2.0],
                [0.0, f, height as f64 / 2.0],
                [0.0, 0.0, 1.0],
            ],
            world_to_camera: Rigid {
                rotation,
                translation: [-t[0], -t[1], -t[2]],
            },
        }
    }

    /// Projects a world point. `None` when it lies behind (or on) the camera plane.
    pub fn project(&self, world: Vec3) -> Option<Projection> {
        let c = self.world_to_camera.apply(world);
        if c[2] <= 1e-9 {
            return None;
        }
        let k = &self.intrinsics;
        let u = (k[0][0] * c[0] + k[0][1] * c[1]) / c[2] + k[0][2];
        let v = (k[1][1] * c[1]) / c[2] + k[1][2];
        Some(Projection {
            pixel: [u, v],
            depth: c[2],
        })
    }

    /// The pixel divided by the image size: the 2D goal token's `[u, v]` in [0, 1] when visible.
    pub fn project_normalized(&self, world: Vec3) -> Option<[f64; 2]> {
        self.project(world).map(|p| {
            [
                p.pixel[0] / self.width as f64,
                p.pixel[1] / self.height as f64,
            ]
        })
    }

    /// Inverse of [`Camera::project`]: the world point at `depth` behind `pixel`.
    pub fn unproject(&self, pixel: [f64; 2], depth: f64) -> Vec3 {
        let k = &self.intrinsics;
        let y = (pixel[1] - k[1][2]) / k[1][1];
        let x = (pixel[0] - k[0][2] - k[0][1] * y) / k[0][0];
        self.world_to_camera
            .inverse()
            .apply([x * depth, y * depth, depth])
    }

    /// Camera → world: the camera's pose, as a viewer's `Transform3D` wants it.
    pub fn camera_to_world(&self) -> Rigid {
        self.world_to_camera.inverse()
    }

    /// `[fx, fy]` and `[cx, cy]`.
    pub fn focal_and_principal(&self) -> ([f64; 2], [f64; 2]) {
        let k = &self.intrinsics;
        ([k[0][0], k[1][1]], [k[0][2], k[1][2]])
    }
}

pub fn quat_to_mat(q: [f64; 4]) -> Mat3 {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let [w, x, y, z] = [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// Rotation matrix → unit quaternion `[w, x, y, z]` with `w ≥ 0` (Shepperd's method).
pub fn mat_to_quat(m: &Mat3) -> [f64; 4] {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            0.25 * s,
            (m[2][1] - m[1][2]) / s,
            (m[0][2] - m[2][0]) / s,
            (m[1][0] - m[0][1]) / s,
        ]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        [
            (m[2][1] - m[1][2]) / s,
            0.25 * s,
            (m[0][1] + m[1][0]) / s,
            (m[0][2] + m[2][0]) / s,
        ]
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        [
            (m[0][2] - m[2][0]) / s,
            (m[0][1] + m[1][0]) / s,
            0.25 * s,
            (m[1][2] + m[2][1]) / s,
        ]
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        [
            (m[1][0] - m[0][1]) / s,
            (m[0][2] + m[2][0]) / s,
            (m[1][2] + m[2][1]) / s,
            0.25 * s,
        ]
    };
    if q[0] < 0.0 {
        [-q[0], -q[1], -q[2], -q[3]]
    } else {
        q
    }
}

pub fn distance(a: Vec3, b: Vec3) -> f64 {
    let d = sub(a, b);
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn normalize(a: Vec3) -> Vec3 {
    let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}

fn transpose(m: &Mat3) -> Mat3 {
    let mut t = [[0.0; 3]; 3];
    for (r, row) in m.iter().enumerate() {
        for (c, v) in row.iter().enumerate() {
            t[c][r] = *v;
        }
    }
    t
}

fn mat_vec(m: &Mat3, v: Vec3) -> Vec3 {
    [
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    ]
}

fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut m = [[0.0; 3]; 3];
    for r in 0..3 {
        for c in 0..3 {
            m[r][c] = (0..3).map(|k| a[r][k] * b[k][c]).sum();
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    /// A camera 1 m above the origin looking straight down, computed by hand:
    /// camera x (right) = world +x, camera y (down) = world −y, forward = world −z.
    fn overhead() -> Camera {
        Camera {
            width: 224,
            height: 224,
            intrinsics: [[100.0, 0.0, 112.0], [0.0, 100.0, 112.0], [0.0, 0.0, 1.0]],
            world_to_camera: Rigid {
                rotation: [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
                translation: [0.0, 0.0, 1.0],
            },
        }
    }

    #[test]
    fn projects_hand_computed_points() {
        let cam = overhead();
        // The origin is 1 m in front of the camera, on the optical axis.
        let p = cam.project([0.0, 0.0, 0.0]).unwrap();
        assert_eq!(p.pixel, [112.0, 112.0]);
        assert_eq!(p.depth, 1.0);
        // (0.1, 0.2, 0.5): camera coords (0.1, −0.2, 0.5) → u = 100·0.2 + 112, v = −100·0.4 + 112.
        let p = cam.project([0.1, 0.2, 0.5]).unwrap();
        assert!(
            close(p.pixel[0], 132.0, 1e-12) && close(p.pixel[1], 72.0, 1e-12),
            "{p:?}"
        );
        assert!(close(p.depth, 0.5, 1e-12));
        let n = cam.project_normalized([0.1, 0.2, 0.5]).unwrap();
        assert!(close(n[0], 132.0 / 224.0, 1e-12) && close(n[1], 72.0 / 224.0, 1e-12));
        assert!(p.in_image(224, 224));
    }

    #[test]
    fn points_behind_the_camera_do_not_project() {
        assert!(overhead().project([0.0, 0.0, 2.0]).is_none());
        assert!(overhead().project([0.0, 0.0, 1.0]).is_none());
    }

    #[test]
    fn look_at_matches_maniskill_base_camera() {
        // ManiSkill's base_camera: eye (0.3, 0, 0.6) → target (−0.1, 0, 0.1), fov π/2, 128².
        let cam = Camera::look_at(
            [0.3, 0.0, 0.6],
            [-0.1, 0.0, 0.1],
            std::f64::consts::FRAC_PI_2,
            128,
            128,
        );
        assert!(close(cam.intrinsics[0][0], 64.0, 1e-9));
        // The target lies on the optical axis: the image centre.
        let p = cam.project([-0.1, 0.0, 0.1]).unwrap();
        assert!(
            close(p.pixel[0], 64.0, 1e-9) && close(p.pixel[1], 64.0, 1e-9),
            "{p:?}"
        );
        // The camera faces −x, so world +y lies on the image's right.
        let right = cam.project([-0.1, 0.1, 0.1]).unwrap();
        assert!(right.pixel[0] > 64.0);
        // Higher points appear higher in the image (smaller v).
        let up = cam.project([-0.1, 0.0, 0.2]).unwrap();
        assert!(up.pixel[1] < 64.0);
    }

    #[test]
    fn project_unproject_round_trip() {
        let cam = Camera::look_at([0.35, 0.45, 0.45], [0.0, 0.0, 0.1], 1.0, 224, 224);
        for p in [[0.0, 0.0, 0.02], [0.1, -0.1, 0.3], [-0.08, 0.05, 0.15]] {
            let proj = cam.project(p).unwrap();
            let back = cam.unproject(proj.pixel, proj.depth);
            assert!(distance(p, back) < 1e-12, "{p:?} → {back:?}");
        }
    }

    #[test]
    fn rigid_inverse_and_3x4_round_trip() {
        let q = [0.9, 0.1, -0.3, 0.2];
        let t = Rigid::from_pose([0.1, -0.2, 0.3], q);
        let id = t.compose(&t.inverse());
        for r in 0..3 {
            for c in 0..3 {
                assert!(close(
                    id.rotation[r][c],
                    if r == c { 1.0 } else { 0.0 },
                    1e-12
                ));
            }
            assert!(close(id.translation[r], 0.0, 1e-12));
        }
        assert_eq!(Rigid::from_3x4(&t.to_3x4()), t);
    }

    #[test]
    fn quaternion_round_trip() {
        for q in [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.5, 0.5, -0.5, 0.5],
            [0.2, -0.7, 0.1, 0.6],
        ] {
            let n = (q.iter().map(|v: &f64| v * v).sum::<f64>()).sqrt();
            let mut q: [f64; 4] = q.map(|v| v / n);
            if q[0] < 0.0 {
                q = q.map(|v| -v);
            }
            let back = mat_to_quat(&quat_to_mat(q));
            for i in 0..4 {
                assert!(close(q[i], back[i], 1e-12), "{q:?} vs {back:?}");
            }
        }
    }
}
