//! Assembling and running the server: store + engine + router + middleware, bound to a listener, with
//! graceful shutdown (stop accepting, finish in-flight requests, stop the job threads, flush). The
//! accept loop and its connection limits are in [`super::conn`].

use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};

use axum::error_handling::HandleErrorLayer;
use axum::http::{Request, Response};
use axum::response::IntoResponse;
use axum::Router;
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};
use tower::ServiceBuilder;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::TraceLayer;

use super::conn::{self, ConnLimits};
use super::settings::{Settings, StorageBackend};
use super::{handle_layer_error, request_timeout, routes, ApiError, AppState};
use crate::jobs::{Engine, EngineConfig, EngineError, RuntimeSettings};
use crate::store::{Store, StoreError};

/// Errors starting or stopping the server.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error("cannot open the database in {dir}: {source}")]
    Store { dir: String, source: StoreError },
    #[error(transparent)]
    Engine(#[from] EngineError),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("server: {0}")]
    Io(#[from] std::io::Error),
    #[error("startup task failed: {0}")]
    Join(#[from] tokio::task::JoinError),
}

/// The process-wide Prometheus recorder (installed once; later calls share it).
pub fn metrics_handle() -> Option<PrometheusHandle> {
    static HANDLE: OnceLock<Option<PrometheusHandle>> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let builder = PrometheusBuilder::new().set_buckets_for_metric(
                Matcher::Suffix("seconds".to_string()),
                &[
                    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.015, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0,
                    2.5, 5.0, 10.0,
                ],
            );
            match builder.and_then(PrometheusBuilder::install_recorder) {
                Ok(handle) => Some(handle),
                Err(e) => {
                    tracing::warn!(error = %e, "metrics recorder not installed");
                    None
                }
            }
        })
        .clone()
}

/// Engine configuration and initial runtime settings from the service settings.
pub fn engine_config(settings: &Settings) -> (EngineConfig, RuntimeSettings) {
    settings.engine_config()
}

/// Opens the store (sled in `settings.data_dir`, or PostgreSQL) and the engine over it (blocking;
/// threads not started).
pub fn open_engine(settings: &Settings) -> Result<Arc<Engine>, ServerError> {
    let store = open_store(settings)?;
    let (config, runtime) = engine_config(settings);
    Ok(Engine::open_with_compact(
        Arc::new(store),
        config,
        runtime,
        settings.index.compact_policy(),
    )?)
}

/// Opens the store that `settings.storage` names.
pub fn open_store(settings: &Settings) -> Result<Store, ServerError> {
    match settings.storage.backend {
        StorageBackend::Sled => {
            std::fs::create_dir_all(&settings.data_dir)?;
            Store::open(&settings.data_dir).map_err(|source| ServerError::Store {
                dir: settings.data_dir.display().to_string(),
                source,
            })
        }
        StorageBackend::Postgres => {
            Store::open_postgres(&settings.storage.postgres()).map_err(|source| {
                ServerError::Store {
                    dir: "PostgreSQL (storage.postgres_url)".into(),
                    source,
                }
            })
        }
    }
}

fn panic_response(_: Box<dyn std::any::Any + Send + 'static>) -> Response<axum::body::Body> {
    ApiError::Internal("a handler panicked".into()).into_response()
}

/// The router with its middleware: request ids, tracing (method, path, status, latency, request id; no
/// headers, so keys never reach the logs), panic catching and the request deadline.
pub fn app(state: AppState) -> Router {
    let timeout = request_timeout(state.settings());
    let make_span = |request: &Request<axum::body::Body>| {
        let request_id = request
            .headers()
            .get("x-request-id")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("-");
        tracing::info_span!(
            "request",
            method = %request.method(),
            path = %request.uri().path(),
            request_id = %request_id,
        )
    };
    routes(state).layer(
        ServiceBuilder::new()
            .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
            .layer(
                TraceLayer::new_for_http()
                    .make_span_with(make_span)
                    .on_response(
                        tower_http::trace::DefaultOnResponse::new().level(tracing::Level::INFO),
                    ),
            )
            .layer(PropagateRequestIdLayer::x_request_id())
            .layer(CatchPanicLayer::custom(panic_response))
            .layer(HandleErrorLayer::new(handle_layer_error))
            .timeout(timeout),
    )
}

/// A running server.
pub struct Server {
    addr: SocketAddr,
    state: AppState,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl Server {
    /// Opens the data directory, starts the job threads and serves on `settings.listen` (port 0 picks a
    /// free port; see [`Server::addr`]).
    pub async fn start(settings: Settings) -> Result<Server, ServerError> {
        let opened = settings.clone();
        let engine = tokio::task::spawn_blocking(move || open_engine(&opened)).await??;
        Self::start_with(engine, settings).await
    }

    /// Serves an already opened engine.
    pub async fn start_with(
        engine: Arc<Engine>,
        settings: Settings,
    ) -> Result<Server, ServerError> {
        engine.start()?;
        let listener = tokio::net::TcpListener::bind(settings.listen)
            .await
            .map_err(|source| ServerError::Bind {
                addr: settings.listen,
                source,
            })?;
        let addr = listener.local_addr()?;
        let state = AppState::new(engine, settings, metrics_handle());
        let router = app(state.clone());
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let limits = ConnLimits::from_settings(state.settings());
        let task = tokio::spawn(async move {
            conn::serve(listener, router, limits, async move {
                let _ = stopped.await;
            })
            .await;
            Ok(())
        });
        tracing::info!(%addr, "listening");
        Ok(Server {
            addr,
            state,
            stop: Some(stop),
            task,
        })
    }

    /// The bound address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The engine (for tests and the demo).
    pub fn engine(&self) -> &Arc<Engine> {
        self.state.engine()
    }

    /// Stops accepting, waits for in-flight requests, stops the job threads and flushes the database.
    pub async fn shutdown(mut self) -> Result<(), ServerError> {
        self.state.set_ready(false);
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        let served = (&mut self.task).await;
        let engine = Arc::clone(self.state.engine());
        tokio::task::spawn_blocking(move || engine.shutdown()).await?;
        served??;
        tracing::info!("stopped");
        Ok(())
    }

    /// Serves until SIGINT or SIGTERM, then shuts down gracefully.
    pub async fn run_until_signal(self) -> Result<(), ServerError> {
        shutdown_signal().await;
        tracing::info!("shutdown signal received; draining");
        self.shutdown().await
    }
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {},
        () = terminate => {},
    }
}
