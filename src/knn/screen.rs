//! The f32 screening pass of the nearest-neighbour searches, with exact f64 rescoring.
//!
//! For a query `q` and point `p` the exact score is `s = c q.p - b` (`c = 2`, `b = |p|^2` for
//! Euclidean distance; `c = 1`, `b = 0` for inner products). With `q`, `p`, `b` rounded to f32,
//! an f32 GEMM (any summation order, FMA or not) and one f32 subtraction, the computed score `v`
//! satisfies `|v - s| <= (d + 3) u c |q| |p| + 2 u |b| + O(u^2)` (u = 2^-24; the dot product's
//! `gamma_d` bound plus the three roundings of the inputs and the subtraction; Cauchy-Schwarz
//! replaces `sum |q_j p_j|` by `|q| |p|`). With `tol` an upper bound of that over all points,
//! the exact winner's `v` is at least `max v - 2 tol`, so every point above that threshold is
//! rescored in f64 and the best f64 score wins. Typical candidate lists hold one to three
//! points.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par};

use super::{QUERY_BLOCK, block_size_within, for_query_blocks};

/// Score-block budget of the f32 pass: 4 MiB of f32 (~200 queries against 5k points), read back
/// from L3 by the argmax. Smaller blocks fit L2 but repack the points for every block, which
/// cost more than the cache misses (measured at 1/4, 1, 4 and 16 MiB on `bench pair`).
pub(super) const SCREEN_BLOCK_ENTRIES: usize = 1 << 20;

/// f32 unit roundoff, `2^-24`.
pub(super) const U32: f64 = 5.960_464_477_539_063e-8;

/// Largest input magnitude screened: products, squared norms and their sums stay far inside
/// the f32 range for any dimension below [`SCREEN_MAX_DIM`].
const SCREEN_MAX_ABS: f64 = 1e15;
const SCREEN_MAX_DIM: usize = 1 << 20;

/// Elements per chunk of the per-query scan: the chunk maxima let the candidate pass skip
/// chunks that cannot contain a candidate.
const CHUNK: usize = 64;

/// Which exact score the search maximizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Score {
    /// `-|q - p|^2`.
    Euclidean,
    /// `q . p`.
    InnerProduct,
}

impl Score {
    fn scale(self) -> f64 {
        match self {
            Score::Euclidean => 2.0,
            Score::InnerProduct => 1.0,
        }
    }

    /// The exact f64 score of query `q` against point column `p` (same length).
    fn exact(self, q: &[f64], p: &[f64]) -> f64 {
        match self {
            Score::Euclidean => -q
                .iter()
                .zip(p)
                .map(|(a, b)| {
                    let t = a - b;
                    t * t
                })
                .sum::<f64>(),
            Score::InnerProduct => q.iter().zip(p).map(|(a, b)| a * b).sum(),
        }
    }
}

/// Whether every entry is finite and at most [`SCREEN_MAX_ABS`] in magnitude.
fn screenable(m: MatRef<'_, f64>) -> bool {
    (0..m.ncols()).all(|j| {
        (0..m.nrows()).all(|i| {
            let v = m[(i, j)];
            v.is_finite() && v.abs() <= SCREEN_MAX_ABS
        })
    })
}

/// For each query row, the point row with the best exact `score`, or `None` when the inputs
/// are outside the screened range (the caller then runs the f64 search). Shapes are checked by
/// the caller; `points` is non-empty when `queries` is.
pub(super) fn search(
    queries: MatRef<'_, f64>,
    points: MatRef<'_, f64>,
    score: Score,
    par: Par,
) -> Option<Vec<u32>> {
    let (n_q, n_p, d) = (queries.nrows(), points.nrows(), queries.ncols());
    if n_q == 0 {
        return Some(Vec::new());
    }
    if d > SCREEN_MAX_DIM || !screenable(queries) || !screenable(points) {
        return None;
    }
    let scale = score.scale();
    // [d, n_p] column-major copies: each point one contiguous column, in f64 for the rescoring
    // and in f32 for the GEMM. O(n_p d), small next to the score blocks' traffic.
    let points_t = points.transpose().to_owned();
    let points_t32 = Mat::<f32>::from_fn(d, n_p, |j, i| points_t[(j, i)] as f32);
    let norms: Vec<f64> = (0..n_p).map(|i| norm(points_t.col_as_slice(i))).collect();
    let p_max = norms.iter().copied().fold(0.0, f64::max);
    let bias: Vec<f64> = match score {
        Score::Euclidean => norms.iter().map(|n| n * n).collect(),
        Score::InnerProduct => vec![0.0; n_p],
    };
    let bias32: Vec<f32> = bias.iter().map(|&b| b as f32).collect();
    let b_max = bias.iter().copied().fold(0.0, f64::max);
    // The bound of the module doc with 5 % and a few ulps of slack for the O(u^2) terms, plus
    // an absolute term for f32 underflow of tiny entries (at most ~1e-45 each, times 1e15).
    let rel = 1.05 * (d as f64 + 4.0) * U32 * scale;
    let abs = 1.05 * 3.0 * U32 * b_max + (d as f64 + 4.0) * 1e-28;

    let threads = par.degree().max(1);
    let b = block_size_within(n_q, n_p, threads, SCREEN_BLOCK_ENTRIES).min(QUERY_BLOCK);
    let mut out = vec![0u32; n_q];
    let run = |work: &mut Work, (bi, chunk): (usize, &mut [u32])| {
        let r0 = bi * b;
        let nb = chunk.len();
        let mut q_t = work.q_t.as_mut().subcols_mut(0, nb);
        q_t.copy_from(queries.subrows(r0, nb).transpose());
        for j in 0..nb {
            for (dst, &src) in work
                .q_t32
                .col_as_slice_mut(j)
                .iter_mut()
                .zip(work.q_t.col_as_slice(j))
            {
                *dst = src as f32;
            }
        }
        SCORES.with_borrow_mut(|scores| {
            if scores.len() < n_p * nb {
                scores.resize(n_p * nb, 0.0);
            }
            let scores = &mut scores[..n_p * nb];
            // Parallelism is over query blocks; each GEMM is sequential.
            matmul(
                MatMut::from_column_major_slice_mut(scores, n_p, nb),
                Accum::Replace,
                points_t32.transpose(),
                work.q_t32.as_ref().subcols(0, nb),
                scale as f32,
                Par::Seq,
            );
            for ((j, slot), col) in chunk.iter_mut().enumerate().zip(scores.chunks_exact(n_p)) {
                let q = work.q_t.col_as_slice(j);
                let tol = rel * norm(q) * p_max + abs;
                *slot = best_candidate(col, &bias32, tol, &mut work.chunk_max, |i| {
                    score.exact(q, points_t.col_as_slice(i))
                });
            }
        });
    };
    let alloc = || Work {
        q_t: Mat::zeros(d, b),
        q_t32: Mat::zeros(d, b),
        chunk_max: Vec::with_capacity(n_p.div_ceil(CHUNK)),
    };
    for_query_blocks(&mut out, b, threads, alloc, run);
    Some(out)
}

thread_local! {
    /// Each thread's score block, kept between searches: ZoomOut runs dozens of searches per
    /// pair, and zeroing a fresh multi-megabyte block for each cost ~6 % of a 1000-point search.
    /// At most [`SCREEN_BLOCK_ENTRIES`] (or 16 queries' worth for huge point sets) f32 per thread;
    /// the int8 screen's blocks (`[queries, n_tiles * 16]`) use the same buffer.
    pub(super) static SCORES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Per-worker buffers.
struct Work {
    q_t: Mat<f64>,
    q_t32: Mat<f32>,
    chunk_max: Vec<f32>,
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// The index with the best `exact` score among those whose screened score
/// `col[i] - bias[i]` is within `2 tol` of the screened maximum (lowest index on ties).
fn best_candidate(
    col: &[f32],
    bias: &[f32],
    tol: f64,
    chunk_max: &mut Vec<f32>,
    exact: impl Fn(usize) -> f64,
) -> u32 {
    let n = col.len().min(bias.len());
    let (col, bias) = (&col[..n], &bias[..n]);
    chunk_max.clear();
    for (c, b) in col.chunks(CHUNK).zip(bias.chunks(CHUNK)) {
        chunk_max.push(max_diff(c, b));
    }
    let best = chunk_max
        .iter()
        .copied()
        .fold(f32::NEG_INFINITY, |a, v| if v > a { v } else { a });
    let threshold = f64::from(best) - 2.0 * tol;
    let mut winner = (f64::NEG_INFINITY, 0usize);
    for (ci, &m) in chunk_max.iter().enumerate() {
        if f64::from(m) < threshold {
            continue;
        }
        let start = ci * CHUNK;
        let end = (start + CHUNK).min(n);
        for i in start..end {
            if f64::from(col[i] - bias[i]) >= threshold {
                let s = exact(i);
                if s > winner.0 {
                    winner = (s, i);
                }
            }
        }
    }
    winner.1 as u32
}

/// `max_i (c[i] - b[i])` over one chunk, in 16 independent lanes the compiler vectorizes.
fn max_diff(c: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 16];
    let mut c16 = c.chunks_exact(16);
    let mut b16 = b.chunks_exact(16);
    for (cc, bb) in (&mut c16).zip(&mut b16) {
        for l in 0..16 {
            let v = cc[l] - bb[l];
            // A compare-select (not f32::max, whose NaN rule blocks vectorization); the
            // screened inputs are finite.
            lanes[l] = if v > lanes[l] { v } else { lanes[l] };
        }
    }
    let mut best = lanes
        .iter()
        .copied()
        .fold(f32::NEG_INFINITY, |a, v| if v > a { v } else { a });
    for (cc, bb) in c16.remainder().iter().zip(b16.remainder()) {
        let v = cc - bb;
        best = if v > best { v } else { best };
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candidates_are_rescored_exactly() {
        // Screened scores say index 1 by a hair; within tolerance, so index 0 (better exact
        // score) must win. A far-away index 2 is never rescored.
        let col = [1.0f32, 1.000_001, -5.0];
        let bias = [0.0f32; 3];
        let rescored = std::cell::RefCell::new(Vec::new());
        let got = best_candidate(&col, &bias, 1e-5, &mut Vec::new(), |i| {
            rescored.borrow_mut().push(i);
            [2.0, 1.0, 9.0][i]
        });
        assert_eq!(got, 0);
        assert_eq!(*rescored.borrow(), vec![0, 1]);
    }

    #[test]
    fn ties_in_the_exact_score_go_to_the_lowest_index() {
        let col = vec![0.5f32; 200];
        let got = best_candidate(&col, &[0.0; 200], 0.0, &mut Vec::new(), |i| {
            if i >= 70 { 1.0 } else { 0.0 }
        });
        assert_eq!(got, 70);
    }

    #[test]
    fn out_of_range_inputs_are_not_screened() {
        let ok = Mat::from_fn(3, 2, |i, j| (i + j) as f64);
        let mut huge = ok.clone();
        huge[(1, 1)] = 1e20;
        let mut nan = ok.clone();
        nan[(0, 0)] = f64::NAN;
        assert!(search(ok.as_ref(), ok.as_ref(), Score::Euclidean, Par::Seq).is_some());
        assert!(search(huge.as_ref(), ok.as_ref(), Score::Euclidean, Par::Seq).is_none());
        assert!(search(ok.as_ref(), nan.as_ref(), Score::InnerProduct, Par::Seq).is_none());
    }
}
