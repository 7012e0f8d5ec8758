//! The real-time side: the control thread, its setup and clock, its timing
//! statistics, the state it publishes.

pub mod adapt;
pub mod clock;
pub mod control_loop;
pub mod guard;
pub mod handoff;
pub mod harness;
pub mod setup;
pub mod shared;
pub mod stats;

pub use control_loop::{ControlLoop, CycleTiming, RtSettings, SpawnError};
pub use harness::{LoopHarness, LoopPorts, ModelInForce, ModelPort, ModelSwap, PortSizes};
