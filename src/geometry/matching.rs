//! Nearest-neighbour matching of binary descriptors.
//!
//! Brute force: at 500 keypoints a side that is 250,000 Hamming distances of 256 bits, well under
//! a millisecond, and exact (`imageproc`'s LSH matcher returns no second-best distance, which the
//! ratio test needs).

use super::LocalFeatures;

/// Which nearest neighbours count as matches.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchConfig {
    /// The best distance must be below this fraction of the second best (Lowe's ratio test).
    pub ratio: f32,
    /// Matches farther than this many bits (of 256) are dropped.
    pub max_distance: u32,
    /// Keep a match only if each side is the other's nearest neighbour.
    pub cross_check: bool,
}

impl Default for MatchConfig {
    fn default() -> Self {
        Self {
            ratio: 0.8,
            max_distance: 80,
            cross_check: true,
        }
    }
}

/// A keypoint of the query matched to one of the template.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Match {
    pub query: usize,
    pub template: usize,
    pub distance: u32,
}

#[inline(always)]
fn hamming(a: &[u128; 2], b: &[u128; 2]) -> u32 {
    (a[0] ^ b[0]).count_ones() + (a[1] ^ b[1]).count_ones()
}

/// The two smallest distances from `d` to `others`, with the index of the smallest.
#[inline(always)]
fn two_nearest_body(d: &[u128; 2], others: &[[u128; 2]]) -> Option<(usize, u32, u32)> {
    let (mut best, mut second, mut at) = (u32::MAX, u32::MAX, 0);
    // After the first few, a new best is rare: the branches predict well.
    for (j, other) in others.iter().enumerate() {
        let distance = hamming(d, other);
        if distance < best {
            second = best;
            best = distance;
            at = j;
        } else if distance < second {
            second = distance;
        }
    }
    (!others.is_empty()).then_some((at, best, second))
}

#[inline(always)]
fn all_nearest_body(from: &[[u128; 2]], to: &[[u128; 2]]) -> Vec<Option<(usize, u32, u32)>> {
    // A plain loop, not `map(..).collect()`: the collect is a function of its own, which would
    // not be compiled with the caller's POPCNT.
    let mut out = Vec::with_capacity(from.len());
    for d in from {
        out.push(two_nearest_body(d, to));
    }
    out
}

/// [`all_nearest_body`] compiled with the POPCNT instruction: without it (the x86-64 baseline)
/// a 128-bit popcount is a dozen shifts and masks, and matching took milliseconds a template.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
unsafe fn all_nearest_popcnt(
    from: &[[u128; 2]],
    to: &[[u128; 2]],
) -> Vec<Option<(usize, u32, u32)>> {
    all_nearest_body(from, to)
}

/// For every descriptor of `from`: its nearest in `to`, that distance and the second smallest.
fn all_nearest(from: &[[u128; 2]], to: &[[u128; 2]]) -> Vec<Option<(usize, u32, u32)>> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("popcnt") {
        // SAFETY: the CPU has POPCNT, checked just above.
        return unsafe { all_nearest_popcnt(from, to) };
    }
    all_nearest_body(from, to)
}

/// Matches every query keypoint to its nearest template keypoint that passes the tests.
pub fn match_features(
    query: &LocalFeatures,
    template: &LocalFeatures,
    config: &MatchConfig,
) -> Vec<Match> {
    let backward: Vec<Option<usize>> = if config.cross_check {
        all_nearest(&template.descriptors, &query.descriptors)
            .into_iter()
            .map(|n| n.map(|(i, _, _)| i))
            .collect()
    } else {
        Vec::new()
    };
    let mut matches = Vec::new();
    for (i, nearest) in all_nearest(&query.descriptors, &template.descriptors)
        .into_iter()
        .enumerate()
    {
        let Some((j, best, second)) = nearest else {
            continue;
        };
        let distinct = second == u32::MAX || (best as f32) < config.ratio * second as f32;
        let mutual = !config.cross_check || backward[j] == Some(i);
        if best <= config.max_distance && distinct && mutual {
            matches.push(Match {
                query: i,
                template: j,
                distance: best,
            });
        }
    }
    matches
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Keypoint;

    fn features(descriptors: Vec<[u128; 2]>) -> LocalFeatures {
        LocalFeatures {
            width: 100,
            height: 100,
            keypoints: vec![
                Keypoint {
                    x: 0.0,
                    y: 0.0,
                    score: 0.0
                };
                descriptors.len()
            ],
            descriptors,
        }
    }

    #[test]
    fn the_ratio_test_drops_ambiguous_neighbours_and_the_cross_check_one_sided_ones() {
        let a = [0u128, 0];
        let near_a = [0b111u128, 0];
        let far = [u128::MAX, u128::MAX];
        let template = features(vec![a, near_a, far]);
        // Query 0 equals `a` but `near_a` is 3 bits away: 0 < 0.8 * 3, so it passes. Query 1 is
        // 1 bit from both `a`... and `near_a` 2 away: 1 < 0.8 * 2 passes too, but `a`'s nearest
        // query is query 0, so the cross check drops it.
        let query = features(vec![a, [0b1, 0], [u128::MAX >> 1, u128::MAX]]);
        let matches = match_features(&query, &template, &MatchConfig::default());
        assert_eq!(
            matches,
            vec![
                Match {
                    query: 0,
                    template: 0,
                    distance: 0
                },
                Match {
                    query: 2,
                    template: 2,
                    distance: 1
                }
            ]
        );
        let loose = MatchConfig {
            cross_check: false,
            ..MatchConfig::default()
        };
        assert_eq!(match_features(&query, &template, &loose).len(), 3);
        // Two equally near templates: no match at all.
        let twins = features(vec![near_a, near_a]);
        assert!(match_features(&features(vec![a]), &twins, &loose).is_empty());
    }
}
