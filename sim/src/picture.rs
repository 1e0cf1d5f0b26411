//! Pictures for people: bird's-eye maps of a town with routes and trajectories, PNG frames and
//! animated GIFs of the camera.

use crate::camera::Frame;
use crate::geom::Vec2;
use crate::town::{Surface, Town};
use image::{Delay, Frame as GifFrame, RgbImage, RgbaImage, codecs::gif::GifEncoder};
use std::path::Path;

/// A bird's-eye map of a town at `metres_per_pixel`, north up.
pub struct BirdsEye {
    pub image: RgbImage,
    origin: Vec2,
    top: f32,
    mpp: f32,
}

impl BirdsEye {
    pub fn new(town: &Town, metres_per_pixel: f32) -> BirdsEye {
        let b = town.ground.bounds();
        let (w, h) = (
            ((b.max.x - b.min.x) / metres_per_pixel) as u32,
            ((b.max.y - b.min.y) / metres_per_pixel) as u32,
        );
        let st = &town.style;
        let mut image = RgbImage::from_fn(w, h, |px, py| {
            let p = Vec2::new(
                b.min.x + (px as f32 + 0.5) * metres_per_pixel,
                b.max.y - (py as f32 + 0.5) * metres_per_pixel,
            );
            image::Rgb(match town.ground.surface_at(p) {
                Surface::Offroad => st.ground,
                Surface::Sidewalk => st.sidewalk,
                Surface::Curb => st.curb,
                Surface::Lane | Surface::Junction => st.asphalt,
                Surface::CentreLine => st.centre_line,
                Surface::EdgeLine => st.edge_line,
                Surface::Building => [0, 0, 0],
            })
        });
        let mut map = BirdsEye {
            image: RgbImage::new(1, 1),
            origin: b.min,
            top: b.max.y,
            mpp: metres_per_pixel,
        };
        for bld in &town.buildings {
            let shade = (0.55 + 0.45 * (bld.height / 30.0).min(1.0)).min(1.0);
            let c = bld.colour.map(|v| (v as f32 * shade) as u8);
            let (x0, y0) = map.pixel(Vec2::new(bld.rect.min.x, bld.rect.max.y));
            let (x1, y1) = map.pixel(Vec2::new(bld.rect.max.x, bld.rect.min.y));
            for y in y0.max(0)..y1.min(h as i32) {
                for x in x0.max(0)..x1.min(w as i32) {
                    image.put_pixel(x as u32, y as u32, image::Rgb(c));
                }
            }
        }
        map.image = image;
        map
    }

    fn pixel(&self, p: Vec2) -> (i32, i32) {
        (
            ((p.x - self.origin.x) / self.mpp) as i32,
            ((self.top - p.y) / self.mpp) as i32,
        )
    }

    /// Draws a polyline `width` pixels wide.
    pub fn polyline(&mut self, points: &[Vec2], colour: [u8; 3], width: i32) {
        for w in points.windows(2) {
            let steps = (w[0].distance(w[1]) / (self.mpp * 0.5)).ceil().max(1.0) as usize;
            for i in 0..=steps {
                self.dot(w[0].lerp(w[1], i as f32 / steps as f32), colour, width);
            }
        }
    }

    pub fn dot(&mut self, p: Vec2, colour: [u8; 3], width: i32) {
        let (cx, cy) = self.pixel(p);
        let r = width / 2;
        for y in cy - r..=cy + r {
            for x in cx - r..=cx + r {
                if x >= 0
                    && y >= 0
                    && (x as u32) < self.image.width()
                    && (y as u32) < self.image.height()
                {
                    self.image.put_pixel(x as u32, y as u32, image::Rgb(colour));
                }
            }
        }
    }

    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        self.image
            .save(path)
            .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))
    }
}

pub fn frame_image(frame: &Frame) -> RgbImage {
    RgbImage::from_raw(frame.width as u32, frame.height as u32, frame.rgb.clone())
        .expect("frame size matches")
}

pub fn save_png(frame: &Frame, path: &Path) -> anyhow::Result<()> {
    frame_image(frame)
        .save(path)
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))
}

/// Writes frames as an animated GIF at `fps` frames per second, upscaled by `scale`.
pub fn save_gif(frames: &[Frame], fps: u32, scale: u32, path: &Path) -> anyhow::Result<()> {
    let file = std::fs::File::create(path)
        .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", path.display()))?;
    let mut enc = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
    enc.set_repeat(image::codecs::gif::Repeat::Infinite)?;
    let delay = Delay::from_numer_denom_ms(1000, fps.max(1));
    for f in frames {
        let img = image::imageops::resize(
            &frame_image(f),
            f.width as u32 * scale,
            f.height as u32 * scale,
            image::imageops::FilterType::Nearest,
        );
        let rgba = RgbaImage::from_fn(img.width(), img.height(), |x, y| {
            let p = img.get_pixel(x, y).0;
            image::Rgba([p[0], p[1], p[2], 255])
        });
        enc.encode_frame(GifFrame::from_parts(rgba, 0, 0, delay))?;
    }
    Ok(())
}
