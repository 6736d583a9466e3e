//! Keypoints and binary descriptors of one gray frame.
//!
//! Corners are `imageproc`'s oriented FAST-9, over-detected and then thinned so that no two kept
//! corners are closer than [`FeatureConfig::min_spacing_px`]: FAST fires in clumps along strong
//! edges, and a clump adds matches without adding geometry. Each kept corner gets a 256-bit BRIEF
//! descriptor over a 31x31 patch. The test pairs are drawn once from a fixed seed (the crate would
//! draw new ones per call), so descriptors computed at upload and at query time compare.

use std::sync::OnceLock;

use image::GrayImage;
use imageproc::binary_descriptors::brief::{brief, TestPair};
use imageproc::corners::oriented_fast;
use imageproc::point::Point;
use rand::{Rng, SeedableRng};

use super::GeometryError;

/// Corners closer than this to the border are not described (BRIEF's patch reaches 16 px).
pub const EDGE_PX: u32 = 20;
/// The smallest side a frame may have.
pub const MIN_SIDE: u32 = 64;
/// The largest side a frame may have (bounds the time a detection may take).
pub const MAX_SIDE: u32 = 4096;
/// Bits per descriptor.
pub const DESCRIPTOR_BITS: usize = 256;
/// BRIEF's patch side in `imageproc`.
const PATCH: u32 = 31;
/// Seed of the one set of BRIEF test pairs.
const TEST_PAIR_SEED: u64 = 0x0b51_ef00_d5ee_d001;

/// How many corners to keep and how far apart.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureConfig {
    pub max_keypoints: usize,
    pub min_spacing_px: u32,
    /// Seeds FAST's threshold sampling, so that a frame always gives the same corners.
    pub seed: u64,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        Self {
            max_keypoints: 500,
            min_spacing_px: 6,
            seed: 7,
        }
    }
}

/// A corner in frame pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    pub x: f32,
    pub y: f32,
    /// FAST score: the larger, the stronger the corner.
    pub score: f32,
}

/// The keypoints of a frame with one descriptor each.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalFeatures {
    pub width: u32,
    pub height: u32,
    pub keypoints: Vec<Keypoint>,
    pub descriptors: Vec<[u128; 2]>,
}

/// Bytes per keypoint in [`LocalFeatures::to_bytes`]: x, y (f32 each) and the descriptor.
pub const BYTES_PER_KEYPOINT: usize = 8 + DESCRIPTOR_BITS / 8;
const HEADER_BYTES: usize = 12;

impl LocalFeatures {
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// Width, height and count (u32 LE each), then per keypoint x, y (f32 LE) and the 32
    /// descriptor bytes; the score is not kept (only detection uses it).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER_BYTES + self.len() * BYTES_PER_KEYPOINT);
        out.extend_from_slice(&self.width.to_le_bytes());
        out.extend_from_slice(&self.height.to_le_bytes());
        out.extend_from_slice(&(self.len() as u32).to_le_bytes());
        for (point, descriptor) in self.keypoints.iter().zip(&self.descriptors) {
            out.extend_from_slice(&point.x.to_le_bytes());
            out.extend_from_slice(&point.y.to_le_bytes());
            for half in descriptor {
                out.extend_from_slice(&half.to_le_bytes());
            }
        }
        out
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self, GeometryError> {
        let bad = |why: &str| GeometryError::Invalid(format!("stored local features: {why}"));
        let word = |at: usize| -> Result<[u8; 4], GeometryError> {
            bytes
                .get(at..at + 4)
                .and_then(|b| b.try_into().ok())
                .ok_or_else(|| bad("truncated"))
        };
        let width = u32::from_le_bytes(word(0)?);
        let height = u32::from_le_bytes(word(4)?);
        let count = u32::from_le_bytes(word(8)?) as usize;
        if bytes.len() != HEADER_BYTES + count * BYTES_PER_KEYPOINT {
            return Err(bad("length does not match the count"));
        }
        let mut keypoints = Vec::with_capacity(count);
        let mut descriptors = Vec::with_capacity(count);
        for chunk in bytes[HEADER_BYTES..].chunks_exact(BYTES_PER_KEYPOINT) {
            let f = |at: usize| {
                f32::from_le_bytes([chunk[at], chunk[at + 1], chunk[at + 2], chunk[at + 3]])
            };
            let (x, y) = (f(0), f(4));
            if !(x.is_finite() && y.is_finite()) {
                return Err(bad("a keypoint is not finite"));
            }
            keypoints.push(Keypoint { x, y, score: 0.0 });
            let half = |at: usize| {
                let mut raw = [0u8; 16];
                raw.copy_from_slice(&chunk[at..at + 16]);
                u128::from_le_bytes(raw)
            };
            descriptors.push([half(8), half(24)]);
        }
        Ok(Self {
            width,
            height,
            keypoints,
            descriptors,
        })
    }
}

/// The fixed BRIEF test pairs: both points of a pair drawn from an isotropic Gaussian around the
/// patch centre (sigma a fifth of the patch, the usual choice), rejected outside the patch.
fn test_pairs() -> &'static Vec<TestPair> {
    static PAIRS: OnceLock<Vec<TestPair>> = OnceLock::new();
    PAIRS.get_or_init(|| {
        let mut rng = rand::rngs::StdRng::seed_from_u64(TEST_PAIR_SEED);
        let centre = (PATCH / 2) as f64;
        let sigma = PATCH as f64 / 5.0;
        let mut coordinate = move || loop {
            // Box-Muller: one Gaussian draw from two uniform ones.
            let (u, v): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
            let z = (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos();
            let c = (centre + sigma * z).round();
            if (0.0..PATCH as f64).contains(&c) {
                return c as u32;
            }
        };
        (0..DESCRIPTOR_BITS)
            .map(|_| TestPair {
                p0: Point::new(coordinate(), coordinate()),
                p1: Point::new(coordinate(), coordinate()),
            })
            .collect()
    })
}

/// Detects and describes up to `config.max_keypoints` corners of `image`.
pub fn detect(image: &GrayImage, config: &FeatureConfig) -> Result<LocalFeatures, GeometryError> {
    let (width, height) = image.dimensions();
    if width.min(height) < MIN_SIDE {
        return Err(GeometryError::TooSmall {
            width,
            height,
            min: MIN_SIDE,
        });
    }
    if width.max(height) > MAX_SIDE {
        return Err(GeometryError::TooLarge {
            width,
            height,
            max: MAX_SIDE,
        });
    }
    if config.max_keypoints == 0 || config.max_keypoints > 100_000 {
        return Err(GeometryError::Invalid(format!(
            "max_keypoints must be 1..=100000, not {}",
            config.max_keypoints
        )));
    }
    // Over-detect: thinning drops the clumps.
    let corners = oriented_fast(
        image,
        None,
        config.max_keypoints * 4,
        EDGE_PX,
        Some(config.seed),
    );
    let spacing = config.min_spacing_px.max(1);
    let cells_x = width / spacing + 1;
    let cells_y = height / spacing + 1;
    let mut taken: Vec<Option<(u32, u32)>> = vec![None; (cells_x * cells_y) as usize];
    let mut kept: Vec<Point<u32>> = Vec::new();
    let mut scores = Vec::new();
    // `oriented_fast` returns the strongest corners first.
    for corner in corners.iter().map(|c| c.corner) {
        if kept.len() == config.max_keypoints {
            break;
        }
        let (cx, cy) = (corner.x / spacing, corner.y / spacing);
        let crowded = (cy.saturating_sub(1)..=(cy + 1).min(cells_y - 1)).any(|y| {
            (cx.saturating_sub(1)..=(cx + 1).min(cells_x - 1)).any(|x| {
                taken[(y * cells_x + x) as usize].is_some_and(|(px, py)| {
                    let (dx, dy) = (px.abs_diff(corner.x), py.abs_diff(corner.y));
                    dx * dx + dy * dy < spacing * spacing
                })
            })
        });
        let cell = (cy * cells_x + cx) as usize;
        if crowded || taken[cell].is_some() {
            continue;
        }
        taken[cell] = Some((corner.x, corner.y));
        kept.push(Point::new(corner.x, corner.y));
        scores.push(corner.score);
    }
    if kept.is_empty() {
        return Err(GeometryError::Featureless);
    }
    let (described, _) =
        brief(image, &kept, DESCRIPTOR_BITS, Some(test_pairs())).map_err(GeometryError::Invalid)?;
    let keypoints = described
        .iter()
        .zip(&scores)
        .map(|(d, &score)| Keypoint {
            x: d.corner.x as f32,
            y: d.corner.y as f32,
            score,
        })
        .collect();
    let descriptors = described.iter().map(|d| [d.bits[0], d.bits[1]]).collect();
    Ok(LocalFeatures {
        width,
        height,
        keypoints,
        descriptors,
    })
}
