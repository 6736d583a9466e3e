//! Calibrated confidence: the probability that an answer is right, learned from the map itself.
//!
//! At retrain, each scene of a multi-condition place is queried against the map without that
//! scene's condition (leave-one-condition-out), giving [`CalibrationSample`]s of
//! `(score, margin, correct)`. [`fit_calibration`] turns them into a [`Calibration`]:
//!
//! 1. **Direction.** A logistic regression of `correct` on `(score, margin)` with an intercept,
//!    fitted by Newton's method on standardised inputs with a small L2 penalty
//!    ([`L2_PENALTY`]) on the two slopes. Both slopes are constrained to be `>= 0`, so confidence
//!    can never fall when the score or the margin rises: the fit is the best of the
//!    unconstrained fit and the fits with one or both slopes fixed at 0 that respect the
//!    constraint (for a convex problem this is the exact constrained optimum). The ordering key
//!    is `z = score_slope * score + margin_slope * margin` (the intercept does not change order).
//! 2. **Probabilities.** Isotonic regression (pool-adjacent-violators) of `correct` against `z`;
//!    each pooled block of `n` samples with `k` correct is smoothed to `(k + 1) / (n + 2)` (and
//!    blocks are pooled again where smoothing breaks the order), so no confidence is exactly 0
//!    or 1. Confidence is piecewise linear between block centres (mean `z` of the block) and flat
//!    beyond the ends, hence non-decreasing in `z`, in `score` and in `margin`.
//!
//! The module also holds the calibration metrics: [`reliability_bins`] and
//! [`expected_calibration_error`]. It knows nothing of HTTP or storage.

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// L2 penalty on the two *standardised* slopes of the logistic fit (the intercept is not
/// penalised), as in `-loglik + L2_PENALTY / 2 * |slopes|^2`.
///
/// 1.0 is a unit-Gaussian prior on "log-odds change per standard deviation of the input": it is
/// negligible against the likelihood of the >= 50 samples a fit requires, and only matters when
/// the classes are (nearly) separable, where it keeps the slopes finite.
pub const L2_PENALTY: f64 = 1.0;

/// `min_confidence` of an [`AcceptanceRule`] that accepts nothing: above every confidence (which
/// lie in (0, 1)) yet finite, so the rule survives a JSON round trip.
pub const ACCEPT_NOTHING: f32 = f32::MAX;

/// Newton iterations before giving up on further improvement (each is a 3x3 solve).
const MAX_NEWTON_ITERATIONS: usize = 100;

/// One leave-one-condition-out query: its best score, its margin over the runner-up place, and
/// whether the best place was the right one.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct CalibrationSample {
    /// Cosine of the best place, in [-1, 1].
    pub score: f32,
    /// Best score minus the runner-up place's score (`score` itself without a runner-up).
    pub margin: f32,
    /// Whether the best place was the query's own place.
    pub correct: bool,
}

/// How much evidence a fit needs.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(default)]
pub struct CalibrationParams {
    /// Minimum number of samples.
    pub min_samples: usize,
    /// Minimum number of correct samples, and also of wrong samples.
    pub min_each: usize,
}

impl Default for CalibrationParams {
    /// `min_samples = 50`, `min_each = 5`: below ~50 samples the isotonic curve has only a few
    /// blocks and the precision threshold moves by several points per sample; with fewer than 5
    /// samples of either class the direction of the logistic fit is essentially the prior.
    fn default() -> Self {
        CalibrationParams {
            min_samples: 50,
            min_each: 5,
        }
    }
}

/// Why a calibration could not be fitted or used.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum CalibrationError {
    #[error(
        "too few calibration samples: {samples} ({correct} correct, {wrong} wrong); \
         need {min_samples} with at least {min_each} of each"
    )]
    TooFewSamples {
        samples: usize,
        correct: usize,
        wrong: usize,
        min_samples: usize,
        min_each: usize,
    },
    #[error("calibration sample {index} has a non-finite score or margin")]
    NonFinite { index: usize },
    #[error("target precision {0} is outside (0, 1]")]
    InvalidTarget(f64),
}

/// One knot of the isotonic curve: the mean `z` of a pooled block and its smoothed confidence.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct IsotonicKnot {
    pub z: f64,
    pub confidence: f64,
}

/// One distinct confidence of the fitted samples, with how many samples have at least that
/// confidence and how many of those are correct (the precision/recall curve of the fit).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct OperatingPoint {
    pub min_confidence: f32,
    pub accepted: usize,
    pub correct: usize,
}

/// A fitted calibration: `(score, margin)` to the probability that the answer is right.
///
/// Holds one [`OperatingPoint`] per distinct confidence of the fitted samples (at most one per
/// sample), so that [`Calibration::threshold_for_precision`] can be answered for any target
/// without the samples.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Calibration {
    score_slope: f64,
    margin_slope: f64,
    /// Logistic intercept in original units; informative only (ordering ignores it).
    intercept: f64,
    /// Strictly increasing in `z`, non-decreasing in confidence, all confidences in (0, 1).
    knots: Vec<IsotonicKnot>,
    /// By `min_confidence` descending; `accepted` and `correct` cumulative.
    curve: Vec<OperatingPoint>,
    samples: usize,
    correct: usize,
}

/// What to show about a calibration.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct CalibrationSummary {
    pub samples: usize,
    pub correct: usize,
    /// Slope of the ordering key per unit of score (>= 0).
    pub score_slope: f64,
    /// Slope of the ordering key per unit of margin (>= 0).
    pub margin_slope: f64,
    /// Knots of the isotonic curve.
    pub knots: usize,
}

/// Accept an answer iff its confidence is at least `min_confidence`.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct AcceptanceRule {
    /// [`ACCEPT_NOTHING`] when no threshold reaches the target.
    pub min_confidence: f32,
    /// Precision of the accepted fitted samples (0 when nothing is accepted).
    pub expected_precision: f64,
    /// Share of all correct fitted samples that are accepted.
    pub expected_recall: f64,
    /// Share of all fitted samples that are accepted.
    pub accepted_share: f64,
}

impl AcceptanceRule {
    /// Whether an answer of this confidence is accepted (a NaN confidence never is).
    pub fn accepts(&self, confidence: f32) -> bool {
        confidence >= self.min_confidence
    }

    /// Whether the rule rejects every answer (the target precision was not reachable).
    pub fn accepts_nothing(&self) -> bool {
        self.min_confidence.is_nan() || self.min_confidence > 1.0
    }
}

/// One pooled block of pool-adjacent-violators over a sequence of weighted values.
#[derive(Clone, Copy, Debug, PartialEq)]
struct PavBlock {
    /// Sum of weight * value.
    sum: f64,
    /// Sum of weights.
    weight: f64,
    /// First input index in the block.
    start: usize,
    /// One past the last input index.
    end: usize,
}

impl PavBlock {
    fn mean(&self) -> f64 {
        self.sum / self.weight
    }
}

/// Pool-adjacent-violators: the weighted least-squares non-decreasing fit to `items`, given as
/// `(weight * value, weight)` with positive weights, returned as contiguous blocks whose means
/// are strictly increasing (adjacent blocks of equal mean are pooled too).
fn pool_adjacent_violators(items: &[(f64, f64)]) -> Vec<PavBlock> {
    let mut blocks: Vec<PavBlock> = Vec::with_capacity(items.len());
    for (i, &(sum, weight)) in items.iter().enumerate() {
        let mut current = PavBlock {
            sum,
            weight,
            start: i,
            end: i + 1,
        };
        while let Some(last) = blocks.last() {
            // Cross-multiplied `last.mean() >= current.mean()` (weights are positive).
            if last.sum * current.weight >= current.sum * last.weight {
                current = PavBlock {
                    sum: last.sum + current.sum,
                    weight: last.weight + current.weight,
                    start: last.start,
                    end: current.end,
                };
                blocks.pop();
            } else {
                break;
            }
        }
        blocks.push(current);
    }
    blocks
}

/// Samples standardised: `(x - mean) / sd` per input, `None` for a constant input.
struct Design {
    x: Vec<[f64; 2]>,
    y: Vec<f64>,
    mean: [f64; 2],
    /// `None` when the input is constant (its slope cannot be learned and is fixed at 0).
    sd: [Option<f64>; 2],
}

impl Design {
    fn new(samples: &[CalibrationSample]) -> Self {
        let n = samples.len() as f64;
        let raw: Vec<[f64; 2]> = samples
            .iter()
            .map(|s| [f64::from(s.score), f64::from(s.margin)])
            .collect();
        let mut mean = [0.0; 2];
        let mut sd = [None; 2];
        for j in 0..2 {
            let m = raw.iter().map(|r| r[j]).sum::<f64>() / n;
            let var = raw.iter().map(|r| (r[j] - m).powi(2)).sum::<f64>() / n;
            mean[j] = m;
            let s = var.sqrt();
            // A spread this small relative to the values is rounding noise, not signal.
            if s > 1e-9 * (1.0 + m.abs()) {
                sd[j] = Some(s);
            }
        }
        let x = raw
            .iter()
            .map(|r| {
                let mut out = [0.0; 2];
                for j in 0..2 {
                    if let Some(s) = sd[j] {
                        out[j] = (r[j] - mean[j]) / s;
                    }
                }
                out
            })
            .collect();
        let y = samples
            .iter()
            .map(|s| if s.correct { 1.0 } else { 0.0 })
            .collect();
        Design { x, y, mean, sd }
    }
}

/// `ln(1 + e^t)` without overflow.
fn softplus(t: f64) -> f64 {
    t.max(0.0) + (-t.abs()).exp().ln_1p()
}

fn sigmoid(t: f64) -> f64 {
    if t >= 0.0 {
        1.0 / (1.0 + (-t).exp())
    } else {
        let e = t.exp();
        e / (1.0 + e)
    }
}

/// A penalised logistic fit on standardised inputs with some slopes fixed at 0.
#[derive(Clone, Copy, Debug)]
struct LogisticFit {
    /// `[intercept, score slope, margin slope]` on standardised inputs.
    beta: [f64; 3],
    /// Penalised negative log-likelihood.
    objective: f64,
}

fn objective(design: &Design, beta: &[f64; 3]) -> f64 {
    let nll: f64 = design
        .x
        .iter()
        .zip(&design.y)
        .map(|(x, &y)| {
            let eta = beta[0] + beta[1] * x[0] + beta[2] * x[1];
            softplus(eta) - y * eta
        })
        .sum();
    nll + 0.5 * L2_PENALTY * (beta[1] * beta[1] + beta[2] * beta[2])
}

/// Solves the symmetric positive definite system `a x = b` of size `n <= 3` by Cholesky;
/// `None` if `a` is not numerically positive definite.
// Index loops read best for a 3x3 factorisation.
#[allow(clippy::needless_range_loop)]
fn solve_spd(a: &[[f64; 3]; 3], b: &[f64; 3], n: usize) -> Option<[f64; 3]> {
    let mut l = [[0.0f64; 3]; 3];
    for i in 0..n {
        for j in 0..=i {
            let mut s = a[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            if i == j {
                if s.is_nan() || s <= 0.0 {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut y = [0.0f64; 3];
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i][k] * y[k];
        }
        y[i] = s / l[i][i];
    }
    let mut x = [0.0f64; 3];
    for i in (0..n).rev() {
        let mut s = y[i];
        for k in i + 1..n {
            s -= l[k][i] * x[k];
        }
        x[i] = s / l[i][i];
    }
    Some(x)
}

/// Newton's method with step halving on the penalised objective; `free[j]` says whether slope
/// `j` is fitted (otherwise it stays 0). The intercept is always fitted.
fn fit_logistic(design: &Design, free: [bool; 2]) -> LogisticFit {
    // Parameter slots in use: 0 (intercept), then the free slopes.
    let mut slots = vec![0usize];
    for (j, &is_free) in free.iter().enumerate() {
        if is_free {
            slots.push(j + 1);
        }
    }
    let n = slots.len();
    let mean_y = design.y.iter().sum::<f64>() / design.y.len() as f64;
    let mut beta = [0.0f64; 3];
    // Start at the intercept-only maximum likelihood; the fit requires both classes, so this
    // is finite.
    beta[0] = (mean_y / (1.0 - mean_y)).ln();
    if !beta[0].is_finite() {
        beta[0] = 0.0;
    }
    let mut current = objective(design, &beta);
    for _ in 0..MAX_NEWTON_ITERATIONS {
        let mut grad = [0.0f64; 3];
        let mut hess = [[0.0f64; 3]; 3];
        for (x, &y) in design.x.iter().zip(&design.y) {
            let features = [1.0, x[0], x[1]];
            let p = sigmoid(beta[0] + beta[1] * x[0] + beta[2] * x[1]);
            let w = p * (1.0 - p);
            for (a, &sa) in slots.iter().enumerate() {
                grad[a] += (p - y) * features[sa];
                for (b, &sb) in slots.iter().enumerate() {
                    hess[a][b] += w * features[sa] * features[sb];
                }
            }
        }
        for (a, &sa) in slots.iter().enumerate() {
            if sa > 0 {
                grad[a] += L2_PENALTY * beta[sa];
                hess[a][a] += L2_PENALTY;
            }
            // A vanishing curvature (all p near 0 or 1) must not stall the solve.
            hess[a][a] += 1e-12;
        }
        let Some(step) = solve_spd(&hess, &grad, n) else {
            break;
        };
        let mut scale = 1.0;
        let mut improved = false;
        for _ in 0..40 {
            let mut trial = beta;
            for (a, &sa) in slots.iter().enumerate() {
                trial[sa] -= scale * step[a];
            }
            let value = objective(design, &trial);
            if value <= current {
                let gain = current - value;
                beta = trial;
                current = value;
                improved = gain > 1e-12 * (1.0 + current.abs());
                break;
            }
            scale *= 0.5;
        }
        let step_size = step[..n].iter().fold(0.0f64, |m, s| m.max(s.abs())) * scale;
        if !improved || step_size < 1e-10 {
            break;
        }
    }
    LogisticFit {
        beta,
        objective: current,
    }
}

/// The constrained fit: the best, by penalised objective, of the fits on every subset of free
/// slopes whose free slopes all come out `>= 0`. The constrained optimum lies in the relative
/// interior of one face of the feasible quadrant and minimises the objective over that face's
/// span, so it is one of these candidates, and every candidate is feasible.
fn fit_direction(design: &Design) -> LogisticFit {
    let learnable = [design.sd[0].is_some(), design.sd[1].is_some()];
    let mut best: Option<LogisticFit> = None;
    for free in [[true, true], [true, false], [false, true], [false, false]] {
        if (free[0] && !learnable[0]) || (free[1] && !learnable[1]) {
            continue;
        }
        let fit = fit_logistic(design, free);
        let feasible = fit.beta[1] >= 0.0 && fit.beta[2] >= 0.0;
        if feasible && best.is_none_or(|b| fit.objective < b.objective) {
            best = Some(fit);
        }
    }
    // The all-fixed candidate always runs and is always feasible.
    best.unwrap_or(LogisticFit {
        beta: [0.0; 3],
        objective: f64::INFINITY,
    })
}

/// Fits a calibration to leave-one-condition-out samples (see the module docs for the method).
pub fn fit_calibration(
    samples: &[CalibrationSample],
    params: &CalibrationParams,
) -> Result<Calibration, CalibrationError> {
    if let Some(index) = samples
        .iter()
        .position(|s| !s.score.is_finite() || !s.margin.is_finite())
    {
        return Err(CalibrationError::NonFinite { index });
    }
    let correct = samples.iter().filter(|s| s.correct).count();
    let wrong = samples.len() - correct;
    if samples.len() < params.min_samples
        || correct < params.min_each
        || wrong < params.min_each
        // Whatever the parameters, a direction needs both classes.
        || correct == 0
        || wrong == 0
    {
        return Err(CalibrationError::TooFewSamples {
            samples: samples.len(),
            correct,
            wrong,
            min_samples: params.min_samples,
            min_each: params.min_each,
        });
    }

    let design = Design::new(samples);
    let fit = fit_direction(&design);
    let unscale = |j: usize| design.sd[j].map_or(0.0, |s| fit.beta[j + 1] / s);
    let score_slope = unscale(0);
    let margin_slope = unscale(1);
    let intercept = fit.beta[0] - score_slope * design.mean[0] - margin_slope * design.mean[1];

    let knots = isotonic_knots(samples, score_slope, margin_slope);
    let mut calibration = Calibration {
        score_slope,
        margin_slope,
        intercept,
        knots,
        curve: Vec::new(),
        samples: samples.len(),
        correct,
    };
    calibration.curve = operating_curve(&calibration, samples);
    Ok(calibration)
}

/// `z = score_slope * score + margin_slope * margin`, where a zero slope ignores its input (so
/// an infinite input of an unused term does not turn `z` into NaN).
fn ordering_key(score_slope: f64, margin_slope: f64, score: f32, margin: f32) -> f64 {
    let term = |slope: f64, x: f32| {
        if slope == 0.0 {
            0.0
        } else {
            slope * f64::from(x)
        }
    };
    term(score_slope, score) + term(margin_slope, margin)
}

/// Isotonic regression of `correct` on `z`, smoothed and re-pooled, as knots at block centres.
fn isotonic_knots(
    samples: &[CalibrationSample],
    score_slope: f64,
    margin_slope: f64,
) -> Vec<IsotonicKnot> {
    let mut keyed: Vec<(f64, bool)> = samples
        .iter()
        .map(|s| {
            (
                ordering_key(score_slope, margin_slope, s.score, s.margin),
                s.correct,
            )
        })
        .collect();
    keyed.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Equal keys must share one confidence, so they enter PAV as one weighted item.
    // Each group: (z, correct count, count).
    let mut groups: Vec<(f64, f64, f64)> = Vec::new();
    for (z, correct) in keyed {
        let hit = if correct { 1.0 } else { 0.0 };
        match groups.last_mut() {
            Some(last) if last.0 == z => {
                last.1 += hit;
                last.2 += 1.0;
            }
            _ => groups.push((z, hit, 1.0)),
        }
    }
    let raw = pool_adjacent_violators(
        &groups
            .iter()
            .map(|&(_, k, n)| (k, n))
            .collect::<Vec<(f64, f64)>>(),
    );
    // Smoothing (k + 1) / (n + 2) can reorder neighbouring blocks (a 0-of-1 block becomes 1/3,
    // above a 1-of-10 block at 2/12), so pool again on the pseudo-counts.
    let smoothed = pool_adjacent_violators(
        &raw.iter()
            .map(|b| (b.sum + 1.0, b.weight + 2.0))
            .collect::<Vec<(f64, f64)>>(),
    );
    smoothed
        .iter()
        .map(|block| {
            let first = raw[block.start].start;
            let last = raw[block.end - 1].end;
            let members = &groups[first..last];
            let count: f64 = members.iter().map(|g| g.2).sum();
            let z = members.iter().map(|g| g.0 * g.2).sum::<f64>() / count;
            IsotonicKnot {
                z,
                confidence: block.mean(),
            }
        })
        .collect()
}

/// Cumulative accepted/correct counts per distinct confidence of the fitted samples, by
/// confidence descending.
fn operating_curve(
    calibration: &Calibration,
    samples: &[CalibrationSample],
) -> Vec<OperatingPoint> {
    let mut scored: Vec<(f32, bool)> = samples
        .iter()
        .map(|s| (calibration.confidence(s.score, s.margin), s.correct))
        .collect();
    scored.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut curve: Vec<OperatingPoint> = Vec::new();
    let (mut accepted, mut correct) = (0usize, 0usize);
    for (confidence, is_correct) in scored {
        accepted += 1;
        correct += usize::from(is_correct);
        match curve.last_mut() {
            Some(last) if last.min_confidence == confidence => {
                last.accepted = accepted;
                last.correct = correct;
            }
            _ => curve.push(OperatingPoint {
                min_confidence: confidence,
                accepted,
                correct,
            }),
        }
    }
    curve
}

impl Calibration {
    /// The probability that an answer with this best score and margin is right, in (0, 1).
    ///
    /// Non-decreasing in `score` and in `margin`. A NaN input gives the lowest confidence of the
    /// curve (the conservative end).
    pub fn confidence(&self, score: f32, margin: f32) -> f32 {
        let z = ordering_key(self.score_slope, self.margin_slope, score, margin);
        let value = self.interpolate(z);
        // f32 rounding must not reach 0 or 1; clamping is monotone so order is kept.
        (value as f32).clamp(f32::MIN_POSITIVE, 1.0 - f32::EPSILON)
    }

    fn interpolate(&self, z: f64) -> f64 {
        let (Some(first), Some(last)) = (self.knots.first(), self.knots.last()) else {
            return 0.5;
        };
        if z.is_nan() || z <= first.z {
            return first.confidence;
        }
        if z >= last.z {
            return last.confidence;
        }
        // First knot strictly above z; 1 <= upper < len because first.z < z < last.z.
        let upper = self.knots.partition_point(|k| k.z <= z);
        let (lo, hi) = (self.knots[upper - 1], self.knots[upper]);
        let t = (z - lo.z) / (hi.z - lo.z);
        // Clamped so that rounding never lets a segment end above the next one's start.
        (lo.confidence + (hi.confidence - lo.confidence) * t).clamp(lo.confidence, hi.confidence)
    }

    /// The rule accepting the largest set `{confidence >= t}` of fitted samples whose empirical
    /// precision is at least `target` (samples of equal confidence are accepted together).
    ///
    /// When no such set exists the rule accepts nothing: `min_confidence` is
    /// [`ACCEPT_NOTHING`], [`AcceptanceRule::accepts_nothing`] is true, and precision, recall
    /// and accepted share are 0. `target` must be in (0, 1].
    pub fn threshold_for_precision(&self, target: f64) -> Result<AcceptanceRule, CalibrationError> {
        if !(target > 0.0 && target <= 1.0) {
            return Err(CalibrationError::InvalidTarget(target));
        }
        let best = self
            .curve
            .iter()
            .rev()
            .find(|p| p.correct as f64 / p.accepted as f64 >= target);
        let share = |part: usize, whole: usize| {
            if whole == 0 {
                0.0
            } else {
                part as f64 / whole as f64
            }
        };
        Ok(match best {
            Some(point) => AcceptanceRule {
                min_confidence: point.min_confidence,
                expected_precision: share(point.correct, point.accepted),
                expected_recall: share(point.correct, self.correct),
                accepted_share: share(point.accepted, self.samples),
            },
            None => AcceptanceRule {
                min_confidence: ACCEPT_NOTHING,
                expected_precision: 0.0,
                expected_recall: 0.0,
                accepted_share: 0.0,
            },
        })
    }

    /// Slope of the ordering key per unit of score (>= 0).
    pub fn score_slope(&self) -> f64 {
        self.score_slope
    }

    /// Slope of the ordering key per unit of margin (>= 0).
    pub fn margin_slope(&self) -> f64 {
        self.margin_slope
    }

    /// Intercept of the logistic fit in original units (not used by [`Self::confidence`]).
    pub fn intercept(&self) -> f64 {
        self.intercept
    }

    /// The isotonic curve, by `z` ascending.
    pub fn knots(&self) -> &[IsotonicKnot] {
        &self.knots
    }

    /// The fitted samples' precision/recall curve, by confidence descending.
    pub fn operating_curve(&self) -> &[OperatingPoint] {
        &self.curve
    }

    /// Number of samples fitted.
    pub fn samples(&self) -> usize {
        self.samples
    }

    /// Number of correct samples fitted.
    pub fn correct(&self) -> usize {
        self.correct
    }

    pub fn summary(&self) -> CalibrationSummary {
        CalibrationSummary {
            samples: self.samples,
            correct: self.correct,
            score_slope: self.score_slope,
            margin_slope: self.margin_slope,
            knots: self.knots.len(),
        }
    }
}

/// One equal-width confidence bin of a reliability diagram.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct ReliabilityBin {
    pub lo: f64,
    pub hi: f64,
    pub count: usize,
    /// Mean confidence of the bin's pairs; the bin centre when it is empty.
    pub mean_confidence: f64,
    /// Share of the bin's pairs that are correct; 0 when it is empty.
    pub accuracy: f64,
}

/// Equal-width bins on [0, 1] of `(confidence, correct)` pairs, empty bins kept with count 0.
///
/// Bin `i` is `[i / bins, (i + 1) / bins)`, the last one closed; confidences outside [0, 1] go
/// to the end bins and NaN confidences are skipped. `bins = 0` is taken as 1.
pub fn reliability_bins(pairs: &[(f32, bool)], bins: usize) -> Vec<ReliabilityBin> {
    let bins = bins.max(1);
    let mut count = vec![0usize; bins];
    let mut confidence_sum = vec![0.0f64; bins];
    let mut correct = vec![0usize; bins];
    for &(confidence, is_correct) in pairs {
        if confidence.is_nan() {
            continue;
        }
        let c = f64::from(confidence);
        // Saturating float-to-int cast: below 0 -> 0, above -> clamped next.
        let i = ((c * bins as f64).floor().max(0.0) as usize).min(bins - 1);
        count[i] += 1;
        confidence_sum[i] += c;
        correct[i] += usize::from(is_correct);
    }
    (0..bins)
        .map(|i| {
            let lo = i as f64 / bins as f64;
            let hi = (i + 1) as f64 / bins as f64;
            let (mean_confidence, accuracy) = if count[i] == 0 {
                ((lo + hi) / 2.0, 0.0)
            } else {
                (
                    confidence_sum[i] / count[i] as f64,
                    correct[i] as f64 / count[i] as f64,
                )
            };
            ReliabilityBin {
                lo,
                hi,
                count: count[i],
                mean_confidence,
                accuracy,
            }
        })
        .collect()
}

/// Expected calibration error: the sum over [`reliability_bins`] of
/// `count / N * |accuracy - mean_confidence|`; 0 when there are no (non-NaN) pairs.
pub fn expected_calibration_error(pairs: &[(f32, bool)], bins: usize) -> f64 {
    let bins = reliability_bins(pairs, bins);
    let total: usize = bins.iter().map(|b| b.count).sum();
    if total == 0 {
        return 0.0;
    }
    bins.iter()
        .map(|b| b.count as f64 / total as f64 * (b.accuracy - b.mean_confidence).abs())
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// Per-item fitted values of PAV blocks.
    fn expand(blocks: &[PavBlock], len: usize) -> Vec<f64> {
        let mut out = vec![f64::NAN; len];
        for b in blocks {
            for v in &mut out[b.start..b.end] {
                *v = b.mean();
            }
        }
        out
    }

    /// The isotonic fit by the min-max formula: `f_i = max_{j <= i} min_{k >= i} avg(j..=k)`,
    /// weighted, computed directly (O(n^3), tiny inputs only).
    fn isotonic_min_max(values: &[f64], weights: &[f64]) -> Vec<f64> {
        let n = values.len();
        let avg = |j: usize, k: usize| {
            let sw: f64 = weights[j..=k].iter().sum();
            let swy: f64 = (j..=k).map(|t| weights[t] * values[t]).sum();
            swy / sw
        };
        (0..n)
            .map(|i| {
                (0..=i)
                    .map(|j| (i..n).map(|k| avg(j, k)).fold(f64::INFINITY, f64::min))
                    .fold(f64::NEG_INFINITY, f64::max)
            })
            .collect()
    }

    fn sigmoid32(t: f64) -> f64 {
        1.0 / (1.0 + (-t).exp())
    }

    /// `n` samples with score ~ U(0.3, 1), margin ~ U(0, 0.2) and
    /// correct ~ Bernoulli(sigmoid(logit(score, margin))).
    fn draw(rng: &mut StdRng, n: usize, logit: impl Fn(f64, f64) -> f64) -> Vec<CalibrationSample> {
        (0..n)
            .map(|_| {
                let score: f32 = rng.random_range(0.3..1.0);
                let margin: f32 = rng.random_range(0.0..0.2);
                let p = sigmoid32(logit(f64::from(score), f64::from(margin)));
                CalibrationSample {
                    score,
                    margin,
                    correct: rng.random::<f64>() < p,
                }
            })
            .collect()
    }

    fn well_specified(s: f64, m: f64) -> f64 {
        8.0 * (s - 0.6) + 20.0 * m
    }

    fn precision_recall(rule: &AcceptanceRule, pairs: &[(f32, bool)]) -> (f64, f64, usize) {
        let accepted: Vec<bool> = pairs
            .iter()
            .filter(|(c, _)| rule.accepts(*c))
            .map(|&(_, ok)| ok)
            .collect();
        let hits = accepted.iter().filter(|&&ok| ok).count();
        let all_correct = pairs.iter().filter(|p| p.1).count();
        (
            hits as f64 / accepted.len().max(1) as f64,
            hits as f64 / all_correct.max(1) as f64,
            accepted.len(),
        )
    }

    /// Checks confidence is in (0, 1) and non-decreasing along sorted grids of score and margin.
    fn assert_monotone(cal: &Calibration, scores: &mut [f32], margins: &mut [f32]) {
        scores.sort_by(f32::total_cmp);
        margins.sort_by(f32::total_cmp);
        for &m in margins.iter() {
            let row: Vec<f32> = scores.iter().map(|&s| cal.confidence(s, m)).collect();
            assert!(row.iter().all(|&c| c > 0.0 && c < 1.0), "{row:?}");
            assert!(
                row.windows(2).all(|w| w[0] <= w[1]),
                "in score at margin {m}: {row:?}"
            );
        }
        for &s in scores.iter() {
            let column: Vec<f32> = margins.iter().map(|&m| cal.confidence(s, m)).collect();
            assert!(column.iter().all(|&c| c > 0.0 && c < 1.0), "{column:?}");
            assert!(
                column.windows(2).all(|w| w[0] <= w[1]),
                "in margin at score {s}: {column:?}"
            );
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]

        #[test]
        fn pav_agrees_with_the_min_max_formula(
            items in prop::collection::vec((0.0f64..1.0, 0.1f64..5.0, any::<bool>()), 1..12)
        ) {
            // Half the values binary (as in calibration, with many ties), half continuous.
            let values: Vec<f64> = items
                .iter()
                .map(|&(v, _, binary)| if binary { v.round() } else { v })
                .collect();
            let weights: Vec<f64> = items.iter().map(|i| i.1).collect();
            let input: Vec<(f64, f64)> =
                values.iter().zip(&weights).map(|(v, w)| (v * w, *w)).collect();
            let blocks = pool_adjacent_violators(&input);
            prop_assert_eq!(blocks.first().map(|b| b.start), Some(0));
            prop_assert_eq!(blocks.last().map(|b| b.end), Some(values.len()));
            prop_assert!(blocks.windows(2).all(|w| w[0].end == w[1].start));
            prop_assert!(blocks.windows(2).all(|w| w[0].mean() < w[1].mean()));
            let fitted = expand(&blocks, values.len());
            let reference = isotonic_min_max(&values, &weights);
            for (a, b) in fitted.iter().zip(&reference) {
                prop_assert!((a - b).abs() < 1e-9, "PAV {:?} vs min-max {:?}", fitted, reference);
            }
        }

        #[test]
        fn confidence_is_monotone_and_strictly_inside_the_unit_interval(
            seed in any::<u64>(), alpha in -20.0f64..20.0, beta in -40.0f64..40.0
        ) {
            let mut rng = StdRng::seed_from_u64(seed);
            let samples = draw(&mut rng, 300, |s, m| alpha * (s - 0.6) + beta * m);
            let cal = match fit_calibration(&samples, &CalibrationParams::default()) {
                Ok(cal) => cal,
                Err(CalibrationError::TooFewSamples { .. }) => return Ok(()),
                Err(e) => return Err(TestCaseError::fail(format!("{e}"))),
            };
            prop_assert!(cal.score_slope() >= 0.0 && cal.margin_slope() >= 0.0);
            let mut scores: Vec<f32> = (0..25).map(|_| rng.random_range(-1.0..1.0)).collect();
            scores.extend([-1.0, 0.3, 1.0, f32::INFINITY, f32::NEG_INFINITY]);
            let mut margins: Vec<f32> = (0..25).map(|_| rng.random_range(0.0..2.0)).collect();
            margins.extend([0.0, 0.2, f32::INFINITY]);
            // Knot positions themselves, where segments meet.
            for k in cal.knots() {
                if cal.score_slope() > 0.0 {
                    scores.push((k.z / cal.score_slope()) as f32);
                }
            }
            assert_monotone(&cal, &mut scores, &mut margins);
        }
    }

    #[test]
    fn well_specified_data_are_calibrated_and_the_rule_holds_out_of_sample() {
        let mut rng = StdRng::seed_from_u64(20240611);
        let train = draw(&mut rng, 3000, well_specified);
        let test = draw(&mut rng, 5000, well_specified);
        let cal = fit_calibration(&train, &CalibrationParams::default()).unwrap();
        // Only the direction matters; it should be near 20 / 8 margin-per-score.
        let ratio = cal.margin_slope() / cal.score_slope();
        assert!(
            (1.5..4.0).contains(&ratio),
            "slope ratio {ratio}, {:?}",
            cal.summary()
        );

        let pairs: Vec<(f32, bool)> = test
            .iter()
            .map(|s| (cal.confidence(s.score, s.margin), s.correct))
            .collect();
        let ece = expected_calibration_error(&pairs, 15);
        assert!(ece < 0.03, "ECE {ece}");

        let rule = cal.threshold_for_precision(0.9).unwrap();
        assert!(!rule.accepts_nothing());
        assert!(rule.expected_precision >= 0.9);
        let (precision, recall, accepted) = precision_recall(&rule, &pairs);
        assert!(
            precision >= 0.87,
            "held-out precision {precision} of {accepted}"
        );
        assert!(recall > 0.0);
    }

    #[test]
    fn a_margin_that_lowers_correctness_gets_slope_zero_and_confidence_stays_monotone() {
        let mut rng = StdRng::seed_from_u64(7);
        let samples = draw(&mut rng, 2000, |s, m| 8.0 * (s - 0.6) - 20.0 * m);
        let cal = fit_calibration(&samples, &CalibrationParams::default()).unwrap();
        assert_eq!(cal.margin_slope(), 0.0, "{:?}", cal.summary());
        assert!(cal.score_slope() > 0.0, "{:?}", cal.summary());
        let mut scores: Vec<f32> = (0..40).map(|i| 0.25 + i as f32 * 0.02).collect();
        let mut margins: Vec<f32> = (0..40).map(|i| i as f32 * 0.006).collect();
        assert_monotone(&cal, &mut scores, &mut margins);
        // Margin is ignored altogether, not just non-decreasing.
        assert_eq!(cal.confidence(0.8, 0.0), cal.confidence(0.8, 0.2));
    }

    #[test]
    fn a_score_that_lowers_correctness_gets_slope_zero() {
        let mut rng = StdRng::seed_from_u64(8);
        let samples = draw(&mut rng, 2000, |s, m| -8.0 * (s - 0.6) + 20.0 * (m - 0.1));
        let cal = fit_calibration(&samples, &CalibrationParams::default()).unwrap();
        assert_eq!(cal.score_slope(), 0.0, "{:?}", cal.summary());
        assert!(cal.margin_slope() > 0.0);
    }

    fn sample(score: f32, margin: f32, correct: bool) -> CalibrationSample {
        CalibrationSample {
            score,
            margin,
            correct,
        }
    }

    #[test]
    fn fitting_rejects_too_little_evidence_and_non_finite_inputs() {
        let params = CalibrationParams::default();
        let mixed = |n: usize, correct: usize| -> Vec<CalibrationSample> {
            (0..n)
                .map(|i| sample(0.3 + 0.6 * i as f32 / n as f32, 0.05, i < correct))
                .collect()
        };
        assert_eq!(
            fit_calibration(&mixed(49, 20), &params),
            Err(CalibrationError::TooFewSamples {
                samples: 49,
                correct: 20,
                wrong: 29,
                min_samples: 50,
                min_each: 5
            })
        );
        assert!(fit_calibration(&mixed(50, 20), &params).is_ok());
        for (correct, label) in [(100, "all correct"), (0, "all wrong"), (4, "4 correct")] {
            assert!(
                matches!(
                    fit_calibration(&mixed(100, correct), &params),
                    Err(CalibrationError::TooFewSamples { .. })
                ),
                "{label}"
            );
        }
        // Both classes are needed even when the parameters ask for none.
        let lax = CalibrationParams {
            min_samples: 0,
            min_each: 0,
        };
        assert!(fit_calibration(&mixed(10, 10), &lax).is_err());
        assert!(fit_calibration(&[], &lax).is_err());

        let mut bad = mixed(100, 50);
        bad[7].score = f32::NAN;
        bad[9].margin = f32::INFINITY;
        assert_eq!(
            fit_calibration(&bad, &params),
            Err(CalibrationError::NonFinite { index: 7 })
        );
        bad[7].score = 0.5;
        assert_eq!(
            fit_calibration(&bad, &params),
            Err(CalibrationError::NonFinite { index: 9 })
        );
    }

    #[test]
    fn targets_outside_the_unit_interval_are_rejected() {
        let mut rng = StdRng::seed_from_u64(3);
        let cal = fit_calibration(
            &draw(&mut rng, 500, well_specified),
            &CalibrationParams::default(),
        )
        .unwrap();
        for target in [0.0, -0.1, 1.5, f64::NAN, f64::INFINITY] {
            assert!(
                matches!(
                    cal.threshold_for_precision(target),
                    Err(CalibrationError::InvalidTarget(_))
                ),
                "{target}"
            );
        }
        assert!(cal.threshold_for_precision(1.0).is_ok());
        assert!(cal.threshold_for_precision(f64::MIN_POSITIVE).is_ok());
    }

    #[test]
    fn the_rule_is_the_largest_accepted_set_reaching_the_target() {
        let mut rng = StdRng::seed_from_u64(11);
        let samples = draw(&mut rng, 800, well_specified);
        let cal = fit_calibration(&samples, &CalibrationParams::default()).unwrap();
        let pairs: Vec<(f32, bool)> = samples
            .iter()
            .map(|s| (cal.confidence(s.score, s.margin), s.correct))
            .collect();
        let mut levels: Vec<f32> = pairs.iter().map(|p| p.0).collect();
        levels.sort_by(|a, b| b.total_cmp(a));
        levels.dedup();
        let precision_at = |t: f32| {
            let accepted: Vec<bool> = pairs.iter().filter(|p| p.0 >= t).map(|p| p.1).collect();
            accepted.iter().filter(|&&ok| ok).count() as f64 / accepted.len() as f64
        };
        for target in [0.5, 0.8, 0.9, 0.95, 0.99] {
            let rule = cal.threshold_for_precision(target).unwrap();
            // Brute force: the lowest level whose accepted set reaches the target.
            let expected = levels.iter().rev().find(|&&t| precision_at(t) >= target);
            match expected {
                Some(&t) => {
                    assert_eq!(rule.min_confidence, t, "target {target}");
                    let (precision, recall, accepted) = precision_recall(&rule, &pairs);
                    assert!((rule.expected_precision - precision).abs() < 1e-12);
                    assert!((rule.expected_recall - recall).abs() < 1e-12);
                    assert!((rule.accepted_share - accepted as f64 / 800.0).abs() < 1e-12);
                    assert!(rule.expected_precision >= target);
                }
                None => assert!(rule.accepts_nothing(), "target {target}"),
            }
        }
        // Lower targets accept at least as much.
        let loose = cal.threshold_for_precision(0.5).unwrap();
        let strict = cal.threshold_for_precision(0.95).unwrap();
        assert!(loose.accepted_share >= strict.accepted_share);
    }

    #[test]
    fn an_unreachable_target_accepts_nothing() {
        // Identical inputs, half correct: one block at confidence (50 + 1) / (100 + 2) = 0.5.
        let samples: Vec<CalibrationSample> =
            (0..100).map(|i| sample(0.7, 0.05, i % 2 == 0)).collect();
        let cal = fit_calibration(&samples, &CalibrationParams::default()).unwrap();
        assert_eq!(cal.knots().len(), 1);
        assert!((cal.confidence(0.7, 0.05) - 0.5).abs() < 1e-6);
        assert_eq!(cal.confidence(0.1, 0.0), cal.confidence(1.0, 0.9));
        let rule = cal.threshold_for_precision(0.9).unwrap();
        assert!(rule.accepts_nothing());
        assert_eq!(rule.min_confidence, ACCEPT_NOTHING);
        assert!(!rule.accepts(0.999_999) && !rule.accepts(1.0) && !rule.accepts(f32::NAN));
        assert_eq!(
            (
                rule.expected_precision,
                rule.expected_recall,
                rule.accepted_share
            ),
            (0.0, 0.0, 0.0)
        );
        let all = cal.threshold_for_precision(0.5).unwrap();
        assert!(!all.accepts_nothing() && all.accepts(0.5));
        assert_eq!(all.accepted_share, 1.0);
        assert_eq!(all.expected_recall, 1.0);
    }

    #[test]
    fn smoothing_keeps_confidences_off_zero_and_one_and_in_order() {
        // Perfectly separable: wrong below 0.6, correct above.
        let samples: Vec<CalibrationSample> = (0..200)
            .map(|i| {
                let score = 0.3 + 0.7 * i as f32 / 200.0;
                sample(score, 0.05, score > 0.6)
            })
            .collect();
        let cal = fit_calibration(&samples, &CalibrationParams::default()).unwrap();
        let low = cal.confidence(0.3, 0.05);
        let high = cal.confidence(1.0, 0.05);
        assert!(low > 0.0 && low < 0.05, "{low}");
        assert!(high < 1.0 && high > 0.95, "{high}");
        assert!(cal.knots().windows(2).all(|w| w[0].z < w[1].z));
        assert!(cal
            .knots()
            .windows(2)
            .all(|w| w[0].confidence <= w[1].confidence));
    }

    #[test]
    fn a_calibration_survives_a_json_round_trip() {
        let mut rng = StdRng::seed_from_u64(5);
        let cal = fit_calibration(
            &draw(&mut rng, 300, well_specified),
            &CalibrationParams::default(),
        )
        .unwrap();
        let json = serde_json::to_string(&cal).unwrap();
        let back: Calibration = serde_json::from_str(&json).unwrap();
        // serde_json (without its float_roundtrip feature) may miss an f64 by an ulp.
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * (1.0 + a.abs());
        assert!(close(back.score_slope(), cal.score_slope()));
        assert!(close(back.margin_slope(), cal.margin_slope()));
        assert!(close(back.intercept(), cal.intercept()));
        assert_eq!(back.knots().len(), cal.knots().len());
        for (a, b) in back.knots().iter().zip(cal.knots()) {
            assert!(
                close(a.z, b.z) && close(a.confidence, b.confidence),
                "{a:?} {b:?}"
            );
        }
        assert_eq!(back.operating_curve(), cal.operating_curve());
        assert_eq!(
            (back.samples(), back.correct()),
            (cal.samples(), cal.correct())
        );
        for (s, m) in [(0.4, 0.0), (0.6, 0.05), (0.9, 0.15)] {
            assert!((back.confidence(s, m) - cal.confidence(s, m)).abs() < 1e-6);
        }
        let rule = cal.threshold_for_precision(1.0).unwrap();
        let rule_json = serde_json::to_string(&rule).unwrap();
        assert_eq!(
            serde_json::from_str::<AcceptanceRule>(&rule_json).unwrap(),
            rule
        );
        let params: CalibrationParams = serde_json::from_str("{}").unwrap();
        assert_eq!(params, CalibrationParams::default());
    }

    #[test]
    fn ece_and_bins_on_hand_made_pairs() {
        assert_eq!(expected_calibration_error(&[], 15), 0.0);

        let eighty: Vec<(f32, bool)> = (0..10).map(|i| (0.8, i < 8)).collect();
        assert!(expected_calibration_error(&eighty, 10).abs() < 1e-6);

        let wrong: Vec<(f32, bool)> = vec![(0.9, false); 7];
        assert!((expected_calibration_error(&wrong, 10) - 0.9).abs() < 1e-6);

        // Two bins: 0.25 x4 with 1 correct (|0.25 - 0.25| = 0), 0.75 x4 with 4 correct
        // (|1 - 0.75| = 0.25); ECE = 0.5 * 0 + 0.5 * 0.25.
        let mut two: Vec<(f32, bool)> = (0..4).map(|i| (0.25, i == 0)).collect();
        two.extend((0..4).map(|_| (0.75, true)));
        assert!((expected_calibration_error(&two, 2) - 0.125).abs() < 1e-9);
        // With one bin both halves pool: mean 0.5, accuracy 5/8.
        assert!((expected_calibration_error(&two, 1) - 0.125).abs() < 1e-9);

        let bins = reliability_bins(
            &[(0.05, true), (0.15, false), (0.17, true), (1.0, true)],
            10,
        );
        assert_eq!(bins.len(), 10);
        assert_eq!(
            bins.iter().map(|b| b.count).collect::<Vec<_>>(),
            vec![1, 2, 0, 0, 0, 0, 0, 0, 0, 1]
        );
        assert!((bins[1].mean_confidence - 0.16).abs() < 1e-6);
        assert_eq!(bins[1].accuracy, 0.5);
        assert_eq!((bins[2].lo, bins[2].hi, bins[2].accuracy), (0.2, 0.3, 0.0));
        assert!((bins[2].mean_confidence - 0.25).abs() < 1e-12);
        assert_eq!(bins[9].accuracy, 1.0);
        // Out of range and NaN confidences: clamped to the end bins, NaN skipped.
        let odd = reliability_bins(&[(-0.5, false), (1.5, true), (f32::NAN, true)], 4);
        assert_eq!(
            odd.iter().map(|b| b.count).collect::<Vec<_>>(),
            vec![1, 0, 0, 1]
        );
        assert_eq!(reliability_bins(&[], 0).len(), 1);
    }
}
