//! Per-shape preparation: bytes -> validated, normalized mesh -> operators, eigenbasis,
//! gradient operators and WKS. One code path for the CLI, evaluation, training and the server.

use std::sync::{Arc, OnceLock};

use faer::Mat;
use faer::sparse::SparseColMat;
use thiserror::Error;

use crate::axiomatic::fmap_energy::ReducedOperators;
use crate::cancel::CancelFlag;
use crate::mesh::{
    MeshError, MeshReport, Normalization, ReadInfo, ReadLimits, TriMesh, read_mesh, try_normalize,
    validate,
};
use crate::spectral::SpectralError;
use crate::spectral::descriptors::{WksParams, wks};
use crate::spectral::eigen::{EigenParams, Eigenbasis, eigenbasis};
use crate::spectral::frames::{Frame, tangent_frames};
use crate::spectral::gradient::{GradientOperators, gradient_operators};
use crate::spectral::laplacian::{cotan_laplacian, lumped_mass};
use crate::timing::Timings;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum PrepareError {
    #[error(transparent)]
    Mesh(#[from] MeshError),
    #[error(transparent)]
    Spectral(#[from] SpectralError),
}

/// What to compute for a shape. Defaults follow the reference: k = 200 eigenpairs for maps and
/// the EM, the first 128 of them for WKS and DiffusionNet.
#[derive(Clone, Debug)]
pub struct PrepareParams {
    pub eigen: EigenParams,
    /// Eigenpairs used for descriptors (WKS) and DiffusionNet: the first `k_descriptor`.
    pub k_descriptor: usize,
    pub wks: WksParams,
    /// Build DiffusionNet's tangent frames and gradient operators.
    pub gradients: bool,
    pub limits: ReadLimits,
}

impl Default for PrepareParams {
    fn default() -> Self {
        Self {
            eigen: EigenParams::default(),
            k_descriptor: 128,
            wks: WksParams::default(),
            gradients: true,
            limits: ReadLimits::default(),
        }
    }
}

/// Everything per-shape that matching needs. All geometry is in the normalized frame
/// (centred at the vertex mean, unit total area); `normalization` maps back to caller units.
#[derive(Clone, Debug)]
pub struct PreparedShape {
    /// Normalized mesh, the caller's vertex order and count.
    pub mesh: TriMesh,
    pub normalization: Normalization,
    pub report: MeshReport,
    /// Lumped mass `[n]`.
    pub mass: Vec<f64>,
    /// Cotangent Laplacian `[n, n]`.
    pub laplacian: SparseColMat<usize, f64>,
    pub basis: Eigenbasis,
    /// `[n, 3, 3]` rows (basisX, basisY, normal) and gradient operators, when requested.
    pub frames: Option<Vec<Frame>>,
    pub gradients: Option<GradientOperators>,
    /// WKS descriptors `[n, n_energies]` from the first `k_descriptor` eigenpairs.
    pub wks: Mat<f64>,
    pub timings: Timings,
    /// The axiomatic method's per-shape oriented-fmap operators, computed on first use and
    /// kept with the shape (a cached template pays for them once, not once per pair).
    pub axiomatic_operators: OnceLock<Arc<ReducedOperators>>,
}

impl PreparedShape {
    pub fn n_vertices(&self) -> usize {
        self.mesh.n_vertices()
    }
}

/// Reads, validates and prepares a mesh given as bytes (format sniffed from content, the
/// name only breaks ties).
pub fn prepare_bytes(
    bytes: &[u8],
    name_hint: Option<&str>,
    params: &PrepareParams,
    cancel: &CancelFlag,
) -> Result<PreparedShape, PrepareError> {
    let mut timings = Timings::new();
    let (mesh, info) = timings.time("read", || read_mesh(bytes, name_hint, &params.limits))?;
    let mut shape = prepare_mesh(mesh, &info, params, cancel)?;
    timings.extend(&shape.timings);
    shape.timings = timings;
    Ok(shape)
}

/// Validates, normalizes and prepares an in-memory mesh.
pub fn prepare_mesh(
    mesh: TriMesh,
    info: &ReadInfo,
    params: &PrepareParams,
    cancel: &CancelFlag,
) -> Result<PreparedShape, PrepareError> {
    prepare_mesh_with_basis(mesh, info, params, |laplacian, mass| {
        eigenbasis(laplacian, mass, &params.eigen, cancel)
    })
}

/// [`prepare_mesh`] with the eigenbasis supplied by `basis` (given the Laplacian and the mass
/// of the normalized mesh): the eigensolver, or a cache that stored a basis computed earlier.
pub fn prepare_mesh_with_basis(
    mesh: TriMesh,
    info: &ReadInfo,
    params: &PrepareParams,
    basis: impl FnOnce(&SparseColMat<usize, f64>, &[f64]) -> Result<Eigenbasis, SpectralError>,
) -> Result<PreparedShape, PrepareError> {
    let mut timings = Timings::new();
    let (mesh, report) = timings.time("validate", || validate(mesh, info))?;
    let (mesh, normalization) = timings.time("normalize", || try_normalize(&mesh))?;
    let (laplacian, mass) = timings.time("operators", || {
        cotan_laplacian(&mesh).map(|l| (l, lumped_mass(&mesh)))
    })?;
    let basis = timings.time("eigenbasis", || basis(&laplacian, &mass))?;
    let (frames, gradients) = if params.gradients {
        let (frames, grads) = timings.time("gradients", || {
            let frames = tangent_frames(&mesh);
            gradient_operators(&mesh, &frames, &laplacian).map(|g| (frames, g))
        })?;
        (Some(frames), Some(grads))
    } else {
        (None, None)
    };
    let kd = params.k_descriptor.min(basis.k());
    let wks = timings.time("wks", || {
        wks(
            &basis.evals[..kd],
            basis.evecs.as_ref().subcols(0, kd),
            &mass,
            &params.wks,
        )
    })?;
    Ok(PreparedShape {
        mesh,
        normalization,
        report,
        mass,
        laplacian,
        basis,
        frames,
        gradients,
        wks,
        timings,
        axiomatic_operators: OnceLock::new(),
    })
}
