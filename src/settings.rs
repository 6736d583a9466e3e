//! Service settings: defaults, overridden by a TOML file, then by `PLACEREC_*` environment variables, then
//! by command-line flags (flags > env > file > defaults).
//!
//! Environment variables name a setting by its path, sections separated by a double underscore:
//! `PLACEREC_LISTEN=127.0.0.1:9000`, `PLACEREC_LIMITS__BODY_BYTES=1000000`, `PLACEREC_LORS__GAMMA=0.8`,
//! `PLACEREC_DESCRIPTOR__KINDS='["hog","colour"]'`. A value is read as a TOML value when it parses as one
//! (numbers, booleans, arrays), else as a string. Unknown settings are an error, not silently ignored.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use std::time::Duration;

use crate::features::{DecodeLimits, DescriptorConfig};
use crate::geometry::{FeatureConfig, RansacConfig};
use crate::jobs::verify::VerifyConfig;
use crate::jobs::{
    check_rerank_shortlist, check_target_precision, check_verify_top_n, ClusterConfig,
    CompactPolicy, EngineConfig, RerankTraining, RuntimeSettings, ScenePolicy,
    DEFAULT_COMPACT_MIN_TEMPLATES, DEFAULT_MAX_SOLVE_SCENES, DEFAULT_MERGE_COSINE,
};
use crate::recognize::geo::GeoParams;
use crate::recognize::rerank::{RerankMode, DEFAULT_RERANK_SHORTLIST};
use crate::recognize::verification::{VerifyMode, DEFAULT_VERIFY_TOP_N};
use crate::recognize::{
    Acceptance, CompactConfig, HubConfig, LeaveOneOutConfig, ProjectionBasis, RowPrecision,
    DEFAULT_LOO_SAMPLES, DEFAULT_TARGET_PRECISION,
};
use crate::store::PostgresConfig;

/// Prefix of the environment variables read by [`Settings::load`].
pub const ENV_PREFIX: &str = "PLACEREC_";

/// Errors while assembling the settings.
#[derive(Debug, thiserror::Error)]
pub enum SettingsError {
    #[error("cannot read settings file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("settings file {path} is not valid TOML: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("invalid setting {name}: {message}")]
    Override { name: String, message: String },
    #[error("invalid settings: {0}")]
    Invalid(String),
    #[error(
        "environment variable {name} is not a setting (it would set `{path}`): every {ENV_PREFIX}* \
         variable must name one, so that a typo is not silently ignored; unset it or fix its name"
    )]
    UnknownVariable { name: String, path: String },
}

/// Everything `placerec serve` can be told.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Settings {
    /// Address to listen on (loopback by default).
    pub listen: SocketAddr,
    /// Directory of the sled database (the default backend).
    pub data_dir: PathBuf,
    /// Where the data lives: sled in `data_dir` (the default) or a PostgreSQL database.
    pub storage: StorageSettings,
    /// Keep uploaded frames (content-addressed) so that descriptors can be recomputed later.
    pub keep_raw_frames: bool,
    /// Frames per scene template (f). Uploads carry 1..=f frames; shorter scenes are padded by repeating
    /// their frames cyclically so that every template has f frames.
    pub frames_per_scene: usize,
    /// Descriptor configuration (see `placerec::features`).
    pub descriptor: DescriptorConfig,
    pub lors: LorsSettings,
    pub matching: MatchSettings,
    pub limits: LimitSettings,
    pub jobs: JobSettings,
    pub index: IndexSettings,
    pub log: LogSettings,
    pub labels: LabelSettings,
    /// What a query's position does (`geo.mode` off, prior or filter; `geo.filter_k`,
    /// `geo.prior_temperature`; see `placerec::recognize::geo`); an admin changes it at runtime.
    pub geo: GeoParams,
}

/// Which storage backend holds the data.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum StorageBackend {
    /// Embedded sled in `data_dir`: one process per database.
    #[default]
    Sled,
    /// A PostgreSQL database at `storage.postgres_url`, which several nodes may share.
    Postgres,
}

/// `[storage]`: the backend and how to reach PostgreSQL when it is the one.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct StorageSettings {
    pub backend: StorageBackend,
    /// A libpq connection string: a URL (`postgres://user:password@host:5432/placerec`) or
    /// `key=value` pairs.
    pub postgres_url: String,
    /// Connections this node keeps open at most.
    pub postgres_pool_size: u32,
    /// How long a connection attempt, or a wait for a free connection, may take.
    pub postgres_connect_timeout_ms: u64,
    /// This node's name in job leases (empty: `hostname:pid`); nodes sharing a database must
    /// not share one.
    pub node_id: String,
    /// How long a job a node claimed stays its without a heartbeat (the heartbeat runs every
    /// third of it): how soon another node resumes the job of a node that died.
    pub job_lease_ms: u64,
    /// The longest a node goes without checking whether other nodes changed the map (it also
    /// hears of changes at once, by notification, while that connection holds).
    pub follow_poll_ms: u64,
}

impl Default for StorageSettings {
    fn default() -> Self {
        let postgres = PostgresConfig::default();
        let cluster = ClusterConfig::default();
        StorageSettings {
            backend: StorageBackend::Sled,
            postgres_url: postgres.url,
            postgres_pool_size: postgres.pool_size,
            postgres_connect_timeout_ms: postgres.connect_timeout_ms,
            node_id: postgres.node,
            job_lease_ms: u64::try_from(cluster.lease.as_millis()).unwrap_or(u64::MAX),
            follow_poll_ms: u64::try_from(cluster.follow_poll.as_millis()).unwrap_or(u64::MAX),
        }
    }
}

impl StorageSettings {
    /// The PostgreSQL connection these settings describe.
    pub fn postgres(&self) -> PostgresConfig {
        PostgresConfig {
            url: self.postgres_url.clone(),
            pool_size: self.postgres_pool_size,
            connect_timeout_ms: self.postgres_connect_timeout_ms,
            node: self.node_id.clone(),
        }
    }

    /// The lease and follow timing these settings describe.
    pub fn cluster(&self) -> ClusterConfig {
        ClusterConfig {
            lease: Duration::from_millis(self.job_lease_ms),
            follow_poll: Duration::from_millis(self.follow_poll_ms),
        }
    }

    fn check(&self) -> Result<(), String> {
        if self.backend == StorageBackend::Postgres && self.postgres_url.trim().is_empty() {
            return Err("storage.backend = \"postgres\" needs storage.postgres_url".into());
        }
        if !(1..=1000).contains(&self.postgres_pool_size) {
            return Err(format!(
                "storage.postgres_pool_size {} must be in 1..=1000",
                self.postgres_pool_size
            ));
        }
        if self.postgres_connect_timeout_ms == 0 {
            return Err("storage.postgres_connect_timeout_ms must be at least 1".into());
        }
        if !(300..=3_600_000).contains(&self.job_lease_ms) {
            return Err(format!(
                "storage.job_lease_ms {} must be in 300..=3600000",
                self.job_lease_ms
            ));
        }
        if !(10..=600_000).contains(&self.follow_poll_ms) {
            return Err(format!(
                "storage.follow_poll_ms {} must be in 10..=600000",
                self.follow_poll_ms
            ));
        }
        Ok(())
    }
}

/// The classes of uploaded label maps (a map setting): a label map's pixel value `k` is class
/// `classes[k]`; `static_classes` are those that stay put across conditions (what semantic
/// re-rankers may use).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct LabelSettings {
    pub classes: Vec<String>,
    pub static_classes: Vec<String>,
}

impl Default for LabelSettings {
    /// The classes `placerec synth` draws, and a person.
    fn default() -> Self {
        use crate::features::landmarks::{DEFAULT_CLASSES, DEFAULT_STATIC_CLASSES};
        let names = |list: &[&str]| list.iter().map(|s| s.to_string()).collect();
        LabelSettings {
            classes: names(&DEFAULT_CLASSES),
            static_classes: names(&DEFAULT_STATIC_CLASSES),
        }
    }
}

impl LabelSettings {
    /// At most 256 classes (8-bit ids), names non-empty and unique, static classes among them.
    pub fn check(&self) -> Result<(), String> {
        if self.classes.is_empty() || self.classes.len() > 256 {
            return Err(format!(
                "labels.classes must name 1 to 256 classes (8-bit ids), got {}",
                self.classes.len()
            ));
        }
        for (i, name) in self.classes.iter().enumerate() {
            if name.is_empty() || self.classes[..i].contains(name) {
                return Err(format!("labels.classes[{i}] {name:?} is empty or repeated"));
            }
        }
        for name in &self.static_classes {
            if !self.classes.contains(name) {
                return Err(format!(
                    "labels.static_classes names {name:?}, which is not in labels.classes"
                ));
            }
        }
        Ok(())
    }
}

/// LORS training settings (lambda and gamma are also changeable at runtime).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct LorsSettings {
    pub lambda: f64,
    /// Fraction of a place's total representativeness the kept templates must cover (0 < gamma <= 1).
    pub gamma: f64,
    pub max_iter: usize,
    /// Most scenes of one place a LORS solve sees (>= 1); the rest are never templates. Bounds
    /// the cost of training a place (see `placerec::jobs::plan` for which scenes are taken).
    pub max_scenes: usize,
    /// Cosine in (0, 1] at or above which a scene is merged into an already chosen scene of its
    /// place that it repeats, instead of being solved (1: only exact duplicates). Default 0.94.
    pub merge_cosine: f64,
}

/// Acceptance policy of queries (changeable at runtime).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct MatchSettings {
    /// Minimum cosine of an accepted place (threshold acceptance, and calibrated acceptance while
    /// the map has no calibration).
    pub threshold: f32,
    pub margin: f32,
    /// `calibrated` (default) or `threshold` (see `placerec::recognize::Acceptance`).
    pub acceptance: Acceptance,
    /// Precision the calibrated acceptance aims for, in (0, 1]. Default 0.95.
    pub target_precision: f64,
    /// Hub correction: a template's score is read against the mean of its `hub_k` best place
    /// scores over the map (and the query's against its own); 0 turns it off; at most
    /// `index.compact_shortlist`. Default 10.
    pub hub_k: usize,
    /// Reference places a template's hub level is measured against (a seeded sample above it).
    /// Default 40 (see `placerec::recognize::hubness::DEFAULT_HUB_REFERENCE_PLACES`).
    pub hub_reference_places: usize,
    /// Leave-one-out samples per calibration (one for single frames, one for full bursts).
    /// Default 300 (see `placerec::recognize::leave_one_out::DEFAULT_LOO_SAMPLES`).
    pub calibration_samples: usize,
    /// `top_k` when a query does not say.
    pub default_top_k: usize,
    pub max_top_k: usize,
    /// The second stage on the shortlist: `none` (default), `halge` or `hierarchical` (see
    /// `placerec::recognize::rerank`); an admin changes it at runtime. Measured in docs/eval:
    /// neither beats the first stage on every protocol, hence the default.
    pub rerank: RerankMode,
    /// Places the second stage re-scores, 1 to 50. Default 10.
    pub rerank_shortlist: usize,
    /// Geometric verification of the shortlist: `off` (default), `rerank` or
    /// `accept-only-verified` (see `placerec::recognize::verification`); an admin changes it at
    /// runtime.
    pub verify: VerifyMode,
    /// Places verified, best first, 1 to 20. Default 5.
    pub verify_top_n: usize,
    /// Keypoints kept per template frame and per query, 16 to 2000. Default 500. A template's
    /// stored features take 16 + 40 bytes a keypoint, so this bounds them (20,016 bytes at 500).
    pub verify_max_keypoints: usize,
    /// Inliers a planar model needs to verify a place, at least 6. Default 12.
    pub verify_min_inliers: usize,
}

/// Default of `limits.header_read_timeout_ms`: a real client sends its head in one write, so 5 s
/// is generous even on a slow link, and it caps how long a slow-header client holds a slot.
pub const DEFAULT_HEADER_READ_TIMEOUT_MS: u64 = 5_000;
/// Default of `limits.idle_timeout_ms`: long enough for a client's next request to reuse the
/// connection (reqwest and browsers send theirs within seconds), short enough that idle
/// connections do not pile up against `limits.max_connections`.
pub const DEFAULT_IDLE_TIMEOUT_MS: u64 = 30_000;
/// Default of `limits.max_connections`: far above what the service computes at once (queries run
/// `limits.query_concurrency` at a time), so the cap binds only under a flood. Each connection is
/// a file descriptor: the process's limit (`ulimit -n`) should exceed the cap by sled's files.
pub const DEFAULT_MAX_CONNECTIONS: usize = 1024;
/// Largest accepted `limits.header_read_timeout_ms` (10 minutes); beyond it the setting no
/// longer protects anything, so a larger value is taken for a typo.
pub const MAX_HEADER_READ_TIMEOUT_MS: u64 = 600_000;
/// Largest accepted `limits.idle_timeout_ms` (1 hour).
pub const MAX_IDLE_TIMEOUT_MS: u64 = 3_600_000;
/// Largest accepted `limits.max_connections`: more than any descriptor limit allows in practice.
pub const MAX_MAX_CONNECTIONS: usize = 1_000_000;

/// Every input limit; exceeding one answers 413 or 422, never a crash.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct LimitSettings {
    /// Largest request body (uploads and queries). A declared `Content-Length` above it is
    /// refused with 413 before any of the body is read.
    pub body_bytes: usize,
    /// Largest JSON body of the non-upload routes (413 likewise).
    pub json_bytes: usize,
    pub max_width: u32,
    pub max_height: u32,
    pub max_pixels: u64,
    pub max_decode_alloc_bytes: u64,
    /// Frames per uploaded scene (at most `frames_per_scene`; unless set, `frames_per_scene`).
    pub frames_per_upload: usize,
    /// Frames per query burst (at most `frames_per_scene`; unless set, `frames_per_scene`).
    pub frames_per_query: usize,
    /// Whole-request deadline, body included (a client trickling bytes gets 408). It starts once
    /// the request head is complete; the head itself is bounded by `header_read_timeout_ms`.
    pub request_timeout_ms: u64,
    /// Time a client has to send a complete request head: from the accept for the first request
    /// of a connection, from its first byte for later ones. Past it the connection is closed
    /// (no response: there is no request to answer). Default 5000.
    pub header_read_timeout_ms: u64,
    /// Time a keep-alive connection may sit between requests (from the end of a response to the
    /// first byte of the next request) before the server closes it. Default 30000.
    pub idle_timeout_ms: u64,
    /// Connections open at once. At the cap the server stops accepting; new connections wait in
    /// the kernel's listen backlog until a slot frees. Default 1024.
    pub max_connections: usize,
    /// Queries computed at once (decode + describe + scan on the blocking pool).
    pub query_concurrency: usize,
    /// Queries allowed to wait for a slot; beyond that the server answers 503 with Retry-After.
    pub query_queue: usize,
    /// Uploads decoded and described at once (the rest wait), so uploads cannot take every core from
    /// queries.
    pub upload_concurrency: usize,
    /// Largest page of a list.
    pub max_page: usize,
    /// Longest place name, label, annotation text or condition label (bytes).
    pub max_text_bytes: usize,
}

/// Background training.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct JobSettings {
    /// Wait this long after the last upload before retraining dirty places.
    pub debounce_ms: u64,
    /// Threads of the training pool while queries arrive (kept small so they are never starved).
    pub train_threads: usize,
    /// Threads training may use once no query has arrived for `query_quiet_ms` (0: one per core).
    /// Never fewer than `train_threads`; training narrows back within one batch of places when a
    /// query arrives.
    pub train_threads_idle: usize,
    /// How long after the last query the service counts as idle for `train_threads_idle`.
    pub query_quiet_ms: u64,
}

/// Default of `index.compact_coarse_dim`. The library leaves the coarse stage off; the service
/// turns it on because at 10,000 places the full compact rows (62 MB per query) bound the query
/// rate (loadtest/README.md: 132 queries/s without, 214 with). Its price, measured with
/// `placerec eval --two-stage 512:int8,512:int8:128@358,...` on Nordland-tiny (3572 places;
/// 358 = 10%, the share 1000 is of 10,000; docs/eval/README.md "Coarse-to-fine"): single-frame
/// queries against 5-frame templates lost 0.007 R@1 against the exact scan, 0.005 more than the
/// compact stage alone; a 256 prefix lost nothing beyond the compact stage.
pub const DEFAULT_COMPACT_COARSE_DIM: usize = 128;

/// The compact two-stage search of large indexes (see `placerec::recognize::CompactConfig`).
///
/// Each published index with at least `compact_min_templates` templates also gets a compact form
/// (built by the job thread, never on a query) with one compact row per template *frame*: queries of
/// 1..=f frames then scan the compact rows (best alignment, as the exact scan scores them) and re-rank
/// a shortlist of places exactly. `compact_min_templates = 0` uses the compact form for every non-empty index; a value
/// larger than any index (e.g. 1000000000) disables it.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct IndexSettings {
    /// Templates from which the compact form is built (default 2000: below it the exact scan is cheap).
    pub compact_min_templates: usize,
    /// Random projection of each frame's compact row to this dimension; 0 keeps the frame length
    /// (then `compact_int8` must be true). Default 512.
    pub compact_projection_dim: usize,
    /// Store the compact rows as int8 with a per-row scale. Default true.
    pub compact_int8: bool,
    /// Places re-ranked exactly after the compact scan (at least 2, so that the margin test has a
    /// runner-up; at least `matching.max_top_k` keeps every requested rank exact). Default 50.
    pub compact_shortlist: usize,
    /// Coarse-to-fine: scan first only this many of the projected dimensions (a prefix, stored
    /// apart) and score just the `compact_coarse_shortlist` best places on the full compact rows;
    /// is in effect only with `compact_int8` and a `compact_projection_dim` above it (else left
    /// out), and only when the index has more places than `compact_coarse_shortlist`; 0 turns it
    /// off. Default 128 (see [`DEFAULT_COMPACT_COARSE_DIM`]).
    pub compact_coarse_dim: usize,
    /// Places the coarse scan passes on (at least `compact_shortlist`). Default 1000.
    pub compact_coarse_shortlist: usize,
    /// Bits of a coarse code: 8 (the prefix of the int8 compact codes) or 4 (requantised, half
    /// the bytes the coarse scan reads; needs a `compact_coarse_dim` that is a multiple of 64
    /// and no `compact_ivf_lists`). Default 8.
    pub compact_coarse_bits: u8,
    /// Inverted lists in front of the coarse scan: the stored frames are grouped into this many
    /// lists by spherical k-means at every index build, and a one-frame query reads only the
    /// frames of the `compact_ivf_probe` lists nearest to it, so the first step stops growing
    /// with the map. In effect where the coarse scan is. 0 (default) turns it off.
    pub compact_ivf_lists: usize,
    /// Lists a one-frame query reads (1..=`compact_ivf_lists`). Default 16.
    pub compact_ivf_probe: usize,
    /// The compact projection's directions: `principal` (default; the map's own leading
    /// principal directions, fitted by the first index build that needs them and refitted when
    /// the map drifts from them) or `random` (a seeded sparse matrix). Either way each stored
    /// frame is projected once and cached. Measured in docs/eval, "Principal directions for the
    /// compact stage". Without a projection (`compact_projection_dim = 0`) it has no effect.
    pub compact_basis: ProjectionBasis,
    /// Precision of the exact rows every query is decided on: `f32` (default) or `int8`, one
    /// byte a value with a scale per frame, a quarter of the memory (issue 12; the recall cost
    /// is measured in docs/eval, "Exact rows in int8").
    pub exact_rows: RowPrecision,
}

/// Logging.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct LogSettings {
    /// `json` (structured, the default) or `pretty`.
    pub format: String,
    /// An `EnvFilter` directive, e.g. `info` or `placerec=debug,tower_http=info`; `RUST_LOG` wins.
    pub level: String,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            listen: SocketAddr::from(([127, 0, 0, 1], 8080)),
            data_dir: PathBuf::from("./placerec-data"),
            storage: StorageSettings::default(),
            keep_raw_frames: true,
            frames_per_scene: 3,
            descriptor: DescriptorConfig::default(),
            lors: LorsSettings::default(),
            matching: MatchSettings::default(),
            limits: LimitSettings::default(),
            jobs: JobSettings::default(),
            index: IndexSettings::default(),
            log: LogSettings::default(),
            labels: LabelSettings::default(),
            geo: GeoParams::default(),
        }
    }
}

impl Default for LorsSettings {
    fn default() -> Self {
        LorsSettings {
            lambda: 1.0,
            gamma: 0.9,
            max_iter: 2000,
            max_scenes: DEFAULT_MAX_SOLVE_SCENES,
            merge_cosine: DEFAULT_MERGE_COSINE,
        }
    }
}

impl Default for MatchSettings {
    fn default() -> Self {
        // Stricter than MatchPolicy::default(): on the synthetic demo, HOG cosines of unrelated images reach
        // ~0.6 while held-out matches score ~0.9 (see tests/service_api.rs).
        let hub = HubConfig::default();
        MatchSettings {
            threshold: 0.7,
            margin: 0.02,
            acceptance: Acceptance::default(),
            target_precision: DEFAULT_TARGET_PRECISION,
            hub_k: hub.k,
            hub_reference_places: hub.reference_places,
            calibration_samples: DEFAULT_LOO_SAMPLES,
            default_top_k: 5,
            max_top_k: 50,
            rerank: RerankMode::None,
            rerank_shortlist: DEFAULT_RERANK_SHORTLIST,
            verify: VerifyMode::Off,
            verify_top_n: DEFAULT_VERIFY_TOP_N,
            verify_max_keypoints: FeatureConfig::default().max_keypoints,
            verify_min_inliers: RansacConfig::default().min_inliers,
        }
    }
}

impl Default for LimitSettings {
    fn default() -> Self {
        let decode = DecodeLimits::default();
        LimitSettings {
            body_bytes: 32 * 1024 * 1024,
            json_bytes: 256 * 1024,
            max_width: decode.max_width,
            max_height: decode.max_height,
            max_pixels: 16_000_000,
            max_decode_alloc_bytes: decode.max_alloc_bytes,
            frames_per_upload: 3,
            frames_per_query: 3,
            request_timeout_ms: 30_000,
            header_read_timeout_ms: DEFAULT_HEADER_READ_TIMEOUT_MS,
            idle_timeout_ms: DEFAULT_IDLE_TIMEOUT_MS,
            max_connections: DEFAULT_MAX_CONNECTIONS,
            query_concurrency: 2,
            query_queue: 64,
            upload_concurrency: 1,
            max_page: 1000,
            max_text_bytes: 4096,
        }
    }
}

impl Default for JobSettings {
    fn default() -> Self {
        JobSettings {
            debounce_ms: 2000,
            train_threads: 1,
            train_threads_idle: 0,
            query_quiet_ms: 1000,
        }
    }
}

impl Default for IndexSettings {
    fn default() -> Self {
        let compact = CompactConfig::default();
        IndexSettings {
            compact_min_templates: DEFAULT_COMPACT_MIN_TEMPLATES,
            compact_projection_dim: compact.projection_dim.unwrap_or(0),
            compact_int8: compact.int8,
            compact_shortlist: compact.shortlist,
            compact_coarse_dim: DEFAULT_COMPACT_COARSE_DIM,
            compact_coarse_shortlist: compact.coarse_shortlist,
            compact_coarse_bits: compact.coarse_bits,
            compact_ivf_lists: compact.ivf_lists,
            compact_ivf_probe: compact.ivf_probe,
            // Not the recognize default (random, which needs no map to fit on): the service
            // always has its map, and there the principal basis keeps the exact scan's recall
            // at the random one's cost (docs/eval and loadtest/README.md, "Principal directions").
            compact_basis: ProjectionBasis::Principal,
            exact_rows: RowPrecision::F32,
        }
    }
}

impl IndexSettings {
    /// The coarse prefix scan needs int8 rows and a projection longer than the prefix; with any
    /// other compact form it is left out (so that, e.g., `compact_projection_dim = 64` needs no
    /// second change).
    fn coarse_in_effect(&self) -> bool {
        self.compact_coarse_dim > 0
            && self.compact_int8
            && self.compact_projection_dim > self.compact_coarse_dim
    }

    /// The engine's compact policy (centering and the projection seed keep the recognize defaults).
    pub fn compact_policy(&self) -> CompactPolicy {
        CompactPolicy {
            min_templates: self.compact_min_templates,
            config: CompactConfig {
                projection_dim: (self.compact_projection_dim > 0)
                    .then_some(self.compact_projection_dim),
                int8: self.compact_int8,
                shortlist: self.compact_shortlist,
                coarse_dim: self.coarse_in_effect().then_some(self.compact_coarse_dim),
                coarse_shortlist: self.compact_coarse_shortlist,
                coarse_bits: self.compact_coarse_bits,
                ivf_lists: if self.coarse_in_effect() {
                    self.compact_ivf_lists
                } else {
                    0
                },
                ivf_probe: self.compact_ivf_probe,
                basis: self.compact_basis,
                ..CompactConfig::default()
            },
        }
    }
}

impl Default for LogSettings {
    fn default() -> Self {
        LogSettings {
            format: "json".to_string(),
            level: "info".to_string(),
        }
    }
}

impl Settings {
    /// Defaults < `file` (if given) < environment (`PLACEREC_*` from `env`) < `overrides` (`path=value`
    /// pairs from flags, e.g. `("lors.gamma", "0.8")`). Validated.
    pub fn load(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
        overrides: &[(String, String)],
    ) -> Result<Settings, SettingsError> {
        let mut merged = toml::Table::new();
        if let Some(path) = file {
            let text = std::fs::read_to_string(path).map_err(|source| SettingsError::Read {
                path: path.to_path_buf(),
                source,
            })?;
            merged = toml::from_str(&text).map_err(|e| SettingsError::Parse {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
        }
        let mut env_vars: Vec<(String, String, String)> = env
            .into_iter()
            .filter_map(|(name, value)| {
                let path = name
                    .strip_prefix(ENV_PREFIX)?
                    .to_ascii_lowercase()
                    .replace("__", ".");
                Some((path, value, name))
            })
            .collect();
        env_vars.sort();
        let defaults = default_table();
        for (path, value, name) in &env_vars {
            if !is_setting_path(&defaults, path) {
                return Err(SettingsError::UnknownVariable {
                    name: name.clone(),
                    path: path.clone(),
                });
            }
            set_path(&mut merged, path, value)?;
        }
        for (path, value) in overrides {
            set_path(&mut merged, path, value)?;
        }
        let given = |key: &str| {
            merged
                .get("limits")
                .and_then(|limits| limits.get(key))
                .is_some()
        };
        let (upload_given, query_given) = (given("frames_per_upload"), given("frames_per_query"));
        let mut settings: Settings = toml::Value::Table(merged)
            .try_into()
            .map_err(|e: toml::de::Error| SettingsError::Invalid(e.message().to_string()))?;
        // Unless set, the frames an upload or a query may carry follow `frames_per_scene`, so that
        // `--frames-per-scene 1` alone is a valid configuration.
        if !upload_given {
            settings.limits.frames_per_upload = settings.frames_per_scene;
        }
        if !query_given {
            settings.limits.frames_per_query = settings.frames_per_scene;
        }
        settings.validate()?;
        Ok(settings)
    }

    /// Checks ranges and consistency.
    pub fn validate(&self) -> Result<(), SettingsError> {
        let invalid = |m: String| Err(SettingsError::Invalid(m));
        self.descriptor
            .validate()
            .map_err(|e| SettingsError::Invalid(e.to_string()))?;
        if self.frames_per_scene == 0 {
            return invalid("frames_per_scene must be at least 1".into());
        }
        if self.limits.frames_per_upload == 0
            || self.limits.frames_per_upload > self.frames_per_scene
        {
            return invalid(format!(
                "limits.frames_per_upload must be in 1..={} (frames_per_scene)",
                self.frames_per_scene
            ));
        }
        if self.limits.frames_per_query == 0 || self.limits.frames_per_query > self.frames_per_scene
        {
            return invalid(format!(
                "limits.frames_per_query must be in 1..={} (frames_per_scene)",
                self.frames_per_scene
            ));
        }
        check_runtime(
            self.lors.lambda,
            self.lors.gamma,
            self.matching.threshold,
            self.matching.margin,
        )
        .map_err(SettingsError::Invalid)?;
        check_target_precision(self.matching.target_precision).map_err(SettingsError::Invalid)?;
        check_rerank_shortlist(self.matching.rerank_shortlist).map_err(SettingsError::Invalid)?;
        check_verify_top_n(self.matching.verify_top_n).map_err(SettingsError::Invalid)?;
        self.geo.check().map_err(SettingsError::Invalid)?;
        self.storage.check().map_err(SettingsError::Invalid)?;
        if !(16..=2000).contains(&self.matching.verify_max_keypoints) {
            return invalid(format!(
                "matching.verify_max_keypoints {} must be in 16..=2000",
                self.matching.verify_max_keypoints
            ));
        }
        if self.matching.verify_min_inliers < 6 {
            return invalid(format!(
                "matching.verify_min_inliers {} must be at least 6 (a homography has 8 unknowns)",
                self.matching.verify_min_inliers
            ));
        }
        self.labels.check().map_err(SettingsError::Invalid)?;
        self.scene_policy()
            .check()
            .map_err(SettingsError::Invalid)?;
        if self.limits.query_concurrency == 0 || self.jobs.train_threads == 0 {
            return invalid(
                "limits.query_concurrency and jobs.train_threads must be at least 1".into(),
            );
        }
        if self.matching.default_top_k == 0 || self.matching.default_top_k > self.matching.max_top_k
        {
            return invalid("matching.default_top_k must be in 1..=matching.max_top_k".into());
        }
        if self.limits.max_page == 0 || self.limits.request_timeout_ms == 0 {
            return invalid(
                "limits.max_page and limits.request_timeout_ms must be positive".into(),
            );
        }
        check_connection_limits(&self.limits).map_err(SettingsError::Invalid)?;
        if self.index.compact_shortlist < 2 {
            return invalid("index.compact_shortlist must be at least 2".into());
        }
        // The query's hub level r_q comes from its k best places; the two-stage search only has
        // the shortlisted ones, and it answers like the exact scan only if they are enough.
        if self.matching.hub_k > self.index.compact_shortlist {
            return invalid(format!(
                "matching.hub_k ({}) must not exceed index.compact_shortlist ({})",
                self.matching.hub_k, self.index.compact_shortlist
            ));
        }
        let frame_len = self.descriptor.frame_len();
        if self.index.compact_projection_dim > frame_len {
            return invalid(format!(
                "index.compact_projection_dim must be in 0..={frame_len} (the frame descriptor length)"
            ));
        }
        if self.index.coarse_in_effect()
            && self.index.compact_coarse_shortlist < self.index.compact_shortlist
        {
            return invalid(
                "index.compact_coarse_shortlist must be at least index.compact_shortlist".into(),
            );
        }
        match self.index.compact_coarse_bits {
            8 => {}
            4 if !self.index.coarse_in_effect() => {}
            4 if self.index.compact_coarse_dim % 64 == 0 && self.index.compact_ivf_lists == 0 => {}
            4 => {
                return invalid(
                    "index.compact_coarse_bits = 4 needs an index.compact_coarse_dim that is a \
                     multiple of 64 and index.compact_ivf_lists = 0"
                        .into(),
                )
            }
            _ => return invalid("index.compact_coarse_bits must be 8 or 4".into()),
        }
        if self.index.compact_ivf_lists > 0
            && !(1..=self.index.compact_ivf_lists).contains(&self.index.compact_ivf_probe)
        {
            return invalid(
                "index.compact_ivf_probe must be in 1..=index.compact_ivf_lists".into(),
            );
        }
        if self.index.compact_ivf_lists > 65_536 {
            return invalid("index.compact_ivf_lists must be at most 65536".into());
        }
        if self.index.compact_projection_dim == 0 && !self.index.compact_int8 {
            return invalid(
                "index.compact_projection_dim = 0 needs index.compact_int8 = true (else the compact \
                 form is no smaller)"
                    .into(),
            );
        }
        if !matches!(self.log.format.as_str(), "json" | "pretty") {
            return invalid("log.format must be \"json\" or \"pretty\"".into());
        }
        Ok(())
    }

    /// The decode limits of uploads and queries.
    pub fn decode_limits(&self) -> DecodeLimits {
        DecodeLimits {
            max_width: self.limits.max_width,
            max_height: self.limits.max_height,
            max_pixels: self.limits.max_pixels,
            max_alloc_bytes: self.limits.max_decode_alloc_bytes,
        }
    }
}

pub use crate::jobs::check_runtime;

/// The connection timeouts and cap must be positive (0 would close every connection or accept
/// none) and bounded (an hour-long header timeout protects nothing; huge values would also
/// overflow deadline arithmetic).
fn check_connection_limits(limits: &LimitSettings) -> Result<(), String> {
    let checks = [
        (
            "limits.header_read_timeout_ms",
            limits.header_read_timeout_ms,
            MAX_HEADER_READ_TIMEOUT_MS,
        ),
        (
            "limits.idle_timeout_ms",
            limits.idle_timeout_ms,
            MAX_IDLE_TIMEOUT_MS,
        ),
        (
            "limits.max_connections",
            u64::try_from(limits.max_connections).unwrap_or(u64::MAX),
            MAX_MAX_CONNECTIONS as u64,
        ),
    ];
    for (name, value, max) in checks {
        if value == 0 || value > max {
            return Err(format!("{name} must be in 1..={max} (got {value})"));
        }
    }
    Ok(())
}

impl Settings {
    /// The scenes-per-solve policy of `lors.max_scenes` and `lors.merge_cosine`.
    pub fn scene_policy(&self) -> ScenePolicy {
        ScenePolicy {
            max_scenes: self.lors.max_scenes,
            merge_cosine: self.lors.merge_cosine,
        }
    }
}

impl Settings {
    /// The engine's fixed configuration and its runtime defaults, as `placerec serve` and
    /// `placerec eval`'s `service` row build them.
    pub fn engine_config(&self) -> (EngineConfig, RuntimeSettings) {
        (
            EngineConfig {
                descriptor: self.descriptor.clone(),
                frames_per_scene: self.frames_per_scene,
                max_iter: self.lors.max_iter,
                debounce: Duration::from_millis(self.jobs.debounce_ms),
                train_threads: self.jobs.train_threads,
                train_threads_idle: self.jobs.train_threads_idle,
                query_quiet: Duration::from_millis(self.jobs.query_quiet_ms),
                hub: HubConfig {
                    k: self.matching.hub_k,
                    reference_places: self.matching.hub_reference_places,
                    ..HubConfig::default()
                },
                calibration: LeaveOneOutConfig {
                    max_samples: self.matching.calibration_samples,
                    ..LeaveOneOutConfig::default()
                },
                scenes: self.scene_policy(),
                rerank: RerankTraining {
                    classes: self.labels.classes.clone(),
                    static_classes: self.labels.static_classes.clone(),
                    decode: self.decode_limits(),
                    ..RerankTraining::default()
                },
                panorama: crate::features::panorama::PanoramaConfig::default(),
                exact_rows: self.index.exact_rows,
                verify: VerifyConfig {
                    features: FeatureConfig {
                        max_keypoints: self.matching.verify_max_keypoints,
                        ..FeatureConfig::default()
                    },
                    ransac: RansacConfig {
                        min_inliers: self.matching.verify_min_inliers,
                        ..RansacConfig::default()
                    },
                    decode: self.decode_limits(),
                    ..VerifyConfig::default()
                },
                cluster: self.storage.cluster(),
            },
            RuntimeSettings {
                gamma: self.lors.gamma,
                lambda: self.lors.lambda,
                threshold: self.matching.threshold,
                margin: self.matching.margin,
                acceptance: self.matching.acceptance,
                target_precision: self.matching.target_precision,
                rerank: self.matching.rerank,
                rerank_shortlist: self.matching.rerank_shortlist,
                verify: self.matching.verify,
                verify_top_n: self.matching.verify_top_n,
                geo: self.geo,
            },
        )
    }
}

/// Parses a flag or environment value: a TOML value when it is one, else a string.
fn parse_value(raw: &str) -> toml::Value {
    let probe = format!("v = {raw}");
    match toml::from_str::<toml::Table>(&probe) {
        Ok(mut table) => table
            .remove("v")
            .unwrap_or_else(|| toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.to_string()),
    }
}

/// Sets `a.b.c = value` in `table`, creating sub-tables.
/// The default settings as a TOML table. Every setting has a default, so it holds every key.
fn default_table() -> toml::Table {
    match toml::Value::try_from(Settings::default()) {
        Ok(toml::Value::Table(table)) => table,
        _ => toml::Table::new(),
    }
}

/// Whether a dotted path (`lors.gamma`) names a setting: a key of `defaults`, section by section.
fn is_setting_path(defaults: &toml::Table, path: &str) -> bool {
    let mut current = defaults;
    let mut parts = path.split('.').peekable();
    while let Some(part) = parts.next() {
        match (current.get(part), parts.peek()) {
            (Some(value), None) => return !value.is_table(),
            (Some(toml::Value::Table(section)), Some(_)) => current = section,
            _ => return false,
        }
    }
    false
}

fn set_path(table: &mut toml::Table, path: &str, raw: &str) -> Result<(), SettingsError> {
    let parts: Vec<&str> = path.split('.').collect();
    let Some((last, sections)) = parts.split_last() else {
        return Err(SettingsError::Override {
            name: path.to_string(),
            message: "empty name".into(),
        });
    };
    let mut current = table;
    for section in sections {
        let entry = current
            .entry(section.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        current = match entry {
            toml::Value::Table(t) => t,
            _ => {
                return Err(SettingsError::Override {
                    name: path.to_string(),
                    message: format!("{section} is not a section"),
                })
            }
        };
    }
    // Paths and addresses must stay strings even if they look like something else.
    let value = if matches!(
        *last,
        "data_dir" | "listen" | "format" | "level" | "backend" | "postgres_url"
    ) {
        toml::Value::String(raw.to_string())
    } else {
        parse_value(raw)
    };
    current.insert(last.to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    }

    #[test]
    fn defaults_are_valid_and_loopback() -> Result<(), SettingsError> {
        let s = Settings::load(None, Vec::new(), &[])?;
        assert_eq!(s, Settings::default());
        assert!(s.listen.ip().is_loopback());
        Ok(())
    }

    #[test]
    fn frame_limits_follow_frames_per_scene_unless_set() -> Result<(), SettingsError> {
        let pair = |k: &str, v: &str| (k.to_string(), v.to_string());
        let one = Settings::load(None, Vec::new(), &[pair("frames_per_scene", "1")])?;
        assert_eq!(
            (one.limits.frames_per_upload, one.limits.frames_per_query),
            (1, 1)
        );
        let five = Settings::load(None, Vec::new(), &[pair("frames_per_scene", "5")])?;
        assert_eq!(
            (five.limits.frames_per_upload, five.limits.frames_per_query),
            (5, 5)
        );
        let set = Settings::load(
            None,
            env(&[("PLACEREC_LIMITS__FRAMES_PER_QUERY", "2")]),
            &[pair("frames_per_scene", "5")],
        )?;
        assert_eq!(
            (set.limits.frames_per_upload, set.limits.frames_per_query),
            (5, 2)
        );
        // A limit set above frames_per_scene is still refused.
        assert!(Settings::load(
            None,
            Vec::new(),
            &[
                pair("frames_per_scene", "1"),
                pair("limits.frames_per_upload", "2")
            ]
        )
        .is_err());
        Ok(())
    }

    #[test]
    fn flags_beat_env_beat_file() -> Result<(), Box<dyn std::error::Error>> {
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("placerec.toml");
        std::fs::write(
            &path,
            "data_dir = \"/from/file\"\n[lors]\ngamma = 0.5\nlambda = 2.0\n[limits]\nbody_bytes = 10\n",
        )?;
        let s = Settings::load(
            Some(&path),
            env(&[
                ("PLACEREC_LORS__GAMMA", "0.6"),
                ("PLACEREC_LIMITS__BODY_BYTES", "20"),
                ("OTHER_THING", "x"),
            ]),
            &[("limits.body_bytes".to_string(), "30".to_string())],
        )?;
        assert_eq!(s.data_dir, PathBuf::from("/from/file"));
        assert_eq!(s.lors.lambda, 2.0);
        assert_eq!(s.lors.gamma, 0.6);
        assert_eq!(s.limits.body_bytes, 30);
        Ok(())
    }

    #[test]
    fn unknown_and_invalid_settings_are_errors() {
        match Settings::load(None, env(&[("PLACEREC_LORS__GAMMMA", "0.5")]), &[]) {
            Err(e @ SettingsError::UnknownVariable { .. }) => {
                assert!(e.to_string().contains("PLACEREC_LORS__GAMMMA"), "{e}");
            }
            other => panic!("a misspelt variable was not named: {other:?}"),
        }
        // A whole unknown section and a deployment's unrelated variable are named the same way.
        for name in ["PLACEREC_NOPE__X", "PLACEREC_VERSION", "PLACEREC_LORS"] {
            let error = Settings::load(None, env(&[(name, "1")]), &[]).map(|_| ());
            assert!(
                matches!(&error, Err(SettingsError::UnknownVariable { name: n, .. }) if n == name),
                "{name}: {error:?}"
            );
        }
        assert!(Settings::load(None, env(&[("PLACEREC_LORS__GAMMA", "1.5")]), &[]).is_err());
        assert!(Settings::load(None, env(&[("PLACEREC_LISTEN", "nonsense")]), &[]).is_err());
        assert!(Settings::load(
            None,
            env(&[("PLACEREC_INDEX__COMPACT_SHORTLIST", "1")]),
            &[]
        )
        .is_err());
        assert!(Settings::load(
            None,
            env(&[("PLACEREC_INDEX__COMPACT_PROJECTION_DIM", "100000000")]),
            &[]
        )
        .is_err());
        let exact_compact = env(&[
            ("PLACEREC_INDEX__COMPACT_PROJECTION_DIM", "0"),
            ("PLACEREC_INDEX__COMPACT_INT8", "false"),
        ]);
        assert!(Settings::load(None, exact_compact, &[]).is_err());
        // 4-bit coarse codes come in 64-value blocks and have no inverted lists; 8 and 4 only.
        let bits = |bits: &str, extra: &[(&str, &str)]| {
            let mut vars = vec![("PLACEREC_INDEX__COMPACT_COARSE_BITS", bits)];
            vars.extend_from_slice(extra);
            Settings::load(None, env(&vars), &[]).map(|s| s.index.compact_policy().config)
        };
        assert!(bits("4", &[]).is_ok_and(|c| c.coarse_bits == 4 && c.coarse_dim == Some(128)));
        assert!(bits("4", &[("PLACEREC_INDEX__COMPACT_COARSE_DIM", "96")]).is_err());
        assert!(bits("4", &[("PLACEREC_INDEX__COMPACT_IVF_LISTS", "16")]).is_err());
        assert!(bits("5", &[]).is_err());
        assert!(bits("8", &[("PLACEREC_INDEX__COMPACT_COARSE_DIM", "96")]).is_ok());
        let kinds = env(&[("PLACEREC_DESCRIPTOR__KINDS", "[\"hog\", \"colour\"]")]);
        let s = Settings::load(None, kinds, &[]);
        assert!(s.is_ok_and(|s| s.descriptor.kinds.len() == 2));
    }

    #[test]
    fn connection_limits_are_validated() -> Result<(), SettingsError> {
        let s = Settings::load(
            None,
            env(&[
                ("PLACEREC_LIMITS__HEADER_READ_TIMEOUT_MS", "1500"),
                ("PLACEREC_LIMITS__IDLE_TIMEOUT_MS", "2500"),
            ]),
            &[("limits.max_connections".to_string(), "8".to_string())],
        )?;
        assert_eq!(s.limits.header_read_timeout_ms, 1500);
        assert_eq!(s.limits.idle_timeout_ms, 2500);
        assert_eq!(s.limits.max_connections, 8);
        for (name, value) in [
            ("header_read_timeout_ms", "0"),
            ("header_read_timeout_ms", "600001"),
            ("idle_timeout_ms", "0"),
            ("idle_timeout_ms", "3600001"),
            ("max_connections", "0"),
            ("max_connections", "1000001"),
        ] {
            let path = format!("limits.{name}");
            let got = Settings::load(None, Vec::new(), &[(path.clone(), value.to_string())]);
            match got {
                Err(SettingsError::Invalid(message)) => {
                    assert!(message.contains(&path), "{path}={value}: {message}")
                }
                other => panic!("{path}={value} accepted or wrong error: {other:?}"),
            }
        }
        Ok(())
    }

    #[test]
    fn the_scene_policy_reaches_the_engine_and_is_range_checked() -> Result<(), SettingsError> {
        let pairs = [
            ("lors.max_scenes".to_string(), "32".to_string()),
            ("lors.merge_cosine".to_string(), "0.999".to_string()),
        ];
        let s = Settings::load(None, Vec::new(), &pairs)?;
        let (config, _) = s.engine_config();
        assert_eq!(
            config.scenes,
            ScenePolicy {
                max_scenes: 32,
                merge_cosine: 0.999
            }
        );
        for (name, value) in [
            ("PLACEREC_LORS__MAX_SCENES", "0"),
            ("PLACEREC_LORS__MERGE_COSINE", "0"),
            ("PLACEREC_LORS__MERGE_COSINE", "1.01"),
        ] {
            assert!(
                Settings::load(None, env(&[(name, value)]), &[]).is_err(),
                "{name}={value}"
            );
        }
        Ok(())
    }

    #[test]
    fn index_settings_default_to_the_recognize_defaults() -> Result<(), SettingsError> {
        let s = Settings::load(None, Vec::new(), &[])?;
        let policy = s.index.compact_policy();
        // The library default plus the service's coarse prefix stage and principal basis.
        assert_eq!(
            policy.config,
            CompactConfig {
                coarse_dim: Some(DEFAULT_COMPACT_COARSE_DIM),
                basis: ProjectionBasis::Principal,
                ..CompactConfig::default()
            }
        );
        assert_eq!(policy.min_templates, DEFAULT_COMPACT_MIN_TEMPLATES);
        let always = Settings::load(
            None,
            env(&[
                ("PLACEREC_INDEX__COMPACT_MIN_TEMPLATES", "0"),
                ("PLACEREC_INDEX__COMPACT_PROJECTION_DIM", "0"),
            ]),
            &[],
        )?
        .index
        .compact_policy();
        assert_eq!(always.min_templates, 0);
        assert_eq!(always.config.projection_dim, None);
        // Without a projection there is no prefix to scan: the coarse stage is left out.
        assert_eq!(always.config.coarse_dim, None);
        let narrow = Settings::load(
            None,
            env(&[("PLACEREC_INDEX__COMPACT_PROJECTION_DIM", "64")]),
            &[],
        )?;
        assert_eq!(narrow.index.compact_policy().config.coarse_dim, None);
        let bad = env(&[("PLACEREC_INDEX__COMPACT_COARSE_SHORTLIST", "10")]);
        assert!(
            Settings::load(None, bad, &[]).is_err(),
            "coarse shortlist below the shortlist"
        );
        assert!(always.applies_to(1) && !always.applies_to(0));
        assert_eq!(s.index.exact_rows, RowPrecision::F32);
        let lean = Settings::load(None, env(&[("PLACEREC_INDEX__EXACT_ROWS", "int8")]), &[])?;
        assert_eq!(lean.engine_config().0.exact_rows, RowPrecision::Int8);
        let f16 = env(&[("PLACEREC_INDEX__EXACT_ROWS", "f16")]);
        assert!(Settings::load(None, f16, &[]).is_err(), "no f16 rows");
        for (value, basis) in [
            ("principal", ProjectionBasis::Principal),
            ("random", ProjectionBasis::Random),
        ] {
            let set = Settings::load(None, env(&[("PLACEREC_INDEX__COMPACT_BASIS", value)]), &[])?;
            assert_eq!(set.index.compact_policy().config.basis, basis);
        }
        let unknown = env(&[("PLACEREC_INDEX__COMPACT_BASIS", "pca")]);
        assert!(Settings::load(None, unknown, &[]).is_err(), "unknown basis");
        assert_eq!(s.index.compact_basis, ProjectionBasis::Principal);
        // The default basis must not stand in the way of turning the projection off.
        let no_projection = env(&[("PLACEREC_INDEX__COMPACT_PROJECTION_DIM", "0")]);
        let unprojected = Settings::load(None, no_projection, &[])?;
        assert_eq!(
            unprojected.index.compact_policy().config.projection_dim,
            None
        );
        Ok(())
    }
}
