//! Spherical k-means: `k` unit centroids that maximise the sum, over the points, of each point's
//! best inner product with a centroid. It trains the inverted lists of the coarse scan
//! (`recognize::inverted`), where points are directions and scores are inner products.
//!
//! Lloyd's iteration for that objective: assign every point to its best centroid, then move every
//! centroid to the normalised sum of its points (the unit vector with the largest summed inner
//! product with them). Neither step can lower the objective, so the trace never falls; a centroid
//! that loses all its points stays where it was.

use rayon::prelude::*;

/// The centroids, each point's centroid, and the objective after every assignment.
#[derive(Debug, Clone, PartialEq)]
pub struct SphericalKMeans {
    pub dim: usize,
    /// `k x dim`, row-major, unit norm (or zero for a centroid that never held a point).
    pub centroids: Vec<f32>,
    pub assignment: Vec<u32>,
    /// Sum over points of the inner product with their centroid, after each assignment step.
    pub objective: Vec<f64>,
}

impl SphericalKMeans {
    pub fn k(&self) -> usize {
        self.centroids.len() / self.dim.max(1)
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KMeansError {
    #[error("k-means needs at least one point and one centroid")]
    Empty,
    #[error("{len} values are not a whole number of {dim}-dimensional points")]
    Shape { len: usize, dim: usize },
    #[error("a point is not finite")]
    NonFinite,
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    // Eight independent sums, so the compiler keeps them in vector lanes.
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f32>() + tail
}

/// The best centroid of `point` (ties: the lower index) and its inner product.
pub fn nearest(point: &[f32], centroids: &[f32], dim: usize) -> (u32, f32) {
    let mut best = (0u32, f32::NEG_INFINITY);
    for (j, c) in (0u32..).zip(centroids.chunks_exact(dim)) {
        let score = dot(point, c);
        if score > best.1 {
            best = (j, score);
        }
    }
    best
}

fn normalise(v: &mut [f32]) {
    let norm = v.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
    if norm > 0.0 {
        v.iter_mut()
            .for_each(|x| *x = (f64::from(*x) / norm) as f32);
    }
}

fn check(points: &[f32], dim: usize) -> Result<usize, KMeansError> {
    if dim == 0 || points.is_empty() {
        return Err(KMeansError::Empty);
    }
    if points.len() % dim != 0 {
        return Err(KMeansError::Shape {
            len: points.len(),
            dim,
        });
    }
    if points.iter().any(|v| !v.is_finite()) {
        return Err(KMeansError::NonFinite);
    }
    Ok(points.len() / dim)
}

/// Spherical k-means of `points` (`n x dim`, row-major; normalised here) from `k` distinct points
/// drawn with `seed` (fewer if there are fewer points), for at most `iterations` rounds.
pub fn spherical_kmeans(
    points: &[f32],
    dim: usize,
    k: usize,
    iterations: usize,
    seed: u64,
) -> Result<SphericalKMeans, KMeansError> {
    use rand::SeedableRng;
    let n = check(points, dim)?;
    if k == 0 {
        return Err(KMeansError::Empty);
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut picked = rand::seq::index::sample(&mut rng, n, k.min(n)).into_vec();
    picked.sort_unstable();
    let init: Vec<f32> = picked
        .iter()
        .flat_map(|&i| points[i * dim..(i + 1) * dim].iter().copied())
        .collect();
    spherical_kmeans_from(points, dim, init, iterations)
}

/// [`spherical_kmeans`] from given initial centroids (`k x dim`; normalised here).
pub fn spherical_kmeans_from(
    points: &[f32],
    dim: usize,
    mut centroids: Vec<f32>,
    iterations: usize,
) -> Result<SphericalKMeans, KMeansError> {
    check(points, dim)?;
    check(&centroids, dim)?;
    let mut unit = points.to_vec();
    unit.par_chunks_mut(dim).for_each(normalise);
    centroids.chunks_mut(dim).for_each(normalise);
    let k = centroids.len() / dim;
    let mut assignment: Vec<u32> = Vec::new();
    let mut objective = Vec::new();
    for round in 0..iterations.max(1) {
        let scored: Vec<(u32, f32)> = unit
            .par_chunks(dim)
            .map(|p| nearest(p, &centroids, dim))
            .collect();
        let changed = round == 0 || scored.iter().zip(&assignment).any(|(s, &a)| s.0 != a);
        assignment = scored.iter().map(|s| s.0).collect();
        objective.push(scored.iter().map(|s| f64::from(s.1)).sum());
        if !changed || round + 1 == iterations.max(1) {
            break;
        }
        let mut sums = vec![0.0f64; k * dim];
        for (p, &a) in unit.chunks_exact(dim).zip(&assignment) {
            let sum = &mut sums[a as usize * dim..(a as usize + 1) * dim];
            for (s, x) in sum.iter_mut().zip(p) {
                *s += f64::from(*x);
            }
        }
        for (c, sum) in centroids.chunks_mut(dim).zip(sums.chunks(dim)) {
            let norm = sum.iter().map(|s| s * s).sum::<f64>().sqrt();
            if norm > 0.0 {
                for (x, s) in c.iter_mut().zip(sum) {
                    *x = (s / norm) as f32;
                }
            }
        }
    }
    Ok(SphericalKMeans {
        dim,
        centroids,
        assignment,
        objective,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use faer::linalg::matmul::matmul;
    use faer::{Accum, Mat, Par};
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};

    /// Points around `clusters` random directions, with noise.
    fn clustered(seed: u64, clusters: usize, per: usize, dim: usize, noise: f32) -> Vec<f32> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let centres: Vec<Vec<f32>> = (0..clusters)
            .map(|_| (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect();
        let mut points = Vec::new();
        for i in 0..clusters * per {
            let c = &centres[i % clusters];
            points.extend(c.iter().map(|x| x + noise * rng.random_range(-1.0f32..1.0)));
        }
        points
    }

    /// Lloyd's iteration written another way: the whole n x k score matrix by faer's matmul in
    /// f64, argmax per row, centroids as explicit means.
    fn lloyd_by_matmul(
        points: &[f32],
        dim: usize,
        init: &[f32],
        rounds: usize,
    ) -> (Vec<u32>, Vec<f64>) {
        let n = points.len() / dim;
        let k = init.len() / dim;
        let unit = |v: &[f32]| {
            let norm = v.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
            v.iter()
                .map(|x| {
                    if norm > 0.0 {
                        f64::from(*x) / norm
                    } else {
                        0.0
                    }
                })
                .collect::<Vec<f64>>()
        };
        let x = Mat::<f64>::from_fn(n, dim, |i, j| unit(&points[i * dim..(i + 1) * dim])[j]);
        let mut c = Mat::<f64>::from_fn(k, dim, |i, j| unit(&init[i * dim..(i + 1) * dim])[j]);
        let mut assignment = vec![0u32; n];
        for round in 0..rounds {
            let mut scores = Mat::<f64>::zeros(n, k);
            matmul(
                scores.as_mut(),
                Accum::Replace,
                x.as_ref(),
                c.transpose(),
                1.0,
                Par::Seq,
            );
            let next: Vec<u32> = (0..n)
                .map(|i| {
                    let mut best = 0;
                    for j in 1..k {
                        if scores[(i, j)] > scores[(i, best)] {
                            best = j;
                        }
                    }
                    best as u32
                })
                .collect();
            let stop = round > 0 && next == assignment;
            assignment = next;
            if stop || round + 1 == rounds {
                break;
            }
            for j in 0..k {
                let members: Vec<usize> = (0..n).filter(|&i| assignment[i] == j as u32).collect();
                if members.is_empty() {
                    continue;
                }
                let mean: Vec<f64> = (0..dim)
                    .map(|d| members.iter().map(|&i| x[(i, d)]).sum())
                    .collect();
                let norm = mean.iter().map(|v| v * v).sum::<f64>().sqrt();
                for d in 0..dim {
                    c[(j, d)] = mean[d] / norm;
                }
            }
        }
        let centroids: Vec<f64> = (0..k)
            .flat_map(|j| (0..dim).map(move |d| (j, d)))
            .map(|(j, d)| c[(j, d)])
            .collect();
        (assignment, centroids)
    }

    #[test]
    fn clustered_points_are_found_and_the_result_is_a_fixed_point() -> Result<(), KMeansError> {
        let dim = 16;
        let points = clustered(3, 5, 40, dim, 0.05);
        let fit = spherical_kmeans(&points, dim, 5, 50, 9)?;
        // Optimality of a converged Lloyd iteration: every point sits with its best centroid,
        // and every centroid is the normalised sum of its points.
        for (p, &a) in points.chunks(dim).zip(&fit.assignment) {
            let mut unit = p.to_vec();
            normalise(&mut unit);
            let (best, score) = nearest(&unit, &fit.centroids, dim);
            let own = dot(
                &unit,
                &fit.centroids[a as usize * dim..(a as usize + 1) * dim],
            );
            assert!(best == a || (score - own).abs() < 1e-6);
        }
        for j in 0..fit.k() {
            let mut sum = vec![0.0f32; dim];
            for (p, _) in points
                .chunks(dim)
                .zip(&fit.assignment)
                .filter(|(_, &a)| a as usize == j)
            {
                let mut unit = p.to_vec();
                normalise(&mut unit);
                sum.iter_mut().zip(&unit).for_each(|(s, x)| *s += x);
            }
            normalise(&mut sum);
            let c = &fit.centroids[j * dim..(j + 1) * dim];
            assert!(
                sum.iter().zip(c).all(|(a, b)| (a - b).abs() < 1e-5),
                "centroid {j}"
            );
        }
        // Five well-separated clusters, five centroids: each cluster is one list.
        for cluster in 0..5 {
            let lists: std::collections::HashSet<u32> = (cluster..200)
                .step_by(5)
                .map(|i| fit.assignment[i])
                .collect();
            assert_eq!(lists.len(), 1, "cluster {cluster} split over {lists:?}");
        }
        Ok(())
    }

    #[test]
    fn bad_input_is_a_typed_error_and_k_above_n_keeps_n() {
        assert_eq!(spherical_kmeans(&[], 4, 2, 5, 0), Err(KMeansError::Empty));
        assert_eq!(
            spherical_kmeans(&[1.0; 8], 4, 0, 5, 0),
            Err(KMeansError::Empty)
        );
        assert_eq!(
            spherical_kmeans(&[1.0; 7], 4, 2, 5, 0),
            Err(KMeansError::Shape { len: 7, dim: 4 })
        );
        assert_eq!(
            spherical_kmeans(&[1.0, f32::NAN, 0.0, 0.0], 4, 1, 5, 0),
            Err(KMeansError::NonFinite)
        );
        let three = [1.0, 0.0, 0.0, 1.0, -1.0, 0.0];
        let fit = spherical_kmeans(&three, 2, 10, 5, 0).expect("a fit");
        assert_eq!(fit.k(), 3);
        let mut lists = fit.assignment.clone();
        lists.sort_unstable();
        assert_eq!(lists, vec![0, 1, 2]);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]

        /// The objective never falls, and the result equals the matmul implementation's from the
        /// same start (assignment exactly, centroids within float rounding).
        #[test]
        fn the_objective_never_falls_and_matches_an_independent_lloyd(seed in 0u64..10_000, k in 2usize..8) {
            let dim = 12;
            let points = clustered(seed, k + 1, 15, dim, 0.4);
            let n = points.len() / dim;
            let init: Vec<f32> = (0..k).flat_map(|j| points[(j * n / k) * dim..(j * n / k + 1) * dim].to_vec()).collect();
            let fit = spherical_kmeans_from(&points, dim, init.clone(), 30).expect("a fit");
            for pair in fit.objective.windows(2) {
                prop_assert!(pair[1] >= pair[0] - 1e-4 * pair[0].abs().max(1.0), "{:?}", fit.objective);
            }
            let (assignment, centroids) = lloyd_by_matmul(&points, dim, &init, 30);
            prop_assert_eq!(&fit.assignment, &assignment);
            for (a, b) in fit.centroids.iter().zip(&centroids) {
                prop_assert!((f64::from(*a) - b).abs() < 1e-4, "{a} vs {b}");
            }
        }
    }
}
