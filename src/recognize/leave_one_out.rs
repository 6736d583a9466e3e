//! Calibration samples from the map itself: each sampled template is queried (as a burst of its
//! own middle frames) against the map without it and, where the index knows conditions
//! ([`TemplateIndex::with_conditions`]), without every template of its condition, of any place.
//! Its place then has to be found through templates of *other* conditions while no impostor can
//! win on a shared condition: the situation of a query taken in a condition the map does not
//! hold. Whether the best place is its own place is the sample's label.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::calibration::{lead_share, CalibrationSample, LEAD_SHARE_RANKS};
use super::compact::SplitMix64;
use super::index::{IndexError, TemplateIndex};

/// Default cap on the samples of one calibration. At 10,000 places each sample is a two-stage
/// query on the one training thread (about 9 ms: 1,200 samples took 11.2 s of the loadtest's
/// retrain), and a fit wants a few hundred; 300 per query length keeps the retrain within 30 s.
pub const DEFAULT_LOO_SAMPLES: usize = 300;

/// How leave-one-out samples are drawn.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(default)]
pub struct LeaveOneOutConfig {
    /// At most this many samples (a seeded sample of the candidates above it).
    pub max_samples: usize,
    pub seed: u64,
}

impl Default for LeaveOneOutConfig {
    fn default() -> Self {
        LeaveOneOutConfig {
            max_samples: DEFAULT_LOO_SAMPLES,
            seed: 0x4c4f_4f31,
        }
    }
}

/// Rows that can be left out: those whose place keeps a row when the row is held out with its
/// condition ([`TemplateIndex::held_out_with`]), so that the right answer is still in the map.
pub fn candidate_rows(index: &TemplateIndex) -> Vec<usize> {
    (0..index.places())
        .flat_map(|p| {
            let rows = index.place_rows(p);
            rows.clone().filter(move |&row| {
                let held_out = index.held_out_with(row);
                rows.clone().any(|r| !held_out(r))
            })
        })
        .collect()
}

/// The first frame and the number of frames of a row that a query of `query_frames` takes (its
/// middle ones).
fn query_frame_span(
    index: &TemplateIndex,
    frame_len: usize,
    query_frames: usize,
) -> (usize, usize) {
    let frames_per_row = index.dim() / frame_len;
    let k = query_frames.clamp(1, frames_per_row);
    ((frames_per_row - k) / 2, k)
}

/// Frames `first..first + k` of a row, concatenated, as a query burst; `None` when the row is
/// missing or one of those frames carries no descriptor (all zero).
fn query_frames_of(
    index: &TemplateIndex,
    row: usize,
    first: usize,
    k: usize,
    frame_len: usize,
) -> Option<Vec<f32>> {
    let values = index.row(row)?;
    let burst = values
        .get(first * frame_len..(first + k) * frame_len)?
        .to_vec();
    let blank = burst.chunks(frame_len).any(|f| f.iter().all(|&v| v == 0.0));
    (!blank).then_some(burst)
}

/// The candidate rows, or a seeded sample of `cfg.max_samples` of them, ascending.
fn sampled_rows(index: &TemplateIndex, cfg: &LeaveOneOutConfig) -> Vec<usize> {
    let mut rows = candidate_rows(index);
    if rows.len() > cfg.max_samples {
        let mut rng = SplitMix64::new(cfg.seed);
        for i in 0..cfg.max_samples {
            let j = i + rng.below(rows.len() - i);
            rows.swap(i, j);
        }
        rows.truncate(cfg.max_samples);
        rows.sort_unstable();
    }
    rows
}

/// Leave-one-out queries answered by a subset of the rows, for a curve over subsets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SubsetRecall {
    /// Queries asked (the same sampled rows for every subset), and those whose best place was
    /// their own.
    pub samples: usize,
    pub correct: usize,
}

/// The queries of [`leave_one_out_samples`] (exact scan), each answered once per subset: only
/// the rows `answers[s][row]` is true for may answer, besides the query's own row and condition
/// being held out. A subset that drops all of a query's place's other rows makes that query a
/// miss, so a curve over nested subsets (smaller gammas' templates) shows what pruning costs.
/// The query rows themselves come from the full index, so every subset meets the same queries.
pub fn leave_one_out_recall_of_subsets(
    index: &TemplateIndex,
    frame_len: usize,
    query_frames: usize,
    answers: &[Vec<bool>],
    cfg: &LeaveOneOutConfig,
) -> Result<Vec<SubsetRecall>, IndexError> {
    if frame_len == 0 || index.dim() % frame_len != 0 {
        return Err(IndexError::FrameLen {
            dim: index.dim(),
            frame_len,
        });
    }
    if let Some(bad) = answers.iter().find(|a| a.len() != index.len()) {
        return Err(IndexError::SubsetLen {
            rows: index.len(),
            got: bad.len(),
        });
    }
    let (first, k) = query_frame_span(index, frame_len, query_frames);
    let place_of = index.place_of_rows();
    let outcomes: Vec<Option<Vec<bool>>> = sampled_rows(index, cfg)
        .par_iter()
        .map(|&row| {
            let Some(burst) = query_frames_of(index, row, first, k, frame_len) else {
                return Ok(None);
            };
            let frames: Vec<&[f32]> = burst.chunks(frame_len).collect();
            let held_out = index.held_out_with(row);
            let own = index.place_ids()[place_of[row]];
            answers
                .iter()
                .map(|answering| {
                    let ranked = index.score_places_frames_excluding(
                        &frames,
                        frame_len,
                        |r| held_out(r) || !answering[r],
                        1,
                    )?;
                    Ok(ranked
                        .first()
                        .is_some_and(|best| best.score.is_finite() && best.place == own))
                })
                .collect::<Result<Vec<bool>, IndexError>>()
                .map(Some)
        })
        .collect::<Result<_, IndexError>>()?;
    let asked: Vec<Vec<bool>> = outcomes.into_iter().flatten().collect();
    Ok((0..answers.len())
        .map(|s| SubsetRecall {
            samples: asked.len(),
            correct: asked.iter().filter(|o| o[s]).count(),
        })
        .collect())
}

/// Samples for queries of `query_frames` frames of `frame_len` (the middle `query_frames` of each
/// left-out template), scored as the service scores such a query (`two_stage` when it would use
/// the compact form). Rows whose middle frames carry no descriptor are skipped.
pub fn leave_one_out_samples(
    index: &TemplateIndex,
    frame_len: usize,
    query_frames: usize,
    two_stage: bool,
    cfg: &LeaveOneOutConfig,
) -> Result<Vec<CalibrationSample>, IndexError> {
    if frame_len == 0 || index.dim() % frame_len != 0 {
        return Err(IndexError::FrameLen {
            dim: index.dim(),
            frame_len,
        });
    }
    let (first, k) = query_frame_span(index, frame_len, query_frames);
    let rows = sampled_rows(index, cfg);
    let place_of = index.place_of_rows();
    let samples: Vec<Option<CalibrationSample>> = rows
        .par_iter()
        .map(|&row| {
            let Some(burst) = query_frames_of(index, row, first, k, frame_len) else {
                return Ok(None);
            };
            let frames: Vec<&[f32]> = burst.chunks(frame_len).collect();
            let ranked = index.score_places_frames_without(
                &frames,
                frame_len,
                row,
                two_stage,
                LEAD_SHARE_RANKS,
            )?;
            let Some(best) = ranked.first() else {
                return Ok(None);
            };
            if !best.score.is_finite() {
                return Ok(None);
            }
            let scores: Vec<f32> = ranked.iter().map(|r| r.score).collect();
            Ok(Some(CalibrationSample {
                lead_share: lead_share(&scores),
                condition: index.condition_of_row(row),
                correct: best.place == index.place_ids()[place_of[row]],
            }))
        })
        .collect::<Result<_, IndexError>>()?;
    Ok(samples.into_iter().flatten().collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recognize::{IndexBuilder, TemplateMeta};

    #[test]
    fn samples_leave_their_own_row_out() {
        // Two places, two templates each; place 1's templates are near-copies, place 2's differ.
        let dim = 4;
        let mut b = IndexBuilder::new(dim);
        let rows = [
            (1, 0, [1.0, 0.0, 0.0, 0.0]),
            (1, 1, [0.99, 0.14, 0.0, 0.0]),
            (2, 0, [0.0, 0.0, 1.0, 0.0]),
            (2, 1, [0.0, 0.0, 0.0, 1.0]),
        ];
        for (place, template, v) in rows {
            b.add(TemplateMeta { place, template }, &v).unwrap();
        }
        let index = b.build();
        let samples =
            leave_one_out_samples(&index, dim, 1, false, &LeaveOneOutConfig::default()).unwrap();
        assert_eq!(samples.len(), 4);
        // Place 1's templates find each other, well ahead of place 2 (a lead share of 1 with two
        // places); place 2's orthogonal templates find nothing of their own, and the map without
        // them ties at 0 (share 0).
        assert!(samples[0].correct && samples[1].correct);
        assert_eq!((samples[0].lead_share, samples[1].lead_share), (1.0, 1.0));
        assert_eq!((samples[2].lead_share, samples[3].lead_share), (0.0, 0.0));
    }

    /// Three places seen in conditions 0 and 1. A condition-1 template looks like every other
    /// place's condition-1 template (the condition dominates), and like its own place's
    /// condition-0 template only through a smaller place-specific part.
    fn two_condition_map(with_conditions: bool) -> TemplateIndex {
        let dim = 5;
        let mut b = IndexBuilder::new(dim);
        for place in 0..3u64 {
            let mut own = [0.0f32; 5];
            own[place as usize] = 1.0;
            b.add(TemplateMeta { place, template: 0 }, &own).unwrap();
            let mut night = [0.0f32; 5];
            night[place as usize] = 0.4;
            // A place-specific tilt in the shared dimension, so places do not tie.
            night[4] = 1.0 + 0.1 * place as f32;
            b.add(TemplateMeta { place, template: 1 }, &night).unwrap();
        }
        let index = b.build();
        if with_conditions {
            index.with_conditions(|_, template| u32::try_from(template).ok())
        } else {
            index
        }
    }

    #[test]
    fn a_known_condition_is_held_out_with_the_row() {
        let cfg = LeaveOneOutConfig::default();
        // Without conditions a condition-1 template finds another place's condition-1 template.
        let plain = leave_one_out_samples(&two_condition_map(false), 5, 1, false, &cfg).unwrap();
        assert_eq!(plain.len(), 6);
        let night_right = |samples: &[CalibrationSample]| {
            samples
                .iter()
                .skip(1)
                .step_by(2)
                .filter(|s| s.correct)
                .count()
        };
        assert_eq!(night_right(&plain), 0);
        // With them the whole condition is held out and its own place is found.
        let index = two_condition_map(true);
        assert!(index.held_out_with(1)(3) && !index.held_out_with(1)(2));
        let held = leave_one_out_samples(&index, 5, 1, false, &cfg).unwrap();
        assert_eq!(held.len(), 6);
        assert_eq!(night_right(&held), 3);
        assert!(held.iter().all(|s| s.correct));
        // The two-stage scan holds the condition out as well: with a shortlist of 2 of the 3
        // places it draws the exact scan's samples.
        let compact = crate::recognize::CompactConfig {
            projection_dim: None,
            int8: true,
            shortlist: 2,
            center: false,
            ..Default::default()
        };
        let two_stage = two_condition_map(true)
            .with_compact_frames(compact, 5)
            .unwrap();
        let staged = leave_one_out_samples(&two_stage, 5, 1, true, &cfg).unwrap();
        assert_eq!(staged, held);
        // Row 1 is place 0's condition-1 template: its own place is found through its
        // condition-0 template (cosine 0.4 / |row|), not through itself or another place's
        // condition-1 template (both near 1).
        let night = two_stage.row(1).unwrap().to_vec();
        let ranked = two_stage
            .score_places_frames_without(&[&night], 5, 1, true, 3)
            .unwrap();
        assert_eq!(ranked[0].place, 0, "{ranked:?}");
        assert!(ranked.iter().all(|r| r.score < 0.5), "{ranked:?}");
        // A place holding a single condition has nothing left once it is held out: no sample.
        let mut b = IndexBuilder::new(2);
        for (place, template, v) in [(1, 0, [1.0, 0.0]), (1, 1, [0.9, 0.1]), (2, 0, [0.0, 1.0])] {
            b.add(TemplateMeta { place, template }, &v).unwrap();
        }
        let single = b.build().with_conditions(|_, _| Some(7));
        assert!(candidate_rows(&single).is_empty());
    }

    #[test]
    fn sampling_is_capped_and_deterministic() {
        let dim = 3;
        let mut b = IndexBuilder::new(dim);
        for place in 0..50u64 {
            for t in 0..2 {
                let v = [1.0 + place as f32, t as f32, 1.0];
                b.add(TemplateMeta { place, template: t }, &v).unwrap();
            }
        }
        b.add(
            TemplateMeta {
                place: 99,
                template: 0,
            },
            &[0.0, 1.0, 0.0],
        )
        .unwrap();
        let index = b.build();
        assert_eq!(
            candidate_rows(&index).len(),
            100,
            "the single-row place is no candidate"
        );
        let cfg = LeaveOneOutConfig {
            max_samples: 30,
            seed: 1,
        };
        let a = leave_one_out_samples(&index, dim, 1, false, &cfg).unwrap();
        assert_eq!(a.len(), 30);
        assert_eq!(
            a,
            leave_one_out_samples(&index, dim, 1, false, &cfg).unwrap()
        );
        assert!(leave_one_out_samples(&index, 2, 1, false, &cfg).is_err());
    }

    #[test]
    fn subsets_answer_the_same_queries_as_the_samples() {
        // Three places with a template per condition; condition 1 of place 3 looks like place 1.
        let dim = 4;
        let mut b = IndexBuilder::new(dim);
        let rows = [
            (1, 10, 0, [1.0, 0.1, 0.0, 0.0]),
            (1, 11, 1, [0.9, 0.3, 0.0, 0.1]),
            (1, 12, 2, [1.0, 0.0, 0.1, 0.0]),
            (2, 20, 0, [0.0, 1.0, 0.0, 0.1]),
            (2, 21, 1, [0.1, 0.9, 0.1, 0.0]),
            (2, 22, 2, [0.0, 1.0, 0.1, 0.1]),
            (3, 30, 0, [0.0, 0.0, 1.0, 0.2]),
            (3, 31, 1, [0.8, 0.2, 0.3, 0.0]),
            (3, 32, 2, [0.1, 0.0, 1.0, 0.1]),
        ];
        for (place, template, _, v) in rows {
            b.add(TemplateMeta { place, template }, &v).unwrap();
        }
        let conditions: std::collections::HashMap<(u64, u64), u32> =
            rows.iter().map(|&(p, t, c, _)| ((p, t), c)).collect();
        let index = b
            .build()
            .with_conditions(|p, t| conditions.get(&(p, t)).copied());
        let cfg = LeaveOneOutConfig::default();
        let samples = leave_one_out_samples(&index, dim, 1, false, &cfg).unwrap();
        let all = vec![true; index.len()];
        let none = vec![false; index.len()];
        // Only the first template of each place answers.
        let firsts: Vec<bool> = (0..index.len()).map(|r| r % 3 == 0).collect();
        let recall =
            leave_one_out_recall_of_subsets(&index, dim, 1, &[all, none, firsts.clone()], &cfg)
                .unwrap();
        assert_eq!(recall[0].samples, samples.len());
        assert_eq!(
            recall[0].correct,
            samples.iter().filter(|s| s.correct).count()
        );
        assert_eq!(recall[1].correct, 0);
        // With one template per place, a query from that template's own condition has no answer
        // left in its place, so at most the queries of the other two conditions can be right.
        assert!(recall[2].correct <= recall[2].samples * 2 / 3);
        let short = vec![true; index.len() - 1];
        assert!(matches!(
            leave_one_out_recall_of_subsets(&index, dim, 1, &[short], &cfg),
            Err(IndexError::SubsetLen { .. })
        ));
    }
}
