//! Template scan speed against a memory-read baseline, and the compact two-stage search.
//!
//! Run: `cargo bench --bench scan -- --warm-up-time 1 --measurement-time 3`
//!
//! Group `scan_10000x4096`: an exact scan (`score_places`) of 10,000 templates x 4096 f32, with
//! `Throughput::Bytes` = the template bytes, next to a vectorised sum of the same rows read the
//! same way (the memory-read baseline), each with one thread and with the rayon pool.
//! Group `search_10000x3x4096`: exact scan vs `recognize_two_stage` with the default
//! `CompactConfig` on 10,000 places x 3 templates x 4096 dims.
//! Group `frames_10000x4x3x3780`: the service's shape -- one query frame against templates of 3 HOG
//! frames (3780 values each), 4 templates per place -- scanned exactly (`recognize_frames`, the
//! baseline) and two-stage with per-frame compact rows (`recognize_frames_two_stage`) at 512 and 256
//! projected int8 dimensions; both again over int8 exact rows (`exact_aligned_scan_int8`,
//! `two_stage_int8_512_int8_rows`), and with the service's coarse 128-dimension prefix stage in front
//! (`two_stage_int8_512_coarse_128`, shortlists 1000 then 50), its codes also in 4 bits
//! (`two_stage_int8_512_coarse_128_4bit`).
//! Group `int8_dot_512`: the general int8 kernel against the symmetric-code kernel the compact scan
//! uses; groups `int8_rows_*`: that kernel called once a stored row against the rows kernel that
//! keeps the query in registers, and the 4-bit rows kernel over the same rows at half the bytes.
//! Data are random non-negative unit vectors (descriptor-like); scan speed does not depend on their
//! values.

use std::hint::black_box;
use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion, SamplingMode, Throughput};
use placerec::recognize::kernels;
use placerec::recognize::{
    CompactConfig, IndexBuilder, MatchPolicy, RowPrecision, ScanMode, TemplateIndex, TemplateMeta,
    DEFAULT_PARALLEL_MIN_BYTES,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

const DIM: usize = 4096;

/// Places in the big indexes: 10,000 under `cargo bench`; `cargo test --all-targets` runs each
/// benchmark once without `--bench`, and there a small index keeps CI fast and light.
fn places() -> u64 {
    if std::env::args().any(|a| a == "--bench") {
        10_000
    } else {
        300
    }
}

fn random_row(rng: &mut StdRng, out: &mut [f32]) {
    for x in out.iter_mut() {
        *x = rng.random::<f32>();
    }
    let norm = out.iter().map(|x| x * x).sum::<f32>().sqrt();
    for x in out.iter_mut() {
        *x /= norm;
    }
}

fn build_index(places: u64, templates_per_place: u64, seed: u64) -> TemplateIndex {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut builder = IndexBuilder::new(DIM);
    builder.reserve((places * templates_per_place) as usize);
    let mut row = vec![0.0f32; DIM];
    for place in 0..places {
        for template in 0..templates_per_place {
            random_row(&mut rng, &mut row);
            builder
                .add(TemplateMeta { place, template }, &row)
                .expect("valid row");
        }
    }
    builder.build()
}

/// A query near template `row` of the index (so the search has a real answer).
fn query_near(index: &TemplateIndex, row: usize, seed: u64) -> Vec<f32> {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut noise = vec![0.0f32; DIM];
    random_row(&mut rng, &mut noise);
    let base = index.row(row).expect("row exists");
    let q: Vec<f32> = base.iter().zip(&noise).map(|(b, n)| b + 0.3 * n).collect();
    let norm = q.iter().map(|x| x * x).sum::<f32>().sqrt();
    q.into_iter().map(|x| x / norm).collect()
}

/// Sum of all rows, read row by row like the scan reads them.
fn memread_sequential(index: &TemplateIndex) -> f32 {
    (0..index.len())
        .map(|r| index.row(r).as_deref().map_or(0.0, kernels::sum))
        .sum()
}

/// Same, over the rayon pool with the scan's chunk size (16 rows of 16 KiB = 256 KiB).
fn memread_parallel(index: &TemplateIndex) -> f32 {
    (0..index.len())
        .into_par_iter()
        .with_min_len(16)
        .map(|r| index.row(r).as_deref().map_or(0.0, kernels::sum))
        .sum()
}

/// The machine is shared, so memory bandwidth drifts between criterion's consecutive
/// benchmarks; alternating the baseline and the scan and keeping the best of each gives a ratio
/// that drift cannot fake.
fn interleaved_ratio(index: &TemplateIndex, query: &[f32]) {
    let gb = index.bytes() as f64 / 1e9;
    let time = |f: &dyn Fn()| {
        let start = Instant::now();
        f();
        start.elapsed().as_secs_f64()
    };
    let modes = [("1 thread", ScanMode::Sequential), ("pool", ScanMode::Auto)];
    for (label, mode) in modes {
        let (mut best_read, mut best_scan) = (f64::MAX, f64::MAX);
        for _ in 0..15 {
            best_read = best_read.min(time(&|| {
                black_box(match mode {
                    ScanMode::Sequential => memread_sequential(index),
                    _ => memread_parallel(index),
                });
            }));
            best_scan = best_scan.min(time(&|| {
                black_box(index.score_places_mode(query, mode).map(|v| v.len()).ok());
            }));
        }
        eprintln!(
            "interleaved best of 15 ({label}): memread {:.2} ms = {:.2} GB/s, scan {:.2} ms = {:.2} GB/s, scan/memread = {:.3}",
            best_read * 1e3,
            gb / best_read,
            best_scan * 1e3,
            gb / best_scan,
            best_read / best_scan
        );
    }
}

fn bench_scan(c: &mut Criterion) {
    let index = build_index(places(), 1, 1);
    let query = query_near(&index, 123, 2);
    let threads = rayon::current_num_threads();
    if std::env::args().any(|a| a == "--bench") {
        interleaved_ratio(&index, &query);
    }
    let mut group = c.benchmark_group(format!("scan_{}x{DIM}", index.len()));
    group.throughput(Throughput::Bytes(index.bytes() as u64));
    group.sampling_mode(SamplingMode::Flat);
    group.sample_size(30);
    group.bench_function("memread_sum_1thread", |b| {
        b.iter(|| black_box(memread_sequential(black_box(&index))))
    });
    group.bench_function("scan_1thread", |b| {
        b.iter(|| {
            black_box(
                index
                    .score_places_mode(black_box(&query), ScanMode::Sequential)
                    .map(|v| v.len()),
            )
        })
    });
    group.bench_function(format!("memread_sum_{threads}threads"), |b| {
        b.iter(|| black_box(memread_parallel(black_box(&index))))
    });
    group.bench_function(format!("scan_{threads}threads"), |b| {
        b.iter(|| {
            black_box(
                index
                    .score_places_mode(black_box(&query), ScanMode::Auto)
                    .map(|v| v.len()),
            )
        })
    });
    let policy = MatchPolicy::default();
    group.bench_function(format!("recognize_top5_{threads}threads"), |b| {
        b.iter(|| {
            black_box(
                index
                    .recognize(black_box(&query), 5, &policy)
                    .map(|r| r.best),
            )
        })
    });
    group.finish();
}

fn bench_two_stage(c: &mut Criterion) {
    let cfg = CompactConfig::default();
    let index = build_index(places(), 3, 3);
    let started = Instant::now();
    let index = index.with_compact(cfg).expect("valid config");
    eprintln!(
        "compact build: {:.2} s for {} rows; config {:?}; f32 rows {} MB, compact rows {} MB",
        started.elapsed().as_secs_f64(),
        index.len(),
        cfg,
        index.bytes() / 1_000_000,
        index.compact_bytes() / 1_000_000
    );
    let policy = MatchPolicy {
        threshold: 0.0,
        margin: 0.0,
    };
    let queries: Vec<Vec<f32>> = (0..16)
        .map(|i| query_near(&index, i * 1871 % index.len(), 100 + i as u64))
        .collect();
    let agree = queries
        .iter()
        .filter(|q| {
            let exact = index.recognize(q, 1, &policy).ok().and_then(|r| r.best);
            let fast = index
                .recognize_two_stage(q, 1, &policy)
                .ok()
                .and_then(|r| r.best);
            exact.map(|e| e.place) == fast.map(|f| f.place)
        })
        .count();
    eprintln!(
        "two-stage vs exact best place: {agree}/{} agree",
        queries.len()
    );

    let mut group = c.benchmark_group(format!("search_{}x3x{DIM}", index.places()));
    group.throughput(Throughput::Elements(1));
    group.sampling_mode(SamplingMode::Flat);
    group.sample_size(30);
    let mut next = 0usize;
    group.bench_function("exact_scan", |b| {
        b.iter(|| {
            next = (next + 1) % queries.len();
            black_box(index.recognize(&queries[next], 5, &policy).map(|r| r.best))
        })
    });
    group.bench_function("two_stage_default_config", |b| {
        b.iter(|| {
            next = (next + 1) % queries.len();
            black_box(
                index
                    .recognize_two_stage(&queries[next], 5, &policy)
                    .map(|r| r.best),
            )
        })
    });
    group.bench_function("two_stage_default_config_1thread", |b| {
        b.iter(|| {
            next = (next + 1) % queries.len();
            black_box(
                index
                    .recognize_two_stage_mode(&queries[next], 5, &policy, ScanMode::Sequential)
                    .map(|r| r.best),
            )
        })
    });
    group.finish();
}

/// Where parallelism starts paying: an index of `DEFAULT_PARALLEL_MIN_BYTES` (2 MiB: 512 x 1024
/// f32), scanned on one thread and forced through rayon.
fn bench_parallel_threshold(c: &mut Criterion) {
    let mut rng = StdRng::seed_from_u64(5);
    let dim = 1024;
    let mut builder = IndexBuilder::new(dim);
    let mut row = vec![0.0f32; dim];
    for place in 0..512 {
        random_row(&mut rng, &mut row);
        builder
            .add(TemplateMeta { place, template: 0 }, &row)
            .expect("valid row");
    }
    let index = builder.build();
    assert_eq!(index.bytes(), DEFAULT_PARALLEL_MIN_BYTES);
    let parallel = index.clone().with_parallel_min_bytes(0);
    let query = index.row(7).expect("row exists").to_vec();
    let mut group = c.benchmark_group("threshold_512x1024");
    group.throughput(Throughput::Bytes(index.bytes() as u64));
    group.bench_function("sequential", |b| {
        b.iter(|| black_box(index.score_places_mode(black_box(&query), ScanMode::Sequential)))
    });
    group.bench_function("parallel_auto_chunks", |b| {
        b.iter(|| black_box(parallel.score_places_mode(black_box(&query), ScanMode::Auto)))
    });
    group.finish();
}

const FRAME: usize = 3780;
const FRAMES: usize = 3;

/// Templates of `FRAMES` unit frames scaled by 1/sqrt(FRAMES), as the service stores them.
fn build_frame_index(
    places: u64,
    templates_per_place: u64,
    seed: u64,
    precision: RowPrecision,
) -> TemplateIndex {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut builder = IndexBuilder::new(FRAME * FRAMES).with_row_precision(precision, FRAME);
    builder.reserve((places * templates_per_place) as usize);
    let mut frame = vec![0.0f32; FRAME];
    let mut row = Vec::with_capacity(FRAME * FRAMES);
    let scale = 1.0 / (FRAMES as f32).sqrt();
    for place in 0..places {
        for template in 0..templates_per_place {
            row.clear();
            for _ in 0..FRAMES {
                random_row(&mut rng, &mut frame);
                row.extend(frame.iter().map(|x| x * scale));
            }
            builder
                .add(TemplateMeta { place, template }, &row)
                .expect("valid row");
        }
    }
    builder.build()
}

fn bench_frames_two_stage(c: &mut Criterion) {
    let exact = build_frame_index(places(), 4, 4, RowPrecision::F32);
    // The same rows in int8 (one scale a frame), as `index.exact_rows = "int8"` keeps them.
    let lean = build_frame_index(places(), 4, 4, RowPrecision::Int8);
    let mut rng = StdRng::seed_from_u64(40);
    // One stored frame plus noise: a single-frame query with a real answer.
    let queries: Vec<Vec<f32>> = (0..16)
        .map(|i| {
            let row = exact.row(i * 2477 % exact.len()).expect("row exists");
            let frame = &row[(i % FRAMES) * FRAME..(i % FRAMES + 1) * FRAME];
            let mut noise = vec![0.0f32; FRAME];
            random_row(&mut rng, &mut noise);
            frame.iter().zip(&noise).map(|(f, n)| f + 0.2 * n).collect()
        })
        .collect();
    let policy = MatchPolicy {
        threshold: 0.0,
        margin: 0.0,
    };
    let mut group = c.benchmark_group(format!("frames_{}x4x{FRAMES}x{FRAME}", exact.places()));
    group.throughput(Throughput::Elements(1));
    group.sampling_mode(SamplingMode::Flat);
    group.sample_size(20);
    let mut next = 0usize;
    for (name, index) in [
        ("exact_aligned_scan", &exact),
        ("exact_aligned_scan_int8", &lean),
    ] {
        group.bench_function(name, |b| {
            b.iter(|| {
                next = (next + 1) % queries.len();
                black_box(
                    index
                        .recognize_frames(&[&queries[next]], FRAME, 5, &policy)
                        .map(|r| r.best),
                )
            })
        });
    }
    let agree = queries
        .iter()
        .filter(|q| {
            let e = exact.recognize_frames(&[q], FRAME, 1, &policy);
            let l = lean.recognize_frames(&[q], FRAME, 1, &policy);
            matches!((e, l), (Ok(e), Ok(l)) if e.best.map(|b| b.place) == l.best.map(|b| b.place))
        })
        .count();
    eprintln!(
        "int8 exact rows: {} MB against {} MB f32; best place agrees on {agree}/{} queries",
        lean.bytes() / 1_000_000,
        exact.bytes() / 1_000_000,
        queries.len()
    );
    // `None`: one compact stage; `Some(128)`: the service's default coarse prefix in front of it.
    for (projection, coarse, coarse_bits, rows) in [
        (512usize, None, 8u8, &exact),
        (256, None, 8, &exact),
        (512, None, 8, &lean),
        (512, Some(128usize), 8, &exact),
        (512, Some(128), 4, &exact),
    ] {
        let cfg = CompactConfig {
            projection_dim: Some(projection),
            coarse_dim: coarse,
            coarse_bits,
            ..CompactConfig::default()
        };
        let started = Instant::now();
        let index = rows
            .clone()
            .with_compact_frames(cfg, FRAME)
            .expect("valid config");
        let label = match (rows.row_precision(), coarse) {
            (RowPrecision::F32, None) => format!("two_stage_int8_{projection}"),
            (RowPrecision::Int8, None) => format!("two_stage_int8_{projection}_int8_rows"),
            (_, Some(c)) if coarse_bits == 8 => format!("two_stage_int8_{projection}_coarse_{c}"),
            (_, Some(c)) => format!("two_stage_int8_{projection}_coarse_{c}_{coarse_bits}bit"),
        };
        let agree = queries
            .iter()
            .filter(|q| {
                let e = exact.recognize_frames(&[q], FRAME, 1, &policy);
                let f = index.recognize_frames_two_stage(&[q], FRAME, 1, &policy);
                matches!((e, f), (Ok(e), Ok(f))
                    if e.best.map(|b| b.place) == f.best.map(|b| b.place))
            })
            .count();
        eprintln!(
            "{label}: built in {:.2} s; exact rows {} MB, compact rows {} MB; \
             best place agrees with the exact f32 scan on {agree}/{} queries",
            started.elapsed().as_secs_f64(),
            index.bytes() / 1_000_000,
            index.compact_bytes() / 1_000_000,
            queries.len()
        );
        group.bench_function(label, |b| {
            b.iter(|| {
                next = (next + 1) % queries.len();
                black_box(
                    index
                        .recognize_frames_two_stage(&[&queries[next]], FRAME, 5, &policy)
                        .map(|r| r.best),
                )
            })
        });
    }
    group.finish();
}

fn bench_int8_kernels(c: &mut Criterion) {
    let a: Vec<i8> = (0..512).map(|i| (i * 37 % 255 - 127) as i8).collect();
    let b: Vec<i8> = (0..512).map(|i| (i * 91 % 255 - 127) as i8).collect();
    let mut group = c.benchmark_group("int8_dot_512");
    group.throughput(Throughput::Elements(1));
    group.bench_function("dot_i8", |bench| {
        bench.iter(|| black_box(kernels::dot_i8(black_box(&a), black_box(&b))))
    });
    group.bench_function("dot_i8_symmetric", |bench| {
        bench.iter(|| black_box(kernels::dot_i8_symmetric(black_box(&a), black_box(&b))))
    });
    group.finish();
    // One query segment against many stored ones, as the compact scans use it: a call a row
    // against the rows kernel, at the coarse prefix's 128 codes and the full 512 (64 MB of rows,
    // beyond the caches like a real map's).
    for dim in [128usize, 512] {
        let n = (64 << 20) / dim;
        let rows: Vec<i8> = (0..n * dim)
            .map(|i| (i * 37 % 255) as i32 as i8)
            .map(|c| c.max(-127))
            .collect();
        let query: Vec<i8> = b[..dim].to_vec();
        let mut out = vec![0i32; n];
        let mut group = c.benchmark_group(format!("int8_rows_{n}x{dim}"));
        group.throughput(Throughput::Bytes((n * dim) as u64));
        group.bench_function("dot_i8_symmetric_per_row", |bench| {
            bench.iter(|| {
                for (o, row) in out.iter_mut().zip(rows.chunks_exact(dim)) {
                    *o = kernels::dot_i8_symmetric(row, &query);
                }
                black_box(out[n / 2])
            })
        });
        group.bench_function("dot_i8_symmetric_rows", |bench| {
            bench.iter(|| {
                kernels::dot_i8_symmetric_rows(&rows, &query, &mut out);
                black_box(out[n / 2])
            })
        });
        // The same rows as 4-bit codes (`index.compact_coarse_bits = 4`): half the bytes.
        let nibbles: Vec<u8> = rows.iter().map(|&c| (c as u8) & 0x0f).collect();
        let mut packed = vec![0u8; n * dim / 2];
        kernels::pack_nibbles(&nibbles, &mut packed);
        group.bench_function("dot_u4_i8_rows", |bench| {
            bench.iter(|| {
                kernels::dot_u4_i8_rows(&packed, &query, &mut out);
                black_box(out[n / 2])
            })
        });
        group.finish();
    }
}

criterion_group!(
    benches,
    bench_scan,
    bench_two_stage,
    bench_frames_two_stage,
    bench_int8_kernels,
    bench_parallel_threshold
);
criterion_main!(benches);
