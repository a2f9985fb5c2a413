//! Tall-skinny dense kernels with fixed row chunking: deterministic for any thread count, and
//! faster than a general GEMM for the `[n, j]^T x [n, b]` shapes of Krylov methods (faer's
//! parallel GEMM was measured 5-8x slower than its sequential one on these shapes here).

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Rows per chunk: a chunk of a 400-column basis is ~6 MB, and `b` columns of `w` stay in cache.
const CHUNK_ROWS: usize = 2048;

fn chunks(n: usize) -> Vec<(usize, usize)> {
    (0..n.div_ceil(CHUNK_ROWS))
        .map(|c| (c * CHUNK_ROWS, CHUNK_ROWS.min(n - c * CHUNK_ROWS)))
        .collect()
}

/// A row index of [`gather_rows`] (`u32` point maps and `usize` sample lists).
pub trait RowIndex: Copy {
    fn row(self) -> usize;
}

impl RowIndex for u32 {
    fn row(self) -> usize {
        self as usize
    }
}

impl RowIndex for usize {
    fn row(self) -> usize {
        self
    }
}

/// The rows `idx` of the leading `cols` columns of `m`: `[idx.len(), cols]`, row `i` is
/// `m[idx[i], ..cols]`. Column by column over contiguous columns, which is several times
/// faster than an element-wise `Mat::from_fn` (a bounds-checked strided read per entry).
/// Panics if an index is out of range (callers validate maps first) or `cols > m.ncols()`.
pub fn gather_rows<I: RowIndex>(m: MatRef<'_, f64>, idx: &[I], cols: usize) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(idx.len(), cols);
    for j in 0..cols {
        let dst = out.col_as_slice_mut(j);
        match m.col(j).try_as_col_major() {
            Some(src) => {
                let src = src.as_slice();
                for (o, &i) in dst.iter_mut().zip(idx) {
                    *o = src[i.row()];
                }
            }
            None => {
                for (o, &i) in dst.iter_mut().zip(idx) {
                    *o = m[(i.row(), j)];
                }
            }
        }
    }
    out
}

/// `a^T b` for tall `a: [n, p]`, `b: [n, q]` -> `[p, q]`, summing fixed row chunks in order.
pub fn at_b(a: MatRef<'_, f64>, b: MatRef<'_, f64>, parallel: bool) -> Mat<f64> {
    let (p, q) = (a.ncols(), b.ncols());
    let partial = |&(r0, rows): &(usize, usize)| {
        // (b^T a)^T: the `b^T a` layout runs 2-3x faster in faer for thin b.
        let mut t = Mat::<f64>::zeros(q, p);
        matmul(
            t.as_mut(),
            Accum::Replace,
            b.subrows(r0, rows).transpose(),
            a.subrows(r0, rows),
            1.0,
            Par::Seq,
        );
        t
    };
    let ranges = chunks(a.nrows());
    let partials: Vec<Mat<f64>> = if parallel && ranges.len() > 1 {
        ranges.par_iter().map(partial).collect()
    } else {
        ranges.iter().map(partial).collect()
    };
    let mut out = Mat::<f64>::zeros(p, q);
    for t in &partials {
        for c in 0..q {
            for r in 0..p {
                out[(r, c)] += t[(c, r)];
            }
        }
    }
    out
}

/// `c += alpha * a b` for tall `a: [n, p]`, small `b: [p, q]`, `c: [n, q]`, by row chunks.
pub fn add_ab(
    c: MatMut<'_, f64>,
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    alpha: f64,
    parallel: bool,
) {
    let n = a.nrows();
    if !parallel || n <= CHUNK_ROWS {
        matmul(c, Accum::Add, a, b, alpha, Par::Seq);
        return;
    }
    let mut pieces: Vec<(usize, MatMut<'_, f64>)> = Vec::new();
    let mut rest = c;
    let mut r0 = 0;
    while r0 < n {
        let rows = CHUNK_ROWS.min(n - r0);
        let (head, tail) = rest.split_at_row_mut(rows);
        pieces.push((r0, head));
        rest = tail;
        r0 += rows;
    }
    pieces.into_par_iter().for_each(|(r0, piece)| {
        let rows = piece.nrows();
        matmul(piece, Accum::Add, a.subrows(r0, rows), b, alpha, Par::Seq);
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gather_rows_matches_indexing_for_contiguous_and_strided_columns() {
        let m = Mat::<f64>::from_fn(7, 4, |i, j| (10 * i + j) as f64);
        let idx: Vec<u32> = vec![6, 0, 3, 3];
        for view in [m.as_ref(), m.transpose().to_owned().transpose()] {
            let got = gather_rows(view, &idx, 3);
            assert_eq!(got.shape(), (4, 3));
            for (r, &i) in idx.iter().enumerate() {
                for j in 0..3 {
                    assert_eq!(got[(r, j)], m[(i as usize, j)]);
                }
            }
        }
        assert_eq!(gather_rows(m.as_ref(), &[2usize], 4)[(0, 3)], 23.0);
        assert_eq!(
            gather_rows(m.as_ref(), &Vec::<usize>::new(), 2).shape(),
            (0, 2)
        );
    }

    #[test]
    fn chunked_kernels_match_a_plain_gemm() {
        let n = 5000;
        let a = Mat::<f64>::from_fn(n, 37, |i, j| ((i * 31 + j * 17) % 101) as f64 / 101.0 - 0.5);
        let b = Mat::<f64>::from_fn(n, 5, |i, j| ((i * 7 + j * 3) % 53) as f64 / 53.0 - 0.5);
        let mut expected = Mat::<f64>::zeros(37, 5);
        matmul(
            expected.as_mut(),
            Accum::Replace,
            a.transpose(),
            b.as_ref(),
            1.0,
            Par::Seq,
        );
        for parallel in [false, true] {
            let got = at_b(a.as_ref(), b.as_ref(), parallel);
            let err = (&got - &expected).norm_max();
            assert!(err < 1e-9 * expected.norm_max(), "{err}");
        }
        let small = Mat::<f64>::from_fn(37, 5, |i, j| (i + 2 * j) as f64 * 0.01);
        let mut c1 = b.clone();
        let mut c2 = b.clone();
        add_ab(c1.as_mut(), a.as_ref(), small.as_ref(), -0.5, true);
        matmul(
            c2.as_mut(),
            Accum::Add,
            a.as_ref(),
            small.as_ref(),
            -0.5,
            Par::Seq,
        );
        assert!((&c1 - &c2).norm_max() < 1e-12);
        // Same bits whatever the parallelism.
        assert_eq!(
            at_b(a.as_ref(), b.as_ref(), true),
            at_b(a.as_ref(), b.as_ref(), false)
        );
    }
}
