//! Solvers for the place models. LORS (representative template selection): the Gram
//! matrix ([`gram`]), the solvers ([`lors`]), an independent reference solver used to check them
//! ([`reference`]) and template selection from the representativeness rho ([`selection`]). SRAL
//! (modality weights from a structured-sparse multimodal fit) is solved by [`sral`], checked
//! against the independent proximal solver in [`sral_reference`]. HALGE (a per-place projection
//! from a graph of holistic images and landmark crops) is solved by [`halge`], in the span of a
//! basis of node descriptors. FOMP (view and modality weights from a least-squares fit with a
//! cone-structured penalty over the views and a modality penalty) is solved by [`fomp`], checked
//! against the independent ADMM solver in [`fomp_reference`]. Spherical k-means ([`kmeans`])
//! trains the inverted lists of the coarse scan.

pub mod fomp;
pub mod fomp_reference;
pub mod gram;
pub mod halge;
pub mod kmeans;
pub mod lors;
pub mod reference;
pub mod selection;
pub mod sral;
pub mod sral_reference;

pub use fomp::{
    fomp_objective, fomp_optimality_residual, fomp_row_groups, solve_fomp, ConeNode, FompCone,
    FompError, FompLayout, FompParams, FompSolution, Penalty, RowGroup,
};
pub use fomp_reference::solve_fomp_admm;
pub use gram::{gram_from_columns, gram_from_columns_f64, gram_from_columns_with, GramKernel};
pub use halge::{
    halge_objective, halge_stationarity_residual, solve_halge, HalgeEdge, HalgeError, HalgeParams,
    HalgeSolution,
};
pub use lors::{
    lors_objective, optimality_residual, solve_lors, solve_lors_gram, solve_lors_gram_until,
    solve_lors_until, LorsError, LorsMethod, LorsParams, LorsSolution,
};
pub use reference::solve_lors_fista;
pub use selection::{select_templates, select_templates_with_fallback};
pub use sral::{
    solve_sral, sral_lambda2_max, sral_objective, sral_optimality_residual, SralError, SralParams,
    SralSolution,
};
pub use sral_reference::solve_sral_proximal;

#[cfg(test)]
mod tests;
