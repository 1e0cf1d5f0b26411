//! The `coordinator serve` and `worker` commands that run an experiment's evolutions by hand.

use super::evolve::run_config;
use super::{SUBSPACE_FILE, VALIDATION_FILE, member_names, run_id};
use crate::experiment::Loaded;
use crate::subspace::ControllerSubspace;
use anyhow::{Context, Result};
use model::Bundle;
use std::path::Path;

/// Writes each evolution's run configuration into `dir`
/// (`evolution-distributed*/run-config.json`) and returns the `coordinator serve --run-config`
/// commands that run them as services, for worker processes started by hand (`worker run
/// --connect ...`): same run, same seeds, same result. An ensemble's members are served one after the other, then averaged by
/// `worker average` (with `ensemble.select`, after `worker validate` has driven each in the
/// validation town).
pub fn serve_command(dir: &Path, loaded: &Loaded) -> Result<String> {
    let experiment = &loaded.experiment;
    let bundle_dir = dir.join("bundle");
    let bundle = Bundle::load(&bundle_dir).with_context(|| {
        format!(
            "run the pipeline up to its bundle stage in {} first",
            dir.display()
        )
    })?;
    let subspace = match experiment.evolution.controller.subspace {
        Some(_) => {
            let found: ControllerSubspace = support::read_json(&dir.join(SUBSPACE_FILE))
                .with_context(|| {
                    format!(
                        "run the pipeline up to its subspace stage in {} first",
                        dir.display()
                    )
                })?;
            Some(found.subspace)
        }
        None => None,
    };
    let dimension = subspace.as_ref().map_or_else(
        || experiment.controller_dimension(&bundle),
        |s| s.search_dimension(),
    );
    let mut commands = Vec::new();
    let mut bests = Vec::new();
    for k in 0..experiment.ensemble.members {
        let evo = dir.join(
            member_names(k)
                .1
                .replace("evolution", "evolution-distributed"),
        );
        std::fs::create_dir_all(&evo).with_context(|| format!("creating {}", evo.display()))?;
        let seed = experiment.member_seed(k);
        let id = run_id(loaded, &bundle, k);
        let config = run_config(experiment, &id, seed, dimension, subspace.clone());
        let config_path = evo.join("run-config.json");
        support::write_json(&config_path, &config)?;
        commands.push(format!(
            "coordinator serve --run-config {} --bundle {} \\\n  --checkpoint {} --history {} --plot {} --best {}",
            config_path.display(),
            bundle_dir.display(),
            evo.join("checkpoint.json").display(),
            evo.join("history.jsonl").display(),
            evo.join("fitness.png").display(),
            evo.join("best.json").display(),
        ));
        bests.push(evo.join("best.json").display().to_string());
    }
    let governor = experiment
        .agent
        .governor_kmh
        .map_or(String::new(), |g| format!(" --speed-governor {g}"));
    let controller = if bests.len() > 1 {
        let keep = match experiment.ensemble.select {
            Some(n) => {
                for best in &bests {
                    let v = Path::new(best).with_file_name(VALIDATION_FILE);
                    let others = match experiment.ensemble.validation_other_weather_copies {
                        0 => String::new(),
                        n => format!(" --other-weather-copies {n}"),
                    };
                    commands.push(format!(
                        "worker validate --bundle {} --controller {best}{others}{governor} --out {}",
                        bundle_dir.display(),
                        v.display()
                    ));
                }
                format!(" --keep-best {n}")
            }
            None => String::new(),
        };
        let average = dir.join("ensemble-distributed.json").display().to_string();
        commands.push(format!(
            "worker average --out {average}{keep} {}",
            bests.join(" ")
        ));
        average
    } else {
        bests[0].clone()
    };
    commands.push(format!(
        "worker evaluate --bundle {} --controller {controller}{governor} --out {}",
        bundle_dir.display(),
        dir.join("report-distributed").display()
    ));
    Ok(commands.join("\n"))
}
