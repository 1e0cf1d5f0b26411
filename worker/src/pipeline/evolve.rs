//! Evolving C in one process: an in-process coordinator and local driving workers over gRPC,
//! and what the evolutions' drift says of the result.

use crate::driving::worker::spawn_local_workers;
use crate::experiment::{Experiment, Parents};
use anyhow::Result;
use coordinator::client::ConnectOptions;
use coordinator::cmaes::Drift;
use coordinator::subspace::Subspace;
use coordinator::{
    BestFile, Coordinator, Direction, Options, RunConfig, Selection, ServiceConfig, StopCriteria,
};
use model::Bundle;
use std::path::Path;
use std::sync::Arc;

/// Below this `moved / blind`, the selected part of the mean's move is shorter than its drift.
const DRIFT_WARNING_RATIO: f64 = std::f64::consts::SQRT_2;

/// The average's drift beside its members' (every evolution starts at the origin).
pub(super) fn say_ensemble_drift(
    members: &[(String, BestFile)],
    average: &[f64],
    say: &mut impl FnMut(&str),
) {
    let Some(drifts) = members
        .iter()
        .map(|(_, m)| m.drift)
        .collect::<Option<Vec<_>>>()
    else {
        return;
    };
    let moved = average.iter().map(|a| a * a).sum::<f64>().sqrt();
    say(&format!(
        "average of {} evolutions: {}",
        members.len(),
        Drift::of_average(&drifts, moved)
    ));
}

/// Where and how one evolution runs.
pub(super) struct EvolutionRun<'a> {
    /// Its directory: checkpoint, history, plot.
    pub evo: &'a Path,
    pub bundle_dir: &'a Path,
    pub bundle: Arc<Bundle>,
    pub subspace: Option<Subspace>,
    pub run_id: String,
    pub seed: u64,
    /// Local driving workers.
    pub workers: usize,
}

/// The coordinator's run of `experiment`'s evolution with `seed`, searching `dimension`
/// numbers (in `subspace` when there is one).
pub(super) fn run_config(
    experiment: &Experiment,
    run_id: &str,
    seed: u64,
    dimension: usize,
    subspace: Option<Subspace>,
) -> RunConfig {
    let e = &experiment.evolution;
    RunConfig {
        run_id: run_id.to_string(),
        objective: e.fitness.objective(),
        episodes_per_candidate: e.episodes,
        episode_seed: seed,
        x0: vec![0.0; dimension],
        sigma0: e.sigma0,
        cma: Options {
            population: Some(e.population),
            selection: match e.cma.parents {
                Parents::Paper => Selection::PAPER,
                Parents::Standard => Selection::Standard,
            },
            direction: Direction::Maximize,
            separable: e.cma.separable,
            seed,
            // The experiment's budget is its generations: a flat or stagnant stretch (all
            // candidates crash alike early on) must not end it.
            stop: StopCriteria {
                max_generations: Some(e.generations),
                tol_up_sigma: 0.0,
                tol_stagnation: Some(0),
                tol_flat_fitness: 0,
                ..StopCriteria::default()
            },
            ..Options::default()
        },
        subspace,
    }
}

/// Evolves C: an in-process coordinator on 127.0.0.1 and local driving workers, over real
/// gRPC. Resumes from `evo/checkpoint.json` when one is there.
pub(super) fn evolve(
    experiment: &Experiment,
    r: EvolutionRun,
    say: &mut dyn FnMut(&str),
) -> Result<BestFile> {
    let EvolutionRun {
        evo,
        bundle_dir,
        bundle,
        subspace,
        run_id,
        seed,
        workers,
    } = r;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let dimension = subspace
        .as_ref()
        .map_or(experiment.controller_dimension(&bundle), |s| {
            s.search_dimension()
        });
    let service = ServiceConfig {
        listen: "127.0.0.1:0".parse()?,
        bundle: Some(bundle_dir.to_path_buf()),
        checkpoint: Some(evo.join("checkpoint.json")),
        history: Some(evo.join("history.jsonl")),
        plot: Some(evo.join("fitness.png")),
        // The operator's page on a free local port, for whoever wants to watch.
        http_listen: Some("127.0.0.1:0".parse()?),
        ..ServiceConfig::default()
    };
    let run = run_config(experiment, &run_id, seed, dimension, subspace);
    let bundle_sha = coordinator::service::bundle::hash_path(bundle_dir)?;
    let summary = rt.block_on(async {
        let checkpoint = evo.join("checkpoint.json");
        let coord = if checkpoint.exists() {
            Coordinator::resume(&checkpoint, service.clone()).await?
        } else {
            Coordinator::start(run, service.clone()).await?
        };
        if let Some(page) = coord.http_addr() {
            say(&format!("  the coordinator's page: http://{page}/"));
        }
        let connect = ConnectOptions::new(coord.url());
        let workers = spawn_local_workers(&connect, &bundle_sha, Some(&bundle), workers.max(1));
        // A resumed run's status has no figures for the generation it restored: say where it
        // resumed instead of printing them as NaN.
        let mut last = coord.status().generation;
        if last > 0 {
            say(&format!("  resumed after generation {last}"));
        }
        loop {
            tokio::select! {
                _ = coord.finished() => break,
                _ = tokio::time::sleep(std::time::Duration::from_secs(5)) => {
                    let s = coord.status();
                    if s.generation != last {
                        last = s.generation;
                        eprintln!("  generation {} best {:.1} mean {:.1} sigma {:.3} ({:.1} evaluations/s)",
                            s.generation, s.best_fitness, s.mean_fitness, s.sigma, s.evaluations_per_second);
                    }
                }
            }
        }
        let summary = coord.wait().await?;
        for w in workers {
            w.abort();
        }
        anyhow::Ok(summary)
    })?;
    let best = BestFile::of(&summary, &bundle_sha)?;
    let fitness = best.fitness;
    say(&format!(
        "evolution ended after {} generations ({}): best return {fitness:.1}",
        summary.generations,
        summary.termination.name()
    ));
    let drift = summary.state.drift();
    say(&format!("  {drift}"));
    if drift.ratio() < DRIFT_WARNING_RATIO {
        // A thousand weights scored on a few episodes per candidate: what the training runs
        // did not select steers at random in another town or weather.
        say(
            "  more of C's move is drift than selection: a larger evolution.population (more \
                 samples per step) or ensemble.members K (an average of K seeds) shrinks the drift",
        );
    }
    Ok(best)
}
