//! The accept loop and per-connection hardening: a header-read timeout, an idle keep-alive
//! timeout and a cap on open connections, with graceful shutdown.
//!
//! Why not hyper's own `header_read_timeout`: in hyper 1.13 (`proto/h1/conn.rs`,
//! `poll_read_head`) its timer starts whenever the connection begins waiting for a request head,
//! which on a keep-alive connection is the end of the previous response. The idle gap and the
//! head would then share one deadline, so the two could not be set apart (a 5 s header timeout
//! would also close keep-alive connections after 5 s). The IO wrapper below keeps them apart:
//!
//! - head: from the accept (first request) or from the first byte after an idle gap (later
//!   requests) until hyper hands the complete head to the service, at most `header_read`;
//! - idle: from the end of a response to the first byte of the next request, at most `idle`;
//! - busy (a request in the service or its response being written): no connection deadline;
//!   the request deadline of [`super::server::app`] bounds the handler, body reading included.
//!
//! A deadline is checked whenever hyper reads and finds nothing, with a timer that wakes the
//! connection's task, so an expired connection is closed at its deadline (the read fails and
//! hyper drops the connection without a response: there is no request to answer).
//!
//! The cap is backpressure: at `max_connections` the loop stops calling `accept`, so new
//! connections wait in the kernel's listen backlog and are served in order as slots free,
//! rather than being accepted and closed at once. Closing would turn every flood into errors
//! for the legitimate clients caught in it and costs an accept per refused attempt; waiting is
//! bounded because every slot is freed within `header_read` or `idle` unless it carries a
//! request, and a request is bounded by the request deadline.

use std::convert::Infallible;
use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::task::{Context, Poll, Waker};
use std::time::Duration;

use axum::body::Body;
use axum::Router;
use bytes::Bytes;
use hyper::body::{Frame, Incoming, SizeHint};
use hyper::server::conn::http1;
use hyper::{Request, Response};
use hyper_util::rt::TokioIo;
use hyper_util::server::graceful::GracefulShutdown;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;
use tokio::time::{Instant, Sleep};
use tower::ServiceExt;

use super::settings::Settings;

/// Gauge of the connections open now.
pub const OPEN_CONNECTIONS: &str = "placerec_http_connections_open";
/// Counter of connections closed by a timeout, labelled `phase` = `header` or `idle`.
pub const CONNECTION_TIMEOUTS: &str = "placerec_http_connection_timeouts_total";

/// The connection limits of `limits.*`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConnLimits {
    pub header_read: Duration,
    pub idle: Duration,
    pub max_connections: usize,
}

impl ConnLimits {
    pub fn from_settings(settings: &Settings) -> Self {
        ConnLimits {
            header_read: Duration::from_millis(settings.limits.header_read_timeout_ms),
            idle: Duration::from_millis(settings.limits.idle_timeout_ms),
            // Zero is refused by validation; an unvalidated zero must not wedge the loop.
            max_connections: settings.limits.max_connections.max(1),
        }
    }
}

/// Serves `router` on `listener` until `stop` resolves, then stops accepting, lets every
/// request in flight finish and returns once every connection is closed.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: ConnLimits,
    stop: impl Future<Output = ()>,
) {
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let graceful = GracefulShutdown::new();
    let draining = Arc::new(AtomicBool::new(false));
    // No hyper timer: the deadlines live in `WatchedIo`, and without a timer hyper adds none of
    // its own (its default 30 s header timeout needs one).
    let builder = http1::Builder::new();
    tokio::pin!(stop);
    loop {
        let permit = tokio::select! {
            biased;
            () = &mut stop => break,
            permit = Arc::clone(&slots).acquire_owned() => match permit {
                Ok(permit) => permit,
                // The semaphore is never closed; if it were, nothing more could be admitted.
                Err(_) => break,
            },
        };
        let (stream, peer) = tokio::select! {
            biased;
            () = &mut stop => break,
            accepted = listener.accept() => match accepted {
                Ok(pair) => pair,
                Err(e) => {
                    accept_failed(e).await;
                    continue;
                }
            },
        };
        let phase = shared(Phase::Head {
            since: Instant::now(),
            bytes: false,
        });
        let io = WatchedIo::new(stream, Arc::clone(&phase), limits, Arc::clone(&draining));
        let service = Tracked {
            router: router.clone(),
            phase,
        };
        let conn = graceful.watch(builder.serve_connection(TokioIo::new(io), service));
        tokio::spawn(async move {
            let _open = OpenConnection::new();
            if let Err(e) = conn.await {
                tracing::debug!(%peer, error = %e, "connection closed with an error");
            }
            drop(permit);
        });
    }
    drop(listener);
    // Set before the connections are told, so that each sees it when hyper next reads.
    draining.store(true, Ordering::SeqCst);
    graceful.shutdown().await;
}

/// Accept errors never end the loop: a connection that died in the backlog is skipped, and a
/// resource error (e.g. out of file descriptors) is waited out instead of retried in a spin.
async fn accept_failed(e: io::Error) {
    use io::ErrorKind as K;
    if matches!(
        e.kind(),
        K::ConnectionAborted | K::ConnectionReset | K::ConnectionRefused
    ) {
        return;
    }
    tracing::error!(error = %e, "accept failed; retrying in 100 ms");
    tokio::time::sleep(Duration::from_millis(100)).await;
}

/// Counts itself in the open-connections gauge while alive.
struct OpenConnection;

impl OpenConnection {
    fn new() -> Self {
        metrics::gauge!(OPEN_CONNECTIONS).increment(1.0);
        OpenConnection
    }
}

impl Drop for OpenConnection {
    fn drop(&mut self) {
        metrics::gauge!(OPEN_CONNECTIONS).decrement(1.0);
    }
}

/// Where a connection is between requests (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Phase {
    /// Waiting for a request head since `since`; `bytes` once any of it arrived.
    Head { since: Instant, bytes: bool },
    /// Between requests since `since`, nothing of the next one received.
    Idle { since: Instant },
    /// `requests` in the service or being written.
    Busy { requests: usize },
}

/// What a read that found nothing should do.
#[derive(Debug, PartialEq)]
enum Verdict {
    Wait,
    WaitUntil(Instant),
    Close(&'static str),
}

impl Phase {
    fn saw_bytes(&mut self, now: Instant) {
        match *self {
            Phase::Idle { .. } => {
                *self = Phase::Head {
                    since: now,
                    bytes: true,
                }
            }
            Phase::Head { since, .. } => *self = Phase::Head { since, bytes: true },
            Phase::Busy { .. } => {}
        }
    }

    fn begin_request(&mut self) {
        *self = match *self {
            Phase::Busy { requests } => Phase::Busy {
                requests: requests + 1,
            },
            _ => Phase::Busy { requests: 1 },
        };
    }

    fn end_request(&mut self, now: Instant) {
        if let Phase::Busy { requests } = *self {
            *self = if requests > 1 {
                Phase::Busy {
                    requests: requests - 1,
                }
            } else {
                Phase::Idle { since: now }
            };
        }
    }

    fn verdict(&self, limits: &ConnLimits, draining: bool, now: Instant) -> Verdict {
        let (deadline, phase) = match *self {
            Phase::Busy { .. } => return Verdict::Wait,
            // Nothing of a request has arrived: a draining server has nothing to wait for.
            Phase::Head { bytes: false, .. } | Phase::Idle { .. } if draining => {
                return Verdict::Close("drain")
            }
            Phase::Head { since, .. } => (since + limits.header_read, "header"),
            Phase::Idle { since } => (since + limits.idle, "idle"),
        };
        if now >= deadline {
            Verdict::Close(phase)
        } else {
            Verdict::WaitUntil(deadline)
        }
    }
}

/// A connection's phase, shared by its IO (reads) and its service (requests).
struct Shared {
    phase: Phase,
    /// The connection task, parked by a read that found nothing while busy. hyper may take that
    /// read before it drops the finished response body, and nothing else would poll the read
    /// again to arm the idle deadline.
    parked: Option<Waker>,
}

type SharedPhase = Arc<Mutex<Shared>>;

fn shared(phase: Phase) -> SharedPhase {
    Arc::new(Mutex::new(Shared {
        phase,
        parked: None,
    }))
}

fn lock(shared: &Mutex<Shared>) -> std::sync::MutexGuard<'_, Shared> {
    // A panic while holding this lock cannot leave a torn `Shared` (every update is one store).
    shared.lock().unwrap_or_else(PoisonError::into_inner)
}

/// The TCP stream with the head and idle deadlines applied to its reads.
struct WatchedIo {
    stream: TcpStream,
    phase: SharedPhase,
    limits: ConnLimits,
    draining: Arc<AtomicBool>,
    timer: Pin<Box<Sleep>>,
    armed: Option<Instant>,
}

impl WatchedIo {
    fn new(
        stream: TcpStream,
        phase: SharedPhase,
        limits: ConnLimits,
        draining: Arc<AtomicBool>,
    ) -> Self {
        WatchedIo {
            stream,
            phase,
            limits,
            draining,
            timer: Box::pin(tokio::time::sleep(Duration::ZERO)),
            armed: None,
        }
    }
}

impl AsyncRead for WatchedIo {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        let read = Pin::new(&mut this.stream).poll_read(cx, buf);
        let now = Instant::now();
        let verdict = {
            let mut shared = lock(&this.phase);
            if matches!(read, Poll::Ready(Ok(()))) && buf.filled().len() > before {
                shared.phase.saw_bytes(now);
            }
            let verdict =
                shared
                    .phase
                    .verdict(&this.limits, this.draining.load(Ordering::SeqCst), now);
            if verdict == Verdict::Wait && read.is_pending() {
                match &shared.parked {
                    Some(parked) if parked.will_wake(cx.waker()) => {}
                    _ => shared.parked = Some(cx.waker().clone()),
                }
            }
            verdict
        };
        // Checked on data too, so that a client feeding bytes as fast as hyper reads them
        // cannot outlast the deadline either.
        match verdict {
            Verdict::Close(phase) => {
                if phase != "drain" {
                    metrics::counter!(CONNECTION_TIMEOUTS, "phase" => phase).increment(1);
                }
                return Poll::Ready(Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    format!("connection closed by the server ({phase})"),
                )));
            }
            Verdict::WaitUntil(deadline) if read.is_pending() => {
                if this.armed != Some(deadline) {
                    this.timer.as_mut().reset(deadline);
                    this.armed = Some(deadline);
                }
                // Registers the wake-up at the deadline; it cannot be ready yet.
                if this.timer.as_mut().poll(cx).is_ready() {
                    this.armed = None;
                    cx.waker().wake_by_ref();
                }
            }
            Verdict::WaitUntil(_) | Verdict::Wait => {}
        }
        read
    }
}

impl AsyncWrite for WatchedIo {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().stream).poll_write(cx, buf)
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

/// Marks its connection busy from the moment hyper hands over a complete head until the
/// response body is dropped (written out, or abandoned with the connection).
struct BusyGuard {
    phase: SharedPhase,
}

impl BusyGuard {
    fn new(phase: SharedPhase) -> Self {
        lock(&phase).phase.begin_request();
        BusyGuard { phase }
    }
}

impl Drop for BusyGuard {
    fn drop(&mut self) {
        let parked = {
            let mut shared = lock(&self.phase);
            shared.phase.end_request(Instant::now());
            match shared.phase {
                Phase::Busy { .. } => None,
                _ => shared.parked.take(),
            }
        };
        if let Some(task) = parked {
            task.wake();
        }
    }
}

/// The router as a hyper service that keeps its connection's [`Phase`] up to date.
#[derive(Clone)]
struct Tracked {
    router: Router,
    phase: SharedPhase,
}

type TrackedFuture =
    Pin<Box<dyn Future<Output = Result<Response<TrackedBody>, Infallible>> + Send>>;

impl hyper::service::Service<Request<Incoming>> for Tracked {
    type Response = Response<TrackedBody>;
    type Error = Infallible;
    type Future = TrackedFuture;

    fn call(&self, request: Request<Incoming>) -> Self::Future {
        let busy = BusyGuard::new(Arc::clone(&self.phase));
        let response = self.router.clone().oneshot(request.map(Body::new));
        Box::pin(async move {
            let response = response.await?;
            Ok(response.map(|inner| TrackedBody { inner, _busy: busy }))
        })
    }
}

/// A response body that holds its connection busy until hyper drops it.
struct TrackedBody {
    inner: Body,
    _busy: BusyGuard,
}

impl hyper::body::Body for TrackedBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        Pin::new(&mut self.get_mut().inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: ConnLimits = ConnLimits {
        header_read: Duration::from_secs(5),
        idle: Duration::from_secs(30),
        max_connections: 4,
    };

    #[test]
    fn head_idle_and_busy_have_their_own_deadlines() {
        let t0 = Instant::now();
        let mut phase = Phase::Head {
            since: t0,
            bytes: false,
        };
        // The first head is timed from the accept, bytes or not.
        assert_eq!(
            phase.verdict(&LIMITS, false, t0),
            Verdict::WaitUntil(t0 + LIMITS.header_read)
        );
        phase.saw_bytes(t0 + Duration::from_secs(1));
        assert_eq!(
            phase.verdict(&LIMITS, false, t0 + Duration::from_secs(5)),
            Verdict::Close("header")
        );
        phase.begin_request();
        assert_eq!(
            phase.verdict(&LIMITS, false, t0 + Duration::from_secs(100)),
            Verdict::Wait
        );
        let t1 = t0 + Duration::from_secs(100);
        phase.end_request(t1);
        assert_eq!(
            phase.verdict(&LIMITS, false, t1),
            Verdict::WaitUntil(t1 + LIMITS.idle)
        );
        // The next head is timed from its first byte, not from the end of the last response.
        let t2 = t1 + Duration::from_secs(20);
        phase.saw_bytes(t2);
        assert_eq!(
            phase.verdict(&LIMITS, false, t2),
            Verdict::WaitUntil(t2 + LIMITS.header_read)
        );
        phase.saw_bytes(t2 + Duration::from_secs(1));
        assert_eq!(
            phase.verdict(&LIMITS, false, t2 + Duration::from_secs(5)),
            Verdict::Close("header")
        );
    }

    #[test]
    fn draining_closes_only_connections_without_a_request() {
        let t0 = Instant::now();
        let fresh = Phase::Head {
            since: t0,
            bytes: false,
        };
        assert_eq!(fresh.verdict(&LIMITS, true, t0), Verdict::Close("drain"));
        let idle = Phase::Idle { since: t0 };
        assert_eq!(idle.verdict(&LIMITS, true, t0), Verdict::Close("drain"));
        let partial = Phase::Head {
            since: t0,
            bytes: true,
        };
        assert_eq!(
            partial.verdict(&LIMITS, true, t0),
            Verdict::WaitUntil(t0 + LIMITS.header_read)
        );
        let mut busy = Phase::Busy { requests: 1 };
        assert_eq!(busy.verdict(&LIMITS, true, t0), Verdict::Wait);
        busy.begin_request();
        busy.end_request(t0);
        assert_eq!(busy, Phase::Busy { requests: 1 });
    }
}
