//! Other road users for the "Navigation with dynamic obstacles" task: cars that follow their
//! lanes and pick a random way at each junction, and pedestrians who walk the sidewalks and now
//! and then cross the road. Both stop for what is in front of them. Everything is drawn from the
//! episode's seed.

use crate::camera::SegClass;
use crate::geom::{OrientedBox, Pose, Vec2};
use crate::render::ActorBox;
use crate::town::{Polyline, Town};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrafficConfig {
    pub vehicles: usize,
    pub pedestrians: usize,
}

const CAR_COLOURS: [[u8; 3]; 6] = [
    [180, 30, 30],
    [30, 60, 160],
    [220, 220, 220],
    [30, 30, 30],
    [200, 170, 40],
    [90, 110, 90],
];
const CLOTHES: [[u8; 3]; 5] = [
    [40, 40, 90],
    [120, 30, 30],
    [60, 90, 60],
    [200, 200, 190],
    [30, 30, 30],
];
const CAR_SPEED: f32 = 6.5;
const WALK_CLEARANCE: f32 = 15.0;

#[derive(Clone, Debug)]
struct Car {
    /// The lane or connector the car is on (`on_connector` tells which) and how far along.
    on_connector: bool,
    id: usize,
    s: f32,
    /// The connector (on a lane) or lane (on a connector) the car takes next, chosen on entry
    /// so that it can look ahead along it.
    next: usize,
    speed: f32,
    stuck_s: f32,
    pose: Pose,
    colour: [u8; 3],
}

#[derive(Clone, Debug)]
struct Walker {
    path: usize,
    s: f32,
    dir: f32,
    speed: f32,
    /// When crossing: from, to, fraction done.
    crossing: Option<(Vec2, Vec2, f32, usize)>,
    position: Vec2,
    yaw: f32,
    colour: [u8; 3],
}

#[derive(Clone, Debug, Default)]
pub struct Traffic {
    cars: Vec<Car>,
    walkers: Vec<Walker>,
    /// Sidewalk centrelines, two per road: left side at 2r, right side at 2r + 1.
    sidewalks: Vec<Polyline>,
    rng: Option<ChaCha8Rng>,
}

const CAR: (f32, f32, f32) = (4.4, 1.9, 1.5);
const PERSON: (f32, f32, f32) = (0.5, 0.5, 1.8);

fn path(town: &Town, on_connector: bool, id: usize) -> &Polyline {
    if on_connector {
        &town.network.connectors[id].path
    } else {
        &town.network.lanes[id].path
    }
}

impl Traffic {
    /// Places the traffic, keeping clear of `ego` (the episode's start).
    pub fn spawn(town: &Town, cfg: TrafficConfig, ego: Vec2, seed: u64) -> Traffic {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7aff_1c00);
        let net = &town.network;
        let mut cars = Vec::new();
        let mut free: Vec<usize> = (0..net.spawn_points.len())
            .filter(|&i| net.spawn_points[i].pose.position.distance(ego) > WALK_CLEARANCE)
            .collect();
        while cars.len() < cfg.vehicles && !free.is_empty() {
            let sp = net.spawn_points[free.swap_remove(rng.random_range(0..free.len()))];
            let outs = &net.lane_out[sp.lane];
            cars.push(Car {
                on_connector: false,
                id: sp.lane,
                s: sp.s,
                next: outs[rng.random_range(0..outs.len())],
                speed: 0.0,
                stuck_s: 0.0,
                pose: sp.pose,
                colour: CAR_COLOURS[rng.random_range(0..CAR_COLOURS.len())],
            });
        }
        let off = town.style.road_half_width() + town.style.sidewalk_width * 0.55;
        let sidewalks: Vec<Polyline> = net
            .roads
            .iter()
            .flat_map(|r| [r.centre.offset(off), r.centre.offset(-off)])
            .collect();
        let mut walkers = Vec::new();
        while walkers.len() < cfg.pedestrians && !sidewalks.is_empty() {
            let p = rng.random_range(0..sidewalks.len());
            let s = rng.random_range(0.0..sidewalks[p].length());
            let position = sidewalks[p].point_at(s);
            if position.distance(ego) < WALK_CLEARANCE {
                continue;
            }
            walkers.push(Walker {
                path: p,
                s,
                dir: if rng.random_bool(0.5) { 1.0 } else { -1.0 },
                speed: rng.random_range(1.0..1.6),
                crossing: None,
                position,
                yaw: 0.0,
                colour: CLOTHES[rng.random_range(0..CLOTHES.len())],
            });
        }
        Traffic {
            cars,
            walkers,
            sidewalks,
            rng: Some(rng),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.cars.is_empty() && self.walkers.is_empty()
    }

    fn car_box(c: &Car) -> OrientedBox {
        OrientedBox {
            pose: c.pose,
            length: CAR.0,
            width: CAR.1,
        }
    }

    fn walker_box(w: &Walker) -> OrientedBox {
        OrientedBox {
            pose: Pose {
                position: w.position,
                yaw: w.yaw,
            },
            length: PERSON.0,
            width: PERSON.1,
        }
    }

    /// Where every road user is now and will be in a second (so that crossing traffic is seen
    /// before it arrives), skipping car `skip`.
    fn obstacle_points(&self, skip: usize, out: &mut Vec<Vec2>) {
        out.clear();
        for (i, c) in self.cars.iter().enumerate() {
            if i != skip {
                out.push(c.pose.position);
                out.push(c.pose.position + c.pose.forward() * c.speed);
            }
        }
        for w in &self.walkers {
            out.push(w.position);
        }
    }

    /// Distance to the nearest road user in front of the ego car along its route (`path` from
    /// arc length `s`), for the expert's braking.
    pub fn obstacle_ahead(&self, path: &Polyline, s: f32, reach: f32) -> f32 {
        let mut pts = Vec::new();
        self.obstacle_points(usize::MAX, &mut pts);
        gap_along(|d| path.point_at(s + d), reach, &pts)
    }

    pub fn step(&mut self, town: &Town, ego: &OrientedBox, ego_speed: f32, dt: f32) {
        let Some(mut rng) = self.rng.take() else {
            return;
        };
        let mut pts = Vec::new();
        for i in 0..self.cars.len() {
            self.obstacle_points(i, &mut pts);
            pts.push(ego.pose.position);
            pts.push(ego.pose.position + ego.pose.forward() * ego_speed);
            let c = &self.cars[i];
            let (here, next) = (
                path(town, c.on_connector, c.id),
                path(town, !c.on_connector, c.next),
            );
            let ahead = |d: f32| {
                if c.s + d <= here.length() {
                    here.point_at(c.s + d)
                } else {
                    next.point_at(c.s + d - here.length())
                }
            };
            let gap = gap_along(ahead, 9.0, &pts);
            let c = &mut self.cars[i];
            let stuck = c.stuck_s > 6.0;
            let target = if gap < 9.0 && !stuck { 0.0 } else { CAR_SPEED };
            c.speed = if target > c.speed {
                (c.speed + 2.0 * dt).min(target)
            } else {
                (c.speed - 6.0 * dt).max(target)
            };
            c.stuck_s = if c.speed < 0.1 {
                c.stuck_s + dt
            } else if stuck {
                c.stuck_s - 3.0 * dt
            } else {
                0.0
            };
            c.s += c.speed * dt;
            while c.s > path(town, c.on_connector, c.id).length() {
                c.s -= path(town, c.on_connector, c.id).length();
                c.id = c.next;
                c.on_connector = !c.on_connector;
                c.next = if c.on_connector {
                    town.network.connectors[c.id].to_lane
                } else {
                    let outs = &town.network.lane_out[c.id];
                    outs[rng.random_range(0..outs.len())]
                };
            }
            let p = path(town, c.on_connector, c.id);
            c.pose = Pose {
                position: p.point_at(c.s),
                yaw: p.tangent_at(c.s).angle(),
            };
        }
        for i in 0..self.walkers.len() {
            let w = &self.walkers[i];
            let facing = Pose {
                position: w.position,
                yaw: w.yaw,
            };
            let blocked = self.cars.iter().any(|c| {
                let l = facing.to_local(c.pose.position);
                l.x > 0.0 && l.x < 4.0 && l.y.abs() < 2.0
            }) || (w.crossing.is_some()
                && ego.pose.to_local(w.position).x.abs() < 6.0
                && ego.pose.to_local(w.position).y.abs() < 2.5);
            let w = &mut self.walkers[i];
            let step = if blocked { 0.0 } else { w.speed * dt };
            if let Some((from, to, done, next)) = w.crossing {
                let done = done + step / from.distance(to).max(0.1);
                w.yaw = (to - from).angle();
                if done >= 1.0 {
                    w.crossing = None;
                    w.path = next;
                    w.s = self.sidewalks[next].project(to).s;
                    w.position = to;
                } else {
                    w.crossing = Some((from, to, done, next));
                    w.position = from.lerp(to, done);
                }
                continue;
            }
            let sw = &self.sidewalks[w.path];
            w.s += step * w.dir;
            if w.s <= 0.0 || w.s >= sw.length() {
                w.s = w.s.clamp(0.0, sw.length());
                w.dir = -w.dir;
            }
            w.position = sw.point_at(w.s);
            w.yaw = (sw.tangent_at(w.s) * w.dir).angle();
            // Now and then, mid-block, cross to the sidewalk opposite.
            let mid_block = w.s > 12.0 && w.s < sw.length() - 12.0;
            if mid_block && step > 0.0 && rng.random_bool((0.01 * dt as f64).min(1.0)) {
                let other = w.path ^ 1;
                let to =
                    self.sidewalks[other].point_at(self.sidewalks[other].project(w.position).s);
                w.crossing = Some((w.position, to, 0.0, other));
            }
        }
        self.rng = Some(rng);
    }

    /// What the ego car's footprint hits, if anything.
    pub fn collision(&self, ego: &OrientedBox) -> Option<crate::measure::CollisionKind> {
        use crate::measure::CollisionKind;
        if self.cars.iter().any(|c| Self::car_box(c).overlaps(ego)) {
            return Some(CollisionKind::Vehicle);
        }
        self.walkers
            .iter()
            .any(|w| Self::walker_box(w).overlaps(ego))
            .then_some(CollisionKind::Pedestrian)
    }

    pub fn actors(&self, out: &mut Vec<ActorBox>) {
        out.clear();
        out.extend(self.cars.iter().map(|c| ActorBox {
            pose: c.pose,
            length: CAR.0,
            width: CAR.1,
            height: CAR.2,
            colour: c.colour,
            class: SegClass::Vehicle,
        }));
        out.extend(self.walkers.iter().map(|w| ActorBox {
            pose: Pose {
                position: w.position,
                yaw: w.yaw,
            },
            length: PERSON.0,
            width: PERSON.1,
            height: PERSON.2,
            colour: w.colour,
            class: SegClass::Pedestrian,
        }));
    }

    /// Positions of every car and walker, for drawing maps.
    pub fn positions(&self) -> impl Iterator<Item = Vec2> + '_ {
        self.cars
            .iter()
            .map(|c| c.pose.position)
            .chain(self.walkers.iter().map(|w| w.position))
    }
}

/// Clearance around a path point within which a road user blocks it, metres.
const BLOCK_RADIUS: f32 = 2.2;

/// Arc distance along a path (given as `point(d)` for d metres ahead) to the first point that
/// lies within `BLOCK_RADIUS` of an obstacle, or infinity within `reach`.
fn gap_along(point: impl Fn(f32) -> Vec2, reach: f32, obstacles: &[Vec2]) -> f32 {
    let origin = point(0.0);
    let near: Vec<Vec2> = obstacles
        .iter()
        .copied()
        .filter(|o| o.distance(origin) < reach + BLOCK_RADIUS)
        .collect();
    if near.is_empty() {
        return f32::INFINITY;
    }
    let mut d = 1.0;
    while d <= reach {
        let p = point(d);
        if near.iter().any(|o| o.distance(p) < BLOCK_RADIUS) {
            return d;
        }
        d += 1.0;
    }
    f32::INFINITY
}
