//! Uniform local binary patterns (8 neighbours at radius 1) histogrammed on a grid of cells.
//!
//! Each interior pixel gets an 8-bit code (bit k set when neighbour k, clockwise from the top-left, is at
//! least the centre). Codes with at most two 0/1 transitions around the circle are "uniform" (58 of them,
//! each its own bin, in increasing code order); all others share bin 58, giving 59 bins. Each cell's
//! histogram is divided by its pixel count, so cells count equally whatever their size.

use serde::{Deserialize, Serialize};

use super::Frame;

/// Bins per cell histogram: 58 uniform patterns plus one for all non-uniform codes.
pub const LBP_BINS: usize = 59;

/// Neighbour offsets (dx, dy), clockwise from the top-left.
const NEIGHBOURS: [(isize, isize); 8] = [
    (-1, -1),
    (0, -1),
    (1, -1),
    (1, 0),
    (1, 1),
    (0, 1),
    (-1, 1),
    (-1, 0),
];

const fn circular_transitions(code: u8) -> u32 {
    (code ^ code.rotate_right(1)).count_ones()
}

/// Code -> bin; built at compile time.
const UNIFORM_BIN: [u8; 256] = {
    let mut table = [58u8; 256];
    let mut next = 0u8;
    let mut code = 0usize;
    while code < 256 {
        if circular_transitions(code as u8) <= 2 {
            table[code] = next;
            next += 1;
        }
        code += 1;
    }
    table
};

/// LBP parameters. Length at the defaults: 4x2 cells x 59 bins = **472** (on a 64x32 working size, so
/// 16x16-pixel cells).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LbpConfig {
    /// Size the gray frame is resampled to before coding.
    pub working_size: (u32, u32),
    /// Cells across and down.
    pub grid: (u32, u32),
}

impl Default for LbpConfig {
    fn default() -> Self {
        LbpConfig {
            working_size: (64, 32),
            grid: (4, 2),
        }
    }
}

impl LbpConfig {
    /// Descriptor length: `grid.0 * grid.1 * 59`.
    pub fn len(&self) -> usize {
        self.grid.0 as usize * self.grid.1 as usize * LBP_BINS
    }

    /// True when the grid has no cells.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Uniform-LBP grid histogram of `frame` (converted to gray and resampled to the working size).
pub fn lbp(frame: &Frame, cfg: &LbpConfig) -> Vec<f32> {
    let gray = frame.gray();
    lbp_gray(&gray.resized_to(cfg.working_size), cfg)
}

/// Uniform-LBP grid histogram of a gray frame at its own size.
pub fn lbp_gray(gray: &Frame, cfg: &LbpConfig) -> Vec<f32> {
    let (grid_x, grid_y) = (cfg.grid.0 as usize, cfg.grid.1 as usize);
    let mut hist = vec![0.0f32; cfg.len()];
    let (width, height) = (gray.width as usize, gray.height as usize);
    if hist.is_empty() || width < 3 || height < 3 || gray.channels != 1 || !gray.is_consistent() {
        return hist;
    }
    let mut counts = vec![0u32; grid_x * grid_y];
    let cell_of_x: Vec<usize> = (0..width).map(|x| x * grid_x / width).collect();
    let data = &gray.data;
    for y in 1..height - 1 {
        let cell_row = (y * grid_y / height) * grid_x;
        for x in 1..width - 1 {
            let centre = data[y * width + x];
            let mut code = 0u8;
            for (bit, (dx, dy)) in NEIGHBOURS.iter().enumerate() {
                let nx = (x as isize + dx) as usize;
                let ny = (y as isize + dy) as usize;
                if data[ny * width + nx] >= centre {
                    code |= 1 << bit;
                }
            }
            let cell = cell_row + cell_of_x[x];
            hist[cell * LBP_BINS + UNIFORM_BIN[code as usize] as usize] += 1.0;
            counts[cell] += 1;
        }
    }
    for (cell_hist, &count) in hist.chunks_exact_mut(LBP_BINS).zip(&counts) {
        if count > 0 {
            let scale = 1.0 / count as f32;
            cell_hist.iter_mut().for_each(|v| *v *= scale);
        }
    }
    hist
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn image(width: u32, height: u32, f: impl FnMut(u32, u32) -> f32) -> Frame {
        Frame::gray_from_fn(width, height, f)
    }

    #[test]
    fn there_are_58_uniform_codes() {
        let uniform = (0..=255u8)
            .filter(|&c| circular_transitions(c) <= 2)
            .count();
        assert_eq!(uniform, 58);
        assert_eq!(UNIFORM_BIN.iter().copied().max(), Some(58));
        assert_eq!(UNIFORM_BIN[0b0101_0101], 58);
    }

    #[test]
    fn default_length_is_472() {
        assert_eq!(LbpConfig::default().len(), 472);
        let frame = image(50, 40, |x, y| ((x ^ y) % 5) as f32 / 5.0);
        assert_eq!(lbp(&frame, &LbpConfig::default()).len(), 472);
    }

    #[test]
    fn constant_image_fills_a_single_bin_per_cell() {
        let cfg = LbpConfig::default();
        let descriptor = lbp(&image(64, 32, |_, _| 0.4), &cfg);
        // Every neighbour equals the centre, so every code is 0xFF (all ones, uniform).
        let bin = UNIFORM_BIN[0xFF] as usize;
        for cell in descriptor.chunks_exact(LBP_BINS) {
            assert_eq!(cell[bin], 1.0);
            assert_eq!(cell.iter().sum::<f32>(), 1.0);
        }
    }

    #[test]
    fn vertical_edge_gives_the_matching_pattern() {
        // Dark left, bright right. Dark pixels see only equal or brighter neighbours (code 0xFF, as in flat
        // areas); of the 6 interior columns only the bright one next to the edge differs.
        let frame = image(8, 8, |x, _| if x < 4 { 0.0 } else { 1.0 });
        let cfg = LbpConfig {
            working_size: (8, 8),
            grid: (1, 1),
        };
        let descriptor = lbp_gray(&frame, &cfg);
        // Bright column next to the edge: left neighbours (bits 0, 6, 7) are darker -> code 0b0011_1110.
        let bright_edge = UNIFORM_BIN[0b0011_1110] as usize;
        let flat = UNIFORM_BIN[0xFF] as usize;
        let per_row = 6.0f32;
        assert!(
            (descriptor[bright_edge] - 1.0 / per_row).abs() < 1e-6,
            "{descriptor:?}"
        );
        assert!(
            (descriptor[flat] - 5.0 / per_row).abs() < 1e-6,
            "{descriptor:?}"
        );
    }

    proptest! {
        #[test]
        fn cells_are_distributions(seed in any::<u64>()) {
            let mut state = seed | 1;
            let frame = image(70, 45, |_, _| {
                state ^= state << 13; state ^= state >> 7; state ^= state << 17;
                (state % 256) as f32 / 255.0
            });
            let cfg = LbpConfig::default();
            let descriptor = lbp(&frame, &cfg);
            prop_assert_eq!(descriptor.len(), cfg.len());
            for cell in descriptor.chunks_exact(LBP_BINS) {
                prop_assert!((cell.iter().sum::<f32>() - 1.0).abs() < 1e-4);
            }
        }
    }
}
