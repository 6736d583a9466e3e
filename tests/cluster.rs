//! Several real `placerec serve` nodes on one PostgreSQL database: any node takes any request,
//! each follows the models the others train, training is shared through leased job rows, and a
//! node's death does not lose its job. Skipped without a PostgreSQL server (see
//! `tests/support/postgres.rs`; `bash .ci/with-postgres cargo test` provides one).

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

#[path = "support/process.rs"]
mod process;
use process::{
    demo_base_and_key, lines_of, listening_addr, terminate, wait_for, AnyError, TestResult, BIN,
};

#[path = "support/postgres.rs"]
mod test_support_postgres;

// Not every helper of the checker is needed here.
#[allow(dead_code)]
#[path = "support/conformance.rs"]
mod conformance;
use conformance::SendChecked;

/// The lease the nodes of these tests hold jobs under: short, so a dead node's job is resumed
/// soon.
const LEASE_MS: u64 = 1_500;

/// `storage.follow_poll_ms` (the default): the bound on how long a node may miss a change.
const FOLLOW_POLL: Duration = Duration::from_secs(1);

/// A `placerec serve --storage.backend postgres` process.
struct Node {
    name: String,
    child: Option<Child>,
    base: String,
    stdout: mpsc::Receiver<String>,
    _stderr: mpsc::Receiver<String>,
}

impl Node {
    fn start(url: &str, name: &str, dir: &Path, extra: &[&str]) -> Result<Node, AnyError> {
        let mut child = Command::new(BIN)
            .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
            .arg(dir)
            .args(extra)
            .env("PLACEREC_STORAGE__BACKEND", "postgres")
            .env("PLACEREC_STORAGE__POSTGRES_URL", url)
            .env("PLACEREC_STORAGE__NODE_ID", name)
            .env("PLACEREC_STORAGE__JOB_LEASE_MS", LEASE_MS.to_string())
            .env("PLACEREC_JOBS__DEBOUNCE_MS", "400")
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()?;
        let stdout = lines_of(child.stdout.take().ok_or("stdout")?);
        let stderr = lines_of(child.stderr.take().ok_or("stderr")?);
        let addr = wait_for(&stderr, &mut Vec::new(), listening_addr)?;
        Ok(Node {
            name: name.to_string(),
            child: Some(child),
            base: format!("http://{addr}"),
            stdout,
            _stderr: stderr,
        })
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn kill_nine(&mut self) -> TestResult {
        if let Some(mut child) = self.child.take() {
            child.kill()?;
            child.wait()?;
        }
        Ok(())
    }

    fn stop(mut self) -> TestResult {
        match self.child.take() {
            Some(child) => terminate(child),
            None => Ok(()),
        }
    }
}

impl Drop for Node {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Starts the first node with the demo map (8 places, trained by whichever node claims the job)
/// and returns it with the demo's admin key.
fn start_demo_node(url: &str, dir: &Path, places: u64) -> Result<(Node, String), AnyError> {
    let node = Node::start(
        url,
        "node-a",
        dir,
        &["--demo", "--demo-places", &places.to_string()],
    )?;
    let (_, key) = demo_base_and_key(&node.stdout, &mut Vec::new())?;
    Ok((node, key))
}

async fn query(
    http: &reqwest::Client,
    node: &Node,
    key: &str,
    image: &[u8],
) -> Result<Value, AnyError> {
    let response = http
        .post(node.url("/v1/query"))
        .bearer_auth(key)
        .header("content-type", "image/jpeg")
        .body(image.to_vec())
        .send_checked()
        .await?;
    assert_eq!(
        response.status(),
        reqwest::StatusCode::OK,
        "query on {}",
        node.name
    );
    Ok(serde_json::from_slice(response.bytes())?)
}

/// The place a node answers `image` with (`None`: unknown).
async fn answer(
    http: &reqwest::Client,
    node: &Node,
    key: &str,
    image: &[u8],
) -> Result<Option<String>, AnyError> {
    let answer = query(http, node, key, image).await?;
    Ok(match answer["status"].as_str() {
        Some("match") => answer["place"]["name"].as_str().map(str::to_string),
        _ => None,
    })
}

/// Polls until `node` answers `image` with `place`; the time it took.
async fn until_answers(
    http: &reqwest::Client,
    node: &Node,
    key: &str,
    image: &[u8],
    place: &str,
    timeout: Duration,
) -> Result<Duration, AnyError> {
    let started = Instant::now();
    loop {
        if answer(http, node, key, image).await?.as_deref() == Some(place) {
            return Ok(started.elapsed());
        }
        if started.elapsed() > timeout {
            return Err(format!("{} did not answer {place} within {timeout:?}", node.name).into());
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

async fn get_json(
    http: &reqwest::Client,
    node: &Node,
    key: &str,
    path: &str,
) -> Result<Value, AnyError> {
    let response = http
        .get(node.url(path))
        .bearer_auth(key)
        .send_checked()
        .await?;
    assert_eq!(
        response.status(),
        reqwest::StatusCode::OK,
        "GET {path} on {}",
        node.name
    );
    Ok(serde_json::from_slice(response.bytes())?)
}

async fn jobs(http: &reqwest::Client, node: &Node, key: &str) -> Result<Vec<Value>, AnyError> {
    let page = get_json(http, node, key, "/v1/admin/jobs?limit=100").await?;
    Ok(page["items"].as_array().cloned().unwrap_or_default())
}

/// Waits until no job is queued or running, as `node` sees the shared table.
async fn until_idle(
    http: &reqwest::Client,
    node: &Node,
    key: &str,
    timeout: Duration,
) -> Result<Vec<Value>, AnyError> {
    let started = Instant::now();
    loop {
        let all = jobs(http, node, key).await?;
        if all
            .iter()
            .all(|j| j["state"] != "queued" && j["state"] != "running")
        {
            return Ok(all);
        }
        if started.elapsed() > timeout {
            return Err(format!("jobs still active after {timeout:?}: {all:?}").into());
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn upload(
    http: &reqwest::Client,
    node: &Node,
    key: &str,
    place: u64,
    image: Vec<u8>,
) -> TestResult {
    let form = reqwest::multipart::Form::new()
        .part(
            "meta",
            reqwest::multipart::Part::text(r#"{"condition": "day"}"#),
        )
        .part(
            "frame",
            reqwest::multipart::Part::bytes(image)
                .file_name("f.jpg")
                .mime_str("image/jpeg")?,
        );
    let response = http
        .post(node.url(&format!("/v1/places/{place}/scenes")))
        .bearer_auth(key)
        .multipart(form)
        .send_checked()
        .await?;
    assert_eq!(
        response.status(),
        reqwest::StatusCode::CREATED,
        "upload on {}",
        node.name
    );
    Ok(())
}

async fn create_place(
    http: &reqwest::Client,
    node: &Node,
    key: &str,
    name: &str,
) -> Result<u64, AnyError> {
    let response = http
        .post(node.url("/v1/places"))
        .bearer_auth(key)
        .json(&json!({ "name": name }))
        .send_checked()
        .await?;
    assert_eq!(response.status(), reqwest::StatusCode::CREATED);
    let place: Value = serde_json::from_slice(response.bytes())?;
    Ok(place["id"].as_u64().ok_or("place id")?)
}

/// A plain PostgreSQL connection for looking at the shared tables; the synchronous client blocks,
/// so every call leaves the async runtime's thread for it (and so does its close).
struct Db(Option<postgres::Client>);

impl Db {
    fn connect(url: &str) -> Result<Db, AnyError> {
        let client =
            tokio::task::block_in_place(|| postgres::Client::connect(url, postgres::NoTls))?;
        Ok(Db(Some(client)))
    }

    fn query(
        &mut self,
        sql: &str,
        params: &[&(dyn postgres::types::ToSql + Sync)],
    ) -> Result<Vec<postgres::Row>, AnyError> {
        let client = self.0.as_mut().ok_or("closed")?;
        Ok(tokio::task::block_in_place(|| client.query(sql, params))?)
    }
}

impl Drop for Db {
    fn drop(&mut self) {
        let client = self.0.take();
        tokio::task::block_in_place(move || drop(client));
    }
}

/// A fresh database and a data directory for each of three nodes (`None`: no PostgreSQL server,
/// so the test is skipped).
fn three_node_site(
) -> Result<Option<(test_support_postgres::TestDatabase, [tempfile::TempDir; 3])>, AnyError> {
    let Some(server) = test_support_postgres::postgres_server() else {
        return Ok(None);
    };
    let database = test_support_postgres::TestDatabase::create(&server)?;
    let dirs = [
        tempfile::tempdir()?,
        tempfile::tempdir()?,
        tempfile::tempdir()?,
    ];
    Ok(Some((database, dirs)))
}

fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// Three nodes on one database: each answers what another trained; two uploads on two nodes
/// make one job; an upload on A is answered on every node soon after its job; a key created and
/// revoked on A is honoured and refused on B within 1 s.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_nodes_serve_one_map_and_follow_each_other() -> TestResult {
    let Some((database, dirs)) = three_node_site()? else {
        return Ok(());
    };
    let url = database.conninfo();
    let (a, key) = start_demo_node(&url, dirs[0].path(), 8)?;
    let b = Node::start(&url, "node-b", dirs[1].path(), &[])?;
    let c = Node::start(&url, "node-c", dirs[2].path(), &[])?;
    let http = reqwest::Client::new();
    let demo_query = placerec::jobs::demo::query_image(4)?;
    // The demo's training ran on whichever node claimed it; every node answers with its models.
    until_idle(&http, &a, &key, Duration::from_secs(120)).await?;
    for node in [&a, &b, &c] {
        until_answers(
            &http,
            node,
            &key,
            &demo_query,
            "Demo place 5",
            Duration::from_secs(10),
        )
        .await?;
        let ready = http.get(node.url("/readyz")).send_checked().await?;
        assert_eq!(ready.status(), reqwest::StatusCode::OK, "{}", node.name);
    }
    let stats = get_json(&http, &b, &key, "/v1/admin/stats").await?;
    assert_eq!(stats["follow"]["node"], "node-b", "{stats}");
    assert_eq!(stats["follow"]["caught_up"], true, "{stats}");

    // Two uploads, one on A and one on B, within one debounce: one job trains both.
    let before: u64 = jobs(&http, &a, &key)
        .await?
        .iter()
        .filter_map(|j| j["id"].as_u64())
        .max()
        .unwrap_or(0);
    let north = create_place(&http, &a, &key, "Fresh north").await?;
    let south = create_place(&http, &b, &key, "Fresh south").await?;
    let north_image = placerec::jobs::demo::query_image(30)?;
    let south_image = placerec::jobs::demo::query_image(40)?;
    upload(&http, &a, &key, north, north_image.clone()).await?;
    upload(&http, &b, &key, south, south_image.clone()).await?;
    // Both debouncers have fired once idle is reached and the debounce passed.
    tokio::time::sleep(Duration::from_millis(900)).await;
    let all = until_idle(&http, &c, &key, Duration::from_secs(60)).await?;
    let new_jobs: Vec<&Value> = all
        .iter()
        .filter(|j| j["id"].as_u64().is_some_and(|id| id > before))
        .collect();
    assert_eq!(
        new_jobs.len(),
        1,
        "two uploads on two nodes made {new_jobs:?}"
    );
    let job = new_jobs[0];
    assert_eq!(job["kind"], "dirty", "{job}");
    assert_eq!(job["state"], "succeeded", "{job}");
    let mut trained: Vec<u64> = job["places"]
        .as_array()
        .ok_or("places")?
        .iter()
        .filter_map(Value::as_u64)
        .collect();
    trained.sort_unstable();
    assert_eq!(trained, vec![north, south], "{job}");

    // Every node's index holds exactly the templates the stored models keep (a follower must
    // neither miss another node's model nor drop one its own job cached meanwhile).
    let mut db = Db::connect(&url)?;
    let rows = db.query(
        "SELECT COALESCE(sum(jsonb_array_length(record->'kept')), 0)::BIGINT FROM models",
        &[],
    )?;
    let kept: i64 = rows.first().ok_or("no row")?.get(0);
    let deadline = Instant::now() + Duration::from_secs(10);
    for node in [&a, &b, &c] {
        loop {
            let stats = get_json(&http, node, &key, "/v1/admin/stats").await?;
            if stats["templates_kept"].as_i64() == Some(kept) {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "{} holds {} templates, the models keep {kept}",
                node.name,
                stats["templates_kept"]
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    drop(db);

    // Every node answers with the new models within the stated bound of the job's end.
    let finished = job["finished_at_ms"].as_i64().ok_or("finished_at_ms")?;
    let bound = FOLLOW_POLL + Duration::from_secs(2);
    let mut delays = Vec::new();
    for node in [&a, &b, &c] {
        until_answers(&http, node, &key, &north_image, "Fresh north", bound * 2).await?;
        until_answers(&http, node, &key, &south_image, "Fresh south", bound * 2).await?;
        let delay = Duration::from_millis(u64::try_from(now_ms() - finished).unwrap_or(0));
        delays.push(delay);
    }
    let slowest = delays.iter().max().copied().unwrap_or_default();
    eprintln!("model propagation, job end to the last node answering: {slowest:?} ({delays:?})");
    assert!(
        slowest <= bound,
        "a node answered with the new models {slowest:?} after the job (bound {bound:?})"
    );

    // A key created on A works on B within 1 s; revoked on A, B refuses it within 1 s.
    let created = http
        .post(a.url("/v1/admin/keys"))
        .bearer_auth(&key)
        .json(&json!({ "role": "admin", "label": "shared" }))
        .send_checked()
        .await?;
    assert_eq!(created.status(), reqwest::StatusCode::CREATED);
    let created: Value = serde_json::from_slice(created.bytes())?;
    let shared = created["key"].as_str().ok_or("key")?.to_string();
    let id = created["id"].as_u64().ok_or("key id")?;
    let status_on_b = |key: String| {
        let http = http.clone();
        let url = b.url("/v1/admin/stats");
        async move {
            Ok::<_, AnyError>(
                http.get(url)
                    .bearer_auth(key)
                    .send_checked()
                    .await?
                    .status(),
            )
        }
    };
    let deadline = Instant::now() + Duration::from_secs(1);
    while status_on_b(shared.clone()).await? != reqwest::StatusCode::OK {
        assert!(
            Instant::now() < deadline,
            "a key created on A was not honoured on B within 1 s"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let revoked = http
        .delete(a.url(&format!("/v1/admin/keys/{id}")))
        .bearer_auth(&key)
        .send_checked()
        .await?;
    assert!(revoked.status().is_success(), "{}", revoked.status());
    let deadline = Instant::now() + Duration::from_secs(1);
    while status_on_b(shared.clone()).await? != reqwest::StatusCode::UNAUTHORIZED {
        assert!(
            Instant::now() < deadline,
            "a key revoked on A was still honoured on B after 1 s"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    for node in [a, b, c] {
        node.stop()?;
    }
    Ok(())
}

/// kill -9 of the node running a retrain: its lease runs out, another node resumes the job from
/// its recorded progress, and no place recorded before the kill is trained again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_retrain_survives_the_death_of_the_node_running_it() -> TestResult {
    let Some((database, dirs)) = three_node_site()? else {
        return Ok(());
    };
    let url = database.conninfo();
    let (a, key) = start_demo_node(&url, dirs[0].path(), PLACES)?;
    let http = reqwest::Client::new();
    until_idle(&http, &a, &key, Duration::from_secs(240)).await?;
    let one_place_at_a_time = [
        "--set",
        "jobs.train_threads=1",
        "--set",
        "jobs.train_threads_idle=1",
    ];
    let b = Node::start(&url, "node-b", dirs[1].path(), &one_place_at_a_time)?;
    let c = Node::start(&url, "node-c", dirs[2].path(), &one_place_at_a_time)?;
    // A stops taking jobs; B or C runs the retrain.
    a.stop()?;
    let mut nodes = vec![b, c];
    let mut db = Db::connect(&url)?;

    let queued = http
        .post(nodes[0].url("/v1/admin/retrain"))
        .bearer_auth(&key)
        .json(&json!({}))
        .send_checked()
        .await?;
    assert_eq!(queued.status(), reqwest::StatusCode::ACCEPTED);
    let queued: Value = serde_json::from_slice(queued.bytes())?;
    let job = queued["id"].as_u64().ok_or("job id")?;
    let job_id = i64::try_from(job)?;
    let started_ms = now_ms();

    // Wait until the job runs on a node and has recorded some, not all, of its places.
    let deadline = Instant::now() + Duration::from_secs(60);
    let holder = loop {
        let rows = db.query(
            "SELECT lease_owner, record->>'state',
                    (SELECT count(*) FROM job_progress WHERE job_id = $1)
             FROM jobs WHERE id = $1",
            &[&job_id],
        )?;
        let row = rows.first().ok_or("the job's row is gone")?;
        let owner: Option<String> = row.get(0);
        let state: Option<String> = row.get(1);
        let done: i64 = row.get(2);
        if let (Some(owner), Some("running")) = (owner, state.as_deref()) {
            if done >= 1 && done < i64::try_from(PLACES)? / 2 {
                break owner;
            }
        }
        assert!(Instant::now() < deadline, "the retrain never ran halfway");
        assert_ne!(
            state.as_deref(),
            Some("succeeded"),
            "the retrain finished before it could be killed"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    };
    let victim = nodes
        .iter()
        .position(|n| n.name == holder)
        .ok_or(format!("the lease holder {holder} is none of the nodes"))?;
    nodes[victim].kill_nine()?;
    let killed_ms = now_ms();
    let survivor = &nodes[1 - victim];
    // What the dead node recorded is final now.
    let recorded: Vec<i64> = db
        .query(
            "SELECT place_id FROM job_progress WHERE job_id = $1",
            &[&job_id],
        )?
        .iter()
        .map(|row| row.get(0))
        .collect();
    assert!(!recorded.is_empty());

    let deadline = Instant::now() + Duration::from_secs(120);
    let record = loop {
        let record = get_json(&http, survivor, &key, &format!("/v1/admin/jobs/{job}")).await?;
        if record["state"] == "succeeded" {
            break record;
        }
        assert!(
            record["state"] == "running" || record["state"] == "queued",
            "{record}"
        );
        assert!(
            Instant::now() < deadline,
            "the survivor never finished the job: {record}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(record["resumed"], 1, "{record}");
    assert_eq!(
        record["progress"]["done"], record["progress"]["total"],
        "{record}"
    );
    assert_eq!(record["progress"]["total"], PLACES, "{record}");
    // The places the dead node had recorded keep the models it trained; the rest were trained
    // by the survivor, once each.
    let models = db.query(
        "SELECT place_id, (record->>'trained_at_ms')::BIGINT, written_by FROM models",
        &[],
    )?;
    assert_eq!(models.len() as u64, PLACES);
    for row in &models {
        let (place, trained_at, by): (i64, i64, Option<String>) =
            (row.get(0), row.get(1), row.get(2));
        assert!(trained_at >= started_ms, "place {place} was not retrained");
        if recorded.contains(&place) {
            assert!(
                trained_at <= killed_ms,
                "place {place}, recorded before the kill, was trained again"
            );
            assert_eq!(by.as_deref(), Some(holder.as_str()));
        } else {
            assert_eq!(by.as_deref(), Some(survivor.name.as_str()), "place {place}");
        }
    }
    eprintln!(
        "kill -9 of {holder} after {} of {PLACES} places; {} resumed and finished the job",
        recorded.len(),
        survivor.name
    );
    for node in nodes {
        node.stop()?;
    }
    Ok(())
}

/// Places of the kill test's map: enough that a one-thread retrain runs for a while.
const PLACES: u64 = 60;
