//! slotscope: the binary's library. Every side effect lives here: the CLI, the embedded
//! Python that drives ManiSkill, and Rerun logging. The math is in `slotscope-core`.
//!
//! Layers (ARCHITECTURE.md at the root has the rules): `cli` dispatches to `commands`; a
//! command never imports another one; what two share lives beneath them (`session`,
//! `rollout`, `tokens`, `data`, `args`, `term`, `assets`, `files`, `fault`, `child`, `lock`), and only `sim` talks to
//! Python, only `recording` to Rerun.

pub mod args;
pub mod assets;
pub mod child;
pub mod cli;
pub mod commands;
pub mod data;
pub mod fault;
pub mod files;
pub mod gui;
pub mod lock;
pub mod recording;
pub mod rollout;
pub mod session;
pub mod sim;
pub mod term;
pub mod tokens;
