//! Spatial re-ranking of the shortlist: what the geometric verification of the first places'
//! best templates ([`crate::geometry::verify`]) does to the ranking and the decision.
//!
//! - `rerank`: places whose template verified come first, most inliers first; the others follow
//!   in their first-stage order. A verified best place is accepted: a planar model supported by
//!   many inliers is independent evidence, which the appearance score's threshold and margin do
//!   not see. With nothing verified the first stage's answer stands.
//! - `accept-only-verified`: the same order, but only a verified best place is accepted; anything
//!   else is unknown (`not_verified`). This trades recall for precision.
//!
//! The inlier count is what orders the verified places (as hloc does): it grows with the
//! overlap of the two views, and unlike a mean error it does not reward a model fitted on a
//! handful of pairs.

use serde::{Deserialize, Serialize};

use super::answer::{heuristic_confidence, Answer};
use super::policy::{Decision, MatchPolicy, PlaceScore, UnknownReason};
use crate::geometry::{ModelKind, PlanarModel};

/// What geometric verification does to an answer.
#[derive(
    Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash, Default, utoipa::ToSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum VerifyMode {
    /// No verification (default): no local features are extracted at training either.
    #[default]
    Off,
    /// Verified places first, and a verified best place is accepted.
    Rerank,
    /// As `rerank`, but an unverified best place is answered unknown.
    AcceptOnlyVerified,
}

impl VerifyMode {
    pub fn as_str(self) -> &'static str {
        match self {
            VerifyMode::Off => "off",
            VerifyMode::Rerank => "rerank",
            VerifyMode::AcceptOnlyVerified => "accept-only-verified",
        }
    }
}

/// Places verified by default, and at most.
pub const DEFAULT_VERIFY_TOP_N: usize = 5;
pub const MAX_VERIFY_TOP_N: usize = 20;

/// The verification of one shortlisted place's best template.
#[derive(Clone, Debug, PartialEq)]
pub struct PlaceCheck {
    pub place: u64,
    /// The template (scene) that was verified and its frame.
    pub template: u64,
    pub frame: u32,
    pub outcome: CheckOutcome,
}

/// How one template's verification went.
#[derive(Clone, Debug, PartialEq)]
pub enum CheckOutcome {
    /// A planar model with at least the required inliers.
    Verified {
        model: PlanarModel,
        inliers: usize,
        mean_error_px: f64,
    },
    /// Features on both sides, but no model had enough support.
    Rejected,
    /// The template has no stored features (no raw frame kept, a frame too small or featureless,
    /// or not extracted yet).
    NoFeatures,
}

impl PlaceCheck {
    pub fn inliers(&self) -> Option<usize> {
        match self.outcome {
            CheckOutcome::Verified { inliers, .. } => Some(inliers),
            _ => None,
        }
    }

    pub fn model_kind(&self) -> Option<ModelKind> {
        match &self.outcome {
            CheckOutcome::Verified { model, .. } => Some(model.kind),
            _ => None,
        }
    }
}

/// The first-stage ranking re-ordered by `checks`: verified places (most inliers first; ties
/// keep their first-stage order) ahead of the rest, which keep theirs.
pub fn reorder(ranked: &[PlaceScore], checks: &[PlaceCheck]) -> Vec<PlaceScore> {
    let inliers_of = |place: u64| {
        checks
            .iter()
            .find(|c| c.place == place)
            .and_then(PlaceCheck::inliers)
    };
    let mut keyed: Vec<(usize, Option<usize>, PlaceScore)> = ranked
        .iter()
        .enumerate()
        .map(|(rank, s)| (rank, inliers_of(s.place), *s))
        .collect();
    // Verified before unverified; among verified, more inliers first; then first-stage rank.
    keyed.sort_by(|a, b| {
        b.1.is_some()
            .cmp(&a.1.is_some())
            .then(b.1.unwrap_or(0).cmp(&a.1.unwrap_or(0)))
            .then(a.0.cmp(&b.0))
    });
    keyed.into_iter().map(|(_, _, s)| s).collect()
}

/// Applies `mode` to a first-stage `answer` with the verifications `checks` of its first places.
/// Returns the best place's check, if it had one.
pub fn apply<'a>(
    answer: &mut Answer,
    checks: &'a [PlaceCheck],
    mode: VerifyMode,
    threshold: &MatchPolicy,
) -> Option<&'a PlaceCheck> {
    if mode == VerifyMode::Off {
        return None;
    }
    let previous_best = answer.best.map(|b| b.place);
    answer.ranked = reorder(&answer.ranked, checks);
    let best = answer.ranked.first().copied();
    let check = best.and_then(|b| checks.iter().find(|c| c.place == b.place));
    let verified = check.is_some_and(|c| c.inliers().is_some());
    if best.map(|b| b.place) != previous_best {
        // A new best place: its lead and confidence are read on the new order, uncalibrated
        // (the map's calibration was fitted on the first stage's order).
        answer.best = best;
        let lead = match (best, answer.ranked.get(1)) {
            (Some(b), Some(r)) => Some(b.score - r.score),
            _ => None,
        };
        answer.margin = lead.or(best.map(|b| b.score)).unwrap_or(0.0);
        answer.confidence = best
            .map(|b| heuristic_confidence(b.cosine, lead, threshold))
            .unwrap_or(0.0);
        answer.calibrated = false;
    }
    if best.is_none() {
        return check;
    }
    answer.decision = match (mode, verified) {
        (_, true) => Decision::Accepted,
        (VerifyMode::AcceptOnlyVerified, false) => Decision::Unknown {
            reason: UnknownReason::NotVerified,
        },
        // Nothing verified moves the best place only if it was not verified either; the first
        // stage's decision stands.
        _ => answer.decision,
    };
    check
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recognize::answer::RerankRun;
    use crate::recognize::Scan;

    fn score(place: u64, score: f32) -> PlaceScore {
        PlaceScore {
            place,
            score,
            cosine: score,
            template: place * 10,
        }
    }

    fn verified(place: u64, inliers: usize) -> PlaceCheck {
        PlaceCheck {
            place,
            template: place * 10,
            frame: 0,
            outcome: CheckOutcome::Verified {
                model: PlanarModel {
                    kind: ModelKind::Homography,
                    matrix: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                },
                inliers,
                mean_error_px: 1.0,
            },
        }
    }

    fn rejected(place: u64) -> PlaceCheck {
        PlaceCheck {
            place,
            template: place * 10,
            frame: 0,
            outcome: CheckOutcome::Rejected,
        }
    }

    fn answer(ranked: Vec<PlaceScore>, decision: Decision) -> Answer {
        Answer {
            decision,
            best: ranked.first().copied(),
            margin: ranked[0].score - ranked.get(1).map_or(0.0, |r| r.score),
            ranked,
            scan: Scan::Exact,
            confidence: 0.9,
            calibrated: true,
            rerank: RerankRun::default(),
        }
    }

    const POLICY: MatchPolicy = MatchPolicy {
        threshold: 0.3,
        margin: 0.01,
    };

    fn places(ranked: &[PlaceScore]) -> Vec<u64> {
        ranked.iter().map(|s| s.place).collect()
    }

    #[test]
    fn verified_places_move_ahead_by_inliers_and_the_rest_keep_their_order() {
        let ranked = vec![score(1, 0.9), score(2, 0.8), score(3, 0.7), score(4, 0.6)];
        let checks = [rejected(1), verified(3, 20), verified(4, 40)];
        assert_eq!(places(&reorder(&ranked, &checks)), [4, 3, 1, 2]);
        // Equal inliers keep the first-stage order.
        let checks = [verified(2, 30), verified(3, 30)];
        assert_eq!(places(&reorder(&ranked, &checks)), [2, 3, 1, 4]);
        // Nothing verified changes nothing.
        assert_eq!(places(&reorder(&ranked, &[rejected(1)])), [1, 2, 3, 4]);
    }

    #[test]
    fn rerank_accepts_a_verified_best_place_the_first_stage_left_unknown() {
        let below = Decision::Unknown {
            reason: UnknownReason::BelowMargin,
        };
        let mut a = answer(vec![score(1, 0.50), score(2, 0.49)], below);
        let checks = [rejected(1), verified(2, 25)];
        let check = apply(&mut a, &checks, VerifyMode::Rerank, &POLICY);
        assert_eq!(check.and_then(PlaceCheck::inliers), Some(25));
        assert_eq!(a.decision, Decision::Accepted);
        assert_eq!(a.best.map(|b| b.place), Some(2));
        assert!(
            !a.calibrated,
            "a new best place has no calibrated confidence"
        );
        assert!(a.margin < 0.0, "the new best scored below the runner-up");
    }

    #[test]
    fn rerank_without_a_verified_place_keeps_the_first_stage_answer() {
        let below = Decision::Unknown {
            reason: UnknownReason::BelowThreshold,
        };
        let mut a = answer(vec![score(1, 0.2), score(2, 0.1)], below);
        let before = a.clone();
        apply(
            &mut a,
            &[rejected(1), rejected(2)],
            VerifyMode::Rerank,
            &POLICY,
        );
        assert_eq!(a, before);
    }

    #[test]
    fn accept_only_verified_refuses_an_unverified_best_place() {
        let mut a = answer(vec![score(1, 0.9), score(2, 0.2)], Decision::Accepted);
        apply(
            &mut a,
            &[rejected(1)],
            VerifyMode::AcceptOnlyVerified,
            &POLICY,
        );
        assert_eq!(
            a.decision,
            Decision::Unknown {
                reason: UnknownReason::NotVerified
            }
        );
        assert!(a.calibrated, "the best place did not change");
        let mut a = answer(vec![score(1, 0.9), score(2, 0.2)], Decision::Accepted);
        apply(
            &mut a,
            &[verified(1, 12)],
            VerifyMode::AcceptOnlyVerified,
            &POLICY,
        );
        assert_eq!(a.decision, Decision::Accepted);
    }

    #[test]
    fn off_changes_nothing() {
        let mut a = answer(vec![score(1, 0.4), score(2, 0.8)], Decision::Accepted);
        let before = a.clone();
        assert!(apply(&mut a, &[verified(2, 99)], VerifyMode::Off, &POLICY).is_none());
        assert_eq!(a, before);
    }
}
