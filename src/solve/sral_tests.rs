use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::*;

/// A random problem: n samples of length d with entries in [-1, 1], random labels below c and a
/// random split of d into `modalities` blocks (each of length >= 1).
struct Case {
    columns: Vec<Vec<f32>>,
    lens: Vec<usize>,
    labels: Vec<usize>,
    classes: usize,
}

impl Case {
    fn random(seed: u64, d: usize, n: usize, classes: usize, modalities: usize) -> Case {
        let mut rng = StdRng::seed_from_u64(seed);
        let columns = (0..n)
            .map(|_| (0..d).map(|_| rng.random_range(-1.0..1.0f32)).collect())
            .collect();
        let labels = (0..n).map(|_| rng.random_range(0..classes)).collect();
        let modalities = modalities.clamp(1, d);
        // Cut points: modalities - 1 distinct values in 1..d.
        let mut cuts: Vec<usize> = Vec::new();
        while cuts.len() + 1 < modalities {
            let cut = rng.random_range(1..d);
            if !cuts.contains(&cut) {
                cuts.push(cut);
            }
        }
        cuts.sort_unstable();
        let mut lens = Vec::new();
        let mut previous = 0;
        for cut in cuts.into_iter().chain(std::iter::once(d)) {
            lens.push(cut - previous);
            previous = cut;
        }
        Case {
            columns,
            lens,
            labels,
            classes,
        }
    }

    fn refs(&self) -> Vec<&[f32]> {
        self.columns.iter().map(|c| c.as_slice()).collect()
    }

    fn problem(&self) -> Problem {
        Problem::new(&self.refs(), &self.lens, &self.labels, self.classes).unwrap()
    }

    fn solve(&self, params: &SralParams) -> Result<SralSolution, SralError> {
        solve_sral(&self.refs(), &self.lens, &self.labels, self.classes, params)
    }

    fn proximal(&self, params: &SralParams) -> SralSolution {
        solve_sral_proximal(&self.refs(), &self.lens, &self.labels, self.classes, params).unwrap()
    }

    fn residual(&self, w: &[f64], l1: f64, l2: f64, zero_tol: f64) -> f64 {
        sral_optimality_residual(
            &self.refs(),
            &self.lens,
            &self.labels,
            self.classes,
            w,
            l1,
            l2,
            zero_tol,
        )
        .unwrap()
    }

    /// lambda1 = f1 * (largest row norm of 2 X Y), the value that zeroes every row on its own;
    /// lambda2 = f2 * the W = 0 threshold at that lambda1 (or f2 * the threshold at lambda1 = 0
    /// when lambda1 alone already zeroes W).
    fn lambdas(&self, f1: f64, f2: f64) -> (f64, f64) {
        let p = self.problem();
        let row_max = (0..p.d())
            .map(|i| 2.0 * p.xy.row(i).norm_l2())
            .fold(0.0, f64::max);
        let l1 = f1 * row_max;
        let threshold = p.lambda2_max(l1);
        let l2 = if threshold > 0.0 {
            f2 * threshold
        } else {
            f2 * p.lambda2_max(0.0)
        };
        (l1, l2)
    }
}

fn params(lambda1: f64, lambda2: f64) -> SralParams {
    SralParams {
        lambda1,
        lambda2,
        ..SralParams::default()
    }
}

fn tight(lambda1: f64, lambda2: f64) -> SralParams {
    SralParams {
        lambda1,
        lambda2,
        max_iter: 20_000,
        tol: 1e-15,
        eps: 1e-12,
    }
}

fn tight_proximal(lambda1: f64, lambda2: f64) -> SralParams {
    SralParams {
        lambda1,
        lambda2,
        max_iter: 400_000,
        tol: 1e-14,
        eps: 1e-12,
    }
}

fn relative_gap(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1e-12)
}

#[test]
fn scalar_problem_matches_closed_form() {
    // d = n = c = 1, x > 0, y = 1: J(w) = (x w - 1)^2 + (l1 + l2) |w|, minimised by
    // w = max(0, 2 x - l1 - l2) / (2 x^2).
    let x = 0.7f32;
    let columns = [[x]];
    let refs: Vec<&[f32]> = columns.iter().map(|c| c.as_slice()).collect();
    let xf = f64::from(x);
    for (l1, l2) in [(0.1, 0.2), (0.5, 0.0), (0.0, 0.9), (1.0, 1.0)] {
        let expected = (2.0 * xf - l1 - l2).max(0.0) / (2.0 * xf * xf);
        let best = (xf * expected - 1.0).powi(2) + (l1 + l2) * expected;
        let sol = solve_sral(&refs, &[1], &[0], 1, &tight(l1, l2)).unwrap();
        assert!(
            (sol.w[0] - expected).abs() < 1e-6,
            "{l1} {l2}: {} vs {expected}",
            sol.w[0]
        );
        assert!(relative_gap(sol.final_objective(), best) < 1e-9);
        let direct = sral_objective(&refs, &[1], &[0], 1, &[expected], l1, l2).unwrap();
        assert!(relative_gap(direct, best) < 1e-12);
        let prox = solve_sral_proximal(&refs, &[1], &[0], 1, &tight_proximal(l1, l2)).unwrap();
        assert!((prox.w[0] - expected).abs() < 1e-9);
    }
}

#[test]
fn algorithm1_objective_never_increases() {
    for seed in 0..30u64 {
        let mut rng = StdRng::seed_from_u64(100 + seed);
        // Alternate wide (d > n, dual system) and tall (d < n, primal system) problems.
        let (d, n) = if seed % 2 == 0 {
            (rng.random_range(20..=60), rng.random_range(3..=15))
        } else {
            (rng.random_range(3..=15), rng.random_range(20..=60))
        };
        let case = Case::random(seed, d, n, rng.random_range(1..=4), rng.random_range(1..=4));
        let (l1, l2) = case.lambdas(rng.random_range(0.0..0.8), rng.random_range(0.01..0.9));
        let p = SralParams {
            max_iter: 300,
            tol: 0.0,
            ..params(l1, l2)
        };
        let sol = case.solve(&p).unwrap();
        assert!(sol.objective.len() >= 2, "seed {seed}: no iterations");
        for (t, pair) in sol.objective.windows(2).enumerate() {
            assert!(
                pair[1] <= pair[0] + 1e-12 * pair[0].abs(),
                "seed {seed} (d {d}, n {n}): objective rose at step {t}: {} -> {}",
                pair[0],
                pair[1]
            );
        }
    }
}

#[test]
fn algorithm1_satisfies_optimality_conditions() {
    // Nonzero rows: the stationarity equation; zero rows and blocks (set exactly to zero by the
    // pruning step): their inequalities. Both are in the residual, relative to the gradient at 0.
    // Algorithm 1 converges linearly and stops when J stalls at rounding level, which leaves W
    // accurate to ~1e-8 and the residual at ~1e-6 on the worst seeds; 1e-5 is the bound.
    for seed in 0..30u64 {
        let mut rng = StdRng::seed_from_u64(200 + seed);
        let (d, n) = if seed % 2 == 0 {
            (rng.random_range(20..=50), rng.random_range(3..=15))
        } else {
            (rng.random_range(3..=15), rng.random_range(20..=50))
        };
        let case = Case::random(seed, d, n, rng.random_range(1..=3), rng.random_range(1..=4));
        let (l1, l2) = case.lambdas(rng.random_range(0.0..0.6), rng.random_range(0.05..0.8));
        let sol = case.solve(&tight(l1, l2)).unwrap();
        let residual = case.residual(&sol.w, l1, l2, 0.0);
        assert!(
            residual <= 1e-5,
            "seed {seed} (d {d}, n {n}, l1 {l1}, l2 {l2}): residual {residual:e}, {} iterations",
            sol.iterations
        );
    }
}

#[test]
fn optimality_residual_detects_a_non_optimal_w() {
    let case = Case::random(7, 30, 10, 3, 3);
    let (l1, l2) = case.lambdas(0.2, 0.3);
    let sol = case.solve(&tight(l1, l2)).unwrap();
    let at_optimum = case.residual(&sol.w, l1, l2, 0.0);
    let mut perturbed = sol.w.clone();
    let i = perturbed.iter().position(|&v| v != 0.0).unwrap();
    perturbed[i] *= 1.01;
    let off = case.residual(&perturbed, l1, l2, 0.0);
    assert!(
        off > 1e-5 && off > 1e3 * at_optimum,
        "{off:e} vs {at_optimum:e}"
    );
    // W = 0 below the threshold violates the zero-block condition.
    let zero = vec![0.0; sol.w.len()];
    assert!(case.residual(&zero, l1, l2, 0.0) > 0.1);
}

#[test]
fn rows_zeroed_too_early_are_revived() {
    // At the optimum the rows the solver zeroed satisfy their zero conditions, while zeroing
    // (and deactivating) the largest row must be reported as a violation.
    let case = Case::random(21, 30, 12, 3, 3);
    let (l1, l2) = case.lambdas(0.2, 0.1);
    let sol = case.solve(&tight(l1, l2)).unwrap();
    let problem = case.problem();
    let mut w = problem.checked_w(&sol.w).unwrap();
    let c = case.classes;
    let row_norm = |i: usize| sol.w[i * c..(i + 1) * c].iter().map(|v| v * v).sum::<f64>();
    let mut active: Vec<bool> = (0..30).map(|i| row_norm(i) > 0.0).collect();
    assert!(active.iter().any(|&a| !a), "expected some zero rows");
    assert!(violated_zeros(&problem, w.as_ref(), &active, l1, l2).is_empty());
    let largest = (0..30)
        .max_by(|&a, &b| row_norm(a).total_cmp(&row_norm(b)))
        .unwrap();
    active[largest] = false;
    w.row_mut(largest).fill(0.0);
    // (Removing that row also changes the gradient of other zero rows, which may be listed too.)
    assert!(violated_zeros(&problem, w.as_ref(), &active, l1, l2).contains(&largest));
}

#[test]
fn dual_and_primal_systems_agree() {
    // One reweighted system, solved both ways: (X X^T + D) W = X Y against
    // W = D^-1 X (X^T D^-1 X + I)^-1 Y, with D spanning ten orders of magnitude and some rows
    // held at zero.
    for (seed, d, n) in [
        (1u64, 40usize, 12usize),
        (2, 12, 40),
        (3, 25, 25),
        (4, 60, 8),
    ] {
        let case = Case::random(seed, d, n, 3, 3);
        let problem = case.problem();
        let mut rng = StdRng::seed_from_u64(seed);
        let shift: Vec<f64> = (0..d)
            .map(|_| 10f64.powf(rng.random_range(-4.0..6.0)))
            .collect();
        for active in [vec![true; d], (0..d).map(|i| i % 4 != 1).collect()] {
            let primal = Factor::new(&problem, System::Primal)
                .solve(&problem, &shift, &active)
                .unwrap();
            let dual = Factor::new(&problem, System::Dual)
                .solve(&problem, &shift, &active)
                .unwrap();
            let scale = primal.norm_l2();
            assert!(scale > 0.0);
            let gap = (&primal - &dual).norm_l2();
            assert!(gap <= 1e-9 * scale, "seed {seed}: {gap:e} vs {scale:e}");
        }
    }
    // Whole solves: the same optimum either way (the paths may prune at different steps, so
    // iteration counts can differ).
    for (seed, d, n) in [
        (5u64, 40usize, 12usize),
        (6, 12, 40),
        (7, 25, 25),
        (8, 60, 8),
    ] {
        let case = Case::random(seed, d, n, 3, 3);
        let problem = case.problem();
        for (f1, f2) in [(0.0, 0.0), (0.1, 0.2), (0.3, 0.05), (0.0, 0.5)] {
            let (l1, l2) = case.lambdas(f1, f2);
            let primal = solve_with(&problem, &tight(l1, l2), System::Primal).unwrap();
            let dual = solve_with(&problem, &tight(l1, l2), System::Dual).unwrap();
            // Without a penalty both systems carry only the eps ridge; the one whose matrix is
            // rank-deficient (primal for d > n, dual for d < n) then has condition ~ 1 / eps and
            // loses digits, which is why solve_sral picks the other one.
            let tolerance = if l1 == 0.0 && l2 == 0.0 { 1e-3 } else { 1e-5 };
            let scale = primal.w.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
            for (a, b) in primal.w.iter().zip(&dual.w) {
                assert!(
                    (a - b).abs() <= tolerance * scale,
                    "seed {seed} ({f1}, {f2}): {a} vs {b}"
                );
            }
            // (With no penalty the ill-conditioned path loses digits, as above, and for d > n
            // the optimum is 0, so the objectives are compared against J(0) = n there.)
            let (a, b) = (primal.final_objective(), dual.final_objective());
            let (floor, relative) = if l1 == 0.0 && l2 == 0.0 {
                (n as f64, 1e-6)
            } else {
                (0.0, 1e-9)
            };
            assert!(
                (a - b).abs() <= relative * a.abs().max(b.abs()).max(floor),
                "seed {seed} ({f1}, {f2}): objectives {a} vs {b}"
            );
        }
    }
}

#[test]
fn one_modality_has_weight_one() {
    let case = Case::random(11, 20, 30, 3, 1);
    let (l1, l2) = case.lambdas(0.1, 0.3);
    let sol = case.solve(&params(l1, l2)).unwrap();
    assert_eq!(sol.modality_weights().unwrap(), vec![1.0]);
}

#[test]
fn one_class_is_solved() {
    let case = Case::random(12, 30, 10, 1, 3);
    assert!(case.labels.iter().all(|&l| l == 0));
    let (l1, l2) = case.lambdas(0.1, 0.2);
    let sol = case.solve(&tight(l1, l2)).unwrap();
    assert_eq!(sol.w.len(), 30);
    assert!(case.residual(&sol.w, l1, l2, 0.0) < 1e-6);
    let weights = sol.modality_weights().unwrap();
    assert!((weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
}

#[test]
fn no_penalty_gives_minimum_norm_least_squares() {
    // d > n: X^T W = Y is solvable and the minimum-norm solution is X (X^T X)^-1 Y.
    let case = Case::random(13, 40, 10, 3, 2);
    let sol = case.solve(&params(0.0, 0.0)).unwrap();
    assert!(sol.converged && sol.iterations == 0);
    let p = case.problem();
    let xtx = p.x.transpose() * &p.x;
    let a = xtx.partial_piv_lu().solve(p.y.as_ref());
    let min_norm = &p.x * &a;
    for i in 0..40 {
        for j in 0..3 {
            assert!(
                (sol.w[i * 3 + j] - min_norm[(i, j)]).abs() < 1e-6,
                "{i} {j}: {} vs {}",
                sol.w[i * 3 + j],
                min_norm[(i, j)]
            );
        }
    }
    assert!(sol.final_objective() < 1e-10);
    // d < n: the normal equations X (X^T W - Y) = 0 hold.
    let tall = Case::random(14, 8, 40, 3, 2);
    let sol = tall.solve(&params(0.0, 0.0)).unwrap();
    let p = tall.problem();
    let g = p.gradient(p.checked_w(&sol.w).unwrap().as_ref());
    assert!(g.norm_l2() < 1e-8 * p.xy.norm_l2(), "{}", g.norm_l2());
}

#[test]
fn huge_lambda_gives_zero_and_vanished_weights() {
    let case = Case::random(15, 30, 10, 3, 3);
    for (l1, l2) in [(1e6, 1e6), (0.0, 1e6), (1e6, 0.0)] {
        let sol = case.solve(&params(l1, l2)).unwrap();
        assert!(sol.w.iter().all(|&v| v == 0.0));
        assert!(sol.converged);
        assert_eq!(sol.modality_weights(), Err(SralError::AllWeightsVanished));
        assert_eq!(sol.modality_norms(), vec![0.0; 3]);
    }
    // Exactly at the threshold W = 0 is optimal; just below, some block survives.
    let threshold = sral_lambda2_max(&case.refs(), &case.lens, &case.labels, 3, 0.5).unwrap();
    let at = case.solve(&params(0.5, threshold)).unwrap();
    assert!(at.w.iter().all(|&v| v == 0.0));
    let below = case.solve(&params(0.5, 0.9 * threshold)).unwrap();
    assert!(below.modality_weights().is_ok());
}

#[test]
fn invalid_inputs_are_typed_errors() {
    let p = SralParams::default();
    let a = [1.0f32, 2.0, 3.0];
    let b = [0.5f32, -1.0, 2.0];
    let ok: Vec<&[f32]> = vec![&a, &b];
    assert_eq!(solve_sral(&[], &[3], &[], 2, &p), Err(SralError::NoSamples));
    let empty: &[f32] = &[];
    assert_eq!(
        solve_sral(&[empty], &[], &[0], 1, &p),
        Err(SralError::EmptyFeatures)
    );
    let short = [1.0f32, 2.0];
    assert!(matches!(
        solve_sral(&[&a, &short], &[3], &[0, 1], 2, &p),
        Err(SralError::Mismatched { index: 1, .. })
    ));
    let nan = [1.0f32, f32::NAN, 0.0];
    assert_eq!(
        solve_sral(&[&a, &nan], &[3], &[0, 1], 2, &p),
        Err(SralError::NonFinite {
            column: 1,
            index: 1
        })
    );
    let inf = [0.0f32, 0.0, f32::NEG_INFINITY];
    assert_eq!(
        solve_sral(&[&inf, &a], &[3], &[0, 1], 2, &p),
        Err(SralError::NonFinite {
            column: 0,
            index: 2
        })
    );
    assert_eq!(
        solve_sral(&ok, &[1, 1], &[0, 1], 2, &p),
        Err(SralError::ModalitySum { sum: 2, d: 3 })
    );
    assert_eq!(
        solve_sral(&ok, &[], &[0, 1], 2, &p),
        Err(SralError::ModalitySum { sum: 0, d: 3 })
    );
    assert_eq!(
        solve_sral(&ok, &[3, 0], &[0, 1], 2, &p),
        Err(SralError::EmptyModality { index: 1 })
    );
    assert!(matches!(
        solve_sral(&ok, &[3], &[0], 2, &p),
        Err(SralError::Mismatched { .. })
    ));
    assert_eq!(
        solve_sral(&ok, &[3], &[0, 2], 2, &p),
        Err(SralError::LabelOutOfRange {
            sample: 1,
            label: 2,
            classes: 2
        })
    );
    assert_eq!(
        solve_sral(&ok, &[3], &[0, 0], 0, &p),
        Err(SralError::NoClasses)
    );
    for value in [-1.0, f64::NAN, f64::INFINITY] {
        assert!(matches!(
            solve_sral(&ok, &[3], &[0, 1], 2, &params(value, 1.0)),
            Err(SralError::InvalidLambda {
                name: "lambda1",
                ..
            })
        ));
        assert!(matches!(
            solve_sral(&ok, &[3], &[0, 1], 2, &params(1.0, value)),
            Err(SralError::InvalidLambda {
                name: "lambda2",
                ..
            })
        ));
    }
    for bad in [
        SralParams { max_iter: 0, ..p },
        SralParams { tol: -1.0, ..p },
        SralParams { eps: 0.0, ..p },
        SralParams { eps: f64::NAN, ..p },
    ] {
        assert!(matches!(
            solve_sral(&ok, &[3], &[0, 1], 2, &bad),
            Err(SralError::InvalidParam { .. })
        ));
        assert!(matches!(
            solve_sral_proximal(&ok, &[3], &[0, 1], 2, &bad),
            Err(SralError::InvalidParam { .. })
        ));
    }
    assert!(matches!(
        sral_objective(&ok, &[3], &[0, 1], 2, &[0.0; 5], 1.0, 1.0),
        Err(SralError::Mismatched { .. })
    ));
    let mut w = [0.0; 6];
    w[4] = f64::NAN;
    assert_eq!(
        sral_objective(&ok, &[3], &[0, 1], 2, &w, 1.0, 1.0),
        Err(SralError::NonFiniteWeight { index: 4 })
    );
}

#[test]
fn informative_modality_outweighs_noise() {
    // Block A (8 features) carries a class-dependent mean plus small noise; block B (8 features)
    // is pure noise of the same scale. SRAL should put most of the weight on A.
    let mut rng = StdRng::seed_from_u64(17);
    let classes = 3;
    let n = 60;
    let means: Vec<Vec<f32>> = (0..classes)
        .map(|_| (0..8).map(|_| rng.random_range(-1.0..1.0f32)).collect())
        .collect();
    let mut columns = Vec::new();
    let mut labels = Vec::new();
    for k in 0..n {
        let label = k % classes;
        let mut column: Vec<f32> = means[label]
            .iter()
            .map(|&m| m + 0.2 * rng.random_range(-1.0..1.0f32))
            .collect();
        column.extend((0..8).map(|_| rng.random_range(-1.0..1.0f32)));
        columns.push(column);
        labels.push(label);
    }
    let refs: Vec<&[f32]> = columns.iter().map(|c| c.as_slice()).collect();
    let lens = [8, 8];
    let l2max = sral_lambda2_max(&refs, &lens, &labels, classes, 0.0).unwrap();
    let problem = Problem::new(&refs, &lens, &labels, classes).unwrap();
    let row_max = (0..16)
        .map(|i| 2.0 * problem.xy.row(i).norm_l2())
        .fold(0.0, f64::max);
    let settings = [
        (0.0, 0.002 * l2max),
        (0.0, 0.05 * l2max),
        (0.0, 0.5 * l2max),
        (0.1 * row_max, 0.0),
        (0.1 * row_max, 0.1 * l2max),
    ];
    for (l1, l2) in settings {
        let sol = solve_sral(&refs, &lens, &labels, classes, &params(l1, l2)).unwrap();
        let omega = sol.modality_weights().unwrap();
        assert!(
            omega[0] > 0.75 && omega[0] > 3.0 * omega[1],
            "lambdas {l1}, {l2}: weights {omega:?}"
        );
        // A strong modality penalty drops the noise block exactly (zero weight, not 1e-9).
        if l1 == 0.0 && l2 >= 0.5 * l2max {
            assert_eq!(omega[1], 0.0);
        }
    }
}

#[test]
fn single_penalty_problems_match_proximal_solver() {
    // The proptest always has lambda2 > 0; here each penalty is used alone (lambda2 = 0 is the
    // plain l2,1 problem, where rows collapse slowly under Algorithm 1).
    for seed in 0..8u64 {
        let mut rng = StdRng::seed_from_u64(300 + seed);
        let (d, n) = if seed % 2 == 0 { (30, 10) } else { (8, 30) };
        let case = Case::random(seed, d, n, 3, 3);
        let (l1, l2) = if seed < 4 {
            (case.lambdas(rng.random_range(0.05..0.9), 0.0).0, 0.0)
        } else {
            (0.0, case.lambdas(0.0, rng.random_range(0.05..0.9)).1)
        };
        let alg1 = case.solve(&tight(l1, l2)).unwrap();
        let reference = case.proximal(&tight_proximal(l1, l2));
        let (a, r) = (alg1.final_objective(), reference.final_objective());
        assert!(
            relative_gap(a, r) < 1e-6,
            "seed {seed} (l1 {l1}, l2 {l2}): algorithm1 {a} vs proximal {r}"
        );
        assert!(case.residual(&alg1.w, l1, l2, 0.0) < 1e-5);
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 20,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn algorithm1_matches_independent_proximal_solver(
        seed in 0u64..1_000_000,
        d in 2usize..=30,
        n in 2usize..=20,
        classes in 1usize..=4,
        modalities in 1usize..=4,
        f1 in 0.0f64..0.9,
        f2 in 0.01f64..1.1,
    ) {
        let case = Case::random(seed, d, n, classes, modalities);
        let (l1, l2) = case.lambdas(f1, f2);
        let alg1 = case.solve(&tight(l1, l2)).unwrap();
        let reference = case.proximal(&tight_proximal(l1, l2));
        let (a, r) = (alg1.final_objective(), reference.final_objective());
        prop_assert!(
            relative_gap(a, r) < 1e-6,
            "algorithm1 {} vs proximal {} (proximal converged {}, {} steps)",
            a, r, reference.converged, reference.iterations
        );
    }
}

/// Run with `cargo test --lib solve::sral -- --ignored --nocapture`: one solve at the service's
/// size (n = 1000 samples, or SRAL_TIMING_N, d = 4756 features in four modalities, c = 4
/// classes).
#[test]
#[ignore]
fn timing_n1000_d4756() {
    let n = std::env::var("SRAL_TIMING_N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1000);
    let case = Case::random(99, 4756, n, 4, 1);
    let lens = vec![3780, 472, 384, 120];
    let refs = case.refs();
    let l2max = sral_lambda2_max(&refs, &lens, &case.labels, 4, 0.0).unwrap();
    let p = params(1.0, 0.1 * l2max);
    let start = std::time::Instant::now();
    let sol = solve_sral(&refs, &lens, &case.labels, 4, &p).unwrap();
    let elapsed = start.elapsed();
    println!(
        "n {n} d 4756 c 4: {:.2} s, {} iterations ({:.3} s per linear solve), converged {}, weights {:?}",
        elapsed.as_secs_f64(),
        sol.iterations,
        elapsed.as_secs_f64() / (sol.iterations as f64 + 1.0),
        sol.converged,
        sol.modality_weights()
    );
}
