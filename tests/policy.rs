//! Policy parity: the candle policy against a PyTorch policy with the same weights
//! (`tests/reference/policy.py`: LeRobot's VQ-BeT GPT names, buffers included). Tolerance:
//! action chunk max |Δ| ≤ 1e-5 (fp32).

mod support;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use slotscope_core::policy::{GoalMode, Policy, PolicyConfig, PolicyInputs};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use support::*;

fn fixtures() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| generate_reference("policy.py", "policy"))
}

fn check(goal: GoalMode, name: &str) {
    let dir = fixtures();
    let dev = Device::Cpu;
    let weights = dir.join(format!("policy_{name}.safetensors"));
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[weights], DType::F32, &dev).unwrap() };
    let policy = Policy::new(&PolicyConfig::paper(goal), vb).unwrap();
    let io = candle_core::safetensors::load(dir.join(format!("policy_{name}_io.safetensors")), &dev).unwrap();
    let inputs = PolicyInputs { visual: io["visual"].clone(), proprio: io["proprio"].clone(), goal: io.get("goal").cloned() };
    let ours = policy.forward(&inputs, false).unwrap();
    assert_eq!(ours.dims(), &[3, 10, 8]);
    let d = (ours - &io["chunk"]).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    assert!(d <= 1e-5, "{name}: chunk max |Δ| = {d:e}");
}

#[test]
fn paper_policy_with_the_2d_goal_matches_pytorch() {
    check(GoalMode::TwoDExact, "2d-exact");
}

#[test]
fn paper_policy_without_a_goal_token_matches_pytorch() {
    check(GoalMode::None, "none");
}

#[test]
fn paper_policy_with_the_3d_oracle_matches_pytorch() {
    check(GoalMode::ThreeDOracle, "3d-oracle");
}

#[test]
fn token_layout_is_frame_major_with_the_action_token_last() {
    let cfg = PolicyConfig::paper(GoalMode::TwoDExact);
    assert_eq!((cfg.tokens_per_frame(), cfg.block_size()), (17, 85));
    assert_eq!(PolicyConfig::paper(GoalMode::None).tokens_per_frame(), 16);
    let dir = fixtures();
    let dev = Device::Cpu;
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[dir.join("policy_2d-exact.safetensors")], DType::F32, &dev).unwrap() };
    let policy = Policy::new(&cfg, vb).unwrap();
    let io = candle_core::safetensors::load(dir.join("policy_2d-exact_io.safetensors"), &dev).unwrap();
    let inputs = |visual: Tensor, goal: Option<Tensor>| PolicyInputs { visual, proprio: io["proprio"].clone(), goal };
    let base = inputs(io["visual"].clone(), io.get("goal").cloned());
    assert_eq!(policy.tokens(&base).unwrap().dims(), &[3, 85, 256]);
    let a = policy.forward(&base, false).unwrap();
    // The current action token (last of 85) sees the oldest frame: change frame 0's slots.
    let oldest = io["visual"].narrow(1, 0, 1).unwrap();
    let rest = io["visual"].narrow(1, 1, 4).unwrap();
    let visual = Tensor::cat(&[&(oldest + 1.0).unwrap(), &rest], 1).unwrap();
    let b = policy.forward(&inputs(visual, io.get("goal").cloned()), false).unwrap();
    let d = (&a - b).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(d > 0.0, "the oldest frame has no effect on the current action");
    // A goal mode with a goal token needs the goal input.
    assert!(policy.forward(&inputs(io["visual"].clone(), None), false).is_err());
}
