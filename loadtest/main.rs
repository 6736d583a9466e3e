//! placerec load generator: seeds N synthetic places under several conditions, trains them, fires
//! concurrent single-frame 640x480 JPEG queries at `POST /v1/query`, then repeats the load while a retrain
//! of every place and robot uploads run. Bounded in requests and time; loopback targets only.
//!
//! `cargo run --release --example loadtest -- --places 1000 --json loadtest/results-1000.json`
//! (see loadtest/README.md).

mod client;
mod stats;
mod workload;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::Parser;
use placerec::api::server::{open_engine, Server};
use placerec::api::settings::Settings;
use placerec::jobs::demo::encode_jpeg;
use placerec::store::Role;
use serde::Serialize;
use serde_json::Value;

use client::{check_loopback, Api, Bounds};
use stats::PhaseReport;

/// Command-line flags.
#[derive(Parser, Debug, Clone, Serialize)]
#[command(about = "Load generator for placerec (loopback only)")]
struct Args {
    /// Target a running `placerec serve` at this loopback address instead of starting one in-process.
    #[arg(long)]
    addr: Option<SocketAddr>,
    /// Admin key of the `--addr` server (also read from PLACEREC_ADMIN_KEY).
    #[arg(long, env = "PLACEREC_ADMIN_KEY", hide_env_values = true)]
    #[serde(skip)]
    admin_key: Option<String>,
    /// Places to seed.
    #[arg(long, default_value_t = 1000)]
    places: u64,
    /// Conditions seeded as scenes (one scene per place each).
    #[arg(long, value_delimiter = ',', default_value = "summer,winter,dusk,fog")]
    train_conditions: Vec<String>,
    /// Held-out conditions the queries are rendered in.
    #[arg(long, value_delimiter = ',', default_value = "autumn")]
    query_conditions: Vec<String>,
    /// Frames per scene template (f) of the in-process server; seeded scenes have f frames.
    #[arg(long, default_value_t = 3)]
    frames_per_scene: usize,
    /// Size of the seeded frames (WxH); descriptors are computed at the descriptor's working size anyway.
    #[arg(long, default_value = "160x120", value_parser = parse_size)]
    seed_size: (u32, u32),
    /// Seed through HTTP (create place + multipart upload) instead of the library.
    #[arg(long)]
    seed_http: bool,
    /// Library seeding also stores each frame as JPEG and its label map as PNG, as an upload
    /// with `keep_raw_frames` and `labels` parts does, and the server keeps raw frames: what a
    /// `matching.rerank` mode needs to train its models.
    #[arg(long)]
    keep_frames: bool,
    /// Size of the query frames (WxH).
    #[arg(long, default_value = "640x480", value_parser = parse_size)]
    query_size: (u32, u32),
    /// Distinct query images (rendered and JPEG-encoded once, then cycled).
    #[arg(long, default_value_t = 256)]
    query_images: usize,
    /// Query images show frame 0..this of a place's route (seeded scenes hold frames 0..f).
    #[arg(long, default_value_t = 3)]
    query_frames: u32,
    /// Viewpoint jitter of the query frames, in pixels at the query width.
    #[arg(long, default_value_t = 12.0)]
    query_jitter_px: f32,
    /// Concurrent query workers.
    #[arg(long, default_value_t = 8)]
    concurrency: usize,
    /// Requests per phase (upper bound).
    #[arg(long, default_value_t = 3000)]
    requests: usize,
    /// Seconds per phase (upper bound).
    #[arg(long, default_value_t = 30.0)]
    duration: f64,
    /// Warm-up requests before the idle phase (not counted).
    #[arg(long, default_value_t = 32)]
    warmup: usize,
    /// Skip the mixed phase (queries during uploads and a retrain of all places).
    #[arg(long)]
    no_mixed: bool,
    /// The panorama workload (issue 10): seed one 512x128 equirectangular scene with depth per
    /// place and train condition (library seeding, forward), query with JPEG panoramas of the
    /// query conditions driven the other way, without depth, at `?projection=equirectangular`.
    /// Use with `--frames-per-scene 1 --no-mixed`.
    #[arg(long)]
    panorama: bool,
    /// With `--panorama`: every query also sends its depth map (a multipart `depth` part), as an
    /// RGB-D robot does.
    #[arg(long)]
    panorama_depth: bool,
    /// Pause between robot uploads during the mixed phase, in ms (one uploader).
    #[arg(long, default_value_t = 250)]
    upload_interval_ms: u64,
    /// Queries computed at once by the in-process server (its `limits.query_concurrency`).
    #[arg(long, default_value_t = 2)]
    server_query_concurrency: usize,
    /// Training threads of the in-process server (its `jobs.train_threads`).
    #[arg(long, default_value_t = 1)]
    train_threads: usize,
    /// Longest wait for a training job, in seconds.
    #[arg(long, default_value_t = 1800.0)]
    train_timeout: f64,
    /// Write the results as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Storage of the in-process server: `sled` (a temporary directory) or `postgres` (the empty
    /// database `--postgres-url` names; give each run a fresh one).
    #[arg(long, default_value = "sled")]
    backend: String,
    /// The PostgreSQL connection string for `--backend postgres` (left out of the JSON report:
    /// it may hold a password).
    #[arg(long)]
    #[serde(skip)]
    postgres_url: Option<String>,
    /// In-process nodes on the one `--backend postgres` database (each with its own index and
    /// port); query worker `i` asks node `i mod nodes`, and the model propagation to every node is
    /// measured after each training job.
    #[arg(long, default_value_t = 1)]
    nodes: usize,
    /// Single-place retrains after the idle phase whose propagation to every node is measured
    /// (with `--nodes` above 1).
    #[arg(long, default_value_t = 5)]
    propagation_rounds: usize,
    /// A setting of the in-process server, as `placerec serve --set` takes it (`path=value`,
    /// e.g. `index.compact_shortlist=20`); repeatable. Applied after the flags above.
    #[arg(long = "set", value_name = "PATH=VALUE", value_parser = parse_setting)]
    settings: Vec<(String, String)>,
}

fn parse_setting(text: &str) -> Result<(String, String), String> {
    let (path, value) = text
        .split_once('=')
        .ok_or_else(|| format!("expected PATH=VALUE, got {text:?}"))?;
    Ok((path.trim().to_string(), value.trim().to_string()))
}

fn parse_size(text: &str) -> Result<(u32, u32), String> {
    let (w, h) = text
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{text:?} is not WxH"))?;
    let w: u32 = w
        .trim()
        .parse()
        .map_err(|_| format!("bad width in {text:?}"))?;
    let h: u32 = h
        .trim()
        .parse()
        .map_err(|_| format!("bad height in {text:?}"))?;
    if w == 0 || h == 0 || w > 4096 || h > 4096 {
        return Err(format!("{text:?}: sizes must be in 1..=4096"));
    }
    Ok((w, h))
}

/// Everything measured, as written to `--json`.
#[derive(Serialize, Debug, Default)]
struct Report {
    args: Option<Args>,
    mode: String,
    seeding: String,
    places: u64,
    scenes_per_place: usize,
    frames_per_scene: usize,
    query_jpeg_bytes_mean: f64,
    prepare_queries_s: f64,
    seed_s: f64,
    train_s: f64,
    /// The first training's re-rank phase (part of `train_s`), from its job record; 0 without one.
    rerank_phase_s: f64,
    /// Its places left without a second-stage model.
    rerank_without_model: u64,
    templates_kept: u64,
    templates_total: u64,
    index_bytes: u64,
    /// `GET /v1/admin/stats` `rerank` after the first training: each mode's places and bytes.
    rerank_stats: Value,
    /// `GET /v1/admin/stats` `panorama` after the first training (places, bytes per place, w_A, w_M).
    panorama_stats: Value,
    load_average_start: [f64; 3],
    /// This process's resident memory after each step (`/proc/self/status`): in-process, the
    /// server's and the load generator's together; with `--addr`, the generator's only.
    memory: Vec<stats::MemorySample>,
    phases: Vec<PhaseReport>,
    mixed: Option<MixedReport>,
    /// With `--nodes` above 1: from a job's end to each node's index holding its changes.
    propagation: Option<Propagation>,
    targets: Vec<Target>,
}

/// Model propagation between nodes: for each measured job and node, the time from the job's end
/// (its `finished_at_ms`) until the node's index holds the map version the job left.
#[derive(Serialize, Debug, Default)]
struct Propagation {
    nodes: usize,
    jobs: usize,
    samples_ms: Vec<f64>,
    p50_ms: f64,
    max_ms: f64,
}

/// What happened besides the queries during the mixed phase.
#[derive(Serialize, Debug, Default)]
struct MixedReport {
    /// Retrains of all places that finished during the phase (one is re-queued as soon as one ends).
    retrain_jobs_finished: usize,
    /// Places trained by those jobs plus the one running when the phase ended.
    places_trained_in_phase: u64,
    /// The last retrain job (running when the phase ended, or the last finished one).
    retrain_job: u64,
    retrain_state: String,
    retrain_done_places: u64,
    retrain_total_places: u64,
    /// The last retrain was still running when the phase ended (by its request/time bound).
    retrain_outlasted_phase: bool,
    uploads_ok: usize,
    uploads_failed: usize,
    /// Latency of the robot uploads of the phase (one uploader, while queries and a retrain run).
    upload_latency_ms: stats::Latency,
    /// p99 during the retrain / idle p99.
    p99_ratio: f64,
}

/// One target of the issue and whether this run met it.
#[derive(Serialize, Debug)]
struct Target {
    name: String,
    target: String,
    measured: String,
    met: bool,
}

/// (name, target, measured, met) before conversion.
struct Check<'a>(&'a str, String, String, bool);

fn targets(report: &Report, panorama: bool) -> Vec<Target> {
    let mut out = Vec::new();
    if let Some(idle) = report.phases.iter().find(|p| p.name == "idle") {
        // Issue 10 asks 30 ms of a panorama query, issue 3 15 ms of a 640x480 frame.
        let (p50_name, p50_ms) = if panorama {
            ("p50 latency (idle, panorama)", 30.0)
        } else {
            ("p50 latency (idle)", 15.0)
        };
        out.push(Check(
            p50_name,
            format!("<= {p50_ms} ms"),
            format!("{:.1} ms", idle.latency_ms.p50),
            idle.latency_ms.p50 <= p50_ms,
        ));
        if !panorama {
            out.push(Check(
                "throughput (idle)",
                ">= 150 queries/s".into(),
                format!("{:.1} queries/s", idle.queries_per_s),
                idle.queries_per_s >= 150.0,
            ));
        }
        out.push(Check(
            "errors (idle)",
            "0".into(),
            idle.errors.to_string(),
            idle.errors == 0,
        ));
    }
    if let Some(mixed) = &report.mixed {
        out.push(Check(
            "p99 during retrain / idle p99",
            "<= 2.0".into(),
            format!("{:.2}", mixed.p99_ratio),
            mixed.p99_ratio <= 2.0,
        ));
        if let Some(phase) = report.phases.iter().find(|p| p.name == "retrain") {
            out.push(Check(
                "errors (retrain)",
                "0".into(),
                phase.errors.to_string(),
                phase.errors == 0,
            ));
        }
    }
    out.into_iter()
        .map(|Check(name, target, measured, met)| Target {
            name: name.to_string(),
            target,
            measured,
            met,
        })
        .collect()
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    // The in-process server's own log (e.g. `RUST_LOG=placerec::jobs=debug` for the training
    // profile), on stderr so the summary on stdout stays readable.
    if std::env::var_os("RUST_LOG").is_some() {
        tracing_subscriber::fmt()
            .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
            .with_writer(std::io::stderr)
            .init();
    }
    if let Some(addr) = args.addr {
        check_loopback(addr)?;
    }
    if args.places == 0 || args.requests == 0 || args.duration <= 0.0 || args.query_images == 0 {
        bail!("--places, --requests, --duration and --query-images must be positive");
    }
    if args.panorama_depth && !args.panorama {
        bail!("--panorama-depth goes with --panorama");
    }
    if args.nodes == 0 || (args.nodes > 1 && (args.backend != "postgres" || args.addr.is_some())) {
        bail!("--nodes above 1 needs --backend postgres and an in-process server (no --addr)");
    }
    if args.addr.is_some() && (args.backend != "sled" || args.postgres_url.is_some()) {
        bail!("--backend and --postgres-url choose the storage of the in-process server: a server at --addr has its own");
    }
    if args.panorama && (args.seed_http || args.addr.is_some() || !args.no_mixed) {
        bail!("--panorama seeds through the library of an in-process server: use it with --no-mixed and without --addr or --seed-http");
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("tokio runtime")?;
    runtime.block_on(run(args))
}

/// The server under load (in-process or external) and the keys to use.
struct Service {
    server: Option<Server>,
    /// The other in-process nodes on the same database (`--nodes`).
    more_nodes: Vec<Server>,
    /// The in-process server's temporary data directory (removed when dropped, after shutdown).
    data_dir: Option<tempfile::TempDir>,
    api: Api,
    admin: String,
    robot: String,
    query: String,
    place_ids: Vec<u64>,
    seed_s: f64,
}

async fn run(args: Args) -> anyhow::Result<()> {
    let train = workload::conditions(&args.train_conditions)?;
    let held_out = workload::conditions(&args.query_conditions)?;
    let mut report = Report {
        load_average_start: stats::load_average(),
        places: args.places,
        scenes_per_place: train.len(),
        frames_per_scene: args.frames_per_scene,
        ..Report::default()
    };
    let started = Instant::now();
    let images = {
        let shape = workload::QueryShape {
            count: args.query_images,
            size: args.query_size,
            frames: args.query_frames.max(1),
            jitter_px: args.query_jitter_px,
        };
        let (places, held_out) = (args.places, held_out.clone());
        let (panorama, count, depth) = (args.panorama, args.query_images, args.panorama_depth);
        tokio::task::spawn_blocking(move || {
            if panorama {
                workload::panorama_queries(places, &held_out, count, depth, 7)
            } else {
                workload::query_images(places, &held_out, &shape, 7)
            }
        })
        .await??
    };
    report.prepare_queries_s = started.elapsed().as_secs_f64();
    report.query_jpeg_bytes_mean =
        images.iter().map(|i| i.jpeg.len() as f64).sum::<f64>() / images.len() as f64;
    let (query_w, query_h) = if args.panorama {
        (512, 128)
    } else {
        args.query_size
    };
    eprintln!(
        "prepared {} query JPEGs {}x{} (mean {:.0} bytes) in {:.1} s",
        images.len(),
        query_w,
        query_h,
        report.query_jpeg_bytes_mean,
        report.prepare_queries_s
    );

    let mut target = match args.addr {
        Some(addr) => connect(&args, addr).await?,
        None => start_in_process(&args).await?,
    };
    report.mode = if target.server.is_some() {
        "in-process server (placerec::api::server::Server on 127.0.0.1:0, temporary data dir)"
            .into()
    } else {
        format!(
            "external server at {}",
            args.addr.map_or_else(String::new, |a| a.to_string())
        )
    };
    if target.place_ids.is_empty() {
        let t = Instant::now();
        target.place_ids = seed_http(&args, &target, &train).await?;
        target.seed_s = t.elapsed().as_secs_f64();
        report.seeding =
            "HTTP (POST /v1/places + multipart POST /v1/places/{id}/scenes, JPEG frames)".into();
    } else {
        report.seeding = if args.keep_frames {
            "library (Store::add_scene with descriptors of the rendered frames, their JPEGs and PNG label maps)"
        } else {
            "library (Store::add_scene with descriptors of the rendered frames; no raw frames kept)"
        }
        .into();
    }
    report.seed_s = target.seed_s;
    report.memory.extend(stats::MemorySample::now("seeded"));
    eprintln!(
        "seeded {} places x {} conditions in {:.1} s ({})",
        args.places,
        train.len(),
        report.seed_s,
        report.seeding
    );

    let api = if args.panorama {
        target
            .api
            .clone()
            .with_query_path("/v1/query?projection=equirectangular")
    } else {
        target.api.clone()
    };
    let t = Instant::now();
    let job = api.retrain_all(&target.admin).await?;
    let train_timeout = Duration::from_secs_f64(args.train_timeout);
    let finished = wait_job(&api, &target.admin, job, train_timeout).await?;
    report.train_s = t.elapsed().as_secs_f64();
    let phase = &finished["rerank"];
    if let (Some(start), Some(end)) = (
        phase["started_at_ms"].as_i64(),
        phase["finished_at_ms"].as_i64(),
    ) {
        report.rerank_phase_s = (end - start) as f64 / 1000.0;
        report.rerank_without_model = phase["without_model"].as_u64().unwrap_or(0);
        eprintln!(
            "re-rank phase ({}) {:.1} s of the training; {} places without a model",
            phase["mode"], report.rerank_phase_s, report.rerank_without_model
        );
    }
    let mut propagation = Vec::new();
    if !target.more_nodes.is_empty() {
        propagation.extend(propagated(&target, &finished).await?);
    }
    let stats = api.wait_trained(&target.admin, train_timeout).await?;
    report.templates_kept = stats["templates_kept"].as_u64().unwrap_or(0);
    report.templates_total = stats["templates_total"].as_u64().unwrap_or(0);
    report.index_bytes = stats["index_bytes"].as_u64().unwrap_or(0);
    report.rerank_stats = stats["rerank"].clone();
    report.panorama_stats = stats["panorama"].clone();
    if args.panorama {
        let p = &stats["panorama"];
        eprintln!(
            "panorama index: {} places, {} templates, {} bytes per place; w_M {} ({})",
            p["places"],
            p["templates"],
            p["bytes_per_place"],
            p["fomp"]["in_use"]["modality_weights"],
            p["fomp"]["in_use"]["source"]
        );
    }
    if let Some(modes) = stats["rerank"].as_array() {
        for m in modes
            .iter()
            .filter(|m| m["selected"] == true && m["mode"] != "none")
        {
            eprintln!(
                "second stage {}: {} places with a model, {} bytes per place ({})",
                m["mode"], m["places"], m["bytes_per_place"], m["measured"]
            );
        }
    }
    report.memory.extend(stats::MemorySample::now("trained"));
    eprintln!(
        "trained (job {job}: {}) in {:.1} s: {} of {} templates kept, index {:.1} MB",
        finished["state"],
        report.train_s,
        report.templates_kept,
        report.templates_total,
        report.index_bytes as f64 / 1e6
    );

    let images = Arc::new(images);
    let place_ids = Arc::new(target.place_ids.clone());
    let duration = Duration::from_secs_f64(args.duration);
    let unbounded_stop = Arc::new(AtomicBool::new(false));
    if args.warmup > 0 {
        let bounds = Bounds {
            requests: args.warmup,
            duration,
            stop: Arc::clone(&unbounded_stop),
        };
        let _ = client::run_queries(
            &api,
            &target.query,
            Arc::clone(&images),
            Arc::clone(&place_ids),
            args.concurrency,
            bounds,
        )
        .await;
    }
    let bounds = Bounds {
        requests: args.requests,
        duration,
        stop: Arc::clone(&unbounded_stop),
    };
    let (samples, wall) = client::run_queries(
        &api,
        &target.query,
        Arc::clone(&images),
        Arc::clone(&place_ids),
        args.concurrency,
        bounds,
    )
    .await;
    let idle = PhaseReport::new("idle", args.concurrency, &samples, wall);
    idle.print();
    report.phases.push(idle);
    report.memory.extend(stats::MemorySample::now("idle phase"));
    if !target.more_nodes.is_empty() {
        let mut jobs = 1;
        for round in 0..args.propagation_rounds {
            let place = target.place_ids[(round * 7919) % target.place_ids.len()];
            let job = api.retrain_places(&target.admin, &[place]).await?;
            let finished = wait_job(&api, &target.admin, job, train_timeout).await?;
            propagation.extend(propagated(&target, &finished).await?);
            jobs += 1;
        }
        let mut sorted = propagation.clone();
        sorted.sort_by(f64::total_cmp);
        let p50 = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
        let max = sorted.last().copied().unwrap_or(0.0);
        println!(
            "model propagation over {} nodes, {jobs} jobs: p50 {p50:.0} ms, max {max:.0} ms (job end to each node's index)",
            target.more_nodes.len() + 1
        );
        report.propagation = Some(Propagation {
            nodes: target.more_nodes.len() + 1,
            jobs,
            samples_ms: propagation,
            p50_ms: p50,
            max_ms: max,
        });
    }

    if !args.no_mixed {
        let mixed = mixed_phase(&args, &target, &train, &images, &place_ids, &mut report).await?;
        report.mixed = Some(mixed);
        report
            .memory
            .extend(stats::MemorySample::now("mixed phase"));
    }
    for m in &report.memory {
        println!(
            "memory after {:<12} resident {:>7.0} MB, peak so far {:>7.0} MB",
            m.after,
            m.resident_kb as f64 / 1024.0,
            m.peak_kb as f64 / 1024.0
        );
    }
    report.targets = targets(&report, args.panorama);
    println!(
        "targets ({}):",
        if args.panorama {
            "issue 10, item 8"
        } else {
            "issue 3, item 14"
        }
    );
    for t in &report.targets {
        println!(
            "  {:<32} target {:<18} measured {:<18} {}",
            t.name,
            t.target,
            t.measured,
            if t.met { "met" } else { "MISSED" }
        );
    }
    report.args = Some(args.clone());
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
        eprintln!("wrote {}", path.display());
    }
    for node in target.more_nodes.drain(..) {
        node.shutdown().await?;
    }
    if let Some(server) = target.server.take() {
        server.shutdown().await?;
    }
    drop(target.data_dir.take());
    Ok(())
}

/// For each node, the time from `job`'s end until its index holds the map version the job left
/// (read once the job is seen finished, so it covers every write of the job).
async fn propagated(target: &Service, job: &Value) -> anyhow::Result<Vec<f64>> {
    let finished_ms = job["finished_at_ms"]
        .as_i64()
        .ok_or_else(|| anyhow::anyhow!("job without finished_at_ms: {job}"))?;
    let engines: Vec<Arc<placerec::jobs::Engine>> = target
        .server
        .iter()
        .chain(&target.more_nodes)
        .map(|s| Arc::clone(s.engine()))
        .collect();
    let first = Arc::clone(&engines[0]);
    let version = tokio::task::spawn_blocking(move || first.store().map_version())
        .await??
        .unwrap_or(0);
    let mut delays: Vec<Option<f64>> = vec![None; engines.len()];
    let deadline = Instant::now() + Duration::from_secs(120);
    while delays.iter().any(Option::is_none) {
        for (delay, engine) in delays.iter_mut().zip(&engines) {
            if delay.is_none() && engine.follow_status().loaded_version >= version {
                *delay = Some((placerec::store::now_ms() - finished_ms).max(0) as f64);
            }
        }
        if Instant::now() > deadline {
            bail!("a node did not follow map version {version} within 120 s");
        }
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    Ok(delays.into_iter().flatten().collect())
}

async fn start_in_process(args: &Args) -> anyhow::Result<Service> {
    let dir = tempfile::tempdir().context("temporary data dir")?;
    let f = args.frames_per_scene.to_string();
    let mut overrides: Vec<(String, String)> = vec![
        // `listen` and `data_dir` are taken as plain strings by the override parser.
        ("listen".into(), "127.0.0.1:0".into()),
        ("data_dir".into(), dir.path().display().to_string()),
        ("keep_raw_frames".into(), args.keep_frames.to_string()),
        ("frames_per_scene".into(), f.clone()),
        ("limits.frames_per_upload".into(), f.clone()),
        ("limits.frames_per_query".into(), f),
        (
            "limits.query_concurrency".into(),
            args.server_query_concurrency.to_string(),
        ),
        ("jobs.train_threads".into(), args.train_threads.to_string()),
        ("storage.backend".into(), args.backend.clone()),
    ];
    if args.nodes > 1 {
        overrides.push(("storage.node_id".into(), "loadtest-0".into()));
    }
    if let Some(url) = &args.postgres_url {
        overrides.push(("storage.postgres_url".into(), url.clone()));
    }
    overrides.extend(args.settings.iter().cloned());
    // No environment: a stray PLACEREC_* variable must not change what a run measures.
    let settings = Settings::load(None, std::iter::empty(), &overrides)?;
    if settings.listen.ip() != std::net::IpAddr::from([127, 0, 0, 1]) {
        anyhow::bail!("the in-process server must listen on 127.0.0.1");
    }
    let opened = settings.clone();
    let engine = tokio::task::spawn_blocking(move || open_engine(&opened)).await??;
    let store = engine.store();
    let (admin, _) = store.create_key(Role::Admin, "loadtest admin")?;
    let (robot, _) = store.create_key(Role::Robot, "loadtest robot")?;
    let (query, _) = store.create_key(Role::Query, "loadtest query")?;
    let mut place_ids = Vec::new();
    let mut seed_s = 0.0;
    if !args.seed_http {
        let t = Instant::now();
        let seeded = Arc::clone(&engine);
        let (places, frames, size) = (args.places, args.frames_per_scene as u32, args.seed_size);
        let train = workload::conditions(&args.train_conditions)?;
        let keep = args.keep_frames;
        let panorama = args.panorama;
        place_ids = tokio::task::spawn_blocking(move || {
            if panorama {
                workload::seed_panoramas(&seeded, places, &train)
            } else {
                workload::seed_direct(&seeded, places, &train, frames, size, keep)
            }
        })
        .await??;
        seed_s = t.elapsed().as_secs_f64();
    }
    let server = Server::start_with(engine, settings).await?;
    let mut more_nodes = Vec::new();
    for node in 1..args.nodes {
        let mut node_overrides = overrides.clone();
        node_overrides.push(("storage.node_id".into(), format!("loadtest-{node}")));
        let settings = Settings::load(None, std::iter::empty(), &node_overrides)?;
        let opened = settings.clone();
        let engine = tokio::task::spawn_blocking(move || open_engine(&opened)).await??;
        more_nodes.push(Server::start_with(engine, settings).await?);
    }
    let addrs: Vec<SocketAddr> = more_nodes.iter().map(Server::addr).collect();
    let api = Api::new(server.addr(), Duration::from_secs(60))?.with_nodes(&addrs)?;
    Ok(Service {
        server: Some(server),
        more_nodes,
        data_dir: Some(dir),
        api,
        admin,
        robot,
        query,
        place_ids,
        seed_s,
    })
}

async fn connect(args: &Args, addr: SocketAddr) -> anyhow::Result<Service> {
    let Some(admin) = args.admin_key.clone() else {
        bail!("--addr needs --admin-key (or PLACEREC_ADMIN_KEY)");
    };
    let api = Api::new(addr, Duration::from_secs(60))?;
    let robot = api.create_key(&admin, "robot").await?;
    let query = api.create_key(&admin, "query").await?;
    Ok(Service {
        server: None,
        more_nodes: Vec::new(),
        data_dir: None,
        api,
        admin,
        robot,
        query,
        place_ids: Vec::new(),
        seed_s: 0.0,
    })
}

async fn seed_http(
    args: &Args,
    target: &Service,
    train: &[placerec::eval::synthetic::Condition],
) -> anyhow::Result<Vec<u64>> {
    let mut ids = Vec::with_capacity(args.places as usize);
    for p in 0..args.places {
        ids.push(
            target
                .api
                .create_place(&target.robot, &format!("Load place {}", p + 1))
                .await?,
        );
    }
    let next = Arc::new(AtomicUsize::new(0));
    let ids = Arc::new(ids);
    let mut workers = Vec::new();
    for _ in 0..2 {
        let (api, robot, next, ids) = (
            target.api.clone(),
            target.robot.clone(),
            Arc::clone(&next),
            Arc::clone(&ids),
        );
        let train = train.to_vec();
        let (frames, size) = (args.frames_per_scene as u32, args.seed_size);
        workers.push(tokio::spawn(async move {
            loop {
                let p = next.fetch_add(1, Ordering::Relaxed);
                let Some(&id) = ids.get(p) else {
                    return anyhow::Ok(());
                };
                for condition in &train {
                    let c = condition.clone();
                    let encoded = tokio::task::spawn_blocking(move || {
                        workload::scene_frames(p as u64, &c, frames, size)
                            .iter()
                            .map(|img| encode_jpeg(img).map_err(|e| anyhow::anyhow!("{e}")))
                            .collect::<anyhow::Result<Vec<_>>>()
                    })
                    .await??;
                    let status = api
                        .upload_scene(&robot, id, &condition.name, encoded)
                        .await?;
                    if status != 201 {
                        bail!("seeding upload to place {id} answered {status}");
                    }
                }
                if (p + 1) % 1000 == 0 {
                    eprintln!("  seeded {} places over HTTP", p + 1);
                }
            }
        }));
    }
    for worker in workers {
        worker.await??;
    }
    Ok(Arc::try_unwrap(ids).unwrap_or_else(|a| a.as_ref().clone()))
}

async fn wait_job(api: &Api, admin: &str, id: u64, timeout: Duration) -> anyhow::Result<Value> {
    let deadline = Instant::now() + timeout;
    loop {
        let job = api.job(admin, id).await?;
        match job["state"].as_str() {
            Some("succeeded") => return Ok(job),
            Some("failed") | Some("cancelled") => bail!("job {id} ended: {job}"),
            _ => {}
        }
        if Instant::now() > deadline {
            bail!(
                "job {id} did not finish in {timeout:?}: {}",
                job["progress"]
            );
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

async fn mixed_phase(
    args: &Args,
    target: &Service,
    train: &[placerec::eval::synthetic::Condition],
    images: &Arc<Vec<workload::QueryImage>>,
    place_ids: &Arc<Vec<u64>>,
    report: &mut Report,
) -> anyhow::Result<MixedReport> {
    // Upload frames are real 640x480 JPEGs (what a robot sends), encoded before the phase starts.
    let upload_scenes: Vec<(u64, Vec<Vec<u8>>)> = {
        let (places, frames, size) = (args.places, args.frames_per_scene as u32, args.query_size);
        let condition = train[0].clone();
        tokio::task::spawn_blocking(move || {
            let mut rng = workload::Rng::new(11);
            (0..16)
                .map(|_| {
                    let p = rng.below(places);
                    let jpegs = workload::scene_frames(p, &condition, frames, size)
                        .iter()
                        .map(|img| encode_jpeg(img).map_err(|e| anyhow::anyhow!("{e}")))
                        .collect::<anyhow::Result<Vec<_>>>()?;
                    Ok((p, jpegs))
                })
                .collect::<anyhow::Result<Vec<_>>>()
        })
        .await??
    };
    let api = target.api.clone();
    let job = api.retrain_all(&target.admin).await?;
    // A retrain of every place is kept running for the whole phase: when one finishes before the phase's
    // bounds, the next is queued at once, so every query of the phase overlaps a retrain.
    let phase_over = Arc::new(AtomicBool::new(false));
    let poller = {
        let (api, admin, over) = (api.clone(), target.admin.clone(), Arc::clone(&phase_over));
        tokio::spawn(async move {
            let mut current = job;
            let mut finished: Vec<Value> = Vec::new();
            loop {
                if let Ok(j) = api.job(&admin, current).await {
                    if !matches!(j["state"].as_str(), Some("queued" | "running")) {
                        finished.push(j);
                        if over.load(Ordering::Relaxed) {
                            return (current, finished);
                        }
                        match api.retrain_all(&admin).await {
                            Ok(next) => current = next,
                            Err(_) => return (current, finished),
                        }
                    }
                }
                if over.load(Ordering::Relaxed) {
                    return (current, finished);
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
    };
    let uploads_stop = Arc::new(AtomicBool::new(false));
    let uploader = {
        let (api, robot, stop) = (api.clone(), target.robot.clone(), Arc::clone(&uploads_stop));
        let ids = Arc::clone(place_ids);
        let interval = Duration::from_millis(args.upload_interval_ms);
        tokio::spawn(async move {
            let (mut ok, mut failed) = (0usize, 0usize);
            let mut latencies_ms = Vec::new();
            let mut i = 0usize;
            while !stop.load(Ordering::Relaxed) {
                let (p, frames) = &upload_scenes[i % upload_scenes.len()];
                i += 1;
                let id = ids.get(*p as usize).copied().unwrap_or(0);
                let started = Instant::now();
                match api
                    .upload_scene(&robot, id, "loadtest upload", frames.clone())
                    .await
                {
                    Ok(201) => {
                        ok += 1;
                        latencies_ms.push(started.elapsed().as_secs_f64() * 1e3);
                    }
                    _ => failed += 1,
                }
                tokio::time::sleep(interval).await;
            }
            (ok, failed, stats::Latency::of(&mut latencies_ms))
        })
    };
    let bounds = Bounds {
        requests: args.requests,
        duration: Duration::from_secs_f64(args.duration),
        stop: Arc::new(AtomicBool::new(false)),
    };
    let (samples, wall) = client::run_queries(
        &api,
        &target.query,
        Arc::clone(images),
        Arc::clone(place_ids),
        args.concurrency,
        bounds,
    )
    .await;
    phase_over.store(true, Ordering::Relaxed);
    uploads_stop.store(true, Ordering::Relaxed);
    let (uploads_ok, uploads_failed, upload_latency_ms) =
        uploader.await.unwrap_or((0, 0, stats::Latency::default()));
    let (last_job, finished) = poller.await.unwrap_or((job, Vec::new()));
    let job_now = api.job(&target.admin, last_job).await?;
    let outlasted = matches!(job_now["state"].as_str(), Some("queued" | "running"));
    let trained_in_phase: u64 = finished
        .iter()
        .chain(outlasted.then_some(&job_now))
        .map(|j| j["progress"]["done"].as_u64().unwrap_or(0))
        .sum();
    let phase = PhaseReport::new("retrain", args.concurrency, &samples, wall);
    phase.print();
    let idle_p99 = report
        .phases
        .iter()
        .find(|p| p.name == "idle")
        .map_or(0.0, |p| p.latency_ms.p99);
    let ratio = if idle_p99 > 0.0 {
        phase.latency_ms.p99 / idle_p99
    } else {
        0.0
    };
    let mixed = MixedReport {
        retrain_jobs_finished: finished.len(),
        places_trained_in_phase: trained_in_phase,
        retrain_job: last_job,
        retrain_state: job_now["state"].as_str().unwrap_or("?").to_string(),
        retrain_done_places: job_now["progress"]["done"].as_u64().unwrap_or(0),
        retrain_total_places: job_now["progress"]["total"].as_u64().unwrap_or(0),
        retrain_outlasted_phase: outlasted,
        uploads_ok,
        uploads_failed,
        upload_latency_ms,
        p99_ratio: ratio,
    };
    println!(
        "  during the phase: {} retrain(s) of all places finished, {} places trained, last job {} {} ({}/{}); {} uploads ok (p50 {:.1} ms, p99 {:.1} ms), {} failed; p99 {:.1} ms vs idle {:.1} ms = {:.2}x",
        mixed.retrain_jobs_finished,
        mixed.places_trained_in_phase,
        last_job,
        mixed.retrain_state,
        mixed.retrain_done_places,
        mixed.retrain_total_places,
        uploads_ok,
        mixed.upload_latency_ms.p50,
        mixed.upload_latency_ms.p99,
        uploads_failed,
        phase.latency_ms.p99,
        idle_p99,
        ratio
    );
    report.phases.push(phase);
    Ok(mixed)
}
