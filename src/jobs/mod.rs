//! Background training and the live template index.
//!
//! [`Engine`] owns the store handle, the published [`TemplateIndex`](crate::recognize::TemplateIndex)
//! snapshot, the runtime settings (gamma, lambda, threshold, margin) and two threads:
//! - the **worker** runs queued jobs one at a time, oldest first; the LORS solves and every index build run
//!   inside a dedicated rayon pool of `train_threads` threads while queries arrive, so training never takes
//!   more than that many cores from them. Once no query has been noted ([`Engine::note_query`]) for
//!   `query_quiet`, it switches to a pool of `train_threads_idle` threads (every core by default) and trains
//!   that many places at once; the choice is made again for every small batch of places and every build;
//! - the **debouncer** turns uploads into a `dirty` job once no upload has arrived for `debounce`.
//!
//! Jobs are persisted in the store. On sled, a job found `running` at start (the process died while it ran)
//! is put back in the queue and resumes, skipping the places it had finished. On PostgreSQL, where several
//! nodes share the jobs, the worker claims each job under a lease instead, and a job whose node died is
//! resumed by whichever node claims it once the lease ran out; each node also follows the models the others
//! train (see [`cluster`]). Cancellation and shutdown are
//! checked between places and, through a stop check the solver polls, between the steps of a place's
//! solve and its scene reads, so they wait for one solver step (a cancelled place writes nothing); a
//! place's cost itself is bounded by the scene policy of [`plan`]. After each job (and every few seconds
//! during a long one) the worker rebuilds the index from the template cache and swaps it in.
//!
//! Progress costs O(1) per place: each finished place is one store row written in the same transaction as
//! its model (see [`crate::store`]). A place that took at least [`PROGRESS_FLUSH_SLOW_FACTOR`] times the
//! last flush is flushed at once (the flush then costs at most a tenth of the work it saves); faster places
//! are flushed in batches, at the latest [`PROGRESS_FLUSH_EVERY`] after the previous flush (checked after
//! each place and at every solver step, so a long place does not hold the progress before it) or after
//! [`PROGRESS_FLUSH_PLACES`] places. A crash therefore loses the place in progress plus at most
//! [`PROGRESS_FLUSH_EVERY`] (and at most [`PROGRESS_FLUSH_PLACES`] places) of fast places' work, which is
//! retrained on resume; it never records a place whose model was lost. Index rebuilds run inside the
//! training pool (their parallel parts use the training threads, not the global pool of the queries) and,
//! during a job,
//! happen at most every [`PUBLISH_EVERY`] and never sooner than [`PUBLISH_BUILD_FACTOR`] times the last
//! build's duration after it, so a large index's rebuild cannot dominate a long job.

pub mod cluster;
pub mod demo;
pub mod fusion;
pub mod geo;
pub mod index;
pub mod modality;
pub mod panorama;
pub mod plan;
pub mod rerank;
pub mod train;
pub mod verify;

use rayon::prelude::*;
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, RwLock};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::features::panorama::PanoramaConfig;
use crate::features::{DescriptorConfig, FrameTransform, Prenormalise};
use crate::recognize::geo::GeoParams;
use crate::recognize::rerank::{
    RerankMode, RerankModels, DEFAULT_RERANK_SHORTLIST, MAX_RERANK_SHORTLIST,
};
use crate::recognize::verification::{VerifyMode, DEFAULT_VERIFY_TOP_N, MAX_VERIFY_TOP_N};
use crate::recognize::{
    Acceptance, AnswerPolicy, HubConfig, LeaveOneOutConfig, MapCalibration, MatchPolicy,
    RowPrecision, TemplateIndex, DEFAULT_TARGET_PRECISION,
};
use crate::store::migrate::PRENORMALISE_KEY;
use crate::store::{
    now_ms, ClusterLock, FeatureProgress, JobKind, JobRecord, JobState, MapListener, ModelRecord,
    RerankProgress, Store, StoreError,
};
use fusion::{FusionInUse, FusionMode, FusionSettings, LearnedWeights};
use panorama::{FompInUse, FompMode, FompSettings, PanoramaIndex, StoredLearnedFomp};

pub use cluster::{ClusterConfig, FollowStatus};
pub use index::{
    build_calibrated, CompactPolicy, IndexSlot, PlaceTemplates, PreparedPlace, Template,
    TemplateCache, DEFAULT_COMPACT_MIN_TEMPLATES,
};
pub use plan::{ScenePolicy, DEFAULT_MAX_SOLVE_SCENES, DEFAULT_MERGE_COSINE};
pub use rerank::RerankTraining;
pub use train::{TrainError, TrainParams};

/// Key of the runtime settings in the store's meta tree.
const RUNTIME_KEY: &str = "runtime_settings";

/// Keys of the fusion settings and of the weights last learned in the store's meta tree.
const FUSION_KEY: &str = "fusion_settings";
const LEARNED_FUSION_KEY: &str = "fusion_learned";

/// Templates the trained places would keep at some gammas ([`Engine::gamma_preview`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GammaPreview {
    /// Places with a model, and the scenes their models were solved over.
    pub places: usize,
    pub scenes: usize,
    /// Templates kept at the current gamma.
    pub kept_now: usize,
    /// Templates kept at each gamma asked for, in order.
    pub kept: Vec<usize>,
}

/// Leave-one-out recall at one gamma ([`Engine::gamma_self_evaluation`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GammaRecall {
    pub gamma: f64,
    /// Templates of the live index that gamma keeps.
    pub templates_kept: usize,
    /// Queries asked, and those answered with their own place.
    pub samples: usize,
    pub correct: usize,
}

/// Key of the map's calibration in the store's meta tree.
const CALIBRATION_KEY: &str = "map_calibration";

/// How often (at most) a long job publishes the index it has so far.
pub const PUBLISH_EVERY: Duration = Duration::from_secs(3);

/// A segment whose live bytes are at most this fraction of it is rewritten by the compaction that
/// follows a delete: the copy costs at most the space it gives back.
pub const COMPACT_MAX_LIVE_FRACTION: f64 = 0.5;

/// During a job, the gap between index rebuilds is at least this many times the last build's duration
/// (so rebuilding takes at most ~1/(1 + this) of the job thread's time).
pub const PUBLISH_BUILD_FACTOR: u32 = 4;

/// The longest a finished place of a running job waits for its flush.
pub const PROGRESS_FLUSH_EVERY: Duration = Duration::from_millis(500);

/// The most finished places of a running job left unflushed.
pub const PROGRESS_FLUSH_PLACES: usize = 64;

/// A finished place is flushed on its own when its training took at least this many times the last
/// flush: its flush then adds at most 1/this to the job's time, and a kill loses no slow place.
pub const PROGRESS_FLUSH_SLOW_FACTOR: u32 = 10;

/// What a flush is assumed to cost before the first one is measured (an fsync on a slow disk).
const FLUSH_COST_GUESS: Duration = Duration::from_millis(10);

/// Places per thread in one batch of the wide training pool: enough that the pool's hand-off is
/// small against the work (a place takes about 1 ms at 4 scenes), few enough that a query arriving
/// waits for at most a few places per thread before training narrows.
const PLACES_PER_TRAINING_THREAD: usize = 4;

/// Errors of the engine.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error("index: {0}")]
    Index(#[from] crate::recognize::IndexError),
    #[error("invalid setting: {0}")]
    Invalid(String),
    #[error("cannot start the training pool: {0}")]
    Pool(String),
    #[error("geometric verification: {0}")]
    Geometry(#[from] crate::geometry::GeometryError),
}

/// Range checks shared by the settings file and the runtime settings endpoint.
pub fn check_runtime(lambda: f64, gamma: f64, threshold: f32, margin: f32) -> Result<(), String> {
    if !(lambda.is_finite() && lambda >= 0.0) {
        return Err("lambda must be finite and >= 0".into());
    }
    if !(gamma > 0.0 && gamma <= 1.0) {
        return Err("gamma must be in (0, 1]".into());
    }
    if !(threshold.is_finite() && (-1.0..=1.0).contains(&threshold)) {
        return Err("threshold must be in [-1, 1]".into());
    }
    if !(margin.is_finite() && (0.0..=2.0).contains(&margin)) {
        return Err("margin must be in [0, 2]".into());
    }
    Ok(())
}

/// The target precision of calibrated acceptance must lie in (0, 1].
pub fn check_target_precision(target: f64) -> Result<(), String> {
    if !(target > 0.0 && target <= 1.0) {
        return Err(format!("target_precision {target} must be in (0, 1]"));
    }
    Ok(())
}

/// Settings changeable at runtime (persisted in the store's meta tree).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, utoipa::ToSchema)]
pub struct RuntimeSettings {
    /// Coverage of total representativeness the kept templates must reach (0 < gamma <= 1).
    pub gamma: f64,
    /// LORS sparsity weight used by the next trainings.
    pub lambda: f64,
    /// Minimum cosine of an accepted place (threshold acceptance, and calibrated acceptance while
    /// the map has no calibration).
    pub threshold: f32,
    /// Minimum lead of the best place over the runner-up (same).
    pub margin: f32,
    /// `calibrated` (default): accept when the calibrated confidence reaches what
    /// `target_precision` needs; `threshold`: always by threshold and margin.
    #[serde(default)]
    pub acceptance: Acceptance,
    /// Precision the calibrated acceptance aims for, in (0, 1].
    #[serde(default = "default_target_precision")]
    pub target_precision: f64,
    /// The second stage on the shortlist: `none` (default), `halge` or `hierarchical`. A change
    /// queues a retrain of every place, which trains the models the mode needs; until it has,
    /// queries answer by the first stage.
    #[serde(default)]
    pub rerank: RerankMode,
    /// Places the second stage re-scores: 1 to 50 (default 10).
    #[serde(default = "default_rerank_shortlist")]
    pub rerank_shortlist: usize,
    /// Geometric verification of the shortlist (`recognize::verification`): `off` (default),
    /// `rerank` or `accept-only-verified`. Turning it on queues a retrain of every place, which
    /// extracts the kept templates' local features; a place without them is not verified.
    #[serde(default)]
    pub verify: VerifyMode,
    /// Places verified, best first: 1 to 20 (default 5).
    #[serde(default = "default_verify_top_n")]
    pub verify_top_n: usize,
    /// What a query's position (`lat`, `lon`, `accuracy_m`) does: `mode` off (default), prior or
    /// filter (`recognize::geo`).
    #[serde(default)]
    pub geo: GeoParams,
}

fn default_verify_top_n() -> usize {
    DEFAULT_VERIFY_TOP_N
}

/// The verified shortlist must lie in 1..=[`MAX_VERIFY_TOP_N`].
pub fn check_verify_top_n(top_n: usize) -> Result<(), String> {
    if !(1..=MAX_VERIFY_TOP_N).contains(&top_n) {
        return Err(format!(
            "verify_top_n {top_n} must be in 1..={MAX_VERIFY_TOP_N}"
        ));
    }
    Ok(())
}

fn default_target_precision() -> f64 {
    DEFAULT_TARGET_PRECISION
}

fn default_rerank_shortlist() -> usize {
    DEFAULT_RERANK_SHORTLIST
}

/// The second stage's shortlist must lie in 1..=[`MAX_RERANK_SHORTLIST`].
pub fn check_rerank_shortlist(shortlist: usize) -> Result<(), String> {
    if !(1..=MAX_RERANK_SHORTLIST).contains(&shortlist) {
        return Err(format!(
            "rerank_shortlist {shortlist} must be in 1..={MAX_RERANK_SHORTLIST}"
        ));
    }
    Ok(())
}

impl RuntimeSettings {
    /// The threshold-and-margin policy.
    pub fn policy(&self) -> MatchPolicy {
        MatchPolicy {
            threshold: self.threshold,
            margin: self.margin,
        }
    }

    /// Everything that decides an answer.
    pub fn answer_policy(&self) -> AnswerPolicy {
        AnswerPolicy {
            threshold: self.policy(),
            acceptance: self.acceptance,
            target_precision: self.target_precision,
            rerank: self.rerank,
            rerank_shortlist: self.rerank_shortlist,
        }
    }
}

/// What a change of runtime settings did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RuntimeChange {
    /// Places whose kept templates changed (gamma).
    pub reselected: usize,
    /// The retrain queued to fit the models of a new `rerank` mode.
    pub rerank_job: Option<u64>,
    /// The retrain queued to extract local features when `verify` was turned on.
    pub verify_job: Option<u64>,
}

/// Fixed configuration of the engine.
#[derive(Clone, Debug)]
pub struct EngineConfig {
    pub descriptor: DescriptorConfig,
    pub frames_per_scene: usize,
    pub max_iter: usize,
    pub debounce: Duration,
    /// Threads of the training pool while queries arrive.
    pub train_threads: usize,
    /// Threads training uses once no query has been noted ([`Engine::note_query`]) for
    /// `query_quiet` (0: one per core; at most `train_threads` means no wider pool).
    pub train_threads_idle: usize,
    pub query_quiet: Duration,
    /// Hub correction of every published index.
    pub hub: HubConfig,
    /// Leave-one-out sampling of the calibration fitted after each job.
    pub calibration: LeaveOneOutConfig,
    /// Which of a place's scenes one solve sees (bounds the cost of a place; see [`plan`]).
    pub scenes: ScenePolicy,
    /// How the second stage's models are trained.
    pub rerank: RerankTraining,
    /// How panorama scenes and queries are cut into views and described (FOMP).
    pub panorama: PanoramaConfig,
    /// The precision the index keeps its exact rows in.
    pub exact_rows: RowPrecision,
    /// Local features and the verification of shortlists.
    pub verify: verify::VerifyConfig,
    /// Leases and map following when several nodes share a PostgreSQL database.
    pub cluster: ClusterConfig,
}

/// Job counts by state.
#[derive(Serialize, Clone, Copy, Debug, Default, utoipa::ToSchema)]
pub struct JobCounts {
    pub queued: usize,
    pub running: usize,
    pub succeeded: usize,
    pub failed: usize,
    pub cancelled: usize,
}

#[derive(Default)]
struct Queue {
    queued: VecDeque<u64>,
    last_upload: Option<Instant>,
    shutdown: bool,
    /// A place was deleted since the last segment compaction.
    compaction_due: bool,
}

/// The training side of the service and the live index.
pub struct Engine {
    store: Arc<Store>,
    config: EngineConfig,
    frame_len: usize,
    runtime: RwLock<RuntimeSettings>,
    index: IndexSlot,
    cache: TemplateCache,
    queue: Mutex<Queue>,
    wake: Condvar,
    cancel: Mutex<HashSet<u64>>,
    /// Serialises read-modify-write of job records between the worker and `cancel_job`, so neither
    /// overwrites the other's change (e.g. a cancel with a stale `running`).
    job_records: Mutex<()>,
    /// Duration of the last index build.
    last_build: Mutex<Duration>,
    /// The map's calibration, refitted after every job and every gamma change.
    calibration: RwLock<Option<Arc<MapCalibration>>>,
    /// The second stage's models published with every index (those of the `rerank` setting).
    rerank: RwLock<Option<Arc<RerankModels>>>,
    /// Fusion settings, the weights last learned and why the last learning failed (if it did).
    fusion: RwLock<FusionState>,
    /// The fusion the cached templates carry (`None`: equal weights, the stored descriptors as
    /// they are), published with every index so queries are fused alike. Changed only while
    /// `cache_writer` is held.
    transform: RwLock<Option<Arc<FrameTransform>>>,
    /// Held while templates are fused into the cache, while the whole cache is fused anew and
    /// while an index is built from it, so no index mixes two fusions.
    cache_writer: Mutex<()>,
    /// The panorama index (FOMP), rebuilt after every job; `None` without panorama places.
    panorama: RwLock<Option<Arc<PanoramaIndex>>>,
    /// FOMP weight setting, the weights last learned and why the last learning failed.
    fomp: RwLock<FompState>,
    /// Where the places are, for geo queries: loaded by the first one after a location changed
    /// (`None`: stale or never loaded).
    geo_places: RwLock<Option<Arc<geo::GeoPlaces>>>,
    pool: rayon::ThreadPool,
    /// The wider pool training uses while no query arrives (`None` when it would be no wider).
    idle_pool: Option<rayon::ThreadPool>,
    /// When the last query was noted, in ms after `started` (0: none yet).
    last_query_ms: AtomicU64,
    started: Instant,
    threads: Mutex<Vec<std::thread::JoinHandle<()>>>,
    /// The job the worker runs now (its lease is what the heartbeat extends).
    running: Mutex<Option<u64>>,
    /// Jobs whose lease this node lost to another node while running them.
    lost_leases: Mutex<HashSet<u64>>,
    /// How far the index follows the map other nodes change.
    follow: cluster::FollowState,
}

/// The FOMP part of the engine's state.
#[derive(Clone, Debug, Default)]
struct FompState {
    settings: FompSettings,
    learned: Option<StoredLearnedFomp>,
    learn_error: Option<String>,
}

/// The fusion part of the engine's state.
#[derive(Clone, Debug, Default)]
struct FusionState {
    settings: FusionSettings,
    learned: Option<LearnedWeights>,
    learn_error: Option<String>,
}

/// How much of the map-level scoring a build refits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Build {
    /// Hub levels from the last measured build.
    Reused,
    /// Hub levels measured.
    Measured,
    /// Hub levels measured and the calibration refitted.
    Calibrated,
}

/// Flushes a running job's finished places: slow ones at once, fast ones in batches (see
/// [`PROGRESS_FLUSH_SLOW_FACTOR`] and [`PROGRESS_FLUSH_EVERY`]). Shared by the training threads:
/// whether a flush is due is decided under the lock and the flush (an fsync) runs outside it, so one
/// thread's flush does not stall the other threads' counting or their solvers' stop checks. A place
/// counted while another thread flushes stays pending for the next flush even if that one already
/// covered it, which errs on the side of flushing twice.
struct ProgressFlush(Mutex<FlushState>);

struct FlushState {
    pending: usize,
    since: Instant,
    /// Duration of the last flush.
    cost: Duration,
}

impl FlushState {
    /// Takes the pending places for a flush when there are [`PROGRESS_FLUSH_PLACES`] of them or
    /// the last flush is [`PROGRESS_FLUSH_EVERY`] old, or when `slow`.
    fn take_if_due(&mut self, slow: bool) -> bool {
        let due = self.pending > 0
            && (slow
                || self.pending >= PROGRESS_FLUSH_PLACES
                || self.since.elapsed() >= PROGRESS_FLUSH_EVERY);
        if due {
            self.pending = 0;
            self.since = Instant::now();
        }
        due
    }
}

impl ProgressFlush {
    fn new() -> Self {
        Self(Mutex::new(FlushState {
            pending: 0,
            since: Instant::now(),
            cost: FLUSH_COST_GUESS,
        }))
    }

    /// Counts one finished place (already written, unflushed) that took `took` to train and
    /// flushes when it was slow or the batch is due.
    fn place_written(&self, store: &Store, took: Duration) -> Result<(), StoreError> {
        let due = {
            let mut state = lock(&self.0);
            state.pending += 1;
            let slow = took >= state.cost.saturating_mul(PROGRESS_FLUSH_SLOW_FACTOR);
            state.take_if_due(slow)
        };
        self.flush_taken(store, due)
    }

    /// Flushes the finished places if a batch is due. Also called between the solver steps of a
    /// place, so a long place does not hold the progress of the short ones before it unflushed.
    fn flush_if_due(&self, store: &Store) -> Result<(), StoreError> {
        let due = lock(&self.0).take_if_due(false);
        self.flush_taken(store, due)
    }

    fn flush_taken(&self, store: &Store, due: bool) -> Result<(), StoreError> {
        if !due {
            return Ok(());
        }
        let started = Instant::now();
        store.flush()?;
        lock(&self.0).cost = started.elapsed();
        Ok(())
    }

    #[cfg(test)]
    fn pending(&self) -> usize {
        lock(&self.0).pending
    }
}

/// Why a place of a batch ended the job's place loop.
enum Halt {
    Store(StoreError),
    /// The stop check fired (cancel or shutdown): the place wrote nothing.
    Stopped,
}

/// Where a job's time went. Place costs are summed over the places (with a wide pool they
/// overlap, so the sums may exceed the wall time of the place loop).
#[derive(Default)]
struct JobProfile {
    /// Places that got a model (the read, solve and write times are theirs).
    places: usize,
    read: Duration,
    solve: Duration,
    write: Duration,
    /// Counting finished places in the job's progress (and the store flushes that brings).
    counting: Duration,
    /// Fusing, projecting and putting the kept templates into the template cache.
    caching: Duration,
    /// Index builds published during the place loop.
    publishing: Duration,
    /// The most threads a batch of places ran on.
    widest: usize,
    /// Places of a dirty job found clean (trained by another job since it was queued): skipped.
    already_clean: usize,
    /// Whether any place changed the template cache (a model set or removed).
    changed: bool,
}

impl JobProfile {
    fn add(&mut self, outcome: &PlaceOutcome) {
        self.counting += outcome.counting;
        self.caching += outcome.caching;
        self.already_clean += usize::from(outcome.already_clean);
        if let Some(cost) = &outcome.cost {
            self.places += 1;
            self.read += cost.read;
            self.solve += cost.solve;
            self.write += cost.write;
        }
    }
}

/// What one place of a job's batch left for the job thread to do and what it cost (a place with
/// no model has no `cost`).
#[derive(Default)]
struct PlaceOutcome {
    cache: Cached,
    cost: Option<train::PlaceCost>,
    caching: Duration,
    counting: Duration,
    /// A dirty job's place that was no longer dirty: counted as done, not trained.
    already_clean: bool,
}

/// What a trained place changes in the template cache.
#[derive(Default)]
enum Cached {
    Set(PreparedTemplates),
    Remove,
    /// The place failed to train: its cached templates stay.
    #[default]
    Keep,
}

/// A place's templates fused and projected ([`Engine::prepare_templates`]), with what
/// [`Engine::insert_templates`] needs to check that the fusion did not change meanwhile.
struct PreparedTemplates {
    transform: Option<Arc<FrameTransform>>,
    /// The unfused templates, to fuse again if the fusion changes before the insert.
    originals: Vec<Template>,
    conditions: Vec<String>,
    prepared: PreparedPlace,
}

/// `templates` fused by `transform` (as they are without one).
fn fused_with(
    transform: Option<&FrameTransform>,
    templates: Vec<Template>,
    frame_len: usize,
) -> Vec<Template> {
    match transform {
        None => templates,
        Some(t) => templates
            .into_iter()
            .map(|(id, v)| (id, fuse_template(t, v, frame_len)))
            .collect(),
    }
}

/// A template with every frame fused by `transform` and the whole renormalised (frames that are
/// zero stay zero).
fn fuse_template(transform: &FrameTransform, mut template: Vec<f32>, frame_len: usize) -> Vec<f32> {
    if frame_len == 0 || template.len() % frame_len != 0 {
        return template;
    }
    for frame in template.chunks_exact_mut(frame_len) {
        // The length was checked above, which is the transform's only error.
        let _ = transform.apply_in_place(frame);
    }
    crate::features::l2_normalise(&mut template);
    template
}

fn read_lock<T>(l: &RwLock<T>) -> std::sync::RwLockReadGuard<'_, T> {
    match l.read() {
        Ok(g) => g,
        Err(poisoned) => poisoned.into_inner(),
    }
}

fn write_lock<T>(l: &RwLock<T>) -> std::sync::RwLockWriteGuard<'_, T> {
    match l.write() {
        Ok(g) => g,
        Err(poisoned) => poisoned.into_inner(),
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    match m.lock() {
        Ok(g) => g,
        Err(poisoned) => poisoned.into_inner(),
    }
}

/// How this database's frames are pre-normalised: what it recorded (its scenes were described that
/// way, and queries must be too), or for a database that recorded nothing yet, `wanted`, which is
/// recorded now.
fn recorded_prenormalise(store: &Store, wanted: Prenormalise) -> Result<Prenormalise, EngineError> {
    match store.meta_json::<Prenormalise>(PRENORMALISE_KEY)? {
        Some(recorded) => {
            if recorded != wanted {
                tracing::warn!(
                    recorded = recorded.as_str(),
                    setting = wanted.as_str(),
                    "this database's frames are described with descriptor.prenormalise = {}; \
                     the setting {} applies to new databases only",
                    recorded.as_str(),
                    wanted.as_str()
                );
            }
            Ok(recorded)
        }
        None => {
            store.put_meta_json(PRENORMALISE_KEY, &wanted)?;
            Ok(wanted)
        }
    }
}

impl Engine {
    /// Loads the runtime settings (stored ones win over `defaults`), re-queues interrupted jobs, builds the
    /// index from the stored models and publishes it. Call [`Engine::start`] to run jobs.
    pub fn open(
        store: Arc<Store>,
        config: EngineConfig,
        defaults: RuntimeSettings,
    ) -> Result<Arc<Engine>, EngineError> {
        Self::open_with_compact(store, config, defaults, CompactPolicy::default())
    }

    /// [`Engine::open`] with the given compact policy applied from the first published index on.
    pub fn open_with_compact(
        store: Arc<Store>,
        config: EngineConfig,
        defaults: RuntimeSettings,
        compact: CompactPolicy,
    ) -> Result<Arc<Engine>, EngineError> {
        let mut config = config;
        config.descriptor.prenormalise =
            recorded_prenormalise(&store, config.descriptor.prenormalise)?;
        let frame_len = config.descriptor.frame_len();
        let dim = frame_len * config.frames_per_scene;
        if dim == 0 {
            return Err(EngineError::Invalid("descriptor length is 0".into()));
        }
        config.scenes.check().map_err(EngineError::Invalid)?;
        let runtime = store
            .meta_json::<RuntimeSettings>(RUNTIME_KEY)?
            .unwrap_or(defaults);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(config.train_threads.max(1))
            .thread_name(|i| format!("placerec-train-{i}"))
            .build()
            .map_err(|e| EngineError::Pool(e.to_string()))?;
        let idle_threads = match config.train_threads_idle {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        };
        let idle_pool = if idle_threads > config.train_threads.max(1) {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(idle_threads)
                    .thread_name(|i| format!("placerec-train-idle-{i}"))
                    .build()
                    .map_err(|e| EngineError::Pool(e.to_string()))?,
            )
        } else {
            None
        };
        // Derived data: one that no longer reads (an older format) is refitted, not fatal.
        let calibration = match store.meta_json::<MapCalibration>(CALIBRATION_KEY) {
            Ok(calibration) => calibration.map(Arc::new),
            Err(e) => {
                tracing::warn!(error = %e, "stored calibration unreadable; refitting it");
                None
            }
        };
        let fusion = FusionState {
            settings: store.meta_json(FUSION_KEY)?.unwrap_or_default(),
            learned: store.meta_json(LEARNED_FUSION_KEY).unwrap_or_else(|e| {
                tracing::warn!(error = %e, "stored fusion weights unreadable; learning them anew");
                None
            }),
            learn_error: None,
        };
        let transform = fusion
            .settings
            .in_use(&config.descriptor, fusion.learned.as_ref())
            .1
            .map(Arc::new);
        let fomp = FompState {
            settings: store
                .meta_json(panorama::FOMP_SETTINGS_KEY)?
                .unwrap_or_default(),
            learned: store
                .meta_json(panorama::LEARNED_FOMP_KEY)
                .unwrap_or_else(|e| {
                    tracing::warn!(error = %e, "stored FOMP weights unreadable; learning them anew");
                    None
                }),
            learn_error: None,
        };
        // Read before the models are: whatever commits later is newer and is followed.
        let follow = cluster::FollowState::starting_at(store.map_version()?);
        let engine = Engine {
            running: Mutex::new(None),
            lost_leases: Mutex::new(HashSet::new()),
            follow,
            panorama: RwLock::new(None),
            fomp: RwLock::new(fomp),
            geo_places: RwLock::new(None),
            rerank: RwLock::new(None),
            fusion: RwLock::new(fusion),
            transform: RwLock::new(transform),
            cache_writer: Mutex::new(()),
            store,
            frame_len,
            runtime: RwLock::new(runtime),
            index: IndexSlot::new(dim),
            cache: TemplateCache::per_frame(dim, frame_len).with_row_precision(config.exact_rows),
            queue: Mutex::new(Queue::default()),
            wake: Condvar::new(),
            cancel: Mutex::new(HashSet::new()),
            job_records: Mutex::new(()),
            last_build: Mutex::new(Duration::ZERO),
            calibration: RwLock::new(calibration),
            pool,
            idle_pool,
            last_query_ms: AtomicU64::new(0),
            started: Instant::now(),
            threads: Mutex::new(Vec::new()),
            config,
        };
        engine.cache.set_compact_policy(compact);
        engine.cache.set_hub_config(engine.config.hub);
        engine.recover_jobs()?;
        engine.load_index()?;
        if !engine.store.dirty_places()?.is_empty() {
            lock(&engine.queue).last_upload = Some(Instant::now());
        }
        Ok(Arc::new(engine))
    }

    fn recover_jobs(&self) -> Result<(), EngineError> {
        // Shared jobs are resumed through their leases: a running one may be another node's.
        if self.store.is_shared() {
            return Ok(());
        }
        let mut queue = lock(&self.queue);
        for mut job in self.store.jobs()? {
            match job.state {
                JobState::Running => {
                    tracing::warn!(job = job.id, "resuming a job interrupted while running");
                    job.state = JobState::Queued;
                    job.resumed += 1;
                    self.store.put_job(&job)?;
                    queue.queued.push_back(job.id);
                }
                JobState::Queued => queue.queued.push_back(job.id),
                _ => {}
            }
        }
        Ok(())
    }

    fn load_index(&self) -> Result<(), EngineError> {
        let params = self.train_params(None);
        {
            let _writer = lock(&self.cache_writer);
            for model in self.store.models()? {
                let templates = train::model_templates(&self.store, &model, &params)?;
                self.cache_fused(model.place, templates);
            }
        }
        self.load_rerank()?;
        // A map trained before calibration existed (or whose calibration was lost) calibrates
        // now rather than answering with the fallback until its next job.
        self.refresh_panorama(false)?;
        if self.calibration_snapshot().is_none() && self.cache.template_count() > 0 {
            return self.rebuild_and_calibrate();
        }
        self.rebuild(Build::Measured)
    }

    /// Rebuilds and publishes the panorama index from the trained places; with `learn` (after a
    /// job) and mode `learned`, FOMP learns the weights anew first (stored before they are used).
    fn refresh_panorama(&self, learn: bool) -> Result<(), EngineError> {
        let started = Instant::now();
        let models = self.store.models()?;
        let cfg = &self.config.panorama;
        let limits = self.config.rerank.decode;
        let state = read_lock(&self.fomp).clone();
        let learn = learn && state.settings.mode == FompMode::Learned;
        let mut outcome: Option<Result<StoredLearnedFomp, String>> = None;
        let built = self.training_pool().0.install(|| {
            panorama::build(&self.store, &models, cfg, &limits, |aligned| {
                let mut learned = state.learned.clone();
                let mut error = state.learn_error.clone();
                if learn {
                    match panorama::fit(aligned) {
                        Ok((fitted, places)) => {
                            let stored = StoredLearnedFomp {
                                learned: fitted,
                                places,
                                trained_at_ms: now_ms(),
                            };
                            learned = Some(stored.clone());
                            error = None;
                            outcome = Some(Ok(stored));
                        }
                        Err(e) => {
                            error = Some(format!("learning failed: {e}"));
                            outcome = Some(Err(e.to_string()));
                        }
                    }
                }
                panorama::weights_in_use(cfg, &state.settings, learned.as_ref(), error.as_deref())
            })
        })?;
        match outcome {
            Some(Ok(stored)) => {
                tracing::info!(
                    views = ?stored.learned.weights.views,
                    modalities = ?stored.learned.weights.modalities,
                    places = stored.places,
                    "FOMP weights learned"
                );
                self.store
                    .put_meta_json(panorama::LEARNED_FOMP_KEY, &stored)?;
                let mut fomp = write_lock(&self.fomp);
                fomp.learned = Some(stored);
                fomp.learn_error = None;
            }
            Some(Err(e)) => {
                tracing::warn!(error = %e, "FOMP weights not learned");
                write_lock(&self.fomp).learn_error = Some(format!("learning failed: {e}"));
            }
            None => {}
        }
        if let Some(index) = &built {
            tracing::info!(
                places = index.len(),
                templates = index.templates(),
                bytes = index.bytes(),
                ms = started.elapsed().as_millis(),
                "panorama index built"
            );
        }
        *write_lock(&self.panorama) = built.map(Arc::new);
        Ok(())
    }

    /// The published panorama index.
    pub fn panorama_snapshot(&self) -> Option<Arc<PanoramaIndex>> {
        read_lock(&self.panorama).clone()
    }

    /// How panoramas are cut into views and described.
    pub fn panorama_config(&self) -> &PanoramaConfig {
        &self.config.panorama
    }

    /// The FOMP weight setting.
    pub fn fomp_settings(&self) -> FompSettings {
        read_lock(&self.fomp).settings.clone()
    }

    /// The FOMP weight setting and the weights the panorama index ranks with.
    pub fn fomp(&self) -> (FompSettings, FompInUse) {
        let state = read_lock(&self.fomp).clone();
        let in_use = match self.panorama_snapshot() {
            Some(index) => index.in_use().clone(),
            None => {
                panorama::weights_in_use(
                    &self.config.panorama,
                    &state.settings,
                    state.learned.as_ref(),
                    state.learn_error.as_deref(),
                )
                .1
            }
        };
        (state.settings, in_use)
    }

    /// Replaces the FOMP weight setting (persisted) after checking it, and republishes the
    /// panorama index with the weights it gives (pin, or reset to `learned`/`uniform`).
    pub fn set_fomp(&self, new: FompSettings) -> Result<(), EngineError> {
        new.check(&self.config.panorama)
            .map_err(|e| EngineError::Invalid(format!("fomp: {e}")))?;
        self.store
            .put_meta_json(panorama::FOMP_SETTINGS_KEY, &new)?;
        write_lock(&self.fomp).settings = new;
        self.refresh_panorama(false)
    }

    /// Builds the index from the cache inside the training pool (hub levels reused from the last
    /// measured build), publishes it with the current calibration and records how long the build
    /// took: the cheap build of publishes during a job and of small changes.
    fn rebuild_index(&self) -> Result<(), EngineError> {
        self.rebuild(Build::Reused)
    }

    /// [`Engine::rebuild_index`] with every hub level measured and the map's calibration refitted
    /// on the new index (after a job or a gamma change: the templates changed). The calibration
    /// is stored before it is published, so a restart answers with the one of the index it
    /// rebuilds.
    fn rebuild_and_calibrate(&self) -> Result<(), EngineError> {
        self.rebuild(Build::Calibrated)
    }

    fn rebuild(&self, build: Build) -> Result<(), EngineError> {
        let started = Instant::now();
        let calibrate = build == Build::Calibrated;
        let _writer = lock(&self.cache_writer);
        let transform = self.transform_snapshot();
        let index = self
            .training_pool()
            .0
            .install(|| -> Result<TemplateIndex, EngineError> {
                if !calibrate {
                    return Ok(self
                        .cache
                        .build_with_levels(build == Build::Measured)?
                        .with_calibration(self.calibration_snapshot()));
                }
                let (index, fitted) = build_calibrated(
                    &self.cache,
                    self.frame_len,
                    self.config.frames_per_scene,
                    &self.config.calibration,
                )?;
                self.store.put_meta_json(CALIBRATION_KEY, fitted.as_ref())?;
                for f in &fitted.by_frames {
                    tracing::info!(
                        frames = f.frames,
                        samples = f.samples,
                        correct = f.correct,
                        fallback = f.fallback.as_deref().unwrap_or(""),
                        "map calibrated"
                    );
                }
                match self.calibration.write() {
                    Ok(mut g) => *g = Some(fitted),
                    Err(poisoned) => *poisoned.into_inner() = Some(fitted),
                }
                Ok(index)
            })?;
        let took = started.elapsed();
        *lock(&self.last_build) = took;
        tracing::debug!(
            build_ms = took.as_millis(),
            templates = index.len(),
            calibrated = calibrate,
            "index rebuilt"
        );
        self.index.publish(
            index
                .with_frame_transform(transform)
                .with_rerank(read_lock(&self.rerank).clone()),
        );
        Ok(())
    }

    /// Loads the stored models of the `rerank` setting for the trained places (publish with the
    /// next build).
    fn load_rerank(&self) -> Result<(), EngineError> {
        let mode = self.runtime().rerank;
        let indexed: HashSet<u64> = self.store.models()?.iter().map(|m| m.place).collect();
        let models = rerank::load_models(
            &self.store,
            self.frame_len * self.config.frames_per_scene,
            &indexed,
            mode,
            &self.config.rerank,
        )?;
        if let Some(m) = &models {
            tracing::info!(
                mode = mode.as_str(),
                places = m.places(),
                bytes = m.bytes(),
                "re-rank models loaded"
            );
        }
        *write_lock(&self.rerank) = models.map(Arc::new);
        Ok(())
    }

    /// The re-rank phase of job `id`: fits and stores the models of `mode` for `places` on the
    /// published index, with progress in the job record, then publishes them. `false` if it
    /// stopped for a shutdown or cancel before the end.
    fn rerank_phase(&self, id: u64, mode: RerankMode, places: &[u64]) -> Result<bool, EngineError> {
        let index = self.snapshot();
        let all = self.store.place_ids()?;
        let in_job: HashSet<u64> = places.iter().copied().collect();
        let full = all.iter().all(|p| in_job.contains(p));
        let transform = self.transform_snapshot();
        let ctx = rerank::FitContext {
            store: &self.store,
            index: &index,
            transform: transform.as_deref(),
            descriptor: &self.config.descriptor,
            frame_len: self.frame_len,
            config: &self.config.rerank,
        };
        let total = places.len();
        let started_at_ms = now_ms();
        let record = |done: usize, without_model: usize| {
            let progress = RerankProgress {
                mode: mode.as_str().into(),
                done,
                total,
                without_model,
                started_at_ms,
                finished_at_ms: (done == total).then(now_ms),
            };
            if let Err(e) = self.update_job(id, |job| job.rerank = Some(progress)) {
                tracing::warn!(job = id, error = %e, "re-rank progress not recorded");
            }
        };
        record(0, 0);
        let last = Mutex::new(Instant::now());
        let progress = |done: usize, without: usize| {
            let mut last = lock(&last);
            if done == total || last.elapsed() >= PROGRESS_FLUSH_EVERY {
                record(done, without);
                *last = Instant::now();
            }
        };
        let stop = || self.is_shutting_down() || lock(&self.cancel).contains(&id);
        let started = Instant::now();
        let without = self
            .training_pool()
            .0
            .install(|| rerank::fit_and_store(&ctx, mode, places, full, &all, &progress, &stop))?;
        let finished = !stop();
        tracing::info!(
            job = id,
            mode = mode.as_str(),
            places = total,
            without_model = without,
            ms = started.elapsed().as_millis(),
            finished,
            "re-rank models fitted"
        );
        self.load_rerank()?;
        self.rebuild_index()?;
        Ok(finished)
    }

    /// The feature phase of job `id`: extracts the local features of the kept templates of
    /// `places` that have none yet (geometric verification is on), with progress in the job
    /// record. `false` if it stopped for a shutdown or cancel before the end.
    fn feature_phase(&self, id: u64, places: &[u64]) -> Result<bool, EngineError> {
        let index = self.snapshot();
        let started_at_ms = now_ms();
        let record = |extraction: Option<verify::Extraction>| {
            let progress = FeatureProgress {
                templates_extracted: extraction.map_or(0, |e| e.extracted),
                templates_already: extraction.map_or(0, |e| e.already),
                templates_without: extraction.map_or(0, |e| e.without),
                started_at_ms,
                finished_at_ms: extraction.map(|_| now_ms()),
            };
            if let Err(e) = self.update_job(id, |job| job.features = Some(progress)) {
                tracing::warn!(job = id, error = %e, "feature progress not recorded");
            }
        };
        record(None);
        let stop = || self.is_shutting_down() || lock(&self.cancel).contains(&id);
        let started = Instant::now();
        let extraction = self.training_pool().0.install(|| {
            verify::extract_and_store(
                &self.store,
                &index,
                self.config.frames_per_scene,
                &self.config.verify,
                places,
                &stop,
            )
        })?;
        let finished = !stop();
        record(Some(extraction));
        tracing::info!(
            job = id,
            extracted = extraction.extracted,
            already = extraction.already,
            without = extraction.without,
            ms = started.elapsed().as_millis(),
            finished,
            "local features extracted"
        );
        Ok(finished)
    }

    fn transform_snapshot(&self) -> Option<Arc<FrameTransform>> {
        read_lock(&self.transform).clone()
    }

    /// `templates` fused with the cache's transform (call with `cache_writer` held).
    fn fused(&self, templates: Vec<Template>) -> Vec<Template> {
        fused_with(
            self.transform_snapshot().as_deref(),
            templates,
            self.frame_len,
        )
    }

    /// Puts a place's templates into the cache, fused.
    fn set_templates(&self, place: u64, templates: PlaceTemplates) {
        self.insert_templates(place, self.prepare_templates(place, templates));
    }

    /// The costly half of [`Engine::set_templates`]: fusing and projecting, under no lock, so the
    /// training threads do it side by side.
    fn prepare_templates(&self, place: u64, templates: PlaceTemplates) -> PreparedTemplates {
        let transform = self.transform_snapshot();
        let PlaceTemplates {
            templates,
            conditions,
        } = templates;
        // Kept as given: the cache holds the fused rows in its own precision, from which the
        // unfused templates cannot be had back if the fusion changes before the insert.
        let originals = templates.clone();
        let fused = fused_with(transform.as_deref(), templates, self.frame_len);
        let prepared = self.cache.prepare(place, fused, &conditions);
        PreparedTemplates {
            transform,
            originals,
            conditions,
            prepared,
        }
    }

    /// The other half: the insert, under `cache_writer`, and only if the fusion is still the one
    /// the templates were fused with (else they are fused again here). Never called on a thread of
    /// a training pool: a build holds `cache_writer` while it waits for those threads.
    fn insert_templates(&self, place: u64, templates: PreparedTemplates) {
        let PreparedTemplates {
            transform,
            originals,
            conditions,
            prepared,
        } = templates;
        let _writer = lock(&self.cache_writer);
        let unchanged = match (&transform, &self.transform_snapshot()) {
            (None, None) => true,
            (Some(then), Some(now)) => Arc::ptr_eq(then, now),
            _ => false,
        };
        if unchanged {
            self.cache.insert_prepared(place, prepared);
        } else {
            let templates = originals;
            self.cache_fused(
                place,
                PlaceTemplates {
                    templates,
                    conditions,
                },
            );
        }
    }

    /// Puts a place's templates into the cache, fused, with their conditions (call with
    /// `cache_writer` held).
    fn cache_fused(&self, place: u64, templates: PlaceTemplates) {
        self.cache.set_with_conditions(
            place,
            self.fused(templates.templates),
            &templates.conditions,
        );
    }

    /// The fusion settings and the weights in use.
    pub fn fusion(&self) -> (FusionSettings, FusionInUse) {
        let state = read_lock(&self.fusion).clone();
        let (mut in_use, _) = state
            .settings
            .in_use(&self.config.descriptor, state.learned.as_ref());
        if in_use.source == "equal" && state.settings.mode == FusionMode::Learned {
            if let Some(e) = state.learn_error {
                in_use.note = Some(format!("learning failed: {e}"));
            }
        }
        (state.settings, in_use)
    }

    /// Replaces the fusion settings (persisted) after checking them; when the weights in use
    /// change, every cached template is fused anew and the index rebuilt and recalibrated.
    pub fn set_fusion(&self, new: FusionSettings) -> Result<(), EngineError> {
        new.check(&self.config.descriptor)
            .map_err(|e| EngineError::Invalid(format!("fusion.weights: {e}")))?;
        self.store.put_meta_json(FUSION_KEY, &new)?;
        write_lock(&self.fusion).settings = new;
        self.refuse_if_changed()
    }

    /// After a job: learns the weights when fusion is `learned`, then fuses the cache anew if the
    /// weights in use changed. A map SRAL cannot learn from keeps equal weights and says why.
    fn learn_fusion(&self) -> Result<bool, EngineError> {
        let settings = read_lock(&self.fusion).settings.clone();
        if settings.mode != FusionMode::Learned || self.config.descriptor.kinds.len() < 2 {
            return Ok(false);
        }
        let places: Vec<u64> = self.store.models()?.iter().map(|m| m.place).collect();
        let learned = self.training_pool().0.install(|| {
            fusion::learn_map_weights(
                &self.store,
                &places,
                &self.config.descriptor,
                settings.labels,
            )
        });
        match learned {
            Ok(learned) => {
                tracing::info!(weights = ?learned.weights, samples = learned.samples, "fusion weights learned");
                self.store.put_meta_json(LEARNED_FUSION_KEY, &learned)?;
                let mut state = write_lock(&self.fusion);
                state.learned = Some(learned);
                state.learn_error = None;
            }
            Err(fusion::LearnError::Store(e)) => return Err(e.into()),
            Err(e) => {
                tracing::warn!(error = %e, "fusion weights not learned");
                write_lock(&self.fusion).learn_error = Some(e.to_string());
            }
        }
        self.refuse_cache()
    }

    fn refuse_if_changed(&self) -> Result<(), EngineError> {
        if self.refuse_cache()? {
            self.rebuild_and_calibrate()?;
        }
        Ok(())
    }

    /// Fuses every cached template anew when the weights in use changed; `true` if they did (the
    /// caller then rebuilds the index).
    fn refuse_cache(&self) -> Result<bool, EngineError> {
        let state = read_lock(&self.fusion).clone();
        let wanted = state
            .settings
            .in_use(&self.config.descriptor, state.learned.as_ref())
            .1
            .map(Arc::new);
        let _writer = lock(&self.cache_writer);
        if wanted.as_deref() == self.transform_snapshot().as_deref() {
            return Ok(false);
        }
        *write_lock(&self.transform) = wanted;
        let params = self.train_params(None);
        for model in self.store.models()? {
            let templates = train::model_templates(&self.store, &model, &params)?;
            self.cache_fused(model.place, templates);
        }
        Ok(true)
    }

    /// The map's current calibration.
    pub fn calibration_snapshot(&self) -> Option<Arc<MapCalibration>> {
        match self.calibration.read() {
            Ok(g) => g.clone(),
            Err(poisoned) => poisoned.into_inner().clone(),
        }
    }

    /// How long a running job waits after a publish before the next one.
    fn publish_interval(&self) -> Duration {
        PUBLISH_EVERY.max(lock(&self.last_build).saturating_mul(PUBLISH_BUILD_FACTOR))
    }

    /// Duration of the last index build.
    pub fn last_build_time(&self) -> Duration {
        *lock(&self.last_build)
    }

    /// Starts the worker and debouncer threads.
    pub fn start(self: &Arc<Self>) -> Result<(), EngineError> {
        let mut threads = lock(&self.threads);
        let worker = Arc::clone(self);
        threads.push(
            std::thread::Builder::new()
                .name("placerec-jobs".into())
                .spawn(move || worker.worker_loop())
                .map_err(|e| EngineError::Pool(e.to_string()))?,
        );
        let debouncer = Arc::clone(self);
        threads.push(
            std::thread::Builder::new()
                .name("placerec-debounce".into())
                .spawn(move || debouncer.debounce_loop())
                .map_err(|e| EngineError::Pool(e.to_string()))?,
        );
        if self.store.is_shared() {
            let follower = Arc::clone(self);
            threads.push(
                std::thread::Builder::new()
                    .name("placerec-follow".into())
                    .spawn(move || follower.follow_loop())
                    .map_err(|e| EngineError::Pool(e.to_string()))?,
            );
            let heart = Arc::clone(self);
            threads.push(
                std::thread::Builder::new()
                    .name("placerec-lease".into())
                    .spawn(move || heart.heartbeat_loop())
                    .map_err(|e| EngineError::Pool(e.to_string()))?,
            );
        }
        Ok(())
    }

    /// Stops the threads after the place being trained (a running job is re-queued) and flushes.
    pub fn shutdown(&self) {
        lock(&self.queue).shutdown = true;
        self.wake.notify_all();
        let threads: Vec<_> = lock(&self.threads).drain(..).collect();
        for thread in threads {
            if thread.join().is_err() {
                tracing::error!("a job thread panicked");
            }
        }
        if let Err(e) = self.store.flush() {
            tracing::error!(error = %e, "flush at shutdown failed");
        }
    }

    /// The store.
    pub fn store(&self) -> &Arc<Store> {
        &self.store
    }

    /// Notes that a query is being answered: training keeps to `train_threads` until no query has
    /// been noted for `query_quiet`.
    pub fn note_query(&self) {
        let ms = u64::try_from(self.started.elapsed().as_millis()).unwrap_or(u64::MAX);
        self.last_query_ms.store(ms.max(1), Ordering::Relaxed);
    }

    /// How many threads training would use now (`train_threads_idle` while no query arrives,
    /// else `train_threads`).
    pub fn training_threads(&self) -> usize {
        self.training_pool().0.current_num_threads()
    }

    /// The pool training uses now and how many places it trains at once: the wide pool, one place
    /// per thread, while no query has been noted for `query_quiet`; else the bounded pool, one
    /// place at a time. Chosen again for every batch of places and every index build.
    fn training_pool(&self) -> (&rayon::ThreadPool, usize) {
        match &self.idle_pool {
            Some(wide) if self.queries_quiet() => (wide, wide.current_num_threads()),
            _ => (&self.pool, 1),
        }
    }

    fn queries_quiet(&self) -> bool {
        let last = self.last_query_ms.load(Ordering::Relaxed);
        let since = self
            .started
            .elapsed()
            .saturating_sub(Duration::from_millis(last));
        last == 0 || since >= self.config.query_quiet
    }

    /// The current index snapshot.
    pub fn snapshot(&self) -> Arc<TemplateIndex> {
        self.index.snapshot()
    }

    /// Length of one frame descriptor.
    pub fn frame_len(&self) -> usize {
        self.frame_len
    }

    /// Frames per template (f).
    pub fn frames_per_scene(&self) -> usize {
        self.config.frames_per_scene
    }

    /// The descriptor configuration.
    /// A place or scene location was set, or a place created: the next geo query reloads them.
    pub fn note_locations_changed(&self) {
        *write_lock(&self.geo_places) = None;
    }

    /// Where the places are (loaded from the store if a location changed since the last load).
    pub fn geo_places(&self) -> Result<Arc<geo::GeoPlaces>, EngineError> {
        if let Some(places) = read_lock(&self.geo_places).clone() {
            return Ok(places);
        }
        let loaded = Arc::new(geo::GeoPlaces::load(&self.store)?);
        *write_lock(&self.geo_places) = Some(loaded.clone());
        Ok(loaded)
    }

    /// How local features are extracted and shortlists verified.
    pub fn verify_config(&self) -> &verify::VerifyConfig {
        &self.config.verify
    }

    pub fn descriptor(&self) -> &DescriptorConfig {
        &self.config.descriptor
    }

    /// Templates in the cache (what the next published index holds).
    pub fn template_count(&self) -> usize {
        self.cache.template_count()
    }

    /// When published indexes get the compact two-stage form.
    pub fn compact_policy(&self) -> CompactPolicy {
        self.cache.compact_policy()
    }

    /// Replaces the compact policy and republishes the index under it (blocking: the caller waits while
    /// the index, with its compact form when the policy applies, is built in the training pool).
    pub fn set_compact_policy(&self, policy: CompactPolicy) -> Result<(), EngineError> {
        self.cache.set_compact_policy(policy);
        self.rebuild_index()?;
        Ok(())
    }

    /// Current runtime settings.
    pub fn runtime(&self) -> RuntimeSettings {
        match self.runtime.read() {
            Ok(g) => *g,
            Err(poisoned) => *poisoned.into_inner(),
        }
    }

    fn train_params(&self, lambda: Option<f64>) -> TrainParams {
        let runtime = self.runtime();
        TrainParams {
            lambda: lambda.unwrap_or(runtime.lambda),
            gamma: runtime.gamma,
            max_iter: self.config.max_iter,
            frames_per_scene: self.config.frames_per_scene,
            frame_len: self.frame_len,
            scenes: self.config.scenes,
        }
    }

    /// Replaces the runtime settings (persisted). A gamma change re-selects every model's templates from its
    /// stored rho (no solve) and publishes the new index. A `rerank` change publishes the stored models of
    /// the new mode at once and, for a mode other than `none`, queues a retrain of every place, whose
    /// re-rank phase fits them anew.
    pub fn set_runtime(&self, new: RuntimeSettings) -> Result<RuntimeChange, EngineError> {
        check_runtime(new.lambda, new.gamma, new.threshold, new.margin)
            .and_then(|()| check_target_precision(new.target_precision))
            .and_then(|()| check_rerank_shortlist(new.rerank_shortlist))
            .and_then(|()| check_verify_top_n(new.verify_top_n))
            .and_then(|()| new.geo.check())
            .map_err(EngineError::Invalid)?;
        let old = self.runtime();
        self.store.put_meta_json(RUNTIME_KEY, &new)?;
        match self.runtime.write() {
            Ok(mut g) => *g = new,
            Err(poisoned) => *poisoned.into_inner() = new,
        }
        let mut change = RuntimeChange::default();
        if old.rerank != new.rerank {
            self.load_rerank()?;
            if new.rerank != RerankMode::None {
                change.rerank_job = Some(self.enqueue_retrain(None, None)?.id);
            }
            if old.gamma == new.gamma {
                self.rebuild_index()?;
            }
        }
        if old.verify == VerifyMode::Off && new.verify != VerifyMode::Off {
            change.verify_job = match change.rerank_job {
                // One retrain extracts the features too.
                Some(job) => Some(job),
                None => Some(self.enqueue_retrain(None, None)?.id),
            };
        }
        if old.gamma == new.gamma {
            return Ok(change);
        }
        let params = self.train_params(None);
        let mut models = self.store.models()?;
        for model in &mut models {
            let kept = train::reselect(model, new.gamma)?;
            model.gamma = new.gamma;
            if kept != model.kept {
                model.kept = kept;
                change.reselected += 1;
                self.set_templates(
                    model.place,
                    train::model_templates(&self.store, model, &params)?,
                );
            }
        }
        self.store.update_model_selections(&models)?;
        self.rebuild_and_calibrate()?;
        if change.reselected > 0 && self.panorama_snapshot().is_some() {
            self.refresh_panorama(false)?;
        }
        Ok(change)
    }

    /// What re-selecting every trained place at each of `gammas` would keep, changing nothing:
    /// a gamma change re-selects from the stored rho without a solve, so this costs one read of
    /// the models and a sort per model and gamma.
    pub fn gamma_preview(&self, gammas: &[f64]) -> Result<GammaPreview, EngineError> {
        let models = self.store.models()?;
        let mut kept = vec![0usize; gammas.len()];
        for model in &models {
            for (count, &gamma) in kept.iter_mut().zip(gammas) {
                *count += train::reselect(model, gamma)?.len();
            }
        }
        Ok(GammaPreview {
            places: models.len(),
            scenes: models.iter().map(|m| m.scene_ids.len()).sum(),
            kept_now: models.iter().map(|m| m.kept.len()).sum(),
            kept,
        })
    }

    /// The map's self-evaluation at smaller gammas: the leave-one-out single-frame queries of the
    /// calibration (each template held out with its condition), answered by only the templates
    /// each gamma would keep. Gammas above the current one are left out: their extra templates
    /// are not in the live index. Exact scan; at most `calibration.max_samples` queries per gamma.
    pub fn gamma_self_evaluation(&self, gammas: &[f64]) -> Result<Vec<GammaRecall>, EngineError> {
        let index = self.snapshot();
        let current = self.runtime().gamma;
        let gammas: Vec<f64> = gammas.iter().copied().filter(|&g| g <= current).collect();
        if index.is_empty() || gammas.is_empty() {
            return Ok(Vec::new());
        }
        let models: HashMap<u64, ModelRecord> = self
            .store
            .models()?
            .into_iter()
            .map(|m| (m.place, m))
            .collect();
        let mut answers = Vec::with_capacity(gammas.len());
        let mut kept_counts = Vec::with_capacity(gammas.len());
        for &gamma in &gammas {
            let mut answering = Vec::with_capacity(index.len());
            for &place in index.place_ids() {
                let templates = index.templates_of(place).unwrap_or_default();
                let kept: HashSet<u64> = match models.get(&place) {
                    Some(model) => train::reselect(model, gamma)?
                        .into_iter()
                        .filter_map(|i| model.scene_ids.get(i).copied())
                        .collect(),
                    // A place the index holds without a stored model keeps what it has.
                    None => templates.iter().copied().collect(),
                };
                answering.extend(templates.iter().map(|t| kept.contains(t)));
            }
            kept_counts.push(answering.iter().filter(|&&a| a).count());
            answers.push(answering);
        }
        let recall = crate::recognize::leave_one_out::leave_one_out_recall_of_subsets(
            &index,
            self.frame_len,
            1,
            &answers,
            &self.config.calibration,
        )?;
        Ok(gammas
            .into_iter()
            .zip(kept_counts)
            .zip(recall)
            .map(|((gamma, templates_kept), recall)| GammaRecall {
                gamma,
                templates_kept,
                samples: recall.samples,
                correct: recall.correct,
            })
            .collect())
    }

    /// Drops a deleted place from the index at once.
    pub fn forget_place(&self, place: u64) -> Result<(), EngineError> {
        lock(&self.queue).compaction_due = true;
        self.wake.notify_all();
        self.cache.remove(place);
        self.rebuild_index()?;
        if self
            .panorama_snapshot()
            .is_some_and(|p| p.place(place).is_some())
        {
            self.refresh_panorama(false)?;
        }
        Ok(())
    }

    /// Records an upload: the debouncer starts a dirty job once uploads pause.
    pub fn note_upload(&self) {
        lock(&self.queue).last_upload = Some(Instant::now());
        self.wake.notify_all();
    }

    /// Queues a retraining of `places` (all places if `None`) with an optional lambda override.
    pub fn enqueue_retrain(
        &self,
        places: Option<Vec<u64>>,
        lambda: Option<f64>,
    ) -> Result<JobRecord, EngineError> {
        if let Some(l) = lambda {
            if !(l.is_finite() && l >= 0.0) {
                return Err(EngineError::Invalid(
                    "lambda must be finite and >= 0".into(),
                ));
            }
        }
        let places = match places {
            Some(p) => p,
            None => self.store.place_ids()?,
        };
        self.enqueue(JobKind::Retrain, places, lambda)
    }

    fn enqueue(
        &self,
        kind: JobKind,
        mut places: Vec<u64>,
        lambda: Option<f64>,
    ) -> Result<JobRecord, EngineError> {
        // A place named twice would be trained twice and make done (deduplicated) and total
        // disagree for good; the first mention keeps its position.
        let mut seen = HashSet::new();
        places.retain(|p| seen.insert(*p));
        let job = JobRecord::queued(self.store.new_job_id()?, kind, places, lambda);
        self.store.put_job(&job)?;
        // Shared jobs are claimed from the database (by this node or another).
        if !self.store.is_shared() {
            lock(&self.queue).queued.push_back(job.id);
        }
        self.wake.notify_all();
        Ok(job)
    }

    /// Cancels a job: a queued one at once, a running one after its current place. `None` if unknown.
    pub fn cancel_job(&self, id: u64) -> Result<Option<JobRecord>, EngineError> {
        let mut queue = lock(&self.queue);
        let _records = lock(&self.job_records);
        // A running job on another node sees the mark with its next lease extension.
        let Some(job) = self.store.request_cancel(id)? else {
            return Ok(None);
        };
        match job.state {
            JobState::Cancelled => queue.queued.retain(|&j| j != id),
            JobState::Running => {
                lock(&self.cancel).insert(id);
            }
            _ => {}
        }
        Ok(Some(job))
    }

    /// Job counts by state.
    pub fn job_counts(&self) -> Result<JobCounts, EngineError> {
        let mut counts = JobCounts::default();
        for (_, state) in self.store.job_states()? {
            match state {
                JobState::Queued => counts.queued += 1,
                JobState::Running => counts.running += 1,
                JobState::Succeeded => counts.succeeded += 1,
                JobState::Failed => counts.failed += 1,
                JobState::Cancelled => counts.cancelled += 1,
            }
        }
        Ok(counts)
    }

    fn debounce_loop(&self) {
        let mut queue = lock(&self.queue);
        loop {
            if queue.shutdown {
                return;
            }
            if queue.compaction_due && queue.last_upload.is_none() {
                queue.compaction_due = false;
                drop(queue);
                self.compact_storage();
                queue = lock(&self.queue);
                continue;
            }
            let wait = match queue.last_upload {
                Some(at) if at.elapsed() >= self.config.debounce => {
                    drop(queue);
                    if let Err(e) = self.enqueue_dirty() {
                        tracing::error!(error = %e, "cannot queue the dirty places");
                    }
                    queue = lock(&self.queue);
                    // Cleared only now, so that `wait_idle` never sees "no upload pending, no job queued"
                    // in between; a newer upload keeps its own mark.
                    if queue.last_upload == Some(at) {
                        queue.last_upload = None;
                    }
                    continue;
                }
                Some(at) => self.config.debounce.saturating_sub(at.elapsed()),
                None => Duration::from_secs(3600),
            };
            queue = match self.wake.wait_timeout(queue, wait) {
                Ok((g, _)) => g,
                Err(poisoned) => poisoned.into_inner().0,
            };
        }
    }

    /// Gives the segment space of deleted places back (see `Store::compact_segments`); run by the
    /// debouncer after a delete, once uploads pause.
    pub fn compact_storage(&self) {
        let started = Instant::now();
        match self.store.compact_segments(COMPACT_MAX_LIVE_FRACTION) {
            Ok(report) => tracing::info!(
                blobs_dropped = report.blobs_dropped,
                segments_retired = report.segments_retired,
                bytes_moved = report.bytes_moved,
                bytes_freed = report.bytes_freed,
                ms = started.elapsed().as_millis() as u64,
                "segment compaction"
            ),
            Err(e) => tracing::error!(error = %e, "segment compaction failed"),
        }
    }

    /// Queues a dirty job for the dirty places no queued or running job will train: a queued job
    /// trains each of its places later, so with every upload so far; a running one only those
    /// uploads older than the job (ids and generations come from one sequence). Decided under a
    /// lock across nodes, so the debouncers of two nodes that took one upload each queue one job.
    fn enqueue_dirty(&self) -> Result<(), EngineError> {
        self.store
            .exclusive(ClusterLock::DirtyQueue, || self.enqueue_dirty_locked())?
    }

    fn enqueue_dirty_locked(&self) -> Result<(), EngineError> {
        let dirty = self.store.dirty_places()?;
        if dirty.is_empty() {
            return Ok(());
        }
        let active = if self.store.is_shared() {
            self.store.active_jobs()?
        } else {
            let mut ids: Vec<u64> = lock(&self.queue).queued.iter().copied().collect();
            ids.extend(*lock(&self.running));
            let mut jobs = Vec::new();
            for id in ids {
                jobs.extend(self.store.get_job(id)?);
            }
            jobs
        };
        let generations: HashMap<u64, u64> = dirty.iter().copied().collect();
        let mut covered = HashSet::new();
        for job in active {
            let live = match job.state {
                JobState::Queued => true,
                JobState::Running => !job.cancel_requested,
                _ => false,
            };
            if !live {
                continue;
            }
            for place in job.places {
                let newer = generations.get(&place).is_some_and(|&g| job.id > g);
                if job.state == JobState::Queued || newer {
                    covered.insert(place);
                }
            }
        }
        let places: Vec<u64> = dirty
            .into_iter()
            .map(|(p, _)| p)
            .filter(|p| !covered.contains(p))
            .collect();
        if !places.is_empty() {
            let job = self.enqueue(JobKind::Dirty, places, None)?;
            tracing::info!(
                job = job.id,
                places = job.places.len(),
                "queued training of dirty places"
            );
        }
        Ok(())
    }

    fn worker_loop(&self) {
        loop {
            let next = if self.store.is_shared() {
                match self.next_claimed_job() {
                    Some(id) => id,
                    None => return,
                }
            } else {
                let mut queue = lock(&self.queue);
                loop {
                    if queue.shutdown {
                        return;
                    }
                    if let Some(id) = queue.queued.pop_front() {
                        *lock(&self.running) = Some(id);
                        break id;
                    }
                    queue = match self.wake.wait_timeout(queue, Duration::from_secs(3600)) {
                        Ok((g, _)) => g,
                        Err(poisoned) => poisoned.into_inner().0,
                    };
                }
            };
            let ran = self.run_job(next);
            *lock(&self.running) = None;
            let lost = lock(&self.lost_leases).remove(&next);
            if !lost {
                if let Err(e) = self.store.release_job(next) {
                    tracing::warn!(job = next, error = %e, "cannot release the job's lease");
                }
            }
            if let Err(e) = ran {
                if lost {
                    tracing::warn!(job = next, error = %e, "job stopped after its lease was lost");
                    continue;
                }
                // An outage is not the job's fault: its lease runs out and a node resumes it.
                if matches!(e, EngineError::Store(StoreError::Unavailable(_))) {
                    tracing::warn!(job = next, error = %e, "job interrupted by a database outage");
                    continue;
                }
                tracing::error!(job = next, error = %e, "job failed");
                let _records = lock(&self.job_records);
                if let Ok(Some(mut job)) = self.store.get_job(next) {
                    job.state = JobState::Failed;
                    job.error = Some(e.to_string());
                    job.finished_at_ms = Some(now_ms());
                    if let Err(e) = self.store.compact_job(&job) {
                        tracing::error!(job = next, error = %e, "cannot record the job failure");
                    }
                }
            }
        }
    }

    fn is_shutting_down(&self) -> bool {
        lock(&self.queue).shutdown
    }

    /// Whether the worker must leave job `id` now: at shutdown, or when another node took it.
    fn must_leave(&self, id: u64) -> bool {
        self.is_shutting_down() || self.lease_lost(id)
    }

    fn run_job(&self, id: u64) -> Result<(), EngineError> {
        let job = {
            let _records = lock(&self.job_records);
            let Some(mut job) = self.store.get_job(id)? else {
                return Ok(());
            };
            if job.state != JobState::Queued {
                return Ok(());
            }
            job.state = JobState::Running;
            job.started_at_ms.get_or_insert(now_ms());
            self.store.put_job(&job)?;
            job
        };
        metrics::counter!("placerec_jobs_started_total").increment(1);
        tracing::info!(
            job = id,
            places = job.places.len(),
            done = job.done_places.len(),
            "job started"
        );
        let done: HashSet<u64> = job.done_places.iter().copied().collect();
        let todo: Vec<u64> = job
            .places
            .iter()
            .copied()
            .filter(|p| !done.contains(p))
            .collect();
        // A cancel requested before a restart still holds.
        let mut cancelled = job.cancel_requested;
        let started = Instant::now();
        let mut last_publish = started;
        let mut publishes = 0usize;
        let progress = ProgressFlush::new();
        let flush_failed: Mutex<Option<StoreError>> = Mutex::new(None);
        // Polled between the solver steps and scene reads of a place: a cancel or shutdown waits
        // for one step of the current place, not for the whole place.
        let stop = || {
            if let Err(e) = progress.flush_if_due(&self.store) {
                *lock(&flush_failed) = Some(e);
                return true;
            }
            self.must_leave(id) || lock(&self.cancel).contains(&id)
        };
        let mut profile = JobProfile::default();
        let mut next = 0;
        while next < todo.len() {
            if cancelled || lock(&self.cancel).remove(&id) {
                cancelled = true;
                break;
            }
            if self.must_leave(id) {
                return self.requeue_at_shutdown(id);
            }
            let params = self.train_params(job.lambda);
            let (pool, width) = self.training_pool();
            // One place at a time on the bounded pool: cancels and the width are checked per place.
            let size = if width == 1 {
                1
            } else {
                width * PLACES_PER_TRAINING_THREAD
            };
            let batch = &todo[next..(next + size).min(todo.len())];
            next += batch.len();
            profile.widest = profile.widest.max(width);
            // A place is counted (and flushed when due) on the thread that trained it, the moment
            // it is written, so a long place does not hold the progress of the others of its
            // batch; its templates are fused and projected there too, and put into the cache here,
            // on the job thread (see `insert_templates`).
            let train = |place: u64| -> Result<(u64, PlaceOutcome), Halt> {
                let place_started = Instant::now();
                let mut outcome = PlaceOutcome::default();
                // The debouncer queues a dirty job while another job may still be training the
                // same places (seeding, then "retrain all"): whatever that job trained since is
                // current, so it is counted as done here rather than trained a second time.
                let clean = job.kind == JobKind::Dirty
                    && self
                        .store
                        .dirty_generation(place)
                        .map_err(Halt::Store)?
                        .is_none();
                if clean {
                    self.store
                        .record_job_place(id, place, None)
                        .map_err(Halt::Store)?;
                    progress
                        .place_written(&self.store, place_started.elapsed())
                        .map_err(Halt::Store)?;
                    outcome.already_clean = true;
                    return Ok((place, outcome));
                }
                match train::train_place(&self.store, place, &params, pool, Some(id), &stop) {
                    Ok(train::Trained::Model(_, templates, cost)) => {
                        let caching = Instant::now();
                        outcome.cache = Cached::Set(self.prepare_templates(place, templates));
                        outcome.caching = caching.elapsed();
                        outcome.cost = Some(cost);
                    }
                    Ok(train::Trained::Nothing) => outcome.cache = Cached::Remove,
                    Err(TrainError::Store(e)) => return Err(Halt::Store(e)),
                    // Abandoned mid-place: nothing of it was written, so it is neither done nor failed.
                    Err(TrainError::Cancelled) => return Err(Halt::Stopped),
                    Err(e) => {
                        tracing::warn!(job = id, place, error = %e, "place failed to train");
                        self.store
                            .record_job_place(id, place, Some(&e.to_string()))
                            .map_err(Halt::Store)?;
                    }
                }
                let counting = Instant::now();
                progress
                    .place_written(&self.store, place_started.elapsed())
                    .map_err(Halt::Store)?;
                outcome.counting = counting.elapsed();
                Ok((place, outcome))
            };
            let results: Vec<_> = if width == 1 {
                batch.iter().map(|&place| train(place)).collect()
            } else {
                pool.install(|| batch.par_iter().map(|&place| train(place)).collect())
            };
            // Every place of the batch that was written is cached before a store error or a stop
            // is acted on, so the cache never lags the stored models.
            let mut store_error = None;
            let mut stopped = false;
            for result in results {
                match result {
                    Ok((place, mut outcome)) => {
                        let caching = Instant::now();
                        match std::mem::take(&mut outcome.cache) {
                            Cached::Set(templates) => {
                                self.insert_templates(place, templates);
                                profile.changed = true;
                            }
                            Cached::Remove => {
                                self.cache.remove(place);
                                profile.changed = true;
                            }
                            Cached::Keep => {}
                        }
                        outcome.caching += caching.elapsed();
                        profile.add(&outcome);
                    }
                    Err(Halt::Stopped) => stopped = true,
                    Err(Halt::Store(e)) => {
                        store_error.get_or_insert(e);
                    }
                }
            }
            if let Some(e) = store_error {
                return Err(e.into());
            }
            if stopped {
                if let Some(e) = lock(&flush_failed).take() {
                    return Err(e.into());
                }
                if self.must_leave(id) {
                    return self.requeue_at_shutdown(id);
                }
                cancelled = true;
                break;
            }
            if last_publish.elapsed() >= self.publish_interval() {
                let building = Instant::now();
                self.rebuild_index()?;
                profile.publishing += building.elapsed();
                publishes += 1;
                last_publish = Instant::now();
            }
        }
        let trained_at = Instant::now();
        // A dirty job that found every place already trained changed nothing the index or the
        // fusion is built from, and at 10,000 places a rebuild costs seconds of both cores.
        let unchanged = job.kind == JobKind::Dirty && !profile.changed;
        if !unchanged {
            self.learn_fusion()?;
        }
        let fused_at = Instant::now();
        if !unchanged {
            self.rebuild_and_calibrate()?;
        }
        let built_at = Instant::now();
        // A FOMP solve costs about 25 s of two cores at 100 places: a job learns the weights when
        // it covers every place (as HALGE measures its map mean) or none were learned yet, and a
        // partial (e.g. one upload's dirty) job keeps the stored ones.
        let learn_fomp = read_lock(&self.fomp).learned.is_none() || {
            let in_job: HashSet<u64> = job.places.iter().copied().collect();
            self.store.place_ids()?.iter().all(|p| in_job.contains(p))
        };
        self.refresh_panorama(learn_fomp)?;
        let panorama_at = Instant::now();
        let mode = self.runtime().rerank;
        if mode != RerankMode::None && !cancelled && !self.rerank_phase(id, mode, &job.places)? {
            if self.must_leave(id) {
                return self.requeue_at_shutdown(id);
            }
            cancelled = true;
        }
        if self.runtime().verify != VerifyMode::Off
            && !cancelled
            && !self.feature_phase(id, &job.places)?
        {
            if self.must_leave(id) {
                return self.requeue_at_shutdown(id);
            }
            cancelled = true;
        }
        // A cancel that arrived after the last place has nothing left to stop.
        lock(&self.cancel).remove(&id);
        if self.lease_lost(id) {
            return Ok(());
        }
        let _records = lock(&self.job_records);
        let mut job = self.store.get_job(id)?.unwrap_or(job);
        let mut outcome = if cancelled {
            job.cancel_requested = true;
            JobState::Cancelled
        } else {
            JobState::Succeeded
        };
        if outcome == JobState::Succeeded && !job.failures.is_empty() {
            outcome = JobState::Failed;
            job.error = Some(format!("{} place(s) failed to train", job.failures.len()));
        }
        job.state = outcome;
        job.finished_at_ms = Some(now_ms());
        // Folds the progress rows into the record, removes them and flushes the last places' models.
        self.store.compact_job(&job)?;
        tracing::info!(
            job = id,
            places = profile.places,
            places_ms = trained_at.duration_since(started).as_millis(),
            read_ms = profile.read.as_millis(),
            solve_ms = profile.solve.as_millis(),
            write_ms = profile.write.as_millis(),
            counting_ms = profile.counting.as_millis(),
            caching_ms = profile.caching.as_millis(),
            publishing_ms = profile.publishing.as_millis(),
            publishes_during = publishes,
            widest = profile.widest,
            already_clean = profile.already_clean,
            fusion_ms = fused_at.duration_since(trained_at).as_millis(),
            final_build_ms = built_at.duration_since(fused_at).as_millis(),
            panorama_ms = panorama_at.duration_since(built_at).as_millis(),
            rerank_ms = panorama_at.elapsed().as_millis(),
            total_ms = started.elapsed().as_millis(),
            "job timing"
        );
        metrics::counter!("placerec_jobs_finished_total", "state" => outcome.as_str()).increment(1);
        tracing::info!(job = id, state = outcome.as_str(), "job finished");
        Ok(())
    }

    /// Leaves a running job for the next start: queued again, its finished places recorded
    /// (`put_job` flushes them), the index published with what it trained so far.
    fn requeue_at_shutdown(&self, id: u64) -> Result<(), EngineError> {
        // A job another node claimed is that node's to record.
        if !self.lease_lost(id) {
            self.update_job(id, |job| job.state = JobState::Queued)?;
        }
        self.rebuild_index()?;
        Ok(())
    }

    /// Applies `change` to the stored record of job `id` (progress merged) and writes it durably.
    fn update_job(&self, id: u64, change: impl FnOnce(&mut JobRecord)) -> Result<(), EngineError> {
        let _records = lock(&self.job_records);
        if let Some(mut job) = self.store.get_job(id)? {
            change(&mut job);
            self.store.put_job(&job)?;
        }
        Ok(())
    }

    /// Waits (blocking) until no job is queued or running, or `timeout` passes; `true` if idle.
    pub fn wait_idle(&self, timeout: Duration) -> Result<bool, EngineError> {
        let deadline = Instant::now() + timeout;
        loop {
            let counts = self.job_counts()?;
            let pending_upload = lock(&self.queue).last_upload.is_some();
            if counts.queued == 0 && counts.running == 0 && !pending_upload {
                return Ok(true);
            }
            if Instant::now() >= deadline {
                return Ok(false);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recognize::FrameCalibration;
    use crate::store::NewScene;

    fn engine(debounce_ms: u64) -> Result<Arc<Engine>, EngineError> {
        engine_on(Arc::new(Store::temporary()?), debounce_ms)
    }

    fn engine_on(store: Arc<Store>, debounce_ms: u64) -> Result<Arc<Engine>, EngineError> {
        engine_with(store, debounce_ms, ScenePolicy::default())
    }

    fn engine_with(
        store: Arc<Store>,
        debounce_ms: u64,
        scenes: ScenePolicy,
    ) -> Result<Arc<Engine>, EngineError> {
        engine_from(store, test_config(debounce_ms, scenes))
    }

    fn test_config(debounce_ms: u64, scenes: ScenePolicy) -> EngineConfig {
        EngineConfig {
            descriptor: DescriptorConfig::default(),
            frames_per_scene: 1,
            max_iter: 500,
            debounce: Duration::from_millis(debounce_ms),
            train_threads: 1,
            train_threads_idle: 1,
            query_quiet: Duration::from_secs(1),
            hub: HubConfig::default(),
            calibration: LeaveOneOutConfig::default(),
            scenes,
            rerank: RerankTraining::default(),
            panorama: crate::features::panorama::PanoramaConfig::default(),
            exact_rows: RowPrecision::F32,
            verify: verify::VerifyConfig::default(),
            cluster: ClusterConfig::default(),
        }
    }

    fn engine_from(store: Arc<Store>, config: EngineConfig) -> Result<Arc<Engine>, EngineError> {
        let runtime = RuntimeSettings {
            gamma: 0.9,
            lambda: 1.0,
            threshold: 0.5,
            margin: 0.0,
            acceptance: Acceptance::default(),
            target_precision: DEFAULT_TARGET_PRECISION,
            rerank: RerankMode::None,
            rerank_shortlist: DEFAULT_RERANK_SHORTLIST,
            verify: VerifyMode::Off,
            verify_top_n: DEFAULT_VERIFY_TOP_N,
            geo: GeoParams::default(),
        };
        Engine::open(store, config, runtime)
    }

    /// A deterministic pseudo-random unit descriptor.
    fn descriptor(seed: u64, len: usize) -> Vec<f32> {
        let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        let mut v: Vec<f32> = (0..len)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state % 1000) as f32 / 1000.0
            })
            .collect();
        crate::features::l2_normalise(&mut v);
        v
    }

    #[test]
    fn a_database_keeps_the_prenormalisation_its_scenes_were_described_with(
    ) -> Result<(), EngineError> {
        let dir = tempfile::tempdir().map_err(|e| EngineError::Invalid(e.to_string()))?;
        {
            // A new database records the setting it was first opened with.
            let store = Arc::new(Store::open(dir.path())?);
            let engine = engine_on(Arc::clone(&store), 60_000)?;
            assert_eq!(engine.descriptor().prenormalise, Prenormalise::Clahe);
            assert_eq!(
                store.meta_json::<Prenormalise>(PRENORMALISE_KEY)?,
                Some(Prenormalise::Clahe)
            );
        }
        // A later setting does not change it.
        let store = Arc::new(Store::open(dir.path())?);
        let wanted = Prenormalise::None;
        assert_eq!(recorded_prenormalise(&store, wanted)?, Prenormalise::Clahe);
        // A database recorded as described without it (what migration 0005 writes) stays so.
        store.put_meta_json(PRENORMALISE_KEY, &Prenormalise::None)?;
        let engine = engine_on(store, 60_000)?;
        assert_eq!(engine.descriptor().prenormalise, Prenormalise::None);
        Ok(())
    }

    /// A map of `places` places seen in two conditions, one frame per scene, whose frames have a
    /// HOG and an LBP block: place p's HOG block is its own pattern, its LBP block that of place
    /// `(p + 1) % places`, so the two modalities disagree on which place a frame shows.
    /// HOG + LBP frames of one frame per scene; every template kept, every answer accepted.
    fn two_modality_config() -> (EngineConfig, RuntimeSettings) {
        use crate::features::DescriptorKind;
        let config = EngineConfig {
            descriptor: DescriptorConfig::with_kinds(&[DescriptorKind::Hog, DescriptorKind::Lbp]),
            frames_per_scene: 1,
            max_iter: 500,
            debounce: Duration::from_secs(60),
            train_threads: 1,
            train_threads_idle: 1,
            query_quiet: Duration::from_secs(1),
            hub: HubConfig::default(),
            calibration: LeaveOneOutConfig::default(),
            scenes: ScenePolicy::default(),
            rerank: RerankTraining::default(),
            panorama: crate::features::panorama::PanoramaConfig::default(),
            exact_rows: RowPrecision::F32,
            verify: verify::VerifyConfig::default(),
            cluster: ClusterConfig::default(),
        };
        let runtime = RuntimeSettings {
            gamma: 1.0,
            lambda: 1.0,
            threshold: -1.0,
            margin: 0.0,
            acceptance: Acceptance::Threshold,
            target_precision: DEFAULT_TARGET_PRECISION,
            rerank: RerankMode::None,
            rerank_shortlist: DEFAULT_RERANK_SHORTLIST,
            verify: VerifyMode::Off,
            verify_top_n: DEFAULT_VERIFY_TOP_N,
            geo: GeoParams::default(),
        };
        (config, runtime)
    }

    /// A trained-to-be engine, its place ids and one query per place.
    type TwoModalityMap = (Arc<Engine>, Vec<u64>, Vec<Vec<f32>>);

    fn two_modality_map() -> Result<TwoModalityMap, EngineError> {
        let (config, runtime) = two_modality_config();
        let (hog, lbp) = (config.descriptor.hog.len(), config.descriptor.lbp.len());
        let engine = Engine::open(Arc::new(Store::temporary()?), config, runtime)?;
        let places = 6u64;
        let frame = |p: u64, condition: u64| -> Vec<f32> {
            let mut f = descriptor(1000 * p + condition, hog);
            f.extend(descriptor(
                7000 + 1000 * ((p + 1) % places) + condition,
                lbp,
            ));
            crate::features::l2_normalise(&mut f);
            f
        };
        let mut ids = Vec::new();
        for p in 0..places {
            let id = engine.store().create_place(&format!("p{p}"), &[])?.id;
            for c in 0..2 {
                engine.store().add_scene(NewScene {
                    place: id,
                    condition: format!("c{c}"),
                    captured_at: None,
                    landmarks: Vec::new(),
                    descriptors: vec![frame(p, c)],
                    frame_sizes: Vec::new(),
                    raw_frames: Vec::new(),
                    label_maps: Vec::new(),
                    projection: crate::store::Projection::Perspective,
                    depth_maps: Vec::new(),
                    panorama_views: None,
                    location: None,
                })?;
            }
            ids.push(id);
        }
        // Queries: place p's HOG block with the LBP block of place p + 2.
        let queries = (0..places)
            .map(|p| {
                let mut f = descriptor(1000 * p, hog);
                f.extend(descriptor(7000 + 1000 * ((p + 3) % places), lbp));
                crate::features::l2_normalise(&mut f);
                f
            })
            .collect();
        Ok((engine, ids, queries))
    }

    fn answers(engine: &Engine, queries: &[Vec<f32>]) -> Result<Vec<(u64, f32)>, EngineError> {
        let policy = engine.runtime().answer_policy();
        queries
            .iter()
            .map(|q| {
                let a = crate::recognize::answer_burst(
                    &engine.snapshot(),
                    std::slice::from_ref(q),
                    None,
                    engine.frame_len(),
                    1,
                    5,
                    &policy,
                )?;
                let best = a
                    .best
                    .ok_or_else(|| EngineError::Invalid("no answer".into()))?;
                Ok((best.place, best.cosine))
            })
            .collect()
    }

    #[test]
    fn pinned_fusion_weights_decide_which_modality_the_queries_follow() -> Result<(), EngineError> {
        let (engine, ids, queries) = two_modality_map()?;
        let job = engine.enqueue_retrain(None, None)?;
        engine.start()?;
        wait_final(engine.store(), job.id, Duration::from_secs(60))?;
        assert_eq!(engine.fusion().1.source, "equal");
        assert!(engine.snapshot().frame_transform().is_none());
        let pin = |weights: Vec<f64>| FusionSettings {
            mode: FusionMode::Pinned,
            labels: fusion::FusionLabels::Conditions,
            weights: Some(weights),
        };
        // HOG only: every query finds its own place, at the HOG cosine of its best template.
        engine.set_fusion(pin(vec![1.0, 0.0]))?;
        assert_eq!(engine.fusion().1.source, "pinned");
        let hog_len = engine.descriptor().hog.len();
        for (p, (place, cosine)) in answers(&engine, &queries)?.into_iter().enumerate() {
            assert_eq!(place, ids[p], "query {p} under HOG only");
            let q = &queries[p][..hog_len];
            let best = (0..2)
                .map(|c| {
                    let t = descriptor(1000 * p as u64 + c, hog_len);
                    let dot: f64 = q
                        .iter()
                        .zip(&t)
                        .map(|(a, b)| f64::from(*a) * f64::from(*b))
                        .sum();
                    let n = |v: &[f32]| v.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
                    dot / (n(q) * n(&t))
                })
                .fold(f64::MIN, f64::max);
            assert!(
                (f64::from(cosine) - best).abs() < 1e-4,
                "{cosine} vs {best}"
            );
        }
        // LBP only: the queries follow their LBP block (place p + 3 carries it as p + 2's).
        engine.set_fusion(pin(vec![0.0, 1.0]))?;
        let exact = answers(&engine, &queries)?;
        for (p, (place, _)) in exact.iter().enumerate() {
            assert_eq!(*place, ids[(p + 2) % ids.len()], "query {p} under LBP only");
        }
        // The compact two-stage search scores the same fused rows: with a shortlist of every
        // place (unprojected int8 rows, re-ranked in f32), it answers exactly as the exact scan.
        engine.set_compact_policy(CompactPolicy {
            min_templates: 0,
            config: crate::recognize::CompactConfig {
                projection_dim: None,
                int8: true,
                shortlist: 50,
                ..Default::default()
            },
        })?;
        assert!(engine.snapshot().compact_config().is_some());
        for ((a, ca), (b, cb)) in answers(&engine, &queries)?.iter().zip(&exact) {
            assert_eq!(a, b);
            assert!((ca - cb).abs() < 1e-5, "{ca} vs {cb}");
        }
        // A restart answers with the same fusion.
        let store = Arc::clone(engine.store());
        engine.shutdown();
        drop(engine);
        let (config, runtime) = two_modality_config();
        let reopened = Engine::open(store, config, runtime)?;
        for (p, (place, _)) in answers(&reopened, &queries)?.into_iter().enumerate() {
            assert_eq!(
                place,
                ids[(p + 2) % ids.len()],
                "query {p} after the restart"
            );
        }
        // Bad weights change nothing and name the field.
        let err = reopened.set_fusion(pin(vec![0.5, 0.6])).unwrap_err();
        assert!(err.to_string().contains("fusion.weights"), "{err}");
        assert_eq!(reopened.fusion().1.weights, vec![0.0, 1.0]);
        // Off again: the stored descriptors as they are.
        reopened.set_fusion(FusionSettings::default())?;
        assert!(reopened.snapshot().frame_transform().is_none());
        Ok(())
    }

    #[test]
    fn learned_fusion_weights_come_from_the_map_at_retrain() -> Result<(), EngineError> {
        let (engine, _, _) = two_modality_map()?;
        engine.set_fusion(FusionSettings {
            mode: FusionMode::Learned,
            ..FusionSettings::default()
        })?;
        assert!(engine
            .fusion()
            .1
            .note
            .unwrap_or_default()
            .contains("not learned"));
        let job = engine.enqueue_retrain(None, None)?;
        engine.start()?;
        wait_final(engine.store(), job.id, Duration::from_secs(60))?;
        let (_, in_use) = engine.fusion();
        assert_eq!(in_use.source, "learned", "{in_use:?}");
        assert_eq!(in_use.weights.len(), 2);
        assert!((in_use.weights.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        let stored: Option<LearnedWeights> = engine.store().meta_json(LEARNED_FUSION_KEY)?;
        assert_eq!(
            stored.map(|l| (l.weights, l.samples)),
            Some((in_use.weights.clone(), 12))
        );
        let transform = engine
            .snapshot()
            .frame_transform()
            .map(|t| t.weights.clone());
        assert_eq!(transform, Some(in_use.weights));
        Ok(())
    }

    fn seed_places(engine: &Engine, places: u64, scenes: u64) -> Result<Vec<u64>, EngineError> {
        let len = engine.frame_len();
        let mut ids = Vec::new();
        for p in 0..places {
            let id = engine.store().create_place(&format!("p{p}"), &[])?.id;
            for s in 0..scenes {
                engine.store().add_scene(one_frame_scene(
                    id,
                    &format!("c{s}"),
                    p * 100 + s,
                    len,
                ))?;
            }
            ids.push(id);
        }
        Ok(ids)
    }

    /// A scene of one frame whose descriptor is `descriptor(seed, len)`.
    fn one_frame_scene(place: u64, condition: &str, seed: u64, len: usize) -> NewScene {
        NewScene {
            place,
            condition: condition.to_owned(),
            captured_at: None,
            landmarks: Vec::new(),
            descriptors: vec![descriptor(seed, len)],
            frame_sizes: Vec::new(),
            raw_frames: Vec::new(),
            label_maps: Vec::new(),
            projection: crate::store::Projection::Perspective,
            depth_maps: Vec::new(),
            panorama_views: None,
            location: None,
        }
    }

    /// The stored model of `place`, which a test expects to be trained.
    fn stored_model(store: &Store, place: u64) -> Result<ModelRecord, EngineError> {
        store
            .get_model(place)?
            .ok_or(EngineError::Invalid(format!("place {place} has no model")))
    }

    /// A started engine whose `places` places (of `scenes` scenes each) one retrain has trained.
    fn trained_engine(places: u64, scenes: u64) -> Result<(Arc<Engine>, Vec<u64>), EngineError> {
        let engine = engine(60_000)?;
        let ids = seed_places(&engine, places, scenes)?;
        engine.enqueue_retrain(None, None)?;
        engine.start()?;
        assert!(engine.wait_idle(Duration::from_secs(30))?);
        Ok((engine, ids))
    }

    /// An engine whose training widens to two threads once no query has come for `quiet`.
    fn wide_engine(quiet: Duration) -> Result<Arc<Engine>, EngineError> {
        let mut config = test_config(60_000, ScenePolicy::default());
        config.train_threads_idle = 2;
        config.query_quiet = quiet;
        engine_from(Arc::new(Store::temporary()?), config)
    }

    /// Waits (up to 60 s) until the engine is idle and returns job `id`'s record.
    fn finished_job(engine: &Engine, id: u64) -> Result<JobRecord, EngineError> {
        if !engine.wait_idle(Duration::from_secs(60))? {
            return Err(EngineError::Invalid(format!(
                "job {id} still running after 60 s"
            )));
        }
        engine
            .store()
            .get_job(id)?
            .ok_or(EngineError::Invalid(format!("job {id} lost")))
    }

    #[test]
    fn a_quiet_service_trains_on_every_core_and_learns_the_same_models() -> Result<(), EngineError>
    {
        let bounded = engine_on(Arc::new(Store::temporary()?), 60_000)?;
        let wide = wide_engine(Duration::from_millis(200))?;
        assert_eq!(bounded.training_threads(), 1, "no wider pool asked for");
        assert_eq!(wide.training_threads(), 2, "no query yet: the wide pool");
        wide.note_query();
        assert_eq!(wide.training_threads(), 1, "a query narrows training");
        std::thread::sleep(Duration::from_millis(300));
        assert_eq!(wide.training_threads(), 2, "quiet again: wide");
        // 37 places: batches of 8 on the wide pool, the last one short.
        let ids = seed_places(&bounded, 37, 3)?;
        assert_eq!(seed_places(&wide, 37, 3)?, ids);
        for engine in [&bounded, &wide] {
            let job = engine.enqueue_retrain(None, None)?;
            engine.start()?;
            let job = finished_job(engine, job.id)?;
            assert_eq!(job.state, JobState::Succeeded);
            assert_eq!(job.done_places.len(), ids.len());
        }
        for &place in &ids {
            let model = |e: &Engine| {
                e.store()
                    .get_model(place)?
                    .map(|m| (m.scene_ids, m.rho, m.kept))
                    .ok_or(EngineError::Invalid(format!("no model of {place}")))
            };
            assert_eq!(model(&bounded)?, model(&wide)?, "place {place}");
            assert_eq!(
                bounded.snapshot().templates_of(place),
                wide.snapshot().templates_of(place)
            );
        }
        assert_eq!(bounded.snapshot().len(), wide.snapshot().len());
        bounded.shutdown();
        wide.shutdown();
        Ok(())
    }

    /// A rebuild holds `cache_writer` while it waits for the training pool's threads; a training
    /// thread that took `cache_writer` itself (putting a place into the cache) used to deadlock
    /// the two (found by schemathesis: a DELETE of a place during a job never answered).
    #[test]
    fn rebuilds_during_a_wide_job_do_not_deadlock() -> Result<(), EngineError> {
        let engine = wide_engine(Duration::from_secs(1))?;
        let ids = seed_places(&engine, 300, 3)?;
        engine.enqueue_retrain(None, None)?;
        engine.start()?;
        let (done, finished) = std::sync::mpsc::channel();
        let rebuilding = Arc::clone(&engine);
        std::thread::spawn(move || {
            let started = Instant::now();
            let mut rebuilds = 0usize;
            while started.elapsed() < Duration::from_secs(3) {
                // A place that does not exist: only the rebuild matters here.
                if rebuilding.forget_place(u64::MAX).is_err() {
                    break;
                }
                rebuilds += 1;
            }
            let idle = rebuilding.wait_idle(Duration::from_secs(60));
            let _ = done.send((rebuilds, idle.ok()));
        });
        let (rebuilds, idle) = finished
            .recv_timeout(Duration::from_secs(90))
            .map_err(|_| EngineError::Invalid("deadlocked: no answer within 90 s".into()))?;
        assert!(rebuilds > 0);
        assert_eq!(idle, Some(true), "the job finished");
        assert_eq!(engine.snapshot().places(), ids.len());
        engine.shutdown();
        Ok(())
    }

    #[test]
    fn a_job_fits_stores_and_publishes_the_calibration() -> Result<(), EngineError> {
        let store = Arc::new(Store::temporary()?);
        let engine = engine_on(Arc::clone(&store), 60_000)?;
        assert!(
            engine.calibration_snapshot().is_none(),
            "nothing trained yet"
        );
        seed_places(&engine, 20, 3)?;
        engine.enqueue_retrain(None, None)?;
        engine.start()?;
        assert!(engine.wait_idle(Duration::from_secs(30))?);
        let fitted = engine
            .calibration_snapshot()
            .ok_or(EngineError::Invalid("no calibration after a job".into()))?;
        // f = 1: one calibration, one sample per kept template of a place keeping two or more.
        assert_eq!(fitted.by_frames.len(), 1);
        let samples = fitted.by_frames[0].samples;
        let kept = engine.snapshot().len();
        assert!(samples > 0 && samples <= kept, "{samples} of {kept}");
        assert_eq!(
            engine.snapshot().calibration(),
            Some(fitted.as_ref()),
            "published with the index"
        );
        engine.shutdown();
        drop(engine);
        // JSON keeps floats to within their last bit (serde_json without float_roundtrip), so a
        // stored calibration is compared by what it answers.
        let same = |a: &MapCalibration, b: &MapCalibration| {
            a.by_frames.len() == b.by_frames.len()
                && a.by_frames.iter().zip(&b.by_frames).all(|(x, y)| {
                    (x.frames, x.samples, x.correct, &x.fallback)
                        == (y.frames, y.samples, y.correct, &y.fallback)
                        && (0..=20).all(|i| {
                            let share = i as f32 / 20.0;
                            let conf = |c: &FrameCalibration| {
                                c.calibration.as_ref().map_or(0.0, |c| c.confidence(share))
                            };
                            (conf(x) - conf(y)).abs() < 1e-5
                        })
                })
        };
        // A restart answers with the stored calibration.
        let reopened = engine_on(Arc::clone(&store), 60_000)?;
        let stored = reopened
            .calibration_snapshot()
            .ok_or(EngineError::Invalid("calibration lost at restart".into()))?;
        assert!(same(&stored, &fitted));
        reopened.shutdown();
        drop(reopened);
        // A map trained before calibration existed (here: one whose record no longer reads) is
        // calibrated when it is opened.
        store.put_meta_json(CALIBRATION_KEY, &"an older format")?;
        let upgraded = engine_on(Arc::clone(&store), 60_000)?;
        let refitted = upgraded
            .calibration_snapshot()
            .ok_or(EngineError::Invalid("no calibration at open".into()))?;
        assert!(same(&refitted, &fitted));
        upgraded.shutdown();
        Ok(())
    }

    #[test]
    fn queued_job_cancels_and_a_later_one_trains_and_publishes() -> Result<(), EngineError> {
        let engine = engine(60_000)?;
        let ids = seed_places(&engine, 3, 3)?;
        let cancelled = engine.enqueue_retrain(None, None)?;
        let cancelled = engine.cancel_job(cancelled.id)?.map(|j| j.state);
        assert_eq!(cancelled, Some(JobState::Cancelled));
        let before = engine.snapshot();
        assert!(before.is_empty());
        let job = engine.enqueue_retrain(Some(ids[..2].to_vec()), Some(0.5))?;
        engine.start()?;
        assert!(engine.wait_idle(Duration::from_secs(30))?);
        let done = engine
            .store()
            .get_job(job.id)?
            .map(|j| (j.state, j.done_places.len()));
        assert_eq!(done, Some((JobState::Succeeded, 2)));
        // The old snapshot is untouched; the new one holds only the trained places.
        assert!(before.is_empty());
        let after = engine.snapshot();
        assert_eq!(after.places(), 2);
        assert!(engine.store().get_model(ids[2])?.is_none());
        assert_eq!(
            engine.store().get_model(ids[0])?.map(|m| m.lambda),
            Some(0.5)
        );
        engine.shutdown();
        Ok(())
    }

    #[test]
    fn a_place_named_twice_is_trained_once_and_counted_once() -> Result<(), EngineError> {
        let engine = engine(60_000)?;
        let ids = seed_places(&engine, 2, 2)?;
        let job = engine.enqueue_retrain(Some(vec![ids[1], ids[0], ids[1]]), None)?;
        assert_eq!(job.places, vec![ids[1], ids[0]]);
        engine.start()?;
        let record = finished_job(&engine, job.id)?;
        assert_eq!(record.state, JobState::Succeeded);
        assert_eq!(sorted(record.done_places), sorted(ids));
        engine.shutdown();
        Ok(())
    }

    fn sorted(mut ids: Vec<u64>) -> Vec<u64> {
        ids.sort_unstable();
        ids
    }

    #[test]
    fn a_job_over_many_places_records_every_place_once() -> Result<(), EngineError> {
        let engine = engine(60_000)?;
        // More than two flush batches, plus a place deleted before the job reaches it.
        let mut ids = seed_places(&engine, 2 * PROGRESS_FLUSH_PLACES as u64 + 7, 1)?;
        let deleted = 424_242;
        ids.push(deleted);
        let job = engine.enqueue(JobKind::Retrain, ids.clone(), None)?;
        engine.start()?;
        assert!(engine.wait_idle(Duration::from_secs(60))?);
        let record = engine
            .store()
            .get_job(job.id)?
            .ok_or(EngineError::Invalid("job lost".into()))?;
        assert_eq!(record.state, JobState::Succeeded, "{:?}", record.error);
        assert_eq!(record.done_places.len(), ids.len());
        assert_eq!(sorted(record.done_places), sorted(ids.clone()));
        // Folded into the record at the end: no progress rows left behind.
        assert!(engine.store().job_progress(job.id)?.is_empty());
        for &place in &ids[..ids.len() - 1] {
            assert!(engine.store().get_model(place)?.is_some(), "place {place}");
        }
        assert_eq!(engine.snapshot().places(), ids.len() - 1);
        engine.shutdown();
        Ok(())
    }

    #[test]
    fn an_interrupted_job_resumes_only_its_unrecorded_places() -> Result<(), EngineError> {
        let store = Arc::new(Store::temporary()?);
        let first = engine_on(Arc::clone(&store), 60_000)?;
        let ids = seed_places(&first, 10, 2)?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .map_err(|e| EngineError::Pool(e.to_string()))?;
        // Trained once outside any job (lambda 1), so no place is dirty and only the job trains.
        let initial = first.train_params(None);
        for &place in &ids {
            train::train_place(&store, place, &initial, &pool, None, &|| false)?;
        }
        drop(first);
        // The state a kill leaves: the job `running`, its first 4 places recorded (with their models, by
        // lambda 0.25 here to tell them apart), the rest not.
        let job = JobRecord {
            state: JobState::Running,
            started_at_ms: Some(now_ms()),
            ..JobRecord::queued(
                store.new_job_id()?,
                JobKind::Retrain,
                ids.clone(),
                Some(0.5),
            )
        };
        store.put_job(&job)?;
        let earlier = TrainParams {
            lambda: 0.25,
            ..initial
        };
        for &place in &ids[..4] {
            train::train_place(&store, place, &earlier, &pool, Some(job.id), &|| false)?;
        }
        store.flush()?;

        let engine = engine_on(Arc::clone(&store), 60_000)?;
        engine.start()?;
        assert!(engine.wait_idle(Duration::from_secs(60))?);
        let record = store
            .get_job(job.id)?
            .ok_or(EngineError::Invalid("job lost".into()))?;
        assert_eq!(
            (record.state, record.resumed),
            (JobState::Succeeded, 1),
            "{record:?}"
        );
        assert_eq!(sorted(record.done_places), sorted(ids.clone()));
        let lambdas: Vec<Option<f64>> = ids
            .iter()
            .map(|&p| store.get_model(p).map(|m| m.map(|m| m.lambda)))
            .collect::<Result<_, _>>()?;
        let mut expected = vec![Some(0.25); 4];
        expected.extend(vec![Some(0.5); 6]);
        assert_eq!(lambdas, expected, "recorded places must not be retrained");
        assert_eq!(engine.snapshot().places(), 10);
        engine.shutdown();
        Ok(())
    }

    #[test]
    fn a_cancel_recorded_before_a_restart_is_honoured() -> Result<(), EngineError> {
        let store = Arc::new(Store::temporary()?);
        let engine = engine_on(Arc::clone(&store), 60_000)?;
        let ids = seed_places(&engine, 3, 1)?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .map_err(|e| EngineError::Pool(e.to_string()))?;
        // No dirty place left, so only the job could train.
        for &place in &ids {
            train::train_place(
                &store,
                place,
                &engine.train_params(None),
                &pool,
                None,
                &|| false,
            )?;
        }
        let mut job = engine.enqueue(JobKind::Retrain, ids, None)?;
        drop(engine);
        job.state = JobState::Running;
        job.cancel_requested = true;
        store.put_job(&job)?;
        let engine = engine_on(Arc::clone(&store), 60_000)?;
        engine.start()?;
        assert!(engine.wait_idle(Duration::from_secs(30))?);
        let record = store
            .get_job(job.id)?
            .map(|j| (j.state, j.done_places.len()));
        assert_eq!(record, Some((JobState::Cancelled, 0)));
        engine.shutdown();
        Ok(())
    }

    /// Env var naming the data directory of [`crash_child_trains_until_killed`].
    const CRASH_DIR_VAR: &str = "PLACEREC_TEST_CRASH_DIR";
    /// Places of the crash test, and how many the child reports done before it is killed.
    const CRASH_PLACES: u64 = 400;
    const CRASH_KILL_AT: usize = 100;

    /// The child half of [`kill_nine_mid_job_resumes_only_unrecorded_places`]: runs a retrain of every
    /// place in the given directory and prints the progress until killed. Does nothing when run normally.
    #[test]
    #[ignore = "run by kill_nine_mid_job_resumes_only_unrecorded_places as a child process"]
    fn crash_child_trains_until_killed() -> Result<(), EngineError> {
        let Some(dir) = std::env::var_os(CRASH_DIR_VAR) else {
            return Ok(());
        };
        let engine = engine_on(Arc::new(Store::open(std::path::Path::new(&dir))?), 60_000)?;
        let job = engine.enqueue_retrain(None, None)?;
        engine.start()?;
        // Bounded, so that a child whose parent died does not run on.
        let deadline = Instant::now() + Duration::from_secs(120);
        while Instant::now() < deadline {
            let Some(record) = engine.store().get_job(job.id)? else {
                break;
            };
            println!("crash-progress {}", record.done_places.len());
            if record.state.is_final() {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        Ok(())
    }

    /// Kills (SIGKILL) and reaps a child process when dropped, also when a test fails early.
    struct KillOnDrop(std::process::Child);

    impl Drop for KillOnDrop {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }

    /// Runs one ignored test of this binary as a child process (the side that gets killed), with
    /// `var` pointing it at `dir`; its stdout is piped for the progress lines.
    fn spawn_child_test(
        test: &str,
        var: &str,
        dir: &std::path::Path,
    ) -> Result<KillOnDrop, Box<dyn std::error::Error>> {
        let child = std::process::Command::new(std::env::current_exe()?)
            .args([
                "--exact",
                &format!("jobs::tests::{test}"),
                "--ignored",
                "--nocapture",
                "--test-threads=1",
            ])
            .env(var, dir)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()?;
        Ok(KillOnDrop(child))
    }

    /// kill -9 of a process in the middle of a job: the batched progress that survives covers at least
    /// every flushed batch, each place it records has the model trained in that job, and the resumed job
    /// trains exactly the places not recorded.
    #[test]
    fn kill_nine_mid_job_resumes_only_unrecorded_places() -> Result<(), Box<dyn std::error::Error>>
    {
        use std::io::BufRead;
        let dir = tempfile::tempdir()?;
        {
            let engine = engine_on(Arc::new(Store::open(dir.path())?), 60_000)?;
            seed_places(&engine, CRASH_PLACES, 1)?;
        }
        let mut child =
            spawn_child_test("crash_child_trains_until_killed", CRASH_DIR_VAR, dir.path())?;
        let stdout = child.0.stdout.take().ok_or("child stdout")?;
        let mut reported = 0;
        for line in std::io::BufReader::new(stdout).lines() {
            if let Some(done) = line?.strip_prefix("crash-progress ") {
                reported = done.parse()?;
                if reported >= CRASH_KILL_AT {
                    break;
                }
            }
        }
        drop(child); // SIGKILL: no destructor, no flush
        assert!(reported >= CRASH_KILL_AT, "child ended early at {reported}");

        let store = Arc::new(Store::open(dir.path())?);
        let interrupted = store
            .jobs()?
            .into_iter()
            .find(|j| j.state == JobState::Running)
            .ok_or("no running job after the kill")?;
        let recorded = interrupted.done_places.clone();
        assert!(
            recorded.len() >= PROGRESS_FLUSH_PLACES && recorded.len() < CRASH_PLACES as usize,
            "{} recorded of {reported} reported",
            recorded.len()
        );
        let started = interrupted.started_at_ms.ok_or("no start time")?;
        let mut models_at_kill = Vec::new();
        for &place in &recorded {
            let model = store
                .get_model(place)?
                .ok_or("recorded place without model")?;
            assert!(model.trained_at_ms >= started);
            models_at_kill.push(model);
        }

        // (Not `wait_idle`: the dirty marks of the untrained places hold it for the 60 s debounce.)
        let engine = engine_on(Arc::clone(&store), 60_000)?;
        engine.start()?;
        let deadline = Instant::now() + Duration::from_secs(120);
        let resumed = loop {
            let job = store.get_job(interrupted.id)?.ok_or("job lost")?;
            if job.state.is_final() || Instant::now() > deadline {
                break job;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        assert_eq!((resumed.state, resumed.resumed), (JobState::Succeeded, 1));
        assert_eq!(resumed.done_places.len(), CRASH_PLACES as usize);
        for model in &models_at_kill {
            // Same record, same training time: not trained again.
            assert_eq!(store.get_model(model.place)?.as_ref(), Some(model));
        }
        assert_eq!(store.models()?.len(), CRASH_PLACES as usize);
        engine.shutdown();
        Ok(())
    }

    /// A place of `scenes` near-duplicate scenes over 8 conditions: each condition a random base,
    /// each scene its base plus noise of relative size 1e-3 (cosine about 1 - 3e-7), which is what
    /// made the solve take minutes (hundreds of O(s^3) Newton steps).
    fn seed_near_duplicates(store: &Store, scenes: usize, len: usize) -> Result<u64, EngineError> {
        let place = store.create_place("parked robot", &[])?.id;
        let bases: Vec<Vec<f32>> = (0..8).map(|c| descriptor(9_000 + c, len)).collect();
        let scale = 1e-3 / (len as f32).sqrt();
        for i in 0..scenes {
            let noise = descriptor(10_000 + i as u64, len);
            let mut v: Vec<f32> = bases[i % 8]
                .iter()
                .zip(&noise)
                .map(|(b, n)| b + scale * (2.0 * n * (len as f32).sqrt() - 1.0))
                .collect();
            crate::features::l2_normalise(&mut v);
            store.add_scene(NewScene {
                place,
                condition: format!("c{}", i % 8),
                captured_at: None,
                landmarks: Vec::new(),
                descriptors: vec![v],
                frame_sizes: Vec::new(),
                raw_frames: Vec::new(),
                label_maps: Vec::new(),
                projection: crate::store::Projection::Perspective,
                depth_maps: Vec::new(),
                panorama_views: None,
                location: None,
            })?;
        }
        Ok(place)
    }

    /// Polls the stored job (not `wait_idle`: seeded places are dirty, which holds it for the
    /// debounce) until it reaches a final state or `timeout` passes.
    fn wait_final(store: &Store, job: u64, timeout: Duration) -> Result<JobRecord, EngineError> {
        let deadline = Instant::now() + timeout;
        loop {
            let record = store
                .get_job(job)?
                .ok_or(EngineError::Invalid("job lost".into()))?;
            if record.state.is_final() || Instant::now() >= deadline {
                return Ok(record);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Waits until `job` is running, then a little more so that its first place is mid-solve.
    fn wait_running(store: &Store, job: u64) -> Result<(), EngineError> {
        let deadline = Instant::now() + Duration::from_secs(30);
        while store.get_job(job)?.map(|j| j.state) != Some(JobState::Running) {
            if Instant::now() >= deadline {
                return Err(EngineError::Invalid("job never ran".into()));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        std::thread::sleep(Duration::from_millis(400));
        Ok(())
    }

    #[test]
    fn a_thousand_scene_place_neither_starves_the_others_nor_blocks_cancel(
    ) -> Result<(), EngineError> {
        let store = Arc::new(Store::temporary()?);
        let len = DescriptorConfig::default().frame_len();
        let big = seed_near_duplicates(&store, 1000, len)?;
        let small: Vec<u64> = {
            let engine = engine_on(Arc::clone(&store), 60_000)?;
            seed_places(&engine, 3, 3)?
        };
        let places = vec![small[0], big, small[1], small[2]];
        // Without the policy the big place is minutes of solving (see benches/train.rs).
        let unbounded = ScenePolicy {
            max_scenes: usize::MAX,
            merge_cosine: 1.0,
        };

        // Cancel while the big place is mid-solve: it takes effect within a solver step, and
        // neither the big place nor the ones after it are written.
        let engine = engine_with(Arc::clone(&store), 60_000, unbounded)?;
        let job = engine.enqueue(JobKind::Retrain, vec![big, small[1]], None)?;
        engine.start()?;
        wait_running(&store, job.id)?;
        let asked = Instant::now();
        engine.cancel_job(job.id)?;
        let record = wait_final(&store, job.id, Duration::from_secs(20))?;
        let took = asked.elapsed();
        assert_eq!(record.state, JobState::Cancelled, "{record:?}");
        assert!(took < Duration::from_secs(3), "cancel took {took:?}");
        assert!(record.done_places.is_empty(), "{record:?}");
        assert!(
            store.get_model(big)?.is_none(),
            "a cancelled place is not written"
        );
        assert!(store.get_model(small[1])?.is_none());

        // Shutdown mid-solve likewise: the job goes back to the queue, the place unwritten.
        let job = engine.enqueue(JobKind::Retrain, vec![big], None)?;
        wait_running(&store, job.id)?;
        let asked = Instant::now();
        engine.shutdown();
        let took = asked.elapsed();
        assert!(took < Duration::from_secs(3), "shutdown took {took:?}");
        let record = store
            .get_job(job.id)?
            .ok_or(EngineError::Invalid("job lost".into()))?;
        assert_eq!(record.state, JobState::Queued, "{record:?}");
        assert!(store.get_model(big)?.is_none());
        drop(engine);

        // The cap alone (merging off): the big place trains 64 scenes, the rest are recorded as
        // over the cap, and the places behind it train too.
        let capped = ScenePolicy {
            max_scenes: 64,
            merge_cosine: 1.0,
        };
        let engine = engine_with(Arc::clone(&store), 60_000, capped)?;
        engine.cancel_job(record.id)?; // the interrupted one, so that only this job trains
        let job = engine.enqueue(JobKind::Retrain, places.clone(), None)?;
        let started = Instant::now();
        engine.start()?;
        let record = wait_final(&store, job.id, Duration::from_secs(60))?;
        let took = started.elapsed();
        assert_eq!(record.state, JobState::Succeeded, "{record:?}");
        assert_eq!(sorted(record.done_places), sorted(places.clone()));
        assert!(took < Duration::from_secs(30), "capped job took {took:?}");
        let model = stored_model(&store, big)?;
        assert_eq!(
            (
                model.scene_ids.len(),
                model.merged.len(),
                model.over_cap.len()
            ),
            (64, 0, 936)
        );
        // Round-robin over the 8 conditions: each gets 8 of the 64.
        let conditions: Vec<String> = model
            .scene_ids
            .iter()
            .map(|&id| {
                store
                    .get_scene(big, id)
                    .map(|s| s.map(|s| s.condition).unwrap_or_default())
            })
            .collect::<Result<_, _>>()?;
        for c in 0..8 {
            let n = conditions.iter().filter(|k| **k == format!("c{c}")).count();
            assert_eq!(n, 8, "condition c{c}");
        }
        for &place in &small {
            assert!(store.get_model(place)?.is_some(), "place {place}");
        }
        engine.shutdown();
        drop(engine);

        // The defaults: the near-duplicates merge into one scene per condition.
        let engine = engine_on(Arc::clone(&store), 60_000)?;
        let job = engine.enqueue(JobKind::Retrain, places.clone(), None)?;
        engine.start()?;
        let record = wait_final(&store, job.id, Duration::from_secs(60))?;
        assert_eq!(record.state, JobState::Succeeded, "{record:?}");
        let model = stored_model(&store, big)?;
        assert_eq!(
            (
                model.scene_ids.len(),
                model.merged.len(),
                model.over_cap.len()
            ),
            (8, 992, 0)
        );
        let solved: HashSet<u64> = model.scene_ids.iter().copied().collect();
        assert!(model.merged.iter().all(|m| solved.contains(&m.into)));
        assert!(model.kept_scene_ids().iter().all(|id| solved.contains(id)));
        engine.shutdown();
        Ok(())
    }

    /// Env var naming the data directory of [`slow_place_child_trains_until_killed`].
    const SLOW_DIR_VAR: &str = "PLACEREC_TEST_SLOW_PLACE_DIR";

    /// The child half of [`a_long_place_does_not_hold_the_progress_before_it`]: retrains a small
    /// place, then a big one that takes minutes without the scene policy, printing the progress.
    #[test]
    #[ignore = "run by a_long_place_does_not_hold_the_progress_before_it as a child process"]
    fn slow_place_child_trains_until_killed() -> Result<(), EngineError> {
        let Some(dir) = std::env::var_os(SLOW_DIR_VAR) else {
            return Ok(());
        };
        let store = Arc::new(Store::open_without_background_flush(std::path::Path::new(
            &dir,
        ))?);
        let unbounded = ScenePolicy {
            max_scenes: usize::MAX,
            merge_cosine: 1.0,
        };
        let engine = engine_with(Arc::clone(&store), 60_000, unbounded)?;
        let mut places = store.place_ids()?;
        places.sort_unstable(); // the small place was created last: train it first
        places.reverse();
        let job = engine.enqueue(JobKind::Retrain, places, None)?;
        engine.start()?;
        let deadline = Instant::now() + Duration::from_secs(120);
        while Instant::now() < deadline {
            let Some(record) = store.get_job(job.id)? else {
                break;
            };
            println!("crash-progress {}", record.done_places.len());
            if record.state.is_final() {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(())
    }

    /// The reported case "killed at 1/6, resumed at 0/6": a short place finished just before a
    /// long one used to stay unflushed until the long one ended. Now the progress is flushed from
    /// inside the long place once it is PROGRESS_FLUSH_EVERY old, so a kill -9 after that keeps
    /// it (with sled's own background flush turned off, so the engine's flushing is what counts).
    #[test]
    fn a_long_place_does_not_hold_the_progress_before_it() -> Result<(), Box<dyn std::error::Error>>
    {
        use std::io::BufRead;
        let dir = tempfile::tempdir()?;
        let (big, small) = {
            let store = Store::open(dir.path())?;
            let big = seed_near_duplicates(&store, 1000, DescriptorConfig::default().frame_len())?;
            let engine = engine_on(Arc::new(store), 60_000)?;
            let small = seed_places(&engine, 1, 2)?[0];
            engine.store().flush()?;
            (big, small)
        };
        let mut child = spawn_child_test(
            "slow_place_child_trains_until_killed",
            SLOW_DIR_VAR,
            dir.path(),
        )?;
        let stdout = child.0.stdout.take().ok_or("child stdout")?;
        let mut lines = std::io::BufReader::new(stdout).lines();
        let mut reported = 0;
        for line in lines.by_ref() {
            if let Some(done) = line?.strip_prefix("crash-progress ") {
                reported = done.parse()?;
                if reported >= 1 {
                    break;
                }
            }
        }
        assert_eq!(reported, 1, "child ended early");
        // The flush comes at the first poll between the big place's steps once the progress is
        // PROGRESS_FLUSH_EVERY old; on a loaded machine one step (the 1000-scene Gram) can take
        // seconds, so wait well past it (the place itself takes minutes).
        std::thread::sleep(20 * PROGRESS_FLUSH_EVERY);
        // Still on the big place (minutes of solving), then SIGKILL: no destructor, no flush.
        let still: Option<usize> = lines
            .next()
            .transpose()?
            .and_then(|l| l.strip_prefix("crash-progress ")?.parse().ok());
        assert_eq!(still, Some(1), "the big place finished too early");
        drop(child);

        let store = Store::open(dir.path())?;
        let interrupted = store
            .jobs()?
            .into_iter()
            .find(|j| j.state == JobState::Running)
            .ok_or("no running job after the kill")?;
        assert_eq!(interrupted.done_places, vec![small]);
        assert!(store.get_model(small)?.is_some());
        assert!(store.get_model(big)?.is_none());
        Ok(())
    }

    #[test]
    fn a_slow_place_is_flushed_at_once_and_fast_ones_in_batches() -> Result<(), StoreError> {
        let store = Store::temporary()?;
        let progress = ProgressFlush::new();
        let cost = lock(&progress.0).cost;
        progress.place_written(&store, Duration::ZERO)?;
        assert_eq!(progress.pending(), 1, "a fast place waits for its batch");
        progress.place_written(&store, cost * PROGRESS_FLUSH_SLOW_FACTOR)?;
        assert_eq!(
            progress.pending(),
            0,
            "a slow place flushes, with the batch before it"
        );
        progress.place_written(&store, Duration::ZERO)?;
        lock(&progress.0).since = Instant::now() - PROGRESS_FLUSH_EVERY;
        progress.flush_if_due(&store)?;
        assert_eq!(
            progress.pending(),
            0,
            "a batch is due after PROGRESS_FLUSH_EVERY"
        );
        for _ in 0..PROGRESS_FLUSH_PLACES {
            progress.place_written(&store, Duration::ZERO)?;
        }
        assert_eq!(
            progress.pending(),
            0,
            "or after PROGRESS_FLUSH_PLACES places"
        );
        progress.flush_if_due(&store)?;
        assert_eq!(progress.pending(), 0, "nothing pending, nothing to flush");
        Ok(())
    }

    #[test]
    fn publishing_waits_four_builds_and_at_least_the_minimum() -> Result<(), EngineError> {
        let engine = engine(60_000)?;
        *lock(&engine.last_build) = Duration::from_millis(100);
        assert_eq!(engine.publish_interval(), PUBLISH_EVERY);
        *lock(&engine.last_build) = Duration::from_secs(2);
        assert_eq!(engine.publish_interval(), Duration::from_secs(8));
        // Every rebuild records its own duration.
        *lock(&engine.last_build) = Duration::from_secs(3600);
        engine.rebuild_index()?;
        assert!(engine.last_build_time() < Duration::from_secs(3600));
        Ok(())
    }

    #[test]
    fn uploads_are_debounced_into_one_dirty_job() -> Result<(), EngineError> {
        let engine = engine(50)?;
        engine.start()?;
        seed_places(&engine, 2, 2)?;
        engine.note_upload();
        assert!(engine.wait_idle(Duration::from_secs(30))?);
        let jobs = engine.store().jobs()?;
        assert_eq!(jobs.len(), 1, "{jobs:?}");
        assert_eq!(jobs[0].kind, JobKind::Dirty);
        assert_eq!(jobs[0].state, JobState::Succeeded);
        assert!(engine.store().dirty_places()?.is_empty());
        assert_eq!(engine.snapshot().places(), 2);
        engine.shutdown();
        Ok(())
    }

    #[test]
    fn a_dirty_job_skips_places_another_job_trained_since() -> Result<(), EngineError> {
        let (engine, ids) = trained_engine(2, 2)?;
        let model = |place| stored_model(engine.store(), place);
        let (clean_before, dirty_before) = (model(ids[0])?, model(ids[1])?);
        assert!(engine.store().dirty_places()?.is_empty());
        // A new scene makes the second place dirty again; the first stays as trained.
        std::thread::sleep(Duration::from_millis(5));
        engine
            .store()
            .add_scene(one_frame_scene(ids[1], "c9", 999, engine.frame_len()))?;
        // As the debouncer queues it when a retrain cleared the marks in the meantime.
        let job = engine.enqueue(JobKind::Dirty, ids.clone(), None)?;
        let job = finished_job(&engine, job.id)?;
        assert_eq!(job.state, JobState::Succeeded, "{job:?}");
        assert_eq!(sorted(job.done_places), ids);
        // The clean place kept its model; the dirty one was trained with its new scene.
        assert_eq!(model(ids[0])?, clean_before);
        let retrained = model(ids[1])?;
        assert!(retrained.trained_at_ms > dirty_before.trained_at_ms);
        assert_eq!(retrained.scene_ids.len(), dirty_before.scene_ids.len() + 1);
        assert!(engine.store().dirty_places()?.is_empty());
        assert_eq!(engine.snapshot().places(), 2);
        engine.shutdown();
        Ok(())
    }

    #[test]
    fn gamma_change_reselects_without_solving() -> Result<(), EngineError> {
        let (engine, ids) = trained_engine(2, 4)?;
        let trained = stored_model(engine.store(), ids[0])?;
        let mut runtime = engine.runtime();
        runtime.gamma = 0.2;
        engine.set_runtime(runtime)?;
        let reselected = stored_model(engine.store(), ids[0])?;
        // Same solve (W, rho, training time), fewer templates.
        assert_eq!(reselected.w, trained.w);
        assert_eq!(reselected.trained_at_ms, trained.trained_at_ms);
        assert_eq!(reselected.kept.len(), 1);
        assert_eq!(engine.snapshot().len(), 2);
        assert!(engine
            .set_runtime(RuntimeSettings {
                gamma: 0.0,
                ..runtime
            })
            .is_err());
        engine.shutdown();
        Ok(())
    }
}
