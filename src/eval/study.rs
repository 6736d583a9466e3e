//! The recognition-quality study of `placerec eval`: the same places and queries scored under
//! different modality weightings ([`FrameTransform`]), raw, map-level centred or whitened, with
//! raw max-cosine or a hub-corrected score, over all templates or a LORS selection.
//!
//! Scores are computed from frame-level similarity matrices: a scene is a window of f consecutive
//! frames, so the cosine of two sequence features is the sum of the f aligned frame dot products
//! divided by both norms (see [`sequence_feature`](crate::features::sequence_feature)). One matrix
//! product per pair of conditions then serves every place, which keeps the study cheap enough to run
//! by default. Latency is not measured here; the method rows of the protocol measure it.
//!
//! Margin: the best place's lead over the best place *outside the ground-truth tolerance of the best
//! place*. On a route sampled every frame, the runner-up is usually the neighbouring frame, which is
//! the same physical place; in the service places are distinct, and this is the margin that mirrors it.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use serde::{Deserialize, Serialize};

use super::metrics::{evaluate, Metrics, QueryOutcome, Tolerance};
use crate::features::{FrameTransform, Whitening, WhiteningConfig};

/// Frames of every used condition (training conditions first, the query condition last), each
/// the equal-weight concatenation of the study's modalities.
pub struct StudyData<'a> {
    pub frames: &'a [Vec<Vec<f32>>],
    pub places: usize,
    pub stride: usize,
    pub seq_len: usize,
    /// Number of training conditions (the query condition is index `train`).
    pub train: usize,
    pub tolerance: Tolerance,
}

/// How a place's score is formed from its templates' cosines.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scoring {
    /// Max cosine over the place's templates (Eq. 2).
    MaxCosine,
    /// Max over templates of `cos - (r_t + r_q) / 2`, where `r_t` is the mean of the template's
    /// `k` highest cosines to other places' templates and `r_q` the query's mean of its `k` highest
    /// cosines over the map: a template that is close to everything ("hub") must beat its usual
    /// level to win.
    HubCorrected { k: usize },
    /// Max over templates of `(cos - mu_t) / sigma_t`, with `mu_t`, `sigma_t` the mean and standard
    /// deviation of the template's cosines to other places' templates: each template's score is
    /// read relative to how it scores against impostors, whatever its condition.
    Standardised,
    /// Like [`Scoring::HubCorrected`], with `r` the mean of the `k` best *place* scores (each
    /// place's max cosine) instead of the `k` best templates.
    HubPlaces { k: usize },
    /// `cos - (r_t + r_q) / 2` with `r` the cosine to the map's mean template direction: hubs
    /// lie near the centre of the data, and this needs one vector, not a neighbour search.
    MeanProximity,
}

/// One scored query: ranked places (best first, top 5) and the margin of the best.
#[derive(Clone, Debug)]
pub struct Scored {
    pub outcome: QueryOutcome,
    pub margin: f32,
}

/// Similarities between the frames of two conditions, rows `a`, columns `b`.
fn frame_similarities(a: &[Vec<f32>], b: &[Vec<f32>]) -> Mat<f32> {
    let dim = a.first().map_or(0, Vec::len);
    let am = Mat::<f32>::from_fn(a.len(), dim, |i, j| a[i].get(j).copied().unwrap_or(0.0));
    let bm = Mat::<f32>::from_fn(b.len(), dim, |i, j| b[i].get(j).copied().unwrap_or(0.0));
    let mut out = Mat::<f32>::zeros(a.len(), b.len());
    matmul(
        out.as_mut(),
        Accum::Replace,
        am.as_ref(),
        bm.transpose(),
        1.0,
        Par::rayon(0),
    );
    out
}

/// The transformed frames of every condition.
pub fn transform_frames(
    data: &StudyData<'_>,
    transform: &FrameTransform,
) -> Result<Vec<Vec<Vec<f32>>>, crate::features::FusionError> {
    data.frames
        .iter()
        .map(|condition| {
            condition
                .iter()
                .map(|frame| {
                    if frame.is_empty() {
                        Ok(Vec::new())
                    } else {
                        transform.apply(frame)
                    }
                })
                .collect()
        })
        .collect()
}

/// Sequence cosines between the places of condition `a` (rows) and `b` (columns).
fn place_similarities(
    frames: &[Vec<Vec<f32>>],
    a: usize,
    b: usize,
    data: &StudyData<'_>,
) -> Vec<Vec<f32>> {
    let used = (data.places - 1) * data.stride + data.seq_len;
    let fa: Vec<Vec<f32>> = frames[a][..used].to_vec();
    let fb: Vec<Vec<f32>> = frames[b][..used].to_vec();
    let sim = frame_similarities(&fa, &fb);
    let norms = |f: &[Vec<f32>]| -> Vec<f64> {
        (0..data.places)
            .map(|p| {
                let start = p * data.stride;
                f[start..start + data.seq_len]
                    .iter()
                    .map(|v| {
                        let n: f64 = v.iter().map(|&x| f64::from(x) * f64::from(x)).sum();
                        if n > 0.0 {
                            1.0
                        } else {
                            0.0
                        }
                    })
                    .sum::<f64>()
                    / data.seq_len as f64
            })
            .map(f64::sqrt)
            .collect()
    };
    let (na, nb) = (norms(&fa), norms(&fb));
    (0..data.places)
        .map(|pa| {
            (0..data.places)
                .map(|pb| {
                    let mut s = 0.0f64;
                    for k in 0..data.seq_len {
                        s += f64::from(sim[(pa * data.stride + k, pb * data.stride + k)]);
                    }
                    let denom = na[pa] * nb[pb] * data.seq_len as f64;
                    if denom > 0.0 {
                        (s / denom) as f32
                    } else {
                        0.0
                    }
                })
                .collect()
        })
        .collect()
}

/// All place-level similarity tables a study variant needs: `train_train[c1][c2]` and
/// `query_train[c]` (query places x training places).
pub struct Similarities {
    pub train_train: Vec<Vec<Vec<Vec<f32>>>>,
    pub query_train: Vec<Vec<Vec<f32>>>,
}

/// Computes the tables for transformed `frames`.
pub fn similarities(frames: &[Vec<Vec<f32>>], data: &StudyData<'_>) -> Similarities {
    let s = data.train;
    let mut train_train: Vec<Vec<Vec<Vec<f32>>>> = vec![vec![Vec::new(); s]; s];
    // Each unordered pair once; the other order is its transpose.
    let pairs: Vec<(usize, usize)> = (0..s).flat_map(|a| (a..s).map(move |b| (a, b))).collect();
    for (c1, c2) in pairs {
        let table = place_similarities(frames, c1, c2, data);
        if c1 != c2 {
            let transposed = (0..data.places)
                .map(|i| (0..data.places).map(|j| table[j][i]).collect())
                .collect();
            train_train[c2][c1] = transposed;
        }
        train_train[c1][c2] = table;
    }
    let query_train = (0..s)
        .map(|c| place_similarities(frames, s, c, data))
        .collect();
    Similarities {
        train_train,
        query_train,
    }
}

/// Per template (place, condition): its offset and scale under `scoring` (`None` for raw cosine).
fn template_hubness(
    sims: &Similarities,
    templates: &[(usize, usize)],
    scoring: Scoring,
    data: &StudyData<'_>,
) -> Option<Vec<(f32, f32)>> {
    let mean_norm = match scoring {
        Scoring::MaxCosine => return None,
        Scoring::MeanProximity => Some(mean_template_norm(sims, templates)),
        _ => None,
    };
    Some(
        templates
            .iter()
            .map(|&(p, c)| {
                let cos_to = |&(q, c2): &(usize, usize)| sims.train_train[c][c2][p][q];
                match scoring {
                    Scoring::HubCorrected { k } => {
                        let mut values: Vec<f32> = templates
                            .iter()
                            .filter(|&&(q, _)| !data.tolerance.is_correct(p, q))
                            .map(cos_to)
                            .collect();
                        (top_k_mean(&mut values, k), 1.0)
                    }
                    Scoring::HubPlaces { k } => {
                        let mut best = vec![f32::NEG_INFINITY; data.places];
                        for t in templates {
                            if !data.tolerance.is_correct(p, t.0) {
                                best[t.0] = best[t.0].max(cos_to(t));
                            }
                        }
                        let mut values: Vec<f32> =
                            best.into_iter().filter(|v| v.is_finite()).collect();
                        (top_k_mean(&mut values, k), 1.0)
                    }
                    Scoring::MeanProximity => {
                        let sum: f64 = templates.iter().map(|t| f64::from(cos_to(t))).sum();
                        let mean = sum / templates.len().max(1) as f64;
                        ((mean / mean_norm.unwrap_or(1.0)) as f32, 1.0)
                    }
                    _ => {
                        let values: Vec<f32> = templates
                            .iter()
                            .filter(|&&(q, _)| !data.tolerance.is_correct(p, q))
                            .map(cos_to)
                            .collect();
                        let n = values.len().max(1) as f64;
                        let mean = values.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
                        let var = values
                            .iter()
                            .map(|&v| (f64::from(v) - mean).powi(2))
                            .sum::<f64>()
                            / n;
                        (mean as f32, var.sqrt().max(1e-6) as f32)
                    }
                }
            })
            .collect(),
    )
}

/// |mean template| from the pairwise cosines: |mu|^2 is the mean of all pairwise dot products.
fn mean_template_norm(sims: &Similarities, templates: &[(usize, usize)]) -> f64 {
    let mut sum = 0.0f64;
    for &(p, c) in templates {
        for &(q, c2) in templates {
            sum += f64::from(sims.train_train[c][c2][p][q]);
        }
    }
    let n = templates.len().max(1) as f64;
    (sum / (n * n)).max(1e-12).sqrt()
}

fn top_k_mean(values: &mut [f32], k: usize) -> f32 {
    if values.is_empty() || k == 0 {
        return 0.0;
    }
    let k = k.min(values.len());
    values.select_nth_unstable_by(k - 1, |a, b| b.total_cmp(a));
    values[..k].iter().sum::<f32>() / k as f32
}

/// Ranks places for one query from its cosine to each template (`cos[i]` for `templates[i]`).
#[allow(clippy::too_many_arguments)]
fn rank(
    cos: &[f32],
    templates: &[(usize, usize)],
    hub: Option<&[(f32, f32)]>,
    scoring: Scoring,
    mean_norm: f64,
    truth: usize,
    data: &StudyData<'_>,
) -> Scored {
    let kept = || cos.iter().copied();
    let r_q = match scoring {
        Scoring::HubCorrected { k } => top_k_mean(&mut kept().collect::<Vec<_>>(), k),
        Scoring::HubPlaces { k } => {
            let mut best = vec![f32::NEG_INFINITY; data.places];
            for (i, &(p, _)) in templates.iter().enumerate() {
                best[p] = best[p].max(cos[i]);
            }
            let mut values: Vec<f32> = best.into_iter().filter(|v| v.is_finite()).collect();
            top_k_mean(&mut values, k)
        }
        Scoring::MeanProximity => {
            let n = kept().count().max(1) as f64;
            (kept().map(f64::from).sum::<f64>() / n / mean_norm) as f32
        }
        _ => 0.0,
    };
    let mut best = vec![f32::NEG_INFINITY; data.places];
    for (i, &(p, _)) in templates.iter().enumerate() {
        let score = match (scoring, hub) {
            (Scoring::Standardised, Some(h)) => (cos[i] - h[i].0) / h[i].1,
            (Scoring::MaxCosine, _) | (_, None) => cos[i],
            (_, Some(h)) => cos[i] - 0.5 * (h[i].0 + r_q),
        };
        if score > best[p] {
            best[p] = score;
        }
    }
    let mut order: Vec<usize> = (0..data.places)
        .filter(|&p| best[p] > f32::NEG_INFINITY)
        .collect();
    order.sort_by(|&a, &b| best[b].total_cmp(&best[a]).then(a.cmp(&b)));
    let margin = match order.first() {
        Some(&top) => {
            let rival = order
                .iter()
                .find(|&&p| !data.tolerance.is_correct(top, p))
                .map(|&p| best[p]);
            match rival {
                Some(r) => best[top] - r,
                None => best[top],
            }
        }
        None => 0.0,
    };
    Scored {
        outcome: QueryOutcome {
            truth,
            ranked: order.iter().take(5).map(|&p| (p, best[p])).collect(),
        },
        margin,
    }
}

/// The query condition's answers against `templates`.
pub fn score_queries(
    sims: &Similarities,
    templates: &[(usize, usize)],
    scoring: Scoring,
    data: &StudyData<'_>,
) -> Vec<Scored> {
    let hub = template_hubness(sims, templates, scoring, data);
    let mean_norm = if scoring == Scoring::MeanProximity {
        mean_template_norm(sims, templates)
    } else {
        1.0
    };
    (0..data.places)
        .map(|q| {
            let cos: Vec<f32> = templates
                .iter()
                .map(|&(p, c)| sims.query_train[c][q][p])
                .collect();
            rank(&cos, templates, hub.as_deref(), scoring, mean_norm, q, data)
        })
        .collect()
}

/// How many leave-one-out calibration samples the map of `templates` offers: its templates of
/// places that keep at least two.
fn leave_one_out_candidates(templates: &[(usize, usize)], places: usize) -> usize {
    let mut per_place = vec![0usize; places];
    for &(p, _) in templates {
        per_place[p] += 1;
    }
    per_place.iter().filter(|&&n| n >= 2).sum()
}

/// Metrics of scored queries.
pub fn metrics_of(scored: &[Scored], tolerance: Tolerance) -> Metrics {
    let outcomes: Vec<QueryOutcome> = scored.iter().map(|s| s.outcome.clone()).collect();
    evaluate(&outcomes, tolerance)
}

/// One row of the study.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StudyRow {
    pub name: String,
    /// "descriptor" (one modality alone), "concat" (equal weights), "sral" or "sral_places".
    pub family: String,
    /// omega per modality name.
    pub weights: Vec<(String, f64)>,
    /// Map-level mean-centering per modality.
    pub centered: bool,
    /// Map-level PCA whitening with shrinkage ([`Whitening`], default [`WhiteningConfig`]) of the
    /// weighted frames, fitted on the training conditions' frames.
    #[serde(default)]
    pub whitened: bool,
    /// The whitening is of the within-place scatter ([`Whitening::fit_within`]).
    #[serde(default)]
    pub within_place: bool,
    pub scoring: Scoring,
    /// "all" or "lors gamma=G".
    pub selection: String,
    pub templates_kept: usize,
    pub kept_percent: f64,
    pub metrics: Metrics,
    /// Leave-one-out calibration samples this map would offer (templates of places keeping two or
    /// more; 0 with one training condition). The service row fits the calibration itself.
    pub loo_samples: usize,
}

/// Map-level normalisation of the weighted frames, fitted on the training conditions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Normalisation {
    Raw,
    /// Each modality block minus the map's mean block (see [`FrameTransform::fit_means`]).
    Centered,
    /// PCA whitening with shrinkage of the whole weighted frame.
    Whitened,
    /// Whitening of the within-place scatter: the frames of one place under the training
    /// conditions minus their mean ([`Whitening::fit_within`]).
    WithinWhitened,
}

impl Normalisation {
    fn suffix(self) -> &'static str {
        match self {
            Normalisation::Raw => "",
            Normalisation::Centered => ", centered",
            Normalisation::Whitened => ", whitened",
            Normalisation::WithinWhitened => ", within-place whitened",
        }
    }
}

/// The frames whitened by a [`Whitening`] fitted on the training conditions' used frames (the
/// query condition is never seen by the fit); unused (empty) frames stay empty.
fn whiten_frames(
    frames: &[Vec<Vec<f32>>],
    data: &StudyData<'_>,
    within_place: bool,
) -> Result<Vec<Vec<Vec<f32>>>, super::EvalError> {
    let used = (data.places - 1) * data.stride + data.seq_len;
    let cfg = WhiteningConfig::default();
    let whitening = if within_place {
        // Frame i of every training condition shows the same place (the dataset's alignment).
        let groups: Vec<Vec<&[f32]>> = (0..used)
            .map(|i| {
                frames[..data.train]
                    .iter()
                    .map(|c| c[i].as_slice())
                    .filter(|f| !f.is_empty())
                    .collect()
            })
            .collect();
        Whitening::fit_within(&groups, &cfg)
    } else {
        let training: Vec<&[f32]> = frames[..data.train]
            .iter()
            .flat_map(|c| c[..used].iter().map(Vec::as_slice))
            .filter(|f| !f.is_empty())
            .collect();
        Whitening::fit(&training, &cfg)
    }
    .map_err(|e| super::EvalError::Invalid(format!("whitening: {e}")))?;
    frames
        .iter()
        .map(|condition| {
            let present: Vec<&[f32]> = condition
                .iter()
                .filter(|f| !f.is_empty())
                .map(Vec::as_slice)
                .collect();
            let mut whitened = whitening
                .apply_all(&present)
                .ok_or_else(|| super::EvalError::Invalid("whitening: frame length".into()))?
                .into_iter();
            Ok(condition
                .iter()
                .map(|f| {
                    if f.is_empty() {
                        Vec::new()
                    } else {
                        whitened.next().unwrap_or_default()
                    }
                })
                .collect())
        })
        .collect()
}

/// A weighting of the study's modalities to try.
#[derive(Clone, Debug)]
pub struct Weighting {
    pub name: String,
    pub family: String,
    pub weights: Vec<f64>,
}

/// The study's settings and results.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StudyReport {
    pub modalities: Vec<String>,
    pub frame_len: usize,
    pub hub_k: usize,
    pub rows: Vec<StudyRow>,
    pub notes: Vec<String>,
}

/// Runs every weighting x centering x selection x scoring combination.
pub fn run_study(
    data: &StudyData<'_>,
    base: &FrameTransform,
    weightings: &[Weighting],
    gammas: &[f64],
    lambda: f64,
    hub_k: usize,
) -> Result<StudyReport, super::EvalError> {
    use crate::solve::{solve_lors, LorsParams};
    let invalid = |e: crate::features::FusionError| super::EvalError::Invalid(e.to_string());
    let s = data.train;
    let total = data.places * s;
    let mut rows = Vec::new();
    let mut notes: Vec<String> = Vec::new();
    for weighting in weightings {
        for normalisation in [
            Normalisation::Raw,
            Normalisation::Centered,
            Normalisation::Whitened,
            Normalisation::WithinWhitened,
        ] {
            let centered = normalisation == Normalisation::Centered;
            let mut transform = base
                .clone()
                .with_weights(&weighting.weights)
                .map_err(invalid)?;
            if centered {
                let used = (data.places - 1) * data.stride + data.seq_len;
                let means = transform
                    .fit_means(
                        data.frames[..s]
                            .iter()
                            .flat_map(|c| c[..used].iter().map(Vec::as_slice)),
                    )
                    .map_err(invalid)?;
                transform = transform.with_means(Some(means)).map_err(invalid)?;
            }
            let mut frames = transform_frames(data, &transform).map_err(invalid)?;
            match normalisation {
                Normalisation::Whitened => frames = whiten_frames(&frames, data, false)?,
                Normalisation::WithinWhitened if s < 2 => {
                    // One condition per place: no within-place change to learn from.
                    if !notes.iter().any(|n: &String| n.starts_with("within-place")) {
                        notes.push(
                            "within-place whitening: not applicable with one training condition \
                             (no place is seen twice); no rows"
                                .into(),
                        );
                    }
                    continue;
                }
                Normalisation::WithinWhitened => frames = whiten_frames(&frames, data, true)?,
                _ => {}
            }
            let sims = similarities(&frames, data);
            let mut selections: Vec<(String, Vec<(usize, usize)>)> = vec![(
                "all".into(),
                (0..data.places)
                    .flat_map(|p| (0..s).map(move |c| (p, c)))
                    .collect(),
            )];
            if s > 1 {
                let params = LorsParams {
                    lambda,
                    ..LorsParams::default()
                };
                let mut picks: Vec<Vec<(usize, usize)>> = vec![Vec::new(); gammas.len()];
                // The same share of templates for every place: the top-rho 3/4 (at least one).
                // Coverage-of-rho selection keeps more templates for some places than others,
                // and max-over-templates then favours the places that kept more.
                let top_share = (s * 3).div_ceil(4).max(1);
                let mut top: Vec<(usize, usize)> = Vec::new();
                for p in 0..data.places {
                    let columns: Vec<Vec<f32>> = (0..s)
                        .map(|c| {
                            let start = p * data.stride;
                            crate::features::sequence_feature(
                                &frames[c][start..start + data.seq_len],
                            )
                        })
                        .collect::<Result<_, _>>()?;
                    let refs: Vec<&[f32]> = columns.iter().map(Vec::as_slice).collect();
                    let solution = solve_lors(&refs, &params)
                        .map_err(|source| super::EvalError::Lors { place: p, source })?;
                    let mut ranked: Vec<usize> = (0..s).collect();
                    ranked.sort_by(|&a, &b| {
                        solution.rho[b].total_cmp(&solution.rho[a]).then(a.cmp(&b))
                    });
                    top.extend(ranked[..top_share].iter().map(|&c| (p, c)));
                    for (g, &gamma) in gammas.iter().enumerate() {
                        let kept = solution
                            .select_templates(gamma)
                            .map_err(|source| super::EvalError::Lors { place: p, source })?;
                        picks[g].extend(kept.into_iter().map(|c| (p, c)));
                    }
                }
                for (g, &gamma) in gammas.iter().enumerate() {
                    selections.push((format!("lors gamma={gamma}"), std::mem::take(&mut picks[g])));
                }
                selections.push((format!("lors top {top_share} of {s}"), top));
            }
            for (selection, templates) in &selections {
                for scoring in [
                    Scoring::MaxCosine,
                    Scoring::HubCorrected { k: hub_k },
                    Scoring::Standardised,
                    Scoring::HubPlaces { k: hub_k },
                    Scoring::MeanProximity,
                ] {
                    let scored = score_queries(&sims, templates, scoring, data);
                    let loo = leave_one_out_candidates(templates, data.places);
                    let label = match scoring {
                        Scoring::MaxCosine => "max cosine".to_string(),
                        Scoring::HubCorrected { k } => format!("hub-corrected k={k}"),
                        Scoring::Standardised => "standardised".to_string(),
                        Scoring::HubPlaces { k } => format!("hub-corrected places k={k}"),
                        Scoring::MeanProximity => "mean-proximity".to_string(),
                    };
                    rows.push(StudyRow {
                        name: format!(
                            "{}{}, {selection}, {label}",
                            weighting.name,
                            normalisation.suffix()
                        ),
                        family: weighting.family.clone(),
                        weights: base
                            .kinds
                            .iter()
                            .map(|k| k.to_string())
                            .zip(transform.weights.iter().copied())
                            .collect(),
                        centered,
                        whitened: matches!(
                            normalisation,
                            Normalisation::Whitened | Normalisation::WithinWhitened
                        ),
                        within_place: normalisation == Normalisation::WithinWhitened,
                        scoring,
                        selection: selection.clone(),
                        templates_kept: templates.len(),
                        kept_percent: 100.0 * templates.len() as f64 / total.max(1) as f64,
                        metrics: metrics_of(&scored, data.tolerance),
                        loo_samples: loo,
                    });
                }
            }
        }
    }
    Ok(StudyReport {
        modalities: base.kinds.iter().map(|k| k.to_string()).collect(),
        frame_len: base.frame_len(),
        hub_k,
        rows,
        notes,
    })
}
