//! Calibrated confidence: the probability that an answer is right, learned from the map itself.
//!
//! At retrain, each template of a place with at least two conditions is queried against the map
//! with its whole condition held out (leave-one-condition-out: no place keeps a template of that
//! condition, as a query of an unseen condition meets the map). Each query gives a
//! [`CalibrationSample`]: its [`lead_share`] and whether the best place was right.
//! [`fit_calibration`] turns them into a [`Calibration`]: isotonic regression
//! (pool-adjacent-violators) of `correct` against the lead share; each pooled block of `n`
//! samples with `k` correct is smoothed to `(k + 1) / (n + 2)` (and blocks are pooled again where
//! smoothing breaks the order), so no confidence is exactly 0 or 1. Confidence is piecewise
//! linear between block centres (mean lead share of the block) and flat beyond the ends, hence
//! non-decreasing in the lead share, and so in the best score and in the margin.
//!
//! Why the lead share and not the raw score and margin: a new condition (night, fog, another
//! season) moves the query's score with *every* place at once, so raw scores and margins of an
//! unseen condition sit where the map's own conditions put other probabilities (measured in
//! docs/eval: calibrated on score and margin, the confidence was 0.2-0.8 off on the query
//! condition). The lead share is unchanged by a common shift and a positive scaling of the
//! scores of the top places, so it travels across conditions much better.
//!
//! The module also holds the calibration metrics: [`reliability_bins`] and
//! [`expected_calibration_error`]. It knows nothing of HTTP or storage.

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The lead share compares the best place's lead over the runner-up with its lead over the
/// `LEAD_SHARE_RANKS`-th best place (or the last place scored, when fewer were).
///
/// 10 is the service's default shortlist: the two-stage search scores exactly that many places,
/// so queries and leave-one-out samples, exact or two-stage, see the same ranks.
pub const LEAD_SHARE_RANKS: usize = 10;

/// Accepted samples a held-out condition needs before its precision binds the acceptance rule
/// ([`Calibration::threshold_for_precision`]). Below 5 one wrong answer swings a condition's
/// precision by 20 points or more, which is noise, not evidence; measured on the synthetic set
/// (docs/eval), 5 keeps the precision on the unseen query condition within 0.9 of the target
/// where 10 and 20 do not.
pub const MIN_JUDGED_PER_CONDITION: usize = 5;

/// Samples a held-out condition needs before [`fit_calibration`] measures how well a curve
/// fitted without it calibrates it ([`ConditionTransfer`]). Below that a 10-bin ECE is mostly
/// sampling noise: a perfectly calibrated confidence shows 0.10-0.22 at 20 samples and 0.05-0.10
/// at 100 (simulated; docs/eval, "How small an ECE a run can show").
pub const MIN_TRANSFER_SAMPLES: usize = 20;

/// Equal-width bins of the transfer check's ECE, as the evaluation's reliability diagrams use.
pub const TRANSFER_BINS: usize = 10;

/// `min_confidence` of an [`AcceptanceRule`] that accepts nothing: above every confidence (which
/// lie in (0, 1)) yet finite, so the rule survives a JSON round trip.
pub const ACCEPT_NOTHING: f32 = f32::MAX;

/// One leave-one-condition-out query: its lead share and whether the best place was the right
/// one.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct CalibrationSample {
    /// [`lead_share`] of the query's ranked scores, in [0, 1].
    pub lead_share: f32,
    /// Whether the best place was the query's own place.
    pub correct: bool,
    /// The condition that was held out, where the map knows it.
    pub condition: Option<u32>,
}

/// The best place's lead over the runner-up as a share of its lead over the
/// [`LEAD_SHARE_RANKS`]-th place: `(s1 - s2) / (s1 - sK)` for `scores` sorted descending, where
/// `sK` is the score at rank `min(LEAD_SHARE_RANKS, n)` of the `n` finite scores (non-finite
/// scores, such as held-out places, are skipped).
///
/// In [0, 1]. 1 with a single place (nothing competes), 0 with none or when the places tie. The
/// same for `a * scores + b` with `a > 0`, and non-decreasing in the best score.
pub fn lead_share(scores: &[f32]) -> f32 {
    let finite: Vec<f32> = scores
        .iter()
        .copied()
        .filter(|s| s.is_finite())
        .take(LEAD_SHARE_RANKS)
        .collect();
    match finite.as_slice() {
        [] => 0.0,
        [_] => 1.0,
        [first, second, ..] => {
            let last = finite[finite.len() - 1];
            let spread = f64::from(*first) - f64::from(last);
            let lead = f64::from(*first) - f64::from(*second);
            if spread > 0.0 {
                (lead / spread).clamp(0.0, 1.0) as f32
            } else {
                0.0
            }
        }
    }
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
    #[error("calibration sample {index} has a non-finite lead share")]
    NonFinite { index: usize },
    #[error("target precision {0} is outside (0, 1]")]
    InvalidTarget(f64),
}

/// One knot of the isotonic curve: the mean lead share `z` of a pooled block and its smoothed
/// confidence.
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

/// What a calibration is a function of. A stored calibration names it, so one fitted on another
/// input (or before this field existed) does not read, and the map refits.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum CalibrationInput {
    /// [`lead_share`] of the ranked scores.
    LeadShare,
}

/// How well the curve calibrates a condition it was not fitted on: the samples of one held-out
/// condition, scored by the curve fitted to the samples of all the others.
///
/// The map's conditions stand in for a condition it has never seen, as the leave-one-out
/// samples stand in for queries: a large error says that the map's conditions disagree on what
/// a lead share is worth (`mean_confidence - accuracy` positive: over-confident), so the
/// confidence may be as far off on a new one. A warning, not a forecast: on the synthetic runs
/// the unseen condition's own ECE fell outside the held-out conditions' range (docs/eval).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct ConditionTransfer {
    /// The held-out condition (`None`: the samples of unknown condition).
    pub condition: Option<u32>,
    pub samples: usize,
    /// Mean confidence the other conditions' curve gives its samples, and their accuracy.
    pub mean_confidence: f64,
    pub accuracy: f64,
    /// Expected calibration error of its samples under that curve ([`TRANSFER_BINS`] bins).
    pub ece: f64,
}

/// A fitted calibration: the lead share of an answer to the probability that it is right.
///
/// Holds one [`OperatingPoint`] per distinct confidence of the fitted samples (at most one per
/// sample), so that [`Calibration::threshold_for_precision`] can be answered for any target
/// without the samples.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Calibration {
    input: CalibrationInput,
    /// Strictly increasing in `z`, non-decreasing in confidence, all confidences in (0, 1).
    knots: Vec<IsotonicKnot>,
    /// By `min_confidence` descending; `accepted` and `correct` cumulative.
    curve: Vec<OperatingPoint>,
    /// The same curve for the samples of each held-out condition (those of unknown condition
    /// form one group), for [`Calibration::threshold_for_precision`].
    by_condition: Vec<Vec<OperatingPoint>>,
    /// One [`ConditionTransfer`] per held-out condition with [`MIN_TRANSFER_SAMPLES`] samples
    /// and `min_samples` samples of other conditions; empty with fewer than two such conditions
    /// (and in calibrations stored before the check existed).
    #[serde(default)]
    transfer: Vec<ConditionTransfer>,
    samples: usize,
    correct: usize,
}

/// What to show about a calibration.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct CalibrationSummary {
    pub samples: usize,
    pub correct: usize,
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

/// Fits a calibration to leave-one-condition-out samples (see the module docs for the method).
pub fn fit_calibration(
    samples: &[CalibrationSample],
    params: &CalibrationParams,
) -> Result<Calibration, CalibrationError> {
    if let Some(index) = samples.iter().position(|s| !s.lead_share.is_finite()) {
        return Err(CalibrationError::NonFinite { index });
    }
    let correct = samples.iter().filter(|s| s.correct).count();
    let wrong = samples.len() - correct;
    if samples.len() < params.min_samples
        || correct < params.min_each
        || wrong < params.min_each
        // Whatever the parameters, a curve that can tell right from wrong needs both classes.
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
    let mut calibration = Calibration {
        input: CalibrationInput::LeadShare,
        knots: isotonic_knots(samples),
        curve: Vec::new(),
        by_condition: Vec::new(),
        transfer: Vec::new(),
        samples: samples.len(),
        correct,
    };
    calibration.curve = operating_curve(&calibration, samples.iter());
    let mut conditions: Vec<Option<u32>> = samples.iter().map(|s| s.condition).collect();
    conditions.sort_unstable();
    conditions.dedup();
    calibration.by_condition = conditions
        .iter()
        .map(|&c| operating_curve(&calibration, samples.iter().filter(|s| s.condition == c)))
        .collect();
    calibration.transfer = transfer_check(samples, &conditions, params);
    Ok(calibration)
}

/// Each held-out condition with [`MIN_TRANSFER_SAMPLES`] samples, scored by the curve of the
/// other conditions' samples (when they are at least `params.min_samples`); nothing unless two
/// conditions can be judged, since one says nothing about the spread between conditions.
fn transfer_check(
    samples: &[CalibrationSample],
    conditions: &[Option<u32>],
    params: &CalibrationParams,
) -> Vec<ConditionTransfer> {
    let checks: Vec<ConditionTransfer> = conditions
        .iter()
        .filter_map(|&held| {
            let (own, others): (Vec<CalibrationSample>, Vec<CalibrationSample>) =
                samples.iter().partition(|s| s.condition == held);
            // The others need not hold both classes: conditions that are always right give a
            // curve near 1, and the hard condition's error under it is exactly what to report.
            if own.len() < MIN_TRANSFER_SAMPLES || others.len() < params.min_samples {
                return None;
            }
            let knots = isotonic_knots(&others);
            let pairs: Vec<(f32, bool)> = own
                .iter()
                .map(|s| {
                    (
                        clamp_confidence(interpolate(&knots, f64::from(s.lead_share))),
                        s.correct,
                    )
                })
                .collect();
            let n = pairs.len() as f64;
            Some(ConditionTransfer {
                condition: held,
                samples: own.len(),
                mean_confidence: pairs.iter().map(|p| f64::from(p.0)).sum::<f64>() / n,
                accuracy: pairs.iter().filter(|p| p.1).count() as f64 / n,
                ece: expected_calibration_error(&pairs, TRANSFER_BINS),
            })
        })
        .collect();
    if checks.len() >= 2 {
        checks
    } else {
        Vec::new()
    }
}

/// Isotonic regression of `correct` on `z`, smoothed and re-pooled, as knots at block centres.
fn isotonic_knots(samples: &[CalibrationSample]) -> Vec<IsotonicKnot> {
    let mut keyed: Vec<(f64, bool)> = samples
        .iter()
        .map(|s| (f64::from(s.lead_share), s.correct))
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
fn operating_curve<'a>(
    calibration: &Calibration,
    samples: impl Iterator<Item = &'a CalibrationSample>,
) -> Vec<OperatingPoint> {
    let mut scored: Vec<(f32, bool)> = samples
        .map(|s| (calibration.confidence(s.lead_share), s.correct))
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

/// The isotonic curve through `knots` at `z`: piecewise linear between knots, flat beyond the
/// ends, the lowest confidence for NaN (the conservative end), 0.5 without knots.
fn interpolate(knots: &[IsotonicKnot], z: f64) -> f64 {
    let (Some(first), Some(last)) = (knots.first(), knots.last()) else {
        return 0.5;
    };
    if z.is_nan() || z <= first.z {
        return first.confidence;
    }
    if z >= last.z {
        return last.confidence;
    }
    // First knot strictly above z; 1 <= upper < len because first.z < z < last.z.
    let upper = knots.partition_point(|k| k.z <= z);
    let (lo, hi) = (knots[upper - 1], knots[upper]);
    let t = (z - lo.z) / (hi.z - lo.z);
    // Clamped so that rounding never lets a segment end above the next one's start.
    (lo.confidence + (hi.confidence - lo.confidence) * t).clamp(lo.confidence, hi.confidence)
}

/// An interpolated confidence as an answer's: f32 rounding must not reach 0 or 1 (clamping is
/// monotone, so order is kept).
fn clamp_confidence(value: f64) -> f32 {
    (value as f32).clamp(f32::MIN_POSITIVE, 1.0 - f32::EPSILON)
}

impl Calibration {
    /// The probability that an answer of this [`lead_share`] is right, in (0, 1).
    ///
    /// Non-decreasing in `lead_share`. A NaN input gives the lowest confidence of the curve (the
    /// conservative end).
    pub fn confidence(&self, lead_share: f32) -> f32 {
        clamp_confidence(interpolate(&self.knots, f64::from(lead_share)))
    }

    /// The rule accepting the largest set `{confidence >= t}` of fitted samples whose empirical
    /// precision is at least `target`, and also in every held-out condition that has at least
    /// [`MIN_JUDGED_PER_CONDITION`] samples in the set (samples of equal confidence are accepted
    /// together).
    ///
    /// The per-condition check is what keeps the precision on a condition the map has never
    /// seen: pooled, the map's easy conditions buy acceptance that a hard one does not earn, and
    /// a query condition as hard as the hardest held-out one would miss the target. A map whose
    /// conditions are unknown has one group, and the rule is the pooled one.
    ///
    /// When no such set exists the rule accepts nothing: `min_confidence` is
    /// [`ACCEPT_NOTHING`], [`AcceptanceRule::accepts_nothing`] is true, and precision, recall
    /// and accepted share are 0. `target` must be in (0, 1].
    pub fn threshold_for_precision(&self, target: f64) -> Result<AcceptanceRule, CalibrationError> {
        if !(target > 0.0 && target <= 1.0) {
            return Err(CalibrationError::InvalidTarget(target));
        }
        let reaches = |p: &OperatingPoint| p.correct as f64 / p.accepted as f64 >= target;
        // Cumulative counts of a curve at confidence >= t: its last point at or above t.
        let at = |curve: &[OperatingPoint], t: f32| {
            let above = curve.partition_point(|p| p.min_confidence >= t);
            above.checked_sub(1).map(|i| curve[i])
        };
        let every_condition_reaches = |t: f32| {
            self.by_condition.iter().all(|curve| match at(curve, t) {
                Some(p) if p.accepted >= MIN_JUDGED_PER_CONDITION => reaches(&p),
                _ => true,
            })
        };
        let best = self
            .curve
            .iter()
            .rev()
            .find(|p| reaches(p) && every_condition_reaches(p.min_confidence));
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

    /// What the calibration is a function of.
    pub fn input(&self) -> CalibrationInput {
        self.input
    }

    /// The isotonic curve, by `z` ascending.
    pub fn knots(&self) -> &[IsotonicKnot] {
        &self.knots
    }

    /// The fitted samples' precision/recall curve, by confidence descending.
    pub fn operating_curve(&self) -> &[OperatingPoint] {
        &self.curve
    }

    /// How well curves fitted without each held-out condition calibrate it (empty when fewer
    /// than two conditions could be judged).
    pub fn transfer(&self) -> &[ConditionTransfer] {
        &self.transfer
    }

    /// The transfer check's ECE averaged over the judged conditions (each weighing the same, as
    /// an unseen condition could be like any of them) and its worst condition's; `None` when no
    /// condition could be judged.
    pub fn transfer_ece(&self) -> Option<(f64, f64)> {
        if self.transfer.is_empty() {
            return None;
        }
        let mean = self.transfer.iter().map(|t| t.ece).sum::<f64>() / self.transfer.len() as f64;
        let worst = self.transfer.iter().map(|t| t.ece).fold(0.0, f64::max);
        Some((mean, worst))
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

/// What [`expected_calibration_error`] a perfect confidence would show on these confidences: each
/// pair's outcome drawn as Bernoulli(confidence), `draws` times from `seed`.
///
/// ECE over a finite set is not 0 even when every confidence is exactly P(right), since each bin's
/// accuracy is a sample; this is the floor a measured ECE should be read against (0.036-0.042 on
/// the synthetic evaluation runs' 500 queries, 0.052-0.067 on 200 like them: docs/eval, "How
/// small an ECE a run can show"). Returns the mean and the 90th percentile over the
/// draws; (0, 0) without confidences or draws. NaN confidences are skipped, others are clamped to
/// [0, 1].
pub fn ece_noise_floor(confidences: &[f32], bins: usize, draws: usize, seed: u64) -> (f64, f64) {
    use rand::{Rng, SeedableRng};
    let confidences: Vec<f32> = confidences
        .iter()
        .filter(|c| !c.is_nan())
        .map(|c| c.clamp(0.0, 1.0))
        .collect();
    if confidences.is_empty() || draws == 0 {
        return (0.0, 0.0);
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    // One buffer for every draw: only the outcomes change.
    let mut pairs: Vec<(f32, bool)> = confidences.iter().map(|&c| (c, false)).collect();
    let mut errors: Vec<f64> = (0..draws)
        .map(|_| {
            for pair in &mut pairs {
                pair.1 = rng.random::<f64>() < f64::from(pair.0);
            }
            expected_calibration_error(&pairs, bins)
        })
        .collect();
    errors.sort_by(f64::total_cmp);
    let mean = errors.iter().sum::<f64>() / draws as f64;
    let p90 = errors[((draws - 1) as f64 * 0.9).round() as usize];
    (mean, p90)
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

    fn sigmoid(t: f64) -> f64 {
        1.0 / (1.0 + (-t).exp())
    }

    /// `n` samples with lead share ~ U(0, 1) and correct ~ Bernoulli(sigmoid(logit(share))).
    fn draw(rng: &mut StdRng, n: usize, logit: impl Fn(f64) -> f64) -> Vec<CalibrationSample> {
        (0..n)
            .map(|_| {
                let lead_share: f32 = rng.random_range(0.0..1.0);
                let p = sigmoid(logit(f64::from(lead_share)));
                CalibrationSample {
                    lead_share,
                    correct: rng.random::<f64>() < p,
                    condition: None,
                }
            })
            .collect()
    }

    fn well_specified(r: f64) -> f64 {
        10.0 * (r - 0.4)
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

    /// The lead share by its definition, in f64 over the finite scores, sorted here.
    fn lead_share_by_definition(scores: &[f32]) -> f64 {
        let mut finite: Vec<f64> = scores
            .iter()
            .filter(|s| s.is_finite())
            .map(|&s| f64::from(s))
            .collect();
        finite.sort_by(|a, b| b.total_cmp(a));
        finite.truncate(LEAD_SHARE_RANKS);
        match finite.len() {
            0 => 0.0,
            1 => 1.0,
            n if finite[0] > finite[n - 1] => (finite[0] - finite[1]) / (finite[0] - finite[n - 1]),
            _ => 0.0,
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
            seed in any::<u64>(), alpha in -20.0f64..20.0
        ) {
            let mut rng = StdRng::seed_from_u64(seed);
            let samples = draw(&mut rng, 300, |r| alpha * (r - 0.5));
            let cal = match fit_calibration(&samples, &CalibrationParams::default()) {
                Ok(cal) => cal,
                Err(CalibrationError::TooFewSamples { .. }) => return Ok(()),
                Err(e) => return Err(TestCaseError::fail(format!("{e}"))),
            };
            let mut shares: Vec<f32> = (0..50).map(|_| rng.random_range(-0.5..1.5)).collect();
            shares.extend([0.0, 1.0, f32::INFINITY, f32::NEG_INFINITY]);
            // Knot positions themselves, where segments meet.
            shares.extend(cal.knots().iter().map(|k| k.z as f32));
            shares.sort_by(f32::total_cmp);
            let confidences: Vec<f32> = shares.iter().map(|&r| cal.confidence(r)).collect();
            prop_assert!(confidences.iter().all(|&c| c > 0.0 && c < 1.0), "{:?}", confidences);
            prop_assert!(confidences.windows(2).all(|w| w[0] <= w[1]), "{:?}", confidences);
            prop_assert_eq!(cal.confidence(f32::NAN), confidences[0]);
        }

        #[test]
        fn the_lead_share_is_its_definition_and_ignores_a_common_shift_and_scale(
            mut scores in prop::collection::vec(-1.0f32..1.0, 0..25),
            scale in 0.05f32..20.0,
            shift in -1.0f32..1.0,
            held_out in prop::collection::vec(any::<bool>(), 25),
        ) {
            scores.sort_by(|a, b| b.total_cmp(a));
            // Held-out places score -inf wherever they rank.
            let with_held_out: Vec<f32> = scores
                .iter()
                .zip(&held_out)
                .flat_map(|(&s, &h)| if h { vec![s, f32::NEG_INFINITY] } else { vec![s] })
                .collect();
            let share = lead_share(&with_held_out);
            prop_assert!((0.0..=1.0).contains(&share));
            prop_assert!((f64::from(share) - lead_share_by_definition(&scores)).abs() < 1e-5);
            let moved: Vec<f32> = scores.iter().map(|&s| scale * s + shift).collect();
            // Rounding of the moved scores, relative to their spread, bounds the difference.
            let spread = scores.first().zip(scores.last()).map_or(0.0, |(a, b)| a - b);
            if spread > 1e-3 {
                prop_assert!((lead_share(&moved) - share).abs() < 1e-3, "{} vs {}", lead_share(&moved), share);
            }
            // A higher best score never lowers the share.
            if let Some(first) = scores.first().copied() {
                let mut higher = scores.clone();
                higher[0] = first + 0.1;
                prop_assert!(lead_share(&higher) >= share - 1e-6);
            }
        }
    }

    #[test]
    fn lead_shares_of_hand_made_rankings() {
        assert_eq!(lead_share(&[]), 0.0);
        assert_eq!(lead_share(&[0.4]), 1.0);
        assert_eq!(lead_share(&[f32::NEG_INFINITY, 0.4, f32::NAN]), 1.0);
        assert_eq!(lead_share(&[0.5, 0.5, 0.5]), 0.0);
        assert!((lead_share(&[0.9, 0.5, 0.4]) - 0.8).abs() < 1e-6);
        // A tie for first: no lead whatever the spread.
        assert_eq!(lead_share(&[0.9, 0.9, 0.1]), 0.0);
        // Only the first LEAD_SHARE_RANKS places count: the 11th does not widen the spread.
        let mut ranked: Vec<f32> = (0..LEAD_SHARE_RANKS)
            .map(|i| 1.0 - 0.1 * i as f32)
            .collect();
        let share = lead_share(&ranked);
        assert!((share - 0.1 / 0.9).abs() < 1e-6, "{share}");
        ranked.push(-5.0);
        assert_eq!(lead_share(&ranked), share);
    }

    #[test]
    fn well_specified_data_are_calibrated_and_the_rule_holds_out_of_sample() {
        let mut rng = StdRng::seed_from_u64(20240611);
        let train = draw(&mut rng, 3000, well_specified);
        let test = draw(&mut rng, 5000, well_specified);
        let cal = fit_calibration(&train, &CalibrationParams::default()).unwrap();
        assert_eq!(cal.input(), CalibrationInput::LeadShare);
        let pairs: Vec<(f32, bool)> = test
            .iter()
            .map(|s| (cal.confidence(s.lead_share), s.correct))
            .collect();
        let ece = expected_calibration_error(&pairs, 15);
        assert!(ece < 0.03, "ECE {ece}");
        // The curve follows the generating probability.
        for r in [0.1f32, 0.4, 0.7] {
            let truth = sigmoid(well_specified(f64::from(r)));
            assert!(
                (f64::from(cal.confidence(r)) - truth).abs() < 0.08,
                "at {r}: {} vs {truth}",
                cal.confidence(r)
            );
        }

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
    fn a_lead_share_that_lowers_correctness_gives_a_flat_curve() {
        // Correctness falling with the share cannot be expressed by a non-decreasing curve: PAV
        // pools everything into the base rate.
        let mut rng = StdRng::seed_from_u64(7);
        let samples = draw(&mut rng, 2000, |r| -10.0 * (r - 0.5));
        let cal = fit_calibration(&samples, &CalibrationParams::default()).unwrap();
        let low = cal.confidence(0.0);
        let high = cal.confidence(1.0);
        assert!(high - low < 0.05, "{low} {high}");
        let base = samples.iter().filter(|s| s.correct).count() as f32 / 2000.0;
        assert!((cal.confidence(0.5) - base).abs() < 0.05);
    }

    fn sample(lead_share: f32, correct: bool) -> CalibrationSample {
        CalibrationSample {
            lead_share,
            correct,
            condition: None,
        }
    }

    #[test]
    fn fitting_rejects_too_little_evidence_and_non_finite_inputs() {
        let params = CalibrationParams::default();
        let mixed = |n: usize, correct: usize| -> Vec<CalibrationSample> {
            (0..n)
                .map(|i| sample(0.3 + 0.6 * i as f32 / n as f32, i < correct))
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
        bad[7].lead_share = f32::NAN;
        bad[9].lead_share = f32::INFINITY;
        assert_eq!(
            fit_calibration(&bad, &params),
            Err(CalibrationError::NonFinite { index: 7 })
        );
        bad[7].lead_share = 0.5;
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
            .map(|s| (cal.confidence(s.lead_share), s.correct))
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
    fn a_hard_held_out_condition_binds_the_rule() {
        // Condition 0 is always answered right; condition 1 only at high lead shares, and a
        // third of its answers below 0.9 are wrong.
        let mut samples: Vec<CalibrationSample> = (0..300)
            .map(|i| CalibrationSample {
                lead_share: i as f32 / 300.0,
                correct: true,
                condition: Some(0),
            })
            .collect();
        samples.extend((0..100).map(|i| {
            let lead_share = i as f32 / 100.0;
            CalibrationSample {
                lead_share,
                correct: lead_share >= 0.9 || i % 3 != 0,
                condition: Some(1),
            }
        }));
        let target = 0.95;
        let cal = fit_calibration(&samples, &CalibrationParams::default()).unwrap();
        let pooled_samples: Vec<CalibrationSample> = samples
            .iter()
            .map(|s| CalibrationSample {
                condition: None,
                ..*s
            })
            .collect();
        let pooled = fit_calibration(&pooled_samples, &CalibrationParams::default()).unwrap();
        let rule = cal.threshold_for_precision(target).unwrap();
        let pooled_rule = pooled.threshold_for_precision(target).unwrap();
        assert!(!rule.accepts_nothing());
        assert!(
            rule.accepted_share < pooled_rule.accepted_share,
            "{rule:?} {pooled_rule:?}"
        );
        // Brute force over the confidence levels: the rule's level is the lowest at which the
        // pooled set and every condition with enough accepted samples reach the target.
        let pairs: Vec<(f32, bool, Option<u32>)> = samples
            .iter()
            .map(|s| (cal.confidence(s.lead_share), s.correct, s.condition))
            .collect();
        let passes = |t: f32| {
            let precision = |sel: Vec<bool>| {
                let n = sel.len();
                (
                    n,
                    sel.iter().filter(|&&ok| ok).count() as f64 / n.max(1) as f64,
                )
            };
            let (n, p) = precision(pairs.iter().filter(|x| x.0 >= t).map(|x| x.1).collect());
            let conditions_ok = [Some(0), Some(1)].iter().all(|&c| {
                let (n, p) = precision(
                    pairs
                        .iter()
                        .filter(|x| x.0 >= t && x.2 == c)
                        .map(|x| x.1)
                        .collect(),
                );
                n < MIN_JUDGED_PER_CONDITION || p >= target
            });
            n > 0 && p >= target && conditions_ok
        };
        let mut levels: Vec<f32> = pairs.iter().map(|p| p.0).collect();
        levels.sort_by(f32::total_cmp);
        levels.dedup();
        let lowest = levels.iter().copied().find(|&t| passes(t));
        assert_eq!(Some(rule.min_confidence), lowest);
        // Pooled, the easy condition's 300 right answers buy acceptance where condition 1 is
        // right only two times in three.
        let hard_at_pooled: Vec<bool> = samples
            .iter()
            .filter(|s| {
                s.condition == Some(1) && pooled_rule.accepts(pooled.confidence(s.lead_share))
            })
            .map(|s| s.correct)
            .collect();
        let hard_precision =
            hard_at_pooled.iter().filter(|&&ok| ok).count() as f64 / hard_at_pooled.len() as f64;
        assert!(hard_precision < target, "{hard_precision}");
    }

    /// `draw`, all of condition `c`.
    fn of_condition(mut samples: Vec<CalibrationSample>, c: u32) -> Vec<CalibrationSample> {
        for s in &mut samples {
            s.condition = Some(c);
        }
        samples
    }

    /// The transfer check of condition `c`.
    fn transfer_of(cal: &Calibration, c: u32) -> ConditionTransfer {
        *cal.transfer()
            .iter()
            .find(|t| t.condition == Some(c))
            .unwrap_or_else(|| panic!("condition {c} not judged: {:?}", cal.transfer()))
    }

    #[test]
    fn conditions_alike_transfer_well_and_a_hard_one_does_not() {
        let mut rng = StdRng::seed_from_u64(21);
        let mut alike = of_condition(draw(&mut rng, 400, well_specified), 0);
        alike.extend(of_condition(draw(&mut rng, 400, well_specified), 1));
        let cal = fit_calibration(&alike, &CalibrationParams::default()).unwrap();
        assert_eq!(cal.transfer().len(), 2);
        for t in cal.transfer() {
            assert!(t.ece < 0.08, "{t:?}");
            assert!((t.mean_confidence - t.accuracy).abs() < 0.06, "{t:?}");
        }
        // A third condition, right only at the highest lead shares: the curve of the other two
        // over-states it, and it under-states them less (they are two of three in its fit).
        let mut with_hard = alike.clone();
        with_hard.extend(of_condition(draw(&mut rng, 300, |r| 20.0 * (r - 0.9)), 2));
        let cal = fit_calibration(&with_hard, &CalibrationParams::default()).unwrap();
        let hard = transfer_of(&cal, 2);
        assert!(hard.ece > 0.25, "{hard:?}");
        assert!(hard.mean_confidence > hard.accuracy + 0.25, "{hard:?}");
        let easy_worst = cal
            .transfer()
            .iter()
            .filter(|t| t.condition != Some(2))
            .map(|t| t.ece)
            .fold(0.0, f64::max);
        assert!(easy_worst < hard.ece, "{:?}", cal.transfer());
        let (mean, worst) = cal.transfer_ece().unwrap();
        assert_eq!(worst, hard.ece);
        let by_hand = cal.transfer().iter().map(|t| t.ece).sum::<f64>() / 3.0;
        assert!((mean - by_hand).abs() < 1e-12);
    }

    #[test]
    fn the_transfer_check_is_the_fit_of_the_other_conditions() {
        // Computed again through the public API: fit the complement, score the condition with
        // `confidence`, take the ECE of those pairs.
        let mut rng = StdRng::seed_from_u64(22);
        let mut samples = of_condition(draw(&mut rng, 250, well_specified), 0);
        samples.extend(of_condition(draw(&mut rng, 150, |r| 6.0 * (r - 0.6)), 1));
        samples.extend(of_condition(draw(&mut rng, 100, |r| 12.0 * (r - 0.2)), 7));
        let params = CalibrationParams::default();
        let cal = fit_calibration(&samples, &params).unwrap();
        assert_eq!(cal.transfer().len(), 3);
        for t in cal.transfer() {
            let (own, others): (Vec<_>, Vec<_>) =
                samples.iter().partition(|s| s.condition == t.condition);
            let fitted = fit_calibration(&others, &params).unwrap();
            let pairs: Vec<(f32, bool)> = own
                .iter()
                .map(|s| (fitted.confidence(s.lead_share), s.correct))
                .collect();
            assert_eq!(t.samples, own.len());
            assert!((t.ece - expected_calibration_error(&pairs, TRANSFER_BINS)).abs() < 1e-12);
            let accuracy = pairs.iter().filter(|p| p.1).count() as f64 / pairs.len() as f64;
            assert!((t.accuracy - accuracy).abs() < 1e-12);
        }
    }

    #[test]
    fn the_transfer_check_needs_two_judged_conditions() {
        let mut rng = StdRng::seed_from_u64(23);
        let params = CalibrationParams::default();
        // One condition (or none known): nothing to transfer to.
        let one = of_condition(draw(&mut rng, 300, well_specified), 0);
        let cal = fit_calibration(&one, &params).unwrap();
        assert!(cal.transfer().is_empty() && cal.transfer_ece().is_none());
        let unknown = draw(&mut rng, 300, well_specified);
        assert!(fit_calibration(&unknown, &params)
            .unwrap()
            .transfer()
            .is_empty());
        // A second condition below MIN_TRANSFER_SAMPLES is not judged, so neither is the first.
        let mut small_second = one.clone();
        small_second.extend(of_condition(
            draw(&mut rng, MIN_TRANSFER_SAMPLES - 1, well_specified),
            1,
        ));
        assert!(fit_calibration(&small_second, &params)
            .unwrap()
            .transfer()
            .is_empty());
        // Conditions that are always right still give the hard one a curve (near 1) to be judged
        // by, although alone they could not be fitted.
        let mut always_right = of_condition(draw(&mut rng, 200, |_| 50.0), 0);
        always_right.extend(of_condition(draw(&mut rng, 200, |_| 50.0), 1));
        always_right.extend(of_condition(draw(&mut rng, 100, |r| 10.0 * (r - 0.7)), 2));
        let cal = fit_calibration(&always_right, &params).unwrap();
        let hard = transfer_of(&cal, 2);
        assert!(hard.mean_confidence > 0.98 && hard.ece > 0.5, "{hard:?}");
        // A calibration stored before the check existed reads, with no check.
        let mut old = serde_json::to_value(&cal).unwrap();
        if let Some(fields) = old.as_object_mut() {
            assert!(fields.remove("transfer").is_some());
        }
        let back: Calibration = serde_json::from_value(old).unwrap();
        assert!(back.transfer().is_empty() && back.transfer_ece().is_none());
    }

    #[test]
    fn the_noise_floor_is_the_ece_of_outcomes_drawn_from_the_confidences() {
        // Two answers at 0.5 in one bin: the ECE is |k / 2 - 0.5| for k ~ Binomial(2, 0.5), so
        // 0.5 with probability 1/2 and 0 otherwise: mean 0.25, 90th percentile 0.5.
        let (mean, p90) = ece_noise_floor(&[0.5, 0.5], 10, 20_000, 1);
        assert!((mean - 0.25).abs() < 0.01, "{mean}");
        assert_eq!(p90, 0.5);
        // Certain answers are never off.
        assert_eq!(ece_noise_floor(&[1.0, 0.0, 1.0], 10, 100, 2), (0.0, 0.0));
        assert_eq!(ece_noise_floor(&[], 10, 100, 2), (0.0, 0.0));
        assert_eq!(ece_noise_floor(&[0.5], 10, 0, 2), (0.0, 0.0));
        // The same seed gives the same floor; more answers give a lower one (about 1 / sqrt(n)).
        let spread =
            |n: usize| -> Vec<f32> { (0..n).map(|i| (i as f32 + 0.5) / n as f32).collect() };
        assert_eq!(
            ece_noise_floor(&spread(200), 10, 300, 3),
            ece_noise_floor(&spread(200), 10, 300, 3)
        );
        let (small, _) = ece_noise_floor(&spread(100), 10, 500, 4);
        let (large, large_p90) = ece_noise_floor(&spread(1600), 10, 500, 4);
        assert!(
            large < small / 3.0 && large > small / 5.0,
            "{small} {large}"
        );
        assert!(large_p90 >= large);
    }

    #[test]
    fn an_unreachable_target_accepts_nothing() {
        // Identical inputs, half correct: one block at confidence (50 + 1) / (100 + 2) = 0.5.
        let samples: Vec<CalibrationSample> = (0..100).map(|i| sample(0.7, i % 2 == 0)).collect();
        let cal = fit_calibration(&samples, &CalibrationParams::default()).unwrap();
        assert_eq!(cal.knots().len(), 1);
        assert!((cal.confidence(0.7) - 0.5).abs() < 1e-6);
        assert_eq!(cal.confidence(0.1), cal.confidence(1.0));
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
                let share = i as f32 / 200.0;
                sample(share, share > 0.4)
            })
            .collect();
        let cal = fit_calibration(&samples, &CalibrationParams::default()).unwrap();
        let low = cal.confidence(0.0);
        let high = cal.confidence(1.0);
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
        assert_eq!(back.input(), cal.input());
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
        for r in [0.0, 0.3, 0.6, 0.9] {
            assert!((back.confidence(r) - cal.confidence(r)).abs() < 1e-6);
        }
        // A calibration stored by an older build (of score and margin) does not read as one.
        let mut old: serde_json::Value = serde_json::from_str(&json).unwrap();
        if let Some(fields) = old.as_object_mut() {
            fields.remove("input");
            fields.insert("score_slope".into(), serde_json::json!(1.0));
            fields.insert("margin_slope".into(), serde_json::json!(2.0));
        }
        assert!(serde_json::from_value::<Calibration>(old).is_err());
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
