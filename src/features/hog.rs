//! HOG (Dalal-Triggs) on a gray frame.
//!
//! Centred `[-1, 0, 1]` gradients (borders replicated), unsigned orientation in [0, 180) degrees voted into
//! `bins` bins whose centres sit at `(k + 0.5) * 180 / bins` degrees, with linear interpolation between the
//! two nearest bins and bilinear interpolation between the four nearest cell centres (votes past the outer
//! cell centres go to the border cell, so every pixel's magnitude is counted once). Blocks of
//! `block x block` cells at a one-cell stride are L2-Hys normalised (L2, clip, L2 again).
//!
//! With 9 bins the 0-degree direction (a horizontal gradient, i.e. a vertical edge) lies halfway between
//! bins 8 and 0, and 90 degrees (a horizontal edge) is the centre of bin 4.
//!
//! Speed: one pass over rows; per row a branch-free (vectorisable) loop computes magnitude and fractional
//! bin position with a polynomial arctangent instead of `atan2`, then a scalar loop scatters the votes into a
//! one-row cell histogram that is added into the (at most two) cell rows the row contributes to.

use serde::{Deserialize, Serialize};

use super::Frame;

/// Added in quadrature to each block norm so an all-zero block stays zero instead of dividing by zero.
const BLOCK_NORM_EPS: f32 = 1e-2;

/// Partial row histograms the vote scatter alternates between (see `cell_histograms`).
const SCATTER_COPIES: usize = 4;

/// HOG parameters. Length at the defaults: 128x64 working size -> 16x8 cells of 8x8 pixels -> 15x7 blocks
/// of 2x2 cells x 9 bins = **3780**.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct HogConfig {
    /// Size the frame is resampled to before HOG; `None` ("native" in TOML) uses the frame as it is, which
    /// makes the length depend on the frame (see [`HogConfig::len_for`]). The default 128x64 (2:1, the
    /// Nordland thumbnails' aspect, upsampled 2x from their 64x32) was chosen by measurement on nordland-tiny
    /// summer -> winter: single-frame recall@1 0.52 against 0.29 at 64x32 (8x4 cells, 756 values), which
    /// has too few cells to tell places apart.
    #[serde(with = "super::working_size_serde")]
    pub working_size: Option<(u32, u32)>,
    /// Cell side in pixels.
    pub cell: u32,
    /// Block side in cells (blocks step by one cell).
    pub block: u32,
    /// Orientation bins over 0..180 degrees.
    pub bins: u32,
    /// L2-Hys clipping value.
    pub clip: f32,
}

impl Default for HogConfig {
    fn default() -> Self {
        HogConfig {
            working_size: Some((128, 64)),
            cell: 8,
            block: 2,
            bins: 9,
            clip: 0.2,
        }
    }
}

impl HogConfig {
    /// Descriptor length at the working size; 0 when `working_size` is `None` (then use
    /// [`HogConfig::len_for`] with the frame's size).
    pub fn len(&self) -> usize {
        match self.working_size {
            Some((w, h)) => self.len_for(w, h),
            None => 0,
        }
    }

    /// True when the descriptor has no elements at the working size (too small for one block).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Descriptor length for an image of `width x height` pixels (after any resampling).
    pub fn len_for(&self, width: u32, height: u32) -> usize {
        let (cells_x, cells_y) = self.cells(width, height);
        let (blocks_x, blocks_y) = self.blocks(cells_x, cells_y);
        blocks_x * blocks_y * (self.block as usize).pow(2) * self.bins as usize
    }

    fn cells(&self, width: u32, height: u32) -> (usize, usize) {
        if self.cell == 0 {
            return (0, 0);
        }
        ((width / self.cell) as usize, (height / self.cell) as usize)
    }

    fn blocks(&self, cells_x: usize, cells_y: usize) -> (usize, usize) {
        let block = self.block as usize;
        if block == 0 || cells_x < block || cells_y < block {
            return (0, 0);
        }
        (cells_x - block + 1, cells_y - block + 1)
    }
}

/// HOG of `frame` (converted to gray and resampled to the working size as needed); length
/// `cfg.len_for(w, h)` at the size used.
pub fn hog(frame: &Frame, cfg: &HogConfig) -> Vec<f32> {
    let gray = frame.gray();
    match cfg.working_size {
        Some(size) => hog_gray(&gray.resized_to(size), cfg),
        None => hog_gray(&gray, cfg),
    }
}

/// HOG of a gray frame at its own size (no resampling).
pub fn hog_gray(gray: &Frame, cfg: &HogConfig) -> Vec<f32> {
    if !gray.is_consistent() || gray.channels != 1 {
        return vec![0.0; cfg.len_for(gray.width, gray.height)];
    }
    let cells = cell_histograms(gray, cfg);
    normalise_blocks(&cells, gray.width, gray.height, cfg)
}

/// Per-cell orientation histograms, row-major cells, `bins` values each; empty if the image has no full cell.
pub(crate) fn cell_histograms(gray: &Frame, cfg: &HogConfig) -> Vec<f32> {
    let (cells_x, cells_y) = cfg.cells(gray.width, gray.height);
    let bins = cfg.bins as usize;
    if cells_x == 0 || cells_y == 0 || bins == 0 || gray.channels != 1 {
        return Vec::new();
    }
    let (width, height) = (gray.width as usize, gray.height as usize);
    let cell = cfg.cell as f32;

    let x_spans: Vec<(usize, f32)> = (0..width)
        .map(|x| CellWeights::new(x, cell, cells_x).span())
        .collect();
    let mut hist = vec![0.0f32; cells_x * cells_y * bins];
    // The x-interpolation is folded: a pixel between the centres of cells c-1 and c ("span" c) adds its vote
    // v and v*f (f = its weight on cell c) to span c; at the row's end cell c receives (v - v*f) summed over
    // span c+1 plus (v*f) summed over span c. Per span, `bins + 1` slots of (v, v*f) pairs, so a vote's two
    // bins (lo, lo + 1) are 4 adjacent floats -- one vector add per pixel. The extra slot is bin 0 seen
    // from the last bin and is folded back into bin 0.
    let slots = bins + 1;
    let spans = cells_x + 1;
    let copy_len = spans * slots * 2;
    let mut span_hist = vec![0.0f32; SCATTER_COPIES * copy_len];
    let mut cell_row = vec![0.0f32; cells_x * slots];
    let mut votes = RowVotes::new(width);
    let bins_per_radian = bins as f32 / std::f32::consts::PI;

    for y in 0..height {
        let row = &gray.data[y * width..(y + 1) * width];
        let above = &gray.data[y.saturating_sub(1) * width..][..width];
        let below = &gray.data[(y + 1).min(height - 1) * width..][..width];
        votes.compute(row, above, below, bins, bins_per_radian);

        // Neighbouring pixels usually vote into the same bins; interleaving SCATTER_COPIES partial
        // histograms keeps consecutive read-modify-writes off one memory location.
        span_hist.iter_mut().for_each(|v| *v = 0.0);
        for (x, &(span, f)) in x_spans.iter().enumerate() {
            let lo = votes.lo[x] as usize;
            let (v_lo, v_hi) = (votes.v_lo[x], votes.v_hi[x]);
            let base = (x % SCATTER_COPIES) * copy_len + (span * slots + lo) * 2;
            let add = [v_lo, v_lo * f, v_hi, v_hi * f];
            for (h, a) in span_hist[base..base + 4].iter_mut().zip(add) {
                *h += a;
            }
        }
        let (merged, rest) = span_hist.split_at_mut(copy_len);
        for copy in rest.chunks_exact(copy_len) {
            for (m, &c) in merged.iter_mut().zip(copy) {
                *m += c;
            }
        }
        for (c, cell_slots) in cell_row.chunks_exact_mut(slots).enumerate() {
            let own = &merged[c * slots * 2..(c + 1) * slots * 2];
            let next = &merged[(c + 1) * slots * 2..(c + 2) * slots * 2];
            for ((out, o), n) in cell_slots
                .iter_mut()
                .zip(own.chunks_exact(2))
                .zip(next.chunks_exact(2))
            {
                *out = o[1] + (n[0] - n[1]);
            }
        }
        let merged = &cell_row;

        let yw = CellWeights::new(y, cell, cells_y);
        let stride = cells_x * bins;
        for (target, weight) in [(yw.first, yw.first_weight), (yw.second, yw.second_weight)] {
            if weight == 0.0 {
                continue;
            }
            let target_row = &mut hist[target * stride..(target + 1) * stride];
            for (cell_hist, cell_slots) in target_row
                .chunks_exact_mut(bins)
                .zip(merged.chunks_exact(slots))
            {
                for (h, &r) in cell_hist.iter_mut().zip(cell_slots) {
                    *h += weight * r;
                }
                cell_hist[0] += weight * cell_slots[bins];
            }
        }
    }
    hist
}

/// A pixel's share between the two nearest cell centres along one axis.
struct CellWeights {
    first: usize,
    second: usize,
    first_weight: f32,
    second_weight: f32,
}

impl CellWeights {
    /// (span, weight on the span's right cell) for the folded x-interpolation in `cell_histograms`:
    /// span s lies between the centres of cells s-1 and s. A pixel owned by one cell k (outside the outer
    /// centres) goes to span k with weight 1.
    fn span(&self) -> (usize, f32) {
        if self.first == self.second {
            (self.first, 1.0)
        } else {
            (self.second, self.second_weight)
        }
    }

    fn new(pixel: usize, cell: f32, cells: usize) -> CellWeights {
        let pos = (pixel as f32 + 0.5) / cell - 0.5;
        let last = cells - 1;
        if pos <= 0.0 {
            return CellWeights {
                first: 0,
                second: 0,
                first_weight: 1.0,
                second_weight: 0.0,
            };
        }
        let first = pos.floor() as usize;
        if first >= last {
            return CellWeights {
                first: last,
                second: last,
                first_weight: 1.0,
                second_weight: 0.0,
            };
        }
        let frac = pos - first as f32;
        CellWeights {
            first,
            second: first + 1,
            first_weight: 1.0 - frac,
            second_weight: frac,
        }
    }
}

/// One row's orientation votes: each pixel's magnitude split between bin `lo` and the next bin (cyclically).
struct RowVotes {
    gx: Vec<f32>,
    gy: Vec<f32>,
    lo: Vec<u32>,
    v_lo: Vec<f32>,
    v_hi: Vec<f32>,
}

impl RowVotes {
    fn new(width: usize) -> RowVotes {
        RowVotes {
            gx: vec![0.0; width],
            gy: vec![0.0; width],
            lo: vec![0; width],
            v_lo: vec![0.0; width],
            v_hi: vec![0.0; width],
        }
    }

    /// Fills the votes for `row` given its neighbours (replicated at the image border).
    fn compute(
        &mut self,
        row: &[f32],
        above: &[f32],
        below: &[f32],
        bins: usize,
        bins_per_radian: f32,
    ) {
        let width = row.len();
        for ((gy, &b), &a) in self.gy.iter_mut().zip(below).zip(above) {
            *gy = b - a;
        }
        if width >= 2 {
            for ((gx, &right), &left) in self.gx[1..width - 1].iter_mut().zip(&row[2..]).zip(row) {
                *gx = right - left;
            }
            self.gx[0] = row[1] - row[0];
            self.gx[width - 1] = row[width - 1] - row[width - 2];
        } else {
            self.gx.iter_mut().for_each(|g| *g = 0.0);
        }

        // Branch-free so it vectorises: truncation equals floor here because the shifted position is >= 0.5.
        let last_bin = bins as i32 - 1;
        let outputs = self
            .lo
            .iter_mut()
            .zip(self.v_lo.iter_mut().zip(self.v_hi.iter_mut()));
        for ((&gx, &gy), (lo, (v_lo, v_hi))) in self.gx.iter().zip(&self.gy).zip(outputs) {
            let magnitude = (gx * gx + gy * gy).sqrt();
            // Bin position relative to bin centres, shifted by +1 so it is positive: in [0.5, bins + 0.5].
            let shifted = unsigned_angle(gx, gy) * bins_per_radian + 0.5;
            let upper = shifted as i32;
            let frac = shifted - upper as f32;
            let lower = upper - 1;
            *lo = (if lower < 0 { last_bin } else { lower }) as u32;
            *v_lo = magnitude * (1.0 - frac);
            *v_hi = magnitude * frac;
        }
    }
}

/// Orientation of (gx, gy) folded to [0, pi], without `atan2`.
///
/// Uses a degree-9 odd polynomial for atan on [0, 1] (max error about 1e-5 rad, checked by a test) plus
/// octant folding; written without branches so it vectorises.
#[inline]
pub(crate) fn unsigned_angle(gx: f32, gy: f32) -> f32 {
    use std::f32::consts::{FRAC_PI_2, PI};
    // Fold the lower half-plane onto the upper one: orientation is modulo pi.
    let flip = if gy < 0.0 { -1.0 } else { 1.0 };
    let (x, y) = (gx * flip, gy * flip);
    let ax = x.abs();
    let lo = ax.min(y);
    let hi = ax.max(y).max(f32::MIN_POSITIVE);
    let t = lo / hi;
    let t2 = t * t;
    let atan = t
        * (0.999_866
            + t2 * (-0.330_299_5 + t2 * (0.180_141 + t2 * (-0.085_133 + t2 * 0.020_835_1))));
    let first_quadrant = if y > ax { FRAC_PI_2 - atan } else { atan };
    if x < 0.0 {
        PI - first_quadrant
    } else {
        first_quadrant
    }
}

/// L2-Hys normalisation of every block; blocks in row-major order, cells row-major within a block.
fn normalise_blocks(cells: &[f32], width: u32, height: u32, cfg: &HogConfig) -> Vec<f32> {
    let (cells_x, cells_y) = cfg.cells(width, height);
    let (blocks_x, blocks_y) = cfg.blocks(cells_x, cells_y);
    let block = cfg.block as usize;
    let bins = cfg.bins as usize;
    let block_len = block * block * bins;
    let mut out = Vec::with_capacity(blocks_x * blocks_y * block_len);
    for by in 0..blocks_y {
        for bx in 0..blocks_x {
            let start = out.len();
            for cy in by..by + block {
                let row_start = (cy * cells_x + bx) * bins;
                out.extend_from_slice(&cells[row_start..row_start + block * bins]);
            }
            l2_hys(&mut out[start..], cfg.clip);
        }
    }
    out
}

fn l2_hys(block: &mut [f32], clip: f32) {
    let scale_to_unit = |v: &mut [f32]| {
        let norm_sq: f32 = v.iter().map(|x| x * x).sum();
        let scale = 1.0 / (norm_sq + BLOCK_NORM_EPS * BLOCK_NORM_EPS).sqrt();
        v.iter_mut().for_each(|x| *x *= scale);
    };
    scale_to_unit(block);
    block.iter_mut().for_each(|x| *x = x.min(clip));
    scale_to_unit(block);
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn image(width: u32, height: u32, f: impl FnMut(u32, u32) -> f32) -> Frame {
        Frame::gray_from_fn(width, height, f)
    }

    fn native() -> HogConfig {
        HogConfig {
            working_size: None,
            ..HogConfig::default()
        }
    }

    fn bin_totals(cells: &[f32], bins: usize) -> Vec<f32> {
        let mut totals = vec![0.0; bins];
        for chunk in cells.chunks_exact(bins) {
            for (t, v) in totals.iter_mut().zip(chunk) {
                *t += v;
            }
        }
        totals
    }

    #[test]
    fn default_length_is_3780() {
        assert_eq!(HogConfig::default().len(), 3780);
        assert_eq!(
            hog(
                &image(100, 70, |x, _| x as f32 / 100.0),
                &HogConfig::default()
            )
            .len(),
            3780
        );
    }

    #[test]
    fn native_640x480_length() {
        // 80x60 cells -> 79x59 blocks x 36.
        assert_eq!(native().len_for(640, 480), 79 * 59 * 36);
        assert_eq!(native().len(), 0);
    }

    #[test]
    fn uniform_image_has_no_gradient_and_no_nan() {
        let frame = image(32, 32, |_, _| 0.7);
        let cells = cell_histograms(&frame, &native());
        assert!(cells.iter().all(|&v| v == 0.0));
        let descriptor = hog(&frame, &native());
        assert_eq!(descriptor.len(), native().len_for(32, 32));
        assert!(descriptor.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn vertical_edge_votes_around_zero_degrees() {
        let frame = image(32, 32, |x, _| if x < 16 { 0.0 } else { 1.0 });
        let totals = bin_totals(&cell_histograms(&frame, &native()), 9);
        let sum: f32 = totals.iter().sum();
        assert!(sum > 0.0);
        // 0 degrees is halfway between bin 8 (170 deg) and bin 0 (10 deg).
        assert!((totals[0] + totals[8]) / sum > 0.999, "{totals:?}");
        assert!((totals[0] - totals[8]).abs() / sum < 1e-3, "{totals:?}");
    }

    #[test]
    fn horizontal_edge_votes_into_the_90_degree_bin() {
        let frame = image(32, 32, |_, y| if y < 16 { 0.0 } else { 1.0 });
        let totals = bin_totals(&cell_histograms(&frame, &native()), 9);
        let sum: f32 = totals.iter().sum();
        assert!(totals[4] / sum > 0.999, "{totals:?}");
    }

    #[test]
    fn diagonal_edge_votes_around_45_degrees() {
        // Gradient at 45 degrees: 15 of the 20 degrees from bin 1's centre (30) to bin 2's (50).
        let frame = image(32, 32, |x, y| (x + y) as f32 / 64.0);
        let cells = cell_histograms(&frame, &native());
        // Only the 2x2 central cells: replicated borders bend the gradient of the outermost pixels.
        let central: Vec<f32> = [(1, 1), (1, 2), (2, 1), (2, 2)]
            .iter()
            .flat_map(|&(cy, cx)| cells[(cy * 4 + cx) * 9..][..9].to_vec())
            .collect();
        let totals = bin_totals(&central, 9);
        let sum: f32 = totals.iter().sum();
        assert!((totals[1] / sum - 0.25).abs() < 0.01, "{totals:?}");
        assert!((totals[2] / sum - 0.75).abs() < 0.01, "{totals:?}");
    }

    #[test]
    fn cell_histograms_conserve_gradient_magnitude() {
        let frame = image(24, 16, |x, y| ((x * 7 + y * 3) % 11) as f32 / 11.0);
        let cells = cell_histograms(&frame, &native());
        let mut magnitude_sum = 0.0f64;
        for y in 0..16u32 {
            for x in 0..24u32 {
                let at = |x: i64, y: i64| {
                    frame.sample(x.clamp(0, 23) as u32, y.clamp(0, 15) as u32, 0) as f64
                };
                let (xi, yi) = (x as i64, y as i64);
                let gx = at(xi + 1, yi) - at(xi - 1, yi);
                let gy = at(xi, yi + 1) - at(xi, yi - 1);
                magnitude_sum += (gx * gx + gy * gy).sqrt();
            }
        }
        let hist_sum: f64 = cells.iter().map(|&v| v as f64).sum();
        assert!(
            (hist_sum - magnitude_sum).abs() < 1e-3 * magnitude_sum,
            "{hist_sum} vs {magnitude_sum}"
        );
    }

    /// Straightforward per-pixel trilinear voting with `atan2`, to check the optimised path against.
    fn reference_cells(frame: &Frame, cfg: &HogConfig) -> Vec<f32> {
        let (w, h) = (frame.width as i64, frame.height as i64);
        let (cells_x, cells_y) = ((w as u32 / cfg.cell) as i64, (h as u32 / cfg.cell) as i64);
        let bins = cfg.bins as i64;
        let mut out = vec![0.0f64; (cells_x * cells_y * bins) as usize];
        let at = |x: i64, y: i64| {
            frame.sample(x.clamp(0, w - 1) as u32, y.clamp(0, h - 1) as u32, 0) as f64
        };
        let axis = |p: i64, cells: i64| -> [(i64, f64); 2] {
            let pos = (p as f64 + 0.5) / cfg.cell as f64 - 0.5;
            let lo = pos.floor().clamp(0.0, (cells - 1) as f64) as i64;
            let hi = (lo + 1).min(cells - 1);
            let f = (pos - lo as f64).clamp(0.0, 1.0);
            if hi == lo {
                [(lo, 1.0), (lo, 0.0)]
            } else {
                [(lo, 1.0 - f), (hi, f)]
            }
        };
        for y in 0..h {
            for x in 0..w {
                let gx = if w > 1 {
                    at(x + 1, y) - at(x - 1, y)
                } else {
                    0.0
                };
                let gy = at(x, y + 1) - at(x, y - 1);
                let mag = (gx * gx + gy * gy).sqrt();
                let angle = gy.atan2(gx).rem_euclid(std::f64::consts::PI);
                let pos = angle * bins as f64 / std::f64::consts::PI - 0.5;
                let b0 = pos.floor();
                let frac = pos - b0;
                let b0 = (b0 as i64).rem_euclid(bins);
                let b1 = (b0 + 1) % bins;
                for (cx, wx) in axis(x, cells_x) {
                    for (cy, wy) in axis(y, cells_y) {
                        let cell = ((cy * cells_x + cx) * bins) as usize;
                        out[cell + b0 as usize] += wx * wy * mag * (1.0 - frac);
                        out[cell + b1 as usize] += wx * wy * mag * frac;
                    }
                }
            }
        }
        out.into_iter().map(|v| v as f32).collect()
    }

    #[test]
    fn optimised_cells_match_the_reference_voting() {
        let mut state = 7u64;
        let frame = image(45, 29, |_, _| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state % 1000) as f32 / 999.0
        });
        for cell in [8, 5, 29] {
            let cfg = HogConfig { cell, ..native() };
            let fast = cell_histograms(&frame, &cfg);
            let reference = reference_cells(&frame, &cfg);
            assert_eq!(fast.len(), reference.len());
            for (i, (a, b)) in fast.iter().zip(&reference).enumerate() {
                assert!(
                    (a - b).abs() < 1e-3 * (1.0 + b.abs()),
                    "cell {cell} value {i}: {a} vs {b}"
                );
            }
        }
    }

    #[test]
    fn fast_angle_matches_atan2() {
        let mut worst = 0.0f32;
        for i in 0..360 {
            for r in [0.01f32, 1.0, 300.0] {
                let a = (i as f32 + 0.37) * std::f32::consts::PI / 180.0;
                let (gx, gy) = (r * a.cos(), r * a.sin());
                let want = gy.atan2(gx).rem_euclid(std::f32::consts::PI);
                let got = unsigned_angle(gx, gy);
                let diff = (got - want).abs();
                let diff = diff.min(std::f32::consts::PI - diff);
                worst = worst.max(diff);
            }
        }
        assert!(worst < 2e-5, "worst error {worst} rad");
    }

    #[test]
    fn blocks_are_l2_hys_normalised() {
        let frame = image(40, 24, |x, y| ((x * x + 3 * y) % 17) as f32 / 17.0);
        let descriptor = hog(&frame, &native());
        for block in descriptor.chunks_exact(36) {
            let norm: f32 = block.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!((norm - 1.0).abs() < 1e-3, "norm {norm}");
            assert!(block.iter().all(|&v| (0.0..=1.0).contains(&v)));
        }
    }

    #[test]
    fn tiny_images_give_an_empty_descriptor() {
        let frame = image(12, 40, |x, _| x as f32);
        assert!(hog(&frame, &native()).is_empty());
        assert_eq!(native().len_for(12, 40), 0);
    }

    proptest! {
        #[test]
        fn random_images_give_finite_descriptors_of_the_configured_length(
            seed in any::<u64>(), width in 16u32..80, height in 16u32..60
        ) {
            let mut state = seed | 1;
            let frame = image(width, height, |_, _| {
                state ^= state << 13; state ^= state >> 7; state ^= state << 17;
                (state % 1000) as f32 / 999.0
            });
            let cfg = native();
            let descriptor = hog(&frame, &cfg);
            prop_assert_eq!(descriptor.len(), cfg.len_for(width, height));
            prop_assert!(descriptor.iter().all(|v| v.is_finite() && *v >= 0.0));
            prop_assert_eq!(&descriptor, &hog(&frame, &cfg));
        }
    }
}
