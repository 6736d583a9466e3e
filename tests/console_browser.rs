//! The web console in a real headless Chromium (Debian's `chromium`), driven through
//! `chromedriver` over WebDriver with fantoccini, against the real server on a loopback port with
//! the demo data in a temporary sled directory.
//!
//! The test signs in, browses places, opens a place and its kept templates, draws and saves an
//! annotation region with the mouse (read back over the API), answers an uploaded query, watches
//! a retrain reach `succeeded` live, previews gamma, creates a key, and checks that a query-role
//! key sees no admin controls and that a key revoked mid-session gets a clear message. It fails
//! on any error in the browser's console log.
//!
//! Without a browser the test prints a loud SKIPPED line and passes, unless
//! `CONSOLE_TEST_REQUIRE_BROWSER=1` (what `.ci/run` sets after installing chromium and
//! chromium-driver), where a missing browser fails. `CHROMIUM` and `CHROMEDRIVER` override the
//! binaries' paths. `UPDATE_CONSOLE_SCREENSHOTS=1` rewrites `docs/console/*.png`; otherwise the
//! screenshots go to `target/console-screenshots/`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use fantoccini::actions::{InputSource, MouseActions, PointerAction, MOUSE_BUTTON_LEFT};
use fantoccini::wd::WebDriverCompatibleCommand;
use fantoccini::{Client, ClientBuilder, Locator};
use placerec::api::server::{open_engine, Server};
use placerec::eval::synthetic::{render_frame, standard_conditions};
use placerec::jobs::demo;
use placerec::jobs::Engine;
use placerec::store::Role;
use serde_json::{json, Value};

#[path = "support/settings.rs"]
mod test_support_settings;
use test_support_settings::test_settings;

type AnyError = Box<dyn std::error::Error + Send + Sync>;
type TestResult = Result<(), AnyError>;

/// Demo places seeded; the query image is of the middle one.
const DEMO_PLACES: u64 = 20;
/// Scenes of the place whose page render time is measured.
const BIG_PLACE_SCENES: u32 = 20;
/// How long a page may take to show what a step waits for.
const STEP_TIMEOUT: Duration = Duration::from_secs(20);

fn binary(var: &str, default: &str) -> Option<PathBuf> {
    let path = std::env::var_os(var).map_or_else(|| PathBuf::from(default), PathBuf::from);
    path.exists().then_some(path)
}

/// chromedriver on a free loopback port, killed on drop.
struct Driver {
    child: Child,
    url: String,
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_port() -> Result<u16, AnyError> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

async fn start_driver(chromedriver: &Path) -> Result<Driver, AnyError> {
    let port = free_port()?;
    let child = Command::new(chromedriver)
        .arg(format!("--port={port}"))
        .arg("--allowed-ips=127.0.0.1")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()?;
    let driver = Driver {
        child,
        url: format!("http://127.0.0.1:{port}"),
    };
    let deadline = Instant::now() + Duration::from_secs(20);
    let http = reqwest::Client::new();
    loop {
        let ready = http
            .get(format!("{}/status", driver.url))
            .send()
            .await
            .ok()
            .filter(|r| r.status().is_success())
            .is_some();
        if ready {
            return Ok(driver);
        }
        if Instant::now() > deadline {
            return Err("chromedriver did not come up within 20 s".into());
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn open_browser(driver: &Driver, chromium: &Path) -> Result<Client, AnyError> {
    let profile = tempfile::tempdir()?;
    let mut caps = serde_json::Map::new();
    caps.insert(
        "goog:chromeOptions".into(),
        json!({
            "binary": chromium,
            // As the machine notes say: headless without a sandbox (CI runs as root), and no
            // background networking, which this closed network refuses.
            "args": [
                "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--disable-quic", "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync",
                format!("--window-size={},{}", WINDOW.0, WINDOW.1),
                format!("--user-data-dir={}", profile.path().display()),
            ],
        }),
    );
    caps.insert("goog:loggingPrefs".into(), json!({"browser": "ALL"}));
    let client = ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
        .capabilities(caps)
        .connect(&driver.url)
        .await?;
    // The profile must outlive the browser; the OS cleans /tmp.
    std::mem::forget(profile);
    Ok(client)
}

/// A chromedriver extension command: `POST /session/{id}/{path}` with a JSON body. fantoccini
/// covers the W3C commands; the browser log (`se/log`) and DevTools (`goog/cdp/execute`) are
/// chromedriver's own.
#[derive(Debug)]
struct DriverPost {
    path: &'static str,
    body: Value,
}

impl WebDriverCompatibleCommand for DriverPost {
    fn endpoint(
        &self,
        base_url: &url::Url,
        session_id: Option<&str>,
    ) -> Result<url::Url, url::ParseError> {
        base_url.join(&format!(
            "session/{}/{}",
            session_id.unwrap_or_default(),
            self.path
        ))
    }

    fn method_and_body(&self, _request_url: &url::Url) -> (http::Method, Option<String>) {
        (http::Method::POST, Some(self.body.to_string()))
    }
}

/// chromedriver's browser log (what the page printed to its console), drained by each read.
fn browser_log() -> DriverPost {
    DriverPost {
        path: "se/log",
        body: json!({"type": "browser"}),
    }
}

/// A Chrome DevTools command.
fn dev_tools(cmd: &str, params: Value) -> DriverPost {
    DriverPost {
        path: "goog/cdp/execute",
        body: json!({"cmd": cmd, "params": params}),
    }
}

/// Makes the browser fail every request whose URL matches one of `patterns` (none: unblock).
async fn block_urls(client: &Client, patterns: &[&str]) -> TestResult {
    client
        .issue_cmd(dev_tools("Network.enable", json!({})))
        .await?;
    client
        .issue_cmd(dev_tools(
            "Network.setBlockedURLs",
            json!({ "urls": patterns }),
        ))
        .await?;
    Ok(())
}

/// Fails on any SEVERE entry of the browser log since the last check, except the network errors
/// a step provoked on purpose (`expected`: substrings of such entries).
async fn assert_no_console_errors(client: &Client, step: &str, expected: &[&str]) -> TestResult {
    let log = client.issue_cmd(browser_log()).await?;
    let entries = log.as_array().cloned().unwrap_or_default();
    let errors: Vec<String> = entries
        .iter()
        .filter(|e| e["level"] == "SEVERE")
        .map(|e| e["message"].as_str().unwrap_or_default().to_string())
        .filter(|m| !expected.iter().any(|x| m.contains(x)))
        .collect();
    assert!(
        errors.is_empty(),
        "browser console errors during {step}: {errors:#?}"
    );
    Ok(())
}

/// The server with the demo data, and the admin key.
struct Site {
    server: Server,
    engine: Arc<Engine>,
    base: String,
    admin: String,
    _dir: tempfile::TempDir,
}

/// The site: `demo_places` demo places seeded and trained, raw frames kept or not.
async fn start_site(demo_places: u64, keep_raw_frames: bool) -> Result<Site, AnyError> {
    let dir = tempfile::tempdir()?;
    let mut settings = test_settings(dir.path());
    settings.limits.request_timeout_ms = 20_000;
    settings.keep_raw_frames = keep_raw_frames;
    let opened = settings.clone();
    let engine = tokio::task::spawn_blocking(move || open_engine(&opened)).await??;
    let seeded = engine.clone();
    let frames = u32::try_from(settings.frames_per_scene)?;
    tokio::task::spawn_blocking(move || demo::seed(&seeded, demo_places, frames, keep_raw_frames))
        .await??;
    let (admin, _) = engine.store().create_key(Role::Admin, "console test")?;
    let server = Server::start_with(engine.clone(), settings).await?;
    let waiter = engine.clone();
    let idle =
        tokio::task::spawn_blocking(move || waiter.wait_idle(Duration::from_secs(120))).await??;
    assert!(idle, "demo training did not finish");
    Ok(Site {
        base: format!("http://{}", server.addr()),
        server,
        engine,
        admin,
        _dir: dir,
    })
}

impl Site {
    async fn api(&self, method: reqwest::Method, path: &str, body: Option<Value>) -> Value {
        let mut request = reqwest::Client::new()
            .request(method, format!("{}{path}", self.base))
            .bearer_auth(&self.admin);
        if let Some(body) = body {
            request = request.json(&body);
        }
        match request.send().await {
            Ok(response) => response.json().await.unwrap_or(Value::Null),
            Err(e) => json!({"error": e.to_string()}),
        }
    }
}

/// Screenshots go to docs/console/ when asked for, else under target/.
fn screenshot_dir() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    if std::env::var_os("UPDATE_CONSOLE_SCREENSHOTS").is_some() {
        root.join("docs/console")
    } else {
        root.join("target/console-screenshots")
    }
}

/// Window width of the test browser, and the tallest page a screenshot shows whole.
const WINDOW: (u32, u32) = (1366, 900);
const TALLEST_SHOT: u32 = 2400;

/// A screenshot of the whole page (the window grown to the page's height, then restored).
async fn screenshot(client: &Client, name: &str) -> TestResult {
    let dir = screenshot_dir();
    std::fs::create_dir_all(&dir)?;
    // Let images that are on their way land first.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let height = client
        .execute("return document.documentElement.scrollHeight;", vec![])
        .await?
        .as_u64()
        .map_or(WINDOW.1, |h| u32::try_from(h).unwrap_or(TALLEST_SHOT))
        .clamp(WINDOW.1, TALLEST_SHOT);
    client.set_window_size(WINDOW.0, height).await?;
    let shot = client.screenshot().await;
    client.set_window_size(WINDOW.0, WINDOW.1).await?;
    std::fs::write(dir.join(format!("{name}.png")), shot?)?;
    Ok(())
}

async fn wait_for(client: &Client, css: &str) -> Result<fantoccini::elements::Element, AnyError> {
    client
        .wait()
        .at_most(STEP_TIMEOUT)
        .for_element(Locator::Css(css))
        .await
        .map_err(|e| format!("waiting for {css}: {e}").into())
}

async fn visible_text(client: &Client, css: &str) -> Result<String, AnyError> {
    Ok(wait_for(client, css).await?.text().await?)
}

async fn count(client: &Client, css: &str) -> Result<usize, AnyError> {
    Ok(client.find_all(Locator::Css(css)).await?.len())
}

/// The role the header shows for the signed-in key.
async fn shown_role(client: &Client) -> Result<Option<String>, AnyError> {
    Ok(wait_for(client, "#session-role[data-role]")
        .await?
        .attr("data-role")
        .await?)
}

/// Every visible control has an accessible name: a `<label for>`, a wrapping label, `aria-label`,
/// `aria-labelledby`, or (buttons and links) its text.
async fn assert_controls_labelled(client: &Client, page: &str) -> TestResult {
    let unlabelled = client
        .execute(
            "return [...document.querySelectorAll('input, select, textarea, button, a[href]')]\
               .filter(e => e.offsetParent !== null && e.type !== 'hidden')\
               .filter(e => !(e.getAttribute('aria-label') || e.getAttribute('aria-labelledby')\
                 || (e.id && document.querySelector(`label[for=\"${e.id}\"]`)) || e.closest('label')\
                 || ((e.tagName === 'BUTTON' || e.tagName === 'A') && e.textContent.trim())))\
               .map(e => e.outerHTML.slice(0, 120));",
            vec![],
        )
        .await?;
    let unlabelled = unlabelled.as_array().cloned().unwrap_or_default();
    assert!(
        unlabelled.is_empty(),
        "unlabelled controls on {page}: {unlabelled:#?}"
    );
    Ok(())
}

/// Waits until exactly `n` elements match (a search narrowing a list, say).
async fn wait_count(client: &Client, css: &str, n: usize) -> TestResult {
    let deadline = Instant::now() + STEP_TIMEOUT;
    loop {
        let seen = count(client, css).await?;
        if seen == n {
            return Ok(());
        }
        if Instant::now() > deadline {
            return Err(format!("{seen} elements match {css}, expected {n}").into());
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn go(client: &Client, site: &Site, route: &str) -> TestResult {
    client.goto(&format!("{}/{route}", site.base)).await?;
    Ok(())
}

async fn sign_in(client: &Client, site: &Site, key: &str) -> TestResult {
    go(client, site, "").await?;
    let input = wait_for(client, "#signin-key").await?;
    input.clear().await?;
    input.send_keys(key).await?;
    wait_for(client, "#signin-submit").await?.click().await?;
    wait_for(client, "#session-role[data-role]").await?;
    Ok(())
}

/// A place with 20 scenes (five conditions, four visits each), for the render-time check.
async fn add_big_place(site: &Site) -> Result<u64, AnyError> {
    let place = site
        .api(
            reqwest::Method::POST,
            "/v1/places",
            Some(json!({"name": "Boiler hall (20 scenes)", "labels": ["big"]})),
        )
        .await["id"]
        .as_u64()
        .ok_or("place id")?;
    let conditions = standard_conditions();
    let cfg = demo::demo_synth_config();
    let http = reqwest::Client::new();
    for k in 0..BIG_PLACE_SCENES {
        let condition = &conditions[k as usize % conditions.len()];
        let jpeg = demo::encode_jpeg(&render_frame(90, condition, k / 5, &cfg))?;
        let form = reqwest::multipart::Form::new()
            .text("meta", json!({"condition": condition.name}).to_string())
            .part(
                "frame",
                reqwest::multipart::Part::bytes(jpeg).mime_str("image/jpeg")?,
            );
        let response = http
            .post(format!("{}/v1/places/{place}/scenes", site.base))
            .bearer_auth(&site.admin)
            .multipart(form)
            .send()
            .await?;
        assert_eq!(response.status(), reqwest::StatusCode::CREATED);
    }
    Ok(place)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_console_works_in_a_real_browser() -> TestResult {
    let required = std::env::var_os("CONSOLE_TEST_REQUIRE_BROWSER").is_some();
    let (Some(chromium), Some(chromedriver)) = (
        binary("CHROMIUM", "/usr/bin/chromium"),
        binary("CHROMEDRIVER", "/usr/bin/chromedriver"),
    ) else {
        assert!(
            !required,
            "CONSOLE_TEST_REQUIRE_BROWSER is set but chromium or chromedriver is missing"
        );
        eprintln!(
            "\n********\nSKIPPED the_console_works_in_a_real_browser: no /usr/bin/chromium and \
             /usr/bin/chromedriver (apt-get install chromium chromium-driver, or set CHROMIUM and \
             CHROMEDRIVER)\n********\n"
        );
        return Ok(());
    };
    let site = start_site(DEMO_PLACES, true).await?;
    let big_place = add_big_place(&site).await?;
    let bare = start_site(1, false).await?;
    let driver = start_driver(&chromedriver).await?;
    let client = open_browser(&driver, &chromium).await?;
    let mut outcome = drive(&client, &site, big_place).await;
    if outcome.is_ok() {
        outcome = without_raw_frames(&client, &bare).await;
    }
    let _ = client.close().await;
    drop(driver);
    site.server.shutdown().await?;
    bare.server.shutdown().await?;
    outcome
}

/// A server that keeps no raw frames: the place page says so where the images would be.
async fn without_raw_frames(client: &Client, site: &Site) -> TestResult {
    sign_in(client, site, &site.admin).await?;
    let place = site.engine.store().place_ids()?[0];
    go(client, site, &format!("#/places/{place}")).await?;
    let placeholder = visible_text(client, ".scene-card .frame-not-kept").await?;
    assert!(placeholder.contains("keep_raw_frames"), "{placeholder:?}");
    assert_eq!(count(client, ".scene-card img").await?, 0);
    assert_no_console_errors(client, "raw frames off", &[]).await
}

async fn drive(client: &Client, site: &Site, big_place: u64) -> TestResult {
    // Signed out: the sign-in form, and nothing else works.
    go(client, site, "").await?;
    wait_for(client, "#signin-key").await?;
    screenshot(client, "signin").await?;
    sign_in(client, site, &site.admin).await?;
    assert_eq!(shown_role(client).await?.as_deref(), Some("admin"));

    // Places: the list with thumbnails, and search.
    go(client, site, "#/places").await?;
    wait_for(client, ".place-row").await?;
    assert!(count(client, ".place-row").await? >= DEMO_PLACES as usize);
    wait_for(client, ".place-row img").await?;
    screenshot(client, "places").await?;
    let search = wait_for(client, "#place-search").await?;
    search.send_keys("boiler").await?;
    wait_for(
        client,
        &format!(".place-row[data-place-id=\"{big_place}\"]"),
    )
    .await?;
    wait_count(client, ".place-row", 1).await?;
    assert_controls_labelled(client, "places").await?;
    // Keyboard: focus the row and press Enter to open the place.
    client
        .execute("document.querySelector('.place-row').focus();", vec![])
        .await?;
    client.active_element().await?.send_keys("\u{E007}").await?;
    wait_for(
        client,
        &format!("#place-page[data-place-id=\"{big_place}\"]"),
    )
    .await?;
    assert_no_console_errors(client, "places", &[]).await?;

    // A demo place: its kept templates are the model's.
    let first = site.engine.store().place_ids()?[0];
    let model = site
        .api(reqwest::Method::GET, &format!("/v1/places/{first}"), None)
        .await["model"]
        .clone();
    go(client, site, &format!("#/places/{first}")).await?;
    wait_for(client, "#place-page[data-render-ms]").await?;
    wait_for(client, ".rho-chart .gamma-cut").await?;
    let kept = model["kept_scene_ids"].as_array().ok_or("kept ids")?;
    assert_eq!(
        count(client, ".scene-card[data-kept=\"true\"]").await?,
        kept.len()
    );
    for id in kept {
        wait_for(
            client,
            &format!(".scene-card[data-scene-id=\"{id}\"][data-kept=\"true\"]"),
        )
        .await?;
    }
    assert!(visible_text(client, "#model-facts").await?.contains("1"));
    screenshot(client, "place").await?;
    assert_controls_labelled(client, "place").await?;

    // Draw an annotation region with the mouse on a template image, save, read it back.
    wait_for(client, "#annotation-new").await?.click().await?;
    wait_for(client, "#annotation-text")
        .await?
        .send_keys("gauge 7 cracked")
        .await?;
    let payload = wait_for(client, "#annotation-payload").await?;
    payload.clear().await?;
    payload.send_keys("{\"severity\": ").await?;
    let save = wait_for(client, "#annotation-save").await?;
    wait_for(client, "#annotation-payload-error:not(:empty)").await?;
    assert!(
        save.attr("disabled").await?.is_some(),
        "save enabled on bad JSON"
    );
    payload.send_keys("3}").await?;
    client
        .wait()
        .at_most(STEP_TIMEOUT)
        .for_element(Locator::Css("#annotation-save:not([disabled])"))
        .await?;
    let canvas = wait_for(client, "#region-canvas").await?;
    let drag = MouseActions::new("mouse".into())
        .then(PointerAction::MoveToElement {
            element: canvas.clone(),
            duration: None,
            x: -40.0,
            y: -30.0,
        })
        .then(PointerAction::Down {
            button: MOUSE_BUTTON_LEFT,
        })
        .then(PointerAction::MoveToElement {
            element: canvas.clone(),
            duration: Some(Duration::from_millis(150)),
            x: 30.0,
            y: 25.0,
        })
        .then(PointerAction::Up {
            button: MOUSE_BUTTON_LEFT,
        });
    client.perform_actions(drag).await?;
    let width: u64 = wait_for(client, "#region-w")
        .await?
        .prop("value")
        .await?
        .unwrap_or_default()
        .parse()?;
    assert!(width > 0, "the drag drew no region");
    screenshot(client, "annotation").await?;
    save.click().await?;
    wait_for(client, ".annotation .region-box").await?;
    let annotations = site
        .api(
            reqwest::Method::GET,
            &format!("/v1/places/{first}/annotations"),
            None,
        )
        .await;
    let saved = annotations
        .as_array()
        .ok_or("annotations")?
        .iter()
        .find(|a| a["text"] == "gauge 7 cracked")
        .ok_or("the drawn annotation was not saved")?
        .clone();
    assert_eq!(saved["payload"], json!({"severity": 3}));
    assert_eq!(saved["region"]["width"].as_u64(), Some(width));
    let scene = saved["region"]["scene"].as_u64().ok_or("region scene")?;
    assert!(kept.iter().any(|k| k.as_u64() == Some(scene)));
    assert_no_console_errors(client, "annotation", &[]).await?;

    // The 20-scene place renders within 300 ms of its data; thumbnails are small.
    go(client, site, &format!("#/places/{big_place}")).await?;
    let page = wait_for(
        client,
        &format!("#place-page[data-place-id=\"{big_place}\"][data-render-ms]"),
    )
    .await?;
    let render_ms: f64 = page
        .attr("data-render-ms")
        .await?
        .unwrap_or_default()
        .parse()?;
    assert_eq!(
        count(client, ".scene-card").await?,
        BIG_PLACE_SCENES as usize
    );
    client
        .wait()
        .at_most(STEP_TIMEOUT)
        .for_element(Locator::Css(".scene-card img[src^=\"blob:\"]"))
        .await?;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let sizes = client
        .execute(
            "return performance.getEntriesByType('resource')\
               .filter(e => e.name.includes('/thumbnail'))\
               .map(e => e.encodedBodySize || e.transferSize);",
            vec![],
        )
        .await?;
    let sizes: Vec<u64> = sizes
        .as_array()
        .ok_or("sizes")?
        .iter()
        .filter_map(Value::as_u64)
        .collect();
    let largest = sizes.iter().copied().max().unwrap_or(0);
    // Nothing the page loaded came from anywhere but this server (no CDN).
    let foreign = client
        .execute(
            "return performance.getEntriesByType('resource')\
               .map(e => e.name).filter(n => !n.startsWith(location.origin));",
            vec![],
        )
        .await?;
    assert_eq!(foreign, json!([]), "requests off the server");
    eprintln!(
        "console speed: place page of {BIG_PLACE_SCENES} scenes rendered in {render_ms:.1} ms after \
         its data arrived; {} thumbnails, largest {largest} bytes",
        sizes.len()
    );
    assert!(render_ms <= 300.0, "render took {render_ms} ms");
    assert!(!sizes.is_empty(), "no thumbnail was fetched");
    assert!(largest <= 20 * 1024, "a thumbnail of {largest} bytes");

    // A place with no scenes says so.
    let empty = site
        .api(
            reqwest::Method::POST,
            "/v1/places",
            Some(json!({"name": "Empty corridor"})),
        )
        .await["id"]
        .as_u64()
        .ok_or("empty place")?;
    go(client, site, &format!("#/places/{empty}")).await?;
    wait_for(client, "#place-empty").await?;
    assert_no_console_errors(client, "place pages", &[]).await?;

    // Frames that fail to load show a clear placeholder, not a broken image. The browser itself
    // refuses the frame requests (a fresh page, so nothing comes from the page's object URLs).
    block_urls(client, &["*/frames/*"]).await?;
    client.refresh().await?;
    go(client, site, &format!("#/places/{big_place}")).await?;
    let failed = visible_text(client, ".image-failed").await?;
    assert!(!failed.is_empty(), "an empty failure placeholder");
    screenshot(client, "image-failed").await?;
    block_urls(client, &[]).await?;
    assert_no_console_errors(client, "failed images", &["ERR_BLOCKED_BY_CLIENT"]).await?;

    // Query tester: upload the demo query and see its place.
    let query_place = DEMO_PLACES / 2;
    let expected = site.engine.store().place_ids()?[query_place as usize];
    let image = tempfile::Builder::new().suffix(".jpg").tempfile()?;
    std::fs::write(image.path(), demo::query_image(query_place)?)?;
    go(client, site, "#/query").await?;
    wait_for(client, "#query-file")
        .await?
        .send_keys(&image.path().display().to_string())
        .await?;
    wait_for(client, "#query-result[data-status]").await?;
    let answered = wait_for(client, "#query-place").await?;
    assert_eq!(
        answered.attr("data-place-id").await?,
        Some(expected.to_string())
    );
    wait_for(client, "#query-template img").await?;
    assert!(visible_text(client, "#query-timing").await?.contains("ms"));
    screenshot(client, "query").await?;
    assert_controls_labelled(client, "query").await?;
    assert_no_console_errors(client, "query", &[]).await?;

    // Jobs: a retrain queued from the page reaches succeeded without a reload.
    go(client, site, "#/jobs").await?;
    wait_for(client, "#jobs-live").await?;
    let before = site
        .api(reqwest::Method::GET, "/v1/admin/jobs?limit=1", None)
        .await["items"][0]["id"]
        .as_u64()
        .unwrap_or(0);
    wait_for(client, "#retrain-all").await?.click().await?;
    let deadline = Instant::now() + Duration::from_secs(60);
    let job = loop {
        let latest = site
            .api(reqwest::Method::GET, "/v1/admin/jobs?limit=1", None)
            .await["items"][0]
            .clone();
        if latest["id"].as_u64().unwrap_or(0) > before {
            break latest["id"].as_u64().unwrap_or(0);
        }
        assert!(Instant::now() < deadline, "the retrain was not queued");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    client
        .wait()
        .at_most(Duration::from_secs(60))
        .for_element(Locator::Css(&format!(
            ".job-row[data-job-id=\"{job}\"][data-state=\"succeeded\"]"
        )))
        .await?;
    screenshot(client, "jobs").await?;
    assert_controls_labelled(client, "jobs").await?;
    assert_no_console_errors(client, "jobs", &[]).await?;

    // Settings: moving gamma previews what the map would keep before saving.
    go(client, site, "#/settings").await?;
    wait_for(client, "#setting-gamma").await?;
    let preview_before = visible_text(client, "#gamma-preview")
        .await
        .unwrap_or_default();
    client
        .execute(
            "const g = document.querySelector('#setting-gamma'); g.value = '0.3'; \
             g.dispatchEvent(new Event('input', {bubbles: true}));",
            vec![],
        )
        .await?;
    let deadline = Instant::now() + STEP_TIMEOUT;
    loop {
        let text = visible_text(client, "#gamma-preview").await?;
        if text.contains("0.30") && text != preview_before {
            break;
        }
        assert!(Instant::now() < deadline, "no gamma preview: {text:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    wait_for(client, "svg#pr-curve").await?;
    wait_for(client, "svg#gamma-curve").await?;
    wait_for(client, "svg#gamma-recall-curve .recall-point").await?;
    screenshot(client, "settings").await?;
    assert_controls_labelled(client, "settings").await?;
    assert_no_console_errors(client, "settings", &[]).await?;

    // Keys: create a query key (shown once), then use it.
    go(client, site, "#/keys").await?;
    wait_for(client, ".key-row").await?;
    wait_for(client, "#key-role")
        .await?
        .select_by_value("query")
        .await?;
    wait_for(client, "#key-create").await?.click().await?;
    let created = wait_for(client, "#key-created-value").await?;
    let query_key = created.prop("value").await?.unwrap_or_default();
    assert!(query_key.starts_with("prk_"), "{query_key:?}");
    wait_for(client, "#key-copy").await?;
    screenshot(client, "keys").await?;
    assert_controls_labelled(client, "keys").await?;
    assert_no_console_errors(client, "keys", &[]).await?;

    // A query-role key sees no admin or editing controls.
    wait_for(client, "#signout").await?.click().await?;
    sign_in(client, site, &query_key).await?;
    assert_eq!(shown_role(client).await?.as_deref(), Some("query"));
    for admin_only in ["jobs", "settings", "keys"] {
        assert_eq!(
            count(client, &format!("#nav-{admin_only}")).await?,
            0,
            "{admin_only} offered to a query key"
        );
    }
    go(client, site, &format!("#/places/{first}")).await?;
    wait_for(client, "#place-page[data-render-ms]").await?;
    assert_eq!(count(client, "#annotation-new").await?, 0);
    assert_eq!(
        count(client, ".annotation-edit, .annotation-delete").await?,
        0
    );

    // The key is revoked mid-session: the next request says so and asks to sign in again.
    let keys = site.api(reqwest::Method::GET, "/v1/admin/keys", None).await;
    let key_id = keys
        .as_array()
        .or_else(|| keys["items"].as_array())
        .ok_or("keys")?
        .iter()
        .filter(|k| k["role"] == "query")
        .filter_map(|k| k["id"].as_u64())
        .max()
        .ok_or("query key id")?;
    site.api(
        reqwest::Method::DELETE,
        &format!("/v1/admin/keys/{key_id}"),
        None,
    )
    .await;
    go(client, site, "#/places").await?;
    let message = visible_text(client, "#signin-message").await?;
    assert!(message.to_lowercase().contains("revoked"), "{message:?}");
    // The refused requests were the point of this step.
    assert_no_console_errors(client, "revoked key", &["401"]).await?;
    Ok(())
}
