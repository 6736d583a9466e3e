//! Image pre-normalisation before description: contrast-limited adaptive histogram equalisation
//! (CLAHE) of the gray frame at each modality's working size.
//!
//! Why: dusk, fog, snow glare and night lighting change a frame's brightness and contrast unevenly
//! across the image, and gradient descriptors (HOG, LBP, GIST) inherit that: a foggy frame's
//! gradients are weak everywhere, so it looks like every other foggy frame ("hub" templates).
//! Equalising each tile's histogram maps every region to a similar spread of gray levels, which
//! removes monotone brightness changes locally; the clip limit caps how much a flat region
//! (sky, snow) is stretched, so sensor noise is not amplified into texture. A global histogram
//! equalisation cannot do this: one bright sky decides the mapping of the whole frame.
//!
//! The mapping of each tile comes from its clipped histogram's CDF; every pixel blends the
//! mappings of the four nearest tile centres bilinearly, so there are no seams at tile borders.
//! Working at the modality's working size (e.g. 128x64 for HOG) makes the result independent of
//! the camera's resolution and keeps the cost at a few thousand pixels.

use serde::{Deserialize, Serialize};

use super::Frame;

/// Gray levels of the tile histograms (8-bit, as the frames were before decoding).
const LEVELS: usize = 256;

/// How frames are normalised before every gray modality (HOG, LBP, GIST, SeqSLAM) is computed.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Prenormalise {
    /// The frame as decoded.
    None,
    /// CLAHE with [`ClaheConfig`].
    #[default]
    Clahe,
}

impl Prenormalise {
    /// The lowercase name used in configs and the CLI.
    pub fn as_str(self) -> &'static str {
        match self {
            Prenormalise::None => "none",
            Prenormalise::Clahe => "clahe",
        }
    }
}

impl std::str::FromStr for Prenormalise {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "none" => Ok(Prenormalise::None),
            "clahe" => Ok(Prenormalise::Clahe),
            other => Err(format!(
                "unknown pre-normalisation {other:?} (expected none or clahe)"
            )),
        }
    }
}

/// CLAHE parameters.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
#[serde(default)]
pub struct ClaheConfig {
    /// Tiles across and down (8 x 8: each tile of a 128x64 HOG frame is 16x8 pixels).
    pub tiles: (u32, u32),
    /// Clip limit as a multiple of the mean bin count of a tile: 1 keeps the mapping linear (no
    /// equalisation), large values approach plain per-tile equalisation. 2 is the common choice.
    pub clip: f32,
}

impl Default for ClaheConfig {
    fn default() -> Self {
        ClaheConfig {
            tiles: (8, 8),
            clip: 2.0,
        }
    }
}

impl ClaheConfig {
    /// Whether the parameters describe a usable equalisation (at least one tile, clip >= 1).
    pub fn is_valid(&self) -> bool {
        self.tiles.0 > 0 && self.tiles.1 > 0 && self.clip.is_finite() && self.clip >= 1.0
    }
}

/// The CLAHE of a gray frame, same size, samples in [0, 1]. Frames that are not gray, not
/// consistent or empty are returned unchanged; tiles are capped at the frame's size.
pub fn clahe(gray: &Frame, cfg: &ClaheConfig) -> Frame {
    let (width, height) = (gray.width as usize, gray.height as usize);
    if gray.channels != 1 || !gray.is_consistent() || width == 0 || height == 0 || !cfg.is_valid() {
        return gray.clone();
    }
    let tiles_x = (cfg.tiles.0 as usize).min(width);
    let tiles_y = (cfg.tiles.1 as usize).min(height);
    let x_edges: Vec<usize> = (0..=tiles_x).map(|i| i * width / tiles_x).collect();
    let y_edges: Vec<usize> = (0..=tiles_y).map(|i| i * height / tiles_y).collect();
    let levels: Vec<u8> = gray.data.iter().map(|&v| quantise(v)).collect();

    // One mapping per tile, row-major.
    let mut maps = vec![[0.0f32; LEVELS]; tiles_x * tiles_y];
    for ty in 0..tiles_y {
        for tx in 0..tiles_x {
            let mut hist = [0u32; LEVELS];
            for y in y_edges[ty]..y_edges[ty + 1] {
                for &level in &levels[y * width + x_edges[tx]..y * width + x_edges[tx + 1]] {
                    hist[level as usize] += 1;
                }
            }
            let pixels = (x_edges[tx + 1] - x_edges[tx]) * (y_edges[ty + 1] - y_edges[ty]);
            maps[ty * tiles_x + tx] = tile_mapping(&mut hist, pixels, cfg.clip);
        }
    }

    // Tile centres in pixel coordinates, for the bilinear blend.
    let centre = |edges: &[usize], i: usize| (edges[i] + edges[i + 1]) as f32 / 2.0 - 0.5;
    let x_centres: Vec<f32> = (0..tiles_x).map(|i| centre(&x_edges, i)).collect();
    let y_centres: Vec<f32> = (0..tiles_y).map(|i| centre(&y_edges, i)).collect();
    let x_blend: Vec<(usize, usize, f32)> = (0..width)
        .map(|x| blend_position(&x_centres, x as f32))
        .collect();

    let mut out = Vec::with_capacity(width * height);
    for y in 0..height {
        let (y0, y1, wy) = blend_position(&y_centres, y as f32);
        for (x, &(x0, x1, wx)) in x_blend.iter().enumerate() {
            let level = levels[y * width + x] as usize;
            let top = lerp(
                maps[y0 * tiles_x + x0][level],
                maps[y0 * tiles_x + x1][level],
                wx,
            );
            let bottom = lerp(
                maps[y1 * tiles_x + x0][level],
                maps[y1 * tiles_x + x1][level],
                wx,
            );
            out.push(lerp(top, bottom, wy));
        }
    }
    Frame {
        width: gray.width,
        height: gray.height,
        channels: 1,
        data: out,
    }
}

fn quantise(v: f32) -> u8 {
    if v.is_nan() {
        return 0;
    }
    (v.clamp(0.0, 1.0) * (LEVELS - 1) as f32).round() as u8
}

fn lerp(a: f32, b: f32, t: f32) -> f32 {
    a + (b - a) * t
}

/// The two neighbouring tile centres of coordinate `p` and the weight of the second; clamped to the
/// outermost centre beyond the first and last (so border pixels use one tile's mapping).
fn blend_position(centres: &[f32], p: f32) -> (usize, usize, f32) {
    let last = centres.len() - 1;
    if p <= centres[0] {
        return (0, 0, 0.0);
    }
    if p >= centres[last] {
        return (last, last, 0.0);
    }
    let i = centres.partition_point(|&c| c <= p) - 1;
    let span = centres[i + 1] - centres[i];
    (i, i + 1, (p - centres[i]) / span)
}

/// The gray-level mapping of one tile: its histogram clipped at `clip` times the mean bin count,
/// the clipped excess spread evenly over all levels, then the CDF scaled to [0, 1].
fn tile_mapping(hist: &mut [u32; LEVELS], pixels: usize, clip: f32) -> [f32; LEVELS] {
    let mut map = [0.0f32; LEVELS];
    if pixels == 0 {
        return map;
    }
    let limit = ((clip * pixels as f32 / LEVELS as f32) as u32).max(1);
    let mut excess = 0u32;
    for count in hist.iter_mut() {
        if *count > limit {
            excess += *count - limit;
            *count = limit;
        }
    }
    // Every level gets the same share; the remainder goes to evenly spaced levels so the total
    // stays exactly `pixels` and the mapping still ends at 1.
    let share = excess / LEVELS as u32;
    let remainder = (excess % LEVELS as u32) as usize;
    for count in hist.iter_mut() {
        *count += share;
    }
    if let Some(step) = LEVELS.checked_div(remainder) {
        for k in 0..remainder {
            hist[k * step] += 1;
        }
    }
    let mut cumulative = 0u64;
    for (level, &count) in hist.iter().enumerate() {
        cumulative += u64::from(count);
        map[level] = cumulative as f32 / pixels as f32;
    }
    map
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mean(frame: &Frame) -> f32 {
        frame.data.iter().sum::<f32>() / frame.data.len() as f32
    }

    fn spread(frame: &Frame) -> f32 {
        let max = frame.data.iter().cloned().fold(f32::MIN, f32::max);
        let min = frame.data.iter().cloned().fold(f32::MAX, f32::min);
        max - min
    }

    /// A textured frame: a diagonal pattern plus a smooth gradient, values in [lo, lo + range].
    fn textured(width: u32, height: u32, lo: f32, range: f32) -> Frame {
        Frame::gray_from_fn(width, height, |x, y| {
            let pattern = ((x * 7 + y * 13) % 17) as f32 / 16.0;
            let gradient = x as f32 / width as f32;
            lo + range * (0.6 * pattern + 0.4 * gradient)
        })
    }

    #[test]
    fn output_stays_in_range_and_keeps_the_size() {
        let frame = textured(128, 64, 0.1, 0.8);
        let out = clahe(&frame, &ClaheConfig::default());
        assert_eq!((out.width, out.height, out.channels), (128, 64, 1));
        assert!(out.data.iter().all(|v| (0.0..=1.0).contains(v)));
    }

    #[test]
    fn low_contrast_frames_are_stretched() {
        // A dim, foggy frame using a tenth of the gray range.
        let foggy = textured(128, 64, 0.45, 0.1);
        let out = clahe(&foggy, &ClaheConfig::default());
        assert!(spread(&foggy) <= 0.1 + 1e-6);
        // 16x8-pixel tiles hold 128 pixels for 256 levels, so clip 2 caps every level at one
        // pixel: the stretch is bounded (about 2.3x here), which is what keeps noise down.
        assert!(
            spread(&out) > 2.0 * spread(&foggy),
            "spread after CLAHE {} should be over twice {}",
            spread(&out),
            spread(&foggy)
        );
    }

    #[test]
    fn a_brightness_and_contrast_change_is_mostly_undone() {
        // The same scene, once clear and once darker with half the contrast (dusk).
        let clear = textured(128, 64, 0.1, 0.8);
        let dusk = Frame {
            data: clear.data.iter().map(|v| 0.5 * v + 0.05).collect(),
            ..clear.clone()
        };
        let cfg = ClaheConfig {
            clip: 40.0,
            ..ClaheConfig::default()
        };
        let mean_difference = |a: &Frame, b: &Frame| {
            a.data
                .iter()
                .zip(&b.data)
                .map(|(x, y)| (x - y).abs())
                .sum::<f32>()
                / a.data.len() as f32
        };
        let before = mean_difference(&clear, &dusk);
        let after = mean_difference(&clahe(&clear, &cfg), &clahe(&dusk, &cfg));
        assert!(before > 0.15, "{before}");
        assert!(after < 0.03, "mean difference after CLAHE {after}");
    }

    #[test]
    fn the_clip_limit_bounds_the_stretch() {
        // A higher limit lets a low-contrast tile be stretched further; at 1 the histogram is cut
        // to the mean count everywhere, so a narrow band of levels keeps most of its narrowness.
        let foggy = textured(64, 64, 0.45, 0.1);
        let spreads: Vec<f32> = [1.0, 2.0, 4.0, 40.0]
            .iter()
            .map(|&clip| {
                spread(&clahe(
                    &foggy,
                    &ClaheConfig {
                        clip,
                        tiles: (4, 4),
                    },
                ))
            })
            .collect();
        for pair in spreads.windows(2) {
            assert!(pair[0] < pair[1], "{spreads:?}");
        }
        assert!(spreads[0] < 0.5, "{spreads:?}");
    }

    #[test]
    fn a_constant_frame_stays_constant_and_equal_tiles_give_no_seams() {
        // Tiles of equal size (64 / 8, 32 / 8) get equal mappings; unequal tiles (a working
        // size the tile count does not divide) would differ slightly, as their pixel counts do.
        let flat = Frame::gray_from_fn(64, 32, |_, _| 0.3);
        let out = clahe(&flat, &ClaheConfig::default());
        let first = out.data[0];
        assert!(out.data.iter().all(|&v| (v - first).abs() < 1e-6));
        // A frame made of one repeated tile pattern gets one mapping everywhere.
        let periodic = Frame::gray_from_fn(64, 64, |x, y| ((x % 8) * 8 + (y % 8)) as f32 / 63.0);
        let out = clahe(
            &periodic,
            &ClaheConfig {
                tiles: (8, 8),
                clip: 2.0,
            },
        );
        for y in 0..64u32 {
            for x in 0..64u32 {
                let reference = out.sample(x % 8, y % 8, 0);
                assert!((out.sample(x, y, 0) - reference).abs() < 1e-5);
            }
        }
        assert!((mean(&out) - 0.5).abs() < 0.05, "{}", mean(&out));
    }

    #[test]
    fn odd_input_is_returned_unchanged() {
        let rgb = Frame::zeros(8, 8, 3);
        assert_eq!(clahe(&rgb, &ClaheConfig::default()), rgb);
        let tiny = Frame::gray_from_fn(3, 2, |x, y| (x + y) as f32 / 4.0);
        let out = clahe(&tiny, &ClaheConfig::default());
        assert_eq!(out.data.len(), 6);
        let bad = ClaheConfig {
            clip: 0.5,
            ..ClaheConfig::default()
        };
        let frame = textured(16, 16, 0.0, 1.0);
        assert_eq!(clahe(&frame, &bad), frame);
        let nan = Frame::gray_from_fn(16, 16, |x, _| if x == 3 { f32::NAN } else { 0.5 });
        assert!(clahe(&nan, &ClaheConfig::default())
            .data
            .iter()
            .all(|v| v.is_finite()));
    }

    #[test]
    fn names_parse_and_print() {
        for p in [Prenormalise::None, Prenormalise::Clahe] {
            assert_eq!(p.as_str().parse::<Prenormalise>(), Ok(p));
        }
        assert!("equalise".parse::<Prenormalise>().is_err());
    }
}
