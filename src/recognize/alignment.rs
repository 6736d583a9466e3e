//! Scoring a short burst of k query frames against an f-frame template (k <= f).
//!
//! A stored template is the concatenation of f unit frame descriptors scaled by 1/sqrt(f), so one
//! stored frame segment `s` relates to the unit frame `t` by `t = sqrt(f) * s`, and the per-frame
//! cosine with a unit query frame `q` is `sqrt(f) * <q, s>`. The burst's score at offset `o` is the
//! mean over its frames, `sqrt(f)/k * sum_j <q_j, s_{o+j}>`, and the template's score is the best
//! offset. For k == f this is exactly the cosine of the two concatenations, so a full burst scores
//! the same as a full sequence feature.

use super::kernels::dot;

/// Best-alignment score of `frames` (k unit frames of `frame_len`, concatenated) inside `template`
/// (f frames of `frame_len`, stored scaled by 1/sqrt(f)).
///
/// Callers guarantee `frame_len > 0`, `template.len() == f * frame_len`, `frames.len() == k *
/// frame_len` and `1 <= k <= f`; with other shapes the result is meaningless but no panic occurs.
pub fn best_alignment(template: &[f32], frames: &[f32], frame_len: usize) -> f32 {
    if frame_len == 0 {
        return f32::NEG_INFINITY;
    }
    best_alignment_by(template.len() / frame_len, frames, frame_len, |at, q| {
        dot(q, &template[at * frame_len..(at + 1) * frame_len])
    })
}

/// [`best_alignment`] against a template of `f` stored frames that `frame_dot(at, q)` reads: the
/// dot of stored frame `at` with query frame `q` (how int8 rows take part without a read-back).
pub(crate) fn best_alignment_by<D: Fn(usize, &[f32]) -> f32>(
    f: usize,
    frames: &[f32],
    frame_len: usize,
    frame_dot: D,
) -> f32 {
    if frame_len == 0 {
        return f32::NEG_INFINITY;
    }
    let k = frames.len() / frame_len;
    if k == 0 || k > f {
        return f32::NEG_INFINITY;
    }
    (0..=f - k)
        .map(|offset| alignment_at_by(f, frames, frame_len, offset, &frame_dot))
        .fold(f32::NEG_INFINITY, f32::max)
}

/// The score of `frames` against `template` at one `offset` (in frames), scaled as
/// [`best_alignment`]'s; `NEG_INFINITY` when the burst does not fit there.
pub fn alignment_at(template: &[f32], frames: &[f32], frame_len: usize, offset: usize) -> f32 {
    if frame_len == 0 {
        return f32::NEG_INFINITY;
    }
    alignment_at_by(
        template.len() / frame_len,
        frames,
        frame_len,
        offset,
        |at, q| dot(q, &template[at * frame_len..(at + 1) * frame_len]),
    )
}

fn alignment_at_by<D: Fn(usize, &[f32]) -> f32>(
    f: usize,
    frames: &[f32],
    frame_len: usize,
    offset: usize,
    frame_dot: D,
) -> f32 {
    let k = frames.len() / frame_len;
    if k == 0 || offset + k > f {
        return f32::NEG_INFINITY;
    }
    let scale = (f as f32).sqrt() / k as f32;
    let total: f32 = frames
        .chunks_exact(frame_len)
        .enumerate()
        .map(|(j, q)| frame_dot(offset + j, q))
        .sum();
    total * scale
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(v: &[f32]) -> Vec<f32> {
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.iter().map(|x| x / n).collect()
    }

    /// f unit frames -> stored template (concatenation scaled by 1/sqrt(f)).
    fn template_of(frames: &[Vec<f32>]) -> Vec<f32> {
        let s = 1.0 / (frames.len() as f32).sqrt();
        frames.iter().flatten().map(|x| x * s).collect()
    }

    #[test]
    fn the_best_alignment_is_the_best_single_offset() {
        let frames: Vec<Vec<f32>> = (0..4)
            .map(|i| unit(&[1.0 + i as f32, 0.5, (i * i) as f32, 0.1]))
            .collect();
        let t = template_of(&frames);
        let q: Vec<f32> = [unit(&[0.3, 1.0, 2.0, 0.0]), unit(&[1.0, 0.0, 0.5, 0.5])].concat();
        let by_offset: Vec<f32> = (0..3).map(|o| alignment_at(&t, &q, 4, o)).collect();
        let best = by_offset.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        assert!((best - best_alignment(&t, &q, 4)).abs() < 1e-6);
        assert_eq!(
            alignment_at(&t, &q, 4, 3),
            f32::NEG_INFINITY,
            "the burst does not fit"
        );
        assert_eq!(alignment_at(&t, &q, 0, 0), f32::NEG_INFINITY);
    }

    #[test]
    fn single_frame_finds_its_position() {
        let frames = vec![
            unit(&[1.0, 0.0, 0.0]),
            unit(&[0.0, 1.0, 0.0]),
            unit(&[0.0, 0.0, 1.0]),
        ];
        let t = template_of(&frames);
        for fr in &frames {
            let got = best_alignment(&t, fr, 3);
            assert!((got - 1.0).abs() < 1e-6, "{got}");
        }
        // A frame orthogonal to all stored frames scores 0 at every offset.
        let t2 = template_of(&frames[..2]);
        assert!(best_alignment(&t2, &frames[2], 3).abs() < 1e-6);
    }

    #[test]
    fn two_frames_score_mean_of_best_offset() {
        let a = unit(&[1.0, 0.0]);
        let b = unit(&[0.0, 1.0]);
        let c = unit(&[1.0, 1.0]);
        let t = template_of(&[a.clone(), b.clone(), c.clone()]);
        // Query (b, c) matches offset 1 exactly.
        let q: Vec<f32> = [b.clone(), c.clone()].concat();
        assert!((best_alignment(&t, &q, 2) - 1.0).abs() < 1e-6);
        // Query (a, a): offset 0 -> (1 + 0)/2, offset 1 -> (0 + 0.7071)/2; best is 0.5.
        let q2: Vec<f32> = [a.clone(), a.clone()].concat();
        assert!((best_alignment(&t, &q2, 2) - 0.5).abs() < 1e-6);
    }

    #[test]
    fn full_length_equals_plain_cosine_of_concatenations() {
        let frames_t = vec![
            unit(&[0.3, 0.1, 0.9, 0.2]),
            unit(&[0.5, 0.5, 0.1, 0.0]),
            unit(&[0.0, 0.2, 0.4, 0.8]),
        ];
        let frames_q = vec![
            unit(&[0.2, 0.1, 0.8, 0.3]),
            unit(&[0.9, 0.1, 0.1, 0.1]),
            unit(&[0.1, 0.1, 0.1, 0.9]),
        ];
        let t = template_of(&frames_t);
        let q_seq = template_of(&frames_q);
        let plain = dot(&q_seq, &t);
        let aligned = best_alignment(&t, &frames_q.concat(), 4);
        assert!((plain - aligned).abs() < 1e-6, "{plain} vs {aligned}");
    }

    #[test]
    fn bad_shapes_do_not_panic() {
        assert_eq!(best_alignment(&[1.0], &[1.0], 0), f32::NEG_INFINITY);
        assert_eq!(best_alignment(&[1.0], &[1.0, 0.0], 1), f32::NEG_INFINITY);
        assert_eq!(best_alignment(&[1.0], &[], 1), f32::NEG_INFINITY);
    }
}
