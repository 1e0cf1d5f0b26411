//! The driving worker's side of the protocol: each task's parameter vector becomes a controller
//! on the frozen V + M (or, where a benchmark run says so, the modular pipeline drives), and the
//! task's episodes are driven in lockstep. A run's objective
//! ([`Objective`]) says which episodes its seeds name; it is read once, when the run is
//! prepared, and kept for its tasks.

use crate::driving::agent::Agent;
use crate::driving::objective::{BenchmarkDrive, EpisodeDetail, Objective, episode_from_seed};
use crate::driving::rollout::{self, DriveOptions, EpisodePlan};
use anyhow::{Context, Result, bail, ensure};
use coordinator::client::{ConnectOptions, Evaluator, WorkerOptions, WorkerReport, run_worker};
use model::Bundle;
use model::controller::BRANCHES;
use proto::{EpisodeStats, Task, Welcome};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use tokio::task::JoinHandle;

/// `n` driving workers in this process for the coordinator `connect` names, holding `bundle`
/// (whose files hash to `bundle_sha256`; none, and an empty hash, for a run that needs none);
/// they end when its run does.
pub fn spawn_local_workers(
    connect: &ConnectOptions,
    bundle_sha256: &str,
    bundle: Option<&Arc<Bundle>>,
    n: usize,
) -> Vec<JoinHandle<Result<WorkerReport>>> {
    (0..n)
        .map(|i| {
            let mut w = WorkerOptions::new(connect.clone(), format!("local-{i}"));
            w.bundle_sha256 = bundle_sha256.to_string();
            let evaluator = bundle
                .cloned()
                .map_or_else(DrivingEvaluator::without_bundle, DrivingEvaluator::new);
            tokio::spawn(run_worker(w, Arc::new(evaluator)))
        })
        .collect()
}

pub struct DrivingEvaluator {
    /// None on a worker whose coordinator serves no bundle: it drives only the modular
    /// pipeline's benchmark episodes.
    bundle: Option<Arc<Bundle>>,
    /// The objective of the run last prepared, as written and as read.
    objective: Mutex<Option<(String, Arc<Objective>)>>,
}

impl DrivingEvaluator {
    pub fn new(bundle: Arc<Bundle>) -> DrivingEvaluator {
        DrivingEvaluator {
            bundle: Some(bundle),
            objective: Mutex::new(None),
        }
    }

    /// A worker that holds no bundle.
    pub fn without_bundle() -> DrivingEvaluator {
        DrivingEvaluator {
            bundle: None,
            objective: Mutex::new(None),
        }
    }

    /// The bundle that `run`'s controllers are of.
    fn bundle(&self, run: &Welcome) -> Result<&Arc<Bundle>> {
        self.bundle.as_ref().with_context(|| {
            format!(
                "run {} drives controllers of a bundle, and this worker holds none (its coordinator served none)",
                run.run_id
            )
        })
    }

    /// `run`'s objective, read the first time it is asked for and kept.
    fn objective(&self, run: &Welcome) -> Result<Arc<Objective>> {
        let mut kept = self
            .objective
            .lock()
            .expect("no evaluation panics holding it");
        if let Some((text, read)) = kept.as_ref()
            && *text == run.objective
        {
            return Ok(read.clone());
        }
        let read = Arc::new(Objective::parse(&run.objective)?);
        *kept = Some((run.objective.clone(), read.clone()));
        Ok(read)
    }
}

impl Evaluator for DrivingEvaluator {
    fn prepare(&self, run: &Welcome) -> Result<()> {
        if let Objective::Benchmark(BenchmarkDrive {
            modular: Some(_), ..
        }) = self.objective(run)?.as_ref()
        {
            return Ok(());
        }
        let bundle = self.bundle(run)?;
        ensure!(
            bundle.accepts_controller_params(run.dimension as usize),
            "run {} evolves vectors of {} numbers, but this worker's bundle {} takes controllers of {} (or {} on z alone, or {BRANCHES} times either for a conditional C)",
            run.run_id,
            run.dimension,
            bundle.hash(),
            bundle.controller_params(),
            bundle.z_only_controller_params()
        );
        Ok(())
    }

    fn evaluate(&self, run: &Welcome, task: &Task) -> Result<Vec<EpisodeStats>> {
        if task.parameters.iter().any(|v| !v.is_finite()) {
            bail!("task {} has a non-finite parameter", task.task_id);
        }
        let params: Vec<f32> = task.parameters.iter().map(|&v| v as f32).collect();
        let objective = self.objective(run)?;
        let (plans, opts) = match objective.as_ref() {
            Objective::Training(cfg) => {
                let plans: Vec<_> = task.episode_seeds.iter().map(|&s| cfg.episode(s)).collect();
                (plans, cfg.drive_options())
            }
            // The benchmark as the paper runs it: eq. 1's reward, no cap but the time-out.
            Objective::Benchmark(drive) => {
                let plans = task
                    .episode_seeds
                    .iter()
                    .map(|&s| episode_from_seed(s).map(|e| EpisodePlan::benchmark(&e)))
                    .collect::<Result<Vec<_>>>()?;
                let opts = DriveOptions {
                    governor_kmh: drive.governor_kmh,
                    ..DriveOptions::benchmark()
                };
                (plans, opts)
            }
        };
        let penalty = match objective.as_ref() {
            Objective::Training(cfg) => cfg.weight_penalty(&task.parameters),
            Objective::Benchmark(_) => 0.0,
        };
        let driven = match objective.as_ref() {
            Objective::Benchmark(BenchmarkDrive {
                modular: Some(settings),
                ..
            }) => rollout::drive_agent(&Agent::Modular(*settings), &plans, opts, &[])?,
            _ => {
                let per_episode: Vec<&[f32]> = plans.iter().map(|_| params.as_slice()).collect();
                rollout::drive(self.bundle(run)?, &per_episode, &plans, opts, &[])?
            }
        };
        let seeds = &task.episode_seeds;
        Ok(driven
            .into_iter()
            .zip(seeds)
            .map(|(d, &seed)| {
                let detail = match objective.as_ref() {
                    Objective::Benchmark(_) => EpisodeDetail {
                        summary: d.summary.clone(),
                        trajectory: d.trajectory,
                    }
                    .to_bytes(),
                    Objective::Training(_) => Vec::new(),
                };
                let s = d.summary;
                let completion = s.completion();
                let mut metrics = HashMap::from([
                    ("success".to_string(), s.success as u8 as f64),
                    ("completion".to_string(), completion as f64),
                    ("distance_m".to_string(), s.km_driven as f64 * 1000.0),
                    ("route_m".to_string(), s.route_km as f64 * 1000.0),
                    (
                        "offroad_infractions".to_string(),
                        s.offroad_infractions as f64,
                    ),
                    (
                        "otherlane_infractions".to_string(),
                        s.otherlane_infractions as f64,
                    ),
                    (
                        "collisions".to_string(),
                        (s.collisions_other + s.collisions_vehicles + s.collisions_pedestrians)
                            as f64,
                    ),
                ]);
                if penalty != 0.0 {
                    // The return is the fitness; what eq. 1 alone gave is the sum of the two.
                    metrics.insert("weight_penalty".to_string(), penalty);
                }
                EpisodeStats {
                    seed,
                    episode_return: s.return_ as f64 - penalty,
                    steps: s.steps as u64,
                    metrics,
                    detail,
                }
            })
            .collect())
    }
}
