//! The service's answer to a burst of frame descriptors: which scan serves it, the decision, and a
//! confidence that is a calibrated probability of being right when the map could calibrate itself.
//!
//! The HTTP query route and `placerec eval`'s `service` row both call [`answer_burst`], so an eval
//! row is what the service would answer.

use serde::{Deserialize, Serialize};

use super::calibration::{
    fit_calibration, lead_share, Calibration, CalibrationError, CalibrationParams, LEAD_SHARE_RANKS,
};
use super::index::{IndexError, TemplateIndex};
use super::leave_one_out::{leave_one_out_samples, LeaveOneOutConfig};
use super::policy::{Decision, MatchPolicy, PlaceScore, Recognition, UnknownReason};
use super::rerank::{self, halge_rescore, hierarchical, RerankMode, RerankModels};
use crate::features::Frame;

/// Default precision the calibrated acceptance aims for.
pub const DEFAULT_TARGET_PRECISION: f64 = 0.95;

/// How an answer is accepted.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Acceptance {
    /// By the map's calibration at the target precision; by threshold and margin while the map
    /// has none (too few leave-one-out samples).
    #[default]
    Calibrated,
    /// Always by threshold and margin (an explicit override).
    Threshold,
}

/// Everything that decides an answer besides the index.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AnswerPolicy {
    /// Threshold (on the best cosine) and margin (on the ranking scores).
    pub threshold: MatchPolicy,
    pub acceptance: Acceptance,
    /// In (0, 1].
    pub target_precision: f64,
    /// The second stage to run on the first `rerank_shortlist` places; it runs when the index
    /// carries models of that mode ([`TemplateIndex::with_rerank`]).
    pub rerank: RerankMode,
    pub rerank_shortlist: usize,
}

/// What the second stage did for one answer.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct RerankRun {
    /// The mode that ran (`None` also when the setting asked for one whose models the index does
    /// not carry yet).
    pub mode: RerankMode,
    /// Shortlisted places that had a model and were re-scored.
    pub rescored: usize,
    pub ms: f64,
}

/// The calibration of one query length.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct FrameCalibration {
    /// Query frames the samples had.
    pub frames: usize,
    /// Leave-one-out samples drawn, and how many of them were answered right.
    pub samples: usize,
    pub correct: usize,
    /// Whether the samples were scored by the two-stage search.
    pub two_stage: bool,
    pub calibration: Option<Calibration>,
    /// Why there is no calibration (e.g. too few samples): such queries use threshold and margin.
    pub fallback: Option<String>,
}

/// A map's calibrations, one per query length it was fitted for (1 frame and f frames).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
pub struct MapCalibration {
    pub by_frames: Vec<FrameCalibration>,
}

impl MapCalibration {
    /// Fits the calibrations of `index` for single-frame queries and for full bursts of
    /// `frames_per_template` frames, each scored as such a query is ([`uses_two_stage`]).
    pub fn fit(
        index: &TemplateIndex,
        frame_len: usize,
        frames_per_template: usize,
        loo: &LeaveOneOutConfig,
        params: &CalibrationParams,
    ) -> Result<MapCalibration, IndexError> {
        let mut lengths = vec![1, frames_per_template.max(1)];
        lengths.dedup();
        let mut by_frames = Vec::with_capacity(lengths.len());
        for frames in lengths {
            let two_stage = two_stage_serves(index, frames, frame_len, frames_per_template);
            let samples = leave_one_out_samples(index, frame_len, frames, two_stage, loo)?;
            let correct = samples.iter().filter(|s| s.correct).count();
            let (calibration, fallback) = match fit_calibration(&samples, params) {
                Ok(c) => (Some(c), None),
                Err(e @ CalibrationError::TooFewSamples { .. }) => (None, Some(e.to_string())),
                Err(e) => (None, Some(format!("calibration failed: {e}"))),
            };
            by_frames.push(FrameCalibration {
                frames,
                samples: samples.len(),
                correct,
                two_stage,
                calibration,
                fallback,
            });
        }
        Ok(MapCalibration { by_frames })
    }

    /// The calibration for a query of `frames` frames: the fitted one of the nearest length
    /// (ties: the shorter), or `None` when none was fitted.
    pub fn for_frames(&self, frames: usize) -> Option<&Calibration> {
        self.by_frames
            .iter()
            .filter_map(|f| f.calibration.as_ref().map(|c| (f.frames, c)))
            .min_by_key(|(k, _)| (k.abs_diff(frames), *k))
            .map(|(_, c)| c)
    }
}

/// Which scan answered.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Scan {
    /// Empty index or featureless query: nothing scanned.
    None,
    Exact,
    TwoStage,
    /// Exact, over the places a geo filter let through only.
    GeoFiltered,
}

impl Scan {
    pub fn as_str(self) -> &'static str {
        match self {
            Scan::None => "none",
            Scan::Exact => "exact",
            Scan::TwoStage => "two_stage",
            Scan::GeoFiltered => "geo_filtered",
        }
    }
}

/// An answer.
#[derive(Clone, Debug, PartialEq)]
pub struct Answer {
    pub decision: Decision,
    /// The best place whatever the decision.
    pub best: Option<PlaceScore>,
    /// Top places, best first.
    pub ranked: Vec<PlaceScore>,
    pub scan: Scan,
    /// Lead of the best place's score over the runner-up's (the best score when alone).
    pub margin: f32,
    /// The calibrated probability that `best` is right, or the heuristic of threshold and
    /// margin when the map has no calibration or a second stage re-ranked (`calibrated = false`).
    pub confidence: f32,
    pub calibrated: bool,
    pub rerank: RerankRun,
}

/// Whether a query of `frames` frames is served by the two-stage search of `index`: it needs a
/// compact form that can align it (one compact row per frame, or a full-length burst).
pub fn two_stage_serves(
    index: &TemplateIndex,
    frames: usize,
    frame_len: usize,
    frames_per_template: usize,
) -> bool {
    match index.compact_frame_len() {
        Some(segment) => segment == frame_len || frames == frames_per_template,
        None => false,
    }
}

/// Whether a burst of frame `descriptors` is answered by the two-stage search of `index` (also
/// needs a descriptor in every frame); everything else is scanned exactly.
pub fn uses_two_stage(
    index: &TemplateIndex,
    descriptors: &[Vec<f32>],
    frame_len: usize,
    frames_per_template: usize,
) -> bool {
    two_stage_serves(index, descriptors.len(), frame_len, frames_per_template)
        && descriptors.iter().all(|d| d.iter().any(|&v| v != 0.0))
}

/// The confidence of an uncalibrated map: 0 at the threshold or with no lead over the runner-up,
/// 1 with a lead of twice the margin at a cosine halfway between the threshold and 1 or above.
pub fn heuristic_confidence(cosine: f32, lead: Option<f32>, policy: &MatchPolicy) -> f32 {
    let threshold = policy.threshold;
    let above = ((cosine - threshold) / ((1.0 - threshold) / 2.0).max(1e-6)).clamp(0.0, 1.0);
    let lead = match lead {
        None => 1.0,
        Some(lead) => (lead / (2.0 * policy.margin).max(1e-6)).clamp(0.0, 1.0),
    };
    above * lead
}

/// Answers a burst of 1..=f frame descriptors against `index` with the calibration it carries
/// ([`TemplateIndex::with_calibration`]) and, when `policy.rerank` asks for it and the index
/// carries its models, the second stage on the shortlist. `query_frame` (the burst's middle
/// frame, decoded) is what the hierarchical re-ranker reads; without it that stage does not run.
///
/// A re-ranked answer is decided by threshold (on the best place's first-stage cosine) and margin
/// (on the new scores), with the heuristic confidence: the map's calibration was fitted on the
/// first stage's scores, whose scale a re-ranker changes.
pub fn answer_burst(
    index: &TemplateIndex,
    descriptors: &[Vec<f32>],
    query_frame: Option<&Frame>,
    frame_len: usize,
    frames_per_template: usize,
    top_k: usize,
    policy: &AnswerPolicy,
) -> Result<Answer, IndexError> {
    answer_burst_among(
        index,
        descriptors,
        query_frame,
        (frame_len, frames_per_template),
        top_k,
        policy,
        None,
    )
}

/// What a query's position does to the search ([`crate::recognize::geo`]).
pub enum GeoConstraint<'a> {
    /// Only these places are scanned (a geo filter).
    Among(&'a [u64]),
    /// The appearance ranking's first [`PRIOR_SHORTLIST`] places, with every place in `near` (those
    /// the prior's penalty has not capped), are re-scored by `score - penalty(place)`.
    Prior {
        near: &'a [u64],
        penalty: &'a (dyn Fn(u64) -> f32 + Sync),
    },
}

/// Places of the appearance ranking the prior re-orders (beside the places near the fix): a
/// place further down trails the best by more than most penalties.
pub const PRIOR_SHORTLIST: usize = 50;

/// [`answer_burst`] with a query position: a filter scans only the places it lets through, the
/// prior re-scores the shortlist. Either answer is decided by threshold and margin on the new
/// order with the heuristic confidence, as a re-ranked one is: the map's calibration was fitted
/// on unconstrained rankings.
pub fn answer_burst_among(
    index: &TemplateIndex,
    descriptors: &[Vec<f32>],
    query_frame: Option<&Frame>,
    (frame_len, frames_per_template): (usize, usize),
    top_k: usize,
    policy: &AnswerPolicy,
    geo: Option<&GeoConstraint<'_>>,
) -> Result<Answer, IndexError> {
    let featureless = descriptors.iter().all(|d| d.iter().all(|&v| v == 0.0));
    if index.is_empty() || featureless {
        let reason = if index.is_empty() {
            UnknownReason::EmptyIndex
        } else {
            UnknownReason::BelowThreshold
        };
        return Ok(Answer {
            decision: Decision::Unknown { reason },
            best: None,
            ranked: Vec::new(),
            scan: Scan::None,
            margin: 0.0,
            confidence: 0.0,
            calibrated: false,
            rerank: RerankRun::default(),
        });
    }
    // A fused map scores fused frames: the query is fused by the snapshot's own weights.
    let fused: Option<Vec<Vec<f32>>> = match index.frame_transform() {
        Some(transform) => Some(
            descriptors
                .iter()
                .map(|d| {
                    // Its only error is a frame of the wrong length.
                    transform.apply(d).map_err(|_| IndexError::DimMismatch {
                        expected: transform.frame_len(),
                        got: d.len(),
                    })
                })
                .collect::<Result<_, _>>()?,
        ),
        None => None,
    };
    let descriptors = fused.as_deref().unwrap_or(descriptors);
    let refs: Vec<&[f32]> = descriptors.iter().map(Vec::as_slice).collect();
    // The confidence reads the lead share of the first LEAD_SHARE_RANKS places, whatever the
    // caller's top_k.
    let second = second_stage_models(index, policy)
        .filter(|m| m.mode() != RerankMode::Hierarchical || query_frame.is_some());
    let shortlist = if second.is_some() {
        policy.rerank_shortlist
    } else {
        0
    };
    let mut ranks = top_k.max(LEAD_SHARE_RANKS).max(shortlist);
    if matches!(geo, Some(GeoConstraint::Prior { .. })) {
        ranks = ranks.max(PRIOR_SHORTLIST);
    }
    let (mut recognition, scan) = if let Some(GeoConstraint::Among(among)) = geo {
        (
            index.recognize_frames_among(&refs, frame_len, ranks, &policy.threshold, among)?,
            Scan::GeoFiltered,
        )
    } else if uses_two_stage(index, descriptors, frame_len, frames_per_template) {
        (
            index.recognize_frames_two_stage(&refs, frame_len, ranks, &policy.threshold)?,
            Scan::TwoStage,
        )
    } else {
        (
            index.recognize_frames(&refs, frame_len, ranks, &policy.threshold)?,
            Scan::Exact,
        )
    };
    if matches!(geo, Some(GeoConstraint::Among(_))) && recognition.best.is_none() {
        recognition.decision = Decision::Unknown {
            reason: UnknownReason::NoPlaceNearby,
        };
    }
    if let Some(GeoConstraint::Prior { near, penalty }) = geo {
        let mut ranked = recognition.ranked.clone();
        if !near.is_empty() {
            let nearby = index.recognize_frames_among(
                &refs,
                frame_len,
                near.len(),
                &policy.threshold,
                near,
            )?;
            for s in nearby.ranked {
                if !ranked.iter().any(|r| r.place == s.place) {
                    ranked.push(s);
                }
            }
        }
        for s in &mut ranked {
            s.score -= penalty(s.place);
        }
        ranked.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.place.cmp(&b.place)));
        adopt(&mut recognition, ranked, &policy.threshold);
    }
    let mut run = RerankRun::default();
    if let Some(models) = second {
        let started = std::time::Instant::now();
        let (ranked, rescored) = second_stage(
            index,
            models,
            &refs,
            query_frame,
            frame_len,
            &recognition.ranked,
            shortlist,
        )?;
        run = RerankRun {
            mode: models.mode(),
            rescored,
            ms: started.elapsed().as_secs_f64() * 1e3,
        };
        if rescored > 0 {
            adopt(&mut recognition, ranked, &policy.threshold);
        }
    }
    let ranked_scores: Vec<f32> = recognition.ranked.iter().map(|r| r.score).collect();
    recognition.ranked.truncate(top_k);
    let best = recognition.best;
    // From the ranks before truncation, so that a caller's top_k of 1 does not hide the runner-up.
    let lead = match (&best, ranked_scores.get(1)) {
        (Some(b), Some(r)) => Some(b.score - r),
        _ => None,
    };
    let margin = match (&best, lead) {
        (_, Some(lead)) => lead,
        (Some(b), None) => b.score,
        (None, None) => 0.0,
    };
    let calibrated = match (policy.acceptance, index.calibration()) {
        (Acceptance::Calibrated, Some(map)) if run.rescored == 0 && geo.is_none() => {
            map.for_frames(descriptors.len())
        }
        _ => None,
    };
    let (decision, confidence) = match (calibrated, &best) {
        (Some(cal), Some(_)) => {
            let confidence = cal.confidence(lead_share(&ranked_scores));
            let accepted = cal
                .threshold_for_precision(policy.target_precision)
                .is_ok_and(|rule| rule.accepts(confidence));
            let decision = if accepted {
                Decision::Accepted
            } else {
                Decision::Unknown {
                    reason: UnknownReason::BelowConfidence,
                }
            };
            (decision, confidence)
        }
        (_, Some(b)) => (
            recognition.decision,
            heuristic_confidence(b.cosine, lead, &policy.threshold),
        ),
        (_, None) => (recognition.decision, 0.0),
    };
    Ok(Answer {
        decision,
        best,
        ranked: recognition.ranked,
        scan,
        margin,
        confidence,
        calibrated: calibrated.is_some() && best.is_some(),
        rerank: run,
    })
}

/// Replaces `recognition`'s ranking with `ranked` (best first), decided anew by threshold (on
/// the best place's cosine) and margin (on the new scores).
fn adopt(recognition: &mut Recognition, ranked: Vec<PlaceScore>, threshold: &MatchPolicy) {
    recognition.best = ranked.first().copied();
    recognition.decision = threshold.decide_scores(
        recognition.best.map(|b| (b.cosine, b.score)),
        ranked.get(1).map(|r| r.score),
    );
    recognition.ranked = ranked;
}

/// The models of the second stage `policy` asks for, if `index` carries them.
fn second_stage_models<'a>(
    index: &'a TemplateIndex,
    policy: &AnswerPolicy,
) -> Option<&'a RerankModels> {
    index
        .rerank_models()
        .filter(|m| m.mode() == policy.rerank && policy.rerank_shortlist > 0)
}

/// Whether [`answer_burst`] would read the decoded query frame: the hierarchical stage runs. A
/// caller keeps the frame only then.
pub fn reads_query_frame(index: &TemplateIndex, policy: &AnswerPolicy) -> bool {
    second_stage_models(index, policy).is_some_and(|m| m.mode() == RerankMode::Hierarchical)
}

/// Re-scores the first `shortlist` places of `ranked` with `models`; returns the new ranking and
/// how many places had a model.
fn second_stage(
    index: &TemplateIndex,
    models: &RerankModels,
    frames: &[&[f32]],
    query_frame: Option<&Frame>,
    frame_len: usize,
    ranked: &[PlaceScore],
    shortlist: usize,
) -> Result<(Vec<PlaceScore>, usize), IndexError> {
    let mut rescored = 0usize;
    let reranked = match models {
        RerankModels::Halge(halge) => {
            let burst = index.query_burst(frames, frame_len)?;
            let mean_dot = index.burst_dot(&halge.mean, &burst, frame_len);
            rerank::rerank(ranked, shortlist, |candidate| {
                let fitted = halge.places.get(&candidate.place)?;
                if index.templates_of(candidate.place)? != fitted.templates.as_slice() {
                    return None;
                }
                let cosines = index.template_cosines(candidate.place, &burst, frame_len)?;
                rescored += 1;
                Some(halge_rescore(
                    &fitted.model,
                    &cosines,
                    mean_dot,
                    candidate.score,
                ))
            })
        }
        RerankModels::Hierarchical(hier) => {
            let Some(frame) = query_frame else {
                return Ok((ranked.to_vec(), 0));
            };
            let edges =
                hierarchical::query_edges(frame, hier.classifier.as_ref(), &hier.static_ids);
            rerank::rerank(ranked, shortlist, |candidate| {
                let score = hier.places.get(&candidate.place)?.score(&edges)?;
                rescored += 1;
                Some(score)
            })
        }
    };
    Ok((reranked, rescored))
}
