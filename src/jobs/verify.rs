//! Geometric verification in the service: training extracts the local features of each kept
//! template's middle frame from its stored raw frame, and a query verifies its shortlist's best
//! templates against its own frame ([`crate::geometry`], [`crate::recognize::verification`]).
//!
//! Features are stored per template in the segment files (about 12 + 40 bytes a keypoint, at
//! most `verify.max_keypoints` keypoints). A template keeps the features it was first extracted
//! with: a raw frame never changes, and re-extracting every template at each retrain would cost
//! a decode and a detection per template. A template whose scene kept no raw frame, or whose frame
//! is too small or featureless, has none, and its place is never verified.

use rayon::prelude::*;

use super::rerank::{decode_blob, middle_frame};
use super::EngineError;
use crate::features::DecodeLimits;
use crate::geometry::{
    self, FeatureConfig, GeometryError, LocalFeatures, MatchConfig, RansacConfig,
};
use crate::recognize::verification::{CheckOutcome, PlaceCheck};
use crate::recognize::{PlaceScore, TemplateIndex};
use crate::store::{Store, StoreError};

/// How features are extracted and shortlists verified.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct VerifyConfig {
    pub features: FeatureConfig,
    pub matching: MatchConfig,
    pub ransac: RansacConfig,
    pub decode: DecodeLimits,
}

/// A template's stored value: its frame number, then the features.
fn encode(frame: u32, features: &LocalFeatures) -> Vec<u8> {
    let mut bytes = frame.to_be_bytes().to_vec();
    bytes.extend(features.to_bytes());
    bytes
}

fn decode(bytes: &[u8]) -> Result<(u32, LocalFeatures), StoreError> {
    let corrupt = |why: String| StoreError::Corrupt(format!("local features: {why}"));
    let (frame, rest) = bytes
        .split_first_chunk::<4>()
        .ok_or_else(|| corrupt("truncated".into()))?;
    let features = LocalFeatures::from_bytes(rest).map_err(|e| corrupt(e.to_string()))?;
    Ok((u32::from_be_bytes(*frame), features))
}

/// What extraction did for a job's places.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Extraction {
    /// Templates extracted now, and those that already had features.
    pub extracted: usize,
    pub already: usize,
    /// Templates left without features (no raw frame, too small, featureless).
    pub without: usize,
}

/// Extracts and stores the features of every kept template (and annotated scene) of `places`
/// that has none yet, in
/// parallel (call inside the training pool). `stop` is polled between places.
pub fn extract_and_store(
    store: &Store,
    index: &TemplateIndex,
    frames_per_template: usize,
    config: &VerifyConfig,
    places: &[u64],
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<Extraction, StoreError> {
    // Batches bound what is held in memory and let a stop land between them.
    const PLACES_PER_BATCH: usize = 64;
    let mut total = Extraction::default();
    for batch in places.chunks(PLACES_PER_BATCH) {
        if stop() {
            break;
        }
        let per_place = batch
            .par_iter()
            .map(|&place| place_features(store, index, frames_per_template, config, place))
            .collect::<Result<Vec<_>, StoreError>>()?;
        let mut values = Vec::new();
        for (extraction, features) in per_place {
            total.extracted += extraction.extracted;
            total.already += extraction.already;
            total.without += extraction.without;
            values.extend(features);
        }
        store.put_local_features(&values)?;
    }
    Ok(total)
}

type Stored = ((u64, u64), Vec<u8>);

fn place_features(
    store: &Store,
    index: &TemplateIndex,
    frames_per_template: usize,
    config: &VerifyConfig,
    place: u64,
) -> Result<(Extraction, Vec<Stored>), StoreError> {
    let mut extraction = Extraction::default();
    let mut values = Vec::new();
    // The kept templates, and the scenes an annotation region is drawn on: a query placing that
    // region verifies its own scene when another template matched best.
    let mut scenes: Vec<u64> = index.templates_of(place).unwrap_or(&[]).to_vec();
    for annotation in store.annotations_of(place)? {
        if let Some(scene) = annotation.region.and_then(|r| r.scene) {
            if !scenes.contains(&scene) {
                scenes.push(scene);
            }
        }
    }
    for template in scenes {
        if store.has_local_features(place, template)? {
            extraction.already += 1;
            continue;
        }
        let Some(scene) = store.get_scene(place, template)? else {
            extraction.without += 1;
            continue;
        };
        // The middle frame, as the second-stage re-rankers read it.
        let (_, frame) = middle_frame(&scene, frames_per_template);
        let decoded = match scene.blobs.get(frame) {
            Some(hash) => decode_blob(store, hash, &config.decode)?,
            None => None,
        };
        match decoded.map(|f| geometry::detect(&f.to_gray8(), &config.features)) {
            Some(Ok(features)) => {
                extraction.extracted += 1;
                values.push(((place, template), encode(frame as u32, &features)));
            }
            Some(Err(_)) | None => extraction.without += 1,
        }
    }
    Ok((extraction, values))
}

/// Verifies the best templates of the first `top_n` places of `ranked` against the query's
/// `features`, in rank order.
pub fn check_shortlist(
    store: &Store,
    ranked: &[PlaceScore],
    top_n: usize,
    query: &LocalFeatures,
    config: &VerifyConfig,
) -> Result<Vec<PlaceCheck>, EngineError> {
    ranked
        .iter()
        .take(top_n)
        .map(|candidate| check_template(store, candidate.place, candidate.template, query, config))
        .collect()
}

/// Verifies one template (scene) of `place` against the query's `features`.
pub fn check_template(
    store: &Store,
    place: u64,
    template: u64,
    query: &LocalFeatures,
    config: &VerifyConfig,
) -> Result<PlaceCheck, EngineError> {
    let (frame, outcome) = match store.local_features(place, template)? {
        None => (0, CheckOutcome::NoFeatures),
        Some(bytes) => {
            let (frame, stored) = decode(&bytes)?;
            let outcome = match geometry::verify(&stored, query, &config.matching, &config.ransac)?
            {
                Some(v) => CheckOutcome::Verified {
                    model: v.model,
                    inliers: v.inliers.len(),
                    mean_error_px: v.mean_error_px,
                },
                None => CheckOutcome::Rejected,
            };
            (frame, outcome)
        }
    };
    Ok(PlaceCheck {
        place,
        template,
        frame,
        outcome,
    })
}

/// The query frame's features, or why it has none (too small, too large, featureless).
pub fn query_features(
    frame: &crate::features::Frame,
    config: &VerifyConfig,
) -> Result<LocalFeatures, GeometryError> {
    geometry::detect(&frame.to_gray8(), &config.features)
}
