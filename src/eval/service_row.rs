//! The `service` row of `placerec eval`: the default pipeline of `placerec serve`, run by the
//! service's own code on the run's places and queries.
//!
//! Settings are `Settings::default()` (descriptor, LORS lambda and gamma, hub correction, compact
//! two-stage policy, calibration sampling, acceptance at the target precision), except the frames
//! per template, which is the run's f so that templates and queries hold the same frames as every
//! other row. Templates are [`scene_feature`]s of the stored-form descriptors, selected per place
//! by [`learn_templates`]; the index is [`build_calibrated`] of a [`TemplateCache`], as the engine
//! publishes it after a job; every query window is answered by [`answer_burst`], as `POST
//! /v1/query` answers a burst.
//!
//! The service judges a leave-one-out sample right only when it finds the exact place; the
//! protocol also counts places within the tolerance. Calibration figures below use the protocol's
//! tolerance, like every other metric.

use std::collections::BTreeMap;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::metrics::{evaluate, LatencyStats, QueryOutcome, Tolerance};
use super::protocol::{EvalError, MethodResult};
use crate::jobs::train::{learn_templates, scene_feature, TrainParams};
use crate::jobs::{build_calibrated, TemplateCache};
use crate::recognize::{
    answer_burst, ece_noise_floor, expected_calibration_error, reliability_bins, ConditionTransfer,
    Decision, FrameCalibration, ReliabilityBin,
};
use crate::settings::Settings;

/// Reliability bins of the service row's confidence.
pub const RELIABILITY_BINS: usize = 10;

/// Draws of [`ece_noise_floor`] (seeded, so a run's report is reproducible): enough for the mean
/// to two decimals.
pub const ECE_FLOOR_DRAWS: usize = 1000;

/// The open-set map leaves out every [`OPEN_SET_EVERY`]-th block of [`OPEN_SET_BLOCK`]
/// consecutive places (20% of a route). Blocks, not single places, because neighbouring places
/// of a route look alike and count as right within the tolerance: only a block's inner places
/// have no held place near them.
pub const OPEN_SET_BLOCK: usize = 20;
pub const OPEN_SET_EVERY: usize = 5;

/// What the service row kept, and how well its confidence and acceptance did on the query
/// condition.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ServiceReport {
    /// Templates kept per training condition.
    pub kept_by_condition: BTreeMap<String, usize>,
    /// What the map's leave-one-out calibration was fitted on (per query length).
    pub fitted: Vec<FittedCalibration>,
    /// Whether the queries' confidences came from a calibration (else the heuristic).
    pub calibrated: bool,
    /// Expected calibration error of the confidence against correctness at rank 1.
    pub ece: f64,
    /// The ECE a perfect confidence would show on these queries' confidences (outcomes drawn
    /// from them, [`ECE_FLOOR_DRAWS`] times): mean and 90th percentile. A measured `ece` near the
    /// mean is sampling noise, not miscalibration.
    pub ece_floor_mean: f64,
    pub ece_floor_p90: f64,
    pub reliability: Vec<ReliabilityBin>,
    pub target_precision: f64,
    /// Queries accepted by the service's decision, and the precision and recall reached.
    pub accepted: usize,
    pub precision_at_acceptance: f64,
    pub recall_at_acceptance: f64,
    /// `precision_at_acceptance / target_precision`.
    pub precision_over_target: f64,
    /// The same pipeline on a map that lacks some places, queried from those places too; `None`
    /// when the run has too few places to leave a block out.
    pub open_set: Option<OpenSetReport>,
}

/// Queries from places the map does not hold, where every accepted answer is wrong: how often
/// the service says "unknown" to them, as it should.
///
/// The map is trained as the service row's, without the places of every [`OPEN_SET_EVERY`]-th
/// block of [`OPEN_SET_BLOCK`]. A left-out place's query counts as unmapped when no held place
/// shares a frame with it or lies within the tolerance; the others of its block are not counted.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct OpenSetReport {
    /// Places held (each queried once), how many of their queries were accepted, and how many of
    /// those were right.
    pub mapped_places: usize,
    pub mapped_accepted: usize,
    pub mapped_accepted_right: usize,
    /// Queries of left-out places with no held place near, and how many were accepted.
    pub unmapped_queries: usize,
    pub unmapped_accepted: usize,
    /// `unmapped_accepted / unmapped_queries`.
    pub false_accept_rate: f64,
    /// For each accepted unmapped query, how many places away the answer lies (a route's
    /// neighbouring places look alike, so a short distance is the place next to the gap).
    pub false_accept_distances: Vec<usize>,
    /// Precision over every accepted answer of the whole stream (mapped and unmapped queries).
    pub precision_at_acceptance: f64,
    /// `unmapped_queries` over all queries counted.
    pub unmapped_share: f64,
    /// Expected calibration error over the whole stream (an unmapped query's answer is wrong).
    pub ece: f64,
}

/// One fitted calibration, without its knots.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FittedCalibration {
    pub frames: usize,
    pub samples: usize,
    pub correct: usize,
    pub two_stage: bool,
    pub fallback: Option<String>,
    /// How well each held-out condition is calibrated by the curve of the others
    /// ([`ConditionTransfer`]), and their mean and worst ECE: how far the map's own conditions
    /// disagree, to set beside the query condition's `ece`.
    #[serde(default)]
    pub transfer: Vec<TransferRow>,
    pub transfer_ece_mean: Option<f64>,
    pub transfer_ece_worst: Option<f64>,
}

/// A [`ConditionTransfer`] with its condition's name.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TransferRow {
    pub condition: Option<String>,
    pub samples: usize,
    pub mean_confidence: f64,
    pub accuracy: f64,
    pub ece: f64,
}

impl FittedCalibration {
    /// `f` as reported, its condition ids named by the `cache` that built its index.
    fn of(f: &FrameCalibration, cache: &TemplateCache) -> Self {
        let transfer_ece = f.calibration.as_ref().and_then(|c| c.transfer_ece());
        let transfer = f
            .calibration
            .as_ref()
            .map_or(&[][..], |c| c.transfer())
            .iter()
            .map(|t: &ConditionTransfer| TransferRow {
                condition: t.condition.and_then(|id| cache.condition_name(id)),
                samples: t.samples,
                mean_confidence: t.mean_confidence,
                accuracy: t.accuracy,
                ece: t.ece,
            })
            .collect();
        FittedCalibration {
            frames: f.frames,
            samples: f.samples,
            correct: f.correct,
            two_stage: f.two_stage,
            fallback: f.fallback.clone(),
            transfer,
            transfer_ece_mean: transfer_ece.map(|t| t.0),
            transfer_ece_worst: transfer_ece.map(|t| t.1),
        }
    }
}

/// The run as the service row needs it.
pub struct ServiceInput<'a> {
    /// `placerec serve`'s settings (its defaults unless the run overrides some); the row's f is the
    /// run's.
    pub settings: Settings,
    /// Whether `settings` differ from the defaults (the row's name says so).
    pub overridden: bool,
    /// Per used condition (training conditions first, the query condition last), per frame: the
    /// service's stored-form frame descriptor (empty for unused frames).
    pub frames: &'a [Vec<Vec<f32>>],
    pub train: &'a [String],
    pub places: usize,
    pub stride: usize,
    pub seq_len: usize,
    pub tolerance: Tolerance,
}

/// Runs the service pipeline; returns its method row and the calibration report.
pub fn service_row(input: &ServiceInput<'_>) -> Result<(MethodResult, ServiceReport), EvalError> {
    let settings = Settings {
        frames_per_scene: input.seq_len,
        ..input.settings.clone()
    };
    let (config, runtime) = settings.engine_config();
    let frame_len = config.descriptor.frame_len();
    let f = input.seq_len;
    let dim = frame_len * f;
    let s = input.train.len();
    let invalid = |m: String| EvalError::Invalid(m);
    let params = TrainParams {
        lambda: runtime.lambda,
        gamma: runtime.gamma,
        max_iter: config.max_iter,
        frames_per_scene: f,
        frame_len,
        scenes: config.scenes,
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(config.train_threads.max(1))
        .build()
        .map_err(|e| invalid(format!("training pool: {e}")))?;
    let window = |c: usize, p: usize| &input.frames[c][p * input.stride..p * input.stride + f];
    let started = Instant::now();
    let cache = TemplateCache::per_frame(dim, frame_len).with_row_precision(config.exact_rows);
    cache.set_compact_policy(settings.index.compact_policy());
    cache.set_hub_config(config.hub);
    let mut kept_total = 0usize;
    let mut kept_by_condition: BTreeMap<String, usize> = BTreeMap::new();
    for p in 0..input.places {
        let features: Vec<(u64, Vec<f32>)> = (0..s)
            .map(|c| Ok((c as u64, scene_feature(window(c, p), f)?)))
            .collect::<Result<_, crate::jobs::TrainError>>()
            .map_err(|e| invalid(e.to_string()))?;
        let kept = learn_templates(&features, &params, &pool, &|| false)
            .map_err(|e| invalid(e.to_string()))?
            .kept;
        kept_total += kept.len();
        for &k in &kept {
            *kept_by_condition.entry(input.train[k].clone()).or_default() += 1;
        }
        let templates = kept
            .iter()
            .filter_map(|&k| features.get(k).cloned())
            .collect();
        let conditions: Vec<&str> = kept.iter().map(|&k| input.train[k].as_str()).collect();
        cache.set_with_conditions(p as u64, templates, &conditions);
    }
    let (index, calibration) = pool
        .install(|| build_calibrated(&cache, frame_len, f, &config.calibration))
        .map_err(EvalError::Index)?;
    let train_total_s = started.elapsed().as_secs_f64();

    let policy = runtime.answer_policy();
    let answered = answer_places(input, &index, &policy, frame_len, 0..input.places)?;
    let outcomes: Vec<QueryOutcome> = answered.iter().map(|a| a.outcome.clone()).collect();
    let micros: Vec<f64> = answered.iter().map(|a| a.micros).collect();
    let pairs: Vec<(f32, bool)> = answered.iter().map(|a| (a.confidence, a.right)).collect();
    let calibrated = answered.iter().any(|a| a.calibrated);
    let confidences: Vec<f32> = pairs.iter().map(|p| p.0).collect();
    let floor = ece_noise_floor(&confidences, RELIABILITY_BINS, ECE_FLOOR_DRAWS, 7);
    let accepted = answered.iter().filter(|a| a.accepted).count();
    let accepted_right = answered.iter().filter(|a| a.accepted && a.right).count();
    let metrics = evaluate(&outcomes, input.tolerance);
    let precision = if accepted > 0 {
        accepted_right as f64 / accepted as f64
    } else {
        0.0
    };
    let report = ServiceReport {
        kept_by_condition,
        fitted: calibration
            .by_frames
            .iter()
            .map(|f| FittedCalibration::of(f, &cache))
            .collect(),
        calibrated,
        ece: expected_calibration_error(&pairs, RELIABILITY_BINS),
        ece_floor_mean: floor.0,
        ece_floor_p90: floor.1,
        reliability: reliability_bins(&pairs, RELIABILITY_BINS),
        target_precision: runtime.target_precision,
        accepted,
        precision_at_acceptance: precision,
        recall_at_acceptance: accepted_right as f64 / input.places.max(1) as f64,
        precision_over_target: precision / runtime.target_precision,
        open_set: open_set(
            input,
            &cache,
            frame_len,
            &config.calibration,
            &policy,
            &pool,
        )?,
    };
    let total = input.places * s;
    let row = MethodResult {
        name: format!(
            "service (placerec serve {}: {}, {}, gamma {}, lambda {}, hub k {}, {} acceptance at precision {})",
            if input.overridden { "settings with --service-set" } else { "defaults" },
            config
                .descriptor
                .kinds
                .iter()
                .map(|k| k.to_string())
                .collect::<Vec<_>>()
                .join("+"),
            config.descriptor.prenormalise.as_str(),
            runtime.gamma,
            runtime.lambda,
            config.hub.k,
            match runtime.acceptance {
                crate::recognize::Acceptance::Calibrated => "calibrated",
                crate::recognize::Acceptance::Threshold => "threshold",
            },
            runtime.target_precision
        ),
        family: "service".into(),
        gamma: Some(runtime.gamma),
        reference: None,
        templates_kept: kept_total,
        templates_total: total,
        kept_percent: 100.0 * kept_total as f64 / total.max(1) as f64,
        bytes: index.bytes() + index.compact_bytes(),
        train_total_s,
        train_per_place_ms: 1e3 * train_total_s / input.places.max(1) as f64,
        latency: LatencyStats::from_micros(&micros),
        latency_measures: format!(
            "recognize::answer_burst of the f-frame query window (scan {}, decision, confidence), one query at a time",
            if index.compact_config().is_some() { "two-stage" } else { "exact" }
        ),
        metrics,
    };
    Ok((row, report))
}

/// One query of the service row, answered.
struct Answered {
    outcome: QueryOutcome,
    micros: f64,
    confidence: f32,
    calibrated: bool,
    /// Right at rank 1 within the tolerance.
    right: bool,
    accepted: bool,
}

/// The query windows of `places` answered by `index`, in that order, as `POST /v1/query`
/// answers a burst.
fn answer_places(
    input: &ServiceInput<'_>,
    index: &crate::recognize::TemplateIndex,
    policy: &crate::recognize::AnswerPolicy,
    frame_len: usize,
    places: impl Iterator<Item = usize>,
) -> Result<Vec<Answered>, EvalError> {
    let (s, f) = (input.train.len(), input.seq_len);
    places
        .map(|q| {
            let descriptors = &input.frames[s][q * input.stride..q * input.stride + f];
            let t = Instant::now();
            let answer = answer_burst(index, descriptors, None, frame_len, f, 5, policy)
                .map_err(EvalError::Index)?;
            let micros = t.elapsed().as_secs_f64() * 1e6;
            let ranked: Vec<(usize, f32)> = answer
                .ranked
                .iter()
                .map(|r| (r.place as usize, r.score))
                .collect();
            let right = ranked
                .first()
                .is_some_and(|&(p, _)| input.tolerance.is_correct(q, p));
            Ok(Answered {
                outcome: QueryOutcome { truth: q, ranked },
                micros,
                confidence: answer.confidence,
                calibrated: answer.calibrated,
                right,
                accepted: answer.decision == Decision::Accepted,
            })
        })
        .collect()
}

/// Whether place `p` is in a left-out block of the open-set map.
fn left_out(p: usize) -> bool {
    (p / OPEN_SET_BLOCK) % OPEN_SET_EVERY == OPEN_SET_EVERY - 1
}

/// The places the open-set map holds, and the left-out places whose queries count as unmapped:
/// no held place shares a frame with them (window starts closer than the window length) or lies
/// within the tolerance.
fn open_set_split(
    places: usize,
    stride: usize,
    seq_len: usize,
    tolerance: Tolerance,
) -> (Vec<usize>, Vec<usize>) {
    let mapped: Vec<usize> = (0..places).filter(|&p| !left_out(p)).collect();
    let near = |q: usize, p: usize| {
        tolerance.is_correct(q, p) || q.abs_diff(p).saturating_mul(stride.max(1)) < seq_len
    };
    let unmapped = (0..places)
        .filter(|&q| left_out(q) && !mapped.iter().any(|&p| near(q, p)))
        .collect();
    (mapped, unmapped)
}

/// The open-set measurement (see [`OpenSetReport`]): `cache` loses the left-out places.
fn open_set(
    input: &ServiceInput<'_>,
    cache: &TemplateCache,
    frame_len: usize,
    calibration: &crate::recognize::LeaveOneOutConfig,
    policy: &crate::recognize::AnswerPolicy,
    pool: &rayon::ThreadPool,
) -> Result<Option<OpenSetReport>, EvalError> {
    let (mapped, unmapped) =
        open_set_split(input.places, input.stride, input.seq_len, input.tolerance);
    if unmapped.is_empty() {
        return Ok(None);
    }
    for p in (0..input.places).filter(|&p| left_out(p)) {
        cache.remove(p as u64);
    }
    let (index, _) = pool
        .install(|| build_calibrated(cache, frame_len, input.seq_len, calibration))
        .map_err(EvalError::Index)?;
    // Only the counted places are queried: a left-out place near a held one is neither mapped
    // nor clearly unmapped.
    let held = answer_places(input, &index, policy, frame_len, mapped.iter().copied())?;
    let lacking = answer_places(input, &index, policy, frame_len, unmapped.iter().copied())?;
    let mapped_accepted = held.iter().filter(|a| a.accepted).count();
    let mapped_accepted_right = held.iter().filter(|a| a.accepted && a.right).count();
    let false_accept_distances: Vec<usize> = lacking
        .iter()
        .filter(|a| a.accepted)
        .filter_map(|a| {
            let truth = a.outcome.truth;
            a.outcome.ranked.first().map(|&(p, _)| p.abs_diff(truth))
        })
        .collect();
    let unmapped_accepted = lacking.iter().filter(|a| a.accepted).count();
    // An unmapped query's answer is wrong whatever the tolerance says of it.
    let stream: Vec<(f32, bool)> = held
        .iter()
        .map(|a| (a.confidence, a.right))
        .chain(lacking.iter().map(|a| (a.confidence, false)))
        .collect();
    let all_accepted = mapped_accepted + unmapped_accepted;
    Ok(Some(OpenSetReport {
        mapped_places: mapped.len(),
        mapped_accepted,
        mapped_accepted_right,
        unmapped_queries: unmapped.len(),
        unmapped_accepted,
        false_accept_rate: unmapped_accepted as f64 / unmapped.len() as f64,
        false_accept_distances,
        precision_at_acceptance: if all_accepted > 0 {
            mapped_accepted_right as f64 / all_accepted as f64
        } else {
            0.0
        },
        unmapped_share: unmapped.len() as f64 / (unmapped.len() + mapped.len()) as f64,
        ece: expected_calibration_error(&stream, RELIABILITY_BINS),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_open_set_leaves_out_every_fifth_block_and_counts_only_its_far_places() {
        let tol = Tolerance {
            frames: 1,
            stride: 1,
        };
        // Fewer than five blocks: nothing is left out.
        let (mapped, unmapped) = open_set_split(80, 1, 1, tol);
        assert_eq!((mapped.len(), unmapped.len()), (80, 0));
        // Single frames, tolerance 1: block 80..100 is left out, 80 is within 1 of held 79.
        let (mapped, unmapped) = open_set_split(100, 1, 1, tol);
        assert_eq!(mapped, (0..80).collect::<Vec<_>>());
        assert_eq!(unmapped, (81..100).collect::<Vec<_>>());
        // Windows of 3 frames share frames with places up to 2 away: 82..98 of the first
        // left-out block (held 79 and 100 on either side), 182.. of the second (179 only).
        let (mapped, unmapped) = open_set_split(200, 1, 3, tol);
        assert_eq!(mapped.len(), 160);
        let expected: Vec<usize> = (82..98).chain(182..200).collect();
        assert_eq!(unmapped, expected);
        // A stride of 5 frames: windows of 3 never overlap, but tolerance 10 frames reaches two
        // places on either side.
        let wide = Tolerance {
            frames: 10,
            stride: 5,
        };
        let (_, unmapped) = open_set_split(100, 5, 3, wide);
        assert_eq!(unmapped, (82..100).collect::<Vec<_>>());
    }
}
