//! A projection learned from a map's own frames: the leading principal directions of its centred
//! segments, for the compact first stage (`ProjectionBasis::Principal` in [`super::compact`]).
//!
//! Why: a random projection to k dimensions spreads its error evenly over every direction, about
//! `|q - m| |x - m| / sqrt(k)` for each estimate, and on hard conditions that noise is larger
//! than the right place's lead. A map's segments do not fill their thousands of dimensions
//! evenly. Projected onto the k directions they vary most in, the estimate of `<q - m, x - m>`
//! loses only what the stored segments have outside those directions, which is the least any k
//! orthonormal directions can lose on them. The directions come ordered by variance, so every
//! prefix of the projection is the best projection of its own length, which is what the coarse
//! prefix scan reads.
//!
//! The fit is randomized subspace iteration on a sample of the segments: a Gaussian start,
//! [`POWER_STEPS`] products with `X^T X` (each followed by a thin QR), then an eigendecomposition
//! of the small `l x l` matrix `(XQ)^T (XQ)` to rotate and order the directions. It never forms
//! the `d x d` covariance.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par, Side};

use super::compact::SplitMix64;
use super::kernels::dot;

/// Products with `X^T X` after the random start: each costs two passes over the sample, and with
/// the oversampled width two reach the exact leading directions within the tests' 1e-3 (the
/// optimality tests below) and the recall docs/eval measured.
pub(crate) const POWER_STEPS: usize = 2;

/// Extra directions carried through the iteration beyond the ones kept, so the last kept ones
/// converge as well as the first.
const OVERSAMPLE: usize = 16;

/// Why a basis could not be fitted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PrincipalError {
    /// The sample's shape does not match the stated dimensions.
    #[error("a sample of {values} values is not a whole number of {in_dim}-long segments")]
    Shape {
        /// Values given.
        values: usize,
        /// Segment length.
        in_dim: usize,
    },
    /// A sample value is NaN or infinite.
    #[error("the sample holds a non-finite value")]
    NonFinite,
    /// The small eigendecomposition did not converge.
    #[error("the eigendecomposition of the projected sample failed")]
    Eigen,
}

/// `out_dim` orthonormal directions of `in_dim` values, by decreasing variance of the sample they
/// were fitted on; directions the sample does not span are zero rows (they add nothing to an
/// estimate).
#[derive(Clone, Debug)]
pub(crate) struct PrincipalBasis {
    in_dim: usize,
    out_dim: usize,
    /// Row-major `out_dim x in_dim`.
    rows: Vec<f32>,
}

impl PrincipalBasis {
    /// Fits the `out_dim` leading principal directions (uncentred: the caller centres) of the
    /// rows of `sample`, `in_dim` values each, row-major. `seed` fixes the random start, so the
    /// same sample always gives the same basis.
    pub(crate) fn fit(
        sample: &[f32],
        in_dim: usize,
        out_dim: usize,
        seed: u64,
    ) -> Result<Self, PrincipalError> {
        Self::fit_with_steps(sample, in_dim, out_dim, seed, POWER_STEPS)
    }

    pub(crate) fn fit_with_steps(
        sample: &[f32],
        in_dim: usize,
        out_dim: usize,
        seed: u64,
        power_steps: usize,
    ) -> Result<Self, PrincipalError> {
        if in_dim == 0 || sample.len() % in_dim != 0 {
            return Err(PrincipalError::Shape {
                values: sample.len(),
                in_dim,
            });
        }
        if sample.iter().any(|v| !v.is_finite()) {
            return Err(PrincipalError::NonFinite);
        }
        let n = sample.len() / in_dim;
        let mut basis = PrincipalBasis {
            in_dim,
            out_dim,
            rows: vec![0.0; out_dim * in_dim],
        };
        let width = (out_dim + OVERSAMPLE).min(n).min(in_dim);
        if width == 0 {
            return Ok(basis);
        }
        let x = MatRef::from_row_major_slice(sample, n, in_dim);
        let mut rng = SplitMix64::new(seed);
        let mut q = Mat::<f32>::from_fn(in_dim, width, |_, _| rng.normal());
        let mut xq = Mat::<f32>::zeros(n, width);
        let product = |out: &mut Mat<f32>, a: MatRef<'_, f32>, b: MatRef<'_, f32>| {
            matmul(out.as_mut(), Accum::Replace, a, b, 1.0, Par::rayon(0));
        };
        for _ in 0..=power_steps {
            // q <- orth(X^T X q): one more step of the power iteration on the sample's scatter.
            product(&mut xq, x, q.as_ref());
            let mut y = Mat::<f32>::zeros(in_dim, width);
            product(&mut y, x.transpose(), xq.as_ref());
            q = y.qr().compute_thin_Q();
        }
        product(&mut xq, x, q.as_ref());
        let xq = Mat::<f64>::from_fn(n, width, |r, c| f64::from(xq[(r, c)]));
        let mut small = Mat::<f64>::zeros(width, width);
        matmul(
            small.as_mut(),
            Accum::Replace,
            xq.transpose(),
            xq.as_ref(),
            1.0,
            Par::rayon(0),
        );
        let eigen = small
            .self_adjoint_eigen(Side::Lower)
            .map_err(|_| PrincipalError::Eigen)?;
        let values = eigen.S().column_vector();
        let largest = values[width - 1].max(0.0);
        // Eigenvalues come in increasing order: the kept directions are the last ones, reversed;
        // those the sample does not span (numerically zero) stay zero rows.
        let kept: Vec<usize> = (0..width)
            .rev()
            .filter(|&k| largest > 0.0 && values[k] > largest * 1e-9)
            .take(out_dim)
            .collect();
        let rotation = Mat::<f64>::from_fn(width, kept.len(), |c, j| eigen.U()[(c, kept[j])]);
        let q = Mat::<f64>::from_fn(in_dim, width, |i, c| f64::from(q[(i, c)]));
        let mut directions = Mat::<f64>::zeros(in_dim, kept.len());
        matmul(
            directions.as_mut(),
            Accum::Replace,
            q.as_ref(),
            rotation.as_ref(),
            1.0,
            Par::rayon(0),
        );
        for row in 0..kept.len() {
            let out = &mut basis.rows[row * in_dim..(row + 1) * in_dim];
            for (i, o) in out.iter_mut().enumerate() {
                *o = directions[(i, row)] as f32;
            }
        }
        Ok(basis)
    }

    pub(crate) fn in_dim(&self) -> usize {
        self.in_dim
    }

    pub(crate) fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// Direction `k`.
    #[cfg(test)]
    pub(crate) fn direction(&self, k: usize) -> &[f32] {
        &self.rows[k * self.in_dim..(k + 1) * self.in_dim]
    }

    /// `out[k] = <direction k, x>` for one segment (a query's: the cost is `out_dim` dot products).
    pub(crate) fn apply(&self, x: &[f32], out: &mut [f32]) {
        for (o, direction) in out.iter_mut().zip(self.rows.chunks_exact(self.in_dim)) {
            *o = dot(direction, &x[..self.in_dim]);
        }
    }

    /// [`Self::apply`] for the `in_dim`-long rows of `xs` into the `out_dim`-long rows of `out`,
    /// as one matrix product (on this thread: callers split the work across threads).
    pub(crate) fn apply_rows(&self, xs: &[f32], out: &mut [f32]) {
        let n = xs.len() / self.in_dim;
        let x = MatRef::from_row_major_slice(&xs[..n * self.in_dim], n, self.in_dim);
        let basis = MatRef::from_row_major_slice(&self.rows, self.out_dim, self.in_dim);
        let mut product = Mat::<f32>::zeros(n, self.out_dim);
        matmul(
            product.as_mut(),
            Accum::Replace,
            x,
            basis.transpose(),
            1.0,
            Par::Seq,
        );
        for (r, row) in out.chunks_exact_mut(self.out_dim).take(n).enumerate() {
            for (c, o) in row.iter_mut().enumerate() {
                *o = product[(r, c)];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// `n` rows of `d` values with a decaying spectrum: `rank` strong directions (variance
    /// falling as 1/k) plus small isotropic noise.
    fn low_rank_sample(n: usize, d: usize, rank: usize, noise: f32, seed: u64) -> Vec<f32> {
        let mut rng = SplitMix64::new(seed);
        let directions: Vec<Vec<f32>> = (0..rank)
            .map(|_| (0..d).map(|_| rng.normal()).collect())
            .collect();
        let mut out = vec![0.0f32; n * d];
        for row in out.chunks_exact_mut(d) {
            for (k, direction) in directions.iter().enumerate() {
                let w = rng.normal() / ((k + 1) as f32).sqrt();
                for (o, v) in row.iter_mut().zip(direction) {
                    *o += w * v;
                }
            }
            for o in row.iter_mut() {
                *o += noise * rng.normal();
            }
        }
        out
    }

    /// The sample's variance along each direction of a basis: its mean squared projection.
    fn variances(basis: &PrincipalBasis, sample: &[f32]) -> Vec<f64> {
        let n = sample.len() / basis.in_dim();
        (0..basis.out_dim())
            .map(|k| {
                sample
                    .chunks_exact(basis.in_dim())
                    .map(|x| f64::from(dot(basis.direction(k), x)).powi(2))
                    .sum::<f64>()
                    / n as f64
            })
            .collect()
    }

    /// The sample's variance captured by a basis: sum over directions of mean squared projection.
    fn captured(basis: &PrincipalBasis, sample: &[f32]) -> f64 {
        let n = sample.len() / basis.in_dim();
        let mut out = vec![0.0f32; basis.out_dim()];
        sample
            .chunks_exact(basis.in_dim())
            .map(|x| {
                basis.apply(x, &mut out);
                out.iter()
                    .map(|&v| f64::from(v) * f64::from(v))
                    .sum::<f64>()
            })
            .sum::<f64>()
            / n as f64
    }

    /// The independent solver: every eigenvalue of the sample's `n x n` Gram matrix, in f64,
    /// largest first, divided by n (the variances along the principal directions).
    fn exact_variances(sample: &[f32], d: usize) -> Vec<f64> {
        let n = sample.len() / d;
        let gram = Mat::<f64>::from_fn(n, n, |i, j| {
            (0..d)
                .map(|c| f64::from(sample[i * d + c]) * f64::from(sample[j * d + c]))
                .sum()
        });
        let values = gram.self_adjoint_eigenvalues(Side::Lower).unwrap();
        let mut v: Vec<f64> = values.iter().map(|&x| x.max(0.0) / n as f64).collect();
        v.sort_by(|a, b| b.total_cmp(a));
        v
    }

    #[test]
    fn the_directions_are_orthonormal_and_ordered() {
        let (n, d, k) = (120, 80, 24);
        let sample = low_rank_sample(n, d, 30, 0.01, 1);
        let basis = PrincipalBasis::fit(&sample, d, k, 7).unwrap();
        for a in 0..k {
            for b in 0..k {
                let g = dot(basis.direction(a), basis.direction(b));
                let want = if a == b { 1.0 } else { 0.0 };
                assert!((g - want).abs() < 1e-4, "<u{a}, u{b}> = {g}");
            }
        }
        let v = variances(&basis, &sample);
        assert!(v.windows(2).all(|w| w[0] >= w[1]), "{v:?}");
    }

    #[test]
    fn it_captures_the_variance_of_the_exact_leading_directions() {
        // The optimality check: no k orthonormal directions capture more of the sample's variance
        // than its k leading eigenvalues, and the fit reaches that sum.
        let (n, d, k) = (200, 150, 20);
        let sample = low_rank_sample(n, d, 40, 0.02, 2);
        let basis = PrincipalBasis::fit(&sample, d, k, 3).unwrap();
        let best: f64 = exact_variances(&sample, d)[..k].iter().sum();
        let got = captured(&basis, &sample);
        assert!(got <= best * (1.0 + 1e-5), "{got} > the optimum {best}");
        assert!(got >= best * (1.0 - 1e-3), "{got} < the optimum {best}");
        for (a, b) in variances(&basis, &sample)
            .iter()
            .zip(exact_variances(&sample, d))
        {
            assert!((a - b).abs() <= 1e-3 * b.max(1e-9), "{a} against {b}");
        }
    }

    #[test]
    fn more_power_steps_never_capture_less() {
        // The monotone objective: each step of the subspace iteration keeps or raises the
        // variance the basis captures (the start is the same for every run, fixed by the seed).
        let (n, d, k) = (160, 120, 16);
        let sample = low_rank_sample(n, d, 60, 0.05, 4);
        let mut last = 0.0f64;
        for steps in 0..5 {
            let basis = PrincipalBasis::fit_with_steps(&sample, d, k, 11, steps).unwrap();
            let got = captured(&basis, &sample);
            assert!(got >= last * (1.0 - 1e-6), "{steps} steps: {got} < {last}");
            last = got;
        }
    }

    #[test]
    fn a_sample_smaller_than_the_basis_is_spanned_exactly() {
        // Fewer segments than directions: the basis spans the sample (every segment is projected
        // without loss) and the directions the sample does not reach are zero rows.
        let (n, d, k) = (10, 40, 16);
        let sample = low_rank_sample(n, d, 40, 0.0, 5);
        let basis = PrincipalBasis::fit(&sample, d, k, 1).unwrap();
        let mut out = vec![0.0f32; k];
        for x in sample.chunks_exact(d) {
            basis.apply(x, &mut out);
            let kept: f32 = out.iter().map(|v| v * v).sum();
            let whole = dot(x, x);
            assert!((kept - whole).abs() <= 1e-3 * whole, "{kept} of {whole}");
        }
        for k in n..k {
            assert!(basis.direction(k).iter().all(|&v| v == 0.0), "row {k}");
        }
    }

    #[test]
    fn the_batch_product_equals_one_segment_at_a_time() {
        let (n, d, k) = (50, 64, 12);
        let sample = low_rank_sample(n, d, 20, 0.01, 6);
        let basis = PrincipalBasis::fit(&sample, d, k, 2).unwrap();
        let mut batch = vec![0.0f32; n * k];
        basis.apply_rows(&sample, &mut batch);
        let mut one = vec![0.0f32; k];
        for (x, want) in sample.chunks_exact(d).zip(batch.chunks_exact(k)) {
            basis.apply(x, &mut one);
            for (a, b) in one.iter().zip(want) {
                assert!((a - b).abs() < 1e-4, "{a} against {b}");
            }
        }
    }

    #[test]
    fn bad_input_gives_typed_errors_or_an_empty_basis() {
        assert_eq!(
            PrincipalBasis::fit(&[1.0; 7], 3, 2, 0).unwrap_err(),
            PrincipalError::Shape {
                values: 7,
                in_dim: 3
            }
        );
        assert!(PrincipalBasis::fit(&[1.0; 6], 0, 2, 0).is_err());
        assert_eq!(
            PrincipalBasis::fit(&[1.0, f32::NAN, 0.0], 3, 2, 0).unwrap_err(),
            PrincipalError::NonFinite
        );
        let empty = PrincipalBasis::fit(&[], 3, 2, 0).unwrap();
        assert!(empty.rows.iter().all(|&v| v == 0.0));
        let zeros = PrincipalBasis::fit(&[0.0; 12], 3, 2, 0).unwrap();
        assert!(zeros.rows.iter().all(|&v| v == 0.0));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(16))]
        #[test]
        fn agrees_with_the_gram_eigendecomposition(
            n in 8usize..60,
            d in 8usize..50,
            k in 1usize..12,
            rank in 1usize..30,
            seed in 0u64..1000,
        ) {
            let sample = low_rank_sample(n, d, rank, 0.01, seed);
            let basis = PrincipalBasis::fit(&sample, d, k, seed ^ 0x55).unwrap();
            let exact = exact_variances(&sample, d);
            let best: f64 = exact[..k.min(exact.len())].iter().sum();
            let got = captured(&basis, &sample);
            prop_assert!(got <= best * (1.0 + 1e-4) + 1e-9, "{} > {}", got, best);
            prop_assert!(got >= best * (1.0 - 1e-3) - 1e-9, "{} < {}", got, best);
        }
    }
}
