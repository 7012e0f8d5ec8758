//! msmd: a soft real-time control daemon for actuators with large, non-smooth
//! hysteresis — the magnetic shape memory (MSM) actuator of Ruderman et al.
//!
//! The math lives in [`model`] and [`control`], pure and allocation-free per cycle;
//! I/O lives at the edges: [`daq`] backends, the [`ipc`] socket, the [`log`] recorder.

pub mod analysis;
pub mod bridge;
pub mod cli;
pub mod config;
pub mod control;
pub mod daq;
pub mod demo;
pub mod ipc;
pub mod log;
pub mod model;
pub mod rng;
pub mod rt;
pub mod sample;
pub mod sim;
