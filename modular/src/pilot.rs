//! The planner and the controller: what the modular pipeline does with its view.
//!
//! - On a road, pure pursuit on the estimated lane's centre, a lookahead ahead that grows
//!   with speed, as the expert steers along its route.
//! - At a junction the rows in view cannot be trusted (a corner's kerb looks like a road's
//!   edge), so the pipeline holds a lane line in the world, by odometry (the change of the
//!   car's own pose), and pursues it through: the crossing road's right-hand lane when the
//!   route's command says turn, the lane it came in on when it says go straight. Pursuing a
//!   line rather than a point, the car runs straight on until the line is within reach and
//!   then swings onto it, as a driver rounds a corner. A road that bends is taken as a turn.
//! - Speed: a PI controller on the speedometer, cruising on straights, slower in curves and
//!   turns, and braking to a stop for anything seen in the car's path.

use crate::birdseye::{BirdsEye, Cell, Projection};
use crate::lane::{self, LaneEstimate, Opening};
use serde::{Deserialize, Serialize};
use sim::geom::{Pose, Vec2};
use sim::vehicle::{DT, VehicleParams};
use sim::{Action, CameraConfig, Command, Measurements, SegFrame};

/// The pipeline's rules, as numbers.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PilotSettings {
    /// Speed on a plain road, km/h.
    pub cruise_kmh: f32,
    /// Speed in curves and turns, km/h.
    pub turn_kmh: f32,
    /// Pure pursuit's lookahead: this many metres plus `lookahead_s` seconds of travel.
    pub lookahead_m: f32,
    pub lookahead_s: f32,
    /// A turn starts when the crossing road's near edge is this close, m: right and left.
    pub turn_start_m: [f32; 2],
    /// The half-width of the path checked for obstacles, m.
    pub corridor_m: f32,
    /// The gap kept to an obstacle when stopped, m, and the braking assumed, m/s².
    pub stop_gap_m: f32,
    pub braking: f32,
}

impl Default for PilotSettings {
    fn default() -> Self {
        PilotSettings {
            cruise_kmh: 25.0,
            turn_kmh: 12.0,
            lookahead_m: 3.5,
            lookahead_s: 0.45,
            turn_start_m: [9.0, 12.0],
            corridor_m: 1.3,
            stop_gap_m: 6.0,
            braking: 3.0,
        }
    }
}

/// A manoeuvre through a junction: a lane line in the world to pursue, the crossing road's
/// right-hand lane for a turn or the held lane for going straight, and how far along it the
/// manoeuvre ends.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Manoeuvre {
    lane: WorldLane,
    end_m: f32,
    turns: bool,
}

impl Manoeuvre {
    /// Pure pursuit's aim on the line: the point on it `lookahead` m from the car, or the
    /// line's nearest point while the car is farther than that from it (approaching a turn,
    /// straight on towards the crossing lane).
    fn aim(&self, car: Vec2, lookahead: f32) -> Vec2 {
        let l = &self.lane;
        let s = (car - l.origin).dot(l.direction);
        let foot = l.origin + l.direction * s;
        let d = car.distance(foot);
        foot + l.direction * (lookahead * lookahead - d * d).max(0.0).sqrt()
    }

    fn done(&self, car: Vec2) -> bool {
        (car - self.lane.origin).dot(self.lane.direction) > self.end_m
    }
}

/// A lane line in the world, from the last view that showed the road with no junction near:
/// what the pipeline holds on to while a junction's rows cannot be trusted.
#[derive(Clone, Copy, Debug, PartialEq)]
struct WorldLane {
    /// A point on the lane's centre and the lane's direction.
    origin: Vec2,
    direction: Vec2,
    road_width_m: f32,
}

impl WorldLane {
    fn of(l: &LaneEstimate, pose: &Pose) -> WorldLane {
        let [c0, c1, _] = l.coefficients;
        let origin = pose.to_world(Vec2::new(0.0, c0));
        let ahead = pose.to_world(Vec2::new(1.0, c0 + c1));
        WorldLane {
            origin,
            direction: (ahead - origin).normalized(),
            road_width_m: l.road_width_m,
        }
    }

    /// The point `ahead` m along the lane beyond the car and `left` m to the left of its
    /// centre.
    fn point(&self, car: Vec2, ahead: f32, left: f32) -> Vec2 {
        let s = (car - self.origin).dot(self.direction) + ahead;
        self.origin + self.direction * s + self.direction.perp() * left
    }

    /// The lane through `origin` turned a quarter to the `side` (+1 left, -1 right).
    fn crossing(&self, origin: Vec2, side: f32) -> WorldLane {
        WorldLane {
            origin,
            direction: self.direction.perp() * side,
            ..*self
        }
    }
}

/// The road's width the pipeline assumes before it has measured one, m (Town01's lanes).
const ROAD_WIDTH_M: f32 = 7.2;
/// A turn ends this far along the crossing lane, m.
const TURN_END_M: f32 = 4.0;
/// The shortest lookahead in a turn, m: about the radius of the corners' kerbs.
const TURN_LOOKAHEAD_M: f32 = 6.0;
/// A lane estimate is used for this many steps after the view last gave one.
const STALE_STEPS: u32 = 10;
/// Curvature above which the lane counts as a curve (1 / its radius, 1/m).
const CURVE: f32 = 1.0 / 40.0;
/// A view is clean (the lane it shows is held through the next junction) when it fits this
/// many rows, and no junction opens nearer than this, m.
const CLEAN_ROWS: usize = 12;
const CLEAN_OPENING_M: f32 = 14.0;
/// Going straight aims this far past the junction's far edge, m.
const BEYOND_M: f32 = 8.0;

/// The modular pipeline's planner and controller for one car (see the module docs).
#[derive(Clone, Debug)]
pub struct Pilot {
    settings: PilotSettings,
    projection: Projection,
    car: VehicleParams,
    road_width_m: f32,
    lane: Option<(LaneEstimate, u32)>,
    clean: Option<WorldLane>,
    manoeuvre: Option<Manoeuvre>,
    integral: f32,
}

impl Pilot {
    /// A pilot seeing through `camera`, the camera its segmentations come from.
    pub fn new(settings: PilotSettings, camera: &CameraConfig) -> Pilot {
        Pilot {
            settings,
            projection: Projection::new(camera),
            car: VehicleParams::default(),
            road_width_m: ROAD_WIDTH_M,
            lane: None,
            clean: None,
            manoeuvre: None,
            integral: 0.0,
        }
    }

    /// The action for this step, from the segmentation seen and the car's own measurements
    /// (speed, the route's command, and its pose for odometry).
    pub fn act(&mut self, seg: &SegFrame, m: &Measurements) -> Action {
        let view = self.projection.view(seg);
        self.see(&view, &m.pose);
        let wanted = self.manoeuvre_wanted(m.command);
        if let (None, Some(command)) = (self.manoeuvre, wanted) {
            self.manoeuvre = self.plan(command, &m.pose);
        }
        if self.manoeuvre.is_some_and(|t| t.done(m.pose.position)) {
            self.manoeuvre = None;
        }
        let speed = m.speed_kmh / 3.6;
        let lookahead = self.settings.lookahead_m + self.settings.lookahead_s * speed;
        let (aim, path) = match (self.manoeuvre, self.lane) {
            (Some(t), _) => {
                let reach = if t.turns {
                    lookahead.max(TURN_LOOKAHEAD_M)
                } else {
                    lookahead
                };
                (m.pose.to_local(t.aim(m.pose.position, reach)), Path::Line)
            }
            (None, Some((l, _))) => {
                // A parabola is trusted only on the rows it was fitted on.
                let x = if l.coefficients[2] == 0.0 {
                    lookahead
                } else {
                    lookahead.min(l.span.1)
                };
                (Vec2::new(x, l.centre(x)), Path::Lane(l))
            }
            (None, None) => (Vec2::new(lookahead, 0.0), Path::Line),
        };
        let steer = self.pursue(aim);
        let curving = match path {
            Path::Lane(l) => (2.0 * l.coefficients[2]).abs() > CURVE,
            Path::Line => self.manoeuvre.is_some_and(|t| t.turns),
        };
        let turning = matches!(wanted, Some(Command::Left | Command::Right));
        let mut target_kmh = if curving || turning {
            self.settings.turn_kmh
        } else {
            self.settings.cruise_kmh
        };
        if let Some(gap) = self.obstacle_gap(&view, path) {
            let s = &self.settings;
            let safe_kmh = (2.0 * s.braking * (gap - s.stop_gap_m).max(0.0)).sqrt() * 3.6;
            target_kmh = target_kmh.min(if safe_kmh < 3.0 { 0.0 } else { safe_kmh });
        }
        Action::new(steer, self.throttle(target_kmh, speed))
    }

    /// The lane as last seen (None when the view has shown none for a while).
    pub fn lane(&self) -> Option<&LaneEstimate> {
        self.lane.as_ref().map(|(l, _)| l)
    }

    /// Whether a manoeuvre through a junction is under way.
    pub fn manoeuvring(&self) -> bool {
        self.manoeuvre.is_some()
    }

    /// Takes the lane from `view` if it shows one; keeps the last for a while if not.
    fn see(&mut self, view: &BirdsEye, pose: &Pose) {
        match lane::estimate(view, self.road_width_m) {
            Some(l) => {
                self.road_width_m = l.road_width_m;
                self.lane = Some((l, 0));
                let near = |o: Option<Opening>| o.is_some_and(|o| o.near < CLEAN_OPENING_M);
                if l.rows >= CLEAN_ROWS && !near(l.right_opening) && !near(l.left_opening) {
                    self.clean = Some(WorldLane::of(&l, pose));
                }
            }
            None => {
                self.lane = self
                    .lane
                    .and_then(|(l, age)| (age < STALE_STEPS).then_some((l, age + 1)));
            }
        }
    }

    /// What the route asks of the next junction, if anything: the command's turn or crossing,
    /// and on a road that bends (where the planner says "follow the lane", and the road ends
    /// ahead and opens on one side only) the bend's turn.
    fn manoeuvre_wanted(&self, command: Command) -> Option<Command> {
        match command {
            Command::Left | Command::Right | Command::Straight => Some(command),
            Command::LaneFollow => {
                let (l, _) = self.lane?;
                l.road_ends_m?;
                match (l.right_opening, l.left_opening) {
                    (Some(_), None) => Some(Command::Right),
                    (None, Some(_)) => Some(Command::Left),
                    _ => None,
                }
            }
        }
    }

    /// Where to aim through a junction that has opened in view, if one has: into the crossing
    /// road's right-hand lane for a turn, on along the held lane past the junction for going
    /// straight.
    fn plan(&self, command: Command, pose: &Pose) -> Option<Manoeuvre> {
        let (l, age) = self.lane?;
        if age > 0 {
            return None;
        }
        let seen = WorldLane::of(&l, pose);
        let held = match command {
            Command::Left | Command::Right => seen,
            _ => self.clean.unwrap_or(seen),
        };
        let w = held.road_width_m;
        let (opening, start) = match command {
            Command::Right => (l.right_opening, self.settings.turn_start_m[0]),
            Command::Left => (l.left_opening, self.settings.turn_start_m[1]),
            _ => (nearest(l.right_opening, l.left_opening), CLEAN_OPENING_M),
        };
        let o = opening?;
        if o.near > start {
            return None;
        }
        // The crossing road's width as seen, or ours where the view cut it short.
        let crossing = if o.far - o.near > 0.6 * w {
            o.far - o.near
        } else {
            w
        };
        let car = pose.position;
        // Turning right, the car keeps to the crossing road's near lane; turning left, it
        // crosses to the far one.
        let m = match command {
            Command::Right => Manoeuvre {
                lane: held.crossing(held.point(car, o.near + 0.25 * crossing, -0.25 * w), -1.0),
                end_m: TURN_END_M,
                turns: true,
            },
            Command::Left => Manoeuvre {
                lane: held.crossing(held.point(car, o.near + 0.75 * crossing, 0.75 * w), 1.0),
                end_m: TURN_END_M,
                turns: true,
            },
            _ => Manoeuvre {
                lane: WorldLane {
                    origin: held.point(car, 0.0, 0.0),
                    ..held
                },
                end_m: o.near + crossing + BEYOND_M,
                turns: false,
            },
        };
        Some(m)
    }

    /// Pure pursuit's steer towards `aim` (in the car's frame), from the rear axle.
    fn pursue(&self, aim: Vec2) -> f32 {
        let wb = self.car.wheelbase;
        let local = aim - Vec2::new(-wb / 2.0, 0.0);
        let alpha = local.y.atan2(local.x);
        let delta = (2.0 * wb * alpha.sin() / local.length().max(1.0)).atan();
        (-delta / self.car.max_steer_rad).clamp(-1.0, 1.0)
    }

    /// The distance from the car's front to the nearest obstacle on `path`, m.
    fn obstacle_gap(&self, view: &BirdsEye, path: Path) -> Option<f32> {
        let half = self.settings.corridor_m;
        (0..BirdsEye::ROWS).find_map(|i| {
            let (x, _) = BirdsEye::centre(i, 0);
            let c = match path {
                Path::Lane(l) => l.centre(x.min(lane::FAR_M)),
                Path::Line => 0.0,
            };
            let steps = (half / crate::birdseye::CELL_M) as i32;
            (-steps..=steps)
                .any(|k| view.at(x, c + k as f32 * crate::birdseye::CELL_M) == Cell::Obstacle)
                .then_some(x - self.car.length / 2.0)
        })
    }

    /// The PI speed controller's throttle (positive) or brake (negative).
    fn throttle(&mut self, target_kmh: f32, speed: f32) -> f32 {
        let err = target_kmh / 3.6 - speed;
        self.integral = (self.integral + err * DT).clamp(-5.0, 5.0);
        if target_kmh == 0.0 {
            -1.0
        } else {
            (0.45 * err + 0.08 * self.integral).clamp(-1.0, 1.0)
        }
    }
}

/// The nearer of two openings.
fn nearest(a: Option<Opening>, b: Option<Opening>) -> Option<Opening> {
    match (a, b) {
        (Some(a), Some(b)) => Some(if a.near <= b.near { a } else { b }),
        (a, b) => a.or(b),
    }
}

/// The path the car is following this step, for the obstacle check.
#[derive(Clone, Copy, Debug)]
enum Path {
    Lane(LaneEstimate),
    /// Straight ahead (in a manoeuvre, or with no lane in view).
    Line,
}
