//! The run directory: where each stage writes, the `.done` marker that lets a rerun skip it,
//! the seconds each stage took, and the preset every rerun must share.

use super::Preset;
use anyhow::{Context, Result, ensure};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A stage's work; it reports through the `say` it is given.
pub(super) type StageFn<'a> = dyn FnMut(&mut dyn FnMut(&str)) -> Result<()> + 'a;

/// The run directory and its stage markers.
pub(super) struct RunDir(PathBuf);

impl RunDir {
    /// Creates `dir` if needed and records `preset` there, or checks it against the one a
    /// first run recorded: only the choice among an ensemble's members may change, which
    /// makes the evaluations (and, with other validation copies, the validations) stale.
    pub(super) fn open(dir: &Path, preset: &Preset, say: &mut dyn FnMut(&str)) -> Result<RunDir> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let run = RunDir(dir.to_path_buf());
        run.check_preset(preset, say)?;
        Ok(run)
    }

    fn check_preset(&self, preset: &Preset, say: &mut dyn FnMut(&str)) -> Result<()> {
        let preset_path = self.path("preset.json");
        if preset_path.exists() {
            let old: Preset = model::read_json(&preset_path)?;
            let same_but_selection = Preset {
                ensemble: preset.ensemble,
                select_members: preset.select_members,
                validation_other_weather_copies: preset.validation_other_weather_copies,
                ..old.clone()
            } == *preset;
            ensure!(
                same_but_selection,
                "{} was started with preset '{}' and other settings; use another directory or the same preset",
                self.0.display(),
                old.name
            );
            if old != *preset {
                // The members already evolved stay valid (each has its own seed and directory);
                // only the choice among them, and so the evaluation, changes.
                say(&format!(
                    "ensemble of {} evolutions{}{} instead of {}{}{}: evolving what is missing and evaluating again",
                    preset.ensemble,
                    kept(preset.select_members),
                    other_copies(preset.validation_other_weather_copies),
                    old.ensemble,
                    kept(old.select_members),
                    other_copies(old.validation_other_weather_copies),
                ));
                let mut stale = vec!["evaluate".to_string(), "validate".to_string()];
                if old.validation_other_weather_copies != preset.validation_other_weather_copies {
                    stale.extend(
                        (1..=old.ensemble.max(preset.ensemble))
                            .map(|k| format!("validate-member-{k}")),
                    );
                }
                for stage in stale {
                    let marker = self.path(&format!("{stage}.done"));
                    if marker.exists() {
                        std::fs::remove_file(&marker)
                            .with_context(|| format!("removing {}", marker.display()))?;
                    }
                }
                model::write_json(&preset_path, preset)?;
            }
        } else {
            model::write_json(&preset_path, preset)?;
        }
        Ok(())
    }

    pub(super) fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
    fn done(&self, stage: &str) -> bool {
        self.path(&format!("{stage}.done")).exists()
    }
    fn mark(&self, stage: &str) -> Result<()> {
        std::fs::write(self.path(&format!("{stage}.done")), b"")
            .with_context(|| format!("marking stage {stage} done"))
    }
}

/// How many members an ensemble keeps, as a phrase after "ensemble of K evolutions".
fn kept(select_members: Option<usize>) -> String {
    select_members.map_or(String::new(), |n| format!(" keeping the best {n}"))
}

/// The validation's copies in other weathers, as a phrase after [`kept`].
fn other_copies(n: u32) -> String {
    match n {
        0 => String::new(),
        n => format!(" (validated in {n} more copies in other weathers)"),
    }
}

/// Runs stages in a run directory, skipping those marked done and timing the others into
/// `timings.json`.
pub(super) struct Stages<'a> {
    run: &'a RunDir,
    timings: Vec<(String, f64)>,
}

impl<'a> Stages<'a> {
    pub(super) fn new(run: &'a RunDir) -> Result<Stages<'a>> {
        let path = run.path(TIMINGS_FILE);
        let timings = match path.exists() {
            true => model::read_json(&path)?,
            false => Vec::new(),
        };
        Ok(Stages { run, timings })
    }

    /// The run directory, borrowed for as long as the stages are (not just this call), so
    /// that a stage's work may read it while [`Stages::run`] runs it.
    pub(super) fn dir(&self) -> &'a RunDir {
        self.run
    }

    /// Runs stage `name` unless it is marked done, then times and marks it.
    pub(super) fn run(
        &mut self,
        name: &str,
        say: &mut dyn FnMut(&str),
        f: &mut StageFn,
    ) -> Result<()> {
        if self.run.done(name) {
            say(&format!("[{name}] done already, skipped"));
            return Ok(());
        }
        say(&format!("[{name}] ..."));
        let t = Instant::now();
        f(say)?;
        let secs = t.elapsed().as_secs_f64();
        self.timings.retain(|(n, _)| n != name);
        self.timings.push((name.to_string(), secs));
        model::write_json(&self.run.path(TIMINGS_FILE), &self.timings)?;
        self.run.mark(name)?;
        say(&format!("[{name}] finished in {secs:.1} s"));
        Ok(())
    }

    /// Seconds per stage, in the order they last ran, over every run in this directory.
    pub(super) fn timings(&self) -> Vec<(String, f64)> {
        self.timings.clone()
    }
}

const TIMINGS_FILE: &str = "timings.json";

/// Empties a stage's output directory before it is written again from scratch.
pub(super) fn fresh(dir: &Path) -> Result<()> {
    if dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    Ok(())
}
