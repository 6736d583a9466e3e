//! Scene features: f frame descriptors -> one vector.

use super::{l2_normalise, FeatureError};

/// Concatenation of the per-frame unit vectors, scaled by `1/sqrt(f)` so the result has unit norm.
///
/// Each frame is L2-normalised here (so callers may pass unnormalised descriptors). The cosine of two such
/// features is then the mean per-frame cosine, which is what aligned sequence matching relies on. An
/// all-zero frame (no texture at all) stays zero, leaving the feature's norm below 1 rather than inventing a
/// direction. Errors: no frames, zero-length frames, frames of different lengths, non-finite values.
pub fn sequence_feature(frames: &[Vec<f32>]) -> Result<Vec<f32>, FeatureError> {
    let first = frames.first().ok_or(FeatureError::EmptySequence)?;
    let frame_len = first.len();
    if frame_len == 0 {
        return Err(FeatureError::EmptyFrame { frame: 0 });
    }
    for (frame, values) in frames.iter().enumerate() {
        if values.len() != frame_len {
            return Err(FeatureError::LengthMismatch {
                frame,
                expected: frame_len,
                found: values.len(),
            });
        }
        if let Some(index) = values.iter().position(|v| !v.is_finite()) {
            return Err(FeatureError::NonFinite { frame, index });
        }
    }
    let scale = 1.0 / (frames.len() as f32).sqrt();
    let mut out = Vec::with_capacity(frame_len * frames.len());
    for values in frames {
        let start = out.len();
        out.extend_from_slice(values);
        let unit = &mut out[start..];
        l2_normalise(unit);
        unit.iter_mut().for_each(|v| *v *= scale);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn norm(v: &[f32]) -> f32 {
        v.iter().map(|x| x * x).sum::<f32>().sqrt()
    }

    #[test]
    fn errors_are_typed() {
        assert_eq!(sequence_feature(&[]), Err(FeatureError::EmptySequence));
        assert_eq!(
            sequence_feature(&[vec![]]),
            Err(FeatureError::EmptyFrame { frame: 0 })
        );
        assert_eq!(
            sequence_feature(&[vec![1.0, 0.0], vec![1.0]]),
            Err(FeatureError::LengthMismatch {
                frame: 1,
                expected: 2,
                found: 1
            })
        );
        assert_eq!(
            sequence_feature(&[vec![1.0, 0.0], vec![f32::NAN, 1.0]]),
            Err(FeatureError::NonFinite { frame: 1, index: 0 })
        );
        assert!(sequence_feature(&[vec![f32::INFINITY]]).is_err());
    }

    #[test]
    fn two_frames_are_each_scaled_by_one_over_sqrt_two() {
        let feature = sequence_feature(&[vec![3.0, 4.0], vec![0.0, 2.0]]).unwrap();
        let s = std::f32::consts::FRAC_1_SQRT_2;
        let want = [0.6 * s, 0.8 * s, 0.0, s];
        for (got, want) in feature.iter().zip(want) {
            assert!((got - want).abs() < 1e-6, "{feature:?}");
        }
    }

    #[test]
    fn zero_frame_stays_zero() {
        let feature = sequence_feature(&[vec![0.0, 0.0], vec![1.0, 0.0]]).unwrap();
        assert_eq!(&feature[..2], &[0.0, 0.0]);
        assert!(feature.iter().all(|v| v.is_finite()));
    }

    proptest! {
        #[test]
        fn unit_norm_and_mean_cosine(
            a in proptest::collection::vec(proptest::collection::vec(0.01f32..1.0, 6), 1..5),
            b_seed in proptest::collection::vec(proptest::collection::vec(0.01f32..1.0, 6), 5),
        ) {
            let b: Vec<Vec<f32>> = b_seed[..a.len()].to_vec();
            let fa = sequence_feature(&a).unwrap();
            let fb = sequence_feature(&b).unwrap();
            prop_assert_eq!(fa.len(), 6 * a.len());
            prop_assert!((norm(&fa) - 1.0).abs() < 1e-5);
            let cosine: f32 = fa.iter().zip(&fb).map(|(x, y)| x * y).sum();
            let mean_frame_cosine = a.iter().zip(&b).map(|(x, y)| {
                x.iter().zip(y).map(|(p, q)| p * q).sum::<f32>() / (norm(x) * norm(y))
            }).sum::<f32>() / a.len() as f32;
            prop_assert!((cosine - mean_frame_cosine).abs() < 1e-5);
        }
    }
}
