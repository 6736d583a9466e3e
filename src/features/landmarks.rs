//! Landmarks of a frame: boxes in pixels, given by the uploader or proposed from the frame
//! itself, and the crops that HALGE describes as graph nodes.
//!
//! Proposal ([`propose_textured_cells`]): the frame is cut into a grid and the k cells with the
//! most gradient energy are kept. A grid cell is a stable identity across conditions of an
//! aligned place (the same cell of two traverses shows the same part of the world), which is
//! what HALGE's "same landmark" edges need when nobody labelled anything; texture picks the cells
//! that carry structure (facades, poles, signs) over sky and flat ground.

use serde::{Deserialize, Serialize};

use super::Frame;

/// Label-map classes by id (a pixel value k is class `DEFAULT_CLASSES[k]`): what `placerec synth`
/// draws, plus a person; the service's default `labels.classes`.
pub const DEFAULT_CLASSES: [&str; 8] = [
    "sky",
    "road",
    "building",
    "vegetation",
    "pole",
    "sign",
    "car",
    "person",
];
/// The classes that stay put across conditions (cars park per visit, the sky is no place's own).
pub const DEFAULT_STATIC_CLASSES: [&str; 5] = ["road", "building", "vegetation", "pole", "sign"];

/// A landmark box, `[x, y, w, h]` in pixels of its frame (left, top, width, height), with an
/// optional label (e.g. "sign").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LandmarkBox {
    #[serde(rename = "box")]
    pub bbox: [f32; 4],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub label: Option<String>,
}

/// Why a landmark box is not acceptable for its frame.
#[derive(thiserror::Error, Debug, Clone, PartialEq)]
pub enum LandmarkError {
    #[error("box {index} has a non-finite coordinate")]
    NonFinite { index: usize },
    #[error("box {index} has width or height <= 0")]
    Empty { index: usize },
    #[error("box {index} [{x}, {y}, {w}, {h}] is outside the {width}x{height} frame")]
    Outside {
        index: usize,
        x: f32,
        y: f32,
        w: f32,
        h: f32,
        width: u32,
        height: u32,
    },
}

impl LandmarkBox {
    pub fn new(x: f32, y: f32, w: f32, h: f32, label: Option<&str>) -> Self {
        LandmarkBox {
            bbox: [x, y, w, h],
            label: label.map(str::to_string),
        }
    }

    /// The box scaled by `sx` horizontally and `sy` vertically (for a resampled frame).
    pub fn scaled(&self, sx: f32, sy: f32) -> Self {
        let [x, y, w, h] = self.bbox;
        LandmarkBox {
            bbox: [x * sx, y * sy, w * sx, h * sy],
            label: self.label.clone(),
        }
    }

    /// Intersection over union with another box.
    pub fn iou(&self, other: &LandmarkBox) -> f32 {
        let [ax, ay, aw, ah] = self.bbox;
        let [bx, by, bw, bh] = other.bbox;
        let ix = ((ax + aw).min(bx + bw) - ax.max(bx)).max(0.0);
        let iy = ((ay + ah).min(by + bh) - ay.max(by)).max(0.0);
        let inter = ix * iy;
        let union = aw * ah + bw * bh - inter;
        if union > 0.0 {
            inter / union
        } else {
            0.0
        }
    }
}

/// Checks every box against a `width x height` frame: finite, non-empty, inside the frame.
pub fn validate_boxes(boxes: &[LandmarkBox], width: u32, height: u32) -> Result<(), LandmarkError> {
    for (index, b) in boxes.iter().enumerate() {
        let [x, y, w, h] = b.bbox;
        if !b.bbox.iter().all(|v| v.is_finite()) {
            return Err(LandmarkError::NonFinite { index });
        }
        if w <= 0.0 || h <= 0.0 {
            return Err(LandmarkError::Empty { index });
        }
        if x < 0.0 || y < 0.0 || x + w > width as f32 || y + h > height as f32 {
            return Err(LandmarkError::Outside {
                index,
                x,
                y,
                w,
                h,
                width,
                height,
            });
        }
    }
    Ok(())
}

/// The pixels of `bbox`, grown around its centre to at least `min_side` pixels per side (a thin
/// pole's box holds too few pixels to describe) and clipped to the frame: the region of
/// [`crop_region`].
pub fn crop(frame: &Frame, bbox: &LandmarkBox, min_side: u32) -> Frame {
    let [x0, y0, w, h] = crop_region(frame.width, frame.height, bbox, min_side).bbox;
    let (x0, y0, x1, y1) = (x0 as u32, y0 as u32, (x0 + w) as u32, (y0 + h) as u32);
    let channels = frame.channels as usize;
    let mut data = Vec::with_capacity((x1 - x0) as usize * (y1 - y0) as usize * channels);
    for row in y0..y1 {
        let start = (row as usize * frame.width as usize + x0 as usize) * channels;
        let end = (row as usize * frame.width as usize + x1 as usize) * channels;
        data.extend_from_slice(frame.data.get(start..end).unwrap_or(&[]));
    }
    Frame {
        width: x1 - x0,
        height: y1 - y0,
        channels: frame.channels,
        data,
    }
}

/// The whole-pixel region [`crop`] takes for `bbox` in a `width x height` frame (same label).
pub fn crop_region(width: u32, height: u32, bbox: &LandmarkBox, min_side: u32) -> LandmarkBox {
    let [x, y, w, h] = bbox.bbox;
    let grow = |start: f32, len: f32, limit: u32| -> (u32, u32) {
        let limit = limit.max(1);
        let centre = start + len / 2.0;
        let len = len.max(min_side as f32).min(limit as f32);
        let lo = (centre - len / 2.0).clamp(0.0, limit as f32 - len);
        let lo = (lo.floor() as u32).min(limit - 1);
        let hi = ((lo as f32 + len).ceil() as u32).clamp(lo + 1, limit);
        (lo, hi)
    };
    let (x0, x1) = grow(x, w.max(0.0), width);
    let (y0, y1) = grow(y, h.max(0.0), height);
    LandmarkBox {
        bbox: [x0 as f32, y0 as f32, (x1 - x0) as f32, (y1 - y0) as f32],
        label: bbox.label.clone(),
    }
}

/// The `k` cells of a `cols x rows` grid with the most gradient energy (sum of |dx| + |dy| of the
/// gray frame), as boxes labelled "cell-<index>" with index = row * cols + col, best first. Ties
/// keep the lower index, so the answer is deterministic.
pub fn propose_textured_cells(frame: &Frame, cols: u32, rows: u32, k: usize) -> Vec<LandmarkBox> {
    let gray = frame.gray();
    let (width, height) = (gray.width, gray.height);
    if cols == 0 || rows == 0 || width < cols || height < rows || !gray.is_consistent() {
        return Vec::new();
    }
    let mut energy = vec![0.0f64; (cols * rows) as usize];
    let at = |x: u32, y: u32| gray.data[(y * width + x) as usize];
    for y in 0..height {
        for x in 0..width {
            let dx = if x + 1 < width {
                at(x + 1, y) - at(x, y)
            } else {
                0.0
            };
            let dy = if y + 1 < height {
                at(x, y + 1) - at(x, y)
            } else {
                0.0
            };
            let cell = (y * rows / height) * cols + x * cols / width;
            energy[cell as usize] += (dx.abs() + dy.abs()) as f64;
        }
    }
    let mut order: Vec<usize> = (0..energy.len()).collect();
    order.sort_by(|&a, &b| energy[b].total_cmp(&energy[a]).then(a.cmp(&b)));
    order
        .into_iter()
        .take(k)
        .map(|cell| {
            let (col, row) = (cell as u32 % cols, cell as u32 / cols);
            let x0 = col * width / cols;
            let x1 = (col + 1) * width / cols;
            let y0 = row * height / rows;
            let y1 = (row + 1) * height / rows;
            LandmarkBox::new(
                x0 as f32,
                y0 as f32,
                (x1 - x0) as f32,
                (y1 - y0) as f32,
                Some(&format!("cell-{cell}")),
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_names_the_bad_box() {
        let ok = LandmarkBox::new(1.0, 2.0, 10.0, 5.0, Some("sign"));
        assert_eq!(validate_boxes(std::slice::from_ref(&ok), 20, 10), Ok(()));
        let outside = LandmarkBox::new(15.0, 2.0, 10.0, 5.0, None);
        assert!(matches!(
            validate_boxes(&[ok.clone(), outside], 20, 10),
            Err(LandmarkError::Outside { index: 1, .. })
        ));
        let nan = LandmarkBox::new(f32::NAN, 2.0, 1.0, 1.0, None);
        assert_eq!(
            validate_boxes(&[nan], 20, 10),
            Err(LandmarkError::NonFinite { index: 0 })
        );
        let empty = LandmarkBox::new(1.0, 1.0, 0.0, 1.0, None);
        assert_eq!(
            validate_boxes(&[empty], 20, 10),
            Err(LandmarkError::Empty { index: 0 })
        );
    }

    #[test]
    fn crops_grow_thin_boxes_and_stay_inside() {
        let frame = Frame::gray_from_fn(40, 30, |x, y| (x + 100 * y) as f32);
        let thin = LandmarkBox::new(20.0, 5.0, 2.0, 10.0, None);
        let c = crop(&frame, &thin, 8);
        assert_eq!((c.width, c.height), (8, 10));
        // Centred on the box: columns 17..25.
        assert_eq!(c.sample(0, 0, 0), (17 + 100 * 5) as f32);
        let corner = LandmarkBox::new(38.0, 28.0, 2.0, 2.0, None);
        let c = crop(&frame, &corner, 8);
        assert_eq!((c.width, c.height), (8, 8));
        assert_eq!(c.sample(7, 7, 0), (39 + 100 * 29) as f32);
    }

    #[test]
    fn proposals_pick_the_textured_cells_in_a_stable_order() {
        // Texture only in the bottom-right quarter's cells.
        let frame = Frame::gray_from_fn(40, 40, |x, y| {
            if x >= 20 && y >= 20 {
                ((x + y) % 2) as f32
            } else {
                0.5
            }
        });
        let boxes = propose_textured_cells(&frame, 4, 4, 4);
        let labels: Vec<&str> = boxes.iter().filter_map(|b| b.label.as_deref()).collect();
        assert_eq!(labels, ["cell-10", "cell-11", "cell-14", "cell-15"]);
        assert_eq!(boxes[0].bbox, [20.0, 20.0, 10.0, 10.0]);
        assert_eq!(propose_textured_cells(&frame, 4, 4, 4), boxes);
        assert!(propose_textured_cells(&frame, 0, 4, 4).is_empty());
        assert!(validate_boxes(&boxes, 40, 40).is_ok());
    }

    #[test]
    fn iou_of_boxes() {
        let a = LandmarkBox::new(0.0, 0.0, 10.0, 10.0, None);
        let b = LandmarkBox::new(5.0, 0.0, 10.0, 10.0, None);
        assert!((a.iou(&b) - 50.0 / 150.0).abs() < 1e-6);
        assert_eq!(a.iou(&LandmarkBox::new(20.0, 0.0, 1.0, 1.0, None)), 0.0);
    }
}
