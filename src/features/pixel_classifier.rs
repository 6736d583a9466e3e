//! A small classical pixel classifier, so that queries (which carry no label map) get one: learned
//! from a map's uploaded label maps, run on each query frame.
//!
//! The frame is cut into `block x block` pixel cells; each cell is described by its mean colour,
//! gray level, gradient magnitude, colour opponents and its row and column in the frame (the
//! sky is up, the road is down), with a few products of them, standardised. A multinomial logistic
//! regression (softmax, L2-regularised, full-batch gradient descent with a fixed step) maps the
//! features to class probabilities; a cell takes the most probable class and its pixels inherit
//! it. Linear, so it trains in about a second on tens of thousands of cells and predicts a
//! 160x120 frame in microseconds.

use image::GrayImage;
use serde::{Deserialize, Serialize};

use super::Frame;

/// Classifier settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PixelClassifierConfig {
    /// Cell side in pixels.
    pub block: u32,
    /// Most training cells used (taken evenly from the samples given).
    pub max_samples: usize,
    pub iterations: usize,
    pub step: f32,
    /// L2 penalty on the weights.
    pub l2: f32,
}

impl Default for PixelClassifierConfig {
    fn default() -> Self {
        PixelClassifierConfig {
            block: 4,
            max_samples: 40_000,
            iterations: 300,
            step: 0.5,
            l2: 1e-4,
        }
    }
}

/// Feature count of a cell.
const FEATURES: usize = 13;

/// A trained classifier.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PixelClassifier {
    pub config: PixelClassifierConfig,
    pub classes: usize,
    /// Feature standardisation.
    mean: Vec<f32>,
    scale: Vec<f32>,
    /// classes x (FEATURES + 1) weights, the last column the bias.
    weights: Vec<f32>,
    /// Share of training cells the classifier labels right.
    pub training_accuracy: f32,
}

/// Why a classifier cannot be trained.
#[derive(thiserror::Error, Debug, Clone, PartialEq)]
pub enum PixelClassifierError {
    #[error("no labelled cells to learn from")]
    NoSamples,
    #[error("label map {index} is {got:?}, its frame {expected:?}")]
    SizeMismatch {
        index: usize,
        expected: (u32, u32),
        got: (u32, u32),
    },
}

/// The features of every cell of a frame, row-major cells.
fn cell_features(frame: &Frame, block: u32) -> (u32, u32, Vec<[f32; FEATURES]>) {
    let rgb = frame.to_rgb();
    let gray = frame.gray();
    let (w, h) = (frame.width, frame.height);
    let (cx, cy) = (w / block.max(1), h / block.max(1));
    let mut out = Vec::with_capacity((cx * cy) as usize);
    for by in 0..cy {
        for bx in 0..cx {
            let (mut r, mut g, mut b, mut l, mut grad) = (0.0f32, 0.0f32, 0.0f32, 0.0f32, 0.0f32);
            for y in by * block..(by + 1) * block {
                for x in bx * block..(bx + 1) * block {
                    let i = (y * w + x) as usize;
                    r += rgb.data[3 * i];
                    g += rgb.data[3 * i + 1];
                    b += rgb.data[3 * i + 2];
                    let v = gray.data[i];
                    l += v;
                    let right = if x + 1 < w { gray.data[i + 1] } else { v };
                    let down = if y + 1 < h {
                        gray.data[i + w as usize]
                    } else {
                        v
                    };
                    grad += (right - v).abs() + (down - v).abs();
                }
            }
            let n = (block * block) as f32;
            let (r, g, b, l, grad) = (r / n, g / n, b / n, l / n, grad / n);
            let row = (by as f32 + 0.5) / cy as f32;
            let col = (bx as f32 + 0.5) / cx as f32;
            out.push([
                r,
                g,
                b,
                l,
                grad,
                row,
                col,
                row * row,
                r - b,
                g - 0.5 * (r + b),
                l * row,
                grad * row,
                l * l,
            ]);
        }
    }
    (cx, cy, out)
}

/// The majority class of every cell of a label map.
fn cell_labels(labels: &GrayImage, block: u32, cx: u32, cy: u32) -> Vec<u8> {
    let mut out = Vec::with_capacity((cx * cy) as usize);
    for by in 0..cy {
        for bx in 0..cx {
            let mut counts = [0u32; 256];
            for y in by * block..(by + 1) * block {
                for x in bx * block..(bx + 1) * block {
                    counts[labels.get_pixel(x, y).0[0] as usize] += 1;
                }
            }
            let best = (0..256)
                .max_by_key(|&c| (counts[c], std::cmp::Reverse(c)))
                .unwrap_or(0);
            out.push(best as u8);
        }
    }
    out
}

impl PixelClassifier {
    /// Learns from frames and their label maps (same sizes), classes `0..classes`.
    pub fn train(
        samples: &[(&Frame, &GrayImage)],
        classes: usize,
        config: &PixelClassifierConfig,
    ) -> Result<PixelClassifier, PixelClassifierError> {
        let mut features: Vec<[f32; FEATURES]> = Vec::new();
        let mut targets: Vec<u8> = Vec::new();
        for (index, (frame, labels)) in samples.iter().enumerate() {
            if labels.dimensions() != (frame.width, frame.height) {
                return Err(PixelClassifierError::SizeMismatch {
                    index,
                    expected: (frame.width, frame.height),
                    got: labels.dimensions(),
                });
            }
            let (cx, cy, f) = cell_features(frame, config.block);
            let l = cell_labels(labels, config.block, cx, cy);
            for (x, y) in f.into_iter().zip(l) {
                if (y as usize) < classes {
                    features.push(x);
                    targets.push(y);
                }
            }
        }
        if features.is_empty() || classes == 0 {
            return Err(PixelClassifierError::NoSamples);
        }
        let step = features.len().div_ceil(config.max_samples.max(1));
        let features: Vec<[f32; FEATURES]> = features.into_iter().step_by(step).collect();
        let targets: Vec<u8> = targets.into_iter().step_by(step).collect();
        let n = features.len() as f32;
        let mut mean = vec![0.0f32; FEATURES];
        for x in &features {
            for (m, v) in mean.iter_mut().zip(x) {
                *m += v / n;
            }
        }
        let mut scale = vec![0.0f32; FEATURES];
        for x in &features {
            for ((s, v), m) in scale.iter_mut().zip(x).zip(&mean) {
                *s += (v - m) * (v - m) / n;
            }
        }
        scale
            .iter_mut()
            .for_each(|s| *s = if *s > 0.0 { 1.0 / s.sqrt() } else { 0.0 });
        let standard: Vec<[f32; FEATURES]> = features
            .iter()
            .map(|x| {
                let mut z = [0.0f32; FEATURES];
                for k in 0..FEATURES {
                    z[k] = (x[k] - mean[k]) * scale[k];
                }
                z
            })
            .collect();
        let stride = FEATURES + 1;
        let mut weights = vec![0.0f32; classes * stride];
        let mut gradient = vec![0.0f32; classes * stride];
        let mut probs = vec![0.0f32; classes];
        for _ in 0..config.iterations {
            gradient.iter_mut().for_each(|g| *g = 0.0);
            for (z, &t) in standard.iter().zip(&targets) {
                softmax(&weights, z, classes, &mut probs);
                for c in 0..classes {
                    let err = probs[c] - f32::from(c == t as usize);
                    let row = &mut gradient[c * stride..(c + 1) * stride];
                    for k in 0..FEATURES {
                        row[k] += err * z[k];
                    }
                    row[FEATURES] += err;
                }
            }
            for (w, g) in weights.iter_mut().zip(&gradient) {
                *w -= config.step * (g / n + config.l2 * *w);
            }
        }
        let mut classifier = PixelClassifier {
            config: *config,
            classes,
            mean,
            scale,
            weights,
            training_accuracy: 0.0,
        };
        let right = standard
            .iter()
            .zip(&targets)
            .filter(|(z, &t)| classifier.best(z) == t)
            .count();
        classifier.training_accuracy = right as f32 / n;
        Ok(classifier)
    }

    fn best(&self, z: &[f32; FEATURES]) -> u8 {
        let stride = FEATURES + 1;
        (0..self.classes)
            .map(|c| {
                let w = &self.weights[c * stride..(c + 1) * stride];
                let s: f32 =
                    w[..FEATURES].iter().zip(z).map(|(a, b)| a * b).sum::<f32>() + w[FEATURES];
                (c, s)
            })
            .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)))
            .map_or(0, |(c, _)| c as u8)
    }

    /// The label map of a frame (the frame's size; pixels past the last whole cell take the
    /// nearest cell's class).
    /// Bytes of its numbers (standardisation and weights).
    pub fn bytes(&self) -> usize {
        4 * (self.mean.len() + self.scale.len() + self.weights.len())
    }

    pub fn predict(&self, frame: &Frame) -> GrayImage {
        let block = self.config.block.max(1);
        let (cx, cy, features) = cell_features(frame, block);
        let classes: Vec<u8> = features
            .iter()
            .map(|x| {
                let mut z = [0.0f32; FEATURES];
                for k in 0..FEATURES {
                    z[k] = (x[k] - self.mean[k]) * self.scale[k];
                }
                self.best(&z)
            })
            .collect();
        GrayImage::from_fn(frame.width, frame.height, |x, y| {
            if cx == 0 || cy == 0 {
                return image::Luma([0]);
            }
            let bx = (x / block).min(cx - 1);
            let by = (y / block).min(cy - 1);
            image::Luma([classes[(by * cx + bx) as usize]])
        })
    }
}

fn softmax(weights: &[f32], z: &[f32; FEATURES], classes: usize, out: &mut [f32]) {
    let stride = FEATURES + 1;
    let mut top = f32::NEG_INFINITY;
    for c in 0..classes {
        let w = &weights[c * stride..(c + 1) * stride];
        out[c] = w[..FEATURES].iter().zip(z).map(|(a, b)| a * b).sum::<f32>() + w[FEATURES];
        top = top.max(out[c]);
    }
    let mut total = 0.0;
    for v in out.iter_mut().take(classes) {
        *v = (*v - top).exp();
        total += *v;
    }
    for v in out.iter_mut().take(classes) {
        *v /= total;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Blue sky above, green ground below, a red box in the middle.
    fn scene(w: u32, h: u32, shift: u32) -> (Frame, GrayImage) {
        let mut data = Vec::new();
        let labels = GrayImage::from_fn(w, h, |x, y| {
            let class = if (w / 3 + shift..w / 3 + shift + w / 4).contains(&x)
                && (h / 3..2 * h / 3).contains(&y)
            {
                2
            } else if y < h / 2 {
                0
            } else {
                1
            };
            image::Luma([class])
        });
        for y in 0..h {
            for x in 0..w {
                let c = match labels.get_pixel(x, y).0[0] {
                    0 => [0.3, 0.5, 0.9],
                    1 => [0.2, 0.6, 0.2],
                    _ => [0.9, 0.1, 0.1],
                };
                data.extend_from_slice(&c);
            }
        }
        (Frame::new(w, h, 3, data).unwrap(), labels)
    }

    #[test]
    fn learns_separable_classes_and_labels_a_new_frame() {
        let (f1, l1) = scene(64, 48, 0);
        let (f2, l2) = scene(64, 48, 8);
        let classifier = PixelClassifier::train(
            &[(&f1, &l1), (&f2, &l2)],
            3,
            &PixelClassifierConfig::default(),
        )
        .unwrap();
        assert!(
            classifier.training_accuracy > 0.97,
            "{}",
            classifier.training_accuracy
        );
        let (f3, l3) = scene(64, 48, 4);
        let predicted = classifier.predict(&f3);
        assert_eq!(predicted.dimensions(), (64, 48));
        let right = predicted
            .pixels()
            .zip(l3.pixels())
            .filter(|(a, b)| a.0[0] == b.0[0])
            .count();
        assert!(right as f32 / (64.0 * 48.0) > 0.9);
        // Deterministic.
        let again = PixelClassifier::train(
            &[(&f1, &l1), (&f2, &l2)],
            3,
            &PixelClassifierConfig::default(),
        )
        .unwrap();
        assert_eq!(again.predict(&f3), predicted);
    }

    #[test]
    fn bad_input_is_refused() {
        let (f1, _) = scene(64, 48, 0);
        let wrong = GrayImage::new(10, 10);
        assert!(matches!(
            PixelClassifier::train(&[(&f1, &wrong)], 3, &PixelClassifierConfig::default()),
            Err(PixelClassifierError::SizeMismatch { index: 0, .. })
        ));
        assert_eq!(
            PixelClassifier::train(&[], 3, &PixelClassifierConfig::default()),
            Err(PixelClassifierError::NoSamples)
        );
    }
}
