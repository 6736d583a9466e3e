//! The records both backends store (as JSON: sled values, PostgreSQL `jsonb` columns; descriptor
//! vectors as raw f32 bytes).

use serde::{Deserialize, Serialize};

pub use crate::recognize::geo::GeoPoint;

/// Milliseconds since the Unix epoch (0 if the clock is before 1970).
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX))
        .unwrap_or(0)
}

/// A place: somewhere robots visit repeatedly and AR users ask about.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct PlaceRecord {
    pub id: u64,
    pub name: String,
    #[serde(default)]
    pub labels: Vec<String>,
    pub created_at_ms: i64,
    pub updated_at_ms: i64,
    /// Where the place is, if known (the geo prior's; else its scenes' locations stand in).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub location: Option<GeoPoint>,
}

/// A rectangle in one frame of one scene (pixels of the uploaded frame).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Region {
    /// The scene whose frame the region refers to (none: any template image of the place).
    #[serde(default)]
    pub scene: Option<u64>,
    #[serde(default)]
    pub frame: u32,
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

/// An edit of an annotation: each field that is `Some` replaces the stored one (`region:
/// Some(None)` removes the region).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AnnotationChange {
    pub text: Option<String>,
    pub payload: Option<serde_json::Value>,
    pub region: Option<Option<Region>>,
}

impl AnnotationChange {
    /// Applies the change to `record`.
    pub fn apply(&self, record: &mut AnnotationRecord) {
        if let Some(text) = &self.text {
            record.text.clone_from(text);
        }
        if let Some(payload) = &self.payload {
            record.payload = payload.clone();
        }
        if let Some(region) = &self.region {
            record.region.clone_from(region);
        }
    }
}

/// Information attached to a place, returned with every match of it.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct AnnotationRecord {
    pub id: u64,
    pub place: u64,
    pub text: String,
    #[serde(default)]
    pub payload: serde_json::Value,
    #[serde(default)]
    pub region: Option<Region>,
    pub created_at_ms: i64,
}

/// An annotation payload as the API promises it: a JSON object. `null` (what annotations created without a
/// payload stored before schema 4) becomes `{}`; any other non-object value is kept under `"value"`, so
/// no data is dropped.
pub fn payload_object(payload: serde_json::Value) -> serde_json::Map<String, serde_json::Value> {
    match payload {
        serde_json::Value::Object(map) => map,
        serde_json::Value::Null => serde_json::Map::new(),
        other => serde_json::Map::from_iter([("value".to_string(), other)]),
    }
}

/// Width and height of one uploaded frame, in pixels.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, utoipa::ToSchema)]
pub struct FrameSize {
    pub width: u32,
    pub height: u32,
}

/// A landmark box in one frame of an uploaded scene, in whole pixels, with an optional label.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Landmark {
    /// 1 to `limits.max_text_bytes` (default 4096) bytes; absent for an unlabelled box.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(min_length = 1, max_length = 4096)]
    pub label: Option<String>,
    #[serde(default)]
    pub frame: u32,
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

/// How a scene's frames map pixels to directions (schema 8).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Projection {
    /// A pinhole camera.
    #[default]
    Perspective,
    /// A 360-degree panorama: 360 degrees across the width, `360 * height / width` degrees down,
    /// centred on the horizon (so width >= 2 x height; 2:1 is the full sphere, wider is a
    /// cylindrical band).
    Equirectangular,
}

impl Projection {
    /// True for the default, which stored records leave out.
    pub fn is_perspective(&self) -> bool {
        *self == Projection::Perspective
    }
}

/// One visit of a place in one condition: a short sequence of frames.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct SceneRecord {
    pub id: u64,
    pub place: u64,
    pub condition: String,
    #[serde(default)]
    pub captured_at: Option<String>,
    #[serde(default)]
    pub landmarks: Vec<Landmark>,
    /// Number of frames (descriptors stored in the `frames` tree under this scene id).
    pub frames: u32,
    /// Decoded size of each frame; empty for scenes stored before schema 4, whose sizes were not kept.
    #[serde(default)]
    pub frame_sizes: Vec<FrameSize>,
    /// sha256 (hex) of each raw frame in the `blobs` tree; empty when raw frames are not kept.
    #[serde(default)]
    pub blobs: Vec<String>,
    /// sha256 (hex) of each frame's label map (8-bit PNG) in the `blobs` tree; empty when the
    /// upload had none (schema 6).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub label_maps: Vec<String>,
    /// How the frames map pixels to directions (schema 8; absent = perspective).
    #[serde(default, skip_serializing_if = "Projection::is_perspective")]
    pub projection: Projection,
    /// sha256 (hex) of each frame's depth map (16-bit gray PNG, millimetres, 0 = no reading) in
    /// the `blobs` tree; empty when the upload had none (schema 8).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub depth_maps: Vec<String>,
    /// Where the scene was taken, if the robot knew.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub location: Option<GeoPoint>,
    pub descriptor_len: u32,
    pub created_at_ms: i64,
}

/// A place's trained LORS model.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ModelRecord {
    pub place: u64,
    /// Scene ids in the order of W's rows and columns.
    pub scene_ids: Vec<u64>,
    /// W, s x s, row-major rows.
    pub w: Vec<Vec<f64>>,
    /// Representativeness rho_i = ||row i of W||_1.
    pub rho: Vec<f64>,
    /// Indices into `scene_ids` of the kept templates, by rho descending.
    pub kept: Vec<usize>,
    pub lambda: f64,
    pub gamma: f64,
    /// Row sums of the Gram matrix (picks the one kept scene when every row of W vanished).
    #[serde(default)]
    pub gram_row_sums: Vec<f64>,
    pub objective: Vec<f64>,
    pub iterations: usize,
    pub converged: bool,
    pub trained_at_ms: i64,
    pub train_ms: u64,
    /// Scenes left out of the solve as repeats of a solved scene (cosine of at least `lors.merge_cosine`),
    /// each with the solved scene that stands for it. Never templates themselves.
    #[serde(default)]
    pub merged: Vec<MergedScene>,
    /// Scenes left out because the solve already held `lors.max_scenes` scenes (the order is in
    /// `placerec::jobs::plan`). Never templates; a later training may take them in.
    #[serde(default)]
    pub over_cap: Vec<u64>,
}

/// A scene represented in its place's model by a near-identical solved scene.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, utoipa::ToSchema)]
pub struct MergedScene {
    pub scene: u64,
    pub into: u64,
}

impl ModelRecord {
    /// Scene ids of the kept templates.
    pub fn kept_scene_ids(&self) -> Vec<u64> {
        self.kept
            .iter()
            .filter_map(|&i| self.scene_ids.get(i).copied())
            .collect()
    }
}

/// Lifecycle of a background job.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    /// Whether the job will not change any more.
    pub fn is_final(self) -> bool {
        matches!(self, Self::Succeeded | Self::Failed | Self::Cancelled)
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Running => "running",
            Self::Succeeded => "succeeded",
            Self::Failed => "failed",
            Self::Cancelled => "cancelled",
        }
    }
}

/// Why a job exists.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobKind {
    /// Requested by an admin (all or some places).
    Retrain,
    /// Started by the debouncer for places with new scenes.
    Dirty,
}

/// A place that failed to train inside a job.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, utoipa::ToSchema)]
pub struct PlaceFailure {
    pub place: u64,
    pub error: String,
}

/// A persisted training job.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct JobRecord {
    pub id: u64,
    pub kind: JobKind,
    pub state: JobState,
    /// Places to train, in order.
    pub places: Vec<u64>,
    /// Places finished (trained or failed); a resumed job skips them. While a job runs, its progress is
    /// kept in the `job_progress` tree instead and folded in here when it ends; the store's job readers
    /// return both merged.
    #[serde(default)]
    pub done_places: Vec<u64>,
    /// Places that failed to train (merged from the `job_progress` tree like `done_places`).
    #[serde(default)]
    pub failures: Vec<PlaceFailure>,
    /// Lambda override for this job (none: the runtime setting).
    #[serde(default)]
    pub lambda: Option<f64>,
    pub created_at_ms: i64,
    #[serde(default)]
    pub started_at_ms: Option<i64>,
    #[serde(default)]
    pub finished_at_ms: Option<i64>,
    #[serde(default)]
    pub error: Option<String>,
    #[serde(default)]
    pub cancel_requested: bool,
    /// How often the job was resumed after a crash or restart.
    #[serde(default)]
    pub resumed: u32,
    /// The re-rank phase, once the job's places are trained (absent when no re-ranker is set).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rerank: Option<RerankProgress>,
    /// The feature phase, once the job's places are trained (absent while verification is off).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub features: Option<FeatureProgress>,
}

impl JobRecord {
    /// A new queued job of `kind` over `places`, created now.
    pub fn queued(id: u64, kind: JobKind, places: Vec<u64>, lambda: Option<f64>) -> JobRecord {
        JobRecord {
            id,
            kind,
            state: JobState::Queued,
            places,
            done_places: Vec::new(),
            failures: Vec::new(),
            lambda,
            created_at_ms: now_ms(),
            started_at_ms: None,
            finished_at_ms: None,
            error: None,
            cancel_requested: false,
            resumed: 0,
            rerank: None,
            features: None,
        }
    }

    /// Asks the job to stop: a queued job is cancelled at once, a running one is marked for the
    /// node running it. `false` (nothing changed) for a job that has ended.
    pub fn ask_to_cancel(&mut self) -> bool {
        match self.state {
            JobState::Queued => {
                self.state = JobState::Cancelled;
                self.cancel_requested = true;
                self.finished_at_ms = Some(now_ms());
                true
            }
            JobState::Running => {
                self.cancel_requested = true;
                true
            }
            _ => false,
        }
    }
}

/// Progress of a job's feature phase: local features of its places' kept templates, for
/// geometric verification.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq, utoipa::ToSchema)]
pub struct FeatureProgress {
    /// Templates extracted by this job, found already extracted, and left without features (no
    /// raw frame kept, a frame too small or featureless). Counted when the phase ends.
    pub templates_extracted: usize,
    pub templates_already: usize,
    pub templates_without: usize,
    pub started_at_ms: i64,
    /// When the phase ended (absent while it runs).
    #[serde(default)]
    pub finished_at_ms: Option<i64>,
}

/// Progress of a job's re-rank phase: the second stage's models of its places.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq, utoipa::ToSchema)]
pub struct RerankProgress {
    /// `halge` or `hierarchical`.
    pub mode: String,
    /// Places whose model was fitted (or found impossible) so far, of `total`.
    pub done: usize,
    pub total: usize,
    /// Places left without a model (e.g. one template, or no stored frames for edges).
    pub without_model: usize,
    pub started_at_ms: i64,
    /// When the phase ended (absent while it runs).
    #[serde(default)]
    pub finished_at_ms: Option<i64>,
}

/// API key roles; a higher role includes every lower one (admin may query and upload).
#[derive(
    Serialize,
    Deserialize,
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Query,
    Robot,
    Admin,
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Query => "query",
            Self::Robot => "robot",
            Self::Admin => "admin",
        })
    }
}

impl std::str::FromStr for Role {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "query" => Ok(Self::Query),
            "robot" => Ok(Self::Robot),
            "admin" => Ok(Self::Admin),
            other => Err(format!(
                "unknown role {other:?} (expected query, robot or admin)"
            )),
        }
    }
}

/// An API key; the key itself is never stored, only its sha256 (the tree key).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct KeyRecord {
    pub id: u64,
    pub role: Role,
    #[serde(default)]
    pub label: String,
    pub created_at_ms: i64,
    #[serde(default)]
    pub revoked: bool,
}
