//! The `coordinator serve` and `worker` commands that run a preset's evolutions by hand.

use super::{Preset, SUBSPACE_FILE, VALIDATION_FILE, member_names, run_id};
use crate::controller::member_seed;
use anyhow::{Context, Result};
use model::Bundle;
use std::path::Path;

/// The `coordinator serve` commands that run this preset's evolutions as services, for worker
/// processes started by hand (`worker run --connect ...`): same run, same seeds, same result.
/// An ensemble's members are served one after the other, then averaged by `worker average`
/// (with `select_members`, after `worker validate` has driven each in the validation town).
pub fn serve_command(dir: &Path, preset: &Preset) -> Result<String> {
    let bundle_dir = dir.join("bundle");
    let bundle = Bundle::load(&bundle_dir).with_context(|| {
        format!(
            "run the pipeline up to its bundle stage in {} first",
            dir.display()
        )
    })?;
    let mut commands = Vec::new();
    let mut bests = Vec::new();
    for k in 0..preset.ensemble.max(1) {
        let (_, evo) = member_names(k);
        let evo = dir.join(evo.replace("evolution", "evolution-distributed"));
        let seed = member_seed(preset.seed, k);
        commands.push(format!(
            "coordinator serve --run-id {} --objective '{}' {} --x0 0 --sigma0 {} --population {} --selection {}{} \\\n  --maximize --seed {seed} --episodes {} --episode-seed {seed} --max-generations {} \\\n  --bundle {} --checkpoint {} --history {} --plot {} --best {}",
            run_id(preset, &bundle, k),
            preset.driving().objective(),
            match preset.controller_subspace {
                Some(_) => format!("--subspace {}", dir.join(SUBSPACE_FILE).display()),
                None => format!("--dimension {}", preset.controller_dimension(&bundle)),
            },
            preset.sigma0,
            preset.population,
            if preset.paper_selection {
                "paper"
            } else {
                "standard"
            },
            if preset.separable { " --separable" } else { "" },
            preset.episodes_per_candidate,
            preset.generations,
            bundle_dir.display(),
            evo.join("checkpoint.json").display(),
            evo.join("history.jsonl").display(),
            evo.join("fitness.png").display(),
            evo.join("best.json").display(),
        ));
        bests.push(evo.join("best.json").display().to_string());
    }
    if bests.len() > 1 {
        let keep = match preset.select_members {
            Some(n) => {
                for best in &bests {
                    let v = Path::new(best).with_file_name(VALIDATION_FILE);
                    let others = match preset.validation_other_weather_copies {
                        0 => String::new(),
                        n => format!(" --other-weather-copies {n}"),
                    };
                    commands.push(format!(
                        "worker validate --bundle {} --controller {best}{others} --out {}",
                        bundle_dir.display(),
                        v.display()
                    ));
                }
                format!(" --keep-best {n}")
            }
            None => String::new(),
        };
        commands.push(format!(
            "worker average --out {}{keep} {}",
            dir.join("ensemble-distributed.json").display(),
            bests.join(" ")
        ));
    }
    Ok(commands.join("\n"))
}
