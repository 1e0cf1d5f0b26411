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

pub fn tempdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("model-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}
