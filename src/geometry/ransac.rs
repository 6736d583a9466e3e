//! Seeded RANSAC: a homography from 4-pair samples, else an affine map from 3-pair samples, each
//! refitted by least squares on its inliers.
//!
//! A sample is kept only if its model is plausible for the template frame
//! ([`PlanarModel::is_plausible`]); the best model is the one with the most inliers (pairs that it
//! maps within `threshold_px` of their query point), and the number of rounds shrinks as the
//! inlier fraction found grows (the usual `log(1 - confidence) / log(1 - w^s)`). The same seed
//! gives the same model.

use rand::seq::index::sample;
use rand::SeedableRng;

use super::matching::{match_features, MatchConfig};
use super::model::{ModelKind, Pair, PlanarModel};
use super::{GeometryError, LocalFeatures};

/// How RANSAC samples and what it accepts.
#[derive(Debug, Clone, PartialEq)]
pub struct RansacConfig {
    /// Most sampling rounds per model kind.
    pub max_rounds: usize,
    /// A pair is an inlier if the model maps its template point within this many query pixels.
    pub threshold_px: f64,
    /// A model is verified with at least this many inliers.
    pub min_inliers: usize,
    /// Rounds stop once a model this likely to be the best has been seen.
    pub confidence: f64,
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            max_rounds: 1000,
            threshold_px: 3.0,
            min_inliers: 12,
            confidence: 0.999,
            seed: 11,
        }
    }
}

/// A verified model with its support.
#[derive(Debug, Clone, PartialEq)]
pub struct Verification {
    pub model: PlanarModel,
    /// Indices (into the pairs given) of the inliers.
    pub inliers: Vec<usize>,
    /// Mean distance, in query pixels, from the mapped template point to the query point, over
    /// the inliers.
    pub mean_error_px: f64,
    /// Sampling rounds run, over both model kinds.
    pub rounds: usize,
}

fn inliers_of(model: &PlanarModel, pairs: &[Pair], threshold: f64) -> Vec<usize> {
    (0..pairs.len())
        .filter(|&i| model.error(&pairs[i]) <= threshold)
        .collect()
}

/// Twice the area of a triangle: a sample with a (near) collinear triple is degenerate.
fn spans(a: (f64, f64), b: (f64, f64), c: (f64, f64)) -> bool {
    ((b.0 - a.0) * (c.1 - a.1) - (b.1 - a.1) * (c.0 - a.0)).abs() > 1.0
}

fn degenerate(sample: &[Pair]) -> bool {
    let n = sample.len();
    for i in 0..n {
        for j in i + 1..n {
            for k in j + 1..n {
                let (a, b, c) = (sample[i], sample[j], sample[k]);
                if !spans(a.0, b.0, c.0) || !spans(a.1, b.1, c.1) {
                    return true;
                }
            }
        }
    }
    false
}

/// A least-squares fit of one model kind.
type Fit = fn(&[Pair]) -> Option<PlanarModel>;

struct Best {
    model: PlanarModel,
    inliers: Vec<usize>,
}

/// RANSAC for one model kind; returns the best plausible model (refitted) and the rounds run.
fn search(
    pairs: &[Pair],
    kind: ModelKind,
    frame: (f64, f64),
    config: &RansacConfig,
    rng: &mut rand::rngs::StdRng,
) -> (Option<Best>, usize) {
    let (size, fit_sample, fit): (usize, Fit, Fit) = match kind {
        ModelKind::Homography => (
            4,
            PlanarModel::fit_homography_through_4,
            PlanarModel::fit_homography,
        ),
        ModelKind::Affine => (3, PlanarModel::fit_affine, PlanarModel::fit_affine),
    };
    if pairs.len() < size.max(config.min_inliers) {
        return (None, 0);
    }
    let mut best: Option<Best> = None;
    let mut needed = config.max_rounds;
    let mut rounds = 0;
    while rounds < needed {
        rounds += 1;
        let picked: Vec<Pair> = sample(rng, pairs.len(), size)
            .iter()
            .map(|i| pairs[i])
            .collect();
        if degenerate(&picked) {
            continue;
        }
        let Some(model) = fit_sample(&picked).filter(|m| m.is_plausible(frame.0, frame.1)) else {
            continue;
        };
        let inliers = inliers_of(&model, pairs, config.threshold_px);
        if best
            .as_ref()
            .is_none_or(|b| inliers.len() > b.inliers.len())
        {
            let w = inliers.len() as f64 / pairs.len() as f64;
            let miss = 1.0 - w.powi(size as i32);
            if miss <= 0.0 {
                needed = rounds;
            } else if miss < 1.0 {
                let wanted = ((1.0 - config.confidence).ln() / miss.ln()).ceil();
                needed = needed.min(wanted.max(1.0) as usize).max(rounds);
            }
            best = Some(Best { model, inliers });
        }
    }
    // Refit on the inliers; kept only if it holds at least as many.
    let best = best.map(|b| {
        let support: Vec<Pair> = b.inliers.iter().map(|&i| pairs[i]).collect();
        match fit(&support).filter(|m| m.is_plausible(frame.0, frame.1)) {
            Some(refit) => {
                let inliers = inliers_of(&refit, pairs, config.threshold_px);
                if inliers.len() >= b.inliers.len() {
                    Best {
                        model: refit,
                        inliers,
                    }
                } else {
                    b
                }
            }
            None => b,
        }
    });
    (best, rounds)
}

/// Verifies `pairs` (template pixel, query pixel) of a `frame` = (width, height) template: a
/// homography with at least `min_inliers` inliers, else such an affine map, else `None`.
pub fn estimate(
    pairs: &[Pair],
    frame: (f64, f64),
    config: &RansacConfig,
) -> Result<Option<Verification>, GeometryError> {
    if !(config.threshold_px > 0.0 && config.threshold_px.is_finite()) {
        return Err(GeometryError::Invalid(format!(
            "threshold_px must be positive, not {}",
            config.threshold_px
        )));
    }
    if !(0.0..1.0).contains(&config.confidence) || config.max_rounds == 0 || config.min_inliers < 4
    {
        return Err(GeometryError::Invalid(
            "confidence must be in [0, 1), max_rounds >= 1 and min_inliers >= 4".into(),
        ));
    }
    if pairs
        .iter()
        .any(|((a, b), (c, d))| ![a, b, c, d].iter().all(|v| v.is_finite()))
    {
        return Err(GeometryError::Invalid("a point is not finite".into()));
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(config.seed);
    let mut rounds = 0;
    for kind in [ModelKind::Homography, ModelKind::Affine] {
        let (best, ran) = search(pairs, kind, frame, config, &mut rng);
        rounds += ran;
        if let Some(best) = best.filter(|b| b.inliers.len() >= config.min_inliers) {
            let mean_error_px = best
                .inliers
                .iter()
                .map(|&i| best.model.error(&pairs[i]))
                .sum::<f64>()
                / best.inliers.len() as f64;
            return Ok(Some(Verification {
                model: best.model,
                inliers: best.inliers,
                mean_error_px,
                rounds,
            }));
        }
    }
    Ok(None)
}

/// Matches `query` to `template` and verifies the matches: where the template frame is in the
/// query frame, or `None` when no model has enough support.
pub fn verify(
    template: &LocalFeatures,
    query: &LocalFeatures,
    matching: &MatchConfig,
    config: &RansacConfig,
) -> Result<Option<Verification>, GeometryError> {
    let pairs: Vec<Pair> = match_features(query, template, matching)
        .iter()
        .map(|m| {
            let t = template.keypoints[m.template];
            let q = query.keypoints[m.query];
            (
                (f64::from(t.x), f64::from(t.y)),
                (f64::from(q.x), f64::from(q.y)),
            )
        })
        .collect();
    estimate(
        &pairs,
        (f64::from(template.width), f64::from(template.height)),
        config,
    )
}
