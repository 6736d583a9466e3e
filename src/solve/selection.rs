//! Template selection from the representativeness rho_i = ||w^i||_1.
//!
//! The kept set is the fewest top-rho scenes whose rho covers `gamma` of the place's TOTAL rho.
//! The paper instead compares (1/s) sum_{i<=r} rho_i with gamma; rho is not normalised, so that
//! threshold means different things for different s and lambda (with W = I every rho is 1 and the
//! sum reaches gamma after gamma*s scenes; with strong shrinkage the rho are small and no r may
//! reach gamma at all). Coverage of the total is scale-free: gamma = 1 keeps every scene with
//! rho > 0 in the order of representativeness, smaller gamma keeps fewer.

use super::LorsError;

pub(crate) fn check_gamma(gamma: f64) -> Result<(), LorsError> {
    if gamma.is_finite() && gamma > 0.0 && gamma <= 1.0 {
        Ok(())
    } else {
        Err(LorsError::InvalidGamma(gamma))
    }
}

fn check_rho(rho: &[f64]) -> Result<(), LorsError> {
    if rho.is_empty() {
        return Err(LorsError::Empty);
    }
    for (index, &value) in rho.iter().enumerate() {
        if !value.is_finite() || value < 0.0 {
            return Err(LorsError::InvalidRho { index, value });
        }
    }
    Ok(())
}

/// Scene indices sorted by rho descending, ties broken by the lower index.
fn order_by_rho(rho: &[f64]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..rho.len()).collect();
    order.sort_by(|&a, &b| rho[b].total_cmp(&rho[a]).then(a.cmp(&b)));
    order
}

/// Fewest top-rho scenes covering `gamma` (0 < gamma <= 1) of the total rho; returns scene indices
/// sorted by rho descending (ties by index). Fails with [`LorsError::ZeroRepresentativeness`] when
/// every rho is 0; [`select_templates_with_fallback`] handles that case.
pub fn select_templates(rho: &[f64], gamma: f64) -> Result<Vec<usize>, LorsError> {
    check_gamma(gamma)?;
    check_rho(rho)?;
    let total: f64 = rho.iter().sum();
    if total <= 0.0 {
        return Err(LorsError::ZeroRepresentativeness);
    }
    // A relative slack keeps gamma = 1 (or a gamma hit exactly) from demanding one more scene
    // because of the rounding in the running sum.
    let target = gamma * total * (1.0 - 4.0 * f64::EPSILON * rho.len() as f64);
    let mut kept = Vec::new();
    let mut covered = 0.0;
    for index in order_by_rho(rho) {
        if covered >= target || rho[index] == 0.0 {
            break;
        }
        covered += rho[index];
        kept.push(index);
    }
    Ok(kept)
}

/// Like [`select_templates`], but when every rho is 0 (every row of W vanished) keeps the single
/// scene with the largest `fallback` score (e.g. the Gram row sums: the scene most similar to the
/// others), lowest index on ties.
pub fn select_templates_with_fallback(
    rho: &[f64],
    fallback: &[f64],
    gamma: f64,
) -> Result<Vec<usize>, LorsError> {
    match select_templates(rho, gamma) {
        Err(LorsError::ZeroRepresentativeness) => {
            if fallback.len() != rho.len() {
                return Err(LorsError::Mismatched {
                    what: "fallback scores length",
                    index: 0,
                    expected: rho.len(),
                    got: fallback.len(),
                });
            }
            if let Some(index) = fallback.iter().position(|v| !v.is_finite()) {
                return Err(LorsError::NonFinite {
                    what: "fallback score",
                    index,
                });
            }
            let best = order_by_rho(fallback)
                .first()
                .copied()
                .ok_or(LorsError::Empty)?;
            Ok(vec![best])
        }
        other => other,
    }
}
