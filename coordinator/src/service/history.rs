//! The per-generation history file (JSON lines, one object per completed generation), and the
//! same records as CSV beside it ([`csv_path`]) for spreadsheets and plotting tools. The JSON
//! lines are the record; the CSV is kept equal to them (appended together, rebuilt from them on
//! resume).

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::fs::{self, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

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
/// The mean of finite numbers, in their order; None when it does not exist. Summed first, as
/// always (so every result stays bit for bit what it was); when the sum overflows (returns near
/// f64::MAX), each is divided first.
pub fn mean(values: impl Iterator<Item = f64> + Clone) -> Option<f64> {
    let n = values.clone().count() as f64;
    let plain = values.clone().sum::<f64>() / n;
    let mean = if plain.is_finite() {
        plain
    } else {
        values.map(|v| v / n).sum::<f64>()
    };
    mean.is_finite().then_some(mean)
}

pub fn summarise(fitness: &[f64], maximize: bool) -> (f64, f64, f64, f64) {
    let mut sorted = fitness.to_vec();
    sorted.sort_by(f64::total_cmp);
    if maximize {
        sorted.reverse();
    }
    let mean = mean(sorted.iter().copied()).unwrap_or(f64::NAN);
    let mid = sorted.len() / 2;
    let median = if sorted.len().is_multiple_of(2) {
        let (a, b) = (sorted[mid - 1], sorted[mid]);
        // Halved first only where the sum would overflow, so every other median is as before.
        Some((a + b) / 2.0)
            .filter(|m| m.is_finite())
            .unwrap_or(a / 2.0 + b / 2.0)
    } else {
        sorted[mid]
    };
    (sorted[0], mean, median, sorted[sorted.len() - 1])
}

/// The CSV's first line: every field of [`GenerationRecord`], in its order.
pub const CSV_HEADER: &str =
    "generation,evaluations,population,best,mean,median,worst,best_ever,sigma,restarts,seconds";

/// Where the CSV of the history at `path` goes: the same path with extension `.csv`
/// (`run.jsonl` -> `run.csv`; a history that already ends in `.csv` gets `.csv.csv`).
pub fn csv_path(path: &Path) -> PathBuf {
    let csv = path.with_extension("csv");
    if csv == path {
        let mut name = path.as_os_str().to_owned();
        name.push(".csv");
        PathBuf::from(name)
    } else {
        csv
    }
}

/// One CSV line (with its newline). Floats in Rust's shortest form that reads back exactly
/// (`0.25`, `1e-9`), which spreadsheets and CSV readers parse as numbers.
pub fn csv_row(r: &GenerationRecord) -> String {
    format!(
        "{},{},{},{:?},{:?},{:?},{:?},{:?},{:?},{},{:?}\n",
        r.generation,
        r.evaluations,
        r.population,
        r.best,
        r.mean,
        r.median,
        r.worst,
        r.best_ever,
        r.sigma,
        r.restarts,
        r.seconds
    )
}

/// Appends `text` to `path`, after `header` when the file is new or empty.
fn append_to(path: &Path, header: Option<&str>, text: &str, what: &str) -> Result<()> {
    let mut file = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {what} {}", path.display()))?;
    let empty = file.metadata().map_or(true, |m| m.len() == 0);
    let text = match header {
        Some(h) if empty => format!("{h}\n{text}"),
        _ => text.to_string(),
    };
    file.write_all(text.as_bytes())
        .with_context(|| format!("appending to {what} {}", path.display()))
}

/// Appends the generation to the history and to its CSV (a new CSV starts with its header).
pub fn append(path: &Path, record: &GenerationRecord) -> Result<()> {
    let mut line = serde_json::to_string(record)?;
    line.push('\n');
    append_to(path, None, &line, "history file")?;
    append_to(
        &csv_path(path),
        Some(CSV_HEADER),
        &csv_row(record),
        "history CSV",
    )
}

/// A fresh run: the old history and its CSV go.
pub fn remove(path: &Path) -> Result<()> {
    for p in [path.to_path_buf(), csv_path(path)] {
        if p.exists() {
            fs::remove_file(&p).with_context(|| format!("removing old history {}", p.display()))?;
        }
    }
    Ok(())
}

/// Writes the CSV of `records` (header and one line each) atomically.
fn write_csv(path: &Path, records: &[GenerationRecord]) -> Result<()> {
    let mut text = format!("{CSV_HEADER}\n");
    for r in records {
        text.push_str(&csv_row(r));
    }
    super::checkpoint::write_atomic(&csv_path(path), text.as_bytes())
}

/// On resume: keep only the generations the checkpoint covers (a crash may have left later ones
/// that the resumed run will write again). The CSV is rebuilt from the lines kept, so it matches
/// them even when it was missing (a history written before the CSV existed) or torn; with no
/// history file there is no CSV either.
pub fn truncate_after(path: &Path, generation: u64) -> Result<()> {
    let Ok(text) = fs::read_to_string(path) else {
        let csv = csv_path(path);
        if csv.exists() {
            fs::remove_file(&csv)
                .with_context(|| format!("removing stale history CSV {}", csv.display()))?;
        }
        return Ok(());
    };
    let mut kept = String::new();
    let mut records = Vec::new();
    for l in text.lines() {
        if let Ok(r) = serde_json::from_str::<GenerationRecord>(l)
            && r.generation <= generation
        {
            kept.push_str(l);
            kept.push('\n');
            records.push(r);
        }
    }
    fs::write(path, kept).with_context(|| format!("rewriting history file {}", path.display()))?;
    write_csv(path, &records)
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

#[cfg(test)]
mod tests {
    use super::*;

    fn record(generation: u64) -> GenerationRecord {
        let g = generation as f64;
        GenerationRecord {
            generation,
            evaluations: 8 * generation,
            population: 8,
            best: 1.0 / g,
            mean: 2.0 / g,
            median: 1.5 / g,
            worst: 4.0 / g,
            best_ever: 1.0 / g,
            sigma: 0.5,
            restarts: 0,
            seconds: 0.25,
        }
    }

    fn lines(path: &Path) -> Vec<String> {
        fs::read_to_string(path)
            .unwrap()
            .lines()
            .map(str::to_string)
            .collect()
    }

    #[test]
    fn the_csv_beside_the_history_has_a_header_and_a_row_per_generation_and_follows_truncation() {
        let dir = std::env::temp_dir().join(format!("history-csv-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("history.jsonl");
        let csv = csv_path(&path);
        assert_eq!(csv, dir.join("history.csv"));
        remove(&path).unwrap();
        for g in 1..=5 {
            append(&path, &record(g)).unwrap();
        }
        let rows = lines(&csv);
        assert_eq!(rows.len(), 6);
        assert_eq!(rows[0], CSV_HEADER);
        assert_eq!(rows[0].split(',').count(), rows[3].split(',').count());
        assert_eq!(rows[2], "2,16,8,0.5,1.0,0.75,2.0,0.5,0.5,0,0.25");
        // Every row reads back as the record it came from.
        let header: Vec<&str> = rows[0].split(',').collect();
        for (row, r) in rows[1..].iter().zip(read(&path).unwrap()) {
            let json = serde_json::to_value(&r).unwrap();
            for (name, cell) in header.iter().zip(row.split(',')) {
                let want = json[name].as_f64().unwrap();
                assert_eq!(cell.parse::<f64>().unwrap(), want, "{name} in {row}");
            }
        }

        // A resume from generation 3 drops the later lines from both files.
        truncate_after(&path, 3).unwrap();
        assert_eq!(read(&path).unwrap().len(), 3);
        assert_eq!(lines(&csv), rows[..4]);
        append(&path, &record(4)).unwrap();
        assert_eq!(lines(&csv), rows[..5]);

        // A history from before the CSV existed gets its CSV on resume.
        fs::remove_file(&csv).unwrap();
        truncate_after(&path, 10).unwrap();
        assert_eq!(lines(&csv), rows[..5]);
        // No history, no CSV: a stale one would disagree with the history started afresh.
        fs::remove_file(&path).unwrap();
        truncate_after(&path, 2).unwrap();
        assert!(!csv.exists());
        // A fresh run removes both.
        append(&path, &record(1)).unwrap();
        remove(&path).unwrap();
        assert!(!path.exists() && !csv.exists());
        assert_eq!(
            csv_path(Path::new("a/run.csv")),
            PathBuf::from("a/run.csv.csv")
        );
        fs::remove_dir_all(&dir).unwrap();
    }
}
