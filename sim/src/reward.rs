//! The reward of paper eq. 1, with the constants of the CARLA paper's RL baseline:
//! r_t = 1000 (d_{t-1} - d_t) + 0.05 (v_t - v_{t-1}) - 2 (s_t - s_{t-1}) - 2 (o_t - o_{t-1})
//!       [- 2e-5 (c_t - c_{t-1})]
//! with d the distance to the goal along the route (km), v the speed (km/h), s and o the
//! off-road and opposite-lane fractions and c the accumulated collision intensity.
//!
//! Eq. 1's off-road and opposite-lane terms are differences, so over an episode they sum to the
//! fractions at its end minus those at its start: a car that wanders over the curb and back pays
//! nothing. The optional lane term `- k |l_t| dt`, with l the distance from the route's
//! centreline (m), charges for every second spent away from it.
//!
//! Nor does eq. 1 ask for any speed: its distance term pays v / 3.6 a second at v km/h, so under
//! a step cap that leaves too little time for a route at a sane speed, the faster car always
//! scores higher. The optional speed limit `- OVERSPEED (v_t - L)+ dt` charges for every km/h
//! above L for every second; at [`OVERSPEED`] = 1 a km/h over the limit costs more than the
//! 1 / 3.6 the distance term pays for it, so the best speed for eq. 1 and the limit is L.

use crate::measure::Measurements;
use serde::{Deserialize, Serialize};

/// What the speed limit charges per km/h above it per second.
pub const OVERSPEED: f32 = 1.0;

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardConfig {
    pub distance: f32,
    pub speed: f32,
    pub offroad: f32,
    pub otherlane: f32,
    /// The optional collision term; 0 (off) by default, 2e-5 in the CARLA paper.
    pub collision: f32,
    /// The optional lane term, per metre from the centreline per second; 0 (off) by default,
    /// as in eq. 1.
    #[serde(default)]
    pub lane: f32,
    /// The optional speed limit L (km/h): every second at v > L costs [`OVERSPEED`] (v - L);
    /// None (off) by default, as in eq. 1.
    #[serde(default)]
    pub speed_limit_kmh: Option<f32>,
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            distance: 1000.0,
            speed: 0.05,
            offroad: 2.0,
            otherlane: 2.0,
            collision: 0.0,
            lane: 0.0,
            speed_limit_kmh: None,
        }
    }
}

impl RewardConfig {
    /// The reward for the step from `prev` to `cur`.
    pub fn reward(&self, prev: &Measurements, cur: &Measurements) -> f32 {
        let dt = cur.time_s - prev.time_s;
        let overspeed = self
            .speed_limit_kmh
            .map_or(0.0, |limit| (cur.speed_kmh - limit).max(0.0));
        self.distance * (prev.distance_to_goal_km - cur.distance_to_goal_km)
            + self.speed * (cur.speed_kmh - prev.speed_kmh)
            - self.offroad * (cur.offroad - prev.offroad)
            - self.otherlane * (cur.otherlane - prev.otherlane)
            - self.collision * (cur.collision_total() - prev.collision_total())
            - self.lane * cur.lane_offset_m.abs() * dt
            - OVERSPEED * overspeed * dt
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

    #[test]
    fn the_lane_term_charges_for_time_off_the_centreline() {
        let at = |time_s: f32, lane_offset_m: f32| Measurements {
            time_s,
            lane_offset_m,
            distance_to_goal_km: 0.1,
            ..Default::default()
        };
        let eq1 = RewardConfig::default();
        assert_eq!(eq1.reward(&at(1.0, 0.0), &at(1.1, -0.5)), 0.0);
        let lane = RewardConfig { lane: 2.0, ..eq1 };
        // Half a metre to the right for a tenth of a second: 2 x 0.5 x 0.1.
        assert!((lane.reward(&at(1.0, 0.0), &at(1.1, -0.5)) + 0.1).abs() < 1e-6);
        // Unlike eq. 1's off-road term, coming back does not refund it.
        assert!(lane.reward(&at(1.1, -0.5), &at(1.2, 0.0)).abs() < 1e-6);
    }

    #[test]
    fn the_speed_limit_charges_each_second_above_it_and_makes_the_limit_pay_best() {
        let at = |time_s: f32, speed_kmh: f32, distance_to_goal_km: f32| Measurements {
            time_s,
            speed_kmh,
            distance_to_goal_km,
            ..Default::default()
        };
        let eq1 = RewardConfig::default();
        let limited = RewardConfig {
            speed_limit_kmh: Some(30.0),
            ..eq1
        };
        // At or below the limit it is eq. 1.
        let (a, b) = (at(1.0, 30.0, 0.1), at(1.1, 30.0, 0.1 - 30.0 / 3600.0 * 0.1));
        assert_eq!(limited.reward(&a, &b), eq1.reward(&a, &b));
        // 10 km/h over it for a tenth of a second: 1 x 10 x 0.1.
        let c = at(1.0, 40.0, 0.1);
        let d = at(1.1, 40.0, 0.1);
        assert!((limited.reward(&c, &d) + 1.0).abs() < 1e-5);
        // A second of cruising at v: eq. 1 pays for every km/h, the limit makes L the best v.
        let second = |cfg: &RewardConfig, v: f32| {
            cfg.reward(&at(0.0, v, 0.5), &at(1.0, v, 0.5 - v / 3600.0))
        };
        assert!(second(&eq1, 50.0) > second(&eq1, 30.0));
        assert!(second(&limited, 30.0) > second(&limited, 50.0));
        assert!(second(&limited, 30.0) > second(&limited, 20.0));
    }
}
