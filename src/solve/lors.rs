//! LORS (Eq. 1 of the LORS paper): min_W ||XW - X||_F^2 + lambda ||W||_{2,1}, W in R^{s x s},
//! where ||W||_{2,1} is the sum of the l2 norms of the rows w^i.
//!
//! Everything is done in Gram form. With G = X^T X the objective is
//! tr((W - I)^T G (W - I)) + lambda sum_i ||w^i||_2, so after G (O(d s^2)) every step costs O(s^3)
//! and does not depend on d. Optimality (subgradient) conditions, with g_i the i-th row of G:
//! 2 (G (W - I))_i + lambda w^i / ||w^i|| = 0 for nonzero rows, ||2 (G (W - I))_i|| <= lambda for zero
//! rows. In particular W = 0 is optimal exactly when lambda >= 2 max_i ||g_i||.

use std::fmt;
use std::str::FromStr;

use faer::linalg::matmul::matmul;
use faer::prelude::Solve;
use faer::{Accum, Mat, MatRef, Par, Side};
use serde::{Deserialize, Serialize};

use super::gram::gram_from_columns;
use super::selection::select_templates_with_fallback;

/// Errors of the LORS solvers and of template selection.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LorsError {
    /// No scenes (s = 0).
    #[error("no scenes: X must have at least one column")]
    Empty,
    /// Scenes with zero-length features (d = 0).
    #[error("scene features are empty (d = 0)")]
    EmptyFeatures,
    /// A NaN or infinite value in an input.
    #[error("non-finite value in {what} {index}")]
    NonFinite { what: &'static str, index: usize },
    /// Inconsistent sizes.
    #[error("mismatched {what} at {index}: expected {expected}, got {got}")]
    Mismatched {
        what: &'static str,
        index: usize,
        expected: usize,
        got: usize,
    },
    /// lambda must be finite and >= 0.
    #[error("invalid lambda {0}: must be finite and >= 0")]
    InvalidLambda(f64),
    /// gamma must lie in (0, 1].
    #[error("invalid gamma {0}: must be in (0, 1]")]
    InvalidGamma(f64),
    /// Another solver parameter is out of range.
    #[error("invalid parameter {name} = {value}: {requirement}")]
    InvalidParam {
        name: &'static str,
        value: f64,
        requirement: &'static str,
    },
    /// The Gram matrix is not symmetric or has a negative diagonal, so it is not X^T X of any X.
    #[error("not a Gram matrix: {0}")]
    NotGram(String),
    /// rho must be finite and >= 0.
    #[error("invalid representativeness rho[{index}] = {value}: must be finite and >= 0")]
    InvalidRho { index: usize, value: f64 },
    /// Every rho is zero, so coverage of the total selects nothing; see
    /// [`select_templates_with_fallback`](super::select_templates_with_fallback).
    #[error(
        "total representativeness is zero (every row of W vanished); a fallback order is needed"
    )]
    ZeroRepresentativeness,
    /// A factorisation produced non-finite numbers.
    #[error("numerical failure: {0}")]
    Numerical(&'static str),
    /// The caller's stop check asked the solver to give up (between iterations); no W is returned,
    /// because a partial iterate is not the optimum the caller asked for.
    #[error("solve cancelled")]
    Cancelled,
}

/// Which solver computes W.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
#[serde(rename_all = "lowercase")]
pub enum LorsMethod {
    /// The paper's Algorithm 1 (iteratively reweighted least squares), with eps smoothing.
    Algorithm1,
    /// Damped projected Newton on the row-norm (variational) form of Eq. 1: s unknowns instead of
    /// s^2, quadratic convergence, exact zero rows. Same optimum as Algorithm 1 (tested).
    #[default]
    Fast,
    /// The independent reference solver [`solve_lors_fista`](super::solve_lors_fista): accelerated
    /// proximal gradient. Slow on ill-conditioned G; meant for checking.
    Fista,
}

impl LorsMethod {
    /// The lowercase name used in JSON and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            LorsMethod::Algorithm1 => "algorithm1",
            LorsMethod::Fast => "fast",
            LorsMethod::Fista => "fista",
        }
    }
}

impl fmt::Display for LorsMethod {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for LorsMethod {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "algorithm1" | "alg1" => Ok(LorsMethod::Algorithm1),
            "fast" => Ok(LorsMethod::Fast),
            "fista" => Ok(LorsMethod::Fista),
            other => Err(format!(
                "unknown LORS method {other:?} (expected fast, algorithm1 or fista)"
            )),
        }
    }
}

/// Solver parameters.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
#[serde(default)]
pub struct LorsParams {
    /// Weight of the l2,1 penalty (>= 0). 0 returns W = I (see [`solve_lors_gram`]).
    pub lambda: f64,
    /// Solver.
    pub method: LorsMethod,
    /// Algorithm1: reweighting iterations. Fast: Newton steps. Fista: gradient steps.
    pub max_iter: usize,
    /// Algorithm1: stop when the relative objective decrease falls below `tol`.
    /// Fast: `converged` reports whether [`optimality_residual`] is at most `tol` (Newton itself
    /// runs until its gradient is at rounding level). Fista: stop when a step moves W by at most
    /// `tol` relative to ||W||_F.
    pub tol: f64,
    /// Algorithm1 smoothing: W_0 = (G + eps I)^{-1} G and D_ii = 1 / (2 ||w^i|| + eps), which keeps
    /// both systems solvable when G is singular or a row vanishes.
    pub eps: f64,
}

impl Default for LorsParams {
    fn default() -> Self {
        LorsParams {
            lambda: 1.0,
            method: LorsMethod::Fast,
            max_iter: 2000,
            tol: 1e-9,
            eps: 1e-10,
        }
    }
}

/// A solved LORS problem.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct LorsSolution {
    /// W, s x s, as rows w^i.
    pub w: Vec<Vec<f64>>,
    /// Representativeness rho_i = ||w^i||_1 of scene i.
    pub rho: Vec<f64>,
    /// Objective after the start point and after every iteration (never empty).
    pub objective: Vec<f64>,
    /// Iterations performed (see [`LorsParams::max_iter`]).
    pub iterations: usize,
    /// Whether the stopping rule of the method was met before `max_iter`.
    pub converged: bool,
    /// The method that produced W.
    pub method: LorsMethod,
    /// The lambda that was solved for.
    pub lambda: f64,
    /// Row sums of G: how similar each scene is to all the others. Used to pick the single kept
    /// scene when every row of W vanishes (lambda >= 2 max_i ||g_i||).
    pub gram_row_sums: Vec<f64>,
}

impl LorsSolution {
    /// The objective at the returned W.
    pub fn final_objective(&self) -> f64 {
        self.objective.last().copied().unwrap_or(f64::NAN)
    }

    /// Number of scenes s.
    pub fn scenes(&self) -> usize {
        self.rho.len()
    }

    /// Templates to keep for `gamma`, sorted by rho descending (ties by index).
    ///
    /// lambda = 0 asks for no sparsity, so every scene is kept (W = I has equal rho, and coverage
    /// of the total would otherwise keep an arbitrary ceil(gamma s) of equally representative
    /// scenes). When every row vanished (total rho 0) the one scene with the largest Gram row sum
    /// is kept, since a place needs at least one template. Otherwise this is
    /// [`select_templates`](super::select_templates).
    pub fn select_templates(&self, gamma: f64) -> Result<Vec<usize>, LorsError> {
        if self.lambda == 0.0 {
            super::selection::check_gamma(gamma)?;
            let all = vec![1.0; self.rho.len()];
            return select_templates_with_fallback(&all, &self.gram_row_sums, 1.0);
        }
        select_templates_with_fallback(&self.rho, &self.gram_row_sums, gamma)
    }
}

/// Solves LORS for X given as s columns (scene features) of equal length d.
pub fn solve_lors(columns: &[&[f32]], params: &LorsParams) -> Result<LorsSolution, LorsError> {
    solve_lors_until(columns, params, &|| false)
}

/// [`solve_lors`] that polls `stop` between iterations (see [`solve_lors_gram_until`]).
pub fn solve_lors_until(
    columns: &[&[f32]],
    params: &LorsParams,
    stop: &dyn Fn() -> bool,
) -> Result<LorsSolution, LorsError> {
    check_params(params)?;
    let s = columns.len();
    let gram = gram_from_columns(columns)?;
    solve_lors_gram_until(&gram, s, params, stop)
}

/// Solves LORS from a precomputed s x s Gram matrix G = X^T X (row-major).
///
/// lambda = 0: every W with XW = X is optimal (a whole affine set when G is singular); this returns
/// W = I, the choice in which every scene represents exactly itself.
pub fn solve_lors_gram(
    gram: &[f64],
    s: usize,
    params: &LorsParams,
) -> Result<LorsSolution, LorsError> {
    solve_lors_gram_until(gram, s, params, &|| false)
}

/// [`solve_lors_gram`] that calls `stop` before every iteration (and, for `Fast`, before every
/// line-search trial) and fails with [`LorsError::Cancelled`] once it returns true. One check
/// costs one call, so a caller can bound how long a cancel waits by one O(s^3) step instead of a
/// whole solve. `Fista` (the checking solver) does not poll.
pub fn solve_lors_gram_until(
    gram: &[f64],
    s: usize,
    params: &LorsParams,
    stop: &dyn Fn() -> bool,
) -> Result<LorsSolution, LorsError> {
    check_params(params)?;
    let g = checked_gram(gram, s)?;
    let lambda = params.lambda;
    let outcome = if lambda == 0.0 {
        Outcome {
            w: identity(s),
            objective: vec![0.0],
            iterations: 0,
            converged: true,
        }
    } else {
        match params.method {
            LorsMethod::Algorithm1 => algorithm1(&g, s, params, stop)?,
            LorsMethod::Fast => fast(&g, s, params, stop)?,
            LorsMethod::Fista => {
                let reference =
                    super::reference::solve_lors_fista(&g, s, lambda, params.max_iter, params.tol)?;
                Outcome {
                    w: reference.w.concat(),
                    objective: reference.objective,
                    iterations: reference.iterations,
                    converged: reference.converged,
                }
            }
        }
    };
    Ok(finish(&g, s, params.method, lambda, outcome))
}

/// The LORS objective tr((W - I)^T G (W - I)) + lambda ||W||_{2,1} for W given as rows.
pub fn lors_objective(
    gram: &[f64],
    s: usize,
    w: &[Vec<f64>],
    lambda: f64,
) -> Result<f64, LorsError> {
    let g = checked_gram(gram, s)?;
    let flat = flatten_rows(w, s)?;
    Ok(objective(&g, s, &flat, lambda))
}

/// Relative violation of the optimality conditions at W (rows):
/// max_i r_i / max(lambda, 2 max_i ||g_i||), where for a row with ||w^i|| > `zero_row_tol`
/// r_i = ||2 (G (W - I))_i + lambda w^i / ||w^i|| || and for the other rows
/// r_i = max(0, ||2 (G (W - I))_i|| - lambda). The denominator is the size of the gradient at
/// W = 0, so the value is scale-free; 0 means exactly optimal.
pub fn optimality_residual(
    gram: &[f64],
    s: usize,
    w: &[Vec<f64>],
    lambda: f64,
    zero_row_tol: f64,
) -> Result<f64, LorsError> {
    let g = checked_gram(gram, s)?;
    let flat = flatten_rows(w, s)?;
    if !lambda.is_finite() || lambda < 0.0 {
        return Err(LorsError::InvalidLambda(lambda));
    }
    Ok(residual(&g, s, &flat, lambda, zero_row_tol))
}

// ---------------------------------------------------------------------------------------------
// Validation and shared helpers. Internally W and G are row-major flat s*s vectors.

fn check_params(params: &LorsParams) -> Result<(), LorsError> {
    if !params.lambda.is_finite() || params.lambda < 0.0 {
        return Err(LorsError::InvalidLambda(params.lambda));
    }
    if !params.tol.is_finite() || params.tol < 0.0 {
        return Err(LorsError::InvalidParam {
            name: "tol",
            value: params.tol,
            requirement: "must be finite and >= 0",
        });
    }
    if !params.eps.is_finite() || params.eps <= 0.0 {
        return Err(LorsError::InvalidParam {
            name: "eps",
            value: params.eps,
            requirement: "must be finite and > 0",
        });
    }
    if params.max_iter == 0 {
        return Err(LorsError::InvalidParam {
            name: "max_iter",
            value: 0.0,
            requirement: "must be >= 1",
        });
    }
    Ok(())
}

/// Validates G and returns it symmetrised, so that later steps can rely on exact symmetry.
fn checked_gram(gram: &[f64], s: usize) -> Result<Vec<f64>, LorsError> {
    if s == 0 {
        return Err(LorsError::Empty);
    }
    if gram.len() != s * s {
        return Err(LorsError::Mismatched {
            what: "gram length (s * s)",
            index: 0,
            expected: s * s,
            got: gram.len(),
        });
    }
    if let Some(index) = gram.iter().position(|v| !v.is_finite()) {
        return Err(LorsError::NonFinite {
            what: "gram entry",
            index,
        });
    }
    let max_diag = (0..s).map(|i| gram[i * s + i]).fold(0.0_f64, f64::max);
    let tolerance = 1e-8 * max_diag.max(f64::MIN_POSITIVE);
    let mut g = vec![0.0; s * s];
    for i in 0..s {
        if gram[i * s + i] < -tolerance {
            return Err(LorsError::NotGram(format!(
                "negative diagonal entry G[{i}][{i}] = {}",
                gram[i * s + i]
            )));
        }
        for j in 0..s {
            let (a, b) = (gram[i * s + j], gram[j * s + i]);
            if (a - b).abs() > tolerance {
                return Err(LorsError::NotGram(format!(
                    "not symmetric: G[{i}][{j}] = {a}, G[{j}][{i}] = {b}"
                )));
            }
            g[i * s + j] = 0.5 * (a + b);
        }
        g[i * s + i] = g[i * s + i].max(0.0);
    }
    Ok(g)
}

fn flatten_rows(w: &[Vec<f64>], s: usize) -> Result<Vec<f64>, LorsError> {
    if w.len() != s {
        return Err(LorsError::Mismatched {
            what: "number of rows of W",
            index: 0,
            expected: s,
            got: w.len(),
        });
    }
    let mut flat = Vec::with_capacity(s * s);
    for (index, row) in w.iter().enumerate() {
        if row.len() != s {
            return Err(LorsError::Mismatched {
                what: "length of row of W",
                index,
                expected: s,
                got: row.len(),
            });
        }
        if let Some(j) = row.iter().position(|v| !v.is_finite()) {
            return Err(LorsError::NonFinite {
                what: "W entry",
                index: index * s + j,
            });
        }
        flat.extend_from_slice(row);
    }
    Ok(flat)
}

fn identity(s: usize) -> Vec<f64> {
    let mut w = vec![0.0; s * s];
    for i in 0..s {
        w[i * s + i] = 1.0;
    }
    w
}

fn row(w: &[f64], s: usize, i: usize) -> &[f64] {
    &w[i * s..(i + 1) * s]
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

fn mat_from_row_major(v: &[f64], rows: usize, cols: usize) -> Mat<f64> {
    Mat::from_fn(rows, cols, |i, j| v[i * cols + j])
}

fn row_major_from_mat(m: MatRef<'_, f64>) -> Vec<f64> {
    let (rows, cols) = (m.nrows(), m.ncols());
    let mut out = vec![0.0; rows * cols];
    for i in 0..rows {
        for j in 0..cols {
            out[i * cols + j] = m[(i, j)];
        }
    }
    out
}

/// G W (row-major) through faer's matmul.
fn gram_times(g: &[f64], s: usize, w: &[f64]) -> Vec<f64> {
    let gm = mat_from_row_major(g, s, s);
    let wm = mat_from_row_major(w, s, s);
    let mut out = Mat::<f64>::zeros(s, s);
    matmul(
        out.as_mut(),
        Accum::Replace,
        gm.as_ref(),
        wm.as_ref(),
        1.0,
        Par::Seq,
    );
    row_major_from_mat(out.as_ref())
}

/// Objective evaluated from R = W - I (not by expanding the square), which keeps its relative
/// accuracy when the data term is tiny.
fn objective(g: &[f64], s: usize, w: &[f64], lambda: f64) -> f64 {
    let mut r = w.to_vec();
    for i in 0..s {
        r[i * s + i] -= 1.0;
    }
    let gr = gram_times(g, s, &r);
    let data: f64 = r.iter().zip(&gr).map(|(a, b)| a * b).sum();
    let penalty: f64 = (0..s).map(|i| norm(row(w, s, i))).sum();
    data.max(0.0) + lambda * penalty
}

fn gradient_scale(g: &[f64], s: usize, lambda: f64) -> f64 {
    let max_row = (0..s).map(|i| norm(row(g, s, i))).fold(0.0, f64::max);
    lambda.max(2.0 * max_row).max(f64::MIN_POSITIVE)
}

fn residual(g: &[f64], s: usize, w: &[f64], lambda: f64, zero_row_tol: f64) -> f64 {
    let gw = gram_times(g, s, w);
    let mut worst = 0.0_f64;
    let mut grad = vec![0.0; s];
    for i in 0..s {
        for j in 0..s {
            grad[j] = 2.0 * (gw[i * s + j] - g[i * s + j]);
        }
        let wi = row(w, s, i);
        let wn = norm(wi);
        let r = if wn > zero_row_tol && wn > 0.0 {
            let mut acc = 0.0;
            for j in 0..s {
                let v = grad[j] + lambda * wi[j] / wn;
                acc += v * v;
            }
            acc.sqrt()
        } else {
            (norm(&grad) - lambda).max(0.0)
        };
        worst = worst.max(r);
    }
    worst / gradient_scale(g, s, lambda)
}

struct Outcome {
    w: Vec<f64>,
    objective: Vec<f64>,
    iterations: usize,
    converged: bool,
}

fn finish(g: &[f64], s: usize, method: LorsMethod, lambda: f64, out: Outcome) -> LorsSolution {
    let w: Vec<Vec<f64>> = (0..s).map(|i| row(&out.w, s, i).to_vec()).collect();
    let rho = w.iter().map(|r| r.iter().map(|v| v.abs()).sum()).collect();
    let gram_row_sums = (0..s).map(|i| row(g, s, i).iter().sum()).collect();
    LorsSolution {
        w,
        rho,
        objective: out.objective,
        iterations: out.iterations,
        converged: out.converged,
        method,
        lambda,
        gram_row_sums,
    }
}

/// Solves (G + diag(shift)) W = G for symmetric positive definite G + diag(shift).
fn solve_shifted(g: &[f64], s: usize, shift: &[f64]) -> Result<Vec<f64>, LorsError> {
    let gm = mat_from_row_major(g, s, s);
    let a = Mat::from_fn(s, s, |i, j| {
        if i == j {
            g[i * s + j] + shift[i]
        } else {
            g[i * s + j]
        }
    });
    let w = match a.llt(Side::Lower) {
        Ok(llt) => llt.solve(gm.as_ref()),
        // Rounding can make G + shift numerically indefinite when the shift is tiny; pivoted LU
        // still solves the (well-posed in exact arithmetic) system.
        Err(_) => a.partial_piv_lu().solve(gm.as_ref()),
    };
    let flat = row_major_from_mat(w.as_ref());
    if flat.iter().all(|v| v.is_finite()) {
        Ok(flat)
    } else {
        Err(LorsError::Numerical("Algorithm 1 linear system"))
    }
}

// ---------------------------------------------------------------------------------------------
// Algorithm 1 (the paper's solver).

fn algorithm1(
    g: &[f64],
    s: usize,
    params: &LorsParams,
    stop: &dyn Fn() -> bool,
) -> Result<Outcome, LorsError> {
    let lambda = params.lambda;
    let eps = params.eps;
    let mut w = solve_shifted(g, s, &vec![eps; s])?;
    let mut history = vec![objective(g, s, &w, lambda)];
    let mut converged = false;
    let mut iterations = 0;
    let mut shift = vec![0.0; s];
    while iterations < params.max_iter {
        if stop() {
            return Err(LorsError::Cancelled);
        }
        for (i, d) in shift.iter_mut().enumerate() {
            *d = lambda / (2.0 * norm(row(&w, s, i)) + eps);
        }
        w = solve_shifted(g, s, &shift)?;
        iterations += 1;
        let previous = history[history.len() - 1];
        let current = objective(g, s, &w, lambda);
        history.push(current);
        if previous - current <= params.tol * previous.abs().max(f64::MIN_POSITIVE) {
            converged = true;
            break;
        }
    }
    Ok(Outcome {
        w,
        objective: history,
        iterations,
        converged,
    })
}

// ---------------------------------------------------------------------------------------------
// Fast: projected Newton on the row-norm (variational) form.
//
// lambda ||w|| = min_{eta > 0} (lambda / 2) (||w||^2 / eta + eta), so with c = lambda / 2 and
// H = diag(eta) the problem is min_{eta >= 0} phi(eta), where the inner minimiser over W is
// W(eta) = H V(eta), V(eta) = (G H + c I)^{-1} G (symmetric), and
//   phi(eta)      = c (tr V + sum_k eta_k),
//   d phi / d eta_k = c (1 - ||v_k||^2)            (v_k: row k of V),
//   Hessian       = 2 c V o (V V^T)                (o: elementwise product).
// phi is convex (partial minimum of a jointly convex function), smooth, and has only s unknowns;
// it is defined at eta_k = 0, where row k of W is exactly zero. Algorithm 1 is the fixed-point
// iteration eta <- ||w(eta)|| on the same function; Newton's method with bound constraints
// (Bertsekas' projected Newton) converges quadratically and finds the zero rows in finitely many
// steps. At the optimum: eta_k = ||w^k|| on the support, ||v_k|| <= 1 (i.e. the zero-row
// condition) elsewhere.

/// Newton steps stop when every free gradient entry, which is the dimensionless 1 - ||v_k||^2,
/// is below this.
const NEWTON_GRADIENT_TOL: f64 = 1e-13;

/// A Newton step that lowers phi by at most this fraction of it changed nothing f64 can tell
/// (a few epsilon), and this many of them in a row end the iteration.
const STALLED_DECREASE: f64 = 4.0 * f64::EPSILON;
const STALLED_STEPS: usize = 3;

struct Point {
    eta: Vec<f64>,
    v: Mat<f64>,
    phi: f64,
}

fn evaluate(g: &Mat<f64>, eta: Vec<f64>, c: f64) -> Option<Point> {
    let s = g.nrows();
    let max_entry = (0..s).map(|k| g[(k, k)]).fold(0.0, f64::max);
    let max_eta = eta.iter().copied().fold(0.0, f64::max);
    // The symmetric form subtracts two terms of size ||G|| to get c V, losing about
    // ||G|| max(eta) / c of relative accuracy; it is used only while that loss stays negligible.
    let v = if c >= 1e-4 * max_entry * max_eta {
        v_symmetric(g, &eta, c)
    } else {
        None
    }
    .or_else(|| v_pivoted(g, &eta, c))?;
    let trace: f64 = (0..s).map(|k| v[(k, k)]).sum();
    let phi = c * (trace + eta.iter().sum::<f64>());
    if phi.is_finite() && (0..s).all(|i| (0..s).all(|j| v[(i, j)].is_finite())) {
        Some(Point { eta, v, phi })
    } else {
        None
    }
}

/// V = (G - B^T M^{-1} B) / c with B = H^(1/2) G and M = H^(1/2) G H^(1/2) + c I (Woodbury):
/// one Cholesky factorisation of an SPD matrix, symmetric by construction.
fn v_symmetric(g: &Mat<f64>, eta: &[f64], c: f64) -> Option<Mat<f64>> {
    let s = g.nrows();
    // Rows with eta_k = 0 contribute nothing to B and only c to M, so the factorisation runs on
    // the support alone: O(k^3 + k s^2) for k nonzero rows.
    let support: Vec<usize> = (0..s).filter(|&k| eta[k] > 0.0).collect();
    let k = support.len();
    if k == 0 {
        return Some(Mat::from_fn(s, s, |i, j| g[(i, j)] / c));
    }
    let root: Vec<f64> = support.iter().map(|&i| eta[i].sqrt()).collect();
    let m = Mat::from_fn(k, k, |a, b| {
        root[a] * g[(support[a], support[b])] * root[b] + if a == b { c } else { 0.0 }
    });
    let b = Mat::from_fn(k, s, |a, j| root[a] * g[(support[a], j)]);
    let y = m.llt(Side::Lower).ok()?.solve(b.as_ref());
    let mut t = Mat::<f64>::zeros(s, s);
    matmul(
        t.as_mut(),
        Accum::Replace,
        b.transpose(),
        y.as_ref(),
        1.0,
        Par::Seq,
    );
    Some(Mat::from_fn(s, s, |i, j| {
        (g[(i, j)] - 0.5 * (t[(i, j)] + t[(j, i)])) / c
    }))
}

/// V = (G H + c I)^{-1} G by pivoted LU. G H + c I has the eigenvalues of H^(1/2) G H^(1/2) + c I
/// (all >= c), so the system is well posed; slower than the symmetric form but without its
/// cancellation.
fn v_pivoted(g: &Mat<f64>, eta: &[f64], c: f64) -> Option<Mat<f64>> {
    let s = g.nrows();
    let a = Mat::from_fn(s, s, |i, j| {
        g[(i, j)] * eta[j] + if i == j { c } else { 0.0 }
    });
    let solved = a.partial_piv_lu().solve(g.as_ref());
    Some(Mat::from_fn(s, s, |i, j| {
        0.5 * (solved[(i, j)] + solved[(j, i)])
    }))
}

/// The LORS objective at W(eta) = H V in O(s^2): G (W - I) = -c V, so the data term is
/// c (tr V - sum_k eta_k ||v_k||^2) and the penalty is lambda sum_k eta_k ||v_k||.
fn objective_at(point: &Point, lambda: f64) -> f64 {
    let s = point.eta.len();
    let c = 0.5 * lambda;
    let mut data = 0.0;
    let mut penalty = 0.0;
    for k in 0..s {
        let row_sq: f64 = (0..s).map(|j| point.v[(k, j)] * point.v[(k, j)]).sum();
        data += c * (point.v[(k, k)] - point.eta[k] * row_sq);
        penalty += point.eta[k] * row_sq.sqrt();
    }
    data.max(0.0) + lambda * penalty
}

fn w_of(point: &Point) -> Vec<f64> {
    let s = point.eta.len();
    let mut w = vec![0.0; s * s];
    for i in 0..s {
        if point.eta[i] > 0.0 {
            for j in 0..s {
                w[i * s + j] = point.eta[i] * point.v[(i, j)];
            }
        }
    }
    w
}

fn fast(
    g: &[f64],
    s: usize,
    params: &LorsParams,
    stop: &dyn Fn() -> bool,
) -> Result<Outcome, LorsError> {
    let lambda = params.lambda;
    let c = 0.5 * lambda;
    let gm = mat_from_row_major(g, s, s);
    // W = 0 is optimal iff every ||g_k|| <= lambda / 2; answering that directly also covers G = 0.
    if (0..s).all(|k| norm(row(g, s, k)) <= c) {
        return Ok(Outcome {
            w: vec![0.0; s * s],
            objective: vec![objective(g, s, &vec![0.0; s * s], lambda)],
            iterations: 0,
            converged: true,
        });
    }
    // eta = 1 everywhere is the ridge-like start W = (G + c I)^{-1} G; eta is scale-free.
    let mut point =
        evaluate(&gm, vec![1.0; s], c).ok_or(LorsError::Numerical("LORS Newton start"))?;
    let mut history = vec![objective_at(&point, lambda)];
    let mut iterations = 0;
    let mut damping = MIN_DAMPING;
    let mut stalled_steps = 0;
    while iterations < params.max_iter {
        if stop() {
            return Err(LorsError::Cancelled);
        }
        let v = &point.v;
        let gradient: Vec<f64> = (0..s)
            .map(|k| c * (1.0 - (0..s).map(|j| v[(k, j)] * v[(k, j)]).sum::<f64>()))
            .collect();
        // Variables at (or numerically at) zero whose gradient pushes outwards stay at zero.
        let projected_step: f64 = (0..s)
            .map(|k| (point.eta[k] - (point.eta[k] - gradient[k] / c).max(0.0)).abs())
            .fold(0.0, f64::max);
        let bound_tol = projected_step.min(1e-8);
        let free: Vec<usize> = (0..s)
            .filter(|&k| !(point.eta[k] <= bound_tol && gradient[k] > 0.0))
            .collect();
        let mut is_free = vec![false; s];
        for &k in &free {
            is_free[k] = true;
        }
        let free_gradient = free
            .iter()
            .map(|&k| gradient[k].abs() / c)
            .fold(0.0, f64::max);
        if free_gradient <= NEWTON_GRADIENT_TOL {
            break;
        }
        iterations += 1;
        let hessian = hessian(v, c, &free);
        // Levenberg-Marquardt damping of the Newton step: tiny when the quadratic model is good
        // (quadratic convergence), large where phi is nearly linear (rank-deficient G), where it
        // turns the step into a short projected gradient step that always decreases phi.
        let mut next = None;
        for _ in 0..40 {
            // Up to 40 trials of one O(s^3) evaluation each: polled here too, so a cancel waits
            // for one evaluation, not one whole Newton step.
            if stop() {
                return Err(LorsError::Cancelled);
            }
            let Some(direction) = damped_direction(&hessian, damping, &free, &gradient, s) else {
                damping = (damping * 10.0).min(MAX_DAMPING);
                continue;
            };
            // Bound variables are set to exactly zero (they may sit just above it).
            let trial: Vec<f64> = (0..s)
                .map(|k| {
                    if is_free[k] {
                        (point.eta[k] + direction[k]).max(0.0)
                    } else {
                        0.0
                    }
                })
                .collect();
            let predicted: f64 = (0..s)
                .map(|k| gradient[k] * (trial[k] - point.eta[k]))
                .sum();
            if let Some(candidate) = evaluate(&gm, trial, c) {
                let slack = 1e-15 * point.phi.abs();
                if candidate.phi <= point.phi + 1e-4 * predicted + slack {
                    next = Some(candidate);
                    damping = (damping * 0.1).max(MIN_DAMPING);
                    break;
                }
            }
            if damping >= MAX_DAMPING {
                break;
            }
            damping = (damping * 10.0).min(MAX_DAMPING);
        }
        // No decrease possible any more: phi is at rounding level of its minimum.
        let Some(next) = next else { break };
        // When G is large against lambda, 1 - ||v_k||^2 cancels to rounding noise above the
        // gradient tolerance, and steps keep being accepted that change phi only at rounding
        // level: a few of those in a row mean the minimum is reached as closely as f64 allows.
        let stalled = point.phi - next.phi <= STALLED_DECREASE * point.phi.abs();
        stalled_steps = if stalled { stalled_steps + 1 } else { 0 };
        point = next;
        history.push(objective_at(&point, lambda));
        if stalled_steps >= STALLED_STEPS {
            break;
        }
    }
    let point = merge_parallel_scenes(&gm, point, c);
    let w = w_of(&point);
    if let Some(last) = history.last_mut() {
        *last = objective(g, s, &w, lambda);
    }
    let converged = residual(g, s, &w, lambda, 0.0) <= params.tol.max(1e-12);
    Ok(Outcome {
        w,
        objective: history,
        iterations,
        converged,
    })
}

/// Parallel scenes (x_b = alpha x_a, alpha > 0, identical scenes being the case alpha = 1) make the
/// optimum non-unique: phi depends on eta only through X H X^T = sum_k eta_k x_k x_k^T, hence on a
/// group of parallel scenes only through E = sum_k eta_k ||x_k||^2, while the penalty part
/// sum_k eta_k is smallest when all of E sits on the member of largest norm. Moving it there is
/// therefore optimal and keeps a single template per group, which is what identical scenes call
/// for. Ties in norm go to the lowest index.
fn merge_parallel_scenes(g: &Mat<f64>, point: Point, c: f64) -> Point {
    let s = g.nrows();
    let mut group_of: Vec<usize> = (0..s).collect();
    for b in 0..s {
        for a in 0..b {
            let (gaa, gbb, gab) = (g[(a, a)], g[(b, b)], g[(a, b)]);
            let parallel =
                gaa > 0.0 && gbb > 0.0 && gab > 0.0 && gab * gab >= gaa * gbb * (1.0 - 1e-12);
            if parallel && group_of[a] == a {
                group_of[b] = a;
                break;
            }
        }
    }
    let mut eta = point.eta.clone();
    let mut changed = false;
    for leader in 0..s {
        let members: Vec<usize> = (0..s).filter(|&k| group_of[k] == leader).collect();
        if members.len() < 2 || members.iter().filter(|&&k| eta[k] > 0.0).count() == 0 {
            continue;
        }
        let mut target = members[0];
        for &k in &members {
            if g[(k, k)] > g[(target, target)] {
                target = k;
            }
        }
        let effective: f64 = members.iter().map(|&k| eta[k] * g[(k, k)]).sum();
        if members.iter().all(|&k| k == target || eta[k] == 0.0) {
            continue;
        }
        for &k in &members {
            eta[k] = 0.0;
        }
        eta[target] = effective / g[(target, target)];
        changed = true;
    }
    if !changed {
        return point;
    }
    match evaluate(g, eta, c) {
        Some(candidate) if candidate.phi <= point.phi + 1e-12 * point.phi.abs() => candidate,
        _ => point,
    }
}

/// Hessian of phi restricted to the free variables: 2 c V o (V V^T).
fn hessian(v: &Mat<f64>, c: f64, free: &[usize]) -> Mat<f64> {
    let s = v.nrows();
    let k = free.len();
    let rows = Mat::from_fn(k, s, |a, j| v[(free[a], j)]);
    let mut gram_rows = Mat::<f64>::zeros(k, k);
    matmul(
        gram_rows.as_mut(),
        Accum::Replace,
        rows.as_ref(),
        rows.transpose(),
        1.0,
        Par::Seq,
    );
    Mat::from_fn(k, k, |a, b| {
        2.0 * c * v[(free[a], free[b])] * gram_rows[(a, b)]
    })
}

const MIN_DAMPING: f64 = 1e-12;
const MAX_DAMPING: f64 = 1e12;

/// Solves (Q_FF + mu q I) d_F = -grad_F (q: the largest diagonal entry of Q_FF, so that mu is
/// scale-free); d is zero on the bound variables.
fn damped_direction(
    hessian: &Mat<f64>,
    damping: f64,
    free: &[usize],
    gradient: &[f64],
    s: usize,
) -> Option<Vec<f64>> {
    let k = free.len();
    let scale = (0..k)
        .map(|a| hessian[(a, a)])
        .fold(0.0, f64::max)
        .max(f64::MIN_POSITIVE);
    let mut q = hessian.clone();
    for a in 0..k {
        q[(a, a)] += damping * scale;
    }
    let rhs = Mat::from_fn(k, 1, |a, _| -gradient[free[a]]);
    let solved = q.llt(Side::Lower).ok()?.solve(rhs.as_ref());
    let mut direction = vec![0.0; s];
    for (a, &i) in free.iter().enumerate() {
        direction[i] = solved[(a, 0)];
    }
    direction.iter().all(|d| d.is_finite()).then_some(direction)
}
