//! Reference generators (docs/control.md §7): step, ramp, sine, triangle, chirp and hold.
//! Time is `(seq − seq_set)·Ts` from the cycle the reference was set; periodic
//! references start at phase 0; a finite one holds its last value when it ends.

use super::trajectory::PlayTable;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// A reference as commanded (docs/protocol.md), SI units: m in position modes, A in `current`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Reference {
    Step {
        value: f64,
    },
    /// From the present reference to `value` at `rate` (per second).
    Ramp {
        value: f64,
        rate: f64,
    },
    Sine {
        offset: f64,
        amplitude: f64,
        frequency: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        cycles: Option<f64>,
    },
    Triangle {
        offset: f64,
        amplitude: f64,
        frequency: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        cycles: Option<f64>,
    },
    /// Linear sweep f0 → f1 over `duration`.
    Chirp {
        offset: f64,
        amplitude: f64,
        f0: f64,
        f1: f64,
        duration: f64,
    },
    /// Keep the present reference.
    Hold,
    /// A user's own trajectory (docs/control.md §7, "played trajectories"): its values
    /// come from the table `table` the controller holds (uploaded and validated off
    /// the control thread), played `repeat` times in a row (a whole number ≥ 1), each
    /// pass `duration` s long; then it holds its last value.
    Trajectory {
        table: f64,
        duration: f64,
        repeat: f64,
    },
}

/// What a reference parameter measures: it decides the units the command line accepts
/// for it (docs/cli.md, Units) and the unit it is shown in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quantity {
    Position,
    Current,
    /// Position or current: the unit decides (bare = SI of the mode).
    Value,
    Frequency,
    Duration,
    /// Per second: m/s in position modes, A/s in `current`.
    Rate,
    Count,
}

/// One parameter of a reference kind: its key (the same in the socket's JSON, in serde's
/// form and in the command-line grammar) and what it measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Param {
    pub key: &'static str,
    pub quantity: Quantity,
    /// `false`: the parameter may be left out (`cycles`: run forever).
    pub required: bool,
}

/// A reference kind and its parameters, in the order [`Reference::values`] returns them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KindSpec {
    pub kind: &'static str,
    pub params: &'static [Param],
}

impl KindSpec {
    pub fn param(&self, key: &str) -> Option<&'static Param> {
        self.params.iter().find(|p| p.key == key)
    }

    /// The keys, comma-separated, for messages.
    pub fn keys(&self) -> String {
        let keys: Vec<&str> = self.params.iter().map(|p| p.key).collect();
        keys.join(", ")
    }
}

const fn req(key: &'static str, quantity: Quantity) -> Param {
    Param {
        key,
        quantity,
        required: true,
    }
}

const CYCLES: Param = Param {
    key: "cycles",
    quantity: Quantity::Count,
    required: false,
};

/// The most parameters a kind has (chirp's five).
pub const MAX_PARAMS: usize = 5;

/// The reference kinds and their parameters (docs/control.md §7, docs/protocol.md): the one
/// list the command-line grammar ([`super::reference_text`]), the socket's command parser
/// ([`super::command_json`]), [`Reference::describe`] and [`lab_units`] read. Serde's form
/// of [`Reference`] has the same keys (a test checks every kind).
pub const KINDS: &[KindSpec] = &[
    KindSpec {
        kind: "step",
        params: &[req("value", Quantity::Value)],
    },
    KindSpec {
        kind: "ramp",
        params: &[req("value", Quantity::Value), req("rate", Quantity::Rate)],
    },
    KindSpec {
        kind: "sine",
        params: &[
            req("offset", Quantity::Value),
            req("amplitude", Quantity::Value),
            req("frequency", Quantity::Frequency),
            CYCLES,
        ],
    },
    KindSpec {
        kind: "triangle",
        params: &[
            req("offset", Quantity::Value),
            req("amplitude", Quantity::Value),
            req("frequency", Quantity::Frequency),
            CYCLES,
        ],
    },
    KindSpec {
        kind: "chirp",
        params: &[
            req("offset", Quantity::Value),
            req("amplitude", Quantity::Value),
            req("f0", Quantity::Frequency),
            req("f1", Quantity::Frequency),
            req("duration", Quantity::Duration),
        ],
    },
    KindSpec {
        kind: "hold",
        params: &[],
    },
    KindSpec {
        kind: "trajectory",
        params: &[
            req("table", Quantity::Count),
            req("duration", Quantity::Duration),
            req("repeat", Quantity::Count),
        ],
    },
];

/// The kind names, comma-separated, for messages.
pub fn kind_names() -> String {
    let names: Vec<&str> = KINDS.iter().map(|k| k.kind).collect();
    names.join(", ")
}

/// The table entry of the kind called `kind`.
pub fn kind_spec(kind: &str) -> Option<&'static KindSpec> {
    KINDS.iter().find(|k| k.kind == kind)
}

/// A reference description ([`Reference::describe`], SI: `step value=2e-4`) in lab
/// units (`step value=200.0 um`): positions in um, currents in A (`current`: the
/// reference is a current), rates per second, frequencies in Hz, durations in s — the
/// unit of each key from [`KINDS`]. Text that is not such a description is returned as
/// it is.
pub fn lab_units(desc: &str, current: bool) -> String {
    // A note in parentheses after the description stays as it is.
    if let Some(i) = desc.find(" (") {
        return format!("{}{}", lab_units(&desc[..i], current), &desc[i..]);
    }
    let mut words = desc.split_whitespace();
    let Some(kind) = words.next() else {
        return desc.to_string();
    };
    let Some(spec) = kind_spec(kind) else {
        return desc.to_string();
    };
    let mut out = vec![kind.to_string()];
    for w in words {
        let Some((key, value)) = w.split_once('=') else {
            return desc.to_string();
        };
        let (Some(param), Ok(v)) = (spec.param(key), value.parse::<f64>()) else {
            return desc.to_string();
        };
        out.push(format!("{key}={}", lab_value(v, param.quantity, current)));
    }
    out.join(" ")
}

/// One value in lab units: positions in um (1 decimal), currents in A (3 decimals), rates
/// per second, frequencies in Hz, durations in s, counts bare.
pub fn lab_value(v: f64, q: Quantity, current: bool) -> String {
    match q {
        Quantity::Value if current => format!("{v:.3} A"),
        Quantity::Current => format!("{v:.3} A"),
        Quantity::Value | Quantity::Position => format!("{:.1} um", v * 1e6),
        Quantity::Rate if current => format!("{v} A/s"),
        Quantity::Rate => format!("{:.1} um/s", v * 1e6),
        Quantity::Frequency => format!("{v} Hz"),
        Quantity::Duration => format!("{v} s"),
        Quantity::Count => format!("{v}"),
    }
}

/// A parameter a kind needs and was not given ([`Reference::from_values`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("`{kind}` needs `{key}`")]
pub struct MissingParam {
    pub kind: &'static str,
    pub key: &'static str,
}

/// Why a reference was refused; maps onto the socket's error codes.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReferenceError {
    #[error("{0}")]
    Invalid(String),
    #[error("{0}")]
    OutOfRange(String),
}

/// Why a command was refused, as plain data: found without allocating (the control
/// thread checks every command with it) and turned into a message only off the
/// control thread, by `Display`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Violation {
    /// A field that must be a finite number.
    NotFinite { field: &'static str, value: f64 },
    /// A field that must be positive.
    NotPositive { field: &'static str, value: f64 },
    /// A field that must not be negative.
    Negative { field: &'static str, value: f64 },
    /// A field above the bound the config key `key` sets.
    AboveBound {
        field: &'static str,
        value: f64,
        unit: &'static str,
        bound: f64,
        key: &'static str,
    },
    /// Gains whose integral action dominates: ki above `bound`·kp.
    IntegralDominates { kp: f64, ki: f64, bound: f64 },
    /// A frequency at or above the Nyquist rate of the loop.
    AtNyquist {
        field: &'static str,
        value: f64,
        nyquist_hz: f64,
    },
    /// A ramp steeper than the steepest sine the frequency bound accepts.
    RampTooSteep {
        value: f64,
        unit: &'static str,
        bound: f64,
        max_reference_hz: f64,
    },
    /// Part of the reference outside the accepted range.
    Span {
        kind: &'static str,
        lo: f64,
        hi: f64,
        min: f64,
        max: f64,
        unit: &'static str,
    },
    /// A field that must be a whole number (a count, a table number).
    NotWhole { field: &'static str, value: f64 },
    /// A reference while the mode is off.
    ModeOff,
}

impl Violation {
    /// The socket's error class: `invalid_argument` for non-numbers, `not_allowed` in
    /// mode off, `out_of_range` for everything else.
    pub fn is_invalid(&self) -> bool {
        matches!(
            self,
            Violation::NotFinite { .. } | Violation::NotWhole { .. }
        )
    }
}

impl std::fmt::Display for Violation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Violation::NotFinite { field, value } => {
                write!(f, "{field} must be a finite number, got {value}")
            }
            Violation::NotPositive { field, value } => {
                write!(f, "{field} must be positive, got {value}")
            }
            Violation::Negative { field, value } => {
                write!(f, "{field} must not be negative, got {value}")
            }
            Violation::AboveBound {
                field,
                value,
                unit,
                bound,
                key,
            } => write!(
                f,
                "{field} = {value:e} {unit} is above the bound {key} = {bound:e} {unit}"
            ),
            Violation::IntegralDominates { kp, ki, bound } => write!(
                f,
                "ki = {ki:e} A/(m·s) is above control.ki_over_kp_max × kp = {bound} 1/s × \
                 {kp:e} A/m: the integral action may not dominate the proportional one"
            ),
            Violation::AtNyquist {
                field,
                value,
                nyquist_hz,
            } => write!(
                f,
                "{field} = {value} Hz must be below the Nyquist rate {nyquist_hz} Hz"
            ),
            Violation::RampTooSteep {
                value,
                unit,
                bound,
                max_reference_hz,
            } => write!(
                f,
                "rate = {value:e} {unit}/s is above {bound:e} {unit}/s, the steepest slope of a \
                 full-range sine at control.max_reference_hz = {max_reference_hz} Hz"
            ),
            Violation::Span {
                kind,
                lo,
                hi,
                min,
                max,
                unit,
            } => write!(
                f,
                "{kind} reference spans {lo:e} .. {hi:e} {unit}, outside the limits \
                 {min:e} .. {max:e} {unit}"
            ),
            Violation::NotWhole { field, value } => {
                write!(f, "{field} must be a whole number, got {value}")
            }
            Violation::ModeOff => {
                f.write_str("mode is off: choose a mode (current, pi, ff, 2dof) before a reference")
            }
        }
    }
}

impl From<Violation> for ReferenceError {
    fn from(v: Violation) -> Self {
        if v.is_invalid() {
            ReferenceError::Invalid(v.to_string())
        } else {
            ReferenceError::OutOfRange(v.to_string())
        }
    }
}

/// What a reference is checked against: the accepted range in its unit, the
/// highest frequency and the steepest ramp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceBounds {
    /// Lowest and highest accepted value.
    pub min: f64,
    pub max: f64,
    /// "m" or "A".
    pub unit: &'static str,
    /// Frequencies must be below this (the loop's Nyquist rate), Hz.
    pub nyquist_hz: f64,
    /// Frequencies must be at most this (`control.max_reference_hz`), Hz.
    pub max_hz: f64,
    /// Ramps must be at most this steep, unit/s.
    pub max_rate: f64,
}

impl ReferenceBounds {
    /// The range `[min, max]` at a loop rate, with the frequency bound `max_hz`; ramps
    /// are bounded by the steepest sine that bound accepts, a full-range sine at
    /// `max_hz`: π·(max − min)·max_hz.
    pub fn new(min: f64, max: f64, unit: &'static str, rate_hz: f64, max_hz: f64) -> Self {
        Self {
            min,
            max,
            unit,
            nyquist_hz: rate_hz / 2.0,
            max_hz,
            max_rate: PI * (max - min) * max_hz,
        }
    }
}

fn check_finite(field: &'static str, value: f64) -> Result<(), Violation> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(Violation::NotFinite { field, value })
    }
}

fn check_positive(field: &'static str, value: f64) -> Result<(), Violation> {
    check_finite(field, value)?;
    if value > 0.0 {
        Ok(())
    } else {
        Err(Violation::NotPositive { field, value })
    }
}

impl Reference {
    pub fn kind(&self) -> &'static str {
        self.spec().kind
    }

    /// This reference's entry in [`KINDS`].
    pub fn spec(&self) -> &'static KindSpec {
        let i = match self {
            Reference::Step { .. } => 0,
            Reference::Ramp { .. } => 1,
            Reference::Sine { .. } => 2,
            Reference::Triangle { .. } => 3,
            Reference::Chirp { .. } => 4,
            Reference::Hold => 5,
            Reference::Trajectory { .. } => 6,
        };
        &KINDS[i]
    }

    /// The parameter values in the order of [`KindSpec::params`]; `None` for an optional
    /// parameter left out and past the kind's last parameter.
    pub fn values(&self) -> [Option<f64>; MAX_PARAMS] {
        match *self {
            Reference::Step { value } => [Some(value), None, None, None, None],
            Reference::Ramp { value, rate } => [Some(value), Some(rate), None, None, None],
            Reference::Sine {
                offset,
                amplitude,
                frequency,
                cycles,
            }
            | Reference::Triangle {
                offset,
                amplitude,
                frequency,
                cycles,
            } => [Some(offset), Some(amplitude), Some(frequency), cycles, None],
            Reference::Chirp {
                offset,
                amplitude,
                f0,
                f1,
                duration,
            } => [
                Some(offset),
                Some(amplitude),
                Some(f0),
                Some(f1),
                Some(duration),
            ],
            Reference::Hold => [None; MAX_PARAMS],
            Reference::Trajectory {
                table,
                duration,
                repeat,
            } => [Some(table), Some(duration), Some(repeat), None, None],
        }
    }

    /// The reference of kind `spec` from its parameter values, given in the order of
    /// `spec.params` (the inverse of [`Reference::values`]).
    pub fn from_values(
        spec: &'static KindSpec,
        values: &[Option<f64>; MAX_PARAMS],
    ) -> Result<Reference, MissingParam> {
        let need = |i: usize| {
            values[i].ok_or(MissingParam {
                kind: spec.kind,
                key: spec.params[i].key,
            })
        };
        Ok(match spec.kind {
            "step" => Reference::Step { value: need(0)? },
            "ramp" => Reference::Ramp {
                value: need(0)?,
                rate: need(1)?,
            },
            "sine" => Reference::Sine {
                offset: need(0)?,
                amplitude: need(1)?,
                frequency: need(2)?,
                cycles: values[3],
            },
            "triangle" => Reference::Triangle {
                offset: need(0)?,
                amplitude: need(1)?,
                frequency: need(2)?,
                cycles: values[3],
            },
            "chirp" => Reference::Chirp {
                offset: need(0)?,
                amplitude: need(1)?,
                f0: need(2)?,
                f1: need(3)?,
                duration: need(4)?,
            },
            "trajectory" => Reference::Trajectory {
                table: need(0)?,
                duration: need(1)?,
                repeat: need(2)?,
            },
            _ => Reference::Hold,
        })
    }

    /// The lowest and highest value the reference takes, or `None` for `hold`.
    pub fn span(&self) -> Option<(f64, f64)> {
        match *self {
            Reference::Step { value } | Reference::Ramp { value, .. } => Some((value, value)),
            Reference::Sine {
                offset, amplitude, ..
            }
            | Reference::Triangle {
                offset, amplitude, ..
            }
            | Reference::Chirp {
                offset, amplitude, ..
            } => Some((offset - amplitude.abs(), offset + amplitude.abs())),
            // The table's own range was checked when it was built (docs/control.md §7).
            Reference::Hold | Reference::Trajectory { .. } => None,
        }
    }

    /// Finite numbers, positive rates and frequencies, and the whole span inside
    /// `[lo, hi]` (`unit` names the unit in messages), frequencies below the Nyquist
    /// rate of `rate_hz`. A client's pre-check: the daemon's own bounds (frequency,
    /// ramp rate) are [`Self::check`]'s.
    pub fn validate(
        &self,
        lo: f64,
        hi: f64,
        unit: &'static str,
        rate_hz: f64,
    ) -> Result<(), ReferenceError> {
        let bounds = ReferenceBounds {
            min: lo,
            max: hi,
            unit,
            nyquist_hz: rate_hz / 2.0,
            max_hz: f64::INFINITY,
            max_rate: f64::INFINITY,
        };
        Ok(self.check(&bounds)?)
    }

    /// The one check of a reference: finite numbers, positive rates, frequencies,
    /// cycles and durations, frequencies at most `max_hz` and below Nyquist, ramps at
    /// most `max_rate`, and the whole span inside `[min, max]`. Never allocates.
    pub fn check(&self, b: &ReferenceBounds) -> Result<(), Violation> {
        let frequency = |field: &'static str, f: f64| {
            check_positive(field, f)?;
            if f >= b.nyquist_hz {
                return Err(Violation::AtNyquist {
                    field,
                    value: f,
                    nyquist_hz: b.nyquist_hz,
                });
            }
            if f > b.max_hz {
                return Err(Violation::AboveBound {
                    field,
                    value: f,
                    unit: "Hz",
                    bound: b.max_hz,
                    key: "control.max_reference_hz",
                });
            }
            Ok(())
        };
        match *self {
            Reference::Step { value } => check_finite("value", value)?,
            Reference::Ramp { value, rate } => {
                check_finite("value", value)?;
                check_positive("rate", rate)?;
                if rate > b.max_rate {
                    return Err(Violation::RampTooSteep {
                        value: rate,
                        unit: b.unit,
                        bound: b.max_rate,
                        max_reference_hz: b.max_hz,
                    });
                }
            }
            Reference::Sine {
                offset,
                amplitude,
                frequency: f,
                cycles,
            }
            | Reference::Triangle {
                offset,
                amplitude,
                frequency: f,
                cycles,
            } => {
                check_finite("offset", offset)?;
                check_finite("amplitude", amplitude)?;
                frequency("frequency", f)?;
                if let Some(c) = cycles {
                    check_positive("cycles", c)?;
                }
            }
            Reference::Chirp {
                offset,
                amplitude,
                f0,
                f1,
                duration,
            } => {
                check_finite("offset", offset)?;
                check_finite("amplitude", amplitude)?;
                frequency("f0", f0)?;
                frequency("f1", f1)?;
                check_positive("duration", duration)?;
            }
            Reference::Hold => {}
            Reference::Trajectory {
                table,
                duration,
                repeat,
            } => {
                check_finite("table", table)?;
                if table < 0.0 || table.fract() != 0.0 {
                    return Err(Violation::NotWhole {
                        field: "table",
                        value: table,
                    });
                }
                check_positive("duration", duration)?;
                check_positive("repeat", repeat)?;
                if repeat.fract() != 0.0 {
                    return Err(Violation::NotWhole {
                        field: "repeat",
                        value: repeat,
                    });
                }
            }
        }
        if let Some((lo, hi)) = self.span() {
            // A span of finite parts can still overflow (offset ± amplitude).
            if !(lo.is_finite() && hi.is_finite()) || lo < b.min - 1e-15 || hi > b.max + 1e-15 {
                return Err(Violation::Span {
                    kind: self.kind(),
                    lo,
                    hi,
                    min: b.min,
                    max: b.max,
                    unit: b.unit,
                });
            }
        }
        Ok(())
    }

    /// Value at time `t` since the reference was set, starting from `start` (the
    /// reference in force when it was set; used by ramp and hold).
    #[inline]
    pub fn value_at(&self, t: f64, start: f64) -> f64 {
        match *self {
            Reference::Step { value } => value,
            Reference::Ramp { value, rate } => {
                let travel = rate * t;
                if value >= start {
                    (start + travel).min(value)
                } else {
                    (start - travel).max(value)
                }
            }
            Reference::Sine {
                offset,
                amplitude,
                frequency,
                cycles,
            } => {
                let t = bounded(t, cycles.map(|c| c / frequency));
                offset + amplitude * (2.0 * PI * frequency * t).sin()
            }
            Reference::Triangle {
                offset,
                amplitude,
                frequency,
                cycles,
            } => {
                let t = bounded(t, cycles.map(|c| c / frequency));
                offset + amplitude * triangle_wave(frequency * t)
            }
            Reference::Chirp {
                offset,
                amplitude,
                f0,
                f1,
                duration,
            } => {
                let t = t.min(duration);
                let phase = 2.0 * PI * (f0 * t + (f1 - f0) * t * t / (2.0 * duration));
                offset + amplitude * phase.sin()
            }
            // The controller reads the values from its table ([`ReferenceGenerator::value_played`]);
            // without one the reference holds.
            Reference::Hold | Reference::Trajectory { .. } => start,
        }
    }

    /// The period of a periodic reference (sine, triangle: 1/frequency), s; `None` for
    /// the others. Learning (docs/control.md §8) needs it.
    pub fn period(&self) -> Option<f64> {
        match *self {
            Reference::Sine { frequency, .. } | Reference::Triangle { frequency, .. } => {
                Some(1.0 / frequency)
            }
            Reference::Trajectory {
                duration, repeat, ..
            } if repeat > 1.0 => Some(duration),
            _ => None,
        }
    }

    /// Time after which the value no longer changes, if finite.
    pub fn duration(&self, start: f64) -> Option<f64> {
        match *self {
            Reference::Step { .. } | Reference::Hold => Some(0.0),
            Reference::Ramp { value, rate } => Some((value - start).abs() / rate),
            Reference::Sine {
                frequency, cycles, ..
            }
            | Reference::Triangle {
                frequency, cycles, ..
            } => cycles.map(|c| c / frequency),
            Reference::Chirp { duration, .. } => Some(duration),
            Reference::Trajectory {
                duration, repeat, ..
            } => Some(duration * repeat),
        }
    }

    /// A one-line description for `status` and the log: the kind, then `key=value` in SI
    /// for each parameter given (positions, currents and rates in `{:e}` form).
    pub fn describe(&self) -> String {
        let spec = self.spec();
        let mut out = spec.kind.to_string();
        for (p, v) in spec.params.iter().zip(self.values()) {
            let Some(v) = v else { continue };
            match p.quantity {
                Quantity::Value | Quantity::Position | Quantity::Current | Quantity::Rate => {
                    out.push_str(&format!(" {}={v:e}", p.key))
                }
                _ => out.push_str(&format!(" {}={v}", p.key)),
            }
        }
        out
    }
}

fn bounded(t: f64, end: Option<f64>) -> f64 {
    match end {
        Some(e) => t.min(e),
        None => t,
    }
}

/// Unit triangle wave of phase `x` (cycles): 0 at 0, +1 at ¼, −1 at ¾.
#[inline]
pub fn triangle_wave(x: f64) -> f64 {
    let f = x - x.floor();
    if f < 0.25 {
        4.0 * f
    } else if f < 0.75 {
        2.0 - 4.0 * f
    } else {
        4.0 * f - 4.0
    }
}

/// The reference in force and when it was set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceGenerator {
    active: Reference,
    set_at: u64,
    start: f64,
    last: f64,
    ts: f64,
}

impl ReferenceGenerator {
    pub fn new(ts: f64, initial: f64) -> Self {
        Self {
            active: Reference::Hold,
            set_at: 0,
            start: initial,
            last: initial,
            ts,
        }
    }

    pub fn active(&self) -> &Reference {
        &self.active
    }

    /// The last value produced.
    pub fn last(&self) -> f64 {
        self.last
    }

    /// Start `r` at cycle `seq` from the present value.
    pub fn set(&mut self, r: Reference, seq: u64) {
        self.active = r;
        self.set_at = seq;
        self.start = self.last;
    }

    /// Replace the present value by a constant (bumpless mode changes).
    pub fn hold_at(&mut self, value: f64, seq: u64) {
        self.active = Reference::Hold;
        self.set_at = seq;
        self.start = value;
        self.last = value;
    }

    /// Value at cycle `seq`.
    #[inline]
    pub fn value(&mut self, seq: u64) -> f64 {
        let t = seq.saturating_sub(self.set_at) as f64 * self.ts;
        self.last = self.active.value_at(t, self.start);
        self.last
    }

    /// Value at cycle `seq` of a played trajectory whose table is `table`
    /// (docs/control.md §7): pass after pass with the fractional remainder of a
    /// duration kept, the end value after the last pass. Any other reference is
    /// [`Self::value`]'s; a trajectory without its table holds the last value. O(1),
    /// no allocation.
    #[inline]
    pub fn value_played(&mut self, seq: u64, table: Option<&PlayTable>) -> f64 {
        let Reference::Trajectory {
            table: id,
            duration,
            repeat,
        } = self.active
        else {
            return self.value(seq);
        };
        let Some(tr) = table.filter(|t| t.id as f64 == id) else {
            // Not its table (the loop never applies one without it): hold.
            return self.last;
        };
        let t = seq.saturating_sub(self.set_at) as f64 * self.ts;
        self.last = if t >= duration * repeat {
            tr.trajectory.value_at(duration)
        } else {
            tr.trajectory.value_at(t % duration)
        };
        self.last
    }

    /// Whether a finite reference has ended by cycle `seq`.
    pub fn finished(&self, seq: u64) -> bool {
        let t = seq.saturating_sub(self.set_at) as f64 * self.ts;
        self.active.duration(self.start).is_some_and(|d| t >= d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn descriptions_read_in_lab_units() {
        assert_eq!(lab_units("step value=2e-4", false), "step value=200.0 um");
        assert_eq!(
            lab_units(
                "sine offset=2e-4 amplitude=1.5e-4 frequency=1 (continued in pi)",
                false
            ),
            "sine offset=200.0 um amplitude=150.0 um frequency=1 Hz (continued in pi)"
        );
        assert_eq!(lab_units("step value=1.5e0", true), "step value=1.500 A");
        assert_eq!(
            lab_units("hold (after the mode change)", false),
            "hold (after the mode change)"
        );
        assert_eq!(lab_units("not=a=description", false), "not=a=description");
    }

    #[test]
    fn periodic_references_start_at_phase_zero_and_hold_at_the_end() {
        let s = Reference::Sine {
            offset: 2e-4,
            amplitude: 1e-4,
            frequency: 1.0,
            cycles: Some(2.0),
        };
        assert_eq!(s.value_at(0.0, 0.0), 2e-4);
        assert!((s.value_at(0.25, 0.0) - 3e-4).abs() < 1e-15);
        assert!((s.value_at(5.0, 0.0) - 2e-4).abs() < 1e-15);
        let t = Reference::Triangle {
            offset: 2.5,
            amplitude: 2.5,
            frequency: 0.1,
            cycles: None,
        };
        assert_eq!(t.value_at(0.0, 0.0), 2.5);
        assert!((t.value_at(2.5, 0.0) - 5.0).abs() < 1e-12);
        assert!((t.value_at(7.5, 0.0) - 0.0).abs() < 1e-12);
        assert!((t.value_at(5.0, 0.0) - 2.5).abs() < 1e-12);
    }

    #[test]
    fn only_sine_and_triangle_have_a_period() {
        let sine = Reference::Sine {
            offset: 2e-4,
            amplitude: 1e-4,
            frequency: 0.7,
            cycles: Some(3.0),
        };
        assert_eq!(sine.period(), Some(1.0 / 0.7));
        let tri = Reference::Triangle {
            offset: 2e-4,
            amplitude: 1e-4,
            frequency: 0.1,
            cycles: None,
        };
        assert_eq!(tri.period(), Some(10.0));
        for r in [
            Reference::Step { value: 1e-4 },
            Reference::Ramp {
                value: 1e-4,
                rate: 1.0,
            },
            Reference::Chirp {
                offset: 2e-4,
                amplitude: 1e-5,
                f0: 1.0,
                f1: 2.0,
                duration: 1.0,
            },
            Reference::Hold,
        ] {
            assert_eq!(r.period(), None, "{r:?}");
        }
    }

    #[test]
    fn ramp_and_chirp() {
        let r = Reference::Ramp {
            value: 1e-4,
            rate: 1e-3,
        };
        assert!((r.value_at(0.05, 2e-4) - 1.5e-4).abs() < 1e-15);
        assert_eq!(r.value_at(1.0, 2e-4), 1e-4);
        assert!((r.duration(2e-4).unwrap() - 0.1).abs() < 1e-12);
        let c = Reference::Chirp {
            offset: 0.0,
            amplitude: 1.0,
            f0: 1.0,
            f1: 11.0,
            duration: 2.0,
        };
        // Instantaneous frequency f0 + (f1 − f0) t / D: 6 Hz at t = 1 s.
        let dt = 1e-6;
        let phase = |t: f64| 1.0 * t + 10.0 * t * t / 4.0;
        assert!(((phase(1.0 + dt) - phase(1.0)) / dt - 6.0).abs() < 1e-4);
        assert_eq!(c.value_at(3.0, 0.0), c.value_at(2.0, 0.0));
    }

    #[test]
    fn validation_refuses_bad_values_and_spans() {
        let ok = Reference::Sine {
            offset: 2e-4,
            amplitude: 1.5e-4,
            frequency: 1.0,
            cycles: None,
        };
        assert!(ok.validate(0.0, 4.5e-4, "m", 2000.0).is_ok());
        let wide = Reference::Sine {
            offset: 2e-4,
            amplitude: 3e-4,
            frequency: 1.0,
            cycles: None,
        };
        assert!(matches!(
            wide.validate(0.0, 4.5e-4, "m", 2000.0),
            Err(ReferenceError::OutOfRange(_))
        ));
        let nan = Reference::Step { value: f64::NAN };
        assert!(matches!(
            nan.validate(0.0, 1.0, "m", 2000.0),
            Err(ReferenceError::Invalid(_))
        ));
        let fast = Reference::Sine {
            offset: 0.5,
            amplitude: 0.1,
            frequency: 1500.0,
            cycles: None,
        };
        assert!(fast.validate(0.0, 1.0, "m", 2000.0).is_err());
        let zero_rate = Reference::Ramp {
            value: 0.5,
            rate: 0.0,
        };
        assert!(zero_rate.validate(0.0, 1.0, "m", 2000.0).is_err());
    }

    #[test]
    fn generator_times_from_the_cycle_it_was_set() {
        let mut g = ReferenceGenerator::new(0.001, 0.0);
        g.set(
            Reference::Ramp {
                value: 1.0,
                rate: 10.0,
            },
            100,
        );
        assert_eq!(g.value(100), 0.0);
        assert!((g.value(150) - 0.5).abs() < 1e-12);
        assert!(!g.finished(150));
        assert!(g.finished(200));
        assert_eq!(g.value(200), 1.0);
        g.set(Reference::Hold, 200);
        assert!((g.value(300) - 1.0).abs() < 1e-12);
    }

    fn examples() -> Vec<Reference> {
        vec![
            Reference::Step { value: 2e-4 },
            Reference::Ramp {
                value: 2e-4,
                rate: 1e-3,
            },
            Reference::Sine {
                offset: 2e-4,
                amplitude: 1e-4,
                frequency: 1.0,
                cycles: Some(3.0),
            },
            Reference::Triangle {
                offset: 2.5,
                amplitude: 2.5,
                frequency: 0.1,
                cycles: Some(2.0),
            },
            Reference::Chirp {
                offset: 2e-4,
                amplitude: 1e-5,
                f0: 1.0,
                f1: 300.0,
                duration: 10.0,
            },
            Reference::Hold,
            Reference::Trajectory {
                table: 2.0,
                duration: 1.5,
                repeat: 3.0,
            },
        ]
    }

    #[test]
    fn serde_form_has_the_keys_of_the_kind_table() {
        let examples = examples();
        assert_eq!(examples.len(), KINDS.len(), "one example per kind");
        for r in examples {
            let v = serde_json::to_value(r).unwrap();
            let obj = v.as_object().unwrap();
            assert_eq!(obj["kind"], r.kind());
            let mut keys: Vec<&str> = obj
                .keys()
                .map(String::as_str)
                .filter(|k| *k != "kind")
                .collect();
            let mut table: Vec<&str> = r.spec().params.iter().map(|p| p.key).collect();
            keys.sort_unstable();
            table.sort_unstable();
            assert_eq!(keys, table, "{r:?}");
            assert_eq!(Reference::from_values(r.spec(), &r.values()), Ok(r));
        }
    }

    #[test]
    fn descriptions_keep_their_form() {
        assert_eq!(
            Reference::Sine {
                offset: 2e-4,
                amplitude: 1.5e-4,
                frequency: 1.0,
                cycles: None
            }
            .describe(),
            "sine offset=2e-4 amplitude=1.5e-4 frequency=1"
        );
        assert_eq!(
            Reference::Chirp {
                offset: 2e-4,
                amplitude: 1e-5,
                f0: 1.0,
                f1: 300.0,
                duration: 10.0
            }
            .describe(),
            "chirp offset=2e-4 amplitude=1e-5 f0=1 f1=300 duration=10"
        );
        assert_eq!(
            Reference::Triangle {
                offset: 2.5,
                amplitude: 2.5,
                frequency: 0.1,
                cycles: Some(2.0)
            }
            .describe(),
            "triangle offset=2.5e0 amplitude=2.5e0 frequency=0.1 cycles=2"
        );
        assert_eq!(Reference::Hold.describe(), "hold");
    }

    #[test]
    fn json_form() {
        let r: Reference =
            serde_json::from_str(r#"{"kind":"sine","offset":1,"amplitude":0.5,"frequency":2}"#)
                .unwrap();
        assert_eq!(
            r,
            Reference::Sine {
                offset: 1.0,
                amplitude: 0.5,
                frequency: 2.0,
                cycles: None
            }
        );
    }
}
