//! Procedural multi-condition place dataset.
//!
//! The world is an endless route (like a train line): a roadside skyline of buildings, trees, poles,
//! signs and parked cars, generated cell by cell from a hash of the seed, so any stretch can be
//! rendered without generating the rest. Place `p` is the camera at route position
//! `p * PLACE_SPACING`; frame `k` of a place moves the camera a little further along the route.
//! Conditions (season, time of day, weather) change colours, foliage, snow, light, fog and noise,
//! but never the layout, so the same place index is the same place in every condition.
//! Neighbouring places share their distant background (perceptual aliasing, as on a real route),
//! which is why the evaluation uses a ground-truth tolerance.
//!
//! Everything is deterministic: the same (seed, place, condition, frame, size) gives the same pixels.

use std::path::{Path, PathBuf};

use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::features::LandmarkBox;

/// Route distance between consecutive places, in world units (the view spans 2 units at depth 1).
pub const PLACE_SPACING: f32 = 2.0;
/// The fake geodetic frame of the route, for the geo prior: world units are this many metres,
/// and the route runs straight from [`ROUTE_ORIGIN`] along [`ROUTE_BEARING_DEG`].
pub const METRES_PER_UNIT: f64 = 5.0;
/// Where the route starts (lat, lon): a made-up point in Trondheim.
pub const ROUTE_ORIGIN: (f64, f64) = (63.4305, 10.3951);
pub const ROUTE_BEARING_DEG: f64 = 30.0;
/// The file of a synthetic dataset that gives each frame's position.
pub const POSITIONS_FILE: &str = "positions.json";

/// The fake position of frame `index` of every condition folder (places are frames 0, 1, ...
/// along the route, [`PLACE_SPACING`] apart).
pub fn route_position(index: usize) -> crate::recognize::geo::GeoPoint {
    let origin = crate::recognize::geo::GeoPoint {
        lat: ROUTE_ORIGIN.0,
        lon: ROUTE_ORIGIN.1,
        accuracy_m: 1.0,
    };
    origin.moved(
        index as f64 * f64::from(PLACE_SPACING) * METRES_PER_UNIT,
        ROUTE_BEARING_DEG,
    )
}

/// Route distance the camera moves between consecutive frames of one place.
pub const FRAME_STEP: f32 = 0.06;

pub(super) const CELL_WIDTH: f32 = 1.0;
pub(super) const CAMERA_HEIGHT: f32 = 0.5;
const NEAR_DEPTH: f32 = 1.2;
pub(super) const FAR_DEPTH: f32 = 5.0;
/// Half the view width in world units at depth 1.
const HALF_VIEW: f32 = 1.0;
const HORIZON_FRACTION: f32 = 0.45;

/// How the vegetation looks in a condition.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Foliage {
    /// Full green crowns.
    Green,
    /// Yellow, orange, red and brown crowns.
    Autumn,
    /// Deciduous trees show bare branches only.
    Bare,
}

/// The look of one capture condition. The layout of a place never depends on it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Condition {
    /// Name used for the dataset sub-folder ("summer", "fog", ...).
    pub name: String,
    pub foliage: Foliage,
    /// Snow cover of upper surfaces and the ground, 0 (none) ..= 1 (full).
    pub snow: f32,
    /// Multiplier of all reflected light (lit windows are emissive and keep their brightness).
    pub brightness: f32,
    /// 1 keeps colours, 0 turns them grey.
    pub saturation: f32,
    /// Per-channel colour cast.
    pub tint: [f32; 3],
    /// Fog extinction per unit depth; 0 is clear air.
    pub fog_density: f32,
    pub fog_colour: [f32; 3],
    /// Standard deviation of additive per-pixel sensor noise (in [0,1] units).
    pub noise: f32,
    /// Fraction of windows lit from inside.
    pub lit_windows: f32,
    pub sky_top: [f32; 3],
    pub sky_horizon: [f32; 3],
}

impl Condition {
    fn base(name: &str) -> Condition {
        Condition {
            name: name.to_string(),
            foliage: Foliage::Green,
            snow: 0.0,
            brightness: 1.0,
            saturation: 1.0,
            tint: [1.0, 1.0, 1.0],
            fog_density: 0.0,
            fog_colour: [0.75, 0.76, 0.78],
            noise: 0.01,
            lit_windows: 0.0,
            sky_top: [0.30, 0.50, 0.85],
            sky_horizon: [0.70, 0.82, 0.95],
        }
    }
}

/// The five standard conditions: "summer", "autumn", "winter", "dusk", "fog".
pub fn standard_conditions() -> Vec<Condition> {
    let summer = Condition::base("summer");
    let autumn = Condition {
        foliage: Foliage::Autumn,
        brightness: 0.9,
        saturation: 1.1,
        tint: [1.06, 0.98, 0.88],
        sky_top: [0.45, 0.55, 0.75],
        sky_horizon: [0.78, 0.80, 0.82],
        ..Condition::base("autumn")
    };
    let winter = Condition {
        foliage: Foliage::Bare,
        snow: 0.9,
        brightness: 1.0,
        saturation: 0.45,
        tint: [0.96, 0.99, 1.06],
        noise: 0.015,
        sky_top: [0.68, 0.71, 0.76],
        sky_horizon: [0.86, 0.87, 0.89],
        ..Condition::base("winter")
    };
    let dusk = Condition {
        brightness: 0.32,
        saturation: 0.8,
        tint: [0.85, 0.82, 1.25],
        noise: 0.045,
        lit_windows: 0.45,
        sky_top: [0.10, 0.12, 0.35],
        sky_horizon: [1.0, 0.55, 0.30],
        ..Condition::base("dusk")
    };
    let fog = Condition {
        brightness: 0.92,
        saturation: 0.5,
        fog_density: 0.6,
        fog_colour: [0.74, 0.76, 0.78],
        noise: 0.03,
        sky_top: [0.72, 0.74, 0.76],
        sky_horizon: [0.74, 0.76, 0.78],
        ..Condition::base("fog")
    };
    vec![summer, autumn, winter, dusk, fog]
}

/// One of [`standard_conditions`] by name.
pub fn condition_by_name(name: &str) -> Option<Condition> {
    standard_conditions().into_iter().find(|c| c.name == name)
}

/// Render size, world seed and per-frame viewpoint jitter.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    pub width: u32,
    pub height: u32,
    /// Seed of the world layout (and of all per-frame randomness).
    pub seed: u64,
    /// Maximum random shift of the view, in pixels, per (place, condition, frame); the scale
    /// jitter moves the image border by at most the same amount.
    pub jitter_px: f32,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            width: 160,
            height: 120,
            seed: 0,
            jitter_px: 3.0,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Hashing: our own, so the images never change with a dependency's version.

fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

pub(super) fn hash2(a: u64, b: u64) -> u64 {
    mix64(a ^ mix64(b.wrapping_add(0x9e37_79b9_7f4a_7c15)))
}

pub(super) fn hash3(a: u64, b: u64, c: u64) -> u64 {
    hash2(hash2(a, b), c)
}

pub(super) fn unit(h: u64) -> f32 {
    (h >> 40) as f32 / (1u64 << 24) as f32
}

pub(super) fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

pub(super) struct Rng(u64);

impl Rng {
    pub(super) fn new(seed: u64) -> Rng {
        Rng(mix64(seed))
    }
    pub(super) fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        mix64(self.0)
    }
    fn uniform(&mut self) -> f32 {
        unit(self.next())
    }
    pub(super) fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.uniform()
    }
    fn below(&mut self, n: u32) -> u32 {
        ((self.next() >> 32) % n as u64) as u32
    }
    fn jitter_colour(&mut self, c: [f32; 3], amount: f32) -> [f32; 3] {
        let k = 1.0 + self.range(-amount, amount);
        [
            (c[0] * k + self.range(-amount, amount) * 0.5).clamp(0.0, 1.0),
            (c[1] * k + self.range(-amount, amount) * 0.5).clamp(0.0, 1.0),
            (c[2] * k + self.range(-amount, amount) * 0.5).clamp(0.0, 1.0),
        ]
    }
}

// ---------------------------------------------------------------------------------------------
// The world.

#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Kind {
    Building { cols: u32, rows: u32, pitched: bool },
    Deciduous,
    Conifer,
    Pole,
    Sign,
    Car,
}

#[derive(Clone, Copy, Debug)]
pub(super) struct Object {
    pub(super) kind: Kind,
    /// Route position of the object's centre.
    pub(super) x: f32,
    pub(super) z: f32,
    pub(super) w: f32,
    pub(super) h: f32,
    pub(super) id: u64,
    pub(super) colour: [f32; 3],
    pub(super) accent: [f32; 3],
}

const WALLS: [[f32; 3]; 6] = [
    [0.72, 0.30, 0.22],
    [0.85, 0.80, 0.65],
    [0.55, 0.58, 0.62],
    [0.90, 0.88, 0.84],
    [0.45, 0.32, 0.22],
    [0.40, 0.55, 0.62],
];
const ROOFS: [[f32; 3]; 4] = [
    [0.25, 0.22, 0.22],
    [0.55, 0.20, 0.15],
    [0.30, 0.32, 0.36],
    [0.20, 0.28, 0.22],
];
const SIGNS: [[f32; 3]; 4] = [
    [0.85, 0.12, 0.10],
    [0.10, 0.30, 0.80],
    [0.95, 0.80, 0.10],
    [0.10, 0.55, 0.25],
];
const CARS: [[f32; 3]; 5] = [
    [0.80, 0.10, 0.10],
    [0.15, 0.20, 0.60],
    [0.85, 0.85, 0.85],
    [0.12, 0.12, 0.12],
    [0.70, 0.65, 0.20],
];

pub(super) fn cell_objects(seed: u64, cell: i64, out: &mut Vec<Object>) {
    let mut rng = Rng::new(hash2(seed, cell as u64));
    let count = 2 + rng.below(2);
    for k in 0..count {
        let id = hash3(seed, cell as u64, k as u64);
        let x = (cell as f32 + rng.uniform()) * CELL_WIDTH;
        // Slightly more objects in the back: the far skyline is what neighbouring places share.
        let z = NEAR_DEPTH + (FAR_DEPTH - NEAR_DEPTH) * rng.uniform().powf(0.8);
        let pick = rng.uniform();
        let obj = if pick < 0.38 {
            let w = rng.range(0.6, 1.6);
            let wall = WALLS[rng.below(WALLS.len() as u32) as usize];
            Object {
                kind: Kind::Building {
                    cols: 2 + rng.below(4),
                    rows: 2 + rng.below(5),
                    pitched: rng.uniform() < 0.5,
                },
                x,
                z,
                w,
                h: rng.range(0.6, 2.4),
                id,
                colour: rng.jitter_colour(wall, 0.12),
                accent: ROOFS[rng.below(ROOFS.len() as u32) as usize],
            }
        } else if pick < 0.63 {
            let h = rng.range(0.5, 1.3);
            Object {
                kind: Kind::Deciduous,
                x,
                z,
                w: h * rng.range(0.45, 0.7),
                h,
                id,
                colour: [
                    rng.range(0.1, 0.25),
                    rng.range(0.38, 0.55),
                    rng.range(0.08, 0.18),
                ],
                accent: [0.30, 0.22, 0.14],
            }
        } else if pick < 0.8 {
            let h = rng.range(0.6, 1.6);
            Object {
                kind: Kind::Conifer,
                x,
                z,
                w: h * rng.range(0.35, 0.5),
                h,
                id,
                colour: [
                    rng.range(0.05, 0.12),
                    rng.range(0.22, 0.32),
                    rng.range(0.1, 0.16),
                ],
                accent: [0.28, 0.2, 0.12],
            }
        } else if pick < 0.92 {
            Object {
                kind: Kind::Pole,
                x,
                z,
                w: rng.range(0.35, 0.6),
                h: rng.range(1.0, 1.8),
                id,
                colour: [0.32, 0.26, 0.2],
                accent: [0.2, 0.2, 0.2],
            }
        } else {
            Object {
                kind: Kind::Sign,
                x,
                z,
                w: rng.range(0.25, 0.55),
                h: rng.range(0.5, 0.9),
                id,
                colour: SIGNS[rng.below(SIGNS.len() as u32) as usize],
                accent: [0.95, 0.95, 0.95],
            }
        };
        out.push(obj);
    }
}

/// Cars parked near the camera: they belong to one (place, condition), so they are the same in
/// every frame of a scene but differ between conditions, like real transient clutter.
pub(super) fn transient_objects(
    seed: u64,
    place: u64,
    condition: &Condition,
    out: &mut Vec<Object>,
) {
    let mut rng = Rng::new(hash3(seed ^ 0x5eed_ca75, place, name_hash(&condition.name)));
    let count = rng.below(3);
    let cam = place as f32 * PLACE_SPACING;
    for k in 0..count {
        let z = rng.range(1.3, 1.9);
        out.push(Object {
            kind: Kind::Car,
            x: cam + rng.range(-1.0, 1.0) * z,
            z,
            w: rng.range(0.45, 0.6),
            h: rng.range(0.28, 0.36),
            id: hash2(rng.next(), k as u64),
            colour: CARS[rng.below(CARS.len() as u32) as usize],
            accent: [0.12, 0.14, 0.17],
        });
    }
}

// ---------------------------------------------------------------------------------------------
// Rendering.

struct Camera {
    x: f32,
    focal: f32,
    centre_x: f32,
    horizon: f32,
}

impl Camera {
    fn screen_x(&self, wx: f32, z: f32) -> f32 {
        self.centre_x + (wx - self.x) / z * self.focal
    }
    fn screen_y(&self, height: f32, z: f32) -> f32 {
        self.horizon + (CAMERA_HEIGHT - height) / z * self.focal
    }
}

struct Canvas {
    width: usize,
    height: usize,
    rgb: Vec<[f32; 3]>,
    depth: Vec<f32>,
    /// Emissive pixels ignore the condition's brightness (lit windows at dusk).
    emissive: Vec<bool>,
    /// The class id of every pixel ([`CLASS_NAMES`]), and which landmark instance drew it
    /// (0: none; `k` is `instances[k - 1]`).
    class: Vec<u8>,
    instance: Vec<u32>,
    instances: Vec<Instance>,
    /// What `put` draws as: set by the object being drawn.
    pen_class: u8,
    pen_instance: u32,
}

/// A landmark the renderer drew: its class and its world identity (stable across conditions).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Instance {
    class: u8,
    world_id: u64,
}

impl Canvas {
    fn put(&mut self, x: usize, y: usize, colour: [f32; 3], z: f32) {
        let i = y * self.width + x;
        self.rgb[i] = colour;
        self.depth[i] = z;
        self.emissive[i] = false;
        self.class[i] = self.pen_class;
        self.instance[i] = self.pen_instance;
    }
    fn put_emissive(&mut self, x: usize, y: usize, colour: [f32; 3], z: f32) {
        self.put(x, y, colour, z);
        self.emissive[y * self.width + x] = true;
    }
    /// Draw with `class`, as no landmark.
    fn pen(&mut self, class: u8) {
        self.pen_class = class;
        self.pen_instance = 0;
    }
    /// Draw with `class`, as the landmark `world_id` (registered on first use).
    fn pen_landmark(&mut self, class: u8, world_id: u64) {
        self.pen_class = class;
        let instance = Instance { class, world_id };
        if self.pen_instance > 0 && self.instances[self.pen_instance as usize - 1] == instance {
            return;
        }
        self.pen_instance = match self.instances.iter().position(|i| *i == instance) {
            Some(k) => k as u32 + 1,
            None => {
                self.instances.push(instance);
                self.instances.len() as u32
            }
        };
    }
}

/// The classes the renderer draws, by id (the label map's pixel values): the default classes
/// without the person it never draws.
pub const CLASS_NAMES: [&str; 7] = {
    let all = crate::features::landmarks::DEFAULT_CLASSES;
    [all[0], all[1], all[2], all[3], all[4], all[5], all[6]]
};
/// The classes of the world that stay put across conditions.
pub const STATIC_CLASSES: [&str; 5] = crate::features::landmarks::DEFAULT_STATIC_CLASSES;
const SKY: u8 = 0;
const ROAD: u8 = 1;
const BUILDING: u8 = 2;
const VEGETATION: u8 = 3;
const POLE: u8 = 4;
const SIGN: u8 = 5;
const CAR: u8 = 6;
/// A landmark smaller than this many visible pixels is not reported.
const MIN_LANDMARK_PIXELS: usize = 6;

/// A frame with what the renderer knows about it.
pub struct AnnotatedFrame {
    pub image: RgbImage,
    /// One class id per pixel ([`CLASS_NAMES`]).
    pub labels: image::GrayImage,
    /// Signs, poles, windows and cars with at least a few visible pixels.
    pub landmarks: Vec<LandmarkBox>,
}

pub(super) const SNOW: [f32; 3] = [0.95, 0.96, 0.98];

pub(super) fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

pub(super) fn scale(c: [f32; 3], k: f32) -> [f32; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

/// Pixel span [lo, hi) of a screen interval, clipped to [0, limit).
fn span(a: f32, b: f32, limit: usize) -> (usize, usize) {
    let lo = a.min(b).floor().max(0.0);
    let hi = a.max(b).ceil().min(limit as f32);
    if hi <= lo {
        (0, 0)
    } else {
        (lo as usize, hi as usize)
    }
}

pub(super) fn autumn_colour(id: u64) -> [f32; 3] {
    const PALETTE: [[f32; 3]; 4] = [
        [0.85, 0.55, 0.10],
        [0.80, 0.25, 0.08],
        [0.90, 0.75, 0.20],
        [0.50, 0.30, 0.12],
    ];
    PALETTE[(hash2(id, 7) % 4) as usize]
}

fn draw_object(canvas: &mut Canvas, cam: &Camera, obj: &Object, cond: &Condition) {
    let z = obj.z;
    let left = cam.screen_x(obj.x - obj.w / 2.0, z);
    let right = cam.screen_x(obj.x + obj.w / 2.0, z);
    let bottom = cam.screen_y(0.0, z);
    let px_per_unit = cam.focal / z;
    match obj.kind {
        Kind::Building {
            cols,
            rows,
            pitched,
        } => {
            canvas.pen(BUILDING);
            let top = cam.screen_y(obj.h, z);
            let (x0, x1) = span(left, right, canvas.width);
            let (y0, y1) = span(top, bottom, canvas.height);
            let snow_band = (0.05 * px_per_unit).max(1.0);
            for y in y0..y1 {
                let v = (y as f32 + 0.5 - top) / (bottom - top);
                for x in x0..x1 {
                    let u = (x as f32 + 0.5 - left) / (right - left);
                    let cu = u * cols as f32;
                    let cv = v * (rows as f32 + 0.6);
                    let in_window = cu.fract() > 0.28
                        && cu.fract() < 0.72
                        && cv.fract() > 0.35
                        && cv.fract() < 0.8
                        && cv < rows as f32;
                    if in_window {
                        let window = hash3(obj.id, cu as u64, cv as u64);
                        canvas.pen_landmark(BUILDING, window);
                        if unit(window) < cond.lit_windows {
                            canvas.put_emissive(x, y, [1.0, 0.82, 0.45], z);
                        } else {
                            canvas.put(x, y, [0.12, 0.15, 0.2], z);
                        }
                        canvas.pen(BUILDING);
                        continue;
                    }
                    let texel = hash3(obj.id, (u * 14.0) as u64, (v * 20.0) as u64);
                    let mut c = scale(obj.colour, 0.93 + 0.14 * unit(texel));
                    if !pitched && (y as f32 + 0.5 - top) < snow_band {
                        c = mix(obj.accent, SNOW, cond.snow);
                    }
                    canvas.put(x, y, c, z);
                }
            }
            if pitched {
                let apex = cam.screen_y(obj.h + 0.35 * obj.w, z);
                let (y0, y1) = span(apex, top, canvas.height);
                let centre = (left + right) / 2.0;
                let half = (right - left) / 2.0 * 1.08;
                for y in y0..y1 {
                    let t = (y as f32 + 0.5 - apex) / (top - apex);
                    let (x0, x1) = span(centre - half * t, centre + half * t, canvas.width);
                    for x in x0..x1 {
                        let texel = hash3(obj.id ^ 0x1234, x as u64 / 2, y as u64 / 2);
                        let snowy = unit(texel) < cond.snow;
                        let c = if snowy { SNOW } else { obj.accent };
                        canvas.put(x, y, c, z);
                    }
                }
            }
        }
        Kind::Deciduous | Kind::Conifer => {
            canvas.pen(VEGETATION);
            let trunk_half = (0.035 * obj.h * px_per_unit).max(0.5);
            let centre = (left + right) / 2.0;
            let trunk_top_h = if obj.kind == Kind::Conifer {
                0.2 * obj.h
            } else {
                0.5 * obj.h
            };
            let (x0, x1) = span(centre - trunk_half, centre + trunk_half, canvas.width);
            let (y0, y1) = span(cam.screen_y(trunk_top_h, z), bottom, canvas.height);
            for y in y0..y1 {
                for x in x0..x1 {
                    canvas.put(x, y, obj.accent, z);
                }
            }
            let crown_top = cam.screen_y(obj.h, z);
            let crown_bottom = cam.screen_y(trunk_top_h * 0.8, z);
            let half = (right - left) / 2.0;
            let (y0, y1) = span(crown_top, crown_bottom, canvas.height);
            let (x0, x1) = span(left, right, canvas.width);
            for y in y0..y1 {
                let v = (y as f32 + 0.5 - crown_top) / (crown_bottom - crown_top);
                for x in x0..x1 {
                    let du = (x as f32 + 0.5 - centre) / half;
                    let texel = hash3(obj.id, ((du + 1.0) * 8.0) as u64, (v * 12.0) as u64);
                    let rough = 0.85 + 0.25 * unit(texel);
                    if obj.kind == Kind::Conifer {
                        // Three stacked tiers; the upper part of each tier catches snow.
                        let tier = (v * 3.0).fract();
                        let width = (0.35 + 0.65 * v) * (0.55 + 0.45 * tier) * rough;
                        if du.abs() > width {
                            continue;
                        }
                        let c = if tier < 0.4 && unit(texel ^ 0xabc) < cond.snow {
                            SNOW
                        } else {
                            obj.colour
                        };
                        canvas.put(x, y, scale(c, rough), z);
                    } else {
                        let dv = (v - 0.5) * 2.0;
                        if du * du + dv * dv > rough * rough {
                            continue;
                        }
                        match cond.foliage {
                            Foliage::Green => canvas.put(x, y, scale(obj.colour, rough), z),
                            Foliage::Autumn => {
                                let leaf = if unit(texel ^ 0x77) < 0.5 {
                                    autumn_colour(obj.id)
                                } else {
                                    autumn_colour(obj.id + 1)
                                };
                                canvas.put(x, y, scale(leaf, rough), z)
                            }
                            Foliage::Bare => {
                                // Sparse branches: the background shows through.
                                let branch = hash3(obj.id ^ 0xb4a, x as u64, y as u64);
                                if unit(branch) < 0.3 {
                                    let c = if dv < 0.0 && unit(branch ^ 0x5) < cond.snow * 0.5 {
                                        SNOW
                                    } else {
                                        obj.accent
                                    };
                                    canvas.put(x, y, c, z);
                                }
                            }
                        }
                    }
                }
            }
        }
        Kind::Pole => {
            canvas.pen_landmark(POLE, obj.id);
            let centre = (left + right) / 2.0;
            let half = (0.02 * px_per_unit).max(0.5);
            let top = cam.screen_y(obj.h, z);
            let (x0, x1) = span(centre - half, centre + half, canvas.width);
            let (y0, y1) = span(top, bottom, canvas.height);
            for y in y0..y1 {
                for x in x0..x1 {
                    canvas.put(x, y, obj.colour, z);
                }
            }
            let bar_y = cam.screen_y(obj.h * 0.92, z);
            let thick = (0.025 * px_per_unit).max(1.0);
            let (y0, y1) = span(bar_y - thick, bar_y, canvas.height);
            let (x0, x1) = span(left, right, canvas.width);
            for y in y0..y1 {
                for x in x0..x1 {
                    canvas.put(x, y, obj.accent, z);
                }
            }
        }
        Kind::Sign => {
            canvas.pen_landmark(SIGN, obj.id);
            let centre = (left + right) / 2.0;
            let half = (0.015 * px_per_unit).max(0.5);
            let board_bottom = cam.screen_y(obj.h - 0.3, z);
            let top = cam.screen_y(obj.h, z);
            let (x0, x1) = span(centre - half, centre + half, canvas.width);
            let (y0, y1) = span(board_bottom, bottom, canvas.height);
            for y in y0..y1 {
                for x in x0..x1 {
                    canvas.put(x, y, [0.45, 0.45, 0.47], z);
                }
            }
            let (x0, x1) = span(left, right, canvas.width);
            let (y0, y1) = span(top, board_bottom, canvas.height);
            let snow_band = (0.03 * px_per_unit).max(1.0);
            for y in y0..y1 {
                let v = (y as f32 + 0.5 - top) / (board_bottom - top);
                for x in x0..x1 {
                    let u = (x as f32 + 0.5 - left) / (right - left);
                    let border = !(0.12..=0.88).contains(&u)
                        || !(0.15..=0.85).contains(&v)
                        || (v - 0.5).abs() < 0.06;
                    let mut c = if border { obj.accent } else { obj.colour };
                    if (y as f32 + 0.5 - top) < snow_band && cond.snow > 0.5 {
                        c = SNOW;
                    }
                    canvas.put(x, y, c, z);
                }
            }
        }
        Kind::Car => {
            canvas.pen_landmark(CAR, obj.id);
            let body_top = cam.screen_y(obj.h * 0.6, z);
            let cabin_top = cam.screen_y(obj.h, z);
            let wheel = cam.screen_y(0.08, z);
            let (x0, x1) = span(left, right, canvas.width);
            let (y0, y1) = span(body_top, wheel, canvas.height);
            for y in y0..y1 {
                for x in x0..x1 {
                    canvas.put(x, y, obj.colour, z);
                }
            }
            let (y0, y1) = span(wheel, bottom, canvas.height);
            for y in y0..y1 {
                for x in x0..x1 {
                    let u = (x as f32 + 0.5 - left) / (right - left);
                    if (0.1..0.3).contains(&u) || (0.7..0.9).contains(&u) {
                        canvas.put(x, y, [0.05, 0.05, 0.05], z);
                    }
                }
            }
            let inset = (right - left) * 0.2;
            let (x0, x1) = span(left + inset, right - inset, canvas.width);
            let (y0, y1) = span(cabin_top, body_top, canvas.height);
            let snow_band = (0.03 * px_per_unit).max(1.0);
            for y in y0..y1 {
                for x in x0..x1 {
                    let c = if (y as f32 + 0.5 - cabin_top) < snow_band && cond.snow > 0.5 {
                        SNOW
                    } else {
                        obj.accent
                    };
                    canvas.put(x, y, c, z);
                }
            }
        }
    }
}

pub(super) fn ground_colour(seed: u64, wx: f32, z: f32, cond: &Condition) -> [f32; 3] {
    let patch = hash3(
        seed ^ 0x6a0d,
        (wx * 3.0).floor() as i64 as u64,
        (z * 5.0).floor() as i64 as u64,
    );
    let region = hash2(seed ^ 0x4e61, (wx / 6.0).floor() as i64 as u64);
    let grass = match cond.foliage {
        Foliage::Green => [0.30, 0.50, 0.20],
        Foliage::Autumn => [0.45, 0.42, 0.22],
        Foliage::Bare => [0.42, 0.40, 0.30],
    };
    let gravel = [0.50, 0.47, 0.43];
    let base = if unit(region) < 0.6 { grass } else { gravel };
    let c = scale(base, 0.85 + 0.3 * unit(patch));
    if unit(patch ^ 0x51) < cond.snow {
        scale(SNOW, 0.93 + 0.07 * unit(patch))
    } else {
        c
    }
}

/// Deterministic render of `place` under `condition`, frame `frame` of a short sequence (the
/// viewpoint moves a little along the route with each frame, plus a small per-frame jitter).
pub fn render_frame(place: u64, condition: &Condition, frame: u32, cfg: &SynthConfig) -> RgbImage {
    render_annotated(place, condition, frame, cfg).image
}

/// [`render_frame`] with the label map and the landmark boxes of what it drew.
pub fn render_annotated(
    place: u64,
    condition: &Condition,
    frame: u32,
    cfg: &SynthConfig,
) -> AnnotatedFrame {
    let width = cfg.width as usize;
    let height = cfg.height as usize;
    if width == 0 || height == 0 {
        return AnnotatedFrame {
            image: RgbImage::new(cfg.width, cfg.height),
            labels: image::GrayImage::new(cfg.width, cfg.height),
            landmarks: Vec::new(),
        };
    }
    let mut jitter = Rng::new(hash3(
        cfg.seed ^ 0x1177,
        place,
        hash2(name_hash(&condition.name), frame as u64),
    ));
    let j = cfg.jitter_px.max(0.0);
    let shift_x = jitter.range(-j, j);
    let shift_y = jitter.range(-j, j) * 0.5;
    let half_w = width as f32 / 2.0;
    let zoom = 1.0 + jitter.range(-j, j) / half_w.max(1.0);
    let cam = Camera {
        x: place as f32 * PLACE_SPACING + frame as f32 * FRAME_STEP,
        focal: half_w / HALF_VIEW * zoom,
        centre_x: half_w + shift_x,
        horizon: height as f32 * HORIZON_FRACTION + shift_y,
    };

    let mut canvas = Canvas {
        width,
        height,
        rgb: vec![[0.0; 3]; width * height],
        depth: vec![f32::INFINITY; width * height],
        emissive: vec![false; width * height],
        class: vec![SKY; width * height],
        instance: vec![0; width * height],
        instances: Vec::new(),
        pen_class: SKY,
        pen_instance: 0,
    };
    for y in 0..height {
        let row = y as f32 + 0.5;
        if row < cam.horizon {
            let t = (row / cam.horizon.max(1.0)).clamp(0.0, 1.0);
            let c = mix(condition.sky_top, condition.sky_horizon, t * t);
            for x in 0..width {
                canvas.rgb[y * width + x] = c;
            }
        } else {
            canvas.class[y * width..(y + 1) * width].fill(ROAD);
            let z = (CAMERA_HEIGHT * cam.focal / (row - cam.horizon).max(0.25)).min(60.0);
            for x in 0..width {
                let wx = cam.x + (x as f32 + 0.5 - cam.centre_x) * z / cam.focal;
                let i = y * width + x;
                canvas.rgb[i] = ground_colour(cfg.seed, wx, z, condition);
                canvas.depth[i] = z;
            }
        }
    }

    let mut objects = Vec::with_capacity(48);
    let reach = (FAR_DEPTH * HALF_VIEW * 1.1 + 2.0 + j / half_w.max(1.0) * FAR_DEPTH) / CELL_WIDTH;
    let first = ((cam.x / CELL_WIDTH) - reach).floor() as i64;
    let last = ((cam.x / CELL_WIDTH) + reach).ceil() as i64;
    for cell in first..=last {
        cell_objects(cfg.seed, cell, &mut objects);
    }
    transient_objects(cfg.seed, place, condition, &mut objects);
    // Painter's order: far first.
    objects.sort_by(|a, b| b.z.total_cmp(&a.z).then(a.id.cmp(&b.id)));
    for obj in &objects {
        let left = cam.screen_x(obj.x - obj.w, obj.z);
        let right = cam.screen_x(obj.x + obj.w, obj.z);
        if right < 0.0 || left > width as f32 {
            continue;
        }
        draw_object(&mut canvas, &cam, obj, condition);
    }

    let mut img = RgbImage::new(cfg.width, cfg.height);
    let noise_seed = hash3(
        cfg.seed ^ 0x9013e,
        place,
        hash2(name_hash(&condition.name), frame as u64),
    );
    let develop = Develop::new(condition, noise_seed);
    for (i, px) in img.pixels_mut().enumerate() {
        px.0 = develop.pixel(canvas.rgb[i], canvas.emissive[i], canvas.depth[i], i);
    }
    let landmarks = visible_landmarks(&canvas);
    let labels = image::GrayImage::from_raw(cfg.width, cfg.height, canvas.class)
        .unwrap_or_else(|| image::GrayImage::new(cfg.width, cfg.height));
    AnnotatedFrame {
        image: img,
        labels,
        landmarks,
    }
}

/// The bounding box of every landmark instance's visible pixels (occlusion included, since a
/// nearer object overwrote them), in the order the instances were first drawn.
fn visible_landmarks(canvas: &Canvas) -> Vec<LandmarkBox> {
    let mut extent = vec![(usize::MAX, usize::MAX, 0usize, 0usize, 0usize); canvas.instances.len()];
    for (i, &instance) in canvas.instance.iter().enumerate() {
        if instance == 0 {
            continue;
        }
        let (x, y) = (i % canvas.width, i / canvas.width);
        let e = &mut extent[instance as usize - 1];
        e.0 = e.0.min(x);
        e.1 = e.1.min(y);
        e.2 = e.2.max(x + 1);
        e.3 = e.3.max(y + 1);
        e.4 += 1;
    }
    canvas
        .instances
        .iter()
        .zip(extent)
        .filter(|(_, e)| e.4 >= MIN_LANDMARK_PIXELS)
        .map(|(instance, (x0, y0, x1, y1, _))| {
            let label = match instance.class {
                BUILDING => "window",
                class => CLASS_NAMES[class as usize],
            };
            LandmarkBox::new(
                x0 as f32,
                y0 as f32,
                (x1 - x0) as f32,
                (y1 - y0) as f32,
                Some(label),
            )
        })
        .collect()
}

/// The condition's light, colour cast, saturation, fog and sensor noise applied to a rendered
/// colour: shared by the perspective and the panorama renderers so a condition looks the same in
/// both.
pub(super) struct Develop<'a> {
    condition: &'a Condition,
    noise_seed: u64,
    sigma: f32,
}

impl<'a> Develop<'a> {
    pub(super) fn new(condition: &'a Condition, noise_seed: u64) -> Develop<'a> {
        Develop {
            condition,
            noise_seed,
            sigma: condition.noise * 3f32.sqrt(),
        }
    }

    /// `fog_distance` is in world units (infinite for the sky); `index` picks the pixel's noise.
    pub(super) fn pixel(
        &self,
        colour: [f32; 3],
        emissive: bool,
        fog_distance: f32,
        index: usize,
    ) -> [u8; 3] {
        let condition = self.condition;
        let mut c = colour;
        if !emissive {
            c = scale(c, condition.brightness);
        }
        c = [
            c[0] * condition.tint[0],
            c[1] * condition.tint[1],
            c[2] * condition.tint[2],
        ];
        let luma = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
        c = mix([luma; 3], c, condition.saturation);
        if condition.fog_density > 0.0 {
            let transmission = (-condition.fog_density * fog_distance).exp();
            c = mix(
                scale(condition.fog_colour, condition.brightness),
                c,
                transmission,
            );
        }
        if self.sigma > 0.0 {
            let n = unit(hash2(self.noise_seed, index as u64)) * 2.0 - 1.0;
            let d = n * self.sigma;
            c = [c[0] + d, c[1] + d, c[2] + d];
        }
        [to_u8(c[0]), to_u8(c[1]), to_u8(c[2])]
    }
}

fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

/// Errors writing a synthetic dataset.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("cannot create {path}: {source}")]
    CreateDir {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("invalid synthetic dataset request: {0}")]
    Invalid(String),
}

/// File name of frame `index` in a written dataset ("frame-00042.png").
pub fn frame_file_name(index: u64) -> String {
    format!("frame-{index:05}.png")
}

/// Writes `out/<condition>/frame-NNNNN.png` for places `0..places` (frame 0 of each place), so the
/// same file index is the same place in every condition, with each frame's label map in
/// `out/<condition>/labels/` and its landmark boxes in `out/<condition>/landmarks.json`
/// ([`super::annotations`]). `on_frame` is called once per written frame (from worker threads)
/// for progress reporting.
pub fn write_dataset(
    out: &Path,
    places: u64,
    conditions: &[Condition],
    cfg: &SynthConfig,
    on_frame: &(dyn Fn() + Sync),
) -> Result<(), SynthError> {
    use super::annotations::{self, LandmarkFile};
    use rayon::prelude::*;
    if conditions.is_empty() {
        return Err(SynthError::Invalid("no conditions".into()));
    }
    if cfg.width < 8 || cfg.height < 8 {
        return Err(SynthError::Invalid(format!(
            "size {}x{} is below 8x8",
            cfg.width, cfg.height
        )));
    }
    for cond in conditions {
        let dir = out.join(&cond.name).join(annotations::LABELS_DIR);
        std::fs::create_dir_all(&dir).map_err(|source| SynthError::CreateDir {
            path: dir.clone(),
            source,
        })?;
    }
    let jobs: Vec<(usize, u64)> = (0..conditions.len())
        .flat_map(|c| (0..places).map(move |p| (c, p)))
        .collect();
    let boxes: Vec<Vec<LandmarkBox>> = jobs
        .par_iter()
        .map(|&(c, place)| {
            let cond = &conditions[c];
            let frame = render_annotated(place, cond, 0, cfg);
            let folder = out.join(&cond.name);
            let path = folder.join(frame_file_name(place));
            frame
                .image
                .save(&path)
                .map_err(|source| SynthError::Write {
                    path: path.clone(),
                    source,
                })?;
            let labels = annotations::label_map_path(&folder, &path);
            frame
                .labels
                .save(&labels)
                .map_err(|source| SynthError::Write {
                    path: labels,
                    source,
                })?;
            on_frame();
            Ok(frame.landmarks)
        })
        .collect::<Result<_, SynthError>>()?;
    for (c, cond) in conditions.iter().enumerate() {
        let file = LandmarkFile {
            classes: CLASS_NAMES.iter().map(|s| s.to_string()).collect(),
            static_classes: STATIC_CLASSES.iter().map(|s| s.to_string()).collect(),
            frames: jobs
                .iter()
                .zip(&boxes)
                .filter(|((job_c, _), _)| *job_c == c)
                .map(|((_, place), b)| (frame_file_name(*place), b.clone()))
                .collect(),
        };
        let folder = out.join(&cond.name);
        annotations::write_landmarks(&folder, &file).map_err(|source| SynthError::Write {
            path: folder.join(annotations::LANDMARKS_FILE),
            source: image::ImageError::IoError(source),
        })?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const PINNED_DIGEST: u64 = 0x69e1_4e70_6e3b_caa1;

    fn small() -> SynthConfig {
        SynthConfig {
            width: 64,
            height: 48,
            seed: 7,
            jitter_px: 2.0,
        }
    }

    fn mean_abs_diff(a: &RgbImage, b: &RgbImage) -> f64 {
        let total: u64 = a
            .as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(&x, &y)| (x as i64 - y as i64).unsigned_abs())
            .sum();
        total as f64 / a.as_raw().len() as f64
    }

    /// Mean absolute difference of 4x4 block means: compares structure, not sensor noise.
    fn block_diff(a: &RgbImage, b: &RgbImage) -> f64 {
        let blocks = |img: &RgbImage| {
            let (w, h) = (img.width() / 4, img.height() / 4);
            let mut out = vec![0.0f64; (w * h * 3) as usize];
            for (x, y, p) in img.enumerate_pixels() {
                let (bx, by) = (x / 4, y / 4);
                if bx < w && by < h {
                    for c in 0..3 {
                        out[((by * w + bx) * 3) as usize + c] += p.0[c] as f64 / 16.0;
                    }
                }
            }
            out
        };
        let (ba, bb) = (blocks(a), blocks(b));
        ba.iter().zip(&bb).map(|(x, y)| (x - y).abs()).sum::<f64>() / ba.len() as f64
    }

    /// A digest of the perspective renders (pixels and label maps) across conditions, sizes,
    /// frames and jitter: the docs show these images, so a refactor must not move one pixel.
    #[test]
    fn perspective_renders_are_pinned() {
        let mut digest = 0xcbf2_9ce4_8422_2325u64;
        let mut feed = |bytes: &[u8]| {
            for &b in bytes {
                digest = (digest ^ b as u64).wrapping_mul(0x0100_0000_01b3);
            }
        };
        let sizes = [(64, 48, 2.0), (160, 120, 3.0), (97, 31, 0.0)];
        for (width, height, jitter_px) in sizes {
            let cfg = SynthConfig {
                width,
                height,
                seed: 11,
                jitter_px,
            };
            for cond in standard_conditions() {
                for place in [0u64, 3, 17] {
                    let frame = render_annotated(place, &cond, place as u32 % 3, &cfg);
                    feed(frame.image.as_raw());
                    feed(frame.labels.as_raw());
                    feed(format!("{:?}", frame.landmarks).as_bytes());
                }
            }
        }
        println!("perspective digest {digest:#018x}");
        assert_eq!(digest, PINNED_DIGEST);
    }

    #[test]
    fn conditions_have_the_standard_names() {
        let names: Vec<String> = standard_conditions().into_iter().map(|c| c.name).collect();
        assert_eq!(names, ["summer", "autumn", "winter", "dusk", "fog"]);
        assert!(condition_by_name("fog").is_some());
        assert!(condition_by_name("spring").is_none());
    }

    #[test]
    fn render_is_deterministic_and_seed_dependent() {
        let cond = condition_by_name("dusk").unwrap();
        let a = render_frame(12, &cond, 1, &small());
        let b = render_frame(12, &cond, 1, &small());
        assert_eq!(a.dimensions(), (64, 48));
        assert_eq!(a.as_raw(), b.as_raw());
        let other_seed = SynthConfig { seed: 8, ..small() };
        assert_ne!(a.as_raw(), render_frame(12, &cond, 1, &other_seed).as_raw());
    }

    #[test]
    fn frames_of_one_place_differ_less_than_different_places() {
        let cfg = SynthConfig {
            width: 96,
            height: 72,
            ..small()
        };
        for cond in standard_conditions() {
            let mut within = 0.0;
            let mut between = 0.0;
            for place in 0..12u64 {
                let f0 = render_frame(place * 5, &cond, 0, &cfg);
                within += block_diff(&f0, &render_frame(place * 5, &cond, 1, &cfg));
                between += block_diff(&f0, &render_frame(place * 5 + 3, &cond, 0, &cfg));
            }
            assert!(
                within * 1.3 < between,
                "{}: within {within} between {between}",
                cond.name
            );
        }
    }

    #[test]
    fn conditions_change_the_look() {
        let cfg = small();
        let conds = standard_conditions();
        let summer = render_frame(3, &conds[0], 0, &cfg);
        for cond in &conds[1..] {
            let other = render_frame(3, cond, 0, &cfg);
            assert!(
                mean_abs_diff(&summer, &other) > 8.0,
                "{} looks like summer",
                cond.name
            );
        }
        let mean = |img: &RgbImage| {
            img.as_raw().iter().map(|&v| v as f64).sum::<f64>() / img.as_raw().len() as f64
        };
        let winter = render_frame(3, &conds[2], 0, &cfg);
        let dusk = render_frame(3, &conds[3], 0, &cfg);
        assert!(mean(&winter) > mean(&summer), "snow brightens");
        assert!(mean(&dusk) < mean(&summer) * 0.6, "dusk is dark");
    }

    #[test]
    fn write_dataset_lays_out_condition_folders() {
        let dir = tempfile::tempdir().unwrap();
        let conds: Vec<Condition> = standard_conditions().into_iter().take(2).collect();
        let count = std::sync::atomic::AtomicUsize::new(0);
        let bump = || {
            count.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        };
        write_dataset(dir.path(), 3, &conds, &small(), &bump).unwrap();
        assert_eq!(count.into_inner(), 6);
        let img = image::open(dir.path().join("autumn").join("frame-00002.png"))
            .unwrap()
            .to_rgb8();
        assert_eq!(
            img.as_raw(),
            render_frame(2, &conds[1], 0, &small()).as_raw()
        );
        let folder = dir.path().join("autumn");
        let labels = image::open(folder.join("labels").join("frame-00002.png"))
            .unwrap()
            .to_luma8();
        assert_eq!(labels.dimensions(), (64, 48));
        let file = super::super::annotations::read_landmarks(&folder)
            .unwrap()
            .unwrap();
        assert_eq!(file.frames.len(), 3);
        assert_eq!(file.classes.len(), CLASS_NAMES.len());
        for boxes in file.frames.values() {
            assert!(crate::features::validate_boxes(boxes, 64, 48).is_ok());
        }
    }

    #[test]
    fn label_maps_and_boxes_describe_what_was_drawn() {
        let cfg = SynthConfig {
            width: 160,
            height: 120,
            ..small()
        };
        let cond = condition_by_name("summer").unwrap();
        let mut labels_seen = std::collections::BTreeSet::new();
        let mut classes_seen = std::collections::BTreeSet::new();
        for place in 0..20 {
            let frame = render_annotated(place, &cond, 0, &cfg);
            // The annotations do not change the pixels.
            assert_eq!(
                frame.image.as_raw(),
                render_frame(place, &cond, 0, &cfg).as_raw()
            );
            let labels = frame.labels.as_raw();
            classes_seen.extend(labels.iter().copied());
            // Sky stays above the horizon and road below it.
            assert!(labels[..160].iter().all(|&c| c != ROAD));
            assert!(labels[labels.len() - 160..].iter().all(|&c| c != SKY));
            assert!(labels.iter().all(|&c| (c as usize) < CLASS_NAMES.len()));
            for b in &frame.landmarks {
                let label = b.label.clone().unwrap();
                let class = match label.as_str() {
                    "window" => BUILDING,
                    name => CLASS_NAMES.iter().position(|c| *c == name).unwrap() as u8,
                };
                // Every box holds pixels of its class.
                let [x, y, w, h] = b.bbox;
                let mut inside = 0;
                for yy in y as u32..(y + h) as u32 {
                    for xx in x as u32..(x + w) as u32 {
                        inside += usize::from(frame.labels.get_pixel(xx, yy).0[0] == class);
                    }
                }
                assert!(
                    inside >= MIN_LANDMARK_PIXELS,
                    "{label} box without its pixels"
                );
                labels_seen.insert(label);
            }
        }
        for name in ["window", "pole", "sign", "car"] {
            assert!(labels_seen.contains(name), "no {name} box in 20 places");
        }
        assert_eq!(classes_seen.len(), CLASS_NAMES.len());
    }

    #[test]
    fn a_landmark_keeps_its_box_across_conditions() {
        let cfg = SynthConfig {
            width: 160,
            height: 120,
            jitter_px: 0.0,
            ..small()
        };
        let conds = standard_conditions();
        let summer = render_annotated(4, &conds[0], 0, &cfg);
        let winter = render_annotated(4, &conds[2], 0, &cfg);
        let matched = summer
            .landmarks
            .iter()
            .filter(|a| a.label.as_deref() != Some("car"))
            .filter(|a| {
                winter
                    .landmarks
                    .iter()
                    .any(|b| b.label == a.label && a.iou(b) > 0.9)
            })
            .count();
        let static_boxes = summer
            .landmarks
            .iter()
            .filter(|a| a.label.as_deref() != Some("car"))
            .count();
        assert!(static_boxes > 0);
        assert!(
            matched * 10 >= static_boxes * 8,
            "{matched} of {static_boxes}"
        );
    }
}
