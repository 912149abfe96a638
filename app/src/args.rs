//! Command-line pieces more than one command takes, and the exit codes.

use crate::sim::EnvId;
use anyhow::{bail, Context, Result};
use candle_core::Device;
use clap::{Args, ValueEnum};
use std::path::PathBuf;
/// Where actions come from: `expert` (ManiSkill's motion-planning solution for each seed)
/// or a trained checkpoint folder (`runs/NAME/ckpt_0200`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PolicySource {
    Expert,
    Checkpoint(PathBuf),
}

pub fn parse_policy(s: &str) -> Result<PolicySource, String> {
    Ok(match s {
        "expert" => PolicySource::Expert,
        path => PolicySource::Checkpoint(PathBuf::from(path)),
    })
}

/// How a trained policy is run in closed loop (`record --policy CKPT` and `eval`).
#[derive(Args, Debug, Clone)]
pub struct ControlArgs {
    /// Actions of each predicted chunk executed before the next prediction (1 = re-plan every
    /// step; at most the chunk length, 10). The window's frames are encoded either way.
    #[arg(long, default_value_t = 10)]
    pub replan_every: usize,
    /// The approximate calibration for `2d-approx` (default: assets/config/calibration_approx.toml).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
}

#[derive(Args, Debug, Clone)]
pub struct SimArgs {
    #[arg(long, value_enum, default_value = "PickCube-v1")]
    pub env: EnvId,
    /// Square camera resolution (224 as in the paper, or 128).
    #[arg(long, default_value_t = 224)]
    pub resolution: u32,
    /// Hide PickCube's goal sphere from the cameras, as stock ManiSkill does.
    #[arg(long)]
    pub hide_goal: bool,
}

/// The visual encoders (ids as in the paper's tables).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum EncoderArg {
    #[value(name = "spot")]
    Spot,
    #[value(name = "dino-cls")]
    DinoCls,
    #[value(name = "dino-4x4")]
    Dino4x4,
    #[value(name = "dino-dense")]
    DinoDense,
    /// The bundled small model (assets/models/spot-small), SPOT's structure at 1/60 the cost.
    #[value(name = "spot-small")]
    SpotSmall,
    /// spot-small's ViT, its patch tokens averaged to one token per camera (the study's
    /// global-token arm; default weights: spot-small's).
    #[value(name = "global")]
    Global,
    /// spot-small's ViT, its patch tokens pooled to a 4×4 grid per camera.
    #[value(name = "grid-4x4")]
    Grid4x4,
    /// spot-small's ViT, all 196 patch tokens per camera.
    #[value(name = "dense")]
    Dense,
    /// Ground-truth object tokens from the simulator (cube, goal, TCP poses): the control
    /// experiment, no pixels and no weights.
    #[value(name = "state")]
    State,
}

impl From<EncoderArg> for slotscope_core::encoders::EncoderKind {
    fn from(e: EncoderArg) -> Self {
        use slotscope_core::encoders::EncoderKind as K;
        match e {
            EncoderArg::Spot => K::Spot,
            EncoderArg::DinoCls => K::DinoCls,
            EncoderArg::Dino4x4 => K::Dino4x4,
            EncoderArg::DinoDense => K::DinoDense,
            EncoderArg::SpotSmall => K::SpotSmall,
            EncoderArg::Global => K::Global,
            EncoderArg::Grid4x4 => K::Grid4x4,
            EncoderArg::Dense => K::Dense,
            EncoderArg::State => K::State,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DeviceArg {
    Cpu,
    /// candle's CUDA device (a binary built with `--features cuda`).
    Cuda,
}

/// The encoder's arithmetic (`encode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum PrecisionArg {
    /// fp32 throughout: the reference.
    F32,
    /// The ViT's dense layers in bf16 on the CPU's AMX units (MKL), the rest fp32; within
    /// bf16 tolerance of fp32 (tests/encoders.rs), ~2× faster here.
    Bf16,
}

impl From<PrecisionArg> for slotscope_core::encoders::Precision {
    fn from(p: PrecisionArg) -> Self {
        match p {
            PrecisionArg::F32 => Self::F32,
            PrecisionArg::Bf16 => Self::Bf16,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum GoalArg {
    #[value(name = "none")]
    None,
    #[value(name = "2d-approx")]
    TwoDApprox,
    #[value(name = "2d-exact")]
    TwoDExact,
    /// Privileged: world coordinates of the goal.
    #[value(name = "3d-oracle")]
    ThreeDOracle,
}

impl From<GoalArg> for slotscope_core::policy::GoalMode {
    fn from(g: GoalArg) -> Self {
        use slotscope_core::policy::GoalMode as G;
        match g {
            GoalArg::None => G::None,
            GoalArg::TwoDApprox => G::TwoDApprox,
            GoalArg::TwoDExact => G::TwoDExact,
            GoalArg::ThreeDOracle => G::ThreeDOracle,
        }
    }
}

/// Whether `train` Z-scores the visual tokens (`--normalize-tokens`, a study's budget).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum TokenNorm {
    Auto,
    On,
    Off,
}

/// `value` as one of `E`'s names (what clap accepts for its flag), or the one-line cause
/// with the names it could be: for the same values read from a file (a study plan).
pub fn parse_value<E: ValueEnum>(what: &str, value: &str) -> anyhow::Result<E> {
    E::from_str(value, false).map_err(|_| {
        let names: Vec<String> = E::value_variants()
            .iter()
            .filter_map(|v| v.to_possible_value().map(|p| p.get_name().to_owned()))
            .collect();
        anyhow::anyhow!("{what} {value:?} ({})", names.join(", "))
    })
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum PolicyPreset {
    /// 8 layers, 8 heads, 256 wide (the paper's).
    Paper,
    /// 3 layers, 4 heads, 64 wide: the bundled policy, trained on two cores.
    Small,
    /// 2 layers, 4 heads, 64 wide: for tests.
    Tiny,
}

impl PolicyPreset {
    pub fn config(
        self,
        goal: slotscope_core::policy::GoalMode,
    ) -> slotscope_core::policy::PolicyConfig {
        use slotscope_core::policy::PolicyConfig as C;
        match self {
            PolicyPreset::Paper => C::paper(goal),
            PolicyPreset::Small => C::small(goal),
            PolicyPreset::Tiny => C::tiny(goal),
        }
    }
}

/// Exit code for an interrupted run (128 + SIGINT), as shells expect.
pub const EXIT_INTERRUPTED: u8 = 130;

/// The error of a run stopped by Ctrl-C or SIGTERM once it kept what it reached: `main`
/// exits with [`EXIT_INTERRUPTED`] for it, so a scheduler tells a stop from a failure.
#[derive(Debug)]
pub struct Interrupted(pub String);

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Interrupted {}

/// `I/N` → `(I, N)`.
pub fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let parsed = s
        .split_once('/')
        .and_then(|(i, n)| Some((i.trim().parse().ok()?, n.trim().parse().ok()?)));
    match parsed {
        Some((i, n)) if n > 0 && i < n => Ok((i, n)),
        _ => bail!("--shard {s}: expected I/N with 0 ≤ I < N, e.g. --shard 0/4"),
    }
}

/// `"a..b"`: seeds a through b, both included (the paper's "seeds 0–9,999" is `0..9999`).
pub fn parse_seeds(s: &str) -> Result<std::ops::RangeInclusive<u64>> {
    let (a, b) = s
        .split_once("..")
        .with_context(|| format!("--seeds {s:?}: expected FIRST..LAST, e.g. 0..9999"))?;
    let (a, b): (u64, u64) = (a.trim().parse()?, b.trim().parse()?);
    if a > b {
        bail!("--seeds {s:?}: the first seed is after the last");
    }
    if b >= 1 << 32 {
        bail!("--seeds {s:?}: ManiSkill's seeds are below 2^32 (4294967296)");
    }
    Ok(a..=b)
}

impl SimArgs {
    /// Checked before the simulator starts (it only knows 128 and 224).
    pub fn check(&self) -> Result<()> {
        if ![128, 224].contains(&self.resolution) {
            bail!(
                "--resolution {}: must be 224 (the paper's) or 128",
                self.resolution
            );
        }
        Ok(())
    }
}

pub fn device(arg: DeviceArg) -> Result<Device> {
    match arg {
        DeviceArg::Cpu => Ok(Device::Cpu),
        DeviceArg::Cuda => {
            if !candle_core::utils::cuda_is_available() {
                bail!("--device cuda: this binary was built without CUDA; rebuild with `cargo build --features cuda`");
            }
            Ok(Device::new_cuda(0)?)
        }
    }
}
