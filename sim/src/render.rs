//! The renderer: a perspective-correct picture of the town from the front camera, in RGB and in
//! semantic classes.
//!
//! Every pixel casts its ray. Rays that point down meet the ground plane, whose colour comes from
//! the ground map; before that they may meet a building wall. Walls are found per horizontal
//! direction, not per pixel: a frame first fills, for each of a few hundred direction bins, the
//! nearest wall hits (a 1D depth buffer, as in a ray-casting game), and each pixel then only
//! compares its ground distance with its bin's walls and the height its ray has at each. Cars
//! and pedestrians are boxes, tested only over their projected screen rectangle.

use crate::camera::{CameraConfig, Frame, PixelRay, Rays, SegClass, SegFrame};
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

#[derive(Clone, Copy, Default)]
struct WallHit {
    dist: f32,
    building: u32,
    face: u8,
}

const FOG_STEPS: usize = 512;

/// Wall hits kept per direction bin: enough to see a tall building over a low one.
const HITS: usize = 3;

pub struct Renderer {
    rays: Rays,
    hits: Vec<WallHit>,
    counts: Vec<u8>,
    depth: Vec<f32>,
    /// The frame in float colour, converted to bytes at the end.
    colour: Vec<f32>,
    /// Fog over each pixel's ground distance, for the fog density it was computed for.
    ground_fog: Vec<f32>,
    ground_fog_density: f32,
    near: Vec<u32>,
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
    #[inline]
    fn cloud(&self, azimuth: f32, elevation: f32) -> f32 {
        let a = (azimuth * (CLOUD_AZ as f32 / std::f32::consts::TAU)).rem_euclid(CLOUD_AZ as f32)
            as usize
            % CLOUD_AZ;
        let e = ((elevation * CLOUD_EL as f32) as usize).min(CLOUD_EL - 1);
        self.cloud[e * CLOUD_AZ + a]
    }
    #[inline]
    fn puddle(&self, x: f32, y: f32) -> f32 {
        let xi = ((x * PUDDLE_RES) as i32).rem_euclid(PUDDLE_SIDE as i32) as usize;
        let yi = ((y * PUDDLE_RES) as i32).rem_euclid(PUDDLE_SIDE as i32) as usize;
        self.puddle[yi * PUDDLE_SIDE + xi]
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

#[inline]
fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// Float colours to bytes, in one pass that the compiler vectorises.
fn to_bytes(colour: &[f32], out: &mut [u8]) {
    for (o, &c) in out.iter_mut().zip(colour) {
        // max/min (unlike clamp) also turn NaN into 0, so v is always in 0.5..=255.5.
        #[allow(clippy::manual_clamp)]
        let v = c.max(0.0).min(1.0) * 255.0 + 0.5;
        // SAFETY: v is finite and within i32's range (see above).
        *o = unsafe { v.to_int_unchecked::<i32>() } as u8;
    }
}

/// `v` modulo `m` for the window pattern, without a call to fmod or a division (coordinates
/// are > -1000 m).
#[inline(always)]
fn wrap(v: f32, m: f32) -> f32 {
    let v = v + 999.0 * m;
    v - (v * (1.0 / m)) as i32 as f32 * m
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
            colour: vec![0.0; cfg.width * cfg.height * 3],
            ground_fog: vec![0.0; cfg.width * cfg.height],
            ground_fog_density: f32::NAN,
            near: Vec::new(),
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

    /// Fills each direction bin with its nearest wall hits.
    fn cast_walls(&mut self, town: &Town, cam: Vec2, yaw: f32, max_dist: f32) {
        self.counts.fill(0);
        town.buildings_near(cam, max_dist, &mut self.near);
        let angles = &self.rays.bin_angles;
        let (lo, hi) = (angles[0], angles[angles.len() - 1]);
        let (sy, cy) = yaw.sin_cos();
        let scale = (angles.len() - 1) as f32 / (hi - lo);
        for &bi in &self.near {
            let rect = town.buildings[bi as usize].rect;
            let corners = [
                rect.min,
                Vec2::new(rect.max.x, rect.min.y),
                rect.max,
                Vec2::new(rect.min.x, rect.max.y),
            ];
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
            for (b, &(c, sn)) in self.rays.bin_dirs.iter().enumerate().take(b1 + 1).skip(b0) {
                // The bin's direction turned by the car's heading (no sin/cos per bin).
                let dir = Vec2::new(c * cy - sn * sy, c * sy + sn * cy);
                let Some((dist, face)) = rect.ray_entry(cam, dir) else {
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
                slot[k] = WallHit {
                    dist,
                    building: bi,
                    face,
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
        let cfg = self.rays.cfg.clone();
        let (w, h) = (cfg.width, cfg.height);
        if frame.width != w || frame.height != h {
            *frame = Frame::new(w, h);
        }
        if let Some(s) = seg.as_deref_mut()
            && (s.width != w || s.height != h)
        {
            *s = SegFrame::new(w, h);
        }
        let cam = pose.to_world(Vec2::new(cfg.forward_m, 0.0));
        let hc = cfg.height_m;
        let max_dist = (3.0 / look.fog_density).min(220.0);
        self.cast_walls(town, cam, pose.yaw, max_dist);
        let pal = Palette::new(town, &self.material_gains);
        let (sy, cy) = pose.yaw.sin_cos();
        let ground = &town.ground;
        let sun_h = Vec2::new(look.sun_dir[0], look.sun_dir[1]);
        let ground_light =
            [0, 1, 2].map(|k| look.ambient[k] + look.sun_colour[k] * look.sun_dir[2]);
        let wet = look.wetness;

        let noise = noise_tables();
        // Fog as a table over distance: exp per pixel would cost more than the rest of a pixel.
        let fog_step = max_dist / (FOG_STEPS - 1) as f32;
        let fog: Vec<f32> = (0..FOG_STEPS)
            .map(|k| 1.0 - (-(k as f32 * fog_step) * look.fog_density).exp())
            .collect();
        let fog_at = |d: f32| fog[((d / fog_step) as usize).min(FOG_STEPS - 1)];
        if self.ground_fog_density != look.fog_density {
            for (f, r) in self.ground_fog.iter_mut().zip(&self.rays.pixels) {
                *f = 1.0 - (-r.ground_dist * look.fog_density).exp();
            }
            self.ground_fog_density = look.fog_density;
        }
        let cloud_cover = 0.75 - 0.6 * look.cloudiness;
        let cloud_colour =
            mix([0.92, 0.92, 0.94], look.sky_horizon, 0.4).map(|v| v * (1.0 - 0.4 * look.rain));
        let sky_wet = [0, 1, 2].map(|k| look.sky_horizon[k]);
        for (i, r) in self.rays.pixels.iter().enumerate() {
            let PixelRay {
                dx,
                dy,
                dz,
                rho,
                bin,
                t_ground,
                ground_dist: g,
                elevation: e,
                sky_mix,
                fresnel,
                inv_len,
            } = *r;
            let (wx, wy) = (dx * cy - dy * sy, dx * sy + dy * cy);
            let mut colour;
            let class;
            let mut dist = g;
            let mut wall = None;
            let b = bin as usize;
            for k in 0..self.counts[b] as usize {
                let hit = self.hits[b * HITS + k];
                if hit.dist >= g {
                    break;
                }
                let z = hc + hit.dist * dz / rho;
                if z >= 0.0 && z <= town.buildings[hit.building as usize].height {
                    wall = Some((hit, z));
                    break;
                }
            }
            if let Some((hit, z)) = wall {
                dist = hit.dist;
                let bld = &town.buildings[hit.building as usize];
                let p = cam + Vec2::new(wx, wy) * (hit.dist / rho);
                let (u, n) = if hit.face == 0 {
                    (p.y, Vec2::new(-wx.signum(), 0.0))
                } else {
                    (p.x, Vec2::new(0.0, -wy.signum()))
                };
                let lit = (n.dot(sun_h)).max(0.0);
                let light = [0, 1, 2]
                    .map(|k| look.ambient[k] * 1.5 + look.sun_colour[k] * (0.2 + 0.7 * lit));
                let window = z > 1.2
                    && z < bld.height - 0.8
                    && wrap(u, 3.0) > 0.9
                    && wrap(z - 0.6, 3.2) > 1.1;
                let albedo = if window {
                    let sky = mix(look.sky_horizon, look.sky_zenith, 0.3);
                    mix(pal.window, sky, 0.35)
                } else {
                    let base = if z < 0.5 { 0.6 } else { 1.0 };
                    let c = unit(bld.colour);
                    [0, 1, 2].map(|k| c[k] * base * pal.walls[k])
                };
                colour = [
                    albedo[0] * light[0],
                    albedo[1] * light[1],
                    albedo[2] * light[2],
                ];
                class = SegClass::Building;
            } else if g < max_dist {
                let (px, py) = (cam.x + wx * t_ground, cam.y + wy * t_ground);
                let ix = ((px - ground.origin.x) * CELLS_PER_M) as i32;
                let iy = ((py - ground.origin.y) * CELLS_PER_M) as i32;
                let code = ground.code_at_cell_clamped(ix, iy);
                let surface = Surface::from_code(code);
                // Asphalt grain: a cheap per-cell hash, +-10% brightness.
                let grain = 0.9
                    + 0.2 / 255.0
                        * ((ix.wrapping_mul(73_856_093) ^ iy.wrapping_mul(19_349_663)) as u32 >> 24)
                            as f32;
                let mut albedo = pal.surface[surface as usize];
                let paved = !matches!(surface, Surface::Offroad | Surface::Building);
                if wet > 0.0 && paved {
                    albedo = albedo.map(|v| v * grain * (1.0 - 0.45 * wet));
                    colour = [
                        albedo[0] * ground_light[0],
                        albedo[1] * ground_light[1],
                        albedo[2] * ground_light[2],
                    ];
                    let puddle = noise.puddle(px, py) < look.puddles * 0.55;
                    let refl = if puddle {
                        0.35 + 0.6 * fresnel
                    } else {
                        wet * (0.08 + 0.7 * fresnel)
                    };
                    colour = mix(colour, sky_wet, refl.min(0.95));
                } else {
                    colour = [
                        albedo[0] * grain * ground_light[0],
                        albedo[1] * grain * ground_light[1],
                        albedo[2] * grain * ground_light[2],
                    ];
                }
                class = seg_class(surface);
            } else {
                let mut sky = mix(look.sky_horizon, look.sky_zenith, sky_mix);
                if look.sun_glow > 0.0 {
                    let sun = (wx * look.sun_dir[0] + wy * look.sun_dir[1] + dz * look.sun_dir[2])
                        * inv_len;
                    if sun > 0.9 {
                        let glow = look.sun_glow * sun.powi(48);
                        sky = [0, 1, 2].map(|k| sky[k] + look.sun_colour[k] * glow);
                    }
                }
                if look.cloudiness > 0.05 && e > 0.0 {
                    let az = pose.yaw + self.rays.bin_angles[b];
                    let cover = ((noise.cloud(az, e) - cloud_cover) * 4.0).clamp(0.0, 1.0)
                        * look.cloudiness;
                    sky = mix(sky, cloud_colour, cover);
                }
                colour = if look.rain > 0.0 {
                    mix(
                        sky,
                        look.fog_colour,
                        (1.0 - e.max(0.0) * 6.0).clamp(0.0, 1.0) * look.rain.min(1.0) * 0.8,
                    )
                } else {
                    sky
                };
                dist = f32::INFINITY;
                class = SegClass::Sky;
            }
            if wall.is_some() {
                colour = mix(colour, look.fog_colour, fog_at(dist));
            } else if dist.is_finite() {
                colour = mix(colour, look.fog_colour, self.ground_fog[i]);
            }
            self.depth[i] = dist;
            self.colour[i * 3..i * 3 + 3].copy_from_slice(&colour);
            if let Some(s) = seg.as_deref_mut() {
                s.classes[i] = class as u8;
            }
        }
        self.draw_actors(look, pose, cam, actors, seg);
        to_bytes(&self.colour, &mut frame.rgb);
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
                    let r = self.rays.pixels[i];
                    let (wx, wy) = (r.dx * cy - r.dy * sy, r.dx * sy + r.dy * cy);
                    let (lx, ly) = (wx * ca + wy * sa, -wx * sa + wy * ca);
                    let Some((t, face)) = slab([ox, oy, hc], [lx, ly, r.dz], [hl, hw, a.height])
                    else {
                        continue;
                    };
                    let d = t * r.rho;
                    if d >= self.depth[i] {
                        continue;
                    }
                    self.depth[i] = d;
                    let zhit = hc + t * r.dz;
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
                    self.colour[i * 3..i * 3 + 3].copy_from_slice(&c);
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
