//! Hub correction of template scores.
//!
//! With max-over-templates scoring, a template that is close to *everything* (a dark, noisy dusk
//! frame, a white low-texture winter frame, a textureless Nordland frame) wins queries of places it
//! does not show. The corrected score of query q against template t is
//!
//! `cos(q, t) - (r_t + r_q) / 2`,
//!
//! where `r_t` is the mean of t's `k` highest *place* scores against the map's other places (its
//! usual level) and `r_q` the query's mean of its `k` best place scores. A hub must beat its usual
//! level to win; a query that resembles everything gets a low score, so it is less often accepted.
//! This is cross-domain similarity local scaling (CSLS) read for place recognition, with places
//! in place of words. It is fitted from the map alone, needs no labels, and does not care why a
//! template is a hub, which is why it is expected to carry over to data not seen here.
//!
//! `r_t` is computed when an index is built ([`hub_levels`]) and stored per row
//! ([`TemplateIndex::with_hub_levels`]); `r_q` is taken from the same scan that answers the query.
//! Above [`HubConfig::reference_places`] places, `r_t` is measured against a fixed random sample of
//! that many reference places, so the cost per row stays bounded (rows x reference rows x dim); the
//! level is then a lower, noisier estimate, shifted alike for every template.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use serde::{Deserialize, Serialize};

use super::compact::SplitMix64;
use super::index::TemplateIndex;

/// Default neighbourhood size `k` of the hub correction.
pub const DEFAULT_HUB_K: usize = 10;

/// Default cap on the reference places `r_t` is measured against. On the synthetic fog
/// protocol (500 places, HOG 128x64, `placerec eval`'s service row) R@1 was 0.332 with all
/// places as reference, 0.330 with 100, 0.324 with 50 and 0.298 with 20; levels measured on the
/// compact form's 512-dimension projections instead of the exact rows fell to 0.124 (projection
/// noise swamps the small differences between templates' levels), so levels are always exact.
/// The cost is rows x reference rows x dim: at 10,000 places x 4 templates x 3 HOG frames the
/// loadtest's retrain took 14.1 s more with 100 reference places and 2.9 s more with 25 (one
/// training thread), so the default is 40, inside the retrain budget of 30 s.
pub const DEFAULT_HUB_REFERENCE_PLACES: usize = 40;

/// Rows scored per matrix product (bounds the similarity block to rows x reference rows floats).
const ROW_CHUNK: usize = 512;

/// How template levels are measured.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(default)]
pub struct HubConfig {
    /// Place scores averaged into a level; 0 turns the correction off.
    pub k: usize,
    /// At most this many reference places (sampled with `seed` above it).
    pub reference_places: usize,
    pub seed: u64,
}

impl Default for HubConfig {
    fn default() -> Self {
        HubConfig {
            k: DEFAULT_HUB_K,
            reference_places: DEFAULT_HUB_REFERENCE_PLACES,
            seed: 0x4855_4253,
        }
    }
}

impl HubConfig {
    /// No correction.
    pub fn off() -> Self {
        HubConfig {
            k: 0,
            ..HubConfig::default()
        }
    }

    /// Whether the correction is on.
    pub fn enabled(&self) -> bool {
        self.k > 0
    }
}

/// `r_t` of every row of `index` (index order): the mean of the row's `k` highest place scores
/// over the reference places other than its own (fewer when fewer exist; 0 with no other place),
/// measured on the exact rows.
pub fn hub_levels(index: &TemplateIndex, cfg: &HubConfig) -> Vec<f32> {
    let rows = index.len();
    let places = index.places();
    if !cfg.enabled() || places < 2 {
        return vec![0.0; rows];
    }
    let width = index.dim();
    let reference = reference_places(places, cfg);
    // Reference rows, grouped by reference place (a place's rows are adjacent in the index).
    let mut group_starts = Vec::with_capacity(reference.len() + 1);
    let mut reference_rows = Vec::new();
    for &p in &reference {
        group_starts.push(reference_rows.len());
        reference_rows.extend(index.place_rows(p));
    }
    group_starts.push(reference_rows.len());
    let mut gathered = Vec::with_capacity(reference_rows.len() * width);
    let gather = |rows: &mut dyn Iterator<Item = usize>, into: &mut Vec<f32>| {
        into.clear();
        for r in rows {
            into.extend_from_slice(&index.row_unchecked(r).to_f32());
        }
    };
    gather(&mut reference_rows.iter().copied(), &mut gathered);
    let b = MatRef::from_row_major_slice(&gathered, reference_rows.len(), width);
    let place_of_row = index.place_of_rows();
    let mut levels = Vec::with_capacity(rows);
    let mut block = Mat::<f32>::zeros(ROW_CHUNK.min(rows), reference_rows.len());
    let mut scores = Vec::with_capacity(reference.len());
    let mut chunk = Vec::with_capacity(ROW_CHUNK.min(rows) * width);
    for start in (0..rows).step_by(ROW_CHUNK) {
        let end = (start + ROW_CHUNK).min(rows);
        gather(&mut (start..end), &mut chunk);
        let a = MatRef::from_row_major_slice(&chunk, end - start, width);
        let mut out = block
            .as_mut()
            .submatrix_mut(0, 0, end - start, reference_rows.len());
        matmul(
            out.as_mut(),
            Accum::Replace,
            a,
            b.transpose(),
            1.0,
            Par::rayon(0),
        );
        for i in 0..end - start {
            let own = place_of_row[start + i];
            scores.clear();
            for (g, &p) in reference.iter().enumerate() {
                if p == own {
                    continue;
                }
                let best = (group_starts[g]..group_starts[g + 1])
                    .map(|j| out[(i, j)])
                    .fold(f32::NEG_INFINITY, f32::max);
                if best.is_finite() {
                    scores.push(best);
                }
            }
            levels.push(top_k_mean(&mut scores, cfg.k));
        }
    }
    levels
}

/// Mean of the `k` largest values (all of them when fewer; 0 for none).
pub(crate) fn top_k_mean(values: &mut [f32], k: usize) -> f32 {
    let k = k.min(values.len());
    if k == 0 {
        return 0.0;
    }
    if k < values.len() {
        values.select_nth_unstable_by(k - 1, |a, b| b.total_cmp(a));
    }
    values[..k].iter().sum::<f32>() / k as f32
}

/// Every place index when there are at most `reference_places`, else a seeded sample of that
/// many, ascending.
fn reference_places(places: usize, cfg: &HubConfig) -> Vec<usize> {
    let cap = cfg.reference_places.max(cfg.k + 1);
    let mut all: Vec<usize> = (0..places).collect();
    if places <= cap {
        return all;
    }
    let mut rng = SplitMix64::new(cfg.seed);
    for i in 0..cap {
        let j = i + rng.below(places - i);
        all.swap(i, j);
    }
    all.truncate(cap);
    all.sort_unstable();
    all
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recognize::{IndexBuilder, TemplateMeta};

    fn unit(v: Vec<f32>) -> Vec<f32> {
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / n).collect()
    }

    /// Levels by brute force: every row against every row of every other place.
    fn brute_levels(index: &TemplateIndex, k: usize) -> Vec<f32> {
        let owners = index.place_of_rows();
        (0..index.len())
            .map(|r| {
                let mut per_place = vec![f32::NEG_INFINITY; index.places()];
                for s in 0..index.len() {
                    if owners[s] != owners[r] {
                        let d: f32 = index
                            .row(r)
                            .unwrap()
                            .iter()
                            .zip(index.row(s).unwrap().iter())
                            .map(|(a, b)| a * b)
                            .sum();
                        per_place[owners[s]] = per_place[owners[s]].max(d);
                    }
                }
                let mut v: Vec<f32> = per_place.into_iter().filter(|x| x.is_finite()).collect();
                v.sort_by(|a, b| b.total_cmp(a));
                let k = k.min(v.len());
                v[..k].iter().sum::<f32>() / k.max(1) as f32
            })
            .collect()
    }

    fn random_index(places: u64, per_place: u64, dim: usize, seed: u64) -> TemplateIndex {
        let mut rng = SplitMix64::new(seed);
        let mut b = IndexBuilder::new(dim);
        for p in 0..places {
            for t in 0..per_place {
                let v = unit((0..dim).map(|_| rng.unit_f32() + 0.2).collect());
                b.add(
                    TemplateMeta {
                        place: p * 3 + 1,
                        template: t,
                    },
                    &v,
                )
                .unwrap();
            }
        }
        b.build()
    }

    #[test]
    fn levels_match_brute_force() {
        let index = random_index(40, 3, 24, 7);
        for k in [1, 5, 10, 100] {
            let cfg = HubConfig {
                k,
                ..HubConfig::default()
            };
            let fast = hub_levels(&index, &cfg);
            let slow = brute_levels(&index, k);
            for (a, b) in fast.iter().zip(&slow) {
                assert!((a - b).abs() < 1e-5, "k={k}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn a_hub_has_the_highest_level() {
        // Place 0's template is the mean direction of all others: close to everything.
        let mut rng = SplitMix64::new(3);
        let dim = 32;
        let others: Vec<Vec<f32>> = (0..30)
            .map(|_| unit((0..dim).map(|_| rng.unit_f32()).collect()))
            .collect();
        let mean = unit(
            (0..dim)
                .map(|j| others.iter().map(|o| o[j]).sum::<f32>())
                .collect(),
        );
        let mut b = IndexBuilder::new(dim);
        b.add(
            TemplateMeta {
                place: 0,
                template: 0,
            },
            &mean,
        )
        .unwrap();
        for (i, o) in others.iter().enumerate() {
            b.add(
                TemplateMeta {
                    place: i as u64 + 1,
                    template: 0,
                },
                o,
            )
            .unwrap();
        }
        let levels = hub_levels(&b.build(), &HubConfig::default());
        let max_other = levels[1..].iter().copied().fold(f32::MIN, f32::max);
        assert!(levels[0] > max_other + 0.01, "{} vs {max_other}", levels[0]);
    }

    #[test]
    fn sampled_reference_is_deterministic_and_bounded() {
        let index = random_index(60, 2, 16, 9);
        let cfg = HubConfig {
            k: 3,
            reference_places: 20,
            seed: 5,
        };
        let a = hub_levels(&index, &cfg);
        assert_eq!(a, hub_levels(&index, &cfg));
        assert_eq!(reference_places(60, &cfg).len(), 20);
        // A sample's top-3 cannot exceed the full map's top-3.
        let full = brute_levels(&index, 3);
        for (s, f) in a.iter().zip(&full) {
            assert!(*s <= f + 1e-5);
        }
    }

    #[test]
    fn off_and_single_place_give_zero_levels() {
        let index = random_index(1, 3, 8, 1);
        assert_eq!(hub_levels(&index, &HubConfig::default()), vec![0.0; 3]);
        let index = random_index(5, 2, 8, 2);
        assert_eq!(hub_levels(&index, &HubConfig::off()), vec![0.0; 10]);
    }
}
