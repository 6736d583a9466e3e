//! Colour descriptor: a tiny area-averaged RGB thumbnail plus per-channel histograms.
//!
//! The two parts are L2-normalised separately and scaled by 1/sqrt(2) when both are present, so neither
//! dominates because of its length. Gray frames are treated as R = G = B.

use serde::{Deserialize, Serialize};

use super::{l2_normalise, Frame};

/// Colour parameters. Length at the defaults: 8x4 thumbnail x 3 channels + 3 x 8 histogram bins = 96 + 24 =
/// **120**.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ColourConfig {
    /// Thumbnail size; (0, 0) disables the thumbnail part.
    pub thumbnail: (u32, u32),
    /// Histogram bins per channel over [0, 1]; 0 disables the histogram part.
    pub histogram_bins: u32,
    /// Size the frame is resampled to before histogramming (keeps the cost independent of the frame size).
    pub histogram_size: (u32, u32),
}

impl Default for ColourConfig {
    fn default() -> Self {
        ColourConfig {
            thumbnail: (8, 4),
            histogram_bins: 8,
            histogram_size: (64, 32),
        }
    }
}

impl ColourConfig {
    fn thumbnail_len(&self) -> usize {
        self.thumbnail.0 as usize * self.thumbnail.1 as usize * 3
    }

    fn histogram_len(&self) -> usize {
        self.histogram_bins as usize * 3
    }

    /// Descriptor length: `thumbnail.0 * thumbnail.1 * 3 + 3 * histogram_bins`.
    pub fn len(&self) -> usize {
        self.thumbnail_len() + self.histogram_len()
    }

    /// True when both parts are disabled.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Colour descriptor of `frame`: thumbnail (row-major, RGB interleaved) then R, G, B histograms.
pub fn colour(frame: &Frame, cfg: &ColourConfig) -> Vec<f32> {
    // Resampling is linear and per channel, so a gray frame is resampled first and replicated after.
    let mut thumbnail = if cfg.thumbnail_len() > 0 {
        frame.resize(cfg.thumbnail.0, cfg.thumbnail.1).to_rgb().data
    } else {
        Vec::new()
    };
    let mut histogram = vec![0.0f32; cfg.histogram_len()];
    if !histogram.is_empty() {
        let small = frame.resized_to(cfg.histogram_size).to_rgb();
        let bins = cfg.histogram_bins as usize;
        for pixel in small.data.chunks_exact(3) {
            for (channel, &v) in pixel.iter().enumerate() {
                let bin = ((v.clamp(0.0, 1.0) * bins as f32) as usize).min(bins - 1);
                histogram[channel * bins + bin] += 1.0;
            }
        }
    }
    let both = !thumbnail.is_empty() && !histogram.is_empty();
    l2_normalise(&mut thumbnail);
    l2_normalise(&mut histogram);
    let part_scale = if both {
        std::f32::consts::FRAC_1_SQRT_2
    } else {
        1.0
    };
    thumbnail
        .into_iter()
        .chain(histogram)
        .map(|v| v * part_scale)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_length_is_120() {
        assert_eq!(ColourConfig::default().len(), 120);
        let frame = Frame::zeros(30, 20, 3);
        assert_eq!(colour(&frame, &ColourConfig::default()).len(), 120);
    }

    #[test]
    fn pure_red_image() {
        let mut data = Vec::new();
        for _ in 0..(40 * 20) {
            data.extend_from_slice(&[1.0, 0.0, 0.0]);
        }
        let frame = Frame::new(40, 20, 3, data).unwrap();
        let cfg = ColourConfig::default();
        let descriptor = colour(&frame, &cfg);
        let thumb_len = 8 * 4 * 3;
        let (thumb, hist) = descriptor.split_at(thumb_len);
        for pixel in thumb.chunks_exact(3) {
            assert!(pixel[0] > 0.0);
            assert_eq!(pixel[1], 0.0);
            assert_eq!(pixel[2], 0.0);
        }
        let bins = cfg.histogram_bins as usize;
        let (r, rest) = hist.split_at(bins);
        let (g, b) = rest.split_at(bins);
        // All red in the top bin, all green and blue in the bottom bin: three equal spikes.
        let spike = hist[bins - 1];
        assert!(spike > 0.0);
        assert_eq!(r.iter().filter(|&&v| v != 0.0).count(), 1);
        assert_eq!(r[bins - 1], spike);
        assert_eq!(g[0], spike);
        assert_eq!(b[0], spike);
        let norm: f32 = descriptor.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5);
    }

    #[test]
    fn gray_frame_matches_its_rgb_copy() {
        let frame = Frame::new(4, 2, 1, vec![0.1, 0.9, 0.3, 0.5, 0.2, 0.4, 0.7, 1.0]).unwrap();
        let cfg = ColourConfig::default();
        assert_eq!(colour(&frame, &cfg), colour(&frame.to_rgb(), &cfg));
    }

    #[test]
    fn black_image_keeps_only_the_histogram_part() {
        let descriptor = colour(&Frame::zeros(16, 8, 3), &ColourConfig::default());
        assert!(descriptor[..96].iter().all(|&v| v == 0.0));
        assert!(descriptor.iter().all(|v| v.is_finite()));
    }
}
