//! [`Controller::step`]: one control cycle — filter, error, PI + feedforward by mode,
//! limits — shared by the daemon, the simulator, the replay and the tests.

use super::feedforward::Feedforward;
use super::filter::LowPass;
use super::pi::Pi;
use super::reference::{Reference, ReferenceError, ReferenceGenerator};
use super::{Command, Mode};
use crate::config::Config;
use crate::model::KpHysteresis;

/// What one cycle produced (the controller's part of an MCAP sample).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Output {
    /// x* in m, or the current reference in A in `current` mode.
    pub reference: f64,
    pub position: f64,
    pub position_filtered: f64,
    /// The error the PI acts on, m.
    pub error: f64,
    pub u_ff: f64,
    pub u_pi: f64,
    /// Commanded current after the limits, A.
    pub current: f64,
    pub saturated: bool,
}

/// The bounds every command is checked against (from the config).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub position_min: f64,
    pub position_max: f64,
    pub current_max: f64,
    pub rate_hz: f64,
}

impl Limits {
    pub fn from_config(cfg: &Config) -> Self {
        Self {
            position_min: cfg.control.position_min,
            position_max: cfg.control.position_max,
            current_max: cfg.control.current_max,
            rate_hz: cfg.loop_.rate_hz,
        }
    }
}

/// Why a command was refused; maps onto the socket's error codes (SPEC §3).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandError {
    #[error("{0}")]
    Invalid(String),
    #[error("{0}")]
    OutOfRange(String),
    #[error("{0}")]
    NotAllowed(String),
}

impl From<ReferenceError> for CommandError {
    fn from(e: ReferenceError) -> Self {
        match e {
            ReferenceError::Invalid(m) => CommandError::Invalid(m),
            ReferenceError::OutOfRange(m) => CommandError::OutOfRange(m),
        }
    }
}

/// Check a command against the mode it will be applied in. The only gate between
/// outside input and the loop: what passes here is always safe to apply.
pub fn validate(cmd: &Command, mode: Mode, limits: &Limits) -> Result<(), CommandError> {
    match cmd {
        Command::Mode(_) | Command::Stop => Ok(()),
        Command::Gains { kp, ki } => {
            for (name, v) in [("kp", kp), ("ki", ki)] {
                if !v.is_finite() {
                    return Err(CommandError::Invalid(format!(
                        "{name} must be a finite number, got {v}"
                    )));
                }
                if *v < 0.0 {
                    return Err(CommandError::OutOfRange(format!(
                        "{name} must not be negative, got {v}"
                    )));
                }
            }
            Ok(())
        }
        Command::Reference(r) => match mode {
            Mode::Off => Err(CommandError::NotAllowed(
                "mode is off: choose a mode (current, pi, ff, 2dof) before a reference".into(),
            )),
            Mode::Current => Ok(r.validate(0.0, limits.current_max, "A", limits.rate_hz)?),
            _ => Ok(r.validate(
                limits.position_min,
                limits.position_max,
                "m",
                limits.rate_hz,
            )?),
        },
    }
}

#[derive(Debug, Clone)]
pub struct Controller {
    mode: Mode,
    seq: u64,
    limits: Limits,
    filter: LowPass,
    reference_filter: LowPass,
    filter_reference: bool,
    pi: Pi,
    ff: Feedforward,
    reference: ReferenceGenerator,
    slew_per_cycle: f64,
    last: Output,
    track_pending: bool,
    /// Entering `ff` without a PI to track: the command blends from the last one.
    blend_pending: bool,
    blend_decay: f64,
}

/// Time constant of the command blend when a mode without PI is entered, s.
pub const TRANSFER_TIME_CONSTANT_S: f64 = 0.01;

/// Bound on the feedforward's settling iterations at a mode change.
const FF_SETTLE_STEPS: usize = 50;

impl Controller {
    /// All state is allocated here; [`Self::step`] and [`Self::apply`] never allocate.
    pub fn new(cfg: &Config) -> Self {
        let ts = cfg.period_s();
        let c = &cfg.control;
        let slew_per_cycle = if c.slew_a_per_s > 0.0 {
            c.slew_a_per_s * ts
        } else {
            f64::INFINITY
        };
        let mut ctl = Self {
            mode: Mode::Off,
            seq: 0,
            limits: Limits::from_config(cfg),
            filter: LowPass::new(c.filter_hz, ts),
            reference_filter: LowPass::new(c.filter_hz, ts),
            filter_reference: c.filter_reference,
            pi: Pi::new(c.kp, c.ki, ts),
            ff: Feedforward::new(
                KpHysteresis::from_config(&cfg.model),
                c.ff_gain,
                ts,
                cfg.model.dc_gain,
                c.current_max,
            ),
            reference: ReferenceGenerator::new(ts, 0.0),
            slew_per_cycle,
            last: Output::default(),
            track_pending: false,
            blend_pending: false,
            blend_decay: (-ts / TRANSFER_TIME_CONSTANT_S).exp(),
        };
        ctl.apply(Command::Mode(c.mode));
        if let Ok(Some(r)) = cfg.start_reference() {
            ctl.apply(Command::Reference(r));
        }
        ctl
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Cycles run so far; the next [`Self::step`] is cycle `seq`.
    pub fn seq(&self) -> u64 {
        self.seq
    }

    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// The last cycle's output.
    pub fn last(&self) -> &Output {
        &self.last
    }

    pub fn reference(&self) -> &Reference {
        self.reference.active()
    }

    /// Whether the reference in force has ended (a finite one holds its last value).
    pub fn reference_finished(&self) -> bool {
        self.reference.finished(self.seq)
    }

    pub fn gains(&self) -> (f64, f64) {
        (self.pi.kp, self.pi.ki)
    }

    pub fn feedforward(&self) -> &Feedforward {
        &self.ff
    }

    /// Apply a command at the cycle boundary. Commands come validated (see
    /// [`validate`]); one that no longer fits the mode (a reference queued before a
    /// fault switched the loop off) is dropped and `false` returned.
    pub fn apply(&mut self, cmd: Command) -> bool {
        if validate_quiet(&cmd, self.mode, &self.limits).is_err() {
            return false;
        }
        match cmd {
            Command::Mode(m) => self.switch_mode(m),
            Command::Stop => self.switch_mode(Mode::Off),
            Command::Reference(r) => self.reference.set(r, self.seq),
            Command::Gains { kp, ki } => self.pi.set_gains(kp, ki, self.last.error),
        }
        true
    }

    fn switch_mode(&mut self, to: Mode) {
        let from = self.mode;
        if from == to {
            return;
        }
        let last = self.last;
        match to {
            Mode::Off => {
                self.pi.reset();
                self.ff.reset();
                self.reference.hold_at(0.0, self.seq);
            }
            Mode::Current => self.reference.hold_at(last.current, self.seq),
            _ => {
                if !from.is_position() {
                    // Hold where the actuator is; the reference filter starts settled.
                    self.reference.hold_at(last.position_filtered, self.seq);
                    self.reference_filter.settle_at(last.position_filtered);
                }
                if to.uses_ff() && !from.uses_ff() {
                    // The model's memory starts where the actuator's is, and the
                    // feedforward enters at rest for the reference in force.
                    self.ff.reseed(last.current);
                    self.ff.settle(self.reference.last(), FF_SETTLE_STEPS);
                }
                self.track_pending = to.uses_pi();
                self.blend_pending = !to.uses_pi();
            }
        }
        self.mode = to;
    }

    /// One control cycle on the measured position `x` (m); returns what to command.
    #[inline]
    pub fn step(&mut self, x: f64) -> Output {
        let r = self.reference.value(self.seq);
        let xf = self.filter.filter(x);
        let rf = self.reference_filter.filter(r);
        let e = if self.filter_reference { rf } else { r } - xf;
        let previous = self.last.current;
        let (lo, hi, slew) = (0.0, self.limits.current_max, self.slew_per_cycle);
        let limit = move |u: f64| u.clamp(lo, hi).clamp(previous - slew, previous + slew);
        let (u_ff, u_pi, current, saturated) = match self.mode {
            Mode::Off => (0.0, 0.0, 0.0, false),
            Mode::Current => {
                let c = limit(r);
                (0.0, 0.0, c, c != r)
            }
            Mode::Ff => {
                let u = self.ff.step(r);
                let mut c = limit(u);
                if self.blend_pending {
                    // First-order blend from the previous command; the fading
                    // difference is logged as u_pi.
                    c = limit(self.blend_decay * previous + (1.0 - self.blend_decay) * u);
                    self.blend_pending = (c - u).abs() > 1e-9;
                }
                (u, c - u, c, c != u && !self.blend_pending)
            }
            Mode::Pi | Mode::TwoDof => {
                let u_ff = if self.mode.uses_ff() {
                    self.ff.step(r)
                } else {
                    0.0
                };
                if self.track_pending {
                    self.pi.track(previous, u_ff, e);
                    self.track_pending = false;
                }
                let (u_pi, saturated) = self.pi.step(e, u_ff, limit);
                (u_ff, u_pi, limit(u_ff + u_pi), saturated)
            }
        };
        self.last = Output {
            reference: r,
            position: x,
            position_filtered: xf,
            error: e,
            u_ff,
            u_pi,
            current,
            saturated,
        };
        self.seq += 1;
        self.last
    }
}

/// [`validate`] without building messages (for the control thread).
fn validate_quiet(cmd: &Command, mode: Mode, limits: &Limits) -> Result<(), ()> {
    let finite_span = |r: &Reference, lo: f64, hi: f64| match r.span() {
        Some((a, b)) => a.is_finite() && b.is_finite() && a >= lo - 1e-15 && b <= hi + 1e-15,
        None => true,
    };
    let ok = match cmd {
        Command::Mode(_) | Command::Stop => true,
        Command::Gains { kp, ki } => kp.is_finite() && ki.is_finite() && *kp >= 0.0 && *ki >= 0.0,
        Command::Reference(r) => match mode {
            Mode::Off => false,
            Mode::Current => finite_span(r, 0.0, limits.current_max),
            _ => finite_span(r, limits.position_min, limits.position_max),
        },
    };
    if ok {
        Ok(())
    } else {
        Err(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn controller(mode: Mode) -> Controller {
        let mut cfg = Config::default();
        cfg.control.mode = mode;
        Controller::new(&cfg)
    }

    #[test]
    fn off_commands_zero_and_refuses_references() {
        let mut c = controller(Mode::Off);
        assert!(!c.apply(Command::Reference(Reference::Step { value: 1e-4 })));
        assert_eq!(c.step(1e-4).current, 0.0);
        let e = validate(
            &Command::Reference(Reference::Step { value: 1e-4 }),
            Mode::Off,
            c.limits(),
        );
        assert!(matches!(e, Err(CommandError::NotAllowed(_))));
    }

    #[test]
    fn current_mode_follows_and_clamps() {
        let mut c = controller(Mode::Current);
        assert!(c.apply(Command::Reference(Reference::Step { value: 2.0 })));
        assert_eq!(c.step(0.0).current, 2.0);
        assert!(!c.apply(Command::Reference(Reference::Step { value: 6.0 })));
        assert_eq!(c.step(0.0).current, 2.0);
    }

    #[test]
    fn mode_changes_are_bumpless() {
        // Closed loop on a noise-free mock rig: every switch keeps the command
        // continuous (a jump would be of the order of the whole feedback action).
        use crate::config::MockConfig;
        use crate::model::MockRig;
        let cfg = Config::default();
        let mock = MockConfig {
            noise_m: 0.0,
            ..Default::default()
        };
        let mut rig = MockRig::new(&cfg.model, &mock, cfg.loop_.rate_hz);
        let mut c = controller(Mode::Current);
        c.apply(Command::Reference(Reference::Step { value: 3.0 }));
        let mut run = |c: &mut Controller, n: usize| {
            let mut worst: f64 = 0.0;
            let mut before = c.last().current;
            for _ in 0..n {
                let o = c.step(rig.read().unwrap());
                rig.apply(o.current);
                worst = worst.max((o.current - before).abs());
                before = o.current;
            }
            worst
        };
        run(&mut c, 2000);
        for to in [
            Mode::TwoDof,
            Mode::Pi,
            Mode::Ff,
            Mode::TwoDof,
            Mode::Ff,
            Mode::Pi,
            Mode::Current,
        ] {
            c.apply(Command::Mode(to));
            let worst = run(&mut c, 1000);
            assert!(
                worst < 0.03,
                "{to}: the command moved {worst} A in one cycle"
            );
        }
    }

    #[test]
    fn the_seed_structure_and_the_filtered_reference_differ() {
        for filter_reference in [false, true] {
            let mut cfg = Config::default();
            cfg.control.mode = Mode::Pi;
            cfg.control.filter_reference = filter_reference;
            let mut c = Controller::new(&cfg);
            c.apply(Command::Reference(Reference::Step { value: 1e-4 }));
            let e = c.step(0.0).error;
            if filter_reference {
                assert!(e.abs() < 1e-6, "the filtered reference starts slowly: {e}");
            } else {
                assert_eq!(e, 1e-4);
            }
        }
    }

    #[test]
    fn slew_limit_bounds_the_rate_of_change() {
        let mut cfg = Config::default();
        cfg.control.mode = Mode::Current;
        cfg.control.slew_a_per_s = 100.0;
        let mut c = Controller::new(&cfg);
        c.apply(Command::Reference(Reference::Step { value: 5.0 }));
        let o = c.step(0.0);
        assert!((o.current - 0.05).abs() < 1e-12 && o.saturated);
    }
}
