//! What the compact two-stage search costs in recall: for every template method of a run, the
//! same queries answered by [`TemplateIndex::score_places_two_stage`] (a compact stage one
//! shortlists places, the shortlist is re-ranked exactly) next to the exact scan of the same
//! templates.
//!
//! A place that stage one does not shortlist has no score: it is never retrieved, so it counts
//! neither for recall@k nor for the precision-recall sweep, whose score per query is the exact
//! score of the best shortlisted place.

use std::str::FromStr;
use std::time::Instant;

use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};

use super::metrics::{evaluate, thin_pr, LatencyStats, Metrics, QueryOutcome, Tolerance};
use super::protocol::{EvalError, MethodResult};
use crate::recognize::{CompactConfig, IndexError, PlaceScore, TemplateIndex};

/// The compression of stage one: random projection and storage type (the shortlist is separate
/// because it does not change the compact rows).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct StageOneSpec {
    /// Random projection to this dimension per compact row (`None`: no projection).
    pub projection_dim: Option<usize>,
    /// int8 rows with a per-row scale instead of f32.
    pub int8: bool,
    /// Coarse-to-fine ([`CompactConfig::coarse_dim`]): scan first a prefix of this many projected
    /// dimensions and keep `coarse.1` places for the full compact scan.
    #[serde(default)]
    pub coarse: Option<(usize, usize)>,
}

impl StageOneSpec {
    /// The CLI spelling, `DIM:KIND[:COARSE@PLACES]` (`0:int8` = no projection, int8).
    pub fn label(&self) -> String {
        let coarse = self
            .coarse
            .map_or(String::new(), |(dim, places)| format!(":{dim}@{places}"));
        format!(
            "{}:{}{coarse}",
            self.projection_dim.unwrap_or(0),
            if self.int8 { "int8" } else { "f32" }
        )
    }

    /// The library configuration with this compression and `shortlist`; centering and seed are
    /// the library defaults.
    pub fn config(&self, shortlist: usize) -> CompactConfig {
        CompactConfig {
            projection_dim: self.projection_dim,
            int8: self.int8,
            shortlist,
            coarse_dim: self.coarse.map(|c| c.0),
            // The library needs the coarse stage to pass on at least the shortlist.
            coarse_shortlist: self.coarse.map_or(0, |c| c.1).max(shortlist),
            ..CompactConfig::default()
        }
    }
}

impl FromStr for StageOneSpec {
    type Err = EvalError;

    /// Parses `DIM:KIND`: DIM a projection dimension (0 = no projection), KIND `int8` or `f32`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let invalid = |why: &str| {
            EvalError::Invalid(format!(
                "two-stage config {s:?}: {why} (expected DIM:KIND, e.g. 512:int8, 0:int8 or 256:f32)"
            ))
        };
        let (dim, rest) = s.trim().split_once(':').ok_or_else(|| invalid("no ':'"))?;
        let (kind, coarse) = match rest.split_once(':') {
            Some((kind, coarse)) => {
                let (c, places) = coarse
                    .split_once('@')
                    .ok_or_else(|| invalid("the coarse stage is COARSE@PLACES"))?;
                let parse = |v: &str| v.trim().parse::<usize>().ok().filter(|&n| n > 0);
                match (parse(c), parse(places)) {
                    (Some(c), Some(places)) => (kind, Some((c, places))),
                    _ => return Err(invalid("COARSE and PLACES must be positive integers")),
                }
            }
            None => (rest, None),
        };
        let dim: usize = dim
            .trim()
            .parse()
            .map_err(|_| invalid("DIM is not a non-negative integer"))?;
        let int8 = match kind.trim() {
            "int8" => true,
            "f32" => false,
            _ => return Err(invalid("KIND must be int8 or f32")),
        };
        if dim == 0 && !int8 {
            return Err(invalid(
                "no projection and f32 would be the exact rows again",
            ));
        }
        if let Some((c, _)) = coarse {
            if !int8 || dim == 0 || c >= dim {
                return Err(invalid(
                    "a coarse prefix needs int8 rows and a projection DIM above COARSE",
                ));
            }
        }
        Ok(StageOneSpec {
            projection_dim: (dim > 0).then_some(dim),
            int8,
            coarse,
        })
    }
}

/// Which two-stage rows a run adds (none when `stage_one` is empty).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TwoStageOptions {
    pub stage_one: Vec<StageOneSpec>,
    /// Places passed to the exact re-ranking; one row per stage-one spec and shortlist.
    pub shortlists: Vec<usize>,
    /// Also single-frame queries (the middle frame of each query window) against the f-frame
    /// templates, with a compact row per frame.
    pub single_frame: bool,
}

impl TwoStageOptions {
    pub fn enabled(&self) -> bool {
        !self.stage_one.is_empty()
    }

    /// Rows per template method and query kind.
    pub fn rows_per_method(&self) -> usize {
        self.stage_one.len() * self.shortlists.len()
    }

    pub(crate) fn validate(&self, seq_len: usize) -> Result<(), EvalError> {
        if !self.enabled() {
            if self.single_frame {
                return Err(EvalError::Invalid(
                    "single-frame two-stage queries need at least one --two-stage config".into(),
                ));
            }
            return Ok(());
        }
        if self.shortlists.is_empty() {
            return Err(EvalError::Invalid("no two-stage shortlist size".into()));
        }
        if let Some(n) = self.shortlists.iter().find(|&&n| n < 2) {
            return Err(EvalError::Invalid(format!(
                "shortlist {n} is below 2 (the margin test needs a runner-up)"
            )));
        }
        if self.single_frame && seq_len < 2 {
            return Err(EvalError::Invalid(
                "single-frame two-stage queries need --seq-len > 1: with f = 1 the sequence rows already are \
                 single-frame queries"
                    .into(),
            ));
        }
        Ok(())
    }
}

/// The query of a two-stage row.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QueryKind {
    /// The f-frame sequence feature, as in the exact rows of `methods`.
    Sequence,
    /// One frame (the middle one of the query window) against f-frame templates, best alignment.
    SingleFrame,
}

impl QueryKind {
    pub fn label(&self) -> &'static str {
        match self {
            QueryKind::Sequence => "sequence",
            QueryKind::SingleFrame => "single frame",
        }
    }
}

/// One two-stage row: an exact method's templates searched through a compact stage one.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TwoStageResult {
    pub name: String,
    /// Name of the exact method whose templates are searched (a row of `methods`).
    pub base: String,
    pub family: String,
    pub gamma: Option<f64>,
    pub query: QueryKind,
    pub stage_one: StageOneSpec,
    /// The full configuration passed to the index.
    pub compact: CompactConfig,
    pub templates: usize,
    pub places: usize,
    /// `TemplateIndex::compact_bytes`: what stage one streams per query.
    pub stage_one_bytes: usize,
    /// `TemplateIndex::bytes`: what the exact scan streams per query.
    pub exact_bytes: usize,
    pub compact_build_s: f64,
    pub latency: LatencyStats,
    pub latency_measures: String,
    /// `metrics.pr` is thinned to [`TWO_STAGE_PR_POINTS`] points ([`thin_pr`]); the other metrics
    /// are computed on the full curve.
    pub metrics: Metrics,
    /// Share of queries with a correct place (within the tolerance) among the shortlisted ones:
    /// the ceiling of this row's recall@k for every k.
    pub truth_shortlisted: f64,
    /// The exact scan of the same templates with the same queries.
    pub exact_recall_at_1: f64,
    pub exact_recall_at_5: f64,
    pub exact_pr_auc: f64,
    /// Two-stage minus exact (negative: lost by the two-stage search).
    pub delta_recall_at_1: f64,
    pub delta_recall_at_5: f64,
    pub delta_pr_auc: f64,
}

/// Everything the two-stage option adds to a report.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct TwoStageReport {
    pub options: TwoStageOptions,
    /// Exact single-frame scans (the reference of the single-frame rows); empty without them.
    pub single_frame_exact: Vec<MethodResult>,
    /// Tolerance of the single-frame rows in frames: the run's tolerance plus floor(f / 2), so
    /// that every place whose window holds the query frame is correct.
    pub single_frame_tolerance: Option<usize>,
    pub rows: Vec<TwoStageResult>,
}

/// Outcomes of one pass over the queries.
pub(crate) struct Scored {
    pub outcomes: Vec<QueryOutcome>,
    pub latency: LatencyStats,
    /// Share of queries with a correct place anywhere in the returned list.
    pub truth_listed: f64,
}

/// Runs `score(query index)` for every query, one at a time, timing each call.
pub(crate) fn run_scored<F>(
    queries: usize,
    tolerance: Tolerance,
    bar: &ProgressBar,
    score: F,
) -> Result<Scored, EvalError>
where
    F: Fn(usize) -> Result<Vec<PlaceScore>, IndexError>,
{
    let mut outcomes = Vec::with_capacity(queries);
    let mut micros = Vec::with_capacity(queries);
    let mut listed = 0usize;
    // One untimed query first, so thread-pool start-up and page faults are not billed to query 0.
    if queries > 0 {
        std::hint::black_box(score(0)?);
    }
    for truth in 0..queries {
        let started = Instant::now();
        let scores = score(truth)?;
        micros.push(started.elapsed().as_secs_f64() * 1e6);
        listed += usize::from(
            scores
                .iter()
                .any(|s| tolerance.is_correct(truth, s.place as usize)),
        );
        outcomes.push(QueryOutcome::of_ranking(truth, &scores));
        bar.inc(1);
    }
    Ok(Scored {
        outcomes,
        latency: LatencyStats::from_micros(&micros),
        truth_listed: if queries == 0 {
            0.0
        } else {
            listed as f64 / queries as f64
        },
    })
}

/// The queries of one query kind.
pub(crate) enum Queries<'a> {
    /// Full-length sequence features.
    Sequence(&'a [Vec<f32>]),
    /// One frame per query, of `frame_len` values.
    SingleFrame {
        frames: Vec<&'a [f32]>,
        frame_len: usize,
    },
}

impl Queries<'_> {
    fn kind(&self) -> QueryKind {
        match self {
            Queries::Sequence(_) => QueryKind::Sequence,
            Queries::SingleFrame { .. } => QueryKind::SingleFrame,
        }
    }

    fn len(&self) -> usize {
        match self {
            Queries::Sequence(q) => q.len(),
            Queries::SingleFrame { frames, .. } => frames.len(),
        }
    }

    /// The exact scan of query `i`.
    pub(crate) fn exact(
        &self,
        index: &TemplateIndex,
        i: usize,
    ) -> Result<Vec<PlaceScore>, IndexError> {
        match self {
            Queries::Sequence(q) => index.score_places(&q[i]),
            Queries::SingleFrame { frames, frame_len } => {
                index.score_places_frames(&[frames[i]], *frame_len)
            }
        }
    }

    fn two_stage(&self, index: &TemplateIndex, i: usize) -> Result<Vec<PlaceScore>, IndexError> {
        match self {
            Queries::Sequence(q) => index.score_places_two_stage(&q[i]),
            Queries::SingleFrame { frames, frame_len } => {
                index.score_places_frames_two_stage(&[frames[i]], *frame_len)
            }
        }
    }

    /// The index with the compact form this query kind needs.
    fn compact(
        &self,
        index: &TemplateIndex,
        cfg: CompactConfig,
    ) -> Result<TemplateIndex, IndexError> {
        match self {
            Queries::Sequence(_) => index.clone().with_compact(cfg),
            Queries::SingleFrame { frame_len, .. } => {
                index.clone().with_compact_frames(cfg, *frame_len)
            }
        }
    }
}

/// The two-stage rows of one exact method (`exact` is its row for the same queries).
pub(crate) fn two_stage_rows(
    opts: &TwoStageOptions,
    exact: &MethodResult,
    index: &TemplateIndex,
    queries: &Queries<'_>,
    tolerance: Tolerance,
    bar: &ProgressBar,
) -> Result<Vec<TwoStageResult>, EvalError> {
    let kind = queries.kind();
    let mut rows = Vec::with_capacity(opts.rows_per_method());
    for spec in &opts.stage_one {
        for &shortlist in &opts.shortlists {
            let cfg = spec.config(shortlist);
            let started = Instant::now();
            let compact = queries.compact(index, cfg)?;
            let compact_build_s = started.elapsed().as_secs_f64();
            let scored = run_scored(queries.len(), tolerance, bar, |i| {
                queries.two_stage(&compact, i)
            })?;
            let mut metrics = evaluate(&scored.outcomes, tolerance);
            metrics.pr = thin_pr(&metrics.pr, TWO_STAGE_PR_POINTS);
            let e = &exact.metrics;
            let base = match kind {
                QueryKind::Sequence => exact.name.clone(),
                QueryKind::SingleFrame => exact
                    .name
                    .strip_suffix(SINGLE_FRAME_SUFFIX)
                    .unwrap_or(&exact.name)
                    .to_string(),
            };
            rows.push(TwoStageResult {
                name: format!(
                    "{base} [{}two-stage {}, shortlist {shortlist}]",
                    match kind {
                        QueryKind::Sequence => "",
                        QueryKind::SingleFrame => "single frame, ",
                    },
                    spec.label()
                ),
                base,
                family: exact.family.clone(),
                gamma: exact.gamma,
                query: kind,
                stage_one: *spec,
                compact: cfg,
                templates: compact.len(),
                places: compact.places(),
                stage_one_bytes: compact.compact_bytes(),
                exact_bytes: compact.bytes(),
                compact_build_s,
                latency: scored.latency,
                latency_measures: format!(
                    "{} two-stage score (stage one over the compact rows, exact re-ranking of the shortlist), \
                     one query at a time",
                    match kind {
                        QueryKind::Sequence => "TemplateIndex::score_places_two_stage:",
                        QueryKind::SingleFrame => "TemplateIndex::score_places_frames_two_stage:",
                    }
                ),
                truth_shortlisted: scored.truth_listed,
                exact_recall_at_1: e.recall_at_1,
                exact_recall_at_5: e.recall_at_5,
                exact_pr_auc: e.pr_auc,
                delta_recall_at_1: metrics.recall_at_1 - e.recall_at_1,
                delta_recall_at_5: metrics.recall_at_5 - e.recall_at_5,
                delta_pr_auc: metrics.pr_auc - e.pr_auc,
                metrics,
            });
        }
    }
    Ok(rows)
}

/// Points kept of a two-stage row's PR curve: dozens of rows with one point per query would make
/// results.json tens of megabytes, and the summary metrics are computed before thinning.
pub const TWO_STAGE_PR_POINTS: usize = 101;

/// Appended to an exact method's name for its single-frame exact row.
pub(crate) const SINGLE_FRAME_SUFFIX: &str = " [single frame, exact]";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stage_one_specs_parse_and_print() {
        let s: StageOneSpec = "512:int8".parse().unwrap();
        assert_eq!(
            s,
            StageOneSpec {
                projection_dim: Some(512),
                int8: true,
                coarse: None
            }
        );
        assert_eq!(s.label(), "512:int8");
        let coarse: StageOneSpec = "512:int8:128@300".parse().unwrap();
        assert_eq!(coarse.coarse, Some((128, 300)));
        assert_eq!(coarse.label(), "512:int8:128@300");
        let cfg = coarse.config(50);
        assert_eq!((cfg.coarse_dim, cfg.coarse_shortlist), (Some(128), 300));
        assert_eq!(coarse.config(500).coarse_shortlist, 500);
        for bad in [
            "512:int8:128",
            "512:int8:512@10",
            "512:f32:128@10",
            "0:int8:8@10",
            "512:int8:0@5",
        ] {
            assert!(bad.parse::<StageOneSpec>().is_err(), "{bad}");
        }
        let full: StageOneSpec = " 0:int8 ".parse().unwrap();
        assert_eq!(full.projection_dim, None);
        assert_eq!(full.label(), "0:int8");
        let f32_proj: StageOneSpec = "128:f32".parse().unwrap();
        assert!(!f32_proj.int8);
        for bad in ["512", "0:f32", "x:int8", "512:int4", "-3:int8"] {
            assert!(bad.parse::<StageOneSpec>().is_err(), "{bad}");
        }
        let cfg = s.config(7);
        assert_eq!(cfg.shortlist, 7);
        assert_eq!(cfg.center, CompactConfig::default().center);
    }

    #[test]
    fn options_are_validated() {
        let spec = StageOneSpec {
            projection_dim: Some(64),
            int8: true,
            coarse: None,
        };
        let ok = TwoStageOptions {
            stage_one: vec![spec],
            shortlists: vec![2, 50],
            single_frame: true,
        };
        assert!(ok.validate(3).is_ok());
        assert!(ok.validate(1).is_err(), "single frame needs f > 1");
        let tiny = TwoStageOptions {
            shortlists: vec![1],
            ..ok.clone()
        };
        assert!(tiny.validate(3).is_err());
        let orphan = TwoStageOptions {
            stage_one: Vec::new(),
            ..ok
        };
        assert!(orphan.validate(3).is_err());
        assert!(TwoStageOptions::default().validate(1).is_ok());
    }
}
