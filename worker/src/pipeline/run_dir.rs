//! The run directory: where each stage writes, the resolved experiment, and each stage's key.
//!
//! A stage is keyed, as Make or DVC key their targets, by a hash of the part of the experiment
//! it reads and of the keys of the stages it reads from. Its `<stage>.done` marker holds that
//! key and the part itself: a rerun skips a stage whose key is the same, and runs again, from
//! scratch, one whose key changed, saying which settings did. So changing the evolution reuses
//! the data, V and M, and changing V redoes V and everything after it. A stage cut off half-way
//! leaves `<stage>.started` with its key: it resumes from its checkpoint only under that key.

use crate::experiment::Loaded;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A stage's work; it reports through the `say` it is given.
pub(super) type StageFn<'a> = dyn FnMut(&mut dyn FnMut(&str)) -> Result<()> + 'a;

/// The run directory.
pub(super) struct RunDir(PathBuf);

/// The resolved experiment file a run directory keeps.
pub const EXPERIMENT_FILE: &str = "experiment.toml";
/// What a run directory keeps of how it was last run: the experiment's name, hash, sources
/// and command line.
pub const RUN_FILE: &str = "run.json";
const TIMINGS_FILE: &str = "timings.json";

/// How a run was started: [`RUN_FILE`].
#[derive(Debug, Serialize, Deserialize)]
pub struct RunRecord {
    pub name: String,
    pub experiment_sha256: String,
    pub sources: Vec<String>,
    pub command: Vec<String>,
}

impl RunDir {
    /// Creates `dir` if needed and records the experiment and the command line there.
    pub(super) fn open(dir: &Path, loaded: &Loaded, command: &[String]) -> Result<RunDir> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let run = RunDir(dir.to_path_buf());
        let e = &loaded.experiment;
        let header = format!(
            "# The experiment '{}' as resolved from {}\n# sha256 {}\n\n",
            loaded.name,
            loaded.sources.join(" + "),
            e.sha256()
        );
        let path = run.path(EXPERIMENT_FILE);
        std::fs::write(&path, header + &e.to_toml())
            .with_context(|| format!("writing {}", path.display()))?;
        let record = RunRecord {
            name: loaded.name.clone(),
            experiment_sha256: e.sha256(),
            sources: loaded.sources.clone(),
            command: command.to_vec(),
        };
        support::write_json(&run.path(RUN_FILE), &record)?;
        Ok(run)
    }

    pub(super) fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

/// What a `<stage>.done` or `<stage>.started` marker holds.
#[derive(Debug, Serialize, Deserialize)]
struct Marker {
    key: String,
    /// The part of the experiment the stage read, and the stages it read from.
    reads: Value,
}

/// What a stage depends on: the part of the experiment it reads, and the stages whose outputs
/// it reads (already run or skipped in this run).
pub(super) struct Reads<'a> {
    pub part: Value,
    pub after: &'a [&'a str],
    /// What it writes, cleared before it runs from scratch.
    pub outputs: &'a [&'a str],
}

/// Runs stages in a run directory, skipping those whose key is unchanged and timing the
/// others into `timings.json`.
pub(super) struct Stages<'a> {
    run: &'a RunDir,
    timings: Vec<(String, f64)>,
    keys: HashMap<String, String>,
    ran: Vec<String>,
}

impl<'a> Stages<'a> {
    pub(super) fn new(run: &'a RunDir) -> Result<Stages<'a>> {
        let path = run.path(TIMINGS_FILE);
        let timings = match path.exists() {
            true => support::read_json(&path)?,
            false => Vec::new(),
        };
        Ok(Stages {
            run,
            timings,
            keys: HashMap::new(),
            ran: Vec::new(),
        })
    }

    /// The run directory, borrowed for as long as the stages are (not just this call), so
    /// that a stage's work may read it while [`Stages::run`] runs it.
    pub(super) fn dir(&self) -> &'a RunDir {
        self.run
    }

    /// Runs stage `name` unless its `.done` marker holds the key `reads` gives it, then times
    /// and marks it.
    pub(super) fn run(
        &mut self,
        name: &str,
        reads: Reads,
        say: &mut dyn FnMut(&str),
        f: &mut StageFn,
    ) -> Result<()> {
        let after = reads
            .after
            .iter()
            .map(|s| match self.keys.get(*s) {
                Some(key) => Ok((*s, key.as_str())),
                None => anyhow::bail!("stage {name} reads stage {s}, which has not run before it"),
            })
            .collect::<Result<BTreeMap<&str, &str>>>()?;
        let reads_value = json!({ "experiment": reads.part, "stages": after });
        let key = key_of(name, &reads_value);
        let done = self.run.path(&format!("{name}.done"));
        let started = self.run.path(&format!("{name}.started"));
        let old = read_marker(&done);
        self.keys.insert(name.to_string(), key.clone());
        if old.as_ref().is_some_and(|m| m.key == key) {
            say(&format!("[{name}] done already, skipped"));
            return Ok(());
        }
        if let Some(old) = &old {
            say(&format!(
                "[{name}] {}: running again",
                changes(&old.reads, &reads_value)
            ));
        }
        // Resume from a checkpoint only if it was made under the same key.
        let resumable = read_marker(&started).is_some_and(|m| m.key == key) && old.is_none();
        if !resumable {
            for out in reads.outputs {
                fresh(&self.run.path(out))?;
            }
        }
        remove(&done)?;
        let marker = Marker {
            key,
            reads: reads_value,
        };
        support::write_json(&started, &marker)?;
        say(&format!("[{name}] ..."));
        let t = Instant::now();
        f(say)?;
        let secs = t.elapsed().as_secs_f64();
        self.timings.retain(|(n, _)| n != name);
        self.timings.push((name.to_string(), secs));
        support::write_json(&self.run.path(TIMINGS_FILE), &self.timings)?;
        support::write_json(&done, &marker)?;
        remove(&started)?;
        self.ran.push(name.to_string());
        say(&format!("[{name}] finished in {secs:.1} s"));
        Ok(())
    }

    /// Seconds per stage, in the order they last ran, over every run in this directory.
    pub(super) fn timings(&self) -> Vec<(String, f64)> {
        self.timings.clone()
    }

    /// The stages this run ran (not skipped), in order.
    pub(super) fn ran(&self) -> Vec<String> {
        self.ran.clone()
    }
}

fn key_of(name: &str, reads: &Value) -> String {
    let json = serde_json::to_vec(&json!({ "stage": name, "reads": reads }))
        .expect("stage reads are plain data");
    hex::encode(&Sha256::digest(json)[..8])
}

/// A marker, or None where there is none or it is not one (an older run's empty file).
fn read_marker(path: &Path) -> Option<Marker> {
    let text = std::fs::read_to_string(path).ok()?;
    serde_json::from_str(&text).ok()
}

/// What differs between two stages' reads, as a phrase: the settings that changed, with their
/// old and new values, and the stages read from that changed.
fn changes(old: &Value, new: &Value) -> String {
    let (mut a, mut b) = (BTreeMap::new(), BTreeMap::new());
    flatten("", old, &mut a);
    flatten("", new, &mut b);
    let mut settings = Vec::new();
    let mut stages = Vec::new();
    for key in a.keys().chain(b.keys().filter(|k| !a.contains_key(*k))) {
        let (x, y) = (a.get(key), b.get(key));
        if x == y {
            continue;
        }
        if let Some(stage) = key.strip_prefix("stages.") {
            stages.push(stage.to_string());
        } else {
            let key = key.strip_prefix("experiment.").unwrap_or(key);
            let show = |v: Option<&String>| v.cloned().unwrap_or_else(|| "absent".into());
            settings.push(format!("{key} {} -> {}", show(x), show(y)));
        }
    }
    let mut said = Vec::new();
    if !settings.is_empty() {
        said.push(format!("the experiment changed ({})", settings.join(", ")));
    }
    if !stages.is_empty() {
        said.push(format!("{} changed", stages.join(", ")));
    }
    if said.is_empty() {
        said.push("an older run's marker".into());
    }
    said.join(", and ")
}

fn flatten(prefix: &str, v: &Value, out: &mut BTreeMap<String, String>) {
    match v {
        Value::Object(map) if !map.is_empty() => {
            for (k, v) in map {
                let key = match prefix {
                    "" => k.clone(),
                    p => format!("{p}.{k}"),
                };
                flatten(&key, v, out);
            }
        }
        _ => {
            out.insert(prefix.to_string(), v.to_string());
        }
    }
}

/// Empties a stage's output (a directory or a file) before it is written again from scratch.
pub(super) fn fresh(path: &Path) -> Result<()> {
    if path.is_dir() {
        std::fs::remove_dir_all(path).with_context(|| format!("clearing {}", path.display()))?;
    } else {
        remove(path)?;
    }
    Ok(())
}

fn remove(path: &Path) -> Result<()> {
    match std::fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(e).with_context(|| format!("removing {}", path.display())),
    }
}

/// What a stage reads of the experiment, as a [`Reads`] part, for stages that read nothing
/// beyond the stages before them.
pub(super) fn nothing() -> Value {
    json!({})
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn changes_name_the_settings_and_the_stages_that_differ() {
        let old = json!({"experiment": {"evolution": {"generations": 3, "population": 8}}, "stages": {"bundle": "ab"}});
        let new = json!({"experiment": {"evolution": {"generations": 4, "population": 8}}, "stages": {"bundle": "cd"}});
        assert_eq!(
            changes(&old, &new),
            "the experiment changed (evolution.generations 3 -> 4), and bundle changed"
        );
        let new = json!({"experiment": {"evolution": {"generations": 3, "population": 8, "seed": 2}}, "stages": {"bundle": "ab"}});
        assert_eq!(
            changes(&old, &new),
            "the experiment changed (evolution.seed absent -> 2)"
        );
    }
}
