//! World Models' V, M and C for driving (paper Algorithm 1, steps 1 to 3, and the controller of
//! step 4): the driving data set on disk, the VAE and the LSTM memory and their training in
//! candle, a fast frozen inference path, the linear controller, the `Policy` that drives one or
//! many episodes, and the hashed model bundle that workers and the coordinator agree on.

pub mod bundle;
pub mod collect;
pub mod config;
pub mod controller;
pub mod conv;
pub mod dataset;
pub mod encode;
pub mod fast;
pub mod memory;
pub mod npy;
pub mod optim;
pub mod params;
pub mod picture;
pub mod policy;
pub mod progress;
pub mod train_memory;
pub mod train_vae;
pub mod vae;

pub use bundle::Bundle;
pub use config::{MemoryConfig, VaeConfig};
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
