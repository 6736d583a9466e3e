//! Evaluation: the synthetic multi-condition generator ([`synthetic`]) and its panoramas with
//! depth ([`synthetic_panorama`]), folder datasets ([`dataset`]), metrics ([`metrics`]), the
//! SeqSLAM baseline ([`seqslam`]) and the `placerec eval` protocol ([`protocol`]) with its reports
//! ([`report`]) and plots ([`plots`]).

pub mod annotations;
pub mod dataset;
pub mod fomp_rows;
pub mod geo_rows;
pub mod metrics;
pub mod plots;
pub mod protocol;
pub mod reliability;
pub mod report;
pub mod rerank_rows;
pub mod seqslam;
pub mod service_row;
pub mod study;
pub mod synthetic;
pub mod synthetic_panorama;
pub mod two_stage;
pub mod verified_rows;

pub use protocol::{
    run_eval, EvalError, EvalOptions, EvalReport, MethodResult, SeqSlamOptions, SeqSlamReference,
};
pub use two_stage::{QueryKind, StageOneSpec, TwoStageOptions, TwoStageReport, TwoStageResult};
