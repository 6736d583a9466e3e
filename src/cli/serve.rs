//! `placerec serve`: the HTTP service. Settings: defaults < `--config FILE` < `PLACEREC_*` environment
//! variables < flags (see `placerec::api::settings`).

use std::path::PathBuf;

use anyhow::Context;

use crate::api::ops::openapi_document;
use crate::api::server::{open_engine, Server};
use crate::api::settings::Settings;
use crate::jobs::demo;
use crate::store::Role;

/// Arguments of `placerec serve`.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// TOML settings file.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Listen address (default 127.0.0.1:8080).
    #[arg(long)]
    pub listen: Option<String>,
    /// Data directory (default ./placerec-data).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// LORS sparsity weight.
    #[arg(long)]
    pub lambda: Option<f64>,
    /// Coverage of total representativeness kept (0 < gamma <= 1).
    #[arg(long)]
    pub gamma: Option<f64>,
    /// Minimum cosine of an accepted match.
    #[arg(long)]
    pub threshold: Option<f32>,
    /// Minimum lead over the runner-up place.
    #[arg(long)]
    pub margin: Option<f32>,
    /// Frames per scene template (f).
    #[arg(long)]
    pub frames_per_scene: Option<usize>,
    /// Largest request body in bytes.
    #[arg(long)]
    pub body_bytes: Option<usize>,
    /// Largest decoded image in pixels.
    #[arg(long)]
    pub max_pixels: Option<u64>,
    /// Frames per upload.
    #[arg(long)]
    pub frames_per_upload: Option<usize>,
    /// Frames per query.
    #[arg(long)]
    pub frames_per_query: Option<usize>,
    /// Whole-request deadline in milliseconds.
    #[arg(long)]
    pub request_timeout_ms: Option<u64>,
    /// Time to send a complete request head, in milliseconds (default 5000).
    #[arg(long)]
    pub header_read_timeout_ms: Option<u64>,
    /// Time a keep-alive connection may sit idle between requests, in milliseconds (default 30000).
    #[arg(long)]
    pub idle_timeout_ms: Option<u64>,
    /// Connections open at once; beyond it new ones wait to be accepted (default 1024).
    #[arg(long)]
    pub max_connections: Option<usize>,
    /// Queries computed at once.
    #[arg(long)]
    pub query_concurrency: Option<usize>,
    /// Threads of the training pool.
    #[arg(long)]
    pub train_threads: Option<usize>,
    /// Do not keep raw uploaded frames.
    #[arg(long)]
    pub no_raw_frames: bool,
    /// Any other setting as PATH=VALUE, e.g. `--set jobs.debounce_ms=500` (repeatable).
    #[arg(long = "set", value_name = "PATH=VALUE")]
    pub set: Vec<String>,
    /// Seed an empty database with synthetic demo places, train them, print an admin key and a curl query.
    #[arg(long)]
    pub demo: bool,
    /// Number of demo places.
    #[arg(long, default_value_t = 20)]
    pub demo_places: u64,
    /// Write the OpenAPI document to FILE and exit.
    #[arg(long, value_name = "FILE")]
    pub write_openapi: Option<PathBuf>,
}

impl ServeArgs {
    /// Flag values as settings overrides.
    pub fn overrides(&self) -> anyhow::Result<Vec<(String, String)>> {
        let mut out = Vec::new();
        let mut put = |path: &str, value: Option<String>| {
            if let Some(v) = value {
                out.push((path.to_string(), v));
            }
        };
        put("listen", self.listen.clone());
        put(
            "data_dir",
            self.data_dir.as_ref().map(|p| p.display().to_string()),
        );
        put("lors.lambda", self.lambda.map(|v| format!("{v:?}")));
        put("lors.gamma", self.gamma.map(|v| format!("{v:?}")));
        put(
            "matching.threshold",
            self.threshold.map(|v| format!("{v:?}")),
        );
        put("matching.margin", self.margin.map(|v| format!("{v:?}")));
        put(
            "frames_per_scene",
            self.frames_per_scene.map(|v| v.to_string()),
        );
        put("limits.body_bytes", self.body_bytes.map(|v| v.to_string()));
        put("limits.max_pixels", self.max_pixels.map(|v| v.to_string()));
        put(
            "limits.frames_per_upload",
            self.frames_per_upload.map(|v| v.to_string()),
        );
        put(
            "limits.frames_per_query",
            self.frames_per_query.map(|v| v.to_string()),
        );
        put(
            "limits.request_timeout_ms",
            self.request_timeout_ms.map(|v| v.to_string()),
        );
        put(
            "limits.header_read_timeout_ms",
            self.header_read_timeout_ms.map(|v| v.to_string()),
        );
        put(
            "limits.idle_timeout_ms",
            self.idle_timeout_ms.map(|v| v.to_string()),
        );
        put(
            "limits.max_connections",
            self.max_connections.map(|v| v.to_string()),
        );
        put(
            "limits.query_concurrency",
            self.query_concurrency.map(|v| v.to_string()),
        );
        put(
            "jobs.train_threads",
            self.train_threads.map(|v| v.to_string()),
        );
        if self.no_raw_frames {
            put("keep_raw_frames", Some("false".into()));
        }
        for pair in &self.set {
            out.push(super::setting_pair("--set", pair)?);
        }
        Ok(out)
    }
}

fn init_logging(settings: &Settings) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(&settings.log.level));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let result = if settings.log.format == "pretty" {
        builder.try_init()
    } else {
        builder
            .json()
            .flatten_event(true)
            .with_current_span(true)
            .with_span_list(false)
            .try_init()
    };
    if result.is_err() {
        eprintln!("logging was already initialised");
    }
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    if let Some(path) = &args.write_openapi {
        std::fs::write(path, openapi_document())
            .with_context(|| format!("cannot write {}", path.display()))?;
        println!("wrote {}", path.display());
        return Ok(());
    }
    let settings = Settings::load(args.config.as_deref(), std::env::vars(), &args.overrides()?)?;
    init_logging(&settings);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("placerec-http")
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(serve(args, settings))
}

async fn serve(args: ServeArgs, settings: Settings) -> anyhow::Result<()> {
    let opened = settings.clone();
    let engine = tokio::task::spawn_blocking(move || open_engine(&opened)).await??;
    let mut demo_key = None;
    if args.demo {
        let seeded_engine = engine.clone();
        let frames = u32::try_from(settings.frames_per_scene).unwrap_or(1);
        let keep = settings.keep_raw_frames;
        let places = args.demo_places.max(1);
        let created =
            tokio::task::spawn_blocking(move || demo::seed(&seeded_engine, places, frames, keep))
                .await??;
        if created > 0 {
            eprintln!(
                "demo: seeded {created} places x {} conditions; training...",
                demo::DEMO_TRAIN_CONDITIONS.len()
            );
        }
        let (key, _) = engine.store().create_key(Role::Admin, "demo")?;
        demo_key = Some(key);
    }
    let server = Server::start_with(engine.clone(), settings.clone()).await?;
    if let Some(key) = demo_key {
        let waiter = engine.clone();
        let idle = tokio::task::spawn_blocking(move || {
            waiter.wait_idle(std::time::Duration::from_secs(600))
        })
        .await??;
        if !idle {
            eprintln!("demo: training still running; queries may answer unknown until it finishes");
        }
        let query_place = args.demo_places.max(1) / 2;
        let image = demo::query_image(query_place)?;
        let path = settings.data_dir.join("demo-query.jpg");
        std::fs::write(&path, image).with_context(|| format!("cannot write {}", path.display()))?;
        let addr = server.addr();
        println!();
        println!("placerec demo is up on http://{addr}");
        println!("console: open http://{addr}/ in a browser and sign in with the admin key");
        println!("admin key (shown once): {key}");
        println!(
            "query (Demo place {} under the held-out condition {}):",
            query_place + 1,
            demo::DEMO_QUERY_CONDITION
        );
        println!(
            "  curl -s -H 'Authorization: Bearer {key}' -H 'Content-Type: image/jpeg' \\\n       --data-binary @{} http://{addr}/v1/query",
            path.display()
        );
        println!();
    }
    server.run_until_signal().await?;
    Ok(())
}
