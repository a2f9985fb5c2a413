//! Both soft maps of a pair from one score matrix: `Pxy v_y` and `Pyx v_x` with
//! `Pxy = softmax_rows(S)`, `Pyx = softmax_rows(S^T)`, `S = fx fy^T / tau`.
//!
//! The two directions of the pair loss share `S` (transposed). Run as two
//! [`super::softmap_op::soft_map_apply`] calls, a step computes the `[m_x, m_y]` scores four
//! times (each forward and each backward) and the values' cotangents although the values
//! (bases and positions) are constants. Here the scores are one GEMM, both soft maps are
//! kept from the forward (`2 m_x m_y` values: 32 MB in f32 at 2000 x 2000), and the backward
//! is one pass over row blocks:
//! `dS = Pxy .* (g1 v_y^T - rowsum(g1 .* out1)) + (Pyx .* (g2 v_x^T - rowsum(g2 .* out2)))^T`,
//! `dfx = dS fy / tau`, `dfy = dS^T fx / tau`; value cotangents only when they are tracked.
//! That is about half the GEMM work of the two separate ops. [`soft_maps_of_pair`] falls
//! back to them above [`MAX_KEPT_ENTRIES`], where keeping the maps would cost too much memory.

use std::any::Any;
use std::sync::Mutex;

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};

use super::softmap_op::{soft_map_apply, softmax_rows};
use crate::features::dtype::for_real_dtype;
use crate::features::kernels::{Real, col_sums, gemm, par_rows, rm, rm_mut, slice};
use crate::features::linear_op::with_slice;

/// Largest `m_x m_y` whose two soft maps are kept (2^25: 256 MB in f32); above it the pair
/// runs as two blockwise ops with `O(block m)` memory.
pub const MAX_KEPT_ENTRIES: usize = 1 << 25;

/// Query rows per backward block.
const BLOCK: usize = 384;

/// `(Pxy v_y: [m_x, d_y], Pyx v_x: [m_y, d_x])` for `fx: [m_x, c]`, `fy: [m_y, c]`,
/// `v_y: [m_y, d_y]`, `v_x: [m_x, d_x]`, one float dtype; differentiable in all four.
pub fn soft_maps_of_pair(
    fx: &Tensor,
    fy: &Tensor,
    v_y: &Tensor,
    v_x: &Tensor,
    inv_tau: f64,
) -> candle_core::Result<(Tensor, Tensor)> {
    let (m_x, m_y) = (fx.dims2()?.0, fy.dims2()?.0);
    if m_x.saturating_mul(m_y) > MAX_KEPT_ENTRIES {
        return Ok((
            soft_map_apply(fx, fy, v_y, inv_tau)?,
            soft_map_apply(fy, fx, v_x, inv_tau)?,
        ));
    }
    let (d_y, d_x) = (v_y.dims2()?.1, v_x.dims2()?.1);
    // One op has one output: [out1 | out2] stacked by rows, each padded to the wider one.
    let both = fx.contiguous()?.apply_op3(
        &fy.contiguous()?,
        &Tensor::cat(&[v_y.flatten_all()?, v_x.flatten_all()?], 0)?,
        PairOp {
            inv_tau,
            d_y,
            d_x,
            kept: Mutex::new(None),
        },
    )?;
    Ok((
        both.narrow(0, 0, m_x)?.narrow(1, 0, d_y)?,
        both.narrow(0, m_x, m_y)?.narrow(1, 0, d_x)?,
    ))
}

/// The third input is `v_y` then `v_x`, flattened into one `[m_y d_y + m_x d_x]` vector
/// (their row counts differ when the shapes do).
struct PairOp {
    inv_tau: f64,
    d_y: usize,
    d_x: usize,
    /// `(Pxy, Pyx^T)`, both row-major `[m_x, m_y]`, as `(Vec<T>, Vec<T>)`.
    kept: Mutex<Option<Box<dyn Any + Send>>>,
}

#[derive(Clone, Copy)]
struct Dims {
    m_x: usize,
    m_y: usize,
    c: usize,
    d_y: usize,
    d_x: usize,
}

impl Dims {
    fn d(&self) -> usize {
        self.d_y.max(self.d_x)
    }
}

/// `Pyx^T` in place: `s: [m_x, m_y]` scores -> column softmax of `s * inv_tau`.
fn softmax_cols<T: Real>(s: &mut [T], m_y: usize, inv_tau: T) {
    let neg_inf = T::from_f64(f64::NEG_INFINITY);
    let mut max = vec![neg_inf; m_y];
    for row in s.chunks(m_y) {
        max.iter_mut()
            .zip(row)
            .for_each(|(a, &b)| *a = if b > *a { b } else { *a });
    }
    let max = &max;
    par_rows(s, m_y, |_, rows| {
        for row in rows.chunks_mut(m_y) {
            row.iter_mut()
                .zip(max)
                .for_each(|(x, &mx)| *x = <T as Real>::exp((*x - mx) * inv_tau));
        }
    });
    let inv: Vec<T> = col_sums(s, m_y)
        .iter()
        .map(|&v| T::from_f64(1.0 / v.to_f64()))
        .collect();
    let inv = &inv;
    par_rows(s, m_y, |_, rows| {
        for row in rows.chunks_mut(m_y) {
            row.iter_mut().zip(inv).for_each(|(x, &f)| *x *= f);
        }
    });
}

/// The forward: the stacked, padded output and the two kept maps.
fn fwd<T: Real>(fx: &[T], fy: &[T], v: &[T], dm: Dims, inv_tau: f64) -> (Vec<T>, Vec<T>, Vec<T>) {
    let Dims {
        m_x,
        m_y,
        c,
        d_y,
        d_x,
    } = dm;
    let inv_tau = T::from_f64(inv_tau);
    let (v_y, v_x) = v.split_at(m_y * d_y);
    let mut pxy = vec![T::zero(); m_x * m_y];
    gemm(
        rm_mut(&mut pxy, m_x, m_y),
        false,
        rm(fx, m_x, c),
        rm(fy, m_y, c).transpose(),
    );
    let mut pyx_t = pxy.clone();
    softmax_rows(&mut pxy, m_y, inv_tau);
    softmax_cols(&mut pyx_t, m_y, inv_tau);
    let d = dm.d();
    let mut out = vec![T::zero(); (m_x + m_y) * d];
    let (o1, o2) = out.split_at_mut(m_x * d);
    let o1 = rm_mut(o1, m_x, d).subcols_mut(0, d_y);
    gemm(o1, false, rm(&pxy, m_x, m_y), rm(v_y, m_y, d_y));
    let o2 = rm_mut(o2, m_y, d).subcols_mut(0, d_x);
    gemm(
        o2,
        false,
        rm(&pyx_t, m_x, m_y).transpose(),
        rm(v_x, m_x, d_x),
    );
    (out, pxy, pyx_t)
}

/// `(dfx, dfy, dv)` from the stacked output gradient `g` and the forward's `out`.
#[allow(clippy::too_many_arguments)]
fn bwd<T: Real>(
    (fx, fy, v): (&[T], &[T], &[T]),
    (pxy, pyx_t): (&[T], &[T]),
    out: &[T],
    g: &[T],
    dm: Dims,
    inv_tau: f64,
    want_dv: bool,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let Dims {
        m_x,
        m_y,
        c,
        d_y,
        d_x,
    } = dm;
    let d = dm.d();
    let inv_tau = T::from_f64(inv_tau);
    let (v_y, v_x) = v.split_at(m_y * d_y);
    let (g1, g2) = (rm(&g[..m_x * d], m_x, d), rm(&g[m_x * d..], m_y, d));
    let (g1, g2) = (g1.subcols(0, d_y), g2.subcols(0, d_x));
    // The softmax Jacobians' rank-one parts: <g_i, out_i> per row of each direction.
    let row_dots = |rows: std::ops::Range<usize>, width: usize| -> Vec<T> {
        rows.map(|i| (0..width).fold(T::zero(), |s, j| s + g[i * d + j] * out[i * d + j]))
            .collect()
    };
    let (c1, c2) = (row_dots(0..m_x, d_y), row_dots(m_x..m_x + m_y, d_x));
    let (mut dfx, mut dfy) = (vec![T::zero(); m_x * c], vec![T::zero(); m_y * c]);
    let mut dv = vec![T::zero(); if want_dv { v.len() } else { 0 }];
    let cap = BLOCK.min(m_x) * m_y;
    let (mut ds, mut e) = (vec![T::zero(); cap], vec![T::zero(); cap]);
    for r0 in (0..m_x).step_by(BLOCK) {
        let rows = BLOCK.min(m_x - r0);
        let (ds, e) = (&mut ds[..rows * m_y], &mut e[..rows * m_y]);
        let g1b = g1.subrows(r0, rows);
        let v_xb = rm(&v_x[r0 * d_x..(r0 + rows) * d_x], rows, d_x);
        gemm(
            rm_mut(ds, rows, m_y),
            false,
            g1b,
            rm(v_y, m_y, d_y).transpose(),
        );
        gemm(rm_mut(e, rows, m_y), false, v_xb, g2.transpose());
        let (pa, pb) = (
            &pxy[r0 * m_y..(r0 + rows) * m_y],
            &pyx_t[r0 * m_y..(r0 + rows) * m_y],
        );
        if want_dv {
            let (dv_y, dv_x) = dv.split_at_mut(m_y * d_y);
            gemm(
                rm_mut(dv_y, m_y, d_y),
                true,
                rm(pa, rows, m_y).transpose(),
                g1b,
            );
            let dv_xb = rm_mut(&mut dv_x[r0 * d_x..(r0 + rows) * d_x], rows, d_x);
            gemm(dv_xb, false, rm(pb, rows, m_y), g2);
        }
        let (e, c1, c2) = (&*e, &c1, &c2);
        par_rows(ds, m_y, |i0, chunk| {
            for (i, row) in chunk.chunks_mut(m_y).enumerate() {
                let r = i0 + i;
                let di = c1[r0 + r];
                let span = r * m_y..(r + 1) * m_y;
                let (a, b, er) = (&pa[span.clone()], &pb[span.clone()], &e[span]);
                for j in 0..m_y {
                    row[j] = (a[j] * (row[j] - di) + b[j] * (er[j] - c2[j])) * inv_tau;
                }
            }
        });
        let dsb = rm(ds, rows, m_y);
        let fxb = rm(&fx[r0 * c..(r0 + rows) * c], rows, c);
        let dfxb = rm_mut(&mut dfx[r0 * c..(r0 + rows) * c], rows, c);
        gemm(dfxb, false, dsb, rm(fy, m_y, c));
        gemm(rm_mut(&mut dfy, m_y, c), true, dsb.transpose(), fxb);
    }
    (dfx, dfy, dv)
}

impl PairOp {
    fn dims(&self, fx: &Shape, fy: &Shape, v: &Shape) -> candle_core::Result<Dims> {
        let (m_x, c) = fx.dims2()?;
        let (m_y, cy) = fy.dims2()?;
        let len = v.dims1()?;
        if cy != c || m_x == 0 || m_y == 0 || len != m_y * self.d_y + m_x * self.d_x {
            candle_core::bail!(
                "soft maps of a pair: fx {fx:?}, fy {fy:?}, values {v:?} (v_y [{m_y}, {}], v_x [{m_x}, {}]) do not fit",
                self.d_y,
                self.d_x
            );
        }
        Ok(Dims {
            m_x,
            m_y,
            c,
            d_y: self.d_y,
            d_x: self.d_x,
        })
    }
}

impl CustomOp3 for PairOp {
    fn name(&self) -> &'static str {
        "soft-maps-of-pair"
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
        let dm = self.dims(l1.shape(), l2.shape(), l3.shape())?;
        macro_rules! go {
            ($ty:ty) => {{
                let (fx, fy, v) = (
                    slice::<$ty>(s1, l1, "soft maps fx")?,
                    slice::<$ty>(s2, l2, "soft maps fy")?,
                    slice::<$ty>(s3, l3, "soft maps values")?,
                );
                let (out, pxy, pyx_t) = fwd::<$ty>(fx, fy, v, dm, self.inv_tau);
                if let Ok(mut slot) = self.kept.lock() {
                    *slot = Some(Box::new((pxy, pyx_t)));
                }
                use candle_core::WithDType;
                Ok((
                    <$ty>::to_cpu_storage_owned(out),
                    Shape::from((dm.m_x + dm.m_y, dm.d())),
                ))
            }};
        }
        if s1.dtype() != s2.dtype() || s1.dtype() != s3.dtype() {
            candle_core::bail!("soft maps of a pair: inputs must all be f32 or all f64");
        }
        for_real_dtype!(s1.dtype(), "soft maps of a pair", |T| go!(T))
    }

    fn bwd(
        &self,
        fx: &Tensor,
        fy: &Tensor,
        v: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dm = self.dims(fx.shape(), fy.shape(), v.shape())?;
        let dev = fx.device();
        let want_dv = v.track_op();
        let kept = self
            .kept
            .lock()
            .ok()
            .and_then(|mut s| s.take())
            .ok_or_else(|| candle_core::Error::Msg("soft maps of a pair: no forward".into()))?;
        macro_rules! go {
            ($ty:ty) => {{
                let Ok(maps) = kept.downcast::<(Vec<$ty>, Vec<$ty>)>() else {
                    candle_core::bail!("soft maps of a pair: dtype changed since the forward");
                };
                let (dfx, dfy, dv) = with_slice!(fx, $ty, |a| with_slice!(fy, $ty, |b| {
                    with_slice!(v, $ty, |vs| with_slice!(res, $ty, |os| with_slice!(
                        grad,
                        $ty,
                        |gs| bwd::<$ty>(
                            (a, b, vs),
                            (&maps.0, &maps.1),
                            os,
                            gs,
                            dm,
                            self.inv_tau,
                            want_dv,
                        )
                    )))
                }));
                (
                    Tensor::from_vec(dfx, (dm.m_x, dm.c), dev)?,
                    Tensor::from_vec(dfy, (dm.m_y, dm.c), dev)?,
                    want_dv
                        .then(|| Tensor::from_vec(dv, v.dims1()?, dev))
                        .transpose()?,
                )
            }};
        }
        let (dfx, dfy, dv) = for_real_dtype!(fx.dtype(), "soft maps of a pair", |T| go!(T));
        Ok((
            fx.track_op().then_some(dfx),
            fy.track_op().then_some(dfy),
            dv,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::test_util::{random, rel};
    use candle_core::DType;
    use candle_core::Var;

    /// Both outputs and all four gradients equal two separate blockwise ops' (which are
    /// tested against the composed candle ops), with unequal sizes, several backward blocks
    /// with a ragged last one, unequal value widths and the training temperature.
    fn check(dtype: DType, tol: f64, track_values: bool) {
        check_dims(dtype, tol, track_values, (2 * BLOCK + 17, 301, 24, 9, 5));
        check_dims(dtype, tol, track_values, (420, 420, 256, 130, 130));
    }

    fn check_dims(
        dtype: DType,
        tol: f64,
        track_values: bool,
        (m_x, m_y, c, d_y, d_x): (usize, usize, usize, usize, usize),
    ) {
        let inv_tau = 1.0 / 0.07;
        let fx = Var::from_tensor(&random(1, (m_x, c), dtype)).expect("fx");
        let fy = Var::from_tensor(&random(2, (m_y, c), dtype)).expect("fy");
        let (vy0, vx0) = (random(3, (m_y, d_y), dtype), random(4, (m_x, d_x), dtype));
        let vy = Var::from_tensor(&vy0).expect("vy");
        let vx = Var::from_tensor(&vx0).expect("vx");
        let (vy_in, vx_in) = if track_values {
            (vy.as_tensor().clone(), vx.as_tensor().clone())
        } else {
            (vy0, vx0)
        };
        let (w1, w2) = (random(5, (m_x, d_y), dtype), random(6, (m_y, d_x), dtype));
        let (a1, a2) = soft_maps_of_pair(&fx, &fy, &vy_in, &vx_in, inv_tau).expect("pair");
        let b1 = soft_map_apply(&fx, &fy, &vy_in, inv_tau).expect("xy");
        let b2 = soft_map_apply(&fy, &fx, &vx_in, inv_tau).expect("yx");
        assert!(rel(&a1, &b1) < tol, "Pxy v_y rel {}", rel(&a1, &b1));
        assert!(rel(&a2, &b2) < tol, "Pyx v_x rel {}", rel(&a2, &b2));
        let loss = |o1: &Tensor, o2: &Tensor| {
            ((o1 * &w1).and_then(|t| t.sum_all()).expect("l1")
                + (o2 * &w2).and_then(|t| t.sum_all()).expect("l2"))
            .expect("loss")
        };
        let ga = loss(&a1, &a2).backward().expect("bwd pair");
        let gb = loss(&b1, &b2).backward().expect("bwd separate");
        let mut vars = vec![("fx", fx.as_tensor()), ("fy", fy.as_tensor())];
        if track_values {
            vars.extend([("v_y", vy.as_tensor()), ("v_x", vx.as_tensor())]);
        } else {
            assert!(ga.get(vy.as_tensor()).is_none() && ga.get(vx.as_tensor()).is_none());
        }
        for (name, var) in vars {
            let (a, b) = (ga.get(var).expect("pair grad"), gb.get(var).expect("grad"));
            assert!(rel(a, b) < tol, "grad {name} rel {}", rel(a, b));
        }
    }

    #[test]
    fn matches_two_separate_maps_f64() {
        check(DType::F64, 1e-12, true);
        check(DType::F64, 1e-12, false);
    }

    #[test]
    fn matches_two_separate_maps_f32() {
        check(DType::F32, 2e-5, true);
    }

    #[test]
    fn mismatched_shapes_are_an_error() {
        let t = |s| random(7, s, DType::F32);
        // Feature widths differ.
        assert!(soft_maps_of_pair(&t((5, 4)), &t((6, 3)), &t((6, 2)), &t((5, 2)), 1.0).is_err());
        // v_x's rows are not fx's (also when the element counts would fit another width).
        assert!(soft_maps_of_pair(&t((5, 4)), &t((6, 4)), &t((6, 2)), &t((4, 2)), 1.0).is_err());
        assert!(soft_maps_of_pair(&t((5, 4)), &t((6, 4)), &t((6, 2)), &t((10, 1)), 1.0).is_err());
        // v_y's rows are not fy's.
        assert!(soft_maps_of_pair(&t((5, 4)), &t((6, 4)), &t((5, 2)), &t((5, 2)), 1.0).is_err());
        assert!(soft_maps_of_pair(&t((5, 4)), &t((6, 4)), &t((6, 2)), &t((5, 3)), 1.0).is_ok());
    }
}
