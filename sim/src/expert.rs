//! The expert driver: pure-pursuit steering along the planned route and a PI speed controller,
//! slowing for curves and stopping for whatever stands in its lane.
//!
//! For the training data it can inject noise the way CARLA's data collection did (Codevilla et
//! al., 2018): now and then a triangular steering perturbation of a random sign, which makes the
//! car drift and the expert recover. `act` returns both the action applied (with noise) and the
//! expert's own (clean) command.

use crate::env::Env;
use crate::town::Polyline;
use crate::vehicle::{Action, DT};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct NoiseConfig {
    /// Perturbations started per second of driving (0 turns noise off).
    pub rate_per_s: f32,
    pub duration_s: (f32, f32),
    /// Peak steering offset of a perturbation.
    pub amplitude: (f32, f32),
}

impl NoiseConfig {
    pub const OFF: NoiseConfig = NoiseConfig {
        rate_per_s: 0.0,
        duration_s: (0.5, 1.5),
        amplitude: (0.1, 0.35),
    };
    /// About one perturbation every 8 s, as in CARLA's data collection.
    pub const DATA: NoiseConfig = NoiseConfig {
        rate_per_s: 0.125,
        duration_s: (0.5, 1.5),
        amplitude: (0.1, 0.35),
    };
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExpertAction {
    /// What to send to the car (the clean command plus any noise).
    pub applied: Action,
    /// The expert's own command.
    pub clean: Action,
}

pub struct Expert {
    pub cruise_kmh: f32,
    pub turn_kmh: f32,
    noise: NoiseConfig,
    rng: ChaCha8Rng,
    /// Running perturbation: elapsed, duration, signed amplitude.
    perturbation: Option<(f32, f32, f32)>,
    integral: f32,
}

impl Expert {
    pub fn new(noise: NoiseConfig, seed: u64) -> Expert {
        Expert {
            cruise_kmh: 28.0,
            turn_kmh: 14.0,
            noise,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x00e4_be47),
            perturbation: None,
            integral: 0.0,
        }
    }

    /// The expert's action for the environment's current state (neutral when no episode runs).
    pub fn act(&mut self, env: &Env) -> ExpertAction {
        match (env.route(), env.measurements()) {
            (Some(route), Some(m)) => self.act_along(env, &route.path, m.route_progress_m),
            _ => self.act_along(env, &Polyline::default(), 0.0),
        }
    }

    /// The expert's action driving along `path` instead of the planned route, the car `s`
    /// metres along it (a driver that picks its own way at junctions, say). Neutral when no
    /// episode runs.
    pub fn act_along(&mut self, env: &Env, path: &Polyline, s: f32) -> ExpertAction {
        let Some(v) = env.vehicle() else {
            let a = Action::default();
            return ExpertAction {
                applied: a,
                clean: a,
            };
        };
        let speed = v.speed;
        let lookahead = 3.5 + 0.45 * speed;
        let target = path.point_at(s + lookahead);
        let rear = v
            .pose
            .to_world(crate::geom::Vec2::new(-v.params.wheelbase / 2.0, 0.0));
        let local = v.pose.to_local(target) - v.pose.to_local(rear);
        let alpha = local.y.atan2(local.x);
        let delta = (2.0 * v.params.wheelbase * alpha.sin() / local.length().max(1.0)).atan();
        let steer = (-delta / v.params.max_steer_rad).clamp(-1.0, 1.0);

        let curving = path.turning(s, s + 10.0 + 1.5 * speed) > 0.35;
        let mut target_kmh = if curving {
            self.turn_kmh
        } else {
            self.cruise_kmh
        };
        if let Some(traffic) = env.traffic() {
            // Keep a stopping distance (3 m/s^2, 6 m margin) to whatever is on the route ahead.
            let gap = traffic.obstacle_ahead(path, s + v.params.length / 2.0, 20.0);
            let safe_kmh = (2.0 * 3.0 * (gap - 6.0).max(0.0)).sqrt() * 3.6;
            target_kmh = target_kmh.min(if safe_kmh < 3.0 { 0.0 } else { safe_kmh });
        }
        let err = target_kmh / 3.6 - speed;
        self.integral = (self.integral + err * DT).clamp(-5.0, 5.0);
        let throttle_brake = if target_kmh == 0.0 {
            -1.0
        } else {
            (0.45 * err + 0.08 * self.integral).clamp(-1.0, 1.0)
        };
        let clean = Action::new(steer, throttle_brake);
        ExpertAction {
            applied: Action::new((steer + self.noise_step()).clamp(-1.0, 1.0), throttle_brake),
            clean,
        }
    }

    fn noise_step(&mut self) -> f32 {
        let n = self.noise;
        if self.perturbation.is_none()
            && n.rate_per_s > 0.0
            && self.rng.random_bool((n.rate_per_s * DT).min(1.0) as f64)
        {
            let d = self.rng.random_range(n.duration_s.0..=n.duration_s.1);
            let a = self.rng.random_range(n.amplitude.0..=n.amplitude.1)
                * if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
            self.perturbation = Some((0.0, d, a));
        }
        match self.perturbation {
            Some((t, d, a)) => {
                self.perturbation = (t + DT < d).then_some((t + DT, d, a));
                a * (1.0 - (2.0 * t / d - 1.0).abs())
            }
            None => 0.0,
        }
    }
}
