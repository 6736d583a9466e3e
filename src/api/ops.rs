//! Health, readiness, metrics and the OpenAPI document.

use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use serde_json::{json, Value};
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

use super::{ApiError, AppState, Problem};
use crate::store::Role;

/// Liveness / readiness body.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct Health {
    pub status: &'static str,
}

/// The process is alive.
#[utoipa::path(get, path = "/healthz", tag = "ops", responses((status = 200, body = Health)))]
pub async fn healthz() -> Json<Health> {
    Json(Health { status: "ok" })
}

/// The service answers queries (503 while draining for shutdown, while its database cannot be
/// reached, and, on a database several nodes share, until the node has loaded every change
/// committed before its first check).
#[utoipa::path(get, path = "/readyz", tag = "ops",
    responses((status = 200, body = Health), (status = 503, body = Problem, content_type = "application/problem+json")))]
pub async fn readyz(state: axum::extract::State<AppState>) -> Result<Json<Health>, ApiError> {
    if !state.is_ready() {
        Err(ApiError::Unavailable("shutting down".into()))
    } else if !state.engine().store().reachable() {
        Err(ApiError::Unavailable(
            "the database cannot be reached".into(),
        ))
    } else if !state.engine().follow_status().caught_up {
        Err(ApiError::Unavailable(
            "the index is catching up with the map".into(),
        ))
    } else {
        Ok(Json(Health { status: "ready" }))
    }
}

/// Prometheus metrics: request latency histograms per route, job counts, index size.
#[utoipa::path(get, path = "/metrics", tag = "ops",
    responses((status = 200, description = "Prometheus text format", content_type = "text/plain")))]
pub async fn metrics(state: axum::extract::State<AppState>) -> Result<Response, ApiError> {
    let available = state.engine().store().reachable();
    metrics::gauge!("placerec_storage_available").set(if available { 1.0 } else { 0.0 });
    // The job counts live in the database: while it is away they keep their last values (no
    // scrape waits for a connection), and the rest (the index, the request histograms) is served.
    let counts = match available {
        true => match state.blocking(|engine| Ok(engine.job_counts()?)).await {
            Ok(counts) => Some(counts),
            Err(ApiError::Unavailable(_)) => None,
            Err(other) => return Err(other),
        },
        false => None,
    };
    for (label, value) in counts.iter().flat_map(|counts| {
        [
            ("queued", counts.queued),
            ("running", counts.running),
            ("succeeded", counts.succeeded),
            ("failed", counts.failed),
            ("cancelled", counts.cancelled),
        ]
    }) {
        metrics::gauge!("placerec_jobs", "state" => label).set(value as f64);
    }
    let index = state.engine().snapshot();
    metrics::gauge!("placerec_index_templates").set(index.len() as f64);
    metrics::gauge!("placerec_index_places").set(index.places() as f64);
    metrics::gauge!("placerec_index_bytes").set(index.bytes() as f64);
    let follow = state.engine().follow_status();
    metrics::gauge!("placerec_map_version_loaded").set(follow.loaded_version as f64);
    metrics::gauge!("placerec_map_version_observed").set(follow.observed_version as f64);
    metrics::gauge!("placerec_map_follow_refreshes").set(follow.refreshes as f64);
    let body = match &state.inner.metrics {
        Some(handle) => {
            handle.run_upkeep();
            handle.render()
        }
        None => String::new(),
    };
    Ok((
        StatusCode::OK,
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        body,
    )
        .into_response())
}

/// This document.
#[utoipa::path(get, path = "/openapi.json", tag = "ops",
    responses((status = 200, description = "The OpenAPI 3.1 document", content_type = "application/json")))]
pub async fn openapi_json() -> Response {
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, "application/json")],
        openapi_document(),
    )
        .into_response()
}

struct BearerScheme;

impl Modify for BearerScheme {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(
                        "API key; roles query < robot < admin, a higher role includes the lower ones",
                    ))
                    .build(),
            ),
        );
    }
}

/// The OpenAPI description of every route.
#[derive(OpenApi)]
#[openapi(
    info(title = "placerec", description = "Long-term visual place recognition service"),
    paths(
        super::places::create_place,
        super::places::list_places,
        super::places::get_place,
        super::places::update_place,
        super::places::delete_place,
        super::places::list_annotations,
        super::places::add_annotation,
        super::places::delete_annotation,
        super::places::update_annotation,
        super::scenes::upload_scene,
        super::scenes::list_scenes,
        super::scenes::get_scene,
        super::frames::get_frame,
        super::frames::get_thumbnail,
        super::auth::whoami,
        super::query::query,
        super::admin::retrain,
        super::admin::get_settings,
        super::admin::put_settings,
        super::admin::gamma_preview,
        super::admin::calibration_curves,
        super::admin::gamma_evaluation,
        super::admin::list_jobs,
        super::job_events::job_events,
        super::admin::get_job,
        super::admin::cancel_job,
        super::admin::stats,
        super::admin::create_key,
        super::admin::list_keys,
        super::admin::revoke_key,
        healthz,
        readyz,
        metrics,
        openapi_json,
    ),
    components(schemas(super::scenes::SceneMeta)),
    modifiers(&BearerScheme)
)]
pub struct ApiDoc;

/// The role each route needs (`None`: public). The extractors in the handlers enforce it; this table
/// only documents it, and the integration tests check the document against what the server does.
pub const ROUTE_ROLES: &[(&str, &str, Option<Role>)] = &[
    ("get", "/healthz", None),
    ("get", "/readyz", None),
    ("get", "/metrics", None),
    ("get", "/openapi.json", None),
    ("get", "/v1/places", Some(Role::Query)),
    ("post", "/v1/places", Some(Role::Robot)),
    ("get", "/v1/places/{id}", Some(Role::Query)),
    ("patch", "/v1/places/{id}", Some(Role::Robot)),
    ("delete", "/v1/places/{id}", Some(Role::Robot)),
    ("get", "/v1/places/{id}/annotations", Some(Role::Query)),
    ("post", "/v1/places/{id}/annotations", Some(Role::Robot)),
    (
        "delete",
        "/v1/places/{id}/annotations/{annotation}",
        Some(Role::Robot),
    ),
    (
        "patch",
        "/v1/places/{id}/annotations/{annotation}",
        Some(Role::Robot),
    ),
    ("get", "/v1/places/{id}/scenes", Some(Role::Query)),
    ("post", "/v1/places/{id}/scenes", Some(Role::Robot)),
    ("get", "/v1/places/{id}/scenes/{scene}", Some(Role::Query)),
    (
        "get",
        "/v1/places/{id}/scenes/{scene}/frames/{frame}",
        Some(Role::Query),
    ),
    (
        "get",
        "/v1/places/{id}/scenes/{scene}/frames/{frame}/thumbnail",
        Some(Role::Query),
    ),
    ("get", "/v1/whoami", Some(Role::Query)),
    ("post", "/v1/query", Some(Role::Query)),
    ("post", "/v1/admin/retrain", Some(Role::Admin)),
    ("get", "/v1/admin/settings", Some(Role::Admin)),
    ("put", "/v1/admin/settings", Some(Role::Admin)),
    ("get", "/v1/admin/gamma-preview", Some(Role::Admin)),
    ("get", "/v1/admin/calibration", Some(Role::Admin)),
    ("get", "/v1/admin/gamma-evaluation", Some(Role::Admin)),
    ("get", "/v1/admin/jobs", Some(Role::Admin)),
    ("get", "/v1/admin/jobs/events", Some(Role::Admin)),
    ("get", "/v1/admin/jobs/{id}", Some(Role::Admin)),
    ("post", "/v1/admin/jobs/{id}/cancel", Some(Role::Admin)),
    ("get", "/v1/admin/stats", Some(Role::Admin)),
    ("get", "/v1/admin/keys", Some(Role::Admin)),
    ("post", "/v1/admin/keys", Some(Role::Admin)),
    ("delete", "/v1/admin/keys/{id}", Some(Role::Admin)),
];

/// Constraints the derive macros cannot state, set at a JSON pointer: (pointer, key, value).
fn schema_constraints() -> Vec<(&'static str, &'static str, Value)> {
    let label = json!({"type": "string", "minLength": 1, "maxLength": 4096});
    vec![
        (
            "/components/schemas/NewPlace/properties/labels",
            "items",
            label.clone(),
        ),
        (
            "/components/schemas/PlaceUpdate/properties/labels",
            "items",
            label,
        ),
        (
            "/components/schemas/RetrainRequest/properties/places",
            "uniqueItems",
            json!(true),
        ),
        // The upload form: `meta` is a JSON part described by SceneMeta, each `frame` part an image.
        (
            "/components/schemas/SceneUploadForm/properties",
            "meta",
            json!({"$ref": "#/components/schemas/SceneMeta"}),
        ),
        (
            "/components/schemas/SceneUploadForm/properties",
            "frame",
            json!({
                "type": "array",
                "minItems": 1,
                "items": {"type": "string", "contentMediaType": "image/jpeg"},
                "description": "One part per frame (JPEG or PNG), named `frame`, in sequence order; \
                    at most `limits.frames_per_upload`."
            }),
        ),
        (
            "/paths/~1v1~1places~1{id}~1scenes/post/requestBody/content/multipart~1form-data",
            "encoding",
            json!({
                "meta": {"contentType": "application/json"},
                "frame": {"contentType": "image/jpeg, image/png"}
            }),
        ),
        (
            "/components/schemas/QueryForm/properties",
            "frame",
            json!({
                "type": "array",
                "minItems": 1,
                "items": {"type": "string", "contentMediaType": "image/jpeg"},
                "description": "1 to `limits.frames_per_query` parts named `frame`, in sequence order."
            }),
        ),
        (
            "/paths/~1v1~1query/post/requestBody/content/multipart~1form-data",
            "encoding",
            json!({"frame": {"contentType": "image/jpeg, image/png"}}),
        ),
        // Frames served back are image bytes, not JSON arrays of bytes.
        (
            "/paths/~1v1~1places~1{id}~1scenes~1{scene}~1frames~1{frame}/get/responses/200/content/image~1jpeg",
            "schema",
            json!({"type": "string", "contentMediaType": "image/jpeg"}),
        ),
        (
            "/paths/~1v1~1places~1{id}~1scenes~1{scene}~1frames~1{frame}/get/responses/200/content/image~1png",
            "schema",
            json!({"type": "string", "contentMediaType": "image/png"}),
        ),
        (
            "/paths/~1v1~1places~1{id}~1scenes~1{scene}~1frames~1{frame}~1thumbnail/get/responses/200/content/image~1jpeg",
            "schema",
            json!({"type": "string", "contentMediaType": "image/jpeg"}),
        ),
    ]
}

/// Adds to the generated document what the derive macros cannot say: the role of every route (as
/// `x-required-role` and in its description), the constraints above, and the problem body of the 5xx
/// answers any route can give (overload, shutdown, internal errors).
pub fn finish_document(doc: &mut Value) -> Result<(), String> {
    for &(method, path, role) in ROUTE_ROLES {
        let pointer = format!("/paths/{}/{method}", path.replace('/', "~1"));
        let operation = doc
            .pointer_mut(&pointer)
            .and_then(Value::as_object_mut)
            .ok_or_else(|| format!("no operation {method} {path} in the document"))?;
        let (name, sentence) = match role {
            None => ("public".to_string(), "Needs no API key.".to_string()),
            Some(role) => (
                role.to_string(),
                format!("Needs an API key of the `{role}` role or higher (query < robot < admin)."),
            ),
        };
        operation.insert("x-required-role".into(), json!(name));
        let description = match operation.get("description").and_then(Value::as_str) {
            Some(text) if !text.is_empty() => format!("{text}\n\n{sentence}"),
            _ => sentence,
        };
        operation.insert("description".into(), json!(description));
        if path != "/healthz" {
            if let Some(responses) = operation
                .get_mut("responses")
                .and_then(Value::as_object_mut)
            {
                responses.entry("5XX").or_insert_with(|| {
                    json!({
                        "description": "Overloaded, shutting down or an internal error",
                        "content": {"application/problem+json": {
                            "schema": {"$ref": "#/components/schemas/Problem"}}}
                    })
                });
            }
        }
    }
    for (pointer, key, value) in schema_constraints() {
        doc.pointer_mut(pointer)
            .and_then(Value::as_object_mut)
            .ok_or_else(|| format!("no {pointer} in the document"))?
            .insert(key.to_string(), value);
    }
    Ok(())
}

/// The OpenAPI document as pretty JSON (what `/openapi.json` serves and `openapi/openapi.json` holds).
pub fn openapi_document() -> String {
    let finished = serde_json::to_value(ApiDoc::openapi())
        .map_err(|e| e.to_string())
        .and_then(|mut doc| finish_document(&mut doc).map(|()| doc))
        .and_then(|doc| serde_json::to_string_pretty(&doc).map_err(|e| e.to_string()));
    let mut text = finished.unwrap_or_else(|e| json!({"error": e}).to_string());
    text.push('\n');
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_documented_operation_names_its_role_and_every_constraint_lands() -> Result<(), String>
    {
        let mut doc = serde_json::to_value(ApiDoc::openapi()).map_err(|e| e.to_string())?;
        finish_document(&mut doc)?;
        let paths = doc["paths"].as_object().ok_or("paths")?;
        let mut operations = 0;
        for (path, item) in paths {
            for (method, operation) in item.as_object().ok_or("path item")? {
                operations += 1;
                assert!(
                    operation["x-required-role"].is_string(),
                    "{method} {path} has no x-required-role"
                );
            }
        }
        assert_eq!(operations, ROUTE_ROLES.len());
        assert_eq!(
            doc.pointer("/components/schemas/SceneUploadForm/properties/meta/$ref"),
            Some(&json!("#/components/schemas/SceneMeta"))
        );
        assert!(doc.pointer("/components/schemas/SceneMeta").is_some());
        Ok(())
    }
}
