//! `placerec eval --verify`: geometric verification of the "all templates" shortlist, by the
//! service's code ([`crate::geometry`], [`crate::recognize::verification`]).
//!
//! Every training scene's middle frame and every query's middle frame are read at their own size
//! (not the descriptor's working size), optionally enlarged to a minimum short side, and
//! described once with local features. Each query's first `top_n` places are verified against
//! their best template, then ordered as `verify = rerank` orders them. For the precision-recall
//! rows, a verified best place is scored above every unverified one (2 + inliers / 10^4, where
//! cosines are at most 1): verification is what the answer is most sure of.

use std::time::Instant;

use indicatif::ProgressBar;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::dataset::ConditionFolder;
use super::metrics::{evaluate, LatencyStats, QueryOutcome, Tolerance};
use super::protocol::{EvalError, MethodResult};
use crate::geometry::{self, FeatureConfig, LocalFeatures, MatchConfig, RansacConfig};
use crate::recognize::verification::{reorder, CheckOutcome, PlaceCheck};
use crate::recognize::PlaceScore;

/// Settings of the verified rows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct VerifyOptions {
    pub enabled: bool,
    /// Places verified per query (the service's `matching.verify_top_n`).
    pub top_n: usize,
    /// Frames whose short side is below this are enlarged (bilinear) to it before features are
    /// detected; 0 reads them as they are.
    pub min_side: u32,
}

impl Default for VerifyOptions {
    fn default() -> Self {
        VerifyOptions {
            enabled: false,
            top_n: crate::recognize::verification::DEFAULT_VERIFY_TOP_N,
            min_side: 0,
        }
    }
}

/// What the verified rows need of the run.
pub struct VerifyInput<'a> {
    pub options: &'a VerifyOptions,
    /// The training condition folders (template id = position), then the query folder.
    pub folders: &'a [&'a ConditionFolder],
    pub query_folder: &'a ConditionFolder,
    /// The "all templates" ranking of every place for each query.
    pub first_stage: &'a [Vec<PlaceScore>],
    /// The row the verified rows re-order (its metrics are the "without" figures).
    pub baseline: &'a MethodResult,
    pub places: usize,
    pub stride: usize,
    pub seq_len: usize,
    pub tolerance: Tolerance,
    pub bar: &'a ProgressBar,
}

/// Score of a verified best place in the PR rows: above any cosine, more inliers first.
fn verified_score(inliers: usize) -> f32 {
    2.0 + inliers as f32 * 1e-4
}

fn read_gray(
    folder: &ConditionFolder,
    index: usize,
    min_side: u32,
) -> Result<image::GrayImage, EvalError> {
    let path = folder
        .files
        .get(index)
        .ok_or_else(|| EvalError::Invalid(format!("{}: no frame {index}", folder.name)))?;
    let gray = image::open(path)
        .map_err(|e| EvalError::Invalid(format!("{}: {e}", path.display())))?
        .to_luma8();
    let short = gray.width().min(gray.height());
    if min_side == 0 || short >= min_side || short == 0 {
        return Ok(gray);
    }
    let scale = f64::from(min_side) / f64::from(short);
    let (w, h) = (
        (f64::from(gray.width()) * scale).round() as u32,
        (f64::from(gray.height()) * scale).round() as u32,
    );
    Ok(image::imageops::resize(
        &gray,
        w,
        h,
        image::imageops::FilterType::Triangle,
    ))
}

/// The verified rows (family "verified") and notes on what they ran on.
pub fn verified_rows(
    input: &VerifyInput<'_>,
) -> Result<(Vec<MethodResult>, Vec<String>), EvalError> {
    let opts = input.options;
    let middle = |place: usize| place * input.stride + input.seq_len / 2;
    let features = FeatureConfig::default();
    let detect =
        |folder: &ConditionFolder, place: usize| -> Result<Option<LocalFeatures>, EvalError> {
            let frame = read_gray(folder, middle(place), opts.min_side)?;
            input.bar.inc(1);
            Ok(geometry::detect(&frame, &features).ok())
        };
    let started = Instant::now();
    // templates[c][p]: the features of training condition c's scene of place p.
    let templates: Vec<Vec<Option<LocalFeatures>>> = input
        .folders
        .iter()
        .map(|folder| {
            (0..input.places)
                .into_par_iter()
                .map(|p| detect(folder, p))
                .collect::<Result<Vec<_>, _>>()
        })
        .collect::<Result<_, _>>()?;
    let queries: Vec<Option<LocalFeatures>> = (0..input.places)
        .into_par_iter()
        .map(|p| detect(input.query_folder, p))
        .collect::<Result<_, _>>()?;
    let extract_s = started.elapsed().as_secs_f64();
    let with_features = templates.iter().flatten().filter(|t| t.is_some()).count();
    let queries_with = queries.iter().filter(|q| q.is_some()).count();
    let frame_size = input
        .query_folder
        .files
        .first()
        .and_then(|p| image::image_dimensions(p).ok());
    let mut notes = vec![format!(
        "verified: the top {} places of \"all templates\" verified by local features (oriented FAST + \
         BRIEF, at most {} keypoints, ratio 0.8) and a seeded RANSAC homography (affine fallback, 3 px, \
         >= {} inliers) between the middle frames; frames {} read at their own size{}; {with_features} of {} \
         template frames and {queries_with} of {} query frames have features.",
        opts.top_n,
        features.max_keypoints,
        RansacConfig::default().min_inliers,
        frame_size.map_or("?".into(), |(w, h)| format!("{w}x{h}")),
        if opts.min_side > 0 {
            format!(", short side enlarged to {} px", opts.min_side)
        } else {
            String::new()
        },
        input.places * input.folders.len(),
        input.places,
    )];
    let matching = MatchConfig::default();
    let ransac = RansacConfig::default();
    let results: Vec<((Vec<PlaceScore>, usize), f64)> = (0..input.places)
        .into_par_iter()
        .map(|q| -> Result<_, EvalError> {
            let t = Instant::now();
            let ranked = &input.first_stage[q];
            let mut checks = Vec::new();
            if let Some(query) = &queries[q] {
                for candidate in ranked.iter().take(opts.top_n) {
                    let template = templates
                        .get(candidate.template as usize)
                        .and_then(|c| c.get(candidate.place as usize))
                        .and_then(Option::as_ref);
                    let outcome = match template {
                        None => CheckOutcome::NoFeatures,
                        Some(template) => {
                            match geometry::verify(template, query, &matching, &ransac)
                                .map_err(|e| EvalError::Invalid(e.to_string()))?
                            {
                                Some(v) => CheckOutcome::Verified {
                                    model: v.model,
                                    inliers: v.inliers.len(),
                                    mean_error_px: v.mean_error_px,
                                },
                                None => CheckOutcome::Rejected,
                            }
                        }
                    };
                    checks.push(PlaceCheck {
                        place: candidate.place,
                        template: candidate.template,
                        frame: 0,
                        outcome,
                    });
                }
            }
            let mut order = reorder(ranked, &checks);
            let mut verified = 0;
            for s in order.iter_mut() {
                if let Some(inliers) = checks
                    .iter()
                    .find(|c| c.place == s.place)
                    .and_then(PlaceCheck::inliers)
                {
                    s.score = verified_score(inliers);
                    verified += 1;
                }
            }
            input.bar.inc(1);
            Ok(((order, verified), t.elapsed().as_secs_f64() * 1e6))
        })
        .collect::<Result<_, _>>()?;
    let verified_queries = results.iter().filter(|((_, v), _)| *v > 0).count();
    let verified_right = results
        .iter()
        .enumerate()
        .filter(|(truth, ((order, v), _))| {
            *v > 0
                && order.first().is_some_and(|b| {
                    b.score >= 2.0 && input.tolerance.is_correct(*truth, b.place as usize)
                })
        })
        .count();
    let verified_best = results
        .iter()
        .filter(|((order, _), _)| order.first().is_some_and(|b| b.score >= 2.0))
        .count();
    notes.push(format!(
        "verified: {verified_queries} of {} queries had a verified place in their top {}; the best place \
         was verified for {verified_best}, and right for {verified_right} of them.",
        input.places, opts.top_n
    ));
    let (outcomes, micros): (Vec<QueryOutcome>, Vec<f64>) = results
        .into_iter()
        .enumerate()
        .map(|(truth, ((order, _), micros))| (QueryOutcome::of_ranking(truth, &order), micros))
        .unzip();
    let base = input.baseline;
    let row = MethodResult {
        name: format!("{} + verified top {}", base.name, opts.top_n),
        family: "verified".into(),
        train_total_s: base.train_total_s + extract_s,
        train_per_place_ms: base.train_per_place_ms + 1e3 * extract_s / input.places.max(1) as f64,
        latency: LatencyStats::from_micros(&micros),
        latency_measures: "verification only (matching and RANSAC against the shortlist, from \
                           precomputed features; their extraction is in train_total_s), queries \
                           two at a time"
            .into(),
        metrics: evaluate(&outcomes, input.tolerance),
        ..base.clone()
    };
    Ok((vec![row], notes))
}
