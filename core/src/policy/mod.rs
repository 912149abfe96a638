//! The causal GPT policy of the paper, configuration apart from modelling.

pub mod attention;
pub mod config;
pub mod goal;
pub mod gpt;
pub mod loss;
pub mod model;
pub mod normalize;
pub mod rollout;

pub use config::{GoalMode, PolicyConfig};
pub use model::{Policy, PolicyInputs};
