//! The serial DAQ link, protocol 1 (docs/daq.md, Serial protocol): framing, messages, the host backend.

pub mod backend;
pub mod framing;
pub mod link;
pub mod protocol;

pub use backend::{zero_output, DeviceInfo, SerialDaq, SerialError};
