//! `worker`: a stateless driving worker for a coordinator, and the benchmark evaluation of a
//! controller.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use coordinator::BestFile;
use coordinator::client::{ClientTls, ConnectOptions, WorkerOptions, fetch_bundle, run_worker};
use model::Bundle;
use sim::benchmark::{Condition, Task};
use std::path::PathBuf;
use std::sync::Arc;
use worker::controller::Ensemble;
use worker::driving::agent::Agent;
use worker::evaluate::{self, EvaluationOptions};
use worker::validation::ValidationOptions;

#[derive(Parser)]
#[command(
    name = "worker",
    about = "Driving worker: evaluates candidate controllers for a coordinator on the frozen V + M bundle, or evaluates one controller on the CoRL2017 benchmark.",
    after_help = "The token comes from the environment variable named by --token-env (COORDINATOR_TOKEN) or from --token-file, never from the command line."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Connect to a coordinator and evaluate its tasks until the run finishes.
    Run(RunArgs),
    /// Evaluate a controller on the CoRL2017 benchmark and write the paper's tables.
    Evaluate(EvaluateArgs),
    /// Drive a controller in restyled copies of Town01 that no training run drives in, in the
    /// training weathers: a validation town for choosing among evolutions without Town02.
    Validate(ValidateArgs),
    /// C's outputs at each weather's mean input [z, h] along the expert's driving in a data
    /// set (a town's frames and their latents): the steady steering, throttle and brake it
    /// answers each light with, before tanh and the sigmoids.
    MeanOutputs(MeanOutputsArgs),
    /// Follow benchmark episodes step by step: the car's place in its lane, C's steer beside
    /// the expert's, V's score on each frame and, with --twin, C's steer had the same moment
    /// been seen in another weather. Writes trace.csv, stretches.md and strip.png per episode.
    Trace(TraceArgs),
    /// Average several evolutions' controllers (best.json files of one bundle) into one: C is
    /// linear on the shared [z, h], so this averages the members' decisions.
    Average(AverageArgs),
    /// Approaches side by side: several `worker evaluate` reports (each names its approach) as
    /// one table per task, a row per approach, with Wilson intervals (comparison.md and
    /// comparison.json).
    Compare(CompareArgs),
}

#[derive(Args)]
struct RunArgs {
    /// Coordinator URL (https:// with TLS).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    connect: String,
    #[arg(long, default_value = "COORDINATOR_TOKEN")]
    token_env: String,
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// CA certificate (PEM) that signed the coordinator's TLS certificate.
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    /// Name to verify the coordinator's certificate against (default: the URL's host).
    #[arg(long, requires = "tls_ca")]
    tls_domain: Option<String>,
    /// The frozen bundle on local disk; without it the worker fetches the coordinator's.
    #[arg(long)]
    bundle: Option<PathBuf>,
    /// Where fetched bundles are kept, each in a folder named by its SHA-256 (workers may share
    /// one: a bundle is fetched once and put in place whole).
    #[arg(long, default_value = "worker-bundle")]
    bundle_cache: PathBuf,
    /// Tasks evaluated at once (each drives its episodes in lockstep on one thread).
    #[arg(long, default_value_t = 1)]
    concurrency: u32,
    /// Threads for the V encoder's batches (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Defaults to the host name and process id.
    #[arg(long)]
    worker_id: Option<String>,
}

#[derive(Args)]
struct EvaluateArgs {
    #[command(flatten)]
    agent: AgentFiles,
    /// Tasks to evaluate (default: straight).
    #[arg(long, value_delimiter = ',', default_value = "straight")]
    tasks: Vec<Task>,
    /// Conditions (default: all four).
    #[arg(long, value_delimiter = ',')]
    conditions: Vec<Condition>,
    /// Episode-driving threads here (without --serve).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Episodes driven together in lockstep; with --serve, the episodes of one task.
    #[arg(long, default_value_t = 25, value_parser = clap::value_parser!(u32).range(1..))]
    batch: u32,
    /// Serve the episodes to driving workers on this address (e.g. 0.0.0.0:50052) instead
    /// of driving them all here: `worker run --connect http://HOST:PORT` joins, fetching
    /// the bundle (a controller's; the modular pipeline needs none); the report is the same
    /// as a local evaluation's.
    #[arg(long)]
    serve: Option<std::net::SocketAddr>,
    /// With --serve: driving workers in this process, beside those that connect.
    #[arg(long, default_value_t = 0)]
    local_workers: usize,
    /// With --serve: the progress page (episodes done per task and condition, success so far,
    /// the workers) at http://ADDR/, its JSON at /api/status. Port 0 picks one; the log
    /// names it.
    #[arg(long, default_value = "127.0.0.1:0")]
    http_listen: std::net::SocketAddr,
    /// With --serve: the variable holding the token workers must present.
    #[arg(long, default_value = "COORDINATOR_TOKEN")]
    token_env: String,
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// With --serve: serve https with this certificate (PEM); workers pass --tls-ca.
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// A stress test instead of the benchmark: each episode mounts the camera at 1.4 m
    /// times a factor in [1 - J, 1 + J] (here only, not with --serve).
    #[arg(long, value_name = "J", default_value_t = 0.0)]
    camera_height_jitter: f32,
    /// A stress test instead of the benchmark: each episode draws every surface with its
    /// colour scaled by its own gains in [1 - J, 1 + J] (here only, not with --serve).
    #[arg(long, value_name = "J", default_value_t = 0.0)]
    material_jitter: f32,
    /// Drive C with a speed governor: its throttle cut at L km/h and above, its braking
    /// let through (a controller evolved with `governor=L` in its objective is scored so;
    /// with --serve, the workers drive it so).
    #[arg(long, value_name = "L", value_parser = worker::cli::kmh)]
    speed_governor: Option<f32>,
    #[arg(long, default_value = "report")]
    out: PathBuf,
}

#[derive(Args)]
struct ValidateArgs {
    #[command(flatten)]
    agent: AgentFiles,
    /// Task whose poses are driven (default: straight).
    #[arg(long, default_value = "straight")]
    task: Task,
    /// Copies of Town01 driven, 25 episodes each.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=64))]
    copies: u32,
    /// Further copies, each in one of the weathers that neither training nor the
    /// benchmark uses, 25 episodes each; the score then weighs both kinds alike.
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=64))]
    other_weather_copies: u32,
    /// Episode-driving threads.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Drive C with a speed governor at L km/h (as `evaluate --speed-governor`).
    #[arg(long, value_name = "L", value_parser = worker::cli::kmh)]
    speed_governor: Option<f32>,
    /// Where the validation's JSON goes.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Args)]
struct MeanOutputsArgs {
    #[command(flatten)]
    files: ControllerFiles,
    /// The frames' latents (`model encode --out`).
    #[arg(long)]
    latents: PathBuf,
    /// The frames data set the latents were encoded from (`model collect --out`).
    #[arg(long)]
    data: PathBuf,
}

#[derive(Args)]
struct TraceArgs {
    #[command(flatten)]
    files: ControllerFiles,
    #[arg(long, default_value = "straight")]
    task: Task,
    #[arg(long)]
    condition: Condition,
    /// One of the condition's weathers (id or name); default: each of them.
    #[arg(long)]
    weather: Option<sim::Weather>,
    /// Poses to follow (default: all of the task's).
    #[arg(long, value_delimiter = ',')]
    poses: Vec<usize>,
    /// Also see each moment in this weather (id or name), without driving on it.
    #[arg(long)]
    twin: Option<sim::Weather>,
    /// The target V was trained to draw (`segmentation`, `road` or `surface`): scores its
    /// drawing of each frame against the simulator's and adds it to the pictures.
    #[arg(long)]
    vae_target: Option<model::train_vae::VaeTarget>,
    /// Keep the pictures of every N-th step for strip.png (0: no pictures).
    #[arg(long, default_value_t = 10)]
    every: usize,
    /// Steps per row of stretches.md.
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u32).range(1..))]
    stretch: u32,
    /// Episodes followed at once.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Drive C with a speed governor at L km/h (as `evaluate --speed-governor`).
    #[arg(long, value_name = "L", value_parser = worker::cli::kmh)]
    speed_governor: Option<f32>,
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct AverageArgs {
    /// Where the ensemble's file goes; `worker evaluate --controller` reads it.
    #[arg(long)]
    out: PathBuf,
    /// Average only the N members that drove the validation copies best, as the pipeline's
    /// --select-members does: each member's `worker validate --out` file must lie beside its
    /// best.json, as validation.json.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
    keep_best: Option<u32>,
    /// The members' best.json files.
    #[arg(required = true, num_args = 1..)]
    members: Vec<PathBuf>,
}

#[derive(Args)]
struct CompareArgs {
    /// Where comparison.md and comparison.json go.
    #[arg(long)]
    out: PathBuf,
    /// The reports: `worker evaluate --out` folders, or their results.json files.
    #[arg(required = true, num_args = 1..)]
    reports: Vec<PathBuf>,
}

fn main() {
    support::malloc::keep_large_blocks();
    support::cli::init_logging("info");
    support::cli::exit_on_error(run(Cli::parse()));
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Run(a) => run_tasks(a),
        Command::Evaluate(a) => evaluate(a),
        Command::Validate(a) => validate(a),
        Command::MeanOutputs(a) => mean_outputs(a),
        Command::Trace(a) => trace(a),
        Command::Average(a) => average(a),
        Command::Compare(a) => compare(a),
    }
}

/// `worker run`; not `run`, which is the dispatch above.
fn run_tasks(a: RunArgs) -> Result<()> {
    // Taken apart up front: the async block below moves the fields it needs.
    let RunArgs {
        connect,
        token_env,
        token_file,
        tls_ca,
        tls_domain,
        bundle,
        bundle_cache,
        concurrency,
        threads,
        worker_id,
    } = a;
    if let Some(t) = threads {
        rayon_threads(t)?;
    }
    let mut options = ConnectOptions::new(connect);
    options.token = coordinator::service::auth::load_token(&token_env, token_file.as_deref())?;
    options.tls = tls_ca.map(|ca_pem| ClientTls {
        ca_pem,
        domain: tls_domain,
    });
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let dir = match bundle {
            Some(dir) => Some(dir),
            None => {
                let fetched = fetch_bundle(&options, &bundle_cache)
                    .await
                    .context("fetching the coordinator's bundle")?;
                match &fetched {
                    Some(f) => tracing::info!(sha = %f.sha256, dir = %f.dir.display(), "fetched bundle"),
                    None => tracing::info!("the coordinator serves no bundle: this worker drives the modular pipeline only"),
                }
                fetched.map(|f| f.dir)
            }
        };
        let id = worker_id.unwrap_or_else(|| format!("{}-{}", hostname(), std::process::id()));
        let mut w = WorkerOptions::new(options, id.clone());
        w.concurrency = concurrency;
        w.max_attempts = None;
        let evaluator = match dir {
            Some(dir) => {
                let loaded = Arc::new(Bundle::load(&dir)?);
                w.bundle_sha256 = coordinator::service::bundle::hash_path(&dir)?;
                tracing::info!(worker = %id, bundle = %loaded.hash(), "driving worker starting");
                worker::DrivingEvaluator::new(loaded)
            }
            None => worker::DrivingEvaluator::without_bundle(),
        };
        let evaluator = Arc::new(evaluator);
        tokio::select! {
            report = run_worker(w, evaluator) => {
                let r = report?;
                tracing::info!(tasks = r.tasks_done, reason = %r.finish_reason, "run finished");
            }
            signal = coordinator::signal::shutdown() => {
                // In-flight tasks are abandoned: the coordinator re-issues them when the
                // stream closes, so nothing is lost.
                tracing::info!(%signal, "stopping; in-flight tasks go back to the coordinator");
            }
        }
        anyhow::Ok(())
    })
}

fn evaluate(a: EvaluateArgs) -> Result<()> {
    let (agent, approach) = a.agent.load()?;
    let conditions = if a.conditions.is_empty() {
        Condition::ALL.to_vec()
    } else {
        a.conditions
    };
    let opts = EvaluationOptions {
        tasks: a.tasks,
        conditions,
        batch: a.batch as usize,
        threads: a.threads,
        camera_height_jitter: a.camera_height_jitter,
        material_jitter: a.material_jitter,
        governor_kmh: a.speed_governor,
    };
    anyhow::ensure!(
        a.serve.is_none() || !opts.stressed(),
        "--camera-height-jitter and --material-jitter are evaluated here only, not with --serve"
    );
    let progress = |d, n| eprintln!("evaluated {d}/{n} episodes");
    let mut eval = match a.serve {
        None => evaluate::evaluate(&agent, &opts, progress)?,
        Some(listen) => {
            let service = coordinator::ServiceConfig {
                listen,
                token: coordinator::service::auth::load_token(
                    &a.token_env,
                    a.token_file.as_deref(),
                )?,
                bundle: a.agent.bundle.clone(),
                http_listen: Some(a.http_listen),
                tls: a.tls_cert.zip(a.tls_key).map(|(cert_pem, key_pem)| {
                    coordinator::service::ServerTls { cert_pem, key_pem }
                }),
                ..coordinator::ServiceConfig::default()
            };
            let rt = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()?;
            rt.block_on(evaluate::distributed::evaluate_over_workers(
                &agent,
                &opts,
                service,
                a.local_workers,
                progress,
            ))?
        }
    };
    eval.approach = approach;
    eval.write(&a.out)?;
    evaluate::write_gifs(&agent, &eval, opts.drive_options(), &a.out)?;
    if opts.stressed() {
        println!(
            "A stress test, not the benchmark: camera height jitter {}, material jitter {}.\n",
            a.camera_height_jitter, a.material_jitter
        );
    }
    println!("{}", eval.markdown());
    println!("wrote {}", a.out.display());
    Ok(())
}

fn validate(a: ValidateArgs) -> Result<()> {
    let (agent, _) = a.agent.load()?;
    let opts = ValidationOptions {
        task: a.task,
        copies: a.copies,
        other_weather_copies: a.other_weather_copies,
        threads: a.threads,
        governor_kmh: a.speed_governor,
        ..ValidationOptions::default()
    };
    let v = worker::validation::validate(&agent, &opts)?;
    println!("{}", v.markdown());
    if let Some(out) = a.out {
        support::write_json(&out, &v)?;
        println!("wrote {}", out.display());
    }
    Ok(())
}

fn mean_outputs(a: MeanOutputsArgs) -> Result<()> {
    let (bundle, params) = a.files.load()?;
    let m = &bundle.manifest.memory;
    let c = model::Controller::from_flat(&params, m.latent, m.hidden)?;
    let outputs = worker::subspace::mean_outputs_by_weather(
        &bundle,
        &c,
        &model::dataset::Dataset::open(&a.latents)?,
        &model::dataset::Dataset::open(&a.data)?,
    )?;
    println!(
        "| weather | frames | steer o_0 (tanh) | the expert's mean steer | throttle o_1 | brake o_2 |"
    );
    println!("|---|---|---|---|---|---|");
    for (w, (mean, o)) in outputs {
        let name = sim::Weather::from_id(w).map_or("?", |w| w.name());
        println!(
            "| {name} ({w}) | {} | {:.3} ({:.3}) | {:.3} | {:.3} | {:.3} |",
            mean.frames,
            o[0],
            o[0].tanh(),
            mean.expert[0],
            o[1],
            o[2]
        );
    }
    Ok(())
}

fn trace(a: TraceArgs) -> Result<()> {
    let (bundle, params) = a.files.load()?;
    let vae = match a.vae_target {
        Some(_) => Some(
            model::Vae::load(&bundle.dir)
                .with_context(|| format!("loading V from {} to draw with", bundle.dir.display()))?,
        ),
        None => None,
    };
    let opts = worker::lab::trace::TraceOptions {
        twin: a.twin,
        drawing: vae.as_ref().zip(a.vae_target),
        picture_every: a.every,
        governor_kmh: a.speed_governor,
    };
    let episodes = worker::lab::trace::select_episodes(a.task, a.condition, a.weather, &a.poses)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads.max(1))
        .build()
        .context("starting the tracing threads")?;
    let traces: Vec<worker::lab::trace::Trace> = pool.install(|| {
        use rayon::prelude::*;
        episodes
            .par_iter()
            .map(|e| worker::lab::trace::trace(&bundle, &params, e, &opts))
            .collect::<Result<_>>()
    })?;
    let out = &a.out;
    for t in &traces {
        t.write(&out.join(t.dir_name()), a.stretch as usize)?;
    }
    let table = worker::lab::trace::summary_table(&traces);
    std::fs::create_dir_all(out)
        .and_then(|_| std::fs::write(out.join("summary.md"), &table))
        .with_context(|| format!("writing {}", out.join("summary.md").display()))?;
    print!("{table}");
    if let [only] = traces.as_slice() {
        print!("\n{}", only.table(a.stretch as usize));
    }
    println!(
        "wrote {} episodes' traces under {}",
        traces.len(),
        out.display()
    );
    Ok(())
}

fn compare(a: CompareArgs) -> Result<()> {
    let evals = a
        .reports
        .iter()
        .map(|p| {
            let file = match p.is_dir() {
                true => p.join("results.json"),
                false => p.clone(),
            };
            support::read_json::<evaluate::Evaluation>(&file)
        })
        .collect::<Result<Vec<_>>>()?;
    let rows = evaluate::compare::rows(&evals)?;
    evaluate::compare::write(&rows, &a.out)?;
    print!("{}", evaluate::compare::markdown(&rows));
    println!("\nwrote {}", a.out.display());
    Ok(())
}

fn average(a: AverageArgs) -> Result<()> {
    let mut members = a
        .members
        .iter()
        .map(|p| {
            let best = BestFile::read(p)?;
            Ok((p.display().to_string(), best))
        })
        .collect::<Result<Vec<_>>>()?;
    if let Some(n) = a.keep_best {
        anyhow::ensure!(
            n as usize <= members.len(),
            "--keep-best {n} of {} members: there are not that many",
            members.len()
        );
        let validations = members
            .iter()
            .map(|(p, _)| {
                let v = std::path::Path::new(p).with_file_name("validation.json");
                support::read_json::<worker::validation::Validation>(&v).with_context(|| {
                    format!("--keep-best reads {}: write it with `worker validate --controller {p} --out {}`", v.display(), v.display())
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let kept = worker::validation::keep_best(&validations, Some(n as usize));
        for &k in &kept {
            println!(
                "keeping {}: {:.0} % in the validation copies",
                members[k].0,
                100.0 * validations[k].score()
            );
        }
        members = kept.into_iter().map(|k| members[k].clone()).collect();
    }
    let ensemble = Ensemble::average(&members)?;
    support::write_json(&a.out, &ensemble)?;
    println!(
        "wrote {}: the average of {} controllers",
        a.out.display(),
        members.len()
    );
    Ok(())
}

/// A frozen bundle and a controller of it: what every command that drives one controller reads.
#[derive(Args)]
struct ControllerFiles {
    /// The frozen V + M bundle's directory.
    #[arg(long)]
    bundle: PathBuf,
    /// best.json from an evolution, or an ensemble's average (`worker average`).
    #[arg(long)]
    controller: PathBuf,
}

impl ControllerFiles {
    /// The bundle and the controller's parameters, refused when the file names another bundle.
    fn load(&self) -> Result<(Arc<Bundle>, Vec<f32>)> {
        let (bundle, params, _) = self.load_named()?;
        Ok((bundle, params))
    }

    /// [`ControllerFiles::load`], with the approach the controller file names.
    fn load_named(&self) -> Result<(Arc<Bundle>, Vec<f32>, String)> {
        let bundle = Arc::new(Bundle::load(&self.bundle)?);
        let (params, approach) =
            worker::controller::read_controller(&self.controller, &bundle, &self.bundle)?;
        Ok((bundle, params, approach))
    }
}

/// Who drives `evaluate` and `validate`: a controller of a frozen bundle, or the modular
/// pipeline, on the simulator's segmentation or on what a bundle's V draws.
#[derive(Args)]
struct AgentFiles {
    /// The frozen V + M bundle's directory.
    #[arg(long, required_unless_present = "modular")]
    bundle: Option<PathBuf>,
    /// best.json from an evolution, an ensemble's average (`worker average`), or a fitted
    /// controller (`model imitate`).
    #[arg(long, required_unless_present = "modular", requires = "bundle")]
    controller: Option<PathBuf>,
    /// Drive the modular pipeline (MP, the CARLA paper's first baseline) instead of a
    /// controller: on the simulator's own segmentation (its perfect-perception row), or with
    /// --bundle and --v-draws on what that bundle's V draws from the frame (MP).
    #[arg(long, conflicts_with = "controller")]
    modular: bool,
    /// With --modular --bundle: the segmentation V was trained to draw (`road` or
    /// `segmentation`, as `model train-vae --target`).
    #[arg(long, requires = "modular")]
    v_draws: Option<model::train_vae::VaeTarget>,
}

impl AgentFiles {
    /// The agent, and the approach it is reported as.
    fn load(&self) -> Result<(Agent, String)> {
        let settings = modular::PilotSettings::default();
        let agent = match (&self.bundle, &self.controller, self.v_draws) {
            (Some(bundle), Some(controller), _) => {
                let files = ControllerFiles {
                    bundle: bundle.clone(),
                    controller: controller.clone(),
                };
                let (bundle, params, approach) = files.load_named()?;
                return Ok((Agent::Controller { bundle, params }, approach));
            }
            (Some(bundle), None, Some(target)) => {
                let vae = model::Vae::load(bundle)
                    .with_context(|| format!("loading V from {} to see by", bundle.display()))?;
                Agent::ModularOnV {
                    vae: Arc::new(vae),
                    target,
                    settings,
                }
            }
            (Some(_), None, None) => anyhow::bail!(
                "--modular --bundle drives on what the bundle's V draws: say which segmentation it was trained to draw with --v-draws (road or segmentation)"
            ),
            (None, _, Some(_)) => {
                anyhow::bail!(
                    "--v-draws names what a bundle's V draws: pass the bundle with --bundle"
                )
            }
            (None, _, None) => Agent::Modular(settings),
        };
        let approach = agent.approach().expect("the modular pipeline names itself");
        Ok((agent, approach.to_string()))
    }
}

/// Sizes rayon's global pool, which the model's encoder runs its batches on.
fn rayon_threads(n: usize) -> Result<()> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(n.max(1))
        .build_global()
        .context("sizing the encoder's thread pool")
}

fn hostname() -> String {
    std::fs::read_to_string("/etc/hostname")
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| "worker".into())
}
