//! Admin routes: retraining, runtime settings, jobs, stats and API keys.

use axum::http::StatusCode;
use axum::response::IntoResponse;
use axum::Json;
use serde::{Deserialize, Serialize};

use super::auth::AdminRole;
use super::places::PageParams;
use super::{page_limit, parse_cursor, ApiError, ApiJson, ApiPath, ApiQuery, AppState, Problem};
use crate::jobs::fusion::{FusionInUse, FusionSettings};
use crate::jobs::panorama::{FompInUse, FompSettings};
use crate::jobs::rerank::mode_byte;
use crate::jobs::{Engine, FollowStatus, JobCounts, RuntimeSettings};
use crate::recognize::geo::GeoParams;
use crate::recognize::rerank::RerankMode;
use crate::recognize::verification::VerifyMode;
use crate::recognize::Acceptance;
use crate::store::{
    FeatureProgress, JobKind, JobRecord, JobState, PlaceFailure, RerankProgress, Role, StoreStats,
};

/// A retraining request.
#[derive(Deserialize, Debug, Default, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RetrainRequest {
    /// Places to retrain (all places if absent): each listed once, and each must exist.
    #[serde(default)]
    #[schema(min_items = 1)]
    pub places: Option<Vec<u64>>,
    /// Lambda for this job only (the runtime setting if absent).
    #[serde(default)]
    pub lambda: Option<f64>,
}

/// A job as returned.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct Job {
    pub id: u64,
    pub kind: JobKind,
    pub state: JobState,
    pub places: Vec<u64>,
    pub progress: Progress,
    pub failures: Vec<PlaceFailure>,
    pub lambda: Option<f64>,
    pub created_at_ms: i64,
    pub started_at_ms: Option<i64>,
    pub finished_at_ms: Option<i64>,
    /// Wall time from start to finish (or to now while running).
    pub duration_ms: Option<i64>,
    pub error: Option<String>,
    pub cancel_requested: bool,
    pub resumed: u32,
    /// The re-rank phase (after every place is trained, when `rerank` is set): the second stage's
    /// models fitted so far.
    pub rerank: Option<RerankProgress>,
    /// The feature phase (after every place is trained, while `verify` is on): local features of
    /// the kept templates for geometric verification.
    pub features: Option<FeatureProgress>,
}

/// Places done out of total.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct Progress {
    pub done: usize,
    pub total: usize,
}

impl From<JobRecord> for Job {
    fn from(j: JobRecord) -> Self {
        let duration_ms = j.started_at_ms.map(|start| {
            j.finished_at_ms
                .unwrap_or_else(crate::store::now_ms)
                .saturating_sub(start)
        });
        Self {
            id: j.id,
            kind: j.kind,
            state: j.state,
            progress: Progress {
                done: j.done_places.len(),
                total: j.places.len(),
            },
            places: j.places,
            failures: j.failures,
            lambda: j.lambda,
            created_at_ms: j.created_at_ms,
            started_at_ms: j.started_at_ms,
            finished_at_ms: j.finished_at_ms,
            duration_ms,
            error: j.error,
            cancel_requested: j.cancel_requested,
            resumed: j.resumed,
            rerank: j.rerank,
            features: j.features,
        }
    }
}

/// A page of jobs, newest first.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct JobPage {
    pub items: Vec<Job>,
    pub next_cursor: Option<String>,
}

/// A change of runtime settings (absent fields stay).
#[derive(Deserialize, Debug, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SettingsUpdate {
    pub gamma: Option<f64>,
    pub lambda: Option<f64>,
    pub threshold: Option<f32>,
    pub margin: Option<f32>,
    pub acceptance: Option<Acceptance>,
    pub target_precision: Option<f64>,
    /// The second stage: `none`, `halge` or `hierarchical`. A mode other than `none` queues a
    /// retrain of every place (`rerank_job`), whose re-rank phase fits the mode's models; queries
    /// use them once it has.
    pub rerank: Option<RerankMode>,
    /// Places the second stage re-scores, 1 to 50.
    pub rerank_shortlist: Option<usize>,
    /// Geometric verification of the shortlist: `off`, `rerank` or `accept-only-verified`.
    /// Turning it on queues a retrain of every place (`verify_job`), which extracts the kept
    /// templates' local features; a place is verified once its templates have them.
    pub verify: Option<VerifyMode>,
    /// Places verified, best first, 1 to 20.
    pub verify_top_n: Option<usize>,
    /// What a query's position does: replaces the whole setting (`mode` off, prior or filter;
    /// `filter_k`, `prior_temperature`; absent fields take their defaults).
    pub geo: Option<GeoParams>,
    /// Modality fusion: `mode` off (default), learned (SRAL at every retrain) or pinned (these
    /// `weights`, one per `descriptor.kinds` modality, >= 0, summing to 1). Replaces the whole
    /// fusion setting; checked before anything is changed.
    pub fusion: Option<FusionSettings>,
    /// FOMP's view and modality weights for the panorama index: `mode` learned (default; FOMP at
    /// every retrain), uniform, or pinned (these `views` and `modalities`, >= 0, normalised).
    /// Pinning takes effect at once; `{"mode": "learned"}` resets to what the last retrain
    /// learned. Checked before anything is changed (422 naming `fomp`).
    pub fomp: Option<FompSettings>,
}

/// FOMP's weights: what is set and what the panorama index ranks with.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct FompView {
    pub settings: FompSettings,
    pub in_use: FompInUse,
}

impl FompView {
    fn of(engine: &Engine) -> Self {
        let (settings, in_use) = engine.fomp();
        FompView { settings, in_use }
    }
}

/// The panorama index (FOMP) and what it costs.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct PanoramaStats {
    /// Places with a panorama template.
    pub places: usize,
    pub templates: usize,
    /// View blocks (int8, one scale per block) and first-stage summaries (f32).
    pub bytes: usize,
    pub bytes_per_place: usize,
    pub fomp: FompView,
}

/// The modality fusion: what is set and what the map is fused with.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct FusionView {
    pub settings: FusionSettings,
    pub in_use: FusionInUse,
}

impl FusionView {
    fn of(engine: &Engine) -> Self {
        let (settings, in_use) = engine.fusion();
        FusionView { settings, in_use }
    }
}

/// The runtime settings and the modality fusion.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct SettingsView {
    #[serde(flatten)]
    pub runtime: RuntimeSettings,
    pub fusion: FusionView,
    pub fomp: FompView,
}

/// The runtime settings after a change.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct SettingsChanged {
    pub settings: RuntimeSettings,
    pub fusion: FusionView,
    pub fomp: FompView,
    /// Places whose kept templates changed (a gamma change re-selects from stored W; no solve).
    pub reselected_places: usize,
    /// A lambda change takes effect at the next training, and a re-ranked place whose templates a
    /// gamma change re-selected is answered by the first stage until then; retrain to apply both now.
    pub retrain_needed: bool,
    /// The retrain queued by a change of `rerank`.
    pub rerank_job: Option<u64>,
    /// The retrain queued when `verify` was turned on (the same job as `rerank_job` when both
    /// changed).
    pub verify_job: Option<u64>,
}

/// Service statistics.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct Stats {
    pub store: StoreStats,
    /// Templates in the live index.
    pub templates_kept: usize,
    /// Scenes of trained places (what all-templates matching would hold).
    pub templates_total: usize,
    pub index_places: usize,
    pub index_bytes: usize,
    pub frame_len: usize,
    pub frames_per_scene: usize,
    /// How this map's frames are pre-normalised before they are described (`none` or `clahe`):
    /// fixed for a database by its first scenes, whatever `descriptor.prenormalise` says later.
    pub prenormalise: String,
    /// The modality fusion the live index answers with.
    pub fusion: FusionView,
    pub jobs: JobCounts,
    /// Hub correction's k in the live index (0: off).
    pub hub_k: usize,
    /// The map's calibration, one entry per query length it was fitted for (absent before the
    /// first training).
    pub calibration: Vec<CalibrationStats>,
    /// The second stage's memory, one entry per `rerank` mode.
    pub rerank: Vec<RerankStats>,
    /// The panorama index and its learned view (w_A) and modality (w_M) weights.
    pub panorama: PanoramaStats,
    /// This node, and how far its index follows the map other nodes change (PostgreSQL).
    pub follow: FollowStatus,
}

/// What one re-rank mode's models cost.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct RerankStats {
    /// `none`, `halge` or `hierarchical`.
    pub mode: RerankMode,
    /// Whether it is the `rerank` setting.
    pub selected: bool,
    /// Places with a model: in the live index for the mode it carries, else stored.
    pub places: usize,
    pub bytes: usize,
    pub bytes_per_place: usize,
    /// `memory` (the models the live index holds: their numbers, template ids and the map-wide
    /// mean or classifier) or `stored` (their size in the database, for a mode not loaded).
    pub measured: String,
}

/// One calibration of the map, and the acceptance it gives at the current target precision.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct CalibrationStats {
    /// Query frames the leave-one-out samples had.
    pub frames: usize,
    pub samples: usize,
    /// Samples answered with the right place.
    pub correct: usize,
    /// Whether the samples were scored by the two-stage search.
    pub two_stage: bool,
    /// `calibrated`, or `fallback` (too few samples: threshold and margin decide).
    pub status: String,
    /// Why the map fell back, when it did.
    pub fallback: Option<String>,
    /// The confidence an answer needs at the current `target_precision` (derived threshold).
    pub min_confidence: Option<f32>,
    /// Precision and recall of the samples at that threshold.
    pub expected_precision: Option<f64>,
    pub expected_recall: Option<f64>,
    /// How far the map's own conditions disagree on what a lead share is worth: each held-out
    /// condition's samples scored by the curve fitted without them, as expected calibration
    /// error; the mean and the worst over the conditions judged (absent with fewer than two
    /// conditions of 20 samples). A warning, not a forecast: the confidence on a condition the
    /// map has never seen can be off by as much, in either direction (docs/eval, "The map's
    /// own transfer check").
    pub transfer_ece_mean: Option<f64>,
    pub transfer_ece_worst: Option<f64>,
    /// Held-out conditions the transfer check judged.
    pub transfer_conditions: usize,
}

/// A new API key request.
#[derive(Deserialize, Debug, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewKey {
    pub role: Role,
    /// At most `limits.max_text_bytes` (default 4096) bytes.
    #[serde(default)]
    #[schema(max_length = 4096)]
    pub label: String,
}

/// A key record (never the key itself, except once at creation).
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct KeyInfo {
    pub id: u64,
    pub role: Role,
    pub label: String,
    pub created_at_ms: i64,
    pub revoked: bool,
    /// The key, shown only in the creation response.
    pub key: Option<String>,
}

/// Queue a retraining of all or some places.
#[utoipa::path(post, path = "/v1/admin/retrain", tag = "admin", request_body = RetrainRequest,
    security(("bearer" = [])),
    responses((status = 202, body = Job), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn retrain(
    _caller: AdminRole,
    state: axum::extract::State<AppState>,
    ApiJson(body): ApiJson<RetrainRequest>,
) -> Result<impl IntoResponse, ApiError> {
    let job = state
        .blocking(move |engine| {
            if let Some(places) = &body.places {
                if places.is_empty() {
                    return Err(ApiError::InvalidBody("places must not be empty".into()));
                }
                let mut seen = std::collections::HashSet::new();
                if let Some(twice) = places.iter().find(|id| !seen.insert(**id)) {
                    return Err(ApiError::InvalidBody(format!(
                        "places lists place {twice} more than once"
                    )));
                }
                for &id in places {
                    if engine.store().get_place(id)?.is_none() {
                        return Err(ApiError::NotFound { what: "place", id });
                    }
                }
            }
            Ok(engine.enqueue_retrain(body.places, body.lambda)?)
        })
        .await?;
    Ok((StatusCode::ACCEPTED, Json(Job::from(job))))
}

/// The runtime settings and the modality fusion (what is set and the weights in use).
#[utoipa::path(get, path = "/v1/admin/settings", tag = "admin", security(("bearer" = [])),
    responses((status = 200, body = SettingsView), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn get_settings(
    _caller: AdminRole,
    state: axum::extract::State<AppState>,
) -> Json<SettingsView> {
    let engine = state.engine();
    Json(SettingsView {
        runtime: engine.runtime(),
        fusion: FusionView::of(engine),
        fomp: FompView::of(engine),
    })
}

/// Change gamma, lambda, threshold, margin, acceptance, target precision or the modality fusion at
/// runtime. A bad fusion is refused (422 naming `fusion.weights`) before anything changes.
#[utoipa::path(put, path = "/v1/admin/settings", tag = "admin", request_body = SettingsUpdate,
    security(("bearer" = [])),
    responses((status = 200, body = SettingsChanged), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn put_settings(
    _caller: AdminRole,
    state: axum::extract::State<AppState>,
    ApiJson(body): ApiJson<SettingsUpdate>,
) -> Result<Json<SettingsChanged>, ApiError> {
    let changed = state
        .blocking(move |engine| {
            if let Some(fusion) = &body.fusion {
                fusion
                    .check(engine.descriptor())
                    .map_err(|e| ApiError::InvalidBody(format!("fusion.weights: {e}")))?;
            }
            if let Some(fomp) = &body.fomp {
                fomp.check(engine.panorama_config())
                    .map_err(|e| ApiError::InvalidBody(format!("fomp: {e}")))?;
            }
            let old = engine.runtime();
            let new = RuntimeSettings {
                gamma: body.gamma.unwrap_or(old.gamma),
                lambda: body.lambda.unwrap_or(old.lambda),
                threshold: body.threshold.unwrap_or(old.threshold),
                margin: body.margin.unwrap_or(old.margin),
                acceptance: body.acceptance.unwrap_or(old.acceptance),
                target_precision: body.target_precision.unwrap_or(old.target_precision),
                rerank: body.rerank.unwrap_or(old.rerank),
                rerank_shortlist: body.rerank_shortlist.unwrap_or(old.rerank_shortlist),
                verify: body.verify.unwrap_or(old.verify),
                verify_top_n: body.verify_top_n.unwrap_or(old.verify_top_n),
                geo: body.geo.unwrap_or(old.geo),
            };
            let change = engine.set_runtime(new)?;
            if let Some(fusion) = body.fusion {
                engine.set_fusion(fusion)?;
            }
            if let Some(fomp) = body.fomp {
                engine.set_fomp(fomp)?;
            }
            Ok(SettingsChanged {
                settings: new,
                fusion: FusionView::of(engine),
                fomp: FompView::of(engine),
                reselected_places: change.reselected,
                retrain_needed: new.lambda != old.lambda
                    || (new.rerank != RerankMode::None && change.reselected > 0),
                rerank_job: change.rerank_job,
                verify_job: change.verify_job,
            })
        })
        .await?;
    Ok(Json(changed))
}

/// The gamma asked about in a preview.
#[derive(Deserialize, Debug, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct GammaPreviewParams {
    /// In (0, 1].
    #[param(exclusive_minimum = 0.0, maximum = 1.0)]
    pub gamma: f64,
}

/// What a gamma would keep, before it is saved.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct GammaPreviewView {
    pub gamma: f64,
    /// The gamma in use.
    pub gamma_now: f64,
    /// Trained places, and the scenes their models were solved over.
    pub places: usize,
    pub scenes: usize,
    /// Templates the map would keep at `gamma`, and keeps now.
    pub templates_kept: usize,
    pub templates_kept_now: usize,
    /// Templates kept at gamma 0.05, 0.10, ..., 1.00 (and at `gamma`), by gamma.
    pub curve: Vec<GammaPoint>,
}

/// One point of the gamma curve.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct GammaPoint {
    pub gamma: f64,
    pub templates_kept: usize,
}

/// Steps of the gamma curve: 0.05 to 1.00.
const GAMMA_CURVE_STEPS: u32 = 20;

/// How many templates a gamma would keep, without changing anything (a dry run of `PUT
/// /v1/admin/settings {"gamma": ...}`: gamma re-selects from the stored rho, with no solve).
#[utoipa::path(get, path = "/v1/admin/gamma-preview", tag = "admin", params(GammaPreviewParams),
    security(("bearer" = [])),
    responses((status = 200, body = GammaPreviewView), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn gamma_preview(
    _caller: AdminRole,
    state: axum::extract::State<AppState>,
    ApiQuery(params): ApiQuery<GammaPreviewParams>,
) -> Result<Json<GammaPreviewView>, ApiError> {
    let gamma = params.gamma;
    if !(gamma.is_finite() && gamma > 0.0 && gamma <= 1.0) {
        return Err(ApiError::BadRequest(format!(
            "gamma must be in (0, 1], got {gamma}"
        )));
    }
    let view = state
        .blocking(move |engine| {
            let mut gammas: Vec<f64> = (1..=GAMMA_CURVE_STEPS)
                .map(|k| f64::from(k) / f64::from(GAMMA_CURVE_STEPS))
                .collect();
            if !gammas.iter().any(|g| (g - gamma).abs() < 1e-12) {
                gammas.push(gamma);
                gammas.sort_by(f64::total_cmp);
            }
            let preview = engine.gamma_preview(&gammas)?;
            let curve: Vec<GammaPoint> = gammas
                .iter()
                .zip(&preview.kept)
                .map(|(&gamma, &templates_kept)| GammaPoint {
                    gamma,
                    templates_kept,
                })
                .collect();
            let templates_kept = curve
                .iter()
                .find(|p| (p.gamma - gamma).abs() < 1e-12)
                .map_or(0, |p| p.templates_kept);
            Ok(GammaPreviewView {
                gamma,
                gamma_now: engine.runtime().gamma,
                places: preview.places,
                scenes: preview.scenes,
                templates_kept,
                templates_kept_now: preview.kept_now,
                curve,
            })
        })
        .await?;
    Ok(Json(view))
}

/// The map's leave-one-out recall at smaller gammas.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct GammaEvaluation {
    /// The gamma in use: the curve stops there (larger gammas' extra templates are not in the
    /// live index).
    pub gamma_now: f64,
    /// Query frames of each leave-one-out query.
    pub frames: usize,
    /// By gamma ascending; empty before the first training.
    pub points: Vec<GammaRecallPoint>,
}

/// Leave-one-out R@1 at one gamma.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct GammaRecallPoint {
    pub gamma: f64,
    pub templates_kept: usize,
    pub samples: usize,
    pub correct: usize,
    pub recall_at_1: f64,
}

/// Steps of the self-evaluation's gamma curve: 0.1, 0.2, ... up to the gamma in use.
const GAMMA_EVALUATION_STEPS: u32 = 10;

/// What a smaller gamma would cost in recognition, measured on the map itself: each sampled
/// template is queried (one frame, its condition held out, as the calibration does) against only
/// the templates each gamma keeps. Exact scans of up to `max_samples` queries per gamma: cheap on
/// small maps, seconds of both cores at 10,000 places.
#[utoipa::path(get, path = "/v1/admin/gamma-evaluation", tag = "admin",
    security(("bearer" = [])),
    responses((status = 200, body = GammaEvaluation), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn gamma_evaluation(
    _caller: AdminRole,
    state: axum::extract::State<AppState>,
) -> Result<Json<GammaEvaluation>, ApiError> {
    let view = state
        .blocking(|engine| {
            let gamma_now = engine.runtime().gamma;
            let mut gammas: Vec<f64> = (1..=GAMMA_EVALUATION_STEPS)
                .map(|k| f64::from(k) / f64::from(GAMMA_EVALUATION_STEPS))
                .filter(|&g| g < gamma_now - 1e-9)
                .collect();
            gammas.push(gamma_now);
            let points = engine
                .gamma_self_evaluation(&gammas)?
                .into_iter()
                .map(|p| GammaRecallPoint {
                    gamma: p.gamma,
                    templates_kept: p.templates_kept,
                    samples: p.samples,
                    correct: p.correct,
                    recall_at_1: ratio(p.correct, p.samples),
                })
                .collect();
            Ok(GammaEvaluation {
                gamma_now,
                frames: 1,
                points,
            })
        })
        .await?;
    Ok(Json(view))
}

/// The map's self-evaluation: the precision-recall curve of its leave-one-out queries.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct CalibrationCurves {
    /// One curve per query length the map was calibrated for; empty before the first training
    /// or when every length fell back (too few samples).
    pub curves: Vec<CalibrationCurve>,
}

/// The PR curve of one calibration.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct CalibrationCurve {
    /// Query frames of the samples.
    pub frames: usize,
    pub samples: usize,
    pub correct: usize,
    /// Accepting answers of at least `min_confidence`: precision among those accepted and
    /// recall over all samples; by `min_confidence` descending, at most 200 points.
    pub points: Vec<CurvePoint>,
}

/// One operating point.
#[derive(Serialize, Debug, utoipa::ToSchema)]
pub struct CurvePoint {
    pub min_confidence: f32,
    pub precision: f64,
    pub recall: f64,
}

/// Most points of a curve sent.
const MAX_CURVE_POINTS: usize = 200;

/// The precision-recall curves of the map's calibration (its leave-one-out self-evaluation at
/// the last training or gamma change).
#[utoipa::path(get, path = "/v1/admin/calibration", tag = "admin",
    security(("bearer" = [])),
    responses((status = 200, body = CalibrationCurves), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn calibration_curves(
    _caller: AdminRole,
    state: axum::extract::State<AppState>,
) -> Json<CalibrationCurves> {
    let curves = state
        .engine()
        .calibration_snapshot()
        .map(|map| {
            map.by_frames
                .iter()
                .filter_map(|f| {
                    let calibration = f.calibration.as_ref()?;
                    let samples = calibration.samples();
                    let curve = calibration.operating_curve();
                    let step = curve.len().div_ceil(MAX_CURVE_POINTS).max(1);
                    let last = curve.len().saturating_sub(1);
                    let points = curve
                        .iter()
                        .enumerate()
                        .filter(|(i, _)| i % step == 0 || *i == last)
                        .map(|(_, p)| CurvePoint {
                            min_confidence: p.min_confidence,
                            precision: ratio(p.correct, p.accepted),
                            recall: ratio(p.correct, samples),
                        })
                        .collect();
                    Some(CalibrationCurve {
                        frames: f.frames,
                        samples,
                        correct: calibration.correct(),
                        points,
                    })
                })
                .collect()
        })
        .unwrap_or_default();
    Json(CalibrationCurves { curves })
}

fn ratio(part: usize, whole: usize) -> f64 {
    if whole == 0 {
        0.0
    } else {
        part as f64 / whole as f64
    }
}

/// List jobs, newest first.
#[utoipa::path(get, path = "/v1/admin/jobs", tag = "admin", params(PageParams),
    security(("bearer" = [])),
    responses((status = 200, body = JobPage), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn list_jobs(
    _caller: AdminRole,
    state: axum::extract::State<AppState>,
    ApiQuery(params): ApiQuery<PageParams>,
) -> Result<Json<JobPage>, ApiError> {
    let limit = page_limit(params.limit, &state)?;
    let before = parse_cursor(params.cursor.as_deref())?;
    let page = state
        .blocking(move |engine| {
            let (jobs, next) = engine.store().list_jobs(before, limit)?;
            Ok(JobPage {
                items: jobs.into_iter().map(Job::from).collect(),
                next_cursor: next.map(|n| n.to_string()),
            })
        })
        .await?;
    Ok(Json(page))
}

/// One job.
#[utoipa::path(get, path = "/v1/admin/jobs/{id}", tag = "admin", params(("id" = u64, Path)),
    security(("bearer" = [])),
    responses((status = 200, body = Job), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn get_job(
    _caller: AdminRole,
    state: axum::extract::State<AppState>,
    ApiPath(id): ApiPath<u64>,
) -> Result<Json<Job>, ApiError> {
    let job = state
        .blocking(move |engine| {
            engine
                .store()
                .get_job(id)?
                .map(Job::from)
                .ok_or(ApiError::NotFound { what: "job", id })
        })
        .await?;
    Ok(Json(job))
}

/// Cancel a job (a running one stops after its current place).
#[utoipa::path(post, path = "/v1/admin/jobs/{id}/cancel", tag = "admin", params(("id" = u64, Path)),
    security(("bearer" = [])),
    responses((status = 200, body = Job), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn cancel_job(
    _caller: AdminRole,
    state: axum::extract::State<AppState>,
    ApiPath(id): ApiPath<u64>,
) -> Result<Json<Job>, ApiError> {
    let job = state
        .blocking(move |engine| {
            engine
                .cancel_job(id)?
                .map(Job::from)
                .ok_or(ApiError::NotFound { what: "job", id })
        })
        .await?;
    Ok(Json(job))
}

/// Counts, templates kept vs total, bytes.
#[utoipa::path(get, path = "/v1/admin/stats", tag = "admin", security(("bearer" = [])),
    responses((status = 200, body = Stats), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn stats(
    _caller: AdminRole,
    state: axum::extract::State<AppState>,
) -> Result<Json<Stats>, ApiError> {
    let stats = state
        .blocking(move |engine| {
            let index = engine.snapshot();
            let templates_total = engine
                .store()
                .models()?
                .iter()
                .map(|m| m.scene_ids.len())
                .sum();
            let target = engine.runtime().target_precision;
            let calibration = index
                .calibration()
                .map(|map| {
                    map.by_frames
                        .iter()
                        .map(|f| {
                            let rule = f
                                .calibration
                                .as_ref()
                                .and_then(|c| c.threshold_for_precision(target).ok());
                            let transfer = f.calibration.as_ref().and_then(|c| c.transfer_ece());
                            CalibrationStats {
                                frames: f.frames,
                                samples: f.samples,
                                correct: f.correct,
                                two_stage: f.two_stage,
                                status: if f.calibration.is_some() {
                                    "calibrated"
                                } else {
                                    "fallback"
                                }
                                .into(),
                                fallback: f.fallback.clone(),
                                min_confidence: rule.map(|r| r.min_confidence),
                                expected_precision: rule.map(|r| r.expected_precision),
                                expected_recall: rule.map(|r| r.expected_recall),
                                transfer_ece_mean: transfer.map(|t| t.0),
                                transfer_ece_worst: transfer.map(|t| t.1),
                                transfer_conditions: f
                                    .calibration
                                    .as_ref()
                                    .map_or(0, |c| c.transfer().len()),
                            }
                        })
                        .collect()
                })
                .unwrap_or_default();
            let selected = engine.runtime().rerank;
            let mut rerank = Vec::new();
            for mode in [
                RerankMode::None,
                RerankMode::Halge,
                RerankMode::Hierarchical,
            ] {
                let loaded = index.rerank_models().filter(|m| m.mode() == mode);
                let (places, bytes, measured) = match (mode, loaded) {
                    (RerankMode::None, _) => (0, 0, "memory"),
                    (_, Some(m)) => (m.places(), m.bytes(), "memory"),
                    (_, None) => {
                        let (places, bytes) = engine.store().rerank_model_bytes(mode_byte(mode))?;
                        (places, bytes, "stored")
                    }
                };
                rerank.push(RerankStats {
                    mode,
                    selected: mode == selected,
                    places,
                    bytes,
                    bytes_per_place: bytes / places.max(1),
                    measured: measured.into(),
                });
            }
            let panorama = engine.panorama_snapshot();
            let (places, templates, bytes) = panorama
                .as_ref()
                .map_or((0, 0, 0), |p| (p.len(), p.templates(), p.bytes()));
            Ok(Stats {
                follow: engine.follow_status(),
                panorama: PanoramaStats {
                    places,
                    templates,
                    bytes,
                    bytes_per_place: bytes / places.max(1),
                    fomp: FompView::of(engine),
                },
                rerank,
                hub_k: index.hub_k(),
                calibration,
                store: engine.store().stats()?,
                templates_kept: index.len(),
                templates_total,
                index_places: index.places(),
                index_bytes: index.bytes(),
                frame_len: engine.frame_len(),
                frames_per_scene: engine.frames_per_scene(),
                prenormalise: engine.descriptor().prenormalise.as_str().to_string(),
                fusion: FusionView::of(engine),
                jobs: engine.job_counts()?,
            })
        })
        .await?;
    Ok(Json(stats))
}

/// Create an API key; the key is in this response only.
#[utoipa::path(post, path = "/v1/admin/keys", tag = "admin", request_body = NewKey,
    security(("bearer" = [])),
    responses((status = 201, body = KeyInfo), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn create_key(
    _caller: AdminRole,
    state: axum::extract::State<AppState>,
    ApiJson(body): ApiJson<NewKey>,
) -> Result<impl IntoResponse, ApiError> {
    if body.label.len() > state.settings().limits.max_text_bytes {
        return Err(ApiError::InvalidBody("label too long".into()));
    }
    let info = state
        .blocking(move |engine| {
            let (key, record) = engine.store().create_key(body.role, &body.label)?;
            Ok(KeyInfo {
                id: record.id,
                role: record.role,
                label: record.label,
                created_at_ms: record.created_at_ms,
                revoked: record.revoked,
                key: Some(key),
            })
        })
        .await?;
    Ok((StatusCode::CREATED, Json(info)))
}

/// List API keys (without the keys).
#[utoipa::path(get, path = "/v1/admin/keys", tag = "admin", security(("bearer" = [])),
    responses((status = 200, body = Vec<KeyInfo>), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn list_keys(
    _caller: AdminRole,
    state: axum::extract::State<AppState>,
) -> Result<Json<Vec<KeyInfo>>, ApiError> {
    let keys = state
        .blocking(move |engine| {
            let mut keys: Vec<KeyInfo> = engine
                .store()
                .keys()?
                .into_iter()
                .map(|(_, r)| KeyInfo {
                    id: r.id,
                    role: r.role,
                    label: r.label,
                    created_at_ms: r.created_at_ms,
                    revoked: r.revoked,
                    key: None,
                })
                .collect();
            keys.sort_by_key(|k| k.id);
            Ok(keys)
        })
        .await?;
    Ok(Json(keys))
}

/// Revoke an API key.
#[utoipa::path(delete, path = "/v1/admin/keys/{id}", tag = "admin", params(("id" = u64, Path)),
    security(("bearer" = [])),
    responses((status = 204), (status = "4XX", body = Problem, content_type = "application/problem+json")))]
pub async fn revoke_key(
    _caller: AdminRole,
    state: axum::extract::State<AppState>,
    ApiPath(id): ApiPath<u64>,
) -> Result<StatusCode, ApiError> {
    state
        .blocking(move |engine| {
            if engine.store().revoke_key(id)? {
                Ok(StatusCode::NO_CONTENT)
            } else {
                Err(ApiError::NotFound { what: "key", id })
            }
        })
        .await
}
