//! Inversion-free feedforward (docs/control.md §3, seed §2.3):
//!
//! ```text
//! u̇ = K (y*_H − H(u)),   y*_H = x*/κ,   u ∈ [0, u_max]
//! ```
//!
//! discretized by backward Euler, `u_{k+1} = u_k + Ts·K·(y*_H − H(u_{k+1}))`, where H
//! is evaluated on the committed memory of step k. The residual
//! `r(u) = u − u_k − Ts·K·(y*_H − H(u))` is strictly increasing (slope 1 + Ts·K·∂H/∂u
//! ≥ 1) and piecewise linear, so a safeguarded Newton iteration on its one-sided
//! slopes finds the exact root in a few steps; the operator states are committed
//! only at the solution. Stable and free of oscillation for any local slope.

use crate::model::KpHysteresis;

/// Iterations of the safeguarded Newton solve; piecewise-linear, so a few suffice.
const MAX_ITERATIONS: usize = 64;

/// The solve stops when the residual is below this, A.
const RESIDUAL_TOLERANCE: f64 = 1e-13;

#[derive(Debug, Clone, PartialEq)]
pub struct Feedforward {
    model: KpHysteresis,
    /// K·Ts, the integrator gain per sample.
    k_ts: f64,
    /// κ, m/A-eq.
    dc_gain: f64,
    u_max: f64,
    u: f64,
    h: f64,
}

impl Feedforward {
    pub fn new(model: KpHysteresis, k: f64, ts: f64, dc_gain: f64, u_max: f64) -> Self {
        let h = model.output();
        Self {
            model,
            k_ts: k * ts,
            dc_gain,
            u_max,
            u: 0.0,
            h,
        }
    }

    /// The feedforward command u, A.
    pub fn output(&self) -> f64 {
        self.u
    }

    /// The model's output H(u) at the committed state, A-eq.
    pub fn model_output(&self) -> f64 {
        self.h
    }

    pub fn model(&self) -> &KpHysteresis {
        &self.model
    }

    /// Replace the model's weights γ (an adapted set, docs/control.md §9), keeping its
    /// memory and the integrator's command u: the next step continues from u with the new
    /// H. Never allocates; refused, changing nothing, if `gamma` does not fit the model.
    pub fn set_weights(&mut self, gamma: &[f64]) -> Result<(), crate::model::kp::WeightError> {
        self.model.set_weights(gamma)?;
        self.h = self.model.output();
        Ok(())
    }

    /// κ, m/A-eq.
    pub fn dc_gain(&self) -> f64 {
        self.dc_gain
    }

    /// Back to rest: u = 0, every model operator retracted.
    pub fn reset(&mut self) {
        self.model.reset();
        self.u = 0.0;
        self.h = self.model.output();
    }

    /// Bumpless entry: start the integrator at `u` (the command being applied), moving
    /// the model's memory there as the actuator's was.
    pub fn reseed(&mut self, u: f64) {
        self.u = u.clamp(0.0, self.u_max);
        self.h = self.model.update(self.u);
    }

    /// Run the integrator on a constant reference until it rests (at most
    /// `max_steps`): used at a mode change so the feedforward enters at its steady value
    /// instead of sweeping through its fast transient in the loop.
    pub fn settle(&mut self, x_ref: f64, max_steps: usize) -> f64 {
        for _ in 0..max_steps {
            let before = self.u;
            if (self.step(x_ref) - before).abs() < 1e-12 {
                break;
            }
        }
        self.u
    }

    /// One step toward the position reference `x_ref` (m); returns u, A.
    #[inline]
    pub fn step(&mut self, x_ref: f64) -> f64 {
        self.advance(x_ref).0
    }

    /// [`Self::step`], and the Newton iterations its solve took.
    #[inline]
    fn advance(&mut self, x_ref: f64) -> (f64, usize) {
        let target = x_ref / self.dc_gain;
        let (u, iterations) = self.solve(target);
        self.u = u;
        self.h = self.model.update(u);
        (u, iterations)
    }

    /// The backward-Euler root on [0, u_max], from the committed state, and the
    /// iterations it took; never commits.
    fn solve(&self, target: f64) -> (f64, usize) {
        let uk = self.u;
        let c = self.k_ts;
        let model = &self.model;
        let residual = |u: f64, up: bool| {
            let (h, g) = model.evaluate_with_slope(u, up);
            (u - uk - c * (target - h), 1.0 + c * g)
        };
        let (mut lo, mut hi) = (0.0, self.u_max);
        let (mut lo_known, mut hi_known) = (false, false);
        let mut u = uk.clamp(lo, hi);
        // Try the present point first with the slope toward the target.
        let mut up = target > self.h;
        let mut iterations = 0;
        for _ in 0..MAX_ITERATIONS {
            iterations += 1;
            let (r, slope) = residual(u, up);
            if r.abs() <= RESIDUAL_TOLERANCE {
                return (u, iterations);
            }
            let root_above = r < 0.0;
            if root_above {
                lo = u;
                lo_known = true;
            } else {
                hi = u;
                hi_known = true;
            }
            if root_above != up {
                // The slope was taken on the wrong side of u: take the other one.
                up = root_above;
                continue;
            }
            if hi - lo <= RESIDUAL_TOLERANCE {
                break;
            }
            let newton = u - r / slope;
            u = if newton > lo && newton < hi {
                newton
            } else if newton <= lo && !lo_known {
                lo // the root may be the lower limit: test it
            } else if newton >= hi && !hi_known {
                hi
            } else {
                0.5 * (lo + hi)
            };
        }
        // At a bound the residual keeps its sign: the integrator saturates there.
        (u.clamp(0.0, self.u_max), iterations)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::model::KpOperator;

    const TS: f64 = 5e-4;

    fn seed_ff() -> Feedforward {
        Feedforward::new(
            KpHysteresis::from_config(&ModelConfig::default()),
            2000.0,
            TS,
            8.378e-5,
            5.0,
        )
    }

    #[test]
    fn converges_to_the_inverse_on_constant_references() {
        for &x in &[50e-6, 120e-6, 200e-6, 300e-6, 400e-6] {
            let mut ff = seed_ff();
            for _ in 0..4000 {
                ff.step(x);
            }
            let target = x / 8.378e-5;
            let err = (target - ff.model_output()).abs();
            assert!(err < 1e-9, "x={x}: |y*_H − H(u)| = {err}");
            assert!((0.0..=5.0).contains(&ff.output()));
        }
    }

    #[test]
    fn stays_in_range_when_the_reference_is_unreachable() {
        let mut ff = seed_ff();
        for _ in 0..2000 {
            assert!((0.0..=5.0).contains(&ff.step(1e-3)));
        }
        assert_eq!(ff.output(), 5.0);
        for _ in 0..2000 {
            assert!((0.0..=5.0).contains(&ff.step(-1e-3)));
        }
        assert_eq!(ff.output(), 0.0);
    }

    #[test]
    fn no_oscillation_for_steep_slopes() {
        // One flank of slope 50 A-eq/A: forward Euler would diverge (K·Ts·50 = 50 ≫ 2).
        for slope in [1.0, 5.0, 20.0, 50.0] {
            let op = KpOperator::from_crossings(2.0, 1.0, slope, 2.5 / slope);
            let model = KpHysteresis::new(vec![op]);
            let mut ff = Feedforward::new(model, 2000.0, TS, 1.0, 5.0);
            let target = 0.7 * ff.model().max_output();
            let mut prev_err = f64::INFINITY;
            for _ in 0..400 {
                ff.step(target);
                let err = target - ff.model_output();
                assert!(err >= -1e-12, "slope {slope}: overshoot {err}");
                assert!(err <= prev_err + 1e-12, "slope {slope}: not monotone");
                prev_err = err;
            }
            assert!(prev_err < 1e-9, "slope {slope}: {prev_err}");
        }
    }

    #[test]
    fn walks_across_a_play_slot_and_back() {
        let mut ff = seed_ff();
        for _ in 0..4000 {
            ff.step(300e-6);
        }
        let up = ff.output();
        for _ in 0..4000 {
            ff.step(150e-6);
        }
        let down = ff.output();
        assert!(down < up);
        assert!((150e-6 / 8.378e-5 - ff.model_output()).abs() < 1e-9);
    }

    /// Worst Newton iterations over 10 s of a 5 Hz sine at K·Ts = `k_ts`.
    fn worst_iterations(k_ts: f64) -> usize {
        let model = KpHysteresis::from_config(&ModelConfig::default());
        let mut ff = Feedforward::new(model, k_ts / TS, TS, 8.378e-5, 5.0);
        (0..20_000)
            .map(|k| {
                let t = k as f64 * TS;
                ff.advance(2e-4 + 1.5e-4 * (2.0 * std::f64::consts::PI * 5.0 * t).sin())
                    .1
            })
            .max()
            .unwrap()
    }

    #[test]
    fn the_solve_stays_short_up_to_the_ff_gain_bound() {
        // control.ff_gain ≤ 10 × rate_hz, K·Ts ≤ 10: a few iterations per cycle. Far
        // beyond it the residual's rounding (≈ K·Ts·5 A·1e-16) nears the tolerance and
        // the solve runs toward its iteration cap every cycle.
        let at_bound = worst_iterations(crate::config::FF_GAIN_TS_MAX);
        assert!(at_bound <= 10, "{at_bound}");
        let far_beyond = worst_iterations(1e4);
        assert!(far_beyond > 3 * at_bound, "{far_beyond} vs {at_bound}");
    }

    #[test]
    fn a_candidate_evaluation_never_moves_the_committed_memory() {
        let mut ff = seed_ff();
        for _ in 0..100 {
            ff.step(250e-6);
        }
        let states = ff.model().states().to_vec();
        let _ = ff.solve(1.0);
        let _ = ff.solve(4.9);
        assert_eq!(ff.model().states(), &states[..]);
    }
}
