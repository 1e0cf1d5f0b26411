//! Towns: the road network, the ground map, the buildings and the route planner.
//!
//! A town is built once per process from its blueprint and shared (`Town::get` hands out an
//! `Arc`), because every environment in a worker drives in one of two fixed towns.

mod ground;
mod network;
mod polyline;
pub(crate) mod route;
mod style;

pub use ground::{
    Building, CELLS_PER_M, GroundMap, Surface, lane_heading, opposite, quantize_heading,
};
pub use network::{Connector, Junction, Lane, Network, Road, SpawnPoint, Turn};
pub use polyline::{Polyline, Projection};
pub use route::{Crossing, Route};
pub use style::{Rgb, TownId, TownStyle};

use crate::error::SimError;
use crate::geom::{Aabb, Vec2};
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock, PoisonError};

/// The most restyled copies of a town a run asks for (each holds a map of its own in memory:
/// Town01's is 15 MB).
pub const MAX_VARIANTS: u32 = 32;

/// A restyled copy of a town, by the town and the copy's number.
type CopyKey = (TownId, u32);

/// Land around the road network that is painted and built on, so the camera never sees the edge.
const MARGIN: f32 = 60.0;
/// Side of the buckets of the building index used to cull buildings before rendering.
const BUCKET: f32 = 32.0;

pub struct Town {
    pub id: TownId,
    /// Which restyled copy of the town this is ([`TownStyle::restyled`]; 0: the town itself).
    pub variant: u32,
    pub style: TownStyle,
    pub network: Network,
    pub ground: GroundMap,
    pub buildings: Vec<Building>,
    buckets: Vec<Vec<u32>>,
    buckets_x: usize,
    buckets_y: usize,
}

impl Town {
    /// The town, built on first use and shared afterwards.
    pub fn get(id: TownId) -> Arc<Town> {
        static CACHE: [OnceLock<Arc<Town>>; 2] = [OnceLock::new(), OnceLock::new()];
        CACHE[id as usize]
            .get_or_init(|| Arc::new(Town::build(id, 0)))
            .clone()
    }

    /// Restyled copy `k` of the town ([`TownStyle::restyled`]; 0 is [`Town::get`]), built on
    /// first use and shared afterwards. Its spawn points are its own: a copy's lanes are
    /// shorter or longer than the town's, so it may have more or fewer of them.
    pub fn variant(id: TownId, k: u32) -> Arc<Town> {
        static CACHE: OnceLock<Mutex<HashMap<CopyKey, Arc<Town>>>> = OnceLock::new();
        if k == 0 {
            return Town::get(id);
        }
        let mut cache = CACHE
            .get_or_init(Default::default)
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        cache
            .entry((id, k))
            .or_insert_with(|| Arc::new(Town::build(id, k)))
            .clone()
    }

    /// The spawn point of `copy` (a restyled copy of this town, [`Town::variant`]) that stands
    /// where this town's spawn point `index` does: on the same lane, the nearest to it. A
    /// copy's lanes are those of the town, a little shorter or longer, so the same route
    /// starts there. `None` when `index` is out of range or the copy's lane has no spawn point.
    pub fn spawn_in_copy(&self, copy: &Town, index: usize) -> Option<usize> {
        let sp = self.spawn_points().get(index)?;
        copy.spawn_points()
            .iter()
            .enumerate()
            .filter(|(_, c)| c.lane == sp.lane)
            .min_by(|(_, a), (_, b)| {
                let d = |c: &SpawnPoint| c.pose.position.distance(sp.pose.position);
                d(a).total_cmp(&d(b))
            })
            .map(|(i, _)| i)
    }

    pub fn by_name(name: &str) -> Result<Arc<Town>, SimError> {
        Ok(Town::get(name.parse()?))
    }

    fn build(id: TownId, variant: u32) -> Town {
        let mut bp = style::blueprint(id);
        bp.style = bp.style.restyled(variant);
        let network = Network::build(&bp);
        let (ground, buildings) = GroundMap::paint(&network, &bp.style, MARGIN);
        let bounds = ground.bounds();
        let buckets_x = ((bounds.max.x - bounds.min.x) / BUCKET).ceil() as usize;
        let buckets_y = ((bounds.max.y - bounds.min.y) / BUCKET).ceil() as usize;
        let mut buckets = vec![Vec::new(); buckets_x * buckets_y];
        for (i, b) in buildings.iter().enumerate() {
            let (x0, x1, y0, y1) =
                bucket_range(&bounds, b.rect.min, b.rect.max, buckets_x, buckets_y);
            for by in y0..=y1 {
                for bx in x0..=x1 {
                    buckets[by * buckets_x + bx].push(i as u32);
                }
            }
        }
        Town {
            id,
            variant,
            style: bp.style,
            network,
            ground,
            buildings,
            buckets,
            buckets_x,
            buckets_y,
        }
    }

    pub fn spawn_points(&self) -> &[network::SpawnPoint] {
        &self.network.spawn_points
    }

    pub fn spawn_point(&self, index: usize) -> Result<&network::SpawnPoint, SimError> {
        self.network
            .spawn_points
            .get(index)
            .ok_or_else(|| SimError::SpawnOutOfRange {
                town: self.id.to_string(),
                index,
                count: self.network.spawn_points.len(),
            })
    }

    /// Indices of the buildings that may lie within `radius` of `p`, each once, in index order.
    pub fn buildings_near(&self, p: Vec2, radius: f32, out: &mut Vec<u32>) {
        out.clear();
        let bounds = self.ground.bounds();
        let r = Vec2::new(radius, radius);
        let (x0, x1, y0, y1) = bucket_range(&bounds, p - r, p + r, self.buckets_x, self.buckets_y);
        for by in y0..=y1 {
            for bx in x0..=x1 {
                out.extend_from_slice(&self.buckets[by * self.buckets_x + bx]);
            }
        }
        out.sort_unstable();
        out.dedup();
    }
}

fn bucket_range(
    bounds: &Aabb,
    min: Vec2,
    max: Vec2,
    nx: usize,
    ny: usize,
) -> (usize, usize, usize, usize) {
    let f = |v: f32, o: f32, n: usize| (((v - o) / BUCKET).floor().max(0.0) as usize).min(n - 1);
    (
        f(min.x, bounds.min.x, nx),
        f(max.x, bounds.min.x, nx),
        f(min.y, bounds.min.y, ny),
        f(max.y, bounds.min.y, ny),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::{OrientedBox, Pose};

    /// A town (or a restyled copy) has junctions of both kinds, buildings, spawn points that sit
    /// in their lanes, and no dead ends.
    fn assert_drivable(t: &Town) {
        let name = format!("{} copy {}", t.id, t.variant);
        let arms = |n: usize| {
            t.network
                .junctions
                .iter()
                .filter(|j| j.arms.iter().filter(|&&x| x).count() == n)
                .count()
        };
        let (four, three) = (arms(4), arms(3));
        assert!(
            four >= 1 && three >= 2,
            "{name}: {four} four-way and {three} T junctions"
        );
        assert!(
            t.buildings.len() > 40,
            "{name} has {} buildings",
            t.buildings.len()
        );
        assert!(t.spawn_points().len() > 40, "{name}");
        assert!(t.network.lane_out.iter().all(|o| !o.is_empty()), "{name}");
        for sp in t.spawn_points() {
            let code = t.ground.code_at(sp.pose.position);
            assert_eq!(
                Surface::from_code(code),
                Surface::Lane,
                "{name} spawn at {:?}",
                sp.pose
            );
            assert!(!opposite(
                lane_heading(code).unwrap(),
                quantize_heading(sp.pose.yaw)
            ));
        }
    }

    #[test]
    fn towns_differ_and_are_drivable() {
        let (a, b) = (Town::get(TownId::Town01), Town::get(TownId::Town02));
        assert!(a.ground.width * a.ground.height > 2 * b.ground.width * b.ground.height);
        assert_drivable(&a);
        assert_drivable(&b);
        assert_ne!(a.style.lane_width, b.style.lane_width);
    }

    #[test]
    fn restyled_copies_are_drivable_and_differ() {
        let base = Town::get(TownId::Town01);
        assert!(Arc::ptr_eq(&Town::variant(TownId::Town01, 0), &base));
        let copies: Vec<_> = (1..=6).map(|k| Town::variant(TownId::Town01, k)).collect();
        for t in &copies {
            assert_drivable(t);
            assert_ne!(t.style.lane_width, base.style.lane_width);
            assert!(
                (3.0..4.0).contains(&t.style.lane_width)
                    && (1.8..3.5).contains(&t.style.sidewalk_width),
                "{:?}",
                t.style
            );
        }
        assert!(Arc::ptr_eq(&Town::variant(TownId::Town01, 3), &copies[2]));
        // The markings vary, too: some copies have edge lines, some not.
        assert!(copies.iter().any(|t| t.style.edge_lines));
        assert!(copies.iter().any(|t| !t.style.edge_lines));
        assert_drivable(&Town::variant(TownId::Town02, 1));
    }

    #[test]
    fn every_spawn_point_has_its_place_in_every_copy() {
        for id in TownId::ALL {
            let town = Town::get(id);
            // Built outside the cache, so that the test holds one copy at a time.
            for k in 1..=32 {
                let copy = Town::build(id, k);
                for (i, sp) in town.spawn_points().iter().enumerate() {
                    let j = town
                        .spawn_in_copy(&copy, i)
                        .unwrap_or_else(|| panic!("{id} spawn {i} has no place in copy {k}"));
                    let there = copy.spawn_points()[j];
                    assert_eq!(there.lane, sp.lane);
                    assert!(
                        there.pose.position.distance(sp.pose.position) < 2.0,
                        "{id} spawn {i} in copy {k}: {:?} against {:?}",
                        there.pose,
                        sp.pose
                    );
                }
            }
        }
        assert_eq!(
            Town::get(TownId::Town01).spawn_in_copy(&Town::get(TownId::Town01), 5),
            Some(5)
        );
    }

    #[test]
    fn footprint_in_lane_touches_no_sidewalk() {
        let t = Town::get(TownId::Town01);
        let sp = t.spawn_points()[3];
        let fp = OrientedBox {
            pose: sp.pose,
            length: 4.5,
            width: 2.0,
        };
        let mut pts = Vec::new();
        fp.sample_points(0.25, &mut pts);
        assert!(pts.iter().all(|&p| t.ground.surface_at(p).is_road()));
        let moved = Pose {
            position: sp.pose.to_world(Vec2::new(0.0, -t.style.lane_width)),
            ..sp.pose
        };
        assert_ne!(t.ground.surface_at(moved.position), Surface::Lane);
    }

    #[test]
    fn unknown_town_is_a_clear_error() {
        let err = Town::by_name("Town07").err().unwrap();
        assert_eq!(
            err.to_string(),
            "unknown town 'Town07': expected Town01 or Town02"
        );
    }
}
