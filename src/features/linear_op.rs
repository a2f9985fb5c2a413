//! `y = x W^T + b` as one candle op with a hand-written backward (faer GEMMs, see
//! [`super::kernels`]): the first and last layers of DiffusionNet. The backward skips `dL/dx`
//! when `x` carries no gradient (the WKS input), which saves a third of its GEMM work.
//! The gradients it returns are constants (first-order autograd only).

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};

use super::dtype::for_real_dtype;
use super::kernels::{Real, col_sums, gemm_new, par_rows, rm, slice};

pub(crate) struct LinearOp;

/// `x [n, i] @ w [o, i]^T + b [o]`.
pub(crate) fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, LinearOp)
}

fn fwd<T: Real>(
    (x, xl): (&CpuStorage, &Layout),
    (w, wl): (&CpuStorage, &Layout),
    (b, bl): (&CpuStorage, &Layout),
) -> candle_core::Result<(CpuStorage, Shape)> {
    let (n, i) = xl.shape().dims2()?;
    let (o, wi) = wl.shape().dims2()?;
    if wi != i || bl.shape().dims1()? != o {
        candle_core::bail!(
            "linear: x {:?}, w {:?}, b {:?}",
            xl.shape(),
            wl.shape(),
            bl.shape()
        );
    }
    let (x, w, b) = (
        slice::<T>(x, xl, "linear x")?,
        slice::<T>(w, wl, "linear w")?,
        slice::<T>(b, bl, "linear b")?,
    );
    let mut y = gemm_new(rm(x, n, i), rm(w, o, i).transpose());
    par_rows(&mut y, o, |_, rows| {
        for r in rows.chunks_mut(o) {
            r.iter_mut().zip(b).for_each(|(v, &bb)| *v += bb);
        }
    });
    Ok((T::to_cpu_storage_owned(y), Shape::from((n, o))))
}

/// `(g, x, w)` -> `(g w, g^T x, colsum g)`, the first only if `want_dx`.
fn bwd<T: Real>(
    g: &[T],
    x: &[T],
    w: &[T],
    (n, i, o): (usize, usize, usize),
    want_dx: bool,
) -> (Option<Vec<T>>, Vec<T>, Vec<T>) {
    let dx = want_dx.then(|| gemm_new(rm(g, n, o), rm(w, o, i)));
    let dw = gemm_new(rm(g, n, o).transpose(), rm(x, n, i));
    (dx, dw, col_sums(g, o))
}

/// The `[n, c]` data of a tensor as a contiguous f32/f64 storage guard.
macro_rules! with_slice {
    ($t:expr, $ty:ty, |$s:ident| $body:expr) => {{
        let t = $t.contiguous()?;
        let (st, l) = t.storage_and_layout();
        let candle_core::Storage::Cpu(cpu) = &*st else {
            candle_core::bail!("fused op: CPU tensors only");
        };
        let $s = slice::<$ty>(cpu, l, "fused op backward")?;
        $body
    }};
}
pub(crate) use with_slice;

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "linear-faer"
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
        for_real_dtype!(s1.dtype(), "linear", |T| fwd::<T>(
            (s1, l1),
            (s2, l2),
            (s3, l3)
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, i) = x.dims2()?;
        let o = w.dims2()?.0;
        let dev = x.device();
        macro_rules! go {
            ($ty:ty) => {
                with_slice!(grad, $ty, |g| with_slice!(x, $ty, |xs| with_slice!(
                    w,
                    $ty,
                    |ws| bwd::<$ty>(g, xs, ws, (n, i, o), x.track_op())
                )))
            };
        }
        let (dx, dw, db) = for_real_dtype!(x.dtype(), "linear", |T| {
            let (dx, dw, db) = go!(T);
            (
                dx.map(|v| Tensor::from_vec(v, (n, i), dev)).transpose()?,
                Tensor::from_vec(dw, (o, i), dev)?,
                Tensor::from_vec(db, o, dev)?,
            )
        });
        Ok((dx, w.track_op().then_some(dw), b.track_op().then_some(db)))
    }
}
