//! What a frame's pixels share (light, fog, the town's colours as tables) and the loop that
//! draws the town's ground, walls and sky with it, row by row.

use super::noise::{NoiseTables, noise_tables};
use super::{HITS, MaterialGains};
use crate::camera::{Rays, SegClass, SkyRay};
use crate::geom::{Pose, Vec2};
use crate::town::{CELLS_PER_M, Surface, Town};
use crate::weather::Look;

/// A wall a direction bin's rays meet, with what a pixel needs of its building.
#[derive(Clone, Copy, Default)]
pub(super) struct WallHit {
    pub(super) dist: f32,
    pub(super) height: f32,
    pub(super) face: u8,
    /// The building's colour.
    pub(super) albedo: [f32; 3],
    /// How much of the fog's colour covers the wall at this distance.
    pub(super) fog: f32,
}

/// How walls look in this frame: their light by face (0: facing along x, 1: along y) and by
/// whether the ray's direction along that axis is negative, the windows' colour, the bricks'
/// colour gains, and the fog.
pub(super) struct WallLook {
    light: [[[f32; 3]; 2]; 2],
    window: [f32; 3],
    gains: [f32; 3],
    fog_colour: [f32; 3],
}

impl WallLook {
    pub(super) fn new(look: &Look, pal: &Palette) -> WallLook {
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

pub(super) fn unit(c: [u8; 3]) -> [f32; 3] {
    c.map(|v| v as f32 / 255.0)
}

/// A colour from its channels: `[0, 1, 2].map(f)`, but always inlined (in the pixel loops
/// `map` was a call per pixel).
#[inline(always)]
fn rgb(f: impl Fn(usize) -> f32) -> [f32; 3] {
    [f(0), f(1), f(2)]
}

#[inline]
pub(super) fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// A float colour channel to its byte.
#[inline(always)]
pub(super) fn to_byte(c: f32) -> u8 {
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
pub(super) struct Palette {
    surface: [[f32; 3]; 8],
    window: [f32; 3],
    walls: [f32; 3],
}

impl Palette {
    pub(super) fn new(town: &Town, gains: &MaterialGains) -> Palette {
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

/// Where a frame's town is drawn: each pixel's distance, colour (a row of floats, then bytes)
/// and class.
pub(super) struct Target<'a> {
    pub(super) depth: &'a mut [f32],
    pub(super) row_colour: &'a mut [f32],
    pub(super) scratch: &'a mut GroundRow,
    pub(super) rgb: &'a mut [u8],
    pub(super) classes: Option<&'a mut [u8]>,
}

/// The nearest wall hits of each direction bin ([`Renderer::cast_walls`]).
#[derive(Clone, Copy)]
pub(super) struct Walls<'a> {
    pub(super) hits: &'a [WallHit],
    pub(super) counts: &'a [u8],
}

/// [`draw_town`] compiled for AVX2, which the to-bytes pass and the rounding use. The same
/// instructions on wider registers: the pixels are bit for bit the same.
///
/// # Safety
///
/// The CPU must have AVX2 (`is_x86_feature_detected!("avx2")`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) unsafe fn draw_town_avx2(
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
pub(super) fn draw_town(
    scene: &Scene,
    rays: &Rays,
    walls: Walls,
    ground_fog: &[f32],
    mut target: Target,
) {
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
pub(super) struct GroundRow {
    cell: Vec<u32>,
    grain: Vec<f32>,
    px: Vec<f32>,
    py: Vec<f32>,
    class: Vec<u8>,
}

impl GroundRow {
    pub(super) fn new(width: usize) -> GroundRow {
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
pub(super) struct Scene<'a> {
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

/// What the renderer prepared for this frame before the scene: the camera's height, the fog's
/// reach, and its per-frame tables.
pub(super) struct Prepared<'a> {
    pub(super) hc: f32,
    pub(super) max_dist: f32,
    pub(super) cloud_columns: &'a [u32],
    pub(super) puddles: &'a [bool],
}

impl<'a> Scene<'a> {
    pub(super) fn new(
        town: &'a Town,
        look: &'a Look,
        (pose, cam): (Pose, Vec2),
        gains: &MaterialGains,
        prepared: Prepared<'a>,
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
            hc: prepared.hc,
            max_dist: prepared.max_dist,
            ground_albedo,
            ground_class,
            ground_paved,
            walls: WallLook::new(look, &pal),
            ground_light: [0, 1, 2].map(|k| look.ambient[k] + look.sun_colour[k] * look.sun_dir[2]),
            cloud_cover: 0.75 - 0.6 * look.cloudiness,
            cloud_colour: mix([0.92, 0.92, 0.94], look.sky_horizon, 0.4)
                .map(|v| v * (1.0 - 0.4 * look.rain)),
            noise: noise_tables(),
            cloud_columns: prepared.cloud_columns,
            puddles: prepared.puddles,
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
        let index = map.clamped_index();
        for x in 0..n {
            let dy = cols[x];
            let (wx, wy) = (dxc - dy * sy, dxs + dy * cy);
            (px[x], py[x]) = (cam.x + wx * t, cam.y + wy * t);
            let ix = ((px[x] - ox) * CELLS_PER_M) as i32;
            let iy = ((py[x] - oy) * CELLS_PER_M) as i32;
            cell[x] = index.at(ix, iy);
            // Asphalt grain: a cheap per-cell hash, +-10% brightness (the hash's top byte is
            // exact as an i32).
            let hash = (ix.wrapping_mul(73_856_093) ^ iy.wrapping_mul(19_349_663)) as u32 >> 24;
            grain[x] = 0.9 + 0.2 / 255.0 * hash as i32 as f32;
        }
        let cells = map.cells();
        let class = &mut class[..n];
        for x in 0..n {
            // SAFETY: `clamped_index` is inside the map.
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
