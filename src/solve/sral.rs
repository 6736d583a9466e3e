//! SRAL (shared representative appearance learning, Eq. 5 of the SRAL paper): learn per-modality
//! weights from a multimodal least-squares fit with two nested group penalties,
//!
//!   min_W  J(W) = ||X^T W - Y||_F^2 + lambda1 ||W||_{2,1} + lambda2 ||W||_M,
//!
//! with X (d x n) the training samples as columns, each the concatenation of M modality blocks,
//! Y (n x c) the one-hot class indicator, ||W||_{2,1} = sum_i ||w^i||_2 over the d rows and
//! ||W||_M = sum_m ||W_m||_F over the row blocks of the modalities. The modality weights are
//! omega_m = ||W_m||_F / sum_k ||W_k||_F.
//!
//! Scaling: the lambdas multiply the penalties exactly as written above (the paper's Eq. 5), NOT
//! the scaling of the authors' reference code, which puts a factor 0.5 in front of the data term.
//! Multiplying that objective by 2 shows that the reference code's lambda equals this module's
//! (the paper's) lambda / 2: double a value taken from that code before using it here.
//!
//! Solver ([`solve_sral`]): the paper's Algorithm 1, iteratively reweighted least squares. Each
//! step solves (X X^T + D) W = X Y for the diagonal D = lambda1 D1 + lambda2 D2,
//! D1_ii = 1 / (2 ||w^i|| + e1), D2 = 1 / (2 ||W_m|| + e2) on the rows of block m, where e1 and e2
//! are `eps` times the largest row and block norm (scale-free smoothing that keeps D finite as
//! rows vanish). When d > n the d x d system is never formed: by the push-through (Woodbury)
//! identity W = D^-1 X (X^T D^-1 X + I)^-1 Y, one n x n Cholesky factorisation per step, so a
//! step costs O(n^2 d + n^3). When d <= n the d x d system is factorised directly.
//!
//! Optimality conditions (the subgradient of J contains 0), with G = 2 X (X^T W - Y) and g_i its
//! rows, for row i of block m:
//! - w^i != 0 (so W_m != 0): g_i + lambda1 w^i / ||w^i|| + lambda2 w^i / ||W_m||_F = 0;
//! - w^i = 0 in a block with W_m != 0: ||g_i|| <= lambda1;
//! - W_m = 0: ||S(G_m)||_F <= lambda2, where S shrinks every row g_i of the block to
//!   max(0, ||g_i|| - lambda1) g_i / ||g_i|| (row-wise group soft-thresholding). This is the
//!   condition that G_m = lambda1 U_m + lambda2 V_m for some U_m with rows in the unit ball and
//!   some V_m in the unit Frobenius ball: the best U_m absorbs min(||g_i||, lambda1) of each row.
//!
//! In particular W = 0 is optimal exactly when every block satisfies the last condition at
//! G = -2 X Y; the solver checks that first and returns an exact zero (see
//! [`sral_lambda2_max`]). Algorithm 1 itself only drives rows towards zero geometrically, so
//! every few steps (and when it stops) rows and blocks that are tiny and satisfy their zero
//! condition are set to exactly zero, only if that does not raise J, and the iteration continues
//! on the remaining support. At the end the zero conditions are checked again and any row zeroed
//! too early rejoins the iteration.

use std::ops::Range;

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::prelude::Solve;
use faer::{Accum, Mat, MatRef, Par, Side};
use serde::{Deserialize, Serialize};

pub use super::sral_reference::solve_sral_proximal;

/// Errors of the SRAL solvers and of the modality weights.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SralError {
    /// No training samples (n = 0).
    #[error("no samples: X must have at least one column")]
    NoSamples,
    /// Samples with zero-length features (d = 0).
    #[error("sample features are empty (d = 0)")]
    EmptyFeatures,
    /// c = 0: there is no class to fit.
    #[error("no classes (classes = 0)")]
    NoClasses,
    /// Inconsistent sizes.
    #[error("mismatched {what} at {index}: expected {expected}, got {got}")]
    Mismatched {
        what: &'static str,
        index: usize,
        expected: usize,
        got: usize,
    },
    /// A modality of length 0 has no rows, so its weight would be meaningless.
    #[error("modality {index} has length 0")]
    EmptyModality { index: usize },
    /// The modality lengths must partition the d features.
    #[error("modality lengths sum to {sum}, but the samples have d = {d} features")]
    ModalitySum { sum: usize, d: usize },
    /// A label is not a valid class index.
    #[error("label {label} of sample {sample} is not below the class count {classes}")]
    LabelOutOfRange {
        sample: usize,
        label: usize,
        classes: usize,
    },
    /// A NaN or infinite feature value.
    #[error("non-finite value in sample (column) {column} at feature index {index}")]
    NonFinite { column: usize, index: usize },
    /// A NaN or infinite entry of a W passed in.
    #[error("non-finite value in W at flat index {index}")]
    NonFiniteWeight { index: usize },
    /// lambda1 and lambda2 must be finite and >= 0.
    #[error("invalid {name} = {value}: must be finite and >= 0")]
    InvalidLambda { name: &'static str, value: f64 },
    /// Another solver parameter is out of range.
    #[error("invalid parameter {name} = {value}: {requirement}")]
    InvalidParam {
        name: &'static str,
        value: f64,
        requirement: &'static str,
    },
    /// Every block of W is zero (the lambdas are at or above the W = 0 threshold), so the
    /// modality weights 0 / 0 are undefined; the caller should fall back (e.g. to equal weights).
    #[error("every modality block of W is zero, so there are no modality weights")]
    AllWeightsVanished,
    /// A factorisation or iteration produced non-finite numbers.
    #[error("numerical failure: {0}")]
    Numerical(&'static str),
}

/// Solver parameters.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
#[serde(default)]
pub struct SralParams {
    /// Weight of the row penalty ||W||_{2,1} (>= 0), on the paper's scaling (see the module doc).
    pub lambda1: f64,
    /// Weight of the modality penalty ||W||_M (>= 0), on the paper's scaling.
    pub lambda2: f64,
    /// Algorithm 1: reweighting steps. Proximal solver: gradient steps.
    pub max_iter: usize,
    /// Algorithm 1: stop when the objective decreases by at most `tol` relative to its value.
    /// Proximal solver: stop when a step moves W by at most `tol` relative to ||W||_F.
    pub tol: f64,
    /// Relative smoothing, > 0: the reweighting uses 1 / (2 ||.|| + eps * largest norm), and
    /// lambda1 = lambda2 = 0 (or the start point) uses the ridge eps * max_k ||x_k||^2 so that the
    /// singular least-squares system (d > n) has the near minimum-norm solution.
    pub eps: f64,
}

impl Default for SralParams {
    /// lambda1 = lambda2 = 1: a unit default for features whose modality blocks are normalised to
    /// unit length, where the W = 0 threshold grows with the number of samples per class, so 1 is
    /// a mild penalty that keeps every useful modality. Data-dependent choices should be made as a
    /// fraction of [`sral_lambda2_max`]. tol 1e-8 stops Algorithm 1 once further steps change the
    /// objective (and so the weights) negligibly; eps 1e-10 smooths without visibly biasing J.
    fn default() -> Self {
        SralParams {
            lambda1: 1.0,
            lambda2: 1.0,
            max_iter: 200,
            tol: 1e-8,
            eps: 1e-10,
        }
    }
}

/// A solved SRAL problem.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct SralSolution {
    /// W, d x c, row-major (row i holds the weights of feature i for the c classes).
    pub w: Vec<f64>,
    /// Feature dimension d.
    pub d: usize,
    /// Number of classes c.
    pub classes: usize,
    /// Lengths of the modality blocks (sum d).
    pub modality_lens: Vec<usize>,
    /// Objective at the start point and after every iteration (never empty).
    pub objective: Vec<f64>,
    /// Iterations performed.
    pub iterations: usize,
    /// Whether the stopping rule was met before `max_iter`.
    pub converged: bool,
}

impl SralSolution {
    /// The objective at the returned W.
    pub fn final_objective(&self) -> f64 {
        self.objective.last().copied().unwrap_or(f64::NAN)
    }

    /// ||W_m||_F for every modality m.
    pub fn modality_norms(&self) -> Vec<f64> {
        let c = self.classes;
        let mut start = 0;
        self.modality_lens
            .iter()
            .map(|&len| {
                let block = self.w.get(start * c..(start + len) * c).unwrap_or(&[]);
                start += len;
                norm(block)
            })
            .collect()
    }

    /// omega_m = ||W_m||_F / sum_k ||W_k||_F (they sum to 1). Fails with
    /// [`SralError::AllWeightsVanished`] when every block is zero.
    pub fn modality_weights(&self) -> Result<Vec<f64>, SralError> {
        normalised(self.modality_norms(), "modality norms")
    }
}

/// `values` divided by their sum: [`SralError::AllWeightsVanished`] when they are all zero, a
/// numerical error naming `what` when the sum is not finite.
pub(super) fn normalised(values: Vec<f64>, what: &'static str) -> Result<Vec<f64>, SralError> {
    let total: f64 = values.iter().sum();
    if !total.is_finite() {
        return Err(SralError::Numerical(what));
    }
    if total <= 0.0 {
        return Err(SralError::AllWeightsVanished);
    }
    Ok(values.iter().map(|v| v / total).collect())
}

/// Solves Eq. 5 by Algorithm 1 (see the module doc). `columns` are the n samples (length d each),
/// `labels[k] < classes` the class of sample k.
pub fn solve_sral(
    columns: &[&[f32]],
    modality_lens: &[usize],
    labels: &[usize],
    classes: usize,
    params: &SralParams,
) -> Result<SralSolution, SralError> {
    check_params(params)?;
    let problem = Problem::new(columns, modality_lens, labels, classes)?;
    let system = if problem.d() <= problem.n() {
        System::Primal
    } else {
        System::Dual
    };
    solve_with(&problem, params, system)
}

/// J(W) for W given d x c row-major.
pub fn sral_objective(
    columns: &[&[f32]],
    modality_lens: &[usize],
    labels: &[usize],
    classes: usize,
    w: &[f64],
    lambda1: f64,
    lambda2: f64,
) -> Result<f64, SralError> {
    check_lambdas(lambda1, lambda2)?;
    let problem = Problem::new(columns, modality_lens, labels, classes)?;
    let w = problem.checked_w(w)?;
    Ok(problem.objective(w.as_ref(), lambda1, lambda2))
}

/// Relative violation of the optimality conditions of the module doc at W (d x c row-major):
/// the largest of
/// - ||g_i + lambda1 w^i / ||w^i|| + lambda2 w^i / ||W_m||_F|| over rows with ||w^i|| > zero_tol,
/// - max(0, ||g_i|| - lambda1) over the other rows of blocks with ||W_m||_F > zero_tol,
/// - max(0, ||S(G_m)||_F - lambda2) over blocks with ||W_m||_F <= zero_tol,
///
/// divided by max(lambda1 + lambda2, max_m ||2 (X Y)_m||_F), the size of the gradient at W = 0,
/// so the value is scale-free; 0 means exactly optimal. `zero_tol` is absolute.
#[allow(clippy::too_many_arguments)]
pub fn sral_optimality_residual(
    columns: &[&[f32]],
    modality_lens: &[usize],
    labels: &[usize],
    classes: usize,
    w: &[f64],
    lambda1: f64,
    lambda2: f64,
    zero_tol: f64,
) -> Result<f64, SralError> {
    check_lambdas(lambda1, lambda2)?;
    let problem = Problem::new(columns, modality_lens, labels, classes)?;
    let w = problem.checked_w(w)?;
    Ok(problem.residual(w.as_ref(), lambda1, lambda2, zero_tol))
}

/// The smallest lambda2 for which W = 0 is optimal at the given lambda1:
/// max_m ||S(2 (X Y)_m)||_F (0 if lambda1 alone already zeroes W). Useful to choose lambda2 as a
/// fraction of it, since the scale of sensible lambdas depends on n, c and the feature norms.
pub fn sral_lambda2_max(
    columns: &[&[f32]],
    modality_lens: &[usize],
    labels: &[usize],
    classes: usize,
    lambda1: f64,
) -> Result<f64, SralError> {
    check_lambdas(lambda1, 0.0)?;
    let problem = Problem::new(columns, modality_lens, labels, classes)?;
    Ok(problem.lambda2_max(lambda1))
}

// ---------------------------------------------------------------------------------------------
// Validation and the assembled problem.

pub(crate) fn check_lambdas(lambda1: f64, lambda2: f64) -> Result<(), SralError> {
    for (name, value) in [("lambda1", lambda1), ("lambda2", lambda2)] {
        if !value.is_finite() || value < 0.0 {
            return Err(SralError::InvalidLambda { name, value });
        }
    }
    Ok(())
}

pub(crate) fn check_params(params: &SralParams) -> Result<(), SralError> {
    check_lambdas(params.lambda1, params.lambda2)?;
    if !params.tol.is_finite() || params.tol < 0.0 {
        return Err(SralError::InvalidParam {
            name: "tol",
            value: params.tol,
            requirement: "must be finite and >= 0",
        });
    }
    if !params.eps.is_finite() || params.eps <= 0.0 || params.eps >= 1.0 {
        return Err(SralError::InvalidParam {
            name: "eps",
            value: params.eps,
            requirement: "must be finite and in (0, 1)",
        });
    }
    if params.max_iter == 0 {
        return Err(SralError::InvalidParam {
            name: "max_iter",
            value: 0.0,
            requirement: "must be >= 1",
        });
    }
    Ok(())
}

/// X, Y and the block structure, validated and converted to f64 once.
pub(crate) struct Problem {
    /// d x n, samples as columns.
    pub(crate) x: Mat<f64>,
    /// n x c one-hot.
    pub(crate) y: Mat<f64>,
    /// X Y, d x c: column j is the sum of the samples of class j.
    pub(crate) xy: Mat<f64>,
    pub(crate) blocks: Vec<Range<usize>>,
    pub(crate) modality_lens: Vec<usize>,
}

impl Problem {
    pub(crate) fn new(
        columns: &[&[f32]],
        modality_lens: &[usize],
        labels: &[usize],
        classes: usize,
    ) -> Result<Problem, SralError> {
        let n = columns.len();
        if n == 0 {
            return Err(SralError::NoSamples);
        }
        let d = columns[0].len();
        if d == 0 {
            return Err(SralError::EmptyFeatures);
        }
        for (index, column) in columns.iter().enumerate() {
            if column.len() != d {
                return Err(SralError::Mismatched {
                    what: "sample length",
                    index,
                    expected: d,
                    got: column.len(),
                });
            }
            if let Some(i) = column.iter().position(|v| !v.is_finite()) {
                return Err(SralError::NonFinite {
                    column: index,
                    index: i,
                });
            }
        }
        if let Some(index) = modality_lens.iter().position(|&len| len == 0) {
            return Err(SralError::EmptyModality { index });
        }
        let sum = modality_lens
            .iter()
            .try_fold(0usize, |acc, &len| acc.checked_add(len))
            .unwrap_or(usize::MAX);
        if sum != d {
            return Err(SralError::ModalitySum { sum, d });
        }
        if classes == 0 {
            return Err(SralError::NoClasses);
        }
        if labels.len() != n {
            return Err(SralError::Mismatched {
                what: "number of labels",
                index: 0,
                expected: n,
                got: labels.len(),
            });
        }
        if let Some(sample) = labels.iter().position(|&l| l >= classes) {
            return Err(SralError::LabelOutOfRange {
                sample,
                label: labels[sample],
                classes,
            });
        }
        let x = Mat::from_fn(d, n, |i, k| f64::from(columns[k][i]));
        let y = Mat::from_fn(n, classes, |k, j| if labels[k] == j { 1.0 } else { 0.0 });
        let mut xy = Mat::<f64>::zeros(d, classes);
        for (k, &label) in labels.iter().enumerate() {
            for i in 0..d {
                xy[(i, label)] += x[(i, k)];
            }
        }
        let mut blocks = Vec::with_capacity(modality_lens.len());
        let mut start = 0;
        for &len in modality_lens {
            blocks.push(start..start + len);
            start += len;
        }
        Ok(Problem {
            x,
            y,
            xy,
            blocks,
            modality_lens: modality_lens.to_vec(),
        })
    }

    pub(crate) fn d(&self) -> usize {
        self.x.nrows()
    }

    pub(crate) fn n(&self) -> usize {
        self.x.ncols()
    }

    pub(crate) fn c(&self) -> usize {
        self.y.ncols()
    }

    pub(crate) fn checked_w(&self, w: &[f64]) -> Result<Mat<f64>, SralError> {
        let (d, c) = (self.d(), self.c());
        if w.len() != d * c {
            return Err(SralError::Mismatched {
                what: "length of W (d * classes)",
                index: 0,
                expected: d * c,
                got: w.len(),
            });
        }
        if let Some(index) = w.iter().position(|v| !v.is_finite()) {
            return Err(SralError::NonFiniteWeight { index });
        }
        Ok(Mat::from_fn(d, c, |i, j| w[i * c + j]))
    }

    /// 2 X (X^T W - Y), d x c.
    pub(crate) fn gradient(&self, w: MatRef<'_, f64>) -> Mat<f64> {
        let r = self.residual_matrix(w);
        let mut g = Mat::<f64>::zeros(self.d(), self.c());
        matmul(
            g.as_mut(),
            Accum::Replace,
            self.x.as_ref(),
            r.as_ref(),
            2.0,
            par_for(self.d() * self.n() * self.c()),
        );
        g
    }

    /// X^T W - Y, n x c.
    pub(super) fn residual_matrix(&self, w: MatRef<'_, f64>) -> Mat<f64> {
        let mut r = Mat::<f64>::zeros(self.n(), self.c());
        matmul(
            r.as_mut(),
            Accum::Replace,
            self.x.transpose(),
            w,
            1.0,
            par_for(self.d() * self.n() * self.c()),
        );
        r - &self.y
    }

    pub(crate) fn objective(&self, w: MatRef<'_, f64>, lambda1: f64, lambda2: f64) -> f64 {
        let r = self.residual_matrix(w);
        let data = r.norm_l2().powi(2);
        let rows: f64 = (0..self.d()).map(|i| w.row(i).norm_l2()).sum();
        let blocks: f64 = self.block_norms(w).iter().sum();
        data + lambda1 * rows + lambda2 * blocks
    }

    pub(crate) fn block_norms(&self, w: MatRef<'_, f64>) -> Vec<f64> {
        self.blocks
            .iter()
            .map(|b| w.subrows(b.start, b.len()).norm_l2())
            .collect()
    }

    /// ||S(G_m)||_F: the part of the block gradient that the row penalty cannot absorb.
    fn shrunk_block_norm(g: MatRef<'_, f64>, block: &Range<usize>, lambda1: f64) -> f64 {
        block
            .clone()
            .map(|i| (g.row(i).norm_l2() - lambda1).max(0.0).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    pub(crate) fn lambda2_max(&self, lambda1: f64) -> f64 {
        let g = &self.xy * faer::Scale(2.0);
        self.blocks
            .iter()
            .map(|b| Self::shrunk_block_norm(g.as_ref(), b, lambda1))
            .fold(0.0, f64::max)
    }

    pub(crate) fn residual(
        &self,
        w: MatRef<'_, f64>,
        lambda1: f64,
        lambda2: f64,
        zero_tol: f64,
    ) -> f64 {
        let g = self.gradient(w);
        let c = self.c();
        let mut worst = 0.0_f64;
        for (block, block_norm) in self.blocks.iter().zip(self.block_norms(w)) {
            if block_norm <= zero_tol {
                let excess = Self::shrunk_block_norm(g.as_ref(), block, lambda1) - lambda2;
                worst = worst.max(excess);
                continue;
            }
            for i in block.clone() {
                let row_norm = w.row(i).norm_l2();
                let r = if row_norm > zero_tol {
                    (0..c)
                        .map(|j| {
                            let wij = w[(i, j)];
                            g[(i, j)] + lambda1 * wij / row_norm + lambda2 * wij / block_norm
                        })
                        .map(|v| v * v)
                        .sum::<f64>()
                        .sqrt()
                } else {
                    g.row(i).norm_l2() - lambda1
                };
                worst = worst.max(r);
            }
        }
        let xy_scale = self
            .blocks
            .iter()
            .map(|b| 2.0 * self.xy.subrows(b.start, b.len()).norm_l2())
            .fold(0.0, f64::max);
        worst.max(0.0) / (lambda1 + lambda2).max(xy_scale).max(f64::MIN_POSITIVE)
    }

    /// The largest squared sample norm: the scale of X X^T (and X^T X) for the ridge.
    pub(super) fn max_sample_sq(&self) -> f64 {
        (0..self.n())
            .map(|k| self.x.col(k).norm_l2().powi(2))
            .fold(0.0, f64::max)
    }
}

// ---------------------------------------------------------------------------------------------
// Algorithm 1.

/// How each reweighted system is solved.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum System {
    /// (X X^T + D) W = X Y: one d x d Cholesky per step (chosen when d <= n).
    Primal,
    /// W = D^-1 X (X^T D^-1 X + I)^-1 Y: one n x n Cholesky per step (chosen when d > n).
    Dual,
}

/// Parallel faer kernels only pay off on large products.
fn par_for(work: usize) -> Par {
    if work >= 20_000_000 {
        Par::rayon(0)
    } else {
        Par::Seq
    }
}

/// Rows whose norm is at most this fraction of the largest (and blocks likewise) are candidates
/// for being set exactly to zero once Algorithm 1 has stopped.
const PRUNE_FRACTION: f64 = 1e-3;

/// Algorithm 1 steps between attempts to zero tiny rows and blocks.
const PRUNE_EVERY: usize = 5;

/// How often rows zeroed too early may be given back before the solver gives up on them (and
/// reports `converged = false`).
const MAX_REVIVALS: usize = 4;

/// Relative slack of the zero conditions when deciding whether a zeroed row or block has to be
/// revived, so that rounding at the optimum does not revive it.
const REVIVE_SLACK: f64 = 1e-6;

pub(crate) fn solve_with(
    problem: &Problem,
    params: &SralParams,
    system: System,
) -> Result<SralSolution, SralError> {
    let (d, c) = (problem.d(), problem.c());
    let (l1, l2) = (params.lambda1, params.lambda2);
    let finish = |w: &Mat<f64>, objective: Vec<f64>, iterations: usize, converged: bool| {
        let mut flat = vec![0.0; d * c];
        for i in 0..d {
            for j in 0..c {
                flat[i * c + j] = w[(i, j)];
            }
        }
        SralSolution {
            w: flat,
            d,
            classes: c,
            modality_lens: problem.modality_lens.clone(),
            objective,
            iterations,
            converged,
        }
    };
    // W = 0 is optimal exactly when every block passes its zero condition at G = -2 X Y (this
    // also covers X Y = 0, where nothing can be fitted).
    if problem.lambda2_max(l1) <= l2 {
        let w = Mat::<f64>::zeros(d, c);
        let value = problem.objective(w.as_ref(), l1, l2);
        return Ok(finish(&w, vec![value], 0, true));
    }
    let factor = Factor::new(problem, system);
    // Start: the ridge solution with a relative eps ridge, i.e. (near) minimum-norm least
    // squares. With no penalty this is also the answer.
    let ridge = params.eps * problem.max_sample_sq();
    let mut active = vec![true; d];
    let mut w = factor.solve(problem, &vec![ridge; d], &active)?;
    let mut history = vec![problem.objective(w.as_ref(), l1, l2)];
    if l1 == 0.0 && l2 == 0.0 {
        return Ok(finish(&w, history, 0, true));
    }
    let mut iterations = 0;
    let mut converged;
    let mut rounds = 0;
    loop {
        converged = false;
        while iterations < params.max_iter {
            // W = 0 (all rows underflowed) is a fixed point; the reweighting is undefined there.
            if (0..d).all(|i| (0..c).all(|j| w[(i, j)] == 0.0)) {
                converged = true;
                break;
            }
            let shift = reweighting(problem, w.as_ref(), l1, l2, params.eps);
            w = factor.solve(problem, &shift, &active)?;
            iterations += 1;
            let previous = history[history.len() - 1];
            let current = problem.objective(w.as_ref(), l1, l2);
            if !current.is_finite() {
                return Err(SralError::Numerical("Algorithm 1 objective"));
            }
            history.push(current);
            if previous - current <= params.tol * previous.abs() {
                converged = true;
                break;
            }
            // Collapsing rows and blocks decay only geometrically and keep the objective
            // decreasing slowly; zeroing them early shortens the tail and shrinks the system.
            if iterations % PRUNE_EVERY == 0 {
                try_prune(problem, &mut w, &mut active, &mut history, l1, l2);
            }
        }
        try_prune(problem, &mut w, &mut active, &mut history, l1, l2);
        // A zeroed row or block whose zero condition fails at the final W was zeroed too early:
        // give it back to the iteration (from zero, the reweighting regrows it geometrically).
        let revived = violated_zeros(problem, w.as_ref(), &active, l1, l2);
        if revived.is_empty() || iterations >= params.max_iter || rounds >= MAX_REVIVALS {
            converged &= revived.is_empty();
            break;
        }
        for i in revived {
            active[i] = true;
        }
        rounds += 1;
    }
    Ok(finish(&w, history, iterations, converged))
}

/// The diagonal D = lambda1 D1 + lambda2 D2 of Algorithm 1 at W, with relative smoothing.
fn reweighting(problem: &Problem, w: MatRef<'_, f64>, l1: f64, l2: f64, eps: f64) -> Vec<f64> {
    let d = problem.d();
    let rows: Vec<f64> = (0..d).map(|i| w.row(i).norm_l2()).collect();
    let blocks = problem.block_norms(w);
    let e1 = eps * rows.iter().copied().fold(0.0, f64::max);
    let e2 = eps * blocks.iter().copied().fold(0.0, f64::max);
    let mut shift = vec![0.0; d];
    for (block, &block_norm) in problem.blocks.iter().zip(&blocks) {
        let block_term = if l2 > 0.0 {
            l2 / (2.0 * block_norm + e2)
        } else {
            0.0
        };
        for i in block.clone() {
            let row_term = if l1 > 0.0 {
                l1 / (2.0 * rows[i] + e1)
            } else {
                0.0
            };
            shift[i] = row_term + block_term;
        }
    }
    shift
}

/// Sets to exactly zero the tiny blocks and rows (relative to the largest) that satisfy their zero
/// conditions at the current gradient. Returns None when nothing changes.
fn prune(
    problem: &Problem,
    w: MatRef<'_, f64>,
    active: &[bool],
    l1: f64,
    l2: f64,
) -> Option<(Mat<f64>, Vec<bool>)> {
    let g = problem.gradient(w);
    let rows: Vec<f64> = (0..problem.d()).map(|i| w.row(i).norm_l2()).collect();
    let blocks = problem.block_norms(w);
    let max_row = rows.iter().copied().fold(0.0, f64::max);
    let max_block = blocks.iter().copied().fold(0.0, f64::max);
    let mut out = w.to_owned();
    let mut next = active.to_vec();
    let mut changed = false;
    for (block, &block_norm) in problem.blocks.iter().zip(&blocks) {
        let block_active = block.clone().any(|i| active[i]);
        if !block_active {
            continue;
        }
        if block_norm <= PRUNE_FRACTION * max_block
            && Problem::shrunk_block_norm(g.as_ref(), block, l1) <= l2
        {
            for i in block.clone() {
                next[i] = false;
                out.row_mut(i).fill(0.0);
            }
            changed = true;
            continue;
        }
        for i in block.clone() {
            if active[i] && rows[i] <= PRUNE_FRACTION * max_row && g.row(i).norm_l2() <= l1 {
                next[i] = false;
                out.row_mut(i).fill(0.0);
                changed = true;
            }
        }
    }
    changed.then_some((out, next))
}

/// Applies [`prune`] when it does not raise the objective (the last history entry is then the
/// value at the pruned W, so the history stays non-increasing).
fn try_prune(
    problem: &Problem,
    w: &mut Mat<f64>,
    active: &mut Vec<bool>,
    history: &mut [f64],
    l1: f64,
    l2: f64,
) {
    let Some((pruned, pruned_active)) = prune(problem, w.as_ref(), active, l1, l2) else {
        return;
    };
    let value = problem.objective(pruned.as_ref(), l1, l2);
    if let Some(last) = history.last_mut() {
        if value <= *last {
            *last = value;
            *w = pruned;
            *active = pruned_active;
        }
    }
}

/// The inactive rows whose zero condition (as a row of a nonzero block, or as part of a zero
/// block) fails at W by more than [`REVIVE_SLACK`].
fn violated_zeros(
    problem: &Problem,
    w: MatRef<'_, f64>,
    active: &[bool],
    l1: f64,
    l2: f64,
) -> Vec<usize> {
    if active.iter().all(|&a| a) {
        return Vec::new();
    }
    let g = problem.gradient(w);
    let scale = (l1 + l2).max(f64::MIN_POSITIVE);
    let mut revived = Vec::new();
    for block in &problem.blocks {
        if block.clone().any(|i| active[i]) {
            for i in block.clone() {
                if !active[i] && g.row(i).norm_l2() > l1 + REVIVE_SLACK * scale {
                    revived.push(i);
                }
            }
        } else if Problem::shrunk_block_norm(g.as_ref(), block, l1) > l2 + REVIVE_SLACK * scale {
            revived.extend(block.clone());
        }
    }
    revived
}

/// The data-only parts of the reweighted systems, computed once.
pub(super) enum Factor {
    /// X X^T, d x d.
    Primal(Mat<f64>),
    Dual,
}

impl Factor {
    pub(super) fn new(problem: &Problem, system: System) -> Factor {
        match system {
            System::Primal => {
                let (d, n) = (problem.d(), problem.n());
                let mut gram = Mat::<f64>::zeros(d, d);
                matmul(
                    gram.as_mut(),
                    Accum::Replace,
                    problem.x.as_ref(),
                    problem.x.transpose(),
                    1.0,
                    par_for(d * d * n),
                );
                Factor::Primal(gram)
            }
            System::Dual => Factor::Dual,
        }
    }

    /// Solves (X X^T + diag(shift)) W = X Y with the rows outside `active` fixed at zero (the
    /// system restricted to the active rows). Every entry of `shift` must be > 0.
    pub(super) fn solve(
        &self,
        problem: &Problem,
        shift: &[f64],
        active: &[bool],
    ) -> Result<Mat<f64>, SralError> {
        let (d, n, c) = (problem.d(), problem.n(), problem.c());
        let support: Vec<usize> = (0..d).filter(|&i| active[i]).collect();
        let k = support.len();
        let mut w = Mat::<f64>::zeros(d, c);
        if k == 0 {
            return Ok(w);
        }
        match self {
            Factor::Primal(gram) => {
                let a = Mat::from_fn(k, k, |p, q| {
                    let (i, j) = (support[p], support[q]);
                    gram[(i, j)] + if p == q { shift[i] } else { 0.0 }
                });
                let rhs = Mat::from_fn(k, c, |p, j| problem.xy[(support[p], j)]);
                let solved = spd_solve(&a, &rhs)?;
                for (p, &i) in support.iter().enumerate() {
                    for j in 0..c {
                        w[(i, j)] = solved[(p, j)];
                    }
                }
            }
            Factor::Dual => {
                // With E = D^-1 on the support: K = (E^1/2 X_S)^T (E^1/2 X_S) + I, Z = K^-1 Y,
                // W_S = E X_S Z.
                let scaled = Mat::from_fn(k, n, |p, q| {
                    let i = support[p];
                    problem.x[(i, q)] / shift[i].sqrt()
                });
                let mut kernel = Mat::<f64>::zeros(n, n);
                triangular::matmul(
                    kernel.as_mut(),
                    BlockStructure::TriangularLower,
                    Accum::Replace,
                    scaled.transpose(),
                    BlockStructure::Rectangular,
                    scaled.as_ref(),
                    BlockStructure::Rectangular,
                    1.0,
                    par_for(n * n * k),
                );
                for i in 0..n {
                    kernel[(i, i)] += 1.0;
                    for j in 0..i {
                        kernel[(j, i)] = kernel[(i, j)];
                    }
                }
                let z = spd_solve(&kernel, &problem.y)?;
                let mut sz = Mat::<f64>::zeros(k, c);
                matmul(
                    sz.as_mut(),
                    Accum::Replace,
                    scaled.as_ref(),
                    z.as_ref(),
                    1.0,
                    par_for(k * n * c),
                );
                for (p, &i) in support.iter().enumerate() {
                    let root = shift[i].sqrt();
                    for j in 0..c {
                        w[(i, j)] = sz[(p, j)] / root;
                    }
                }
            }
        }
        if (0..d).all(|i| (0..c).all(|j| w[(i, j)].is_finite())) {
            Ok(w)
        } else {
            Err(SralError::Numerical("Algorithm 1 linear system"))
        }
    }
}

/// Solves A X = B for symmetric positive definite A by Cholesky; rounding can make a nearly
/// singular A numerically indefinite, where pivoted LU still solves the well-posed system.
fn spd_solve(a: &Mat<f64>, b: &Mat<f64>) -> Result<Mat<f64>, SralError> {
    let solved = match a.llt(Side::Lower) {
        Ok(llt) => llt.solve(b.as_ref()),
        Err(_) => a.partial_piv_lu().solve(b.as_ref()),
    };
    let finite =
        (0..solved.nrows()).all(|i| (0..solved.ncols()).all(|j| solved[(i, j)].is_finite()));
    if finite {
        Ok(solved)
    } else {
        Err(SralError::Numerical("SPD solve"))
    }
}

pub(super) fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

#[cfg(test)]
#[path = "sral_tests.rs"]
mod tests;
