//! Image decoding under limits, and the per-frame descriptors (HOG, LBP, GIST-like, colour, SeqSLAM
//! thumbnail) that turn a frame into a fixed-length unit vector; plus scene (sequence) features.
//!
//! Default lengths (see each config's `len()`): HOG 3780, LBP 472, GIST 384, colour 120, SeqSLAM 512.
//! A modality with no signal at all (e.g. HOG of a uniform frame) is the zero vector, never NaN.

pub mod colour;
pub mod contrast;
pub mod decode;
pub mod frame;
pub mod fusion;
pub mod gist;
pub mod hog;
pub mod landmarks;
pub mod lbp;
pub mod panorama;
pub mod pixel_classifier;
pub mod resize;
pub mod semantic_edges;
pub mod seqslam;
pub mod sequence;
pub mod whitening;

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

pub use colour::{colour, ColourConfig};
pub use contrast::{clahe, ClaheConfig, Prenormalise};
pub use decode::{decode_gray, decode_gray_at, decode_image, DecodeError, DecodeLimits};
pub use frame::Frame;
pub use fusion::{FrameTransform, FusionError};
pub use gist::{gist, GistConfig};
pub use hog::{hog, HogConfig};
pub use landmarks::{
    crop, crop_region, propose_textured_cells, validate_boxes, LandmarkBox, LandmarkError,
};
pub use lbp::{lbp, LbpConfig, LBP_BINS};
pub use seqslam::{seqslam, SeqSlamConfig};
pub use sequence::sequence_feature;
pub use whitening::{Whitening, WhiteningConfig, WhiteningError};

/// Errors of feature construction (not decoding: see [`DecodeError`]).
#[derive(Debug, thiserror::Error, Clone, PartialEq, Eq)]
pub enum FeatureError {
    /// A sequence feature was asked for with no frames.
    #[error("a sequence feature needs at least one frame")]
    EmptySequence,
    /// A frame descriptor has no elements.
    #[error("frame {frame} has an empty descriptor")]
    EmptyFrame {
        /// Index of the offending frame.
        frame: usize,
    },
    /// Frame descriptors of different lengths.
    #[error("frame {frame} has {found} values, expected {expected}")]
    LengthMismatch {
        /// Index of the offending frame.
        frame: usize,
        /// Length of frame 0.
        expected: usize,
        /// Length of this frame.
        found: usize,
    },
    /// A NaN or infinity in a frame descriptor.
    #[error("frame {frame} has a non-finite value at index {index}")]
    NonFinite {
        /// Index of the offending frame.
        frame: usize,
        /// Index of the first non-finite value.
        index: usize,
    },
    /// A frame whose shape is inconsistent.
    #[error("invalid frame: {0}")]
    InvalidFrame(String),
    /// A descriptor configuration that cannot produce a fixed-length descriptor.
    #[error("invalid descriptor configuration: {0}")]
    InvalidConfig(String),
    /// An unknown descriptor name.
    #[error("unknown descriptor kind {0:?} (expected hog, lbp, gist, colour or seqslam)")]
    UnknownKind(String),
}

/// A descriptor modality.
#[derive(Serialize, Deserialize, Clone, Copy, PartialEq, Eq, Hash, Debug)]
#[serde(rename_all = "lowercase")]
pub enum DescriptorKind {
    /// Histograms of oriented gradients.
    Hog,
    /// Uniform local binary patterns.
    Lbp,
    /// GIST-like Gabor energies.
    Gist,
    /// Colour thumbnail and histograms.
    Colour,
    /// SeqSLAM patch-normalised thumbnail.
    Seqslam,
}

impl DescriptorKind {
    /// All kinds, in a fixed order.
    pub const ALL: [DescriptorKind; 5] = [
        DescriptorKind::Hog,
        DescriptorKind::Lbp,
        DescriptorKind::Gist,
        DescriptorKind::Colour,
        DescriptorKind::Seqslam,
    ];

    /// The lowercase name used in configs and the API.
    pub fn as_str(self) -> &'static str {
        match self {
            DescriptorKind::Hog => "hog",
            DescriptorKind::Lbp => "lbp",
            DescriptorKind::Gist => "gist",
            DescriptorKind::Colour => "colour",
            DescriptorKind::Seqslam => "seqslam",
        }
    }
}

impl fmt::Display for DescriptorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for DescriptorKind {
    type Err = FeatureError;

    /// Case-insensitive; also accepts "color".
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "hog" => Ok(DescriptorKind::Hog),
            "lbp" => Ok(DescriptorKind::Lbp),
            "gist" => Ok(DescriptorKind::Gist),
            "colour" | "color" => Ok(DescriptorKind::Colour),
            "seqslam" => Ok(DescriptorKind::Seqslam),
            _ => Err(FeatureError::UnknownKind(s.to_owned())),
        }
    }
}

/// Which descriptors a frame gets, and each one's parameters.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default)]
pub struct DescriptorConfig {
    /// Modalities, in concatenation order. Default: `[hog]` (3780 values; HOG alone beat every other
    /// single modality and the tried mixes on nordland-tiny summer -> winter).
    pub kinds: Vec<DescriptorKind>,
    /// HOG parameters.
    pub hog: HogConfig,
    /// LBP parameters.
    pub lbp: LbpConfig,
    /// GIST-like parameters.
    pub gist: GistConfig,
    /// Colour parameters.
    pub colour: ColourConfig,
    /// SeqSLAM thumbnail parameters.
    pub seqslam: SeqSlamConfig,
    /// Normalisation of the gray frame, at each gray modality's working size, before it is
    /// described (colour is left as it is). Default: CLAHE (see `docs/eval`, "Pre-normalisation").
    pub prenormalise: Prenormalise,
    /// CLAHE parameters, used when `prenormalise` is `clahe`.
    pub clahe: ClaheConfig,
}

impl Default for DescriptorConfig {
    fn default() -> Self {
        DescriptorConfig {
            kinds: vec![DescriptorKind::Hog],
            hog: HogConfig::default(),
            lbp: LbpConfig::default(),
            gist: GistConfig::default(),
            colour: ColourConfig::default(),
            seqslam: SeqSlamConfig::default(),
            prenormalise: Prenormalise::default(),
            clahe: ClaheConfig::default(),
        }
    }
}

impl DescriptorConfig {
    /// Whether a frame's colour reaches the descriptor (only the colour modality reads it; the
    /// others start from gray), so that gray-only configurations may decode luma alone.
    pub fn needs_colour(&self) -> bool {
        self.kinds.contains(&DescriptorKind::Colour)
    }

    /// The one working size every modality reads, when there is one and none reads colour: a
    /// frame decoded straight to it gives the descriptor of the full-size gray frame (each
    /// modality resizes to its working size first, and resizing to the size a frame has is
    /// the identity). `None` when a modality reads colour or native size, or sizes differ.
    pub fn shared_gray_size(&self) -> Option<(u32, u32)> {
        let mut sizes = self.kinds.iter().map(|kind| match kind {
            DescriptorKind::Hog => self.hog.working_size,
            DescriptorKind::Lbp => Some(self.lbp.working_size),
            DescriptorKind::Gist => Some(self.gist.working_size),
            DescriptorKind::Seqslam => Some(self.seqslam.working_size),
            DescriptorKind::Colour => None,
        });
        let first = sizes.next()??;
        sizes.all(|size| size == Some(first)).then_some(first)
    }

    /// A config with the default parameters and the given kinds.
    pub fn with_kinds(kinds: &[DescriptorKind]) -> Self {
        DescriptorConfig {
            kinds: kinds.to_vec(),
            ..DescriptorConfig::default()
        }
    }

    /// Length of [`describe_frame`]'s output: the sum of the modality lengths.
    ///
    /// Exact when every working size is fixed (true for all defaults; [`DescriptorConfig::validate`]
    /// requires it). A native-size HOG counts as 0 here; use [`DescriptorConfig::frame_len_for`].
    pub fn frame_len(&self) -> usize {
        self.kinds.iter().map(|&k| self.modality_len(k)).sum()
    }

    /// Length of one modality's vector (see [`DescriptorConfig::frame_len`] for native-size HOG).
    pub fn modality_len(&self, kind: DescriptorKind) -> usize {
        match kind {
            DescriptorKind::Hog => self.hog.len(),
            DescriptorKind::Lbp => self.lbp.len(),
            DescriptorKind::Gist => self.gist.len(),
            DescriptorKind::Colour => self.colour.len(),
            DescriptorKind::Seqslam => self.seqslam.len(),
        }
    }

    /// Output length for a frame of `width x height` (differs from `frame_len` only for native-size HOG).
    pub fn frame_len_for(&self, width: u32, height: u32) -> usize {
        self.kinds
            .iter()
            .map(|&k| match (k, self.hog.working_size) {
                (DescriptorKind::Hog, None) => self.hog.len_for(width, height),
                _ => self.modality_len(k),
            })
            .sum()
    }

    /// Checks the config yields a fixed-length, non-empty descriptor for every modality (what templates and
    /// the index need): kinds non-empty and distinct, fixed working sizes, parameters that give at least one
    /// value.
    pub fn validate(&self) -> Result<(), FeatureError> {
        let invalid = |msg: String| Err(FeatureError::InvalidConfig(msg));
        if self.kinds.is_empty() {
            return invalid("no descriptor kinds selected".into());
        }
        for (i, kind) in self.kinds.iter().enumerate() {
            if self.kinds[..i].contains(kind) {
                return invalid(format!("{kind} listed twice"));
            }
        }
        if self.prenormalise == Prenormalise::Clahe && !self.clahe.is_valid() {
            return invalid("clahe needs at least one tile each way and clip >= 1".into());
        }
        for &kind in &self.kinds {
            match kind {
                DescriptorKind::Hog => {
                    let hog = &self.hog;
                    let Some((w, h)) = hog.working_size else {
                        return invalid(
                            "hog.working_size must be set for fixed-length frame descriptors"
                                .into(),
                        );
                    };
                    if hog.cell == 0 || hog.block == 0 || hog.bins == 0 {
                        return invalid("hog cell, block and bins must be positive".into());
                    }
                    if hog.is_empty() {
                        return invalid(format!(
                            "hog working size {w}x{h} holds no {0}x{0}-cell block of {1}-pixel cells",
                            hog.block, hog.cell
                        ));
                    }
                    if !(hog.clip > 0.0 && hog.clip.is_finite()) {
                        return invalid("hog.clip must be positive".into());
                    }
                }
                DescriptorKind::Lbp => {
                    let (w, h) = self.lbp.working_size;
                    let (gx, gy) = self.lbp.grid;
                    if gx == 0 || gy == 0 || w < 3 || h < 3 || gx > w - 2 || gy > h - 2 {
                        return invalid(format!(
                            "lbp grid {gx}x{gy} does not fit working size {w}x{h}"
                        ));
                    }
                }
                DescriptorKind::Gist => {
                    let g = &self.gist;
                    let shrink = 1u32
                        .checked_shl(g.scales.saturating_sub(1))
                        .unwrap_or(u32::MAX);
                    let (w, h) = (g.working_size.0 / shrink, g.working_size.1 / shrink);
                    if g.is_empty() || w < g.grid.0 || h < g.grid.1 {
                        return invalid(format!(
                            "gist: {} scales of {}x{} leave a coarsest level smaller than the {}x{} grid",
                            g.scales, g.working_size.0, g.working_size.1, g.grid.0, g.grid.1
                        ));
                    }
                    if !(g.wavelength >= 2.0 && g.wavelength.is_finite()) {
                        return invalid("gist.wavelength must be at least 2 pixels".into());
                    }
                }
                DescriptorKind::Colour => {
                    let c = &self.colour;
                    if c.is_empty() {
                        return invalid("colour: thumbnail and histogram both disabled".into());
                    }
                    if c.histogram_bins > 0 && (c.histogram_size.0 == 0 || c.histogram_size.1 == 0)
                    {
                        return invalid("colour.histogram_size must be positive".into());
                    }
                }
                DescriptorKind::Seqslam => {
                    if self.seqslam.is_empty() || self.seqslam.patch == 0 {
                        return invalid("seqslam working size and patch must be positive".into());
                    }
                }
            }
        }
        Ok(())
    }
}

/// One frame's descriptor: each modality L2-normalised, concatenated in `kinds` order, whole vector unit norm.
///
/// Length `cfg.frame_len()` (for fixed working sizes). If every modality is zero (a blank frame) the result
/// is the zero vector.
pub fn describe_frame(frame: &Frame, cfg: &DescriptorConfig) -> Vec<f32> {
    let mut out: Vec<f32> = describe_modalities(frame, cfg)
        .into_iter()
        .flat_map(|(_, v)| v)
        .collect();
    l2_normalise(&mut out);
    out
}

/// Per-modality unit vectors (for SRAL-style fusion), in `kinds` order.
pub fn describe_modalities(
    frame: &Frame,
    cfg: &DescriptorConfig,
) -> Vec<(DescriptorKind, Vec<f32>)> {
    // Every modality but colour starts from gray: convert once.
    let gray = frame.gray();
    // Each gray modality sees the frame at its working size, pre-normalised there.
    let at = |size: Option<(u32, u32)>| {
        let sized = match size {
            Some(size) => gray.resized_to(size),
            None => std::borrow::Cow::Borrowed(gray.as_ref()),
        };
        match cfg.prenormalise {
            Prenormalise::None => sized,
            Prenormalise::Clahe => std::borrow::Cow::Owned(clahe(&sized, &cfg.clahe)),
        }
    };
    cfg.kinds
        .iter()
        .map(|&kind| {
            let mut values = match kind {
                DescriptorKind::Hog => hog::hog_gray(&at(cfg.hog.working_size), &cfg.hog),
                DescriptorKind::Lbp => lbp::lbp_gray(&at(Some(cfg.lbp.working_size)), &cfg.lbp),
                DescriptorKind::Gist => gist(&at(Some(cfg.gist.working_size)), &cfg.gist),
                DescriptorKind::Colour => colour(frame, &cfg.colour),
                DescriptorKind::Seqslam => {
                    seqslam(&at(Some(cfg.seqslam.working_size)), &cfg.seqslam)
                }
            };
            l2_normalise(&mut values);
            (kind, values)
        })
        .collect()
}

/// Scales `v` to unit L2 norm; a zero (or non-finite-norm) vector is left unchanged.
pub fn l2_normalise(v: &mut [f32]) {
    let norm = v
        .iter()
        .map(|&x| f64::from(x) * f64::from(x))
        .sum::<f64>()
        .sqrt();
    if norm > 0.0 && norm.is_finite() {
        let scale = (1.0 / norm) as f32;
        v.iter_mut().for_each(|x| *x *= scale);
    }
}

/// Serde for an optional working size: `[w, h]`, or the string `"native"` for `None` (TOML has no null).
pub(crate) mod working_size_serde {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    #[serde(untagged)]
    enum Repr {
        Size((u32, u32)),
        Word(String),
    }

    pub fn serialize<S: Serializer>(size: &Option<(u32, u32)>, s: S) -> Result<S::Ok, S::Error> {
        match size {
            Some(size) => Repr::Size(*size).serialize(s),
            None => Repr::Word("native".to_owned()).serialize(s),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<(u32, u32)>, D::Error> {
        match Repr::deserialize(d)? {
            Repr::Size(size) => Ok(Some(size)),
            Repr::Word(word) if word.eq_ignore_ascii_case("native") => Ok(None),
            Repr::Word(word) => Err(serde::de::Error::custom(format!(
                "working_size must be [width, height] or \"native\", got {word:?}"
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use proptest::prelude::*;

    #[test]
    fn a_shared_gray_size_exists_only_when_every_modality_reads_it_in_gray() {
        let default = DescriptorConfig::default();
        assert_eq!(default.shared_gray_size(), default.hog.working_size);
        assert!(default.shared_gray_size().is_some());
        let with_colour =
            DescriptorConfig::with_kinds(&[DescriptorKind::Hog, DescriptorKind::Colour]);
        assert_eq!(with_colour.shared_gray_size(), None);
        let mut native = DescriptorConfig::default();
        native.hog.working_size = None;
        assert_eq!(native.shared_gray_size(), None);
        let mut mixed = DescriptorConfig::with_kinds(&[DescriptorKind::Hog, DescriptorKind::Lbp]);
        mixed.lbp.working_size = (96, 48);
        assert_eq!(mixed.shared_gray_size(), None);
        mixed.lbp.working_size = mixed.hog.working_size.unwrap_or((1, 1));
        assert_eq!(mixed.shared_gray_size(), mixed.hog.working_size);
    }

    fn random_frame(width: u32, height: u32, channels: u8, seed: u64) -> Frame {
        let mut state = seed | 1;
        let n = (width * height) as usize * channels as usize;
        let data = (0..n)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state % 1000) as f32 / 999.0
            })
            .collect();
        Frame::new(width, height, channels, data).unwrap()
    }

    fn norm(v: &[f32]) -> f32 {
        v.iter().map(|x| x * x).sum::<f32>().sqrt()
    }

    #[test]
    fn default_lengths() {
        let cfg = DescriptorConfig::default();
        assert_eq!(cfg.frame_len(), 3780);
        assert_eq!(cfg.modality_len(DescriptorKind::Hog), 3780);
        assert_eq!(cfg.modality_len(DescriptorKind::Lbp), 472);
        assert_eq!(cfg.modality_len(DescriptorKind::Gist), 384);
        assert_eq!(cfg.modality_len(DescriptorKind::Colour), 120);
        assert_eq!(cfg.modality_len(DescriptorKind::Seqslam), 512);
        let all = DescriptorConfig::with_kinds(&DescriptorKind::ALL);
        assert_eq!(all.frame_len(), 3780 + 472 + 384 + 120 + 512);
        assert!(all.validate().is_ok());
    }

    #[test]
    fn kind_names_round_trip() {
        for kind in DescriptorKind::ALL {
            assert_eq!(kind.to_string().parse::<DescriptorKind>(), Ok(kind));
            let json = serde_json::to_string(&kind).unwrap();
            assert_eq!(json, format!("\"{kind}\""));
        }
        assert_eq!(
            "COLOR".parse::<DescriptorKind>(),
            Ok(DescriptorKind::Colour)
        );
        assert!("sift".parse::<DescriptorKind>().is_err());
    }

    #[test]
    fn config_reads_partial_toml_with_defaults() {
        let cfg: DescriptorConfig = toml::from_str(
            r#"
            kinds = ["hog", "colour"]
            [hog]
            cell = 4
            [colour]
            histogram_bins = 4
            "#,
        )
        .unwrap();
        assert_eq!(cfg.kinds, vec![DescriptorKind::Hog, DescriptorKind::Colour]);
        assert_eq!(cfg.hog.cell, 4);
        assert_eq!(cfg.hog.working_size, Some((128, 64)));
        assert_eq!(cfg.colour.histogram_bins, 4);
        assert_eq!(cfg.lbp, LbpConfig::default());
        // 32x16 cells of 4 px -> 31x15 blocks x 36.
        assert_eq!(cfg.frame_len(), 31 * 15 * 36 + 96 + 12);
    }

    #[test]
    fn native_hog_round_trips_through_toml() {
        let mut cfg = DescriptorConfig::default();
        cfg.hog.working_size = None;
        let text = toml::to_string(&cfg).unwrap();
        assert!(text.contains("working_size = \"native\""), "{text}");
        let back: DescriptorConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, cfg);
        assert!(back.validate().is_err());
        assert_eq!(back.frame_len_for(640, 480), 79 * 59 * 36);
        assert!(toml::from_str::<HogConfig>("working_size = \"big\"").is_err());
    }

    #[test]
    fn validate_rejects_unusable_configs() {
        let mut cfg = DescriptorConfig::default();
        cfg.kinds.clear();
        assert!(cfg.validate().is_err());
        let cfg = DescriptorConfig::with_kinds(&[DescriptorKind::Hog, DescriptorKind::Hog]);
        assert!(cfg.validate().is_err());
        let mut cfg = DescriptorConfig::default();
        cfg.hog.working_size = Some((15, 15));
        assert!(cfg.validate().is_err());
        let mut cfg = DescriptorConfig::with_kinds(&[DescriptorKind::Gist]);
        cfg.gist.scales = 6;
        assert!(cfg.validate().is_err());
        assert!(DescriptorConfig::default().validate().is_ok());
    }

    #[test]
    fn degenerate_configs_and_frames_do_not_panic() {
        let mut cfg = DescriptorConfig::with_kinds(&DescriptorKind::ALL);
        cfg.hog = HogConfig {
            working_size: Some((3, 2)),
            cell: 0,
            block: 0,
            bins: 0,
            clip: 0.2,
        };
        cfg.lbp = LbpConfig {
            working_size: (2, 1),
            grid: (9, 9),
        };
        cfg.gist = GistConfig {
            working_size: (0, 0),
            scales: 4,
            orientations: 3,
            wavelength: 2.0,
            grid: (5, 5),
        };
        cfg.colour = ColourConfig {
            thumbnail: (0, 0),
            histogram_bins: 3,
            histogram_size: (0, 0),
        };
        cfg.seqslam = SeqSlamConfig {
            working_size: (1, 1),
            patch: 0,
        };
        let frames = [
            Frame::zeros(0, 0, 3),
            Frame::zeros(1, 1, 1),
            random_frame(7, 3, 3, 1),
            Frame {
                width: 5,
                height: 5,
                channels: 3,
                data: vec![0.1; 3],
            },
        ];
        for frame in &frames {
            for config in [&cfg, &DescriptorConfig::with_kinds(&DescriptorKind::ALL)] {
                let descriptor = describe_frame(frame, config);
                assert!(descriptor.iter().all(|v| v.is_finite()));
                assert_eq!(descriptor.len(), config.frame_len());
            }
        }
    }

    #[test]
    fn blank_frame_gives_finite_output() {
        let cfg = DescriptorConfig::with_kinds(&DescriptorKind::ALL);
        let frame = Frame::new(64, 32, 3, vec![0.5; 64 * 32 * 3]).unwrap();
        let modalities = describe_modalities(&frame, &cfg);
        let hog = &modalities[0].1;
        assert!(hog.iter().all(|&v| v == 0.0));
        let descriptor = describe_frame(&frame, &cfg);
        assert_eq!(descriptor.len(), cfg.frame_len());
        assert!(descriptor.iter().all(|v| v.is_finite()));
        assert!((norm(&descriptor) - 1.0).abs() < 1e-5);
    }

    #[test]
    fn gray_and_colour_frames_give_the_same_gray_modalities() {
        let cfg = DescriptorConfig::with_kinds(&[DescriptorKind::Hog, DescriptorKind::Seqslam]);
        let rgb = random_frame(80, 40, 3, 5);
        let from_rgb = describe_frame(&rgb, &cfg);
        let from_gray = describe_frame(&rgb.to_gray(), &cfg);
        for (a, b) in from_rgb.iter().zip(&from_gray) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn describe_invariants(seed in any::<u64>(), width in 20u32..120, height in 20u32..90, rgb in any::<bool>()) {
            let cfg = DescriptorConfig::with_kinds(&DescriptorKind::ALL);
            let frame = random_frame(width, height, if rgb { 3 } else { 1 }, seed);
            let modalities = describe_modalities(&frame, &cfg);
            for (kind, values) in &modalities {
                prop_assert_eq!(values.len(), cfg.modality_len(*kind));
                prop_assert!(values.iter().all(|v| v.is_finite()));
                prop_assert!((norm(values) - 1.0).abs() < 1e-4, "{} norm {}", kind, norm(values));
            }
            let descriptor = describe_frame(&frame, &cfg);
            prop_assert_eq!(descriptor.len(), cfg.frame_len());
            prop_assert!((norm(&descriptor) - 1.0).abs() < 1e-4);
            prop_assert_eq!(descriptor, describe_frame(&frame, &cfg));
        }
    }
}
