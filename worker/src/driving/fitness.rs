//! The driving fitness: which training episodes a candidate controller is scored on.
//!
//! An episode is named by its seed: the seed picks the task among the training tasks, the
//! start/goal pair among the task's routes (its 25 training poses, or every route of the town
//! that fits it) and the weather among the training weathers, and seeds the episode's traffic
//! and rain. So the return of (controller, seed) depends on nothing else, whichever worker runs
//! it. The coordinator knows none of this: it passes the run's objective string to the workers,
//! and [`DrivingConfig::objective`] / [`DrivingConfig::from_objective`] write and read it, as
//! this very value in JSON behind the prefix `driving:`.

use crate::driving::rollout::{DriveOptions, EpisodePlan};
use anyhow::{Context, Result, bail, ensure};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use sim::benchmark::{self, Task};
use sim::{EpisodeSpec, RewardConfig, TownId, Weather};

/// What the driving fitness is made of: where the training episodes are drawn from and how
/// they are scored. It is the experiment's `evolution.fitness`, and the objective the workers
/// receive.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DrivingConfig {
    pub town: TownId,
    /// The training weathers, by CARLA id.
    pub weathers: Vec<Weather>,
    /// The tasks whose routes the episodes drive, one drawn per episode (the paper trains for
    /// Straight alone). Each brings its own traffic ([`Task::traffic`]).
    pub tasks: Vec<Task>,
    /// Which of a task's routes.
    pub routes: Routes,
    /// Caps an episode's length in steps (absent: the CoRL2017 time-out alone). A cap keeps
    /// generations short; the benchmark never caps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_steps: Option<u32>,
    /// C sees z drawn from V's posterior (the paper's eq. 2) instead of its mean.
    pub sample_z: bool,
    /// Eq. 1's weights.
    pub reward: RewardConfig,
    /// A speed governor between C and the car while it is scored ([`DriveOptions::governor_kmh`]):
    /// C's throttle is cut at this speed (km/h) and above. Absent: C drives the car alone, as
    /// in the paper.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub governor_kmh: Option<f32>,
    /// The fitness's weight decay K: each episode's return is lowered by `K |theta|^2`, so
    /// that of two controllers that drive Town01 alike the smaller one wins. Directions of the
    /// parameters that Town01 never tests otherwise drift freely over the evolution, and
    /// steer at random wherever z leaves Town01's range.
    pub weight_decay: f32,
}

/// Where a task's training routes come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Routes {
    /// The task's 25 poses in the town ([`benchmark::poses`]): the benchmark's training condition.
    Poses,
    /// Every route of the town that fits the task ([`benchmark::route_pool`]): 683 for Straight
    /// in Town01, 2,019 for One turn, 25,678 for Navigation.
    Pool,
}

impl Default for DrivingConfig {
    fn default() -> Self {
        DrivingConfig {
            town: TownId::Town01,
            weathers: Weather::TRAIN.to_vec(),
            tasks: vec![Task::Straight],
            routes: Routes::Poses,
            max_steps: None,
            governor_kmh: None,
            sample_z: false,
            reward: RewardConfig::default(),
            weight_decay: 0.0,
        }
    }
}

/// Keeps the draw of an episode's task apart from the draws of its route and weather.
const TASK_STREAM: u64 = 0x7a5c_0000_c012_2017;

/// What a driving objective starts with; the JSON of a [`DrivingConfig`] follows.
pub const DRIVING_OBJECTIVE: &str = "driving:";

impl DrivingConfig {
    /// The objective string a coordinator passes to driving workers: `driving:` and this
    /// value in JSON.
    pub fn objective(&self) -> String {
        let json = serde_json::to_string(self).expect("a driving config is plain data");
        format!("{DRIVING_OBJECTIVE}{json}")
    }

    /// Reads an objective string written by [`DrivingConfig::objective`], and checks it.
    pub fn from_objective(objective: &str) -> Result<DrivingConfig> {
        let Some(json) = objective.strip_prefix(DRIVING_OBJECTIVE) else {
            bail!(
                "objective '{objective}' is not a driving objective (expected '{DRIVING_OBJECTIVE}' and a driving config in JSON)"
            );
        };
        let cfg: DrivingConfig = serde_json::from_str(json)
            .with_context(|| format!("reading the driving objective '{objective}'"))?;
        cfg.check()
            .with_context(|| format!("the driving objective '{objective}'"))?;
        Ok(cfg)
    }

    /// What no driving run can use: no weather, a cap of no steps, a negative decay.
    pub fn check(&self) -> Result<()> {
        ensure!(!self.weathers.is_empty(), "it names no weather");
        ensure!(!self.tasks.is_empty(), "it names no task");
        ensure!(
            self.max_steps != Some(0),
            "max_steps is 0: an episode must drive at least one step"
        );
        if let Some(g) = self.governor_kmh {
            ensure!(
                g.is_finite() && g > 0.0,
                "governor_kmh {g} is not a positive number of km/h"
            );
        }
        ensure!(
            self.weight_decay.is_finite() && self.weight_decay >= 0.0,
            "weight_decay {} is not a non-negative number",
            self.weight_decay
        );
        Ok(())
    }

    /// What the weight decay takes from each episode's return for a controller of `params`.
    pub fn weight_penalty(&self, params: &[f64]) -> f64 {
        self.weight_decay as f64 * params.iter().map(|v| v * v).sum::<f64>()
    }

    /// How its episodes are driven.
    pub fn drive_options(&self) -> DriveOptions {
        DriveOptions {
            reward: self.reward,
            max_steps: self.max_steps,
            sample_z: self.sample_z,
            governor_kmh: self.governor_kmh,
            // A collision ends a training episode, as in the paper: its return stops there.
            end_on_collision: true,
            ..DriveOptions::benchmark()
        }
    }

    /// The training episode that `seed` names.
    pub fn episode(&self, seed: u64) -> EpisodePlan {
        // The task from a stream of its own, so that one task draws its routes and weathers
        // as the fitness of a single task always has.
        let task = match self.tasks.as_slice() {
            [only] => *only,
            tasks => {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ TASK_STREAM);
                tasks[rng.random_range(0..tasks.len())]
            }
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let routes = match self.routes {
            Routes::Poses => benchmark::poses(self.town, task),
            Routes::Pool => benchmark::route_pool(self.town, task),
        };
        let (start, goal) = routes[rng.random_range(0..routes.len())];
        let weather = self.weathers[rng.random_range(0..self.weathers.len())];
        EpisodePlan {
            town: self.town,
            weather,
            spec: EpisodeSpec {
                start,
                goal,
                traffic: task.traffic(self.town),
            },
            seed,
            town_variant: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn objectives_round_trip_and_bad_ones_are_explained() {
        let cfg = DrivingConfig {
            max_steps: Some(300),
            sample_z: true,
            weight_decay: 0.5,
            ..DrivingConfig::default()
        };
        let s = cfg.objective();
        assert!(s.starts_with("driving:{\"town\":\"Town01\""), "{s}");
        assert_eq!(DrivingConfig::from_objective(&s).unwrap(), cfg);
        assert_eq!(cfg.weight_penalty(&[1.0, -2.0]), 2.5);
        assert_eq!(DrivingConfig::default().weight_penalty(&[1.0, -2.0]), 0.0);
        let e = DrivingConfig::from_objective("sphere").unwrap_err();
        assert!(e.to_string().contains("not a driving objective"), "{e}");
        let bad = s.replace("\"weight_decay\":0.5", "\"weight_decay\":0.5,\"speed\":3");
        let e = format!("{:#}", DrivingConfig::from_objective(&bad).unwrap_err());
        assert!(e.contains("unknown field `speed`"), "{e}");
        let e = format!(
            "{:#}",
            DrivingConfig::from_objective(&s.replace("Town01", "Town09")).unwrap_err()
        );
        assert!(e.contains("Town09"), "{e}");
        let e = format!(
            "{:#}",
            DrivingConfig::from_objective(&s.replace("[1,3,6,8]", "[]")).unwrap_err()
        );
        assert!(e.contains("names no weather"), "{e}");
        let e = format!(
            "{:#}",
            DrivingConfig::from_objective(&s.replace("0.5", "-0.5")).unwrap_err()
        );
        assert!(e.contains("weight_decay -0.5"), "{e}");
    }

    #[test]
    fn a_seed_names_one_training_episode() {
        let cfg = DrivingConfig::default();
        assert_eq!(cfg.episode(7), cfg.episode(7));
        let plans: Vec<_> = (0..64).map(|s| cfg.episode(s)).collect();
        assert!(
            plans
                .iter()
                .all(|p| Weather::TRAIN.contains(&p.weather) && p.town == TownId::Town01)
        );
        let starts: std::collections::HashSet<_> = plans.iter().map(|p| p.spec.start).collect();
        let weathers: std::collections::HashSet<_> = plans.iter().map(|p| p.weather).collect();
        assert!(starts.len() > 10 && weathers.len() == 4);
        let poses = benchmark::poses(TownId::Town01, Task::Straight);
        assert!(
            plans
                .iter()
                .all(|p| poses.contains(&(p.spec.start, p.spec.goal)))
        );
    }

    #[test]
    fn every_task_of_the_fitness_is_drawn_with_its_routes_and_traffic() {
        let cfg = DrivingConfig {
            tasks: Task::ALL.to_vec(),
            routes: Routes::Pool,
            ..DrivingConfig::default()
        };
        let mut seen = std::collections::BTreeMap::new();
        for seed in 0..400 {
            let p = cfg.episode(seed);
            let task = Task::ALL
                .iter()
                .rposition(|t| {
                    benchmark::route_pool(TownId::Town01, *t).contains(&(p.spec.start, p.spec.goal))
                        && t.traffic(TownId::Town01) == p.spec.traffic
                })
                .expect("a route of one of the tasks");
            *seen.entry(task).or_insert(0) += 1;
        }
        // Navigation's pool holds routes of every length, so a drawn route tells the task by
        // its traffic at least: the dynamic one has cars.
        assert!(seen.len() >= 3, "{seen:?}");
        assert!(seen[&3] > 50, "{seen:?}");
        // One task alone draws exactly as the fitness of one task did.
        let one = DrivingConfig::default();
        let both = DrivingConfig {
            tasks: vec![Task::Straight],
            ..one.clone()
        };
        assert_eq!(one.episode(11), both.episode(11));
        let e = format!(
            "{:#}",
            DrivingConfig {
                tasks: vec![],
                ..one
            }
            .check()
            .unwrap_err()
        );
        assert!(e.contains("no task"), "{e}");
    }
}
