//! The embedded backend (the default): sled in one directory, with the bulky bytes (frame descriptors, raw
//! frames) in append-only segment files beside it ([`segments`]): sled holds their locations.
//!
//! # Key layout
//! All ids are `u64` drawn from sled's `generate_id() + 1` (so 0 is never an id) and encoded big-endian, so
//! iteration order is creation order and a place's rows form one contiguous prefix.
//!
//! | tree          | key                                   | value                                         |
//! |---------------|---------------------------------------|-----------------------------------------------|
//! | `places`      | place (8)                             | JSON [`PlaceRecord`]                          |
//! | `annotations` | place (8) ++ annotation (8)           | JSON [`AnnotationRecord`]                     |
//! | `scenes`      | place (8) ++ scene (8)                | JSON [`SceneRecord`]                          |
//! | `frame_locations` | scene (8) ++ frame index (4, u32 BE) | [`segments::Location`] (20) of the descriptor: `descriptor_len` f32 little-endian |
//! | `blob_locations`  | sha256 of the raw bytes (32)     | [`segments::Location`] (20) of the JPEG/PNG bytes as uploaded |
//! | `feature_locations` | place (8) ++ scene (8)         | [`segments::Location`] (20) of a template frame's local features: frame (4, u32 BE) ++ `geometry::LocalFeatures::to_bytes` |
//! | `models`      | place (8)                             | JSON [`ModelRecord`]                          |
//! | `dirty`       | place (8)                             | dirty generation (8, u64 BE)                  |
//! | `jobs`        | job (8)                               | JSON [`JobRecord`]                            |
//! | `job_progress`| job (8) ++ place (8)                  | empty (finished) or UTF-8 error (failed)      |
//! | `keys`        | sha256 of the API key (32)            | JSON [`KeyRecord`]                            |
//! | `meta`        | `schema_version`                      | u32 BE                                        |
//! | `meta`        | `runtime_settings`                    | JSON (gamma, lambda, threshold, margin)       |
//! | `rerank`      | place (8) ++ mode (1: HALGE, 2: hier.)| JSON `FittedHalge` or edges (`jobs::rerank`) |
//!
//! The dirty generation changes on every upload to a place; a training run clears the mark only if the
//! generation is still the one it read (compare-and-swap), so a scene uploaded during training is not lost.
//! Blobs are shared by content, so deleting a place leaves them; [`Store::compact_segments`] drops those
//! no scene names and gives back the segment space of everything deleted.
//!
//! A running job records each finished place as one `job_progress` row, written in the same transaction as
//! the place's model, instead of rewriting its whole record (which holds every place id). When the job ends
//! the rows are folded into the record's `done_places` / `failures` and removed; until then [`Store::get_job`]
//! and the job listings return the union of record and rows.
//!
//! A scene's bytes are appended to the segments and synced before the transaction that records
//! their locations, so a committed location always finds its bytes.
//!
//! Every write method returns only after `Db::flush`, so a caller may acknowledge it as durable, except the
//! `*_in_job` methods of the training worker, which leave the flush to the caller so that it can flush many
//! places at once; sled recovers a prefix of its log with transactions whole, so after a crash a progress
//! row exists only together with the model written with it. Writes touching several trees run in one sled
//! transaction.
//!
//! API keys are also held in memory (read by every request); the copy is reloaded by [`Store::create_key`]
//! and [`Store::revoke_key`] before they return. No other process can change the keys meanwhile: sled locks
//! the database directory for one process, so `placerec keys create` fails while a server has it open.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use sled::transaction::{ConflictableTransactionError, TransactionError, Transactional};

use super::segments::{Location, SegmentLog};
use super::*;

/// Where a database directory keeps its segment files.
fn segment_dir(dir: &Path) -> PathBuf {
    dir.join("segments")
}

/// Key of a place's second-stage model of one mode.
fn rerank_key(place: u64, mode: u8) -> [u8; 9] {
    let mut key = [0u8; 9];
    key[..8].copy_from_slice(&be_u64(place));
    key[8] = mode;
    key
}

fn pair_key(a: u64, b: u64) -> [u8; 16] {
    let mut key = [0u8; 16];
    key[..8].copy_from_slice(&a.to_be_bytes());
    key[8..].copy_from_slice(&b.to_be_bytes());
    key
}

fn frame_key(scene: u64, frame: u32) -> [u8; 12] {
    let mut key = [0u8; 12];
    key[..8].copy_from_slice(&scene.to_be_bytes());
    key[8..].copy_from_slice(&frame.to_be_bytes());
    key
}

fn decode_u64(bytes: &[u8]) -> Result<u64, StoreError> {
    let raw: [u8; 8] = bytes
        .try_into()
        .map_err(|_| StoreError::Corrupt(format!("expected 8 bytes, found {}", bytes.len())))?;
    Ok(u64::from_be_bytes(raw))
}

/// Maps a transaction result, turning an abort into the inner error.
fn tx_result<T>(result: Result<T, TransactionError<StoreError>>) -> Result<T, StoreError> {
    result.map_err(|e| match e {
        TransactionError::Abort(inner) => inner,
        TransactionError::Storage(inner) => StoreError::Sled(inner),
    })
}

fn abort(e: StoreError) -> ConflictableTransactionError<StoreError> {
    ConflictableTransactionError::Abort(e)
}

/// Values copied per batch by [`Store::compact_segments`]: bounds what one batch holds in memory.
const COMPACTION_BATCH_BYTES: usize = 64 << 20;

/// The tree of template frames' local-feature locations. New trees need no migration: an older
/// database simply has none, and its templates are extracted at their next training.
const FEATURE_LOCATIONS: &str = "feature_locations";

/// The sled database and its segment files.
pub struct SledStore {
    db: sled::Db,
    places: sled::Tree,
    annotations: sled::Tree,
    scenes: sled::Tree,
    /// Where each frame descriptor lives in [`Store::segments`].
    frame_locations: sled::Tree,
    /// Where each raw frame, label map and depth map lives in [`Store::segments`].
    blob_locations: sled::Tree,
    /// Where the local features of a template frame live in [`Store::segments`]: key (place,
    /// scene). Derived data, written by training while geometric verification is on.
    feature_locations: sled::Tree,
    /// The descriptor and raw-frame bytes (see [`segments`] for why they are not in sled).
    segments: SegmentLog,
    /// The directory of a [`Store::temporary`]'s segments, removed with the store.
    _temporary_dir: Option<tempfile::TempDir>,
    models: sled::Tree,
    dirty: sled::Tree,
    jobs: sled::Tree,
    job_progress: sled::Tree,
    keys: sled::Tree,
    meta: sled::Tree,
    /// Second-stage models: key place (be u64) + mode byte, value the model's bytes.
    rerank: sled::Tree,
    /// View-by-view descriptors of panorama scenes: key (place, scene), value the encoded views.
    panoramas: sled::Tree,
    /// Every key record by hash, as last read from the `keys` tree (see [`Store::cached_keys`]).
    key_cache: KeyCache,
    /// Serialises writes that first scan a prefix and then delete it (sled transactions cannot scan), and
    /// key writes with the reload of [`Store::key_cache`] (so an older reload never replaces a newer one).
    structure_lock: Mutex<()>,
    /// One [`Store::compact_segments`] at a time.
    compaction_lock: Mutex<()>,
}

impl SledStore {
    /// Opens (creating if needed) the database in `dir` and migrates it to the latest schema.
    pub fn open(dir: &Path) -> Result<Self, StoreError> {
        let db = sled::Config::new().path(dir).open()?;
        Self::from_db(db, SegmentLog::open(&segment_dir(dir))?, None)
    }

    /// [`Store::open`] without sled's periodic background flush, so that only explicit flushes
    /// make writes durable: lets a crash test tell the engine's own flushing from sled's.
    #[doc(hidden)]
    pub fn open_without_background_flush(dir: &Path) -> Result<Self, StoreError> {
        let db = sled::Config::new().path(dir).flush_every_ms(None).open()?;
        Self::from_db(db, SegmentLog::open(&segment_dir(dir))?, None)
    }

    /// Opens a database held in memory only (tests).
    pub fn temporary() -> Result<Self, StoreError> {
        let db = sled::Config::new().temporary(true).open()?;
        let dir = tempfile::tempdir().map_err(|e| StoreError::Io(e.to_string()))?;
        let segments = SegmentLog::open(dir.path())?;
        Self::from_db(db, segments, Some(dir))
    }

    fn from_db(
        db: sled::Db,
        segments: SegmentLog,
        temporary_dir: Option<tempfile::TempDir>,
    ) -> Result<Self, StoreError> {
        migrate::migrate_to(&db, &segments, migrate::LATEST_VERSION)?;
        Ok(Self {
            places: db.open_tree("places")?,
            annotations: db.open_tree("annotations")?,
            scenes: db.open_tree("scenes")?,
            frame_locations: db.open_tree(migrate::FRAME_LOCATIONS)?,
            blob_locations: db.open_tree(migrate::BLOB_LOCATIONS)?,
            feature_locations: db.open_tree(FEATURE_LOCATIONS)?,
            segments,
            _temporary_dir: temporary_dir,
            models: db.open_tree("models")?,
            dirty: db.open_tree("dirty")?,
            jobs: db.open_tree("jobs")?,
            job_progress: db.open_tree("job_progress")?,
            keys: db.open_tree("keys")?,
            meta: db.open_tree("meta")?,
            rerank: db.open_tree("rerank")?,
            panoramas: db.open_tree("panoramas")?,
            key_cache: KeyCache::default(),
            structure_lock: Mutex::new(()),
            compaction_lock: Mutex::new(()),
            db,
        })
        .and_then(|store| {
            store.reload_key_cache()?;
            Ok(store)
        })
    }

    /// The schema version of the open database.
    pub fn schema_version(&self) -> Result<u32, StoreError> {
        migrate::schema_version(&self.db)
    }

    /// Makes every write so far durable.
    pub fn flush(&self) -> Result<(), StoreError> {
        self.db.flush()?;
        Ok(())
    }

    fn next_id(&self) -> Result<u64, StoreError> {
        Ok(self.db.generate_id()?.saturating_add(1))
    }

    fn lock(&self) -> Result<std::sync::MutexGuard<'_, ()>, StoreError> {
        self.structure_lock.lock().map_err(|_| StoreError::Poisoned)
    }

    // ---- places -------------------------------------------------------------------------------

    /// Creates a place.
    pub fn create_place(&self, name: &str, labels: &[String]) -> Result<PlaceRecord, StoreError> {
        let now = now_ms();
        let record = PlaceRecord {
            id: self.next_id()?,
            name: name.to_string(),
            labels: labels.to_vec(),
            created_at_ms: now,
            updated_at_ms: now,
            location: None,
        };
        self.places.insert(be_u64(record.id), to_json(&record)?)?;
        self.flush()?;
        Ok(record)
    }

    /// A place by id.
    pub fn get_place(&self, id: u64) -> Result<Option<PlaceRecord>, StoreError> {
        self.places
            .get(be_u64(id))?
            .map(|v| from_json(&v))
            .transpose()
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
        keep: impl Fn(&PlaceRecord) -> bool,
    ) -> Result<(Vec<PlaceRecord>, Option<u64>), StoreError> {
        let start = after.map_or(0, |a| a.saturating_add(1));
        let mut out = Vec::new();
        let mut more = false;
        for entry in self.places.range(be_u64(start)..) {
            let (_, value) = entry?;
            let record = from_json::<PlaceRecord>(&value)?;
            if !keep(&record) {
                continue;
            }
            if out.len() == limit {
                more = true;
                break;
            }
            out.push(record);
        }
        let next = if more { out.last().map(|p| p.id) } else { None };
        Ok((out, next))
    }

    /// All place ids, in creation order.
    pub fn place_ids(&self) -> Result<Vec<u64>, StoreError> {
        self.places.iter().keys().map(|k| decode_u64(&k?)).collect()
    }

    /// Changes a place's name and/or labels; `None` if it does not exist.
    pub fn update_place(
        &self,
        id: u64,
        name: Option<&str>,
        labels: Option<&[String]>,
    ) -> Result<Option<PlaceRecord>, StoreError> {
        let _guard = self.lock()?;
        let Some(mut record) = self.get_place(id)? else {
            return Ok(None);
        };
        if let Some(name) = name {
            record.name = name.to_string();
        }
        if let Some(labels) = labels {
            record.labels = labels.to_vec();
        }
        record.updated_at_ms = now_ms();
        self.places.insert(be_u64(id), to_json(&record)?)?;
        self.flush()?;
        Ok(Some(record))
    }

    /// Sets (or with `None` removes) a place's location. `None` if the place does not exist.
    pub fn set_place_location(
        &self,
        id: u64,
        location: Option<GeoPoint>,
    ) -> Result<Option<PlaceRecord>, StoreError> {
        let _guard = self.lock()?;
        let Some(mut record) = self.get_place(id)? else {
            return Ok(None);
        };
        record.location = location;
        record.updated_at_ms = now_ms();
        self.places.insert(be_u64(id), to_json(&record)?)?;
        self.flush()?;
        Ok(Some(record))
    }

    /// Deletes a place with its annotations, scenes, descriptors and model. `false` if it did not exist.
    pub fn delete_place(&self, id: u64) -> Result<bool, StoreError> {
        let _guard = self.lock()?;
        let place_key = be_u64(id);
        if !self.places.contains_key(place_key)? {
            return Ok(false);
        }
        let annotation_keys: Vec<sled::IVec> = self
            .annotations
            .scan_prefix(place_key)
            .keys()
            .collect::<Result<_, _>>()?;
        let mut scene_keys = Vec::new();
        let mut frame_keys = Vec::new();
        for entry in self.scenes.scan_prefix(place_key) {
            let (key, value) = entry?;
            let scene: SceneRecord = from_json(&value)?;
            for frame in 0..scene.frames {
                frame_keys.push(frame_key(scene.id, frame));
            }
            scene_keys.push(key);
        }
        let result = (
            &self.places,
            &self.annotations,
            &self.scenes,
            &self.frame_locations,
            &self.models,
            &self.dirty,
        )
            .transaction(|(places, annotations, scenes, frames, models, dirty)| {
                places.remove(&place_key)?;
                for key in &annotation_keys {
                    annotations.remove(key)?;
                }
                for key in &scene_keys {
                    scenes.remove(key)?;
                }
                for key in &frame_keys {
                    frames.remove(key)?;
                }
                models.remove(&place_key)?;
                dirty.remove(&place_key)?;
                Ok(())
            });
        tx_result(result)?;
        // Derived data: a crash before this leaves models of a place that no longer exists, which
        // nothing reads (they are looked up by indexed place) and the next write of the place's
        // id never reuses.
        for key in self.rerank.scan_prefix(place_key).keys() {
            self.rerank.remove(key?)?;
        }
        for key in self.panoramas.scan_prefix(place_key).keys() {
            self.panoramas.remove(key?)?;
        }
        for key in self.feature_locations.scan_prefix(place_key).keys() {
            self.feature_locations.remove(key?)?;
        }
        self.flush()?;
        Ok(true)
    }

    // ---- second-stage models ---------------------------------------------------------------------

    /// Stores second-stage models of re-rank mode `mode` (place, bytes), durably.
    pub fn put_rerank_models(&self, mode: u8, models: &[(u64, Vec<u8>)]) -> Result<(), StoreError> {
        let mut batch = sled::Batch::default();
        for (place, bytes) in models {
            batch.insert(&rerank_key(*place, mode)[..], bytes.as_slice());
        }
        self.rerank.apply_batch(batch)?;
        self.flush()?;
        Ok(())
    }

    /// Every stored model of mode `mode`, by ascending place.
    pub fn rerank_models(&self, mode: u8) -> Result<Vec<(u64, Vec<u8>)>, StoreError> {
        let mut out = Vec::new();
        for entry in self.rerank.iter() {
            let (key, value) = entry?;
            if key.len() == 9 && key[8] == mode {
                let place = u64::from_be_bytes(key[..8].try_into().unwrap_or([0; 8]));
                out.push((place, value.to_vec()));
            }
        }
        Ok(out)
    }

    /// Count and total bytes of the stored models of mode `mode`.
    pub fn rerank_model_bytes(&self, mode: u8) -> Result<(usize, usize), StoreError> {
        let mut count = 0;
        let mut bytes = 0;
        for entry in self.rerank.iter() {
            let (key, value) = entry?;
            if key.len() == 9 && key[8] == mode {
                count += 1;
                bytes += value.len();
            }
        }
        Ok((count, bytes))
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
        let record = AnnotationRecord {
            id: self.next_id()?,
            place,
            text: text.to_string(),
            payload,
            region,
            created_at_ms: now_ms(),
        };
        let value = to_json(&record)?;
        let key = pair_key(place, record.id);
        let result = (&self.places, &self.annotations).transaction(|(places, annotations)| {
            if places.get(be_u64(place))?.is_none() {
                return Err(abort(StoreError::NotFound {
                    what: "place",
                    id: place,
                }));
            }
            annotations.insert(&key, value.as_slice())?;
            Ok(())
        });
        tx_result(result)?;
        self.flush()?;
        Ok(record)
    }

    /// A place's annotations, oldest first.
    pub fn annotations_of(&self, place: u64) -> Result<Vec<AnnotationRecord>, StoreError> {
        self.annotations
            .scan_prefix(be_u64(place))
            .values()
            .map(|v| from_json(&v?))
            .collect()
    }

    /// Changes an annotation's text, payload and/or region (`Some(None)` removes the region);
    /// `None` if the place has no such annotation.
    pub fn update_annotation(
        &self,
        place: u64,
        id: u64,
        change: AnnotationChange,
    ) -> Result<Option<AnnotationRecord>, StoreError> {
        let key = pair_key(place, id);
        let result = self.annotations.transaction(|annotations| {
            let Some(value) = annotations.get(key)? else {
                return Ok(None);
            };
            let mut record: AnnotationRecord = from_json(&value).map_err(abort)?;
            change.apply(&mut record);
            annotations.insert(key.as_slice(), to_json(&record).map_err(abort)?)?;
            Ok(Some(record))
        });
        let record = tx_result(result)?;
        self.flush()?;
        Ok(record)
    }

    /// Removes one annotation; `false` if it did not exist.
    pub fn delete_annotation(&self, place: u64, id: u64) -> Result<bool, StoreError> {
        let removed = self.annotations.remove(pair_key(place, id))?.is_some();
        self.flush()?;
        Ok(removed)
    }

    // ---- scenes -------------------------------------------------------------------------------

    /// Stores a scene, its descriptors and (optionally) raw frames, and marks the place dirty, in one
    /// transaction; returns once durable.
    pub fn add_scene(&self, scene: NewScene) -> Result<SceneRecord, StoreError> {
        let sizes = check_new_scene(&scene)?;
        let hashes = SceneHashes::of(&scene);
        let record = new_scene_record(self.next_id()?, &scene, &hashes, sizes);
        let generation = self.next_id()?;
        let value = to_json(&record)?;
        let encoded: Vec<Vec<u8>> = scene
            .descriptors
            .iter()
            .map(|d| encode_descriptor(d))
            .collect();
        // Refused before any bytes are appended, so a common mistake wastes no segment space
        // (the transaction checks again).
        if !self.places.contains_key(be_u64(scene.place))? {
            return Err(StoreError::NotFound {
                what: "place",
                id: scene.place,
            });
        }
        // Bytes first, durably, then the sled records that point at them (see `segments`).
        // Blobs already stored (by content) are not written again; two uploads racing with the
        // same new bytes both write them and the first location committed wins.
        let mut new_blobs: Vec<(&[u8; 32], &[u8])> = Vec::new();
        let mut stored_blobs: Vec<(&[u8; 32], &[u8])> = Vec::new();
        for (hash, bytes) in hashes.distinct(&scene) {
            if self.blob_locations.contains_key(hash)? {
                stored_blobs.push((hash, bytes));
            } else {
                new_blobs.push((hash, bytes));
            }
        }
        let values: Vec<&[u8]> = encoded
            .iter()
            .map(Vec::as_slice)
            .chain(new_blobs.iter().map(|(_, bytes)| *bytes))
            .collect();
        let mut locations = self.segments.append(&values)?;
        let place_key = be_u64(scene.place);
        let scene_key = pair_key(scene.place, record.id);
        let _guard = self.lock()?;
        // A compaction (which runs under the same lock) may have dropped a blob found stored
        // above, if every scene that used it was deleted meanwhile: such a blob is written now.
        let mut dropped = Vec::new();
        for &(hash, bytes) in &stored_blobs {
            if !self.blob_locations.contains_key(hash)? {
                dropped.push((hash, bytes));
            }
        }
        if !dropped.is_empty() {
            let values: Vec<&[u8]> = dropped.iter().map(|(_, bytes)| *bytes).collect();
            locations.extend(self.segments.append(&values)?);
            new_blobs.extend(dropped);
        }
        let (frame_places, blob_places) = locations.split_at(encoded.len());
        let result = (
            &self.places,
            &self.scenes,
            &self.frame_locations,
            &self.blob_locations,
            &self.dirty,
            &self.panoramas,
        )
            .transaction(|(places, scenes, frames, blobs, dirty, panoramas)| {
                if places.get(place_key)?.is_none() {
                    return Err(abort(StoreError::NotFound {
                        what: "place",
                        id: scene.place,
                    }));
                }
                scenes.insert(&scene_key, value.as_slice())?;
                for (index, location) in (0u32..).zip(frame_places) {
                    frames.insert(&frame_key(record.id, index), &location.to_bytes())?;
                }
                for ((hash, _), location) in new_blobs.iter().zip(blob_places) {
                    if blobs.get(hash)?.is_none() {
                        blobs.insert(hash.as_slice(), &location.to_bytes())?;
                    }
                }
                if let Some(views) = &scene.panorama_views {
                    panoramas.insert(&scene_key, views.as_slice())?;
                }
                dirty.insert(&place_key, &be_u64(generation))?;
                Ok(())
            });
        tx_result(result)?;
        self.flush()?;
        Ok(record)
    }

    /// A place's scenes in upload order.
    pub fn scenes_of(&self, place: u64) -> Result<Vec<SceneRecord>, StoreError> {
        self.scenes
            .scan_prefix(be_u64(place))
            .values()
            .map(|v| from_json(&v?))
            .collect()
    }

    /// One scene of a place.
    pub fn get_scene(&self, place: u64, scene: u64) -> Result<Option<SceneRecord>, StoreError> {
        self.scenes
            .get(pair_key(place, scene))?
            .map(|v| from_json(&v))
            .transpose()
    }

    /// The frame descriptors of a scene, in frame order.
    pub fn scene_descriptors(&self, scene: &SceneRecord) -> Result<Vec<Vec<f32>>, StoreError> {
        (0..scene.frames)
            .map(|frame| {
                let bytes = self
                    .read_value(&self.frame_locations, &frame_key(scene.id, frame))?
                    .ok_or_else(|| {
                        StoreError::Corrupt(format!(
                            "scene {} lacks frame {frame} descriptor",
                            scene.id
                        ))
                    })?;
                decode_descriptor(&bytes)
            })
            .collect()
    }

    /// The encoded view-by-view descriptor of a panorama scene, if one was stored.
    pub fn panorama_views(&self, place: u64, scene: u64) -> Result<Option<Vec<u8>>, StoreError> {
        Ok(self
            .panoramas
            .get(pair_key(place, scene))?
            .map(|v| v.to_vec()))
    }

    /// Stores the view-by-view descriptor of a panorama scene stored without one (a version-8
    /// upload, described later from its kept raw frame).
    pub fn put_panorama_views(
        &self,
        place: u64,
        scene: u64,
        views: &[u8],
    ) -> Result<(), StoreError> {
        self.panoramas.insert(pair_key(place, scene), views)?;
        self.flush()
    }

    /// Stores the local features of template frames, `((place, scene), bytes)`, durably: the
    /// bytes are appended and synced before their locations are committed. A place's features
    /// replace what it had for the same scene.
    pub fn put_local_features(&self, features: &[((u64, u64), Vec<u8>)]) -> Result<(), StoreError> {
        if features.is_empty() {
            return Ok(());
        }
        let values: Vec<&[u8]> = features.iter().map(|(_, b)| b.as_slice()).collect();
        let locations = self.segments.append(&values)?;
        let mut batch = sled::Batch::default();
        for (((place, scene), _), location) in features.iter().zip(locations) {
            batch.insert(&pair_key(*place, *scene)[..], &location.to_bytes()[..]);
        }
        self.feature_locations.apply_batch(batch)?;
        self.flush()
    }

    /// The stored local features of a template frame, if training extracted them.
    pub fn local_features(&self, place: u64, scene: u64) -> Result<Option<Vec<u8>>, StoreError> {
        self.read_value(&self.feature_locations, &pair_key(place, scene))
    }

    /// Whether a template frame has stored local features (a lookup, no read).
    pub fn has_local_features(&self, place: u64, scene: u64) -> Result<bool, StoreError> {
        Ok(self
            .feature_locations
            .contains_key(pair_key(place, scene))?)
    }

    /// How many template frames have stored local features, and their bytes.
    pub fn local_feature_bytes(&self) -> Result<(usize, u64), StoreError> {
        let mut count = 0;
        let mut bytes = 0;
        for location in self.feature_locations.iter().values() {
            count += 1;
            bytes += u64::from(Location::from_bytes(&location?)?.len);
        }
        Ok((count, bytes))
    }

    /// A raw frame by its sha256.
    pub fn blob(&self, hash: &[u8; 32]) -> Result<Option<Vec<u8>>, StoreError> {
        self.read_value(&self.blob_locations, hash)
    }

    /// The bytes that `tree`'s `key` locates in the segments, if it has a location. A
    /// compaction may move the value and retire its old segment between the lookup and the read;
    /// then the read fails, the location has changed, and the new one is read.
    fn read_value(&self, tree: &sled::Tree, key: &[u8]) -> Result<Option<Vec<u8>>, StoreError> {
        let Some(location) = tree.get(key)? else {
            return Ok(None);
        };
        match self.segments.read(Location::from_bytes(&location)?) {
            Ok(bytes) => Ok(Some(bytes)),
            Err(first) => match tree.get(key)? {
                Some(moved) if moved != location => {
                    self.segments.read(Location::from_bytes(&moved)?).map(Some)
                }
                _ => Err(first),
            },
        }
    }

    // ---- segment compaction -------------------------------------------------------------------

    /// Gives back the space of deleted scenes: drops the locations of raw frames no scene names
    /// any more, then copies the live values of every segment (but the one appended to) whose
    /// live bytes are at most `max_live_fraction` of it to the tail, and retires it. Uploads and
    /// reads go on meanwhile: a value's location is swapped only if it is still the one that was
    /// copied, and a segment is retired only once no flushed location points into it.
    pub fn compact_segments(&self, max_live_fraction: f64) -> Result<CompactionReport, StoreError> {
        let _one_at_a_time = self
            .compaction_lock
            .lock()
            .map_err(|_| StoreError::Poisoned)?;
        let blobs_dropped = self.drop_unnamed_blobs()?;
        let lengths = self.segments.segment_lengths()?;
        let tail = self.segments.tail_segment()?;
        let live = self.live_bytes(lengths.len())?;
        let candidates: HashSet<u32> = (0u32..)
            .zip(lengths.iter().zip(&live))
            .filter(|&(segment, (&len, &live))| {
                segment < tail && len > 0 && live as f64 <= max_live_fraction * len as f64
            })
            .map(|(segment, _)| segment)
            .collect();
        let mut report = CompactionReport {
            blobs_dropped,
            ..CompactionReport::default()
        };
        if candidates.is_empty() {
            return Ok(report);
        }
        for tree in [
            &self.frame_locations,
            &self.blob_locations,
            &self.feature_locations,
        ] {
            // Only a compaction moves values (and one runs at a time), while deletes leave the
            // bytes in place, so every location found here can be read.
            let in_candidates = tree
                .iter()
                .map(|entry| -> Result<Option<_>, StoreError> {
                    let (key, location) = entry?;
                    let at = Location::from_bytes(&location)?;
                    if !candidates.contains(&at.segment) {
                        return Ok(None);
                    }
                    Ok(Some(((key, location), self.segments.read(at)?)))
                })
                .filter_map(Result::transpose);
            report.bytes_moved += self.segments.append_in_batches(
                in_candidates,
                COMPACTION_BATCH_BYTES,
                |moved| {
                    for ((key, old), new) in moved {
                        // Lost only to a delete or to features written anew (uploads never
                        // rewrite a location): nothing to move then.
                        let _ =
                            tree.compare_and_swap(key, Some(old), Some(new.to_bytes().as_slice()))?;
                    }
                    Ok(())
                },
            )?;
        }
        self.flush()?;
        // Whatever still points into a candidate (a swap that lost to a concurrent change cannot:
        // only uploads write locations, and they write the tail) keeps it alive.
        let still_live = self.live_bytes(lengths.len())?;
        for segment in candidates {
            if still_live[segment as usize] == 0 {
                report.bytes_freed += self.segments.retire(segment)?;
                report.segments_retired += 1;
            }
        }
        Ok(report)
    }

    /// Live bytes per segment: the lengths of the values that a location points at.
    fn live_bytes(&self, segments: usize) -> Result<Vec<u64>, StoreError> {
        let mut live = vec![0u64; segments];
        for tree in [
            &self.frame_locations,
            &self.blob_locations,
            &self.feature_locations,
        ] {
            for location in tree.iter().values() {
                let location = Location::from_bytes(&location?)?;
                if let Some(bytes) = live.get_mut(location.segment as usize) {
                    *bytes += u64::from(location.len);
                }
            }
        }
        Ok(live)
    }

    /// Removes the locations of raw frames, label maps and depth maps that no scene names (their
    /// scenes were deleted; blobs are shared by content, so only a full scan knows). Runs under
    /// the structure lock, which `add_scene` holds from its last look at the blobs to its commit.
    fn drop_unnamed_blobs(&self) -> Result<usize, StoreError> {
        let _guard = self.lock()?;
        let mut named: HashSet<[u8; 32]> = HashSet::new();
        for value in self.scenes.iter().values() {
            let scene: SceneRecord = from_json(&value?)?;
            for hex_hash in scene
                .blobs
                .iter()
                .chain(&scene.label_maps)
                .chain(&scene.depth_maps)
            {
                named.extend(parse_hash(hex_hash));
            }
        }
        let mut dropped = 0;
        for key in self.blob_locations.iter().keys() {
            let key = key?;
            if !<[u8; 32]>::try_from(key.as_ref()).is_ok_and(|hash| named.contains(&hash)) {
                self.blob_locations.remove(&key)?;
                dropped += 1;
            }
        }
        if dropped > 0 {
            self.flush()?;
        }
        Ok(dropped)
    }

    // ---- models and dirty marks ---------------------------------------------------------------

    /// Places awaiting training with their dirty generation.
    pub fn dirty_places(&self) -> Result<Vec<(u64, u64)>, StoreError> {
        self.dirty
            .iter()
            .map(|entry| {
                let (k, v) = entry?;
                Ok((decode_u64(&k)?, decode_u64(&v)?))
            })
            .collect()
    }

    /// The dirty generation of a place, if dirty.
    pub fn dirty_generation(&self, place: u64) -> Result<Option<u64>, StoreError> {
        self.dirty
            .get(be_u64(place))?
            .map(|v| decode_u64(&v))
            .transpose()
    }

    /// Stores a trained model; clears the place's dirty mark if its generation is still `generation`.
    /// Fails with `NotFound` if the place was deleted meanwhile.
    pub fn put_model(
        &self,
        model: &ModelRecord,
        generation: Option<u64>,
    ) -> Result<(), StoreError> {
        self.write_model(model, generation, None)?;
        self.flush()
    }

    /// [`Store::put_model`] for a place of job `job`, recording the place as finished in the same
    /// transaction. Not flushed: durable after the next [`Store::flush`] (or any flushing write).
    pub fn put_model_in_job(
        &self,
        job: u64,
        model: &ModelRecord,
        generation: Option<u64>,
    ) -> Result<(), StoreError> {
        self.write_model(model, generation, Some(job))
    }

    fn write_model(
        &self,
        model: &ModelRecord,
        generation: Option<u64>,
        job: Option<u64>,
    ) -> Result<(), StoreError> {
        let value = to_json(model)?;
        let key = be_u64(model.place);
        let result = (&self.places, &self.models, &self.dirty, &self.job_progress).transaction(
            |(places, models, dirty, progress)| {
                if places.get(key)?.is_none() {
                    return Err(abort(StoreError::NotFound {
                        what: "place",
                        id: model.place,
                    }));
                }
                models.insert(&key, value.as_slice())?;
                let current = dirty.get(key)?;
                if let (Some(current), Some(generation)) = (current, generation) {
                    if current.as_ref() == be_u64(generation) {
                        dirty.remove(&key)?;
                    }
                }
                if let Some(job) = job {
                    progress.insert(&pair_key(job, model.place), &[] as &[u8])?;
                }
                Ok(())
            },
        );
        tx_result(result)
    }

    /// Removes a place's model (e.g. when it has no scenes left) and its dirty mark if unchanged.
    pub fn remove_model(&self, place: u64, generation: Option<u64>) -> Result<(), StoreError> {
        self.erase_model(place, generation, None)?;
        self.flush()
    }

    /// [`Store::remove_model`] for a place of job `job`, recording the place as finished in the same
    /// transaction. Not flushed.
    pub fn remove_model_in_job(
        &self,
        job: u64,
        place: u64,
        generation: Option<u64>,
    ) -> Result<(), StoreError> {
        self.erase_model(place, generation, Some(job))
    }

    fn erase_model(
        &self,
        place: u64,
        generation: Option<u64>,
        job: Option<u64>,
    ) -> Result<(), StoreError> {
        let key = be_u64(place);
        let result = (&self.models, &self.dirty, &self.job_progress).transaction(
            |(models, dirty, progress)| {
                models.remove(&key)?;
                if let Some(generation) = generation {
                    if dirty
                        .get(key)?
                        .is_some_and(|g| g.as_ref() == be_u64(generation))
                    {
                        dirty.remove(&key)?;
                    }
                }
                if let Some(job) = job {
                    progress.insert(&pair_key(job, place), &[] as &[u8])?;
                }
                Ok(())
            },
        );
        tx_result(result)
    }

    /// A place's model.
    pub fn get_model(&self, place: u64) -> Result<Option<ModelRecord>, StoreError> {
        self.models
            .get(be_u64(place))?
            .map(|v| from_json(&v))
            .transpose()
    }

    /// Every stored model.
    pub fn models(&self) -> Result<Vec<ModelRecord>, StoreError> {
        self.models
            .iter()
            .values()
            .map(|v| from_json(&v?))
            .collect()
    }

    /// Replaces the kept templates and gamma of many models at once (a gamma change; no solve).
    pub fn update_model_selections(&self, models: &[ModelRecord]) -> Result<(), StoreError> {
        let mut batch = sled::Batch::default();
        for model in models {
            batch.insert(&be_u64(model.place), to_json(model)?);
        }
        self.models.apply_batch(batch)?;
        self.flush()?;
        Ok(())
    }

    // ---- jobs ---------------------------------------------------------------------------------

    /// A fresh job id.
    pub fn new_job_id(&self) -> Result<u64, StoreError> {
        self.next_id()
    }

    /// Inserts or replaces a job record (durably). Progress rows of the job stay (readers merge them), so a
    /// record written from an older copy loses no finished place.
    pub fn put_job(&self, job: &JobRecord) -> Result<(), StoreError> {
        self.jobs.insert(be_u64(job.id), to_json(job)?)?;
        self.flush()?;
        Ok(())
    }

    /// Records a place of job `job` as finished without a model write: `failure` is the error of a place
    /// that failed to train (`None`: nothing to train, e.g. deleted meanwhile). Not flushed.
    pub fn record_job_place(
        &self,
        job: u64,
        place: u64,
        failure: Option<&str>,
    ) -> Result<(), StoreError> {
        self.job_progress
            .insert(pair_key(job, place), failure.unwrap_or("").as_bytes())?;
        Ok(())
    }

    /// The progress rows of a job: each finished place with its failure (if it failed), by place id.
    pub fn job_progress(&self, job: u64) -> Result<Vec<(u64, Option<String>)>, StoreError> {
        self.job_progress
            .scan_prefix(be_u64(job))
            .map(|entry| {
                let (key, value) = entry?;
                let place = decode_u64(key.get(8..).unwrap_or_default())?;
                let failure = if value.is_empty() {
                    None
                } else {
                    Some(String::from_utf8_lossy(&value).into_owned())
                };
                Ok((place, failure))
            })
            .collect()
    }

    /// `job` with its progress rows added to `done_places` and `failures` (each place once).
    fn with_progress(&self, job: JobRecord) -> Result<JobRecord, StoreError> {
        let rows = self.job_progress(job.id)?;
        Ok(merge_progress(job, rows))
    }

    /// Writes `job` with every progress row folded into it and removes the rows, then flushes. Returns the
    /// record as written. A crash in between leaves record and rows, which readers merge to the same job.
    pub fn compact_job(&self, job: &JobRecord) -> Result<JobRecord, StoreError> {
        let merged = self.with_progress(job.clone())?;
        self.jobs.insert(be_u64(merged.id), to_json(&merged)?)?;
        let mut batch = sled::Batch::default();
        for key in self.job_progress.scan_prefix(be_u64(job.id)).keys() {
            batch.remove(key?);
        }
        self.job_progress.apply_batch(batch)?;
        self.flush()?;
        Ok(merged)
    }

    /// A job by id, its progress rows merged in.
    pub fn get_job(&self, id: u64) -> Result<Option<JobRecord>, StoreError> {
        self.jobs
            .get(be_u64(id))?
            .map(|v| from_json(&v).and_then(|job| self.with_progress(job)))
            .transpose()
    }

    /// Id and state of every job, oldest first (cheaper than [`Store::jobs`]: progress is not merged).
    pub fn job_states(&self) -> Result<Vec<(u64, JobState)>, StoreError> {
        self.jobs
            .iter()
            .values()
            .map(|v| from_json::<JobRecord>(&v?).map(|job| (job.id, job.state)))
            .collect()
    }

    /// Jobs newest first, up to `limit`, with ids below `before` (the previous page's cursor).
    pub fn list_jobs(
        &self,
        before: Option<u64>,
        limit: usize,
    ) -> Result<(Vec<JobRecord>, Option<u64>), StoreError> {
        let end = before.unwrap_or(u64::MAX);
        let mut out = Vec::new();
        let mut more = false;
        for entry in self.jobs.range(..be_u64(end)).rev() {
            let (_, value) = entry?;
            if out.len() == limit {
                more = true;
                break;
            }
            out.push(self.with_progress(from_json::<JobRecord>(&value)?)?);
        }
        let next = if more { out.last().map(|j| j.id) } else { None };
        Ok((out, next))
    }

    /// Every job, oldest first, progress rows merged in.
    pub fn jobs(&self) -> Result<Vec<JobRecord>, StoreError> {
        self.jobs
            .iter()
            .values()
            .map(|v| from_json(&v?).and_then(|job| self.with_progress(job)))
            .collect()
    }

    // ---- API keys -----------------------------------------------------------------------------

    /// Creates an API key; returns the key (shown once, never stored) and its record.
    pub fn create_key(&self, role: Role, label: &str) -> Result<(String, KeyRecord), StoreError> {
        let (key, record) = new_api_key(self.next_id()?, role, label);
        let _guard = self.lock()?;
        self.keys
            .insert(sha256(key.as_bytes()), to_json(&record)?)?;
        self.flush()?;
        self.reload_key_cache()?;
        Ok((key, record))
    }

    /// Every key record with its hash, from memory (see [`Store::cached_keys`]).
    pub fn cached_keys(&self) -> Arc<KeyList> {
        self.key_cache.get()
    }

    /// Re-reads the `keys` tree into the in-memory copy (callers hold the structure lock, or run at open).
    fn reload_key_cache(&self) -> Result<(), StoreError> {
        self.key_cache.set(self.keys()?);
        Ok(())
    }

    /// The record stored under a key hash.
    pub fn key_by_hash(&self, hash: &[u8; 32]) -> Result<Option<KeyRecord>, StoreError> {
        self.keys.get(hash)?.map(|v| from_json(&v)).transpose()
    }

    /// Every key record with its hash.
    pub fn keys(&self) -> Result<Vec<([u8; 32], KeyRecord)>, StoreError> {
        self.keys
            .iter()
            .map(|entry| {
                let (k, v) = entry?;
                let hash: [u8; 32] = k
                    .as_ref()
                    .try_into()
                    .map_err(|_| StoreError::Corrupt("key hash is not 32 bytes".into()))?;
                Ok((hash, from_json(&v)?))
            })
            .collect()
    }

    /// Revokes a key by id; `false` if no such key.
    pub fn revoke_key(&self, id: u64) -> Result<bool, StoreError> {
        let _guard = self.lock()?;
        for (hash, mut record) in self.keys()? {
            if record.id == id {
                record.revoked = true;
                self.keys.insert(hash, to_json(&record)?)?;
                self.flush()?;
                self.reload_key_cache()?;
                return Ok(true);
            }
        }
        Ok(false)
    }

    // ---- meta and stats -----------------------------------------------------------------------

    /// A JSON value from the meta tree.
    pub fn meta_json<T: serde::de::DeserializeOwned>(
        &self,
        name: &str,
    ) -> Result<Option<T>, StoreError> {
        self.meta
            .get(name.as_bytes())?
            .map(|v| from_json(&v))
            .transpose()
    }

    /// Stores a JSON value in the meta tree (durably).
    pub fn put_meta_json<T: serde::Serialize>(
        &self,
        name: &str,
        value: &T,
    ) -> Result<(), StoreError> {
        self.meta.insert(name.as_bytes(), to_json(value)?)?;
        self.flush()?;
        Ok(())
    }

    /// Counts of every tree and the size on disk.
    pub fn stats(&self) -> Result<StoreStats, StoreError> {
        let (feature_templates, feature_bytes) = self.local_feature_bytes()?;
        Ok(StoreStats {
            backend: "sled",
            places: self.places.len(),
            scenes: self.scenes.len(),
            frames: self.frame_locations.len(),
            models: self.models.len(),
            dirty_places: self.dirty.len(),
            blobs: self.blob_locations.len(),
            jobs: self.jobs.len(),
            keys: self.keys.len(),
            rerank_models: self.rerank.len(),
            local_feature_templates: feature_templates,
            local_feature_bytes: feature_bytes,
            local_feature_bytes_per_template: feature_bytes / (feature_templates.max(1) as u64),
            bytes_on_disk: self.db.size_on_disk()? + self.segments.bytes_on_disk()?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blob_hex(store: &SledStore, hash_hex: &str) -> Result<Option<Vec<u8>>, StoreError> {
        match parse_hash(hash_hex) {
            Some(hash) => store.blob(&hash),
            None => Ok(None),
        }
    }

    fn scene(place: u64, condition: &str, frames: usize) -> NewScene {
        NewScene {
            place,
            condition: condition.to_string(),
            captured_at: None,
            landmarks: Vec::new(),
            descriptors: (0..frames).map(|i| vec![i as f32, 0.5, -1.0]).collect(),
            frame_sizes: Vec::new(),
            raw_frames: vec![b"raw".to_vec()],
            label_maps: Vec::new(),
            projection: Projection::Perspective,
            depth_maps: Vec::new(),
            panorama_views: None,
            location: None,
        }
    }

    #[test]
    fn places_round_trip_and_paginate() -> Result<(), StoreError> {
        let store = SledStore::temporary()?;
        let ids: Vec<u64> = (0..5)
            .map(|i| store.create_place(&format!("p{i}"), &[]).map(|p| p.id))
            .collect::<Result<_, _>>()?;
        let (page, cursor) = store.list_places(None, 2)?;
        assert_eq!(page.iter().map(|p| p.id).collect::<Vec<_>>(), ids[..2]);
        let (page, cursor) = store.list_places(cursor, 2)?;
        assert_eq!(page.iter().map(|p| p.id).collect::<Vec<_>>(), ids[2..4]);
        let (page, cursor) = store.list_places(cursor, 2)?;
        assert_eq!(page.iter().map(|p| p.id).collect::<Vec<_>>(), ids[4..]);
        assert_eq!(cursor, None);
        Ok(())
    }

    #[test]
    fn scene_marks_dirty_and_model_clears_only_same_generation() -> Result<(), StoreError> {
        let store = SledStore::temporary()?;
        let place = store.create_place("a", &[])?.id;
        let s = store.add_scene(scene(place, "summer", 2))?;
        assert_eq!(store.scene_descriptors(&s)?[1], vec![1.0, 0.5, -1.0]);
        let generation = store.dirty_generation(place)?;
        assert!(generation.is_some());
        store.add_scene(scene(place, "winter", 1))?;
        let model = model_of(place, s.id);
        // Trained on the first generation only: a newer upload keeps the place dirty.
        store.put_model(&model, generation)?;
        assert!(store.dirty_generation(place)?.is_some());
        let newest = store.dirty_generation(place)?;
        store.put_model(&model, newest)?;
        assert!(store.dirty_generation(place)?.is_none());
        Ok(())
    }

    #[test]
    fn scene_for_missing_place_is_not_found_and_writes_nothing() -> Result<(), StoreError> {
        let store = SledStore::temporary()?;
        let err = store.add_scene(scene(42, "x", 1));
        assert!(matches!(err, Err(StoreError::NotFound { id: 42, .. })));
        assert_eq!(store.stats()?.frames, 0);
        assert_eq!(store.stats()?.blobs, 0);
        Ok(())
    }

    #[test]
    fn delete_place_removes_everything_of_it() -> Result<(), StoreError> {
        let store = SledStore::temporary()?;
        let keep = store.create_place("keep", &[])?.id;
        let gone = store.create_place("gone", &[])?.id;
        store.add_scene(scene(keep, "a", 2))?;
        store.add_scene(scene(gone, "a", 3))?;
        store.add_annotation(gone, "valve", serde_json::json!({"n": 3}), None)?;
        assert!(store.delete_place(gone)?);
        assert!(!store.delete_place(gone)?);
        let stats = store.stats()?;
        assert_eq!((stats.places, stats.scenes, stats.frames), (1, 1, 2));
        assert!(store.annotations_of(gone)?.is_empty());
        Ok(())
    }

    #[test]
    fn keys_are_stored_hashed_and_revocable() -> Result<(), StoreError> {
        let store = SledStore::temporary()?;
        let (key, record) = store.create_key(Role::Robot, "r1")?;
        let found = store.key_by_hash(&sha256(key.as_bytes()))?;
        assert_eq!(found.as_ref().map(|r| r.role), Some(Role::Robot));
        assert!(store.keys()?.iter().all(|(h, _)| h != key.as_bytes()));
        assert!(store.revoke_key(record.id)?);
        assert_eq!(
            store
                .key_by_hash(&sha256(key.as_bytes()))?
                .map(|r| r.revoked),
            Some(true)
        );
        Ok(())
    }

    fn model_of(place: u64, scene: u64) -> ModelRecord {
        ModelRecord {
            place,
            scene_ids: vec![scene],
            w: vec![vec![1.0]],
            rho: vec![1.0],
            kept: vec![0],
            lambda: 1.0,
            gamma: 0.9,
            gram_row_sums: vec![1.0],
            objective: vec![],
            iterations: 1,
            converged: true,
            trained_at_ms: 0,
            train_ms: 0,
            merged: Vec::new(),
            over_cap: Vec::new(),
        }
    }

    fn job_of(id: u64, places: &[u64], done: &[u64]) -> JobRecord {
        JobRecord {
            state: JobState::Running,
            done_places: done.to_vec(),
            ..JobRecord::queued(id, JobKind::Retrain, places.to_vec(), None)
        }
    }

    fn sorted(mut ids: Vec<u64>) -> Vec<u64> {
        ids.sort_unstable();
        ids
    }

    #[test]
    fn job_progress_rows_merge_into_the_record_and_compact() -> Result<(), StoreError> {
        let store = SledStore::temporary()?;
        let places: Vec<u64> = (0..4)
            .map(|i| store.create_place(&format!("p{i}"), &[]).map(|p| p.id))
            .collect::<Result<_, _>>()?;
        let scene = store.add_scene(scene(places[3], "a", 1))?;
        let generation = store.dirty_generation(places[3])?;
        let job = store.new_job_id()?;
        store.put_job(&job_of(job, &places, &places[..1]))?;
        store.record_job_place(job, places[1], None)?;
        store.record_job_place(job, places[2], Some("boom"))?;
        store.put_model_in_job(job, &model_of(places[3], scene.id), generation)?;
        // The model write of a job clears the dirty mark like `put_model`.
        assert_eq!(store.dirty_generation(places[3])?, None);
        // A second row for a place already in the record does not count it twice.
        store.record_job_place(job, places[0], None)?;

        let merged = store
            .get_job(job)?
            .ok_or(StoreError::Invalid("job lost".into()))?;
        assert_eq!(sorted(merged.done_places.clone()), places);
        assert_eq!(
            merged.failures,
            vec![PlaceFailure {
                place: places[2],
                error: "boom".into()
            }]
        );
        assert_eq!(store.jobs()?, vec![merged.clone()]);
        assert_eq!(store.list_jobs(None, 10)?.0, vec![merged.clone()]);
        assert_eq!(store.job_states()?, vec![(job, JobState::Running)]);

        // A record written from an older copy (e.g. a cancel) keeps the rows' progress.
        store.put_job(&job_of(job, &places, &[]))?;
        let rewritten = store.get_job(job)?.map(|j| sorted(j.done_places));
        assert_eq!(rewritten, Some(places.clone()));

        let mut finished = merged.clone();
        finished.state = JobState::Failed;
        let compacted = store.compact_job(&finished)?;
        assert!(store.job_progress(job)?.is_empty());
        assert_eq!(sorted(compacted.done_places.clone()), places);
        assert_eq!(compacted.failures.len(), 1);
        assert_eq!(store.get_job(job)?, Some(compacted));
        Ok(())
    }

    #[test]
    fn model_of_a_deleted_place_writes_no_progress_row() -> Result<(), StoreError> {
        let store = SledStore::temporary()?;
        let place = store.create_place("gone", &[])?.id;
        let scene = store.add_scene(scene(place, "a", 1))?;
        assert!(store.delete_place(place)?);
        let job = store.new_job_id()?;
        let written = store.put_model_in_job(job, &model_of(place, scene.id), None);
        assert!(matches!(written, Err(StoreError::NotFound { .. })));
        // The transaction aborted as a whole: neither the model nor the progress row exists.
        assert!(store.job_progress(job)?.is_empty());
        assert!(store.get_model(place)?.is_none());
        Ok(())
    }

    #[test]
    fn progress_rows_survive_reopening_after_a_flush() -> Result<(), StoreError> {
        let dir = tempfile::tempdir().map_err(|e| StoreError::Invalid(e.to_string()))?;
        let (job, place) = {
            let store = SledStore::open(dir.path())?;
            let place = store.create_place("p", &[])?.id;
            let scene = store.add_scene(scene(place, "a", 1))?;
            let job = store.new_job_id()?;
            store.put_job(&job_of(job, &[place], &[]))?;
            store.put_model_in_job(job, &model_of(place, scene.id), None)?;
            store.flush()?;
            (job, place)
        };
        let store = SledStore::open(dir.path())?;
        assert_eq!(
            store.get_job(job)?.map(|j| j.done_places),
            Some(vec![place])
        );
        assert!(store.get_model(place)?.is_some());
        Ok(())
    }

    #[test]
    fn key_cache_follows_create_and_revoke_at_once() -> Result<(), StoreError> {
        let dir = tempfile::tempdir().map_err(|e| StoreError::Invalid(e.to_string()))?;
        let (key, hash) = {
            let store = SledStore::open(dir.path())?;
            assert!(store.cached_keys().is_empty());
            let (key, record) = store.create_key(Role::Query, "q")?;
            let hash = sha256(key.as_bytes());
            let cached = store.cached_keys();
            assert_eq!(cached.len(), 1);
            assert_eq!(cached[0], (hash, record.clone()));
            assert!(store.revoke_key(record.id)?);
            // The snapshot taken before the revoke is unchanged; a new one sees it.
            assert!(!cached[0].1.revoked);
            assert!(store.cached_keys()[0].1.revoked);
            store.create_key(Role::Admin, "a")?;
            (key, hash)
        };
        // Reopening loads the stored keys into the cache.
        let store = SledStore::open(dir.path())?;
        let cached = store.cached_keys();
        assert_eq!(cached.len(), 2);
        let revoked = cached
            .iter()
            .find(|(h, _)| *h == hash)
            .map(|(_, r)| r.revoked);
        assert_eq!(revoked, Some(true));
        assert!(cached.iter().all(|(h, _)| h != key.as_bytes()));
        Ok(())
    }

    #[test]
    fn version_two_database_migrates_to_three_keeping_job_progress() -> Result<(), StoreError> {
        let dir = tempfile::tempdir().map_err(|e| StoreError::Invalid(e.to_string()))?;
        {
            let db = sled::Config::new().path(dir.path()).open()?;
            assert_eq!(
                migrate::migrate_to(&db, &SegmentLog::open(&segment_dir(dir.path()))?, 2)?,
                vec![1, 2]
            );
            assert!(!db
                .tree_names()
                .iter()
                .any(|n| n.as_ref() == b"job_progress"));
            // A job interrupted under version 2: its progress lives in the record only.
            db.open_tree("jobs")?
                .insert(be_u64(5), to_json(&job_of(5, &[1, 2, 3], &[1, 2]))?)?;
            db.flush()?;
        }
        let store = SledStore::open(dir.path())?;
        assert_eq!(store.schema_version()?, migrate::LATEST_VERSION);
        store.record_job_place(5, 3, None)?;
        assert_eq!(
            store.get_job(5)?.map(|j| sorted(j.done_places)),
            Some(vec![1, 2, 3])
        );
        Ok(())
    }

    #[test]
    fn version_four_scenes_are_recorded_as_described_without_prenormalisation(
    ) -> Result<(), StoreError> {
        let with_scenes = tempfile::tempdir().map_err(|e| StoreError::Invalid(e.to_string()))?;
        let empty = tempfile::tempdir().map_err(|e| StoreError::Invalid(e.to_string()))?;
        for (dir, scene) in [(&with_scenes, true), (&empty, false)] {
            let db = sled::Config::new().path(dir.path()).open()?;
            assert_eq!(
                migrate::migrate_to(&db, &SegmentLog::open(&segment_dir(dir.path()))?, 4)?,
                vec![1, 2, 3, 4]
            );
            if scene {
                db.open_tree("scenes")?
                    .insert(pair_key(7, 8), b"{}".as_slice())?;
            }
            db.flush()?;
        }
        let store = SledStore::open(with_scenes.path())?;
        assert_eq!(store.schema_version()?, migrate::LATEST_VERSION);
        assert_eq!(
            store.meta_json::<String>(migrate::PRENORMALISE_KEY)?,
            Some("none".to_string())
        );
        let store = SledStore::open(empty.path())?;
        assert_eq!(store.schema_version()?, migrate::LATEST_VERSION);
        assert_eq!(store.meta_json::<String>(migrate::PRENORMALISE_KEY)?, None);
        Ok(())
    }

    #[test]
    fn version_three_annotation_payloads_become_objects() -> Result<(), StoreError> {
        let dir = tempfile::tempdir().map_err(|e| StoreError::Invalid(e.to_string()))?;
        let payloads = [
            serde_json::Value::Null,
            serde_json::json!(5),
            serde_json::json!({"valve": 3}),
        ];
        {
            let db = sled::Config::new().path(dir.path()).open()?;
            assert_eq!(
                migrate::migrate_to(&db, &SegmentLog::open(&segment_dir(dir.path()))?, 3)?,
                vec![1, 2, 3]
            );
            let annotations = db.open_tree("annotations")?;
            for (i, payload) in payloads.iter().enumerate() {
                let record = AnnotationRecord {
                    id: i as u64 + 10,
                    place: 7,
                    text: "t".into(),
                    payload: payload.clone(),
                    region: None,
                    created_at_ms: 0,
                };
                annotations.insert(pair_key(7, record.id), to_json(&record)?)?;
            }
            db.flush()?;
        }
        let store = SledStore::open(dir.path())?;
        assert_eq!(store.schema_version()?, migrate::LATEST_VERSION);
        let stored: Vec<serde_json::Value> = store
            .annotations_of(7)?
            .into_iter()
            .map(|a| a.payload)
            .collect();
        assert_eq!(
            stored,
            vec![
                serde_json::json!({}),
                serde_json::json!({"value": 5}),
                serde_json::json!({"valve": 3}),
            ]
        );
        Ok(())
    }

    #[test]
    fn version_one_database_migrates_to_two() -> Result<(), StoreError> {
        let dir = tempfile::tempdir().map_err(|e| StoreError::Invalid(e.to_string()))?;
        {
            let db = sled::Config::new().path(dir.path()).open()?;
            assert_eq!(
                migrate::migrate_to(&db, &SegmentLog::open(&segment_dir(dir.path()))?, 1)?,
                vec![1]
            );
            // A version-1 database: a place with a scene, no model, and no dirty tree yet.
            let place = PlaceRecord {
                id: 7,
                name: "old".into(),
                labels: vec![],
                created_at_ms: 0,
                updated_at_ms: 0,
                location: None,
            };
            db.open_tree("places")?
                .insert(be_u64(7), to_json(&place)?)?;
            db.open_tree("scenes")?
                .insert(pair_key(7, 8), b"{}".as_slice())?;
            db.flush()?;
            assert_eq!(migrate::schema_version(&db)?, 1);
        }
        let store = SledStore::open(dir.path())?;
        assert_eq!(store.schema_version()?, migrate::LATEST_VERSION);
        assert!(store.dirty_generation(7)?.is_some());
        Ok(())
    }

    #[test]
    fn version_nine_values_move_to_the_segment_files_even_after_an_interrupted_move(
    ) -> Result<(), StoreError> {
        let dir = tempfile::tempdir().map_err(|e| StoreError::Invalid(e.to_string()))?;
        let descriptors: Vec<Vec<f32>> = (0..5).map(|i| vec![i as f32, -0.5, 2.0]).collect();
        let raw: Vec<Vec<u8>> = (0..3u8).map(|i| vec![i; 40]).collect();
        let record = SceneRecord {
            id: 8,
            place: 7,
            condition: "old".into(),
            captured_at: None,
            landmarks: vec![],
            frames: 5,
            frame_sizes: vec![],
            blobs: raw.iter().map(|b| hex::encode(sha256(b))).collect(),
            label_maps: vec![],
            projection: Projection::Perspective,
            depth_maps: vec![],
            location: None,
            descriptor_len: 3,
            created_at_ms: 0,
        };
        {
            let db = sled::Config::new().path(dir.path()).open()?;
            let segments = SegmentLog::open(&segment_dir(dir.path()))?;
            assert_eq!(migrate::migrate_to(&db, &segments, 9)?.len(), 9);
            db.open_tree("scenes")?
                .insert(pair_key(7, 8), to_json(&record)?)?;
            let frames = db.open_tree("frames")?;
            for (i, d) in (0u32..).zip(&descriptors) {
                frames.insert(frame_key(8, i), encode_descriptor(d))?;
            }
            let blobs = db.open_tree("blobs")?;
            for b in &raw {
                blobs.insert(sha256(b), b.as_slice())?;
            }
            // An earlier attempt that died part-way: frame 0 moved with its location recorded,
            // and a batch appended whose locations never reached sled.
            let moved = segments.append(&[&encode_descriptor(&descriptors[0])])?;
            db.open_tree(migrate::FRAME_LOCATIONS)?
                .insert(frame_key(8, 0), &moved[0].to_bytes())?;
            segments.append(&[b"a lost batch".as_slice()])?;
            db.flush()?;
        }
        let store = SledStore::open(dir.path())?;
        assert_eq!(store.schema_version()?, migrate::LATEST_VERSION);
        assert_eq!(store.scene_descriptors(&record)?, descriptors);
        for b in &raw {
            assert_eq!(store.blob(&sha256(b))?.as_ref(), Some(b));
        }
        let stats = store.stats()?;
        assert_eq!((stats.frames, stats.blobs), (5, 3));
        assert!(!store
            .db
            .tree_names()
            .iter()
            .any(|n| n.as_ref() == b"frames" || n.as_ref() == b"blobs"));
        drop(store);
        // Reopening (nothing left to migrate) reads the same.
        let store = SledStore::open(dir.path())?;
        assert_eq!(store.scene_descriptors(&record)?, descriptors);
        Ok(())
    }

    #[test]
    fn scene_bytes_survive_reopening_and_shared_blobs_are_stored_once() -> Result<(), StoreError> {
        let dir = tempfile::tempdir().map_err(|e| StoreError::Invalid(e.to_string()))?;
        let frame = b"same jpeg bytes".to_vec();
        let (first, second) = {
            let store = SledStore::open(dir.path())?;
            let place = store.create_place("p", &[])?;
            let mut new = scene(place.id, "day", 2);
            new.raw_frames = vec![frame.clone(), frame.clone()];
            let first = store.add_scene(new)?;
            let on_disk = store.segments.bytes_on_disk()?;
            let mut again = scene(place.id, "night", 2);
            again.raw_frames = vec![frame.clone(), frame.clone()];
            let second = store.add_scene(again)?;
            // The second scene adds its two descriptors, not the frame again.
            assert_eq!(
                store.segments.bytes_on_disk()? - on_disk,
                2 * 3 * std::mem::size_of::<f32>() as u64
            );
            (first, second)
        };
        let store = SledStore::open(dir.path())?;
        assert_eq!(store.stats()?.blobs, 1);
        for record in [&first, &second] {
            assert_eq!(
                store.scene_descriptors(record)?,
                scene(record.place, "", 2).descriptors
            );
            assert_eq!(
                store.blob(&parse_hash(&record.blobs[1]).expect("a stored hash"))?,
                Some(frame.clone())
            );
        }
        Ok(())
    }

    /// A store whose segments hold 2 KiB, so that a few values fill several.
    fn open_with_small_segments(dir: &Path) -> Result<SledStore, StoreError> {
        let db = sled::Config::new().path(dir).open()?;
        SledStore::from_db(
            db,
            SegmentLog::open_with_segment_bytes(&segment_dir(dir), 2048)?,
            None,
        )
    }

    #[test]
    fn compaction_gives_back_deleted_scenes_while_uploads_go_on() -> Result<(), StoreError> {
        let dir = tempfile::tempdir().map_err(|e| StoreError::Invalid(e.to_string()))?;
        let open = open_with_small_segments;
        let store = open(dir.path())?;
        let keep = store.create_place("keep", &[])?.id;
        let gone = store.create_place("gone", &[])?.id;
        // Every scene shares the raw frame "raw" (see `scene`) and has a label map of its own.
        let with_map = |place: u64, i: usize| {
            let mut new = scene(place, "c", 1);
            new.label_maps = vec![vec![i as u8; 500]];
            new
        };
        let mut kept = Vec::new();
        for i in 0..12 {
            kept.push((store.add_scene(with_map(keep, 2 * i))?, 2 * i));
            store.add_scene(with_map(gone, 2 * i + 1))?;
        }
        store.delete_place(gone)?;
        let before = store.segments.bytes_on_disk()?;
        let (report, uploaded) = std::thread::scope(|s| {
            let uploader = s.spawn(|| {
                (100..120)
                    .map(|i| Ok((store.add_scene(with_map(keep, i))?, i)))
                    .collect::<Result<Vec<_>, StoreError>>()
            });
            let report = store.compact_segments(0.7);
            (report, uploader.join())
        });
        let report = report?;
        kept.extend(uploaded.map_err(|_| StoreError::Poisoned)??);
        assert_eq!(report.blobs_dropped, 12, "{report:?}");
        assert!(report.segments_retired >= 2, "{report:?}");
        assert!(report.bytes_freed > report.bytes_moved, "{report:?}");
        let check = |store: &SledStore| -> Result<(), StoreError> {
            for (record, i) in &kept {
                assert_eq!(
                    store.scene_descriptors(record)?,
                    scene(keep, "", 1).descriptors
                );
                assert_eq!(blob_hex(store, &record.blobs[0])?, Some(b"raw".to_vec()));
                assert_eq!(
                    blob_hex(store, &record.label_maps[0])?,
                    Some(vec![*i as u8; 500])
                );
            }
            Ok(())
        };
        check(&store)?;
        // Every byte is accounted for: the 20 uploads (a 3-float descriptor and a 500-byte map
        // each), the copies, and what was given back.
        let uploaded = 20 * (3 * 4 + 500);
        assert_eq!(
            store.segments.bytes_on_disk()?,
            before + uploaded + report.bytes_moved - report.bytes_freed,
            "{report:?}"
        );
        assert_eq!(store.stats()?.blobs, 1 + kept.len());
        drop(store);
        let store = open(dir.path())?;
        check(&store)?;
        // Nothing is dead any more: a compaction that only takes empty segments moves nothing.
        let again = store.compact_segments(0.0)?;
        assert_eq!((again.blobs_dropped, again.bytes_moved), (0, 0));
        Ok(())
    }

    #[test]
    fn local_features_survive_compaction_and_reopening_and_go_with_their_place(
    ) -> Result<(), StoreError> {
        let dir = tempfile::tempdir().map_err(|e| StoreError::Invalid(e.to_string()))?;
        let open = open_with_small_segments;
        let store = open(dir.path())?;
        let keep = store.create_place("keep", &[])?.id;
        let gone = store.create_place("gone", &[])?.id;
        let features = |i: u64| vec![i as u8; 300];
        for i in 0..8 {
            store.put_local_features(&[((keep, i), features(i)), ((gone, i), features(i + 50))])?;
        }
        // Written anew: the new bytes replace the old.
        store.put_local_features(&[((keep, 3), features(99))])?;
        assert!(store.has_local_features(keep, 3)? && !store.has_local_features(keep, 8)?);
        assert_eq!(store.local_features(keep, 3)?, Some(features(99)));
        assert_eq!(store.local_features(keep, 8)?, None);
        store.delete_place(gone)?;
        assert_eq!(store.local_features(gone, 0)?, None);
        let stats = store.stats()?;
        assert_eq!(
            (stats.local_feature_templates, stats.local_feature_bytes),
            (8, 8 * 300)
        );
        let report = store.compact_segments(0.7)?;
        assert!(report.segments_retired >= 1, "{report:?}");
        let check = |store: &SledStore| -> Result<(), StoreError> {
            for i in 0..8 {
                let expected = if i == 3 { features(99) } else { features(i) };
                assert_eq!(
                    store.local_features(keep, i)?,
                    Some(expected),
                    "template {i}"
                );
            }
            Ok(())
        };
        check(&store)?;
        drop(store);
        check(&open(dir.path())?)
    }

    #[test]
    fn newer_schema_is_refused() -> Result<(), StoreError> {
        let dir = tempfile::tempdir().map_err(|e| StoreError::Invalid(e.to_string()))?;
        {
            let db = sled::Config::new().path(dir.path()).open()?;
            db.open_tree("meta")?
                .insert(migrate::SCHEMA_VERSION_KEY, &99u32.to_be_bytes())?;
            db.flush()?;
        }
        match SledStore::open(dir.path()) {
            Err(e @ StoreError::SchemaTooNew { found: 99, .. }) => {
                assert!(e.to_string().contains("refusing"));
                Ok(())
            }
            Err(e) => Err(e),
            Ok(_) => Err(StoreError::Invalid("a newer schema was accepted".into())),
        }
    }
}
