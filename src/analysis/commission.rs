//! Commissioning a KP model on a rig (docs/control.md §9): an excitation that reaches the
//! interior of the Preisach plane, a separate validation excitation, and a choice among
//! candidate models by their error on the validation run the fits never see.
//!
//! - [`ExcitationSpec`] → [`Excitation`]: nested triangles 0 → A → 0 (the seed's
//!   excitation), first-order reversal curves from the top (current_max → β_r →
//!   current_max) and random-amplitude reversals, all as ramps at one slew — a sequence
//!   of `ramp` references in mode `current` ([`Excitation::references`]) or the sampled
//!   current table those ramps produce ([`Excitation::samples`]).
//! - [`Candidate`]: a Preisach-plane grid of `points` thresholds, its operators' flanks
//!   `flank` half grid steps wide, whose weights are fitted by NNLS with a smoothness
//!   penalty `smoothness`·mean(diag AᵀA)·Σ(γ_a − γ_b)² on neighbouring grid weights
//!   (stacked Tikhonov rows, [`super::nnls`]).
//! - [`commission`]: fits every candidate on the training rows, scores it on the
//!   validation rows (RMS and max, m), and picks the winner: the lowest validation RMS,
//!   except that a candidate within `tie_tolerance` of it with fewer operators wins
//!   ([`Choice`]). [`CommissionReport::shortlist`] ranks the best few for closed-loop
//!   trials.

use std::fmt;

use super::identify::{FitError, HysteresisFit, IdentifyError, QuasiStatic};
use crate::control::{Reference, ReferenceBounds, ReferenceGenerator, Violation};
use crate::model::kp::grid_operators;
use crate::model::{KpHysteresis, KpOperator};
use crate::rng::Rng;

/// Most grid points a candidate may have: 60 points are 1830 operators, whose dense
/// Gram matrix (27 MB) and coordinate-descent solve are the practical limit offline.
pub const GRID_POINTS_MAX: usize = 60;

/// The smallest move between two reversal points, as a share of `current_max`: a
/// shorter one would be a reversal the quasi-static rows cannot resolve.
const MIN_REVERSAL_SHARE: f64 = 0.02;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CommissionError {
    #[error("{what}: {why}")]
    BadInput { what: &'static str, why: String },
    #[error("excitation step {step} ({reference}) is refused: {violation}")]
    Refused {
        step: usize,
        reference: String,
        violation: Violation,
    },
    #[error(transparent)]
    Identify(#[from] IdentifyError),
}

fn bad(what: &'static str, why: impl Into<String>) -> CommissionError {
    CommissionError::BadInput {
        what,
        why: why.into(),
    }
}

/// What a commissioning excitation is made of (docs/control.md §9). All currents in
/// `0 ..= current_max`, every move a ramp at `rate_a_per_s`.
#[derive(Debug, Clone, PartialEq)]
pub struct ExcitationSpec {
    /// Highest current, A: the top of the major loop and of every reversal curve.
    pub current_max: f64,
    /// Slope of every ramp, A/s (the seed's 5 A triangle at 0.1 Hz is 1 A/s).
    pub rate_a_per_s: f64,
    /// Triangles 0 → A_k → 0: the first to `current_max`, then
    /// A_k = current_max·(k + offset)/K for k = K−1 .. 1.
    pub nested_peaks: usize,
    /// First-order reversal curves current_max → β_r → current_max with
    /// β_r = current_max·(r + offset)/R, r = R−1 .. 0.
    pub reversal_curves: usize,
    /// Random-amplitude reversals after the curves: alternately down and up, each move
    /// 5 .. 65 % of `current_max` (clamped to the range), drawn from `seed`.
    pub random_reversals: usize,
    /// Seed of the random reversals.
    pub seed: u64,
    /// Where in its spacing each reversal point lies, in (0, 1): the training and the
    /// validation excitation use different offsets, so they share no reversal point.
    pub offset: f64,
}

impl ExcitationSpec {
    /// The training excitation: 6 nested triangles, 8 reversal curves, 24 random
    /// reversals (seed 1), offset ¼.
    pub fn training(current_max: f64, rate_a_per_s: f64) -> Self {
        Self {
            current_max,
            rate_a_per_s,
            nested_peaks: 6,
            reversal_curves: 8,
            random_reversals: 24,
            seed: 1,
            offset: 0.25,
        }
    }

    /// The validation excitation: other peaks and reversal points (offset ¾), and mostly
    /// random reversals (32, seed 2) — minor loops inside the plane as in tracking. The
    /// fit never sees it.
    pub fn validation(current_max: f64, rate_a_per_s: f64) -> Self {
        Self {
            current_max,
            rate_a_per_s,
            nested_peaks: 3,
            reversal_curves: 3,
            random_reversals: 32,
            seed: 2,
            offset: 0.75,
        }
    }

    /// The excitation's reversal points, each argument checked by name.
    pub fn design(&self) -> Result<Excitation, CommissionError> {
        let cm = self.current_max;
        if !(cm.is_finite() && cm > 0.0) {
            return Err(bad(
                "current_max",
                format!("{cm} A must be a positive current"),
            ));
        }
        if !(self.rate_a_per_s.is_finite() && self.rate_a_per_s > 0.0) {
            return Err(bad(
                "rate_a_per_s",
                format!("{} A/s must be positive", self.rate_a_per_s),
            ));
        }
        if !(self.offset > 0.0 && self.offset < 1.0) {
            return Err(bad(
                "offset",
                format!("{} must be inside (0, 1)", self.offset),
            ));
        }
        for (what, n) in [
            ("nested_peaks", self.nested_peaks),
            ("reversal_curves", self.reversal_curves),
            ("random_reversals", self.random_reversals),
        ] {
            if n > 1000 {
                return Err(bad(what, format!("{n} is more than 1000")));
            }
        }
        if self.nested_peaks + self.reversal_curves + self.random_reversals == 0 {
            return Err(bad(
                "excitation",
                "has no triangles, reversal curves or random reversals",
            ));
        }
        let mut w = Waypoints::new(cm);
        let k = self.nested_peaks;
        if k > 0 {
            w.push(cm);
            w.push(0.0);
            for j in (1..k).rev() {
                w.push(cm * (j as f64 + self.offset) / k as f64);
                w.push(0.0);
            }
        }
        let r = self.reversal_curves;
        if r > 0 {
            w.push(cm);
            for j in (0..r).rev() {
                w.push(cm * (j as f64 + self.offset) / r as f64);
                w.push(cm);
            }
        }
        let mut rng = Rng::new(self.seed);
        let mut down = w.last() > 0.5 * cm;
        for _ in 0..self.random_reversals {
            let step = cm * (0.05 + 0.6 * rng.uniform());
            let from = w.last();
            let to = if down { from - step } else { from + step };
            w.push(to.clamp(0.0, cm));
            down = !down;
        }
        w.push(0.0);
        Ok(Excitation {
            waypoints: w.points,
            rate_a_per_s: self.rate_a_per_s,
            current_max: cm,
        })
    }
}

/// Reversal points, each at least [`MIN_REVERSAL_SHARE`] of the range from the last.
struct Waypoints {
    points: Vec<f64>,
    min_move: f64,
}

impl Waypoints {
    fn new(current_max: f64) -> Self {
        Self {
            points: Vec::new(),
            min_move: MIN_REVERSAL_SHARE * current_max,
        }
    }

    /// The present current: the excitation starts at rest, 0 A.
    fn last(&self) -> f64 {
        self.points.last().copied().unwrap_or(0.0)
    }

    fn push(&mut self, u: f64) {
        if (u - self.last()).abs() >= self.min_move {
            self.points.push(u);
        }
    }
}

/// A commissioning excitation: ramps through `waypoints` at `rate_a_per_s`, from 0 A and
/// back to 0 A, in mode `current`.
#[derive(Debug, Clone, PartialEq)]
pub struct Excitation {
    /// The currents the ramps go to, in order, A; the last is 0.
    pub waypoints: Vec<f64>,
    /// A/s.
    pub rate_a_per_s: f64,
    /// A.
    pub current_max: f64,
}

impl Excitation {
    /// The `ramp` references that run it, in order (docs/control.md §7), each to be set
    /// when the one before has finished.
    pub fn references(&self) -> Vec<Reference> {
        self.waypoints
            .iter()
            .map(|&value| Reference::Ramp {
                value,
                rate: self.rate_a_per_s,
            })
            .collect()
    }

    /// How long the ramps take, s.
    pub fn duration_s(&self) -> f64 {
        let mut from = 0.0;
        let mut travel = 0.0;
        for &u in &self.waypoints {
            travel += (u - from).abs();
            from = u;
        }
        travel / self.rate_a_per_s
    }

    /// Check every reference against the daemon's bounds in mode `current` (the span
    /// 0 .. current_max and the steepest ramp): the first refused step is named.
    pub fn check(&self, bounds: &ReferenceBounds) -> Result<(), CommissionError> {
        for (step, r) in self.references().into_iter().enumerate() {
            r.check(bounds)
                .map_err(|violation| CommissionError::Refused {
                    step,
                    reference: r.describe(),
                    violation,
                })?;
        }
        Ok(())
    }

    /// The current reference at every control cycle at `rate_hz`, as the daemon's
    /// reference generator produces it when each ramp is set at the cycle after the
    /// one before reached its value (docs/control.md §7).
    pub fn samples(&self, rate_hz: f64) -> Vec<f64> {
        let ts = 1.0 / rate_hz;
        let mut gen = ReferenceGenerator::new(ts, 0.0);
        let mut out =
            Vec::with_capacity((self.duration_s() * rate_hz) as usize + 2 * self.waypoints.len());
        let mut seq = 0u64;
        for r in self.references() {
            gen.set(r, seq);
            loop {
                out.push(gen.value(seq));
                let done = gen.finished(seq);
                seq += 1;
                if done {
                    break;
                }
            }
        }
        out
    }
}

/// One candidate model: a Preisach-plane grid of `points` thresholds (as
/// [`KpHysteresis::grid`]) whose operators' flanks are `flank` times half the grid step
/// wide on each side, and whose weights minimise the training error plus
/// `smoothness`·mean(diag AᵀA)·Σ (γ_a − γ_b)² over neighbouring grid weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    pub points: usize,
    /// Relative smoothness weight λ; 0: plain NNLS.
    pub smoothness: f64,
    /// The operators' saturation m in units of half the grid step: 1 makes the flanks
    /// tile the grid (as `identify --grid`); more makes neighbouring flanks overlap, a
    /// smoother H whose slope the feedforward follows better (docs/control.md §9).
    pub flank: f64,
}

impl Candidate {
    /// A grid of `points` with flanks that tile it (`flank` 1).
    pub fn grid(points: usize, smoothness: f64) -> Self {
        Self {
            points,
            smoothness,
            flank: 1.0,
        }
    }

    /// Each field in its range, checked by name (before anything moves: `msmctl
    /// commission` checks `--candidates` before the excitations).
    pub fn check(&self) -> Result<(), CommissionError> {
        if !(2..=GRID_POINTS_MAX).contains(&self.points) {
            return Err(bad(
                "candidate points",
                format!("{} must be 2..={GRID_POINTS_MAX}", self.points),
            ));
        }
        if !(self.flank.is_finite() && (FLANK_MIN..=FLANK_MAX).contains(&self.flank)) {
            return Err(bad(
                "candidate flank",
                format!(
                    "{} must be {FLANK_MIN} ..= {FLANK_MAX} (half grid steps)",
                    self.flank
                ),
            ));
        }
        if !(self.smoothness.is_finite() && self.smoothness >= 0.0) {
            return Err(bad(
                "candidate smoothness",
                format!("{} must be finite and ≥ 0", self.smoothness),
            ));
        }
        Ok(())
    }

    /// Operators of the grid before zero weights are dropped: n(n+1)/2.
    pub fn grid_operators(&self) -> usize {
        self.points * (self.points + 1) / 2
    }

    pub fn label(&self) -> String {
        let flank = if self.flank == 1.0 {
            String::new()
        } else {
            format!(" m×{}", self.flank)
        };
        if self.smoothness > 0.0 {
            format!("grid {}{flank} λ={:.0e}", self.points, self.smoothness)
        } else {
            format!("grid {}{flank} λ=0", self.points)
        }
    }
}

/// The default candidate set: grids of 4 .. 30 points with flanks that tile them, each
/// unregularised and with smoothness 1e-5, 1e-4 and 1e-3; and grids of 20, 30 and 40
/// points with flanks three times as wide, unregularised and with smoothness 1e-4.
pub fn default_candidates() -> Vec<Candidate> {
    let mut v = Vec::new();
    for points in [4, 6, 8, 10, 12, 16, 20, 30] {
        for smoothness in [0.0, 1e-5, 1e-4, 1e-3] {
            v.push(Candidate::grid(points, smoothness));
        }
    }
    for points in [20, 30, 40] {
        for smoothness in [0.0, 1e-4] {
            v.push(Candidate {
                flank: WIDE_FLANK,
                ..Candidate::grid(points, smoothness)
            });
        }
    }
    v
}

/// The flank factor of the default set's wide-flank grids.
pub const WIDE_FLANK: f64 = 3.0;

/// The range of [`Candidate::flank`]: below half a step the flanks leave gaps of zero
/// slope between the thresholds; above 10 steps an operator spans most of the range.
pub const FLANK_MIN: f64 = 0.5;
pub const FLANK_MAX: f64 = 20.0;

/// Fit one candidate on the training rows over thresholds `lo ..= hi`, A. Operators whose
/// weight comes out zero are dropped from the result.
pub fn fit_candidate(
    train: &QuasiStatic,
    c: &Candidate,
    lo: f64,
    hi: f64,
) -> Result<HysteresisFit, CommissionError> {
    c.check()?;
    if !(lo.is_finite() && hi.is_finite() && hi > lo) {
        return Err(bad("grid range", format!("{lo} .. {hi} A is not a range")));
    }
    let n = c.points;
    let m = c.flank * (hi - lo) / (n - 1) as f64 / 2.0;
    let ops = grid_operators(lo, hi, n, 1.0, m);
    let mut ne = train.normal_equations_for(&ops);
    let w = c.smoothness * ne.diagonal_mean();
    if w > 0.0 {
        // grid_operators orders (α_i, β_j), j ≤ i, as i(i+1)/2 + j.
        let index = |i: usize, j: usize| i * (i + 1) / 2 + j;
        for i in 0..n {
            for j in 0..=i {
                if i + 1 < n {
                    ne.add_difference(index(i, j), index(i + 1, j), w);
                }
                if j < i {
                    ne.add_difference(index(i, j), index(i, j + 1), w);
                }
            }
        }
    }
    let g = ne.solve_nonnegative();
    let top = g.iter().cloned().fold(0.0_f64, f64::max);
    let kept: Vec<(f64, f64, f64)> = ops
        .iter()
        .zip(&g)
        .filter(|(_, &g)| g > 1e-9 * top)
        .map(|(o, &g)| (o.alpha(), o.beta(), g))
        .collect();
    if kept.is_empty() {
        return Err(bad(
            "fit",
            "every weight came out zero: the position does not follow the current",
        ));
    }
    let h = KpHysteresis::new(
        kept.iter()
            .map(|&(a, b, g)| KpOperator::from_crossings(a, b, g, m))
            .collect(),
    );
    let fit = HysteresisFit {
        alpha: kept.iter().map(|o| o.0).collect(),
        beta: kept.iter().map(|o| o.1).collect(),
        gamma: kept.iter().map(|o| o.2).collect(),
        m: vec![m; kept.len()],
        dc_gain: train.dc_gain,
        error: train.error(&h),
        rows: train.rows(),
        samples: train.samples,
        kind: "grid",
    };
    Ok(fit)
}

/// How [`commission`] chooses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SelectOptions {
    /// Thresholds of every grid span `lo ..= hi`, A (usually 0 .. current_max).
    pub lo: f64,
    pub hi: f64,
    /// Candidates whose validation RMS is within this share of the lowest tie; among
    /// them the one with the fewest operators wins (0.05 = 5 %).
    pub tie_tolerance: f64,
}

impl SelectOptions {
    /// Grids over `lo ..= hi` A, ties within 5 %.
    pub fn over(lo: f64, hi: f64) -> Self {
        Self {
            lo,
            hi,
            tie_tolerance: 0.05,
        }
    }
}

/// One candidate's fit and scores.
#[derive(Debug, Clone, PartialEq)]
pub struct CandidateScore {
    pub candidate: Candidate,
    /// Operators of the fitted model (nonzero weights).
    pub operators: usize,
    /// Error on the training rows.
    pub training: FitError,
    /// Error on the validation rows.
    pub validation: FitError,
    pub fit: HysteresisFit,
}

/// Why the winner won.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Choice {
    /// It has the lowest validation RMS of all.
    LowestValidationRms,
    /// Its validation RMS is within the tie tolerance of the lowest (candidate index
    /// `lowest`), and it has fewer operators.
    FewerOperatorsWithinTolerance { lowest: usize },
}

/// Every candidate's training and validation error, the seed table's, and the choice.
#[derive(Debug, Clone, PartialEq)]
pub struct CommissionReport {
    pub candidates: Vec<CandidateScore>,
    /// The model commissioning starts from (`[model]`) on the same rows.
    pub seed_training: FitError,
    pub seed_validation: FitError,
    /// Index into `candidates`.
    pub winner: usize,
    pub choice: Choice,
    pub tie_tolerance: f64,
    /// Candidate indices, best first: the winner, then by validation RMS.
    pub ranking: Vec<usize>,
}

/// Fit every candidate on `train`, score it on `valid` (rows of a run the fits never
/// see) and choose (docs/control.md §9). `seed` is scored on both for comparison.
pub fn commission(
    train: &QuasiStatic,
    valid: &QuasiStatic,
    candidates: &[Candidate],
    seed: &KpHysteresis,
    opts: &SelectOptions,
) -> Result<CommissionReport, CommissionError> {
    if candidates.is_empty() {
        return Err(bad("candidates", "none given"));
    }
    if !(opts.tie_tolerance.is_finite() && (0.0..=1.0).contains(&opts.tie_tolerance)) {
        return Err(bad(
            "tie_tolerance",
            format!("{} must be a share in [0, 1]", opts.tie_tolerance),
        ));
    }
    if train.dc_gain != valid.dc_gain {
        return Err(bad(
            "validation rows",
            format!(
                "were reduced with κ = {:e} m/A-eq, the training rows with {:e}",
                valid.dc_gain, train.dc_gain
            ),
        ));
    }
    let mut scores = Vec::with_capacity(candidates.len());
    for c in candidates {
        let fit = fit_candidate(train, c, opts.lo, opts.hi)?;
        let h = fit.hysteresis();
        scores.push(CandidateScore {
            candidate: *c,
            operators: fit.alpha.len(),
            training: fit.error,
            validation: valid.error(&h),
            fit,
        });
    }
    let mut by_rms: Vec<usize> = (0..scores.len()).collect();
    by_rms.sort_by(|&a, &b| {
        scores[a]
            .validation
            .rms_m
            .total_cmp(&scores[b].validation.rms_m)
            .then(scores[a].operators.cmp(&scores[b].operators))
    });
    let lowest = by_rms[0];
    let bound = scores[lowest].validation.rms_m * (1.0 + opts.tie_tolerance);
    let winner = by_rms
        .iter()
        .copied()
        .filter(|&i| scores[i].validation.rms_m <= bound)
        .min_by(|&a, &b| {
            scores[a].operators.cmp(&scores[b].operators).then(
                scores[a]
                    .validation
                    .rms_m
                    .total_cmp(&scores[b].validation.rms_m),
            )
        })
        .unwrap_or(lowest);
    let choice = if winner == lowest {
        Choice::LowestValidationRms
    } else {
        Choice::FewerOperatorsWithinTolerance { lowest }
    };
    let mut ranking = vec![winner];
    ranking.extend(by_rms.into_iter().filter(|&i| i != winner));
    Ok(CommissionReport {
        candidates: scores,
        seed_training: train.error(seed),
        seed_validation: valid.error(seed),
        winner,
        choice,
        tie_tolerance: opts.tie_tolerance,
        ranking,
    })
}

impl CommissionReport {
    pub fn winner(&self) -> &CandidateScore {
        &self.candidates[self.winner]
    }

    /// The best `k` candidates for closed-loop trials on the rig, winner first.
    pub fn shortlist(&self, k: usize) -> Vec<&CandidateScore> {
        self.ranking
            .iter()
            .take(k)
            .map(|&i| &self.candidates[i])
            .collect()
    }

    /// One sentence: why the winner won.
    pub fn reason(&self) -> String {
        let w = self.winner();
        match self.choice {
            Choice::LowestValidationRms => {
                let next = self
                    .ranking
                    .get(1)
                    .map(|&i| {
                        let c = &self.candidates[i];
                        format!(
                            "; next {} at {:.2} um",
                            c.candidate.label(),
                            c.validation.rms_m * 1e6
                        )
                    })
                    .unwrap_or_default();
                format!(
                    "{} ({} operators) has the lowest validation RMS, {:.2} um{next}",
                    w.candidate.label(),
                    w.operators,
                    w.validation.rms_m * 1e6
                )
            }
            Choice::FewerOperatorsWithinTolerance { lowest } => {
                let l = &self.candidates[lowest];
                format!(
                    "{} ({} operators, validation RMS {:.2} um) is within {:.0} % of the lowest, \
                     {} ({} operators, {:.2} um), with fewer operators",
                    w.candidate.label(),
                    w.operators,
                    w.validation.rms_m * 1e6,
                    self.tie_tolerance * 100.0,
                    l.candidate.label(),
                    l.operators,
                    l.validation.rms_m * 1e6
                )
            }
        }
    }
}

impl fmt::Display for CommissionReport {
    /// The candidate table (errors in µm), the seed table's errors and the reason.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{:<20} {:>9} {:>11} {:>11} {:>11} {:>11}",
            "candidate", "operators", "train rms", "train max", "valid rms", "valid max"
        )?;
        let row = |f: &mut fmt::Formatter<'_>,
                   label: &str,
                   ops: usize,
                   t: &FitError,
                   v: &FitError,
                   mark: &str| {
            writeln!(
                f,
                "{label:<20} {ops:>9} {:>11.2} {:>11.2} {:>11.2} {:>11.2}{mark}",
                t.rms_m * 1e6,
                t.max_m * 1e6,
                v.rms_m * 1e6,
                v.max_m * 1e6
            )
        };
        for (i, c) in self.candidates.iter().enumerate() {
            let mark = if i == self.winner { "  <- winner" } else { "" };
            row(
                f,
                &c.candidate.label(),
                c.operators,
                &c.training,
                &c.validation,
                mark,
            )?;
        }
        row(
            f,
            "seed [model]",
            0,
            &self.seed_training,
            &self.seed_validation,
            "",
        )?;
        writeln!(f, "{}", self.reason())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_excitations_stay_in_range_and_share_no_reversal_point() {
        let t = ExcitationSpec::training(5.0, 1.0).design().unwrap();
        let v = ExcitationSpec::validation(5.0, 1.0).design().unwrap();
        for e in [&t, &v] {
            assert!(e.waypoints.iter().all(|&u| (0.0..=5.0).contains(&u)));
            assert_eq!(*e.waypoints.last().unwrap(), 0.0);
            for w in e.waypoints.windows(2) {
                assert!((w[1] - w[0]).abs() >= 0.1 - 1e-12, "{w:?}");
            }
        }
        // Interior reversal points (not 0 or the top) of the two never coincide.
        let interior = |e: &Excitation| {
            e.waypoints
                .iter()
                .copied()
                .filter(|&u| u > 0.0 && u < 5.0)
                .collect::<Vec<_>>()
        };
        for a in interior(&t) {
            assert!(interior(&v).iter().all(|&b| (a - b).abs() > 1e-9), "{a}");
        }
        // First-order reversal curves: the top, down to a reversal point, the top again.
        let top_down_top = t
            .waypoints
            .windows(3)
            .filter(|w| w[0] == 5.0 && w[1] < 5.0 && w[2] == 5.0)
            .count();
        assert!(top_down_top >= 8, "{top_down_top}");
    }

    #[test]
    fn samples_follow_the_ramps_exactly_through_every_reversal() {
        let e = ExcitationSpec::training(5.0, 1.0).design().unwrap();
        let rate = 2000.0;
        let u = e.samples(rate);
        let expect = e.duration_s() * rate;
        assert!(
            (u.len() as f64 - expect).abs() <= 2.0 * e.waypoints.len() as f64,
            "{} samples for {expect}",
            u.len()
        );
        // Never steeper than the rate, and every reversal point is reached exactly.
        let step = 1.0 / rate;
        assert!(u
            .windows(2)
            .all(|w| (w[1] - w[0]).abs() <= step * (1.0 + 1e-9)));
        for &w in &e.waypoints {
            assert!(u.contains(&w), "{w} is never reached");
        }
        assert_eq!((u[0], u[1]), (0.0, 0.0005));
        assert_eq!(*u.last().unwrap(), 0.0);
    }

    #[test]
    fn the_daemon_accepts_every_step_and_a_steep_rate_is_named() {
        let bounds = ReferenceBounds::new(0.0, 5.0, "A", 2000.0, 100.0);
        let e = ExcitationSpec::training(5.0, 1.0).design().unwrap();
        e.check(&bounds).unwrap();
        let steep = ExcitationSpec::training(5.0, 1e4).design().unwrap();
        let err = steep.check(&bounds).unwrap_err();
        assert!(err.to_string().contains("step 0"), "{err}");
        let low = ReferenceBounds::new(0.0, 4.0, "A", 2000.0, 100.0);
        let err = e.check(&low).unwrap_err().to_string();
        assert!(err.contains("outside the limits"), "{err}");
    }

    /// Rows of a noise-free run of the default table on the training or validation
    /// excitation.
    fn rows(validation: bool) -> QuasiStatic {
        use crate::analysis::identify::{quasi_static, synthetic_run, QuasiStaticOptions};
        use crate::config::ModelConfig;
        use crate::model::PlantModel;
        let cfg = ModelConfig::default();
        let plant = PlantModel::from_config(&cfg);
        let spec = if validation {
            ExcitationSpec::validation(5.0, 4.0)
        } else {
            ExcitationSpec::training(5.0, 4.0)
        };
        let u = spec.design().unwrap().samples(2000.0);
        let x = synthetic_run(
            &mut KpHysteresis::from_config(&cfg),
            &plant,
            &u,
            2000.0,
            0.0,
            1,
        );
        let opts = QuasiStaticOptions {
            dc_gain: plant.g.dc_gain(),
            delay_samples: crate::analysis::identify::quasi_static_delay(&plant, 2000.0),
            rows: 300,
        };
        quasi_static(&u, &x, 2000.0, &opts).unwrap()
    }

    #[test]
    fn the_report_ranks_every_candidate_once_and_refuses_bad_choices() {
        let (t, v) = (rows(false), rows(true));
        let seed = KpHysteresis::from_config(&crate::config::ModelConfig::default());
        let cands = [
            Candidate::grid(4, 0.0),
            Candidate::grid(8, 1e-4),
            Candidate::grid(12, 0.0),
        ];
        let r = commission(&t, &v, &cands, &seed, &SelectOptions::over(0.0, 5.0)).unwrap();
        let mut ranked = r.ranking.clone();
        ranked.sort();
        assert_eq!(ranked, vec![0, 1, 2]);
        assert_eq!(r.ranking[0], r.winner);
        // The runs are the default table's own, noise-free: it predicts them (up to the
        // quasi-static lag) far better than any grid.
        assert!(
            r.seed_validation.rms_m < 0.5 * r.winner().validation.rms_m,
            "{r}"
        );
        assert!(r.reason().contains(&r.winner().candidate.label()));
        let e = commission(&t, &v, &[], &seed, &SelectOptions::over(0.0, 5.0)).unwrap_err();
        assert!(e.to_string().starts_with("candidates"), "{e}");
        let e = commission(
            &t,
            &v,
            &cands,
            &seed,
            &SelectOptions {
                tie_tolerance: -0.1,
                ..SelectOptions::over(0.0, 5.0)
            },
        )
        .unwrap_err();
        assert!(e.to_string().starts_with("tie_tolerance"), "{e}");
        let e = fit_candidate(&t, &Candidate::grid(61, 0.0), 0.0, 5.0).unwrap_err();
        assert!(e.to_string().starts_with("candidate points"), "{e}");
        for flank in [0.25, f64::NAN, 21.0] {
            let c = Candidate {
                flank,
                ..Candidate::grid(8, 0.0)
            };
            let e = fit_candidate(&t, &c, 0.0, 5.0).unwrap_err().to_string();
            assert!(e.starts_with("candidate flank"), "{e}");
        }
        let e = Candidate::grid(8, -1.0).check().unwrap_err().to_string();
        assert!(e.starts_with("candidate smoothness"), "{e}");
        // Wider flanks: the same thresholds, m three times half the step.
        let wide = fit_candidate(
            &t,
            &Candidate {
                flank: 3.0,
                ..Candidate::grid(6, 0.0)
            },
            0.0,
            5.0,
        )
        .unwrap();
        assert!(
            wide.m.iter().all(|&m| (m - 1.5).abs() < 1e-12),
            "{:?}",
            wide.m
        );
    }

    #[test]
    fn bad_specs_name_what_is_wrong() {
        let ok = ExcitationSpec::training(5.0, 1.0);
        for (spec, what) in [
            (
                ExcitationSpec {
                    current_max: f64::NAN,
                    ..ok.clone()
                },
                "current_max",
            ),
            (
                ExcitationSpec {
                    rate_a_per_s: 0.0,
                    ..ok.clone()
                },
                "rate_a_per_s",
            ),
            (
                ExcitationSpec {
                    offset: 1.0,
                    ..ok.clone()
                },
                "offset",
            ),
            (
                ExcitationSpec {
                    nested_peaks: 0,
                    reversal_curves: 0,
                    random_reversals: 0,
                    ..ok.clone()
                },
                "excitation",
            ),
        ] {
            let e = spec.design().unwrap_err().to_string();
            assert!(e.starts_with(what), "{e}");
        }
    }
}
