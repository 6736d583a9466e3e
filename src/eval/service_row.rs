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
    answer_burst, expected_calibration_error, reliability_bins, Decision, FrameCalibration,
    ReliabilityBin,
};
use crate::settings::Settings;

/// Reliability bins of the service row's confidence.
pub const RELIABILITY_BINS: usize = 10;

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
    pub reliability: Vec<ReliabilityBin>,
    pub target_precision: f64,
    /// Queries accepted by the service's decision, and the precision and recall reached.
    pub accepted: usize,
    pub precision_at_acceptance: f64,
    pub recall_at_acceptance: f64,
    /// `precision_at_acceptance / target_precision`.
    pub precision_over_target: f64,
}

/// One fitted calibration, without its knots.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FittedCalibration {
    pub frames: usize,
    pub samples: usize,
    pub correct: usize,
    pub two_stage: bool,
    pub fallback: Option<String>,
}

impl From<&FrameCalibration> for FittedCalibration {
    fn from(f: &FrameCalibration) -> Self {
        FittedCalibration {
            frames: f.frames,
            samples: f.samples,
            correct: f.correct,
            two_stage: f.two_stage,
            fallback: f.fallback.clone(),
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
    let mut outcomes = Vec::with_capacity(input.places);
    let mut pairs = Vec::with_capacity(input.places);
    let mut micros = Vec::with_capacity(input.places);
    let (mut accepted, mut accepted_right, mut calibrated) = (0usize, 0usize, false);
    for q in 0..input.places {
        let descriptors: Vec<Vec<f32>> = window(s, q).to_vec();
        let t = Instant::now();
        let answer = answer_burst(&index, &descriptors, None, frame_len, f, 5, &policy)
            .map_err(EvalError::Index)?;
        micros.push(t.elapsed().as_secs_f64() * 1e6);
        let ranked: Vec<(usize, f32)> = answer
            .ranked
            .iter()
            .map(|r| (r.place as usize, r.score))
            .collect();
        let right = ranked
            .first()
            .is_some_and(|&(p, _)| input.tolerance.is_correct(q, p));
        calibrated |= answer.calibrated;
        pairs.push((answer.confidence, right));
        if answer.decision == Decision::Accepted {
            accepted += 1;
            accepted_right += usize::from(right);
        }
        outcomes.push(QueryOutcome { truth: q, ranked });
    }
    let metrics = evaluate(&outcomes, input.tolerance);
    let precision = if accepted > 0 {
        accepted_right as f64 / accepted as f64
    } else {
        0.0
    };
    let report = ServiceReport {
        kept_by_condition,
        fitted: calibration.by_frames.iter().map(Into::into).collect(),
        calibrated,
        ece: expected_calibration_error(&pairs, RELIABILITY_BINS),
        reliability: reliability_bins(&pairs, RELIABILITY_BINS),
        target_precision: runtime.target_precision,
        accepted,
        precision_at_acceptance: precision,
        recall_at_acceptance: accepted_right as f64 / input.places.max(1) as f64,
        precision_over_target: precision / runtime.target_precision,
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
