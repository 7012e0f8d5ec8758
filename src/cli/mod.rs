//! `msmctl`'s verbs, one module each; `bin/msmctl.rs` only dispatches.

pub mod adapt;
pub mod commission;
pub mod daemon;
pub mod demo;
pub mod emulate;
pub mod experiment;
pub mod foxglove;
pub mod identify;
pub mod learn;
pub mod log;
pub mod margins;
pub mod model;
pub mod play;
pub mod replay;
pub mod simulate;
pub mod status_text;
pub mod tune;
pub mod units;
pub mod watch;
