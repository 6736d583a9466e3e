//! FOMP query cost, one core: describing a panorama, and the two-stage search of a
//! 10,000-place panorama map, in the same run.
//!
//! Run: `RAYON_NUM_THREADS=1 cargo bench --bench fomp -- --warm-up-time 1 --measurement-time 3`
//!
//! - `describe_panorama_512x128_hog_depth_hog`: a synthetic 512 x 128 panorama and its depth cut
//!   into 18 views, each described by HOG (24 x 96) of the intensity and of the inverse depth
//!   (the eval's and the default `PanoramaConfig`).
//! - `rank_10000_places_shortlist_20`: `PanoramaMap::rank` on 10,000 places of one template each
//!   (18 views x 2 modalities x 792 values; random unit blocks, since the cost does not depend on
//!   the values): the rotation-invariant first stage over all 10,000 summaries, then Eq. 5 at all
//!   18 shifts on the 20 shortlisted places. The map's bytes per place are printed once.
//! - `rank_10000_places_int8_shortlist_20`: the same with the view blocks kept as int8 codes
//!   (`BlockPrecision::Int8`), the query quantised once.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use placerec::eval::synthetic::standard_conditions;
use placerec::eval::synthetic_panorama::{render_panorama, Direction, PanoramaConfig as Synth};
use placerec::features::panorama::{describe_panorama, PanoramaConfig, ViewDescriptor};
use placerec::features::{l2_normalise, Frame};
use placerec::recognize::fomp::{BlockPrecision, FompWeights, PanoramaMap};

const PLACES: usize = 10_000;
const VIEWS: usize = 18;
const LEN: usize = 792;

/// A unit-block descriptor from a cheap deterministic generator.
fn random_descriptor(seed: u64) -> ViewDescriptor {
    let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut data = Vec::with_capacity(2 * VIEWS * LEN);
    for _ in 0..2 * VIEWS {
        let mut block: Vec<f32> = (0..LEN)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 40) as f32 / (1u64 << 24) as f32
            })
            .collect();
        l2_normalise(&mut block);
        data.extend(block);
    }
    ViewDescriptor {
        views: VIEWS,
        lens: vec![LEN, LEN],
        data,
    }
}

fn bench(c: &mut Criterion) {
    let cfg = PanoramaConfig::default();
    let synth = Synth::default();
    let conditions = standard_conditions();
    let panorama = render_panorama(7, &conditions[0], Direction::Forward, &synth)
        .expect("the default synthetic panorama renders");
    let image = Frame::from_rgb8(&panorama.image);
    let depth = Frame::from_gray16(&panorama.depth_mm);
    c.bench_function("describe_panorama_512x128_hog_depth_hog", |b| {
        b.iter(|| black_box(describe_panorama(&image, Some(&depth), &cfg).expect("describes")))
    });

    let weights = FompWeights::uniform(VIEWS, 2);
    let places: Vec<Vec<ViewDescriptor>> = (0..PLACES as u64)
        .map(|p| vec![random_descriptor(p)])
        .collect();
    let map = PanoramaMap::new(weights, places).expect("a consistent map");
    eprintln!(
        "panorama map: {PLACES} places, {} bytes per place (one template: {} f32 values and its summary)",
        map.bytes() / PLACES,
        2 * VIEWS * LEN
    );
    let query = random_descriptor(4242).rotated(7);
    c.bench_function("rank_10000_places_shortlist_20", |b| {
        b.iter(|| black_box(map.rank(&query, 20, 10).expect("ranks")))
    });
    drop(map);

    let places: Vec<Vec<ViewDescriptor>> = (0..PLACES as u64)
        .map(|p| vec![random_descriptor(p)])
        .collect();
    let map =
        PanoramaMap::with_precision(FompWeights::uniform(VIEWS, 2), places, BlockPrecision::Int8)
            .expect("a consistent map");
    eprintln!(
        "int8 panorama map: {PLACES} places, {} bytes per place",
        map.bytes() / PLACES
    );
    c.bench_function("rank_10000_places_int8_shortlist_20", |b| {
        b.iter(|| black_box(map.rank(&query, 20, 10).expect("ranks")))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
