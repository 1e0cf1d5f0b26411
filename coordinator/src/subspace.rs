//! Searching a linear subspace: CMA-ES evolves `theta` (k numbers) and the workers are sent
//! `x = B theta` (n numbers), where `B`'s k columns are orthonormal.
//!
//! # Why
//!
//! Where the fitness does not care about a direction, CMA-ES's mean walks along it at random
//! (the drift of [`crate::cmaes::Drift`]), and the walk grows with the dimension. A caller who
//! knows which directions can matter (for a linear controller: the directions its inputs vary
//! along) can leave the rest out of the search altogether; the workers still receive full
//! vectors and never learn a subspace was involved.
//!
//! Orthonormal columns keep lengths: `|B theta| = |theta|`, so a step size, a weight decay on
//! `|x|^2` or a drift measured in theta means the same in x.

use crate::cmaes::linalg;
use anyhow::{Result, anyhow, ensure};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

/// `k` orthonormal vectors of length `n`: the subspace `x = B theta` that a run searches.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Subspace {
    /// The columns of `B`, each of the workers' dimension.
    columns: Vec<Vec<f64>>,
}

/// How far from orthonormal the columns may be (rounding in a JSON round trip is far below).
const TOLERANCE: f64 = 1e-6;

impl Subspace {
    /// The subspace spanned by `columns`, which must be non-empty, of one length, finite and
    /// orthonormal (within 1e-6).
    pub fn new(columns: Vec<Vec<f64>>) -> Result<Subspace> {
        let s = Subspace { columns };
        s.validate()?;
        Ok(s)
    }

    /// Checks what [`Subspace::new`] checks, for a subspace read from a file or a checkpoint.
    pub fn validate(&self) -> Result<()> {
        ensure!(
            !self.columns.is_empty(),
            "a subspace needs at least one column"
        );
        let n = self.columns[0].len();
        ensure!(n > 0, "subspace columns are empty");
        ensure!(
            self.columns.len() <= n,
            "a subspace of {n} numbers cannot have {} orthonormal columns",
            self.columns.len()
        );
        for (j, c) in self.columns.iter().enumerate() {
            ensure!(
                c.len() == n,
                "subspace column {j} has {} numbers, column 0 has {n}",
                c.len()
            );
            ensure!(
                c.iter().all(|v| v.is_finite()),
                "subspace column {j} has a number that is not finite"
            );
        }
        for i in 0..self.columns.len() {
            for j in 0..=i {
                let dot: f64 = self.columns[i]
                    .iter()
                    .zip(&self.columns[j])
                    .map(|(a, b)| a * b)
                    .sum();
                let want = if i == j { 1.0 } else { 0.0 };
                ensure!(
                    (dot - want).abs() <= TOLERANCE,
                    "subspace columns {j} and {i} are not orthonormal (dot product {dot})"
                );
            }
        }
        Ok(())
    }

    /// k: the dimension CMA-ES searches.
    pub fn search_dimension(&self) -> usize {
        self.columns.len()
    }

    /// n: the dimension of the vectors workers receive.
    pub fn full_dimension(&self) -> usize {
        self.columns[0].len()
    }

    /// `B theta`.
    pub fn expand(&self, theta: &[f64]) -> Vec<f64> {
        debug_assert_eq!(theta.len(), self.columns.len());
        let mut x = vec![0.0; self.full_dimension()];
        for (t, c) in theta.iter().zip(&self.columns) {
            for (xi, ci) in x.iter_mut().zip(c) {
                *xi += t * ci;
            }
        }
        x
    }

    /// `B^T x`: the coordinates of x's projection onto the subspace.
    pub fn project(&self, x: &[f64]) -> Vec<f64> {
        self.columns
            .iter()
            .map(|c| c.iter().zip(x).map(|(a, b)| a * b).sum())
            .collect()
    }
}

/// The `k` directions a covariance varies most along (its top eigenvectors, unit length,
/// largest first) and the share of its trace they hold. `covariance` is `n x n` row-major and
/// symmetric (only its lower triangle is read).
pub fn principal_directions(
    covariance: &[f64],
    n: usize,
    k: usize,
) -> Result<(Vec<Vec<f64>>, f64)> {
    ensure!(
        covariance.len() == n * n,
        "a covariance of {n} x {n} needs {} numbers, not {}",
        n * n,
        covariance.len()
    );
    ensure!((1..=n).contains(&k), "cannot keep {k} of {n} directions");
    ensure!(
        covariance.iter().all(|v| v.is_finite()),
        "the covariance has a number that is not finite"
    );
    let c = DMatrix::from_fn(n, n, |i, j| covariance[i.max(j) * n + i.min(j)]);
    let (vectors, values) = linalg::symmetric_eigen(&c).map_err(|e| anyhow!(e))?;
    let total: f64 = values.iter().map(|v| v.max(0.0)).sum();
    ensure!(total > 0.0, "the covariance is zero: the inputs never vary");
    // Eigenvalues come in nondecreasing order: the last k are the largest.
    let top: Vec<usize> = (n - k..n).rev().collect();
    let kept: f64 = top.iter().map(|&j| values[j].max(0.0)).sum();
    let directions = top
        .iter()
        .map(|&j| {
            let mut u: Vec<f64> = vectors.column(j).iter().copied().collect();
            // A fixed sign, so that the same covariance always gives the same columns.
            if u.iter()
                .fold(0.0f64, |m, v| if v.abs() > m.abs() { *v } else { m })
                < 0.0
            {
                u.iter_mut().for_each(|v| *v = -*v);
            }
            u
        })
        .collect();
    Ok((directions, kept / total))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane() -> Subspace {
        let s = std::f64::consts::FRAC_1_SQRT_2;
        Subspace::new(vec![vec![s, s, 0.0], vec![0.0, 0.0, 1.0]]).unwrap()
    }

    #[test]
    fn expands_and_projects_back_keeping_lengths() {
        let p = plane();
        assert_eq!((p.search_dimension(), p.full_dimension()), (2, 3));
        let x = p.expand(&[2.0, -3.0]);
        let s = std::f64::consts::SQRT_2;
        for (a, b) in x.iter().zip([s, s, -3.0]) {
            assert!((a - b).abs() < 1e-12, "{x:?}");
        }
        let norm = x.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((norm - 13f64.sqrt()).abs() < 1e-12);
        let theta = p.project(&x);
        assert!((theta[0] - 2.0).abs() < 1e-12 && (theta[1] + 3.0).abs() < 1e-12);
        // What lies outside the subspace projects to nothing.
        let off = p.project(&[1.0, -1.0, 0.0]);
        assert!(off.iter().all(|v| v.abs() < 1e-12), "{off:?}");
    }

    #[test]
    fn refuses_columns_that_are_not_orthonormal_and_says_which() {
        let e = Subspace::new(vec![vec![1.0, 0.0], vec![1.0, 1.0]]).unwrap_err();
        assert!(e.to_string().contains("columns 0 and 1"), "{e}");
        let e = Subspace::new(vec![vec![2.0, 0.0]]).unwrap_err();
        assert!(e.to_string().contains("columns 0 and 0"), "{e}");
        let e = Subspace::new(vec![vec![1.0, 0.0], vec![0.0]]).unwrap_err();
        assert!(e.to_string().contains("column 1 has 1 numbers"), "{e}");
        let e = Subspace::new(vec![vec![f64::NAN, 0.0]]).unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");
        assert!(Subspace::new(vec![]).is_err());
    }

    #[test]
    fn principal_directions_of_a_stretched_cloud_are_its_long_axes() {
        // Variance 9 along (1, 1, 0) / sqrt 2, 4 along z, 1 along (1, -1, 0) / sqrt 2.
        let s = 0.5;
        #[rustfmt::skip]
        let cov = [
            9.0 * s + s, 9.0 * s - s, 0.0,
            9.0 * s - s, 9.0 * s + s, 0.0,
            0.0,         0.0,         4.0,
        ];
        let (dirs, explained) = principal_directions(&cov, 3, 2).unwrap();
        let r = std::f64::consts::FRAC_1_SQRT_2;
        for (got, want) in dirs.iter().zip([[r, r, 0.0], [0.0, 0.0, 1.0]]) {
            for (a, b) in got.iter().zip(want) {
                assert!((a - b).abs() < 1e-9, "{dirs:?}");
            }
        }
        assert!((explained - 13.0 / 14.0).abs() < 1e-12, "{explained}");
        let e = principal_directions(&cov, 3, 4).unwrap_err();
        assert!(e.to_string().contains("4 of 3"), "{e}");
        assert!(principal_directions(&[0.0; 4], 2, 1).is_err());
    }
}
