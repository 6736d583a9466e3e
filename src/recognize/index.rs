//! The in-memory template index: one row per kept template, the rows of a place in one shared
//! block ([`PlaceRows`]), places by ascending id.

use std::borrow::Cow;
use std::collections::HashSet;
use std::ops::Range;
use std::sync::Arc;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::alignment::alignment_at;
use super::answer::MapCalibration;
use super::compact::{CompactConfig, CompactIndex, FrameProjector};
use super::policy::{MatchPolicy, PlaceScore, Recognition};
use super::rerank::RerankModels;
use super::rows::{PlaceRows, RowRef};
use super::RowPrecision;
use crate::features::FrameTransform;

/// Identifies one stored template.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct TemplateMeta {
    pub place: u64,
    /// Caller's id of the template (scene index or id).
    pub template: u64,
}

/// Errors of index construction and queries.
#[derive(thiserror::Error, Debug, Clone, PartialEq)]
pub enum IndexError {
    #[error("index dimension must be positive")]
    ZeroDim,
    #[error("vector has length {got}, expected {expected}")]
    DimMismatch { expected: usize, got: usize },
    #[error("vector element {position} is not finite")]
    NonFinite { position: usize },
    #[error("query vector has zero norm")]
    ZeroQuery,
    #[error("template {template} of place {place} was added twice")]
    DuplicateTemplate { place: u64, template: u64 },
    #[error("frame length {frame_len} does not divide the index dimension {dim}")]
    FrameLen { dim: usize, frame_len: usize },
    #[error("{got} query frames given; between 1 and {max} allowed")]
    FrameCount { got: usize, max: usize },
    #[error("place blocks must be non-empty, of dimension {dim}, by ascending unique place id")]
    PlaceBlocks { dim: usize },
    #[error("a row subset has {got} entries; the index has {rows} rows")]
    SubsetLen { rows: usize, got: usize },
    #[error("invalid compact configuration: {0}")]
    InvalidCompact(String),
    #[error("no compact index was built (see TemplateIndex::with_compact)")]
    NoCompact,
    #[error(
        "the compact form has segments of {compact}; a burst of {frame_len}-long frames needs \
             TemplateIndex::with_compact_frames with that frame length (or a full burst)"
    )]
    CompactFrameLen { compact: usize, frame_len: usize },
}

/// How a scan is spread over threads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ScanMode {
    /// Parallel (rayon, chunks of places) when the scanned bytes reach the index's
    /// `parallel_min_bytes`, sequential below it, where rayon's start-up would dominate.
    #[default]
    Auto,
    Sequential,
    /// Always through rayon, one place per task at minimum (for tests and benchmarks).
    Parallel,
}

/// Default size from which [`ScanMode::Auto`] goes parallel: 2 MiB takes ~100 us to stream on
/// one core, well above rayon's fork/join cost of a few microseconds.
pub const DEFAULT_PARALLEL_MIN_BYTES: usize = 2 << 20;

/// A rayon task should stream at least this much so that task overhead stays negligible.
const PARALLEL_CHUNK_BYTES: usize = 256 << 10;

/// Collects templates; [`IndexBuilder::build`] groups them by place into a [`TemplateIndex`].
#[derive(Clone, Debug)]
pub struct IndexBuilder {
    dim: usize,
    /// Precision of the built rows, and the frame length int8 rows are scaled by.
    precision: RowPrecision,
    frame_len: usize,
    data: Vec<f32>,
    metas: Vec<TemplateMeta>,
    seen: HashSet<TemplateMeta>,
}

impl IndexBuilder {
    /// A builder for templates of length `dim`.
    pub fn new(dim: usize) -> Self {
        IndexBuilder {
            dim,
            precision: RowPrecision::F32,
            frame_len: dim,
            data: Vec::new(),
            metas: Vec::new(),
            seen: HashSet::new(),
        }
    }

    /// Builds rows in `precision`; int8 rows get one scale per `frame_len`-long frame (see
    /// [`PlaceRows::new`]).
    pub fn with_row_precision(mut self, precision: RowPrecision, frame_len: usize) -> Self {
        self.precision = precision;
        self.frame_len = frame_len;
        self
    }

    /// Reserves room for `templates` more templates.
    pub fn reserve(&mut self, templates: usize) {
        self.data.reserve(templates.saturating_mul(self.dim));
        self.metas.reserve(templates);
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Templates added so far.
    pub fn len(&self) -> usize {
        self.metas.len()
    }

    pub fn is_empty(&self) -> bool {
        self.metas.is_empty()
    }

    /// Adds one template. Vectors should be unit norm; any other non-zero vector is normalised so
    /// that scores stay cosines, and an all-zero vector is kept (it scores 0 against everything).
    pub fn add(&mut self, meta: TemplateMeta, vector: &[f32]) -> Result<(), IndexError> {
        if self.dim == 0 {
            return Err(IndexError::ZeroDim);
        }
        check_shape_and_finite(vector, self.dim)?;
        if self.seen.contains(&meta) {
            return Err(IndexError::DuplicateTemplate {
                place: meta.place,
                template: meta.template,
            });
        }
        self.data.extend_from_slice(&stored_form(vector));
        self.seen.insert(meta);
        self.metas.push(meta);
        Ok(())
    }

    /// Groups the templates by place (places by ascending id, templates in insertion order).
    pub fn build(self) -> TemplateIndex {
        let IndexBuilder {
            dim,
            precision,
            frame_len,
            data,
            metas,
            ..
        } = self;
        let mut order: Vec<usize> = (0..metas.len()).collect();
        order.sort_by_key(|&i| metas[i].place); // stable: keeps insertion order within a place
        let mut blocks: Vec<(u64, PlaceRows)> = Vec::new();
        for &i in &order {
            let meta = metas[i];
            if blocks.last().map(|(place, _)| *place) != Some(meta.place) {
                blocks.push((meta.place, PlaceRows::new(dim, frame_len, precision)));
            }
            if let Some((_, block)) = blocks.last_mut() {
                block.push(meta.template, &data[i * dim..(i + 1) * dim]);
            }
        }
        TemplateIndex::assemble(
            dim,
            blocks
                .into_iter()
                .map(|(place, block)| (place, Arc::new(block)))
                .collect(),
        )
    }
}

/// The hub correction of an index (see [`super::hubness`]): `offsets[row] = r_t / 2`, and the
/// `k` best places of a query that give its `r_q`.
#[derive(Clone, Debug)]
struct HubOffsets {
    offsets: Vec<f32>,
    k: usize,
}

/// Kept templates of many places: one block of rows per place ([`PlaceRows`], f32 or int8),
/// rows numbered across places in ascending place id order, with parallel metadata arrays.
/// Immutable once built; `Send + Sync`, so a snapshot can be shared behind an `Arc` and swapped
/// atomically, and its blocks can be shared with the next snapshot.
#[derive(Clone)]
pub struct TemplateIndex {
    dim: usize,
    /// The rows of place `p`, aligned with `place_ids`.
    blocks: Vec<Arc<PlaceRows>>,
    /// Place index of every row.
    row_place: Vec<u32>,
    /// Bytes of all blocks' rows.
    exact_bytes: usize,
    /// Caller's template id per row.
    templates: Vec<u64>,
    /// Place id per place, ascending.
    place_ids: Vec<u64>,
    /// Rows of place `p` are `place_starts[p]..place_starts[p + 1]`; length `places + 1`.
    place_starts: Vec<usize>,
    parallel_min_bytes: usize,
    pub(super) compact: Option<CompactIndex>,
    hub: Option<HubOffsets>,
    calibration: Option<Arc<MapCalibration>>,
    /// Condition id per row, where known (`None` for the whole index or a row: unknown). Leave-one-
    /// out calibration holds a row's whole condition out, as a query of an unseen condition
    /// meets a map without it.
    conditions: Option<Arc<Vec<Option<u32>>>>,
    /// The fusion the templates were built with, applied to every query frame before it is
    /// scored (`None`: frames are scored as described).
    frame_transform: Option<Arc<FrameTransform>>,
    /// The second stage's models (`None`: the first stage answers alone).
    rerank: Option<Arc<RerankModels>>,
}

impl std::fmt::Debug for TemplateIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TemplateIndex")
            .field("dim", &self.dim)
            .field("templates", &self.len())
            .field("places", &self.places())
            .field("bytes", &self.bytes())
            .field("compact", &self.compact.as_ref().map(|c| c.config()))
            .field("hub_k", &self.hub_k())
            .finish()
    }
}

/// Best score of a place and the row that attained it.
pub(super) type PlaceBest = (f32, usize);

/// Per-task buffers of [`TemplateIndex::best_per_place_batched`]: the scorer's own state and the
/// scores of one place's rows, reused from place to place.
#[derive(Default)]
pub(super) struct RowScratch<S> {
    state: S,
    scores: Vec<f32>,
}

impl TemplateIndex {
    /// An index without templates (every query answers `Unknown(EmptyIndex)`).
    pub fn empty(dim: usize) -> Self {
        IndexBuilder::new(dim).build()
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of templates (rows).
    pub fn len(&self) -> usize {
        self.templates.len()
    }

    pub fn is_empty(&self) -> bool {
        self.templates.is_empty()
    }

    /// Number of distinct places.
    pub fn places(&self) -> usize {
        self.place_ids.len()
    }

    /// Bytes of the exact rows (what one exact scan streams).
    pub fn bytes(&self) -> usize {
        self.exact_bytes
    }

    fn bytes_per_row(&self) -> usize {
        self.exact_bytes / self.len().max(1)
    }

    /// The precision of the exact rows (int8 if any block is).
    pub fn row_precision(&self) -> RowPrecision {
        if self
            .blocks
            .iter()
            .any(|b| b.precision() == RowPrecision::Int8)
        {
            RowPrecision::Int8
        } else {
            RowPrecision::F32
        }
    }

    /// An index over shared place blocks, `places` by ascending id, each non-empty and
    /// `dim` wide: the blocks are not copied, so the template cache and every index built from it
    /// hold the rows once.
    pub fn from_place_blocks(
        dim: usize,
        places: Vec<(u64, Arc<PlaceRows>)>,
    ) -> Result<Self, IndexError> {
        if dim == 0 {
            return Err(IndexError::ZeroDim);
        }
        let ordered = places.windows(2).all(|w| w[0].0 < w[1].0);
        if !ordered || places.iter().any(|(_, b)| b.is_empty() || b.dim() != dim) {
            return Err(IndexError::PlaceBlocks { dim });
        }
        Ok(Self::assemble(dim, places))
    }

    fn assemble(dim: usize, places: Vec<(u64, Arc<PlaceRows>)>) -> Self {
        let rows: usize = places.iter().map(|(_, b)| b.len()).sum();
        let mut templates = Vec::with_capacity(rows);
        let mut row_place = Vec::with_capacity(rows);
        let mut place_ids = Vec::with_capacity(places.len());
        let mut place_starts = Vec::with_capacity(places.len() + 1);
        let mut blocks = Vec::with_capacity(places.len());
        for (p, (place, block)) in places.into_iter().enumerate() {
            place_ids.push(place);
            place_starts.push(templates.len());
            templates.extend_from_slice(block.templates());
            row_place.extend(std::iter::repeat_n(p as u32, block.len()));
            blocks.push(block);
        }
        place_starts.push(templates.len());
        TemplateIndex {
            dim,
            exact_bytes: blocks.iter().map(|b| b.bytes()).sum(),
            blocks,
            row_place,
            templates,
            place_ids,
            place_starts,
            parallel_min_bytes: DEFAULT_PARALLEL_MIN_BYTES,
            compact: None,
            hub: None,
            calibration: None,
            conditions: None,
            frame_transform: None,
            rerank: None,
        }
    }

    /// Place ids, ascending.
    pub fn place_ids(&self) -> &[u64] {
        &self.place_ids
    }

    /// Template ids of `place` in insertion order, or `None` if the place is not indexed.
    pub fn templates_of(&self, place: u64) -> Option<&[u64]> {
        let p = self.place_ids.binary_search(&place).ok()?;
        Some(&self.templates[self.place_starts[p]..self.place_starts[p + 1]])
    }

    /// The stored (unit) vector of row `row`, as f32 (read back from int8 rows).
    pub fn row(&self, row: usize) -> Option<Cow<'_, [f32]>> {
        (row < self.len()).then(|| self.row_unchecked(row).to_f32())
    }

    /// Rows of place index `p` (0-based, ascending place id order).
    pub(crate) fn place_rows(&self, p: usize) -> std::ops::Range<usize> {
        self.place_starts[p]..self.place_starts[p + 1]
    }

    /// The place index of every row.
    pub(crate) fn place_of_rows(&self) -> Vec<usize> {
        let mut out = vec![0; self.len()];
        for p in 0..self.places() {
            for row in self.place_rows(p) {
                out[row] = p;
            }
        }
        out
    }

    /// Turns on the hub correction (see [`super::hubness`]): `levels[row]` is the row's `r_t`
    /// ([`hub_levels`](super::hubness::hub_levels)), `k` the number of best places whose mean
    /// cosine is a query's `r_q`. From then on every score, exact or compact, is
    /// `cos - (r_t + r_q) / 2`. `k = 0` turns it off.
    pub fn with_hub_levels(mut self, levels: &[f32], k: usize) -> Result<Self, IndexError> {
        if k == 0 {
            self.hub = None;
            return Ok(self);
        }
        if levels.len() != self.len() {
            return Err(IndexError::DimMismatch {
                expected: self.len(),
                got: levels.len(),
            });
        }
        if let Some(position) = levels.iter().position(|x| !x.is_finite()) {
            return Err(IndexError::NonFinite { position });
        }
        self.hub = Some(HubOffsets {
            offsets: levels.iter().map(|l| 0.5 * l).collect(),
            k,
        });
        Ok(self)
    }

    /// Attaches the map's calibration (fitted on this index or, between two fits, on an earlier
    /// one), so that a published snapshot answers with the calibration that goes with it.
    pub fn with_calibration(mut self, calibration: Option<Arc<MapCalibration>>) -> Self {
        self.calibration = calibration;
        self
    }

    /// Attaches the condition of each row, `condition_of(place, template)` (`None`: unknown), for
    /// [`TemplateIndex::held_out_with`].
    pub fn with_conditions<F: Fn(u64, u64) -> Option<u32>>(mut self, condition_of: F) -> Self {
        let mut conditions = Vec::with_capacity(self.len());
        for p in 0..self.places() {
            for row in self.place_rows(p) {
                conditions.push(condition_of(self.place_ids[p], self.templates[row]));
            }
        }
        self.conditions = conditions
            .iter()
            .any(Option::is_some)
            .then(|| Arc::new(conditions));
        self
    }

    /// The condition id of row `row`, where known.
    pub fn condition_of_row(&self, row: usize) -> Option<u32> {
        self.conditions
            .as_ref()
            .and_then(|c| c.get(row).copied().flatten())
    }

    /// Whether a row is held out when row `row` is the leave-one-out query: the row itself and
    /// every row of the same known condition, of any place.
    pub fn held_out_with(&self, row: usize) -> impl Fn(usize) -> bool + Sync + '_ {
        let condition = self.condition_of_row(row);
        move |r| r == row || (condition.is_some() && self.condition_of_row(r) == condition)
    }

    /// Attaches the fusion the templates carry, so that queries of this snapshot are fused alike.
    pub fn with_frame_transform(mut self, transform: Option<Arc<FrameTransform>>) -> Self {
        self.frame_transform = transform;
        self
    }

    /// Attaches the second stage's models (see [`super::rerank`]).
    pub fn with_rerank(mut self, models: Option<Arc<RerankModels>>) -> Self {
        self.rerank = models;
        self
    }

    pub fn rerank_models(&self) -> Option<&RerankModels> {
        self.rerank.as_deref()
    }

    /// A burst of query frames as the index scores them: each frame at unit norm, concatenated.
    pub fn query_burst(&self, frames: &[&[f32]], frame_len: usize) -> Result<Vec<f32>, IndexError> {
        self.burst(frames, frame_len)
    }

    /// The best-alignment cosine of a [`TemplateIndex::query_burst`] with every template of
    /// `place`, in [`TemplateIndex::templates_of`] order, without the hub correction; `None` if
    /// the place is not indexed.
    pub fn template_cosines(
        &self,
        place: u64,
        burst: &[f32],
        frame_len: usize,
    ) -> Option<Vec<f32>> {
        let p = self.place_ids.binary_search(&place).ok()?;
        Some(
            self.place_rows(p)
                .map(|row| self.row_unchecked(row).best_alignment(burst, frame_len))
                .collect(),
        )
    }

    /// How a burst reads a row-length vector (such as a map mean) that is no template: aligned at
    /// the middle offset, scaled as a template's cosine.
    pub fn burst_dot(&self, vector: &[f32], burst: &[f32], frame_len: usize) -> f32 {
        if frame_len == 0 || vector.len() != self.dim {
            return 0.0;
        }
        let f = self.dim / frame_len;
        let k = burst.len() / frame_len;
        alignment_at(vector, burst, frame_len, f.saturating_sub(k) / 2)
    }

    /// The mean of every stored row.
    pub fn mean_row(&self) -> Vec<f32> {
        let mut mean = vec![0.0f64; self.dim];
        for row in 0..self.len() {
            self.row_unchecked(row).add_segments_to(&mut mean);
        }
        let n = self.len().max(1) as f64;
        mean.into_iter().map(|m| (m / n) as f32).collect()
    }

    /// The attached fusion.
    pub fn frame_transform(&self) -> Option<&FrameTransform> {
        self.frame_transform.as_deref()
    }

    /// The attached calibration.
    pub fn calibration(&self) -> Option<&MapCalibration> {
        self.calibration.as_deref()
    }

    /// The hub correction's `k` (0: off).
    pub fn hub_k(&self) -> usize {
        self.hub.as_ref().map_or(0, |h| h.k)
    }

    /// The `r_t` of row `row` (0 without the correction).
    pub fn hub_level(&self, row: usize) -> f32 {
        self.hub
            .as_ref()
            .and_then(|h| h.offsets.get(row))
            .map_or(0.0, |o| 2.0 * o)
    }

    /// Sets the size from which [`ScanMode::Auto`] scans in parallel.
    pub fn with_parallel_min_bytes(mut self, bytes: usize) -> Self {
        self.parallel_min_bytes = bytes;
        self
    }

    /// Recognises a query (a unit vector of length `dim`, e.g. a full f-frame sequence feature).
    /// A query that is not unit norm is normalised, so scores are always cosines.
    pub fn recognize(
        &self,
        query: &[f32],
        top_k: usize,
        policy: &MatchPolicy,
    ) -> Result<Recognition, IndexError> {
        let bests = self.best_per_place_exact(query, ScanMode::Auto)?;
        Ok(self.conclude(&bests, None, top_k, policy))
    }

    /// Per-place best scores for all places, sorted by score descending (ties: smaller place id
    /// first). For precision-recall curves.
    pub fn score_places(&self, query: &[f32]) -> Result<Vec<PlaceScore>, IndexError> {
        self.score_places_mode(query, ScanMode::Auto)
    }

    /// [`TemplateIndex::score_places`] with an explicit threading mode.
    pub fn score_places_mode(
        &self,
        query: &[f32],
        mode: ScanMode,
    ) -> Result<Vec<PlaceScore>, IndexError> {
        let bests = self.best_per_place_exact(query, mode)?;
        Ok(self.rank(&bests, None, bests.len()))
    }

    /// [`TemplateIndex::recognize`] with an explicit threading mode.
    pub fn recognize_mode(
        &self,
        query: &[f32],
        top_k: usize,
        policy: &MatchPolicy,
        mode: ScanMode,
    ) -> Result<Recognition, IndexError> {
        let bests = self.best_per_place_exact(query, mode)?;
        Ok(self.conclude(&bests, None, top_k, policy))
    }

    /// Recognises a burst of `1 <= k <= f` query frames, each a frame descriptor of `frame_len`
    /// (normalised here if not unit), where `f = dim / frame_len` frames make up a template. Each
    /// template is scored on its best alignment: the max over offsets `o in 0..=f-k` of the mean
    /// over `j` of the cosine of query frame `j` with stored frame `o + j`. With `k == f` the score
    /// equals [`TemplateIndex::recognize`]'s on the sequence feature of the same frames.
    pub fn recognize_frames(
        &self,
        frames: &[&[f32]],
        frame_len: usize,
        top_k: usize,
        policy: &MatchPolicy,
    ) -> Result<Recognition, IndexError> {
        let bests = self.best_per_place_frames(frames, frame_len, ScanMode::Auto)?;
        Ok(self.conclude(&bests, None, top_k, policy))
    }

    /// [`TemplateIndex::recognize_frames`] over the places `among` only (ids; those not in the
    /// index are skipped): no other place's rows are read, which is what makes a geo filter
    /// cheaper than the full scan. With none of them in the index the recognition is empty.
    pub fn recognize_frames_among(
        &self,
        frames: &[&[f32]],
        frame_len: usize,
        top_k: usize,
        policy: &MatchPolicy,
        among: &[u64],
    ) -> Result<Recognition, IndexError> {
        let burst = self.burst(frames, frame_len)?;
        let indices = self.place_indices(among);
        let bests: Vec<PlaceBest> = indices
            .iter()
            .map(|&p| {
                self.place_best(p, |row| {
                    self.row_unchecked(row).best_alignment(&burst, frame_len)
                })
            })
            .collect();
        Ok(self.conclude(&bests, Some(&indices), top_k, policy))
    }

    /// [`TemplateIndex::score_places`] over the places `among` only (the geo filter of one
    /// sequence-feature query), the best `top` sorted descending.
    pub fn score_places_among(
        &self,
        query: &[f32],
        among: &[u64],
        top: usize,
    ) -> Result<Vec<PlaceScore>, IndexError> {
        let query = normalised_query(query, self.dim)?;
        let query = query.as_ref();
        let indices = self.place_indices(among);
        let bests: Vec<PlaceBest> = indices
            .iter()
            .map(|&p| self.place_best(p, |row| self.row_unchecked(row).dot(query)))
            .collect();
        Ok(self.rank(&bests, Some(&indices), top))
    }

    /// Positions in [`TemplateIndex::place_ids`] of the ids `among` that the index holds, sorted.
    fn place_indices(&self, among: &[u64]) -> Vec<usize> {
        let mut indices: Vec<usize> = among
            .iter()
            .filter_map(|id| self.place_ids.binary_search(id).ok())
            .collect();
        indices.sort_unstable();
        indices.dedup();
        indices
    }

    /// Per-place best-alignment scores of a frame burst for all places, sorted descending.
    pub fn score_places_frames(
        &self,
        frames: &[&[f32]],
        frame_len: usize,
    ) -> Result<Vec<PlaceScore>, IndexError> {
        self.score_places_frames_mode(frames, frame_len, ScanMode::Auto)
    }

    /// [`TemplateIndex::score_places_frames`] with an explicit threading mode.
    pub fn score_places_frames_mode(
        &self,
        frames: &[&[f32]],
        frame_len: usize,
        mode: ScanMode,
    ) -> Result<Vec<PlaceScore>, IndexError> {
        let bests = self.best_per_place_frames(frames, frame_len, mode)?;
        Ok(self.rank(&bests, None, bests.len()))
    }

    /// Builds (or replaces) the compact form used by [`TemplateIndex::recognize_two_stage`], one
    /// compact row per template row.
    pub fn with_compact(self, cfg: CompactConfig) -> Result<Self, IndexError> {
        let dim = self.dim;
        self.with_compact_frames(cfg, dim)
    }

    /// Builds (or replaces) the compact form with one compact row per `frame_len`-long frame of
    /// every template (`frame_len` must divide `dim`), so that
    /// [`TemplateIndex::recognize_frames_two_stage`] serves bursts of any 1..=f frames; full-length
    /// queries ([`TemplateIndex::recognize_two_stage`]) are served too, at f compact dot products
    /// per template.
    pub fn with_compact_frames(
        mut self,
        cfg: CompactConfig,
        frame_len: usize,
    ) -> Result<Self, IndexError> {
        let compact = CompactIndex::build(&self, cfg, frame_len, None)?;
        self.compact = Some(compact);
        Ok(self)
    }

    /// [`TemplateIndex::with_compact_frames`] from projections computed ahead of time:
    /// `projected[p]` holds [`FrameProjector::project`] by `projector` of each row of place
    /// index `p`, in row order, one projected frame per frame of the block (frames of
    /// `projector.frame_len()`). With f32 blocks and a random projector the result equals
    /// `with_compact_frames` (both project through the same routine); int8 blocks add their
    /// rounding to the first stage only. A shape mismatch, or a projector other than the one
    /// `cfg` names, is an [`IndexError::InvalidCompact`]. Without a projection in `cfg`,
    /// `projected` is ignored.
    pub fn with_compact_frames_projected(
        mut self,
        cfg: CompactConfig,
        projector: &FrameProjector,
        projected: &[Arc<PlaceRows>],
    ) -> Result<Self, IndexError> {
        let compact = CompactIndex::build(
            &self,
            cfg,
            projector.frame_len(),
            Some((projector, projected)),
        )?;
        self.compact = Some(compact);
        Ok(self)
    }

    /// The compact configuration, if a compact form was built.
    pub fn compact_config(&self) -> Option<CompactConfig> {
        self.compact.as_ref().map(|c| c.config())
    }

    /// Segment length of the compact form (`dim` for [`TemplateIndex::with_compact`], the frame
    /// length for [`TemplateIndex::with_compact_frames`]), if one was built.
    pub fn compact_frame_len(&self) -> Option<usize> {
        self.compact.as_ref().map(|c| c.segment_len())
    }

    /// Bytes of the compact rows (what stage one of a two-stage query streams); 0 without one.
    pub fn compact_bytes(&self) -> usize {
        self.compact.as_ref().map_or(0, |c| c.bytes())
    }

    /// Two-stage search: scan the compact form, shortlist the `shortlist` best places by their
    /// approximate scores, re-rank those exactly with the f32 rows and decide on the exact scores.
    /// `ranked` holds at most `min(top_k, shortlist)` places; the runner-up for the margin test is
    /// the best other shortlisted place.
    pub fn recognize_two_stage(
        &self,
        query: &[f32],
        top_k: usize,
        policy: &MatchPolicy,
    ) -> Result<Recognition, IndexError> {
        self.recognize_two_stage_mode(query, top_k, policy, ScanMode::Auto)
    }

    /// [`TemplateIndex::recognize_two_stage`] with an explicit threading mode for stage one.
    pub fn recognize_two_stage_mode(
        &self,
        query: &[f32],
        top_k: usize,
        policy: &MatchPolicy,
        mode: ScanMode,
    ) -> Result<Recognition, IndexError> {
        let (exact, shortlist) = self.two_stage_exact(query, mode)?;
        Ok(self.conclude(&exact, Some(&shortlist), top_k, policy))
    }

    /// The shortlisted places of a two-stage search of a full-length query with their exact
    /// scores, sorted descending; places that stage one did not shortlist are absent.
    pub fn score_places_two_stage(&self, query: &[f32]) -> Result<Vec<PlaceScore>, IndexError> {
        let (exact, shortlist) = self.two_stage_exact(query, ScanMode::Auto)?;
        Ok(self.rank(&exact, Some(&shortlist), exact.len()))
    }

    /// Two-stage search of a burst of `1 <= k <= f` frames (see
    /// [`TemplateIndex::recognize_frames`] for the scoring). Needs a compact form built by
    /// [`TemplateIndex::with_compact_frames`] with the same `frame_len`; a whole-row compact form
    /// serves only full bursts (`k == f`).
    pub fn recognize_frames_two_stage(
        &self,
        frames: &[&[f32]],
        frame_len: usize,
        top_k: usize,
        policy: &MatchPolicy,
    ) -> Result<Recognition, IndexError> {
        self.recognize_frames_two_stage_mode(frames, frame_len, top_k, policy, ScanMode::Auto)
    }

    /// [`TemplateIndex::recognize_frames_two_stage`] with an explicit threading mode for stage one.
    pub fn recognize_frames_two_stage_mode(
        &self,
        frames: &[&[f32]],
        frame_len: usize,
        top_k: usize,
        policy: &MatchPolicy,
        mode: ScanMode,
    ) -> Result<Recognition, IndexError> {
        let (exact, shortlist) = self.two_stage_frames_exact(frames, frame_len, mode, |_| false)?;
        Ok(self.conclude(&exact, Some(&shortlist), top_k, policy))
    }

    /// The shortlisted places of a two-stage burst search with their exact best-alignment scores,
    /// sorted descending; places that stage one did not shortlist are absent.
    pub fn score_places_frames_two_stage(
        &self,
        frames: &[&[f32]],
        frame_len: usize,
    ) -> Result<Vec<PlaceScore>, IndexError> {
        let (exact, shortlist) =
            self.two_stage_frames_exact(frames, frame_len, ScanMode::Auto, |_| false)?;
        Ok(self.rank(&exact, Some(&shortlist), exact.len()))
    }

    /// Stage one and the exact re-ranking of a full-length query: exact bests of the shortlisted
    /// places, and their place indices.
    fn two_stage_exact(
        &self,
        query: &[f32],
        mode: ScanMode,
    ) -> Result<(Vec<PlaceBest>, Vec<usize>), IndexError> {
        let compact = self.compact.as_ref().ok_or(IndexError::NoCompact)?;
        let query = normalised_query(query, self.dim)?;
        let shortlist = if self.places() == 0 {
            Vec::new()
        } else {
            compact.shortlist(self, &query, mode, |_| false)
        };
        let exact = shortlist
            .iter()
            .map(|&p| self.place_best(p, |row| self.row_unchecked(row).dot(&query)))
            .collect();
        Ok((exact, shortlist))
    }

    /// Stage one and the exact re-ranking of a burst, both without the rows that are `held_out`
    /// (leave-one-out calibration; queries hold out nothing).
    fn two_stage_frames_exact<H: Fn(usize) -> bool + Sync>(
        &self,
        frames: &[&[f32]],
        frame_len: usize,
        mode: ScanMode,
        held_out: H,
    ) -> Result<(Vec<PlaceBest>, Vec<usize>), IndexError> {
        let compact = self.compact.as_ref().ok_or(IndexError::NoCompact)?;
        let burst = self.burst(frames, frame_len)?;
        let shortlist = if self.places() == 0 {
            Vec::new()
        } else if compact.segment_len() == frame_len {
            compact.shortlist_burst(self, &burst, mode, &held_out)
        } else if frames.len() * frame_len == self.dim {
            // A full burst scores as the cosine of its sequence feature (see `best_alignment`),
            // so a whole-row compact form can shortlist it.
            let scale = 1.0 / (frames.len() as f32).sqrt();
            let sequence: Vec<f32> = burst.iter().map(|x| x * scale).collect();
            compact.shortlist(self, &sequence, mode, &held_out)
        } else {
            return Err(IndexError::CompactFrameLen {
                compact: compact.segment_len(),
                frame_len,
            });
        };
        let exact = shortlist
            .iter()
            .map(|&p| {
                self.place_best(p, |row| {
                    if held_out(row) {
                        f32::NEG_INFINITY
                    } else {
                        self.row_unchecked(row).best_alignment(&burst, frame_len)
                    }
                })
            })
            .collect();
        Ok((exact, shortlist))
    }

    /// The `top` best places for a burst of frames taken from row `exclude`, with that row and
    /// every row of its condition held out ([`TemplateIndex::held_out_with`]), sorted descending:
    /// the map as a query of an unseen condition meets it, for leave-one-out calibration. With
    /// `two_stage` and a compact form that aligns the burst, both stages hold the rows out.
    pub fn score_places_frames_without(
        &self,
        frames: &[&[f32]],
        frame_len: usize,
        exclude: usize,
        two_stage: bool,
        top: usize,
    ) -> Result<Vec<PlaceScore>, IndexError> {
        let aligned = self
            .compact
            .as_ref()
            .is_some_and(|c| c.segment_len() == frame_len || frames.len() * frame_len == self.dim);
        if two_stage && aligned {
            let (exact, shortlist) = self.two_stage_frames_exact(
                frames,
                frame_len,
                ScanMode::Auto,
                self.held_out_with(exclude),
            )?;
            return Ok(self.rank(&exact, Some(&shortlist), top));
        }
        self.score_places_frames_excluding(frames, frame_len, self.held_out_with(exclude), top)
    }

    /// The `top` best places for a burst of frames by the exact scan, with every row for which
    /// `excluded` is true left out (a place left with no row does not rank), sorted descending.
    pub fn score_places_frames_excluding(
        &self,
        frames: &[&[f32]],
        frame_len: usize,
        excluded: impl Fn(usize) -> bool + Sync,
        top: usize,
    ) -> Result<Vec<PlaceScore>, IndexError> {
        let burst = self.burst(frames, frame_len)?;
        let bests = self.best_per_place(ScanMode::Auto, self.bytes_per_row(), |row| {
            if excluded(row) {
                f32::NEG_INFINITY
            } else {
                self.row_unchecked(row).best_alignment(&burst, frame_len)
            }
        });
        Ok(self.rank(&bests, None, top))
    }

    pub(super) fn row_unchecked(&self, row: usize) -> RowRef<'_> {
        let (p, i) = self.place_and_offset(row);
        self.blocks[p].row(i)
    }

    /// The place index of `row` and its position among that place's rows.
    pub(super) fn place_and_offset(&self, row: usize) -> (usize, usize) {
        let p = self.row_place[row] as usize;
        (p, row - self.place_starts[p])
    }

    /// What the hub correction subtracts from `row`'s score (0 without one), as
    /// [`TemplateIndex::place_best`] does.
    pub(super) fn hub_offset(&self, row: usize) -> f32 {
        self.hub.as_ref().map_or(0.0, |h| h.offsets[row])
    }

    /// The place blocks, aligned with [`TemplateIndex::place_ids`].
    pub fn place_blocks(&self) -> &[Arc<PlaceRows>] {
        &self.blocks
    }

    fn best_per_place_exact(
        &self,
        query: &[f32],
        mode: ScanMode,
    ) -> Result<Vec<PlaceBest>, IndexError> {
        let query = normalised_query(query, self.dim)?;
        let query = query.as_ref();
        Ok(self.best_per_place(mode, self.bytes_per_row(), |row| {
            self.row_unchecked(row).dot(query)
        }))
    }

    fn best_per_place_frames(
        &self,
        frames: &[&[f32]],
        frame_len: usize,
        mode: ScanMode,
    ) -> Result<Vec<PlaceBest>, IndexError> {
        let burst = self.burst(frames, frame_len)?;
        Ok(self.best_per_place(mode, self.bytes_per_row(), |row| {
            self.row_unchecked(row).best_alignment(&burst, frame_len)
        }))
    }

    /// Validates a burst of `1..=f` frames and concatenates them at unit norm each.
    fn burst(&self, frames: &[&[f32]], frame_len: usize) -> Result<Vec<f32>, IndexError> {
        if self.dim == 0 {
            return Err(IndexError::ZeroDim);
        }
        if frame_len == 0 || self.dim % frame_len != 0 {
            return Err(IndexError::FrameLen {
                dim: self.dim,
                frame_len,
            });
        }
        let max_frames = self.dim / frame_len;
        if frames.is_empty() || frames.len() > max_frames {
            return Err(IndexError::FrameCount {
                got: frames.len(),
                max: max_frames,
            });
        }
        let mut burst = Vec::with_capacity(frames.len() * frame_len);
        for frame in frames {
            burst.extend_from_slice(&normalised_query(frame, frame_len)?);
        }
        Ok(burst)
    }

    /// Max of `score_row` over the rows of place `p`; first row wins ties.
    pub(super) fn place_best<F: Fn(usize) -> f32>(&self, p: usize, score_row: F) -> PlaceBest {
        let (start, end) = (self.place_starts[p], self.place_starts[p + 1]);
        let offsets = self.hub.as_ref().map(|h| h.offsets.as_slice());
        let corrected = |row: usize| match offsets {
            Some(o) => score_row(row) - o[row],
            None => score_row(row),
        };
        let mut best = (corrected(start), start);
        for row in start + 1..end {
            let score = corrected(row);
            if score > best.0 {
                best = (score, row);
            }
        }
        best
    }

    /// Subtracts the query's `r_q / 2` from every place best (hub correction only): `r_q` is the
    /// mean cosine of the winning rows of the `k` best places.
    fn hub_adjusted<'a>(&self, bests: &'a [PlaceBest]) -> Cow<'a, [PlaceBest]> {
        let Some(hub) = &self.hub else {
            return Cow::Borrowed(bests);
        };
        let mut top: Vec<f32> = bests.iter().map(|&(s, _)| s).collect();
        let k = hub.k.min(top.len());
        if k == 0 {
            return Cow::Borrowed(bests);
        }
        if k < top.len() {
            top.select_nth_unstable_by(k - 1, |a, b| b.total_cmp(a));
        }
        // The k-th best corrected score; the rows at or above it give r_q (ties: first k).
        let kth = top[k - 1];
        let mut sum = 0.0f64;
        let mut taken = 0usize;
        for &(score, row) in bests {
            if taken < k && score >= kth && score > f32::NEG_INFINITY {
                sum += f64::from(score + hub.offsets[row]);
                taken += 1;
            }
        }
        let r_q = if taken > 0 {
            (sum / taken as f64) as f32
        } else {
            0.0
        };
        Cow::Owned(bests.iter().map(|&(s, row)| (s - 0.5 * r_q, row)).collect())
    }

    /// Per-place best over all places. Each place is scored by the same code whatever the mode,
    /// so the parallel and sequential results are identical.
    pub(super) fn best_per_place<F>(
        &self,
        mode: ScanMode,
        bytes_per_row: usize,
        score_row: F,
    ) -> Vec<PlaceBest>
    where
        F: Fn(usize) -> f32 + Sync,
    {
        match self.parallel_min_places(mode, bytes_per_row) {
            None => (0..self.places())
                .map(|p| self.place_best(p, &score_row))
                .collect(),
            Some(min_places) => (0..self.places())
                .into_par_iter()
                .with_min_len(min_places)
                .map(|p| self.place_best(p, &score_row))
                .collect(),
        }
    }

    /// [`Self::best_per_place`] for scorers that score the rows of a place together:
    /// `score_rows(rows, scratch, scores)` sets `scores` to one score a row of `rows`. The hub
    /// correction, the tie rule and the parallel split are those of `best_per_place`.
    pub(super) fn best_per_place_batched<S, F>(
        &self,
        mode: ScanMode,
        bytes_per_row: usize,
        score_rows: F,
    ) -> Vec<PlaceBest>
    where
        S: Default + Send,
        F: Fn(Range<usize>, &mut S, &mut Vec<f32>) + Sync,
    {
        match self.parallel_min_places(mode, bytes_per_row) {
            None => {
                let mut scratch = RowScratch::default();
                (0..self.places())
                    .map(|p| self.place_best_of_rows(p, &mut scratch, &score_rows))
                    .collect()
            }
            Some(min_places) => (0..self.places())
                .into_par_iter()
                .with_min_len(min_places)
                .map_init(RowScratch::default, |scratch, p| {
                    self.place_best_of_rows(p, scratch, &score_rows)
                })
                .collect(),
        }
    }

    /// [`Self::place_best`] of a place whose rows `score_rows` scores in one call (see
    /// [`Self::best_per_place_batched`]).
    pub(super) fn place_best_of_rows<S, F>(
        &self,
        p: usize,
        scratch: &mut RowScratch<S>,
        score_rows: &F,
    ) -> PlaceBest
    where
        F: Fn(Range<usize>, &mut S, &mut Vec<f32>),
    {
        let start = self.place_starts[p];
        score_rows(
            start..self.place_starts[p + 1],
            &mut scratch.state,
            &mut scratch.scores,
        );
        let scores = &scratch.scores;
        self.place_best(p, |row| scores[row - start])
    }

    /// `None`: scan sequentially; `Some(n)`: in parallel, at least `n` places a task.
    fn parallel_min_places(&self, mode: ScanMode, bytes_per_row: usize) -> Option<usize> {
        let places = self.places();
        let scanned_bytes = self.len().saturating_mul(bytes_per_row);
        let parallel = match mode {
            ScanMode::Sequential => false,
            ScanMode::Parallel => true,
            ScanMode::Auto => {
                scanned_bytes >= self.parallel_min_bytes && rayon::current_num_threads() > 1
            }
        };
        if !parallel || places == 0 {
            return None;
        }
        Some(match mode {
            ScanMode::Parallel => 1,
            _ => {
                let bytes_per_place = (scanned_bytes / places).max(1);
                (PARALLEL_CHUNK_BYTES / bytes_per_place).max(1)
            }
        })
    }

    /// Ranks places (`places[i]` = place index of `bests[i]`, or `i` when `None`) by score
    /// descending, ties by ascending place id, keeping the first `k`.
    fn rank(&self, bests: &[PlaceBest], places: Option<&[usize]>, k: usize) -> Vec<PlaceScore> {
        let offset = |row: usize| self.hub.as_ref().map_or(0.0, |h| h.offsets[row]);
        let cosines: Vec<f32> = bests.iter().map(|&(s, row)| s + offset(row)).collect();
        let bests = self.hub_adjusted(bests);
        let bests = bests.as_ref();
        let place_of = |i: usize| places.map_or(i, |ps| ps[i]);
        let order_of = |a: &usize, b: &usize| {
            bests[*b]
                .0
                .total_cmp(&bests[*a].0)
                .then(place_of(*a).cmp(&place_of(*b)))
        };
        let mut order: Vec<usize> = (0..bests.len()).collect();
        let k = k.min(order.len());
        if k == 0 {
            return Vec::new();
        }
        if k < order.len() {
            order.select_nth_unstable_by(k - 1, order_of);
            order.truncate(k);
        }
        order.sort_unstable_by(order_of);
        order
            .into_iter()
            .map(|i| {
                let (score, row) = bests[i];
                PlaceScore {
                    place: self.place_ids[place_of(i)],
                    score,
                    cosine: cosines[i],
                    template: self.templates[row],
                }
            })
            .collect()
    }

    fn conclude(
        &self,
        bests: &[PlaceBest],
        places: Option<&[usize]>,
        top_k: usize,
        policy: &MatchPolicy,
    ) -> Recognition {
        if bests.is_empty() {
            return Recognition::empty_index();
        }
        let mut ranked = self.rank(bests, places, top_k.max(2));
        let best = ranked.first().copied();
        let decision = policy.decide_scores(
            best.map(|b| (b.cosine, b.score)),
            ranked.get(1).map(|r| r.score),
        );
        ranked.truncate(top_k);
        Recognition {
            decision,
            best,
            ranked,
        }
    }
}

/// The row [`IndexBuilder::add`] stores for `vector`: (near-)unit vectors bit-for-bit as given,
/// others renormalised (an all-zero vector stays zero). Callers that keep something derived from a
/// template, such as its compact projection, derive it from this form.
pub fn stored_form(vector: &[f32]) -> Cow<'_, [f32]> {
    let norm_sq = squared_norm(vector);
    if norm_sq > 0.0 && (norm_sq - 1.0).abs() > 1e-5 {
        let inv = 1.0 / norm_sq.sqrt();
        Cow::Owned(
            vector
                .iter()
                .map(|x| (f64::from(*x) * inv) as f32)
                .collect(),
        )
    } else {
        Cow::Borrowed(vector)
    }
}

fn squared_norm(v: &[f32]) -> f64 {
    v.iter().map(|x| f64::from(*x) * f64::from(*x)).sum()
}

/// A row or query of length `dim` with only finite values, or the error saying which it is not.
pub(crate) fn check_shape_and_finite(v: &[f32], dim: usize) -> Result<(), IndexError> {
    if v.len() != dim {
        return Err(IndexError::DimMismatch {
            expected: dim,
            got: v.len(),
        });
    }
    if let Some(position) = v.iter().position(|x| !x.is_finite()) {
        return Err(IndexError::NonFinite { position });
    }
    Ok(())
}

/// Validates a query of length `dim` and returns it at unit norm (borrowed when already unit).
pub(super) fn normalised_query(query: &[f32], dim: usize) -> Result<Cow<'_, [f32]>, IndexError> {
    if dim == 0 {
        return Err(IndexError::ZeroDim);
    }
    check_shape_and_finite(query, dim)?;
    let norm_sq = squared_norm(query);
    if norm_sq == 0.0 {
        return Err(IndexError::ZeroQuery);
    }
    if (norm_sq - 1.0).abs() <= 1e-5 {
        return Ok(Cow::Borrowed(query));
    }
    let inv = 1.0 / norm_sq.sqrt();
    Ok(Cow::Owned(
        query.iter().map(|x| (f64::from(*x) * inv) as f32).collect(),
    ))
}
