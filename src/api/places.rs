//! Places and their annotations.

use axum::http::StatusCode;
use axum::response::IntoResponse;
use axum::Json;
use serde::{Deserialize, Serialize};

use super::auth::{QueryRole, RobotRole};
use super::checks::{check_box, check_frame, check_text};
use super::{page_limit, parse_cursor, ApiError, ApiJson, ApiPath, ApiQuery, AppState, Problem};
use crate::jobs::Engine;
use crate::recognize::{CheckOutcome, PlaceCheck};
use crate::store::{AnnotationChange, AnnotationRecord, GeoPoint, PlaceRecord, Region};

/// An annotation as returned.
#[derive(Serialize, Debug, Clone, utoipa::ToSchema)]
pub struct Annotation {
    pub id: u64,
    pub text: String,
    /// A JSON object attached by the robot or operator (`{}` when none was given).
    #[schema(value_type = Object)]
    pub payload: serde_json::Map<String, serde_json::Value>,
    pub region: Option<Region>,
    pub created_at_ms: i64,
    /// Only in a query answer while `verify` is on, for an annotation with a region: the region's
    /// corners in query-frame pixels (x, y), clockwise from its top-left, mapped through the
    /// verified template's planar model. May reach outside the frame.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub query_polygon: Option<Vec<[f32; 2]>>,
    /// Why `query_polygon` is absent: `not_verified` (the answer's template did not verify),
    /// `other_template` (the region is on another scene than the verified one), `other_frame`
    /// (on another frame of it than the verified middle frame) or `not_in_view` (the model sends
    /// part of it behind the camera).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub query_polygon_absent: Option<String>,
}

impl From<AnnotationRecord> for Annotation {
    fn from(a: AnnotationRecord) -> Self {
        Self {
            id: a.id,
            text: a.text,
            payload: crate::store::payload_object(a.payload),
            region: a.region,
            created_at_ms: a.created_at_ms,
            query_polygon: None,
            query_polygon_absent: None,
        }
    }
}

impl Annotation {
    /// Places the annotation's region (if any) in the query frame through `check`, a verified
    /// template of its place, or says why it cannot (`check`'s error).
    pub fn place_in_query(&mut self, check: Result<&PlaceCheck, &'static str>) {
        let Some(region) = &self.region else {
            return;
        };
        let placed = match check.map(|c| (c, &c.outcome)) {
            Ok((c, CheckOutcome::Verified { model, .. })) => {
                if region.scene.is_some_and(|scene| scene != c.template) {
                    Err("other_template")
                } else if region.frame != c.frame {
                    Err("other_frame")
                } else {
                    model
                        .map_rectangle(
                            f64::from(region.x),
                            f64::from(region.y),
                            f64::from(region.width),
                            f64::from(region.height),
                        )
                        .ok_or("not_in_view")
                }
            }
            Ok(_) => Err("not_verified"),
            Err(reason) => Err(reason),
        };
        match placed {
            Ok(corners) => {
                self.query_polygon =
                    Some(corners.iter().map(|&(x, y)| [x as f32, y as f32]).collect())
            }
            Err(reason) => self.query_polygon_absent = Some(reason.into()),
        }
    }
}

/// Training state of a place.
#[derive(Serialize, Debug, Clone, utoipa::ToSchema)]
pub struct ModelSummary {
    /// Scenes the model was trained on.
    pub scenes: usize,
    /// Templates kept by LORS + gamma.
    pub templates_kept: usize,
    /// Scene ids of the kept templates.
    pub kept_scene_ids: Vec<u64>,
    /// Representativeness per trained scene (same order as `scene_ids`).
    pub rho: Vec<f64>,
    pub scene_ids: Vec<u64>,
    pub lambda: f64,
    pub gamma: f64,
    pub iterations: usize,
    pub final_objective: Option<f64>,
    pub trained_at_ms: i64,
    /// Scenes left out of the solve as repeats (cosine of at least `lors.merge_cosine`) of the scene `into`.
    pub merged: Vec<crate::store::MergedScene>,
    /// Scenes left out because the solve already held `lors.max_scenes` scenes.
    pub over_cap: Vec<u64>,
}

/// A place as returned.
#[derive(Serialize, Debug, Clone, utoipa::ToSchema)]
pub struct Place {
    pub id: u64,
    pub name: String,
    pub labels: Vec<String>,
    pub annotations: Vec<Annotation>,
    pub scenes: usize,
    /// New scenes await training.
    pub dirty: bool,
    pub model: Option<ModelSummary>,
    pub created_at_ms: i64,
    pub updated_at_ms: i64,
    /// Where the place is (`lat`, `lon` in degrees, `accuracy_m`), if set.
    pub location: Option<GeoPoint>,
}

/// A page of places.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct PlacePage {
    pub items: Vec<Place>,
    /// Pass as `cursor` to get the next page; absent on the last page.
    pub next_cursor: Option<String>,
}

/// A new annotation.
#[derive(Deserialize, Debug, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewAnnotation {
    /// At most `limits.max_text_bytes` (default 4096) bytes.
    #[schema(min_length = 1, max_length = 4096)]
    pub text: String,
    /// A JSON object (default `{}`); at most 16 × `limits.max_text_bytes` bytes as JSON. Any other JSON
    /// value, `null` included, is refused, so every read returns an object.
    #[serde(default)]
    #[schema(value_type = Object)]
    pub payload: serde_json::Map<String, serde_json::Value>,
    #[serde(default)]
    pub region: Option<Region>,
}

/// A new place.
#[derive(Deserialize, Debug, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewPlace {
    /// 1 to `limits.max_text_bytes` (default 4096) bytes.
    #[schema(min_length = 1, max_length = 4096)]
    pub name: String,
    /// At most 64 labels of 1 to `limits.max_text_bytes` bytes each.
    #[serde(default)]
    #[schema(max_items = 64)]
    pub labels: Vec<String>,
    /// At most 64 annotations; regions may not name a scene (a new place has none).
    #[serde(default)]
    #[schema(max_items = 64)]
    pub annotations: Vec<NewAnnotation>,
    /// Where the place is: `lat` in [-90, 90], `lon` in [-180, 180], `accuracy_m` in
    /// (0, 100000] (default 20). The geo prior and filter read it; a place without one is
    /// placed at the mean of its scenes' locations, if they have any.
    #[serde(default)]
    pub location: Option<GeoPoint>,
}

/// Changes to a place (absent fields stay).
#[derive(Deserialize, Debug, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PlaceUpdate {
    /// 1 to `limits.max_text_bytes` (default 4096) bytes.
    #[schema(min_length = 1, max_length = 4096)]
    pub name: Option<String>,
    /// Replaces every label: at most 64 of 1 to `limits.max_text_bytes` bytes each.
    #[schema(max_items = 64)]
    pub labels: Option<Vec<String>>,
    /// A new location, or `null` to remove it; absent keeps the stored one.
    #[serde(default, deserialize_with = "present_or_null")]
    #[schema(value_type = Option<GeoPoint>)]
    pub location: Option<Option<GeoPoint>>,
}

/// Paging parameters.
#[derive(Deserialize, Debug, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct PageParams {
    /// Page size: 1 to `limits.max_page` (default 1000); 100 if absent.
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<usize>,
    /// `next_cursor` of the previous page (a decimal id).
    #[param(pattern = "^[0-9]{1,20}$")]
    pub cursor: Option<String>,
}

/// Most labels a place may carry (also the most annotations one create request may bring).
pub const MAX_LABELS: usize = 64;

fn check_labels(labels: &[String], max: usize) -> Result<(), ApiError> {
    if labels.len() > MAX_LABELS {
        return Err(ApiError::InvalidBody(format!(
            "labels: at most {MAX_LABELS}"
        )));
    }
    labels
        .iter()
        .try_for_each(|l| check_text("a label", l, max, false))
}

fn check_annotation(a: &NewAnnotation, max: usize) -> Result<(), ApiError> {
    check_text("annotation text", &a.text, max, false)?;
    check_payload(&a.payload, max)
}

fn check_payload(
    payload: &serde_json::Map<String, serde_json::Value>,
    max: usize,
) -> Result<(), ApiError> {
    let payload_len = serde_json::to_vec(payload).map_or(usize::MAX, |v| v.len());
    if payload_len > max.saturating_mul(16) {
        return Err(ApiError::InvalidBody(format!(
            "annotation payload is longer than {} bytes",
            max.saturating_mul(16)
        )));
    }
    Ok(())
}

/// A location's ranges: 422 naming `field` otherwise.
pub(super) fn check_location(field: &str, location: &GeoPoint) -> Result<(), ApiError> {
    location
        .check()
        .map_err(|e| ApiError::InvalidBody(format!("{field}: {e}")))
}

fn region_box(region: &Region) -> (u32, u32, u32, u32) {
    (region.x, region.y, region.width, region.height)
}

/// Checks an annotation's region that names no scene: it refers to a template frame of the place.
fn check_template_region(
    field: &str,
    region: &Region,
    frames_per_scene: usize,
) -> Result<(), ApiError> {
    check_frame(field, region.frame, frames_per_scene, "a template")?;
    check_box(field, region_box(region), None)
}

/// Checks that an annotation's region refers to something that exists where it says: its scene is a scene
/// of `place`, its frame is one of that scene's frames, and its box is non-empty and inside that frame
/// when the frame's size is known (scenes stored before sizes were kept have none).
fn check_region(
    engine: &Engine,
    place: u64,
    field: &str,
    region: &Region,
    frames_per_scene: usize,
) -> Result<(), ApiError> {
    let Some(scene_id) = region.scene else {
        return check_template_region(field, region, frames_per_scene);
    };
    let scene = engine.store().get_scene(place, scene_id)?.ok_or_else(|| {
        ApiError::InvalidBody(format!(
            "{field}.scene: place {place} has no scene {scene_id}"
        ))
    })?;
    check_frame(
        field,
        region.frame,
        scene.frames as usize,
        &format!("scene {scene_id}"),
    )?;
    let size = scene.frame_sizes.get(region.frame as usize).copied();
    check_box(field, region_box(region), size)
}

/// Assembles the API view of a place.
pub fn place_view(engine: &Engine, record: PlaceRecord) -> Result<Place, ApiError> {
    let store = engine.store();
    let annotations = store
        .annotations_of(record.id)?
        .into_iter()
        .map(Annotation::from)
        .collect();
    let scenes = store.scenes_of(record.id)?.len();
    let dirty = store.dirty_generation(record.id)?.is_some();
    let model = store.get_model(record.id)?.map(|m| ModelSummary {
        scenes: m.scene_ids.len(),
        templates_kept: m.kept.len(),
        kept_scene_ids: m.kept_scene_ids(),
        final_objective: m.objective.last().copied(),
        rho: m.rho,
        scene_ids: m.scene_ids,
        lambda: m.lambda,
        gamma: m.gamma,
        iterations: m.iterations,
        trained_at_ms: m.trained_at_ms,
        merged: m.merged,
        over_cap: m.over_cap,
    });
    Ok(Place {
        id: record.id,
        location: record.location,
        name: record.name,
        labels: record.labels,
        annotations,
        scenes,
        dirty,
        model,
        created_at_ms: record.created_at_ms,
        updated_at_ms: record.updated_at_ms,
    })
}

/// Create a place (optionally with annotations).
#[utoipa::path(post, path = "/v1/places", tag = "places", request_body = NewPlace,
    security(("bearer" = [])),
    responses((status = 201, body = Place), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn create_place(
    _caller: RobotRole,
    state: axum::extract::State<AppState>,
    ApiJson(body): ApiJson<NewPlace>,
) -> Result<impl IntoResponse, ApiError> {
    let max = state.settings().limits.max_text_bytes;
    check_text("name", &body.name, max, false)?;
    check_labels(&body.labels, max)?;
    if body.annotations.len() > MAX_LABELS {
        return Err(ApiError::InvalidBody(format!(
            "annotations: at most {MAX_LABELS} in one request"
        )));
    }
    body.annotations
        .iter()
        .try_for_each(|a| check_annotation(a, max))?;
    if let Some(location) = &body.location {
        check_location("location", location)?;
    }
    // A new place has no scenes yet, so only regions that name none can be valid.
    let frames_per_scene = state.settings().frames_per_scene;
    for (i, a) in body.annotations.iter().enumerate() {
        let field = format!("annotations[{i}].region");
        match &a.region {
            Some(Region {
                scene: Some(scene), ..
            }) => {
                return Err(ApiError::InvalidBody(format!(
                    "{field}.scene: a new place has no scene {scene}; annotate it after the upload"
                )))
            }
            Some(region) => check_template_region(&field, region, frames_per_scene)?,
            None => {}
        }
    }
    let place = state
        .blocking(move |engine| {
            let store = engine.store();
            let mut record = store.create_place(&body.name, &body.labels)?;
            if body.location.is_some() {
                record = store.set_place_location(record.id, body.location)?.ok_or(
                    ApiError::NotFound {
                        what: "place",
                        id: record.id,
                    },
                )?;
            }
            // Located or not, the geo filter must know the place.
            engine.note_locations_changed();
            for a in body.annotations {
                let payload = serde_json::Value::Object(a.payload);
                store.add_annotation(record.id, &a.text, payload, a.region)?;
            }
            place_view(engine, record)
        })
        .await?;
    Ok((StatusCode::CREATED, Json(place)))
}

/// Paging and search parameters of the place list.
#[derive(Deserialize, Debug, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct PlaceListParams {
    /// Page size: 1 to `limits.max_page` (default 1000); 100 if absent.
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<usize>,
    /// `next_cursor` of the previous page (a decimal id).
    #[param(pattern = "^[0-9]{1,20}$")]
    pub cursor: Option<String>,
    /// Only places whose name or one of whose labels contains this text, ignoring case (an
    /// empty `q` lists every place). Pages and cursors work as without it.
    #[param(max_length = 256)]
    pub q: Option<String>,
}

/// Longest search text of the place list.
const MAX_SEARCH_CHARS: usize = 256;

/// Whether a place matches a search text, already lower-cased.
fn place_matches(record: &PlaceRecord, needle: &str) -> bool {
    needle.is_empty()
        || record.name.to_lowercase().contains(needle)
        || record
            .labels
            .iter()
            .any(|l| l.to_lowercase().contains(needle))
}

/// List places, oldest first, optionally only those matching a search.
#[utoipa::path(get, path = "/v1/places", tag = "places", params(PlaceListParams),
    security(("bearer" = [])),
    responses((status = 200, body = PlacePage), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn list_places(
    _caller: QueryRole,
    state: axum::extract::State<AppState>,
    ApiQuery(params): ApiQuery<PlaceListParams>,
) -> Result<Json<PlacePage>, ApiError> {
    let limit = page_limit(params.limit, &state)?;
    let after = parse_cursor(params.cursor.as_deref())?;
    let needle = params.q.unwrap_or_default().trim().to_lowercase();
    if needle.chars().count() > MAX_SEARCH_CHARS {
        return Err(ApiError::BadRequest(format!(
            "q: at most {MAX_SEARCH_CHARS} characters"
        )));
    }
    let page = state
        .blocking(move |engine| {
            let (records, next) = engine
                .store()
                .list_places_where(after, limit, |record| place_matches(record, &needle))?;
            let items = records
                .into_iter()
                .map(|r| place_view(engine, r))
                .collect::<Result<_, _>>()?;
            Ok(PlacePage {
                items,
                next_cursor: next.map(|n| n.to_string()),
            })
        })
        .await?;
    Ok(Json(page))
}

/// Get one place.
#[utoipa::path(get, path = "/v1/places/{id}", tag = "places", params(("id" = u64, Path)),
    security(("bearer" = [])),
    responses((status = 200, body = Place), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn get_place(
    _caller: QueryRole,
    state: axum::extract::State<AppState>,
    ApiPath(id): ApiPath<u64>,
) -> Result<Json<Place>, ApiError> {
    let place = state
        .blocking(move |engine| {
            let record = engine
                .store()
                .get_place(id)?
                .ok_or(ApiError::NotFound { what: "place", id })?;
            place_view(engine, record)
        })
        .await?;
    Ok(Json(place))
}

/// Rename a place or replace its labels.
#[utoipa::path(patch, path = "/v1/places/{id}", tag = "places", params(("id" = u64, Path)),
    request_body = PlaceUpdate, security(("bearer" = [])),
    responses((status = 200, body = Place), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn update_place(
    _caller: RobotRole,
    state: axum::extract::State<AppState>,
    ApiPath(id): ApiPath<u64>,
    ApiJson(body): ApiJson<PlaceUpdate>,
) -> Result<Json<Place>, ApiError> {
    let max = state.settings().limits.max_text_bytes;
    if let Some(name) = &body.name {
        check_text("name", name, max, false)?;
    }
    if let Some(labels) = &body.labels {
        check_labels(labels, max)?;
    }
    if let Some(Some(location)) = &body.location {
        check_location("location", location)?;
    }
    let place = state
        .blocking(move |engine| {
            let mut record = engine
                .store()
                .update_place(id, body.name.as_deref(), body.labels.as_deref())?
                .ok_or(ApiError::NotFound { what: "place", id })?;
            if let Some(location) = body.location {
                record = engine
                    .store()
                    .set_place_location(id, location)?
                    .ok_or(ApiError::NotFound { what: "place", id })?;
                engine.note_locations_changed();
            }
            place_view(engine, record)
        })
        .await?;
    Ok(Json(place))
}

/// Delete a place with its scenes, annotations and model; it leaves the index at the next publish.
#[utoipa::path(delete, path = "/v1/places/{id}", tag = "places", params(("id" = u64, Path)),
    security(("bearer" = [])),
    responses((status = 204), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn delete_place(
    _caller: RobotRole,
    state: axum::extract::State<AppState>,
    ApiPath(id): ApiPath<u64>,
) -> Result<StatusCode, ApiError> {
    state
        .blocking(move |engine| {
            if engine.store().delete_place(id)? {
                engine.forget_place(id)?;
                Ok(StatusCode::NO_CONTENT)
            } else {
                Err(ApiError::NotFound { what: "place", id })
            }
        })
        .await
}

/// A place's annotations.
#[utoipa::path(get, path = "/v1/places/{id}/annotations", tag = "places", params(("id" = u64, Path)),
    security(("bearer" = [])),
    responses((status = 200, body = Vec<Annotation>), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn list_annotations(
    _caller: QueryRole,
    state: axum::extract::State<AppState>,
    ApiPath(id): ApiPath<u64>,
) -> Result<Json<Vec<Annotation>>, ApiError> {
    let list = state
        .blocking(move |engine| {
            let store = engine.store();
            if store.get_place(id)?.is_none() {
                return Err(ApiError::NotFound { what: "place", id });
            }
            Ok(store
                .annotations_of(id)?
                .into_iter()
                .map(Annotation::from)
                .collect())
        })
        .await?;
    Ok(Json(list))
}

/// Attach an annotation to a place.
#[utoipa::path(post, path = "/v1/places/{id}/annotations", tag = "places", params(("id" = u64, Path)),
    request_body = NewAnnotation, security(("bearer" = [])),
    responses((status = 201, body = Annotation), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn add_annotation(
    _caller: RobotRole,
    state: axum::extract::State<AppState>,
    ApiPath(id): ApiPath<u64>,
    ApiJson(body): ApiJson<NewAnnotation>,
) -> Result<impl IntoResponse, ApiError> {
    check_annotation(&body, state.settings().limits.max_text_bytes)?;
    let frames_per_scene = state.settings().frames_per_scene;
    let annotation = state
        .blocking(move |engine| {
            if engine.store().get_place(id)?.is_none() {
                return Err(ApiError::NotFound { what: "place", id });
            }
            if let Some(region) = &body.region {
                check_region(engine, id, "region", region, frames_per_scene)?;
            }
            let payload = serde_json::Value::Object(body.payload);
            Ok(engine
                .store()
                .add_annotation(id, &body.text, payload, body.region)?)
        })
        .await?;
    Ok((StatusCode::CREATED, Json(Annotation::from(annotation))))
}

/// An edit of an annotation: the fields present replace the stored ones; `"region": null`
/// removes the region.
#[derive(Deserialize, Debug, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AnnotationUpdate {
    #[schema(min_length = 1, max_length = 4096)]
    pub text: Option<String>,
    #[schema(value_type = Option<Object>)]
    pub payload: Option<serde_json::Map<String, serde_json::Value>>,
    /// A new region, or `null` to remove it; absent keeps the stored one.
    #[serde(default, deserialize_with = "present_or_null")]
    #[schema(value_type = Option<Region>)]
    pub region: Option<Option<Region>>,
}

/// Tells an absent field (`None`, by `#[serde(default)]`) from an explicit `null` (`Some(None)`).
fn present_or_null<'de, D, T>(deserializer: D) -> Result<Option<Option<T>>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: Deserialize<'de>,
{
    Option::<T>::deserialize(deserializer).map(Some)
}

/// Edit an annotation's text, payload or region.
#[utoipa::path(patch, path = "/v1/places/{id}/annotations/{annotation}", tag = "places",
    params(("id" = u64, Path), ("annotation" = u64, Path)), request_body = AnnotationUpdate,
    security(("bearer" = [])),
    responses((status = 200, body = Annotation), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn update_annotation(
    _caller: RobotRole,
    state: axum::extract::State<AppState>,
    ApiPath((id, annotation)): ApiPath<(u64, u64)>,
    ApiJson(body): ApiJson<AnnotationUpdate>,
) -> Result<Json<Annotation>, ApiError> {
    let max = state.settings().limits.max_text_bytes;
    if let Some(text) = &body.text {
        check_text("annotation text", text, max, false)?;
    }
    if let Some(payload) = &body.payload {
        check_payload(payload, max)?;
    }
    let frames_per_scene = state.settings().frames_per_scene;
    let updated = state
        .blocking(move |engine| {
            if engine.store().get_place(id)?.is_none() {
                return Err(ApiError::NotFound { what: "place", id });
            }
            if let Some(Some(region)) = &body.region {
                check_region(engine, id, "region", region, frames_per_scene)?;
            }
            let change = AnnotationChange {
                text: body.text,
                payload: body.payload.map(serde_json::Value::Object),
                region: body.region,
            };
            engine
                .store()
                .update_annotation(id, annotation, change)?
                .ok_or(ApiError::NotFound {
                    what: "annotation",
                    id: annotation,
                })
        })
        .await?;
    Ok(Json(Annotation::from(updated)))
}

/// Remove an annotation.
#[utoipa::path(delete, path = "/v1/places/{id}/annotations/{annotation}", tag = "places",
    params(("id" = u64, Path), ("annotation" = u64, Path)), security(("bearer" = [])),
    responses((status = 204), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn delete_annotation(
    _caller: RobotRole,
    state: axum::extract::State<AppState>,
    ApiPath((id, annotation)): ApiPath<(u64, u64)>,
) -> Result<StatusCode, ApiError> {
    state
        .blocking(move |engine| {
            if engine.store().delete_annotation(id, annotation)? {
                Ok(StatusCode::NO_CONTENT)
            } else {
                Err(ApiError::NotFound {
                    what: "annotation",
                    id: annotation,
                })
            }
        })
        .await
}
