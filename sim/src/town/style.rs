//! The two towns' blueprints: where the roads run and how the town looks.
//!
//! Like CARLA's Town01 and Town02, the towns differ in size, layout and style: Town01 is larger,
//! with wider roads, white dashed centre lines, grass verges and tall brick buildings; Town02 is
//! smaller and tighter, with narrower roads on lighter asphalt, a double yellow centre line, red
//! paving and low pastel houses. A network test checks that neither has dead ends.

use crate::error::SimError;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// The towns of the simulator. Town01 trains, Town02 only tests (as in CARLA CoRL2017).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum TownId {
    Town01,
    Town02,
}

impl TownId {
    pub const ALL: [TownId; 2] = [TownId::Town01, TownId::Town02];
    pub fn name(self) -> &'static str {
        match self {
            TownId::Town01 => "Town01",
            TownId::Town02 => "Town02",
        }
    }
}

impl fmt::Display for TownId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TownId {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, SimError> {
        TownId::ALL
            .into_iter()
            .find(|t| t.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| SimError::UnknownTown(s.to_string()))
    }
}

pub type Rgb = [u8; 3];

/// How a town's roads, pavements and buildings look, and how wide they are.
#[derive(Clone, Debug)]
pub struct TownStyle {
    pub lane_width: f32,
    pub sidewalk_width: f32,
    pub curb_width: f32,
    /// Extra half-size of junction squares beyond the road's half width: the curb corner radius.
    pub corner_radius: f32,
    /// Radius of the curves where a road bends without a junction.
    pub bend_radius: f32,
    pub asphalt: Rgb,
    pub centre_line: Rgb,
    pub centre_dashed: bool,
    pub centre_double: bool,
    pub edge_lines: bool,
    pub edge_line: Rgb,
    pub sidewalk: Rgb,
    pub curb: Rgb,
    pub ground: Rgb,
    pub building_palette: &'static [Rgb],
    pub building_height: (f32, f32),
    pub lot_size: (f32, f32),
    pub lot_gap: f32,
    pub setback: f32,
    pub window: Rgb,
    /// Seed of the town's building lots (fixed: a town is the same town every time).
    pub seed: u64,
}

impl TownStyle {
    /// Restyled copy number `k` of this style (`k` = 0 is the style itself): the same layout
    /// drawn with its lane, pavement and kerb widths, its buildings' setback, height and lot
    /// size, and its markings (edge lines or none; a dashed, solid or double centre line) drawn
    /// from `k`. A V trained on one town's copies learns what a road is rather than how wide
    /// that town's roads are, or which lines it paints. Colours are left to the material jitter
    /// ([`crate::EnvConfig::material_jitter`]).
    pub fn restyled(&self, k: u32) -> TownStyle {
        use rand::{Rng, SeedableRng};
        if k == 0 {
            return self.clone();
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.seed ^ (u64::from(k) << 32));
        let mut scale = |lo: f32, hi: f32| rng.random_range(lo..=hi);
        let mut s = self.clone();
        s.lane_width *= scale(0.85, 1.1);
        s.sidewalk_width *= scale(0.6, 1.15);
        s.curb_width *= scale(0.5, 1.2);
        s.setback *= scale(0.5, 1.5);
        let h = scale(0.5, 1.1);
        s.building_height = (s.building_height.0 * h, s.building_height.1 * h);
        let l = scale(0.7, 1.1);
        s.lot_size = (s.lot_size.0 * l, s.lot_size.1 * l);
        s.edge_lines = rng.random_bool(0.5);
        (s.centre_dashed, s.centre_double) = match rng.random_range(0..3) {
            0 => (true, false),
            1 => (false, false),
            _ => (false, true),
        };
        s
    }

    pub fn road_half_width(&self) -> f32 {
        self.lane_width
    }
    pub fn junction_half_size(&self) -> f32 {
        self.road_half_width() + self.corner_radius
    }
}

/// Nodes (metres) and the road edges between them, by node index.
pub struct Blueprint {
    pub nodes: Vec<(f32, f32)>,
    pub edges: Vec<(usize, usize)>,
    pub style: TownStyle,
}

fn grid(xs: &[f32], ys: &[f32], edges: &[Edge]) -> (Vec<(f32, f32)>, Vec<Cell>) {
    let nodes = ys
        .iter()
        .flat_map(|&y| xs.iter().map(move |&x| (x, y)))
        .collect();
    let id = |(c, r): Cell| r * xs.len() + c;
    (nodes, edges.iter().map(|&(a, b)| (id(a), id(b))).collect())
}

/// A grid node by (column, row), and an edge between two of them.
type Cell = (usize, usize);
type Edge = (Cell, Cell);

/// Horizontal edges along row `r` from column `c0` to `c1` and vertical ones along column `c`.
fn row(r: usize, c0: usize, c1: usize) -> Vec<Edge> {
    (c0..c1).map(|c| ((c, r), (c + 1, r))).collect()
}
fn col(c: usize, r0: usize, r1: usize) -> Vec<Edge> {
    (r0..r1).map(|r| ((c, r), (c, r + 1))).collect()
}

pub fn blueprint(town: TownId) -> Blueprint {
    match town {
        TownId::Town01 => {
            let xs = [0.0, 95.0, 190.0, 290.0, 390.0];
            let ys = [0.0, 110.0, 220.0, 330.0];
            let edges: Vec<_> = [
                row(0, 0, 4),
                row(3, 0, 4),
                row(1, 0, 4),
                row(2, 0, 1),
                row(2, 2, 4),
                col(0, 0, 3),
                col(4, 0, 3),
                col(1, 0, 1),
                col(1, 2, 3),
                col(2, 0, 3),
                col(3, 1, 2),
            ]
            .concat();
            let (nodes, edges) = grid(&xs, &ys, &edges);
            Blueprint {
                nodes,
                edges,
                style: TownStyle {
                    lane_width: 3.6,
                    sidewalk_width: 3.0,
                    curb_width: 0.3,
                    corner_radius: 4.5,
                    bend_radius: 14.0,
                    asphalt: [62, 62, 66],
                    centre_line: [225, 225, 220],
                    centre_dashed: true,
                    centre_double: false,
                    edge_lines: true,
                    edge_line: [215, 215, 210],
                    sidewalk: [158, 154, 148],
                    curb: [190, 188, 182],
                    ground: [78, 112, 56],
                    building_palette: &[
                        [150, 72, 56],
                        [170, 98, 70],
                        [196, 170, 130],
                        [120, 60, 50],
                        [160, 140, 120],
                    ],
                    building_height: (9.0, 26.0),
                    lot_size: (14.0, 24.0),
                    lot_gap: 3.0,
                    setback: 2.0,
                    window: [60, 80, 100],
                    seed: 0x7031,
                },
            }
        }
        TownId::Town02 => {
            let xs = [0.0, 70.0, 140.0, 205.0];
            let ys = [0.0, 65.0, 135.0, 200.0];
            let edges: Vec<_> = [
                row(0, 0, 3),
                row(3, 0, 3),
                row(1, 0, 3),
                row(2, 0, 1),
                row(2, 2, 3),
                col(0, 0, 3),
                col(3, 0, 3),
                col(1, 0, 3),
                col(2, 0, 1),
                col(2, 2, 3),
            ]
            .concat();
            let (nodes, edges) = grid(&xs, &ys, &edges);
            Blueprint {
                nodes,
                edges,
                style: TownStyle {
                    lane_width: 3.2,
                    sidewalk_width: 2.2,
                    curb_width: 0.2,
                    corner_radius: 4.0,
                    bend_radius: 11.0,
                    asphalt: [96, 93, 90],
                    centre_line: [222, 180, 40],
                    centre_dashed: false,
                    centre_double: true,
                    edge_lines: false,
                    edge_line: [200, 200, 200],
                    sidewalk: [150, 104, 92],
                    curb: [200, 196, 188],
                    ground: [120, 104, 76],
                    building_palette: &[
                        [232, 226, 210],
                        [214, 196, 170],
                        [180, 200, 210],
                        [230, 210, 180],
                        [200, 214, 190],
                    ],
                    building_height: (5.0, 12.0),
                    lot_size: (10.0, 15.0),
                    lot_gap: 2.5,
                    setback: 1.5,
                    window: [70, 70, 90],
                    seed: 0x7032,
                },
            }
        }
    }
}
