//! Separable resampling of a [`Frame`] to a working size.
//!
//! Shrinking an axis averages the exact source area each output pixel covers (fractional coverage at the
//! edges), so no source pixel is skipped and thumbnails do not alias; growing an axis interpolates linearly
//! between pixel centres. Both are precomputed per axis as tap tables, so the per-pixel work is a short
//! multiply-add loop with no allocation.

use super::Frame;

/// For one axis: output index -> (first source index, weights for consecutive source samples).
struct AxisTaps {
    starts: Vec<usize>,
    offsets: Vec<usize>,
    weights: Vec<f32>,
}

impl AxisTaps {
    fn taps(&self, out: usize) -> (usize, &[f32]) {
        let weights = &self.weights[self.offsets[out]..self.offsets[out + 1]];
        (self.starts[out], weights)
    }

    fn new(src: usize, dst: usize) -> AxisTaps {
        let mut taps = AxisTaps {
            starts: Vec::with_capacity(dst),
            offsets: Vec::with_capacity(dst + 1),
            weights: Vec::new(),
        };
        taps.offsets.push(0);
        if src == 0 {
            for _ in 0..dst {
                taps.starts.push(0);
                taps.offsets.push(0);
            }
            return taps;
        }
        let scale = src as f64 / dst as f64;
        for out in 0..dst {
            if dst <= src {
                // Area: the output pixel covers [out*scale, (out+1)*scale) in source coordinates.
                let lo = out as f64 * scale;
                let hi = ((out + 1) as f64 * scale).min(src as f64);
                let first = lo.floor() as usize;
                let last = (hi.ceil() as usize).clamp(first + 1, src);
                taps.starts.push(first);
                for j in first..last {
                    let overlap = (hi.min((j + 1) as f64) - lo.max(j as f64)).max(0.0);
                    taps.weights.push((overlap / scale) as f32);
                }
            } else {
                // Bilinear between source pixel centres, clamped at the borders.
                let centre = ((out as f64 + 0.5) * scale - 0.5).clamp(0.0, (src - 1) as f64);
                let first = centre.floor() as usize;
                let frac = (centre - first as f64) as f32;
                taps.starts.push(first);
                taps.weights.push(1.0 - frac);
                if first + 1 < src {
                    taps.weights.push(frac);
                }
            }
            taps.offsets.push(taps.weights.len());
        }
        taps
    }
}

/// Resampled copy of `frame` at `width x height` (see the module docs for the filter).
pub fn resize(frame: &Frame, width: u32, height: u32) -> Frame {
    if !frame.is_consistent() || frame.pixel_count() == 0 || width == 0 || height == 0 {
        return Frame::zeros(width, height, frame.channels.clamp(1, 3));
    }
    if (frame.width, frame.height) == (width, height) {
        return frame.clone();
    }
    let source = Plane {
        samples: &frame.data,
        width: frame.width as usize,
        height: frame.height as usize,
        channels: frame.channels as usize,
    };
    Frame {
        width,
        height,
        channels: frame.channels,
        data: resample(&source, width as usize, height as usize, 1.0),
    }
}

/// One-channel frame at `width x height` resampled straight from 8-bit samples (`src_width` per row),
/// scaled to [0,1]: the same values as building the full-size frame and resizing it, without the
/// full-size f32 copy a decoded query would otherwise pass through.
pub fn resize_gray8(
    samples: &[u8],
    src_width: u32,
    src_height: u32,
    width: u32,
    height: u32,
) -> Frame {
    let pixels = src_width as usize * src_height as usize;
    if samples.len() != pixels || pixels == 0 || width == 0 || height == 0 {
        return Frame::zeros(width, height, 1);
    }
    let source = Plane {
        samples,
        width: src_width as usize,
        height: src_height as usize,
        channels: 1,
    };
    Frame {
        width,
        height,
        channels: 1,
        data: resample(&source, width as usize, height as usize, 1.0 / 255.0),
    }
}

/// Row-major samples with interleaved channels, of any type that widens to f32.
struct Plane<'a, T> {
    samples: &'a [T],
    width: usize,
    height: usize,
    channels: usize,
}

/// The resampled samples at `dst_w x dst_h`, each multiplied by `gain` (folded into the vertical
/// taps, so it costs nothing per pixel).
fn resample<T: Copy + Into<f32>>(
    src: &Plane<'_, T>,
    dst_w: usize,
    dst_h: usize,
    gain: f32,
) -> Vec<f32> {
    let channels = src.channels;
    // Vertical pass first: it works on whole rows (a vectorisable multiply-add per tap) and, when shrinking,
    // leaves only `dst_h` rows for the horizontal pass, whose gather cannot vectorise as well.
    let y_taps = AxisTaps::new(src.height, dst_h);
    let src_stride = src.width * channels;
    let mut mid = vec![0.0f32; src_stride * dst_h];
    for (out_y, mid_row) in mid.chunks_exact_mut(src_stride).enumerate() {
        let (start, weights) = y_taps.taps(out_y);
        for (k, &w) in weights.iter().enumerate() {
            let w = w * gain;
            let src_row = &src.samples[(start + k) * src_stride..(start + k + 1) * src_stride];
            for (out, &v) in mid_row.iter_mut().zip(src_row) {
                *out += w * v.into();
            }
        }
    }

    let x_taps = AxisTaps::new(src.width, dst_w);
    let dst_stride = dst_w * channels;
    let mut data = vec![0.0f32; dst_stride * dst_h];
    if channels == 3 {
        horizontal::<3>(&mid, src_stride, &x_taps, &mut data, dst_stride);
    } else {
        horizontal::<1>(&mid, src_stride, &x_taps, &mut data, dst_stride);
    }
    data
}

fn horizontal<const C: usize>(
    src: &[f32],
    src_stride: usize,
    taps: &AxisTaps,
    dst: &mut [f32],
    dst_stride: usize,
) {
    for (src_row, dst_row) in src
        .chunks_exact(src_stride)
        .zip(dst.chunks_exact_mut(dst_stride))
    {
        for (out_x, out_px) in dst_row.chunks_exact_mut(C).enumerate() {
            let (start, weights) = taps.taps(out_x);
            let run = &src_row[start * C..(start + weights.len()) * C];
            let mut acc = [0.0f32; C];
            for (&w, px) in weights.iter().zip(run.chunks_exact(C)) {
                for c in 0..C {
                    acc[c] += w * px[c];
                }
            }
            out_px.copy_from_slice(&acc);
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn ramp(width: u32, height: u32) -> Frame {
        let data = (0..height)
            .flat_map(|y| (0..width).map(move |x| (x + 3 * y) as f32 / 100.0))
            .collect();
        Frame::new(width, height, 1, data).unwrap()
    }

    #[test]
    fn area_halving_averages_2x2_blocks() {
        let frame = Frame::new(4, 2, 1, vec![0., 1., 2., 3., 4., 5., 6., 7.]).unwrap();
        let half = frame.resize(2, 1);
        assert_eq!(half.data, vec![2.5, 4.5]);
    }

    #[test]
    fn shrinking_preserves_the_mean() {
        let frame = ramp(37, 23);
        let small = frame.resize(5, 3);
        let mean = |f: &Frame| f.data.iter().sum::<f32>() / f.data.len() as f32;
        assert!((mean(&frame) - mean(&small)).abs() < 1e-4);
    }

    #[test]
    fn constant_stays_constant_up_and_down() {
        let frame = Frame::new(7, 5, 3, vec![0.25; 7 * 5 * 3]).unwrap();
        for (w, h) in [(3, 2), (20, 11), (7, 9), (1, 1)] {
            let out = frame.resize(w, h);
            assert_eq!(out.data.len(), (w * h * 3) as usize);
            assert!(out.data.iter().all(|&v| (v - 0.25).abs() < 1e-6), "{w}x{h}");
        }
    }

    #[test]
    fn upscaling_interpolates_between_centres() {
        let frame = Frame::new(2, 1, 1, vec![0.0, 1.0]).unwrap();
        let up = frame.resize(4, 1);
        // Output centres map to source x = -0.25 (clamped), 0.25, 0.75, 1.25 (clamped).
        let want = [0.0, 0.25, 0.75, 1.0];
        for (got, want) in up.data.iter().zip(want) {
            assert!((got - want).abs() < 1e-6, "{:?}", up.data);
        }
    }

    #[test]
    fn inconsistent_frame_gives_zeros_not_a_panic() {
        let frame = Frame {
            width: 4,
            height: 4,
            channels: 3,
            data: vec![0.5; 7],
        };
        assert_eq!(frame.resize(2, 2).data, vec![0.0; 12]);
        assert_eq!(frame.resize(4, 4).data, vec![0.0; 48]);
    }

    /// The largest absolute difference between two equally long sample runs.
    pub(crate) fn largest_difference(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    }

    /// The mean absolute difference between two equally long sample runs.
    pub(crate) fn mean_difference(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum::<f32>() / a.len().max(1) as f32
    }

    #[test]
    fn resizing_8_bit_samples_matches_resizing_their_frame() {
        let (w, h) = (61u32, 47u32);
        let samples: Vec<u8> = (0..w * h).map(|i| ((i * 37 + i / 7) % 256) as u8).collect();
        let frame = Frame::new(
            w,
            h,
            1,
            samples.iter().map(|&v| f32::from(v) / 255.0).collect(),
        )
        .unwrap();
        for (dw, dh) in [(16, 8), (61, 47), (30, 60), (1, 1)] {
            let direct = resize_gray8(&samples, w, h, dw, dh);
            let via_frame = frame.resize(dw, dh);
            assert_eq!((direct.width, direct.height, direct.channels), (dw, dh, 1));
            let worst = largest_difference(&direct.data, &via_frame.data);
            assert!(worst < 1e-5, "{dw}x{dh}: {worst}");
        }
        assert_eq!(resize_gray8(&samples[1..], w, h, 4, 4).data, vec![0.0; 16]);
    }

    #[test]
    fn empty_source_gives_zeros() {
        let frame = Frame::zeros(0, 0, 1);
        let out = frame.resize(3, 2);
        assert_eq!(out.data, vec![0.0; 6]);
    }
}
