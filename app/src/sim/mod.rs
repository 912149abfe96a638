//! The simulator, typed: ManiSkill envs with two cameras behind `reset(seed)` / `step(action)`.
//!
//! Python (`sim_py`, package `slotscope_sim`) builds the envs and packs each observation
//! into contiguous numpy arrays; this module copies each buffer once into
//! [`slotscope_core::Observation`].

mod convert;
pub mod demos;
pub mod python;
pub mod trajectory;

use anyhow::{bail, Result};
use pyo3::prelude::*;
use python::PyResultExt;
use slotscope_core::{Action, Observation, RobotMesh, SegmentationMap};

/// One simulator call at a time per process. Python threads interleave at bytecode
/// boundaries, and ManiSkill seeds episodes through torch's global RNG (`fork_rng` +
/// `manual_seed`), so two episodes reset from two Rust threads could mix their seeds.
static SIM_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Runs `f` with the GIL and the simulator to itself (the lock first, then the GIL, always).
pub fn with_sim<R>(f: impl for<'py> FnOnce(Python<'py>) -> R) -> R {
    let _guard = SIM_LOCK
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    Python::attach(f)
}

/// The tasks slotscope knows. The names are ManiSkill's ids.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum EnvId {
    #[value(name = "PickCube-v1")]
    PickCube,
    #[value(name = "StackCube-v1")]
    StackCube,
}

impl EnvId {
    pub fn as_str(self) -> &'static str {
        match self {
            EnvId::PickCube => "PickCube-v1",
            EnvId::StackCube => "StackCube-v1",
        }
    }
}

impl std::fmt::Display for EnvId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How to build an env.
#[derive(Clone, Debug)]
pub struct SimConfig {
    pub env: EnvId,
    /// Square camera resolution: 224 (the paper's) or 128.
    pub resolution: u32,
    /// Show PickCube's goal sphere to the cameras (stock ManiSkill hides it).
    pub show_goal: bool,
    /// ManiSkill's time limit for the env (truncation only; slotscope stops episodes itself).
    pub max_episode_steps: u32,
}

impl SimConfig {
    pub fn new(env: EnvId) -> SimConfig {
        SimConfig {
            env,
            resolution: 224,
            show_goal: true,
            max_episode_steps: 200,
        }
    }
}

/// One live env (one Python `slotscope_sim.Session`).
pub struct Sim {
    session: Py<PyAny>,
    config: SimConfig,
    segmentation: SegmentationMap,
    cameras: Vec<String>,
    robot_meshes: Vec<RobotMesh>,
}

impl Sim {
    /// Env steps per second of `actions` replayed by a plain Python loop on this session
    /// (`slotscope_sim.bench`), the bridge-free baseline of `bench sim`.
    pub fn python_steps_per_second(
        &self,
        actions: &[[f32; 8]],
        seed: u64,
        warmup: u32,
        steps: u32,
    ) -> Result<f64> {
        with_sim(|py| {
            let bench = py.import("slotscope_sim.bench").py(py)?;
            let flat: Vec<f32> = actions.iter().flatten().copied().collect();
            let arr = numpy::PyArray1::from_vec(py, flat);
            Ok(bench
                .call_method1(
                    "steps_per_second",
                    (self.session(py), arr, seed, warmup, steps),
                )
                .py(py)?
                .extract()?)
        })
    }

    pub fn new(config: SimConfig) -> Result<Sim> {
        python::init()?;
        with_sim(|py| {
            let module = py.import("slotscope_sim").py(py)?;
            let kwargs = pyo3::types::PyDict::new(py);
            kwargs.set_item("resolution", config.resolution)?;
            kwargs.set_item("show_goal", config.show_goal)?;
            kwargs.set_item("max_episode_steps", config.max_episode_steps)?;
            let session = module
                .getattr("Session")?
                .call((config.env.as_str(),), Some(&kwargs))
                .py(py)?;
            let segmentation = convert::segmentation_map(&session.getattr("segmentation")?)?;
            let cameras: Vec<String> = session.getattr("camera_names")?.extract()?;
            type Row = (usize, String, std::path::PathBuf, [f32; 3], [f32; 4]);
            let rows: Vec<Row> = session.call_method0("robot_meshes").py(py)?.extract()?;
            let robot_meshes = rows
                .into_iter()
                .map(|(link, name, path, offset, rotation)| RobotMesh {
                    link,
                    name,
                    path,
                    offset,
                    rotation,
                })
                .collect();
            Ok(Sim {
                session: session.unbind(),
                config,
                segmentation,
                cameras,
                robot_meshes,
            })
        })
    }

    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// Simulator id → object, fixed for the life of this env.
    pub fn segmentation(&self) -> &SegmentationMap {
        &self.segmentation
    }

    /// The Python session object (for code that must run next to it, e.g. benchmarks).
    pub fn session<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        self.session.bind(py).clone()
    }

    /// The robot's link meshes (the 3D scene's robot).
    pub fn robot_meshes(&self) -> &[RobotMesh] {
        &self.robot_meshes
    }

    pub fn camera_names(&self) -> &[String] {
        &self.cameras
    }

    /// Whether the next observations (`reset`, `step`) render the cameras (the default).
    /// Unrendered ones keep the camera models with empty pixels: physics alone.
    pub fn set_render(&mut self, render: bool) -> Result<()> {
        with_sim(|py| {
            self.session
                .bind(py)
                .call_method1("set_render", (render,))
                .py(py)?;
            Ok(())
        })
    }

    /// Camera captures (one per rendered step) since this env was made.
    pub fn renders(&self) -> Result<u64> {
        with_sim(|py| Ok(self.session.bind(py).getattr("renders")?.extract()?))
    }

    /// Starts an episode. The same seed always gives the same initial state.
    pub fn reset(&mut self, seed: u64) -> Result<Observation> {
        with_sim(|py| {
            let obs = self
                .session
                .bind(py)
                .call_method1("reset", (seed,))
                .py(py)?;
            convert::observation(&obs)
        })
    }

    /// One control step (5 physics substeps, 0.05 s).
    pub fn step(&mut self, action: &Action) -> Result<Observation> {
        if let Some(i) = action.iter().position(|a| !a.is_finite()) {
            bail!(
                "action component {i} is {}; actions must be finite",
                action[i]
            );
        }
        with_sim(|py| {
            let a = numpy::PyArray1::from_slice(py, action);
            let obs = self.session.bind(py).call_method1("step", (a,)).py(py)?;
            convert::observation(&obs)
        })
    }

    /// Every kept demo of a `slotscope demos` folder, as the observations of its recorded
    /// env states (set, not stepped; unrendered: physics and pixels both skipped), in file
    /// order: `f(seed, actions, observations)`, observation t the one action t was taken from;
    /// for a seed in `skip` (done earlier) no state is set and `observations` is empty.
    pub fn for_each_demo_state(
        &mut self,
        dir: &std::path::Path,
        skip: &[u64],
        mut f: impl FnMut(u64, Vec<Action>, Vec<Observation>) -> Result<std::ops::ControlFlow<()>>,
    ) -> Result<()> {
        with_sim(|py| {
            let m = py.import("slotscope_sim.state").py(py)?;
            let demos = m
                .call_method1(
                    "demo_observations",
                    (
                        self.session.bind(py),
                        dir.to_string_lossy().as_ref(),
                        skip.to_vec(),
                    ),
                )
                .py(py)?;
            for item in demos.try_iter().py(py)? {
                let item = item.py(py)?;
                let (seed, actions, observations): (u64, Bound<'_, PyAny>, Vec<Bound<'_, PyAny>>) =
                    item.extract()?;
                let observations = observations
                    .iter()
                    .map(convert::observation)
                    .collect::<Result<Vec<_>>>()?;
                if f(seed, convert::actions(&actions)?, observations)?.is_break() {
                    break; // the generator replays no further demo
                }
            }
            Ok(())
        })
    }

    /// The full simulator state (flat), for bit-exact comparisons.
    pub fn state(&self) -> Result<Vec<f32>> {
        with_sim(|py| {
            let s = self.session.bind(py).call_method0("state").py(py)?;
            convert::f32_vec(&s)
        })
    }
}

/// The `expert` policy source: ManiSkill's motion-planning solution for `seed`, as the
/// action sequence to step. `None` when the planner itself fails for this seed.
/// The expert's answer from a live episode's current state (`slotscope_sim.counterfactual`).
#[derive(Clone, Debug)]
pub struct Counterfactual {
    /// The planner's next actions from this state (at most the horizon asked for).
    pub expert: Vec<Action>,
    /// The TCP after each of them.
    pub expert_tcp: Vec<[f32; 3]>,
    /// The TCP after each of the policy's chunk actions, from the same state.
    pub policy_tcp: Vec<[f32; 3]>,
    /// False when the planner found no plan from this state.
    pub planned: bool,
}

impl Sim {
    /// Asks the motion planner, in its own env set to this episode's current state, for its
    /// next `horizon` actions, and plays `chunk` there too; this env is only read.
    pub fn counterfactual(
        &self,
        seed: u64,
        chunk: &[Action],
        horizon: usize,
    ) -> Result<Counterfactual> {
        with_sim(|py| {
            let module = py.import("slotscope_sim").py(py)?;
            let flat: Vec<f32> = chunk.iter().flatten().copied().collect();
            let arr = numpy::PyArray1::from_vec(py, flat);
            let res = module
                .call_method1(
                    "counterfactual",
                    (
                        self.config.env.as_str(),
                        seed,
                        self.session(py),
                        arr,
                        horizon,
                    ),
                )
                .py(py)?;
            let (expert, expert_tcp, policy_tcp, planned): (
                Bound<'_, PyAny>,
                numpy::PyReadonlyArray2<'_, f32>,
                numpy::PyReadonlyArray2<'_, f32>,
                bool,
            ) = res.extract()?;
            let rows = |a: &numpy::PyReadonlyArray2<'_, f32>| -> Vec<[f32; 3]> {
                a.as_array()
                    .rows()
                    .into_iter()
                    .map(|r| [r[0], r[1], r[2]])
                    .collect()
            };
            Ok(Counterfactual {
                expert: convert::actions(&expert)?,
                expert_tcp: rows(&expert_tcp),
                policy_tcp: rows(&policy_tcp),
                planned,
            })
        })
    }
}

impl Sim {
    /// Where the TCP would be at each action's joint targets: the Panda's forward kinematics
    /// from the current state (the fingers where they are), without stepping anything.
    pub fn chunk_tcp(&self, chunk: &[Action]) -> Result<Vec<[f32; 3]>> {
        with_sim(|py| {
            let flat: Vec<f32> = chunk.iter().flatten().copied().collect();
            let arr = numpy::PyArray1::from_vec(py, flat);
            let res = self.session(py).call_method1("chunk_tcp", (arr,)).py(py)?;
            let a: numpy::PyReadonlyArray2<'_, f32> = res.extract()?;
            Ok(a.as_array()
                .rows()
                .into_iter()
                .map(|r| [r[0], r[1], r[2]])
                .collect())
        })
    }
}

pub fn plan_expert(env: EnvId, seed: u64) -> Result<Option<Vec<Action>>> {
    python::init()?;
    with_sim(|py| {
        let module = py.import("slotscope_sim").py(py)?;
        let res = module
            .call_method1("plan_expert", (env.as_str(), seed))
            .py(py)?;
        let (actions, ok): (Bound<'_, PyAny>, bool) = res.extract()?;
        if !ok {
            return Ok(None);
        }
        Ok(Some(convert::actions(&actions)?))
    })
}
