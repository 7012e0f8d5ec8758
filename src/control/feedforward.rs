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

/// Time constant with which a swapped-in model takes over the feedforward's target,
/// s (docs/control.md §3, "A model swap").
pub const MODEL_TRANSFER_TIME_CONSTANT_S: f64 = 1.0;

/// Turning points of the input history kept for a model swap ([`Feedforward::follow`]);
/// beyond this the oldest pair is forgotten.
pub const TURNING_POINTS_MAX: usize = 64;

#[derive(Debug, PartialEq)]
pub struct Feedforward {
    model: KpHysteresis,
    /// K·Ts, the integrator gain per sample.
    k_ts: f64,
    /// κ, m/A-eq.
    dc_gain: f64,
    u_max: f64,
    u: f64,
    h: f64,
    /// The alternating extrema of the committed input since rest that are not wiped
    /// out (docs/control.md §3, "A model swap"): with the present input they determine
    /// the memory of any KP model driven by it. Capacity [`TURNING_POINTS_MAX`],
    /// allocated in `new`.
    turns: Vec<f64>,
    /// Whether the input last moved up (at rest: it came up from below).
    rising: bool,
    /// Offset on the target y*_H after a model swap, A-eq: it makes the swapped-in
    /// model start at rest on the command in force, and fades with
    /// [`MODEL_TRANSFER_TIME_CONSTANT_S`] (factor `transfer_decay` per step).
    transfer: f64,
    transfer_decay: f64,
}

impl Clone for Feedforward {
    /// A clone keeps the turning-point capacity, so it never allocates per cycle either.
    fn clone(&self) -> Self {
        let mut turns = Vec::with_capacity(TURNING_POINTS_MAX);
        turns.extend_from_slice(&self.turns);
        Self {
            model: self.model.clone(),
            k_ts: self.k_ts,
            dc_gain: self.dc_gain,
            u_max: self.u_max,
            u: self.u,
            h: self.h,
            turns,
            rising: self.rising,
            transfer: self.transfer,
            transfer_decay: self.transfer_decay,
        }
    }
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
            turns: Vec::with_capacity(TURNING_POINTS_MAX),
            rising: true,
            transfer: 0.0,
            transfer_decay: (-ts / MODEL_TRANSFER_TIME_CONSTANT_S).exp(),
        }
    }

    /// Commit the input `u`: the model's memory moves there, the turning points follow
    /// (a new extremum pushed, the pairs it dominates wiped out). Never allocates.
    fn commit(&mut self, u: f64) {
        let prev = self.u;
        if u != prev {
            let up = u > prev;
            if up != self.rising {
                if self.turns.len() == TURNING_POINTS_MAX {
                    self.turns.drain(..2);
                }
                self.turns.push(prev);
                self.rising = up;
            }
            while let [.., outer, _] = self.turns[..] {
                if (up && u >= outer) || (!up && u <= outer) {
                    self.turns.truncate(self.turns.len() - 2);
                } else {
                    break;
                }
            }
        }
        self.u = u;
        self.h = self.model.update(u);
    }

    /// Take over from `old` (the feedforward this one replaces, docs/control.md §3) for
    /// the position target `x_ref` (m) in force: this model's memory is brought to where
    /// `old`'s input history leaves it — replaying the history's turning points from
    /// rest, then the present input — the integrator starts at `old`'s command, and the
    /// target is offset so that this is at rest there; the offset then fades. The command
    /// is continuous. Never allocates.
    pub fn take_over(&mut self, old: &Feedforward, x_ref: f64) {
        self.follow(old);
        let t = x_ref / self.dc_gain;
        self.transfer = if t.is_finite() { self.h - t } else { 0.0 };
    }

    /// The memory part of [`Self::take_over`], without the target offset.
    pub fn follow(&mut self, old: &Feedforward) {
        self.model.reset();
        for &t in &old.turns {
            self.model.update(t);
        }
        self.u = old.u.clamp(0.0, self.u_max);
        self.h = self.model.update(self.u);
        self.turns.clear();
        let keep = old.turns.len().min(TURNING_POINTS_MAX);
        self.turns
            .extend_from_slice(&old.turns[old.turns.len() - keep..]);
        self.rising = old.rising;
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
        self.h = self.model.set_weights(gamma)?;
        Ok(())
    }

    /// [`Self::set_weights`] for a set already checked (only its length is checked).
    pub fn set_checked_weights(
        &mut self,
        weights: crate::model::kp::CheckedWeights,
    ) -> Result<(), crate::model::kp::WeightError> {
        self.h = self.model.set_checked_weights(weights)?;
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
        self.turns.clear();
        self.rising = true;
        self.transfer = 0.0;
    }

    /// Bumpless entry: start the integrator at `u` (the command being applied), moving
    /// the model's memory there as the actuator's was.
    pub fn reseed(&mut self, u: f64) {
        self.transfer = 0.0;
        self.commit(u.clamp(0.0, self.u_max));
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
        let target = x_ref / self.dc_gain + self.transfer;
        self.transfer *= self.transfer_decay;
        let (u, iterations) = self.solve(target);
        self.commit(u);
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
    fn a_follower_has_the_memory_the_history_gave_the_old_model() {
        // Drive a feedforward through nested minor loops; a second one of the same
        // model that follows it from rest ends with the same operator states, and so
        // does one of another model compared with that model driven along the input.
        let mut old = seed_ff();
        let other = crate::config::ModelConfig {
            alpha: vec![1.5, 2.9, 3.6],
            beta: vec![0.5, 1.6, 2.2],
            ..Default::default()
        };
        let mut driven = Feedforward::new(KpHysteresis::from_config(&other), 2000.0, TS, 9e-5, 5.0);
        for k in 0..6000 {
            let t = k as f64 * TS;
            let x = 2e-4
                + 1.2e-4 * (2.0 * std::f64::consts::PI * 1.0 * t).sin() * (1.0 - t / 4.0).max(0.2)
                + 2e-5 * (2.0 * std::f64::consts::PI * 7.0 * t).sin();
            let u = old.step(x);
            driven.reseed(u);
        }
        assert!(old.turns.len() >= 2, "{:?}", old.turns);
        let mut same = seed_ff();
        same.follow(&old);
        assert_eq!(same.model().states(), old.model().states());
        assert_eq!(same.output(), old.output());
        let mut new = Feedforward::new(KpHysteresis::from_config(&other), 2000.0, TS, 9e-5, 5.0);
        new.follow(&old);
        for (a, b) in new.model().states().iter().zip(driven.model().states()) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        // A plain reseed at the same current does not get there: the history matters.
        let mut reseeded =
            Feedforward::new(KpHysteresis::from_config(&other), 2000.0, TS, 9e-5, 5.0);
        reseeded.reseed(old.output());
        assert_ne!(reseeded.model().states(), driven.model().states());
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
