//! The real binary: `placerec keys create`, `placerec serve` (graceful SIGTERM) and `placerec serve --demo`.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use serde_json::Value;

// Not every helper of the checker is needed here.
#[allow(dead_code)]
#[path = "support/conformance.rs"]
mod conformance;
use conformance::SendChecked;

#[path = "support/process.rs"]
mod process;
use process::{
    demo_base_and_key, lines_of, listening_addr, terminate, wait_for, AnyError, TestResult, BIN,
};

fn serve(dir: &Path, extra: &[&str]) -> Result<Child, AnyError> {
    Ok(Command::new(BIN)
        .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
        .arg(dir)
        .args(["--set", "jobs.debounce_ms=100"])
        .args(extra)
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()?)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keys_cli_then_serve_then_sigterm_drains() -> TestResult {
    let dir = tempfile::tempdir()?;
    let out = Command::new(BIN)
        .args([
            "keys",
            "create",
            "--role",
            "admin",
            "--label",
            "ops",
            "--data-dir",
        ])
        .arg(dir.path())
        .output()?;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let key = String::from_utf8(out.stdout)?.trim().to_string();
    assert!(key.starts_with("prk_") && key.len() > 40, "{key}");
    let list = Command::new(BIN)
        .args(["keys", "list", "--data-dir"])
        .arg(dir.path())
        .output()?;
    let listed = String::from_utf8(list.stdout)?;
    assert!(listed.contains("admin") && listed.contains("ops"));
    assert!(!listed.contains(&key), "keys list must never print a key");

    let mut child = serve(dir.path(), &[])?;
    let stderr = lines_of(child.stderr.take().ok_or("stderr")?);
    let mut seen = Vec::new();
    let addr = wait_for(&stderr, &mut seen, listening_addr)?;
    let http = reqwest::Client::new();
    let response = http
        .get(format!("http://{addr}/v1/admin/stats"))
        .bearer_auth(&key)
        .send_checked()
        .await?;
    assert_eq!(response.status(), reqwest::StatusCode::OK);
    assert!(response.headers().contains_key("x-request-id"));
    terminate(child)?;
    let rest: Vec<String> = stderr.try_iter().collect();
    let all = seen
        .iter()
        .chain(&rest)
        .cloned()
        .collect::<Vec<_>>()
        .join("\n");
    assert!(all.contains("\"stopped\""), "{all}");
    // Structured logs carry request ids, and never the key.
    assert!(all.contains("request_id"), "{all}");
    assert!(!all.contains(&key));
    for line in seen.iter().chain(&rest).filter(|l| l.starts_with('{')) {
        serde_json::from_str::<Value>(line)?;
    }
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demo_prints_a_key_and_a_query_that_matches() -> TestResult {
    let dir = tempfile::tempdir()?;
    let mut child = serve(dir.path(), &["--demo", "--demo-places", "8"])?;
    let stdout = lines_of(child.stdout.take().ok_or("stdout")?);
    let _stderr = lines_of(child.stderr.take().ok_or("stderr")?);
    let mut seen = Vec::new();
    let (base, key) = demo_base_and_key(&stdout, &mut seen)?;
    let curl = wait_for(&stdout, &mut seen, |l| {
        l.contains("demo-query.jpg").then(|| l.to_string())
    })?;
    assert!(curl.contains("/v1/query"), "{curl}");
    let image = std::fs::read(dir.path().join("demo-query.jpg"))?;
    let response = reqwest::Client::new()
        .post(format!("{base}/v1/query"))
        .bearer_auth(&key)
        .header("content-type", "image/jpeg")
        .body(image)
        .send_checked()
        .await?;
    assert_eq!(response.status(), reqwest::StatusCode::OK);
    let answer: Value = serde_json::from_str(&response.text().await?)?;
    assert_eq!(answer["status"], "match", "{answer}");
    assert_eq!(answer["place"]["name"], "Demo place 5", "{answer}");
    assert!(answer["annotations"][0]["text"].is_string());
    terminate(child)
}

/// Starts `placerec serve` and returns it with its address.
fn start_serving(dir: &Path) -> Result<(Child, String, mpsc::Receiver<String>), AnyError> {
    let mut child = serve(dir, &[])?;
    let stderr = lines_of(child.stderr.take().ok_or("stderr")?);
    let mut seen = Vec::new();
    let addr = wait_for(&stderr, &mut seen, listening_addr)?;
    Ok((child, format!("http://{addr}"), stderr))
}

fn tiny_png(seed: u8) -> Result<Vec<u8>, AnyError> {
    let img = image::RgbImage::from_fn(64, 48, |x, y| {
        image::Rgb([
            (x as u8).wrapping_mul(seed),
            (y as u8).wrapping_mul(3),
            seed,
        ])
    });
    Ok(placerec::jobs::demo::encode_png(&img)?)
}

/// kill -9 while a client uploads in a loop: every scene acknowledged with 201 is there after restart, and
/// the database opens every time. Then kill -9 right after queuing a retrain: the job finishes after restart.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_nine_loses_no_acknowledged_scene() -> TestResult {
    const ROUNDS: u64 = 6;
    let dir = tempfile::tempdir()?;
    let out = Command::new(BIN)
        .args(["keys", "create", "--role", "admin", "--data-dir"])
        .arg(dir.path())
        .output()?;
    let key = String::from_utf8(out.stdout)?.trim().to_string();
    let http = reqwest::Client::builder()
        .pool_max_idle_per_host(0)
        .build()?;
    let (child, base, mut logs) = start_serving(dir.path())?;
    // Several places, so that no place collects so many scenes that its LORS solve gets slow.
    let mut places = Vec::new();
    for p in 0..6 {
        let place: Value = http
            .post(format!("{base}/v1/places"))
            .bearer_auth(&key)
            .json(&serde_json::json!({"name": format!("crash site {p}")}))
            .send_checked()
            .await?
            .json()
            .await?;
        places.push(place["id"].as_u64().ok_or("place id")?);
    }
    let mut child = Some(child);
    let mut base = base;
    let mut acknowledged = Vec::new();
    let frames: Vec<Vec<u8>> = (1..=4).map(tiny_png).collect::<Result<_, _>>()?;
    for round in 0..ROUNDS {
        let uploader = {
            let http = http.clone();
            let key = key.clone();
            let base = base.clone();
            let places = places.clone();
            let frames = frames.clone();
            tokio::spawn(async move {
                let mut ids = Vec::new();
                for i in 0.. {
                    let place = places[i % places.len()];
                    let url = format!("{base}/v1/places/{place}/scenes");
                    let form = reqwest::multipart::Form::new()
                        .part(
                            "meta",
                            reqwest::multipart::Part::text(format!(
                                "{{\"condition\": \"r{round} #{i}\"}}"
                            )),
                        )
                        .part(
                            "frame",
                            reqwest::multipart::Part::bytes(frames[i % frames.len()].clone())
                                .file_name("f.png")
                                .mime_str("image/png")
                                .map_err(|e| e.to_string())?,
                        );
                    let sent = http
                        .post(&url)
                        .bearer_auth(&key)
                        .multipart(form)
                        .send_checked()
                        .await;
                    let Ok(response) = sent else { break };
                    if response.status() != reqwest::StatusCode::CREATED {
                        break;
                    }
                    let Ok(body) = response.json::<Value>().await else {
                        break;
                    };
                    if let Some(id) = body["id"].as_u64() {
                        ids.push((place, id, i % frames.len()));
                    }
                    tokio::time::sleep(Duration::from_millis(5)).await;
                }
                Ok::<Vec<(u64, u64, usize)>, String>(ids)
            })
        };
        // Kill at a varying moment (deterministic per round).
        tokio::time::sleep(Duration::from_millis(150 + (round * 97) % 400)).await;
        let mut running = child.take().ok_or("child")?;
        running.kill()?; // SIGKILL
        running.wait()?;
        let ids = uploader.await??;
        acknowledged.extend(ids.iter().map(|&(place, id, _)| (place, id)));
        let (next, next_base, next_logs) = start_serving(dir.path())?;
        drop(std::mem::replace(&mut logs, next_logs));
        child = Some(next);
        base = next_base;
        let mut stored = std::collections::HashSet::new();
        for &place in &places {
            let response = http
                .get(format!("{base}/v1/places/{place}/scenes"))
                .bearer_auth(&key)
                .send_checked()
                .await;
            let scenes: Value = match response {
                Ok(response) => response.json().await?,
                Err(e) => {
                    let log: Vec<String> = logs.try_iter().collect();
                    return Err(
                        format!("round {round}: {e}; server log:\n{}", log.join("\n")).into(),
                    );
                }
            };
            for scene in scenes.as_array().ok_or("scenes")? {
                if let Some(id) = scene["id"].as_u64() {
                    stored.insert((place, id));
                }
            }
        }
        let lost: Vec<(u64, u64)> = acknowledged
            .iter()
            .copied()
            .filter(|id| !stored.contains(id))
            .collect();
        assert!(
            lost.is_empty(),
            "round {round}: acknowledged scenes lost: {lost:?}"
        );
        // Their bytes too: the raw frame lives in a segment file that sled only points into.
        for &(place, id, frame) in &ids {
            let kept = http
                .get(format!("{base}/v1/places/{place}/scenes/{id}/frames/0"))
                .bearer_auth(&key)
                .send_checked()
                .await?;
            assert!(
                kept.status() == reqwest::StatusCode::OK
                    && kept.bytes() == frames[frame].as_slice(),
                "round {round}: scene {id}'s raw frame came back changed"
            );
        }
    }
    assert!(
        acknowledged.len() as u64 >= ROUNDS,
        "too few uploads to mean anything: {}",
        acknowledged.len()
    );

    // Kill while a retrain job is `running` (polled until seen running; retried if a job finished
    // before it was seen); after the restart the same job resumes and succeeds.
    let job_of = |base: String, job: u64| {
        let http = http.clone();
        let key = key.clone();
        async move {
            let record: Value = http
                .get(format!("{base}/v1/admin/jobs/{job}"))
                .bearer_auth(&key)
                .send_checked()
                .await?
                .json()
                .await?;
            Ok::<Value, AnyError>(record)
        }
    };
    // A job can finish between the poll that saw it running and the kill landing; then it shows
    // `resumed = 0` after the restart and the whole kill is tried again on the restarted server.
    // The server's stderr must stay drained while it runs, or its logging fails on a closed pipe.
    let mut _restarted_logs = None;
    let mut resumed_job = None;
    let mut places_checked_after_kill = 0;
    for _kill in 0..5 {
        let mut caught = None;
        for _attempt in 0..20 {
            let job: Value = http
                .post(format!("{base}/v1/admin/retrain"))
                .bearer_auth(&key)
                .json(&serde_json::json!({}))
                .send_checked()
                .await?
                .json()
                .await?;
            let job = job["id"].as_u64().ok_or("job id")?;
            loop {
                let record = job_of(base.clone(), job).await?;
                if record["state"] == "running" {
                    caught = Some(job);
                    break;
                }
                if record["state"] == "succeeded" {
                    break;
                }
            }
            if caught.is_some() {
                break;
            }
        }
        let job = caught.ok_or("never saw a retrain job running")?;
        let mut running = child.take().ok_or("child")?;
        running.kill()?;
        running.wait()?;
        // Progress is flushed in batches: every place the killed job had recorded as done must have
        // a model trained during that job (a progress row never survives without its model).
        {
            let store = placerec::store::Store::open(dir.path())?;
            let record = store.get_job(job)?.ok_or("job lost in the crash")?;
            if record.state == placerec::store::JobState::Running {
                let started = record.started_at_ms.ok_or("running job without a start")?;
                for &place in &record.done_places {
                    let model = store
                        .get_model(place)?
                        .ok_or("a place recorded done has no model")?;
                    assert!(
                        model.trained_at_ms >= started,
                        "place {place} recorded done by job {job} has an older model: {} < {started}",
                        model.trained_at_ms
                    );
                }
                places_checked_after_kill += record.done_places.len();
            }
        }
        let (restarted, restarted_base, logs) = start_serving(dir.path())?;
        child = Some(restarted);
        _restarted_logs = Some(logs);
        base = restarted_base;
        let mut record = Value::Null;
        for _ in 0..400 {
            record = job_of(base.clone(), job).await?;
            if record["state"] == "succeeded" {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        assert_eq!(record["state"], "succeeded", "{record}");
        assert_eq!(
            record["progress"]["done"], record["progress"]["total"],
            "{record}"
        );
        if record["resumed"] == 1 {
            resumed_job = Some(job);
            break;
        }
    }
    let job = resumed_job.ok_or("no kill landed while a job was still running in 5 tries")?;
    eprintln!(
        "kill -9 rounds during uploads: {ROUNDS}, acknowledged uploads checked: {}; \
         kill -9 during training: job {job} resumed and succeeded \
         ({places_checked_after_kill} place(s) recorded done at the kill had their model)",
        acknowledged.len()
    );
    terminate(child.take().ok_or("child")?)
}

#[path = "support/postgres.rs"]
mod test_support_postgres;

/// Runs `placerec keys ARGS --postgres-url URL` and returns its stdout.
fn keys_on_postgres(url: &str, args: &[&str]) -> Result<String, AnyError> {
    let out = Command::new(BIN)
        .arg("keys")
        .args(args)
        .args(["--postgres-url", url])
        .output()?;
    if !out.status.success() {
        return Err(format!("keys {args:?}: {}", String::from_utf8_lossy(&out.stderr)).into());
    }
    Ok(String::from_utf8(out.stdout)?)
}

fn serve_on_postgres(dir: &Path, url: &str) -> Result<Child, AnyError> {
    Ok(Command::new(BIN)
        .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
        .arg(dir)
        .env("PLACEREC_STORAGE__BACKEND", "postgres")
        .env("PLACEREC_STORAGE__POSTGRES_URL", url)
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()?)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_on_postgres_follows_keys_created_and_revoked_by_another_process() -> TestResult {
    let Some(server) = test_support_postgres::postgres_server() else {
        return Ok(());
    };
    let database = test_support_postgres::TestDatabase::create(&server)?;
    let url = database.conninfo();
    let dir = tempfile::tempdir()?;
    let key = keys_on_postgres(&url, &["create", "--role", "admin", "--label", "ops"])?
        .trim()
        .to_string();
    let mut child = serve_on_postgres(dir.path(), &url)?;
    let stderr = lines_of(child.stderr.take().ok_or("stderr")?);
    let mut seen = Vec::new();
    let addr = wait_for(&stderr, &mut seen, listening_addr)?;
    let http = reqwest::Client::new();
    let stats = |key: String| {
        let http = http.clone();
        let url = format!("http://{addr}/v1/admin/stats");
        async move { http.get(url).bearer_auth(key).send_checked().await }
    };
    let response = stats(key.clone()).await?;
    assert_eq!(response.status(), reqwest::StatusCode::OK);
    let body: Value = serde_json::from_slice(response.bytes())?;
    assert_eq!(body["store"]["backend"], "postgres", "{body}");

    // A key created and then revoked by another process takes effect on the node within 1 s.
    let later = keys_on_postgres(&url, &["create", "--role", "admin"])?
        .trim()
        .to_string();
    let within = |deadline: std::time::Instant| std::time::Instant::now() < deadline;
    let deadline = std::time::Instant::now() + Duration::from_secs(1);
    while stats(later.clone()).await?.status() != reqwest::StatusCode::OK {
        assert!(
            within(deadline),
            "a key created elsewhere was not honoured within 1 s"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let listed = keys_on_postgres(&url, &["list"])?;
    let id = listed
        .lines()
        .find(|line| line.ends_with("\tops"))
        .and_then(|line| line.split('\t').next())
        .ok_or(format!("no ops key in {listed}"))?
        .to_string();
    keys_on_postgres(&url, &["revoke", &id])?;
    let deadline = std::time::Instant::now() + Duration::from_secs(1);
    while stats(key.clone()).await?.status() != reqwest::StatusCode::UNAUTHORIZED {
        assert!(
            within(deadline),
            "a key revoked elsewhere was still honoured after 1 s"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    terminate(child)?;
    Ok(())
}

/// Polls `/readyz` until it answers `status`, failing with `what` after 5 s.
async fn until_readyz(
    http: &reqwest::Client,
    base: &str,
    status: reqwest::StatusCode,
    what: &str,
) -> TestResult {
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    while http
        .get(format!("{base}/readyz"))
        .send_checked()
        .await?
        .status()
        != status
    {
        assert!(std::time::Instant::now() < deadline, "/readyz {what}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    Ok(())
}

/// A PostgreSQL cluster of the test's own (so that it may stop and start it), through
/// `.ci/postgres-cluster`; stopped and removed with the value.
struct OwnCluster {
    dir: tempfile::TempDir,
    port: u16,
}

impl OwnCluster {
    fn script() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join(".ci/postgres-cluster")
    }

    fn run(args: &[&str]) -> TestResult {
        let out = Command::new("bash")
            .arg(Self::script())
            .args(args)
            .output()?;
        if !out.status.success() {
            return Err(format!(
                "postgres-cluster {args:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            )
            .into());
        }
        Ok(())
    }

    fn new() -> Result<Self, AnyError> {
        let dir = tempfile::Builder::new()
            .prefix("placerec-pg-own")
            .tempdir()?;
        let port = std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port();
        let path = dir.path().to_string_lossy().to_string();
        Self::run(&["init", &path])?;
        let cluster = OwnCluster { dir, port };
        cluster.start()?;
        Ok(cluster)
    }

    fn path(&self) -> String {
        self.dir.path().to_string_lossy().to_string()
    }

    fn start(&self) -> TestResult {
        Self::run(&["start", &self.path(), &self.port.to_string()])
    }

    fn stop(&self) -> TestResult {
        Self::run(&["stop", &self.path()])
    }

    fn conninfo(&self) -> String {
        format!(
            "host=127.0.0.1 port={} user=postgres dbname=postgres",
            self.port
        )
    }
}

impl Drop for OwnCluster {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_on_postgres_answers_queries_and_refuses_writes_while_the_database_is_down(
) -> TestResult {
    // Needs the server's binaries, to run a cluster it may stop; .ci/with-postgres names them.
    if std::env::var_os("POSTGRES_TEST_BIN").is_none() {
        assert!(
            std::env::var_os("POSTGRES_TEST_REQUIRED").is_none(),
            "POSTGRES_TEST_REQUIRED is set but POSTGRES_TEST_BIN is not"
        );
        eprintln!("POSTGRES_TEST_BIN is not set: the database outage test is skipped");
        return Ok(());
    }
    let cluster = OwnCluster::new()?;
    let dir = tempfile::tempdir()?;
    let mut node = Command::new(BIN)
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--demo",
            "--demo-places",
            "8",
        ])
        .arg("--data-dir")
        .arg(dir.path())
        .env("PLACEREC_STORAGE__BACKEND", "postgres")
        .env("PLACEREC_STORAGE__POSTGRES_URL", cluster.conninfo())
        .env("PLACEREC_STORAGE__POSTGRES_CONNECT_TIMEOUT_MS", "1000")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()?;
    let stdout = lines_of(node.stdout.take().ok_or("stdout")?);
    let _stderr = lines_of(node.stderr.take().ok_or("stderr")?);
    let mut seen = Vec::new();
    let (base, key) = demo_base_and_key(&stdout, &mut seen)?;
    let image = std::fs::read(dir.path().join("demo-query.jpg"))?;
    let http = reqwest::Client::builder()
        .timeout(Duration::from_secs(20))
        .build()?;
    let query = || {
        http.post(format!("{base}/v1/query"))
            .bearer_auth(&key)
            .header("content-type", "image/jpeg")
            .body(image.clone())
    };
    let create = |name: &str| {
        http.post(format!("{base}/v1/places"))
            .bearer_auth(&key)
            .json(&serde_json::json!({ "name": name }))
    };
    let answered = query().send_checked().await?;
    assert_eq!(answered.status(), reqwest::StatusCode::OK);
    let before: Value = serde_json::from_slice(answered.bytes())?;
    assert_eq!(before["place"]["name"], "Demo place 5", "{before}");
    let acknowledged = create("acknowledged").send_checked().await?;
    assert_eq!(acknowledged.status(), reqwest::StatusCode::CREATED);

    // Query load from here until the database is back: not one of its answers may be a 5xx.
    let load_stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let load = {
        let (http, url, key, image) = (
            http.clone(),
            format!("{base}/v1/query"),
            key.clone(),
            image.clone(),
        );
        let stop = std::sync::Arc::clone(&load_stop);
        tokio::spawn(async move {
            let mut statuses = Vec::new();
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let started = std::time::Instant::now();
                let sent = http
                    .post(&url)
                    .bearer_auth(&key)
                    .header("content-type", "image/jpeg")
                    .body(image.clone())
                    .send()
                    .await;
                statuses.push((sent.map_or(0, |r| r.status().as_u16()), started.elapsed()));
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            statuses
        })
    };
    cluster.stop()?;
    // Queries go on from the index (and what they last read), with the same answer.
    for _ in 0..3 {
        let during = query().send_checked().await?;
        assert_eq!(during.status(), reqwest::StatusCode::OK);
        let during: Value = serde_json::from_slice(during.bytes())?;
        assert_eq!(during["place"], before["place"], "{during}");
        assert_eq!(during["annotations"], before["annotations"], "{during}");
    }
    // Writes are refused, saying when to try again.
    let refused = create("while down").send_checked().await?;
    assert_eq!(refused.status(), reqwest::StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(
        refused
            .headers()
            .get("retry-after")
            .and_then(|v| v.to_str().ok()),
        Some("1")
    );
    let problem: Value = serde_json::from_slice(refused.bytes())?;
    assert_eq!(
        problem["type"], "https://placerec.dev/problems/unavailable",
        "{problem}"
    );
    // The process stays up, /readyz says it is not ready, and /metrics says why.
    let alive = http.get(format!("{base}/healthz")).send_checked().await?;
    assert_eq!(alive.status(), reqwest::StatusCode::OK);
    until_readyz(
        &http,
        &base,
        reqwest::StatusCode::SERVICE_UNAVAILABLE,
        "stayed ready with the database down",
    )
    .await?;
    let metrics = http.get(format!("{base}/metrics")).send_checked().await?;
    assert_eq!(metrics.status(), reqwest::StatusCode::OK);
    let text = String::from_utf8_lossy(metrics.bytes()).to_string();
    assert!(text.contains("placerec_storage_available 0"), "{text}");

    cluster.start()?;
    let deadline = std::time::Instant::now() + Duration::from_secs(15);
    loop {
        let again = create("after").send_checked().await?;
        if again.status() == reqwest::StatusCode::CREATED {
            break;
        }
        assert_eq!(again.status(), reqwest::StatusCode::SERVICE_UNAVAILABLE);
        assert!(
            std::time::Instant::now() < deadline,
            "writes did not come back within 15 s"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let listed = http
        .get(format!("{base}/v1/places?limit=100"))
        .bearer_auth(&key)
        .send_checked()
        .await?;
    assert_eq!(listed.status(), reqwest::StatusCode::OK);
    let listed: Value = serde_json::from_slice(listed.bytes())?;
    let names: Vec<&str> = listed["items"]
        .as_array()
        .ok_or(format!("no items in {listed}"))?
        .iter()
        .filter_map(|p| p["name"].as_str())
        .filter(|name| !name.starts_with("Demo place"))
        .collect();
    assert_eq!(names, ["acknowledged", "after"], "{listed}");
    until_readyz(&http, &base, reqwest::StatusCode::OK, "did not come back").await?;
    load_stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let statuses = load.await?;
    let slowest = statuses
        .iter()
        .map(|&(_, took)| took)
        .max()
        .unwrap_or_default();
    let not_ok: Vec<u16> = statuses
        .iter()
        .map(|&(status, _)| status)
        .filter(|&status| status != 200)
        .collect();
    assert!(
        not_ok.is_empty() && statuses.len() >= 10,
        "queries under load through the outage: {} sent, not 200: {not_ok:?}",
        statuses.len()
    );
    eprintln!(
        "{} queries under load through the database's stop and restart, all 200, slowest {slowest:?}",
        statuses.len()
    );
    let metrics = http.get(format!("{base}/metrics")).send_checked().await?;
    let text = String::from_utf8_lossy(metrics.bytes()).to_string();
    assert!(text.contains("placerec_storage_available 1"), "{text}");
    terminate(node)
}
