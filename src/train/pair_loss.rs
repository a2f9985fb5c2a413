//! The unsupervised training loss of one shape pair (SPEC section 5): bijectivity and
//! orthogonality of the regularized fmaps, their coupling with the soft maps' fmaps, and the
//! PDC deformation loss from the unrolled EM.
//!
//! Naming follows the reference: X is the first shape of the pair, Y the second; `Cxy` is
//! `[k_y, k_x]` (coefficients on X to coefficients on Y), `Pxy` is `[n_x, n_y]` (rows are
//! distributions over Y).
//!
//! Cost: the regularized fmaps use the whole meshes (`Phi^+ F` is `O(n k C)`), but the soft
//! maps are `n_x x n_y` dense in the reference (25 M entries at 5k, and its products with the
//! bases are the largest cost of a step). With [`PairLossConfig::sample`] they are formed on a
//! random vertex subset of each shape instead, with two corrections that keep every term an
//! estimate of the full-resolution one: the spectral projection `Phi_y^+` on the subset uses
//! mass weights rescaled to the full area, and the EM's data term, which sums over points,
//! gets its regularizer `lambda` and the distance sum `D` rescaled by `m / n` and `n / m`.

use std::sync::Arc;

use candle_core::{D, Tensor};
use faer::Mat;

use super::dirichlet::dirichlet_energy;
use super::em_tensor::{normalize_points_tensor, pdc_em_tensor};
use super::matmul_op::matmul;
use super::softmap_pair_op::soft_maps_of_pair;
use super::solve_op::row_regularized_solve;
use crate::features::{FeatureError, InputKind, ShapeInputs, SparseCsr};
use crate::fmap::resolvent_mask;
use crate::pdc::{DeformLossKind, EmParams};
use crate::prepare::PreparedShape;

/// One training shape: network inputs plus the pair-loss basis, all constant f32 tensors.
#[derive(Debug, Clone)]
pub struct TrainShape {
    pub name: String,
    /// DiffusionNet inputs (128 eigenpairs, gradients, WKS).
    pub inputs: ShapeInputs,
    /// `[n, k]` fmap / EM basis (k = 200).
    pub evecs: Tensor,
    /// `[k, n]` `Phi^T M`.
    pub evecs_t_mass: Tensor,
    /// `[k]`
    pub evals: Vec<f64>,
    /// `[n]` lumped mass.
    pub mass: Vec<f64>,
    /// `[n, 3]` normalized positions.
    pub verts: Tensor,
    /// `[n, n]` cotangent stiffness matrix, for the Dirichlet term
    /// ([`PairLossConfig::w_dirichlet`]); `None` when built from parts.
    pub stiffness: Option<SparseCsr>,
}

impl TrainShape {
    /// From f64 parts: `evecs: [n, k]` row-major, `evals: [k]`, `mass: [n]`,
    /// `verts: [n, 3]` row-major; tensors in f32 (or `dtype`, f64 for gradient checks).
    pub fn from_parts(
        name: &str,
        inputs: ShapeInputs,
        evecs: &[f64],
        evals: &[f64],
        mass: &[f64],
        verts: &[f64],
        dtype: candle_core::DType,
    ) -> candle_core::Result<Self> {
        let (n, k) = (mass.len(), evals.len());
        if evecs.len() != n * k || verts.len() != n * 3 || inputs.n_vertices() != n {
            candle_core::bail!(
                "{name}: {} evecs values, {} vertex coordinates and {} network vertices for n = {n}, k = {k}",
                evecs.len(),
                verts.len(),
                inputs.n_vertices()
            );
        }
        let dev = candle_core::Device::Cpu;
        let evecs_t_mass: Vec<f64> = (0..k)
            .flat_map(|j| (0..n).map(move |i| evecs[i * k + j] * mass[i]))
            .collect();
        Ok(Self {
            name: name.to_string(),
            inputs,
            evecs: Tensor::from_slice(evecs, (n, k), &dev)?.to_dtype(dtype)?,
            evecs_t_mass: Tensor::from_vec(evecs_t_mass, (k, n), &dev)?.to_dtype(dtype)?,
            evals: evals.to_vec(),
            mass: mass.to_vec(),
            verts: Tensor::from_slice(verts, (n, 3), &dev)?.to_dtype(dtype)?,
            stiffness: None,
        })
    }

    /// From a prepared shape (prepared with gradients and at least `k` eigenpairs): the
    /// network gets the first `k_eig` eigenpairs and WKS, the pair loss the first `k`.
    pub fn from_prepared(
        name: &str,
        shape: &PreparedShape,
        k: usize,
        k_eig: usize,
        dtype: candle_core::DType,
    ) -> Result<Self, FeatureError> {
        Self::from_prepared_input(name, shape, k, k_eig, InputKind::Wks, dtype)
    }

    /// [`Self::from_prepared`] with network inputs of kind `input` (WKS `[n, 128]` or the
    /// normalized positions `[n, 3]`).
    pub fn from_prepared_input(
        name: &str,
        shape: &PreparedShape,
        k: usize,
        k_eig: usize,
        input: InputKind,
        dtype: candle_core::DType,
    ) -> Result<Self, FeatureError> {
        let n = shape.n_vertices();
        let b = &shape.basis;
        if b.k() < k.max(k_eig) {
            return Err(FeatureError::InvalidInput(format!(
                "{name}: {} eigenpairs, training needs {}",
                b.k(),
                k.max(k_eig)
            )));
        }
        let inputs = ShapeInputs::from_prepared_with_dtype(
            shape,
            k_eig,
            input,
            &candle_core::Device::Cpu,
            dtype,
        )?;
        let evecs: Vec<f64> = (0..n)
            .flat_map(|i| (0..k).map(move |j| b.evecs[(i, j)]))
            .collect();
        let verts: Vec<f64> = shape.mesh.positions.iter().flatten().copied().collect();
        let mut train = Self::from_parts(
            name,
            inputs,
            &evecs,
            &b.evals[..k],
            &shape.mass,
            &verts,
            dtype,
        )?;
        train.stiffness = Some(super::dirichlet::stiffness_of(shape)?);
        Ok(train)
    }

    pub fn n_vertices(&self) -> usize {
        self.mass.len()
    }
}

/// Which deformation loss to add (paper Table 3 ablations included).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeformMode {
    /// No deformation loss: the ULRSSM baseline.
    Off,
    /// `D x W` (the reference's `'full'`).
    Full,
    /// "W fixed to 1": `D` only (`'noP'`).
    WFixed,
    /// "D fixed to 1": `W` only (`'noOutlier'`).
    DFixed,
}

impl DeformMode {
    fn kind(self) -> Option<DeformLossKind> {
        match self {
            DeformMode::Off => None,
            DeformMode::Full => Some(DeformLossKind::Full),
            DeformMode::WFixed => Some(DeformLossKind::NoP),
            DeformMode::DFixed => Some(DeformLossKind::NoOutlier),
        }
    }
}

/// How the soft maps' vertices are drawn when [`PairLossConfig::sample`] is set.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SampleBy {
    /// Every vertex equally likely; the projector weighs each by its mass.
    #[default]
    Uniform,
    /// Vertices drawn with probability proportional to their mass (area; capped at 1), each
    /// then weighing its mass over that probability in the projector (`total mass / m` for
    /// most). On a mesh with uneven density the soft maps see the surface evenly instead of
    /// the dense parts more. The deformation loss's EM still scales its terms as for uniform
    /// samples (only the spectral losses were run with this).
    Area,
}

impl SampleBy {
    fn is_uniform(&self) -> bool {
        *self == SampleBy::Uniform
    }
}

/// Loss hyper-parameters; [`Default`] is the reference FAUST/SCAPE training config.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PairLossConfig {
    /// Eigenpairs of the fmaps and the EM (200).
    pub k: usize,
    /// Resolvent regularization weight (100) and exponent (0.5).
    pub fmap_lambda: f64,
    pub fmap_gamma: f64,
    /// Soft-map temperature (0.07).
    pub tau: f64,
    pub w_bij: f64,
    pub w_orth: f64,
    pub w_align: f64,
    pub deform: DeformMode,
    /// `lambda_deform` (2.0 for FAUST/SCAPE).
    pub deform_weight: f64,
    /// EM passes cap (the reference's MaxIter 20: at most 19 passes; 2 = a single pass).
    pub em_max_iter: usize,
    /// Vertices per shape for the soft maps and the EM; 0 = all.
    pub sample: usize,
    /// How those vertices are drawn. Left out of the serialized config when uniform, so the
    /// configs (and checkpoints) of runs from before the option still resume.
    #[serde(default, skip_serializing_if = "SampleBy::is_uniform")]
    pub sample_by: SampleBy,
    /// Weight of the Dirichlet energy of both soft maps ([`super::dirichlet`]; the reference's
    /// non-isometric test-time refinement: 5). 0: off, and left out of the serialized config.
    /// Needs every vertex in the soft maps (`sample` 0 or at least the vertex count).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub w_dirichlet: f64,
}

fn is_zero(w: &f64) -> bool {
    *w == 0.0
}

impl Default for PairLossConfig {
    fn default() -> Self {
        Self {
            k: crate::spectral::eigen::DEFAULT_K,
            fmap_lambda: 100.0,
            fmap_gamma: 0.5,
            tau: 0.07,
            w_bij: 1.0,
            w_orth: 1.0,
            w_align: 1.0,
            deform: DeformMode::Full,
            deform_weight: 2.0,
            em_max_iter: 20,
            sample: 0,
            sample_by: SampleBy::Uniform,
            w_dirichlet: 0.0,
        }
    }
}

/// The loss terms (scalar tensors, weighted) and their values.
#[derive(Debug, Clone)]
pub struct PairLoss {
    pub total: Tensor,
    pub values: LossValues,
}

/// Plain values of one step's loss terms, as logged.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossValues {
    pub total: f64,
    pub bij: f64,
    pub orth: f64,
    pub align: f64,
    /// 0 while the deformation loss is off (warm-up or [`DeformMode::Off`]).
    pub deform: f64,
    /// The weighted Dirichlet term (0 when off).
    #[serde(default)]
    pub dirichlet: f64,
    /// EM passes run (0 when the EM did not run).
    pub em_passes: usize,
    /// Sum of posteriors / number of points of the EM (fraction of inliers).
    pub inlier_fraction: f64,
}

fn sq_frobenius(t: &Tensor) -> candle_core::Result<Tensor> {
    t.sqr()?.sum_all()
}

/// `(||Cxy Cyx - I||^2 + ||Cyx Cxy - I||^2, ||Cxy^T Cxy - I||^2 + ||Cyx^T Cyx - I||^2)`:
/// SURFMNet's bijectivity and orthogonality terms (unweighted) of square `[k, k]` fmaps.
pub fn bijectivity_orthogonality(
    c_xy: &Tensor,
    c_yx: &Tensor,
) -> candle_core::Result<(Tensor, Tensor)> {
    let k = c_xy.dims2()?.0;
    let eye = Tensor::eye(k, c_xy.dtype(), c_xy.device())?;
    let bij = (sq_frobenius(&(c_xy.matmul(c_yx)? - &eye)?)?
        + sq_frobenius(&(c_yx.matmul(c_xy)? - &eye)?)?)?;
    let orth = (sq_frobenius(&(c_xy.t()?.matmul(c_xy)? - &eye)?)?
        + sq_frobenius(&(c_yx.t()?.matmul(c_yx)? - &eye)?)?)?;
    Ok((bij, orth))
}

/// The deformation loss on tensors: `D = scale * sum_i p_i |a_i - b_i|` with
/// `deformed = a: [m, 3]`, `y = b: [m, 3]`, `p: [m]`, and `W = (m - sum p) / sum p`, combined
/// as `kind` says (see [`crate::pdc::deform_loss`], the plain-number version) times `weight`.
/// `scale` is `n / m` when the EM ran on `m` of `n` vertices (1 otherwise).
pub fn deform_loss_tensor(
    deformed: &Tensor,
    y: &Tensor,
    p: &Tensor,
    kind: DeformLossKind,
    weight: f64,
    scale: f64,
) -> candle_core::Result<Tensor> {
    let m = p.dims1()? as f64;
    // sqrt with a floor: an exactly matched point would otherwise get an infinite gradient.
    let dist = ((deformed - y)?.sqr()?.sum(D::Minus1)? + 1e-12)?.sqrt()?;
    let d_sum = ((dist * p)?.sum_all()? * scale)?;
    let sum_p = p.sum_all()?;
    let outlier = ((sum_p.neg()? + m)? / &sum_p)?;
    let loss = match kind {
        DeformLossKind::Full => (d_sum * outlier)?,
        DeformLossKind::NoP => d_sum,
        DeformLossKind::NoOutlier => outlier,
    };
    loss * weight
}

/// Rows divided by `max(|row|, 1e-12)` (torch `F.normalize`).
fn l2_normalize_rows(f: &Tensor) -> candle_core::Result<Tensor> {
    let norm = f.sqr()?.sum_keepdim(1)?.sqrt()?.maximum(1e-12)?;
    f.broadcast_div(&norm)
}

fn index(idx: &[u32], dev: &candle_core::Device) -> candle_core::Result<Tensor> {
    Tensor::from_vec(idx.to_vec(), idx.len(), dev)
}

/// `Phi^T M` restricted to the sampled vertices `idx` as a quadrature of the integral over the
/// whole surface: `[k, idx.len()]`. Uniform samples keep their masses, rescaled to the total;
/// samples drawn by area (`m` requested) weigh their mass over their inclusion probability.
/// All vertices (`idx` of every vertex, e.g. `--sample 0`) give the exact `Phi^T M` either way.
pub fn projector_on(
    shape: &TrainShape,
    k: usize,
    idx: &[u32],
    by: SampleBy,
    m: usize,
) -> candle_core::Result<Tensor> {
    let dev = shape.evecs.device();
    let full = shape.evecs_t_mass.narrow(0, 0, k)?.contiguous()?;
    if idx.len() == shape.n_vertices() {
        return Ok(full);
    }
    let total: f64 = shape.mass.iter().sum();
    let ix = index(idx, dev)?;
    match by {
        SampleBy::Uniform => {
            let part: f64 = idx.iter().map(|&i| shape.mass[i as usize]).sum();
            full.index_select(&ix, 1)? * (total / part)
        }
        SampleBy::Area => {
            // Horvitz-Thompson: each sample weighs its mass over its inclusion probability,
            // `total / m` except for vertices heavy enough to be drawn for sure.
            let pi = super::sampling::inclusion_probabilities(&shape.mass, m);
            let w: Vec<f64> = idx
                .iter()
                .map(|&i| shape.mass[i as usize] / pi[i as usize].max(f64::MIN_POSITIVE))
                .collect();
            let phi = shape.evecs.narrow(1, 0, k)?.contiguous()?;
            let w = Tensor::from_vec(w, (1, idx.len()), dev)?.to_dtype(phi.dtype())?;
            phi.index_select(&ix, 0)?.t()?.broadcast_mul(&w)
        }
    }
}

/// The pair loss of `(x, y)` from their features `feat_x: [n_x, C]`, `feat_y: [n_y, C]`.
/// `sample_x`, `sample_y` are the vertices the soft maps and the EM use (all vertices when
/// [`PairLossConfig::sample`] is 0). `deform_active` is false during the warm-up
/// (`iter <= middle_iters`), when the EM's loss is discarded and the EM is not run at all.
#[allow(clippy::too_many_arguments)]
pub fn pair_loss(
    feat_x: &Tensor,
    feat_y: &Tensor,
    x: &TrainShape,
    y: &TrainShape,
    sample_x: &[u32],
    sample_y: &[u32],
    cfg: &PairLossConfig,
    deform_active: bool,
) -> candle_core::Result<PairLoss> {
    let k = cfg.k;
    if x.evals.len() < k || y.evals.len() < k {
        candle_core::bail!(
            "pair loss needs {k} eigenpairs; {} has {}, {} has {}",
            x.name,
            x.evals.len(),
            y.name,
            y.evals.len()
        );
    }
    let dev = feat_x.device();
    // contiguous(): index_select needs it when k is below the stored basis width.
    let (phi_x, phi_y) = (
        x.evecs.narrow(1, 0, k)?.contiguous()?,
        y.evecs.narrow(1, 0, k)?.contiguous()?,
    );
    let (plus_x, plus_y) = (
        x.evecs_t_mass.narrow(0, 0, k)?,
        y.evecs_t_mass.narrow(0, 0, k)?,
    );

    // Regularized fmaps from the raw features (SPEC 4), whole meshes.
    let a = matmul(&plus_x, feat_x)?; // [k, C]
    let b = matmul(&plus_y, feat_y)?; // [k, C]
    let mask = resolvent_mask(&x.evals[..k], &y.evals[..k], cfg.fmap_gamma); // [k_y, k_x]
    let lam = cfg.fmap_lambda;
    let d_xy = Arc::new(Mat::from_fn(k, k, |i, j| lam * mask[(i, j)]));
    let d_yx = Arc::new(Mat::from_fn(k, k, |i, j| lam * mask[(j, i)]));
    let c_xy = row_regularized_solve(&a.matmul(&a.t()?)?, &b.matmul(&a.t()?)?, d_xy)?;
    let c_yx = row_regularized_solve(&b.matmul(&b.t()?)?, &a.matmul(&b.t()?)?, d_yx)?;

    let (l_bij, l_orth) = bijectivity_orthogonality(&c_xy, &c_yx)?;

    // Soft maps on the sampled vertices.
    let (ix, iy) = (index(sample_x, dev)?, index(sample_y, dev)?);
    let fx = l2_normalize_rows(feat_x)?.index_select(&ix, 0)?;
    let fy = l2_normalize_rows(feat_y)?.index_select(&iy, 0)?;
    let inv_tau = 1.0 / cfg.tau;
    let phi_x_s = phi_x.index_select(&ix, 0)?; // [m_x, k]
    let phi_y_s = phi_y.index_select(&iy, 0)?; // [m_y, k]
    // Pxy acts on Phi_y and, for the EM, on verts_y: one pass over the soft map for both.
    let deform_kind = cfg.deform.kind().filter(|_| deform_active);
    let dirichlet = cfg.w_dirichlet != 0.0;
    let every = |idx: &[u32], n: usize| {
        idx.len() == n && idx.iter().enumerate().all(|(i, &v)| v as usize == i)
    };
    if dirichlet && !(every(sample_x, x.n_vertices()) && every(sample_y, y.n_vertices())) {
        candle_core::bail!(
            "the Dirichlet term needs every vertex in the soft maps ({} of {} and {} of {} \
             sampled): set sample to 0",
            sample_x.len(),
            x.n_vertices(),
            sample_y.len(),
            y.n_vertices()
        );
    }
    let v_y = if deform_kind.is_some() || dirichlet {
        Tensor::cat(&[&phi_y_s, &y.verts.index_select(&iy, 0)?], 1)? // [m_y, k + 3]
    } else {
        phi_y_s
    };
    let v_x = if dirichlet {
        Tensor::cat(&[&phi_x_s, &x.verts.index_select(&ix, 0)?], 1)? // [m_x, k + 3]
    } else {
        phi_x_s.clone()
    };
    // Pxy v_y: [m_x, k (+ 3)] and Pyx v_x: [m_y, k (+ 3)].
    let (pxy_v, pyx_v) = soft_maps_of_pair(&fx, &fy, &v_y, &v_x, inv_tau)?;
    let pyx_phi_x = pyx_v.narrow(1, 0, k)?;
    let c_xy_est = matmul(
        &projector_on(y, k, sample_y, cfg.sample_by, cfg.sample)?,
        &pyx_phi_x,
    )?;
    let c_yx_est = matmul(
        &projector_on(x, k, sample_x, cfg.sample_by, cfg.sample)?,
        &pxy_v.narrow(1, 0, k)?,
    )?;
    let l_align = (sq_frobenius(&(&c_xy - c_xy_est)?)? + sq_frobenius(&(&c_yx - c_yx_est)?)?)?;

    let l_bij = (l_bij * cfg.w_bij)?;
    let l_orth = (l_orth * cfg.w_orth)?;
    let l_align = (l_align * cfg.w_align)?;
    let mut total = ((&l_bij + &l_orth)? + &l_align)?;
    let mut values = LossValues {
        bij: value(&l_bij)?,
        orth: value(&l_orth)?,
        align: value(&l_align)?,
        ..Default::default()
    };

    if dirichlet {
        fn stiffness(s: &TrainShape) -> candle_core::Result<&SparseCsr> {
            s.stiffness.as_ref().ok_or_else(|| {
                candle_core::Error::Msg(format!(
                    "{}: no stiffness matrix for the Dirichlet term (built from parts)",
                    s.name
                ))
            })
        }
        // Every vertex in index order (checked above): the soft maps' rows are L's.
        let e_x = dirichlet_energy(&pxy_v.narrow(1, k, 3)?, stiffness(x)?)?;
        let e_y = dirichlet_energy(&pyx_v.narrow(1, k, 3)?, stiffness(y)?)?;
        let l_d = ((e_x + e_y)? * cfg.w_dirichlet)?;
        values.dirichlet = value(&l_d)?;
        total = (total + l_d)?;
    }

    if let Some(kind) = deform_kind {
        let (n_x, m_x) = (x.n_vertices() as f64, sample_x.len() as f64);
        // The EM in f64 (geometry precision): its thresholded gamma and 19 unrolled passes
        // turn f32 rounding into ~1e-3 relative changes of the loss.
        let f64 = candle_core::DType::F64;
        let pts_x = x.verts.index_select(&ix, 0)?.to_dtype(f64)?;
        let pulled = pxy_v.narrow(1, k, 3)?.to_dtype(f64)?; // Pxy verts_y, [m_x, 3]
        let (x_n, y_n) = (
            normalize_points_tensor(&pts_x)?,
            normalize_points_tensor(&pulled)?,
        );
        let params = EmParams {
            max_iter: cfg.em_max_iter,
            lambda: EmParams::default().lambda * m_x / n_x,
            ..EmParams::default()
        };
        let em = pdc_em_tensor(&x_n, &y_n, &phi_x_s.to_dtype(f64)?, &x.evals[..k], &params)?;
        let l_deform = deform_loss_tensor(
            &em.deformed,
            &y_n,
            &em.p,
            kind,
            cfg.deform_weight,
            n_x / m_x,
        )?
        .to_dtype(total.dtype())?;
        values.deform = value(&l_deform)?;
        values.em_passes = em.passes;
        values.inlier_fraction = value(&em.p.sum_all()?)? / m_x;
        total = (total + l_deform)?;
    }
    values.total = value(&total)?;
    Ok(PairLoss { total, values })
}

fn value(t: &Tensor) -> candle_core::Result<f64> {
    t.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()
}
