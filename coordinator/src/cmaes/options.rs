//! What a user chooses about a CMA-ES run: population, parent selection, variant, direction,
//! stopping rules and restarts. Everything else is derived from these (see `params.rs`).

use serde::{Deserialize, Serialize};

/// Whether larger or smaller fitness is better. Explicit, so a driving return (larger is better)
/// and a textbook test function (smaller is better) both read naturally.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Direction {
    #[default]
    Minimize,
    Maximize,
}

impl Direction {
    /// Maps a fitness to the cost that CMA-ES minimises internally.
    pub(crate) fn cost(self, fitness: f64) -> f64 {
        match self {
            Direction::Minimize => fitness,
            Direction::Maximize => -fitness,
        }
    }

    /// True when `a` is strictly better than `b`.
    pub fn better(self, a: f64, b: f64) -> bool {
        self.cost(a) < self.cost(b)
    }
}

/// How parents are chosen from a generation of lambda candidates.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
pub enum Selection {
    /// Hansen's default: mu = lambda / 2 parents with logarithmic weights
    /// (plus negative weights for the rest when `Options::active` is on, as in pycma).
    #[default]
    Standard,
    /// The paper's rule: the best `fraction` of the generation (0.2 = "best 20%") are parents,
    /// with equal weights or logarithmic ones. No negative weights.
    BestFraction { fraction: f64, equal_weights: bool },
}

impl Selection {
    /// The paper's "keep the best 20%, equally weighted".
    pub const PAPER: Selection = Selection::BestFraction {
        fraction: 0.2,
        equal_weights: true,
    };
}

/// Stopping rules; each one that fires is reported by name (see [`crate::Termination`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StopCriteria {
    /// Stop once a candidate reaches this fitness (at or below it when minimising, at or above
    /// when maximising).
    pub target_fitness: Option<f64>,
    pub max_evaluations: Option<u64>,
    pub max_generations: Option<u64>,
    /// Stop when the recent best fitnesses and the current generation all lie within this range.
    pub tol_fun: f64,
    /// Stop when every coordinate's standard deviation (and evolution path) is below this.
    pub tol_x: f64,
    /// Stop when the covariance matrix's condition number exceeds this; f64::MAX: off.
    pub max_condition: f64,
    /// Stop when sigma / max(D) exceeds sigma0 times this: the step size grows while C shrinks
    /// to match, a "creeping" search that only looks alive (pycma's `tolupsigma`); 0: off.
    #[serde(default = "tol_up_sigma")]
    pub tol_up_sigma: f64,
    /// Stop when the medians of the recent best and median fitness are no better than those
    /// of the stretch before (pycma's `tolstagnation`, in generations). None: pycma's default,
    /// 100 + 100 n^1.5 / lambda; Some(0): off.
    #[serde(default)]
    pub tol_stagnation: Option<u64>,
    /// Stop after more than this many generations in a row whose best fitness equals the one a
    /// quarter down the ranking (pycma's `tolflatfitness`); 0: off.
    #[serde(default = "tol_flat_fitness")]
    pub tol_flat_fitness: u64,
}

fn tol_up_sigma() -> f64 {
    1e20
}

fn tol_flat_fitness() -> u64 {
    1
}

impl StopCriteria {
    /// Only the budget: target, evaluations, generations. The optimiser's own criteria (tol_fun,
    /// tol_x, condition, creeping, stagnation, flat fitness) are off.
    pub fn budget_only() -> StopCriteria {
        StopCriteria {
            tol_fun: 0.0,
            tol_x: 0.0,
            // Finite, so that a run config with it reads back from JSON.
            max_condition: f64::MAX,
            tol_up_sigma: 0.0,
            tol_stagnation: Some(0),
            tol_flat_fitness: 0,
            ..StopCriteria::default()
        }
    }
}

impl Default for StopCriteria {
    /// pycma's defaults.
    fn default() -> Self {
        StopCriteria {
            target_fitness: None,
            max_evaluations: None,
            max_generations: None,
            tol_fun: 1e-11,
            tol_x: 1e-11,
            max_condition: 1e14,
            tol_up_sigma: tol_up_sigma(),
            tol_stagnation: None,
            tol_flat_fitness: tol_flat_fitness(),
        }
    }
}

/// How a restart chooses its population and step size (see [`Options::restarts`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum RestartStrategy {
    /// IPOP (Auger and Hansen 2005): each restart multiplies lambda by
    /// `restart_population_factor`, from sigma0.
    #[default]
    Ipop,
    /// BIPOP (Hansen 2009): the first restart and every "large" one after it multiply the large
    /// lambda by the factor, from sigma0; in between, "small" runs draw lambda in
    /// [default, large / 2] and sigma in [sigma0 / 100, sigma0] (log-uniform shapes), and the
    /// regime that has used fewer evaluations runs next.
    Bipop,
}

/// All choices of a CMA-ES run. `Options::default()` is Hansen's tutorial / pycma's default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Options {
    /// lambda; `None` means 4 + floor(3 ln n).
    pub population: Option<usize>,
    pub selection: Selection,
    /// Active CMA: negative weights for the worst half in the rank-mu update (pycma's default).
    /// Only used with [`Selection::Standard`].
    pub active: bool,
    /// Separable CMA-ES: a diagonal covariance matrix, O(n) per sample, for large n.
    pub separable: bool,
    pub direction: Direction,
    /// The seed of every random draw of the run (the sampling of candidates).
    pub seed: u64,
    pub stop: StopCriteria,
    /// IPOP: how many times to restart with a larger population when a local criterion
    /// (tol_fun, tol_x, condition) fires.
    pub restarts: u32,
    /// IPOP: population growth factor at each restart.
    pub restart_population_factor: f64,
    /// IPOP or BIPOP.
    #[serde(default)]
    pub restart_strategy: RestartStrategy,
    /// Restart from a point drawn uniformly in `[low, high]^n` (from the run's RNG) instead of
    /// x0: what IPOP and BIPOP do on multimodal functions, whose x0 may sit in a poor basin.
    #[serde(default)]
    pub restart_box: Option<[f64; 2]>,
    /// For n >= 256 (full covariance), compute the next generation's samples, C's update and
    /// the eigendecompositions on background threads while candidates are evaluated. Off, the
    /// same numbers are computed inline: the run is bit-identical either way.
    #[serde(default = "on")]
    pub background_threads: bool,
}

fn on() -> bool {
    true
}

impl Default for Options {
    fn default() -> Self {
        Options {
            population: None,
            selection: Selection::Standard,
            active: true,
            separable: false,
            direction: Direction::Minimize,
            seed: 1,
            stop: StopCriteria::default(),
            restarts: 0,
            restart_population_factor: 2.0,
            restart_strategy: RestartStrategy::Ipop,
            restart_box: None,
            background_threads: true,
        }
    }
}
