//! What a finished run leaves behind: `best.json`, one schema for every writer (`coordinator
//! serve --best` and the driving pipeline alike) and every reader (`worker evaluate`,
//! `worker average`).

use crate::cmaes::Drift;
use crate::service::RunSummary;
use crate::service::checkpoint::write_atomic;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// An evolution's result: the search distribution's final mean, which averages out the luck of
/// single samples (the best sample ever drawn was scored on only a few episodes), with the best
/// sample beside it, and the bundle the workers evaluated both with.
///
/// An unknown key is an error, so that a file of another schema is refused by name.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BestFile {
    /// The final mean, as a vector the workers would receive.
    pub parameters: Vec<f64>,
    /// The best sample's fitness (its mean return over its episodes).
    pub fitness: f64,
    pub best_sample: Vec<f64>,
    pub generations: u64,
    /// The SHA-256 of the bundle the run served its workers ([`crate::service::bundle::hash_path`]);
    /// empty for a run that served none (a textbook objective), and in files written before
    /// it was recorded.
    #[serde(default)]
    pub bundle_sha256: String,
    /// How much of the final mean is drift rather than selection; absent in files written
    /// before it was measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drift: Option<Drift>,
}

impl BestFile {
    /// The result of a finished run whose workers evaluated with the bundle `bundle_sha256`.
    pub fn of(summary: &RunSummary, bundle_sha256: &str) -> Result<BestFile> {
        let (best_sample, fitness) = summary
            .best
            .clone()
            .context("the run evaluated no candidate, so there is no best one")?;
        Ok(BestFile {
            parameters: summary.mean.clone(),
            fitness,
            best_sample,
            generations: summary.generations,
            bundle_sha256: bundle_sha256.to_string(),
            drift: Some(summary.state.drift()),
        })
    }

    /// Writes it to `path` atomically, as pretty JSON.
    pub fn write(&self, path: &Path) -> Result<()> {
        let bytes = serde_json::to_vec_pretty(self).expect("a best file is plain data");
        write_atomic(path, &bytes).with_context(|| format!("writing {}", path.display()))
    }

    pub fn read(path: &Path) -> Result<BestFile> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text)
            .with_context(|| format!("{}: not a best.json (a run's result)", path.display()))
    }
}
