//! The training and held-out images of `train-encoder` and `binding`: renders, patch roles
//! and labels from `slotscope frames` folders, and with `--positions` each image's object
//! positions.

use super::positions::{object_positions, POSITION_ROLES};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use slotscope_core::encoders::supervision::slot_of;
use slotscope_core::encoders::{preprocess_u8, IMAGE_SIZE, PATCHES};
use slotscope_core::segmentation::ObjectClass;
use std::path::PathBuf;

const PIXELS: usize = IMAGE_SIZE * IMAGE_SIZE * 3;
/// Images (one camera each) with their patch roles, from one or more frames folders.
pub struct ImageSet {
    pub(super) rgb: Vec<u8>,
    /// Slot role per patch ([`slot_of`]).
    roles: Vec<u32>,
    /// Object class per patch (for the binding IoU).
    pub(super) labels: Vec<ObjectClass>,
    /// (folder's env, camera index) of each image.
    pub(super) source: Vec<(String, usize)>,
    /// Per image, with positions: the cube's and the goal's world position (xyz, xyz).
    pos: Vec<[f32; 6]>,
    /// Per image, with positions: 1 where the cube / the goal is in view (has a patch).
    seen: Vec<[f32; 2]>,
}

impl ImageSet {
    pub fn len(&self) -> usize {
        self.source.len()
    }

    pub fn is_empty(&self) -> bool {
        self.source.is_empty()
    }

    /// Every `stride`-th step of every shard of `dirs`, both cameras; with `positions` (one
    /// state-features folder per frames folder, or none) each image's object positions too.
    pub fn load(
        dirs: &[PathBuf],
        stride: usize,
        max_per_dir: Option<usize>,
        positions: &[PathBuf],
    ) -> Result<ImageSet> {
        if !positions.is_empty() && positions.len() != dirs.len() {
            bail!(
                "--positions: {} folders for {} --frames folders; pass one `features --encoder state` folder per --frames folder, in the same order",
                positions.len(),
                dirs.len()
            );
        }
        let mut set = ImageSet {
            rgb: Vec::new(),
            roles: Vec::new(),
            labels: Vec::new(),
            source: Vec::new(),
            pos: Vec::new(),
            seen: Vec::new(),
        };
        for (di, dir) in dirs.iter().enumerate() {
            let manifest: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(dir.join("frames.json")).with_context(|| {
                    format!(
                        "{}: no frames.json (make it with `slotscope frames`)",
                        dir.display()
                    )
                })?,
            )?;
            let env = manifest["env"].as_str().unwrap_or("?").to_owned();
            let mut shards = crate::data::shards(dir)?;
            if let Some(n) = max_per_dir {
                shards.truncate(n);
            }
            for path in shards {
                let t = candle_core::safetensors::load(&path, &Device::Cpu)
                    .with_context(|| format!("cannot read {}", path.display()))?;
                let (rgb, labels) = match (t.get("rgb"), t.get("labels")) {
                    (Some(r), Some(l)) => (r, l),
                    _ => bail!("{}: not a frames shard (no rgb/labels)", path.display()),
                };
                let (steps, cams, _, _, _) = rgb.dims5()?;
                let objects = match positions.get(di) {
                    Some(p) => Some(object_positions(
                        &t,
                        &p.join(path.file_name().unwrap()),
                        steps,
                    )?),
                    None => None,
                };
                let rgb = rgb.flatten_all()?.to_vec1::<u8>()?;
                let labels = labels.flatten_all()?.to_vec1::<u8>()?;
                for s in (0..steps).step_by(stride.max(1)) {
                    for c in 0..cams {
                        let i = s * cams + c;
                        set.rgb
                            .extend_from_slice(&rgb[i * PIXELS..(i + 1) * PIXELS]);
                        let mut seen = [0f32; 2];
                        for &l in &labels[i * PATCHES..(i + 1) * PATCHES] {
                            let class = ObjectClass::ALL[l as usize];
                            set.labels.push(class);
                            set.roles.push(slot_of(class) as u32);
                            for (k, role) in POSITION_ROLES.iter().enumerate() {
                                if class == *role {
                                    seen[k] = 1.0;
                                }
                            }
                        }
                        if let Some(o) = &objects {
                            set.pos.push(o[s]);
                            set.seen.push(seen);
                        }
                        set.source.push((env.clone(), c));
                    }
                }
            }
        }
        Ok(set)
    }

    pub(super) fn batch(&self, idx: &[usize], dev: &Device) -> Result<(Tensor, Tensor)> {
        let mut rgb = Vec::with_capacity(idx.len() * PIXELS);
        let mut roles = Vec::with_capacity(idx.len() * PATCHES);
        for &i in idx {
            rgb.extend_from_slice(&self.rgb[i * PIXELS..(i + 1) * PIXELS]);
            roles.extend_from_slice(&self.roles[i * PATCHES..(i + 1) * PATCHES]);
        }
        let s = IMAGE_SIZE;
        let pixels = preprocess_u8(&Tensor::from_vec(rgb, (idx.len(), s, s, 3), dev)?)?;
        Ok((pixels, Tensor::from_vec(roles, (idx.len(), PATCHES), dev)?))
    }

    pub(super) fn has_positions(&self) -> bool {
        !self.pos.is_empty()
    }

    /// Mean and std of each position coordinate over the images where its object is in view.
    pub(super) fn position_stats(&self) -> ([f32; 6], [f32; 6]) {
        let (mut sum, mut sq, mut n) = ([0f64; 6], [0f64; 6], [0f64; 6]);
        for (p, seen) in self.pos.iter().zip(&self.seen) {
            for j in 0..6 {
                let w = seen[j / 3] as f64;
                sum[j] += w * p[j] as f64;
                sq[j] += w * (p[j] as f64).powi(2);
                n[j] += w;
            }
        }
        let mean: [f32; 6] = std::array::from_fn(|j| (sum[j] / n[j].max(1.0)) as f32);
        let std: [f32; 6] = std::array::from_fn(|j| {
            let m = sum[j] / n[j].max(1.0);
            ((sq[j] / n[j].max(1.0) - m * m).max(0.0).sqrt() as f32).max(1e-3)
        });
        (mean, std)
    }

    /// The position term's inputs for `idx`: z-scored positions `[B, 6]`, in view `[B, 2]`,
    /// and 1 for the base camera's images `[B, 1]`.
    pub(super) fn targets(
        &self,
        idx: &[usize],
        stats: &([f32; 6], [f32; 6]),
        dev: &Device,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let mut pos = Vec::with_capacity(idx.len() * 6);
        let mut seen = Vec::with_capacity(idx.len() * 2);
        let mut base = Vec::with_capacity(idx.len());
        for &i in idx {
            pos.extend((0..6).map(|j| (self.pos[i][j] - stats.0[j]) / stats.1[j]));
            seen.extend_from_slice(&self.seen[i]);
            base.push(if self.source[i].1 == 0 { 1f32 } else { 0.0 });
        }
        let b = idx.len();
        Ok((
            Tensor::from_vec(pos, (b, 6), dev)?,
            Tensor::from_vec(seen, (b, 2), dev)?,
            Tensor::from_vec(base, (b, 1), dev)?,
        ))
    }

    pub(super) fn role_counts(&self) -> [u64; 7] {
        let mut c = [0u64; 7];
        for &r in &self.roles {
            c[r as usize] += 1;
        }
        c
    }
}
