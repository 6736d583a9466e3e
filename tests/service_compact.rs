//! The compact two-stage scan in the service: with `index.compact_min_templates = 0` every query of
//! 1..=f frames goes through the compact first stage (a deliberately small one, so that the shortlist
//! is smaller than the index) and must still find held-out views of the right place and reject
//! unrelated images; indexes below the threshold use the exact scan and give the same best scores.

use std::path::Path;
use std::time::{Duration, Instant};

use placerec::api::server::{open_engine, Server};
use placerec::api::settings::Settings;
use placerec::eval::synthetic::{render_frame, standard_conditions, SynthConfig};
use placerec::jobs::demo::{encode_jpeg, encode_png};
use placerec::jobs::{CompactPolicy, DEFAULT_COMPACT_MIN_TEMPLATES};
use placerec::store::Role;
use reqwest::multipart::{Form, Part};
use reqwest::{Method, StatusCode};
use serde_json::{json, Value};

// Not every helper of the checker is needed here.
#[allow(dead_code)]
#[path = "support/conformance.rs"]
mod conformance;
use conformance::SendChecked;

type AnyError = Box<dyn std::error::Error + Send + Sync>;
type TestResult = Result<(), AnyError>;

const PLACES: u64 = 8;
const FRAMES: usize = 2;

fn compact_settings(dir: &Path) -> Settings {
    let mut s = Settings::default();
    s.listen = "127.0.0.1:0".parse().unwrap_or(s.listen);
    s.data_dir = dir.to_path_buf();
    s.frames_per_scene = FRAMES;
    s.limits.frames_per_upload = FRAMES;
    s.limits.frames_per_query = FRAMES;
    s.limits.request_timeout_ms = 10_000;
    s.jobs.debounce_ms = 100;
    s.index.compact_min_templates = 0;
    s.index.compact_projection_dim = 64;
    s.index.compact_int8 = true;
    s.index.compact_shortlist = 2;
    // A query's hub level comes from its k best places: with k = 1 that is the best place, which
    // stage one shortlists for every query below, so two-stage and exact answers agree exactly.
    s.matching.hub_k = 1;
    s
}

struct Client {
    base: String,
    http: reqwest::Client,
}

impl Client {
    async fn json(
        &self,
        method: Method,
        path: &str,
        key: &str,
        body: Option<Value>,
    ) -> Result<(StatusCode, Value), AnyError> {
        let mut request = self
            .http
            .request(method, format!("{}{}", self.base, path))
            .bearer_auth(key);
        if let Some(body) = body {
            request = request.json(&body);
        }
        let response = request.send_checked().await?;
        let status = response.status();
        let text = response.text().await?;
        Ok((status, serde_json::from_str(&text).unwrap_or(Value::Null)))
    }

    async fn query(&self, key: &str, frames: Vec<Vec<u8>>) -> Result<Value, AnyError> {
        let mut form = Form::new();
        for frame in frames {
            form = form.part(
                "frame",
                Part::bytes(frame).file_name("f").mime_str("image/jpeg")?,
            );
        }
        let response = self
            .http
            .post(format!("{}/v1/query?top_k=2", self.base))
            .bearer_auth(key)
            .multipart(form)
            .send_checked()
            .await?;
        assert_eq!(response.status(), StatusCode::OK);
        Ok(serde_json::from_str(&response.text().await?)?)
    }
}

fn noise_jpeg(seed: u64) -> Result<Vec<u8>, AnyError> {
    let mut state = seed | 1;
    let img = image::RgbImage::from_fn(160, 120, |_, _| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let [a, b, c, ..] = state.to_le_bytes();
        image::Rgb([a, b, c])
    });
    Ok(encode_jpeg(&img)?)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn compact_scan_finds_held_out_places_and_rejects_unrelated_images() -> TestResult {
    let dir = tempfile::tempdir()?;
    let settings = compact_settings(dir.path());
    let opened = settings.clone();
    let engine = tokio::task::spawn_blocking(move || open_engine(&opened)).await??;
    // Idempotent if the server already applies `settings.index` when it opens the engine.
    let policy = settings.index.compact_policy();
    let applied = engine.clone();
    tokio::task::spawn_blocking(move || applied.set_compact_policy(policy)).await??;
    assert_eq!(engine.compact_policy(), policy);
    let (admin, _) = engine.store().create_key(Role::Admin, "admin")?;
    let (robot, _) = engine.store().create_key(Role::Robot, "robot")?;
    let (query, _) = engine.store().create_key(Role::Query, "query")?;
    let server = Server::start_with(engine.clone(), settings).await?;
    let client = Client {
        base: format!("http://{}", server.addr()),
        http: reqwest::Client::builder()
            .timeout(Duration::from_secs(30))
            .pool_max_idle_per_host(0)
            .build()?,
    };
    conformance::install(&client.http, &client.base).await?;

    let synth = SynthConfig::default();
    let conditions = standard_conditions();
    let condition = |name: &str| {
        conditions
            .iter()
            .find(|c| c.name == name)
            .ok_or_else(|| AnyError::from(format!("no condition {name}")))
    };
    let mut ids = Vec::new();
    for place in 0..PLACES {
        let (status, body) = client
            .json(
                Method::POST,
                "/v1/places",
                &robot,
                Some(json!({"name": format!("place {place}")})),
            )
            .await?;
        assert_eq!(status, StatusCode::CREATED, "{body}");
        let id = body["id"].as_u64().ok_or("no id")?;
        for name in ["summer", "winter", "dusk"] {
            let c = condition(name)?;
            let meta = json!({"condition": name, "captured_at": "2026-01-01T00:00:00Z"});
            let mut form = Form::new().part("meta", Part::text(meta.to_string()));
            for frame in 0..FRAMES as u32 {
                let png = encode_png(&render_frame(place, c, frame, &synth))?;
                form = form.part(
                    "frame",
                    Part::bytes(png).file_name("f").mime_str("image/png")?,
                );
            }
            let response = client
                .http
                .post(format!("{}/v1/places/{id}/scenes", client.base))
                .bearer_auth(&robot)
                .multipart(form)
                .send_checked()
                .await?;
            assert_eq!(response.status(), StatusCode::CREATED);
        }
        ids.push(id);
    }
    let deadline = Instant::now() + Duration::from_secs(40);
    loop {
        let (_, stats) = client
            .json(Method::GET, "/v1/admin/stats", &admin, None)
            .await?;
        let idle = stats["store"]["dirty_places"] == 0
            && stats["jobs"]["queued"] == 0
            && stats["jobs"]["running"] == 0;
        if idle && engine.snapshot().places() == PLACES as usize {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "training did not finish: {stats}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let snapshot = engine.snapshot();
    assert!(snapshot.compact_config().is_some(), "no compact form built");
    // The shortlist is smaller than the index, so stage one really decides which places are re-ranked.
    assert!(snapshot.places() > policy.config.shortlist);

    let held_out = condition("autumn")?;
    let burst = |place: u64| -> Result<Vec<Vec<u8>>, AnyError> {
        (0..FRAMES as u32)
            .map(|frame| Ok(encode_jpeg(&render_frame(place, held_out, frame, &synth))?))
            .collect()
    };
    let mut two_stage_scores = Vec::new();
    for (place, &id) in ids.iter().enumerate() {
        let answer = client.query(&query, burst(place as u64)?).await?;
        assert_eq!(answer["timing"]["scan"], "two_stage", "{answer}");
        assert_eq!(answer["status"], "match", "place {place}: {answer}");
        assert_eq!(answer["place"]["id"].as_u64(), Some(id), "{answer}");
        two_stage_scores.push(answer["place"]["score"].as_f64().ok_or("score")?);
    }
    for seed in [1u64, 2] {
        let answer = client
            .query(&query, vec![noise_jpeg(seed)?, noise_jpeg(seed + 10)?])
            .await?;
        assert_eq!(answer["timing"]["scan"], "two_stage", "{answer}");
        assert_eq!(answer["status"], "unknown", "noise {seed}: {answer}");
        assert!(answer["place"].is_null());
    }
    // A burst shorter than f is aligned in the compact space (one compact row per frame).
    let single = |place: u64| -> Result<Vec<Vec<u8>>, AnyError> {
        Ok(vec![burst(place)?.swap_remove(FRAMES - 1)])
    };
    // One frame of a held-out condition scores near the acceptance margin (some answers land just
    // below it as `unknown`), so what is checked here is the ranking: the best place, accepted or
    // `closest`, is the right one, and scores the same on both scans.
    let mut single_scores = Vec::new();
    for (place, &id) in ids.iter().enumerate() {
        let answer = client.query(&query, single(place as u64)?).await?;
        assert_eq!(answer["timing"]["scan"], "two_stage", "{answer}");
        let best = best_place(&answer);
        assert_eq!(best["id"].as_u64(), Some(id), "{answer}");
        single_scores.push(best["score"].as_f64().ok_or("score")?);
    }

    // Below the threshold the index has no compact form and the same queries are scanned exactly,
    // with the same best scores (the two-stage answer is re-ranked on the exact f32 rows).
    let exact_policy = CompactPolicy {
        min_templates: usize::MAX,
        ..policy
    };
    let applied = engine.clone();
    tokio::task::spawn_blocking(move || applied.set_compact_policy(exact_policy)).await??;
    assert!(engine.snapshot().compact_config().is_none());
    for (place, &id) in ids.iter().enumerate() {
        let answer = client.query(&query, burst(place as u64)?).await?;
        assert_eq!(answer["timing"]["scan"], "exact", "{answer}");
        assert_eq!(answer["place"]["id"].as_u64(), Some(id), "{answer}");
        let score = answer["place"]["score"].as_f64().ok_or("score")?;
        assert!(
            (score - two_stage_scores[place]).abs() < 1e-4,
            "place {place}: exact {score} vs two-stage {}",
            two_stage_scores[place]
        );
        let answer = client.query(&query, single(place as u64)?).await?;
        assert_eq!(answer["timing"]["scan"], "exact", "{answer}");
        let best = best_place(&answer);
        assert_eq!(best["id"].as_u64(), Some(id), "{answer}");
        let score = best["score"].as_f64().ok_or("score")?;
        assert!(
            (score - single_scores[place]).abs() < 1e-4,
            "place {place}, one frame: exact {score} vs two-stage {}",
            single_scores[place]
        );
    }
    server.shutdown().await?;
    Ok(())
}

/// The accepted place of an answer, or the closest one when it was not accepted.
fn best_place(answer: &Value) -> &Value {
    if answer["place"].is_null() {
        &answer["closest"]
    } else {
        &answer["place"]
    }
}

#[test]
fn compact_form_is_built_only_from_the_threshold() -> Result<(), AnyError> {
    use placerec::jobs::TemplateCache;
    let dim = 8;
    let cache = TemplateCache::new(dim);
    assert!(cache.build()?.compact_config().is_none(), "empty index");
    for place in 0..3u64 {
        let mut v = vec![0.1f32; dim];
        v[place as usize] = 1.0;
        cache.set(place, vec![(place, v)]);
    }
    let mut policy = CompactPolicy::default();
    policy.config.projection_dim = Some(4);
    policy.min_templates = 4;
    cache.set_compact_policy(policy);
    assert!(cache.build()?.compact_config().is_none(), "3 < 4 templates");
    policy.min_templates = 3;
    cache.set_compact_policy(policy);
    assert_eq!(cache.build()?.compact_config(), Some(policy.config));
    // An invalid configuration still publishes an index, scanned exactly.
    policy.config.shortlist = 1;
    cache.set_compact_policy(policy);
    let fallback = cache.build()?;
    assert!(fallback.compact_config().is_none());
    assert_eq!(fallback.len(), 3);
    let default = CompactPolicy::default();
    assert!(default.applies_to(DEFAULT_COMPACT_MIN_TEMPLATES));
    assert!(!default.applies_to(DEFAULT_COMPACT_MIN_TEMPLATES - 1));
    Ok(())
}
