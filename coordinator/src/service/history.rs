//! The per-generation history file (JSON lines, one object per completed generation).

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::fs::{self, OpenOptions};
use std::io::Write;
use std::path::Path;

/// One completed generation, in the run's own sense of fitness.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct GenerationRecord {
    pub generation: u64,
    pub evaluations: u64,
    pub population: usize,
    pub best: f64,
    pub mean: f64,
    pub median: f64,
    pub worst: f64,
    pub best_ever: f64,
    pub sigma: f64,
    pub restarts: u32,
    /// Wall time of the generation, from its first task to its last result.
    pub seconds: f64,
}

/// Summary statistics of a generation's fitness values (best first in the run's sense).
pub fn summarise(fitness: &[f64], maximize: bool) -> (f64, f64, f64, f64) {
    let mut sorted = fitness.to_vec();
    sorted.sort_by(f64::total_cmp);
    if maximize {
        sorted.reverse();
    }
    let mean = sorted.iter().sum::<f64>() / sorted.len() as f64;
    let mid = sorted.len() / 2;
    let median = if sorted.len().is_multiple_of(2) {
        (sorted[mid - 1] + sorted[mid]) / 2.0
    } else {
        sorted[mid]
    };
    (sorted[0], mean, median, sorted[sorted.len() - 1])
}

pub fn append(path: &Path, record: &GenerationRecord) -> Result<()> {
    let mut line = serde_json::to_string(record)?;
    line.push('\n');
    let mut file = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening history file {}", path.display()))?;
    file.write_all(line.as_bytes())
        .with_context(|| format!("appending to history file {}", path.display()))
}

/// On resume: keep only the generations the checkpoint covers (a crash may have left later ones
/// that the resumed run will write again).
pub fn truncate_after(path: &Path, generation: u64) -> Result<()> {
    let Ok(text) = fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<GenerationRecord>(l).is_ok_and(|r| r.generation <= generation)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    fs::write(path, kept).with_context(|| format!("rewriting history file {}", path.display()))
}

pub fn read(path: &Path) -> Result<Vec<GenerationRecord>> {
    let text = fs::read_to_string(path)
        .with_context(|| format!("reading history file {}", path.display()))?;
    text.lines()
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{}:{}: not a generation record", path.display(), i + 1))
        })
        .collect()
}
