//! Scan kernels: dot products and a memory-read baseline.
//!
//! Each kernel keeps `LANES` independent accumulators over `chunks_exact`, so LLVM turns the inner
//! loop into packed vector code (checked in the disassembly: 4 ymm multiply/add chains with AVX2) without needing fast-math: element `i` of every chunk always goes
//! to accumulator `i`, and the accumulators are reduced in a fixed order afterwards. That fixed
//! order makes the result bit-identical whichever instruction set runs it, which is what lets the
//! parallel scan and the sequential scan agree exactly.
//!
//! On x86-64 the same generic body is compiled a second time with AVX2 enabled and chosen at run
//! time; the default target only guarantees SSE2.

/// Independent accumulators per kernel. 32 f32 lanes = 8 SSE or 4 AVX registers, enough to hide
/// the add latency so the loop is limited by memory, not by the dependency chain.
const LANES: usize = 32;

/// Dot product of two equally long slices (extra elements of the longer one are ignored).
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above), the only requirement of `dot_avx2`.
            return unsafe { dot_avx2(a, b) };
        }
    }
    dot_portable(a, b)
}

/// Sum of all elements: reads the buffer exactly like [`dot`] reads a template row, so it is the
/// like-for-like memory-read baseline the scan is measured against.
#[inline]
pub fn sum(a: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 support was checked just above.
            return unsafe { sum_avx2(a) };
        }
    }
    sum_portable(a)
}

/// Dot product of f32 values with int8 codes read as f32 (the exact rows of an int8 index
/// against a query frame), accumulated like [`dot`]; extra elements of the longer are ignored.
#[inline]
pub fn dot_f32_i8(a: &[f32], b: &[i8]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 support was checked just above.
            return unsafe { dot_f32_i8_avx2(a, b) };
        }
    }
    dot_f32_i8_portable(a, b)
}

/// Integer dot product of two equally long i8 slices, accumulated exactly in i32.
///
/// Exact for lengths up to 2^31 / 127^2 (about 133,000), far above any compact dimension.
#[inline]
pub fn dot_i8(a: &[i8], b: &[i8]) -> i32 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 support was checked just above.
            return unsafe { dot_i8_avx2(a, b) };
        }
    }
    dot_i8_portable(a, b)
}

/// Integer dot product of two equally long slices of *symmetric* int8 codes (every value in
/// `-127..=127`, as [`quantise`](super::compact) produces), accumulated exactly in i32.
///
/// The restriction buys a kernel several times faster than [`dot_i8`] on AVX2: it multiplies 32
/// byte pairs per instruction with `maddubs`, whose 16-bit pair sums cannot saturate when no
/// value is -128. Outside the range the result is unspecified (but no panic occurs).
#[inline]
pub fn dot_i8_symmetric(a: &[i8], b: &[i8]) -> i32 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 support was checked just above.
            return unsafe { dot_i8_symmetric_avx2(a, b) };
        }
    }
    dot_i8_portable(a, b)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_i8_symmetric_avx2(a: &[i8], b: &[i8]) -> i32 {
    use std::arch::x86_64::{
        __m256i, _mm256_add_epi32, _mm256_castsi256_si128, _mm256_extracti128_si256,
        _mm256_loadu_si256, _mm256_madd_epi16, _mm256_maddubs_epi16, _mm256_set1_epi16,
        _mm256_setzero_si256, _mm256_sign_epi8, _mm_add_epi32, _mm_cvtsi128_si32,
        _mm_shuffle_epi32,
    };
    const STEP: usize = 32;
    let n = a.len().min(b.len());
    let blocks = n / STEP;
    let ones = _mm256_set1_epi16(1);
    let mut acc = _mm256_setzero_si256();
    for i in 0..blocks {
        // SAFETY: `i * STEP + STEP <= n` bytes are in bounds of both slices; unaligned loads.
        let (va, vb) = unsafe {
            (
                _mm256_loadu_si256(a.as_ptr().add(i * STEP).cast::<__m256i>()),
                _mm256_loadu_si256(b.as_ptr().add(i * STEP).cast::<__m256i>()),
            )
        };
        // a * b = |a| * (b * sign(a)): an unsigned times a signed byte, as maddubs needs.
        let magnitude = _mm256_sign_epi8(va, va);
        let signed = _mm256_sign_epi8(vb, va);
        let pairs = _mm256_maddubs_epi16(magnitude, signed);
        acc = _mm256_add_epi32(acc, _mm256_madd_epi16(pairs, ones));
    }
    let half = _mm_add_epi32(
        _mm256_castsi256_si128(acc),
        _mm256_extracti128_si256::<1>(acc),
    );
    let quarter = _mm_add_epi32(half, _mm_shuffle_epi32::<0b01_00_11_10>(half));
    let lane = _mm_add_epi32(quarter, _mm_shuffle_epi32::<0b10_11_00_01>(quarter));
    let tail = dot_i8_portable(&a[blocks * STEP..n], &b[blocks * STEP..n]);
    _mm_cvtsi128_si32(lane) + tail
}

/// [`dot_i8_symmetric`] of `query` with each `query.len()`-long row of `rows`, into `out` (one
/// value a row; `rows` holds `out.len()` rows back to back). Same codes, same results.
///
/// The compact scans score every stored segment against one short query segment, where a call a
/// segment spends more on the call, the dispatch and the horizontal sum than on the 128 bytes
/// themselves. Here each query block is loaded once for four rows, which share one reduction.
pub fn dot_i8_symmetric_rows(rows: &[i8], query: &[i8], out: &mut [i32]) {
    let dim = query.len();
    assert_eq!(
        rows.len(),
        dim * out.len(),
        "rows must hold out.len() rows of query.len()"
    );
    #[cfg(target_arch = "x86_64")]
    {
        if dim % 32 == 0 && dim > 0 && std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 support was checked just above; lengths were checked by the assert.
            unsafe { dot_i8_symmetric_rows_avx2(rows, query, out) };
            return;
        }
    }
    if dim == 0 {
        out.fill(0);
        return;
    }
    for (row, o) in rows.chunks_exact(dim).zip(out.iter_mut()) {
        *o = dot_i8_symmetric(row, query);
    }
}

/// `Σ u_i q_i` of each row of 4-bit values `u` (0..=15) in `rows` against the int8 `query`, into
/// `out`. A row of `query.len()` values is `query.len() / 2` bytes (a multiple of 64 values, so
/// a multiple of 32 bytes): in each 32-byte block, byte `b` holds value `b` of the block's 64 in
/// its low nibble and value `32 + b` in its high nibble, so that one load and two masks give two
/// 32-value halves in the order the query is stored. Exact in i32.
///
/// Half the bytes of [`dot_i8_symmetric_rows`] for a scan whose speed is the memory it reads;
/// the packing is [`pack_nibbles`].
pub fn dot_u4_i8_rows(rows: &[u8], query: &[i8], out: &mut [i32]) {
    let dim = query.len();
    assert!(dim % 64 == 0, "4-bit rows are whole 64-value blocks");
    assert_eq!(
        rows.len(),
        dim / 2 * out.len(),
        "rows must hold out.len() rows of query.len() values"
    );
    #[cfg(target_arch = "x86_64")]
    {
        if dim > 0 && std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 support was checked just above; lengths were checked by the asserts.
            unsafe { dot_u4_i8_rows_avx2(rows, query, out) };
            return;
        }
    }
    let bytes = dim / 2;
    for (r, o) in out.iter_mut().enumerate() {
        let row = &rows[r * bytes..(r + 1) * bytes];
        *o = row
            .chunks_exact(32)
            .zip(query.chunks_exact(64))
            .map(|(packed, q)| {
                packed
                    .iter()
                    .enumerate()
                    .map(|(b, &v)| {
                        i32::from(v & 0x0f) * i32::from(q[b])
                            + i32::from(v >> 4) * i32::from(q[32 + b])
                    })
                    .sum::<i32>()
            })
            .sum();
    }
}

/// Packs values `0..=15` (a multiple of 64 of them) in the layout [`dot_u4_i8_rows`] reads.
pub fn pack_nibbles(values: &[u8], out: &mut [u8]) {
    debug_assert!(values.len() % 64 == 0 && out.len() == values.len() / 2);
    for (block, packed) in values.chunks_exact(64).zip(out.chunks_exact_mut(32)) {
        for (b, p) in packed.iter_mut().enumerate() {
            *p = (block[b] & 0x0f) | (block[32 + b] << 4);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_u4_i8_rows_avx2(rows: &[u8], query: &[i8], out: &mut [i32]) {
    use std::arch::x86_64::{
        __m256i, _mm256_add_epi16, _mm256_add_epi32, _mm256_and_si256, _mm256_loadu_si256,
        _mm256_madd_epi16, _mm256_maddubs_epi16, _mm256_set1_epi16, _mm256_set1_epi8,
        _mm256_setzero_si256, _mm256_srli_epi16,
    };
    let dim = query.len();
    let bytes = dim / 2;
    let blocks = bytes / 32;
    let ones = _mm256_set1_epi16(1);
    let low = _mm256_set1_epi8(0x0f);
    for (r, out) in out.iter_mut().enumerate() {
        let mut acc = _mm256_setzero_si256();
        for i in 0..blocks {
            // SAFETY: row `r` (an index of `out`) spans `r * bytes..(r + 1) * bytes` of `rows`,
            // and query block `i` spans `64 i..64 i + 64` of `query` (`blocks * 64 == dim`).
            let (v, q0, q1) = unsafe {
                (
                    _mm256_loadu_si256(rows.as_ptr().add(r * bytes + i * 32).cast::<__m256i>()),
                    _mm256_loadu_si256(query.as_ptr().add(i * 64).cast::<__m256i>()),
                    _mm256_loadu_si256(query.as_ptr().add(i * 64 + 32).cast::<__m256i>()),
                )
            };
            let lo = _mm256_and_si256(v, low);
            let hi = _mm256_and_si256(_mm256_srli_epi16::<4>(v), low);
            // Each pair sum is at most 2 * 15 * 127, so two of them fit in i16.
            let pairs =
                _mm256_add_epi16(_mm256_maddubs_epi16(lo, q0), _mm256_maddubs_epi16(hi, q1));
            acc = _mm256_add_epi32(acc, _mm256_madd_epi16(pairs, ones));
        }
        *out = horizontal_sum_i32(acc);
    }
}

/// The sum of the eight i32 lanes of `acc`.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2")]
fn horizontal_sum_i32(acc: std::arch::x86_64::__m256i) -> i32 {
    use std::arch::x86_64::{
        _mm256_castsi256_si128, _mm256_extracti128_si256, _mm256_hadd_epi32, _mm256_setzero_si256,
        _mm_add_epi32, _mm_cvtsi128_si32,
    };
    let z = _mm256_setzero_si256();
    let h = _mm256_hadd_epi32(_mm256_hadd_epi32(acc, z), z);
    _mm_cvtsi128_si32(_mm_add_epi32(
        _mm256_castsi256_si128(h),
        _mm256_extracti128_si256::<1>(h),
    ))
}

/// `dim` (a multiple of 32) per row; four rows per step, their sums reduced together.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_i8_symmetric_rows_avx2(rows: &[i8], query: &[i8], out: &mut [i32]) {
    use std::arch::x86_64::{
        __m128i, __m256i, _mm256_add_epi32, _mm256_castsi256_si128, _mm256_extracti128_si256,
        _mm256_hadd_epi32, _mm256_loadu_si256, _mm256_madd_epi16, _mm256_maddubs_epi16,
        _mm256_set1_epi16, _mm256_setzero_si256, _mm256_sign_epi8, _mm_add_epi32, _mm_storeu_si128,
    };
    const STEP: usize = 32;
    let dim = query.len();
    let blocks = dim / STEP;
    let ones = _mm256_set1_epi16(1);
    // a * b = |q| * (r * sign(q)): the query gives the unsigned side once for every row.
    // a * b = |q| * (r * sign(q)): the query block gives the unsigned side for four rows at once.
    // SAFETY (both): block `i < blocks` lies within `query` (`blocks * STEP == dim`).
    let query_block =
        |i: usize| unsafe { _mm256_loadu_si256(query.as_ptr().add(i * STEP).cast::<__m256i>()) };
    // Four rows per step, in one loop so their chains run side by side (a closure would not
    // inherit AVX2 and would be called, not inlined).
    // Long rows take one at a time: four rows' blocks side by side would be four streams through
    // memory instead of one, and the reduction is a small part of a long row.
    let quads = if dim <= 128 { out.len() / 4 } else { 0 };
    for k in 0..quads {
        let base = 4 * k * dim;
        let mut acc = [_mm256_setzero_si256(); 4];
        for i in 0..blocks {
            let sign = query_block(i);
            let magnitude = _mm256_sign_epi8(sign, sign);
            for (lane, acc) in acc.iter_mut().enumerate() {
                // SAFETY: row `4k + lane < out.len()` spans `dim` bytes from
                // `base + lane * dim` of `rows`, whose length was asserted.
                let v = unsafe {
                    _mm256_loadu_si256(
                        rows.as_ptr()
                            .add(base + lane * dim + i * STEP)
                            .cast::<__m256i>(),
                    )
                };
                let pairs = _mm256_maddubs_epi16(magnitude, _mm256_sign_epi8(v, sign));
                *acc = _mm256_add_epi32(*acc, _mm256_madd_epi16(pairs, ones));
            }
        }
        // Per 128-bit half: [a0+a1, a2+a3, b0+b1, b2+b3], then the four rows' partial sums.
        let ab = _mm256_hadd_epi32(acc[0], acc[1]);
        let cd = _mm256_hadd_epi32(acc[2], acc[3]);
        let abcd = _mm256_hadd_epi32(ab, cd);
        let sums: __m128i = _mm_add_epi32(
            _mm256_castsi256_si128(abcd),
            _mm256_extracti128_si256::<1>(abcd),
        );
        // SAFETY: `out[4k..4k + 4]` is in bounds (`4k + 4 <= quads * 4 <= out.len()`).
        unsafe { _mm_storeu_si128(out.as_mut_ptr().add(4 * k).cast::<__m128i>(), sums) };
    }
    for (r, out) in out.iter_mut().enumerate().skip(quads * 4) {
        let mut acc = _mm256_setzero_si256();
        for i in 0..blocks {
            let sign = query_block(i);
            let magnitude = _mm256_sign_epi8(sign, sign);
            // SAFETY: row `r` (an index of `out`) spans `r * dim..(r + 1) * dim` of `rows`.
            let v = unsafe {
                _mm256_loadu_si256(rows.as_ptr().add(r * dim + i * STEP).cast::<__m256i>())
            };
            let pairs = _mm256_maddubs_epi16(magnitude, _mm256_sign_epi8(v, sign));
            acc = _mm256_add_epi32(acc, _mm256_madd_epi16(pairs, ones));
        }
        *out = horizontal_sum_i32(acc);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    dot_portable(a, b)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sum_avx2(a: &[f32]) -> f32 {
    sum_portable(a)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_i8_avx2(a: &[i8], b: &[i8]) -> i32 {
    dot_i8_portable(a, b)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_f32_i8_avx2(a: &[f32], b: &[i8]) -> f32 {
    dot_f32_i8_portable(a, b)
}

#[inline(always)]
fn reduce_lanes(acc: &[f32; LANES]) -> f32 {
    // A plain left-to-right sum: fixed order, and (unlike a hand-written pairwise tree, which
    // made LLVM fall back to 2-wide code for the whole kernel) it keeps the main loop vectorised.
    acc.iter().sum()
}

#[inline(always)]
fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
    dot_widened(a, b)
}

/// The dot kernel's body over any second operand that widens to f32 exactly (f32 itself, int8
/// codes), so the int8 rows are summed in the same lanes and order as f32 rows.
#[inline(always)]
fn dot_widened<B: Copy + Into<f32>>(a: &[f32], b: &[B]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f32; LANES];
    let chunks_a = a.chunks_exact(LANES);
    let chunks_b = b.chunks_exact(LANES);
    let (tail_a, tail_b) = (chunks_a.remainder(), chunks_b.remainder());
    for (x, y) in chunks_a.zip(chunks_b) {
        // Iterator form on purpose: LLVM's loop vectoriser turns it into full-width packed
        // multiplies and adds, while the equivalent indexed loop was left to the SLP vectoriser,
        // which emitted 2-wide code with register shuffles (rustc 1.95).
        acc.iter_mut()
            .zip(x.iter().zip(y))
            .for_each(|(s, (p, q))| *s += p * (*q).into());
    }
    let mut tail = 0.0f32;
    for (x, y) in tail_a.iter().zip(tail_b) {
        tail += x * (*y).into();
    }
    reduce_lanes(&acc) + tail
}

#[inline(always)]
fn sum_portable(a: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let chunks = a.chunks_exact(LANES);
    let tail_part = chunks.remainder();
    for x in chunks {
        acc.iter_mut().zip(x).for_each(|(s, p)| *s += p);
    }
    let tail: f32 = tail_part.iter().sum();
    reduce_lanes(&acc) + tail
}

#[inline(always)]
fn dot_f32_i8_portable(a: &[f32], b: &[i8]) -> f32 {
    dot_widened(a, b)
}

#[inline(always)]
fn dot_i8_portable(a: &[i8], b: &[i8]) -> i32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0i32; LANES];
    let chunks_a = a.chunks_exact(LANES);
    let chunks_b = b.chunks_exact(LANES);
    let (tail_a, tail_b) = (chunks_a.remainder(), chunks_b.remainder());
    for (x, y) in chunks_a.zip(chunks_b) {
        acc.iter_mut()
            .zip(x.iter().zip(y))
            .for_each(|(s, (p, q))| *s += i32::from(*p) * i32::from(*q));
    }
    let mut total: i32 = acc.iter().sum();
    for (x, y) in tail_a.iter().zip(tail_b) {
        total += i32::from(*x) * i32::from(*y);
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive_dot(a: &[f32], b: &[f32]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| f64::from(*x) * f64::from(*y))
            .sum()
    }

    fn ramp(n: usize, phase: f32) -> Vec<f32> {
        (0..n).map(|i| ((i as f32) * 0.37 + phase).sin()).collect()
    }

    #[test]
    fn dot_matches_f64_reference_for_all_tail_lengths() {
        for n in [0, 1, 7, 31, 32, 33, 64, 100, 4096, 4099] {
            let (a, b) = (ramp(n, 0.1), ramp(n, 1.3));
            let got = f64::from(dot(&a, &b));
            let want = naive_dot(&a, &b);
            assert!(
                (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                "n={n}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn dispatched_and_portable_kernels_agree_bitwise() {
        let (a, b) = (ramp(4133, 0.2), ramp(4133, 2.0));
        assert_eq!(dot(&a, &b).to_bits(), dot_portable(&a, &b).to_bits());
        assert_eq!(sum(&a).to_bits(), sum_portable(&a).to_bits());
    }

    #[test]
    fn sum_matches_reference() {
        let a = ramp(1000, 0.5);
        let want: f64 = a.iter().map(|x| f64::from(*x)).sum();
        assert!((f64::from(sum(&a)) - want).abs() < 1e-3);
    }

    #[test]
    fn symmetric_int8_kernel_is_exact_for_every_length_and_extreme_values() {
        for len in [0usize, 1, 31, 32, 33, 64, 100, 512, 1000] {
            let a: Vec<i8> = (0..len)
                .map(|i| (((i * 37) % 255) as i32 - 127) as i8)
                .collect();
            let b: Vec<i8> = (0..len)
                .map(|i| (((i * 91 + 5) % 255) as i32 - 127) as i8)
                .collect();
            let want: i64 = a
                .iter()
                .zip(&b)
                .map(|(x, y)| i64::from(*x) * i64::from(*y))
                .sum();
            assert_eq!(i64::from(dot_i8_symmetric(&a, &b)), want, "len {len}");
            assert_eq!(dot_i8_symmetric(&a, &b), dot_i8_portable(&a, &b));
        }
        // All pairs at the extremes: the largest 16-bit pair sums maddubs forms.
        for (x, y) in [(127i8, 127i8), (-127, -127), (127, -127), (-127, 127)] {
            let a = vec![x; 96];
            let b = vec![y; 96];
            assert_eq!(dot_i8_symmetric(&a, &b), 96 * i32::from(x) * i32::from(y));
        }
    }

    /// The next value of a xorshift64 generator: test codes without a dependency.
    fn xorshift(state: &mut u64) -> u64 {
        *state ^= *state << 13;
        *state ^= *state >> 7;
        *state ^= *state << 17;
        *state
    }

    #[test]
    fn symmetric_rows_kernel_equals_one_call_per_row() {
        // Every row count around the four-row step, dims on and off the 32-byte fast path, and
        // codes at both ends of the symmetric range.
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut code = || {
            let state = xorshift(&mut state);
            match state % 11 {
                0 => 127,
                1 => -127,
                _ => (((state >> 8) % 255) as i32 - 127) as i8,
            }
        };
        for dim in [0usize, 1, 31, 32, 64, 96, 128, 130, 512] {
            for n in 0..10 {
                let query: Vec<i8> = (0..dim).map(|_| code()).collect();
                let rows: Vec<i8> = (0..dim * n).map(|_| code()).collect();
                let mut out = vec![i32::MIN; n];
                dot_i8_symmetric_rows(&rows, &query, &mut out);
                let expected: Vec<i32> = (0..n)
                    .map(|r| dot_i8_portable(&rows[r * dim..(r + 1) * dim], &query))
                    .collect();
                assert_eq!(out, expected, "dim {dim}, {n} rows");
            }
        }
        // The extreme case the range allows: every product 127 * 127, one sign.
        let query = vec![127i8; 128];
        let rows = vec![-127i8; 128 * 5];
        let mut out = vec![0; 5];
        dot_i8_symmetric_rows(&rows, &query, &mut out);
        assert_eq!(out, vec![-127 * 127 * 128; 5]);
    }

    #[test]
    fn four_bit_rows_kernel_is_the_plain_sum_of_unpacked_products() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || xorshift(&mut state);
        for dim in [64usize, 128, 192, 512] {
            for n in 0..7 {
                let query: Vec<i8> = (0..dim)
                    .map(|_| ((next() % 255) as i32 - 127) as i8)
                    .collect();
                let values: Vec<u8> = (0..dim * n).map(|_| (next() % 16) as u8).collect();
                let mut packed = vec![0u8; dim * n / 2];
                for (v, p) in values
                    .chunks_exact(dim)
                    .zip(packed.chunks_exact_mut(dim / 2))
                {
                    pack_nibbles(v, p);
                }
                let mut out = vec![i32::MIN; n];
                dot_u4_i8_rows(&packed, &query, &mut out);
                let expected: Vec<i32> = values
                    .chunks_exact(dim)
                    .map(|v| {
                        v.iter()
                            .zip(&query)
                            .map(|(&u, &q)| i32::from(u) * i32::from(q))
                            .sum()
                    })
                    .collect();
                assert_eq!(out, expected, "dim {dim}, {n} rows");
            }
        }
        // The largest pair sums the i16 step allows: 15 against -127 everywhere.
        let query = vec![-127i8; 128];
        let packed = vec![0xffu8; 64 * 3];
        let mut out = vec![0; 3];
        dot_u4_i8_rows(&packed, &query, &mut out);
        assert_eq!(out, vec![-15 * 127 * 128; 3]);
    }

    #[test]
    fn f32_by_int8_dot_is_the_f32_dot_of_the_codes_read_as_f32() {
        for n in [0usize, 1, 31, 32, 33, 100, 3780, 4099] {
            let a = ramp(n, 0.4);
            let codes: Vec<i8> = (0..n).map(|i| ((i * 53) % 255) as i8).collect();
            let as_f32: Vec<f32> = codes.iter().map(|&c| f32::from(c)).collect();
            // Same lanes, same order: the same bits as the f32 kernel on the widened codes.
            assert_eq!(
                dot_f32_i8(&a, &codes).to_bits(),
                dot(&a, &as_f32).to_bits(),
                "n={n}"
            );
            assert_eq!(
                dot_f32_i8(&a, &codes).to_bits(),
                dot_f32_i8_portable(&a, &codes).to_bits()
            );
        }
    }

    #[test]
    fn dot_i8_is_exact() {
        let a: Vec<i8> = (0..1000).map(|i| ((i * 37) % 255 - 127) as i8).collect();
        let b: Vec<i8> = (0..1000).map(|i| ((i * 91) % 255 - 127) as i8).collect();
        let want: i64 = a
            .iter()
            .zip(&b)
            .map(|(x, y)| i64::from(*x) * i64::from(*y))
            .sum();
        assert_eq!(i64::from(dot_i8(&a, &b)), want);
        assert_eq!(dot_i8(&[-128, 127], &[-128, 127]), 128 * 128 + 127 * 127);
    }
}
