//! `placerec eval --fomp`: FOMP rows on a panorama dataset (`placerec synth --panorama --depth`),
//! family `"fomp"` in results.json.
//!
//! Every place's training panoramas are the templates; each is described view by view
//! ([`crate::features::panorama`]) from the frame and, where a modality reads it, the aligned
//! depth PNG in the condition folder's `depth/`. Before the weights are learned, the training
//! panoramas of a place are turned onto its first condition's panorama by the best circular
//! shift under uniform weights (the paper's R), and stored that way, so one view weight vector
//! speaks for every template. The weights are learned by [`crate::solve::solve_fomp`] on up to
//! `fit_places` places (evenly spread), one class per place.
//!
//! The rows (all single-frame queries, one query at a time):
//! - FOMP: a rotation-invariant first stage ([`rotation_invariant`]) shortlists places, then
//!   Eq. 5 with the rotation search re-ranks them; the same with uniform weights; and learned on
//!   the intensity or the depth modalities only;
//! - FOMP without the rotation search (exhaustive, shift 0);
//! - a front camera: the intensity modalities of the two views within 30 degrees of the
//!   direction of travel, no rotation (what a traditional forward camera sees);
//! - all views concatenated, uniform weights, no rotation;
//! - a phone frame: a 60-degree perspective frame cut from the query panorama at a pseudo-random
//!   yaw, warped onto the cylinder and matched against every sector of every template
//!   ([`match_sector`]), exhaustive.
//!
//! Heading error is measured on the correct top-1 answers against the dataset's `headings.json`
//! (the query's yaw minus the matched place's first training panorama's yaw).

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use indicatif::ProgressBar;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::dataset::ConditionFolder;
use super::metrics::{evaluate, LatencyStats, QueryOutcome, Tolerance};
use super::protocol::{EvalError, MethodResult};
use super::synthetic_panorama::{read_headings, DEPTH_DIR};
use crate::features::panorama::{
    describe_panorama, describe_panorama_band, describe_sector, perspective_from_panorama,
    perspective_to_cylinder, PanoramaConfig, Sensor, ViewDescriptor, ViewModality,
};
use crate::features::{decode_image, DecodeLimits, Frame};
use crate::recognize::fomp::{
    concatenated, learn_weights, match_panorama, match_sector, BlockPrecision, FompWeights,
    PanoramaMap, ShiftSearch,
};
use crate::recognize::kernels::dot;
use crate::solve::FompParams;

/// What the weight fit's indicator Y names.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum FitTargets {
    /// One class per place: views and modalities that tell places apart (the default).
    #[default]
    Places,
    /// One class per training condition (the paper's "scenario" indicator, as in SRAL).
    Conditions,
}

/// Settings of the FOMP rows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FompOptions {
    /// Add the FOMP rows.
    pub enabled: bool,
    /// Views, modalities and per-view descriptors.
    pub panorama: PanoramaConfig,
    /// The solver's lambdas (the paper's 0.1 and 0.05 by default); the eval stops Algorithm 1
    /// at a relative decrease of 1e-6 or 100 steps, where the view weights have settled to
    /// three digits (the solver's own default tolerance, 1e-8, is for its optimality tests).
    pub params: FompParams,
    /// Places whose training panoramas the weights are learned from.
    pub fit_places: usize,
    /// The classes of the fit's indicator Y.
    pub targets: FitTargets,
    /// Places the rotation-invariant first stage passes to Eq. 5.
    pub shortlist: usize,
    /// Horizontal field of view of the phone queries, degrees.
    pub phone_fov: f32,
    /// Phone frame size.
    pub phone_size: (u32, u32),
}

impl Default for FompOptions {
    fn default() -> Self {
        FompOptions {
            enabled: false,
            panorama: PanoramaConfig::default(),
            params: FompParams {
                max_iter: 100,
                tol: 1e-6,
                ..FompParams::default()
            },
            fit_places: 100,
            targets: FitTargets::Places,
            shortlist: 20,
            phone_fov: 60.0,
            phone_size: (320, 240),
        }
    }
}

/// What the FOMP rows learned and measured beyond the common row fields.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FompReport {
    pub modalities: Vec<String>,
    pub views: usize,
    pub view_degrees: f32,
    /// w_A and w_M learned on all modalities, normalised to sum 1.
    pub view_weights: Vec<f32>,
    pub modality_weights: Vec<f32>,
    pub fit: FompFit,
    pub rows: Vec<FompRowDetail>,
    pub notes: Vec<String>,
}

/// The weight fit.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FompFit {
    pub places: usize,
    /// What Y named: "places" or "conditions".
    #[serde(default)]
    pub targets: FitTargets,
    pub samples: usize,
    pub features: usize,
    pub iterations: usize,
    pub converged: bool,
    pub objective_first: f64,
    pub objective_last: f64,
    pub seconds: f64,
}

/// Heading error of one row, over its correct top-1 answers.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FompRowDetail {
    pub name: String,
    pub rotation_search: bool,
    pub heading_error_median_deg: Option<f32>,
    pub heading_error_p95_deg: Option<f32>,
    pub headings_measured: usize,
}

/// What the FOMP rows need of the run.
pub struct FompInput<'a> {
    pub options: &'a FompOptions,
    /// The training condition folders, then the query folder last.
    pub folders: &'a [&'a ConditionFolder],
    pub places: usize,
    pub stride: usize,
    pub tolerance: Tolerance,
    pub bar: &'a ProgressBar,
}

struct Loaded {
    image: Frame,
    depth: Option<Frame>,
}

fn load(folder: &ConditionFolder, index: usize, depth: bool) -> Result<Loaded, EvalError> {
    let limits = DecodeLimits::default();
    let path = folder.files.get(index).ok_or_else(|| {
        EvalError::Invalid(format!("frame {index} of {} is missing", folder.name))
    })?;
    let read = |path: &Path| -> Result<Frame, EvalError> {
        let bytes = std::fs::read(path)
            .map_err(|e| EvalError::Invalid(format!("cannot read {}: {e}", path.display())))?;
        decode_image(&bytes, &limits)
            .map_err(|e| EvalError::Invalid(format!("cannot decode {}: {e}", path.display())))
    };
    let image = read(path)?;
    let depth = if depth {
        let name = path.file_name().unwrap_or_default();
        let depth_path = path
            .parent()
            .map(|p| p.join(DEPTH_DIR).join(name))
            .unwrap_or_default();
        if !depth_path.is_file() {
            return Err(EvalError::Invalid(format!(
                "--fomp: {} has no depth frame {} (a depth modality is selected; \
                 `placerec synth --panorama --depth` writes them, or pass \
                 --fomp-modalities with intensity modalities only)",
                folder.name,
                depth_path.display()
            )));
        }
        Some(read(&depth_path)?)
    } else {
        None
    };
    Ok(Loaded { image, depth })
}

fn yaws(folder: &ConditionFolder) -> BTreeMap<String, f32> {
    let Some(dir) = folder.files.first().and_then(|f| f.parent()) else {
        return BTreeMap::new();
    };
    match read_headings(dir) {
        Ok(h) => h
            .frames
            .into_iter()
            .map(|(name, pose)| (name, pose.yaw_deg))
            .collect(),
        Err(_) => BTreeMap::new(),
    }
}

fn wrap(d: f32) -> f32 {
    let r = d.rem_euclid(360.0);
    if r > 180.0 {
        r - 360.0
    } else {
        r
    }
}

/// A deterministic yaw in [-180, 180) for the phone query of `place`.
fn phone_yaw(place: usize) -> f32 {
    let mut z = (place as u64).wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^= z >> 31;
    (z >> 40) as f32 / (1u64 << 24) as f32 * 360.0 - 180.0
}

/// Everything described once.
struct Described {
    /// templates[place][condition], turned onto the place's first condition.
    templates: Vec<Vec<ViewDescriptor>>,
    /// The yaw of each place's first training panorama (the templates' frame).
    template_yaw: Vec<Option<f32>>,
    queries: Vec<ViewDescriptor>,
    query_yaw: Vec<Option<f32>>,
    /// Phone sectors and the templates' band descriptors (turned like the templates).
    phones: Vec<ViewDescriptor>,
    phone_yaw: Vec<Option<f32>>,
    band_templates: Vec<Vec<ViewDescriptor>>,
}

fn describe_all(input: &FompInput) -> Result<Described, EvalError> {
    let opts = input.options;
    let cfg = &opts.panorama;
    let with_depth = cfg.needs_depth();
    let s = input.folders.len() - 1;
    let invalid = |e: crate::features::panorama::PanoramaError| EvalError::Invalid(e.to_string());
    let yaw_tables: Vec<BTreeMap<String, f32>> =
        input.folders.iter().map(|folder| yaws(folder)).collect();
    let yaw_of = |c: usize, index: usize| -> Option<f32> {
        let name = input.folders[c].files.get(index)?.file_name()?.to_str()?;
        yaw_tables[c].get(name).copied()
    };
    let view_columns = |image: &Frame| image.width / cfg.views as u32;
    // Per (place, condition): full descriptor, band descriptor (if the phone row runs), and
    // for the query condition the phone sector.
    type Item = (
        ViewDescriptor,
        Option<ViewDescriptor>,
        Option<ViewDescriptor>,
    );
    let band = {
        // Every phone frame has the same size and FOV: warp a blank one for the band height.
        let blank = Frame::zeros(opts.phone_size.0, opts.phone_size.1, 3);
        perspective_to_cylinder(&blank, None, opts.phone_fov, cfg.views, 8)
            .map_err(invalid)?
            .band_degrees
    };
    let items: Vec<Vec<Item>> = (0..input.places)
        .into_par_iter()
        .map(|place| {
            let index = place * input.stride;
            (0..=s)
                .map(|c| {
                    let loaded = load(input.folders[c], index, with_depth)?;
                    let full = describe_panorama(&loaded.image, loaded.depth.as_ref(), cfg)
                        .map_err(invalid)?;
                    let item = if c < s {
                        let banded =
                            describe_panorama_band(&loaded.image, loaded.depth.as_ref(), band, cfg)
                                .map_err(invalid)?;
                        (full, Some(banded), None)
                    } else {
                        let yaw = phone_yaw(place);
                        let phone = perspective_from_panorama(
                            &loaded.image,
                            yaw,
                            opts.phone_fov,
                            opts.phone_size.0,
                            opts.phone_size.1,
                        )
                        .map_err(invalid)?;
                        let phone_depth = match &loaded.depth {
                            Some(d) => Some(
                                perspective_from_panorama(
                                    d,
                                    yaw,
                                    opts.phone_fov,
                                    opts.phone_size.0,
                                    opts.phone_size.1,
                                )
                                .map_err(invalid)?,
                            ),
                            None => None,
                        };
                        let sector = perspective_to_cylinder(
                            &phone,
                            phone_depth.as_ref(),
                            opts.phone_fov,
                            cfg.views,
                            view_columns(&loaded.image),
                        )
                        .map_err(invalid)?;
                        (
                            full,
                            None,
                            Some(describe_sector(&sector, cfg).map_err(invalid)?),
                        )
                    };
                    input.bar.inc(1);
                    Ok(item)
                })
                .collect::<Result<Vec<_>, EvalError>>()
        })
        .collect::<Result<_, _>>()?;

    let uniform = FompWeights::uniform(cfg.views, cfg.modalities.len());
    let mut described = Described {
        templates: Vec::with_capacity(input.places),
        template_yaw: Vec::with_capacity(input.places),
        queries: Vec::with_capacity(input.places),
        query_yaw: Vec::with_capacity(input.places),
        phones: Vec::with_capacity(input.places),
        phone_yaw: Vec::with_capacity(input.places),
        band_templates: Vec::with_capacity(input.places),
    };
    for (place, row) in items.into_iter().enumerate() {
        let index = place * input.stride;
        let mut templates = Vec::with_capacity(s);
        let mut bands = Vec::with_capacity(s);
        let mut query = None;
        for (c, (full, banded, phone)) in row.into_iter().enumerate() {
            if c == s {
                query = Some(full);
                described.phones.extend(phone);
                continue;
            }
            // R: turn every training panorama onto the place's first one.
            let shift = match templates.first() {
                Some(reference) => {
                    match_panorama(reference, &full, &uniform, ShiftSearch::All)
                        .map_err(|e| EvalError::Invalid(e.to_string()))?
                        .shift
                }
                None => 0,
            };
            templates.push(full.rotated(shift));
            bands.extend(banded.map(|b| b.rotated(shift)));
        }
        described.templates.push(templates);
        described.band_templates.push(bands);
        described.template_yaw.push(yaw_of(0, index));
        described.queries.extend(query);
        described.query_yaw.push(yaw_of(s, index));
        described
            .phone_yaw
            .push(yaw_of(s, index).map(|y| wrap(y + phone_yaw(place))));
    }
    Ok(described)
}

/// Learns w_A and w_M from the templates of up to `fit_places` places, on modalities `keep`.
fn fit_weights(
    templates: &[Vec<ViewDescriptor>],
    keep: &[usize],
    options: &FompOptions,
) -> Result<(FompWeights, FompFit), EvalError> {
    let started = Instant::now();
    let places = templates.len();
    let take = options.fit_places.clamp(1, places.max(1));
    let chosen: Vec<usize> = (0..take).map(|k| k * places / take).collect();
    let mut columns: Vec<ViewDescriptor> = Vec::new();
    let mut labels = Vec::new();
    for (class, &place) in chosen.iter().enumerate() {
        // templates[place][c] is training condition c.
        for (condition, t) in templates[place].iter().enumerate() {
            columns.push(t.select_modalities(keep));
            labels.push(match options.targets {
                FitTargets::Places => class,
                FitTargets::Conditions => condition,
            });
        }
    }
    let classes = match options.targets {
        FitTargets::Places => chosen.len(),
        FitTargets::Conditions => templates.iter().map(Vec::len).max().unwrap_or(0),
    };
    let refs: Vec<&ViewDescriptor> = columns.iter().collect();
    let learned = learn_weights(&refs, &labels, classes, &options.params)
        .map_err(|e| EvalError::Invalid(e.to_string()))?;
    let fit = FompFit {
        places: chosen.len(),
        targets: options.targets,
        samples: learned.samples,
        features: columns.first().map_or(0, ViewDescriptor::len),
        iterations: learned.iterations,
        converged: learned.converged,
        objective_first: learned.objective_first,
        objective_last: learned.objective_last,
        seconds: started.elapsed().as_secs_f64(),
    };
    Ok((learned.weights, fit))
}

/// One query's outcome, its wall time and (for a correct top-1 answer) its heading error.
struct Answered {
    outcome: QueryOutcome,
    micros: f64,
    heading: Option<f32>,
}

/// What every row of one run shares.
struct RowContext {
    tolerance: Tolerance,
    templates: usize,
}

fn summarise(
    name: &str,
    family_note: &str,
    answered: Vec<Answered>,
    ctx: &RowContext,
    bytes: usize,
    train_s: f64,
    rotation_search: bool,
) -> (MethodResult, FompRowDetail) {
    let outcomes: Vec<QueryOutcome> = answered.iter().map(|a| a.outcome.clone()).collect();
    let micros: Vec<f64> = answered.iter().map(|a| a.micros).collect();
    let mut errors: Vec<f32> = answered.iter().filter_map(|a| a.heading).collect();
    errors.sort_by(f32::total_cmp);
    let pick = |q: f64| -> Option<f32> {
        if errors.is_empty() {
            return None;
        }
        let rank = ((q * errors.len() as f64).ceil() as usize).clamp(1, errors.len());
        Some(errors[rank - 1])
    };
    let metrics = evaluate(&outcomes, ctx.tolerance);
    let templates = ctx.templates;
    let places = outcomes.len().max(1);
    (
        MethodResult {
            name: name.to_string(),
            family: "fomp".into(),
            gamma: None,
            reference: None,
            templates_kept: templates,
            templates_total: templates,
            kept_percent: 100.0,
            bytes,
            train_total_s: train_s,
            train_per_place_ms: train_s * 1000.0 / places as f64,
            latency: LatencyStats::from_micros(&micros),
            latency_measures: family_note.to_string(),
            metrics,
        },
        FompRowDetail {
            name: name.to_string(),
            rotation_search,
            heading_error_median_deg: if rotation_search { pick(0.5) } else { None },
            heading_error_p95_deg: if rotation_search { pick(0.95) } else { None },
            headings_measured: if rotation_search { errors.len() } else { 0 },
        },
    )
}

fn ranked(mut scores: Vec<(usize, f32)>, keep: usize) -> Vec<(usize, f32)> {
    scores.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    scores.truncate(keep);
    scores
}

/// The rows. Returns them with the report of the weights and the heading errors.
pub fn fomp_rows(input: &FompInput) -> Result<(Vec<MethodResult>, FompReport), EvalError> {
    let opts = input.options;
    let cfg = &opts.panorama;
    cfg.validate()
        .map_err(|e| EvalError::Invalid(format!("--fomp: {e}")))?;
    if input.folders.len() < 2 {
        return Err(EvalError::Invalid(
            "--fomp needs a training and a query condition".into(),
        ));
    }
    let d = describe_all(input)?;
    let tolerance = input.tolerance;
    let places = input.places;
    let m = cfg.modalities.len();
    let a = cfg.views;
    let all: Vec<usize> = (0..m).collect();
    let by_sensor = |sensor: Sensor| -> Vec<usize> {
        (0..m)
            .filter(|&j| cfg.modalities[j].sensor == sensor)
            .collect()
    };
    let template_count: usize = d.templates.iter().map(|t| t.len()).sum();
    let bytes_of = |keep: &[usize]| -> usize {
        d.templates
            .first()
            .and_then(|t| t.first())
            .map(|t| t.select_modalities(keep).len() * 4 * template_count)
            .unwrap_or(0)
    };
    let heading_error = |truth: usize, matched: usize, estimate: f32, query_yaw: Option<f32>| {
        if !tolerance.is_correct(truth, matched) {
            return None;
        }
        let want = wrap(query_yaw? - d.template_yaw[matched]?);
        Some(wrap(estimate - want).abs())
    };
    let mut notes = Vec::new();
    // (row, its heading details), in the order they are reported.
    let mut out = Vec::new();

    let (weights, fit) = fit_weights(&d.templates, &all, opts)?;
    let fit_seconds = fit.seconds;
    let ctx = RowContext {
        tolerance,
        templates: template_count,
    };

    // Two-stage FOMP with the rotation search, on modalities `keep` with `weights`.
    // Returns the answers and the map's bytes.
    let two_stage = |keep: &[usize],
                     weights: &FompWeights,
                     precision: BlockPrecision|
     -> Result<(Vec<Answered>, usize), EvalError> {
        let invalid = |e: crate::recognize::fomp::FompMatchError| EvalError::Invalid(e.to_string());
        let map = PanoramaMap::with_precision(
            weights.clone(),
            d.templates
                .iter()
                .map(|ts| ts.iter().map(|t| t.select_modalities(keep)).collect())
                .collect(),
            precision,
        )
        .map_err(invalid)?;
        let mut answered = Vec::with_capacity(places);
        for (truth, q) in d.queries.iter().enumerate() {
            let q = q.select_modalities(keep);
            let started = Instant::now();
            let matches = map.rank(&q, opts.shortlist, 10).map_err(invalid)?;
            let micros = started.elapsed().as_secs_f64() * 1e6;
            let heading = matches.first().and_then(|m| {
                heading_error(truth, m.place, m.matched.heading_deg, d.query_yaw[truth])
            });
            let ranked = matches.iter().map(|m| (m.place, m.matched.score)).collect();
            answered.push(Answered {
                outcome: QueryOutcome { truth, ranked },
                micros,
                heading,
            });
            input.bar.inc(1);
        }
        Ok((answered, map.bytes()))
    };

    // Exhaustive single-vector rows (no rotation): the cosine of `embed`ded panoramas.
    let exhaustive = |embed: &dyn Fn(&ViewDescriptor) -> Vec<f32>| -> Vec<Answered> {
        let templates: Vec<Vec<Vec<f32>>> = d
            .templates
            .iter()
            .map(|ts| ts.iter().map(embed).collect())
            .collect();
        d.queries
            .iter()
            .enumerate()
            .map(|(truth, q)| {
                let started = Instant::now();
                let v = embed(q);
                let scores = templates
                    .iter()
                    .enumerate()
                    .map(|(p, ts)| {
                        let best = ts
                            .iter()
                            .map(|t| dot(t, &v))
                            .fold(f32::NEG_INFINITY, f32::max);
                        (p, best)
                    })
                    .collect();
                let ranked = ranked(scores, 10);
                input.bar.inc(1);
                Answered {
                    outcome: QueryOutcome { truth, ranked },
                    micros: started.elapsed().as_secs_f64() * 1e6,
                    heading: None,
                }
            })
            .collect()
    };

    let stage_note = format!(
        "rotation-invariant first stage over every template, Eq. 5 with the rotation search on {} places",
        opts.shortlist
    );
    let learned = two_stage(&all, &weights, BlockPrecision::F32)?;
    out.push(summarise(
        "FOMP (learned weights, rotation search)",
        &stage_note,
        learned.0,
        &ctx,
        learned.1,
        fit_seconds,
        true,
    ));

    let quantised = two_stage(&all, &weights, BlockPrecision::Int8)?;
    out.push(summarise(
        "FOMP int8 view blocks (learned, rotation search)",
        &stage_note,
        quantised.0,
        &ctx,
        quantised.1,
        fit_seconds,
        true,
    ));

    let uniform = FompWeights::uniform(a, m);
    let uniform_answers = two_stage(&all, &uniform, BlockPrecision::F32)?;
    out.push(summarise(
        "FOMP uniform weights (rotation search)",
        &stage_note,
        uniform_answers.0,
        &ctx,
        uniform_answers.1,
        0.0,
        true,
    ));

    let learned = weights.clone();
    out.push(summarise(
        "FOMP without rotation search",
        "Eq. 5 at shift 0 against every template (one weighted cosine each)",
        exhaustive(&|t: &ViewDescriptor| concatenated(t, &learned)),
        &ctx,
        bytes_of(&all),
        fit_seconds,
        false,
    ));

    let intensity = by_sensor(Sensor::Intensity);
    if !intensity.is_empty() {
        // The views whose centres lie within 30 degrees of the direction of travel.
        let view_deg = cfg.view_degrees();
        let front: Vec<usize> = (0..a)
            .filter(|&i| ((i as f32 + 0.5) * view_deg - 180.0).abs() < 30.0)
            .collect();
        let front_weights = FompWeights::only_views(a, intensity.len(), &front);
        let keep = intensity.clone();
        out.push(summarise(
            &format!(
                "front camera ({} views, {:.0} degrees, intensity, no rotation)",
                front.len(),
                front.len() as f32 * view_deg
            ),
            "one cosine per template",
            exhaustive(&|t: &ViewDescriptor| {
                concatenated(&t.select_modalities(&keep), &front_weights)
            }),
            &ctx,
            bytes_of(&intensity) * front.len() / a.max(1),
            0.0,
            false,
        ));
    }

    out.push(summarise(
        "all views concatenated (uniform, no rotation)",
        "one cosine per template",
        exhaustive(&|t: &ViewDescriptor| concatenated(t, &uniform)),
        &ctx,
        bytes_of(&all),
        0.0,
        false,
    ));

    for (sensor, label) in [(Sensor::Intensity, "intensity"), (Sensor::Depth, "depth")] {
        let keep = by_sensor(sensor);
        if keep.is_empty() || keep.len() == m {
            continue;
        }
        let (w, fit) = fit_weights(&d.templates, &keep, opts)?;
        let (answers, bytes) = two_stage(&keep, &w, BlockPrecision::F32)?;
        out.push(summarise(
            &format!("FOMP {label} only (learned, rotation search)"),
            &stage_note,
            answers,
            &ctx,
            bytes,
            fit.seconds,
            true,
        ));
    }

    // Phone frames against every sector of every template.
    let mut answered = Vec::with_capacity(places);
    for (truth, q) in d.phones.iter().enumerate() {
        let started = Instant::now();
        let mut scores = Vec::with_capacity(places);
        let mut headings = Vec::with_capacity(places);
        for ts in &d.band_templates {
            let mut best = (f32::NEG_INFINITY, 0.0);
            for t in ts {
                let m =
                    match_sector(t, q, &weights).map_err(|e| EvalError::Invalid(e.to_string()))?;
                if m.score > best.0 {
                    best = (m.score, m.heading_deg);
                }
            }
            scores.push((scores.len(), best.0));
            headings.push(best.1);
        }
        let ranked = ranked(scores, 10);
        let micros = started.elapsed().as_secs_f64() * 1e6;
        let heading = ranked
            .first()
            .and_then(|&(p, _)| heading_error(truth, p, headings[p], d.phone_yaw[truth]));
        answered.push(Answered {
            outcome: QueryOutcome { truth, ranked },
            micros,
            heading,
        });
        input.bar.inc(1);
    }
    out.push(summarise(
        &format!(
            "phone frame ({:.0} degrees) against panoramas (learned, sector search)",
            opts.phone_fov
        ),
        "every sector of every template's horizon band",
        answered,
        &ctx,
        bytes_of(&all),
        fit_seconds,
        true,
    ));

    if d.query_yaw.iter().all(Option::is_none) {
        notes
            .push("The query folder has no headings.json: heading errors are not measured.".into());
    }
    let (rows, details): (Vec<MethodResult>, Vec<FompRowDetail>) = out.into_iter().unzip();
    let report = FompReport {
        modalities: cfg.modalities.iter().map(ViewModality::to_string).collect(),
        views: a,
        view_degrees: cfg.view_degrees(),
        view_weights: weights.views.clone(),
        modality_weights: weights.modalities.clone(),
        fit,
        rows: details,
        notes,
    };
    Ok((rows, report))
}

/// Progress steps of [`fomp_rows`] (descriptions plus queries of every row).
pub fn fomp_steps(places: usize, conditions: usize, options: &FompOptions) -> usize {
    let sensors = [Sensor::Intensity, Sensor::Depth]
        .iter()
        .filter(|s| {
            let n = options
                .panorama
                .modalities
                .iter()
                .filter(|m| m.sensor == **s)
                .count();
            n > 0 && n < options.panorama.modalities.len()
        })
        .count();
    places * (conditions + 7 + sensors)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::dataset::FolderDataset;
    use crate::eval::synthetic::condition_by_name;
    use crate::eval::synthetic_panorama::{write_panorama_dataset, Direction};

    const PLACES: usize = 12;

    fn dataset() -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        let conditions: Vec<_> = ["summer", "winter", "autumn"]
            .iter()
            .map(|n| condition_by_name(n).unwrap())
            .collect();
        let cfg = crate::eval::synthetic_panorama::PanoramaConfig {
            width: 288,
            height: 72,
            seed: 3,
            ..Default::default()
        };
        write_panorama_dataset(
            dir.path(),
            PLACES as u64,
            &conditions,
            &cfg,
            &Direction::BOTH,
            true,
            &|| {},
        )
        .unwrap();
        dir
    }

    fn run(root: &Path, query: &str) -> (Vec<MethodResult>, FompReport) {
        let ds = FolderDataset::open(root).unwrap();
        let folders: Vec<&ConditionFolder> = ["summer", "winter", query]
            .iter()
            .map(|n| ds.condition(n).unwrap())
            .collect();
        let options = FompOptions {
            enabled: true,
            fit_places: PLACES,
            shortlist: 4,
            params: FompParams {
                max_iter: 30,
                ..FompOptions::default().params
            },
            phone_size: (160, 120),
            ..FompOptions::default()
        };
        fomp_rows(&FompInput {
            options: &options,
            folders: &folders,
            places: PLACES,
            stride: 1,
            tolerance: Tolerance {
                frames: 0,
                stride: 1,
            },
            bar: &ProgressBar::hidden(),
        })
        .unwrap()
    }

    fn row<'a>(rows: &'a [MethodResult], prefix: &str) -> &'a MethodResult {
        rows.iter()
            .find(|r| r.name.starts_with(prefix))
            .unwrap_or_else(|| panic!("no row {prefix}"))
    }

    #[test]
    fn a_depth_modality_without_depth_frames_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let conditions: Vec<_> = ["summer", "winter"]
            .iter()
            .map(|n| condition_by_name(n).unwrap())
            .collect();
        let cfg = crate::eval::synthetic_panorama::PanoramaConfig {
            width: 144,
            height: 36,
            ..Default::default()
        };
        write_panorama_dataset(
            dir.path(),
            2,
            &conditions,
            &cfg,
            &[Direction::Forward],
            false,
            &|| {},
        )
        .unwrap();
        let ds = FolderDataset::open(dir.path()).unwrap();
        let folders: Vec<&ConditionFolder> = ["summer", "winter"]
            .iter()
            .map(|n| ds.condition(n).unwrap())
            .collect();
        let with_depth = FompOptions::default();
        let bar = ProgressBar::hidden();
        let input = FompInput {
            options: &with_depth,
            folders: &folders,
            places: 2,
            stride: 1,
            tolerance: Tolerance {
                frames: 0,
                stride: 1,
            },
            bar: &bar,
        };
        match fomp_rows(&input) {
            Err(EvalError::Invalid(message)) => {
                assert!(message.contains("has no depth frame"), "{message}")
            }
            other => panic!("{:?}", other.map(|r| r.1.modalities)),
        }
    }

    #[test]
    fn the_rotation_search_recognises_places_driven_the_other_way_and_a_front_camera_does_not() {
        let dir = dataset();
        let (rows, report) = run(dir.path(), "autumn-reverse");
        assert!(rows.iter().all(|r| r.family == "fomp"));
        let fomp = row(&rows, "FOMP (learned");
        let front = row(&rows, "front camera");
        let fixed = row(&rows, "FOMP without rotation");
        let int8 = row(&rows, "FOMP int8");
        assert!(
            (int8.metrics.recall_at_1 - fomp.metrics.recall_at_1).abs() <= 1.0 / PLACES as f64,
            "int8 {} vs f32 {}",
            int8.metrics.recall_at_1,
            fomp.metrics.recall_at_1
        );
        assert!(
            int8.bytes * 3 < fomp.bytes,
            "{} vs {}",
            int8.bytes,
            fomp.bytes
        );
        assert!(
            fomp.metrics.recall_at_1 >= 0.75,
            "FOMP R@1 {}",
            fomp.metrics.recall_at_1
        );
        assert!(
            front.metrics.recall_at_1 <= 0.4 && fixed.metrics.recall_at_1 <= 0.4,
            "front {} fixed {}",
            front.metrics.recall_at_1,
            fixed.metrics.recall_at_1
        );
        let detail = report.rows.iter().find(|d| d.name == fomp.name).unwrap();
        let median = detail.heading_error_median_deg.unwrap();
        assert!(median <= 20.0, "heading error median {median}");
        assert_eq!(report.view_weights.len(), 18);
        assert!((report.view_weights.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    }
}
