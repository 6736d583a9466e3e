//! The SeqSLAM baseline: a difference matrix between patch-normalised thumbnails of a reference
//! traverse and a query traverse, local contrast enhancement along the reference axis, and a
//! search for the cheapest straight line (a constant relative speed) through the enhanced matrix.
//!
//! Thumbnails come from [`crate::features::seqslam`]; this module only works on the vectors.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Search parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SeqSlamParams {
    /// Reference frames in the local contrast-enhancement window (centred on each element).
    pub enhance_window: usize,
    /// Frames per query sequence (the line length).
    pub seq_len: usize,
    /// Relative speeds (reference frames per query frame) tried for each line.
    pub velocities: Vec<f32>,
}

impl Default for SeqSlamParams {
    fn default() -> Self {
        SeqSlamParams {
            enhance_window: 10,
            seq_len: 5,
            velocities: vec![0.8, 0.9, 1.0, 1.1, 1.2],
        }
    }
}

/// Mean absolute difference of a query thumbnail to every reference thumbnail: one column of
/// the difference matrix.
pub fn difference_column(reference: &[Vec<f32>], query: &[f32]) -> Vec<f32> {
    reference
        .iter()
        .map(|r| {
            let len = query.len().min(r.len()).max(1);
            let sad: f32 = query.iter().zip(r).map(|(a, b)| (a - b).abs()).sum();
            sad / len as f32
        })
        .collect()
}

/// Local contrast enhancement of one column: each element minus the mean, over the standard
/// deviation, of the `window` reference frames around it. This turns "how different" into "how
/// much better than the neighbours", which is what survives a change of season.
pub fn enhance_column(column: &[f32], window: usize) -> Vec<f32> {
    let n = column.len();
    let half = window / 2;
    let mut prefix = vec![0.0f64; n + 1];
    let mut prefix_sq = vec![0.0f64; n + 1];
    for (r, &v) in column.iter().enumerate() {
        prefix[r + 1] = prefix[r] + v as f64;
        prefix_sq[r + 1] = prefix_sq[r] + (v as f64) * (v as f64);
    }
    (0..n)
        .map(|r| {
            let lo = r.saturating_sub(half);
            let hi = (r + half + 1).min(n);
            let count = (hi - lo) as f64;
            let mean = (prefix[hi] - prefix[lo]) / count;
            let var = ((prefix_sq[hi] - prefix_sq[lo]) / count - mean * mean).max(0.0);
            ((column[r] as f64 - mean) / var.sqrt().max(1e-6)) as f32
        })
        .collect()
}

/// Line search over enhanced columns of consecutive query frames (`columns[t]` is query frame
/// `t` of the sequence, each of the same reference length): for each reference start frame in
/// `starts`, the minimum over `velocities` of the mean enhanced difference along the line
/// `start + round(v t)`. A line that leaves the matrix is not allowed; `f32::INFINITY` when no
/// velocity fits.
pub fn sequence_costs(columns: &[&[f32]], starts: &[usize], velocities: &[f32]) -> Vec<f32> {
    let len = columns.len();
    let n_ref = columns.iter().map(|c| c.len()).min().unwrap_or(0);
    if len == 0 {
        return vec![f32::INFINITY; starts.len()];
    }
    let offsets: Vec<Vec<usize>> = velocities
        .iter()
        .map(|&v| {
            (0..len)
                .map(|t| (v as f64 * t as f64).round().max(0.0) as usize)
                .collect()
        })
        .collect();
    starts
        .iter()
        .map(|&start| {
            let mut best = f32::INFINITY;
            for offs in &offsets {
                if start + offs[len - 1] >= n_ref {
                    continue;
                }
                let cost: f32 = offs
                    .iter()
                    .zip(columns)
                    .map(|(&o, column)| column[start + o])
                    .sum();
                best = best.min(cost / len as f32);
            }
            best
        })
        .collect()
}

/// Differences between every reference and every query frame, stored query-major
/// (`data[q * reference + r]`), so one query's column is contiguous.
#[derive(Clone, Debug, PartialEq)]
pub struct DifferenceMatrix {
    pub reference: usize,
    pub query: usize,
    pub data: Vec<f32>,
}

impl DifferenceMatrix {
    /// Mean absolute difference of each pair of equally long thumbnails.
    pub fn new(reference: &[Vec<f32>], query: &[Vec<f32>]) -> DifferenceMatrix {
        let columns: Vec<Vec<f32>> = query
            .par_iter()
            .map(|q| difference_column(reference, q))
            .collect();
        DifferenceMatrix {
            reference: reference.len(),
            query: query.len(),
            data: columns.concat(),
        }
    }

    /// Element (reference frame `r`, query frame `q`).
    pub fn get(&self, r: usize, q: usize) -> f32 {
        self.data[q * self.reference + r]
    }

    fn column(&self, q: usize) -> &[f32] {
        &self.data[q * self.reference..(q + 1) * self.reference]
    }

    /// [`enhance_column`] applied to every column.
    pub fn enhanced(&self, window: usize) -> DifferenceMatrix {
        let columns: Vec<Vec<f32>> = (0..self.query)
            .into_par_iter()
            .map(|q| enhance_column(self.column(q), window))
            .collect();
        DifferenceMatrix {
            reference: self.reference,
            query: self.query,
            data: columns.concat(),
        }
    }

    /// [`sequence_costs`] for the query sequence of `params.seq_len` frames starting at
    /// `query_start`; all infinite when that sequence does not fit in the matrix.
    pub fn line_costs(
        &self,
        query_start: usize,
        starts: &[usize],
        params: &SeqSlamParams,
    ) -> Vec<f32> {
        let len = params.seq_len.max(1);
        if query_start + len > self.query {
            return vec![f32::INFINITY; starts.len()];
        }
        let columns: Vec<&[f32]> = (query_start..query_start + len)
            .map(|q| self.column(q))
            .collect();
        sequence_costs(&columns, starts, &params.velocities)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(values: &[f32]) -> Vec<Vec<f32>> {
        values.iter().map(|&v| vec![v, -v, 0.5 * v]).collect()
    }

    #[test]
    fn difference_matrix_is_mean_absolute_difference() {
        let d = DifferenceMatrix::new(&frames(&[0.0, 1.0]), &frames(&[1.0, 3.0, 0.0]));
        assert_eq!((d.reference, d.query), (2, 3));
        // |1-0| per unit of the pattern (1 + 1 + 0.5) / 3.
        assert!((d.get(0, 0) - 2.5 / 3.0).abs() < 1e-6);
        assert!((d.get(1, 0)).abs() < 1e-6);
        assert!((d.get(1, 1) - 5.0 / 3.0).abs() < 1e-6);
        assert!((d.get(0, 2)).abs() < 1e-6);
    }

    #[test]
    fn enhancement_standardises_each_window() {
        let d = DifferenceMatrix {
            reference: 4,
            query: 1,
            data: vec![1.0, 3.0, 1.0, 3.0],
        };
        let e = d.enhanced(100);
        // Whole column is one window: mean 2, std 1.
        assert_eq!(e.data, vec![-1.0, 1.0, -1.0, 1.0]);
    }

    #[test]
    fn line_search_finds_the_diagonal_and_a_faster_traverse() {
        // Query frame q is reference frame 2q + 3: a traverse at twice the speed.
        let reference: Vec<f32> = (0..40)
            .map(|i| ((i as f32 * 12.9898).sin() * 43758.547).fract())
            .collect();
        let query: Vec<f32> = (0..10).map(|q| reference[2 * q + 3]).collect();
        let d = DifferenceMatrix::new(&frames(&reference), &frames(&query)).enhanced(10);
        let params = SeqSlamParams {
            enhance_window: 10,
            seq_len: 4,
            velocities: vec![1.0, 2.0],
        };
        let starts: Vec<usize> = (0..40).collect();
        let costs = d.line_costs(2, &starts, &params);
        let best = (0..40)
            .min_by(|&a, &b| costs[a].total_cmp(&costs[b]))
            .unwrap();
        assert_eq!(best, 7);
        let slow = SeqSlamParams {
            velocities: vec![1.0],
            ..params
        };
        let costs_slow = d.line_costs(2, &starts, &slow);
        assert!(costs_slow[7] > costs[7]);
        // Lines leaving the matrix are refused.
        assert!(costs[39].is_infinite());
        assert!(d
            .line_costs(8, &starts, &slow)
            .iter()
            .all(|c| c.is_infinite()));
    }
}
