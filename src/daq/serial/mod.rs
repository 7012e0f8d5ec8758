//! The serial DAQ link, protocol 1 (SPEC §6.2): framing, messages, the host backend.

pub mod backend;
pub mod framing;
pub mod link;
pub mod protocol;

pub use backend::{zero_output, DeviceInfo, SerialDaq};
