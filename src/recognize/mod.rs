//! Matching a query against the kept templates of all places (Eq. 2 of the design).
//!
//! A place's score is the max cosine over its kept templates; the answer is the best place,
//! accepted only above a threshold and with a margin over the runner-up place
//! ([`MatchPolicy`]), otherwise "unknown" with a reason. Templates live in one block of rows per
//! place ([`TemplateIndex`], [`PlaceRows`]), f32 or int8; large indexes are scanned in parallel by chunks of places,
//! and very large ones can use a compact two-stage search ([`CompactConfig`]).

pub mod alignment;
pub mod answer;
pub mod calibration;
pub mod compact;
pub mod fomp;
pub mod geo;
pub mod hubness;
pub mod index;
pub(crate) mod inverted;
pub mod kernels;
pub mod leave_one_out;
pub mod policy;
pub(crate) mod principal;
pub mod rerank;
pub mod row_precision;
pub mod rows;
pub mod verification;

pub use answer::{
    answer_burst, answer_burst_among, reads_query_frame, uses_two_stage, Acceptance, Answer,
    AnswerPolicy, FrameCalibration, GeoConstraint, MapCalibration, Scan, DEFAULT_TARGET_PRECISION,
};
pub use calibration::{
    ece_noise_floor, expected_calibration_error, fit_calibration, reliability_bins, AcceptanceRule,
    Calibration, CalibrationError, CalibrationParams, CalibrationSample, CalibrationSummary,
    ConditionTransfer, IsotonicKnot, OperatingPoint, ReliabilityBin, ACCEPT_NOTHING,
};
pub use compact::{CompactConfig, FrameProjector, ProjectionBasis};
pub use hubness::{hub_levels, HubConfig, DEFAULT_HUB_K};
pub use index::{
    IndexBuilder, IndexError, ScanMode, TemplateIndex, TemplateMeta, DEFAULT_PARALLEL_MIN_BYTES,
};
pub use leave_one_out::{LeaveOneOutConfig, DEFAULT_LOO_SAMPLES};
pub use policy::{Decision, MatchPolicy, PlaceScore, Recognition, UnknownReason};
pub use rerank::rerank;
pub use row_precision::RowPrecision;
pub use rows::PlaceRows;
pub use verification::{CheckOutcome, PlaceCheck, VerifyMode};

#[cfg(test)]
mod tests;
