//! slotscope: the binary's library. Every side effect lives here: the CLI, the embedded
//! Python that drives ManiSkill, and Rerun logging. The math is in `slotscope-core`.

pub mod bench;
pub mod bench_encoder;
pub mod bench_policy;
pub mod bench_record;
pub mod bench_server;
pub mod bundled;
pub mod checkout;
pub mod cli;
pub mod demos;
pub mod encode;
pub mod eval;
pub mod features;
pub mod files;
pub mod frames;
pub mod gui;
pub mod python;
pub mod record;
pub mod recording;
pub mod replay;
pub mod rollout;
pub mod sim;
pub mod summary;
pub mod taxonomy;
pub mod train;
pub mod train_encoder;
