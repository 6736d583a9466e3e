//! `placerec eval --rerank halge`: the second stage on the "all templates" ranking, by the
//! service's re-ranking code ([`crate::recognize::rerank`]).
//!
//! Per place, HALGE's graph is built from the place's training scenes (one holistic node per
//! training condition) and landmark crops of each scene's middle frame: the boxes of the
//! condition folder's `landmarks.json` when every training condition has one, otherwise the most
//! textured cells of a grid ([`crate::features::propose_textured_cells`]). Boxes whose label is
//! a non-static class of the landmarks file (cars) are dropped: they belong to one visit. A crop
//! is described like a frame and placed in the middle frame's slot of the sequence feature, so
//! its dot product with a template is the middle frames' cosine, scaled as the template's.

use std::time::Instant;

use indicatif::ProgressBar;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::annotations::{read_landmarks, LandmarkFile};
use super::dataset::ConditionFolder;
use super::metrics::{evaluate, LatencyStats, QueryOutcome, Tolerance};
use super::protocol::{load_one, EvalError, MethodResult};
use crate::features::pixel_classifier::{PixelClassifier, PixelClassifierConfig};
use crate::features::semantic_edges::edge_similarity;
use crate::features::{self, DecodeLimits, DescriptorConfig, LandmarkBox};
use crate::recognize::rerank::hierarchical::{scene_semantics, SceneSemantics};
use crate::recognize::rerank::{
    embed_in_slot, halge_rescore, landmark_nodes, rerank, Crop, HalgeConfig, HalgePlace, HalgeSpan,
    DEFAULT_SPATIAL_ALPHA,
};
use crate::recognize::{PlaceScore, TemplateIndex};
use crate::solve::HalgeParams;

/// Settings of the re-ranking rows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RerankOptions {
    /// Add the HALGE rows.
    pub halge: bool,
    /// Add the hierarchical (coarse-to-fine semantic) rows.
    pub hierarchical: bool,
    /// Places of the first stage that the second stage re-scores.
    pub shortlist: usize,
    /// Landmark proposals where a dataset has no boxes: a `cols x rows` grid, the `k` most
    /// textured cells.
    pub grid: (u32, u32),
    pub cells: usize,
    /// A crop is grown to at least this many pixels per side before it is described.
    pub crop_min_side: u32,
    /// Requested dimension r of every HALGE projection.
    pub rank: usize,
    /// Ridge on HALGE's constraint ([`HalgeParams::ridge`]).
    pub ridge: f64,
    /// Centre nodes and queries on the map mean ([`HalgeConfig::center`]).
    pub center: bool,
}

impl Default for RerankOptions {
    fn default() -> Self {
        RerankOptions {
            halge: false,
            hierarchical: false,
            shortlist: 10,
            grid: (4, 4),
            cells: 6,
            crop_min_side: 16,
            rank: HalgeConfig::default().params.rank,
            ridge: HalgeConfig::default().params.ridge,
            center: HalgeConfig::default().center,
        }
    }
}

/// What the HALGE rows need of the run.
pub struct RerankInput<'a> {
    pub options: &'a RerankOptions,
    /// The training condition folders, in `scenes` order.
    pub folders: &'a [&'a ConditionFolder],
    /// scenes[condition][place]: the training conditions, then the query condition last.
    pub scenes: &'a [Vec<Vec<f32>>],
    /// The first stage: every training scene of every place.
    pub index: &'a TemplateIndex,
    /// The first stage's ranking of every place for each query (computed once for every re-ranker).
    pub first_stage: &'a [Vec<PlaceScore>],
    pub places: usize,
    pub stride: usize,
    pub seq_len: usize,
    pub size: Option<(u32, u32)>,
    pub descriptors: &'a DescriptorConfig,
    pub tolerance: Tolerance,
    pub bar: &'a ProgressBar,
}

/// Where a variant's landmarks come from.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Source {
    /// The dataset's boxes (or the proposals when it has none).
    Dataset,
    /// Proposed cells even where the dataset has boxes: to measure proposals against boxes.
    Proposed,
    /// No landmarks: templates only.
    None,
}

struct Variant {
    name: String,
    config: HalgeConfig,
    source: Source,
    /// Rank by first-stage score + HALGE score instead of the HALGE score alone.
    combine: bool,
}

/// One place's landmark crops per source, in the sequence-feature space.
struct PlaceCrops {
    dataset: Vec<Crop>,
    proposed: Vec<Crop>,
}

/// The HALGE rows (family "halge") and notes on what they ran on.
pub fn halge_rows(input: &RerankInput<'_>) -> Result<(Vec<MethodResult>, Vec<String>), EvalError> {
    let opts = input.options;
    let s = input.folders.len();
    let landmark_files: Vec<Option<LandmarkFile>> = input
        .folders
        .iter()
        .map(|folder| {
            let dir = folder.files.first().and_then(|f| f.parent());
            dir.map(read_landmarks).transpose().map(Option::flatten)
        })
        .collect::<Result<_, _>>()
        .map_err(|e| EvalError::Invalid(e.to_string()))?;
    let has_boxes = landmark_files.iter().all(Option::is_some);
    let mut notes = vec![format!(
        "halge: re-ranks the top {} places of \"all templates\"; rank r = {}, ridge {}, centred on the map mean: {}; landmarks: {}; crops \
         of each scene's middle frame, grown to >= {} px a side.",
        opts.shortlist,
        opts.rank,
        opts.ridge,
        opts.center,
        if has_boxes {
            "the dataset's landmarks.json boxes (non-static classes dropped)".to_string()
        } else {
            format!(
                "no landmarks.json, so the {} most textured cells of a {}x{} grid",
                opts.cells, opts.grid.0, opts.grid.1
            )
        },
        opts.crop_min_side
    )];

    let mut variants = Vec::new();
    let base = |p: f64, span: HalgeSpan, alpha: f64| HalgeConfig {
        params: HalgeParams {
            p,
            rank: opts.rank,
            ridge: opts.ridge,
            ..HalgeConfig::default().params
        },
        span,
        spatial_alpha: alpha,
        center: opts.center,
        ..HalgeConfig::default()
    };
    let landmarks_name = if has_boxes { "boxes" } else { "proposed cells" };
    let alpha = DEFAULT_SPATIAL_ALPHA;
    for p in [1.5, 2.0] {
        variants.push(Variant {
            name: format!("HALGE p={p}, {landmarks_name}"),
            config: base(p, HalgeSpan::Templates, alpha),
            source: Source::Dataset,
            combine: false,
        });
    }
    variants.push(Variant {
        name: format!("HALGE p=1.5 + first stage (sum of scores), {landmarks_name}"),
        config: base(1.5, HalgeSpan::Templates, alpha),
        source: Source::Dataset,
        combine: true,
    });
    variants.push(Variant {
        name: format!("HALGE p=1.5 spatial alpha=0.5, {landmarks_name}"),
        config: base(1.5, HalgeSpan::Templates, 0.5),
        source: Source::Dataset,
        combine: false,
    });
    if has_boxes {
        variants.push(Variant {
            name: "HALGE p=1.5, proposed cells".into(),
            config: base(1.5, HalgeSpan::Templates, alpha),
            source: Source::Proposed,
            combine: false,
        });
    }
    variants.push(Variant {
        name: "HALGE p=1.5, no landmarks".into(),
        config: base(1.5, HalgeSpan::Templates, alpha),
        source: Source::None,
        combine: false,
    });
    if input.seq_len == 1 {
        // The paper's span stores every crop; proposed cells keep that to a few per scene.
        variants.push(Variant {
            name: "HALGE p=1.5, proposed cells, paper span (templates + crops)".into(),
            config: base(1.5, HalgeSpan::Nodes, alpha),
            source: Source::Proposed,
            combine: false,
        });
    }

    // The map mean that centred models subtract: the mean of every training scene.
    let dim = input.scenes[0][0].len();
    let mut map_mean = vec![0.0f32; dim];
    for condition in &input.scenes[..s] {
        for scene in condition {
            for (m, v) in map_mean.iter_mut().zip(scene) {
                *m += v;
            }
        }
    }
    let count = (s * input.places).max(1) as f32;
    map_mean.iter_mut().for_each(|m| *m /= count);

    // Crops and fits, place by place (the crops of one place are dropped once it is fitted).
    let started = Instant::now();
    type Fitted = (Vec<Option<HalgePlace>>, Vec<f64>, usize, usize);
    let fitted: Vec<Fitted> = (0..input.places)
        .into_par_iter()
        .map(|place| {
            let crops = place_crops(input, &landmark_files, has_boxes, place)?;
            let templates: Vec<&[f32]> =
                (0..s).map(|c| input.scenes[c][place].as_slice()).collect();
            let mut models = Vec::with_capacity(variants.len());
            let mut seconds = Vec::with_capacity(variants.len());
            for variant in &variants {
                // A dataset without boxes has only the proposals.
                let chosen: &[Crop] = match variant.source {
                    Source::Dataset if has_boxes => &crops.dataset,
                    Source::Dataset | Source::Proposed => &crops.proposed,
                    Source::None => &[],
                };
                let nodes = landmark_nodes(chosen);
                let t = Instant::now();
                models.push(
                    HalgePlace::fit(&templates, &nodes, &variant.config, Some(&map_mean)).ok(),
                );
                seconds.push(t.elapsed().as_secs_f64());
            }
            input.bar.inc(1);
            let landmarks = if has_boxes {
                crops.dataset.len()
            } else {
                crops.proposed.len()
            };
            Ok((models, seconds, landmarks, crops.proposed.len()))
        })
        .collect::<Result<_, EvalError>>()?;
    let crop_s = started.elapsed().as_secs_f64();
    let dataset_crops: usize = fitted.iter().map(|f| f.2).sum();
    let proposed_crops: usize = fitted.iter().map(|f| f.3).sum();
    notes.push(format!(
        "halge: {:.1} landmark crops per place ({:.1} proposed cells), crops and fits {:.1} s in all.",
        dataset_crops as f64 / input.places as f64,
        proposed_crops as f64 / input.places as f64,
        crop_s
    ));

    let queries = &input.scenes[s];
    let first_stage = input.first_stage;
    let mut rows = Vec::new();
    for (v, variant) in variants.iter().enumerate() {
        let with_model = fitted.iter().filter(|f| f.0[v].is_some()).count();
        let model_bytes: usize = fitted
            .iter()
            .filter_map(|f| f.0[v].as_ref())
            .map(HalgePlace::bytes)
            .sum();
        let fit_s: f64 = fitted.iter().map(|f| f.1[v]).sum();
        let mut outcomes = Vec::with_capacity(queries.len());
        let mut micros = Vec::with_capacity(queries.len());
        for (truth, (query, ranked)) in queries.iter().zip(first_stage).enumerate() {
            let t = Instant::now();
            let query_mean_dot = dot(query, &map_mean);
            let reranked = rerank(ranked, opts.shortlist, |candidate| {
                let place = candidate.place as usize;
                let model = fitted[place].0[v].as_ref()?;
                let cosines: Vec<f32> = (0..s)
                    .map(|c| dot(&input.scenes[c][place], query))
                    .collect();
                Some(if variant.combine {
                    halge_rescore(model, &cosines, query_mean_dot, candidate.score)
                } else {
                    model.score(&cosines, query_mean_dot, query)
                })
            });
            micros.push(t.elapsed().as_secs_f64() * 1e6);
            outcomes.push(QueryOutcome::of_ranking(truth, &reranked));
        }
        let total = input.places * s;
        rows.push(MethodResult {
            name: variant.name.clone(),
            family: "halge".into(),
            gamma: None,
            reference: None,
            templates_kept: total,
            templates_total: total,
            kept_percent: 100.0,
            bytes: input.index.bytes() + model_bytes,
            train_total_s: fit_s,
            train_per_place_ms: 1e3 * fit_s / input.places as f64,
            latency: LatencyStats::from_micros(&micros),
            latency_measures: format!(
                "second stage only: HALGE scores of the top {} places from their template cosines \
                 (the first stage is the \"all templates\" scan)",
                opts.shortlist
            ),
            metrics: evaluate(&outcomes, input.tolerance),
        });
        notes.push(format!(
            "{}: models for {with_model} of {} places, {:.0} bytes per place.",
            variant.name,
            input.places,
            model_bytes as f64 / with_model.max(1) as f64
        ));
    }
    Ok((rows, notes))
}

/// Sequential-sum dot product. Not `recognize::kernels::dot`: HALGE's whitening amplifies the
/// last bits of a query's template cosines, and the SIMD kernel's summation order moves one query
/// of 500 in the committed synthetic rows (dusk f = 1 R@1 0.388 -> 0.386); these rows are kept
/// reproducible by the order they were measured with.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The landmark crops of one place: per training condition, its middle frame's boxes (dataset)
/// and proposals, described and embedded in the sequence feature's middle slot.
fn place_crops(
    input: &RerankInput<'_>,
    files: &[Option<LandmarkFile>],
    has_boxes: bool,
    place: usize,
) -> Result<PlaceCrops, EvalError> {
    let f = input.seq_len;
    let index = place * input.stride + f / 2;
    let opts = input.options;
    let mut crops = PlaceCrops {
        dataset: Vec::new(),
        proposed: Vec::new(),
    };
    for (c, folder) in input.folders.iter().enumerate() {
        let frame = load_one(folder, index, input.size, &DecodeLimits::default())?;
        // Crops of two visits are the same landmark when their (grown) regions overlap.
        let relative = |b: &LandmarkBox| {
            features::crop_region(frame.width, frame.height, b, opts.crop_min_side)
                .scaled(1.0 / frame.width as f32, 1.0 / frame.height as f32)
        };
        let describe = |b: &LandmarkBox| -> Vec<f32> {
            let crop = features::crop(&frame, b, opts.crop_min_side);
            let descriptor = features::describe_frame(&crop, input.descriptors);
            embed_in_slot(&descriptor, f / 2, f)
        };
        let proposals =
            features::propose_textured_cells(&frame, opts.grid.0, opts.grid.1, opts.cells);
        for b in &proposals {
            crops.proposed.push((c, relative(b), describe(b)));
        }
        if !has_boxes {
            continue;
        }
        let Some(file) = &files[c] else { continue };
        let path = &folder.files[index];
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
        let Some(boxes) = name.and_then(|n| file.frames.get(&n)) else {
            continue;
        };
        // Boxes are in the file's pixels; the frame may have been resampled.
        let (file_w, file_h) = image::image_dimensions(path)
            .map_err(|e| EvalError::Invalid(format!("{}: {e}", path.display())))?;
        let sx = frame.width as f32 / file_w as f32;
        let sy = frame.height as f32 / file_h as f32;
        for b in boxes {
            let transient = b.label.as_ref().is_some_and(|label| {
                file.classes.contains(label) && !file.static_classes.contains(label)
            });
            if transient {
                continue;
            }
            let b = b.scaled(sx, sy);
            crops.dataset.push((c, relative(&b), describe(&b)));
        }
    }
    Ok(crops)
}

fn cosine(a: &Option<Vec<f32>>, b: &Option<Vec<f32>>) -> f32 {
    match (a, b) {
        (Some(a), Some(b)) => dot(a, b),
        _ => 0.0,
    }
}

/// The hierarchical rows (family "hierarchical"): the paper's coarse stage (aggregation
/// descriptor) alone, its fine stage (semantic edges) alone, the hierarchy at n = 10 and 15, and
/// the fine stage on the "all templates" shortlist. Unlabelled on every dataset; with label maps
/// where every condition has them, the queries' own maps stand in for a pixel classifier (an
/// upper bound, said in the row name).
pub fn hierarchical_rows(
    input: &RerankInput<'_>,
    query_folder: &ConditionFolder,
) -> Result<(Vec<MethodResult>, Vec<String>), EvalError> {
    let s = input.folders.len();
    let f = input.seq_len;
    let all_folders: Vec<&ConditionFolder> = input
        .folders
        .iter()
        .copied()
        .chain(std::iter::once(query_folder))
        .collect();
    let landmark_file = input
        .folders
        .first()
        .and_then(|folder| folder.files.first().and_then(|f| f.parent()))
        .map(read_landmarks)
        .transpose()
        .map_err(|e| EvalError::Invalid(e.to_string()))?
        .flatten();
    let static_ids: Vec<u8> = landmark_file
        .as_ref()
        .map(|file| {
            file.static_classes
                .iter()
                .filter_map(|name| file.classes.iter().position(|c| c == name))
                .map(|id| id as u8)
                .collect()
        })
        .unwrap_or_default();
    let label_path = |folder: &ConditionFolder, index: usize| {
        let path = &folder.files[index];
        path.parent()
            .map(|dir| super::annotations::label_map_path(dir, path))
    };
    let labelled = !static_ids.is_empty()
        && all_folders
            .iter()
            .all(|folder| label_path(folder, 0).is_some_and(|p| p.exists()));
    let load_labels = |folder: &ConditionFolder,
                       index: usize,
                       size: (u32, u32)|
     -> Result<image::GrayImage, EvalError> {
        let path =
            label_path(folder, index).ok_or_else(|| EvalError::Invalid("no label path".into()))?;
        let map = image::open(&path)
            .map_err(|e| EvalError::Invalid(format!("{}: {e}", path.display())))?
            .to_luma8();
        // Label maps are at the file's size; the frame may have been resampled.
        Ok(if map.dimensions() != size {
            image::imageops::resize(&map, size.0, size.1, image::imageops::FilterType::Nearest)
        } else {
            map
        })
    };
    let load_frame = |folder: &ConditionFolder, index: usize| {
        load_one(folder, index, input.size, &DecodeLimits::default())
    };
    let started = Instant::now();
    // The pixel classifier, from the training conditions' label maps (up to 200 scenes each).
    let classifier = if labelled {
        let step = input.places.div_ceil(200).max(1);
        let mut pairs = Vec::new();
        for folder in input.folders {
            for place in (0..input.places).step_by(step) {
                let index = place * input.stride + f / 2;
                let frame = load_frame(folder, index)?;
                let map = load_labels(folder, index, (frame.width, frame.height))?;
                pairs.push((frame, map));
            }
        }
        let refs: Vec<(&features::Frame, &image::GrayImage)> =
            pairs.iter().map(|(f, l)| (f, l)).collect();
        let classes = landmark_file.as_ref().map_or(0, |file| file.classes.len());
        PixelClassifier::train(&refs, classes, &PixelClassifierConfig::default()).ok()
    } else {
        None
    };
    // Per condition and place: unlabelled, with the given label map, and (query condition) with
    // the classifier's label map.
    type Semantics = (
        SceneSemantics,
        Option<SceneSemantics>,
        Option<SceneSemantics>,
    );
    let per_condition =
        |folder: &ConditionFolder, is_query: bool| -> Result<Vec<Semantics>, EvalError> {
            (0..input.places)
                .into_par_iter()
                .map(|place| {
                    let index = place * input.stride + f / 2;
                    let frame = load_frame(folder, index)?;
                    let plain = scene_semantics(&frame, None, &[]);
                    let given = if labelled {
                        let map = load_labels(folder, index, (frame.width, frame.height))?;
                        Some(scene_semantics(&frame, Some(&map), &static_ids))
                    } else {
                        None
                    };
                    let predicted = match (&classifier, is_query) {
                        (Some(c), true) => Some(scene_semantics(
                            &frame,
                            Some(&c.predict(&frame)),
                            &static_ids,
                        )),
                        _ => None,
                    };
                    input.bar.inc(1);
                    Ok((plain, given, predicted))
                })
                .collect()
        };
    let semantics: Vec<Vec<Semantics>> = all_folders
        .iter()
        .enumerate()
        .map(|(c, folder)| per_condition(folder, c == s))
        .collect::<Result<_, _>>()?;
    let extract_s = started.elapsed().as_secs_f64();
    let mut notes = Vec::new();
    if let Some(c) = &classifier {
        notes.push(format!(
            "hierarchical: pixel classifier (softmax on cell colour, gradient and position) labels {:.1}% of its \
             training cells right.",
            100.0 * c.training_accuracy
        ));
    }
    notes.push(format!(
        "hierarchical: CNN-free reading (HOG blocks for the coarse stage, label-map or Canny borders for the \
         fine stage), middle frame of each scene; features of {} scenes in {extract_s:.1} s; label maps: {}.",
        semantics.len() * input.places,
        if labelled { "yes (static classes of landmarks.json)" } else { "none, so every edge and block is one class" }
    ));

    let queries = &input.scenes[s];
    let first_stage = input.first_stage;
    let fine_all_places = input.places <= FINE_ONLY_MAX_PLACES;
    if !fine_all_places {
        notes.push(format!(
            "hierarchical: fine-only rows skipped above {FINE_ONLY_MAX_PLACES} places (every edge of every \
             query against every scene)."
        ));
    }
    let mut rows = Vec::new();
    // 0: unlabelled; 1: references labelled, queries by the classifier; 2: queries' own maps.
    for variant in 0..3 {
        if variant > 0 && !labelled || variant == 1 && classifier.is_none() {
            continue;
        }
        let pick = |c: usize, p: usize| -> &SceneSemantics {
            let (plain, given, predicted) = &semantics[c][p];
            match variant {
                0 => plain,
                1 if c == s => predicted.as_ref().unwrap_or(plain),
                _ => given.as_ref().unwrap_or(plain),
            }
        };
        let suffix = match variant {
            0 => "unlabelled edges",
            1 => "labelled edges, query labels by the pixel classifier",
            _ => "labelled edges, query label maps given (an upper bound for the classifier)",
        };
        let coarse_score = |q: usize, place: usize| -> f32 {
            (0..s)
                .map(|c| cosine(&pick(s, q).aggregate, &pick(c, place).aggregate))
                .fold(f32::NEG_INFINITY, f32::max)
        };
        let fine_score = |q: usize, place: usize| -> f32 {
            (0..s)
                .map(|c| edge_similarity(&pick(s, q).edges, &pick(c, place).edges))
                .fold(f32::NEG_INFINITY, f32::max)
        };
        let coarse_ranking = |q: usize| -> Vec<PlaceScore> {
            let mut ranked: Vec<PlaceScore> = (0..input.places)
                .map(|p| {
                    let score = coarse_score(q, p);
                    PlaceScore {
                        place: p as u64,
                        score,
                        cosine: score,
                        template: 0,
                    }
                })
                .collect();
            ranked.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.place.cmp(&b.place)));
            ranked
        };
        let mut plans: Vec<(String, Ranking<'_>)> = vec![(
            format!("hierarchical coarse only, {suffix}"),
            Box::new(coarse_ranking),
        )];
        if fine_all_places {
            plans.push((
                format!("hierarchical fine only, {suffix}"),
                Box::new(move |q| {
                    let all: Vec<PlaceScore> = (0..input.places)
                        .map(|p| PlaceScore {
                            place: p as u64,
                            score: 0.0,
                            cosine: 0.0,
                            template: 0,
                        })
                        .collect();
                    rerank(&all, all.len(), |c| Some(fine_score(q, c.place as usize)))
                }),
            ));
        }
        for n in [10usize, 15] {
            plans.push((
                format!("hierarchical n={n}, {suffix}"),
                Box::new(move |q| {
                    rerank(&coarse_ranking(q), n, |c| {
                        Some(fine_score(q, c.place as usize))
                    })
                }),
            ));
        }
        let fs = first_stage;
        plans.push((
            format!("all templates + fine n=10, {suffix}"),
            Box::new(move |q| rerank(&fs[q], 10, |c| Some(fine_score(q, c.place as usize)))),
        ));
        for (name, plan) in plans {
            let results: Vec<(QueryOutcome, f64)> = (0..queries.len())
                .into_par_iter()
                .map(|truth| {
                    let t = Instant::now();
                    let ranked = plan(truth);
                    let micros = t.elapsed().as_secs_f64() * 1e6;
                    (QueryOutcome::of_ranking(truth, &ranked), micros)
                })
                .collect();
            let (outcomes, micros): (Vec<QueryOutcome>, Vec<f64>) = results.into_iter().unzip();
            let total = input.places * s;
            rows.push(MethodResult {
                name,
                family: "hierarchical".into(),
                gamma: None,
                reference: None,
                templates_kept: total,
                templates_total: total,
                kept_percent: 100.0,
                bytes: 0,
                train_total_s: extract_s,
                train_per_place_ms: 1e3 * extract_s / input.places as f64,
                latency: LatencyStats::from_micros(&micros),
                latency_measures:
                    "matching only, from precomputed scene features (edges and H; their \
                                   extraction is train_total_s), queries two at a time"
                        .into(),
                metrics: evaluate(&outcomes, input.tolerance),
            });
        }
    }
    Ok((rows, notes))
}

/// A way of ranking every place for query `q` (by index).
type Ranking<'a> = Box<dyn Fn(usize) -> Vec<PlaceScore> + Sync + 'a>;

/// Above this many places the fine-only rows (every query edge against every scene) are skipped.
pub const FINE_ONLY_MAX_PLACES: usize = 1000;
