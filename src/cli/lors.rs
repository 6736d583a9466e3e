//! `placerec lors`: solve one LORS problem from a d x s matrix file (one scene per column) and print
//! the solution as JSON on stdout.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use serde_json::json;

use crate::solve::{
    gram_from_columns, gram_from_columns_f64, optimality_residual, solve_lors_gram, LorsMethod,
    LorsParams,
};

use super::matrix_file::{columns_of, load_matrix, MatrixFormat, MatrixValues};

/// Arguments of `placerec lors`.
#[derive(Debug, clap::Args)]
pub struct LorsArgs {
    /// Matrix file, d x s (one scene feature per column): .npy (float32/float64) or raw
    /// (u64 rows, u64 cols, row-major f64, little-endian).
    #[arg(long)]
    pub input: PathBuf,
    /// File format; by default `.npy` files are NumPy and anything else is raw.
    #[arg(long, value_enum)]
    pub format: Option<MatrixFormat>,
    /// Weight of the l2,1 penalty (>= 0).
    #[arg(long = "lambda", default_value_t = 1.0)]
    pub lambda: f64,
    /// Fraction of the total representativeness the kept templates must cover, in (0, 1].
    #[arg(long, default_value_t = 0.9)]
    pub gamma: f64,
    /// Solver: fast (default), algorithm1 (the paper's) or fista (reference).
    #[arg(long, default_value = "fast")]
    pub method: LorsMethod,
    /// Iteration limit (default from the library).
    #[arg(long)]
    pub max_iter: Option<usize>,
    /// Stopping tolerance (default from the library).
    #[arg(long)]
    pub tol: Option<f64>,
    /// Algorithm 1 smoothing eps (default from the library).
    #[arg(long)]
    pub eps: Option<f64>,
    /// Pretty-print the JSON.
    #[arg(long)]
    pub pretty: bool,
}

/// Runs `placerec lors`.
pub fn run(args: LorsArgs) -> Result<()> {
    // LORS factors s x s matrices (s scenes, tens to hundreds): too small for threads to pay.
    // faer's high-level solvers otherwise ask for the global rayon pool, and starting it took
    // most of a cold call's solve_ms (0.3 of 0.38 ms at 4096 x 5).
    faer::set_global_parallelism(faer::Par::Seq);
    let defaults = LorsParams::default();
    let params = LorsParams {
        lambda: args.lambda,
        method: args.method,
        max_iter: args.max_iter.unwrap_or(defaults.max_iter),
        tol: args.tol.unwrap_or(defaults.tol),
        eps: args.eps.unwrap_or(defaults.eps),
    };
    let matrix = load_matrix(&args.input, args.format)?;
    let (d, s) = (matrix.rows, matrix.cols);
    let started = Instant::now();
    let gram = match &matrix.values {
        MatrixValues::F32(values) => gram_from_columns(&columns_of(values, d, s)),
        MatrixValues::F64(values) => gram_from_columns_f64(&columns_of(values, d, s)),
    }
    .with_context(|| format!("cannot form the Gram matrix of the {d} x {s} input"))?;
    let solution = solve_lors_gram(&gram, s, &params).context("LORS solve failed")?;
    let solve_ms = started.elapsed().as_secs_f64() * 1e3;
    let kept = solution
        .select_templates(args.gamma)
        .context("template selection failed")?;
    let residual = optimality_residual(&gram, s, &solution.w, params.lambda, 0.0)
        .context("optimality residual")?;
    let output = json!({
        "d": d,
        "s": s,
        "lambda": params.lambda,
        "gamma": args.gamma,
        "method": solution.method,
        "W": solution.w,
        "rho": solution.rho,
        "kept": kept,
        "objective": solution.final_objective(),
        "objective_history": solution.objective,
        "iterations": solution.iterations,
        "converged": solution.converged,
        "optimality_residual": residual,
        "solve_ms": solve_ms,
    });
    let text = if args.pretty {
        serde_json::to_string_pretty(&output)?
    } else {
        serde_json::to_string(&output)?
    };
    println!("{text}");
    Ok(())
}
