//! The demo data set: synthetic places under several conditions, with annotations, written through the
//! same decode + describe path as real uploads.

use std::io::Cursor;

use image::{ImageFormat, RgbImage};

use super::{Engine, EngineError};
use crate::eval::synthetic::{
    render_annotated, render_frame, standard_conditions, Condition, SynthConfig,
};
use crate::features::{decode_image, describe_frame, DecodeLimits};
use crate::store::{FrameSize, NewScene, StoreError};

/// Conditions the demo trains on; the remaining standard condition (`autumn`) is held out for queries.
/// (Fog held out is harder for the default HOG descriptor: with 8 places its single-frame query was
/// answered `unknown` by margin in tests/service_cli.rs, so the demo does not use it.)
pub const DEMO_TRAIN_CONDITIONS: [&str; 4] = ["summer", "winter", "dusk", "fog"];
/// The held-out condition of the demo query image.
pub const DEMO_QUERY_CONDITION: &str = "autumn";

const ANNOTATIONS: [&str; 6] = [
    "valve 3 leaks",
    "cracked weld, inspect",
    "pressure gauge reads high",
    "loose handrail",
    "fire extinguisher due for service",
    "cable tray overloaded",
];

/// Errors of demo seeding.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error(transparent)]
    Engine(#[from] EngineError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("image: {0}")]
    Image(String),
}

/// Encodes an RGB image as PNG bytes.
pub fn encode_png(img: &RgbImage) -> Result<Vec<u8>, DemoError> {
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, ImageFormat::Png)
        .map_err(|e| DemoError::Image(e.to_string()))?;
    Ok(out.into_inner())
}

/// Encodes an RGB image as JPEG bytes (quality 90).
pub fn encode_jpeg(img: &RgbImage) -> Result<Vec<u8>, DemoError> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
        .encode_image(img)
        .map_err(|e| DemoError::Image(e.to_string()))?;
    Ok(out)
}

/// The render configuration of the demo (seed fixed so that the query image matches the stored places).
pub fn demo_synth_config() -> SynthConfig {
    SynthConfig::default()
}

fn condition(name: &str) -> Result<Condition, DemoError> {
    standard_conditions()
        .into_iter()
        .find(|c| c.name == name)
        .ok_or_else(|| DemoError::Image(format!("no synthetic condition {name}")))
}

/// Seeds `places` demo places (if the store has no place yet) with one scene per training condition of
/// `frames` frames each, and queues their training. Returns the number of places created (0 if the store
/// was not empty).
pub fn seed(engine: &Engine, places: u64, frames: u32, keep_raw: bool) -> Result<u64, DemoError> {
    let store = engine.store();
    if !store.place_ids()?.is_empty() {
        return Ok(0);
    }
    let cfg = demo_synth_config();
    let conditions: Vec<Condition> = DEMO_TRAIN_CONDITIONS
        .iter()
        .map(|name| condition(name))
        .collect::<Result<_, _>>()?;
    let limits = DecodeLimits::default();
    for synth_place in 0..places {
        let name = format!("Demo place {}", synth_place + 1);
        let record = store.create_place(&name, &["demo".to_string()])?;
        let note = ANNOTATIONS[(synth_place as usize) % ANNOTATIONS.len()];
        store.add_annotation(
            record.id,
            note,
            serde_json::json!({ "severity": 1 + synth_place % 3, "synthetic_place": synth_place }),
            None,
        )?;
        for condition in &conditions {
            let mut descriptors = Vec::new();
            let mut raw_frames = Vec::new();
            let mut label_maps = Vec::new();
            let mut frame_sizes = Vec::new();
            for frame in 0..frames {
                let annotated = render_annotated(synth_place, condition, frame, &cfg);
                let png = encode_png(&annotated.image)?;
                // The renderer knows every pixel's class: the demo map carries label maps.
                let mut labels = Cursor::new(Vec::new());
                annotated
                    .labels
                    .write_to(&mut labels, ImageFormat::Png)
                    .map_err(|e| DemoError::Image(e.to_string()))?;
                label_maps.push(labels.into_inner());
                let decoded =
                    decode_image(&png, &limits).map_err(|e| DemoError::Image(e.to_string()))?;
                descriptors.push(describe_frame(&decoded, engine.descriptor()));
                frame_sizes.push(FrameSize {
                    width: decoded.width,
                    height: decoded.height,
                });
                if keep_raw {
                    raw_frames.push(png);
                }
            }
            store.add_scene(NewScene {
                place: record.id,
                condition: condition.name.clone(),
                captured_at: None,
                landmarks: Vec::new(),
                descriptors,
                frame_sizes,
                raw_frames,
                label_maps,
                projection: crate::store::Projection::Perspective,
                depth_maps: Vec::new(),
                panorama_views: None,
                location: None,
            })?;
        }
    }
    engine.enqueue_retrain(None, None)?;
    Ok(places)
}

/// The demo query: synthetic place `synth_place` (0-based; stored as "Demo place {synth_place + 1}") under
/// the held-out condition, as JPEG bytes.
pub fn query_image(synth_place: u64) -> Result<Vec<u8>, DemoError> {
    let img = render_frame(
        synth_place,
        &condition(DEMO_QUERY_CONDITION)?,
        0,
        &demo_synth_config(),
    );
    encode_jpeg(&img)
}
