//! Non-negative least squares min ‖A x − b‖², x ≥ 0, posed on the normal equations
//! (Gram matrix AᵀA and vector Aᵀb) so that many rows cost nothing after
//! accumulation. Used for the KP weights γ of the identification (docs/control.md §2).
//!
//! Small problems are solved exactly by the Lawson–Hanson active-set method; large
//! ones (a Preisach-plane grid of thousands of operators) by cyclic projected
//! coordinate descent, which needs one Gram column per coordinate update.

/// The normal equations of a least-squares problem with `n` unknowns, accumulated row
/// by row: G = Σ w·aaᵀ (upper triangle kept while accumulating), c = Σ w·a·b.
#[derive(Debug, Clone)]
pub struct NormalEquations {
    n: usize,
    gram: Vec<f64>,
    rhs: Vec<f64>,
    bb: f64,
    rows: usize,
}

impl NormalEquations {
    pub fn new(n: usize) -> Self {
        Self {
            n,
            gram: vec![0.0; n * n],
            rhs: vec![0.0; n],
            bb: 0.0,
            rows: 0,
        }
    }

    pub fn unknowns(&self) -> usize {
        self.n
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Add the row `a·x ≈ b` with weight `w`.
    pub fn add_row(&mut self, a: &[f64], b: f64, w: f64) {
        debug_assert_eq!(a.len(), self.n);
        for (i, &ai) in a.iter().enumerate() {
            if ai == 0.0 {
                continue;
            }
            let wa = w * ai;
            let row = &mut self.gram[i * self.n + i..(i + 1) * self.n];
            for (g, &aj) in row.iter_mut().zip(&a[i..]) {
                *g += wa * aj;
            }
            self.rhs[i] += wa * b;
        }
        self.bb += w * b * b;
        self.rows += 1;
    }

    /// Add the penalty `w·(x_i − x_j)²`: one stacked Tikhonov row √w·(e_i − e_j) ≈ 0,
    /// written straight into the Gram matrix. The smoothness penalty on neighbouring
    /// weights of a Preisach grid (docs/control.md §9).
    pub fn add_difference(&mut self, i: usize, j: usize, w: f64) {
        debug_assert!(i < self.n && j < self.n && i != j);
        let (a, b) = (i.min(j), i.max(j));
        self.gram[a * self.n + a] += w;
        self.gram[b * self.n + b] += w;
        self.gram[a * self.n + b] -= w;
    }

    /// Add the penalty `w·(x_i − target)²`: the stacked row √w·e_i ≈ √w·target (a ridge
    /// toward `target`).
    pub fn add_ridge(&mut self, i: usize, w: f64, target: f64) {
        debug_assert!(i < self.n);
        self.gram[i * self.n + i] += w;
        self.rhs[i] += w * target;
        self.bb += w * target * target;
    }

    /// The mean of the Gram matrix's diagonal, Σ w·a_i² / n: the scale against which
    /// a relative penalty weight is set.
    pub fn diagonal_mean(&self) -> f64 {
        if self.n == 0 {
            return 0.0;
        }
        (0..self.n).map(|i| self.gram[i * self.n + i]).sum::<f64>() / self.n as f64
    }

    /// Least squares with every unknown in its box `lo[i] ..= hi[i]`, by projected
    /// coordinate descent from `start` (projected into the box first), at most `sweeps`
    /// passes, until no coordinate moves by more than `tol` relative to the largest.
    /// The boxes bound the weights of the online adaptation (docs/control.md §9).
    pub fn solve_bounded(
        &self,
        lo: &[f64],
        hi: &[f64],
        start: &[f64],
        sweeps: usize,
        tol: f64,
    ) -> Vec<f64> {
        let n = self.n;
        debug_assert!(lo.len() == n && hi.len() == n && start.len() == n);
        let g = self.symmetric();
        let mut x: Vec<f64> = (0..n).map(|i| start[i].clamp(lo[i], hi[i])).collect();
        let mut r: Vec<f64> = (0..n)
            .map(|i| {
                let row = &g[i * n..(i + 1) * n];
                row.iter().zip(&x).map(|(a, b)| a * b).sum::<f64>() - self.rhs[i]
            })
            .collect();
        for _ in 0..sweeps {
            let mut biggest = 0.0_f64;
            for j in 0..n {
                let d = g[j * n + j];
                if d <= 0.0 {
                    continue;
                }
                let new = (x[j] - r[j] / d).clamp(lo[j], hi[j]);
                let delta = new - x[j];
                if delta != 0.0 {
                    x[j] = new;
                    let col = &g[j * n..(j + 1) * n];
                    for (ri, &gij) in r.iter_mut().zip(col) {
                        *ri += gij * delta;
                    }
                    biggest = biggest.max(delta.abs());
                }
            }
            let size = x.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
            if biggest <= tol * size.max(f64::MIN_POSITIVE) {
                break;
            }
        }
        x
    }

    /// Mirror the accumulated upper triangle into the lower one.
    fn symmetric(&self) -> Vec<f64> {
        let n = self.n;
        let mut g = self.gram.clone();
        for i in 0..n {
            for j in 0..i {
                g[i * n + j] = g[j * n + i];
            }
        }
        g
    }

    /// The weighted residual sum of squares Σ w (a·x − b)² at `x`.
    pub fn residual(&self, x: &[f64]) -> f64 {
        let g = self.symmetric();
        residual_of(&g, &self.rhs, self.bb, x)
    }

    /// Solve with x ≥ 0: Lawson–Hanson up to 64 unknowns, above it at most 1000 sweeps
    /// of [`coordinate_descent`] (enough for a fit error far below the sensor noise on
    /// a 50×50 grid; see tests/analysis_identify.rs).
    pub fn solve_nonnegative(&self) -> Vec<f64> {
        let g = self.symmetric();
        if self.n <= 64 {
            lawson_hanson(&g, &self.rhs, self.n)
        } else {
            coordinate_descent(&g, &self.rhs, self.n, 1000, 1e-10)
        }
    }
}

fn residual_of(g: &[f64], c: &[f64], bb: f64, x: &[f64]) -> f64 {
    let n = c.len();
    let mut xgx = 0.0;
    for i in 0..n {
        let gi: f64 = (0..n).map(|j| g[i * n + j] * x[j]).sum();
        xgx += x[i] * gi;
    }
    let cx: f64 = c.iter().zip(x).map(|(a, b)| a * b).sum();
    (xgx - 2.0 * cx + bb).max(0.0)
}

/// Solve the symmetric positive (semi)definite system restricted to `set`, by
/// Cholesky with a tiny relative ridge against rank deficiency. `None` if it fails.
fn solve_subset(g: &[f64], c: &[f64], n: usize, set: &[usize]) -> Option<Vec<f64>> {
    let p = set.len();
    let scale = set
        .iter()
        .map(|&i| g[i * n + i])
        .fold(0.0_f64, f64::max)
        .max(f64::MIN_POSITIVE);
    let mut l = vec![0.0; p * p];
    for a in 0..p {
        for b in 0..=a {
            let mut s = g[set[a] * n + set[b]];
            if a == b {
                s += 1e-13 * scale;
            }
            for k in 0..b {
                s -= l[a * p + k] * l[b * p + k];
            }
            if a == b {
                if s <= 0.0 {
                    return None;
                }
                l[a * p + a] = s.sqrt();
            } else {
                l[a * p + b] = s / l[b * p + b];
            }
        }
    }
    let mut y = vec![0.0; p];
    for a in 0..p {
        let mut s = c[set[a]];
        for k in 0..a {
            s -= l[a * p + k] * y[k];
        }
        y[a] = s / l[a * p + a];
    }
    let mut x = vec![0.0; p];
    for a in (0..p).rev() {
        let mut s = y[a];
        for k in a + 1..p {
            s -= l[k * p + a] * x[k];
        }
        x[a] = s / l[a * p + a];
    }
    Some(x)
}

/// Lawson–Hanson active-set NNLS on the normal equations G x = c.
pub fn lawson_hanson(g: &[f64], c: &[f64], n: usize) -> Vec<f64> {
    let mut x = vec![0.0; n];
    let mut passive = vec![false; n];
    let tol = 1e-12
        * c.iter()
            .map(|v| v.abs())
            .fold(0.0_f64, f64::max)
            .max(1e-300);
    for _outer in 0..3 * n + 10 {
        // Gradient of −½‖·‖²: w = c − G x.
        let w: Vec<f64> = (0..n)
            .map(|i| c[i] - (0..n).map(|j| g[i * n + j] * x[j]).sum::<f64>())
            .collect();
        let Some(t) = (0..n)
            .filter(|&i| !passive[i] && w[i] > tol)
            .max_by(|&a, &b| w[a].total_cmp(&w[b]))
        else {
            break;
        };
        passive[t] = true;
        for _inner in 0..3 * n + 10 {
            let set: Vec<usize> = (0..n).filter(|&i| passive[i]).collect();
            let Some(z) = solve_subset(g, c, n, &set) else {
                passive[t] = false;
                return x;
            };
            if z.iter().all(|&v| v > 0.0) {
                for (k, &i) in set.iter().enumerate() {
                    x[i] = z[k];
                }
                break;
            }
            // Step from x toward z until the first passive variable hits zero.
            let mut alpha = 1.0_f64;
            for (k, &i) in set.iter().enumerate() {
                if z[k] <= 0.0 {
                    let d = x[i] - z[k];
                    if d > 0.0 {
                        alpha = alpha.min(x[i] / d);
                    }
                }
            }
            for (k, &i) in set.iter().enumerate() {
                x[i] += alpha * (z[k] - x[i]);
                if x[i] <= 1e-15 * (1.0 + z[k].abs()) && z[k] <= 0.0 {
                    x[i] = 0.0;
                    passive[i] = false;
                }
            }
            if !passive.iter().any(|&p| p) {
                break;
            }
        }
    }
    x
}

/// Cyclic projected coordinate descent on ½ xᵀG x − cᵀx, x ≥ 0, until a sweep over
/// every coordinate moves none by more than `tol` relative to the largest x, or
/// `sweeps` passes are done. Between full sweeps (every eighth, and whenever the nonzero ones have
/// settled) only the nonzero coordinates move.
pub fn coordinate_descent(g: &[f64], c: &[f64], n: usize, sweeps: usize, tol: f64) -> Vec<f64> {
    coordinate_descent_from(g, c, n, vec![0.0; n], sweeps, tol)
}

/// [`coordinate_descent`] from a feasible start `x`.
fn coordinate_descent_from(
    g: &[f64],
    c: &[f64],
    n: usize,
    mut x: Vec<f64>,
    sweeps: usize,
    tol: f64,
) -> Vec<f64> {
    // r = G x − c, kept up to date.
    let mut r: Vec<f64> = (0..n)
        .map(|i| {
            let row = &g[i * n..(i + 1) * n];
            row.iter().zip(&x).map(|(a, b)| a * b).sum::<f64>() - c[i]
        })
        .collect();
    // Sweeps alternate between all coordinates and only the nonzero ones: the full
    // sweep that finds nothing to move ends the descent.
    let mut full = true;
    for sweep in 0..sweeps {
        let mut biggest = 0.0_f64;
        for j in 0..n {
            let d = g[j * n + j];
            if d <= 0.0 || (!full && x[j] == 0.0) {
                continue;
            }
            let new = (x[j] - r[j] / d).max(0.0);
            let delta = new - x[j];
            if delta != 0.0 {
                x[j] = new;
                let col = &g[j * n..(j + 1) * n];
                for (ri, &gij) in r.iter_mut().zip(col) {
                    *ri += gij * delta;
                }
                biggest = biggest.max(delta.abs() * d.sqrt());
            }
        }
        let size = x
            .iter()
            .enumerate()
            .map(|(j, &v)| v * g[j * n + j].sqrt())
            .fold(0.0_f64, f64::max);
        let converged = biggest <= tol * size.max(f64::MIN_POSITIVE);
        if converged && full {
            break;
        }
        full = converged || sweep % 8 == 7;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn problem(rows: usize, n: usize, truth: &[f64], seed: u64) -> NormalEquations {
        let mut rng = Rng::new(seed);
        let mut ne = NormalEquations::new(n);
        for _ in 0..rows {
            let a: Vec<f64> = (0..n).map(|_| rng.uniform()).collect();
            let b: f64 = a.iter().zip(truth).map(|(x, y)| x * y).sum();
            ne.add_row(&a, b, 1.0);
        }
        ne
    }

    #[test]
    fn recovers_a_nonnegative_truth_exactly() {
        let truth = [0.0, 1.5, 0.0, 2.0, 0.25];
        let ne = problem(50, 5, &truth, 3);
        let x = ne.solve_nonnegative();
        for (a, b) in x.iter().zip(&truth) {
            assert!((a - b).abs() < 1e-9, "{x:?}");
        }
        assert!(ne.residual(&x) < 1e-12);
    }

    #[test]
    fn clamps_where_the_unconstrained_solution_is_negative() {
        // b = a0 − a1: the unconstrained solution (1, −1) is infeasible; the NNLS
        // optimum sets x1 = 0 and fits x0 alone: x0 = Σ a0 b / Σ a0².
        let mut rng = Rng::new(9);
        let mut ne = NormalEquations::new(2);
        let (mut ab, mut aa) = (0.0, 0.0);
        for _ in 0..40 {
            let a = [rng.uniform(), rng.uniform()];
            let b = a[0] - a[1];
            ab += a[0] * b;
            aa += a[0] * a[0];
            ne.add_row(&a, b, 1.0);
        }
        let x = ne.solve_nonnegative();
        assert_eq!(x[1], 0.0);
        assert!((x[0] - (ab / aa).max(0.0)).abs() < 1e-9, "{x:?}");
    }

    #[test]
    fn difference_and_ridge_rows_equal_stacked_rows() {
        // The penalties written into the Gram matrix are the same problem as the rows
        // √w·(e_0 − e_2) ≈ 0 and √w·e_1 ≈ √w·3 added with add_row.
        let truth = [1.0, 2.0, 0.5];
        let mut a = problem(30, 3, &truth, 11);
        let mut b = a.clone();
        a.add_difference(2, 0, 4.0);
        a.add_ridge(1, 9.0, 3.0);
        b.add_row(&[1.0, 0.0, -1.0], 0.0, 4.0);
        b.add_row(&[0.0, 1.0, 0.0], 3.0, 9.0);
        let (xa, xb) = (a.solve_nonnegative(), b.solve_nonnegative());
        for i in 0..3 {
            assert!((xa[i] - xb[i]).abs() < 1e-12, "{xa:?} {xb:?}");
        }
        assert!((a.residual(&xa) - b.residual(&xb)).abs() < 1e-9);
        assert!(a.diagonal_mean() > 0.0);
    }

    #[test]
    fn bounded_solve_respects_its_boxes_and_finds_the_interior_optimum() {
        let truth = [1.0, 2.0, 0.5, 3.0];
        let ne = problem(60, 4, &truth, 13);
        let inf = f64::INFINITY;
        let free = ne.solve_bounded(&[-inf; 4], &[inf; 4], &[0.0; 4], 10_000, 1e-14);
        for i in 0..4 {
            assert!((free[i] - truth[i]).abs() < 1e-7, "{free:?}");
        }
        let (lo, hi) = ([0.0, 2.5, 0.0, 0.0], [0.8, 3.0, 1.0, 10.0]);
        let x = ne.solve_bounded(&lo, &hi, &truth, 10_000, 1e-14);
        for i in 0..4 {
            assert!(x[i] >= lo[i] && x[i] <= hi[i], "{x:?}");
        }
        assert_eq!(x[0], 0.8);
        assert_eq!(x[1], 2.5);
        // No feasible point is better than the solution.
        let r = ne.residual(&x);
        for probe in [
            [0.8, 2.5, 0.4, 3.1],
            [0.7, 2.6, 0.6, 2.9],
            [0.0, 3.0, 1.0, 2.0],
        ] {
            assert!(ne.residual(&probe) >= r - 1e-9, "{probe:?}");
        }
    }

    #[test]
    fn coordinate_descent_agrees_with_lawson_hanson() {
        let truth: Vec<f64> = (0..12)
            .map(|i| if i % 3 == 0 { 0.0 } else { i as f64 })
            .collect();
        let ne = problem(200, 12, &truth, 5);
        let g = ne.symmetric();
        let a = lawson_hanson(&g, &ne.rhs, 12);
        let b = coordinate_descent(&g, &ne.rhs, 12, 100_000, 1e-13);
        for i in 0..12 {
            assert!((a[i] - truth[i]).abs() < 1e-8, "{a:?}");
            assert!((b[i] - truth[i]).abs() < 1e-5, "{b:?}");
        }
    }
}
