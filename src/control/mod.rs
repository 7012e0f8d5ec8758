//! The controller core: measurement filter, PI, inversion-free feedforward, modes and
//! references, combined in [`Controller::step`] — the one code path the daemon, the
//! simulator, the replay and the tests all call. Pure and allocation-free per cycle.

pub mod command_json;
pub mod controller;
pub mod feedforward;
pub mod filter;
pub mod learn;
pub mod pi;
pub mod reference;
pub mod reference_text;
pub mod trajectory;

pub use controller::{check, validate, CommandError, Controller, Limits, Output};
pub use feedforward::Feedforward;
pub use filter::LowPass;
pub use learn::{ActsOn, LearnCommand, LearnReason, LearnState, LearnStatus, Learner};
pub use pi::Pi;
pub use reference::{Reference, ReferenceBounds, ReferenceError, ReferenceGenerator, Violation};

use serde::{Deserialize, Serialize};

/// Operating modes (docs/README.md, Names and units). The numeric values are the MCAP's `MODE_*` constants.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Mode {
    /// 0 A.
    #[serde(rename = "off")]
    Off = 0,
    /// Open loop: the reference is a current, A.
    #[serde(rename = "current")]
    Current = 1,
    /// PI feedback on the filtered position.
    #[serde(rename = "pi")]
    Pi = 2,
    /// Inversion-free feedforward alone.
    #[serde(rename = "ff")]
    Ff = 3,
    /// PI + feedforward.
    #[serde(rename = "2dof")]
    TwoDof = 4,
}

impl Mode {
    pub const ALL: [Mode; 5] = [Mode::Off, Mode::Current, Mode::Pi, Mode::Ff, Mode::TwoDof];

    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Off => "off",
            Mode::Current => "current",
            Mode::Pi => "pi",
            Mode::Ff => "ff",
            Mode::TwoDof => "2dof",
        }
    }

    pub fn from_u8(v: u8) -> Option<Mode> {
        Mode::ALL.get(v as usize).copied()
    }

    /// Position modes take references in metres; `current` in amperes.
    pub fn is_position(self) -> bool {
        matches!(self, Mode::Pi | Mode::Ff | Mode::TwoDof)
    }

    pub fn uses_pi(self) -> bool {
        matches!(self, Mode::Pi | Mode::TwoDof)
    }

    pub fn uses_ff(self) -> bool {
        matches!(self, Mode::Ff | Mode::TwoDof)
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A mode name that is none of [`Mode::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown mode `{0}` (off, current, pi, ff, 2dof)")]
pub struct UnknownMode(pub String);

impl std::str::FromStr for Mode {
    type Err = UnknownMode;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Mode::ALL
            .iter()
            .copied()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| UnknownMode(s.to_string()))
    }
}

/// What reaches the control thread, applied at a cycle boundary. Built only from
/// validated input: see [`validate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    Mode(Mode),
    Reference(Reference),
    Gains {
        kp: f64,
        ki: f64,
    },
    /// Safe: mode off, 0 A.
    Stop,
    /// Learning for periodic references on, off or reset (docs/control.md §8).
    Learn(LearnCommand),
    /// Online adaptation of the model's weights on, off or reset (docs/control.md §9).
    /// Not a loop command: the socket server hands it to the estimator thread
    /// (`rt::adapt`); the control loop drops it if it is ever queued there.
    Adapt(AdaptCommand),
}

/// The operator's adaptation commands (`{"cmd":"adapt","action":"on"}`, docs/protocol.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AdaptCommand {
    /// Adapt whenever the mode uses the feedforward (ff, 2dof).
    On,
    /// Stop adapting; the last accepted weight set stays in force.
    Off,
    /// Back to the commissioned weights (the model the daemon started with); adapting
    /// stays on or off as it was.
    Reset,
}

impl AdaptCommand {
    pub fn as_str(self) -> &'static str {
        match self {
            AdaptCommand::On => "on",
            AdaptCommand::Off => "off",
            AdaptCommand::Reset => "reset",
        }
    }
}

impl std::str::FromStr for AdaptCommand {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "on" => Ok(AdaptCommand::On),
            "off" => Ok(AdaptCommand::Off),
            "reset" => Ok(AdaptCommand::Reset),
            _ => Err(format!("unknown adapt action `{s}` (on, off, reset)")),
        }
    }
}

/// Per-sample flags of the MCAP `flags` field (docs/mcap.md).
pub mod flags {
    pub const SATURATED: u8 = 1 << 0;
    pub const OVERRUN: u8 = 1 << 1;
    pub const DAQ_FAULT: u8 = 1 << 2;
    pub const SAFE_STATE: u8 = 1 << 3;
}
