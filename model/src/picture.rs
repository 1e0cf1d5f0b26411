//! The reconstruction picture: rows of frames and, under each, V's reconstruction (z = mean).

use std::path::Path;

use anyhow::{Context, Result, ensure};
use image::RgbImage;

use crate::vae::{Vae, inputs_to_tensor};

/// Writes a PNG: for each group (e.g. training weathers, held-out weathers), one row of frames
/// and one row of their reconstructions, with a 2-pixel white gap between tiles.
pub fn reconstruction_grid(vae: &Vae, groups: &[Vec<Vec<u8>>], path: &Path) -> Result<()> {
    ensure!(
        !groups.is_empty() && groups.iter().all(|g| !g.is_empty()),
        "no frames to draw"
    );
    let side = vae.config.image_size;
    let gap = 2;
    let cols = groups.iter().map(|g| g.len()).max().unwrap_or(1);
    let (w, h) = (
        cols * (side + gap) + gap,
        groups.len() * 2 * (side + gap) + gap,
    );
    let mut img = RgbImage::from_pixel(w as u32, h as u32, image::Rgb([255, 255, 255]));
    for (g, frames) in groups.iter().enumerate() {
        let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
        let (mu, _) = vae.encode(&inputs_to_tensor(&refs, &vae.config)?)?;
        let recon = vae.decode(&mu)?.flatten_all()?.to_vec1::<f32>()?;
        for (c, frame) in frames.iter().enumerate() {
            let x0 = gap + c * (side + gap);
            let y0 = gap + 2 * g * (side + gap);
            let plane = side * side;
            for y in 0..side {
                for x in 0..side {
                    let p = y * side + x;
                    let orig = [frame[p * 3], frame[p * 3 + 1], frame[p * 3 + 2]];
                    img.put_pixel((x0 + x) as u32, (y0 + y) as u32, image::Rgb(orig));
                    let r = |ch: usize| {
                        (recon[(c * plane + p) * 3 + ch].clamp(0.0, 1.0) * 255.0).round() as u8
                    };
                    img.put_pixel(
                        (x0 + x) as u32,
                        (y0 + side + gap + y) as u32,
                        image::Rgb([r(0), r(1), r(2)]),
                    );
                }
            }
        }
    }
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}
