//! `a b` as a candle op whose backward forms only the cotangents of operands that carry a
//! gradient. Candle's matmul computes both sides always; in the pair loss one side is a
//! constant basis (`Phi^+` is `[k, n]`), so half of each product's backward, and a
//! `[k, n]` buffer per product, went to a cotangent nobody reads.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};

use crate::features::dtype::for_real_dtype;
use crate::features::kernels::{Real, gemm_new, rm, slice};
use crate::features::linear_op::with_slice;

/// `a: [m, k]` times `b: [k, n]` -> `[m, n]` (f32 or f64, both the same), faer GEMMs.
pub fn matmul(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    a.contiguous()?.apply_op2(&b.contiguous()?, Matmul)
}

struct Matmul;

fn dims(a: &Shape, b: &Shape) -> candle_core::Result<(usize, usize, usize)> {
    let ((m, k), (kb, n)) = (a.dims2()?, b.dims2()?);
    if k != kb {
        candle_core::bail!("matmul: a {a:?} and b {b:?} do not fit");
    }
    Ok((m, k, n))
}

fn fwd<T: Real>(
    (a, al): (&CpuStorage, &Layout),
    (b, bl): (&CpuStorage, &Layout),
) -> candle_core::Result<(CpuStorage, Shape)> {
    let (m, k, n) = dims(al.shape(), bl.shape())?;
    let (a, b) = (
        slice::<T>(a, al, "matmul a")?,
        slice::<T>(b, bl, "matmul b")?,
    );
    let out = gemm_new(rm(a, m, k), rm(b, k, n));
    Ok((T::to_cpu_storage_owned(out), Shape::from((m, n))))
}

impl CustomOp2 for Matmul {
    fn name(&self) -> &'static str {
        "matmul-tracked"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        if s1.dtype() != s2.dtype() {
            candle_core::bail!("matmul: a and b must both be f32 or both f64");
        }
        for_real_dtype!(s1.dtype(), "matmul", |T| fwd::<T>((s1, l1), (s2, l2)))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (m, k, n) = dims(a.shape(), b.shape())?;
        let dev = a.device();
        macro_rules! go {
            ($ty:ty) => {{
                with_slice!(grad, $ty, |g| {
                    let da = if a.track_op() {
                        with_slice!(b, $ty, |bs| Some(Tensor::from_vec(
                            gemm_new(rm(g, m, n), rm(bs, k, n).transpose()),
                            (m, k),
                            dev
                        )?))
                    } else {
                        None
                    };
                    let db = if b.track_op() {
                        with_slice!(a, $ty, |as_| Some(Tensor::from_vec(
                            gemm_new(rm(as_, m, k).transpose(), rm(g, m, n)),
                            (k, n),
                            dev
                        )?))
                    } else {
                        None
                    };
                    (da, db)
                })
            }};
        }
        Ok(for_real_dtype!(a.dtype(), "matmul", |T| go!(T)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::test_util::{random, rel};
    use candle_core::{DType, Var};

    /// Values and gradients equal candle's matmul, with either side constant or both tracked,
    /// on transposed (non-contiguous) inputs.
    #[test]
    fn matches_candle_matmul() {
        let (m, k, n) = (37, 53, 29);
        let w = random(9, (m, n), DType::F64);
        for (track_a, track_b) in [(true, true), (false, true), (true, false)] {
            let a = Var::from_tensor(&random(1, (k, m), DType::F64)).expect("a");
            let b = Var::from_tensor(&random(2, (k, n), DType::F64)).expect("b");
            let a_in = if track_a {
                a.as_tensor().t().expect("t")
            } else {
                a.as_tensor().detach().t().expect("t")
            };
            let b_in = if track_b {
                b.as_tensor().clone()
            } else {
                b.as_tensor().detach()
            };
            let ours = matmul(&a_in, &b_in).expect("ours");
            let theirs = a_in.matmul(&b_in).expect("theirs");
            assert!(rel(&ours, &theirs) < 1e-14);
            let g1 = (&ours * &w)
                .and_then(|t| t.sum_all()?.backward())
                .expect("bwd");
            let g2 = (&theirs * &w)
                .and_then(|t| t.sum_all()?.backward())
                .expect("bwd");
            for (tracked, var) in [(track_a, a.as_tensor()), (track_b, b.as_tensor())] {
                assert_eq!(g1.get(var).is_some(), tracked);
                if tracked {
                    let (x, y) = (g1.get(var).expect("ours"), g2.get(var).expect("theirs"));
                    assert!(rel(x, y) < 1e-14, "rel {}", rel(x, y));
                }
            }
        }
        let bad = matmul(
            &random(1, (3, 4), DType::F64),
            &random(2, (5, 2), DType::F64),
        );
        assert!(bad.is_err());
        let mixed = matmul(
            &random(1, (3, 4), DType::F64),
            &random(2, (4, 2), DType::F64)
                .to_dtype(DType::F32)
                .expect("f32"),
        );
        assert!(mixed.is_err());
    }
}
