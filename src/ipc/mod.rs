//! The control socket (docs/protocol.md): JSON lines over a Unix stream socket — the wire
//! format ([`protocol`]), the daemon's server ([`server`]), the blocking client
//! `msmctl` uses ([`client`]), the typed `status` reply ([`status`]) and the peer rules
//! ([`peer`]).

pub mod client;
pub mod peer;
pub mod protocol;
pub mod server;
pub mod status;

pub use client::{Client, ClientError, Subscription};
pub use peer::{Access, AccessPolicy, Peer};
pub use protocol::{ErrorCode, Refusal, MAX_LINE};
pub use server::{bind, serve, ServerContext};
pub use status::Status;
