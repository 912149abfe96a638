//! Python dicts of numpy arrays → core types. Each buffer is copied exactly once.

use anyhow::{bail, Context, Result};
use numpy::{PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use slotscope_core::{
    Action, Camera, CameraFrame, ObjectClass, Observation, Pose, Rigid, Segment, SegmentationMap,
};

fn item<'py>(d: &Bound<'py, PyDict>, key: &str) -> Result<Bound<'py, PyAny>> {
    d.get_item(key)?
        .with_context(|| format!("observation has no {key:?}"))
}

fn fixed<const N: usize>(v: &Bound<'_, PyAny>, what: &str) -> Result<[f32; N]> {
    let a: PyReadonlyArray1<'_, f32> = v.extract().map_err(|e| anyhow::anyhow!("{what}: {e}"))?;
    let s = a.as_slice()?;
    if s.len() < N {
        bail!("{what}: expected at least {N} values, got {}", s.len());
    }
    Ok(std::array::from_fn(|i| s[i]))
}

fn mat<const R: usize, const C: usize>(v: &Bound<'_, PyAny>, what: &str) -> Result<[[f64; C]; R]> {
    let a: PyReadonlyArray2<'_, f64> = v.extract().map_err(|e| anyhow::anyhow!("{what}: {e}"))?;
    if a.shape() != [R, C] {
        bail!("{what}: expected {R}×{C}, got {:?}", a.shape());
    }
    let a = a.as_array();
    Ok(std::array::from_fn(|r| std::array::from_fn(|c| a[[r, c]])))
}

pub fn observation(obs: &Bound<'_, PyAny>) -> Result<Observation> {
    let d = obs.cast::<PyDict>().map_err(|e| anyhow::anyhow!("{e}"))?;
    let cams = item(d, "cameras")?;
    let cams = cams.cast::<PyDict>().map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut cameras = Vec::with_capacity(cams.len());
    for (name, cam) in cams.iter() {
        let name: String = name.extract()?;
        let cam = cam.cast::<PyDict>().map_err(|e| anyhow::anyhow!("{e}"))?;
        let rgb: PyReadonlyArray3<'_, u8> = item(cam, "rgb")?
            .extract()
            .map_err(|e| anyhow::anyhow!("{name} rgb: {e}"))?;
        let seg: PyReadonlyArray2<'_, u16> = item(cam, "segmentation")?
            .extract()
            .map_err(|e| anyhow::anyhow!("{name} segmentation: {e}"))?;
        // Width and height of the camera model; an unrendered step has empty pixels.
        let (w, h): (usize, usize) = item(cam, "size")?.extract()?;
        let [rh, rw, c] = <[usize; 3]>::try_from(rgb.shape()).unwrap();
        let rendered = (rh, rw) == (h, w) && c == 3 && seg.shape() == [h, w];
        let unrendered = rh * rw == 0 && seg.shape().iter().product::<usize>() == 0;
        if !rendered && !unrendered {
            bail!(
                "{name}: rgb {:?} and segmentation {:?} disagree with the camera's {w}×{h}",
                rgb.shape(),
                seg.shape()
            );
        }
        let camera = Camera {
            width: w as u32,
            height: h as u32,
            intrinsics: mat::<3, 3>(&item(cam, "intrinsics")?, "intrinsics")?,
            world_to_camera: Rigid::from_3x4(&mat::<3, 4>(
                &item(cam, "extrinsics")?,
                "extrinsics",
            )?),
        };
        cameras.push(CameraFrame {
            name,
            camera,
            rgb: rgb.as_slice().context("rgb must be contiguous")?.to_vec(),
            segmentation: seg
                .as_slice()
                .context("segmentation must be contiguous")?
                .to_vec(),
        });
    }
    let q: [f32; 9] = fixed(&item(d, "qpos")?, "qpos")?;
    let objects = poses(&item(d, "objects")?, "objects")?;
    let links = match d.get_item("links")? {
        Some(v) => poses(&v, "links")?,
        None => Vec::new(),
    };
    Ok(Observation {
        cameras,
        objects,
        links,
        qpos: std::array::from_fn(|i| q[i]),
        fingers: [q[7], q[8]],
        tcp: Pose::from_raw(fixed(&item(d, "tcp_pose")?, "tcp_pose")?),
        goal: fixed(&item(d, "goal")?, "goal")?,
        is_grasped: item(d, "is_grasped")?.extract()?,
        success: item(d, "success")?.extract()?,
        elapsed_steps: item(d, "elapsed_steps")?.extract()?,
    })
}

/// `[n, 7]` float32 raw poses (position, `[w, x, y, z]`) → poses.
pub fn poses(v: &Bound<'_, PyAny>, what: &str) -> Result<Vec<Pose>> {
    let a: PyReadonlyArray2<'_, f32> = v.extract().map_err(|e| anyhow::anyhow!("{what}: {e}"))?;
    if a.shape()[1] != 7 {
        bail!("{what}: expected [n, 7] poses, got {:?}", a.shape());
    }
    Ok(a.as_array()
        .rows()
        .into_iter()
        .map(|r| Pose::from_raw(std::array::from_fn(|i| r[i])))
        .collect())
}

pub fn segmentation_map(v: &Bound<'_, PyAny>) -> Result<SegmentationMap> {
    let d = v.cast::<PyDict>().map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut segments = Vec::with_capacity(d.len());
    for (id, entry) in d.iter() {
        let (name, class): (String, String) = entry.extract()?;
        segments.push(Segment {
            id: id.extract()?,
            name,
            class: ObjectClass::parse(&class),
        });
    }
    segments.sort_by_key(|s| s.id);
    Ok(SegmentationMap { segments })
}

pub fn actions(v: &Bound<'_, PyAny>) -> Result<Vec<Action>> {
    let a: PyReadonlyArray2<'_, f32> = v.extract().map_err(|e| anyhow::anyhow!("actions: {e}"))?;
    if a.shape()[1] != 8 {
        bail!("expected 8-dim actions, got {:?}", a.shape());
    }
    Ok(a.as_array()
        .rows()
        .into_iter()
        .map(|r| std::array::from_fn(|i| r[i]))
        .collect())
}

pub fn f32_vec(v: &Bound<'_, PyAny>) -> Result<Vec<f32>> {
    let a: PyReadonlyArray1<'_, f32> = v.extract().map_err(|e| anyhow::anyhow!("state: {e}"))?;
    Ok(a.as_slice()?.to_vec())
}
