//! Where a run's generations come from. An evolution asks CMA-ES for one generation after
//! another until a termination criterion fires; a batch is a fixed list of tasks evaluated once,
//! with no optimiser behind it (a benchmark spread over the workers). Leases, re-issues, tail
//! copies and result validation are the run's and work the same for both.

use super::config::RunConfig;
use super::generation::{CandidateResult, Generation, episode_seeds};
use crate::cmaes::{CmaEs, Direction, Termination};
use anyhow::{Context, Result, ensure};
use proto::EpisodeStats;

/// Fixed work for the workers: each task is one parameter vector and the episodes to drive it on.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchConfig {
    /// Names the batch in tasks and logs.
    pub run_id: String,
    /// Passed to workers as is; it says what the episode seeds mean.
    pub objective: String,
    pub tasks: Vec<BatchTask>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct BatchTask {
    pub parameters: Vec<f64>,
    pub episode_seeds: Vec<u64>,
    /// What the operator's page counts it under (a benchmark's task and condition, say);
    /// tasks of one label are shown as one row. Empty: the batch is one row.
    pub label: String,
}

/// The termination a finished batch reports (RunFinished.reason, status).
pub const BATCH_COMPLETE: &str = "batch_complete";

impl BatchConfig {
    /// Checks what workers would otherwise trip over: no tasks, vectors of different lengths,
    /// a task without episodes, numbers that are not finite.
    pub fn validate(&self) -> Result<()> {
        ensure!(!self.tasks.is_empty(), "batch {} has no tasks", self.run_id);
        let n = self.tasks[0].parameters.len();
        for (i, t) in self.tasks.iter().enumerate() {
            ensure!(
                t.parameters.len() == n,
                "batch {} task {i} has {} parameters, task 0 has {n}",
                self.run_id,
                t.parameters.len()
            );
            ensure!(
                !t.episode_seeds.is_empty(),
                "batch {} task {i} has no episodes",
                self.run_id
            );
            ensure!(
                t.parameters.iter().all(|v| v.is_finite()),
                "batch {} task {i} has a parameter that is not finite",
                self.run_id
            );
        }
        Ok(())
    }
}

pub enum Search {
    Evolve {
        config: Box<RunConfig>,
        es: Box<CmaEs>,
    },
    Batch {
        config: BatchConfig,
        /// Every task's episodes, in task order, once all are in.
        results: Option<Vec<Vec<EpisodeStats>>>,
    },
}

impl Search {
    pub fn run_id(&self) -> &str {
        match self {
            Search::Evolve { config, .. } => &config.run_id,
            Search::Batch { config, .. } => &config.run_id,
        }
    }

    pub fn objective(&self) -> &str {
        match self {
            Search::Evolve { config, .. } => &config.objective,
            Search::Batch { config, .. } => &config.objective,
        }
    }

    pub fn dimension(&self) -> usize {
        match self {
            Search::Evolve { config, .. } => config.dimension(),
            Search::Batch { config, .. } => config.tasks[0].parameters.len(),
        }
    }

    /// Episodes per task (a batch's tasks may differ: the most of any).
    pub fn episodes_per_candidate(&self) -> usize {
        match self {
            Search::Evolve { config, .. } => config.episodes_per_candidate,
            Search::Batch { config, .. } => config
                .tasks
                .iter()
                .map(|t| t.episode_seeds.len())
                .max()
                .unwrap_or(0),
        }
    }

    pub fn es(&self) -> Option<&CmaEs> {
        match self {
            Search::Evolve { es, .. } => Some(es),
            Search::Batch { .. } => None,
        }
    }

    /// An evolution's configuration (None for a batch).
    pub fn run_config(&self) -> Option<&RunConfig> {
        match self {
            Search::Evolve { config, .. } => Some(config.as_ref()),
            Search::Batch { .. } => None,
        }
    }

    /// Generations completed (a batch is one).
    pub fn generation(&self) -> u64 {
        match self {
            Search::Evolve { es, .. } => es.generation(),
            Search::Batch { results, .. } => results.is_some() as u64,
        }
    }

    /// Candidates (tasks) evaluated so far.
    pub fn evaluations(&self) -> u64 {
        match self {
            Search::Evolve { es, .. } => es.evaluations(),
            Search::Batch { config, results } => {
                results.as_ref().map_or(0, |_| config.tasks.len() as u64)
            }
        }
    }

    pub fn population(&self) -> usize {
        match self {
            Search::Evolve { es, .. } => es.population_size(),
            Search::Batch { config, .. } => config.tasks.len(),
        }
    }

    /// Whether higher fitness is better (a batch's returns are rewards).
    pub fn maximize(&self) -> bool {
        match self {
            Search::Evolve { config, .. } => config.cma.direction == Direction::Maximize,
            Search::Batch { .. } => true,
        }
    }

    /// The next generation to hand out; None once a batch is done. An error (CMA-ES could not
    /// draw a generation) ends the run.
    pub fn next_generation(&mut self) -> Result<Option<Generation>> {
        match self {
            Search::Evolve { config, es } => {
                let index = es.generation();
                let candidates: Vec<Vec<f64>> = es
                    .ask()
                    .with_context(|| format!("drawing generation {index}"))?
                    .iter()
                    .map(|theta| config.candidate(theta))
                    .collect();
                let seeds =
                    episode_seeds(config.episode_seed, index, config.episodes_per_candidate);
                let seeds = vec![seeds; candidates.len()];
                Ok(Some(Generation::new(index, candidates, seeds)))
            }
            Search::Batch { config, results } => {
                if results.is_some() {
                    return Ok(None);
                }
                let (candidates, seeds) = config
                    .tasks
                    .iter()
                    .map(|t| (t.parameters.clone(), t.episode_seeds.clone()))
                    .unzip();
                Ok(Some(Generation::new(0, candidates, seeds)))
            }
        }
    }

    /// Takes a complete generation's results: CMA-ES is told their fitness in candidate order;
    /// a batch keeps them and is done. Returns the termination that fired, if any; an error
    /// (CMA-ES could not update) ends the run.
    pub fn tell(&mut self, generation: Generation, fitness: &[f64]) -> Result<Option<Termination>> {
        match self {
            Search::Evolve { es, .. } => es
                .tell(fitness)
                .with_context(|| format!("updating CMA-ES from generation {}", generation.index)),
            Search::Batch { results, .. } => {
                *results = Some(
                    generation
                        .results
                        .into_iter()
                        .map(|r: Option<CandidateResult>| r.expect("all results are in").episodes)
                        .collect(),
                );
                Ok(Some(Termination::External(BATCH_COMPLETE.into())))
            }
        }
    }
}
