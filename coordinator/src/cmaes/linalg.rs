//! The few dense kernels CMA-ES needs at n ~ 1000, on faer (sequential, so results are
//! bit-identical run to run): products of nalgebra matrices without copies, and the symmetric
//! eigendecomposition (nalgebra's own eigensolver is far too slow at this size).

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::{Accum, MatMut, MatRef, Par, Side};
use nalgebra::{DMatrix, DVector};

fn view(m: &DMatrix<f64>) -> MatRef<'_, f64> {
    MatRef::from_column_major_slice(m.as_slice(), m.nrows(), m.ncols())
}

fn view_mut(m: &mut DMatrix<f64>) -> MatMut<'_, f64> {
    let (r, c) = (m.nrows(), m.ncols());
    MatMut::from_column_major_slice_mut(m.as_mut_slice(), r, c)
}

/// dst = a * b (dst is overwritten).
pub fn mul_into(dst: &mut DMatrix<f64>, a: &DMatrix<f64>, b: &DMatrix<f64>) {
    matmul(
        view_mut(dst),
        Accum::Replace,
        view(a),
        view(b),
        1.0,
        Par::Seq,
    );
}

/// The lower triangle (diagonal included) of dst += alpha * a * b^T; the upper one is left as
/// is. For the symmetric rank-mu update this halves the work: C is only read through its lower
/// triangle (the eigensolver, the diagonal) and is symmetrised before each decomposition.
pub fn add_mul_transposed_lower(
    dst: &mut DMatrix<f64>,
    alpha: f64,
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
) {
    triangular::matmul(
        view_mut(dst),
        BlockStructure::TriangularLower,
        Accum::Add,
        view(a),
        BlockStructure::Rectangular,
        view(b).transpose(),
        BlockStructure::Rectangular,
        alpha,
        Par::Seq,
    );
}

/// Eigendecomposition of the symmetric matrix `c` (only its lower triangle is read):
/// returns (eigenvectors as columns, eigenvalues), eigenvalues in nondecreasing order.
pub fn symmetric_eigen(c: &DMatrix<f64>) -> Result<(DMatrix<f64>, DVector<f64>), String> {
    let evd = view(c)
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| format!("eigendecomposition did not converge: {e:?}"))?;
    let n = c.nrows();
    let u = evd.U();
    let s = evd.S();
    let vectors = DMatrix::from_fn(n, n, |i, j| u[(i, j)]);
    let values = DVector::from_fn(n, |i, _| s[i]);
    Ok((vectors, values))
}
