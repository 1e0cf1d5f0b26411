//! The reward of paper eq. 1, with the constants of the CARLA paper's RL baseline:
//! r_t = 1000 (d_{t-1} - d_t) + 0.05 (v_t - v_{t-1}) - 2 (s_t - s_{t-1}) - 2 (o_t - o_{t-1})
//!       [- 2e-5 (c_t - c_{t-1})]
//! with d the distance to the goal along the route (km), v the speed (km/h), s and o the
//! off-road and opposite-lane fractions and c the accumulated collision intensity.
//!
//! Eq. 1's off-road and opposite-lane terms are differences, so over an episode they sum to the
//! fractions at its end minus those at its start: a car that wanders over the curb and back pays
//! nothing. Nor does eq. 1 ask for any speed: its distance term pays v / 3.6 a second at v km/h.
//! A lane term and a speed limit were measured on top of it and not kept (docs/experiments.md,
//! "The lane term in the subspace" and "A speed limit in the fitness").

use crate::measure::Measurements;
use serde::{Deserialize, Serialize};

/// Eq. 1's weights.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardConfig {
    pub distance: f32,
    pub speed: f32,
    pub offroad: f32,
    pub otherlane: f32,
    /// The optional collision term; 0 (off) by default, 2e-5 in the CARLA paper.
    pub collision: f32,
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            distance: 1000.0,
            speed: 0.05,
            offroad: 2.0,
            otherlane: 2.0,
            collision: 0.0,
        }
    }
}

impl RewardConfig {
    /// The reward for the step from `prev` to `cur`.
    pub fn reward(&self, prev: &Measurements, cur: &Measurements) -> f32 {
        self.distance * (prev.distance_to_goal_km - cur.distance_to_goal_km)
            + self.speed * (cur.speed_kmh - prev.speed_kmh)
            - self.offroad * (cur.offroad - prev.offroad)
            - self.otherlane * (cur.otherlane - prev.otherlane)
            - self.collision * (cur.collision_total() - prev.collision_total())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eq1_terms() {
        let r = RewardConfig::default();
        let a = Measurements {
            distance_to_goal_km: 0.100,
            speed_kmh: 10.0,
            ..Default::default()
        };
        let b = Measurements {
            distance_to_goal_km: 0.099,
            speed_kmh: 12.0,
            offroad: 0.5,
            otherlane: 0.25,
            ..Default::default()
        };
        let expect = 1000.0 * 0.001 + 0.05 * 2.0 - 2.0 * 0.5 - 2.0 * 0.25;
        assert!((r.reward(&a, &b) - expect).abs() < 1e-4);
        let with_c = RewardConfig {
            collision: 2e-5,
            ..r
        };
        let c = Measurements {
            collision_other: 1000.0,
            ..b
        };
        assert!((with_c.reward(&b, &c) + 0.02).abs() < 1e-5);
    }
}
