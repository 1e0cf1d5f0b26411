//! CMA-ES with an ask/tell interface, after Hansen's tutorial ("The CMA Evolution Strategy:
//! A Tutorial", 2016): weighted recombination, cumulative step-size adaptation (CSA), rank-one and
//! rank-mu covariance updates with negative weights (active CMA, pycma's default), lazy
//! eigendecomposition, a separable variant, IPOP restarts and named termination criteria.
//!
//! ```
//! use coordinator::{CmaEs, Options, Termination};
//! let mut options = Options::default();
//! options.stop.target_fitness = Some(1e-8);
//! let mut es = CmaEs::new(vec![3.0; 5], 2.0, options).unwrap();
//! while es.stopped().is_none() {
//!     let candidates = es.ask().unwrap();
//!     let fitness: Vec<f64> = candidates.iter().map(|x| x.iter().map(|v| v * v).sum()).collect();
//!     es.tell(&fitness).unwrap();
//! }
//! assert_eq!(es.stopped(), Some(&Termination::TargetFitness));
//! ```

mod deferred;
mod drift;
mod eigen;
pub(crate) mod linalg;
#[cfg(test)]
mod long_search;
pub mod options;
mod params;
mod sampling;
mod termination;

pub use drift::Drift;
pub use options::{Direction, Options, RestartStrategy, Selection, StopCriteria};
pub use params::{Params, default_lambda};
pub use termination::Termination;

use deferred::Deferred;
use eigen::{Decomposed, Factors};
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sampling::{Ahead, Pending, Shape, draw};
use serde::{Deserialize, Serialize};
use termination::{Progress, Recent};

/// The largest dimension with a full covariance matrix (C and B then take 6.4 GB).
pub const MAX_FULL_DIMENSION: usize = 20_000;
/// The largest dimension of a separable run.
pub const MAX_DIMENSION: usize = 100_000_000;
/// The largest population.
pub const MAX_POPULATION: usize = 1_000_000;
/// The most numbers in one generation's samples (lambda times n; 8 GB for each of z and y).
pub const MAX_SAMPLES: usize = 1 << 30;

/// Checks that a run of dimension `n` with these options fits in memory before anything is
/// allocated; returns its population. (x0 of a wrong length would be allocated first, so
/// callers that build x0 from a dimension call this before.)
pub fn check_size(n: usize, options: &Options) -> Result<usize, CmaError> {
    if n > MAX_DIMENSION || (!options.separable && n > MAX_FULL_DIMENSION) {
        return Err(CmaError::InvalidOption(format!(
            "dimension {n} is too large: at most {MAX_FULL_DIMENSION} with a full covariance \
             matrix (it holds n^2 numbers), {MAX_DIMENSION} with a separable one"
        )));
    }
    let lambda = options
        .population
        .unwrap_or_else(|| default_lambda(n.max(1)));
    if lambda > MAX_POPULATION || lambda.saturating_mul(n) > MAX_SAMPLES {
        return Err(CmaError::InvalidOption(format!(
            "population {lambda} is too large for dimension {n}: at most {MAX_POPULATION} \
             candidates and {MAX_SAMPLES} numbers in a generation"
        )));
    }
    Ok(lambda)
}

/// What can go wrong when using the optimiser; the message says what and where.
#[derive(Clone, Debug, thiserror::Error, PartialEq, Serialize, Deserialize)]
pub enum CmaError {
    #[error("invalid CMA-ES setting: {0}")]
    InvalidOption(String),
    #[error("tell() got {got} fitness values but ask() produced {expected} candidates")]
    WrongCount { expected: usize, got: usize },
    #[error("fitness of candidate {index} is not finite ({value})")]
    NotFinite { index: usize, value: f64 },
    #[error("tell() called without a pending ask()")]
    NoPendingAsk,
    #[error("the run has stopped ({0}); no more candidates")]
    Stopped(Termination),
    #[error("numerical failure: {0}")]
    Numerical(String),
}

/// B and D of C with C's own diagonal, or why C could not be decomposed.
type Decomposition = Deferred<Result<Decomposed, CmaError>>;

/// The covariance matrix C, full or diagonal.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
enum Covariance {
    /// C = B diag(D^2) B^T; B and D are refreshed lazily, every `eigen_gap` generations.
    /// The rank-mu update computes C's lower triangle, which is then mirrored, so C stays
    /// symmetric. For large n, C's update runs in the background while the next generation is
    /// evaluated; its diagonal, which the termination criteria and the standard deviations
    /// read, is kept here at once.
    Full {
        c: Deferred<DMatrix<f64>>,
        /// C's diagonal. Below [`eigen::BACKGROUND_MIN_N`] it is read from C after each update.
        /// Above, it is updated here by the same formula, and reset to C's own diagonal each
        /// time a decomposition is swapped in, with the generations since replayed from
        /// `diag_log`: kept apart for long, the two roundings drift apart, and on a long search
        /// the copy went negative while C's diagonal was 1e-45.
        diag: DVector<f64>,
        /// Large n: each generation's diagonal update (generation told, decay, addition) since
        /// the C of the last swapped-in decomposition.
        diag_log: Vec<(u64, f64, DVector<f64>)>,
        factors: Deferred<Factors>,
        /// The generation whose decomposition gave `factors` (0: the identity of a (re)start).
        factors_from: u64,
        eigen_generation: u64,
        /// A decomposition under way: its result, the generation it started at, and the
        /// generation whose tell() swaps it in.
        eigen_pending: Option<(Decomposition, u64, u64)>,
    },
    /// C = diag(c); D = sqrt(c).
    Diagonal { c: DVector<f64> },
}

/// BIPOP's two regimes: the evaluations each has used, the large regime's population, and
/// which regime the current run belongs to (the first run counts as large).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
struct Regimes {
    large_lambda: usize,
    large_evaluations: u64,
    small_evaluations: u64,
    /// Evaluations when the current run started.
    since: u64,
    small_now: bool,
}

/// The whole optimiser state. It serialises with serde (RNG included), so a checkpoint restores
/// the run exactly: the resumed run draws the same candidates as an uninterrupted one.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct CmaEs {
    options: Options,
    params: Params,
    x0: Vec<f64>,
    sigma0: f64,
    /// Where and with which step size the current (re)start began.
    start_point: Vec<f64>,
    start_sigma: f64,
    /// BIPOP's bookkeeping of its two regimes.
    regimes: Regimes,
    mean: DVector<f64>,
    sigma: f64,
    cov: Covariance,
    pc: DVector<f64>,
    ps: DVector<f64>,
    rng: ChaCha8Rng,
    pending: Option<Pending>,
    ahead: Option<Deferred<Result<Ahead, CmaError>>>,
    /// Generations since the last (re)start: drives the CSA bias correction.
    local_generation: u64,
    generation: u64,
    evaluations: u64,
    restarts: u32,
    best: Option<(Vec<f64>, f64)>,
    recent: Recent,
    progress: Progress,
    stopped: Option<Termination>,
    /// Every criterion that fired and led to an IPOP restart, in order.
    restart_reasons: Vec<Termination>,
    /// Since the last (re)start, the squared distance a blind selection would have moved the
    /// mean: the sum of sigma^2 tr(C) / mu_eff over the mean's steps (see [`Drift`]).
    blind_walk_sq: f64,
}

impl CmaEs {
    /// A run from `x0` with initial step size `sigma0`.
    pub fn new(x0: Vec<f64>, sigma0: f64, options: Options) -> Result<CmaEs, CmaError> {
        let n = x0.len();
        if n == 0 {
            return Err(CmaError::InvalidOption("x0 is empty".into()));
        }
        if let Some(i) = x0.iter().position(|v| !v.is_finite()) {
            return Err(CmaError::InvalidOption(format!("x0[{i}] is not finite")));
        }
        if !(sigma0.is_finite() && sigma0 > 0.0) {
            return Err(CmaError::InvalidOption(format!(
                "sigma0 must be positive and finite, got {sigma0}"
            )));
        }
        let lambda = check_size(n, &options)?;
        if lambda < 2 {
            return Err(CmaError::InvalidOption(format!(
                "population must be at least 2, got {lambda}"
            )));
        }
        if let Selection::BestFraction { fraction, .. } = options.selection
            && !(fraction > 0.0 && fraction <= 1.0)
        {
            return Err(CmaError::InvalidOption(format!(
                "parent fraction must be in (0, 1], got {fraction}"
            )));
        }
        if options.restart_population_factor < 1.0 || options.restart_population_factor.is_nan() {
            return Err(CmaError::InvalidOption(format!(
                "restart population factor must be >= 1, got {}",
                options.restart_population_factor
            )));
        }
        let params = Params::new(n, lambda, &options);
        let rng = ChaCha8Rng::seed_from_u64(options.seed);
        let mut es = CmaEs {
            cov: Covariance::Diagonal {
                c: DVector::from_element(n, 1.0),
            },
            mean: DVector::from_vec(x0.clone()),
            sigma: sigma0,
            pc: DVector::zeros(n),
            ps: DVector::zeros(n),
            recent: Recent::new(n, lambda),
            progress: Progress::default(),
            start_point: x0.clone(),
            start_sigma: sigma0,
            regimes: Regimes {
                large_lambda: lambda,
                ..Regimes::default()
            },
            x0,
            sigma0,
            params,
            options,
            rng,
            pending: None,
            ahead: None,
            local_generation: 0,
            generation: 0,
            evaluations: 0,
            restarts: 0,
            best: None,
            stopped: None,
            restart_reasons: Vec::new(),
            blind_walk_sq: 0.0,
        };
        es.reset_distribution();
        Ok(es)
    }

    /// Back to the start point and step size, C = I (a fresh start, or a restart).
    fn reset_distribution(&mut self) {
        let n = self.dimension();
        self.mean = DVector::from_vec(self.start_point.clone());
        self.sigma = self.start_sigma;
        self.pc = DVector::zeros(n);
        self.ps = DVector::zeros(n);
        self.local_generation = 0;
        self.blind_walk_sq = 0.0;
        self.recent = Recent::new(n, self.params.lambda);
        self.progress = Progress::default();
        self.ahead = None;
        self.cov = if self.options.separable {
            Covariance::Diagonal {
                c: DVector::from_element(n, 1.0),
            }
        } else {
            Covariance::Full {
                c: Deferred::ready(DMatrix::identity(n, n)),
                diag: DVector::from_element(n, 1.0),
                diag_log: Vec::new(),
                factors: Deferred::ready((DMatrix::identity(n, n), DVector::from_element(n, 1.0))),
                factors_from: 0,
                eigen_generation: 0,
                eigen_pending: None,
            }
        };
    }

    pub fn dimension(&self) -> usize {
        self.x0.len()
    }
    /// lambda of the current (re)start.
    pub fn population_size(&self) -> usize {
        self.params.lambda
    }
    pub fn params(&self) -> &Params {
        &self.params
    }
    pub fn options(&self) -> &Options {
        &self.options
    }
    pub fn mean(&self) -> &[f64] {
        self.mean.as_slice()
    }
    pub fn sigma(&self) -> f64 {
        self.sigma
    }
    /// Generations told so far (over all restarts).
    pub fn generation(&self) -> u64 {
        self.generation
    }
    pub fn evaluations(&self) -> u64 {
        self.evaluations
    }
    pub fn restarts(&self) -> u32 {
        self.restarts
    }
    pub fn restart_reasons(&self) -> &[Termination] {
        &self.restart_reasons
    }
    /// The best candidate ever told and its fitness.
    pub fn best(&self) -> Option<(&[f64], f64)> {
        self.best.as_ref().map(|(x, f)| (x.as_slice(), *f))
    }
    /// The criterion that ended the run, if one has.
    pub fn stopped(&self) -> Option<&Termination> {
        self.stopped.as_ref()
    }
    /// Standard deviations sigma * sqrt(C_ii), per coordinate.
    pub fn standard_deviations(&self) -> Vec<f64> {
        self.diag_c()
            .iter()
            .map(|c| self.sigma * c.sqrt())
            .collect()
    }
    /// Condition number of C (from the last eigendecomposition when full).
    pub fn condition_number(&self) -> f64 {
        let d = match &self.cov {
            Covariance::Full { factors, .. } => factors.get().1.clone(),
            Covariance::Diagonal { c } => c.map(f64::sqrt),
        };
        (d.max() / d.min()).powi(2)
    }

    /// How far the mean moved since the last (re)start, beside how far a blind selection would
    /// have moved it with the same step sizes.
    pub fn drift(&self) -> Drift {
        let moved = self
            .mean
            .iter()
            .zip(&self.start_point)
            .map(|(m, x)| (m - x) * (m - x))
            .sum::<f64>()
            .sqrt();
        Drift {
            moved,
            blind: self.blind_walk_sq.sqrt(),
        }
    }

    fn trace_c(&self) -> f64 {
        match &self.cov {
            Covariance::Full { diag, .. } => diag.sum(),
            Covariance::Diagonal { c } => c.sum(),
        }
    }

    fn diag_c(&self) -> DVector<f64> {
        match &self.cov {
            Covariance::Full { diag, .. } => diag.clone(),
            Covariance::Diagonal { c } => c.clone(),
        }
    }

    /// Large n: decompositions are swapped in [`eigen::swap_delay`] generations after they
    /// start, which lets the dense work run in the background.
    fn large(&self) -> bool {
        !self.options.separable && self.dimension() >= eigen::BACKGROUND_MIN_N
    }

    /// Whether the dense work (sampling, C's update, decompositions) runs on threads.
    fn background(&self) -> bool {
        self.large() && self.options.background_threads
    }

    /// lambda new candidates. Asking again before tell() returns the same candidates.
    pub fn ask(&mut self) -> Result<Vec<Vec<f64>>, CmaError> {
        if let Some(t) = &self.stopped {
            return Err(CmaError::Stopped(t.clone()));
        }
        if self.pending.is_none() {
            let ahead = match self.ahead.take() {
                Some(job) => Some(job.into_value()?),
                None => None,
            };
            let ahead = match ahead {
                Some(a)
                    if a.generation == self.generation
                        && a.restarts == self.restarts
                        && Some(a.factors_from) == self.factors_from() =>
                {
                    a
                }
                _ => {
                    let lambda = self.params.lambda;
                    let shape = self.shape_now();
                    self.draw(self.rng.clone(), lambda, shape)?
                }
            };
            self.rng = ahead.rng;
            self.pending = Some(ahead.samples);
            if self.background() {
                self.draw_next_ahead();
            }
        }
        let pending = self.pending.as_ref().expect("set above");
        let candidates: Vec<Vec<f64>> = pending
            .y
            .column_iter()
            .map(|y| (&self.mean + self.sigma * y).as_slice().to_vec())
            .collect();
        // A candidate with an infinite coordinate can only come back as an error from every
        // worker; better to say where it came from.
        if let Some((k, i)) = candidates
            .iter()
            .enumerate()
            .find_map(|(k, x)| x.iter().position(|v| !v.is_finite()).map(|i| (k, i)))
        {
            return Err(CmaError::Numerical(format!(
                "candidate {k} of generation {} has coordinate {i} = {} (step size {:e}); \
                 a smaller sigma0 or a bounded search would keep it finite",
                self.generation, candidates[k][i], self.sigma
            )));
        }
        Ok(candidates)
    }

    fn factors_from(&self) -> Option<u64> {
        match &self.cov {
            Covariance::Full { factors_from, .. } => Some(*factors_from),
            Covariance::Diagonal { .. } => None,
        }
    }

    /// What sampling uses now: B and D (full) or sqrt(c) (diagonal).
    fn shape_now(&self) -> Shape {
        match &self.cov {
            Covariance::Full {
                factors,
                factors_from,
                ..
            } => Shape::Current(factors.clone(), *factors_from),
            Covariance::Diagonal { c } => Shape::Diagonal(c.map(f64::sqrt)),
        }
    }

    /// Starts drawing the generation after the pending one, with the factors it will use:
    /// those of a decomposition that the coming tell() swaps in, or the current ones.
    fn draw_next_ahead(&mut self) {
        let Covariance::Full {
            factors,
            factors_from,
            eigen_pending,
            ..
        } = &self.cov
        else {
            return;
        };
        let next = self.generation + 1;
        let shape = match eigen_pending {
            Some((job, from, swap_at)) if *swap_at == next => Shape::Coming(job.clone(), *from),
            _ => Shape::Current(factors.clone(), *factors_from),
        };
        let (rng, lambda, restarts) = (self.rng.clone(), self.params.lambda, self.restarts);
        let n = self.dimension();
        self.ahead = Some(Deferred::spawn(true, move || {
            let mut a = draw(n, rng, lambda, shape)?;
            a.generation = next;
            a.restarts = restarts;
            Ok(a)
        }));
    }

    fn draw(&self, rng: ChaCha8Rng, lambda: usize, shape: Shape) -> Result<Ahead, CmaError> {
        let mut a = draw(self.dimension(), rng, lambda, shape)?;
        a.generation = self.generation;
        a.restarts = self.restarts;
        Ok(a)
    }

    /// Updates the distribution from the fitness of the last ask()'s candidates, in their order.
    /// Returns the criterion that stopped the run, if one fired.
    pub fn tell(&mut self, fitness: &[f64]) -> Result<Option<Termination>, CmaError> {
        let Some(pending) = self.pending.take() else {
            return Err(CmaError::NoPendingAsk);
        };
        let lambda = self.params.lambda;
        if fitness.len() != lambda {
            let err = CmaError::WrongCount {
                expected: lambda,
                got: fitness.len(),
            };
            self.pending = Some(pending);
            return Err(err);
        }
        if let Some(index) = fitness.iter().position(|f| !f.is_finite()) {
            self.pending = Some(pending);
            return Err(CmaError::NotFinite {
                index,
                value: fitness[index],
            });
        }
        let direction = self.options.direction;
        let cost: Vec<f64> = fitness.iter().map(|&f| direction.cost(f)).collect();
        // Rank by cost; ties keep candidate order, so the ranking is deterministic.
        let mut order: Vec<usize> = (0..lambda).collect();
        order.sort_by(|&a, &b| cost[a].total_cmp(&cost[b]));

        let best = order[0];
        if self
            .best
            .as_ref()
            .is_none_or(|(_, f)| direction.better(fitness[best], *f))
        {
            let x = &self.mean + self.sigma * pending.y.column(best);
            self.best = Some((x.as_slice().to_vec(), fitness[best]));
        }
        self.update(&pending, &order)?;
        self.generation += 1;
        self.local_generation += 1;
        self.evaluations += lambda as u64;
        let sorted_cost: Vec<f64> = order.iter().map(|&i| cost[i]).collect();
        self.recent.push(sorted_cost[0]);
        self.progress.push(self.local_generation, &sorted_cost);

        if let Some(reason) = self.check_termination(&sorted_cost) {
            let restarted = reason.is_local()
                && self.restarts < self.options.restarts
                && self.restart(reason.clone());
            if !restarted {
                self.stopped = Some(reason);
            }
        }
        Ok(self.stopped.clone())
    }

    /// The tutorial's update equations, given the candidates ranked best first.
    fn update(&mut self, pending: &Pending, order: &[usize]) -> Result<(), CmaError> {
        let n = self.dimension();
        let p = &self.params;
        let nf = n as f64;
        let mu = p.mu;
        // Recombination of the mu best: y_w and C^-1/2 y_w (B z_w, or z_w when diagonal).
        let full = matches!(self.cov, Covariance::Full { .. });
        let mut y_w = DVector::zeros(n);
        let mut c_inv_sqrt_yw = DVector::zeros(n);
        for (rank, &k) in order.iter().take(mu).enumerate() {
            y_w.axpy(p.weights[rank], &pending.y.column(k), 1.0);
            let whitened = if full { &pending.bz } else { &pending.z };
            c_inv_sqrt_yw.axpy(p.weights[rank], &whitened.column(k), 1.0);
        }
        // Blind selection makes y_w the mean of mu_eff draws of N(0, C): E|y_w|^2 = tr C / mu_eff.
        let blind_step_sq = self.sigma * self.sigma * self.trace_c() / p.mueff;
        self.blind_walk_sq += blind_step_sq;
        self.mean.axpy(self.sigma, &y_w, 1.0);

        // Step-size path: ps <- (1-cs) ps + sqrt(cs (2-cs) mueff) C^-1/2 y_w.
        let cs_norm = (p.cs * (2.0 - p.cs) * p.mueff).sqrt();
        self.ps = (1.0 - p.cs) * &self.ps + cs_norm * c_inv_sqrt_yw;
        let ps_norm = self.ps.norm();
        let correction = (1.0 - (1.0 - p.cs).powi(2 * (self.local_generation as i32 + 1))).sqrt();
        let hsig = ps_norm / correction < (1.4 + 2.0 / (nf + 1.0)) * p.chi_n;

        // Covariance path, stalled (hsig = 0) while ps is long, so C does not grow too fast.
        let cc_norm = (p.cc * (2.0 - p.cc) * p.mueff).sqrt();
        self.pc *= 1.0 - p.cc;
        if hsig {
            self.pc.axpy(cc_norm, &y_w, 1.0);
        }
        let delta_h = if hsig { 0.0 } else { p.cc * (2.0 - p.cc) };

        // Rank-mu weights w°: negative ones rescaled by n / ||C^-1/2 y||^2 = n / ||z||^2.
        let used: Vec<(usize, f64)> = order
            .iter()
            .enumerate()
            .filter(|(rank, _)| p.weights[*rank] != 0.0)
            .map(|(rank, &k)| {
                let w = p.weights[rank];
                let w = if w < 0.0 {
                    w * nf / pending.z.column(k).norm_squared().max(1e-300)
                } else {
                    w
                };
                (k, w)
            })
            .collect();
        let weight_sum: f64 = p.weights.iter().sum();
        let decay = 1.0 + p.c1 * delta_h - p.c1 - p.cmu * weight_sum;

        let (background, large) = (self.background(), self.large());
        let told = self.generation + 1;
        match &mut self.cov {
            Covariance::Full {
                c,
                diag,
                diag_log,
                factors,
                factors_from,
                eigen_generation,
                eigen_pending,
            } => {
                // The diagonal now (termination reads it), the whole of C maybe later.
                let mut added = DVector::<f64>::zeros(n);
                for &(k, w) in &used {
                    for (r, y) in added.iter_mut().zip(pending.y.column(k).iter()) {
                        *r += w * y * y;
                    }
                }
                for (a, pc) in added.iter_mut().zip(self.pc.iter()) {
                    *a = p.c1 * pc * pc + p.cmu * *a;
                }
                for (v, a) in diag.iter_mut().zip(added.iter()) {
                    *v = *v * decay + a;
                }
                let (previous, pc, c1, cmu) = (c.clone(), self.pc.clone(), p.c1, p.cmu);
                let y = pending.y.clone();
                *c = Deferred::spawn(background, move || {
                    let mut yw = DMatrix::zeros(n, used.len());
                    let mut ys = DMatrix::zeros(n, used.len());
                    for (j, &(k, w)) in used.iter().enumerate() {
                        ys.set_column(j, &y.column(k));
                        yw.set_column(j, &(y.column(k) * w));
                    }
                    let mut c = previous.into_value();
                    c *= decay;
                    c.ger(c1, &pc, &pc, 1.0);
                    linalg::add_mul_transposed_lower(&mut c, cmu, &yw, &ys);
                    c.fill_upper_triangle_with_lower_triangle();
                    c
                });
                if large {
                    diag_log.push((told, decay, added));
                } else {
                    // Computed inline just now: the exact diagonal costs nothing.
                    diag.copy_from(&c.get().diagonal());
                }
                if let Some((_, _, swap_at)) = eigen_pending
                    && *swap_at <= told
                {
                    let (job, from, _) = eigen_pending.take().expect("matched above");
                    let (decomposed, exact) = job.into_value()?;
                    *factors = Deferred::ready(decomposed);
                    *factors_from = from;
                    // C's own diagonal at `from`, brought up to now.
                    diag_log.retain(|(g, ..)| *g > from);
                    diag.copy_from(&exact);
                    for (_, decay, added) in diag_log.iter() {
                        for (v, a) in diag.iter_mut().zip(added.iter()) {
                            *v = *v * decay + a;
                        }
                    }
                }
                if told - *eigen_generation >= p.eigen_gap {
                    *eigen_generation = told;
                    let (source, max_condition) = (c.clone(), self.options.stop.max_condition);
                    let job = Deferred::spawn(background, move || {
                        let c = source.get();
                        Ok((eigen::decompose(c, max_condition)?, c.diagonal()))
                    });
                    if large {
                        *eigen_pending = Some((job, told, told + eigen::swap_delay(p.eigen_gap)));
                    } else {
                        *factors = Deferred::ready(job.into_value()?.0);
                        *factors_from = told;
                    }
                }
            }
            Covariance::Diagonal { c } => {
                let mut rank_mu = DVector::zeros(n);
                for &(k, w) in &used {
                    rank_mu += pending.y.column(k).map(|v| v * v) * w;
                }
                *c = &*c * decay + p.c1 * self.pc.map(|v| v * v) + p.cmu * rank_mu;
                // Floor keeps sqrt(c) usable; the condition criterion stops the run first.
                let floor = c.max() / self.options.stop.max_condition.max(1.0) * 1e-2;
                c.apply(|v| *v = v.max(floor));
            }
        }

        // CSA: sigma <- sigma exp(cs/damps (||ps|| / E||N(0,I)|| - 1)), the change capped at e.
        let log_change = (p.cs / p.damps) * (ps_norm / p.chi_n - 1.0);
        self.sigma *= log_change.min(1.0).exp();
        if !self.sigma.is_finite() || self.sigma <= 0.0 {
            return Err(CmaError::Numerical(format!(
                "step size became {} at generation {}",
                self.sigma, self.generation
            )));
        }
        Ok(())
    }

    fn check_termination(&self, sorted_cost: &[f64]) -> Option<Termination> {
        let stop = &self.options.stop;
        if let (Some(target), Some((_, best))) = (stop.target_fitness, &self.best)
            && !self.options.direction.better(target, *best)
        {
            return Some(Termination::TargetFitness);
        }
        if stop.max_evaluations.is_some_and(|m| self.evaluations >= m) {
            return Some(Termination::MaxEvaluations);
        }
        if stop.max_generations.is_some_and(|m| self.generation >= m) {
            return Some(Termination::MaxGenerations);
        }
        // f64::MAX is "off" (a run config must stay JSON, which has no infinity).
        if stop.max_condition < f64::MAX && self.condition_number() > stop.max_condition {
            return Some(Termination::ConditionNumber);
        }
        let generation_range = sorted_cost[sorted_cost.len() - 1] - sorted_cost[0];
        if self.recent.is_full()
            && self.recent.range() < stop.tol_fun
            && generation_range < stop.tol_fun
        {
            return Some(Termination::TolFun);
        }
        let diag = self.diag_c();
        if diag
            .iter()
            .zip(self.pc.iter())
            .all(|(c, pc)| self.sigma * c.sqrt().max(pc.abs()) < stop.tol_x)
        {
            return Some(Termination::TolX);
        }
        if stop.tol_up_sigma > 0.0
            && self.sigma / self.max_d() > self.start_sigma * stop.tol_up_sigma
        {
            return Some(Termination::TolUpSigma);
        }
        let (n, lambda) = (self.dimension(), self.params.lambda);
        let stagnation = stop
            .tol_stagnation
            .unwrap_or_else(|| (100.0 + 100.0 * (n as f64).powf(1.5) / lambda as f64) as u64);
        if self
            .progress
            .stagnant(stagnation, n, lambda, self.local_generation)
        {
            return Some(Termination::TolStagnation);
        }
        if stop.tol_flat_fitness > 0 && self.progress.flat_in_a_row() > stop.tol_flat_fitness {
            return Some(Termination::TolFlatFitness);
        }
        None
    }

    /// The largest axis of C's ellipsoid, sqrt of its largest eigenvalue (from the last
    /// decomposition when full).
    fn max_d(&self) -> f64 {
        match &self.cov {
            Covariance::Full { factors, .. } => factors.get().1.max(),
            Covariance::Diagonal { c } => c.max().sqrt(),
        }
    }

    /// A fresh start with the population and step size of the restart strategy, from x0 or a
    /// point drawn in the restart box; counters and RNG carry on. False (nothing changed) when
    /// the next population would be too large to allocate.
    fn restart(&mut self, reason: Termination) -> bool {
        let factor = self.options.restart_population_factor;
        let default = self.regimes_default();
        let mut regimes = self.regimes.clone();
        let used = self.evaluations - regimes.since;
        if regimes.small_now {
            regimes.small_evaluations += used;
        } else {
            regimes.large_evaluations += used;
        }
        regimes.since = self.evaluations;
        let mut rng = self.rng.clone();
        let first = regimes.large_lambda == default;
        let small = self.options.restart_strategy == RestartStrategy::Bipop
            && !first
            && regimes.small_evaluations < regimes.large_evaluations;
        let (lambda, sigma) = if small {
            // Hansen 2009: lambda_s = default (large / (2 default))^(u^2), sigma_s = sigma0 10^(-2v).
            let (u, v): (f64, f64) = (rng.random(), rng.random());
            let ratio = regimes.large_lambda as f64 / (2.0 * default as f64);
            let lambda = (default as f64 * ratio.max(1.0).powf(u * u)).floor() as usize;
            (lambda.max(2), self.sigma0 * 10f64.powf(-2.0 * v))
        } else {
            let lambda = match self.options.restart_strategy {
                RestartStrategy::Ipop => self.params.lambda,
                RestartStrategy::Bipop => regimes.large_lambda,
            };
            ((lambda as f64 * factor).round() as usize, self.sigma0)
        };
        if lambda > MAX_POPULATION || lambda.saturating_mul(self.dimension()) > MAX_SAMPLES {
            return false;
        }
        if !small {
            regimes.large_lambda = lambda;
        }
        regimes.small_now = small;
        self.start_point = match self.options.restart_box {
            Some([low, high]) => (0..self.dimension())
                .map(|_| low + (high - low) * rng.random::<f64>())
                .collect(),
            None => self.x0.clone(),
        };
        self.start_sigma = sigma;
        self.rng = rng;
        self.regimes = regimes;
        self.restarts += 1;
        self.restart_reasons.push(reason);
        self.params = Params::new(self.dimension(), lambda, &self.options);
        self.reset_distribution();
        true
    }

    /// The population of the first run.
    fn regimes_default(&self) -> usize {
        self.options
            .population
            .unwrap_or_else(|| default_lambda(self.dimension()))
    }

    /// Convenience loop: ask, evaluate each candidate with `f`, tell, until a criterion fires.
    pub fn optimize(&mut self, mut f: impl FnMut(&[f64]) -> f64) -> Result<Termination, CmaError> {
        loop {
            if let Some(t) = &self.stopped {
                return Ok(t.clone());
            }
            let xs = self.ask()?;
            let fitness: Vec<f64> = xs.iter().map(|x| f(x)).collect();
            self.tell(&fitness)?;
        }
    }
}
