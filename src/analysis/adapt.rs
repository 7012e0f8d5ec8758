//! Online adaptation of the KP weights (docs/control.md §9): a windowed least-squares
//! estimator that runs beside the control loop, on a thread of lower priority. The
//! control thread only hands it (applied current, measured position) pairs.
//!
//! Each operator's output φ_n = p_n + m_n (docs/control.md §2), driven by the applied
//! current from the model's own memory, is passed through the known plant G (§1, its DC
//! gain set to `[model] dc_gain` as the feedforward assumes) to give a regressor ψ_n; the
//! position is then linear in the weights, x ≈ Σ γ_n ψ_n. Samples are averaged into rows of
//! `decimation` samples and the newest `window_rows` rows are kept. An update
//!
//! 1. does nothing while the weights in force predict the window at the noise floor;
//! 2. frees only the operators the fit part of the window excited (their ψ moved by at
//!    least `excitation_share` of a full swing), holding the others;
//! 3. solves the least squares on the older part of the window, with a small ridge toward
//!    the weights in force, every weight boxed to [0, weight_max_factor·max γ⁰] and to a
//!    step of at most `max_step`·max(γ_n, mean γ⁰) from its present value;
//! 4. accepts the new set only if it predicts the newest `held_out_share` of the window —
//!    rows the solve never saw — strictly better than the set in force.
//!
//! [`Adaptation::push`] never allocates; [`Adaptation::update`] allocates its solve's
//! scratch (it runs off the control thread). [`Adaptation::write_weights_into`] swaps the
//! accepted weights into a model without allocating.

use super::nnls::NormalEquations;
use crate::config::ModelConfig;
use crate::model::kp::WeightError;
use crate::model::{KpHysteresis, Plant, PlantModel};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AdaptError {
    #[error("{what}: {why}")]
    BadInput { what: &'static str, why: String },
}

fn bad(what: &'static str, why: impl Into<String>) -> AdaptError {
    AdaptError::BadInput {
        what,
        why: why.into(),
    }
}

/// The estimator's rules (docs/control.md §9).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptOptions {
    /// Samples averaged into one row.
    pub decimation: usize,
    /// Rows kept: the window.
    pub window_rows: usize,
    /// Newest share of the window held out of the solve to judge it, (0, 1).
    pub held_out_share: f64,
    /// Rows that must arrive between two updates.
    pub min_new_rows: usize,
    /// Samples ignored at start and after a refused current, while the model's
    /// plant copies settle (50 ms at 2 kHz by default).
    pub settle_samples: usize,
    /// An operator is excited when its ψ moved by at least this share of its full swing
    /// κ·2m over the fit part of the window.
    pub excitation_share: f64,
    /// No update while the RMS error of the weights in force is at most this times the
    /// noise floor (the sensor's σ over √decimation).
    pub noise_floor_factor: f64,
    /// The sensor's σ, m; `None`: measured from the readings' second differences.
    pub noise_m: Option<f64>,
    /// Largest move of a weight per update, as a share of max(γ_n, mean γ⁰).
    pub max_step: f64,
    /// Every weight stays at most this times the largest initial weight.
    pub weight_max_factor: f64,
    /// Ridge toward the weights in force, relative to the mean diagonal of the normal
    /// equations.
    pub ridge: f64,
    /// Readings with |x| above this are refused as not a displacement, m.
    pub max_abs_position_m: f64,
    /// Currents with |u| above this are refused as not an applied current (the model's
    /// memory then settles again, as for a current that is not finite), A.
    pub max_abs_current_a: f64,
}

impl Default for AdaptOptions {
    fn default() -> Self {
        Self {
            decimation: 10,
            window_rows: 2000,
            held_out_share: 0.25,
            min_new_rows: 400,
            settle_samples: 100,
            excitation_share: 0.1,
            noise_floor_factor: 1.1,
            noise_m: None,
            max_step: 0.25,
            weight_max_factor: 4.0,
            ridge: 1e-3,
            max_abs_position_m: 0.01,
            max_abs_current_a: crate::config::CURRENT_LIMIT_A,
        }
    }
}

impl AdaptOptions {
    /// Whether the rules are usable; the error names the option.
    pub fn check(&self) -> Result<(), AdaptError> {
        if self.decimation == 0 || self.decimation > 100_000 {
            return Err(bad(
                "decimation",
                format!("{} must be 1..=100000", self.decimation),
            ));
        }
        if !(20..=1_000_000).contains(&self.window_rows) {
            return Err(bad(
                "window_rows",
                format!("{} must be 20..=1000000", self.window_rows),
            ));
        }
        if !(self.held_out_share > 0.0 && self.held_out_share < 1.0) {
            return Err(bad(
                "held_out_share",
                format!("{} must be inside (0, 1)", self.held_out_share),
            ));
        }
        if self.min_new_rows == 0 || self.min_new_rows > self.window_rows {
            return Err(bad(
                "min_new_rows",
                format!(
                    "{} must be 1..=window_rows ({})",
                    self.min_new_rows, self.window_rows
                ),
            ));
        }
        for (what, v, lo, hi) in [
            ("excitation_share", self.excitation_share, 0.0, 1.0),
            ("max_step", self.max_step, 0.0, 10.0),
        ] {
            if !(v.is_finite() && v > lo && v <= hi) {
                return Err(bad(what, format!("{v} must be in ({lo}, {hi}]")));
            }
        }
        if !(self.noise_floor_factor.is_finite() && self.noise_floor_factor >= 1.0) {
            return Err(bad(
                "noise_floor_factor",
                format!("{} must be finite and ≥ 1", self.noise_floor_factor),
            ));
        }
        if let Some(s) = self.noise_m {
            if !(s.is_finite() && s >= 0.0) {
                return Err(bad("noise_m", format!("{s} m must be finite and ≥ 0")));
            }
        }
        if !(self.weight_max_factor.is_finite() && self.weight_max_factor >= 1.0) {
            return Err(bad(
                "weight_max_factor",
                format!("{} must be finite and ≥ 1", self.weight_max_factor),
            ));
        }
        if !(self.ridge.is_finite() && self.ridge >= 0.0) {
            return Err(bad(
                "ridge",
                format!("{} must be finite and ≥ 0", self.ridge),
            ));
        }
        if !(self.max_abs_position_m.is_finite() && self.max_abs_position_m > 0.0) {
            return Err(bad(
                "max_abs_position_m",
                format!("{} m must be positive", self.max_abs_position_m),
            ));
        }
        if !(self.max_abs_current_a.is_finite() && self.max_abs_current_a > 0.0) {
            return Err(bad(
                "max_abs_current_a",
                format!("{} A must be positive", self.max_abs_current_a),
            ));
        }
        Ok(())
    }
}

/// What one [`Adaptation::update`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Outcome {
    /// A new weight set is in force: its RMS error on the held-out rows, `after`, is below
    /// that of the set it replaced, `before` (m).
    Accepted { before_m: f64, after_m: f64 },
    /// The candidate predicted the held-out rows no better; nothing changed.
    NotBetter { before_m: f64, after_m: f64 },
    /// Too few rows (in the window, or new since the last update).
    NotEnoughData,
    /// The weights in force predict the window at the noise floor: nothing to correct.
    AtNoiseFloor { rms_m: f64, floor_m: f64 },
    /// No operator moved enough in the fit part of the window.
    NothingExcited,
    /// The solve gave a number that is not finite; nothing changed.
    NonFinite,
}

/// The estimator's counters.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Counters {
    pub accepted: u64,
    pub not_better: u64,
    pub not_enough_data: u64,
    pub at_noise_floor: u64,
    pub nothing_excited: u64,
    pub non_finite: u64,
    /// Pairs refused: a current or position not finite, or |u| or |x| above its bound.
    pub bad_samples: u64,
    /// Pairs taken into rows.
    pub samples: u64,
}

/// The online weight estimator (module docs).
#[derive(Debug, Clone)]
pub struct Adaptation {
    opts: AdaptOptions,
    kp: KpHysteresis,
    plants: Vec<Plant>,
    /// Scale from the plant's output to the regressor: dc_gain / G(0).
    scale: f64,
    dc_gain: f64,
    n: usize,
    weights: Vec<f64>,
    initial: Vec<f64>,
    weight_max: f64,
    initial_mean: f64,
    // The row being accumulated.
    acc_psi: Vec<f64>,
    acc_x: f64,
    acc_d2: f64,
    acc_count: usize,
    // The window: row r's ψ at psi[r·n ..], its mean position and summed squared
    // second differences, a ring of `window_rows`.
    psi: Vec<f64>,
    x: Vec<f64>,
    d2: Vec<f64>,
    d2_count: Vec<f64>,
    head: usize,
    len: usize,
    new_rows: usize,
    settle: usize,
    prev: [f64; 2],
    prev_count: usize,
    counters: Counters,
    recent_rms_m: f64,
}

impl Adaptation {
    /// An estimator for model `h` (its operators, weights and present memory) behind the
    /// plant of `model` at `rate_hz`. The memory must be the actuator's: build it while
    /// the actuator is at rest (0 A since the last descent, `h` reset), not from the
    /// feedforward's model, whose memory follows the feedforward's own command rather
    /// than the applied current.
    pub fn new(
        h: &KpHysteresis,
        model: &ModelConfig,
        rate_hz: f64,
        opts: AdaptOptions,
    ) -> Result<Self, AdaptError> {
        opts.check()?;
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Err(bad("rate_hz", format!("{rate_hz} Hz must be positive")));
        }
        if h.is_empty() {
            return Err(bad("model", "has no operators"));
        }
        let n = h.len();
        let mut initial = vec![0.0; n];
        h.weights_into(&mut initial);
        if let Some(i) = crate::model::kp::first_bad_weight(&initial) {
            return Err(bad(
                "model",
                format!("weight γ[{i}] = {} is not ≥ 0", initial[i]),
            ));
        }
        let top = initial.iter().cloned().fold(0.0_f64, f64::max);
        if top <= 0.0 {
            return Err(bad("model", "every weight is zero"));
        }
        if !(model.dc_gain.is_finite() && model.dc_gain > 0.0) {
            return Err(bad(
                "model.dc_gain",
                format!("{} must be positive", model.dc_gain),
            ));
        }
        let pm = PlantModel::from_config(model);
        let g0 = pm.g.dc_gain();
        if !(g0.is_finite() && g0 > 0.0) {
            return Err(bad("model plant", format!("DC gain {g0} must be positive")));
        }
        let plant = pm.discretize(1.0 / rate_hz);
        let w = opts.window_rows;
        Ok(Self {
            opts,
            kp: h.clone(),
            plants: vec![plant; n],
            scale: model.dc_gain / g0,
            dc_gain: model.dc_gain,
            n,
            initial_mean: initial.iter().sum::<f64>() / n as f64,
            weight_max: opts.weight_max_factor * top,
            weights: initial.clone(),
            initial,
            acc_psi: vec![0.0; n],
            acc_x: 0.0,
            acc_d2: 0.0,
            acc_count: 0,
            psi: vec![0.0; w * n],
            x: vec![0.0; w],
            d2: vec![0.0; w],
            d2_count: vec![0.0; w],
            head: 0,
            len: 0,
            new_rows: 0,
            settle: opts.settle_samples,
            prev: [0.0; 2],
            prev_count: 0,
            counters: Counters::default(),
            recent_rms_m: f64::NAN,
        })
    }

    /// The weights in force, one per operator of the model.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// RMS error of the weights in force on the window at the last update, m (NaN before
    /// the first update that had data).
    pub fn recent_rms_m(&self) -> f64 {
        self.recent_rms_m
    }

    /// Rows in the window.
    pub fn rows(&self) -> usize {
        self.len
    }

    /// Write the weights in force into `h` (a model of the same operators, e.g. the
    /// feedforward's), keeping its memory; never allocates.
    pub fn write_weights_into(&self, h: &mut KpHysteresis) -> Result<(), WeightError> {
        h.set_weights(&self.weights).map(|_| ())
    }

    /// The model with the weights in force, at rest.
    pub fn hysteresis(&self) -> KpHysteresis {
        let mut h = self.kp.clone();
        h.reset();
        h.set_weights(&self.weights)
            .expect("the weights in force are finite and non-negative");
        h
    }

    /// Hand over one control cycle: the current applied in cycle k (A) and the position
    /// measured at the start of cycle k (m), before that current acted (docs/control.md
    /// §5). Never allocates.
    pub fn push(&mut self, current: f64, position: f64) {
        let position_ok = position.is_finite() && position.abs() <= self.opts.max_abs_position_m;
        let current_ok = current.is_finite() && current.abs() <= self.opts.max_abs_current_a;
        if !position_ok || !current_ok {
            self.counters.bad_samples += 1;
            // A lost reading breaks the row; an unknown current also breaks the model's
            // memory of the actuator, so its plant copies must settle again.
            self.acc_count = 0;
            self.prev_count = 0;
            if !current_ok {
                self.settle = self.opts.settle_samples;
                self.advance_model(None);
                return;
            }
            self.advance_model(Some(current));
            return;
        }
        if self.settle > 0 {
            self.settle -= 1;
        } else {
            self.accumulate(position);
        }
        self.advance_model(Some(current));
    }

    fn advance_model(&mut self, current: Option<f64>) {
        if let Some(u) = current {
            self.kp.update(u);
        }
        for ((p, o), s) in self
            .plants
            .iter_mut()
            .zip(self.kp.operators())
            .zip(self.kp.states())
        {
            p.advance(s + o.m);
        }
    }

    fn accumulate(&mut self, position: f64) {
        if self.acc_count == 0 {
            self.acc_psi.iter_mut().for_each(|v| *v = 0.0);
            self.acc_x = 0.0;
            self.acc_d2 = 0.0;
        }
        for (a, p) in self.acc_psi.iter_mut().zip(&self.plants) {
            *a += self.scale * p.output();
        }
        self.acc_x += position;
        if self.prev_count >= 2 {
            let d = position - 2.0 * self.prev[1] + self.prev[0];
            self.acc_d2 += d * d;
        }
        self.prev = [self.prev[1], position];
        self.prev_count = (self.prev_count + 1).min(2);
        self.acc_count += 1;
        self.counters.samples += 1;
        if self.acc_count == self.opts.decimation {
            let w = self.opts.window_rows;
            let slot = (self.head + self.len) % w;
            let k = self.acc_count as f64;
            for (dst, a) in self.psi[slot * self.n..(slot + 1) * self.n]
                .iter_mut()
                .zip(&self.acc_psi)
            {
                *dst = a / k;
            }
            self.x[slot] = self.acc_x / k;
            self.d2[slot] = self.acc_d2;
            self.d2_count[slot] = k;
            if self.len < w {
                self.len += 1;
            } else {
                self.head = (self.head + 1) % w;
            }
            self.new_rows += 1;
            self.acc_count = 0;
        }
    }

    /// Row `i` of the window, oldest first: (ψ, x).
    fn row(&self, i: usize) -> (&[f64], f64) {
        let slot = (self.head + i) % self.opts.window_rows;
        (&self.psi[slot * self.n..(slot + 1) * self.n], self.x[slot])
    }

    /// RMS prediction error of `weights` on rows `from .. to` of the window, m.
    fn rms(&self, weights: &[f64], from: usize, to: usize) -> f64 {
        let mut s = 0.0;
        for i in from..to {
            let (psi, x) = self.row(i);
            let e = psi.iter().zip(weights).map(|(a, g)| a * g).sum::<f64>() - x;
            s += e * e;
        }
        (s / (to - from).max(1) as f64).sqrt()
    }

    /// The held-out rows of the present window (its newest share), as (first row, rows):
    /// what an update judges its candidate on.
    fn split(&self) -> (usize, usize) {
        let held = ((self.len as f64 * self.opts.held_out_share).ceil() as usize).max(1);
        (self.len - held, held)
    }

    /// RMS error of `weights` on the held-out rows of the present window, m.
    pub fn held_out_rms(&self, weights: &[f64]) -> f64 {
        let (from, held) = self.split();
        self.rms(weights, from, from + held)
    }

    /// The sensor's σ over the window: the configured one, or measured as
    /// √(Σ d² / 6·count) from second differences d = x_k − 2x_{k−1} + x_{k−2} (white
    /// noise of σ gives E d² = 6σ²), m.
    pub fn noise_m(&self) -> f64 {
        if let Some(s) = self.opts.noise_m {
            return s;
        }
        let (mut s, mut c) = (0.0, 0.0);
        for i in 0..self.len {
            let slot = (self.head + i) % self.opts.window_rows;
            s += self.d2[slot];
            c += self.d2_count[slot];
        }
        if c > 0.0 {
            (s / (6.0 * c)).sqrt()
        } else {
            0.0
        }
    }

    /// Try one update (module docs); the weights change only on [`Outcome::Accepted`].
    pub fn update(&mut self) -> Outcome {
        let outcome = self.try_update();
        let c = &mut self.counters;
        match outcome {
            Outcome::Accepted { .. } => c.accepted += 1,
            Outcome::NotBetter { .. } => c.not_better += 1,
            Outcome::NotEnoughData => c.not_enough_data += 1,
            Outcome::AtNoiseFloor { .. } => c.at_noise_floor += 1,
            Outcome::NothingExcited => c.nothing_excited += 1,
            Outcome::NonFinite => c.non_finite += 1,
        }
        outcome
    }

    fn try_update(&mut self) -> Outcome {
        let min_rows = (self.opts.window_rows / 4).max(8);
        if self.len < min_rows || self.new_rows < self.opts.min_new_rows {
            return Outcome::NotEnoughData;
        }
        self.new_rows = 0;
        let rms = self.rms(&self.weights, 0, self.len);
        if !rms.is_finite() {
            return Outcome::NonFinite;
        }
        self.recent_rms_m = rms;
        let floor = self.noise_m() / (self.opts.decimation as f64).sqrt();
        if rms <= self.opts.noise_floor_factor * floor {
            return Outcome::AtNoiseFloor {
                rms_m: rms,
                floor_m: floor,
            };
        }
        let (fit_rows, _) = self.split();
        // Which operators moved: the range of ψ_n over the fit rows against a full swing.
        let mut lo = vec![f64::INFINITY; self.n];
        let mut hi = vec![f64::NEG_INFINITY; self.n];
        for i in 0..fit_rows {
            let (psi, _) = self.row(i);
            for ((l, h), &v) in lo.iter_mut().zip(hi.iter_mut()).zip(psi) {
                *l = l.min(v);
                *h = h.max(v);
            }
        }
        let free: Vec<usize> = (0..self.n)
            .filter(|&j| {
                let swing = self.dc_gain * 2.0 * self.kp.operators()[j].m;
                hi[j] - lo[j] >= self.opts.excitation_share * swing
            })
            .collect();
        if free.is_empty() {
            return Outcome::NothingExcited;
        }
        // Least squares in the free weights on the fit rows, the held ones subtracted.
        let mut ne = NormalEquations::new(free.len());
        let mut a = vec![0.0; free.len()];
        let mut is_free = vec![false; self.n];
        for &j in &free {
            is_free[j] = true;
        }
        for i in 0..fit_rows {
            let (psi, x) = self.row(i);
            let mut held = 0.0;
            for j in 0..self.n {
                if !is_free[j] {
                    held += self.weights[j] * psi[j];
                }
            }
            for (ak, &j) in a.iter_mut().zip(&free) {
                *ak = psi[j];
            }
            ne.add_row(&a, x - held, 1.0);
        }
        let ridge = self.opts.ridge * ne.diagonal_mean();
        let now: Vec<f64> = free.iter().map(|&j| self.weights[j]).collect();
        if ridge > 0.0 {
            for (k, &g) in now.iter().enumerate() {
                ne.add_ridge(k, ridge, g);
            }
        }
        let (mut box_lo, mut box_hi) = (
            Vec::with_capacity(free.len()),
            Vec::with_capacity(free.len()),
        );
        for &g in &now {
            let step = self.opts.max_step * g.max(self.initial_mean);
            box_lo.push((g - step).max(0.0));
            box_hi.push((g + step).min(self.weight_max));
        }
        let solved = ne.solve_bounded(&box_lo, &box_hi, &now, 500, 1e-12);
        if solved.iter().any(|g| !g.is_finite()) {
            return Outcome::NonFinite;
        }
        let mut candidate = self.weights.clone();
        for (k, &j) in free.iter().enumerate() {
            candidate[j] = solved[k].clamp(0.0, self.weight_max);
        }
        let before = self.held_out_rms(&self.weights);
        let after = self.held_out_rms(&candidate);
        if !(before.is_finite() && after.is_finite()) {
            return Outcome::NonFinite;
        }
        if after < before {
            self.weights = candidate;
            Outcome::Accepted {
                before_m: before,
                after_m: after,
            }
        } else {
            Outcome::NotBetter {
                before_m: before,
                after_m: after,
            }
        }
    }

    /// Back to the weights the estimator started from (the commissioned set): the window
    /// and the operators' memory are kept, the next update waits for `min_new_rows` new
    /// rows again.
    pub fn reset_weights(&mut self) {
        self.weights.copy_from_slice(&self.initial);
        self.new_rows = 0;
        self.recent_rms_m = f64::NAN;
    }

    /// The rules the estimator runs with.
    pub fn options(&self) -> &AdaptOptions {
        &self.opts
    }

    /// The weights the estimator started from.
    pub fn initial_weights(&self) -> &[f64] {
        &self.initial
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seed_estimator(opts: AdaptOptions) -> Adaptation {
        let m = ModelConfig::default();
        Adaptation::new(&KpHysteresis::from_config(&m), &m, 2000.0, opts).unwrap()
    }

    #[test]
    fn bad_options_name_what_is_wrong() {
        let m = ModelConfig::default();
        let h = KpHysteresis::from_config(&m);
        for (opts, what) in [
            (
                AdaptOptions {
                    decimation: 0,
                    ..Default::default()
                },
                "decimation",
            ),
            (
                AdaptOptions {
                    held_out_share: 1.0,
                    ..Default::default()
                },
                "held_out_share",
            ),
            (
                AdaptOptions {
                    max_step: f64::NAN,
                    ..Default::default()
                },
                "max_step",
            ),
            (
                AdaptOptions {
                    noise_m: Some(-1.0),
                    ..Default::default()
                },
                "noise_m",
            ),
        ] {
            let e = Adaptation::new(&h, &m, 2000.0, opts)
                .unwrap_err()
                .to_string();
            assert!(e.starts_with(what), "{e}");
        }
        let e = Adaptation::new(&h, &m, f64::INFINITY, AdaptOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("rate_hz"), "{e}");
    }

    #[test]
    fn the_regressors_reproduce_the_model_through_the_plant() {
        // With the model's own weights, Σ γ ψ is the model's position: feed the model's
        // noise-free position and the window error is zero.
        let m = ModelConfig::default();
        let mut truth = KpHysteresis::from_config(&m);
        let pm = PlantModel::from_config(&m);
        let ratio = m.dc_gain / pm.g.dc_gain();
        let mut plant = pm.discretize(1.0 / 2000.0);
        let mut a = seed_estimator(AdaptOptions {
            settle_samples: 0,
            window_rows: 100,
            min_new_rows: 10,
            noise_m: Some(0.0),
            ..Default::default()
        });
        for k in 0..2000 {
            let u = 2.5 + 2.0 * (k as f64 * 0.005).sin();
            a.push(u, ratio * plant.output());
            plant.advance(truth.update(u));
        }
        let w = a.weights().to_vec();
        assert!(a.held_out_rms(&w) < 1e-12, "{}", a.held_out_rms(&w));
    }

    #[test]
    fn push_never_allocates_its_window() {
        let mut a = seed_estimator(AdaptOptions::default());
        let cap = (a.psi.capacity(), a.x.capacity(), a.acc_psi.capacity());
        for k in 0..50_000 {
            a.push(2.0 + (k as f64 * 0.001).sin(), 1e-4);
        }
        assert_eq!(
            cap,
            (a.psi.capacity(), a.x.capacity(), a.acc_psi.capacity())
        );
        assert_eq!(a.rows(), 2000);
    }
}
