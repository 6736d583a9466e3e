//! Training time of one place (`jobs::train::train_place`: scene reads, near-duplicate merging,
//! the cap, Gram, LORS, selection, model write) for s = 10, 100 and 1,000 scenes, through a real
//! (temporary) sled store, with the service defaults (lambda 1, gamma 0.9, HOG 3780 values, f = 1).
//!
//! Run: `cargo bench --bench train -- --warm-up-time 1 --measurement-time 5`
//!
//! Data: 8 conditions, each a random unit base vector; every scene is its condition's base plus
//! uniform noise of relative size `noise` (per-entry U(-1, 1) times noise / sqrt(d)), renormalised,
//! so two scenes of a condition have cosine about 1 - noise^2 / 3. Two groups:
//! - `train_place_near_duplicates`: noise 1e-3 (cosine about 1 - 3e-7), the
//!   outside probe's "near-duplicate scenes": merged, so the solve sees one scene per condition.
//! - `train_place_unmerged`: noise 7e-3 (cosine about 1 - 1.6e-5, just below the merge threshold):
//!   nothing merges, so the cap (`lors.max_scenes`, 256) is what bounds the solve.
//!
//! Both groups pin `lors.merge_cosine` at 0.99999 ([`STRICT_MERGE`]), the strictest merge the
//! service has shipped: scenes that just escape it are the most ill-conditioned solve the policy
//! lets through. The default (0.94) merges both groups, so it can only be cheaper.
//!
//! Before criterion, a table shows what the policy did per case and, for s <= 500, the same place
//! trained without it (no cap, merge only exact duplicates): the growth the policy removes.

use std::hint::black_box;
use std::time::Instant;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use placerec::features::DescriptorConfig;
use placerec::jobs::train::{train_place, TrainParams, Trained};
use placerec::jobs::ScenePolicy;
use placerec::store::{NewScene, Store};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const SIZES: [usize; 3] = [10, 100, 1000];
const CONDITIONS: usize = 8;

fn params(scenes: ScenePolicy) -> TrainParams {
    TrainParams {
        lambda: 1.0,
        gamma: 0.9,
        max_iter: 2000,
        frames_per_scene: 1,
        frame_len: DescriptorConfig::default().frame_len(),
        scenes,
    }
}

fn unit(mut v: Vec<f32>) -> Vec<f32> {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter_mut().for_each(|x| *x /= n);
    v
}

/// A store with one place of `s` scenes; returns the store and the place id.
fn place_with(s: usize, noise: f32, seed: u64) -> (Store, u64) {
    let d = DescriptorConfig::default().frame_len();
    let mut rng = StdRng::seed_from_u64(seed);
    let bases: Vec<Vec<f32>> = (0..CONDITIONS)
        .map(|_| unit((0..d).map(|_| rng.random_range(0.0..1.0f32)).collect()))
        .collect();
    let store = Store::temporary().expect("store");
    let place = store.create_place("bench", &[]).expect("place").id;
    for i in 0..s {
        let c = i % CONDITIONS;
        let scale = noise / (d as f32).sqrt();
        let feature = unit(
            bases[c]
                .iter()
                .map(|&v| v + scale * rng.random_range(-1.0..1.0f32))
                .collect(),
        );
        store
            .add_scene(NewScene {
                place,
                condition: format!("c{c}"),
                captured_at: Some(format!("2026-01-01T00:00:{:02}Z", i % 60)),
                landmarks: Vec::new(),
                descriptors: vec![feature],
                frame_sizes: Vec::new(),
                raw_frames: Vec::new(),
                label_maps: Vec::new(),
                projection: placerec::store::Projection::Perspective,
                depth_maps: Vec::new(),
                panorama_views: None,
                location: None,
            })
            .expect("scene");
    }
    (store, place)
}

fn pool() -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool")
}

fn train(store: &Store, place: u64, p: &TrainParams, pool: &rayon::ThreadPool) -> Trained {
    train_place(store, place, p, pool, None, &|| false).expect("train")
}

/// The merge threshold both groups are measured at (see the module docs).
const STRICT_MERGE: f64 = 0.99999;

fn strict_policy() -> ScenePolicy {
    ScenePolicy {
        merge_cosine: STRICT_MERGE,
        ..ScenePolicy::default()
    }
}

/// Relative noise per group: 1e-3 merges, 7e-3 just escapes the merge threshold.
const GROUPS: [(&str, f32); 2] = [
    ("train_place_near_duplicates", 1e-3),
    ("train_place_unmerged", 7e-3),
];

fn summary() {
    let pool = pool();
    let unbounded = ScenePolicy {
        max_scenes: usize::MAX,
        merge_cosine: 1.0,
    };
    eprintln!("group                         s     solved merged over_cap iters  ms   | no policy: iters  ms");
    for (name, noise) in GROUPS {
        for s in SIZES.iter().copied().chain([500]) {
            let (store, place) = place_with(s, noise, 7);
            let t = Instant::now();
            let Trained::Model(model, _, _) = train(&store, place, &params(strict_policy()), &pool)
            else {
                panic!("no model");
            };
            let ms = t.elapsed().as_millis();
            let without = if s <= 500 {
                let t = Instant::now();
                match train(&store, place, &params(unbounded), &pool) {
                    Trained::Model(m, _, _) => {
                        format!("{:>5} {:>6}", m.iterations, t.elapsed().as_millis())
                    }
                    Trained::Nothing => "-".into(),
                }
            } else {
                "(skipped: minutes)".into()
            };
            eprintln!(
                "{name:<29} {s:<5} {:>6} {:>6} {:>8} {:>5} {ms:>5} | {without}",
                model.scene_ids.len(),
                model.merged.len(),
                model.over_cap.len(),
                model.iterations,
            );
        }
    }
}

fn bench_train(c: &mut Criterion) {
    summary();
    let pool = pool();
    let p = params(strict_policy());
    for (name, noise) in GROUPS {
        let mut group = c.benchmark_group(name);
        group.sample_size(10);
        for s in SIZES {
            let (store, place) = place_with(s, noise, 7);
            group.bench_with_input(BenchmarkId::from_parameter(s), &place, |b, &place| {
                b.iter(|| train(&store, black_box(place), &p, &pool))
            });
        }
        group.finish();
    }
}

criterion_group!(benches, bench_train);
criterion_main!(benches);
