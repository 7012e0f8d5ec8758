//! Learning feedforward for periodic references (docs/control.md §8): a repetitive
//! controller that adds to each period what the last period's error says was missing.
//!
//! The law (docs/control.md §8.1), with T the reference's period, L the phase lead, Q a
//! zero-phase centred moving average and ψ the learning signal (the PI's output in
//! metres, or the filtered error where there is no PI):
//!
//! ```text
//! c(t) = Q[ c(· − T) + γ·ψ(· − T + L) ](t)
//! ```
//!
//! It runs in time, not in whole samples: c(t − T) and the window sums are read at the
//! fractional index k − T/Ts by linear interpolation, so a period that is not a whole
//! number of samples stays in phase (docs/control.md §8.2). All storage is allocated in
//! [`Learner::new`] for `learn.max_period_s`; nothing per cycle allocates.

use crate::config::{Config, LearnConfig};
use crate::model::lti::SecondOrder;
use crate::model::PlantModel;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Time constant with which a correction that is switched off, reset or replaced fades
/// out, s (docs/control.md §8.4): fast against any period learning accepts, slow enough
/// that the command does not jump.
pub const FADE_TIME_CONSTANT_S: f64 = 0.02;

/// Most consecutive periods the divergence monitor may be asked to watch.
pub const MONITOR_PERIODS_MAX: u32 = 16;

/// Most periods `learn.quiet_after_periods` may ask for.
pub const QUIET_AFTER_PERIODS_MAX: u32 = 1000;

/// Period RMS values the monitor keeps: the growth and the baseline before it.
const HISTORY: usize = 2 * MONITOR_PERIODS_MAX as usize;

/// Where the learned correction acts (docs/control.md §8.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActsOn {
    /// On the feedforward's position target, m: the inversion-free feedforward then
    /// handles the hysteresis. Needs a mode with feedforward (ff, 2dof).
    #[default]
    Target,
    /// A current added after the feedforward and the PI, A.
    Current,
}

impl ActsOn {
    pub fn as_str(self) -> &'static str {
        match self {
            ActsOn::Target => "target",
            ActsOn::Current => "current",
        }
    }
}

/// The operator's learning commands (`{"cmd":"learn","action":"on"}`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LearnCommand {
    /// Learn whenever the reference is periodic (also after the monitor switched it off).
    On,
    /// Stop learning; the correction fades out and the table is cleared.
    Off,
    /// Clear the table and start learning again from the next cycle (when on; a
    /// reset does not switch learning on).
    Reset,
}

impl LearnCommand {
    pub fn as_str(self) -> &'static str {
        match self {
            LearnCommand::On => "on",
            LearnCommand::Off => "off",
            LearnCommand::Reset => "reset",
        }
    }
}

impl std::str::FromStr for LearnCommand {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "on" => Ok(LearnCommand::On),
            "off" => Ok(LearnCommand::Off),
            "reset" => Ok(LearnCommand::Reset),
            _ => Err(format!("unknown learn action `{s}` (on, off, reset)")),
        }
    }
}

/// What the learner does this cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LearnState {
    /// Switched off (config, command or the divergence monitor): no correction.
    #[default]
    Off,
    /// On, but nothing to learn (see the status's reason): no correction.
    Waiting,
    /// Learning from the error of the previous period.
    Learning,
    /// Keeping the table and applying it, not learning (saturation, a DAQ fault, the
    /// safe state).
    Holding,
}

impl LearnState {
    pub fn as_str(self) -> &'static str {
        match self {
            LearnState::Off => "off",
            LearnState::Waiting => "waiting",
            LearnState::Learning => "learning",
            LearnState::Holding => "holding",
        }
    }
}

/// Why learning is off, waiting or holding; `Display` gives the event/status text.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LearnReason {
    /// `learn.enabled = false` and no `learn on` since.
    Disabled,
    /// `learn off`.
    Command,
    /// The divergence monitor: the period RMS of the error grew from `from` to `to`, m,
    /// over `periods` consecutive periods (docs/control.md §8.4).
    Diverged { from: f64, to: f64, periods: u32 },
    /// The reference is not periodic.
    NotPeriodic,
    /// The reference's period is above `learn.max_period_s`, s.
    PeriodTooLong { period: f64, max: f64 },
    /// The period is too short for the lead and the Q window, s.
    PeriodTooShort { period: f64 },
    /// `acts_on = "target"` in a mode without feedforward (pi).
    NoFeedforward,
    /// Not a position mode.
    NotPositionMode,
    /// The reference has ended (`cycles`).
    Finished,
    /// Held: the command was saturated.
    Saturated,
    /// Held: the DAQ reading failed.
    DaqFault,
    /// Held: the safe state (mode off).
    SafeState,
}

impl std::fmt::Display for LearnReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            LearnReason::Disabled => f.write_str("learning off: learn.enabled is false"),
            LearnReason::Command => f.write_str("learning off: switched off by command"),
            LearnReason::Diverged { from, to, periods } => write!(
                f,
                "learning off: error grew from {:.1} to {:.1} µm over {periods} periods",
                from * 1e6,
                to * 1e6
            ),
            LearnReason::NotPeriodic => f.write_str("waiting: the reference is not periodic"),
            LearnReason::PeriodTooLong { period, max } => write!(
                f,
                "waiting: the reference's period {period} s is above learn.max_period_s = {max} s"
            ),
            LearnReason::PeriodTooShort { period } => write!(
                f,
                "waiting: the reference's period {period} s is too short for the lead and the Q window"
            ),
            LearnReason::NoFeedforward => f.write_str(
                "waiting: learn.acts_on = \"target\" needs a mode with feedforward (ff, 2dof)",
            ),
            LearnReason::NotPositionMode => f.write_str("waiting: not a position mode"),
            LearnReason::Finished => f.write_str("waiting: the reference has ended"),
            LearnReason::Saturated => f.write_str("holding: the command is saturated"),
            LearnReason::DaqFault => f.write_str("holding: DAQ fault"),
            LearnReason::SafeState => f.write_str("holding: safe state"),
        }
    }
}

/// The learner's status, for the status reply and events (plain data, `Copy`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LearnStatus {
    pub state: LearnState,
    /// Whole periods completed since the table was last cleared.
    pub periods: u32,
    /// RMS of the error over the last completed period, m (`None` before the first).
    pub last_rms: Option<f64>,
    /// The lead in use, s (derived from the model unless `learn.lead_s`).
    pub lead_s: f64,
    /// The worst phase the derived lead leaves over the Q band, degrees (below 90°
    /// every harmonic there converges; docs/control.md §8.3).
    pub worst_phase_deg: f64,
    /// Why the state is not `Learning`; for `Off` after divergence, the monitor's finding.
    pub reason: Option<LearnReason>,
    /// The scale on the PI gains in force: `learn.quiet_gain` once learning has settled
    /// (docs/control.md §8.6), else 1.
    pub feedback_scale: f64,
}

/// The loop the correction enters, for the lead (docs/control.md §8.3): which parts
/// run in the mode and the PI's present gains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopContext {
    pub uses_pi: bool,
    pub uses_ff: bool,
    pub kp: f64,
    pub ki: f64,
    /// The learning signal is κ·u_pi + e (the quiet gains, docs/control.md §8.6), not
    /// κ·u_pi alone.
    pub adds_error: bool,
}

/// The model the lead is derived from: plant, measurement filter, feedforward gain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LeadModel {
    pub plant: PlantModel,
    pub filter: SecondOrder,
    /// Integrator gain K of the feedforward, 1/s.
    pub ff_gain: f64,
    /// Control period, s.
    pub ts: f64,
}

impl LeadModel {
    pub fn from_config(cfg: &Config) -> Self {
        Self {
            plant: PlantModel::from_config(&cfg.model),
            filter: SecondOrder::low_pass(cfg.control.filter_hz),
            ff_gain: cfg.control.ff_gain,
            ts: cfg.period_s(),
        }
    }

    /// P(jω): from the correction to the learning signal it changes (sign reversed),
    /// at a unit hysteresis slope, normalised to unit gain at DC — docs/control.md
    /// §8.3. With a PI the signal is the PI's output in metres, κ·u_pi, and
    /// P = C·G·F / (1 + C·G·F): the loop's complementary sensitivity, with the plant's
    /// delay, the filter's lag and the PI's phase in it. Without a PI it is the
    /// filtered error: P = G·e^(−jωT)/κ · F. With `acts_on = "target"` the
    /// feedforward's lag 1/(1 + jω/K) comes first; the sampling adds one period (two
    /// zero-order holds of half a period).
    pub fn response(&self, omega: f64, ctx: LoopContext, acts_on: ActsOn) -> (f64, f64) {
        let g = self.plant.frequency_response(omega);
        let f = self.filter.frequency_response(omega);
        let dc = self.plant.g.dc_gain();
        let mut p = cmul((g.0 / dc, g.1 / dc), f);
        if ctx.uses_pi {
            // C(jω)·κ = (kp + ki/(jω))·κ; T = C·G·F / (1 + C·G·F).
            let c = (ctx.kp * dc, -ctx.ki * dc / omega);
            let l = cmul(c, p);
            p = if ctx.adds_error {
                // ψ = κ·u_pi + e: (1 + κ·C)·(G/κ)·F / (1 + C·G·F).
                cdiv(cmul((1.0 + c.0, c.1), p), (1.0 + l.0, l.1))
            } else {
                cdiv(l, (1.0 + l.0, l.1))
            };
        }
        if acts_on == ActsOn::Target && ctx.uses_ff {
            // The feedforward's integrator on a unit-slope flank: 1 / (1 + jω/K).
            p = cdiv(p, (1.0, omega / self.ff_gain));
        }
        let (s, c) = (-omega * self.ts).sin_cos();
        cmul(p, (c, s))
    }

    /// The lead for a reference of period `period` learned through a Q filter that
    /// passes up to `band_hz` (docs/control.md §8.3): the time shift L that keeps
    /// arg P(jω) + ω·L closest to 0 over the whole band the learner acts in, from the
    /// fundamental 1/T to `band_hz` — the minimax of |arg P + ωL| over
    /// [`LEAD_FREQUENCIES`] log-spaced frequencies, with the phase unwrapped along the
    /// band. Returns the lead, s, and the worst phase left, rad: below π/2 every
    /// harmonic in the band converges for a small enough gain. Allocation-free.
    pub fn lead_s(
        &self,
        period: f64,
        band_hz: f64,
        ctx: LoopContext,
        acts_on: ActsOn,
    ) -> (f64, f64) {
        let f0 = 1.0 / period;
        let f1 = band_hz.max(f0);
        let mut omega = [0.0; LEAD_FREQUENCIES];
        let mut phase = [0.0; LEAD_FREQUENCIES];
        let mut previous = 0.0;
        for i in 0..LEAD_FREQUENCIES {
            let f = f0 * (f1 / f0).powf(i as f64 / (LEAD_FREQUENCIES - 1) as f64);
            omega[i] = 2.0 * PI * f;
            let (re, im) = self.response(omega[i], ctx, acts_on);
            let mut p = im.atan2(re);
            if i > 0 {
                p -= 2.0 * PI * ((p - previous) / (2.0 * PI)).round();
            }
            phase[i] = p;
            previous = p;
        }
        let worst = |lead: f64| {
            (0..LEAD_FREQUENCIES)
                .map(|i| (phase[i] + omega[i] * lead).abs())
                .fold(0.0, f64::max)
        };
        // A maximum of |affine| functions of L is convex: a ternary search finds it.
        let (mut lo, mut hi) = (-period / 2.0, period / 2.0);
        for _ in 0..100 {
            let a = lo + (hi - lo) / 3.0;
            let b = hi - (hi - lo) / 3.0;
            if worst(a) <= worst(b) {
                hi = b;
            } else {
                lo = a;
            }
        }
        let lead = (lo + hi) / 2.0;
        (lead, worst(lead))
    }
}

/// Frequencies the lead is fitted on (docs/control.md §8.3).
pub const LEAD_FREQUENCIES: usize = 32;

/// The band a centred moving average of `width_s` passes, Hz: its half-power
/// frequency, 0.443/width; without Q (width 0), a quarter of the loop rate.
pub fn q_band_hz(width_s: f64, ts: f64) -> f64 {
    if width_s > 0.0 {
        (0.443 / width_s).min(0.25 / ts)
    } else {
        0.25 / ts
    }
}

fn cmul(a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    (a.0 * b.0 - a.1 * b.1, a.0 * b.1 + a.1 * b.0)
}

fn cdiv(a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    let d = b.0 * b.0 + b.1 * b.1;
    ((a.0 * b.0 + a.1 * b.1) / d, (a.1 * b.0 - a.0 * b.1) / d)
}

/// What the learner needs from the config, fixed at start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearnParams {
    pub enabled: bool,
    pub acts_on: ActsOn,
    pub max_period_s: f64,
    /// γ, per period.
    pub gain: f64,
    pub lead_s: Option<f64>,
    pub q_window_s: f64,
    pub monitor_periods: u32,
    pub monitor_margin: f64,
    /// α: the PI gains are scaled by it once learning has settled (docs/control.md §8.6).
    pub quiet_gain: f64,
    /// Consecutive periods learned without a hold before they are.
    pub quiet_after_periods: u32,
    /// Equivalent noise bandwidth of the measurement filter, Hz (the monitor's noise
    /// allowance, docs/control.md §8.4).
    pub noise_bandwidth_hz: f64,
    /// m of position per A of current (the model's κ), to scale γ for `acts_on = current`.
    pub dc_gain: f64,
    /// The correction never exceeds this in magnitude (m or A).
    pub bound: f64,
}

impl LearnParams {
    pub fn from_config(cfg: &Config) -> Self {
        let l: &LearnConfig = &cfg.learn;
        let bound = match l.acts_on {
            ActsOn::Target => cfg.control.position_max - cfg.control.position_min,
            ActsOn::Current => cfg.control.current_max,
        };
        // ∫|F(j2πf)|² df for F = (μs + 1)^-2: 1/(8μ) = π·f_c/4.
        let noise_bandwidth_hz = PI * cfg.control.filter_hz / 4.0;
        Self {
            enabled: l.enabled,
            acts_on: l.acts_on,
            max_period_s: l.max_period_s,
            gain: l.gain,
            lead_s: l.lead_s,
            q_window_s: l.q_window_s,
            monitor_periods: l.monitor_periods,
            monitor_margin: l.monitor_margin,
            quiet_gain: l.quiet_gain,
            quiet_after_periods: l.quiet_after_periods,
            noise_bandwidth_hz,
            dc_gain: cfg.model.dc_gain,
            bound,
        }
    }
}

/// The repetitive learner of docs/control.md §8. Three rings in sample time: the
/// correction applied (`c`), the scaled learning signal γ·ψ (`e`, 0 where held) and the
/// window sums of z_j = c_j + e_(j+L) (`r`). Everything is sized in [`Self::new`].
#[derive(Debug, Clone)]
pub struct Learner {
    p: LearnParams,
    model: LeadModel,
    ts: f64,
    cap: usize,
    c: Vec<f64>,
    e: Vec<f64>,
    r: Vec<f64>,
    /// Switched on (config or command) and not tripped.
    on: bool,
    /// A periodic reference in a fitting mode: the table is in use.
    active: bool,
    /// Safe state: the table is kept but not applied.
    safe: bool,
    /// Samples since the table was cleared; the present sample.
    k: i64,
    /// Period in samples (fractional).
    m: f64,
    /// Lead in whole samples.
    lead: i64,
    lead_s: f64,
    /// The worst phase the derived lead leaves in the Q band, rad.
    worst_phase: f64,
    /// The lead (whole samples and s) and its worst phase for the loop with the nominal
    /// gains and with the quiet ones (docs/control.md §8.6); `lead` is one of them.
    leads: [(i64, f64, f64); 2],
    /// The mode runs a PI, whose gains the quiet state lowers.
    feedback: bool,
    /// The quiet gains are in force.
    quiet: bool,
    /// The period before they are: the table also takes over the share of the PI's
    /// work that the quiet gains give up (docs/control.md §8.6).
    handover: bool,
    /// The monitor's last period belongs to another loop: no growth is counted from it.
    fresh_baseline: bool,
    /// Periods completed in a row, since the reset, without a held cycle.
    clean_periods: u32,
    /// A cycle of the present period was held.
    held_in_period: bool,
    /// Half the Q window, samples.
    half: i64,
    /// The first sample that teaches: the first period after a restart does not
    /// (docs/control.md §8.4).
    teach_from: i64,
    /// Scaled gain: γ (target) or γ/κ (current).
    gain: f64,
    /// The next window centre j whose sum R_j is to be formed.
    next_center: i64,
    /// R_(next_center − 1), the running window sum.
    sum: f64,
    /// The learned correction of this cycle (without the fade).
    learned: f64,
    /// What is left of replaced corrections, fading out.
    fade: f64,
    fade_decay: f64,
    /// Why the last cycle did not teach.
    held: Option<LearnReason>,
    /// The feedforward's target of the last cycle (reference plus correction), the
    /// reference of the last cycle and the direction it last moved in (−1, 0, +1):
    /// a correction on the target keeps it moving the reference's way (docs/control.md §8.7).
    last_target: f64,
    last_reference: f64,
    direction: f64,
    // Per-period monitor.
    next_boundary: f64,
    period_sq: f64,
    period_n: u32,
    periods: u32,
    last_rms: Option<f64>,
    rising: u32,
    /// The period RMS values since the reset, newest at `history_n − 1` (a ring).
    history: [f64; HISTORY],
    history_n: usize,
    reason: Option<LearnReason>,
}

impl Learner {
    /// Allocates the rings for the longest period, `learn.max_period_s`.
    pub fn new(p: LearnParams, model: LeadModel) -> Self {
        let ts = model.ts;
        let max_m = (p.max_period_s / ts).ceil() as usize;
        // The window sums reach one period back, the lead at most half a period, the
        // Q window at most a quarter period each side: two periods cover them all.
        let cap = 2 * max_m + 8;
        Self {
            p,
            model,
            ts,
            cap,
            c: vec![0.0; cap],
            e: vec![0.0; cap],
            r: vec![0.0; cap],
            on: p.enabled,
            active: false,
            safe: false,
            k: 0,
            m: 0.0,
            lead: 0,
            lead_s: 0.0,
            worst_phase: 0.0,
            leads: [(0, 0.0, 0.0); 2],
            feedback: false,
            quiet: false,
            handover: false,
            fresh_baseline: false,
            clean_periods: 0,
            held_in_period: false,
            half: 0,
            teach_from: 0,
            gain: 0.0,
            next_center: 0,
            sum: 0.0,
            learned: 0.0,
            fade: 0.0,
            fade_decay: (-ts / FADE_TIME_CONSTANT_S).exp(),
            held: None,
            last_target: f64::NAN,
            last_reference: f64::NAN,
            direction: 0.0,
            next_boundary: f64::INFINITY,
            period_sq: 0.0,
            period_n: 0,
            periods: 0,
            last_rms: None,
            rising: 0,
            history: [0.0; HISTORY],
            history_n: 0,
            reason: Some(if p.enabled {
                LearnReason::NotPositionMode
            } else {
                LearnReason::Disabled
            }),
        }
    }

    pub fn acts_on(&self) -> ActsOn {
        self.p.acts_on
    }

    pub fn params(&self) -> &LearnParams {
        &self.p
    }

    /// The status after the last cycle.
    pub fn status(&self) -> LearnStatus {
        let state = if !self.on {
            LearnState::Off
        } else if self.safe || (self.active && self.held.is_some()) {
            LearnState::Holding
        } else if self.active {
            LearnState::Learning
        } else {
            LearnState::Waiting
        };
        let reason = match state {
            LearnState::Holding if self.safe => Some(LearnReason::SafeState),
            LearnState::Holding => self.held,
            LearnState::Learning => None,
            _ => self.reason,
        };
        LearnStatus {
            state,
            periods: self.periods,
            last_rms: self.last_rms,
            lead_s: self.lead_s,
            worst_phase_deg: self.worst_phase.to_degrees(),
            reason,
            feedback_scale: self.feedback_scale(),
        }
    }

    /// The factor on the PI's gains this cycle (docs/control.md §8.6): `quiet_gain`
    /// while the table is learned and applied and has settled, 1 otherwise — the
    /// moment learning stops, is reset, holds or trips, the full gains are back.
    #[inline]
    pub fn feedback_scale(&self) -> f64 {
        if self.quiet && self.active && !self.safe {
            self.p.quiet_gain
        } else {
            1.0
        }
    }

    /// With the quiet gains the learning signal is κ·u_pi + e (docs/control.md §8.6):
    /// the PI's output alone no longer says all the feedforward lacked.
    #[inline]
    pub fn signal_adds_error(&self) -> bool {
        self.feedback_scale() < 1.0
    }

    /// The loop the lead is derived for when the quiet gains are in force.
    fn quiet_context(&self, ctx: LoopContext) -> LoopContext {
        LoopContext {
            kp: ctx.kp * self.p.quiet_gain,
            ki: ctx.ki * self.p.quiet_gain,
            adds_error: ctx.uses_pi,
            ..ctx
        }
    }

    /// An operator's command; `restart` follows with the present reference.
    pub fn command(&mut self, cmd: LearnCommand) {
        match cmd {
            LearnCommand::On => {
                self.on = true;
                self.reason = None;
            }
            LearnCommand::Reset => {}
            LearnCommand::Off => {
                self.on = false;
                self.reason = Some(LearnReason::Command);
            }
        }
    }

    /// The table is kept but not applied: the safe state (docs/control.md §8.4).
    pub fn enter_safe_state(&mut self) {
        self.safe = self.active;
        if !self.active && self.on {
            self.reason = Some(LearnReason::NotPositionMode);
        }
        self.fade = 0.0;
        self.learned = 0.0;
        self.leave_quiet();
    }

    /// Clear the table (the old correction fades out) and, when on and the reference
    /// is periodic, start learning it: a new reference, a mode change, new gains, or a
    /// command (docs/control.md §8.4). `period` is the reference's, s; `mode_fits`
    /// says why the mode cannot take a correction. Allocation-free.
    pub fn restart(
        &mut self,
        period: Option<f64>,
        ctx: LoopContext,
        mode_fits: Result<(), LearnReason>,
    ) {
        self.fade = match mode_fits {
            // Modes without a position loop never apply a correction.
            Err(LearnReason::NotPositionMode) => 0.0,
            _ => self.fade + self.learned,
        };
        self.learned = 0.0;
        self.safe = false;
        self.active = false;
        self.k = 0;
        self.sum = 0.0;
        self.periods = 0;
        self.last_rms = None;
        self.rising = 0;
        self.history_n = 0;
        self.period_sq = 0.0;
        self.period_n = 0;
        self.next_boundary = f64::INFINITY;
        self.held = None;
        self.quiet = false;
        self.handover = false;
        self.fresh_baseline = false;
        self.clean_periods = 0;
        self.held_in_period = false;
        if !self.on {
            return;
        }
        let why = match (mode_fits, period) {
            (Err(r), _) => Err(r),
            (Ok(()), None) => Err(LearnReason::NotPeriodic),
            (Ok(()), Some(t)) if t > self.p.max_period_s => Err(LearnReason::PeriodTooLong {
                period: t,
                max: self.p.max_period_s,
            }),
            (Ok(()), Some(t)) => self.configure(t, ctx),
        };
        match why {
            Err(r) => self.reason = Some(r),
            Ok(()) => {
                self.reason = None;
                self.active = true;
                self.next_boundary = self.m;
                self.next_center = -self.half;
            }
        }
    }

    fn configure(&mut self, period: f64, ctx: LoopContext) -> Result<(), LearnReason> {
        let m = period / self.ts;
        let half = ((self.p.q_window_s / self.ts / 2.0).round() as i64).min((m / 4.0) as i64);
        let band = q_band_hz((2 * half + 1) as f64 * self.ts, self.ts);
        let quiet = self.quiet_context(ctx);
        for (i, ctx) in [ctx, quiet].into_iter().enumerate() {
            let (derived, worst) = self.model.lead_s(period, band, ctx, self.p.acts_on);
            let lead_s = self.p.lead_s.unwrap_or(derived);
            // A lead is only defined modulo the period: take it in (−T/2, T/2].
            let lead_s = lead_s - period * (lead_s / period).round();
            let lead = (lead_s / self.ts).round() as i64;
            if (half + lead.max(0) + 2) as f64 >= m {
                return Err(LearnReason::PeriodTooShort { period });
            }
            self.leads[i] = (lead, lead_s, worst);
        }
        (self.lead, self.lead_s, self.worst_phase) = self.leads[0];
        self.feedback = ctx.uses_pi;
        self.m = m;
        self.half = half;
        // The first period after a restart carries the transient of the change (the
        // reference's start, the rig's history): it does not repeat, so it does not
        // teach (docs/control.md §8.4).
        self.teach_from = m.ceil() as i64;
        self.gain = match self.p.acts_on {
            ActsOn::Target => self.p.gain,
            ActsOn::Current => self.p.gain / self.p.dc_gain,
        };
        Ok(())
    }

    #[inline]
    fn slot(&self, j: i64) -> usize {
        (j as u64 % self.cap as u64) as usize
    }

    #[inline]
    fn z(&self, j: i64) -> f64 {
        if j < 0 {
            return 0.0;
        }
        let e = if j + self.lead < 0 {
            0.0
        } else {
            self.e[self.slot(j + self.lead)]
        };
        self.c[self.slot(j)] + e
    }

    #[inline]
    fn window(&self, j: i64) -> f64 {
        if j < 0 {
            0.0
        } else {
            self.r[self.slot(j)]
        }
    }

    /// The correction for this cycle (m on the target, A on the current): the learned
    /// value, plus what fades of a correction that was replaced. `hold` is known
    /// before the cycle only for the safe state; the others are passed to
    /// [`Self::observe`].
    #[inline]
    pub fn correction(&mut self) -> f64 {
        self.fade *= self.fade_decay;
        if self.fade.abs() < 1e-15 {
            self.fade = 0.0;
        }
        self.learned = 0.0;
        if self.active && !self.safe {
            let x = self.k as f64 - self.m;
            if x >= 0.0 {
                let i = x.floor();
                let f = x - i;
                let i = i as i64;
                let v = if self.held.is_some() {
                    // Holding: repeat the table as it is, without Q.
                    (1.0 - f) * self.z(i) + f * self.z(i + 1)
                } else {
                    let w = (2 * self.half + 1) as f64;
                    ((1.0 - f) * self.window(i) + f * self.window(i + 1)) / w
                };
                self.learned = if v.is_finite() {
                    v.max(-self.p.bound).min(self.p.bound)
                } else {
                    0.0
                };
            }
        }
        self.learned + self.fade
    }

    /// The correction for this cycle on the reference `r` (docs/control.md §8.7): as
    /// [`Self::correction`], and with `acts_on = "target"` the feedforward's target
    /// r + c never moves against the direction the reference last moved in — where it
    /// would, it stays where it was. The applied (and so stored) correction is the one
    /// after this limit.
    #[inline]
    pub fn correction_on(&mut self, r: f64) -> f64 {
        let mut total = self.correction();
        let dr = r - self.last_reference;
        if dr > 0.0 {
            self.direction = 1.0;
        } else if dr < 0.0 {
            self.direction = -1.0;
        }
        if self.p.acts_on == ActsOn::Target
            && self.active
            && !self.safe
            && self.last_target.is_finite()
        {
            let target = r + total;
            let back = (target - self.last_target) * self.direction;
            if back < 0.0 {
                let learned = (self.last_target - r - self.fade)
                    .max(-self.p.bound)
                    .min(self.p.bound);
                self.learned = learned;
                total = learned + self.fade;
            }
        }
        self.last_reference = r;
        self.last_target = r + total;
        total
    }

    /// The reference has ended (`cycles`): stop learning, the correction fades out.
    pub fn finish(&mut self) {
        if self.active {
            self.active = false;
            self.reason = Some(LearnReason::Finished);
            self.fade += self.learned;
            self.learned = 0.0;
        }
    }

    /// After the cycle: record the correction applied and the tracking error `e` =
    /// x* − x (m, unfiltered: docs/control.md §8.1) it left; `monitored` is the PI's
    /// filtered error, whose period RMS the divergence monitor watches (§8.4). `hold`
    /// says why this cycle must not teach (saturation, a DAQ fault); the table is kept
    /// and applied.
    #[inline]
    pub fn observe(&mut self, e: f64, monitored: f64, hold: Option<LearnReason>) {
        self.held = hold;
        if !self.active || self.safe {
            return;
        }
        if hold.is_some() {
            self.held_in_period = true;
            self.leave_quiet();
        }
        let k = self.k;
        let s = self.slot(k);
        self.c[s] = self.learned;
        let teach = hold.is_none() && e.is_finite() && k >= self.teach_from;
        // Bounded like the correction, so the window sums stay finite whatever comes.
        let bound = self.p.bound;
        self.e[s] = if teach {
            let gain = if self.handover {
                // γ plus the (1 − α) of the PI's work the quiet gains will not do.
                self.gain * (1.0 + (1.0 - self.p.quiet_gain) / self.p.gain)
            } else {
                self.gain
            };
            (gain * e).max(-bound).min(bound)
        } else {
            0.0
        };
        // Window sums whose last element is now known: z_(j+H) needs ψ at j + H + L.
        while self.next_center + self.half + self.lead.max(0) <= k {
            let j = self.next_center;
            self.sum += self.z(j + self.half) - self.z(j - self.half - 1);
            if j >= 0 {
                let s = self.slot(j);
                self.r[s] = self.sum;
            }
            self.next_center += 1;
        }
        if teach && monitored.is_finite() {
            let monitored = monitored.max(-bound).min(bound);
            self.period_sq += monitored * monitored;
            self.period_n += 1;
        }
        self.k += 1;
        if self.k as f64 >= self.next_boundary {
            self.next_boundary += self.m;
            self.resum();
            self.end_of_period();
        }
    }

    /// The lead for the loop now in force (docs/control.md §8.6), taken over at the
    /// end of a cycle (`k` cycles observed): the window sums not yet formed use it; the
    /// running sum is formed afresh with it, after stepping back the next centre where
    /// a longer lead needs ψ not yet seen. Those centres lie a lead and half a window
    /// behind the present, far ahead of the period-old sums the correction reads.
    fn use_lead(&mut self, i: usize) {
        let (lead, lead_s, worst) = self.leads[i];
        (self.lead_s, self.worst_phase) = (lead_s, worst);
        if lead == self.lead {
            return;
        }
        self.lead = lead;
        self.next_center = self.next_center.min(self.k - self.half - lead.max(0));
        self.resum();
    }

    /// The full gains again, at once, with their lead; learning goes on and the quiet
    /// gains come back only after `quiet_after_periods` clean periods.
    fn leave_quiet(&mut self) {
        self.clean_periods = 0;
        self.handover = false;
        if self.quiet {
            self.quiet = false;
            if self.active {
                self.use_lead(0);
            }
            self.clear_monitor();
        }
    }

    /// The monitor starts a new baseline: the loop it watched has changed, and the
    /// filtered error's noise with it.
    fn clear_monitor(&mut self) {
        self.rising = 0;
        self.history_n = 0;
        self.fresh_baseline = true;
    }

    /// The running window sum formed afresh, once a period, so its rounding cannot
    /// accumulate over a long run (2·H + 1 additions, 41 at the default).
    fn resum(&mut self) {
        let j = self.next_center - 1;
        self.sum = (j - self.half..=j + self.half).map(|i| self.z(i)).sum();
    }

    fn end_of_period(&mut self) {
        let n = std::mem::take(&mut self.period_n);
        let sq = std::mem::take(&mut self.period_sq);
        self.periods = self.periods.saturating_add(1);
        if std::mem::take(&mut self.held_in_period) {
            self.clean_periods = 0;
        } else {
            self.clean_periods = self.clean_periods.saturating_add(1);
        }
        if std::mem::take(&mut self.handover) {
            // Settled, and the table has taken over the PI's periodic work: the PI
            // only needs to reject what does not repeat (docs/control.md §8.6).
            self.quiet = true;
            self.use_lead(1);
            self.clear_monitor();
        } else if !self.quiet
            && self.feedback
            && self.p.quiet_gain < 1.0
            && self.clean_periods + 1 >= self.p.quiet_after_periods
            && self.rising == 0
        {
            self.handover = true;
        }
        if n == 0 {
            return;
        }
        let rms = (sq / n as f64).sqrt();
        self.history[self.history_n % HISTORY] = rms;
        self.history_n += 1;
        let previous = self.last_rms.replace(rms);
        if std::mem::take(&mut self.fresh_baseline) {
            // The first period of a new baseline is not compared with the old loop's.
            return;
        }
        let Some(previous) = previous else { return };
        if rms > previous {
            self.rising += 1;
        } else {
            self.rising = 0;
        }
        let p = self.p.monitor_periods as usize;
        if self.rising as usize >= p && self.history_n > p {
            // The baseline: up to P periods before the last P.
            let count = p.min(self.history_n - p);
            let first = self.history_n - p - count;
            let value = |i: usize| self.history[(first + i) % HISTORY];
            let mean = (0..count).map(value).sum::<f64>() / count as f64;
            let var = (0..count).map(|i| (value(i) - mean).powi(2)).sum::<f64>() / count as f64;
            if rms > self.trip_level(mean, var.sqrt()) {
                self.trip(mean, rms);
            }
        }
    }

    /// Learning off: the correction fades out, the reason is kept.
    fn trip(&mut self, from: f64, to: f64) {
        self.on = false;
        self.active = false;
        self.quiet = false;
        self.handover = false;
        self.reason = Some(LearnReason::Diverged {
            from,
            to,
            periods: self.rising,
        });
        // This cycle's correction was applied; from the next one it fades out.
        self.fade += self.learned;
        self.learned = 0.0;
    }

    /// The period RMS above which growth from a baseline of mean `mean` and spread
    /// `spread` (the periods before the growth) is not noise: the relative margin plus
    /// three standard deviations of the period RMS — the spread measured over the
    /// baseline, and at least that of filtered white noise, whose relative spread is
    /// 1/√(2·n_eff) with n_eff = 2·B·T independent samples per period (B the filter's
    /// noise bandwidth) — docs/control.md §8.4.
    pub fn trip_level(&self, mean: f64, spread: f64) -> f64 {
        let n_eff = (2.0 * self.p.noise_bandwidth_hz * self.m * self.ts).max(1.0);
        let noise = spread.max(mean / (2.0 * n_eff).sqrt());
        mean * (1.0 + self.p.monitor_margin) + 3.0 * noise
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const RATE: f64 = 2000.0;

    fn params(lead_s: Option<f64>) -> LearnParams {
        let mut cfg = Config::default();
        cfg.learn.enabled = true;
        cfg.learn.lead_s = lead_s;
        LearnParams::from_config(&cfg)
    }

    fn learner(p: LearnParams) -> Learner {
        Learner::new(p, LeadModel::from_config(&Config::default()))
    }

    const CTX: LoopContext = LoopContext {
        uses_pi: false,
        uses_ff: true,
        kp: 0.0,
        ki: 0.0,
        adds_error: false,
    };

    /// A periodic disturbance d(t) with harmonics, seen through a pure delay of
    /// `delay` samples: y_k = c_(k−delay) + d_k, e = −y. Returns per-period RMS of e.
    /// `told` scales the period the learner is told (1: the true one).
    fn delay_plant(
        l: &mut Learner,
        period: f64,
        delay: usize,
        periods: usize,
        told: f64,
    ) -> Vec<f64> {
        l.restart(Some(period * told), CTX, Ok(()));
        delay_plant_run(l, period, delay, periods)
    }

    /// [`delay_plant`] restarted for the loop `ctx`, at the true period.
    fn delay_plant_in(
        l: &mut Learner,
        period: f64,
        delay: usize,
        periods: usize,
        ctx: LoopContext,
    ) -> Vec<f64> {
        l.restart(Some(period), ctx, Ok(()));
        delay_plant_run(l, period, delay, periods)
    }

    fn delay_plant_run(l: &mut Learner, period: f64, delay: usize, periods: usize) -> Vec<f64> {
        let mut past = vec![0.0; delay + 1];
        let n = (period * RATE * periods as f64) as usize;
        let per = period * RATE;
        let mut out = vec![(0.0, 0); periods];
        for k in 0..n {
            let t = k as f64 / RATE;
            let w = 2.0 * PI / period;
            let d = 1e-5 * (w * t).sin()
                + 4e-6 * (2.0 * w * t + 0.3).sin()
                + 2e-6 * (3.0 * w * t).cos();
            let c = l.correction();
            past.rotate_right(1);
            past[0] = c;
            let e = -(past[delay] + d);
            l.observe(e, e, None);
            let p = ((k as f64 / per) as usize).min(periods - 1);
            out[p].0 += e * e;
            out[p].1 += 1;
        }
        out.iter().map(|&(s, n)| (s / n as f64).sqrt()).collect()
    }

    #[test]
    fn learns_a_delayed_disturbance() {
        let mut l = learner(params(Some(0.004)));
        let rms = delay_plant(&mut l, 1.0, 8, 12, 1.0);
        // γ = 0.5: the error halves each period until the Q window's leak.
        assert!(rms[11] < 0.02 * rms[0], "{rms:?}");
        assert!(rms.windows(2).all(|w| w[1] <= w[0]), "{rms:?}");
        assert_eq!(l.status().state, LearnState::Learning);
        assert_eq!(l.status().periods, 12);
    }

    #[test]
    fn the_first_period_after_a_restart_teaches_nothing() {
        // The first period carries the change's transient (docs/control.md §8.4): a
        // huge error in it leaves the table empty, so the second period applies no
        // correction; the second period's error is learned and applied in the third.
        let mut l = learner(params(Some(0.004)));
        l.restart(Some(0.5), CTX, Ok(()));
        let n = 1000;
        for _ in 0..n {
            assert_eq!(l.correction(), 0.0);
            l.observe(1e-3, 1e-3, None);
        }
        assert_eq!(l.status().periods, 1);
        assert_eq!(l.status().last_rms, None);
        // (Near its end the Q window and the lead reach into the second period's own
        // first samples, as they do at every period boundary: at most γ times them.)
        for _ in 0..n {
            let c = l.correction();
            assert!(c.abs() <= 0.5 * 1e-5 + 1e-15, "{c}");
            l.observe(1e-5, 1e-5, None);
        }
        assert_eq!(l.status().periods, 2);
        for _ in 0..n / 2 {
            l.correction();
            l.observe(0.0, 0.0, None);
        }
        let c = l.correction();
        assert!((c - 0.5 * 1e-5).abs() < 1e-12, "{c}");
    }

    #[test]
    fn a_target_correction_never_moves_the_target_against_the_reference() {
        // A table with a fast wiggle on a slowly rising reference: r + c keeps rising
        // (or stays), it never turns back (docs/control.md §8.7); on a falling
        // reference it never rises. With acts_on = current nothing is limited.
        for acts_on in [ActsOn::Target, ActsOn::Current] {
            let mut cfg = Config::default();
            cfg.learn.enabled = true;
            cfg.learn.lead_s = Some(0.0);
            cfg.learn.q_window_s = 0.0;
            cfg.learn.acts_on = acts_on;
            let p = LearnParams::from_config(&cfg);
            let mut l = learner(p);
            l.restart(Some(1.0), CTX, Ok(()));
            let n = RATE as usize;
            let wiggle = |k: usize| 2e-6 * (2.0 * PI * 40.0 * k as f64 / RATE).sin();
            let (mut back, mut applied) = (0usize, 0usize);
            let mut last: Option<(f64, f64)> = None;
            for k in 0..4 * n {
                // Rising for two periods, then falling, at 1 µm/s.
                let r = if k < 2 * n { k } else { 4 * n - k } as f64 * 1e-6 / RATE;
                let c = l.correction_on(r);
                let target = r + c;
                if let Some((r0, t0)) = last {
                    if (target - t0) * (r - r0).signum() < -1e-18 {
                        back += 1;
                    }
                }
                applied += usize::from(c != 0.0);
                last = Some((r, target));
                // The filtered error is the wiggle: the table learns γ times it.
                l.observe(wiggle(k), wiggle(k), None);
            }
            assert!(applied > n, "{acts_on:?}: {applied}");
            match acts_on {
                ActsOn::Target => assert_eq!(back, 0),
                ActsOn::Current => assert!(back > n / 2, "{back}"),
            }
        }
    }

    #[test]
    fn a_fractional_period_is_learned_in_phase() {
        // 37 Hz: 54.05 samples per period, no Q. Indexed by t − T with interpolation
        // the learner converges; told a period of round(T/Ts) = 54 samples it slips
        // 0.05 samples a period and keeps an error of a few per cent.
        let period = 1.0 / 37.0;
        assert!((period * RATE).fract() > 0.04);
        let mut p = params(Some(0.001));
        p.q_window_s = 0.0;
        let mut l = learner(p);
        let exact = delay_plant(&mut l, period, 2, 60, 1.0);
        let mut l = learner(p);
        let told = (period * RATE).round() / (period * RATE);
        let rounded = delay_plant(&mut l, period, 2, 60, told);
        assert!(exact[59] < 0.005 * exact[0], "{exact:?}");
        assert!(rounded[59] > 3.0 * exact[59], "{rounded:?} vs {exact:?}");
    }

    #[test]
    fn a_reset_clears_the_table_and_the_correction_fades_out() {
        let mut l = learner(params(Some(0.004)));
        delay_plant(&mut l, 1.0, 8, 5, 1.0);
        let before = l.correction();
        l.observe(0.0, 0.0, None);
        assert!(before.abs() > 1e-7, "{before}");
        l.restart(Some(1.0), CTX, Ok(()));
        assert_eq!(l.status().periods, 0);
        // The old correction fades with FADE_TIME_CONSTANT_S, the new table starts at 0.
        let mut last = l.correction();
        // (One cycle of the fade: e^(−Ts/τ) = 0.975.)
        assert!(
            (last - before).abs() < 0.03 * before.abs(),
            "{last} vs {before}"
        );
        for _ in 0..(10.0 * FADE_TIME_CONSTANT_S * RATE) as usize {
            l.observe(0.0, 0.0, None);
            let c = l.correction();
            assert!(c.abs() <= last.abs() + 1e-18);
            last = c;
        }
        assert!(last.abs() < 1e-4 * before.abs(), "{last}");
    }

    #[test]
    fn holding_keeps_and_applies_the_table_without_learning() {
        let mut l = learner(params(Some(0.004)));
        delay_plant(&mut l, 0.5, 8, 6, 1.0);
        // Two periods held with a huge error: the correction repeats itself.
        let n = RATE as usize;
        let mut first = Vec::with_capacity(n);
        for k in 0..2 * n / 2 {
            let c = l.correction();
            if k < n / 2 {
                first.push(c);
            } else {
                let d = (c - first[k - n / 2]).abs();
                assert!(d < 1e-12, "sample {k}: moved by {d}");
            }
            l.observe(1.0, 1.0, Some(LearnReason::Saturated));
            assert_eq!(l.status().state, LearnState::Holding);
            assert_eq!(l.status().reason, Some(LearnReason::Saturated));
        }
        assert!(first.iter().any(|c| c.abs() > 1e-7));
    }

    #[test]
    fn the_monitor_switches_off_on_a_wrong_lead_and_says_why() {
        // The lead off by half a period: every harmonic is learned with the wrong sign.
        let mut p = params(Some(0.004 + 0.25));
        p.monitor_periods = 3;
        let mut l = learner(p);
        let rms = delay_plant(&mut l, 0.5, 8, 30, 1.0);
        let s = l.status();
        assert_eq!(s.state, LearnState::Off, "{rms:?}");
        match s.reason {
            Some(LearnReason::Diverged { from, to, periods }) => {
                assert!(to > from && periods >= 3, "{from} {to} {periods}");
                let text = s.reason.unwrap().to_string();
                assert!(
                    text.contains("error grew from") && text.contains("µm over"),
                    "{text}"
                );
            }
            other => panic!("{other:?}"),
        }
        // Off, the correction has faded out: the error is the disturbance alone again.
        let last = rms[29];
        assert!((last - rms[0]).abs() < 0.05 * rms[0], "{rms:?}");
    }

    #[test]
    fn never_nan_on_non_finite_errors_nor_beyond_the_bound() {
        let mut l = learner(params(Some(0.004)));
        l.restart(Some(0.1), CTX, Ok(()));
        let bound = l.params().bound;
        for k in 0..5000 {
            let c = l.correction();
            assert!(c.is_finite() && c.abs() <= bound + 1e-12, "{k}: {c}");
            let e = match k % 4 {
                0 => f64::NAN,
                1 => f64::INFINITY,
                2 => 1e300,
                _ => -1e300,
            };
            l.observe(e, e, None);
        }
        assert!(l.status().last_rms.is_none_or(|r| r.is_finite()));
    }

    #[test]
    fn waits_for_a_periodic_reference_that_fits() {
        let mut l = learner(params(None));
        l.restart(None, CTX, Ok(()));
        assert_eq!(l.status().state, LearnState::Waiting);
        assert_eq!(l.status().reason, Some(LearnReason::NotPeriodic));
        l.restart(Some(11.0), CTX, Ok(()));
        assert!(matches!(
            l.status().reason,
            Some(LearnReason::PeriodTooLong { .. })
        ));
        l.restart(Some(0.001), CTX, Ok(()));
        assert!(matches!(
            l.status().reason,
            Some(LearnReason::PeriodTooShort { .. })
        ));
        l.restart(Some(1.0), CTX, Err(LearnReason::NoFeedforward));
        assert_eq!(l.status().reason, Some(LearnReason::NoFeedforward));
        l.command(LearnCommand::Off);
        l.restart(Some(1.0), CTX, Ok(()));
        assert_eq!(l.status().state, LearnState::Off);
        assert_eq!(l.status().reason, Some(LearnReason::Command));
        l.command(LearnCommand::On);
        l.restart(Some(1.0), CTX, Ok(()));
        assert_eq!(l.status().state, LearnState::Learning);
    }

    #[test]
    fn the_derived_lead_keeps_the_phase_within_the_band() {
        // The default loop in 2dof: the lead leaves well under 90° anywhere in the Q
        // band, and it is positive (the plant's delay and the filter's lag dominate).
        let cfg = Config::default();
        let model = LeadModel::from_config(&cfg);
        let ctx = LoopContext {
            uses_pi: true,
            uses_ff: true,
            kp: cfg.control.kp,
            ki: cfg.control.ki,
            adds_error: false,
        };
        let band = q_band_hz(cfg.learn.q_window_s, cfg.period_s());
        for period in [1.0, 10.0, 0.2] {
            let (lead, worst) = model.lead_s(period, band, ctx, ActsOn::Target);
            assert!(lead > 0.0 && lead < 0.05, "{period}: {lead}");
            assert!(
                worst.to_degrees() < 45.0,
                "{period}: {}",
                worst.to_degrees()
            );
        }
    }

    /// The default loop with its PI (the quiet gains only act where there is one).
    const CTX_PI: LoopContext = LoopContext {
        uses_pi: true,
        uses_ff: true,
        kp: 1.13e4,
        ki: 3.06e5,
        adds_error: false,
    };

    #[test]
    fn the_quiet_gains_engage_when_settled_and_leave_at_once() {
        let mut p = params(Some(0.004));
        p.quiet_after_periods = 3;
        // Without a PI there is nothing to quieten.
        let mut l = learner(p);
        delay_plant(&mut l, 0.5, 8, 6, 1.0);
        assert_eq!(l.feedback_scale(), 1.0);
        let mut l = learner(p);
        // Two clean periods: still the full gains; the third is the handover.
        delay_plant_in(&mut l, 0.5, 8, 2, CTX_PI);
        assert_eq!(l.feedback_scale(), 1.0);
        assert!(!l.signal_adds_error());
        delay_plant_in(&mut l, 0.5, 8, 4, CTX_PI);
        assert_eq!(l.feedback_scale(), p.quiet_gain);
        assert_eq!(l.status().feedback_scale, p.quiet_gain);
        // One held cycle: the full gains at once, and learning goes on.
        l.correction();
        l.observe(0.0, 0.0, Some(LearnReason::Saturated));
        assert_eq!(l.feedback_scale(), 1.0);
        l.correction();
        l.observe(0.0, 0.0, None);
        assert_eq!(l.status().state, LearnState::Learning);
        assert_eq!(l.feedback_scale(), 1.0);
        // A reset, the safe state and `learn off` each restore them too.
        for leave in 0..3 {
            delay_plant_in(&mut l, 0.5, 8, 4, CTX_PI);
            assert_eq!(l.feedback_scale(), p.quiet_gain, "{leave}");
            match leave {
                0 => l.restart(Some(0.5), CTX_PI, Ok(())),
                1 => l.enter_safe_state(),
                _ => {
                    l.command(LearnCommand::Off);
                    l.restart(Some(0.5), CTX_PI, Ok(()));
                    l.command(LearnCommand::On);
                }
            }
            assert_eq!(l.feedback_scale(), 1.0, "{leave}");
        }
    }

    #[test]
    fn a_diverging_learner_trips_with_the_quiet_gains_and_restores_the_full_ones() {
        // Settled first, then the plant's delay changes by half a period: every
        // harmonic is learned with the wrong sign until the monitor trips.
        let mut p = params(Some(0.004));
        p.quiet_after_periods = 3;
        let mut l = learner(p);
        delay_plant_in(&mut l, 0.5, 8, 5, CTX_PI);
        assert_eq!(l.feedback_scale(), p.quiet_gain);
        let mut past = vec![0.0; 509];
        let mut k = 0usize;
        while l.status().state == LearnState::Learning && k < 60_000 {
            let t = k as f64 / RATE;
            let d = 1e-5 * (2.0 * PI * 2.0 * t).sin();
            let c = l.correction();
            past.rotate_right(1);
            past[0] = c;
            let e = -(past[508] + d);
            l.observe(e, e, None);
            k += 1;
        }
        assert!(
            matches!(l.status().reason, Some(LearnReason::Diverged { .. })),
            "{:?}",
            l.status()
        );
        assert_eq!(l.feedback_scale(), 1.0);
    }

    #[test]
    fn the_quiet_loop_keeps_its_margins_at_every_slope_of_the_model() {
        // The PI scaled by α: for the default loop the worst phase and gain margins
        // over the model's slope range are no worse than with the configured gains,
        // and above the warning levels (docs/control.md §6, §8.6).
        use crate::analysis::margins::{slope_range, slope_sweep, LoopModel, WorstCase};
        use crate::model::KpHysteresis;
        let cfg = Config::default();
        let (flat, steep) = slope_range(&KpHysteresis::from_config(&cfg.model));
        let slopes = slope_sweep(flat, steep, 24);
        let nominal = LoopModel::from_config(&cfg);
        let full = WorstCase::over(&nominal.sample(), &slopes);
        for alpha in [cfg.learn.quiet_gain, 0.5, 0.25, 0.05] {
            let quiet = nominal.with_gains(cfg.control.kp * alpha, cfg.control.ki * alpha);
            let w = WorstCase::over(&quiet.sample(), &slopes);
            assert!(w.stable(), "{alpha}: {w:?}");
            assert!(w.meets(45.0, 6.0), "{alpha}: {w:?}");
            assert!(
                w.phase_margin_deg.unwrap() >= full.phase_margin_deg.unwrap(),
                "{alpha}: {w:?} vs {full:?}"
            );
            assert!(
                w.gain_margin_db.unwrap() >= full.gain_margin_db.unwrap(),
                "{alpha}: {w:?} vs {full:?}"
            );
        }
    }
}
