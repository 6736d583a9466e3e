//! Where is the match in the query's view: local features, matching, and a verified planar model
//! of the template frame in the query frame (issue 14). Pure math, like [`crate::features`]: no
//! HTTP, no storage.
//!
//! - [`local_features`]: oriented FAST corners and 256-bit BRIEF descriptors from `imageproc`
//!   (the rust-cv crates' ORB is not maintained against `image` 0.25), thinned to a spread of
//!   corners, with test pairs fixed once so that stored and query descriptors compare.
//! - [`matching`]: brute-force Hamming nearest neighbours with a ratio test and a cross check.
//! - [`model`]: the planar models (homography, affine) and their least-squares fits.
//! - [`ransac`]: a seeded RANSAC for a homography, an affine fallback, and the verification
//!   verdict (inlier count, reprojection error).

pub mod local_features;
pub mod matching;
pub mod model;
pub mod ransac;

pub use local_features::{detect, FeatureConfig, Keypoint, LocalFeatures};
pub use matching::{match_features, Match, MatchConfig};
pub use model::{ModelKind, PlanarModel};
pub use ransac::{verify, RansacConfig, Verification};

#[cfg(test)]
mod tests;

/// Why local features or a verification could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    #[error("a {width}x{height} frame is too small for local features (at least {min}x{min})")]
    TooSmall { width: u32, height: u32, min: u32 },
    #[error("a {width}x{height} frame is too large for local features (at most {max} a side)")]
    TooLarge { width: u32, height: u32, max: u32 },
    #[error("the frame has no corners to describe (uniform or nearly so)")]
    Featureless,
    #[error("invalid geometry setting: {0}")]
    Invalid(String),
}
