//! `GET /v1/admin/jobs/events`: the jobs' progress as server-sent events, so a console watches a
//! retrain without polling the list.
//!
//! The stream reads the jobs from the store every [`POLL_EVERY`] and sends each job whose view
//! changed since the last send (all recent jobs once on connect). Reading the store rather than
//! hooking the job threads keeps the jobs layer free of any API concern, and the store already
//! holds each running job's progress; the price is up to one poll interval of delay.

use std::collections::HashMap;
use std::convert::Infallible;
use std::time::Duration;

use axum::response::sse::{Event, KeepAlive, Sse};
use futures_util::stream::{self, Stream};

use super::admin::Job;
use super::auth::AdminRole;
use super::{ApiError, AppState, Problem};

/// How often the stream looks at the jobs.
const POLL_EVERY: Duration = Duration::from_millis(250);
/// Newest jobs the stream follows.
const FOLLOWED_JOBS: usize = 50;
/// A comment line at least this often, so proxies and clients see the stream is alive.
const KEEP_ALIVE_EVERY: Duration = Duration::from_secs(15);

/// What the stream carries between polls: the JSON last sent per job id.
struct Watch {
    state: AppState,
    sent: HashMap<u64, String>,
    pending: Vec<Event>,
    first: bool,
}

/// Live job updates: each event is `event: job` with the job's JSON (as `GET
/// /v1/admin/jobs/{id}`) as `data`, sent on connect for the newest 50 jobs and again whenever
/// one's state or progress changes. The stream ends when the server shuts down.
#[utoipa::path(get, path = "/v1/admin/jobs/events", tag = "admin",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "`text/event-stream` of `job` events whose data is a Job", content_type = "text/event-stream", body = String),
        (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn job_events(
    _caller: AdminRole,
    state: axum::extract::State<AppState>,
) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let watch = Watch {
        state: state.0,
        sent: HashMap::new(),
        pending: Vec::new(),
        first: true,
    };
    let events = stream::unfold(watch, |mut watch| async move {
        loop {
            if let Some(event) = watch.pending.pop() {
                return Some((Ok(event), watch));
            }
            if !watch.state.is_ready() {
                return None;
            }
            if !watch.first {
                tokio::time::sleep(POLL_EVERY).await;
            }
            watch.first = false;
            match changed_jobs(&watch.state, &mut watch.sent).await {
                // Oldest first once reversed by `pop`.
                Ok(events) => watch.pending = events,
                Err(e) => tracing::warn!(error = %e, "job events: reading the jobs failed"),
            }
        }
    });
    Sse::new(events).keep_alive(KeepAlive::new().interval(KEEP_ALIVE_EVERY))
}

/// Events for the jobs whose view differs from the one last sent, newest first.
async fn changed_jobs(
    state: &AppState,
    sent: &mut HashMap<u64, String>,
) -> Result<Vec<Event>, ApiError> {
    let jobs = state
        .blocking(|engine| Ok(engine.store().list_jobs(None, FOLLOWED_JOBS)?.0))
        .await?;
    let mut events = Vec::new();
    for job in jobs {
        let view = Job::from(job);
        let json = serde_json::to_string(&view).map_err(|e| ApiError::Internal(e.to_string()))?;
        if sent.get(&view.id) != Some(&json) {
            events.push(Event::default().event("job").data(json.clone()));
            sent.insert(view.id, json);
        }
    }
    Ok(events)
}
