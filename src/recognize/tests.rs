//! Tests of the index, the policy applied to it, frame alignment and the two-stage search.

use std::sync::Arc;

use proptest::prelude::*;

use super::compact::SplitMix64;
use super::*;

fn unit(v: &[f32]) -> Vec<f32> {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter().map(|x| x / n).collect()
}

fn meta(place: u64, template: u64) -> TemplateMeta {
    TemplateMeta { place, template }
}

fn index_of(dim: usize, rows: &[(u64, u64, Vec<f32>)]) -> TemplateIndex {
    let mut b = IndexBuilder::new(dim);
    for (p, t, v) in rows {
        b.add(meta(*p, *t), &unit(v)).unwrap();
    }
    b.build()
}

fn accept_all() -> MatchPolicy {
    MatchPolicy {
        threshold: -1.0,
        margin: 0.0,
    }
}

fn random_unit(rng: &mut SplitMix64, dim: usize) -> Vec<f32> {
    loop {
        let v: Vec<f32> = (0..dim).map(|_| rng.normal()).collect();
        if v.iter().any(|x| *x != 0.0) {
            return unit(&v);
        }
    }
}

/// Unit vector at cosine exactly `c` from the unit `base` along unit `other` (orthogonalised).
fn at_cosine(base: &[f32], other: &[f32], c: f32) -> Vec<f32> {
    let proj: f32 = base.iter().zip(other).map(|(a, b)| a * b).sum();
    let orth = unit(
        &other
            .iter()
            .zip(base)
            .map(|(o, b)| o - proj * b)
            .collect::<Vec<_>>(),
    );
    let s = (1.0 - c * c).sqrt();
    unit(
        &base
            .iter()
            .zip(&orth)
            .map(|(b, o)| c * b + s * o)
            .collect::<Vec<_>>(),
    )
}

/// Index of 3 places in 4-d: place 10 has templates e0 and e1, place 20 has e2, place 30 has
/// (e0 + e3)/sqrt 2.
fn small_index() -> TemplateIndex {
    index_of(
        4,
        &[
            (20, 0, vec![0.0, 0.0, 1.0, 0.0]),
            (10, 5, vec![1.0, 0.0, 0.0, 0.0]),
            (30, 1, vec![1.0, 0.0, 0.0, 1.0]),
            (10, 6, vec![0.0, 1.0, 0.0, 0.0]),
        ],
    )
}

#[test]
fn index_is_send_and_sync() {
    fn check<T: Send + Sync>() {}
    check::<TemplateIndex>();
}

#[test]
fn builder_groups_by_place_and_reports_sizes() {
    let idx = small_index();
    assert_eq!(idx.dim(), 4);
    assert_eq!(idx.len(), 4);
    assert_eq!(idx.places(), 3);
    assert_eq!(idx.bytes(), 4 * 4 * 4);
    assert_eq!(idx.place_ids(), &[10, 20, 30]);
    assert_eq!(idx.templates_of(10), Some(&[5u64, 6][..]));
    assert_eq!(idx.templates_of(99), None);
    // Rows were moved with their place: place 10's rows come first.
    assert_eq!(idx.row(0).as_deref(), Some(&[1.0, 0.0, 0.0, 0.0][..]));
    assert_eq!(idx.row(1).as_deref(), Some(&[0.0, 1.0, 0.0, 0.0][..]));
}

#[test]
fn argmax_over_places_with_max_over_templates() {
    let idx = small_index();
    // Query e1: place 10 via its second template (score 1), others 0.
    let r = idx
        .recognize(&[0.0, 1.0, 0.0, 0.0], 3, &accept_all())
        .unwrap();
    assert_eq!(r.decision, Decision::Accepted);
    let best = r.best.unwrap();
    assert_eq!((best.place, best.template), (10, 6));
    assert!((best.score - 1.0).abs() < 1e-6);
    // Query e3: place 30 (score 0.7071) beats place 10 (0).
    let r = idx
        .recognize(&[0.0, 0.0, 0.0, 1.0], 3, &accept_all())
        .unwrap();
    assert_eq!(r.best.unwrap().place, 30);
    assert!((r.best.unwrap().score - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6);
}

#[test]
fn place_with_one_strong_template_beats_uniformly_medium_place() {
    let mut rng = SplitMix64::new(1);
    let q = random_unit(&mut rng, 16);
    let others: Vec<Vec<f32>> = (0..4).map(|_| random_unit(&mut rng, 16)).collect();
    let mut b = IndexBuilder::new(16);
    // Place 1: one template at 0.9, two at 0.1; place 2: three templates at 0.8.
    b.add(meta(1, 0), &at_cosine(&q, &others[0], 0.1)).unwrap();
    b.add(meta(1, 1), &at_cosine(&q, &others[1], 0.9)).unwrap();
    b.add(meta(1, 2), &at_cosine(&q, &others[2], 0.1)).unwrap();
    for t in 0..3 {
        b.add(meta(2, t), &at_cosine(&q, &others[3], 0.8)).unwrap();
    }
    let idx = b.build();
    let ranked = idx.score_places(&q).unwrap();
    assert_eq!(ranked.len(), 2);
    assert_eq!((ranked[0].place, ranked[0].template), (1, 1));
    assert!((ranked[0].score - 0.9).abs() < 1e-5);
    assert_eq!((ranked[1].place, ranked[1].template), (2, 0)); // ties: first template
    assert!((ranked[1].score - 0.8).abs() < 1e-5);
}

#[test]
fn top_k_is_ordered_and_truncated() {
    let mut rng = SplitMix64::new(2);
    let q = random_unit(&mut rng, 8);
    let mut b = IndexBuilder::new(8);
    let cosines = [0.3, 0.9, 0.1, 0.7, 0.5];
    for (p, c) in cosines.iter().enumerate() {
        let other = random_unit(&mut rng, 8);
        b.add(meta(100 + p as u64, 0), &at_cosine(&q, &other, *c))
            .unwrap();
    }
    let idx = b.build();
    let r = idx.recognize(&q, 3, &accept_all()).unwrap();
    let places: Vec<u64> = r.ranked.iter().map(|s| s.place).collect();
    assert_eq!(places, vec![101, 103, 104]);
    assert!(r.ranked.windows(2).all(|w| w[0].score >= w[1].score));
    let all = idx.recognize(&q, 50, &accept_all()).unwrap();
    assert_eq!(all.ranked.len(), 5);
    assert_eq!(all.ranked, idx.score_places(&q).unwrap());
    let none = idx.recognize(&q, 0, &accept_all()).unwrap();
    assert!(none.ranked.is_empty());
    assert_eq!(none.best.unwrap().place, 101);
}

#[test]
fn equal_scores_rank_smaller_place_first() {
    let idx = index_of(2, &[(7, 0, vec![1.0, 0.0]), (3, 0, vec![1.0, 0.0])]);
    let ranked = idx.score_places(&[1.0, 0.0]).unwrap();
    assert_eq!(ranked[0].place, 3);
    assert_eq!(ranked[1].place, 7);
}

#[test]
fn below_threshold_is_unknown() {
    let idx = small_index();
    let policy = MatchPolicy {
        threshold: 0.8,
        margin: 0.0,
    };
    let r = idx.recognize(&[0.0, 0.0, 0.0, 1.0], 3, &policy).unwrap();
    assert_eq!(
        r.decision,
        Decision::Unknown {
            reason: UnknownReason::BelowThreshold
        }
    );
    assert_eq!(r.best.unwrap().place, 30); // still reported as the closest place
    assert!(r.accepted().is_none());
    let ok = idx.recognize(&[0.0, 0.0, 1.0, 0.0], 3, &policy).unwrap();
    assert_eq!(ok.accepted().map(|b| b.place), Some(20));
}

#[test]
fn margin_is_over_runner_up_place_not_second_template() {
    let mut rng = SplitMix64::new(3);
    let q = random_unit(&mut rng, 12);
    let mut b = IndexBuilder::new(12);
    // Place 1: templates at 0.9 and 0.89 (its own second template must not count).
    b.add(meta(1, 0), &at_cosine(&q, &random_unit(&mut rng, 12), 0.9))
        .unwrap();
    b.add(meta(1, 1), &at_cosine(&q, &random_unit(&mut rng, 12), 0.89))
        .unwrap();
    // Place 2 at 0.85: lead 0.05.
    b.add(meta(2, 0), &at_cosine(&q, &random_unit(&mut rng, 12), 0.85))
        .unwrap();
    let idx = b.build();
    let lenient = MatchPolicy {
        threshold: 0.5,
        margin: 0.04,
    };
    assert_eq!(
        idx.recognize(&q, 2, &lenient).unwrap().decision,
        Decision::Accepted
    );
    let strict = MatchPolicy {
        threshold: 0.5,
        margin: 0.06,
    };
    assert_eq!(
        idx.recognize(&q, 2, &strict).unwrap().decision,
        Decision::Unknown {
            reason: UnknownReason::BelowMargin
        }
    );
}

#[test]
fn single_place_skips_margin() {
    let idx = index_of(2, &[(5, 0, vec![1.0, 0.0]), (5, 1, vec![0.9, 0.1])]);
    let policy = MatchPolicy {
        threshold: 0.5,
        margin: 0.5,
    };
    let r = idx.recognize(&[1.0, 0.0], 1, &policy).unwrap();
    assert_eq!(r.decision, Decision::Accepted);
    let low = idx.recognize(&[0.0, 1.0], 1, &policy).unwrap();
    assert_eq!(
        low.decision,
        Decision::Unknown {
            reason: UnknownReason::BelowThreshold
        }
    );
}

#[test]
fn empty_index_is_unknown_but_still_validates() {
    let idx = TemplateIndex::empty(3);
    let r = idx
        .recognize(&[1.0, 0.0, 0.0], 5, &MatchPolicy::default())
        .unwrap();
    assert_eq!(
        r.decision,
        Decision::Unknown {
            reason: UnknownReason::EmptyIndex
        }
    );
    assert!(r.best.is_none() && r.ranked.is_empty());
    assert!(idx.score_places(&[1.0, 0.0, 0.0]).unwrap().is_empty());
    assert_eq!(
        idx.recognize(&[1.0, 0.0], 5, &MatchPolicy::default()),
        Err(IndexError::DimMismatch {
            expected: 3,
            got: 2
        })
    );
    let frames = idx
        .recognize_frames(&[&[1.0, 0.0, 0.0]], 3, 1, &MatchPolicy::default())
        .unwrap();
    assert_eq!(frames.decision, r.decision);
}

#[test]
fn bad_queries_are_typed_errors() {
    let idx = small_index();
    let p = MatchPolicy::default();
    assert_eq!(
        idx.recognize(&[1.0; 5], 1, &p),
        Err(IndexError::DimMismatch {
            expected: 4,
            got: 5
        })
    );
    assert_eq!(
        idx.recognize(&[1.0, f32::NAN, 0.0, 0.0], 1, &p),
        Err(IndexError::NonFinite { position: 1 })
    );
    assert_eq!(
        idx.recognize(&[0.0, 0.0, f32::INFINITY, 0.0], 1, &p),
        Err(IndexError::NonFinite { position: 2 })
    );
    assert_eq!(idx.recognize(&[0.0; 4], 1, &p), Err(IndexError::ZeroQuery));
    assert_eq!(
        idx.score_places(&[f32::NAN; 4]),
        Err(IndexError::NonFinite { position: 0 })
    );
    assert_eq!(
        TemplateIndex::empty(0).recognize(&[], 1, &p),
        Err(IndexError::ZeroDim)
    );
}

#[test]
fn builder_rejects_bad_templates() {
    let mut b = IndexBuilder::new(3);
    assert_eq!(
        b.add(meta(1, 1), &[1.0, 0.0]),
        Err(IndexError::DimMismatch {
            expected: 3,
            got: 2
        })
    );
    assert_eq!(
        b.add(meta(1, 1), &[1.0, f32::NAN, 0.0]),
        Err(IndexError::NonFinite { position: 1 })
    );
    b.add(meta(1, 1), &[1.0, 0.0, 0.0]).unwrap();
    assert_eq!(
        b.add(meta(1, 1), &[0.0, 1.0, 0.0]),
        Err(IndexError::DuplicateTemplate {
            place: 1,
            template: 1
        })
    );
    // The same template id under another place is a different template.
    b.add(meta(2, 1), &[0.0, 1.0, 0.0]).unwrap();
    assert_eq!(b.len(), 2);
    assert_eq!(
        IndexBuilder::new(0).add(meta(0, 0), &[]),
        Err(IndexError::ZeroDim)
    );
}

#[test]
fn non_unit_vectors_are_normalised_so_scores_stay_cosines() {
    let mut b = IndexBuilder::new(2);
    b.add(meta(1, 0), &[3.0, 4.0]).unwrap();
    b.add(meta(2, 0), &[0.0, 0.0]).unwrap(); // kept, scores 0
    let idx = b.build();
    let r = idx.score_places(&[30.0, 40.0]).unwrap();
    assert!((r[0].score - 1.0).abs() < 1e-6);
    assert_eq!(r[1].place, 2);
    assert_eq!(r[1].score, 0.0);
    let stored = idx.row(0).unwrap();
    assert!((stored[0] - 0.6).abs() < 1e-6 && (stored[1] - 0.8).abs() < 1e-6);
}

/// f unit frames -> sequence feature (concatenation scaled by 1/sqrt(f)).
fn sequence(frames: &[Vec<f32>]) -> Vec<f32> {
    let s = 1.0 / (frames.len() as f32).sqrt();
    frames.iter().flatten().map(|x| x * s).collect()
}

fn random_sequence_index(
    rng: &mut SplitMix64,
    places: u64,
    f: usize,
    frame_len: usize,
) -> (TemplateIndex, Vec<Vec<Vec<f32>>>) {
    let mut b = IndexBuilder::new(f * frame_len);
    let mut all = Vec::new();
    for p in 0..places {
        let frames: Vec<Vec<f32>> = (0..f).map(|_| random_unit(rng, frame_len)).collect();
        b.add(meta(p, 0), &sequence(&frames)).unwrap();
        all.push(frames);
    }
    (b.build(), all)
}

#[test]
fn full_burst_scores_equal_plain_cosine_of_sequence_features() {
    let mut rng = SplitMix64::new(4);
    let (idx, _) = random_sequence_index(&mut rng, 20, 3, 16);
    for _ in 0..5 {
        let q: Vec<Vec<f32>> = (0..3).map(|_| random_unit(&mut rng, 16)).collect();
        let refs: Vec<&[f32]> = q.iter().map(|v| v.as_slice()).collect();
        let by_frames = idx.score_places_frames(&refs, 16).unwrap();
        let plain = idx.score_places(&sequence(&q)).unwrap();
        assert_eq!(by_frames.len(), plain.len());
        for (a, b) in by_frames.iter().zip(&plain) {
            assert_eq!(a.place, b.place);
            assert!(
                (a.score - b.score).abs() < 1e-5,
                "{} vs {}",
                a.score,
                b.score
            );
        }
    }
}

#[test]
fn short_burst_matches_best_offset_inside_template() {
    let mut rng = SplitMix64::new(5);
    let (idx, frames) = random_sequence_index(&mut rng, 30, 5, 24);
    // Frames 2..4 of place 17, slightly perturbed: the best alignment is offset 2.
    let q: Vec<Vec<f32>> = frames[17][2..4]
        .iter()
        .map(|fr| at_cosine(fr, &random_unit(&mut rng, 24), 0.95))
        .collect();
    let refs: Vec<&[f32]> = q.iter().map(|v| v.as_slice()).collect();
    let r = idx
        .recognize_frames(&refs, 24, 3, &MatchPolicy::default())
        .unwrap();
    assert_eq!(r.decision, Decision::Accepted);
    let best = r.best.unwrap();
    assert_eq!(best.place, 17);
    assert!((best.score - 0.95).abs() < 1e-4, "{}", best.score);
    // A single stored frame is found at its own offset (4) with cosine 1.
    let single: Vec<&[f32]> = vec![&frames[17][4]];
    let one = idx.score_places_frames(&single, 24).unwrap();
    assert_eq!(one[0].place, 17);
    assert!((one[0].score - 1.0).abs() < 1e-5);
}

#[test]
fn burst_shape_errors() {
    let mut rng = SplitMix64::new(6);
    let (idx, frames) = random_sequence_index(&mut rng, 3, 3, 8);
    let p = MatchPolicy::default();
    let f0: &[f32] = &frames[0][0];
    assert_eq!(
        idx.recognize_frames(&[f0], 5, 1, &p),
        Err(IndexError::FrameLen {
            dim: 24,
            frame_len: 5
        })
    );
    assert_eq!(
        idx.recognize_frames(&[f0], 0, 1, &p),
        Err(IndexError::FrameLen {
            dim: 24,
            frame_len: 0
        })
    );
    assert_eq!(
        idx.recognize_frames(&[], 8, 1, &p),
        Err(IndexError::FrameCount { got: 0, max: 3 })
    );
    assert_eq!(
        idx.recognize_frames(&[f0; 4], 8, 1, &p),
        Err(IndexError::FrameCount { got: 4, max: 3 })
    );
    assert_eq!(
        idx.recognize_frames(&[f0, &f0[..7]], 8, 1, &p),
        Err(IndexError::DimMismatch {
            expected: 8,
            got: 7
        })
    );
    assert_eq!(
        idx.recognize_frames(&[f0, &[0.0; 8]], 8, 1, &p),
        Err(IndexError::ZeroQuery)
    );
}

fn random_index(seed: u64, places: usize, max_templates: usize, dim: usize) -> TemplateIndex {
    let mut rng = SplitMix64::new(seed);
    let mut b = IndexBuilder::new(dim);
    for p in 0..places {
        let templates = 1 + rng.below(max_templates);
        for t in 0..templates {
            // Random place ids exercise the grouping; collisions just merge places.
            let place = (rng.below(places * 2) as u64) << 8 | (p as u64 & 0xff);
            b.add(
                meta(place, t as u64 + 1000 * p as u64),
                &random_unit(&mut rng, dim),
            )
            .unwrap();
        }
    }
    b.build()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn parallel_scan_equals_sequential(
        seed in any::<u64>(),
        places in 1usize..40,
        max_templates in 1usize..5,
        dim in 1usize..70,
        top_k in 0usize..6,
    ) {
        let idx = random_index(seed, places, max_templates, dim);
        let mut rng = SplitMix64::new(seed ^ 0xabcd);
        let q = random_unit(&mut rng, dim);
        let policy = MatchPolicy { threshold: 0.1, margin: 0.05 };
        let seq = idx.score_places_mode(&q, ScanMode::Sequential).unwrap();
        let par = idx.score_places_mode(&q, ScanMode::Parallel).unwrap();
        prop_assert_eq!(&seq, &par);
        let auto = idx.clone().with_parallel_min_bytes(0).score_places_mode(&q, ScanMode::Auto).unwrap();
        prop_assert_eq!(&seq, &auto);
        prop_assert_eq!(
            idx.recognize_mode(&q, top_k, &policy, ScanMode::Sequential).unwrap(),
            idx.recognize_mode(&q, top_k, &policy, ScanMode::Parallel).unwrap()
        );
        // Frame bursts: single-frame queries over dim-long "frames" (f = 1) and k = 1 of f = dim.
        let frames: Vec<&[f32]> = vec![&q];
        prop_assert_eq!(
            idx.score_places_frames_mode(&frames, dim, ScanMode::Sequential).unwrap(),
            idx.score_places_frames_mode(&frames, dim, ScanMode::Parallel).unwrap()
        );
        let tiny = [1.0f32];
        let one: Vec<&[f32]> = vec![&tiny];
        prop_assert_eq!(
            idx.score_places_frames_mode(&one, 1, ScanMode::Sequential).unwrap(),
            idx.score_places_frames_mode(&one, 1, ScanMode::Parallel).unwrap()
        );
    }
}

/// Non-negative "descriptor-like" data: a shared positive background plus a place-specific
/// pattern plus per-template noise, so all cosines are high and close, as with HOG.
struct ClusteredData {
    dim: usize,
    background: Vec<f32>,
    centres: Vec<Vec<f32>>,
}

impl ClusteredData {
    fn new(rng: &mut SplitMix64, places: usize, dim: usize) -> Self {
        let background: Vec<f32> = (0..dim).map(|_| 0.5 + rng.unit_f32()).collect();
        let centres = (0..places)
            .map(|_| (0..dim).map(|_| rng.unit_f32().powi(3)).collect())
            .collect();
        ClusteredData {
            dim,
            background,
            centres,
        }
    }

    fn sample(&self, rng: &mut SplitMix64, place: usize, noise: f32) -> Vec<f32> {
        let v: Vec<f32> = (0..self.dim)
            .map(|i| {
                (self.background[i] + self.centres[place][i] + noise * rng.unit_f32()).max(0.0)
            })
            .collect();
        unit(&v)
    }

    fn index(&self, rng: &mut SplitMix64, templates: usize, noise: f32) -> TemplateIndex {
        let mut b = IndexBuilder::new(self.dim);
        for p in 0..self.centres.len() {
            for t in 0..templates {
                b.add(meta(p as u64, t as u64), &self.sample(rng, p, noise))
                    .unwrap();
            }
        }
        b.build()
    }
}

fn compact_configs() -> Vec<CompactConfig> {
    let base = CompactConfig {
        projection_dim: Some(64),
        int8: true,
        shortlist: 10,
        center: true,
        seed: 11,
        ..CompactConfig::default()
    };
    vec![
        base,
        CompactConfig {
            int8: false,
            ..base
        },
        CompactConfig {
            projection_dim: None,
            ..base
        },
    ]
}

#[test]
fn two_stage_equals_exact_on_well_separated_data() {
    let mut rng = SplitMix64::new(7);
    let data = ClusteredData::new(&mut rng, 200, 256);
    let idx = data.index(&mut rng, 3, 0.2);
    let policy = MatchPolicy {
        threshold: 0.5,
        margin: 0.0,
    };
    for cfg in compact_configs() {
        let two = idx.clone().with_compact(cfg).unwrap();
        assert!(two.compact_bytes() < two.bytes());
        for _ in 0..40 {
            let place = rng.below(200);
            let q = data.sample(&mut rng, place, 0.2);
            let exact = idx.recognize(&q, 5, &policy).unwrap();
            let fast = two.recognize_two_stage(&q, 5, &policy).unwrap();
            assert_eq!(exact.best.map(|b| b.place), Some(place as u64));
            // The answer and its exact score agree; lower ranks are near-ties between unrelated
            // places and may be cut by the shortlist, but every reported score is exact.
            assert_eq!(fast.best, exact.best, "config {cfg:?}");
            assert_eq!(fast.decision, exact.decision, "config {cfg:?}");
            let all = idx.score_places(&q).unwrap();
            for s in &fast.ranked {
                assert!(all.contains(s), "{s:?} is not an exact place score");
            }
        }
    }
}

#[test]
fn two_stage_agreement_rate_on_random_data() {
    // Harder data: more places, noisier templates and queries, so the exact top places are
    // close; measures how often the two-stage answer equals the exact best place.
    let mut rng = SplitMix64::new(8);
    let places = 400;
    let data = ClusteredData::new(&mut rng, places, 512);
    let idx = data.index(&mut rng, 3, 1.5);
    let cfg = CompactConfig {
        projection_dim: Some(128),
        int8: true,
        shortlist: 20,
        center: true,
        seed: 3,
        ..CompactConfig::default()
    };
    let two = idx.clone().with_compact(cfg).unwrap();
    assert_eq!(two.compact_bytes(), 1200 * 128 + 1200 * 8);
    let policy = accept_all();
    let trials = 200;
    let (mut agree_noisy, mut agree_random, mut correct_exact) = (0, 0, 0);
    for _ in 0..trials {
        let place = rng.below(places);
        let q = data.sample(&mut rng, place, 1.5);
        let exact = idx.recognize(&q, 1, &policy).unwrap().best.unwrap();
        let fast = two
            .recognize_two_stage(&q, 1, &policy)
            .unwrap()
            .best
            .unwrap();
        agree_noisy += usize::from(exact.place == fast.place);
        correct_exact += usize::from(exact.place == place as u64);
        // Query unrelated to any place: the exact best is decided by tiny differences.
        let noise: Vec<f32> = (0..512).map(|_| rng.unit_f32()).collect();
        let q = unit(&noise);
        let exact = idx.recognize(&q, 1, &policy).unwrap().best.unwrap();
        let fast = two
            .recognize_two_stage(&q, 1, &policy)
            .unwrap()
            .best
            .unwrap();
        agree_random += usize::from(exact.place == fast.place);
    }
    let rate = |n: usize| n as f64 / trials as f64;
    eprintln!(
        "two-stage agreement: noisy queries {:.3}, unrelated queries {:.3}; exact accuracy {:.3}",
        rate(agree_noisy),
        rate(agree_random),
        rate(correct_exact)
    );
    assert!(
        rate(agree_noisy) >= 0.95,
        "noisy agreement {}",
        rate(agree_noisy)
    );
    assert!(
        rate(agree_random) >= 0.2,
        "random agreement {}",
        rate(agree_random)
    );
}

/// Places that differ along a few strong directions, as descriptor spectra decay: each centre is
/// a positive background plus `rank` directions with weights falling as 1/sqrt(k); templates and
/// queries add isotropic noise on top.
struct DecayingSpectrum {
    background: Vec<f32>,
    centres: Vec<Vec<f32>>,
}

impl DecayingSpectrum {
    fn new(rng: &mut SplitMix64, places: usize, dim: usize, rank: usize) -> Self {
        let background: Vec<f32> = (0..dim).map(|_| 1.0 + rng.unit_f32()).collect();
        let directions: Vec<Vec<f32>> = (0..rank)
            .map(|_| (0..dim).map(|_| rng.normal()).collect())
            .collect();
        let centres = (0..places)
            .map(|_| {
                let mut c = vec![0.0f32; dim];
                for (k, d) in directions.iter().enumerate() {
                    let w = rng.normal() / ((k + 1) as f32).sqrt();
                    c.iter_mut().zip(d).for_each(|(c, v)| *c += w * v);
                }
                c
            })
            .collect();
        DecayingSpectrum {
            background,
            centres,
        }
    }

    fn sample(&self, rng: &mut SplitMix64, place: usize, noise: f32) -> Vec<f32> {
        let v: Vec<f32> = self.centres[place]
            .iter()
            .zip(&self.background)
            .map(|(c, b)| b + 0.1 * c + noise * rng.normal())
            .collect();
        unit(&v)
    }
}

#[test]
fn principal_directions_keep_the_exact_answer_more_often_than_random_ones() {
    // The same map and queries through the two-stage search with a coarse prefix (8 and 4 bits),
    // once with random and once with principal directions of the same size.
    let mut rng = SplitMix64::new(23);
    let (places, dim) = (300, 768);
    let data = DecayingSpectrum::new(&mut rng, places, dim, 96);
    let mut builder = IndexBuilder::new(dim);
    for p in 0..places {
        for t in 0..3 {
            builder
                .add(meta(p as u64, t), &data.sample(&mut rng, p, 0.02))
                .unwrap();
        }
    }
    let idx = builder.build();
    let queries: Vec<(usize, Vec<f32>)> = (0..200)
        .map(|_| {
            let place = rng.below(places);
            (place, data.sample(&mut rng, place, 0.15))
        })
        .collect();
    let policy = accept_all();
    let exact: Vec<u64> = queries
        .iter()
        .map(|(_, q)| idx.recognize(q, 1, &policy).unwrap().best.unwrap().place)
        .collect();
    for bits in [8u8, 4] {
        let agreement = |basis: ProjectionBasis| {
            let cfg = CompactConfig {
                projection_dim: Some(64),
                shortlist: 5,
                coarse_dim: Some(16),
                coarse_shortlist: 12,
                coarse_bits: bits,
                basis,
                ..CompactConfig::default()
            };
            let cfg = if bits == 4 {
                // 4-bit codes come in blocks of 64.
                CompactConfig {
                    coarse_dim: Some(64),
                    projection_dim: Some(96),
                    ..cfg
                }
            } else {
                cfg
            };
            let two = idx.clone().with_compact(cfg).unwrap();
            let agree = queries
                .iter()
                .zip(&exact)
                .filter(|((_, q), &e)| {
                    two.recognize_two_stage(q, 1, &policy)
                        .unwrap()
                        .best
                        .unwrap()
                        .place
                        == e
                })
                .count();
            agree as f64 / queries.len() as f64
        };
        let random = agreement(ProjectionBasis::Random);
        let principal = agreement(ProjectionBasis::Principal);
        eprintln!("{bits}-bit coarse codes: agreement with the exact scan {random:.3} random, {principal:.3} principal");
        assert!(
            principal >= 0.97,
            "{bits} bits: principal agreement {principal}"
        );
        // 16 random coarse dimensions drop the exact answer; 64 of them (the 4-bit case) keep
        // it on this data, and the principal ones must keep up.
        if bits == 8 {
            assert!(
                principal > random,
                "{bits} bits: {principal} against random {random}"
            );
        } else {
            assert!(
                principal >= random,
                "{bits} bits: {principal} against random {random}"
            );
        }
    }
}

#[test]
fn two_stage_errors_and_small_indexes() {
    let idx = small_index();
    let p = accept_all();
    assert_eq!(
        idx.recognize_two_stage(&[1.0, 0.0, 0.0, 0.0], 1, &p),
        Err(IndexError::NoCompact)
    );
    for bad in [
        CompactConfig {
            shortlist: 1,
            ..CompactConfig::default()
        },
        CompactConfig {
            projection_dim: Some(0),
            ..CompactConfig::default()
        },
        CompactConfig {
            projection_dim: None,
            int8: false,
            ..CompactConfig::default()
        },
    ] {
        assert!(matches!(
            idx.clone().with_compact(bad),
            Err(IndexError::InvalidCompact(_))
        ));
    }
    // Shortlist larger than the index: the two-stage answer is the exact one.
    let two = idx.clone().with_compact(CompactConfig::default()).unwrap();
    assert_eq!(two.compact_config(), Some(CompactConfig::default()));
    let q = [0.0, 0.0, 0.0, 1.0];
    assert_eq!(
        two.recognize_two_stage(&q, 3, &p).unwrap(),
        idx.recognize(&q, 3, &p).unwrap()
    );
    assert_eq!(
        two.recognize_two_stage(&[f32::NAN; 4], 3, &p),
        Err(IndexError::NonFinite { position: 0 })
    );
    let empty = TemplateIndex::empty(4)
        .with_compact(CompactConfig::default())
        .unwrap();
    assert_eq!(
        empty.recognize_two_stage(&q, 3, &p).unwrap().decision,
        Decision::Unknown {
            reason: UnknownReason::EmptyIndex
        }
    );
}

#[test]
fn two_stage_parallel_equals_sequential() {
    let mut rng = SplitMix64::new(9);
    let data = ClusteredData::new(&mut rng, 60, 128);
    let idx = data
        .index(&mut rng, 2, 1.0)
        .with_compact(compact_configs()[0])
        .unwrap();
    let p = accept_all();
    for _ in 0..10 {
        let place = rng.below(60);
        let q = data.sample(&mut rng, place, 1.0);
        assert_eq!(
            idx.recognize_two_stage_mode(&q, 4, &p, ScanMode::Sequential)
                .unwrap(),
            idx.recognize_two_stage_mode(&q, 4, &p, ScanMode::Parallel)
                .unwrap()
        );
    }
}

/// Sequence templates of `frames` frames per place: frame `j` of place `p` is drawn around
/// centre `p * frames + j` of `data`, each frame unit, the whole scaled by `1/sqrt(frames)`.
fn sequence_index(
    data: &ClusteredData,
    rng: &mut SplitMix64,
    places: usize,
    frames: usize,
    templates: usize,
    noise: f32,
) -> TemplateIndex {
    let scale = 1.0 / (frames as f32).sqrt();
    let mut b = IndexBuilder::new(data.dim * frames);
    for p in 0..places {
        for t in 0..templates {
            let row: Vec<f32> = (0..frames)
                .flat_map(|j| data.sample(rng, p * frames + j, noise))
                .map(|x| x * scale)
                .collect();
            b.add(meta(p as u64, t as u64), &row).unwrap();
        }
    }
    b.build()
}

#[test]
fn frame_compact_serves_every_burst_length_like_the_exact_scan() {
    let (places, frames, frame_len) = (150, 3, 128);
    let mut rng = SplitMix64::new(21);
    let data = ClusteredData::new(&mut rng, places * frames, frame_len);
    let idx = sequence_index(&data, &mut rng, places, frames, 2, 0.3);
    let policy = MatchPolicy {
        threshold: 0.5,
        margin: 0.0,
    };
    for cfg in compact_configs() {
        let two = idx.clone().with_compact_frames(cfg, frame_len).unwrap();
        assert_eq!(two.compact_frame_len(), Some(frame_len));
        assert!(two.compact_bytes() < two.bytes());
        for k in 1..=frames {
            for _ in 0..15 {
                let place = rng.below(places);
                let first = rng.below(frames - k + 1);
                let burst: Vec<Vec<f32>> = (0..k)
                    .map(|j| data.sample(&mut rng, place * frames + first + j, 0.3))
                    .collect();
                let refs: Vec<&[f32]> = burst.iter().map(Vec::as_slice).collect();
                let exact = idx.recognize_frames(&refs, frame_len, 5, &policy).unwrap();
                let fast = two
                    .recognize_frames_two_stage(&refs, frame_len, 5, &policy)
                    .unwrap();
                assert_eq!(exact.best.map(|b| b.place), Some(place as u64));
                assert_eq!(fast.best, exact.best, "config {cfg:?}, k = {k}");
                assert_eq!(fast.decision, exact.decision, "config {cfg:?}, k = {k}");
                let all = idx.score_places_frames(&refs, frame_len).unwrap();
                let shortlisted = two.score_places_frames_two_stage(&refs, frame_len).unwrap();
                assert_eq!(shortlisted.len(), cfg.shortlist);
                for s in &shortlisted {
                    assert!(all.contains(s), "{s:?} is not an exact place score");
                }
            }
        }
    }
}

#[test]
fn frame_compact_with_a_shortlist_of_every_place_is_exact() {
    let (places, frames, frame_len) = (40, 3, 64);
    let mut rng = SplitMix64::new(22);
    let data = ClusteredData::new(&mut rng, places * frames, frame_len);
    let idx = sequence_index(&data, &mut rng, places, frames, 3, 1.0);
    let cfg = CompactConfig {
        shortlist: places,
        ..compact_configs()[0]
    };
    let two = idx.clone().with_compact_frames(cfg, frame_len).unwrap();
    // 120 templates x 3 frames, each 64 int8 codes + an f32 scale + an f32 offset.
    assert_eq!(two.compact_bytes(), 360 * (64 + 8));
    let policy = accept_all();
    for k in 1..=frames {
        let burst: Vec<Vec<f32>> = (0..k).map(|_| random_unit(&mut rng, frame_len)).collect();
        let refs: Vec<&[f32]> = burst.iter().map(Vec::as_slice).collect();
        assert_eq!(
            two.score_places_frames_two_stage(&refs, frame_len).unwrap(),
            idx.score_places_frames(&refs, frame_len).unwrap(),
            "k = {k}"
        );
    }
    // A full-length query is served by the per-frame form too.
    let q = random_unit(&mut rng, frames * frame_len);
    assert_eq!(
        two.score_places_two_stage(&q).unwrap(),
        idx.score_places(&q).unwrap()
    );
    assert_eq!(
        two.recognize_two_stage(&q, 4, &policy).unwrap(),
        idx.recognize(&q, 4, &policy).unwrap()
    );
}

#[test]
fn frame_compact_agreement_on_noisy_single_frames() {
    // The service's common case: one query frame against 3-frame templates, noisy enough that
    // the exact scan misses some. Counts how much of the exact recall stage one keeps.
    let (places, frames, frame_len) = (300, 3, 256);
    let mut rng = SplitMix64::new(23);
    let data = ClusteredData::new(&mut rng, places * frames, frame_len);
    let idx = sequence_index(&data, &mut rng, places, frames, 3, 1.5);
    let policy = accept_all();
    // (config, least share of the exact recall it must keep): the projection is what costs
    // recall (measured here: 128 of 256 dimensions keeps ~0.95 with a shortlist of 50); int8
    // codes alone keep it all.
    let projected = CompactConfig {
        projection_dim: Some(128),
        int8: true,
        shortlist: 50,
        center: true,
        seed: 5,
        ..CompactConfig::default()
    };
    let codes_only = CompactConfig {
        projection_dim: None,
        shortlist: 20,
        ..projected
    };
    for (cfg, least) in [(projected, 0.9), (codes_only, 0.99)] {
        let two = idx.clone().with_compact_frames(cfg, frame_len).unwrap();
        let trials = 200;
        let (mut exact_right, mut both_right) = (0, 0);
        for _ in 0..trials {
            let place = rng.below(places);
            let frame = rng.below(frames);
            let q = data.sample(&mut rng, place * frames + frame, 1.5);
            let right = |r: Recognition| r.best.map(|b| b.place) == Some(place as u64);
            let exact = right(idx.recognize_frames(&[&q], frame_len, 1, &policy).unwrap());
            let fast = right(
                two.recognize_frames_two_stage(&[&q], frame_len, 1, &policy)
                    .unwrap(),
            );
            exact_right += usize::from(exact);
            both_right += usize::from(exact && fast);
        }
        // Of the queries the exact scan answers right, the share the shortlist keeps.
        let kept = both_right as f64 / exact_right.max(1) as f64;
        eprintln!(
            "{cfg:?}: single-frame exact R@1 {:.3}, two-stage keeps {kept:.3} of it",
            exact_right as f64 / trials as f64
        );
        assert!(
            exact_right >= trials / 2,
            "exact R@1 too low: {exact_right}"
        );
        assert!(kept >= least, "{cfg:?} keeps {kept}");
    }
}

#[test]
fn frame_compact_errors() {
    let mut rng = SplitMix64::new(24);
    let data = ClusteredData::new(&mut rng, 30, 32);
    let idx = sequence_index(&data, &mut rng, 10, 3, 1, 0.5);
    let cfg = compact_configs()[0];
    assert_eq!(
        idx.clone().with_compact_frames(cfg, 40).err(),
        Some(IndexError::FrameLen {
            dim: 96,
            frame_len: 40
        })
    );
    let q = random_unit(&mut rng, 32);
    let whole = idx.clone().with_compact(cfg).unwrap();
    assert_eq!(
        whole.recognize_frames_two_stage(&[&q], 32, 1, &accept_all()),
        Err(IndexError::CompactFrameLen {
            compact: 96,
            frame_len: 32
        })
    );
    // A full burst needs no per-frame form: it scores as its sequence feature.
    let burst: Vec<Vec<f32>> = (0..3).map(|_| random_unit(&mut rng, 32)).collect();
    let refs: Vec<&[f32]> = burst.iter().map(Vec::as_slice).collect();
    let full = whole
        .recognize_frames_two_stage(&refs, 32, 2, &accept_all())
        .unwrap();
    assert_eq!(
        full.best.map(|b| b.place),
        idx.recognize_frames(&refs, 32, 2, &accept_all())
            .unwrap()
            .best
            .map(|b| b.place)
    );
    let per_frame = idx.clone().with_compact_frames(cfg, 32).unwrap();
    assert_eq!(
        per_frame.recognize_frames_two_stage(&[], 32, 1, &accept_all()),
        Err(IndexError::FrameCount { got: 0, max: 3 })
    );
    assert_eq!(
        idx.recognize_frames_two_stage(&[&q], 32, 1, &accept_all()),
        Err(IndexError::NoCompact)
    );
}

#[test]
fn precomputed_projections_give_the_same_compact_form() {
    let (places, frames, frame_len) = (60, 3, 96);
    let mut rng = SplitMix64::new(25);
    let data = ClusteredData::new(&mut rng, places * frames, frame_len);
    let idx = sequence_index(&data, &mut rng, places, frames, 2, 0.8);
    let cfg = CompactConfig {
        shortlist: 5,
        ..compact_configs()[0]
    };
    let projector = FrameProjector::new(&cfg, frame_len).unwrap();
    assert!(projector.matches(&cfg, frame_len));
    assert!(!projector.matches(&CompactConfig { seed: 12, ..cfg }, frame_len));
    // One block of projections per place, as the template cache keeps them.
    let blocks_of = |rows_of: &dyn Fn(usize) -> Vec<usize>| -> Vec<Arc<PlaceRows>> {
        (0..idx.places())
            .map(|p| {
                let mut block = PlaceRows::new(frames * 64, 64, RowPrecision::F32);
                for r in rows_of(p) {
                    block.push(r as u64, &projector.project(&idx.row(r).unwrap()));
                }
                Arc::new(block)
            })
            .collect()
    };
    let projected = blocks_of(&|p| idx.place_rows(p).collect());
    let direct = idx.clone().with_compact_frames(cfg, frame_len).unwrap();
    let cached = idx
        .clone()
        .with_compact_frames_projected(cfg, &projector, &projected)
        .unwrap();
    assert_eq!(cached.compact_bytes(), direct.compact_bytes());
    // Both builds project through the same routine, so the shortlists are the same.
    for _ in 0..30 {
        let q = random_unit(&mut rng, frame_len);
        assert_eq!(
            cached
                .score_places_frames_two_stage(&[&q], frame_len)
                .unwrap(),
            direct
                .score_places_frames_two_stage(&[&q], frame_len)
                .unwrap()
        );
    }
    assert!(matches!(
        idx.clone()
            .with_compact_frames_projected(cfg, &projector, &projected[1..]),
        Err(IndexError::InvalidCompact(_))
    ));
    let short = blocks_of(&|p| idx.place_rows(p).skip(1).collect());
    assert!(matches!(
        idx.clone()
            .with_compact_frames_projected(cfg, &projector, &short),
        Err(IndexError::InvalidCompact(_))
    ));
    let no_projection = CompactConfig {
        projection_dim: None,
        ..cfg
    };
    assert!(FrameProjector::new(&no_projection, frame_len).is_none());
    // Without a projection the precomputed values are not needed and are ignored.
    assert!(idx
        .with_compact_frames_projected(no_projection, &projector, &[])
        .is_ok());
}

/// Places, frames per template and frame length of [`coarse_stage_map`].
const COARSE_MAP: (usize, usize, usize) = (400, 3, 256);

/// The map the coarse-stage tests measure on: 400 places of two noisy three-frame templates
/// over clustered frames, with a 128-dimension compact configuration and a 50-place shortlist,
/// and the same with a 64-code coarse prefix passing 120 places on.
fn coarse_stage_map(
    seed: u64,
) -> (
    SplitMix64,
    ClusteredData,
    TemplateIndex,
    CompactConfig,
    CompactConfig,
) {
    let (places, frames, frame_len) = COARSE_MAP;
    let mut rng = SplitMix64::new(seed);
    let data = ClusteredData::new(&mut rng, places * frames, frame_len);
    let idx = sequence_index(&data, &mut rng, places, frames, 2, 1.5);
    let fine = CompactConfig {
        projection_dim: Some(128),
        shortlist: 50,
        seed: 5,
        ..CompactConfig::default()
    };
    let coarse = CompactConfig {
        coarse_dim: Some(64),
        coarse_shortlist: 120,
        ..fine
    };
    (rng, data, idx, fine, coarse)
}

#[test]
fn coarse_prefix_stage_at_half_the_dimensions_keeps_most_of_the_recall() {
    // Measured on this data: a 64-of-128 prefix keeps 170 of the 176 queries the full compact
    // scan answers right; a 32-of-128 prefix kept only 156.
    let (places, frames, frame_len) = COARSE_MAP;
    let (mut rng, data, idx, fine, coarse) = coarse_stage_map(26);
    let one = idx.clone().with_compact_frames(fine, frame_len).unwrap();
    let two = idx.clone().with_compact_frames(coarse, frame_len).unwrap();
    // 800 templates x 3 frames: 128 codes, a 64-code prefix copy, a scale and an offset each.
    assert_eq!(two.compact_bytes(), 2400 * (128 + 64 + 8));
    assert_eq!(one.compact_bytes(), 2400 * (128 + 8));
    let policy = accept_all();
    let (mut exact_right, mut one_right, mut two_right) = (0, 0, 0);
    for _ in 0..200 {
        let place = rng.below(places);
        let frame = rng.below(frames);
        let q = data.sample(&mut rng, place * frames + frame, 1.5);
        let right = |r: Recognition| r.best.map(|b| b.place) == Some(place as u64);
        exact_right += usize::from(right(
            idx.recognize_frames(&[&q], frame_len, 1, &policy).unwrap(),
        ));
        one_right += usize::from(right(
            one.recognize_frames_two_stage(&[&q], frame_len, 1, &policy)
                .unwrap(),
        ));
        let answer = two
            .recognize_frames_two_stage(&[&q], frame_len, 3, &policy)
            .unwrap();
        // Whatever the coarse stage kept, the reported scores are exact.
        let all = idx.score_places_frames(&[&q], frame_len).unwrap();
        assert!(answer.ranked.iter().all(|s| all.contains(s)));
        two_right += usize::from(right(answer));
    }
    eprintln!("R@1 exact {exact_right}, compact {one_right}, coarse + compact {two_right} of 200");
    assert!(
        exact_right >= 150,
        "exact R@1 too low to judge: {exact_right}"
    );
    assert!(
        one_right * 100 >= exact_right * 90,
        "{one_right} vs {exact_right}"
    );
    assert!(
        two_right * 100 >= one_right * 95,
        "{two_right} vs {one_right}"
    );
}

#[test]
fn four_bit_coarse_codes_halve_the_prefix_and_keep_its_recall() {
    let (places, frames, frame_len) = COARSE_MAP;
    let (mut rng, data, idx, _, coarse) = coarse_stage_map(28);
    let eight = idx.clone().with_compact_frames(coarse, frame_len).unwrap();
    let four_bits = CompactConfig {
        coarse_bits: 4,
        ..coarse
    };
    let four = idx
        .clone()
        .with_compact_frames(four_bits, frame_len)
        .unwrap();
    // 2400 frames: the 64-code prefix becomes 32 bytes plus a scale of its own.
    assert_eq!(four.compact_bytes(), 2400 * (128 + 32 + 4 + 8));
    assert_eq!(eight.compact_bytes(), 2400 * (128 + 64 + 8));
    let policy = accept_all();
    let (mut eight_right, mut four_right, mut same) = (0, 0, 0);
    for _ in 0..200 {
        let place = rng.below(places);
        let frame = rng.below(frames);
        let q = data.sample(&mut rng, place * frames + frame, 1.5);
        let best = |index: &TemplateIndex| {
            index
                .recognize_frames_two_stage(&[&q], frame_len, 1, &policy)
                .unwrap()
                .best
                .map(|b| b.place)
        };
        let (a, b) = (best(&eight), best(&four));
        eight_right += usize::from(a == Some(place as u64));
        four_right += usize::from(b == Some(place as u64));
        same += usize::from(a == b);
    }
    eprintln!("R@1 8-bit coarse {eight_right}, 4-bit {four_right}; same answer {same} of 200");
    assert!(
        eight_right >= 150,
        "8-bit R@1 too low to judge: {eight_right}"
    );
    assert!(
        four_right + 4 >= eight_right,
        "{four_right} vs {eight_right}"
    );
    assert!(same >= 190, "{same} of 200 answers kept");
}

#[test]
fn coarse_stage_configuration_is_checked_and_skipped_for_small_indexes() {
    let mut rng = SplitMix64::new(27);
    let data = ClusteredData::new(&mut rng, 60, 64);
    let idx = sequence_index(&data, &mut rng, 20, 3, 2, 0.5);
    let base = CompactConfig {
        projection_dim: Some(32),
        shortlist: 5,
        coarse_dim: Some(8),
        coarse_shortlist: 10,
        ..CompactConfig::default()
    };
    for bad in [
        CompactConfig {
            coarse_dim: Some(32),
            ..base
        },
        CompactConfig {
            coarse_dim: Some(0),
            ..base
        },
        CompactConfig {
            int8: false,
            ..base
        },
        CompactConfig {
            projection_dim: None,
            ..base
        },
        CompactConfig {
            coarse_shortlist: 4,
            ..base
        },
    ] {
        assert!(
            matches!(
                idx.clone().with_compact_frames(bad, 64),
                Err(IndexError::InvalidCompact(_))
            ),
            "{bad:?}"
        );
    }
    // With no more places than the coarse shortlist the coarse stage is skipped: the same
    // shortlist as without it.
    let skipped = CompactConfig {
        coarse_shortlist: 20,
        ..base
    };
    let with = idx.clone().with_compact_frames(skipped, 64).unwrap();
    let without = idx
        .clone()
        .with_compact_frames(
            CompactConfig {
                coarse_dim: None,
                ..base
            },
            64,
        )
        .unwrap();
    for _ in 0..10 {
        let q = random_unit(&mut rng, 64);
        assert_eq!(
            with.score_places_frames_two_stage(&[&q], 64).unwrap(),
            without.score_places_frames_two_stage(&[&q], 64).unwrap()
        );
    }
    // Parallel and sequential stage one agree with the coarse stage active.
    let active = idx.clone().with_compact_frames(base, 64).unwrap();
    let q = random_unit(&mut rng, 64);
    assert_eq!(
        active
            .recognize_frames_two_stage_mode(&[&q], 64, 3, &accept_all(), ScanMode::Sequential)
            .unwrap(),
        active
            .recognize_frames_two_stage_mode(&[&q], 64, 3, &accept_all(), ScanMode::Parallel)
            .unwrap()
    );
}

#[test]
fn inverted_lists_probing_every_list_answer_as_the_coarse_scan_and_half_keep_most_recall() {
    let (places, frames, frame_len) = COARSE_MAP;
    let (mut rng, data, idx, _, coarse) = coarse_stage_map(31);
    let every = CompactConfig {
        ivf_lists: 16,
        ivf_probe: 16,
        ..coarse
    };
    let few = CompactConfig {
        ivf_probe: 8,
        ..every
    };
    let scan = idx.clone().with_compact_frames(coarse, frame_len).unwrap();
    let all_lists = idx.clone().with_compact_frames(every, frame_len).unwrap();
    let some_lists = idx.clone().with_compact_frames(few, frame_len).unwrap();
    // The lists add a segment number per frame (and their centroids).
    assert!(all_lists.compact_bytes() >= scan.compact_bytes() + 2400 * 4);
    let policy = accept_all();
    let (mut scan_right, mut few_right) = (0, 0);
    for _ in 0..200 {
        let place = rng.below(places);
        let frame = rng.below(frames);
        let q = data.sample(&mut rng, place * frames + frame, 1.5);
        let right = |r: &Recognition| r.best.map(|b| b.place) == Some(place as u64);
        let by_scan = scan
            .recognize_frames_two_stage(&[&q], frame_len, 3, &policy)
            .unwrap();
        let by_all = all_lists
            .recognize_frames_two_stage(&[&q], frame_len, 3, &policy)
            .unwrap();
        // Every list probed: every frame scored as the scan scores it, so the same answer.
        assert_eq!(by_all.ranked, by_scan.ranked);
        scan_right += usize::from(right(&by_scan));
        let by_few = some_lists
            .recognize_frames_two_stage(&[&q], frame_len, 3, &policy)
            .unwrap();
        few_right += usize::from(right(&by_few));
    }
    // Measured on this (noisy) data: 2 of 16 lists kept 103 of the coarse scan's 170, 4 kept
    // 134, 8 kept 161, 12 kept 169.
    eprintln!("R@1 coarse scan {scan_right}, 8 of 16 lists {few_right} of 200");
    assert!(
        scan_right >= 150,
        "coarse R@1 too low to judge: {scan_right}"
    );
    assert!(
        few_right * 100 >= scan_right * 90,
        "{few_right} vs {scan_right}"
    );
    // Lists without a coarse stage, or probing more lists than exist, are refused.
    for bad in [
        CompactConfig {
            coarse_dim: None,
            ..every
        },
        CompactConfig {
            ivf_probe: 17,
            ..every
        },
        CompactConfig {
            ivf_probe: 0,
            ..every
        },
    ] {
        assert!(matches!(
            idx.clone().with_compact_frames(bad, frame_len),
            Err(IndexError::InvalidCompact(_))
        ));
    }
}
