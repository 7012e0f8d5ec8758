//! [`Controller::step`]: one control cycle — filter, error, PI + feedforward by mode,
//! limits — shared by the daemon, the simulator, the replay and the tests.

use super::feedforward::Feedforward;
use super::filter::LowPass;
use super::learn::{
    ActsOn, LeadModel, LearnParams, LearnReason, LearnStatus, Learner, LoopContext,
};
use super::pi::Pi;
use super::reference::{Reference, ReferenceBounds, ReferenceError, ReferenceGenerator, Violation};
use super::trajectory::{PlayTable, TrajectorySlot};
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
    /// The learned correction of this cycle (docs/control.md §8): m added to the
    /// feedforward's target with `learn.acts_on = "target"`, A added to the command
    /// with `"current"`; 0 when learning is off.
    pub u_learn: f64,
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
    /// Highest proportional gain accepted, A/m (`control.kp_max`).
    pub kp_max: f64,
    /// Highest integral gain accepted, A/(m·s) (`control.ki_max`).
    pub ki_max: f64,
    /// Highest ki/kp accepted, 1/s (`control.ki_over_kp_max`).
    pub ki_over_kp_max: f64,
    /// Highest reference frequency accepted, Hz (`control.max_reference_hz`).
    pub max_reference_hz: f64,
}

impl Limits {
    pub fn from_config(cfg: &Config) -> Self {
        Self {
            position_min: cfg.control.position_min,
            position_max: cfg.control.position_max,
            current_max: cfg.control.current_max,
            rate_hz: cfg.loop_.rate_hz,
            kp_max: cfg.control.kp_max,
            ki_max: cfg.control.ki_max,
            ki_over_kp_max: cfg.control.ki_over_kp_max,
            max_reference_hz: cfg.control.max_reference_hz,
        }
    }

    /// What a reference is checked against in `mode`: amperes in `current`, metres in
    /// the position modes; `None` in `off`, which takes no reference.
    pub fn reference_bounds(&self, mode: Mode) -> Option<ReferenceBounds> {
        let (min, max, unit) = match mode {
            Mode::Off => return None,
            Mode::Current => (0.0, self.current_max, "A"),
            Mode::Pi | Mode::Ff | Mode::TwoDof => (self.position_min, self.position_max, "m"),
        };
        Some(ReferenceBounds::new(
            min,
            max,
            unit,
            self.rate_hz,
            self.max_reference_hz,
        ))
    }
}

/// Why a command was refused; maps onto the socket's error codes (docs/protocol.md).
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

impl From<Violation> for CommandError {
    fn from(v: Violation) -> Self {
        match v {
            Violation::ModeOff => CommandError::NotAllowed(v.to_string()),
            v if v.is_invalid() => CommandError::Invalid(v.to_string()),
            v => CommandError::OutOfRange(v.to_string()),
        }
    }
}

/// The one check of a command against the mode it will be applied in and the
/// limits: the socket, `control.reference` at start, the simulator and
/// [`Controller::apply`] on the control thread all run it. What passes is always
/// safe to apply. Never allocates.
pub fn check(cmd: &Command, mode: Mode, limits: &Limits) -> Result<(), Violation> {
    match *cmd {
        Command::Mode(_) | Command::Stop | Command::Learn(_) | Command::Adapt(_) => Ok(()),
        Command::Gains { kp, ki } => {
            for (field, value, unit, bound, key) in [
                ("kp", kp, "A/m", limits.kp_max, "control.kp_max"),
                ("ki", ki, "A/(m·s)", limits.ki_max, "control.ki_max"),
            ] {
                if !value.is_finite() {
                    return Err(Violation::NotFinite { field, value });
                }
                if value < 0.0 {
                    return Err(Violation::Negative { field, value });
                }
                if value > bound {
                    return Err(Violation::AboveBound {
                        field,
                        value,
                        unit,
                        bound,
                        key,
                    });
                }
            }
            if ki > limits.ki_over_kp_max * kp {
                return Err(Violation::IntegralDominates {
                    kp,
                    ki,
                    bound: limits.ki_over_kp_max,
                });
            }
            Ok(())
        }
        Command::Reference(r) => match limits.reference_bounds(mode) {
            None => Err(Violation::ModeOff),
            Some(b) => r.check(&b),
        },
    }
}

/// [`check`] with the refusal as a message (off the control thread).
pub fn validate(cmd: &Command, mode: Mode, limits: &Limits) -> Result<(), CommandError> {
    Ok(check(cmd, mode, limits)?)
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
    /// `control.ff_lead_s` in whole cycles: the feedforward's target is the reference
    /// this many cycles ahead (docs/control.md §3, "The lead").
    ff_lead: u64,
    /// The target the feedforward stepped on last (the lead and a learned correction
    /// included): where a swapped-in model takes over (docs/control.md §3).
    ff_target: f64,
    slew_per_cycle: f64,
    last: Output,
    track_pending: bool,
    /// Entering `ff` without a PI to track: the command blends from the last one.
    blend_pending: bool,
    blend_decay: f64,
    /// The learning feedforward (docs/control.md §8), its rings allocated in `new`.
    learner: Learner,
    /// The loop reported a failed DAQ reading for the coming cycle.
    daq_fault: bool,
    /// κ, m/A (`model.dc_gain`): the PI's output in metres is the learning signal.
    dc_gain: f64,
    /// The trajectory table a `Reference::Trajectory` plays (docs/control.md §7),
    /// swapped in by the loop through its `trajectories` port; boxed so the swap
    /// moves a pointer.
    trajectory: Box<TrajectorySlot>,
    /// The operator's PI gains (config or `gains`); the PI runs them times the
    /// learner's feedback scale (docs/control.md §8.6).
    nominal_gains: (f64, f64),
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
            pi: Pi::new(c.kp, c.ki, ts, c.current_max),
            ff: Feedforward::new(
                KpHysteresis::from_config(&cfg.model),
                c.ff_gain,
                ts,
                cfg.model.dc_gain,
                c.current_max,
            ),
            reference: ReferenceGenerator::new(ts, 0.0),
            ff_lead: cfg.ff_lead_cycles(),
            ff_target: 0.0,
            slew_per_cycle,
            last: Output::default(),
            track_pending: false,
            blend_pending: false,
            blend_decay: (-ts / TRANSFER_TIME_CONSTANT_S).exp(),
            learner: Learner::new(LearnParams::from_config(cfg), LeadModel::from_config(cfg)),
            daq_fault: false,
            dc_gain: cfg.model.dc_gain,
            trajectory: Box::new(None),
            nominal_gains: (c.kp, c.ki),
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

    /// The operator's gains (config or the last `gains` command).
    pub fn gains(&self) -> (f64, f64) {
        self.nominal_gains
    }

    /// The gains the PI runs this cycle: the operator's, scaled down by the learner
    /// once learning has settled (docs/control.md §8.6).
    pub fn gains_in_force(&self) -> (f64, f64) {
        (self.pi.kp, self.pi.ki)
    }

    pub fn feedforward(&self) -> &Feedforward {
        &self.ff
    }

    /// The trajectory table held (docs/control.md §7).
    pub fn trajectory(&self) -> Option<&PlayTable> {
        self.trajectory.as_ref().as_ref()
    }

    /// The slot the loop swaps a new table into ([`crate::rt::handoff`]).
    pub fn trajectory_slot(&mut self) -> &mut Box<TrajectorySlot> {
        &mut self.trajectory
    }

    /// Whether `cmd` would be applied now: [`check`], and a trajectory only with its
    /// table held and of the unit the mode plays.
    pub fn accepts(&self, cmd: &Command) -> bool {
        if check(cmd, self.mode, &self.limits).is_err() {
            return false;
        }
        match *cmd {
            Command::Reference(Reference::Trajectory { table, .. }) => self
                .trajectory()
                .is_some_and(|t| t.id as f64 == table && t.trajectory.unit().fits(self.mode)),
            _ => true,
        }
    }

    /// Swap the feedforward model's weights γ for an adapted set (docs/control.md §9)
    /// between two cycles: the model's memory and the command are kept, the limits stay
    /// in force. Never allocates; refused, changing nothing, if `gamma` does not fit.
    pub fn set_model_weights(
        &mut self,
        gamma: &[f64],
    ) -> Result<(), crate::model::kp::WeightError> {
        self.ff.set_weights(gamma)
    }

    /// [`Self::set_model_weights`] for a set already checked (the weights port's, whose
    /// sender checked it): only its length is checked here.
    pub fn set_checked_model_weights(
        &mut self,
        weights: crate::model::kp::CheckedWeights,
    ) -> Result<(), crate::model::kp::WeightError> {
        self.ff.set_checked_weights(weights)
    }

    /// Swap in the feedforward `ff` (a new hysteresis model and κ, built off the control
    /// thread) at this cycle boundary; `ff` gets the replaced one back. Never allocates or
    /// frees. Bumpless (docs/control.md §3): the new model's memory is brought to where
    /// the old one's input history left it, its integrator starts at the old command and
    /// its target is offset so that it rests there, the offset fading over
    /// [`super::feedforward::MODEL_TRANSFER_TIME_CONSTANT_S`]
    /// ([`Feedforward::take_over`]): the feedforward, and so the command, is continuous;
    /// the PI and the learner go on as they were.
    pub fn swap_feedforward(&mut self, ff: &mut Feedforward) {
        std::mem::swap(&mut self.ff, ff);
        // The target the feedforward had last cycle (the lead and the learned correction
        // included); outside the modes that run it, the reference.
        let target = if self.mode.uses_ff() {
            self.ff_target
        } else {
            self.last.reference
        };
        self.ff.take_over(ff, target);
        self.dc_gain = self.ff.dc_gain();
    }

    /// The learner's status after the last cycle (docs/control.md §8).
    pub fn learning(&self) -> LearnStatus {
        self.learner.status()
    }

    /// The DAQ reading of the coming cycle failed (the loop steps on the last good
    /// one): learning holds for that cycle (docs/control.md §8.4).
    pub fn note_daq_fault(&mut self) {
        self.daq_fault = true;
    }

    /// Apply a command at the cycle boundary. Commands come validated (see
    /// [`validate`]); one that no longer fits the mode (a reference queued before a
    /// fault switched the loop off) is dropped and `false` returned.
    pub fn apply(&mut self, cmd: Command) -> bool {
        if !self.accepts(&cmd) {
            return false;
        }
        match cmd {
            Command::Mode(m) => self.switch_mode(m),
            Command::Stop => self.switch_mode(Mode::Off),
            Command::Reference(r) => {
                self.reference.set(r, self.seq);
                self.restart_learning();
            }
            Command::Gains { kp, ki } => {
                self.nominal_gains = (kp, ki);
                self.pi.set_gains(kp, ki, self.last.error);
                self.restart_learning();
            }
            // The estimator thread's, not the loop's (docs/control.md §9): dropped.
            Command::Adapt(_) => return false,
            Command::Learn(c) => {
                self.learner.command(c);
                self.restart_learning();
            }
        }
        true
    }

    /// The learner starts over on the reference in force, for the loop of the present
    /// mode and gains (docs/control.md §8.4).
    fn restart_learning(&mut self) {
        let ctx = LoopContext {
            uses_pi: self.mode.uses_pi(),
            uses_ff: self.mode.uses_ff(),
            kp: self.nominal_gains.0,
            ki: self.nominal_gains.1,
            adds_error: false,
        };
        let fits = if !self.mode.is_position() {
            Err(LearnReason::NotPositionMode)
        } else if self.learner.acts_on() == ActsOn::Target && !self.mode.uses_ff() {
            Err(LearnReason::NoFeedforward)
        } else {
            Ok(())
        };
        self.learner
            .restart(self.reference.active().period(), ctx, fits);
        self.sync_feedback_gains();
    }

    /// The PI takes the gains the learner asks for (docs/control.md §8.6), bumplessly
    /// (`Pi::set_gains`), from the cycle after the learner's state changed: the full
    /// gains at once whenever learning is reset, off, holding or tripped.
    #[inline]
    fn sync_feedback_gains(&mut self) {
        let scale = self.learner.feedback_scale();
        let (kp, ki) = (self.nominal_gains.0 * scale, self.nominal_gains.1 * scale);
        if kp != self.pi.kp || ki != self.pi.ki {
            self.pi.set_gains(kp, ki, self.last.error);
        }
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
        if to == Mode::Off {
            self.learner.enter_safe_state();
            self.sync_feedback_gains();
            // The full gains, on an integral that stays at rest in the safe state.
            self.pi.reset();
        } else {
            self.restart_learning();
        }
    }

    /// The reference the feedforward aims at this cycle, `r` being this cycle's: the
    /// reference `control.ff_lead_s` ahead, from a copy of the generator (docs/control.md
    /// §3, "The lead"). A reference is a function of time from the cycle it was set, so
    /// its future is known; a new one is seen from the cycle it is set, as without the
    /// lead. O(1), no allocation.
    #[inline]
    fn lead_reference(&self, r: f64) -> f64 {
        if self.ff_lead == 0 {
            return r;
        }
        let mut ahead = self.reference;
        ahead.value_played(self.seq + self.ff_lead, self.trajectory.as_ref().as_ref())
    }

    /// One control cycle on the measured position `x` (m); returns what to command.
    ///
    /// A non-finite `x` is not used: the measurement filter holds its last value and
    /// the PI does not integrate this cycle, so such a reading cannot poison the
    /// controller's state. The command is always finite and inside the limits: the
    /// limits ignore a NaN bound or input.
    #[inline]
    pub fn step(&mut self, x: f64) -> Output {
        let r = self
            .reference
            .value_played(self.seq, self.trajectory.as_ref().as_ref());
        let measured = x.is_finite();
        let xf = if measured {
            self.filter.filter(x)
        } else {
            self.filter.value()
        };
        let rf = self.reference_filter.filter(r);
        let e = if self.filter_reference { rf } else { r } - xf;
        let learning = self.mode.is_position();
        if learning && self.reference.finished(self.seq) {
            self.learner.finish();
        }
        let u_learn = if learning {
            self.learner.correction_on(r)
        } else {
            0.0
        };
        let (target_learn, current_learn) = match self.learner.acts_on() {
            ActsOn::Target => (u_learn, 0.0),
            ActsOn::Current => (0.0, u_learn),
        };
        let previous = self.last.current;
        let (lo, hi, slew) = (0.0, self.limits.current_max, self.slew_per_cycle);
        // `max`/`min` rather than `clamp`: they ignore a NaN operand and never panic.
        let limit = move |u: f64| u.max(lo).min(hi).max(previous - slew).min(previous + slew);
        let (u_ff, u_pi, current, saturated) = match self.mode {
            Mode::Off => (0.0, 0.0, 0.0, false),
            Mode::Current => {
                let c = limit(r);
                (0.0, 0.0, c, c != r)
            }
            Mode::Ff => {
                self.ff_target = self.lead_reference(r) + target_learn;
                let u_ff = self.ff.step(self.ff_target);
                let u = u_ff + current_learn;
                let mut c = limit(u);
                if self.blend_pending {
                    // First-order blend from the previous command; the fading
                    // difference is logged as u_pi.
                    c = limit(self.blend_decay * previous + (1.0 - self.blend_decay) * u);
                    self.blend_pending = (c - u).abs() > 1e-9;
                }
                (u_ff, c - u, c, c != u && !self.blend_pending)
            }
            Mode::Pi | Mode::TwoDof => {
                let u_ff = if self.mode.uses_ff() {
                    self.ff_target = self.lead_reference(r) + target_learn;
                    self.ff.step(self.ff_target)
                } else {
                    0.0
                };
                let bias = u_ff + current_learn;
                if self.track_pending {
                    self.pi.track(previous, bias, e);
                    self.track_pending = false;
                }
                let (u_pi, saturated) = if measured {
                    self.pi.step(e, bias, limit)
                } else {
                    self.pi.step_held(e, bias, limit)
                };
                (u_ff, u_pi, limit(bias + u_pi), saturated)
            }
        };
        if learning {
            let hold = if self.daq_fault || !measured {
                Some(LearnReason::DaqFault)
            } else if saturated {
                Some(LearnReason::Saturated)
            } else {
                None
            };
            // Learn from the tracking error itself, x* − x (docs/control.md §8.1);
            // the monitor watches the filtered error the PI acts on.
            let signal = if self.mode.uses_pi() {
                // With the quiet gains the error the weaker PI leaves is learned too
                // (docs/control.md §8.6).
                if self.learner.signal_adds_error() {
                    self.dc_gain * u_pi + e
                } else {
                    self.dc_gain * u_pi
                }
            } else {
                e
            };
            self.learner.observe(signal, e, hold);
        }
        self.daq_fault = false;
        self.last = Output {
            reference: r,
            position: x,
            position_filtered: xf,
            error: e,
            u_ff,
            u_pi,
            u_learn,
            current,
            saturated,
        };
        if learning {
            self.sync_feedback_gains();
        }
        self.seq += 1;
        self.last
    }
}

#[cfg(test)]
mod tests {
    use super::super::trajectory::{
        Trajectory, TrajectoryBounds, TrajectoryPoints, TrajectoryUnit,
    };
    use super::*;

    fn controller(mode: Mode) -> Controller {
        let mut cfg = Config::default();
        cfg.control.mode = mode;
        Controller::new(&cfg)
    }

    fn table(c: &Controller, id: u64, unit: TrajectoryUnit, pts: &[(f64, f64)]) -> PlayTable {
        let p = TrajectoryPoints {
            unit,
            points: pts.to_vec(),
            lines: (1..=pts.len()).collect(),
        };
        let b = TrajectoryBounds::for_rig(unit, c.limits(), 1000.0, 10.0);
        PlayTable {
            id,
            trajectory: Trajectory::new(&p, &b, true).unwrap(),
        }
    }

    #[test]
    fn a_played_trajectory_repeats_then_holds_its_last_value() {
        let mut c = controller(Mode::Current);
        // 0.10025 s: 200.5 loop periods, so the passes do not start on whole cycles.
        let pts = [(0.0, 1.0), (0.05, 1.5), (0.10025, 1.0)];
        **c.trajectory_slot() = Some(table(&c, 7, TrajectoryUnit::Current, &pts));
        let play = |table: f64, repeat: f64| {
            Command::Reference(Reference::Trajectory {
                table,
                duration: 0.10025,
                repeat,
            })
        };
        assert!(!c.apply(play(8.0, 3.0)), "not the table held");
        assert!(c.apply(play(7.0, 3.0)));
        assert_eq!(c.reference().period(), Some(0.10025));
        let tr = c.trajectory().unwrap().trajectory.clone();
        let refs: Vec<f64> = (0..800).map(|_| c.step(0.0).reference).collect();
        for (k, &r) in refs.iter().enumerate() {
            let t = k as f64 / 2000.0;
            let want = if t >= 3.0 * 0.10025 {
                tr.value_at(0.10025)
            } else {
                tr.value_at(t % 0.10025)
            };
            assert!((r - want).abs() < 1e-12, "cycle {k}: {r} vs {want}");
        }
        // The second pass starts half a period after a whole cycle.
        assert!((refs[201] - tr.value_at(201.0 / 2000.0 - 0.10025)).abs() < 1e-15);
        assert_eq!(refs[799], 1.0, "holds the end value");
        // Once: no period, so nothing to learn.
        assert!(c.apply(play(7.0, 1.0)));
        assert_eq!(c.reference().period(), None);
        // A position table does not play in mode current, nor in off.
        **c.trajectory_slot() = Some(table(
            &c,
            9,
            TrajectoryUnit::Position,
            &[(0.0, 1e-4), (0.1, 1e-4)],
        ));
        assert!(!c.apply(play(9.0, 2.0)));
        c.apply(Command::Stop);
        assert!(!c.apply(play(9.0, 2.0)));
        // A reference with a fractional repeat is refused by the one check.
        assert!(validate(&play(9.0, 1.5), Mode::TwoDof, c.limits()).is_err());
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
        // The default slew limit: 1000 A/s, 0.5 A per cycle at 2 kHz.
        let currents: Vec<f64> = (0..5).map(|_| c.step(0.0).current).collect();
        assert_eq!(currents, [0.5, 1.0, 1.5, 2.0, 2.0]);
        assert!(!c.apply(Command::Reference(Reference::Step { value: 6.0 })));
        assert_eq!(c.step(0.0).current, 2.0);
    }

    #[test]
    fn the_default_slew_takes_ten_cycles_for_the_whole_range() {
        let mut c = controller(Mode::Current);
        assert!(c.apply(Command::Reference(Reference::Step { value: 5.0 })));
        let mut first_at_5 = None;
        for k in 1..=20 {
            let o = c.step(0.0);
            assert!(
                o.current <= 0.5 * k as f64 + 1e-12,
                "cycle {k}: {}",
                o.current
            );
            if o.current == 5.0 && first_at_5.is_none() {
                first_at_5 = Some(k);
            }
        }
        assert_eq!(first_at_5, Some(10));
    }

    #[test]
    fn gains_above_their_bounds_are_refused_on_every_path() {
        let mut c = controller(Mode::TwoDof);
        let limits = *c.limits();
        for (kp, ki, key) in [
            (1e308, 0.0, "control.kp_max"),
            (limits.kp_max * 1.001, 0.0, "control.kp_max"),
            (1.13e4, 1e308, "control.ki_max"),
            (1.13e4, limits.ki_max * 1.001, "control.ki_max"),
        ] {
            let cmd = Command::Gains { kp, ki };
            let v = check(&cmd, Mode::TwoDof, &limits).unwrap_err();
            assert!(
                matches!(v, Violation::AboveBound { key: k, .. } if k == key),
                "{v:?}"
            );
            match validate(&cmd, Mode::TwoDof, &limits) {
                Err(CommandError::OutOfRange(m)) => assert!(m.contains(key), "{m}"),
                other => panic!("{other:?}"),
            }
            assert!(!c.apply(cmd));
            assert_eq!(c.gains(), (1.13e4, 3.06e5));
        }
        // An integral action that dominates: refused, naming the ratio bound.
        let dominating = Command::Gains {
            kp: 1000.0,
            ki: 3e5,
        };
        assert!(matches!(
            check(&dominating, Mode::TwoDof, &limits),
            Err(Violation::IntegralDominates { .. })
        ));
        match validate(&dominating, Mode::TwoDof, &limits) {
            Err(CommandError::OutOfRange(m)) => assert!(m.contains("control.ki_over_kp_max")),
            other => panic!("{other:?}"),
        }
        assert!(!c.apply(dominating));
        assert!(c.apply(Command::Gains { kp: 0.0, ki: 0.0 }));
        let at_bounds = Command::Gains {
            kp: limits.kp_max,
            ki: limits.ki_max,
        };
        assert!(check(&at_bounds, Mode::TwoDof, &limits).is_ok());
        assert!(c.apply(at_bounds));
        assert_eq!(c.gains(), (limits.kp_max, limits.ki_max));
    }

    /// A closed loop on the default mock rig, noise-free.
    fn rig() -> crate::model::MockRig {
        let cfg = Config::default();
        let mock = crate::config::MockConfig {
            noise_m: 0.0,
            ..Default::default()
        };
        crate::model::MockRig::new(&cfg.model, &mock, cfg.loop_.rate_hz)
    }

    #[test]
    fn aggressive_gains_then_nominal_return_to_tracking_with_the_integral_bounded() {
        let mut rig = rig();
        let mut c = controller(Mode::Current);
        c.apply(Command::Reference(Reference::Step { value: 2.0 }));
        let current_max = c.limits().current_max;
        let position_max = c.limits().position_max;
        // Runs `n` cycles; returns the mean |error| of the last quarter.
        let mut run = |c: &mut Controller, n: usize| {
            let mut tail = 0.0;
            for k in 0..n {
                let o = c.step(rig.read().unwrap());
                rig.apply(o.current);
                assert!(c.pi.integral().abs() <= current_max, "{}", c.pi.integral());
                assert!((0.0..=current_max).contains(&o.current));
                if k >= 3 * n / 4 {
                    tail += (2e-4 - o.position).abs();
                }
            }
            tail / (n / 4) as f64
        };
        run(&mut c, 1000);
        assert!(c.apply(Command::Mode(Mode::TwoDof)));
        assert!(c.apply(Command::Reference(Reference::Step { value: 2e-4 })));
        let settled = run(&mut c, 6000);
        assert!(settled < 2e-6, "nominal gains track: {settled}");
        // The unbounded gain is refused; the largest accepted one is applied.
        assert!(!c.apply(Command::Gains { kp: 1e308, ki: 0.0 }));
        let kp_max = c.limits().kp_max;
        assert!(c.apply(Command::Gains {
            kp: kp_max,
            ki: 3.06e5
        }));
        run(&mut c, 4000);
        assert!(c.apply(Command::Gains {
            kp: 1.13e4,
            ki: 3.06e5
        }));
        let back = run(&mut c, 8000);
        assert!(back < 2e-6, "back at nominal gains, tracking again: {back}");
        assert!(c.last().position < position_max);
        assert!(!c.last().saturated);
    }

    #[test]
    fn a_non_finite_position_never_panics_nor_poisons_the_state() {
        for mode in [Mode::Pi, Mode::TwoDof, Mode::Ff, Mode::Current] {
            let mut cfg = Config::default();
            cfg.control.mode = mode;
            let mut c = Controller::new(&cfg);
            let r = if mode == Mode::Current { 2.0 } else { 2e-4 };
            assert!(c.apply(Command::Reference(Reference::Step { value: r })));
            for _ in 0..200 {
                c.step(1.5e-4);
            }
            let before = c.last().position_filtered;
            for x in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, f64::NAN] {
                let integral = c.pi.integral();
                let o = c.step(x);
                assert!(o.current.is_finite() && (0.0..=5.0).contains(&o.current));
                assert!(o.u_ff.is_finite() && o.u_pi.is_finite(), "{mode}: {o:?}");
                assert!(o.error.is_finite(), "{mode}: {o:?}");
                assert_eq!(o.position_filtered, before, "{mode}: the filter holds");
                assert_eq!(c.pi.integral(), integral, "{mode}: no integration");
            }
            // Good readings again: on from where it was.
            for _ in 0..200 {
                let o = c.step(1.5e-4);
                assert!(o.current.is_finite() && o.u_pi.is_finite() && o.error.is_finite());
            }
            assert!((c.last().position_filtered - 1.5e-4).abs() < 1e-6, "{mode}");
        }
    }

    #[test]
    fn references_beyond_the_frequency_and_ramp_bounds_are_refused_on_every_path() {
        let mut c = controller(Mode::Current);
        let limits = *c.limits();
        assert_eq!(limits.max_reference_hz, 100.0);
        let sine = |f: f64| Reference::Sine {
            offset: 2.5,
            amplitude: 2.5,
            frequency: f,
            cycles: None,
        };
        let triangle = |f: f64| Reference::Triangle {
            offset: 2.5,
            amplitude: 2.5,
            frequency: f,
            cycles: Some(3.0),
        };
        let chirp = |f0: f64, f1: f64| Reference::Chirp {
            offset: 2.5,
            amplitude: 1.0,
            f0,
            f1,
            duration: 1.0,
        };
        let ramp = |rate: f64| Reference::Ramp { value: 5.0, rate };
        // π · 5 A · 100 Hz: the steepest full-range sine at the frequency bound.
        let steepest = std::f64::consts::PI * 5.0 * 100.0;
        for (r, needle) in [
            (sine(999.9), "control.max_reference_hz"),
            (sine(100.5), "control.max_reference_hz"),
            (sine(1000.0), "Nyquist"),
            (triangle(150.0), "control.max_reference_hz"),
            (chirp(1.0, 300.0), "f1 = 3e2 Hz"),
            (chirp(101.0, 10.0), "f0 = 1.01e2 Hz"),
            (ramp(1e300), "control.max_reference_hz"),
            (ramp(steepest * 1.01), "steepest slope"),
        ] {
            let cmd = Command::Reference(r);
            match validate(&cmd, Mode::Current, &limits) {
                Err(CommandError::OutOfRange(m)) => assert!(m.contains(needle), "{m}"),
                other => panic!("{r:?}: {other:?}"),
            }
            assert!(!c.apply(cmd), "{r:?} applied on the control thread");
        }
        for r in [
            sine(100.0),
            triangle(0.1),
            chirp(1.0, 100.0),
            ramp(steepest),
        ] {
            assert!(check(&Command::Reference(r), Mode::Current, &limits).is_ok());
            assert!(c.apply(Command::Reference(r)), "{r:?}");
        }
        // Position modes: the same frequency bound, the ramp bound in m/s.
        let pos = Reference::Ramp {
            value: 2e-4,
            rate: 1.0,
        };
        match validate(&Command::Reference(pos), Mode::Pi, &limits) {
            Err(CommandError::OutOfRange(m)) => assert!(m.contains("m/s"), "{m}"),
            other => panic!("{other:?}"),
        }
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
    fn the_lead_aims_the_feedforward_ahead_of_the_reference_in_force() {
        let mut cfg = Config::default();
        cfg.control.mode = Mode::TwoDof;
        cfg.control.ff_lead_s = 0.004;
        assert_eq!(cfg.ff_lead_cycles(), 8);
        let ts = cfg.period_s();
        let mut c = Controller::new(&cfg);
        // Holding: the target is the held reference.
        let held = c.step(0.0).reference;
        assert_eq!(c.ff_target, held);
        let sine = Reference::Sine {
            offset: 2e-4,
            amplitude: 1.5e-4,
            frequency: 1.0,
            cycles: None,
        };
        assert!(c.apply(Command::Reference(sine)));
        for k in 0..3000u64 {
            let o = c.step(1e-4);
            assert_eq!(o.reference, sine.value_at(k as f64 * ts, held));
            let ahead = sine.value_at((k + 8) as f64 * ts, held);
            assert_eq!(c.ff_target, ahead, "cycle {k}");
        }
        // A reference set now is seen from now: a step's target is its value at once.
        assert!(c.apply(Command::Reference(Reference::Step { value: 3e-4 })));
        c.step(1e-4);
        assert_eq!(c.ff_target, 3e-4);
        // Without the lead the target is the reference itself.
        let mut c = controller(Mode::TwoDof);
        assert!(c.apply(Command::Reference(sine)));
        for _ in 0..100 {
            let o = c.step(1e-4);
            assert_eq!(c.ff_target, o.reference);
        }
    }

    #[test]
    fn the_longest_lead_keeps_the_target_inside_the_position_limits() {
        // The lead only moves the feedforward's target along a reference that was checked
        // against the limits over its whole span: at the largest lead, on a sine over the
        // whole position range and then a step, the target stays inside the range and
        // the command inside 0 ..= current_max.
        let mut cfg = Config::default();
        cfg.control.mode = Mode::TwoDof;
        cfg.control.ff_lead_s = crate::config::FF_LEAD_MAX_S;
        let mut c = Controller::new(&cfg);
        let (lo, hi) = (cfg.control.position_min, cfg.control.position_max);
        let sine = Reference::Sine {
            offset: (lo + hi) / 2.0,
            amplitude: (hi - lo) / 2.0,
            frequency: 5.0,
            cycles: Some(3.0),
        };
        assert!(check(&Command::Reference(sine), Mode::TwoDof, c.limits()).is_ok());
        let mut rig = rig();
        assert!(c.apply(Command::Reference(sine)));
        for k in 0..6000 {
            if k == 3000 {
                assert!(c.apply(Command::Reference(Reference::Step { value: hi })));
            }
            let o = c.step(rig.read().unwrap());
            rig.apply(o.current);
            assert!(
                (lo..=hi).contains(&c.ff_target),
                "cycle {k}: {}",
                c.ff_target
            );
            assert!(
                (0.0..=cfg.control.current_max).contains(&o.current),
                "cycle {k}"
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
