//! The ground map: a raster of what covers every 12.5 cm of the town (lane, marking, sidewalk,
//! building, ...) and which way each lane runs. The camera reads its colours from it, and the
//! footprint fractions (off-road, opposite lane) and building collisions are measured on it.

use super::network::Network;
use super::style::TownStyle;
use crate::geom::{Aabb, Vec2, segment_distance};

/// Raster resolution: cells per metre.
pub const CELLS_PER_M: f32 = 8.0;
/// Lane headings are stored in 16 directions (22.5 degrees), ample to tell a lane from its opposite.
const HEADINGS: f32 = 16.0;

/// What covers a cell of ground. Stored in the low 4 bits of a cell; lane cells keep their
/// direction of travel in the high 4 bits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Surface {
    Offroad = 0,
    Sidewalk = 1,
    Curb = 2,
    Lane = 3,
    Junction = 4,
    CentreLine = 5,
    EdgeLine = 6,
    Building = 7,
}

impl Surface {
    pub fn from_code(code: u8) -> Surface {
        match code & 0x0f {
            1 => Surface::Sidewalk,
            2 => Surface::Curb,
            3 => Surface::Lane,
            4 => Surface::Junction,
            5 => Surface::CentreLine,
            6 => Surface::EdgeLine,
            7 => Surface::Building,
            _ => Surface::Offroad,
        }
    }
    /// Road surface a car may drive on (lanes, markings, junctions).
    pub fn is_road(self) -> bool {
        matches!(
            self,
            Surface::Lane | Surface::Junction | Surface::CentreLine | Surface::EdgeLine
        )
    }
}

/// Direction of travel of a lane cell, in sixteenths of a turn, if the cell belongs to a lane.
pub fn lane_heading(code: u8) -> Option<u8> {
    matches!(Surface::from_code(code), Surface::Lane | Surface::EdgeLine).then_some(code >> 4)
}

pub fn quantize_heading(yaw: f32) -> u8 {
    ((yaw / std::f32::consts::TAU * HEADINGS).round() as i32).rem_euclid(HEADINGS as i32) as u8
}

/// Whether two quantized headings point more than 90 degrees apart.
pub fn opposite(a: u8, b: u8) -> bool {
    let d = (a as i32 - b as i32).rem_euclid(16);
    d.min(16 - d) > 4
}

/// A building: an axis-aligned block of `height` metres.
#[derive(Clone, Debug)]
pub struct Building {
    pub rect: Aabb,
    pub height: f32,
    pub colour: [u8; 3],
}

/// Side of the square tiles the finished map is stored in: 8 x 8 cells, one 64-byte cache line,
/// so that neighbouring pixels of a frame mostly read the same line.
const TILE: usize = 8;

/// Where cell (cx, cy) is in a finished map's [`GroundMap::cells`], reading the map's edge for
/// cells beyond it: the edge is always off-road (nothing is painted or built there), and a
/// clamp is cheaper per pixel than a branch. A copy of the map's sizes in 32 bits, held in
/// registers by a loop over a frame's pixels, which then computes eight at a time.
#[derive(Clone, Copy, Debug)]
pub struct ClampedIndex {
    tiles_x: u32,
    max_x: i32,
    max_y: i32,
}

impl ClampedIndex {
    /// The index of cell (cx, cy) clamped to the map, as [`GroundMap::index`] gives it.
    #[inline(always)]
    pub fn at(self, cx: i32, cy: i32) -> u32 {
        const T: u32 = TILE as u32;
        let cx = cx.clamp(0, self.max_x) as u32;
        let cy = cy.clamp(0, self.max_y) as u32;
        ((cy / T) * self.tiles_x + cx / T) * (T * T) + (cy % T) * T + cx % T
    }
}

/// The ground map. While it is painted, `cells` is row-major; once finished, it is stored in
/// tiles (see [`GroundMap::index`]).
#[derive(Clone)]
pub struct GroundMap {
    pub origin: Vec2,
    /// Size in cells, multiples of the tile side.
    pub width: usize,
    pub height: usize,
    cells: Vec<u8>,
}

impl GroundMap {
    /// Position of cell (cx, cy) in the tiled storage.
    #[inline]
    pub fn index(&self, cx: usize, cy: usize) -> usize {
        ((cy / TILE) * (self.width / TILE) + cx / TILE) * (TILE * TILE)
            + (cy % TILE) * TILE
            + cx % TILE
    }

    /// The code of cell (cx, cy), or off-road outside the map.
    #[inline]
    pub fn code_at_cell(&self, cx: i32, cy: i32) -> u8 {
        if cx < 0 || cy < 0 || cx as usize >= self.width || cy as usize >= self.height {
            return Surface::Offroad as u8;
        }
        self.cells[self.index(cx as usize, cy as usize)]
    }

    /// Where cells are in [`GroundMap::cells`], for a loop over many (see [`ClampedIndex`]).
    pub fn clamped_index(&self) -> ClampedIndex {
        ClampedIndex {
            tiles_x: (self.width / TILE) as u32,
            max_x: self.width as i32 - 1,
            max_y: self.height as i32 - 1,
        }
    }

    /// The finished map's cells, in tiles ([`GroundMap::index`]).
    pub fn cells(&self) -> &[u8] {
        &self.cells
    }

    #[inline]
    pub fn code_at(&self, p: Vec2) -> u8 {
        self.code_at_cell(
            ((p.x - self.origin.x) * CELLS_PER_M) as i32,
            ((p.y - self.origin.y) * CELLS_PER_M) as i32,
        )
    }

    fn edge_is_offroad(&self) -> bool {
        let (w, h) = (self.width, self.height);
        (0..w).all(|x| self.cells[x] == 0 && self.cells[(h - 1) * w + x] == 0)
            && (0..h).all(|y| self.cells[y * w] == 0 && self.cells[y * w + w - 1] == 0)
    }

    fn into_tiles(mut self) -> GroundMap {
        let mut tiled = vec![0u8; self.cells.len()];
        for cy in 0..self.height {
            for cx in 0..self.width {
                tiled[self.index(cx, cy)] = self.cells[cy * self.width + cx];
            }
        }
        self.cells = tiled;
        self
    }

    pub fn surface_at(&self, p: Vec2) -> Surface {
        Surface::from_code(self.code_at(p))
    }

    pub fn bounds(&self) -> Aabb {
        Aabb {
            min: self.origin,
            max: self.origin
                + Vec2::new(self.width as f32, self.height as f32) * (1.0 / CELLS_PER_M),
        }
    }

    fn cell_center(&self, cx: usize, cy: usize) -> Vec2 {
        self.origin + Vec2::new(cx as f32 + 0.5, cy as f32 + 0.5) * (1.0 / CELLS_PER_M)
    }

    /// Index range of cells overlapping a rectangle (clamped to the map).
    fn cell_range(&self, min: Vec2, max: Vec2) -> (usize, usize, usize, usize) {
        let c =
            |v: f32, o: f32, n: usize| (((v - o) * CELLS_PER_M).floor().max(0.0) as usize).min(n);
        (
            c(min.x, self.origin.x, self.width),
            c(max.x, self.origin.x, self.width),
            c(min.y, self.origin.y, self.height),
            c(max.y, self.origin.y, self.height),
        )
    }

    /// Paints roads, junctions and buildings for a network. Returns the map and the buildings.
    pub fn paint(net: &Network, style: &TownStyle, margin: f32) -> (GroundMap, Vec<Building>) {
        let (mut lo, mut hi) = (Vec2::new(f32::MAX, f32::MAX), Vec2::new(f32::MIN, f32::MIN));
        for j in &net.junctions {
            lo = Vec2::new(lo.x.min(j.center.x), lo.y.min(j.center.y));
            hi = Vec2::new(hi.x.max(j.center.x), hi.y.max(j.center.y));
        }
        for r in &net.roads {
            for p in &r.centre.points {
                lo = Vec2::new(lo.x.min(p.x), lo.y.min(p.y));
                hi = Vec2::new(hi.x.max(p.x), hi.y.max(p.y));
            }
        }
        let origin = lo - Vec2::new(margin, margin);
        let size = hi - lo + Vec2::new(2.0 * margin, 2.0 * margin);
        let round = |v: f32| ((v * CELLS_PER_M).ceil() as usize).div_ceil(TILE) * TILE;
        let (width, height) = (round(size.x), round(size.y));
        let mut map = GroundMap {
            origin,
            width,
            height,
            cells: vec![Surface::Offroad as u8; width * height],
        };
        map.paint_roads(net, style);
        map.paint_junctions(net, style);
        let buildings = map.place_buildings(net, style);
        assert!(
            map.edge_is_offroad(),
            "the ground map edge must stay off-road (the renderer clamps to it)"
        );
        (map.into_tiles(), buildings)
    }

    fn paint_roads(&mut self, net: &Network, style: &TownStyle) {
        let rh = style.road_half_width();
        let reach = rh + style.sidewalk_width;
        let mut best = vec![f32::INFINITY; self.cells.len()];
        for road in &net.roads {
            let pl = &road.centre;
            for i in 0..pl.points.len().saturating_sub(1) {
                let (a, b) = (pl.points[i], pl.points[i + 1]);
                let seg_len = a.distance(b);
                let pad = Vec2::new(reach, reach);
                let min = Vec2::new(a.x.min(b.x), a.y.min(b.y)) - pad;
                let max = Vec2::new(a.x.max(b.x), a.y.max(b.y)) + pad;
                let (x0, x1, y0, y1) = self.cell_range(min, max);
                let fwd = quantize_heading((b - a).angle());
                let back = (fwd + 8) % 16;
                for cy in y0..y1 {
                    for cx in x0..x1 {
                        let p = self.cell_center(cx, cy);
                        let (d, t) = segment_distance(p, a, b);
                        let idx = cy * self.width + cx;
                        if d > reach || d >= best[idx] {
                            continue;
                        }
                        // The road's two end caps lie inside junction squares, which paint themselves.
                        if (t <= 0.0 && i == 0) || (t >= 1.0 && i + 2 == pl.points.len()) {
                            continue;
                        }
                        best[idx] = d;
                        let left = (b - a).cross(p - a) > 0.0;
                        let s = pl.cum[i] + t * seg_len;
                        self.cells[idx] = road_cell(style, d, s, if left { back } else { fwd });
                    }
                }
            }
        }
    }

    fn paint_junctions(&mut self, net: &Network, style: &TownStyle) {
        let rh = style.road_half_width();
        let jh = style.junction_half_size();
        let fillet = jh - rh;
        let sw = style.sidewalk_width;
        for j in &net.junctions {
            let c = j.center;
            let (x0, x1, y0, y1) = self.cell_range(c - Vec2::new(jh, jh), c + Vec2::new(jh, jh));
            for cy in y0..y1 {
                for cx in x0..x1 {
                    let d = self.cell_center(cx, cy) - c;
                    let (ax, ay) = (d.x.abs(), d.y.abs());
                    let arm_x = j.arms[if d.x >= 0.0 { 0 } else { 2 }];
                    let arm_y = j.arms[if d.y >= 0.0 { 1 } else { 3 }];
                    let surface = if (ay <= rh && (ax <= rh || arm_x)) || (ax <= rh && arm_y) {
                        Surface::Junction
                    } else if ax > rh && ay > rh && arm_x && arm_y {
                        // Rounded curb between two arms.
                        let corner = Vec2::new(jh * d.x.signum(), jh * d.y.signum());
                        let r = (d - corner).length();
                        if r > fillet {
                            Surface::Junction
                        } else if r > fillet - style.curb_width {
                            Surface::Curb
                        } else if r > fillet - sw {
                            Surface::Sidewalk
                        } else {
                            Surface::Offroad
                        }
                    } else {
                        // The side of a T junction without an arm: a straight curb and sidewalk.
                        let across = if !arm_x && ax > rh && (arm_y || ay <= rh) {
                            ax
                        } else {
                            ay
                        };
                        if across <= rh + style.curb_width {
                            Surface::Curb
                        } else if across <= rh + sw {
                            Surface::Sidewalk
                        } else {
                            Surface::Offroad
                        }
                    };
                    self.cells[cy * self.width + cx] = surface as u8;
                }
            }
        }
    }

    /// Builds on free land: first a row of buildings fronting each straight stretch of road just
    /// behind its sidewalk (a street), then a jittered lattice of lots over what is left. A lot
    /// is built only when it and its setback lie entirely off the road and sidewalk.
    fn place_buildings(&mut self, net: &Network, style: &TownStyle) -> Vec<Building> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(style.seed);
        let mut buildings = Vec::new();
        let front = style.road_half_width() + style.sidewalk_width + style.setback + 0.5;
        for road in &net.roads {
            let pts = &road.centre.points;
            for w in pts.windows(2) {
                let (a, b) = (w[0], w[1]);
                let len = a.distance(b);
                if len < style.lot_size.0 {
                    continue;
                }
                let t = (b - a).normalized();
                for side in [1.0f32, -1.0] {
                    let n = t.perp() * side;
                    let mut s = 0.0;
                    while s < len {
                        let width = rng.random_range(style.lot_size.0..=style.lot_size.1);
                        let depth = rng.random_range(style.lot_size.0..=style.lot_size.1 * 1.2);
                        let p0 = a + t * s + n * front;
                        let p1 = a + t * (s + width).min(len) + n * (front + depth);
                        let rect = Aabb {
                            min: Vec2::new(p0.x.min(p1.x), p0.y.min(p1.y)),
                            max: Vec2::new(p0.x.max(p1.x), p0.y.max(p1.y)),
                        };
                        self.try_build(rect, style, &mut rng, &mut buildings);
                        s += width + style.lot_gap;
                    }
                }
            }
        }
        let b = self.bounds();
        let step = style.lot_size.1 + style.lot_gap;
        let mut y = b.min.y + 1.0;
        while y + style.lot_size.0 < b.max.y {
            let mut x = b.min.x + 1.0;
            while x + style.lot_size.0 < b.max.x {
                let w = rng.random_range(style.lot_size.0..=style.lot_size.1);
                let h = rng.random_range(style.lot_size.0..=style.lot_size.1);
                let rect = Aabb {
                    min: Vec2::new(x, y),
                    max: Vec2::new(x + w, y + h),
                };
                self.try_build(rect, style, &mut rng, &mut buildings);
                x += step;
            }
            y += step;
        }
        buildings
    }

    fn try_build(
        &mut self,
        rect: Aabb,
        style: &TownStyle,
        rng: &mut impl rand::Rng,
        out: &mut Vec<Building>,
    ) {
        let height = rng.random_range(style.building_height.0..=style.building_height.1);
        let colour = style.building_palette[rng.random_range(0..style.building_palette.len())];
        let sb = Vec2::new(style.setback, style.setback);
        if !self.all_offroad(rect.min - sb, rect.max + sb) {
            return;
        }
        let (x0, x1, y0, y1) = self.cell_range(rect.min, rect.max);
        for cy in y0..y1 {
            for cx in x0..x1 {
                self.cells[cy * self.width + cx] = Surface::Building as u8;
            }
        }
        out.push(Building {
            rect,
            height,
            colour,
        });
    }

    fn all_offroad(&self, min: Vec2, max: Vec2) -> bool {
        if !self.bounds().contains(min) || !self.bounds().contains(max) {
            return false;
        }
        let (x0, x1, y0, y1) = self.cell_range(min, max);
        (y0..y1).all(|cy| {
            self.cells[cy * self.width + x0..cy * self.width + x1]
                .iter()
                .all(|&c| c == 0)
        })
    }
}

/// The cell `d` metres from a road's centreline at arc length `s`, on a lane heading `heading`.
fn road_cell(style: &TownStyle, d: f32, s: f32, heading: u8) -> u8 {
    let rh = style.road_half_width();
    let lane = Surface::Lane as u8 | heading << 4;
    let centre = if style.centre_double {
        (0.08..0.22).contains(&d)
    } else {
        d < 0.08 && (!style.centre_dashed || s.rem_euclid(9.0) < 3.0)
    };
    if centre {
        Surface::CentreLine as u8
    } else if d <= rh {
        if style.edge_lines && (rh - 0.45..rh - 0.3).contains(&d) {
            Surface::EdgeLine as u8 | heading << 4
        } else {
            lane
        }
    } else if d <= rh + style.curb_width {
        Surface::Curb as u8
    } else {
        Surface::Sidewalk as u8
    }
}
