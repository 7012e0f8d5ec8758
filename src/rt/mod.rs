//! The real-time side: the control thread, its timing statistics, the state it
//! publishes.

pub mod shared;
pub mod stats;
