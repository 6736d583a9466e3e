//! The hierarchical re-ranker, CNN-free ([`crate::features::semantic_edges`]): the paper's fine
//! stage, semantic edges matched within their class, on the first stage's shortlist.
//!
//! The paper's coarse stage (an aggregation descriptor over all places) is in the eval only: its
//! CNN-free reading ranks places near chance (docs/eval, "hierarchical"), so the service keeps its
//! own first stage as the coarse one and refines its shortlist with the edges.
//!
//! A place's model is the edges of each kept template's middle frame. With a map that has label
//! maps, edges are the borders of the static classes' regions (a template's own label map when
//! its scene has one, otherwise the map's pixel classifier's), and a query's edges come from the
//! pixel classifier's labels of its middle frame; without, every edge is a Canny border of class 0.

use std::borrow::Cow;

use image::GrayImage;
use serde::{Deserialize, Serialize};

use crate::features::pixel_classifier::PixelClassifier;
use crate::features::semantic_edges::{
    aggregate_by_class, edge_similarity, semantic_edges, EdgeConfig, SemanticEdge,
};
use crate::features::{self, Frame, HogConfig};

/// Frames wider than this are shrunk (aspect kept) before their edges are found: borders are
/// shapes, and a 640x480 phone frame has no more of them than its 160x120 copy, at a sixteenth of
/// the Canny and contour work.
pub const EDGE_WORKING_WIDTH: u32 = 160;

/// A frame (and its label map) at the edges' working size.
pub fn working_frame<'a>(
    frame: &'a Frame,
    labels: Option<&'a GrayImage>,
) -> (Cow<'a, Frame>, Option<Cow<'a, GrayImage>>) {
    if frame.width <= EDGE_WORKING_WIDTH || frame.width == 0 {
        return (Cow::Borrowed(frame), labels.map(Cow::Borrowed));
    }
    let height = ((frame.height as u64 * EDGE_WORKING_WIDTH as u64) / frame.width as u64).max(1);
    let size = (EDGE_WORKING_WIDTH, height as u32);
    let small = frame.resize(size.0, size.1);
    let labels = labels.map(|map| {
        Cow::Owned(image::imageops::resize(
            map,
            size.0,
            size.1,
            image::imageops::FilterType::Nearest,
        ))
    });
    (Cow::Owned(small), labels)
}

/// One frame's hierarchical features: its semantic edges and its aggregation descriptor H.
pub struct SceneSemantics {
    pub edges: Vec<SemanticEdge>,
    pub aggregate: Option<Vec<f32>>,
}

/// The fine stage's edges of a frame: with a label map, the borders of `static_ids`' regions;
/// without, Canny borders of class 0.
pub fn fine_edges(
    frame: &Frame,
    labels: Option<&GrayImage>,
    static_ids: &[u8],
) -> Vec<SemanticEdge> {
    semantic_edges(frame, labels, static_ids, &EdgeConfig::default())
}

/// Edges and H of one frame, with or without its label map.
pub fn scene_semantics(
    frame: &Frame,
    labels: Option<&GrayImage>,
    static_ids: &[u8],
) -> SceneSemantics {
    let edges = fine_edges(frame, labels, static_ids);
    // H from the frame's HOG blocks at the default working size; each block takes the class at
    // its centre (one class, 0, without labels).
    let hog_cfg = HogConfig::default();
    let (ww, wh) = hog_cfg.working_size.unwrap_or((frame.width, frame.height));
    let hog = features::hog(frame, &hog_cfg);
    let cell = hog_cfg.cell;
    let block_len = (hog_cfg.block * hog_cfg.block * hog_cfg.bins) as usize;
    let blocks_x = (ww / cell).saturating_sub(hog_cfg.block - 1) as usize;
    let blocks: Vec<&[f32]> = hog.chunks_exact(block_len.max(1)).collect();
    let classes: Vec<u8> = (0..blocks.len())
        .map(|i| match labels {
            None => 0,
            Some(map) => {
                let (bx, by) = ((i % blocks_x.max(1)) as u32, (i / blocks_x.max(1)) as u32);
                let cx = (bx * cell + cell) * map.width() / ww.max(1);
                let cy = (by * cell + cell) * map.height() / wh.max(1);
                map.get_pixel(cx.min(map.width() - 1), cy.min(map.height() - 1))
                    .0[0]
            }
        })
        .collect();
    let aggregate = match labels {
        None => aggregate_by_class(&blocks, &classes, &[0]),
        Some(_) => aggregate_by_class(&blocks, &classes, static_ids),
    };
    SceneSemantics { edges, aggregate }
}

/// The edges of one kept template.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TemplateEdges {
    /// The template (scene) id, as in the index.
    pub template: u64,
    pub edges: Vec<SemanticEdge>,
}

/// A place's hierarchical model: the edges of its kept templates.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct HierarchicalPlace {
    pub templates: Vec<TemplateEdges>,
}

impl HierarchicalPlace {
    /// The best fine similarity of the query's edges with a template's ([`edge_similarity`]);
    /// `None` when no template has an edge.
    pub fn score(&self, query: &[SemanticEdge]) -> Option<f32> {
        self.templates
            .iter()
            .filter(|t| !t.edges.is_empty())
            .map(|t| edge_similarity(query, &t.edges))
            .reduce(f32::max)
    }

    /// Bytes of its edges (class byte and f32 descriptor per edge, the template id).
    pub fn bytes(&self) -> usize {
        self.templates
            .iter()
            .map(|t| {
                8 + t
                    .edges
                    .iter()
                    .map(|e| 1 + 4 * e.descriptor.len())
                    .sum::<usize>()
            })
            .sum()
    }
}

/// A query frame's edges: labelled by the map's pixel classifier when it has one.
pub fn query_edges(
    frame: &Frame,
    classifier: Option<&PixelClassifier>,
    static_ids: &[u8],
) -> Vec<SemanticEdge> {
    let (small, _) = working_frame(frame, None);
    match classifier {
        Some(c) => {
            let labels = c.predict(&small);
            fine_edges(&small, Some(&labels), static_ids)
        }
        None => fine_edges(&small, None, &[]),
    }
}

/// A template frame's edges: by its own label map, else the classifier's, else unlabelled.
pub fn template_edges(
    frame: &Frame,
    labels: Option<&GrayImage>,
    classifier: Option<&PixelClassifier>,
    static_ids: &[u8],
) -> Vec<SemanticEdge> {
    let (small, labels) = working_frame(frame, labels);
    match (labels, classifier) {
        (Some(map), Some(_)) => fine_edges(&small, Some(&map), static_ids),
        (None, Some(c)) => {
            let map = c.predict(&small);
            fine_edges(&small, Some(&map), static_ids)
        }
        // A query of an unlabelled map is unlabelled too, so its templates must be.
        (_, None) => fine_edges(&small, None, &[]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(width: u32, height: u32, x0: u32, y0: u32, side: u32) -> Frame {
        Frame::gray_from_fn(width, height, |x, y| {
            if (x0..x0 + side).contains(&x) && (y0..y0 + side).contains(&y) {
                0.9
            } else {
                0.1
            }
        })
    }

    #[test]
    fn a_large_frame_is_shrunk_to_the_working_width_and_its_labels_with_it() {
        let frame = square(640, 480, 100, 100, 200);
        let labels = GrayImage::from_pixel(640, 480, image::Luma([3]));
        let (small, map) = working_frame(&frame, Some(&labels));
        assert_eq!((small.width, small.height), (160, 120));
        let map = map.expect("labels follow the frame");
        assert_eq!(map.dimensions(), (160, 120));
        assert!(map.pixels().all(|p| p.0[0] == 3));
        let tiny = square(64, 32, 8, 8, 10);
        assert!(matches!(working_frame(&tiny, None).0, Cow::Borrowed(_)));
    }

    #[test]
    fn the_same_scene_at_two_resolutions_scores_like_itself() {
        // Edges are found at the working size, so a 640x480 query of a 160x120 template's scene
        // meets the same borders.
        let template = square(160, 120, 40, 30, 60);
        let query = square(640, 480, 160, 120, 240);
        let other = Frame::gray_from_fn(160, 120, |x, y| ((x / 20 + y / 7) % 2) as f32 * 0.8);
        let place = |frame: &Frame, id| HierarchicalPlace {
            templates: vec![TemplateEdges {
                template: id,
                edges: template_edges(frame, None, None, &[]),
            }],
        };
        let edges = query_edges(&query, None, &[]);
        assert!(!edges.is_empty());
        let same = place(&template, 1).score(&edges).expect("edges");
        let different = place(&other, 2).score(&edges).expect("edges");
        assert!(same > 0.95, "same scene {same}");
        assert!(same > different, "same {same} vs other {different}");
        assert_eq!(HierarchicalPlace::default().score(&edges), None);
    }
}
