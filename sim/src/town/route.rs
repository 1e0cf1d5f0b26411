//! The shortest-route planner over the lane graph (Dijkstra), used for the distance to the goal,
//! the time-out and the expert's path.

use super::Town;
use super::network::Turn;
use super::polyline::Polyline;
use crate::error::SimError;
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// A planned route from a spawn point to a goal spawn point.
#[derive(Clone, Debug)]
pub struct Route {
    pub path: Polyline,
    /// Lanes driven, in order (the first and last only in part).
    pub lanes: Vec<usize>,
    /// Connectors taken across junctions, in order.
    pub connectors: Vec<usize>,
    /// Turns: junction turns plus the road's bends, one per 90 degrees they add up to, rounded
    /// (so more than 45 degrees of bend is a turn).
    pub turns: usize,
    /// The turns taken at junctions alone (left or right onto another road).
    pub junction_turns: usize,
    /// How far the road itself bends along the route, in radians summed over its curves
    /// (junction connectors not counted).
    pub bend_rad: f32,
    /// Where the route crosses each junction, in order: what the planner's command
    /// ([`crate::command`]) is read from.
    pub crossings: Vec<Crossing>,
}

/// One junction crossed by a route: the connector's stretch of the route's path and its turn.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Crossing {
    /// Arc length along the route where the connector starts (the junction's edge), m.
    pub start_m: f32,
    /// Arc length where it ends and the next lane begins, m.
    pub end_m: f32,
    pub turn: Turn,
}

impl Route {
    pub fn length_m(&self) -> f32 {
        self.path.length()
    }
}

/// Costs and predecessor connectors of a single-source search from a spawn point.
pub(crate) struct Search {
    /// Route length (m) to the start of each lane.
    pub dist: Vec<f32>,
    pub via: Vec<usize>,
}

/// Total order on costs for the heap (costs are finite, non-negative lengths).
#[derive(PartialEq)]
struct Cost(f32);
impl Eq for Cost {}
impl PartialOrd for Cost {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Cost {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&o.0)
    }
}

impl Town {
    pub(crate) fn search(&self, start: usize) -> Search {
        let net = &self.network;
        let sp = &net.spawn_points[start];
        let n = net.lanes.len();
        let (mut dist, mut via) = (vec![f32::INFINITY; n], vec![usize::MAX; n]);
        let mut heap = BinaryHeap::new();
        let to_end = net.lanes[sp.lane].path.length() - sp.s;
        let relax = |lane: usize,
                     base: f32,
                     dist: &mut Vec<f32>,
                     via: &mut Vec<usize>,
                     heap: &mut BinaryHeap<_>| {
            for &c in &net.lane_out[lane] {
                let con = &net.connectors[c];
                let d = base + con.path.length();
                if d < dist[con.to_lane] {
                    dist[con.to_lane] = d;
                    via[con.to_lane] = c;
                    heap.push((Reverse(Cost(d)), con.to_lane));
                }
            }
        };
        relax(sp.lane, to_end, &mut dist, &mut via, &mut heap);
        while let Some((Reverse(Cost(d)), lane)) = heap.pop() {
            if d > dist[lane] {
                continue;
            }
            relax(
                lane,
                d + net.lanes[lane].path.length(),
                &mut dist,
                &mut via,
                &mut heap,
            );
        }
        Search { dist, via }
    }

    /// Length (m) of the shortest route from spawn point `start` to `goal`, from a finished search.
    pub(crate) fn route_length(&self, search: &Search, start: usize, goal: usize) -> f32 {
        let (a, b) = (
            &self.network.spawn_points[start],
            &self.network.spawn_points[goal],
        );
        if a.lane == b.lane && b.s > a.s {
            return b.s - a.s;
        }
        search.dist[b.lane] + b.s
    }

    /// Length (m) of the shortest way from spawn point `goal`, driving on, back to it: the
    /// block a car must go round once it has passed its goal. `None` when no lane leads back.
    pub fn loop_length(&self, goal: usize) -> Result<Option<f32>, SimError> {
        self.spawn_point(goal)?;
        let search = self.search(goal);
        let len = self.route_length(&search, goal, goal);
        Ok(len.is_finite().then_some(len))
    }

    /// The shortest route from spawn point `start` to spawn point `goal`.
    pub fn plan(&self, start: usize, goal: usize) -> Result<Route, SimError> {
        self.spawn_point(start)?;
        self.spawn_point(goal)?;
        let net = &self.network;
        let (a, b) = (net.spawn_points[start], net.spawn_points[goal]);
        if a.lane == b.lane && b.s > a.s {
            return Ok(self.assemble(&[a.lane], &[], a.s, b.s));
        }
        let search = self.search(start);
        if !search.dist[b.lane].is_finite() {
            return Err(SimError::NoRoute {
                town: self.id.to_string(),
                start,
                goal,
            });
        }
        let (mut lanes, mut cons) = (vec![b.lane], Vec::new());
        let mut lane = b.lane;
        // Walk the predecessors back to the start lane (which the route may also re-enter).
        loop {
            let c = search.via[lane];
            cons.push(c);
            lane = net.connectors[c].from_lane;
            lanes.push(lane);
            if lane == a.lane {
                break;
            }
        }
        lanes.reverse();
        cons.reverse();
        Ok(self.assemble(&lanes, &cons, a.s, b.s))
    }

    fn assemble(&self, lanes: &[usize], cons: &[usize], s0: f32, s1: f32) -> Route {
        let net = &self.network;
        let mut path = Polyline::default();
        let mut junction_turns = 0;
        let mut crossings = Vec::with_capacity(cons.len());
        // The road's own bends, summed over the lanes: a corner may span two lanes' ends.
        let mut bend = 0.0;
        for (i, &l) in lanes.iter().enumerate() {
            let lane = &net.lanes[l].path;
            let from = if i == 0 { s0 } else { 0.0 };
            let to = if i + 1 == lanes.len() {
                s1
            } else {
                lane.length()
            };
            bend += lane.turning(from, to);
            path.extend(&lane.slice(from, to));
            if let Some(&c) = cons.get(i) {
                let (start_m, turn) = (path.length(), net.connectors[c].turn);
                path.extend(&net.connectors[c].path);
                junction_turns += (turn != Turn::Straight) as usize;
                crossings.push(Crossing {
                    start_m,
                    end_m: path.length(),
                    turn,
                });
            }
        }
        Route {
            path,
            lanes: lanes.to_vec(),
            connectors: cons.to_vec(),
            turns: junction_turns + bends(bend),
            junction_turns,
            bend_rad: bend,
            crossings,
        }
    }
}

/// The turns that `turning` radians of road bend make: one per quarter turn, rounded, so that
/// bends of more than 45 degrees in all make a turn. (Counting whole quarter turns only, as this
/// once did, made a 90-degree corner whose arc sums to 89.99 degrees no turn at all: 7 of
/// Town02's 25 Straight routes went round a corner.)
fn bends(turning: f32) -> usize {
    (turning / std::f32::consts::FRAC_PI_2).round() as usize
}

#[cfg(test)]
mod tests {
    use super::bends;
    use crate::town::{Town, TownId};

    #[test]
    fn a_bend_of_more_than_45_degrees_is_a_turn() {
        let deg = |d: f32| d.to_radians();
        assert_eq!(bends(deg(20.0)), 0);
        assert_eq!(bends(deg(44.0)), 0);
        assert_eq!(bends(deg(46.0)), 1);
        assert_eq!(bends(deg(89.99)), 1);
        assert_eq!(bends(deg(90.0)), 1);
        assert_eq!(bends(deg(180.0)), 2);
        // Town02's spawn points 17 -> 49 go round one of the town's rounded corners.
        let t = Town::get(TownId::Town02);
        let r = t.plan(17, 49).unwrap();
        assert!(
            (r.path.turning(0.0, r.length_m()).to_degrees() - 90.0).abs() < 1.0,
            "the route turns {} degrees",
            r.path.turning(0.0, r.length_m()).to_degrees()
        );
        assert_eq!(r.turns, 1);
    }

    #[test]
    fn route_within_one_lane_is_the_gap_between_spawn_points() {
        let t = Town::get(TownId::Town01);
        let sps = t.spawn_points();
        let i = (0..sps.len() - 1)
            .find(|&i| sps[i].lane == sps[i + 1].lane)
            .unwrap();
        let r = t.plan(i, i + 1).unwrap();
        assert!((r.length_m() - 25.0).abs() < 0.01, "{}", r.length_m());
        assert_eq!(r.turns, 0);
    }

    #[test]
    fn routes_are_at_least_as_long_as_the_straight_line_and_consistent() {
        for id in TownId::ALL {
            let t = Town::get(id);
            let n = t.spawn_points().len();
            for (a, b) in [(0, n - 1), (n / 3, n / 2), (n - 2, 1), (5, 4)] {
                let r = t.plan(a, b).unwrap();
                let (pa, pb) = (
                    t.spawn_points()[a].pose.position,
                    t.spawn_points()[b].pose.position,
                );
                assert!(r.length_m() + 0.01 >= pa.distance(pb));
                let search = t.search(a);
                assert!((t.route_length(&search, a, b) - r.length_m()).abs() < 0.5);
                assert!(r.path.points[0].distance(pa) < 0.01);
                assert!(r.path.points.last().unwrap().distance(pb) < 0.01);
            }
        }
    }

    #[test]
    fn going_backwards_needs_a_loop_around_the_block() {
        let t = Town::get(TownId::Town02);
        let sps = t.spawn_points();
        let i = (0..sps.len() - 1)
            .find(|&i| sps[i].lane == sps[i + 1].lane)
            .unwrap();
        let r = t.plan(i + 1, i).unwrap();
        assert!(r.length_m() > 100.0, "{}", r.length_m());
        assert!(r.turns >= 2);
    }
}
