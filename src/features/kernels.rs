//! Slice-level kernels behind the fused DiffusionNet ops ([`super::block_op`],
//! [`super::linear_op`], and the training loss's `train::softmap_op`): faer GEMMs on row-major buffers, row-parallel elementwise passes and
//! the counter-based dropout hash.
//!
//! Why not candle's own ops: candle's CPU matmul goes through the `gemm` crate's AVX2 kernels
//! (about 100 GFLOP/s on two cores of the first sessions' machine) while faer's x86 kernels
//! picked AVX-512 there (150-280; they fall back to AVX2 on CPUs without it, such as the
//! AMD EPYC of later sessions), and
//! every candle elementwise op is a separate allocating pass (plus, in backward, a
//! `zeros_like` + `add` per gradient). The fused ops do one pass per stage instead.

use candle_core::{CpuStorage, Layout, WithDType};
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use super::sparse_op::SparseCsr;

/// f32 (the network) and f64 (finite-difference checks).
pub(crate) trait Real: WithDType + faer::traits::ComplexField {
    fn exp(self) -> Self;
    fn tanh(self) -> Self;
    /// `out += G x` with `G`'s values at this precision.
    fn sparse_mul_acc(g: &SparseCsr, x: &[Self], c: usize, out: &mut [Self]);
}

impl Real for f32 {
    fn exp(self) -> Self {
        exp_f32(self)
    }
    /// `sign(x) (1 - e) / (1 + e)` with `e = exp(-2 min(|x|, 9))`, within a few ulp of `tanh`
    /// (`tanh(9)` already rounds to 1 in f32, and the clamp keeps `e` far from subnormals).
    fn tanh(self) -> Self {
        let e = exp_f32(-2.0 * self.abs().min(9.0));
        ((1.0 - e) / (1.0 + e)).copysign(self)
    }
    fn sparse_mul_acc(g: &SparseCsr, x: &[Self], c: usize, out: &mut [Self]) {
        g.mul_acc_f32(x, c, out);
    }
}

/// `exp(x)` for f32 in plain arithmetic (Cephes `expf`: Cody-Waite reduction by ln 2 and a
/// degree-6 polynomial, ~2 ulp), clamped to the normal range (`exp(-87) ~ 1.6e-38`).
///
/// Why not `f32::exp`: libm's `expf` is VEX-encoded while this crate builds for baseline
/// x86-64 (SSE), and faer's AVX-512 GEMMs leave the upper vector state dirty; on that CPU
/// every SSE <-> VEX switch then costs a state transition, measured at ~130 ns per call
/// (82 ms for one block's tanh at n = 5000, more than all its GEMMs). Inline arithmetic has
/// no call, stays SSE, and also vectorizes.
pub(crate) fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // 1.5 * 2^23: adding and subtracting it rounds to the nearest integer (no `roundf` call).
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    y * f32::from_bits(((n as i32 + 127) << 23) as u32)
}

impl Real for f64 {
    fn exp(self) -> Self {
        f64::exp(self)
    }
    fn tanh(self) -> Self {
        f64::tanh(self)
    }
    fn sparse_mul_acc(g: &SparseCsr, x: &[Self], c: usize, out: &mut [Self]) {
        g.mul_acc_f64(x, c, out);
    }
}

/// Rows per rayon task in the elementwise passes: large enough that the hand-off is noise,
/// small enough that two threads stay balanced on n ~ 5000.
const ROWS_PER_TASK: usize = 64;

/// Parallelism for faer GEMMs: the current rayon pool.
pub(crate) fn par() -> Par {
    if rayon::current_num_threads() > 1 {
        Par::rayon(0)
    } else {
        Par::Seq
    }
}

/// Row-major `[r, c]` view.
pub(crate) fn rm<T>(s: &[T], r: usize, c: usize) -> MatRef<'_, T> {
    MatRef::from_row_major_slice(s, r, c)
}

pub(crate) fn rm_mut<T>(s: &mut [T], r: usize, c: usize) -> MatMut<'_, T> {
    MatMut::from_row_major_slice_mut(s, r, c)
}

/// `dst (=|+=) a b`.
pub(crate) fn gemm<T: Real>(dst: MatMut<'_, T>, add: bool, a: MatRef<'_, T>, b: MatRef<'_, T>) {
    let beta = if add { Accum::Add } else { Accum::Replace };
    faer::linalg::matmul::matmul(dst, beta, a, b, T::one(), par());
}

/// A fresh `[rows, cols]` buffer `= a b`.
pub(crate) fn gemm_new<T: Real>(a: MatRef<'_, T>, b: MatRef<'_, T>) -> Vec<T> {
    let (r, c) = (a.nrows(), b.ncols());
    let mut out = vec![T::zero(); r * c];
    gemm(rm_mut(&mut out, r, c), false, a, b);
    out
}

/// Runs `f(first_row, rows_chunk_of_out)` over `out` (`c` columns) in parallel row blocks.
pub(crate) fn par_rows<T: Send>(out: &mut [T], c: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    if c == 0 {
        return;
    }
    out.par_chunks_mut(ROWS_PER_TASK * c)
        .enumerate()
        .for_each(|(i, chunk)| f(i * ROWS_PER_TASK, chunk));
}

/// Column sums of a row-major `[r, c]` buffer (bias gradients), in f64 per column block so
/// the order is fixed.
pub(crate) fn col_sums<T: Real>(x: &[T], c: usize) -> Vec<T> {
    if c == 0 {
        return Vec::new();
    }
    let partial: Vec<Vec<T>> = x
        .par_chunks(ROWS_PER_TASK * c)
        .map(|chunk| {
            let mut s = vec![T::zero(); c];
            for row in chunk.chunks(c) {
                s.iter_mut().zip(row).for_each(|(a, &b)| *a += b);
            }
            s
        })
        .collect();
    let mut s = vec![T::zero(); c];
    for p in partial {
        s.iter_mut().zip(p).for_each(|(a, b)| *a += b);
    }
    s
}

/// The contiguous slice of a CPU storage, or an error naming `what`.
pub(crate) fn slice<'a, T: Real>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
) -> candle_core::Result<&'a [T]> {
    let data = T::cpu_storage_as_slice(s)?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what}: expected a contiguous tensor"),
    }
}

/// Dropout with a counter-based hash: element `(row, col)` of layer `key` is kept iff
/// `hash(key, row, col) >= p 2^32`, so masks depend only on the seed, never on thread count
/// or chunking, and cost a few integer ops inside the pass that applies them.
#[derive(Debug, Clone, Copy)]
pub(crate) struct DropoutMask {
    key: u64,
    threshold: u64,
    /// `1 / (1 - p)`.
    pub scale: f64,
}

pub(crate) fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn fmix32(mut h: u32) -> u32 {
    h ^= h >> 16;
    h = h.wrapping_mul(0x85EB_CA6B);
    h ^= h >> 13;
    h = h.wrapping_mul(0xC2B2_AE35);
    h ^ (h >> 16)
}

impl DropoutMask {
    /// `p` in `[0, 1)`; `key` distinguishes layers and calls.
    pub fn new(key: u64, p: f64) -> Self {
        Self {
            key,
            threshold: (p.clamp(0.0, 1.0) * 4_294_967_296.0) as u64,
            scale: 1.0 / (1.0 - p),
        }
    }

    /// Per-row key, hashed once per row so the per-element work is two 32-bit mixes.
    pub fn row_key(&self, row: usize) -> u64 {
        splitmix64(self.key ^ splitmix64(row as u64))
    }

    pub fn keep(&self, row_key: u64, col: usize) -> bool {
        let h = fmix32(fmix32(col as u32 ^ row_key as u32) ^ (row_key >> 32) as u32);
        u64::from(h) >= self.threshold
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_and_tanh_f32_are_accurate() {
        let mut worst_exp = 0f64;
        let mut worst_tanh = 0f64;
        for i in 0..=200_000 {
            let x = -87.0 + 175.0 * i as f64 / 200_000.0;
            let e = exp_f32(x as f32) as f64;
            let want = (x as f32 as f64).exp();
            worst_exp = worst_exp.max((e - want).abs() / want);
            let t = -12.0 + 24.0 * i as f64 / 200_000.0;
            let got = Real::tanh(t as f32) as f64;
            worst_tanh = worst_tanh.max((got - (t as f32 as f64).tanh()).abs());
        }
        assert!(worst_exp < 4e-7, "exp rel err {worst_exp:e}");
        assert!(worst_tanh < 2.5e-7, "tanh abs err {worst_tanh:e}");
    }

    #[test]
    fn dropout_mask_keeps_about_one_minus_p() {
        let m = DropoutMask::new(splitmix64(7), 0.5);
        let kept: usize = (0..200)
            .map(|r| {
                let k = m.row_key(r);
                (0..128).filter(|&c| m.keep(k, c)).count()
            })
            .sum();
        let frac = kept as f64 / (200.0 * 128.0);
        assert!((frac - 0.5).abs() < 0.01, "kept fraction {frac}");
    }
}
