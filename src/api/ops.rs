//! Health, readiness, metrics and the OpenAPI document.

use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

use super::{ApiError, AppState, Problem};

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

/// The service answers queries (503 while draining for shutdown).
#[utoipa::path(get, path = "/readyz", tag = "ops",
    responses((status = 200, body = Health), (status = 503, body = Problem, content_type = "application/problem+json")))]
pub async fn readyz(state: axum::extract::State<AppState>) -> Result<Json<Health>, ApiError> {
    if state.is_ready() {
        Ok(Json(Health { status: "ready" }))
    } else {
        Err(ApiError::Unavailable("shutting down".into()))
    }
}

/// Prometheus metrics: request latency histograms per route, job counts, index size.
#[utoipa::path(get, path = "/metrics", tag = "ops",
    responses((status = 200, description = "Prometheus text format", content_type = "text/plain")))]
pub async fn metrics(state: axum::extract::State<AppState>) -> Result<Response, ApiError> {
    let counts = state.blocking(|engine| Ok(engine.job_counts()?)).await?;
    for (label, value) in [
        ("queued", counts.queued),
        ("running", counts.running),
        ("succeeded", counts.succeeded),
        ("failed", counts.failed),
        ("cancelled", counts.cancelled),
    ] {
        metrics::gauge!("placerec_jobs", "state" => label).set(value as f64);
    }
    let index = state.engine().snapshot();
    metrics::gauge!("placerec_index_templates").set(index.len() as f64);
    metrics::gauge!("placerec_index_places").set(index.places() as f64);
    metrics::gauge!("placerec_index_bytes").set(index.bytes() as f64);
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
        super::scenes::upload_scene,
        super::scenes::list_scenes,
        super::scenes::get_scene,
        super::query::query,
        super::admin::retrain,
        super::admin::get_settings,
        super::admin::put_settings,
        super::admin::list_jobs,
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
    modifiers(&BearerScheme)
)]
pub struct ApiDoc;

/// The OpenAPI document as pretty JSON (what `/openapi.json` serves and `openapi/openapi.json` holds).
pub fn openapi_document() -> String {
    let mut text = ApiDoc::openapi()
        .to_pretty_json()
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    text.push('\n');
    text
}
