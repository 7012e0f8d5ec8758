//! The identification excitations (docs/control.md §7, docs/cli.md `experiment`), designed
//! before anything moves: the seed's hysteresis triangles and the FRF sine sequence, each
//! as an [`ExcitationPlan`] — the references a daemon runs in `current` mode, then a ramp
//! back to 0 A — checked against the limits the daemon reports in its `status`.
//!
//! - Hysteresis: for each amplitude A a triangle spanning 0..A (offset A/2, amplitude
//!   A/2), reached by a ramp to its offset, for `msmctl identify hysteresis`.
//! - FRF: a sine sequence at log-spaced frequencies around a bias current, for
//!   `msmctl identify frf`.

use crate::config::CURRENT_LIMIT_A;
use crate::control::{Reference, ReferenceError};
use crate::ipc::Status;

/// Cycles waited beyond a reference's own duration: the reference is set at the
/// cycle boundary before the confirmation, so one cycle is enough; two for margin.
pub const MARGIN_CYCLES: u64 = 2;

/// Why an excitation does not fit the daemon, or a plan would not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExcitationError {
    #[error("the daemon's status has no valid loop.rate_hz (got {0})")]
    NoRate(f64),
    #[error("amplitude {amplitude} is above {limit} A, {source_}", amplitude = fmt_a(*.amplitude))]
    AmplitudeAboveLimit {
        amplitude: f64,
        limit: f64,
        source_: &'static str,
    },
    #[error(
        "bias {} plus amplitude {} reaches {}, above {limit} A, {source_}",
        fmt_a(*.bias), fmt_a(*.amplitude), fmt_a(*.bias + *.amplitude)
    )]
    SpanAboveLimit {
        bias: f64,
        amplitude: f64,
        limit: f64,
        source_: &'static str,
    },
    #[error("{what} {frequency} Hz must be below the daemon's Nyquist rate {nyquist} Hz")]
    AtNyquist {
        what: &'static str,
        frequency: f64,
        nyquist: f64,
    },
    #[error(
        "{what} {frequency} Hz is above the daemon's control.max_reference_hz = {bound} Hz: \
         lower it, or raise control.max_reference_hz in the daemon's config for the \
         identification run"
    )]
    AboveMaxReference {
        what: &'static str,
        frequency: f64,
        bound: f64,
    },
    /// (The refusal is part of the message, not a separate source, so that a chain of
    /// causes does not print it twice.)
    #[error("{step}: {error}")]
    Refused { step: String, error: ReferenceError },
    #[error("{0} never ends")]
    Endless(String),
}

fn fmt_a(a: f64) -> String {
    format!("{a:.3} A")
}

/// What the daemon allows, from its `status`.
#[derive(Debug, Clone, PartialEq)]
pub struct DaemonLimits {
    /// The loop rate, Hz (`loop.rate_hz`).
    pub rate_hz: f64,
    /// Highest current reference, A.
    pub current_max: f64,
    /// Where `current_max` came from, for messages.
    pub current_max_source: &'static str,
    /// Highest reference frequency the daemon accepts, Hz (`control.max_reference_hz`),
    /// if it reports one.
    pub max_reference_hz: Option<f64>,
}

impl DaemonLimits {
    /// The limits of a `status` (docs/protocol.md): `loop.rate_hz`, `limits.current_max`
    /// and `limits.max_reference_hz`.
    pub fn from_status(s: &Status) -> Result<DaemonLimits, ExcitationError> {
        DaemonLimits::from_reported(
            s.loop_.rate_hz,
            Some(s.limits.current_max),
            Some(s.limits.max_reference_hz),
        )
    }

    /// The limits from what a daemon reports: a current limit above the amplifier's 5 A
    /// (docs/config.md, docs/control.md §4), or none, is replaced by the amplifier's;
    /// a frequency bound that is not a positive number is taken as none.
    pub fn from_reported(
        rate_hz: f64,
        current_max: Option<f64>,
        max_reference_hz: Option<f64>,
    ) -> Result<DaemonLimits, ExcitationError> {
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Err(ExcitationError::NoRate(rate_hz));
        }
        let reported = current_max.filter(|c| c.is_finite() && *c > 0.0);
        let (current_max, current_max_source) = match reported {
            Some(c) if c <= CURRENT_LIMIT_A => (c, "the daemon's control.current_max"),
            _ => (
                CURRENT_LIMIT_A,
                "the amplifier limit (the daemon's status reports no lower current_max)",
            ),
        };
        Ok(DaemonLimits {
            rate_hz,
            current_max,
            current_max_source,
            max_reference_hz: max_reference_hz.filter(|f| f.is_finite() && *f > 0.0),
        })
    }

    pub fn nyquist(&self) -> f64 {
        self.rate_hz / 2.0
    }

    /// A frequency the daemon accepts: below Nyquist and at most `max_reference_hz`.
    fn check_frequency(&self, what: &'static str, frequency: f64) -> Result<(), ExcitationError> {
        if frequency >= self.nyquist() {
            return Err(ExcitationError::AtNyquist {
                what,
                frequency,
                nyquist: self.nyquist(),
            });
        }
        if let Some(bound) = self.max_reference_hz.filter(|&f| frequency > f) {
            return Err(ExcitationError::AboveMaxReference {
                what,
                frequency,
                bound,
            });
        }
        Ok(())
    }
}

/// One excitation as the daemon will run it: the references in order, all in `current`
/// mode, then a ramp back to 0 A at `return_rate`.
#[derive(Debug, Clone, PartialEq)]
pub struct ExcitationPlan {
    /// `hysteresis` or `frf`: the `msmctl identify` verb the log is for.
    pub kind: &'static str,
    pub steps: Vec<Reference>,
    /// A/s.
    pub return_rate: f64,
}

/// The hysteresis excitation in SI, its arguments checked by the caller (positive,
/// amplitudes within the amplifier's 5 A).
#[derive(Debug, Clone, PartialEq)]
pub struct HysteresisExcitation {
    /// Peak currents, A.
    pub amplitudes: Vec<f64>,
    /// Hz.
    pub frequency: f64,
    /// Periods per triangle.
    pub cycles: f64,
    /// A/s; `None`: each triangle's own slope.
    pub ramp_rate: Option<f64>,
}

impl HysteresisExcitation {
    /// Check against the daemon's limits.
    pub fn check(&self, lim: &DaemonLimits) -> Result<(), ExcitationError> {
        if let Some(&amplitude) = self.amplitudes.iter().find(|&&a| a > lim.current_max) {
            return Err(ExcitationError::AmplitudeAboveLimit {
                amplitude,
                limit: lim.current_max,
                source_: lim.current_max_source,
            });
        }
        lim.check_frequency("triangle frequency", self.frequency)
    }

    /// Slope of the 0..A triangle at `frequency`: 2·A per period, A/s.
    fn slope(&self, a: f64) -> f64 {
        2.0 * a * self.frequency
    }

    /// For each amplitude A: a ramp to A/2, then a triangle of offset A/2 and amplitude
    /// A/2 (it starts at its offset going up, docs/control.md §7, so it spans 0..A).
    pub fn plan(&self) -> ExcitationPlan {
        let mut steps = Vec::new();
        for &a in &self.amplitudes {
            steps.push(Reference::Ramp {
                value: a / 2.0,
                rate: self.ramp_rate.unwrap_or(self.slope(a)),
            });
            steps.push(Reference::Triangle {
                offset: a / 2.0,
                amplitude: a / 2.0,
                frequency: self.frequency,
                cycles: Some(self.cycles),
            });
        }
        let last = self.amplitudes.last().copied().unwrap_or(CURRENT_LIMIT_A);
        ExcitationPlan {
            kind: "hysteresis",
            steps,
            return_rate: self.ramp_rate.unwrap_or(self.slope(last)),
        }
    }
}

/// The FRF excitation in SI, its arguments checked by the caller (positive, the span
/// bias ± amplitude within 0..5 A, at least one frequency).
#[derive(Debug, Clone, PartialEq)]
pub struct FrfExcitation {
    /// A.
    pub bias: f64,
    /// A.
    pub amplitude: f64,
    /// Hz.
    pub from: f64,
    /// Hz.
    pub to: f64,
    pub points: u32,
    pub periods: u32,
    pub settle_periods: u32,
    /// A/s.
    pub ramp_rate: f64,
}

impl FrfExcitation {
    /// Check against the daemon's limits.
    pub fn check(&self, lim: &DaemonLimits) -> Result<(), ExcitationError> {
        if self.bias + self.amplitude > lim.current_max {
            return Err(ExcitationError::SpanAboveLimit {
                bias: self.bias,
                amplitude: self.amplitude,
                limit: lim.current_max,
                source_: lim.current_max_source,
            });
        }
        lim.check_frequency("highest frequency", self.to)
    }

    /// `points` frequencies from `from` to `to`, equally spaced on a log axis, both ends
    /// exact.
    pub fn frequencies(&self) -> Vec<f64> {
        let n = self.points as usize;
        if n == 1 {
            return vec![self.from];
        }
        let ratio = (self.to / self.from).ln();
        (0..n)
            .map(|k| match k {
                0 => self.from,
                k if k == n - 1 => self.to,
                k => self.from * (ratio * k as f64 / (n - 1) as f64).exp(),
            })
            .collect()
    }

    /// A ramp to the bias, then one sine per frequency of `settle_periods + periods`
    /// whole periods (each starts and ends at the bias, docs/control.md §7).
    pub fn plan(&self) -> ExcitationPlan {
        let mut steps = vec![Reference::Ramp {
            value: self.bias,
            rate: self.ramp_rate,
        }];
        let cycles = f64::from(self.settle_periods + self.periods);
        for f in self.frequencies() {
            steps.push(Reference::Sine {
                offset: self.bias,
                amplitude: self.amplitude,
                frequency: f,
                cycles: Some(cycles),
            });
        }
        ExcitationPlan {
            kind: "frf",
            steps,
            return_rate: self.ramp_rate,
        }
    }
}

/// Either excitation.
#[derive(Debug, Clone, PartialEq)]
pub enum Excitation {
    Hysteresis(HysteresisExcitation),
    Frf(FrfExcitation),
}

impl Excitation {
    /// The plan, once the excitation also fits the daemon's limits and every step would
    /// be accepted ([`ExcitationPlan::validate`]).
    pub fn plan(&self, lim: &DaemonLimits) -> Result<ExcitationPlan, ExcitationError> {
        let plan = match self {
            Excitation::Hysteresis(h) => {
                h.check(lim)?;
                h.plan()
            }
            Excitation::Frf(f) => {
                f.check(lim)?;
                f.plan()
            }
        };
        plan.validate(lim)?;
        Ok(plan)
    }
}

impl ExcitationPlan {
    /// Every step as the daemon will validate it (docs/protocol.md), a last guard before
    /// anything moves; every step must end.
    pub fn validate(&self, lim: &DaemonLimits) -> Result<(), ExcitationError> {
        for r in self.steps.iter().chain([&self.return_ramp()]) {
            r.validate(0.0, lim.current_max, "A", lim.rate_hz)
                .map_err(|error| ExcitationError::Refused {
                    step: describe(r),
                    error,
                })?;
            if r.duration(0.0).is_none() {
                return Err(ExcitationError::Endless(describe(r)));
            }
        }
        Ok(())
    }

    /// The ramp back to 0 A after the last step.
    pub fn return_ramp(&self) -> Reference {
        Reference::Ramp {
            value: 0.0,
            rate: self.return_rate,
        }
    }

    /// Control cycles each step takes from `start` A (the present current), the return
    /// ramp last.
    pub fn cycles(&self, start: f64, rate_hz: f64) -> Vec<u64> {
        let mut at = start;
        let mut out = Vec::new();
        for r in self.steps.iter().chain([&self.return_ramp()]) {
            let d = r.duration(at).unwrap_or(0.0);
            out.push(cycles_of(d, rate_hz));
            at = r.value_at(d, at);
        }
        out
    }
}

/// Control cycles a reference of `duration_s` takes at `rate_hz`, with
/// [`MARGIN_CYCLES`].
pub fn cycles_of(duration_s: f64, rate_hz: f64) -> u64 {
    (duration_s * rate_hz).ceil() as u64 + MARGIN_CYCLES
}

/// A current-mode reference in lab units, for progress and messages.
pub fn describe(r: &Reference) -> String {
    match *r {
        Reference::Ramp { value, rate } => format!("ramp to {} at {rate} A/s", fmt_a(value)),
        Reference::Triangle {
            offset,
            amplitude,
            frequency,
            cycles,
        } => format!(
            "triangle {} .. {} at {frequency} Hz, {}",
            fmt_a(offset - amplitude),
            fmt_a(offset + amplitude),
            periods(cycles)
        ),
        Reference::Sine {
            offset,
            amplitude,
            frequency,
            cycles,
        } => format!(
            "sine {} ± {} at {frequency:.4} Hz, {}",
            fmt_a(offset),
            fmt_a(amplitude),
            periods(cycles)
        ),
        other => other.describe(),
    }
}

fn periods(cycles: Option<f64>) -> String {
    match cycles {
        Some(1.0) => "1 period".into(),
        Some(c) => format!("{c} periods"),
        None => "endless".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lim(current_max: f64) -> DaemonLimits {
        DaemonLimits {
            rate_hz: 2000.0,
            current_max,
            current_max_source: "test",
            max_reference_hz: Some(100.0),
        }
    }

    fn hyst(amplitudes: &[f64], frequency: f64, cycles: f64) -> HysteresisExcitation {
        HysteresisExcitation {
            amplitudes: amplitudes.to_vec(),
            frequency,
            cycles,
            ramp_rate: None,
        }
    }

    fn frf(bias: f64, amplitude: f64, from: f64, to: f64, points: u32) -> FrfExcitation {
        FrfExcitation {
            bias,
            amplitude,
            from,
            to,
            points,
            periods: 10,
            settle_periods: 3,
            ramp_rate: 1.0,
        }
    }

    #[test]
    fn a_frequency_above_the_daemon_s_bound_is_refused_before_anything_moves() {
        let e = frf(1.0, 0.5, 1.0, 150.0, 5).check(&lim(5.0)).unwrap_err();
        assert!(
            matches!(e, ExcitationError::AboveMaxReference { bound, .. } if bound == 100.0),
            "{e}"
        );
        assert!(e.to_string().contains("control.max_reference_hz"), "{e}");
        frf(1.0, 0.5, 1.0, 100.0, 5).check(&lim(5.0)).unwrap();
    }

    #[test]
    fn triangles_span_zero_to_each_amplitude() {
        let plan = hyst(&[5.0, 4.0, 3.0, 2.0], 0.1, 1.0).plan();
        assert_eq!(plan.steps.len(), 8);
        for (i, a) in [5.0, 4.0, 3.0, 2.0].into_iter().enumerate() {
            let tri = plan.steps[2 * i + 1];
            let (lo, hi) = tri.span().unwrap();
            assert_eq!((lo, hi), (0.0, a), "{tri:?}");
            // The ramp ends where the triangle starts, at the slope it rises with.
            let Reference::Ramp { value, rate } = plan.steps[2 * i] else {
                panic!("{:?}", plan.steps[2 * i]);
            };
            assert_eq!(value, tri.value_at(0.0, 0.0));
            let dt = 1e-3;
            assert!((tri.value_at(dt, 0.0) - value - rate * dt).abs() < 1e-12);
        }
        assert_eq!(plan.return_rate, 2.0 * 2.0 * 0.1);
        assert!(plan.validate(&lim(5.0)).is_ok());
    }

    #[test]
    fn the_run_takes_its_periods_in_cycles() {
        let c = hyst(&[2.0], 1.0, 2.0).plan().cycles(0.0, 2000.0);
        // Ramp 0 → 1 A at 4 A/s: 0.25 s; triangle 2 periods: 2 s; the triangle
        // ends at its offset, so the return 1 → 0 A is 0.25 s again.
        assert_eq!(
            c,
            vec![
                500 + MARGIN_CYCLES,
                4000 + MARGIN_CYCLES,
                500 + MARGIN_CYCLES
            ]
        );
    }

    #[test]
    fn hysteresis_beyond_the_daemon_s_limits_is_refused() {
        let msg = hyst(&[4.0], 0.1, 1.0)
            .check(&lim(3.0))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("4.000 A") && msg.contains("above 3 A"),
            "{msg}"
        );
        let e = hyst(&[2.0], 1000.0, 1.0).check(&lim(5.0)).unwrap_err();
        assert!(matches!(e, ExcitationError::AtNyquist { .. }), "{e}");
        assert!(e.to_string().contains("Nyquist"), "{e}");
    }

    #[test]
    fn frf_frequencies_are_log_spaced_with_exact_ends() {
        let f = frf(2.5, 0.5, 1.0, 300.0, 20);
        let fs = f.frequencies();
        assert_eq!(fs.len(), 20);
        assert_eq!((fs[0], fs[19]), (1.0, 300.0));
        let r0 = fs[1] / fs[0];
        for w in fs.windows(2) {
            assert!((w[1] / w[0] - r0).abs() < 1e-12, "{fs:?}");
        }
        let plan = f.plan();
        assert_eq!(plan.steps.len(), 21);
        assert_eq!(
            plan.steps[0],
            Reference::Ramp {
                value: 2.5,
                rate: 1.0
            }
        );
        for s in &plan.steps[1..] {
            let Reference::Sine {
                offset,
                amplitude,
                frequency,
                cycles,
            } = *s
            else {
                panic!("{s:?}");
            };
            assert_eq!((offset, amplitude, cycles), (2.5, 0.5, Some(13.0)));
            // Whole periods: each sine ends at the bias, where the next starts.
            assert!((s.value_at(13.0 / frequency, 0.0) - 2.5).abs() < 1e-9);
        }
        assert!(plan.validate(&lim(5.0)).is_ok());
        assert_eq!(frf(1.0, 0.5, 7.0, 7.0, 1).frequencies(), vec![7.0]);
    }

    #[test]
    fn frf_beyond_the_daemon_s_limits_is_refused() {
        let msg = frf(2.8, 0.5, 1.0, 300.0, 20)
            .check(&lim(3.0))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("3.300 A") && msg.contains("above 3 A"),
            "{msg}"
        );
        let e = frf(2.0, 0.5, 1.0, 1000.0, 20).check(&lim(5.0)).unwrap_err();
        assert!(e.to_string().contains("Nyquist"), "{e}");
    }

    #[test]
    fn a_plan_with_an_endless_step_is_refused() {
        let mut plan = hyst(&[2.0], 1.0, 1.0).plan();
        plan.steps[1] = Reference::Triangle {
            offset: 1.0,
            amplitude: 1.0,
            frequency: 1.0,
            cycles: None,
        };
        assert!(matches!(
            plan.validate(&lim(5.0)),
            Err(ExcitationError::Endless(_))
        ));
        plan.steps[1] = Reference::Step { value: 4.0 };
        assert!(matches!(
            plan.validate(&lim(3.0)),
            Err(ExcitationError::Refused { .. })
        ));
    }

    #[test]
    fn limits_come_from_status_when_reported() {
        let l = DaemonLimits::from_reported(1000.0, Some(3.0), None).unwrap();
        assert_eq!((l.rate_hz, l.current_max), (1000.0, 3.0));
        assert_eq!(l.max_reference_hz, None);
        let l = DaemonLimits::from_reported(2000.0, None, Some(100.0)).unwrap();
        assert_eq!(l.current_max, CURRENT_LIMIT_A);
        assert!(l.current_max_source.contains("amplifier"));
        // A daemon claiming more than the amplifier takes is not believed.
        let l = DaemonLimits::from_reported(2000.0, Some(9.0), None).unwrap();
        assert_eq!(l.current_max, CURRENT_LIMIT_A);
        let e = DaemonLimits::from_reported(f64::NAN, Some(3.0), None).unwrap_err();
        assert!(e.to_string().contains("loop.rate_hz"), "{e}");
    }
}
