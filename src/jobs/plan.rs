//! Which of a place's scenes one LORS solve sees, so that training a place costs a bounded amount.
//!
//! The solve is O(s^3) per Newton step, and near-duplicate scenes (a robot parked in one spot
//! uploading the same view again and again) make G ill-conditioned, so the number of steps grows
//! with s too. Measured without this policy (`cargo bench --bench train`, cosines about 1 - 3e-7,
//! HOG length 3780): 100 scenes took 422 steps (0.12 s), 500 took 619 steps (7.3 s); a scratch
//! run at d = 2048 needed 505 steps (36 s) for 800. Two rules bound it:
//!
//! 1. **Merge redundant scenes.** A scene whose cosine with an already chosen scene is at least
//!    [`ScenePolicy::merge_cosine`] is not solved; it is represented by that scene. Near-duplicates
//!    (a robot parked in one spot) are the scenes that make the solve ill-conditioned, and a
//!    condition that looks like one already kept adds nothing to recall: at the default 0.94,
//!    measured with `placerec eval` (docs/eval, "Redundant conditions"), the synthetic set's
//!    autumn, a near copy of its summer, merges and R@1 stays or rises on every protocol while
//!    about a quarter of the templates go; on Nordland no winter frame comes that close to its
//!    place's summer frame, so real seasons stay apart. LORS keeps the representative scenes of a
//!    place and drops the outliers; this rule drops the redundant ones and keeps the outliers,
//!    which are what an unseen condition tends to look like.
//! 2. **Cap the solve.** At most [`ScenePolicy::max_scenes`] scenes enter the solve. They are taken
//!    round-robin over the conditions (so every condition is represented before any has two),
//!    each condition's newest first (`captured_at`, then upload time): LORS exists to cover the
//!    conditions, and the newest scenes of a condition show what the place looks like now.
//!
//! Scenes left out are never templates. The model records them (merged ones with their
//! representative, the others as over the cap); a scene over the cap is not even read, so
//! reading, comparing, the Gram (O(d k^2)) and the solve (O(k^3) per step) all depend on
//! k <= `max_scenes`, not on s, except for the merge comparisons: at most s k of them, and one
//! between scenes that are not near-duplicates stops after its first few dozen terms.

use std::collections::BTreeMap;

/// How many, and which, of a place's scenes a solve sees.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScenePolicy {
    /// Most scenes per LORS solve (>= 1).
    pub max_scenes: usize,
    /// Cosine (in (0, 1]) at or above which a scene is merged into an already chosen one.
    pub merge_cosine: f64,
}

/// Default of [`ScenePolicy::max_scenes`]: far above the conditions a place is normally seen in,
/// and small enough that the worst case measured (near-duplicates that just escape merging) stays
/// within a few seconds per place (`cargo bench --bench train`).
pub const DEFAULT_MAX_SOLVE_SCENES: usize = 256;

/// Default of [`ScenePolicy::merge_cosine`] (see the module for what it merges and what not).
pub const DEFAULT_MERGE_COSINE: f64 = 0.94;

impl Default for ScenePolicy {
    fn default() -> Self {
        ScenePolicy {
            max_scenes: DEFAULT_MAX_SOLVE_SCENES,
            merge_cosine: DEFAULT_MERGE_COSINE,
        }
    }
}

impl ScenePolicy {
    /// Range checks shared by the settings file and the engine.
    pub fn check(&self) -> Result<(), String> {
        if self.max_scenes == 0 {
            return Err("lors.max_scenes must be at least 1".into());
        }
        if !(self.merge_cosine > 0.0 && self.merge_cosine <= 1.0) {
            return Err("lors.merge_cosine must be in (0, 1]".into());
        }
        Ok(())
    }
}

/// What decides a scene's place in the solve order.
#[derive(Clone, Copy, Debug)]
pub struct SceneKey<'a> {
    pub condition: &'a str,
    pub captured_at: Option<&'a str>,
    pub created_at_ms: i64,
    pub id: u64,
}

/// Scene indices in the order they are offered to the solve: round-robin over the conditions
/// (the condition with the newest scene first), each condition newest first.
///
/// `captured_at` is compared as text, which orders the RFC 3339 / ISO 8601 times robots send; a
/// scene without one sorts after those with one, by upload time.
pub fn priority_order(keys: &[SceneKey<'_>]) -> Vec<usize> {
    let newest_first = |a: &usize, b: &usize| {
        let (x, y) = (&keys[*a], &keys[*b]);
        y.captured_at
            .is_some()
            .cmp(&x.captured_at.is_some())
            .then_with(|| y.captured_at.cmp(&x.captured_at))
            .then_with(|| y.created_at_ms.cmp(&x.created_at_ms))
            .then_with(|| y.id.cmp(&x.id))
    };
    let mut by_condition: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for (i, key) in keys.iter().enumerate() {
        by_condition.entry(key.condition).or_default().push(i);
    }
    let mut lists: Vec<Vec<usize>> = by_condition.into_values().collect();
    for list in &mut lists {
        list.sort_by(newest_first);
    }
    // Stable: conditions whose newest scenes tie keep their name order.
    lists.sort_by(|a, b| newest_first(&a[0], &b[0]));
    let mut order = Vec::with_capacity(keys.len());
    for rank in 0.. {
        let before = order.len();
        order.extend(lists.iter().filter_map(|list| list.get(rank).copied()));
        if order.len() == before {
            break;
        }
    }
    order
}

/// A scene left out of the solve as a near-duplicate of a solved one.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Merged {
    pub scene: usize,
    pub into: usize,
}

/// The outcome of [`plan_scenes`]; indices are those of the scenes given to it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ScenePlan {
    /// Scenes in the solve with their features, ascending by index (so that a place under the
    /// cap with no near-duplicates is solved exactly as before the policy existed).
    pub solved: Vec<(usize, Vec<f32>)>,
    pub merged: Vec<Merged>,
    /// Scenes not read because the solve was full.
    pub over_cap: Vec<usize>,
}

/// Offers the scenes in `order` to the solve under `policy`; `feature(i)` loads scene i's
/// (unit-length) feature and is called only for scenes that are read.
pub fn plan_scenes<E>(
    order: &[usize],
    policy: &ScenePolicy,
    mut feature: impl FnMut(usize) -> Result<Vec<f32>, E>,
) -> Result<ScenePlan, E> {
    let cap = policy.max_scenes.max(1);
    // For unit vectors cos(a, b) >= c exactly when ||a - b||^2 <= 2 (1 - c); the distance form
    // sums positive terms (no cancellation near cos = 1, so f32 is accurate enough) and lets a
    // comparison stop as soon as its partial sum passes the bound, which for two scenes that are
    // not near-duplicates happens within the first chunk.
    let bound = 2.0 * (1.0 - policy.merge_cosine);
    let mut plan = ScenePlan::default();
    let mut units: Vec<Vec<f32>> = Vec::new();
    for (position, &scene) in order.iter().enumerate() {
        if plan.solved.len() >= cap {
            plan.over_cap.extend_from_slice(&order[position..]);
            break;
        }
        let x = feature(scene)?;
        let u = unit(&x);
        let mut best: Option<(f64, usize)> = None;
        for ((chosen, _), y) in plan.solved.iter().zip(&units) {
            let limit = best.map_or(bound, |(d, _)| d.min(bound));
            if let Some(d) = distance_within(&u, y, limit) {
                best = Some((d, *chosen));
            }
        }
        match best {
            Some((_, into)) => plan.merged.push(Merged { scene, into }),
            None => {
                plan.solved.push((scene, x));
                units.push(u);
            }
        }
    }
    plan.solved.sort_by_key(|(i, _)| *i);
    Ok(plan)
}

/// `x` scaled to unit length (features are unit already; this keeps the bound exact if not).
fn unit(x: &[f32]) -> Vec<f32> {
    let norm = x
        .iter()
        .map(|&v| f64::from(v) * f64::from(v))
        .sum::<f64>()
        .sqrt();
    if norm > 0.0 {
        x.iter().map(|&v| (f64::from(v) / norm) as f32).collect()
    } else {
        x.to_vec()
    }
}

/// Terms summed in f32 between checks of the bound (a multiple of the SIMD width).
const CHUNK: usize = 64;

/// ||a - b||^2 if it is at most `limit`, else `None` (found out after as few terms as possible).
fn distance_within(a: &[f32], b: &[f32], limit: f64) -> Option<f64> {
    if a.len() != b.len() {
        return None;
    }
    let mut total = 0.0f64;
    for (ca, cb) in a.chunks(CHUNK).zip(b.chunks(CHUNK)) {
        let part: f32 = ca.iter().zip(cb).map(|(&x, &y)| (x - y) * (x - y)).sum();
        total += f64::from(part);
        if total > limit {
            return None;
        }
    }
    Some(total)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key<'a>(condition: &'a str, captured_at: Option<&'a str>, id: u64) -> SceneKey<'a> {
        SceneKey {
            condition,
            captured_at,
            created_at_ms: id as i64,
            id,
        }
    }

    #[test]
    fn order_is_round_robin_over_conditions_newest_first() {
        let keys = [
            key("snow", Some("2026-01-03"), 0),
            key("snow", Some("2026-01-09"), 1),
            key("sun", None, 2),
            key("sun", Some("2025-07-01"), 3),
            key("snow", None, 4),
            key("dusk", Some("2025-10-10"), 5),
        ];
        // Newest condition first (snow's 01-09), then dusk, then sun; each newest first, scenes
        // without a capture time after the dated ones.
        assert_eq!(priority_order(&keys), vec![1, 5, 3, 0, 2, 4]);
        assert!(priority_order(&[]).is_empty());
    }

    fn unit(v: Vec<f32>) -> Vec<f32> {
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / n).collect()
    }

    #[test]
    fn near_duplicates_merge_into_the_first_offered_and_the_cap_stops_reading() {
        let base = unit(vec![1.0, 2.0, 3.0, 4.0]);
        let close = unit(vec![1.0, 2.0, 3.0, 4.0001]);
        let other = unit(vec![4.0, -1.0, 0.5, 0.0]);
        let third = unit(vec![0.0, 1.0, -3.0, 1.0]);
        let features = [close.clone(), other, base, third];
        let policy = ScenePolicy {
            max_scenes: 2,
            merge_cosine: 0.99999,
        };
        let mut read = Vec::new();
        let plan = plan_scenes::<()>(&[2, 0, 1, 3], &policy, |i| {
            read.push(i);
            Ok(features[i].clone())
        })
        .unwrap_or_default();
        let solved: Vec<usize> = plan.solved.iter().map(|(i, _)| *i).collect();
        assert_eq!(
            solved,
            vec![1, 2],
            "ascending, the duplicate's first offer kept"
        );
        assert_eq!(plan.merged, vec![Merged { scene: 0, into: 2 }]);
        assert_eq!(plan.over_cap, vec![3]);
        assert_eq!(read, vec![2, 0, 1], "a scene over the cap is not read");
        // merge_cosine 1 keeps distinct-but-close scenes apart.
        let strict = ScenePolicy {
            max_scenes: 10,
            merge_cosine: 1.0,
        };
        let plan =
            plan_scenes::<()>(&[0, 2], &strict, |i| Ok(features[i].clone())).unwrap_or_default();
        assert_eq!(plan.solved.len(), 2);
    }

    #[test]
    fn the_early_exit_distance_is_exact_below_its_limit() {
        let a: Vec<f32> = (0..300).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = a.iter().map(|v| v + 1e-3).collect();
        let full: f64 = a
            .iter()
            .zip(&b)
            .map(|(x, y)| f64::from(x - y) * f64::from(x - y))
            .sum();
        let within = distance_within(&a, &b, 1.0).unwrap_or(f64::NAN);
        assert!((within - full).abs() <= 1e-6 * full, "{within} vs {full}");
        assert_eq!(distance_within(&a, &b, 0.5 * full), None);
        assert_eq!(distance_within(&a, &a, 0.0), Some(0.0));
        assert_eq!(distance_within(&a, &b[..10], 1.0), None);
    }

    #[test]
    fn policy_ranges_are_checked() {
        assert!(ScenePolicy::default().check().is_ok());
        for bad in [
            ScenePolicy {
                max_scenes: 0,
                ..ScenePolicy::default()
            },
            ScenePolicy {
                merge_cosine: 0.0,
                ..ScenePolicy::default()
            },
            ScenePolicy {
                merge_cosine: 1.5,
                ..ScenePolicy::default()
            },
        ] {
            assert!(bad.check().is_err(), "{bad:?}");
        }
    }
}
