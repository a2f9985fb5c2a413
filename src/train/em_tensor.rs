//! The PDC EM (SPEC section 6) on candle tensors, every pass unrolled so the deformation loss
//! differentiates through it back into the soft map, as the reference does. `O(m k^2)` per
//! pass: the reference's dense `diag(P)` is never formed (`U^T P U = U^T (p .* U)`), and each
//! M-step is one op whose backward uses the rank-3 structure of its cotangent
//! ([`super::mstep_op`]).
//!
//! Gradient conventions as the reference: `gamma` is read out as a number (no gradient), and
//! posteriors clamped at `min_p` carry none (candle's `maximum` passes no gradient to the
//! clamped side). The energy only drives the stopping rule, so it is evaluated on plain
//! numbers.

use candle_core::{D, DType, Tensor};

use super::mstep_op::{EmBasis, basis_apply, em_m_step};
use crate::pdc::EmParams;
use crate::pdc::GAMMA_CLAMP;

/// What the unrolled EM returns.
#[derive(Debug, Clone)]
pub struct EmTensors {
    /// `[k, 3]` deformation coefficients of the last M-step.
    pub w: Tensor,
    /// `[m]` posteriors of the last E-step, clamped at `min_p`.
    pub p: Tensor,
    /// `[m, 3]` `X + U W`.
    pub deformed: Tensor,
    /// E-steps run (the reference's `iter - 1` at exit).
    pub passes: usize,
}

/// `(P - mean) / rms_radius` of one point set `[m, 3]` (the reference's `norm2` half):
/// centred by its own mean, divided by `sqrt(mean_i |p_i - mean|^2)`. Differentiable.
pub fn normalize_points_tensor(p: &Tensor) -> candle_core::Result<Tensor> {
    let centred = p.broadcast_sub(&p.mean_keepdim(0)?)?;
    let radius = centred.sqr()?.sum_keepdim(1)?.mean_all()?.sqrt()?;
    centred.broadcast_div(&radius)
}

/// Runs the EM on normalized point sets `x: [m, 3]` (constant) and `y: [m, 3]`, basis
/// `u: [m, k]` and eigenvalues `evals: [k]` with the reference defaults in `params`
/// (`lambda` is used as given: a caller that fits on a vertex subsample rescales it).
pub fn pdc_em_tensor(
    x: &Tensor,
    y: &Tensor,
    u: &Tensor,
    evals: &[f64],
    params: &EmParams,
) -> candle_core::Result<EmTensors> {
    let (m, d) = x.dims2()?;
    let (mu, k) = u.dims2()?;
    if y.dims2()? != (m, d) || mu != m || evals.len() != k {
        candle_core::bail!(
            "pdc_em_tensor: x {:?}, y {:?}, u {:?}, {} evals",
            x.dims(),
            y.dims(),
            u.dims(),
            evals.len()
        );
    }
    let dev = x.device();
    let dtype = x.dtype();
    let basis = EmBasis::new(u, evals)?;
    let y_minus_x = (y - x)?;

    let mut w = Tensor::zeros((k, d), dtype, dev)?;
    let mut t = x.clone();
    let mut s2 = (y_minus_x.sqr()?.sum_all()? / (m * d) as f64)?;
    let mut gamma = params.gamma;
    let (mut energy, mut tecr) = (1.0f64, 1.0f64);
    let mut p_clamped = Tensor::ones(m, dtype, dev)?;
    let mut passes = 0;
    let mut iter = 1;
    while iter < params.max_iter && tecr.abs() > params.ecr && scalar(&s2)? > params.min_sigma2 {
        let energy_old = energy;
        let s2_v = scalar(&s2)?;
        // E-step: p_i = e_i / (e_i + c), e_i = exp(-r_i / (2 s2)).
        let r = (y - &t)?.sqr()?.sum(D::Minus1)?; // [m]
        let e = r.broadcast_div(&(&s2 * 2.0)?)?.neg()?.exp()?;
        let c = ((&s2 * (2.0 * std::f64::consts::PI))?.powf(1.5)?
            * ((1.0 - gamma) / (gamma * params.a)))?;
        let p = e.broadcast_div(&e.broadcast_add(&c)?)?;
        let (p_v, r_v) = (vec_f64(&p)?, vec_f64(&r)?);
        let sum_p: f64 = p_v.iter().sum();
        energy = p_v.iter().zip(&r_v).map(|(p, r)| p * r).sum::<f64>() / (2.0 * s2_v)
            + 0.5 * d as f64 * s2_v.ln() * sum_p
            - gamma.ln() * sum_p
            - (1.0 - gamma).ln() * (m as f64 - sum_p);
        p_clamped = p.maximum(params.min_p)?;
        let w_v = w.to_dtype(DType::F64)?.to_vec2::<f64>()?;
        energy += 0.5
            * params.lambda
            * w_v
                .iter()
                .zip(evals)
                .map(|(row, &ev)| ev * row.iter().map(|v| v * v).sum::<f64>())
                .sum::<f64>();
        tecr = (energy - energy_old) / energy;
        // M-step: (U^T P U + lambda s2 K) W = U^T P (Y - X).
        w = em_m_step(&basis, params.lambda, &p_clamped, &y_minus_x, &s2)?;
        t = (x + basis_apply(&basis, &w)?)?;
        let v = (y - &t)?;
        let p_col = p_clamped.unsqueeze(1)?;
        s2 = (v.sqr()?.broadcast_mul(&p_col)?.sum_all()? / (p_clamped.sum_all()? * d as f64)?)?;
        let inliers = vec_f64(&p_clamped)?
            .iter()
            .filter(|&&v| v > params.theta)
            .count();
        gamma = (inliers as f64 / m as f64).clamp(GAMMA_CLAMP.0, GAMMA_CLAMP.1);
        passes += 1;
        iter += 1;
    }
    Ok(EmTensors {
        deformed: t,
        w,
        p: p_clamped,
        passes,
    })
}

fn scalar(t: &Tensor) -> candle_core::Result<f64> {
    t.to_dtype(DType::F64)?.to_scalar::<f64>()
}

fn vec_f64(t: &Tensor) -> candle_core::Result<Vec<f64>> {
    t.to_dtype(DType::F64)?.to_vec1::<f64>()
}
