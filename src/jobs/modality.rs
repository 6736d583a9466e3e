//! Learning the modality weights omega of a map with SRAL (Eq. 5, `solve::sral`), from frames of
//! the map labelled by their condition (the paper's choice) or by their place.

use crate::features::{FrameTransform, FusionError};
use crate::solve::{solve_sral, SralError, SralParams};

/// At most this many frames enter one SRAL solve (a seeded sample above it): the dual system is
/// n x n, so the cost grows with n^2 d.
pub const DEFAULT_SRAL_SAMPLES: usize = 1_000;

/// Why weights could not be learned.
#[derive(Debug, thiserror::Error)]
pub enum ModalityError {
    #[error(transparent)]
    Sral(#[from] SralError),
    #[error(transparent)]
    Fusion(#[from] FusionError),
    #[error("no frames to learn modality weights from")]
    NoFrames,
}

/// omega for the modalities of `base` from `frames` (each a frame descriptor in the layout of
/// `base`) with class labels in `0..classes`. Each modality block is unit-normalised first (equal
/// weights), so that SRAL compares modalities, not their raw scales.
pub fn learn_modality_weights(
    base: &FrameTransform,
    frames: &[(&[f32], usize)],
    classes: usize,
    params: &SralParams,
) -> Result<Vec<f64>, ModalityError> {
    if frames.is_empty() {
        return Err(ModalityError::NoFrames);
    }
    let equal = FrameTransform {
        weights: vec![1.0 / base.kinds.len().max(1) as f64; base.kinds.len()],
        means: None,
        ..base.clone()
    };
    let columns: Vec<Vec<f32>> = frames
        .iter()
        .map(|(f, _)| equal.apply(f))
        .collect::<Result<_, _>>()?;
    let refs: Vec<&[f32]> = columns.iter().map(Vec::as_slice).collect();
    let labels: Vec<usize> = frames.iter().map(|(_, l)| *l).collect();
    let solution = solve_sral(&refs, &base.lens, &labels, classes, params)?;
    Ok(solution.modality_weights()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::{DescriptorConfig, DescriptorKind};

    #[test]
    fn the_modality_that_tells_classes_apart_gets_the_weight() {
        // Two modalities of 4 values: the first encodes the class, the second is noise.
        let cfg = DescriptorConfig::with_kinds(&[DescriptorKind::Hog, DescriptorKind::Lbp]);
        let base = FrameTransform {
            lens: vec![4, 4],
            ..FrameTransform::equal(&cfg)
        };
        let mut state = 7u64;
        let mut noise = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state % 1000) as f32 / 1000.0
        };
        let mut frames = Vec::new();
        for i in 0..40usize {
            let class = i % 2;
            let mut v = vec![0.0f32; 8];
            v[class] = 1.0;
            v[2] = 0.1 * noise();
            for x in &mut v[4..] {
                *x = noise();
            }
            frames.push((v, class));
        }
        let refs: Vec<(&[f32], usize)> = frames.iter().map(|(v, c)| (v.as_slice(), *c)).collect();
        let w = learn_modality_weights(&base, &refs, 2, &SralParams::default()).unwrap();
        assert_eq!(w.len(), 2);
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        assert!(w[0] > 0.6, "{w:?}");
        assert!(matches!(
            learn_modality_weights(&base, &[], 2, &SralParams::default()),
            Err(ModalityError::NoFrames)
        ));
    }
}
