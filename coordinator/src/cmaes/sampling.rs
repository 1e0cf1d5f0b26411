//! Drawing a generation: lambda standard normal vectors z and their images y = B D z under the
//! distribution's shape (and B z, which the step-size path needs), either now or ahead of time
//! on a background thread with the factors the generation will use.

use super::CmaError;
use super::Decomposition;
use super::deferred::Deferred;
use super::eigen::Factors;
use super::linalg;
use nalgebra::{DMatrix, DVector};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// Samples of the last ask(), kept so tell() updates from exactly what was evaluated.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub(super) struct Pending {
    /// Standard normal draws, one column per candidate.
    pub(super) z: DMatrix<f64>,
    /// y = B D z, one column per candidate; x = mean + sigma y.
    pub(super) y: DMatrix<f64>,
    /// B z = C^-1/2 y, for the step-size path (full covariance only; empty when diagonal).
    /// Drawn with the samples, so tell() need not read all of B.
    pub(super) bz: DMatrix<f64>,
}

/// The next generation's draws, made ahead (large n) while this one is evaluated: the same
/// numbers ask() would draw, valid while the distribution's shape is the one they were made for.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub(super) struct Ahead {
    pub(super) generation: u64,
    pub(super) restarts: u32,
    pub(super) factors_from: u64,
    pub(super) samples: Pending,
    /// The RNG after these draws: ask() continues from it when it uses them.
    pub(super) rng: ChaCha8Rng,
}

/// The distribution shape a generation is drawn with.
pub(super) enum Shape {
    /// B and D in use, from the decomposition of that generation.
    Current(Deferred<Factors>, u64),
    /// B and D of a decomposition still under way, from that generation.
    Coming(Decomposition, u64),
    /// sqrt of the diagonal C.
    Diagonal(DVector<f64>),
}

/// lambda candidates' standard normal draws z (column by column: candidate k's draws are
/// contiguous in the RNG stream) and y = B D z.
pub(super) fn draw(
    n: usize,
    mut rng: ChaCha8Rng,
    lambda: usize,
    shape: Shape,
) -> Result<Ahead, CmaError> {
    let mut z = DMatrix::zeros(n, lambda);
    for v in z.iter_mut() {
        *v = rng.sample(StandardNormal);
    }
    let full = |(b, d): &Factors| {
        let mut dz = z.clone();
        for mut col in dz.column_iter_mut() {
            col.component_mul_assign(d);
        }
        let mut y = DMatrix::zeros(n, lambda);
        linalg::mul_into(&mut y, b, &dz);
        let mut bz = DMatrix::zeros(n, lambda);
        linalg::mul_into(&mut bz, b, &z);
        (y, bz)
    };
    let ((y, bz), factors_from) = match shape {
        Shape::Current(f, from) => (full(f.get()), from),
        Shape::Coming(job, from) => match job.get() {
            Ok((f, _)) => (full(f), from),
            Err(e) => return Err(e.clone()),
        },
        Shape::Diagonal(d) => {
            let mut y = z.clone();
            for mut col in y.column_iter_mut() {
                col.component_mul_assign(&d);
            }
            ((y, DMatrix::zeros(0, 0)), 0)
        }
    };
    Ok(Ahead {
        generation: 0,
        restarts: 0,
        factors_from,
        samples: Pending { z, y, bz },
        rng,
    })
}
