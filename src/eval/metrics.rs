//! Place-recognition metrics: recall@k with a ground-truth tolerance, the precision-recall curve
//! obtained by sweeping an acceptance threshold over the best-place score, its area, max F1 and
//! recall at 100% precision.

use serde::{Deserialize, Serialize};

/// The ranked answer to one query: candidate places, best first.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QueryOutcome {
    /// Place index the query was taken at (ground truth).
    pub truth: usize,
    /// Top candidate places with their scores (higher is better), sorted by score descending.
    pub ranked: Vec<(usize, f32)>,
}

impl QueryOutcome {
    /// The outcome of a query at place `truth` ranked as `ranked` (best first): its first 5.
    pub fn of_ranking(truth: usize, ranked: &[crate::recognize::PlaceScore]) -> Self {
        QueryOutcome {
            truth,
            ranked: ranked
                .iter()
                .take(5)
                .map(|p| (p.place as usize, p.score))
                .collect(),
        }
    }
}

/// Ground truth with a tolerance: places are `stride` frames apart and a match is correct when it
/// lies within `tolerance` frames of the truth.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Tolerance {
    pub frames: usize,
    pub stride: usize,
}

impl Tolerance {
    /// True when place `matched` is within the tolerance of place `truth`.
    pub fn is_correct(&self, truth: usize, matched: usize) -> bool {
        truth.abs_diff(matched).saturating_mul(self.stride.max(1)) <= self.frames
    }
}

/// One point of the precision-recall curve: every query whose best score is at least `threshold`
/// is accepted.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PrPoint {
    pub threshold: f32,
    pub precision: f64,
    pub recall: f64,
}

/// Summary metrics of one method on one query set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub queries: usize,
    pub recall_at_1: f64,
    pub recall_at_5: f64,
    /// Area under the PR curve as average precision: sum over thresholds of
    /// (recall gain) x precision, i.e. the step curve without interpolation.
    pub pr_auc: f64,
    pub max_f1: f64,
    /// Largest recall reached while every accepted query is correct (0 if the top-scored query
    /// is already wrong).
    pub recall_at_100_precision: f64,
    /// The PR curve, from the strictest threshold to accepting everything. Serialised thinned to
    /// [`SERIALIZED_PR_POINTS`] points (first and last kept): one point per query made each study
    /// row of a Nordland run 300 KB and a results.json 23 MB, too large to keep in the repository
    /// run after run. The summary metrics above are computed from the full curve.
    #[serde(serialize_with = "serialize_thinned_pr")]
    pub pr: Vec<PrPoint>,
}

/// Points of a PR curve written by serialisation (see [`Metrics::pr`]); enough for any plot.
pub const SERIALIZED_PR_POINTS: usize = 101;

fn serialize_thinned_pr<S: serde::Serializer>(
    points: &[PrPoint],
    serializer: S,
) -> Result<S::Ok, S::Error> {
    serializer.collect_seq(thin_pr(points, SERIALIZED_PR_POINTS))
}

/// At most `max` (>= 2) points of a PR curve at evenly spaced indices `k * (n - 1) / (max - 1)`
/// (integer division), so the first and last points are kept.
pub fn thin_pr(points: &[PrPoint], max: usize) -> Vec<PrPoint> {
    let n = points.len();
    if n <= max || max < 2 {
        return points.to_vec();
    }
    (0..max).map(|k| points[k * (n - 1) / (max - 1)]).collect()
}

/// The PR curve of (best score, correct) pairs. Queries with equal scores are accepted together,
/// so ties cannot be ordered in the method's favour.
pub fn pr_curve(scored: &[(f32, bool)]) -> Vec<PrPoint> {
    let total = scored.len();
    if total == 0 {
        return Vec::new();
    }
    let mut sorted: Vec<(f32, bool)> = scored.to_vec();
    sorted.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut points = Vec::new();
    let mut accepted = 0usize;
    let mut correct = 0usize;
    let mut i = 0;
    while i < sorted.len() {
        let threshold = sorted[i].0;
        while i < sorted.len() && sorted[i].0.total_cmp(&threshold).is_eq() {
            accepted += 1;
            correct += usize::from(sorted[i].1);
            i += 1;
        }
        points.push(PrPoint {
            threshold,
            precision: correct as f64 / accepted as f64,
            recall: correct as f64 / total as f64,
        });
    }
    points
}

/// Average precision of a curve from [`pr_curve`]: sum of (recall_k - recall_{k-1}) * precision_k.
pub fn average_precision(points: &[PrPoint]) -> f64 {
    let mut previous = 0.0;
    let mut area = 0.0;
    for p in points {
        area += (p.recall - previous) * p.precision;
        previous = p.recall;
    }
    area
}

/// Max F1 = 2PR / (P + R) over the curve's points (0 for an empty or all-wrong curve).
pub fn max_f1(points: &[PrPoint]) -> f64 {
    points
        .iter()
        .filter(|p| p.precision + p.recall > 0.0)
        .map(|p| 2.0 * p.precision * p.recall / (p.precision + p.recall))
        .fold(0.0, f64::max)
}

/// Largest recall among the points with precision exactly 1.
pub fn recall_at_full_precision(points: &[PrPoint]) -> f64 {
    points
        .iter()
        .take_while(|p| p.precision >= 1.0)
        .map(|p| p.recall)
        .fold(0.0, f64::max)
}

/// All metrics for a set of query outcomes.
pub fn evaluate(outcomes: &[QueryOutcome], tolerance: Tolerance) -> Metrics {
    let queries = outcomes.len();
    let mut hits_1 = 0usize;
    let mut hits_5 = 0usize;
    let mut scored = Vec::with_capacity(queries);
    for outcome in outcomes {
        let correct_at = |k: usize| {
            outcome
                .ranked
                .iter()
                .take(k)
                .any(|&(p, _)| tolerance.is_correct(outcome.truth, p))
        };
        let top1 = correct_at(1);
        hits_1 += usize::from(top1);
        hits_5 += usize::from(correct_at(5));
        // A query with no candidate at all can never be accepted.
        let best = outcome
            .ranked
            .first()
            .map_or(f32::NEG_INFINITY, |&(_, s)| s);
        scored.push((best, top1));
    }
    let pr = pr_curve(&scored);
    let frac = |n: usize| {
        if queries == 0 {
            0.0
        } else {
            n as f64 / queries as f64
        }
    };
    Metrics {
        queries,
        recall_at_1: frac(hits_1),
        recall_at_5: frac(hits_5),
        pr_auc: average_precision(&pr),
        max_f1: max_f1(&pr),
        recall_at_100_precision: recall_at_full_precision(&pr),
        pr,
    }
}

/// Mean, median and 95th percentile of a list of durations in microseconds.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LatencyStats {
    pub mean_us: f64,
    pub p50_us: f64,
    pub p95_us: f64,
}

impl LatencyStats {
    /// Nearest-rank percentiles; all zero for an empty list.
    pub fn from_micros(samples: &[f64]) -> LatencyStats {
        if samples.is_empty() {
            return LatencyStats {
                mean_us: 0.0,
                p50_us: 0.0,
                p95_us: 0.0,
            };
        }
        let mut sorted = samples.to_vec();
        sorted.sort_by(f64::total_cmp);
        let rank = |q: f64| {
            let index = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
            sorted[index]
        };
        LatencyStats {
            mean_us: sorted.iter().sum::<f64>() / sorted.len() as f64,
            p50_us: rank(0.5),
            p95_us: rank(0.95),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn pr_curve_of_a_hand_built_list() {
        // Scores 0.9 (ok), 0.8 (wrong), 0.7 (ok), 0.6 (ok), 0.5 (wrong).
        let scored = [
            (0.7, true),
            (0.9, true),
            (0.5, false),
            (0.8, false),
            (0.6, true),
        ];
        let pr = pr_curve(&scored);
        let expect = [
            (1.0, 0.2),
            (0.5, 0.2),
            (2.0 / 3.0, 0.4),
            (0.75, 0.6),
            (0.6, 0.6),
        ];
        assert_eq!(pr.len(), 5);
        for (p, (precision, recall)) in pr.iter().zip(expect) {
            assert!(
                close(p.precision, precision) && close(p.recall, recall),
                "{p:?}"
            );
        }
        // AP = 0.2 * 1 + 0 + 0.2 * 2/3 + 0.2 * 0.75 + 0.
        assert!(close(average_precision(&pr), 0.2 + 0.2 * 2.0 / 3.0 + 0.15));
        // F1 at (0.75, 0.6) = 0.9 / 1.35.
        assert!(close(max_f1(&pr), 2.0 * 0.75 * 0.6 / 1.35));
        assert!(close(recall_at_full_precision(&pr), 0.2));
    }

    #[test]
    fn ties_are_accepted_together() {
        let pr = pr_curve(&[(0.5, false), (0.5, true), (0.4, true)]);
        assert_eq!(pr.len(), 2);
        assert!(close(pr[0].precision, 0.5) && close(pr[0].recall, 1.0 / 3.0));
        assert!(close(recall_at_full_precision(&pr), 0.0));
    }

    #[test]
    fn perfect_and_hopeless_methods() {
        let perfect = pr_curve(&[(0.9, true), (0.8, true)]);
        assert!(close(average_precision(&perfect), 1.0));
        assert!(close(max_f1(&perfect), 1.0));
        assert!(close(recall_at_full_precision(&perfect), 1.0));
        let hopeless = pr_curve(&[(0.9, false), (0.8, false)]);
        assert!(close(average_precision(&hopeless), 0.0));
        assert!(close(max_f1(&hopeless), 0.0));
        assert!(pr_curve(&[]).is_empty());
    }

    #[test]
    fn tolerance_counts_frames_not_places() {
        let t = Tolerance {
            frames: 2,
            stride: 1,
        };
        assert!(
            t.is_correct(10, 8)
                && t.is_correct(10, 12)
                && !t.is_correct(10, 13)
                && !t.is_correct(3, 0)
        );
        let strided = Tolerance {
            frames: 2,
            stride: 2,
        };
        assert!(strided.is_correct(10, 11) && !strided.is_correct(10, 12));
        let exact = Tolerance {
            frames: 0,
            stride: 5,
        };
        assert!(exact.is_correct(4, 4) && !exact.is_correct(4, 5));
    }

    #[test]
    fn evaluate_uses_tolerance_and_top_five() {
        let t = Tolerance {
            frames: 1,
            stride: 1,
        };
        let outcomes = vec![
            QueryOutcome {
                truth: 0,
                ranked: vec![(0, 0.9), (5, 0.1)],
            },
            QueryOutcome {
                truth: 10,
                ranked: vec![(11, 0.8), (10, 0.7)],
            },
            QueryOutcome {
                truth: 20,
                ranked: vec![(3, 0.95), (4, 0.5), (5, 0.4), (6, 0.3), (21, 0.2)],
            },
            QueryOutcome {
                truth: 30,
                ranked: vec![
                    (3, 0.3),
                    (4, 0.2),
                    (5, 0.1),
                    (6, 0.05),
                    (7, 0.0),
                    (30, -0.1),
                ],
            },
        ];
        let m = evaluate(&outcomes, t);
        assert_eq!(m.queries, 4);
        assert!(close(m.recall_at_1, 0.5));
        assert!(close(m.recall_at_5, 0.75));
        // Sorted best scores: 0.95 wrong, 0.9 ok, 0.8 ok, 0.3 wrong.
        assert!(close(m.recall_at_100_precision, 0.0));
        assert!(close(m.pr_auc, 0.25 * 0.5 + 0.25 * 2.0 / 3.0));
        assert!(close(m.max_f1, 2.0 * (2.0 / 3.0) * 0.5 / (2.0 / 3.0 + 0.5)));
        let strict = evaluate(
            &outcomes,
            Tolerance {
                frames: 0,
                stride: 1,
            },
        );
        assert!(close(strict.recall_at_1, 0.25));
    }

    #[test]
    fn latency_percentiles() {
        let samples: Vec<f64> = (1..=100).map(f64::from).collect();
        let s = LatencyStats::from_micros(&samples);
        assert!(close(s.mean_us, 50.5) && close(s.p50_us, 50.0) && close(s.p95_us, 95.0));
        assert_eq!(LatencyStats::from_micros(&[]).p95_us, 0.0);
    }
    #[test]
    fn thinning_keeps_the_ends_and_spacing() {
        let curve: Vec<PrPoint> = (0..1000)
            .map(|i| PrPoint {
                threshold: -(i as f32),
                precision: 1.0,
                recall: i as f64 / 999.0,
            })
            .collect();
        let thin = thin_pr(&curve, 101);
        assert_eq!(thin.len(), 101);
        assert_eq!(thin[0], curve[0]);
        assert_eq!(thin[100], curve[999]);
        assert_eq!(thin[50], curve[50 * 999 / 100]);
        assert_eq!(thin_pr(&curve[..7], 101).len(), 7);
    }

    #[test]
    fn serialised_curves_are_thinned_but_metrics_are_not() {
        let scored: Vec<(f32, bool)> = (0..5000).map(|i| (i as f32, i % 3 == 0)).collect();
        let pr = pr_curve(&scored);
        assert_eq!(pr.len(), 5000);
        let metrics = Metrics {
            queries: 5000,
            recall_at_1: 0.5,
            recall_at_5: 0.5,
            pr_auc: average_precision(&pr),
            max_f1: max_f1(&pr),
            recall_at_100_precision: recall_at_full_precision(&pr),
            pr: pr.clone(),
        };
        let json = serde_json::to_value(&metrics).unwrap();
        let written = json["pr"].as_array().unwrap();
        assert_eq!(written.len(), SERIALIZED_PR_POINTS);
        assert_eq!(written[0]["recall"].as_f64(), Some(pr[0].recall));
        assert_eq!(
            written[SERIALIZED_PR_POINTS - 1]["recall"].as_f64(),
            Some(pr[4999].recall)
        );
        assert_eq!(json["pr_auc"].as_f64(), Some(metrics.pr_auc));
    }
}
