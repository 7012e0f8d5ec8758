//! Krasnoselskii–Pokrovskii hysteresis of N elementary operators (docs/control.md §2).
//!
//! Each operator is a play of width `w_n` on the shifted input `v = u + δ_n`, its
//! state clamped to `±m_n`, weighted by `γ_n`:
//!
//! ```text
//! p_n ← clamp(p_n, v_n − w_n/2, v_n + w_n/2),   p_n ← clamp(p_n, −m_n, m_n)
//! H(u) = Σ γ_n (p_n + m_n)
//! ```
//!
//! All storage is allocated in [`KpHysteresis::new`]; [`KpHysteresis::update`],
//! [`KpHysteresis::evaluate`] and [`KpHysteresis::slope`] never allocate.

use crate::config::ModelConfig;

/// One elementary KP operator in play form.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KpOperator {
    /// Input shift δ = −(α + β)/2, A.
    pub delta: f64,
    /// Half the play width, w/2 = (α − β)/2, A.
    pub half_width: f64,
    /// Saturation m of the operator state.
    pub m: f64,
    /// Slope (weight) γ.
    pub gamma: f64,
}

impl KpOperator {
    /// From the seed's zero-crossing form: rising crossing α, falling β (α ≥ β).
    pub fn from_crossings(alpha: f64, beta: f64, gamma: f64, m: f64) -> Self {
        debug_assert!(alpha >= beta);
        Self {
            delta: -(alpha + beta) / 2.0,
            half_width: (alpha - beta) / 2.0,
            m,
            gamma,
        }
    }

    /// Rising zero crossing α = −δ + w/2.
    pub fn alpha(&self) -> f64 {
        -self.delta + self.half_width
    }

    /// Falling zero crossing β = −δ − w/2.
    pub fn beta(&self) -> f64 {
        -self.delta - self.half_width
    }

    /// The play followed by the state clamp, from state `p` for input `u` (docs/control.md §2).
    #[inline(always)]
    pub fn next_state(&self, p: f64, u: f64) -> f64 {
        let v = u + self.delta;
        p.clamp(v - self.half_width, v + self.half_width)
            .clamp(-self.m, self.m)
    }

    /// Slope ∂p/∂u of [`Self::next_state`] at `u`, one-sided: from the right when
    /// `upward`, else from the left. 0 in a play-slot or in saturation, 1 on a flank.
    #[inline(always)]
    pub fn next_slope(&self, p: f64, u: f64, upward: bool) -> f64 {
        let v = u + self.delta;
        let lo = v - self.half_width;
        let hi = v + self.half_width;
        let (dragged, value) = if upward {
            if lo >= p {
                (true, lo)
            } else if hi < p {
                (true, hi)
            } else {
                (false, p)
            }
        } else if lo > p {
            (true, lo)
        } else if hi <= p {
            (true, hi)
        } else {
            (false, p)
        };
        let inside = if upward {
            value >= -self.m && value < self.m
        } else {
            value > -self.m && value <= self.m
        };
        if dragged && inside {
            1.0
        } else {
            0.0
        }
    }
}

/// A weight set [`KpHysteresis::set_weights`] refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum WeightError {
    #[error("{got} weights for a model of {operators} operators")]
    Length { got: usize, operators: usize },
    #[error("weight γ[{index}] = {value} is not a finite number ≥ 0")]
    Invalid { index: usize, value: f64 },
}

/// A weight set whose every γ_n is a finite number ≥ 0: what
/// [`KpHysteresis::set_checked_weights`] takes without checking it again. Made by
/// [`CheckedWeights::new`], which checks; inside the crate also by the weights port,
/// whose boxes were checked by their sender and cannot change on the way (docs/control.md
/// §9, "In the daemon").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckedWeights<'a>(&'a [f64]);

impl<'a> CheckedWeights<'a> {
    /// Check `gamma`: refused, naming the first bad weight, if one is negative or not
    /// finite.
    pub fn new(gamma: &'a [f64]) -> Result<Self, WeightError> {
        if all_finite_non_negative(gamma) {
            return Ok(Self(gamma));
        }
        let index = first_bad_weight(gamma).unwrap_or(0);
        Err(WeightError::Invalid {
            index,
            value: gamma[index],
        })
    }

    /// A set checked with [`CheckedWeights::new`] where it was made, owned since by the
    /// caller so that nothing could change it.
    pub(crate) fn checked_at_the_source(gamma: &'a [f64]) -> Self {
        debug_assert!(first_bad_weight(gamma).is_none());
        Self(gamma)
    }

    pub fn as_slice(&self) -> &'a [f64] {
        self.0
    }
}

/// A KP model: its operators and their committed states.
#[derive(Debug, Clone, PartialEq)]
pub struct KpHysteresis {
    ops: Vec<KpOperator>,
    state: Vec<f64>,
    input: f64,
}

impl KpHysteresis {
    /// Build from operators, every operator retracted (p_n = −m_n, the actuator at rest).
    pub fn new(ops: Vec<KpOperator>) -> Self {
        let state = ops.iter().map(|o| -o.m).collect();
        Self {
            ops,
            state,
            input: 0.0,
        }
    }

    /// The controller's model from `[model]`.
    pub fn from_config(m: &ModelConfig) -> Self {
        let ops = (0..m.alpha.len())
            .map(|i| KpOperator::from_crossings(m.alpha[i], m.beta[i], m.gamma[i], m.m[i]))
            .collect();
        Self::new(ops)
    }

    /// A Preisach-plane grid: `n` thresholds from `lo` to `hi` for α and β, every pair
    /// with α ≥ β, all weights `gamma`. Used for identification and dense mock plants.
    pub fn grid(lo: f64, hi: f64, n: usize, gamma: f64, m: f64) -> Self {
        Self::new(grid_operators(lo, hi, n, gamma, m))
    }

    pub fn operators(&self) -> &[KpOperator] {
        &self.ops
    }

    pub fn len(&self) -> usize {
        self.ops.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ops.is_empty()
    }

    /// The weights γ_n, into `out` (one per operator).
    pub fn weights_into(&self, out: &mut [f64]) {
        for (o, g) in out.iter_mut().zip(&self.ops) {
            *o = g.gamma;
        }
    }

    /// Replace every weight γ_n by `gamma[n]`, keeping the thresholds and the operators'
    /// memory (the states p_n do not depend on γ, docs/control.md §2): the swap of an
    /// adapted weight set into a running model. Never allocates. Refused, changing
    /// nothing, if the length differs or a weight is negative or not finite.
    /// Returns the output H at the committed state with the new weights, computed in the
    /// same pass that writes them (the swap runs between two control cycles) in four
    /// partial sums: it equals [`Self::output`] up to rounding.
    pub fn set_weights(&mut self, gamma: &[f64]) -> Result<f64, WeightError> {
        self.fits(gamma)?;
        let checked = CheckedWeights::new(gamma)?;
        Ok(self.write_weights(checked.as_slice()))
    }

    /// [`Self::set_weights`] for a set already checked: only its length is. The swap of
    /// the weights port (docs/control.md §9), whose sender checked the set.
    pub fn set_checked_weights(&mut self, weights: CheckedWeights) -> Result<f64, WeightError> {
        self.fits(weights.as_slice())?;
        Ok(self.write_weights(weights.as_slice()))
    }

    /// One weight per operator, or the length error.
    fn fits(&self, gamma: &[f64]) -> Result<(), WeightError> {
        if gamma.len() == self.ops.len() {
            return Ok(());
        }
        Err(WeightError::Length {
            got: gamma.len(),
            operators: self.ops.len(),
        })
    }

    /// Write `gamma` (checked, one per operator) and return H at the committed state.
    fn write_weights(&mut self, gamma: &[f64]) -> f64 {
        // Four partial sums, so the additions do not wait on one another: the swap is
        // bound by the stores, not by a chain of N dependent additions.
        let mut acc = [0.0_f64; 4];
        let mut ops = self.ops.chunks_exact_mut(4);
        let mut gs = gamma.chunks_exact(4);
        let mut ps = self.state.chunks_exact(4);
        for ((o, g), p) in (&mut ops).zip(&mut gs).zip(&mut ps) {
            for lane in 0..4 {
                o[lane].gamma = g[lane];
                acc[lane] += g[lane] * (p[lane] + o[lane].m);
            }
        }
        for ((o, &g), &p) in ops
            .into_remainder()
            .iter_mut()
            .zip(gs.remainder())
            .zip(ps.remainder())
        {
            o.gamma = g;
            acc[0] += g * (p + o.m);
        }
        (acc[0] + acc[1]) + (acc[2] + acc[3])
    }

    /// Committed operator states p_n.
    pub fn states(&self) -> &[f64] {
        &self.state
    }

    /// The last committed input, A.
    pub fn input(&self) -> f64 {
        self.input
    }

    /// Back to rest: every operator retracted.
    pub fn reset(&mut self) {
        for (p, o) in self.state.iter_mut().zip(&self.ops) {
            *p = -o.m;
        }
        self.input = 0.0;
    }

    /// Largest output, Σ 2 γ_n m_n (every operator extended).
    pub fn max_output(&self) -> f64 {
        self.ops.iter().map(|o| 2.0 * o.gamma * o.m).sum()
    }

    /// Steepest possible local slope ∂H/∂u: every operator's flank overlapping, A-eq/A.
    /// An upper bound found by sweeping the flanks' overlaps.
    pub fn max_slope(&self) -> f64 {
        // The slope at u on a monotone branch is the sum of γ over the operators whose
        // flank contains u. Flanks of a rising branch: [α − m, α + m]; falling:
        // [β − m, β + m]. The maximum over u is at a flank start.
        let mut best = 0.0_f64;
        for branch in [true, false] {
            for o in &self.ops {
                let at = if branch {
                    o.alpha() - o.m
                } else {
                    o.beta() - o.m
                };
                let s: f64 = self
                    .ops
                    .iter()
                    .filter(|q| {
                        let c = if branch { q.alpha() } else { q.beta() };
                        at >= c - q.m && at < c + q.m
                    })
                    .map(|q| q.gamma)
                    .sum();
                best = best.max(s);
            }
        }
        best
    }

    /// H at input `u` from the committed state, without changing it (a candidate).
    #[inline]
    pub fn evaluate(&self, u: f64) -> f64 {
        let mut h = 0.0;
        for (o, &p) in self.ops.iter().zip(&self.state) {
            h += o.gamma * (o.next_state(p, u) + o.m);
        }
        h
    }

    /// H and its one-sided slope ∂H/∂u at candidate `u`, from the committed state.
    #[inline]
    pub fn evaluate_with_slope(&self, u: f64, upward: bool) -> (f64, f64) {
        let mut h = 0.0;
        let mut g = 0.0;
        for (o, &p) in self.ops.iter().zip(&self.state) {
            h += o.gamma * (o.next_state(p, u) + o.m);
            g += o.gamma * o.next_slope(p, u, upward);
        }
        (h, g)
    }

    /// Local slope ∂H/∂u at the committed state for a move in the given direction.
    pub fn slope(&self, upward: bool) -> f64 {
        self.evaluate_with_slope(self.input, upward).1
    }

    /// Apply input `u`, commit the new states, return H(u).
    #[inline]
    pub fn update(&mut self, u: f64) -> f64 {
        let mut h = 0.0;
        for (o, p) in self.ops.iter().zip(self.state.iter_mut()) {
            *p = o.next_state(*p, u);
            h += o.gamma * (*p + o.m);
        }
        self.input = u;
        h
    }

    /// Output at the committed state.
    pub fn output(&self) -> f64 {
        let mut h = 0.0;
        for (o, &p) in self.ops.iter().zip(&self.state) {
            h += o.gamma * (p + o.m);
        }
        h
    }
}

/// The index of the first weight that is not a finite number ≥ 0, if any: where
/// [`all_finite_non_negative`] says there is one, and the check of a set off the
/// control thread.
pub fn first_bad_weight(gamma: &[f64]) -> Option<usize> {
    gamma.iter().position(|g| !(g.is_finite() && *g >= 0.0))
}

/// Whether every weight is finite and ≥ 0 (−0 included), in one branch-free pass in
/// four lanes that the compiler vectorises: γ·0 is ±0 for a finite γ and NaN otherwise, so
/// the lanes' sum of γ·0 is 0 exactly when every γ is finite, and a running minimum from
/// 0 stays 0 unless a γ is negative. A search for the first bad weight, or a sum of
/// per-weight booleans, runs a weight at a time: about 100 ns against about 17 ns for the
/// ~100 weights of an identified model.
#[inline]
fn all_finite_non_negative(gamma: &[f64]) -> bool {
    let mut zero = [0.0_f64; 4];
    let mut low = [0.0_f64; 4];
    let mut chunks = gamma.chunks_exact(4);
    for c in &mut chunks {
        for lane in 0..4 {
            zero[lane] += c[lane] * 0.0;
            low[lane] = if c[lane] < low[lane] {
                c[lane]
            } else {
                low[lane]
            };
        }
    }
    for &g in chunks.remainder() {
        zero[0] += g * 0.0;
        low[0] = if g < low[0] { g } else { low[0] };
    }
    (zero[0] + zero[1]) + (zero[2] + zero[3]) == 0.0 && low.iter().all(|&l| l >= 0.0)
}

/// Operators of a Preisach-plane grid (see [`KpHysteresis::grid`]).
pub fn grid_operators(lo: f64, hi: f64, n: usize, gamma: f64, m: f64) -> Vec<KpOperator> {
    let step = if n > 1 {
        (hi - lo) / (n - 1) as f64
    } else {
        0.0
    };
    let mut ops = Vec::with_capacity(n * (n + 1) / 2);
    for i in 0..n {
        for j in 0..=i {
            let alpha = lo + step * i as f64;
            let beta = lo + step * j as f64;
            ops.push(KpOperator::from_crossings(alpha, beta, gamma, m));
        }
    }
    ops
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seed() -> KpHysteresis {
        KpHysteresis::from_config(&ModelConfig::default())
    }

    fn sweep(h: &mut KpHysteresis, from: f64, to: f64, steps: usize) -> f64 {
        let mut y = 0.0;
        for k in 0..=steps {
            y = h.update(from + (to - from) * k as f64 / steps as f64);
        }
        y
    }

    #[test]
    fn starts_retracted_and_spans_its_range() {
        let mut h = seed();
        assert_eq!(h.output(), 0.0);
        let top = sweep(&mut h, 0.0, 5.0, 500);
        assert!((top - h.max_output()).abs() < 1e-12);
        assert!((top - 4.9968).abs() < 1e-9, "{top}");
        let bottom = sweep(&mut h, 5.0, 0.0, 500);
        assert!(bottom.abs() < 1e-12);
    }

    #[test]
    fn each_operator_crosses_zero_at_its_thresholds() {
        let cfg = ModelConfig::default();
        for i in 0..3 {
            let op = KpOperator::from_crossings(cfg.alpha[i], cfg.beta[i], 1.0, 0.72);
            let mut p = -op.m;
            // Rising: the state is −m until α − m, 0 at α, +m from α + m.
            p = op.next_state(p, cfg.alpha[i] - op.m - 1e-9);
            assert!((p + op.m).abs() < 1e-12);
            assert!(op.next_state(p, cfg.alpha[i]).abs() < 1e-12);
            p = op.next_state(p, cfg.alpha[i] + op.m + 0.1);
            assert_eq!(p, op.m);
            // Falling: stays at +m until β + m (the play-slot), 0 at β, −m from β − m.
            assert_eq!(op.next_state(p, cfg.beta[i] + op.m + 1e-9), op.m);
            assert!(op.next_state(p, cfg.beta[i]).abs() < 1e-12);
            assert_eq!(op.next_state(p, cfg.beta[i] - op.m - 0.1), -op.m);
        }
    }

    #[test]
    fn branches_and_play_slots_of_the_default_table() {
        let mut h = seed();
        // Below α1 − m = 1.08 A nothing moves: the first play-slot.
        h.update(1.0);
        assert_eq!(h.output(), 0.0);
        assert_eq!(h.slope(true), 0.0);
        // On the rising flank of operator 1 only (1.08 .. 1.88 A): slope γ1 = 1.
        h.update(1.5);
        assert!((h.output() - 1.0 * (1.5 - 1.08)).abs() < 1e-12);
        assert_eq!(h.slope(true), 1.0);
        // 1.88 .. 2.52: operators 1 and 2 overlap: slope 2.4.
        h.update(2.2);
        assert!((h.slope(true) - 2.4).abs() < 1e-12);
        // After a reversal at 2.2 A the output holds: a play-slot on the way down.
        h.update(2.1);
        assert_eq!(h.slope(false), 0.0);
        assert!((h.output() - h.evaluate(2.2)).abs() < 1e-12);
    }

    #[test]
    fn minor_loops_close() {
        let mut h = seed();
        sweep(&mut h, 0.0, 4.0, 400);
        sweep(&mut h, 4.0, 1.5, 250);
        let at_reversal = h.output();
        let states = h.states().to_vec();
        for _ in 0..3 {
            sweep(&mut h, 1.5, 3.0, 150);
            sweep(&mut h, 3.0, 1.5, 150);
            assert!((h.output() - at_reversal).abs() < 1e-12);
            assert_eq!(h.states(), &states[..]);
        }
    }

    #[test]
    fn output_stays_within_its_range() {
        let mut h = KpHysteresis::grid(0.0, 5.0, 30, 0.01, 0.72);
        let max = h.max_output();
        let mut x: u64 = 12345;
        for _ in 0..20_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let u = (x % 10_000) as f64 / 1000.0 - 2.5;
            let y = h.update(u);
            assert!((-1e-12..=max + 1e-12).contains(&y));
        }
    }

    #[test]
    fn one_operator_with_alpha_equal_beta_is_the_saturated_line() {
        let mut h = KpHysteresis::new(vec![KpOperator::from_crossings(2.0, 2.0, 1.0, 0.72)]);
        for &u in &[0.0, 1.0, 1.28, 1.5, 2.0, 2.5, 2.72, 3.0, 2.4, 1.9, 1.0] {
            let y = h.update(u);
            let line = (u - 2.0).clamp(-0.72, 0.72) + 0.72;
            assert!((y - line).abs() < 1e-12, "u={u} y={y} line={line}");
        }
    }

    #[test]
    fn the_weight_check_finds_a_bad_weight_anywhere() {
        for len in [0usize, 1, 3, 4, 5, 91, 100] {
            let good: Vec<f64> = (0..len).map(|i| i as f64 * 0.25).collect();
            assert!(all_finite_non_negative(&good), "len {len}");
            let mut w = good.clone();
            for i in 0..len {
                for ok in [0.0, -0.0, f64::MAX, f64::MIN_POSITIVE] {
                    w.copy_from_slice(&good);
                    w[i] = ok;
                    assert!(all_finite_non_negative(&w), "{ok} at {i} of {len}");
                }
                for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, -1e-310, -1.0] {
                    w.copy_from_slice(&good);
                    w[i] = bad;
                    assert!(!all_finite_non_negative(&w), "{bad} at {i} of {len}");
                }
            }
        }
    }

    #[test]
    fn set_weights_keeps_the_memory_and_refuses_bad_sets() {
        let mut h = seed();
        h.update(4.0);
        h.update(2.0);
        let states = h.states().to_vec();
        let out = h.set_weights(&[2.0, 1.4, 0.0]).unwrap();
        assert!(
            (out - h.output()).abs() <= 1e-15 * h.output().abs(),
            "{out}"
        );
        assert_eq!(h.states(), &states[..]);
        let mut g = [0.0; 3];
        h.weights_into(&mut g);
        assert_eq!(g, [2.0, 1.4, 0.0]);
        let expect: f64 = [2.0, 1.4, 0.0]
            .iter()
            .zip(h.operators())
            .zip(&states)
            .map(|((g, o), p)| g * (p + o.m))
            .sum();
        assert!((h.output() - expect).abs() < 1e-15);
        assert!(matches!(
            h.set_weights(&[1.0, 1.0]),
            Err(WeightError::Length {
                got: 2,
                operators: 3
            })
        ));
        let e = h.set_weights(&[1.0, f64::NAN, 1.0]).unwrap_err();
        assert!(e.to_string().contains("γ[1]"), "{e}");
        let e = h.set_weights(&[1.0, 1.0, f64::INFINITY]).unwrap_err();
        assert!(e.to_string().contains("γ[2]"), "{e}");
        assert!(h.set_weights(&[1.0, -1.0, 1.0]).is_err());
        h.weights_into(&mut g);
        assert_eq!(g, [2.0, 1.4, 0.0]);
        // A checked set is checked once: for its values when it is made, for its length
        // when it is swapped in.
        for bad in [
            [1.0, -1e-300, 1.0],
            [f64::NAN, 1.0, 1.0],
            [1.0, 1.0, f64::NEG_INFINITY],
        ] {
            assert!(matches!(
                CheckedWeights::new(&bad),
                Err(WeightError::Invalid { .. })
            ));
        }
        let two = CheckedWeights::new(&[1.0, 1.0]).unwrap();
        assert!(matches!(
            h.set_checked_weights(two),
            Err(WeightError::Length { got: 2, .. })
        ));
        let out = h
            .set_checked_weights(CheckedWeights::new(&[0.5, -0.0, 3.0]).unwrap())
            .unwrap();
        assert!((out - h.output()).abs() <= 1e-15 * h.output().abs());
        h.weights_into(&mut g);
        assert_eq!(g, [0.5, 0.0, 3.0]);
    }

    #[test]
    fn evaluate_never_moves_the_committed_state() {
        let mut h = seed();
        h.update(3.0);
        let before = h.clone();
        for &u in &[0.0, 1.0, 2.5, 4.0, 5.0] {
            let _ = h.evaluate(u);
            let _ = h.evaluate_with_slope(u, true);
        }
        assert_eq!(h, before);
    }

    #[test]
    fn slope_matches_finite_differences() {
        let mut h = seed();
        h.update(2.0);
        for &(u, up) in &[(2.3, true), (1.7, false), (3.2, true), (0.5, false)] {
            let (y, g) = h.evaluate_with_slope(u, up);
            let d = if up { 1e-7 } else { -1e-7 };
            let fd = (h.evaluate(u + d) - y) / d;
            assert!((fd - g).abs() < 1e-6, "u={u} fd={fd} g={g}");
        }
    }

    #[test]
    fn steepest_slope_of_the_default_table() {
        // Falling flanks [β − m, β + m]: [0.08, 1.52], [0.68, 2.12], [1.28, 2.72] all
        // overlap on [1.28, 1.52], so coming down from full stroke the slope is
        // 1 + 1.4 + 1.07; rising flanks overlap at most two at a time.
        let h = seed();
        assert!((h.max_slope() - 3.47).abs() < 1e-12);
        let mut h = h;
        h.update(5.0);
        h.update(1.4);
        assert!((h.slope(false) - 3.47).abs() < 1e-12);
    }
}
