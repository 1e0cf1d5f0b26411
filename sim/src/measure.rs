//! What the car measures each step: speed, distance to the goal along the route, how much of the
//! footprint is off the road or in the opposite lane (CARLA's `intersection_offroad` and
//! `intersection_otherlane`), collisions and where the car sits in its lane.

use crate::command::Command;
use crate::geom::{OrientedBox, Pose, Vec2};
use crate::town::{GroundMap, Surface, lane_heading, opposite, quantize_heading};
use serde::{Deserialize, Serialize};

/// Spacing of the sample points over the footprint; 0.25 m gives 144 points on a 4.5 x 2 m car.
pub const FOOTPRINT_SPACING: f32 = 0.25;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum CollisionKind {
    /// Buildings and other static things.
    Other,
    Vehicle,
    Pedestrian,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Collision {
    pub kind: CollisionKind,
    /// Impulse of the impact, kg m/s (the car's mass times its speed), like CARLA's intensity.
    pub intensity: f32,
}

/// Everything measured after a step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Measurements {
    pub step: u32,
    pub time_s: f32,
    pub pose: Pose,
    pub speed_kmh: f32,
    /// Distance to the goal as a route planner gives it from where the car is, in its direction
    /// of travel, km: the rest of the planned route, and once the car has passed the goal the
    /// way round the block back to it (as CARLA's planner measures it).
    pub distance_to_goal_km: f32,
    /// Arc length of the car's projection on the planned route, m (the route's length at most).
    pub route_progress_m: f32,
    /// Straight-line distance to the goal, m (success is below 2 m).
    pub goal_distance_m: f32,
    /// Fraction of the footprint on sidewalk or off the road, 0..1.
    pub offroad: f32,
    /// Fraction of the footprint in a lane running the other way, 0..1.
    pub otherlane: f32,
    /// Accumulated collision intensities, as CARLA reports them.
    pub collision_vehicles: f32,
    pub collision_pedestrians: f32,
    pub collision_other: f32,
    /// A collision that happened during this step.
    pub collision: Option<Collision>,
    /// Signed distance from the route's centreline, m, positive to the left.
    pub lane_offset_m: f32,
    /// Heading minus the route's heading, radians, positive to the left.
    pub heading_error_rad: f32,
    pub distance_travelled_m: f32,
    /// The route planner's command for where the car is now ([`crate::command`]).
    #[serde(default)]
    pub command: Command,
}

impl Measurements {
    pub fn collision_total(&self) -> f32 {
        self.collision_vehicles + self.collision_pedestrians + self.collision_other
    }
}

/// Off-road and opposite-lane fractions of a footprint, and whether it touches a building.
pub fn footprint_fractions(
    ground: &GroundMap,
    footprint: &OrientedBox,
    scratch: &mut Vec<Vec2>,
) -> (f32, f32, bool) {
    footprint.sample_points(FOOTPRINT_SPACING, scratch);
    let heading = quantize_heading(footprint.pose.yaw);
    let (mut off, mut other, mut building) = (0usize, 0usize, false);
    for &p in scratch.iter() {
        let code = ground.code_at(p);
        let s = Surface::from_code(code);
        if !s.is_road() {
            off += 1;
            building |= s == Surface::Building;
        } else if lane_heading(code).is_some_and(|h| opposite(h, heading)) {
            other += 1;
        }
    }
    let n = scratch.len().max(1) as f32;
    (off as f32 / n, other as f32 / n, building)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::town::{Town, TownId};

    fn fractions(pose: Pose) -> (f32, f32, bool) {
        let t = Town::get(TownId::Town01);
        let fp = OrientedBox {
            pose,
            length: 4.5,
            width: 2.0,
        };
        footprint_fractions(&t.ground, &fp, &mut Vec::new())
    }

    fn lane_pose() -> (Pose, f32) {
        let t = Town::get(TownId::Town01);
        // A spawn point on a straight stretch, well away from junctions.
        let sp = t.spawn_points()[1];
        (sp.pose, t.style.lane_width)
    }

    #[test]
    fn centred_in_lane_is_clean() {
        let (pose, _) = lane_pose();
        assert_eq!(fractions(pose), (0.0, 0.0, false));
    }

    #[test]
    fn astride_the_centre_line_is_half_in_the_other_lane() {
        let (pose, lw) = lane_pose();
        let p = Pose {
            position: pose.to_world(Vec2::new(0.0, lw / 2.0)),
            ..pose
        };
        let (off, other, _) = fractions(p);
        assert_eq!(off, 0.0);
        assert!((other - 0.5).abs() < 0.06, "{other}");
        // Wrong way in the right lane: all of it is in a lane running the other way.
        let wrong = Pose {
            yaw: pose.yaw + std::f32::consts::PI,
            ..pose
        };
        assert!(fractions(wrong).1 > 0.95);
    }

    #[test]
    fn half_over_the_curb_is_half_off_road() {
        let (pose, lw) = lane_pose();
        // The road edge is lw/2 to the right of the lane centre; put the car's centre on it.
        let p = Pose {
            position: pose.to_world(Vec2::new(0.0, -lw / 2.0)),
            ..pose
        };
        let (off, other, building) = fractions(p);
        assert!((off - 0.5).abs() < 0.06, "{off}");
        assert_eq!(other, 0.0);
        assert!(!building);
    }
}
