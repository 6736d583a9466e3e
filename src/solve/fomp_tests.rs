use faer::prelude::Solve;
use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::*;

/// A random problem: a random layout (m modalities of d_j features per view, a views), n samples
/// with entries in [-1, 1] and random labels below c.
struct Case {
    columns: Vec<Vec<f32>>,
    layout: FompLayout,
    labels: Vec<usize>,
    classes: usize,
}

impl Case {
    fn with_layout(seed: u64, layout: FompLayout, n: usize, classes: usize) -> Case {
        let mut rng = StdRng::seed_from_u64(seed);
        let p = layout.p();
        let columns = (0..n)
            .map(|_| (0..p).map(|_| rng.random_range(-1.0..1.0f32)).collect())
            .collect();
        let labels = (0..n).map(|_| rng.random_range(0..classes)).collect();
        Case {
            columns,
            layout,
            labels,
            classes,
        }
    }

    /// m in 1..=3 modalities, a in 1..=max_views views, d_j in 1..=max_len.
    fn random(seed: u64, max_views: usize, max_len: usize, n: usize, classes: usize) -> Case {
        let mut rng = StdRng::seed_from_u64(seed ^ 0x5eed);
        let lens: Vec<usize> = (0..rng.random_range(1..=3))
            .map(|_| rng.random_range(1..=max_len))
            .collect();
        let views = rng.random_range(1..=max_views);
        Case::with_layout(seed, FompLayout::new(&lens, views).unwrap(), n, classes)
    }

    fn p(&self) -> usize {
        self.layout.p()
    }

    fn refs(&self) -> Vec<&[f32]> {
        self.columns.iter().map(|c| c.as_slice()).collect()
    }

    fn problem(&self) -> FompProblem {
        FompProblem::new(&self.refs(), &self.layout, &self.labels, self.classes).unwrap()
    }

    fn solve(&self, params: &FompParams) -> FompSolution {
        solve_fomp(
            &self.refs(),
            &self.layout,
            &self.labels,
            self.classes,
            params,
        )
        .unwrap()
    }

    fn admm(&self, params: &FompParams) -> FompSolution {
        solve_fomp_admm(
            &self.refs(),
            &self.layout,
            &self.labels,
            self.classes,
            params,
        )
        .unwrap()
    }

    fn objective(&self, w: &[f64], l1: f64, l2: f64) -> f64 {
        fomp_objective(
            &self.refs(),
            &self.layout,
            &self.labels,
            self.classes,
            w,
            l1,
            l2,
        )
        .unwrap()
    }

    fn residual(&self, w: &[f64], l1: f64, l2: f64, zero_tol: f64) -> f64 {
        fomp_optimality_residual(
            &self.refs(),
            &self.layout,
            &self.labels,
            self.classes,
            w,
            l1,
            l2,
            zero_tol,
        )
        .unwrap()
    }

    /// lambda1 = f1 * the largest row norm of 2 X Y (the gradient at W = 0), lambda2 = f2 * the
    /// largest modality block norm of 2 X Y.
    fn lambdas(&self, f1: f64, f2: f64) -> (f64, f64) {
        let p = self.problem();
        let row_max = (0..self.p())
            .map(|r| 2.0 * p.base.xy.row(r).norm_l2())
            .fold(0.0, f64::max);
        (f1 * row_max, f2 * p.base.lambda2_max(0.0))
    }
}

fn params(lambda1: f64, lambda2: f64) -> FompParams {
    FompParams {
        lambda1,
        lambda2,
        ..FompParams::default()
    }
}

fn tight(lambda1: f64, lambda2: f64) -> FompParams {
    FompParams {
        lambda1,
        lambda2,
        max_iter: 5_000,
        tol: 1e-14,
        eps: 1e-12,
    }
}

fn tight_admm(lambda1: f64, lambda2: f64) -> FompParams {
    FompParams {
        lambda1,
        lambda2,
        max_iter: 50_000,
        tol: 1e-8,
        eps: 1e-12,
    }
}

fn relative_gap(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1e-12)
}

/// The largest group norm of a flat W: the scale for "zero" groups.
fn largest_group_norm(case: &Case, w: &[f64]) -> f64 {
    let problem = case.problem();
    let w = problem.checked_w(w).unwrap();
    problem
        .group_norms(w.as_ref())
        .into_iter()
        .fold(0.0, f64::max)
}

#[test]
fn cone_levels_and_heights() {
    let cone = FompCone::new(18).unwrap();
    assert_eq!(cone.level_sizes(), vec![18, 18, 18, 18, 18, 1]);
    assert_eq!(cone.height(), 5);
    let heights: Vec<f64> = (0..6).map(|l| cone.normalised_height(l)).collect();
    for (h, expected) in heights.iter().zip([0.0, 0.2, 0.4, 0.6, 0.8, 1.0]) {
        assert!((h - expected).abs() < 1e-15, "{heights:?}");
    }
    // Level 2: four views from every start, wrapping; the children are the two halves.
    let level2 = &cone.levels()[2];
    assert_eq!(level2[0].views, 0..4);
    assert_eq!(level2[0].children, vec![0, 2]);
    assert_eq!(level2[16].views, 16..20);
    assert_eq!(level2[16].children, vec![16, 0]);
    assert_eq!(cone.levels()[1][16].views, 16..18);
    assert_eq!(cone.levels()[1][0].views, 0..2);
    // Below the root every view lies in exactly 2^l nodes of level l: no view is special.
    for (level, nodes) in cone.levels().iter().enumerate().take(5) {
        for view in 0..18 {
            let covering = nodes
                .iter()
                .filter(|n| n.views.clone().any(|v| v % 18 == view))
                .count();
            assert_eq!(covering, 1 << level, "level {level} view {view}");
        }
    }
    let root = &cone.levels()[5][0];
    assert_eq!(root.views, 0..18);
    assert_eq!(root.children, (0..18).collect::<Vec<_>>());
    // a = 2: two leaves under the root; a = 1: the cone is the single leaf.
    assert_eq!(FompCone::new(2).unwrap().level_sizes(), vec![2, 1]);
    let leaf = FompCone::new(1).unwrap();
    assert_eq!(leaf.level_sizes(), vec![1]);
    assert_eq!(leaf.height(), 0);
    assert_eq!(leaf.normalised_height(0), 0.0);
    assert!(leaf.levels()[0][0].children.is_empty());
    assert_eq!(FompCone::new(0), Err(FompError::NoViews));
}

#[test]
fn the_cone_norm_does_not_change_when_the_views_turn() {
    let mut rng = StdRng::seed_from_u64(9);
    for (lens, views) in [(vec![2, 1], 18), (vec![3], 5), (vec![1, 2], 8)] {
        let layout = FompLayout::new(&lens, views).unwrap();
        let w = Mat::from_fn(layout.p(), 2, |_, _| rng.random_range(-1.0..1.0));
        let (cone, _) = cone_and_modality_norms(&lens, views, &w);
        for turn in 1..views {
            // Row r of view i moves to view (i + turn) % a.
            let mut turned = Mat::<f64>::zeros(layout.p(), 2);
            for (j, &len) in lens.iter().enumerate() {
                for i in 0..views {
                    let from = layout.block_rows(j, i);
                    let to = layout.block_rows(j, (i + turn) % views);
                    for (a, b) in from.zip(to) {
                        for c in 0..2 {
                            turned[(b, c)] = w[(a, c)];
                        }
                    }
                }
                let _ = len;
            }
            let (turned_cone, _) = cone_and_modality_norms(&lens, views, &turned);
            assert!(
                relative_gap(turned_cone, cone) < 1e-12,
                "{lens:?} {views} turn {turn}"
            );
        }
    }
}

#[test]
fn layout_rows_are_modality_major() {
    let layout = FompLayout::new(&[3, 2], 4).unwrap();
    assert_eq!(layout.p(), 20);
    assert_eq!(layout.modality_rows(0), 0..12);
    assert_eq!(layout.modality_rows(1), 12..20);
    assert_eq!(layout.block_rows(0, 2), 6..9);
    assert_eq!(layout.block_rows(1, 3), 18..20);
    assert_eq!(layout.view_rows(1..3), vec![3..9, 14..18]);
    // The layout round-trips through serde and is validated when read back.
    let text = serde_json::to_string(&layout).unwrap();
    assert_eq!(serde_json::from_str::<FompLayout>(&text).unwrap(), layout);
    assert!(serde_json::from_str::<FompLayout>(r#"{"modality_lens":[3],"views":0}"#).is_err());
}

/// ||W||_C and ||W||_M computed node by node from their definitions, with the rows of a view
/// worked out here, for comparison with the grouped penalty.
fn cone_and_modality_norms(lens: &[usize], views: usize, w: &Mat<f64>) -> (f64, f64) {
    let c = w.ncols();
    let offsets: Vec<usize> = (0..lens.len())
        .map(|j| views * lens[..j].iter().sum::<usize>())
        .collect();
    // Views first..end modulo the view count.
    let rows_of = |first: usize, end: usize| -> Vec<usize> {
        let mut rows = Vec::new();
        for (j, &len) in lens.iter().enumerate() {
            for view in (first..end).map(|v| v % views) {
                rows.extend(offsets[j] + view * len..offsets[j] + (view + 1) * len);
            }
        }
        rows
    };
    let frobenius = |rows: &[usize]| {
        rows.iter()
            .map(|&r| (0..c).map(|j| w[(r, j)] * w[(r, j)]).sum::<f64>())
            .sum::<f64>()
            .sqrt()
    };
    let cone = FompCone::new(views).unwrap();
    let mut cone_norm = 0.0;
    for leaf in &cone.levels()[0] {
        for r in rows_of(leaf.views.start, leaf.views.end) {
            cone_norm += frobenius(&[r]);
        }
    }
    for (level, nodes) in cone.levels().iter().enumerate().skip(1) {
        let h = level as f64 / cone.height() as f64;
        // Every view is covered by `own_cover` nodes of the level and `child_cover` children.
        let below = &cone.levels()[level - 1];
        let own_cover = nodes.iter().map(|n| n.views.len()).sum::<usize>() as f64 / views as f64;
        let child_cover = nodes
            .iter()
            .flat_map(|n| n.children.iter().map(|&k| below[k].views.len()))
            .sum::<usize>() as f64
            / views as f64;
        for node in nodes {
            let own = frobenius(&rows_of(node.views.start, node.views.end));
            let children: f64 = node
                .children
                .iter()
                .map(|&k| {
                    let child = &below[k];
                    frobenius(&rows_of(child.views.start, child.views.end))
                })
                .sum();
            cone_norm += (1.0 - h) * own / own_cover + h * children / child_cover;
        }
    }
    let modality_norm = lens
        .iter()
        .enumerate()
        .map(|(j, &len)| {
            let rows: Vec<usize> = (offsets[j]..offsets[j] + views * len).collect();
            frobenius(&rows)
        })
        .sum();
    (cone_norm, modality_norm)
}

#[test]
fn grouped_penalty_matches_node_weights() {
    let mut rng = StdRng::seed_from_u64(5);
    for (lens, views) in [
        (vec![1], 1),
        (vec![2, 1], 1),
        (vec![1], 2),
        (vec![3, 1, 2], 5),
        (vec![2, 2], 18),
        (vec![1, 4], 7),
    ] {
        let layout = FompLayout::new(&lens, views).unwrap();
        let w = Mat::from_fn(layout.p(), 3, |_, _| rng.random_range(-1.0..1.0));
        let (cone, modality) = cone_and_modality_norms(&lens, views, &w);
        let groups = fomp_row_groups(&layout);
        let grouped = |l1: f64, l2: f64| -> f64 {
            groups
                .iter()
                .map(|g| g.weight(l1, l2) * g.norm(w.as_ref()))
                .sum()
        };
        assert!(
            relative_gap(grouped(1.0, 0.0), cone) < 1e-13,
            "{lens:?} {views}"
        );
        assert!(relative_gap(grouped(0.0, 1.0), modality) < 1e-13);
        // Merged groups are distinct and all coefficients positive.
        for (k, g) in groups.iter().enumerate() {
            assert!(g.coef > 0.0);
            assert!(groups[..k]
                .iter()
                .all(|h| h.rows != g.rows || h.penalty != g.penalty));
        }
        // And through the public objective: data term plus both penalties.
        let case = Case::with_layout(1, layout, 6, 3);
        let flat: Vec<f64> = (0..case.p())
            .flat_map(|r| (0..3).map(move |j| (r, j)))
            .map(|(r, j)| w[(r, j)])
            .collect();
        let problem = case.problem();
        let data = problem.base.residual_matrix(w.as_ref()).squared_norm_l2();
        let expected = data + 0.3 * cone + 0.7 * modality;
        assert!(relative_gap(case.objective(&flat, 0.3, 0.7), expected) < 1e-13);
    }
}

#[test]
fn algorithm1_objective_never_increases() {
    for seed in 0..20u64 {
        let mut rng = StdRng::seed_from_u64(100 + seed);
        // Alternate wide (p > n, dual system) and tall (p <= n, primal system) problems.
        let n = if seed % 2 == 0 {
            rng.random_range(3..=10)
        } else {
            rng.random_range(40..=60)
        };
        let case = Case::random(seed, 6, 4, n, rng.random_range(1..=4));
        let (l1, l2) = case.lambdas(rng.random_range(0.0..0.4), rng.random_range(0.0..0.4));
        let p = FompParams {
            max_iter: 200,
            tol: 0.0,
            ..params(l1, l2)
        };
        let sol = case.solve(&p);
        for (t, pair) in sol.objective.windows(2).enumerate() {
            assert!(
                pair[1] <= pair[0] + 1e-12 * pair[0].abs(),
                "seed {seed} (p {}, n {n}): objective rose at step {t}: {} -> {}",
                case.p(),
                pair[0],
                pair[1]
            );
        }
        assert!(sol.objective.len() >= 2 || sol.w.iter().all(|&v| v == 0.0));
    }
}

#[test]
fn algorithm1_is_optimal_along_random_directions() {
    // J(W) <= J(W + t Delta) (up to rounding) for random directions and small steps, and the
    // stationarity residual on the support (groups above a relative zero threshold) is small.
    for seed in 0..12u64 {
        let mut rng = StdRng::seed_from_u64(200 + seed);
        let n = if seed % 2 == 0 { 8 } else { 50 };
        let case = Case::random(seed, 6, 3, n, 3);
        let (l1, l2) = case.lambdas(rng.random_range(0.02..0.3), rng.random_range(0.02..0.3));
        let sol = case.solve(&tight(l1, l2));
        let best = sol.final_objective();
        assert!(relative_gap(best, case.objective(&sol.w, l1, l2)) < 1e-14);
        let scale = sol.w.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(scale > 0.0, "seed {seed}: W = 0");
        for _ in 0..30 {
            let delta: Vec<f64> = (0..sol.w.len())
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let delta_norm = delta.iter().map(|v| v * v).sum::<f64>().sqrt();
            for t in [1e-2, 1e-3, 1e-4] {
                let moved: Vec<f64> = sol
                    .w
                    .iter()
                    .zip(&delta)
                    .map(|(w, d)| w + t * scale * d / delta_norm)
                    .collect();
                let value = case.objective(&moved, l1, l2);
                assert!(
                    value >= best - 1e-12 * best,
                    "seed {seed}, t {t}: J {best} -> {value}"
                );
            }
        }
        let zero_tol = 1e-7 * largest_group_norm(&case, &sol.w);
        let residual = case.residual(&sol.w, l1, l2, zero_tol);
        assert!(
            residual <= 1e-5,
            "seed {seed} (p {}, n {n}): residual {residual:e}, {} iterations, converged {}",
            case.p(),
            sol.iterations,
            sol.converged
        );
    }
}

#[test]
fn optimality_residual_detects_a_non_optimal_w() {
    let case = Case::with_layout(7, FompLayout::new(&[3, 2], 4).unwrap(), 12, 3);
    let (l1, l2) = case.lambdas(0.1, 0.1);
    let sol = case.solve(&tight(l1, l2));
    let zero_tol = 1e-7 * largest_group_norm(&case, &sol.w);
    let at_optimum = case.residual(&sol.w, l1, l2, zero_tol);
    let mut perturbed = sol.w.clone();
    let largest = (0..perturbed.len())
        .max_by(|&a, &b| perturbed[a].abs().total_cmp(&perturbed[b].abs()))
        .unwrap();
    perturbed[largest] *= 1.01;
    let off = case.residual(&perturbed, l1, l2, zero_tol);
    assert!(
        off > 1e-4 && off > 1e3 * at_optimum,
        "{off:e} vs {at_optimum:e}"
    );
    // W = 0 violates the zero conditions here (the solution is not zero).
    let zero = vec![0.0; sol.w.len()];
    assert!(case.residual(&zero, l1, l2, 0.0) > 0.05);
}

#[test]
fn dual_and_primal_systems_agree() {
    for (seed, n) in [(1u64, 8usize), (2, 40), (3, 20)] {
        let case = Case::with_layout(seed, FompLayout::new(&[2, 3], 4).unwrap(), n, 3);
        let problem = case.problem();
        let (l1, l2) = case.lambdas(0.1, 0.1);
        let primal = solve_with(&problem, &tight(l1, l2), System::Primal).unwrap();
        let dual = solve_with(&problem, &tight(l1, l2), System::Dual).unwrap();
        assert!(
            relative_gap(primal.final_objective(), dual.final_objective()) < 1e-9,
            "seed {seed}: {} vs {}",
            primal.final_objective(),
            dual.final_objective()
        );
        let scale = primal.w.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        for (a, b) in primal.w.iter().zip(&dual.w) {
            assert!((a - b).abs() <= 1e-5 * scale, "seed {seed}: {a} vs {b}");
        }
    }
}

#[test]
fn no_penalty_gives_minimum_norm_least_squares() {
    let case = Case::with_layout(13, FompLayout::new(&[4, 2], 5).unwrap(), 10, 3);
    let sol = case.solve(&params(0.0, 0.0));
    assert!(sol.converged && sol.iterations == 0);
    // p = 30 > n = 10: X^T W = Y is solvable, and the fit is (near) exact.
    assert!(sol.final_objective() < 1e-10, "{}", sol.final_objective());
    let problem = case.problem();
    let xtx = problem.base.x.transpose() * &problem.base.x;
    let a = xtx.partial_piv_lu().solve(problem.base.y.as_ref());
    let min_norm = &problem.base.x * &a;
    for r in 0..30 {
        for j in 0..3 {
            assert!((sol.w[r * 3 + j] - min_norm[(r, j)]).abs() < 1e-6);
        }
    }
}

#[test]
fn huge_lambdas_give_zero_and_vanished_weights() {
    let case = Case::with_layout(15, FompLayout::new(&[2, 2], 3).unwrap(), 10, 3);
    for (l1, l2) in [(1e6, 1e6), (0.0, 1e6), (1e6, 0.0)] {
        let sol = case.solve(&params(l1, l2));
        assert!(sol.w.iter().all(|&v| v == 0.0));
        assert!(sol.converged);
        assert_eq!(sol.view_weights(), vec![0.0; 3]);
        assert_eq!(sol.modality_weights(), vec![0.0; 2]);
        assert_eq!(
            sol.normalised_view_weights(),
            Err(FompError::AllWeightsVanished)
        );
        assert_eq!(
            sol.normalised_modality_weights(),
            Err(FompError::AllWeightsVanished)
        );
    }
}

#[test]
fn weights_are_block_norm_sums() {
    let case = Case::with_layout(16, FompLayout::new(&[2, 3], 4).unwrap(), 30, 3);
    let sol = case.solve(&FompParams::default());
    let c = 3;
    let block = |j: usize, i: usize| {
        let rows = case.layout.block_rows(j, i);
        sol.w[rows.start * c..rows.end * c]
            .iter()
            .map(|v| v * v)
            .sum::<f64>()
    };
    let views = sol.view_weights();
    for (i, &v) in views.iter().enumerate() {
        let expected = block(0, i).sqrt() + block(1, i).sqrt();
        assert!(relative_gap(v, expected) < 1e-12);
    }
    let modalities = sol.modality_weights();
    for (j, &m) in modalities.iter().enumerate() {
        let expected = (0..4).map(|i| block(j, i)).sum::<f64>().sqrt();
        assert!(relative_gap(m, expected) < 1e-12);
    }
    for normalised in [
        sol.normalised_view_weights().unwrap(),
        sol.normalised_modality_weights().unwrap(),
    ] {
        assert!((normalised.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(normalised.iter().all(|&v| v > 0.0));
    }
}

/// Samples of `classes` places seen in `views` views by two modalities (d = 6 and 4 per view):
/// in the views listed in `place_views`, every modality listed in `place_modalities` carries a
/// per-class pattern plus small noise; every other block is pure noise independent of the class.
/// Every block is normalised to unit length, as the service's descriptors are.
fn place_and_noise_samples(
    seed: u64,
    views: usize,
    place_views: &[usize],
    place_modalities: &[usize],
) -> Case {
    let mut rng = StdRng::seed_from_u64(seed);
    let (classes, per_class) = (4, 15);
    let lens = [6usize, 4];
    let layout = FompLayout::new(&lens, views).unwrap();
    let patterns: Vec<Vec<Vec<f32>>> = (0..classes)
        .map(|_| {
            (0..lens.len() * views)
                .map(|b| {
                    (0..lens[b / views])
                        .map(|_| rng.random_range(-1.0..1.0f32))
                        .collect()
                })
                .collect()
        })
        .collect();
    let mut columns = Vec::new();
    let mut labels = Vec::new();
    for k in 0..classes * per_class {
        let label = k % classes;
        let mut column = vec![0.0f32; layout.p()];
        for (j, &len) in lens.iter().enumerate() {
            for i in 0..views {
                let place = place_views.contains(&i) && place_modalities.contains(&j);
                let rows = layout.block_rows(j, i);
                let mut block: Vec<f32> = (0..len)
                    .map(|t| {
                        if place {
                            patterns[label][j * views + i][t]
                                + 0.15 * rng.random_range(-1.0..1.0f32)
                        } else {
                            rng.random_range(-1.0..1.0f32)
                        }
                    })
                    .collect();
                let norm = block.iter().map(|v| v * v).sum::<f32>().sqrt();
                block.iter_mut().for_each(|v| *v /= norm);
                column[rows].copy_from_slice(&block);
            }
        }
        columns.push(column);
        labels.push(label);
    }
    Case {
        columns,
        layout,
        labels,
        classes,
    }
}

#[test]
fn noise_views_and_modalities_get_lower_weights() {
    // Views 0, 1, 4 carry the place in both modalities; views 2, 3, 5 are noise.
    let views_case = place_and_noise_samples(17, 6, &[0, 1, 4], &[0, 1]);
    // Modality 0 carries the place in every view; modality 1 is noise everywhere.
    let modality_case = place_and_noise_samples(18, 6, &[0, 1, 2, 3, 4, 5], &[0]);
    for (l1, l2) in [(0.1, 0.05), (0.5, 0.2), (0.02, 1.0), (1.0, 0.0)] {
        let sol = views_case.solve(&params(l1, l2));
        let w_a = sol.view_weights();
        for noise in [2, 3, 5] {
            for place in [0, 1, 4] {
                assert!(
                    w_a[noise] < w_a[place],
                    "lambdas {l1}, {l2}: view weights {w_a:?}"
                );
            }
        }
        let sol = modality_case.solve(&params(l1, l2));
        let w_m = sol.modality_weights();
        assert!(
            w_m[1] < w_m[0],
            "lambdas {l1}, {l2}: modality weights {w_m:?}"
        );
    }
    // At the defaults the margins are clear, not marginal.
    let w_a = views_case
        .solve(&FompParams::default())
        .normalised_view_weights()
        .unwrap();
    let worst_place = [0, 1, 4].iter().map(|&i| w_a[i]).fold(1.0, f64::min);
    let best_noise = [2, 3, 5].iter().map(|&i| w_a[i]).fold(0.0, f64::max);
    assert!(best_noise < 0.5 * worst_place, "{w_a:?}");
    let w_m = modality_case
        .solve(&FompParams::default())
        .normalised_modality_weights()
        .unwrap();
    assert!(w_m[1] < 0.5 * w_m[0], "{w_m:?}");
}

#[test]
fn invalid_inputs_are_typed_errors() {
    let p = FompParams::default();
    let layout = FompLayout::new(&[1, 2], 1).unwrap();
    let a = [1.0f32, 2.0, 3.0];
    let b = [0.5f32, -1.0, 2.0];
    let ok: Vec<&[f32]> = vec![&a, &b];
    let solve = solve_fomp;
    assert_eq!(
        solve(&[], &layout, &[], 2, &p),
        Err(FompError::Input(SralError::NoSamples))
    );
    let empty: &[f32] = &[];
    assert_eq!(
        solve(&[empty], &layout, &[0], 1, &p),
        Err(FompError::Input(SralError::EmptyFeatures))
    );
    let short = [1.0f32, 2.0];
    assert!(matches!(
        solve(&[&a, &short], &layout, &[0, 1], 2, &p),
        Err(FompError::Input(SralError::Mismatched { index: 1, .. }))
    ));
    // The layout covers 2 * 3 = 6 features, the samples have 3.
    let wide = FompLayout::new(&[1, 2], 2).unwrap();
    assert_eq!(
        solve(&ok, &wide, &[0, 1], 2, &p),
        Err(FompError::LayoutSum { sum: 6, p: 3 })
    );
    assert_eq!(FompLayout::new(&[3], 0), Err(FompError::NoViews));
    assert_eq!(
        FompLayout::new(&[2, 0, 1], 3),
        Err(FompError::EmptyModality { index: 1 })
    );
    assert_eq!(FompLayout::new(&[], 3), Err(FompError::NoModalities));
    assert_eq!(
        FompLayout::new(&[usize::MAX / 2, 2], 2),
        Err(FompError::LayoutTooLarge)
    );
    assert_eq!(
        solve(&ok, &layout, &[0, 2], 2, &p),
        Err(FompError::Input(SralError::LabelOutOfRange {
            sample: 1,
            label: 2,
            classes: 2
        }))
    );
    assert!(matches!(
        solve(&ok, &layout, &[0], 2, &p),
        Err(FompError::Input(SralError::Mismatched { .. }))
    ));
    assert_eq!(
        solve(&ok, &layout, &[0, 0], 0, &p),
        Err(FompError::Input(SralError::NoClasses))
    );
    let nan = [1.0f32, f32::NAN, 0.0];
    assert_eq!(
        solve(&[&a, &nan], &layout, &[0, 1], 2, &p),
        Err(FompError::Input(SralError::NonFinite {
            column: 1,
            index: 1
        }))
    );
    let inf = [0.0f32, 0.0, f32::INFINITY];
    assert_eq!(
        solve(&[&inf, &a], &layout, &[0, 1], 2, &p),
        Err(FompError::Input(SralError::NonFinite {
            column: 0,
            index: 2
        }))
    );
    for value in [-1.0, -1e-300, f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        for (bad, name) in [
            (params(value, 0.1), "lambda1"),
            (params(0.1, value), "lambda2"),
        ] {
            for result in [
                solve(&ok, &layout, &[0, 1], 2, &bad),
                solve_fomp_admm(&ok, &layout, &[0, 1], 2, &bad),
            ] {
                assert!(
                    matches!(result, Err(FompError::Input(SralError::InvalidLambda { name: n, .. })) if n == name),
                    "{name} = {value}: {result:?}"
                );
            }
        }
        assert!(matches!(
            fomp_objective(&ok, &layout, &[0, 1], 2, &[0.0; 6], value, 0.1),
            Err(FompError::Input(SralError::InvalidLambda { .. }))
        ));
    }
    for bad in [
        FompParams { max_iter: 0, ..p },
        FompParams { tol: -1.0, ..p },
        FompParams { eps: 0.0, ..p },
        FompParams { eps: f64::NAN, ..p },
    ] {
        assert!(matches!(
            solve(&ok, &layout, &[0, 1], 2, &bad),
            Err(FompError::Input(SralError::InvalidParam { .. }))
        ));
    }
    assert!(matches!(
        fomp_objective(&ok, &layout, &[0, 1], 2, &[0.0; 5], 0.1, 0.1),
        Err(FompError::Input(SralError::Mismatched { .. }))
    ));
    let mut w = [0.0; 6];
    w[4] = f64::NAN;
    assert_eq!(
        fomp_optimality_residual(&ok, &layout, &[0, 1], 2, &w, 0.1, 0.1, 0.0),
        Err(FompError::Input(SralError::NonFiniteWeight { index: 4 }))
    );
}

#[test]
fn single_penalty_problems_match_admm() {
    // The proptest draws both lambdas at once; here each penalty is used alone.
    for seed in 0..6u64 {
        let mut rng = StdRng::seed_from_u64(300 + seed);
        let n = if seed % 2 == 0 { 8 } else { 30 };
        let case = Case::random(seed, 5, 3, n, 3);
        let f = rng.random_range(0.05..0.5);
        let (l1, l2) = if seed < 3 {
            (case.lambdas(f, 0.0).0, 0.0)
        } else {
            (0.0, case.lambdas(0.0, f).1)
        };
        let alg1 = case.solve(&tight(l1, l2));
        let reference = case.admm(&tight_admm(l1, l2));
        let (a, r) = (alg1.final_objective(), reference.final_objective());
        assert!(
            relative_gap(a, r) < 1e-6,
            "seed {seed} (l1 {l1}, l2 {l2}): algorithm1 {a} vs ADMM {r} ({} steps, converged {})",
            reference.iterations,
            reference.converged
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 12,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn algorithm1_matches_independent_admm_solver(
        seed in 0u64..1_000_000,
        n in 3usize..=25,
        classes in 1usize..=4,
        f1 in 0.0f64..0.3,
        f2 in 0.0f64..0.3,
    ) {
        let case = Case::random(seed, 6, 3, n, classes);
        let (l1, l2) = case.lambdas(f1, f2);
        let alg1 = case.solve(&tight(l1, l2));
        let reference = case.admm(&tight_admm(l1, l2));
        let (a, r) = (alg1.final_objective(), reference.final_objective());
        prop_assert!(
            relative_gap(a, r) < 1e-6,
            "algorithm1 {} vs ADMM {} (ADMM converged {}, {} steps)",
            a, r, reference.converged, reference.iterations
        );
        let (wa, wr) = (alg1.view_weights(), reference.view_weights());
        // Relative to the largest weight. At an optimum W = 0 both are only nearly zero (Algorithm
        // 1's groups decay geometrically, ADMM's W approaches its exactly sparse Z to within the
        // stopping tolerance), hence the absolute floor, far below the O(1) weights otherwise
        // (1e-6 was too tight: weights of 0.001 near such an optimum differed by 2.1e-6, seed
        // 436132).
        let scale = wa.iter().chain(&wr).fold(0.0_f64, |m, v| m.max(*v));
        for (x, y) in wa.iter().zip(&wr) {
            prop_assert!(
                (x - y).abs() <= 1e-3 * scale + 1e-5,
                "view weights {:?} vs {:?}", wa, wr
            );
        }
    }
}

#[test]
fn views_at_the_end_of_the_numbering_are_weighted_like_the_others() {
    // Every view carries the place alike. With a = 18 (not a power of two) a cone tiled by pairs
    // would treat views 16 and 17 differently; averaged over problems, their weights must match
    // the other views'.
    let (mut end, mut rest) = (0.0, 0.0);
    let all: Vec<usize> = (0..18).collect();
    for seed in 0..4 {
        let case = place_and_noise_samples(40 + seed, 18, &all, &[0, 1]);
        let w = case
            .solve(&FompParams::default())
            .normalised_view_weights()
            .unwrap();
        end += (w[16] + w[17]) / 2.0;
        rest += w[..16].iter().sum::<f64>() / 16.0;
    }
    let ratio = end / rest;
    assert!((0.85..1.15).contains(&ratio), "end / rest = {ratio}");
}
