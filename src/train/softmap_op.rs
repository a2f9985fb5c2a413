//! `softmax(q k^T / tau) v` as one candle op: the soft correspondence maps of the pair loss
//! applied to what they act on (`Pyx Phi_x`, `Pxy [Phi_y | verts_y]`) without ever holding the
//! `[m_q, m_k]` soft map.
//!
//! The op works on blocks of query rows, flash-attention style: the forward computes each
//! block's scores with one GEMM, a stable row softmax in place and one more GEMM into the
//! output; the backward recomputes the block's soft map (cheaper than keeping `m_q m_k` values
//! alive across the loss) and forms
//! `dv += P^T do`, `ds = P .* (do v^T - rowsum(do .* out)) / tau`, `dq = ds k`, `dk += ds^T q`.
//! Memory is `O(block m_k)` instead of the composed candle ops' several `m_q x m_k` temporaries
//! per direction (forward and tape), and every pass is fused. Gradients are first order.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};

use crate::features::dtype::for_real_dtype;
use crate::features::kernels::{Real, gemm, par_rows, rm, rm_mut, slice};
use crate::features::linear_op::with_slice;

/// Query rows per block: `[BLOCK, m_k]` scratch (8 MB at `m_k` = 5000 in f32, twice in the
/// backward) and GEMMs large enough to run at full speed.
const BLOCK: usize = 384;

/// `softmax(q k^T * inv_tau, rows) v` for `q: [m_q, c]`, `k: [m_k, c]`, `v: [m_k, d]`, giving
/// `[m_q, d]`: row `i` is the soft-map average of `v`'s rows weighted by `softmax_j(<q_i, k_j> /
/// tau)`. All three must share one float dtype (f32 or f64); gradients flow to all three.
pub fn soft_map_apply(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    inv_tau: f64,
) -> candle_core::Result<Tensor> {
    q.contiguous()?
        .apply_op3(&k.contiguous()?, &v.contiguous()?, SoftMapOp { inv_tau })
}

struct SoftMapOp {
    inv_tau: f64,
}

/// `[m_q, c]`, `[m_k, c]`, `[m_k, d]` of the three inputs.
#[derive(Clone, Copy)]
struct Dims {
    m_q: usize,
    m_k: usize,
    c: usize,
    d: usize,
}

fn dims(q: &Shape, k: &Shape, v: &Shape) -> candle_core::Result<Dims> {
    let (m_q, c) = q.dims2()?;
    let (m_k, ck) = k.dims2()?;
    let (m_v, d) = v.dims2()?;
    if ck != c || m_v != m_k || m_k == 0 {
        candle_core::bail!("soft map: q {q:?}, k {k:?}, v {v:?} do not fit (need m_k > 0)");
    }
    Ok(Dims { m_q, m_k, c, d })
}

/// Overwrites `s: [rows, m_k]` (scores) with its row softmax of `s * inv_tau`.
pub(super) fn softmax_rows<T: Real>(s: &mut [T], m_k: usize, inv_tau: T) {
    par_rows(s, m_k, |_, rows| {
        for row in rows.chunks_mut(m_k) {
            let max = row.iter().fold(
                T::from_f64(f64::NEG_INFINITY),
                |a, &b| if b > a { b } else { a },
            );
            // Separate passes so the exp loop vectorizes; the sum in 16 f32 lanes combined in
            // f64 (a sequential f32 sum over m_k ~ 5000 terms loses ~n eps).
            row.iter_mut()
                .for_each(|x| *x = <T as Real>::exp((*x - max) * inv_tau));
            let mut lanes = [T::zero(); 16];
            let mut chunks = row.chunks_exact(16);
            for c in &mut chunks {
                lanes.iter_mut().zip(c).for_each(|(a, &b)| *a += b);
            }
            let tail: f64 = chunks.remainder().iter().map(|x| x.to_f64()).sum();
            let sum = lanes.iter().map(|x| x.to_f64()).sum::<f64>() + tail;
            let inv = T::from_f64(1.0 / sum);
            row.iter_mut().for_each(|x| *x *= inv);
        }
    });
}

/// The soft map of query rows `r0..r0 + rows` into `p: [rows, m_k]`.
fn block_soft_map<T: Real>(
    q: &[T],
    k: &[T],
    dm: Dims,
    r0: usize,
    rows: usize,
    inv_tau: T,
    p: &mut [T],
) {
    let qb = rm(&q[r0 * dm.c..(r0 + rows) * dm.c], rows, dm.c);
    gemm(
        rm_mut(p, rows, dm.m_k),
        false,
        qb,
        rm(k, dm.m_k, dm.c).transpose(),
    );
    softmax_rows(p, dm.m_k, inv_tau);
}

fn fwd<T: Real>(q: &[T], k: &[T], v: &[T], dm: Dims, inv_tau: f64) -> Vec<T> {
    let inv_tau = T::from_f64(inv_tau);
    let mut out = vec![T::zero(); dm.m_q * dm.d];
    let mut p = vec![T::zero(); BLOCK.min(dm.m_q) * dm.m_k];
    for r0 in (0..dm.m_q).step_by(BLOCK) {
        let rows = BLOCK.min(dm.m_q - r0);
        let p = &mut p[..rows * dm.m_k];
        block_soft_map(q, k, dm, r0, rows, inv_tau, p);
        let ob = rm_mut(&mut out[r0 * dm.d..(r0 + rows) * dm.d], rows, dm.d);
        gemm(ob, false, rm(p, rows, dm.m_k), rm(v, dm.m_k, dm.d));
    }
    out
}

/// `(dq, dk, dv)` from the output gradient `g: [m_q, d]` and the forward's `out`.
fn bwd<T: Real>(
    (q, k, v): (&[T], &[T], &[T]),
    out: &[T],
    g: &[T],
    dm: Dims,
    inv_tau: f64,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let inv_tau = T::from_f64(inv_tau);
    let (mut dq, mut dk, mut dv) = (
        vec![T::zero(); dm.m_q * dm.c],
        vec![T::zero(); dm.m_k * dm.c],
        vec![T::zero(); dm.m_k * dm.d],
    );
    // delta_i = <g_i, out_i>: the softmax Jacobian's rank-one part, per query row.
    let delta: Vec<T> = g
        .chunks(dm.d.max(1))
        .zip(out.chunks(dm.d.max(1)))
        .map(|(a, b)| a.iter().zip(b).fold(T::zero(), |s, (&x, &y)| s + x * y))
        .collect();
    let cap = BLOCK.min(dm.m_q) * dm.m_k;
    let (mut p, mut ds) = (vec![T::zero(); cap], vec![T::zero(); cap]);
    for r0 in (0..dm.m_q).step_by(BLOCK) {
        let rows = BLOCK.min(dm.m_q - r0);
        let (p, ds) = (&mut p[..rows * dm.m_k], &mut ds[..rows * dm.m_k]);
        block_soft_map(q, k, dm, r0, rows, inv_tau, p);
        let gb = rm(&g[r0 * dm.d..(r0 + rows) * dm.d], rows, dm.d);
        let pb = rm(p, rows, dm.m_k);
        gemm(rm_mut(&mut dv, dm.m_k, dm.d), true, pb.transpose(), gb);
        gemm(
            rm_mut(ds, rows, dm.m_k),
            false,
            gb,
            rm(v, dm.m_k, dm.d).transpose(),
        );
        let pr: &[T] = p;
        par_rows(ds, dm.m_k, |i0, chunk| {
            for (i, row) in chunk.chunks_mut(dm.m_k).enumerate() {
                let r = i0 + i;
                let di = delta[r0 + r];
                let prow = &pr[r * dm.m_k..(r + 1) * dm.m_k];
                row.iter_mut()
                    .zip(prow)
                    .for_each(|(s, &pij)| *s = pij * (*s - di) * inv_tau);
            }
        });
        let dsb = rm(ds, rows, dm.m_k);
        let qb = rm(&q[r0 * dm.c..(r0 + rows) * dm.c], rows, dm.c);
        let dqb = rm_mut(&mut dq[r0 * dm.c..(r0 + rows) * dm.c], rows, dm.c);
        gemm(dqb, false, dsb, rm(k, dm.m_k, dm.c));
        gemm(rm_mut(&mut dk, dm.m_k, dm.c), true, dsb.transpose(), qb);
    }
    (dq, dk, dv)
}

impl CustomOp3 for SoftMapOp {
    fn name(&self) -> &'static str {
        "soft-map-apply"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let dm = dims(l1.shape(), l2.shape(), l3.shape())?;
        macro_rules! go {
            ($ty:ty) => {{
                let (q, k, v) = (
                    slice::<$ty>(s1, l1, "soft map q")?,
                    slice::<$ty>(s2, l2, "soft map k")?,
                    slice::<$ty>(s3, l3, "soft map v")?,
                );
                let out = fwd::<$ty>(q, k, v, dm, self.inv_tau);
                use candle_core::WithDType;
                Ok((
                    <$ty>::to_cpu_storage_owned(out),
                    Shape::from((dm.m_q, dm.d)),
                ))
            }};
        }
        if s1.dtype() != s2.dtype() || s1.dtype() != s3.dtype() {
            candle_core::bail!("soft map: q, k, v must all be f32 or all f64");
        }
        for_real_dtype!(s1.dtype(), "soft map", |T| go!(T))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dm = dims(q.shape(), k.shape(), v.shape())?;
        let dev = q.device();
        macro_rules! go {
            ($ty:ty) => {{
                let (dq, dk, dv) = with_slice!(q, $ty, |qs| with_slice!(k, $ty, |ks| {
                    with_slice!(v, $ty, |vs| with_slice!(res, $ty, |os| with_slice!(
                        grad,
                        $ty,
                        |gs| bwd::<$ty>((qs, ks, vs), os, gs, dm, self.inv_tau)
                    )))
                }));
                (
                    Tensor::from_vec(dq, (dm.m_q, dm.c), dev)?,
                    Tensor::from_vec(dk, (dm.m_k, dm.c), dev)?,
                    Tensor::from_vec(dv, (dm.m_k, dm.d), dev)?,
                )
            }};
        }
        let (dq, dk, dv) = for_real_dtype!(q.dtype(), "soft map", |T| go!(T));
        Ok((
            q.track_op().then_some(dq),
            k.track_op().then_some(dk),
            v.track_op().then_some(dv),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::test_util::{random, rel};
    use candle_core::DType;
    use candle_core::{D, Var};

    /// The composed candle ops this op replaces.
    fn composed(q: &Tensor, k: &Tensor, v: &Tensor, inv_tau: f64) -> candle_core::Result<Tensor> {
        let s = (q.matmul(&k.t()?)? * inv_tau)?;
        candle_nn::ops::softmax(&s, D::Minus1)?.matmul(v)
    }

    /// Values and all three gradients equal the composed ops' (f64, several blocks with a
    /// ragged last one, a sharp softmax as in training: tau 0.07).
    #[test]
    fn matches_composed_ops_values_and_gradients() {
        let (m_q, m_k, c, d) = (2 * BLOCK + 17, 301, 24, 7);
        let inv_tau = 1.0 / 0.07;
        let q = Var::from_tensor(&random(1, (m_q, c), DType::F64)).expect("q");
        let k = Var::from_tensor(&random(2, (m_k, c), DType::F64)).expect("k");
        let v = Var::from_tensor(&random(3, (m_k, d), DType::F64)).expect("v");
        let w = random(4, (m_q, d), DType::F64);
        let ours = soft_map_apply(&q, &k, &v, inv_tau).expect("op");
        let theirs = composed(&q, &k, &v, inv_tau).expect("composed");
        assert!(
            rel(&ours, &theirs) < 1e-12,
            "values rel {}",
            rel(&ours, &theirs)
        );
        let g1 = (ours * &w)
            .and_then(|t| t.sum_all()?.backward())
            .expect("backward ours");
        let g2 = (theirs * &w)
            .and_then(|t| t.sum_all()?.backward())
            .expect("backward composed");
        for (name, var) in [("q", &q), ("k", &k), ("v", &v)] {
            let t = var.as_tensor();
            let (a, b) = (g1.get(t).expect("ours"), g2.get(t).expect("composed"));
            assert!(rel(a, b) < 1e-10, "d{name} rel {}", rel(a, b));
        }
    }

    /// f32 forward against the f64 one (the training dtype: inline exp, f32 GEMMs).
    #[test]
    fn f32_agrees_with_f64() {
        let (q, k, v) = (
            random(5, (500, 64), DType::F64),
            random(6, (450, 64), DType::F64),
            random(7, (450, 9), DType::F64),
        );
        let f64_out = soft_map_apply(&q, &k, &v, 1.0 / 0.07).expect("f64");
        let f32_out = soft_map_apply(
            &q.to_dtype(DType::F32).expect("q32"),
            &k.to_dtype(DType::F32).expect("k32"),
            &v.to_dtype(DType::F32).expect("v32"),
            1.0 / 0.07,
        )
        .and_then(|t| t.to_dtype(DType::F64))
        .expect("f32");
        assert!(
            rel(&f32_out, &f64_out) < 1e-5,
            "rel {}",
            rel(&f32_out, &f64_out)
        );
    }

    /// In f32 on training-like data (unit rows, 2000 x 2000, tau 0.07) the op is as accurate as
    /// the composed candle ops, both measured against the f64 result. (A plain f32 row sum
    /// made it twice as inaccurate, which moved the fixture's l_align by 2e-5.)
    #[test]
    fn f32_is_as_accurate_as_the_composed_ops() {
        let unit_rows = |seed: u64, shape: (usize, usize)| {
            let t = random(seed, shape, DType::F64);
            let n = t
                .sqr()
                .and_then(|s| s.sum_keepdim(1)?.sqrt())
                .expect("norms");
            t.broadcast_div(&n).expect("normalize")
        };
        let (q, k, v) = (
            unit_rows(11, (2000, 256)),
            unit_rows(12, (2000, 256)),
            random(13, (2000, 200), DType::F64),
        );
        let inv_tau = 1.0 / 0.07;
        let exact = soft_map_apply(&q, &k, &v, inv_tau).expect("f64");
        let f32 = |t: &Tensor| t.to_dtype(DType::F32).expect("to f32");
        let back = |t: Tensor| t.to_dtype(DType::F64).expect("to f64");
        let ours = back(soft_map_apply(&f32(&q), &f32(&k), &f32(&v), inv_tau).expect("f32 op"));
        let theirs = back(composed(&f32(&q), &f32(&k), &f32(&v), inv_tau).expect("composed"));
        let (a, b) = (rel(&ours, &exact), rel(&theirs, &exact));
        assert!(
            a < 1.3 * b + 1e-8,
            "f32 rel error: ours {a:.2e}, composed {b:.2e}"
        );
    }

    #[test]
    fn mismatched_shapes_are_an_error() {
        let q = random(8, (5, 3), DType::F32);
        let k = random(9, (4, 2), DType::F32);
        let v = random(10, (4, 2), DType::F32);
        assert!(soft_map_apply(&q, &k, &v, 1.0).is_err());
        assert!(soft_map_apply(&q, &q, &v, 1.0).is_err());
    }
}
