//! The second stage: re-score a shortlist of places with something richer than the first
//! stage's max cosine. One architecture, several re-rankers: the first stage (exact or compact
//! scan) ranks every place; [`rerank`] asks a re-ranker for a new score of each of the top
//! `shortlist` places and orders them by it. A place the re-ranker has no model for keeps its
//! first-stage score. Places below the shortlist are not re-scored and follow it in their
//! first-stage order, so the answer's alternatives stay complete.
//!
//! Re-rankers: [`halge`] (a per-place projection learned from a graph of the place's templates
//! and landmark crops; the query is projected from its cosines with the place's templates, the
//! first stage's own numbers).

pub mod halge;

use super::PlaceScore;

pub use halge::{
    HalgeConfig, HalgeFitError, HalgePlace, HalgeSpan, LandmarkNode, DEFAULT_SPATIAL_ALPHA,
};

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

    #[test]
    fn a_place_without_a_model_keeps_its_score_and_ties_keep_the_first_order() {
        let ranked = [place(1, 0.9), place(2, 0.8), place(3, 0.7)];
        let out = rerank(&ranked, 10, |p| (p.place != 1).then_some(0.9));
        let order: Vec<u64> = out.iter().map(|p| p.place).collect();
        assert_eq!(order, [1, 2, 3]);
        assert!(rerank(&[], 5, |_| Some(1.0)).is_empty());
    }
}
