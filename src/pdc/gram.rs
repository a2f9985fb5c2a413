//! The `O(n k^2)` step of the M-step: the normal equations `U^T (p .* U)` and
//! `U^T (p .* (Y - X))`, assembled over row blocks without ever forming `diag(p)`.

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self as tri, BlockStructure};
use faer::{Accum, ColRef, Mat, MatRef, Par};

/// Rows per block: a `512 x k` scaled block (800 KiB at k = 200) stays in L2 for its GEMM, so
/// each block of `U` is read from memory once for both products.
const BLOCK_ROWS: usize = 512;

/// Arithmetic of the Gram `U^T (p .* U)` (see [`super::EmParams::gram_precision`]). The
/// right-hand side, Cholesky, residuals and energy are f64 in both modes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum GramPrecision {
    /// f64 throughout (default).
    #[default]
    F64,
    /// f32 GEMM per 512-row block, blocks summed in f64: twice the SIMD width and half the
    /// memory traffic of the dominant step, for an extra `[n, k]` f32 copy of `U`. The
    /// reference itself runs the whole EM in float32; fixture parity holds in both modes.
    F32,
}

/// Row ranges assembled independently (and in parallel when threads are given) and summed in
/// a fixed order: a constant count, not the thread count, so the result does not depend on
/// how many threads ran it.
const PARTS: usize = 4;

/// Scratch and outputs of one pass's normal equations.
pub(crate) struct NormalEquations {
    /// `[k, k]`: `U^T (p .* U)`, lower triangle only (the Cholesky reads nothing else, and
    /// computing half of it halves the flops). The caller adds `lambda s2 K` to the diagonal.
    pub gram: Mat<f64>,
    /// `[k, d]`: `U^T (p .* (Y - X))`.
    pub rhs: Mat<f64>,
    parts: Vec<Part>,
}

/// One contiguous row range's share of the sums, with its block scratch.
struct Part {
    rows: std::ops::Range<usize>,
    gram: Mat<f64>,
    rhs: Mat<f64>,
    /// `[BLOCK_ROWS, k]`: `p .* U` for one block.
    scaled: Mat<f64>,
    /// f32 mode: `U`'s rows of this part as f32, its scaled block and the block Gram `[k, k]`.
    low: Option<(Mat<f32>, Mat<f32>, Mat<f32>)>,
}

impl NormalEquations {
    pub fn new(evecs: MatRef<'_, f64>, d: usize, precision: GramPrecision) -> Self {
        let (n, k) = evecs.shape();
        let block = BLOCK_ROWS.min(n);
        let n_parts = if n >= PARTS * BLOCK_ROWS { PARTS } else { 1 };
        let parts = (0..n_parts)
            .map(|i| {
                let rows = (i * n / n_parts)..((i + 1) * n / n_parts);
                let low = match precision {
                    GramPrecision::F64 => None,
                    GramPrecision::F32 => Some((
                        Mat::<f32>::from_fn(rows.len(), k, |r, j| {
                            evecs[(rows.start + r, j)] as f32
                        }),
                        Mat::<f32>::zeros(block, k),
                        Mat::<f32>::zeros(k, k),
                    )),
                };
                Part {
                    rows,
                    gram: Mat::zeros(k, k),
                    rhs: Mat::zeros(k, d),
                    scaled: Mat::zeros(block, k),
                    low,
                }
            })
            .collect();
        Self {
            gram: Mat::zeros(k, k),
            rhs: Mat::zeros(k, d),
            parts,
        }
    }

    /// Overwrites `gram` (lower triangle) and `rhs` for posteriors `p: [n]` and
    /// `pd = p .* (Y - X): [n, d]`, with `evecs: [n, k]` the same basis as in [`Self::new`].
    pub fn assemble(&mut self, evecs: MatRef<'_, f64>, p: &[f64], pd: MatRef<'_, f64>, par: Par) {
        use rayon::prelude::*;
        if par.degree() > 1 && self.parts.len() > 1 {
            self.parts
                .par_iter_mut()
                .for_each(|part| part.assemble(evecs, p, pd));
        } else {
            for part in &mut self.parts {
                part.assemble(evecs, p, pd);
            }
        }
        let k = self.gram.nrows();
        for (i, part) in self.parts.iter().enumerate() {
            for j in 0..k {
                for r in j..k {
                    let v = part.gram[(r, j)];
                    self.gram[(r, j)] = if i == 0 { v } else { self.gram[(r, j)] + v };
                }
            }
            if i == 0 {
                self.rhs.copy_from(&part.rhs);
            } else {
                self.rhs += &part.rhs;
            }
        }
    }
}

impl Part {
    fn assemble(&mut self, evecs: MatRef<'_, f64>, p: &[f64], pd: MatRef<'_, f64>) {
        let k = evecs.ncols();
        let par = Par::Seq;
        for (b, i0) in self.rows.clone().step_by(BLOCK_ROWS).enumerate() {
            let m = BLOCK_ROWS.min(self.rows.end - i0);
            let ub = evecs.subrows(i0, m);
            let pb = &p[i0..i0 + m];
            let accum = if b == 0 { Accum::Replace } else { Accum::Add };
            match &mut self.low {
                None => {
                    for j in 0..k {
                        scale_col(&mut self.scaled.col_as_slice_mut(j)[..m], pb, ub.col(j));
                    }
                    tri::matmul(
                        self.gram.as_mut(),
                        BlockStructure::TriangularLower,
                        accum,
                        ub.transpose(),
                        BlockStructure::Rectangular,
                        self.scaled.as_ref().subrows(0, m),
                        BlockStructure::Rectangular,
                        1.0,
                        par,
                    );
                }
                Some((u32s, scaled32, g32)) => {
                    let local = i0 - self.rows.start;
                    for j in 0..k {
                        let src = &u32s.col_as_slice(j)[local..local + m];
                        let out = &mut scaled32.col_as_slice_mut(j)[..m];
                        for ((o, &u), &pi) in out.iter_mut().zip(src).zip(pb) {
                            *o = pi as f32 * u;
                        }
                    }
                    tri::matmul(
                        g32.as_mut(),
                        BlockStructure::TriangularLower,
                        Accum::Replace,
                        u32s.as_ref().subrows(local, m).transpose(),
                        BlockStructure::Rectangular,
                        scaled32.as_ref().subrows(0, m),
                        BlockStructure::Rectangular,
                        1.0f32,
                        par,
                    );
                    // Blocks are summed in f64, so f32 rounding grows with 512 rows, not n.
                    for j in 0..k {
                        for i in j..k {
                            let v = g32[(i, j)] as f64;
                            self.gram[(i, j)] = if b == 0 { v } else { self.gram[(i, j)] + v };
                        }
                    }
                }
            }
            matmul(
                self.rhs.as_mut(),
                accum,
                ub.transpose(),
                pd.subrows(i0, m),
                1.0,
                par,
            );
        }
    }
}

/// `out = p .* col` for one column; contiguous columns take the slice path (the indexed
/// path's bounds checks cost as much as the product itself at `n k = 10^6`).
pub(crate) fn scale_col(out: &mut [f64], p: &[f64], col: ColRef<'_, f64>) {
    if let Some(c) = col.try_as_col_major() {
        for ((o, &pi), &u) in out.iter_mut().zip(p).zip(c.as_slice()) {
            *o = pi * u;
        }
    } else {
        for (i, (o, &pi)) in out.iter_mut().zip(p).enumerate() {
            *o = pi * col[i];
        }
    }
}
