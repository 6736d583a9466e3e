//! SeqSLAM's patch-normalised thumbnail: a small gray image whose non-overlapping `patch x patch` tiles are
//! each shifted to zero mean and scaled to unit variance, which removes local brightness and contrast.

use serde::{Deserialize, Serialize};

use super::Frame;

/// Below this standard deviation a tile is treated as constant and set to zero (it has no structure).
const FLAT_PATCH_STD: f32 = 1e-6;

/// SeqSLAM thumbnail parameters. Length at the defaults: 32 x 16 = **512**.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SeqSlamConfig {
    /// Thumbnail size.
    pub working_size: (u32, u32),
    /// Tile side in pixels (edge tiles may be smaller when the size is not a multiple).
    pub patch: u32,
}

impl Default for SeqSlamConfig {
    fn default() -> Self {
        SeqSlamConfig {
            working_size: (32, 16),
            patch: 8,
        }
    }
}

impl SeqSlamConfig {
    /// Descriptor length: `working_size.0 * working_size.1`.
    pub fn len(&self) -> usize {
        self.working_size.0 as usize * self.working_size.1 as usize
    }

    /// True for a zero-sized thumbnail.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Patch-normalised gray thumbnail of `frame`, row-major.
pub fn seqslam(frame: &Frame, cfg: &SeqSlamConfig) -> Vec<f32> {
    let gray = frame.gray();
    let mut thumb = gray.resized_to(cfg.working_size).into_owned();
    patch_normalise(&mut thumb, cfg.patch);
    thumb.data
}

/// Normalises each `patch x patch` tile of a gray frame in place to zero mean and unit variance.
pub fn patch_normalise(gray: &mut Frame, patch: u32) {
    if !gray.is_consistent() || gray.channels != 1 {
        return;
    }
    let (width, height) = (gray.width as usize, gray.height as usize);
    let patch = (patch as usize).max(1);
    for ty in (0..height).step_by(patch) {
        for tx in (0..width).step_by(patch) {
            let (y_end, x_end) = ((ty + patch).min(height), (tx + patch).min(width));
            let count = ((y_end - ty) * (x_end - tx)) as f32;
            let tile = |y: usize| y * width + tx..y * width + x_end;
            let mut sum = 0.0f32;
            for y in ty..y_end {
                sum += gray.data[tile(y)].iter().sum::<f32>();
            }
            let mean = sum / count;
            let mut sq = 0.0f32;
            for y in ty..y_end {
                sq += gray.data[tile(y)]
                    .iter()
                    .map(|v| (v - mean).powi(2))
                    .sum::<f32>();
            }
            let std = (sq / count).sqrt();
            let scale = if std > FLAT_PATCH_STD { 1.0 / std } else { 0.0 };
            for y in ty..y_end {
                gray.data[tile(y)]
                    .iter_mut()
                    .for_each(|v| *v = (*v - mean) * scale);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_length_is_512() {
        assert_eq!(SeqSlamConfig::default().len(), 512);
        assert_eq!(
            seqslam(&Frame::zeros(64, 32, 3), &SeqSlamConfig::default()).len(),
            512
        );
    }

    #[test]
    fn constant_patch_normalises_to_zero() {
        let mut frame = Frame::new(8, 8, 1, vec![0.6; 64]).unwrap();
        patch_normalise(&mut frame, 8);
        assert!(frame.data.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn ramp_patch_has_zero_mean_and_unit_variance() {
        let data: Vec<f32> = (0..64).map(|i| (i % 8) as f32 * 0.1 + 0.05).collect();
        let mut frame = Frame::new(8, 8, 1, data).unwrap();
        patch_normalise(&mut frame, 8);
        let mean = frame.data.iter().sum::<f32>() / 64.0;
        let var = frame.data.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / 64.0;
        assert!(mean.abs() < 1e-6, "mean {mean}");
        assert!((var - 1.0).abs() < 1e-4, "var {var}");
        // A ramp stays a ramp: increasing along x.
        assert!(frame.data[..8].windows(2).all(|w| w[1] > w[0]));
    }

    #[test]
    fn tiles_are_independent() {
        // Left tile bright and flat, right tile dark ramp: the left becomes zero, the right zero-mean.
        let data: Vec<f32> = (0..4 * 2)
            .map(|i| {
                if i % 4 < 2 {
                    0.9
                } else {
                    (i % 4) as f32 * 0.01
                }
            })
            .collect();
        let mut frame = Frame::new(4, 2, 1, data).unwrap();
        patch_normalise(&mut frame, 2);
        assert_eq!(frame.data[0], 0.0);
        assert_eq!(frame.data[1], 0.0);
        assert!((frame.data[2] + frame.data[3]).abs() < 1e-5);
        assert!((frame.data[3] - 1.0).abs() < 1e-4);
    }
}
