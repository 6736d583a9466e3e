//! Omnidirectional frames for FOMP: an equirectangular panorama split into `a` equal views
//! (vertical strips, each `360 / a` degrees wide), every (view, modality) described on its own,
//! and a phone's perspective frame warped onto the same cylinder so that it can be matched
//! against a sector of a panorama.
//!
//! Conventions:
//! - A panorama covers 360 degrees across its width and `360 * height / width` degrees down,
//!   centred on the horizon (so width >= 2 * height; 2:1 is the full sphere). View `i` is the
//!   columns `[i * W / a, (i + 1) * W / a)`.
//! - Depth frames hold millimetres (16-bit PNG, 0 = no reading; a [`Frame`] decoded from one
//!   holds `mm / 65535`). They are described as inverse depth (1 / metres, clipped to 1), so near
//!   structure dominates and "no reading" is 0 like the sky; depth is never CLAHE-normalised,
//!   since light does not change it.
//! - The descriptor of a panorama is modality-major: for modality `j`, its `a` views in order,
//!   each a unit vector of length `d_j` (or zero when the view has no signal). This is the layout
//!   of the FOMP solver's rows.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::{describe_modalities, DescriptorConfig, DescriptorKind, Frame, Prenormalise};

/// How a frame maps pixels to directions.
#[derive(Serialize, Deserialize, Clone, Copy, PartialEq, Eq, Debug, Default)]
#[serde(rename_all = "lowercase")]
pub enum Projection {
    /// A pinhole camera (phones, headsets, most robots).
    #[default]
    Perspective,
    /// 360 degrees across the width, `360 * height / width` degrees down, centred on the horizon.
    Equirectangular,
}

/// Which sensor a modality reads.
#[derive(Serialize, Deserialize, Clone, Copy, PartialEq, Eq, Hash, Debug)]
#[serde(rename_all = "lowercase")]
pub enum Sensor {
    Intensity,
    Depth,
}

/// One FOMP modality: a descriptor of one sensor's view, named `hog` or `depth-hog`.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
pub struct ViewModality {
    pub sensor: Sensor,
    pub kind: DescriptorKind,
}

impl fmt::Display for ViewModality {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.sensor {
            Sensor::Intensity => write!(f, "{}", self.kind),
            Sensor::Depth => write!(f, "depth-{}", self.kind),
        }
    }
}

impl FromStr for ViewModality {
    type Err = PanoramaError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim().to_ascii_lowercase();
        let (sensor, kind) = match s.strip_prefix("depth-") {
            Some(kind) => (Sensor::Depth, kind),
            None => (Sensor::Intensity, s.as_str()),
        };
        let kind: DescriptorKind = kind
            .parse()
            .map_err(|_| PanoramaError::UnknownModality(s.clone()))?;
        let supported = match sensor {
            Sensor::Intensity => matches!(
                kind,
                DescriptorKind::Hog
                    | DescriptorKind::Lbp
                    | DescriptorKind::Gist
                    | DescriptorKind::Colour
            ),
            Sensor::Depth => matches!(
                kind,
                DescriptorKind::Hog | DescriptorKind::Lbp | DescriptorKind::Gist
            ),
        };
        if !supported {
            return Err(PanoramaError::UnknownModality(s));
        }
        Ok(ViewModality { sensor, kind })
    }
}

impl Serialize for ViewModality {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for ViewModality {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        text.parse().map_err(serde::de::Error::custom)
    }
}

/// Errors of panorama handling.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PanoramaError {
    #[error(
        "unknown view modality {0:?} (expected hog, lbp, gist, colour, depth-hog, depth-lbp or depth-gist)"
    )]
    UnknownModality(String),
    #[error("a panorama of {width}x{height} is impossible: 360 degrees across needs width >= 2 x height (at most 180 degrees down) and at least 8 pixels down")]
    Aspect { width: u32, height: u32 },
    #[error("{views} views do not fit a panorama {width} pixels wide (each view needs 2 columns)")]
    TooManyViews { views: usize, width: u32 },
    #[error("the view count must be at least 1")]
    NoViews,
    #[error("no modalities selected")]
    NoModalities,
    #[error("a depth modality is selected but the frame has no depth")]
    MissingDepth,
    #[error("the depth frame is {depth_width}x{depth_height}, the frame {width}x{height}: they must be aligned")]
    DepthSize {
        width: u32,
        height: u32,
        depth_width: u32,
        depth_height: u32,
    },
    #[error("field of view {0} degrees is outside (0, 180) for a perspective frame")]
    FieldOfView(f32),
    #[error("the frame is empty")]
    Empty,
    #[error("invalid view descriptor config: {0}")]
    Descriptor(String),
    #[error("encoded view descriptor is malformed: {0}")]
    Encoding(&'static str),
}

/// How panoramas are cut and described.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PanoramaConfig {
    /// Views per 360 degrees (the paper's 18 x 20 degrees).
    pub views: usize,
    /// Modalities, in descriptor order.
    pub modalities: Vec<ViewModality>,
    /// Per-view descriptor parameters (working sizes for a tall strip).
    pub descriptors: DescriptorConfig,
}

impl Default for PanoramaConfig {
    fn default() -> Self {
        let mut descriptors = DescriptorConfig::default();
        // A 20-degree strip of a 512 x 128 band is about 28 x 128 pixels: working sizes keep its
        // 1:4 shape. HOG 24 x 96: 3 x 12 cells, 2 x 11 blocks, 792 values.
        descriptors.hog.working_size = Some((24, 96));
        descriptors.lbp.working_size = (24, 96);
        descriptors.lbp.grid = (1, 4);
        descriptors.gist.working_size = (32, 128);
        descriptors.gist.scales = 2;
        descriptors.gist.grid = (2, 4);
        descriptors.colour.thumbnail = (1, 4);
        descriptors.colour.histogram_size = (16, 64);
        PanoramaConfig {
            views: 18,
            modalities: vec![
                ViewModality {
                    sensor: Sensor::Intensity,
                    kind: DescriptorKind::Hog,
                },
                ViewModality {
                    sensor: Sensor::Depth,
                    kind: DescriptorKind::Hog,
                },
            ],
            descriptors,
        }
    }
}

impl PanoramaConfig {
    /// Length of one view of modality `m`.
    pub fn view_len(&self, m: ViewModality) -> usize {
        self.descriptors.modality_len(m.kind)
    }

    /// Per-modality view lengths, in `modalities` order.
    pub fn view_lens(&self) -> Vec<usize> {
        self.modalities.iter().map(|&m| self.view_len(m)).collect()
    }

    /// The view width in degrees.
    pub fn view_degrees(&self) -> f32 {
        360.0 / self.views.max(1) as f32
    }

    /// Checks the view count, the modalities and the per-view descriptor parameters.
    pub fn validate(&self) -> Result<(), PanoramaError> {
        if self.views == 0 {
            return Err(PanoramaError::NoViews);
        }
        if self.modalities.is_empty() {
            return Err(PanoramaError::NoModalities);
        }
        for (i, m) in self.modalities.iter().enumerate() {
            if self.modalities[..i].contains(m) {
                return Err(PanoramaError::Descriptor(format!("{m} listed twice")));
            }
        }
        let mut kinds: Vec<DescriptorKind> = self.modalities.iter().map(|m| m.kind).collect();
        kinds.sort_by_key(|k| k.as_str());
        kinds.dedup();
        let check = DescriptorConfig {
            kinds,
            ..self.descriptors.clone()
        };
        check
            .validate()
            .map_err(|e| PanoramaError::Descriptor(e.to_string()))
    }

    /// Whether any modality reads depth.
    pub fn needs_depth(&self) -> bool {
        self.modalities.iter().any(|m| m.sensor == Sensor::Depth)
    }

    /// The same config restricted to the modalities of one sensor (for the ablations).
    pub fn only(&self, sensor: Sensor) -> PanoramaConfig {
        PanoramaConfig {
            modalities: self
                .modalities
                .iter()
                .copied()
                .filter(|m| m.sensor == sensor)
                .collect(),
            ..self.clone()
        }
    }
}

/// A panorama (or a sector of one) described view by view: `data` is modality-major, each
/// (modality, view) block `lens[j]` long.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewDescriptor {
    pub views: usize,
    pub lens: Vec<usize>,
    pub data: Vec<f32>,
}

impl ViewDescriptor {
    /// Offset of modality `j`'s first view.
    pub fn modality_offset(&self, j: usize) -> usize {
        self.lens[..j].iter().sum::<usize>() * self.views
    }

    /// The block of (modality `j`, view `i`).
    pub fn block(&self, j: usize, i: usize) -> &[f32] {
        let start = self.modality_offset(j) + i * self.lens[j];
        &self.data[start..start + self.lens[j]]
    }

    /// Total length.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// True when there is nothing in it.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The same views rotated so that view `i` of the result is view `(i + shift) % views` of
    /// this one (a camera turned by `shift` views).
    pub fn rotated(&self, shift: usize) -> ViewDescriptor {
        let a = self.views;
        let mut data = Vec::with_capacity(self.data.len());
        for j in 0..self.lens.len() {
            for i in 0..a {
                data.extend_from_slice(self.block(j, (i + shift) % a));
            }
        }
        ViewDescriptor {
            views: a,
            lens: self.lens.clone(),
            data,
        }
    }

    /// The first `k` views of every modality (a sector of the circle starting at view 0).
    pub fn select_views(&self, k: usize) -> ViewDescriptor {
        let k = k.min(self.views);
        let mut data = Vec::new();
        for j in 0..self.lens.len() {
            for i in 0..k {
                data.extend_from_slice(self.block(j, i));
            }
        }
        ViewDescriptor {
            views: k,
            lens: self.lens.clone(),
            data,
        }
    }

    /// The stored form: `u32 views, u32 modalities, u32 length per modality`, then the values as
    /// f32, all little-endian.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(8 + 4 * self.lens.len() + 4 * self.data.len());
        let mut word = |v: usize| out.extend_from_slice(&(v as u32).to_le_bytes());
        word(self.views);
        word(self.lens.len());
        for &len in &self.lens {
            word(len);
        }
        for v in &self.data {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out
    }

    /// Inverse of [`ViewDescriptor::to_bytes`].
    pub fn from_bytes(bytes: &[u8]) -> Result<ViewDescriptor, PanoramaError> {
        let mut words = bytes.chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]);
        if bytes.len() % 4 != 0 {
            return Err(PanoramaError::Encoding(
                "not a whole number of 4-byte words",
            ));
        }
        let mut next = || words.next().map(|w| u32::from_le_bytes(w) as usize);
        let views = next().ok_or(PanoramaError::Encoding("no view count"))?;
        let modalities = next().ok_or(PanoramaError::Encoding("no modality count"))?;
        if modalities > 64 || views == 0 {
            return Err(PanoramaError::Encoding(
                "implausible view or modality count",
            ));
        }
        let lens: Vec<usize> = (0..modalities)
            .map(|_| next().ok_or(PanoramaError::Encoding("truncated modality lengths")))
            .collect::<Result<_, _>>()?;
        let header = 4 * (2 + modalities);
        let want = lens.iter().sum::<usize>().checked_mul(views);
        if want.and_then(|n| n.checked_mul(4)) != Some(bytes.len() - header) {
            return Err(PanoramaError::Encoding(
                "value count does not match the header",
            ));
        }
        let data = bytes[header..]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Ok(ViewDescriptor { views, lens, data })
    }

    /// The same descriptor keeping only modalities `keep` (indices into `lens`).
    pub fn select_modalities(&self, keep: &[usize]) -> ViewDescriptor {
        let mut data = Vec::new();
        for &j in keep {
            for i in 0..self.views {
                data.extend_from_slice(self.block(j, i));
            }
        }
        ViewDescriptor {
            views: self.views,
            lens: keep.iter().map(|&j| self.lens[j]).collect(),
            data,
        }
    }
}

/// Checks that a `width x height` equirectangular frame is possible.
pub fn check_panorama_size(width: u32, height: u32) -> Result<(), PanoramaError> {
    if height < 8 || width < 2 * height {
        return Err(PanoramaError::Aspect { width, height });
    }
    Ok(())
}

/// Vertical field of view of an equirectangular frame, in degrees.
pub fn panorama_vertical_fov(width: u32, height: u32) -> f32 {
    360.0 * height as f32 / width.max(1) as f32
}

/// Columns `[x0, x1)` and rows `[y0, y1)` of `frame` as a new frame.
fn crop(frame: &Frame, x0: u32, x1: u32, y0: u32, y1: u32) -> Frame {
    let c = frame.channels as usize;
    let (w, h) = (x1 - x0, y1 - y0);
    let mut data = Vec::with_capacity(w as usize * h as usize * c);
    for y in y0..y1 {
        let row = (y * frame.width) as usize * c;
        data.extend_from_slice(&frame.data[row + x0 as usize * c..row + x1 as usize * c]);
    }
    Frame {
        width: w,
        height: h,
        channels: frame.channels,
        data,
    }
}

/// A depth frame (mm / 65535) as inverse depth in 1/metres, clipped to [0, 1]; 0 stays 0.
pub fn inverse_depth(depth: &Frame) -> Frame {
    let gray = depth.gray();
    let data = gray
        .data
        .iter()
        .map(|&v| {
            let metres = v * 65.535;
            if metres <= 0.0 {
                0.0
            } else {
                (1.0 / metres).min(1.0)
            }
        })
        .collect();
    Frame {
        width: gray.width,
        height: gray.height,
        channels: 1,
        data,
    }
}

/// Describes the views of `image` (and `depth`, aligned with it) between rows `rows`: `views`
/// equal strips across the whole width. Shared by panoramas and warped phone sectors.
fn describe_strips(
    image: &Frame,
    depth: Option<&Frame>,
    views: usize,
    rows: (u32, u32),
    cfg: &PanoramaConfig,
) -> Result<ViewDescriptor, PanoramaError> {
    if image.width == 0 || image.height == 0 || !image.is_consistent() {
        return Err(PanoramaError::Empty);
    }
    if views == 0 {
        return Err(PanoramaError::NoViews);
    }
    if image.width < 2 * views as u32 {
        return Err(PanoramaError::TooManyViews {
            views,
            width: image.width,
        });
    }
    let depth = match (cfg.needs_depth(), depth) {
        (false, _) => None,
        (true, None) => return Err(PanoramaError::MissingDepth),
        (true, Some(d)) if (d.width, d.height) != (image.width, image.height) => {
            return Err(PanoramaError::DepthSize {
                width: image.width,
                height: image.height,
                depth_width: d.width,
                depth_height: d.height,
            })
        }
        (true, Some(d)) => Some(inverse_depth(d)),
    };
    let kinds_of = |sensor: Sensor| -> Vec<DescriptorKind> {
        cfg.modalities
            .iter()
            .filter(|m| m.sensor == sensor)
            .map(|m| m.kind)
            .collect()
    };
    let intensity_cfg = DescriptorConfig {
        kinds: kinds_of(Sensor::Intensity),
        ..cfg.descriptors.clone()
    };
    let depth_cfg = DescriptorConfig {
        kinds: kinds_of(Sensor::Depth),
        prenormalise: Prenormalise::None,
        ..cfg.descriptors.clone()
    };
    let lens = cfg.view_lens();
    // per_view[i][j]: view i, modality j (cfg order).
    let per_view: Vec<Vec<Vec<f32>>> = (0..views)
        .map(|i| {
            let x0 = (i as u64 * image.width as u64 / views as u64) as u32;
            let x1 = ((i as u64 + 1) * image.width as u64 / views as u64) as u32;
            let strip = crop(image, x0, x1, rows.0, rows.1);
            let mut intensity = if intensity_cfg.kinds.is_empty() {
                Vec::new()
            } else {
                describe_modalities(&strip, &intensity_cfg)
            }
            .into_iter();
            let mut from_depth = match &depth {
                Some(d) if !depth_cfg.kinds.is_empty() => {
                    describe_modalities(&crop(d, x0, x1, rows.0, rows.1), &depth_cfg)
                }
                _ => Vec::new(),
            }
            .into_iter();
            cfg.modalities
                .iter()
                .map(|m| {
                    let next = match m.sensor {
                        Sensor::Intensity => intensity.next(),
                        Sensor::Depth => from_depth.next(),
                    };
                    next.map(|(_, v)| v).unwrap_or_default()
                })
                .collect()
        })
        .collect();
    let mut data = Vec::with_capacity(lens.iter().sum::<usize>() * views);
    for (j, &len) in lens.iter().enumerate() {
        for view in &per_view {
            let block = &view[j];
            if block.len() == len {
                data.extend_from_slice(block);
            } else {
                data.extend(std::iter::repeat_n(0.0, len));
            }
        }
    }
    Ok(ViewDescriptor { views, lens, data })
}

/// Describes an equirectangular panorama (and its aligned depth) view by view.
pub fn describe_panorama(
    image: &Frame,
    depth: Option<&Frame>,
    cfg: &PanoramaConfig,
) -> Result<ViewDescriptor, PanoramaError> {
    check_panorama_size(image.width, image.height)?;
    describe_strips(image, depth, cfg.views, (0, image.height), cfg)
}

/// Describes the views of a panorama within `band_degrees` of the horizon (what a level phone
/// with that vertical field of view sees of it), so a warped phone sector compares with them.
pub fn describe_panorama_band(
    image: &Frame,
    depth: Option<&Frame>,
    band_degrees: f32,
    cfg: &PanoramaConfig,
) -> Result<ViewDescriptor, PanoramaError> {
    check_panorama_size(image.width, image.height)?;
    let full = panorama_vertical_fov(image.width, image.height);
    let keep = (band_degrees / full).clamp(0.05, 1.0);
    let rows = ((image.height as f32 * keep).round() as u32).clamp(1, image.height);
    let y0 = (image.height - rows) / 2;
    describe_strips(image, depth, cfg.views, (y0, y0 + rows), cfg)
}

/// A perspective frame resampled onto the panorama's cylinder: `views` whole views centred on
/// the optical axis, and the elevation band it covers everywhere across them.
#[derive(Clone, Debug, PartialEq)]
pub struct CylinderSector {
    pub image: Frame,
    pub depth: Option<Frame>,
    /// Views of `360 / views_per_turn` degrees the sector spans.
    pub views: usize,
    /// Vertical extent in degrees, centred on the horizon.
    pub band_degrees: f32,
}

/// How a bilinear sample treats columns beyond the frame's edges.
#[derive(Clone, Copy)]
enum Columns {
    /// Repeat the edge column (a pinhole frame).
    Clamp,
    /// Continue from the other side (a panorama's columns are a circle).
    Wrap,
}

fn bilinear(frame: &Frame, x: f32, y: f32, columns: Columns, out: &mut [f32]) {
    let c = frame.channels as usize;
    let w = frame.width as usize;
    let h = frame.height as usize;
    let (x0, x1, fx) = match columns {
        Columns::Clamp => {
            let x = x.clamp(0.0, (w - 1) as f32);
            let x0 = x.floor() as usize;
            (x0, (x0 + 1).min(w - 1), x - x0 as f32)
        }
        Columns::Wrap => {
            let xf = x.floor();
            let x0 = (xf as i64).rem_euclid(w as i64) as usize;
            (x0, (x0 + 1) % w, x - xf)
        }
    };
    let y = y.clamp(0.0, (h - 1) as f32);
    let y0 = y.floor() as usize;
    let y1 = (y0 + 1).min(h - 1);
    let fy = y - y0 as f32;
    for (k, o) in out.iter_mut().enumerate().take(c) {
        let at = |xx: usize, yy: usize| frame.data[(yy * w + xx) * c + k];
        let top = at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx;
        let bottom = at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx;
        *o = top * (1.0 - fy) + bottom * fy;
    }
}

/// Nearest sample (depth must not be blended across an object's edge).
fn nearest(frame: &Frame, x: f32, y: f32) -> f32 {
    let xi = (x.round().max(0.0) as usize).min(frame.width as usize - 1);
    let yi = (y.round().max(0.0) as usize).min(frame.height as usize - 1);
    frame.data[(yi * frame.width as usize + xi) * frame.channels as usize]
}

/// Warps a level perspective frame with horizontal field of view `fov_degrees` onto the cylinder
/// of panoramas with `views_per_turn` views and `columns_per_view` columns per view: the sector
/// keeps the largest whole number of views the frame covers (at least one) and the elevation band
/// covered at its edges.
pub fn perspective_to_cylinder(
    image: &Frame,
    depth: Option<&Frame>,
    fov_degrees: f32,
    views_per_turn: usize,
    columns_per_view: u32,
) -> Result<CylinderSector, PanoramaError> {
    if !(fov_degrees > 0.0 && fov_degrees < 180.0) {
        return Err(PanoramaError::FieldOfView(fov_degrees));
    }
    if image.width == 0 || image.height == 0 || !image.is_consistent() {
        return Err(PanoramaError::Empty);
    }
    if views_per_turn == 0 {
        return Err(PanoramaError::NoViews);
    }
    if let Some(d) = depth {
        if (d.width, d.height) != (image.width, image.height) {
            return Err(PanoramaError::DepthSize {
                width: image.width,
                height: image.height,
                depth_width: d.width,
                depth_height: d.height,
            });
        }
    }
    let view_degrees = 360.0 / views_per_turn as f32;
    let views = ((fov_degrees / view_degrees).floor() as usize).max(1);
    let span = (views as f32 * view_degrees).min(fov_degrees).to_radians();
    let half_fov = (fov_degrees / 2.0).to_radians();
    let focal = image.width as f32 / 2.0 / half_fov.tan();
    let (cx, cy) = (image.width as f32 / 2.0, image.height as f32 / 2.0);
    // The elevation every column of the sector reaches: a pinhole's vertical extent shrinks
    // towards its left and right edges on a cylinder.
    let edge = span / 2.0;
    let band = ((image.height as f32 / 2.0) * edge.cos() / focal).atan();
    let columns = columns_per_view * views as u32;
    // Rows at the panorama's angular resolution.
    let rows_per_degree = columns as f32 / span.to_degrees();
    let rows = ((2.0 * band.to_degrees() * rows_per_degree).round() as u32).max(8);
    let c = image.channels as usize;
    let mut data = vec![0.0; columns as usize * rows as usize * c];
    let mut depth_data = depth.map(|_| vec![0.0; columns as usize * rows as usize]);
    for v in 0..rows {
        let elevation = band - (v as f32 + 0.5) / rows as f32 * 2.0 * band;
        for u in 0..columns {
            let azimuth = -span / 2.0 + (u as f32 + 0.5) / columns as f32 * span;
            let x = cx + focal * azimuth.tan() - 0.5;
            let y = cy - focal * elevation.tan() / azimuth.cos() - 0.5;
            let at = (v * columns + u) as usize;
            bilinear(image, x, y, Columns::Clamp, &mut data[at * c..at * c + c]);
            if let (Some(d), Some(out)) = (depth, depth_data.as_mut()) {
                out[at] = nearest(d, x, y);
            }
        }
    }
    let to_frame = |channels: u8, data: Vec<f32>| Frame {
        width: columns,
        height: rows,
        channels,
        data,
    };
    Ok(CylinderSector {
        image: to_frame(image.channels, data),
        depth: depth_data.map(|d| to_frame(1, d)),
        views,
        band_degrees: 2.0 * band.to_degrees(),
    })
}

/// A frame that already lies on the cylinder (a stitched strip of `fov_degrees` >= 180, where a
/// pinhole model no longer holds): its columns are taken as equal steps of azimuth, and the
/// sector keeps the whole views it covers (at least one).
pub fn cylindrical_sector(
    image: &Frame,
    fov_degrees: f32,
    views_per_turn: usize,
) -> Result<CylinderSector, PanoramaError> {
    if !(fov_degrees > 0.0 && fov_degrees <= 360.0) {
        return Err(PanoramaError::FieldOfView(fov_degrees));
    }
    if image.width == 0 || image.height == 0 || !image.is_consistent() {
        return Err(PanoramaError::Empty);
    }
    if views_per_turn == 0 {
        return Err(PanoramaError::NoViews);
    }
    let view_degrees = 360.0 / views_per_turn as f32;
    let views = ((fov_degrees / view_degrees).floor() as usize).clamp(1, views_per_turn);
    // Keep the columns of the whole views, centred.
    let keep = ((image.width as f32 * views as f32 * view_degrees / fov_degrees).round() as u32)
        .clamp(1, image.width);
    let x0 = (image.width - keep) / 2;
    let image = crop(image, x0, x0 + keep, 0, image.height);
    if image.width < 2 * views as u32 {
        return Err(PanoramaError::TooManyViews {
            views,
            width: image.width,
        });
    }
    Ok(CylinderSector {
        band_degrees: fov_degrees * image.height as f32 / keep as f32,
        image,
        depth: None,
        views,
    })
}

/// Describes a warped perspective sector view by view (its `views` strips).
pub fn describe_sector(
    sector: &CylinderSector,
    cfg: &PanoramaConfig,
) -> Result<ViewDescriptor, PanoramaError> {
    describe_strips(
        &sector.image,
        sector.depth.as_ref(),
        sector.views,
        (0, sector.image.height),
        cfg,
    )
}

/// Cuts a level perspective frame of `fov_degrees` (horizontal), `width x height`, looking at
/// azimuth `yaw_degrees` (0 = the panorama's centre column, increasing with the column), out of
/// an equirectangular panorama: the phone frame a person at the robot's spot would take.
pub fn perspective_from_panorama(
    panorama: &Frame,
    yaw_degrees: f32,
    fov_degrees: f32,
    width: u32,
    height: u32,
) -> Result<Frame, PanoramaError> {
    check_panorama_size(panorama.width, panorama.height)?;
    if !(fov_degrees > 0.0 && fov_degrees < 180.0) {
        return Err(PanoramaError::FieldOfView(fov_degrees));
    }
    if width == 0 || height == 0 {
        return Err(PanoramaError::Empty);
    }
    let focal = width as f32 / 2.0 / (fov_degrees / 2.0).to_radians().tan();
    let (cx, cy) = (width as f32 / 2.0, height as f32 / 2.0);
    let pano_w = panorama.width as f32;
    let pano_h = panorama.height as f32;
    let vfov = panorama_vertical_fov(panorama.width, panorama.height).to_radians();
    let c = panorama.channels as usize;
    let mut data = vec![0.0; width as usize * height as usize * c];
    for y in 0..height {
        for x in 0..width {
            let dx = x as f32 + 0.5 - cx;
            let dy = cy - (y as f32 + 0.5);
            let azimuth = (dx / focal).atan() + yaw_degrees.to_radians();
            let elevation = (dy / (dx * dx + focal * focal).sqrt()).atan();
            let u = (azimuth / std::f32::consts::TAU + 0.5).rem_euclid(1.0) * pano_w - 0.5;
            let v = (0.5 - elevation / vfov) * pano_h - 0.5;
            let at = (y * width + x) as usize;
            bilinear(panorama, u, v, Columns::Wrap, &mut data[at * c..at * c + c]);
        }
    }
    Ok(Frame {
        width,
        height,
        channels: panorama.channels,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A panorama whose columns vary with azimuth and rows with elevation, so views differ.
    fn pattern(width: u32, height: u32, phase: u32) -> Frame {
        Frame::gray_from_fn(width, height, |x, y| {
            let xs = (x + phase) % width;
            let band = (xs * 7 / width) as f32 / 7.0;
            let stripes = if (xs / 3 + y / 5) % 2 == 0 { 0.2 } else { 0.0 };
            (band * 0.7 + stripes + (y as f32 / height as f32) * 0.1).min(1.0)
        })
    }

    fn intensity_only() -> PanoramaConfig {
        PanoramaConfig::default().only(Sensor::Intensity)
    }

    #[test]
    fn modalities_parse_and_print_by_sensor() {
        let m: ViewModality = "depth-hog".parse().unwrap();
        assert_eq!(m.sensor, Sensor::Depth);
        assert_eq!(m.to_string(), "depth-hog");
        assert_eq!("GIST".parse::<ViewModality>().unwrap().to_string(), "gist");
        assert!("depth-colour".parse::<ViewModality>().is_err());
        assert!("seqslam".parse::<ViewModality>().is_err());
        assert!("depth-nope".parse::<ViewModality>().is_err());
        let json = serde_json::to_string(&PanoramaConfig::default().modalities).unwrap();
        assert_eq!(json, r#"["hog","depth-hog"]"#);
    }

    #[test]
    fn impossible_panoramas_and_fields_of_view_are_typed_errors() {
        assert!(check_panorama_size(512, 128).is_ok());
        assert!(check_panorama_size(256, 128).is_ok());
        assert!(matches!(
            check_panorama_size(255, 128),
            Err(PanoramaError::Aspect { .. })
        ));
        assert!(check_panorama_size(64, 4).is_err());
        let cfg = intensity_only();
        let too_narrow = pattern(32, 8, 0);
        assert!(matches!(
            describe_panorama(&too_narrow, None, &cfg),
            Err(PanoramaError::TooManyViews { .. })
        ));
        let with_depth = PanoramaConfig::default();
        assert_eq!(
            describe_panorama(&pattern(144, 36, 0), None, &with_depth),
            Err(PanoramaError::MissingDepth)
        );
        let small_depth = Frame::zeros(72, 36, 1);
        assert!(matches!(
            describe_panorama(&pattern(144, 36, 0), Some(&small_depth), &with_depth),
            Err(PanoramaError::DepthSize { .. })
        ));
        for fov in [0.0, -5.0, 180.0, f32::NAN] {
            assert!(
                matches!(
                    perspective_to_cylinder(&pattern(64, 48, 0), None, fov, 18, 8),
                    Err(PanoramaError::FieldOfView(_))
                ),
                "{fov}"
            );
        }
    }

    #[test]
    fn a_turned_camera_gives_the_same_views_rotated() {
        let cfg = intensity_only();
        let (w, h) = (144, 36);
        let base = describe_panorama(&pattern(w, h, 0), None, &cfg).unwrap();
        assert_eq!(base.views, 18);
        assert_eq!(base.len(), 18 * cfg.view_len(cfg.modalities[0]));
        // Turning by 3 views = 24 columns at 8 columns per view.
        let turned = describe_panorama(&pattern(w, h, 24), None, &cfg).unwrap();
        let rotated = base.rotated(3);
        for i in 0..18 {
            let dot: f32 = turned
                .block(0, i)
                .iter()
                .zip(rotated.block(0, i))
                .map(|(a, b)| a * b)
                .sum();
            assert!(dot > 0.999, "view {i}: {dot}");
        }
        assert_eq!(base.rotated(18), base);
    }

    #[test]
    fn depth_is_described_as_inverse_distance_with_no_reading_zero() {
        let depth = Frame::gray_from_fn(4, 1, |x, _| [0.0, 500.0, 2000.0, 60000.0][x as usize]);
        let depth = Frame {
            data: depth.data.iter().map(|mm| mm / 65535.0).collect(),
            ..depth
        };
        let inv = inverse_depth(&depth);
        let want = [0.0, 1.0, 0.5, 1.0 / 60.0];
        for (got, want) in inv.data.iter().zip(want) {
            assert!((got - want).abs() < 1e-4, "{got} vs {want}");
        }
    }

    #[test]
    fn a_phone_frame_cut_from_a_panorama_warps_back_onto_its_views() {
        let cfg = intensity_only();
        let (w, h) = (288, 72);
        let pano = pattern(w, h, 0);
        // Looking at the centre of view 12 (azimuth of its centre relative to the middle column).
        let view_deg = 20.0;
        let yaw = (12.0 + 0.5) * view_deg - 180.0;
        let phone = perspective_from_panorama(&pano, yaw, 60.0, 160, 120).unwrap();
        let sector = perspective_to_cylinder(&phone, None, 60.0, 18, w / 18).unwrap();
        assert_eq!(sector.views, 3);
        assert!(sector.band_degrees > 30.0 && sector.band_degrees < 60.0);
        let q = describe_sector(&sector, &cfg).unwrap();
        let t = describe_panorama_band(&pano, None, sector.band_degrees, &cfg).unwrap();
        // The sector's middle view is view 12 of the panorama: it must match it best.
        let sims: Vec<f32> = (0..18)
            .map(|i| {
                q.block(0, 1)
                    .iter()
                    .zip(t.block(0, i))
                    .map(|(a, b)| a * b)
                    .sum()
            })
            .collect();
        let best = (0..18)
            .max_by(|&a, &b| sims[a].total_cmp(&sims[b]))
            .unwrap();
        assert_eq!(best, 12, "{sims:?}");
    }
}
