//! `placerec synth`: write a synthetic multi-condition folder dataset.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};

use crate::eval::synthetic::{self, Condition, SynthConfig};
use crate::eval::synthetic_panorama::{self, Direction, PanoramaConfig};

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
    /// Frame size WIDTHxHEIGHT (default 160x120, or 512x128 with --panorama).
    #[arg(long)]
    pub size: Option<String>,
    /// World seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Maximum viewpoint jitter in pixels per frame and condition (perspective frames).
    #[arg(long, default_value_t = 3.0)]
    pub jitter: f32,
    /// Write 360-degree equirectangular panoramas of the same world instead of perspective
    /// frames, with headings.json per folder and panorama.json at the root.
    #[arg(long)]
    pub panorama: bool,
    /// With --panorama: also write 16-bit depth PNGs (millimetres) in each folder's depth/.
    #[arg(long, requires = "panorama")]
    pub depth: bool,
    /// With --panorama: forward traversals only, or also reverse ones in <condition>-reverse/.
    #[arg(long, value_enum, requires = "panorama")]
    pub directions: Option<Directions>,
    /// With --panorama: maximum yaw jitter in degrees per place, condition and direction.
    #[arg(long, requires = "panorama", default_value_t = 10.0)]
    pub yaw_jitter: f32,
}

/// Which traversals `--panorama` writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Directions {
    Forward,
    Both,
}

impl Directions {
    fn list(self) -> &'static [Direction] {
        match self {
            Directions::Forward => &[Direction::Forward],
            Directions::Both => &Direction::BOTH,
        }
    }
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
    let default_size = if args.panorama { "512x128" } else { "160x120" };
    let (width, height) = parse_size(args.size.as_deref().unwrap_or(default_size))?;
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
    if args.panorama {
        return run_panorama(&args, conditions, width, height);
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
    let positions = serde_json::json!({
        "frame": "frame i of every condition folder is at positions[i]",
        "metres_between_places": f64::from(synthetic::PLACE_SPACING) * synthetic::METRES_PER_UNIT,
        "positions": (0..args.places as usize)
            .map(synthetic::route_position)
            .collect::<Vec<_>>(),
    });
    let positions_path = args.out.join(synthetic::POSITIONS_FILE);
    std::fs::write(&positions_path, serde_json::to_string(&positions)?)
        .with_context(|| format!("cannot write {}", positions_path.display()))?;
    eprintln!(
        "wrote {total} frames ({} places x {} conditions, {width}x{height}) to {} in {:.2} s",
        args.places,
        conditions.len(),
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn run_panorama(
    args: &SynthArgs,
    conditions: Vec<Condition>,
    width: u32,
    height: u32,
) -> anyhow::Result<()> {
    let cfg = PanoramaConfig {
        width,
        height,
        seed: args.seed,
        max_yaw_jitter_deg: args.yaw_jitter,
        ..PanoramaConfig::default()
    };
    let directions = args.directions.unwrap_or(Directions::Both).list();
    let total = args.places * conditions.len() as u64 * directions.len() as u64;
    let bar = indicatif::ProgressBar::new(total).with_message("rendering panoramas");
    let started = Instant::now();
    let manifest = synthetic_panorama::write_panorama_dataset(
        &args.out,
        args.places,
        &conditions,
        &cfg,
        directions,
        args.depth,
        &|| bar.inc(1),
    )?;
    bar.finish_and_clear();
    eprintln!(
        "wrote {total} panoramas{} ({} places x {} folders, {width}x{height}, vertical FOV {:.1} deg) to {} in {:.2} s",
        if args.depth { " with depth" } else { "" },
        args.places,
        manifest.folders.len(),
        manifest.vertical_fov_deg,
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Debug, clap::Parser)]
    struct Cli {
        #[command(flatten)]
        synth: SynthArgs,
    }

    fn parse(args: &[&str]) -> Result<SynthArgs, clap::Error> {
        Cli::try_parse_from(["synth", "--out", "x"].iter().chain(args)).map(|cli| cli.synth)
    }

    #[test]
    fn panorama_flags_need_panorama_and_default_to_both_directions() {
        let plain = parse(&[]).unwrap();
        assert!(!plain.panorama && !plain.depth);
        assert_eq!(plain.size, None);
        assert!(parse(&["--depth"]).is_err());
        assert!(parse(&["--directions", "both"]).is_err());
        assert!(parse(&["--yaw-jitter", "3"]).is_err());
        let pano = parse(&["--panorama", "--depth"]).unwrap();
        assert!(pano.depth);
        assert_eq!(pano.directions.unwrap_or(Directions::Both).list().len(), 2);
        let forward = parse(&["--panorama", "--directions", "forward"]).unwrap();
        assert_eq!(
            forward.directions.map(Directions::list),
            Some(&[Direction::Forward][..])
        );
    }
}
