//! An independent SRAL solver for checking Algorithm 1: accelerated proximal gradient (FISTA with
//! adaptive restart and a backtracking safeguard) on the same objective J of Eq. 5.
//!
//! The smooth part f(W) = ||X^T W - Y||_F^2 has gradient 2 X (X^T W - Y), Lipschitz with
//! L = 2 ||X||_2^2 (estimated by power iteration on X^T X). The penalty
//! lambda1 ||W||_{2,1} + lambda2 ||W||_M uses groups that are nested (every row lies inside one
//! modality block), so its proximal map is the composition of the two group shrinkages, innermost
//! first: soft-threshold every row by t lambda1, then every block by t lambda2. Its fixed points
//! are therefore exactly the optima of Eq. 5, with exact zeros, and no smoothing is involved.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};

use super::sral::{check_params, Problem, SralError, SralParams, SralSolution};

/// Power iterations for ||X||_2^2 (the estimate is then inflated by 1 %; backtracking corrects a
/// remaining underestimate).
const POWER_ITERATIONS: usize = 300;

/// Solves Eq. 5 by FISTA. Uses `lambda1`, `lambda2`, `max_iter` (gradient steps) and `tol`
/// (stop when a step moves W by at most `tol` relative to max(||W||_F, tiny)) of `params`.
/// The returned `objective` holds the value at W = 0 and the final value only.
pub fn solve_sral_proximal(
    columns: &[&[f32]],
    modality_lens: &[usize],
    labels: &[usize],
    classes: usize,
    params: &SralParams,
) -> Result<SralSolution, SralError> {
    check_params(params)?;
    let problem = Problem::new(columns, modality_lens, labels, classes)?;
    let (d, c) = (problem.d(), problem.c());
    let (l1, l2) = (params.lambda1, params.lambda2);
    let zero = Mat::<f64>::zeros(d, c);
    let start_value = problem.objective(zero.as_ref(), l1, l2);
    let mut lipschitz = 2.0 * 1.01 * spectral_norm_sq(problem.x.as_ref());
    let mut w = zero;
    let mut iterations = 0;
    let mut converged = false;
    if lipschitz > 0.0 {
        let mut y = w.clone();
        let mut t = 1.0_f64;
        while iterations < params.max_iter {
            iterations += 1;
            let (fy, grad) = smooth(&problem, y.as_ref());
            // Backtracking: accept 1 / L only where the quadratic upper bound holds.
            let next = loop {
                let step = 1.0 / lipschitz;
                let mut candidate = &y - &grad * faer::Scale(step);
                prox(&problem, &mut candidate, step * l1, step * l2);
                let diff = &candidate - &y;
                let bound = fy
                    + inner(grad.as_ref(), diff.as_ref())
                    + 0.5 * lipschitz * diff.norm_l2().powi(2);
                let (f_candidate, _) = smooth(&problem, candidate.as_ref());
                if f_candidate <= bound + 1e-12 * fy.abs().max(1.0) || lipschitz > 1e300 {
                    break candidate;
                }
                lipschitz *= 2.0;
            };
            let moved = &next - &w;
            let moved_norm = moved.norm_l2();
            let t_next = 0.5 * (1.0 + (1.0 + 4.0 * t * t).sqrt());
            // Gradient-based adaptive restart: drop the momentum when it points uphill.
            let y_minus_next = &y - &next;
            if inner(y_minus_next.as_ref(), moved.as_ref()) > 0.0 {
                t = 1.0;
                y = next.clone();
            } else {
                y = &next + &moved * faer::Scale((t - 1.0) / t_next);
                t = t_next;
            }
            w = next;
            if moved_norm <= params.tol * w.norm_l2().max(f64::MIN_POSITIVE) {
                converged = true;
                break;
            }
        }
    } else {
        // X = 0: W = 0 is optimal.
        converged = true;
    }
    let final_value = problem.objective(w.as_ref(), l1, l2);
    if !final_value.is_finite() {
        return Err(SralError::Numerical("proximal gradient"));
    }
    let mut flat = vec![0.0; d * c];
    for i in 0..d {
        for j in 0..c {
            flat[i * c + j] = w[(i, j)];
        }
    }
    Ok(SralSolution {
        w: flat,
        d,
        classes: c,
        modality_lens: problem.modality_lens.clone(),
        objective: vec![start_value, final_value],
        iterations,
        converged,
    })
}

/// f(W) and its gradient 2 X (X^T W - Y).
fn smooth(problem: &Problem, w: MatRef<'_, f64>) -> (f64, Mat<f64>) {
    let mut r = Mat::<f64>::zeros(problem.n(), problem.c());
    matmul(
        r.as_mut(),
        Accum::Replace,
        problem.x.transpose(),
        w,
        1.0,
        Par::Seq,
    );
    let r = r - &problem.y;
    let mut g = Mat::<f64>::zeros(problem.d(), problem.c());
    matmul(
        g.as_mut(),
        Accum::Replace,
        problem.x.as_ref(),
        r.as_ref(),
        2.0,
        Par::Seq,
    );
    (r.norm_l2().powi(2), g)
}

fn inner(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
    let mut acc = 0.0;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            acc += a[(i, j)] * b[(i, j)];
        }
    }
    acc
}

/// The proximal map of t1 ||.||_{2,1} + t2 ||.||_M (tree-structured groups): rows, then blocks.
fn prox(problem: &Problem, w: &mut Mat<f64>, t1: f64, t2: f64) {
    let c = w.ncols();
    for i in 0..w.nrows() {
        let norm = w.row(i).norm_l2();
        let keep = if norm > t1 { 1.0 - t1 / norm } else { 0.0 };
        for j in 0..c {
            w[(i, j)] *= keep;
        }
    }
    for block in &problem.blocks {
        let norm = w.subrows(block.start, block.len()).norm_l2();
        let keep = if norm > t2 { 1.0 - t2 / norm } else { 0.0 };
        for i in block.clone() {
            for j in 0..c {
                w[(i, j)] *= keep;
            }
        }
    }
}

/// ||X||_2^2 = lambda_max(X^T X) by power iteration on v -> X^T (X v).
fn spectral_norm_sq(x: MatRef<'_, f64>) -> f64 {
    let n = x.ncols();
    // A fixed, non-degenerate start (not orthogonal to the top eigenvector in any realistic case).
    let mut v = Mat::from_fn(n, 1, |k, _| 1.0 + 0.01 * (k as f64 % 7.0));
    let mut estimate = 0.0;
    for _ in 0..POWER_ITERATIONS {
        let norm = v.norm_l2();
        if norm == 0.0 {
            return 0.0;
        }
        v = &v * faer::Scale(1.0 / norm);
        let xv = x * &v;
        let next = x.transpose() * &xv;
        let value = xv.norm_l2().powi(2);
        let settled = (value - estimate).abs() <= 1e-14 * value;
        estimate = value;
        v = next;
        if settled {
            break;
        }
    }
    estimate
}
