//! The road network built from a blueprint: junctions, roads, one lane each way, the connectors
//! that cross junctions, and the numbered spawn points.

use super::polyline::Polyline;
use super::style::Blueprint;
use crate::geom::{Pose, Vec2, wrap_angle};
use serde::{Deserialize, Serialize};

/// What a junction connector does to the heading.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Turn {
    Straight,
    Left,
    Right,
}

/// A junction: a square of road where three or four arms meet.
#[derive(Clone, Debug)]
pub struct Junction {
    pub center: Vec2,
    /// Arms present, in the order east, north, west, south.
    pub arms: [bool; 4],
}

/// A two-way road between two junctions; it may bend on the way.
#[derive(Clone, Debug)]
pub struct Road {
    pub centre: Polyline,
    pub from: usize,
    pub to: usize,
}

/// One lane of a road, in its direction of travel (traffic keeps right).
#[derive(Clone, Debug)]
pub struct Lane {
    pub path: Polyline,
    pub road: usize,
    /// Junction at the lane's start and end.
    pub from: usize,
    pub to: usize,
}

/// A path across a junction from the end of one lane to the start of another.
#[derive(Clone, Debug)]
pub struct Connector {
    pub path: Polyline,
    pub junction: usize,
    pub from_lane: usize,
    pub to_lane: usize,
    pub turn: Turn,
}

/// A numbered place where an episode may start or end: on a lane centre, facing along it.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct SpawnPoint {
    pub lane: usize,
    pub s: f32,
    pub pose: Pose,
}

#[derive(Clone, Debug)]
pub struct Network {
    pub junctions: Vec<Junction>,
    pub roads: Vec<Road>,
    pub lanes: Vec<Lane>,
    pub connectors: Vec<Connector>,
    /// For each lane, the connectors leaving its end.
    pub lane_out: Vec<Vec<usize>>,
    pub spawn_points: Vec<SpawnPoint>,
}

/// Distance between spawn points along a lane, and their clearance from the lane's ends.
const SPAWN_SPACING: f32 = 25.0;
const SPAWN_CLEAR_START: f32 = 6.0;
const SPAWN_CLEAR_END: f32 = 10.0;

fn arm_index(d: Vec2) -> usize {
    let a = d.angle();
    ((a / std::f32::consts::FRAC_PI_2).round() as i32).rem_euclid(4) as usize
}

fn cubic_bezier(p0: Vec2, p1: Vec2, p2: Vec2, p3: Vec2, n: usize) -> Vec<Vec2> {
    (0..=n)
        .map(|i| {
            let t = i as f32 / n as f32;
            let u = 1.0 - t;
            p0 * (u * u * u) + p1 * (3.0 * u * u * t) + p2 * (3.0 * u * t * t) + p3 * (t * t * t)
        })
        .collect()
}

impl Network {
    /// Builds the network. Blueprints are fixed data checked by tests, so a malformed one (a dead
    /// end, a ring without junctions) is a programming error and panics with the node in question.
    pub fn build(bp: &Blueprint) -> Network {
        let pos: Vec<Vec2> = bp.nodes.iter().map(|&(x, y)| Vec2::new(x, y)).collect();
        let mut adj: Vec<Vec<usize>> = vec![Vec::new(); pos.len()];
        for &(a, b) in &bp.edges {
            adj[a].push(b);
            adj[b].push(a);
        }
        let dir = |a: usize, b: usize| (pos[b] - pos[a]).normalized();
        let mut junction_of = vec![usize::MAX; pos.len()];
        let mut junctions = Vec::new();
        for (n, nb) in adj.iter().enumerate() {
            assert!(
                nb.is_empty() || nb.len() >= 2,
                "blueprint node {n} is a dead end"
            );
            if nb.len() >= 3 {
                let mut arms = [false; 4];
                for &m in nb {
                    arms[arm_index(dir(n, m))] = true;
                }
                junction_of[n] = junctions.len();
                junctions.push(Junction {
                    center: pos[n],
                    arms,
                });
            }
        }
        let style = &bp.style;
        let jh = style.junction_half_size();
        let r = style.bend_radius;

        // Walk every arm of every junction to the next junction; each road is found from both
        // ends, so the first directed edge of each walk is remembered.
        let mut seen = std::collections::HashSet::new();
        let mut roads = Vec::new();
        for (n, &j) in junction_of.iter().enumerate() {
            if j == usize::MAX {
                continue;
            }
            for &first in &adj[n] {
                if seen.contains(&(n, first)) {
                    continue;
                }
                let mut path = vec![n, first];
                while junction_of[*path.last().unwrap()] == usize::MAX {
                    let (prev, cur) = (path[path.len() - 2], path[path.len() - 1]);
                    let next = *adj[cur]
                        .iter()
                        .find(|&&m| m != prev)
                        .expect("degree-2 node");
                    path.push(next);
                    assert!(
                        path.len() <= pos.len() + 1,
                        "blueprint ring without a junction at node {n}"
                    );
                }
                let k = path.len();
                seen.insert((n, first));
                seen.insert((path[k - 1], path[k - 2]));
                let mut pts = vec![pos[n] + dir(n, first) * jh];
                for w in path.windows(3) {
                    let (d1, d2) = (dir(w[0], w[1]), dir(w[1], w[2]));
                    if d1.dot(d2) > 0.99 {
                        continue;
                    }
                    let b = pos[w[1]];
                    let (s, c) = (b - d1 * r, b - d1 * r + d2 * r);
                    let (a0, a1) = ((d2 * -1.0).angle(), d1.angle());
                    let sweep = wrap_angle(a1 - a0);
                    pts.push(s);
                    for i in 1..=12 {
                        pts.push(c + Vec2::from_angle(a0 + sweep * i as f32 / 12.0) * r);
                    }
                }
                pts.push(pos[path[k - 1]] - dir(path[k - 2], path[k - 1]) * jh);
                roads.push(Road {
                    centre: Polyline::new(pts),
                    from: j,
                    to: junction_of[path[k - 1]],
                });
            }
        }

        let half_lane = style.lane_width / 2.0;
        let mut lanes = Vec::new();
        for (i, road) in roads.iter().enumerate() {
            lanes.push(Lane {
                path: road.centre.offset(-half_lane),
                road: i,
                from: road.from,
                to: road.to,
            });
            lanes.push(Lane {
                path: road.centre.reversed().offset(-half_lane),
                road: i,
                from: road.to,
                to: road.from,
            });
        }

        let mut connectors = Vec::new();
        let mut lane_out = vec![Vec::new(); lanes.len()];
        for j in 0..junctions.len() {
            for (li, lin) in lanes.iter().enumerate().filter(|(_, l)| l.to == j) {
                for (lo, lout) in lanes.iter().enumerate().filter(|(_, l)| l.from == j) {
                    if lin.road == lout.road {
                        continue; // no U-turns
                    }
                    let (p, din) = (
                        *lin.path.points.last().unwrap(),
                        lin.path.tangent_at(lin.path.length()),
                    );
                    let (q, dout) = (lout.path.points[0], lout.path.tangent_at(0.0));
                    let turn = if din.dot(dout) > 0.7 {
                        Turn::Straight
                    } else if din.cross(dout) > 0.0 {
                        Turn::Left
                    } else {
                        Turn::Right
                    };
                    let (k1, k2) = match turn {
                        Turn::Straight => {
                            let l = p.distance(q) / 3.0;
                            (l, l)
                        }
                        _ => (
                            0.5523 * (q - p).dot(din).abs(),
                            0.5523 * (q - p).dot(dout).abs(),
                        ),
                    };
                    let pts = cubic_bezier(p, p + din * k1, q - dout * k2, q, 16);
                    lane_out[li].push(connectors.len());
                    connectors.push(Connector {
                        path: Polyline::new(pts),
                        junction: j,
                        from_lane: li,
                        to_lane: lo,
                        turn,
                    });
                }
            }
        }

        let mut spawn_points = Vec::new();
        for (li, lane) in lanes.iter().enumerate() {
            let mut s = SPAWN_CLEAR_START;
            while s <= lane.path.length() - SPAWN_CLEAR_END {
                let pose = Pose {
                    position: lane.path.point_at(s),
                    yaw: lane.path.tangent_at(s).angle(),
                };
                spawn_points.push(SpawnPoint { lane: li, s, pose });
                s += SPAWN_SPACING;
            }
        }
        Network {
            junctions,
            roads,
            lanes,
            connectors,
            lane_out,
            spawn_points,
        }
    }
}
