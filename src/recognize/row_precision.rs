//! The precision the exact rows of an index could be kept in, and what a row reads back as in
//! each: the recall cost of leaner rows (issue 12) is measured by scoring the read-back rows,
//! before any storage keeps them that way.
//!
//! int8 quantises each frame of a row on its own symmetric scale (`max |x| / 127`), as the compact
//! rows do per row: one scale per frame keeps a frame with small values (a dark frame's HOG) from
//! losing its resolution to a bright neighbour in the same template.

use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::compact::quantise_into;

/// Storage precision of an exact row.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RowPrecision {
    /// 4 bytes a value: the rows as given.
    #[default]
    F32,
    /// 1 byte a value plus one f32 scale per frame.
    Int8,
}

impl RowPrecision {
    pub fn label(self) -> &'static str {
        match self {
            RowPrecision::F32 => "f32",
            RowPrecision::Int8 => "int8",
        }
    }

    /// Bytes a row of `frames` frames of `frame_len` values takes in this precision.
    pub fn row_bytes(self, frames: usize, frame_len: usize) -> usize {
        match self {
            RowPrecision::F32 => frames * frame_len * 4,
            RowPrecision::Int8 => frames * (frame_len + 4),
        }
    }

    /// `row` as this precision gives it back: each `frame_len`-long frame quantised on its own
    /// scale and dequantised (a row whose length is not a multiple of `frame_len` is one frame).
    pub fn read_back(self, row: &[f32], frame_len: usize) -> Vec<f32> {
        match self {
            RowPrecision::F32 => row.to_vec(),
            RowPrecision::Int8 => {
                let segment = if frame_len > 0 && row.len() % frame_len == 0 {
                    frame_len
                } else {
                    row.len().max(1)
                };
                let mut codes = vec![0i8; segment];
                let mut out = Vec::with_capacity(row.len());
                for frame in row.chunks(segment) {
                    let scale = quantise_into(frame, &mut codes[..frame.len()]);
                    out.extend(codes[..frame.len()].iter().map(|&c| f32::from(c) * scale));
                }
                out
            }
        }
    }
}

impl FromStr for RowPrecision {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "f32" => Ok(RowPrecision::F32),
            "int8" => Ok(RowPrecision::Int8),
            other => Err(format!("row precision {other:?}: expected f32 or int8")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn int8_rows_read_back_within_half_a_step_of_each_frames_scale() {
        // Two frames of very different magnitude: each keeps its own resolution.
        let row: Vec<f32> = (0..8)
            .map(|i| (i as f32 - 3.5) * 0.1)
            .chain((0..8).map(|i| (i as f32) * 1e-4))
            .collect();
        let back = RowPrecision::Int8.read_back(&row, 8);
        assert_eq!(back.len(), row.len());
        for (frame, got) in row.chunks(8).zip(back.chunks(8)) {
            let step = frame.iter().fold(0.0f32, |m, x| m.max(x.abs())) / 127.0;
            for (x, y) in frame.iter().zip(got) {
                assert!((x - y).abs() <= 0.5 * step + 1e-9, "{x} read back as {y}");
            }
        }
        // The small frame is not flattened to zero, as one scale for the whole row would do.
        assert!(back[9..16].iter().all(|&y| y > 0.0));
        assert_eq!(RowPrecision::F32.read_back(&row, 8), row);
    }

    #[test]
    fn zero_frames_stay_zero_and_odd_lengths_are_one_frame() {
        let back = RowPrecision::Int8.read_back(&[0.0, 0.0, 0.5, -0.25, 1.0], 2);
        assert_eq!(back.len(), 5);
        assert!((back[4] - 1.0).abs() < 1e-6);
        assert_eq!(RowPrecision::Int8.read_back(&[0.0; 4], 2), vec![0.0; 4]);
    }

    #[test]
    fn row_bytes_and_parsing() {
        assert_eq!(RowPrecision::F32.row_bytes(3, 3780), 45_360);
        assert_eq!(RowPrecision::Int8.row_bytes(3, 3780), 11_352);
        assert_eq!("int8".parse::<RowPrecision>(), Ok(RowPrecision::Int8));
        assert!("f16".parse::<RowPrecision>().is_err());
    }
}
