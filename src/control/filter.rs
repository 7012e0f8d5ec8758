//! The measurement low-pass F(s) = (μ s + 1)^-2, μ = 1/(2π f_c) (docs/control.md §4), discretized
//! exactly (ZOH). Used on the measured position and, with `filter_reference`, on the
//! reference too.

use crate::model::lti::{DiscreteSecondOrder, SecondOrder};

/// The measurement filter F of docs/control.md §4 in discrete form: the filtered value after
/// holding the sample `x_k` for one period, so the newest sample counts at once.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LowPass {
    inner: DiscreteSecondOrder,
}

impl LowPass {
    pub fn new(corner_hz: f64, ts: f64) -> Self {
        Self {
            inner: SecondOrder::low_pass(corner_hz).discretize(ts),
        }
    }

    /// Filter one sample.
    #[inline]
    pub fn filter(&mut self, x: f64) -> f64 {
        self.inner.advance(x);
        self.inner.output()
    }

    /// The last filtered value.
    pub fn value(&self) -> f64 {
        self.inner.output()
    }

    /// Steady state at `y` (no transient when the filter starts on a constant signal).
    pub fn settle_at(&mut self, y: f64) {
        self.inner.settle_at(y);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn low_pass_has_unity_dc_and_half_gain_at_its_corner() {
        let f = SecondOrder::low_pass(10.0);
        assert!((f.dc_gain() - 1.0).abs() < 1e-12);
        let (re, im) = f.frequency_response(2.0 * PI * 10.0);
        assert!(((re * re + im * im).sqrt() - 0.5).abs() < 1e-12);
        // The discrete filter: a 10 Hz sine at 2 kHz comes out at half amplitude.
        for rate in [2000.0, 5000.0, 1000.0] {
            let ts = 1.0 / rate;
            let mut lp = LowPass::new(10.0, ts);
            let mut peak: f64 = 0.0;
            let n = (rate * 5.0) as usize;
            for k in 0..n {
                let y = lp.filter((2.0 * PI * 10.0 * k as f64 * ts).sin());
                if k > n / 2 {
                    peak = peak.max(y.abs());
                }
            }
            assert!((peak - 0.5).abs() < 0.005, "rate {rate}: {peak}");
            let mut lp = LowPass::new(10.0, ts);
            let mut y = 0.0;
            for _ in 0..n {
                y = lp.filter(3.0);
            }
            assert!((y - 3.0).abs() < 1e-9);
        }
    }
}
