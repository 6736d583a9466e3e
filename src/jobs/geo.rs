//! Where the places are, for the geo prior and filter ([`crate::recognize::geo`]): read from the
//! store when a query first needs them after a location changed.
//!
//! A place's location is its own, else the mean of its scenes' (their mean accuracy, widened by
//! their spread). Places with neither are "unlocated": the filter keeps them (nothing rules them
//! out) and the prior does not penalise them.

use std::collections::HashMap;

use crate::recognize::geo::{CellIndex, GeoPoint, DEFAULT_CELL_M};
use crate::store::{Store, StoreError};

/// The located places, indexed by cell, and the unlocated ones.
#[derive(Debug, Default)]
pub struct GeoPlaces {
    pub locations: HashMap<u64, GeoPoint>,
    pub cells: CellIndex,
    pub unlocated: Vec<u64>,
}

impl GeoPlaces {
    /// Reads every place (and the scenes of places without a location of their own).
    pub fn load(store: &Store) -> Result<Self, StoreError> {
        let mut locations = HashMap::new();
        let mut unlocated = Vec::new();
        for id in store.place_ids()? {
            let Some(place) = store.get_place(id)? else {
                continue;
            };
            let location = match place.location {
                Some(own) => Some(own),
                None => mean_location(
                    &store
                        .scenes_of(id)?
                        .iter()
                        .filter_map(|s| s.location)
                        .collect::<Vec<_>>(),
                ),
            };
            match location {
                Some(l) => {
                    locations.insert(id, l);
                }
                None => unlocated.push(id),
            }
        }
        let cells = CellIndex::new(locations.iter().map(|(&id, &p)| (id, p)), DEFAULT_CELL_M);
        Ok(GeoPlaces {
            locations,
            cells,
            unlocated,
        })
    }
}

/// The mean of nearby points (plain averages of the coordinates: scenes of one place lie metres
/// apart), with the accuracy of the mean point and the points' spread around it combined.
pub fn mean_location(points: &[GeoPoint]) -> Option<GeoPoint> {
    let first = points.first()?;
    let n = points.len() as f64;
    // Longitudes are averaged as offsets from the first, so a place on the antimeridian stays
    // there.
    let offset = |lon: f64| ((lon - first.lon + 540.0) % 360.0) - 180.0;
    let lat = points.iter().map(|p| p.lat).sum::<f64>() / n;
    let lon = first.lon + points.iter().map(|p| offset(p.lon)).sum::<f64>() / n;
    let mut mean = GeoPoint {
        lat,
        lon: ((lon + 540.0) % 360.0) - 180.0,
        accuracy_m: points.iter().map(|p| p.accuracy_m).sum::<f64>() / n,
    };
    let spread = (points
        .iter()
        .map(|p| p.distance_m(&mean).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    mean.accuracy_m = mean.accuracy_m.hypot(spread);
    Some(mean)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mean_of_scene_locations_lies_between_them_and_widens_by_their_spread() {
        let a = GeoPoint {
            lat: 10.0,
            lon: 179.9999,
            accuracy_m: 5.0,
        };
        let b = a.moved(40.0, 90.0);
        assert!(b.lon < 0.0, "b is across the antimeridian: {b:?}");
        let mean = mean_location(&[a, b]).unwrap_or(a);
        assert!((mean.distance_m(&a) - 20.0).abs() < 0.01, "{mean:?}");
        assert!((mean.distance_m(&b) - 20.0).abs() < 0.01, "{mean:?}");
        assert!((mean.accuracy_m - 5.0f64.hypot(20.0)).abs() < 0.01);
        assert_eq!(mean_location(&[]), None);
    }
}
