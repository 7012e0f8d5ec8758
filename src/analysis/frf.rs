//! Frequency response of the plant from a sine-sequence run and its fit to the
//! second-order-plus-delay G(s) = b0·e^(−sT)/(s² + a1·s + a0) of docs/control.md §1
//! (the seed's excitation: a sine sequence from 1 to 300 Hz).
//!
//! - [`detect_segments`] finds the constant-frequency stretches of the input from its
//!   upward crossings of the run's median.
//! - [`estimate`] correlates input and output with e^(−jωt) over whole periods after
//!   a settle time (single-frequency Fourier correlation) and divides out the
//!   zero-order hold, (1 − e^(−jωTs))/(jωTs), so the points are of the continuous G.
//! - [`fit`] scans the delay T and, for each T, solves the linearized (Levy) problem
//!   H·(a0 + jω·a1) − b0·e^(−jωT) = ω²·H with Sanathanan–Koerner reweighting toward
//!   the relative output error, then refines T by golden section.

use std::f64::consts::PI;
use std::fmt;

/// A fit whose RMS relative error |H − Ĝ|/|H| over the points exceeds this explains
/// too little of the measured response to be used: `msmctl identify frf` refuses it
/// (unless told to accept it), %.
pub const MAX_RMS_ERROR_PCT: f64 = 50.0;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum FrfError {
    #[error("{what}: {why}")]
    BadInput { what: &'static str, why: String },
}

fn bad(what: &'static str, why: impl Into<String>) -> FrfError {
    FrfError::BadInput {
        what,
        why: why.into(),
    }
}

/// A stretch of samples `start..end` at one excitation frequency.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Segment {
    pub start: usize,
    pub end: usize,
    pub freq_hz: f64,
}

/// One estimated point of the frequency response.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FrfPoint {
    pub freq_hz: f64,
    /// G(jω) as (re, im), output units per input unit.
    pub re: f64,
    pub im: f64,
    /// Amplitude of the input's component at this frequency.
    pub input_amplitude: f64,
    /// Whole periods correlated.
    pub periods: usize,
}

impl FrfPoint {
    pub fn omega(&self) -> f64 {
        2.0 * PI * self.freq_hz
    }
    pub fn magnitude(&self) -> f64 {
        self.re.hypot(self.im)
    }
}

fn check(input: &[f64], output: &[f64], rate_hz: f64) -> Result<(), FrfError> {
    if input.len() != output.len() {
        return Err(bad(
            "samples",
            format!("{} inputs but {} outputs", input.len(), output.len()),
        ));
    }
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(bad("rate_hz", format!("{rate_hz} must be positive")));
    }
    if let Some(i) = input.iter().position(|v| !v.is_finite()) {
        return Err(bad("input", format!("sample {i} is {}", input[i])));
    }
    if let Some(i) = output.iter().position(|v| !v.is_finite()) {
        return Err(bad("output", format!("sample {i} is {}", output[i])));
    }
    Ok(())
}

/// Constant-frequency stretches of a sine-sequence input: upward crossings of the
/// median (with a hysteresis band of a quarter of the robust amplitude), periods
/// grouped while they agree within 3 %, at least 3 periods per segment. A segment
/// starts at its first crossing, so a sine that starts at phase 0 loses nothing.
pub fn detect_segments(input: &[f64], rate_hz: f64) -> Result<Vec<Segment>, FrfError> {
    if input.len() < 16 {
        return Err(bad("input", format!("{} samples are too few", input.len())));
    }
    let mut sorted = input.to_vec();
    sorted.sort_by(f64::total_cmp);
    let q = |p: f64| sorted[((sorted.len() - 1) as f64 * p) as usize];
    let mid = q(0.5);
    let amp = 0.5 * (q(0.95) - q(0.05));
    if amp <= 0.0 {
        return Err(bad("input", "does not oscillate: no sine to analyse"));
    }
    let band = 0.25 * amp;
    // Upward crossings of `mid`, armed after going below mid − band; interpolated.
    let mut crossings: Vec<f64> = Vec::new();
    let mut armed = false;
    for k in 1..input.len() {
        if input[k] < mid - band {
            armed = true;
        } else if armed && input[k - 1] <= mid && input[k] > mid {
            let f = (mid - input[k - 1]) / (input[k] - input[k - 1]);
            crossings.push(k as f64 - 1.0 + f);
            armed = false;
        }
    }
    let mut segments = Vec::new();
    let mut i = 0;
    while i + 1 < crossings.len() {
        let p0 = crossings[i + 1] - crossings[i];
        let mut j = i + 1;
        let mut sum = p0;
        while j + 1 < crossings.len() {
            let p = crossings[j + 1] - crossings[j];
            let mean = sum / (j - i) as f64;
            if (p - mean).abs() > 0.03 * mean {
                break;
            }
            sum += p;
            j += 1;
        }
        let periods = j - i;
        if periods >= 3 {
            // Least-squares slope of crossing time against index: the period.
            let xs: Vec<f64> = (i..=j).map(|k| k as f64).collect();
            let ys = &crossings[i..=j];
            let mx = xs.iter().sum::<f64>() / xs.len() as f64;
            let my = ys.iter().sum::<f64>() / ys.len() as f64;
            let sxy: f64 = xs.iter().zip(ys).map(|(x, y)| (x - mx) * (y - my)).sum();
            let sxx: f64 = xs.iter().map(|x| (x - mx) * (x - mx)).sum();
            let period = sxy / sxx;
            segments.push(Segment {
                start: crossings[i].floor() as usize,
                end: (crossings[j].ceil() as usize).min(input.len()),
                freq_hz: rate_hz / period,
            });
        }
        i = j;
    }
    if segments.is_empty() {
        return Err(bad(
            "input",
            "no stretch of at least 3 equal periods found: not a sine sequence",
        ));
    }
    Ok(segments)
}

/// The FRF at each segment: correlation over whole periods after `settle_s` (and at
/// least two periods) into the segment, means removed, the ZOH divided out.
/// Segments whose input component is below 1 % of the largest are skipped (an
/// equivalent current stuck in a play-slot, docs/control.md §2, carries no information).
pub fn estimate(
    input: &[f64],
    output: &[f64],
    rate_hz: f64,
    segments: &[Segment],
    settle_s: f64,
) -> Result<Vec<FrfPoint>, FrfError> {
    check(input, output, rate_hz)?;
    if !(settle_s.is_finite() && settle_s >= 0.0) {
        return Err(bad("settle", format!("{settle_s} s must not be negative")));
    }
    let ts = 1.0 / rate_hz;
    let mut points = Vec::new();
    for s in segments {
        if !(s.freq_hz > 0.0 && s.freq_hz < rate_hz / 2.0)
            || s.end > input.len()
            || s.start >= s.end
        {
            return Err(bad(
                "segment",
                format!(
                    "{}..{} at {} Hz does not fit {} samples below Nyquist",
                    s.start,
                    s.end,
                    s.freq_hz,
                    input.len()
                ),
            ));
        }
        let per = rate_hz / s.freq_hz;
        let skip = (settle_s * rate_hz).max(2.0 * per).ceil() as usize;
        let start = s.start + skip;
        if start >= s.end {
            continue;
        }
        let periods = ((s.end - start) as f64 / per).floor() as usize;
        if periods == 0 {
            continue;
        }
        let n = (periods as f64 * per).round() as usize;
        let u = &input[start..start + n];
        let y = &output[start..start + n];
        let mu = u.iter().sum::<f64>() / n as f64;
        let my = y.iter().sum::<f64>() / n as f64;
        let w = 2.0 * PI * s.freq_hz;
        let (mut ur, mut ui, mut yr, mut yi) = (0.0, 0.0, 0.0, 0.0);
        for k in 0..n {
            let (sn, cs) = (w * (start + k) as f64 * ts).sin_cos();
            ur += (u[k] - mu) * cs;
            ui -= (u[k] - mu) * sn;
            yr += (y[k] - my) * cs;
            yi -= (y[k] - my) * sn;
        }
        let den = ur * ur + ui * ui;
        let (hr, hi) = ((yr * ur + yi * ui) / den, (yi * ur - yr * ui) / den);
        // ZOH: (1 − e^(−jωTs))/(jωTs) = e^(−jωTs/2)·sin(ωTs/2)/(ωTs/2).
        let x = w * ts / 2.0;
        let mag = x.sin() / x;
        let (zs, zc) = (-x).sin_cos();
        let (zr, zi) = (mag * zc, mag * zs);
        let zd = zr * zr + zi * zi;
        points.push(FrfPoint {
            freq_hz: s.freq_hz,
            re: (hr * zr + hi * zi) / zd,
            im: (hi * zr - hr * zi) / zd,
            input_amplitude: 2.0 * den.sqrt() / n as f64,
            periods,
        });
    }
    let top = points
        .iter()
        .map(|p| p.input_amplitude)
        .fold(0.0_f64, f64::max);
    points.retain(|p| p.input_amplitude > 1e-2 * top && p.input_amplitude > 0.0);
    Ok(points)
}

/// The fitted G(s) = b0·e^(−sT)/(s² + a1·s + a0) and its error on the points.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FrfFit {
    pub b0: f64,
    pub a1: f64,
    pub a0: f64,
    pub delay_s: f64,
    /// ωn = √a0, rad/s.
    pub natural_frequency: f64,
    /// ζ = a1/(2ωn).
    pub damping: f64,
    /// G(0) = b0/a0.
    pub dc_gain: f64,
    /// RMS and max of |H − Ĝ|/|H| over the points, %.
    pub rms_error_pct: f64,
    pub max_error_pct: f64,
    pub points: usize,
}

impl FrfFit {
    pub fn response(&self, omega: f64) -> (f64, f64) {
        model(self.b0, self.a1, self.a0, self.delay_s, omega)
    }

    /// Whether the fit explains the points well enough to be used
    /// ([`MAX_RMS_ERROR_PCT`]).
    pub fn is_usable(&self) -> bool {
        self.rms_error_pct <= MAX_RMS_ERROR_PCT
    }

    /// The `[model]` lines with the fit as a comment. `dc_gain` is κ = G(0)
    /// = b0/a0 of the fitted G: the feedforward's y*_H = x*/κ compares with H(u) in
    /// A-eq, and G maps A-eq to metres, so with the equivalent current H(i) as the
    /// FRF's input (the default of `msmctl identify frf`) κ is b0/a0 with no further
    /// factor — for the `[model]` KP table that computed H(i). Pasting the plant
    /// without it would leave the feedforward's κ at its old value.
    pub fn toml(&self) -> String {
        format!(
            "# G(s) fit on {} points: ωn = {:.2} rad/s ({:.2} Hz), ζ = {:.4}, DC gain {:.4e} m/A, delay {:.3} ms; error RMS {:.2} %, max {:.2} %\n[model]\ndc_gain = {:.6e}\nplant_b0 = {:.6e}\nplant_a1 = {:.6e}\nplant_a0 = {:.6e}\ndelay_s = {:.6e}\n",
            self.points,
            self.natural_frequency,
            self.natural_frequency / (2.0 * PI),
            self.damping,
            self.dc_gain,
            self.delay_s * 1e3,
            self.rms_error_pct,
            self.max_error_pct,
            self.dc_gain,
            self.b0,
            self.a1,
            self.a0,
            self.delay_s
        )
    }
}

impl fmt::Display for FrfFit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.toml())
    }
}

fn model(b0: f64, a1: f64, a0: f64, t: f64, w: f64) -> (f64, f64) {
    let (dr, di) = (a0 - w * w, a1 * w);
    let (s, c) = (-w * t).sin_cos();
    let (nr, ni) = (b0 * c, b0 * s);
    let d = dr * dr + di * di;
    ((nr * dr + ni * di) / d, (ni * dr - nr * di) / d)
}

/// Relative errors |H − Ĝ|/|H| of a model on the points.
fn rel_errors(pts: &[FrfPoint], p: (f64, f64, f64), t: f64) -> Vec<f64> {
    pts.iter()
        .map(|q| {
            let (gr, gi) = model(p.0, p.1, p.2, t, q.omega());
            (q.re - gr).hypot(q.im - gi) / q.magnitude()
        })
        .collect()
}

/// Solve the 3×3 symmetric system by Gaussian elimination with pivoting.
fn solve3(mut a: [[f64; 3]; 3], mut b: [f64; 3]) -> Option<[f64; 3]> {
    for c in 0..3 {
        let p = (c..3).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[p][c].abs() < 1e-300 {
            return None;
        }
        a.swap(c, p);
        b.swap(c, p);
        for r in c + 1..3 {
            let f = a[r][c] / a[c][c];
            let pivot = a[c];
            for (v, p) in a[r].iter_mut().zip(pivot).skip(c) {
                *v -= f * p;
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = [0.0; 3];
    for r in (0..3).rev() {
        let s: f64 = (r + 1..3).map(|k| a[r][k] * x[k]).sum();
        x[r] = (b[r] - s) / a[r][r];
    }
    Some(x)
}

/// (b0, a1, a0) for a fixed delay `t` by Levy + Sanathanan–Koerner iterations.
fn fit_at_delay(pts: &[FrfPoint], t: f64) -> Option<(f64, f64, f64)> {
    // Unknowns x = [a0, a1, b0]: H·a0 + jωH·a1 − e^(−jωT)·b0 = ω²·H.
    let mut prev: Option<(f64, f64, f64)> = None;
    let mut out = None;
    for _ in 0..8 {
        let mut ata = [[0.0; 3]; 3];
        let mut atb = [0.0; 3];
        for q in pts {
            let w = q.omega();
            let (hr, hi) = (q.re, q.im);
            let (s, c) = (-w * t).sin_cos();
            // Weight: 1/|H·D_prev| turns the equation error into ≈ relative error.
            let dmag = match prev {
                Some((_, a1, a0)) => (a0 - w * w).hypot(a1 * w),
                None => w * w + 1.0,
            };
            let wt = 1.0 / (dmag * q.magnitude());
            let rows = [
                ([hr, -w * hi, -c], w * w * hr),
                ([hi, w * hr, -s], w * w * hi),
            ];
            for (a, b) in rows {
                let a = [a[0] * wt, a[1] * wt, a[2] * wt];
                let b = b * wt;
                for i in 0..3 {
                    for j in 0..3 {
                        ata[i][j] += a[i] * a[j];
                    }
                    atb[i] += a[i] * b;
                }
            }
        }
        let x = solve3(ata, atb)?;
        let p = (x[2], x[1], x[0]);
        prev = Some(p);
        out = Some(p);
    }
    out
}

/// Fit G(s) to the points: delay scanned over 0..`max_delay_s`, then refined.
pub fn fit(pts: &[FrfPoint], max_delay_s: f64) -> Result<FrfFit, FrfError> {
    if pts.len() < 3 {
        return Err(bad(
            "frequency response",
            format!(
                "{} points are too few to fit b0, a1, a0 and a delay (at least 3)",
                pts.len()
            ),
        ));
    }
    if !(max_delay_s.is_finite() && max_delay_s > 0.0) {
        return Err(bad(
            "max delay",
            format!("{max_delay_s} s must be positive"),
        ));
    }
    let cost = |t: f64| -> f64 {
        match fit_at_delay(pts, t) {
            Some(p) if p.0 > 0.0 && p.2 > 0.0 => rel_errors(pts, p, t).iter().map(|e| e * e).sum(),
            _ => f64::INFINITY,
        }
    };
    let steps = 400;
    let dt = max_delay_s / steps as f64;
    let (mut best_i, mut best) = (0, f64::INFINITY);
    for i in 0..=steps {
        let c = cost(i as f64 * dt);
        if c < best {
            best = c;
            best_i = i;
        }
    }
    if !best.is_finite() {
        return Err(bad(
            "frequency response",
            "no second-order model with a positive gain fits these points",
        ));
    }
    // Golden section on the bracket around the best scan point.
    let (mut a, mut b) = (
        (best_i as f64 - 1.0).max(0.0) * dt,
        (best_i as f64 + 1.0) * dt,
    );
    let g = (5.0_f64.sqrt() - 1.0) / 2.0;
    let (mut c, mut d) = (b - g * (b - a), a + g * (b - a));
    let (mut fc, mut fd) = (cost(c), cost(d));
    for _ in 0..80 {
        if fc < fd {
            b = d;
            d = c;
            fd = fc;
            c = b - g * (b - a);
            fc = cost(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + g * (b - a);
            fd = cost(d);
        }
    }
    let t = 0.5 * (a + b);
    let p = fit_at_delay(pts, t).ok_or_else(|| bad("frequency response", "singular fit"))?;
    let e = rel_errors(pts, p, t);
    let rms = (e.iter().map(|v| v * v).sum::<f64>() / e.len() as f64).sqrt();
    let max = e.iter().cloned().fold(0.0_f64, f64::max);
    let (b0, a1, a0) = p;
    if !(a0 > 0.0 && a1 > 0.0 && b0 > 0.0) {
        return Err(bad(
            "frequency response",
            format!("the fit is not a stable positive-gain plant (b0 {b0}, a1 {a1}, a0 {a0})"),
        ));
    }
    Ok(FrfFit {
        b0,
        a1,
        a0,
        delay_s: t,
        natural_frequency: a0.sqrt(),
        damping: a1 / (2.0 * a0.sqrt()),
        dc_gain: b0 / a0,
        rms_error_pct: 100.0 * rms,
        max_error_pct: 100.0 * max,
        points: pts.len(),
    })
}

/// Detect, estimate and fit in one go. Returns the points and the fit.
pub fn identify(
    input: &[f64],
    output: &[f64],
    rate_hz: f64,
    settle_s: f64,
    max_delay_s: f64,
) -> Result<(Vec<FrfPoint>, FrfFit), FrfError> {
    check(input, output, rate_hz)?;
    let segs = detect_segments(input, rate_hz)?;
    let pts = estimate(input, output, rate_hz, &segs, settle_s)?;
    let f = fit(&pts, max_delay_s)?;
    Ok((pts, f))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levy_is_exact_on_exact_points() {
        let (b0, a1, a0, t) = (45.57, 737.9, 5.439e5, 0.002);
        let pts: Vec<FrfPoint> = [1.0, 5.0, 20.0, 60.0, 120.0, 200.0, 300.0]
            .iter()
            .map(|&f| {
                let (re, im) = model(b0, a1, a0, t, 2.0 * PI * f);
                FrfPoint {
                    freq_hz: f,
                    re,
                    im,
                    input_amplitude: 1.0,
                    periods: 10,
                }
            })
            .collect();
        let fit = fit(&pts, 0.01).unwrap();
        assert!((fit.delay_s - t).abs() < 1e-7, "{fit:?}");
        assert!((fit.a0 / a0 - 1.0).abs() < 1e-5, "{fit:?}");
        assert!((fit.a1 / a1 - 1.0).abs() < 1e-5, "{fit:?}");
        assert!((fit.b0 / b0 - 1.0).abs() < 1e-5, "{fit:?}");
        assert!(fit.max_error_pct < 1e-3);
    }

    #[test]
    fn too_few_points_and_flat_inputs_are_refused() {
        assert!(fit(&[], 0.01).unwrap_err().to_string().contains("too few"));
        let e = detect_segments(&[1.0; 100], 2000.0).unwrap_err();
        assert!(e.to_string().contains("oscillate"), "{e}");
    }
}
