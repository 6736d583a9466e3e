//! The HTTP side: queries, uploads, retraining and job polling against a loopback server.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context};
use reqwest::multipart::{Form, Part};
use serde_json::{json, Value};

use crate::stats::{Outcome, Sample};
use crate::workload::QueryImage;

/// A client bound to one loopback server (or, for the query workers, to one of several nodes).
#[derive(Clone)]
pub struct Api {
    base: String,
    /// Every node's base URL (the first is `base`): query worker `i` posts to node `i mod n`.
    nodes: Arc<Vec<String>>,
    http: reqwest::Client,
    /// Path and query string the query workers post to.
    query_path: String,
}

/// Refuses anything but a loopback address: the load generator must never hit another host.
pub fn check_loopback(addr: SocketAddr) -> anyhow::Result<()> {
    if !addr.ip().is_loopback() {
        bail!("refusing to load {addr}: only loopback (127.0.0.0/8, ::1) targets are allowed");
    }
    Ok(())
}

impl Api {
    pub fn new(addr: SocketAddr, timeout: Duration) -> anyhow::Result<Api> {
        check_loopback(addr)?;
        let http = reqwest::Client::builder()
            .timeout(timeout)
            .no_proxy()
            .build()
            .context("http client")?;
        Ok(Api {
            base: format!("http://{addr}"),
            nodes: Arc::new(vec![format!("http://{addr}")]),
            http,
            query_path: "/v1/query".into(),
        })
    }

    /// The same client posting its queries to `path` (e.g. with `?projection=equirectangular`).
    pub fn with_query_path(mut self, path: &str) -> Api {
        self.query_path = path.to_string();
        self
    }

    /// The same client, with queries spread over `more` nodes besides its own.
    pub fn with_nodes(mut self, more: &[SocketAddr]) -> anyhow::Result<Api> {
        let mut nodes = vec![self.base.clone()];
        for &addr in more {
            check_loopback(addr)?;
            nodes.push(format!("http://{addr}"));
        }
        self.nodes = Arc::new(nodes);
        Ok(self)
    }

    /// The client of query worker `worker`: bound to its node.
    fn for_worker(&self, worker: usize) -> Api {
        let mut api = self.clone();
        api.base = self.nodes[worker % self.nodes.len()].clone();
        api
    }

    /// Queues a retraining of `places` and returns the job id.
    pub async fn retrain_places(&self, admin: &str, places: &[u64]) -> anyhow::Result<u64> {
        self.retrain(admin, json!({ "places": places })).await
    }

    fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    async fn json(
        &self,
        method: reqwest::Method,
        path: &str,
        key: &str,
        body: Option<Value>,
    ) -> anyhow::Result<(u16, Value)> {
        let mut request = self.http.request(method, self.url(path)).bearer_auth(key);
        if let Some(body) = body {
            request = request.json(&body);
        }
        let response = request.send().await.with_context(|| path.to_string())?;
        let status = response.status().as_u16();
        let text = response.text().await?;
        Ok((status, serde_json::from_str(&text).unwrap_or(Value::Null)))
    }

    /// Creates a key of `role` with an admin key.
    pub async fn create_key(&self, admin: &str, role: &str) -> anyhow::Result<String> {
        let (status, body) = self
            .json(
                reqwest::Method::POST,
                "/v1/admin/keys",
                admin,
                Some(json!({ "role": role, "label": "loadtest" })),
            )
            .await?;
        if status != 201 {
            bail!("creating a {role} key answered {status}: {body}");
        }
        body["key"]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| anyhow!("no key in {body}"))
    }

    /// Creates a place; returns its id.
    pub async fn create_place(&self, robot: &str, name: &str) -> anyhow::Result<u64> {
        let (status, body) = self
            .json(
                reqwest::Method::POST,
                "/v1/places",
                robot,
                Some(json!({ "name": name, "labels": ["loadtest"] })),
            )
            .await?;
        if status != 201 {
            bail!("creating a place answered {status}: {body}");
        }
        body["id"]
            .as_u64()
            .ok_or_else(|| anyhow!("no id in {body}"))
    }

    /// Uploads one scene (multipart: JSON meta + JPEG frames); returns the status.
    pub async fn upload_scene(
        &self,
        robot: &str,
        place: u64,
        condition: &str,
        frames: Vec<Vec<u8>>,
    ) -> anyhow::Result<u16> {
        let mut form = Form::new().part(
            "meta",
            Part::text(json!({ "condition": condition }).to_string()),
        );
        for frame in frames {
            form = form.part(
                "frame",
                Part::bytes(frame)
                    .file_name("frame.jpg")
                    .mime_str("image/jpeg")?,
            );
        }
        let response = self
            .http
            .post(self.url(&format!("/v1/places/{place}/scenes")))
            .bearer_auth(robot)
            .multipart(form)
            .send()
            .await?;
        let status = response.status().as_u16();
        let _ = response.bytes().await;
        Ok(status)
    }

    /// Queues a retraining of every place; returns the job id.
    pub async fn retrain_all(&self, admin: &str) -> anyhow::Result<u64> {
        self.retrain(admin, json!({})).await
    }

    async fn retrain(&self, admin: &str, request: Value) -> anyhow::Result<u64> {
        let (status, body) = self
            .json(
                reqwest::Method::POST,
                "/v1/admin/retrain",
                admin,
                Some(request),
            )
            .await?;
        if status != 202 {
            bail!("retrain answered {status}: {body}");
        }
        body["id"]
            .as_u64()
            .ok_or_else(|| anyhow!("no id in {body}"))
    }

    /// A job record.
    pub async fn job(&self, admin: &str, id: u64) -> anyhow::Result<Value> {
        let (status, body) = self
            .json(
                reqwest::Method::GET,
                &format!("/v1/admin/jobs/{id}"),
                admin,
                None,
            )
            .await?;
        if status != 200 {
            bail!("job {id} answered {status}: {body}");
        }
        Ok(body)
    }

    /// Service statistics.
    pub async fn stats(&self, admin: &str) -> anyhow::Result<Value> {
        let (status, body) = self
            .json(reqwest::Method::GET, "/v1/admin/stats", admin, None)
            .await?;
        if status != 200 {
            bail!("stats answered {status}: {body}");
        }
        Ok(body)
    }

    /// Waits until no job is queued or running and no place is dirty.
    pub async fn wait_trained(&self, admin: &str, timeout: Duration) -> anyhow::Result<Value> {
        let deadline = Instant::now() + timeout;
        loop {
            let stats = self.stats(admin).await?;
            if stats["jobs"]["queued"] == 0
                && stats["jobs"]["running"] == 0
                && stats["store"]["dirty_places"] == 0
            {
                return Ok(stats);
            }
            if Instant::now() > deadline {
                bail!("training did not finish in {timeout:?}: {stats}");
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }

    /// One single-frame JPEG query; `expected` is the store id of the place the image shows.
    pub async fn query(&self, key: &str, image: &QueryImage, expected: u64) -> Sample {
        let started = Instant::now();
        let request = self.http.post(self.url(&self.query_path)).bearer_auth(key);
        let request = match &image.depth {
            None => request
                .header(reqwest::header::CONTENT_TYPE, "image/jpeg")
                .body(image.jpeg.clone()),
            Some(depth) => {
                let parts = Part::stream(image.jpeg.clone())
                    .file_name("frame.jpg")
                    .mime_str("image/jpeg")
                    .map(|frame| {
                        Form::new()
                            .part("frame", frame)
                            .part("depth", Part::stream(depth.clone()).file_name("depth.png"))
                    });
                match parts {
                    Ok(form) => request.multipart(form),
                    Err(_) => request.body(image.jpeg.clone()),
                }
            }
        };
        let sent = request.send().await;
        let (status, body) = match sent {
            Ok(response) => {
                let status = response.status().as_u16();
                (status, response.bytes().await.ok())
            }
            Err(_) => (0, None),
        };
        let latency = started.elapsed();
        let parsed: Option<Value> = body
            .filter(|_| status == 200)
            .and_then(|b| serde_json::from_slice(&b).ok());
        let Some(answer) = parsed else {
            return Sample {
                latency,
                status,
                outcome: Outcome::Error,
                closest_correct: false,
                server_ms: None,
                rerank: None,
            };
        };
        let outcome = match answer["status"].as_str() {
            Some("match") if answer["place"]["id"].as_u64() == Some(expected) => Outcome::Correct,
            Some("match") => Outcome::Wrong,
            Some("unknown") => Outcome::Unknown,
            _ => Outcome::Error,
        };
        let top = if answer["place"].is_object() {
            &answer["place"]["id"]
        } else {
            &answer["closest"]["id"]
        };
        Sample {
            latency,
            status,
            outcome,
            closest_correct: top.as_u64() == Some(expected),
            server_ms: answer["timing"]["total_ms"].as_f64().map(|total| {
                (
                    total,
                    answer["timing"]["decode_ms"].as_f64().unwrap_or(0.0),
                    answer["timing"]["match_ms"].as_f64().unwrap_or(0.0),
                )
            }),
            rerank: answer["timing"]["rerank"].as_str().map(|mode| {
                (
                    mode.to_string(),
                    answer["timing"]["rerank_ms"].as_f64().unwrap_or(0.0),
                )
            }),
        }
    }
}

/// Bounds of a load phase: it stops at whichever comes first.
#[derive(Clone)]
pub struct Bounds {
    pub requests: usize,
    pub duration: Duration,
    /// Set by someone else to end the phase early (e.g. the retrain finished).
    pub stop: Arc<AtomicBool>,
}

/// Fires queries from `concurrency` workers, cycling through `images`; returns the samples and the wall
/// time of the phase.
pub async fn run_queries(
    api: &Api,
    key: &str,
    images: Arc<Vec<QueryImage>>,
    place_ids: Arc<Vec<u64>>,
    concurrency: usize,
    bounds: Bounds,
) -> (Vec<Sample>, Duration) {
    let next = Arc::new(AtomicUsize::new(0));
    let started = Instant::now();
    let deadline = started + bounds.duration;
    let mut workers = Vec::new();
    for worker in 0..concurrency.max(1) {
        let api = api.for_worker(worker);
        let key = key.to_string();
        let images = Arc::clone(&images);
        let place_ids = Arc::clone(&place_ids);
        let next = Arc::clone(&next);
        let bounds = bounds.clone();
        workers.push(tokio::spawn(async move {
            let mut samples = Vec::new();
            loop {
                if Instant::now() >= deadline || bounds.stop.load(Ordering::Relaxed) {
                    break;
                }
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= bounds.requests {
                    break;
                }
                let image = &images[i % images.len()];
                let expected = place_ids
                    .get(image.synth_place as usize)
                    .copied()
                    .unwrap_or(u64::MAX);
                samples.push(api.query(&key, image, expected).await);
            }
            samples
        }));
    }
    let mut all = Vec::new();
    for worker in workers {
        if let Ok(samples) = worker.await {
            all.extend(samples);
        }
    }
    (all, started.elapsed())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_loopback_targets_are_accepted() {
        let ok = |a: &str| a.parse::<SocketAddr>().map(check_loopback);
        assert!(matches!(ok("127.0.0.1:8080"), Ok(Ok(()))));
        assert!(matches!(ok("127.8.9.10:1"), Ok(Ok(()))));
        assert!(matches!(ok("[::1]:80"), Ok(Ok(()))));
        assert!(matches!(ok("10.0.0.1:8080"), Ok(Err(_))));
        assert!(matches!(ok("0.0.0.0:8080"), Ok(Err(_))));
        assert!(matches!(ok("[::]:80"), Ok(Err(_))));
        assert!(Api::new(
            SocketAddr::from(([192, 168, 1, 2], 80)),
            Duration::from_secs(1)
        )
        .is_err());
    }
}
