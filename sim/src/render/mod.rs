//! The renderer: a perspective-correct picture of the town from the front camera, in RGB and in
//! semantic classes.
//!
//! Every pixel casts its ray. Rays that point down meet the ground plane, whose colour comes from
//! the ground map; before that they may meet a building wall. Walls are found per horizontal
//! direction, not per pixel: a frame first fills, for each of a few hundred direction bins, the
//! nearest wall hits (a 1D depth buffer, as in a ray-casting game), and each pixel then only
//! compares its ground distance with its bin's walls and the height its ray has at each. Cars
//! and pedestrians are boxes, tested only over their projected screen rectangle.
//!
//! The camera has no roll, so a row's rays share their forward and vertical parts and meet the
//! ground at one ray parameter. A frame is drawn row by row: first the ground under the whole
//! row, in branch-free passes that the compiler vectorises (`Scene::ground_row`), then walls
//! and sky over it pixel by pixel. What depends only on the frame (light, fog, surface colours,
//! each wall hit's fog and albedo, the cloud texture's column per direction) is tabulated before the
//! pixels, and on x86-64 the loop is compiled for AVX2 when the CPU has it. None of this changes
//! a pixel: `cargo run --release -p sim --example frame_digest` prints the same digest as before.

mod noise;
mod scene;

use crate::camera::{CameraConfig, Frame, Rays, SegClass, SegFrame};
use crate::error::SimError;
use crate::geom::{Pose, Vec2};
use crate::town::Town;
use crate::weather::Look;
use noise::{NoiseTables, PUDDLE_SIDE, hash2, noise_tables};
#[cfg(target_arch = "x86_64")]
use scene::draw_town_avx2;
use scene::{GroundRow, Prepared, Scene, Target, WallHit, Walls, draw_town, mix, to_byte, unit};

/// A box-shaped actor the camera can see: another vehicle or a pedestrian.
#[derive(Clone, Copy, Debug)]
pub struct ActorBox {
    pub pose: Pose,
    pub length: f32,
    pub width: f32,
    pub height: f32,
    pub colour: [u8; 3],
    pub class: SegClass,
}

pub(super) const FOG_STEPS: usize = 512;

/// How far past the camera's sides (radians, about 3 degrees) a building's corners must all be
/// for the building to be skipped without its angles.
const BEHIND: f32 = 0.05;

/// Wall hits kept per direction bin: enough to see a tall building over a low one.
pub(super) const HITS: usize = 3;

pub struct Renderer {
    rays: Rays,
    hits: Vec<WallHit>,
    counts: Vec<u8>,
    depth: Vec<f32>,
    /// One row of the frame in float colour, converted to bytes once the row is drawn.
    row_colour: Vec<f32>,
    ground_row: GroundRow,
    /// Per frame: each direction bin's column in the cloud texture.
    cloud_columns: Vec<u32>,
    /// Where the puddle texture holds a puddle, for the puddle level it was computed for.
    puddles: Vec<bool>,
    puddle_level: f32,
    /// Fog over each pixel's ground distance, and over a wall's distance in `FOG_STEPS` steps
    /// to the farthest wall drawn, for the fog density they were computed for.
    ground_fog: Vec<f32>,
    wall_fog: Vec<f32>,
    fog_density: f32,
    near: Vec<u32>,
    /// Per frame: each direction bin's world direction and its reciprocals.
    bin_world: Vec<(Vec2, Vec2)>,
    /// Whether every bin looks more than `BEHIND` radians inside the sides, so that a
    /// building wholly behind the camera can be skipped at once.
    cull_behind: bool,
    /// Each surface's colour gains (red, green, blue), by surface code: all 1 draws the town
    /// as it is. [`Renderer::set_material_gains`].
    material_gains: MaterialGains,
}

/// Colour gains per [`crate::town::Surface`] code and channel (buildings: their walls).
pub type MaterialGains = [[f32; 3]; 8];

/// The gains that leave every colour as the town has it.
pub const NO_MATERIAL_GAINS: MaterialGains = [[1.0; 3]; 8];

impl Renderer {
    pub fn new(cfg: &CameraConfig) -> Result<Renderer, SimError> {
        cfg.validate()?;
        let rays = Rays::new(cfg);
        let bins = rays.bin_angles.len();
        Ok(Renderer {
            hits: vec![WallHit::default(); bins * HITS],
            counts: vec![0; bins],
            depth: vec![0.0; cfg.width * cfg.height],
            row_colour: vec![0.0; cfg.width * 3],
            ground_row: GroundRow::new(cfg.width),
            cloud_columns: vec![0; bins],
            puddles: vec![false; PUDDLE_SIDE * PUDDLE_SIDE],
            puddle_level: f32::NAN,
            ground_fog: vec![0.0; cfg.width * cfg.height],
            wall_fog: vec![0.0; FOG_STEPS],
            fog_density: f32::NAN,
            near: Vec::new(),
            bin_world: vec![(Vec2::new(0.0, 0.0), Vec2::new(0.0, 0.0)); bins],
            cull_behind: rays
                .bin_angles
                .iter()
                .all(|a| a.abs() < std::f32::consts::FRAC_PI_2 - 2.0 * BEHIND),
            rays,
            material_gains: NO_MATERIAL_GAINS,
        })
    }

    /// Draws every surface of the town with its colour scaled by `gains` (texture
    /// randomisation: the same town in other materials), until set again.
    pub fn set_material_gains(&mut self, gains: MaterialGains) {
        self.material_gains = gains;
    }

    pub fn config(&self) -> &CameraConfig {
        &self.rays.cfg
    }

    /// Fills each direction bin with its nearest wall hits within `max_dist` (with their fog,
    /// tabulated in `fog_step` steps).
    fn cast_walls(&mut self, town: &Town, cam: Vec2, yaw: f32, max_dist: f32, fog_step: f32) {
        self.counts.fill(0);
        town.buildings_near(cam, max_dist, &mut self.near);
        let angles = &self.rays.bin_angles;
        let (lo, hi) = (angles[0], angles[angles.len() - 1]);
        let (sy, cy) = yaw.sin_cos();
        let scale = (angles.len() - 1) as f32 / (hi - lo);
        // Each bin's direction turned by the car's heading, and its reciprocals.
        for (world, &(c, sn)) in self.bin_world.iter_mut().zip(&self.rays.bin_dirs) {
            let dir = Vec2::new(c * cy - sn * sy, c * sy + sn * cy);
            *world = (dir, Vec2::new(1.0 / dir.x, 1.0 / dir.y));
        }
        // Buildings wholly behind the camera are skipped before their corners' angles are
        // taken: every corner more than BEHIND radians past the side, where no bin looks
        // (`Renderer::new` checks that the bins keep this far from the sides).
        let behind = |rel: Vec2| rel.x * cy + rel.y * sy < -BEHIND * (rel.x.abs() + rel.y.abs());
        for &bi in &self.near {
            let rect = town.buildings[bi as usize].rect;
            let corners = [
                rect.min,
                Vec2::new(rect.max.x, rect.min.y),
                rect.max,
                Vec2::new(rect.min.x, rect.max.y),
            ];
            if self.cull_behind && corners.iter().all(|&c| behind(c - cam)) {
                continue;
            }
            let (mut amin, mut amax) = (f32::MAX, f32::MIN);
            for c in corners {
                let a = crate::geom::wrap_angle((c - cam).angle() - yaw);
                amin = amin.min(a);
                amax = amax.max(a);
            }
            // A span of more than half a turn wraps behind the camera (a building seen from
            // outside subtends less), so it cannot be in view.
            if amax - amin > std::f32::consts::PI || amax < lo || amin > hi {
                continue;
            }
            let b0 = ((amin - lo) * scale).floor().max(0.0) as usize;
            let b1 = (((amax - lo) * scale).ceil() as usize).min(angles.len() - 1);
            for (b, &(dir, inv)) in self.bin_world.iter().enumerate().take(b1 + 1).skip(b0) {
                let Some((dist, face)) = rect.ray_entry_inv(cam, dir, inv) else {
                    continue;
                };
                if dist > max_dist {
                    continue;
                }
                let slot = &mut self.hits[b * HITS..(b + 1) * HITS];
                let n = self.counts[b] as usize;
                let mut k = n.min(HITS);
                if k == HITS && dist >= slot[HITS - 1].dist {
                    continue;
                }
                if k == HITS {
                    k -= 1;
                }
                while k > 0 && slot[k - 1].dist > dist {
                    slot[k] = slot[k - 1];
                    k -= 1;
                }
                let building = &town.buildings[bi as usize];
                slot[k] = WallHit {
                    dist,
                    height: building.height,
                    face,
                    albedo: unit(building.colour),
                    fog: self.wall_fog[((dist / fog_step) as usize).min(FOG_STEPS - 1)],
                };
                self.counts[b] = (n + 1).min(HITS) as u8;
            }
        }
    }

    /// Renders the view from a car at `pose`. `noise_seed` draws the rain streaks, so a frame is
    /// a pure function of its inputs.
    #[allow(clippy::too_many_arguments)]
    pub fn render(
        &mut self,
        town: &Town,
        look: &Look,
        pose: Pose,
        actors: &[ActorBox],
        noise_seed: u64,
        frame: &mut Frame,
        mut seg: Option<&mut SegFrame>,
    ) {
        let (w, h) = (self.rays.cfg.width, self.rays.cfg.height);
        if frame.width != w || frame.height != h {
            *frame = Frame::new(w, h);
        }
        if let Some(s) = seg.as_deref_mut()
            && (s.width != w || s.height != h)
        {
            *s = SegFrame::new(w, h);
        }
        let cam = pose.to_world(Vec2::new(self.rays.cfg.forward_m, 0.0));
        let max_dist = (3.0 / look.fog_density).min(220.0);
        // Fog as tables: exp per pixel would cost more than the rest of a pixel.
        let fog_step = max_dist / (FOG_STEPS - 1) as f32;
        if self.fog_density != look.fog_density {
            for (f, r) in self.ground_fog.iter_mut().zip(&self.rays.pixels) {
                *f = 1.0 - (-r.ground_dist * look.fog_density).exp();
            }
            for (k, f) in self.wall_fog.iter_mut().enumerate() {
                *f = 1.0 - (-(k as f32 * fog_step) * look.fog_density).exp();
            }
            self.fog_density = look.fog_density;
        }
        self.cast_walls(town, cam, pose.yaw, max_dist, fog_step);
        let puddle_level = look.puddles * 0.55;
        if self.puddle_level != puddle_level {
            for (p, &n) in self.puddles.iter_mut().zip(&noise_tables().puddle) {
                *p = n < puddle_level;
            }
            self.puddle_level = puddle_level;
        }
        for (c, &a) in self.cloud_columns.iter_mut().zip(&self.rays.bin_angles) {
            *c = NoiseTables::cloud_column(pose.yaw + a);
        }
        let prepared = Prepared {
            hc: self.rays.cfg.height_m,
            max_dist,
            cloud_columns: &self.cloud_columns,
            puddles: &self.puddles,
        };
        let scene = Scene::new(town, look, (pose, cam), &self.material_gains, prepared);
        let classes = seg.as_deref_mut().map(|s| s.classes.as_mut_slice());
        let target = Target {
            depth: &mut self.depth,
            row_colour: &mut self.row_colour,
            scratch: &mut self.ground_row,
            rgb: &mut frame.rgb,
            classes,
        };
        let walls = Walls {
            hits: &self.hits,
            counts: &self.counts,
        };
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has the features this copy of the loop is compiled for.
            unsafe { draw_town_avx2(&scene, &self.rays, walls, &self.ground_fog, target) };
        } else {
            draw_town(&scene, &self.rays, walls, &self.ground_fog, target);
        }
        #[cfg(not(target_arch = "x86_64"))]
        draw_town(&scene, &self.rays, walls, &self.ground_fog, target);
        self.draw_actors(look, pose, cam, actors, frame, seg);
        if look.rain > 0.0 {
            draw_rain(look.rain, noise_seed, frame);
        }
    }

    fn draw_actors(
        &mut self,
        look: &Look,
        pose: Pose,
        cam: Vec2,
        actors: &[ActorBox],
        frame: &mut Frame,
        mut seg: Option<&mut SegFrame>,
    ) {
        let cfg = &self.rays.cfg;
        let (w, h) = (cfg.width as f32, cfg.height as f32);
        let hc = cfg.height_m;
        let (sy, cy) = pose.yaw.sin_cos();
        for a in actors {
            let (hl, hw) = (a.length / 2.0, a.width / 2.0);
            let (mut u0, mut v0, mut u1, mut v1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
            let mut behind = false;
            for (lx, ly) in [(hl, hw), (hl, -hw), (-hl, hw), (-hl, -hw)] {
                let wpt = a.pose.to_world(Vec2::new(lx, ly));
                let l = pose.to_local(wpt) - Vec2::new(cfg.forward_m, 0.0);
                for z in [0.0, a.height] {
                    match self.rays.project([l.x, l.y, z - hc]) {
                        Some((u, v)) => {
                            u0 = u0.min(u);
                            u1 = u1.max(u);
                            v0 = v0.min(v);
                            v1 = v1.max(v);
                        }
                        None => behind = true,
                    }
                }
            }
            if u0 == f32::MAX {
                continue;
            }
            if behind {
                (u0, v0, u1, v1) = (0.0, 0.0, w, h);
            }
            let (x0, x1) = (u0.floor().max(0.0) as usize, (u1.ceil().min(w)) as usize);
            let (y0, y1) = (v0.floor().max(0.0) as usize, (v1.ceil().min(h)) as usize);
            let (sa, ca) = a.pose.yaw.sin_cos();
            let o = cam - a.pose.position;
            let (ox, oy) = (o.x * ca + o.y * sa, -o.x * sa + o.y * ca);
            let base = unit(a.colour);
            for y in y0..y1 {
                for x in x0..x1 {
                    let i = y * cfg.width + x;
                    let [dx, dy, dz] = self.rays.ray(x, y);
                    let (wx, wy) = (dx * cy - dy * sy, dx * sy + dy * cy);
                    let (lx, ly) = (wx * ca + wy * sa, -wx * sa + wy * ca);
                    let Some((t, face)) = slab([ox, oy, hc], [lx, ly, dz], [hl, hw, a.height])
                    else {
                        continue;
                    };
                    let d = t * self.rays.pixels[i].rho;
                    if d >= self.depth[i] {
                        continue;
                    }
                    self.depth[i] = d;
                    let zhit = hc + t * dz;
                    let glass = a.class == SegClass::Vehicle && zhit > a.height * 0.6 && face != 2;
                    let shade = [0.75, 0.9, 1.0][face as usize];
                    let albedo = if glass {
                        [0.15, 0.18, 0.22]
                    } else if a.class == SegClass::Pedestrian && zhit > a.height * 0.85 {
                        [0.8, 0.62, 0.5]
                    } else {
                        base
                    };
                    let c = [0, 1, 2]
                        .map(|k| albedo[k] * shade * (look.ambient[k] + look.sun_colour[k] * 0.8));
                    let c = mix(c, look.fog_colour, 1.0 - (-d * look.fog_density).exp());
                    for (o, c) in frame.rgb[i * 3..i * 3 + 3].iter_mut().zip(c) {
                        *o = to_byte(c);
                    }
                    if let Some(s) = seg.as_deref_mut() {
                        s.classes[i] = a.class as u8;
                    }
                }
            }
        }
    }
}

/// Ray (origin `o`, direction `d`) against the box |x| <= e0, |y| <= e1, 0 <= z <= e2: the ray
/// parameter of entry and the face (0 length, 1 width, 2 top/bottom).
fn slab(o: [f32; 3], d: [f32; 3], e: [f32; 3]) -> Option<(f32, u8)> {
    let (mut t0, mut t1, mut face) = (0.0f32, f32::INFINITY, 0u8);
    for k in 0..3 {
        let (lo, hi) = if k == 2 { (0.0, e[2]) } else { (-e[k], e[k]) };
        if d[k].abs() < 1e-9 {
            if o[k] < lo || o[k] > hi {
                return None;
            }
            continue;
        }
        let (mut a, mut b) = ((lo - o[k]) / d[k], (hi - o[k]) / d[k]);
        if a > b {
            std::mem::swap(&mut a, &mut b);
        }
        if a > t0 {
            t0 = a;
            face = k as u8;
        }
        t1 = t1.min(b);
        if t0 > t1 {
            return None;
        }
    }
    (t0 > 0.0).then_some((t0, face))
}

/// Rain streaks: short slanted bright lines, drawn from `seed`.
fn draw_rain(rain: f32, seed: u64, frame: &mut Frame) {
    let (w, h) = (frame.width as i32, frame.height as i32);
    let count = (rain * 0.007 * (w * h) as f32) as u32;
    let scale = (h as f32 / 128.0).max(0.5);
    for n in 0..count {
        let r = hash2(
            n as i32,
            (seed & 0xffff_ffff) as i32,
            (seed >> 32) as u32 ^ 0x51ed,
        );
        let x0 = (r % w as u32) as i32;
        let y0 = ((r >> 12) % h as u32) as i32;
        let len = ((3 + (r >> 24) % 6) as f32 * scale) as i32;
        for k in 0..len {
            let (x, y) = (x0 + k / 4, y0 + k);
            if x < w && y < h {
                let i = (y * w + x) as usize * 3;
                for c in &mut frame.rgb[i..i + 3] {
                    *c = ((*c as u32 * 5 + 205 * 3) / 8) as u8;
                }
            }
        }
    }
}
