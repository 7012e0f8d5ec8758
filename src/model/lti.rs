//! Second-order linear blocks b0/(s² + a1·s + a0) and their exact zero-order-hold
//! discretization (docs/control.md §1 for G, §4 for F), plus a whole-sample delay line.

use std::f64::consts::PI;

/// A continuous strictly proper second-order block b0 / (s² + a1·s + a0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SecondOrder {
    pub b0: f64,
    pub a1: f64,
    pub a0: f64,
}

impl SecondOrder {
    /// F(s) = (μ s + 1)^-2 with μ = 1/(2π f_c) (docs/control.md §4).
    pub fn low_pass(corner_hz: f64) -> Self {
        let mu = 1.0 / (2.0 * PI * corner_hz);
        Self {
            b0: 1.0 / (mu * mu),
            a1: 2.0 / mu,
            a0: 1.0 / (mu * mu),
        }
    }

    pub fn dc_gain(&self) -> f64 {
        self.b0 / self.a0
    }

    /// Natural frequency ωn = √a0, rad/s.
    pub fn natural_frequency(&self) -> f64 {
        self.a0.sqrt()
    }

    /// Damping ζ = a1 / (2 ωn).
    pub fn damping(&self) -> f64 {
        self.a1 / (2.0 * self.a0.sqrt())
    }

    /// G(jω) as (re, im).
    pub fn frequency_response(&self, omega: f64) -> (f64, f64) {
        let re_d = self.a0 - omega * omega;
        let im_d = self.a1 * omega;
        let den = re_d * re_d + im_d * im_d;
        (self.b0 * re_d / den, -self.b0 * im_d / den)
    }

    /// Exact ZOH discretization at period `ts`.
    pub fn discretize(&self, ts: f64) -> DiscreteSecondOrder {
        // Controllable canonical form: x1' = x2, x2' = −a0 x1 − a1 x2 + u, y = b0 x1.
        // exp([[A, B], [0, 0]] ts) = [[Ad, Bd], [0, 1]].
        let m = [
            [0.0, ts, 0.0],
            [-self.a0 * ts, -self.a1 * ts, ts],
            [0.0, 0.0, 0.0],
        ];
        let e = expm3(m);
        DiscreteSecondOrder {
            ad: [[e[0][0], e[0][1]], [e[1][0], e[1][1]]],
            bd: [e[0][2], e[1][2]],
            c: self.b0,
            x: [0.0, 0.0],
            dc: self.dc_gain(),
        }
    }
}

/// Matrix exponential of a 3×3 matrix: scaling and squaring with a Taylor series.
fn expm3(m: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let norm = m
        .iter()
        .map(|r| r.iter().map(|v| v.abs()).sum::<f64>())
        .fold(0.0, f64::max);
    let mut s = 0;
    let mut scale = 1.0;
    while norm * scale > 0.5 {
        scale *= 0.5;
        s += 1;
    }
    let a = m.map(|r| r.map(|v| v * scale));
    let mut result = identity3();
    let mut term = identity3();
    for k in 1..=20 {
        term = mul3(&term, &a).map(|r| r.map(|v| v / k as f64));
        for i in 0..3 {
            for j in 0..3 {
                result[i][j] += term[i][j];
            }
        }
    }
    for _ in 0..s {
        result = mul3(&result, &result);
    }
    result
}

fn identity3() -> [[f64; 3]; 3] {
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
}

fn mul3(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}

/// The ZOH-discretized block: x_{k+1} = Ad x_k + Bd u_k, y_k = c·x1_k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DiscreteSecondOrder {
    ad: [[f64; 2]; 2],
    bd: [f64; 2],
    c: f64,
    x: [f64; 2],
    dc: f64,
}

impl DiscreteSecondOrder {
    /// Output at the present state, y_k = c·x1_k (no feedthrough).
    #[inline]
    pub fn output(&self) -> f64 {
        self.c * self.x[0]
    }

    /// Hold `u` for one period and advance the state.
    #[inline]
    pub fn advance(&mut self, u: f64) {
        let x0 = self.ad[0][0] * self.x[0] + self.ad[0][1] * self.x[1] + self.bd[0] * u;
        let x1 = self.ad[1][0] * self.x[0] + self.ad[1][1] * self.x[1] + self.bd[1] * u;
        self.x = [x0, x1];
    }

    /// Steady state with output `y` (input y / dc gain held forever).
    pub fn settle_at(&mut self, y: f64) {
        self.x = [y / self.c, 0.0];
    }

    pub fn dc_gain(&self) -> f64 {
        self.dc
    }
}

/// A whole-sample delay of fixed length, allocated once.
#[derive(Debug, Clone, PartialEq)]
pub struct DelayLine {
    buf: Vec<f64>,
    head: usize,
}

impl DelayLine {
    pub fn new(samples: usize) -> Self {
        Self {
            buf: vec![0.0; samples],
            head: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.buf.len()
    }

    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    /// Push `u`, return the value pushed `len` calls ago.
    #[inline]
    pub fn push(&mut self, u: f64) -> f64 {
        if self.buf.is_empty() {
            return u;
        }
        let out = std::mem::replace(&mut self.buf[self.head], u);
        self.head = (self.head + 1) % self.buf.len();
        out
    }

    pub fn fill(&mut self, u: f64) {
        self.buf.iter_mut().for_each(|v| *v = u);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zoh_matches_the_continuous_step_response() {
        // For a step input ZOH is exact: compare with the closed form at t = k Ts.
        let g = SecondOrder {
            b0: 45.57,
            a1: 737.9,
            a0: 5.439e5,
        };
        let ts = 5e-4;
        let mut d = g.discretize(ts);
        let wn = g.natural_frequency();
        let z = g.damping();
        let wd = wn * (1.0 - z * z).sqrt();
        for k in 0..200 {
            let t = k as f64 * ts;
            let exact = g.dc_gain()
                * (1.0 - (-z * wn * t).exp() * ((wd * t).cos() + z * wn / wd * (wd * t).sin()));
            assert!((d.output() - exact).abs() < 1e-12 * 1e3, "k={k}");
            d.advance(1.0);
        }
    }

    #[test]
    fn delay_line_delays_by_its_length() {
        let mut d = DelayLine::new(4);
        let out: Vec<f64> = (1..=8).map(|k| d.push(k as f64)).collect();
        assert_eq!(out, vec![0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0]);
        let mut z = DelayLine::new(0);
        assert_eq!(z.push(7.0), 7.0);
    }
}
