//! Training the second stage's models ([`crate::recognize::rerank`]) from what the store keeps,
//! after a job's places are trained and the index is rebuilt.
//!
//! - **HALGE**: per place, its kept templates (the index rows) and the landmark crops of each
//!   template's middle frame: the scene's `meta.landmarks` boxes of that frame (boxes of a class
//!   that `labels.classes` names but `labels.static_classes` does not are dropped: a parked car
//!   belongs to one visit), else the most textured cells of a grid. Crops need the stored raw
//!   frame; a scene without one adds no crops. Nodes are centred on the map mean, which is
//!   measured when a job covers every place (or there is none) and kept for partial jobs, so
//!   every model and every query read the same mean.
//! - **Hierarchical**: the pixel classifier, trained on the scenes that carry label maps (an
//!   evenly spaced sample) at every job, and per place the edges of each kept template's middle
//!   frame. Templates without a label map are labelled by the classifier of their place's last
//!   job, so after a partial job they may have met an older classifier than the queries do; a
//!   retrain of every place makes them agree again.
//!
//! Models are stored per place and mode (`rerank` tree); a place's model records the templates it
//! was fitted on, so a place retrained or re-selected since is answered by the first stage until
//! its next job.

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};

use image::GrayImage;
use rayon::prelude::*;

use super::EngineError;
use crate::features::pixel_classifier::{PixelClassifier, PixelClassifierConfig};
use crate::features::semantic_edges::SemanticEdge;
use crate::features::{
    self, decode_image, DecodeLimits, DescriptorConfig, Frame, FrameTransform, LandmarkBox,
};
use crate::recognize::rerank::hierarchical::{template_edges, working_frame, TemplateEdges};
use crate::recognize::rerank::{
    embed_in_slot, landmark_nodes, Crop, FittedHalge, HalgeConfig, HalgeModels, HalgePlace,
    HierarchicalModels, HierarchicalPlace, RerankMode, RerankModels,
};
use crate::recognize::TemplateIndex;
use crate::store::{SceneRecord, Store, StoreError};

/// Meta keys of the map-wide parts.
pub const HALGE_MEAN_KEY: &str = "rerank_halge_mean";
pub const CLASSIFIER_KEY: &str = "rerank_pixel_classifier";

/// How the second stage's models are trained.
#[derive(Clone, Debug)]
pub struct RerankTraining {
    pub halge: HalgeConfig,
    /// Landmark proposals of a frame without boxes: the `cells` most textured cells of a
    /// `grid.0 x grid.1` grid.
    pub grid: (u32, u32),
    pub cells: usize,
    /// A crop is grown to at least this many pixels a side before it is described.
    pub crop_min_side: u32,
    /// The map's label classes and the static ones (`labels.classes`, `labels.static_classes`).
    pub classes: Vec<String>,
    pub static_classes: Vec<String>,
    /// Limits of decoding a stored frame.
    pub decode: DecodeLimits,
    /// Scenes with label maps the pixel classifier learns from, at most.
    pub classifier_scenes: usize,
}

impl Default for RerankTraining {
    fn default() -> Self {
        RerankTraining {
            halge: HalgeConfig::default(),
            grid: (4, 4),
            cells: 6,
            crop_min_side: 16,
            classes: features::landmarks::DEFAULT_CLASSES
                .iter()
                .map(|c| c.to_string())
                .collect(),
            static_classes: features::landmarks::DEFAULT_STATIC_CLASSES
                .iter()
                .map(|c| c.to_string())
                .collect(),
            decode: DecodeLimits::default(),
            classifier_scenes: 200,
        }
    }
}

impl RerankTraining {
    /// Ids of the static classes.
    pub fn static_ids(&self) -> Vec<u8> {
        self.static_classes
            .iter()
            .filter_map(|name| self.classes.iter().position(|c| c == name))
            .filter_map(|id| u8::try_from(id).ok())
            .collect()
    }

    /// Whether a box of this label belongs to one visit only.
    fn transient(&self, label: &str) -> bool {
        self.classes.iter().any(|c| c == label) && !self.static_classes.iter().any(|c| c == label)
    }
}

/// The mode byte of the `rerank` tree.
pub fn mode_byte(mode: RerankMode) -> u8 {
    match mode {
        RerankMode::None => 0,
        RerankMode::Halge => 1,
        RerankMode::Hierarchical => 2,
    }
}

/// What a model fit needs of the engine.
pub struct FitContext<'a> {
    pub store: &'a Store,
    pub index: &'a TemplateIndex,
    pub transform: Option<&'a FrameTransform>,
    pub descriptor: &'a DescriptorConfig,
    pub frame_len: usize,
    pub config: &'a RerankTraining,
}

/// The middle frame of a template: its slot in the f-frame template and the scene's frame there
/// (short scenes are padded cyclically).
pub(super) fn middle_frame(scene: &SceneRecord, frames_per_template: usize) -> (usize, usize) {
    let slot = frames_per_template / 2;
    (slot, slot % (scene.frames.max(1) as usize))
}

pub(super) fn decode_blob(
    store: &Store,
    hash_hex: &str,
    limits: &DecodeLimits,
) -> Result<Option<Frame>, StoreError> {
    Ok(store
        .blob_hex(hash_hex)?
        .and_then(|bytes| decode_image(&bytes, limits).ok()))
}

fn decode_label_map(store: &Store, hash_hex: &str) -> Result<Option<GrayImage>, StoreError> {
    Ok(store.blob_hex(hash_hex)?.and_then(|bytes| {
        image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
            .ok()
            .map(|img| img.to_luma8())
    }))
}

/// A template's scene and its middle frame (decoded), if the store keeps the frame.
fn template_frame(
    ctx: &FitContext<'_>,
    place: u64,
    template: u64,
) -> Result<Option<(SceneRecord, usize, usize, Frame)>, StoreError> {
    let Some(scene) = ctx.store.get_scene(place, template)? else {
        return Ok(None);
    };
    let f = ctx.index.dim() / ctx.frame_len.max(1);
    let (slot, frame_index) = middle_frame(&scene, f);
    let Some(hash) = scene.blobs.get(frame_index) else {
        return Ok(None);
    };
    let frame = decode_blob(ctx.store, hash, &ctx.config.decode)?;
    Ok(frame.map(|frame| (scene, slot, frame_index, frame)))
}

/// The landmark crops of one template's middle frame, in the index's row space.
fn template_crops(
    ctx: &FitContext<'_>,
    template_index: usize,
    scene: &SceneRecord,
    slot: usize,
    frame_index: usize,
    frame: &Frame,
) -> Vec<Crop> {
    let config = ctx.config;
    let f = ctx.index.dim() / ctx.frame_len.max(1);
    let given: Vec<LandmarkBox> = scene
        .landmarks
        .iter()
        .filter(|l| {
            l.frame as usize == frame_index
                && !l.label.as_deref().is_some_and(|t| config.transient(t))
        })
        .map(|l| {
            LandmarkBox::new(
                l.x as f32,
                l.y as f32,
                l.width as f32,
                l.height as f32,
                l.label.as_deref(),
            )
        })
        .collect();
    let boxes = if given.is_empty() {
        features::propose_textured_cells(frame, config.grid.0, config.grid.1, config.cells)
    } else {
        given
    };
    boxes
        .iter()
        .filter_map(|b| {
            let crop = features::crop(frame, b, config.crop_min_side);
            let described = features::describe_frame(&crop, ctx.descriptor);
            let described = match ctx.transform {
                Some(t) => t.apply(&described).ok()?,
                None => described,
            };
            if described.iter().all(|&v| v == 0.0) {
                return None;
            }
            let region = features::crop_region(frame.width, frame.height, b, config.crop_min_side)
                .scaled(1.0 / frame.width as f32, 1.0 / frame.height as f32);
            Some((template_index, region, embed_in_slot(&described, slot, f)))
        })
        .collect()
}

/// A place's HALGE model; `None` when the place is not indexed or the solve refuses its graph
/// (one template and no crop, say).
pub fn fit_halge_place(
    ctx: &FitContext<'_>,
    place: u64,
    mean: &[f32],
) -> Result<Option<FittedHalge>, StoreError> {
    let Some(templates) = ctx.index.templates_of(place) else {
        return Ok(None);
    };
    let templates = templates.to_vec();
    let Some(p) = ctx.index.place_ids().binary_search(&place).ok() else {
        return Ok(None);
    };
    let owned: Vec<Cow<'_, [f32]>> = ctx
        .index
        .place_rows(p)
        .filter_map(|row| ctx.index.row(row))
        .collect();
    let rows: Vec<&[f32]> = owned.iter().map(|r| r.as_ref()).collect();
    let mut crops = Vec::new();
    for (t, &template) in templates.iter().enumerate() {
        if let Some((scene, slot, frame_index, frame)) = template_frame(ctx, place, template)? {
            crops.extend(template_crops(ctx, t, &scene, slot, frame_index, &frame));
        }
    }
    let nodes = landmark_nodes(&crops);
    Ok(
        HalgePlace::fit(&rows, &nodes, &ctx.config.halge, Some(mean))
            .ok()
            .map(|model| FittedHalge { templates, model }),
    )
}

/// A place's hierarchical model: the edges of every kept template whose frame is stored; `None`
/// when none is.
pub fn fit_hierarchical_place(
    ctx: &FitContext<'_>,
    place: u64,
    classifier: Option<&PixelClassifier>,
    static_ids: &[u8],
) -> Result<Option<HierarchicalPlace>, StoreError> {
    let Some(templates) = ctx.index.templates_of(place) else {
        return Ok(None);
    };
    let mut out = HierarchicalPlace::default();
    for &template in templates {
        let Some((scene, _, frame_index, frame)) = template_frame(ctx, place, template)? else {
            continue;
        };
        let labels = match scene.label_maps.get(frame_index) {
            Some(hash) => decode_label_map(ctx.store, hash)?
                .filter(|m| m.dimensions() == (frame.width, frame.height)),
            None => None,
        };
        out.templates.push(TemplateEdges {
            template,
            edges: template_edges(&frame, labels.as_ref(), classifier, static_ids),
        });
    }
    Ok((!out.templates.is_empty()).then_some(out))
}

/// The pixel classifier of a map, from up to `classifier_scenes` scenes with label maps (the
/// middle frame of each, at the edges' working size); `None` when no scene has one or training
/// fails.
pub fn train_classifier(
    store: &Store,
    places: &[u64],
    config: &RerankTraining,
) -> Result<Option<PixelClassifier>, StoreError> {
    let mut labelled = Vec::new();
    for &place in places {
        for scene in store.scenes_of(place)? {
            if !scene.label_maps.is_empty() && !scene.blobs.is_empty() {
                labelled.push(scene);
            }
        }
    }
    if labelled.is_empty() || config.classes.is_empty() {
        return Ok(None);
    }
    let step = labelled
        .len()
        .div_ceil(config.classifier_scenes.max(1))
        .max(1);
    let mut pairs = Vec::new();
    for scene in labelled.iter().step_by(step) {
        let index = (scene.frames / 2) as usize;
        let (Some(frame_hash), Some(map_hash)) =
            (scene.blobs.get(index), scene.label_maps.get(index))
        else {
            continue;
        };
        let (Some(frame), Some(map)) = (
            decode_blob(store, frame_hash, &config.decode)?,
            decode_label_map(store, map_hash)?,
        ) else {
            continue;
        };
        if map.dimensions() != (frame.width, frame.height) {
            continue;
        }
        let (small, small_map) = working_frame(&frame, Some(&map));
        let Some(small_map) = small_map else { continue };
        pairs.push((small.into_owned(), small_map.into_owned()));
    }
    let refs: Vec<(&Frame, &GrayImage)> = pairs.iter().map(|(f, m)| (f, m)).collect();
    Ok(PixelClassifier::train(
        &refs,
        config.classes.len(),
        &PixelClassifierConfig::default(),
    )
    .ok())
}

/// Encodes a hierarchical model compactly: per template its id, then per edge its class and its
/// descriptor as little-endian f32 (JSON would triple the size of the numbers).
pub fn encode_hierarchical(place: &HierarchicalPlace) -> Vec<u8> {
    let mut out = Vec::with_capacity(place.bytes() + 16);
    out.extend_from_slice(&(place.templates.len() as u32).to_le_bytes());
    for t in &place.templates {
        out.extend_from_slice(&t.template.to_le_bytes());
        out.extend_from_slice(&(t.edges.len() as u32).to_le_bytes());
        for e in &t.edges {
            out.push(e.class);
            out.extend_from_slice(&(e.descriptor.len() as u32).to_le_bytes());
            for v in &e.descriptor {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
    }
    out
}

/// Decodes [`encode_hierarchical`]'s bytes; `None` if they are not such bytes.
pub fn decode_hierarchical(bytes: &[u8]) -> Option<HierarchicalPlace> {
    struct Reader<'a>(&'a [u8]);
    impl Reader<'_> {
        fn take<const N: usize>(&mut self) -> Option<[u8; N]> {
            let (head, rest) = self.0.split_at_checked(N)?;
            self.0 = rest;
            head.try_into().ok()
        }
        fn u32(&mut self) -> Option<usize> {
            self.take::<4>().map(|b| u32::from_le_bytes(b) as usize)
        }
    }
    let mut r = Reader(bytes);
    let templates = r.u32()?;
    let mut out = HierarchicalPlace::default();
    for _ in 0..templates {
        let template = u64::from_le_bytes(r.take::<8>()?);
        let edges = r.u32()?;
        let mut list = Vec::with_capacity(edges.min(1024));
        for _ in 0..edges {
            let class = r.take::<1>()?[0];
            let len = r.u32()?;
            if len > r.0.len() / 4 {
                return None;
            }
            let descriptor = (0..len)
                .map(|_| r.take::<4>().map(f32::from_le_bytes))
                .collect::<Option<Vec<f32>>>()?;
            list.push(SemanticEdge { class, descriptor });
        }
        out.templates.push(TemplateEdges {
            template,
            edges: list,
        });
    }
    r.0.is_empty().then_some(out)
}

/// Progress of a fit over many places: called with (done, without model) every so often.
pub type Progress<'a> = &'a (dyn Fn(usize, usize) + Sync);

/// Fits and stores the models of `mode` for `places` (in parallel on the current rayon pool),
/// with the map-wide parts: HALGE's mean is measured on `ctx.index` when `remeasure_mean` or when
/// none is stored (of this row length); the classifier is retrained from the whole map. Stops
/// between batches of places when `stop` says so. Returns how many places were left without a
/// model.
pub fn fit_and_store(
    ctx: &FitContext<'_>,
    mode: RerankMode,
    places: &[u64],
    remeasure_mean: bool,
    all_places: &[u64],
    progress: Progress<'_>,
    stop: &dyn Fn() -> bool,
) -> Result<usize, EngineError> {
    let store = ctx.store;
    let byte = mode_byte(mode);
    let chunk = 64;
    let mut done = 0usize;
    let mut without = 0usize;
    match mode {
        RerankMode::None => return Ok(0),
        RerankMode::Halge => {
            let stored: Option<Vec<f32>> = store.meta_json(HALGE_MEAN_KEY)?;
            let mean = match stored {
                Some(m) if !remeasure_mean && m.len() == ctx.index.dim() => m,
                _ => {
                    let m = ctx.index.mean_row();
                    store.put_meta_json(HALGE_MEAN_KEY, &m)?;
                    m
                }
            };
            for batch in places.chunks(chunk) {
                if stop() {
                    break;
                }
                let fitted: Vec<(u64, Option<FittedHalge>)> = batch
                    .par_iter()
                    .map(|&p| fit_halge_place(ctx, p, &mean).map(|m| (p, m)))
                    .collect::<Result<_, StoreError>>()?;
                let mut rows = Vec::with_capacity(fitted.len());
                for (place, model) in fitted {
                    match model {
                        Some(m) => rows.push((
                            place,
                            serde_json::to_vec(&m)
                                .map_err(|e| StoreError::Corrupt(e.to_string()))?,
                        )),
                        None => without += 1,
                    }
                }
                store.put_rerank_models(byte, &rows)?;
                done += batch.len();
                progress(done, without);
            }
        }
        RerankMode::Hierarchical => {
            let classifier = train_classifier(store, all_places, ctx.config)?;
            match &classifier {
                Some(c) => store.put_meta_json(CLASSIFIER_KEY, c)?,
                None => store.put_meta_json::<Option<PixelClassifier>>(CLASSIFIER_KEY, &None)?,
            }
            let static_ids = ctx.config.static_ids();
            for batch in places.chunks(chunk) {
                if stop() {
                    break;
                }
                let fitted: Vec<(u64, Option<HierarchicalPlace>)> = batch
                    .par_iter()
                    .map(|&p| {
                        fit_hierarchical_place(ctx, p, classifier.as_ref(), &static_ids)
                            .map(|m| (p, m))
                    })
                    .collect::<Result<_, StoreError>>()?;
                let mut rows = Vec::with_capacity(fitted.len());
                for (place, model) in fitted {
                    match model {
                        Some(m) => rows.push((place, encode_hierarchical(&m))),
                        None => without += 1,
                    }
                }
                store.put_rerank_models(byte, &rows)?;
                done += batch.len();
                progress(done, without);
            }
        }
    }
    Ok(without)
}

/// The stored models of `mode` for the `indexed` places of an index of row length `dim`, ready
/// to publish (`None` for `none`). Unreadable models are skipped (derived data: the next job
/// rewrites them).
pub fn load_models(
    store: &Store,
    dim: usize,
    indexed: &HashSet<u64>,
    mode: RerankMode,
    config: &RerankTraining,
) -> Result<Option<RerankModels>, StoreError> {
    if mode == RerankMode::None {
        return Ok(None);
    }
    let stored = store.rerank_models(mode_byte(mode))?;
    let stored = stored.into_iter().filter(|(p, _)| indexed.contains(p));
    Ok(Some(match mode {
        RerankMode::None => return Ok(None),
        RerankMode::Halge => {
            let mean: Vec<f32> = store
                .meta_json::<Vec<f32>>(HALGE_MEAN_KEY)
                .ok()
                .flatten()
                .unwrap_or_default();
            let places: HashMap<u64, FittedHalge> = if mean.len() == dim {
                stored
                    .filter_map(|(p, bytes)| {
                        serde_json::from_slice::<FittedHalge>(&bytes)
                            .ok()
                            .map(|m| (p, m))
                    })
                    .collect()
            } else {
                HashMap::new()
            };
            RerankModels::Halge(HalgeModels { mean, places })
        }
        RerankMode::Hierarchical => {
            let classifier = store
                .meta_json::<Option<PixelClassifier>>(CLASSIFIER_KEY)
                .ok()
                .flatten()
                .flatten();
            RerankModels::Hierarchical(HierarchicalModels {
                classifier,
                static_ids: config.static_ids(),
                places: stored
                    .filter_map(|(p, bytes)| decode_hierarchical(&bytes).map(|m| (p, m)))
                    .collect(),
            })
        }
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hierarchical_models_round_trip_and_truncated_bytes_are_refused() {
        let place = HierarchicalPlace {
            templates: vec![
                TemplateEdges {
                    template: 7,
                    edges: vec![
                        SemanticEdge {
                            class: 3,
                            descriptor: vec![0.5, -0.25, 1.0],
                        },
                        SemanticEdge {
                            class: 0,
                            descriptor: vec![],
                        },
                    ],
                },
                TemplateEdges {
                    template: 9,
                    edges: vec![],
                },
            ],
        };
        let bytes = encode_hierarchical(&place);
        assert_eq!(decode_hierarchical(&bytes), Some(place));
        assert_eq!(decode_hierarchical(&bytes[..bytes.len() - 1]), None);
        let mut longer = bytes.clone();
        longer.push(0);
        assert_eq!(decode_hierarchical(&longer), None);
        assert_eq!(decode_hierarchical(&[255, 255, 255, 255]), None);
    }

    #[test]
    fn static_ids_and_transient_labels_follow_the_label_settings() {
        let config = RerankTraining::default();
        let ids = config.static_ids();
        assert!(!ids.is_empty());
        assert!(config.transient("car"));
        assert!(!config.transient("sign"));
        // A label the map does not name as a class is a landmark like any other.
        assert!(!config.transient("valve 3"));
    }
}
