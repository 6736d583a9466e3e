//! A geo prior on the ranking: a phone's rough position (GPS, ±5–50 m) narrows where it can be.
//!
//! - `prior`: the appearance score is read as a log-likelihood at a temperature `T` (a cosine
//!   lead of `T` is worth a factor e), and the position as a likelihood of the distance `d`
//!   between the query and the place, with `sigma² = accuracy_q² + accuracy_p²`: flat out to
//!   [`PRIOR_FREE_SIGMAS`] sigma, Gaussian beyond. Their product ranks by
//!   `score - T * min((max(0, d / sigma - 2))² / 2, CAP)`. The flat core is there because a fix
//!   cannot order the places inside its own error region (GPS errors are correlated over
//!   seconds, multipath shifts them by tens of metres), so among those the appearance decides;
//!   a plain Gaussian let the fix's noise pull the answer to whatever neighbour lay nearest the
//!   noisy point (measured in docs/eval). The cap keeps a place far away (a wrong fix, a tunnel)
//!   rankable rather than gone; a place without a location is not penalised.
//! - `filter`: only places within `k * accuracy_q` (plus the place's own accuracy) are scored at
//!   all. A [`CellIndex`] of places by grid cell finds them without measuring every place, so the
//!   scan itself shrinks.
//!
//! Distances are great-circle (haversine) on a sphere of the mean Earth radius: at the ranges
//! that matter here the error is far below GPS noise.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use super::policy::PlaceScore;

/// Mean Earth radius, metres.
pub const EARTH_RADIUS_M: f64 = 6_371_008.8;
/// Largest accepted accuracy radius: beyond it a fix says nothing useful about a place.
pub const MAX_ACCURACY_M: f64 = 100_000.0;
/// The prior's largest penalty, in units of the temperature (a place 5 sigma away or more).
pub const PRIOR_CAP: f64 = 12.5;

/// A position with its accuracy (1 sigma, metres).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GeoPoint {
    /// Latitude, degrees in [-90, 90].
    pub lat: f64,
    /// Longitude, degrees in [-180, 180].
    pub lon: f64,
    /// Accuracy, metres (1 sigma) in (0, 100000]; default 20.
    #[serde(default = "default_accuracy_m")]
    pub accuracy_m: f64,
}

pub const DEFAULT_ACCURACY_M: f64 = 20.0;

fn default_accuracy_m() -> f64 {
    DEFAULT_ACCURACY_M
}

impl GeoPoint {
    /// Checks the ranges (NaN and infinities fail them).
    pub fn check(&self) -> Result<(), String> {
        if !(self.lat.is_finite() && (-90.0..=90.0).contains(&self.lat)) {
            return Err(format!("lat {} must be a number in [-90, 90]", self.lat));
        }
        if !(self.lon.is_finite() && (-180.0..=180.0).contains(&self.lon)) {
            return Err(format!("lon {} must be a number in [-180, 180]", self.lon));
        }
        if !(self.accuracy_m.is_finite()
            && self.accuracy_m > 0.0
            && self.accuracy_m <= MAX_ACCURACY_M)
        {
            return Err(format!(
                "accuracy_m {} must be a number in (0, {MAX_ACCURACY_M}]",
                self.accuracy_m
            ));
        }
        Ok(())
    }

    /// Great-circle distance to `other`, metres.
    pub fn distance_m(&self, other: &GeoPoint) -> f64 {
        let (p1, p2) = (self.lat.to_radians(), other.lat.to_radians());
        let dp = p2 - p1;
        let dl = (other.lon - self.lon).to_radians();
        let a = (dp / 2.0).sin().powi(2) + p1.cos() * p2.cos() * (dl / 2.0).sin().powi(2);
        2.0 * EARTH_RADIUS_M * a.sqrt().min(1.0).asin()
    }

    /// The point `metres` away along `bearing_deg` (clockwise from north).
    pub fn moved(&self, metres: f64, bearing_deg: f64) -> GeoPoint {
        let delta = metres / EARTH_RADIUS_M;
        let theta = bearing_deg.to_radians();
        let p1 = self.lat.to_radians();
        let l1 = self.lon.to_radians();
        let p2 = (p1.sin() * delta.cos() + p1.cos() * delta.sin() * theta.cos()).asin();
        let l2 =
            l1 + (theta.sin() * delta.sin() * p1.cos()).atan2(delta.cos() - p1.sin() * p2.sin());
        GeoPoint {
            lat: p2.to_degrees(),
            lon: ((l2.to_degrees() + 540.0) % 360.0) - 180.0,
            accuracy_m: self.accuracy_m,
        }
    }
}

/// What the position does to a query.
#[derive(
    Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash, Default, utoipa::ToSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum GeoMode {
    /// Positions are ignored (default).
    #[default]
    Off,
    /// Distant places are down-weighted.
    Prior,
    /// Only places within the radius are scored.
    Filter,
}

impl GeoMode {
    pub fn as_str(self) -> &'static str {
        match self {
            GeoMode::Off => "off",
            GeoMode::Prior => "prior",
            GeoMode::Filter => "filter",
        }
    }
}

/// How the prior and the filter weigh a position.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct GeoParams {
    /// `off` (default), `prior` or `filter`.
    pub mode: GeoMode,
    /// The filter's radius in query accuracies, in (0, 100] (default 3): places further than
    /// `filter_k * accuracy_m` (plus their own accuracy) are not scanned.
    pub filter_k: f64,
    /// The prior's temperature T on the ranking score, in (0, 1] (default 0.02): a place d metres
    /// away loses `T * min(max(0, d / sigma - 2)² / 2, 12.5)`, sigma² the sum of both accuracies
    /// squared.
    pub prior_temperature: f64,
}

pub const DEFAULT_FILTER_K: f64 = 3.0;
pub const DEFAULT_PRIOR_TEMPERATURE: f64 = 0.02;

impl Default for GeoParams {
    fn default() -> Self {
        GeoParams {
            mode: GeoMode::Off,
            filter_k: DEFAULT_FILTER_K,
            prior_temperature: DEFAULT_PRIOR_TEMPERATURE,
        }
    }
}

impl GeoParams {
    pub fn check(&self) -> Result<(), String> {
        if !(self.filter_k.is_finite() && self.filter_k > 0.0 && self.filter_k <= 100.0) {
            return Err(format!(
                "geo filter_k {} must be in (0, 100]",
                self.filter_k
            ));
        }
        if !(self.prior_temperature.is_finite()
            && self.prior_temperature > 0.0
            && self.prior_temperature <= 1.0)
        {
            return Err(format!(
                "geo prior_temperature {} must be in (0, 1]",
                self.prior_temperature
            ));
        }
        Ok(())
    }
}

/// The prior's penalty of a place at `place` for a query at `query`.
pub fn prior_penalty(query: &GeoPoint, place: &GeoPoint, temperature: f64) -> f64 {
    let d = query.distance_m(place);
    let sigma = query.accuracy_m.hypot(place.accuracy_m);
    let beyond = (d / sigma - PRIOR_FREE_SIGMAS).max(0.0);
    temperature * (beyond * beyond / 2.0).min(PRIOR_CAP)
}

/// Distances (in sigmas) the prior does not penalise: see the module doc.
pub const PRIOR_FREE_SIGMAS: f64 = 2.0;

/// How far (in sigmas of the two accuracies) the prior's penalty grows before its cap.
pub fn prior_reach_sigmas() -> f64 {
    PRIOR_FREE_SIGMAS + (2.0 * PRIOR_CAP).sqrt()
}

/// Applies the prior to a ranking (re-sorted, best first). Places without a location keep their
/// score.
pub fn apply_prior(
    ranked: &mut [PlaceScore],
    query: &GeoPoint,
    location_of: impl Fn(u64) -> Option<GeoPoint>,
    temperature: f64,
) {
    for s in ranked.iter_mut() {
        if let Some(place) = location_of(s.place) {
            s.score -= prior_penalty(query, &place, temperature) as f32;
        }
    }
    ranked.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.place.cmp(&b.place)));
}

/// Places by grid cell, for the filter: cells of about `cell_m` on a side (longitude cells are
/// widened by 1 / cos(latitude) of their latitude band, so they stay about square).
#[derive(Clone, Debug, Default)]
pub struct CellIndex {
    cell_deg: f64,
    cells: HashMap<(i64, i64), Vec<(u64, GeoPoint)>>,
    places: usize,
    /// Largest place accuracy, which widens every search.
    max_accuracy_m: f64,
}

/// Default cell side of [`CellIndex`], metres.
pub const DEFAULT_CELL_M: f64 = 200.0;

impl CellIndex {
    pub fn new(places: impl IntoIterator<Item = (u64, GeoPoint)>, cell_m: f64) -> Self {
        let cell_deg = (cell_m / EARTH_RADIUS_M).to_degrees().max(1e-6);
        let mut index = CellIndex {
            cell_deg,
            ..CellIndex::default()
        };
        for (place, point) in places {
            index.max_accuracy_m = index.max_accuracy_m.max(point.accuracy_m);
            index
                .cells
                .entry(index.cell_of(&point))
                .or_default()
                .push((place, point));
            index.places += 1;
        }
        index
    }

    pub fn len(&self) -> usize {
        self.places
    }

    /// The largest accuracy radius of an indexed place, metres.
    pub fn max_accuracy_m(&self) -> f64 {
        self.max_accuracy_m
    }

    pub fn is_empty(&self) -> bool {
        self.places == 0
    }

    fn lon_cell_deg(&self, lat: f64) -> f64 {
        // The band's own cosine, floored near the poles where cells would grow without bound.
        let band = (lat / self.cell_deg).floor() * self.cell_deg;
        self.cell_deg / band.to_radians().cos().abs().max(0.01)
    }

    fn cell_of(&self, p: &GeoPoint) -> (i64, i64) {
        let row = (p.lat / self.cell_deg).floor() as i64;
        let col = (p.lon / self.lon_cell_deg(p.lat)).floor() as i64;
        (row, col)
    }

    /// Places whose distance to `query` is at most `radius_m` plus their own accuracy, looking
    /// only at the cells the circle can reach (or at every occupied cell, when the circle spans
    /// more grid cells than the map occupies).
    pub fn within(&self, query: &GeoPoint, radius_m: f64) -> Vec<u64> {
        let (rows, spread_deg) = self.reach(query, radius_m);
        let grid_cells = (2 * rows + 1) as f64 * 3.0 * (2.0 * spread_deg / self.cell_deg + 3.0);
        if grid_cells >= self.cells.len() as f64 {
            let mut found = Vec::new();
            for entries in self.cells.values() {
                Self::take(query, radius_m, entries, &mut found);
            }
            found.sort_unstable();
            return found;
        }
        self.within_by_grid(query, radius_m)
    }

    /// Rows of cells either side of the query's, and the circle's widest longitude spread in
    /// degrees (all of them, 360, when it reaches a pole).
    fn reach(&self, query: &GeoPoint, radius_m: f64) -> (i64, f64) {
        let reach = (radius_m + self.max_accuracy_m) / EARTH_RADIUS_M;
        let rows = (reach.to_degrees() / self.cell_deg).ceil() as i64 + 1;
        let ratio = reach.sin() / query.lat.to_radians().cos().abs().max(1e-12);
        let spread_deg = if ratio >= 1.0 || reach >= std::f64::consts::FRAC_PI_2 {
            360.0
        } else {
            ratio.asin().to_degrees()
        };
        (rows, spread_deg)
    }

    fn take(query: &GeoPoint, radius_m: f64, entries: &[(u64, GeoPoint)], found: &mut Vec<u64>) {
        for (place, point) in entries {
            if query.distance_m(point) <= radius_m + point.accuracy_m {
                found.push(*place);
            }
        }
    }

    /// [`CellIndex::within`] by visiting the grid cells the circle can reach.
    fn within_by_grid(&self, query: &GeoPoint, radius_m: f64) -> Vec<u64> {
        let (rows, spread_deg) = self.reach(query, radius_m);
        let (row0, _) = self.cell_of(query);
        let mut found = Vec::new();
        let mut take =
            |entries: &Vec<(u64, GeoPoint)>| Self::take(query, radius_m, entries, &mut found);
        for row in row0 - rows..=row0 + rows {
            if spread_deg >= 180.0 {
                for (_, entries) in self.cells.iter().filter(|((r, _), _)| *r == row) {
                    take(entries);
                }
                continue;
            }
            let lon_cell = self.lon_cell_deg((row as f64 + 0.5) * self.cell_deg);
            let cols = (spread_deg / lon_cell).ceil() as i64 + 1;
            // Across the antimeridian the cells are found from the query's longitude turned by
            // a full circle: their columns are counted from the same origin.
            for turn in [0.0, 360.0, -360.0] {
                let lon = query.lon + turn;
                if lon + spread_deg < -180.0 || lon - spread_deg > 180.0 {
                    continue;
                }
                let col0 = (lon / lon_cell).floor() as i64;
                for col in col0 - cols..=col0 + cols {
                    if let Some(entries) = self.cells.get(&(row, col)) {
                        take(entries);
                    }
                }
            }
        }
        found.sort_unstable();
        found.dedup();
        found
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn at(lat: f64, lon: f64, accuracy_m: f64) -> GeoPoint {
        GeoPoint {
            lat,
            lon,
            accuracy_m,
        }
    }

    #[test]
    fn distances_match_known_values_and_moves_invert_them() {
        // One degree of latitude is about 111.2 km; a quarter of the equator 10,007.6 km.
        assert!((at(0.0, 0.0, 1.0).distance_m(&at(1.0, 0.0, 1.0)) - 111_195.0).abs() < 5.0);
        assert!((at(0.0, 0.0, 1.0).distance_m(&at(0.0, 90.0, 1.0)) - 10_007_557.0).abs() < 10.0);
        let start = at(63.43, 10.39, 5.0);
        for bearing in [0.0, 45.0, 170.0, 300.0] {
            let moved = start.moved(250.0, bearing);
            assert!((start.distance_m(&moved) - 250.0).abs() < 1e-6, "{bearing}");
        }
    }

    #[test]
    fn out_of_range_and_non_finite_points_are_refused() {
        for bad in [
            at(91.0, 0.0, 5.0),
            at(0.0, -180.5, 5.0),
            at(f64::NAN, 0.0, 5.0),
            at(0.0, f64::INFINITY, 5.0),
            at(0.0, 0.0, 0.0),
            at(0.0, 0.0, f64::NAN),
            at(0.0, 0.0, 1e6),
        ] {
            assert!(bad.check().is_err(), "{bad:?}");
        }
        assert!(at(-90.0, 180.0, 0.5).check().is_ok());
    }

    #[test]
    fn the_prior_reorders_by_distance_and_caps_the_penalty() {
        let query = at(63.43, 10.39, 10.0);
        let near = query.moved(5.0, 0.0);
        let far = query.moved(500.0, 0.0);
        let very_far = query.moved(50_000.0, 0.0);
        let locations = [(1, far), (2, near), (3, very_far)];
        let mut ranked: Vec<PlaceScore> = [(1, 0.80), (2, 0.78), (3, 0.79), (4, 0.60)]
            .iter()
            .map(|&(place, score)| PlaceScore {
                place,
                score,
                cosine: score,
                template: 0,
            })
            .collect();
        apply_prior(
            &mut ranked,
            &query,
            |p| locations.iter().find(|l| l.0 == p).map(|l| l.1),
            0.02,
        );
        let order: Vec<u64> = ranked.iter().map(|s| s.place).collect();
        // The near place wins; the unlocated place keeps 0.60 and now beats both far ones,
        // which were capped at the same penalty and so keep their order.
        assert_eq!(order, [2, 4, 1, 3]);
        let cap = (0.02 * PRIOR_CAP) as f32;
        assert!((ranked[2].score - (0.80 - cap)).abs() < 1e-6);
        assert!((ranked[3].score - (0.79 - cap)).abs() < 1e-6);
    }

    #[test]
    fn the_cell_index_finds_places_across_the_antimeridian_and_near_a_pole() {
        for (query, bearing) in [
            (at(10.0, 179.9995, 5.0), 90.0),
            (at(89.9995, 3.0, 5.0), 0.0),
        ] {
            let across = query.moved(300.0, bearing);
            let far = query.moved(3000.0, bearing + 180.0);
            let index = CellIndex::new([(1, across), (2, far)], 200.0);
            assert_eq!(index.within(&query, 400.0), [1], "{query:?} -> {across:?}");
            assert_eq!(
                index.within_by_grid(&query, 400.0),
                [1],
                "{query:?} -> {across:?}"
            );
        }
    }

    #[test]
    fn the_cell_index_reaches_far() {
        let origin = at(63.43, 10.39, 2.0);
        let places: Vec<(u64, GeoPoint)> = (0..30)
            .map(|i| (i, origin.moved(10.0 * i as f64, 30.0)))
            .collect();
        let index = CellIndex::new(places.iter().copied(), 200.0);
        for (d, bearing) in [(150_000.0, 0.0), (150_000.0, 90.0), (250_000.0, 200.0)] {
            let query = origin.moved(d, bearing);
            let expected: Vec<u64> = places
                .iter()
                .filter(|(_, p)| query.distance_m(p) <= 300_000.0 + p.accuracy_m)
                .map(|(i, _)| *i)
                .collect();
            assert_eq!(index.within(&query, 300_000.0), expected, "{d} {bearing}");
            assert_eq!(
                index.within_by_grid(&query, 300_000.0),
                expected,
                "{d} {bearing}"
            );
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// The cell index finds exactly the places a scan of every place finds, also near the
        /// poles and across the antimeridian.
        #[test]
        fn the_cell_index_agrees_with_a_full_scan(
            lat in -89.0f64..89.0,
            lon in -180.0f64..180.0,
            radius in 1.0f64..3000.0,
            offsets in proptest::collection::vec((0.0f64..4000.0, 0.0f64..360.0, 0.5f64..40.0), 1..60),
            cell_m in 50.0f64..1000.0,
        ) {
            let query = at(lat, lon, 10.0);
            let places: Vec<(u64, GeoPoint)> = offsets
                .iter()
                .enumerate()
                .map(|(i, &(d, bearing, acc))| {
                    let mut p = query.moved(d, bearing);
                    p.accuracy_m = acc;
                    (i as u64, p)
                })
                .collect();
            let index = CellIndex::new(places.iter().copied(), cell_m);
            let expected: Vec<u64> = places
                .iter()
                .filter(|(_, p)| query.distance_m(p) <= radius + p.accuracy_m)
                .map(|(i, _)| *i)
                .collect();
            prop_assert_eq!(index.within_by_grid(&query, radius), expected.clone());
            prop_assert_eq!(index.within(&query, radius), expected);
        }
    }
}
