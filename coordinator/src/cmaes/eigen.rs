//! The eigendecomposition C = B diag(D^2) B^T. For large n it runs on a thread of its own while
//! the next generation is sampled and evaluated, and is swapped in at the following tell()
//! (always that one, however fast the thread is, so the run does not depend on timing).
//! Until then the previous B and D stay in use, consistently for sampling and for the paths.

use super::CmaError;
use super::linalg;
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

/// From this dimension on the decomposition runs in the background (below, it costs less
/// than starting a thread).
pub const BACKGROUND_MIN_N: usize = 256;

type Factors = (DMatrix<f64>, DVector<f64>);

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

/// A decomposition under way. Serialised as the matrix it decomposes; a restored one is
/// recomputed from it at swap time, which gives the same bits.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PendingEigen {
    snapshot: DMatrix<f64>,
    max_condition: f64,
    #[serde(skip)]
    job: Job,
}

/// Equality of states compares what was decomposed, not the thread doing it.
impl PartialEq for PendingEigen {
    fn eq(&self, other: &Self) -> bool {
        self.snapshot == other.snapshot && self.max_condition == other.max_condition
    }
}

/// The running thread, shared by clones of the state (whichever asks first takes its result;
/// the others recompute it from the snapshot, to the same bits).
type Handle = Arc<Mutex<Option<JoinHandle<Result<Factors, CmaError>>>>>;

#[derive(Clone, Default)]
struct Job(Option<Handle>);

impl std::fmt::Debug for Job {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() {
            "Job(running)"
        } else {
            "Job(none)"
        })
    }
}

impl PendingEigen {
    /// Starts decomposing `snapshot` (a symmetric copy of C) on a new thread.
    pub fn start(snapshot: DMatrix<f64>, max_condition: f64) -> PendingEigen {
        let input = snapshot.clone();
        let handle = std::thread::Builder::new()
            .name("cma-eigen".into())
            .spawn(move || decompose(&input, max_condition));
        // If no thread can be had, the decomposition simply happens at swap time.
        let job = Job(handle.ok().map(|h| Arc::new(Mutex::new(Some(h)))));
        PendingEigen {
            snapshot,
            max_condition,
            job,
        }
    }

    /// The factors, waiting for the thread if it is still running.
    pub fn finish(self) -> Result<Factors, CmaError> {
        let handle = self
            .job
            .0
            .and_then(|j| j.lock().unwrap_or_else(|e| e.into_inner()).take());
        match handle {
            Some(h) => h.join().map_err(|_| {
                CmaError::Numerical("the eigendecomposition thread panicked".into())
            })?,
            None => decompose(&self.snapshot, self.max_condition),
        }
    }
}
