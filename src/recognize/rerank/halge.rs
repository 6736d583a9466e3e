//! HALGE as a re-ranker: per place, a graph over its templates (holistic nodes) and the landmark
//! crops of their frames, the projection of Eq. (1) learned on it ([`crate::solve::halge`]), and
//! a query scored by the best cosine between its projection and the templates' projections.
//!
//! Edges: every two templates of the place (the same place, seen in different conditions or
//! scenes); two landmark crops of different templates that are the same landmark, i.e. have the
//! same label and overlapping boxes in their (aligned) frames; optionally each crop and the
//! template it came from (the spatial edge, weight alpha).
//!
//! Span ([`HalgeSpan`]). `Templates` (the default) restricts W to the span of the place's
//! templates, so a query's projection A^T (T^T q) needs only its cosines with the templates, which
//! the first stage has already computed, and a place stores A and its templates' projections:
//! (templates x r) x 2 floats. `Nodes` is the paper's span (templates and landmarks): a query
//! then also needs its dot products with every landmark crop, so the crops' descriptors are
//! stored too. The eval measures both.

use serde::{Deserialize, Serialize};

use crate::features::LandmarkBox;
use crate::solve::halge::{solve_halge, HalgeEdge, HalgeError, HalgeParams, HalgeSolution};
use faer::Mat;

/// Spatial edges are off by default: without them the templates and each landmark's crops form
/// separate groups, which is the paper's graph ("same landmark / same place").
pub const DEFAULT_SPATIAL_ALPHA: f64 = 0.0;
/// Two boxes (in frame-relative coordinates) with this IoU and the same label are the same
/// landmark seen in two conditions of an aligned place.
pub const DEFAULT_MIN_IOU: f32 = 0.3;

/// Which vectors W may combine.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HalgeSpan {
    /// The place's templates only: no extra dot product at query time.
    #[default]
    Templates,
    /// Templates and landmark crops (the paper's W = X A): one extra dot per stored crop.
    Nodes,
}

/// How a place's HALGE model is built.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct HalgeConfig {
    pub params: HalgeParams,
    pub span: HalgeSpan,
    /// Weight of the edge between a crop and its own template; 0 turns spatial edges off.
    pub spatial_alpha: f64,
    pub min_iou: f32,
    /// Subtract the map's mean descriptor from every node and query (then renormalise) before
    /// the projection is learned and applied; see [`HalgePlace::fit`].
    pub center: bool,
}

/// The re-ranker's ridge on HALGE's constraint (the solver's default, 0, is Eq. 1 exactly): with a
/// few templates per place and d in the thousands, the unregularised projection fits the nodes
/// and scores queries by noise (docs/eval, "HALGE").
pub const DEFAULT_RIDGE: f64 = 1.0;

impl Default for HalgeConfig {
    fn default() -> Self {
        HalgeConfig {
            params: HalgeParams {
                ridge: DEFAULT_RIDGE,
                ..HalgeParams::default()
            },
            span: HalgeSpan::default(),
            spatial_alpha: DEFAULT_SPATIAL_ALPHA,
            min_iou: DEFAULT_MIN_IOU,
            center: true,
        }
    }
}

/// A landmark crop of one of the place's templates.
#[derive(Clone, Debug)]
pub struct LandmarkNode<'a> {
    /// Its descriptor, in the templates' space (unit length).
    pub descriptor: &'a [f32],
    /// Which template (index into the place's templates) it was cropped from.
    pub template: usize,
    /// Its box relative to the frame (x, y, w, h in [0, 1]) and label: what decides which crops
    /// of other templates are the same landmark.
    pub bbox: LandmarkBox,
}

/// A landmark crop as the re-rank code keeps it: the template it was cut from, its frame-relative
/// box, its descriptor in the templates' space.
pub type Crop = (usize, LandmarkBox, Vec<f32>);

/// The graph nodes of `crops`.
pub fn landmark_nodes(crops: &[Crop]) -> Vec<LandmarkNode<'_>> {
    crops
        .iter()
        .map(|(template, bbox, descriptor)| LandmarkNode {
            descriptor,
            template: *template,
            bbox: bbox.clone(),
        })
        .collect()
}

/// Why a place has no HALGE model.
#[derive(thiserror::Error, Debug, Clone, PartialEq)]
pub enum HalgeFitError {
    #[error(transparent)]
    Solve(#[from] HalgeError),
    #[error("template {index} has {got} values, expected {expected}")]
    Mismatched {
        index: usize,
        expected: usize,
        got: usize,
    },
    #[error("landmark {index} names template {template}, but the place has {templates}")]
    NoSuchTemplate {
        index: usize,
        template: usize,
        templates: usize,
    },
}

/// A place's learned projection, ready to score queries.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HalgePlace {
    /// Dimension r of the projection.
    pub rank: usize,
    /// Number of templates (the query cosines it expects).
    pub templates: usize,
    /// A, (templates [+ landmarks]) x rank, row-major.
    pub a: Vec<f32>,
    /// The templates' projections, unit length, templates x rank.
    pub projected: Vec<f32>,
    /// `Nodes` span: the landmark descriptors, landmarks x dim, row-major (empty otherwise).
    pub landmarks: Vec<f32>,
    pub dim: usize,
    /// Centering: per template, its dot product with the map mean and its centred norm; and the
    /// map mean's squared norm (empty / 0 without centering).
    pub template_mean_dots: Vec<f32>,
    pub template_centred_norms: Vec<f32>,
    /// `Nodes` span with centering: each stored (centred) crop's dot product with the mean.
    pub landmark_mean_dots: Vec<f32>,
    pub mean_sq: f32,
    pub centred: bool,
    /// Objective at the start and the end, and the reweighting steps taken.
    pub objective_start: f64,
    pub objective_end: f64,
    pub iterations: usize,
}

/// A frame descriptor as a sequence feature of `f` frames with only frame `slot` set (unit): a
/// landmark crop of a template's middle frame, so that its dot product with a template is the
/// middle frames' cosine, scaled as the template's.
pub fn embed_in_slot(descriptor: &[f32], slot: usize, f: usize) -> Vec<f32> {
    let d = descriptor.len();
    let mut out = vec![0.0; d * f];
    out[slot * d..(slot + 1) * d].copy_from_slice(descriptor);
    let norm = out.iter().map(|v| v * v).sum::<f32>().sqrt();
    if norm > 0.0 {
        out.iter_mut().for_each(|v| *v /= norm);
    }
    out
}

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum()
}

/// The graph's edges: templates pairwise; same-landmark crops of different templates; optional
/// crop-template spatial edges. Node order: templates, then landmarks.
pub fn graph_edges(
    templates: usize,
    landmarks: &[LandmarkNode<'_>],
    config: &HalgeConfig,
) -> Vec<HalgeEdge> {
    let mut edges = Vec::new();
    for i in 0..templates {
        for j in i + 1..templates {
            edges.push(HalgeEdge::new(i, j, 1.0));
        }
    }
    for (a, la) in landmarks.iter().enumerate() {
        for (b, lb) in landmarks.iter().enumerate().skip(a + 1) {
            if la.template != lb.template
                && la.bbox.label == lb.bbox.label
                && la.bbox.iou(&lb.bbox) >= config.min_iou
            {
                edges.push(HalgeEdge::new(templates + a, templates + b, 1.0));
            }
        }
        if config.spatial_alpha > 0.0 {
            edges.push(HalgeEdge::new(
                la.template,
                templates + a,
                config.spatial_alpha,
            ));
        }
    }
    edges
}

impl HalgePlace {
    /// Learns the place's projection from its templates (unit descriptors) and landmark crops.
    ///
    /// With `config.center` and a map mean, every node is replaced by (x - mean) / ||x - mean||:
    /// image descriptors share a large common component (every HOG has the same mean gradient
    /// profile), and a projection that pulls a place's nodes together would otherwise keep exactly
    /// that component, in which every image of every place agrees. A query is centred alike at
    /// score time from its cosines, its dot product with the mean and the stored per-template
    /// numbers, so the templates span still needs no extra dot per place.
    pub fn fit(
        templates: &[&[f32]],
        landmarks: &[LandmarkNode<'_>],
        config: &HalgeConfig,
        map_mean: Option<&[f32]>,
    ) -> Result<HalgePlace, HalgeFitError> {
        let dim = templates.first().map_or(0, |t| t.len());
        let mean = map_mean.filter(|_| config.center);
        if let Some(m) = mean {
            if m.len() != dim {
                return Err(HalgeFitError::Mismatched {
                    index: usize::MAX,
                    expected: dim,
                    got: m.len(),
                });
            }
        }
        let centre = |x: &[f32]| -> Vec<f32> {
            match mean {
                None => x.to_vec(),
                Some(m) => {
                    let mut v: Vec<f32> = x.iter().zip(m).map(|(a, b)| a - b).collect();
                    let n = v.iter().map(|a| a * a).sum::<f32>().sqrt();
                    if n > 0.0 {
                        v.iter_mut().for_each(|a| *a /= n);
                    }
                    v
                }
            }
        };
        let owned: Vec<Vec<f32>> = templates
            .iter()
            .copied()
            .chain(landmarks.iter().map(|l| l.descriptor))
            .map(centre)
            .collect();
        let nodes: Vec<&[f32]> = owned.iter().map(|v| v.as_slice()).collect();
        for (index, node) in nodes.iter().enumerate() {
            if node.len() != dim || (index < templates.len() && templates[index].len() != dim) {
                return Err(HalgeFitError::Mismatched {
                    index,
                    expected: dim,
                    got: node.len(),
                });
            }
        }
        for (index, l) in landmarks.iter().enumerate() {
            if l.template >= templates.len() {
                return Err(HalgeFitError::NoSuchTemplate {
                    index,
                    template: l.template,
                    templates: templates.len(),
                });
            }
        }
        let basis: &[&[f32]] = match config.span {
            HalgeSpan::Templates => &nodes[..templates.len()],
            HalgeSpan::Nodes => &nodes,
        };
        let coords = Mat::from_fn(basis.len(), nodes.len(), |i, j| dot(basis[i], nodes[j]));
        let edges = graph_edges(templates.len(), landmarks, config);
        let solution = solve_halge(coords.as_ref(), &edges, &config.params)?;
        let projected = template_projections(&solution, &coords, templates.len());
        let (template_mean_dots, template_centred_norms, mean_sq) = match mean {
            None => (Vec::new(), Vec::new(), 0.0),
            Some(m) => {
                let mean_sq = dot(m, m);
                let dots: Vec<f64> = templates.iter().map(|t| dot(t, m)).collect();
                let norms = templates
                    .iter()
                    .zip(&dots)
                    .map(|(t, &tm)| (dot(t, t) - 2.0 * tm + mean_sq).max(0.0).sqrt() as f32)
                    .collect();
                (
                    dots.iter().map(|&v| v as f32).collect(),
                    norms,
                    mean_sq as f32,
                )
            }
        };
        Ok(HalgePlace {
            rank: solution.rank,
            templates: templates.len(),
            a: solution.a.iter().map(|&v| v as f32).collect(),
            projected,
            landmarks: match config.span {
                HalgeSpan::Templates => Vec::new(),
                HalgeSpan::Nodes => owned[templates.len()..]
                    .iter()
                    .flat_map(|l| l.iter().copied())
                    .collect(),
            },
            dim,
            landmark_mean_dots: match (config.span, mean) {
                (HalgeSpan::Nodes, Some(m)) => owned[templates.len()..]
                    .iter()
                    .map(|l| dot(l, m) as f32)
                    .collect(),
                _ => Vec::new(),
            },
            template_mean_dots,
            template_centred_norms,
            mean_sq,
            centred: mean.is_some(),
            objective_start: solution.objective.first().copied().unwrap_or(f64::NAN),
            objective_end: solution.final_objective(),
            iterations: solution.iterations,
        })
    }

    /// The place's score for a query: the best cosine between the query's projection and a
    /// template's. `template_cosines` are the query's cosines with the place's templates (in fit
    /// order); `query_mean_dot` is its dot product with the map mean (read only when the model is
    /// centred); `query` (its descriptor) is read only in the `Nodes` span, for the crops.
    pub fn score(&self, template_cosines: &[f32], query_mean_dot: f32, query: &[f32]) -> f32 {
        let r = self.rank;
        let mut y = vec![0.0f32; r];
        // ||q - mean|| for a unit query.
        let query_norm = if self.centred {
            (1.0 - 2.0 * query_mean_dot + self.mean_sq).max(0.0).sqrt()
        } else {
            1.0
        };
        if query_norm <= 0.0 {
            return 0.0;
        }
        let centred_cosines = template_cosines
            .iter()
            .take(self.templates)
            .enumerate()
            .map(|(j, &c)| {
                if self.centred {
                    let tm = self.template_mean_dots.get(j).copied().unwrap_or(0.0);
                    let tn = self.template_centred_norms.get(j).copied().unwrap_or(0.0);
                    if tn > 0.0 {
                        (c - tm - query_mean_dot + self.mean_sq) / (tn * query_norm)
                    } else {
                        0.0
                    }
                } else {
                    c
                }
            });
        // Stored crops l' are centred and unit already: l'^T (q - mean) / ||q - mean||.
        let crops = self
            .landmarks
            .chunks_exact(self.dim.max(1))
            .enumerate()
            .map(|(k, l)| {
                let lq = l.iter().zip(query).map(|(&a, &b)| a * b).sum::<f32>();
                let lm = self.landmark_mean_dots.get(k).copied().unwrap_or(0.0);
                (lq - lm) / query_norm
            });
        let coords = centred_cosines.chain(crops);
        for (row, c) in self.a.chunks_exact(r.max(1)).zip(coords) {
            for (out, &a) in y.iter_mut().zip(row) {
                *out += a * c;
            }
        }
        let norm = y.iter().map(|v| v * v).sum::<f32>().sqrt();
        if norm <= 0.0 || !norm.is_finite() {
            return 0.0;
        }
        self.projected
            .chunks_exact(r.max(1))
            .map(|t| t.iter().zip(&y).map(|(a, b)| a * b).sum::<f32>() / norm)
            .fold(f32::NEG_INFINITY, f32::max)
    }

    /// Bytes this model keeps in memory (f32 values).
    pub fn bytes(&self) -> usize {
        4 * (self.a.len()
            + self.projected.len()
            + self.landmarks.len()
            + self.template_mean_dots.len()
            + self.template_centred_norms.len()
            + self.landmark_mean_dots.len()
            + 1)
    }
}

fn template_projections(solution: &HalgeSolution, coords: &Mat<f64>, templates: usize) -> Vec<f32> {
    let r = solution.rank;
    let mut out = Vec::with_capacity(templates * r);
    for j in 0..templates {
        let column: Vec<f64> = (0..coords.nrows()).map(|i| coords[(i, j)]).collect();
        let y = solution.project(&column);
        let norm = y.iter().map(|v| v * v).sum::<f64>().sqrt();
        out.extend(
            y.iter()
                .map(|v| if norm > 0.0 { (v / norm) as f32 } else { 0.0 }),
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(v: Vec<f32>) -> Vec<f32> {
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / n).collect()
    }

    /// A place seen in three conditions: a shared component plus condition-specific noise.
    fn place(seed: u32, d: usize) -> (Vec<Vec<f32>>, Vec<f32>) {
        let base: Vec<f32> = (0..d)
            .map(|i| ((i as u32 * 7 + seed * 13) % 11) as f32 - 5.0)
            .collect();
        let views = (0..3)
            .map(|c| {
                unit(
                    base.iter()
                        .enumerate()
                        .map(|(i, &b)| {
                            b + 3.0 * (((i * 31 + c * 17 + seed as usize) % 7) as f32 - 3.0)
                        })
                        .collect(),
                )
            })
            .collect();
        (views, unit(base))
    }

    #[test]
    fn the_templates_span_scores_from_cosines_alone_and_is_small() {
        let (views, _) = place(1, 64);
        let refs: Vec<&[f32]> = views.iter().map(|v| v.as_slice()).collect();
        let model = HalgePlace::fit(&refs, &[], &HalgeConfig::default(), None).unwrap();
        assert!(model.landmarks.is_empty());
        assert!(model.rank >= 1 && model.rank <= 3);
        assert_eq!(model.bytes(), 4 * (2 * 3 * model.rank + 1));
        // A template scores its own place at 1: its projection is one of the stored ones.
        let cosines: Vec<f32> = refs.iter().map(|t| dot(t, refs[0]) as f32).collect();
        assert!((model.score(&cosines, 0.0, refs[0]) - 1.0).abs() < 1e-4);
        assert!(model.objective_end <= model.objective_start);
        // Centred on a map mean, from cosines alone: still 1 for a template, and the same score
        // as projecting the explicitly centred query.
        let mean: Vec<f32> = (0..64).map(|i| 0.05 * ((i % 5) as f32 - 2.0)).collect();
        let centred = HalgePlace::fit(&refs, &[], &HalgeConfig::default(), Some(&mean)).unwrap();
        assert!(centred.centred);
        let qm = dot(refs[0], &mean) as f32;
        assert!((centred.score(&cosines, qm, refs[0]) - 1.0).abs() < 1e-4);
        let other = place(9, 64).1;
        let other_cos: Vec<f32> = refs.iter().map(|t| dot(t, &other) as f32).collect();
        let uncentred_score = model.score(&other_cos, 0.0, &other);
        let centred_score = centred.score(&other_cos, dot(&other, &mean) as f32, &other);
        assert!(centred_score.is_finite() && uncentred_score.is_finite());
        let nodes_config = HalgeConfig {
            span: HalgeSpan::Nodes,
            ..HalgeConfig::default()
        };
        let via_nodes = HalgePlace::fit(&refs, &[], &nodes_config, Some(&mean)).unwrap();
        assert!(
            (via_nodes.score(&other_cos, dot(&other, &mean) as f32, &other) - centred_score).abs()
                < 1e-4
        );
    }

    #[test]
    fn landmarks_join_the_graph_by_label_and_overlap() {
        let (views, _) = place(2, 32);
        let crops: Vec<Vec<f32>> = (0..3).map(|c| place(10 + c, 32).1).collect();
        let node = |template: usize, x: f32, label: &str| LandmarkNode {
            descriptor: &crops[template],
            template,
            bbox: LandmarkBox::new(x, 0.1, 0.2, 0.2, Some(label)),
        };
        let landmarks = [
            node(0, 0.1, "sign"),
            node(1, 0.12, "sign"),
            node(2, 0.6, "sign"),
        ];
        let edges = graph_edges(3, &landmarks, &HalgeConfig::default());
        // 3 template pairs + the two overlapping signs.
        assert_eq!(edges.len(), 4);
        assert!(edges.contains(&HalgeEdge::new(3, 4, 1.0)));
        let spatial = HalgeConfig {
            spatial_alpha: 0.5,
            ..HalgeConfig::default()
        };
        assert_eq!(graph_edges(3, &landmarks, &spatial).len(), 7);
        let refs: Vec<&[f32]> = views.iter().map(|v| v.as_slice()).collect();
        let nodes = HalgePlace::fit(
            &refs,
            &landmarks,
            &HalgeConfig {
                span: HalgeSpan::Nodes,
                ..HalgeConfig::default()
            },
            None,
        )
        .unwrap();
        assert_eq!(nodes.landmarks.len(), 3 * 32);
        assert_eq!(nodes.a.len(), 6 * nodes.rank);
        let bad = [LandmarkNode {
            template: 5,
            ..landmarks[0].clone()
        }];
        assert!(matches!(
            HalgePlace::fit(&refs, &bad, &HalgeConfig::default(), None),
            Err(HalgeFitError::NoSuchTemplate { .. })
        ));
        // One template and no landmarks: no pair, no model.
        assert_eq!(
            HalgePlace::fit(&refs[..1], &[], &HalgeConfig::default(), None),
            Err(HalgeFitError::Solve(HalgeError::TooFewNodes(1)))
        );
    }
}
