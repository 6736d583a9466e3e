//! The second stage: re-score a shortlist of places with something richer than the first
//! stage's max cosine. One architecture, several re-rankers: the first stage (exact or compact
//! scan) ranks every place; [`rerank`] asks a re-ranker for a new score of each of the top
//! `shortlist` places and orders them by it. A place the re-ranker has no model for keeps its
//! first-stage score. Places below the shortlist are not re-scored and follow it in their
//! first-stage order, so the answer's alternatives stay complete.
//!
//! Re-rankers: [`halge`] (a per-place projection learned from a graph of the place's templates
//! and landmark crops; the query is projected from its cosines with the place's templates, the
//! first stage's own numbers) and [`hierarchical`] (semantic edges matched within their class).
//! [`RerankModels`] is what a service index carries of them.

pub mod halge;
pub mod hierarchical;

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use super::PlaceScore;
use crate::features::pixel_classifier::PixelClassifier;

pub use halge::{
    embed_in_slot, landmark_nodes, Crop, HalgeConfig, HalgeFitError, HalgePlace, HalgeSpan,
    LandmarkNode, DEFAULT_SPATIAL_ALPHA,
};
pub use hierarchical::HierarchicalPlace;

/// Which second stage re-scores the first stage's shortlist.
#[derive(
    Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash, Default, utoipa::ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum RerankMode {
    /// The first stage's ranking as it is.
    #[default]
    None,
    /// HALGE projections (plus the first-stage score).
    Halge,
    /// Semantic edges (the hierarchical method's fine stage).
    Hierarchical,
}

impl RerankMode {
    pub fn as_str(self) -> &'static str {
        match self {
            RerankMode::None => "none",
            RerankMode::Halge => "halge",
            RerankMode::Hierarchical => "hierarchical",
        }
    }
}

/// Places of the first stage a re-ranker re-scores, by default and at most.
pub const DEFAULT_RERANK_SHORTLIST: usize = 10;
pub const MAX_RERANK_SHORTLIST: usize = 50;

/// The service's HALGE score of a place: the projection's cosine plus the first stage's score.
/// On every synthetic protocol the sum ranked better than the projection alone (docs/eval,
/// "HALGE"): the first stage keeps what the projection discards.
pub fn halge_rescore(
    model: &HalgePlace,
    template_cosines: &[f32],
    query_mean_dot: f32,
    first_stage: f32,
) -> f32 {
    model.score(template_cosines, query_mean_dot, &[]) + first_stage
}

/// A place's HALGE model and the templates (index ids, in index order) it was fitted on: a model
/// of other templates (the place retrained or re-selected since) is not used.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FittedHalge {
    pub templates: Vec<u64>,
    pub model: HalgePlace,
}

/// The HALGE models of a map and the mean they were centred on.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct HalgeModels {
    /// The map mean (index row length), which queries are centred on too.
    pub mean: Vec<f32>,
    pub places: HashMap<u64, FittedHalge>,
}

/// The hierarchical models of a map: edges per place and the pixel classifier of queries.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct HierarchicalModels {
    pub classifier: Option<PixelClassifier>,
    /// Class ids whose borders are edges (the map's static classes).
    pub static_ids: Vec<u8>,
    pub places: HashMap<u64, HierarchicalPlace>,
}

/// The second-stage models an index carries.
#[derive(Clone, Debug, PartialEq)]
pub enum RerankModels {
    Halge(HalgeModels),
    Hierarchical(HierarchicalModels),
}

impl RerankModels {
    pub fn mode(&self) -> RerankMode {
        match self {
            RerankModels::Halge(_) => RerankMode::Halge,
            RerankModels::Hierarchical(_) => RerankMode::Hierarchical,
        }
    }

    /// Places with a model.
    pub fn places(&self) -> usize {
        match self {
            RerankModels::Halge(m) => m.places.len(),
            RerankModels::Hierarchical(m) => m.places.len(),
        }
    }

    /// Bytes the models hold in memory: per place, the model's numbers and its template ids;
    /// per map, the mean (HALGE) or the classifier's weights (hierarchical).
    pub fn bytes(&self) -> usize {
        match self {
            RerankModels::Halge(m) => {
                4 * m.mean.len()
                    + m.places
                        .values()
                        .map(|p| p.model.bytes() + 8 * p.templates.len())
                        .sum::<usize>()
            }
            RerankModels::Hierarchical(m) => {
                m.classifier.as_ref().map_or(0, PixelClassifier::bytes)
                    + m.places
                        .values()
                        .map(HierarchicalPlace::bytes)
                        .sum::<usize>()
            }
        }
    }
}

/// Re-scores the first `shortlist` places of `ranked` (sorted by first-stage score, best first)
/// with `rescore` and returns every place, the re-scored ones first in their new order (ties
/// keep the first-stage order), then the rest unchanged. `rescore` returns `None` for a place it
/// has no model for, which keeps its first-stage score. The returned `score` is the new score;
/// `cosine` and `template` stay the first stage's.
pub fn rerank(
    ranked: &[PlaceScore],
    shortlist: usize,
    mut rescore: impl FnMut(&PlaceScore) -> Option<f32>,
) -> Vec<PlaceScore> {
    let cut = shortlist.min(ranked.len());
    let mut head: Vec<(usize, PlaceScore)> = ranked[..cut]
        .iter()
        .enumerate()
        .map(|(order, place)| {
            let score = rescore(place).unwrap_or(place.score);
            (order, PlaceScore { score, ..*place })
        })
        .collect();
    head.sort_by(|a, b| b.1.score.total_cmp(&a.1.score).then(a.0.cmp(&b.0)));
    head.into_iter()
        .map(|(_, place)| place)
        .chain(ranked[cut..].iter().copied())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn place(place: u64, score: f32) -> PlaceScore {
        PlaceScore {
            place,
            score,
            cosine: score,
            template: place * 10,
        }
    }

    #[test]
    fn only_the_shortlist_is_reordered() {
        let ranked = [place(1, 0.9), place(2, 0.8), place(3, 0.7), place(4, 0.6)];
        let out = rerank(&ranked, 3, |p| Some(p.place as f32));
        let order: Vec<u64> = out.iter().map(|p| p.place).collect();
        assert_eq!(order, [3, 2, 1, 4]);
        assert_eq!(out[0].score, 3.0);
        assert_eq!(out[0].cosine, 0.7);
        assert_eq!(out[3].score, 0.6);
    }

    fn unit(v: Vec<f32>) -> Vec<f32> {
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / n).collect()
    }

    /// Three places of two templates each in 6 dimensions; place 2's templates lie near the query.
    fn index_and_query() -> (crate::recognize::TemplateIndex, Vec<f32>) {
        use crate::recognize::{IndexBuilder, TemplateMeta};
        let mut builder = IndexBuilder::new(6);
        for place in 0..3u64 {
            for t in 0..2u64 {
                let mut v = vec![0.2f32; 6];
                v[place as usize * 2 + t as usize] = 1.0;
                let meta = TemplateMeta {
                    place,
                    template: place * 10 + t,
                };
                assert!(builder.add(meta, &unit(v)).is_ok());
            }
        }
        (builder.build(), unit(vec![0.2, 0.2, 0.2, 0.2, 0.9, 0.8]))
    }

    fn policy(mode: RerankMode) -> crate::recognize::AnswerPolicy {
        crate::recognize::AnswerPolicy {
            threshold: crate::recognize::MatchPolicy {
                threshold: 0.0,
                margin: 0.0,
            },
            acceptance: crate::recognize::Acceptance::Threshold,
            target_precision: 0.95,
            rerank: mode,
            rerank_shortlist: 3,
        }
    }

    /// The service's answer to one frame descriptor with `mode` set.
    fn answer(
        index: &crate::recognize::TemplateIndex,
        query: &[f32],
        mode: RerankMode,
    ) -> crate::recognize::Answer {
        crate::recognize::answer_burst(index, &[query.to_vec()], None, 6, 1, 3, &policy(mode))
            .expect("answer")
    }

    #[test]
    fn the_service_answer_runs_the_set_mode_and_skips_stale_or_missing_models() {
        use std::sync::Arc;
        let (index, query) = index_and_query();
        let first = answer(&index, &query, RerankMode::Halge);
        assert_eq!(
            first.rerank.mode,
            RerankMode::None,
            "no models: first stage only"
        );
        assert_eq!(first.best.map(|b| b.place), Some(2));

        // A hierarchical model that prefers place 0, which the query's (absent) frame cannot
        // reach: without a frame the stage does not run; with models of another mode neither.
        let edges = |class| {
            vec![crate::features::semantic_edges::SemanticEdge {
                class,
                descriptor: vec![1.0],
            }]
        };
        let hier = HierarchicalModels {
            classifier: None,
            static_ids: Vec::new(),
            places: (0..3u64)
                .map(|p| {
                    let model = HierarchicalPlace {
                        templates: vec![hierarchical::TemplateEdges {
                            template: p * 10,
                            edges: edges(if p == 0 { 0 } else { 1 }),
                        }],
                    };
                    (p, model)
                })
                .collect(),
        };
        let with_hier = index
            .clone()
            .with_rerank(Some(Arc::new(RerankModels::Hierarchical(hier))));
        let no_frame = answer(&with_hier, &query, RerankMode::Hierarchical);
        assert_eq!(no_frame.rerank.mode, RerankMode::None);
        let reads = |index, mode| crate::recognize::reads_query_frame(index, &policy(mode));
        assert!(reads(&with_hier, RerankMode::Hierarchical));
        assert!(
            !reads(&with_hier, RerankMode::Halge),
            "the set mode has no models"
        );
        assert!(!reads(&index, RerankMode::Hierarchical), "no models at all");
        let other_mode = answer(&with_hier, &query, RerankMode::Halge);
        assert_eq!(other_mode.rerank.mode, RerankMode::None);
        assert_eq!(other_mode.best, first.best);

        // HALGE models fitted on other template ids (the place re-selected since) are skipped.
        let rows: Vec<Vec<f32>> = (0..2)
            .map(|r| index.row(r).expect("row").to_vec())
            .collect();
        let refs: Vec<&[f32]> = rows.iter().map(Vec::as_slice).collect();
        let model = HalgePlace::fit(&refs, &[], &HalgeConfig::default(), None).expect("fit");
        let halge = HalgeModels {
            mean: vec![0.0; 6],
            places: [
                (
                    0u64,
                    FittedHalge {
                        // Place 0 keeps templates 0 and 1 now.
                        templates: vec![0, 5],
                        model: model.clone(),
                    },
                ),
                (
                    1u64,
                    FittedHalge {
                        templates: vec![10, 11],
                        model,
                    },
                ),
            ]
            .into_iter()
            .collect(),
        };
        // The two-stage scan's shortlist is re-ranked alike.
        let compact = index
            .clone()
            .with_compact(crate::recognize::CompactConfig {
                projection_dim: None,
                int8: true,
                shortlist: 3,
                ..crate::recognize::CompactConfig::default()
            })
            .expect("compact form")
            .with_rerank(Some(Arc::new(RerankModels::Halge(halge.clone()))));
        let two_stage = answer(&compact, &query, RerankMode::Halge);
        assert_eq!(two_stage.scan, crate::recognize::Scan::TwoStage);
        assert_eq!(two_stage.rerank.rescored, 1);
        let with_halge = index.with_rerank(Some(Arc::new(RerankModels::Halge(halge))));
        let reranked = answer(&with_halge, &query, RerankMode::Halge);
        assert_eq!(reranked.rerank.mode, RerankMode::Halge);
        assert_eq!(
            reranked.rerank.rescored, 1,
            "only place 1's templates match its model"
        );
        assert!(!reranked.calibrated);
        let rescored = reranked
            .ranked
            .iter()
            .find(|p| p.place == 1)
            .expect("place 1");
        let before = first.ranked.iter().find(|p| p.place == 1).expect("place 1");
        assert!(
            rescored.score > before.score,
            "HALGE adds its cosine to the first stage's"
        );
        assert_eq!(rescored.cosine, before.cosine);
    }

    #[test]
    fn a_place_without_a_model_keeps_its_score_and_ties_keep_the_first_order() {
        let ranked = [place(1, 0.9), place(2, 0.8), place(3, 0.7)];
        let out = rerank(&ranked, 10, |p| (p.place != 1).then_some(0.9));
        let order: Vec<u64> = out.iter().map(|p| p.place).collect();
        assert_eq!(order, [1, 2, 3]);
        assert!(rerank(&[], 5, |_| Some(1.0)).is_empty());
    }
}
