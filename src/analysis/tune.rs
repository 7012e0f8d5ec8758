//! PI gains for target margins on the loop L(s) = g·C(s)·G(s)·F(s) of [`super::margins`].
//!
//! The PI C(s) = Kp (1 + ωi/s) (docs/control.md §4) is parametrized by its crossover ωc at a
//! reference slope g_ref (the model's steepest slope, where the phase margin is
//! smallest; 1 for a `nominal` tuning) and the ratio ρ = ωi/ωc of its integral
//! corner to that crossover: Kp = 1 / (g_ref·√(1 + ρ²)·|G(jωc) F(jωc)|),
//! Ki = ρ·ωc·Kp, so that g_ref·|L(jωc)| = 1. With ρ fixed the phase margin falls
//! monotonically as ωc rises, and the search finds the largest ωc whose worst margins
//! meet the targets, with a stable closed loop — by default (`robust`) at every slope
//! the model can take, from the configured model's flattest nonzero slope to its
//! steepest ([`super::margins::slope_range`]); `nominal` at g = 1 only.
//! A robust result is checked again on a denser set of slopes than the search used
//! ([`VERIFY_SLOPES`]); gains that fail it are never returned.
//!
//! ρ keeps the PI's shape: by default it is taken from the configured gains,
//! ρ = (ki/kp)/ωc(configured, at g_ref). Without the ratio the problem would be
//! degenerate (maximum crossover at ρ → 0, a pure P controller).

use std::fmt;

use super::margins::{slope_range, slope_sweep, LoopModel, Margins, WorstCase};
use crate::config::Config;
use crate::model::KpHysteresis;

/// Slopes examined across the range in the robust search (log-spaced, ends included).
const ROBUST_SLOPES: usize = 24;
/// Slopes of the final check of a robust result (log-spaced, ends and g = 1 included).
pub const VERIFY_SLOPES: usize = 193;
/// The robust result is backed off by this factor of its crossover until the final
/// check passes, at most [`BACKOFF_STEPS`] times.
const BACKOFF: f64 = 0.998;
const BACKOFF_STEPS: usize = 200;
/// Crossover candidates of the coarse scan (log-spaced).
const SCAN_POINTS: usize = 240;

/// What to tune for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TuneTarget {
    /// Required phase margin, degrees.
    pub phase_margin_deg: f64,
    /// Required gain margin, dB.
    pub gain_margin_db: f64,
    /// ωi/ωc; `None` = from the configured gains.
    pub integral_ratio: Option<f64>,
    /// Meet the margins at every slope of the configured model (the default of
    /// `msmctl tune`); `false`: at g = 1 only.
    pub robust: bool,
}

impl TuneTarget {
    /// What `msmctl tune` aims for without options, and `msmctl commission --tune`:
    /// 60°, 6 dB at every slope of the model, ωi/ωc from the configured gains.
    pub const DEFAULT: TuneTarget = TuneTarget {
        phase_margin_deg: 60.0,
        gain_margin_db: 6.0,
        integral_ratio: None,
        robust: true,
    };
}

/// The tuned gains and what they achieve.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Tuning {
    pub kp: f64,
    pub ki: f64,
    /// ωi/ωc used.
    pub integral_ratio: f64,
    /// The slope g_ref the crossover was placed at, and that crossover, rad/s.
    pub reference_slope: f64,
    pub reference_crossover_rad_s: f64,
    /// Margins at g = 1.
    pub nominal: Margins,
    /// Slopes the margins were required at (g = 1 alone unless robust).
    pub slopes: Vec<f64>,
    /// The worst phase margin over `slopes`, degrees, and its slope.
    pub worst_phase_margin_deg: Option<f64>,
    pub worst_phase_margin_slope: f64,
    /// The worst gain margin over `slopes`, dB, and its slope.
    pub worst_gain_margin_db: Option<f64>,
    pub worst_gain_margin_slope: f64,
    pub target_phase_margin_deg: f64,
    pub target_gain_margin_db: f64,
    pub robust: bool,
    /// The margins over the configured model's whole slope range (the final check of
    /// a robust tuning; for a nominal one what it gives away at the other slopes).
    pub slope_range: WorstCase,
}

#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum TuneError {
    #[error("{0}")]
    BadTarget(String),
    #[error("no crossover between {lo:.3} and {hi:.1} rad/s meets a phase margin of {pm}° and a gain margin of {gm} dB")]
    Infeasible { lo: f64, hi: f64, pm: f64, gm: f64 },
}

/// Gains of the PI for crossover `wc` at slope `g_ref` and ratio `rho`.
pub fn gains_for(lm: &LoopModel, wc: f64, rho: f64, g_ref: f64) -> (f64, f64) {
    let (re, im) = lm.plant_and_filter(wc);
    let kp = 1.0 / (g_ref * (1.0 + rho * rho).sqrt() * re.hypot(im));
    (kp, rho * wc * kp)
}

struct Evaluation {
    kp: f64,
    ki: f64,
    nominal: Margins,
    worst: WorstCase,
    ok: bool,
}

fn evaluate(
    lm: &LoopModel,
    wc: f64,
    rho: f64,
    g_ref: f64,
    slopes: &[f64],
    target: &TuneTarget,
) -> Evaluation {
    let (kp, ki) = gains_for(lm, wc, rho, g_ref);
    let grid = lm.with_gains(kp, ki).sample();
    let nominal = grid.margins(1.0);
    let mut worst = WorstCase::over(&grid, slopes);
    worst.add(1.0, &nominal);
    // A loop without any gain crossover at g = 1 is not a design.
    let ok = worst.meets(target.phase_margin_deg, target.gain_margin_db)
        && nominal.meets(target.phase_margin_deg, target.gain_margin_db)
        && nominal.crossover_rad_s.is_some();
    Evaluation {
        kp,
        ki,
        nominal,
        worst,
        ok,
    }
}

/// Tune the configured loop (`[control]` filter, `[model]` plant, delay and KP slopes).
pub fn tune(cfg: &Config, target: &TuneTarget) -> Result<Tuning, TuneError> {
    if !(target.phase_margin_deg.is_finite() && (0.0..180.0).contains(&target.phase_margin_deg)) {
        return Err(TuneError::BadTarget(format!(
            "phase margin {}° must be in [0, 180)",
            target.phase_margin_deg
        )));
    }
    if !(target.gain_margin_db.is_finite() && target.gain_margin_db >= 0.0) {
        return Err(TuneError::BadTarget(format!(
            "gain margin {} dB must be a non-negative number",
            target.gain_margin_db
        )));
    }
    let lm = LoopModel::from_config(cfg);
    let (flat, steep) = slope_range(&KpHysteresis::from_config(&cfg.model));
    if target.robust && (flat <= 0.0 || steep <= 0.0) {
        return Err(TuneError::BadTarget(
            "the configured [model] has no nonzero slope to be robust over".into(),
        ));
    }
    let g_ref = if target.robust { steep } else { 1.0 };
    let rho = match target.integral_ratio {
        Some(r) if r.is_finite() && r >= 0.0 => r,
        Some(r) => {
            return Err(TuneError::BadTarget(format!(
                "integral ratio {r} must be a non-negative number"
            )))
        }
        None => {
            let wc = lm.margins(g_ref).crossover_rad_s;
            match wc {
                Some(wc) if cfg.control.kp > 0.0 => cfg.control.ki / cfg.control.kp / wc,
                _ => {
                    return Err(TuneError::BadTarget(
                        "the configured gains have no crossover (kp = 0?): give the integral ratio ωi/ωc explicitly".into(),
                    ))
                }
            }
        }
    };
    let slopes: Vec<f64> = if target.robust {
        slope_sweep(flat, steep, ROBUST_SLOPES)
    } else {
        vec![1.0]
    };
    // The whole slope range, denser than the search, g = 1 included.
    let mut range = if flat > 0.0 && steep > 0.0 {
        slope_sweep(flat, steep, VERIFY_SLOPES)
    } else {
        vec![1.0]
    };
    range.push(1.0);
    let lo = 1e-2_f64;
    let hi = lm.omega_max / 2.0;
    let infeasible = TuneError::Infeasible {
        lo,
        hi,
        pm: target.phase_margin_deg,
        gm: target.gain_margin_db,
    };
    let at = |i: usize| lo * (hi / lo).powf(i as f64 / (SCAN_POINTS - 1) as f64);
    let best = (0..SCAN_POINTS)
        .rev()
        .find(|&i| evaluate(&lm, at(i), rho, g_ref, &slopes, target).ok)
        .ok_or(infeasible.clone())?;
    let (mut good, mut bad) = (at(best), at((best + 1).min(SCAN_POINTS - 1)));
    if best + 1 < SCAN_POINTS {
        for _ in 0..50 {
            let mid = (good * bad).sqrt();
            if evaluate(&lm, mid, rho, g_ref, &slopes, target).ok {
                good = mid;
            } else {
                bad = mid;
            }
        }
    }
    // The final check over the whole range: a robust result must pass it (backed off
    // where a slope between the search's dips lower); a nominal one reports it.
    let mut e = evaluate(&lm, good, rho, g_ref, &range, target);
    if target.robust {
        let mut steps = 0;
        while !e.ok {
            steps += 1;
            if steps > BACKOFF_STEPS {
                return Err(infeasible);
            }
            good *= BACKOFF;
            e = evaluate(&lm, good, rho, g_ref, &range, target);
        }
    }
    let (worst_pm, worst_gm) = if target.robust {
        (
            (e.worst.phase_margin_deg, e.worst.phase_margin_slope),
            (e.worst.gain_margin_db, e.worst.gain_margin_slope),
        )
    } else {
        (
            (e.nominal.phase_margin_deg, 1.0),
            (e.nominal.gain_margin_db, 1.0),
        )
    };
    Ok(Tuning {
        kp: e.kp,
        ki: e.ki,
        integral_ratio: rho,
        reference_slope: g_ref,
        reference_crossover_rad_s: good,
        nominal: e.nominal,
        slopes: if target.robust { range } else { slopes },
        worst_phase_margin_deg: worst_pm.0,
        worst_phase_margin_slope: worst_pm.1,
        worst_gain_margin_db: worst_gm.0,
        worst_gain_margin_slope: worst_gm.1,
        target_phase_margin_deg: target.phase_margin_deg,
        target_gain_margin_db: target.gain_margin_db,
        robust: target.robust,
        slope_range: e.worst,
    })
}

impl Tuning {
    /// The `[control]` lines to paste into the config (docs/config.md).
    pub fn toml(&self) -> String {
        format!("[control]\nkp = {:.6e}\nki = {:.6e}\n", self.kp, self.ki)
    }
}

impl Tuning {
    /// The gains meet the targets at every slope of the configured model.
    pub fn robust_ok(&self) -> bool {
        self.slope_range
            .meets(self.target_phase_margin_deg, self.target_gain_margin_db)
    }
}

impl fmt::Display for Tuning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let r = &self.slope_range;
        writeln!(
            f,
            "PI tuned for phase margin ≥ {}°, gain margin ≥ {} dB {} (ωi/ωc = {:.4})",
            self.target_phase_margin_deg,
            self.target_gain_margin_db,
            if self.robust {
                format!(
                    "at every slope g = {:.3}..{:.3} of [model] (checked at {} slopes)",
                    r.slope_min, r.slope_max, r.slopes
                )
            } else {
                "at g = 1 only (--nominal)".to_string()
            },
            self.integral_ratio
        )?;
        writeln!(f, "  kp = {:.1} A/m, ki = {:.1} A/(m·s)", self.kp, self.ki)?;
        writeln!(
            f,
            "  crossover {:.2} rad/s ({:.3} Hz) at g = {:.3}",
            self.reference_crossover_rad_s,
            self.reference_crossover_rad_s / (2.0 * std::f64::consts::PI),
            self.reference_slope
        )?;
        writeln!(f, "g = 1:")?;
        write!(f, "{}", self.nominal)?;
        let show =
            |v: Option<f64>, u: &str| v.map_or("none (∞)".to_string(), |x| format!("{x:.2} {u}"));
        writeln!(
            f,
            "over slopes g = {:.3}..{:.3}: worst phase margin {} at g = {:.3}, worst gain margin {} at g = {:.3}{}",
            r.slope_min,
            r.slope_max,
            show(r.phase_margin_deg, "°"),
            r.phase_margin_slope,
            show(r.gain_margin_db, "dB"),
            r.gain_margin_slope,
            if r.stable() { "" } else { "; UNSTABLE at some slopes" }
        )?;
        if !self.robust && !self.robust_ok() {
            writeln!(
                f,
                "warning: these gains meet the targets at g = 1 only; the model's other slopes get {} and {} (without --nominal, tune meets them at every slope)",
                show(r.phase_margin_deg, "°"),
                show(r.gain_margin_db, "dB")
            )?;
        }
        write!(f, "{}", self.toml())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gains_for_put_the_crossover_where_asked() {
        let lm = LoopModel::from_config(&Config::default());
        for wc in [10.0, 31.4, 100.0] {
            let (kp, ki) = gains_for(&lm, wc, 0.8, 1.0);
            let (re, im) = lm.with_gains(kp, ki).response(wc);
            assert!((re.hypot(im) - 1.0).abs() < 1e-12);
            assert!((ki / kp / wc - 0.8).abs() < 1e-12);
        }
    }

    #[test]
    fn bad_targets_are_refused_by_name() {
        let cfg = Config::default();
        let t = TuneTarget {
            phase_margin_deg: f64::NAN,
            gain_margin_db: 6.0,
            integral_ratio: None,
            robust: false,
        };
        assert!(tune(&cfg, &t)
            .unwrap_err()
            .to_string()
            .contains("phase margin"));
        let t = TuneTarget {
            phase_margin_deg: 60.0,
            gain_margin_db: -1.0,
            ..t
        };
        assert!(tune(&cfg, &t)
            .unwrap_err()
            .to_string()
            .contains("gain margin"));
    }
}
