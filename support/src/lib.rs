//! What the crates' files and binaries share and none of them owns: JSON files read with the
//! file named in every error and written atomically ([`read_json`], [`write_json`]), logging
//! and a clean exit for the binaries ([`cli`]), and the allocator's tuning for numeric work
//! ([`malloc`]).

pub mod cli;
pub mod malloc;

use anyhow::{Context, Result};
use std::path::Path;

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
