//! Second-stage cost: HALGE re-ranking of a 50-place shortlist, one query, one core.
//!
//! Run: `cargo bench --bench rerank -- --warm-up-time 1 --measurement-time 3`
//!
//! Group `halge_shortlist_50`: for each of the 50 shortlisted places, the query's cosines with
//! its 4 templates (3780-value HOG rows, recomputed here as the service's exact stage would) and
//! the HALGE score from them (`HalgePlace::score`, templates span, centred), then the reorder
//! (`rerank`). Baseline in the same group: the template cosines alone, so the HALGE part is the
//! difference. The models are fitted on random descriptor-like unit vectors with 6 landmark
//! crops per template; fitting is not timed.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use placerec::features::LandmarkBox;
use placerec::recognize::rerank::{rerank, HalgeConfig, HalgePlace, LandmarkNode};
use placerec::recognize::PlaceScore;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const DIM: usize = 3780;
const SHORTLIST: usize = 50;
const TEMPLATES: usize = 4;
const CROPS: usize = 6;

fn unit(rng: &mut StdRng) -> Vec<f32> {
    let mut v: Vec<f32> = (0..DIM).map(|_| rng.random::<f32>()).collect();
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter_mut().for_each(|x| *x /= n);
    v
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn bench_halge(c: &mut Criterion) {
    let mut rng = StdRng::seed_from_u64(9);
    let mean = unit(&mut rng);
    let places: Vec<(Vec<Vec<f32>>, HalgePlace)> = (0..SHORTLIST)
        .map(|_| {
            let templates: Vec<Vec<f32>> = (0..TEMPLATES).map(|_| unit(&mut rng)).collect();
            let crops: Vec<Vec<f32>> = (0..TEMPLATES * CROPS).map(|_| unit(&mut rng)).collect();
            let nodes: Vec<LandmarkNode<'_>> = crops
                .iter()
                .enumerate()
                .map(|(k, d)| LandmarkNode {
                    descriptor: d,
                    template: k / CROPS,
                    bbox: LandmarkBox::new(
                        (k % CROPS) as f32 / CROPS as f32,
                        0.0,
                        0.1,
                        0.1,
                        Some("cell"),
                    ),
                })
                .collect();
            let refs: Vec<&[f32]> = templates.iter().map(|t| t.as_slice()).collect();
            let model = HalgePlace::fit(&refs, &nodes, &HalgeConfig::default(), Some(&mean))
                .expect("random places fit");
            (templates, model)
        })
        .collect();
    let query = unit(&mut rng);
    let ranked: Vec<PlaceScore> = (0..SHORTLIST as u64)
        .map(|p| PlaceScore {
            place: p,
            score: 1.0 - p as f32 * 0.01,
            cosine: 1.0 - p as f32 * 0.01,
            template: p,
        })
        .collect();

    let mut group = c.benchmark_group("halge_shortlist_50");
    group.bench_function("template_cosines_only", |b| {
        b.iter(|| {
            let total: f32 = places
                .iter()
                .flat_map(|(templates, _)| templates.iter().map(|t| dot(t, &query)))
                .sum();
            black_box(total)
        })
    });
    group.bench_function("cosines_and_halge_rerank", |b| {
        b.iter(|| {
            let query_mean_dot = dot(&query, &mean);
            let out = rerank(&ranked, SHORTLIST, |candidate| {
                let (templates, model) = &places[candidate.place as usize];
                let cosines: Vec<f32> = templates.iter().map(|t| dot(t, &query)).collect();
                Some(model.score(&cosines, query_mean_dot, &query) + candidate.score)
            });
            black_box(out)
        })
    });
    group.finish();
}

criterion_group!(benches, bench_halge);
criterion_main!(benches);
