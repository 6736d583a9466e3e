//! One suite, both storage backends: every check runs on sled (in a temporary directory) and on
//! PostgreSQL (a fresh database per check, on the server that `POSTGRES_TEST_CONNINFO` names,
//! e.g. `host=127.0.0.1 port=5432 user=postgres`; `bash .ci/with-postgres cargo test` starts a
//! throwaway one). Without a server the PostgreSQL half is skipped with a message, unless
//! `POSTGRES_TEST_REQUIRED` is set (as `.ci/with-postgres` sets it), when it fails.

use placerec::store::{
    sha256, AnnotationChange, ClusterLock, JobKind, JobRecord, JobState, ModelRecord, NewScene,
    PostgresConfig, Projection, Region, Role, Store, StoreError,
};

type TestResult = Result<(), Box<dyn std::error::Error>>;

#[path = "support/postgres.rs"]
mod test_support_postgres;
use test_support_postgres::{postgres_server, TestDatabase};

/// A way to open one backend's database again (to check what survives reopening).
enum Reopen {
    Sled(tempfile::TempDir),
    Postgres(TestDatabase),
}

impl Reopen {
    fn open(&self) -> Result<Store, StoreError> {
        match self {
            Reopen::Sled(dir) => Store::open(dir.path()),
            Reopen::Postgres(db) => db.open(),
        }
    }
}

/// Runs `check` on each backend, naming the backend in a failure.
fn on_both(check: impl Fn(&Reopen) -> TestResult) -> TestResult {
    let sled = Reopen::Sled(tempfile::tempdir()?);
    check(&sled).map_err(|e| format!("sled: {e}"))?;
    if let Some(server) = postgres_server() {
        let postgres = Reopen::Postgres(TestDatabase::create(&server)?);
        check(&postgres).map_err(|e| format!("postgres: {e}"))?;
    }
    Ok(())
}

fn scene(place: u64, condition: &str, frames: usize, raw: &[u8]) -> NewScene {
    NewScene {
        place,
        condition: condition.to_string(),
        captured_at: None,
        landmarks: Vec::new(),
        descriptors: (0..frames)
            .map(|i| vec![i as f32, 0.25, -1.5, f32::MIN_POSITIVE])
            .collect(),
        frame_sizes: Vec::new(),
        raw_frames: vec![raw.to_vec()],
        label_maps: Vec::new(),
        projection: Projection::Perspective,
        depth_maps: Vec::new(),
        panorama_views: None,
        location: None,
    }
}

fn model(place: u64, scene_ids: Vec<u64>) -> ModelRecord {
    let s = scene_ids.len();
    ModelRecord {
        place,
        w: vec![vec![0.5; s]; s],
        rho: vec![0.5 * s as f64; s],
        kept: (0..s).collect(),
        scene_ids,
        lambda: 1.0,
        gamma: 0.9,
        gram_row_sums: vec![1.0; s],
        objective: vec![3.0, 2.0],
        iterations: 2,
        converged: true,
        trained_at_ms: 1,
        train_ms: 1,
        merged: Vec::new(),
        over_cap: Vec::new(),
    }
}

fn job(id: u64, places: Vec<u64>) -> JobRecord {
    JobRecord {
        state: JobState::Running,
        created_at_ms: 1,
        ..JobRecord::queued(id, JobKind::Retrain, places, None)
    }
}

#[test]
fn places_paginate_in_creation_order_and_edits_survive_reopening() -> TestResult {
    on_both(|db| {
        let ids = {
            let store = db.open()?;
            let ids: Vec<u64> = (0..7)
                .map(|i| {
                    store
                        .create_place(&format!("p{i}"), &[format!("l{}", i % 2)])
                        .map(|p| p.id)
                })
                .collect::<Result<_, _>>()?;
            assert!(
                ids.windows(2).all(|w| w[0] < w[1]) && ids[0] > 0,
                "ids grow from 1: {ids:?}"
            );
            let mut seen = Vec::new();
            let mut cursor = None;
            loop {
                let (page, next) = store.list_places(cursor, 3)?;
                assert!(page.len() <= 3);
                seen.extend(page.iter().map(|p| p.id));
                match next {
                    Some(next) => cursor = Some(next),
                    None => break,
                }
            }
            assert_eq!(seen, ids);
            let (odd, next) = store.list_places_where(None, 10, |p| p.labels == ["l1"])?;
            assert_eq!(
                odd.iter().map(|p| p.id).collect::<Vec<_>>(),
                [ids[1], ids[3], ids[5]]
            );
            assert_eq!(next, None);
            let (after_last, next) = store.list_places(Some(u64::MAX), 3)?;
            assert!(after_last.is_empty() && next.is_none());
            let renamed = store.update_place(ids[2], Some("renamed"), None)?;
            assert_eq!(renamed.map(|p| p.name).as_deref(), Some("renamed"));
            assert!(store
                .update_place(u64::MAX >> 1, Some("x"), None)?
                .is_none());
            let at = placerec::store::GeoPoint {
                lat: 59.3,
                lon: 18.05,
                accuracy_m: 5.0,
            };
            store.set_place_location(ids[3], Some(at))?;
            assert_eq!(store.place_ids()?, ids);
            ids
        };
        let store = db.open()?;
        assert_eq!(
            store.get_place(ids[2])?.map(|p| p.name).as_deref(),
            Some("renamed")
        );
        assert_eq!(
            store
                .get_place(ids[3])?
                .and_then(|p| p.location)
                .map(|l| l.lat),
            Some(59.3)
        );
        assert_eq!(store.stats()?.places, 7);
        Ok(())
    })
}

#[test]
fn scenes_keep_descriptors_and_shared_blobs_once_and_a_missing_place_writes_nothing() -> TestResult
{
    on_both(|db| {
        let store = db.open()?;
        let place = store.create_place("a", &[])?.id;
        let first = store.add_scene(scene(place, "summer", 3, b"frame bytes"))?;
        let second = store.add_scene(scene(place, "winter", 1, b"frame bytes"))?;
        assert_eq!(
            store
                .scenes_of(place)?
                .iter()
                .map(|s| s.id)
                .collect::<Vec<_>>(),
            [first.id, second.id]
        );
        assert_eq!(
            store
                .get_scene(place, first.id)?
                .map(|s| s.condition)
                .as_deref(),
            Some("summer")
        );
        assert_eq!(
            store.scene_descriptors(&first)?,
            scene(place, "", 3, b"").descriptors
        );
        assert_eq!(
            store.blob_hex(&first.blobs[0])?.as_deref(),
            Some(&b"frame bytes"[..])
        );
        assert_eq!(
            store.blob(&sha256(b"frame bytes"))?.as_deref(),
            Some(&b"frame bytes"[..])
        );
        assert_eq!(store.blob_hex("not hex")?, None);
        let stats = store.stats()?;
        assert_eq!((stats.scenes, stats.frames, stats.blobs), (2, 4, 1));

        let missing = store.add_scene(scene(u64::MAX >> 1, "x", 1, b"other bytes"));
        assert!(
            matches!(missing, Err(StoreError::NotFound { what: "place", .. })),
            "{missing:?}"
        );
        let mut ragged = scene(place, "x", 2, b"ragged");
        ragged.descriptors[1].push(0.0);
        assert!(matches!(
            store.add_scene(ragged),
            Err(StoreError::Invalid(_))
        ));
        let stats = store.stats()?;
        assert_eq!(
            (stats.scenes, stats.frames, stats.blobs),
            (2, 4, 1),
            "nothing written"
        );
        assert!(store.blob(&sha256(b"other bytes"))?.is_none());

        let mut panorama = scene(place, "pano", 1, b"pano");
        panorama.panorama_views = Some(vec![1, 2, 3]);
        let panorama = store.add_scene(panorama)?;
        assert_eq!(
            store.panorama_views(place, panorama.id)?,
            Some(vec![1, 2, 3])
        );
        store.put_panorama_views(place, first.id, &[9])?;
        assert_eq!(store.panorama_views(place, first.id)?, Some(vec![9]));
        Ok(())
    })
}

#[test]
fn a_model_clears_the_dirty_mark_only_of_the_generation_it_trained() -> TestResult {
    on_both(|db| {
        let store = db.open()?;
        let place = store.create_place("a", &[])?.id;
        let other = store.create_place("b", &[])?.id;
        let s = store.add_scene(scene(place, "summer", 1, b"1"))?;
        store.add_scene(scene(other, "summer", 1, b"2"))?;
        let trained = store
            .dirty_generation(place)?
            .ok_or("the upload marked no place dirty")?;
        store.add_scene(scene(place, "winter", 1, b"3"))?;
        let newest = store.dirty_generation(place)?.ok_or("still dirty")?;
        assert!(newest > trained, "every upload moves the generation on");
        assert_eq!(
            store
                .dirty_places()?
                .iter()
                .map(|d| d.0)
                .collect::<Vec<_>>(),
            [place, other]
        );

        store.put_model(&model(place, vec![s.id]), Some(trained))?;
        assert_eq!(
            store.dirty_generation(place)?,
            Some(newest),
            "a newer upload stays dirty"
        );
        store.put_model(&model(place, vec![s.id]), Some(newest))?;
        assert_eq!(store.dirty_generation(place)?, None);
        assert_eq!(
            store.get_model(place)?.map(|m| m.scene_ids),
            Some(vec![s.id])
        );

        let mut reselected = model(place, vec![s.id]);
        reselected.gamma = 0.5;
        store.update_model_selections(&[reselected])?;
        assert_eq!(
            store
                .models()?
                .iter()
                .map(|m| (m.place, m.gamma))
                .collect::<Vec<_>>(),
            [(place, 0.5)]
        );

        let gone = store.create_place("gone", &[])?.id;
        assert!(store.delete_place(gone)?);
        let orphan = store.put_model(&model(gone, vec![]), None);
        assert!(
            matches!(orphan, Err(StoreError::NotFound { .. })),
            "{orphan:?}"
        );

        let other_generation = store.dirty_generation(other)?;
        store.remove_model(other, other_generation)?;
        assert!(store.dirty_places()?.is_empty());
        store.remove_model(place, None)?;
        assert!(store.get_model(place)?.is_none());
        Ok(())
    })
}

#[test]
fn job_progress_rows_merge_into_the_job_and_fold_away() -> TestResult {
    on_both(|db| {
        let store = db.open()?;
        let places: Vec<u64> = (0..3)
            .map(|i| store.create_place(&format!("p{i}"), &[]).map(|p| p.id))
            .collect::<Result<_, _>>()?;
        let s = store.add_scene(scene(places[0], "a", 1, b"1"))?;
        let ids: Vec<u64> = (0..4)
            .map(|_| store.new_job_id())
            .collect::<Result<_, _>>()?;
        assert!(ids.windows(2).all(|w| w[0] < w[1]));
        for &id in &ids {
            store.put_job(&job(id, places.clone()))?;
        }
        let running = ids[3];
        let generation = store.dirty_generation(places[0])?;
        store.put_model_in_job(running, &model(places[0], vec![s.id]), generation)?;
        store.record_job_place(running, places[1], Some("no scenes"))?;
        store.remove_model_in_job(running, places[2], None)?;
        store.flush()?;
        assert_eq!(store.job_progress(running)?.len(), 3);
        let merged = store.get_job(running)?.ok_or("job")?;
        assert_eq!(merged.done_places, places);
        assert_eq!(
            merged
                .failures
                .iter()
                .map(|f| (f.place, f.error.as_str()))
                .collect::<Vec<_>>(),
            [(places[1], "no scenes")]
        );
        assert_eq!(store.dirty_generation(places[0])?, None);

        let (page, next) = store.list_jobs(None, 3)?;
        assert_eq!(
            page.iter().map(|j| j.id).collect::<Vec<_>>(),
            [ids[3], ids[2], ids[1]]
        );
        assert_eq!(page[0].done_places, places, "listings merge progress too");
        let (rest, last) = store.list_jobs(next, 3)?;
        assert_eq!(
            (rest.iter().map(|j| j.id).collect::<Vec<_>>(), last),
            (vec![ids[0]], None)
        );

        let mut finished = merged.clone();
        finished.state = JobState::Succeeded;
        finished.done_places.clear();
        let written = store.compact_job(&finished)?;
        assert_eq!(written.done_places, places);
        assert!(store.job_progress(running)?.is_empty());
        assert_eq!(store.get_job(running)?, Some(written));
        assert_eq!(
            store.job_states()?.last(),
            Some(&(running, JobState::Succeeded))
        );
        assert_eq!(store.jobs()?.len(), 4);
        assert!(store.get_job(u64::MAX >> 1)?.is_none());
        Ok(())
    })
}

#[test]
fn keys_are_stored_hashed_revocable_and_cached() -> TestResult {
    on_both(|db| {
        let (key, id) = {
            let store = db.open()?;
            let (key, record) = store.create_key(Role::Robot, "r1")?;
            store.create_key(Role::Admin, "a1")?;
            let hash = sha256(key.as_bytes());
            assert_eq!(store.key_by_hash(&hash)?.map(|r| r.role), Some(Role::Robot));
            assert!(store
                .cached_keys()
                .iter()
                .any(|(h, r)| *h == hash && !r.revoked));
            assert!(store.revoke_key(record.id)?);
            assert!(!store.revoke_key(u64::MAX >> 1)?);
            assert!(
                store
                    .cached_keys()
                    .iter()
                    .any(|(h, r)| *h == hash && r.revoked),
                "revocation reaches the cache"
            );
            (key, record.id)
        };
        let store = db.open()?;
        let keys = store.keys()?;
        assert_eq!(keys.len(), 2);
        assert!(keys.windows(2).all(|w| w[0].0 < w[1].0), "by hash");
        assert!(
            store
                .cached_keys()
                .iter()
                .any(|(_, r)| r.id == id && r.revoked),
            "loaded at open"
        );
        assert!(!keys.iter().any(|(h, _)| h.as_slice() == key.as_bytes()));
        Ok(())
    })
}

#[test]
fn annotations_meta_and_derived_data_round_trip_and_go_with_their_place() -> TestResult {
    on_both(|db| {
        let store = db.open()?;
        let place = store.create_place("valves", &[])?.id;
        let keep = store.create_place("keep", &[])?.id;
        let region = Region {
            scene: None,
            frame: 0,
            x: 1,
            y: 2,
            width: 3,
            height: 4,
        };
        let note =
            store.add_annotation(place, "valve", serde_json::json!({"n": 3}), Some(region))?;
        store.add_annotation(place, "gauge", serde_json::json!({}), None)?;
        assert!(matches!(
            store.add_annotation(u64::MAX >> 1, "x", serde_json::Value::Null, None),
            Err(StoreError::NotFound { .. })
        ));
        let changed = store.update_annotation(
            place,
            note.id,
            AnnotationChange {
                text: Some("valve 3".into()),
                payload: None,
                region: Some(None),
            },
        )?;
        assert_eq!(
            changed
                .as_ref()
                .map(|a| (a.text.as_str(), a.region.is_none())),
            Some(("valve 3", true))
        );
        assert_eq!(
            store
                .annotations_of(place)?
                .iter()
                .map(|a| a.text.as_str())
                .collect::<Vec<_>>(),
            ["valve 3", "gauge"]
        );
        assert!(store
            .update_annotation(keep, note.id, AnnotationChange::default())?
            .is_none());

        store.put_meta_json("runtime_settings", &serde_json::json!({"gamma": 0.5}))?;
        assert_eq!(
            store.meta_json::<serde_json::Value>("runtime_settings")?,
            Some(serde_json::json!({"gamma": 0.5}))
        );
        assert_eq!(store.meta_json::<serde_json::Value>("absent")?, None);

        store.put_rerank_models(1, &[(place, vec![1, 2]), (keep, vec![3])])?;
        store.put_rerank_models(2, &[(place, vec![4])])?;
        assert_eq!(
            store.rerank_models(1)?,
            [(place, vec![1, 2]), (keep, vec![3])]
        );
        assert_eq!(store.rerank_model_bytes(1)?, (2, 3));
        let s = store.add_scene(scene(place, "a", 1, b"shared"))?;
        let k = store.add_scene(scene(keep, "a", 1, b"shared"))?;
        store.add_scene(scene(place, "b", 1, b"only here"))?;
        store.put_local_features(&[((place, s.id), vec![7; 10]), ((keep, k.id), vec![8; 6])])?;
        assert!(store.has_local_features(place, s.id)? && !store.has_local_features(place, k.id)?);
        assert_eq!(store.local_features(keep, k.id)?, Some(vec![8; 6]));
        assert_eq!(store.local_feature_bytes()?, (2, 16));

        assert!(store.delete_place(place)?);
        assert!(!store.delete_place(place)?);
        assert!(store.annotations_of(place)?.is_empty() && store.scenes_of(place)?.is_empty());
        assert_eq!(store.rerank_models(1)?, [(keep, vec![3])]);
        assert_eq!(store.local_feature_bytes()?, (1, 6));
        let report = store.compact_segments(0.5)?;
        assert_eq!(
            report.blobs_dropped, 1,
            "only the deleted place's own frame goes"
        );
        assert_eq!(
            store.blob(&sha256(b"shared"))?.as_deref(),
            Some(&b"shared"[..])
        );
        assert!(store.blob(&sha256(b"only here"))?.is_none());
        let stats = store.stats()?;
        assert_eq!(
            (stats.places, stats.scenes, stats.frames, stats.blobs),
            (1, 1, 1, 1)
        );
        Ok(())
    })
}

#[test]
fn postgres_nodes_starting_together_migrate_once_and_a_newer_schema_is_refused() -> TestResult {
    let Some(server) = postgres_server() else {
        return Ok(());
    };
    let db = TestDatabase::create(&server)?;
    let config = db.config();
    let opened: Vec<Result<u32, String>> = std::thread::scope(|scope| {
        let nodes: Vec<_> = (0..4)
            .map(|_| {
                scope.spawn(|| {
                    Store::open_postgres(&config)
                        .and_then(|store| store.schema_version())
                        .map_err(|e| e.to_string())
                })
            })
            .collect();
        nodes
            .into_iter()
            .map(|node| node.join().unwrap_or_else(|_| Err("panicked".into())))
            .collect()
    });
    let latest = placerec::store::postgres_store::LATEST_VERSION;
    assert_eq!(opened, vec![Ok(latest); 4]);
    let mut client = postgres::Client::connect(&db.conninfo(), postgres::NoTls)?;
    let applied: i64 = client
        .query_one("SELECT count(*) FROM placerec_schema", &[])?
        .get(0);
    assert_eq!(applied, i64::from(latest), "each migration applied once");

    client.execute("INSERT INTO placerec_schema (version) VALUES (999)", &[])?;
    match db.open() {
        Err(StoreError::SchemaTooNew {
            found: 999,
            supported,
        }) => assert_eq!(supported, latest),
        other => panic!(
            "a newer schema must be refused, got {:?}",
            other.map(|_| ())
        ),
    }
    Ok(())
}

#[test]
fn postgres_that_cannot_be_reached_is_a_typed_error() {
    let config = PostgresConfig {
        // A port nothing listens on (the discard port, refused on loopback).
        url: "host=127.0.0.1 port=9 user=placerec dbname=placerec".into(),
        connect_timeout_ms: 2_000,
        ..PostgresConfig::default()
    };
    match Store::open_postgres(&config) {
        Err(StoreError::Unavailable(_)) => {}
        other => panic!("expected Unavailable, got {:?}", other.map(|_| ())),
    }
    let bad = PostgresConfig {
        url: "postgres://[not a url".into(),
        ..PostgresConfig::default()
    };
    assert!(matches!(
        Store::open_postgres(&bad),
        Err(StoreError::Invalid(_))
    ));
}

/// The backup of docs/deploy.md: `pg_dump --format=custom` of a database in use, `pg_restore` into a
/// new one, and placerec opens the copy with everything in it.
#[test]
fn a_pg_dump_restores_into_a_database_placerec_opens_whole() -> TestResult {
    let Some(server) = postgres_server() else {
        return Ok(());
    };
    let Some(bin) = std::env::var_os("POSTGRES_TEST_BIN") else {
        assert!(
            std::env::var_os("POSTGRES_TEST_REQUIRED").is_none(),
            "POSTGRES_TEST_REQUIRED is set but POSTGRES_TEST_BIN names no pg_dump"
        );
        eprintln!("POSTGRES_TEST_BIN is not set: the pg_dump round trip is skipped");
        return Ok(());
    };
    let bin = std::path::PathBuf::from(bin);
    let original = TestDatabase::create(&server)?;
    let store = original.open()?;
    let place = store.create_place("kept", &["dock".to_string()])?;
    let first = store.add_scene(scene(place.id, "summer", 3, b"jpeg bytes"))?;
    let second = store.add_scene(scene(place.id, "winter", 2, b"other bytes"))?;
    store.put_model(&model(place.id, vec![first.id, second.id]), None)?;
    let (key, key_record) = store.create_key(Role::Robot, "robot")?;
    store.put_job(&job(1_000_000, vec![place.id]))?;
    let (jobs_before, _) = store.list_jobs(None, 10)?;
    assert_eq!(jobs_before.len(), 1);

    let dir = tempfile::tempdir()?;
    let dump = dir.path().join("placerec.dump");
    let ran = std::process::Command::new(bin.join("pg_dump"))
        .args(["--format=custom", "--file"])
        .arg(&dump)
        .arg(original.conninfo())
        .output()?;
    assert!(
        ran.status.success(),
        "{}",
        String::from_utf8_lossy(&ran.stderr)
    );
    let restored = TestDatabase::create(&server)?;
    let ran = std::process::Command::new(bin.join("pg_restore"))
        .args(["--no-owner", "--exit-on-error", "--dbname"])
        .arg(restored.conninfo())
        .arg(&dump)
        .output()?;
    assert!(
        ran.status.success(),
        "{}",
        String::from_utf8_lossy(&ran.stderr)
    );
    // The original goes on taking writes; the copy is the moment of the dump.
    store.create_place("after the dump", &[])?;

    let copy = restored.open()?;
    let (places, _) = copy.list_places(None, 10)?;
    assert_eq!(places, vec![place.clone()]);
    assert_eq!(
        copy.scenes_of(place.id)?,
        vec![first.clone(), second.clone()]
    );
    for record in [&first, &second] {
        assert_eq!(
            copy.scene_descriptors(record)?,
            store.scene_descriptors(record)?
        );
        assert_eq!(
            copy.blob_hex(&record.blobs[0])?,
            store.blob_hex(&record.blobs[0])?
        );
    }
    assert_eq!(copy.get_model(place.id)?, store.get_model(place.id)?);
    assert_eq!(copy.list_jobs(None, 10)?.0, jobs_before);
    let hash = sha256(key.as_bytes());
    assert_eq!(copy.key_by_hash(&hash)?, Some(key_record.clone()));
    // Its id sequence came along: a new record does not reuse an id the copy holds.
    let fresh = copy.create_place("new", &[])?;
    assert!(
        fresh.id > key_record.id,
        "{} after {}",
        fresh.id,
        key_record.id
    );
    Ok(())
}

#[test]
fn cancels_and_the_active_jobs_agree_on_both_backends() -> TestResult {
    on_both(|db| {
        let store = db.open()?;
        let mut queued = job(store.new_job_id()?, vec![1, 2]);
        queued.state = JobState::Queued;
        store.put_job(&queued)?;
        let running = job(store.new_job_id()?, vec![3]);
        store.put_job(&running)?;
        let mut done = job(store.new_job_id()?, vec![4]);
        done.state = JobState::Succeeded;
        store.put_job(&done)?;
        let active: Vec<u64> = store.active_jobs()?.iter().map(|j| j.id).collect();
        assert_eq!(active, vec![queued.id, running.id]);

        let cancelled = store.request_cancel(queued.id)?.ok_or("queued job")?;
        assert_eq!(cancelled.state, JobState::Cancelled);
        assert!(cancelled.cancel_requested && cancelled.finished_at_ms.is_some());
        let asked = store.request_cancel(running.id)?.ok_or("running job")?;
        assert_eq!(
            asked.state,
            JobState::Running,
            "a running job stops on its node"
        );
        assert!(asked.cancel_requested);
        let finished = store.request_cancel(done.id)?.ok_or("finished job")?;
        assert_eq!(finished.state, JobState::Succeeded);
        assert!(
            !finished.cancel_requested,
            "a finished job is left as it was"
        );
        assert!(store.request_cancel(999_999)?.is_none());
        // One node: nothing to claim or follow, and a cluster lock just runs its work.
        if let Reopen::Sled(_) = db {
            assert!(!store.is_shared() && store.node().is_none());
            assert!(store.map_version()?.is_none());
            assert!(matches!(
                store.claim_job(std::time::Duration::from_secs(1)),
                Err(StoreError::Invalid(_))
            ));
            assert_eq!(store.exclusive(ClusterLock::DirtyQueue, || 7)?, 7);
        }
        drop(store);
        let reopened = db.open()?;
        assert_eq!(
            reopened.get_job(running.id)?.map(|j| j.cancel_requested),
            Some(true)
        );
        let active: Vec<u64> = reopened.active_jobs()?.iter().map(|j| j.id).collect();
        assert_eq!(active, vec![running.id]);
        Ok(())
    })
}

/// A store of `db` that names itself `node` in leases and model rows.
fn node_store(db: &TestDatabase, node: &str) -> Result<Store, StoreError> {
    Store::open_postgres(&PostgresConfig {
        node: node.to_string(),
        ..db.config()
    })
}

#[test]
fn postgres_jobs_are_claimed_once_under_a_lease_and_resumed_when_it_runs_out() -> TestResult {
    let Some(server) = postgres_server() else {
        return Ok(());
    };
    let db = TestDatabase::create(&server)?;
    let (one, two) = (node_store(&db, "node-1")?, node_store(&db, "node-2")?);
    assert!(one.is_shared());
    assert_eq!(one.node(), Some("node-1"));
    let long = std::time::Duration::from_secs(60);
    let mut ids = Vec::new();
    for _ in 0..6 {
        let mut queued = job(one.new_job_id()?, vec![1]);
        queued.state = JobState::Queued;
        one.put_job(&queued)?;
        ids.push(queued.id);
    }
    // Eight claimers on two nodes at once: every job is claimed by exactly one of them.
    let claimed: Vec<u64> = std::thread::scope(|scope| {
        let claimers: Vec<_> = (0..8)
            .map(|i| {
                let store = if i % 2 == 0 { &one } else { &two };
                scope.spawn(move || {
                    let mut mine = Vec::new();
                    while let Ok(Some(id)) = store.claim_job(long) {
                        mine.push(id);
                    }
                    mine
                })
            })
            .collect();
        claimers
            .into_iter()
            .flat_map(|c| c.join().unwrap_or_default())
            .collect()
    });
    let mut sorted = claimed.clone();
    sorted.sort_unstable();
    assert_eq!(sorted, ids, "each job claimed once");
    assert_eq!(
        one.claim_job(long)?,
        None,
        "held jobs are not claimed again"
    );

    // The holder extends its lease; the other node cannot; a cancel shows in the extension.
    let first = ids[0];
    let (holder, other) = match one.job_lease(first)? {
        Some((owner, true)) if owner == "node-1" => (&one, &two),
        Some((owner, true)) if owner == "node-2" => (&two, &one),
        lease => return Err(format!("unexpected lease {lease:?}").into()),
    };
    assert_eq!(other.renew_lease(first, long)?, None);
    assert_eq!(holder.renew_lease(first, long)?, Some(false));
    let mut running = holder.get_job(first)?.ok_or("job")?;
    running.state = JobState::Running;
    holder.put_job(&running)?;
    other.request_cancel(first)?;
    assert_eq!(holder.renew_lease(first, long)?, Some(true));

    // A running job whose lease ran out is claimed again, queued to resume, counted as resumed.
    let mut orphan = job(one.new_job_id()?, vec![2]);
    orphan.state = JobState::Queued;
    one.put_job(&orphan)?;
    let short = std::time::Duration::from_millis(200);
    assert_eq!(one.claim_job(short)?, Some(orphan.id));
    orphan.state = JobState::Running;
    one.put_job(&orphan)?;
    assert_eq!(two.claim_job(long)?, None, "the lease still runs");
    std::thread::sleep(std::time::Duration::from_millis(300));
    assert_eq!(two.claim_job(long)?, Some(orphan.id));
    let resumed = two.get_job(orphan.id)?.ok_or("job")?;
    assert_eq!((resumed.state, resumed.resumed), (JobState::Queued, 1));
    assert_eq!(
        one.renew_lease(orphan.id, long)?,
        None,
        "the first node lost it"
    );
    assert_eq!(
        one.job_lease(orphan.id)?,
        Some(("node-2".to_string(), true))
    );
    // Released, it is nobody's, and a queued job nobody holds is claimable at once.
    two.release_job(orphan.id)?;
    assert_eq!(two.job_lease(orphan.id)?, None);
    assert_eq!(one.claim_job(long)?, Some(orphan.id));
    Ok(())
}

#[test]
fn postgres_map_version_grows_with_each_change_and_is_notified() -> TestResult {
    let Some(server) = postgres_server() else {
        return Ok(());
    };
    let db = TestDatabase::create(&server)?;
    let (a, b) = (node_store(&db, "node-a")?, node_store(&db, "node-b")?);
    let mut listener = b.listen_map()?.ok_or("a listener on PostgreSQL")?;
    let quiet = std::time::Duration::from_millis(100);
    let heard = std::time::Duration::from_secs(5);
    while listener.wait(quiet)? {}
    let start = a.map_version()?.ok_or("a map version")?;
    let place = a.create_place("p", &[])?;
    let scene_id = a.add_scene(scene(place.id, "day", 1, b"raw"))?.id;
    // Places and scenes are inputs, not what queries are answered from.
    assert_eq!(a.map_version()?, Some(start));
    a.put_model(&model(place.id, vec![scene_id]), None)?;
    let after_model = a.map_version()?.ok_or("version")?;
    assert!(after_model > start);
    assert!(listener.wait(heard)?, "a model write is notified");
    // b reads what a wrote; a does not read back its own write.
    let (changed, places) = b.models_written_since(start)?;
    assert_eq!(
        changed.iter().map(|m| m.place).collect::<Vec<_>>(),
        vec![place.id]
    );
    assert_eq!(places, vec![place.id]);
    let (own, _) = a.models_written_since(start)?;
    assert!(own.is_empty(), "{own:?}");
    assert!(b.models_written_since(after_model)?.0.is_empty());

    b.put_meta_json("runtime_settings_test", &serde_json::json!({"gamma": 0.5}))?;
    let after_meta = b.map_version()?.ok_or("version")?;
    assert!(after_meta > after_model);
    assert!(listener.wait(heard)?, "a setting write is notified");
    a.delete_place(place.id)?;
    let after_delete = a.map_version()?.ok_or("version")?;
    assert!(after_delete > after_meta);
    assert!(listener.wait(heard)?, "a delete is notified");
    let (changed, places) = b.models_written_since(after_meta)?;
    assert!(changed.is_empty() && places.is_empty());
    assert!(!listener.wait(quiet)?, "nothing else was notified");

    // The cluster lock keeps two nodes' work apart.
    let inside = std::sync::atomic::AtomicBool::new(false);
    let overlapped = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|scope| {
        for store in [&a, &b, &a, &b] {
            let (inside, overlapped) = (&inside, &overlapped);
            scope.spawn(move || {
                store.exclusive(ClusterLock::DirtyQueue, || {
                    if inside.swap(true, std::sync::atomic::Ordering::SeqCst) {
                        overlapped.store(true, std::sync::atomic::Ordering::SeqCst);
                    }
                    std::thread::sleep(std::time::Duration::from_millis(30));
                    inside.store(false, std::sync::atomic::Ordering::SeqCst);
                })
            });
        }
    });
    assert!(!overlapped.load(std::sync::atomic::Ordering::SeqCst));
    Ok(())
}

#[test]
fn postgres_refuses_a_second_node_under_a_name_already_connected() -> TestResult {
    let Some(server) = postgres_server() else {
        return Ok(());
    };
    let db = TestDatabase::create(&server)?;
    let first = node_store(&db, "node-1")?;
    match node_store(&db, "node-1") {
        Err(StoreError::Invalid(why)) => assert!(why.contains("node-1"), "{why}"),
        other => panic!(
            "a second node named node-1 must be refused, got {:?}",
            other.map(|_| ())
        ),
    }
    // Another name, and the default names of stores opened side by side, are fine.
    let other = node_store(&db, "node-2")?;
    let (a, b) = (db.open()?, db.open()?);
    assert_ne!(a.node(), b.node());
    // The name is free again once its node is gone.
    drop(first);
    let again = node_store(&db, "node-1")?;
    assert_eq!(again.node(), Some("node-1"));
    drop((other, a, b));
    Ok(())
}
