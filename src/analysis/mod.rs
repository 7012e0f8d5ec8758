//! From logs to insight: margins, tuning, identification, replay.
pub mod metrics;
