//! Support shared by the integration tests (and `benches/recorder.rs`, which takes
//! [`log`] alone): [`daemon`] runs a real `msmd` process, [`ipc`] the real socket
//! server in-process around the real control loop, [`emulator`] the serial device
//! emulator on a pseudo-terminal, [`log`] makes realistic samples, [`python`] runs the
//! independent MCAP reader.
//!
//! Each file in tests/ is a crate of its own that compiles this module whole and
//! uses only a part of it: what one crate leaves unused is not dead code.
#![allow(dead_code)]

pub mod daemon;
pub mod emulator;
pub mod ipc;
pub mod log;
pub mod python;
