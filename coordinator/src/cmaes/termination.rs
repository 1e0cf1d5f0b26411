//! Why a run stopped, by name, and the short fitness history the tol_fun criterion reads.

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// A termination criterion that fired.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Termination {
    /// A candidate reached `StopCriteria::target_fitness`.
    TargetFitness,
    MaxEvaluations,
    MaxGenerations,
    /// Recent best fitnesses and the whole last generation lie within `tol_fun`.
    TolFun,
    /// Every coordinate's standard deviation is below `tol_x`.
    TolX,
    /// The covariance matrix's condition number exceeds `max_condition`.
    ConditionNumber,
    /// Stopped from outside (an operator, a shutdown), not by the optimiser.
    External(String),
}

impl Termination {
    /// The criterion's name as logs, history files and the Status RPC show it.
    pub fn name(&self) -> &str {
        match self {
            Termination::TargetFitness => "target_fitness",
            Termination::MaxEvaluations => "max_evaluations",
            Termination::MaxGenerations => "max_generations",
            Termination::TolFun => "tol_fun",
            Termination::TolX => "tol_x",
            Termination::ConditionNumber => "condition_number",
            Termination::External(reason) => reason,
        }
    }

    /// Criteria that mean "stuck here", after which an IPOP restart may help.
    pub fn is_local(&self) -> bool {
        matches!(
            self,
            Termination::TolFun | Termination::TolX | Termination::ConditionNumber
        )
    }
}

impl std::fmt::Display for Termination {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The best cost of the last 10 + ceil(30 n / lambda) generations (pycma's history length).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Recent {
    capacity: usize,
    values: VecDeque<f64>,
}

impl Recent {
    pub fn new(n: usize, lambda: usize) -> Recent {
        let capacity = 10 + (30 * n).div_ceil(lambda);
        Recent {
            capacity,
            values: VecDeque::with_capacity(capacity),
        }
    }

    pub fn push(&mut self, v: f64) {
        if self.values.len() == self.capacity {
            self.values.pop_front();
        }
        self.values.push_back(v);
    }

    pub fn is_full(&self) -> bool {
        self.values.len() == self.capacity
    }

    pub fn range(&self) -> f64 {
        let max = self.values.iter().copied().fold(f64::MIN, f64::max);
        let min = self.values.iter().copied().fold(f64::MAX, f64::min);
        max - min
    }
}
