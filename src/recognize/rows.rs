//! The exact rows of one place, in the precision the index keeps them in.
//!
//! A [`PlaceRows`] block is immutable once built and shared behind an `Arc`: the template cache
//! that training fills, the published index and the index a job is building all point at the same
//! blocks, so a rebuild costs the row metadata, not another copy of every row (issue 12: at
//! 100,000 places one copy of the rows is most of the memory there is).
//!
//! int8 rows keep one symmetric scale per frame ([`RowPrecision::Int8`]); they are scored as
//! `scale * (query frame . codes)`, which is the f32 dot of the query with the row read back.

use std::borrow::Cow;

use super::alignment;
use super::compact::quantise_into;
use super::kernels::{dot, dot_f32_i8};
use super::RowPrecision;

/// The kept templates of one place: template ids and their rows (each `dim` long, already in
/// the index's stored form, see [`super::index::stored_form`]).
#[derive(Clone, Debug, PartialEq)]
pub struct PlaceRows {
    dim: usize,
    /// Segment length int8 rows are scaled by: one frame (`dim` when frames are not known).
    frame_len: usize,
    templates: Vec<u64>,
    storage: RowStorage,
}

#[derive(Clone, Debug, PartialEq)]
enum RowStorage {
    F32(Vec<f32>),
    Int8 { codes: Vec<i8>, scales: Vec<f32> },
}

impl PlaceRows {
    /// An empty block of `dim`-long rows in `precision`; int8 rows get one scale per
    /// `frame_len`-long frame (a `frame_len` that does not divide `dim` scales whole rows).
    pub fn new(dim: usize, frame_len: usize, precision: RowPrecision) -> Self {
        let frame_len = if frame_len > 0 && dim % frame_len == 0 {
            frame_len
        } else {
            dim.max(1)
        };
        let storage = match precision {
            RowPrecision::F32 => RowStorage::F32(Vec::new()),
            RowPrecision::Int8 => RowStorage::Int8 {
                codes: Vec::new(),
                scales: Vec::new(),
            },
        };
        PlaceRows {
            dim,
            frame_len,
            templates: Vec::new(),
            storage,
        }
    }

    /// Appends a row; the caller has checked that it is `dim` long, finite and in stored form.
    pub(crate) fn push(&mut self, template: u64, row: &[f32]) {
        debug_assert_eq!(row.len(), self.dim);
        self.templates.push(template);
        match &mut self.storage {
            RowStorage::F32(values) => values.extend_from_slice(row),
            RowStorage::Int8 { codes, scales } => {
                let start = codes.len();
                codes.resize(start + row.len(), 0);
                for (frame, out) in row
                    .chunks(self.frame_len)
                    .zip(codes[start..].chunks_mut(self.frame_len))
                {
                    scales.push(quantise_into(frame, out));
                }
            }
        }
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Rows held.
    pub fn len(&self) -> usize {
        self.templates.len()
    }

    pub fn is_empty(&self) -> bool {
        self.templates.is_empty()
    }

    /// Template id of each row, in row order.
    pub fn templates(&self) -> &[u64] {
        &self.templates
    }

    pub fn precision(&self) -> RowPrecision {
        match self.storage {
            RowStorage::F32(_) => RowPrecision::F32,
            RowStorage::Int8 { .. } => RowPrecision::Int8,
        }
    }

    /// Bytes of the rows (what a scan of this place streams).
    pub fn bytes(&self) -> usize {
        match &self.storage {
            RowStorage::F32(values) => std::mem::size_of_val(values.as_slice()),
            RowStorage::Int8 { codes, scales } => {
                codes.len() + std::mem::size_of_val(scales.as_slice())
            }
        }
    }

    /// Row `i` as f32 values (int8 rows read back); panics past the end.
    pub fn row_values(&self, i: usize) -> Cow<'_, [f32]> {
        self.row(i).to_f32()
    }

    /// Values `start..start + out.len()` of row `i` into `out` (int8 rows read back).
    pub(crate) fn read_into(&self, i: usize, start: usize, out: &mut [f32]) {
        let first = i * self.dim + start;
        match &self.storage {
            RowStorage::F32(values) => out.copy_from_slice(&values[first..first + out.len()]),
            RowStorage::Int8 { codes, scales } => {
                let frames = self.dim / self.frame_len;
                let mut k = 0;
                while k < out.len() {
                    // The rest of the frame value `start + k` is in, or of `out`.
                    let at = start + k;
                    let frame = at / self.frame_len;
                    let run = ((frame + 1) * self.frame_len - at).min(out.len() - k);
                    let scale = scales[i * frames + frame];
                    for (o, &c) in out[k..k + run].iter_mut().zip(&codes[first + k..]) {
                        *o = f32::from(c) * scale;
                    }
                    k += run;
                }
            }
        }
    }

    /// Row `i` of this place (panics past the end: callers index by their own row ranges).
    pub(crate) fn row(&self, i: usize) -> RowRef<'_> {
        let range = i * self.dim..(i + 1) * self.dim;
        match &self.storage {
            RowStorage::F32(values) => RowRef::F32(&values[range]),
            RowStorage::Int8 { codes, scales } => {
                let frames = self.dim / self.frame_len;
                RowRef::Int8 {
                    codes: &codes[range],
                    scales: &scales[i * frames..(i + 1) * frames],
                    frame_len: self.frame_len,
                }
            }
        }
    }
}

/// One exact row as stored.
#[derive(Clone, Copy, Debug)]
pub(crate) enum RowRef<'a> {
    F32(&'a [f32]),
    Int8 {
        codes: &'a [i8],
        scales: &'a [f32],
        frame_len: usize,
    },
}

impl<'a> RowRef<'a> {
    /// The row as f32 values (borrowed when stored so).
    pub(crate) fn to_f32(self) -> Cow<'a, [f32]> {
        match self {
            RowRef::F32(values) => Cow::Borrowed(values),
            RowRef::Int8 {
                codes,
                scales,
                frame_len,
            } => Cow::Owned(
                codes
                    .chunks(frame_len)
                    .zip(scales)
                    .flat_map(|(frame, &scale)| frame.iter().map(move |&c| f32::from(c) * scale))
                    .collect(),
            ),
        }
    }

    /// Adds each `acc.len()`-long segment of the row into `acc`.
    pub(crate) fn add_segments_to(self, acc: &mut [f64]) {
        let segment = acc.len();
        match self {
            RowRef::Int8 {
                codes,
                scales,
                frame_len,
            } if frame_len == segment => {
                for (frame, &scale) in codes.chunks(frame_len).zip(scales) {
                    let scale = f64::from(scale);
                    for (a, &c) in acc.iter_mut().zip(frame) {
                        *a += f64::from(c) * scale;
                    }
                }
            }
            _ => {
                for values in self.to_f32().chunks(segment) {
                    for (a, &x) in acc.iter_mut().zip(values) {
                        *a += f64::from(x);
                    }
                }
            }
        }
    }

    /// The dot product of `m` with each `m.len()`-long segment of the row, appended to `out`.
    pub(crate) fn segment_dots(self, m: &[f32], out: &mut Vec<f32>) {
        let segment = m.len();
        match self {
            RowRef::Int8 {
                codes,
                scales,
                frame_len,
            } if frame_len == segment => out.extend(
                codes
                    .chunks(frame_len)
                    .zip(scales)
                    .map(|(frame, &scale)| scale * dot_f32_i8(m, frame)),
            ),
            RowRef::F32(values) => out.extend(values.chunks(segment).map(|s| dot(m, s))),
            RowRef::Int8 { .. } => out.extend(self.to_f32().chunks(segment).map(|s| dot(m, s))),
        }
    }

    /// Dot product with a full-length query.
    pub(crate) fn dot(self, query: &[f32]) -> f32 {
        match self {
            RowRef::F32(values) => dot(values, query),
            RowRef::Int8 {
                codes,
                scales,
                frame_len,
            } => codes
                .chunks(frame_len)
                .zip(query.chunks(frame_len))
                .zip(scales)
                .map(|((c, q), &scale)| scale * dot_f32_i8(q, c))
                .sum(),
        }
    }

    /// [`alignment::best_alignment`] of a burst of `frame_len`-long frames against this row.
    pub(crate) fn best_alignment(self, frames: &[f32], frame_len: usize) -> f32 {
        match self {
            RowRef::F32(values) => alignment::best_alignment(values, frames, frame_len),
            RowRef::Int8 {
                codes,
                scales,
                frame_len: segment,
            } if segment == frame_len => {
                alignment::best_alignment_by(scales.len(), frames, frame_len, |at, q| {
                    scales[at] * dot_f32_i8(q, &codes[at * frame_len..(at + 1) * frame_len])
                })
            }
            // Whole-row scales with a per-frame burst: read the row back and align that.
            RowRef::Int8 { .. } => alignment::best_alignment(&self.to_f32(), frames, frame_len),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_frames(frames: usize, frame_len: usize, seed: u32) -> Vec<f32> {
        let mut out = Vec::with_capacity(frames * frame_len);
        for f in 0..frames {
            let frame: Vec<f32> = (0..frame_len)
                .map(|i| ((i as f32 * 0.71 + (seed + f as u32) as f32 * 1.3).sin()).abs())
                .collect();
            let n = frame.iter().map(|x| x * x).sum::<f32>().sqrt() * (frames as f32).sqrt();
            out.extend(frame.into_iter().map(|x| x / n));
        }
        out
    }

    #[test]
    fn int8_rows_score_as_their_read_back_does() {
        let (frames, frame_len) = (3, 40);
        let mut block = PlaceRows::new(frames * frame_len, frame_len, RowPrecision::Int8);
        let rows: Vec<Vec<f32>> = (0..4).map(|s| unit_frames(frames, frame_len, s)).collect();
        for (t, row) in rows.iter().enumerate() {
            block.push(t as u64 + 10, row);
        }
        assert_eq!(block.templates(), &[10, 11, 12, 13]);
        assert_eq!(
            block.bytes(),
            4 * RowPrecision::Int8.row_bytes(frames, frame_len)
        );
        let query = unit_frames(frames, frame_len, 77);
        let burst: Vec<f32> = unit_frames(2, frame_len, 5)
            .iter()
            .map(|x| x * 2f32.sqrt())
            .collect();
        for (i, row) in rows.iter().enumerate() {
            let back = RowPrecision::Int8.read_back(row, frame_len);
            let stored = block.row(i);
            assert_eq!(*stored.to_f32(), back[..]);
            let (got, want) = (stored.dot(&query), dot(&back, &query));
            assert!((got - want).abs() <= 1e-6, "{got} vs {want}");
            let got = stored.best_alignment(&burst, frame_len);
            let want = alignment::best_alignment(&back, &burst, frame_len);
            assert!((got - want).abs() <= 1e-6, "{got} vs {want}");
            // And within the quantisation error of the f32 row itself.
            assert!((stored.dot(&query) - dot(row, &query)).abs() < 0.01);
        }
        // A burst longer than the row does not align.
        let long = unit_frames(4, frame_len, 1);
        assert_eq!(
            block.row(0).best_alignment(&long, frame_len),
            f32::NEG_INFINITY
        );
    }

    #[test]
    fn a_part_of_a_row_reads_back_as_the_whole_row_does() {
        let (frames, frame_len) = (3, 16);
        for precision in [RowPrecision::F32, RowPrecision::Int8] {
            let mut block = PlaceRows::new(frames * frame_len, frame_len, precision);
            block.push(0, &unit_frames(frames, frame_len, 1));
            block.push(1, &unit_frames(frames, frame_len, 9));
            let whole = block.row_values(1);
            for (start, len) in [(0, 48), (16, 16), (10, 12), (47, 1)] {
                let mut part = vec![0.0; len];
                block.read_into(1, start, &mut part);
                assert_eq!(
                    part,
                    whole[start..start + len],
                    "{precision:?} {start}+{len}"
                );
            }
        }
    }

    #[test]
    fn segment_sums_and_dots_read_int8_rows_as_their_read_back() {
        let (frames, frame_len) = (3, 16);
        let row = unit_frames(frames, frame_len, 4);
        let m = unit_frames(1, frame_len, 8);
        for precision in [RowPrecision::F32, RowPrecision::Int8] {
            let mut block = PlaceRows::new(frames * frame_len, frame_len, precision);
            block.push(0, &row);
            let back = block.row_values(0);
            let mut acc = vec![0.0f64; frame_len];
            block.row(0).add_segments_to(&mut acc);
            for (k, a) in acc.iter().enumerate() {
                let want: f64 = (0..frames)
                    .map(|j| f64::from(back[j * frame_len + k]))
                    .sum();
                assert!((a - want).abs() < 1e-6, "{precision:?}");
            }
            let mut dots = Vec::new();
            block.row(0).segment_dots(&m, &mut dots);
            assert_eq!(dots.len(), frames);
            for (j, d) in dots.iter().enumerate() {
                let want = dot(&m, &back[j * frame_len..(j + 1) * frame_len]);
                assert!((d - want).abs() < 1e-6, "{precision:?}: {d} vs {want}");
            }
        }
    }

    #[test]
    fn f32_rows_are_kept_bit_for_bit() {
        let row = unit_frames(2, 8, 3);
        let mut block = PlaceRows::new(16, 8, RowPrecision::F32);
        block.push(1, &row);
        assert_eq!(block.precision(), RowPrecision::F32);
        assert!(matches!(block.row(0).to_f32(), Cow::Borrowed(r) if r == &row[..]));
        assert_eq!(block.bytes(), 64);
    }

    #[test]
    fn a_frame_length_that_does_not_divide_scales_whole_rows() {
        let row = unit_frames(1, 10, 2);
        let mut block = PlaceRows::new(10, 3, RowPrecision::Int8);
        block.push(0, &row);
        assert_eq!(block.bytes(), 10 + 4);
        let back = RowPrecision::Int8.read_back(&row, 10);
        assert_eq!(*block.row(0).to_f32(), back[..]);
        // A per-frame burst against whole-row scales falls back to the read-back row.
        let burst = unit_frames(2, 5, 4);
        let got = block.row(0).best_alignment(&burst, 5);
        assert_eq!(got, alignment::best_alignment(&back, &burst, 5));
    }
}
