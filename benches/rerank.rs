//! Second-stage cost per query, one core: the service's `answer_burst` on a 50-place map with a
//! 50-place re-rank shortlist, with and without each re-ranker, in the same run.
//!
//! Run: `cargo bench --bench rerank -- --warm-up-time 1 --measurement-time 3`
//!
//! The map: 50 synthetic places x 4 conditions (160x120 frames, HOG 3780 values, the service's
//! default descriptor), one template per scene. Each place's HALGE model is fitted over its 4
//! templates and 6 proposed-cell crops per template (the service's fit); its hierarchical model
//! holds the edges of each template by its label map. The pixel classifier is trained on those
//! label maps. The query is one 640x480 frame of an unseen condition: `first_stage_only` answers
//! it by the exact scan alone; `with_halge` adds HALGE on all 50 places; `with_hierarchical`
//! adds the pixel classifier on the query frame, its edges and their matching against all 50
//! places. The difference to `first_stage_only` is the second stage's cost. Fitting is not timed.

use std::collections::HashMap;
use std::hint::black_box;
use std::sync::Arc;

use criterion::{criterion_group, criterion_main, Criterion};
use placerec::eval::synthetic::{render_annotated, standard_conditions, SynthConfig};
use placerec::features::pixel_classifier::{PixelClassifier, PixelClassifierConfig};
use placerec::features::{self, describe_frame, DescriptorConfig, Frame};
use placerec::recognize::rerank::hierarchical::{template_edges, working_frame, TemplateEdges};
use placerec::recognize::rerank::{
    embed_in_slot, FittedHalge, HalgeConfig, HalgeModels, HalgePlace, HierarchicalModels,
    HierarchicalPlace, LandmarkNode, RerankMode, RerankModels,
};
use placerec::recognize::{
    answer_burst, Acceptance, AnswerPolicy, IndexBuilder, MatchPolicy, TemplateIndex, TemplateMeta,
};

const PLACES: u64 = 50;
const SHORTLIST: usize = 50;
const CROPS: usize = 6;
/// The default static classes of `labels.classes` (road, building, vegetation, pole, sign).
const STATIC_IDS: [u8; 5] = [1, 2, 3, 4, 5];

struct Map {
    index: TemplateIndex,
    halge: RerankModels,
    hierarchical: RerankModels,
    query: Vec<f32>,
    query_frame: Frame,
}

fn build_map() -> Map {
    let conditions = standard_conditions();
    let (train, held_out) = conditions.split_at(4);
    let cfg = SynthConfig::default();
    let descriptor = DescriptorConfig::default();
    let mut builder = IndexBuilder::new(descriptor.frame_len());
    // Per place: (template rows, frames, label maps).
    let mut scenes: Vec<Vec<(Vec<f32>, Frame, image::GrayImage)>> = Vec::new();
    for place in 0..PLACES {
        let mut of_place = Vec::new();
        for (c, condition) in train.iter().enumerate() {
            let annotated = render_annotated(place, condition, 0, &cfg);
            let frame = Frame::from_rgb8(&annotated.image);
            let row = describe_frame(&frame, &descriptor);
            let meta = TemplateMeta {
                place,
                template: place * 10 + c as u64,
            };
            builder.add(meta, &row).expect("a described frame");
            of_place.push((row, frame, annotated.labels));
        }
        scenes.push(of_place);
    }
    let index = builder.build();
    let mean = index.mean_row();

    let pairs: Vec<(Frame, image::GrayImage)> = scenes
        .iter()
        .flatten()
        .map(|(_, frame, labels)| {
            let (small, map) = working_frame(frame, Some(labels));
            (small.into_owned(), map.expect("labels").into_owned())
        })
        .collect();
    let refs: Vec<(&Frame, &image::GrayImage)> = pairs.iter().map(|(f, l)| (f, l)).collect();
    let classifier = PixelClassifier::train(&refs, 8, &PixelClassifierConfig::default())
        .expect("the synthetic label maps train a classifier");

    let mut halge = HashMap::new();
    let mut hierarchical = HashMap::new();
    for (place, of_place) in scenes.iter().enumerate() {
        let place = place as u64;
        let mut crops = Vec::new();
        for (t, (_, frame, _)) in of_place.iter().enumerate() {
            for b in features::propose_textured_cells(frame, 4, 4, CROPS) {
                let crop = features::crop(frame, &b, 16);
                let region = features::crop_region(frame.width, frame.height, &b, 16)
                    .scaled(1.0 / frame.width as f32, 1.0 / frame.height as f32);
                crops.push((
                    t,
                    region,
                    embed_in_slot(&describe_frame(&crop, &descriptor), 0, 1),
                ));
            }
        }
        let nodes: Vec<LandmarkNode<'_>> = crops
            .iter()
            .map(|(t, bbox, d)| LandmarkNode {
                descriptor: d,
                template: *t,
                bbox: bbox.clone(),
            })
            .collect();
        let rows: Vec<&[f32]> = of_place.iter().map(|(r, _, _)| r.as_slice()).collect();
        let model = HalgePlace::fit(&rows, &nodes, &HalgeConfig::default(), Some(&mean))
            .expect("a place of 4 templates fits");
        let templates = index.templates_of(place).expect("indexed").to_vec();
        halge.insert(place, FittedHalge { templates, model });
        let edges = of_place
            .iter()
            .enumerate()
            .map(|(t, (_, frame, labels))| TemplateEdges {
                template: place * 10 + t as u64,
                edges: template_edges(frame, Some(labels), Some(&classifier), &STATIC_IDS),
            })
            .collect();
        hierarchical.insert(place, HierarchicalPlace { templates: edges });
    }
    let query_cfg = SynthConfig {
        width: 640,
        height: 480,
        ..SynthConfig::default()
    };
    let query_frame = Frame::from_rgb8(&render_annotated(7, &held_out[0], 0, &query_cfg).image);
    let query = describe_frame(&query_frame, &descriptor);
    Map {
        index,
        halge: RerankModels::Halge(HalgeModels {
            mean,
            places: halge,
        }),
        hierarchical: RerankModels::Hierarchical(HierarchicalModels {
            classifier: Some(classifier),
            static_ids: STATIC_IDS.to_vec(),
            places: hierarchical,
        }),
        query,
        query_frame,
    }
}

fn policy(rerank: RerankMode) -> AnswerPolicy {
    AnswerPolicy {
        threshold: MatchPolicy {
            threshold: 0.7,
            margin: 0.02,
        },
        acceptance: Acceptance::Threshold,
        target_precision: 0.95,
        rerank,
        rerank_shortlist: SHORTLIST,
    }
}

fn bench_rerank(c: &mut Criterion) {
    let map = build_map();
    let frame_len = map.index.dim();
    let queries = std::slice::from_ref(&map.query);
    let plain = map.index.clone();
    let with_halge = map.index.clone().with_rerank(Some(Arc::new(map.halge)));
    let with_hier = map
        .index
        .clone()
        .with_rerank(Some(Arc::new(map.hierarchical)));
    let run = |index: &TemplateIndex, mode: RerankMode| {
        let answer = answer_burst(
            index,
            queries,
            Some(&map.query_frame),
            frame_len,
            1,
            5,
            &policy(mode),
        )
        .expect("an answer");
        assert_eq!(answer.rerank.mode, mode);
        answer
    };
    let mut group = c.benchmark_group("rerank_shortlist_50");
    group.bench_function("first_stage_only", |b| {
        b.iter(|| black_box(run(&plain, RerankMode::None)))
    });
    group.bench_function("with_halge", |b| {
        b.iter(|| black_box(run(&with_halge, RerankMode::Halge)))
    });
    group.bench_function("with_hierarchical", |b| {
        b.iter(|| black_box(run(&with_hier, RerankMode::Hierarchical)))
    });
    group.finish();
}

criterion_group!(benches, bench_rerank);
criterion_main!(benches);
