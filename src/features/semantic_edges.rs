//! The hierarchical re-ranker's features, read without a CNN (the paper uses ResNet feature maps
//! and a PSP-Net segmenter; neither can be used here):
//!
//! - **Semantic edges** ([`semantic_edges`]): the borders of each static class's regions in a
//!   label map, or, without one, the borders of Canny edges of the gray frame (one class, 0).
//!   Each border becomes a descriptor ([`edge_descriptor`]): P = 64 points taken evenly along
//!   it, the orthonormal Haar transform of the x and of the y sequence, the approximation
//!   coefficient (the mean position) dropped, 128 values L2-normalised. Dropping the mean makes
//!   it invariant to translation; the normalisation, to scale.
//! - **Semantic aggregation** ([`aggregate_by_class`]): the frame's HOG blocks are the dense local
//!   features x_i; per static class c, m_c is the mean of the blocks of c and
//!   H_c = sum_i |x_i - m_c| (element-wise, hard class assignment: p_ic is 1 for the block's
//!   class); H = sum_c H_c / ||H_c||, L2-normalised.

use image::GrayImage;
use imageproc::contours::find_contours;
use imageproc::edges::canny;

use super::Frame;

/// Points sampled along an edge (the paper's P).
pub const EDGE_POINTS: usize = 64;
/// Length of an edge descriptor: the Haar transforms of x and y.
pub const EDGE_DESCRIPTOR_LEN: usize = 2 * EDGE_POINTS;

/// How edges are found and kept.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgeConfig {
    /// A border shorter than this many pixels is noise.
    pub min_points: usize,
    /// The longest `max_edges` borders of a frame are kept.
    pub max_edges: usize,
    /// Canny hysteresis thresholds on the Sobel magnitude of the 0..255 gray frame.
    pub canny_low: f32,
    pub canny_high: f32,
}

impl Default for EdgeConfig {
    fn default() -> Self {
        EdgeConfig {
            min_points: 16,
            max_edges: 32,
            canny_low: 40.0,
            canny_high: 100.0,
        }
    }
}

/// One described edge and its class (0 for edges of a frame without labels).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SemanticEdge {
    pub class: u8,
    pub descriptor: Vec<f32>,
}

/// The 128-value descriptor of an ordered point list (see the module doc); `None` for fewer
/// than 2 points or a curve that is a single point.
pub fn edge_descriptor(points: &[(f32, f32)]) -> Option<Vec<f32>> {
    if points.len() < 2 {
        return None;
    }
    let sample = |k: usize| -> (f32, f32) {
        // Evenly along the point list, endpoints included.
        let t = k as f32 * (points.len() - 1) as f32 / (EDGE_POINTS - 1) as f32;
        let i = (t.floor() as usize).min(points.len() - 2);
        let f = t - i as f32;
        let (a, b) = (points[i], points[i + 1]);
        (a.0 + (b.0 - a.0) * f, a.1 + (b.1 - a.1) * f)
    };
    let mut xs = [0.0f32; EDGE_POINTS];
    let mut ys = [0.0f32; EDGE_POINTS];
    for k in 0..EDGE_POINTS {
        (xs[k], ys[k]) = sample(k);
    }
    haar_in_place(&mut xs);
    haar_in_place(&mut ys);
    // Coefficient 0 is the (scaled) mean: the position of the curve, not its shape.
    xs[0] = 0.0;
    ys[0] = 0.0;
    let mut out: Vec<f32> = xs.iter().chain(ys.iter()).copied().collect();
    let norm = out.iter().map(|v| v * v).sum::<f32>().sqrt();
    if norm.is_nan() || norm <= 1e-6 {
        return None;
    }
    out.iter_mut().for_each(|v| *v /= norm);
    Some(out)
}

/// The full orthonormal Haar transform of a power-of-two-length signal: coefficient 0 is the
/// approximation, then the details from coarse to fine.
fn haar_in_place(signal: &mut [f32]) {
    let mut len = signal.len();
    let mut scratch = vec![0.0f32; len];
    let r = std::f32::consts::FRAC_1_SQRT_2;
    while len > 1 {
        let half = len / 2;
        for i in 0..half {
            let (a, b) = (signal[2 * i], signal[2 * i + 1]);
            scratch[i] = (a + b) * r;
            scratch[half + i] = (a - b) * r;
        }
        signal[..len].copy_from_slice(&scratch[..len]);
        len = half;
    }
}

/// The semantic edges of a frame: with a label map (class ids at the frame's size), the borders
/// of the regions of each class in `classes`; without one, the borders of the Canny edges of the
/// gray frame, all of class 0. The `max_edges` longest are kept, longest first.
pub fn semantic_edges(
    frame: &Frame,
    labels: Option<&GrayImage>,
    classes: &[u8],
    cfg: &EdgeConfig,
) -> Vec<SemanticEdge> {
    let mut borders: Vec<(u8, Vec<(f32, f32)>)> = Vec::new();
    match labels {
        Some(labels) => {
            for &class in classes {
                let mask = GrayImage::from_fn(labels.width(), labels.height(), |x, y| {
                    image::Luma([if labels.get_pixel(x, y).0[0] == class {
                        255
                    } else {
                        0
                    }])
                });
                for contour in find_contours::<i32>(&mask) {
                    borders.push((class, points_of(&contour.points)));
                }
            }
        }
        None => {
            let gray = frame.gray();
            let image = GrayImage::from_fn(gray.width, gray.height, |x, y| {
                let v = gray.data[(y * gray.width + x) as usize];
                image::Luma([(v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8])
            });
            let edges = canny(&image, cfg.canny_low, cfg.canny_high);
            for contour in find_contours::<i32>(&edges) {
                borders.push((0, points_of(&contour.points)));
            }
        }
    }
    borders.retain(|(_, p)| p.len() >= cfg.min_points);
    // Longest first; ties keep discovery order (deterministic).
    borders.sort_by_key(|b| std::cmp::Reverse(b.1.len()));
    borders
        .into_iter()
        .filter_map(|(class, points)| {
            edge_descriptor(&points).map(|descriptor| SemanticEdge { class, descriptor })
        })
        .take(cfg.max_edges)
        .collect()
}

fn points_of(points: &[imageproc::point::Point<i32>]) -> Vec<(f32, f32)> {
    points.iter().map(|p| (p.x as f32, p.y as f32)).collect()
}

/// Fine similarity of a query's edges to a candidate's: the mean over the query's edges of the
/// best cosine with a candidate edge of the same class (0 when the candidate has none), so a
/// query edge is only ever compared within its class (the paper's semantic association).
pub fn edge_similarity(query: &[SemanticEdge], candidate: &[SemanticEdge]) -> f32 {
    if query.is_empty() {
        return 0.0;
    }
    let total: f32 = query
        .iter()
        .map(|q| {
            candidate
                .iter()
                .filter(|c| c.class == q.class)
                .map(|c| {
                    q.descriptor
                        .iter()
                        .zip(&c.descriptor)
                        .map(|(a, b)| a * b)
                        .sum::<f32>()
                })
                .fold(0.0f32, f32::max)
        })
        .sum();
    total / query.len() as f32
}

/// The semantic-aggregation descriptor H (see the module doc) of a frame's local features:
/// `blocks` are the dense descriptors x_i (all of one length), `block_classes` their classes,
/// `classes` the static classes that take part. Classes with no block are skipped; `None` when
/// no class has a block or every H_c is zero.
pub fn aggregate_by_class(
    blocks: &[&[f32]],
    block_classes: &[u8],
    classes: &[u8],
) -> Option<Vec<f32>> {
    let len = blocks.first()?.len();
    let mut h = vec![0.0f32; len];
    let mut any = false;
    for &class in classes {
        let members: Vec<&[f32]> = blocks
            .iter()
            .zip(block_classes)
            .filter(|(_, &c)| c == class)
            .map(|(b, _)| *b)
            .collect();
        if members.is_empty() {
            continue;
        }
        let mut mean = vec![0.0f32; len];
        for m in &members {
            for (a, v) in mean.iter_mut().zip(*m) {
                *a += v;
            }
        }
        mean.iter_mut().for_each(|a| *a /= members.len() as f32);
        let mut hc = vec![0.0f32; len];
        for m in &members {
            for ((a, v), mu) in hc.iter_mut().zip(*m).zip(&mean) {
                *a += (v - mu).abs();
            }
        }
        let norm = hc.iter().map(|v| v * v).sum::<f32>().sqrt();
        if norm > 0.0 {
            for (a, v) in h.iter_mut().zip(&hc) {
                *a += v / norm;
            }
            any = true;
        }
    }
    let norm = h.iter().map(|v| v * v).sum::<f32>().sqrt();
    if !any || norm <= 0.0 {
        return None;
    }
    h.iter_mut().for_each(|v| *v /= norm);
    Some(h)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The border of an axis-aligned square, clockwise from its top-left corner.
    fn square(x0: f32, y0: f32, side: f32) -> Vec<(f32, f32)> {
        let n = 16;
        let mut out = Vec::new();
        for k in 0..n {
            out.push((x0 + side * k as f32 / n as f32, y0));
        }
        for k in 0..n {
            out.push((x0 + side, y0 + side * k as f32 / n as f32));
        }
        for k in 0..n {
            out.push((x0 + side - side * k as f32 / n as f32, y0 + side));
        }
        for k in 0..n {
            out.push((x0, y0 + side - side * k as f32 / n as f32));
        }
        out
    }

    fn cosine(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| x * y).sum()
    }

    #[test]
    fn a_squares_descriptor_is_invariant_to_translation_and_scale() {
        let a = edge_descriptor(&square(10.0, 10.0, 20.0)).unwrap();
        let moved = edge_descriptor(&square(55.0, 3.0, 20.0)).unwrap();
        let scaled = edge_descriptor(&square(10.0, 10.0, 60.0)).unwrap();
        assert_eq!(a.len(), EDGE_DESCRIPTOR_LEN);
        assert!((cosine(&a, &moved) - 1.0).abs() < 1e-5);
        assert!((cosine(&a, &scaled) - 1.0).abs() < 1e-5);
        let norm: f32 = a.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5);
        // A different shape is not the square.
        let line: Vec<(f32, f32)> = (0..64).map(|k| (k as f32, 0.5 * k as f32)).collect();
        let l = edge_descriptor(&line).unwrap();
        assert!(cosine(&a, &l) < 0.9);
        assert!(edge_descriptor(&[(1.0, 1.0)]).is_none());
        assert!(edge_descriptor(&[(1.0, 1.0), (1.0, 1.0)]).is_none());
    }

    #[test]
    fn haar_is_orthonormal() {
        let mut s: Vec<f32> = (0..64).map(|i| ((i * 7) % 13) as f32).collect();
        let energy: f32 = s.iter().map(|v| v * v).sum();
        let mean = s.iter().sum::<f32>() / 64.0;
        haar_in_place(&mut s);
        let after: f32 = s.iter().map(|v| v * v).sum();
        assert!((energy - after).abs() < 1e-2 * energy);
        assert!((s[0] - mean * 8.0).abs() < 1e-3);
    }

    #[test]
    fn labelled_edges_follow_the_regions_and_are_deterministic() {
        // A 40x30 label map: class 2 in a rectangle, class 1 elsewhere.
        let labels = GrayImage::from_fn(40, 30, |x, y| {
            image::Luma([if (10..30).contains(&x) && (5..20).contains(&y) {
                2
            } else {
                1
            }])
        });
        let frame = Frame::zeros(40, 30, 1);
        let cfg = EdgeConfig::default();
        let edges = semantic_edges(&frame, Some(&labels), &[2], &cfg);
        assert_eq!(edges.len(), 1);
        assert_eq!(edges[0].class, 2);
        assert_eq!(edges[0].descriptor.len(), EDGE_DESCRIPTOR_LEN);
        assert_eq!(semantic_edges(&frame, Some(&labels), &[2], &cfg), edges);
        // Matching only within a class.
        let other_class = vec![SemanticEdge {
            class: 3,
            descriptor: edges[0].descriptor.clone(),
        }];
        assert!((edge_similarity(&edges, &edges) - 1.0).abs() < 1e-5);
        assert_eq!(edge_similarity(&edges, &other_class), 0.0);
        assert_eq!(edge_similarity(&[], &edges), 0.0);
    }

    #[test]
    fn unlabelled_frames_use_canny_edges() {
        // A bright square on black: its Canny edges form a closed border.
        let frame = Frame::gray_from_fn(48, 48, |x, y| {
            if (12..36).contains(&x) && (12..36).contains(&y) {
                1.0
            } else {
                0.0
            }
        });
        let edges = semantic_edges(&frame, None, &[], &EdgeConfig::default());
        assert!(!edges.is_empty());
        assert!(edges.iter().all(|e| e.class == 0));
        let flat = Frame::gray_from_fn(48, 48, |_, _| 0.5);
        assert!(semantic_edges(&flat, None, &[], &EdgeConfig::default()).is_empty());
    }

    #[test]
    fn aggregation_is_per_class_residuals() {
        let a = [1.0f32, 0.0];
        let b = [0.0f32, 1.0];
        let c = [0.5f32, 0.5];
        let blocks: Vec<&[f32]> = vec![&a, &b, &c, &c];
        // Class 1: a and b (mean 0.5, 0.5, residuals 1, 1); class 2: c and c (residual 0: skipped).
        let h = aggregate_by_class(&blocks, &[1, 1, 2, 2], &[1, 2]).unwrap();
        let r = std::f32::consts::FRAC_1_SQRT_2;
        assert!((h[0] - r).abs() < 1e-6 && (h[1] - r).abs() < 1e-6);
        assert!(aggregate_by_class(&blocks, &[2, 2, 2, 2], &[2]).is_some());
        assert!(aggregate_by_class(&blocks, &[1, 1, 2, 2], &[5]).is_none());
        assert!(aggregate_by_class(&[], &[], &[1]).is_none());
    }
}
