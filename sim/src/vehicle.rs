//! The car: a kinematic bicycle model stepped at a fixed 10 Hz, as CARLA's benchmark ran.
//!
//! Limits are those of an ordinary car: 35 degrees of front-wheel steering, 3.5 m/s^2 of
//! acceleration at full throttle (falling with speed towards a 120 km/h top speed), 8 m/s^2 of
//! braking on dry asphalt (less on wet roads), rolling resistance, no reverse. Each 0.1 s step is
//! integrated in two sub-steps.

use crate::error::SimError;
use crate::geom::{OrientedBox, Pose, Vec2};
use serde::{Deserialize, Serialize};

/// Simulated time per environment step, seconds (10 Hz).
pub const DT: f32 = 0.1;
const SUBSTEPS: usize = 2;

/// The driver's command. Values outside [-1, 1] are clamped; NaN or infinite values are errors.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Action {
    /// Steering: -1 full left, +1 full right (CARLA's sign).
    pub steer: f32,
    /// Throttle (positive) or brake (negative), combined in one value.
    pub throttle_brake: f32,
}

impl Action {
    pub fn new(steer: f32, throttle_brake: f32) -> Action {
        Action {
            steer,
            throttle_brake,
        }
    }

    /// Checks the action and clamps it into range.
    pub fn validated(self) -> Result<Action, SimError> {
        for (field, value) in [
            ("steer", self.steer),
            ("throttle_brake", self.throttle_brake),
        ] {
            if !value.is_finite() {
                return Err(SimError::NonFiniteAction { field, value });
            }
        }
        Ok(Action {
            steer: self.steer.clamp(-1.0, 1.0),
            throttle_brake: self.throttle_brake.clamp(-1.0, 1.0),
        })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct VehicleParams {
    pub length: f32,
    pub width: f32,
    pub height: f32,
    pub wheelbase: f32,
    pub max_steer_rad: f32,
    pub max_accel: f32,
    pub max_brake: f32,
    pub top_speed: f32,
    pub rolling: f32,
    pub mass_kg: f32,
}

impl Default for VehicleParams {
    fn default() -> Self {
        VehicleParams {
            length: 4.5,
            width: 2.0,
            height: 1.5,
            wheelbase: 2.8,
            max_steer_rad: 35f32.to_radians(),
            max_accel: 3.5,
            max_brake: 8.0,
            top_speed: 120.0 / 3.6,
            rolling: 0.25,
            mass_kg: 1500.0,
        }
    }
}

/// The car's state.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct Vehicle {
    pub pose: Pose,
    /// Forward speed, m/s (never negative).
    pub speed: f32,
    pub steer_angle: f32,
    pub params: VehicleParams,
}

impl Vehicle {
    pub fn new(pose: Pose, params: VehicleParams) -> Vehicle {
        Vehicle {
            pose,
            speed: 0.0,
            steer_angle: 0.0,
            params,
        }
    }

    pub fn footprint(&self) -> OrientedBox {
        OrientedBox {
            pose: self.pose,
            length: self.params.length,
            width: self.params.width,
        }
    }

    /// Advances one step under a validated action; `grip` scales braking (wet roads).
    pub fn step(&mut self, action: Action, grip: f32) {
        let p = &self.params;
        // CARLA's steering sign: positive steers right, which is a negative yaw rate here.
        self.steer_angle = -action.steer * p.max_steer_rad;
        let accel = if action.throttle_brake >= 0.0 {
            action.throttle_brake * p.max_accel * (1.0 - self.speed / p.top_speed).max(0.0)
        } else {
            action.throttle_brake * p.max_brake * grip
        } - p.rolling * self.speed.min(1.0);
        let h = DT / SUBSTEPS as f32;
        let lr = p.wheelbase / 2.0;
        let beta = (0.5 * self.steer_angle.tan()).atan();
        for _ in 0..SUBSTEPS {
            self.speed = (self.speed + accel * h).clamp(0.0, p.top_speed);
            let dir = Vec2::from_angle(self.pose.yaw + beta);
            self.pose.position = self.pose.position + dir * (self.speed * h);
            self.pose.yaw =
                crate::geom::wrap_angle(self.pose.yaw + self.speed / lr * beta.sin() * h);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accelerates_brakes_and_turns_the_right_way() {
        let mut v = Vehicle::new(Pose::default(), VehicleParams::default());
        for _ in 0..50 {
            v.step(Action::new(0.0, 1.0), 1.0);
        }
        let fast = v.speed;
        assert!(
            fast > 10.0 && fast < 20.0,
            "{fast} m/s after 5 s of full throttle"
        );
        assert!(v.pose.position.y.abs() < 1e-4 && v.pose.position.x > 30.0);
        for _ in 0..10 {
            v.step(Action::new(0.0, -1.0), 1.0);
        }
        assert!(v.speed < fast - 7.0);
        let mut r = Vehicle::new(Pose::default(), VehicleParams::default());
        r.speed = 5.0;
        for _ in 0..10 {
            r.step(Action::new(1.0, 0.0), 1.0);
        }
        assert!(
            r.pose.yaw < -0.5 && r.pose.position.y < 0.0,
            "steer +1 turns right"
        );
    }

    #[test]
    fn non_finite_actions_are_errors_and_others_clamp() {
        assert!(Action::new(f32::NAN, 0.0).validated().is_err());
        let e = Action::new(0.0, f32::INFINITY).validated().unwrap_err();
        assert!(e.to_string().contains("throttle_brake"));
        assert_eq!(
            Action::new(3.0, -2.0).validated().unwrap(),
            Action::new(1.0, -1.0)
        );
    }

    #[test]
    fn never_reverses() {
        let mut v = Vehicle::new(Pose::default(), VehicleParams::default());
        for _ in 0..20 {
            v.step(Action::new(0.0, -1.0), 1.0);
        }
        assert_eq!(v.speed, 0.0);
        assert_eq!(v.pose.position, Vec2::default());
    }
}
