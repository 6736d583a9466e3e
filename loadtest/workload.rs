//! What the load generator sends: synthetic places seeded under several conditions, and 640x480 JPEG
//! queries of held-out conditions, rendered and encoded once up front.

use std::time::Instant;

use anyhow::{anyhow, Context};
use placerec::eval::synthetic::{
    render_annotated, render_frame, standard_conditions, Condition, SynthConfig,
};
use placerec::eval::synthetic_panorama::{render_panorama, Direction, PanoramaConfig};
use placerec::features::{describe_frame, Frame};
use placerec::jobs::demo::encode_jpeg;
use placerec::jobs::Engine;
use placerec::store::{FrameSize, NewScene};
use rayon::prelude::*;

/// A query image and the synthetic place it shows.
pub struct QueryImage {
    pub synth_place: u64,
    pub jpeg: bytes::Bytes,
    /// The frame's depth map (16-bit PNG), sent as a multipart `depth` part.
    pub depth: Option<bytes::Bytes>,
}

/// Looks up standard conditions by name.
pub fn conditions(names: &[String]) -> anyhow::Result<Vec<Condition>> {
    let all = standard_conditions();
    names
        .iter()
        .map(|n| {
            all.iter().find(|c| &c.name == n).cloned().ok_or_else(|| {
                anyhow!(
                    "unknown condition {n:?} (known: {:?})",
                    all.iter().map(|c| c.name.as_str()).collect::<Vec<_>>()
                )
            })
        })
        .collect()
}

/// A small deterministic generator (splitmix64) so that runs are repeatable.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    pub fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n.max(1)
    }
}

/// What the query images look like.
pub struct QueryShape {
    pub count: usize,
    pub size: (u32, u32),
    /// Frame index along the route is drawn from 0..frames.
    pub frames: u32,
    pub jitter_px: f32,
}

/// `shape.count` JPEG queries of random places under the held-out `query` conditions, each with its
/// own viewpoint jitter (the per-frame jitter hash differs from the seeded frames' by condition).
pub fn query_images(
    places: u64,
    query: &[Condition],
    shape: &QueryShape,
    seed: u64,
) -> anyhow::Result<Vec<QueryImage>> {
    let cfg = SynthConfig {
        width: shape.size.0,
        height: shape.size.1,
        jitter_px: shape.jitter_px,
        ..SynthConfig::default()
    };
    let mut rng = Rng::new(seed);
    let picks: Vec<(u64, usize, u32)> = (0..shape.count)
        .map(|_| {
            (
                rng.below(places),
                rng.below(query.len() as u64) as usize,
                rng.below(u64::from(shape.frames)) as u32,
            )
        })
        .collect();
    picks
        .par_iter()
        .map(|&(place, condition, frame)| {
            let img = render_frame(place, &query[condition], frame, &cfg);
            let jpeg = encode_jpeg(&img).map_err(|e| anyhow!("encode: {e}"))?;
            Ok(QueryImage {
                synth_place: place,
                jpeg: bytes::Bytes::from(jpeg),
                depth: None,
            })
        })
        .collect()
}

/// Renders synthetic place `place` under `condition` as `frames` frames at `size`.
pub fn scene_frames(
    place: u64,
    condition: &Condition,
    frames: u32,
    size: (u32, u32),
) -> Vec<image::RgbImage> {
    let cfg = SynthConfig {
        width: size.0,
        height: size.1,
        ..SynthConfig::default()
    };
    (0..frames)
        .map(|f| render_frame(place, condition, f, &cfg))
        .collect()
}

/// Seeds `places` places with one scene per condition directly through the library (the same
/// render -> describe -> `Store::add_scene` path as an upload minus HTTP; with `keep_frames` the
/// frames are also stored as JPEG with their PNG label maps, as an upload with `labels` parts).
/// Returns the store's place id of each synthetic place, in order.
pub fn seed_direct(
    engine: &Engine,
    places: u64,
    conditions: &[Condition],
    frames: u32,
    size: (u32, u32),
    keep_frames: bool,
) -> anyhow::Result<Vec<u64>> {
    let started = Instant::now();
    let store = engine.store();
    let mut ids = Vec::with_capacity(places as usize);
    for p in 0..places {
        let record = store
            .create_place(&format!("Load place {}", p + 1), &["loadtest".to_string()])
            .context("create place")?;
        store
            .add_annotation(
                record.id,
                &format!("synthetic place {p}"),
                serde_json::json!({ "synthetic_place": p }),
                None,
            )
            .context("add annotation")?;
        ids.push(record.id);
    }
    let done = std::sync::atomic::AtomicU64::new(0);
    ids.par_iter().enumerate().try_for_each(|(p, &id)| {
        for condition in conditions {
            let cfg = SynthConfig {
                width: size.0,
                height: size.1,
                ..SynthConfig::default()
            };
            let rendered: Vec<_> = (0..frames)
                .map(|f| render_annotated(p as u64, condition, f, &cfg))
                .collect();
            let descriptors: Vec<Vec<f32>> = rendered
                .iter()
                .map(|a| describe_frame(&Frame::from_rgb8(&a.image), engine.descriptor()))
                .collect();
            let (raw_frames, label_maps) = if keep_frames {
                let mut raw = Vec::with_capacity(rendered.len());
                let mut labels = Vec::with_capacity(rendered.len());
                for a in &rendered {
                    raw.push(encode_jpeg(&a.image)?);
                    let mut png = std::io::Cursor::new(Vec::new());
                    a.labels
                        .write_to(&mut png, image::ImageFormat::Png)
                        .context("label map PNG")?;
                    labels.push(png.into_inner());
                }
                (raw, labels)
            } else {
                (Vec::new(), Vec::new())
            };
            store
                .add_scene(NewScene {
                    place: id,
                    condition: condition.name.clone(),
                    captured_at: None,
                    landmarks: Vec::new(),
                    descriptors,
                    frame_sizes: rendered
                        .iter()
                        .map(|a| FrameSize {
                            width: a.image.width(),
                            height: a.image.height(),
                        })
                        .collect(),
                    raw_frames,
                    label_maps,
                    projection: placerec::store::Projection::Perspective,
                    depth_maps: Vec::new(),
                    panorama_views: None,
                    location: None,
                })
                .context("add scene")?;
        }
        progress(&done, places, started, "places");
        anyhow::Ok(())
    })?;
    Ok(ids)
}

/// `count` JPEG panorama queries (512 x 128, 360 degrees) of random places under the `query`
/// conditions, driven the other way than the seeded panoramas; with `depth` each carries its
/// depth map (an RGB-D robot), else none (a plain 360 camera).
pub fn panorama_queries(
    places: u64,
    query: &[Condition],
    count: usize,
    depth: bool,
    seed: u64,
) -> anyhow::Result<Vec<QueryImage>> {
    let cfg = PanoramaConfig::default();
    let mut rng = Rng::new(seed);
    let picks: Vec<(u64, usize)> = (0..count)
        .map(|_| (rng.below(places), rng.below(query.len() as u64) as usize))
        .collect();
    picks
        .par_iter()
        .map(|&(place, condition)| {
            let panorama = render_panorama(place, &query[condition], Direction::Reverse, &cfg)
                .map_err(|e| anyhow!("render: {e}"))?;
            let jpeg = encode_jpeg(&panorama.image).map_err(|e| anyhow!("encode: {e}"))?;
            let depth = if depth {
                let mut png = std::io::Cursor::new(Vec::new());
                panorama
                    .depth_mm
                    .write_to(&mut png, image::ImageFormat::Png)
                    .context("depth PNG")?;
                Some(bytes::Bytes::from(png.into_inner()))
            } else {
                None
            };
            Ok(QueryImage {
                synth_place: place,
                jpeg: bytes::Bytes::from(jpeg),
                depth,
            })
        })
        .collect()
}

/// Seeds `places` panorama places, one single-frame equirectangular scene per condition, driven
/// forward, each described as an upload describes it: the frame for the template index and, view
/// by view with its depth, for the panorama index (no raw frames or depth PNGs are kept).
pub fn seed_panoramas(
    engine: &Engine,
    places: u64,
    conditions: &[Condition],
) -> anyhow::Result<Vec<u64>> {
    let started = Instant::now();
    let store = engine.store();
    let cfg = PanoramaConfig::default();
    let mut ids = Vec::with_capacity(places as usize);
    for p in 0..places {
        let record = store
            .create_place(
                &format!("Panorama place {}", p + 1),
                &["loadtest".to_string()],
            )
            .context("create place")?;
        ids.push(record.id);
    }
    let done = std::sync::atomic::AtomicU64::new(0);
    ids.par_iter().enumerate().try_for_each(|(p, &id)| {
        for condition in conditions {
            let panorama = render_panorama(p as u64, condition, Direction::Forward, &cfg)
                .map_err(|e| anyhow!("render: {e}"))?;
            let frame = Frame::from_rgb8(&panorama.image);
            let depth = Frame::from_gray16(&panorama.depth_mm);
            let views = placerec::jobs::panorama::describe_frame(
                &frame,
                Some(&depth),
                engine.panorama_config(),
            )
            .map_err(|e| anyhow!("describe: {e}"))?;
            store
                .add_scene(NewScene {
                    place: id,
                    condition: condition.name.clone(),
                    captured_at: None,
                    landmarks: Vec::new(),
                    descriptors: vec![describe_frame(&frame, engine.descriptor())],
                    frame_sizes: vec![FrameSize {
                        width: frame.width,
                        height: frame.height,
                    }],
                    raw_frames: Vec::new(),
                    label_maps: Vec::new(),
                    projection: placerec::store::Projection::Equirectangular,
                    depth_maps: Vec::new(),
                    panorama_views: Some(views.to_bytes()),
                    location: None,
                })
                .context("add scene")?;
        }
        progress(&done, places, started, "panorama places");
        anyhow::Ok(())
    })?;
    Ok(ids)
}

/// Counts one seeded place and prints every thousandth.
fn progress(done: &std::sync::atomic::AtomicU64, places: u64, started: Instant, what: &str) {
    let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
    if n % 1000 == 0 {
        eprintln!(
            "  seeded {n}/{places} {what} ({:.0} s)",
            started.elapsed().as_secs_f64()
        );
    }
}
