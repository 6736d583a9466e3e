//! FOMP matching (Eq. 5 of the FOMP paper): the score of a query panorama against a template
//! panorama is the sum over views i and modalities j of w_A(i) * w_M(j) * s^{j,i}, where s^{j,i}
//! is the cosine of view i of modality j, maximised over the circular shifts of the query's views
//! (the rotation R: a place approached from another direction). A phone frame, warped onto the
//! cylinder as a sector of k views ([`crate::features::panorama::perspective_to_cylinder`]), is
//! matched against every run of k consecutive template views the same way.
//!
//! Both searches compute the view-to-view cosines once per (query, template) and then sum along
//! the shifts, so a shift costs a views x modalities additions, not a descriptor pass.
//!
//! Headings: the column of a panorama at azimuth `heading + 360 (x + 0.5) / W - 180`, so when
//! query view `i + r` matches template view `i`, the query camera is turned by `-r` views
//! relative to the template. `heading_deg` is that yaw in (-180, 180], refined below one view by
//! a parabola through the scores of the best shift and its two neighbours.

use serde::{Deserialize, Serialize};

use super::compact::quantise_into;
use super::kernels::{dot, dot_i8_symmetric};
use crate::features::panorama::ViewDescriptor;
use crate::solve::{solve_fomp, FompError, FompLayout, FompParams};

/// Errors of FOMP matching.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FompMatchError {
    #[error("the query has {query} modalities of lengths {query_lens:?}, the template {template} of {template_lens:?}")]
    Modalities {
        query: usize,
        template: usize,
        query_lens: Vec<usize>,
        template_lens: Vec<usize>,
    },
    #[error("{what}: expected {expected} views, got {got}")]
    Views {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("weights must be finite and >= 0 with a positive sum ({0})")]
    Weights(&'static str),
}

/// Normalised view and modality weights (each sums to 1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FompWeights {
    /// w_A, one per view of the template's frame.
    pub views: Vec<f32>,
    /// w_M, one per modality.
    pub modalities: Vec<f32>,
}

fn normalised(values: &[f32], what: &'static str) -> Result<Vec<f32>, FompMatchError> {
    if values.iter().any(|v| !v.is_finite() || *v < 0.0) {
        return Err(FompMatchError::Weights(what));
    }
    let sum: f32 = values.iter().sum();
    if sum <= 0.0 || !sum.is_finite() {
        return Err(FompMatchError::Weights(what));
    }
    Ok(values.iter().map(|v| v / sum).collect())
}

impl FompWeights {
    /// Weights proportional to `views` and `modalities`.
    pub fn new(views: &[f32], modalities: &[f32]) -> Result<FompWeights, FompMatchError> {
        Ok(FompWeights {
            views: normalised(views, "views")?,
            modalities: normalised(modalities, "modalities")?,
        })
    }

    /// Every view and every modality alike (no learning).
    pub fn uniform(views: usize, modalities: usize) -> FompWeights {
        FompWeights {
            views: vec![1.0 / views.max(1) as f32; views],
            modalities: vec![1.0 / modalities.max(1) as f32; modalities],
        }
    }

    /// Only the views `keep` count, alike (a traditional camera looking at part of the circle).
    pub fn only_views(views: usize, modalities: usize, keep: &[usize]) -> FompWeights {
        let mut w = vec![0.0; views];
        for &i in keep {
            if i < views {
                w[i] = 1.0;
            }
        }
        let sum: f32 = w.iter().sum();
        FompWeights {
            views: w.iter().map(|v| v / sum.max(1.0)).collect(),
            modalities: vec![1.0 / modalities.max(1) as f32; modalities],
        }
    }
}

/// Why weights could not be learned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FompLearnError {
    #[error("no training panoramas")]
    Empty,
    #[error("FOMP solve: {0}")]
    Solve(#[from] FompError),
    #[error("FOMP weights: {0}")]
    Weights(#[from] FompMatchError),
}

/// Weights learned by [`learn_weights`], with the solve's facts.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LearnedFomp {
    pub weights: FompWeights,
    pub samples: usize,
    pub classes: usize,
    pub iterations: usize,
    pub converged: bool,
    pub objective_first: f64,
    pub objective_last: f64,
}

/// Learns w_A and w_M by FOMP (Eq. 4) from aligned training panoramas `samples`, sample k of
/// class `labels[k] < classes`: w_A(i) sums the view's block norms over modalities, w_M(j) is the
/// modality's norm, both normalised to sum to one.
pub fn learn_weights(
    samples: &[&ViewDescriptor],
    labels: &[usize],
    classes: usize,
    params: &FompParams,
) -> Result<LearnedFomp, FompLearnError> {
    let first = samples.first().ok_or(FompLearnError::Empty)?;
    let layout = FompLayout::new(&first.lens, first.views)?;
    let columns: Vec<&[f32]> = samples.iter().map(|t| t.data.as_slice()).collect();
    let solution = solve_fomp(&columns, &layout, labels, classes, params)?;
    let to_f32 = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
    let weights = FompWeights::new(
        &to_f32(solution.view_weights()),
        &to_f32(solution.modality_weights()),
    )?;
    Ok(LearnedFomp {
        weights,
        samples: samples.len(),
        classes,
        iterations: solution.iterations,
        converged: solution.converged,
        objective_first: solution.objective.first().copied().unwrap_or(f64::NAN),
        objective_last: solution.final_objective(),
    })
}

/// Which circular shifts of the query to try.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ShiftSearch {
    /// Every shift (the rotation search).
    All,
    /// The query as it is (no rotation search).
    None,
}

/// The best shift of a query against one template.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShiftMatch {
    /// Eq. 5 at the best shift.
    pub score: f32,
    /// Query view `i + shift` matched template view `i` (for a sector: sector view `u` matched
    /// template view `shift + u`).
    pub shift: usize,
    /// The query camera's yaw relative to the template, degrees in (-180, 180].
    pub heading_deg: f32,
}

fn check(
    template: &ViewDescriptor,
    query: &ViewDescriptor,
    weights: &FompWeights,
) -> Result<(), FompMatchError> {
    if template.lens != query.lens {
        return Err(FompMatchError::Modalities {
            query: query.lens.len(),
            template: template.lens.len(),
            query_lens: query.lens.clone(),
            template_lens: template.lens.clone(),
        });
    }
    if weights.views.len() != template.views {
        return Err(FompMatchError::Views {
            what: "view weights",
            expected: template.views,
            got: weights.views.len(),
        });
    }
    if weights.modalities.len() != template.lens.len() {
        return Err(FompMatchError::Modalities {
            query: weights.modalities.len(),
            template: template.lens.len(),
            query_lens: Vec::new(),
            template_lens: template.lens.clone(),
        });
    }
    Ok(())
}

/// `sims[(j * a_t + i) * a_q + k]` = cosine of template view `i` and query view `k` in modality
/// `j`, pre-multiplied by w_M(j) (the blocks are unit vectors, so a dot product is the cosine).
fn weighted_similarities(
    template: &ViewDescriptor,
    query: &ViewDescriptor,
    modality_weights: &[f32],
) -> Vec<f32> {
    similarities_by(template.views, query.views, modality_weights, |j, i, k| {
        dot(template.block(j, i), query.block(j, k))
    })
}

/// The layout of [`weighted_similarities`] from any cosine of (modality, template view, query
/// view).
fn similarities_by(
    template_views: usize,
    query_views: usize,
    modality_weights: &[f32],
    cosine: impl Fn(usize, usize, usize) -> f32,
) -> Vec<f32> {
    let mut sims = Vec::with_capacity(modality_weights.len() * template_views * query_views);
    for (j, &w) in modality_weights.iter().enumerate() {
        for i in 0..template_views {
            for k in 0..query_views {
                sims.push(w * cosine(j, i, k));
            }
        }
    }
    sims
}

/// Degrees in (-180, 180].
pub fn wrap_degrees(d: f32) -> f32 {
    let r = d.rem_euclid(360.0);
    if r > 180.0 {
        r - 360.0
    } else {
        r
    }
}

/// The vertex offset in (-0.5, 0.5) of the parabola through three equally spaced scores.
fn parabolic_offset(left: f32, centre: f32, right: f32) -> f32 {
    let curvature = left - 2.0 * centre + right;
    if curvature >= 0.0 || !curvature.is_finite() {
        return 0.0;
    }
    (0.5 * (left - right) / curvature).clamp(-0.5, 0.5)
}

/// The index and value of the highest score (the first of equals).
fn best_shift(scores: &[f32]) -> Result<(usize, f32), FompMatchError> {
    scores
        .iter()
        .copied()
        .enumerate()
        .max_by(|x, y| x.1.total_cmp(&y.1).then(y.0.cmp(&x.0)))
        .ok_or(FompMatchError::Views {
            what: "template panorama",
            expected: 1,
            got: 0,
        })
}

/// Eq. 5 of a query panorama against a template panorama, at the best circular shift.
pub fn match_panorama(
    template: &ViewDescriptor,
    query: &ViewDescriptor,
    weights: &FompWeights,
    search: ShiftSearch,
) -> Result<ShiftMatch, FompMatchError> {
    check(template, query, weights)?;
    let a = template.views;
    if query.views != a {
        return Err(FompMatchError::Views {
            what: "query panorama",
            expected: a,
            got: query.views,
        });
    }
    let sims = weighted_similarities(template, query, &weights.modalities);
    shift_match(&sims, weights, search)
}

/// Eq. 5 at the best circular shift, from the w_M-weighted view-to-view cosines `sims` of a
/// template and a query with the same view count (layout of [`weighted_similarities`]).
fn shift_match(
    sims: &[f32],
    weights: &FompWeights,
    search: ShiftSearch,
) -> Result<ShiftMatch, FompMatchError> {
    let a = weights.views.len();
    let m = weights.modalities.len();
    let score_at = |r: usize| -> f32 {
        let mut s = 0.0;
        for j in 0..m {
            for (i, &wa) in weights.views.iter().enumerate() {
                s += wa * sims[(j * a + i) * a + (i + r) % a];
            }
        }
        s
    };
    let shifts: Vec<usize> = match search {
        ShiftSearch::All => (0..a).collect(),
        ShiftSearch::None => vec![0],
    };
    let scores: Vec<f32> = shifts.iter().map(|&r| score_at(r)).collect();
    let (best, score) = best_shift(&scores)?;
    let shift = shifts[best];
    let view_degrees = 360.0 / a as f32;
    let offset = match search {
        ShiftSearch::All if a >= 3 => {
            parabolic_offset(scores[(best + a - 1) % a], score, scores[(best + 1) % a])
        }
        _ => 0.0,
    };
    Ok(ShiftMatch {
        score,
        shift,
        heading_deg: wrap_degrees(-(shift as f32 + offset) * view_degrees),
    })
}

/// A sector of `query.views` consecutive views (a warped phone frame) against a template
/// panorama, at the best placement: the weighted mean of Eq. 5's terms over the covered views,
/// so that a placement over heavily weighted views is not favoured for that alone.
pub fn match_sector(
    template: &ViewDescriptor,
    query: &ViewDescriptor,
    weights: &FompWeights,
) -> Result<ShiftMatch, FompMatchError> {
    check(template, query, weights)?;
    let a = template.views;
    let k = query.views;
    if k == 0 || k > a {
        return Err(FompMatchError::Views {
            what: "phone sector (at most the template's views)",
            expected: a,
            got: k,
        });
    }
    let m = template.lens.len();
    let sims = weighted_similarities(template, query, &weights.modalities);
    let scores: Vec<f32> = (0..a)
        .map(|r| {
            let mut s = 0.0;
            let mut covered = 0.0;
            for u in 0..k {
                let i = (r + u) % a;
                let wa = weights.views[i];
                covered += wa;
                for j in 0..m {
                    s += wa * sims[(j * a + i) * k + u];
                }
            }
            if covered > 0.0 {
                s / covered
            } else {
                0.0
            }
        })
        .collect();
    let (shift, score) = best_shift(&scores)?;
    let offset = if a >= 3 {
        parabolic_offset(scores[(shift + a - 1) % a], score, scores[(shift + 1) % a])
    } else {
        0.0
    };
    let view_degrees = 360.0 / a as f32;
    // The sector's centre lies `k / 2` views after its first view's left edge.
    let centre = shift as f32 + offset + k as f32 / 2.0;
    Ok(ShiftMatch {
        score,
        shift,
        heading_deg: wrap_degrees(centre * view_degrees - 180.0),
    })
}

/// A rotation-invariant summary for the first stage: per modality the mean of its views
/// (a circular shift does not change it), unit-normalised and scaled by sqrt(w_M), concatenated.
/// The cosine of two summaries is the w_M-weighted mean of the per-modality cosines.
pub fn rotation_invariant(desc: &ViewDescriptor, modality_weights: &[f32]) -> Vec<f32> {
    let mut out = Vec::with_capacity(desc.lens.iter().sum());
    for (j, &len) in desc.lens.iter().enumerate() {
        let mut mean = vec![0.0f32; len];
        for i in 0..desc.views {
            for (m, v) in mean.iter_mut().zip(desc.block(j, i)) {
                *m += v;
            }
        }
        crate::features::l2_normalise(&mut mean);
        let w = modality_weights
            .get(j)
            .copied()
            .unwrap_or(0.0)
            .max(0.0)
            .sqrt();
        out.extend(mean.into_iter().map(|v| v * w));
    }
    out
}

/// A whole panorama as one vector (every view, every modality, in order), weighted by w_A and
/// w_M: the cosine of two of these is Eq. 5 without the rotation search, up to normalisation.
/// This is the "concatenate all views" baseline when the weights are uniform.
pub fn concatenated(desc: &ViewDescriptor, weights: &FompWeights) -> Vec<f32> {
    let mut out = Vec::with_capacity(desc.len());
    for j in 0..desc.lens.len() {
        let wm = weights.modalities.get(j).copied().unwrap_or(0.0);
        for i in 0..desc.views {
            let w = (wm * weights.views.get(i).copied().unwrap_or(0.0))
                .max(0.0)
                .sqrt();
            out.extend(desc.block(j, i).iter().map(|v| v * w));
        }
    }
    crate::features::l2_normalise(&mut out);
    out
}

/// How a [`PanoramaMap`] keeps its templates' view blocks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum BlockPrecision {
    /// Exact f32 values.
    #[default]
    F32,
    /// Symmetric int8 codes with one f32 scale per (modality, view) block: a quarter of the
    /// bytes; cosines by exact integer dot products.
    Int8,
}

/// A [`ViewDescriptor`] as int8 codes with a scale per block (`value ~ scale * code`).
struct Int8Views {
    views: usize,
    lens: Vec<usize>,
    codes: Vec<i8>,
    /// One per (modality, view), modality-major.
    scales: Vec<f32>,
}

impl Int8Views {
    fn new(desc: &ViewDescriptor) -> Int8Views {
        let mut codes = vec![0i8; desc.data.len()];
        let mut scales = Vec::with_capacity(desc.lens.len() * desc.views);
        for j in 0..desc.lens.len() {
            for i in 0..desc.views {
                let start = desc.modality_offset(j) + i * desc.lens[j];
                let end = start + desc.lens[j];
                scales.push(quantise_into(desc.block(j, i), &mut codes[start..end]));
            }
        }
        Int8Views {
            views: desc.views,
            lens: desc.lens.clone(),
            codes,
            scales,
        }
    }

    fn block(&self, j: usize, i: usize) -> (&[i8], f32) {
        let start = self.lens[..j].iter().sum::<usize>() * self.views + i * self.lens[j];
        (
            &self.codes[start..start + self.lens[j]],
            self.scales[j * self.views + i],
        )
    }

    fn bytes(&self) -> usize {
        self.codes.len() + self.scales.len() * 4
    }
}

/// [`weighted_similarities`] of int8 views.
fn weighted_similarities_int8(
    template: &Int8Views,
    query: &Int8Views,
    modality_weights: &[f32],
) -> Vec<f32> {
    similarities_by(template.views, query.views, modality_weights, |j, i, k| {
        let ((t, st), (q, sq)) = (template.block(j, i), query.block(j, k));
        st * sq * dot_i8_symmetric(t, q) as f32
    })
}

enum Templates {
    F32(Vec<ViewDescriptor>),
    Int8(Vec<Int8Views>),
}

/// A map of panorama places for the two-stage FOMP search: a rotation-invariant summary of every
/// template ([`rotation_invariant`]) scanned first, then Eq. 5 with the rotation search on the
/// places it shortlists.
pub struct PanoramaMap {
    weights: FompWeights,
    places: Vec<PanoramaPlace>,
    /// Every template's first-stage summary, one contiguous row each (the first stage streams
    /// them all at every query, so they are kept together rather than beside each template).
    summaries: Vec<f32>,
    /// The place of each summary row.
    summary_place: Vec<u32>,
    summary_len: usize,
}

struct PanoramaPlace {
    templates: Templates,
}

/// A place of a [`PanoramaMap`] with its best template's match.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlaceMatch {
    /// Index of the place in the map.
    pub place: usize,
    /// Index of its best template among the place's templates.
    pub template: usize,
    pub matched: ShiftMatch,
}

/// Builds a [`PanoramaMap`] place by place, so a large map never holds every template at f32
/// at once (each place's blocks are converted as it is pushed).
pub struct PanoramaMapBuilder {
    views: usize,
    modalities: usize,
    precision: BlockPrecision,
    places: Vec<PanoramaPlace>,
    summaries: Vec<f32>,
    summary_place: Vec<u32>,
    summary_len: usize,
}

impl PanoramaMapBuilder {
    /// An empty map of templates with `views` views and `modalities` modalities.
    pub fn new(views: usize, modalities: usize, precision: BlockPrecision) -> Self {
        PanoramaMapBuilder {
            views,
            modalities,
            precision,
            places: Vec::new(),
            summaries: Vec::new(),
            summary_place: Vec::new(),
            summary_len: 0,
        }
    }

    /// Appends the next place's templates.
    pub fn push(&mut self, templates: Vec<ViewDescriptor>) -> Result<(), FompMatchError> {
        for t in &templates {
            if t.views != self.views || t.lens.len() != self.modalities {
                return Err(FompMatchError::Views {
                    what: "template panorama (views of the weights)",
                    expected: self.views,
                    got: t.views,
                });
            }
        }
        // Unweighted, so a query may bring its own modality weights.
        let ones = vec![1.0; self.modalities];
        let k = self.places.len() as u32;
        for t in &templates {
            let row = rotation_invariant(t, &ones);
            self.summary_len = row.len();
            self.summaries.extend_from_slice(&row);
            self.summary_place.push(k);
        }
        let templates = match self.precision {
            BlockPrecision::F32 => Templates::F32(templates),
            BlockPrecision::Int8 => Templates::Int8(templates.iter().map(Int8Views::new).collect()),
        };
        self.places.push(PanoramaPlace { templates });
        Ok(())
    }

    /// The map, ranking with `weights` (of the builder's view and modality counts).
    pub fn finish(self, weights: FompWeights) -> Result<PanoramaMap, FompMatchError> {
        if weights.views.len() != self.views || weights.modalities.len() != self.modalities {
            return Err(FompMatchError::Views {
                what: "weights (views of the templates)",
                expected: self.views,
                got: weights.views.len(),
            });
        }
        Ok(PanoramaMap {
            weights,
            places: self.places,
            summaries: self.summaries,
            summary_place: self.summary_place,
            summary_len: self.summary_len,
        })
    }
}

impl PanoramaMap {
    /// `places[k]` holds place k's templates, all with the weights' view and modality counts,
    /// kept exactly.
    pub fn new(
        weights: FompWeights,
        places: Vec<Vec<ViewDescriptor>>,
    ) -> Result<PanoramaMap, FompMatchError> {
        PanoramaMap::with_precision(weights, places, BlockPrecision::F32)
    }

    /// [`PanoramaMap::new`] keeping the view blocks at `precision` (the first-stage summaries
    /// stay f32).
    pub fn with_precision(
        weights: FompWeights,
        places: Vec<Vec<ViewDescriptor>>,
        precision: BlockPrecision,
    ) -> Result<PanoramaMap, FompMatchError> {
        let mut builder =
            PanoramaMapBuilder::new(weights.views.len(), weights.modalities.len(), precision);
        for templates in places {
            builder.push(templates)?;
        }
        builder.finish(weights)
    }

    /// Places in the map.
    pub fn len(&self) -> usize {
        self.places.len()
    }

    /// True when the map has no place.
    pub fn is_empty(&self) -> bool {
        self.places.is_empty()
    }

    /// Bytes of the templates' view blocks and summaries.
    pub fn bytes(&self) -> usize {
        let templates: usize = self
            .places
            .iter()
            .map(|p| match &p.templates {
                Templates::F32(ts) => ts.iter().map(|t| t.len() * 4).sum::<usize>(),
                Templates::Int8(ts) => ts.iter().map(Int8Views::bytes).sum(),
            })
            .sum();
        templates + self.summaries.len() * 4
    }

    /// The view and modality weights the map ranks with.
    pub fn weights(&self) -> &FompWeights {
        &self.weights
    }

    /// The `top` best places for `query`: the `shortlist` places whose best template summary is
    /// nearest the query's, re-ranked by Eq. 5 at each template's best shift.
    pub fn rank(
        &self,
        query: &ViewDescriptor,
        shortlist: usize,
        top: usize,
    ) -> Result<Vec<PlaceMatch>, FompMatchError> {
        self.rank_with_modalities(query, &self.weights.modalities.clone(), shortlist, top)
    }

    /// [`PanoramaMap::rank`] with the map's view weights and `modalities` as w_M (normalised
    /// here): a query that lacks a sensor ranks on the modalities it has.
    pub fn rank_with_modalities(
        &self,
        query: &ViewDescriptor,
        modalities: &[f32],
        shortlist: usize,
        top: usize,
    ) -> Result<Vec<PlaceMatch>, FompMatchError> {
        let weights = FompWeights::new(&self.weights.views, modalities)?;
        // The template summaries are unweighted unit blocks: scaling the query's block j by w_j
        // (rotation_invariant scales by the square root of what it is given) makes each dot
        // product the w_M-weighted mean of the per-modality cosines.
        let squared: Vec<f32> = weights.modalities.iter().map(|w| w * w).collect();
        let summary = rotation_invariant(query, &squared);
        let mut best = vec![f32::NEG_INFINITY; self.places.len()];
        if self.summary_len > 0 {
            for (row, &place) in self
                .summaries
                .chunks_exact(self.summary_len)
                .zip(&self.summary_place)
            {
                let b = &mut best[place as usize];
                *b = b.max(dot(row, &summary));
            }
        }
        let mut first: Vec<(usize, f32)> = best.into_iter().enumerate().collect();
        let keep = shortlist.max(1).min(first.len());
        if keep < first.len() {
            first.select_nth_unstable_by(keep - 1, |a, b| b.1.total_cmp(&a.1));
            first.truncate(keep);
        }
        let quantised = self
            .places
            .iter()
            .any(|p| matches!(p.templates, Templates::Int8(_)))
            .then(|| Int8Views::new(query));
        let mut ranked = Vec::with_capacity(first.len());
        for (place, _) in first {
            let mut best: Option<(usize, ShiftMatch)> = None;
            let mut consider = |template: usize, m: ShiftMatch| {
                if best.is_none_or(|(_, b)| m.score > b.score) {
                    best = Some((template, m));
                }
            };
            match (&self.places[place].templates, &quantised) {
                (Templates::Int8(ts), Some(q)) => {
                    for (k, t) in ts.iter().enumerate() {
                        if (t.views, &t.lens) != (q.views, &q.lens) {
                            return Err(FompMatchError::Modalities {
                                query: q.lens.len(),
                                template: t.lens.len(),
                                query_lens: q.lens.clone(),
                                template_lens: t.lens.clone(),
                            });
                        }
                        let sims = weighted_similarities_int8(t, q, &weights.modalities);
                        consider(k, shift_match(&sims, &weights, ShiftSearch::All)?);
                    }
                }
                (Templates::F32(ts), _) => {
                    for (k, t) in ts.iter().enumerate() {
                        consider(k, match_panorama(t, query, &weights, ShiftSearch::All)?);
                    }
                }
                (Templates::Int8(_), None) => {}
            }
            if let Some((template, matched)) = best {
                ranked.push(PlaceMatch {
                    place,
                    template,
                    matched,
                });
            }
        }
        ranked.sort_by(|a, b| {
            b.matched
                .score
                .total_cmp(&a.matched.score)
                .then(a.place.cmp(&b.place))
        });
        ranked.truncate(top);
        Ok(ranked)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A descriptor with `views` views of `modalities` modalities, each a unit vector of length 4
    /// pointing along a direction drawn from `seed` and the view index.
    fn descriptor(views: usize, modalities: usize, seed: u64) -> ViewDescriptor {
        let mut data = Vec::new();
        for j in 0..modalities {
            for i in 0..views {
                let h = (seed * 31 + j as u64 * 7 + i as u64 * 13) as f32;
                let mut v = [h.sin(), (h * 1.7).cos(), (h * 0.3).sin(), (h * 2.9).cos()];
                crate::features::l2_normalise(&mut v);
                data.extend_from_slice(&v);
            }
        }
        ViewDescriptor {
            views,
            lens: vec![4; modalities],
            data,
        }
    }

    #[test]
    fn the_rotation_search_finds_the_turn_and_its_heading() {
        let t = descriptor(18, 2, 1);
        let w = FompWeights::uniform(18, 2);
        for turn in [0usize, 1, 5, 9, 17] {
            // A camera turned by `turn` views sees template view i + turn in its view i.
            let q = t.rotated(turn);
            let m = match_panorama(&t, &q, &w, ShiftSearch::All).unwrap();
            assert!((m.score - 1.0).abs() < 1e-5, "{turn}: {m:?}");
            assert_eq!(m.shift, (18 - turn) % 18);
            let want = wrap_degrees(turn as f32 * 20.0);
            assert!(
                (wrap_degrees(m.heading_deg - want)).abs() <= 10.0,
                "{turn}: {} vs {want}",
                m.heading_deg
            );
            let fixed = match_panorama(&t, &q, &w, ShiftSearch::None).unwrap();
            if turn != 0 {
                assert!(fixed.score < 0.9, "{turn}: {fixed:?}");
            }
        }
    }

    #[test]
    fn a_zero_weight_view_cannot_change_the_score() {
        let t = descriptor(6, 1, 2);
        let mut q = t.clone();
        // Break view 3 of the query only.
        for v in &mut q.data[12..16] {
            *v = -*v;
        }
        let w = FompWeights::new(&[1.0, 1.0, 1.0, 0.0, 1.0, 1.0], &[1.0]).unwrap();
        let m = match_panorama(&t, &q, &w, ShiftSearch::None).unwrap();
        assert!((m.score - 1.0).abs() < 1e-5, "{m:?}");
        let uniform = match_panorama(&t, &q, &FompWeights::uniform(6, 1), ShiftSearch::None);
        assert!(uniform.unwrap().score < 0.9);
    }

    #[test]
    fn a_sector_is_placed_where_its_views_are() {
        let t = descriptor(18, 2, 3);
        let w = FompWeights::uniform(18, 2);
        // Template views 7, 8, 9: centred on view 8's centre, 8.5 views from the left edge.
        let sector = t.rotated(7).select_views(3);
        let m = match_sector(&t, &sector, &w).unwrap();
        assert_eq!(m.shift, 7);
        assert!((m.score - 1.0).abs() < 1e-5);
        let want = 8.5 * 20.0 - 180.0;
        assert!((m.heading_deg - want).abs() <= 10.0, "{m:?}");
    }

    #[test]
    fn the_first_stage_summary_ignores_rotation() {
        let t = descriptor(18, 2, 4);
        let w = [0.7, 0.3];
        let a = rotation_invariant(&t, &w);
        let b = rotation_invariant(&t.rotated(11), &w);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-6);
        }
        let other = rotation_invariant(&descriptor(18, 2, 99), &w);
        assert!(dot(&a, &other) < dot(&a, &b));
    }

    #[test]
    fn the_map_shortlists_by_summary_and_ranks_by_the_rotation_search() {
        let places: Vec<Vec<ViewDescriptor>> = (0..30)
            .map(|p| vec![descriptor(18, 2, 100 + p), descriptor(18, 2, 200 + p)])
            .collect();
        let map = PanoramaMap::new(FompWeights::uniform(18, 2), places).unwrap();
        assert_eq!(map.len(), 30);
        assert_eq!(map.bytes(), 30 * 2 * (18 * 8 + 8) * 4);
        // Place 17's second template, turned by 5 views.
        let query = descriptor(18, 2, 217).rotated(5);
        let ranked = map.rank(&query, 3, 2).unwrap();
        assert_eq!(ranked.len(), 2);
        assert_eq!(ranked[0].place, 17);
        assert!((ranked[0].matched.score - 1.0).abs() < 1e-5);
        assert!((wrap_degrees(ranked[0].matched.heading_deg - 100.0)).abs() <= 10.0);
        assert!(ranked[0].matched.score >= ranked[1].matched.score);
        // Int8 blocks: the same answer at about a quarter of the template bytes.
        let places: Vec<Vec<ViewDescriptor>> = (0..30)
            .map(|p| vec![descriptor(18, 2, 100 + p), descriptor(18, 2, 200 + p)])
            .collect();
        let int8 =
            PanoramaMap::with_precision(FompWeights::uniform(18, 2), places, BlockPrecision::Int8)
                .unwrap();
        let coarse = int8.rank(&query, 3, 2).unwrap();
        assert_eq!(coarse[0].place, 17);
        assert_eq!(coarse[0].matched.shift, ranked[0].matched.shift);
        assert!((coarse[0].matched.score - ranked[0].matched.score).abs() < 0.02);
        assert_eq!(int8.bytes(), 30 * 2 * (18 * 2 * (4 + 4) + 8 * 4));
        let wrong = PanoramaMap::new(
            FompWeights::uniform(12, 2),
            vec![vec![descriptor(18, 2, 1)]],
        );
        assert!(wrong.is_err());
    }

    #[test]
    fn mismatched_inputs_and_bad_weights_are_typed_errors() {
        let t = descriptor(18, 2, 5);
        let w = FompWeights::uniform(18, 2);
        assert!(matches!(
            match_panorama(&t, &descriptor(18, 1, 5), &w, ShiftSearch::All),
            Err(FompMatchError::Modalities { .. })
        ));
        assert!(matches!(
            match_panorama(&t, &descriptor(12, 2, 5), &w, ShiftSearch::All),
            Err(FompMatchError::Views { .. })
        ));
        assert!(matches!(
            match_sector(&t, &descriptor(19, 2, 5), &w),
            Err(FompMatchError::Views { .. })
        ));
        assert!(matches!(
            match_panorama(&t, &t, &FompWeights::uniform(12, 2), ShiftSearch::All),
            Err(FompMatchError::Views { .. })
        ));
        let mut builder = PanoramaMapBuilder::new(18, 2, BlockPrecision::Int8);
        assert!(builder.push(vec![descriptor(12, 2, 5)]).is_err());
        builder.push(vec![t.clone()]).unwrap();
        assert!(builder.finish(FompWeights::uniform(12, 2)).is_err());
        assert!(FompWeights::new(&[0.0, 0.0], &[1.0]).is_err());
        assert!(FompWeights::new(&[1.0, f32::NAN], &[1.0]).is_err());
        assert!(FompWeights::new(&[1.0], &[-1.0, 2.0]).is_err());
    }
}
