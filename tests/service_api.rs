//! Integration tests of the service: the real router and store on a loopback port with a temporary data
//! directory, driven over HTTP with reqwest.

use std::collections::BTreeSet;
use std::path::Path;
use std::time::{Duration, Instant};

use placerec::api::server::{open_engine, Server};
use placerec::api::settings::Settings;
use placerec::eval::synthetic::{
    render_annotated, render_frame, standard_conditions, Condition, SynthConfig,
};
use placerec::jobs::demo::{encode_jpeg, encode_png};
use placerec::store::{JobKind, JobRecord, JobState, NewScene, Role, Store};
use reqwest::multipart::{Form, Part};
use reqwest::{Method, StatusCode};
use serde_json::{json, Value};
use std::io::{Read, Write};

// Not every helper of the checker is needed here.
#[allow(dead_code)]
#[path = "support/conformance.rs"]
mod conformance;
use conformance::{Reply, SendChecked};

type TestResult = Result<(), Box<dyn std::error::Error + Send + Sync>>;
type AnyError = Box<dyn std::error::Error + Send + Sync>;

const PROBLEM: &str = "https://placerec.dev/problems/";

#[path = "support/settings.rs"]
mod test_support_settings;
use test_support_settings::test_settings;

#[path = "support/postgres.rs"]
mod test_support_postgres;
use test_support_postgres::{postgres_server, TestDatabase};

/// The test server's settings on PostgreSQL: a fresh database (kept while the value lives);
/// `None` when no PostgreSQL server is configured (the test then checks sled only).
fn postgres_settings(dir: &Path) -> Result<Option<(Settings, TestDatabase)>, AnyError> {
    let Some(server) = postgres_server() else {
        return Ok(None);
    };
    let database = TestDatabase::create(&server)?;
    let mut settings = test_settings(dir);
    settings.storage.backend = placerec::api::settings::StorageBackend::Postgres;
    settings.storage.postgres_url = database.conninfo();
    Ok(Some((settings, database)))
}

struct Keys {
    admin: String,
    robot: String,
    query: String,
    revoked: String,
}

struct TestServer {
    server: Server,
    base: String,
    http: reqwest::Client,
}

impl TestServer {
    async fn start(settings: Settings) -> Result<(TestServer, Option<Keys>), AnyError> {
        let opened = settings.clone();
        let engine = tokio::task::spawn_blocking(move || open_engine(&opened)).await??;
        let store = engine.store();
        let keys = if store.keys()?.is_empty() {
            let (admin, _) = store.create_key(Role::Admin, "admin")?;
            let (robot, _) = store.create_key(Role::Robot, "robot")?;
            let (query, _) = store.create_key(Role::Query, "query")?;
            let (revoked, record) = store.create_key(Role::Admin, "revoked")?;
            store.revoke_key(record.id)?;
            Some(Keys {
                admin,
                robot,
                query,
                revoked,
            })
        } else {
            None
        };
        let server = Server::start_with(engine, settings).await?;
        let base = format!("http://{}", server.addr());
        let http = reqwest::Client::builder()
            .timeout(Duration::from_secs(30))
            // The server closes a connection whose request body it rejected unread (e.g. a 401 before an
            // upload); a pooled client could race that close, so every request gets its own connection.
            .pool_max_idle_per_host(0)
            .build()?;
        conformance::install(&http, &base).await?;
        Ok((TestServer { server, base, http }, keys))
    }

    fn req(&self, method: Method, path: &str, key: Option<&str>) -> reqwest::RequestBuilder {
        let mut builder = self.http.request(method, format!("{}{}", self.base, path));
        if let Some(key) = key {
            builder = builder.bearer_auth(key);
        }
        builder
    }

    async fn json(
        &self,
        method: Method,
        path: &str,
        key: &str,
        body: Value,
    ) -> Result<(StatusCode, Value), AnyError> {
        let response = self
            .req(method, path, Some(key))
            .json(&body)
            .send_checked()
            .await?;
        let status = response.status();
        let text = response.text().await?;
        Ok((status, serde_json::from_str(&text).unwrap_or(Value::Null)))
    }

    async fn get(&self, path: &str, key: &str) -> Result<(StatusCode, Value), AnyError> {
        let response = self
            .req(Method::GET, path, Some(key))
            .send_checked()
            .await?;
        let status = response.status();
        let text = response.text().await?;
        Ok((status, serde_json::from_str(&text).unwrap_or(Value::Null)))
    }

    async fn assert_alive(&self) -> TestResult {
        let response = self
            .req(Method::GET, "/healthz", None)
            .send_checked()
            .await?;
        assert_eq!(response.status(), StatusCode::OK);
        Ok(())
    }

    /// Waits until no place is dirty and no job is queued or running.
    async fn wait_trained(&self, admin: &str) -> TestResult {
        let deadline = Instant::now() + Duration::from_secs(40);
        loop {
            let (status, stats) = self.get("/v1/admin/stats", admin).await?;
            assert_eq!(status, StatusCode::OK);
            let idle = stats["store"]["dirty_places"] == 0
                && stats["jobs"]["queued"] == 0
                && stats["jobs"]["running"] == 0;
            if idle {
                return Ok(());
            }
            assert!(
                Instant::now() < deadline,
                "training did not finish: {stats}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    async fn stop(self) -> TestResult {
        self.server.shutdown().await?;
        Ok(())
    }
}

fn synth() -> SynthConfig {
    SynthConfig::default()
}

fn conditions() -> Vec<Condition> {
    standard_conditions()
}

fn png_frame(place: u64, condition: &Condition, frame: u32) -> Result<Vec<u8>, AnyError> {
    Ok(encode_png(&render_frame(
        place,
        condition,
        frame,
        &synth(),
    ))?)
}

fn jpeg_frame(place: u64, condition: &Condition, frame: u32) -> Result<Vec<u8>, AnyError> {
    Ok(encode_jpeg(&render_frame(
        place,
        condition,
        frame,
        &synth(),
    ))?)
}

fn image_part(bytes: Vec<u8>, mime: &str) -> Result<Part, AnyError> {
    Ok(Part::bytes(bytes).file_name("frame").mime_str(mime)?)
}

fn scene_form(meta: &str, frames: Vec<Vec<u8>>) -> Result<Form, AnyError> {
    let mut form = Form::new().part("meta", Part::text(meta.to_string()));
    for frame in frames {
        form = form.part("frame", image_part(frame, "image/png")?);
    }
    Ok(form)
}

async fn problem_type(response: Reply) -> Result<(StatusCode, String), AnyError> {
    let status = response.status();
    let content_type = response
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    let body: Value = serde_json::from_str(&response.text().await?).unwrap_or(Value::Null);
    assert_eq!(
        content_type, "application/problem+json",
        "status {status}: {body}"
    );
    let kind = body["type"].as_str().unwrap_or("").to_string();
    Ok((status, kind.trim_start_matches(PROBLEM).to_string()))
}

async fn create_place(ts: &TestServer, key: &str, name: &str) -> Result<u64, AnyError> {
    let (status, body) = ts
        .json(
            Method::POST,
            "/v1/places",
            key,
            json!({"name": name, "labels": ["t"]}),
        )
        .await?;
    assert_eq!(status, StatusCode::CREATED, "{body}");
    body["id"].as_u64().ok_or_else(|| "no id".into())
}

/// Uploads places 0..n under the given conditions (2 frames each); returns their ids by synthetic index.
async fn seed(ts: &TestServer, keys: &Keys, n: u64, train: &[&str]) -> Result<Vec<u64>, AnyError> {
    let all = conditions();
    let mut ids = Vec::new();
    for place in 0..n {
        let id = create_place(ts, &keys.robot, &format!("place {place}")).await?;
        let (status, _) = ts
            .json(
                Method::POST,
                &format!("/v1/places/{id}/annotations"),
                &keys.robot,
                json!({"text": format!("valve {place} leaks"), "payload": {"valve": place}}),
            )
            .await?;
        assert_eq!(status, StatusCode::CREATED);
        for name in train {
            let condition = all.iter().find(|c| c.name == *name).ok_or("condition")?;
            let frames = vec![
                png_frame(place, condition, 0)?,
                png_frame(place, condition, 1)?,
            ];
            let meta =
                json!({"condition": name, "captured_at": "2026-01-01T00:00:00Z"}).to_string();
            let response = ts
                .req(
                    Method::POST,
                    &format!("/v1/places/{id}/scenes"),
                    Some(&keys.robot),
                )
                .multipart(scene_form(&meta, frames)?)
                .send_checked()
                .await?;
            assert_eq!(response.status(), StatusCode::CREATED);
        }
        ids.push(id);
    }
    Ok(ids)
}

async fn query_jpeg(
    ts: &TestServer,
    key: &str,
    bytes: Vec<u8>,
) -> Result<(StatusCode, Value), AnyError> {
    query_body(ts, key, "top_k=3", "image/jpeg", bytes).await
}

/// `POST /v1/query?{params}` with a raw image body of type `mime`.
async fn query_body(
    ts: &TestServer,
    key: &str,
    params: &str,
    mime: &str,
    bytes: Vec<u8>,
) -> Result<(StatusCode, Value), AnyError> {
    let response = ts
        .req(Method::POST, &format!("/v1/query?{params}"), Some(key))
        .header("content-type", mime)
        .body(bytes)
        .send_checked()
        .await?;
    let status = response.status();
    Ok((
        status,
        serde_json::from_str(&response.text().await?).unwrap_or(Value::Null),
    ))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn places_crud_pagination_and_annotations() -> TestResult {
    let dir = tempfile::tempdir()?;
    let (ts, keys) = TestServer::start(test_settings(dir.path())).await?;
    let keys = keys.ok_or("keys")?;
    let mut ids = Vec::new();
    for i in 0..5 {
        ids.push(create_place(&ts, &keys.robot, &format!("p{i}")).await?);
    }
    let (status, page) = ts.get("/v1/places?limit=2", &keys.query).await?;
    assert_eq!(status, StatusCode::OK);
    let first: Vec<u64> = page["items"]
        .as_array()
        .ok_or("items")?
        .iter()
        .filter_map(|p| p["id"].as_u64())
        .collect();
    assert_eq!(first, ids[..2]);
    let cursor = page["next_cursor"].as_str().ok_or("cursor")?.to_string();
    let (_, page) = ts
        .get(&format!("/v1/places?limit=2&cursor={cursor}"), &keys.query)
        .await?;
    let second: Vec<u64> = page["items"]
        .as_array()
        .ok_or("items")?
        .iter()
        .filter_map(|p| p["id"].as_u64())
        .collect();
    assert_eq!(second, ids[2..4]);
    let (_, page) = ts
        .get(
            &format!(
                "/v1/places?limit=2&cursor={}",
                page["next_cursor"].as_str().ok_or("c")?
            ),
            &keys.query,
        )
        .await?;
    assert_eq!(page["items"].as_array().map(Vec::len), Some(1));
    assert!(page["next_cursor"].is_null());

    let id = ids[0];
    let (status, place) = ts
        .json(
            Method::PATCH,
            &format!("/v1/places/{id}"),
            &keys.robot,
            json!({"name": "renamed", "labels": ["a", "b"]}),
        )
        .await?;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(place["name"], "renamed");
    assert_eq!(place["labels"], json!(["a", "b"]));

    let region = json!({"x": 1, "y": 2, "width": 3, "height": 4});
    let (status, annotation) = ts
        .json(
            Method::POST,
            &format!("/v1/places/{id}/annotations"),
            &keys.robot,
            json!({"text": "valve 3 leaks", "payload": {"severity": 2, "tags": ["x"]}, "region": region}),
        )
        .await?;
    assert_eq!(status, StatusCode::CREATED);
    let (_, place) = ts.get(&format!("/v1/places/{id}"), &keys.query).await?;
    assert_eq!(place["annotations"][0]["text"], "valve 3 leaks");
    assert_eq!(place["annotations"][0]["payload"]["tags"], json!(["x"]));
    assert_eq!(place["annotations"][0]["region"]["width"], 3);
    let aid = annotation["id"].as_u64().ok_or("aid")?;
    let response = ts
        .req(
            Method::DELETE,
            &format!("/v1/places/{id}/annotations/{aid}"),
            Some(&keys.robot),
        )
        .send_checked()
        .await?;
    assert_eq!(response.status(), StatusCode::NO_CONTENT);
    let (_, list) = ts
        .get(&format!("/v1/places/{id}/annotations"), &keys.query)
        .await?;
    assert_eq!(list, json!([]));

    let response = ts
        .req(
            Method::DELETE,
            &format!("/v1/places/{id}"),
            Some(&keys.robot),
        )
        .send_checked()
        .await?;
    assert_eq!(response.status(), StatusCode::NO_CONTENT);
    let response = ts
        .req(Method::GET, &format!("/v1/places/{id}"), Some(&keys.query))
        .send_checked()
        .await?;
    assert_eq!(
        problem_type(response).await?,
        (StatusCode::NOT_FOUND, "not-found".to_string())
    );
    ts.stop().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn upload_train_query_unknown_gamma_and_restart() -> TestResult {
    let dir = tempfile::tempdir()?;
    let (ts, keys) = TestServer::start(test_settings(dir.path())).await?;
    let keys = keys.ok_or("keys")?;
    let ids = seed(&ts, &keys, 6, &["summer", "winter", "dusk"]).await?;
    ts.wait_trained(&keys.admin).await?;
    let all = conditions();
    let held_out = all.iter().find(|c| c.name == "autumn").ok_or("autumn")?;

    // Held-out condition, single JPEG frame: every place is recognised as itself.
    for (place, &id) in ids.iter().enumerate() {
        let (status, answer) =
            query_jpeg(&ts, &keys.query, jpeg_frame(place as u64, held_out, 0)?).await?;
        assert_eq!(status, StatusCode::OK);
        eprintln!(
            "held-out query place {place}: best {} runner-up {}",
            answer["closest"]["score"], answer["alternatives"][0]["score"]
        );
        assert_eq!(answer["status"], "match", "place {place}: {answer}");
        assert_eq!(answer["place"]["id"].as_u64(), Some(id), "{answer}");
        assert_eq!(
            answer["annotations"][0]["text"],
            format!("valve {place} leaks")
        );
        assert!(answer["place"]["template"]["condition"].is_string());
        assert!(answer["alternatives"]
            .as_array()
            .is_some_and(|a| a.len() == 2));
        assert!(answer["timing"]["total_ms"].as_f64().is_some());
    }
    // A two-frame burst as multipart.
    let form = Form::new()
        .part(
            "frame",
            image_part(jpeg_frame(2, held_out, 0)?, "image/jpeg")?,
        )
        .part(
            "frame",
            image_part(jpeg_frame(2, held_out, 1)?, "image/jpeg")?,
        );
    let response = ts
        .req(Method::POST, "/v1/query", Some(&keys.query))
        .multipart(form)
        .send_checked()
        .await?;
    assert_eq!(response.status(), StatusCode::OK);
    let answer: Value = serde_json::from_str(&response.text().await?)?;
    assert_eq!(answer["place"]["id"].as_u64(), Some(ids[2]), "{answer}");
    assert_eq!(answer["frames"], 2);

    // Unrelated images (flat grey; random noise) are unknown, not a forced guess.
    let flat = image::RgbImage::from_pixel(160, 120, image::Rgb([128, 128, 128]));
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let noise = image::RgbImage::from_fn(160, 120, |_, _| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let [a, b, c, ..] = state.to_le_bytes();
        image::Rgb([a, b, c])
    });
    for (name, img) in [("flat", flat), ("noise", noise)] {
        let (status, answer) = query_jpeg(&ts, &keys.query, encode_jpeg(&img)?).await?;
        assert_eq!(status, StatusCode::OK, "{name}: {answer}");
        assert_eq!(answer["status"], "unknown", "{name}: {answer}");
        assert!(answer["place"].is_null());
    }

    // Gamma change re-selects from stored W without a solve; the model records the new gamma.
    let (status, changed) = ts
        .json(
            Method::PUT,
            "/v1/admin/settings",
            &keys.admin,
            json!({"gamma": 0.3}),
        )
        .await?;
    assert_eq!(status, StatusCode::OK, "{changed}");
    assert_eq!(changed["settings"]["gamma"], 0.3);
    let (_, place) = ts
        .get(&format!("/v1/places/{}", ids[0]), &keys.query)
        .await?;
    assert_eq!(place["model"]["gamma"], 0.3);
    let kept_low = place["model"]["templates_kept"].as_u64().ok_or("kept")?;
    let (_, stats) = ts.get("/v1/admin/stats", &keys.admin).await?;
    // 18 scenes; a scene that repeats another of its place (lors.merge_cosine) is merged into it
    // and is no template. Every place still has at least two.
    let mut solved = 0u64;
    for &id in &ids {
        let (_, place) = ts.get(&format!("/v1/places/{id}"), &keys.query).await?;
        let merged = place["model"]["merged"].as_array().map_or(0, Vec::len) as u64;
        assert!(3 - merged >= 2, "{place}");
        solved += 3 - merged;
    }
    assert_eq!(stats["templates_total"], solved, "{stats}");
    // The top rho is at least the mean (a third of the total), so gamma = 0.3 keeps exactly one scene.
    assert_eq!(kept_low, 1, "{place}");
    assert_eq!(stats["templates_kept"], 6, "{stats}");
    assert_eq!(changed["reselected_places"], 6, "{changed}");
    let (status, _) = ts
        .json(
            Method::PUT,
            "/v1/admin/settings",
            &keys.admin,
            json!({"gamma": 1.0}),
        )
        .await?;
    assert_eq!(status, StatusCode::OK);
    let (_, stats) = ts.get("/v1/admin/stats", &keys.admin).await?;
    assert_eq!(stats["templates_kept"], solved, "{stats}");
    // Fusion: a map of one modality has nothing to weigh; pinned weights that do not fit its
    // modalities are refused naming the field, and nothing changes (gamma included).
    assert_eq!(stats["fusion"]["in_use"]["source"], "equal", "{stats}");
    assert_eq!(stats["prenormalise"], "clahe", "{stats}");
    let (status, problem) = ts
        .json(
            Method::PUT,
            "/v1/admin/settings",
            &keys.admin,
            json!({"gamma": 0.5, "fusion": {"mode": "pinned", "weights": [0.5, 0.5]}}),
        )
        .await?;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{problem}");
    assert!(
        problem["detail"]
            .as_str()
            .unwrap_or("")
            .contains("fusion.weights"),
        "{problem}"
    );
    let (status, settings) = ts.get("/v1/admin/settings", &keys.admin).await?;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(settings["gamma"], 1.0, "{settings}");
    assert_eq!(settings["fusion"]["settings"]["mode"], "off", "{settings}");
    let (status, changed) = ts
        .json(
            Method::PUT,
            "/v1/admin/settings",
            &keys.admin,
            json!({"fusion": {"mode": "learned"}}),
        )
        .await?;
    assert_eq!(status, StatusCode::OK, "{changed}");
    assert_eq!(changed["fusion"]["settings"]["mode"], "learned");
    let note = changed["fusion"]["in_use"]["note"].as_str().unwrap_or("");
    assert!(note.contains("one modality"), "{changed}");
    // The gamma change refitted the calibration on the kept templates: one per query length, each
    // with one leave-one-out sample per template (every place keeps two or more conditions), too
    // few to fit here.
    assert_eq!(stats["hub_k"], 10, "{stats}");
    let calibration = stats["calibration"].as_array().ok_or("calibration")?;
    assert!(!calibration.is_empty(), "{stats}");
    for c in calibration {
        assert_eq!(c["samples"], solved, "{c}");
        assert_eq!(c["status"], "fallback", "{c}");
        assert!(
            c["fallback"]
                .as_str()
                .is_some_and(|r| r.contains("samples")),
            "{c}"
        );
        assert!(c["min_confidence"].is_null());
    }

    // Admin retrain of some places with a lambda override runs as a job to success.
    let (status, job) = ts
        .json(
            Method::POST,
            "/v1/admin/retrain",
            &keys.admin,
            json!({"places": [ids[0], ids[1]], "lambda": 0.5}),
        )
        .await?;
    assert_eq!(status, StatusCode::ACCEPTED, "{job}");
    let job_id = job["id"].as_u64().ok_or("job id")?;
    ts.wait_trained(&keys.admin).await?;
    let (_, job) = ts
        .get(&format!("/v1/admin/jobs/{job_id}"), &keys.admin)
        .await?;
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["progress"], json!({"done": 2, "total": 2}));
    let (_, place) = ts
        .get(&format!("/v1/places/{}", ids[0]), &keys.query)
        .await?;
    assert_eq!(place["model"]["lambda"], 0.5);

    // Metrics show per-route latency histograms and index size.
    let metrics = ts
        .req(Method::GET, "/metrics", None)
        .send_checked()
        .await?
        .text()
        .await?;
    assert!(
        metrics.contains("placerec_http_request_duration_seconds_bucket"),
        "{metrics}"
    );
    assert!(metrics.contains("route=\"/v1/query\""));
    assert!(metrics.contains("placerec_index_templates"));

    // Restart on the same directory: data, keys, settings and the index survive.
    ts.stop().await?;
    let (ts, no_new_keys) = TestServer::start(test_settings(dir.path())).await?;
    assert!(no_new_keys.is_none());
    let (status, page) = ts.get("/v1/places?limit=100", &keys.query).await?;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(page["items"].as_array().map(Vec::len), Some(6));
    let (_, runtime) = ts.get("/v1/admin/settings", &keys.admin).await?;
    assert_eq!(runtime["gamma"], 1.0);
    let (status, answer) = query_jpeg(&ts, &keys.query, jpeg_frame(4, held_out, 0)?).await?;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(answer["place"]["id"].as_u64(), Some(ids[4]), "{answer}");
    let response = ts
        .req(Method::GET, "/v1/places", Some(&keys.revoked))
        .send_checked()
        .await?;
    assert_eq!(response.status(), StatusCode::UNAUTHORIZED);
    ts.stop().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn job_left_running_by_a_crash_resumes() -> TestResult {
    let dir = tempfile::tempdir()?;
    let summer = conditions().into_iter().next().ok_or("summer")?;
    let settings = test_settings(dir.path());
    let job_id;
    let place;
    {
        // What a crash mid-training leaves: scenes, a job marked running with one place done.
        let store = Store::open(dir.path())?;
        let engine_cfg = settings.descriptor.clone();
        let decode = placerec::features::DecodeLimits::default();
        let mut places = Vec::new();
        for p in 0..2 {
            let record = store.create_place(&format!("p{p}"), &[])?;
            let frame = placerec::features::decode_image(&png_frame(p, &summer, 0)?, &decode)?;
            store.add_scene(NewScene {
                place: record.id,
                condition: "summer".into(),
                captured_at: None,
                landmarks: Vec::new(),
                descriptors: vec![placerec::features::describe_frame(&frame, &engine_cfg)],
                frame_sizes: Vec::new(),
                raw_frames: Vec::new(),
                label_maps: Vec::new(),
                projection: placerec::store::Projection::Perspective,
                depth_maps: Vec::new(),
                panorama_views: None,
                location: None,
            })?;
            places.push(record.id);
        }
        job_id = store.new_job_id()?;
        place = places[1];
        store.put_job(&JobRecord {
            state: JobState::Running,
            done_places: vec![places[0]],
            started_at_ms: Some(0),
            ..JobRecord::queued(job_id, JobKind::Retrain, places.clone(), None)
        })?;
    }
    let (ts, keys) = TestServer::start(settings).await?;
    let keys = keys.ok_or("keys")?;
    ts.wait_trained(&keys.admin).await?;
    let (_, job) = ts
        .get(&format!("/v1/admin/jobs/{job_id}"), &keys.admin)
        .await?;
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["resumed"], 1);
    assert_eq!(job["progress"]["done"], 2);
    let (_, trained) = ts.get(&format!("/v1/places/{place}"), &keys.query).await?;
    assert!(trained["model"].is_object(), "{trained}");
    ts.stop().await
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xffff_ffffu32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xedb8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// A PNG signature and IHDR claiming `width x height`, followed by a tiny (bogus) IDAT.
fn png_bomb(width: u32, height: u32) -> Vec<u8> {
    let mut out = vec![0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];
    let mut chunk = |kind: &[u8; 4], data: &[u8]| {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let mut body = kind.to_vec();
        body.extend_from_slice(data);
        out.extend_from_slice(&body);
        out.extend_from_slice(&crc32(&body).to_be_bytes());
    };
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&width.to_be_bytes());
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    chunk(b"IHDR", &ihdr);
    chunk(b"IDAT", &[0x78, 0x9c, 0x03, 0x00]);
    chunk(b"IEND", &[]);
    out
}

/// A baseline JPEG header claiming `width x height` (SOF0 up to SOS, no real scan data).
fn jpeg_bomb(width: u16, height: u16) -> Vec<u8> {
    let mut out = vec![0xff, 0xd8];
    out.extend_from_slice(&[0xff, 0xdb, 0x00, 0x43, 0x00]);
    out.extend_from_slice(&[1u8; 64]);
    out.extend_from_slice(&[0xff, 0xc0, 0x00, 0x0b, 0x08]);
    out.extend_from_slice(&height.to_be_bytes());
    out.extend_from_slice(&width.to_be_bytes());
    out.extend_from_slice(&[0x01, 0x01, 0x11, 0x00]);
    out.extend_from_slice(&[0xff, 0xda, 0x00, 0x08, 0x01, 0x01, 0x00, 0x00, 0x3f, 0x00]);
    out.extend_from_slice(&[0u8; 16]);
    out.extend_from_slice(&[0xff, 0xd9]);
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_requests_get_problems_and_the_server_stays_up() -> TestResult {
    let dir = tempfile::tempdir()?;
    hostile_requests_on(test_settings(dir.path())).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_requests_get_problems_on_postgres_too() -> TestResult {
    let dir = tempfile::tempdir()?;
    match postgres_settings(dir.path())? {
        Some((settings, _database)) => hostile_requests_on(settings).await,
        None => Ok(()),
    }
}

async fn hostile_requests_on(settings: Settings) -> TestResult {
    let (ts, keys) = TestServer::start(settings).await?;
    let keys = keys.ok_or("keys")?;
    let id = create_place(&ts, &keys.robot, "target").await?;
    let summer = conditions().into_iter().next().ok_or("summer")?;
    let good_png = png_frame(0, &summer, 0)?;
    let q = Some(keys.query.as_str());
    let r = Some(keys.robot.as_str());
    let scenes = format!("/v1/places/{id}/scenes");
    // Another place with one stored scene, for references that name the wrong place or frame.
    let other = create_place(&ts, &keys.robot, "other").await?;
    let stored = ts
        .req(Method::POST, &format!("/v1/places/{other}/scenes"), r)
        .multipart(scene_form(
            "{\"condition\": \"summer\"}",
            vec![good_png.clone()],
        )?)
        .send_checked()
        .await?;
    assert_eq!(stored.status(), StatusCode::CREATED);
    let stored: Value = serde_json::from_str(&stored.text().await?)?;
    let other_scene = stored["id"].as_u64().ok_or("scene id")?;
    let (width, height) = (
        stored["frame_sizes"][0]["width"].as_u64().ok_or("width")?,
        stored["frame_sizes"][0]["height"]
            .as_u64()
            .ok_or("height")?,
    );
    let annotate = |place: u64, body: Value| {
        ts.req(Method::POST, &format!("/v1/places/{place}/annotations"), r)
            .json(&body)
    };
    let upload_meta = |meta: Value| -> Result<reqwest::RequestBuilder, AnyError> {
        Ok(ts
            .req(Method::POST, &scenes, r)
            .multipart(scene_form(&meta.to_string(), vec![good_png.clone()])?))
    };
    let landmark = |frame: u32, x: u64, label: &str| json!({"label": label, "frame": frame, "x": x, "y": 0, "width": 4, "height": 4});

    let raw = |content_type: &str, body: Vec<u8>| {
        ts.req(Method::POST, "/v1/query", q)
            .header("content-type", content_type)
            .body(body)
    };
    let non_utf8 = b"{\"name\": \"bad \xff\xfe label\"}".to_vec();
    let cases: Vec<(&str, reqwest::RequestBuilder, StatusCode, &str)> = vec![
        (
            "empty image",
            raw("image/jpeg", Vec::new()),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-image",
        ),
        (
            "truncated png",
            raw("image/png", good_png[..good_png.len() / 3].to_vec()),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-image",
        ),
        (
            "corrupt bytes",
            raw("image/png", vec![0x5a; 4000]),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-image",
        ),
        (
            "png bomb",
            raw("image/png", png_bomb(100_000, 100_000)),
            StatusCode::UNPROCESSABLE_ENTITY,
            "image-too-large",
        ),
        (
            "jpeg bomb",
            raw("image/jpeg", jpeg_bomb(65_000, 65_000)),
            StatusCode::UNPROCESSABLE_ENTITY,
            "image-too-large",
        ),
        (
            "body over limit",
            raw("image/png", vec![0u8; 3 * 1024 * 1024]),
            StatusCode::PAYLOAD_TOO_LARGE,
            "payload-too-large",
        ),
        (
            "wrong content type",
            raw("text/plain", b"hello".to_vec()),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported-media-type",
        ),
        (
            "no content type",
            ts.req(Method::POST, "/v1/query", q).body(good_png.clone()),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported-media-type",
        ),
        (
            "too many query frames",
            ts.req(Method::POST, "/v1/query", q).multipart(
                Form::new()
                    .part("frame", image_part(good_png.clone(), "image/png")?)
                    .part("frame", image_part(good_png.clone(), "image/png")?)
                    .part("frame", image_part(good_png.clone(), "image/png")?),
            ),
            StatusCode::UNPROCESSABLE_ENTITY,
            "too-many-frames",
        ),
        (
            "too many upload frames",
            ts.req(Method::POST, &scenes, r).multipart(scene_form(
                "{\"condition\": \"x\"}",
                vec![good_png.clone(), good_png.clone(), good_png.clone()],
            )?),
            StatusCode::UNPROCESSABLE_ENTITY,
            "too-many-frames",
        ),
        (
            "upload with corrupt frame",
            ts.req(Method::POST, &scenes, r)
                .multipart(scene_form("{\"condition\": \"x\"}", vec![vec![1, 2, 3]])?),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-image",
        ),
        (
            "upload without meta",
            ts.req(Method::POST, &scenes, r)
                .multipart(Form::new().part("frame", image_part(good_png.clone(), "image/png")?)),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "upload with malformed meta",
            ts.req(Method::POST, &scenes, r)
                .multipart(scene_form("{\"condition\": ", vec![good_png.clone()])?),
            StatusCode::BAD_REQUEST,
            "malformed-json",
        ),
        (
            "upload meta with unknown field",
            ts.req(Method::POST, &scenes, r).multipart(scene_form(
                "{\"condition\": \"x\", \"weather\": 1}",
                vec![good_png.clone()],
            )?),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "upload meta not UTF-8",
            ts.req(Method::POST, &scenes, r).multipart(
                Form::new()
                    .part(
                        "meta",
                        Part::bytes(b"{\"condition\": \"\xff\xfe\"}".to_vec()),
                    )
                    .part("frame", image_part(good_png.clone(), "image/png")?),
            ),
            StatusCode::BAD_REQUEST,
            "malformed-json",
        ),
        (
            "upload frame of wrong type",
            ts.req(Method::POST, &scenes, r).multipart(
                Form::new()
                    .part("meta", Part::text("{\"condition\": \"x\"}"))
                    .part("frame", image_part(good_png.clone(), "text/html")?),
            ),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported-media-type",
        ),
        (
            "upload not multipart",
            ts.req(Method::POST, &scenes, r)
                .header("content-type", "image/png")
                .body(good_png.clone()),
            StatusCode::BAD_REQUEST,
            "bad-request",
        ),
        (
            "upload to unknown place",
            ts.req(Method::POST, "/v1/places/987654321/scenes", r)
                .multipart(scene_form(
                    "{\"condition\": \"x\"}",
                    vec![good_png.clone()],
                )?),
            StatusCode::NOT_FOUND,
            "not-found",
        ),
        (
            "malformed json",
            ts.req(Method::POST, "/v1/places", r)
                .header("content-type", "application/json")
                .body("{\"name\": "),
            StatusCode::BAD_REQUEST,
            "malformed-json",
        ),
        (
            "non-UTF-8 label",
            ts.req(Method::POST, "/v1/places", r)
                .header("content-type", "application/json")
                .body(non_utf8),
            StatusCode::BAD_REQUEST,
            "malformed-json",
        ),
        (
            "oversized json",
            ts.req(Method::POST, "/v1/places", r)
                .json(&json!({"name": "x".repeat(100 * 1024)})),
            StatusCode::PAYLOAD_TOO_LARGE,
            "payload-too-large",
        ),
        (
            "json wrong content type",
            ts.req(Method::POST, "/v1/places", r)
                .header("content-type", "text/plain")
                .body("{\"name\": \"x\"}"),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported-media-type",
        ),
        (
            "unknown field",
            ts.req(Method::POST, "/v1/places", r)
                .json(&json!({"name": "x", "colour": "red"})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "empty name",
            ts.req(Method::POST, "/v1/places", r)
                .json(&json!({"name": "  "})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "unknown id",
            ts.req(Method::GET, "/v1/places/987654321", q),
            StatusCode::NOT_FOUND,
            "not-found",
        ),
        (
            "malformed id",
            ts.req(Method::GET, "/v1/places/abc", q),
            StatusCode::BAD_REQUEST,
            "invalid-id",
        ),
        (
            "negative id",
            ts.req(Method::GET, "/v1/places/-1", q),
            StatusCode::BAD_REQUEST,
            "invalid-id",
        ),
        (
            "malformed cursor",
            ts.req(Method::GET, "/v1/places?cursor=zz", q),
            StatusCode::BAD_REQUEST,
            "bad-request",
        ),
        (
            "unknown query parameter",
            ts.req(Method::GET, "/v1/places?colour=1", q),
            StatusCode::BAD_REQUEST,
            "bad-request",
        ),
        (
            "top_k zero",
            raw("image/png", good_png.clone()).query(&[("top_k", "0")]),
            StatusCode::BAD_REQUEST,
            "bad-request",
        ),
        (
            "unknown job",
            ts.req(Method::GET, "/v1/admin/jobs/987654321", Some(&keys.admin)),
            StatusCode::NOT_FOUND,
            "not-found",
        ),
        (
            "bad gamma",
            ts.req(Method::PUT, "/v1/admin/settings", Some(&keys.admin))
                .json(&json!({"gamma": 1.5})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "payload a number",
            annotate(id, json!({"text": "t", "payload": 5})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "payload null",
            annotate(id, json!({"text": "t", "payload": null})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "payload a number in a new place",
            ts.req(Method::POST, "/v1/places", r)
                .json(&json!({"name": "x", "annotations": [{"text": "t", "payload": [1]}]})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "region names an unknown scene",
            annotate(id, json!({"text": "t", "region": {"scene": 987654321, "x": 0, "y": 0, "width": 4, "height": 4}})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "region names another place's scene",
            annotate(id, json!({"text": "t", "region": {"scene": other_scene, "x": 0, "y": 0, "width": 4, "height": 4}})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "region names a frame the scene lacks",
            annotate(other, json!({"text": "t", "region": {"scene": other_scene, "frame": 1, "x": 0, "y": 0, "width": 4, "height": 4}})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "region leaves its frame",
            annotate(other, json!({"text": "t", "region": {"scene": other_scene, "x": width - 2, "y": 0, "width": 4, "height": height}})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "region is empty",
            annotate(other, json!({"text": "t", "region": {"scene": other_scene, "x": 0, "y": 0, "width": 0, "height": 4}})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "new place's region names a scene",
            ts.req(Method::POST, "/v1/places", r).json(&json!({"name": "x",
                "annotations": [{"text": "t", "region": {"scene": other_scene, "x": 0, "y": 0, "width": 4, "height": 4}}]})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "landmark names a frame the upload lacks",
            upload_meta(json!({"condition": "x", "landmarks": [landmark(7, 0, "sign")]}))?,
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "landmark leaves its frame",
            upload_meta(json!({"condition": "x", "landmarks": [landmark(0, width - 1, "sign")]}))?,
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "landmark box with NaN (JSON has none: a syntax error)",
            ts.req(Method::POST, &scenes, r).multipart(scene_form(
                r#"{"condition": "x", "landmarks": [{"box": [NaN, 0, 4, 4]}]}"#,
                vec![good_png.clone()],
            )?),
            StatusCode::BAD_REQUEST,
            "malformed-json",
        ),
        (
            "landmark box beyond f64",
            ts.req(Method::POST, &scenes, r).multipart(scene_form(
                r#"{"condition": "x", "landmarks": [{"box": [1e999, 0, 4, 4]}]}"#,
                vec![good_png.clone()],
            )?),
            StatusCode::BAD_REQUEST,
            "malformed-json",
        ),
        (
            "landmark box with three values",
            upload_meta(json!({"condition": "x", "landmarks": [{"box": [0, 0, 4]}]}))?,
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "landmark box leaves its frame",
            upload_meta(json!({"condition": "x", "landmarks": [{"box": [width as f64 - 2.5, 0, 4, 4], "label": "sign"}]}))?,
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "landmark box with a negative width",
            upload_meta(json!({"condition": "x", "landmarks": [{"box": [0, 0, -4, 4]}]}))?,
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "landmark given as box and as x, y, width, height",
            upload_meta(json!({"condition": "x", "landmarks": [{"box": [0, 0, 4, 4], "x": 0, "y": 0, "width": 4, "height": 4}]}))?,
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "landmark without a box",
            upload_meta(json!({"condition": "x", "landmarks": [{"label": "sign"}]}))?,
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "landmark label of 5 KB",
            upload_meta(json!({"condition": "x", "landmarks": [landmark(0, 0, &"s".repeat(5000))]}))?,
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "captured_at of 5 KB",
            upload_meta(json!({"condition": "x", "captured_at": "2".repeat(5000)}))?,
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "retrain lists a place three times",
            ts.req(Method::POST, "/v1/admin/retrain", Some(&keys.admin))
                .json(&json!({"places": [other, other, other]})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-body",
        ),
        (
            "limit zero",
            ts.req(Method::GET, "/v1/places?limit=0", q),
            StatusCode::BAD_REQUEST,
            "bad-request",
        ),
        (
            "no route",
            ts.req(Method::GET, "/v2/nothing", q),
            StatusCode::NOT_FOUND,
            "no-route",
        ),
        (
            "wrong method",
            ts.req(Method::PUT, "/v1/query", q),
            StatusCode::METHOD_NOT_ALLOWED,
            "method-not-allowed",
        ),
    ];
    for (name, request, status, kind) in cases {
        let response = request.send_checked().await?;
        let got = problem_type(response).await?;
        assert_eq!(got, (status, kind.to_string()), "case {name}");
        ts.assert_alive().await?;
    }
    // Nothing was stored by the rejected requests.
    let (_, scenes) = ts
        .get(&format!("/v1/places/{id}/scenes"), &keys.query)
        .await?;
    assert_eq!(scenes, json!([]));
    for place in [id, other] {
        let (_, annotations) = ts
            .get(&format!("/v1/places/{place}/annotations"), &keys.query)
            .await?;
        assert_eq!(annotations, json!([]), "place {place}");
    }
    let (_, places) = ts.get("/v1/places", &keys.query).await?;
    assert_eq!(places["items"].as_array().map(Vec::len), Some(2));
    let (_, jobs) = ts.get("/v1/admin/jobs", &keys.admin).await?;
    // The only jobs are the debouncer's for the one stored scene: the refused retrain queued none.
    assert!(
        jobs["items"]
            .as_array()
            .ok_or("jobs")?
            .iter()
            .all(|j| j["kind"] == "dirty"),
        "{jobs}"
    );
    // A valid region and payload on the same scene are taken, and the payload reads back as an object.
    let (status, made) = ts
        .json(
            Method::POST,
            &format!("/v1/places/{other}/annotations"),
            &keys.robot,
            json!({"text": "valve", "region": {"scene": other_scene, "x": 0, "y": 0, "width": width, "height": height}}),
        )
        .await?;
    assert_eq!(status, StatusCode::CREATED, "{made}");
    assert_eq!(made["payload"], json!({}));
    // The auth scheme is matched without regard to case.
    let lower = ts
        .req(Method::GET, "/v1/places", None)
        .header("authorization", format!("bearer {}", keys.query))
        .send_checked()
        .await?;
    assert_eq!(lower.status(), StatusCode::OK);
    ts.stop().await
}

/// Sends a request head and one body byte, then stalls; returns the (blocking) stream.
fn png_of(image: &image::DynamicImage) -> Result<Vec<u8>, AnyError> {
    let mut out = std::io::Cursor::new(Vec::new());
    image.write_to(&mut out, image::ImageFormat::Png)?;
    Ok(out.into_inner())
}

/// Waits for job `id` to end; returns its record.
async fn wait_job(ts: &TestServer, admin: &str, id: u64) -> Result<Value, AnyError> {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let (status, job) = ts.get(&format!("/v1/admin/jobs/{id}"), admin).await?;
        assert_eq!(status, StatusCode::OK);
        if job["state"] != "queued" && job["state"] != "running" {
            return Ok(job);
        }
        assert!(Instant::now() < deadline, "job did not finish: {job}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// `PUT /v1/admin/settings` with `body`.
async fn put_settings(
    ts: &TestServer,
    admin: &str,
    body: Value,
) -> Result<(StatusCode, Value), AnyError> {
    ts.json(Method::PUT, "/v1/admin/settings", admin, body)
        .await
}

/// The stats entry of one re-rank mode.
fn rerank_stats<'a>(stats: &'a Value, mode: &str) -> Result<&'a Value, AnyError> {
    stats["rerank"]
        .as_array()
        .and_then(|modes| modes.iter().find(|m| m["mode"] == mode))
        .ok_or_else(|| format!("no {mode} in {stats}").into())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rerank_modes_are_trained_by_a_job_answer_with_timing_and_survive_a_restart() -> TestResult
{
    let dir = tempfile::tempdir()?;
    let (ts, keys) = TestServer::start(test_settings(dir.path())).await?;
    let keys = keys.ok_or("keys")?;
    let ids = seed(&ts, &keys, 6, &["summer", "winter", "dusk"]).await?;
    // One place also carries label maps, so the hierarchical phase trains a pixel classifier.
    let labelled = create_place(&ts, &keys.robot, "labelled").await?;
    for condition in &conditions()[..2] {
        let frame = render_annotated(20, condition, 0, &synth());
        // Boxes as [x, y, w, h], one unlabelled with fractions, one of a transient class.
        let meta = json!({"condition": condition.name, "landmarks": [
            {"box": [10.5, 20.0, 8.2, 6.0]},
            {"box": [1, 2, 30, 40], "label": "car", "frame": 0},
        ]});
        let form = scene_form(&meta.to_string(), vec![encode_png(&frame.image)?])?.part(
            "labels",
            Part::bytes(png_of(&image::DynamicImage::ImageLuma8(frame.labels))?)
                .file_name("labels")
                .mime_str("image/png")?,
        );
        let response = ts
            .req(
                Method::POST,
                &format!("/v1/places/{labelled}/scenes"),
                Some(&keys.robot),
            )
            .multipart(form)
            .send_checked()
            .await?;
        assert_eq!(response.status(), StatusCode::CREATED);
        let scene: Value = serde_json::from_str(&response.text().await?)?;
        assert_eq!(
            scene["landmarks"],
            json!([
                {"frame": 0, "x": 10, "y": 20, "width": 9, "height": 6},
                {"frame": 0, "x": 1, "y": 2, "width": 30, "height": 40, "label": "car"},
            ]),
            "a fractional box is stored as the whole pixels it touches"
        );
    }
    ts.wait_trained(&keys.admin).await?;
    let held_out = conditions()
        .into_iter()
        .find(|c| c.name == "autumn")
        .ok_or("autumn")?;
    let (_, answer) = query_jpeg(&ts, &keys.query, jpeg_frame(2, &held_out, 0)?).await?;
    assert_eq!(answer["timing"]["rerank"], "none", "{answer}");
    assert_eq!(answer["timing"]["reranked_places"], 0);

    // Bad values are refused.
    for bad in [
        json!({"rerank_shortlist": 0}),
        json!({"rerank_shortlist": 51}),
    ] {
        let (status, body) = put_settings(&ts, &keys.admin, bad).await?;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{body}");
    }
    let (status, _) = put_settings(&ts, &keys.admin, json!({"rerank": "bogus"})).await?;
    assert!(status.is_client_error());

    let places = ids.len() as u64 + 1;
    for mode in ["halge", "hierarchical"] {
        let (status, changed) = put_settings(&ts, &keys.admin, json!({"rerank": mode})).await?;
        assert_eq!(status, StatusCode::OK, "{changed}");
        assert_eq!(changed["settings"]["rerank"], mode);
        let job = changed["rerank_job"]
            .as_u64()
            .ok_or("a retrain is queued")?;
        let job = wait_job(&ts, &keys.admin, job).await?;
        assert_eq!(job["state"], "succeeded", "{job}");
        assert_eq!(job["rerank"]["mode"], mode, "{job}");
        assert_eq!(job["rerank"]["done"], places, "{job}");
        assert_eq!(job["rerank"]["total"], places, "{job}");
        assert!(
            job["rerank"]["finished_at_ms"].as_i64() >= job["rerank"]["started_at_ms"].as_i64(),
            "{job}"
        );
        assert!(job["rerank"]["started_at_ms"].as_i64() >= job["started_at_ms"].as_i64());
        let without = job["rerank"]["without_model"].as_u64().ok_or("count")?;
        for (place, &id) in ids.iter().enumerate() {
            let (status, answer) =
                query_jpeg(&ts, &keys.query, jpeg_frame(place as u64, &held_out, 0)?).await?;
            assert_eq!(status, StatusCode::OK);
            let timing = &answer["timing"];
            assert_eq!(timing["rerank"], mode, "{answer}");
            assert!(timing["reranked_places"].as_u64() >= Some(1), "{answer}");
            assert!(timing["rerank_ms"].as_f64() > Some(0.0), "{answer}");
            if mode == "halge" {
                // The first stage gets these right, and HALGE adds to its score.
                assert_eq!(answer["closest"]["id"].as_u64(), Some(id), "{answer}");
            }
        }
        let (_, stats) = ts.get("/v1/admin/stats", &keys.admin).await?;
        let entry = rerank_stats(&stats, mode)?;
        assert_eq!(entry["selected"], true, "{stats}");
        assert_eq!(entry["measured"], "memory");
        assert_eq!(entry["places"].as_u64(), Some(places - without), "{stats}");
        let per_place = entry["bytes_per_place"].as_u64().ok_or("bytes")?;
        assert!(per_place > 0, "{stats}");
        if mode == "halge" {
            assert!(
                per_place <= 16 * 1024,
                "HALGE adds {per_place} bytes a place"
            );
        }
    }
    let (_, stats) = ts.get("/v1/admin/stats", &keys.admin).await?;
    assert_eq!(rerank_stats(&stats, "halge")?["measured"], "stored");
    assert!(rerank_stats(&stats, "halge")?["places"].as_u64() >= Some(6));

    // The models are stored: after a restart the second stage answers before any job.
    ts.stop().await?;
    let (ts, _) = TestServer::start(test_settings(dir.path())).await?;
    let (_, answer) = query_jpeg(&ts, &keys.query, jpeg_frame(3, &held_out, 0)?).await?;
    assert_eq!(answer["timing"]["rerank"], "hierarchical", "{answer}");
    let (status, changed) = put_settings(&ts, &keys.admin, json!({"rerank": "none"})).await?;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(changed["rerank_job"], Value::Null);
    let (_, answer) = query_jpeg(&ts, &keys.query, jpeg_frame(3, &held_out, 0)?).await?;
    assert_eq!(answer["timing"]["rerank"], "none", "{answer}");
    assert_eq!(answer["place"]["id"].as_u64(), Some(ids[3]), "{answer}");
    ts.stop().await
}

/// An upload form of one frame plus one `part` (PNG) per map.
fn scene_form_with(
    meta: &str,
    frame: &[u8],
    part: &'static str,
    maps: Vec<Vec<u8>>,
) -> Result<Form, AnyError> {
    let mut form = scene_form(meta, vec![frame.to_vec()])?;
    for map in maps {
        form = form.part(
            part,
            Part::bytes(map).file_name(part).mime_str("image/png")?,
        );
    }
    Ok(form)
}

fn scene_upload(ts: &TestServer, place: u64, key: &str, form: Form) -> reqwest::RequestBuilder {
    ts.req(
        Method::POST,
        &format!("/v1/places/{place}/scenes"),
        Some(key),
    )
    .multipart(form)
}

/// The response is a 422 whose detail contains `needle`.
async fn assert_unprocessable(response: Reply, what: &str, needle: &str) -> Result<(), AnyError> {
    assert_eq!(
        response.status(),
        StatusCode::UNPROCESSABLE_ENTITY,
        "{what}"
    );
    let body: Value = serde_json::from_str(&response.text().await?)?;
    let detail = body["detail"].as_str().unwrap_or_default();
    assert!(detail.contains(needle), "{what}: {detail}");
    Ok(())
}

#[tokio::test]
async fn label_maps_are_checked_against_their_frames_and_stored() -> TestResult {
    let dir = tempfile::tempdir()?;
    let (ts, keys) = TestServer::start(test_settings(dir.path())).await?;
    let keys = keys.ok_or("keys")?;
    let place = create_place(&ts, &keys.robot, "labelled").await?;
    let summer = &conditions()[0];
    let frame = render_annotated(3, summer, 0, &synth());
    let frame_png = encode_png(&frame.image)?;
    let labels_png = png_of(&image::DynamicImage::ImageLuma8(frame.labels.clone()))?;
    let (width, height) = frame.labels.dimensions();
    let upload = |labels: Vec<Vec<u8>>| -> Result<reqwest::RequestBuilder, AnyError> {
        let meta = json!({"condition": "summer"}).to_string();
        let form = scene_form_with(&meta, &frame_png, "labels", labels)?;
        Ok(scene_upload(&ts, place, &keys.robot, form))
    };
    let small = png_of(&image::DynamicImage::ImageLuma8(image::GrayImage::new(
        width / 2,
        height,
    )))?;
    let rgb = png_of(&image::DynamicImage::ImageRgb8(image::RgbImage::new(
        width, height,
    )))?;
    let mut unknown = frame.labels.clone();
    unknown.put_pixel(5, 7, image::Luma([200]));
    let unknown = png_of(&image::DynamicImage::ImageLuma8(unknown))?;
    for (what, labels, needle) in [
        (
            "wrong size",
            vec![small],
            "labels[0] (frame 0): the label map is",
        ),
        ("colour PNG", vec![rgb], "must be an 8-bit gray PNG"),
        ("unknown class id", vec![unknown], "class id 200 at (5, 7)"),
        (
            "two maps for one frame",
            vec![labels_png.clone(), labels_png.clone()],
            "label maps for 1 frames",
        ),
        ("not a PNG", vec![b"not an image".to_vec()], "not a PNG"),
    ] {
        let response = upload(labels)?.send_checked().await?;
        assert_unprocessable(response, what, needle).await?;
    }
    // Nothing of the refused uploads was stored.
    let (status, scenes) = ts
        .get(&format!("/v1/places/{place}/scenes"), &keys.query)
        .await?;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(scenes.as_array().map(Vec::len), Some(0));

    let response = upload(vec![labels_png.clone()])?.send_checked().await?;
    assert_eq!(response.status(), StatusCode::CREATED);
    let scene: Value = serde_json::from_str(&response.text().await?)?;
    let hashes = scene["label_maps"].as_array().ok_or("label_maps")?;
    assert_eq!(hashes.len(), 1);
    use sha2::Digest;
    assert_eq!(
        hashes[0].as_str(),
        Some(hex::encode(sha2::Sha256::digest(&labels_png)).as_str())
    );
    // Without label maps the scene lists none.
    let response = upload(Vec::new())?.send_checked().await?;
    assert_eq!(response.status(), StatusCode::CREATED);
    let plain: Value = serde_json::from_str(&response.text().await?)?;
    assert_eq!(plain["label_maps"].as_array().map(Vec::len), Some(0));
    ts.stop().await?;
    Ok(())
}

/// `POST /v1/query?{params}` with a PNG body.
async fn query_png(
    ts: &TestServer,
    key: &str,
    params: &str,
    bytes: Vec<u8>,
) -> Result<(StatusCode, Value), AnyError> {
    query_body(ts, key, params, "image/png", bytes).await
}

fn wrapped(d: f32) -> f32 {
    let r = d.rem_euclid(360.0);
    if r > 180.0 {
        r - 360.0
    } else {
        r
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn panorama_places_answer_turned_panoramas_and_phone_frames_with_a_heading() -> TestResult {
    use placerec::eval::synthetic_panorama::{render_panorama, Direction, PanoramaConfig};
    use placerec::features::panorama::perspective_from_panorama;
    use placerec::features::Frame;
    let dir = tempfile::tempdir()?;
    let (ts, keys) = TestServer::start(test_settings(dir.path())).await?;
    let keys = keys.ok_or("keys")?;
    let cfg = PanoramaConfig::default();
    let conditions = conditions();
    let by_name = |name: &str| conditions.iter().find(|c| c.name == name).cloned();
    let (summer, winter, autumn) = (
        by_name("summer").ok_or("summer")?,
        by_name("winter").ok_or("winter")?,
        by_name("autumn").ok_or("autumn")?,
    );
    // Before any panorama place: a panorama query is unknown, and says why.
    let first = render_panorama(0, &autumn, Direction::Reverse, &cfg)?;
    let (status, answer) = query_png(
        &ts,
        &keys.query,
        "projection=equirectangular",
        encode_png(&first.image)?,
    )
    .await?;
    assert_eq!(status, StatusCode::OK, "{answer}");
    assert_eq!(answer["reason"], "no_panorama_places", "{answer}");

    let to_png = |f: &Frame| -> Result<Vec<u8>, AnyError> {
        let img = image::RgbImage::from_fn(f.width, f.height, |x, y| {
            image::Rgb(std::array::from_fn(|c| {
                (f.sample(x, y, c as u8) * 255.0).round().clamp(0.0, 255.0) as u8
            }))
        });
        encode_png(&img).map_err(Into::into)
    };
    let places = 8u64;
    let mut ids = Vec::new();
    // Scene id -> yaw of its panorama.
    let mut yaw_of_scene = std::collections::HashMap::new();
    for p in 0..places {
        let place = create_place(&ts, &keys.robot, &format!("crossing {p}")).await?;
        ids.push(place);
        for condition in [&summer, &winter] {
            let panorama = render_panorama(p, condition, Direction::Forward, &cfg)?;
            let depth = png_of(&image::DynamicImage::ImageLuma16(panorama.depth_mm.clone()))?;
            let meta = json!({"condition": condition.name, "projection": "equirectangular"});
            let form = scene_form_with(
                &meta.to_string(),
                &encode_png(&panorama.image)?,
                "depth",
                vec![depth],
            )?;
            let response = scene_upload(&ts, place, &keys.robot, form)
                .send_checked()
                .await?;
            assert_eq!(response.status(), StatusCode::CREATED);
            let scene: Value = serde_json::from_str(&response.text().await?)?;
            let id = scene["id"].as_u64().ok_or("scene id")?;
            yaw_of_scene.insert(id, panorama.pose.yaw_deg);
            // The same robot's forward camera: a 60-degree frame of the panorama's centre.
            let frame = placerec::features::decode_image(
                &encode_png(&panorama.image)?,
                &Default::default(),
            )?;
            let forward = perspective_from_panorama(&frame, 0.0, 60.0, 320, 240)?;
            let meta = json!({"condition": format!("{} camera", condition.name)});
            let form = scene_form(&meta.to_string(), vec![to_png(&forward)?])?;
            let response = scene_upload(&ts, place, &keys.robot, form)
                .send_checked()
                .await?;
            assert_eq!(response.status(), StatusCode::CREATED);
        }
    }
    ts.wait_trained(&keys.admin).await?;
    let (_, stats) = ts.get("/v1/admin/stats", &keys.admin).await?;
    let panorama = &stats["panorama"];
    assert_eq!(panorama["places"], places, "{panorama}");
    assert!(panorama["templates"].as_u64().ok_or("templates")? >= places);
    assert!(panorama["bytes_per_place"].as_u64().ok_or("bytes")? > 0);
    let in_use = &panorama["fomp"]["in_use"];
    assert_eq!(in_use["source"], "learned", "{in_use}");
    let sum = |v: &Value| -> f64 {
        v.as_array()
            .map_or(0.0, |a| a.iter().filter_map(Value::as_f64).sum())
    };
    assert_eq!(in_use["view_weights"].as_array().map(Vec::len), Some(18));
    assert!(
        (sum(&in_use["view_weights"]) - 1.0).abs() < 1e-3,
        "{in_use}"
    );
    assert!(
        (sum(&in_use["modality_weights"]) - 1.0).abs() < 1e-3,
        "{in_use}"
    );
    assert_eq!(in_use["modalities"], json!(["hog", "depth-hog"]));

    // Driven the other way in another season, without depth: found, with the heading against
    // the template it names.
    let (mut found, mut ranked_first, mut wrong) = (0, 0, 0);
    let mut heading_errors = Vec::new();
    let mut phones = Vec::new();
    for (p, &place) in ids.iter().enumerate() {
        let query = render_panorama(p as u64, &autumn, Direction::Reverse, &cfg)?;
        let png = encode_png(&query.image)?;
        let (status, answer) = query_png(
            &ts,
            &keys.query,
            "projection=equirectangular&top_k=3",
            png.clone(),
        )
        .await?;
        assert_eq!(status, StatusCode::OK, "{answer}");
        assert_eq!(answer["timing"]["scan"], "panorama", "{answer}");
        if answer["closest"]["id"] == place {
            ranked_first += 1;
        }
        if answer["status"] == "match" && answer["place"]["id"] != place {
            wrong += 1;
        }
        if answer["place"]["id"] == place {
            found += 1;
            let scene = answer["place"]["template"]["scene"]
                .as_u64()
                .ok_or("scene")?;
            assert_eq!(answer["place"]["heading_template"], scene);
            assert_eq!(answer["place"]["heading_resolution_deg"], 20.0);
            let heading = answer["place"]["heading_deg"].as_f64().ok_or("heading")? as f32;
            let want = wrapped(query.pose.yaw_deg - yaw_of_scene[&scene]);
            heading_errors.push(wrapped(heading - want).abs());
        }
        // A 60-degree phone frame where the robot's summer panorama was taken, looking where
        // its forward camera looked (the template index finds the place from that camera's
        // frame; the heading comes from placing the frame on the place's panorama).
        let summer_panorama = render_panorama(p as u64, &summer, Direction::Forward, &cfg)?;
        let frame = placerec::features::decode_image(
            &encode_png(&summer_panorama.image)?,
            &Default::default(),
        )?;
        let phone = perspective_from_panorama(&frame, 0.0, 60.0, 320, 240)?;
        phones.push((place, summer_panorama.pose.yaw_deg, phone));
    }
    // The same queries from an RGB-D robot: with their depth maps they rank on depth too.
    let depth_query = |panorama: &placerec::eval::synthetic_panorama::Panorama,
                       depth: Vec<u8>|
     -> Result<reqwest::RequestBuilder, AnyError> {
        let form = Form::new()
            .part(
                "frame",
                image_part(encode_png(&panorama.image)?, "image/png")?,
            )
            .part(
                "depth",
                Part::bytes(depth)
                    .file_name("depth")
                    .mime_str("image/png")?,
            );
        Ok(ts
            .req(
                Method::POST,
                "/v1/query?projection=equirectangular",
                Some(&keys.query),
            )
            .multipart(form))
    };
    let (mut found_with_depth, mut wrong_with_depth) = (0, 0);
    for (p, &place) in ids.iter().enumerate() {
        let query = render_panorama(p as u64, &autumn, Direction::Reverse, &cfg)?;
        let depth = png_of(&image::DynamicImage::ImageLuma16(query.depth_mm.clone()))?;
        let response = depth_query(&query, depth)?.send_checked().await?;
        assert_eq!(response.status(), StatusCode::OK);
        let answer: Value = serde_json::from_str(&response.text().await?)?;
        match (answer["status"].as_str(), answer["place"]["id"] == place) {
            (Some("match"), true) => found_with_depth += 1,
            (Some("match"), false) => wrong_with_depth += 1,
            _ => {}
        }
    }
    assert!(
        found_with_depth >= found && found_with_depth >= 7,
        "with depth {found_with_depth}, without {found}"
    );
    assert_eq!(wrong_with_depth, 0);
    let eight_bit = png_of(&image::DynamicImage::ImageLuma8(image::GrayImage::new(
        cfg.width, cfg.height,
    )))?;
    let response = depth_query(&first, eight_bit)?.send_checked().await?;
    assert_unprocessable(
        response,
        "8-bit query depth",
        "depth: must be a 16-bit gray PNG",
    )
    .await?;
    assert!(ranked_first >= 7, "{ranked_first} of {places} ranked first");
    assert!(found >= 5, "{found} of {places} turned panoramas accepted");
    assert_eq!(wrong, 0, "no wrong place is accepted");
    heading_errors.sort_by(f32::total_cmp);
    let median = heading_errors[heading_errors.len() / 2];
    assert!(median <= 20.0, "heading errors {heading_errors:?}");

    // A phone frame is answered by the template index; a match on a panorama place carries the
    // heading of the frame's centre, found by placing it on the matched panorama.
    let mut phone_errors = Vec::new();
    for (place, yaw, phone) in &phones {
        let (status, answer) = query_png(&ts, &keys.query, "fov_deg=60", to_png(phone)?).await?;
        assert_eq!(status, StatusCode::OK, "{answer}");
        assert_ne!(answer["timing"]["scan"], "panorama");
        if answer["place"]["id"] == *place {
            let scene = answer["place"]["heading_template"]
                .as_u64()
                .ok_or("heading scene")?;
            assert_eq!(answer["place"]["heading_resolution_deg"], 20.0);
            let heading = answer["place"]["heading_deg"].as_f64().ok_or("heading")? as f32;
            phone_errors.push(wrapped(heading - wrapped(yaw - yaw_of_scene[&scene])).abs());
        }
    }
    assert!(
        phone_errors.len() >= 6,
        "phone frames matched: {phone_errors:?}"
    );
    // Without depth a 60-degree slice of a road looks much the same forwards and backwards, so
    // the placement is checked up to that turn (docs/eval "FOMP in the service").
    let up_to_a_turn: Vec<f32> = phone_errors.iter().map(|e| e.min(180.0 - e)).collect();
    assert!(
        up_to_a_turn.iter().all(|e| *e <= 20.0),
        "phone heading errors {phone_errors:?}"
    );

    // Bad query fields are 422s naming the field.
    let png = encode_png(&first.image)?;
    for (params, needle) in [
        ("fov_deg=0", "fov_deg: 0 is outside (0, 360]"),
        ("fov_deg=400", "fov_deg: 400 is outside (0, 360]"),
        (
            "projection=equirectangular&fov_deg=90",
            "fov_deg: applies to perspective frames",
        ),
    ] {
        let response = ts
            .req(
                Method::POST,
                &format!("/v1/query?{params}"),
                Some(&keys.query),
            )
            .header("content-type", "image/png")
            .body(png.clone())
            .send_checked()
            .await?;
        assert_unprocessable(response, params, needle).await?;
    }
    let four_by_three = encode_png(&render_frame(1, &summer, 0, &synth()))?;
    let response = ts
        .req(
            Method::POST,
            "/v1/query?projection=equirectangular",
            Some(&keys.query),
        )
        .header("content-type", "image/png")
        .body(four_by_three)
        .send_checked()
        .await?;
    assert_unprocessable(response, "a 4:3 panorama query", "frame 0 (projection)").await?;

    // Pinning and resetting the weights.
    let (status, body) = put_settings(
        &ts,
        &keys.admin,
        json!({"fomp": {"mode": "pinned", "views": vec![1.0; 12], "modalities": [1.0, 0.0]}}),
    )
    .await?;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{body}");
    assert!(
        body["detail"]
            .as_str()
            .unwrap_or_default()
            .contains("fomp: views"),
        "{body}"
    );
    let mut pinned_views = vec![0.0; 18];
    pinned_views[3] = 1.0;
    let (status, body) = put_settings(
        &ts,
        &keys.admin,
        json!({"fomp": {"mode": "pinned", "views": pinned_views, "modalities": [1.0, 0.0]}}),
    )
    .await?;
    assert_eq!(status, StatusCode::OK, "{body}");
    assert_eq!(body["fomp"]["in_use"]["source"], "pinned", "{body}");
    assert_eq!(body["fomp"]["in_use"]["view_weights"][3], 1.0, "{body}");
    let (status, body) =
        put_settings(&ts, &keys.admin, json!({"fomp": {"mode": "learned"}})).await?;
    assert_eq!(status, StatusCode::OK, "{body}");
    assert_eq!(
        body["fomp"]["in_use"], *in_use,
        "reset to the learned weights"
    );

    // After a restart the panorama index and its weights are back.
    ts.stop().await?;
    let (ts, _) = TestServer::start(test_settings(dir.path())).await?;
    let (_, stats) = ts.get("/v1/admin/stats", &keys.admin).await?;
    assert_eq!(stats["panorama"]["places"], places);
    assert_eq!(stats["panorama"]["fomp"]["in_use"], *in_use);
    ts.stop().await?;
    Ok(())
}

#[tokio::test]
async fn panoramas_and_depth_maps_are_checked_and_stored() -> TestResult {
    use placerec::eval::synthetic_panorama::{render_panorama, Direction, PanoramaConfig};
    let dir = tempfile::tempdir()?;
    let (ts, keys) = TestServer::start(test_settings(dir.path())).await?;
    let keys = keys.ok_or("keys")?;
    let place = create_place(&ts, &keys.robot, "crossing").await?;
    let cfg = PanoramaConfig {
        width: 288,
        height: 72,
        ..PanoramaConfig::default()
    };
    let panorama = render_panorama(4, &conditions()[0], Direction::Forward, &cfg)?;
    let frame_png = encode_png(&panorama.image)?;
    let depth_png = png_of(&image::DynamicImage::ImageLuma16(panorama.depth_mm.clone()))?;
    let perspective_png = encode_png(&render_frame(4, &conditions()[0], 0, &synth()))?;
    let panorama_meta = json!({"condition": "summer", "projection": "equirectangular"}).to_string();
    let upload = |meta: &str,
                  frame: &[u8],
                  depth: Vec<Vec<u8>>|
     -> Result<reqwest::RequestBuilder, AnyError> {
        let form = scene_form_with(meta, frame, "depth", depth)?;
        Ok(scene_upload(&ts, place, &keys.robot, form))
    };
    let small = png_of(&image::DynamicImage::ImageLuma16(image::ImageBuffer::new(
        144, 72,
    )))?;
    let eight_bit = png_of(&image::DynamicImage::ImageLuma8(image::GrayImage::new(
        288, 72,
    )))?;
    for (what, meta, frame, depth, needle) in [
        (
            "a 4:3 frame as a panorama",
            panorama_meta.as_str(),
            &perspective_png,
            Vec::new(),
            "frame 0 (meta.projection): a panorama of 160x120 is impossible",
        ),
        (
            "depth of the wrong size",
            panorama_meta.as_str(),
            &frame_png,
            vec![small],
            "depth[0] (frame 0): the depth map is 144x72, its frame 288x72",
        ),
        (
            "8-bit depth",
            panorama_meta.as_str(),
            &frame_png,
            vec![eight_bit],
            "depth[0] (frame 0): must be a 16-bit gray PNG",
        ),
        (
            "two depth maps for one frame",
            panorama_meta.as_str(),
            &frame_png,
            vec![depth_png.clone(), depth_png.clone()],
            "2 depth maps for 1 frames",
        ),
        (
            "depth that is not a PNG",
            panorama_meta.as_str(),
            &frame_png,
            vec![b"not an image".to_vec()],
            "depth[0] (frame 0): not a PNG",
        ),
        (
            "an unknown projection",
            r#"{"condition": "summer", "projection": "fisheye"}"#,
            &frame_png,
            Vec::new(),
            "meta: unknown variant `fisheye`",
        ),
    ] {
        let response = upload(meta, frame, depth)?.send_checked().await?;
        assert_unprocessable(response, what, needle).await?;
    }
    let (status, scenes) = ts
        .get(&format!("/v1/places/{place}/scenes"), &keys.query)
        .await?;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(scenes.as_array().map(Vec::len), Some(0), "nothing stored");

    let response = upload(&panorama_meta, &frame_png, vec![depth_png.clone()])?
        .send_checked()
        .await?;
    assert_eq!(response.status(), StatusCode::CREATED);
    let scene: Value = serde_json::from_str(&response.text().await?)?;
    assert_eq!(scene["projection"], "equirectangular");
    use sha2::Digest;
    let hash = hex::encode(sha2::Sha256::digest(&depth_png));
    assert_eq!(scene["depth_maps"], json!([hash]));
    let id = scene["id"].as_u64().ok_or("id")?;
    let (status, stored) = ts
        .get(&format!("/v1/places/{place}/scenes/{id}"), &keys.query)
        .await?;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(stored["projection"], "equirectangular");
    assert_eq!(stored["depth_maps"], json!([hash]));
    // A perspective scene without depth says so.
    let response = upload(r#"{"condition": "winter"}"#, &perspective_png, Vec::new())?
        .send_checked()
        .await?;
    assert_eq!(response.status(), StatusCode::CREATED);
    let plain: Value = serde_json::from_str(&response.text().await?)?;
    assert_eq!(plain["projection"], "perspective");
    assert_eq!(plain["depth_maps"], json!([]));
    ts.stop().await?;
    Ok(())
}

fn trickle(addr: std::net::SocketAddr, key: &str) -> Result<std::net::TcpStream, AnyError> {
    let mut stream = std::net::TcpStream::connect(addr)?;
    let head = format!(
        "POST /v1/query HTTP/1.1\r\nHost: localhost\r\nAuthorization: Bearer {key}\r\nContent-Type: image/png\r\nContent-Length: 100000\r\n\r\n"
    );
    stream.write_all(head.as_bytes())?;
    stream.write_all(&[0x89])?;
    stream.set_read_timeout(Some(Duration::from_secs(10)))?;
    Ok(stream)
}

/// Reads a response head from a blocking stream.
fn read_head(mut stream: std::net::TcpStream) -> Result<String, AnyError> {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 1024];
    loop {
        let n = stream.read(&mut chunk)?;
        if n == 0 {
            break;
        }
        buf.extend_from_slice(&chunk[..n]);
        if buf.windows(4).any(|w| w == b"\r\n\r\n") {
            break;
        }
    }
    Ok(String::from_utf8_lossy(&buf).into_owned())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_client_times_out_and_full_queue_sheds_load() -> TestResult {
    let dir = tempfile::tempdir()?;
    let mut settings = test_settings(dir.path());
    settings.limits.request_timeout_ms = 1_000;
    settings.limits.query_concurrency = 1;
    settings.limits.query_queue = 0;
    let (ts, keys) = TestServer::start(settings).await?;
    let keys = keys.ok_or("keys")?;
    let started = Instant::now();
    let stream = trickle(ts.server.addr(), &keys.query)?;
    tokio::time::sleep(Duration::from_millis(200)).await;
    // The trickling query holds the only query slot: the next one is shed with 503 + Retry-After.
    let summer = conditions().into_iter().next().ok_or("summer")?;
    let response = ts
        .req(Method::POST, "/v1/query", Some(&keys.query))
        .header("content-type", "image/png")
        .body(png_frame(0, &summer, 0)?)
        .send_checked()
        .await?;
    assert_eq!(
        response
            .headers()
            .get("retry-after")
            .and_then(|v| v.to_str().ok()),
        Some("1")
    );
    assert_eq!(
        problem_type(response).await?,
        (StatusCode::SERVICE_UNAVAILABLE, "overloaded".to_string())
    );
    let head = tokio::task::spawn_blocking(move || read_head(stream)).await??;
    assert!(head.starts_with("HTTP/1.1 408"), "{head}");
    assert!(started.elapsed() < Duration::from_secs(5));
    // The slot is free again.
    let response = ts
        .req(Method::POST, "/v1/query", Some(&keys.query))
        .header("content-type", "image/png")
        .body(png_frame(0, &summer, 0)?)
        .send_checked()
        .await?;
    assert_eq!(response.status(), StatusCode::OK);
    ts.stop().await
}

#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Debug)]
enum Need {
    Public,
    Query,
    Robot,
    Admin,
}

/// Every route: method, OpenAPI path, needed role.
const ROUTES: &[(&str, &str, Need)] = &[
    ("get", "/healthz", Need::Public),
    ("get", "/readyz", Need::Public),
    ("get", "/metrics", Need::Public),
    ("get", "/openapi.json", Need::Public),
    ("get", "/v1/places", Need::Query),
    ("post", "/v1/places", Need::Robot),
    ("get", "/v1/places/{id}", Need::Query),
    ("patch", "/v1/places/{id}", Need::Robot),
    ("delete", "/v1/places/{id}", Need::Robot),
    ("get", "/v1/places/{id}/annotations", Need::Query),
    ("post", "/v1/places/{id}/annotations", Need::Robot),
    (
        "delete",
        "/v1/places/{id}/annotations/{annotation}",
        Need::Robot,
    ),
    (
        "patch",
        "/v1/places/{id}/annotations/{annotation}",
        Need::Robot,
    ),
    ("get", "/v1/places/{id}/scenes", Need::Query),
    ("post", "/v1/places/{id}/scenes", Need::Robot),
    ("get", "/v1/places/{id}/scenes/{scene}", Need::Query),
    (
        "get",
        "/v1/places/{id}/scenes/{scene}/frames/{frame}",
        Need::Query,
    ),
    (
        "get",
        "/v1/places/{id}/scenes/{scene}/frames/{frame}/thumbnail",
        Need::Query,
    ),
    ("get", "/v1/whoami", Need::Query),
    ("post", "/v1/query", Need::Query),
    ("post", "/v1/admin/retrain", Need::Admin),
    ("get", "/v1/admin/settings", Need::Admin),
    ("put", "/v1/admin/settings", Need::Admin),
    ("get", "/v1/admin/gamma-preview", Need::Admin),
    ("get", "/v1/admin/calibration", Need::Admin),
    ("get", "/v1/admin/gamma-evaluation", Need::Admin),
    ("get", "/v1/admin/jobs", Need::Admin),
    ("get", "/v1/admin/jobs/events", Need::Admin),
    ("get", "/v1/admin/jobs/{id}", Need::Admin),
    ("post", "/v1/admin/jobs/{id}/cancel", Need::Admin),
    ("get", "/v1/admin/stats", Need::Admin),
    ("get", "/v1/admin/keys", Need::Admin),
    ("post", "/v1/admin/keys", Need::Admin),
    ("delete", "/v1/admin/keys/{id}", Need::Admin),
];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn role_matrix_and_openapi_cover_every_route() -> TestResult {
    let dir = tempfile::tempdir()?;
    role_matrix_on(test_settings(dir.path())).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn role_matrix_holds_on_postgres_too() -> TestResult {
    let dir = tempfile::tempdir()?;
    match postgres_settings(dir.path())? {
        Some((settings, _database)) => role_matrix_on(settings).await,
        None => Ok(()),
    }
}

async fn role_matrix_on(settings: Settings) -> TestResult {
    let (ts, keys) = TestServer::start(settings).await?;
    let keys = keys.ok_or("keys")?;
    let summer = conditions().into_iter().next().ok_or("summer")?;
    let png = png_frame(1, &summer, 0)?;
    let place = create_place(&ts, &keys.admin, "matrix").await?;
    let response = ts
        .req(
            Method::POST,
            &format!("/v1/places/{place}/scenes"),
            Some(&keys.admin),
        )
        .multipart(scene_form(
            "{\"condition\": \"summer\"}",
            vec![png.clone()],
        )?)
        .send_checked()
        .await?;
    let scene: Value = serde_json::from_str(&response.text().await?)?;
    let scene = scene["id"].as_u64().ok_or("scene id")?;
    let (_, job) = ts
        .json(Method::POST, "/v1/admin/retrain", &keys.admin, json!({}))
        .await?;
    let job = job["id"].as_u64().ok_or("job id")?;

    let callers: [(&str, Option<&str>, Option<Need>); 6] = [
        ("no key", None, None),
        (
            "wrong key",
            Some("prk_0000000000000000000000000000000000000000000000000000000000000000"),
            None,
        ),
        ("revoked key", Some(keys.revoked.as_str()), None),
        ("query", Some(keys.query.as_str()), Some(Need::Query)),
        ("robot", Some(keys.robot.as_str()), Some(Need::Robot)),
        ("admin", Some(keys.admin.as_str()), Some(Need::Admin)),
    ];
    for &(method, path, need) in ROUTES {
        for &(caller, key, role) in &callers {
            // Fresh targets for destructive routes, so every allowed call can succeed.
            let victim = create_place(&ts, &keys.admin, "victim").await?;
            let (_, annotation) = ts
                .json(
                    Method::POST,
                    &format!("/v1/places/{victim}/annotations"),
                    &keys.admin,
                    json!({"text": "t"}),
                )
                .await?;
            let annotation = annotation["id"].as_u64().ok_or("annotation id")?;
            let (_, spare_key) = ts
                .json(
                    Method::POST,
                    "/v1/admin/keys",
                    &keys.admin,
                    json!({"role": "query"}),
                )
                .await?;
            let spare_key = spare_key["id"].as_u64().ok_or("key id")?;
            let concrete = match path {
                "/v1/places/{id}" if method == "get" || method == "patch" => {
                    format!("/v1/places/{place}")
                }
                "/v1/places/{id}" => format!("/v1/places/{victim}"),
                "/v1/places/{id}/annotations/{annotation}" => {
                    format!("/v1/places/{victim}/annotations/{annotation}")
                }
                "/v1/places/{id}/scenes/{scene}" => format!("/v1/places/{place}/scenes/{scene}"),
                "/v1/places/{id}/scenes/{scene}/frames/{frame}" => {
                    format!("/v1/places/{place}/scenes/{scene}/frames/0")
                }
                "/v1/places/{id}/scenes/{scene}/frames/{frame}/thumbnail" => {
                    format!("/v1/places/{place}/scenes/{scene}/frames/0/thumbnail")
                }
                "/v1/admin/gamma-preview" => "/v1/admin/gamma-preview?gamma=0.5".to_string(),
                "/v1/admin/jobs/{id}" | "/v1/admin/jobs/{id}/cancel" => {
                    path.replace("{id}", &job.to_string())
                }
                "/v1/admin/keys/{id}" => format!("/v1/admin/keys/{spare_key}"),
                other => other.replace("{id}", &place.to_string()),
            };
            let http_method = Method::from_bytes(method.to_uppercase().as_bytes())?;
            let mut request = ts.req(http_method, &concrete, key);
            request = match (method, path) {
                ("post", "/v1/places") => request.json(&json!({"name": "new"})),
                ("patch", "/v1/places/{id}/annotations/{annotation}") => {
                    request.json(&json!({"text": "edited"}))
                }
                ("patch", _) => request.json(&json!({"labels": ["x"]})),
                ("post", "/v1/places/{id}/annotations") => request.json(&json!({"text": "note"})),
                ("post", "/v1/places/{id}/scenes") => request.multipart(scene_form(
                    "{\"condition\": \"summer\"}",
                    vec![png.clone()],
                )?),
                ("post", "/v1/query") => request
                    .header("content-type", "image/png")
                    .body(png.clone()),
                ("post", "/v1/admin/retrain") => request.json(&json!({"places": [place]})),
                ("put", "/v1/admin/settings") => request.json(&json!({"threshold": 0.5})),
                ("post", "/v1/admin/keys") => request.json(&json!({"role": "robot", "label": "m"})),
                _ => request,
            };
            // The event stream never ends: only its status is read.
            let status = if path == "/v1/admin/jobs/events" {
                request.send().await?.status()
            } else {
                request.send_checked().await?.status()
            };
            let expected = match (need, role) {
                (Need::Public, _) => "2xx",
                (_, None) => "401",
                (need, Some(role)) if role < need => "403",
                _ => "2xx",
            };
            let got = if status.is_success() {
                "2xx".to_string()
            } else {
                status.as_str().to_string()
            };
            assert_eq!(got, expected, "{method} {path} as {caller}: {status}");
        }
    }

    // The OpenAPI document: served == openapi/openapi.json, and it lists exactly these routes.
    let served = ts
        .req(Method::GET, "/openapi.json", None)
        .send_checked()
        .await?
        .text()
        .await?;
    let file_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi/openapi.json");
    if std::env::var_os("UPDATE_OPENAPI").is_some() {
        std::fs::write(&file_path, &served)?;
    }
    let file = std::fs::read_to_string(&file_path).map_err(|e| {
        format!(
            "{}: {e} (regenerate: UPDATE_OPENAPI=1 cargo test --test service_api)",
            file_path.display()
        )
    })?;
    assert!(
        file == served,
        "openapi/openapi.json differs from /openapi.json; regenerate with UPDATE_OPENAPI=1"
    );
    let doc: Value = serde_json::from_str(&served)?;
    assert_eq!(doc["openapi"], "3.1.0");
    let mut documented = BTreeSet::new();
    for (path, item) in doc["paths"].as_object().ok_or("paths")? {
        for method in item.as_object().ok_or("item")?.keys() {
            documented.insert((method.clone(), path.clone()));
        }
    }
    let routed: BTreeSet<(String, String)> = ROUTES
        .iter()
        .map(|(m, p, _)| (m.to_string(), p.to_string()))
        .collect();
    assert_eq!(documented, routed);
    // The document's roles are the ones the matrix above just observed.
    for &(method, path, need) in ROUTES {
        let expected = match need {
            Need::Public => "public",
            Need::Query => "query",
            Need::Robot => "robot",
            Need::Admin => "admin",
        };
        assert_eq!(
            doc["paths"][path][method]["x-required-role"], expected,
            "{method} {path}"
        );
    }
    // Every response above went through the schema check.
    assert!(conformance::checked() >= ROUTES.len() * 6);
    ts.stop().await
}

/// Reads server-sent `job` events until one satisfies `done` (or the deadline passes).
async fn read_job_events(
    response: reqwest::Response,
    done: impl Fn(&Value) -> bool,
) -> Result<Vec<Value>, AnyError> {
    let mut response = response;
    let mut buffer = String::new();
    let mut events = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    while Instant::now() < deadline {
        let Some(chunk) = tokio::time::timeout(Duration::from_secs(20), response.chunk()).await??
        else {
            break;
        };
        buffer.push_str(std::str::from_utf8(&chunk)?);
        while let Some(end) = buffer.find("\n\n") {
            let block: String = buffer.drain(..end + 2).collect();
            let mut name = "";
            let mut data = String::new();
            for line in block.lines() {
                if let Some(v) = line.strip_prefix("event:") {
                    name = v.trim();
                } else if let Some(v) = line.strip_prefix("data:") {
                    data.push_str(v.trim_start());
                }
            }
            if name == "job" {
                let job: Value = serde_json::from_str(&data)?;
                let finished = done(&job);
                events.push(job);
                if finished {
                    return Ok(events);
                }
            }
        }
    }
    Err(format!("no finishing job event within the deadline; saw {events:?}").into())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn console_routes_serve_frames_search_edit_preview_and_stream_jobs() -> TestResult {
    let dir = tempfile::tempdir()?;
    let (ts, keys) = TestServer::start(test_settings(dir.path())).await?;
    let keys = keys.ok_or("keys")?;

    // The page and its assets are public, embedded and locked to the server's own origin.
    let page = ts.req(Method::GET, "/", None).send().await?;
    assert_eq!(page.status(), StatusCode::OK);
    let csp = page
        .headers()
        .get("content-security-policy")
        .ok_or("csp")?
        .to_str()?
        .to_string();
    assert!(csp.contains("script-src 'self'"), "{csp}");
    let etag = page.headers().get("etag").ok_or("etag")?.clone();
    assert!(page.text().await?.contains("/console/console.js"));
    let again = ts
        .req(Method::GET, "/", None)
        .header("if-none-match", etag)
        .send()
        .await?;
    assert_eq!(again.status(), StatusCode::NOT_MODIFIED);
    for asset in ["console.js", "console.css"] {
        let response = ts
            .req(Method::GET, &format!("/console/{asset}"), None)
            .send()
            .await?;
        assert_eq!(response.status(), StatusCode::OK, "{asset}");
        assert!(!response.bytes().await?.is_empty(), "{asset}");
    }
    let missing = ts
        .req(Method::GET, "/console/../Cargo.toml", None)
        .send()
        .await?;
    assert_eq!(missing.status(), StatusCode::NOT_FOUND);

    // whoami names each key's role.
    for (key, role) in [
        (&keys.query, "query"),
        (&keys.robot, "robot"),
        (&keys.admin, "admin"),
    ] {
        let (status, me) = ts.get("/v1/whoami", key).await?;
        assert_eq!(status, StatusCode::OK);
        assert_eq!(me["role"], role);
    }

    // Search: by name or label, ignoring case, paginated like the full list.
    let ids = seed(&ts, &keys, 3, &["summer", "winter"]).await?;
    for name in ["Pump room", "pump hall", "Gate"] {
        create_place(&ts, &keys.robot, name).await?;
    }
    let (_, first) = ts.get("/v1/places?q=PUMP&limit=1", &keys.query).await?;
    assert_eq!(first["items"].as_array().ok_or("items")?.len(), 1);
    assert_eq!(first["items"][0]["name"], "Pump room");
    let cursor = first["next_cursor"].as_str().ok_or("cursor")?;
    let (_, second) = ts
        .get(
            &format!("/v1/places?q=pump&limit=1&cursor={cursor}"),
            &keys.query,
        )
        .await?;
    assert_eq!(second["items"][0]["name"], "pump hall");
    assert!(second["next_cursor"].is_null(), "{second}");
    let (_, by_label) = ts.get("/v1/places?q=t&limit=100", &keys.query).await?;
    assert_eq!(by_label["items"].as_array().ok_or("items")?.len(), 6);
    let long = "x".repeat(300);
    let (status, _) = ts.get(&format!("/v1/places?q={long}"), &keys.query).await?;
    assert_eq!(status, StatusCode::BAD_REQUEST);

    // Frames come back byte for byte with a strong ETag, thumbnails small, 304 on a match.
    let place = ids[0];
    let (_, scenes) = ts
        .get(&format!("/v1/places/{place}/scenes"), &keys.query)
        .await?;
    let scene = scenes[0]["id"].as_u64().ok_or("scene")?;
    let summer = conditions().into_iter().next().ok_or("summer")?;
    let uploaded = png_frame(0, &summer, 1)?;
    let frame_path = format!("/v1/places/{place}/scenes/{scene}/frames/1");
    let frame = ts
        .req(Method::GET, &frame_path, Some(&keys.query))
        .send_checked()
        .await?;
    assert_eq!(frame.status(), StatusCode::OK);
    assert_eq!(frame.headers()["content-type"], "image/png");
    let frame_etag = frame.headers()["etag"].clone();
    assert_eq!(frame.bytes(), uploaded.as_slice());
    let cached = ts
        .req(Method::GET, &frame_path, Some(&keys.query))
        .header("if-none-match", frame_etag)
        .send_checked()
        .await?;
    assert_eq!(cached.status(), StatusCode::NOT_MODIFIED);
    let thumb = ts
        .req(
            Method::GET,
            &format!("{frame_path}/thumbnail"),
            Some(&keys.query),
        )
        .send_checked()
        .await?;
    assert_eq!(thumb.headers()["content-type"], "image/jpeg");
    let thumb = image::load_from_memory(thumb.bytes())?;
    assert_eq!(thumb.width().max(thumb.height()), 160);
    let missing = format!("/v1/places/{place}/scenes/{scene}/frames/2");
    assert_get_problem(&ts, &missing, &keys.query, "not-found").await?;

    // Annotations are edited in place; "region": null removes the region, a bad one is refused.
    let (_, list) = ts
        .get(&format!("/v1/places/{place}/annotations"), &keys.query)
        .await?;
    let annotation = list[0]["id"].as_u64().ok_or("annotation")?;
    let path = format!("/v1/places/{place}/annotations/{annotation}");
    let region = json!({"scene": scene, "frame": 0, "x": 10, "y": 12, "width": 30, "height": 20});
    let (status, edited) = ts
        .json(
            Method::PATCH,
            &path,
            &keys.robot,
            json!({"text": "valve 0 fixed", "region": region}),
        )
        .await?;
    assert_eq!(status, StatusCode::OK, "{edited}");
    assert_eq!(edited["text"], "valve 0 fixed");
    assert_eq!(edited["payload"], json!({"valve": 0}));
    assert_eq!(edited["region"]["x"], 10);
    let (_, place_view) = ts.get(&format!("/v1/places/{place}"), &keys.query).await?;
    assert_eq!(place_view["annotations"][0]["region"]["width"], 30);
    let (status, cleared) = ts
        .json(Method::PATCH, &path, &keys.robot, json!({"region": null}))
        .await?;
    assert_eq!(status, StatusCode::OK);
    assert!(cleared["region"].is_null());
    assert_eq!(cleared["text"], "valve 0 fixed");
    let outside = json!({"region": {"scene": scene, "x": 0, "y": 0, "width": 5000, "height": 5}});
    let (status, _) = ts.json(Method::PATCH, &path, &keys.robot, outside).await?;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    let (status, _) = ts
        .json(Method::PATCH, &path, &keys.query, json!({"text": "no"}))
        .await?;
    assert_eq!(status, StatusCode::FORBIDDEN);
    let (status, _) = ts
        .json(
            Method::PATCH,
            &format!("/v1/places/{place}/annotations/999999"),
            &keys.robot,
            json!({"text": "no"}),
        )
        .await?;
    assert_eq!(status, StatusCode::NOT_FOUND);

    // Live job events: a retrain is seen from queued to succeeded on one open stream.
    ts.wait_trained(&keys.admin).await?;
    let stream = ts
        .req(Method::GET, "/v1/admin/jobs/events", Some(&keys.admin))
        .send()
        .await?;
    assert_eq!(stream.status(), StatusCode::OK);
    assert!(stream.headers()["content-type"]
        .to_str()?
        .starts_with("text/event-stream"));
    let (status, job) = ts
        .json(Method::POST, "/v1/admin/retrain", &keys.admin, json!({}))
        .await?;
    assert_eq!(status, StatusCode::ACCEPTED, "{job}");
    let job_id = job["id"].clone();
    let events =
        read_job_events(stream, |j| j["id"] == job_id && j["state"] == "succeeded").await?;
    let last = events.last().ok_or("events")?;
    assert_eq!(last["progress"]["done"], last["progress"]["total"]);

    // The gamma preview predicts what saving that gamma keeps, and changes nothing itself.
    let (status, preview) = ts
        .get("/v1/admin/gamma-preview?gamma=0.3", &keys.admin)
        .await?;
    assert_eq!(status, StatusCode::OK, "{preview}");
    assert_eq!(preview["places"], 3);
    let curve = preview["curve"].as_array().ok_or("curve")?;
    assert_eq!(curve.len(), 20);
    let kept: Vec<u64> = curve
        .iter()
        .map(|p| p["templates_kept"].as_u64().unwrap_or(0))
        .collect();
    assert!(kept.windows(2).all(|w| w[0] <= w[1]), "{kept:?}");
    let (_, settings) = ts.get("/v1/admin/settings", &keys.admin).await?;
    assert_eq!(preview["gamma_now"], settings["gamma"]);
    let predicted = preview["templates_kept"].as_u64().ok_or("kept")?;
    // The preview is only worth testing where the gamma changes something.
    assert!(predicted < preview["templates_kept_now"].as_u64().ok_or("now")?);
    put_settings(&ts, &keys.admin, json!({"gamma": 0.3})).await?;
    let mut kept_after = 0;
    for id in &ids {
        let (_, p) = ts.get(&format!("/v1/places/{id}"), &keys.query).await?;
        kept_after += p["model"]["templates_kept"].as_u64().ok_or("model")?;
    }
    assert_eq!(kept_after, predicted);
    for bad in ["0", "1.5", "nan", "x"] {
        let (status, _) = ts
            .get(&format!("/v1/admin/gamma-preview?gamma={bad}"), &keys.admin)
            .await?;
        assert_eq!(status, StatusCode::BAD_REQUEST, "gamma={bad}");
    }

    // The map's self-evaluation: recall never falls as the confidence bar drops.
    let (status, calibration) = ts.get("/v1/admin/calibration", &keys.admin).await?;
    assert_eq!(status, StatusCode::OK);
    for curve in calibration["curves"].as_array().ok_or("curves")? {
        let recall: Vec<f64> = curve["points"]
            .as_array()
            .ok_or("points")?
            .iter()
            .map(|p| p["recall"].as_f64().unwrap_or(-1.0))
            .collect();
        assert!(recall.windows(2).all(|w| w[0] <= w[1]), "{recall:?}");
        assert!(recall.iter().all(|r| (0.0..=1.0).contains(r)));
    }

    // The self-evaluation at smaller gammas: the same queries at every gamma, up to the one in
    // use, where it is the calibration's own single-frame leave-one-out accuracy.
    put_settings(&ts, &keys.admin, json!({"gamma": 0.9})).await?;
    let (status, evaluation) = ts.get("/v1/admin/gamma-evaluation", &keys.admin).await?;
    assert_eq!(status, StatusCode::OK, "{evaluation}");
    let points = evaluation["points"].as_array().ok_or("points")?;
    let last = points.last().ok_or("no points")?;
    assert_eq!(last["gamma"], 0.9);
    assert!(points.iter().all(|p| p["samples"] == last["samples"]));
    let kept: Vec<u64> = points
        .iter()
        .map(|p| p["templates_kept"].as_u64().unwrap_or(0))
        .collect();
    assert!(kept.windows(2).all(|w| w[0] <= w[1]), "{kept:?}");
    let (_, calibration) = ts.get("/v1/admin/calibration", &keys.admin).await?;
    let (_, stats) = ts.get("/v1/admin/stats", &keys.admin).await?;
    let single = stats["calibration"]
        .as_array()
        .ok_or("calibration stats")?
        .iter()
        .find(|c| c["frames"] == 1)
        .ok_or("single-frame calibration")?;
    // A map this small is scanned exactly, as the self-evaluation scans.
    assert_eq!(single["two_stage"], false);
    assert_eq!(last["samples"], single["samples"], "{calibration}");
    assert_eq!(last["correct"], single["correct"]);
    ts.stop().await?;

    // A server that keeps no raw frames says so, by a problem type a client can tell apart.
    let dir = tempfile::tempdir()?;
    let mut settings = test_settings(dir.path());
    settings.keep_raw_frames = false;
    let (ts, keys) = TestServer::start(settings).await?;
    let keys = keys.ok_or("keys")?;
    let ids = seed(&ts, &keys, 1, &["summer"]).await?;
    let (_, scenes) = ts
        .get(&format!("/v1/places/{}/scenes", ids[0]), &keys.query)
        .await?;
    let scene = scenes[0]["id"].as_u64().ok_or("scene")?;
    let thumbnail = format!("/v1/places/{}/scenes/{scene}/frames/0/thumbnail", ids[0]);
    assert_get_problem(&ts, &thumbnail, &keys.query, "frame-not-kept").await?;
    ts.stop().await
}

/// `GET path` answers 404 with the problem type `kind`.
async fn assert_get_problem(ts: &TestServer, path: &str, key: &str, kind: &str) -> TestResult {
    let response = ts.req(Method::GET, path, Some(key)).send_checked().await?;
    let (status, got) = problem_type(response).await?;
    assert_eq!(
        (status, got.as_str()),
        (StatusCode::NOT_FOUND, kind),
        "{path}"
    );
    Ok(())
}

/// A frame of random grey rectangles: corners everywhere, none repeated (seeded per place).
fn corner_texture(seed: u64, width: u32, height: u32) -> image::GrayImage {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut frame = image::GrayImage::from_pixel(width, height, image::Luma([128]));
    for _ in 0..(width * height / 400) {
        let (x, y) = (
            rng.random_range(-10..width as i32),
            rng.random_range(-10..height as i32),
        );
        let rect = imageproc::rect::Rect::at(x, y)
            .of_size(rng.random_range(6..40), rng.random_range(6..40));
        imageproc::drawing::draw_filled_rect_mut(&mut frame, rect, image::Luma([rng.random()]));
    }
    imageproc::filter::gaussian_blur_f32(&frame, 0.7)
}

/// The same view under another light: darker, lower contrast.
fn at_dusk(frame: &image::GrayImage) -> image::GrayImage {
    image::GrayImage::from_fn(frame.width(), frame.height(), |x, y| {
        image::Luma([(20.0 + 0.6 * f32::from(frame.get_pixel(x, y)[0])) as u8])
    })
}

/// Template pixels to query pixels: a mild view change (rotation, scale, shift, perspective).
const QUERY_VIEW: [f32; 9] = [
    0.93, -0.10, 24.0, //
    0.08, 0.96, 10.0, //
    0.00012, -0.00008, 1.0,
];

fn in_query_view((x, y): (f64, f64)) -> (f64, f64) {
    let h = QUERY_VIEW.map(f64::from);
    let w = h[6] * x + h[7] * y + h[8];
    (
        (h[0] * x + h[1] * y + h[2]) / w,
        (h[3] * x + h[4] * y + h[5]) / w,
    )
}

fn gray_png(frame: &image::GrayImage) -> Result<Vec<u8>, AnyError> {
    png_of(&image::DynamicImage::ImageLuma8(frame.clone()))
}

/// Uploads one single-frame scene; returns its id.
async fn upload_gray_scene(
    ts: &TestServer,
    key: &str,
    place: u64,
    condition: &str,
    frame: &image::GrayImage,
) -> Result<u64, AnyError> {
    let meta = json!({"condition": condition}).to_string();
    let response = ts
        .req(
            Method::POST,
            &format!("/v1/places/{place}/scenes"),
            Some(key),
        )
        .multipart(scene_form(&meta, vec![gray_png(frame)?])?)
        .send_checked()
        .await?;
    assert_eq!(response.status(), StatusCode::CREATED);
    let scene: Value = serde_json::from_str(&response.text().await?)?;
    scene["id"].as_u64().ok_or_else(|| "scene id".into())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn verification_places_annotation_regions_in_a_warped_query_of_another_condition(
) -> TestResult {
    const SIZE: (u32, u32) = (320, 240);
    let dir = tempfile::tempdir()?;
    let (ts, keys) = TestServer::start(test_settings(dir.path())).await?;
    let keys = keys.ok_or("keys")?;
    let mut places = Vec::new();
    let mut day_scenes = Vec::new();
    for seed in 1..=4u64 {
        let place = create_place(&ts, &keys.robot, &format!("hall {seed}")).await?;
        let day = corner_texture(seed, SIZE.0, SIZE.1);
        day_scenes.push(upload_gray_scene(&ts, &keys.robot, place, "day", &day).await?);
        upload_gray_scene(&ts, &keys.robot, place, "dusk", &at_dusk(&day)).await?;
        places.push(place);
    }
    // The valve is drawn on the day scene; a note without a region; and a region on the second
    // frame of any template, whose features are not stored (single-frame scenes verify frame 0).
    let region = (100u32, 80u32, 60u32, 40u32);
    let target = places[2];
    for (text, region) in [
        (
            "valve 3 leaks",
            json!({"scene": day_scenes[2], "frame": 0, "x": region.0, "y": region.1,
                   "width": region.2, "height": region.3}),
        ),
        ("hall note", Value::Null),
        (
            "gauge",
            json!({"frame": 1, "x": 10, "y": 10, "width": 5, "height": 5}),
        ),
    ] {
        let mut body = json!({ "text": text });
        if !region.is_null() {
            body["region"] = region;
        }
        let (status, created) = ts
            .json(
                Method::POST,
                &format!("/v1/places/{target}/annotations"),
                &keys.robot,
                body,
            )
            .await?;
        assert_eq!(status, StatusCode::CREATED, "{created}");
    }
    ts.wait_trained(&keys.admin).await?;

    // The query: the dusk frame seen from elsewhere.
    let dusk = at_dusk(&corner_texture(3, SIZE.0, SIZE.1));
    let view = imageproc::geometric_transformations::Projection::from_matrix(QUERY_VIEW)
        .ok_or("projection")?;
    let query = imageproc::geometric_transformations::warp(
        &dusk,
        &view,
        imageproc::geometric_transformations::Interpolation::Bilinear,
        image::Luma([128]),
    );
    let query = gray_png(&query)?;

    // Off: no verification in the answer.
    let (status, answer) = query_png(&ts, &keys.query, "top_k=3", query.clone()).await?;
    assert_eq!(status, StatusCode::OK, "{answer}");
    assert!(answer.get("verification").is_none(), "{answer}");
    assert_eq!(answer["timing"]["verify_ms"], 0.0);

    for bad in [json!({"verify_top_n": 0}), json!({"verify_top_n": 21})] {
        let (status, body) = put_settings(&ts, &keys.admin, bad).await?;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{body}");
    }
    let (status, _) = put_settings(&ts, &keys.admin, json!({"verify": "bogus"})).await?;
    assert!(status.is_client_error());

    let (status, changed) = put_settings(&ts, &keys.admin, json!({"verify": "rerank"})).await?;
    assert_eq!(status, StatusCode::OK, "{changed}");
    assert_eq!(changed["settings"]["verify"], "rerank");
    assert_eq!(changed["settings"]["verify_top_n"], 5);
    let job = changed["verify_job"]
        .as_u64()
        .ok_or("a retrain is queued")?;
    let job = wait_job(&ts, &keys.admin, job).await?;
    assert_eq!(job["state"], "succeeded", "{job}");
    let extracted = job["features"]["templates_extracted"]
        .as_u64()
        .ok_or("features")?;
    // Every kept template, and the annotated day scene whether kept or not.
    assert!(extracted >= places.len() as u64, "{job}");
    assert_eq!(job["features"]["templates_without"], 0, "{job}");
    let (_, stats) = ts.get("/v1/admin/stats", &keys.admin).await?;
    assert_eq!(
        stats["store"]["local_feature_templates"], extracted,
        "{stats}"
    );
    let per_template = stats["store"]["local_feature_bytes_per_template"]
        .as_u64()
        .ok_or("bytes")?;
    assert!(
        per_template > 16 && per_template <= 16 + 40 * 500,
        "{per_template} bytes a template"
    );

    let (status, answer) = query_png(&ts, &keys.query, "top_k=3", query.clone()).await?;
    assert_eq!(status, StatusCode::OK, "{answer}");
    assert_eq!(answer["status"], "match", "{answer}");
    assert_eq!(answer["place"]["id"], target, "{answer}");
    let verification = &answer["verification"];
    assert_eq!(verification["mode"], "rerank", "{answer}");
    assert_eq!(verification["verified"], true, "{answer}");
    assert!(verification["inliers"].as_u64() >= Some(12), "{answer}");
    assert_eq!(verification["model"], "homography", "{answer}");
    assert!(
        verification["checked_places"].as_u64() >= Some(1),
        "{answer}"
    );
    assert!(
        answer["timing"]["verify_ms"].as_f64() > Some(0.0),
        "{answer}"
    );
    let annotations = answer["annotations"].as_array().ok_or("annotations")?;
    let find = |text: &str| annotations.iter().find(|a| a["text"] == text);
    let valve = find("valve 3 leaks").ok_or("valve")?;
    let polygon = valve["query_polygon"].as_array().ok_or("a polygon")?;
    assert_eq!(polygon.len(), 4, "{valve}");
    let (x, y, w, h) = (
        f64::from(region.0),
        f64::from(region.1),
        f64::from(region.2),
        f64::from(region.3),
    );
    let truth = [(x, y), (x + w, y), (x + w, y + h), (x, y + h)].map(in_query_view);
    let mut error = 0.0;
    for (corner, (tx, ty)) in polygon.iter().zip(truth) {
        let (px, py) = (
            corner[0].as_f64().ok_or("x")?,
            corner[1].as_f64().ok_or("y")?,
        );
        error += (px - tx).hypot(py - ty) / 4.0;
    }
    // Printed for the README's figure (`-- --nocapture`).
    eprintln!("valve polygon: mean corner error {error:.3} px");
    // The stated bound: a mean corner error of at most 2 query pixels.
    assert!(error <= 2.0, "mean corner error {error:.2} px: {valve}");
    let note = find("hall note").ok_or("note")?;
    assert!(note.get("query_polygon").is_none() && note.get("query_polygon_absent").is_none());
    let gauge = find("gauge").ok_or("gauge")?;
    assert_eq!(gauge["query_polygon_absent"], "other_frame", "{gauge}");

    // A frame too small for local features (HOG still reads it): the first stage's answer
    // stands under `rerank`, and `accept-only-verified` refuses it.
    let small = image::imageops::resize(
        &at_dusk(&corner_texture(2, SIZE.0, SIZE.1)),
        60,
        45,
        image::imageops::FilterType::Triangle,
    );
    let (_, first_stage) = query_png(&ts, &keys.query, "top_k=3", gray_png(&small)?).await?;
    assert_eq!(
        first_stage["verification"]["verified"], false,
        "{first_stage}"
    );
    assert_eq!(
        first_stage["verification"]["reason"], "query_features",
        "{first_stage}"
    );
    let (status, _) = put_settings(
        &ts,
        &keys.admin,
        json!({"verify": "accept-only-verified", "verify_top_n": 2}),
    )
    .await?;
    assert_eq!(status, StatusCode::OK);
    let (_, refused) = query_png(&ts, &keys.query, "top_k=3", gray_png(&small)?).await?;
    assert_eq!(refused["status"], "unknown", "{refused}");
    assert_eq!(refused["reason"], "not_verified", "{refused}");
    let (_, accepted) = query_png(&ts, &keys.query, "top_k=1", query).await?;
    assert_eq!(accepted["status"], "match", "{accepted}");
    assert_eq!(accepted["place"]["id"], target, "{accepted}");
    assert_eq!(accepted["verification"]["checked_places"], 2, "{accepted}");
    assert_eq!(accepted["alternatives"].as_array().map(Vec::len), Some(0));
    ts.stop().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_query_position_filters_and_breaks_ties_between_look_alike_places() -> TestResult {
    const SIZE: (u32, u32) = (160, 120);
    let dir = tempfile::tempdir()?;
    let (ts, keys) = TestServer::start(test_settings(dir.path())).await?;
    let keys = keys.ok_or("keys")?;
    // A corridor of places 100 m apart; the first and the last look the same (a repeated
    // hallway), the others are unique.
    let origin = json!({"lat": 63.4305, "lon": 10.3951, "accuracy_m": 2.0});
    let step_lat = 100.0 / 111_195.0;
    let mut places = Vec::new();
    for i in 0..4u64 {
        let texture = if i == 3 { 1 } else { i + 1 };
        let location = json!({
            "lat": origin["lat"].as_f64().ok_or("lat")? + step_lat * i as f64,
            "lon": origin["lon"],
            "accuracy_m": 2.0,
        });
        // Two places get their location from the place, two from their scenes.
        let body = if i % 2 == 0 {
            json!({"name": format!("hall {i}"), "location": location})
        } else {
            json!({"name": format!("hall {i}")})
        };
        let (status, place) = ts
            .json(Method::POST, "/v1/places", &keys.robot, body)
            .await?;
        assert_eq!(status, StatusCode::CREATED, "{place}");
        let id = place["id"].as_u64().ok_or("id")?;
        let frame = corner_texture(texture, SIZE.0, SIZE.1);
        for (condition, frame) in [("day", frame.clone()), ("dusk", at_dusk(&frame))] {
            let mut meta = json!({ "condition": condition });
            if i % 2 == 1 {
                meta["location"] = location.clone();
            }
            let response = ts
                .req(
                    Method::POST,
                    &format!("/v1/places/{id}/scenes"),
                    Some(&keys.robot),
                )
                .multipart(scene_form(&meta.to_string(), vec![gray_png(&frame)?])?)
                .send_checked()
                .await?;
            assert_eq!(response.status(), StatusCode::CREATED);
            let scene: Value = serde_json::from_str(&response.text().await?)?;
            assert_eq!(scene["location"].is_object(), i % 2 == 1, "{scene}");
        }
        places.push((id, location));
    }
    ts.wait_trained(&keys.admin).await?;
    let look_alike = gray_png(&corner_texture(1, SIZE.0, SIZE.1))?;
    let at = |i: usize, accuracy: f64| -> Result<String, AnyError> {
        let l = &places[i].1;
        Ok(format!(
            "top_k=3&lat={}&lon={}&accuracy_m={accuracy}",
            l["lat"].as_f64().ok_or("lat")?,
            l["lon"].as_f64().ok_or("lon")?
        ))
    };

    // Off: the position is accepted and reported, and changes nothing.
    let (status, off) = query_png(&ts, &keys.query, &at(3, 10.0)?, look_alike.clone()).await?;
    assert_eq!(status, StatusCode::OK, "{off}");
    assert_eq!(off["geo"]["mode"], "off", "{off}");
    assert_eq!(off["geo"]["places"], Value::Null, "{off}");
    assert_eq!(off["timing"]["scan"], "exact", "{off}");
    let tie: Vec<u64> = std::iter::once(&off["closest"])
        .chain(off["alternatives"].as_array().ok_or("alternatives")?)
        .filter_map(|p| p["id"].as_u64())
        .take(2)
        .collect();
    assert_eq!(
        BTreeSet::from_iter(tie),
        BTreeSet::from([places[0].0, places[3].0]),
        "{off}"
    );

    // Prior: the look-alike nearer the position wins, at either end.
    let (status, _) = put_settings(&ts, &keys.admin, json!({"geo": {"mode": "prior"}})).await?;
    assert_eq!(status, StatusCode::OK);
    for (end, other) in [(0usize, 3usize), (3, 0)] {
        let (_, prior) = query_png(&ts, &keys.query, &at(end, 10.0)?, look_alike.clone()).await?;
        assert_eq!(prior["status"], "match", "{prior}");
        assert_eq!(prior["place"]["id"], places[end].0, "{prior}");
        assert!(
            prior["geo"]["best_distance_m"].as_f64() < Some(1.0),
            "{prior}"
        );
        assert_ne!(prior["place"]["id"], places[other].0);
    }

    // Filter: only places within 3 x 10 m are scanned; nothing nearby is its own answer.
    let (status, _) = put_settings(&ts, &keys.admin, json!({"geo": {"mode": "filter"}})).await?;
    assert_eq!(status, StatusCode::OK);
    let (_, filtered) = query_png(&ts, &keys.query, &at(1, 10.0)?, look_alike.clone()).await?;
    assert_eq!(filtered["timing"]["scan"], "geo_filtered", "{filtered}");
    assert_eq!(filtered["geo"]["places"], 1, "{filtered}");
    assert_eq!(filtered["closest"]["id"], places[1].0, "{filtered}");
    assert_eq!(filtered["alternatives"], json!([]), "{filtered}");
    let (_, wide) = query_png(&ts, &keys.query, &at(1, 60.0)?, look_alike.clone()).await?;
    assert_eq!(wide["geo"]["places"], 3, "within 180 m of place 1: {wide}");
    assert_eq!(wide["place"]["id"], places[0].0, "{wide}");
    let far = "top_k=3&lat=10.0&lon=10.0&accuracy_m=50";
    let (_, nowhere) = query_png(&ts, &keys.query, far, look_alike.clone()).await?;
    assert_eq!(nowhere["status"], "unknown", "{nowhere}");
    assert_eq!(nowhere["reason"], "no_place_nearby", "{nowhere}");
    // The position as a multipart part.
    let form = Form::new()
        .part("frame", image_part(look_alike.clone(), "image/png")?)
        .part(
            "location",
            Part::text(places[3].1.to_string()).mime_str("application/json")?,
        );
    let response = ts
        .req(Method::POST, "/v1/query?top_k=3", Some(&keys.query))
        .multipart(form)
        .send_checked()
        .await?;
    let part: Value = serde_json::from_str(&response.text().await?)?;
    assert_eq!(part["place"]["id"], places[3].0, "{part}");

    // Bad positions are 422s, and nothing is stored from a refused place.
    for params in [
        "lat=91&lon=0",
        "lat=0&lon=-180.5",
        "lat=NaN&lon=0",
        "lat=0&lon=inf",
        "lat=10",
        "accuracy_m=5",
        "lat=0&lon=0&accuracy_m=0",
        "lat=0&lon=0&accuracy_m=-3",
    ] {
        let (status, body) = query_png(&ts, &keys.query, params, look_alike.clone()).await?;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{params}: {body}");
    }
    for bad in [
        "{\"lat\": 0}",
        "{\"lat\": 0, \"lon\": 0, \"alt\": 3}",
        "not json",
    ] {
        let form = Form::new()
            .part("frame", image_part(look_alike.clone(), "image/png")?)
            .part("location", Part::text(bad.to_string()));
        let response = ts
            .req(Method::POST, "/v1/query", Some(&keys.query))
            .multipart(form)
            .send_checked()
            .await?;
        assert_eq!(response.status(), StatusCode::UNPROCESSABLE_ENTITY, "{bad}");
    }
    let (status, body) = ts
        .json(
            Method::POST,
            "/v1/places",
            &keys.robot,
            json!({"name": "off the map", "location": {"lat": 200.0, "lon": 0.0}}),
        )
        .await?;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{body}");
    let (status, body) = ts
        .json(
            Method::PATCH,
            &format!("/v1/places/{}", places[1].0),
            &keys.robot,
            json!({"location": {"lat": 0.0, "lon": 0.0, "accuracy_m": 0.0}}),
        )
        .await?;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{body}");
    // A location moved by PATCH is what the next query filters by.
    let (status, moved) = ts
        .json(
            Method::PATCH,
            &format!("/v1/places/{}", places[0].0),
            &keys.robot,
            json!({"location": places[3].1}),
        )
        .await?;
    assert_eq!(status, StatusCode::OK, "{moved}");
    assert_eq!(moved["location"], places[3].1);
    let (_, both) = query_png(&ts, &keys.query, &at(3, 10.0)?, look_alike).await?;
    assert_eq!(both["geo"]["places"], 2, "{both}");
    ts.stop().await
}

/// A map of several conditions tells its admin, in the stats, how far its confidence moved
/// between its own conditions: each held-out condition scored by the curve fitted without it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_stats_say_how_far_the_confidence_may_be_off_on_a_new_condition() -> TestResult {
    let dir = tempfile::tempdir()?;
    let (ts, keys) = TestServer::start(test_settings(dir.path())).await?;
    let keys = keys.ok_or("keys")?;
    // 30 places of 3 conditions: 30 leave-one-out samples per condition (>= 20 to be judged),
    // 60 of the other two (>= the 50 a fit needs).
    seed(&ts, &keys, 30, &["summer", "winter", "dusk"]).await?;
    ts.wait_trained(&keys.admin).await?;
    let (status, stats) = ts.get("/v1/admin/stats", &keys.admin).await?;
    assert_eq!(status, StatusCode::OK);
    let calibration = stats["calibration"].as_array().ok_or("calibration")?;
    let calibrated: Vec<&Value> = calibration
        .iter()
        .filter(|c| c["status"] == "calibrated")
        .collect();
    assert!(!calibrated.is_empty(), "{stats}");
    for c in calibrated {
        eprintln!("calibration of {} frames: {c}", c["frames"]);
        assert_eq!(c["transfer_conditions"], 3, "{c}");
        let mean = c["transfer_ece_mean"].as_f64().ok_or("mean")?;
        let worst = c["transfer_ece_worst"].as_f64().ok_or("worst")?;
        assert!(
            (0.0..=1.0).contains(&mean) && mean <= worst && worst <= 1.0,
            "{c}"
        );
    }
    ts.stop().await
}
