//! The driving fitness: which training episodes a candidate controller is scored on.
//!
//! An episode is named by its seed: the seed picks the start/goal pair among the task's 25
//! training poses and the weather among the training weathers, and seeds the episode's traffic
//! and rain. So the return of (controller, seed) depends on nothing else, whichever worker runs
//! it. The coordinator knows none of this: it passes the run's objective string to the workers,
//! and [`DrivingConfig::objective`] / [`DrivingConfig::from_objective`] write and read it.

use crate::rollout::DriveOptions;
use anyhow::{Result, bail};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use sim::benchmark::{self, Task};
use sim::{EpisodeSpec, RewardConfig, Town, TownId, Weather};

/// What the driving fitness is made of: where the training episodes are drawn from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DrivingConfig {
    pub town: TownId,
    pub weathers: Vec<Weather>,
    /// The task whose 25 poses episodes start from (the paper trains for Straight).
    pub task: Task,
    /// Caps an episode's length in steps (None: the CoRL2017 time-out alone). A cap keeps
    /// generations short in quick runs; the benchmark never caps.
    pub max_steps: Option<u32>,
    /// C sees z drawn from V's posterior (the paper's eq. 2) instead of its mean.
    pub sample_z: bool,
    pub reward: RewardConfig,
    /// The camera's height jitter per episode ([`sim::EnvConfig::camera_height_jitter`]).
    #[serde(default)]
    pub camera_height_jitter: f32,
    /// The fitness's weight decay K: each episode's return is lowered by `K |theta|^2`, so
    /// that of two controllers that drive Town01 alike the smaller one wins. Directions of the
    /// parameters that Town01 never tests otherwise drift freely over the evolution, and
    /// steer at random wherever z leaves Town01's range.
    #[serde(default)]
    pub weight_decay: f32,
    /// Which of the town's routes for the task the episodes start from.
    #[serde(default)]
    pub routes: Routes,
    /// The town's material jitter per episode ([`sim::EnvConfig::material_jitter`]): C learns
    /// to drive on what V makes of surfaces in colours the benchmark's Town01 never has.
    #[serde(default)]
    pub material_jitter: f32,
    /// How far at most each episode draws the pavement towards the asphalt's colour
    /// ([`sim::EnvConfig::pavement_blend`]): C is chosen on what V makes of kerbs as faint as
    /// a new town's in a low sun.
    #[serde(default)]
    pub pavement_blend: f32,
    /// Restyled copies of the town ([`sim::town::TownStyle::restyled`]) that the episodes
    /// drive in besides the town itself, each episode in one drawn from its seed, on the
    /// copy's spawn points where the town's would be: C learns to keep lanes of other widths
    /// and markings (0: the town only).
    #[serde(default)]
    pub town_variants: u32,
    /// A disturbance on the steering of every episode, the standard deviation of a slowly
    /// varying noise added to what C commands ([`DriveOptions::steer_noise`]): C has to bring
    /// the car back to its lane from wherever the noise pushed it, as it will have to where
    /// a new town's road misleads it (0: off).
    #[serde(default)]
    pub steer_noise: f32,
    /// A speed governor between C and the car ([`DriveOptions::governor_kmh`]): C is evolved
    /// as the agent it will be on the benchmark, which must then run the same governor.
    #[serde(default)]
    pub governor_kmh: Option<f32>,
}

/// The routes a training episode is drawn from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Routes {
    /// The task's 25 benchmark poses, the very routes the training condition then tests.
    #[default]
    Benchmark,
    /// Every route of the town that fits the task ([`benchmark::route_pool`]: 683 for
    /// Straight in Town01), so that C cannot fit 25 particular stretches of road.
    All,
    /// Half the episodes on the task's 25 benchmark poses (the very episodes `Benchmark`
    /// draws), the other half on a route that follows the road round one of the town's corners
    /// ([`benchmark::corner_pool`]: 357 in Town01). Straight's routes bend by at most 41
    /// degrees, so without these C never has to finish a bend, and the new town's Straight
    /// poses start and end inside its tighter corners.
    Corners,
}

impl Routes {
    fn name(self) -> &'static str {
        match self {
            Routes::Benchmark => "benchmark",
            Routes::All => "all",
            Routes::Corners => "corners",
        }
    }
}

impl std::str::FromStr for Routes {
    type Err = String;

    fn from_str(s: &str) -> Result<Routes, String> {
        match s {
            "benchmark" => Ok(Routes::Benchmark),
            "all" => Ok(Routes::All),
            "corners" => Ok(Routes::Corners),
            _ => Err(format!(
                "routes '{s}' is not 'benchmark', 'all' or 'corners'"
            )),
        }
    }
}

impl Default for DrivingConfig {
    fn default() -> Self {
        DrivingConfig {
            town: TownId::Town01,
            weathers: Weather::TRAIN.to_vec(),
            task: Task::Straight,
            max_steps: None,
            sample_z: false,
            reward: RewardConfig::default(),
            camera_height_jitter: 0.0,
            weight_decay: 0.0,
            routes: Routes::Benchmark,
            material_jitter: 0.0,
            pavement_blend: 0.0,
            town_variants: 0,
            steer_noise: 0.0,
            governor_kmh: None,
        }
    }
}

/// One episode to drive: where, in which weather, with which seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodePlan {
    pub town: TownId,
    pub weather: Weather,
    pub spec: EpisodeSpec,
    pub seed: u64,
    /// The restyled copy of the town it drives in ([`sim::EnvConfig::town_variant`]; 0: the
    /// town itself); `spec` names the copy's spawn points.
    #[serde(default)]
    pub town_variant: u32,
}

impl DrivingConfig {
    /// The objective string a coordinator passes to driving workers, e.g.
    /// `driving:town=Town01,task=straight,weathers=1+3+6+8,max_steps=300,z=sample`.
    pub fn objective(&self) -> String {
        let weathers: Vec<String> = self.weathers.iter().map(|w| w.id().to_string()).collect();
        let mut s = format!(
            "driving:town={},task={},weathers={}",
            self.town,
            self.task.name(),
            weathers.join("+")
        );
        if let Some(m) = self.max_steps {
            s += &format!(",max_steps={m}");
        }
        if self.sample_z {
            s += ",z=sample";
        }
        if self.reward.lane != 0.0 {
            s += &format!(",lane={}", self.reward.lane);
        }
        if let Some(limit) = self.reward.speed_limit_kmh {
            s += &format!(",speed_limit={limit}");
        }
        if self.camera_height_jitter != 0.0 {
            s += &format!(",camera_height={}", self.camera_height_jitter);
        }
        if self.weight_decay != 0.0 {
            s += &format!(",l2={}", self.weight_decay);
        }
        if self.routes != Routes::Benchmark {
            s += &format!(",routes={}", self.routes.name());
        }
        if self.material_jitter != 0.0 {
            s += &format!(",material={}", self.material_jitter);
        }
        if self.pavement_blend != 0.0 {
            s += &format!(",pavement={}", self.pavement_blend);
        }
        if self.town_variants != 0 {
            s += &format!(",copies={}", self.town_variants);
        }
        if self.steer_noise != 0.0 {
            s += &format!(",steer_noise={}", self.steer_noise);
        }
        if let Some(g) = self.governor_kmh {
            s += &format!(",governor={g}");
        }
        s
    }

    /// Reads an objective string written by [`DrivingConfig::objective`]; the reward is eq. 1's,
    /// with the lane term of [`RewardConfig::lane`] where the string has `lane=K` and the speed
    /// limit of [`RewardConfig::speed_limit_kmh`] where it has `speed_limit=L`, and the camera
    /// height jitter J where it has `camera_height=J`, the weight decay K where it has `l2=K`,
    /// every route of the task where it has `routes=all` (corner routes for half the episodes where
    /// it has `routes=corners`), the material jitter J where it has
    /// `material=J`, the pavement drawn up to B of the way to the asphalt's colour where it has
    /// `pavement=B`, N restyled copies of the town where it has `copies=N`, and a steering
    /// disturbance of standard deviation S where it has `steer_noise=S`, and a speed governor
    /// at G km/h where it has `governor=G`.
    pub fn from_objective(objective: &str) -> Result<DrivingConfig> {
        let Some(rest) = objective.strip_prefix("driving:") else {
            bail!(
                "objective '{objective}' is not a driving objective (expected 'driving:town=...,task=...,weathers=...')"
            );
        };
        let mut cfg = DrivingConfig::default();
        for part in rest.split(',').filter(|p| !p.is_empty()) {
            let Some((key, value)) = part.split_once('=') else {
                bail!("objective '{objective}': '{part}' is not key=value");
            };
            match key {
                "town" => cfg.town = value.parse()?,
                "task" => cfg.task = value.parse()?,
                "weathers" => {
                    cfg.weathers = value.split('+').map(str::parse).collect::<Result<_, _>>()?
                }
                "max_steps" => {
                    cfg.max_steps = Some(value.parse().map_err(|_| {
                        anyhow::anyhow!(
                            "objective '{objective}': max_steps '{value}' is not a number"
                        )
                    })?)
                }
                "z" => {
                    cfg.sample_z = match value {
                        "sample" => true,
                        "mean" => false,
                        _ => bail!(
                            "objective '{objective}': z '{value}' is neither 'mean' nor 'sample'"
                        ),
                    }
                }
                "lane" => {
                    cfg.reward.lane = match value.parse::<f32>() {
                        Ok(k) if k.is_finite() && k >= 0.0 => k,
                        _ => bail!(
                            "objective '{objective}': lane '{value}' is not a non-negative number"
                        ),
                    }
                }
                "speed_limit" | "governor" => {
                    let kmh = match value.parse::<f32>() {
                        Ok(v) if v.is_finite() && v > 0.0 => v,
                        _ => bail!(
                            "objective '{objective}': {key} '{value}' is not a positive number of km/h"
                        ),
                    };
                    match key {
                        "governor" => cfg.governor_kmh = Some(kmh),
                        _ => cfg.reward.speed_limit_kmh = Some(kmh),
                    }
                }
                "camera_height" | "material" => {
                    let j = match value.parse::<f32>() {
                        Ok(j) if (0.0..1.0).contains(&j) => j,
                        _ => bail!(
                            "objective '{objective}': {key} '{value}' is not a number in [0, 1)"
                        ),
                    };
                    match key {
                        "material" => cfg.material_jitter = j,
                        _ => cfg.camera_height_jitter = j,
                    }
                }
                "pavement" => {
                    cfg.pavement_blend = match value.parse::<f32>() {
                        Ok(b) if (0.0..=1.0).contains(&b) => b,
                        _ => bail!(
                            "objective '{objective}': pavement '{value}' is not a number in [0, 1] (a share of the way to the asphalt's colour)"
                        ),
                    }
                }
                "l2" => {
                    cfg.weight_decay = match value.parse::<f32>() {
                        Ok(k) if k.is_finite() && k >= 0.0 => k,
                        _ => bail!(
                            "objective '{objective}': l2 '{value}' is not a non-negative number"
                        ),
                    }
                }
                "copies" => {
                    cfg.town_variants = match value.parse::<u32>() {
                        Ok(n) if n <= sim::town::MAX_VARIANTS => n,
                        _ => bail!(
                            "objective '{objective}': copies '{value}' is not a whole number from 0 to {}",
                            sim::town::MAX_VARIANTS
                        ),
                    }
                }
                "steer_noise" => {
                    cfg.steer_noise = match value.parse::<f32>() {
                        Ok(s) if (0.0..=1.0).contains(&s) => s,
                        _ => bail!(
                            "objective '{objective}': steer_noise '{value}' is not a number in [0, 1] (a share of full lock)"
                        ),
                    }
                }
                "routes" => {
                    cfg.routes = value
                        .parse()
                        .map_err(|e| anyhow::anyhow!("objective '{objective}': {e}"))?
                }
                _ => bail!(
                    "objective '{objective}': unknown key '{key}' (expected town, task, weathers, max_steps, z, lane, speed_limit, camera_height, l2, routes, material, pavement, copies, steer_noise, governor)"
                ),
            }
        }
        if cfg.weathers.is_empty() {
            bail!("objective '{objective}' names no weather");
        }
        Ok(cfg)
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
            camera_height_jitter: self.camera_height_jitter,
            material_jitter: self.material_jitter,
            pavement_blend: self.pavement_blend,
            steer_noise: self.steer_noise,
            governor_kmh: self.governor_kmh,
        }
    }

    /// The training episode that `seed` names.
    pub fn episode(&self, seed: u64) -> EpisodePlan {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let poses = match self.routes {
            Routes::Benchmark | Routes::Corners => benchmark::poses(self.town, self.task),
            Routes::All => benchmark::route_pool(self.town, self.task),
        };
        let (start, goal) = poses[rng.random_range(0..poses.len())];
        let weather = self.weathers[rng.random_range(0..self.weathers.len())];
        let (start, goal) = match self.routes {
            Routes::Corners => self.round_a_corner(seed).unwrap_or((start, goal)),
            _ => (start, goal),
        };
        let (town_variant, start, goal) = self.in_copy(seed, start, goal);
        EpisodePlan {
            town: self.town,
            weather,
            spec: EpisodeSpec {
                start,
                goal,
                traffic: self.task.traffic(self.town),
            },
            seed,
            town_variant,
        }
    }

    /// For [`Routes::Corners`], the corner route that `seed` drives instead of its pose, half
    /// the time, drawn from a stream of its own so that the other half are the very episodes
    /// of [`Routes::Benchmark`].
    fn round_a_corner(&self, seed: u64) -> Option<(usize, usize)> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xc0e2_5000_0000_0002);
        let corners = benchmark::corner_pool(self.town);
        (rng.random_bool(0.5) && !corners.is_empty())
            .then(|| corners[rng.random_range(0..corners.len())])
    }

    /// The copy of the town that `seed` drives in and the route's spawn points there, drawn
    /// from a stream of its own, so that without copies every draw of the seed is as it was.
    /// A route with no place in the copy stays in the town (the towns' tests show that none
    /// lacks one in any copy up to [`sim::town::MAX_VARIANTS`]).
    fn in_copy(&self, seed: u64, start: usize, goal: usize) -> (u32, usize, usize) {
        if self.town_variants == 0 {
            return (0, start, goal);
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xc0b1_e500_0000_0001);
        let k = rng.random_range(0..=self.town_variants);
        let (town, copy) = (Town::get(self.town), Town::variant(self.town, k));
        match (
            town.spawn_in_copy(&copy, start),
            town.spawn_in_copy(&copy, goal),
        ) {
            (Some(s), Some(g)) => (k, s, g),
            _ => (0, start, goal),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn objective_strings_round_trip_and_bad_ones_are_explained() {
        let cfg = DrivingConfig {
            max_steps: Some(300),
            ..DrivingConfig::default()
        };
        let s = cfg.objective();
        assert_eq!(
            s,
            "driving:town=Town01,task=straight,weathers=1+3+6+8,max_steps=300"
        );
        assert_eq!(DrivingConfig::from_objective(&s).unwrap(), cfg);
        // Each option off the defaults, with the key it writes at the end of the string.
        let variants = [
            (
                DrivingConfig {
                    sample_z: true,
                    ..cfg.clone()
                },
                ",z=sample",
            ),
            (
                DrivingConfig {
                    reward: RewardConfig {
                        lane: 2.5,
                        ..RewardConfig::default()
                    },
                    ..cfg.clone()
                },
                ",lane=2.5",
            ),
            (
                DrivingConfig {
                    reward: RewardConfig {
                        speed_limit_kmh: Some(30.0),
                        ..RewardConfig::default()
                    },
                    ..cfg.clone()
                },
                ",speed_limit=30",
            ),
            (
                DrivingConfig {
                    camera_height_jitter: 0.15,
                    ..cfg.clone()
                },
                ",camera_height=0.15",
            ),
            (
                DrivingConfig {
                    weight_decay: 0.5,
                    ..cfg.clone()
                },
                ",l2=0.5",
            ),
            (
                DrivingConfig {
                    routes: Routes::All,
                    ..cfg.clone()
                },
                ",routes=all",
            ),
            (
                DrivingConfig {
                    routes: Routes::Corners,
                    ..cfg.clone()
                },
                ",routes=corners",
            ),
            (
                DrivingConfig {
                    material_jitter: 0.5,
                    ..cfg.clone()
                },
                ",material=0.5",
            ),
            (
                DrivingConfig {
                    pavement_blend: 0.9,
                    ..cfg.clone()
                },
                ",pavement=0.9",
            ),
            (
                DrivingConfig {
                    town_variants: 8,
                    ..cfg.clone()
                },
                ",copies=8",
            ),
            (
                DrivingConfig {
                    steer_noise: 0.1,
                    ..cfg.clone()
                },
                ",steer_noise=0.1",
            ),
            (
                DrivingConfig {
                    governor_kmh: Some(35.0),
                    ..cfg.clone()
                },
                ",governor=35",
            ),
        ];
        for (variant, key) in &variants {
            let s = variant.objective();
            assert!(s.ends_with(key), "{s} does not end with {key}");
            assert_eq!(&DrivingConfig::from_objective(&s).unwrap(), variant);
        }
        let decayed = &variants[4].0;
        assert_eq!(decayed.weight_penalty(&[1.0, -2.0]), 2.5);
        assert_eq!(cfg.weight_penalty(&[1.0, -2.0]), 0.0);
        let e = DrivingConfig::from_objective("driving:l2=-0.1").unwrap_err();
        assert!(e.to_string().contains("l2 '-0.1'"), "{e}");
        let e = DrivingConfig::from_objective("driving:camera_height=1.5").unwrap_err();
        assert!(e.to_string().contains("'1.5'"), "{e}");
        let e = DrivingConfig::from_objective("driving:material=1").unwrap_err();
        assert!(e.to_string().contains("material '1'"), "{e}");
        let e = DrivingConfig::from_objective("driving:pavement=1.5").unwrap_err();
        assert!(e.to_string().contains("pavement '1.5'"), "{e}");
        let e = DrivingConfig::from_objective("driving:copies=33").unwrap_err();
        assert!(e.to_string().contains("copies '33'"), "{e}");
        let e = DrivingConfig::from_objective("driving:steer_noise=1.5").unwrap_err();
        assert!(e.to_string().contains("steer_noise '1.5'"), "{e}");
        let e = DrivingConfig::from_objective("driving:speed_limit=0").unwrap_err();
        assert!(e.to_string().contains("speed_limit '0'"), "{e}");
        let e = DrivingConfig::from_objective("driving:governor=fast").unwrap_err();
        assert!(e.to_string().contains("governor 'fast'"), "{e}");
        let e = DrivingConfig::from_objective("driving:lane=-1").unwrap_err();
        assert!(e.to_string().contains("'-1'"), "{e}");
        let e = DrivingConfig::from_objective("driving:routes=some").unwrap_err();
        assert!(e.to_string().contains("routes 'some'"), "{e}");
        let e = DrivingConfig::from_objective("driving:z=median").unwrap_err();
        assert!(e.to_string().contains("'median'"), "{e}");
        assert!(
            DrivingConfig::from_objective("sphere")
                .unwrap_err()
                .to_string()
                .contains("not a driving objective")
        );
        let e = DrivingConfig::from_objective("driving:town=Town09").unwrap_err();
        assert!(e.to_string().contains("Town09"), "{e}");
        assert!(
            DrivingConfig::from_objective("driving:speed=3")
                .unwrap_err()
                .to_string()
                .contains("unknown key 'speed'")
        );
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
    fn copies_drive_the_same_routes_in_restyled_towns() {
        let town = Town::get(TownId::Town01);
        let plain = DrivingConfig::default();
        let cfg = DrivingConfig {
            town_variants: 4,
            ..plain.clone()
        };
        assert_eq!(cfg.episode(9), cfg.episode(9));
        let mut copies = std::collections::HashSet::new();
        for seed in 0..40 {
            let (p, q) = (cfg.episode(seed), plain.episode(seed));
            assert_eq!((p.weather, p.seed, q.town_variant), (q.weather, q.seed, 0));
            copies.insert(p.town_variant);
            let copy = Town::variant(TownId::Town01, p.town_variant);
            for (a, b) in [(p.spec.start, q.spec.start), (p.spec.goal, q.spec.goal)] {
                let (a, b) = (copy.spawn_points()[a], town.spawn_points()[b]);
                assert!(a.lane == b.lane && a.pose.position.distance(b.pose.position) < 2.0);
            }
            let (there, here) = (
                copy.plan(p.spec.start, p.spec.goal).unwrap(),
                town.plan(q.spec.start, q.spec.goal).unwrap(),
            );
            assert_eq!(there.turns, here.turns);
            assert!((there.length_m() - here.length_m()).abs() < 5.0);
        }
        assert_eq!(copies.len(), 5, "{copies:?}");
    }

    #[test]
    fn all_routes_draw_most_episodes_off_the_benchmark_poses() {
        let cfg = DrivingConfig {
            routes: Routes::All,
            ..DrivingConfig::default()
        };
        let poses = benchmark::poses(TownId::Town01, Task::Straight);
        let pool = benchmark::route_pool(TownId::Town01, Task::Straight);
        let plans: Vec<_> = (0..200).map(|s| cfg.episode(s)).collect();
        assert!(
            plans
                .iter()
                .all(|p| pool.contains(&(p.spec.start, p.spec.goal)))
        );
        let on_poses = plans
            .iter()
            .filter(|p| poses.contains(&(p.spec.start, p.spec.goal)))
            .count();
        assert!(
            on_poses < 20,
            "{on_poses} of 200 episodes on the benchmark poses"
        );
        let starts: std::collections::HashSet<_> = plans.iter().map(|p| p.spec.start).collect();
        assert!(starts.len() > 80, "{} starts", starts.len());
    }

    #[test]
    fn corners_drive_half_the_episodes_round_a_corner_and_the_rest_as_the_benchmark_poses() {
        let plain = DrivingConfig::default();
        let cfg = DrivingConfig {
            routes: Routes::Corners,
            ..plain.clone()
        };
        assert_eq!(cfg.episode(11), cfg.episode(11));
        let corners = benchmark::corner_pool(TownId::Town01);
        let mut round = std::collections::HashSet::new();
        for seed in 0..200 {
            let (p, q) = (cfg.episode(seed), plain.episode(seed));
            assert_eq!((p.weather, p.seed), (q.weather, q.seed));
            let route = (p.spec.start, p.spec.goal);
            if route != (q.spec.start, q.spec.goal) {
                assert!(corners.contains(&route), "seed {seed}: {route:?}");
                round.insert(route);
            }
        }
        let n: usize = (0..200)
            .filter(|&s| corners.contains(&(cfg.episode(s).spec.start, cfg.episode(s).spec.goal)))
            .count();
        assert!(
            (70..=130).contains(&n),
            "{n} of 200 episodes round a corner"
        );
        assert!(round.len() > 50, "only {} corner routes", round.len());
    }
}
