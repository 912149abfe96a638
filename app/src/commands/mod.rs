//! One module per subcommand, each owning its `Args` and its `run`. A command never
//! imports another; what two of them share lives beneath them (see ARCHITECTURE.md).

pub mod bench;
pub mod demos;
pub mod encode;
pub mod eval;
pub mod features;
pub mod frames;
pub mod record;
pub mod replay;
pub mod study;
pub mod taxonomy;
pub mod train;
pub mod train_encoder;
pub mod view;
