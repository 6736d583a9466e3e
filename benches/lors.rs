//! LORS speed: Gram + solve from the d x s input, for d x s = 4096x5, 4096x20, 40000x10, 4096x50.
//!
//! Run: `cargo bench --bench lors -- --warm-up-time 1 --measurement-time 3`
//!
//! Data: random unit f32 columns (uniform entries), where every 4th column is a near-duplicate of
//! an earlier one (plus uniform noise of relative size 0.1, renormalised: cosine about 0.995), so
//! that selection matters. lambda = 2.1: the rows of isolated scenes vanish at the optimum and
//! each group of near-duplicates keeps its representatives (the summary prints the count).
//! Groups: `lors_fast` (default method), `lors_algorithm1` (the paper's Algorithm 1 in Rust, same
//! tolerance as the numpy baseline), `gram_f64` / `gram_f64faer` / `gram_f32blocked` (the Gram
//! step alone: the default f64 kernel, faer's matmul in f64, f32 chunks through faer). Before
//! measuring, a table shows the objectives both methods reach.
//! After criterion, if `python3` with numpy is available, `benches/lors_numpy.py` times the
//! paper's Algorithm 1 in numpy on the same matrices (written as .npy to target/lors_bench/), so
//! the baseline is measured in the same run on the same machine.

use std::hint::black_box;
use std::path::PathBuf;
use std::process::Command;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use npyz::WriterBuilder;
use placerec::solve::{
    gram_from_columns, gram_from_columns_with, solve_lors, solve_lors_gram, GramKernel, LorsMethod,
    LorsParams,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const SIZES: [(usize, usize); 4] = [(4096, 5), (4096, 20), (40000, 10), (4096, 50)];
/// Large enough that the isolated scenes' rows vanish (their ||g_i|| is about 1, so they stay only
/// for lambda < 2) while each group of near-duplicates keeps a representative.
const LAMBDA: f64 = 2.1;
/// Relative objective decrease at which Algorithm 1 stops, here and in the numpy baseline.
const ALGORITHM1_TOL: f64 = 1e-9;

fn columns(d: usize, s: usize, seed: u64) -> Vec<Vec<f32>> {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut out: Vec<Vec<f32>> = Vec::with_capacity(s);
    for i in 0..s {
        let mut column: Vec<f32> = if i % 4 == 3 {
            let source = rng.random_range(0..i);
            out[source]
                .iter()
                .map(|&v| v + 0.1 * (3.0 / d as f32).sqrt() * rng.random_range(-1.0..1.0f32))
                .collect()
        } else {
            (0..d).map(|_| rng.random_range(-1.0..1.0f32)).collect()
        };
        let n = column.iter().map(|v| v * v).sum::<f32>().sqrt();
        column.iter_mut().for_each(|v| *v /= n);
        out.push(column);
    }
    out
}

fn params(method: LorsMethod) -> LorsParams {
    LorsParams {
        lambda: LAMBDA,
        method,
        tol: if method == LorsMethod::Algorithm1 {
            ALGORITHM1_TOL
        } else {
            LorsParams::default().tol
        },
        ..LorsParams::default()
    }
}

fn bench_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/lors_bench")
}

/// Writes X as a C-order d x s float32 .npy for the numpy baseline.
fn write_npy(path: &PathBuf, cols: &[Vec<f32>]) -> std::io::Result<()> {
    let (d, s) = (cols[0].len(), cols.len());
    let mut bytes = Vec::new();
    {
        let mut writer = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&[d as u64, s as u64])
            .writer(&mut bytes)
            .begin_nd()?;
        for i in 0..d {
            for column in cols {
                writer.push(&column[i])?;
            }
        }
        writer.finish()?;
    }
    std::fs::write(path, bytes)
}

fn summary() {
    let dir = bench_dir();
    let _ = std::fs::create_dir_all(&dir);
    eprintln!("lambda = {LAMBDA}; objective of fast vs algorithm1 (tol {ALGORITHM1_TOL:e})");
    eprintln!(
        "size        zero rows  kept(0.9)  fast objective       alg1 objective       rel gap    fast iters  alg1 iters"
    );
    for (d, s) in SIZES {
        let cols = columns(d, s, 7);
        let refs: Vec<&[f32]> = cols.iter().map(|c| c.as_slice()).collect();
        let gram = gram_from_columns(&refs).expect("gram");
        let fast = solve_lors_gram(&gram, s, &params(LorsMethod::Fast)).expect("fast");
        let alg1 = solve_lors_gram(&gram, s, &params(LorsMethod::Algorithm1)).expect("alg1");
        let zero_rows = fast.rho.iter().filter(|&&r| r == 0.0).count();
        let (f, a) = (fast.final_objective(), alg1.final_objective());
        let kept = fast.select_templates(0.9).map(|k| k.len()).unwrap_or(0);
        eprintln!(
            "{:<11} {:>9}  {:>9}  {:<20.15} {:<20.15} {:.2e}   {:>10}  {:>10}",
            format!("{d}x{s}"),
            zero_rows,
            kept,
            f,
            a,
            (a - f) / f.abs(),
            fast.iterations,
            alg1.iterations
        );
        let _ = write_npy(&dir.join(format!("X_{d}x{s}.npy")), &cols);
    }
}

fn bench_lors(c: &mut Criterion) {
    summary();
    for (group_name, method) in [
        ("lors_fast", LorsMethod::Fast),
        ("lors_algorithm1", LorsMethod::Algorithm1),
    ] {
        let mut group = c.benchmark_group(group_name);
        if method == LorsMethod::Algorithm1 {
            // Hundreds to thousands of iterations per solve: fewer samples keep the run short.
            group.sample_size(10);
        }
        for (d, s) in SIZES {
            let cols = columns(d, s, 7);
            let refs: Vec<&[f32]> = cols.iter().map(|c| c.as_slice()).collect();
            let p = params(method);
            group.bench_with_input(
                BenchmarkId::from_parameter(format!("{d}x{s}")),
                &refs,
                |b, refs| b.iter(|| solve_lors(black_box(refs), &p).expect("solve")),
            );
        }
        group.finish();
    }
    for (group_name, kernel) in [
        ("gram_f64", GramKernel::F64),
        ("gram_f64faer", GramKernel::F64Faer),
        ("gram_f32blocked", GramKernel::F32Blocked),
    ] {
        let mut group = c.benchmark_group(group_name);
        for (d, s) in SIZES {
            let cols = columns(d, s, 7);
            let refs: Vec<&[f32]> = cols.iter().map(|c| c.as_slice()).collect();
            group.bench_with_input(
                BenchmarkId::from_parameter(format!("{d}x{s}")),
                &refs,
                |b, refs| b.iter(|| gram_from_columns_with(black_box(refs), kernel).expect("gram")),
            );
        }
        group.finish();
    }
}

fn numpy_baseline(_c: &mut Criterion) {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("benches/lors_numpy.py");
    let output = Command::new("python3")
        .arg(&script)
        .arg(bench_dir())
        .arg(LAMBDA.to_string())
        .arg(ALGORITHM1_TOL.to_string())
        .output();
    match output {
        Ok(out) if out.status.success() => {
            eprintln!("numpy Algorithm 1 baseline (same run):");
            eprint!("{}", String::from_utf8_lossy(&out.stdout));
        }
        Ok(out) => eprintln!(
            "numpy baseline skipped: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ),
        Err(e) => eprintln!("numpy baseline skipped: cannot run python3 ({e})"),
    }
}

criterion_group!(benches, bench_lors, numpy_baseline);
criterion_main!(benches);
