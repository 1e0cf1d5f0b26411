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

mod members;
mod preset;

pub use crate::controller::BestController;
pub use preset::{ControllerInputs, Preset};

use crate::controller::{Ensemble, EnsembleMember, member_seed};
use crate::evaluate::{self, EvaluationOptions};
use crate::evaluator::spawn_local_workers;
use crate::subspace::ControllerSubspace;
use crate::validation::{Validation, ValidationOptions};
use anyhow::{Context, Result, ensure};
use coordinator::client::ConnectOptions;
use coordinator::cmaes::Drift;
use coordinator::subspace::Subspace;
use coordinator::{
    Coordinator, Direction, Options, RunConfig, Selection, ServiceConfig, StopCriteria,
};
use model::collect::{CollectOptions, collect, frames_for_hours};
use model::dataset::Dataset;
use model::train_memory::{MemoryTrainOptions, train_memory};
use model::train_vae::{VaeTrainOptions, train_vae};
use model::{Bundle, Memory, MemoryConfig, Vae, VaeConfig};
use serde::{Deserialize, Serialize};
use sim::benchmark::Condition;
use sim::{TownId, Weather};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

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

/// A stage's work; it reports through the `say` it is given.
type StageFn<'a> = dyn FnMut(&mut dyn FnMut(&str)) -> Result<()> + 'a;

/// The run directory and its stage markers.
struct RunDir(PathBuf);

impl RunDir {
    fn path(&self, name: &str) -> PathBuf {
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
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let run = RunDir(dir.to_path_buf());
    let preset_path = run.path("preset.json");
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
            dir.display(),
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
                    (1..=old.ensemble.max(preset.ensemble)).map(|k| format!("validate-member-{k}")),
                );
            }
            for stage in stale {
                let marker = run.path(&format!("{stage}.done"));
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
    let timings_path = run.path("timings.json");
    let mut timings: Vec<(String, f64)> = if timings_path.exists() {
        model::read_json(&timings_path)?
    } else {
        Vec::new()
    };
    let mut stage = |name: &str, say: &mut dyn FnMut(&str), f: &mut StageFn| -> Result<()> {
        if run.done(name) {
            say(&format!("[{name}] done already, skipped"));
            return Ok(());
        }
        say(&format!("[{name}] ..."));
        let t = Instant::now();
        f(say)?;
        let secs = t.elapsed().as_secs_f64();
        timings.retain(|(n, _)| n != name);
        timings.push((name.to_string(), secs));
        model::write_json(&timings_path, &timings)?;
        run.mark(name)?;
        say(&format!("[{name}] finished in {secs:.1} s"));
        Ok(())
    };

    let vae_config = VaeConfig {
        image_size: preset.image_size,
        latent: preset.latent,
        channels: preset.channels,
        exposure: preset.vae_exposure,
    };
    stage("collect", &mut say, &mut |_say| {
        let frames = frames_for_hours(preset.data_hours);
        let opts = CollectOptions {
            frames,
            image_size: preset.image_size,
            // At least ten shards, so that a validation split and shuffling across shards work.
            shard_rows: (frames / 10).clamp(50, 1000),
            camera_height_jitter: preset.camera_height_jitter,
            material_jitter: preset.material_jitter,
            yellow_markings: preset.yellow_markings,
            pavement_blend: preset.pavement_blend,
            town_variants: preset.town_variants,
            seed: preset.seed,
            ..CollectOptions::default()
        };
        fresh(&run.path("data"))?;
        collect(&run.path("data"), &opts)?;
        let heldout = CollectOptions {
            town: TownId::Town02,
            weathers: Weather::TEST.to_vec(),
            frames: 400,
            image_size: preset.image_size,
            shard_rows: 400,
            seed: preset.seed + 1,
            ..CollectOptions::default()
        };
        fresh(&run.path("heldout"))?;
        collect(&run.path("heldout"), &heldout).map(|_| ())
    })?;
    stage("train-vae", &mut say, &mut |_say| {
        let opts = VaeTrainOptions {
            epochs: preset.vae_epochs,
            batch: preset.vae_batch,
            seed: preset.seed,
            colour_jitter: preset.vae_colour_jitter,
            target: preset.vae_target,
            ..VaeTrainOptions::default()
        };
        let resume = run.path("vae").exists();
        train_vae(
            &Dataset::open(&run.path("data"))?,
            &run.path("vae"),
            &vae_config,
            &opts,
            resume,
        )
        .map(|_| ())
    })?;
    stage("encode", &mut say, &mut |_say| {
        fresh(&run.path("latents"))?;
        let vae = Vae::load(&run.path("vae"))?;
        model::encode::encode_dataset(
            &vae,
            &Dataset::open(&run.path("data"))?,
            &run.path("latents"),
            64,
        )
        .map(|_| ())
    })?;
    stage("train-memory", &mut say, &mut |_say| {
        let config = MemoryConfig {
            latent: preset.latent,
            action: 2,
            hidden: preset.hidden,
        };
        let opts = MemoryTrainOptions {
            epochs: preset.memory_epochs,
            seq: preset.memory_seq,
            seed: preset.seed,
            ..MemoryTrainOptions::default()
        };
        let resume = run.path("memory").exists();
        train_memory(
            &Dataset::open(&run.path("latents"))?,
            &run.path("memory"),
            &config,
            &opts,
            resume,
        )
        .map(|_| ())
    })?;
    stage("bundle", &mut say, &mut |_say| {
        fresh(&run.path("bundle"))?;
        let vae = Vae::load(&run.path("vae"))?;
        let hash = Bundle::write(
            &run.path("bundle"),
            &vae,
            &Memory::load(&run.path("memory"))?,
        )?;
        // Read it back as a worker will, checking every file against the hash just written.
        Bundle::load_expecting(&run.path("bundle"), &hash)?;
        let pics = run.path("report");
        std::fs::create_dir_all(&pics)?;
        let groups = [
            pick(&run.path("data"), &vae_config, 8)?,
            pick(&run.path("heldout"), &vae_config, 8)?,
        ];
        model::picture::reconstruction_grid(&vae, &groups, &pics.join("reconstructions.png"))?;
        Ok(())
    })?;
    let bundle = Arc::new(Bundle::load(&run.path("bundle"))?);
    say(&format!(
        "bundle {} ({} controller parameters)",
        bundle.hash(),
        preset.controller_dimension(&bundle)
    ));
    let subspace = match preset.controller_subspace {
        None => None,
        Some(k) => {
            ensure!(
                preset.controller_inputs == ControllerInputs::ZAndH,
                "a controller subspace is measured on C's inputs [z, h]: it needs --controller-inputs zh"
            );
            stage("subspace", &mut say, &mut |_say| {
                let data = match preset.subspace_weather_blind {
                    true => Some(Dataset::open(&run.path("data"))?),
                    false => None,
                };
                let found = crate::subspace::controller_subspace(
                    &bundle,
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
                    && found.subspace.full_dimension() == preset.controller_dimension(&bundle)
                    && found.blind_to_weathers.is_empty() != preset.subspace_weather_blind,
                "{} holds {} directions for {} parameters{}, the run asks for {k} for {}{}: remove it and its subspace.done to measure it again",
                run.path(SUBSPACE_FILE).display(),
                found.directions,
                found.subspace.full_dimension(),
                blind(!found.blind_to_weathers.is_empty()),
                preset.controller_dimension(&bundle),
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
            Some(found.subspace)
        }
    };

    let mut members = Vec::new();
    for k in 0..preset.ensemble.max(1) {
        let (name, evo) = member_names(k);
        let evo = run.path(&evo);
        stage(&name, &mut say, &mut |say| {
            std::fs::create_dir_all(&evo)?;
            let seed = member_seed(preset.seed, k);
            let id = run_id(preset, &bundle, k);
            let best = evolve(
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
            stage(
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
        say_ensemble_drift(&kept, &average.parameters, &mut say);
        model::write_json(&path, &average)?;
        path
    };

    stage("evaluate", &mut say, &mut |_say| {
        evaluate_into(&bundle, &controller, preset, &run.path("report"), true)
    })?;
    if members.len() > 1 {
        stage("validate", &mut say, &mut |_say| {
            let out = run.path("report").join(VALIDATION_FILE);
            validate_into(&bundle, &controller, preset, &out)
        })?;
    }
    // Each member alone, after the average: whether averaging beat what it averaged.
    let mut scored = Vec::new();
    if members.len() > 1 {
        for (k, validation) in validations.into_iter().enumerate() {
            let evo = run.path(&member_names(k).1);
            stage(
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
        timings: model::read_json(&timings_path)?,
    })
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
        ..ValidationOptions::default()
    };
    let params = crate::controller::read_parameters(controller, bundle.hash())?;
    model::write_json(out, &crate::validation::validate(bundle, &params, &opts)?)
}

/// Below this `moved / blind`, the selected part of the mean's move is shorter than its drift.
const DRIFT_WARNING_RATIO: f64 = std::f64::consts::SQRT_2;

/// The average's drift beside its members' (every evolution starts at the origin).
fn say_ensemble_drift(
    members: &[(String, BestController)],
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

fn say_progress(done: usize, all: usize) {
    eprintln!("  evaluated {done}/{all} episodes");
}

/// Empties a stage's output directory before it is written again from scratch.
fn fresh(dir: &Path) -> Result<()> {
    if dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    Ok(())
}

/// `n` frames spread over a data set, for the reconstruction picture.
fn pick(dir: &Path, config: &VaeConfig, n: usize) -> Result<Vec<Vec<u8>>> {
    let data = Dataset::open(dir)?;
    model::train_vae::check_frames(&data, config)?;
    let shard = data.read_shard(0)?;
    let frames = shard.u8("frames")?;
    let fb = config.frame_bytes();
    let rows = frames.len() / fb;
    ensure!(rows > 0, "{} holds no frames", dir.display());
    Ok((0..n)
        .map(|i| frames[(i * rows / n) * fb..(i * rows / n + 1) * fb].to_vec())
        .collect())
}

/// Evolves C: an in-process coordinator on 127.0.0.1 and `preset.workers` local driving
/// workers, over real gRPC, in `subspace` when there is one. Resumes from
/// `evo/checkpoint.json` when one is there.
#[allow(clippy::too_many_arguments)]
fn evolve(
    evo: &Path,
    bundle_dir: &Path,
    bundle: Arc<Bundle>,
    preset: &Preset,
    subspace: Option<Subspace>,
    run_id: &str,
    seed: u64,
    say: &mut dyn FnMut(&str),
) -> Result<BestController> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let dimension = subspace
        .as_ref()
        .map_or(preset.controller_dimension(&bundle), |s| {
            s.search_dimension()
        });
    let service = ServiceConfig {
        listen: "127.0.0.1:0".parse()?,
        bundle: Some(bundle_dir.to_path_buf()),
        checkpoint: Some(evo.join("checkpoint.json")),
        history: Some(evo.join("history.jsonl")),
        plot: Some(evo.join("fitness.png")),
        ..ServiceConfig::default()
    };
    let run = RunConfig {
        run_id: run_id.to_string(),
        objective: preset.driving().objective(),
        episodes_per_candidate: preset.episodes_per_candidate,
        episode_seed: seed,
        x0: vec![0.0; dimension],
        sigma0: preset.sigma0,
        cma: Options {
            population: Some(preset.population),
            selection: if preset.paper_selection {
                Selection::PAPER
            } else {
                Selection::Standard
            },
            direction: Direction::Maximize,
            separable: preset.separable,
            seed,
            stop: StopCriteria {
                max_generations: Some(preset.generations),
                ..StopCriteria::default()
            },
            ..Options::default()
        },
        subspace,
    };
    let bundle_sha = coordinator::service::bundle::hash_path(bundle_dir)?;
    let summary = rt.block_on(async {
        let checkpoint = evo.join("checkpoint.json");
        let coord = if checkpoint.exists() {
            Coordinator::resume(&checkpoint, service.clone()).await?
        } else {
            Coordinator::start(run, service.clone()).await?
        };
        let connect = ConnectOptions::new(coord.url());
        let workers = spawn_local_workers(&connect, &bundle_sha, &bundle, preset.workers.max(1));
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
    let (best_sample, fitness) = summary
        .best
        .context("the evolution evaluated no candidate")?;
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
            "  more of C's move is drift than selection: a larger --population (more samples \
                 per step) or --ensemble K (an average of K seeds) shrinks the drift",
        );
    }
    Ok(BestController {
        parameters: summary.mean,
        fitness,
        best_sample,
        generations: summary.generations,
        bundle_hash: bundle.hash().to_string(),
        drift: Some(drift),
    })
}
