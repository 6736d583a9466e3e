//! Solvers for the place models. Currently LORS (representative template selection): the Gram
//! matrix ([`gram`]), the solvers ([`lors`]), an independent reference solver used to check them
//! ([`reference`]) and template selection from the representativeness rho ([`selection`]).

pub mod gram;
pub mod lors;
pub mod reference;
pub mod selection;

pub use gram::{gram_from_columns, gram_from_columns_f64, gram_from_columns_with, GramKernel};
pub use lors::{
    lors_objective, optimality_residual, solve_lors, solve_lors_gram, LorsError, LorsMethod,
    LorsParams, LorsSolution,
};
pub use reference::solve_lors_fista;
pub use selection::{select_templates, select_templates_with_fallback};

#[cfg(test)]
mod tests;
