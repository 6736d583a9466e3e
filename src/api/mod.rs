//! The HTTP API (axum 0.8): routes under `/v1`, problem+json errors, bearer-key roles, metrics and the
//! OpenAPI 3.1 document. The API talks to [`crate::jobs::Engine`] and the store's methods only; it knows
//! nothing of sled keys.
//!
//! Route roles: `GET /healthz`, `/readyz`, `/metrics`, `/openapi.json` and the console's page and assets
//! (`/`, `/console/*`; the page signs in with a key and calls the routes below) are public; reading places and
//! querying need `query`; writing places, annotations and scenes need `robot`; `/v1/admin/*` needs `admin`.

pub mod admin;
pub mod auth;
pub mod checks;
pub mod conn;
pub mod console;
pub mod error;
pub mod frames;
pub mod job_events;
pub mod ops;
pub mod places;
pub mod query;
pub mod scenes;
pub mod server;
/// The settings live below the API (the jobs and `placerec eval` read them too); re-exported
/// here for the routes and older imports.
pub use crate::settings;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{DefaultBodyLimit, FromRequest, FromRequestParts, MatchedPath, Request};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use metrics_exporter_prometheus::PrometheusHandle;
use tokio::sync::Semaphore;

use crate::jobs::Engine;
pub use error::{ApiError, Problem};
use settings::Settings;

/// Shared state of every handler.
#[derive(Clone)]
pub struct AppState {
    inner: Arc<StateInner>,
}

struct StateInner {
    engine: Arc<Engine>,
    settings: Settings,
    metrics: Option<PrometheusHandle>,
    /// Queries admitted (computing or waiting); beyond it the server sheds load with 503.
    query_admission: Arc<Semaphore>,
    /// Queries computing at once.
    query_compute: Arc<Semaphore>,
    /// Uploads decoding at once.
    upload_compute: Arc<Semaphore>,
    ready: AtomicBool,
}

impl AppState {
    /// State over a started engine.
    pub fn new(engine: Arc<Engine>, settings: Settings, metrics: Option<PrometheusHandle>) -> Self {
        let compute = settings.limits.query_concurrency.max(1);
        let admitted = compute + settings.limits.query_queue;
        Self {
            inner: Arc::new(StateInner {
                engine,
                metrics,
                query_admission: Arc::new(Semaphore::new(admitted)),
                query_compute: Arc::new(Semaphore::new(compute)),
                upload_compute: Arc::new(Semaphore::new(settings.limits.upload_concurrency.max(1))),
                ready: AtomicBool::new(true),
                settings,
            }),
        }
    }

    pub fn engine(&self) -> &Arc<Engine> {
        &self.inner.engine
    }

    pub fn settings(&self) -> &Settings {
        &self.inner.settings
    }

    /// Marks the server as draining (readiness turns 503).
    pub fn set_ready(&self, ready: bool) {
        self.inner.ready.store(ready, Ordering::SeqCst);
    }

    pub fn is_ready(&self) -> bool {
        self.inner.ready.load(Ordering::SeqCst)
    }

    /// Runs blocking store or CPU work off the async threads.
    pub async fn blocking<T, F>(&self, f: F) -> Result<T, ApiError>
    where
        F: FnOnce(&Engine) -> Result<T, ApiError> + Send + 'static,
        T: Send + 'static,
    {
        let engine = Arc::clone(&self.inner.engine);
        tokio::task::spawn_blocking(move || f(&engine)).await?
    }
}

/// `axum::Json` with problem+json rejections.
#[derive(FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
pub struct ApiJson<T>(pub T);

/// `axum::extract::Path` with problem+json rejections.
#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
pub struct ApiPath<T>(pub T);

/// `axum::extract::Query` with problem+json rejections.
#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(ApiError))]
pub struct ApiQuery<T>(pub T);

/// Parses a list cursor (the decimal id of the last item of the previous page).
pub fn parse_cursor(cursor: Option<&str>) -> Result<Option<u64>, ApiError> {
    cursor
        .map(|c| {
            c.parse::<u64>()
                .map_err(|_| ApiError::BadRequest(format!("malformed cursor {c:?}")))
        })
        .transpose()
}

/// Checks a page size.
pub fn page_limit(limit: Option<usize>, state: &AppState) -> Result<usize, ApiError> {
    let max = state.settings().limits.max_page;
    match limit {
        None => Ok(max.min(100)),
        Some(0) => Err(ApiError::BadRequest("limit must be at least 1".into())),
        Some(l) if l > max => Err(ApiError::BadRequest(format!("limit must be at most {max}"))),
        Some(l) => Ok(l),
    }
}

async fn track_metrics(request: Request, next: Next) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |p| p.as_str().to_string());
    let method = request.method().to_string();
    let started = std::time::Instant::now();
    let response = next.run(request).await;
    let status = response.status().as_u16().to_string();
    metrics::histogram!(
        "placerec_http_request_duration_seconds",
        "route" => route.clone(),
        "method" => method.clone(),
    )
    .record(started.elapsed().as_secs_f64());
    metrics::counter!(
        "placerec_http_requests_total",
        "route" => route,
        "method" => method,
        "status" => status,
    )
    .increment(1);
    response
}

/// Answers 413 at once to a request whose `Content-Length` already exceeds the route's body limit.
/// `DefaultBodyLimit` alone only notices once that many bytes have arrived, so a client declaring
/// a huge body and sending none would hold a query or upload slot until the request deadline.
async fn reject_declared_oversize(
    axum::extract::State(limit): axum::extract::State<usize>,
    request: Request,
    next: Next,
) -> Response {
    let declared = request
        .headers()
        .get(axum::http::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let limit_bytes = u64::try_from(limit).unwrap_or(u64::MAX);
    match declared {
        Some(length) if length > limit_bytes => {
            // A client that writes its whole body before reading (most HTTP clients) would meet a
            // closed socket instead of this answer; so a body of a plausible size is read and thrown
            // away after the answer is sent, for a bounded time, before the connection closes.
            if length <= limit_bytes.saturating_mul(LINGER_BODY_FACTOR) {
                let body = request.into_body();
                tokio::spawn(async move {
                    let _ = tokio::time::timeout(LINGER_FOR, discard_body(body, length)).await;
                });
            }
            ApiError::PayloadTooLarge(format!(
                "a request body of {length} bytes exceeds the limit of {limit} bytes"
            ))
            .into_response()
        }
        _ => next.run(request).await,
    }
}

/// A refused body up to this many times the limit is drained (longer ones close at once).
const LINGER_BODY_FACTOR: u64 = 4;
/// Longest time spent draining a refused body.
const LINGER_FOR: Duration = Duration::from_secs(5);

/// Reads and drops up to `max` bytes of a body.
async fn discard_body(mut body: axum::body::Body, max: u64) {
    use axum::body::HttpBody;
    let mut seen = 0u64;
    while seen < max {
        let frame = std::future::poll_fn(|cx| std::pin::Pin::new(&mut body).poll_frame(cx)).await;
        match frame {
            Some(Ok(frame)) => {
                seen += frame.data_ref().map_or(0, |d| d.len() as u64);
            }
            _ => break,
        }
    }
}

async fn no_route(uri: axum::http::Uri) -> ApiError {
    ApiError::NoRoute(uri.path().to_string())
}

async fn method_not_allowed() -> ApiError {
    ApiError::MethodNotAllowed
}

/// Every route and its handler (the middleware stack is added by [`server::app`]).
pub fn routes(state: AppState) -> Router {
    let json_limit = state.settings().limits.json_bytes;
    let body_limit = state.settings().limits.body_bytes;
    let json_routes = Router::new()
        .route(
            "/v1/places",
            get(places::list_places).post(places::create_place),
        )
        .route(
            "/v1/places/{id}",
            get(places::get_place)
                .patch(places::update_place)
                .delete(places::delete_place),
        )
        .route(
            "/v1/places/{id}/annotations",
            get(places::list_annotations).post(places::add_annotation),
        )
        .route(
            "/v1/places/{id}/annotations/{annotation}",
            axum::routing::delete(places::delete_annotation).patch(places::update_annotation),
        )
        .route("/v1/places/{id}/scenes/{scene}", get(scenes::get_scene))
        .route(
            "/v1/places/{id}/scenes/{scene}/frames/{frame}",
            get(frames::get_frame),
        )
        .route(
            "/v1/places/{id}/scenes/{scene}/frames/{frame}/thumbnail",
            get(frames::get_thumbnail),
        )
        .route("/v1/whoami", get(auth::whoami))
        .route("/v1/admin/retrain", post(admin::retrain))
        .route(
            "/v1/admin/settings",
            get(admin::get_settings).put(admin::put_settings),
        )
        .route("/v1/admin/gamma-preview", get(admin::gamma_preview))
        .route("/v1/admin/calibration", get(admin::calibration_curves))
        .route("/v1/admin/gamma-evaluation", get(admin::gamma_evaluation))
        .route("/v1/admin/jobs", get(admin::list_jobs))
        .route("/v1/admin/jobs/events", get(job_events::job_events))
        .route("/v1/admin/jobs/{id}", get(admin::get_job))
        .route("/v1/admin/jobs/{id}/cancel", post(admin::cancel_job))
        .route("/v1/admin/stats", get(admin::stats))
        .route(
            "/v1/admin/keys",
            get(admin::list_keys).post(admin::create_key),
        )
        .route(
            "/v1/admin/keys/{id}",
            axum::routing::delete(admin::revoke_key),
        )
        .route("/healthz", get(ops::healthz))
        .route("/readyz", get(ops::readyz))
        .route("/metrics", get(ops::metrics))
        .route("/openapi.json", get(ops::openapi_json))
        .route("/", get(console::index))
        .route("/console/{file}", get(console::asset))
        .layer(DefaultBodyLimit::max(json_limit))
        .layer(axum::middleware::from_fn_with_state(
            json_limit,
            reject_declared_oversize,
        ));
    let image_routes = Router::new()
        .route(
            "/v1/places/{id}/scenes",
            get(scenes::list_scenes).post(scenes::upload_scene),
        )
        .route("/v1/query", post(query::query))
        .layer(DefaultBodyLimit::max(body_limit))
        .layer(axum::middleware::from_fn_with_state(
            body_limit,
            reject_declared_oversize,
        ));
    json_routes
        .merge(image_routes)
        .route_layer(axum::middleware::from_fn(track_metrics))
        .fallback(no_route)
        .method_not_allowed_fallback(method_not_allowed)
        .with_state(state)
}

/// Maps a failed timeout/overload layer to a problem response.
pub async fn handle_layer_error(err: tower::BoxError) -> Response {
    if err.is::<tower::timeout::error::Elapsed>() {
        ApiError::Timeout.into_response()
    } else {
        ApiError::Internal(err.to_string()).into_response()
    }
}

/// The request deadline.
pub fn request_timeout(settings: &Settings) -> Duration {
    Duration::from_millis(settings.limits.request_timeout_ms)
}
