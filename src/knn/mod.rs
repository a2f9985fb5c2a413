//! Exact nearest neighbours in moderate dimension (3 .. 256) by blocked GEMM.
//!
//! `argmin_p |q - p|^2 = argmax_p (2 q.p - |p|^2)`, so one block of queries against all points is
//! a single GEMM followed by a per-query argmax. The score block is laid out as `S^T = P Q_b^T`
//! (`[n_p, b]`, column-major), which makes each query's scores one contiguous column: the argmax
//! then streams through memory and the output of each block is independent of every other block,
//! so the result does not depend on the thread count.
//!
//! The GEMM runs in f32 ([`screen`]): twice the f64 throughput and half the score block, which
//! is sized to stay in cache. A rigorous bound on the f32 rounding error turns each query's f32
//! scores into a short candidate list that is rescored exactly in f64, so the winner is the f64
//! one, not an f32 approximation. Inputs outside the screened range (non-finite, huge) take the
//! f64 GEMM path below. The inner-product search (the feature argmax) first tries an int8 pass
//! on CPUs with AVX-512 VNNI ([`int8`]): per-row quantized dot products, four times the f32
//! rate, with the same kind of rigorous bound and exact rescoring.
//!
//! Memory: `O(b * n_p)` scores per worker (b is ~1024 queries for f64, ~200 for the f32 screen,
//! less for very large `n_p`), never an `n_q x n_p` matrix.

mod graph;
mod int8;
mod screen;
mod spatial;

pub use graph::{
    GraphSearchParams, VertexGraph, nearest_neighbors_on_graph, nearest_neighbors_on_graph_from,
};
pub use spatial::{nearest_neighbors_spatial, nearest_vertices};

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use rayon::prelude::*;

/// Queries per GEMM block when the point set is small enough (see [`block_size`]).
pub const QUERY_BLOCK: usize = 1024;

/// Upper bound on the entries of one score block (32 MiB of f64), so huge point sets shrink
/// the query block instead of the memory blowing up.
const MAX_BLOCK_ENTRIES: usize = 1 << 22;

/// Invalid inputs of the nearest-neighbour search.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KnnError {
    #[error("queries have dimension {queries} but points have dimension {points}")]
    DimensionMismatch { queries: usize, points: usize },
    #[error("no points to search for {n_queries} queries")]
    NoPoints { n_queries: usize },
    #[error("{0} points do not fit 32-bit indices")]
    TooManyPoints(usize),
    #[error("graph has {graph} vertices but there are {points} points")]
    GraphMismatch { graph: usize, points: usize },
    #[error("{starts} start points for {queries} queries")]
    StartCount { starts: usize, queries: usize },
    #[error("start[{position}] = {value} is out of range for {n} points")]
    StartOutOfRange {
        position: usize,
        value: u32,
        n: usize,
    },
}

/// For each query (row of `queries: [n_q, d]`), the index of the closest row of
/// `points: [n_p, d]` in Euclidean distance. Returns `[n_q]`.
///
/// The winner is the point with the smallest squared distance `sum_j (q_j - p_j)^2` evaluated
/// in f64 among the candidates of the f32 screen (which provably contain the exact nearest
/// point); ties (bit-identical distances, e.g. duplicate points) go to the lowest point index.
/// Inputs with non-finite or huge (> 1e15) entries are searched by an f64 GEMM instead, where
/// rows with NaN scores never win (a query whose every score is NaN gets index 0) and points whose
/// distances agree to ~1e-15 relative of `|p|^2` may be ordered either way. `par` parallelizes
/// over query blocks and does not change the result.
pub fn nearest_neighbors(
    queries: MatRef<'_, f64>,
    points: MatRef<'_, f64>,
    par: Par,
) -> Result<Vec<u32>, KnnError> {
    check(queries, points)?;
    if let Some(found) = screen::search(queries, points, screen::Score::Euclidean, par) {
        return Ok(found);
    }
    let bias: Vec<f64> = (0..points.nrows())
        .map(|i| squared_norm(points, i))
        .collect();
    Ok(argmax_scores(queries, points, 2.0, &bias, par))
}

/// [`nearest_neighbors`] plus the squared Euclidean distance to the winner (`[n_q]` each).
///
/// The distance is recomputed exactly as `sum_j (q_j - p_j)^2` for the winning pair, not taken
/// from the GEMM expansion, which loses digits to cancellation when `|q|^2 ~ |p|^2 >> |q - p|^2`.
pub fn nearest_neighbors_with_distance(
    queries: MatRef<'_, f64>,
    points: MatRef<'_, f64>,
    par: Par,
) -> Result<(Vec<u32>, Vec<f64>), KnnError> {
    let idx = nearest_neighbors(queries, points, par)?;
    let dist = idx
        .iter()
        .enumerate()
        .map(|(q, &p)| {
            (0..queries.ncols())
                .map(|j| {
                    let t = queries[(q, j)] - points[(p as usize, j)];
                    t * t
                })
                .sum()
        })
        .collect();
    Ok((idx, dist))
}

/// For each query (row of `queries: [n_q, d]`), the index of the row of `points: [n_p, d]` with
/// the largest inner product (`[n_q]`). With L2-normalized rows this is the argmax of cosine
/// similarity. Ties go to the lowest index, as for [`nearest_neighbors`]. Where the CPU has
/// AVX-512 VNNI the screen runs in int8 (same answers: the winner is always the f64 one).
pub fn max_inner_product(
    queries: MatRef<'_, f64>,
    points: MatRef<'_, f64>,
    par: Par,
) -> Result<Vec<u32>, KnnError> {
    check(queries, points)?;
    if let Some(found) = int8::search(queries, points, par) {
        return Ok(found);
    }
    if let Some(found) = screen::search(queries, points, screen::Score::InnerProduct, par) {
        return Ok(found);
    }
    let bias = vec![0.0; points.nrows()];
    Ok(argmax_scores(queries, points, 1.0, &bias, par))
}

/// `[n_q]` answers of `solve(scratch, query)`, in parallel over queries (chunks of at least 256)
/// when `par` has several threads, with one `init()` scratch per worker. Each answer depends on
/// its query alone, so the result does not depend on the thread count.
fn per_query<S>(
    n_q: usize,
    par: Par,
    init: impl Fn() -> S + Sync + Send,
    solve: impl Fn(&mut S, usize) -> u32 + Sync + Send,
) -> Vec<u32> {
    let mut out = vec![0u32; n_q];
    if par.degree() > 1 {
        out.par_iter_mut()
            .enumerate()
            .with_min_len(256)
            .for_each_init(&init, |scratch, (q, slot)| *slot = solve(scratch, q));
    } else {
        let mut scratch = init();
        for (q, slot) in out.iter_mut().enumerate() {
            *slot = solve(&mut scratch, q);
        }
    }
    out
}

fn check(queries: MatRef<'_, f64>, points: MatRef<'_, f64>) -> Result<(), KnnError> {
    if queries.ncols() != points.ncols() {
        return Err(KnnError::DimensionMismatch {
            queries: queries.ncols(),
            points: points.ncols(),
        });
    }
    if points.nrows() == 0 && queries.nrows() > 0 {
        return Err(KnnError::NoPoints {
            n_queries: queries.nrows(),
        });
    }
    if points.nrows() > u32::MAX as usize {
        return Err(KnnError::TooManyPoints(points.nrows()));
    }
    Ok(())
}

fn squared_norm(m: MatRef<'_, f64>, i: usize) -> f64 {
    (0..m.ncols()).map(|j| m[(i, j)] * m[(i, j)]).sum()
}

/// Queries per block: at most [`QUERY_BLOCK`] and at most `max_entries / n_p`, and, when
/// running in parallel, small enough that every thread gets a block (5000 queries on 2 threads
/// give 6 blocks of 834 rather than 5 of 1024, which would leave one thread idle for a block).
fn block_size(n_q: usize, n_p: usize, threads: usize) -> usize {
    block_size_within(n_q, n_p, threads, MAX_BLOCK_ENTRIES)
}

fn block_size_within(n_q: usize, n_p: usize, threads: usize, max_entries: usize) -> usize {
    let cap = (max_entries / n_p.max(1)).clamp(16, QUERY_BLOCK);
    let mut n_blocks = n_q.div_ceil(cap);
    if threads > 1 {
        n_blocks = n_blocks.max(threads).div_ceil(threads) * threads;
    }
    n_q.div_ceil(n_blocks.max(1)).max(1)
}

/// `out[q] = argmax_p (scale * <queries[q], points[p]> - bias[p])`, blocked over queries, in f64
/// (the path for inputs the f32 screen does not take).
fn argmax_scores(
    queries: MatRef<'_, f64>,
    points: MatRef<'_, f64>,
    scale: f64,
    bias: &[f64],
    par: Par,
) -> Vec<u32> {
    let (n_q, n_p) = (queries.nrows(), points.nrows());
    let mut out = vec![0u32; n_q];
    if n_q == 0 {
        return out;
    }
    let threads = par.degree().max(1);
    let b = block_size(n_q, n_p, threads);
    let d = queries.ncols();
    // GEMM operands in the layout faer packs fastest here: the points as the row-major view of a
    // [d, n_p] column-major copy, each query block as a contiguous [d, b] column-major copy.
    // Both copies are O((n_p + b) d), small next to the O(b n_p) score block.
    let points_t = points.transpose().to_owned();
    let run = |(scores, q_t): &mut (Mat<f64>, Mat<f64>), (bi, chunk): (usize, &mut [u32])| {
        let r0 = bi * b;
        let nb = chunk.len();
        let mut q_t = q_t.as_mut().subcols_mut(0, nb);
        q_t.copy_from(queries.subrows(r0, nb).transpose());
        let mut dst = scores.as_mut().subcols_mut(0, nb);
        // Inner GEMM is sequential: parallelism is over blocks, which scales better for these
        // shapes and keeps each block's result independent of the thread count.
        matmul(
            dst.as_mut(),
            Accum::Replace,
            points_t.transpose(),
            q_t.as_ref(),
            scale,
            Par::Seq,
        );
        for (j, slot) in chunk.iter_mut().enumerate() {
            *slot = argmax_column(scores.col_as_slice(j), bias);
        }
    };
    let alloc = || (Mat::<f64>::zeros(n_p, b), Mat::<f64>::zeros(d, b));
    for_query_blocks(&mut out, b, threads, alloc, run);
    out
}

/// `run(scratch, (block index, answers))` for each block of `b` queries of `out`, in parallel
/// over blocks when `threads > 1`, with one `alloc()` scratch per worker. Each block's answers
/// depend on its queries alone, so the result does not depend on the thread count.
fn for_query_blocks<W>(
    out: &mut [u32],
    b: usize,
    threads: usize,
    alloc: impl Fn() -> W + Sync + Send,
    run: impl Fn(&mut W, (usize, &mut [u32])) + Sync + Send,
) {
    if threads > 1 {
        out.par_chunks_mut(b)
            .enumerate()
            .for_each_init(alloc, |work, item| run(work, item));
    } else {
        let mut work = alloc();
        for item in out.chunks_mut(b).enumerate() {
            run(&mut work, item);
        }
    }
}

/// First index of the maximum of `col[i] - bias[i]`.
///
/// Two passes: a branch-free max over 4 independent lanes (which the compiler vectorizes), then a
/// scan for the first index attaining it. Both passes compute `col[i] - bias[i]` identically, so
/// the equality test is exact and ties resolve to the lowest index.
fn argmax_column(col: &[f64], bias: &[f64]) -> u32 {
    let n = col.len().min(bias.len());
    let (col, bias) = (&col[..n], &bias[..n]);
    let mut lanes = [f64::NEG_INFINITY; 4];
    let mut c4 = col.chunks_exact(4);
    let mut b4 = bias.chunks_exact(4);
    for (c, b) in (&mut c4).zip(&mut b4) {
        for l in 0..4 {
            let v = c[l] - b[l];
            // `>` (not f64::max) so NaN never replaces a number.
            lanes[l] = if v > lanes[l] { v } else { lanes[l] };
        }
    }
    let mut best = lanes
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, |a, v| if v > a { v } else { a });
    for (c, b) in c4.remainder().iter().zip(b4.remainder()) {
        let v = c - b;
        if v > best {
            best = v;
        }
    }
    col.iter()
        .zip(bias)
        .position(|(c, b)| c - b == best)
        .unwrap_or(0) as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn argmax_column_prefers_lowest_index_and_skips_nan() {
        assert_eq!(argmax_column(&[1.0, 3.0, 3.0, 2.0, 3.0], &[0.0; 5]), 1);
        assert_eq!(argmax_column(&[f64::NAN, 1.0, f64::NAN], &[0.0; 3]), 1);
        assert_eq!(argmax_column(&[f64::NAN; 6], &[0.0; 6]), 0);
        assert_eq!(
            argmax_column(
                &[5.0, 1.0, 1.0, 1.0, 1.0, 9.0],
                &[0.0, 0.0, 0.0, 0.0, 0.0, 5.0]
            ),
            0
        );
    }

    #[test]
    fn block_size_covers_threads_and_caps_memory() {
        assert_eq!(block_size(5000, 5000, 2), 834);
        assert_eq!(block_size(5000, 5000, 1), 834);
        assert_eq!(block_size(5000, 2000, 1), 1000);
        assert_eq!(block_size(10, 5000, 4), 3);
        assert!(block_size(100_000, 10_000_000, 1) >= 16);
        assert!(block_size(100_000, 100_000, 1) * 100_000 <= MAX_BLOCK_ENTRIES);
    }
}
