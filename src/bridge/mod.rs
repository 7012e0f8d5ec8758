//! `msmctl foxglove`: a live view of a running daemon in Foxglove or Lichtblick
//! (docs/foxglove.md). The bridge is a client of the daemon's socket, like `msmctl`: it
//! subscribes to the samples and polls `status`, and serves the Foxglove WebSocket protocol
//! (`foxglove.websocket.v1` and `foxglove.sdk.v1`) on a TCP port, so the daemon itself stays
//! without network. Every client has a bounded queue: a slow one loses samples (counted in
//! `/msm/status`), never the others' and never the daemon's time.

pub mod events;
pub mod params;
pub mod protocol;
mod server;
mod upstream;

pub use upstream::UpstreamError;

pub use server::{
    run, BridgeConfig, BridgeError, DEFAULT_BATCH_MS, DEFAULT_CLIENT_QUEUE, DEFAULT_LISTEN,
    DEFAULT_MAX_CLIENTS, STATUS_PERIOD, STUCK_TIMEOUT,
};
