//! The PostgreSQL backend (`storage.backend = "postgres"`): every record, descriptor and raw frame
//! in one database that several placerec nodes can share. The schema is the SQL files under
//! `migrations/postgres/`, applied at open under an advisory lock.
//!
//! Durability is the sled backend's promise: every write commits before it returns, and
//! connections force `synchronous_commit = on`, so a commit is on the primary's disk (and on a
//! synchronous standby's, where the operator configured one) before placerec acknowledges it.
//! The `*_in_job` writes commit too, so [`PostgresStore::flush`] has nothing left to do.
//!
//! Blobs are shared by content. An upload takes a shared advisory lock, the blob sweep of
//! [`PostgresStore::compact_segments`] an exclusive one, so the sweep never drops a blob that an
//! upload committing meanwhile names, on any node.
//!
//! Frames live in `bytea` columns: simple to back up and replicate with the rest, but every byte
//! goes through PostgreSQL's WAL and buffers. A deployment with many millions of raw frames would
//! move them to object storage and keep only their hashes here.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Mutex;
use std::time::Duration;

use postgres::types::Json;
use postgres::{NoTls, Transaction};
use r2d2_postgres::{r2d2, PostgresConnectionManager};

use super::*;

type Pool = r2d2::Pool<PostgresConnectionManager<NoTls>>;
type Connection = r2d2::PooledConnection<PostgresConnectionManager<NoTls>>;

/// The schema migrations, in order: (version, SQL).
const MIGRATIONS: &[(i32, &str)] = &[
    (1, include_str!("../../migrations/postgres/0001_schema.sql")),
    (2, include_str!("../../migrations/postgres/0002_nodes.sql")),
];

/// The newest schema version this placerec knows.
pub const LATEST_VERSION: u32 = 2;

/// Advisory lock held while migrating ("placerec" in ASCII).
const MIGRATION_LOCK: i64 = 0x706c_6163_6572_6563;

/// Advisory lock between uploads (shared) and the sweep of unnamed blobs (exclusive).
const BLOB_LOCK: i64 = MIGRATION_LOCK + 1;

/// Advisory locks that [`PostgresStore::exclusive`] takes, by what they serialise between nodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ClusterLock {
    /// Deciding which dirty places a new job must train (so two nodes' debouncers queue one job).
    DirtyQueue,
}

impl ClusterLock {
    fn key(self) -> i64 {
        match self {
            ClusterLock::DirtyQueue => MIGRATION_LOCK + 3,
        }
    }
}

/// The first key of the two-key advisory locks on node names (a key space apart from the
/// one-key locks above).
const NAME_LOCK_CLASS: i32 = 0x706c_6163;

/// The channel the map-version triggers notify (see `migrations/postgres/0002_nodes.sql`).
const MAP_CHANNEL: &str = "placerec_map";

/// How often the keys are read again, so that a key created or revoked elsewhere (by
/// `placerec keys --postgres-url`, or in another process) takes effect within this bound plus
/// one round trip.
pub const KEY_REFRESH: Duration = Duration::from_millis(250);

/// Places read per round trip by [`PostgresStore::list_places_where`].
const PLACE_PAGE: i64 = 512;

/// How to reach PostgreSQL (from the `storage.postgres_*` settings).
#[derive(Clone, Debug, PartialEq)]
pub struct PostgresConfig {
    /// A libpq connection string, as a URL (`postgres://user:password@host:port/db`) or as
    /// `key=value` pairs (`host=127.0.0.1 port=5432 user=placerec dbname=placerec`).
    pub url: String,
    /// Connections this node keeps open at most.
    pub pool_size: u32,
    /// How long a connection attempt, or a wait for a free connection, may take.
    pub connect_timeout_ms: u64,
    /// This node's name in job leases and model rows (empty: `hostname:pid`). Two nodes on one
    /// database must not share one.
    pub node: String,
}

impl Default for PostgresConfig {
    fn default() -> Self {
        PostgresConfig {
            url: String::new(),
            pool_size: 8,
            connect_timeout_ms: 5_000,
            node: String::new(),
        }
    }
}

/// The PostgreSQL database.
pub struct PostgresStore {
    /// `None` only while dropping (see the `Drop` impl).
    pool: Option<Pool>,
    connection: postgres::Config,
    keys: Arc<SharedKeys>,
    /// Stops the thread that rereads the keys, when dropped.
    stop_key_refresh: Option<mpsc::Sender<()>>,
    key_refresh: Option<std::thread::JoinHandle<()>>,
    /// This node's name (see [`PostgresConfig::node`]).
    node: String,
    /// The connection holding this node's name lock (see [`PostgresStore::claim_name`]).
    /// (A client is `Send` but not `Sync`: the mutex makes the store shareable.)
    name_lock: Mutex<Option<postgres::Client>>,
}

/// The keys in memory, shared with the thread that rereads them.
struct SharedKeys {
    cache: KeyCache,
    /// Serialises key writes with the reloads of the cache (so an older read never replaces a
    /// newer one).
    lock: Mutex<()>,
    /// Whether the last reread reached the database (the node's view of it, for `/readyz`).
    reachable: AtomicBool,
}

impl Default for SharedKeys {
    fn default() -> Self {
        SharedKeys {
            cache: KeyCache::default(),
            lock: Mutex::new(()),
            reachable: AtomicBool::new(true),
        }
    }
}

impl SharedKeys {
    fn reload(&self, pool: &Pool) -> Result<(), StoreError> {
        let _guard = self.lock.lock().map_err(|_| StoreError::Poisoned)?;
        self.reload_locked(pool)
    }

    /// Reads every key into the cache; the caller holds `lock`.
    fn reload_locked(&self, pool: &Pool) -> Result<(), StoreError> {
        self.cache.set(read_keys(pool)?);
        Ok(())
    }
}

fn read_keys(pool: &Pool) -> Result<KeyList, StoreError> {
    let rows = pool
        .get()
        .map_err(unavailable)?
        .query("SELECT hash, record FROM api_keys ORDER BY hash", &[])?;
    rows.iter()
        .map(|row| {
            let hash: &[u8] = row.try_get(0)?;
            let hash: [u8; 32] = hash
                .try_into()
                .map_err(|_| StoreError::Corrupt("key hash is not 32 bytes".into()))?;
            Ok((hash, row.try_get::<_, Json<KeyRecord>>(1)?.0))
        })
        .collect()
}

/// Rereads the keys every [`KEY_REFRESH`] until `stop` is dropped. While PostgreSQL is away the
/// last keys read stay in force (so queries keep being authorised), and that is logged once.
fn refresh_keys(pool: Pool, keys: Arc<SharedKeys>, stop: mpsc::Receiver<()>) {
    let mut failing = false;
    while let Err(mpsc::RecvTimeoutError::Timeout) = stop.recv_timeout(KEY_REFRESH) {
        let reloaded = keys.reload(&pool);
        keys.reachable.store(
            !matches!(reloaded, Err(StoreError::Unavailable(_))),
            Ordering::Relaxed,
        );
        match reloaded {
            Ok(()) if failing => {
                tracing::info!("the API keys are read from PostgreSQL again");
                failing = false;
            }
            Ok(()) => {}
            Err(e) if !failing => {
                tracing::warn!(error = %e, "cannot reread the API keys; the last ones read stay in force");
                failing = true;
            }
            Err(_) => {}
        }
    }
}

/// A value as JSON, for the generic writers whose values need not be `Debug + Sync`.
fn to_value<T: serde::Serialize>(value: &T) -> Result<serde_json::Value, StoreError> {
    serde_json::to_value(value).map_err(|e| StoreError::Corrupt(format!("encode: {e}")))
}

fn unavailable(e: r2d2::Error) -> StoreError {
    StoreError::Unavailable(e.to_string())
}

/// An id as PostgreSQL stores it.
fn db_id(id: u64) -> Result<i64, StoreError> {
    i64::try_from(id).map_err(|_| StoreError::Invalid(format!("id {id} is out of range")))
}

/// A cursor as PostgreSQL compares it: past the largest id, every id is below it.
fn db_cursor(id: u64) -> i64 {
    i64::try_from(id).unwrap_or(i64::MAX)
}

fn stored_id(id: i64) -> Result<u64, StoreError> {
    u64::try_from(id).map_err(|_| StoreError::Corrupt(format!("negative id {id}")))
}

fn count(value: i64) -> usize {
    usize::try_from(value).unwrap_or(0)
}

/// Fails with `NotFound` unless `place` exists, and keeps it from being deleted until the
/// transaction ends.
fn hold_place(tx: &mut Transaction<'_>, place: u64) -> Result<(), StoreError> {
    let found = tx.query_opt(
        "SELECT 1 FROM places WHERE id = $1 FOR KEY SHARE",
        &[&db_id(place)?],
    )?;
    match found {
        Some(_) => Ok(()),
        None => Err(StoreError::NotFound {
            what: "place",
            id: place,
        }),
    }
}

fn next_id_in(client: &mut impl postgres::GenericClient) -> Result<u64, StoreError> {
    let row = client.query_one("SELECT nextval('placerec_ids')", &[])?;
    stored_id(row.try_get(0)?)
}

fn schema_version_in(client: &mut impl postgres::GenericClient) -> Result<u32, StoreError> {
    let row = client.query_one("SELECT COALESCE(MAX(version), 0) FROM placerec_schema", &[])?;
    let version: i32 = row.try_get(0)?;
    u32::try_from(version).map_err(|_| StoreError::Corrupt(format!("schema version {version}")))
}

/// Applies every migration newer than the database's version (the caller holds the lock).
fn apply_migrations(conn: &mut Connection) -> Result<(), StoreError> {
    conn.batch_execute(
        "CREATE TABLE IF NOT EXISTS placerec_schema (
             version INTEGER PRIMARY KEY,
             applied_at TIMESTAMPTZ NOT NULL DEFAULT now()
         )",
    )?;
    let current = schema_version_in(&mut **conn)?;
    if current > LATEST_VERSION {
        return Err(StoreError::SchemaTooNew {
            found: current,
            supported: LATEST_VERSION,
        });
    }
    for &(version, sql) in MIGRATIONS {
        if u32::try_from(version).is_ok_and(|v| v > current) {
            let mut tx = conn.transaction()?;
            tx.batch_execute(sql)?;
            tx.execute(
                "INSERT INTO placerec_schema (version) VALUES ($1)",
                &[&version],
            )?;
            tx.commit()?;
            tracing::info!(version, "applied PostgreSQL schema migration");
        }
    }
    Ok(())
}

impl PostgresStore {
    /// Connects, then migrates the schema under an advisory lock (two nodes starting together
    /// apply each migration once); refuses a schema newer than this placerec knows.
    pub fn open(config: &PostgresConfig) -> Result<Self, StoreError> {
        let mut pg: postgres::Config = config.url.parse().map_err(|e| {
            StoreError::Invalid(format!(
                "storage.postgres_url is not a connection string: {e}"
            ))
        })?;
        let timeout = Duration::from_millis(config.connect_timeout_ms.max(1));
        pg.application_name("placerec")
            .connect_timeout(timeout)
            .options("-c synchronous_commit=on");
        let pool = r2d2::Pool::builder()
            .max_size(config.pool_size.max(1))
            .min_idle(Some(1))
            .connection_timeout(timeout)
            .build(PostgresConnectionManager::new(pg.clone(), NoTls))
            .map_err(unavailable)?;
        let keys = Arc::new(SharedKeys::default());
        let mut store = PostgresStore {
            pool: Some(pool.clone()),
            connection: pg,
            keys: Arc::clone(&keys),
            stop_key_refresh: None,
            key_refresh: None,
            node: node_name(&config.node),
            name_lock: Mutex::new(None),
        };
        store.migrate()?;
        store.claim_name()?;
        store.reload_key_cache()?;
        let (stop, stopped) = mpsc::channel();
        let refresh = std::thread::Builder::new()
            .name("placerec-key-refresh".into())
            .spawn(move || refresh_keys(pool, keys, stopped))
            .map_err(|e| StoreError::Io(format!("cannot start the key refresh thread: {e}")))?;
        store.stop_key_refresh = Some(stop);
        store.key_refresh = Some(refresh);
        Ok(store)
    }

    /// Holds a session advisory lock on this node's name for the store's life, so that a
    /// second node started under the same name is refused: a node skips the model rows written
    /// under its own name, so two nodes sharing one would silently miss each other's models.
    fn claim_name(&mut self) -> Result<(), StoreError> {
        let mut client = self.connection.connect(NoTls)?;
        let claimed: bool = client
            .query_one(
                "SELECT pg_try_advisory_lock($1, hashtext($2))",
                &[&NAME_LOCK_CLASS, &self.node],
            )?
            .try_get(0)?;
        if !claimed {
            return Err(StoreError::Invalid(format!(
                "another placerec node named {:?} is connected to this database; give each node \
                 its own storage.node_id (or leave it unset: hostname:pid is unique)",
                self.node
            )));
        }
        *self.name_lock.get_mut().map_err(|_| StoreError::Poisoned)? = Some(client);
        Ok(())
    }

    fn conn(&self) -> Result<Connection, StoreError> {
        match &self.pool {
            Some(pool) => pool.get().map_err(unavailable),
            None => Err(StoreError::Unavailable("the store is closing".into())),
        }
    }

    fn migrate(&self) -> Result<(), StoreError> {
        let mut conn = self.conn()?;
        conn.execute("SELECT pg_advisory_lock($1)", &[&MIGRATION_LOCK])?;
        let applied = apply_migrations(&mut conn);
        let unlocked = conn.execute("SELECT pg_advisory_unlock($1)", &[&MIGRATION_LOCK]);
        applied?;
        unlocked?;
        Ok(())
    }

    fn next_id(&self) -> Result<u64, StoreError> {
        next_id_in(&mut *self.conn()?)
    }

    /// The schema version of the database.
    pub fn schema_version(&self) -> Result<u32, StoreError> {
        schema_version_in(&mut *self.conn()?)
    }

    /// Nothing to do: every write committed before it returned.
    pub fn flush(&self) -> Result<(), StoreError> {
        Ok(())
    }

    // ---- places -------------------------------------------------------------------------------

    pub fn create_place(&self, name: &str, labels: &[String]) -> Result<PlaceRecord, StoreError> {
        let mut conn = self.conn()?;
        let now = now_ms();
        let record = PlaceRecord {
            id: next_id_in(&mut *conn)?,
            name: name.to_string(),
            labels: labels.to_vec(),
            created_at_ms: now,
            updated_at_ms: now,
            location: None,
        };
        conn.execute(
            "INSERT INTO places (id, record) VALUES ($1, $2)",
            &[&db_id(record.id)?, &Json(&record)],
        )?;
        Ok(record)
    }

    pub fn get_place(&self, id: u64) -> Result<Option<PlaceRecord>, StoreError> {
        let row = self
            .conn()?
            .query_opt("SELECT record FROM places WHERE id = $1", &[&db_id(id)?])?;
        Ok(match row {
            Some(row) => Some(row.try_get::<_, Json<PlaceRecord>>(0)?.0),
            None => None,
        })
    }

    pub fn list_places_where(
        &self,
        after: Option<u64>,
        limit: usize,
        keep: impl Fn(&PlaceRecord) -> bool,
    ) -> Result<(Vec<PlaceRecord>, Option<u64>), StoreError> {
        let mut conn = self.conn()?;
        let mut from = after.map_or(0, db_cursor);
        let mut out = Vec::new();
        let mut more = false;
        'pages: loop {
            let rows = conn.query(
                "SELECT id, record FROM places WHERE id > $1 ORDER BY id LIMIT $2",
                &[&from, &PLACE_PAGE],
            )?;
            for row in &rows {
                from = row.try_get(0)?;
                let record = row.try_get::<_, Json<PlaceRecord>>(1)?.0;
                if !keep(&record) {
                    continue;
                }
                if out.len() == limit {
                    more = true;
                    break 'pages;
                }
                out.push(record);
            }
            if rows.len() < PLACE_PAGE as usize {
                break;
            }
        }
        let next = if more { out.last().map(|p| p.id) } else { None };
        Ok((out, next))
    }

    pub fn place_ids(&self) -> Result<Vec<u64>, StoreError> {
        let rows = self
            .conn()?
            .query("SELECT id FROM places ORDER BY id", &[])?;
        rows.iter().map(|row| stored_id(row.try_get(0)?)).collect()
    }

    /// Reads a place for update, lets `change` edit it, and writes it back with a new
    /// `updated_at_ms`; `None` if it does not exist.
    fn edit_place(
        &self,
        id: u64,
        change: impl FnOnce(&mut PlaceRecord),
    ) -> Result<Option<PlaceRecord>, StoreError> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        let Some(row) = tx.query_opt(
            "SELECT record FROM places WHERE id = $1 FOR UPDATE",
            &[&db_id(id)?],
        )?
        else {
            return Ok(None);
        };
        let mut record = row.try_get::<_, Json<PlaceRecord>>(0)?.0;
        change(&mut record);
        record.updated_at_ms = now_ms();
        tx.execute(
            "UPDATE places SET record = $2 WHERE id = $1",
            &[&db_id(id)?, &Json(&record)],
        )?;
        tx.commit()?;
        Ok(Some(record))
    }

    pub fn update_place(
        &self,
        id: u64,
        name: Option<&str>,
        labels: Option<&[String]>,
    ) -> Result<Option<PlaceRecord>, StoreError> {
        self.edit_place(id, |record| {
            if let Some(name) = name {
                record.name = name.to_string();
            }
            if let Some(labels) = labels {
                record.labels = labels.to_vec();
            }
        })
    }

    pub fn set_place_location(
        &self,
        id: u64,
        location: Option<GeoPoint>,
    ) -> Result<Option<PlaceRecord>, StoreError> {
        self.edit_place(id, |record| record.location = location)
    }

    /// Deletes the place; the foreign keys take its annotations, scenes, frames, model and dirty
    /// mark with it, and the derived tables are cleared in the same transaction.
    pub fn delete_place(&self, id: u64) -> Result<bool, StoreError> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        let place = db_id(id)?;
        if tx.execute("DELETE FROM places WHERE id = $1", &[&place])? == 0 {
            return Ok(false);
        }
        for table in ["rerank_models", "panoramas", "local_features"] {
            tx.execute(
                &format!("DELETE FROM {table} WHERE place_id = $1"),
                &[&place],
            )?;
        }
        tx.commit()?;
        Ok(true)
    }

    // ---- second-stage models ---------------------------------------------------------------------

    pub fn put_rerank_models(&self, mode: u8, models: &[(u64, Vec<u8>)]) -> Result<(), StoreError> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        let upsert = tx.prepare(
            "INSERT INTO rerank_models (place_id, mode, model) VALUES ($1, $2, $3)
             ON CONFLICT (place_id, mode) DO UPDATE SET model = EXCLUDED.model",
        )?;
        for (place, bytes) in models {
            tx.execute(&upsert, &[&db_id(*place)?, &i16::from(mode), bytes])?;
        }
        tx.commit()?;
        Ok(())
    }

    pub fn rerank_models(&self, mode: u8) -> Result<Vec<(u64, Vec<u8>)>, StoreError> {
        let rows = self.conn()?.query(
            "SELECT place_id, model FROM rerank_models WHERE mode = $1 ORDER BY place_id",
            &[&i16::from(mode)],
        )?;
        rows.iter()
            .map(|row| Ok((stored_id(row.try_get(0)?)?, row.try_get(1)?)))
            .collect()
    }

    pub fn rerank_model_bytes(&self, mode: u8) -> Result<(usize, usize), StoreError> {
        let row = self.conn()?.query_one(
            "SELECT count(*), COALESCE(sum(length(model)), 0)::BIGINT FROM rerank_models
             WHERE mode = $1",
            &[&i16::from(mode)],
        )?;
        Ok((count(row.try_get(0)?), count(row.try_get(1)?)))
    }

    // ---- annotations --------------------------------------------------------------------------

    pub fn add_annotation(
        &self,
        place: u64,
        text: &str,
        payload: serde_json::Value,
        region: Option<Region>,
    ) -> Result<AnnotationRecord, StoreError> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        hold_place(&mut tx, place)?;
        let record = AnnotationRecord {
            id: next_id_in(&mut tx)?,
            place,
            text: text.to_string(),
            payload,
            region,
            created_at_ms: now_ms(),
        };
        tx.execute(
            "INSERT INTO annotations (place_id, id, record) VALUES ($1, $2, $3)",
            &[&db_id(place)?, &db_id(record.id)?, &Json(&record)],
        )?;
        tx.commit()?;
        Ok(record)
    }

    pub fn annotations_of(&self, place: u64) -> Result<Vec<AnnotationRecord>, StoreError> {
        let rows = self.conn()?.query(
            "SELECT record FROM annotations WHERE place_id = $1 ORDER BY id",
            &[&db_id(place)?],
        )?;
        rows.iter()
            .map(|row| Ok(row.try_get::<_, Json<AnnotationRecord>>(0)?.0))
            .collect()
    }

    pub fn update_annotation(
        &self,
        place: u64,
        id: u64,
        change: AnnotationChange,
    ) -> Result<Option<AnnotationRecord>, StoreError> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        let (place, id) = (db_id(place)?, db_id(id)?);
        let Some(row) = tx.query_opt(
            "SELECT record FROM annotations WHERE place_id = $1 AND id = $2 FOR UPDATE",
            &[&place, &id],
        )?
        else {
            return Ok(None);
        };
        let mut record = row.try_get::<_, Json<AnnotationRecord>>(0)?.0;
        change.apply(&mut record);
        tx.execute(
            "UPDATE annotations SET record = $3 WHERE place_id = $1 AND id = $2",
            &[&place, &id, &Json(&record)],
        )?;
        tx.commit()?;
        Ok(Some(record))
    }

    pub fn delete_annotation(&self, place: u64, id: u64) -> Result<bool, StoreError> {
        let removed = self.conn()?.execute(
            "DELETE FROM annotations WHERE place_id = $1 AND id = $2",
            &[&db_id(place)?, &db_id(id)?],
        )?;
        Ok(removed > 0)
    }

    // ---- scenes -------------------------------------------------------------------------------

    /// Stores the scene, its frames, its blobs (once by content), its panorama views and the
    /// place's new dirty generation in one transaction.
    pub fn add_scene(&self, scene: NewScene) -> Result<SceneRecord, StoreError> {
        let sizes = check_new_scene(&scene)?;
        let hashes = SceneHashes::of(&scene);
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        tx.execute("SELECT pg_advisory_xact_lock_shared($1)", &[&BLOB_LOCK])?;
        hold_place(&mut tx, scene.place)?;
        let record = new_scene_record(next_id_in(&mut tx)?, &scene, &hashes, sizes);
        let generation = db_id(next_id_in(&mut tx)?)?;
        let (place, id) = (db_id(scene.place)?, db_id(record.id)?);
        tx.execute(
            "INSERT INTO scenes (place_id, id, record) VALUES ($1, $2, $3)",
            &[&place, &id, &Json(&record)],
        )?;
        let insert_frame =
            tx.prepare("INSERT INTO frames (scene_id, frame, descriptor) VALUES ($1, $2, $3)")?;
        for (frame, descriptor) in (0i32..).zip(&scene.descriptors) {
            tx.execute(
                &insert_frame,
                &[&id, &frame, &encode_descriptor(descriptor)],
            )?;
        }
        let insert_blob = tx.prepare(
            "INSERT INTO blobs (hash, bytes) VALUES ($1, $2) ON CONFLICT (hash) DO NOTHING",
        )?;
        for (hash, bytes) in hashes.distinct(&scene) {
            tx.execute(&insert_blob, &[&hash.as_slice(), &bytes])?;
        }
        if let Some(views) = &scene.panorama_views {
            tx.execute(
                "INSERT INTO panoramas (place_id, scene_id, views) VALUES ($1, $2, $3)",
                &[&place, &id, views],
            )?;
        }
        tx.execute(
            "INSERT INTO dirty (place_id, generation) VALUES ($1, $2)
             ON CONFLICT (place_id) DO UPDATE SET generation = EXCLUDED.generation",
            &[&place, &generation],
        )?;
        tx.commit()?;
        Ok(record)
    }

    pub fn scenes_of(&self, place: u64) -> Result<Vec<SceneRecord>, StoreError> {
        let rows = self.conn()?.query(
            "SELECT record FROM scenes WHERE place_id = $1 ORDER BY id",
            &[&db_id(place)?],
        )?;
        rows.iter()
            .map(|row| Ok(row.try_get::<_, Json<SceneRecord>>(0)?.0))
            .collect()
    }

    pub fn get_scene(&self, place: u64, scene: u64) -> Result<Option<SceneRecord>, StoreError> {
        let row = self.conn()?.query_opt(
            "SELECT record FROM scenes WHERE place_id = $1 AND id = $2",
            &[&db_id(place)?, &db_id(scene)?],
        )?;
        Ok(match row {
            Some(row) => Some(row.try_get::<_, Json<SceneRecord>>(0)?.0),
            None => None,
        })
    }

    pub fn scene_descriptors(&self, scene: &SceneRecord) -> Result<Vec<Vec<f32>>, StoreError> {
        let rows = self.conn()?.query(
            "SELECT descriptor FROM frames WHERE scene_id = $1 ORDER BY frame",
            &[&db_id(scene.id)?],
        )?;
        if rows.len() != scene.frames as usize {
            return Err(StoreError::Corrupt(format!(
                "scene {} has {} of its {} frame descriptors",
                scene.id,
                rows.len(),
                scene.frames
            )));
        }
        rows.iter()
            .map(|row| decode_descriptor(row.try_get(0)?))
            .collect()
    }

    /// The bytes in column 0 of the one row `sql` finds for `params`, if any.
    fn bytes_of(
        &self,
        sql: &str,
        params: &[&(dyn postgres::types::ToSql + Sync)],
    ) -> Result<Option<Vec<u8>>, StoreError> {
        let row = self.conn()?.query_opt(sql, params)?;
        Ok(match row {
            Some(row) => Some(row.try_get(0)?),
            None => None,
        })
    }

    pub fn panorama_views(&self, place: u64, scene: u64) -> Result<Option<Vec<u8>>, StoreError> {
        self.bytes_of(
            "SELECT views FROM panoramas WHERE place_id = $1 AND scene_id = $2",
            &[&db_id(place)?, &db_id(scene)?],
        )
    }

    pub fn put_panorama_views(
        &self,
        place: u64,
        scene: u64,
        views: &[u8],
    ) -> Result<(), StoreError> {
        self.conn()?.execute(
            "INSERT INTO panoramas (place_id, scene_id, views) VALUES ($1, $2, $3)
             ON CONFLICT (place_id, scene_id) DO UPDATE SET views = EXCLUDED.views",
            &[&db_id(place)?, &db_id(scene)?, &views],
        )?;
        Ok(())
    }

    pub fn put_local_features(&self, features: &[((u64, u64), Vec<u8>)]) -> Result<(), StoreError> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        let upsert = tx.prepare(
            "INSERT INTO local_features (place_id, scene_id, features) VALUES ($1, $2, $3)
             ON CONFLICT (place_id, scene_id) DO UPDATE SET features = EXCLUDED.features",
        )?;
        for ((place, scene), bytes) in features {
            tx.execute(&upsert, &[&db_id(*place)?, &db_id(*scene)?, bytes])?;
        }
        tx.commit()?;
        Ok(())
    }

    pub fn local_features(&self, place: u64, scene: u64) -> Result<Option<Vec<u8>>, StoreError> {
        self.bytes_of(
            "SELECT features FROM local_features WHERE place_id = $1 AND scene_id = $2",
            &[&db_id(place)?, &db_id(scene)?],
        )
    }

    pub fn has_local_features(&self, place: u64, scene: u64) -> Result<bool, StoreError> {
        let row = self.conn()?.query_opt(
            "SELECT 1 FROM local_features WHERE place_id = $1 AND scene_id = $2",
            &[&db_id(place)?, &db_id(scene)?],
        )?;
        Ok(row.is_some())
    }

    pub fn local_feature_bytes(&self) -> Result<(usize, u64), StoreError> {
        let row = self.conn()?.query_one(
            "SELECT count(*), COALESCE(sum(length(features)), 0)::BIGINT FROM local_features",
            &[],
        )?;
        let bytes: i64 = row.try_get(1)?;
        Ok((count(row.try_get(0)?), u64::try_from(bytes).unwrap_or(0)))
    }

    pub fn blob(&self, hash: &[u8; 32]) -> Result<Option<Vec<u8>>, StoreError> {
        self.bytes_of(
            "SELECT bytes FROM blobs WHERE hash = $1",
            &[&hash.as_slice()],
        )
    }

    /// Drops the blobs no scene names (PostgreSQL reclaims the space itself: there are no
    /// segments to rewrite, so `max_live_fraction` does not apply).
    pub fn compact_segments(
        &self,
        _max_live_fraction: f64,
    ) -> Result<CompactionReport, StoreError> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        tx.execute("SELECT pg_advisory_xact_lock($1)", &[&BLOB_LOCK])?;
        let dropped = tx.execute(
            "DELETE FROM blobs WHERE encode(hash, 'hex') NOT IN (
                 SELECT jsonb_array_elements_text(record -> 'blobs') FROM scenes
                 UNION ALL SELECT jsonb_array_elements_text(record -> 'label_maps') FROM scenes
                 UNION ALL SELECT jsonb_array_elements_text(record -> 'depth_maps') FROM scenes
             )",
            &[],
        )?;
        tx.commit()?;
        Ok(CompactionReport {
            blobs_dropped: count(i64::try_from(dropped).unwrap_or(i64::MAX)),
            ..CompactionReport::default()
        })
    }

    // ---- models and dirty marks ---------------------------------------------------------------

    pub fn dirty_places(&self) -> Result<Vec<(u64, u64)>, StoreError> {
        let rows = self.conn()?.query(
            "SELECT place_id, generation FROM dirty ORDER BY place_id",
            &[],
        )?;
        rows.iter()
            .map(|row| Ok((stored_id(row.try_get(0)?)?, stored_id(row.try_get(1)?)?)))
            .collect()
    }

    pub fn dirty_generation(&self, place: u64) -> Result<Option<u64>, StoreError> {
        let row = self.conn()?.query_opt(
            "SELECT generation FROM dirty WHERE place_id = $1",
            &[&db_id(place)?],
        )?;
        row.map(|row| stored_id(row.try_get(0)?)).transpose()
    }

    pub fn put_model(
        &self,
        model: &ModelRecord,
        generation: Option<u64>,
    ) -> Result<(), StoreError> {
        self.write_model(model, generation, None)
    }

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
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        hold_place(&mut tx, model.place)?;
        tx.execute(
            "INSERT INTO models (place_id, record, written_by) VALUES ($1, $2, $3)
             ON CONFLICT (place_id)
             DO UPDATE SET record = EXCLUDED.record, written_by = EXCLUDED.written_by",
            &[&db_id(model.place)?, &Json(model), &self.node],
        )?;
        finish_place(&mut tx, model.place, generation, job)?;
        tx.commit()?;
        Ok(())
    }

    pub fn remove_model(&self, place: u64, generation: Option<u64>) -> Result<(), StoreError> {
        self.erase_model(place, generation, None)
    }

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
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        tx.execute("DELETE FROM models WHERE place_id = $1", &[&db_id(place)?])?;
        finish_place(&mut tx, place, generation, job)?;
        tx.commit()?;
        Ok(())
    }

    pub fn get_model(&self, place: u64) -> Result<Option<ModelRecord>, StoreError> {
        let row = self.conn()?.query_opt(
            "SELECT record FROM models WHERE place_id = $1",
            &[&db_id(place)?],
        )?;
        Ok(match row {
            Some(row) => Some(row.try_get::<_, Json<ModelRecord>>(0)?.0),
            None => None,
        })
    }

    pub fn models(&self) -> Result<Vec<ModelRecord>, StoreError> {
        let rows = self
            .conn()?
            .query("SELECT record FROM models ORDER BY place_id", &[])?;
        rows.iter()
            .map(|row| Ok(row.try_get::<_, Json<ModelRecord>>(0)?.0))
            .collect()
    }

    /// Rewrites the models that still exist (one removed meanwhile stays removed).
    pub fn update_model_selections(&self, models: &[ModelRecord]) -> Result<(), StoreError> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        let update =
            tx.prepare("UPDATE models SET record = $2, written_by = $3 WHERE place_id = $1")?;
        for model in models {
            tx.execute(&update, &[&db_id(model.place)?, &Json(model), &self.node])?;
        }
        tx.commit()?;
        Ok(())
    }

    // ---- jobs ---------------------------------------------------------------------------------

    pub fn new_job_id(&self) -> Result<u64, StoreError> {
        self.next_id()
    }

    pub fn put_job(&self, job: &JobRecord) -> Result<(), StoreError> {
        self.conn()?.execute(
            "INSERT INTO jobs (id, record) VALUES ($1, $2)
             ON CONFLICT (id) DO UPDATE SET record = EXCLUDED.record",
            &[&db_id(job.id)?, &Json(job)],
        )?;
        Ok(())
    }

    pub fn record_job_place(
        &self,
        job: u64,
        place: u64,
        failure: Option<&str>,
    ) -> Result<(), StoreError> {
        record_progress(&mut *self.conn()?, job, place, failure)
    }

    pub fn job_progress(&self, job: u64) -> Result<Vec<(u64, Option<String>)>, StoreError> {
        progress_of(&mut *self.conn()?, job)
    }

    pub fn compact_job(&self, job: &JobRecord) -> Result<JobRecord, StoreError> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        let rows = progress_of(&mut tx, job.id)?;
        let merged = merge_progress(job.clone(), rows);
        tx.execute(
            "INSERT INTO jobs (id, record) VALUES ($1, $2)
             ON CONFLICT (id) DO UPDATE SET record = EXCLUDED.record",
            &[&db_id(merged.id)?, &Json(&merged)],
        )?;
        tx.execute(
            "DELETE FROM job_progress WHERE job_id = $1",
            &[&db_id(job.id)?],
        )?;
        tx.commit()?;
        Ok(merged)
    }

    /// Job records with their progress merged in, from rows whose column 0 is the record.
    fn merged_jobs(
        &self,
        conn: &mut Connection,
        rows: &[postgres::Row],
    ) -> Result<Vec<JobRecord>, StoreError> {
        rows.iter()
            .map(|row| {
                let job = row.try_get::<_, Json<JobRecord>>(0)?.0;
                let progress = progress_of(&mut **conn, job.id)?;
                Ok(merge_progress(job, progress))
            })
            .collect()
    }

    pub fn get_job(&self, id: u64) -> Result<Option<JobRecord>, StoreError> {
        let mut conn = self.conn()?;
        let rows = conn.query("SELECT record FROM jobs WHERE id = $1", &[&db_id(id)?])?;
        Ok(self.merged_jobs(&mut conn, &rows)?.pop())
    }

    pub fn job_states(&self) -> Result<Vec<(u64, JobState)>, StoreError> {
        let rows = self
            .conn()?
            .query("SELECT record FROM jobs ORDER BY id", &[])?;
        rows.iter()
            .map(|row| {
                let job = row.try_get::<_, Json<JobRecord>>(0)?.0;
                Ok((job.id, job.state))
            })
            .collect()
    }

    pub fn list_jobs(
        &self,
        before: Option<u64>,
        limit: usize,
    ) -> Result<(Vec<JobRecord>, Option<u64>), StoreError> {
        let mut conn = self.conn()?;
        let end = before.map_or(i64::MAX, db_cursor);
        let fetch = i64::try_from(limit.saturating_add(1)).unwrap_or(i64::MAX);
        let mut rows = conn.query(
            "SELECT record FROM jobs WHERE id < $1 ORDER BY id DESC LIMIT $2",
            &[&end, &fetch],
        )?;
        let more = rows.len() > limit;
        rows.truncate(limit);
        let jobs = self.merged_jobs(&mut conn, &rows)?;
        let next = if more {
            jobs.last().map(|j| j.id)
        } else {
            None
        };
        Ok((jobs, next))
    }

    pub fn jobs(&self) -> Result<Vec<JobRecord>, StoreError> {
        let mut conn = self.conn()?;
        let rows = conn.query("SELECT record FROM jobs ORDER BY id", &[])?;
        self.merged_jobs(&mut conn, &rows)
    }

    /// Queued and running jobs, with their progress merged in.
    pub fn active_jobs(&self) -> Result<Vec<JobRecord>, StoreError> {
        let mut conn = self.conn()?;
        let rows = conn.query(
            "SELECT record FROM jobs WHERE record->>'state' IN ('queued', 'running') ORDER BY id",
            &[],
        )?;
        self.merged_jobs(&mut conn, &rows)
    }

    /// Asks for job `id` to stop, in one transaction with its record locked: a queued job is
    /// cancelled at once, a running one is marked so that the node running it stops after its
    /// current step (it reads the mark with its lease). `None` if there is no such job.
    pub fn request_cancel(&self, id: u64) -> Result<Option<JobRecord>, StoreError> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        let Some(row) = tx.query_opt(
            "SELECT record FROM jobs WHERE id = $1 FOR UPDATE",
            &[&db_id(id)?],
        )?
        else {
            return Ok(None);
        };
        let mut job = row.try_get::<_, Json<JobRecord>>(0)?.0;
        if !job.ask_to_cancel() {
            let progress = progress_of(&mut tx, id)?;
            return Ok(Some(merge_progress(job, progress)));
        }
        tx.execute(
            "UPDATE jobs SET record = $2 WHERE id = $1",
            &[&db_id(id)?, &Json(&job)],
        )?;
        let progress = progress_of(&mut tx, id)?;
        tx.commit()?;
        Ok(Some(merge_progress(job, progress)))
    }

    // ---- several nodes: the map version, job leases, cluster locks ----------------------------

    /// This node's name in leases and model rows.
    pub fn node(&self) -> &str {
        &self.node
    }

    /// The map version: it grows with every committed change to what queries are answered from
    /// (see `migrations/postgres/0002_nodes.sql`).
    pub fn map_version(&self) -> Result<u64, StoreError> {
        let row = self
            .conn()?
            .query_one("SELECT version FROM map_version", &[])?;
        stored_id(row.try_get(0)?)
    }

    /// The models other nodes wrote after map version `since`, and every trained place, read in
    /// one snapshot.
    pub fn models_written_since(
        &self,
        since: u64,
    ) -> Result<(Vec<ModelRecord>, Vec<u64>), StoreError> {
        let mut conn = self.conn()?;
        let mut tx = conn
            .build_transaction()
            .isolation_level(postgres::IsolationLevel::RepeatableRead)
            .read_only(true)
            .start()?;
        let changed = tx.query(
            "SELECT record FROM models
             WHERE version > $1 AND written_by IS DISTINCT FROM $2 ORDER BY place_id",
            &[&db_cursor(since), &self.node],
        )?;
        let changed = changed
            .iter()
            .map(|row| Ok(row.try_get::<_, Json<ModelRecord>>(0)?.0))
            .collect::<Result<Vec<_>, StoreError>>()?;
        let places = tx
            .query("SELECT place_id FROM models ORDER BY place_id", &[])?
            .iter()
            .map(|row| stored_id(row.try_get(0)?))
            .collect::<Result<Vec<_>, StoreError>>()?;
        tx.commit()?;
        Ok((changed, places))
    }

    /// A connection of its own that listens for map changes.
    pub fn listen_map(&self) -> Result<MapListener, StoreError> {
        let mut client = self.connection.connect(NoTls)?;
        client.batch_execute(&format!("LISTEN {MAP_CHANNEL}"))?;
        Ok(MapListener { client })
    }

    /// Claims the oldest job no live node holds (queued, or running under a lease that ran out)
    /// for `lease`, skipping rows another node is claiming at this moment. A running job whose
    /// holder died is queued again (counted as resumed), to run from its recorded progress.
    pub fn claim_job(&self, lease: Duration) -> Result<Option<u64>, StoreError> {
        let row = self.conn()?.query_opt(
            "WITH next AS (
                 SELECT id FROM jobs
                 WHERE record->>'state' IN ('queued', 'running')
                   AND (lease_until IS NULL OR lease_until < now())
                 ORDER BY id
                 LIMIT 1
                 FOR UPDATE SKIP LOCKED
             )
             UPDATE jobs SET
                 lease_owner = $1,
                 lease_until = now() + make_interval(secs => $2),
                 record = CASE WHEN jobs.record->>'state' = 'running'
                     THEN jsonb_set(
                         jsonb_set(jobs.record, '{state}', '\"queued\"'),
                         '{resumed}',
                         to_jsonb(COALESCE((jobs.record->>'resumed')::BIGINT, 0) + 1))
                     ELSE jobs.record END
             FROM next
             WHERE jobs.id = next.id
             RETURNING jobs.id",
            &[&self.node, &lease.as_secs_f64()],
        )?;
        row.map(|row| stored_id(row.try_get(0)?)).transpose()
    }

    /// Extends this node's lease on job `id`: `Some(cancel_requested)` while it holds it,
    /// `None` once it does not (it ran out and another node claimed the job).
    pub fn renew_lease(&self, id: u64, lease: Duration) -> Result<Option<bool>, StoreError> {
        let row = self.conn()?.query_opt(
            "UPDATE jobs SET lease_until = now() + make_interval(secs => $3)
             WHERE id = $1 AND lease_owner = $2
             RETURNING COALESCE((record->>'cancel_requested')::BOOLEAN, FALSE)",
            &[&db_id(id)?, &self.node, &lease.as_secs_f64()],
        )?;
        row.map(|row| row.try_get(0))
            .transpose()
            .map_err(Into::into)
    }

    /// Gives up this node's lease on job `id` (after it finished, or was queued again at
    /// shutdown), so that another node may claim it at once.
    pub fn release_job(&self, id: u64) -> Result<(), StoreError> {
        self.conn()?.execute(
            "UPDATE jobs SET lease_owner = NULL, lease_until = NULL
             WHERE id = $1 AND lease_owner = $2",
            &[&db_id(id)?, &self.node],
        )?;
        Ok(())
    }

    /// The node holding job `id`'s lease and whether the lease still runs.
    pub fn job_lease(&self, id: u64) -> Result<Option<(String, bool)>, StoreError> {
        let row = self.conn()?.query_opt(
            "SELECT lease_owner, lease_until > now() FROM jobs
             WHERE id = $1 AND lease_owner IS NOT NULL",
            &[&db_id(id)?],
        )?;
        row.map(|row| {
            Ok((
                row.try_get(0)?,
                row.try_get::<_, Option<bool>>(1)?.unwrap_or(false),
            ))
        })
        .transpose()
    }

    /// Runs `work` holding `lock` across every node of the database (a session advisory lock on
    /// a connection of its own, released when `work` returns, or by PostgreSQL if the connection
    /// is lost).
    pub fn exclusive<R>(
        &self,
        lock: ClusterLock,
        work: impl FnOnce() -> R,
    ) -> Result<R, StoreError> {
        let mut conn = self.conn()?;
        conn.execute("SELECT pg_advisory_lock($1)", &[&lock.key()])?;
        let done = work();
        conn.execute("SELECT pg_advisory_unlock($1)", &[&lock.key()])?;
        Ok(done)
    }

    // ---- API keys -----------------------------------------------------------------------------

    fn key_guard(&self) -> Result<std::sync::MutexGuard<'_, ()>, StoreError> {
        self.keys.lock.lock().map_err(|_| StoreError::Poisoned)
    }

    fn pool(&self) -> Result<&Pool, StoreError> {
        self.pool
            .as_ref()
            .ok_or_else(|| StoreError::Unavailable("the store is closing".into()))
    }

    pub fn create_key(&self, role: Role, label: &str) -> Result<(String, KeyRecord), StoreError> {
        let (key, record) = new_api_key(self.next_id()?, role, label);
        let _guard = self.key_guard()?;
        self.conn()?.execute(
            "INSERT INTO api_keys (hash, id, record) VALUES ($1, $2, $3)",
            &[
                &sha256(key.as_bytes()).as_slice(),
                &db_id(record.id)?,
                &Json(&record),
            ],
        )?;
        self.reload_key_cache()?;
        Ok((key, record))
    }

    pub fn cached_keys(&self) -> Arc<KeyList> {
        self.keys.cache.get()
    }

    /// Whether the database answered the last reread of the keys (at most [`KEY_REFRESH`] ago).
    pub fn reachable(&self) -> bool {
        self.keys.reachable.load(Ordering::Relaxed)
    }

    /// Rereads the keys; the caller holds the key guard (or is opening the store).
    fn reload_key_cache(&self) -> Result<(), StoreError> {
        self.keys.reload_locked(self.pool()?)
    }

    pub fn key_by_hash(&self, hash: &[u8; 32]) -> Result<Option<KeyRecord>, StoreError> {
        let row = self.conn()?.query_opt(
            "SELECT record FROM api_keys WHERE hash = $1",
            &[&hash.as_slice()],
        )?;
        Ok(match row {
            Some(row) => Some(row.try_get::<_, Json<KeyRecord>>(0)?.0),
            None => None,
        })
    }

    pub fn keys(&self) -> Result<Vec<([u8; 32], KeyRecord)>, StoreError> {
        read_keys(self.pool()?)
    }

    pub fn revoke_key(&self, id: u64) -> Result<bool, StoreError> {
        let _guard = self.key_guard()?;
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        let Some(row) = tx.query_opt(
            "SELECT record FROM api_keys WHERE id = $1 FOR UPDATE",
            &[&db_id(id)?],
        )?
        else {
            return Ok(false);
        };
        let mut record = row.try_get::<_, Json<KeyRecord>>(0)?.0;
        record.revoked = true;
        tx.execute(
            "UPDATE api_keys SET record = $2 WHERE id = $1",
            &[&db_id(id)?, &Json(&record)],
        )?;
        tx.commit()?;
        drop(conn);
        self.reload_key_cache()?;
        Ok(true)
    }

    // ---- meta and stats -----------------------------------------------------------------------

    pub fn meta_json<T: serde::de::DeserializeOwned>(
        &self,
        name: &str,
    ) -> Result<Option<T>, StoreError> {
        let row = self
            .conn()?
            .query_opt("SELECT value FROM meta WHERE name = $1", &[&name])?;
        Ok(match row {
            Some(row) => Some(row.try_get::<_, Json<T>>(0)?.0),
            None => None,
        })
    }

    pub fn put_meta_json<T: serde::Serialize>(
        &self,
        name: &str,
        value: &T,
    ) -> Result<(), StoreError> {
        self.conn()?.execute(
            "INSERT INTO meta (name, value) VALUES ($1, $2)
             ON CONFLICT (name) DO UPDATE SET value = EXCLUDED.value",
            &[&name, &Json(to_value(value)?)],
        )?;
        Ok(())
    }

    pub fn stats(&self) -> Result<StoreStats, StoreError> {
        let row = self.conn()?.query_one(
            "SELECT (SELECT count(*) FROM places), (SELECT count(*) FROM scenes),
                    (SELECT count(*) FROM frames), (SELECT count(*) FROM models),
                    (SELECT count(*) FROM dirty), (SELECT count(*) FROM blobs),
                    (SELECT count(*) FROM jobs), (SELECT count(*) FROM api_keys),
                    (SELECT count(*) FROM rerank_models), (SELECT count(*) FROM local_features),
                    (SELECT COALESCE(sum(length(features)), 0)::BIGINT FROM local_features),
                    pg_database_size(current_database())",
            &[],
        )?;
        let column = |i: usize| -> Result<i64, StoreError> { Ok(row.try_get(i)?) };
        let feature_templates = count(column(9)?);
        let feature_bytes = u64::try_from(column(10)?).unwrap_or(0);
        Ok(StoreStats {
            backend: "postgres",
            places: count(column(0)?),
            scenes: count(column(1)?),
            frames: count(column(2)?),
            models: count(column(3)?),
            dirty_places: count(column(4)?),
            blobs: count(column(5)?),
            jobs: count(column(6)?),
            keys: count(column(7)?),
            rerank_models: count(column(8)?),
            local_feature_templates: feature_templates,
            local_feature_bytes: feature_bytes,
            local_feature_bytes_per_template: feature_bytes / (feature_templates.max(1) as u64),
            bytes_on_disk: u64::try_from(column(11)?).unwrap_or(0),
        })
    }
}

/// A connection listening on the map channel (see [`PostgresStore::listen_map`]).
pub struct MapListener {
    client: postgres::Client,
}

impl MapListener {
    /// Waits up to `timeout` for a map change to be notified; `true` if one was (every pending
    /// one is consumed). A lost connection is an error, so the caller listens anew.
    pub fn wait(&mut self, timeout: Duration) -> Result<bool, StoreError> {
        use postgres::fallible_iterator::FallibleIterator;
        let mut notified = false;
        {
            let mut notifications = self.client.notifications();
            notified |= notifications.timeout_iter(timeout).next()?.is_some();
            while notifications.iter().next()?.is_some() {
                notified = true;
            }
        }
        if self.client.is_closed() {
            return Err(StoreError::Unavailable(
                "the connection listening for map changes was lost".into(),
            ));
        }
        Ok(notified)
    }
}

/// This node's name: the configured one, else `hostname:pid`.
fn node_name(configured: &str) -> String {
    let configured = configured.trim();
    if !configured.is_empty() {
        return configured.to_owned();
    }
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_owned())
        .unwrap_or_default();
    let host = if host.is_empty() {
        "placerec".to_owned()
    } else {
        host
    };
    // Stores opened side by side in one process (tools, tests) are nodes of their own.
    static OPENED: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    match OPENED.fetch_add(1, Ordering::Relaxed) {
        0 => format!("{host}:{}", std::process::id()),
        n => format!("{host}:{}-{n}", std::process::id()),
    }
}

/// The model side of a finished place: clears its dirty mark if the generation is still the one
/// training read, and records it as finished for `job`.
fn finish_place(
    tx: &mut Transaction<'_>,
    place: u64,
    generation: Option<u64>,
    job: Option<u64>,
) -> Result<(), StoreError> {
    if let Some(generation) = generation {
        tx.execute(
            "DELETE FROM dirty WHERE place_id = $1 AND generation = $2",
            &[&db_id(place)?, &db_id(generation)?],
        )?;
    }
    if let Some(job) = job {
        record_progress(tx, job, place, None)?;
    }
    Ok(())
}

fn record_progress(
    client: &mut impl postgres::GenericClient,
    job: u64,
    place: u64,
    failure: Option<&str>,
) -> Result<(), StoreError> {
    client.execute(
        "INSERT INTO job_progress (job_id, place_id, failure) VALUES ($1, $2, $3)
         ON CONFLICT (job_id, place_id) DO UPDATE SET failure = EXCLUDED.failure",
        &[&db_id(job)?, &db_id(place)?, &failure],
    )?;
    Ok(())
}

fn progress_of(
    client: &mut impl postgres::GenericClient,
    job: u64,
) -> Result<Vec<(u64, Option<String>)>, StoreError> {
    let rows = client.query(
        "SELECT place_id, failure FROM job_progress WHERE job_id = $1 ORDER BY place_id",
        &[&db_id(job)?],
    )?;
    rows.iter()
        .map(|row| Ok((stored_id(row.try_get(0)?)?, row.try_get(1)?)))
        .collect()
}

/// Runs `work`, which blocks on the synchronous PostgreSQL client, where that may block: the
/// client drives its connection with a runtime of its own, which cannot start on a thread that
/// drives async tasks. Callers are meant to be off the async runtime already (the API calls the
/// store through `spawn_blocking`); this keeps one that is not from panicking.
pub(crate) fn outside_async<R: Send>(work: impl FnOnce() -> R + Send) -> R {
    use tokio::runtime::{Handle, RuntimeFlavor};
    match Handle::try_current().map(|handle| handle.runtime_flavor()) {
        Err(_) => work(),
        Ok(RuntimeFlavor::CurrentThread) => std::thread::scope(|scope| {
            scope
                .spawn(work)
                .join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
        }),
        // A worker (or blocking-pool) thread of a multi-threaded runtime may block in place.
        Ok(_) => tokio::task::block_in_place(work),
    }
}

impl Drop for PostgresStore {
    /// The synchronous client closes its connections by blocking on its own runtime.
    fn drop(&mut self) {
        // The refresh thread ends at its next wake-up once the sender is gone.
        drop(self.stop_key_refresh.take());
        let refresh = self.key_refresh.take();
        let pool = self.pool.take();
        let name_lock = self
            .name_lock
            .get_mut()
            .ok()
            .and_then(|client| client.take());
        outside_async(move || {
            drop(name_lock);
            if let Some(refresh) = refresh {
                let _ = refresh.join();
            }
            drop(pool);
        });
    }
}
