//! Noise for the sky and the wet ground: hashes, value noise, and the tables of clouds and
//! puddles sampled per pixel.

#[inline]
pub(super) fn hash2(x: i32, y: i32, seed: u32) -> u32 {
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
pub(super) struct NoiseTables {
    cloud: Vec<f32>,
    pub(super) puddle: Vec<f32>,
}

pub(super) const CLOUD_AZ: usize = 1024;
pub(super) const CLOUD_EL: usize = 128;
/// Puddle texels per metre and texels per side of the (tiling) puddle texture.
pub(super) const PUDDLE_RES: f32 = 2.0;
pub(super) const PUDDLE_SIDE: usize = 512;

impl NoiseTables {
    /// The cloud texture's column for an azimuth (once per direction bin and frame: the
    /// remainder is a call to fmod).
    pub(super) fn cloud_column(azimuth: f32) -> u32 {
        ((azimuth * (CLOUD_AZ as f32 / std::f32::consts::TAU)).rem_euclid(CLOUD_AZ as f32) as usize
            % CLOUD_AZ) as u32
    }
    #[inline(always)]
    pub(super) fn cloud(&self, column: u32, elevation: f32) -> f32 {
        let e = ((elevation * CLOUD_EL as f32) as usize).min(CLOUD_EL - 1);
        self.cloud[e * CLOUD_AZ + column as usize]
    }
    #[inline(always)]
    pub(super) fn puddle_texel(x: f32, y: f32) -> usize {
        let xi = ((x * PUDDLE_RES) as i32).rem_euclid(PUDDLE_SIDE as i32) as usize;
        let yi = ((y * PUDDLE_RES) as i32).rem_euclid(PUDDLE_SIDE as i32) as usize;
        yi * PUDDLE_SIDE + xi
    }
}

pub(super) fn noise_tables() -> &'static NoiseTables {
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
