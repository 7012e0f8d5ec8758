//! Loop margins of docs/control.md §6: L(s) = g·C(s)·G(s)·F(s) with the plant's dead time,
//! C(s) = Kp + Ki/s (docs/control.md §4), G(s) the plant of docs/control.md §1, F(s) the measurement
//! low-pass of docs/control.md §4 and g a local slope ∂H/∂u of the KP hysteresis (docs/control.md §2).
//!
//! The loop is sampled on a dense logarithmic grid up to the Nyquist frequency of
//! the control rate, the phase unwrapped, and every gain crossover (|L| = 1) and
//! every phase crossover (arg L = −180° − k·360°) refined by bisection. With several
//! crossings the worst one is reported: the smallest phase margin and the smallest
//! gain margin.
//!
//! The phase margin is 180° + arg L(jωc) with the phase *unwrapped* from low
//! frequency, never wrapped into (−180°, 180°]: a steep slope that pushes the
//! crossover to where the dead time has cost −491° has a margin of −311°, not 49°.
//! Stability is judged by the Nyquist criterion, not by the margins' signs: L has
//! no open-loop pole in the right half-plane (G and F are stable, the PI's pole is
//! at the origin and the indentation around it passes L through +∞), so the closed
//! loop has 2·n poles in the right half-plane, n the net count of crossings of the
//! real axis left of −1 for ω from 0 to Nyquist — +1 where the phase falls through
//! −180° − k·360° with |L| > 1 (clockwise around −1), −1 where it rises.

use std::f64::consts::PI;
use std::fmt;

use crate::config::Config;
use crate::model::lti::SecondOrder;
use crate::model::{KpHysteresis, PlantModel};

/// Phase margin under which `msmctl margins` and `msmd --check-config` warn, degrees.
pub const WARN_PHASE_MARGIN_DEG: f64 = 45.0;

/// Gain margin under which `msmctl margins` and `msmd --check-config` warn, dB.
pub const WARN_GAIN_MARGIN_DB: f64 = 6.0;

/// Slopes of the sweep over the configured model's slope range (log-spaced, ends
/// included) in [`report`].
pub const SWEEP_SLOPES: usize = 97;

/// Points of the logarithmic frequency grid.
const GRID_POINTS: usize = 4000;
/// Lowest frequency of the grid, rad/s.
const OMEGA_MIN: f64 = 1e-3;

/// The loop L(s)/g of docs/control.md §6 for the unit slope g = 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopModel {
    /// Proportional gain, A/m.
    pub kp: f64,
    /// Integral gain, A/(m·s).
    pub ki: f64,
    /// G(s) with its dead time.
    pub plant: PlantModel,
    /// F(s) of the measured position.
    pub filter: SecondOrder,
    /// Highest frequency examined, rad/s (the Nyquist frequency π·rate_hz).
    pub omega_max: f64,
}

impl LoopModel {
    /// The configured loop: `[control]` kp, ki, filter_hz; `[model]` plant; `[loop]` rate.
    pub fn from_config(cfg: &Config) -> Self {
        Self {
            kp: cfg.control.kp,
            ki: cfg.control.ki,
            plant: PlantModel::from_config(&cfg.model),
            filter: SecondOrder::low_pass(cfg.control.filter_hz),
            omega_max: PI * cfg.loop_.rate_hz,
        }
    }

    /// The same loop with other PI gains.
    pub fn with_gains(&self, kp: f64, ki: f64) -> Self {
        Self { kp, ki, ..*self }
    }

    /// G(jω)·F(jω) with the delay, as (re, im): the loop without the controller.
    pub fn plant_and_filter(&self, omega: f64) -> (f64, f64) {
        cmul(
            self.plant.frequency_response(omega),
            self.filter.frequency_response(omega),
        )
    }

    /// L(jω) for g = 1, as (re, im).
    pub fn response(&self, omega: f64) -> (f64, f64) {
        let c = (self.kp, -self.ki / omega);
        cmul(c, self.plant_and_filter(omega))
    }

    /// The loop sampled on the logarithmic grid, phase unwrapped.
    pub fn sample(&self) -> LoopGrid {
        let n = GRID_POINTS;
        let lo = OMEGA_MIN.ln();
        let hi = self.omega_max.max(OMEGA_MIN * 10.0).ln();
        let mut omega = Vec::with_capacity(n);
        let mut mag = Vec::with_capacity(n);
        let mut phase = Vec::with_capacity(n);
        let mut prev = 0.0;
        for i in 0..n {
            let w = (lo + (hi - lo) * i as f64 / (n - 1) as f64).exp();
            let (re, im) = self.response(w);
            let raw = im.atan2(re);
            let p = if i == 0 {
                raw
            } else {
                raw + 2.0 * PI * ((prev - raw) / (2.0 * PI)).round()
            };
            prev = p;
            omega.push(w);
            mag.push(re.hypot(im));
            phase.push(p);
        }
        LoopGrid {
            model: *self,
            omega,
            mag,
            phase,
        }
    }

    /// Margins for the local slope `g` (docs/control.md §6).
    pub fn margins(&self, g: f64) -> Margins {
        self.sample().margins(g)
    }
}

fn cmul(a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    (a.0 * b.0 - a.1 * b.1, a.0 * b.1 + a.1 * b.0)
}

/// L(jω) for g = 1 on a logarithmic grid with its phase unwrapped (radians), so the
/// margins for any slope g follow without evaluating the loop again.
#[derive(Debug, Clone)]
pub struct LoopGrid {
    model: LoopModel,
    omega: Vec<f64>,
    mag: Vec<f64>,
    phase: Vec<f64>,
}

impl LoopGrid {
    /// Unwrapped phase at ω inside the grid cell `i` (between points i and i+1).
    fn phase_at(&self, i: usize, w: f64) -> f64 {
        let (re, im) = self.model.response(w);
        let raw = im.atan2(re);
        let guess = self.phase[i]
            + (self.phase[i + 1] - self.phase[i]) * (w.ln() - self.omega[i].ln())
                / (self.omega[i + 1].ln() - self.omega[i].ln());
        raw + 2.0 * PI * ((guess - raw) / (2.0 * PI)).round()
    }

    /// Root of `f` on [a, b] (log-frequency bisection), f(a) and f(b) of opposite sign.
    fn bisect(a: f64, b: f64, f: impl Fn(f64) -> f64) -> f64 {
        let (mut lo, mut hi) = (a.ln(), b.ln());
        let f_lo = f(a);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if (f(mid.exp()) > 0.0) == (f_lo > 0.0) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        (0.5 * (lo + hi)).exp()
    }

    /// Every gain crossover of g·|L| = 1: (ω, phase margin in degrees, from the
    /// unwrapped phase: below −180° − 180° is possible and means what it says).
    pub fn gain_crossovers(&self, g: f64) -> Vec<(f64, f64)> {
        let f = |w: f64| {
            let (re, im) = self.model.response(w);
            (g * re.hypot(im)).ln()
        };
        let mut out = Vec::new();
        for i in 0..self.omega.len() - 1 {
            let (a, b) = ((g * self.mag[i]).ln(), (g * self.mag[i + 1]).ln());
            if (a > 0.0) != (b > 0.0) {
                let w = Self::bisect(self.omega[i], self.omega[i + 1], f);
                out.push((w, 180.0 + self.phase_at(i, w).to_degrees()));
            }
        }
        out
    }

    /// Every phase crossover of arg L = −180° − k·360°: (ω, gain margin in dB for g).
    pub fn phase_crossovers(&self, g: f64) -> Vec<(f64, f64)> {
        self.phase_crossings(g)
            .into_iter()
            .map(|c| (c.omega, c.gain_margin_db))
            .collect()
    }

    /// Net clockwise crossings of the real axis left of −1 by g·L(jω), ω from the
    /// grid's start to Nyquist: the closed loop has twice this many poles in the
    /// right half-plane (see the module doc).
    pub fn nyquist_count(&self, g: f64) -> i32 {
        self.phase_crossings(g)
            .iter()
            .filter(|c| c.gain_margin_db < 0.0)
            .map(|c| if c.falling { 1 } else { -1 })
            .sum()
    }

    fn phase_crossings(&self, g: f64) -> Vec<PhaseCrossing> {
        let mut out = Vec::new();
        for i in 0..self.omega.len() - 1 {
            let (a, b) = (self.phase[i], self.phase[i + 1]);
            // Crossings of −π − 2πk between a and b (either direction).
            let ka = ((-a - PI) / (2.0 * PI)).floor();
            let kb = ((-b - PI) / (2.0 * PI)).floor();
            if ka == kb {
                continue;
            }
            let k = ka.max(kb);
            let target = -PI - 2.0 * PI * k;
            let w = Self::bisect(self.omega[i], self.omega[i + 1], |w| {
                self.phase_at(i, w) - target
            });
            let (re, im) = self.model.response(w);
            out.push(PhaseCrossing {
                omega: w,
                gain_margin_db: -20.0 * (g * re.hypot(im)).log10(),
                falling: b < a,
            });
        }
        out
    }

    /// The worst margins for slope `g`.
    pub fn margins(&self, g: f64) -> Margins {
        let worst = |v: Vec<(f64, f64)>| {
            v.into_iter()
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map_or((None, None), |(w, m)| (Some(w), Some(m)))
        };
        let (crossover_rad_s, phase_margin_deg) = worst(self.gain_crossovers(g));
        let (phase_crossover_rad_s, gain_margin_db) = worst(self.phase_crossovers(g));
        let n = self.nyquist_count(g);
        Margins {
            slope: g,
            crossover_rad_s,
            crossover_hz: crossover_rad_s.map(|w| w / (2.0 * PI)),
            phase_margin_deg,
            phase_crossover_rad_s,
            phase_crossover_hz: phase_crossover_rad_s.map(|w| w / (2.0 * PI)),
            gain_margin_db,
            stable: n == 0,
            unstable_poles: 2 * n.max(0) as u32,
        }
    }
}

/// A crossing of arg L = −180° − k·360° between two grid points.
struct PhaseCrossing {
    omega: f64,
    /// −20·log10(g·|L|) there: negative where the crossing lies left of −1.
    gain_margin_db: f64,
    /// The phase falls through the crossing (L turns clockwise).
    falling: bool,
}

/// The margins of docs/control.md §6 for one slope. `None`: no such crossing up to Nyquist
/// (an infinite margin).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Margins {
    /// The local hysteresis slope g the loop is scaled by, A-eq/A.
    pub slope: f64,
    /// Gain crossover ωc of the worst phase margin, rad/s.
    pub crossover_rad_s: Option<f64>,
    pub crossover_hz: Option<f64>,
    pub phase_margin_deg: Option<f64>,
    /// Phase crossover ω180 of the worst gain margin, rad/s.
    pub phase_crossover_rad_s: Option<f64>,
    pub phase_crossover_hz: Option<f64>,
    pub gain_margin_db: Option<f64>,
    /// The closed loop is stable (Nyquist criterion, see the module doc).
    pub stable: bool,
    /// Closed-loop poles in the right half-plane (0 when stable).
    pub unstable_poles: u32,
}

impl Margins {
    /// A stable loop that meets a phase margin (degrees) and a gain margin (dB); a
    /// missing crossing is an infinite margin.
    pub fn meets(&self, phase_margin_deg: f64, gain_margin_db: f64) -> bool {
        self.stable
            && self.phase_margin_deg.is_none_or(|p| p >= phase_margin_deg)
            && self.gain_margin_db.is_none_or(|g| g >= gain_margin_db)
    }
}

/// `n` slopes log-spaced from `lo` to `hi`, both included (`lo` alone if they agree).
pub fn slope_sweep(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) || n < 2 {
        return vec![lo];
    }
    (0..n)
        .map(|i| lo * (hi / lo).powf(i as f64 / (n - 1) as f64))
        .collect()
}

/// The worst margins over a set of slopes.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct WorstCase {
    /// The slope range swept, A-eq/A, and how many slopes.
    pub slope_min: f64,
    pub slope_max: f64,
    pub slopes: usize,
    /// The smallest phase margin and its slope (`None`: no crossover at any slope).
    pub phase_margin_deg: Option<f64>,
    pub phase_margin_slope: f64,
    /// The smallest gain margin and its slope (`None`: no phase crossover).
    pub gain_margin_db: Option<f64>,
    pub gain_margin_slope: f64,
    /// Slopes of the sweep at which the closed loop is unstable: the range they
    /// span (`None`: stable at every slope).
    pub unstable_from: Option<f64>,
    pub unstable_to: Option<f64>,
}

impl WorstCase {
    /// The worst of `grid`'s margins over `slopes` (not empty).
    pub fn over(grid: &LoopGrid, slopes: &[f64]) -> Self {
        let mut w = WorstCase {
            slope_min: slopes.iter().cloned().fold(f64::INFINITY, f64::min),
            slope_max: slopes.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
            slopes: slopes.len(),
            phase_margin_deg: None,
            phase_margin_slope: slopes[0],
            gain_margin_db: None,
            gain_margin_slope: slopes[0],
            unstable_from: None,
            unstable_to: None,
        };
        let mut previous: Option<(f64, bool)> = None;
        for &g in slopes {
            let m = grid.margins(g);
            w.add(g, &m);
            // Where stability changes between two neighbouring slopes, find the edge.
            if let Some((p, was)) = previous.filter(|&(_, was)| was != m.stable) {
                let edge = Self::stability_edge(grid, p, g, was);
                let m = grid.margins(edge);
                w.add(edge, &m);
            }
            previous = Some((g, m.stable));
        }
        w
    }

    /// The slope between `a` (stable iff `a_stable`) and `b` where the closed loop's
    /// stability changes, to 1e-9 relative: the unstable side of it.
    fn stability_edge(grid: &LoopGrid, a: f64, b: f64, a_stable: bool) -> f64 {
        let (mut lo, mut hi) = (a, b);
        while (hi - lo).abs() > 1e-9 * lo.abs().max(hi.abs()) {
            let mid = 0.5 * (lo + hi);
            if grid.margins(mid).stable == a_stable {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        hi
    }

    /// Take the margins `m` at slope `g` into account.
    pub fn add(&mut self, g: f64, m: &Margins) {
        let lower = |a: Option<f64>, b: Option<f64>| match (a, b) {
            (Some(x), Some(y)) => x < y,
            (Some(_), None) => true,
            _ => false,
        };
        if lower(m.phase_margin_deg, self.phase_margin_deg) {
            self.phase_margin_deg = m.phase_margin_deg;
            self.phase_margin_slope = g;
        }
        if lower(m.gain_margin_db, self.gain_margin_db) {
            self.gain_margin_db = m.gain_margin_db;
            self.gain_margin_slope = g;
        }
        if !m.stable {
            self.unstable_from = Some(self.unstable_from.map_or(g, |v| v.min(g)));
            self.unstable_to = Some(self.unstable_to.map_or(g, |v| v.max(g)));
        }
    }

    pub fn stable(&self) -> bool {
        self.unstable_from.is_none()
    }

    /// Stable at every slope and meeting both margins at every slope.
    pub fn meets(&self, phase_margin_deg: f64, gain_margin_db: f64) -> bool {
        self.stable()
            && self.phase_margin_deg.is_none_or(|p| p >= phase_margin_deg)
            && self.gain_margin_db.is_none_or(|g| g >= gain_margin_db)
    }
}

/// Range of the nonzero local slopes ∂H/∂u a KP model can take:
/// (flattest, steepest), A-eq/A. The steepest is [`KpHysteresis::max_slope`]; the
/// flattest is the smallest nonzero sum of γ over the operators whose rising (or
/// falling) flank [α − m, α + m] ([β − m, β + m]) contains the input, over every
/// interval between flank ends of the major branches — and no more than the smallest
/// nonzero γ, since after a reversal the operators leave their play-slots one by one
/// and a minor loop can have any one of them alone on its flank.
pub fn slope_range(h: &KpHysteresis) -> (f64, f64) {
    let mut flattest = f64::INFINITY;
    for rising in [true, false] {
        let centre = |o: &crate::model::KpOperator| if rising { o.alpha() } else { o.beta() };
        let mut ends: Vec<f64> = h
            .operators()
            .iter()
            .flat_map(|o| [centre(o) - o.m, centre(o) + o.m])
            .collect();
        ends.sort_by(f64::total_cmp);
        ends.dedup();
        for w in ends.windows(2) {
            let u = 0.5 * (w[0] + w[1]);
            let s: f64 = h
                .operators()
                .iter()
                .filter(|o| u >= centre(o) - o.m && u < centre(o) + o.m)
                .map(|o| o.gamma)
                .sum();
            if s > 0.0 {
                flattest = flattest.min(s);
            }
        }
    }
    let steepest = h.max_slope();
    for o in h.operators() {
        if o.gamma > 0.0 {
            flattest = flattest.min(o.gamma);
        }
    }
    if flattest.is_finite() {
        (flattest, steepest)
    } else {
        (0.0, steepest)
    }
}

/// What `msmctl margins` and `msmd --check-config` print (docs/control.md §6).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MarginsReport {
    pub kp: f64,
    pub ki: f64,
    pub filter_hz: f64,
    pub delay_s: f64,
    /// g = 1.
    pub nominal: Margins,
    /// The steepest slope of the configured `[model]`.
    pub steepest: Margins,
    /// The flattest nonzero slope of the configured `[model]`.
    pub flattest: Margins,
    /// The worst margins over [`SWEEP_SLOPES`] slopes from the flattest to the
    /// steepest (the margins need not be monotone in the slope).
    pub sweep: WorstCase,
    /// Stable at g = 1 and at every slope of the sweep.
    pub stable: bool,
    /// One line per case under [`WARN_PHASE_MARGIN_DEG`] or [`WARN_GAIN_MARGIN_DB`],
    /// and one for an unstable loop.
    pub warnings: Vec<String>,
}

/// The margins of the configured loop for g = 1 and the configured model's slope
/// range (docs/control.md §6). Called by `msmd --check-config` and `msmctl margins`.
pub fn report(cfg: &Config) -> MarginsReport {
    let lm = LoopModel::from_config(cfg);
    let grid = lm.sample();
    let (flat, steep) = slope_range(&KpHysteresis::from_config(&cfg.model));
    let nominal = grid.margins(1.0);
    let steepest = grid.margins(steep);
    let flattest = grid.margins(flat);
    let mut sweep = WorstCase::over(&grid, &slope_sweep(flat, steep, SWEEP_SLOPES));
    for (g, m) in [(steep, &steepest), (flat, &flattest)] {
        sweep.add(g, m);
    }
    let mut warnings = Vec::new();
    if !nominal.stable || !sweep.stable() {
        let mut at = Vec::new();
        if !nominal.stable {
            at.push(format!(
                "g = 1 ({} closed-loop poles in the right half-plane)",
                nominal.unstable_poles
            ));
        }
        if let (Some(a), Some(b)) = (sweep.unstable_from, sweep.unstable_to) {
            at.push(format!("slopes g = {a:.3}..{b:.3} of [model]"));
        }
        warnings.push(format!(
            "UNSTABLE: the closed loop is unstable at {}",
            at.join(" and ")
        ));
    }
    for (name, m) in [
        ("g = 1", &nominal),
        ("steepest slope", &steepest),
        ("flattest slope", &flattest),
    ] {
        if let Some(p) = m.phase_margin_deg.filter(|&p| p < WARN_PHASE_MARGIN_DEG) {
            warnings.push(format!(
                "phase margin {p:.1}° at {name} (g = {:.3}) is under {WARN_PHASE_MARGIN_DEG}°",
                m.slope
            ));
        }
        if let Some(d) = m.gain_margin_db.filter(|&d| d < WARN_GAIN_MARGIN_DB) {
            warnings.push(format!(
                "gain margin {d:.2} dB at {name} (g = {:.3}) is under {WARN_GAIN_MARGIN_DB} dB",
                m.slope
            ));
        }
    }
    // Between the flattest and the steepest slope the margins can be lower still.
    let ends = [&steepest, &flattest];
    if let Some(p) = sweep.phase_margin_deg.filter(|&p| {
        p < WARN_PHASE_MARGIN_DEG
            && ends
                .iter()
                .all(|m| m.phase_margin_deg.is_none_or(|q| q > p))
    }) {
        warnings.push(format!(
            "phase margin {p:.1}° at g = {:.3} inside the slope range is under {WARN_PHASE_MARGIN_DEG}°",
            sweep.phase_margin_slope
        ));
    }
    if let Some(d) = sweep.gain_margin_db.filter(|&d| {
        d < WARN_GAIN_MARGIN_DB && ends.iter().all(|m| m.gain_margin_db.is_none_or(|q| q > d))
    }) {
        warnings.push(format!(
            "gain margin {d:.2} dB at g = {:.3} inside the slope range is under {WARN_GAIN_MARGIN_DB} dB",
            sweep.gain_margin_slope
        ));
    }
    MarginsReport {
        kp: cfg.control.kp,
        ki: cfg.control.ki,
        filter_hz: cfg.control.filter_hz,
        delay_s: cfg.model.delay_s,
        nominal,
        steepest,
        flattest,
        stable: nominal.stable && sweep.stable(),
        sweep,
        warnings,
    }
}

fn opt(v: Option<f64>, digits: usize, unit: &str) -> String {
    match v {
        Some(x) if x != 0.0 && x.abs() < 0.01 => format!("{x:.3e} {unit}"),
        Some(x) => format!("{x:.digits$} {unit}"),
        None => "none (∞)".to_string(),
    }
}

impl fmt::Display for Margins {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "  gain crossover   {} ({})",
            opt(self.crossover_rad_s, 2, "rad/s"),
            opt(self.crossover_hz, 3, "Hz")
        )?;
        writeln!(
            f,
            "  phase margin     {}",
            opt(self.phase_margin_deg, 1, "°")
        )?;
        writeln!(
            f,
            "  phase crossover  {} ({})",
            opt(self.phase_crossover_rad_s, 2, "rad/s"),
            opt(self.phase_crossover_hz, 3, "Hz")
        )?;
        writeln!(
            f,
            "  gain margin      {}",
            opt(self.gain_margin_db, 2, "dB")
        )?;
        if self.stable {
            writeln!(f, "  closed loop      stable")
        } else {
            writeln!(
                f,
                "  closed loop      UNSTABLE: {} poles in the right half-plane",
                self.unstable_poles
            )
        }
    }
}

impl fmt::Display for MarginsReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "loop margins (docs/control.md §6): kp = {} A/m, ki = {} A/(m·s), filter {} Hz, delay {} ms",
            self.kp,
            self.ki,
            self.filter_hz,
            self.delay_s * 1e3
        )?;
        writeln!(f, "unit slope, g = 1:")?;
        write!(f, "{}", self.nominal)?;
        writeln!(
            f,
            "steepest slope of [model], g = {:.3}:",
            self.steepest.slope
        )?;
        write!(f, "{}", self.steepest)?;
        writeln!(
            f,
            "flattest nonzero slope of [model], g = {:.3}:",
            self.flattest.slope
        )?;
        write!(f, "{}", self.flattest)?;
        let show = |v: Option<f64>, d: usize, u: &str| opt(v, d, u);
        writeln!(
            f,
            "worst over {} slopes g = {:.3}..{:.3}: phase margin {} at g = {:.3}, gain margin {} at g = {:.3}; {}",
            self.sweep.slopes,
            self.sweep.slope_min,
            self.sweep.slope_max,
            show(self.sweep.phase_margin_deg, 1, "°"),
            self.sweep.phase_margin_slope,
            show(self.sweep.gain_margin_db, 2, "dB"),
            self.sweep.gain_margin_slope,
            if self.sweep.stable() { "stable at every slope" } else { "UNSTABLE" }
        )?;
        for w in &self.warnings {
            writeln!(f, "warning: {w}")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slope_range_of_the_default_table() {
        let h = KpHysteresis::from_config(&crate::config::ModelConfig::default());
        let (flat, steep) = slope_range(&h);
        assert!((steep - 3.47).abs() < 1e-12);
        assert!((flat - 1.0).abs() < 1e-12, "{flat}");
    }

    #[test]
    fn a_pure_gain_loop_has_the_textbook_margins() {
        // A pure P loop (ki = 0, DC loop gain 2.5): the
        // phase at crossover is arg(G F) there, measured independently here.
        let cfg = Config::default();
        let lm = LoopModel::from_config(&cfg).with_gains(3.0e4, 0.0);
        let m = lm.margins(1.0);
        let wc = m.crossover_rad_s.unwrap();
        let (re, im) = lm.plant_and_filter(wc);
        assert!((3.0e4 * re.hypot(im) - 1.0).abs() < 1e-9);
        // arg(G F) of this loop lies in (−180°, 0°) at its crossover, so atan2's
        // principal value is the unwrapped phase there.
        let expect = 180.0 + im.atan2(re).to_degrees();
        assert!((m.phase_margin_deg.unwrap() - expect).abs() < 1e-6);
        assert!(m.stable && m.unstable_poles == 0);
    }
}
