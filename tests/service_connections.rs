//! Connection hardening of the service over real loopback TCP: slow-header and idle connections are
//! closed at their timeouts while normal clients keep being served, the connection cap holds new
//! connections back until a slot frees, a declared oversize body is refused at once, and shutdown
//! drains in-flight requests without waiting for connections that never sent one.

use std::net::SocketAddr;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use placerec::api::server::{open_engine, Server};
use placerec::api::settings::Settings;
use placerec::store::Role;
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::time::Instant;

type AnyError = Box<dyn std::error::Error + Send + Sync>;
type TestResult = Result<(), AnyError>;

/// Longest a test waits for anything; far beyond every deadline under test.
const PATIENCE: Duration = Duration::from_secs(10);

#[path = "support/settings.rs"]
mod test_support_settings;

/// The shared small settings with a 1 MiB image body limit, which the 413 tests are written against.
fn test_settings(dir: &Path) -> Settings {
    let mut s = test_support_settings::test_settings(dir);
    s.limits.body_bytes = 1024 * 1024;
    s
}

/// A server on a loopback port with an admin key.
async fn start(settings: Settings) -> Result<(Server, String), AnyError> {
    let opened = settings.clone();
    let engine = tokio::task::spawn_blocking(move || open_engine(&opened)).await??;
    let (admin, _) = engine.store().create_key(Role::Admin, "admin")?;
    let server = Server::start_with(engine, settings).await?;
    Ok((server, admin))
}

/// Reads until the server closes the connection (EOF or reset); returns what it sent.
async fn read_to_close(stream: &mut TcpStream) -> Result<Vec<u8>, AnyError> {
    let mut got = Vec::new();
    let mut chunk = [0u8; 1024];
    loop {
        match tokio::time::timeout(PATIENCE, stream.read(&mut chunk)).await {
            Err(_) => return Err("the server kept the connection open".into()),
            Ok(Ok(0)) | Ok(Err(_)) => return Ok(got),
            Ok(Ok(n)) => got.extend_from_slice(&chunk[..n]),
        }
    }
}

/// One HTTP/1.1 response read off a raw stream: status, lower-cased head and body.
struct RawResponse {
    status: u16,
    head: String,
    body: Vec<u8>,
}

async fn read_response(stream: &mut TcpStream) -> Result<RawResponse, AnyError> {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 1024];
    let head_end = loop {
        if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break i + 4;
        }
        let n = stream.read(&mut chunk).await?;
        if n == 0 {
            return Err(format!("closed before a response head: {buf:?}").into());
        }
        buf.extend_from_slice(&chunk[..n]);
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).to_ascii_lowercase();
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| format!("no status in {head:?}"))?;
    let length: usize = head
        .lines()
        .find_map(|l| l.strip_prefix("content-length:"))
        .and_then(|v| v.trim().parse().ok())
        .ok_or_else(|| format!("no content-length in {head:?}"))?;
    let mut body = buf[head_end..].to_vec();
    while body.len() < length {
        let n = stream.read(&mut chunk).await?;
        if n == 0 {
            return Err("closed inside a response body".into());
        }
        body.extend_from_slice(&chunk[..n]);
    }
    Ok(RawResponse { status, head, body })
}

const HEALTHZ: &[u8] = b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n";

/// Sends a request line, then one header byte every 0.4 s until the server closes; returns how
/// long the connection stayed open.
async fn slow_header(addr: SocketAddr) -> Result<Duration, AnyError> {
    let mut stream = TcpStream::connect(addr).await?;
    let started = Instant::now();
    stream.write_all(b"GET /healthz HTTP/1.1\r\n").await?;
    let mut header = b"X-Slow: ".iter().copied().chain(std::iter::repeat(b'a'));
    let mut chunk = [0u8; 256];
    loop {
        tokio::select! {
            read = stream.read(&mut chunk) => match read {
                Ok(0) | Err(_) => return Ok(started.elapsed()),
                Ok(n) => return Err(format!("answered a head never completed: {:?}", &chunk[..n]).into()),
            },
            () = tokio::time::sleep(Duration::from_millis(400)) => {
                let byte = header.next().unwrap_or(b'a');
                if stream.write_all(&[byte]).await.is_err() {
                    return Ok(started.elapsed());
                }
            }
        }
        if started.elapsed() > PATIENCE {
            return Err("slow-header connection still open".into());
        }
    }
}

/// Connects and sends nothing; returns how long the connection stayed open.
async fn silent(addr: SocketAddr) -> Result<Duration, AnyError> {
    let mut stream = TcpStream::connect(addr).await?;
    let started = Instant::now();
    let got = read_to_close(&mut stream).await?;
    if !got.is_empty() {
        return Err(format!("a silent connection got {got:?}").into());
    }
    Ok(started.elapsed())
}

/// Completes one keep-alive request, then idles; returns how long after the response the
/// connection stayed open.
async fn idle_after_request(addr: SocketAddr) -> Result<Duration, AnyError> {
    let mut stream = TcpStream::connect(addr).await?;
    stream.write_all(HEALTHZ).await?;
    let response = read_response(&mut stream).await?;
    if response.status != 200 {
        return Err(format!("healthz answered {}", response.status).into());
    }
    let answered = Instant::now();
    read_to_close(&mut stream).await?;
    Ok(answered.elapsed())
}

/// Requests `/healthz` every 100 ms until `stop`; every answer must be 200.
fn normal_client(
    base: String,
    stop: Arc<AtomicBool>,
) -> tokio::task::JoinHandle<Result<usize, AnyError>> {
    tokio::spawn(async move {
        let http = reqwest::Client::builder()
            .timeout(Duration::from_secs(2))
            .build()?;
        let mut served = 0;
        while !stop.load(Ordering::SeqCst) {
            let response = http.get(format!("{base}/healthz")).send().await?;
            if response.status() != reqwest::StatusCode::OK {
                return Err(format!("healthz answered {}", response.status()).into());
            }
            served += 1;
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        Ok(served)
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_header_and_idle_connections_are_closed_while_clients_are_served() -> TestResult {
    let dir = tempfile::tempdir()?;
    let mut settings = test_settings(dir.path());
    settings.limits.header_read_timeout_ms = 1_000;
    settings.limits.idle_timeout_ms = 1_000;
    let (server, _) = start(settings).await?;
    let addr = server.addr();
    let stop = Arc::new(AtomicBool::new(false));
    let client = normal_client(format!("http://{addr}"), Arc::clone(&stop));
    let mut slow = Vec::new();
    let mut idle = Vec::new();
    for i in 0..40 {
        slow.push(tokio::spawn(slow_header(addr)));
        idle.push(if i % 2 == 0 {
            tokio::spawn(silent(addr))
        } else {
            tokio::spawn(idle_after_request(addr))
        });
    }
    let limit = Duration::from_millis(1_000 + 1_000);
    for (kind, tasks) in [("slow-header", slow), ("idle", idle)] {
        for (i, task) in tasks.into_iter().enumerate() {
            let open = task
                .await?
                .map_err(|e| format!("{kind} connection {i}: {e}"))?;
            assert!(open <= limit, "{kind} connection {i} open for {open:?}");
            // Closed by its deadline, not at once (nor by some earlier error).
            assert!(
                open >= Duration::from_millis(900),
                "{kind} connection {i} closed after only {open:?}"
            );
        }
    }
    stop.store(true, Ordering::SeqCst);
    let served = client.await??;
    assert!(served >= 10, "the normal client got only {served} answers");
    server.shutdown().await?;
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_and_header_timeouts_are_separate() -> TestResult {
    let dir = tempfile::tempdir()?;
    let mut settings = test_settings(dir.path());
    settings.limits.header_read_timeout_ms = 500;
    settings.limits.idle_timeout_ms = 3_000;
    let (server, _) = start(settings).await?;
    let mut stream = TcpStream::connect(server.addr()).await?;
    stream.write_all(HEALTHZ).await?;
    assert_eq!(read_response(&mut stream).await?.status, 200);
    // Idle for three header timeouts: the idle timeout, not the header one, applies between requests.
    tokio::time::sleep(Duration::from_millis(1_500)).await;
    stream.write_all(HEALTHZ).await?;
    assert_eq!(read_response(&mut stream).await?.status, 200);
    // A head started after the idle gap still gets only the header timeout, from its first byte.
    let started = Instant::now();
    stream.write_all(b"GET /healthz HTTP/1.1\r\n").await?;
    let got = read_to_close(&mut stream).await?;
    let open = started.elapsed();
    assert!(got.is_empty(), "answered an incomplete head: {got:?}");
    assert!(
        open >= Duration::from_millis(400) && open <= Duration::from_millis(1_500),
        "incomplete head open for {open:?}"
    );
    server.shutdown().await?;
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connection_cap_holds_new_connections_until_a_slot_frees() -> TestResult {
    let dir = tempfile::tempdir()?;
    let mut settings = test_settings(dir.path());
    settings.limits.max_connections = 4;
    settings.limits.header_read_timeout_ms = 5_000;
    let (server, _) = start(settings).await?;
    let addr = server.addr();
    let base = format!("http://{addr}");
    let mut holders = Vec::new();
    for _ in 0..4 {
        let mut stream = TcpStream::connect(addr).await?;
        // A completed request proves the connection was accepted and holds a slot.
        stream.write_all(HEALTHZ).await?;
        assert_eq!(read_response(&mut stream).await?.status, 200);
        holders.push(stream);
    }
    // Beyond the cap the kernel still completes the handshake, but the server does not accept:
    // the requests wait unanswered.
    let mut waiting = Vec::new();
    for _ in 0..3 {
        let mut stream = TcpStream::connect(addr).await?;
        stream.write_all(HEALTHZ).await?;
        waiting.push(stream);
    }
    let http = reqwest::Client::builder()
        .timeout(Duration::from_millis(300))
        .build()?;
    let refused = http.get(format!("{base}/healthz")).send().await;
    assert!(
        refused.as_ref().is_err_and(|e| e.is_timeout()),
        "a client beyond the cap was answered: {refused:?}"
    );
    let mut probe = [0u8; 16];
    let early = tokio::time::timeout(Duration::from_millis(200), waiting[0].peek(&mut probe)).await;
    assert!(early.is_err(), "a connection beyond the cap was served");
    // Freeing the slots lets the waiting connections in, in order, with their requests intact.
    let freed = Instant::now();
    drop(holders);
    for (i, stream) in waiting.iter_mut().enumerate() {
        let response = tokio::time::timeout(Duration::from_secs(1), read_response(stream))
            .await
            .map_err(|_| format!("waiting connection {i} not served after the slots freed"))??;
        assert_eq!(response.status, 200);
    }
    assert!(freed.elapsed() < Duration::from_secs(1));
    drop(waiting);
    let http = reqwest::Client::builder()
        .timeout(Duration::from_secs(2))
        .build()?;
    for _ in 0..5 {
        let response = http.get(format!("{base}/healthz")).send().await?;
        assert_eq!(response.status(), reqwest::StatusCode::OK);
    }
    let metrics = http
        .get(format!("{base}/metrics"))
        .send()
        .await?
        .text()
        .await?;
    assert!(
        metrics.contains("placerec_http_connections_open"),
        "no open-connections gauge in /metrics"
    );
    server.shutdown().await?;
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn declared_oversize_body_gets_413_at_once() -> TestResult {
    let dir = tempfile::tempdir()?;
    let (server, admin) = start(test_settings(dir.path())).await?;
    let cases = [
        // Image routes: `limits.body_bytes` (1 MiB here).
        ("/v1/query", "image/png", "10000000000"),
        (
            "/v1/places/1/scenes",
            "multipart/form-data; boundary=x",
            "1048577",
        ),
        // JSON routes: `limits.json_bytes` (64 KiB here).
        ("/v1/places", "application/json", "65537"),
    ];
    for (path, content_type, length) in cases {
        let mut stream = TcpStream::connect(server.addr()).await?;
        let head = format!(
            "POST {path} HTTP/1.1\r\nHost: localhost\r\nAuthorization: Bearer {admin}\r\n\
             Content-Type: {content_type}\r\nContent-Length: {length}\r\n\r\n"
        );
        stream.write_all(head.as_bytes()).await?;
        // No body follows: the answer must not wait for one.
        let response = tokio::time::timeout(Duration::from_secs(1), read_response(&mut stream))
            .await
            .map_err(|_| format!("{path}: no answer within 1 s"))??;
        assert_eq!(response.status, 413, "{path}: {}", response.head);
        assert!(
            response
                .head
                .contains("content-type: application/problem+json"),
            "{path}: {}",
            response.head
        );
        let problem: Value = serde_json::from_slice(&response.body)?;
        assert_eq!(
            problem["type"], "https://placerec.dev/problems/payload-too-large",
            "{path}: {problem}"
        );
    }
    // A body within the limit is still read and answered.
    let http = reqwest::Client::new();
    let response = http
        .post(format!("http://{}/v1/places", server.addr()))
        .bearer_auth(&admin)
        .json(&serde_json::json!({"name": "within the limit"}))
        .send()
        .await?;
    assert_eq!(response.status(), reqwest::StatusCode::CREATED);
    server.shutdown().await?;
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_finishes_requests_in_flight_and_not_silent_connections() -> TestResult {
    let dir = tempfile::tempdir()?;
    let mut settings = test_settings(dir.path());
    settings.limits.header_read_timeout_ms = 20_000;
    settings.limits.idle_timeout_ms = 20_000;
    let (server, admin) = start(settings).await?;
    let addr = server.addr();
    let mut silent = TcpStream::connect(addr).await?;
    let mut idle = TcpStream::connect(addr).await?;
    idle.write_all(HEALTHZ).await?;
    assert_eq!(read_response(&mut idle).await?.status, 200);
    // A request in flight: its head is in, half of its body is not.
    let body = br#"{"name": "created during shutdown"}"#;
    let (first, rest) = body.split_at(body.len() / 2);
    let mut busy = TcpStream::connect(addr).await?;
    let head = format!(
        "POST /v1/places HTTP/1.1\r\nHost: localhost\r\nAuthorization: Bearer {admin}\r\n\
         Content-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    busy.write_all(head.as_bytes()).await?;
    busy.write_all(first).await?;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let started = Instant::now();
    let finished = Arc::new(AtomicUsize::new(0));
    let done = Arc::clone(&finished);
    let shutdown = tokio::spawn(async move {
        let result = server.shutdown().await;
        done.store(1, Ordering::SeqCst);
        result
    });
    // The connections without a request are closed at once, not at their 20 s timeouts.
    let closed = tokio::time::timeout(Duration::from_secs(2), async {
        read_to_close(&mut silent).await?;
        read_to_close(&mut idle).await
    })
    .await
    .map_err(|_| "a connection without a request held the shutdown")??;
    assert!(closed.is_empty());
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(
        finished.load(Ordering::SeqCst),
        0,
        "shutdown did not wait for the request in flight"
    );
    busy.write_all(rest).await?;
    let response = read_response(&mut busy).await?;
    assert_eq!(response.status, 201, "{}", response.head);
    tokio::time::timeout(Duration::from_secs(5), shutdown)
        .await
        .map_err(|_| "shutdown did not finish after the last request")???;
    assert!(started.elapsed() < Duration::from_secs(5));
    Ok(())
}
