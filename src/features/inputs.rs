//! Per-shape DiffusionNet inputs: the truncated spectral basis, `evecs^T M`, the gradient
//! operators and the input features, as candle tensors (f32 for the network; f64 is
//! available for gradient checks).

use candle_core::{DType, Device, Tensor};

use super::FeatureError;
use super::sparse_op::SparseCsr;
use crate::prepare::PreparedShape;

/// Which per-vertex signal feeds the first linear layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputKind {
    /// Wave kernel signature `[n, 128]` (FAUST, SCAPE, DT4D checkpoints).
    Wks,
    /// Normalized vertex positions `[n, 3]` (SMAL checkpoint).
    Xyz,
}

/// Raw per-shape data in f64, row-major, before conversion to tensors.
#[derive(Debug, Clone)]
pub struct InputParts<'a> {
    /// `[k]`, ascending.
    pub evals: &'a [f64],
    /// `[n, k]` row-major, M-orthonormal columns.
    pub evecs: &'a [f64],
    /// `[n]` lumped mass.
    pub mass: &'a [f64],
    /// `[n, n]` each.
    pub grad_x: SparseCsr,
    pub grad_y: SparseCsr,
    /// `[n, c_in]` row-major.
    pub features: &'a [f64],
    pub in_channels: usize,
}

/// Everything DiffusionNet needs for one shape. Shapes are `n` vertices, `k` eigenpairs,
/// `c_in` input channels; all tensors have the same dtype and live on `device`.
#[derive(Debug, Clone)]
pub struct ShapeInputs {
    /// `[k]`
    pub evals: Tensor,
    /// `[n, k]`
    pub evecs: Tensor,
    /// `[k, n]` = `evecs^T diag(mass)`, formed in f64 once so the forward's projection is a
    /// single dense matmul.
    pub evecs_t_mass: Tensor,
    /// `[n]`
    pub mass: Tensor,
    /// `[n, n]` tangent-x / tangent-y parts of the complex gradient.
    pub grad_x: SparseCsr,
    pub grad_y: SparseCsr,
    /// `[n, c_in]`; replace with [`ShapeInputs::with_features`] (e.g. a `Var` for input
    /// gradients, or augmented xyz).
    pub features: Tensor,
}

impl ShapeInputs {
    /// Builds f32 tensors from f64 parts; checks every shape against `n = mass.len()`.
    pub fn new(parts: InputParts<'_>, device: &Device) -> Result<Self, FeatureError> {
        Self::new_with_dtype(parts, device, DType::F32)
    }

    /// [`ShapeInputs::new`] with tensors of `dtype` (F64 for finite-difference checks),
    /// converted straight from the f64 parts.
    pub fn new_with_dtype(
        parts: InputParts<'_>,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, FeatureError> {
        let n = parts.mass.len();
        let k = parts.evals.len();
        let bad = |m: String| Err(FeatureError::InvalidInput(m));
        if n == 0 || k == 0 {
            return bad(format!("empty shape (n {n}, k {k})"));
        }
        if parts.evecs.len() != n * k {
            return bad(format!(
                "evecs has {} values, expected n*k = {n}*{k}",
                parts.evecs.len()
            ));
        }
        if parts.features.len() != n * parts.in_channels {
            return bad(format!(
                "features has {} values, expected {n}*{}",
                parts.features.len(),
                parts.in_channels
            ));
        }
        for (name, g) in [("grad_x", &parts.grad_x), ("grad_y", &parts.grad_y)] {
            if g.shape() != (n, n) {
                return bad(format!("{name} is {:?}, expected [{n}, {n}]", g.shape()));
            }
        }
        let finite = |name: &str, v: &[f64]| match v.iter().any(|x| !x.is_finite()) {
            true => Err(FeatureError::InvalidInput(format!(
                "{name} has non-finite values"
            ))),
            false => Ok(()),
        };
        finite("evals", parts.evals)?;
        finite("evecs", parts.evecs)?;
        finite("mass", parts.mass)?;
        finite("features", parts.features)?;
        // evecs^T M, [k, n] row-major.
        let mut etm = vec![0f64; k * n];
        for i in 0..n {
            let m = parts.mass[i];
            for j in 0..k {
                etm[j * n + i] = parts.evecs[i * k + j] * m;
            }
        }
        let tensor = |v: &[f64], shape: &[usize]| {
            Tensor::from_slice(v, shape, device).and_then(|t| t.to_dtype(dtype))
        };
        Ok(Self {
            evals: tensor(parts.evals, &[k])?,
            evecs: tensor(parts.evecs, &[n, k])?,
            evecs_t_mass: tensor(&etm, &[k, n])?,
            mass: tensor(parts.mass, &[n])?,
            grad_x: parts.grad_x,
            grad_y: parts.grad_y,
            features: tensor(parts.features, &[n, parts.in_channels])?,
        })
    }

    /// Inputs from a prepared shape: the first `k_eig` eigenpairs (the reference uses 128),
    /// its gradient operators (the shape must have been prepared with `gradients: true`) and
    /// WKS `[n, n_energies]` or normalized xyz `[n, 3]`.
    pub fn from_prepared(
        shape: &PreparedShape,
        k_eig: usize,
        input: InputKind,
        device: &Device,
    ) -> Result<Self, FeatureError> {
        Self::from_prepared_with_dtype(shape, k_eig, input, device, DType::F32)
    }

    /// [`ShapeInputs::from_prepared`] with tensors of `dtype`.
    pub fn from_prepared_with_dtype(
        shape: &PreparedShape,
        k_eig: usize,
        input: InputKind,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, FeatureError> {
        let n = shape.n_vertices();
        let basis = &shape.basis;
        if k_eig == 0 || k_eig > basis.k() {
            return Err(FeatureError::InvalidInput(format!(
                "k_eig {k_eig} but the shape has {} eigenpairs",
                basis.k()
            )));
        }
        let grads = shape.gradients.as_ref().ok_or_else(|| {
            FeatureError::InvalidInput("shape was prepared without gradient operators".into())
        })?;
        if basis.evecs.nrows() != n || shape.mass.len() != n {
            return Err(FeatureError::InvalidInput(format!(
                "basis has {} rows and mass {} entries for {n} vertices",
                basis.evecs.nrows(),
                shape.mass.len()
            )));
        }
        let mut evecs = Vec::with_capacity(n * k_eig);
        for i in 0..n {
            evecs.extend((0..k_eig).map(|j| basis.evecs[(i, j)]));
        }
        let (features, in_channels) = match input {
            InputKind::Wks => {
                let w = &shape.wks;
                if w.nrows() != n {
                    return Err(FeatureError::InvalidInput(format!(
                        "WKS has {} rows for {n} vertices",
                        w.nrows()
                    )));
                }
                let mut f = Vec::with_capacity(n * w.ncols());
                for i in 0..n {
                    f.extend((0..w.ncols()).map(|j| w[(i, j)]));
                }
                (f, w.ncols())
            }
            InputKind::Xyz => (shape.mesh.positions.iter().flatten().copied().collect(), 3),
        };
        Self::new_with_dtype(
            InputParts {
                evals: &basis.evals[..k_eig],
                evecs: &evecs,
                mass: &shape.mass,
                grad_x: SparseCsr::from_faer(grads.grad_x.as_ref())?,
                grad_y: SparseCsr::from_faer(grads.grad_y.as_ref())?,
                features: &features,
                in_channels,
            },
            device,
            dtype,
        )
    }

    /// Number of vertices.
    pub fn n_vertices(&self) -> usize {
        self.mass.dims()[0]
    }

    /// Number of eigenpairs.
    pub fn k_eig(&self) -> usize {
        self.evals.dims()[0]
    }

    /// The same inputs with another feature tensor `[n, c_in]`.
    pub fn with_features(mut self, features: Tensor) -> Result<Self, FeatureError> {
        let (n, _) = features.dims2()?;
        if n != self.n_vertices() {
            return Err(FeatureError::InvalidInput(format!(
                "features have {n} rows for {} vertices",
                self.n_vertices()
            )));
        }
        self.features = features;
        Ok(self)
    }

    /// All dense tensors cast to `dtype` (f64 for finite-difference checks). The sparse
    /// operators keep both precisions already.
    pub fn to_dtype(&self, dtype: DType) -> Result<Self, FeatureError> {
        Ok(Self {
            evals: self.evals.to_dtype(dtype)?,
            evecs: self.evecs.to_dtype(dtype)?,
            evecs_t_mass: self.evecs_t_mass.to_dtype(dtype)?,
            mass: self.mass.to_dtype(dtype)?,
            grad_x: self.grad_x.clone(),
            grad_y: self.grad_y.clone(),
            features: self.features.to_dtype(dtype)?,
        })
    }
}
