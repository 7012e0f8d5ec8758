//! The PI feedback C(s) = Kp + Ki/s (MODEL §4) with conditional-integration
//! anti-windup and bumpless transfer.

/// Discrete PI: u_k = Kp·e_k + I_k, I_k = I_{k−1} + Ki·Ts·e_k (backward Euler), the
/// integration skipped while it would deepen a saturation of the total command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pi {
    pub kp: f64,
    pub ki: f64,
    ts: f64,
    integral: f64,
}

impl Pi {
    pub fn new(kp: f64, ki: f64, ts: f64) -> Self {
        Self {
            kp,
            ki,
            ts,
            integral: 0.0,
        }
    }

    pub fn integral(&self) -> f64 {
        self.integral
    }

    pub fn reset(&mut self) {
        self.integral = 0.0;
    }

    /// Bumpless entry: choose the integral so that `bias + Kp·e + I` equals `command`.
    pub fn track(&mut self, command: f64, bias: f64, e: f64) {
        self.integral = command - bias - self.kp * e;
    }

    /// New gains without a bump in the output for the present error.
    pub fn set_gains(&mut self, kp: f64, ki: f64, e: f64) {
        self.integral += (self.kp - kp) * e;
        self.kp = kp;
        self.ki = ki;
    }

    /// One cycle. `bias` is what is added to the PI output before the limits
    /// (the feedforward), `limit` the saturation of the total command. Returns the PI
    /// output and whether the total command is limited.
    #[inline]
    pub fn step(&mut self, e: f64, bias: f64, limit: impl Fn(f64) -> f64) -> (f64, bool) {
        let p = self.kp * e;
        let candidate = self.integral + self.ki * self.ts * e;
        let raw = bias + p + candidate;
        let limited = limit(raw);
        let deepens = (raw > limited && e > 0.0) || (raw < limited && e < 0.0);
        if !deepens {
            self.integral = candidate;
        }
        let total = bias + p + self.integral;
        (p + self.integral, limit(total) != total)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integrates_and_stops_integrating_into_saturation() {
        let mut pi = Pi::new(1.0, 100.0, 0.01);
        let clamp = |u: f64| u.clamp(0.0, 5.0);
        let (u, sat) = pi.step(1.0, 0.0, clamp);
        assert!((u - 2.0).abs() < 1e-12 && !sat);
        for _ in 0..100 {
            pi.step(1.0, 0.0, clamp);
        }
        // Wound no further than the step that first reached the limit.
        assert!(pi.integral() <= 5.0, "{}", pi.integral());
        // Error reversal: the output leaves saturation at once.
        let (u, _) = pi.step(-1.0, 0.0, clamp);
        assert!(u < 5.0);
    }

    #[test]
    fn tracking_and_gain_changes_are_bumpless() {
        let mut pi = Pi::new(2.0, 10.0, 0.001);
        pi.track(1.5, 0.5, 0.1);
        assert!((0.5 + 2.0 * 0.1 + pi.integral() - 1.5).abs() < 1e-12);
        let before = pi.kp * 0.1 + pi.integral();
        pi.set_gains(4.0, 20.0, 0.1);
        assert!((pi.kp * 0.1 + pi.integral() - before).abs() < 1e-12);
    }
}
