//! KP hysteresis identification from a current-mode run (docs/control.md §2).
//!
//! The run is quasi-static (the seed: a 0.1 Hz, 5 A triangle, ideally several
//! decreasing amplitudes), so the plant G(s) of docs/control.md §1 acts as its DC gain κ and a
//! lag: x(t + d) ≈ κ·H(u(t)) with d = round((T + a1/a0)·rate) samples — the dead
//! time T plus the low-frequency group delay a1/a0 of the second-order part.
//!
//! Hysteresis is rate-independent, so the samples are reduced before fitting: runs
//! of consecutive samples along which the current is monotone and moves less than a
//! step Δ (chosen so that about `rows` groups remain) become one row, the mean of the
//! aligned positions against the operators evaluated at the group's mean current from
//! the exact operator state where the run began. Reversals always end a group, so the
//! operator memory is carried exactly (the play is exact at every extremum). The
//! actuator is assumed at rest (every operator retracted, docs/control.md §2) when the run starts.
//!
//! Two fits: [`fit_operators`] — N operators (α, β, γ each; m fixed), the thresholds
//! by a coordinate (pattern) search and the weights by NNLS at every candidate — and
//! [`fit_grid`] — a Preisach-plane grid of thresholds α ≥ β fixed on n points, the
//! weights by NNLS ([`super::nnls`]). Errors are reported on the rows, in metres and
//! in % of the stroke (the range of the rows' positions).

use std::fmt;

use super::nnls::NormalEquations;
use crate::model::kp::grid_operators;
use crate::model::{KpHysteresis, KpOperator, PlantModel};

/// A fit whose RMS error exceeds this share of the measured positions' own RMS
/// deviation from their mean (R² below 0.75) explains too little of the run to be
/// used: `msmctl identify hysteresis` refuses it (unless told to accept it), %.
pub const MAX_RELATIVE_RMS_PCT: f64 = 50.0;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum IdentifyError {
    #[error("{what}: {why}")]
    BadInput { what: &'static str, why: String },
}

fn bad(what: &'static str, why: impl Into<String>) -> IdentifyError {
    IdentifyError::BadInput {
        what,
        why: why.into(),
    }
}

/// The lag of the quasi-static response of `plant` in whole samples at `rate_hz`:
/// round((T + a1/a0)·rate).
pub fn quasi_static_delay(plant: &PlantModel, rate_hz: f64) -> usize {
    ((plant.delay_s + plant.g.a1 / plant.g.a0) * rate_hz)
        .round()
        .max(0.0) as usize
}

/// How to reduce a run to quasi-static rows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QuasiStaticOptions {
    /// κ = G(0), m per A-eq.
    pub dc_gain: f64,
    /// Position samples lag the current by this many samples.
    pub delay_samples: usize,
    /// About this many rows are kept.
    pub rows: usize,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Group {
    /// Mean current of the group, A.
    u_mean: f64,
    /// Last current of the group, A: the operator states move on from here.
    u_end: f64,
    /// Mean aligned position, m.
    x_mean: f64,
    /// Samples in the group.
    count: f64,
}

/// A run reduced to quasi-static rows, ready for the fits.
#[derive(Debug, Clone, PartialEq)]
pub struct QuasiStatic {
    groups: Vec<Group>,
    /// κ used to scale H into metres.
    pub dc_gain: f64,
    /// Lowest and highest current of the run, A.
    pub current_min: f64,
    pub current_max: f64,
    /// Samples represented by the rows.
    pub samples: usize,
    /// The grouping step Δ, A.
    pub step_a: f64,
}

/// Reduce (current, position) samples of a current-mode run at `rate_hz` to rows.
pub fn quasi_static(
    current: &[f64],
    position: &[f64],
    rate_hz: f64,
    opts: &QuasiStaticOptions,
) -> Result<QuasiStatic, IdentifyError> {
    if current.len() != position.len() {
        return Err(bad(
            "samples",
            format!(
                "{} currents but {} positions",
                current.len(),
                position.len()
            ),
        ));
    }
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(bad("rate_hz", format!("{rate_hz} must be positive")));
    }
    if !(opts.dc_gain.is_finite() && opts.dc_gain > 0.0) {
        return Err(bad("dc_gain", format!("{} must be positive", opts.dc_gain)));
    }
    if opts.rows < 10 {
        return Err(bad(
            "rows",
            format!("{} is too few (at least 10)", opts.rows),
        ));
    }
    if let Some(i) = current.iter().position(|v| !v.is_finite()) {
        return Err(bad("current", format!("sample {i} is {}", current[i])));
    }
    if let Some(i) = position.iter().position(|v| !v.is_finite()) {
        return Err(bad("position", format!("sample {i} is {}", position[i])));
    }
    let d = opts.delay_samples;
    if current.len() < d + 100 {
        return Err(bad(
            "samples",
            format!(
                "{} samples are too few for a delay of {d} samples (need at least {})",
                current.len(),
                d + 100
            ),
        ));
    }
    let n = current.len() - d;
    let u = &current[..n];
    let travel: f64 = u.windows(2).map(|w| (w[1] - w[0]).abs()).sum::<f64>() + u[0].abs();
    let (lo, hi) = u
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    if hi - lo <= 1e-9 {
        return Err(bad(
            "current",
            format!("does not move (stays at {lo} A): nothing to identify"),
        ));
    }
    let step = travel / opts.rows as f64;
    let mut groups = Vec::with_capacity(opts.rows * 2 + 16);
    let mut anchor = 0.0_f64;
    let (mut first, mut last, mut sum_u, mut sum_x, mut count, mut dir) =
        (u[0], u[0], 0.0, 0.0, 0usize, 0.0_f64);
    let sign = |v: f64| {
        if v > 0.0 {
            1.0
        } else if v < 0.0 {
            -1.0
        } else {
            0.0
        }
    };
    for k in 0..n {
        let v = u[k];
        let mv = sign(v - if count == 0 { anchor } else { last });
        let joins = count > 0 && (dir == 0.0 || mv == 0.0 || mv == dir) && (v - first).abs() < step;
        if count > 0 && !joins {
            groups.push(Group {
                u_mean: sum_u / count as f64,
                u_end: last,
                x_mean: sum_x / count as f64,
                count: count as f64,
            });
            anchor = last;
            count = 0;
            sum_u = 0.0;
            sum_x = 0.0;
            dir = 0.0;
        }
        if count == 0 {
            first = v;
            dir = sign(v - anchor);
        } else if dir == 0.0 {
            dir = sign(v - last);
        }
        sum_u += v;
        sum_x += position[k + d];
        last = v;
        count += 1;
    }
    groups.push(Group {
        u_mean: sum_u / count as f64,
        u_end: last,
        x_mean: sum_x / count as f64,
        count: count as f64,
    });
    Ok(QuasiStatic {
        groups,
        dc_gain: opts.dc_gain,
        current_min: lo,
        current_max: hi,
        samples: n,
        step_a: step,
    })
}

impl QuasiStatic {
    pub fn rows(&self) -> usize {
        self.groups.len()
    }

    /// Accumulate the NNLS problem for operators `ops` with unknown weights γ ≥ 0.
    fn normal_equations(&self, ops: &[KpOperator]) -> NormalEquations {
        let mut ne = NormalEquations::new(ops.len());
        let mut p: Vec<f64> = ops.iter().map(|o| -o.m).collect();
        let mut a = vec![0.0; ops.len()];
        for g in &self.groups {
            for ((ai, pi), o) in a.iter_mut().zip(p.iter_mut()).zip(ops) {
                *ai = self.dc_gain * (o.next_state(*pi, g.u_mean) + o.m);
                *pi = o.next_state(*pi, g.u_end);
            }
            ne.add_row(&a, g.x_mean, g.count);
        }
        ne
    }

    /// The NNLS problem for operators `ops` with unknown weights γ ≥ 0 on these rows
    /// (the rows' positions against each operator's output times κ), for fits that add
    /// their own penalty rows (the commissioning candidates, docs/control.md §9).
    pub fn normal_equations_for(&self, ops: &[KpOperator]) -> NormalEquations {
        self.normal_equations(ops)
    }

    /// Model positions at the rows for a complete KP model (its own γ), m.
    fn predict(&self, h: &KpHysteresis) -> Vec<f64> {
        let mut h = h.clone();
        h.reset();
        self.groups
            .iter()
            .map(|g| {
                let y = self.dc_gain * h.evaluate(g.u_mean);
                h.update(g.u_end);
                y
            })
            .collect()
    }

    /// Fit error of a model on these rows.
    pub fn error(&self, h: &KpHysteresis) -> FitError {
        let pred = self.predict(h);
        let (mut sw, mut se2, mut emax) = (0.0, 0.0, 0.0_f64);
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (g, y) in self.groups.iter().zip(&pred) {
            let e = y - g.x_mean;
            sw += g.count;
            se2 += g.count * e * e;
            emax = emax.max(e.abs());
            lo = lo.min(g.x_mean);
            hi = hi.max(g.x_mean);
        }
        let stroke = (hi - lo).max(f64::MIN_POSITIVE);
        let rms = (se2 / sw).sqrt();
        let mean = self.groups.iter().map(|g| g.count * g.x_mean).sum::<f64>() / sw;
        let spread = (self
            .groups
            .iter()
            .map(|g| g.count * (g.x_mean - mean).powi(2))
            .sum::<f64>()
            / sw)
            .sqrt()
            .max(f64::MIN_POSITIVE);
        let relative = rms / spread;
        FitError {
            rms_m: rms,
            max_m: emax,
            stroke_m: stroke,
            rms_pct: 100.0 * rms / stroke,
            max_pct: 100.0 * emax / stroke,
            relative_rms_pct: 100.0 * relative,
            r_squared: 1.0 - relative * relative,
        }
    }
}

/// RMS and max error of a hysteresis fit on the quasi-static rows.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FitError {
    pub rms_m: f64,
    pub max_m: f64,
    /// Range of the measured (row) positions, m.
    pub stroke_m: f64,
    pub rms_pct: f64,
    pub max_pct: f64,
    /// RMS error over the RMS deviation of the measured positions from their mean, %.
    pub relative_rms_pct: f64,
    /// 1 − (relative RMS)²: the share of the positions' variance the fit explains.
    pub r_squared: f64,
}

impl FitError {
    /// Whether the fit explains the run well enough to be used
    /// ([`MAX_RELATIVE_RMS_PCT`]).
    pub fn is_usable(&self) -> bool {
        self.relative_rms_pct <= MAX_RELATIVE_RMS_PCT
    }
}

/// An identified KP model, printable as the `[model]` TOML (docs/config.md).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct HysteresisFit {
    pub alpha: Vec<f64>,
    pub beta: Vec<f64>,
    pub gamma: Vec<f64>,
    pub m: Vec<f64>,
    pub dc_gain: f64,
    pub error: FitError,
    /// Rows the fit used and the samples they stand for.
    pub rows: usize,
    pub samples: usize,
    /// "operators" or "grid".
    pub kind: &'static str,
}

impl HysteresisFit {
    pub fn hysteresis(&self) -> KpHysteresis {
        KpHysteresis::new(
            (0..self.alpha.len())
                .map(|i| {
                    KpOperator::from_crossings(
                        self.alpha[i],
                        self.beta[i],
                        self.gamma[i],
                        self.m[i],
                    )
                })
                .collect(),
        )
    }

    /// The `[model]` lines with the fit error as a comment.
    pub fn toml(&self) -> String {
        let list = |v: &[f64], e: bool| {
            v.iter()
                .map(|&x| {
                    if e && x != 0.0 && x.abs() < 1e-2 {
                        format!("{x:.6e}")
                    } else {
                        format!("{x:.6}")
                    }
                })
                .collect::<Vec<_>>()
                .join(", ")
        };
        format!(
            "# KP fit ({}, {} operators) on {} rows from {} samples: error RMS {:.2} um ({:.2} % of stroke, R² {:.4}), max {:.2} um ({:.2} %), stroke {:.1} um\n[model]\ndc_gain = {:.6e}\nalpha = [{}]\nbeta = [{}]\ngamma = [{}]\nm = [{}]\n",
            self.kind,
            self.alpha.len(),
            self.rows,
            self.samples,
            self.error.rms_m * 1e6,
            self.error.rms_pct,
            self.error.r_squared,
            self.error.max_m * 1e6,
            self.error.max_pct,
            self.error.stroke_m * 1e6,
            self.dc_gain,
            list(&self.alpha, false),
            list(&self.beta, false),
            list(&self.gamma, true),
            list(&self.m, false)
        )
    }
}

impl fmt::Display for HysteresisFit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.toml())
    }
}

/// Weights by NNLS for fixed thresholds; returns (γ, weighted SSE).
fn weights(qs: &QuasiStatic, ops: &[KpOperator]) -> (Vec<f64>, f64) {
    let ne = qs.normal_equations(ops);
    let x = ne.solve_nonnegative();
    let r = ne.residual(&x);
    (x, r)
}

fn build(thresholds: &[f64], m: f64) -> Vec<KpOperator> {
    thresholds
        .chunks(2)
        .map(|ab| KpOperator::from_crossings(ab[0], ab[1], 1.0, m))
        .collect()
}

/// Fit `n` KP operators with saturation `m` (the seed: N = 3, m = 0.72): α, β by a
/// coordinate search from each start in `starts` (each a list of (α, β)) and from an
/// even spread over the current range; γ by NNLS. With `fit_m` a common m is searched
/// too, starting from `m`.
pub fn fit_operators(
    qs: &QuasiStatic,
    n: usize,
    m: f64,
    fit_m: bool,
    starts: &[Vec<(f64, f64)>],
) -> Result<HysteresisFit, IdentifyError> {
    if n == 0 || n > 32 {
        return Err(bad("operators", format!("{n} must be 1..=32")));
    }
    if !(m.is_finite() && m > 0.0) {
        return Err(bad("m", format!("{m} must be positive")));
    }
    let (lo, hi) = (qs.current_min, qs.current_max);
    let range = hi - lo;
    let mut all_starts: Vec<Vec<f64>> = starts
        .iter()
        .filter(|s| s.len() == n)
        .map(|s| s.iter().flat_map(|&(a, b)| [a, b.min(a)]).collect())
        .collect();
    for width in [0.2, 0.1] {
        all_starts.push(
            (0..n)
                .flat_map(|i| {
                    let c = lo + range * (i + 1) as f64 / (n + 1) as f64;
                    [c + width * range / 2.0, c - width * range / 2.0]
                })
                .collect(),
        );
    }
    // The searched vector: α1, β1, …, αn, βn and, with fit_m, m last.
    let split = |t: &[f64]| -> (Vec<KpOperator>, f64) {
        let mm = if fit_m { t[2 * n] } else { m };
        (build(&t[..2 * n], mm), mm)
    };
    let objective = |t: &[f64]| weights(qs, &split(t).0).1;
    let mut best: Option<(Vec<f64>, f64)> = None;
    for start in all_starts {
        let mut t = start;
        if fit_m {
            t.push(m);
        }
        let mut f = objective(&t);
        let mut step = 0.1 * range;
        while step > 1e-6 * range {
            let mut improved = false;
            for i in 0..t.len() {
                for s in [step, -step] {
                    let mut c = t.clone();
                    c[i] += s;
                    let feasible = if i == 2 * n {
                        c[i] > 1e-3 * range
                    } else {
                        c[i - i % 2] >= c[i - i % 2 + 1]
                    };
                    if !feasible {
                        continue;
                    }
                    let fc = objective(&c);
                    if fc < f {
                        t = c;
                        f = fc;
                        improved = true;
                        break;
                    }
                }
            }
            if !improved {
                step *= 0.5;
            }
        }
        if best.as_ref().is_none_or(|(_, bf)| f < *bf) {
            best = Some((t, f));
        }
    }
    let (t, _) = best.expect("at least one start");
    let (ops, m) = split(&t);
    let (g, _) = weights(qs, &ops);
    let mut fitted: Vec<(f64, f64, f64)> = ops
        .iter()
        .zip(&g)
        .map(|(o, &g)| (o.alpha(), o.beta(), g))
        .collect();
    fitted.sort_by(|a, b| (a.0 + a.1).total_cmp(&(b.0 + b.1)));
    finish(qs, fitted, m, "operators")
}

fn finish(
    qs: &QuasiStatic,
    ops: Vec<(f64, f64, f64)>,
    m: f64,
    kind: &'static str,
) -> Result<HysteresisFit, IdentifyError> {
    if ops.is_empty() {
        return Err(bad(
            "fit",
            "every weight came out zero: the position does not follow the current",
        ));
    }
    let mut fit = HysteresisFit {
        alpha: ops.iter().map(|o| o.0).collect(),
        beta: ops.iter().map(|o| o.1).collect(),
        gamma: ops.iter().map(|o| o.2).collect(),
        m: vec![m; ops.len()],
        dc_gain: qs.dc_gain,
        error: FitError {
            rms_m: 0.0,
            max_m: 0.0,
            stroke_m: 0.0,
            rms_pct: 0.0,
            max_pct: 0.0,
            relative_rms_pct: 0.0,
            r_squared: 0.0,
        },
        rows: qs.rows(),
        samples: qs.samples,
        kind,
    };
    fit.error = qs.error(&fit.hysteresis());
    Ok(fit)
}

/// Fit a Preisach-plane grid: thresholds α ≥ β on `n` points from `lo` to `hi`
/// (as [`KpHysteresis::grid`]), every operator with saturation `m`, weights by NNLS.
/// Operators whose weight comes out zero are dropped from the result.
pub fn fit_grid(
    qs: &QuasiStatic,
    n: usize,
    lo: f64,
    hi: f64,
    m: f64,
) -> Result<HysteresisFit, IdentifyError> {
    if !(2..=200).contains(&n) {
        return Err(bad("grid", format!("{n} points must be 2..=200")));
    }
    if !(lo.is_finite() && hi.is_finite() && hi > lo) {
        return Err(bad("grid range", format!("{lo}..{hi} A is not a range")));
    }
    if !(m.is_finite() && m > 0.0) {
        return Err(bad("m", format!("{m} must be positive")));
    }
    let ops = grid_operators(lo, hi, n, 1.0, m);
    let (g, _) = weights(qs, &ops);
    let top = g.iter().cloned().fold(0.0_f64, f64::max);
    let kept: Vec<(f64, f64, f64)> = ops
        .iter()
        .zip(&g)
        .filter(|(_, &g)| g > 1e-9 * top)
        .map(|(o, &g)| (o.alpha(), o.beta(), g))
        .collect();
    finish(qs, kept, m, "grid")
}

/// A synthetic current-mode run for tests and benchmarks: drive `h` (from its present
/// state) and the plant with `current` at `rate_hz`, sample the position as the mock
/// rig does (read, then apply: docs/control.md §5) and add white noise of σ = `noise_m` from
/// [`crate::rng::Rng`] seeded with `seed`.
pub fn synthetic_run(
    h: &mut KpHysteresis,
    plant: &PlantModel,
    current: &[f64],
    rate_hz: f64,
    noise_m: f64,
    seed: u64,
) -> Vec<f64> {
    let mut p = plant.discretize(1.0 / rate_hz);
    let mut rng = crate::rng::Rng::new(seed);
    current
        .iter()
        .map(|&u| {
            let x = p.output() + noise_m * rng.gaussian();
            p.advance(h.update(u));
            x
        })
        .collect()
}

/// The seed's identification excitation generalised: one triangle
/// from `low` up to each amplitude in `peaks` and back, each lasting `period_s`.
pub fn triangle_sequence(low: f64, peaks: &[f64], period_s: f64, rate_hz: f64) -> Vec<f64> {
    let n = (period_s * rate_hz).round() as usize;
    peaks
        .iter()
        .flat_map(|&a| {
            (0..n).map(move |k| {
                let ph = k as f64 / n as f64;
                low + (a - low) * if ph < 0.5 { 2.0 * ph } else { 2.0 - 2.0 * ph }
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;

    fn triangle(amplitudes: &[f64], period_s: f64, rate: f64) -> Vec<f64> {
        let n = (period_s * rate) as usize;
        amplitudes
            .iter()
            .flat_map(|&a| {
                (0..n).map(move |k| {
                    let ph = k as f64 / n as f64;
                    a * if ph < 0.5 { 2.0 * ph } else { 2.0 - 2.0 * ph }
                })
            })
            .collect()
    }

    #[test]
    fn grouping_keeps_reversals_and_counts_every_sample() {
        let u = triangle(&[5.0, 3.0], 2.0, 1000.0);
        let x: Vec<f64> = u.iter().map(|v| v * 1e-5).collect();
        let qs = quasi_static(
            &u,
            &x,
            1000.0,
            &QuasiStaticOptions {
                dc_gain: 1e-5,
                delay_samples: 0,
                rows: 200,
            },
        )
        .unwrap();
        let total: f64 = qs.groups.iter().map(|g| g.count).sum();
        assert_eq!(total as usize, u.len());
        // Both peaks end a group.
        for peak in [5.0, 3.0] {
            assert!(qs.groups.iter().any(|g| (g.u_end - peak).abs() < 1e-2));
        }
        assert!(qs.rows() >= 200 && qs.rows() < 260, "{}", qs.rows());
    }

    #[test]
    fn bad_input_names_what_is_wrong() {
        let o = QuasiStaticOptions {
            dc_gain: 1e-5,
            delay_samples: 0,
            rows: 100,
        };
        let e = quasi_static(&[0.0; 500], &[0.0; 400], 2000.0, &o).unwrap_err();
        assert!(e.to_string().contains("positions"), "{e}");
        let mut u = vec![1.0; 500];
        u[7] = f64::NAN;
        let e = quasi_static(&u, &[0.0; 500], 2000.0, &o).unwrap_err();
        assert!(
            e.to_string().contains("current") && e.to_string().contains("7"),
            "{e}"
        );
        let e = quasi_static(&[1.0; 500], &[0.0; 500], 2000.0, &o).unwrap_err();
        assert!(e.to_string().contains("does not move"), "{e}");
    }

    #[test]
    fn quasi_static_delay_of_the_seed_plant() {
        let p = PlantModel::from_config(&ModelConfig::default());
        // 2 ms + 737.9/5.439e5 s = 3.357 ms → 7 samples at 2 kHz.
        assert_eq!(quasi_static_delay(&p, 2000.0), 7);
    }
}
