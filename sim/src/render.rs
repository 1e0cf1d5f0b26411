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
//! each wall hit's colours, the cloud texture's column per direction) is tabulated before the
//! pixels, and on x86-64 the loop is compiled for AVX2 when the CPU has it. None of this changes
//! a pixel: `cargo run --release -p sim --example frame_digest` prints the same digest as before.

use crate::camera::{CameraConfig, Frame, Rays, SegClass, SegFrame, SkyRay};
use crate::error::SimError;
use crate::geom::{Pose, Vec2};
use crate::town::{CELLS_PER_M, Surface, Town};
use crate::weather::Look;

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

/// A wall a direction bin's rays meet, with what a pixel needs of its building.
#[derive(Clone, Copy, Default)]
struct WallHit {
    dist: f32,
    height: f32,
    face: u8,
    /// The building's colour.
    albedo: [f32; 3],
    /// How much of the fog's colour covers the wall at this distance.
    fog: f32,
}

/// How walls look in this frame: their light by face (0: facing along x, 1: along y) and by
/// whether the ray's direction along that axis is negative, the windows' colour, the bricks'
/// colour gains, and the fog.
struct WallLook {
    light: [[[f32; 3]; 2]; 2],
    window: [f32; 3],
    gains: [f32; 3],
    fog_colour: [f32; 3],
}

impl WallLook {
    fn new(look: &Look, pal: &Palette) -> WallLook {
        let sun_h = Vec2::new(look.sun_dir[0], look.sun_dir[1]);
        let light = [0, 1].map(|face| {
            [1.0f32, -1.0].map(|sign| {
                let n = if face == 0 {
                    Vec2::new(-sign, 0.0)
                } else {
                    Vec2::new(0.0, -sign)
                };
                let lit = (n.dot(sun_h)).max(0.0);
                [0, 1, 2].map(|k| look.ambient[k] * 1.5 + look.sun_colour[k] * (0.2 + 0.7 * lit))
            })
        });
        let sky = mix(look.sky_horizon, look.sky_zenith, 0.3);
        WallLook {
            light,
            window: mix(pal.window, sky, 0.35),
            gains: pal.walls,
            fog_colour: look.fog_colour,
        }
    }
}

const FOG_STEPS: usize = 512;

/// How far past the camera's sides (radians, about 3 degrees) a building's corners must all be
/// for the building to be skipped without its angles.
const BEHIND: f32 = 0.05;

/// Wall hits kept per direction bin: enough to see a tall building over a low one.
const HITS: usize = 3;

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

/// Colour gains per [`Surface`] code and channel (buildings: their walls).
pub type MaterialGains = [[f32; 3]; 8];

/// The gains that leave every colour as the town has it.
pub const NO_MATERIAL_GAINS: MaterialGains = [[1.0; 3]; 8];

fn unit(c: [u8; 3]) -> [f32; 3] {
    c.map(|v| v as f32 / 255.0)
}

#[inline]
fn hash2(x: i32, y: i32, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^ (h >> 15)
}

#[inline]
fn hash01(x: i32, y: i32, seed: u32) -> f32 {
    (hash2(x, y, seed) >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// Noise textures sampled per pixel: clouds over (azimuth, elevation) and puddles over the
/// ground, tabulated once per process because value noise per pixel would dominate the frame.
struct NoiseTables {
    cloud: Vec<f32>,
    puddle: Vec<f32>,
}

const CLOUD_AZ: usize = 1024;
const CLOUD_EL: usize = 128;
/// Puddle texels per metre and texels per side of the (tiling) puddle texture.
const PUDDLE_RES: f32 = 2.0;
const PUDDLE_SIDE: usize = 512;

impl NoiseTables {
    /// The cloud texture's column for an azimuth (once per direction bin and frame: the
    /// remainder is a call to fmod).
    fn cloud_column(azimuth: f32) -> u32 {
        ((azimuth * (CLOUD_AZ as f32 / std::f32::consts::TAU)).rem_euclid(CLOUD_AZ as f32) as usize
            % CLOUD_AZ) as u32
    }
    #[inline(always)]
    fn cloud(&self, column: u32, elevation: f32) -> f32 {
        let e = ((elevation * CLOUD_EL as f32) as usize).min(CLOUD_EL - 1);
        self.cloud[e * CLOUD_AZ + column as usize]
    }
    #[inline(always)]
    fn puddle_texel(x: f32, y: f32) -> usize {
        let xi = ((x * PUDDLE_RES) as i32).rem_euclid(PUDDLE_SIDE as i32) as usize;
        let yi = ((y * PUDDLE_RES) as i32).rem_euclid(PUDDLE_SIDE as i32) as usize;
        yi * PUDDLE_SIDE + xi
    }
}

fn noise_tables() -> &'static NoiseTables {
    static TABLES: std::sync::OnceLock<NoiseTables> = std::sync::OnceLock::new();
    TABLES.get_or_init(|| {
        let mut cloud = Vec::with_capacity(CLOUD_AZ * CLOUD_EL);
        for ei in 0..CLOUD_EL {
            let e = (ei as f32 + 0.5) / CLOUD_EL as f32;
            for ai in 0..CLOUD_AZ {
                // Periodic in azimuth: sample the noise on a circle.
                let az = ai as f32 / CLOUD_AZ as f32 * std::f32::consts::TAU;
                let (ca, sa) = (az.cos(), az.sin());
                let r = 18.0 / (e + 0.15);
                let n = value_noise(ca * r * 0.4 + 100.0, sa * r * 0.4 + 100.0, 3) * 0.6
                    + value_noise(ca * r + 50.0, sa * r + 50.0, 5) * 0.4;
                cloud.push(n);
            }
        }
        // Tiling puddles: noise on a torus-free square, wrapped by sampling periodic coordinates.
        let mut puddle = Vec::with_capacity(PUDDLE_SIDE * PUDDLE_SIDE);
        let period = PUDDLE_SIDE as f32 / PUDDLE_RES * 0.35;
        for yi in 0..PUDDLE_SIDE {
            for xi in 0..PUDDLE_SIDE {
                let (x, y) = (xi as f32 / PUDDLE_RES * 0.35, yi as f32 / PUDDLE_RES * 0.35);
                // Blend the four wrapped copies so the tile edges meet.
                let (fx, fy) = (x / period, y / period);
                let n = value_noise(x, y, 11) * (1.0 - fx) * (1.0 - fy)
                    + value_noise(x - period, y, 11) * fx * (1.0 - fy)
                    + value_noise(x, y - period, 11) * (1.0 - fx) * fy
                    + value_noise(x - period, y - period, 11) * fx * fy;
                puddle.push(n);
            }
        }
        NoiseTables { cloud, puddle }
    })
}

/// Smooth value noise in [0, 1).
fn value_noise(x: f32, y: f32, seed: u32) -> f32 {
    let (xf, yf) = (x.floor(), y.floor());
    let (xi, yi) = (xf as i32, yf as i32);
    let (tx, ty) = (x - xf, y - yf);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let a = hash01(xi, yi, seed) + (hash01(xi + 1, yi, seed) - hash01(xi, yi, seed)) * sx;
    let b =
        hash01(xi, yi + 1, seed) + (hash01(xi + 1, yi + 1, seed) - hash01(xi, yi + 1, seed)) * sx;
    a + (b - a) * sy
}

/// A colour from its channels: `[0, 1, 2].map(f)`, but always inlined (in the pixel loops
/// `map` was a call per pixel).
#[inline(always)]
fn rgb(f: impl Fn(usize) -> f32) -> [f32; 3] {
    [f(0), f(1), f(2)]
}

#[inline]
fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// A float colour channel to its byte.
#[inline(always)]
fn to_byte(c: f32) -> u8 {
    // max/min (unlike clamp) also turn NaN into 0, so v is always in 0.5..=255.5.
    #[allow(clippy::manual_clamp)]
    let v = c.max(0.0).min(1.0) * 255.0 + 0.5;
    // SAFETY: v is finite and within i32's range (see above).
    unsafe { v.to_int_unchecked::<i32>() as u8 }
}

/// `v` modulo `m` for the window pattern, without a call to fmod or a division (coordinates
/// are > -1000 m, so the quotient is positive and far inside i32: truncating it is what
/// `as i32 as f32` did, in one instruction).
#[inline(always)]
fn wrap(v: f32, m: f32) -> f32 {
    let v = v + 999.0 * m;
    v - (v * (1.0 / m)).trunc() * m
}

/// Colours of the town's surfaces, looked up by surface code.
struct Palette {
    surface: [[f32; 3]; 8],
    window: [f32; 3],
    walls: [f32; 3],
}

impl Palette {
    fn new(town: &Town, gains: &MaterialGains) -> Palette {
        let st = &town.style;
        let mut surface = [[0.0; 3]; 8];
        surface[Surface::Offroad as usize] = unit(st.ground);
        surface[Surface::Sidewalk as usize] = unit(st.sidewalk);
        surface[Surface::Curb as usize] = unit(st.curb);
        surface[Surface::Lane as usize] = unit(st.asphalt);
        surface[Surface::Junction as usize] = unit(st.asphalt);
        surface[Surface::CentreLine as usize] = unit(st.centre_line);
        surface[Surface::EdgeLine as usize] = unit(st.edge_line);
        surface[Surface::Building as usize] = [0.3, 0.3, 0.3];
        for (colour, gain) in surface.iter_mut().zip(gains) {
            *colour = [0, 1, 2].map(|k| colour[k] * gain[k]);
        }
        Palette {
            surface,
            window: unit(st.window),
            walls: gains[Surface::Building as usize],
        }
    }
}

fn seg_class(s: Surface) -> SegClass {
    match s {
        Surface::Lane | Surface::Junction => SegClass::Road,
        Surface::CentreLine | Surface::EdgeLine => SegClass::LaneMarking,
        Surface::Sidewalk | Surface::Curb => SegClass::Sidewalk,
        Surface::Building => SegClass::Building,
        Surface::Offroad => SegClass::Other,
    }
}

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
        let scene = Scene {
            hc: self.rays.cfg.height_m,
            max_dist,
            cloud_columns: &self.cloud_columns,
            puddles: &self.puddles,
            ..Scene::new(town, look, pose, cam, &self.material_gains)
        };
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

/// Where a frame's town is drawn: each pixel's distance, colour (a row of floats, then bytes)
/// and class.
struct Target<'a> {
    depth: &'a mut [f32],
    row_colour: &'a mut [f32],
    scratch: &'a mut GroundRow,
    rgb: &'a mut [u8],
    classes: Option<&'a mut [u8]>,
}

/// The nearest wall hits of each direction bin ([`Renderer::cast_walls`]).
#[derive(Clone, Copy)]
struct Walls<'a> {
    hits: &'a [WallHit],
    counts: &'a [u8],
}

/// [`draw_town`] compiled for AVX2, which the to-bytes pass and the rounding use. The same
/// instructions on wider registers: the pixels are bit for bit the same.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn draw_town_avx2(
    scene: &Scene,
    rays: &Rays,
    walls: Walls,
    ground_fog: &[f32],
    target: Target,
) {
    draw_town(scene, rays, walls, ground_fog, target)
}

/// Draws the town's walls, ground and sky, row by row: everything but the actors and the rain.
#[inline(always)]
fn draw_town(scene: &Scene, rays: &Rays, walls: Walls, ground_fog: &[f32], mut target: Target) {
    let w = rays.cols.len();
    for (y, row) in rays.rows.iter().enumerate() {
        let span = y * w..(y + 1) * w;
        // The row's share of each ray's world direction, once per row.
        let (dxc, dxs) = (row.dx * scene.cy, row.dx * scene.sy);
        let mut seg_row = target.classes.as_deref_mut().map(|c| &mut c[span.clone()]);
        if row.t_ground.is_finite() {
            scene.ground_row(
                row.t_ground,
                (dxc, dxs),
                &rays.cols,
                &rays.sky[span.clone()],
                &ground_fog[span.clone()],
                target.scratch,
                target.row_colour,
            );
        }
        let pixels = rays.pixels[span.clone()]
            .iter()
            .zip(&rays.sky[span.clone()])
            .zip(&rays.cols)
            .zip(target.depth[span.clone()].iter_mut())
            .zip(target.row_colour.chunks_exact_mut(3));
        for (x, ((((p, sky), &dy), depth), rgb)) in pixels.enumerate() {
            let (wx, wy) = (dxc - dy * scene.sy, dxs + dy * scene.cy);
            let g = p.ground_dist;
            let b = p.bin as usize;
            let hits = &walls.hits[b * HITS..b * HITS + walls.counts[b] as usize];
            let mut wall = None;
            for hit in hits {
                if hit.dist >= g {
                    break;
                }
                let z = scene.hc + hit.dist * row.dz / p.rho;
                if z >= 0.0 && z <= hit.height {
                    wall = Some((hit, z));
                    break;
                }
            }
            let (class, dist) = if let Some((hit, z)) = wall {
                rgb.copy_from_slice(&scene.wall(hit, z, wx, wy, p.rho));
                (SegClass::Building as u8, hit.dist)
            } else if g < scene.max_dist {
                // The ground pass has drawn it.
                (target.scratch.class[x], g)
            } else {
                rgb.copy_from_slice(&scene.sky(wx, wy, row.dz, sky, scene.cloud_columns[b]));
                (SegClass::Sky as u8, f32::INFINITY)
            };
            *depth = dist;
            if let Some(s) = seg_row.as_deref_mut() {
                s[x] = class;
            }
        }
        // A row at a time, in one pass that the compiler vectorises.
        for (o, &c) in target.rgb[span.start * 3..span.end * 3]
            .iter_mut()
            .zip(target.row_colour.iter())
        {
            *o = to_byte(c);
        }
    }
}

/// One row's ground, per pixel: the cell under it (its index in the map, then its surface
/// code), its grain, where it is, and its class.
struct GroundRow {
    cell: Vec<u32>,
    grain: Vec<f32>,
    px: Vec<f32>,
    py: Vec<f32>,
    class: Vec<u8>,
}

impl GroundRow {
    fn new(width: usize) -> GroundRow {
        GroundRow {
            cell: vec![0; width],
            grain: vec![0.0; width],
            px: vec![0.0; width],
            py: vec![0.0; width],
            class: vec![0; width],
        }
    }
}

/// What every pixel of one frame shares: the camera's place, the weather's light and the
/// town's colours, turned into per-frame tables so that a pixel only looks them up.
struct Scene<'a> {
    look: &'a Look,
    ground_map: &'a crate::town::GroundMap,
    cam: Vec2,
    sy: f32,
    cy: f32,
    hc: f32,
    /// Beyond this distance the ground is lost in the fog: sky is drawn.
    max_dist: f32,
    /// By surface code (its low four bits): the albedo by channel, the class and whether it
    /// is paved (paved surfaces get wet, and may hold puddles).
    ground_albedo: [[f32; 16]; 3],
    ground_class: [u8; 16],
    ground_paved: [bool; 16],
    ground_light: [f32; 3],
    walls: WallLook,
    cloud_cover: f32,
    cloud_colour: [f32; 3],
    noise: &'static NoiseTables,
    /// Each direction bin's column in the cloud texture.
    cloud_columns: &'a [u32],
    /// Whether each puddle texel holds a puddle in this weather.
    puddles: &'a [bool],
}

impl<'a> Scene<'a> {
    fn new(
        town: &'a Town,
        look: &'a Look,
        pose: Pose,
        cam: Vec2,
        gains: &MaterialGains,
    ) -> Scene<'a> {
        let pal = Palette::new(town, gains);
        let (sy, cy) = pose.yaw.sin_cos();
        let surface = |code: usize| Surface::from_code(code as u8);
        let ground_albedo =
            [0, 1, 2].map(|k| std::array::from_fn(|code| pal.surface[surface(code) as usize][k]));
        let ground_class = std::array::from_fn(|code| seg_class(surface(code)) as u8);
        let ground_paved = std::array::from_fn(|code| {
            !matches!(surface(code), Surface::Offroad | Surface::Building)
        });
        Scene {
            look,
            ground_map: &town.ground,
            cam,
            sy,
            cy,
            hc: 0.0,
            max_dist: 0.0,
            ground_albedo,
            ground_class,
            ground_paved,
            walls: WallLook::new(look, &pal),
            ground_light: [0, 1, 2].map(|k| look.ambient[k] + look.sun_colour[k] * look.sun_dir[2]),
            cloud_cover: 0.75 - 0.6 * look.cloudiness,
            cloud_colour: mix([0.92, 0.92, 0.94], look.sky_horizon, 0.4)
                .map(|v| v * (1.0 - 0.4 * look.rain)),
            noise: noise_tables(),
            cloud_columns: &[],
            puddles: &[],
        }
    }

    /// A wall pixel: `hit` at height `z` on the ray (`wx`, `wy`) of horizontal length `rho`.
    #[inline(always)]
    fn wall(&self, hit: &WallHit, z: f32, wx: f32, wy: f32, rho: f32) -> [f32; 3] {
        let walls = &self.walls;
        let s = hit.dist / rho;
        let (u, light) = if hit.face == 0 {
            (
                self.cam.y + wy * s,
                &walls.light[0][wx.is_sign_negative() as usize],
            )
        } else {
            (
                self.cam.x + wx * s,
                &walls.light[1][wy.is_sign_negative() as usize],
            )
        };
        let window =
            z > 1.2 && z < hit.height - 0.8 && wrap(u, 3.0) > 0.9 && wrap(z - 0.6, 3.2) > 1.1;
        let albedo = if window {
            walls.window
        } else {
            let base = if z < 0.5 { 0.6 } else { 1.0 };
            rgb(|k| hit.albedo[k] * base * walls.gains[k])
        };
        mix(rgb(|k| albedo[k] * light[k]), walls.fog_colour, hit.fog)
    }

    /// The ground under one row's rays, met at ray parameter `t`, for every pixel of the row
    /// (the main loop then draws walls and sky over it): colours into `colour`, classes into
    /// `scratch.class`. `dxc`, `dxs` are the row's share of the rays' world directions. In
    /// passes without branches, which the compiler vectorises.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn ground_row(
        &self,
        t: f32,
        (dxc, dxs): (f32, f32),
        cols: &[f32],
        sky: &[SkyRay],
        fog: &[f32],
        scratch: &mut GroundRow,
        colour: &mut [f32],
    ) {
        let look = self.look;
        let map = self.ground_map;
        let GroundRow {
            cell,
            grain,
            px,
            py,
            class,
        } = scratch;
        let n = cols.len();
        let (cell, grain, px, py) = (&mut cell[..n], &mut grain[..n], &mut px[..n], &mut py[..n]);
        let (ox, oy) = (map.origin.x, map.origin.y);
        let (sy, cy, cam) = (self.sy, self.cy, self.cam);
        let (max_x, max_y) = (map.width as i32 - 1, map.height as i32 - 1);
        for x in 0..n {
            let dy = cols[x];
            let (wx, wy) = (dxc - dy * sy, dxs + dy * cy);
            (px[x], py[x]) = (cam.x + wx * t, cam.y + wy * t);
            let ix = ((px[x] - ox) * CELLS_PER_M) as i32;
            let iy = ((py[x] - oy) * CELLS_PER_M) as i32;
            cell[x] = map.tile_index(ix.clamp(0, max_x) as u32, iy.clamp(0, max_y) as u32);
            // Asphalt grain: a cheap per-cell hash, +-10% brightness (the hash's top byte is
            // exact as an i32).
            let hash = (ix.wrapping_mul(73_856_093) ^ iy.wrapping_mul(19_349_663)) as u32 >> 24;
            grain[x] = 0.9 + 0.2 / 255.0 * hash as i32 as f32;
        }
        let cells = map.cells();
        let class = &mut class[..n];
        for x in 0..n {
            // SAFETY: `tile_index` of a clamped cell is inside the map.
            let code = unsafe { *cells.get_unchecked(cell[x] as usize) } & 0x0f;
            cell[x] = code as u32;
            class[x] = self.ground_class[code as usize];
        }
        let light = self.ground_light;
        let wet = look.wetness;
        let albedo = &self.ground_albedo;
        let (fog, colour, sky) = (&fog[..n], &mut colour[..3 * n], &sky[..n]);
        let fog_colour = look.fog_colour;
        if wet > 0.0 {
            let dry = 1.0 - 0.45 * wet;
            for x in 0..n {
                let code = cell[x] as usize & 0x0f;
                let a = rgb(|k| albedo[k][code] * grain[x]);
                let c = if self.ground_paved[code] {
                    let c = rgb(|k| a[k] * dry * light[k]);
                    let fresnel = sky[x].fresnel;
                    let refl = if self.puddles[NoiseTables::puddle_texel(px[x], py[x])] {
                        0.35 + 0.6 * fresnel
                    } else {
                        wet * (0.08 + 0.7 * fresnel)
                    };
                    mix(c, look.sky_horizon, refl.min(0.95))
                } else {
                    rgb(|k| a[k] * light[k])
                };
                colour[3 * x..3 * x + 3].copy_from_slice(&mix(c, fog_colour, fog[x]));
            }
        } else {
            for x in 0..n {
                let code = cell[x] as usize & 0x0f;
                let c = rgb(|k| albedo[k][code] * grain[x] * light[k]);
                let c = mix(c, fog_colour, fog[x]);
                colour[3 * x] = c[0];
                colour[3 * x + 1] = c[1];
                colour[3 * x + 2] = c[2];
            }
        }
    }

    /// A sky pixel: the ray (`wx`, `wy`, `dz`), whose direction bin looks at `cloud_column` of
    /// the cloud texture.
    #[inline(always)]
    fn sky(&self, wx: f32, wy: f32, dz: f32, ray: &SkyRay, cloud_column: u32) -> [f32; 3] {
        let look = self.look;
        let e = ray.elevation;
        let mut sky = mix(look.sky_horizon, look.sky_zenith, ray.sky_mix);
        if look.sun_glow > 0.0 {
            let sun =
                (wx * look.sun_dir[0] + wy * look.sun_dir[1] + dz * look.sun_dir[2]) * ray.inv_len;
            if sun > 0.9 {
                let glow = look.sun_glow * sun.powi(48);
                sky = rgb(|k| sky[k] + look.sun_colour[k] * glow);
            }
        }
        if look.cloudiness > 0.05 && e > 0.0 {
            let cover = ((self.noise.cloud(cloud_column, e) - self.cloud_cover) * 4.0)
                .clamp(0.0, 1.0)
                * look.cloudiness;
            sky = mix(sky, self.cloud_colour, cover);
        }
        if look.rain > 0.0 {
            mix(
                sky,
                look.fog_colour,
                (1.0 - e.max(0.0) * 6.0).clamp(0.0, 1.0) * look.rain.min(1.0) * 0.8,
            )
        } else {
            sky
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
