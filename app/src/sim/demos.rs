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
