//! Why a run stopped, by name, and the fitness histories the tol_fun, tol_stagnation and
//! tol_flat_fitness criteria read.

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
    /// sigma / max(D) exceeds sigma0 times `tol_up_sigma`: the step size creeps up while C
    /// shrinks.
    TolUpSigma,
    /// The recent best and median fitness stopped improving (`tol_stagnation`).
    TolStagnation,
    /// The best fitness equalled the one a quarter down the ranking for more than
    /// `tol_flat_fitness` generations in a row.
    TolFlatFitness,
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
            Termination::TolUpSigma => "tol_up_sigma",
            Termination::TolStagnation => "tol_stagnation",
            Termination::TolFlatFitness => "tol_flat_fitness",
            Termination::External(reason) => reason,
        }
    }

    /// Criteria that mean "stuck here", after which an IPOP restart may help.
    pub fn is_local(&self) -> bool {
        matches!(
            self,
            Termination::TolFun
                | Termination::TolX
                | Termination::ConditionNumber
                | Termination::TolUpSigma
                | Termination::TolStagnation
                | Termination::TolFlatFitness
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

/// Every fifth generation's best and median cost since the (re)start, newest first, and the
/// flat generations in a row: what pycma's `tolstagnation` and `tolflatfitness` read.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct Progress {
    best: VecDeque<f64>,
    median: VecDeque<f64>,
    flat_in_a_row: u64,
}

/// pycma keeps at most this many entries of each long history.
const LONG_HISTORY: usize = 20_000;

impl Progress {
    /// Records generation `local_generation` (1 for the first after a (re)start) from its costs,
    /// best first.
    pub fn push(&mut self, local_generation: u64, sorted_cost: &[f64]) {
        let lambda = sorted_cost.len();
        let quarter = (lambda - 1).min((0.1 + lambda as f64 / 4.0) as usize);
        if sorted_cost[0] == sorted_cost[quarter] {
            self.flat_in_a_row += 1;
        } else {
            self.flat_in_a_row = 0;
        }
        if local_generation.is_multiple_of(5) {
            let median = if lambda < 21 {
                let m = lambda / 2;
                if lambda % 2 == 1 {
                    sorted_cost[m]
                } else {
                    (sorted_cost[m - 1] + sorted_cost[m]) / 2.0
                }
            } else {
                sorted_cost[lambda / 2]
            };
            self.best.push_front(sorted_cost[0]);
            self.median.push_front(median);
            self.best.truncate(LONG_HISTORY);
            self.median.truncate(LONG_HISTORY);
        }
    }

    pub fn flat_in_a_row(&self) -> u64 {
        self.flat_in_a_row
    }

    /// pycma's stagnation test: once there is enough history, the newest stretch's medians of
    /// the best and of the median cost are no lower than those of the stretch before it.
    pub fn stagnant(&self, tolerance: u64, n: usize, lambda: usize, local_generation: u64) -> bool {
        let len = self.best.len();
        let l = ((tolerance as f64 / 5.0 / 2.0).max(len as f64 / 10.0)) as usize;
        let warm = local_generation as f64 > n as f64 * (5.0 + 100.0 / lambda as f64);
        if tolerance == 0 || !warm || len <= 100 || 2 * l >= len {
            return false;
        }
        let median_of = |h: &VecDeque<f64>, from: usize| {
            let mut v: Vec<f64> = h.range(from..from + l).copied().collect();
            v.sort_by(f64::total_cmp);
            let m = v.len() / 2;
            if v.len() % 2 == 1 {
                v[m]
            } else {
                (v[m - 1] + v[m]) / 2.0
            }
        };
        median_of(&self.median, 0) >= median_of(&self.median, l)
            && median_of(&self.best, 0) >= median_of(&self.best, l)
    }
}
