use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::*;

/// A random problem: n nodes of dimension d with entries in [-1, 1], a spanning path (so the
/// graph is connected) plus `extra` random edges, weights in [0.5, 2].
struct Case {
    x: Mat<f64>,
    edges: Vec<HalgeEdge>,
}

impl Case {
    fn random(seed: u64, d: usize, n: usize, extra: usize) -> Case {
        let mut rng = StdRng::seed_from_u64(seed);
        let x = Mat::from_fn(d, n, |_, _| rng.random_range(-1.0..1.0));
        let mut edges: Vec<HalgeEdge> = (1..n)
            .map(|j| HalgeEdge::new(j - 1, j, rng.random_range(0.5..2.0)))
            .collect();
        while edges.len() < n - 1 + extra {
            let i = rng.random_range(0..n);
            let j = rng.random_range(0..n);
            if i != j {
                edges.push(HalgeEdge::new(i, j, rng.random_range(0.5..2.0)));
            }
        }
        Case { x, edges }
    }

    /// The paper's span: the coordinates are the Gram matrix X^T X.
    fn gram(&self) -> Mat<f64> {
        self.x.transpose() * &self.x
    }

    fn solve(&self, params: &HalgeParams) -> HalgeSolution {
        let gram = self.gram();
        solve_halge(gram.as_ref(), &self.edges, params).unwrap()
    }
}

fn tight(p: f64, rank: usize) -> HalgeParams {
    HalgeParams {
        p,
        rank,
        max_iter: 2000,
        tol: 1e-13,
        ..HalgeParams::default()
    }
}

/// Y = A^T C, the nodes' projections (r x n).
fn projections(solution: &HalgeSolution, coords: MatRef<'_, f64>) -> Mat<f64> {
    solution.a_mat().transpose() * coords
}

/// The orthogonal projector D^(1/2) Y^T Y D^(1/2) (n x n): Y D Y^T = I makes Y D^(1/2) have
/// orthonormal rows, so this depends only on the subspace the solution spans, not on its basis.
fn subspace_projector(y: &Mat<f64>, degrees: &[f64]) -> Mat<f64> {
    let scaled = Mat::from_fn(y.nrows(), y.ncols(), |k, i| y[(k, i)] * degrees[i].sqrt());
    scaled.transpose() * &scaled
}

/// An independent solver for small d, written another way: W (d x r) directly in feature space,
/// X D X^T factorised by a hand-written Cholesky, the whitened system by hand-written triangular
/// solves and cyclic Jacobi rotations instead of faer's eigensolver. Same iteration: the LPP start,
/// then Eq. 3 reweighting, until J_e changes by at most `tol` relative.
fn reference_direct(
    x: &Mat<f64>,
    edges: &[HalgeEdge],
    p: f64,
    rank: usize,
    eps: f64,
    tol: f64,
) -> Mat<f64> {
    reference_direct_ridge(x, edges, p, rank, eps, tol, 0.0)
}

/// [`reference_direct`] with the ridge: X D X^T + mu I, mu = ridge * mean degree.
fn reference_direct_ridge(
    x: &Mat<f64>,
    edges: &[HalgeEdge],
    p: f64,
    rank: usize,
    eps: f64,
    tol: f64,
    ridge: f64,
) -> Mat<f64> {
    let (d, n) = (x.nrows(), x.ncols());
    let mut deg = vec![0.0; n];
    for e in edges {
        deg[e.i] += e.weight;
        deg[e.j] += e.weight;
    }
    let smoothing = eps * rank as f64 / deg.iter().sum::<f64>();
    // X M X^T for a symmetric n x n M given by its entries.
    let sandwich = |m: &dyn Fn(usize, usize) -> f64| -> Vec<Vec<f64>> {
        let mut out = vec![vec![0.0; d]; d];
        for (a, row) in out.iter_mut().enumerate() {
            for (b, cell) in row.iter_mut().enumerate() {
                let mut s = 0.0;
                for i in 0..n {
                    for j in 0..n {
                        let w = m(i, j);
                        if w != 0.0 {
                            s += x[(a, i)] * w * x[(b, j)];
                        }
                    }
                }
                *cell = s;
            }
        }
        out
    };
    let mut big_n = sandwich(&|i, j| if i == j { deg[i] } else { 0.0 });
    let mu = ridge * deg.iter().sum::<f64>() / n as f64;
    for (i, row) in big_n.iter_mut().enumerate() {
        row[i] += mu;
    }
    let chol = cholesky(&big_n);
    let mut weights: Vec<f64> = edges.iter().map(|e| e.weight).collect();
    let mut previous = f64::INFINITY;
    loop {
        let lap = |i: usize, j: usize| -> f64 {
            let mut v = 0.0;
            for (e, &w) in edges.iter().zip(&weights) {
                if i == j && (e.i == i || e.j == i) {
                    v += w;
                }
                if (e.i == i && e.j == j) || (e.i == j && e.j == i) {
                    v -= w;
                }
            }
            v
        };
        let m = sandwich(&lap);
        // C = R^-1 M R^-T.
        let left = lower_solve_columns(&chol, &m);
        let transposed: Vec<Vec<f64>> = (0..d)
            .map(|i| (0..d).map(|j| left[j][i]).collect())
            .collect();
        let c = lower_solve_columns(&chol, &transposed);
        let (values, vectors) = jacobi_eigen(c);
        let mut order: Vec<usize> = (0..d).collect();
        order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
        // W = R^-T V for the r smallest.
        let w = Mat::from_fn(d, rank, |row, k| {
            let col: Vec<f64> = (0..d).map(|i| vectors[i][order[k]]).collect();
            upper_solve(&chol, &col)[row]
        });
        let y = w.transpose() * x;
        let dist2 = |i: usize, j: usize| -> f64 {
            (0..rank)
                .map(|k| (y[(k, i)] - y[(k, j)]).powi(2))
                .sum::<f64>()
        };
        let objective: f64 = edges
            .iter()
            .map(|e| 2.0 * e.weight * (dist2(e.i, e.j) + smoothing).powf(p / 2.0))
            .sum();
        let settled = previous.is_finite() && previous - objective <= tol * previous.abs();
        if settled || p == 2.0 {
            return y;
        }
        previous = objective;
        weights = edges
            .iter()
            .map(|e| 0.5 * p * e.weight * (dist2(e.i, e.j) + smoothing).powf(0.5 * (p - 2.0)))
            .collect();
    }
}

fn cholesky(a: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let n = a.len();
    let mut l = vec![vec![0.0; n]; n];
    for i in 0..n {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i][k] * l[j][k]).sum();
            if i == j {
                l[i][j] = (a[i][i] - s).sqrt();
            } else {
                l[i][j] = (a[i][j] - s) / l[j][j];
            }
        }
    }
    l
}

/// L^-1 B, column by column (B given as rows).
fn lower_solve_columns(l: &[Vec<f64>], b: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let n = l.len();
    let mut out = vec![vec![0.0; n]; n];
    for col in 0..n {
        for i in 0..n {
            let s: f64 = (0..i).map(|k| l[i][k] * out[k][col]).sum();
            out[i][col] = (b[i][col] - s) / l[i][i];
        }
    }
    out
}

/// L^-T y.
fn upper_solve(l: &[Vec<f64>], y: &[f64]) -> Vec<f64> {
    let n = l.len();
    let mut out = vec![0.0; n];
    for i in (0..n).rev() {
        let s: f64 = (i + 1..n).map(|k| l[k][i] * out[k]).sum();
        out[i] = (y[i] - s) / l[i][i];
    }
    out
}

/// Cyclic Jacobi: eigenvalues and eigenvectors (as columns) of a symmetric matrix.
fn jacobi_eigen(mut a: Vec<Vec<f64>>) -> (Vec<f64>, Vec<Vec<f64>>) {
    let n = a.len();
    let mut v: Vec<Vec<f64>> = (0..n)
        .map(|i| (0..n).map(|j| if i == j { 1.0 } else { 0.0 }).collect())
        .collect();
    for _sweep in 0..100 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i][j] * a[i][j])
            .sum();
        if off < 1e-30 {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                if a[p][q].abs() < 1e-300 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for row in a.iter_mut() {
                    let (akp, akq) = (row[p], row[q]);
                    row[p] = c * akp - s * akq;
                    row[q] = s * akp + c * akq;
                }
                let (row_p, row_q) = (a[p].clone(), a[q].clone());
                for (k, (apk, aqk)) in row_p.into_iter().zip(row_q).enumerate() {
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for row in v.iter_mut() {
                    let (vkp, vkq) = (row[p], row[q]);
                    row[p] = c * vkp - s * vkq;
                    row[q] = s * vkp + c * vkq;
                }
            }
        }
    }
    ((0..n).map(|i| a[i][i]).collect(), v)
}

fn degrees_of(edges: &[HalgeEdge], n: usize) -> Vec<f64> {
    degrees(edges, n)
}

fn max_abs_diff(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    let mut worst: f64 = 0.0;
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            worst = worst.max((a[(i, j)] - b[(i, j)]).abs());
        }
    }
    worst
}

#[test]
fn the_objective_never_rises() {
    for (seed, p) in [(1, 1.5), (2, 1.0), (3, 0.5), (4, 1.8)] {
        let case = Case::random(seed, 40, 14, 10);
        let solution = case.solve(&HalgeParams {
            p,
            max_iter: 200,
            tol: 1e-12,
            ..HalgeParams::default()
        });
        assert!(
            solution.objective.len() > 2,
            "p = {p}: no reweighting step ran"
        );
        for pair in solution.objective.windows(2) {
            assert!(
                pair[1] <= pair[0] * (1.0 + 1e-12),
                "p = {p}: objective rose from {} to {}",
                pair[0],
                pair[1]
            );
        }
        // Reweighting must actually improve on the LPP start for p < 2.
        assert!(solution.final_objective() < solution.objective[0] * (1.0 - 1e-6));
    }
}

#[test]
fn the_constraint_holds_to_1e_8() {
    for seed in 0..4 {
        let case = Case::random(seed, 60, 16, 12);
        let gram = case.gram();
        let solution = case.solve(&HalgeParams::default());
        let degrees = degrees_of(&case.edges, 16);
        let y = projections(&solution, gram.as_ref());
        for a in 0..solution.rank {
            for b in 0..solution.rank {
                let value: f64 = (0..16).map(|i| y[(a, i)] * degrees[i] * y[(b, i)]).sum();
                let expected = if a == b { 1.0 } else { 0.0 };
                assert!(
                    (value - expected).abs() <= 1e-8,
                    "seed {seed}: (W^T X D X^T W)[{a}][{b}] = {value}"
                );
            }
        }
    }
}

#[test]
fn p_two_is_lpp_solved_in_one_step() {
    let case = Case::random(7, 5, 12, 8);
    let solution = case.solve(&HalgeParams {
        p: 2.0,
        ..HalgeParams::default()
    });
    // The reweighting of p = 2 is s itself, so the first step reproduces the start exactly.
    assert_eq!(solution.iterations, 1);
    assert!(solution.converged);
    assert_eq!(solution.objective.len(), 2);
    // LPP: sum_{ij} s_ij ||y_i - y_j||^2 = 2 tr(Y L Y^T) = 2 * (sum of the r smallest generalised
    // eigenvalues), with the e-smoothing adding e * sum of the ordered-pair weights.
    let weight_sum: f64 = case.edges.iter().map(|e| 2.0 * e.weight).sum();
    let expected = 2.0 * solution.eigenvalues.iter().sum::<f64>() + solution.smoothing * weight_sum;
    assert!((solution.final_objective() - expected).abs() <= 1e-9 * expected.abs());
    // And it is the LPP subspace of the independent direct solver.
    let gram = case.gram();
    let ours = subspace_projector(
        &projections(&solution, gram.as_ref()),
        &degrees_of(&case.edges, 12),
    );
    let direct = reference_direct(
        &case.x,
        &case.edges,
        2.0,
        solution.rank,
        HalgeParams::default().eps,
        0.0,
    );
    let theirs = subspace_projector(&direct, &degrees_of(&case.edges, 12));
    assert!(max_abs_diff(&ours, &theirs) <= 1e-8);
}

#[test]
fn a_direct_d_by_d_solve_spans_the_same_subspace() {
    for (seed, p) in [(11, 1.5), (12, 1.0)] {
        // n > d, so the constraint has rank d in the n x n span and the problem is not trivial.
        let case = Case::random(seed, 6, 12, 10);
        let params = tight(p, 3);
        let solution = case.solve(&params);
        assert!(solution.converged, "seed {seed}: did not converge");
        let gram = case.gram();
        let degrees = degrees_of(&case.edges, 12);
        let ours = subspace_projector(&projections(&solution, gram.as_ref()), &degrees);
        let direct = reference_direct(&case.x, &case.edges, p, 3, params.eps, params.tol);
        let theirs = subspace_projector(&direct, &degrees);
        assert!(
            max_abs_diff(&ours, &theirs) <= 1e-6,
            "seed {seed}, p = {p}: subspaces differ by {}",
            max_abs_diff(&ours, &theirs)
        );
    }
}

#[test]
fn the_ridge_matches_the_direct_solver_and_holds_its_constraint() {
    // n > d, so the span of the nodes is the whole feature space and the direct solve in it is
    // the same problem (with d > n, directions outside the span meet the ridge constraint with a
    // zero objective: the span form is what excludes them).
    for (seed, p, ridge) in [(51, 1.5, 0.1), (52, 2.0, 1.0), (53, 1.2, 0.01)] {
        let case = Case::random(seed, 5, 8, 5);
        let params = HalgeParams {
            ridge,
            ..tight(p, 2)
        };
        let solution = case.solve(&params);
        let gram = case.gram();
        let degrees = degrees_of(&case.edges, 8);
        let y = projections(&solution, gram.as_ref());
        let a = solution.a_mat();
        let mu = ridge * degrees.iter().sum::<f64>() / 8.0;
        let wtw = a.transpose() * &gram * &a;
        for i in 0..2 {
            for j in 0..2 {
                let value: f64 = (0..8)
                    .map(|k| y[(i, k)] * degrees[k] * y[(j, k)])
                    .sum::<f64>()
                    + mu * wtw[(i, j)];
                let expected = if i == j { 1.0 } else { 0.0 };
                assert!((value - expected).abs() <= 1e-8, "seed {seed}: {value}");
            }
        }
        let direct =
            reference_direct_ridge(&case.x, &case.edges, p, 2, params.eps, params.tol, ridge);
        let dist2 = |y: &Mat<f64>, i: usize, j: usize| {
            (0..2).map(|k| (y[(k, i)] - y[(k, j)]).powi(2)).sum::<f64>()
        };
        let objective = |y: &Mat<f64>| {
            case.edges
                .iter()
                .map(|e| 2.0 * e.weight * (dist2(y, e.i, e.j) + solution.smoothing).powf(p / 2.0))
                .sum::<f64>()
        };
        let (ours, theirs) = (objective(&y), objective(&direct));
        assert!(
            (ours - theirs).abs() <= 1e-6 * theirs,
            "seed {seed}: {ours} vs {theirs}"
        );
        let residual = halge_stationarity_residual(gram.as_ref(), &case.edges, &solution, p, ridge);
        assert!(residual <= 1e-5, "seed {seed}: residual {residual}");
        for pair in solution.objective.windows(2) {
            assert!(pair[1] <= pair[0] * (1.0 + 1e-12));
        }
    }
}

#[test]
fn the_stationarity_condition_holds_at_convergence() {
    for (seed, p) in [(21, 1.5), (22, 1.2), (23, 2.0)] {
        let case = Case::random(seed, 30, 12, 8);
        let solution = case.solve(&tight(p, 4));
        let gram = case.gram();
        let residual = halge_stationarity_residual(gram.as_ref(), &case.edges, &solution, p, 0.0);
        assert!(
            residual <= 1e-5,
            "seed {seed}, p = {p}: residual {residual}"
        );
    }
}

#[test]
fn a_holistic_basis_gives_the_same_answer_as_the_full_span_when_it_spans_the_nodes() {
    // When the basis nodes already span every node (here: nodes 6.. are combinations of nodes
    // 0..6), restricting W to the basis loses nothing.
    let mut rng = StdRng::seed_from_u64(31);
    let base = Mat::from_fn(20, 6, |_, _| rng.random_range(-1.0..1.0));
    let mix = Mat::from_fn(6, 6, |_, _| rng.random_range(-1.0..1.0));
    let rest = &base * &mix;
    let x = Mat::from_fn(20, 12, |r, c| {
        if c < 6 {
            base[(r, c)]
        } else {
            rest[(r, c - 6)]
        }
    });
    let case = Case {
        x,
        edges: Case::random(31, 1, 12, 10).edges,
    };
    let params = tight(1.5, 3);
    let full = case.solve(&params);
    let holistic_coords = case.x.subcols(0, 6).transpose() * &case.x;
    let restricted = solve_halge(holistic_coords.as_ref(), &case.edges, &params).unwrap();
    let degrees = degrees_of(&case.edges, 12);
    let gram = case.gram();
    let a = subspace_projector(&projections(&full, gram.as_ref()), &degrees);
    let b = subspace_projector(
        &projections(&restricted, holistic_coords.as_ref()),
        &degrees,
    );
    assert!(max_abs_diff(&a, &b) <= 1e-6);
}

#[test]
fn the_solver_is_deterministic() {
    let case = Case::random(41, 50, 15, 10);
    let a = case.solve(&HalgeParams::default());
    let b = case.solve(&HalgeParams::default());
    assert_eq!(a, b);
}

#[test]
fn degenerate_graphs_give_typed_errors_or_documented_answers() {
    let params = HalgeParams::default();
    let one = Mat::from_fn(1, 1, |_, _| 1.0);
    assert_eq!(
        solve_halge(one.as_ref(), &[], &params),
        Err(HalgeError::TooFewNodes(1))
    );
    let gram = Case::random(1, 10, 4, 0).gram();
    assert_eq!(
        solve_halge(gram.as_ref(), &[], &params),
        Err(HalgeError::NoEdges)
    );
    assert_eq!(
        solve_halge(gram.as_ref(), &[HalgeEdge::new(0, 1, 0.0)], &params),
        Err(HalgeError::NoEdges)
    );
    assert!(matches!(
        solve_halge(gram.as_ref(), &[HalgeEdge::new(0, 0, 1.0)], &params),
        Err(HalgeError::BadEdge { .. })
    ));
    assert!(matches!(
        solve_halge(gram.as_ref(), &[HalgeEdge::new(0, 9, 1.0)], &params),
        Err(HalgeError::BadEdge { .. })
    ));
    assert!(matches!(
        solve_halge(gram.as_ref(), &[HalgeEdge::new(0, 1, f64::NAN)], &params),
        Err(HalgeError::BadWeight { .. })
    ));
    for p in [0.0, 2.5, f64::NAN] {
        assert!(matches!(
            solve_halge(
                gram.as_ref(),
                &[HalgeEdge::new(0, 1, 1.0)],
                &HalgeParams { p, ..params }
            ),
            Err(HalgeError::BadParam { name: "p", .. })
        ));
    }
    let mut poisoned = gram.clone();
    poisoned[(2, 3)] = f64::INFINITY;
    assert_eq!(
        solve_halge(poisoned.as_ref(), &[HalgeEdge::new(0, 1, 1.0)], &params),
        Err(HalgeError::NonFinite { row: 2, col: 3 })
    );
    let zeros = Mat::<f64>::zeros(4, 4);
    assert_eq!(
        solve_halge(zeros.as_ref(), &[HalgeEdge::new(0, 1, 1.0)], &params),
        Err(HalgeError::DegenerateConstraint)
    );

    // Identical nodes: the constraint has rank 1, so the projection is one-dimensional; every
    // node lands on the same point and the objective is the smoothing alone.
    let v: Vec<f64> = (0..8).map(|i| (i as f64 * 0.7).sin()).collect();
    let x = Mat::from_fn(8, 5, |r, _| v[r]);
    let identical = x.transpose() * &x;
    let edges: Vec<HalgeEdge> = (1..5).map(|j| HalgeEdge::new(0, j, 1.0)).collect();
    let solution = solve_halge(identical.as_ref(), &edges, &params).unwrap();
    assert_eq!(solution.rank, 1);
    let y = projections(&solution, identical.as_ref());
    for i in 1..5 {
        assert!((y[(0, i)] - y[(0, 0)]).abs() <= 1e-9);
    }
    let smoothing_only = 2.0 * 4.0 * solution.smoothing.powf(0.75);
    assert!((solution.final_objective() - smoothing_only).abs() <= 1e-9);

    // An isolated node enters neither side: adding one changes nothing for the others.
    let case = Case::random(5, 30, 6, 3);
    let with_isolated = {
        let mut x = Mat::zeros(30, 7);
        for r in 0..30 {
            for c in 0..6 {
                x[(r, c)] = case.x[(r, c)];
            }
            x[(r, 6)] = (r as f64).cos();
        }
        Case {
            x,
            edges: case.edges.clone(),
        }
    };
    let a = case.solve(&tight(1.5, 2));
    let b = with_isolated.solve(&tight(1.5, 2));
    let ya = projections(&a, case.gram().as_ref());
    let yb = projections(&b, with_isolated.gram().as_ref());
    let deg = degrees_of(&case.edges, 6);
    let pa = subspace_projector(&ya, &deg);
    let pb = subspace_projector(&yb.subcols(0, 6).to_owned(), &deg);
    assert!(max_abs_diff(&pa, &pb) <= 1e-6);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    /// Against the independent direct solver: the same objective to 1e-6 relative and the same
    /// subspace, over random small problems and exponents.
    #[test]
    fn agrees_with_the_direct_solver(seed in 0u64..10_000, d in 3usize..7, extra_nodes in 2usize..6,
                                     extra_edges in 0usize..8, p in prop_oneof![0.8f64..2.0, Just(2.0)]) {
        let n = d + extra_nodes;
        let case = Case::random(seed, d, n, extra_edges);
        let rank = 2.min(d);
        let params = tight(p, rank);
        let solution = case.solve(&params);
        let gram = case.gram();
        let degrees = degrees_of(&case.edges, n);
        let direct = reference_direct(&case.x, &case.edges, p, rank, params.eps, params.tol);
        let dist2 = |y: &Mat<f64>, i: usize, j: usize| (0..rank).map(|k| (y[(k, i)] - y[(k, j)]).powi(2)).sum::<f64>();
        let objective = |y: &Mat<f64>| case.edges.iter()
            .map(|e| 2.0 * e.weight * (dist2(y, e.i, e.j) + solution.smoothing).powf(p / 2.0))
            .sum::<f64>();
        let ours = objective(&projections(&solution, gram.as_ref()));
        let theirs = objective(&direct);
        prop_assert!((ours - theirs).abs() <= 1e-6 * theirs.abs(), "objective {} vs {}", ours, theirs);
        prop_assert!((ours - solution.final_objective()).abs() <= 1e-9 * ours.abs());
        // The subspace itself is unique only where the problem is smooth and its eigenvalues are
        // simple: at p = 2 (LPP). For p < 2 the iterations of the two solvers take the same path
        // up to rounding, which a flat objective can turn into a slightly different subspace of
        // the same objective; the fixed-seed test above checks p = 1.5 and 1.0 subspaces.
        if p >= 1.999 {
            let gap = max_abs_diff(
                &subspace_projector(&projections(&solution, gram.as_ref()), &degrees),
                &subspace_projector(&direct, &degrees),
            );
            prop_assert!(gap <= 1e-5, "subspaces differ by {}", gap);
        }
    }
}
