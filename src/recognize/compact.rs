//! Compact form of an index for the first stage of a two-stage search.
//!
//! Stage one must read far fewer bytes than the f32 rows, so each row is stored as a random
//! projection to a smaller dimension and/or as int8 with a per-row scale. Descriptors such as HOG
//! are non-negative, so all their cosines crowd near a common high value and the projection error
//! would swamp the differences. Centering fixes that without changing the ranking:
//! `<q, x> = <q - m, x - m> + <m, x> + (<q, m> - |m|^2)`, where `m` is the mean row. The first
//! term is estimated from the compact rows (its error scales with the small `|q - m| |x - m|`),
//! the second is an exact per-row constant stored alongside, the third does not depend on `x`.
//!
//! The projection is data-independent: a seeded very sparse random matrix (each output coordinate
//! sums about sqrt(d) randomly chosen input coordinates with random signs), scaled so that inner
//! products are preserved in expectation. The mean is the only thing learned from the data and is
//! recomputed whenever an index snapshot is built.

use std::borrow::Cow;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::index::{IndexError, PlaceBest, ScanMode, TemplateIndex};
use super::kernels::{dot, dot_i8};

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
    /// Seed of the random projection.
    pub seed: u64,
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
    #[cfg(test)]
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

#[derive(Clone, Debug)]
enum CompactRows {
    F32(Vec<f32>),
    I8 { codes: Vec<i8>, scales: Vec<f32> },
}

/// The compact form: one compressed row per template row of the owning index.
#[derive(Clone, Debug)]
pub(crate) struct CompactIndex {
    cfg: CompactConfig,
    /// Compressed dimension.
    cdim: usize,
    mean: Option<Vec<f32>>,
    /// `<m, x>` per row (zeros without centering).
    row_offsets: Vec<f32>,
    projection: Option<SparseProjection>,
    rows: CompactRows,
}

/// A query in the compact space.
enum CompactQuery {
    F32(Vec<f32>),
    I8 { codes: Vec<i8>, scale: f32 },
}

impl CompactIndex {
    pub(crate) fn config(&self) -> CompactConfig {
        self.cfg
    }

    pub(crate) fn bytes(&self) -> usize {
        let rows = match &self.rows {
            CompactRows::F32(v) => std::mem::size_of_val(v.as_slice()),
            CompactRows::I8 { codes, scales } => {
                codes.len() + std::mem::size_of_val(scales.as_slice())
            }
        };
        rows + std::mem::size_of_val(self.row_offsets.as_slice())
    }

    pub(crate) fn build(index: &TemplateIndex, cfg: CompactConfig) -> Result<Self, IndexError> {
        cfg.validate()?;
        let dim = index.dim();
        if dim == 0 {
            return Err(IndexError::ZeroDim);
        }
        let rows = index.len();
        let mean = (cfg.center && rows > 0).then(|| mean_row(index.data(), dim, rows));
        let row_offsets: Vec<f32> = match &mean {
            Some(m) => (0..rows).map(|r| dot(m, index.row_unchecked(r))).collect(),
            None => vec![0.0; rows],
        };
        let projection = cfg
            .projection_dim
            .map(|p| SparseProjection::new(dim, p, cfg.seed));
        let cdim = cfg.projection_dim.unwrap_or(dim);
        let mut compact = CompactIndex {
            cfg,
            cdim,
            mean,
            row_offsets,
            projection,
            rows: CompactRows::F32(Vec::new()),
        };
        let mut reduced = vec![0.0f32; rows * cdim];
        reduced
            .par_chunks_mut(cdim)
            .enumerate()
            .for_each(|(r, out)| compact.reduce_into(index.row_unchecked(r), out));
        compact.rows = if cfg.int8 {
            let mut codes = vec![0i8; rows * cdim];
            let scales: Vec<f32> = codes
                .par_chunks_mut(cdim)
                .zip(reduced.par_chunks(cdim))
                .map(|(c, v)| quantise_into(v, c))
                .collect();
            CompactRows::I8 { codes, scales }
        } else {
            CompactRows::F32(reduced)
        };
        Ok(compact)
    }

    /// Centers (if configured) and projects (if configured) a full-dimension vector.
    fn reduce_into(&self, x: &[f32], out: &mut [f32]) {
        let centered: Cow<'_, [f32]> = match &self.mean {
            Some(m) => Cow::Owned(x.iter().zip(m).map(|(a, b)| a - b).collect()),
            None => Cow::Borrowed(x),
        };
        match &self.projection {
            Some(p) => p.apply(&centered, out),
            None => out.copy_from_slice(&centered[..out.len()]),
        }
    }

    fn compress_query(&self, query: &[f32]) -> (CompactQuery, f32) {
        let mut reduced = vec![0.0f32; self.cdim];
        self.reduce_into(query, &mut reduced);
        // The x-independent part of the decomposition, so estimates approximate real cosines.
        let constant = self
            .mean
            .as_ref()
            .map_or(0.0, |m| dot(query, m) - dot(m, m));
        let q = if self.cfg.int8 {
            let mut codes = vec![0i8; self.cdim];
            let scale = quantise_into(&reduced, &mut codes);
            CompactQuery::I8 { codes, scale }
        } else {
            CompactQuery::F32(reduced)
        };
        (q, constant)
    }

    /// Approximate cosine of `query` with every row, maximised per place; returns the place
    /// indices of the `shortlist` best places.
    pub(crate) fn shortlist(
        &self,
        index: &TemplateIndex,
        query: &[f32],
        mode: ScanMode,
    ) -> Vec<usize> {
        let (q, constant) = self.compress_query(query);
        let cdim = self.cdim;
        let bests: Vec<PlaceBest> = match (&self.rows, &q) {
            (
                CompactRows::I8 { codes, scales },
                CompactQuery::I8 {
                    codes: qc,
                    scale: qs,
                },
            ) => index.best_per_place(mode, cdim, |r| {
                let raw = dot_i8(&codes[r * cdim..(r + 1) * cdim], qc) as f32;
                raw * scales[r] * qs + self.row_offsets[r] + constant
            }),
            (CompactRows::F32(rows), CompactQuery::F32(qv)) => {
                index.best_per_place(mode, cdim * 4, |r| {
                    dot(&rows[r * cdim..(r + 1) * cdim], qv) + self.row_offsets[r] + constant
                })
            }
            // Rows and query are compressed by the same config, so the kinds always match.
            _ => Vec::new(),
        };
        let n = self.cfg.shortlist.min(bests.len());
        let mut order: Vec<usize> = (0..bests.len()).collect();
        let by_score = |a: &usize, b: &usize| bests[*b].0.total_cmp(&bests[*a].0).then(a.cmp(b));
        if n > 0 && n < order.len() {
            order.select_nth_unstable_by(n - 1, by_score);
        }
        order.truncate(n);
        order
    }
}

fn mean_row(data: &[f32], dim: usize, rows: usize) -> Vec<f32> {
    let mut acc = vec![0.0f64; dim];
    for row in data.chunks_exact(dim) {
        for (a, x) in acc.iter_mut().zip(row) {
            *a += f64::from(*x);
        }
    }
    acc.into_iter().map(|a| (a / rows as f64) as f32).collect()
}

/// Symmetric int8 quantisation with a per-vector scale; returns the scale (`v ~ scale * codes`).
fn quantise_into(v: &[f32], codes: &mut [i8]) -> f32 {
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
