use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::*;

/// s unit columns of length d; every third column (after the first) is a near-duplicate of an
/// earlier one, so that some rows of W should vanish.
fn random_columns(seed: u64, d: usize, s: usize, duplicate_noise: f32) -> Vec<Vec<f32>> {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut columns: Vec<Vec<f32>> = Vec::with_capacity(s);
    for i in 0..s {
        let mut column: Vec<f32> = if i > 0 && i % 3 == 0 {
            let source = rng.random_range(0..i);
            columns[source]
                .iter()
                .map(|&v| v + duplicate_noise * rng.random_range(-1.0..1.0f32))
                .collect()
        } else {
            (0..d).map(|_| rng.random_range(-1.0..1.0f32)).collect()
        };
        let n = column.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        column.iter_mut().for_each(|v| *v /= n);
        columns.push(column);
    }
    columns
}

fn refs(columns: &[Vec<f32>]) -> Vec<&[f32]> {
    columns.iter().map(|c| c.as_slice()).collect()
}

/// 2 max_i ||g_i||: the smallest lambda for which W = 0 is optimal.
fn lambda_max(gram: &[f64], s: usize) -> f64 {
    (0..s)
        .map(|i| {
            gram[i * s..(i + 1) * s]
                .iter()
                .map(|v| v * v)
                .sum::<f64>()
                .sqrt()
        })
        .fold(0.0, f64::max)
        * 2.0
}

fn params(lambda: f64, method: LorsMethod) -> LorsParams {
    LorsParams {
        lambda,
        method,
        ..LorsParams::default()
    }
}

fn relative_gap(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1e-12)
}

fn tight_fista(gram: &[f64], s: usize, lambda: f64) -> LorsSolution {
    solve_lors_fista(gram, s, lambda, 200_000, 1e-13).expect("fista")
}

#[test]
fn single_scene_matches_closed_form() {
    // s = 1: g (w - 1)^2 + lambda |w| is minimised by w = max(0, 1 - lambda / (2 g)).
    let g = 0.8;
    for &lambda in &[0.0, 0.1, 1.0, 1.5, 5.0] {
        for method in [LorsMethod::Fast, LorsMethod::Algorithm1] {
            let sol = solve_lors_gram(&[g], 1, &params(lambda, method)).unwrap();
            let expected = if lambda == 0.0 {
                1.0
            } else {
                (1.0 - lambda / (2.0 * g)).max(0.0)
            };
            // Algorithm 1 stops on the objective, which is flat (quadratic) at the optimum, so
            // its W is only close; its objective must still be the optimal one.
            let w_tol = if method == LorsMethod::Fast {
                1e-12
            } else {
                1e-3
            };
            assert!(
                (sol.w[0][0] - expected).abs() < w_tol,
                "{method} lambda {lambda}: {} vs {expected}",
                sol.w[0][0]
            );
            let best = g * (expected - 1.0) * (expected - 1.0) + lambda * expected.abs();
            assert!(relative_gap(sol.final_objective(), best) < 1e-7);
            assert_eq!(sol.select_templates(0.5).unwrap(), vec![0]);
        }
    }
}

#[test]
fn identical_scenes_match_closed_form_and_fast_keeps_one() {
    // X = [x x x] with unit x: the optimum concentrates on one row w = t 1^T,
    // t = max(0, 1 - lambda / (2 sqrt 3)), objective 3 (1 - t)^2 + lambda t sqrt 3.
    let s = 3;
    let gram = vec![1.0; s * s];
    let lambda = 0.9;
    let t = (1.0 - lambda / (2.0 * 3f64.sqrt())).max(0.0);
    let expected = 3.0 * (1.0 - t) * (1.0 - t) + lambda * t * 3f64.sqrt();
    let fast = solve_lors_gram(&gram, s, &params(lambda, LorsMethod::Fast)).unwrap();
    assert!(fast.converged);
    assert!(relative_gap(fast.final_objective(), expected) < 1e-12);
    assert_eq!(fast.select_templates(0.99).unwrap().len(), 1);
    let alg1 = solve_lors_gram(&gram, s, &params(lambda, LorsMethod::Algorithm1)).unwrap();
    assert!(relative_gap(alg1.final_objective(), expected) < 1e-6);
}

#[test]
fn lambda_zero_returns_identity_and_keeps_every_scene() {
    let columns = random_columns(1, 8, 12, 0.0);
    for method in [LorsMethod::Fast, LorsMethod::Algorithm1] {
        let sol = solve_lors(&refs(&columns), &params(0.0, method)).unwrap();
        for (i, row) in sol.w.iter().enumerate() {
            for (j, &v) in row.iter().enumerate() {
                assert_eq!(v, if i == j { 1.0 } else { 0.0 });
            }
        }
        assert_eq!(sol.final_objective(), 0.0);
        let mut kept = sol.select_templates(0.3).unwrap();
        kept.sort_unstable();
        assert_eq!(kept, (0..12).collect::<Vec<_>>());
    }
}

#[test]
fn lambda_above_threshold_gives_exact_zero_and_keeps_most_central_scene() {
    let columns = random_columns(2, 50, 6, 0.1);
    let gram = gram_from_columns(&refs(&columns)).unwrap();
    let s = 6;
    let lambda = lambda_max(&gram, s) * 1.01;
    let sol = solve_lors_gram(&gram, s, &params(lambda, LorsMethod::Fast)).unwrap();
    assert!(sol.w.iter().flatten().all(|&v| v == 0.0));
    assert!(sol.rho.iter().all(|&r| r == 0.0));
    let sums = sol.gram_row_sums.clone();
    let best = (0..s).max_by(|&a, &b| sums[a].total_cmp(&sums[b])).unwrap();
    assert_eq!(sol.select_templates(0.5).unwrap(), vec![best]);
    assert_eq!(
        select_templates(&sol.rho, 0.5),
        Err(LorsError::ZeroRepresentativeness)
    );
    // Just below the threshold at least one row survives.
    let below = solve_lors_gram(&gram, s, &params(lambda * 0.9, LorsMethod::Fast)).unwrap();
    assert!(below.rho.iter().any(|&r| r > 0.0));
}

#[test]
fn invalid_inputs_are_typed_errors() {
    let p = LorsParams::default();
    assert_eq!(solve_lors(&[], &p), Err(LorsError::Empty));
    let empty: &[f32] = &[];
    assert_eq!(solve_lors(&[empty], &p), Err(LorsError::EmptyFeatures));
    let a = [1.0f32, 2.0];
    let b = [1.0f32];
    assert!(matches!(
        solve_lors(&[&a, &b], &p),
        Err(LorsError::Mismatched { index: 1, .. })
    ));
    let nan = [1.0f32, f32::NAN];
    assert!(matches!(
        solve_lors(&[&a, &nan], &p),
        Err(LorsError::NonFinite { index: 1, .. })
    ));
    let inf = [f32::INFINITY, 0.0];
    assert!(matches!(
        solve_lors(&[&inf, &a], &p),
        Err(LorsError::NonFinite { index: 0, .. })
    ));
    for lambda in [-1.0, f64::NAN, f64::INFINITY] {
        assert!(matches!(
            solve_lors(&[&a], &params(lambda, LorsMethod::Fast)),
            Err(LorsError::InvalidLambda(_))
        ));
    }
    assert!(matches!(
        solve_lors_gram(&[1.0, 2.0, 3.0], 2, &p),
        Err(LorsError::Mismatched { .. })
    ));
    assert!(matches!(
        solve_lors_gram(&[1.0, 0.5, 0.0, 1.0], 2, &p),
        Err(LorsError::NotGram(_))
    ));
    assert!(matches!(
        solve_lors_gram(&[-1.0], 1, &p),
        Err(LorsError::NotGram(_))
    ));
    let zero_iter = LorsParams { max_iter: 0, ..p };
    assert!(matches!(
        solve_lors(&[&a], &zero_iter),
        Err(LorsError::InvalidParam {
            name: "max_iter",
            ..
        })
    ));
    for gamma in [0.0, -0.1, 1.5, f64::NAN] {
        assert!(matches!(
            select_templates(&[1.0, 2.0], gamma),
            Err(LorsError::InvalidGamma(_))
        ));
    }
    assert!(matches!(
        select_templates(&[1.0, -2.0], 0.5),
        Err(LorsError::InvalidRho { index: 1, .. })
    ));
    assert_eq!(select_templates(&[], 0.5), Err(LorsError::Empty));
}

#[test]
fn selection_is_fewest_top_rho_covering_gamma_of_total() {
    let rho = [0.1, 0.5, 0.0, 0.3, 0.1];
    // total 1.0; sorted: 1 (0.5), 3 (0.3), 0 (0.1), 4 (0.1), 2 (0.0)
    assert_eq!(select_templates(&rho, 0.5).unwrap(), vec![1]);
    assert_eq!(select_templates(&rho, 0.51).unwrap(), vec![1, 3]);
    assert_eq!(select_templates(&rho, 0.8).unwrap(), vec![1, 3]);
    assert_eq!(select_templates(&rho, 0.85).unwrap(), vec![1, 3, 0]);
    // gamma = 1 keeps every scene with rho > 0, never the zero one.
    assert_eq!(select_templates(&rho, 1.0).unwrap(), vec![1, 3, 0, 4]);
    // Equal rho: lower index first.
    assert_eq!(select_templates(&[1.0, 1.0, 1.0], 0.5).unwrap(), vec![0, 1]);
}

#[test]
fn gram_kernels_agree_with_naive_f64() {
    let columns = random_columns(3, 1500, 7, 0.01);
    let s = columns.len();
    let naive: Vec<f64> = (0..s * s)
        .map(|k| {
            let (i, j) = (k / s, k % s);
            columns[i]
                .iter()
                .zip(&columns[j])
                .map(|(&a, &b)| f64::from(a) * f64::from(b))
                .sum()
        })
        .collect();
    let wide: Vec<Vec<f64>> = columns
        .iter()
        .map(|c| c.iter().map(|&v| f64::from(v)).collect())
        .collect();
    let wide_refs: Vec<&[f64]> = wide.iter().map(|c| c.as_slice()).collect();
    let f64_kernel = gram_from_columns_with(&refs(&columns), GramKernel::F64).unwrap();
    let f32_kernel = gram_from_columns_with(&refs(&columns), GramKernel::F32Blocked).unwrap();
    let from_f64 = gram_from_columns_f64(&wide_refs).unwrap();
    for k in 0..s * s {
        assert!((f64_kernel[k] - naive[k]).abs() < 1e-12, "f64 kernel {k}");
        assert!((from_f64[k] - naive[k]).abs() < 1e-12, "f64 input {k}");
        assert!((f32_kernel[k] - naive[k]).abs() < 1e-5, "f32 kernel {k}");
    }
}

#[test]
fn algorithm1_objective_never_increases() {
    for seed in 0..40u64 {
        let mut rng = StdRng::seed_from_u64(1000 + seed);
        let s = rng.random_range(1..=20);
        let d = rng.random_range(1..=40);
        let columns = random_columns(seed, d, s, 0.05);
        let gram = gram_from_columns(&refs(&columns)).unwrap();
        let lambda = lambda_max(&gram, s) * rng.random_range(0.02..1.1);
        let p = LorsParams {
            lambda,
            method: LorsMethod::Algorithm1,
            max_iter: 300,
            tol: 0.0,
            ..LorsParams::default()
        };
        let sol = solve_lors_gram(&gram, s, &p).unwrap();
        assert!(sol.objective.len() >= 2);
        for (t, pair) in sol.objective.windows(2).enumerate() {
            assert!(
                pair[1] <= pair[0] + 1e-10 * pair[0].abs().max(1e-12),
                "seed {seed}: objective rose at step {t}: {} -> {}",
                pair[0],
                pair[1]
            );
        }
    }
}

#[test]
fn fast_satisfies_optimality_conditions() {
    for seed in 0..60u64 {
        let mut rng = StdRng::seed_from_u64(2000 + seed);
        let s = rng.random_range(1..=40);
        let d = rng.random_range(1..=80);
        let columns = random_columns(seed, d, s, 0.02);
        let gram = gram_from_columns(&refs(&columns)).unwrap();
        let lambda = lambda_max(&gram, s) * rng.random_range(0.005..1.05);
        let sol = solve_lors_gram(&gram, s, &params(lambda, LorsMethod::Fast)).unwrap();
        let residual = optimality_residual(&gram, s, &sol.w, lambda, 0.0).unwrap();
        assert!(
            sol.converged && residual <= 1e-9,
            "seed {seed} (d {d}, s {s}): converged {} residual {residual:e}",
            sol.converged
        );
    }
}

#[test]
fn a_stop_check_cancels_between_iterations_and_a_silent_one_changes_nothing() {
    use std::cell::Cell;
    let columns = random_columns(11, 30, 24, 0.01);
    let gram = gram_from_columns(&refs(&columns)).unwrap();
    let lambda = 0.3 * lambda_max(&gram, 24);
    for method in [LorsMethod::Fast, LorsMethod::Algorithm1] {
        let p = params(lambda, method);
        let plain = solve_lors_gram(&gram, 24, &p).unwrap();
        let calls = Cell::new(0usize);
        let counting = || {
            calls.set(calls.get() + 1);
            false
        };
        let polled = solve_lors_gram_until(&gram, 24, &p, &counting).unwrap();
        assert_eq!(polled, plain, "{method}: polling must not change the solve");
        assert!(
            calls.get() >= plain.iterations,
            "{method}: polled every iteration"
        );
        // Stop at the third poll: the solve gives up instead of returning a partial W.
        let seen = Cell::new(0usize);
        let third = || {
            seen.set(seen.get() + 1);
            seen.get() >= 3
        };
        let stopped = solve_lors_gram_until(&gram, 24, &p, &third);
        assert_eq!(stopped, Err(LorsError::Cancelled), "{method}");
        assert_eq!(seen.get(), 3, "{method}: no work after the stop");
        let cols = refs(&columns);
        assert_eq!(
            solve_lors_until(&cols, &p, &|| true),
            Err(LorsError::Cancelled)
        );
    }
}

#[test]
fn exact_duplicates_get_zero_rows_at_the_optimum() {
    // Scenes 5 and 6 repeat scenes 1 and 2 exactly; the optimum is then not unique and Fast must
    // return the split that keeps the first copy only, at the optimal objective.
    let mut columns = random_columns(7, 200, 5, 0.05);
    columns.push(columns[1].clone());
    columns.push(columns[2].clone());
    let s = columns.len();
    let gram = gram_from_columns(&refs(&columns)).unwrap();
    let lambda = lambda_max(&gram, s) * 0.2;
    let fast = solve_lors_gram(&gram, s, &params(lambda, LorsMethod::Fast)).unwrap();
    assert_eq!(fast.rho[5], 0.0);
    assert_eq!(fast.rho[6], 0.0);
    assert!(fast.rho[1] > 0.0 && fast.rho[2] > 0.0);
    assert!(optimality_residual(&gram, s, &fast.w, lambda, 0.0).unwrap() < 1e-9);
    let reference = tight_fista(&gram, s, lambda);
    assert!(relative_gap(fast.final_objective(), reference.final_objective()) < 1e-9);
}

#[test]
fn optimality_residual_detects_a_non_optimal_w() {
    let columns = random_columns(4, 30, 8, 0.05);
    let gram = gram_from_columns(&refs(&columns)).unwrap();
    let lambda = lambda_max(&gram, 8) * 0.3;
    let sol = solve_lors_gram(&gram, 8, &params(lambda, LorsMethod::Fast)).unwrap();
    let mut perturbed = sol.w.clone();
    perturbed[0][1] += 1e-3;
    let at_optimum = optimality_residual(&gram, 8, &sol.w, lambda, 0.0).unwrap();
    let off = optimality_residual(&gram, 8, &perturbed, lambda, 0.0).unwrap();
    assert!(
        off > 1e-5 && off > 1e3 * at_optimum,
        "{off:e} vs {at_optimum:e}"
    );
    // A row at zero whose gradient exceeds lambda violates its condition.
    let zero = vec![vec![0.0; 8]; 8];
    assert!(optimality_residual(&gram, 8, &zero, lambda, 0.0).unwrap() > 0.1);
}

#[test]
fn algorithm1_reaches_the_fast_optimum() {
    for seed in 0..12u64 {
        let mut rng = StdRng::seed_from_u64(3000 + seed);
        let s = rng.random_range(2..=15);
        let d = rng.random_range(s..=60);
        let columns = random_columns(seed, d, s, 0.05);
        let gram = gram_from_columns(&refs(&columns)).unwrap();
        let lambda = lambda_max(&gram, s) * rng.random_range(0.05..0.9);
        let fast = solve_lors_gram(&gram, s, &params(lambda, LorsMethod::Fast)).unwrap();
        let p = LorsParams {
            lambda,
            method: LorsMethod::Algorithm1,
            max_iter: 20_000,
            tol: 1e-15,
            eps: 1e-12,
        };
        let alg1 = solve_lors_gram(&gram, s, &p).unwrap();
        let (f, a) = (fast.final_objective(), alg1.final_objective());
        assert!(
            f <= a * (1.0 + 1e-12),
            "seed {seed}: fast {f} above algorithm1 {a}"
        );
        assert!(
            relative_gap(f, a) < 1e-6,
            "seed {seed}: fast {f} algorithm1 {a}"
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 32,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn fast_matches_independent_fista(
        seed in 0u64..1_000_000,
        d in 1usize..=60,
        s in 1usize..=30,
        fraction in 0.01f64..1.2,
    ) {
        let columns = random_columns(seed, d, s, 0.03);
        let gram = gram_from_columns(&refs(&columns)).unwrap();
        let lambda = lambda_max(&gram, s) * fraction;
        let fast = solve_lors_gram(&gram, s, &params(lambda, LorsMethod::Fast)).unwrap();
        let reference = tight_fista(&gram, s, lambda);
        let (f, r) = (fast.final_objective(), reference.final_objective());
        prop_assert!(f <= r * (1.0 + 1e-9) + 1e-12, "fast {} above fista {}", f, r);
        prop_assert!(relative_gap(f, r) < 1e-6, "fast {} vs fista {} (fista converged {})", f, r, reference.converged);
    }
}

#[test]
fn rank_deficient_cases_found_by_proptest_match_fista() {
    // d < s makes G singular and phi flat along many directions; undamped Newton stalled here.
    for (seed, d, s, fraction) in [
        (4741u64, 2usize, 4usize, 0.01f64),
        (122, 2, 23, 0.8248485715468212),
    ] {
        let columns = random_columns(seed, d, s, 0.03);
        let gram = gram_from_columns(&refs(&columns)).unwrap();
        let lambda = lambda_max(&gram, s) * fraction;
        let fast = solve_lors_gram(&gram, s, &params(lambda, LorsMethod::Fast)).unwrap();
        let reference = tight_fista(&gram, s, lambda);
        let (f, r) = (fast.final_objective(), reference.final_objective());
        assert!(
            f <= r * (1.0 + 1e-9) + 1e-12,
            "seed {seed}: fast {f} above fista {r}"
        );
        assert!(
            relative_gap(f, r) < 1e-6,
            "seed {seed}: fast {f} vs fista {r}"
        );
    }
}

#[test]
fn fast_stops_when_g_dwarfs_lambda() {
    // Unnormalised features (column norms near 64) with lambda 1: 1 - ||v_k||^2 cancels to
    // rounding noise above the gradient tolerance. Newton used to run to max_iter there, each
    // step changing phi only at rounding level (4096 x 5 took 2000 iterations, 20 ms).
    let mut rng = StdRng::seed_from_u64(7);
    let (d, s) = (4096, 5);
    // |N(0, 1)| by Box-Muller.
    let mut half_normal = || {
        let (u, v): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random_range(0.0..1.0));
        ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()).abs() as f32
    };
    let columns: Vec<Vec<f32>> = (0..s)
        .map(|_| (0..d).map(|_| half_normal()).collect())
        .collect();
    let fast = solve_lors(&refs(&columns), &params(1.0, LorsMethod::Fast)).unwrap();
    let alg1 = solve_lors(&refs(&columns), &params(1.0, LorsMethod::Algorithm1)).unwrap();
    assert!(fast.converged);
    assert!(fast.iterations < 50, "{} iterations", fast.iterations);
    assert!(
        relative_gap(fast.final_objective(), alg1.final_objective()) < 1e-12,
        "fast {} against algorithm 1 {}",
        fast.final_objective(),
        alg1.final_objective()
    );
}
