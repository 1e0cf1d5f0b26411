//! Checkpoints: the whole run state after a generation, written atomically (temp file, fsync,
//! rename, fsync of the folder), so a crash leaves either the old checkpoint or the new one.
//! The format is postcard (binary serde): f64s are stored as their exact bits.

use crate::cmaes::CmaEs;
use crate::service::config::RunConfig;
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::fs::{self, File};
use std::io::Write;
use std::path::Path;

const MAGIC: &str = "cma-coordinator-checkpoint";
const FORMAT_VERSION: u32 = 1;

/// Everything a resumed run needs to continue exactly where the checkpoint was taken.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Checkpoint {
    pub magic: String,
    pub format_version: u32,
    pub run: RunConfig,
    /// The optimiser, after its last tell().
    pub es: CmaEs,
    /// Best fitness of each completed generation, for status and plots after a resume.
    pub best_per_generation: Vec<f64>,
}

impl Checkpoint {
    pub fn new(run: RunConfig, es: CmaEs, best_per_generation: Vec<f64>) -> Checkpoint {
        Checkpoint {
            magic: MAGIC.into(),
            format_version: FORMAT_VERSION,
            run,
            es,
            best_per_generation,
        }
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        postcard::to_stdvec(self).context("serialising checkpoint")
    }

    pub fn from_bytes(bytes: &[u8], origin: &Path) -> Result<Checkpoint> {
        let cp: Checkpoint = postcard::from_bytes(bytes).with_context(|| {
            format!(
                "{} is not a readable coordinator checkpoint",
                origin.display()
            )
        })?;
        if cp.magic != MAGIC || cp.format_version != FORMAT_VERSION {
            bail!(
                "{}: not a coordinator checkpoint of format {FORMAT_VERSION} (found {:?} v{})",
                origin.display(),
                cp.magic,
                cp.format_version
            );
        }
        Ok(cp)
    }

    pub fn load(path: &Path) -> Result<Checkpoint> {
        let bytes =
            fs::read(path).with_context(|| format!("reading checkpoint {}", path.display()))?;
        Checkpoint::from_bytes(&bytes, path)
    }
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    fs::create_dir_all(dir).with_context(|| format!("creating folder {}", dir.display()))?;
    let name = path
        .file_name()
        .with_context(|| format!("{} has no file name", path.display()))?;
    let tmp = dir.join(format!(".{}.tmp", name.to_string_lossy()));
    let mut file = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    file.write_all(bytes)
        .and_then(|_| file.sync_all())
        .with_context(|| format!("writing {}", tmp.display()))?;
    drop(file);
    fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    // The rename itself is durable only once the folder is synced.
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}
