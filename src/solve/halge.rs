//! HALGE (holism-and-landmark graph embedding, Eq. 1 of the HALGE paper): a per-place projection
//! that pulls together the nodes of a graph over the place's holistic images and landmark crops,
//!
//!   min_W  J(W) = sum_{i,j} s_ij ||W^T x_i - W^T x_j||_2^p   subject to  W^T X D X^T W = I,
//!
//! with X (d x n) the node descriptors as columns, S (n x n) the symmetric edge weights, D the
//! diagonal of S's row sums and 0 < p <= 2 (p = 2 is locality preserving projections, LPP).
//!
//! In the span. Every column of W can be taken in the span of the nodes (a component orthogonal
//! to it changes neither side of the problem), so W = B A for a basis B (d x b) of node
//! descriptors and A (b x r). The solver never sees d: it takes the coordinates C = B^T X
//! (b x n, each node's dot products with the basis) and returns A. With B = X (the paper's
//! reading) C is the n x n Gram matrix. The service uses B = the place's holistic templates: then
//! a query's projection A^T (B^T q) needs only the template scan's own cosines, and only A and the
//! templates' projections are stored. That is a restriction of the paper's span (landmarks shape
//! A but do not add directions to W); the eval measures both.
//!
//! Solver ([`solve_halge`]): the paper's Algorithm 1. Start from the LPP solution; then repeat:
//! reweight every edge by s~_ij = (p/2) s_ij (||W^T (x_i - x_j)||^2 + e)^((p-2)/2), and take as W
//! the r generalised eigenvectors of (X L~ X^T, X D X^T) with the smallest eigenvalues, L~ the
//! Laplacian of S~. The smoothing e is `eps` times the mean squared norm of a projected node
//! (r / sum_i D_ii), which keeps the weight finite when two nodes coincide. Because
//! t -> (t + e)^(p/2) is concave for p <= 2, each step minimises a majoriser of the smoothed
//! objective J_e(W) = sum s_ij (||W^T (x_i - x_j)||^2 + e)^(p/2), so J_e never rises (tested);
//! J_e reports that objective. For p = 2 the weights are constant and one step is exact.
//!
//! The generalised eigenproblem in the span: N = C D C^T (b x b) is eigendecomposed, its range
//! (eigenvalues above `rank_tol` times the largest) whitened by T = U_k Lambda_k^(-1/2), and the
//! ordinary symmetric eigenproblem of T^T C L~ C^T T (k x k) solved; A = T V. The constraint
//! W^T X D X^T W = A^T N A = I then holds to rounding (tested to 1e-8). Directions outside N's
//! range give every connected node a zero projection and are not admissible; when the range is
//! smaller than the requested r (identical nodes, fewer nodes than r) the solution has the rank
//! the range allows, reported in [`HalgeSolution::rank`].
//!
//! Ridge (`ridge` > 0, off by default in the solver). With fewer nodes than dimensions (always,
//! for image descriptors) the constraint alone admits directions that fit the nodes exactly,
//! e.g. w = X (X^T X)^-1 1, constant on every node: such a w has a huge norm and projects any
//! other vector (a query) to noise. Regularised LPP adds mu I to X D X^T; in the span,
//! W^T W = A^T (B^T B) A, so this needs the basis Gram B^T B, which is the first b columns of
//! the coordinates when the basis is the first b nodes (required when `ridge` > 0). With the
//! ridge, the span is part of the problem rather than without loss of generality: a direction
//! orthogonal to every node meets mu w^T w = 1 with a zero objective and projects everything to
//! 0, and W = B A excludes it (kernel LPP with a ridge on the kernel). As mu grows, W tends to an
//! orthonormal basis of the directions of the span in which connected nodes differ least.
//!
//! Isolated nodes (no edge) have D_ii = 0: they enter neither the objective nor the constraint.
//! A graph without any edge has no objective and is refused ([`HalgeError::NoEdges`]).

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par, Side};
use serde::{Deserialize, Serialize};

/// Why a HALGE problem cannot be solved.
#[derive(thiserror::Error, Debug, Clone, PartialEq)]
pub enum HalgeError {
    /// Fewer than two nodes: there is no pair to pull together.
    #[error("the graph needs at least two nodes, got {0}")]
    TooFewNodes(usize),
    /// No edge with a positive weight.
    #[error("the graph has no edge with a positive weight")]
    NoEdges,
    /// An edge names a node that does not exist, or a node with itself.
    #[error("edge {index} ({i}, {j}) is not between two distinct nodes below {nodes}")]
    BadEdge {
        index: usize,
        i: usize,
        j: usize,
        nodes: usize,
    },
    /// An edge weight is negative or not finite.
    #[error("edge {index} has weight {weight}; weights must be finite and >= 0")]
    BadWeight { index: usize, weight: f64 },
    /// The coordinates do not have one column per node.
    #[error("the coordinates have {got} columns, but the graph has {expected} nodes")]
    Mismatched { expected: usize, got: usize },
    /// p outside (0, 2], a zero rank, or a non-positive tolerance.
    #[error("invalid parameter {name} = {value}")]
    BadParam { name: &'static str, value: f64 },
    /// A coordinate is NaN or infinite.
    #[error("the coordinates contain a non-finite value at ({row}, {col})")]
    NonFinite { row: usize, col: usize },
    /// Every connected node has a zero projection on the basis (for instance, zero descriptors),
    /// so no direction satisfies the constraint.
    #[error(
        "the constraint X D X^T is zero on the basis: every connected node has zero coordinates"
    )]
    DegenerateConstraint,
    /// An eigendecomposition did not converge or produced non-finite numbers.
    #[error("numerical failure: {0}")]
    Numerical(&'static str),
}

/// Solver parameters.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
#[serde(default)]
pub struct HalgeParams {
    /// The distance exponent, 0 < p <= 2. The paper measures p = 1.5 best.
    pub p: f64,
    /// Requested dimension r of the projection (the solution may have less, see the module doc).
    pub rank: usize,
    /// Reweighting steps after the LPP start.
    pub max_iter: usize,
    /// Stop when a step lowers the objective by at most `tol` relative to its value.
    pub tol: f64,
    /// Relative smoothing of the reweighting (see the module doc), > 0.
    pub eps: f64,
    /// Eigenvalues of X D X^T below `rank_tol` times the largest are outside the constraint's range.
    pub rank_tol: f64,
    /// Ridge on the constraint, >= 0: W^T (X D X^T + mu I) W = I with mu = `ridge` times the mean
    /// degree (the scale of X D X^T for unit descriptors). 0 is Eq. 1 exactly; see the module doc.
    pub ridge: f64,
}

impl Default for HalgeParams {
    /// p = 1.5 is the paper's measured best; r = 4 keeps the stored projection tiny (4 floats per
    /// template) while leaving directions beyond the trivial one that collapses a connected graph;
    /// tol 1e-6 stops once the reweighting has settled; eps 1e-6 bounds a weight at 1e3-fold the
    /// typical one.
    fn default() -> Self {
        HalgeParams {
            p: 1.5,
            rank: 4,
            max_iter: 50,
            tol: 1e-6,
            eps: 1e-6,
            rank_tol: 1e-10,
            ridge: 0.0,
        }
    }
}

/// An undirected edge between two nodes, with weight s_ij = s_ji.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct HalgeEdge {
    pub i: usize,
    pub j: usize,
    pub weight: f64,
}

impl HalgeEdge {
    pub fn new(i: usize, j: usize, weight: f64) -> Self {
        HalgeEdge { i, j, weight }
    }
}

/// A solved HALGE problem.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct HalgeSolution {
    /// A, b x rank, row-major: W = B A for the basis B whose coordinates were given.
    pub a: Vec<f64>,
    /// Basis size b.
    pub basis: usize,
    /// Dimension of the projection: min(requested rank, rank of X D X^T on the basis).
    pub rank: usize,
    /// J_e at the LPP start and after every reweighting step (never empty).
    pub objective: Vec<f64>,
    /// Reweighting steps performed.
    pub iterations: usize,
    /// Whether the stopping rule was met before `max_iter`.
    pub converged: bool,
    /// The r smallest eigenvalues of the last generalised eigenproblem.
    pub eigenvalues: Vec<f64>,
    /// The smoothing e the reweighting used.
    pub smoothing: f64,
}

impl HalgeSolution {
    /// J_e at the returned A.
    pub fn final_objective(&self) -> f64 {
        self.objective.last().copied().unwrap_or(f64::NAN)
    }

    /// A^T c for a node or query with coordinates `c` (length b) on the basis.
    pub fn project(&self, coords: &[f64]) -> Vec<f64> {
        let r = self.rank;
        let mut out = vec![0.0; r];
        for (row, &c) in self.a.chunks_exact(r.max(1)).zip(coords) {
            for (o, &a) in out.iter_mut().zip(row) {
                *o += a * c;
            }
        }
        out
    }

    /// A as a b x rank matrix.
    pub fn a_mat(&self) -> Mat<f64> {
        Mat::from_fn(self.basis, self.rank, |i, k| self.a[i * self.rank + k])
    }
}

/// Solves Eq. 1 by Algorithm 1 in the span of a basis (see the module doc). `coords` is b x n:
/// column j holds node j's dot products with the b basis vectors.
pub fn solve_halge(
    coords: MatRef<'_, f64>,
    edges: &[HalgeEdge],
    params: &HalgeParams,
) -> Result<HalgeSolution, HalgeError> {
    let nodes = coords.ncols();
    check(coords, edges, nodes, params)?;
    let degrees = degrees(edges, nodes);
    let mu = params.ridge * degrees.iter().sum::<f64>() / nodes as f64;
    let whitening = Whitening::new(coords, &degrees, mu, params.rank_tol)?;
    let rank = params.rank.min(whitening.z.nrows());
    let smoothing = params.eps * rank as f64 / degrees.iter().sum::<f64>();

    // The LPP start: the reweighting of p = 2, s~ = s (the factor p/2 does not move eigenvectors).
    let mut step = whitening.step(edges, rank)?;
    let mut objective = vec![smoothed_objective(
        &step.projected,
        edges,
        params.p,
        smoothing,
    )];
    let mut iterations = 0;
    let mut converged = false;
    while iterations < params.max_iter {
        let reweighted = reweight(&step.projected, edges, params.p, smoothing);
        let candidate = whitening.step(&reweighted, rank)?;
        let value = smoothed_objective(&candidate.projected, edges, params.p, smoothing);
        let current = objective.last().copied().unwrap_or(f64::INFINITY);
        iterations += 1;
        // The majoriser guarantees value <= current; a rise is rounding at the fixed point.
        if value > current {
            converged = true;
            break;
        }
        step = candidate;
        objective.push(value);
        if current - value <= params.tol * current.abs() {
            converged = true;
            break;
        }
    }
    let a = whitening.to_basis(&step.v);
    Ok(HalgeSolution {
        a,
        basis: coords.nrows(),
        rank,
        objective,
        iterations,
        converged,
        eigenvalues: step.eigenvalues,
        smoothing,
    })
}

/// J_e(W) for W = B A, A given b x rank row-major, on the nodes' coordinates (b x n). With
/// `smoothing` 0 this is Eq. 1 itself.
pub fn halge_objective(
    coords: MatRef<'_, f64>,
    edges: &[HalgeEdge],
    a: &[f64],
    rank: usize,
    p: f64,
    smoothing: f64,
) -> f64 {
    let a = Mat::from_fn(coords.nrows(), rank, |i, k| a[i * rank + k]);
    smoothed_objective(&project_nodes(&a, coords), edges, p, smoothing)
}

/// The nodes' projections A^T C (rank x n).
fn project_nodes(a: &Mat<f64>, coords: MatRef<'_, f64>) -> Mat<f64> {
    let mut projected = Mat::zeros(a.ncols(), coords.ncols());
    matmul(
        projected.as_mut(),
        Accum::Replace,
        a.transpose(),
        coords,
        1.0,
        Par::Seq,
    );
    projected
}

/// The constraint matrix N = C D C^T + mu B^T B (b x b), B^T B being the first b columns of the
/// coordinates (the basis is the first b nodes whenever mu > 0).
fn constraint_matrix(coords: MatRef<'_, f64>, degrees: &[f64], mu: f64) -> Mat<f64> {
    let nodes = coords.ncols();
    let mut diag = Mat::zeros(nodes, nodes);
    for (i, &d) in degrees.iter().enumerate() {
        diag[(i, i)] = d;
    }
    let mut n = sandwich(coords, diag.as_ref());
    if mu > 0.0 {
        let b = coords.nrows();
        for i in 0..b {
            for j in 0..b {
                n[(i, j)] += mu * 0.5 * (coords[(i, j)] + coords[(j, i)]);
            }
        }
    }
    n
}

/// The residual of the stationarity condition (Eq. 4) at a solution, relative to the size of
/// the reweighted system: with M = A^T C L~ C^T A (L~ from the solution itself), the columns of
/// C L~ C^T A must equal N A M, N = C D C^T; returns ||C L~ C^T A - N A M||_F / ||C L~ C^T A||_F
/// (0 when the reweighted system vanishes).
pub fn halge_stationarity_residual(
    coords: MatRef<'_, f64>,
    edges: &[HalgeEdge],
    solution: &HalgeSolution,
    p: f64,
    ridge: f64,
) -> f64 {
    let a = solution.a_mat();
    let projected = project_nodes(&a, coords);
    let reweighted = reweight(&projected, edges, p, solution.smoothing);
    let nodes = coords.ncols();
    let laplacian = laplacian(&reweighted, nodes);
    let node_degrees = degrees(edges, nodes);
    let mu = ridge * node_degrees.iter().sum::<f64>() / nodes as f64;
    let la = sandwich(coords, laplacian.as_ref()) * &a;
    let na = constraint_matrix(coords, &node_degrees, mu) * &a;
    let m = a.transpose() * &la;
    let residual = &la - &na * &m;
    let scale = la.norm_l2();
    if scale == 0.0 {
        0.0
    } else {
        residual.norm_l2() / scale
    }
}

fn check(
    coords: MatRef<'_, f64>,
    edges: &[HalgeEdge],
    nodes: usize,
    params: &HalgeParams,
) -> Result<(), HalgeError> {
    if !(params.p > 0.0 && params.p <= 2.0) {
        return Err(HalgeError::BadParam {
            name: "p",
            value: params.p,
        });
    }
    if params.rank == 0 {
        return Err(HalgeError::BadParam {
            name: "rank",
            value: 0.0,
        });
    }
    for (name, value) in [
        ("tol", params.tol),
        ("eps", params.eps),
        ("rank_tol", params.rank_tol),
    ] {
        if !(value.is_finite() && value > 0.0) {
            return Err(HalgeError::BadParam { name, value });
        }
    }
    if !(params.ridge.is_finite() && params.ridge >= 0.0) {
        return Err(HalgeError::BadParam {
            name: "ridge",
            value: params.ridge,
        });
    }
    if params.ridge > 0.0 && coords.nrows() > nodes {
        return Err(HalgeError::Mismatched {
            expected: coords.nrows(),
            got: nodes,
        });
    }
    if nodes < 2 {
        return Err(HalgeError::TooFewNodes(nodes));
    }
    for (index, edge) in edges.iter().enumerate() {
        if edge.i >= nodes || edge.j >= nodes || edge.i == edge.j {
            return Err(HalgeError::BadEdge {
                index,
                i: edge.i,
                j: edge.j,
                nodes,
            });
        }
        if !(edge.weight.is_finite() && edge.weight >= 0.0) {
            return Err(HalgeError::BadWeight {
                index,
                weight: edge.weight,
            });
        }
    }
    if !edges.iter().any(|e| e.weight > 0.0) {
        return Err(HalgeError::NoEdges);
    }
    for col in 0..coords.ncols() {
        for row in 0..coords.nrows() {
            if !coords[(row, col)].is_finite() {
                return Err(HalgeError::NonFinite { row, col });
            }
        }
    }
    Ok(())
}

/// D_ii = sum_j s_ij, each undirected edge counted at both ends.
fn degrees(edges: &[HalgeEdge], nodes: usize) -> Vec<f64> {
    let mut degrees = vec![0.0; nodes];
    for e in edges {
        degrees[e.i] += e.weight;
        degrees[e.j] += e.weight;
    }
    degrees
}

/// The graph Laplacian D - S as a dense n x n matrix.
fn laplacian(edges: &[HalgeEdge], nodes: usize) -> Mat<f64> {
    let mut l = Mat::zeros(nodes, nodes);
    for e in edges {
        l[(e.i, e.i)] += e.weight;
        l[(e.j, e.j)] += e.weight;
        l[(e.i, e.j)] -= e.weight;
        l[(e.j, e.i)] -= e.weight;
    }
    l
}

/// C M C^T for C (b x n) and a symmetric M (n x n), symmetrised.
fn sandwich(coords: MatRef<'_, f64>, middle: MatRef<'_, f64>) -> Mat<f64> {
    let cm = coords * middle;
    let mut out = Mat::zeros(coords.nrows(), coords.nrows());
    matmul(
        out.as_mut(),
        Accum::Replace,
        cm.as_ref(),
        coords.transpose(),
        1.0,
        Par::Seq,
    );
    symmetrise(out)
}

fn symmetrise(mut m: Mat<f64>) -> Mat<f64> {
    for i in 0..m.nrows() {
        for j in 0..i {
            let v = 0.5 * (m[(i, j)] + m[(j, i)]);
            m[(i, j)] = v;
            m[(j, i)] = v;
        }
    }
    m
}

/// Sum over ordered pairs (both (i, j) and (j, i), as Eq. 1 sums) of s_ij (d_ij^2 + e)^(p/2).
fn smoothed_objective(projected: &Mat<f64>, edges: &[HalgeEdge], p: f64, smoothing: f64) -> f64 {
    edges
        .iter()
        .map(|e| 2.0 * e.weight * (squared_distance(projected, e.i, e.j) + smoothing).powf(p / 2.0))
        .sum()
}

/// Eq. 3 with the smoothing: s~_ij = (p/2) s_ij (d_ij^2 + e)^((p-2)/2).
fn reweight(projected: &Mat<f64>, edges: &[HalgeEdge], p: f64, smoothing: f64) -> Vec<HalgeEdge> {
    edges
        .iter()
        .map(|e| {
            let d2 = squared_distance(projected, e.i, e.j) + smoothing;
            HalgeEdge::new(e.i, e.j, 0.5 * p * e.weight * d2.powf(0.5 * (p - 2.0)))
        })
        .collect()
}

fn squared_distance(projected: &Mat<f64>, i: usize, j: usize) -> f64 {
    (0..projected.nrows())
        .map(|k| {
            let diff = projected[(k, i)] - projected[(k, j)];
            diff * diff
        })
        .sum()
}

/// The constraint's range, whitened: Z = T^T C with T = U_k Lambda_k^(-1/2), so that a direction
/// v (unit, k-dimensional) is A = T v and satisfies A^T N A = v^T v.
struct Whitening {
    t: Mat<f64>,
    z: Mat<f64>,
}

/// One generalised eigen-solve: V (k x r), the nodes' projections V^T Z (r x n) and the
/// eigenvalues.
struct Step {
    v: Mat<f64>,
    projected: Mat<f64>,
    eigenvalues: Vec<f64>,
}

impl Whitening {
    fn new(
        coords: MatRef<'_, f64>,
        degrees: &[f64],
        mu: f64,
        rank_tol: f64,
    ) -> Result<Self, HalgeError> {
        // W^T W = A^T (B^T B) A, and B^T B is the first b columns of the coordinates.
        let n = constraint_matrix(coords, degrees, mu);
        let eigen = n
            .self_adjoint_eigen(Side::Lower)
            .map_err(|_| HalgeError::Numerical("eigendecomposition of X D X^T"))?;
        let values = eigen.S().column_vector();
        let largest = (0..values.nrows())
            .map(|i| values[i])
            .fold(0.0f64, f64::max);
        if !(largest.is_finite() && largest > 0.0) {
            return Err(HalgeError::DegenerateConstraint);
        }
        let kept: Vec<usize> = (0..values.nrows())
            .filter(|&i| values[i] > rank_tol * largest)
            .collect();
        let u = eigen.U();
        let t = Mat::from_fn(coords.nrows(), kept.len(), |row, k| {
            u[(row, kept[k])] / values[kept[k]].sqrt()
        });
        let z = t.transpose() * coords;
        Ok(Whitening { t, z })
    }

    fn step(&self, edges: &[HalgeEdge], rank: usize) -> Result<Step, HalgeError> {
        let laplacian = laplacian(edges, self.z.ncols());
        let m = sandwich(self.z.as_ref(), laplacian.as_ref());
        let eigen = m
            .self_adjoint_eigen(Side::Lower)
            .map_err(|_| HalgeError::Numerical("eigendecomposition of the reweighted system"))?;
        let values = eigen.S().column_vector();
        let v = eigen.U().subcols(0, rank).to_owned();
        let eigenvalues: Vec<f64> = (0..rank).map(|i| values[i]).collect();
        if eigenvalues.iter().any(|v| !v.is_finite()) {
            return Err(HalgeError::Numerical("non-finite eigenvalues"));
        }
        let projected = v.transpose() * &self.z;
        Ok(Step {
            v,
            projected,
            eigenvalues,
        })
    }

    fn to_basis(&self, v: &Mat<f64>) -> Vec<f64> {
        let a = &self.t * v;
        let mut out = Vec::with_capacity(a.nrows() * a.ncols());
        for i in 0..a.nrows() {
            for k in 0..a.ncols() {
                out.push(a[(i, k)]);
            }
        }
        out
    }
}

#[cfg(test)]
#[path = "halge_tests.rs"]
mod tests;
