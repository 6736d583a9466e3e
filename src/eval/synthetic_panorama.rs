//! Omnidirectional panoramas and depth of the procedural world of [`super::synthetic`].
//!
//! The world is the one the perspective renderer draws (the roadside at lateral position z > 0,
//! from the world seed), plus a second roadside at z < 0 made by the same generator from a seed
//! derived from the world seed, so every azimuth shows structure. Objects are billboards parallel
//! to the route at their lateral position; a panorama casts one ray per column in the ground plane,
//! takes every billboard the ray crosses within reach, and per row (elevation) shows the nearest
//! one whose shape covers the height the ray has there. Below the horizon is the road near the
//! route and the perspective renderer's ground texture beyond it; above is the sky. Conditions
//! then act through the perspective renderer's own post-processing (light, tint, saturation, fog
//! by distance, noise). They never change the layout; depth changes only where a transient
//! parked car stands or where a leafless crown (the bare-foliage conditions) shows what is behind
//! it, since depth is the distance to what the pixel shows.
//!
//! # Conventions
//!
//! - **Projection**: equirectangular, `width` columns over the full 360° and `height` rows over a
//!   vertical field of view of `360 * height / width` degrees centred on the horizon (square
//!   pixels; `width = 2 * height` is the full sphere, the default 512 x 128 is a ±45° band).
//!   Row `y` looks at elevation `vfov / 2 - vfov * (y + 0.5) / height` degrees (up is positive).
//! - **Azimuth**: degrees in the ground plane, 0 along the +route direction, increasing towards
//!   the z < 0 side: clockwise seen from above, to the right of a camera driving +route. That
//!   way turning right moves the picture left, as in a real camera, and the z > 0 roadside of the
//!   perspective frames appears at azimuth -90° unmirrored.
//! - **Heading (yaw)**: the azimuth of the image centre. Column `x` covers azimuth
//!   `yaw + 360 * (x + 0.5) / width - 180`, so the direction of travel is the centre column.
//!   Yaws are reported wrapped to (-180°, 180°].
//! - **Traversals**: a forward traversal drives +route on the lane at lateral offset 0 (the
//!   perspective camera's line) with nominal heading 0°; a reverse traversal drives -route on the
//!   other lane, [`REVERSE_LANE_OFFSET`] towards z > 0, with nominal heading 180°: the same place
//!   turned by about 180°, with a little parallax. Every (place, condition, direction) adds a
//!   deterministic yaw jitter of up to [`PanoramaConfig::max_yaw_jitter_deg`] and a shift along the
//!   route of up to [`PanoramaConfig::max_route_jitter`]; [`panorama_pose`] gives the true pose,
//!   and `headings.json` records it per frame. The yaw is relative to the unjittered forward
//!   (heading 0) panorama of the same place, so the circular column shift between two panoramas A
//!   and B of one place is `(yaw_B - yaw_A) * width / 360`: B's column `x` shows what A's column
//!   `x + shift` shows.
//! - **Depth**: a 16-bit gray PNG aligned with the image, in millimetres of the 3D (Euclidean)
//!   distance from the camera centre to the surface the pixel shows, at
//!   [`METRES_PER_UNIT`] metres per world unit (the camera is 2 m above the ground). 0 means no
//!   reading: the sky, and anything beyond [`MAX_RANGE_M`]. Fog does not affect depth.
//!
//! # Files
//!
//! [`write_panorama_dataset`] writes, per condition `c` and direction:
//! `<out>/<c>/frame-NNNNN.png` (forward) or `<out>/<c>-reverse/frame-NNNNN.png` (reverse), the
//! same index being the same place in every folder; with depth, `<out>/<folder>/depth/` holds
//! the depth PNG of each frame under the same file name; `<out>/<folder>/headings.json`
//! ([`HeadingsFile`]) holds the true pose of every frame; `<out>/panorama.json`
//! ([`PanoramaManifest`]) states the projection, the conventions and the folders written.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::{ImageBuffer, Luma, RgbImage};
use serde::{Deserialize, Serialize};

use super::synthetic::{
    autumn_colour, cell_objects, frame_file_name, ground_colour, hash2, hash3, mix, name_hash,
    scale, transient_objects, unit, Condition, Develop, Foliage, Kind, Object, Rng, CAMERA_HEIGHT,
    CELL_WIDTH, PLACE_SPACING, SNOW,
};

/// Metres per world unit, for depth: the camera is 2 m high, buildings 2.4 m to 9.6 m tall.
pub const METRES_PER_UNIT: f32 = 4.0;
/// Depth beyond this many metres reads 0 (no reading), like a range sensor's limit.
pub const MAX_RANGE_M: f32 = 30.0;
/// Lateral position of the reverse lane (world units, towards z > 0); the forward lane is at 0.
pub const REVERSE_LANE_OFFSET: f32 = 0.3;
/// Sub-folder of a panorama folder holding the depth PNGs.
pub const DEPTH_DIR: &str = "depth";
/// Per-folder file of the true poses.
pub const HEADINGS_FILE: &str = "headings.json";
/// Root file describing the projection and the folders.
pub const MANIFEST_FILE: &str = "panorama.json";

/// The text of the column convention, as written to [`MANIFEST_FILE`].
pub const COLUMN_AZIMUTH: &str = "azimuth_deg = yaw_deg + 360 * (x + 0.5) / width - 180";
/// The text of the row convention, as written to [`MANIFEST_FILE`].
pub const ROW_ELEVATION: &str =
    "elevation_deg = vertical_fov_deg / 2 - vertical_fov_deg * (y + 0.5) / height";
const AZIMUTH_CONVENTION: &str = "degrees in the ground plane from the +route direction, \
    increasing towards the z < 0 side (clockwise seen from above: to the right of a camera \
    driving +route)";
const YAW_CONVENTION: &str = "azimuth of the image centre, relative to the unjittered forward \
    (heading 0) panorama of the same place, wrapped to (-180, 180]; forward traversals are near \
    0, reverse ones near 180";

/// Billboards further than this (horizontal world units) are not drawn: beyond it they span
/// well under a pixel at any supported width and only cost time.
const RENDER_REACH: f32 = 40.0;
/// Where the road is (world units of lateral position): both lanes with a margin.
const ROAD_CENTRE: f32 = REVERSE_LANE_OFFSET / 2.0;
const ROAD_HALF_WIDTH: f32 = 0.6;
/// The sky reaches its top colour at this elevation, about where the perspective frames' top row
/// looks, so the two renderers' skies match.
const SKY_TOP_ELEVATION: f32 = 40.0;
/// Salt of the seed of the z < 0 roadside.
const FAR_SIDE_SALT: u64 = 0x0f5e_51de_2a0d_c0de;

/// Size, world seed and per-traversal jitter of panoramas.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PanoramaConfig {
    pub width: u32,
    pub height: u32,
    /// Seed of the world layout: the same seed as a perspective dataset is the same world.
    pub seed: u64,
    /// Maximum yaw jitter in degrees per (place, condition, direction).
    pub max_yaw_jitter_deg: f32,
    /// Maximum shift along the route in world units per (place, condition, direction).
    pub max_route_jitter: f32,
}

impl Default for PanoramaConfig {
    fn default() -> Self {
        PanoramaConfig {
            width: 512,
            height: 128,
            seed: 0,
            max_yaw_jitter_deg: 10.0,
            max_route_jitter: 0.05,
        }
    }
}

impl PanoramaConfig {
    /// The vertical field of view in degrees: `360 * height / width`.
    pub fn vertical_fov_deg(&self) -> f32 {
        360.0 * self.height as f32 / self.width as f32
    }

    /// Checks the size (`width >= 2 * height`, `height >= 8`, `width >= 36`) and the jitter.
    pub fn validate(&self) -> Result<(), PanoramaError> {
        let (width, height) = (self.width, self.height);
        let reason = if height < 8 {
            Some("the height is below 8")
        } else if width < 36 {
            Some("the width is below 36")
        } else if (width as u64) < 2 * height as u64 {
            Some("the width is below twice the height (more than the full sphere)")
        } else {
            None
        };
        if let Some(reason) = reason {
            return Err(PanoramaError::InvalidSize {
                width,
                height,
                reason,
            });
        }
        let yaw_ok = (0.0..=180.0).contains(&self.max_yaw_jitter_deg);
        let route_ok = (0.0..=PLACE_SPACING / 2.0).contains(&self.max_route_jitter);
        if !yaw_ok || !route_ok {
            return Err(PanoramaError::Invalid(format!(
                "jitter out of range: yaw {} (0..=180 degrees), route {} (0..={} units)",
                self.max_yaw_jitter_deg,
                self.max_route_jitter,
                PLACE_SPACING / 2.0
            )));
        }
        Ok(())
    }
}

/// Which way a traversal drives along the route.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    /// +route, forward lane, nominal heading 0°.
    Forward,
    /// -route, reverse lane, nominal heading 180°.
    Reverse,
}

impl Direction {
    /// Both directions, forward first.
    pub const BOTH: [Direction; 2] = [Direction::Forward, Direction::Reverse];

    /// The heading before jitter, in degrees.
    pub fn nominal_heading_deg(self) -> f32 {
        match self {
            Direction::Forward => 0.0,
            Direction::Reverse => 180.0,
        }
    }

    /// Lateral position of the lane, in world units.
    pub fn lane_offset(self) -> f32 {
        match self {
            Direction::Forward => 0.0,
            Direction::Reverse => REVERSE_LANE_OFFSET,
        }
    }

    /// The dataset folder of `condition` in this direction: "summer" or "summer-reverse".
    pub fn folder_name(self, condition: &str) -> String {
        match self {
            Direction::Forward => condition.to_string(),
            Direction::Reverse => format!("{condition}-reverse"),
        }
    }

    fn salt(self) -> u64 {
        match self {
            Direction::Forward => 0x0f0d,
            Direction::Reverse => 0x4e7e,
        }
    }
}

/// Where a panorama was taken and which way it looks.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PanoramaPose {
    /// Azimuth of the image centre in degrees, wrapped to (-180, 180] (module doc).
    pub yaw_deg: f32,
    /// Camera position along the route, in world units.
    pub route_position: f32,
    /// Camera lateral position, in world units.
    pub lateral_offset: f32,
}

/// A rendered panorama with its depth.
pub struct Panorama {
    pub image: RgbImage,
    /// Millimetres of 3D distance; 0 is no reading.
    pub depth_mm: ImageBuffer<Luma<u16>, Vec<u16>>,
    pub pose: PanoramaPose,
}

/// Errors rendering or writing panoramas.
#[derive(Debug, thiserror::Error)]
pub enum PanoramaError {
    #[error("panorama size {width}x{height} is invalid: {reason}")]
    InvalidSize {
        width: u32,
        height: u32,
        reason: &'static str,
    },
    #[error("invalid panorama dataset request: {0}")]
    Invalid(String),
    #[error("cannot create {path}: {source}")]
    CreateDir {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    WriteImage {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("cannot write {path}: {source}")]
    WriteFile {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not a headings file: {source}")]
    Parse {
        path: PathBuf,
        source: serde_json::Error,
    },
}

/// `angle` in degrees wrapped to (-180, 180].
pub fn wrap_degrees(angle: f32) -> f32 {
    let wrapped = angle.rem_euclid(360.0);
    if wrapped > 180.0 {
        wrapped - 360.0
    } else {
        wrapped
    }
}

/// The true pose of the panorama of `place` under `condition` driven in `direction`.
pub fn panorama_pose(
    place: u64,
    condition: &Condition,
    direction: Direction,
    cfg: &PanoramaConfig,
) -> PanoramaPose {
    let mut jitter = Rng::new(hash3(
        cfg.seed ^ 0x9a2b_0a11,
        place,
        hash2(name_hash(&condition.name), direction.salt()),
    ));
    let yaw = jitter.range(-cfg.max_yaw_jitter_deg, cfg.max_yaw_jitter_deg);
    let shift = jitter.range(-cfg.max_route_jitter, cfg.max_route_jitter);
    PanoramaPose {
        yaw_deg: wrap_degrees(direction.nominal_heading_deg() + yaw),
        route_position: place as f32 * PLACE_SPACING + shift,
        lateral_offset: direction.lane_offset(),
    }
}

// ---------------------------------------------------------------------------------------------
// The world around a panorama.

/// The z < 0 roadside's seed: derived, so one world seed still names the whole world.
fn far_side_seed(seed: u64) -> u64 {
    hash2(seed, FAR_SIDE_SALT)
}

/// A billboard and how far it reaches either side of its centre along the route.
struct Billboard {
    obj: Object,
    half_extent: f32,
}

fn billboards(seed: u64, place: u64, condition: &Condition, route_position: f32) -> Vec<Billboard> {
    let reach = (RENDER_REACH / CELL_WIDTH).ceil() as i64 + 1;
    let centre = (route_position / CELL_WIDTH).floor() as i64;
    let mut near_side = Vec::with_capacity(256);
    let mut far_side = Vec::with_capacity(256);
    for cell in centre - reach..=centre + reach {
        cell_objects(seed, cell, &mut near_side);
        cell_objects(far_side_seed(seed), cell, &mut far_side);
    }
    transient_objects(seed, place, condition, &mut near_side);
    transient_objects(far_side_seed(seed), place, condition, &mut far_side);
    for obj in &mut far_side {
        obj.z = -obj.z;
    }
    near_side
        .into_iter()
        .chain(far_side)
        .map(|obj| {
            let half_extent = match obj.kind {
                // The eaves overhang the walls, as in the perspective renderer.
                Kind::Building { pitched: true, .. } => obj.w / 2.0 * 1.08,
                _ => obj.w / 2.0,
            };
            Billboard { obj, half_extent }
        })
        .collect()
}

/// What a billboard shows at one point of its plane.
struct Texel {
    colour: [f32; 3],
    emissive: bool,
}

fn lit(colour: [f32; 3]) -> Option<Texel> {
    Some(Texel {
        colour,
        emissive: false,
    })
}

/// The billboard's look at offset `s` from its centre along the route and height `h` (world
/// units), or `None` where the ray passes by. `min_half` is half a pixel's width at the
/// billboard's distance: thin parts keep at least that, so poles and trunks never vanish between
/// two columns (the perspective renderer keeps half a pixel for the same reason).
fn shade(obj: &Object, s: f32, h: f32, min_half: f32, cond: &Condition) -> Option<Texel> {
    if h < 0.0 {
        return None;
    }
    let u = s / obj.w + 0.5;
    match obj.kind {
        Kind::Building {
            cols,
            rows,
            pitched,
        } => {
            if h <= obj.h && (0.0..=1.0).contains(&u) {
                let v = 1.0 - h / obj.h;
                let cu = u * cols as f32;
                let cv = v * (rows as f32 + 0.6);
                let in_window = cu.fract() > 0.28
                    && cu.fract() < 0.72
                    && cv.fract() > 0.35
                    && cv.fract() < 0.8
                    && cv < rows as f32;
                if in_window {
                    let window = hash3(obj.id, cu as u64, cv as u64);
                    return if unit(window) < cond.lit_windows {
                        Some(Texel {
                            colour: [1.0, 0.82, 0.45],
                            emissive: true,
                        })
                    } else {
                        lit([0.12, 0.15, 0.2])
                    };
                }
                let texel = hash3(obj.id, (u * 14.0) as u64, (v * 20.0) as u64);
                let mut c = scale(obj.colour, 0.93 + 0.14 * unit(texel));
                if !pitched && obj.h - h < 0.05 {
                    c = mix(obj.accent, SNOW, cond.snow);
                }
                return lit(c);
            }
            let roof = 0.35 * obj.w;
            if pitched && h > obj.h && h < obj.h + roof {
                let half = obj.w / 2.0 * 1.08 * (obj.h + roof - h) / roof;
                if s.abs() < half {
                    // World-anchored texels: the snow pattern stays put as the viewpoint moves.
                    let texel = hash3(
                        obj.id ^ 0x1234,
                        ((s + obj.w) * 25.0) as u64,
                        (h * 25.0) as u64,
                    );
                    return lit(if unit(texel) < cond.snow {
                        SNOW
                    } else {
                        obj.accent
                    });
                }
            }
            None
        }
        Kind::Deciduous | Kind::Conifer => {
            let conifer = obj.kind == Kind::Conifer;
            let trunk_top = if conifer { 0.2 * obj.h } else { 0.5 * obj.h };
            let crown_bottom = trunk_top * 0.8;
            if h >= crown_bottom && h <= obj.h {
                if let Some(texel) = crown(obj, s, h, crown_bottom, cond) {
                    return Some(texel);
                }
            }
            let trunk_half = (0.035 * obj.h).max(min_half);
            if h < trunk_top && s.abs() < trunk_half {
                return lit(obj.accent);
            }
            None
        }
        Kind::Pole => {
            let bar = obj.h * 0.92;
            let thick = 0.025_f32.max(2.0 * min_half);
            if h <= bar && h > bar - thick && (0.0..=1.0).contains(&u) {
                return lit(obj.accent);
            }
            if h <= obj.h && s.abs() < 0.02_f32.max(min_half) {
                return lit(obj.colour);
            }
            None
        }
        Kind::Sign => {
            let board_bottom = obj.h - 0.3;
            if h >= board_bottom && h <= obj.h && (0.0..=1.0).contains(&u) {
                let v = (obj.h - h) / 0.3;
                let border = !(0.12..=0.88).contains(&u)
                    || !(0.15..=0.85).contains(&v)
                    || (v - 0.5).abs() < 0.06;
                let mut c = if border { obj.accent } else { obj.colour };
                if obj.h - h < 0.03 && cond.snow > 0.5 {
                    c = SNOW;
                }
                return lit(c);
            }
            if h < board_bottom && s.abs() < 0.015_f32.max(min_half) {
                return lit([0.45, 0.45, 0.47]);
            }
            None
        }
        Kind::Car => {
            if !(0.0..=1.0).contains(&u) || h > obj.h {
                return None;
            }
            let body_top = obj.h * 0.6;
            if h < 0.08 {
                let wheel = (0.1..0.3).contains(&u) || (0.7..0.9).contains(&u);
                return if wheel { lit([0.05, 0.05, 0.05]) } else { None };
            }
            if h <= body_top {
                return lit(obj.colour);
            }
            if (0.2..=0.8).contains(&u) {
                return lit(if obj.h - h < 0.03 && cond.snow > 0.5 {
                    SNOW
                } else {
                    obj.accent
                });
            }
            None
        }
    }
}

/// A tree crown, as the perspective renderer shapes it, with world-anchored texels.
fn crown(obj: &Object, s: f32, h: f32, crown_bottom: f32, cond: &Condition) -> Option<Texel> {
    let v = (obj.h - h) / (obj.h - crown_bottom);
    let du = s / (obj.w / 2.0);
    let texel = hash3(obj.id, ((du + 1.0) * 8.0) as u64, (v * 12.0) as u64);
    let rough = 0.85 + 0.25 * unit(texel);
    if obj.kind == Kind::Conifer {
        let tier = (v * 3.0).fract();
        let width = (0.35 + 0.65 * v) * (0.55 + 0.45 * tier) * rough;
        if du.abs() > width {
            return None;
        }
        let c = if tier < 0.4 && unit(texel ^ 0xabc) < cond.snow {
            SNOW
        } else {
            obj.colour
        };
        return lit(scale(c, rough));
    }
    let dv = (v - 0.5) * 2.0;
    if du * du + dv * dv > rough * rough {
        return None;
    }
    match cond.foliage {
        Foliage::Green => lit(scale(obj.colour, rough)),
        Foliage::Autumn => {
            let leaf = if unit(texel ^ 0x77) < 0.5 {
                autumn_colour(obj.id)
            } else {
                autumn_colour(obj.id + 1)
            };
            lit(scale(leaf, rough))
        }
        Foliage::Bare => {
            // Sparse branches: what is behind shows through.
            let branch = hash3(
                obj.id ^ 0xb4a,
                ((s + obj.w) * 60.0) as u64,
                (h * 60.0) as u64,
            );
            if unit(branch) >= 0.3 {
                return None;
            }
            lit(if dv < 0.0 && unit(branch ^ 0x5) < cond.snow * 0.5 {
                SNOW
            } else {
                obj.accent
            })
        }
    }
}

/// Asphalt with a dashed centre line, snow-dusted in snowy conditions.
fn road_colour(seed: u64, wx: f32, z: f32, cond: &Condition) -> [f32; 3] {
    let patch = hash3(
        seed ^ 0x70ad,
        (wx * 6.0).floor() as i64 as u64,
        (z * 10.0).floor() as i64 as u64,
    );
    if unit(patch ^ 0x51) < cond.snow * 0.6 {
        return scale(SNOW, 0.9 + 0.08 * unit(patch));
    }
    if (z - ROAD_CENTRE).abs() < 0.03 && (wx * 2.0).rem_euclid(1.0) < 0.5 {
        return [0.88, 0.86, 0.78];
    }
    scale([0.30, 0.30, 0.32], 0.9 + 0.15 * unit(patch))
}

// ---------------------------------------------------------------------------------------------
// Rendering.

/// Elevation of each row, in radians.
fn row_elevations(cfg: &PanoramaConfig) -> Vec<f32> {
    let vfov = cfg.vertical_fov_deg();
    (0..cfg.height)
        .map(|y| (vfov / 2.0 - vfov * (y as f32 + 0.5) / cfg.height as f32).to_radians())
        .collect()
}

/// The azimuth of column `x` in degrees for a panorama of `yaw_deg` (module doc).
pub fn column_azimuth_deg(x: u32, width: u32, yaw_deg: f32) -> f32 {
    yaw_deg + 360.0 * (x as f32 + 0.5) / width as f32 - 180.0
}

fn depth_mm(distance: f32) -> u16 {
    let mm = distance * METRES_PER_UNIT * 1000.0;
    if !mm.is_finite() || mm > MAX_RANGE_M * 1000.0 {
        0
    } else {
        // A real reading never rounds to "no reading".
        (mm.round() as u16).max(1)
    }
}

/// Deterministic panorama of `place` under `condition`, driven in `direction`.
pub fn render_panorama(
    place: u64,
    condition: &Condition,
    direction: Direction,
    cfg: &PanoramaConfig,
) -> Result<Panorama, PanoramaError> {
    cfg.validate()?;
    let pose = panorama_pose(place, condition, direction, cfg);
    let (width, height) = (cfg.width as usize, cfg.height as usize);
    let world = billboards(cfg.seed, place, condition, pose.route_position);
    let elevations = row_elevations(cfg);
    let tangents: Vec<f32> = elevations.iter().map(|e| e.tan()).collect();
    let pixel_angle = std::f32::consts::TAU / cfg.width as f32;
    let noise_seed = hash3(
        cfg.seed ^ 0x9a40_0e5e,
        place,
        hash2(name_hash(&condition.name), direction.salt()),
    );
    let develop = Develop::new(condition, noise_seed);
    let (cam_x, cam_z) = (pose.route_position, pose.lateral_offset);

    let mut image = RgbImage::new(cfg.width, cfg.height);
    let mut depth = ImageBuffer::<Luma<u16>, Vec<u16>>::new(cfg.width, cfg.height);
    // (distance along the ray in the ground plane, offset along the billboard, billboard)
    let mut hits: Vec<(f32, f32, usize)> = Vec::with_capacity(64);
    for x in 0..width {
        // Azimuth increases clockwise seen from above, i.e. towards z < 0.
        let azimuth = column_azimuth_deg(x as u32, cfg.width, pose.yaw_deg).to_radians();
        let (dir_x, dir_z) = (azimuth.cos(), -azimuth.sin());
        hits.clear();
        if dir_z.abs() > 1e-6 {
            for (k, board) in world.iter().enumerate() {
                let t = (board.obj.z - cam_z) / dir_z;
                if t <= 0.0 || t > RENDER_REACH {
                    continue;
                }
                let s = cam_x + t * dir_x - board.obj.x;
                if s.abs() <= board.half_extent {
                    hits.push((t, s, k));
                }
            }
        }
        hits.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.2.cmp(&b.2)));
        for y in 0..height {
            let tan_elevation = tangents[y];
            let cos_elevation = elevations[y].cos();
            let mut shown = None;
            for &(t, s, k) in &hits {
                let h = CAMERA_HEIGHT + t * tan_elevation;
                if h < 0.0 {
                    // Looking down, the ray met the ground before this billboard.
                    break;
                }
                let board = &world[k];
                if let Some(texel) = shade(&board.obj, s, h, 0.5 * t * pixel_angle, condition) {
                    shown = Some((texel, t / cos_elevation));
                    break;
                }
            }
            let (texel, distance) = match shown {
                Some(hit) => hit,
                None if tan_elevation < 0.0 => {
                    let t = CAMERA_HEIGHT / -tan_elevation;
                    let (gx, gz) = (cam_x + t * dir_x, cam_z + t * dir_z);
                    let colour = if (gz - ROAD_CENTRE).abs() < ROAD_HALF_WIDTH {
                        road_colour(cfg.seed, gx, gz, condition)
                    } else {
                        // The far side gets its own texture, as it has its own objects.
                        let seed = if gz < 0.0 {
                            far_side_seed(cfg.seed)
                        } else {
                            cfg.seed
                        };
                        ground_colour(seed, gx, gz.abs(), condition)
                    };
                    (
                        Texel {
                            colour,
                            emissive: false,
                        },
                        t / cos_elevation,
                    )
                }
                None => {
                    let above = elevations[y].to_degrees() / SKY_TOP_ELEVATION;
                    let t = (1.0 - above).clamp(0.0, 1.0);
                    let colour = mix(condition.sky_top, condition.sky_horizon, t * t);
                    (
                        Texel {
                            colour,
                            emissive: false,
                        },
                        f32::INFINITY,
                    )
                }
            };
            let index = y * width + x;
            let pixel = develop.pixel(texel.colour, texel.emissive, distance, index);
            image.put_pixel(x as u32, y as u32, image::Rgb(pixel));
            depth.put_pixel(x as u32, y as u32, Luma([depth_mm(distance)]));
        }
    }
    Ok(Panorama {
        image,
        depth_mm: depth,
        pose,
    })
}

// ---------------------------------------------------------------------------------------------
// Datasets.

/// `headings.json` of a panorama folder: the true pose of every frame, by file name.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeadingsFile {
    pub condition: String,
    pub direction: Direction,
    /// What `yaw_deg` means (module doc).
    pub yaw: String,
    pub frames: BTreeMap<String, PanoramaPose>,
}

/// One folder of a panorama dataset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PanoramaFolder {
    pub folder: String,
    pub condition: String,
    pub direction: Direction,
}

/// How the depth PNGs read.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DepthFormat {
    /// Sub-folder of each panorama folder.
    pub folder: String,
    pub bits: u32,
    pub units: String,
    /// "3d": Euclidean distance from the camera centre.
    pub distance: String,
    pub metres_per_world_unit: f32,
    pub max_range_m: f32,
    /// The value of pixels without a reading (sky, beyond the range).
    pub no_reading: u16,
}

/// `panorama.json` at a panorama dataset's root.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PanoramaManifest {
    pub generator: String,
    pub projection: String,
    pub width: u32,
    pub height: u32,
    pub horizontal_fov_deg: f32,
    pub vertical_fov_deg: f32,
    pub column_azimuth: String,
    pub row_elevation: String,
    pub azimuth: String,
    pub yaw: String,
    pub places: u64,
    pub config: PanoramaConfig,
    /// `None` when no depth was written.
    pub depth: Option<DepthFormat>,
    pub folders: Vec<PanoramaFolder>,
}

/// Reads the headings file of `folder`.
pub fn read_headings(folder: &Path) -> Result<HeadingsFile, PanoramaError> {
    let path = folder.join(HEADINGS_FILE);
    let text = std::fs::read_to_string(&path).map_err(|source| PanoramaError::Read {
        path: path.clone(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| PanoramaError::Parse { path, source })
}

fn write_json<T: Serialize>(path: PathBuf, value: &T) -> Result<(), PanoramaError> {
    let text = serde_json::to_string_pretty(value).map_err(|source| PanoramaError::WriteFile {
        path: path.clone(),
        source: std::io::Error::other(source),
    })?;
    std::fs::write(&path, text).map_err(|source| PanoramaError::WriteFile { path, source })
}

/// Writes the panoramas of places `0..places` under every condition in every direction of
/// `directions`, their depth when `with_depth`, the per-folder headings files and the root
/// manifest, as the module doc lays out, and returns the manifest. `on_frame` is called once
/// per written panorama (from worker threads) for progress reporting.
pub fn write_panorama_dataset(
    out: &Path,
    places: u64,
    conditions: &[Condition],
    cfg: &PanoramaConfig,
    directions: &[Direction],
    with_depth: bool,
    on_frame: &(dyn Fn() + Sync),
) -> Result<PanoramaManifest, PanoramaError> {
    use rayon::prelude::*;
    cfg.validate()?;
    if conditions.is_empty() {
        return Err(PanoramaError::Invalid("no conditions".into()));
    }
    if directions.is_empty() {
        return Err(PanoramaError::Invalid("no directions".into()));
    }
    let mut folders: Vec<PanoramaFolder> = Vec::new();
    let mut folder_conditions: Vec<&Condition> = Vec::new();
    for &direction in directions {
        for cond in conditions {
            let folder = direction.folder_name(&cond.name);
            if folders.iter().any(|f| f.folder == folder) {
                return Err(PanoramaError::Invalid(format!(
                    "folder {folder:?} would be written twice"
                )));
            }
            folders.push(PanoramaFolder {
                folder,
                condition: cond.name.clone(),
                direction,
            });
            folder_conditions.push(cond);
        }
    }
    for folder in &folders {
        let dir = if with_depth {
            out.join(&folder.folder).join(DEPTH_DIR)
        } else {
            out.join(&folder.folder)
        };
        std::fs::create_dir_all(&dir).map_err(|source| PanoramaError::CreateDir {
            path: dir.clone(),
            source,
        })?;
    }
    let jobs: Vec<(usize, u64)> = (0..folders.len())
        .flat_map(|f| (0..places).map(move |p| (f, p)))
        .collect();
    let poses: Vec<PanoramaPose> = jobs
        .par_iter()
        .map(|&(f, place)| {
            let folder = out.join(&folders[f].folder);
            let panorama = render_panorama(place, folder_conditions[f], folders[f].direction, cfg)?;
            let name = frame_file_name(place);
            let path = folder.join(&name);
            panorama
                .image
                .save(&path)
                .map_err(|source| PanoramaError::WriteImage { path, source })?;
            if with_depth {
                let path = folder.join(DEPTH_DIR).join(&name);
                panorama
                    .depth_mm
                    .save(&path)
                    .map_err(|source| PanoramaError::WriteImage { path, source })?;
            }
            on_frame();
            Ok(panorama.pose)
        })
        .collect::<Result<_, PanoramaError>>()?;
    for (f, folder) in folders.iter().enumerate() {
        let headings = HeadingsFile {
            condition: folder.condition.clone(),
            direction: folder.direction,
            yaw: YAW_CONVENTION.to_string(),
            frames: jobs
                .iter()
                .zip(&poses)
                .filter(|((job_folder, _), _)| *job_folder == f)
                .map(|((_, place), pose)| (frame_file_name(*place), *pose))
                .collect(),
        };
        write_json(out.join(&folder.folder).join(HEADINGS_FILE), &headings)?;
    }
    let manifest = PanoramaManifest {
        generator: "placerec synth --panorama".to_string(),
        projection: "equirectangular".to_string(),
        width: cfg.width,
        height: cfg.height,
        horizontal_fov_deg: 360.0,
        vertical_fov_deg: cfg.vertical_fov_deg(),
        column_azimuth: COLUMN_AZIMUTH.to_string(),
        row_elevation: ROW_ELEVATION.to_string(),
        azimuth: AZIMUTH_CONVENTION.to_string(),
        yaw: YAW_CONVENTION.to_string(),
        places,
        config: *cfg,
        depth: with_depth.then(|| DepthFormat {
            folder: DEPTH_DIR.to_string(),
            bits: 16,
            units: "millimetres".to_string(),
            distance: "3d".to_string(),
            metres_per_world_unit: METRES_PER_UNIT,
            max_range_m: MAX_RANGE_M,
            no_reading: 0,
        }),
        folders,
    };
    write_json(out.join(MANIFEST_FILE), &manifest)?;
    Ok(manifest)
}

#[cfg(test)]
#[path = "synthetic_panorama_tests.rs"]
mod tests;
