//! Rollouts: frozen V + M with one controller per episode, driving several episodes of the
//! simulator in lockstep so that each step makes one batched V call for all of them.

use crate::fitness::EpisodePlan;
use anyhow::{Context, Result};
use model::{BatchedPolicy, Bundle};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use sim::{CameraConfig, Env, EnvConfig, EpisodeSummary, Frame, RewardConfig};
use std::sync::Arc;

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
    /// How far at most each episode draws the pavement towards the asphalt's colour
    /// ([`EnvConfig::pavement_blend`]; 0: off).
    pub pavement_blend: f32,
    /// The standard deviation, as a share of full lock, of a disturbance added to every
    /// steering command: an Ornstein-Uhlenbeck process with a correlation time of
    /// [`STEER_NOISE_TAU_S`], so that it pushes the car off its line for a second or so
    /// rather than jittering from step to step. M is still fed what C commanded, as it would
    /// be under a crosswind or a camber. 0: off.
    pub steer_noise: f32,
    /// A speed governor between C and the car, as a road car's limiter: at or above this
    /// speed (km/h) C's throttle is cut (its braking passes), so the car cannot be driven
    /// faster however C commands it. M is still fed what C commanded. None: off, as in the
    /// paper.
    pub governor_kmh: Option<f32>,
}

impl DriveOptions {
    /// The benchmark as the paper runs it: eq. 1's reward, no cap but the time-out, z's mean.
    pub fn benchmark() -> DriveOptions {
        DriveOptions {
            reward: RewardConfig::default(),
            max_steps: None,
            sample_z: false,
            camera_height_jitter: 0.0,
            material_jitter: 0.0,
            pavement_blend: 0.0,
            steer_noise: 0.0,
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
/// Keeps the steering disturbance apart from the other draws on the same episode seed.
const STEER_NOISE_STREAM: u64 = 0x57ee_2000_0000_0001;
/// How long the steering disturbance keeps its direction, in seconds.
pub const STEER_NOISE_TAU_S: f32 = 1.0;

/// The steering disturbance of one episode: `n <- rho n + sqrt(1 - rho^2) sigma eps` each step,
/// whose stationary standard deviation is sigma, started from its stationary law.
struct SteerNoise {
    rng: ChaCha8Rng,
    rho: f32,
    sigma: f32,
    value: f32,
}

impl SteerNoise {
    fn new(seed: u64, sigma: f32) -> SteerNoise {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ STEER_NOISE_STREAM);
        let eps: f32 = StandardNormal.sample(&mut rng);
        let value = sigma * eps;
        SteerNoise {
            rng,
            rho: (-sim::vehicle::DT / STEER_NOISE_TAU_S).exp(),
            sigma,
            value,
        }
    }

    /// `steer` disturbed by the noise's present value, which then moves on one step.
    fn disturb(&mut self, steer: f32) -> f32 {
        let disturbed = (steer + self.value).clamp(-1.0, 1.0);
        let eps: f32 = StandardNormal.sample(&mut self.rng);
        self.value = self.rho * self.value + (1.0 - self.rho * self.rho).sqrt() * self.sigma * eps;
        disturbed
    }
}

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
    let max_steps = opts.max_steps;
    let mut envs = Vec::with_capacity(plans.len());
    for p in plans {
        let cfg = EnvConfig {
            town: p.town,
            weather: p.weather,
            camera: Some(CameraConfig::sized(side, side)),
            reward: opts.reward,
            camera_height_jitter: opts.camera_height_jitter,
            material_jitter: opts.material_jitter,
            pavement_blend: opts.pavement_blend,
            town_variant: p.town_variant,
            ..EnvConfig::default()
        };
        let mut env = Env::new(cfg)?;
        env.reset(p.spec, p.seed)
            .with_context(|| format!("starting episode {p:?}"))?;
        envs.push(env);
    }
    let mut noise: Vec<Option<SteerNoise>> = plans
        .iter()
        .map(|p| (opts.steer_noise > 0.0).then(|| SteerNoise::new(p.seed, opts.steer_noise)))
        .collect();
    let mut frames: Vec<Vec<Frame>> = vec![Vec::new(); plans.len()];
    for &i in record {
        frames[i].push(envs[i].frame().clone());
    }
    let running = |env: &Env| {
        !env.done() && max_steps.is_none_or(|m| env.measurements().is_some_and(|x| x.step < m))
    };
    loop {
        let live: Vec<Option<&Frame>> =
            envs.iter().map(|e| running(e).then(|| e.frame())).collect();
        if live.iter().all(Option::is_none) {
            break;
        }
        let actions = policy.step_frames(&live)?;
        for (i, a) in actions.into_iter().enumerate() {
            if let Some(mut a) = a {
                if let Some(n) = &mut noise[i] {
                    a.steer = n.disturb(a.steer);
                }
                let speed = envs[i].measurements().map_or(0.0, |m| m.speed_kmh);
                a.throttle_brake = governed(a.throttle_brake, speed, opts.governor_kmh);
                envs[i]
                    .step(a.into())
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

    #[test]
    fn the_steering_disturbance_has_its_spread_and_its_memory() {
        let sigma = 0.2;
        let mut noise = SteerNoise::new(7, sigma);
        let values: Vec<f32> = (0..50_000).map(|_| noise.disturb(0.0)).collect();
        let n = values.len() as f32;
        let mean = values.iter().sum::<f32>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / n;
        let lag1 = values
            .windows(2)
            .map(|w| (w[0] - mean) * (w[1] - mean))
            .sum::<f32>()
            / (n - 1.0)
            / var;
        let rho = (-sim::vehicle::DT / STEER_NOISE_TAU_S).exp();
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!(
            (var.sqrt() - sigma).abs() < 0.02,
            "std {} against {sigma}",
            var.sqrt()
        );
        assert!(
            (lag1 - rho).abs() < 0.02,
            "lag-1 correlation {lag1} against {rho}"
        );
        // The disturbed command stays a command, and the seed names the noise.
        let mut a = SteerNoise::new(7, 0.9);
        let mut b = SteerNoise::new(7, 0.9);
        for _ in 0..1000 {
            let s = a.disturb(0.95);
            assert!((-1.0..=1.0).contains(&s));
            assert_eq!(s, b.disturb(0.95));
        }
    }
}
