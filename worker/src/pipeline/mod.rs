//! The main job, in one process: collect driving data, train V, encode, train M, freeze the
//! bundle, evolve C with an in-process coordinator and local driving workers, and evaluate on
//! the CoRL2017 benchmark (paper Algorithm 1, then its tables).
//!
//! Everything lands in one run directory:
//!
//! ```text
//! run/
//!   preset.json          the preset in full (a rerun must use the same one)
//!   timings.json         seconds per stage
//!   data/                expert driving frames (Town01, training weathers)
//!   heldout/             a few frames in the test town and weathers, for the reconstruction picture
//!   vae/ latents/ memory/  V, the encoded data set, M
//!   bundle/              frozen V + M, named by its hash
//!   subspace.json        with `controller_subspace` K: the directions C is searched in
//!   evolution/           checkpoint.json, history.jsonl, fitness.png, best.json (the controller)
//!   evolution-2/ ...     with `ensemble` K > 1: members 2..K, as evolution/
//!   evolution*/validation.json  with K > 1: each member in the validation town (Town01's copies)
//!   ensemble.json        with K > 1: the average of the members' controllers (with
//!                        `select_members` N, of the N that drove the validation town best),
//!                        the one evaluated
//!   evolution*/report/   with K > 1: each member evaluated alone (results.json, results.md, birdseye_*.png)
//!   report/              results.json, results.md, reconstructions.png, birdseye_*.png, episode_*.gif,
//!                        and with K > 1 validation.json (the average in the validation town)
//!                        and members.md (each member, their mean, the average, with the
//!                        validation town's row; then each one's successes per weather)
//! ```
//!
//! A stage whose output is complete (its `<stage>.done` marker is there) is skipped, so a rerun
//! continues where the last one stopped; training and evolution resume from their checkpoints.

mod evolve;
mod members;
mod models;
mod preset;
mod run_dir;
mod serve;

pub use crate::controller::BestController;
pub use preset::{ControllerInputs, Preset};
pub use serve::serve_command;

use crate::controller::{Ensemble, EnsembleMember, member_seed};
use crate::evaluate::{self, EvaluationOptions};
use crate::subspace::ControllerSubspace;
use crate::validation::{Validation, ValidationOptions};
use anyhow::{Context, Result, ensure};
use coordinator::subspace::Subspace;
use model::Bundle;
use model::dataset::Dataset;
use run_dir::{RunDir, Stages};
use serde::{Deserialize, Serialize};
use sim::benchmark::Condition;
use std::path::Path;
use std::sync::Arc;

fn blind(weather_blind: bool) -> &'static str {
    if weather_blind {
        " (weather-blind)"
    } else {
        ""
    }
}

/// The run directory's file of C's search subspace (with `controller_subspace`).
const SUBSPACE_FILE: &str = "subspace.json";
/// A controller's file of its drive in the validation town, beside its best.json or report.
const VALIDATION_FILE: &str = "validation.json";

/// The stage and the directory of ensemble member `k`: member 0 is the single evolution's.
fn member_names(k: usize) -> (String, String) {
    match k {
        0 => ("evolve".into(), "evolution".into()),
        _ => (format!("evolve-{}", k + 1), format!("evolution-{}", k + 1)),
    }
}

/// The evolution's run id, which its checkpoints carry.
fn run_id(preset: &Preset, bundle: &Bundle, k: usize) -> String {
    let inputs = match preset.controller_inputs {
        ControllerInputs::ZAndH => "",
        ControllerInputs::Z => "-z",
    };
    let subspace = preset.controller_subspace.map_or(String::new(), |k| {
        let blind = if preset.subspace_weather_blind {
            "-wb"
        } else {
            ""
        };
        format!("-s{k}{blind}")
    });
    let base = format!("{}-{}{inputs}{subspace}", preset.name, &bundle.hash()[..12]);
    match k {
        0 => base,
        _ => format!("{base}-m{}", k + 1),
    }
}

/// What the pipeline produced.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PipelineReport {
    pub bundle_hash: String,
    /// The evolutions whose controller (or average of controllers) was evaluated.
    pub evolutions: Vec<EnsembleMember>,
    pub paper_table: String,
    /// With an ensemble: Straight's success for each member alone, their mean and the average.
    #[serde(default)]
    pub members_table: Option<String>,
    /// With an ensemble: Straight's successes per condition and weather, each member's and
    /// the average's.
    #[serde(default)]
    pub weathers_table: Option<String>,
    pub timings: Vec<(String, f64)>,
}

/// Runs (or continues) the whole pipeline in `dir`. `say` receives one line per event.
pub fn run(dir: &Path, preset: &Preset, mut say: impl FnMut(&str)) -> Result<PipelineReport> {
    if let Some(n) = preset.select_members {
        ensure!(
            (1..=preset.ensemble).contains(&n),
            "keeping the best {n} members of an ensemble of {}: the count must be 1 to {}",
            preset.ensemble,
            preset.ensemble
        );
    }
    ensure!(
        !preset.subspace_weather_blind || preset.controller_subspace.is_some(),
        "a weather-blind subspace is a controller subspace: it needs --controller-subspace K"
    );
    let run = RunDir::open(dir, preset, &mut say)?;
    let mut stages = Stages::new(&run)?;
    models::train_models(&mut stages, preset, &mut say)?;
    let bundle = Arc::new(Bundle::load(&run.path("bundle"))?);
    say(&format!(
        "bundle {} ({} controller parameters)",
        bundle.hash(),
        preset.controller_dimension(&bundle)
    ));
    let subspace = search_subspace(&mut stages, &bundle, preset, &mut say)?;

    let mut members = Vec::new();
    for k in 0..preset.ensemble.max(1) {
        let (name, evo) = member_names(k);
        let evo = run.path(&evo);
        stages.run(&name, &mut say, &mut |say| {
            std::fs::create_dir_all(&evo)?;
            let seed = member_seed(preset.seed, k);
            let id = run_id(preset, &bundle, k);
            let best = evolve::evolve(
                &evo,
                &run.path("bundle"),
                bundle.clone(),
                preset,
                subspace.clone(),
                &id,
                seed,
                say,
            )?;
            model::write_json(&evo.join("best.json"), &best)
        })?;
        let best: BestController = model::read_json(&evo.join("best.json"))?;
        members.push((format!("{}/best.json", member_names(k).1), best));
    }
    // Each member in the validation town, to choose the ones the average keeps without
    // looking at the benchmark.
    let mut validations = Vec::new();
    if members.len() > 1 {
        for k in 0..members.len() {
            let evo = run.path(&member_names(k).1);
            stages.run(
                &format!("validate-member-{}", k + 1),
                &mut say,
                &mut |_say| {
                    validate_into(
                        &bundle,
                        &evo.join("best.json"),
                        preset,
                        &evo.join(VALIDATION_FILE),
                    )
                },
            )?;
            let v: Validation = model::read_json(&evo.join(VALIDATION_FILE))?;
            validations.push(v);
        }
    }
    let chosen = match members.len() {
        1 => vec![0],
        _ => crate::validation::keep_best(&validations, preset.select_members),
    };
    let kept: Vec<_> = chosen.iter().map(|&k| members[k].clone()).collect();
    let controller = if members.len() == 1 {
        run.path("evolution").join("best.json")
    } else {
        if chosen.len() < members.len() {
            say(&format!(
                "averaging the {} of {} members that drove the validation copies best: {}",
                chosen.len(),
                members.len(),
                chosen
                    .iter()
                    .map(|&k| format!(
                        "{} ({:.0} %)",
                        member_names(k).1,
                        100.0 * validations[k].score()
                    ))
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        let path = run.path("ensemble.json");
        let average = Ensemble::average(&kept)?;
        evolve::say_ensemble_drift(&kept, &average.parameters, &mut say);
        model::write_json(&path, &average)?;
        path
    };

    stages.run("evaluate", &mut say, &mut |_say| {
        evaluate_into(&bundle, &controller, preset, &run.path("report"), true)
    })?;
    if members.len() > 1 {
        stages.run("validate", &mut say, &mut |_say| {
            let out = run.path("report").join(VALIDATION_FILE);
            validate_into(&bundle, &controller, preset, &out)
        })?;
    }
    // Each member alone, after the average: whether averaging beat what it averaged.
    let mut scored = Vec::new();
    if members.len() > 1 {
        for (k, validation) in validations.into_iter().enumerate() {
            let evo = run.path(&member_names(k).1);
            stages.run(
                &format!("evaluate-member-{}", k + 1),
                &mut say,
                &mut |_say| {
                    let best = evo.join("best.json");
                    evaluate_into(&bundle, &best, preset, &evo.join("report"), false)
                },
            )?;
            scored.push(members::Member {
                name: member_names(k).1,
                eval: model::read_json(&evo.join("report").join("results.json"))?,
                validation,
                chosen: chosen.contains(&k),
            });
        }
    }
    let eval: evaluate::Evaluation = model::read_json(&run.path("report").join("results.json"))?;
    let (members_table, weathers_table) = if scored.is_empty() {
        (None, None)
    } else {
        let validation: Validation = model::read_json(&run.path("report").join(VALIDATION_FILE))?;
        let rates = members::members_table(&scored, &eval, &validation);
        let weathers = members::weathers_table(&scored, &eval);
        let path = run.path("report").join("members.md");
        std::fs::write(&path, format!("{rates}\n{weathers}"))
            .with_context(|| format!("writing {}", path.display()))?;
        (Some(rates), Some(weathers))
    };
    Ok(PipelineReport {
        bundle_hash: bundle.hash().to_string(),
        evolutions: Ensemble::average(&kept)?.members,
        paper_table: eval.paper_table(),
        members_table,
        weathers_table,
        timings: stages.timings(),
    })
}

/// With `controller_subspace` K, the stage that measures the K principal directions of C's
/// inputs C is searched in, and those directions, checked against the run; `None` without.
fn search_subspace(
    stages: &mut Stages,
    bundle: &Bundle,
    preset: &Preset,
    say: &mut dyn FnMut(&str),
) -> Result<Option<Subspace>> {
    let run = stages.dir();
    let Some(k) = preset.controller_subspace else {
        return Ok(None);
    };
    ensure!(
        preset.controller_inputs == ControllerInputs::ZAndH,
        "a controller subspace is measured on C's inputs [z, h]: it needs --controller-inputs zh"
    );
    stages.run("subspace", say, &mut |_say| {
        let data = match preset.subspace_weather_blind {
            true => Some(Dataset::open(&run.path("data"))?),
            false => None,
        };
        let found = crate::subspace::controller_subspace(
            bundle,
            &Dataset::open(&run.path("latents"))?,
            k,
            data.as_ref(),
        )?;
        model::write_json(&run.path(SUBSPACE_FILE), &found)
    })?;
    let found: ControllerSubspace = model::read_json(&run.path(SUBSPACE_FILE))?;
    found.subspace.validate()?;
    ensure!(
        found.directions == k
            && found.subspace.full_dimension() == preset.controller_dimension(bundle)
            && found.blind_to_weathers.is_empty() != preset.subspace_weather_blind,
        "{} holds {} directions for {} parameters{}, the run asks for {k} for {}{}: remove it and its subspace.done to measure it again",
        run.path(SUBSPACE_FILE).display(),
        found.directions,
        found.subspace.full_dimension(),
        blind(!found.blind_to_weathers.is_empty()),
        preset.controller_dimension(bundle),
        blind(preset.subspace_weather_blind)
    );
    say(&format!(
        "C searched in {} numbers: {k} principal directions of [z, h] per output, {:.1} % of the inputs' variance over {} Town01 frames{}",
        found.subspace.search_dimension(),
        100.0 * found.explained,
        found.frames,
        match found.blind_to_weathers.as_slice() {
            [] => String::new(),
            w => format!(", blind to the mean inputs' differences between weathers {w:?}"),
        }
    ));
    Ok(Some(found.subspace))
}

/// Evaluates the controller at `controller` on the preset's tasks in every condition and writes
/// the tables and bird's-eye pictures to `report` (and, with `gifs`, a GIF per condition).
fn evaluate_into(
    bundle: &Arc<Bundle>,
    controller: &Path,
    preset: &Preset,
    report: &Path,
    gifs: bool,
) -> Result<()> {
    let opts = EvaluationOptions {
        tasks: preset.eval_tasks.clone(),
        conditions: Condition::ALL.to_vec(),
        batch: 25,
        threads: preset.workers.max(1),
        governor_kmh: preset.speed_governor_kmh,
        ..EvaluationOptions::default()
    };
    let params = crate::controller::read_parameters(controller, bundle.hash())?;
    let eval = evaluate::evaluate(bundle, &params, &opts, say_progress)?;
    eval.write(report)?;
    if gifs {
        evaluate::write_gifs(bundle, &params, &eval, opts.drive_options(), report)?;
    }
    Ok(())
}

/// Drives the controller at `controller` in the validation copies of Town01 and writes what it
/// did to `out`.
fn validate_into(
    bundle: &Arc<Bundle>,
    controller: &Path,
    preset: &Preset,
    out: &Path,
) -> Result<()> {
    let opts = ValidationOptions {
        other_weather_copies: preset.validation_other_weather_copies,
        threads: preset.workers.max(1),
        governor_kmh: preset.speed_governor_kmh,
        ..ValidationOptions::default()
    };
    let params = crate::controller::read_parameters(controller, bundle.hash())?;
    model::write_json(out, &crate::validation::validate(bundle, &params, &opts)?)
}

fn say_progress(done: usize, all: usize) {
    eprintln!("  evaluated {done}/{all} episodes");
}
