//! An independent FOMP solver for checking Algorithm 1: ADMM on the same objective J of Eq. 4,
//! split per penalty group.
//!
//! Every group g (see [`super::fomp::fomp_row_groups`]) gets its own copy Z_g of the rows W_g, so
//!
//!   min ||X^T W - Y||_F^2 + sum_g weight_g ||Z_g||_F   subject to  Z_g = W_g for every g,
//!
//! with the scaled dual U_g and penalty rho. One iteration:
//! - W-update: (2 X X^T + rho N) W = 2 X Y + rho sum_g P_g^T (Z_g - U_g), where N is the diagonal
//!   of group counts (how many groups contain each row; at least 2) and P_g selects the group's
//!   rows: a ridge solve, factorised once per value of rho (p x p; the reference is for small
//!   problems);
//! - Z-update: block soft-thresholding Z_g = max(0, 1 - weight_g / (rho ||V_g||)) V_g of
//!   V_g = A_g + U_g, the exact proximal map of each group's term, where
//!   A_g = alpha W_g + (1 - alpha) Z_g is the over-relaxed iterate (alpha = 1.6; 1 would be plain
//!   ADMM);
//! - dual update U_g += A_g - Z_g (with the new Z_g).
//!
//! Every 10 iterations rho is balanced against the residuals (doubled when the primal residual
//! dominates by 10x, halved in the opposite case, with U rescaled). No reweighting, smoothing or Woodbury identity
//! is involved, so it shares with Algorithm 1 only the problem data and the definition of J.

use faer::linalg::matmul::matmul;
use faer::prelude::Solve;
use faer::{Accum, Mat, Par, Side};

use super::fomp::{
    check_fomp_params, FompError, FompLayout, FompParams, FompProblem, FompSolution,
};

/// Over-relaxation of the Z- and U-updates (1 is plain ADMM; 1.5 to 1.8 usually converges
/// faster).
const RELAXATION: f64 = 1.6;

/// Iterations between adjustments of rho (each one refactorises the p x p system).
const REBALANCE_EVERY: usize = 10;

/// Solves Eq. 4 by ADMM. Uses `lambda1`, `lambda2`, `max_iter` (ADMM iterations) and `tol`
/// (stop when the primal residual sqrt(sum_g ||W_g - Z_g||^2) is at most `tol` times the size of
/// W or Z, and the dual residual rho ||sum_g P_g^T (Z_g - Z_g_old)|| at most `tol` times that of
/// rho U; both sizes have a floor from ||2 X Y||_F so that an optimum at W = 0 is reached too) of
/// `params`. The returned W is the ridge iterate, which is only nearly sparse (its copies Z_g hold
/// the exact zeros). The returned `objective` holds J at W = 0 and J at the final W only.
pub fn solve_fomp_admm(
    columns: &[&[f32]],
    layout: &FompLayout,
    labels: &[usize],
    classes: usize,
    params: &FompParams,
) -> Result<FompSolution, FompError> {
    check_fomp_params(params)?;
    let problem = FompProblem::new(columns, layout, labels, classes)?;
    let (p, c) = (problem.p(), problem.c());
    let (l1, l2) = (params.lambda1, params.lambda2);
    let zero = Mat::<f64>::zeros(p, c);
    let start_value = problem.objective(zero.as_ref(), l1, l2);

    // The groups as explicit row lists.
    let rows: Vec<Vec<usize>> = problem
        .groups
        .iter()
        .map(|g| g.row_indices().collect())
        .collect();
    let weights = problem.weights(l1, l2);
    let mut count = vec![0.0; p];
    for group in &rows {
        for &r in group {
            count[r] += 1.0;
        }
    }
    let x = &problem.base.x;
    let mut gram = Mat::<f64>::zeros(p, p);
    matmul(
        gram.as_mut(),
        Accum::Replace,
        x.as_ref(),
        x.transpose(),
        2.0,
        Par::Seq,
    );
    let xy2 = &problem.base.xy * faer::Scale(2.0);
    // The initial rho: the scale of the data term's curvature per row.
    let mut rho = (0..p).map(|r| gram[(r, r)]).fold(0.0, f64::max).max(1e-12);
    // Absolute floors of the stopping rule, for optima at (or near) W = 0: the size of the
    // gradient at 0, and that divided by the curvature scale rho.
    let dual_floor = xy2.norm_l2().max(f64::MIN_POSITIVE);
    let w_floor = dual_floor / rho;

    // Z and the scaled dual U of all groups in two flat buffers: group g's entries (row-major,
    // rows[g].len() x c) start at offsets[g].
    let mut offsets = Vec::with_capacity(rows.len() + 1);
    let mut total = 0;
    for group in &rows {
        offsets.push(total);
        total += group.len() * c;
    }
    offsets.push(total);
    let mut z = vec![0.0; total];
    let mut u = vec![0.0; total];
    let mut v = vec![0.0; total];
    let mut relaxed = vec![0.0; total];
    let mut w = zero;
    let mut rhs = Mat::<f64>::zeros(p, c);
    let mut z_change = Mat::<f64>::zeros(p, c);
    let mut iterations = 0;
    let mut converged = false;
    let mut llt = factor(&gram, &count, rho)?;
    while iterations < params.max_iter {
        iterations += 1;
        // W-update.
        rhs.copy_from(&xy2);
        for (g, group) in rows.iter().enumerate() {
            let base = offsets[g];
            for (k, &r) in group.iter().enumerate() {
                for j in 0..c {
                    let at = base + k * c + j;
                    rhs[(r, j)] += rho * (z[at] - u[at]);
                }
            }
        }
        w = llt.solve(rhs.as_ref());
        // Z- and U-updates, with the residuals.
        z_change.fill(0.0);
        let (mut primal_sq, mut w_size_sq, mut z_size_sq) = (0.0, 0.0, 0.0);
        for (g, (group, &weight)) in rows.iter().zip(&weights).enumerate() {
            let span = offsets[g]..offsets[g + 1];
            let mut v_sq = 0.0;
            for (k, &r) in group.iter().enumerate() {
                for j in 0..c {
                    let at = span.start + k * c + j;
                    relaxed[at] = RELAXATION * w[(r, j)] + (1.0 - RELAXATION) * z[at];
                    v[at] = relaxed[at] + u[at];
                    v_sq += v[at] * v[at];
                }
            }
            let v_norm = v_sq.sqrt();
            let keep = if v_norm > weight / rho {
                1.0 - weight / (rho * v_norm)
            } else {
                0.0
            };
            for (k, &r) in group.iter().enumerate() {
                for j in 0..c {
                    let at = span.start + k * c + j;
                    let next = keep * v[at];
                    z_change[(r, j)] += next - z[at];
                    z[at] = next;
                    u[at] += relaxed[at] - next;
                    let gap = w[(r, j)] - next;
                    primal_sq += gap * gap;
                    w_size_sq += w[(r, j)] * w[(r, j)];
                    z_size_sq += next * next;
                }
            }
        }
        let primal = primal_sq.sqrt();
        let dual = rho * z_change.norm_l2();
        let u_size = rho * u.iter().map(|x| x * x).sum::<f64>().sqrt();
        let primal_scale = w_size_sq.sqrt().max(z_size_sq.sqrt()).max(w_floor);
        if primal <= params.tol * primal_scale && dual <= params.tol * u_size.max(dual_floor) {
            converged = true;
            break;
        }
        let factor_change = if iterations % REBALANCE_EVERY != 0 {
            1.0
        } else if primal > 10.0 * dual {
            2.0
        } else if dual > 10.0 * primal {
            0.5
        } else {
            1.0
        };
        if factor_change != 1.0 {
            rho *= factor_change;
            u.iter_mut().for_each(|x| *x /= factor_change);
            llt = factor(&gram, &count, rho)?;
        }
    }
    let final_value = problem.objective(w.as_ref(), l1, l2);
    if !final_value.is_finite() {
        return Err(FompError::Numerical("ADMM"));
    }
    Ok(problem.solution(&w, vec![start_value, final_value], iterations, converged))
}

/// The Cholesky factor of 2 X X^T + rho N.
fn factor(
    gram: &Mat<f64>,
    count: &[f64],
    rho: f64,
) -> Result<faer::linalg::solvers::Llt<f64>, FompError> {
    let p = gram.nrows();
    let a = Mat::from_fn(p, p, |i, j| {
        gram[(i, j)] + if i == j { rho * count[i] } else { 0.0 }
    });
    a.llt(Side::Lower)
        .map_err(|_| FompError::Numerical("ADMM ridge factorisation"))
}
