//! Per-shape preparation: bytes -> validated, normalized mesh -> operators, eigenbasis,
//! gradient operators and WKS. One code path for the CLI, evaluation, training and the server.

use std::sync::Arc;

use faer::Mat;
use faer::sparse::SparseColMat;
use thiserror::Error;

use crate::cancel::CancelFlag;
use crate::mesh::components::{Components, UNREFERENCED, main_part};
use crate::mesh::denoise::{DenoiseParams, denoise, roughness_deg};
use crate::mesh::holes::{HoleFillParams, fill_holes};
use crate::mesh::normalize::try_normalization;
use crate::mesh::{
    MeshError, MeshReport, Normalization, ReadInfo, ReadLimits, TriMesh, read_mesh,
    validate_components,
};
use crate::spectral::SpectralError;
use crate::spectral::descriptors::{WksParams, wks};
use crate::spectral::eigen::{EigenParams, Eigenbasis, eigenbasis};
use crate::spectral::frames::{Frame, tangent_frames};
use crate::spectral::gradient::{GradientOperators, gradient_operators};
use crate::spectral::laplacian::{cotan_laplacian, lumped_mass};
use crate::timing::Timings;

pub mod memo;

pub use memo::ShapeMemo;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum PrepareError {
    #[error(transparent)]
    Mesh(#[from] MeshError),
    #[error(transparent)]
    Spectral(#[from] SpectralError),
    #[error(
        "the largest connected component has {main_vertices} vertices ({area_percent:.1} % of \
         the area, {components} components in all), too few for {requested} eigenpairs: send a \
         mesh whose main surface has at least {requested} vertices, or ask for a smaller k"
    )]
    MainPartTooSmall {
        main_vertices: usize,
        area_percent: f64,
        components: usize,
        requested: usize,
    },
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
    /// Close the main part's short holes before computing operators ([`crate::mesh::holes`]);
    /// `None` keeps every boundary open (training, whose truth indexes the prepared vertices).
    pub fill_holes: Option<HoleFillParams>,
    /// Smooth the main part's positions when it is rough (noisy scans) before computing
    /// operators ([`crate::mesh::denoise`]); `None` takes positions as given.
    pub denoise: Option<DenoiseParams>,
    pub limits: ReadLimits,
}

impl Default for PrepareParams {
    fn default() -> Self {
        Self {
            eigen: EigenParams::default(),
            k_descriptor: 128,
            wks: WksParams::default(),
            gradients: true,
            fill_holes: Some(HoleFillParams::default()),
            denoise: Some(DenoiseParams::default()),
            limits: ReadLimits::default(),
        }
    }
}

/// Everything per-shape that matching needs. All geometry is in the normalized frame of the
/// main part (centred at its vertex mean, unit area); `normalization` maps back to caller units.
///
/// A mesh of one closed surface is its own main part. For a mesh of several connected
/// components (or with vertices to weld, see [`crate::mesh::components`]), `mesh` and every
/// operator hold the main part only, and `parts` the whole input and the vertex maps between the
/// two; `assemble::match_inputs` matches the main parts and carries the other components along.
/// When holes were filled, `mesh` is the main part followed by the patches' vertices
/// ([`InputParts::patch_vertices`]), which no input vertex maps to.
#[derive(Clone, Debug)]
pub struct PreparedShape {
    /// Normalized main part; for a one-surface input, the caller's vertex order and count.
    pub mesh: TriMesh,
    /// The whole input when it is more than its main part; `None` when `mesh` is the input.
    pub parts: Option<Arc<InputParts>>,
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
    /// What methods derive from the shape on first use and keep with it (a cached template
    /// pays for them once, not once per pair); see [`ShapeMemo`].
    pub memo: ShapeMemo,
}

/// The whole input of a shape whose main part is not all of it.
#[derive(Clone, Debug, PartialEq)]
pub struct InputParts {
    /// The input mesh in the main part's normalized frame: the caller's vertex order and count,
    /// every component, faces as validated.
    pub mesh: TriMesh,
    /// `[n_main]`: the input vertex of each main-part vertex; for a hole patch's vertex, the
    /// input vertex on the hole's rim it was sampled from.
    pub input_from_main: Vec<u32>,
    /// The last `patch_vertices` main-part vertices are hole patches' ([`crate::mesh::holes`]).
    pub patch_vertices: usize,
    /// `[n_input]`: the main-part vertex of each input vertex ([`UNREFERENCED`] off the main
    /// part).
    pub main_from_input: Vec<u32>,
    /// `[n_input]`: the component of each input vertex (0: main, by decreasing area;
    /// [`UNREFERENCED`] for a vertex no face uses).
    pub component_of: Vec<u32>,
}

impl PreparedShape {
    /// Vertices of the main part (the rows of every operator).
    pub fn n_vertices(&self) -> usize {
        self.mesh.n_vertices()
    }

    /// Main-part vertices added by hole patches (the last ones of `mesh`).
    pub fn n_patch_vertices(&self) -> usize {
        self.parts.as_ref().map_or(0, |p| p.patch_vertices)
    }

    /// Main-part vertices that are the caller's own (all but the patches').
    pub fn n_surface_vertices(&self) -> usize {
        self.n_vertices() - self.n_patch_vertices()
    }

    /// Whether main-part vertex `m` belongs to a hole patch.
    pub fn is_patch_vertex(&self, m: usize) -> bool {
        m >= self.n_surface_vertices() && m < self.n_vertices()
    }

    /// Vertices of the caller's input (the length of every per-vertex result).
    pub fn n_input_vertices(&self) -> usize {
        self.input_mesh().n_vertices()
    }

    /// The caller's input mesh in the normalized frame (all components).
    pub fn input_mesh(&self) -> &TriMesh {
        self.parts.as_ref().map_or(&self.mesh, |p| &p.mesh)
    }

    /// The main-part vertex of input vertex `i`, if it is on the main part.
    pub fn main_from_input(&self, i: usize) -> Option<usize> {
        match &self.parts {
            None => (i < self.mesh.n_vertices()).then_some(i),
            Some(p) => p
                .main_from_input
                .get(i)
                .filter(|&&m| m != UNREFERENCED)
                .map(|&m| m as usize),
        }
    }

    /// The input vertex of main-part vertex `m`.
    pub fn input_from_main(&self, m: usize) -> usize {
        match &self.parts {
            None => m,
            Some(p) => p.input_from_main.get(m).map_or(m, |&i| i as usize),
        }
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
    let (mesh, report, components) =
        timings.time("validate", || validate_components(mesh, info))?;
    let (mut mesh, normalization, parts, counts) = timings.time("normalize", || {
        split_and_normalize(mesh, &components, params.fill_holes.as_ref())
    })?;
    let mut report = report;
    match &params.denoise {
        Some(p) => {
            let done = timings.time("denoise", || denoise(&mut mesh, p));
            report.roughness_deg = done.roughness_before_deg;
            report.denoise_iterations = done.iterations;
        }
        None => report.roughness_deg = roughness_deg(&mesh),
    }
    report.faces_reoriented = counts.faces_reoriented;
    report.holes_filled = counts.holes_filled;
    report.hole_patch_vertices = counts.patch_vertices;
    if parts.is_some() && mesh.n_vertices() < params.eigen.k {
        return Err(PrepareError::MainPartTooSmall {
            main_vertices: mesh.n_vertices(),
            area_percent: 100.0 * components.summaries.first().map_or(0.0, |c| c.area_share),
            components: components.summaries.len(),
            requested: params.eigen.k,
        });
    }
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
        memo: ShapeMemo::default(),
        parts,
    })
}

/// The normalized main part, its normalization, the whole input when it is more than its main
/// part, and what was changed besides splitting.
type MainPart = (
    TriMesh,
    Normalization,
    Option<Arc<InputParts>>,
    MainPartCounts,
);

/// What [`split_and_normalize`] changed besides splitting.
struct MainPartCounts {
    faces_reoriented: usize,
    holes_filled: usize,
    patch_vertices: usize,
}

/// The normalized main part (consistently oriented, short holes filled), its normalization and,
/// for an input that is more than its main part, the whole input in the same frame. The
/// normalization is the filled main part's, so a scan with holes gets the scale of the surface
/// it came from. `O(n)` beyond [`crate::mesh::components`], orientation and hole search.
fn split_and_normalize(
    mesh: TriMesh,
    components: &Components,
    fill: Option<&HoleFillParams>,
) -> Result<MainPart, MeshError> {
    // (main part, maps between it and the input) or the input itself when it is its main part.
    let (mut main, split) = if components.is_trivial() {
        (mesh, None)
    } else {
        let main = main_part(&mesh, components);
        (
            main.mesh,
            Some((mesh, main.input_from_main, main.main_from_input)),
        )
    };
    let faces_reoriented = crate::mesh::orient::orient_consistently(&mut main);
    let filled = fill.and_then(|p| fill_holes(&main, p));
    let mut counts = MainPartCounts {
        faces_reoriented,
        holes_filled: 0,
        patch_vertices: 0,
    };
    let Some(filled) = filled else {
        let normalization = try_normalization(&main)?;
        let parts = split.map(|(input, input_from_main, main_from_input)| {
            Arc::new(InputParts {
                mesh: normalization.apply(&input),
                input_from_main,
                patch_vertices: 0,
                main_from_input,
                component_of: components.component_of.clone(),
            })
        });
        return Ok((normalization.apply(&main), normalization, parts, counts));
    };
    counts.holes_filled = filled.holes_filled;
    counts.patch_vertices = filled.loop_vertex_of_patch.len();
    let (input, mut input_from_main, main_from_input) = match split {
        Some(s) => s,
        None => {
            let n = main.n_vertices() as u32;
            (main, (0..n).collect(), (0..n).collect())
        }
    };
    // A patch vertex reads back as the rim vertex it was sampled from (an input index).
    let rim: Vec<u32> = filled
        .loop_vertex_of_patch
        .iter()
        .map(|&m| input_from_main.get(m as usize).copied().unwrap_or(m))
        .collect();
    input_from_main.extend(rim);
    let normalization = try_normalization(&filled.mesh)?;
    let parts = InputParts {
        mesh: normalization.apply(&input),
        input_from_main,
        patch_vertices: counts.patch_vertices,
        main_from_input,
        component_of: components.component_of.clone(),
    };
    Ok((
        normalization.apply(&filled.mesh),
        normalization,
        Some(Arc::new(parts)),
        counts,
    ))
}
