//! From logs to insight: margins, tuning, identification, replay.
pub mod metrics;
pub mod plot;
pub mod replay;
pub mod resim;
