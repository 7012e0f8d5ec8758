//! The PI feedback C(s) = Kp + Ki/s (docs/control.md §4) with conditional-integration
//! anti-windup and bumpless transfer.

/// Discrete PI: u_k = Kp·e_k + I_k, I_k = I_{k−1} + Ki·Ts·e_k (backward Euler), the
/// integration skipped while it would deepen a saturation of the total command.
///
/// The integral is the PI's share of the command in amperes, and it never needs more
/// than the whole current range to reach any command: it is kept within
/// ±`integral_max` (the controller passes `control.current_max`) by every path that
/// moves it — integration, bumpless entry and gain changes. So no sequence of gains or
/// errors can wind it beyond what one current range undoes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pi {
    pub kp: f64,
    pub ki: f64,
    ts: f64,
    integral: f64,
    integral_max: f64,
}

impl Pi {
    /// `integral_max` (A, positive) bounds the integral state.
    pub fn new(kp: f64, ki: f64, ts: f64, integral_max: f64) -> Self {
        Self {
            kp,
            ki,
            ts,
            integral: 0.0,
            integral_max,
        }
    }

    pub fn integral(&self) -> f64 {
        self.integral
    }

    /// The bound of the integral, A.
    pub fn integral_max(&self) -> f64 {
        self.integral_max
    }

    pub fn reset(&mut self) {
        self.integral = 0.0;
    }

    /// `v` within ±`integral_max`; a NaN (which no finite input produces) becomes 0.
    #[inline]
    fn bounded(&self, v: f64) -> f64 {
        if v.is_nan() {
            0.0
        } else {
            v.max(-self.integral_max).min(self.integral_max)
        }
    }

    /// Bumpless entry: choose the integral so that `bias + Kp·e + I` equals `command`,
    /// as far as the bound of the integral allows.
    pub fn track(&mut self, command: f64, bias: f64, e: f64) {
        self.integral = self.bounded(command - bias - self.kp * e);
    }

    /// New gains without a bump in the output for the present error: the integral
    /// takes up the change of the proportional part, `I += (Kp_old − Kp)·e`, within its
    /// bound (beyond it the change shows as a bump, never as a wound-up integral).
    pub fn set_gains(&mut self, kp: f64, ki: f64, e: f64) {
        self.integral = self.bounded(self.integral + (self.kp - kp) * e);
        self.kp = kp;
        self.ki = ki;
    }

    /// One cycle. `bias` is what is added to the PI output before the limits
    /// (the feedforward), `limit` the saturation of the total command. Returns the PI
    /// output and whether the total command is limited.
    #[inline]
    pub fn step(&mut self, e: f64, bias: f64, limit: impl Fn(f64) -> f64) -> (f64, bool) {
        let p = self.kp * e;
        let candidate = self.bounded(self.integral + self.ki * self.ts * e);
        let raw = bias + p + candidate;
        let limited = limit(raw);
        let deepens = (raw > limited && e > 0.0) || (raw < limited && e < 0.0);
        if !deepens {
            self.integral = candidate;
        }
        self.output(p, bias, limit)
    }

    /// One cycle without integrating (the measurement of this cycle is not usable):
    /// the output for `e` on the integral as it stands.
    #[inline]
    pub fn step_held(&mut self, e: f64, bias: f64, limit: impl Fn(f64) -> f64) -> (f64, bool) {
        self.output(self.kp * e, bias, limit)
    }

    #[inline]
    fn output(&self, p: f64, bias: f64, limit: impl Fn(f64) -> f64) -> (f64, bool) {
        let total = bias + p + self.integral;
        (p + self.integral, limit(total) != total)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integrates_and_stops_integrating_into_saturation() {
        let mut pi = Pi::new(1.0, 100.0, 0.01, 5.0);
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
    fn a_huge_gain_and_back_leave_the_integral_within_the_current_range() {
        // The bumpless transfer I += (Kp_old − Kp)·e at e = 100 µm: to Kp = 1e308 and
        // back would put I near −1e304 A, and the loop would sit at its limit for good.
        let mut pi = Pi::new(1.13e4, 3.06e5, 5e-4, 5.0);
        pi.track(2.0, 0.0, 1e-4);
        pi.set_gains(1e308, 0.0, 1e-4);
        assert!(pi.integral().abs() <= 5.0, "{}", pi.integral());
        pi.set_gains(1.13e4, 3.06e5, -1e-4);
        assert!(pi.integral().abs() <= 5.0, "{}", pi.integral());
        // Bumpless entry is bounded the same way.
        pi.track(5.0, 0.0, -1.0);
        assert_eq!(pi.integral(), 5.0);
        pi.track(0.0, 0.0, 1e300);
        assert_eq!(pi.integral(), -5.0);
    }

    #[test]
    fn integration_without_saturation_stays_within_the_current_range() {
        // No limit on the total (the feedforward could hold it inside): the integral
        // alone still never exceeds the range it could ever need.
        let mut pi = Pi::new(0.0, 1e5, 5e-4, 5.0);
        for _ in 0..100_000 {
            pi.step(1e-3, 0.0, |u| u);
        }
        assert_eq!(pi.integral(), 5.0);
        let (u, _) = pi.step(-1e-3, 0.0, |u| u);
        assert!(u < 5.0, "unwinds at once: {u}");
    }

    #[test]
    fn tracking_and_gain_changes_are_bumpless() {
        let mut pi = Pi::new(2.0, 10.0, 0.001, 5.0);
        pi.track(1.5, 0.5, 0.1);
        assert!((0.5 + 2.0 * 0.1 + pi.integral() - 1.5).abs() < 1e-12);
        let before = pi.kp * 0.1 + pi.integral();
        pi.set_gains(4.0, 20.0, 0.1);
        assert!((pi.kp * 0.1 + pi.integral() - before).abs() < 1e-12);
    }
}
