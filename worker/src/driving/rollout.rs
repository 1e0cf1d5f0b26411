//! Rollouts: frozen V + M with one controller per episode, driving several episodes of the
//! simulator in lockstep so that each step makes one batched V call for all of them. Each
//! controller hears its episode's route command ([`sim::Command`]) at every step.

use super::agent::{Agent, Crew};
use anyhow::{Context, Result};
use model::{BatchedPolicy, Bundle};
use serde::{Deserialize, Serialize};
use sim::benchmark::BenchmarkEpisode;
use sim::{CameraConfig, Env, EnvConfig, EpisodeSummary, Frame, RewardConfig};
use sim::{EpisodeSpec, TownId, Weather};
use std::sync::Arc;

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

impl EpisodePlan {
    /// The benchmark's episode `e`, as the paper drives it: in its condition's town itself.
    pub fn benchmark(e: &BenchmarkEpisode) -> EpisodePlan {
        EpisodePlan {
            town: e.condition.town(),
            weather: e.weather,
            spec: e.spec,
            seed: e.seed,
            town_variant: 0,
        }
    }
}

/// An episode as driven: the benchmark's summary, and the frames of those asked to be recorded.
#[derive(Clone, Debug)]
pub struct Driven {
    pub plan: EpisodePlan,
    pub summary: EpisodeSummary,
    pub trajectory: Vec<sim::geom::Vec2>,
    pub frames: Vec<Frame>,
}

/// How the episodes of a [`drive`] are run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriveOptions {
    pub reward: RewardConfig,
    /// Caps every episode (None: the benchmark's time-out alone).
    pub max_steps: Option<u32>,
    /// z drawn from V's posterior ([`BatchedPolicy::sampling_z`]) instead of its mean, each
    /// episode's noise seeded by its plan's seed.
    pub sample_z: bool,
    /// The camera's height jitter per episode ([`EnvConfig::camera_height_jitter`]; 0: off).
    pub camera_height_jitter: f32,
    /// The towns' material jitter per episode ([`EnvConfig::material_jitter`]; 0: off).
    pub material_jitter: f32,
    /// A speed governor between C and the car, as a road car's limiter: at or above this
    /// speed (km/h) C's throttle is cut (its braking passes), so the car cannot be driven
    /// faster however C commands it. M is still fed what C commanded. None: off, as in the
    /// paper.
    pub governor_kmh: Option<f32>,
    /// End an episode on its first collision, as the paper does ([`EnvConfig::end_on_collision`]);
    /// off, the car drives on as CoRL2017 lets it, and the summary tells both rules
    /// ([`sim::EpisodeSummary::collision_free_success`]).
    pub end_on_collision: bool,
}

impl DriveOptions {
    /// The benchmark: eq. 1's reward, no cap but the time-out, z's mean, and CoRL2017's rule
    /// for collisions, which scores the paper's rule too.
    pub fn benchmark() -> DriveOptions {
        DriveOptions {
            end_on_collision: false,
            reward: RewardConfig::default(),
            max_steps: None,
            sample_z: false,
            camera_height_jitter: 0.0,
            material_jitter: 0.0,
            governor_kmh: None,
        }
    }
}

/// What a governor at `limit_kmh` lets through of C's `throttle_brake` at `speed_kmh`.
pub fn governed(throttle_brake: f32, speed_kmh: f32, limit_kmh: Option<f32>) -> f32 {
    match limit_kmh {
        Some(limit) if speed_kmh >= limit => throttle_brake.min(0.0),
        _ => throttle_brake,
    }
}

/// Keeps the noise of z apart from the simulator's own draws on the same episode seed.
const Z_NOISE_STREAM: u64 = 0x7a5e_ed00_0000_0001;
/// Drives `plans[i]` with controller `params[i]`, all in lockstep. `record` lists the episodes
/// whose frames are kept (for GIFs).
pub fn drive(
    bundle: &Arc<Bundle>,
    params: &[&[f32]],
    plans: &[EpisodePlan],
    opts: DriveOptions,
    record: &[usize],
) -> Result<Vec<Driven>> {
    anyhow::ensure!(
        params.len() == plans.len(),
        "{} controllers for {} episodes",
        params.len(),
        plans.len()
    );
    let side = bundle.image_size();
    let mut policy = BatchedPolicy::new(bundle.clone(), params)?;
    if opts.sample_z {
        let seeds: Vec<u64> = plans.iter().map(|p| p.seed ^ Z_NOISE_STREAM).collect();
        policy = policy.sampling_z(&seeds)?;
    }
    let camera = (CameraConfig::sized(side, side), false);
    drive_crew(Crew::Policy(policy), camera, plans, opts, record)
}

/// Drives every one of `plans` with `agent`, all in lockstep ([`drive`] for an agent that may
/// not be a controller; z is V's mean whatever `opts` says).
pub fn drive_agent(
    agent: &Agent,
    plans: &[EpisodePlan],
    opts: DriveOptions,
    record: &[usize],
) -> Result<Vec<Driven>> {
    drive_crew(
        agent.crew(plans.len())?,
        agent.camera(),
        plans,
        opts,
        record,
    )
}

/// The lockstep loop: `crew` drives `plans` seen through `camera` (and its segmentation, if
/// asked).
fn drive_crew(
    mut crew: Crew,
    (camera, segmentation): (CameraConfig, bool),
    plans: &[EpisodePlan],
    opts: DriveOptions,
    record: &[usize],
) -> Result<Vec<Driven>> {
    let max_steps = opts.max_steps;
    let mut envs = Vec::with_capacity(plans.len());
    for p in plans {
        let cfg = EnvConfig {
            town: p.town,
            weather: p.weather,
            camera: Some(camera.clone()),
            segmentation,
            reward: opts.reward,
            camera_height_jitter: opts.camera_height_jitter,
            material_jitter: opts.material_jitter,
            town_variant: p.town_variant,
            end_on_collision: opts.end_on_collision,
            ..EnvConfig::default()
        };
        let mut env = Env::new(cfg)?;
        env.reset(p.spec, p.seed)
            .with_context(|| format!("starting episode {p:?}"))?;
        envs.push(env);
    }
    let mut frames: Vec<Vec<Frame>> = vec![Vec::new(); plans.len()];
    for &i in record {
        frames[i].push(envs[i].frame().clone());
    }
    let running = |env: &Env| {
        !env.done() && max_steps.is_none_or(|m| env.measurements().is_some_and(|x| x.step < m))
    };
    loop {
        let live: Vec<bool> = envs.iter().map(running).collect();
        if !live.contains(&true) {
            break;
        }
        let actions = crew.act(&envs, &live)?;
        for (i, a) in actions.into_iter().enumerate() {
            if let Some(mut a) = a {
                let speed = envs[i].measurements().map_or(0.0, |m| m.speed_kmh);
                a.throttle_brake = governed(a.throttle_brake, speed, opts.governor_kmh);
                envs[i]
                    .step(a)
                    .with_context(|| format!("episode {i} (seed {})", plans[i].seed))?;
                if record.contains(&i) {
                    frames[i].push(envs[i].frame().clone());
                }
            }
        }
    }
    Ok(envs
        .iter()
        .zip(plans)
        .zip(frames)
        .map(|((env, &plan), frames)| Driven {
            plan,
            summary: env.summary().expect("every episode was reset"),
            trajectory: env.trajectory().to_vec(),
            frames,
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_governor_cuts_throttle_at_its_limit_and_lets_braking_through() {
        assert_eq!(governed(0.8, 50.0, None), 0.8);
        assert_eq!(governed(0.8, 29.9, Some(30.0)), 0.8);
        assert_eq!(governed(0.8, 30.0, Some(30.0)), 0.0);
        assert_eq!(governed(-0.4, 45.0, Some(30.0)), -0.4);
    }
}
