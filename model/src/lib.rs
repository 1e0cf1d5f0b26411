//! The learned side of the driving agent: World Models' V (the VAE), M (the LSTM memory) and C
//! (the linear controller) of paper Algorithm 1, steps 1 to 3 and the controller of step 4.
//! The crate covers the driving data they learn from, their training, and the frozen, hashed form
//! (`Bundle`, `Policy`, `BatchedPolicy`) that workers drive with. See README.md for the formats.

pub mod bundle;
pub mod cli;
pub mod collect;
pub mod config;
pub mod controller;
pub mod conv;
pub mod dataset;
pub mod encode;
pub mod fast;
pub mod malloc;
pub mod memory;
pub mod npy;
pub mod optim;
pub mod params;
pub mod picture;
pub mod policy;
pub mod progress;
pub mod score;
pub mod train_memory;
pub mod train_vae;
pub mod vae;

pub use bundle::Bundle;
pub use config::{Exposure, MemoryConfig, VaeConfig};
pub use controller::{Action, Controller};
pub use memory::Memory;
pub use policy::{BatchedPolicy, Policy};
pub use vae::Vae;

use std::path::Path;

use anyhow::{Context, Result};

/// Reads a JSON file into `T`, naming the file in any error.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// Writes `value` as pretty JSON, atomically (a temporary file renamed over the target), so a
/// crash never leaves a half-written config or checkpoint record.
pub fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, text + "\n").with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}
