//! FOMP in the service: the panorama index beside the perspective one, the view and modality
//! weights it ranks with, and the heading of an answer.
//!
//! - **Templates.** A trained place's panorama templates are the panorama scenes among its
//!   LORS-kept templates, or, when LORS kept none of them, its panorama scene of highest rho: a
//!   place driven with a 360-degree camera is always reachable by a panorama query. Each is the
//!   view-by-view descriptor stored at upload (migration 0009). Before indexing, every template
//!   of a place is turned onto the place's first one by its best circular shift under uniform
//!   weights (the paper's R), so one view-weight vector speaks for all of them; the shift is kept
//!   so a heading is reported against the template that matched.
//! - **Weights.** `learned` (default): after a job that covers every place (or while none were
//!   learned), FOMP (Eq. 4) on the aligned templates of up to [`FIT_PLACES`] places spread over
//!   the map, one class per place (measured better than the paper's per-condition indicator,
//!   docs/eval "FOMP"); `uniform`; or `pinned` by an admin. Uniform until a map has two panorama
//!   places to learn from. Every job rebuilds the index with the weights in use.
//! - **Queries without depth.** A phone or a plain 360-degree camera sends no depth map: such a
//!   query ranks with w_M restricted to the intensity modalities (renormalised; uniform among
//!   them if the learned weights gave them nothing), since a zero depth block would score zero
//!   against every place alike.
//! - **Precision.** View blocks are kept as int8 with one scale per block (3.4x fewer bytes per
//!   place than f32 at the same R@1 on the synthetic protocols).

use serde::{Deserialize, Serialize};

use super::rerank::decode_blob;
use super::EngineError;
use crate::features::panorama::{
    cylindrical_sector, describe_panorama, describe_panorama_band, describe_sector,
    perspective_to_cylinder, PanoramaConfig, PanoramaError, Sensor, ViewDescriptor,
};
use crate::features::{DecodeLimits, Frame};
use crate::recognize::fomp::{
    learn_weights, match_panorama, match_sector, wrap_degrees, BlockPrecision, FompLearnError,
    FompMatchError, FompWeights, LearnedFomp, PanoramaMap, PanoramaMapBuilder, ShiftSearch,
};
use crate::recognize::{Decision, UnknownReason};
use crate::solve::FompParams;
use crate::store::{ModelRecord, Projection, SceneRecord, Store};

/// Meta keys of the persisted setting and the last learned weights.
pub const FOMP_SETTINGS_KEY: &str = "fomp_settings";
pub const LEARNED_FOMP_KEY: &str = "fomp_learned";

/// Places whose templates enter one FOMP solve, at most (evenly spread over the map).
pub const FIT_PLACES: usize = 100;

/// Places the rotation-invariant first stage hands to the rotation search.
pub const PANORAMA_SHORTLIST: usize = 20;

/// Where the view and modality weights come from.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum FompMode {
    /// Learned by FOMP from the map at every retrain.
    #[default]
    Learned,
    /// Every view and modality alike.
    Uniform,
    /// The admin's `views` and `modalities`.
    Pinned,
}

/// The FOMP weight setting (persisted; changed with `PUT /v1/admin/settings`).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FompSettings {
    #[serde(default)]
    pub mode: FompMode,
    /// w_A for mode `pinned`: one weight >= 0 per view (`panorama.views` of them, view 0 at the
    /// template's left edge), normalised to sum to 1.
    #[serde(default)]
    pub views: Option<Vec<f32>>,
    /// w_M for mode `pinned`: one weight >= 0 per panorama modality, normalised to sum to 1.
    #[serde(default)]
    pub modalities: Option<Vec<f32>>,
    /// A panorama answer is accepted when the best place's distance (1 - score) is at most this
    /// fraction of the runner-up's, in (0, 1] (default 0.9; smaller is stricter). A ratio, not
    /// a margin: FOMP scores of one map crowd near each other (0.92-0.95 on the synthetic set),
    /// so a fixed cosine margin says more about the descriptor than about the answer.
    #[serde(default = "default_distance_ratio")]
    #[schema(default = 0.9)]
    pub distance_ratio: f32,
}

impl Default for FompSettings {
    fn default() -> Self {
        FompSettings {
            mode: FompMode::Learned,
            views: None,
            modalities: None,
            distance_ratio: DEFAULT_DISTANCE_RATIO,
        }
    }
}

/// Default of [`FompSettings::distance_ratio`].
pub const DEFAULT_DISTANCE_RATIO: f32 = 0.9;

fn default_distance_ratio() -> f32 {
    DEFAULT_DISTANCE_RATIO
}

/// The decision on a panorama answer: accepted when `best` reaches `threshold` and its distance
/// `1 - best` is at most `ratio` times the runner-up's (a lone place needs the threshold only).
/// The confidence is 0 at the ratio and 1 at half of it, times the threshold's heuristic.
pub fn distance_ratio_decision(
    best: f32,
    runner_up: Option<f32>,
    threshold: f32,
    ratio: f32,
) -> (Decision, f32) {
    if best < threshold || best.is_nan() {
        return (
            Decision::Unknown {
                reason: UnknownReason::BelowThreshold,
            },
            0.0,
        );
    }
    let Some(second) = runner_up else {
        return (Decision::Accepted, 1.0);
    };
    let (d1, d2) = ((1.0 - best).max(0.0), (1.0 - second).max(1e-9));
    let observed = d1 / d2;
    if observed <= ratio {
        let confidence = ((ratio - observed) / (ratio / 2.0).max(1e-6)).clamp(0.0, 1.0);
        (Decision::Accepted, confidence)
    } else {
        (
            Decision::Unknown {
                reason: UnknownReason::BelowMargin,
            },
            0.0,
        )
    }
}

impl FompSettings {
    /// Checks a setting against the panorama layout; pinned weights come back normalised.
    pub fn check(&self, cfg: &PanoramaConfig) -> Result<Option<FompWeights>, String> {
        if !(self.distance_ratio > 0.0 && self.distance_ratio <= 1.0) {
            return Err(format!(
                "distance_ratio {} must be in (0, 1]",
                self.distance_ratio
            ));
        }
        match self.mode {
            FompMode::Pinned => {
                let (Some(views), Some(modalities)) = (&self.views, &self.modalities) else {
                    return Err("mode pinned needs both views and modalities".into());
                };
                if views.len() != cfg.views {
                    return Err(format!(
                        "views: {} weights given, the panorama has {} views",
                        views.len(),
                        cfg.views
                    ));
                }
                if modalities.len() != cfg.modalities.len() {
                    return Err(format!(
                        "modalities: {} weights given, the panorama has {} modalities ({})",
                        modalities.len(),
                        cfg.modalities.len(),
                        modality_names(cfg).join(", ")
                    ));
                }
                FompWeights::new(views, modalities)
                    .map(Some)
                    .map_err(|e| e.to_string())
            }
            _ if self.views.is_some() || self.modalities.is_some() => {
                Err("views and modalities are only taken with mode pinned".into())
            }
            _ => Ok(None),
        }
    }
}

/// Weights the last job learned, with when.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct StoredLearnedFomp {
    pub learned: LearnedFomp,
    pub places: usize,
    pub trained_at_ms: i64,
}

/// The weights the panorama index ranks with, and why.
#[derive(Serialize, Clone, Debug, PartialEq, utoipa::ToSchema)]
pub struct FompInUse {
    /// Panorama modalities, in descriptor order (`hog`, `depth-hog`, ...).
    pub modalities: Vec<String>,
    /// Width of one view in degrees (the heading's search step).
    pub view_degrees: f32,
    /// w_A, one per view, summing to 1.
    pub view_weights: Vec<f32>,
    /// w_M, one per modality, summing to 1.
    pub modality_weights: Vec<f32>,
    /// `learned`, `uniform` or `pinned`.
    pub source: String,
    /// How the learned weights were fitted, or why they are uniform although learning is on.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

fn modality_names(cfg: &PanoramaConfig) -> Vec<String> {
    cfg.modalities.iter().map(|m| m.to_string()).collect()
}

/// The weights of `settings` given what was learned.
pub fn weights_in_use(
    cfg: &PanoramaConfig,
    settings: &FompSettings,
    learned: Option<&StoredLearnedFomp>,
    learn_error: Option<&str>,
) -> (FompWeights, FompInUse) {
    let uniform = FompWeights::uniform(cfg.views, cfg.modalities.len());
    let (weights, source, note) = match settings.mode {
        FompMode::Pinned => match settings.check(cfg) {
            Ok(Some(w)) => (w, "pinned", None),
            _ => (uniform, "uniform", Some("the pinned weights do not fit".into())),
        },
        FompMode::Uniform => (uniform, "uniform", None),
        FompMode::Learned => match learned {
            Some(l) if l.learned.weights.views.len() == cfg.views
                && l.learned.weights.modalities.len() == cfg.modalities.len() =>
            {
                (
                    l.learned.weights.clone(),
                    "learned",
                    Some(format!(
                        "FOMP on {} templates of {} places, {} iterations{}",
                        l.learned.samples,
                        l.places,
                        l.learned.iterations,
                        if l.learned.converged {
                            ""
                        } else {
                            " (not converged)"
                        }
                    )),
                )
            }
            _ => (
                uniform,
                "uniform",
                Some(
                    learn_error
                        .unwrap_or("not learned yet: a retrain over two or more panorama places learns them")
                        .to_string(),
                ),
            ),
        },
    };
    let in_use = FompInUse {
        modalities: modality_names(cfg),
        view_degrees: cfg.view_degrees(),
        view_weights: weights.views.clone(),
        modality_weights: weights.modalities.clone(),
        source: source.into(),
        note,
    };
    (weights, in_use)
}

/// Describes a panorama frame for the panorama index. A frame without a depth map gets zero
/// depth blocks (no reading anywhere), so every panorama of a map has the same layout.
pub fn describe_frame(
    frame: &Frame,
    depth: Option<&Frame>,
    cfg: &PanoramaConfig,
) -> Result<ViewDescriptor, PanoramaError> {
    let blank;
    let depth = match depth {
        Some(d) => Some(d),
        None if cfg.needs_depth() => {
            blank = Frame::zeros(frame.width, frame.height, 1);
            Some(&blank)
        }
        None => None,
    };
    describe_panorama(frame, depth, cfg)
}

/// w_M for a query that has (or lacks) depth: without it, the intensity modalities only,
/// renormalised, or alike when the weights gave them nothing.
pub fn query_modalities(cfg: &PanoramaConfig, weights: &[f32], has_depth: bool) -> Vec<f32> {
    if has_depth {
        return weights.to_vec();
    }
    let keep: Vec<bool> = cfg
        .modalities
        .iter()
        .map(|m| m.sensor == Sensor::Intensity)
        .collect();
    let kept: f32 = weights
        .iter()
        .zip(&keep)
        .filter(|(_, k)| **k)
        .map(|(w, _)| w)
        .sum();
    let count = keep.iter().filter(|k| **k).count().max(1) as f32;
    weights
        .iter()
        .zip(&keep)
        .map(|(w, &k)| match (k, kept > 1e-6) {
            (false, _) => 0.0,
            (true, true) => w / kept,
            (true, false) => 1.0 / count,
        })
        .collect()
}

fn middle(scene: &SceneRecord) -> usize {
    (scene.frames as usize) / 2
}

/// The stored views of a panorama scene; a scene stored before views were (schema 8) is
/// described from its kept raw frame and depth map now, and stored. `None` when neither exists.
fn scene_views(
    store: &Store,
    scene: &SceneRecord,
    cfg: &PanoramaConfig,
    limits: &DecodeLimits,
) -> Result<Option<ViewDescriptor>, EngineError> {
    if let Some(bytes) = store.panorama_views(scene.place, scene.id)? {
        return match ViewDescriptor::from_bytes(&bytes) {
            Ok(views) => Ok(Some(views)),
            Err(e) => {
                tracing::warn!(scene = scene.id, error = %e, "stored panorama views unreadable");
                Ok(None)
            }
        };
    }
    let at = middle(scene);
    let Some(frame) = scene
        .blobs
        .get(at)
        .map(|h| decode_blob(store, h, limits))
        .transpose()?
        .flatten()
    else {
        return Ok(None);
    };
    let depth = scene
        .depth_maps
        .get(at)
        .map(|h| decode_blob(store, h, limits))
        .transpose()?
        .flatten();
    match describe_frame(&frame, depth.as_ref(), cfg) {
        Ok(views) => {
            store.put_panorama_views(scene.place, scene.id, &views.to_bytes())?;
            Ok(Some(views))
        }
        Err(e) => {
            tracing::warn!(scene = scene.id, error = %e, "panorama scene not describable");
            Ok(None)
        }
    }
}

/// A trained place's panorama templates (scene id, views), see the module doc.
pub fn place_panoramas(
    store: &Store,
    model: &ModelRecord,
    cfg: &PanoramaConfig,
    limits: &DecodeLimits,
) -> Result<Vec<(u64, ViewDescriptor)>, EngineError> {
    let panoramas: Vec<SceneRecord> = store
        .scenes_of(model.place)?
        .into_iter()
        .filter(|s| s.projection == Projection::Equirectangular)
        .collect();
    if panoramas.is_empty() {
        return Ok(Vec::new());
    }
    let kept = model.kept_scene_ids();
    let mut chosen: Vec<&SceneRecord> = panoramas.iter().filter(|s| kept.contains(&s.id)).collect();
    if chosen.is_empty() {
        let rho_of = |id: u64| {
            model
                .scene_ids
                .iter()
                .position(|&s| s == id)
                .and_then(|i| model.rho.get(i).copied())
                .unwrap_or(f64::NEG_INFINITY)
        };
        chosen.extend(
            panoramas
                .iter()
                .max_by(|a, b| rho_of(a.id).total_cmp(&rho_of(b.id)).then(b.id.cmp(&a.id))),
        );
    }
    let mut out = Vec::with_capacity(chosen.len());
    for scene in chosen {
        let Some(views) = scene_views(store, scene, cfg, limits)? else {
            continue;
        };
        if views.views == cfg.views && views.lens == cfg.view_lens() {
            out.push((scene.id, views));
        } else {
            tracing::warn!(
                scene = scene.id,
                "panorama views of another layout; re-upload the scene to index it"
            );
        }
    }
    Ok(out)
}

/// One indexed panorama place.
#[derive(Clone, Debug, PartialEq)]
pub struct IndexedPanoramas {
    pub place: u64,
    /// Template scene ids, in the map's template order.
    pub scenes: Vec<u64>,
    /// Template k is stored turned by `shifts[k]` views onto template 0.
    pub shifts: Vec<usize>,
}

/// Turns every template of a place onto its first by the best circular shift under uniform
/// weights; returns the turned templates and their shifts.
pub fn align(
    templates: Vec<ViewDescriptor>,
) -> Result<(Vec<ViewDescriptor>, Vec<usize>), FompMatchError> {
    let mut out: Vec<ViewDescriptor> = Vec::with_capacity(templates.len());
    let mut shifts = Vec::with_capacity(templates.len());
    for t in templates {
        let shift = match out.first() {
            Some(reference) => {
                let uniform = FompWeights::uniform(reference.views, reference.lens.len());
                match_panorama(reference, &t, &uniform, ShiftSearch::All)?.shift
            }
            None => 0,
        };
        out.push(t.rotated(shift));
        shifts.push(shift);
    }
    Ok((out, shifts))
}

/// Learns w_A and w_M from aligned templates: up to [`FIT_PLACES`] places evenly spread over
/// `places`, one class per place. Needs two places.
pub fn fit(places: &[Vec<ViewDescriptor>]) -> Result<(LearnedFomp, usize), FompLearnError> {
    let usable: Vec<&Vec<ViewDescriptor>> = places.iter().filter(|p| !p.is_empty()).collect();
    if usable.len() < 2 {
        return Err(FompLearnError::Empty);
    }
    let take = FIT_PLACES.min(usable.len());
    let mut samples = Vec::new();
    let mut labels = Vec::new();
    for class in 0..take {
        for t in usable[class * usable.len() / take] {
            samples.push(t);
            labels.push(class);
        }
    }
    let params = FompParams {
        max_iter: 100,
        tol: 1e-6,
        ..FompParams::default()
    };
    Ok((learn_weights(&samples, &labels, take, &params)?, take))
}

/// A place a panorama query matched.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PanoramaMatch {
    pub place: u64,
    /// The template scene that matched.
    pub scene: u64,
    /// Eq. 5 at the best shift.
    pub score: f32,
    /// The query camera's yaw relative to that template, degrees in (-180, 180].
    pub heading_deg: f32,
}

/// The published panorama index.
pub struct PanoramaIndex {
    map: PanoramaMap,
    places: Vec<IndexedPanoramas>,
    config: PanoramaConfig,
    in_use: FompInUse,
}

impl PanoramaIndex {
    /// An index of `places` (aligned templates and their bookkeeping) ranked with `weights`.
    pub fn new(
        config: PanoramaConfig,
        weights: FompWeights,
        in_use: FompInUse,
        places: Vec<(IndexedPanoramas, Vec<ViewDescriptor>)>,
    ) -> Result<PanoramaIndex, FompMatchError> {
        let (places, templates): (Vec<_>, Vec<_>) = places.into_iter().unzip();
        let map = PanoramaMap::with_precision(weights, templates, BlockPrecision::Int8)?;
        Ok(PanoramaIndex {
            map,
            places,
            config,
            in_use,
        })
    }

    /// Places in the index.
    pub fn len(&self) -> usize {
        self.places.len()
    }

    /// True when no place has a panorama template.
    pub fn is_empty(&self) -> bool {
        self.places.is_empty()
    }

    /// Templates in the index.
    pub fn templates(&self) -> usize {
        self.places.iter().map(|p| p.scenes.len()).sum()
    }

    /// Bytes of the view blocks and first-stage summaries.
    pub fn bytes(&self) -> usize {
        self.map.bytes()
    }

    /// The weights in use.
    pub fn in_use(&self) -> &FompInUse {
        &self.in_use
    }

    /// The panorama layout.
    pub fn config(&self) -> &PanoramaConfig {
        &self.config
    }

    /// The indexed templates of `place`, if it has any.
    pub fn place(&self, place: u64) -> Option<&IndexedPanoramas> {
        self.places.iter().find(|p| p.place == place)
    }

    /// The `top` best places for a panorama query, with the heading against the matched template.
    pub fn rank(
        &self,
        query: &ViewDescriptor,
        has_depth: bool,
        top: usize,
    ) -> Result<Vec<PanoramaMatch>, FompMatchError> {
        let modalities = query_modalities(&self.config, &self.map.weights().modalities, has_depth);
        let ranked = self
            .map
            .rank_with_modalities(query, &modalities, PANORAMA_SHORTLIST, top)?;
        let view_degrees = self.config.view_degrees();
        Ok(ranked
            .into_iter()
            .filter_map(|m| {
                let place = self.places.get(m.place)?;
                let shift = *place.shifts.get(m.template)?;
                Some(PanoramaMatch {
                    place: place.place,
                    scene: *place.scenes.get(m.template)?,
                    score: m.matched.score,
                    // The template was stored turned by `shift` views: undo it.
                    heading_deg: wrap_degrees(m.matched.heading_deg + shift as f32 * view_degrees),
                })
            })
            .collect())
    }
}

/// Resolution of a perspective frame on the cylinder: columns per view (a 512-wide panorama of
/// 18 views has 28; the per-view descriptor works at 24 columns anyway).
const SECTOR_COLUMNS_PER_VIEW: u32 = 32;

/// The heading of a perspective frame of horizontal field of view `fov_deg` against a panorama
/// template of `place`: `template` when it is one of the place's indexed panoramas, else the
/// place's first. The template's raw middle frame is described in the elevation band the frame
/// covers and the frame's warped sector is placed on it at every shift ([`match_sector`]), with
/// the intensity modalities (a phone sends no depth). `None` when the place has no panorama or
/// the template's raw frame was not kept; returns the scene the heading is against.
pub fn sector_heading(
    store: &Store,
    index: &PanoramaIndex,
    place: u64,
    template: u64,
    frame: &Frame,
    fov_deg: f32,
    limits: &DecodeLimits,
) -> Result<Option<(u64, f32)>, EngineError> {
    let Some(indexed) = index.place(place) else {
        return Ok(None);
    };
    let scene_id = if indexed.scenes.contains(&template) {
        template
    } else {
        match indexed.scenes.first() {
            Some(&s) => s,
            None => return Ok(None),
        }
    };
    let Some(scene) = store.get_scene(place, scene_id)? else {
        return Ok(None);
    };
    let Some(panorama) = scene
        .blobs
        .get(middle(&scene))
        .map(|h| decode_blob(store, h, limits))
        .transpose()?
        .flatten()
    else {
        return Ok(None);
    };
    let cfg = index.config.only(Sensor::Intensity);
    let views = index.config.views;
    let invalid = |e: PanoramaError| EngineError::Invalid(format!("heading: {e}"));
    let sector = if fov_deg < 180.0 {
        perspective_to_cylinder(frame, None, fov_deg, views, SECTOR_COLUMNS_PER_VIEW)
    } else {
        cylindrical_sector(frame, fov_deg, views)
    }
    .map_err(invalid)?;
    let band =
        describe_panorama_band(&panorama, None, sector.band_degrees, &cfg).map_err(invalid)?;
    let query = describe_sector(&sector, &cfg).map_err(invalid)?;
    let in_use = index.map.weights();
    // The depth-less w_M of a panorama query, kept for the intensity modalities `cfg` describes.
    let modalities: Vec<f32> = query_modalities(&index.config, &in_use.modalities, false)
        .into_iter()
        .zip(&index.config.modalities)
        .filter(|(_, m)| m.sensor == Sensor::Intensity)
        .map(|(w, _)| w)
        .collect();
    // The view weights speak for the place's aligned templates; this raw frame is aligned by
    // turning it `shift` views (aligned view i is raw view i + shift).
    let a = in_use.views.len();
    let shift = indexed
        .scenes
        .iter()
        .position(|&s| s == scene_id)
        .and_then(|k| indexed.shifts.get(k).copied())
        .unwrap_or(0)
        % a.max(1);
    let raw_views: Vec<f32> = (0..a).map(|v| in_use.views[(v + a - shift) % a]).collect();
    let weights = FompWeights::new(&raw_views, &modalities)
        .map_err(|e| EngineError::Invalid(format!("heading: {e}")))?;
    let matched = match_sector(&band, &query, &weights)
        .map_err(|e| EngineError::Invalid(format!("heading: {e}")))?;
    Ok(Some((scene_id, matched.heading_deg)))
}

/// Builds the panorama index of the trained places `models` (`None` when none has a panorama),
/// place by place: only the places that may enter the weight fit (up to [`FIT_PLACES`], evenly
/// spread over `models`) stay at f32 until `weights` has seen them.
pub fn build(
    store: &Store,
    models: &[ModelRecord],
    cfg: &PanoramaConfig,
    limits: &DecodeLimits,
    weights: impl FnOnce(&[Vec<ViewDescriptor>]) -> (FompWeights, FompInUse),
) -> Result<Option<PanoramaIndex>, EngineError> {
    let invalid = |e: FompMatchError| EngineError::Invalid(format!("panorama index: {e}"));
    let mut builder =
        PanoramaMapBuilder::new(cfg.views, cfg.modalities.len(), BlockPrecision::Int8);
    let mut bookkeeping = Vec::new();
    let mut fit_sample = Vec::new();
    let stride = models.len().div_ceil(FIT_PLACES).max(1);
    for (k, model) in models.iter().enumerate() {
        let found = place_panoramas(store, model, cfg, limits)?;
        if found.is_empty() {
            continue;
        }
        let (scenes, views): (Vec<u64>, Vec<ViewDescriptor>) = found.into_iter().unzip();
        let (turned, shifts) = align(views).map_err(invalid)?;
        bookkeeping.push(IndexedPanoramas {
            place: model.place,
            scenes,
            shifts,
        });
        if k % stride == 0 {
            fit_sample.push(turned.clone());
        }
        builder.push(turned).map_err(invalid)?;
    }
    if bookkeeping.is_empty() {
        return Ok(None);
    }
    let (w, in_use) = weights(&fit_sample);
    drop(fit_sample);
    Ok(Some(PanoramaIndex {
        map: builder.finish(w).map_err(invalid)?,
        places: bookkeeping,
        config: cfg.clone(),
        in_use,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn descriptor(views: usize, seed: u64) -> ViewDescriptor {
        let lens = vec![4, 4];
        let mut data = Vec::new();
        for j in 0..2u64 {
            for i in 0..views as u64 {
                let h = (seed * 31 + j * 7 + i * 13) as f32;
                let mut v = [h.sin(), (h * 1.7).cos(), (h * 0.3).sin(), (h * 2.9).cos()];
                crate::features::l2_normalise(&mut v);
                data.extend_from_slice(&v);
            }
        }
        ViewDescriptor { views, lens, data }
    }

    fn small_config() -> PanoramaConfig {
        PanoramaConfig {
            views: 18,
            ..PanoramaConfig::default()
        }
    }

    #[test]
    fn the_heading_is_reported_against_the_template_that_matched() {
        let cfg = small_config();
        let first = descriptor(18, 1);
        // The place's second template is the first seen turned by 4 views.
        let second = first.rotated(4);
        let (turned, shifts) = align(vec![first.clone(), second.clone()]).unwrap();
        assert_eq!(shifts[0], 0);
        assert_eq!(turned[1], first, "aligned onto the first");
        let other = descriptor(18, 50);
        let (in_use_w, mut in_use) = weights_in_use(&cfg, &FompSettings::default(), None, None);
        let uniform = FompWeights::uniform(18, 2);
        in_use.view_weights = uniform.views.clone();
        assert_eq!(in_use_w.views.len(), 18);
        let index = PanoramaIndex::new(
            cfg,
            uniform,
            in_use,
            vec![
                (
                    IndexedPanoramas {
                        place: 7,
                        scenes: vec![70, 71],
                        shifts,
                    },
                    turned,
                ),
                (
                    IndexedPanoramas {
                        place: 8,
                        scenes: vec![80],
                        shifts: vec![0],
                    },
                    vec![other],
                ),
            ],
        )
        .unwrap();
        // A query turned 3 views from the second template (as uploaded).
        let query = second.rotated(3);
        let best = index.rank(&query, true, 2).unwrap()[0];
        assert_eq!(best.place, 7);
        let against_second = wrap_degrees(best.heading_deg - 3.0 * 20.0);
        let against_first = wrap_degrees(best.heading_deg - 7.0 * 20.0);
        // The aligned templates are equal, so either may win; the heading must be the one
        // relative to whichever scene is named.
        match best.scene {
            71 => assert!(against_second.abs() <= 10.0, "{best:?}"),
            70 => assert!(against_first.abs() <= 10.0, "{best:?}"),
            other => panic!("scene {other}"),
        }
    }

    #[test]
    fn a_query_without_depth_ranks_on_the_intensity_modalities() {
        let cfg = PanoramaConfig::default();
        assert_eq!(query_modalities(&cfg, &[0.3, 0.7], true), vec![0.3, 0.7]);
        assert_eq!(query_modalities(&cfg, &[0.3, 0.7], false), vec![1.0, 0.0]);
        // Learned weights that gave intensity nothing: alike among the intensity modalities.
        assert_eq!(query_modalities(&cfg, &[0.0, 1.0], false), vec![1.0, 0.0]);
    }

    #[test]
    fn pinned_weights_are_checked_against_the_layout() {
        let cfg = PanoramaConfig::default();
        let pinned = |views: usize, modalities: usize| FompSettings {
            mode: FompMode::Pinned,
            views: Some(vec![1.0; views]),
            modalities: Some(vec![1.0; modalities]),
            distance_ratio: DEFAULT_DISTANCE_RATIO,
        };
        let w = pinned(18, 2).check(&cfg).unwrap().unwrap();
        assert!((w.views.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(pinned(12, 2).check(&cfg).unwrap_err().contains("18 views"));
        assert!(pinned(18, 3)
            .check(&cfg)
            .unwrap_err()
            .contains("modalities"));
        let stray = FompSettings {
            mode: FompMode::Learned,
            views: Some(vec![1.0; 18]),
            modalities: None,
            distance_ratio: DEFAULT_DISTANCE_RATIO,
        };
        assert!(stray.check(&cfg).is_err());
        let negative = FompSettings {
            mode: FompMode::Pinned,
            views: Some(vec![-1.0; 18]),
            modalities: Some(vec![1.0, 1.0]),
            distance_ratio: DEFAULT_DISTANCE_RATIO,
        };
        assert!(negative.check(&cfg).is_err());
        for ratio in [0.0, 1.5, f32::NAN] {
            let bad = FompSettings {
                distance_ratio: ratio,
                ..FompSettings::default()
            };
            assert!(bad.check(&cfg).unwrap_err().contains("distance_ratio"));
        }
    }

    #[test]
    fn the_distance_ratio_accepts_a_clear_lead_whatever_the_score_level() {
        let accepted = |best, second| {
            matches!(
                distance_ratio_decision(best, Some(second), 0.5, 0.9).0,
                Decision::Accepted
            )
        };
        // The same relative lead at two levels of score: both accepted, or both not.
        assert!(accepted(0.95, 0.93));
        assert!(accepted(0.75, 0.65));
        assert!(!accepted(0.95, 0.948));
        assert!(!accepted(0.75, 0.74));
        assert!(matches!(
            distance_ratio_decision(0.4, None, 0.5, 0.9).0,
            Decision::Unknown {
                reason: UnknownReason::BelowThreshold
            }
        ));
        assert_eq!(
            distance_ratio_decision(0.9, None, 0.5, 0.9).0,
            Decision::Accepted
        );
        let (_, clear) = distance_ratio_decision(0.96, Some(0.90), 0.5, 0.9);
        let (_, close) = distance_ratio_decision(0.95, Some(0.944), 0.5, 0.9);
        assert!(clear > close && clear <= 1.0 && close >= 0.0);
    }

    #[test]
    fn a_frame_without_depth_gets_zero_depth_blocks() {
        let cfg = PanoramaConfig::default();
        let frame = Frame::gray_from_fn(256, 64, |x, y| ((x / 7 + y / 5) % 2) as f32 * 0.8);
        let views = describe_frame(&frame, None, &cfg).unwrap();
        assert_eq!(views.views, 18);
        assert!(views.data.iter().all(|v| v.is_finite()));
        let depth_start = views.modality_offset(1);
        assert!(views.data[..depth_start].iter().any(|v| *v != 0.0));
        assert!(views.data[depth_start..].iter().all(|v| *v == 0.0));
        let back = ViewDescriptor::from_bytes(&views.to_bytes()).unwrap();
        assert_eq!(back, views);
        assert!(ViewDescriptor::from_bytes(&views.to_bytes()[..100]).is_err());
        assert!(ViewDescriptor::from_bytes(&[1, 2, 3]).is_err());
    }

    #[test]
    fn fitting_needs_two_places_and_learns_normalised_weights() {
        assert!(matches!(
            fit(&[vec![descriptor(18, 1)]]),
            Err(FompLearnError::Empty)
        ));
        let places: Vec<Vec<ViewDescriptor>> = (0..6)
            .map(|p| vec![descriptor(18, 10 + p), descriptor(18, 10 + p).rotated(0)])
            .collect();
        let (learned, used) = fit(&places).unwrap();
        assert_eq!(used, 6);
        assert_eq!(learned.samples, 12);
        assert!((learned.weights.views.iter().sum::<f32>() - 1.0).abs() < 1e-4);
        assert!((learned.weights.modalities.iter().sum::<f32>() - 1.0).abs() < 1e-4);
        assert!(learned.objective_last <= learned.objective_first);
    }
}
