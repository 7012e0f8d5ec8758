//! The plant G(s) = b0·e^(−sT) / (s² + a1·s + a0) after the hysteresis (docs/control.md §1),
//! discretized exactly (ZOH) with the dead time as whole samples, round(T/Ts).

use super::lti::{DelayLine, DiscreteSecondOrder, SecondOrder};
use crate::config::ModelConfig;

/// The continuous plant description.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantModel {
    pub g: SecondOrder,
    pub delay_s: f64,
}

impl PlantModel {
    pub fn from_config(m: &ModelConfig) -> Self {
        Self {
            g: SecondOrder {
                b0: m.plant_b0,
                a1: m.plant_a1,
                a0: m.plant_a0,
            },
            delay_s: m.delay_s,
        }
    }

    /// Dead time in whole samples at period `ts`.
    pub fn delay_samples(&self, ts: f64) -> usize {
        (self.delay_s / ts).round() as usize
    }

    /// G(jω) including the dead time, as (re, im).
    pub fn frequency_response(&self, omega: f64) -> (f64, f64) {
        let (re, im) = self.g.frequency_response(omega);
        let (s, c) = (-omega * self.delay_s).sin_cos();
        (re * c - im * s, re * s + im * c)
    }

    pub fn discretize(&self, ts: f64) -> Plant {
        Plant {
            lti: self.g.discretize(ts),
            delay: DelayLine::new(self.delay_samples(ts)),
        }
    }
}

/// The discrete plant: input (equivalent current, A-eq) → displacement, m.
#[derive(Debug, Clone, PartialEq)]
pub struct Plant {
    lti: DiscreteSecondOrder,
    delay: DelayLine,
}

impl Plant {
    /// Displacement at the present sample, m.
    #[inline]
    pub fn output(&self) -> f64 {
        self.lti.output()
    }

    /// Hold input `u` for one period.
    #[inline]
    pub fn advance(&mut self, u: f64) {
        let delayed = self.delay.push(u);
        self.lti.advance(delayed);
    }

    pub fn delay_samples(&self) -> usize {
        self.delay.len()
    }

    pub fn dc_gain(&self) -> f64 {
        self.lti.dc_gain()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step_response(rate: f64, n: usize) -> (Vec<f64>, Plant) {
        let mut p = PlantModel::from_config(&ModelConfig::default()).discretize(1.0 / rate);
        let mut y = Vec::with_capacity(n);
        for _ in 0..n {
            y.push(p.output());
            p.advance(1.0);
        }
        (y, p)
    }

    #[test]
    fn dc_gain_and_overshoot_of_the_seed_plant() {
        for rate in [2000.0, 1000.0, 5000.0, 10_000.0] {
            let (y, p) = step_response(rate, (rate * 0.1) as usize);
            let dc = p.dc_gain();
            assert!((dc - 8.378e-5).abs() < 0.001e-5, "dc {dc}");
            let last = *y.last().unwrap();
            assert!((last - dc).abs() < 1e-9 * dc, "rate {rate}");
            let peak = y.iter().cloned().fold(0.0, f64::max);
            let overshoot = (peak / dc - 1.0) * 100.0;
            // ζ = 737.9 / (2 √5.439e5) = 0.5003: 16.3 % in continuous time; the sampled
            // peak may miss the true one by a little at low rates.
            let tol = if rate >= 2000.0 { 0.1 } else { 0.3 };
            assert!((overshoot - 16.3).abs() < tol, "rate {rate}: {overshoot} %");
        }
    }

    #[test]
    fn delay_is_whole_samples_at_any_rate() {
        for (rate, expect) in [(2000.0, 4), (1000.0, 2), (5000.0, 10), (4000.0, 8)] {
            let model = PlantModel::from_config(&ModelConfig::default());
            let mut delayed = model.discretize(1.0 / rate);
            assert_eq!(delayed.delay_samples(), expect);
            let mut plain = PlantModel {
                delay_s: 0.0,
                ..model
            }
            .discretize(1.0 / rate);
            let mut a = Vec::new();
            let mut b = Vec::new();
            for k in 0..100 {
                let u = 1.0 + ((k * 7) % 13) as f64 * 0.3;
                a.push(delayed.output());
                b.push(plain.output());
                delayed.advance(u);
                plain.advance(u);
            }
            assert!(a[..expect + 1].iter().all(|&v| v == 0.0));
            assert!(a[expect + 1] > 0.0);
            assert_eq!(&a[expect..], &b[..100 - expect]);
        }
    }
}
