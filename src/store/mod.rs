//! Durable storage behind one interface, [`Store`], with two backends:
//! - [`sled_store`] (the default): sled in the data directory, bulky bytes in segment files beside it;
//!   one process per database.
//! - [`postgres_store`]: a PostgreSQL database that several placerec nodes can share
//!   (`storage.backend = "postgres"`).
//!
//! Both keep the same promises, which `tests/storage_conformance.rs` checks on each: a write method
//! returns only once its change is durable (except the `*_in_job` methods, durable after the next
//! [`Store::flush`]); writes that touch several records are atomic; ids are never 0 and grow in
//! creation order, so listings in id order are creation order; a model write clears a place's dirty
//! mark only if its generation is still the one training read; API keys are also held in memory,
//! reloaded by the write that changes them.

mod last_read;
pub mod migrate;
pub mod postgres_store;
pub mod records;
pub mod segments;
pub mod sled_store;

use std::collections::HashSet;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use sha2::{Digest, Sha256};

pub use records::*;

pub use postgres_store::{ClusterLock, MapListener, PostgresConfig, PostgresStore};
pub use sled_store::SledStore;

/// Storage errors.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("storage error: {0}")]
    Sled(#[from] sled::Error),
    #[error("corrupt record: {0}")]
    Corrupt(String),
    #[error(
        "the database has schema version {found}, but this placerec only knows versions up to {supported}; \
         run a newer placerec (or restore a backup) -- refusing to open it"
    )]
    SchemaTooNew { found: u32, supported: u32 },
    #[error("{what} {id} not found")]
    NotFound { what: &'static str, id: u64 },
    #[error("invalid data: {0}")]
    Invalid(String),
    #[error("a store lock was poisoned by a panic")]
    Poisoned,
    #[error("segment file error: {0}")]
    Io(String),
    #[error("PostgreSQL error: {0}")]
    Postgres(postgres::Error),
    /// No connection to PostgreSQL could be had in time (the database is down or unreachable).
    #[error("PostgreSQL is unavailable: {0}")]
    Unavailable(String),
}

impl From<postgres::Error> for StoreError {
    /// A lost connection or a server shutting down is the database being away, which a caller
    /// may retry, not a fault in the request: those become `Unavailable`.
    fn from(e: postgres::Error) -> Self {
        let connection_lost = e.is_closed()
            || match e.code() {
                Some(code) => {
                    let code = code.code();
                    // Class 08 is "connection exception"; 57P01..57P03 are shutdown and start-up.
                    code.starts_with("08") || matches!(code, "57P01" | "57P02" | "57P03")
                }
                // No SQLSTATE means the error is the client's own: I/O, a closed socket.
                None => std::error::Error::source(&e)
                    .is_some_and(|source| source.downcast_ref::<std::io::Error>().is_some()),
            };
        if connection_lost {
            StoreError::Unavailable(e.to_string())
        } else {
            StoreError::Postgres(e)
        }
    }
}

/// A sha256 named in hex, as scene records name blobs (`None` if malformed).
pub(crate) fn parse_hash(hash_hex: &str) -> Option<[u8; 32]> {
    hex::decode(hash_hex)
        .ok()
        .and_then(|h| <[u8; 32]>::try_from(h).ok())
}

/// The key of an entity id.
pub fn be_u64(id: u64) -> [u8; 8] {
    id.to_be_bytes()
}

pub(crate) fn to_json<T: serde::Serialize>(value: &T) -> Result<Vec<u8>, StoreError> {
    serde_json::to_vec(value).map_err(|e| StoreError::Corrupt(format!("encode: {e}")))
}

pub(crate) fn from_json<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, StoreError> {
    serde_json::from_slice(bytes).map_err(|e| StoreError::Corrupt(format!("decode: {e}")))
}

/// Descriptor codec: f32 little-endian, no header (the length is in the scene record).
pub fn encode_descriptor(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Inverse of [`encode_descriptor`].
pub fn decode_descriptor(bytes: &[u8]) -> Result<Vec<f32>, StoreError> {
    if bytes.len() % 4 != 0 {
        return Err(StoreError::Corrupt(format!(
            "descriptor of {} bytes is not a whole number of f32",
            bytes.len()
        )));
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// sha256 of `bytes`.
pub fn sha256(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

/// A scene as uploaded, with descriptors computed.
pub struct NewScene {
    pub place: u64,
    pub condition: String,
    pub captured_at: Option<String>,
    pub landmarks: Vec<Landmark>,
    /// One descriptor per frame, all of the same length.
    pub descriptors: Vec<Vec<f32>>,
    /// Decoded size of each frame (empty when unknown; otherwise one per descriptor).
    pub frame_sizes: Vec<FrameSize>,
    /// Raw frame bytes to keep content-addressed (empty: keep none).
    pub raw_frames: Vec<Vec<u8>>,
    /// One 8-bit PNG label map per frame, kept content-addressed whatever `raw_frames` is (they are
    /// the uploader's knowledge, not derivable from the frames), or none.
    pub label_maps: Vec<Vec<u8>>,
    /// How the frames map pixels to directions.
    pub projection: Projection,
    /// One 16-bit PNG depth map (millimetres) per frame, aligned with it, kept content-addressed
    /// like the label maps (another sensor's reading, not derivable from the frames), or none.
    pub depth_maps: Vec<Vec<u8>>,
    /// A panorama scene's view-by-view descriptor of its middle frame, encoded by the caller
    /// (`features::panorama::ViewDescriptor::to_bytes`); stored in the same transaction.
    pub panorama_views: Option<Vec<u8>>,
    /// Where the scene was taken, if the robot knew.
    pub location: Option<GeoPoint>,
}

/// What one [`Store::compact_segments`] did (on PostgreSQL, which reclaims space itself, only
/// `blobs_dropped` counts).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CompactionReport {
    /// Raw frames (and label and depth maps) that no scene named any more.
    pub blobs_dropped: usize,
    pub segments_retired: usize,
    /// Live bytes copied to the tail.
    pub bytes_moved: u64,
    /// Bytes given back to the file system.
    pub bytes_freed: u64,
}

/// Counts and sizes for the stats endpoint.
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct StoreStats {
    /// `sled` or `postgres`.
    pub backend: &'static str,
    pub places: usize,
    pub scenes: usize,
    pub frames: usize,
    pub models: usize,
    pub dirty_places: usize,
    pub blobs: usize,
    pub jobs: usize,
    pub keys: usize,
    /// Stored second-stage models (one per place and re-rank mode).
    pub rerank_models: usize,
    /// Template frames with stored local features (geometric verification), their bytes, and
    /// the mean per template (bounded by `matching.verify_max_keypoints`: 16 + 40 bytes a
    /// keypoint).
    pub local_feature_templates: usize,
    pub local_feature_bytes: u64,
    pub local_feature_bytes_per_template: u64,
    pub bytes_on_disk: u64,
}

/// Key records with the sha256 of their key.
pub type KeyList = Vec<([u8; 32], KeyRecord)>;

/// The checks every backend makes of a new scene before it writes anything: returns the
/// descriptor length and the frame count.
pub(crate) fn check_new_scene(scene: &NewScene) -> Result<(u32, u32), StoreError> {
    let descriptor_len = scene.descriptors.first().map_or(0, Vec::len);
    if scene.descriptors.is_empty() {
        return Err(StoreError::Invalid(
            "a scene needs at least one frame".into(),
        ));
    }
    if scene.descriptors.iter().any(|d| d.len() != descriptor_len) {
        return Err(StoreError::Invalid(
            "frame descriptors differ in length".into(),
        ));
    }
    let frame_count = u32::try_from(scene.descriptors.len())
        .map_err(|_| StoreError::Invalid("too many frames".into()))?;
    let per_frame = [
        (
            scene.frame_sizes.len(),
            "frame sizes and descriptors differ in count",
        ),
        (
            scene.label_maps.len(),
            "label maps and frames differ in count",
        ),
        (
            scene.depth_maps.len(),
            "depth maps and frames differ in count",
        ),
    ];
    for (count, message) in per_frame {
        if count != 0 && count != scene.descriptors.len() {
            return Err(StoreError::Invalid(message.into()));
        }
    }
    let descriptor_len = u32::try_from(descriptor_len)
        .map_err(|_| StoreError::Invalid("descriptor too long".into()))?;
    Ok((descriptor_len, frame_count))
}

/// The sha256 of each blob a new scene keeps, by kind.
pub(crate) struct SceneHashes {
    pub raw_frames: Vec<[u8; 32]>,
    pub label_maps: Vec<[u8; 32]>,
    pub depth_maps: Vec<[u8; 32]>,
}

impl SceneHashes {
    pub fn of(scene: &NewScene) -> Self {
        let hash_all = |blobs: &[Vec<u8>]| blobs.iter().map(|b| sha256(b)).collect();
        SceneHashes {
            raw_frames: hash_all(&scene.raw_frames),
            label_maps: hash_all(&scene.label_maps),
            depth_maps: hash_all(&scene.depth_maps),
        }
    }

    /// Every (hash, bytes) the scene keeps, each distinct hash once.
    pub fn distinct<'a>(&'a self, scene: &'a NewScene) -> Vec<(&'a [u8; 32], &'a [u8])> {
        let mut out: Vec<(&[u8; 32], &[u8])> = Vec::new();
        let all = self
            .raw_frames
            .iter()
            .zip(&scene.raw_frames)
            .chain(self.label_maps.iter().zip(&scene.label_maps))
            .chain(self.depth_maps.iter().zip(&scene.depth_maps));
        for (hash, bytes) in all {
            if !out.iter().any(|(h, _)| *h == hash) {
                out.push((hash, bytes.as_slice()));
            }
        }
        out
    }
}

/// The record of a new scene with id `id`, naming its blobs by `hashes`.
pub(crate) fn new_scene_record(
    id: u64,
    scene: &NewScene,
    hashes: &SceneHashes,
    (descriptor_len, frames): (u32, u32),
) -> SceneRecord {
    let names = |hashes: &[[u8; 32]]| hashes.iter().map(hex::encode).collect();
    SceneRecord {
        id,
        place: scene.place,
        condition: scene.condition.clone(),
        captured_at: scene.captured_at.clone(),
        landmarks: scene.landmarks.clone(),
        frames,
        frame_sizes: scene.frame_sizes.clone(),
        blobs: names(&hashes.raw_frames),
        label_maps: names(&hashes.label_maps),
        projection: scene.projection,
        depth_maps: names(&hashes.depth_maps),
        location: scene.location,
        descriptor_len,
        created_at_ms: now_ms(),
    }
}

/// `job` with its progress rows (finished place, failure if it failed) added to `done_places`
/// and `failures`, each place once.
pub(crate) fn merge_progress(mut job: JobRecord, rows: Vec<(u64, Option<String>)>) -> JobRecord {
    let mut done: HashSet<u64> = job.done_places.iter().copied().collect();
    let mut failed: HashSet<u64> = job.failures.iter().map(|f| f.place).collect();
    for (place, failure) in rows {
        if done.insert(place) {
            job.done_places.push(place);
        }
        if let Some(error) = failure {
            if failed.insert(place) {
                job.failures.push(PlaceFailure { place, error });
            }
        }
    }
    job
}

/// A fresh API key (shown once, stored only hashed) and its record.
pub(crate) fn new_api_key(id: u64, role: Role, label: &str) -> (String, KeyRecord) {
    use rand::RngCore;
    let mut secret = [0u8; 32];
    rand::rng().fill_bytes(&mut secret);
    let key = format!("prk_{}", hex::encode(secret));
    let record = KeyRecord {
        id,
        role,
        label: label.to_string(),
        created_at_ms: now_ms(),
        revoked: false,
    };
    (key, record)
}

/// The key records as last read from storage, held in memory because every request reads them.
#[derive(Default)]
pub(crate) struct KeyCache(std::sync::RwLock<Arc<KeyList>>);

impl KeyCache {
    pub fn get(&self) -> Arc<KeyList> {
        match self.0.read() {
            Ok(guard) => Arc::clone(&guard),
            // The guarded value is a whole Arc either way; a panicking writer cannot leave half of one.
            Err(poisoned) => Arc::clone(&poisoned.into_inner()),
        }
    }

    pub fn set(&self, keys: KeyList) {
        let keys = Arc::new(keys);
        match self.0.write() {
            Ok(mut guard) => *guard = keys,
            Err(poisoned) => *poisoned.into_inner() = keys,
        }
    }
}

fn single_node(what: &str) -> StoreError {
    StoreError::Invalid(format!(
        "the sled backend has one node: there is nothing to {what} (use storage.backend = \"postgres\")"
    ))
}

/// Which engine holds the data.
// One per process, behind an `Arc`: the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
enum Backend {
    Sled(SledStore),
    Postgres(PostgresStore),
}

/// Runs `$body` with `$store` bound to whichever backend `$self` has.
macro_rules! on_backend {
    ($self:ident, $store:ident => $body:expr) => {
        match &$self.backend {
            Backend::Sled($store) => $body,
            Backend::Postgres($store) => postgres_store::outside_async(|| $body),
        }
    };
}

/// The database. Cheap to share behind an `Arc`; all methods are blocking (call them off the async
/// runtime).
pub struct Store {
    backend: Backend,
    /// On PostgreSQL, what queries last read, for answers while the database is away.
    last_read: Option<last_read::LastRead>,
}

impl Store {
    /// Opens (creating if needed) the sled database in `dir` and migrates it to the latest schema.
    pub fn open(dir: &Path) -> Result<Self, StoreError> {
        SledStore::open(dir).map(Self::from)
    }

    /// [`Store::open`] without sled's periodic background flush, so that only explicit flushes
    /// make writes durable: lets a crash test tell the engine's own flushing from sled's.
    #[doc(hidden)]
    pub fn open_without_background_flush(dir: &Path) -> Result<Self, StoreError> {
        SledStore::open_without_background_flush(dir).map(Self::from)
    }

    /// Opens a sled database held in memory only (tests).
    pub fn temporary() -> Result<Self, StoreError> {
        SledStore::temporary().map(Self::from)
    }

    /// Connects to PostgreSQL and migrates its schema (under an advisory lock, so that nodes
    /// starting together do not race); refuses a schema newer than this placerec knows.
    pub fn open_postgres(config: &PostgresConfig) -> Result<Self, StoreError> {
        PostgresStore::open(config).map(Self::from)
    }

    /// Whether other nodes may share this database (PostgreSQL): the engine then claims jobs
    /// under leases and follows the map version instead of owning both.
    pub fn is_shared(&self) -> bool {
        matches!(self.backend, Backend::Postgres(_))
    }

    /// This node's name in job leases and model rows (`None` on sled, which has one node).
    pub fn node(&self) -> Option<&str> {
        match &self.backend {
            Backend::Sled(_) => None,
            Backend::Postgres(store) => Some(store.node()),
        }
    }

    /// Whether the database answers, as last seen (sled, in-process, always does; PostgreSQL as
    /// of the last reread of the keys, at most `postgres_store::KEY_REFRESH` ago). Reads no data.
    pub fn reachable(&self) -> bool {
        match &self.backend {
            Backend::Sled(_) => true,
            Backend::Postgres(store) => store.reachable(),
        }
    }

    /// The schema version of the open database.
    pub fn schema_version(&self) -> Result<u32, StoreError> {
        on_backend!(self, s => s.schema_version())
    }

    /// Makes every write so far durable.
    pub fn flush(&self) -> Result<(), StoreError> {
        on_backend!(self, s => s.flush())
    }

    // ---- places -------------------------------------------------------------------------------

    /// Creates a place.
    pub fn create_place(&self, name: &str, labels: &[String]) -> Result<PlaceRecord, StoreError> {
        on_backend!(self, s => s.create_place(name, labels))
    }

    /// A place by id (while PostgreSQL is away, as last read, if it was).
    pub fn get_place(&self, id: u64) -> Result<Option<PlaceRecord>, StoreError> {
        let known = |last: &last_read::LastRead| last.knows_place(id);
        let read = self.unless_away(known, || on_backend!(self, s => s.get_place(id)));
        match &self.last_read {
            Some(last) => last.place(id, read),
            None => read,
        }
    }

    /// `read`, unless the database did not answer its last check (at most
    /// `postgres_store::KEY_REFRESH` ago) and the last-read copy `knows` the answer: then
    /// `Unavailable` at once, for the copy to answer without first waiting out a connection
    /// timeout. What the copy does not know (e.g. a record this node just wrote, which the write
    /// evicted) is always read.
    fn unless_away<T>(
        &self,
        knows: impl FnOnce(&last_read::LastRead) -> bool,
        read: impl FnOnce() -> Result<T, StoreError>,
    ) -> Result<T, StoreError> {
        if self.last_read.as_ref().is_some_and(knows) && !self.reachable() {
            return Err(StoreError::Unavailable(
                "PostgreSQL did not answer its last check".into(),
            ));
        }
        read()
    }

    /// Evicts from the last-read copy what a successful write changed.
    fn wrote<T>(
        &self,
        written: Result<T, StoreError>,
        evict: impl FnOnce(&last_read::LastRead),
    ) -> Result<T, StoreError> {
        if let (Ok(_), Some(last)) = (&written, &self.last_read) {
            evict(last);
        }
        written
    }

    /// Up to `limit` places with ids above `after` (the previous page's cursor), and the cursor of the
    /// next page if there is one.
    pub fn list_places(
        &self,
        after: Option<u64>,
        limit: usize,
    ) -> Result<(Vec<PlaceRecord>, Option<u64>), StoreError> {
        self.list_places_where(after, limit, |_| true)
    }

    /// [`Store::list_places`] of the places `keep` accepts (a search): the page is filled from
    /// the places after `after` in id order, so the cursor works as for the full list.
    pub fn list_places_where(
        &self,
        after: Option<u64>,
        limit: usize,
        keep: impl Fn(&PlaceRecord) -> bool + Sync,
    ) -> Result<(Vec<PlaceRecord>, Option<u64>), StoreError> {
        on_backend!(self, s => s.list_places_where(after, limit, &keep))
    }

    /// All place ids, in creation order.
    pub fn place_ids(&self) -> Result<Vec<u64>, StoreError> {
        on_backend!(self, s => s.place_ids())
    }

    /// Changes a place's name and/or labels; `None` if it does not exist.
    pub fn update_place(
        &self,
        id: u64,
        name: Option<&str>,
        labels: Option<&[String]>,
    ) -> Result<Option<PlaceRecord>, StoreError> {
        let written = on_backend!(self, s => s.update_place(id, name, labels));
        self.wrote(written, |last| last.forget_place(id))
    }

    /// Sets (or with `None` removes) a place's location. `None` if the place does not exist.
    pub fn set_place_location(
        &self,
        id: u64,
        location: Option<GeoPoint>,
    ) -> Result<Option<PlaceRecord>, StoreError> {
        let written = on_backend!(self, s => s.set_place_location(id, location));
        self.wrote(written, |last| last.forget_place(id))
    }

    /// Deletes a place with its annotations, scenes, descriptors and model. `false` if it did not exist.
    pub fn delete_place(&self, id: u64) -> Result<bool, StoreError> {
        let written = on_backend!(self, s => s.delete_place(id));
        self.wrote(written, |last| last.forget_everything_of(id))
    }

    // ---- second-stage models ---------------------------------------------------------------------

    /// Stores second-stage models of re-rank mode `mode` (place, bytes), durably.
    pub fn put_rerank_models(&self, mode: u8, models: &[(u64, Vec<u8>)]) -> Result<(), StoreError> {
        on_backend!(self, s => s.put_rerank_models(mode, models))
    }

    /// Every stored model of mode `mode`, by ascending place.
    pub fn rerank_models(&self, mode: u8) -> Result<Vec<(u64, Vec<u8>)>, StoreError> {
        on_backend!(self, s => s.rerank_models(mode))
    }

    /// Count and total bytes of the stored models of mode `mode`.
    pub fn rerank_model_bytes(&self, mode: u8) -> Result<(usize, usize), StoreError> {
        on_backend!(self, s => s.rerank_model_bytes(mode))
    }

    // ---- annotations --------------------------------------------------------------------------

    /// Attaches an annotation to a place.
    pub fn add_annotation(
        &self,
        place: u64,
        text: &str,
        payload: serde_json::Value,
        region: Option<Region>,
    ) -> Result<AnnotationRecord, StoreError> {
        let written = on_backend!(self, s => s.add_annotation(place, text, payload, region));
        self.wrote(written, |last| last.forget_annotations(place))
    }

    /// A place's annotations, oldest first (while PostgreSQL is away, as last read, if they were).
    pub fn annotations_of(&self, place: u64) -> Result<Vec<AnnotationRecord>, StoreError> {
        let known = |last: &last_read::LastRead| last.knows_annotations(place);
        let read = self.unless_away(known, || on_backend!(self, s => s.annotations_of(place)));
        match &self.last_read {
            Some(last) => last.annotations(place, read),
            None => read,
        }
    }

    /// Changes an annotation's text, payload and/or region (`Some(None)` removes the region);
    /// `None` if the place has no such annotation.
    pub fn update_annotation(
        &self,
        place: u64,
        id: u64,
        change: AnnotationChange,
    ) -> Result<Option<AnnotationRecord>, StoreError> {
        let written = on_backend!(self, s => s.update_annotation(place, id, change));
        self.wrote(written, |last| last.forget_annotations(place))
    }

    /// Removes one annotation; `false` if it did not exist.
    pub fn delete_annotation(&self, place: u64, id: u64) -> Result<bool, StoreError> {
        let written = on_backend!(self, s => s.delete_annotation(place, id));
        self.wrote(written, |last| last.forget_annotations(place))
    }

    // ---- scenes -------------------------------------------------------------------------------

    /// Stores a scene, its descriptors and (optionally) raw frames, and marks the place dirty, in one
    /// transaction; returns once durable.
    pub fn add_scene(&self, scene: NewScene) -> Result<SceneRecord, StoreError> {
        let written = on_backend!(self, s => s.add_scene(scene));
        if let (Ok(record), Some(last)) = (&written, &self.last_read) {
            last.forget_scene(record.place, record.id);
        }
        written
    }

    /// A place's scenes in upload order.
    pub fn scenes_of(&self, place: u64) -> Result<Vec<SceneRecord>, StoreError> {
        on_backend!(self, s => s.scenes_of(place))
    }

    /// One scene of a place.
    pub fn get_scene(&self, place: u64, scene: u64) -> Result<Option<SceneRecord>, StoreError> {
        on_backend!(self, s => s.get_scene(place, scene))
    }

    /// The condition of one scene of a place, `None` if there is no such scene (while
    /// PostgreSQL is away, as last read, if it was): what a query's answer names.
    pub fn scene_condition(&self, place: u64, scene: u64) -> Result<Option<String>, StoreError> {
        let known = |last: &last_read::LastRead| last.knows_condition(place, scene);
        let read = self.unless_away(known, || {
            self.get_scene(place, scene)
                .map(|found| found.map(|s| s.condition))
        });
        match &self.last_read {
            Some(last) => last.condition(place, scene, read),
            None => read,
        }
    }

    /// The frame descriptors of a scene, in frame order.
    pub fn scene_descriptors(&self, scene: &SceneRecord) -> Result<Vec<Vec<f32>>, StoreError> {
        on_backend!(self, s => s.scene_descriptors(scene))
    }

    /// The encoded view-by-view descriptor of a panorama scene, if one was stored.
    pub fn panorama_views(&self, place: u64, scene: u64) -> Result<Option<Vec<u8>>, StoreError> {
        on_backend!(self, s => s.panorama_views(place, scene))
    }

    /// Stores the view-by-view descriptor of a panorama scene stored without one (a version-8
    /// upload, described later from its kept raw frame).
    pub fn put_panorama_views(
        &self,
        place: u64,
        scene: u64,
        views: &[u8],
    ) -> Result<(), StoreError> {
        on_backend!(self, s => s.put_panorama_views(place, scene, views))
    }

    /// Stores the local features of template frames, `((place, scene), bytes)`, durably. A
    /// place's features replace what it had for the same scene.
    pub fn put_local_features(&self, features: &[((u64, u64), Vec<u8>)]) -> Result<(), StoreError> {
        on_backend!(self, s => s.put_local_features(features))
    }

    /// The stored local features of a template frame, if training extracted them.
    pub fn local_features(&self, place: u64, scene: u64) -> Result<Option<Vec<u8>>, StoreError> {
        on_backend!(self, s => s.local_features(place, scene))
    }

    /// Whether a template frame has stored local features (a lookup, no read).
    pub fn has_local_features(&self, place: u64, scene: u64) -> Result<bool, StoreError> {
        on_backend!(self, s => s.has_local_features(place, scene))
    }

    /// How many template frames have stored local features, and their bytes.
    pub fn local_feature_bytes(&self) -> Result<(usize, u64), StoreError> {
        on_backend!(self, s => s.local_feature_bytes())
    }

    /// A raw frame by its sha256.
    pub fn blob(&self, hash: &[u8; 32]) -> Result<Option<Vec<u8>>, StoreError> {
        on_backend!(self, s => s.blob(hash))
    }

    /// A raw frame by its sha256 in hex, as a scene record names it (`None` also for a malformed
    /// name).
    pub fn blob_hex(&self, hash_hex: &str) -> Result<Option<Vec<u8>>, StoreError> {
        match parse_hash(hash_hex) {
            Some(hash) => self.blob(&hash),
            None => Ok(None),
        }
    }

    /// Gives back the space of deleted scenes: drops the raw frames no scene names any more and,
    /// on sled, rewrites the segments whose live bytes are at most `max_live_fraction` of them
    /// (PostgreSQL's vacuum reclaims its own space).
    pub fn compact_segments(&self, max_live_fraction: f64) -> Result<CompactionReport, StoreError> {
        on_backend!(self, s => s.compact_segments(max_live_fraction))
    }

    // ---- models and dirty marks ---------------------------------------------------------------

    /// Places awaiting training with their dirty generation, by place id.
    pub fn dirty_places(&self) -> Result<Vec<(u64, u64)>, StoreError> {
        on_backend!(self, s => s.dirty_places())
    }

    /// The dirty generation of a place, if dirty.
    pub fn dirty_generation(&self, place: u64) -> Result<Option<u64>, StoreError> {
        on_backend!(self, s => s.dirty_generation(place))
    }

    /// Stores a trained model; clears the place's dirty mark if its generation is still `generation`.
    /// Fails with `NotFound` if the place was deleted meanwhile.
    pub fn put_model(
        &self,
        model: &ModelRecord,
        generation: Option<u64>,
    ) -> Result<(), StoreError> {
        on_backend!(self, s => s.put_model(model, generation))
    }

    /// [`Store::put_model`] for a place of job `job`, recording the place as finished in the same
    /// transaction. Durable after the next [`Store::flush`] (or any flushing write).
    pub fn put_model_in_job(
        &self,
        job: u64,
        model: &ModelRecord,
        generation: Option<u64>,
    ) -> Result<(), StoreError> {
        on_backend!(self, s => s.put_model_in_job(job, model, generation))
    }

    /// Removes a place's model (e.g. when it has no scenes left) and its dirty mark if unchanged.
    pub fn remove_model(&self, place: u64, generation: Option<u64>) -> Result<(), StoreError> {
        on_backend!(self, s => s.remove_model(place, generation))
    }

    /// [`Store::remove_model`] for a place of job `job`, recording the place as finished in the same
    /// transaction. Durable after the next [`Store::flush`].
    pub fn remove_model_in_job(
        &self,
        job: u64,
        place: u64,
        generation: Option<u64>,
    ) -> Result<(), StoreError> {
        on_backend!(self, s => s.remove_model_in_job(job, place, generation))
    }

    /// A place's model.
    pub fn get_model(&self, place: u64) -> Result<Option<ModelRecord>, StoreError> {
        on_backend!(self, s => s.get_model(place))
    }

    /// Every stored model, by place id.
    pub fn models(&self) -> Result<Vec<ModelRecord>, StoreError> {
        on_backend!(self, s => s.models())
    }

    /// Replaces the kept templates and gamma of many models at once (a gamma change; no solve).
    pub fn update_model_selections(&self, models: &[ModelRecord]) -> Result<(), StoreError> {
        on_backend!(self, s => s.update_model_selections(models))
    }

    // ---- jobs ---------------------------------------------------------------------------------

    /// A fresh job id.
    pub fn new_job_id(&self) -> Result<u64, StoreError> {
        on_backend!(self, s => s.new_job_id())
    }

    /// Inserts or replaces a job record (durably). Progress rows of the job stay (readers merge them), so a
    /// record written from an older copy loses no finished place.
    pub fn put_job(&self, job: &JobRecord) -> Result<(), StoreError> {
        on_backend!(self, s => s.put_job(job))
    }

    /// Records a place of job `job` as finished without a model write: `failure` is the error of a place
    /// that failed to train (`None`: nothing to train, e.g. deleted meanwhile). Durable after the
    /// next [`Store::flush`].
    pub fn record_job_place(
        &self,
        job: u64,
        place: u64,
        failure: Option<&str>,
    ) -> Result<(), StoreError> {
        on_backend!(self, s => s.record_job_place(job, place, failure))
    }

    /// The progress rows of a job: each finished place with its failure (if it failed), by place id.
    pub fn job_progress(&self, job: u64) -> Result<Vec<(u64, Option<String>)>, StoreError> {
        on_backend!(self, s => s.job_progress(job))
    }

    /// Writes `job` with every progress row folded into it and removes the rows. Returns the
    /// record as written.
    pub fn compact_job(&self, job: &JobRecord) -> Result<JobRecord, StoreError> {
        on_backend!(self, s => s.compact_job(job))
    }

    /// A job by id, its progress rows merged in.
    pub fn get_job(&self, id: u64) -> Result<Option<JobRecord>, StoreError> {
        on_backend!(self, s => s.get_job(id))
    }

    /// Id and state of every job, oldest first (cheaper than [`Store::jobs`]: progress is not merged).
    pub fn job_states(&self) -> Result<Vec<(u64, JobState)>, StoreError> {
        on_backend!(self, s => s.job_states())
    }

    /// Jobs newest first, up to `limit`, with ids below `before` (the previous page's cursor).
    pub fn list_jobs(
        &self,
        before: Option<u64>,
        limit: usize,
    ) -> Result<(Vec<JobRecord>, Option<u64>), StoreError> {
        on_backend!(self, s => s.list_jobs(before, limit))
    }

    /// Every job, oldest first, progress rows merged in.
    pub fn jobs(&self) -> Result<Vec<JobRecord>, StoreError> {
        on_backend!(self, s => s.jobs())
    }

    /// Queued and running jobs, oldest first, progress rows merged in.
    pub fn active_jobs(&self) -> Result<Vec<JobRecord>, StoreError> {
        match &self.backend {
            Backend::Sled(store) => {
                let mut active = Vec::new();
                for (id, state) in store.job_states()? {
                    if !state.is_final() {
                        active.extend(store.get_job(id)?);
                    }
                }
                Ok(active)
            }
            Backend::Postgres(store) => postgres_store::outside_async(|| store.active_jobs()),
        }
    }

    /// Asks job `id` to stop: a queued job is cancelled at once, a running one is marked
    /// `cancel_requested` for whoever runs it. Returns the record as written (`None`: no such
    /// job). On PostgreSQL the record is locked meanwhile, so no other node's write is lost.
    pub fn request_cancel(&self, id: u64) -> Result<Option<JobRecord>, StoreError> {
        match &self.backend {
            Backend::Sled(store) => {
                let Some(mut job) = store.get_job(id)? else {
                    return Ok(None);
                };
                if job.ask_to_cancel() {
                    store.put_job(&job)?;
                }
                Ok(Some(job))
            }
            Backend::Postgres(store) => postgres_store::outside_async(|| store.request_cancel(id)),
        }
    }

    // ---- several nodes (PostgreSQL only; see `migrations/postgres/0002_nodes.sql`) ---------------

    /// The map version (`None` on sled: no other node changes the map).
    pub fn map_version(&self) -> Result<Option<u64>, StoreError> {
        match &self.backend {
            Backend::Sled(_) => Ok(None),
            Backend::Postgres(store) => {
                postgres_store::outside_async(|| store.map_version().map(Some))
            }
        }
    }

    /// The models other nodes wrote after map version `since`, and every trained place.
    pub fn models_written_since(
        &self,
        since: u64,
    ) -> Result<(Vec<ModelRecord>, Vec<u64>), StoreError> {
        match &self.backend {
            Backend::Sled(_) => Err(single_node("follow other nodes' models")),
            Backend::Postgres(store) => {
                postgres_store::outside_async(|| store.models_written_since(since))
            }
        }
    }

    /// A connection that waits for map changes (`None` on sled).
    pub fn listen_map(&self) -> Result<Option<MapListener>, StoreError> {
        match &self.backend {
            Backend::Sled(_) => Ok(None),
            Backend::Postgres(store) => {
                postgres_store::outside_async(|| store.listen_map().map(Some))
            }
        }
    }

    /// Claims the oldest job no live node holds, for `lease` (see [`PostgresStore::claim_job`]).
    pub fn claim_job(&self, lease: Duration) -> Result<Option<u64>, StoreError> {
        match &self.backend {
            Backend::Sled(_) => Err(single_node("claim jobs")),
            Backend::Postgres(store) => postgres_store::outside_async(|| store.claim_job(lease)),
        }
    }

    /// Extends this node's lease on job `id`: `Some(cancel_requested)` while it holds it, `None`
    /// once it lost it.
    pub fn renew_lease(&self, id: u64, lease: Duration) -> Result<Option<bool>, StoreError> {
        match &self.backend {
            Backend::Sled(_) => Err(single_node("lease jobs")),
            Backend::Postgres(store) => {
                postgres_store::outside_async(|| store.renew_lease(id, lease))
            }
        }
    }

    /// Gives up this node's lease on job `id` (nothing to do on sled).
    pub fn release_job(&self, id: u64) -> Result<(), StoreError> {
        match &self.backend {
            Backend::Sled(_) => Ok(()),
            Backend::Postgres(store) => postgres_store::outside_async(|| store.release_job(id)),
        }
    }

    /// The node holding job `id`'s lease and whether it still runs (`None`: nobody holds it, or
    /// sled).
    pub fn job_lease(&self, id: u64) -> Result<Option<(String, bool)>, StoreError> {
        match &self.backend {
            Backend::Sled(_) => Ok(None),
            Backend::Postgres(store) => postgres_store::outside_async(|| store.job_lease(id)),
        }
    }

    /// Runs `work` holding `lock` across every node of the database (on sled, one process has
    /// the database, and `work` just runs).
    pub fn exclusive<R: Send>(
        &self,
        lock: ClusterLock,
        work: impl FnOnce() -> R + Send,
    ) -> Result<R, StoreError> {
        match &self.backend {
            Backend::Sled(_) => Ok(work()),
            Backend::Postgres(store) => {
                postgres_store::outside_async(|| store.exclusive(lock, work))
            }
        }
    }

    // ---- API keys -----------------------------------------------------------------------------

    /// Creates an API key; returns the key (shown once, never stored) and its record.
    pub fn create_key(&self, role: Role, label: &str) -> Result<(String, KeyRecord), StoreError> {
        on_backend!(self, s => s.create_key(role, label))
    }

    /// Every key record with its hash, from memory (no storage access): what request authentication
    /// compares against. Up to date with every [`Store::create_key`] and [`Store::revoke_key`]
    /// this process returned.
    pub fn cached_keys(&self) -> Arc<KeyList> {
        on_backend!(self, s => s.cached_keys())
    }

    /// The record stored under a key hash.
    pub fn key_by_hash(&self, hash: &[u8; 32]) -> Result<Option<KeyRecord>, StoreError> {
        on_backend!(self, s => s.key_by_hash(hash))
    }

    /// Every key record with its hash, by hash.
    pub fn keys(&self) -> Result<Vec<([u8; 32], KeyRecord)>, StoreError> {
        on_backend!(self, s => s.keys())
    }

    /// Revokes a key by id; `false` if no such key.
    pub fn revoke_key(&self, id: u64) -> Result<bool, StoreError> {
        on_backend!(self, s => s.revoke_key(id))
    }

    // ---- meta and stats -----------------------------------------------------------------------

    /// A JSON value stored by name (settings an admin changed at runtime, and the like).
    pub fn meta_json<T: serde::de::DeserializeOwned + Send>(
        &self,
        name: &str,
    ) -> Result<Option<T>, StoreError> {
        on_backend!(self, s => s.meta_json(name))
    }

    /// Stores a JSON value by name (durably).
    pub fn put_meta_json<T: serde::Serialize + Sync>(
        &self,
        name: &str,
        value: &T,
    ) -> Result<(), StoreError> {
        on_backend!(self, s => s.put_meta_json(name, value))
    }

    /// Counts of every kind of record and the size on disk.
    pub fn stats(&self) -> Result<StoreStats, StoreError> {
        on_backend!(self, s => s.stats())
    }
}

impl From<SledStore> for Store {
    fn from(store: SledStore) -> Self {
        Store {
            backend: Backend::Sled(store),
            // sled is in the process: it is never away.
            last_read: None,
        }
    }
}

impl From<PostgresStore> for Store {
    fn from(store: PostgresStore) -> Self {
        Store {
            backend: Backend::Postgres(store),
            last_read: Some(last_read::LastRead::default()),
        }
    }
}
