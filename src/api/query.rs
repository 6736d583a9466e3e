//! AR queries: one frame as a raw JPEG/PNG body, or a burst of up to f frames as multipart.

use std::time::Instant;

use axum::extract::multipart::Multipart;
use axum::extract::{FromRequest, Request};
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};

use super::auth::QueryRole;
use super::places::check_location;
use super::places::Annotation;
use super::scenes::{check_depth_header, check_image_type, decode_frame, describe_keeping, Keep};
use super::{ApiError, ApiQuery, AppState, Problem};
use crate::features::panorama::check_panorama_size;
use crate::jobs::panorama::distance_ratio_decision;
use crate::recognize::geo::{
    prior_penalty, prior_reach_sigmas, GeoMode, GeoPoint, DEFAULT_ACCURACY_M,
};
use crate::recognize::verification::{self, VerifyMode};
use crate::recognize::{
    answer_burst_among, reads_query_frame, CheckOutcome, Decision, GeoConstraint, PlaceCheck,
    PlaceScore, UnknownReason,
};

/// The prior's penalty of a place.
type PenaltyFn = dyn Fn(u64) -> f32 + Sync + Send;
use crate::store::Projection;

/// Query parameters.
#[derive(Deserialize, Debug, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct QueryParams {
    /// How many places to rank (best + alternatives): 1 to `matching.max_top_k` (default 50);
    /// `matching.default_top_k` if absent.
    #[param(minimum = 1, maximum = 50)]
    pub top_k: Option<usize>,
    /// How the query frame maps pixels to directions: `perspective` (default; ranked by the
    /// template index) or `equirectangular` (one 360-degree frame, at least twice as wide as
    /// high, and in a multipart query optionally its `depth` part; ranked by the panorama index
    /// with FOMP's rotation search).
    pub projection: Option<Projection>,
    /// Horizontal field of view of a perspective frame in degrees, in (0, 360] (default 60):
    /// used to place the frame on a matched panorama place for `heading_deg`. Below 180 the
    /// frame is taken as a pinhole image, from 180 on as a strip already on the cylinder.
    #[param(minimum = 0, maximum = 360)]
    pub fov_deg: Option<f32>,
    /// The device's position: latitude in [-90, 90] (with `lon`), for the geo prior or filter
    /// (`geo.mode`); a multipart query may send it as a `location` JSON part instead.
    pub lat: Option<f64>,
    /// Longitude in [-180, 180] (with `lat`).
    pub lon: Option<f64>,
    /// Accuracy of the position, metres (1 sigma), in (0, 100000]; default 20.
    pub accuracy_m: Option<f64>,
}

impl QueryParams {
    /// The position the parameters give, checked (422 for half a position or a bad value).
    fn location(&self) -> Result<Option<GeoPoint>, ApiError> {
        let point = match (self.lat, self.lon, self.accuracy_m) {
            (None, None, None) => return Ok(None),
            (Some(lat), Some(lon), accuracy) => GeoPoint {
                lat,
                lon,
                accuracy_m: accuracy.unwrap_or(DEFAULT_ACCURACY_M),
            },
            _ => {
                return Err(ApiError::InvalidBody(
                    "location: lat and lon go together (accuracy_m with them)".into(),
                ))
            }
        };
        check_location("location", &point)?;
        Ok(Some(point))
    }
}

/// What the query's position did (present when the query carried one).
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct GeoAnswer {
    /// `off`, `prior` or `filter` (`geo.mode`).
    pub mode: String,
    /// Places the filter let through (located within `filter_k * accuracy_m`, and the
    /// unlocated ones), or that the prior re-scored beside the shortlist (those its penalty has
    /// not capped: within 7 sigma); absent when off.
    pub places: Option<usize>,
    /// Distance from the position to the answer's best place, metres (absent when that place
    /// has no location).
    pub best_distance_m: Option<f64>,
}

/// Default horizontal field of view of a perspective query frame, degrees.
pub const DEFAULT_FOV_DEG: f32 = 60.0;

/// The multipart form of a burst query (for the OpenAPI document).
#[derive(utoipa::ToSchema)]
#[allow(dead_code)]
pub struct QueryForm {
    /// 1..f parts named `frame`, in sequence order.
    #[schema(content_media_type = "image/jpeg")]
    frame: Vec<Vec<u8>>,
    /// With `projection=equirectangular`: an optional depth map of the frame (16-bit gray PNG,
    /// millimetres, 0 = no reading); the query then ranks with every modality, depth included.
    #[schema(content_media_type = "image/png")]
    depth: Option<Vec<u8>>,
    /// The device's position as JSON `{"lat": .., "lon": .., "accuracy_m": ..}` (instead of the
    /// query parameters).
    location: Option<GeoPoint>,
}

/// The template that matched best.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct MatchedTemplate {
    pub scene: u64,
    /// Condition label of that scene.
    pub condition: Option<String>,
}

/// A place in an answer.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct MatchedPlace {
    pub id: u64,
    pub name: String,
    /// The ranking score: with the hub correction (on by default) `cos - (r_t + r_q) / 2`, the
    /// best template's cosine read against its usual level and the query's; else the cosine.
    pub score: f32,
    /// Cosine of the best template (mean per-frame cosine over the best alignment).
    pub cosine: f32,
    /// With `confidence_kind = calibrated`: the probability that this answer is right, learned
    /// from the map itself (leave-one-out queries at the last retrain). With `heuristic` (a map
    /// too small to calibrate, or `acceptance = threshold`): 0 at the threshold or with no lead
    /// over the runner-up, 1 with a lead of twice the margin at a cosine halfway between the
    /// threshold and 1 or above.
    pub confidence: f32,
    /// `calibrated` or `heuristic`.
    pub confidence_kind: String,
    pub template: MatchedTemplate,
    /// The query camera's yaw relative to `heading_template`, degrees in (-180, 180], positive
    /// towards increasing panorama columns; present when the place has a panorama template (for
    /// a perspective query also its raw frame must be kept).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heading_deg: Option<f32>,
    /// The step of the heading search (one view, 20 degrees by default); the best shift is
    /// refined between steps by a parabola through its neighbours.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heading_resolution_deg: Option<f32>,
    /// The panorama scene the heading is measured against.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heading_template: Option<u64>,
}

/// An alternative place.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct Alternative {
    pub id: u64,
    pub name: String,
    pub score: f32,
}

/// Server-side timing of a query, in milliseconds, and how the index was scanned.
#[derive(Serialize, Debug, Default, utoipa::ToSchema)]
pub struct Timing {
    pub decode_ms: f64,
    pub match_ms: f64,
    pub total_ms: f64,
    /// `exact` (every template, f32), `two_stage` (compact scan, exact re-ranking of a shortlist;
    /// large indexes), `panorama` (an equirectangular query: rotation-invariant first stage,
    /// then the rotation search on its shortlist) or `none` (empty index or featureless query).
    pub scan: String,
    /// The second stage that re-scored the shortlist: `none`, `halge` or `hierarchical`. `none`
    /// also while the `rerank` setting's models are not trained yet.
    pub rerank: String,
    /// Shortlisted places the second stage re-scored (those with a model).
    pub reranked_places: usize,
    /// Time of the second stage (inside `match_ms`), the query frame's edges included.
    pub rerank_ms: f64,
    /// Time of the geometric verification (after `match_ms`), the query frame's local features
    /// included; 0 while `verify` is off.
    pub verify_ms: f64,
}

/// What the geometric verification of the shortlist found (present while `verify` is on).
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct VerificationAnswer {
    /// `rerank` or `accept-only-verified`.
    pub mode: String,
    /// Whether the best place's template verified: a planar model of its frame in the query frame
    /// with at least `matching.verify_min_inliers` inliers.
    pub verified: bool,
    /// Inliers of that model (0 when not verified).
    pub inliers: usize,
    /// `homography` or `affine` (absent when not verified).
    pub model: Option<String>,
    /// Mean reprojection error of the inliers, query pixels.
    pub mean_error_px: Option<f64>,
    /// The verified template (scene) and its frame.
    pub template: Option<u64>,
    pub frame: Option<u32>,
    /// Why the best place is not verified: `rejected` (no model had enough inliers),
    /// `no_features` (its template has no stored local features yet: no raw frame, a frame too
    /// small, or not extracted by a retrain since verification was turned on), `query_features`
    /// (the query frame has none: too small, too large or uniform), or `no_place`.
    pub reason: Option<String>,
    /// Places whose best template was verified against the query (the first `verify_top_n`),
    /// and how many of them verified.
    pub checked_places: usize,
    pub verified_places: usize,
}

/// The answer to a query: `status` is `match` or `unknown`.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct QueryAnswer {
    /// `match` or `unknown`.
    pub status: String,
    /// Why the answer is unknown: `below_confidence` (calibrated acceptance), `below_threshold`
    /// (also for a featureless image, which has no descriptor to compare), `below_margin`,
    /// `empty_index`, or `no_panorama_places` (an equirectangular query to a map without
    /// panorama templates).
    pub reason: Option<String>,
    /// The recognised place (absent when unknown).
    pub place: Option<MatchedPlace>,
    /// Annotations of the recognised place (with `query_polygon` while `verify` is on).
    pub annotations: Vec<Annotation>,
    /// The closest place even when unknown.
    pub closest: Option<Alternative>,
    /// The other ranked places, best first.
    pub alternatives: Vec<Alternative>,
    pub frames: usize,
    /// The geometric verification (absent while `verify` is off, and for equirectangular
    /// queries).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub verification: Option<VerificationAnswer>,
    /// What the query's position did (absent when it sent none).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub geo: Option<GeoAnswer>,
    pub timing: Timing,
}

/// Answers an equirectangular query from the panorama index (see `jobs::panorama`): decided by
/// the threshold and the distance ratio (`fomp.distance_ratio`) on the FOMP scores, with a
/// heuristic confidence (the map's calibration is fitted on the template index's scores, not
/// these).
fn answer_panorama(
    engine: &crate::jobs::Engine,
    frames: &[bytes::Bytes],
    depth: Option<&[u8]>,
    top_k: usize,
    limits: &crate::features::DecodeLimits,
) -> Result<QueryAnswer, ApiError> {
    let decode_started = Instant::now();
    let [bytes] = frames else {
        return Err(ApiError::InvalidBody(format!(
            "frame: an equirectangular query is one frame, {} were sent",
            frames.len()
        )));
    };
    let frame = decode_frame(0, bytes, limits)?;
    check_panorama_size(frame.width, frame.height)
        .map_err(|e| ApiError::InvalidBody(format!("frame 0 (projection): {e}")))?;
    let mut answer = QueryAnswer {
        status: "unknown".into(),
        reason: None,
        place: None,
        annotations: Vec::new(),
        closest: None,
        alternatives: Vec::new(),
        frames: 1,
        verification: None,
        geo: None,
        timing: Timing {
            scan: "panorama".into(),
            rerank: "none".into(),
            ..Timing::default()
        },
    };
    let Some(index) = engine.panorama_snapshot() else {
        answer.reason = Some("no_panorama_places".into());
        answer.timing.scan = "none".into();
        answer.timing.decode_ms = ms(decode_started);
        return Ok(answer);
    };
    let depth = depth
        .map(|bytes| check_query_depth(bytes, &frame, limits))
        .transpose()?;
    let views = crate::jobs::panorama::describe_frame(&frame, depth.as_ref(), index.config())
        .map_err(|e| ApiError::InvalidBody(format!("frame 0 (projection): {e}")))?;
    answer.timing.decode_ms = ms(decode_started);
    let match_started = Instant::now();
    // At least two places, so the margin has a runner-up to read.
    let ranked = index
        .rank(&views, depth.is_some(), top_k.max(2))
        .map_err(|e| ApiError::InvalidBody(format!("query: {e}")))?;
    answer.timing.match_ms = ms(match_started);
    let store = engine.store();
    let name_of = |place: u64| -> Result<String, ApiError> {
        Ok(store.get_place(place)?.map(|p| p.name).unwrap_or_default())
    };
    let threshold = engine.runtime().threshold;
    let ratio = engine.fomp_settings().distance_ratio;
    let best = ranked.first().copied();
    let runner_up = ranked.get(1).map(|m| m.score);
    answer.closest = best
        .map(|b| -> Result<Alternative, ApiError> {
            Ok(Alternative {
                id: b.place,
                name: name_of(b.place)?,
                score: b.score,
            })
        })
        .transpose()?;
    answer.alternatives = ranked
        .iter()
        .skip(1)
        .take(top_k.saturating_sub(1))
        .map(|m| -> Result<Alternative, ApiError> {
            Ok(Alternative {
                id: m.place,
                name: name_of(m.place)?,
                score: m.score,
            })
        })
        .collect::<Result<_, _>>()?;
    let decided = best.map(|b| distance_ratio_decision(b.score, runner_up, threshold, ratio));
    match (decided, best) {
        (Some((Decision::Accepted, confidence)), Some(best)) => {
            let mut place = accept(
                &mut answer,
                store,
                (best.place, best.scene),
                (best.score, best.score),
                confidence,
                "heuristic",
                None,
            )?;
            place.heading_deg = Some(best.heading_deg);
            place.heading_resolution_deg = Some(index.config().view_degrees());
            place.heading_template = Some(best.scene);
            answer.place = Some(place);
        }
        (Some((Decision::Unknown { reason }, _)), _) => {
            answer.reason = Some(reason_name(reason).into())
        }
        _ => answer.reason = Some("empty_index".into()),
    }
    Ok(answer)
}

/// Marks `answer` a match on `place`'s template `(place, scene)` with its annotations, and
/// returns the matched place (no heading yet) for the caller to complete. With verification on,
/// `placement` is `Some` and each annotation region is placed in the query frame: through the
/// verified template, or through the region's own template when that one verifies too.
fn accept(
    answer: &mut QueryAnswer,
    store: &crate::store::Store,
    (place, scene): (u64, u64),
    (score, cosine): (f32, f32),
    confidence: f32,
    kind: &str,
    placement: Option<&Placement<'_>>,
) -> Result<MatchedPlace, ApiError> {
    let condition = store.scene_condition(place, scene)?;
    answer.status = "match".into();
    answer.annotations = store
        .annotations_of(place)?
        .into_iter()
        .map(Annotation::from)
        .collect();
    if let Some(placement) = placement {
        let mut checks: std::collections::HashMap<Option<u64>, Result<PlaceCheck, &str>> =
            std::collections::HashMap::new();
        for annotation in &mut answer.annotations {
            let Some(region_scene) = annotation.region.as_ref().map(|r| r.scene) else {
                continue;
            };
            let check = match checks.entry(region_scene) {
                std::collections::hash_map::Entry::Occupied(known) => known.into_mut(),
                std::collections::hash_map::Entry::Vacant(new) => {
                    new.insert(placement.check_for(store, place, region_scene)?)
                }
            };
            annotation.place_in_query(check.as_ref().map_err(|reason| *reason));
        }
    }
    Ok(MatchedPlace {
        id: place,
        name: store.get_place(place)?.map(|p| p.name).unwrap_or_default(),
        score,
        cosine,
        confidence,
        confidence_kind: kind.into(),
        template: MatchedTemplate { scene, condition },
        heading_deg: None,
        heading_resolution_deg: None,
        heading_template: None,
    })
}

/// Decodes a panorama query's depth part: a 16-bit gray PNG at the frame's size.
fn check_query_depth(
    bytes: &[u8],
    frame: &crate::features::Frame,
    limits: &crate::features::DecodeLimits,
) -> Result<crate::features::Frame, ApiError> {
    check_depth_header(bytes, "depth", frame.width, frame.height)?;
    crate::features::decode_image(bytes, limits)
        .map_err(|e| ApiError::InvalidBody(format!("depth: {e}")))
}

/// Verifies the shortlist of `answered` against the query `frame` and applies the mode to it.
/// Returns the summary and the best place's check when it verified.
fn verify_answer<'e>(
    engine: &'e crate::jobs::Engine,
    answered: &mut crate::recognize::Answer,
    frame: &crate::features::Frame,
    runtime: &crate::jobs::RuntimeSettings,
) -> Result<(VerificationAnswer, Placement<'e>), ApiError> {
    let config = engine.verify_config();
    let query = crate::jobs::verify::query_features(frame, config).ok();
    let checks = match &query {
        Some(features) => crate::jobs::verify::check_shortlist(
            engine.store(),
            &answered.ranked,
            runtime.verify_top_n,
            features,
            config,
        )?,
        None => Vec::new(),
    };
    let best = verification::apply(
        answered,
        &checks,
        runtime.verify,
        &runtime.answer_policy().threshold,
    )
    .cloned();
    let verified = best.as_ref().filter(|c| c.inliers().is_some()).cloned();
    let reason = match (&best, answered.best) {
        (_, None) => Some("no_place"),
        _ if query.is_none() => Some("query_features"),
        (Some(c), _) => match c.outcome {
            CheckOutcome::Verified { .. } => None,
            CheckOutcome::Rejected => Some("rejected"),
            CheckOutcome::NoFeatures => Some("no_features"),
        },
        (None, Some(_)) => Some("rejected"),
    };
    let summary = VerificationAnswer {
        mode: runtime.verify.as_str().into(),
        verified: verified.is_some(),
        inliers: verified.as_ref().and_then(PlaceCheck::inliers).unwrap_or(0),
        model: verified
            .as_ref()
            .and_then(PlaceCheck::model_kind)
            .map(|k| k.as_str().into()),
        mean_error_px: match verified.as_ref().map(|c| &c.outcome) {
            Some(CheckOutcome::Verified { mean_error_px, .. }) => Some(*mean_error_px),
            _ => None,
        },
        template: verified.as_ref().map(|c| c.template),
        frame: verified.as_ref().map(|c| c.frame),
        reason: reason.map(Into::into),
        checked_places: checks.len(),
        verified_places: checks.iter().filter(|c| c.inliers().is_some()).count(),
    };
    Ok((
        summary,
        Placement {
            verified,
            query,
            config,
        },
    ))
}

/// What placing annotation regions in the query frame needs: the best place's verified check
/// and the query's local features, to verify a region's own template when it is another one.
struct Placement<'a> {
    verified: Option<PlaceCheck>,
    query: Option<crate::geometry::LocalFeatures>,
    config: &'a crate::jobs::verify::VerifyConfig,
}

impl Placement<'_> {
    /// The check to place a region of `scene` (of `place`) through: the verified best template
    /// when it is that scene (or the region names none), else that scene's own template verified
    /// now if it has stored features; or why there is none.
    fn check_for(
        &self,
        store: &crate::store::Store,
        place: u64,
        scene: Option<u64>,
    ) -> Result<Result<PlaceCheck, &'static str>, ApiError> {
        let own = match (scene, &self.verified) {
            (None, Some(v)) => return Ok(Ok(v.clone())),
            (None, None) => return Ok(Err("not_verified")),
            (Some(scene), Some(v)) if v.template == scene => return Ok(Ok(v.clone())),
            (Some(scene), _) => scene,
        };
        let unplaced = if self.verified.is_some() {
            "other_template"
        } else {
            "not_verified"
        };
        let Some(query) = &self.query else {
            return Ok(Err(unplaced));
        };
        let check = crate::jobs::verify::check_template(store, place, own, query, self.config)?;
        Ok(Some(check)
            .filter(|c| c.inliers().is_some())
            .ok_or(unplaced))
    }
}

fn reason_name(reason: UnknownReason) -> &'static str {
    match reason {
        UnknownReason::BelowThreshold => "below_threshold",
        UnknownReason::BelowMargin => "below_margin",
        UnknownReason::EmptyIndex => "empty_index",
        UnknownReason::BelowConfidence => "below_confidence",
        UnknownReason::NotVerified => "not_verified",
        UnknownReason::NoPlaceNearby => "no_place_nearby",
    }
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1000.0
}

/// A query's frames and, for a panorama, its depth map.
struct QueryParts {
    frames: Vec<bytes::Bytes>,
    depth: Option<bytes::Bytes>,
    location: Option<GeoPoint>,
}

async fn read_frames(state: &AppState, request: Request) -> Result<QueryParts, ApiError> {
    let max_frames = state.settings().limits.frames_per_query;
    let content_type = request
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .map(|v| {
            v.split(';')
                .next()
                .unwrap_or("")
                .trim()
                .to_ascii_lowercase()
        })
        .unwrap_or_default();
    match content_type.as_str() {
        "image/jpeg" | "image/png" => {
            let body = bytes::Bytes::from_request(request, state).await?;
            Ok(QueryParts {
                frames: vec![body],
                depth: None,
                location: None,
            })
        }
        "multipart/form-data" => {
            let mut multipart = Multipart::from_request(request, state).await?;
            let mut frames = Vec::new();
            let mut depth = None;
            let mut location = None;
            while let Some(field) = multipart.next_field().await? {
                let name = field.name().unwrap_or("").to_string();
                if name == "location" {
                    if location.is_some() {
                        return Err(ApiError::InvalidBody(
                            "location: one location part per query".into(),
                        ));
                    }
                    let bytes = field.bytes().await?;
                    let point: GeoPoint = serde_json::from_slice(&bytes)
                        .map_err(|e| ApiError::InvalidBody(format!("location: {e}")))?;
                    check_location("location", &point)?;
                    location = Some(point);
                    continue;
                }
                if name == "depth" {
                    if depth.is_some() {
                        return Err(ApiError::InvalidBody(
                            "depth: one depth map per query (the panorama's)".into(),
                        ));
                    }
                    depth = Some(field.bytes().await?);
                    continue;
                }
                if !name.starts_with("frame") {
                    return Err(ApiError::BadRequest(format!(
                        "unexpected multipart part {name:?} (expected frame, depth or location)"
                    )));
                }
                check_image_type(field.content_type())?;
                if frames.len() == max_frames {
                    return Err(ApiError::TooManyFrames {
                        got: frames.len() + 1,
                        max: max_frames,
                    });
                }
                frames.push(field.bytes().await?);
            }
            if frames.is_empty() {
                return Err(ApiError::InvalidBody("no frame part".into()));
            }
            Ok(QueryParts {
                frames,
                depth,
                location,
            })
        }
        "" => Err(ApiError::UnsupportedMediaType(
            "send image/jpeg, image/png or multipart/form-data".into(),
        )),
        other => Err(ApiError::UnsupportedMediaType(format!(
            "{other} is not accepted; send image/jpeg, image/png or multipart/form-data"
        ))),
    }
}

/// Recognise the place in one frame (raw `image/jpeg`/`image/png` body) or a burst (multipart `frame`
/// parts). Returns the place with its annotations, or `status: unknown`. 503 with `Retry-After` when the
/// query queue is full.
#[utoipa::path(post, path = "/v1/query", tag = "query", params(QueryParams),
    request_body(content(
        ("image/jpeg"),
        ("image/png"),
        (QueryForm = "multipart/form-data"),
    )),
    security(("bearer" = [])),
    responses((status = 200, body = QueryAnswer),
        (status = "4XX", body = Problem, content_type = "application/problem+json"),
        (status = 503, body = Problem, content_type = "application/problem+json")))]
pub async fn query(
    _caller: QueryRole,
    state: axum::extract::State<AppState>,
    ApiQuery(params): ApiQuery<QueryParams>,
    request: Request,
) -> Result<Response, ApiError> {
    let started = Instant::now();
    let matching = &state.settings().matching;
    let top_k = params.top_k.unwrap_or(matching.default_top_k);
    if top_k == 0 || top_k > matching.max_top_k {
        return Err(ApiError::BadRequest(format!(
            "top_k must be in 1..={}",
            matching.max_top_k
        )));
    }
    let projection = params.projection.unwrap_or_default();
    let fov_deg = match (projection, params.fov_deg) {
        (_, Some(f)) if !(f > 0.0 && f <= 360.0) => {
            return Err(ApiError::InvalidBody(format!(
                "fov_deg: {f} is outside (0, 360]"
            )))
        }
        (Projection::Equirectangular, Some(_)) => return Err(ApiError::InvalidBody(
            "fov_deg: applies to perspective frames; an equirectangular frame spans 360 degrees"
                .into(),
        )),
        (_, f) => f.unwrap_or(DEFAULT_FOV_DEG),
    };
    let _admitted = state
        .inner
        .query_admission
        .clone()
        .try_acquire_owned()
        .map_err(|_| ApiError::Overloaded)?;
    let from_params = params.location()?;
    let QueryParts {
        frames,
        depth,
        location,
    } = read_frames(&state, request).await?;
    let location = match (from_params, location) {
        (Some(_), Some(_)) => {
            return Err(ApiError::InvalidBody(
                "location: given both as parameters and as a part; send one".into(),
            ))
        }
        (a, b) => a.or(b),
    };
    if depth.is_some() && projection != Projection::Equirectangular {
        return Err(ApiError::InvalidBody(
            "depth: a depth part goes with projection=equirectangular".into(),
        ));
    }
    let _computing = state
        .inner
        .query_compute
        .clone()
        .acquire_owned()
        .await
        .map_err(|_| ApiError::Unavailable("shutting down".into()))?;
    let limits = state.settings().decode_limits();
    let mut answer = state
        .blocking(move |engine| {
            // Training narrows to its bounded pool while queries arrive.
            engine.note_query();
            if projection == Projection::Equirectangular {
                return answer_panorama(engine, &frames, depth.as_deref(), top_k, &limits);
            }
            let decode_started = Instant::now();
            let index = engine.snapshot();
            let runtime = engine.runtime();
            let policy = runtime.answer_policy();
            let panoramas = engine.panorama_snapshot();
            // The hierarchical stage reads the burst's middle frame itself (in colour), and so do
            // the heading against a panorama place and the verification (in gray).
            let verifying = runtime.verify != VerifyMode::Off;
            let colour = reads_query_frame(&index, &policy) || panoramas.is_some();
            let keep = (colour || verifying).then_some(Keep {
                frame: frames.len() / 2,
                colour,
            });
            let (descriptors, kept_frame) =
                describe_keeping(&frames, &limits, engine.descriptor(), keep)?;
            let decode_ms = ms(decode_started);
            let match_started = Instant::now();
            // Verification re-orders the first verify_top_n places, so at least those are ranked.
            let ranks = if verifying {
                top_k.max(runtime.verify_top_n)
            } else {
                top_k
            };
            let geo = runtime.geo;
            let geo_places = match (geo.mode, location) {
                (GeoMode::Off, _) | (_, None) => None,
                (_, Some(_)) => Some(engine.geo_places()?),
            };
            let (constraint_places, penalty_of): (Vec<u64>, Option<Box<PenaltyFn>>) =
                match (&geo_places, location) {
                    (Some(places), Some(at)) if geo.mode == GeoMode::Filter => {
                        let mut among = places.cells.within(&at, geo.filter_k * at.accuracy_m);
                        among.extend(&places.unlocated);
                        (among, None)
                    }
                    (Some(places), Some(at)) => {
                        // Every place the penalty has not capped yet.
                        let reach =
                            prior_reach_sigmas() * (at.accuracy_m + places.cells.max_accuracy_m());
                        let near = places.cells.within(&at, reach);
                        let located = places.clone();
                        let penalty = move |place: u64| {
                            located.locations.get(&place).map_or(0.0, |p| {
                                prior_penalty(&at, p, geo.prior_temperature) as f32
                            })
                        };
                        (near, Some(Box::new(penalty)))
                    }
                    _ => (Vec::new(), None),
                };
            let constraint = match (&geo_places, &penalty_of) {
                (None, _) => None,
                (Some(_), None) => Some(GeoConstraint::Among(&constraint_places)),
                (Some(_), Some(penalty)) => Some(GeoConstraint::Prior {
                    near: &constraint_places,
                    penalty: penalty.as_ref(),
                }),
            };
            let mut answered = answer_burst_among(
                &index,
                &descriptors,
                kept_frame.as_ref(),
                (engine.frame_len(), engine.frames_per_scene()),
                ranks,
                &policy,
                constraint.as_ref(),
            )
            .map_err(|e| ApiError::InvalidBody(format!("query: {e}")))?;
            let match_ms = ms(match_started);
            let store = engine.store();
            let verify_started = Instant::now();
            let (verification, best_check) = match (verifying, &kept_frame) {
                (true, Some(frame)) => {
                    let (summary, placement) =
                        verify_answer(engine, &mut answered, frame, &runtime)?;
                    (Some(summary), Some(placement))
                }
                _ => (None, None),
            };
            answered.ranked.truncate(top_k);
            let verify_ms = if verifying { ms(verify_started) } else { 0.0 };
            let name_of = |place: u64| -> Result<String, ApiError> {
                Ok(store.get_place(place)?.map(|p| p.name).unwrap_or_default())
            };
            let alternative = |s: &PlaceScore| -> Result<Alternative, ApiError> {
                Ok(Alternative {
                    id: s.place,
                    name: name_of(s.place)?,
                    score: s.score,
                })
            };
            let best = answered.best;
            let others: Vec<Alternative> = answered
                .ranked
                .iter()
                .filter(|s| Some(s.place) != best.map(|b| b.place))
                .map(alternative)
                .collect::<Result<_, _>>()?;
            let mut answer = QueryAnswer {
                status: "unknown".into(),
                reason: None,
                place: None,
                annotations: Vec::new(),
                closest: best.as_ref().map(alternative).transpose()?,
                alternatives: others,
                frames: descriptors.len(),
                verification,
                geo: location.map(|at| GeoAnswer {
                    mode: geo.mode.as_str().into(),
                    places: constraint.as_ref().map(|_| constraint_places.len()),
                    best_distance_m: best.and_then(|b| {
                        geo_places
                            .as_ref()
                            .and_then(|p| p.locations.get(&b.place))
                            .map(|p| at.distance_m(p))
                    }),
                }),
                timing: Timing {
                    decode_ms,
                    match_ms,
                    total_ms: 0.0,
                    scan: answered.scan.as_str().into(),
                    rerank: answered.rerank.mode.as_str().into(),
                    reranked_places: answered.rerank.rescored,
                    rerank_ms: answered.rerank.ms,
                    verify_ms,
                },
            };
            match (answered.decision, best) {
                (Decision::Accepted, Some(best)) => {
                    let kind = if answered.calibrated {
                        "calibrated"
                    } else {
                        "heuristic"
                    };
                    let place = accept(
                        &mut answer,
                        store,
                        (best.place, best.template),
                        (best.score, best.cosine),
                        answered.confidence,
                        kind,
                        best_check.as_ref(),
                    )?;
                    answer.place = Some(place);
                    if let (Some(panoramas), Some(frame), Some(place)) =
                        (&panoramas, &kept_frame, answer.place.as_mut())
                    {
                        let heading = crate::jobs::panorama::sector_heading(
                            store,
                            panoramas,
                            best.place,
                            best.template,
                            frame,
                            fov_deg,
                            &limits,
                        )?;
                        if let Some((scene, degrees)) = heading {
                            place.heading_deg = Some(degrees);
                            place.heading_resolution_deg = Some(panoramas.config().view_degrees());
                            place.heading_template = Some(scene);
                        }
                    }
                }
                (Decision::Unknown { reason }, _) => {
                    answer.reason = Some(reason_name(reason).into());
                }
                (Decision::Accepted, None) => answer.reason = Some("empty_index".into()),
            }
            Ok(answer)
        })
        .await?;
    answer.timing.total_ms = ms(started);
    metrics::counter!("placerec_queries_total", "status" => answer.status.clone()).increment(1);
    let timing = format!(
        "decode;dur={:.2}, match;dur={:.2}, rerank;dur={:.2};desc=\"{}\", verify;dur={:.2}, total;dur={:.2}",
        answer.timing.decode_ms,
        answer.timing.match_ms,
        answer.timing.rerank_ms,
        answer.timing.rerank,
        answer.timing.verify_ms,
        answer.timing.total_ms
    );
    let mut response = Json(answer).into_response();
    if let Ok(value) = HeaderValue::from_str(&timing) {
        response.headers_mut().insert("server-timing", value);
    }
    Ok(response)
}
