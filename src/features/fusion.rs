//! Modality fusion and map-level normalisation of frame descriptors, applied to templates and
//! queries alike.
//!
//! A frame descriptor is the concatenation of M modality blocks (HOG, LBP, GIST-like, colour, ...).
//! [`FrameTransform::apply`] turns each block into a unit vector (after optionally subtracting the
//! map's mean of that block) and scales it by `sqrt(omega_m)`. With weights summing to 1 the result
//! has unit norm, and the dot product of two transformed frames is exactly the fused score of SRAL's
//! Eq. 6, `sum_m omega_m * cos_m`. So fusion needs no special index: the contiguous template rows,
//! the compact projection and the exact re-rank all score fused cosines, and each modality's values
//! stay contiguous inside every row.
//!
//! Equal weights and no centering reproduce [`describe_frame`](super::describe_frame) exactly (each
//! block at norm `1/sqrt(M)`), which is what a model stored before fusion existed behaves as.
//!
//! Centering: raw HOG/LBP/colour vectors are non-negative, so every pair of frames has a large
//! positive cosine from the component all frames share. Subtracting the map's mean block removes
//! that shared part, so that what is left compares what distinguishes places. A block that is all
//! zero (a textureless frame's HOG) stays zero rather than becoming minus the mean.

use serde::{Deserialize, Serialize};

use super::{DescriptorConfig, DescriptorKind};

/// How far the weights may sum from 1 before they are refused.
pub const WEIGHT_SUM_TOLERANCE: f64 = 1e-4;

/// Errors of building a [`FrameTransform`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FusionError {
    /// The weights do not match the modalities.
    #[error("{got} modality weights for {expected} modalities")]
    WeightCount { expected: usize, got: usize },
    /// A weight is negative or not finite.
    #[error("modality weight {index} is {value}: weights must be finite and >= 0")]
    InvalidWeight { index: usize, value: f64 },
    /// Weights that do not sum to 1.
    #[error("modality weights sum to {sum}, not 1")]
    WeightSum { sum: f64 },
    /// A mean vector of the wrong length.
    #[error("mean vector has {got} values, the frame layout has {expected}")]
    MeanLength { expected: usize, got: usize },
    /// A frame descriptor of the wrong length.
    #[error("frame descriptor has {got} values, the frame layout has {expected}")]
    FrameLength { expected: usize, got: usize },
    /// No frames to fit a mean from.
    #[error("no frames to fit the map mean from")]
    NoFrames,
}

/// Modality weights and optional map means, applied to every frame descriptor.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct FrameTransform {
    /// Modalities in frame order.
    pub kinds: Vec<DescriptorKind>,
    /// Length of each modality block.
    pub lens: Vec<usize>,
    /// omega_m, non-negative, summing to 1.
    pub weights: Vec<f64>,
    /// Per-block mean of the map's unit blocks, concatenated (frame length); `None`: no centering.
    pub means: Option<Vec<f32>>,
}

impl FrameTransform {
    /// Equal weights, no centering: the plain concatenation of [`describe_frame`](super::describe_frame).
    pub fn equal(cfg: &DescriptorConfig) -> Self {
        let m = cfg.kinds.len().max(1);
        FrameTransform {
            kinds: cfg.kinds.clone(),
            lens: cfg.kinds.iter().map(|&k| cfg.modality_len(k)).collect(),
            weights: vec![1.0 / m as f64; cfg.kinds.len()],
            means: None,
        }
    }

    /// Length of a frame descriptor.
    pub fn frame_len(&self) -> usize {
        self.lens.iter().sum()
    }

    /// Replaces the weights after checking them (count, finite, >= 0, sum 1 within
    /// [`WEIGHT_SUM_TOLERANCE`]); they are renormalised to sum exactly 1.
    pub fn with_weights(mut self, weights: &[f64]) -> Result<Self, FusionError> {
        if weights.len() != self.kinds.len() {
            return Err(FusionError::WeightCount {
                expected: self.kinds.len(),
                got: weights.len(),
            });
        }
        if let Some((index, &value)) = weights
            .iter()
            .enumerate()
            .find(|(_, w)| !(w.is_finite() && **w >= 0.0))
        {
            return Err(FusionError::InvalidWeight { index, value });
        }
        let sum: f64 = weights.iter().sum();
        if !sum.is_finite() || (sum - 1.0).abs() > WEIGHT_SUM_TOLERANCE {
            return Err(FusionError::WeightSum { sum });
        }
        self.weights = weights.iter().map(|w| w / sum).collect();
        Ok(self)
    }

    /// Sets the map means (checked for length); `None` turns centering off.
    pub fn with_means(mut self, means: Option<Vec<f32>>) -> Result<Self, FusionError> {
        if let Some(m) = &means {
            if m.len() != self.frame_len() {
                return Err(FusionError::MeanLength {
                    expected: self.frame_len(),
                    got: m.len(),
                });
            }
        }
        self.means = means;
        Ok(self)
    }

    /// The per-block mean of the unit blocks of `frames` (a zero block does not count towards
    /// its modality's mean): what [`FrameTransform::with_means`] takes.
    pub fn fit_means<'a>(
        &self,
        frames: impl IntoIterator<Item = &'a [f32]>,
    ) -> Result<Vec<f32>, FusionError> {
        let len = self.frame_len();
        let mut sums = vec![0.0f64; len];
        let mut counts = vec![0usize; self.lens.len()];
        let mut any = false;
        for frame in frames {
            if frame.len() != len {
                return Err(FusionError::FrameLength {
                    expected: len,
                    got: frame.len(),
                });
            }
            any = true;
            let mut start = 0;
            for (b, &block_len) in self.lens.iter().enumerate() {
                let block = &frame[start..start + block_len];
                let norm = block_norm(block);
                if norm > 0.0 {
                    counts[b] += 1;
                    for (s, &v) in sums[start..start + block_len].iter_mut().zip(block) {
                        *s += f64::from(v) / norm;
                    }
                }
                start += block_len;
            }
        }
        if !any {
            return Err(FusionError::NoFrames);
        }
        let mut means = vec![0.0f32; len];
        let mut start = 0;
        for (b, &block_len) in self.lens.iter().enumerate() {
            let n = counts[b].max(1) as f64;
            for (m, s) in means[start..start + block_len]
                .iter_mut()
                .zip(&sums[start..start + block_len])
            {
                *m = (s / n) as f32;
            }
            start += block_len;
        }
        Ok(means)
    }

    /// The transformed frame: per block, centered (when fitted), unit-normalised and scaled by
    /// `sqrt(omega_m)`. A zero block, or one that centering leaves at zero, stays zero.
    pub fn apply(&self, frame: &[f32]) -> Result<Vec<f32>, FusionError> {
        let mut out = frame.to_vec();
        self.apply_in_place(&mut out)?;
        Ok(out)
    }

    /// [`FrameTransform::apply`] in place.
    pub fn apply_in_place(&self, frame: &mut [f32]) -> Result<(), FusionError> {
        let len = self.frame_len();
        if frame.len() != len {
            return Err(FusionError::FrameLength {
                expected: len,
                got: frame.len(),
            });
        }
        let mut start = 0;
        for (b, &block_len) in self.lens.iter().enumerate() {
            let block = &mut frame[start..start + block_len];
            let norm = block_norm(block);
            if norm > 0.0 {
                let inv = 1.0 / norm;
                match &self.means {
                    Some(means) => {
                        for (v, &m) in block.iter_mut().zip(&means[start..start + block_len]) {
                            *v = (f64::from(*v) * inv - f64::from(m)) as f32;
                        }
                    }
                    None => block
                        .iter_mut()
                        .for_each(|v| *v = (f64::from(*v) * inv) as f32),
                }
                let centered = block_norm(block);
                let scale = if centered > 0.0 {
                    self.weights[b].sqrt() / centered
                } else {
                    0.0
                };
                block
                    .iter_mut()
                    .for_each(|v| *v = (f64::from(*v) * scale) as f32);
            }
            start += block_len;
        }
        Ok(())
    }
}

fn block_norm(block: &[f32]) -> f64 {
    let sq: f64 = block.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
    if sq.is_finite() {
        sq.sqrt()
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::{describe_frame, describe_modalities, Frame};

    fn frame(seed: u64) -> Frame {
        let mut state = seed | 1;
        let data = (0..96 * 64 * 3)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state % 1000) as f32 / 999.0
            })
            .collect();
        Frame::new(96, 64, 3, data).unwrap()
    }

    fn dot(a: &[f32], b: &[f32]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| f64::from(*x) * f64::from(*y))
            .sum()
    }

    #[test]
    fn equal_weights_reproduce_the_plain_concatenation() {
        let cfg = DescriptorConfig::with_kinds(&[
            DescriptorKind::Hog,
            DescriptorKind::Lbp,
            DescriptorKind::Colour,
        ]);
        let t = FrameTransform::equal(&cfg);
        let d = describe_frame(&frame(3), &cfg);
        let out = t.apply(&d).unwrap();
        for (a, b) in out.iter().zip(&d) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    #[test]
    fn weighted_dot_is_the_fused_score() {
        let cfg = DescriptorConfig::with_kinds(&[
            DescriptorKind::Hog,
            DescriptorKind::Gist,
            DescriptorKind::Colour,
        ]);
        let weights = [0.7, 0.2, 0.1];
        let t = FrameTransform::equal(&cfg).with_weights(&weights).unwrap();
        let (a, b) = (frame(1), frame(2));
        let fused = dot(
            &t.apply(&describe_frame(&a, &cfg)).unwrap(),
            &t.apply(&describe_frame(&b, &cfg)).unwrap(),
        );
        let per_modality: f64 = describe_modalities(&a, &cfg)
            .iter()
            .zip(describe_modalities(&b, &cfg))
            .zip(weights)
            .map(|(((_, x), (_, y)), w)| w * dot(x, &y))
            .sum();
        assert!(
            (fused - per_modality).abs() < 1e-5,
            "{fused} vs {per_modality}"
        );
        // Unit norm when every block has signal.
        let n = dot(
            &t.apply(&describe_frame(&a, &cfg)).unwrap(),
            &t.apply(&describe_frame(&a, &cfg)).unwrap(),
        );
        assert!((n - 1.0).abs() < 1e-5);
    }

    #[test]
    fn centering_removes_the_shared_component() {
        let cfg = DescriptorConfig::with_kinds(&[DescriptorKind::Hog]);
        // Odd seeds: the generator ORs the seed with 1, so s and s + 1 would repeat a frame.
        let frames: Vec<Vec<f32>> = (0..20)
            .map(|s| describe_frame(&frame(2 * s + 1), &cfg))
            .collect();
        let t = FrameTransform::equal(&cfg);
        let means = t.fit_means(frames.iter().map(|f| f.as_slice())).unwrap();
        let centered = t.clone().with_means(Some(means)).unwrap();
        let raw = dot(&frames[0], &frames[1]);
        let after = dot(
            &centered.apply(&frames[0]).unwrap(),
            &centered.apply(&frames[1]).unwrap(),
        );
        // Random textures share most of their HOG energy; once the mean is gone they do not.
        assert!(raw > 0.5, "raw {raw}");
        assert!(after.abs() < 0.3, "centered {after}");
        // The mean of the centered frames is near zero.
        let mut sum = vec![0.0f64; t.frame_len()];
        for f in &frames {
            let c = centered.apply(f).unwrap();
            sum.iter_mut()
                .zip(&c)
                .for_each(|(s, v)| *s += f64::from(*v));
        }
        let norm = sum.iter().map(|v| v * v).sum::<f64>().sqrt() / frames.len() as f64;
        assert!(norm < 0.1, "{norm}");
    }

    #[test]
    fn zero_blocks_stay_zero() {
        let cfg = DescriptorConfig::with_kinds(&[DescriptorKind::Hog, DescriptorKind::Colour]);
        let t = FrameTransform::equal(&cfg);
        let means = vec![0.01f32; t.frame_len()];
        let t = t.with_means(Some(means)).unwrap();
        let mut d = vec![0.0f32; t.frame_len()];
        d[3790] = 1.0;
        let out = t.apply(&d).unwrap();
        assert!(out[..3780].iter().all(|&v| v == 0.0));
        assert!(out.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn bad_weights_and_lengths_are_typed_errors() {
        let cfg = DescriptorConfig::with_kinds(&[DescriptorKind::Hog, DescriptorKind::Lbp]);
        let t = FrameTransform::equal(&cfg);
        assert_eq!(
            t.clone().with_weights(&[1.0]),
            Err(FusionError::WeightCount {
                expected: 2,
                got: 1
            })
        );
        assert!(matches!(
            t.clone().with_weights(&[0.7, 0.7]),
            Err(FusionError::WeightSum { .. })
        ));
        assert!(matches!(
            t.clone().with_weights(&[1.5, -0.5]),
            Err(FusionError::InvalidWeight { index: 1, .. })
        ));
        assert!(matches!(
            t.clone().with_weights(&[f64::NAN, 1.0]),
            Err(FusionError::InvalidWeight { index: 0, .. })
        ));
        assert!(t.clone().with_weights(&[1.0, 0.0]).is_ok());
        assert!(matches!(
            t.clone().with_means(Some(vec![0.0; 3])),
            Err(FusionError::MeanLength { .. })
        ));
        assert!(matches!(
            t.apply(&[1.0; 5]),
            Err(FusionError::FrameLength { .. })
        ));
        assert_eq!(t.fit_means(std::iter::empty()), Err(FusionError::NoFrames));
    }
}
