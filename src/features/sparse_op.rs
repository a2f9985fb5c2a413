//! Sparse CSR times dense matrix as a candle [`CustomOp1`] with an exact backward.
//!
//! DiffusionNet applies the tangent gradient operators `gradX`, `gradY` (`[n, n]`, ~7 entries
//! per row) to dense `[n, c]` features. Composing this from `index_select`/`index_add` works
//! but is ~10x slower (rust-stack notes, section 2), so the product is a hand-written row loop.
//! `y = G x` has the backward `dL/dx = G^T dL/dy`; the transpose is built once at
//! construction and the backward is the same op on `G^T` (itself differentiable, so
//! higher-order gradients also work).

use std::sync::Arc;

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor, WithDType};

use rayon::prelude::*;

use super::FeatureError;
use super::dtype::for_real_dtype;

/// Rows are processed in parallel once `rows * channels` exceeds this (below it the rayon
/// hand-off costs more than the loop).
const PAR_MIN_WORK: usize = 1 << 15;

/// One CSR matrix `[n_rows, n_cols]`, values kept in both precisions so that f32 and f64
/// tensors get the operator at their own precision without a per-call conversion.
#[derive(Debug, Clone)]
struct Csr {
    n_rows: usize,
    n_cols: usize,
    /// `[n_rows + 1]`
    row_ptr: Vec<usize>,
    /// `[nnz]`, ascending within each row.
    col_idx: Vec<usize>,
    vals_f64: Vec<f64>,
    vals_f32: Vec<f32>,
}

impl Csr {
    /// Transpose by counting sort on the column index: the result's rows are again sorted
    /// by column, and entry order is deterministic.
    fn transpose(&self) -> Csr {
        let nnz = self.col_idx.len();
        let mut row_ptr = vec![0usize; self.n_cols + 1];
        for &c in &self.col_idx {
            row_ptr[c + 1] += 1;
        }
        for i in 0..self.n_cols {
            row_ptr[i + 1] += row_ptr[i];
        }
        let mut next = row_ptr.clone();
        let mut col_idx = vec![0usize; nnz];
        let mut vals_f64 = vec![0f64; nnz];
        for r in 0..self.n_rows {
            for k in self.row_ptr[r]..self.row_ptr[r + 1] {
                let c = self.col_idx[k];
                let dst = next[c];
                next[c] += 1;
                col_idx[dst] = r;
                vals_f64[dst] = self.vals_f64[k];
            }
        }
        let vals_f32 = vals_f64.iter().map(|&v| v as f32).collect();
        Csr {
            n_rows: self.n_cols,
            n_cols: self.n_rows,
            row_ptr,
            col_idx,
            vals_f64,
            vals_f32,
        }
    }
    /// `out[r, :] += sum_k vals[k] * x[col_idx[k], :]` for contiguous row-major `x [n_cols, c]`
    /// and `out [n_rows, c]`. Each output row is written by exactly one task with a fixed
    /// summation order, so results do not depend on the thread count.
    fn matmul_acc<T: WithDType>(&self, vals: &[T], x: &[T], c: usize, out: &mut [T]) {
        if c == 0 {
            return;
        }
        let row = |(r, out_row): (usize, &mut [T])| {
            for k in self.row_ptr[r]..self.row_ptr[r + 1] {
                let v = vals[k];
                let src = &x[self.col_idx[k] * c..(self.col_idx[k] + 1) * c];
                for (o, &s) in out_row.iter_mut().zip(src) {
                    *o += v * s;
                }
            }
        };
        if self.n_rows * c >= PAR_MIN_WORK {
            out.par_chunks_mut(c).enumerate().for_each(row);
        } else {
            out.chunks_mut(c).enumerate().for_each(row);
        }
    }
}

/// The operator's stored values at one precision.
trait CsrValues: WithDType {
    fn values(g: &Csr) -> &[Self];
}

impl CsrValues for f32 {
    fn values(g: &Csr) -> &[f32] {
        &g.vals_f32
    }
}

impl CsrValues for f64 {
    fn values(g: &Csr) -> &[f64] {
        &g.vals_f64
    }
}

/// A sparse matrix usable as `y = G x` on candle tensors, with gradient `G^T dy` for `x`.
/// Cheap to clone (shared storage). The matrix itself is a constant: no gradient flows to
/// its values.
#[derive(Debug, Clone)]
pub struct SparseCsr {
    /// (G, G^T)
    mats: Arc<(Csr, Csr)>,
    /// Apply `G^T` instead of `G`.
    transposed: bool,
}

impl SparseCsr {
    /// From CSR arrays. `row_ptr: [n_rows + 1]`, `col_idx, vals: [nnz]`. Column indices
    /// within a row need not be sorted; duplicates are summed by the product.
    pub fn from_csr(
        n_rows: usize,
        n_cols: usize,
        row_ptr: Vec<usize>,
        col_idx: Vec<usize>,
        vals: Vec<f64>,
    ) -> Result<Self, FeatureError> {
        let bad = |why: String| Err(FeatureError::InvalidSparse(why));
        if row_ptr.len() != n_rows + 1 || row_ptr.first() != Some(&0) {
            return bad(format!(
                "row_ptr has {} entries for {n_rows} rows",
                row_ptr.len()
            ));
        }
        if row_ptr.windows(2).any(|w| w[0] > w[1]) {
            return bad("row_ptr is not non-decreasing".into());
        }
        let nnz = row_ptr[n_rows];
        if col_idx.len() != nnz || vals.len() != nnz {
            return bad(format!(
                "row_ptr says {nnz} entries, col_idx {} and vals {}",
                col_idx.len(),
                vals.len()
            ));
        }
        if let Some(&c) = col_idx.iter().find(|&&c| c >= n_cols) {
            return bad(format!("column {c} out of range (n_cols {n_cols})"));
        }
        if let Some(v) = vals.iter().find(|v| !v.is_finite()) {
            return bad(format!("non-finite value {v}"));
        }
        let vals_f32 = vals.iter().map(|&v| v as f32).collect();
        let g = Csr {
            n_rows,
            n_cols,
            row_ptr,
            col_idx,
            vals_f64: vals,
            vals_f32,
        };
        let gt = g.transpose();
        Ok(Self {
            mats: Arc::new((g, gt)),
            transposed: false,
        })
    }

    /// From COO triplets (any order; duplicates are summed by the product).
    pub fn from_coo(
        n_rows: usize,
        n_cols: usize,
        rows: &[usize],
        cols: &[usize],
        vals: &[f64],
    ) -> Result<Self, FeatureError> {
        if rows.len() != cols.len() || rows.len() != vals.len() {
            return Err(FeatureError::InvalidSparse(format!(
                "COO lengths differ: rows {}, cols {}, vals {}",
                rows.len(),
                cols.len(),
                vals.len()
            )));
        }
        if let Some(&r) = rows.iter().find(|&&r| r >= n_rows) {
            return Err(FeatureError::InvalidSparse(format!(
                "row {r} out of range (n_rows {n_rows})"
            )));
        }
        // Counting sort by row; a stable order within rows keeps the sum order fixed.
        let mut row_ptr = vec![0usize; n_rows + 1];
        for &r in rows {
            row_ptr[r + 1] += 1;
        }
        for i in 0..n_rows {
            row_ptr[i + 1] += row_ptr[i];
        }
        let mut next = row_ptr.clone();
        let mut col_idx = vec![0usize; rows.len()];
        let mut v = vec![0f64; rows.len()];
        for k in 0..rows.len() {
            let dst = next[rows[k]];
            next[rows[k]] += 1;
            col_idx[dst] = cols[k];
            v[dst] = vals[k];
        }
        Self::from_csr(n_rows, n_cols, row_ptr, col_idx, v)
    }

    /// From a faer CSR matrix (the form `spectral::gradient` builds).
    pub fn from_faer(
        m: faer::sparse::SparseRowMatRef<'_, usize, f64>,
    ) -> Result<Self, FeatureError> {
        let sym = m.symbolic();
        let (n_rows, n_cols) = (m.nrows(), m.ncols());
        let mut row_ptr = Vec::with_capacity(n_rows + 1);
        let mut col_idx = Vec::with_capacity(sym.compute_nnz());
        let mut vals = Vec::with_capacity(sym.compute_nnz());
        row_ptr.push(0);
        // `row_range` also handles faer's uncompressed form (explicit per-row counts).
        for r in 0..n_rows {
            let range = sym.row_range(r);
            col_idx.extend_from_slice(&sym.col_idx()[range.clone()]);
            vals.extend_from_slice(&m.val()[range]);
            row_ptr.push(col_idx.len());
        }
        Self::from_csr(n_rows, n_cols, row_ptr, col_idx, vals)
    }

    /// `(n_rows, n_cols)` of the operator as applied (after any transpose).
    pub fn shape(&self) -> (usize, usize) {
        let g = self.mat();
        (g.n_rows, g.n_cols)
    }

    pub fn nnz(&self) -> usize {
        self.mats.0.col_idx.len()
    }

    /// The transposed operator (shares storage).
    pub fn t(&self) -> Self {
        Self {
            mats: self.mats.clone(),
            transposed: !self.transposed,
        }
    }

    fn mat(&self) -> &Csr {
        if self.transposed {
            &self.mats.1
        } else {
            &self.mats.0
        }
    }

    /// `G x` for `x: [n_cols, c]` (f32 or f64, any layout) -> `[n_rows, c]`, differentiable in `x`.
    pub fn matmul(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        x.apply_op1(self.clone())
    }

    /// `out += G x` on raw row-major f32 buffers (`x [n_cols, c]`, `out [n_rows, c]`), for
    /// the fused DiffusionNet ops.
    pub(crate) fn mul_acc_f32(&self, x: &[f32], c: usize, out: &mut [f32]) {
        let g = self.mat();
        g.matmul_acc(&g.vals_f32, x, c, out);
    }

    pub(crate) fn mul_acc_f64(&self, x: &[f64], c: usize, out: &mut [f64]) {
        let g = self.mat();
        g.matmul_acc(&g.vals_f64, x, c, out);
    }

    /// Dense copy `[n_rows, n_cols]`, for tests.
    pub fn to_dense(
        &self,
        dtype: DType,
        device: &candle_core::Device,
    ) -> candle_core::Result<Tensor> {
        let g = self.mat();
        let mut d = vec![0f64; g.n_rows * g.n_cols];
        for r in 0..g.n_rows {
            for k in g.row_ptr[r]..g.row_ptr[r + 1] {
                d[r * g.n_cols + g.col_idx[k]] += g.vals_f64[k];
            }
        }
        Tensor::from_vec(d, (g.n_rows, g.n_cols), device)?.to_dtype(dtype)
    }
}

/// Copies a 2-D tensor's storage into a contiguous row-major buffer (no copy of the logic
/// for arbitrary strides in the kernel; backward gradients may arrive transposed or broadcast).
fn contiguous_2d<T: Copy>(
    data: &[T],
    layout: &Layout,
) -> candle_core::Result<(Vec<T>, usize, usize)> {
    let (r, c) = layout.shape().dims2()?;
    if let Some((start, end)) = layout.contiguous_offsets() {
        return Ok((data[start..end].to_vec(), r, c));
    }
    let stride = layout.stride();
    let off = layout.start_offset();
    let mut out = Vec::with_capacity(r * c);
    for i in 0..r {
        for j in 0..c {
            out.push(data[off + i * stride[0] + j * stride[1]]);
        }
    }
    Ok((out, r, c))
}

impl CustomOp1 for SparseCsr {
    fn name(&self) -> &'static str {
        "sparse-csr-matmul"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = self.mat();
        let (rows, cols) = layout.shape().dims2()?;
        if rows != g.n_cols {
            candle_core::bail!(
                "sparse matmul: operator is [{}, {}] but x is [{rows}, {cols}]",
                g.n_rows,
                g.n_cols
            );
        }
        let shape = Shape::from((g.n_rows, cols));
        for_real_dtype!(storage.dtype(), "sparse matmul", |T| {
            let (x, _, c) = contiguous_2d(T::cpu_storage_as_slice(storage)?, layout)?;
            let mut out = vec![T::from_f64(0.0); g.n_rows * c];
            g.matmul_acc(T::values(g), &x, c, &mut out);
            Ok((T::to_cpu_storage_owned(out), shape))
        })
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        // y = G x  =>  dL/dx = G^T dL/dy.
        Ok(Some(grad_res.apply_op1(self.t())?))
    }
}
