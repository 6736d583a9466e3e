//! The evaluation protocol of the LORS paper on a folder dataset.
//!
//! Place `i` starts at frame `i * stride`; its scene in condition `c` is the sequence feature of
//! frames `[i * stride, i * stride + f)` and its query is the same window in the query condition.
//! Per place, LORS over the scenes of the training conditions picks templates by gamma; the index
//! holds the kept templates of all places; each query is scored against all places. Baselines: each
//! training condition alone, all templates, and SeqSLAM against one training condition. With
//! [`TwoStageOptions`], every template method is also answered through the compact two-stage search
//! (see [`super::two_stage`]), next to its exact scan.
//!
//! Frame counts that differ between the used conditions are cut to the smallest one, with a
//! warning in the report (Nordland-style datasets are aligned by index, so the common prefix is
//! the aligned part).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::dataset::{ConditionFolder, DatasetError, FolderDataset};
use super::fomp_rows::{fomp_rows, fomp_steps, FompInput, FompOptions, FompReport};
use super::geo_rows::{geo_rows, read_positions, GeoInput, GeoOptions};
use super::metrics::{evaluate, LatencyStats, Metrics, QueryOutcome, Tolerance};
use super::rerank_rows::{halge_rows, hierarchical_rows, RerankInput, RerankOptions};
use super::seqslam::{difference_column, enhance_column, sequence_costs};
use super::service_row::{service_row, ServiceInput, ServiceReport};
use super::study::{run_study, StudyData, StudyReport, Weighting};
use super::two_stage::{
    run_scored, two_stage_rows, Queries, TwoStageOptions, TwoStageReport, SINGLE_FRAME_SUFFIX,
};
use super::verified_rows::{verified_rows, VerifyInput, VerifyOptions};
use crate::features::{self, DecodeLimits, DescriptorConfig, FeatureError, Frame, FrameTransform};
use crate::jobs::modality::{learn_modality_weights, DEFAULT_SRAL_SAMPLES};
use crate::recognize::index::stored_form;
use crate::recognize::{
    IndexBuilder, IndexError, PlaceScore, RowPrecision, TemplateIndex, TemplateMeta,
};
use crate::settings::Settings;
use crate::solve::SralParams;
use crate::solve::{solve_lors, LorsError, LorsParams};

/// Errors of an evaluation run.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("invalid evaluation options: {0}")]
    Invalid(String),
    #[error("descriptor error: {0}")]
    Feature(#[from] FeatureError),
    #[error("LORS failed for place {place}: {source}")]
    Lors { place: usize, source: LorsError },
    #[error("template index error: {0}")]
    Index(#[from] IndexError),
    #[error("cannot write {path}: {message}")]
    Write { path: PathBuf, message: String },
}

/// Which training condition the SeqSLAM baseline uses as its reference traverse.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SeqSlamReference {
    /// The first training condition.
    First,
    /// One named training condition.
    Condition(String),
    /// Every training condition; the report keeps the best by PR-AUC.
    Best,
    /// Every training condition, each reported.
    All,
    /// No SeqSLAM baseline.
    None,
}

/// SeqSLAM baseline settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SeqSlamOptions {
    pub reference: SeqSlamReference,
    /// Frames per line; defaults to the template sequence length f so both see the same frames.
    pub seq_len: usize,
    /// Reference frames of the local contrast enhancement window; 0 turns enhancement off.
    pub enhance_window: usize,
    pub velocities: Vec<f32>,
}

/// Everything one run needs.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalOptions {
    pub dataset: PathBuf,
    pub train: Vec<String>,
    pub query: String,
    /// Sequence length f (frames per template / query).
    pub seq_len: usize,
    pub lambda: f64,
    pub gammas: Vec<f64>,
    pub descriptors: DescriptorConfig,
    /// Ground-truth tolerance in frames.
    pub tolerance: usize,
    /// Frames between consecutive places.
    pub stride: usize,
    /// At most this many places (the first ones).
    pub limit: Option<usize>,
    /// Resample every frame to this size before describing it.
    pub size: Option<(u32, u32)>,
    pub seqslam: SeqSlamOptions,
    /// Two-stage rows (compact stage one + exact re-ranking) for every template method.
    #[serde(default)]
    pub two_stage: TwoStageOptions,
    /// The recognition-quality study (modality weightings, centering, hub-corrected scoring);
    /// on unless `--no-study`.
    #[serde(default = "default_true")]
    pub study: bool,
    /// Settings of the `service` row that differ from `placerec serve`'s defaults, as `serve --set`
    /// takes them (`path`, `value`), e.g. `("descriptor.prenormalise", "none")`: to measure what a
    /// setting does to the whole pipeline. Empty: the defaults.
    #[serde(default)]
    pub service_overrides: Vec<(String, String)>,
    /// Second-stage (re-ranking) rows.
    #[serde(default)]
    pub rerank: RerankOptions,
    /// FOMP rows on a panorama dataset.
    #[serde(default)]
    pub fomp: FompOptions,
    /// Geometric verification rows on the "all templates" ranking.
    #[serde(default)]
    pub verify: VerifyOptions,
    /// Geo prior and filter rows on the "all templates" ranking (simulated GPS noise).
    #[serde(default)]
    pub geo: GeoOptions,
    /// Precision of the template methods' index rows: `int8` scores every template method (and
    /// its two-stage and re-rank rows) on its rows as int8 storage would give them back, to
    /// measure what the leaner rows cost in recall. The `service` row and the study keep f32.
    #[serde(default)]
    pub exact_rows: RowPrecision,
    /// Decode frames as the service decodes them for gray-only descriptors (a JPEG's luma plane
    /// alone) rather than in colour, to measure what the cheaper decode does to recall. Colour
    /// modalities then see gray.
    #[serde(default)]
    pub gray_decode: bool,
}

fn default_true() -> bool {
    true
}

/// The settings the `service` row runs with: `placerec serve`'s defaults with the run's overrides.
fn service_settings(opts: &EvalOptions) -> Result<Settings, EvalError> {
    Settings::load(None, std::iter::empty(), &opts.service_overrides)
        .map_err(|e| EvalError::Invalid(format!("--service-set: {e}")))
}

/// The modalities the study weighs: HOG with the run's parameters, the others at their defaults,
/// all pre-normalised as the run's descriptors are.
pub fn study_descriptors(run: &DescriptorConfig) -> DescriptorConfig {
    use crate::features::DescriptorKind;
    DescriptorConfig {
        kinds: vec![
            DescriptorKind::Hog,
            DescriptorKind::Lbp,
            DescriptorKind::Gist,
            DescriptorKind::Colour,
        ],
        hog: run.hog.clone(),
        prenormalise: run.prenormalise,
        clahe: run.clahe,
        ..DescriptorConfig::default()
    }
}

/// What the dataset looked like.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DatasetSummary {
    pub root: PathBuf,
    pub available_conditions: Vec<String>,
    pub frames_per_condition: BTreeMap<String, usize>,
    /// Frames per condition after cutting to the common length.
    pub frames: usize,
    pub places: usize,
    pub frame_size: (u32, u32),
    pub warnings: Vec<String>,
}

/// Descriptor lengths and extraction cost.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DescriptorSummary {
    pub kinds: Vec<String>,
    /// Pre-normalisation of the gray frames before the run's descriptors (the `service` row uses
    /// the service's own setting). Runs written before it existed had none.
    #[serde(default = "no_prenormalise")]
    pub prenormalise: features::Prenormalise,
    pub frame_len: usize,
    /// Length of a template / query vector (f frames).
    pub template_len: usize,
    /// Wall time of describe_frame per frame, measured one frame at a time on query frames.
    pub describe_frame_latency: LatencyStats,
    /// Wall time of decoding and describing all used frames (parallel).
    pub extraction_total_s: f64,
}

fn no_prenormalise() -> features::Prenormalise {
    features::Prenormalise::None
}

/// One method's results.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MethodResult {
    pub name: String,
    /// "lors", "single", "all" or "seqslam".
    pub family: String,
    pub gamma: Option<f64>,
    /// Training condition of a single-condition or SeqSLAM baseline.
    pub reference: Option<String>,
    pub templates_kept: usize,
    pub templates_total: usize,
    pub kept_percent: f64,
    /// Bytes of the kept templates (f32 rows; for SeqSLAM the reference thumbnails).
    pub bytes: usize,
    /// LORS solves and selection plus index build (baselines: index build only).
    pub train_total_s: f64,
    pub train_per_place_ms: f64,
    /// Per-query wall time, one query at a time; `latency_measures` says of what.
    pub latency: LatencyStats,
    pub latency_measures: String,
    pub metrics: Metrics,
}

/// How often each training condition was kept at one gamma.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct GammaSelection {
    pub gamma: f64,
    pub kept_by_condition: BTreeMap<String, usize>,
    /// `histogram[k]` = number of places keeping k templates.
    pub templates_per_place_histogram: Vec<usize>,
}

/// LORS solver statistics over all places.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LorsSummary {
    pub lambda: f64,
    pub scenes_per_place: usize,
    pub mean_iterations: f64,
    pub converged_fraction: f64,
    /// Mean share of the place's total rho carried by each training condition.
    pub mean_rho_share_by_condition: BTreeMap<String, f64>,
    pub selections: Vec<GammaSelection>,
    pub solve_total_s: f64,
}

/// The full result of one run (written as results.json).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalReport {
    pub options: EvalOptions,
    pub dataset: DatasetSummary,
    pub descriptor: DescriptorSummary,
    pub lors: LorsSummary,
    /// Exact rows: every method scans all of its templates (or reference frames).
    pub methods: Vec<MethodResult>,
    /// Two-stage rows of the template methods, when asked for (`--two-stage`).
    #[serde(default)]
    pub two_stage: Option<TwoStageReport>,
    /// The recognition-quality study, when run.
    #[serde(default)]
    pub study: Option<StudyReport>,
    /// What the `service` row kept and how its confidence did.
    #[serde(default)]
    pub service: Option<ServiceReport>,
    /// What the FOMP rows learned and their heading errors, when asked for (`--fomp`).
    #[serde(default)]
    pub fomp: Option<FompReport>,
    pub notes: Vec<String>,
}

fn progress(len: usize, message: &'static str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64).with_message(message);
    if let Ok(style) =
        ProgressStyle::with_template("{msg:>10} [{bar:40}] {pos}/{len} {elapsed}/{eta}")
    {
        bar.set_style(style);
    }
    bar
}

fn validate(opts: &EvalOptions) -> Result<(), EvalError> {
    let invalid = |m: String| Err(EvalError::Invalid(m));
    if opts.train.is_empty() {
        return invalid("no training conditions".into());
    }
    for (i, c) in opts.train.iter().enumerate() {
        if opts.train[..i].contains(c) {
            return invalid(format!("training condition {c:?} given twice"));
        }
    }
    if opts.train.contains(&opts.query) {
        return invalid(format!(
            "query condition {:?} is also a training condition: its frames would be the templates",
            opts.query
        ));
    }
    if opts.seq_len == 0 || opts.stride == 0 {
        return invalid("--seq-len and --stride must be at least 1".into());
    }
    if !(opts.lambda >= 0.0 && opts.lambda.is_finite()) {
        return invalid(format!("lambda {} must be finite and >= 0", opts.lambda));
    }
    if opts.gammas.is_empty() {
        return invalid("no gamma values".into());
    }
    if let Some(g) = opts.gammas.iter().find(|g| !(**g > 0.0 && **g <= 1.0)) {
        return invalid(format!("gamma {g} is outside (0, 1]"));
    }
    if opts.limit == Some(0) {
        return invalid("--limit must be at least 1".into());
    }
    if let SeqSlamReference::Condition(name) = &opts.seqslam.reference {
        if !opts.train.contains(name) {
            return invalid(format!(
                "SeqSLAM reference {name:?} is not a training condition"
            ));
        }
    }
    opts.two_stage.validate(opts.seq_len)?;
    opts.descriptors.validate()?;
    Ok(())
}

/// Per-condition extracted data.
struct ConditionData {
    /// Frame descriptors, empty for frames no sequence uses.
    frames: Vec<Vec<f32>>,
    /// SeqSLAM thumbnails of all used frames (empty when this condition does not take part).
    thumbs: Vec<Vec<f32>>,
    /// The study's descriptors of the used frames (empty without the study).
    study: Vec<Vec<f32>>,
    /// The service's default descriptors of the used frames.
    service: Vec<Vec<f32>>,
}

fn describe_condition(
    folder: &ConditionFolder,
    frames: usize,
    needed: &[bool],
    with_thumbs: bool,
    opts: &EvalOptions,
    service_cfg: &DescriptorConfig,
    bar: &ProgressBar,
) -> Result<ConditionData, EvalError> {
    let limits = DecodeLimits::default();
    let study_cfg = opts.study.then(|| study_descriptors(&opts.descriptors));
    let service_is_run = *service_cfg == opts.descriptors;
    // Per frame: run descriptor, SeqSLAM thumbnail, study descriptor, service descriptor.
    type Described = (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>);
    let results: Vec<Described> = (0..frames)
        .into_par_iter()
        .map(|index| {
            let mut out = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            if needed[index] || with_thumbs {
                let frame = if opts.gray_decode {
                    folder.load_gray(index, opts.size, &limits)?
                } else {
                    load_one(folder, index, opts.size, &limits)?
                };
                if needed[index] {
                    out.0 = features::describe_frame(&frame, &opts.descriptors);
                    if let Some(cfg) = &study_cfg {
                        out.2 = features::describe_frame(&frame, cfg);
                    }
                    out.3 = if service_is_run {
                        out.0.clone()
                    } else {
                        features::describe_frame(&frame, service_cfg)
                    };
                }
                if with_thumbs {
                    out.1 = features::seqslam(&frame, &opts.descriptors.seqslam);
                }
            }
            bar.inc(1);
            Ok(out)
        })
        .collect::<Result<_, EvalError>>()?;
    let mut frames = Vec::with_capacity(results.len());
    let mut thumbs = Vec::with_capacity(results.len());
    let mut study = Vec::with_capacity(results.len());
    let mut service = Vec::with_capacity(results.len());
    for (f, t, st, sv) in results {
        frames.push(f);
        thumbs.push(t);
        study.push(st);
        service.push(sv);
    }
    Ok(ConditionData {
        frames,
        thumbs: if with_thumbs { thumbs } else { Vec::new() },
        study: if opts.study { study } else { Vec::new() },
        service,
    })
}

pub(super) fn load_one(
    folder: &ConditionFolder,
    index: usize,
    size: Option<(u32, u32)>,
    limits: &DecodeLimits,
) -> Result<Frame, EvalError> {
    let mut frames = folder.load(&[index], size, limits, &|| {})?;
    frames
        .pop()
        .ok_or_else(|| EvalError::Invalid(format!("frame {index} of {} did not load", folder.name)))
}

/// The index of `templates` (place, condition) with rows in `rows` precision (frames of
/// `frame_len` values each, quantised on their own).
fn build_index(
    dim: usize,
    templates: impl Iterator<Item = (usize, usize)>,
    scenes: &[Vec<Vec<f32>>],
    rows: RowPrecision,
    frame_len: usize,
) -> Result<TemplateIndex, EvalError> {
    let mut builder = IndexBuilder::new(dim);
    for (place, condition) in templates {
        let meta = TemplateMeta {
            place: place as u64,
            template: condition as u64,
        };
        let template = &scenes[condition][place];
        match rows {
            RowPrecision::F32 => builder.add(meta, template)?,
            lean => builder.add(meta, &lean.read_back(&stored_form(template), frame_len))?,
        }
    }
    Ok(builder.build())
}

/// The "all templates" row, which the verified and geo rows re-order.
fn all_templates_row(methods: &[MethodResult]) -> Result<MethodResult, EvalError> {
    methods
        .iter()
        .find(|m| m.family == "all")
        .cloned()
        .ok_or_else(|| EvalError::Invalid("no \"all templates\" row".into()))
}

fn run_queries(
    index: &TemplateIndex,
    queries: &[Vec<f32>],
    bar: &ProgressBar,
) -> Result<(Vec<QueryOutcome>, LatencyStats), EvalError> {
    let mut outcomes = Vec::with_capacity(queries.len());
    let mut micros = Vec::with_capacity(queries.len());
    // One untimed query first, so thread-pool start-up and page faults are not billed to query 0.
    if let Some(first) = queries.first() {
        std::hint::black_box(index.score_places(first)?);
    }
    for (truth, query) in queries.iter().enumerate() {
        let started = Instant::now();
        let scores = index.score_places(query)?;
        micros.push(started.elapsed().as_secs_f64() * 1e6);
        outcomes.push(QueryOutcome::of_ranking(truth, &scores));
        bar.inc(1);
    }
    Ok((outcomes, LatencyStats::from_micros(&micros)))
}

/// Runs the whole protocol and returns the report (nothing is written here).
pub fn run_eval(opts: &EvalOptions) -> Result<EvalReport, EvalError> {
    validate(opts)?;
    let dataset = FolderDataset::open(&opts.dataset)?;
    let mut used: Vec<&ConditionFolder> = Vec::new();
    for name in opts.train.iter().chain(std::iter::once(&opts.query)) {
        used.push(dataset.condition(name)?);
    }
    let mut warnings = Vec::new();
    let frames_per_condition: BTreeMap<String, usize> = used
        .iter()
        .map(|c| (c.name.clone(), c.files.len()))
        .collect();
    let total_frames = used.iter().map(|c| c.files.len()).min().unwrap_or(0);
    if used.iter().any(|c| c.files.len() != total_frames) {
        warnings.push(format!(
            "conditions have different frame counts ({frames_per_condition:?}); using the first {total_frames} of each"
        ));
    }
    let f = opts.seq_len;
    if total_frames < f {
        return Err(EvalError::Invalid(format!(
            "{total_frames} frames cannot hold one sequence of {f}"
        )));
    }
    let mut places = (total_frames - f) / opts.stride + 1;
    if let Some(limit) = opts.limit {
        places = places.min(limit);
    }
    let seqslam_len = opts.seqslam.seq_len.max(1);
    let max_velocity = opts
        .seqslam
        .velocities
        .iter()
        .copied()
        .fold(1.0f32, f32::max);
    let line_reach =
        ((max_velocity as f64) * (seqslam_len.saturating_sub(1)) as f64).ceil() as usize + 1;
    let last_start = (places - 1) * opts.stride;
    let frames = total_frames
        .min(last_start + f.max(line_reach).max(seqslam_len) + opts.seqslam.enhance_window / 2);
    let mut needed = vec![false; frames];
    for place in 0..places {
        for flag in &mut needed[place * opts.stride..place * opts.stride + f] {
            *flag = true;
        }
    }

    let seqslam_refs: Vec<String> = match &opts.seqslam.reference {
        SeqSlamReference::First => vec![opts.train[0].clone()],
        SeqSlamReference::Condition(name) => vec![name.clone()],
        SeqSlamReference::Best | SeqSlamReference::All => opts.train.clone(),
        SeqSlamReference::None => Vec::new(),
    };

    let probe = load_one(used[0], 0, opts.size, &DecodeLimits::default())?;
    let frame_size = (probe.width, probe.height);

    // 1. Descriptors.
    let extraction_started = Instant::now();
    let bar = progress(frames * used.len(), "describe");
    // The service row's settings, read once: its descriptors here, its pipeline in step 6.
    let service = service_settings(opts)?;
    let mut data: Vec<ConditionData> = Vec::new();
    for folder in &used {
        let with_thumbs = !seqslam_refs.is_empty()
            && (seqslam_refs.contains(&folder.name) || folder.name == opts.query);
        data.push(describe_condition(
            folder,
            frames,
            &needed,
            with_thumbs,
            opts,
            &service.descriptor,
            &bar,
        )?);
    }
    bar.finish_and_clear();
    let extraction_total_s = extraction_started.elapsed().as_secs_f64();
    let frame_len = data[0].frames[0].len();

    let mut describe_micros = Vec::new();
    let query_folder = used[used.len() - 1];
    for index in (0..frames).step_by((frames / 100).max(1)).take(100) {
        let frame = load_one(query_folder, index, opts.size, &DecodeLimits::default())?;
        let started = Instant::now();
        let v = features::describe_frame(&frame, &opts.descriptors);
        describe_micros.push(started.elapsed().as_secs_f64() * 1e6);
        std::hint::black_box(v);
    }

    // 2. Sequence features: scenes[condition][place]; the query condition is last.
    let scenes: Vec<Vec<Vec<f32>>> = data
        .iter()
        .map(|d| {
            (0..places)
                .map(|p| {
                    features::sequence_feature(&d.frames[p * opts.stride..p * opts.stride + f])
                })
                .collect::<Result<Vec<_>, _>>()
        })
        .collect::<Result<_, _>>()?;
    let dim = scenes[0][0].len();
    let s = opts.train.len();
    let queries = &scenes[s];

    // 3. LORS per place.
    let params = LorsParams {
        lambda: opts.lambda,
        ..LorsParams::default()
    };
    let bar = progress(places, "train");
    let mut kept: Vec<Vec<Vec<usize>>> = vec![Vec::with_capacity(places); opts.gammas.len()];
    let mut solve_total_s = 0.0;
    let mut iterations = 0usize;
    let mut converged = 0usize;
    let mut rho_share = vec![0.0f64; s];
    for place in 0..places {
        let columns: Vec<&[f32]> = scenes[..s].iter().map(|c| c[place].as_slice()).collect();
        let started = Instant::now();
        let solution =
            solve_lors(&columns, &params).map_err(|source| EvalError::Lors { place, source })?;
        let mut picks = Vec::with_capacity(opts.gammas.len());
        for &gamma in &opts.gammas {
            picks.push(
                solution
                    .select_templates(gamma)
                    .map_err(|source| EvalError::Lors { place, source })?,
            );
        }
        solve_total_s += started.elapsed().as_secs_f64();
        for (g, pick) in picks.into_iter().enumerate() {
            kept[g].push(pick);
        }
        iterations += solution.iterations;
        converged += usize::from(solution.converged);
        let total: f64 = solution.rho.iter().sum();
        if total > 0.0 {
            for (share, rho) in rho_share.iter_mut().zip(&solution.rho) {
                *share += rho / total;
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();

    let selections = opts
        .gammas
        .iter()
        .zip(&kept)
        .map(|(&gamma, picks)| {
            let mut kept_by_condition: BTreeMap<String, usize> =
                opts.train.iter().map(|c| (c.clone(), 0)).collect();
            let mut histogram = vec![0usize; s + 1];
            for pick in picks {
                histogram[pick.len()] += 1;
                for &c in pick {
                    *kept_by_condition.entry(opts.train[c].clone()).or_default() += 1;
                }
            }
            GammaSelection {
                gamma,
                kept_by_condition,
                templates_per_place_histogram: histogram,
            }
        })
        .collect();
    let lors = LorsSummary {
        lambda: opts.lambda,
        scenes_per_place: s,
        mean_iterations: iterations as f64 / places as f64,
        converged_fraction: converged as f64 / places as f64,
        mean_rho_share_by_condition: opts
            .train
            .iter()
            .zip(&rho_share)
            .map(|(c, share)| (c.clone(), share / places as f64))
            .collect(),
        selections,
        solve_total_s,
    };

    // 4. Index methods.
    let tolerance = Tolerance {
        frames: opts.tolerance,
        stride: opts.stride,
    };
    let total_templates = places * s;
    let score_note =
        "score only: TemplateIndex::score_places of one f-frame query, one query at a time \
                      (describe cost: descriptor.describe_frame_latency per frame)";
    struct Plan {
        name: String,
        family: &'static str,
        gamma: Option<f64>,
        reference: Option<String>,
        templates: Vec<(usize, usize)>,
        learn_s: f64,
    }
    let mut plans = Vec::new();
    for (g, &gamma) in opts.gammas.iter().enumerate() {
        plans.push(Plan {
            name: format!("LORS gamma={gamma}"),
            family: "lors",
            gamma: Some(gamma),
            reference: None,
            templates: kept[g]
                .iter()
                .enumerate()
                .flat_map(|(p, pick)| pick.iter().map(move |&c| (p, c)))
                .collect(),
            learn_s: solve_total_s,
        });
    }
    for (c, name) in opts.train.iter().enumerate() {
        plans.push(Plan {
            name: format!("single: {name}"),
            family: "single",
            gamma: None,
            reference: Some(name.clone()),
            templates: (0..places).map(|p| (p, c)).collect(),
            learn_s: 0.0,
        });
    }
    plans.push(Plan {
        name: "all templates".into(),
        family: "all",
        gamma: None,
        reference: None,
        templates: (0..places)
            .flat_map(|p| (0..s).map(move |c| (p, c)))
            .collect(),
        learn_s: 0.0,
    });

    let ts = &opts.two_stage;
    let single_frame_tolerance = Tolerance {
        frames: opts.tolerance + f / 2,
        stride: opts.stride,
    };
    // The middle frame of each query window: the windows of the places within floor(f / 2)
    // frames of the truth all hold it, hence the widened tolerance.
    let single_frame_queries = (ts.enabled() && ts.single_frame).then(|| Queries::SingleFrame {
        frames: (0..places)
            .map(|p| data[s].frames[p * opts.stride + f / 2].as_slice())
            .collect(),
        frame_len,
    });
    let two_stage_passes = if ts.enabled() {
        ts.rows_per_method() + usize::from(ts.single_frame) * (1 + ts.rows_per_method())
    } else {
        0
    };
    let mut two_stage = ts.enabled().then(|| TwoStageReport {
        options: ts.clone(),
        single_frame_tolerance: ts.single_frame.then_some(single_frame_tolerance.frames),
        ..TwoStageReport::default()
    });
    let mut methods = Vec::new();
    let bar = progress(
        places * (plans.len() * (1 + two_stage_passes) + seqslam_refs.len()),
        "query",
    );
    for plan in plans {
        let started = Instant::now();
        let templates_kept = plan.templates.len();
        let index = build_index(
            dim,
            plan.templates.into_iter(),
            &scenes,
            opts.exact_rows,
            dim / f,
        )?;
        let train_total_s = plan.learn_s + started.elapsed().as_secs_f64();
        let (outcomes, latency) = run_queries(&index, queries, &bar)?;
        let exact = MethodResult {
            name: plan.name,
            family: plan.family.into(),
            gamma: plan.gamma,
            reference: plan.reference,
            templates_kept,
            templates_total: total_templates,
            kept_percent: 100.0 * templates_kept as f64 / total_templates as f64,
            bytes: index.bytes(),
            train_total_s,
            train_per_place_ms: 1e3 * train_total_s / places as f64,
            latency,
            latency_measures: score_note.into(),
            metrics: evaluate(&outcomes, tolerance),
        };
        if let Some(report) = two_stage.as_mut() {
            let sequence = Queries::Sequence(queries);
            report.rows.extend(two_stage_rows(
                ts, &exact, &index, &sequence, tolerance, &bar,
            )?);
            if let Some(single) = &single_frame_queries {
                let scored = run_scored(places, single_frame_tolerance, &bar, |i| {
                    single.exact(&index, i)
                })?;
                let single_exact = MethodResult {
                    name: format!("{}{SINGLE_FRAME_SUFFIX}", exact.name),
                    latency: scored.latency,
                    latency_measures: "score only: TemplateIndex::score_places_frames of the middle frame of the \
                                       query window against the f-frame templates (best alignment), one query at a time"
                        .into(),
                    metrics: evaluate(&scored.outcomes, single_frame_tolerance),
                    ..exact.clone()
                };
                report.rows.extend(two_stage_rows(
                    ts,
                    &single_exact,
                    &index,
                    single,
                    single_frame_tolerance,
                    &bar,
                )?);
                report.single_frame_exact.push(single_exact);
            }
        }
        methods.push(exact);
    }

    // 4b. Second-stage rows on the "all templates" ranking.
    let mut rerank_notes = Vec::new();
    if opts.rerank.halge
        || opts.rerank.hierarchical
        || opts.verify.enabled
        || !opts.geo.noise_m.is_empty()
    {
        let index = build_index(
            dim,
            (0..places).flat_map(|p| (0..s).map(move |c| (p, c))),
            &scenes,
            opts.exact_rows,
            dim / f,
        )?;
        let first_stage: Vec<Vec<PlaceScore>> = scenes[s]
            .iter()
            .map(|q| index.score_places(q))
            .collect::<Result<_, _>>()?;
        let bar = progress(places * (s + 1), "rerank");
        let input = RerankInput {
            options: &opts.rerank,
            folders: &used[..s],
            scenes: &scenes,
            index: &index,
            first_stage: &first_stage,
            places,
            stride: opts.stride,
            seq_len: f,
            size: opts.size,
            descriptors: &opts.descriptors,
            tolerance,
            bar: &bar,
        };
        if opts.rerank.halge {
            let (rows, notes) = halge_rows(&input)?;
            methods.extend(rows);
            rerank_notes.extend(notes);
        }
        if opts.rerank.hierarchical {
            let (rows, notes) = hierarchical_rows(&input, used[s])?;
            methods.extend(rows);
            rerank_notes.extend(notes);
        }
        bar.finish_and_clear();
        if opts.verify.enabled {
            let baseline = all_templates_row(&methods)?;
            let bar = progress(places * (s + 2), "verify");
            let (rows, notes) = verified_rows(&VerifyInput {
                options: &opts.verify,
                folders: &used[..s],
                query_folder: used[s],
                first_stage: &first_stage,
                baseline: &baseline,
                places,
                stride: opts.stride,
                seq_len: f,
                tolerance,
                bar: &bar,
            })?;
            bar.finish_and_clear();
            methods.extend(rows);
            rerank_notes.extend(notes);
        }
        if !opts.geo.noise_m.is_empty() {
            let baseline = all_templates_row(&methods)?;
            let positions = read_positions(&opts.dataset)?;
            let (rows, notes) = geo_rows(&GeoInput {
                options: &opts.geo,
                positions: &positions,
                index: &index,
                queries: &scenes[s],
                first_stage: &first_stage,
                baseline: &baseline,
                places,
                stride: opts.stride,
                seq_len: f,
                tolerance,
            })?;
            methods.extend(rows);
            rerank_notes.extend(notes);
        }
    }

    // 4c. FOMP rows on panoramas.
    let mut fomp = None;
    if opts.fomp.enabled {
        let bar = progress(fomp_steps(places, s + 1, &opts.fomp), "fomp");
        let (rows, report) = fomp_rows(&FompInput {
            options: &opts.fomp,
            folders: &used[..=s],
            places,
            stride: opts.stride,
            tolerance,
            bar: &bar,
        })?;
        bar.finish_and_clear();
        methods.extend(rows);
        fomp = Some(report);
    }

    // 5. SeqSLAM against one (or each) training condition.
    let starts: Vec<usize> = (0..places).map(|p| p * opts.stride).collect();
    let query_thumbs = &data[s].thumbs;
    let mut seqslam_results = Vec::new();
    for reference in &seqslam_refs {
        let Some(c) = opts.train.iter().position(|t| t == reference) else {
            continue;
        };
        let ref_thumbs = &data[c].thumbs;
        let mut outcomes = Vec::with_capacity(places);
        let mut micros = Vec::with_capacity(places);
        for (truth, &start) in starts.iter().enumerate() {
            let started = Instant::now();
            let len = seqslam_len.min(frames - start);
            let columns: Vec<Vec<f32>> = (start..start + len)
                .map(|q| {
                    let column = difference_column(ref_thumbs, &query_thumbs[q]);
                    if opts.seqslam.enhance_window == 0 {
                        column
                    } else {
                        enhance_column(&column, opts.seqslam.enhance_window)
                    }
                })
                .collect();
            let column_refs: Vec<&[f32]> = columns.iter().map(|c| c.as_slice()).collect();
            let costs = sequence_costs(&column_refs, &starts, &opts.seqslam.velocities);
            let mut order: Vec<usize> = (0..places).collect();
            order.sort_by(|&a, &b| costs[a].total_cmp(&costs[b]).then(a.cmp(&b)));
            micros.push(started.elapsed().as_secs_f64() * 1e6);
            let ranked = order.iter().take(5).map(|&p| (p, -costs[p])).collect();
            outcomes.push(QueryOutcome { truth, ranked });
            bar.inc(1);
        }
        let bytes = ref_thumbs
            .iter()
            .map(|t| std::mem::size_of_val(t.as_slice()))
            .sum();
        seqslam_results.push(MethodResult {
            name: format!("SeqSLAM ({reference})"),
            family: "seqslam".into(),
            gamma: None,
            reference: Some(reference.clone()),
            templates_kept: places,
            templates_total: total_templates,
            kept_percent: 100.0 * places as f64 / total_templates as f64,
            bytes,
            train_total_s: 0.0,
            train_per_place_ms: 0.0,
            latency: LatencyStats::from_micros(&micros),
            latency_measures: format!(
                "{len} difference columns against all {} reference frames, contrast enhancement and line search, \
                 from thumbnails (thumbnail extraction not included)",
                frames,
                len = seqslam_len
            ),
            metrics: evaluate(&outcomes, tolerance),
        });
    }
    bar.finish_and_clear();
    if opts.seqslam.reference == SeqSlamReference::Best {
        if let Some(best) = seqslam_results
            .into_iter()
            .max_by(|a, b| a.metrics.pr_auc.total_cmp(&b.metrics.pr_auc))
        {
            methods.push(MethodResult {
                name: format!(
                    "SeqSLAM (best: {})",
                    best.reference.clone().unwrap_or_default()
                ),
                ..best
            });
        }
    } else {
        methods.extend(seqslam_results);
    }

    // 6. The service's default pipeline, by the service's code.
    let service_frames: Vec<Vec<Vec<f32>>> = data
        .iter_mut()
        .map(|d| std::mem::take(&mut d.service))
        .collect();
    let (service_method, service_report) = service_row(&ServiceInput {
        settings: service,
        overridden: !opts.service_overrides.is_empty(),
        frames: &service_frames,
        train: &opts.train,
        places,
        stride: opts.stride,
        seq_len: f,
        tolerance,
    })?;
    methods.push(service_method);

    // 7. The recognition-quality study.
    let study = if opts.study {
        let study_frames: Vec<Vec<Vec<f32>>> = data.iter().map(|d| d.study.clone()).collect();
        let study_data = StudyData {
            frames: &study_frames,
            places,
            stride: opts.stride,
            seq_len: f,
            train: s,
            tolerance,
        };
        let study_cfg = study_descriptors(&opts.descriptors);
        let base = FrameTransform::equal(&study_cfg);
        let m = base.kinds.len();
        let mut weightings: Vec<Weighting> = base
            .kinds
            .iter()
            .enumerate()
            .map(|(i, kind)| Weighting {
                name: format!("{kind} alone"),
                family: "descriptor".into(),
                weights: (0..m).map(|j| if i == j { 1.0 } else { 0.0 }).collect(),
            })
            .collect();
        weightings.push(Weighting {
            name: "concatenation".into(),
            family: "concat".into(),
            weights: vec![1.0 / m as f64; m],
        });
        let mut study_notes = Vec::new();
        // SRAL over the middle frame of each training scene: at most DEFAULT_SRAL_SAMPLES frames,
        // places taken evenly along the route.
        let per_condition = (DEFAULT_SRAL_SAMPLES / s).clamp(1, places);
        let step = places.div_ceil(per_condition);
        let chosen: Vec<usize> = (0..places).step_by(step.max(1)).collect();
        let middle = |c: usize, p: usize| study_frames[c][p * opts.stride + f / 2].as_slice();
        let by_condition: Vec<(&[f32], usize)> = (0..s)
            .flat_map(|c| chosen.iter().map(move |&p| (c, p)))
            .map(|(c, p)| (middle(c, p), c))
            .collect();
        let by_place: Vec<(&[f32], usize)> = (0..s)
            .flat_map(|c| chosen.iter().enumerate().map(move |(i, &p)| (c, p, i)))
            .map(|(c, p, i)| (middle(c, p), i))
            .collect();
        for (name, family, samples, classes) in [
            ("SRAL (Y = conditions)", "sral", &by_condition, s),
            ("SRAL (Y = places)", "sral_places", &by_place, chosen.len()),
        ] {
            match learn_modality_weights(&base, samples, classes, &SralParams::default()) {
                Ok(weights) => weightings.push(Weighting {
                    name: name.into(),
                    family: family.into(),
                    weights,
                }),
                Err(e) => study_notes.push(format!("{name}: no weights ({e})")),
            }
        }
        study_notes.push(format!(
            "SRAL: paper's objective scaling (lambda1 = lambda2 = 1, the reference code's 0.5 each), \
             middle frames of {} places x {s} conditions.",
            chosen.len()
        ));
        Some(
            run_study(
                &study_data,
                &base,
                &weightings,
                &opts.gammas,
                opts.lambda,
                STUDY_HUB_K,
            )
            .map(|mut report| {
                report.notes.extend(study_notes);
                report
            })?,
        )
    } else {
        None
    };

    let mut notes = rerank_notes;
    if s == 1 {
        notes.push(
            "Only one training condition: every place has s = 1 scene, so LORS keeps that scene at every gamma and \
             equals the single-condition baseline; it cannot reduce storage or help recall here."
                .into(),
        );
    }
    Ok(EvalReport {
        options: opts.clone(),
        dataset: DatasetSummary {
            root: dataset.root.clone(),
            available_conditions: dataset.condition_names(),
            frames_per_condition,
            frames: total_frames,
            places,
            frame_size,
            warnings,
        },
        descriptor: DescriptorSummary {
            prenormalise: opts.descriptors.prenormalise,
            kinds: opts
                .descriptors
                .kinds
                .iter()
                .map(|k| k.to_string())
                .collect(),
            frame_len,
            template_len: dim,
            describe_frame_latency: LatencyStats::from_micros(&describe_micros),
            extraction_total_s,
        },
        lors,
        methods,
        two_stage,
        study,
        service: Some(service_report),
        fomp,
        notes,
    })
}

/// Neighbours whose mean similarity is a template's (or query's) usual level in hub-corrected
/// scoring.
pub const STUDY_HUB_K: usize = 10;
