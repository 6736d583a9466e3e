//! `placerec synth`: write a synthetic multi-condition folder dataset.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};

use crate::eval::synthetic::{self, Condition, SynthConfig};

/// Arguments of `placerec synth`.
#[derive(Debug, clap::Args)]
pub struct SynthArgs {
    /// Output folder; gets one sub-folder per condition with frame-00000.png, ..., its label maps
    /// in labels/ and its landmark boxes (signs, poles, windows, cars) in landmarks.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of places (one frame per place and condition; the same index is the same place).
    #[arg(long, default_value_t = 100)]
    pub places: u64,
    /// Comma-separated condition names (summer, autumn, winter, dusk, fog).
    #[arg(
        long,
        default_value = "summer,autumn,winter,dusk,fog",
        value_delimiter = ','
    )]
    pub conditions: Vec<String>,
    /// Frame size WIDTHxHEIGHT.
    #[arg(long, default_value = "160x120")]
    pub size: String,
    /// World seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Maximum viewpoint jitter in pixels per frame and condition.
    #[arg(long, default_value_t = 3.0)]
    pub jitter: f32,
}

/// Parses "WIDTHxHEIGHT".
pub fn parse_size(text: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = text
        .split_once(['x', 'X'])
        .with_context(|| format!("size {text:?} is not WIDTHxHEIGHT"))?;
    let w: u32 = w
        .trim()
        .parse()
        .with_context(|| format!("bad width in {text:?}"))?;
    let h: u32 = h
        .trim()
        .parse()
        .with_context(|| format!("bad height in {text:?}"))?;
    if w == 0 || h == 0 || w > 4096 || h > 4096 {
        bail!("size {w}x{h} is out of range (1..=4096 per side)");
    }
    Ok((w, h))
}

pub fn run(args: SynthArgs) -> anyhow::Result<()> {
    let (width, height) = parse_size(&args.size)?;
    let mut conditions: Vec<Condition> = Vec::new();
    for name in &args.conditions {
        let name = name.trim();
        let cond = synthetic::condition_by_name(name).with_context(|| {
            let known: Vec<String> = synthetic::standard_conditions()
                .into_iter()
                .map(|c| c.name)
                .collect();
            format!("unknown condition {name:?}; known: {}", known.join(", "))
        })?;
        if conditions.iter().any(|c| c.name == cond.name) {
            bail!("condition {name:?} given twice");
        }
        conditions.push(cond);
    }
    if args.places == 0 {
        bail!("--places must be at least 1");
    }
    let cfg = SynthConfig {
        width,
        height,
        seed: args.seed,
        jitter_px: args.jitter,
    };
    let total = args.places * conditions.len() as u64;
    let bar = indicatif::ProgressBar::new(total).with_message("rendering");
    let started = Instant::now();
    synthetic::write_dataset(&args.out, args.places, &conditions, &cfg, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let manifest = serde_json::json!({
        "generator": "placerec synth",
        "places": args.places,
        "conditions": conditions,
        "config": cfg,
    });
    let manifest_path = args.out.join("synth.json");
    std::fs::write(&manifest_path, serde_json::to_string_pretty(&manifest)?)
        .with_context(|| format!("cannot write {}", manifest_path.display()))?;
    eprintln!(
        "wrote {total} frames ({} places x {} conditions, {width}x{height}) to {} in {:.2} s",
        args.places,
        conditions.len(),
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
