//! What the driving tests share: tiny untrained bundles and scratch folders.

use model::{Bundle, MemoryConfig, VaeConfig};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// V's sizes in the tests: 64x64 frames, z = 8.
pub const TINY_VAE: VaeConfig = VaeConfig {
    image_size: 64,
    latent: 8,
    channels: [4, 8, 8, 8],
};

/// A tiny untrained bundle (V as [`TINY_VAE`], LSTM 16): the controller still sees features
/// of the frame, and its bias alone already decides how far the car gets.
pub fn tiny_bundle(dir: &Path, seed: u64) -> Arc<Bundle> {
    let memory = MemoryConfig {
        latent: 8,
        action: 2,
        hidden: 16,
    };
    Bundle::write_untrained(dir, &TINY_VAE, &memory, seed).unwrap();
    Arc::new(Bundle::load(dir).unwrap())
}

/// An empty scratch folder of this process's own.
pub fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("worker-e2e-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}
