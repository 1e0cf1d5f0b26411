//! The driving worker's side of the protocol: each task's parameter vector becomes a controller
//! on the frozen V + M, and the task's episodes are driven in lockstep.

use crate::fitness::DrivingConfig;
use crate::rollout;
use anyhow::{Result, bail, ensure};
use coordinator::client::Evaluator;
use model::Bundle;
use proto::{EpisodeStats, Task, Welcome};
use std::collections::HashMap;
use std::sync::Arc;

pub struct DrivingEvaluator {
    bundle: Arc<Bundle>,
}

impl DrivingEvaluator {
    pub fn new(bundle: Arc<Bundle>) -> DrivingEvaluator {
        DrivingEvaluator { bundle }
    }
}

impl Evaluator for DrivingEvaluator {
    fn prepare(&self, run: &Welcome) -> Result<()> {
        DrivingConfig::from_objective(&run.objective)?;
        let want = self.bundle.controller_params();
        ensure!(
            run.dimension as usize == want,
            "run {} evolves vectors of {} numbers, but this worker's bundle {} takes controllers of {want}",
            run.run_id,
            run.dimension,
            self.bundle.hash()
        );
        Ok(())
    }

    fn evaluate(&self, run: &Welcome, task: &Task) -> Result<Vec<EpisodeStats>> {
        let cfg = DrivingConfig::from_objective(&run.objective)?;
        if task.parameters.iter().any(|v| !v.is_finite()) {
            bail!("task {} has a non-finite parameter", task.task_id);
        }
        let params: Vec<f32> = task.parameters.iter().map(|&v| v as f32).collect();
        let plans: Vec<_> = task.episode_seeds.iter().map(|&s| cfg.episode(s)).collect();
        let per_episode: Vec<&[f32]> = plans.iter().map(|_| params.as_slice()).collect();
        let driven = rollout::drive(
            &self.bundle,
            &per_episode,
            &plans,
            cfg.reward,
            cfg.max_steps,
            &[],
        )?;
        Ok(driven
            .into_iter()
            .map(|d| {
                let s = d.summary;
                let completion = s.completion();
                let metrics = HashMap::from([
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
                EpisodeStats {
                    seed: d.plan.seed,
                    episode_return: s.return_ as f64,
                    steps: s.steps as u64,
                    metrics,
                }
            })
            .collect())
    }
}
