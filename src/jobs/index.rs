//! The in-memory template index and the per-place template cache it is built from.
//!
//! Readers take an `Arc` snapshot of the current [`TemplateIndex`] and keep it for the whole query; a
//! training job rebuilds the index from the cache and swaps the slot, so a query never waits on training
//! (the write lock is held only for the pointer swap). Large indexes also get the compact form of the
//! two-stage search ([`CompactPolicy`]), built here on the job thread so queries never pay for it.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex, RwLock};

use rayon::prelude::*;

use crate::recognize::index::{check_shape_and_finite, stored_form};
use crate::recognize::{
    hub_levels, CalibrationParams, CompactConfig, FrameProjector, HubConfig, IndexError,
    LeaveOneOutConfig, MapCalibration, PlaceRows, ProjectionBasis, RowPrecision, TemplateIndex,
};

/// Default of [`CompactPolicy::min_templates`]. The exact scan streams every f32 row: 2,000
/// templates of 3 HOG frames (11,340 values) are 91 MB, about 4 ms at the ~21 GB/s the scan bench
/// measured on 2 cores, already a large share of a 150 queries/s budget; below that the exact scan
/// is cheap and the approximate first stage would only add risk.
pub const DEFAULT_COMPACT_MIN_TEMPLATES: usize = 2_000;

/// When a published index gets the compact form used by
/// [`TemplateIndex::recognize_two_stage`](crate::recognize::TemplateIndex::recognize_two_stage).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CompactPolicy {
    /// Build the compact form when the index holds at least this many templates (0: always,
    /// `usize::MAX`: never).
    pub min_templates: usize,
    /// How the compact form is built.
    pub config: CompactConfig,
}

impl Default for CompactPolicy {
    fn default() -> Self {
        CompactPolicy {
            min_templates: DEFAULT_COMPACT_MIN_TEMPLATES,
            config: CompactConfig::default(),
        }
    }
}

impl CompactPolicy {
    /// Whether an index of `templates` templates gets the compact form. An empty index never does
    /// (there is nothing to scan).
    pub fn applies_to(&self, templates: usize) -> bool {
        templates > 0 && templates >= self.min_templates
    }
}

/// One kept template: the scene id and its sequence feature.
pub type Template = (u64, Vec<f32>);

/// A place's kept templates, each with the condition of its scene (same order), as the cache
/// takes them ([`TemplateCache::set_with_conditions`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PlaceTemplates {
    pub templates: Vec<Template>,
    pub conditions: Vec<String>,
}

/// The published index snapshot.
pub struct IndexSlot {
    current: RwLock<Arc<TemplateIndex>>,
}

impl IndexSlot {
    /// An empty index of dimension `dim`.
    pub fn new(dim: usize) -> Self {
        Self {
            current: RwLock::new(Arc::new(TemplateIndex::empty(dim))),
        }
    }

    /// The current snapshot (cheap: one `Arc` clone).
    pub fn snapshot(&self) -> Arc<TemplateIndex> {
        match self.current.read() {
            Ok(guard) => Arc::clone(&guard),
            // A panic while swapping cannot leave a half-written Arc; the value is still valid.
            Err(poisoned) => Arc::clone(&poisoned.into_inner()),
        }
    }

    /// Replaces the snapshot.
    pub fn publish(&self, index: TemplateIndex) {
        let index = Arc::new(index);
        match self.current.write() {
            Ok(mut guard) => *guard = index,
            Err(poisoned) => *poisoned.into_inner() = index,
        }
    }
}

/// A place's templates ready to go into the cache ([`TemplateCache::prepare`]).
pub struct PreparedPlace(CachedPlace);

/// The compact projection of each of a place's templates (one row per template, one projected
/// frame per projection dimension, in the cache's row precision), shared with the builds that
/// read them so that a build copies none; `None` without a projector.
type PlaceProjections = Option<Arc<PlaceRows>>;

/// An exact index and, when every cached projection is current, the projector that made them
/// and one projection block per place.
type ExactBuild = (
    TemplateIndex,
    Option<(Arc<FrameProjector>, Vec<Arc<PlaceRows>>)>,
);

/// A place's kept templates, in the block every index built from the cache shares, and, when
/// the compact policy projects, their projections (see [`FrameProjector`]), made by the
/// projector of generation `generation`.
struct CachedPlace {
    rows: Arc<PlaceRows>,
    /// Why the templates could not become rows (a build reports it), if they could not.
    invalid: Option<IndexError>,
    /// Interned condition of each template, where known (empty: none known).
    conditions: Vec<Option<u32>>,
    projected: PlaceProjections,
    generation: u64,
}

/// The projector of the current compact policy; `generation` changes whenever it does, so a
/// build can tell whether every cached projection is current. A random projector follows from
/// the policy; a principal one is fitted by the first build that needs it and kept until the map
/// has drifted away from it ([`FrameProjector::still_fits`]).
struct ProjectorSlot {
    projector: Option<Arc<FrameProjector>>,
    generation: u64,
}

/// Kept templates per place: the source of every published index.
///
/// Each template's compact projection is computed once, when its place is set (on the training
/// thread), not at every rebuild: a rebuild of the compact form then only centers and quantises,
/// which keeps the periodic republishing of a long job cheap even at 10,000 places. A place set
/// again to the very rows it holds keeps its projections, so a retrain that changes little
/// projects little.
pub struct TemplateCache {
    dim: usize,
    /// The precision rows are kept in (see [`TemplateCache::with_row_precision`]).
    precision: RowPrecision,
    /// Segment length of the compact form: one frame, so that bursts of 1..=f frames are
    /// shortlisted by their best alignment (`dim` would serve only full-length queries).
    frame_len: usize,
    places: Mutex<BTreeMap<u64, CachedPlace>>,
    compact: RwLock<CompactPolicy>,
    projector: RwLock<ProjectorSlot>,
    hub: RwLock<HubConfig>,
    /// Hub level per (place, template) from the last build that measured them.
    levels: Mutex<HashMap<(u64, u64), f32>>,
    /// Condition name to interned id, for [`TemplateCache::set_with_conditions`].
    condition_ids: Mutex<HashMap<String, u32>>,
}

impl TemplateCache {
    /// An empty cache of `dim`-long templates with the default [`CompactPolicy`] and a compact
    /// form over whole rows.
    pub fn new(dim: usize) -> Self {
        Self::per_frame(dim, dim)
    }

    /// An empty cache of templates of `dim / frame_len` frames whose compact form has one row
    /// per frame (a `frame_len` that does not divide `dim` falls back to whole rows).
    pub fn per_frame(dim: usize, frame_len: usize) -> Self {
        let frame_len = if frame_len > 0 && dim % frame_len == 0 {
            frame_len
        } else {
            dim
        };
        let policy = CompactPolicy::default();
        Self {
            dim,
            precision: RowPrecision::F32,
            frame_len,
            places: Mutex::new(BTreeMap::new()),
            compact: RwLock::new(policy),
            projector: RwLock::new(ProjectorSlot {
                projector: FrameProjector::new(&policy.config, frame_len).map(Arc::new),
                generation: 0,
            }),
            hub: RwLock::new(HubConfig::default()),
            levels: Mutex::new(HashMap::new()),
            condition_ids: Mutex::new(HashMap::new()),
        }
    }

    /// Keeps the rows of places set from now on in `precision` (int8: a quarter of the memory of
    /// f32, one scale per frame). Set it before filling the cache.
    pub fn with_row_precision(mut self, precision: RowPrecision) -> Self {
        self.precision = precision;
        self
    }

    /// The precision rows are kept in.
    pub fn row_precision(&self) -> RowPrecision {
        self.precision
    }

    /// The hub correction applied by [`TemplateCache::build`].
    pub fn hub_config(&self) -> HubConfig {
        match self.hub.read() {
            Ok(guard) => *guard,
            Err(poisoned) => *poisoned.into_inner(),
        }
    }

    /// Replaces the hub correction of the next [`TemplateCache::build`].
    pub fn set_hub_config(&self, hub: HubConfig) {
        match self.hub.write() {
            Ok(mut guard) => *guard = hub,
            Err(poisoned) => *poisoned.into_inner() = hub,
        }
    }

    /// The policy applied by [`TemplateCache::build`].
    pub fn compact_policy(&self) -> CompactPolicy {
        match self.compact.read() {
            Ok(guard) => *guard,
            Err(poisoned) => *poisoned.into_inner(),
        }
    }

    /// Replaces the policy applied by the next [`TemplateCache::build`]; a new projection
    /// re-projects every cached template (blocking, on the caller's thread).
    pub fn set_compact_policy(&self, policy: CompactPolicy) {
        match self.compact.write() {
            Ok(mut guard) => *guard = policy,
            Err(poisoned) => *poisoned.into_inner() = policy,
        }
        let unchanged = self
            .current_projector()
            .0
            .map_or(policy.config.projection_dim.is_none(), |p| {
                p.matches(&policy.config, self.frame_len)
            });
        if unchanged {
            return;
        }
        // A principal basis is fitted by the next build that needs it (from the map's rows).
        let projector = FrameProjector::new(&policy.config, self.frame_len).map(Arc::new);
        self.install_projector(projector);
    }

    /// Makes `projector` current and drops every cached projection, which the next build that
    /// applies the policy makes again on the training pool (16 places a product, both cores),
    /// instead of the caller's thread projecting every template one place at a time; a map
    /// that stays below the policy's threshold is never projected.
    fn install_projector(&self, projector: Option<Arc<FrameProjector>>) {
        let generation = self.set_projector_slot(projector);
        let mut places = self.lock();
        for place in places.values_mut() {
            place.projected = None;
            place.generation = generation;
        }
    }

    /// Makes `projector` current, leaving every cached projection stale; returns its generation.
    fn set_projector_slot(&self, projector: Option<Arc<FrameProjector>>) -> u64 {
        let mut slot = match self.projector.write() {
            Ok(guard) => guard,
            Err(poisoned) => poisoned.into_inner(),
        };
        slot.projector = projector;
        slot.generation += 1;
        slot.generation
    }

    fn current_projector(&self) -> (Option<Arc<FrameProjector>>, u64) {
        let slot = match self.projector.read() {
            Ok(guard) => guard,
            Err(poisoned) => poisoned.into_inner(),
        };
        (slot.projector.clone(), slot.generation)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<u64, CachedPlace>> {
        super::lock(&self.places)
    }

    /// Sets a place's templates (an empty list removes the place). Projects them first, outside
    /// the lock.
    pub fn set(&self, place: u64, templates: Vec<Template>) {
        self.set_with_conditions::<&str>(place, templates, &[]);
    }

    /// [`TemplateCache::set`] with the condition of each template (same order; missing or empty
    /// names are unknown), so that leave-one-out calibration can hold a whole condition out.
    pub fn set_with_conditions<S: AsRef<str>>(
        &self,
        place: u64,
        templates: Vec<Template>,
        conditions: &[S],
    ) {
        self.insert_prepared(place, self.prepare(place, templates, conditions));
    }

    /// A place's templates with their projections (the costly part of [`TemplateCache::set`]),
    /// made without the cache's lock so that several training threads can prepare at once.
    /// When `place` already holds exactly these rows, their current projections are reused.
    pub fn prepare<S: AsRef<str>>(
        &self,
        place: u64,
        templates: Vec<Template>,
        conditions: &[S],
    ) -> PreparedPlace {
        let conditions = self.intern_conditions(conditions);
        let (projector, generation) = self.current_projector();
        let mut rows = PlaceRows::new(self.dim, self.frame_len, self.precision);
        let mut invalid = None;
        for (template, vector) in &templates {
            if let Err(e) = check_template(self.dim, &rows, *template, vector) {
                invalid = Some(e);
                break;
            }
            rows.push(*template, &stored_form(vector));
        }
        if invalid.is_none() && !rows.is_empty() {
            if let Some((held, projected)) =
                self.unchanged(place, &rows, generation, projector.is_some())
            {
                return PreparedPlace(CachedPlace {
                    rows: held,
                    invalid,
                    conditions,
                    projected,
                    generation,
                });
            }
        }
        let projected = if rows.is_empty() || invalid.is_some() {
            None
        } else {
            project_all(projector.as_deref(), &rows, self.precision)
        };
        PreparedPlace(CachedPlace {
            rows: Arc::new(rows),
            invalid,
            conditions,
            projected,
            generation,
        })
    }

    /// The rows `place` holds and their projections, if the rows equal `rows` and the
    /// projections were made by the projector of `generation`.
    fn unchanged(
        &self,
        place: u64,
        rows: &PlaceRows,
        generation: u64,
        projects: bool,
    ) -> Option<(Arc<PlaceRows>, PlaceProjections)> {
        let (held, projected) = {
            let places = self.lock();
            let cached = places.get(&place)?;
            let current = cached.invalid.is_none()
                && cached.generation == generation
                && (cached.projected.is_some() || !projects);
            if !current {
                return None;
            }
            (Arc::clone(&cached.rows), cached.projected.clone())
        };
        // Compared outside the lock: it reads every value of the place.
        (*held == *rows).then_some((held, projected))
    }

    /// Puts a prepared place in (no templates: removes the place). A projection made before the
    /// compact policy changed is not current, which the next build sees and redoes.
    pub fn insert_prepared(&self, place: u64, prepared: PreparedPlace) {
        if prepared.0.rows.is_empty() && prepared.0.invalid.is_none() {
            self.remove(place);
            return;
        }
        self.lock().insert(place, prepared.0);
    }

    fn intern_conditions<S: AsRef<str>>(&self, names: &[S]) -> Vec<Option<u32>> {
        if names.is_empty() {
            return Vec::new();
        }
        let mut ids = super::lock(&self.condition_ids);
        names
            .iter()
            .map(|name| {
                let name = name.as_ref();
                if name.is_empty() {
                    return None;
                }
                let next = u32::try_from(ids.len()).ok()?;
                Some(*ids.entry(name.to_owned()).or_insert(next))
            })
            .collect()
    }

    /// The name a condition id stands for (ids are this cache's, from the names it was given).
    pub fn condition_name(&self, id: u32) -> Option<String> {
        super::lock(&self.condition_ids)
            .iter()
            .find(|(_, &v)| v == id)
            .map(|(name, _)| name.clone())
    }

    /// The places held, by id.
    pub fn place_ids(&self) -> Vec<u64> {
        self.lock().keys().copied().collect()
    }

    /// Removes a place.
    pub fn remove(&self, place: u64) {
        self.lock().remove(&place);
    }

    /// Total templates held.
    pub fn template_count(&self) -> usize {
        self.lock().values().map(|p| p.rows.len()).sum()
    }

    /// Builds an index of every cached template, with the compact form when the
    /// [`CompactPolicy`] says so (without it, logged, if the compact configuration is invalid),
    /// and the hub correction of [`TemplateCache::hub_config`], its levels measured afresh on
    /// the exact rows (against at most `reference_places` places, so the cost per template is
    /// bounded).
    pub fn build(&self) -> Result<TemplateIndex, IndexError> {
        self.build_with_levels(true)
    }

    /// [`TemplateCache::build`] that reuses the hub levels of the last measured build
    /// (`measure = false`; templates new since then get the mean level, and with no measured
    /// build yet every level is 0, i.e. raw cosine ranking). A long job publishes such builds
    /// while it runs, so that measuring every level (the costly part of a build at 10,000
    /// places) happens once, at its end.
    pub fn build_with_levels(&self, measure: bool) -> Result<TemplateIndex, IndexError> {
        let policy = self.compact_policy();
        let hub = self.hub_config();
        let started = std::time::Instant::now();
        if policy.applies_to(self.template_count()) {
            self.refresh_projections(&policy.config, measure)?;
        }
        let projecting_ms = started.elapsed().as_millis();
        let (index, projected) = self.build_exact(true)?;
        let exact_ms = started.elapsed().as_millis() - projecting_ms;
        let index = if !policy.applies_to(index.len()) {
            index
        } else {
            let built = match &projected {
                Some((projector, projected)) => {
                    index.with_compact_frames_projected(policy.config, projector, projected)
                }
                None => index.with_compact_frames(policy.config, self.frame_len),
            };
            match built {
                Ok(index) => index,
                // A bad compact configuration must not stop training from publishing: queries
                // fall back to the exact scan, which is always correct.
                Err(e) => {
                    tracing::warn!(error = %e, "compact index not built; using the exact scan");
                    self.build_exact(false)?.0
                }
            }
        };
        let compact_ms = started.elapsed().as_millis() - projecting_ms - exact_ms;
        if !hub.enabled() {
            return Ok(index);
        }
        let keys = row_keys(&index);
        let mut stored = super::lock(&self.levels);
        let levels = if measure {
            let levels = hub_levels(&index, &hub);
            *stored = keys.iter().copied().zip(levels.iter().copied()).collect();
            levels
        } else {
            let mean = if stored.is_empty() {
                0.0
            } else {
                stored.values().sum::<f32>() / stored.len() as f32
            };
            keys.iter()
                .map(|k| stored.get(k).copied().unwrap_or(mean))
                .collect()
        };
        drop(stored);
        tracing::debug!(
            exact_ms,
            compact_ms,
            projecting_ms,
            hub_ms = started.elapsed().as_millis() - projecting_ms - exact_ms - compact_ms,
            measured = measure,
            "index build steps"
        );
        index.with_hub_levels(&levels, hub.k)
    }

    /// The exact index and, if asked and every cached projection is current, the projections
    /// of its rows in index order (one block per place).
    fn build_exact(&self, with_projections: bool) -> Result<ExactBuild, IndexError> {
        let (projector, generation) = self.current_projector();
        let places = self.lock();
        let current = with_projections
            && projector.is_some()
            && places
                .values()
                .all(|p| p.generation == generation && p.projected.is_some());
        let mut projected = current.then(|| Vec::with_capacity(places.len()));
        let projector = projector.filter(|_| current);
        let invalid = places
            .iter()
            .find_map(|(&place, p)| match p.invalid.clone()? {
                IndexError::DuplicateTemplate { template, .. } => {
                    Some(IndexError::DuplicateTemplate { place, template })
                }
                other => Some(other),
            });
        if let Some(e) = invalid {
            return Err(e);
        }
        // BTreeMap order is ascending place id, the index's row order, so the concatenated
        // projections line up with the index rows.
        let mut blocks = Vec::with_capacity(places.len());
        for (&place, cached) in places.iter() {
            blocks.push((place, Arc::clone(&cached.rows)));
            if let (Some(all), Some(block)) = (projected.as_mut(), &cached.projected) {
                all.push(Arc::clone(block));
            }
        }
        let index = if blocks.is_empty() {
            TemplateIndex::empty(self.dim)
        } else {
            TemplateIndex::from_place_blocks(self.dim, blocks)?
        };
        let index = index.with_conditions(|place, template| {
            let cached = places.get(&place)?;
            let i = cached
                .rows
                .templates()
                .iter()
                .position(|&t| t == template)?;
            cached.conditions.get(i).copied().flatten()
        });
        Ok((index, projector.zip(projected)))
    }

    /// Makes the projections of every cached template current before a build: fits a principal
    /// basis when there is none for `cfg` (or, at a `measure`d build, when the map has drifted
    /// from it), then projects the places whose projections are missing or were made by an
    /// earlier projector, in parallel and without holding the cache's lock.
    fn refresh_projections(&self, cfg: &CompactConfig, measure: bool) -> Result<(), IndexError> {
        if cfg.basis == ProjectionBasis::Principal && cfg.projection_dim.is_some() {
            let held = self.current_projector().0;
            let current = held.as_ref().filter(|p| p.matches(cfg, self.frame_len));
            // Only a missing basis, or the drift check of a measured build, needs the map.
            if current.is_none() || measure {
                let map = self.build_exact(false)?.0;
                let fitted = match current.map(|p| p.still_fits(cfg, &map)) {
                    Some(Ok(true)) => Ok(None),
                    Some(Err(e)) => Err(e),
                    Some(Ok(false)) | None => {
                        FrameProjector::fit(cfg, &map, self.frame_len).map(Some)
                    }
                };
                match fitted {
                    Ok(None) => {}
                    Ok(Some(fitted)) => {
                        tracing::info!(
                            refit = held.is_some(),
                            "principal directions fitted on the map; re-projecting every template"
                        );
                        self.set_projector_slot(fitted.map(Arc::new));
                    }
                    // As with any bad compact form, the build goes on: without current
                    // projections it builds the compact form directly, or scans exactly.
                    Err(e) => {
                        tracing::warn!(error = %e, "principal directions not fitted");
                        return Ok(());
                    }
                }
            }
        }
        let (Some(projector), generation) = self.current_projector() else {
            return Ok(());
        };
        let stale: Vec<(u64, Arc<PlaceRows>)> = self
            .lock()
            .iter()
            .filter(|(_, p)| {
                p.invalid.is_none()
                    && !p.rows.is_empty()
                    && (p.generation != generation || p.projected.is_none())
            })
            .map(|(&place, p)| (place, Arc::clone(&p.rows)))
            .collect();
        if stale.is_empty() {
            return Ok(());
        }
        // About 64 template rows a product, as a principal build projects them.
        let projected: Vec<PlaceProjections> = stale
            .par_chunks(16)
            .flat_map_iter(|chunk| {
                let rows: Vec<&PlaceRows> = chunk.iter().map(|(_, rows)| rows.as_ref()).collect();
                project_places(Some(&projector), &rows, self.precision)
            })
            .collect();
        let mut places = self.lock();
        for ((place, rows), projected) in stale.into_iter().zip(projected) {
            // A place set again meanwhile keeps what its own prepare made.
            if let Some(cached) = places.get_mut(&place) {
                if Arc::ptr_eq(&cached.rows, &rows) {
                    cached.projected = projected;
                    cached.generation = generation;
                }
            }
        }
        Ok(())
    }
}

/// `cache.build()` with the map's calibration refitted on it and attached: what the engine
/// publishes after a job, and what `placerec eval`'s `service` row scores against.
pub fn build_calibrated(
    cache: &TemplateCache,
    frame_len: usize,
    frames_per_template: usize,
    loo: &LeaveOneOutConfig,
) -> Result<(TemplateIndex, Arc<MapCalibration>), IndexError> {
    let index = cache.build()?;
    let started = std::time::Instant::now();
    let calibration = Arc::new(MapCalibration::fit(
        &index,
        frame_len,
        frames_per_template,
        loo,
        &CalibrationParams::default(),
    )?);
    tracing::debug!(ms = started.elapsed().as_millis(), "calibration fitted");
    Ok((
        index.with_calibration(Some(Arc::clone(&calibration))),
        calibration,
    ))
}

/// (place, template) of every row of `index`, in row order.
fn row_keys(index: &TemplateIndex) -> Vec<(u64, u64)> {
    index
        .place_ids()
        .iter()
        .flat_map(|&place| {
            index
                .templates_of(place)
                .unwrap_or_default()
                .iter()
                .map(move |&t| (place, t))
        })
        .collect()
}

/// The projection of every row as stored (int8 rows read back), which is what a direct compact
/// build of the index projects, so the two agree, kept in `precision`.
fn project_all(
    projector: Option<&FrameProjector>,
    rows: &PlaceRows,
    precision: RowPrecision,
) -> PlaceProjections {
    project_places(projector, &[rows], precision)
        .pop()
        .flatten()
}

/// [`project_all`] of several places, whose rows are projected together (one matrix product
/// for a principal basis: its directions are read once for all of them).
fn project_places(
    projector: Option<&FrameProjector>,
    places: &[&PlaceRows],
    precision: RowPrecision,
) -> Vec<PlaceProjections> {
    let Some(projector) = projector else {
        return vec![None; places.len()];
    };
    let frame_len = projector.projection_dim();
    let values: Vec<_> = places
        .iter()
        .flat_map(|rows| (0..rows.len()).map(|i| rows.row_values(i)))
        .collect();
    let refs: Vec<&[f32]> = values.iter().map(|v| v.as_ref()).collect();
    let mut projected = projector.project_rows(&refs).into_iter();
    places
        .iter()
        .map(|rows| {
            let mut block = PlaceRows::new(
                rows.dim() / projector.frame_len() * frame_len,
                frame_len,
                precision,
            );
            for &template in rows.templates() {
                block.push(template, &projected.next().unwrap_or_default());
            }
            Some(Arc::new(block))
        })
        .collect()
}

/// What [`crate::recognize::IndexBuilder::add`] would refuse of a template: a wrong length, a
/// non-finite value, or an id already in the place.
fn check_template(
    dim: usize,
    rows: &PlaceRows,
    template: u64,
    vector: &[f32],
) -> Result<(), IndexError> {
    if dim == 0 {
        return Err(IndexError::ZeroDim);
    }
    check_shape_and_finite(vector, dim)?;
    if rows.templates().contains(&template) {
        // The place is filled in by the build that reports it.
        return Err(IndexError::DuplicateTemplate { place: 0, template });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recognize::{MatchPolicy, ScanMode};

    /// A deterministic non-negative template of `frames` frames of `frame_len`, of norm `scale`.
    fn template(seed: u64, frames: usize, frame_len: usize, scale: f32) -> Vec<f32> {
        let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        let raw: Vec<f32> = (0..frames * frame_len)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 40) as f32 / (1u64 << 24) as f32
            })
            .collect();
        let norm = raw.iter().map(|x| x * x).sum::<f32>().sqrt();
        raw.into_iter().map(|x| x / norm * scale).collect()
    }

    fn same_two_stage(
        cache: &TemplateCache,
        policy: CompactPolicy,
        frame_len: usize,
    ) -> Result<(), IndexError> {
        let built = cache.build()?;
        assert_eq!(built.compact_config(), Some(policy.config));
        let (exact, _) = cache.build_exact(false)?;
        let direct = exact.with_compact_frames(policy.config, frame_len)?;
        for seed in 0..20 {
            let q = template(1000 + seed, 1, frame_len, 1.0);
            assert_eq!(
                built.score_places_frames_two_stage(&[&q], frame_len)?,
                direct.score_places_frames_two_stage(&[&q], frame_len)?
            );
        }
        Ok(())
    }

    /// An empty cache of `frames` x `frame_len` templates in `precision` whose every build has a
    /// compact form (16 projected dimensions, shortlist 4) and no hub correction (compared in its
    /// own test), with that policy.
    fn compact_cache(
        frames: usize,
        frame_len: usize,
        precision: RowPrecision,
    ) -> (TemplateCache, CompactPolicy) {
        let cache =
            TemplateCache::per_frame(frames * frame_len, frame_len).with_row_precision(precision);
        cache.set_hub_config(HubConfig::off());
        let mut policy = CompactPolicy {
            min_templates: 0,
            ..CompactPolicy::default()
        };
        policy.config.projection_dim = Some(16);
        policy.config.shortlist = 4;
        cache.set_compact_policy(policy);
        (cache, policy)
    }

    /// [`template`] centred on zero: distinct enough for a 16-dimension shortlist to find.
    fn signed_template(seed: u64, frames: usize, frame_len: usize) -> Vec<f32> {
        let values = template(seed, frames, frame_len, 1.0);
        let mean = values.iter().sum::<f32>() / values.len() as f32;
        let raw: Vec<f32> = values.into_iter().map(|x| x - mean).collect();
        let norm = raw.iter().map(|x| x * x).sum::<f32>().sqrt();
        raw.into_iter().map(|x| x / norm).collect()
    }

    /// A cache of `places` places of two templates each ([`signed_template`]), in `precision`,
    /// with a compact form of 16 projected dimensions over every build.
    fn two_template_cache(places: u64, precision: RowPrecision) -> TemplateCache {
        let (frames, frame_len) = (3, 40);
        let (cache, _) = compact_cache(frames, frame_len, precision);
        for place in 0..places {
            cache.set(
                place,
                vec![
                    (1, signed_template(place * 2, frames, frame_len)),
                    (2, signed_template(place * 2 + 1, frames, frame_len)),
                ],
            );
        }
        cache
    }

    #[test]
    fn every_build_shares_the_cache_s_rows_instead_of_copying_them() -> Result<(), IndexError> {
        let cache = two_template_cache(20, RowPrecision::Int8);
        let first = cache.build()?;
        cache.set(
            5,
            vec![(3, template(900, 3, 40, 1.0))], // one place changes
        );
        let second = cache.build()?;
        let (a, b) = (first.place_blocks(), second.place_blocks());
        assert_eq!((a.len(), b.len()), (20, 20));
        for (p, (x, y)) in a.iter().zip(b).enumerate() {
            // The same allocation in both snapshots, except the place that was set again.
            assert_eq!(Arc::ptr_eq(x, y), p != 5, "place {p}");
        }
        assert_eq!(first.row_precision(), RowPrecision::Int8);
        // int8 rows: a byte a value and a scale a frame, against 4 bytes a value.
        assert_eq!(first.bytes(), 40 * RowPrecision::Int8.row_bytes(3, 40));
        let f32_build = two_template_cache(20, RowPrecision::F32).build()?;
        assert_eq!(f32_build.bytes(), 40 * 3 * 40 * 4);
        Ok(())
    }

    #[test]
    fn an_int8_cache_answers_as_its_f32_twin_within_rounding() -> Result<(), IndexError> {
        let exact = two_template_cache(30, RowPrecision::F32).build()?;
        let lean = two_template_cache(30, RowPrecision::Int8).build()?;
        let frame_len = 40;
        for place in 0..30u64 {
            // A query near one template's middle frame: both find its place first, the exact
            // scores within the int8 rounding of a unit frame.
            let row = signed_template(place * 2 + 1, 3, frame_len);
            let noise: Vec<f32> = signed_template(5000 + place, 1, frame_len)
                .iter()
                .map(|x| x * 0.05)
                .collect();
            let q: Vec<f32> = row[frame_len..2 * frame_len]
                .iter()
                .zip(&noise)
                .map(|(a, b)| a + b)
                .collect();
            for two_stage in [false, true] {
                let (a, b) = if two_stage {
                    (
                        exact.score_places_frames_two_stage(&[&q], frame_len)?,
                        lean.score_places_frames_two_stage(&[&q], frame_len)?,
                    )
                } else {
                    (
                        exact.score_places_frames(&[&q], frame_len)?,
                        lean.score_places_frames(&[&q], frame_len)?,
                    )
                };
                assert_eq!(a[0].place, place);
                assert_eq!(b[0].place, place, "two-stage {two_stage}");
                assert!((a[0].score - b[0].score).abs() < 0.01);
            }
        }
        Ok(())
    }

    #[test]
    fn builds_carry_the_hub_levels_of_their_exact_rows() -> Result<(), IndexError> {
        let (frames, frame_len) = (2, 16);
        let cache = TemplateCache::per_frame(frames * frame_len, frame_len);
        for place in 0..12u64 {
            cache.set(
                place,
                vec![
                    (1, template(place * 2, frames, frame_len, 1.0)),
                    (2, template(place * 2 + 1, frames, frame_len, 1.0)),
                ],
            );
        }
        let built = cache.build()?;
        assert_eq!(built.hub_k(), HubConfig::default().k);
        let (exact, _) = cache.build_exact(false)?;
        let levels = hub_levels(&exact, &HubConfig::default());
        for (row, level) in levels.iter().enumerate() {
            assert!((built.hub_level(row) - level).abs() < 1e-6);
            assert!(*level > 0.0, "positive templates have positive levels");
        }
        // A build that reuses levels keeps the measured ones, and gives a new template the
        // mean level until the next measuring build.
        cache.set(99, vec![(1, template(500, frames, frame_len, 1.0))]);
        let reused = cache.build_with_levels(false)?;
        let mean = levels.iter().sum::<f32>() / levels.len() as f32;
        let new_row = reused.len() - 1;
        assert!((reused.hub_level(new_row) - mean).abs() < 1e-6);
        for (row, level) in levels.iter().enumerate() {
            assert!((reused.hub_level(row) - level).abs() < 1e-6);
        }
        let measured = cache.build()?;
        let (exact, _) = cache.build_exact(false)?;
        let fresh = hub_levels(&exact, &HubConfig::default());
        assert!((measured.hub_level(new_row) - fresh[new_row]).abs() < 1e-6);
        cache.set_hub_config(HubConfig::off());
        assert_eq!(cache.build()?.hub_k(), 0);
        Ok(())
    }

    #[test]
    fn builds_carry_each_template_s_condition() -> Result<(), IndexError> {
        let (frames, frame_len) = (1, 8);
        let cache = TemplateCache::per_frame(frames * frame_len, frame_len);
        cache.set_hub_config(HubConfig::off());
        // Places set out of order, conditions named per place in template order.
        cache.set_with_conditions(
            7,
            vec![
                (1, template(1, frames, frame_len, 1.0)),
                (2, template(2, frames, frame_len, 1.0)),
            ],
            &["night", "day"],
        );
        cache.set_with_conditions(
            3,
            vec![
                (5, template(3, frames, frame_len, 1.0)),
                (6, template(4, frames, frame_len, 1.0)),
            ],
            &["day", ""],
        );
        cache.set(9, vec![(1, template(5, frames, frame_len, 1.0))]);
        let index = cache.build()?;
        // Rows: place 3 (templates 5, 6), place 7 (1, 2), place 9 (1).
        let day = index.condition_of_row(0);
        assert!(day.is_some());
        assert_eq!(index.condition_of_row(1), None, "an empty name is unknown");
        assert_ne!(index.condition_of_row(2), day);
        assert!(index.condition_of_row(2).is_some());
        assert_eq!(
            index.condition_of_row(3),
            day,
            "one id per name across places"
        );
        assert_eq!(index.condition_of_row(4), None, "set() knows no conditions");
        let held_out = index.held_out_with(0);
        assert_eq!(
            (0..5).map(&held_out).collect::<Vec<_>>(),
            vec![true, false, false, true, false]
        );
        Ok(())
    }

    #[test]
    fn cached_projections_build_the_same_compact_form_as_a_direct_build() -> Result<(), IndexError>
    {
        let (frames, frame_len) = (3, 40);
        let (cache, mut policy) = compact_cache(frames, frame_len, RowPrecision::F32);
        for place in 0..30u64 {
            // One template off unit norm: the cache must project what the index stores.
            let scale = if place == 7 { 2.0 } else { 1.0 };
            cache.set(
                place,
                vec![
                    (1, template(place * 2, frames, frame_len, scale)),
                    (2, template(place * 2 + 1, frames, frame_len, 1.0)),
                ],
            );
        }
        assert!(
            cache.build_exact(true)?.1.is_some(),
            "projections are current"
        );
        same_two_stage(&cache, policy, frame_len)?;
        // A new projection: the next build re-projects every cached template.
        policy.config.seed = 77;
        policy.config.projection_dim = Some(24);
        cache.set_compact_policy(policy);
        assert!(
            cache.build_exact(true)?.1.is_none(),
            "the policy change leaves the projecting to the next build"
        );
        same_two_stage(&cache, policy, frame_len)?;
        assert!(
            cache.build_exact(true)?.1.is_some(),
            "that build made every projection current"
        );
        assert_eq!(cache.template_count(), 60);
        let built = cache.build()?;
        let q = template(5, 1, frame_len, 1.0);
        let policy = MatchPolicy::default();
        assert_eq!(
            built.recognize_frames_two_stage_mode(
                &[&q],
                frame_len,
                3,
                &policy,
                ScanMode::Sequential
            )?,
            built.recognize_frames_two_stage_mode(
                &[&q],
                frame_len,
                3,
                &policy,
                ScanMode::Parallel
            )?
        );
        Ok(())
    }

    /// [`template`] with every frame's values outside six coordinates of one half of the frame
    /// set to zero: the frames of such a map span six directions, and maps of `first` and of
    /// second halves vary along different ones.
    fn half_template(seed: u64, frames: usize, frame_len: usize, first: bool) -> Vec<f32> {
        let mut values = template(seed, frames, frame_len, 1.0);
        let start = if first { 0 } else { frame_len / 2 };
        for frame in values.chunks_exact_mut(frame_len) {
            for (i, v) in frame.iter_mut().enumerate() {
                if !(start..start + 6).contains(&i) {
                    *v = 0.0;
                }
            }
        }
        values
    }

    /// The projector a build of `cache` would use now, if its projections are current.
    fn current_projections(cache: &TemplateCache) -> Option<Arc<FrameProjector>> {
        cache
            .build_exact(true)
            .ok()?
            .1
            .map(|(projector, _)| projector)
    }

    #[test]
    fn a_principal_cache_fits_once_and_refits_only_when_the_map_drifts() -> Result<(), IndexError> {
        let (frames, frame_len) = (3, 40);
        let (cache, mut policy) = compact_cache(frames, frame_len, RowPrecision::Int8);
        policy.config.basis = ProjectionBasis::Principal;
        cache.set_compact_policy(policy);
        let fill = |first: bool, seed: u64| {
            for place in 0..40u64 {
                cache.set(
                    place,
                    (0..2)
                        .map(|t| {
                            (
                                t,
                                half_template(seed + place * 2 + t, frames, frame_len, first),
                            )
                        })
                        .collect(),
                );
            }
        };
        fill(true, 0);
        assert!(
            current_projections(&cache).is_none(),
            "no basis before a build"
        );
        let built = cache.build()?;
        assert_eq!(built.compact_config(), Some(policy.config));
        let fitted = current_projections(&cache).expect("the build fitted and projected");
        assert!(fitted.is_principal());
        // Places set afterwards are projected on the training thread with the kept basis.
        fill(true, 1000);
        let kept = current_projections(&cache).expect("projected when set");
        assert!(Arc::ptr_eq(&fitted, &kept));
        cache.build()?;
        assert!(Arc::ptr_eq(&fitted, &current_projections(&cache).unwrap()));
        // The map now varies along the other half: a build that only republishes keeps the
        // basis, the measured build at a job's end refits it.
        fill(false, 2000);
        cache.build_with_levels(false)?;
        assert!(Arc::ptr_eq(&fitted, &current_projections(&cache).unwrap()));
        let built = cache.build()?;
        let refitted = current_projections(&cache).expect("re-projected");
        assert!(!Arc::ptr_eq(&fitted, &refitted));
        // The refitted build ranks as a direct build of the same rows does.
        let (exact, _) = cache.build_exact(false)?;
        let direct = exact.with_compact_frames(policy.config, frame_len)?;
        for seed in 0..20 {
            let q = half_template(5000 + seed, 1, frame_len, false);
            let ranked = |index: &TemplateIndex| -> Result<Vec<u64>, IndexError> {
                let scores = index.score_places_frames_two_stage(&[&q], frame_len)?;
                Ok(scores.iter().take(3).map(|s| s.place).collect())
            };
            assert_eq!(ranked(&built)?, ranked(&direct)?);
        }
        Ok(())
    }

    #[test]
    fn a_place_set_to_the_rows_it_holds_keeps_its_projections() {
        let (frames, frame_len) = (3, 40);
        let (cache, _) = compact_cache(frames, frame_len, RowPrecision::F32);
        let rows = |seed: u64| -> Vec<Template> {
            vec![
                (1, template(seed, frames, frame_len, 1.0)),
                (2, template(seed + 1, frames, frame_len, 1.0)),
            ]
        };
        let held = |cache: &TemplateCache| {
            let places = cache.lock();
            let place = places.get(&7).expect("cached");
            (
                Arc::clone(&place.rows),
                place.projected.clone().expect("projected"),
            )
        };
        cache.set(7, rows(10));
        let (first_rows, first_projected) = held(&cache);
        cache.set(7, rows(10));
        let (same_rows, same_projected) = held(&cache);
        assert!(Arc::ptr_eq(&first_rows, &same_rows));
        assert!(Arc::ptr_eq(&first_projected, &same_projected));
        cache.set(7, rows(20));
        let (new_rows, new_projected) = held(&cache);
        assert!(!Arc::ptr_eq(&first_rows, &new_rows));
        assert!(!Arc::ptr_eq(&first_projected, &new_projected));
        assert_ne!(*first_projected, *new_projected);
    }
}
