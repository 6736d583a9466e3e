//! Schema migrations, applied in order at open. Each one is described in `migrations/NNNN_*.md`.
//!
//! The schema version lives in the `meta` tree under `schema_version` (u32 big-endian). Migrations are
//! idempotent: the version is bumped (and flushed) only after a migration's writes are flushed, so a crash
//! in the middle re-runs that migration at the next open.

use super::segments::SegmentLog;
use super::{be_u64, StoreError};

/// The newest schema version this binary understands.
pub const LATEST_VERSION: u32 = 10;

/// The tree of frame descriptor locations (from version 10; before, `frames` held the bytes).
pub const FRAME_LOCATIONS: &str = "frame_locations";
/// The tree of raw frame locations (from version 10; before, `blobs` held the bytes).
pub const BLOB_LOCATIONS: &str = "blob_locations";

/// Key of the schema version in the `meta` tree.
pub const SCHEMA_VERSION_KEY: &[u8] = b"schema_version";

/// One numbered migration.
pub struct Migration {
    pub version: u32,
    pub name: &'static str,
    apply: fn(&sled::Db, &SegmentLog) -> Result<(), StoreError>,
}

/// All migrations, in order; `MIGRATIONS[i].version == i + 1`.
pub const MIGRATIONS: &[Migration] = &[
    Migration {
        version: 1,
        name: "0001_initial",
        apply: initial,
    },
    Migration {
        version: 2,
        name: "0002_dirty_tree",
        apply: dirty_tree,
    },
    Migration {
        version: 3,
        name: "0003_job_progress",
        apply: job_progress_tree,
    },
    Migration {
        version: 4,
        name: "0004_annotation_payload_object",
        apply: annotation_payload_object,
    },
    Migration {
        version: 5,
        name: "0005_descriptor_prenormalise",
        apply: descriptor_prenormalise,
    },
    Migration {
        version: 6,
        name: "0006_scene_label_maps",
        apply: scene_label_maps,
    },
    Migration {
        version: 7,
        name: "0007_rerank_models",
        apply: rerank_models,
    },
    Migration {
        version: 8,
        name: "0008_scene_projection_depth",
        apply: scene_projection_depth,
    },
    Migration {
        version: 9,
        name: "0009_panorama_views",
        apply: panorama_views,
    },
    Migration {
        version: 10,
        name: "0010_segment_files",
        apply: segment_files,
    },
];

/// Values moved per sled batch by [`segment_files`]: bounds what one batch holds in memory.
const MOVE_BATCH_BYTES: usize = 64 << 20;

/// 0010: descriptors and raw frames move out of sled into the segment files (see
/// `store::segments` for why), and sled keeps a location per value in `frame_locations` and
/// `blob_locations`. Values are copied in batches: appended and synced, then their locations
/// written. A crash part-way leaves the old trees whole, so the migration re-runs and copies
/// what has no location yet (bytes of a batch whose locations were lost are wasted, not wrong).
/// The old trees are dropped once every value has a flushed location.
fn segment_files(db: &sled::Db, segments: &SegmentLog) -> Result<(), StoreError> {
    for (old, new) in [("frames", FRAME_LOCATIONS), ("blobs", BLOB_LOCATIONS)] {
        let old_tree = db.open_tree(old)?;
        let new_tree = db.open_tree(new)?;
        let unmoved = old_tree
            .iter()
            .map(|entry| -> Result<Option<_>, StoreError> {
                let (key, value) = entry?;
                Ok((!new_tree.contains_key(&key)?).then_some((key, value)))
            })
            .filter_map(Result::transpose);
        let mut moved = 0usize;
        segments.append_in_batches(unmoved, MOVE_BATCH_BYTES, |located| {
            moved += located.len();
            let mut batch = sled::Batch::default();
            for (key, location) in located {
                batch.insert(key, location.to_bytes().as_slice());
            }
            Ok(new_tree.apply_batch(batch)?)
        })?;
        db.flush()?;
        tracing::info!(tree = old, moved, "values moved to the segment files");
    }
    db.flush()?;
    db.drop_tree("frames")?;
    db.drop_tree("blobs")?;
    Ok(())
}

/// 0009: the `panoramas` tree holds the view-by-view descriptor of every panorama scene uploaded
/// from now on. The tree is created empty; panorama scenes stored at version 8 have none and are
/// described from their kept raw frame when the engine loads (see `jobs::panorama`). The bump
/// keeps a version-8 binary, which would leave a new scene's views behind when it deletes the
/// place, from opening the database.
fn panorama_views(db: &sled::Db, _segments: &SegmentLog) -> Result<(), StoreError> {
    db.open_tree("panoramas")?;
    Ok(())
}

/// 0008: scenes may say how their frames project (`projection`, absent = perspective) and
/// reference depth maps (`depth_maps`, sha256 per frame, in the `blobs` tree). Older records read
/// as perspective scenes without depth, so nothing is rewritten; the bump keeps a version-7
/// binary, which would drop both fields when it rewrites a record, from opening the database.
fn scene_projection_depth(_db: &sled::Db, _segments: &SegmentLog) -> Result<(), StoreError> {
    Ok(())
}

/// 0007: the `rerank` tree holds the second stage's models, and job records may carry the
/// progress of their re-rank phase (`rerank`). The tree is created empty; job records without
/// the field read as having none, so nothing is rewritten. The bump keeps a version-6 binary,
/// which would drop the field, from opening the database.
fn rerank_models(db: &sled::Db, _segments: &SegmentLog) -> Result<(), StoreError> {
    db.open_tree("rerank")?;
    Ok(())
}

/// 0006: scenes may reference label maps (`label_maps`, sha256 per frame, in the `blobs` tree).
/// Older scene records have none and parse as such, so nothing is rewritten; the version bump keeps a
/// version-5 binary, which would drop the field when it rewrites a record, from opening the database.
fn scene_label_maps(_db: &sled::Db, _segments: &SegmentLog) -> Result<(), StoreError> {
    Ok(())
}

/// Key of the `meta` value that records how this database's frames are pre-normalised before they
/// are described (JSON: `"none"` or `"clahe"`); queries must be described the same way.
pub const PRENORMALISE_KEY: &str = "descriptor_prenormalise";

/// The schema version recorded in `db` (0 for a new, empty database).
pub fn schema_version(db: &sled::Db) -> Result<u32, StoreError> {
    let meta = db.open_tree("meta")?;
    match meta.get(SCHEMA_VERSION_KEY)? {
        None => Ok(0),
        Some(bytes) => {
            let raw: [u8; 4] = bytes.as_ref().try_into().map_err(|_| {
                StoreError::Corrupt("meta/schema_version is not 4 bytes".to_string())
            })?;
            Ok(u32::from_be_bytes(raw))
        }
    }
}

/// Applies every migration above the current version up to `target` (at most [`LATEST_VERSION`]).
/// Returns the versions applied. Refuses a database newer than this binary.
pub fn migrate_to(
    db: &sled::Db,
    segments: &SegmentLog,
    target: u32,
) -> Result<Vec<u32>, StoreError> {
    let found = schema_version(db)?;
    if found > LATEST_VERSION {
        return Err(StoreError::SchemaTooNew {
            found,
            supported: LATEST_VERSION,
        });
    }
    let target = target.min(LATEST_VERSION);
    let meta = db.open_tree("meta")?;
    let mut applied = Vec::new();
    for migration in MIGRATIONS
        .iter()
        .filter(|m| m.version > found && m.version <= target)
    {
        tracing::info!(
            version = migration.version,
            name = migration.name,
            "applying migration"
        );
        (migration.apply)(db, segments)?;
        db.flush()?;
        meta.insert(SCHEMA_VERSION_KEY, &migration.version.to_be_bytes())?;
        db.flush()?;
        applied.push(migration.version);
    }
    Ok(applied)
}

/// 0001: the trees of the first schema.
fn initial(db: &sled::Db, _segments: &SegmentLog) -> Result<(), StoreError> {
    for name in [
        "places",
        "annotations",
        "scenes",
        "frames",
        "blobs",
        "models",
        "jobs",
        "keys",
        "meta",
    ] {
        db.open_tree(name)?;
    }
    Ok(())
}

/// 0002: the `dirty` tree (places awaiting training). Places that already have scenes but no model are
/// marked dirty so that a database from version 1 gets trained after the upgrade.
fn dirty_tree(db: &sled::Db, _segments: &SegmentLog) -> Result<(), StoreError> {
    let dirty = db.open_tree("dirty")?;
    let scenes = db.open_tree("scenes")?;
    let models = db.open_tree("models")?;
    let places = db.open_tree("places")?;
    for entry in places.iter() {
        let (key, _) = entry?;
        let has_scene = scenes.scan_prefix(&key).next().transpose()?.is_some();
        if has_scene && !models.contains_key(&key)? {
            let generation = db.generate_id()?;
            dirty.insert(&key, &be_u64(generation))?;
        }
    }
    Ok(())
}

/// 0003: the `job_progress` tree (one row per finished place of a job, so recording progress costs O(1)
/// instead of rewriting the job record). Existing `done_places` lists in job records stay valid: readers
/// take the union of both, so there is nothing to convert.
fn job_progress_tree(db: &sled::Db, _segments: &SegmentLog) -> Result<(), StoreError> {
    db.open_tree("job_progress")?;
    Ok(())
}

/// 0004: every stored annotation payload becomes a JSON object (see [`super::payload_object`]), because
/// the API documents `payload` as an object and older versions stored `null` or any JSON value.
/// Scene records gain `frame_sizes`, which needs no rewrite: absent reads as empty.
fn annotation_payload_object(db: &sled::Db, _segments: &SegmentLog) -> Result<(), StoreError> {
    let annotations = db.open_tree("annotations")?;
    for entry in annotations.iter() {
        let (key, value) = entry?;
        let mut record: super::AnnotationRecord = serde_json::from_slice(&value)
            .map_err(|e| StoreError::Corrupt(format!("annotation record: {e}")))?;
        if record.payload.is_object() {
            continue;
        }
        record.payload = serde_json::Value::Object(super::payload_object(record.payload));
        let encoded = serde_json::to_vec(&record)
            .map_err(|e| StoreError::Corrupt(format!("annotation record: {e}")))?;
        annotations.insert(key, encoded)?;
    }
    Ok(())
}

/// 0005: a database that already holds scenes described them without pre-normalisation (it did not
/// exist before version 5), so that is recorded; the service then keeps describing this database's
/// frames that way whatever the `descriptor.prenormalise` setting says. An empty database records
/// nothing here: the service records its setting when it first opens it.
fn descriptor_prenormalise(db: &sled::Db, _segments: &SegmentLog) -> Result<(), StoreError> {
    let meta = db.open_tree("meta")?;
    let scenes = db.open_tree("scenes")?;
    if meta.contains_key(PRENORMALISE_KEY)? || scenes.first()?.is_none() {
        return Ok(());
    }
    meta.insert(PRENORMALISE_KEY, b"\"none\"".as_slice())?;
    Ok(())
}
