//! An independent LORS solver for checking the others: accelerated proximal gradient (FISTA with
//! adaptive restart) on the Gram-form objective, written with faer matrices rather than the flat
//! row loops of [`lors`](super::lors). Slow but simple: every step is a gradient step on the
//! smooth part followed by the exact proximal map of the l2,1 norm (row-wise group
//! soft-thresholding), so its fixed points are exactly the optima of Eq. 1.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par, Side};

use super::lors::{lors_objective, LorsError, LorsMethod, LorsSolution};

/// Solves LORS from a row-major s x s Gram matrix by FISTA with step 1 / (2 lambda_max(G)).
/// Stops when a step moves W by at most `tol` relative to ||W||_F (or after `max_iter` steps).
/// The returned `objective` holds the value at W = 0 and the final value only.
pub fn solve_lors_fista(
    gram: &[f64],
    s: usize,
    lambda: f64,
    max_iter: usize,
    tol: f64,
) -> Result<LorsSolution, LorsError> {
    if !lambda.is_finite() || lambda < 0.0 {
        return Err(LorsError::InvalidLambda(lambda));
    }
    // Validates the Gram matrix as a side effect.
    let start_value = lors_objective(gram, s, &vec![vec![0.0; s]; s], lambda)?;
    let g = Mat::from_fn(s, s, |i, j| 0.5 * (gram[i * s + j] + gram[j * s + i]));
    let eigenvalues = g
        .self_adjoint_eigenvalues(Side::Lower)
        .map_err(|_| LorsError::Numerical("eigenvalues of G"))?;
    let lipschitz = 2.0 * eigenvalues.iter().copied().fold(0.0_f64, f64::max);
    let identity = Mat::<f64>::identity(s, s);
    let mut w = Mat::<f64>::zeros(s, s);
    let mut converged = false;
    let mut iterations = 0;
    if lipschitz > 0.0 && lambda > 0.0 {
        let step = 1.0 / lipschitz;
        let mut y = w.clone();
        let mut t = 1.0_f64;
        let mut grad = Mat::<f64>::zeros(s, s);
        while iterations < max_iter {
            iterations += 1;
            let shifted = &y - &identity;
            matmul(
                grad.as_mut(),
                Accum::Replace,
                g.as_ref(),
                shifted.as_ref(),
                2.0,
                Par::Seq,
            );
            let mut next = &y - &grad * faer::Scale(step);
            for i in 0..s {
                let row_norm = next.row(i).norm_l2();
                let keep = if row_norm > lambda * step {
                    1.0 - lambda * step / row_norm
                } else {
                    0.0
                };
                for j in 0..s {
                    next[(i, j)] *= keep;
                }
            }
            let moved = &next - &w;
            let moved_norm = moved.norm_l2();
            let t_next = 0.5 * (1.0 + (1.0 + 4.0 * t * t).sqrt());
            // Restart the momentum when it points uphill (gradient-based adaptive restart).
            let uphill: f64 = (0..s)
                .flat_map(|i| (0..s).map(move |j| (i, j)))
                .map(|(i, j)| (y[(i, j)] - next[(i, j)]) * moved[(i, j)])
                .sum();
            if uphill > 0.0 {
                t = 1.0;
                y = next.clone();
            } else {
                y = &next + &moved * faer::Scale((t - 1.0) / t_next);
                t = t_next;
            }
            w = next;
            if moved_norm <= tol * w.norm_l2().max(1.0) {
                converged = true;
                break;
            }
        }
    } else if lambda == 0.0 {
        // Same convention as the main solver: W = I is optimal when there is no penalty.
        w = identity.clone();
        converged = true;
    } else {
        converged = true;
    }
    let rows: Vec<Vec<f64>> = (0..s)
        .map(|i| (0..s).map(|j| w[(i, j)]).collect())
        .collect();
    let final_value = lors_objective(gram, s, &rows, lambda)?;
    let rho = rows
        .iter()
        .map(|r| r.iter().map(|v| v.abs()).sum())
        .collect();
    let gram_row_sums = (0..s)
        .map(|i| (0..s).map(|j| gram[i * s + j]).sum())
        .collect();
    Ok(LorsSolution {
        w: rows,
        rho,
        objective: vec![start_value, final_value],
        iterations,
        converged,
        method: LorsMethod::Fista,
        lambda,
        gram_row_sums,
    })
}
