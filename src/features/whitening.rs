//! PCA whitening with shrinkage, fitted on a map's own frame descriptors and applied to its
//! templates and queries alike.
//!
//! Why: with several conditions per place, the strongest directions of a map's descriptors are
//! the condition changes shared by every place (all foggy frames lose gradient energy the same
//! way), and a raw cosine is dominated by them. Whitening divides each principal direction by its
//! spread, so that the directions that tell places apart count as much as those that tell
//! conditions apart. Shrinkage towards the isotropic covariance keeps the weak directions, where
//! noise lives, from being blown up.
//!
//! The covariance model is the top `r` principal directions plus an isotropic remainder
//! (`Sigma = U diag(l) U^T + t (I - U U^T)`, probabilistic PCA's form), shrunk towards
//! `c I` with `c` the mean variance: `Sigma' = (1 - beta) Sigma + beta c I`. A frame becomes
//! `Sigma'^(-1/2) (x - mean)`, unit-normalised. It keeps the frame's length, so a whitened map
//! needs no other index layout. beta = 1 is plain mean-centering; beta = 0 with every direction
//! kept is full whitening.
//!
//! The fit works in the span of the frames: with n sample frames of d values (n << d for HOG),
//! the principal directions come from the n x n Gram matrix of the centred frames, never from a
//! d x d covariance.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par, Side};
use serde::{Deserialize, Serialize};

/// Errors of fitting or applying a [`Whitening`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WhiteningError {
    #[error("whitening needs at least 2 frames, got {0}")]
    TooFewFrames(usize),
    #[error("frame {index} has {got} values, the others {expected}")]
    FrameLength {
        index: usize,
        expected: usize,
        got: usize,
    },
    #[error("frame {0} has a value that is not finite")]
    NotFinite(usize),
    #[error("the frames do not vary: nothing to whiten")]
    NoVariance,
    #[error("shrinkage must be in [0, 1], got {0}")]
    Shrinkage(f64),
    #[error("the eigendecomposition of the frames' Gram matrix failed")]
    Eigen,
}

/// A frame of `d` finite values; `index` names it (or its group) in the error.
fn check_frame(index: usize, frame: &[f32], d: usize) -> Result<(), WhiteningError> {
    if frame.len() != d {
        return Err(WhiteningError::FrameLength {
            index,
            expected: d,
            got: frame.len(),
        });
    }
    if frame.iter().any(|v| !v.is_finite()) {
        return Err(WhiteningError::NotFinite(index));
    }
    Ok(())
}

/// How a [`Whitening`] is fitted.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
#[serde(default)]
pub struct WhiteningConfig {
    /// Principal directions whitened one by one (at most the number of sample frames - 1); the
    /// rest of the space is treated as one isotropic remainder.
    pub directions: usize,
    /// beta in [0, 1]: 0 whitens fully, 1 only centres.
    pub shrinkage: f64,
    /// Frames the fit uses at most (evenly spaced over those given): the Gram matrix is n x n and
    /// its eigendecomposition O(n^3).
    pub max_samples: usize,
}

impl Default for WhiteningConfig {
    fn default() -> Self {
        WhiteningConfig {
            directions: 256,
            shrinkage: 0.5,
            max_samples: 1024,
        }
    }
}

/// A fitted whitening: `y = t (x - mean) + sum_k (s_k - t) (u_k . (x - mean)) u_k`, unit-normalised.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Whitening {
    /// The mean frame.
    pub mean: Vec<f32>,
    /// Unit principal directions u_k, row-major (`scales.len()` rows of `mean.len()` values).
    pub directions: Vec<f32>,
    /// s_k = 1 / sqrt(shrunk variance along u_k).
    pub scales: Vec<f32>,
    /// t = 1 / sqrt(shrunk variance of the remainder) (0 when the remainder has none).
    pub remainder_scale: f32,
}

impl Whitening {
    /// Fits on `frames` (all of one length, finite).
    pub fn fit(frames: &[&[f32]], cfg: &WhiteningConfig) -> Result<Whitening, WhiteningError> {
        if !(0.0..=1.0).contains(&cfg.shrinkage) {
            return Err(WhiteningError::Shrinkage(cfg.shrinkage));
        }
        if frames.len() < 2 {
            return Err(WhiteningError::TooFewFrames(frames.len()));
        }
        let d = frames[0].len();
        for (index, f) in frames.iter().enumerate() {
            check_frame(index, f, d)?;
        }
        let n_all = frames.len();
        let n = n_all.min(cfg.max_samples.max(2));
        let sample: Vec<&[f32]> = (0..n).map(|i| frames[i * n_all / n]).collect();

        let mut mean = vec![0.0f64; d];
        for f in &sample {
            for (m, &v) in mean.iter_mut().zip(f.iter()) {
                *m += f64::from(v);
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let centred = Mat::<f64>::from_fn(n, d, |i, j| f64::from(sample[i][j]) - mean[j]);
        Self::from_centred(centred, mean, cfg)
    }

    /// Whitening of the *within-group* scatter: each frame minus the mean of its group (the
    /// frames of one place under its conditions), so the directions discounted are those along
    /// which the same place changes between conditions, never those that tell places apart.
    /// Nothing is subtracted from a frame (the mean is 0). Groups of one frame carry no such
    /// change and are skipped; with none left there is nothing to whiten
    /// ([`WhiteningError::TooFewFrames`]).
    pub fn fit_within(
        groups: &[Vec<&[f32]>],
        cfg: &WhiteningConfig,
    ) -> Result<Whitening, WhiteningError> {
        if !(0.0..=1.0).contains(&cfg.shrinkage) {
            return Err(WhiteningError::Shrinkage(cfg.shrinkage));
        }
        let d = groups.iter().flatten().next().map_or(0, |f| f.len());
        let mut residuals: Vec<Vec<f64>> = Vec::new();
        for (index, group) in groups.iter().enumerate() {
            for f in group {
                check_frame(index, f, d)?;
            }
            if group.len() < 2 {
                continue;
            }
            let mut mean = vec![0.0f64; d];
            for f in group {
                for (m, &v) in mean.iter_mut().zip(f.iter()) {
                    *m += f64::from(v) / group.len() as f64;
                }
            }
            residuals.extend(group.iter().map(|f| {
                f.iter()
                    .zip(&mean)
                    .map(|(&v, m)| f64::from(v) - m)
                    .collect()
            }));
        }
        if residuals.len() < 2 {
            return Err(WhiteningError::TooFewFrames(residuals.len()));
        }
        let n_all = residuals.len();
        let n = n_all.min(cfg.max_samples.max(2));
        let centred = Mat::<f64>::from_fn(n, d, |i, j| residuals[i * n_all / n][j]);
        Self::from_centred(centred, vec![0.0; d], cfg)
    }

    /// The whitening of the scatter of the `n x d` rows `centred` (already centred), subtracting
    /// `mean` from every frame it is applied to.
    fn from_centred(
        centred: Mat<f64>,
        mean: Vec<f64>,
        cfg: &WhiteningConfig,
    ) -> Result<Whitening, WhiteningError> {
        let (n, d) = (centred.nrows(), centred.ncols());
        let mut gram = Mat::<f64>::zeros(n, n);
        matmul(
            gram.as_mut(),
            Accum::Replace,
            centred.as_ref(),
            centred.transpose(),
            1.0,
            Par::rayon(0),
        );
        let total: f64 = (0..n).map(|i| gram[(i, i)]).sum::<f64>() / n as f64;
        if total <= 0.0 || !total.is_finite() {
            return Err(WhiteningError::NoVariance);
        }
        let eigen = gram
            .self_adjoint_eigen(Side::Lower)
            .map_err(|_| WhiteningError::Eigen)?;
        let values = eigen.S().column_vector();
        let vectors = eigen.U();
        let largest = values[n - 1].max(0.0);
        // Eigenvalues come in increasing order; keep the largest that are numerically non-zero.
        let keep: Vec<usize> = (0..n)
            .rev()
            .filter(|&k| values[k] > largest * 1e-10)
            .take(cfg.directions.min(d))
            .collect();
        let r = keep.len();
        let variances: Vec<f64> = keep.iter().map(|&k| values[k] / n as f64).collect();
        let remainder = if d > r {
            ((total - variances.iter().sum::<f64>()) / (d - r) as f64).max(0.0)
        } else {
            0.0
        };
        let average = total / d as f64;
        let beta = cfg.shrinkage;
        let inv_sqrt = |v: f64| {
            let shrunk = (1.0 - beta) * v + beta * average;
            if shrunk > average * 1e-12 {
                (1.0 / shrunk.sqrt()) as f32
            } else {
                0.0
            }
        };
        // u_k = X_c^T v_k / sqrt(lambda_k): unit, because v_k^T X_c X_c^T v_k = lambda_k.
        let mut directions = vec![0.0f32; r * d];
        for (row, &k) in keep.iter().enumerate() {
            let inv = 1.0 / values[k].sqrt();
            let out = &mut directions[row * d..(row + 1) * d];
            for i in 0..n {
                let w = vectors[(i, k)] * inv;
                if w == 0.0 {
                    continue;
                }
                for (o, j) in out.iter_mut().zip(0..d) {
                    *o += (w * centred[(i, j)]) as f32;
                }
            }
        }
        Ok(Whitening {
            mean: mean.iter().map(|&m| m as f32).collect(),
            directions,
            scales: variances.iter().map(|&v| inv_sqrt(v)).collect(),
            remainder_scale: inv_sqrt(remainder),
        })
    }

    /// Length of the frames it applies to.
    pub fn frame_len(&self) -> usize {
        self.mean.len()
    }

    /// `Sigma'^(-1/2) (x - mean)` before normalisation; `None` for a frame of the wrong length.
    fn whiten(&self, frame: &[f32]) -> Option<Vec<f64>> {
        let d = self.mean.len();
        if frame.len() != d {
            return None;
        }
        let centred: Vec<f64> = frame
            .iter()
            .zip(&self.mean)
            .map(|(&x, &m)| f64::from(x) - f64::from(m))
            .collect();
        let t = f64::from(self.remainder_scale);
        let mut out: Vec<f64> = centred.iter().map(|&c| t * c).collect();
        for (u, &s) in self.directions.chunks_exact(d).zip(&self.scales) {
            let p: f64 = u
                .iter()
                .zip(&centred)
                .map(|(&a, &c)| f64::from(a) * c)
                .sum();
            let w = (f64::from(s) - t) * p;
            for (o, &a) in out.iter_mut().zip(u) {
                *o += w * f64::from(a);
            }
        }
        Some(out)
    }

    /// The whitened, unit-normalised frame (zero if nothing is left), or `None` for a frame of
    /// the wrong length.
    pub fn apply(&self, frame: &[f32]) -> Option<Vec<f32>> {
        let y = self.whiten(frame)?;
        let norm = y.iter().map(|v| v * v).sum::<f64>().sqrt();
        let inv = if norm > 0.0 && norm.is_finite() {
            1.0 / norm
        } else {
            0.0
        };
        Some(y.iter().map(|&v| (v * inv) as f32).collect())
    }

    /// [`Whitening::apply`] of many frames at once as two matrix products (what a map-sized
    /// batch needs); `None` if a frame has the wrong length.
    pub fn apply_all(&self, frames: &[&[f32]]) -> Option<Vec<Vec<f32>>> {
        let d = self.mean.len();
        if frames.iter().any(|f| f.len() != d) {
            return None;
        }
        let (m, r) = (frames.len(), self.scales.len());
        let centred = Mat::<f32>::from_fn(m, d, |i, j| frames[i][j] - self.mean[j]);
        let basis = Mat::<f32>::from_fn(r, d, |k, j| self.directions[k * d + j]);
        let mut coords = Mat::<f32>::zeros(m, r);
        matmul(
            coords.as_mut(),
            Accum::Replace,
            centred.as_ref(),
            basis.transpose(),
            1.0,
            Par::rayon(0),
        );
        let t = self.remainder_scale;
        for k in 0..r {
            let w = self.scales[k] - t;
            for i in 0..m {
                coords[(i, k)] *= w;
            }
        }
        let mut out = Mat::<f32>::from_fn(m, d, |i, j| t * centred[(i, j)]);
        matmul(
            out.as_mut(),
            Accum::Add,
            coords.as_ref(),
            basis.as_ref(),
            1.0,
            Par::rayon(0),
        );
        Some(
            (0..m)
                .map(|i| {
                    let mut row: Vec<f32> = (0..d).map(|j| out[(i, j)]).collect();
                    super::l2_normalise(&mut row);
                    row
                })
                .collect(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// `n` frames of `d` values with a few strong shared directions plus noise.
    fn frames(n: usize, d: usize, seed: u64) -> Vec<Vec<f32>> {
        let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state % 10_000) as f32 / 10_000.0 - 0.5
        };
        let strong: Vec<Vec<f32>> = (0..3).map(|_| (0..d).map(|_| next()).collect()).collect();
        (0..n)
            .map(|_| {
                let a: Vec<f32> = (0..3).map(|k| next() * (8.0 - 2.0 * k as f32)).collect();
                (0..d)
                    .map(|j| 0.3 + 0.2 * next() + (0..3).map(|k| a[k] * strong[k][j]).sum::<f32>())
                    .collect()
            })
            .collect()
    }

    fn refs(frames: &[Vec<f32>]) -> Vec<&[f32]> {
        frames.iter().map(Vec::as_slice).collect()
    }

    #[test]
    fn full_whitening_gives_unit_covariance_on_the_fitted_frames() {
        let data = frames(30, 50, 1);
        let cfg = WhiteningConfig {
            directions: 1000,
            shrinkage: 0.0,
            max_samples: 1000,
        };
        let w = Whitening::fit(&refs(&data), &cfg).unwrap();
        // Centred data of 30 frames spans 29 directions.
        assert_eq!(w.scales.len(), 29);
        let ys: Vec<Vec<f64>> = data.iter().map(|f| w.whiten(f).unwrap()).collect();
        // Project on the directions: the covariance there must be the identity.
        let proj: Vec<Vec<f64>> = ys
            .iter()
            .map(|y| {
                w.directions
                    .chunks_exact(50)
                    .map(|u| u.iter().zip(y).map(|(&a, &b)| f64::from(a) * b).sum())
                    .collect()
            })
            .collect();
        for a in 0..29 {
            for b in 0..29 {
                let c: f64 = proj.iter().map(|p| p[a] * p[b]).sum::<f64>() / 30.0;
                let expect = if a == b { 1.0 } else { 0.0 };
                assert!((c - expect).abs() < 1e-3, "cov[{a}][{b}] = {c}");
            }
        }
    }

    #[test]
    fn full_shrinkage_only_centres() {
        let data = frames(20, 40, 2);
        let cfg = WhiteningConfig {
            shrinkage: 1.0,
            ..WhiteningConfig::default()
        };
        let w = Whitening::fit(&refs(&data), &cfg).unwrap();
        let query = &frames(1, 40, 9)[0];
        let mut centred: Vec<f64> = query
            .iter()
            .zip(&w.mean)
            .map(|(&x, &m)| f64::from(x) - f64::from(m))
            .collect();
        let norm = centred.iter().map(|v| v * v).sum::<f64>().sqrt();
        centred.iter_mut().for_each(|v| *v /= norm);
        for (a, b) in w.apply(query).unwrap().iter().zip(&centred) {
            assert!((f64::from(*a) - b).abs() < 1e-5);
        }
    }

    #[test]
    fn whitening_evens_out_a_dominant_direction() {
        // Two frames that differ only along the strongest shared direction look far apart raw
        // and much closer whitened: that direction is discounted.
        let data = frames(200, 60, 3);
        let w = Whitening::fit(&refs(&data), &WhiteningConfig::default()).unwrap();
        let u = &w.directions[..60];
        let base = &data[0];
        let moved: Vec<f32> = base.iter().zip(u).map(|(&x, &a)| x + 4.0 * a).collect();
        let noise: Vec<f32> = base
            .iter()
            .enumerate()
            .map(|(j, &x)| x + if j % 2 == 0 { 0.3 } else { -0.3 })
            .collect();
        let dist = |a: &[f32], b: &[f32]| -> f32 {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y) * (x - y))
                .sum::<f32>()
                .sqrt()
        };
        let (wb, wm, wn) = (
            w.apply(base).unwrap(),
            w.apply(&moved).unwrap(),
            w.apply(&noise).unwrap(),
        );
        assert!(dist(base, &moved) > dist(base, &noise));
        assert!(dist(&wb, &wm) < dist(&wb, &wn));
    }

    #[test]
    fn the_batch_equals_one_frame_at_a_time() {
        let data = frames(50, 30, 4);
        let w = Whitening::fit(&refs(&data), &WhiteningConfig::default()).unwrap();
        let batch = w.apply_all(&refs(&data)).unwrap();
        for (f, b) in data.iter().zip(&batch) {
            for (x, y) in w.apply(f).unwrap().iter().zip(b) {
                assert!((x - y).abs() < 1e-4, "{x} vs {y}");
            }
        }
        assert_eq!(w.apply_all(&[&[1.0, 2.0]]), None);
    }

    #[test]
    fn within_place_whitening_discounts_what_conditions_change() {
        // Places share a positive component (as non-negative descriptors do) and differ by
        // noise; every place is seen twice, the second time shifted along one "condition"
        // direction. Within-place whitening learns that direction from the pairs alone.
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state % 10_000) as f32 / 10_000.0 - 0.5
        };
        let mut place = || -> Vec<f32> { (0..30).map(|_| 0.5 + next()).collect() };
        let places: Vec<Vec<f32>> = (0..40).map(|_| place()).collect();
        let condition: Vec<f32> = (0..30)
            .map(|j| if j % 2 == 0 { 1.5 } else { -1.5 })
            .collect();
        let shifted: Vec<Vec<f32>> = places
            .iter()
            .enumerate()
            .map(|(p, f)| {
                let amount = 1.0 + 0.01 * p as f32;
                f.iter()
                    .zip(&condition)
                    .map(|(&x, &c)| x + amount * c)
                    .collect()
            })
            .collect();
        let groups: Vec<Vec<&[f32]>> = places
            .iter()
            .zip(&shifted)
            .map(|(a, b)| vec![a.as_slice(), b.as_slice()])
            .collect();
        let w = Whitening::fit_within(&groups, &WhiteningConfig::default()).unwrap();
        assert!(w.mean.iter().all(|&m| m == 0.0));
        let cos = |a: &[f32], b: &[f32]| -> f32 {
            let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            let n = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
            dot / (n(a) * n(b))
        };
        // A new place under both conditions: raw, the condition change dominates; whitened, the
        // two views of the place are closer than it is to another place.
        let (x, y) = (place(), place());
        let (x, y) = (&x, &y);
        let x_shifted: Vec<f32> = x.iter().zip(&condition).map(|(&v, &c)| v + c).collect();
        let (wx, wxs, wy) = (
            w.apply(x).unwrap(),
            w.apply(&x_shifted).unwrap(),
            w.apply(y).unwrap(),
        );
        assert!(
            cos(x, &x_shifted) < cos(x, y),
            "raw: the condition dominates"
        );
        assert!(
            cos(&wx, &wxs) > cos(&wx, &wy),
            "whitened: the place dominates"
        );
        // Places seen once carry no condition change.
        let single: Vec<Vec<&[f32]>> = places.iter().map(|f| vec![f.as_slice()]).collect();
        assert_eq!(
            Whitening::fit_within(&single, &WhiteningConfig::default()),
            Err(WhiteningError::TooFewFrames(0))
        );
    }

    #[test]
    fn bad_input_gives_typed_errors() {
        let cfg = WhiteningConfig::default();
        let one = vec![vec![1.0f32, 2.0]];
        assert_eq!(
            Whitening::fit(&refs(&one), &cfg),
            Err(WhiteningError::TooFewFrames(1))
        );
        let ragged = vec![vec![1.0f32, 2.0], vec![1.0]];
        assert!(matches!(
            Whitening::fit(&refs(&ragged), &cfg),
            Err(WhiteningError::FrameLength { index: 1, .. })
        ));
        let nan = vec![vec![1.0f32, 2.0], vec![f32::NAN, 0.0]];
        assert_eq!(
            Whitening::fit(&refs(&nan), &cfg),
            Err(WhiteningError::NotFinite(1))
        );
        let same = vec![vec![0.5f32; 4]; 5];
        assert_eq!(
            Whitening::fit(&refs(&same), &cfg),
            Err(WhiteningError::NoVariance)
        );
        let bad = WhiteningConfig {
            shrinkage: 1.5,
            ..cfg
        };
        assert_eq!(
            Whitening::fit(&refs(&frames(5, 4, 1)), &bad),
            Err(WhiteningError::Shrinkage(1.5))
        );
        let w = Whitening::fit(&refs(&frames(5, 4, 1)), &cfg).unwrap();
        assert_eq!(w.apply(&[1.0, 2.0]), None);
    }

    /// The same whitening computed the textbook way: the d x d sample covariance, its own
    /// eigendecomposition, the model covariance with the isotropic remainder and shrinkage built
    /// explicitly, and its inverse square root applied to the centred frame.
    fn primal_whiten(data: &[Vec<f32>], cfg: &WhiteningConfig, x: &[f32]) -> Vec<f64> {
        let (n, d) = (data.len(), data[0].len());
        let mean: Vec<f64> = (0..d)
            .map(|j| data.iter().map(|f| f64::from(f[j])).sum::<f64>() / n as f64)
            .collect();
        let cov = Mat::<f64>::from_fn(d, d, |a, b| {
            data.iter()
                .map(|f| (f64::from(f[a]) - mean[a]) * (f64::from(f[b]) - mean[b]))
                .sum::<f64>()
                / n as f64
        });
        let eig = cov.self_adjoint_eigen(Side::Lower).unwrap();
        let (vals, vecs) = (eig.S().column_vector(), eig.U());
        let total: f64 = (0..d).map(|k| vals[k]).sum();
        let top = vals[d - 1];
        let kept: Vec<usize> = (0..d)
            .rev()
            .filter(|&k| vals[k] > top * 1e-10)
            .take(cfg.directions)
            .collect();
        let r = kept.len();
        let remainder = if d > r {
            ((total - kept.iter().map(|&k| vals[k]).sum::<f64>()) / (d - r) as f64).max(0.0)
        } else {
            0.0
        };
        let average = total / d as f64;
        let beta = cfg.shrinkage;
        // Sigma'^(-1/2) = sum over an orthonormal eigenbasis of the model of (shrunk)^(-1/2) v v^T.
        let mut out = vec![0.0f64; d];
        let centred: Vec<f64> = (0..d).map(|j| f64::from(x[j]) - mean[j]).collect();
        for k in 0..d {
            let model = if kept.contains(&k) {
                vals[k]
            } else {
                remainder
            };
            let shrunk = (1.0 - beta) * model + beta * average;
            let s = if shrunk > average * 1e-12 {
                1.0 / shrunk.sqrt()
            } else {
                0.0
            };
            let p: f64 = (0..d).map(|j| vecs[(j, k)] * centred[j]).sum();
            for (j, o) in out.iter_mut().enumerate() {
                *o += s * p * vecs[(j, k)];
            }
        }
        out
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn the_dual_fit_matches_the_primal_textbook_whitening(
            seed in 1u64..10_000,
            n in 8usize..40,
            d in 4usize..16,
            directions in 1usize..20,
            shrinkage in 0.05f64..1.0,
        ) {
            let data = frames(n, d, seed);
            let cfg = WhiteningConfig { directions, shrinkage, max_samples: 1000 };
            let w = Whitening::fit(&refs(&data), &cfg).unwrap();
            let query = &frames(1, d, seed + 7)[0];
            let dual = w.whiten(query).unwrap();
            let primal = primal_whiten(&data, &cfg, query);
            let scale = primal.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
            for (a, b) in dual.iter().zip(&primal) {
                prop_assert!((a - b).abs() / scale < 1e-4, "{a} vs {b} (scale {scale})");
            }
        }
    }
}
