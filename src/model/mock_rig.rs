//! The mock rig of docs/control.md §5: what the mock DAQ backend and the simulator drive.
//!
//! Deliberately not the controller's model: a denser KP (tens of operators spread
//! around the model's table, steeper and shallower flanks), a gain error, seeded
//! white sensor noise, optional faults and an optional warm-up (a gain that drifts and
//! switching thresholds that move). Deterministic for a given seed.

use super::kp::{KpHysteresis, KpOperator};
use super::plant::{Plant, PlantModel};
use crate::config::{MockConfig, ModelConfig};
use crate::rng::Rng;

/// A reading the rig could not deliver (the `dropout_rate` fault).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dropout;

#[derive(Debug, Clone)]
pub struct MockRig {
    hysteresis: KpHysteresis,
    plant: Plant,
    gain: f64,
    noise: Rng,
    faults: Rng,
    cfg: MockConfig,
    ts: f64,
    seq: u64,
    stuck_value: Option<f64>,
}

impl MockRig {
    pub fn new(model: &ModelConfig, mock: &MockConfig, rate_hz: f64) -> Self {
        let ts = 1.0 / rate_hz;
        Self {
            hysteresis: KpHysteresis::new(rig_operators(model, mock)),
            plant: PlantModel::from_config(model).discretize(ts),
            gain: 1.0 + mock.gain_error,
            noise: Rng::new(mock.seed),
            faults: Rng::new(mock.seed ^ 0xFA17_FA17_FA17_FA17),
            cfg: mock.clone(),
            ts,
            seq: 0,
            stuck_value: None,
        }
    }

    /// Time of the present sample, s.
    pub fn time(&self) -> f64 {
        self.seq as f64 * self.ts
    }

    /// How far the warm-up has come at the present sample: 0 at start, rising linearly
    /// to 1 at `warmup_s`, then 1; always 0 without a warm-up (docs/control.md §5).
    pub fn warmth(&self) -> f64 {
        if self.cfg.warmup_s > 0.0 {
            (self.time() / self.cfg.warmup_s).min(1.0)
        } else {
            0.0
        }
    }

    /// The rig's gain at the present sample: (1 + gain_error)·(1 − warmup_gain_drop·warmth).
    pub fn gain(&self) -> f64 {
        if self.cfg.warmup_s > 0.0 {
            self.gain * (1.0 - self.cfg.warmup_gain_drop * self.warmth())
        } else {
            self.gain
        }
    }

    /// How far every switching threshold has moved at the present sample, A.
    pub fn threshold_shift(&self) -> f64 {
        if self.cfg.warmup_s > 0.0 {
            self.cfg.warmup_threshold_shift_a * self.warmth()
        } else {
            0.0
        }
    }

    /// The true displacement at the present sample, m (no noise).
    pub fn true_position(&self) -> f64 {
        self.gain() * self.plant.output()
    }

    /// The rig's own hysteresis at its cold thresholds (for tests and figures); during a
    /// warm-up it sees the current minus [`Self::threshold_shift`].
    pub fn hysteresis(&self) -> &KpHysteresis {
        &self.hysteresis
    }

    fn within(&self, at: f64, dur: f64) -> bool {
        let t = self.time();
        at >= 0.0 && t >= at && t < at + dur
    }

    /// The measured displacement at the present sample, m.
    pub fn read(&mut self) -> Result<f64, Dropout> {
        let sigma = if self.within(self.cfg.burst_at_s, self.cfg.burst_for_s) {
            self.cfg.burst_noise_m
        } else {
            self.cfg.noise_m
        };
        let reading = self.true_position() + sigma * self.noise.gaussian();
        if self.cfg.dropout_rate > 0.0 && self.faults.uniform() < self.cfg.dropout_rate {
            return Err(Dropout);
        }
        if self.within(self.cfg.stuck_at_s, self.cfg.stuck_for_s) {
            return Ok(*self.stuck_value.get_or_insert(reading));
        }
        self.stuck_value = None;
        Ok(reading)
    }

    /// Hold `current` (A) for one period and advance to the next sample.
    pub fn apply(&mut self, current: f64) {
        // Moving every threshold α, β by s is the same as moving the input by −s
        // (docs/control.md §5), which keeps the operators and their memory as they are.
        let h = if self.cfg.warmup_s > 0.0 {
            self.hysteresis.update(current - self.threshold_shift())
        } else {
            self.hysteresis.update(current)
        };
        self.plant.advance(h);
        self.seq += 1;
    }
}

/// The rig's dense KP: each model operator split into `operators_per_branch`
/// operators with thresholds spread over `spread_a` and flank widths from 0.4× to
/// 1.6× the model's (steeper and shallower flanks), keeping each branch's share of
/// the output range.
pub fn rig_operators(model: &ModelConfig, mock: &MockConfig) -> Vec<KpOperator> {
    let per = mock.operators_per_branch;
    let mut ops = Vec::with_capacity(model.alpha.len() * per);
    for n in 0..model.alpha.len() {
        for j in 0..per {
            let c = (j as f64 + 0.5) / per as f64 - 0.5;
            let perm = if per > 1 {
                ((j * 7) % per) as f64 / (per - 1) as f64
            } else {
                0.5
            };
            let width_factor = 0.4 + 1.2 * perm;
            let alpha = model.alpha[n] + mock.spread_a * c;
            let beta = (model.beta[n] + 0.7 * mock.spread_a * c).min(alpha);
            let m = model.m[n] * width_factor;
            let gamma = model.gamma[n] * model.m[n] / (per as f64 * m);
            ops.push(KpOperator::from_crossings(alpha, beta, gamma, m));
        }
    }
    ops
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_readings_and_other_seed_differs() {
        let (m, k) = (ModelConfig::default(), MockConfig::default());
        let run = |seed: u64| {
            let mut rig = MockRig::new(&m, &MockConfig { seed, ..k.clone() }, 2000.0);
            (0..2000)
                .map(|i| {
                    let y = rig.read().unwrap();
                    rig.apply(2.5 + (i as f64 * 0.01).sin());
                    y.to_bits()
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(run(3), run(3));
        assert_ne!(run(3), run(4));
    }

    #[test]
    fn differs_from_the_model_but_spans_the_same_stroke() {
        let (m, k) = (ModelConfig::default(), MockConfig::default());
        let rig = MockRig::new(&m, &k, 2000.0);
        let model = KpHysteresis::from_config(&m);
        assert!((rig.hysteresis().max_output() - model.max_output()).abs() < 1e-9);
        assert_eq!(rig.hysteresis().len(), 36);
        let mut a = rig.hysteresis().clone();
        let mut b = model.clone();
        let worst = (0..=100)
            .map(|i| {
                let u = i as f64 * 0.05;
                (a.update(u) - b.update(u)).abs()
            })
            .fold(0.0, f64::max);
        assert!(worst > 0.05, "the rig must not be the model: {worst}");
    }

    #[test]
    fn steady_state_carries_the_gain_error() {
        let (m, k) = (
            ModelConfig::default(),
            MockConfig {
                noise_m: 0.0,
                ..Default::default()
            },
        );
        let mut rig = MockRig::new(&m, &k, 2000.0);
        for _ in 0..2000 {
            rig.apply(5.0);
        }
        let h = rig.hysteresis().output();
        let expect = 1.06 * m.plant_b0 / m.plant_a0 * h;
        assert!((rig.read().unwrap() - expect).abs() < 1e-12);
    }

    #[test]
    fn warmup_drops_the_gain_and_moves_the_thresholds_then_holds() {
        let m = ModelConfig::default();
        let k = MockConfig {
            noise_m: 0.0,
            warmup_s: 1.0,
            warmup_gain_drop: 0.1,
            warmup_threshold_shift_a: 0.3,
            ..Default::default()
        };
        let mut rig = MockRig::new(&m, &k, 1000.0);
        assert_eq!(rig.warmth(), 0.0);
        assert!((rig.gain() - 1.06).abs() < 1e-15);
        for _ in 0..500 {
            rig.apply(2.0);
        }
        assert!((rig.warmth() - 0.5).abs() < 1e-12);
        assert!((rig.gain() - 1.06 * 0.95).abs() < 1e-12);
        assert!((rig.threshold_shift() - 0.15).abs() < 1e-12);
        for _ in 0..1500 {
            rig.apply(2.0);
        }
        assert_eq!(rig.warmth(), 1.0);
        assert!((rig.gain() - 1.06 * 0.9).abs() < 1e-12);
        // The warm rig is the cold one driven by the current minus the shift, its
        // position scaled by the gain ratio: replay the shifted inputs on a cold rig.
        let mut cold = MockRig::new(
            &m,
            &MockConfig {
                noise_m: 0.0,
                ..Default::default()
            },
            1000.0,
        );
        for i in 0..2000 {
            cold.apply(2.0 - 0.3 * (i as f64 / 1000.0).min(1.0));
        }
        let ratio = rig.read().unwrap() / cold.read().unwrap();
        assert!((ratio - 0.9).abs() < 1e-9, "{ratio}");
    }

    #[test]
    fn without_warmup_the_readings_are_those_of_the_default_rig() {
        // Zero drop and shift over a nonzero time change nothing, bit for bit.
        let m = ModelConfig::default();
        let run = |k: MockConfig| {
            let mut rig = MockRig::new(&m, &k, 2000.0);
            (0..3000)
                .map(|i| {
                    let y = rig.read().unwrap();
                    rig.apply(2.5 + 2.0 * (i as f64 * 0.003).sin());
                    y.to_bits()
                })
                .collect::<Vec<_>>()
        };
        let plain = run(MockConfig::default());
        let zero = run(MockConfig {
            warmup_s: 5.0,
            ..Default::default()
        });
        assert_eq!(plain, zero);
    }

    #[test]
    fn faults_fire_when_configured() {
        let m = ModelConfig::default();
        let k = MockConfig {
            dropout_rate: 0.5,
            stuck_at_s: 0.1,
            stuck_for_s: 0.1,
            ..Default::default()
        };
        let mut rig = MockRig::new(&m, &k, 1000.0);
        let mut drops = 0;
        let mut stuck = Vec::new();
        for i in 0..300 {
            match rig.read() {
                Err(Dropout) => drops += 1,
                Ok(y) if (100..200).contains(&i) => stuck.push(y),
                Ok(_) => {}
            }
            rig.apply(3.0);
        }
        assert!((100..200).contains(&drops), "{drops}");
        assert!(stuck.windows(2).all(|w| w[0] == w[1]) && stuck.len() > 20);
    }
}
