//! The int8 screening pass of the inner-product search (AVX-512 VNNI), with exact rescoring.
//!
//! Every row is quantized on its own scale: `q = q8 / s_q + e_q` with `s_q = 127 / max_j |q_j|`,
//! `q8` integers in `[-127, 127]` and `|e_q,j| <= 1 / (2 s_q)`. With `q~ = q8 / s_q` (and the
//! same for a point `p`), `q.p - q~.p~ = q~.e_p + e_q.p~ + e_q.e_p`, so
//! `|q.p - q~.p~| <= |q~|_1 / (2 s_p) + |p~|_1 / (2 s_q) + d / (4 s_q s_p)`. The integer dot
//! product `q8.p8` is exact (i32, converted to f32 exactly while `|q8.p8| < 2^24`), and its
//! rescaling by `1 / (s_q s_p)` in f32 adds a few roundings. With `tol` the largest such bound of
//! a query over all points, every point whose screened score is within `2 tol` of the best is
//! rescored in f64 (the f32 screen's rule, [`super::screen`]), so the answer is
//! the exact f64 winner, not an int8 approximation.
//!
//! `vpdpbusd` does 64 `u8 x i8` multiply-adds per 512-bit instruction, four times an f32 FMA's
//! 16, which is what this pass is for: the feature argmax of a 5k x 5k pair is `6.4e9`
//! multiply-adds. The query bytes are stored offset by 128 (unsigned); the offset's share,
//! `128 sum_j p8_j`, is subtracted per point.
//!
//! Points are packed in tiles of 16: for each group of 4 dimensions one 64-byte vector holds
//! the 16 points' 4 bytes, so a broadcast of a query's 4 bytes against it gives 16 partial dot
//! products. A 4-query x 64-point micro-kernel keeps 16 accumulators in registers.

use faer::{Mat, MatRef, Par};
use rayon::prelude::*;

// The score-block budget and the per-thread score buffer are the f32 screen's.
use super::screen::{SCORES, SCREEN_BLOCK_ENTRIES, U32};
use super::{QUERY_BLOCK, block_size_within, for_query_blocks};

/// Largest dimension screened: `127 * 127 * d` stays below `2^24`, so the i32 dot products
/// convert to f32 exactly (and far below `i32::MAX` with the query offset).
const MAX_DIM: usize = 1024;

/// Smallest point set worth packing (below it the f32 screen is as fast).
const MIN_POINTS: usize = 256;

/// Points per tile (one 512-bit vector of i32 scores).
const TILE: usize = 16;

/// Query rows per micro-kernel call.
const MR: usize = 4;

/// Tiles per cache block of points: 64 tiles = 1024 points, 256 KiB at d = 256, kept in L2
/// while every query of the block runs against them.
const TILES_PER_BLOCK: usize = 64;

/// Whether this CPU runs the int8 pass.
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// One row quantized: `scale = 127 / max|x|` (1 for a zero row), the L1 and L2 norms of the
/// dequantized row `x8 / scale`.
struct RowScale {
    scale: f64,
    l1: f64,
    l2: f64,
}

fn quantize_row(row: &[f64], out: &mut [u8], offset: i32) -> RowScale {
    let max = row.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let scale = if max > 0.0 { 127.0 / max } else { 1.0 };
    let (mut l1, mut l2) = (0i64, 0i64);
    for (dst, &v) in out.iter_mut().zip(row) {
        // Round half away from zero (`as` truncates; `f64::round` is a libm call on baseline
        // x86-64). |v * scale| <= 127 up to one rounding, so the clamp only guards that.
        let x = v * scale;
        let q = ((x + 0.5f64.copysign(x)) as i32).clamp(-127, 127);
        l1 += i64::from(q.abs());
        l2 += i64::from(q * q);
        *dst = (q + offset) as u8;
    }
    RowScale {
        scale,
        l1: l1 as f64 / scale,
        l2: (l2 as f64).sqrt() / scale,
    }
}

/// One tile's parts while packing: `(tile index, ((bytes, offset shares), inverse scales))`.
type TileSlices<'a> = (usize, ((&'a mut [u8], &'a mut [i32]), &'a mut [f32]));

/// The points, packed for the micro-kernel, with what each query's bound needs.
struct PackedPoints {
    /// Points (the last tile's lanes beyond it are padding).
    n: usize,
    n_tiles: usize,
    /// 4-dimension groups (`d` rounded up to a multiple of 4, over 4).
    groups: usize,
    /// `[n_tiles][groups][16 points][4 bytes]`, i8 values as bytes; padding is 0.
    bytes: Vec<u8>,
    /// `[n_tiles * 16]`: `128 * sum_j p8_j` (the query offset's share); 0 for padding.
    offset_share: Vec<i32>,
    /// `[n_tiles * 16]`: `1 / s_p` in f32; 0 for padding.
    inv_scale: Vec<f32>,
    max_inv_scale: f64,
    max_l1: f64,
    max_l2: f64,
}

impl PackedPoints {
    /// Packs `points_t: [d, n]` (each point a contiguous column), tiles in parallel.
    fn new(points_t: &Mat<f64>, par: Par) -> Self {
        let (d, n) = (points_t.nrows(), points_t.ncols());
        let groups = d.div_ceil(4);
        let n_tiles = n.div_ceil(TILE);
        let tile_bytes = groups * 64;
        let mut bytes = vec![0u8; n_tiles * tile_bytes];
        let mut offset_share = vec![0i32; n_tiles * TILE];
        let mut inv_scale = vec![0f32; n_tiles * TILE];
        // Per tile: (max 1 / s_p, max |p~|_1, max |p~|_2).
        let pack_tile = |(t, ((tile, share), inv)): TileSlices<'_>| {
            let mut row = vec![0u8; d];
            let mut stats = (0.0f64, 0.0f64, 0.0f64);
            for lane in 0..TILE.min(n - t * TILE) {
                let s = quantize_row(points_t.col_as_slice(t * TILE + lane), &mut row, 0);
                let mut sum = 0i32;
                for (j, &b) in row.iter().enumerate() {
                    tile[(j / 4) * 64 + lane * 4 + j % 4] = b;
                    sum += i32::from(b as i8);
                }
                share[lane] = 128 * sum;
                inv[lane] = (1.0 / s.scale) as f32;
                stats = (
                    stats.0.max(1.0 / s.scale),
                    stats.1.max(s.l1),
                    stats.2.max(s.l2),
                );
            }
            stats
        };
        let max3 =
            |a: (f64, f64, f64), b: (f64, f64, f64)| (a.0.max(b.0), a.1.max(b.1), a.2.max(b.2));
        // One task (run on the calling thread) when sequential, else a task per tile.
        let min_tiles = if par.degree() > 1 { 1 } else { n_tiles.max(1) };
        let (max_inv_scale, max_l1, max_l2) = bytes
            .par_chunks_mut(tile_bytes)
            .zip(offset_share.par_chunks_mut(TILE))
            .zip(inv_scale.par_chunks_mut(TILE))
            .enumerate()
            .with_min_len(min_tiles)
            .map(pack_tile)
            .reduce(|| (0.0, 0.0, 0.0), max3);
        Self {
            n,
            n_tiles,
            groups,
            bytes,
            offset_share,
            inv_scale,
            max_inv_scale,
            max_l1,
            max_l2,
        }
    }
}

/// For each query row, the point row with the largest exact f64 inner product (lowest index on
/// ties), or `None` when this pass does not apply (no VNNI, dimension above [`MAX_DIM`], few
/// points, non-finite input): the caller then runs the f32 screen. Shapes are checked by the
/// caller.
pub(super) fn search(
    queries: MatRef<'_, f64>,
    points: MatRef<'_, f64>,
    par: Par,
) -> Option<Vec<u32>> {
    let (n_q, n_p, d) = (queries.nrows(), points.nrows(), queries.ncols());
    if !available() || d == 0 || d > MAX_DIM || n_p < MIN_POINTS || n_q == 0 {
        return None;
    }
    let finite =
        |m: MatRef<'_, f64>| (0..m.ncols()).all(|j| (0..m.nrows()).all(|i| m[(i, j)].is_finite()));
    if !finite(queries) || !finite(points) {
        return None;
    }
    // [d, n]: each row one contiguous f64 column, for the packing and the rescoring.
    let (queries_t, points_t) = (
        queries.transpose().to_owned(),
        points.transpose().to_owned(),
    );
    let packed = PackedPoints::new(&points_t, par);
    let stride = packed.n_tiles * TILE;
    let threads = par.degree().max(1);
    let b = block_size_within(n_q, n_p, threads, SCREEN_BLOCK_ENTRIES).min(QUERY_BLOCK);
    let d4 = packed.groups * 4;
    let run = |work: &mut Work, (bi, chunk): (usize, &mut [u32])| {
        let (r0, nb) = (bi * b, chunk.len());
        let nb_pad = nb.div_ceil(MR) * MR;
        work.q8.clear();
        work.q8.resize(nb_pad * d4, 128);
        work.scales.clear();
        for j in 0..nb {
            let row = &mut work.q8[j * d4..j * d4 + d];
            work.scales
                .push(quantize_row(queries_t.col_as_slice(r0 + j), row, 128));
        }
        let inv_sq: Vec<f32> = (0..nb_pad)
            .map(|j| work.scales.get(j).map_or(0.0, |s| (1.0 / s.scale) as f32))
            .collect();
        SCORES.with_borrow_mut(|scores| {
            if scores.len() < nb_pad * stride {
                scores.resize(nb_pad * stride, 0.0);
            }
            let scores = &mut scores[..nb_pad * stride];
            work.row_max.clear();
            work.row_max.resize(nb_pad * TILE, f32::NEG_INFINITY);
            score_block(
                &work.q8,
                d4,
                &packed,
                &inv_sq,
                scores,
                stride,
                &mut work.row_max,
            );
            for (j, slot) in chunk.iter_mut().enumerate() {
                let s = &work.scales[j];
                let (isq, isp) = (1.0 / s.scale, packed.max_inv_scale);
                // The module doc's bound, 0.1 % and the f32 rescaling's roundings on top.
                let tol = 1.001
                    * (0.5 * s.l1 * isp + 0.5 * packed.max_l1 * isq + 0.25 * d as f64 * isq * isp)
                    + 6.0 * U32 * s.l2 * packed.max_l2;
                let best = work.row_max[j * TILE..(j + 1) * TILE]
                    .iter()
                    .fold(f32::NEG_INFINITY, |a, &v| a.max(v));
                // Every point within 2 tol of the screened best, found with an f32 threshold
                // one part in 10^6 lower than the f64 one (so rounding it never drops one).
                let threshold = f64::from(best) - 2.0 * tol;
                let threshold32 = (threshold - 1e-6 * threshold.abs()) as f32;
                work.candidates.clear();
                points_at_least(
                    &scores[j * stride..j * stride + n_p],
                    threshold32,
                    &mut work.candidates,
                );
                let q = queries_t.col_as_slice(r0 + j);
                let mut winner = (f64::NEG_INFINITY, 0u32);
                for &i in &work.candidates {
                    let exact: f64 = q
                        .iter()
                        .zip(points_t.col_as_slice(i as usize))
                        .map(|(a, b)| a * b)
                        .sum();
                    if exact > winner.0 {
                        winner = (exact, i);
                    }
                }
                *slot = winner.1;
            }
        });
    };
    let alloc = || Work {
        q8: Vec::new(),
        scales: Vec::new(),
        row_max: Vec::new(),
        candidates: Vec::new(),
    };
    let mut out = vec![0u32; n_q];
    for_query_blocks(&mut out, b, threads, alloc, run);
    Some(out)
}

/// Per-worker buffers.
struct Work {
    /// `[queries rounded up to MR, d4]` offset query bytes (padding rows are all 128 = 0).
    q8: Vec<u8>,
    scales: Vec<RowScale>,
    /// `[queries rounded up to MR, 16]`: each query's running maximum score, per lane.
    row_max: Vec<f32>,
    /// The current query's candidate points, ascending.
    candidates: Vec<u32>,
}

/// `scores[r][i] = (q8_r . p8_i) / (s_r s_i)` for every query row `r` of `q8` (`[rows, d4]`,
/// rows a multiple of [`MR`]) and point `i` (row stride `stride`).
fn score_block(
    q8: &[u8],
    d4: usize,
    packed: &PackedPoints,
    inv_sq: &[f32],
    scores: &mut [f32],
    stride: usize,
    row_max: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: `search` runs only where `available()` (AVX-512 F, BW and VNNI); the kernel
        // asserts the slice sizes it relies on.
        unsafe { x86::score_block(q8, d4, packed, inv_sq, scores, stride, row_max) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (q8, d4, packed, inv_sq, scores, stride, row_max);
        unreachable!("the int8 pass is only offered where available() holds");
    }
}

/// Appends to `out` (ascending) every `i` with `scores[i] >= threshold`.
fn points_at_least(scores: &[f32], threshold: f32, out: &mut Vec<u32>) {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: as for `score_block`.
        unsafe { x86::points_at_least(scores, threshold, out) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (scores, threshold, out);
        unreachable!("the int8 pass is only offered where available() holds");
    }
}

#[cfg(target_arch = "x86_64")]
mod x86;

#[cfg(test)]
mod tests {
    use super::*;

    /// Whether the int8 pass can run here; if not, records a skip as the data-backed tests do
    /// (a `SKIP` line, and a line in `$PDCMATCH_SKIP_LOG`, which `scripts/test.sh` lists).
    fn vnni(test: &str) -> bool {
        if available() {
            return true;
        }
        let line = format!("knn::int8::{test}: this CPU has no AVX-512 VNNI\n");
        eprint!("SKIP {line}");
        if let Some(path) = std::env::var_os("PDCMATCH_SKIP_LOG") {
            use std::io::Write;
            let written = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .and_then(|mut f| f.write_all(line.as_bytes()));
            if let Err(e) = written {
                eprintln!("could not record the skip in {}: {e}", path.display());
            }
        }
        false
    }

    /// Exact f64 argmax, lowest index on ties.
    fn brute(q: MatRef<'_, f64>, p: MatRef<'_, f64>) -> Vec<u32> {
        (0..q.nrows())
            .map(|i| {
                let mut best = (f64::NEG_INFINITY, 0u32);
                for j in 0..p.nrows() {
                    let s: f64 = (0..q.ncols()).map(|c| q[(i, c)] * p[(j, c)]).sum();
                    if s > best.0 {
                        best = (s, j as u32);
                    }
                }
                best.1
            })
            .collect()
    }

    fn unit_rows(n: usize, d: usize, seed: u64) -> Mat<f64> {
        let mut s = seed;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        let m = Mat::from_fn(n, d, |_, _| next());
        let norms: Vec<f64> = (0..n)
            .map(|i| (0..d).map(|j| m[(i, j)] * m[(i, j)]).sum::<f64>().sqrt())
            .collect();
        Mat::from_fn(n, d, |i, j| m[(i, j)] / norms[i])
    }

    #[test]
    fn matches_the_exact_argmax_on_odd_sizes() {
        if !vnni("matches_the_exact_argmax_on_odd_sizes") {
            return;
        }
        // d not a multiple of 4, points not a multiple of 16 or 64, queries not of 4.
        for (n_q, n_p, d, seed) in [(37, 301, 13, 1), (130, 1001, 256, 2), (5, 257, 3, 3)] {
            let q = unit_rows(n_q, d, seed);
            let p = unit_rows(n_p, d, seed + 100);
            let want = brute(q.as_ref(), p.as_ref());
            for par in [Par::Seq, Par::rayon(2)] {
                assert_eq!(
                    search(q.as_ref(), p.as_ref(), par),
                    Some(want.clone()),
                    "{n_q} {n_p} {d}"
                );
            }
        }
    }

    #[test]
    fn near_ties_are_settled_in_f64() {
        if !vnni("near_ties_are_settled_in_f64") {
            return;
        }
        // Points 0..300 random; point 300 and 301 are copies of query 0 that differ by 1e-12
        // (identical in int8): the f64 rescoring must pick the closer one, 301; an exact
        // duplicate (302 = 301) loses the tie to the lower index.
        let q = unit_rows(3, 64, 7);
        let mut p = unit_rows(303, 64, 8);
        for j in 0..64 {
            p[(300, j)] = q[(0, j)] * (1.0 - 1e-12);
            p[(301, j)] = q[(0, j)];
            p[(302, j)] = q[(0, j)];
        }
        let got = search(q.as_ref(), p.as_ref(), Par::Seq).expect("available");
        assert_eq!(got[0], 301);
        assert_eq!(got, brute(q.as_ref(), p.as_ref()));
    }

    #[test]
    fn unscaled_and_zero_rows() {
        if !vnni("unscaled_and_zero_rows") {
            return;
        }
        // Rows of very different norms (the bound is per row), and an all-zero query whose
        // scores all tie at 0 (index 0 wins).
        let mut q = unit_rows(9, 32, 11);
        let p0 = unit_rows(400, 32, 12);
        let p = Mat::from_fn(400, 32, |i, j| p0[(i, j)] * (1.0 + (i % 7) as f64 * 1e3));
        for j in 0..32 {
            q[(4, j)] *= 1e-9;
            q[(8, j)] = 0.0;
        }
        let got = search(q.as_ref(), p.as_ref(), Par::Seq).expect("available");
        assert_eq!(got, brute(q.as_ref(), p.as_ref()));
        assert_eq!(got[8], 0);
    }

    #[test]
    fn negative_scores_are_not_beaten_by_padding() {
        if !vnni("negative_scores_are_not_beaten_by_padding") {
            return;
        }
        // Every point points away from the query, so every score is negative; the last tile
        // (300 = 18 * 16 + 12) has four padding lanes, which score 0 and must not count.
        let q = unit_rows(2, 16, 21);
        let noise = unit_rows(300, 16, 22);
        let p = Mat::from_fn(300, 16, |i, j| -q[(0, j)] + 0.1 * noise[(i, j)]);
        let got = search(q.as_ref(), p.as_ref(), Par::Seq).expect("available");
        assert_eq!(got, brute(q.as_ref(), p.as_ref()));
    }

    #[test]
    fn declines_what_it_cannot_screen() {
        let small = unit_rows(4, 8, 1);
        assert!(
            search(small.as_ref(), small.as_ref(), Par::Seq).is_none(),
            "too few points"
        );
        let mut p = unit_rows(300, 8, 2);
        p[(5, 5)] = f64::NAN;
        assert!(
            search(small.as_ref(), p.as_ref(), Par::Seq).is_none(),
            "non-finite"
        );
        let wide = unit_rows(300, MAX_DIM + 1, 3);
        assert!(
            search(wide.as_ref(), wide.as_ref(), Par::Seq).is_none(),
            "too wide"
        );
    }
}
