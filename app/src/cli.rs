//! Command-line interface.

use crate::sim::EnvId;
use clap::{Args, Parser, Subcommand, ValueEnum};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser, Debug)]
#[command(
    name = "slotscope",
    version,
    about = "Record, replay and inspect object-centric visuomotor policies on ManiSkill3"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Step episodes in the simulator and log them to a Rerun .rrd file.
    Record(RecordArgs),
    /// Record motion-planner demonstrations (successful ones) in ManiSkill's trajectory format.
    Demos(DemosArgs),
    /// Replay demos with both cameras once and cache the renders, segmentation labels and step columns.
    Frames(FramesArgs),
    /// Encode every demo frame once (replayed, or from `frames`) and cache the training inputs.
    Features(FeaturesArgs),
    /// Behaviour cloning of the policy on cached features.
    Train(TrainArgs),
    /// Train the small slot encoder (spot-small) on `frames` renders; report held-out binding.
    TrainEncoder(TrainEncoderArgs),
    /// Slot binding (mean best-slot IoU per object, camera and task) of a slot encoder on `frames` folders.
    Binding(BindingArgs),
    /// The paper's held-out evaluation of a checkpoint (or a sweep of a run's checkpoints).
    Eval(EvalArgs),
    /// Join the reports of `eval --shard` runs into one.
    Merge(MergeArgs),
    /// Re-simulate recorded episodes (ManiSkill trajectory files), check their states, log them again.
    Replay(ReplayArgs),
    /// Classify recorded episode traces (JSON lines) with the failure taxonomy.
    Taxonomy(TaxonomyArgs),
    /// Encode image files with one encoder and write the outputs to safetensors.
    Encode(EncodeArgs),
    /// The desktop debugger: drive episodes, scrub them, inspect slots and the goal projection.
    Gui(GuiArgs),
    /// Measure throughput.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
}

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Env steps per second with two cameras at 224² and 128², through the bridge and in Python alone.
    Sim(BenchSimArgs),
    /// Milliseconds per policy step (two 224² views) for each encoder, against PyTorch in the same run.
    Encoder(BenchEncoderArgs),
    /// One policy step (85 tokens → chunk) and one training step, candle vs PyTorch in the same run.
    Policy(BenchPolicyArgs),
    /// The debugger's own cost: an episode with and without logging, and .rrd bytes per step.
    Record(BenchRecordArgs),
}

/// Where actions come from: `expert` (ManiSkill's motion-planning solution for each seed)
/// or a trained checkpoint folder (`runs/NAME/ckpt_0200`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PolicySource {
    Expert,
    Checkpoint(PathBuf),
}

fn parse_policy(s: &str) -> Result<PolicySource, String> {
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

#[derive(Args, Debug)]
pub struct RecordArgs {
    #[command(flatten)]
    pub sim: SimArgs,
    /// `expert`, or a checkpoint folder of `slotscope train` (its encoder and goal mode come
    /// from the run folder's run.json). Default: the bundled PickCube-v1 policy
    /// (assets/models/pickcube-policy) on PickCube-v1, the expert on StackCube-v1 or when
    /// another encoder (`--encoder`, `--weights`) or `--no-encoder` is asked for.
    #[arg(long, value_parser = parse_policy)]
    pub policy: Option<PolicySource>,
    /// With --policy CKPT: the goal mode it must have been trained with (checked).
    #[arg(long, value_enum)]
    pub goal: Option<GoalArg>,
    #[command(flatten)]
    pub control: ControlArgs,
    /// Number of episodes; seeds are --seed, --seed+1, …
    #[arg(long, default_value_t = 3)]
    pub episodes: u32,
    /// First seed (evaluation seeds start at 10000; training uses 0–9999).
    #[arg(long, default_value_t = 10000)]
    pub seed: u64,
    /// Stop an episode after this many control steps (motion-planner demos take 50–107;
    /// ManiSkill's own limit, 50, would cut most of them). A policy also stops at success.
    #[arg(long, default_value_t = 200)]
    pub max_steps: u32,
    #[arg(long, default_value = "recordings/demo.rrd")]
    pub out: PathBuf,
    /// Also run this encoder on every frame and log its slots (SPOT) or CLS attention (DINO).
    /// With --policy CKPT: the run's encoder (default), checked. With the expert: the bundled
    /// spot-small by default.
    #[arg(long, value_enum)]
    pub encoder: Option<EncoderArg>,
    /// The encoder's checkpoint (see `slotscope encode --help`); with --policy CKPT the
    /// default is the one the run's features were made with; for spot-small the bundled one.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// With the expert: run no encoder (frames, segmentation and goal only).
    #[arg(long, conflicts_with_all = ["encoder", "weights"])]
    pub no_encoder: bool,
    /// The arithmetic of the dense layers (`--encoder`, `--compare` and `--policy`): bf16 runs
    /// them on the CPU's AMX units, ~2× faster; tokens and action chunks stay within bf16
    /// tolerance (~2e-3 and ~4e-3 relative) of the fp32 ones the policy was trained on.
    #[arg(long, value_enum, default_value = "f32")]
    pub precision: PrecisionArg,
    /// Also write each episode's trace (JSON lines, the `taxonomy` command's input).
    #[arg(long)]
    pub traces: Option<PathBuf>,
    /// More encoders on the same frames, each under `compare/{encoder}/…` (e.g.
    /// `--compare spot,dino-cls`); their weights come from --weights.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub compare: Vec<EncoderArg>,
    /// With SPOT: also each slot's soft mask as its own overlay (`world/cameras/{cam}/slots/k`).
    #[arg(long)]
    pub soft_masks: bool,
    /// Failure-taxonomy thresholds (default: assets/config/taxonomy.toml).
    #[arg(long)]
    pub taxonomy_config: Option<PathBuf>,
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

#[derive(Args, Debug)]
pub struct EncodeArgs {
    #[arg(long, value_enum)]
    pub encoder: EncoderArg,
    /// SPOT `checkpoint.pt.tar`, DINO `.pth`, timm `.safetensors`/`.pth`, or HF `model.safetensors`.
    #[arg(long)]
    pub weights: PathBuf,
    /// An image (PNG/JPEG); repeat for a batch. Non-224² images: short side → 224, centre crop.
    #[arg(long, required = true)]
    pub image: Vec<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: DeviceArg,
    #[arg(long, value_enum, default_value = "f32")]
    pub precision: PrecisionArg,
}

#[derive(Args, Debug)]
pub struct BenchSimArgs {
    #[arg(long, value_enum, default_value = "PickCube-v1")]
    pub env: EnvId,
    /// Steps timed per resolution and per loop.
    #[arg(long, default_value_t = 100)]
    pub steps: u32,
    /// Steps run first and not timed.
    #[arg(long, default_value_t = 5)]
    pub warmup: u32,
}

#[derive(Args, Debug)]
pub struct DemosArgs {
    #[arg(long, value_enum, default_value = "PickCube-v1")]
    pub env: EnvId,
    /// Successful demonstrations to keep.
    #[arg(long, default_value_t = 1000)]
    pub count: u32,
    /// Seeds to draw from, FIRST..LAST inclusive (training seeds: 0..9999).
    #[arg(long, default_value = "0..9999")]
    pub seeds: String,
    /// Output folder; re-running continues where an earlier run stopped.
    #[arg(long)]
    pub out: PathBuf,
    /// Allow seeds ≥ 10000 (the held-out evaluation seeds).
    #[arg(long)]
    pub allow_eval_seeds: bool,
}

#[derive(Args, Debug)]
pub struct FeaturesArgs {
    /// A `slotscope demos --out` folder: replay and render every step.
    #[arg(long, conflicts_with = "frames")]
    pub demos: Option<PathBuf>,
    /// A `slotscope frames --out` folder: encode its cached renders (no simulator).
    #[arg(long)]
    pub frames: Option<PathBuf>,
    /// With --frames: encode only part I of N (`I/N`) of the shards, one process per core;
    /// a last run without it writes the manifest over all of them (encoding nothing again).
    #[arg(long, requires = "frames")]
    pub shard: Option<String>,
    #[arg(long, value_enum, default_value = "PickCube-v1")]
    pub env: EnvId,
    #[arg(long, value_enum)]
    pub encoder: EncoderArg,
    /// The encoder's checkpoint (not for `--encoder state`).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Output folder (one safetensors shard per demo; existing shards are kept).
    #[arg(long)]
    pub out: PathBuf,
    /// The approximate calibration for `2d-approx` (default: assets/config/calibration_approx.toml).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Where the encoder runs: `cuda` (a binary built with `--features cuda`) for the paper's
    /// 1000 demos; the shards are the same on either device.
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: DeviceArg,
}

#[derive(Args, Debug)]
pub struct FramesArgs {
    /// A `slotscope demos --out` folder.
    #[arg(long)]
    pub demos: PathBuf,
    #[arg(long, value_enum, default_value = "PickCube-v1")]
    pub env: EnvId,
    /// Output folder (one safetensors shard per demo; existing shards are kept).
    #[arg(long)]
    pub out: PathBuf,
    /// Only the first N demos (in seed order).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Render only part I of N (`I/N`, contiguous) of those demos, e.g. one process per core
    /// (lavapipe renders on one thread) into the same `--out`.
    #[arg(long)]
    pub shard: Option<String>,
    /// The approximate calibration for `2d-approx` (default: assets/config/calibration_approx.toml).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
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

/// The initialisation of the policy's layers outside the GPT.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Init {
    /// LeRobot's N(0, 0.02) for every layer: how the bundled policies were trained, and what
    /// `train` did before. The 3-layer ReLU head and the token MLPs then start with a gain of
    /// ~0.2 a layer; on state tokens it needed ~4× the epochs (28 % after 10 vs 89 % after 5).
    All,
    /// LeRobot's init inside the GPT only; PyTorch's `nn.Linear` default for the token
    /// projectors, the proprio and goal MLPs and the action head (VQ-BeT's and the
    /// reference learner's: `GPT._init_weights` reaches only the GPT's own modules).
    GptOnly,
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// A `slotscope features --out` folder.
    #[arg(long)]
    pub features: PathBuf,
    #[arg(long, value_enum, default_value = "2d-exact")]
    pub goal: GoalArg,
    #[arg(long, value_enum, default_value = "paper")]
    pub config: PolicyPreset,
    #[arg(long, default_value_t = 200)]
    pub epochs: u32,
    #[arg(long, default_value_t = 50)]
    pub save_every: u32,
    #[arg(long, default_value_t = 64)]
    pub batch_size: usize,
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    #[arg(long, default_value_t = 1e-4)]
    pub weight_decay: f64,
    /// Seeds the initialisation and the sample order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// How the layers outside the GPT start (the GPT itself always gets LeRobot's init).
    #[arg(long, value_enum, default_value = "gpt-only")]
    pub init: Init,
    /// Dropout in training (default: the config's, 0.1). With 0 a run is fully
    /// deterministic, so a resumed run is bit-identical to an uninterrupted one.
    #[arg(long)]
    pub dropout: Option<f64>,
    /// Run folder: ckpt_<epoch>/{model.safetensors, config.json, normalization.json,
    /// optimizer.safetensors, trainer.json}, loss.csv, seeds.json, run.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue the run in --out from its latest checkpoint (weights, AdamW moments, epoch)
    /// up to --epochs.
    #[arg(long)]
    pub resume: bool,
    /// Where the policy trains: `cuda` (a binary built with `--features cuda`) for the
    /// paper's scale; the checkpoints load on either device.
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: DeviceArg,
}

#[derive(Args, Debug)]
pub struct BindingArgs {
    /// `slotscope frames` folders (held-out seeds, ≥ 10000, for a fair number).
    #[arg(long, required = true)]
    pub frames: Vec<PathBuf>,
    #[arg(long, value_enum, default_value = "spot-small")]
    pub encoder: EncoderArg,
    /// Default for spot-small: the bundled weights.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Every N-th step of each demo.
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Also write the table as markdown to this file.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct TrainEncoderArgs {
    /// `slotscope frames --out` folders to train on (repeat the flag: both tasks).
    #[arg(long, required = true)]
    pub frames: Vec<PathBuf>,
    /// Frames folders of held-out seeds (≥ 10000) for the binding report.
    #[arg(long)]
    pub heldout: Vec<PathBuf>,
    /// Every N-th step of each demo (consecutive frames are near duplicates).
    #[arg(long, default_value_t = 2)]
    pub stride: usize,
    #[arg(long, default_value_t = 1)]
    pub heldout_stride: usize,
    /// Only the first N demos of each --frames folder.
    #[arg(long)]
    pub max_demos: Option<usize>,
    #[arg(long, default_value_t = 6)]
    pub epochs: u32,
    #[arg(long, default_value_t = 32)]
    pub batch_size: usize,
    /// Peak learning rate (warm-up, then cosine decay to a tenth).
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value = "assets/models/spot-small")]
    pub out: PathBuf,
}

#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// One checkpoint folder (`runs/NAME/ckpt_0200`). Default (without --sweep): the bundled
    /// PickCube-v1 policy, assets/models/pickcube-policy.
    #[arg(long, conflicts_with = "sweep")]
    pub policy: Option<PathBuf>,
    /// Every ckpt_* of a run folder against --sweep-episodes seeds; the best then gets the
    /// --runs stability runs on the seed blocks after them.
    #[arg(long)]
    pub sweep: Option<PathBuf>,
    #[arg(long, default_value_t = 200)]
    pub sweep_episodes: u64,
    /// Independent runs of the (best) checkpoint on disjoint seed blocks; mean ± std reported.
    /// Default: 1 with --policy, 3 with --sweep.
    #[arg(long)]
    pub runs: Option<u64>,
    /// Episodes per run.
    #[arg(long, default_value_t = 300)]
    pub episodes: u64,
    /// The first evaluation seed (held-out seeds start at 10000; training seeds are refused).
    #[arg(long, default_value_t = 10000)]
    pub first_seed: u64,
    #[arg(long, value_enum, default_value = "PickCube-v1")]
    pub env: EnvId,
    /// The run's encoder (default, from run.json), checked.
    #[arg(long, value_enum)]
    pub encoder: Option<EncoderArg>,
    /// The encoder's checkpoint (default: the one the run's features were made with).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// The goal mode the checkpoint must have been trained with (checked).
    #[arg(long, value_enum)]
    pub goal: Option<GoalArg>,
    #[command(flatten)]
    pub control: ControlArgs,
    #[arg(long, default_value_t = 200)]
    pub max_steps: u32,
    /// Run only shard I of N (`I/N`, I from 0) of every seed block; join with `slotscope merge`.
    #[arg(long)]
    pub shard: Option<String>,
    /// Run N shards as child processes on this machine (one simulator each) and merge them.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Report folder: report.md, report.json, episodes.jsonl, failures.rrd.
    #[arg(long, default_value = "recordings/eval")]
    pub out: PathBuf,
    /// Failure-taxonomy thresholds (default: assets/config/taxonomy.toml).
    #[arg(long)]
    pub taxonomy_config: Option<PathBuf>,
    /// Internal (`--workers`): run the blocks of this plan file.
    #[arg(long, hide = true)]
    pub plan: Option<PathBuf>,
}

#[derive(Args, Debug, Clone)]
pub struct GuiArgs {
    #[arg(long, value_enum, default_value = "PickCube-v1")]
    pub env: EnvId,
    /// A checkpoint folder (default: the bundled PickCube-v1 policy on PickCube-v1, else the expert).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    #[arg(long, value_enum)]
    pub encoder: Option<EncoderArg>,
    #[arg(long)]
    pub weights: Option<PathBuf>,
    #[arg(long, default_value_t = 10000)]
    pub seed: u64,
    #[arg(long, default_value_t = 3)]
    pub episodes: u32,
    #[arg(long, default_value_t = 200)]
    pub max_steps: u32,
    /// Start the run at once.
    #[arg(long)]
    pub autorun: bool,
    /// Start the run, save a PNG of the window when the first episode ends, and quit.
    #[arg(long)]
    pub screenshot: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct ReplayArgs {
    /// A trajectory file: `record`/`eval` write them beside their recordings; ManiSkill's own
    /// demo files (`slotscope demos`, `replay_trajectory` inputs) work too.
    pub file: PathBuf,
    /// Only this episode id (`traj_<id>`).
    #[arg(long)]
    pub episode: Option<u64>,
    /// Only the episodes that failed.
    #[arg(long)]
    pub failed_only: bool,
    /// Only episodes with this taxonomy label (idle, no-grasp, drop, near-miss, unknown).
    #[arg(long)]
    pub label: Option<String>,
    /// Re-encode every frame with this encoder (slots, binding, attention).
    #[arg(long, value_enum)]
    pub encoder: Option<EncoderArg>,
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// More encoders on the same frames, under `compare/{encoder}/…`.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub compare: Vec<EncoderArg>,
    /// With SPOT: also each slot's soft mask as its own overlay (`world/cameras/{cam}/slots/k`).
    #[arg(long)]
    pub soft_masks: bool,
    #[arg(
        long,
        default_value = "recordings/replay.rrd",
        conflicts_with = "spawn"
    )]
    pub out: PathBuf,
    /// Stream into a Rerun viewer started from the venv instead of writing --out.
    #[arg(long)]
    pub spawn: bool,
    #[arg(long, default_value_t = 224)]
    pub resolution: u32,
    #[arg(long)]
    pub taxonomy_config: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct MergeArgs {
    /// `eval --shard` report folders.
    #[arg(required = true)]
    pub shards: Vec<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Debug)]
pub struct TaxonomyArgs {
    /// Episode traces, one JSON object per line (`record --traces` writes them).
    pub traces: PathBuf,
    /// Thresholds (default: assets/config/taxonomy.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct BenchRecordArgs {
    /// Control steps of the expert episode timed.
    #[arg(long, default_value_t = 40)]
    pub steps: u32,
    /// Runs of each variant (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub repeats: u32,
    /// A SPOT checkpoint for the masks (default: seeded weights from tests/reference/encoders.py).
    #[arg(long)]
    pub weights: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct BenchPolicyArgs {
    #[arg(long, default_value_t = 20)]
    pub iters: u32,
    #[arg(long, default_value_t = 3)]
    pub warmup: u32,
    /// Batch of the training step.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// The policy preset (`small`: 14 visual tokens of 64 per frame, spot-small's shape;
    /// `paper`: 14 of 256, SPOT's).
    #[arg(long, value_enum, default_value = "paper")]
    pub config: PolicyPreset,
}

#[derive(Args, Debug)]
pub struct BenchEncoderArgs {
    /// A SPOT checkpoint (its second_encoder.* serves the DINO baselines). Default: seeded
    /// random weights in the official format, generated by tests/reference/encoders.py.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    #[arg(long, default_value_t = 5)]
    pub iters: u32,
    #[arg(long, default_value_t = 1)]
    pub warmup: u32,
    /// Also time bf16: candle with bf16 dense layers (AMX through MKL) and PyTorch with bf16 autocast.
    #[arg(long)]
    pub bf16: bool,
    /// Only these encoders (default: all; e.g. `--encoders spot-small`).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub encoders: Vec<EncoderArg>,
}

/// Exit code for an interrupted run (128 + SIGINT), as shells expect.
pub const EXIT_INTERRUPTED: u8 = 130;

pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Record(args) => crate::record::run(&args),
        Command::Encode(args) => crate::encode::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Taxonomy(args) => crate::taxonomy::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Eval(args) => crate::eval::run(&args),
        Command::Replay(args) => crate::replay::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Gui(args) => crate::gui::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Merge(args) => crate::eval::merge(&args).map(|()| ExitCode::SUCCESS),
        Command::Demos(args) => crate::demos::run(&args),
        Command::Binding(args) => crate::train_encoder::binding(&args).map(|()| ExitCode::SUCCESS),
        Command::TrainEncoder(args) => crate::train_encoder::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Frames(args) => crate::frames::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Features(args) => crate::features::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Train(args) => crate::train::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Bench {
            what: BenchCommand::Sim(args),
        } => crate::bench::sim(&args).map(|()| ExitCode::SUCCESS),
        Command::Bench {
            what: BenchCommand::Policy(args),
        } => crate::bench_policy::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Bench {
            what: BenchCommand::Encoder(args),
        } => crate::bench_encoder::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Bench {
            what: BenchCommand::Record(args),
        } => crate::bench_record::run(&args).map(|()| ExitCode::SUCCESS),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
