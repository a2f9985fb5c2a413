//! A thin owner of faer's sparse Cholesky factorization with explicit parallelism, so that a
//! worker's thread budget is respected (faer's convenience API uses global parallelism).

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::SparseColMat;
use faer::sparse::linalg::cholesky::{
    CholeskySymbolicParams, LltRef, SymbolicCholesky, SymmetricOrdering,
    factorize_symbolic_cholesky,
};
use faer::{Conj, MatMut, Par, Side};

use std::sync::Arc;

use super::SpectralError;

/// `A = L L^T` for a sparse symmetric positive definite `A: [n, n]` (lower triangle read).
pub struct SpdFactor {
    symbolic: Arc<SymbolicCholesky<usize>>,
    values: Vec<f64>,
}

impl std::fmt::Debug for SpdFactor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SpdFactor")
            .field("n", &self.symbolic.nrows())
            .field("len_val", &self.values.len())
            .finish()
    }
}

impl SpdFactor {
    /// Factors `a`; fails with [`SpectralError::Factorization`] if it is not numerically SPD.
    pub fn new(a: &SparseColMat<usize, f64>, par: Par) -> Result<Self, SpectralError> {
        Self::with_symbolic(&Self::symbolic_of(a)?, a, par)
    }

    /// The symbolic analysis (fill-reducing ordering) of `a`'s pattern, shareable by every
    /// matrix with the same pattern.
    pub fn symbolic_of(
        a: &SparseColMat<usize, f64>,
    ) -> Result<Arc<SymbolicCholesky<usize>>, SpectralError> {
        factorize_symbolic_cholesky(
            a.symbolic(),
            Side::Lower,
            SymmetricOrdering::Amd,
            CholeskySymbolicParams::default(),
        )
        .map(Arc::new)
        .map_err(|e| SpectralError::Factorization(format!("symbolic: {e:?}")))
    }

    /// Factors `a` reusing a symbolic analysis of its pattern (see [`Self::symbolic_of`]).
    pub fn with_symbolic(
        symbolic: &Arc<SymbolicCholesky<usize>>,
        a: &SparseColMat<usize, f64>,
        par: Par,
    ) -> Result<Self, SpectralError> {
        let mut values = Vec::new();
        values
            .try_reserve_exact(symbolic.len_val())
            .map_err(|_| SpectralError::Factorization("out of memory for the factor".into()))?;
        values.resize(symbolic.len_val(), 0.0);
        let mut mem = MemBuffer::try_new(
            symbolic.factorize_numeric_llt_scratch::<f64>(par, Default::default()),
        )
        .map_err(|_| SpectralError::Factorization("out of memory for scratch".into()))?;
        symbolic
            .factorize_numeric_llt(
                &mut values,
                a.as_ref(),
                Side::Lower,
                LltRegularization::default(),
                par,
                MemStack::new(&mut mem),
                Default::default(),
            )
            .map_err(|e| SpectralError::Factorization(format!("numeric: {e:?}")))?;
        Ok(Self {
            symbolic: symbolic.clone(),
            values,
        })
    }

    pub fn n(&self) -> usize {
        self.symbolic.nrows()
    }

    /// Number of stored entries of the factor.
    pub fn factor_len(&self) -> usize {
        self.values.len()
    }

    /// Solves `A X = B` in place: `rhs: [n, n_rhs]` holds `B` on entry and `X` on exit.
    pub fn solve_in_place(&self, rhs: MatMut<'_, f64>, par: Par) {
        let mut mem = MemBuffer::new(
            self.symbolic
                .solve_in_place_scratch::<f64>(rhs.ncols(), par),
        );
        LltRef::new(&self.symbolic, &self.values).solve_in_place_with_conj(
            Conj::No,
            rhs,
            par,
            MemStack::new(&mut mem),
        );
    }
}
