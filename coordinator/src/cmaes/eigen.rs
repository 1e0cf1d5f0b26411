//! The eigendecomposition C = B diag(D^2) B^T, and when the run takes it on a background thread.
//!
//! For large n a decomposition takes longer than a generation (about 0.3 s at n = 1155), so it
//! runs beside the run and is swapped in a fixed number of generations after it started
//! ([`swap_delay`]), however fast the thread is: the run never depends on timing. Until then the
//! previous B and D stay in use, consistently for sampling and for the evolution paths.

use super::CmaError;
use super::linalg;
use nalgebra::{DMatrix, DVector};

/// From this dimension on the dense work runs in the background (below, it costs less than
/// starting a thread).
pub const BACKGROUND_MIN_N: usize = 256;

/// B (eigenvectors as columns) and D (square roots of the eigenvalues).
pub type Factors = (DMatrix<f64>, DVector<f64>);

/// A decomposition and the diagonal of the C it decomposed, C's own numbers (the run's kept
/// copy of the diagonal is reset to them when the decomposition is swapped in).
pub type Decomposed = (Factors, DVector<f64>);

/// Generations between starting a background decomposition and using it: a quarter of the gap
/// between decompositions (at n = 1155, lambda = 64: 54 of 219), so that even 10 ms
/// generations leave the thread time to finish.
pub fn swap_delay(eigen_gap: u64) -> u64 {
    (eigen_gap / 4).max(1)
}

/// B and D from C's lower triangle, eigenvalues floored below the condition bound so that the
/// ConditionNumber criterion fires before sqrt could fail.
pub fn decompose(c: &DMatrix<f64>, max_condition: f64) -> Result<Factors, CmaError> {
    let (vectors, values) = linalg::symmetric_eigen(c).map_err(CmaError::Numerical)?;
    let top = values.max();
    if !(top.is_finite() && top > 0.0) {
        return Err(CmaError::Numerical(format!(
            "covariance matrix lost positive definiteness (largest eigenvalue {top})"
        )));
    }
    let floor = top / (max_condition.max(1.0) * 1e2);
    Ok((vectors, values.map(|v| v.max(floor).sqrt())))
}
