//! From logs to insight: margins, tuning, identification, replay.
//!
//! - [`metrics`]: per-segment tracking metrics shared by simulate, demo and replay,
//! - [`margins`]: gain and phase margins of the loop of docs/control.md §6,
//! - [`tune`]: PI gains for target margins,
//! - [`excitation`]: the identification excitations and their plans, checked against a
//!   daemon's limits, and [`experiment`]: such a plan run on a daemon over its socket,
//! - [`current_run`]: the current-mode stretch of a log, the input of the identification,
//! - [`identify`]: KP hysteresis from a current-mode run,
//! - [`commission`]: the commissioning excitation and the choice among candidate models,
//!   and [`commission_run`]: commissioning on a running daemon with a closed-loop trial,
//! - [`adapt`]: the online estimator of the KP weights that runs beside the loop,
//! - [`frf`]: the plant's frequency response and its second-order-plus-delay fit,
//! - [`true_error`]: the error against the true position estimated from the noisy sensor,
//! - [`nnls`]: non-negative least squares used by the fits,
//! - [`replay`], [`resim`], [`plot`]: metrics, bit-exact re-simulation and figures from logs.

pub mod adapt;
pub mod commission;
pub mod commission_run;
pub mod current_run;
pub mod excitation;
pub mod experiment;
pub mod frf;
pub mod identify;
pub mod margins;
pub mod metrics;
pub mod nnls;
pub mod plot;
pub mod replay;
pub mod resim;
pub mod true_error;
pub mod tune;
