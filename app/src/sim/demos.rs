//! Reading motion-planner demos (ManiSkill trajectory files) through `slotscope_sim.demos`.

use super::python::{self, PyResultExt};
use anyhow::Result;
use pyo3::prelude::*;
use std::path::Path;

pub fn load_demos(dir: &Path) -> Result<Vec<(u64, Vec<[f32; 8]>)>> {
    python::init()?;
    super::with_sim(|py| {
        let m = py.import("slotscope_sim.demos").py(py)?;
        let list = m
            .call_method1("load", (dir.to_string_lossy().as_ref(),))
            .py(py)?;
        let mut out = Vec::new();
        for item in list.try_iter()? {
            let (seed, actions): (u64, numpy::PyReadonlyArray2<'_, f32>) = item?.extract()?;
            let a = actions.as_array();
            out.push((
                seed,
                a.rows()
                    .into_iter()
                    .map(|r| std::array::from_fn(|i| r[i]))
                    .collect(),
            ));
        }
        Ok(out)
    })
}

/// `(seed, kept, steps)` of every seed a `demos --out` folder has tried (`attempted.json`,
/// after moving unreadable parts of a killed run aside).
pub fn attempted(dir: &Path) -> Result<Vec<(u64, bool, u32)>> {
    python::init()?;
    super::with_sim(|py| {
        let m = py.import("slotscope_sim.demos").py(py)?;
        Ok(
            m.call_method1("attempted", (dir.to_string_lossy().as_ref(),))
                .py(py)?
                .extract()?,
        )
    })
}

/// ManiSkill's motion planner recording successful demos into one new part file.
pub struct DemoWriter(Py<PyAny>);

impl DemoWriter {
    pub fn open(env: super::EnvId, dir: &Path, first_seed: u64) -> Result<DemoWriter> {
        python::init()?;
        super::with_sim(|py| {
            let m = py.import("slotscope_sim.demos").py(py)?;
            let w = m
                .getattr("DemoWriter")?
                .call1((env.as_str(), dir.to_string_lossy().as_ref(), first_seed))
                .py(py)?;
            Ok(DemoWriter(w.unbind()))
        })
    }

    /// Plans and records one seed: whether it was kept (the plan succeeded) and its steps.
    pub fn record(&self, seed: u64) -> Result<(bool, u32)> {
        super::with_sim(|py| {
            Ok(self
                .0
                .bind(py)
                .call_method1("record", (seed,))
                .py(py)?
                .extract()?)
        })
    }

    pub fn close(self) -> Result<()> {
        super::with_sim(|py| {
            self.0.bind(py).call_method0("close").py(py)?;
            Ok(())
        })
    }
}

/// The env a `demos --out` folder (or one trajectory file) was recorded on, from its
/// ManiSkill `.json` (`env_info.env_id`); `None` when there is no readable one.
pub fn demos_env(demos: &Path) -> Option<String> {
    let json = if demos.is_dir() {
        let mut parts: Vec<_> = std::fs::read_dir(demos)
            .ok()?
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.extension().is_some_and(|x| x == "json")
                    && p.file_name()
                        .is_some_and(|n| n.to_string_lossy().starts_with("part-"))
            })
            .collect();
        parts.sort();
        parts.into_iter().next()?
    } else {
        demos.with_extension("json")
    };
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(json).ok()?).ok()?;
    let id = v["env_info"]["env_id"].as_str()?;
    Some(id.strip_prefix("Slotscope").unwrap_or(id).to_owned())
}

/// Refuses replaying demos in another env than theirs (their actions would play out on the
/// wrong task and every replay would fail): the one-line cause and the `--env` to pass.
pub fn check_demos_env(demos: &Path, env: super::EnvId) -> Result<()> {
    match demos_env(demos) {
        Some(id) if id != env.as_str() => anyhow::bail!(
            "{} holds {id} demos, not {env}: pass --env {id}",
            demos.display()
        ),
        _ => Ok(()),
    }
}
