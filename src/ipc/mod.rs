//! The control socket (SPEC §3): JSON lines over a Unix stream socket.
