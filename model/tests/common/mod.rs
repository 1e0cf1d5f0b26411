#![allow(dead_code)]
use model::{MemoryConfig, VaeConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub fn tiny_vae() -> VaeConfig {
    VaeConfig {
        image_size: 64,
        latent: 8,
        channels: [8, 16, 16, 32],
    }
}

pub fn tiny_memory() -> MemoryConfig {
    MemoryConfig {
        latent: 8,
        action: 2,
        hidden: 16,
    }
}

pub fn random_frames(n: usize, side: usize, seed: u64) -> Vec<Vec<u8>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| (0..side * side * 3).map(|_| rng.random()).collect())
        .collect()
}

pub fn random_params(n: usize, scale: f32, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
}

/// A fresh directory, removed when dropped.
pub struct TempDir(std::path::PathBuf);

impl std::ops::Deref for TempDir {
    type Target = std::path::Path;
    fn deref(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub fn tempdir(name: &str) -> TempDir {
    let d = std::env::temp_dir().join(format!("model-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    TempDir(d)
}

/// A toy road scene: a sky/ground split at a random horizon and a coloured box at a random
/// place. Structured enough for a VAE to learn in a few hundred steps.
pub fn synthetic_frame(rng: &mut ChaCha8Rng, side: usize) -> Vec<u8> {
    let horizon = rng.random_range(side / 4..3 * side / 4);
    let (bx, by) = (
        rng.random_range(0..side - 12),
        rng.random_range(0..side - 12),
    );
    let bw = rng.random_range(6..12);
    let colour: [u8; 3] = [rng.random(), rng.random(), rng.random()];
    let mut f = vec![0u8; side * side * 3];
    for y in 0..side {
        for x in 0..side {
            let p = &mut f[(y * side + x) * 3..][..3];
            let c = if (bx..bx + bw).contains(&x) && (by..by + bw).contains(&y) {
                colour
            } else if y < horizon {
                [90, 140, 220]
            } else {
                [70, 70, 70]
            };
            p.copy_from_slice(&c);
        }
    }
    f
}

/// A segmentation of a synthetic frame: its square is class 4, the sky 6, the rest road (0).
pub fn synthetic_segmentation(frame: &[u8]) -> Vec<u8> {
    frame
        .chunks_exact(3)
        .map(|p| match p {
            [90, 140, 220] => 6,
            [70, 70, 70] => 0,
            _ => 4,
        })
        .collect()
}

pub fn synthetic_frames(n: usize, side: usize, seed: u64) -> Vec<Vec<u8>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| synthetic_frame(&mut rng, side)).collect()
}
