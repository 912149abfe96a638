//! Episodes in ManiSkill's trajectory format (`slotscope_sim.trajectory`): written by
//! `record` and `eval` beside their recordings, read back by `replay`.

use super::{convert, with_sim, Sim};
use crate::sim::python::{self, PyResultExt};
use anyhow::Result;
use pyo3::prelude::*;
use slotscope_core::Action;
use std::path::Path;

/// `<stem>.h5` + `<stem>.json`, open for appending episodes.
pub struct TrajectoryWriter {
    writer: Py<PyAny>,
}

impl TrajectoryWriter {
    pub fn create(stem: &Path, env: super::EnvId, max_steps: u32, desc: &str) -> Result<Self> {
        python::init()?;
        with_sim(|py| {
            let m = py.import("slotscope_sim.trajectory").py(py)?;
            let w = m
                .getattr("TrajectoryWriter")?
                .call1((
                    stem.to_string_lossy().as_ref(),
                    env.as_str(),
                    max_steps,
                    desc,
                ))
                .py(py)?;
            Ok(TrajectoryWriter { writer: w.unbind() })
        })
    }

    /// Writes the episode `sim` ran since its last reset, with slotscope's fields (JSON).
    pub fn add(&self, sim: &Sim, seed: u64, meta: &serde_json::Value) -> Result<()> {
        with_sim(|py| {
            self.writer
                .bind(py)
                .call_method1("add", (sim.session(py), seed, meta.to_string()))
                .py(py)?;
            Ok(())
        })
    }
}

impl Drop for TrajectoryWriter {
    fn drop(&mut self) {
        with_sim(|py| {
            let _ = self.writer.bind(py).call_method0("close");
        });
    }
}

/// One episode listed in a trajectory file's JSON.
#[derive(Clone, Debug)]
pub struct EpisodeEntry {
    pub id: u64,
    pub seed: u64,
    pub steps: u32,
    pub success: bool,
    /// slotscope's taxonomy label (empty for files from elsewhere, e.g. ManiSkill demos).
    pub label: String,
}

/// The env id and the episodes of a trajectory file.
pub fn list(h5: &Path) -> Result<(String, Vec<EpisodeEntry>)> {
    python::init()?;
    with_sim(|py| {
        let m = py.import("slotscope_sim.trajectory").py(py)?;
        let (env, eps): (String, Vec<(u64, u64, u32, bool, String)>) = m
            .call_method1("episodes", (h5.to_string_lossy().as_ref(),))
            .py(py)?
            .extract()?;
        Ok((
            env,
            eps.into_iter()
                .map(|(id, seed, steps, success, label)| EpisodeEntry {
                    id,
                    seed,
                    steps,
                    success,
                    label,
                })
                .collect(),
        ))
    })
}

/// One recorded episode: its actions, and its env states to compare a replay with.
pub struct Recorded {
    rec: Py<PyAny>,
    pub actions: Vec<Action>,
}

impl Recorded {
    pub fn open(h5: &Path, id: u64) -> Result<Recorded> {
        use anyhow::Context;
        with_sim(|py| -> Result<Recorded> {
            let m = py.import("slotscope_sim.trajectory").py(py)?;
            let rec = m
                .getattr("Recorded")?
                .call1((h5.to_string_lossy().as_ref(), id))
                .py(py)?;
            let actions = convert::actions(&rec.getattr("actions")?)?;
            Ok(Recorded {
                rec: rec.unbind(),
                actions,
            })
        })
        .with_context(|| {
            format!(
                "cannot read episode {id} of the trajectory file {}",
                h5.display()
            )
        })
    }

    /// Max |live − recorded| over the env state at step `t`; `None` when the file holds no states.
    pub fn state_diff(&self, sim: &Sim, t: u32) -> Result<Option<f64>> {
        with_sim(|py| {
            let d: f64 = self
                .rec
                .bind(py)
                .call_method1("state_diff", (sim.session(py), t))
                .py(py)?
                .extract()?;
            Ok((d >= 0.0).then_some(d))
        })
    }
}

/// `(seed, policy)` of every episode of a trajectory file that reads back whole: what a
/// resumed eval may keep (a kill inside an HDF5 write can tear the file).
pub fn readable(h5: &Path) -> Result<std::collections::HashSet<(u64, String)>> {
    python::init()?;
    with_sim(|py| {
        let m = py.import("slotscope_sim.trajectory").py(py)?;
        let eps: Vec<(u64, String)> = m
            .call_method1("readable", (h5.to_string_lossy().as_ref(),))
            .py(py)?
            .extract()?;
        Ok(eps.into_iter().collect())
    })
}

/// Concatenates trajectory files into `<stem>.h5/.json` (shard merges); returns the episode
/// count. An episode no part holds readable is left out, with a warning that names the parts.
pub fn merge(parts: &[std::path::PathBuf], stem: &Path) -> Result<usize> {
    python::init()?;
    let (n, lost): (usize, usize) = with_sim(|py| {
        let m = py.import("slotscope_sim.trajectory").py(py)?;
        let parts: Vec<String> = parts
            .iter()
            .map(|p| p.to_string_lossy().into_owned())
            .collect();
        Ok::<_, anyhow::Error>(
            m.call_method1("merge", (parts, stem.to_string_lossy().as_ref()))
                .py(py)?
                .extract()?,
        )
    })?;
    if lost > 0 {
        eprintln!(
            "warning: {lost} episode(s) of {} have no readable trajectory (a file torn by a kill); \
             {} holds the other {n}",
            parts
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
            stem.with_extension("h5").display()
        );
    }
    Ok(n)
}
