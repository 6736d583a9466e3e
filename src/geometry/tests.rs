//! Verification on frames with a known answer, and the model fits against solvers written
//! another way.

use image::{GrayImage, Luma};
use imageproc::drawing::{draw_filled_circle_mut, draw_filled_rect_mut};
use imageproc::geometric_transformations::{warp, Interpolation, Projection};
use imageproc::rect::Rect;
use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::model::{dlt_normal_matrix, dlt_unit_vector, Pair};
use super::ransac::estimate;
use super::*;

/// A frame of random grey rectangles and discs: corners everywhere, none repeated.
fn texture(seed: u64, width: u32, height: u32) -> GrayImage {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut image = GrayImage::from_pixel(width, height, Luma([128]));
    for _ in 0..(width * height / 500) {
        let (x, y) = (
            rng.random_range(-10..width as i32),
            rng.random_range(-10..height as i32),
        );
        let level = Luma([rng.random::<u8>()]);
        if rng.random_bool(0.5) {
            let rect = Rect::at(x, y).of_size(rng.random_range(5..40), rng.random_range(5..40));
            draw_filled_rect_mut(&mut image, rect, level);
        } else {
            draw_filled_circle_mut(&mut image, (x, y), rng.random_range(3..16), level);
        }
    }
    imageproc::filter::gaussian_blur_f32(&image, 0.7)
}

/// A mild view change: rotation, scale, shift and some perspective.
const TRUE_H: [f32; 9] = [
    0.93, -0.10, 24.0, //
    0.08, 0.96, 10.0, //
    0.00012, -0.00008, 1.0,
];

fn map(h: &[f32; 9], (x, y): (f64, f64)) -> (f64, f64) {
    let h = h.map(f64::from);
    let w = h[6] * x + h[7] * y + h[8];
    (
        (h[0] * x + h[1] * y + h[2]) / w,
        (h[3] * x + h[4] * y + h[5]) / w,
    )
}

fn mean_corner_error(model: &PlanarModel, truth: &[f32; 9], width: f64, height: f64) -> f64 {
    let corners = [(0.0, 0.0), (width, 0.0), (width, height), (0.0, height)];
    corners
        .iter()
        .map(|&c| {
            let (ex, ey) = model.apply(c).unwrap_or((f64::INFINITY, 0.0));
            let (tx, ty) = map(truth, c);
            (ex - tx).hypot(ey - ty)
        })
        .sum::<f64>()
        / 4.0
}

fn verified(
    template: &GrayImage,
    query: &GrayImage,
) -> Result<Option<Verification>, GeometryError> {
    let config = FeatureConfig::default();
    verify(
        &detect(template, &config)?,
        &detect(query, &config)?,
        &MatchConfig::default(),
        &RansacConfig::default(),
    )
}

#[test]
fn a_frame_warped_by_a_known_homography_is_recovered_within_a_pixel() -> Result<(), GeometryError> {
    let template = texture(1, 320, 240);
    let projection = Projection::from_matrix(TRUE_H).ok_or(GeometryError::Featureless)?;
    let query = warp(&template, &projection, Interpolation::Bilinear, Luma([128]));
    let found = verified(&template, &query)?.ok_or(GeometryError::Featureless)?;
    assert_eq!(found.model.kind, ModelKind::Homography);
    let error = mean_corner_error(&found.model, &TRUE_H, 320.0, 240.0);
    assert!(
        error < 1.0,
        "mean corner error {error:.3} px with {} inliers",
        found.inliers.len()
    );
    assert!(found.inliers.len() >= 50, "{} inliers", found.inliers.len());
    assert!(found.mean_error_px < 1.5, "{}", found.mean_error_px);
    Ok(())
}

#[test]
fn a_rectangle_maps_through_the_model_and_not_across_its_horizon() -> Result<(), GeometryError> {
    let model = PlanarModel {
        kind: ModelKind::Homography,
        matrix: TRUE_H.map(f64::from),
    };
    let corners = model
        .map_rectangle(100.0, 80.0, 60.0, 40.0)
        .ok_or(GeometryError::Featureless)?;
    let truth =
        [(100.0, 80.0), (160.0, 80.0), (160.0, 120.0), (100.0, 120.0)].map(|c| map(&TRUE_H, c));
    for (found, expected) in corners.iter().zip(truth) {
        assert!((found.0 - expected.0).hypot(found.1 - expected.1) < 1e-9);
    }
    // A homography whose horizon (w = 0) is the line x = 50: a rectangle across it has no image.
    let tilted = PlanarModel {
        kind: ModelKind::Homography,
        matrix: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, -0.02, 0.0, 1.0],
    };
    assert!(tilted.map_rectangle(10.0, 10.0, 20.0, 20.0).is_some());
    assert!(tilted.map_rectangle(40.0, 10.0, 20.0, 20.0).is_none());
    Ok(())
}

#[test]
fn unrelated_frames_give_no_verified_model() -> Result<(), GeometryError> {
    for seed in 2..6 {
        let found = verified(&texture(seed, 320, 240), &texture(seed + 100, 320, 240))?;
        assert!(found.is_none(), "seed {seed}: {found:?}");
    }
    Ok(())
}

#[test]
fn fixed_seeds_give_the_same_features_and_model() -> Result<(), GeometryError> {
    let template = texture(7, 256, 192);
    let projection = Projection::from_matrix(TRUE_H).ok_or(GeometryError::Featureless)?;
    let query = warp(&template, &projection, Interpolation::Bilinear, Luma([128]));
    let config = FeatureConfig::default();
    assert_eq!(detect(&template, &config)?, detect(&template, &config)?);
    assert_eq!(verified(&template, &query)?, verified(&template, &query)?);
    Ok(())
}

#[test]
fn tiny_uniform_and_huge_frames_give_typed_errors() {
    let config = FeatureConfig::default();
    assert!(matches!(
        detect(&GrayImage::new(40, 300), &config),
        Err(GeometryError::TooSmall { min: 64, .. })
    ));
    assert_eq!(
        detect(&GrayImage::from_pixel(200, 150, Luma([90])), &config),
        Err(GeometryError::Featureless)
    );
    assert!(matches!(
        detect(&GrayImage::new(4100, 64), &config),
        Err(GeometryError::TooLarge { max: 4096, .. })
    ));
    let none = FeatureConfig {
        max_keypoints: 0,
        ..config
    };
    assert!(matches!(
        detect(&texture(1, 100, 100), &none),
        Err(GeometryError::Invalid(_))
    ));
    let nan: Vec<Pair> = vec![((f64::NAN, 0.0), (0.0, 0.0)); 20];
    assert!(matches!(
        estimate(&nan, (100.0, 100.0), &RansacConfig::default()),
        Err(GeometryError::Invalid(_))
    ));
    // Too few pairs for any model: no verification, not an error.
    let few: Vec<Pair> = (0..5)
        .map(|i| ((i as f64, 2.0 * i as f64), (i as f64, 0.0)))
        .collect();
    assert_eq!(
        estimate(&few, (100.0, 100.0), &RansacConfig::default()),
        Ok(None)
    );
}

#[test]
fn stored_features_read_back_and_corrupt_bytes_are_refused() -> Result<(), GeometryError> {
    let features = detect(&texture(3, 160, 120), &FeatureConfig::default())?;
    let bytes = features.to_bytes();
    let back = LocalFeatures::from_bytes(&bytes)?;
    assert_eq!(back.descriptors, features.descriptors);
    assert_eq!(back.len(), features.len());
    assert!(back
        .keypoints
        .iter()
        .zip(&features.keypoints)
        .all(|(a, b)| (a.x, a.y) == (b.x, b.y)));
    assert!(LocalFeatures::from_bytes(&bytes[..bytes.len() - 1]).is_err());
    assert!(LocalFeatures::from_bytes(&bytes[..5]).is_err());
    Ok(())
}

#[test]
fn an_affine_view_with_outliers_is_recovered_and_three_points_fit_only_an_affine_map() {
    // Pairs related by an affine map, with a third of them outliers: both kinds explain the
    // inliers, the homography is tried first, and either way the map is recovered.
    let truth = [1.1, 0.2, 5.0, -0.1, 0.9, -3.0, 0.0, 0.0, 1.0];
    let mut rng = StdRng::seed_from_u64(5);
    let pairs: Vec<Pair> = (0..60)
        .map(|i| {
            let p = (rng.random_range(0.0..200.0), rng.random_range(0.0..150.0));
            let q = if i % 3 == 0 {
                (rng.random_range(0.0..200.0), rng.random_range(0.0..150.0))
            } else {
                map(&truth.map(|v: f64| v as f32), p)
            };
            (p, q)
        })
        .collect();
    let found = estimate(&pairs, (200.0, 150.0), &RansacConfig::default())
        .ok()
        .flatten();
    let found = found.expect("a model");
    assert!(found.inliers.len() >= 40);
    assert!(mean_corner_error(&found.model, &truth.map(|v| v as f32), 200.0, 150.0) < 0.05);
    // Three points only fit an affine map.
    let affine = PlanarModel::fit_affine(
        &pairs[1..3]
            .iter()
            .chain(&pairs[4..5])
            .copied()
            .collect::<Vec<_>>(),
    );
    assert_eq!(affine.map(|m| m.kind), Some(ModelKind::Affine));
}

/// The algebraic DLT objective `hᵀ AᵀA h` of a unit vector.
fn algebraic(ata: &[[f64; 9]; 9], h: &[f64; 9]) -> f64 {
    (0..9)
        .map(|i| (0..9).map(|j| h[i] * ata[i][j] * h[j]).sum::<f64>())
        .sum()
}

fn random_homography(rng: &mut StdRng) -> [f64; 9] {
    [
        1.0 + rng.random_range(-0.2..0.2),
        rng.random_range(-0.2..0.2),
        rng.random_range(-30.0..30.0),
        rng.random_range(-0.2..0.2),
        1.0 + rng.random_range(-0.2..0.2),
        rng.random_range(-30.0..30.0),
        rng.random_range(-0.0005..0.0005),
        rng.random_range(-0.0005..0.0005),
        1.0,
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Exact correspondences of a random homography: the fit recovers it, and on 4 points it
    /// agrees with an 8x8 linear solve with `h33 = 1` (the problem written another way).
    #[test]
    fn the_homography_fit_recovers_exact_views_and_agrees_with_a_linear_solve(seed in 0u64..10_000) {
        let mut rng = StdRng::seed_from_u64(seed);
        let truth = random_homography(&mut rng);
        let truth32 = truth.map(|v| v as f32);
        // The first four in the four corners of the frame (well spread), the rest anywhere.
        let corners = [(10.0, 10.0), (210.0, 10.0), (210.0, 160.0), (10.0, 160.0)];
        let pairs: Vec<Pair> = (0..12)
            .map(|i| {
                let p = match corners.get(i) {
                    Some(&(x, y)) => (x + rng.random_range(0.0..100.0), y + rng.random_range(0.0..70.0)),
                    None => (rng.random_range(0.0..320.0), rng.random_range(0.0..240.0)),
                };
                (p, map(&truth32, p))
            })
            .collect();
        let fitted = PlanarModel::fit_homography(&pairs).expect("a fit");
        for pair in &pairs {
            prop_assert!(fitted.error(pair) < 1e-6, "error {}", fitted.error(pair));
        }
        let four: Vec<Pair> = pairs[..4].to_vec();
        // Four points of which three are nearly collinear pin a homography down badly for any
        // solver; such draws say nothing about this one.
        let area = |a: (f64, f64), b: (f64, f64), c: (f64, f64)| {
            ((b.0 - a.0) * (c.1 - a.1) - (b.1 - a.1) * (c.0 - a.0)).abs() / 2.0
        };
        prop_assume!((0..4).all(|skip| {
            let rest: Vec<(f64, f64)> = (0..4).filter(|&i| i != skip).map(|i| four[i].0).collect();
            area(rest[0], rest[1], rest[2]) > 3000.0
        }));
        let ours = PlanarModel::fit_homography(&four).expect("a fit");
        let probes = [(10.0, 10.0), (300.0, 20.0), (160.0, 120.0), (30.0, 230.0)];
        for &probe in &probes {
            let (ax, ay) = ours.apply(probe).expect("finite");
            let (tx, ty) = map(&truth32, probe);
            prop_assert!((ax - tx).hypot(ay - ty) < 1e-4 * (1.0 + tx.hypot(ty)),
                "4 points, {probe:?}: ({ax}, {ay}) against the truth ({tx}, {ty})");
        }
        // The same 4-point problem solved another way: h33 = 1 and the 8 other entries from
        // the 8x8 linear system by elimination (the path RANSAC's samples take; imageproc's
        // control-point solver does the same in f32, which loses several pixels on some draws).
        let through = PlanarModel::fit_homography_through_4(&four).expect("a solution");
        for &probe in &probes {
            let (ax, ay) = ours.apply(probe).expect("finite");
            let (bx, by) = through.apply(probe).expect("finite");
            prop_assert!((ax - bx).hypot(ay - by) < 1e-6 * (1.0 + bx.hypot(by)),
                "{probe:?}: DLT ({ax}, {ay}), elimination ({bx}, {by})");
        }
    }

    /// With noisy correspondences the DLT step is optimal for its objective: no other unit
    /// vector (random directions, small and large steps) has a smaller algebraic error.
    #[test]
    fn the_dlt_solution_minimises_the_algebraic_error(seed in 0u64..10_000) {
        let mut rng = StdRng::seed_from_u64(seed);
        let truth = random_homography(&mut rng).map(|v| v as f32);
        let pairs: Vec<Pair> = (0..30)
            .map(|_| {
                let p = (rng.random_range(-1.5..1.5), rng.random_range(-1.5..1.5));
                let q = map(&truth, p);
                (p, (q.0 + rng.random_range(-0.05..0.05), q.1 + rng.random_range(-0.05..0.05)))
            })
            .collect();
        let ata = dlt_normal_matrix(&pairs);
        let h = dlt_unit_vector(&pairs).expect("a solution");
        prop_assert!((h.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-9);
        let best = algebraic(&ata, &h);
        let trace: f64 = (0..9).map(|i| ata[i][i]).sum();
        for _ in 0..50 {
            let step = [1e-4, 1e-2, 0.3][rng.random_range(0..3usize)];
            let other: [f64; 9] = std::array::from_fn(|i| h[i] + step * rng.random_range(-1.0..1.0));
            let n = other.iter().map(|v| v * v).sum::<f64>().sqrt();
            let other = other.map(|v| v / n);
            prop_assert!(algebraic(&ata, &other) >= best - 1e-12 * trace,
                "step {step}: {} < {best}", algebraic(&ata, &other));
        }
    }

    /// The affine least squares meets its optimality condition (the residual is orthogonal to
    /// x, y and 1) and equals the centred closed form `A = C_qp C_pp^-1`, `t = q̄ - A p̄`.
    #[test]
    fn the_affine_fit_is_the_least_squares_solution(seed in 0u64..10_000) {
        let mut rng = StdRng::seed_from_u64(seed);
        let pairs: Vec<Pair> = (0..25)
            .map(|_| {
                let p = (rng.random_range(0.0..200.0), rng.random_range(0.0..150.0));
                let q = (0.9 * p.0 + 0.1 * p.1 + 7.0 + rng.random_range(-2.0..2.0),
                         -0.2 * p.0 + 1.05 * p.1 - 4.0 + rng.random_range(-2.0..2.0));
                (p, q)
            })
            .collect();
        let fitted = PlanarModel::fit_affine(&pairs).expect("a fit");
        let m = fitted.matrix;
        for axis in 0..2 {
            let mut gradient = [0.0f64; 3];
            for &((x, y), (u, v)) in &pairs {
                let target = if axis == 0 { u } else { v };
                let row = &m[axis * 3..axis * 3 + 3];
                let r = row[0] * x + row[1] * y + row[2] - target;
                gradient[0] += r * x;
                gradient[1] += r * y;
                gradient[2] += r;
            }
            for g in gradient {
                prop_assert!(g.abs() < 1e-6 * pairs.len() as f64 * 200.0, "gradient {g}");
            }
        }
        let n = pairs.len() as f64;
        let (mx, my) = pairs.iter().fold((0.0, 0.0), |a, p| (a.0 + p.0 .0 / n, a.1 + p.0 .1 / n));
        let (mu, mv) = pairs.iter().fold((0.0, 0.0), |a, p| (a.0 + p.1 .0 / n, a.1 + p.1 .1 / n));
        let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
        let (mut sux, mut suy, mut svx, mut svy) = (0.0, 0.0, 0.0, 0.0);
        for &((x, y), (u, v)) in &pairs {
            let (dx, dy, du, dv) = (x - mx, y - my, u - mu, v - mv);
            sxx += dx * dx; sxy += dx * dy; syy += dy * dy;
            sux += du * dx; suy += du * dy; svx += dv * dx; svy += dv * dy;
        }
        let det = sxx * syy - sxy * sxy;
        let inv = [syy / det, -sxy / det, -sxy / det, sxx / det];
        let a = [sux * inv[0] + suy * inv[2], sux * inv[1] + suy * inv[3],
                 svx * inv[0] + svy * inv[2], svx * inv[1] + svy * inv[3]];
        let t = [mu - a[0] * mx - a[1] * my, mv - a[2] * mx - a[3] * my];
        let closed = [a[0], a[1], t[0], a[2], a[3], t[1]];
        for (k, &c) in closed.iter().enumerate() {
            prop_assert!((m[k] - c).abs() < 1e-7 * (1.0 + c.abs()), "entry {k}: {} vs {c}", m[k]);
        }
    }
}
