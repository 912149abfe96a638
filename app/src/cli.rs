//! The command line: the `Cli` enum and the dispatch to each command (they own their
//! arguments; the shared pieces are in `args`).

use crate::commands;
use crate::commands::bench::{
    encoder::BenchEncoderArgs, policy::BenchPolicyArgs, record::BenchRecordArgs, sim::BenchSimArgs,
};
use crate::commands::eval::{EvalArgs, MergeArgs};
use crate::commands::{
    demos::DemosArgs,
    encode::EncodeArgs,
    features::FeaturesArgs,
    frames::FramesArgs,
    record::RecordArgs,
    replay::ReplayArgs,
    study::StudyArgs,
    taxonomy::TaxonomyArgs,
    train::TrainArgs,
    train_encoder::{BindingArgs, TrainEncoderArgs},
    view::ViewArgs,
};
use crate::gui::GuiArgs;
use clap::{Parser, Subcommand};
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
    /// Run a grid of arms (encoder × goal × env × seed) under one budget: features → train →
    /// sweep → held-out blocks, resumable; report.md/json and figures.
    Study(StudyArgs),
    /// Open a recording in Rerun's viewer, or serve it to a browser with --web.
    View(ViewArgs),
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

pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Record(args) => commands::record::run(&args),
        Command::Encode(args) => commands::encode::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Taxonomy(args) => commands::taxonomy::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Eval(args) => commands::eval::run(&args),
        Command::Study(args) => commands::study::run(&args).map(|()| ExitCode::SUCCESS),
        Command::View(args) => commands::view::run(&args),
        Command::Replay(args) => commands::replay::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Gui(args) => crate::gui::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Merge(args) => commands::eval::merge(&args).map(|()| ExitCode::SUCCESS),
        Command::Demos(args) => commands::demos::run(&args),
        Command::Binding(args) => {
            commands::train_encoder::binding(&args).map(|()| ExitCode::SUCCESS)
        }
        Command::TrainEncoder(args) => {
            commands::train_encoder::run(&args).map(|()| ExitCode::SUCCESS)
        }
        Command::Frames(args) => commands::frames::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Features(args) => commands::features::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Train(args) => commands::train::run(&args),
        Command::Bench {
            what: BenchCommand::Sim(args),
        } => commands::bench::sim::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Bench {
            what: BenchCommand::Policy(args),
        } => commands::bench::policy::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Bench {
            what: BenchCommand::Encoder(args),
        } => commands::bench::encoder::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Bench {
            what: BenchCommand::Record(args),
        } => commands::bench::record::run(&args).map(|()| ExitCode::SUCCESS),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<crate::args::Interrupted>().is_some() {
                ExitCode::from(crate::args::EXIT_INTERRUPTED)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}
