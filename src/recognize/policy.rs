//! Acceptance policy: when the best place is an answer and when it is "unknown".

use serde::{Deserialize, Serialize};

/// When a best place counts as recognised.
///
/// The best place is accepted iff
/// `best.score >= threshold` **and** `best.score - runner_up.score >= margin`, where the runner-up
/// is the second-best *place* (a second template of the same place is not a competitor).
/// With a single place in the index there is no runner-up, so only the threshold applies: a lone
/// place is not ambiguous with anything. `margin <= 0` disables the margin test (ties accepted).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
#[serde(default)]
pub struct MatchPolicy {
    /// Minimum cosine of the best place.
    pub threshold: f32,
    /// Minimum lead of the best place over the runner-up place (difference of cosines).
    pub margin: f32,
}

impl Default for MatchPolicy {
    /// `threshold = 0.5`, `margin = 0.01`: conservative placeholders until `eval` calibrates them
    /// on real descriptors (cosines of unrelated non-negative descriptors such as HOG sit well
    /// above zero, so a threshold of 0 would accept almost anything).
    fn default() -> Self {
        MatchPolicy {
            threshold: 0.5,
            margin: 0.01,
        }
    }
}

/// One place's score: the max over its templates, and which template attained it.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct PlaceScore {
    pub place: u64,
    /// The ranking score: the cosine, or with the hub correction `cos - (r_t + r_q) / 2`.
    pub score: f32,
    /// Cosine of the best template (equal to `score` without the hub correction).
    pub cosine: f32,
    /// Caller's id of the best-matching template of this place.
    pub template: u64,
}

/// Why a query was not matched to a place.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[serde(rename_all = "snake_case")]
pub enum UnknownReason {
    /// The best place scored below `MatchPolicy::threshold`.
    BelowThreshold,
    /// The best place did not lead the runner-up place by `MatchPolicy::margin`.
    BelowMargin,
    /// The index holds no templates.
    EmptyIndex,
    /// The calibrated confidence is below what the target precision needs.
    BelowConfidence,
    /// `verify = accept-only-verified` and the best place's template did not verify.
    NotVerified,
    /// A geo filter let no indexed place through.
    NoPlaceNearby,
}

/// Outcome of a query.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(tag = "decision", rename_all = "snake_case")]
pub enum Decision {
    Accepted,
    Unknown { reason: UnknownReason },
}

/// Result of a query.
///
/// `best` is the top-scoring place whatever the decision (so a client can show "closest: X"),
/// and is `None` only for an empty index; use [`Recognition::accepted`] for the answer.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Recognition {
    pub decision: Decision,
    pub best: Option<PlaceScore>,
    /// Top `top_k` places by score, descending (ties: smaller place id first).
    pub ranked: Vec<PlaceScore>,
}

impl Recognition {
    /// The recognised place, or `None` if the decision is unknown.
    pub fn accepted(&self) -> Option<&PlaceScore> {
        match self.decision {
            Decision::Accepted => self.best.as_ref(),
            Decision::Unknown { .. } => None,
        }
    }

    pub(crate) fn empty_index() -> Self {
        Recognition {
            decision: Decision::Unknown {
                reason: UnknownReason::EmptyIndex,
            },
            best: None,
            ranked: Vec::new(),
        }
    }
}

impl MatchPolicy {
    /// Decides on the best and runner-up place scores (`runner_up = None`: single place).
    pub fn decide(&self, best: Option<f32>, runner_up: Option<f32>) -> Decision {
        self.decide_scores(best.map(|b| (b, b)), runner_up)
    }

    /// [`MatchPolicy::decide`] where the threshold applies to the best template's cosine and the
    /// margin to the ranking scores (`best = (cosine, score)`), which differ under the hub
    /// correction: the threshold keeps its meaning as a cosine.
    pub fn decide_scores(&self, best: Option<(f32, f32)>, runner_up: Option<f32>) -> Decision {
        let Some((cosine, best)) = best else {
            return Decision::Unknown {
                reason: UnknownReason::EmptyIndex,
            };
        };
        // Phrased as "passes" so that a NaN policy value rejects rather than accepts.
        let passes_threshold = cosine >= self.threshold;
        if !passes_threshold {
            return Decision::Unknown {
                reason: UnknownReason::BelowThreshold,
            };
        }
        if let Some(second) = runner_up {
            let passes_margin = best - second >= self.margin;
            if !passes_margin {
                return Decision::Unknown {
                    reason: UnknownReason::BelowMargin,
                };
            }
        }
        Decision::Accepted
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const fn unknown(reason: UnknownReason) -> Decision {
        Decision::Unknown { reason }
    }

    #[test]
    fn threshold_and_margin_boundaries() {
        let p = MatchPolicy {
            threshold: 0.5,
            margin: 0.125,
        };
        assert_eq!(p.decide(Some(0.5), Some(0.375)), Decision::Accepted);
        assert_eq!(
            p.decide(Some(0.49), Some(0.0)),
            unknown(UnknownReason::BelowThreshold)
        );
        assert_eq!(
            p.decide(Some(0.5), Some(0.4)),
            unknown(UnknownReason::BelowMargin)
        );
        assert_eq!(p.decide(Some(0.5), None), Decision::Accepted);
        assert_eq!(p.decide(None, None), unknown(UnknownReason::EmptyIndex));
    }

    #[test]
    fn threshold_is_checked_before_margin() {
        let p = MatchPolicy {
            threshold: 0.9,
            margin: 0.5,
        };
        assert_eq!(
            p.decide(Some(0.8), Some(0.79)),
            unknown(UnknownReason::BelowThreshold)
        );
    }

    #[test]
    fn nan_policy_rejects() {
        let p = MatchPolicy {
            threshold: f32::NAN,
            margin: 0.0,
        };
        assert_eq!(
            p.decide(Some(1.0), None),
            unknown(UnknownReason::BelowThreshold)
        );
    }

    #[test]
    fn recognition_serialises_with_reason() {
        let r = Recognition {
            decision: unknown(UnknownReason::BelowMargin),
            best: None,
            ranked: vec![],
        };
        let json = serde_json::to_string(&r).unwrap_or_default();
        assert!(json.contains("\"decision\":\"unknown\""), "{json}");
        assert!(json.contains("\"reason\":\"below_margin\""), "{json}");
        assert!(r.accepted().is_none());
    }
}
