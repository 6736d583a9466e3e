//! Gram matrix G = X^T X of the scene features, the only step of LORS whose cost depends on d.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};

use super::LorsError;

/// How f32 scene features are accumulated into the f64 Gram matrix.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum GramKernel {
    /// Products and sums in f64 (a product of two f32 values is exact in f64, so the only rounding
    /// is the f64 summation). For s < 16, pairwise dot products over the lower triangle, compiled
    /// for AVX2+FMA and chosen at run time when the CPU has it; for s >= 16, faer's matmul on f64
    /// chunks ([`GramKernel::F64Faer`]), which blocks registers better once there are many pairs
    /// (measured with `cargo bench --bench lors`, groups gram_*).
    #[default]
    F64,
    /// Rows converted to f64 chunk by chunk and multiplied by faer's matmul (full s x s product).
    F64Faer,
    /// Each chunk of rows is multiplied in f32 and the chunk's partial Gram is added into f64, which
    /// bounds the f32 rounding to one chunk's worth of terms.
    F32Blocked,
}

/// Rows per chunk: small enough that a chunk of all s columns stays in L1/L2 while faer multiplies it,
/// large enough that faer's per-call overhead is amortised.
const CHUNK_ROWS: usize = 512;

/// Checks that `columns` is a non-empty set of equal, non-zero length columns; returns (d, s).
pub(crate) fn check_columns<T>(columns: &[&[T]]) -> Result<(usize, usize), LorsError> {
    let s = columns.len();
    let first = columns.first().ok_or(LorsError::Empty)?;
    let d = first.len();
    if d == 0 {
        return Err(LorsError::EmptyFeatures);
    }
    for (index, column) in columns.iter().enumerate() {
        if column.len() != d {
            return Err(LorsError::Mismatched {
                what: "scene feature length",
                index,
                expected: d,
                got: column.len(),
            });
        }
    }
    Ok((d, s))
}

/// A NaN or infinity anywhere in column i makes G_ii NaN or infinite (f32 squares cannot overflow
/// in f64), so checking the diagonal validates the input without a second pass over X.
fn check_diagonal(gram: &[f64], s: usize) -> Result<(), LorsError> {
    for i in 0..s {
        if !gram[i * s + i].is_finite() {
            return Err(LorsError::NonFinite {
                what: "scene feature column",
                index: i,
            });
        }
    }
    Ok(())
}

/// G = X^T X (row-major s x s) for X given as s columns of length d, with the default kernel.
pub fn gram_from_columns(columns: &[&[f32]]) -> Result<Vec<f64>, LorsError> {
    gram_from_columns_with(columns, GramKernel::default())
}

/// G = X^T X (row-major s x s) with an explicit accumulation kernel.
pub fn gram_from_columns_with(
    columns: &[&[f32]],
    kernel: GramKernel,
) -> Result<Vec<f64>, LorsError> {
    let (d, s) = check_columns(columns)?;
    let mut gram = Mat::<f64>::zeros(s, s);
    let chunk_rows = CHUNK_ROWS.min(d);
    match kernel {
        GramKernel::F64Faer => return gram_chunked_f64(columns, d, s),
        GramKernel::F64 => return gram_auto_f64(columns, d, s),
        GramKernel::F32Blocked => {
            let mut chunk = Mat::<f32>::zeros(chunk_rows, s);
            let mut partial = Mat::<f32>::zeros(s, s);
            for start in (0..d).step_by(chunk_rows) {
                let rows = chunk_rows.min(d - start);
                for (j, column) in columns.iter().enumerate() {
                    if let Some(dst) = chunk.col_mut(j).try_as_col_major_mut() {
                        dst.as_slice_mut()[..rows].copy_from_slice(&column[start..start + rows]);
                    }
                }
                let block = chunk.as_ref().subrows(0, rows);
                matmul(
                    partial.as_mut(),
                    Accum::Replace,
                    block.transpose(),
                    block,
                    1.0,
                    Par::Seq,
                );
                for j in 0..s {
                    for i in 0..s {
                        gram[(i, j)] += f64::from(partial[(i, j)]);
                    }
                }
            }
        }
    }
    let out = to_row_major(gram.as_ref());
    check_diagonal(&out, s)?;
    Ok(out)
}

/// G = X^T X (row-major s x s) for f64 columns.
pub fn gram_from_columns_f64(columns: &[&[f64]]) -> Result<Vec<f64>, LorsError> {
    let (d, s) = check_columns(columns)?;
    gram_auto_f64(columns, d, s)
}

/// Below this many scenes the pairwise dot kernel beats faer's matmul.
const DOT_KERNEL_MAX_SCENES: usize = 16;

fn gram_auto_f64<T: Copy + Into<f64>>(
    columns: &[&[T]],
    d: usize,
    s: usize,
) -> Result<Vec<f64>, LorsError> {
    if s < DOT_KERNEL_MAX_SCENES {
        gram_dot_f64(columns, d, s)
    } else {
        gram_chunked_f64(columns, d, s)
    }
}

/// Rows per pass of the dot-product kernel: a pass touches s chunks of this many rows, which stay
/// in L1/L2 while every pair (i, j) is accumulated, so X is streamed from memory once.
const DOT_CHUNK_ROWS: usize = 2048;
/// f64 lanes per accumulator: four AVX2 registers, four independent FMA chains. With two (8 lanes)
/// each dot product waited on FMA latency: `cargo bench --bench lors -- gram_f64/` gave 307 us at
/// 40000 x 10 with 8 lanes and 205 us with 16, back to back; 32 lanes, or the same code compiled
/// for AVX-512, gained nothing more in cold `placerec lors` calls.
const LANES: usize = 16;

fn gram_dot_f64<T: Copy + Into<f64>>(
    columns: &[&[T]],
    d: usize,
    s: usize,
) -> Result<Vec<f64>, LorsError> {
    let mut gram = vec![0.0; s * s];
    for start in (0..d).step_by(DOT_CHUNK_ROWS) {
        let end = (start + DOT_CHUNK_ROWS).min(d);
        accumulate_chunk(columns, start, end, &mut gram);
    }
    for i in 0..s {
        for j in 0..i {
            gram[j * s + i] = gram[i * s + j];
        }
    }
    check_diagonal(&gram, s)?;
    Ok(gram)
}

fn accumulate_chunk<T: Copy + Into<f64>>(
    columns: &[&[T]],
    start: usize,
    end: usize,
    gram: &mut [f64],
) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above), the only requirement of
            // calling a function compiled with those target features.
            unsafe { accumulate_chunk_avx2(columns, start, end, gram) };
            return;
        }
    }
    accumulate_chunk_portable::<T, false>(columns, start, end, gram);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_chunk_avx2<T: Copy + Into<f64>>(
    columns: &[&[T]],
    start: usize,
    end: usize,
    gram: &mut [f64],
) {
    accumulate_chunk_portable::<T, true>(columns, start, end, gram);
}

/// Lower triangle of G += X[start..end]^T X[start..end], one dot product per pair. Written as
/// independent lane sums so that the compiler vectorises it (FP addition is not reassociated
/// otherwise). `FUSED` selects
/// `mul_add`, which is one instruction with FMA and a slow library call without it.
#[inline(always)]
fn accumulate_chunk_portable<T: Copy + Into<f64>, const FUSED: bool>(
    columns: &[&[T]],
    start: usize,
    end: usize,
    gram: &mut [f64],
) {
    let s = columns.len();
    for i in 0..s {
        let xi = &columns[i][start..end];
        for j in 0..=i {
            gram[i * s + j] += dot::<T, FUSED>(xi, &columns[j][start..end]);
        }
    }
}

/// Dot product in f64 with LANES independent partial sums.
#[inline(always)]
fn dot<T: Copy + Into<f64>, const FUSED: bool>(a: &[T], b: &[T]) -> f64 {
    let mut acc = [0.0f64; LANES];
    let mut a_blocks = a.chunks_exact(LANES);
    let mut b_blocks = b.chunks_exact(LANES);
    for (x, y) in (&mut a_blocks).zip(&mut b_blocks) {
        for l in 0..LANES {
            let (xv, yv): (f64, f64) = (x[l].into(), y[l].into());
            acc[l] = if FUSED {
                xv.mul_add(yv, acc[l])
            } else {
                acc[l] + xv * yv
            };
        }
    }
    let mut sum: f64 = acc.iter().sum();
    for (x, y) in a_blocks.remainder().iter().zip(b_blocks.remainder()) {
        sum += (*x).into() * (*y).into();
    }
    sum
}

/// Copies CHUNK_ROWS rows of every column into one column-major f64 block and lets faer add
/// block^T block into G; the block stays in cache, so X is read from memory exactly once.
fn gram_chunked_f64<T: Copy + Into<f64>>(
    columns: &[&[T]],
    d: usize,
    s: usize,
) -> Result<Vec<f64>, LorsError> {
    let chunk_rows = CHUNK_ROWS.min(d);
    let mut gram = Mat::<f64>::zeros(s, s);
    let mut chunk = Mat::<f64>::zeros(chunk_rows, s);
    for start in (0..d).step_by(chunk_rows) {
        let rows = chunk_rows.min(d - start);
        for (j, column) in columns.iter().enumerate() {
            if let Some(dst) = chunk.col_mut(j).try_as_col_major_mut() {
                for (out, &x) in dst.as_slice_mut()[..rows]
                    .iter_mut()
                    .zip(&column[start..start + rows])
                {
                    *out = x.into();
                }
            }
        }
        let block = chunk.as_ref().subrows(0, rows);
        matmul(
            gram.as_mut(),
            Accum::Add,
            block.transpose(),
            block,
            1.0,
            Par::Seq,
        );
    }
    let out = to_row_major(gram.as_ref());
    check_diagonal(&out, s)?;
    Ok(out)
}

/// Symmetrises while flattening: faer computes both triangles, and tiny asymmetries from different
/// summation orders would otherwise leak into the solvers.
fn to_row_major(gram: MatRef<'_, f64>) -> Vec<f64> {
    let s = gram.nrows();
    let mut out = vec![0.0; s * s];
    for i in 0..s {
        for j in 0..s {
            out[i * s + j] = 0.5 * (gram[(i, j)] + gram[(j, i)]);
        }
    }
    out
}
