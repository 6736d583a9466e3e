//! Compact form of an index for the first stage of a two-stage search.
//!
//! Stage one must read far fewer bytes than the f32 rows, so each row is stored as a random
//! projection to a smaller dimension and/or as int8 with a per-row scale. Rows are compressed in
//! segments (one per frame of a sequence template, or the whole row), so that a burst of fewer
//! frames than a template holds is aligned in the compact space just as the exact scan aligns it. Descriptors such as HOG
//! are non-negative, so all their cosines crowd near a common high value and the projection error
//! would swamp the differences. Centering fixes that without changing the ranking:
//! `<q, x> = <q - m, x - m> + <m, x> + (<q, m> - |m|^2)`, where `m` is the mean row. The first
//! term is estimated from the compact rows (its error scales with the small `|q - m| |x - m|`),
//! the second is an exact per-row constant stored alongside, the third does not depend on `x`.
//!
//! The random projection is data-independent: a seeded very sparse random matrix (each output
//! coordinate sums about sqrt(d) randomly chosen input coordinates with random signs), scaled so
//! that inner products are preserved in expectation; the mean is then the only thing learned from
//! the data, recomputed whenever an index snapshot is built. The principal projection
//! ([`ProjectionBasis::Principal`]) is learned from the map as well, and loses less.

use std::borrow::Cow;
use std::ops::Range;
use std::sync::Arc;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::index::{IndexError, PlaceBest, RowScratch, ScanMode, TemplateIndex};
use super::inverted::InvertedLists;
use super::kernels::{dot, dot_i8_symmetric, dot_i8_symmetric_rows, dot_u4_i8_rows, pack_nibbles};
use super::principal::PrincipalBasis;
use super::rows::PlaceRows;

/// Which projection reduces a segment to `projection_dim` values.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum ProjectionBasis {
    /// The seeded very sparse random matrix of the module docs: data-independent, so it needs
    /// no map to be made ([`FrameProjector::new`]).
    #[default]
    Random,
    /// The map's own leading principal directions ([`super::principal`]), fitted on a sample
    /// of the centred segments ([`FrameProjector::fit`]); a direct build fits them afresh, the
    /// service's template cache keeps them while the map holds them.
    Principal,
}

/// Configuration of the compact first stage.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(default)]
pub struct CompactConfig {
    /// Random projection to this dimension (`None`: keep the full dimension).
    pub projection_dim: Option<usize>,
    /// Store compact rows as int8 with a per-row scale (4x fewer bytes than f32).
    pub int8: bool,
    /// Places passed from stage one to the exact re-ranking (at least 2, so that the margin test
    /// has a runner-up).
    pub shortlist: usize,
    /// Subtract the mean row before compressing (see the module docs); keeps rankings of
    /// non-negative descriptors intact.
    pub center: bool,
    /// Seed of the random projection (and of the principal fit's random start).
    pub seed: u64,
    /// The projection's directions: random (default) or the map's principal ones.
    pub basis: ProjectionBasis,
    /// Coarse-to-fine: first scan only the first `coarse_dim` projected dimensions of every
    /// compact row (stored apart, so the scan streams `coarse_dim / projection_dim` of the bytes),
    /// keep the `coarse_shortlist` best places, and score only those on the full compact rows.
    /// The prefix of a random projection is itself a random projection, so no extra projection is
    /// computed. Needs int8 rows and a projection larger than `coarse_dim`; used when the index has
    /// more places than `coarse_shortlist`. `None`: one compact stage.
    pub coarse_dim: Option<usize>,
    /// Places the coarse scan passes on (at least `shortlist`).
    pub coarse_shortlist: usize,
    /// Bits a coarse code keeps: 8 (the prefix of the int8 codes) or 4 (the prefix requantised
    /// to -7..=7 with a scale of its own, half the bytes the coarse scan reads; needs a
    /// `coarse_dim` that is a multiple of 64 and no inverted lists).
    pub coarse_bits: u8,
    /// Inverted lists in front of the coarse scan (`super::inverted`): single-frame queries read
    /// only the frames of the `ivf_probe` lists nearest to them instead of every frame's coarse
    /// prefix. Needs `coarse_dim`; in effect where the coarse scan is. 0: off.
    pub ivf_lists: usize,
    /// Lists a query reads (1..=`ivf_lists`).
    pub ivf_probe: usize,
}

impl Default for CompactConfig {
    /// 512-dimensional projection stored as int8, centered, shortlist of 50 places: for
    /// 4096-dimensional templates the compact rows are 32x smaller than the f32 rows.
    fn default() -> Self {
        CompactConfig {
            projection_dim: Some(512),
            int8: true,
            shortlist: 50,
            center: true,
            seed: 0x9e37_79b9_7f4a_7c15,
            basis: ProjectionBasis::Random,
            coarse_dim: None,
            coarse_shortlist: 1000,
            coarse_bits: 8,
            ivf_lists: 0,
            ivf_probe: 16,
        }
    }
}

impl CompactConfig {
    fn validate(&self) -> Result<(), IndexError> {
        if self.shortlist < 2 {
            return Err(IndexError::InvalidCompact(format!(
                "shortlist must be at least 2 (got {})",
                self.shortlist
            )));
        }
        if let Some(coarse) = self.coarse_dim {
            let below_projection = self
                .projection_dim
                .is_some_and(|p| coarse > 0 && coarse < p);
            if !self.int8 || !below_projection {
                return Err(IndexError::InvalidCompact(format!(
                    "coarse_dim {coarse} needs int8 rows and 0 < coarse_dim < projection_dim ({:?})",
                    self.projection_dim
                )));
            }
            if self.coarse_shortlist < self.shortlist {
                return Err(IndexError::InvalidCompact(format!(
                    "coarse_shortlist {} must be at least shortlist {}",
                    self.coarse_shortlist, self.shortlist
                )));
            }
            match self.coarse_bits {
                8 => {}
                4 if coarse % 64 == 0 && self.ivf_lists == 0 => {}
                bits => {
                    return Err(IndexError::InvalidCompact(format!(
                        "coarse_bits {bits}: 8, or 4 with a coarse_dim that is a multiple of 64 \
                         ({coarse}) and no inverted lists ({})",
                        self.ivf_lists
                    )))
                }
            }
        }
        if self.ivf_lists > 0
            && (self.coarse_dim.is_none() || self.ivf_probe == 0 || self.ivf_probe > self.ivf_lists)
        {
            return Err(IndexError::InvalidCompact(format!(
                "ivf_lists {} needs coarse_dim and 1 <= ivf_probe ({}) <= ivf_lists",
                self.ivf_lists, self.ivf_probe
            )));
        }
        match self.projection_dim {
            Some(0) => Err(IndexError::InvalidCompact(
                "projection_dim must be positive".into(),
            )),
            None if !self.int8 => Err(IndexError::InvalidCompact(
                "neither a projection nor int8: the compact form would be no smaller".into(),
            )),
            _ => Ok(()),
        }
    }
}

/// SplitMix64: tiny, seedable and stable across crate versions, so a seed always means the same
/// projection.
#[derive(Clone, Debug)]
pub(crate) struct SplitMix64(u64);

impl SplitMix64 {
    pub(crate) fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (n > 0); the modulo bias is below 2^-40 for any n used here.
    pub(crate) fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }

    /// Uniform in [0, 1).
    #[cfg(test)]
    pub(crate) fn unit_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Standard normal (Box-Muller).
    pub(crate) fn normal(&mut self) -> f32 {
        let u1 = ((self.next_u64() >> 11) as f64 + 1.0) / (1u64 << 53) as f64;
        let u2 = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }
}

/// Very sparse random projection, stored row-wise: output `r` is
/// `sum_k weights[r*nnz + k] * x[indices[r*nnz + k]]`.
#[derive(Clone, Debug)]
struct SparseProjection {
    out_dim: usize,
    nnz: usize,
    indices: Vec<u32>,
    weights: Vec<f32>,
}

impl SparseProjection {
    fn new(in_dim: usize, out_dim: usize, seed: u64) -> Self {
        let nnz = ((in_dim as f64).sqrt().ceil() as usize).clamp(1, in_dim);
        // E[(Px)_r (Py)_r] = nnz * w^2 * <x, y> / in_dim, so this w makes E[<Px, Py>] = <x, y>.
        let w = (in_dim as f64 / (nnz as f64 * out_dim as f64)).sqrt() as f32;
        let mut rng = SplitMix64::new(seed);
        let mut indices = Vec::with_capacity(out_dim * nnz);
        let mut weights = Vec::with_capacity(out_dim * nnz);
        for _ in 0..out_dim {
            let start = indices.len();
            for _ in 0..nnz {
                indices.push(rng.below(in_dim) as u32);
                weights.push(if rng.next_u64() & 1 == 0 { w } else { -w });
            }
            // Sorted gathers walk the input forwards, which the prefetcher likes.
            let mut pairs: Vec<(u32, f32)> = indices[start..]
                .iter()
                .copied()
                .zip(weights[start..].iter().copied())
                .collect();
            pairs.sort_by_key(|p| p.0);
            for (k, (i, wt)) in pairs.into_iter().enumerate() {
                indices[start + k] = i;
                weights[start + k] = wt;
            }
        }
        SparseProjection {
            out_dim,
            nnz,
            indices,
            weights,
        }
    }

    fn apply(&self, x: &[f32], out: &mut [f32]) {
        for (r, o) in out.iter_mut().enumerate().take(self.out_dim) {
            let span = r * self.nnz..(r + 1) * self.nnz;
            *o = self.indices[span.clone()]
                .iter()
                .zip(&self.weights[span])
                .map(|(&i, &w)| x.get(i as usize).map_or(0.0, |v| v * w))
                .sum();
        }
    }
}

/// The projection of a compact configuration, applied to template rows ahead of time: a caller
/// that keeps templates across index rebuilds (the service's template cache) projects each row
/// once and passes the results to
/// [`TemplateIndex::with_compact_frames_projected`](super::TemplateIndex::with_compact_frames_projected),
/// so rebuilding the compact form costs a subtraction and a quantisation per segment instead of a
/// projection.
///
/// A random projector follows from the configuration alone ([`FrameProjector::new`]). A principal
/// one is fitted on a map ([`FrameProjector::fit`]) and kept across builds for as long as it
/// still captures the map's variance about as well as when it was fitted
/// ([`FrameProjector::still_fits`]); the cached projections stay valid for that long.
#[derive(Clone, Debug)]
pub struct FrameProjector {
    projection_dim: usize,
    seed: u64,
    /// Whether a principal basis was fitted on centred segments.
    center: bool,
    frame_len: usize,
    projection: Projection,
    /// Subtracted from every projected frame: the projection of the map's mean when the basis
    /// was fitted (principal only; empty for random). It keeps the cached values near zero, so
    /// an int8 cache spends its 256 levels on what varies between frames.
    origin: Vec<f32>,
    /// Share of the centred variance of the map's check sample the directions captured when
    /// fitted (principal only).
    fitted_share: f32,
}

/// A principal basis is refitted once it captures this much less (relative) of the map's
/// centred variance than when it was fitted. The estimates' error is the variance left outside
/// the basis, so 2% less captured of, say, 60% leaves 0.43 instead of 0.40 outside: about 4%
/// more error, small next to what the random basis leaves, while a retrain that keeps the same
/// kind of frames never pays for a refit and a full re-projection.
pub const PRINCIPAL_REFIT_SHARE_DROP: f32 = 0.02;

impl FrameProjector {
    /// The random projector of `cfg` for frames of `frame_len`; `None` when `cfg` has no
    /// projection, `frame_len` is 0, or the basis is principal (see [`FrameProjector::fit`]).
    pub fn new(cfg: &CompactConfig, frame_len: usize) -> Option<Self> {
        if cfg.basis == ProjectionBasis::Principal {
            return None;
        }
        let projection_dim = cfg.projection_dim.filter(|&p| p > 0)?;
        (frame_len > 0).then(|| FrameProjector {
            projection_dim,
            seed: cfg.seed,
            center: cfg.center,
            frame_len,
            projection: Projection::Random(SparseProjection::new(
                frame_len,
                projection_dim,
                cfg.seed,
            )),
            origin: Vec::new(),
            fitted_share: 1.0,
        })
    }

    /// The projector of `cfg` for the `frame_len`-long frames of `index`: the random one, or
    /// the principal basis fitted on `index` exactly as a direct compact build fits it. `None`
    /// when `cfg` has no projection or `index` has no rows to fit on.
    pub fn fit(
        cfg: &CompactConfig,
        index: &TemplateIndex,
        frame_len: usize,
    ) -> Result<Option<Self>, IndexError> {
        if cfg.basis == ProjectionBasis::Random {
            return Ok(Self::new(cfg, frame_len));
        }
        let Some(projection_dim) = cfg.projection_dim.filter(|&p| p > 0) else {
            return Ok(None);
        };
        let Some(frames) = SegmentFrame::of(index, frame_len)? else {
            return Ok(None);
        };
        let mean = frames.unit_mean(index, cfg.center);
        let basis = fit_principal(index, &frames, mean.as_deref(), projection_dim, cfg.seed)?;
        let fitted_share = check_share(&basis, index, &frames, mean.as_deref());
        let mut origin = vec![0.0f32; projection_dim];
        if let Some(m) = &mean {
            basis.apply(m, &mut origin);
        }
        Ok(Some(FrameProjector {
            projection_dim,
            seed: cfg.seed,
            center: cfg.center,
            frame_len,
            projection: Projection::Principal(Arc::new(basis)),
            origin,
            fitted_share,
        }))
    }

    /// Whether this projector is the one `cfg` uses for frames of `frame_len` (a principal one:
    /// fitted with `cfg`'s dimension, seed and centering).
    pub fn matches(&self, cfg: &CompactConfig, frame_len: usize) -> bool {
        cfg.basis == self.basis()
            && cfg.projection_dim == Some(self.projection_dim)
            && cfg.seed == self.seed
            && frame_len == self.frame_len
            && (!self.is_principal() || cfg.center == self.center)
    }

    /// Whether a build of `index` with `cfg` may keep using this projector: it matches `cfg`,
    /// and, if principal, it still captures the map's centred variance within
    /// [`PRINCIPAL_REFIT_SHARE_DROP`] of what it captured when fitted.
    pub fn still_fits(
        &self,
        cfg: &CompactConfig,
        index: &TemplateIndex,
    ) -> Result<bool, IndexError> {
        if !self.matches(cfg, self.frame_len) {
            return Ok(false);
        }
        let Projection::Principal(basis) = &self.projection else {
            return Ok(true);
        };
        let Some(frames) = SegmentFrame::of(index, self.frame_len)? else {
            return Ok(true);
        };
        let mean = frames.unit_mean(index, self.center);
        let share = check_share(basis, index, &frames, mean.as_deref());
        Ok(share >= self.fitted_share * (1.0 - PRINCIPAL_REFIT_SHARE_DROP))
    }

    /// Whether the directions are the map's principal ones (fitted) rather than random.
    pub fn is_principal(&self) -> bool {
        matches!(self.projection, Projection::Principal(_))
    }

    fn basis(&self) -> ProjectionBasis {
        if self.is_principal() {
            ProjectionBasis::Principal
        } else {
            ProjectionBasis::Random
        }
    }

    /// The frame length it projects.
    pub fn frame_len(&self) -> usize {
        self.frame_len
    }

    /// Values per frame of [`FrameProjector::project`]'s output.
    pub fn projection_dim(&self) -> usize {
        self.projection_dim
    }

    /// The projection of every frame of `row` at unit-frame scale (`sqrt(f)` times the stored
    /// frame, f = frames in the row), less the origin of a principal basis: `f *
    /// projection_dim` values. A trailing partial frame is ignored.
    pub fn project(&self, row: &[f32]) -> Vec<f32> {
        self.project_rows(&[row]).pop().unwrap_or_default()
    }

    /// [`FrameProjector::project`] of each of `rows` (all of one length): a principal basis
    /// projects them in one matrix product, which reads its directions once for all of them.
    pub fn project_rows(&self, rows: &[&[f32]]) -> Vec<Vec<f32>> {
        let Some(first) = rows.first() else {
            return Vec::new();
        };
        let frames = first.len() / self.frame_len;
        let unit_scale = (frames.max(1) as f32).sqrt();
        let out_dim = self.projection_dim;
        match &self.projection {
            Projection::Random(projection) => {
                let mut scaled = vec![0.0f32; self.frame_len];
                rows.iter()
                    .map(|row| {
                        let mut out = vec![0.0f32; row.len() / self.frame_len * out_dim];
                        project_row_into(projection, row, unit_scale, &mut scaled, &mut out);
                        out
                    })
                    .collect()
            }
            Projection::Principal(basis) => {
                let used = frames * self.frame_len;
                let scaled: Vec<f32> = rows
                    .iter()
                    .flat_map(|row| row[..used].iter().map(|v| v * unit_scale))
                    .collect();
                let mut out = vec![0.0f32; rows.len() * frames * out_dim];
                basis.apply_rows(&scaled, &mut out);
                for frame in out.chunks_exact_mut(out_dim) {
                    for (o, c) in frame.iter_mut().zip(&self.origin) {
                        *o -= c;
                    }
                }
                out.chunks(frames * out_dim).map(<[f32]>::to_vec).collect()
            }
        }
    }
}

/// How an index's rows split into compact segments.
struct SegmentFrame {
    segment_len: usize,
    segments_per_row: usize,
    /// Segments in the index.
    segments: usize,
    /// `sqrt(segments_per_row)`: segments are compressed at the scale of a unit frame, so that
    /// the mean centers unit query frames as well as stored segments.
    unit_scale: f32,
}

impl SegmentFrame {
    /// The split of `index` into `segment_len`-long segments; `None` for an empty index.
    fn of(index: &TemplateIndex, segment_len: usize) -> Result<Option<Self>, IndexError> {
        let dim = index.dim();
        if dim == 0 {
            return Err(IndexError::ZeroDim);
        }
        if segment_len == 0 || dim % segment_len != 0 {
            return Err(IndexError::FrameLen {
                dim,
                frame_len: segment_len,
            });
        }
        let segments_per_row = dim / segment_len;
        let segments = index.len() * segments_per_row;
        Ok((segments > 0).then(|| SegmentFrame {
            segment_len,
            segments_per_row,
            segments,
            unit_scale: (segments_per_row as f32).sqrt(),
        }))
    }

    /// The mean unit-scale segment, when centering.
    fn unit_mean(&self, index: &TemplateIndex, center: bool) -> Option<Vec<f32>> {
        center.then(|| {
            mean_segment(index, self.segment_len, self.segments)
                .into_iter()
                .map(|x| x * self.unit_scale)
                .collect()
        })
    }

    /// `n` centred unit-scale segments spread evenly over the index, row-major; `offset` (in
    /// halves of the spacing, 0 or 1) moves the whole sample, so that two samples of the same
    /// map share no segment once it holds `2 n` of them.
    fn sample(
        &self,
        index: &TemplateIndex,
        mean: Option<&[f32]>,
        n: usize,
        offset: usize,
    ) -> Vec<f32> {
        let segment_len = self.segment_len;
        let mut sample = vec![0.0f32; n * segment_len];
        sample
            .par_chunks_mut(segment_len)
            .enumerate()
            .for_each(|(i, out)| {
                let s = ((2 * i + offset) * self.segments / (2 * n)).min(self.segments - 1);
                let (r, j) = (s / self.segments_per_row, s % self.segments_per_row);
                let row = index.row_unchecked(r).to_f32();
                unit_centred_into(
                    &row[j * segment_len..(j + 1) * segment_len],
                    self.unit_scale,
                    mean,
                    out,
                );
            });
        sample
    }
}

/// Share of the centred variance of the check sample (the segments between those a fit samples)
/// that `basis` captures.
fn check_share(
    basis: &PrincipalBasis,
    index: &TemplateIndex,
    frames: &SegmentFrame,
    mean: Option<&[f32]>,
) -> f32 {
    let n = frames.segments.min(PRINCIPAL_SAMPLE);
    let sample = frames.sample(index, mean, n, 1);
    let (in_dim, out_dim) = (basis.in_dim(), basis.out_dim());
    let (captured, total) = sample
        .par_chunks(PRINCIPAL_CHUNK_ROWS * in_dim)
        .map(|x| {
            let mut y = vec![0.0f32; x.len() / in_dim * out_dim];
            basis.apply_rows(x, &mut y);
            (f64::from(dot(&y, &y)), f64::from(dot(x, x)))
        })
        .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
    if total > 0.0 {
        (captured / total) as f32
    } else {
        1.0
    }
}

/// The uncentered projection of every `segment_len`-long segment of every row of `index` at
/// unit-frame scale (`sqrt(segments_per_row)` times the stored segment), `out_dim` values per
/// segment. Both the template cache ([`FrameProjector`]) and a direct compact build project
/// through [`project_row_into`], so the two give the same compact rows.
fn project_segments(
    projection: &SparseProjection,
    index: &TemplateIndex,
    segment_len: usize,
    segments_per_row: usize,
) -> Vec<f32> {
    let unit_scale = (segments_per_row as f32).sqrt();
    let mut out = vec![0.0f32; index.len() * segments_per_row * projection.out_dim];
    out.par_chunks_mut(projection.out_dim * segments_per_row)
        .enumerate()
        .for_each_init(
            || vec![0.0f32; segment_len],
            |scaled, (r, projected)| {
                let row = index.row_unchecked(r).to_f32();
                project_row_into(projection, &row, unit_scale, scaled, projected);
            },
        );
    out
}

/// Where a compact build reads each segment's values from.
enum SegmentSource<'a> {
    /// Uncentered projections, and the projected mean to subtract.
    Projected {
        rows: Projections<'a>,
        mean: Vec<f32>,
    },
    /// The index rows, reduced one segment at a time by [`CompactIndex::reduce_into`] (no
    /// projection; a principal build projects chunks of rows instead, see
    /// [`principal_segments_into`]).
    Raw,
}

/// Uncentered projections of an index's rows: computed for the build, by row, or kept by the
/// caller, one block per place.
enum Projections<'a> {
    Rows(Vec<&'a [f32]>),
    Blocks(&'a [Arc<PlaceRows>]),
}

/// Projects every `scaled.len()`-long segment of `row`, times `unit_scale`, into the
/// `out_dim`-long chunks of `out` (a trailing partial segment is ignored).
fn project_row_into(
    projection: &SparseProjection,
    row: &[f32],
    unit_scale: f32,
    scaled: &mut [f32],
    out: &mut [f32],
) {
    let segment_len = scaled.len();
    for (segment, o) in row
        .chunks_exact(segment_len)
        .zip(out.chunks_exact_mut(projection.out_dim))
    {
        for (d, x) in scaled.iter_mut().zip(segment) {
            *d = x * unit_scale;
        }
        projection.apply(scaled, o);
    }
}

/// The projection of a built compact form.
#[derive(Clone, Debug)]
enum Projection {
    Random(SparseProjection),
    Principal(Arc<PrincipalBasis>),
}

impl Projection {
    fn apply(&self, x: &[f32], out: &mut [f32]) {
        match self {
            Projection::Random(p) => p.apply(x, out),
            Projection::Principal(p) => p.apply(x, out),
        }
    }
}

/// Segments a principal build samples to fit its basis: four times the default 512 directions,
/// spread evenly over the index. The fit's cost grows linearly with it; it is the cap, so that
/// fitting does not grow with the map (the measured recall, docs/eval, used this value).
const PRINCIPAL_SAMPLE: usize = 2048;

/// Rows a principal build projects in one matrix product.
const PRINCIPAL_CHUNK_ROWS: usize = 64;

/// The principal basis of `out_dim` directions for the unit-scale (and, with `mean`, centred)
/// segments of `index`, fitted on [`PRINCIPAL_SAMPLE`] of them at most.
fn fit_principal(
    index: &TemplateIndex,
    frames: &SegmentFrame,
    mean: Option<&[f32]>,
    out_dim: usize,
    seed: u64,
) -> Result<PrincipalBasis, IndexError> {
    let n = frames.segments.min(PRINCIPAL_SAMPLE);
    let sample = frames.sample(index, mean, n, 0);
    PrincipalBasis::fit(&sample, frames.segment_len, out_dim, seed)
        .map_err(|e| IndexError::InvalidCompact(format!("principal basis: {e}")))
}

/// `out = unit_scale * segment - mean` (no mean: just the scaling).
fn unit_centred_into(segment: &[f32], unit_scale: f32, mean: Option<&[f32]>, out: &mut [f32]) {
    match mean {
        Some(m) => {
            for ((o, v), m) in out.iter_mut().zip(segment).zip(m) {
                *o = v * unit_scale - m;
            }
        }
        None => {
            for (o, v) in out.iter_mut().zip(segment) {
                *o = v * unit_scale;
            }
        }
    }
}

/// Projects every centred unit-scale segment of `index` through `basis`, one matrix product per
/// [`PRINCIPAL_CHUNK_ROWS`] rows (chunks in parallel), and stores each segment's values in its
/// `cdim`-long chunk of `out` with `store`, which returns the segment's scale.
fn principal_segments_into<T: Send>(
    index: &TemplateIndex,
    basis: &PrincipalBasis,
    unit_scale: f32,
    mean: Option<&[f32]>,
    segments_per_row: usize,
    out: &mut [T],
    store: impl Fn(&[f32], &mut [T]) -> f32 + Sync,
) -> Vec<f32> {
    let (segment_len, cdim) = (basis.in_dim(), basis.out_dim());
    let per_chunk = PRINCIPAL_CHUNK_ROWS * segments_per_row;
    out.par_chunks_mut(per_chunk * cdim)
        .enumerate()
        .map(|(c, out)| {
            let first_row = c * PRINCIPAL_CHUNK_ROWS;
            let n = out.len() / cdim;
            let mut x = vec![0.0f32; n * segment_len];
            for (k, segments) in x.chunks_mut(segments_per_row * segment_len).enumerate() {
                let row = index.row_unchecked(first_row + k).to_f32();
                for (values, segment) in row
                    .chunks_exact(segment_len)
                    .zip(segments.chunks_exact_mut(segment_len))
                {
                    unit_centred_into(values, unit_scale, mean, segment);
                }
            }
            let mut y = vec![0.0f32; n * cdim];
            basis.apply_rows(&x, &mut y);
            y.chunks_exact(cdim)
                .zip(out.chunks_exact_mut(cdim))
                .map(|(values, stored)| store(values, stored))
                .collect::<Vec<f32>>()
        })
        .collect::<Vec<Vec<f32>>>()
        .concat()
}

#[derive(Clone, Debug)]
enum CompactRows {
    F32(Vec<f32>),
    I8 { codes: Vec<i8>, scales: Vec<f32> },
}

/// The compact form: one compressed row per *segment* of the owning index's rows. A segment is
/// `segment_len` consecutive values of a row (one frame of a sequence template, or the whole
/// row), so a burst of fewer frames than a template holds can be aligned in the compact space.
#[derive(Clone, Debug)]
pub(crate) struct CompactIndex {
    cfg: CompactConfig,
    segment_len: usize,
    /// Segments per template row (`dim / segment_len`).
    segments_per_row: usize,
    /// Compressed dimension of one segment.
    cdim: usize,
    /// Mean of the unit-scale segments `sqrt(f) * s` (f = segments per row).
    mean: Option<Vec<f32>>,
    /// `<m, sqrt(f) * s>` per segment (zeros without centering).
    segment_offsets: Vec<f32>,
    projection: Option<Projection>,
    rows: CompactRows,
    /// The first `coarse_dim` codes of every int8 segment, contiguous (see
    /// [`CompactConfig::coarse_dim`]); empty without a coarse stage.
    coarse_codes: Vec<i8>,
    /// With 4-bit coarse codes ([`CompactConfig::coarse_bits`]) in place of `coarse_codes`: each
    /// segment's prefix as values `code + 8` packed two a byte ([`pack_nibbles`]), and its scale.
    coarse_nibbles: Vec<u8>,
    coarse_scales: Vec<f32>,
    /// The coarse codes grouped into lists ([`CompactConfig::ivf_lists`]).
    inverted: Option<InvertedLists>,
}

/// The codes a scan stage scores: `dim` codes a stored segment (all of a segment's codes, or the
/// coarse prefix), against the first `dim` codes of each query segment.
#[derive(Clone, Copy)]
struct ScanStage<'a> {
    codes: StageCodes<'a>,
    dim: usize,
    /// Per stored segment.
    scales: &'a [f32],
    query: &'a [i8],
    /// Distance between two query segments' codes in `query`.
    query_stride: usize,
    query_scales: &'a [f32],
    /// What the prefix's inner product is multiplied by to estimate the whole one (1 for all).
    widen: f32,
}

impl<'a> ScanStage<'a> {
    /// The full compact rows: every one of a segment's `cdim` int8 codes.
    fn full_rows(
        codes: &'a [i8],
        scales: &'a [f32],
        query: &'a [i8],
        query_scales: &'a [f32],
        cdim: usize,
    ) -> Self {
        ScanStage {
            codes: StageCodes::I8(codes),
            dim: cdim,
            scales,
            query,
            query_stride: cdim,
            query_scales,
            widen: 1.0,
        }
    }
}

/// How a stage stores its codes.
#[derive(Clone, Copy)]
enum StageCodes<'a> {
    /// `dim` int8 codes a segment.
    I8(&'a [i8]),
    /// `dim` 4-bit values `code + 8` a segment, packed ([`pack_nibbles`]); `query_sums[j]` is the
    /// sum of query segment `j`'s first `dim` codes, which the offset of 8 adds 8 times.
    U4 {
        packed: &'a [u8],
        query_sums: &'a [i32],
    },
}

/// The segments of a query in the compact space, with the weight that turns their summed
/// estimates into the score being approximated.
struct CompactQuery {
    segments: usize,
    /// Per query segment: its x-independent constant (see the module docs).
    constants: Vec<f32>,
    weight: f32,
    codes: QueryCodes,
}

enum QueryCodes {
    F32(Vec<f32>),
    I8 { codes: Vec<i8>, scales: Vec<f32> },
}

impl CompactIndex {
    pub(crate) fn config(&self) -> CompactConfig {
        self.cfg
    }

    pub(crate) fn segment_len(&self) -> usize {
        self.segment_len
    }

    pub(crate) fn bytes(&self) -> usize {
        let rows = match &self.rows {
            CompactRows::F32(v) => std::mem::size_of_val(v.as_slice()),
            CompactRows::I8 { codes, scales } => {
                codes.len() + std::mem::size_of_val(scales.as_slice())
            }
        };
        rows + self.coarse_codes.len()
            + self.coarse_nibbles.len()
            + std::mem::size_of_val(self.coarse_scales.as_slice())
            + std::mem::size_of_val(self.segment_offsets.as_slice())
            + self.inverted.as_ref().map_or(0, InvertedLists::bytes)
    }

    /// Compresses every `segment_len`-long segment of every row of `index`. `projected`, if
    /// given, holds [`FrameProjector::project`] of each row in index order, made by the given
    /// projector (which must match `cfg`), so the projection (the costly part) is not
    /// recomputed: by linearity `P(t - m) = Pt - Pm`.
    pub(crate) fn build(
        index: &TemplateIndex,
        cfg: CompactConfig,
        segment_len: usize,
        projected: Option<(&FrameProjector, &[Arc<PlaceRows>])>,
    ) -> Result<Self, IndexError> {
        cfg.validate()?;
        let dim = index.dim();
        // An empty index still gets an (empty) compact form, so split it by hand.
        let frames = SegmentFrame::of(index, segment_len)?.unwrap_or(SegmentFrame {
            segment_len,
            segments_per_row: dim / segment_len,
            segments: 0,
            unit_scale: ((dim / segment_len) as f32).sqrt(),
        });
        let (segments_per_row, segments, unit_scale) =
            (frames.segments_per_row, frames.segments, frames.unit_scale);
        let rows = index.len();
        let mean = frames.unit_mean(index, cfg.center && segments > 0);
        let segment_offsets: Vec<f32> = match &mean {
            Some(m) => (0..rows)
                .into_par_iter()
                .flat_map_iter(|r| {
                    let mut dots = Vec::with_capacity(segments_per_row);
                    index.row_unchecked(r).segment_dots(m, &mut dots);
                    dots.into_iter().map(|d| d * unit_scale)
                })
                .collect(),
            None => vec![0.0; segments],
        };
        let given = match (cfg.projection_dim, projected) {
            (Some(_), Some((projector, blocks))) => {
                if !projector.matches(&cfg, segment_len) {
                    return Err(IndexError::InvalidCompact(
                        "the precomputed projections were made by another projection".into(),
                    ));
                }
                Some((projector, blocks))
            }
            _ => None,
        };
        let projection = match (given, cfg.projection_dim, cfg.basis) {
            (Some((projector, _)), _, _) => Some(projector.projection.clone()),
            (None, Some(p), ProjectionBasis::Random) => Some(Projection::Random(
                SparseProjection::new(segment_len, p, cfg.seed),
            )),
            (None, Some(p), ProjectionBasis::Principal) => Some(Projection::Principal(Arc::new(
                fit_principal(index, &frames, mean.as_deref(), p, cfg.seed)?,
            ))),
            (None, None, _) => None,
        };
        let cdim = cfg.projection_dim.unwrap_or(segment_len);
        let mut compact = CompactIndex {
            cfg,
            segment_len,
            segments_per_row,
            cdim,
            mean,
            segment_offsets,
            projection,
            rows: CompactRows::F32(Vec::new()),
            coarse_codes: Vec::new(),
            coarse_nibbles: Vec::new(),
            coarse_scales: Vec::new(),
            inverted: None,
        };
        // Each segment's compressed values are made and quantised one at a time, so a build
        // holds no f32 copy of every compressed segment (2.5 GB at 100,000 places).
        let computed;
        let source = match (&compact.projection, given) {
            (Some(projection), Some((projector, blocks))) => {
                let row_values = segments_per_row * cdim;
                let fits = blocks.len() == index.places()
                    && blocks.iter().enumerate().all(|(p, block)| {
                        block.dim() == row_values && block.len() == index.place_rows(p).len()
                    });
                if !fits {
                    return Err(IndexError::InvalidCompact(format!(
                        "precomputed projections of {} places for {} places of {rows} rows of \
                         {row_values} values",
                        blocks.len(),
                        index.places()
                    )));
                }
                // P(t - m) = (Pt - o) - (Pm - o), o the origin the cached values are taken from.
                let mut projected_mean = vec![0.0f32; cdim];
                if let Some(m) = &compact.mean {
                    projection.apply(m, &mut projected_mean);
                }
                for (b, o) in projected_mean.iter_mut().zip(&projector.origin) {
                    *b -= o;
                }
                SegmentSource::Projected {
                    rows: Projections::Blocks(blocks),
                    mean: projected_mean,
                }
            }
            (Some(Projection::Random(projection)), None) => {
                computed = project_segments(projection, index, segment_len, segments_per_row);
                // P(t - m) = Pt - Pm: centering after the projection costs one projection.
                let mut projected_mean = vec![0.0f32; cdim];
                if let Some(m) = &compact.mean {
                    projection.apply(m, &mut projected_mean);
                }
                SegmentSource::Projected {
                    rows: Projections::Rows(computed.chunks(segments_per_row * cdim).collect()),
                    mean: projected_mean,
                }
            }
            (Some(Projection::Principal(_)), None) | (None, _) => SegmentSource::Raw,
        };
        let fill = |segment: usize, out: &mut [f32]| {
            let (r, j) = (segment / segments_per_row, segment % segments_per_row);
            match &source {
                SegmentSource::Projected { rows, mean } => {
                    match rows {
                        Projections::Rows(rows) => {
                            out.copy_from_slice(&rows[r][j * cdim..(j + 1) * cdim]);
                        }
                        Projections::Blocks(blocks) => {
                            let (p, i) = index.place_and_offset(r);
                            blocks[p].read_into(i, j * cdim, out);
                        }
                    }
                    for (o, b) in out.iter_mut().zip(mean) {
                        *o -= b;
                    }
                }
                SegmentSource::Raw => {
                    let row = index.row_unchecked(r).to_f32();
                    let values = &row[j * segment_len..(j + 1) * segment_len];
                    compact.reduce_into(values, unit_scale, out);
                }
            }
        };
        // A principal build without cached projections projects chunks of rows densely.
        let principal = match (&compact.projection, &source) {
            (Some(Projection::Principal(basis)), SegmentSource::Raw) => Some(basis.as_ref()),
            _ => None,
        };
        compact.rows = if cfg.int8 {
            let mut codes = vec![0i8; segments * cdim];
            let scales: Vec<f32> = match principal {
                Some(basis) => principal_segments_into(
                    index,
                    basis,
                    unit_scale,
                    compact.mean.as_deref(),
                    segments_per_row,
                    &mut codes,
                    quantise_into,
                ),
                None => codes
                    .par_chunks_mut(cdim)
                    .enumerate()
                    .map_init(
                        || vec![0.0f32; cdim],
                        |values, (segment, c)| {
                            fill(segment, values);
                            quantise_into(values, c)
                        },
                    )
                    .collect(),
            };
            if let (Some(coarse), 4) = (cfg.coarse_dim, cfg.coarse_bits) {
                let mut nibbles = vec![0u8; segments * coarse / 2];
                compact.coarse_scales = nibbles
                    .par_chunks_mut(coarse / 2)
                    .zip(codes.par_chunks(cdim))
                    .zip(scales.par_iter())
                    .map_init(
                        || vec![0u8; coarse],
                        |values, ((packed, codes), &scale)| {
                            let scale = requantise_to_4_bits(&codes[..coarse], scale, values);
                            pack_nibbles(values, packed);
                            scale
                        },
                    )
                    .collect();
                compact.coarse_nibbles = nibbles;
            } else if let Some(coarse) = cfg.coarse_dim {
                compact.coarse_codes = codes
                    .chunks_exact(cdim)
                    .flat_map(|c| c[..coarse].iter().copied())
                    .collect();
                if cfg.ivf_lists > 0 && !compact.coarse_codes.is_empty() {
                    compact.inverted = Some(InvertedLists::build(
                        &compact.coarse_codes,
                        coarse,
                        cfg.ivf_lists,
                        cfg.seed,
                    )?);
                }
            }
            CompactRows::I8 { codes, scales }
        } else {
            let mut reduced = vec![0.0f32; segments * cdim];
            match principal {
                Some(basis) => {
                    principal_segments_into(
                        index,
                        basis,
                        unit_scale,
                        compact.mean.as_deref(),
                        segments_per_row,
                        &mut reduced,
                        |values, out| {
                            out.copy_from_slice(values);
                            1.0
                        },
                    );
                }
                None => reduced
                    .par_chunks_mut(cdim)
                    .enumerate()
                    .for_each(|(segment, out)| fill(segment, out)),
            }
            CompactRows::F32(reduced)
        };
        Ok(compact)
    }

    /// Scales by `factor`, centers (if configured) and projects (if configured) one segment.
    fn reduce_into(&self, x: &[f32], factor: f32, out: &mut [f32]) {
        let centered: Cow<'_, [f32]> = if self.mean.is_none() && factor == 1.0 {
            Cow::Borrowed(x)
        } else {
            let mut v = vec![0.0f32; x.len()];
            unit_centred_into(x, factor, self.mean.as_deref(), &mut v);
            Cow::Owned(v)
        };
        match &self.projection {
            Some(p) => p.apply(&centered, out),
            None => out.copy_from_slice(&centered[..out.len()]),
        }
    }

    /// Compresses `query` (a whole number of segments, each brought to unit-frame scale by
    /// `factor`) whose score is `weight` times the sum of the unit-scale segment inner products.
    fn compress_query(&self, query: &[f32], factor: f32, weight: f32) -> CompactQuery {
        let segments = query.len() / self.segment_len;
        let mut reduced = vec![0.0f32; segments * self.cdim];
        let mut constants = Vec::with_capacity(segments);
        let mean_sq = self.mean.as_ref().map_or(0.0, |m| dot(m, m));
        for (segment, out) in query
            .chunks_exact(self.segment_len)
            .zip(reduced.chunks_exact_mut(self.cdim))
        {
            self.reduce_into(segment, factor, out);
            // The x-independent part of the decomposition, so estimates approximate real cosines.
            constants.push(
                self.mean
                    .as_ref()
                    .map_or(0.0, |m| dot(segment, m) * factor - mean_sq),
            );
        }
        let codes = if self.cfg.int8 {
            let mut codes = vec![0i8; reduced.len()];
            let scales = codes
                .chunks_exact_mut(self.cdim)
                .zip(reduced.chunks_exact(self.cdim))
                .map(|(c, v)| quantise_into(v, c))
                .collect();
            QueryCodes::I8 { codes, scales }
        } else {
            QueryCodes::F32(reduced)
        };
        CompactQuery {
            segments,
            constants,
            weight,
            codes,
        }
    }

    /// Approximate score of template row `row`: the best alignment of the query's segments,
    /// where `raw(j, s)` estimates the centered inner product of query segment `j` with stored
    /// segment `s` (generic, so each storage kind gets its own inlined loop).
    #[inline]
    /// [`Self::estimate_row`], or `-inf` for a row that is `held_out`.
    fn estimate_kept_row<H: Fn(usize) -> bool, R: Fn(usize, usize) -> f32>(
        &self,
        q: &CompactQuery,
        row: usize,
        held_out: &H,
        raw: &R,
    ) -> f32 {
        if held_out(row) {
            f32::NEG_INFINITY
        } else {
            self.estimate_row(q, row, raw)
        }
    }

    fn estimate_row<R: Fn(usize, usize) -> f32>(
        &self,
        q: &CompactQuery,
        row: usize,
        raw: R,
    ) -> f32 {
        let first = row * self.segments_per_row;
        let mut best = f32::NEG_INFINITY;
        for offset in 0..=self.segments_per_row - q.segments {
            let mut total = 0.0f32;
            for j in 0..q.segments {
                let s = first + offset + j;
                total += raw(j, s) + self.segment_offsets[s] + q.constants[j];
            }
            best = best.max(total * q.weight);
        }
        best
    }

    /// Every row of `rows` scored as [`Self::estimate_kept_row`] scores it on the int8 or 4-bit
    /// codes of `stage`, bit for bit, with each query segment's dots against all the rows'
    /// segments taken in one kernel call (`dots` is scratch; `out` gets one score a row).
    fn estimate_rows_quantised<H: Fn(usize) -> bool>(
        &self,
        q: &CompactQuery,
        rows: Range<usize>,
        held_out: &H,
        stage: &ScanStage<'_>,
        dots: &mut Vec<i32>,
        out: &mut Vec<f32>,
    ) {
        let spr = self.segments_per_row;
        let (first, last) = (rows.start * spr, rows.end * spr);
        let n = last - first;
        let dim = stage.dim;
        dots.clear();
        dots.resize(q.segments * n, 0);
        for (j, dots) in dots.chunks_exact_mut(n.max(1)).enumerate().take(q.segments) {
            let query = &stage.query[j * stage.query_stride..j * stage.query_stride + dim];
            match stage.codes {
                StageCodes::I8(codes) => {
                    dot_i8_symmetric_rows(&codes[first * dim..last * dim], query, dots)
                }
                StageCodes::U4 { packed, query_sums } => {
                    dot_u4_i8_rows(&packed[first * dim / 2..last * dim / 2], query, dots);
                    let offset = 8 * query_sums[j];
                    dots.iter_mut().for_each(|d| *d -= offset);
                }
            }
        }
        out.clear();
        if q.segments == 1 {
            // The one-frame query of every AR request: `estimate_row`'s sum over one segment,
            // written over slices so the loop carries no index checks.
            let (query_scale, constant) = (stage.query_scales[0], q.constants[0]);
            let per_row = dots[..n]
                .chunks_exact(spr)
                .zip(stage.scales[first..last].chunks_exact(spr))
                .zip(self.segment_offsets[first..last].chunks_exact(spr));
            out.extend(rows.zip(per_row).map(|(row, ((dots, scales), offsets))| {
                if held_out(row) {
                    return f32::NEG_INFINITY;
                }
                let mut best = f32::NEG_INFINITY;
                for ((&d, &scale), &offset) in dots.iter().zip(scales).zip(offsets) {
                    let raw = d as f32 * scale * query_scale * stage.widen;
                    let total = 0.0f32 + (raw + offset + constant);
                    best = best.max(total * q.weight);
                }
                best
            }));
            return;
        }
        out.extend(rows.map(|row| {
            if held_out(row) {
                return f32::NEG_INFINITY;
            }
            // The arithmetic of `estimate_row` with `raw` as the coarse and full closures had it.
            let raw = |j: usize, s: usize| {
                dots[j * n + s - first] as f32
                    * stage.scales[s]
                    * stage.query_scales[j]
                    * stage.widen
            };
            self.estimate_row(q, row, raw)
        }));
    }

    /// Shortlist for a full-length (unit) query: its segments at offset 0 estimate
    /// `<query, row> = sum_j <q_j, s_j> = (1/f) sum_j <sqrt(f) q_j, sqrt(f) s_j>`.
    pub(crate) fn shortlist<H: Fn(usize) -> bool + Sync>(
        &self,
        index: &TemplateIndex,
        query: &[f32],
        mode: ScanMode,
        held_out: H,
    ) -> Vec<usize> {
        let f = self.segments_per_row as f32;
        let q = self.compress_query(query, f.sqrt(), 1.0 / f);
        self.shortlist_compressed(index, &q, mode, held_out)
    }

    /// Shortlist for a burst of `k <= segments_per_row` unit frames of `segment_len`
    /// (concatenated): estimates the best-alignment score of
    /// [`best_alignment`](super::alignment::best_alignment), the mean over the burst of the
    /// cosines of query frame and unit-scale stored frame.
    pub(crate) fn shortlist_burst<H: Fn(usize) -> bool + Sync>(
        &self,
        index: &TemplateIndex,
        burst: &[f32],
        mode: ScanMode,
        held_out: H,
    ) -> Vec<usize> {
        let k = burst.len() / self.segment_len;
        let q = self.compress_query(burst, 1.0, 1.0 / k.max(1) as f32);
        self.shortlist_compressed(index, &q, mode, held_out)
    }

    /// Approximate score of every row not `held_out`, maximised per place; returns the place
    /// indices of the `shortlist` best places. Queries hold out nothing (`|_| false`, which
    /// compiles away); leave-one-out calibration holds out the rows of the query's condition.
    fn shortlist_compressed<H: Fn(usize) -> bool + Sync>(
        &self,
        index: &TemplateIndex,
        q: &CompactQuery,
        mode: ScanMode,
        held_out: H,
    ) -> Vec<usize> {
        if q.segments == 0 || q.segments > self.segments_per_row {
            return Vec::new();
        }
        let cdim = self.cdim;
        let bests: Vec<PlaceBest> = match (&self.rows, &q.codes) {
            (
                CompactRows::I8 { codes, scales },
                QueryCodes::I8 {
                    codes: qc,
                    scales: qs,
                },
            ) => {
                let full = ScanStage::full_rows(codes, scales, qc, qs, cdim);
                let score_full = |rows: Range<usize>, dots: &mut Vec<i32>, out: &mut Vec<f32>| {
                    self.estimate_rows_quantised(q, rows, &held_out, &full, dots, out)
                };
                match self.cfg.coarse_dim {
                    Some(c) if index.places() > self.cfg.coarse_shortlist => {
                        // A prefix of c of the cdim random dimensions estimates c/cdim of the
                        // inner product; the leading c principal ones estimate all of it, less
                        // what the segments hold outside them.
                        let widen = match &self.projection {
                            Some(Projection::Principal(_)) => 1.0,
                            _ => cdim as f32 / c as f32,
                        };
                        let candidates = match &self.inverted {
                            Some(lists) if q.segments == 1 => {
                                let coarse = |j: usize, s: usize| {
                                    let d = dot_i8_symmetric(
                                        &self.coarse_codes[s * c..(s + 1) * c],
                                        &qc[j * cdim..j * cdim + c],
                                    );
                                    d as f32 * scales[s] * qs[j] * widen
                                };
                                self.probed_places(index, lists, q, &held_out, &coarse, &qc[..c])
                            }
                            _ => {
                                // Only 4-bit codes need the query's prefix sums (their offset).
                                let query_sums: Vec<i32> = if self.coarse_nibbles.is_empty() {
                                    Vec::new()
                                } else {
                                    (0..q.segments)
                                        .map(|j| {
                                            qc[j * cdim..j * cdim + c]
                                                .iter()
                                                .map(|&v| i32::from(v))
                                                .sum()
                                        })
                                        .collect()
                                };
                                let coarse = if self.coarse_nibbles.is_empty() {
                                    ScanStage {
                                        codes: StageCodes::I8(&self.coarse_codes),
                                        dim: c,
                                        widen,
                                        ..full
                                    }
                                } else {
                                    ScanStage {
                                        codes: StageCodes::U4 {
                                            packed: &self.coarse_nibbles,
                                            query_sums: &query_sums,
                                        },
                                        dim: c,
                                        scales: &self.coarse_scales,
                                        widen,
                                        ..full
                                    }
                                };
                                let coarse_bests =
                                    index.best_per_place_batched(mode, c + 8, |rows, dots, out| {
                                        self.estimate_rows_quantised(
                                            q, rows, &held_out, &coarse, dots, out,
                                        )
                                    });
                                top_places(&coarse_bests, self.cfg.coarse_shortlist)
                            }
                        };
                        let fine: Vec<PlaceBest> = candidates
                            .par_iter()
                            .with_min_len(64)
                            .map_init(RowScratch::default, |scratch, &p| {
                                index.place_best_of_rows(p, scratch, &score_full)
                            })
                            .collect();
                        return top_places(&fine, self.cfg.shortlist)
                            .into_iter()
                            .map(|i| candidates[i])
                            .collect();
                    }
                    _ => index.best_per_place_batched(mode, cdim + 8, score_full),
                }
            }
            (CompactRows::F32(rows), QueryCodes::F32(qv)) => {
                let raw = |j: usize, s: usize| {
                    dot(
                        &rows[s * cdim..(s + 1) * cdim],
                        &qv[j * cdim..(j + 1) * cdim],
                    )
                };
                index.best_per_place(mode, cdim * 4 + 4, |r| {
                    self.estimate_kept_row(q, r, &held_out, &raw)
                })
            }
            // Rows and query are compressed by the same config, so the kinds always match.
            _ => return Vec::new(),
        };
        top_places(&bests, self.cfg.shortlist)
    }
}

impl CompactIndex {
    /// The coarse shortlist of a one-frame query from the inverted lists: every frame in the
    /// probed lists is scored as the coarse scan scores it (its row's estimate at that frame's
    /// offset, hub-corrected), maximised per place; the `coarse_shortlist` best places found.
    fn probed_places<H: Fn(usize) -> bool, R: Fn(usize, usize) -> f32>(
        &self,
        index: &TemplateIndex,
        lists: &InvertedLists,
        q: &CompactQuery,
        held_out: &H,
        coarse: &R,
        query_codes: &[i8],
    ) -> Vec<usize> {
        let mut best = vec![f32::NEG_INFINITY; index.places()];
        let mut touched = Vec::new();
        for l in lists.probe(query_codes, self.cfg.ivf_probe) {
            for &s in lists.list(l) {
                let s = s as usize;
                let row = s / self.segments_per_row;
                if held_out(row) {
                    continue;
                }
                let estimate = (coarse(0, s) + self.segment_offsets[s] + q.constants[0]) * q.weight;
                let score = estimate - index.hub_offset(row);
                let (p, _) = index.place_and_offset(row);
                if best[p] == f32::NEG_INFINITY {
                    touched.push(p);
                }
                if score > best[p] {
                    best[p] = score;
                }
            }
        }
        let found: Vec<PlaceBest> = touched.iter().map(|&p| (best[p], p)).collect();
        top_places(&found, self.cfg.coarse_shortlist)
            .into_iter()
            .map(|i| touched[i])
            .collect()
    }
}

/// Indices of the `n` best entries of `bests` (ties: smaller index first), in no particular order.
fn top_places(bests: &[PlaceBest], n: usize) -> Vec<usize> {
    let n = n.min(bests.len());
    let mut order: Vec<usize> = (0..bests.len()).collect();
    let by_score = |a: &usize, b: &usize| bests[*b].0.total_cmp(&bests[*a].0).then(a.cmp(b));
    if n > 0 && n < order.len() {
        order.select_nth_unstable_by(n - 1, by_score);
    }
    order.truncate(n);
    order
}

/// Mean of the `rows` consecutive `dim`-long rows of `data` (f64 accumulation: millions of rows
/// may be summed).
/// The mean of every `dim`-long segment of every row of `index` (`segments` of them).
fn mean_segment(index: &TemplateIndex, dim: usize, segments: usize) -> Vec<f32> {
    let acc = (0..index.len())
        .into_par_iter()
        .fold(
            || vec![0.0f64; dim],
            |mut acc, r| {
                index.row_unchecked(r).add_segments_to(&mut acc);
                acc
            },
        )
        .reduce(
            || vec![0.0f64; dim],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    *x += y;
                }
                a
            },
        );
    acc.into_iter()
        .map(|a| (a / segments as f64) as f32)
        .collect()
}

/// Requantises int8 `codes` of scale `scale` to 4-bit codes on a scale of their own, written as
/// `code + 8` (0..=15, what [`dot_u4_i8_rows`] reads); returns the new scale.
fn requantise_to_4_bits(codes: &[i8], scale: f32, values: &mut [u8]) -> f32 {
    let max_abs = codes.iter().map(|c| c.unsigned_abs()).max().unwrap_or(0);
    if max_abs == 0 {
        values.fill(8);
        return 0.0;
    }
    let step = f32::from(max_abs) / 7.0;
    for (v, &c) in values.iter_mut().zip(codes) {
        *v = ((f32::from(c) / step).round().clamp(-7.0, 7.0) as i8 + 8) as u8;
    }
    scale * step
}

/// Symmetric int8 quantisation with a per-vector scale; returns the scale (`v ~ scale * codes`).
pub(crate) fn quantise_into(v: &[f32], codes: &mut [i8]) -> f32 {
    let max_abs = v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
    if max_abs == 0.0 {
        codes.fill(0);
        return 0.0;
    }
    let scale = max_abs / 127.0;
    let inv = 127.0 / max_abs;
    for (c, x) in codes.iter_mut().zip(v) {
        *c = (x * inv).round().clamp(-127.0, 127.0) as i8;
    }
    scale
}

#[cfg(test)]
mod batched_scan_tests {
    use super::*;
    use crate::recognize::{IndexBuilder, TemplateMeta};

    /// A map of places with 1 to 4 templates of three 96-value frames, some of them hub-like
    /// near-copies, so the estimates cover every alignment offset and a spread of scales.
    fn map(seed: u64) -> TemplateIndex {
        let mut rng = SplitMix64::new(seed);
        let frame_len = 96;
        let mut builder = IndexBuilder::new(frame_len * 3);
        let shared: Vec<f32> = (0..frame_len * 3).map(|_| rng.unit_f32()).collect();
        for place in 0..70u64 {
            for template in 0..1 + rng.below(4) as u64 {
                let row: Vec<f32> = shared
                    .iter()
                    .map(|s| s * (place % 3) as f32 + rng.normal())
                    .collect();
                builder.add(TemplateMeta { place, template }, &row).unwrap();
            }
        }
        builder.build()
    }

    /// The per-row estimate through the closures the scan used before it was batched.
    fn per_row(
        compact: &CompactIndex,
        q: &CompactQuery,
        row: usize,
        held_out: &impl Fn(usize) -> bool,
        prefix: usize,
    ) -> f32 {
        let (
            CompactRows::I8 { codes, scales },
            QueryCodes::I8 {
                codes: qc,
                scales: qs,
            },
        ) = (&compact.rows, &q.codes)
        else {
            panic!("int8 configuration");
        };
        let cdim = compact.cdim;
        if prefix == cdim {
            let raw = |j: usize, s: usize| {
                dot_i8_symmetric(
                    &codes[s * cdim..(s + 1) * cdim],
                    &qc[j * cdim..(j + 1) * cdim],
                ) as f32
                    * scales[s]
                    * qs[j]
            };
            compact.estimate_kept_row(q, row, held_out, &raw)
        } else {
            let widen = cdim as f32 / prefix as f32;
            let raw = |j: usize, s: usize| {
                dot_i8_symmetric(
                    &compact.coarse_codes[s * prefix..(s + 1) * prefix],
                    &qc[j * cdim..j * cdim + prefix],
                ) as f32
                    * scales[s]
                    * qs[j]
                    * widen
            };
            compact.estimate_kept_row(q, row, held_out, &raw)
        }
    }

    #[test]
    fn batched_estimates_equal_the_per_row_estimates_bit_for_bit() {
        let index = map(11);
        let frame_len = 96;
        // A prefix on the kernel's 32-code fast path and one off it.
        for (projection, prefix) in [(256usize, 64usize), (160, 40)] {
            let cfg = CompactConfig {
                projection_dim: Some(projection),
                coarse_dim: Some(prefix),
                coarse_shortlist: 60,
                ..CompactConfig::default()
            };
            let compact = CompactIndex::build(&index, cfg, frame_len, None).unwrap();
            let (CompactRows::I8 { codes, scales }, cdim) = (&compact.rows, compact.cdim) else {
                panic!("int8 configuration");
            };
            let mut rng = SplitMix64::new(projection as u64);
            for k in 1..=3usize {
                let burst: Vec<f32> = (0..frame_len * k).map(|_| rng.normal()).collect();
                let q = compact.compress_query(&burst, 1.0, 1.0 / k as f32);
                let QueryCodes::I8 {
                    codes: qc,
                    scales: qs,
                } = &q.codes
                else {
                    panic!("int8 configuration");
                };
                let held_out = |row: usize| row % 7 == 3;
                let full = ScanStage::full_rows(codes, scales, qc, qs, cdim);
                let coarse = ScanStage {
                    codes: StageCodes::I8(&compact.coarse_codes),
                    dim: prefix,
                    widen: cdim as f32 / prefix as f32,
                    ..full
                };
                let (mut dots, mut out) = (Vec::new(), Vec::new());
                if prefix % 64 == 0 {
                    // The same prefix in 4 bits, against a reference that unpacks each code.
                    let four = CompactIndex::build(
                        &index,
                        CompactConfig {
                            coarse_bits: 4,
                            ..cfg
                        },
                        frame_len,
                        None,
                    )
                    .unwrap();
                    let q4 = four.compress_query(&burst, 1.0, 1.0 / k as f32);
                    assert_eq!(q4.constants, q.constants);
                    let query_sums: Vec<i32> = (0..k)
                        .map(|j| {
                            qc[j * cdim..j * cdim + prefix]
                                .iter()
                                .map(|&v| i32::from(v))
                                .sum()
                        })
                        .collect();
                    let stage = ScanStage {
                        codes: StageCodes::U4 {
                            packed: &four.coarse_nibbles,
                            query_sums: &query_sums,
                        },
                        dim: prefix,
                        scales: &four.coarse_scales,
                        widen: cdim as f32 / prefix as f32,
                        ..full
                    };
                    let code = |s: usize, i: usize| {
                        let byte = four.coarse_nibbles[s * prefix / 2 + i / 64 * 32 + i % 32];
                        let value = if i % 64 < 32 { byte & 0x0f } else { byte >> 4 };
                        i32::from(value) - 8
                    };
                    for p in 0..index.places() {
                        let rows = index.place_rows(p);
                        four.estimate_rows_quantised(
                            &q,
                            rows.clone(),
                            &held_out,
                            &stage,
                            &mut dots,
                            &mut out,
                        );
                        let raw = |j: usize, s: usize| {
                            let d: i32 = (0..prefix)
                                .map(|i| code(s, i) * i32::from(qc[j * cdim + i]))
                                .sum();
                            d as f32 * four.coarse_scales[s] * qs[j] * (cdim as f32 / prefix as f32)
                        };
                        let expected: Vec<u32> = rows
                            .map(|r| four.estimate_kept_row(&q, r, &held_out, &raw).to_bits())
                            .collect();
                        let got: Vec<u32> = out.iter().map(|x| x.to_bits()).collect();
                        assert_eq!(got, expected, "4 bits, {k} frames, place {p}");
                        // Each 4-bit code stays within half a step of its int8 original.
                        for s in index.place_rows(p).start * 3..index.place_rows(p).end * 3 {
                            let CompactRows::I8 {
                                codes: c8,
                                scales: s8,
                            } = &four.rows
                            else {
                                unreachable!()
                            };
                            for i in 0..prefix {
                                let original = f32::from(c8[s * cdim + i]) * s8[s];
                                let four_bit = code(s, i) as f32 * four.coarse_scales[s];
                                assert!(
                                    (original - four_bit).abs()
                                        <= 0.5 * four.coarse_scales[s] + 1e-6
                                );
                            }
                        }
                    }
                }
                for (stage, dim) in [(&full, cdim), (&coarse, prefix)] {
                    for p in 0..index.places() {
                        let rows = index.place_rows(p);
                        compact.estimate_rows_quantised(
                            &q,
                            rows.clone(),
                            &held_out,
                            stage,
                            &mut dots,
                            &mut out,
                        );
                        let expected: Vec<u32> = rows
                            .map(|r| per_row(&compact, &q, r, &held_out, dim).to_bits())
                            .collect();
                        let got: Vec<u32> = out.iter().map(|x| x.to_bits()).collect();
                        assert_eq!(
                            got, expected,
                            "projection {projection}, dim {dim}, {k} frames, place {p}"
                        );
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod principal_tests {
    use super::*;
    use crate::recognize::{IndexBuilder, TemplateMeta};

    /// Places of 1 to 3 templates of three `frame_len`-value frames, each frame a positive
    /// background plus a mix of `rank` directions (noise-free: the centred frames span at most
    /// `rank` dimensions).
    fn low_rank_map(seed: u64, frame_len: usize, rank: usize) -> TemplateIndex {
        low_rank_map_with(seed, seed, frame_len, rank)
    }

    /// [`low_rank_map`] whose background and directions come from `shape_seed` and whose
    /// templates and weights come from `weight_seed`.
    fn low_rank_map_with(
        shape_seed: u64,
        weight_seed: u64,
        frame_len: usize,
        rank: usize,
    ) -> TemplateIndex {
        let mut rng = SplitMix64::new(shape_seed);
        let background: Vec<f32> = (0..frame_len).map(|_| 1.0 + rng.unit_f32()).collect();
        let directions: Vec<Vec<f32>> = (0..rank)
            .map(|_| (0..frame_len).map(|_| rng.normal()).collect())
            .collect();
        if weight_seed != shape_seed {
            rng = SplitMix64::new(weight_seed);
        }
        let mut builder = IndexBuilder::new(frame_len * 3);
        for place in 0..60u64 {
            for template in 0..1 + rng.below(3) as u64 {
                let mut row = Vec::with_capacity(frame_len * 3);
                for _ in 0..3 {
                    let mut frame = background.clone();
                    for d in &directions {
                        let w = 0.2 * rng.normal();
                        frame.iter_mut().zip(d).for_each(|(f, v)| *f += w * v);
                    }
                    row.extend(frame);
                }
                builder.add(TemplateMeta { place, template }, &row).unwrap();
            }
        }
        builder.build()
    }

    /// Every row's estimate for `burst` from f32 compact rows, and the same estimate with the
    /// centred inner products computed exactly from the index rows (no projection at all).
    fn estimates_and_exact(
        compact: &CompactIndex,
        index: &TemplateIndex,
        burst: &[f32],
    ) -> (Vec<f32>, Vec<f32>) {
        let k = burst.len() / compact.segment_len;
        let q = compact.compress_query(burst, 1.0, 1.0 / k as f32);
        let (CompactRows::F32(rows), QueryCodes::F32(qv)) = (&compact.rows, &q.codes) else {
            panic!("f32 configuration");
        };
        let (cdim, len, spr) = (compact.cdim, compact.segment_len, compact.segments_per_row);
        let mean = compact.mean.as_deref().expect("centred");
        let unit_scale = (spr as f32).sqrt();
        let projected = |j: usize, s: usize| {
            dot(
                &rows[s * cdim..(s + 1) * cdim],
                &qv[j * cdim..(j + 1) * cdim],
            )
        };
        let exact = |j: usize, s: usize| {
            let row = index.row_unchecked(s / spr).to_f32();
            let stored = &row[(s % spr) * len..(s % spr + 1) * len];
            let query = &burst[j * len..(j + 1) * len];
            (0..len)
                .map(|i| (query[i] - mean[i]) * (stored[i] * unit_scale - mean[i]))
                .sum::<f32>()
        };
        let none = |_: usize| false;
        (0..index.len())
            .map(|r| {
                (
                    compact.estimate_kept_row(&q, r, &none, &projected),
                    compact.estimate_kept_row(&q, r, &none, &exact),
                )
            })
            .unzip()
    }

    #[test]
    fn principal_estimates_are_exact_when_the_basis_spans_the_map() {
        // 12 directions in 96-value frames, a 16-direction basis: every centred stored frame lies
        // in its span, so every estimate is the exact score, for bursts of 1 to 3 frames. A random
        // projection of the same size is far off, which is what the principal basis is for.
        let (frame_len, rank) = (96, 12);
        let index = low_rank_map(5, frame_len, rank);
        let principal = CompactConfig {
            projection_dim: Some(16),
            int8: false,
            basis: ProjectionBasis::Principal,
            ..CompactConfig::default()
        };
        let random = CompactConfig {
            basis: ProjectionBasis::Random,
            ..principal
        };
        let compact = CompactIndex::build(&index, principal, frame_len, None).unwrap();
        let random = CompactIndex::build(&index, random, frame_len, None).unwrap();
        let mut rng = SplitMix64::new(17);
        let (mut worst_principal, mut worst_random) = (0.0f32, 0.0f32);
        for k in 1..=3usize {
            let burst: Vec<f32> = (0..frame_len * k).map(|_| 1.0 + rng.unit_f32()).collect();
            let (got, exact) = estimates_and_exact(&compact, &index, &burst);
            let (rough, _) = estimates_and_exact(&random, &index, &burst);
            for ((g, r), e) in got.iter().zip(&rough).zip(&exact) {
                worst_principal = worst_principal.max((g - e).abs() / e.abs().max(1.0));
                worst_random = worst_random.max((r - e).abs() / e.abs().max(1.0));
            }
        }
        assert!(worst_principal < 1e-4, "principal error {worst_principal}");
        assert!(
            worst_random > 100.0 * worst_principal,
            "random error {worst_random}"
        );
    }

    /// 24 principal directions, in int8 or f32.
    fn principal_24(int8: bool) -> CompactConfig {
        CompactConfig {
            projection_dim: Some(24),
            int8,
            basis: ProjectionBasis::Principal,
            ..CompactConfig::default()
        }
    }

    #[test]
    fn the_chunked_principal_build_equals_one_segment_at_a_time() {
        let frame_len = 64;
        let index = low_rank_map(8, frame_len, 40);
        for int8 in [false, true] {
            let cfg = principal_24(int8);
            let compact = CompactIndex::build(&index, cfg, frame_len, None).unwrap();
            let spr = compact.segments_per_row;
            let unit_scale = (spr as f32).sqrt();
            let mut one = vec![0.0f32; compact.cdim];
            for s in 0..index.len() * spr {
                let row = index.row_unchecked(s / spr).to_f32();
                compact.reduce_into(
                    &row[(s % spr) * frame_len..(s % spr + 1) * frame_len],
                    unit_scale,
                    &mut one,
                );
                let stored: Vec<f32> = match &compact.rows {
                    CompactRows::F32(rows) => rows[s * 24..(s + 1) * 24].to_vec(),
                    CompactRows::I8 { codes, scales } => codes[s * 24..(s + 1) * 24]
                        .iter()
                        .map(|&c| f32::from(c) * scales[s])
                        .collect(),
                };
                let step = if int8 {
                    one.iter().fold(0.0f32, |m, v| m.max(v.abs())) / 127.0
                } else {
                    0.0
                };
                for (a, b) in stored.iter().zip(&one) {
                    assert!(
                        (a - b).abs() <= step * 0.51 + 1e-4,
                        "segment {s}: {a} against {b}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_principal_projector_comes_only_from_a_fit_on_rows() {
        let cfg = CompactConfig {
            basis: ProjectionBasis::Principal,
            ..CompactConfig::default()
        };
        assert!(FrameProjector::new(&cfg, 96).is_none());
        let empty = IndexBuilder::new(96 * 3).build();
        assert!(FrameProjector::fit(&cfg, &empty, 96).unwrap().is_none());
        let fitted = FrameProjector::fit(&cfg, &low_rank_map(3, 96, 8), 96)
            .unwrap()
            .unwrap();
        assert!(fitted.is_principal() && fitted.matches(&cfg, 96));
        let uncentred = CompactConfig {
            center: false,
            ..cfg
        };
        assert!(!fitted.matches(&uncentred, 96));
        let random = FrameProjector::new(&CompactConfig::default(), 96).unwrap();
        assert!(!random.matches(&cfg, 96));
        assert!(random.matches(&CompactConfig::default(), 96));
    }

    #[test]
    fn cached_principal_projections_build_what_a_direct_build_builds() {
        let frame_len = 64;
        let index = low_rank_map(8, frame_len, 40);
        for int8 in [false, true] {
            let cfg = principal_24(int8);
            let projector = FrameProjector::fit(&cfg, &index, frame_len)
                .unwrap()
                .unwrap();
            let blocks: Vec<Arc<PlaceRows>> = (0..index.places())
                .map(|p| {
                    let mut block = PlaceRows::new(3 * 24, 24, crate::recognize::RowPrecision::F32);
                    for r in index.place_rows(p) {
                        let row = index.row_unchecked(r).to_f32();
                        block.push(r as u64, &projector.project(&row));
                    }
                    Arc::new(block)
                })
                .collect();
            let cached =
                CompactIndex::build(&index, cfg, frame_len, Some((&projector, &blocks))).unwrap();
            let direct = CompactIndex::build(&index, cfg, frame_len, None).unwrap();
            // The same sample and seed give the same basis; only the order of the subtractions
            // (P(t - m) against (Pt - Pm_fit) - (Pm - Pm_fit)) and int8 rounding differ.
            let values = |c: &CompactIndex| -> Vec<f32> {
                match &c.rows {
                    CompactRows::F32(rows) => rows.clone(),
                    CompactRows::I8 { codes, scales } => codes
                        .chunks_exact(24)
                        .zip(scales)
                        .flat_map(|(c, s)| c.iter().map(move |&v| f32::from(v) * s))
                        .collect(),
                }
            };
            let (a, b) = (values(&cached), values(&direct));
            assert_eq!(a.len(), b.len());
            let largest = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let tolerance = if int8 {
                largest / 127.0
            } else {
                1e-4 * largest
            };
            for (i, (x, y)) in a.iter().zip(&b).enumerate() {
                assert!((x - y).abs() <= tolerance, "value {i}: {x} against {y}");
            }
            let other_seed = CompactConfig { seed: 99, ..cfg };
            assert!(matches!(
                CompactIndex::build(&index, other_seed, frame_len, Some((&projector, &blocks))),
                Err(IndexError::InvalidCompact(_))
            ));
        }
    }

    #[test]
    fn a_principal_projector_still_fits_its_map_but_not_a_different_one() {
        let frame_len = 96;
        let cfg = CompactConfig {
            projection_dim: Some(16),
            basis: ProjectionBasis::Principal,
            ..CompactConfig::default()
        };
        let map = low_rank_map(5, frame_len, 12);
        let projector = FrameProjector::fit(&cfg, &map, frame_len).unwrap().unwrap();
        assert!(projector.fitted_share > 0.99, "{}", projector.fitted_share);
        assert!(projector.still_fits(&cfg, &map).unwrap());
        // The same kind of frames with new weights: the directions still span them.
        let resampled = low_rank_map_with(5, 6, frame_len, 12);
        assert!(projector.still_fits(&cfg, &resampled).unwrap());
        // Frames that vary along other directions have drifted away from the basis.
        let other = low_rank_map(6, frame_len, 12);
        assert!(!projector.still_fits(&cfg, &other).unwrap());
        assert!(!projector
            .still_fits(&CompactConfig { seed: 1, ..cfg }, &map)
            .unwrap());
        let random = FrameProjector::new(&CompactConfig::default(), frame_len).unwrap();
        assert!(random
            .still_fits(&CompactConfig::default(), &other)
            .unwrap());
    }
}
