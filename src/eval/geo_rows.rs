//! `placerec eval --gps-noise-m σ,...`: the geo prior and filter on the "all templates" ranking,
//! with query positions drawn around the truth (Gaussian, σ metres in each of east and north,
//! seeded), and σ as the accuracy the "phone" reports.
//!
//! Place positions come from the dataset's `positions.json` (written by `placerec synth`: a fake
//! geodetic frame of the route); each place sits at its middle frame's position, accuracy 2 m.

use std::path::Path;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::metrics::{evaluate, LatencyStats, QueryOutcome, Tolerance};
use super::protocol::{EvalError, MethodResult};
use crate::recognize::geo::{
    apply_prior, CellIndex, GeoPoint, DEFAULT_CELL_M, DEFAULT_FILTER_K, DEFAULT_PRIOR_TEMPERATURE,
};
use crate::recognize::{PlaceScore, TemplateIndex};

/// Settings of the geo rows.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct GeoOptions {
    /// Query position noise levels (σ, metres); empty: no geo rows.
    pub noise_m: Vec<f64>,
}

/// Accuracy of a place's position (a robot's fix).
const PLACE_ACCURACY_M: f64 = 2.0;
const NOISE_SEED: u64 = 0x006e_6f69_7365;

#[derive(Deserialize)]
struct PositionsFile {
    positions: Vec<GeoPoint>,
}

/// Reads `positions.json` of a dataset root.
pub fn read_positions(root: &Path) -> Result<Vec<GeoPoint>, EvalError> {
    let path = root.join(super::synthetic::POSITIONS_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| {
        EvalError::Invalid(format!(
            "--gps-noise-m needs {} (written by placerec synth): {e}",
            path.display()
        ))
    })?;
    let file: PositionsFile = serde_json::from_str(&text)
        .map_err(|e| EvalError::Invalid(format!("{}: {e}", path.display())))?;
    Ok(file.positions)
}

/// What the geo rows need of the run.
pub struct GeoInput<'a> {
    pub options: &'a GeoOptions,
    pub positions: &'a [GeoPoint],
    pub index: &'a TemplateIndex,
    /// The query descriptors (sequence features) and the "all templates" ranking of each.
    pub queries: &'a [Vec<f32>],
    pub first_stage: &'a [Vec<PlaceScore>],
    pub baseline: &'a MethodResult,
    pub places: usize,
    pub stride: usize,
    pub seq_len: usize,
    pub tolerance: Tolerance,
}

fn gaussian(rng: &mut impl Rng) -> f64 {
    let (u, v): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

/// The geo rows (family "geo"): per σ, the prior and the filter; and notes.
pub fn geo_rows(input: &GeoInput<'_>) -> Result<(Vec<MethodResult>, Vec<String>), EvalError> {
    let position_of = |place: usize| -> Result<GeoPoint, EvalError> {
        let frame = place * input.stride + input.seq_len / 2;
        input
            .positions
            .get(frame)
            .map(|p| GeoPoint {
                accuracy_m: PLACE_ACCURACY_M,
                ..*p
            })
            .ok_or_else(|| EvalError::Invalid(format!("positions.json has no frame {frame}")))
    };
    let located: Vec<GeoPoint> = (0..input.places)
        .map(position_of)
        .collect::<Result<_, _>>()?;
    let cells = CellIndex::new(
        located.iter().enumerate().map(|(p, &at)| (p as u64, at)),
        DEFAULT_CELL_M,
    );
    let mut rows = Vec::new();
    let mut notes = vec![format!(
        "geo: query positions drawn around the truth (Gaussian, sigma per axis, seed {NOISE_SEED:#x}) and \
         reported with accuracy sigma; places at their middle frame's position, accuracy {PLACE_ACCURACY_M} m; \
         prior temperature {DEFAULT_PRIOR_TEMPERATURE}, filter radius {DEFAULT_FILTER_K} sigma. Latency: the \
         prior row times only the re-scoring of the all-templates ranking; the filter row times the scan of \
         the places it lets through (the all-templates row is the full scan)."
    )];
    for &sigma in &input.options.noise_m {
        if !(sigma.is_finite() && sigma > 0.0) {
            return Err(EvalError::Invalid(format!(
                "--gps-noise-m {sigma} must be > 0"
            )));
        }
        let mut rng = rand::rngs::StdRng::seed_from_u64(NOISE_SEED ^ sigma.to_bits());
        let fixes: Vec<GeoPoint> = located
            .iter()
            .map(|truth| {
                let (east, north) = (sigma * gaussian(&mut rng), sigma * gaussian(&mut rng));
                let distance = east.hypot(north);
                let bearing = east.atan2(north).to_degrees();
                GeoPoint {
                    accuracy_m: sigma,
                    ..truth.moved(distance, bearing)
                }
            })
            .collect();
        let mut prior_outcomes = Vec::new();
        let mut prior_micros = Vec::new();
        let mut filter_outcomes = Vec::new();
        let mut filter_micros = Vec::new();
        let mut filtered_places = 0usize;
        for (truth, fix) in fixes.iter().enumerate() {
            let started = Instant::now();
            let mut ranked = input.first_stage[truth].clone();
            apply_prior(
                &mut ranked,
                fix,
                |p| located.get(p as usize).copied(),
                DEFAULT_PRIOR_TEMPERATURE,
            );
            prior_micros.push(started.elapsed().as_secs_f64() * 1e6);
            prior_outcomes.push(QueryOutcome::of_ranking(truth, &ranked));

            let started = Instant::now();
            let among = cells.within(fix, DEFAULT_FILTER_K * fix.accuracy_m);
            let ranked = input
                .index
                .score_places_among(&input.queries[truth], &among, 5)?;
            filter_micros.push(started.elapsed().as_secs_f64() * 1e6);
            filtered_places += among.len();
            filter_outcomes.push(QueryOutcome::of_ranking(truth, &ranked));
        }
        let base = input.baseline;
        let row = |name: String, outcomes: &[QueryOutcome], micros: &[f64], measures: &str| {
            MethodResult {
                name,
                family: "geo".into(),
                latency: LatencyStats::from_micros(micros),
                latency_measures: measures.into(),
                metrics: evaluate(outcomes, input.tolerance),
                ..base.clone()
            }
        };
        rows.push(row(
            format!("{} + geo prior, GPS sigma {sigma} m", base.name),
            &prior_outcomes,
            &prior_micros,
            "the prior's re-scoring of the all-templates ranking only",
        ));
        rows.push(row(
            format!("{} + geo filter, GPS sigma {sigma} m", base.name),
            &filter_outcomes,
            &filter_micros,
            "cell lookup and the exact scan of the places the filter lets through, one query at a time",
        ));
        notes.push(format!(
            "geo: at sigma {sigma} m the filter let {:.1} places through per query on average (of {}).",
            filtered_places as f64 / input.places.max(1) as f64,
            input.places
        ));
    }
    Ok((rows, notes))
}
