//! The main job, in one process: collect driving data, train V, encode, train M, freeze the
//! bundle, evolve C with an in-process coordinator and local driving workers, and evaluate on
//! the CoRL2017 benchmark (paper Algorithm 1, then its tables), as an [`Experiment`] says.
//!
//! Everything lands in one run directory:
//!
//! ```text
//! run/
//!   experiment.toml      the experiment as resolved, with its hash
//!   run.json             its name, hash, sources and the command line
//!   <stage>.done         each finished stage's key and what it read (run_dir.rs)
//!   timings.json         seconds per stage
//!   data/                expert driving frames (Town01, training weathers)
//!   heldout/             a few frames in the test town and weathers, for the reconstruction picture
//!   vae/ latents/ memory/  V, the encoded data set, M
//!   bundle/              frozen V + M, named by its hash
//!   subspace.json        with `evolution.controller.subspace` K: the directions C is searched in
//!   evolution/           checkpoint.json, history.jsonl, history.csv, fitness.png, best.json
//!   evolution-2/ ...     with `ensemble.members` K > 1: members 2..K, as evolution/
//!   evolution*/validation.json  with K > 1: each member in the validation town (Town01's copies)
//!   ensemble.json        with K > 1: the average of the members' controllers (with
//!                        `ensemble.select` N, of the N that drove the validation town best),
//!                        the one evaluated
//!   evolution*/report/   with K > 1: each member evaluated alone (results.json, results.md, birdseye_*.png)
//!   report/              results.json, results.md, reconstructions.png, birdseye_*.png, episode_*.gif,
//!                        and with K > 1 validation.json (the average in the validation town)
//!                        and members.md (each member, their mean, the average, with the
//!                        validation town's row; then each one's successes per weather)
//! ```
//!
//! A stage whose key is unchanged is skipped, so a rerun continues where the last one stopped
//! (training and evolution resume from their checkpoints) and a changed experiment reruns
//! only the stages that read what changed ([`run_dir`]).

mod evolve;
mod members;
mod models;
mod run_dir;
mod serve;

pub use run_dir::{EXPERIMENT_FILE, RUN_FILE, RunRecord};
pub use serve::serve_command;

use crate::controller::{Ensemble, EnsembleMember};
use crate::driving::agent::Agent;
use crate::evaluate::{self, EvaluationOptions};
use crate::experiment::{Commands, ControllerInputs, Experiment, Loaded};
use crate::subspace::ControllerSubspace;
use crate::validation::{Validation, ValidationOptions};
use anyhow::{Context, Result, ensure};
use coordinator::BestFile;
use coordinator::subspace::Subspace;
use model::Bundle;
use model::dataset::Dataset;
use run_dir::{Reads, RunDir, Stages};
use serde::{Deserialize, Serialize};
use sim::benchmark::Condition;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The run directory's file of C's search subspace (with `evolution.controller.subspace`).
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
fn run_id(loaded: &Loaded, bundle: &Bundle, k: usize) -> String {
    let controller = &loaded.experiment.evolution.controller;
    let inputs = match controller.inputs {
        ControllerInputs::ZAndH => "",
        ControllerInputs::Z => "-z",
    };
    let commands = match controller.commands {
        Commands::Ignored => "",
        Commands::Branches => "-cmd",
    };
    let subspace = controller
        .subspace
        .map_or(String::new(), |k| format!("-s{k}"));
    let base = format!(
        "{}-{}{inputs}{commands}{subspace}",
        loaded.name,
        &bundle.hash()[..12]
    );
    match k {
        0 => base,
        _ => format!("{base}-m{}", k + 1),
    }
}

/// How the pipeline runs, beside what it computes: nothing here changes a result.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Local workers during evolution, and threads of the evaluations.
    pub workers: usize,
    /// The command line, kept in the run directory.
    pub command: Vec<String>,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            workers: 2,
            command: Vec::new(),
        }
    }
}

/// What the pipeline produced.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PipelineReport {
    pub bundle_hash: String,
    /// The evolutions whose controller (or average of controllers) was evaluated.
    pub evolutions: Vec<EnsembleMember>,
    pub paper_table: String,
    /// With tasks beyond Straight: every task in every condition, beside CARLA's published
    /// numbers ([`evaluate::Evaluation::tasks_table`]).
    #[serde(default)]
    pub tasks_table: Option<String>,
    /// With an ensemble: Straight's success for each member alone, their mean and the average.
    #[serde(default)]
    pub members_table: Option<String>,
    /// With an ensemble: Straight's successes per condition and weather, each member's and
    /// the average's.
    #[serde(default)]
    pub weathers_table: Option<String>,
    pub timings: Vec<(String, f64)>,
    /// The stages this call ran, in order (the others were done already).
    #[serde(default)]
    pub ran: Vec<String>,
}

/// The stages before the evolution: the data, V and M (the bundle), and the subspace when the
/// experiment searches one.
fn model_stages(
    run: &RunDir,
    stages: &mut Stages,
    experiment: &Experiment,
    say: &mut dyn FnMut(&str),
) -> Result<(PathBuf, Arc<Bundle>, Option<Subspace>)> {
    models::train_models(stages, experiment, &mut *say)?;
    let bundle_dir = run.path("bundle");
    let bundle = Arc::new(Bundle::load(&bundle_dir)?);
    say(&format!(
        "bundle {} ({} controller parameters)",
        bundle.hash(),
        experiment.controller_dimension(&bundle)
    ));
    let subspace = search_subspace(stages, &bundle, experiment, say)?;
    Ok((bundle_dir, bundle, subspace))
}

/// Runs (or continues) the stages of `loaded` in `dir` up to the evolution (the bundle, and the
/// subspace when there is one), for evolutions served to workers elsewhere ([`serve_command`]).
pub fn prepare(
    dir: &Path,
    loaded: &Loaded,
    options: &RunOptions,
    mut say: impl FnMut(&str),
) -> Result<()> {
    loaded.experiment.check()?;
    let run = RunDir::open(dir, loaded, &options.command)?;
    let mut stages = Stages::new(&run)?;
    model_stages(&run, &mut stages, &loaded.experiment, &mut say).map(|_| ())
}

/// Runs (or continues) the whole pipeline of `loaded` in `dir`. `say` receives one line per
/// event.
pub fn run(
    dir: &Path,
    loaded: &Loaded,
    options: &RunOptions,
    mut say: impl FnMut(&str),
) -> Result<PipelineReport> {
    let experiment = &loaded.experiment;
    experiment.check()?;
    let workers = options.workers.max(1);
    let run = RunDir::open(dir, loaded, &options.command)?;
    let mut stages = Stages::new(&run)?;
    let (bundle_dir, bundle, subspace) = model_stages(&run, &mut stages, experiment, &mut say)?;
    let after_models: &[&str] = match subspace {
        Some(_) => &["bundle", "subspace"],
        None => &["bundle"],
    };

    let mut members = Vec::new();
    for k in 0..experiment.ensemble.members {
        let (name, evo_name) = member_names(k);
        let evo = run.path(&evo_name);
        let reads = Reads {
            part: experiment.evolve_part(k),
            after: after_models,
            outputs: &[&evo_name],
        };
        stages.run(&name, reads, &mut say, &mut |say| {
            std::fs::create_dir_all(&evo)?;
            let best = evolve::evolve(
                experiment,
                evolve::EvolutionRun {
                    evo: &evo,
                    bundle_dir: &bundle_dir,
                    bundle: bundle.clone(),
                    subspace: subspace.clone(),
                    run_id: run_id(loaded, &bundle, k),
                    seed: experiment.member_seed(k),
                    workers,
                },
                say,
            )?;
            best.write(&evo.join("best.json"))
        })?;
        let best = BestFile::read(&evo.join("best.json"))?;
        members.push((format!("{evo_name}/best.json"), best));
    }
    let evolved: Vec<String> = (0..members.len()).map(|k| member_names(k).0).collect();
    // Each member in the validation town, to choose the ones the average keeps without
    // looking at the benchmark.
    let mut validations = Vec::new();
    let mut validated = Vec::new();
    if members.len() > 1 {
        for (k, evolve) in evolved.iter().enumerate() {
            let evo_name = member_names(k).1;
            let evo = run.path(&evo_name);
            let name = format!("validate-member-{}", k + 1);
            let output = format!("{evo_name}/{VALIDATION_FILE}");
            let reads = Reads {
                part: experiment.validate_part(),
                after: &[evolve],
                outputs: &[&output],
            };
            stages.run(&name, reads, &mut say, &mut |_say| {
                validate_into(
                    &bundle,
                    &bundle_dir,
                    &evo.join("best.json"),
                    experiment,
                    workers,
                    &evo.join(VALIDATION_FILE),
                )
            })?;
            validated.push(name);
            let v: Validation = support::read_json(&evo.join(VALIDATION_FILE))?;
            validations.push(v);
        }
    }
    let chosen = match members.len() {
        1 => vec![0],
        _ => crate::validation::keep_best(&validations, experiment.ensemble.select),
    };
    let kept: Vec<_> = chosen.iter().map(|&k| members[k].clone()).collect();
    let average = Ensemble::average(&kept)?;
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
        evolve::say_ensemble_drift(&kept, &average.parameters, &mut say);
        support::write_json(&path, &average)?;
        path
    };
    // The agent as evaluated reads every member, their validations and the choice.
    let agent_after: Vec<&str> = evolved
        .iter()
        .chain(&validated)
        .map(String::as_str)
        .collect();
    let report_files = ["report/results.json", "report/results.md"];
    stages.run(
        "evaluate",
        Reads {
            part: experiment.evaluate_average_part(),
            after: &agent_after,
            outputs: &report_files,
        },
        &mut say,
        &mut |_say| {
            evaluate_into(
                &bundle,
                &bundle_dir,
                &controller,
                experiment,
                workers,
                &run.path("report"),
                true,
            )
        },
    )?;
    if members.len() > 1 {
        let output = format!("report/{VALIDATION_FILE}");
        stages.run(
            "validate",
            Reads {
                part: experiment.average_part(),
                after: &agent_after,
                outputs: &[&output],
            },
            &mut say,
            &mut |_say| {
                let out = run.path("report").join(VALIDATION_FILE);
                validate_into(&bundle, &bundle_dir, &controller, experiment, workers, &out)
            },
        )?;
    }
    // Each member alone, after the average: whether averaging beat what it averaged.
    let mut scored = Vec::new();
    if members.len() > 1 {
        for (k, validation) in validations.into_iter().enumerate() {
            let evo_name = member_names(k).1;
            let evo = run.path(&evo_name);
            let output = format!("{evo_name}/report");
            stages.run(
                &format!("evaluate-member-{}", k + 1),
                Reads {
                    part: experiment.evaluate_part(),
                    after: &[&evolved[k]],
                    outputs: &[&output],
                },
                &mut say,
                &mut |_say| {
                    let best = evo.join("best.json");
                    evaluate_into(
                        &bundle,
                        &bundle_dir,
                        &best,
                        experiment,
                        workers,
                        &evo.join("report"),
                        false,
                    )
                },
            )?;
            scored.push(members::Member {
                name: evo_name.clone(),
                eval: support::read_json(&evo.join("report").join("results.json"))?,
                validation,
                chosen: chosen.contains(&k),
            });
        }
    }
    let eval: evaluate::Evaluation = support::read_json(&run.path("report").join("results.json"))?;
    let (members_table, weathers_table) = if scored.is_empty() {
        (None, None)
    } else {
        let validation: Validation = support::read_json(&run.path("report").join(VALIDATION_FILE))?;
        let rates = members::members_table(&scored, &eval, &validation);
        let weathers = members::weathers_table(&scored, &eval);
        let path = run.path("report").join("members.md");
        std::fs::write(&path, format!("{rates}\n{weathers}"))
            .with_context(|| format!("writing {}", path.display()))?;
        (Some(rates), Some(weathers))
    };
    Ok(PipelineReport {
        bundle_hash: bundle.hash().to_string(),
        evolutions: average.members,
        paper_table: eval.paper_table(),
        tasks_table: eval.beyond_straight().then(|| eval.tasks_table()),
        members_table,
        weathers_table,
        timings: stages.timings(),
        ran: stages.ran(),
    })
}

/// With `evolution.controller.subspace` K, the stage that measures the K principal directions
/// of C's inputs C is searched in, and those directions, checked against the run; `None`
/// without.
fn search_subspace(
    stages: &mut Stages,
    bundle: &Bundle,
    experiment: &Experiment,
    say: &mut dyn FnMut(&str),
) -> Result<Option<Subspace>> {
    let run = stages.dir();
    let Some(k) = experiment.evolution.controller.subspace else {
        return Ok(None);
    };
    let reads = Reads {
        part: experiment.subspace_part(),
        after: &["bundle"],
        outputs: &[SUBSPACE_FILE],
    };
    stages.run("subspace", reads, say, &mut |_say| {
        let found =
            crate::subspace::controller_subspace(bundle, &Dataset::open(&run.path("latents"))?, k)?;
        support::write_json(&run.path(SUBSPACE_FILE), &found)
    })?;
    let found: ControllerSubspace = support::read_json(&run.path(SUBSPACE_FILE))?;
    found.subspace.validate()?;
    ensure!(
        found.directions == k
            && found.subspace.full_dimension() == experiment.controller_dimension(bundle),
        "{} holds {} directions for {} parameters, the run asks for {k} for {}",
        run.path(SUBSPACE_FILE).display(),
        found.directions,
        found.subspace.full_dimension(),
        experiment.controller_dimension(bundle),
    );
    say(&format!(
        "C searched in {} numbers: {k} principal directions of [z, h] per output, {:.1} % of the inputs' variance over {} Town01 frames",
        found.subspace.search_dimension(),
        100.0 * found.explained,
        found.frames,
    ));
    Ok(Some(found.subspace))
}

/// Evaluates the controller at `controller` as the experiment's agent on its tasks in every
/// condition and writes the tables and bird's-eye pictures to `report` (and, with `gifs`, a
/// GIF per condition).
fn evaluate_into(
    bundle: &Arc<Bundle>,
    bundle_dir: &Path,
    controller: &Path,
    experiment: &Experiment,
    threads: usize,
    report: &Path,
    gifs: bool,
) -> Result<()> {
    let opts = EvaluationOptions {
        tasks: experiment.evaluation.tasks.clone(),
        conditions: Condition::ALL.to_vec(),
        batch: 25,
        threads,
        governor_kmh: experiment.agent.governor_kmh,
        ..EvaluationOptions::default()
    };
    let agent = Agent::Controller {
        bundle: bundle.clone(),
        params: crate::controller::read_parameters(controller, bundle, bundle_dir)?,
    };
    let eval = evaluate::evaluate(&agent, &opts, say_progress)?;
    eval.write(report)?;
    if gifs {
        evaluate::write_gifs(&agent, &eval, opts.drive_options(), report)?;
    }
    Ok(())
}

/// Drives the controller at `controller` as the experiment's agent in the validation copies of
/// Town01 and writes what it did to `out`.
fn validate_into(
    bundle: &Arc<Bundle>,
    bundle_dir: &Path,
    controller: &Path,
    experiment: &Experiment,
    threads: usize,
    out: &Path,
) -> Result<()> {
    let opts = ValidationOptions {
        other_weather_copies: experiment.ensemble.validation_other_weather_copies,
        threads,
        governor_kmh: experiment.agent.governor_kmh,
        ..ValidationOptions::default()
    };
    let agent = Agent::Controller {
        bundle: bundle.clone(),
        params: crate::controller::read_parameters(controller, bundle, bundle_dir)?,
    };
    support::write_json(out, &crate::validation::validate(&agent, &opts)?)
}

fn say_progress(done: usize, all: usize) {
    eprintln!("  evaluated {done}/{all} episodes");
}
