//! `slotscope bench …`: throughput, each against PyTorch (or the plain Python loop) in the
//! same run. `reference` holds what the benchmarks share: the PyTorch server, fixtures and
//! the median.

pub mod encoder;
pub mod policy;
pub mod record;
pub mod reference;
pub mod sim;
