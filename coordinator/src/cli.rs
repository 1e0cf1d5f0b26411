//! Command-line interface of the `coordinator` binary (clap). Secrets never come from flags:
//! the token is read from an environment variable or a file.

use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use coordinator::client::{
    self, BuiltinEvaluator, ClientTls, ConnectOptions, WorkerOptions, run_worker,
};
use coordinator::cmaes::check_size;
use coordinator::service::auth::load_token;
use coordinator::service::checkpoint::Checkpoint;
use coordinator::service::{ServerTls, ServiceConfig};
use coordinator::subspace::Subspace;
use coordinator::{Coordinator, Direction, Options, RestartStrategy, RunConfig, Selection};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// CMA-ES evolution service: a coordinator holds the search distribution and streams candidate
/// vectors to workers over gRPC; workers return each candidate's fitness (mean episode return).
///
/// Smoke test on one machine:  coordinator serve --objective rosenbrock --dimension 10
/// --target 1e-8 --local-workers 2
#[derive(Parser, Debug)]
#[command(version, about, long_about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Log format on stderr (level from RUST_LOG, default info).
    #[arg(long, value_enum, default_value_t = LogFormat::Plain, global = true)]
    pub log_format: LogFormat,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum LogFormat {
    Plain,
    Json,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Serve a run until a termination criterion fires (or SIGTERM/Ctrl-C: checkpoint, then stop).
    Serve(Box<ServeArgs>),
    /// Evaluate a built-in objective (sphere, ellipsoid, rosenbrock, rastrigin) for a coordinator.
    Worker(WorkerArgs),
    /// Print a running coordinator's status.
    Status(StatusArgs),
    /// Drive CMA-ES from another process, one JSON object per line: read {"x0": [...],
    /// "sigma0": S, "options": {...}} (options over the defaults, as in a run config's "cma"),
    /// then write {"ask": [[...], ...]} and read {"tell": [...]} (or {"stop": true}) until a
    /// criterion fires, and end with {"stopped": NAME, "evaluations": N, "best": F}. The
    /// benchmark harnesses (coordinator/bench/bbob.py) use it.
    AskTell,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum SelectionArg {
    /// mu = lambda/2, log weights, negative weights for the rest (Hansen's/pycma's default).
    Standard,
    /// The paper: best 20% as parents, equal weights.
    Paper,
    /// Best 20% with log weights.
    PaperLog,
}

#[derive(Args, Debug)]
pub struct ServeArgs {
    /// The run as one JSON file (a `RunConfig`: run id, objective, start point, step size,
    /// CMA-ES options, episodes, subspace), as `pipeline --serve-command` writes it, instead of
    /// the run flags below.
    #[arg(long, conflicts_with_all = [
        "objective", "dimension", "x0_file", "subspace", "population", "separable", "maximize",
        "target", "max_generations", "max_evaluations", "restarts", "no_active", "bipop",
        "restart_box",
    ])]
    pub run_config: Option<PathBuf>,
    /// What workers compute; built-in workers know sphere, ellipsoid, rosenbrock, rastrigin.
    #[arg(long, required_unless_present_any = ["resume", "run_config"])]
    pub objective: Option<String>,
    /// Length of the parameter vector (ignored with --x0-file or --subspace).
    #[arg(long, required_unless_present_any = ["x0_file", "resume", "subspace", "run_config"])]
    pub dimension: Option<usize>,
    /// Start point: every coordinate set to this value.
    #[arg(long, default_value_t = 0.0)]
    pub x0: f64,
    /// Start point from a JSON array of numbers (in the subspace's coordinates with
    /// --subspace).
    #[arg(long)]
    pub x0_file: Option<PathBuf>,
    /// Search only a subspace: a JSON file with "columns", orthonormal vectors of the workers'
    /// dimension (the pipeline's subspace.json). CMA-ES evolves one number per column and
    /// workers receive the combination.
    #[arg(long)]
    pub subspace: Option<PathBuf>,
    #[arg(long, default_value_t = 0.5)]
    pub sigma0: f64,
    /// lambda (default 4 + 3 ln n).
    #[arg(long)]
    pub population: Option<usize>,
    #[arg(long, value_enum, default_value_t = SelectionArg::Standard)]
    pub selection: SelectionArg,
    /// Turn off negative weights (active CMA).
    #[arg(long)]
    pub no_active: bool,
    /// Diagonal covariance (sep-CMA-ES), for large dimensions.
    #[arg(long)]
    pub separable: bool,
    /// Larger fitness is better (e.g. a return); default: smaller is better.
    #[arg(long)]
    pub maximize: bool,
    /// Seed of the candidates' sampling.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Episodes per candidate; all candidates of a generation share their seeds.
    #[arg(long, default_value_t = 1)]
    pub episodes: usize,
    /// Seed of the episode seeds.
    #[arg(long, default_value_t = 1)]
    pub episode_seed: u64,
    #[arg(long)]
    pub target: Option<f64>,
    #[arg(long)]
    pub max_generations: Option<u64>,
    #[arg(long)]
    pub max_evaluations: Option<u64>,
    #[arg(long, default_value_t = 1e-11)]
    pub tol_fun: f64,
    #[arg(long, default_value_t = 1e-11)]
    pub tol_x: f64,
    /// IPOP restarts (population doubled each time).
    #[arg(long, default_value_t = 0)]
    pub restarts: u32,
    /// BIPOP instead of IPOP: small runs with random populations and step sizes between the
    /// large ones (for functions with weak global structure); give it more --restarts.
    #[arg(long, requires = "restarts")]
    pub bipop: bool,
    /// Restart from a point drawn uniformly in [LOW, HIGH]^n instead of from x0.
    #[arg(long, num_args = 2, value_names = ["LOW", "HIGH"], allow_negative_numbers = true, requires = "restarts")]
    pub restart_box: Option<Vec<f64>>,
    #[arg(long, default_value = "run")]
    pub run_id: String,

    /// Address to listen on; 127.0.0.1 keeps the service local. Port 0 picks a free port.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// Environment variable holding the shared token (checked on every call when set).
    #[arg(long, default_value = "COORDINATOR_TOKEN")]
    pub token_env: String,
    /// File holding the shared token (takes precedence over the environment variable).
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// TLS certificate chain (PEM); with --tls-key, serves https.
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Model bundle (a file or a flat folder) served to workers and named by its SHA-256.
    #[arg(long)]
    pub bundle: Option<PathBuf>,
    /// Checkpoint file, written atomically after each generation.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    pub checkpoint_every: u64,
    /// Continue the run saved in --checkpoint (its run settings win over the flags above).
    #[arg(long, requires = "checkpoint")]
    pub resume: bool,
    /// Per-generation history, JSON lines; the same records go to the same path with extension
    /// .csv.
    #[arg(long)]
    pub history: Option<PathBuf>,
    /// PNG chart of the best, median and mean fitness per generation (axes, ticks, legend).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// When the run finishes (not on SIGTERM), write the final CMA-ES mean and the best sample
    /// here as JSON (`coordinator::BestFile`: parameters, fitness, best_sample, generations,
    /// the bundle's SHA-256 and the drift), the file that `worker evaluate --controller` reads.
    #[arg(long)]
    pub best: Option<PathBuf>,
    /// Serve the operator's page at http://ADDR/, its JSON at /api/status and Prometheus
    /// metrics at /metrics. Port 0 picks a free port; the log names the address. The page and
    /// its JSON need the token when one is set.
    #[arg(long, alias = "metrics-listen", default_value = "127.0.0.1:0")]
    pub http_listen: SocketAddr,
    /// Serve no page and no metrics.
    #[arg(long, conflicts_with = "http_listen")]
    pub no_http: bool,
    /// Seconds a task stays leased before it is issued again.
    #[arg(long, default_value_t = 120.0)]
    pub lease_seconds: f64,
    #[arg(long, default_value_t = 1024)]
    pub max_workers: usize,
    #[arg(long, default_value_t = 16)]
    pub max_message_mb: usize,
    /// Verify untrusted workers: this fraction of candidates (0 to 1), and every new best, is
    /// evaluated again by a second worker and must match bit for bit; a worker whose result
    /// two others contradict is dropped. All workers must run on one CPU type.
    #[arg(long)]
    pub verify_fraction: Option<f64>,
    /// The key that picks the verified candidates (default: drawn from the OS, and logged).
    #[arg(long, requires = "verify_fraction")]
    pub verify_seed: Option<u64>,
    /// Also run N built-in workers in this process (one-machine runs and smoke tests).
    #[arg(long, default_value_t = 0)]
    pub local_workers: usize,
    /// Tasks each local worker evaluates at once.
    #[arg(long, default_value_t = 1)]
    pub local_concurrency: u32,
}

#[derive(Args, Debug)]
pub struct ConnectArgs {
    /// Coordinator URL (https:// with TLS).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub connect: String,
    #[arg(long, default_value = "COORDINATOR_TOKEN")]
    pub token_env: String,
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// CA certificate (PEM) to verify the coordinator's TLS certificate.
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// Name to verify the certificate against (default: the URL's host).
    #[arg(long)]
    pub tls_domain: Option<String>,
}

impl ConnectArgs {
    fn options(&self) -> Result<ConnectOptions> {
        let mut c = ConnectOptions::new(self.connect.clone());
        c.token = load_token(&self.token_env, self.token_file.as_deref())?;
        c.tls = self.tls_ca.clone().map(|ca_pem| ClientTls {
            ca_pem,
            domain: self.tls_domain.clone(),
        });
        Ok(c)
    }
}

#[derive(Args, Debug)]
pub struct WorkerArgs {
    #[command(flatten)]
    pub connect: ConnectArgs,
    #[arg(long, default_value_t = 1)]
    pub concurrency: u32,
    /// Tasks queued beyond --concurrency, so the worker never waits on the network.
    #[arg(long, default_value_t = 1)]
    pub prefetch: u32,
    /// Defaults to host name and process id.
    #[arg(long)]
    pub worker_id: Option<String>,
    /// Fetch the run's model bundle into this cache folder first (as DIR/<sha256>) and announce
    /// its hash.
    #[arg(long)]
    pub fetch_bundle: Option<PathBuf>,
    /// Extra seconds per evaluation, to simulate a costlier objective.
    #[arg(long, default_value_t = 0.0)]
    pub delay_seconds: f64,
}

#[derive(Args, Debug)]
pub struct StatusArgs {
    #[command(flatten)]
    pub connect: ConnectArgs,
    /// Print JSON instead of aligned text.
    #[arg(long)]
    pub json: bool,
}

pub fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colour codes only for a terminal: logs in files and `docker logs` stay plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    match format {
        LogFormat::Plain => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

pub async fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Serve(args) => serve(*args).await,
        Command::Worker(args) => worker(args).await,
        Command::Status(args) => status(args).await,
        Command::AskTell => ask_tell(),
    }
}

fn run_config(a: &ServeArgs) -> Result<RunConfig> {
    if let Some(path) = &a.run_config {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading --run-config {}", path.display()))?;
        let run: RunConfig = serde_json::from_str(&text)
            .with_context(|| format!("--run-config {}: not a run configuration", path.display()))?;
        run.validate()
            .with_context(|| format!("--run-config {}", path.display()))?;
        return Ok(run);
    }
    let subspace = match &a.subspace {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading --subspace {}", path.display()))?;
            let s: Subspace = serde_json::from_str(&text).with_context(|| {
                format!(
                    "{}: expected a JSON object with \"columns\"",
                    path.display()
                )
            })?;
            s.validate()
                .with_context(|| format!("--subspace {}", path.display()))?;
            Some(s)
        }
        None => None,
    };
    for (flag, value) in [
        ("--max-generations", a.max_generations),
        ("--max-evaluations", a.max_evaluations),
    ] {
        if value == Some(0) {
            bail!("{flag} must be at least 1 (without it the run has no such limit)");
        }
    }
    if let Some(t) = a.target.filter(|t| !t.is_finite()) {
        bail!("--target must be a finite number, got {t}");
    }
    if !a.x0.is_finite() {
        bail!("--x0 must be a finite number, got {}", a.x0);
    }
    let mut cma = Options {
        population: a.population,
        selection: match a.selection {
            SelectionArg::Standard => Selection::Standard,
            SelectionArg::Paper => Selection::PAPER,
            SelectionArg::PaperLog => Selection::BestFraction {
                fraction: 0.2,
                equal_weights: false,
            },
        },
        active: !a.no_active,
        separable: a.separable,
        direction: if a.maximize {
            Direction::Maximize
        } else {
            Direction::Minimize
        },
        seed: a.seed,
        restarts: a.restarts,
        restart_strategy: if a.bipop {
            RestartStrategy::Bipop
        } else {
            RestartStrategy::Ipop
        },
        restart_box: match a.restart_box.as_deref() {
            Some(&[low, high]) if low.is_finite() && high.is_finite() && low < high => {
                Some([low, high])
            }
            Some(b) => bail!("--restart-box needs LOW < HIGH, both finite; got {b:?}"),
            None => None,
        },
        ..Options::default()
    };
    cma.stop.target_fitness = a.target;
    cma.stop.max_generations = a.max_generations;
    cma.stop.max_evaluations = a.max_evaluations;
    cma.stop.tol_fun = a.tol_fun;
    cma.stop.tol_x = a.tol_x;
    let x0 = match &a.x0_file {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading --x0-file {}", path.display()))?;
            let x0 = serde_json::from_str::<Vec<f64>>(&text)
                .with_context(|| format!("{}: expected a JSON array of numbers", path.display()))?;
            if let Some(n) = a.dimension.filter(|&n| n != x0.len() && subspace.is_none()) {
                bail!(
                    "--x0-file {} has {} numbers but --dimension is {n}",
                    path.display(),
                    x0.len()
                );
            }
            x0
        }
        None => match &subspace {
            Some(s) => vec![a.x0; s.search_dimension()],
            None => {
                let n = a.dimension.context("--dimension is required")?;
                // Before the allocation: a dimension of 2^64 - 1 must be an error, not an abort.
                check_size(n, &cma).map_err(|e| anyhow!("--dimension {n}: {e}"))?;
                vec![a.x0; n]
            }
        },
    };
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let objective = a.objective.clone().context("--objective is required")?;
    if objective.trim().is_empty() {
        bail!(
            "--objective is empty: name what the workers compute (e.g. sphere, or driving:{{...}})"
        );
    }
    Ok(RunConfig {
        run_id: a.run_id.clone(),
        objective,
        episodes_per_candidate: a.episodes,
        episode_seed: a.episode_seed,
        x0,
        sigma0: a.sigma0,
        cma,
        subspace,
    })
}

/// `--resume` continues the checkpoint's run: run flags given beside it must describe that run,
/// or the resume is refused naming the first setting that differs (ignored, they once silently
/// ran the other run).
fn check_resume(a: &ServeArgs, checkpoint: &std::path::Path) -> Result<()> {
    let saved = Checkpoint::load(checkpoint)?.run;
    let refuse = |what: String| {
        anyhow!(
            "--resume: {} holds run {:?}, which differs from the flags in {what}; drop the run \
             flags to continue it, or start a new run with another --checkpoint",
            checkpoint.display(),
            saved.run_id
        )
    };
    if a.objective.is_some() || a.run_config.is_some() {
        let given = run_config(a)?;
        return match saved.first_difference(&given) {
            Some(d) => Err(refuse(format!("{d} (checkpoint vs flags)"))),
            None => Ok(()),
        };
    }
    let stop = &saved.cma.stop;
    let checks = [
        (
            "--dimension",
            a.dimension.map(|v| v as f64),
            Some(saved.dimension() as f64),
        ),
        (
            "--population",
            a.population.map(|v| v as f64),
            saved.cma.population.map(|v| v as f64),
        ),
        (
            "--max-generations",
            a.max_generations.map(|v| v as f64),
            stop.max_generations.map(|v| v as f64),
        ),
        (
            "--max-evaluations",
            a.max_evaluations.map(|v| v as f64),
            stop.max_evaluations.map(|v| v as f64),
        ),
        ("--target", a.target, stop.target_fitness),
    ];
    for (flag, given, saved_value) in checks {
        if let Some(g) = given
            && Some(g) != saved_value
        {
            let shown = saved_value.map_or("none".to_string(), |v| v.to_string());
            return Err(refuse(format!("{flag}: checkpoint {shown}, flag {g}")));
        }
    }
    Ok(())
}

fn service_config(a: &ServeArgs) -> Result<ServiceConfig> {
    // Bounded so deadlines never overflow the clock.
    if !(a.lease_seconds > 0.0 && a.lease_seconds <= 7.0 * 86400.0) {
        bail!(
            "--lease-seconds must be in (0, 604800], got {}",
            a.lease_seconds
        );
    }
    if !(1..=4096).contains(&a.max_message_mb) {
        bail!(
            "--max-message-mb must be in 1..=4096, got {}",
            a.max_message_mb
        );
    }
    if a.max_workers == 0 {
        bail!("--max-workers must be at least 1");
    }
    let verify = match a.verify_fraction {
        Some(f) if (0.0..=1.0).contains(&f) => {
            let seed = a.verify_seed.unwrap_or_else(rand::random);
            tracing::info!(fraction = f, seed, "verifying workers");
            Some(coordinator::service::Verification { fraction: f, seed })
        }
        Some(f) => bail!("--verify-fraction must be in [0, 1], got {f}"),
        None => None,
    };
    Ok(ServiceConfig {
        listen: a.listen,
        token: load_token(&a.token_env, a.token_file.as_deref())?,
        tls: match (&a.tls_cert, &a.tls_key) {
            (Some(cert_pem), Some(key_pem)) => Some(ServerTls {
                cert_pem: cert_pem.clone(),
                key_pem: key_pem.clone(),
            }),
            _ => None,
        },
        bundle: a.bundle.clone(),
        checkpoint: a.checkpoint.clone(),
        checkpoint_every: a.checkpoint_every,
        history: a.history.clone(),
        plot: a.plot.clone(),
        http_listen: (!a.no_http).then_some(a.http_listen),
        lease: Duration::from_secs_f64(a.lease_seconds),
        max_workers: a.max_workers,
        max_message_bytes: a.max_message_mb * 1024 * 1024,
        verify,
        ..ServiceConfig::default()
    })
}

async fn serve(a: ServeArgs) -> Result<()> {
    let service = service_config(&a)?;
    let coordinator = if a.resume {
        let path = a
            .checkpoint
            .as_ref()
            .context("--resume needs --checkpoint")?;
        check_resume(&a, path)?;
        Coordinator::resume(path, service.clone()).await?
    } else {
        Coordinator::start(run_config(&a)?, service.clone()).await?
    };
    if a.local_workers > 0 {
        // Local workers only know the built-in objectives: fail now rather than idle forever.
        let objective = coordinator.status().objective;
        if let Err(e) = objective.parse::<coordinator::Objective>() {
            coordinator
                .shutdown("bad --local-workers objective")
                .await?;
            bail!("--local-workers: {e}");
        }
    }
    let mut locals = tokio::task::JoinSet::new();
    for i in 0..a.local_workers {
        let mut connect = ConnectOptions::new(coordinator.url());
        connect.token = service.token.clone();
        if let Some(t) = &service.tls {
            connect.tls = Some(ClientTls {
                ca_pem: t.cert_pem.clone(),
                domain: None,
            });
        }
        let mut w = WorkerOptions::new(connect, format!("local-{i}"));
        w.concurrency = a.local_concurrency;
        if let Some(b) = &service.bundle {
            w.bundle_sha256 = coordinator::service::bundle::hash_path(b)?;
        }
        let id = format!("local-{i}");
        let worker = run_worker(w, Arc::new(BuiltinEvaluator::default()));
        locals.spawn(async move { (id, worker.await) });
    }
    // A local worker that ends well (the run finished) leaves the select to the others.
    let (summary, finished) = tokio::select! {
        _ = coordinator.finished() => (coordinator.wait().await?, true),
        reason = coordinator::signal::shutdown() => (coordinator.shutdown(reason).await?, false),
        // A local worker that fails would fail again: the run has no one else to wait for.
        Some(Ok((id, Err(e)))) = locals.join_next(), if !locals.is_empty() => {
            coordinator.shutdown("a local worker failed").await?;
            return Err(e.context(format!("local worker {id} failed")));
        }
    };
    locals.abort_all();
    if let (Some(path), true) = (&a.best, finished) {
        let bundle_sha256 = match &a.bundle {
            Some(b) => coordinator::service::bundle::hash_path(b)?,
            None => String::new(),
        };
        coordinator::BestFile::of(&summary, &bundle_sha256)
            .and_then(|best| best.write(path))
            .with_context(|| format!("--best {}", path.display()))?;
    }
    let best = summary
        .best
        .as_ref()
        .map_or("none".to_string(), |b| format!("{:e}", b.1));
    println!(
        "finished: {} after {} generations, {} evaluations, best fitness {best}",
        summary.termination, summary.generations, summary.evaluations
    );
    println!("drift: {}", summary.state.drift());
    Ok(())
}

async fn worker(a: WorkerArgs) -> Result<()> {
    let connect = a.connect.options()?;
    let id = a.worker_id.clone().unwrap_or_else(|| {
        let host = std::fs::read_to_string("/etc/hostname").unwrap_or_else(|_| "worker".into());
        format!("{}-{}", host.trim(), std::process::id())
    });
    let mut options = WorkerOptions::new(connect.clone(), id);
    options.concurrency = a.concurrency;
    options.prefetch = a.prefetch;
    // An operator's worker waits out coordinator restarts.
    options.max_attempts = None;
    if let Some(dir) = &a.fetch_bundle {
        let fetched = client::fetch_bundle(&connect, dir)
            .await?
            .with_context(|| format!("--fetch-bundle: {} serves no bundle", connect.url))?;
        tracing::info!(sha256 = %fetched.sha256, dir = %fetched.dir.display(), "bundle fetched");
        options.bundle_sha256 = fetched.sha256;
    }
    if !(a.delay_seconds >= 0.0 && a.delay_seconds <= 3600.0) {
        bail!(
            "--delay-seconds must be in [0, 3600], got {}",
            a.delay_seconds
        );
    }
    let evaluator = BuiltinEvaluator {
        delay: Duration::from_secs_f64(a.delay_seconds),
    };
    let report = run_worker(options, Arc::new(evaluator)).await?;
    println!(
        "run finished ({}); this worker evaluated {} tasks",
        report.finish_reason, report.tasks_done
    );
    Ok(())
}

fn ask_tell() -> Result<()> {
    use std::io::{BufRead, Write};
    let stdin = std::io::stdin();
    let mut lines = stdin.lock().lines();
    let mut out = std::io::stdout().lock();
    let mut next = || -> Result<serde_json::Value> {
        let line = lines.next().context("stdin closed")??;
        serde_json::from_str(&line).with_context(|| format!("not a JSON line: {line:.80}"))
    };
    let start = next()?;
    let x0: Vec<f64> = serde_json::from_value(start["x0"].clone()).context("\"x0\": numbers")?;
    let sigma0 = start["sigma0"].as_f64().context("\"sigma0\": a number")?;
    let mut options = serde_json::to_value(Options::default())?;
    merge(&mut options, &start["options"]);
    let options: Options = serde_json::from_value(options).context("\"options\"")?;
    let mut es = coordinator::CmaEs::new(x0, sigma0, options)?;
    loop {
        if let Some(t) = es.stopped() {
            let best = es.best().map(|b| b.1);
            let restarts: Vec<&str> = es.restart_reasons().iter().map(|r| r.name()).collect();
            let end = serde_json::json!({
                "stopped": t.name(), "evaluations": es.evaluations(), "best": best,
                "restarts": restarts,
            });
            writeln!(out, "{end}")?;
            return Ok(());
        }
        writeln!(out, "{}", serde_json::json!({ "ask": es.ask()? }))?;
        out.flush()?;
        let reply = next()?;
        if reply["stop"].as_bool() == Some(true) {
            return Ok(());
        }
        let fitness: Vec<f64> =
            serde_json::from_value(reply["tell"].clone()).context("\"tell\": numbers")?;
        es.tell(&fitness)?;
    }
}

/// Writes `over`'s fields into `base`, object by object.
fn merge(base: &mut serde_json::Value, over: &serde_json::Value) {
    match (base, over) {
        (serde_json::Value::Object(b), serde_json::Value::Object(o)) => {
            for (k, v) in o {
                merge(b.entry(k.clone()).or_insert(serde_json::Value::Null), v);
            }
        }
        (b, o) => *b = o.clone(),
    }
}

async fn status(a: StatusArgs) -> Result<()> {
    let s = client::status(&a.connect.options()?).await?;
    if a.json {
        let v = serde_json::json!({
            "run_id": s.run_id, "objective": s.objective, "dimension": s.dimension,
            "population": s.population, "generation": s.generation,
            "checkpointed_generation": s.checkpointed_generation,
            "best_fitness": s.best_fitness, "mean_fitness": s.mean_fitness,
            "median_fitness": s.median_fitness, "best_ever_fitness": s.best_ever_fitness,
            "sigma": s.sigma, "workers_connected": s.workers_connected,
            "evaluations_per_second": s.evaluations_per_second,
            "tasks_in_flight": s.tasks_in_flight, "evaluations": s.evaluations,
            "results_rejected": s.results_rejected, "results_duplicate": s.results_duplicate,
            "tasks_reissued": s.tasks_reissued, "finished": s.finished,
            "termination": s.termination, "restarts": s.restarts,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let state = if s.finished {
        format!("finished ({})", s.termination)
    } else {
        "running".to_string()
    };
    println!(
        "run            {} ({}, n = {}, lambda = {})",
        s.run_id, s.objective, s.dimension, s.population
    );
    println!("state          {state}");
    println!(
        "generation     {}  ({} evaluations, {:.1}/s; {} on disk)",
        s.generation, s.evaluations, s.evaluations_per_second, s.checkpointed_generation
    );
    println!(
        "fitness        best {:e}  median {:e}  mean {:e}",
        s.best_fitness, s.median_fitness, s.mean_fitness
    );
    println!("best ever      {:e}", s.best_ever_fitness);
    println!("sigma          {:e}", s.sigma);
    println!(
        "workers        {} connected, {} tasks in flight",
        s.workers_connected, s.tasks_in_flight
    );
    println!(
        "results        {} rejected, {} duplicates dropped, {} tasks re-issued",
        s.results_rejected, s.results_duplicate, s.tasks_reissued
    );
    println!("restarts       {}", s.restarts);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn serve_args(extra: &[&str]) -> ServeArgs {
        let mut argv = vec!["coordinator", "serve", "--objective", "sphere"];
        argv.extend_from_slice(extra);
        match Cli::try_parse_from(argv).unwrap().command {
            Command::Serve(a) => *a,
            other => panic!("parsed {other:?}"),
        }
    }

    #[test]
    fn a_run_config_file_is_the_whole_run_and_excludes_the_run_flags() {
        let dir = std::env::temp_dir().join(format!("cli-run-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let want = RunConfig {
            run_id: "from-a-file".into(),
            objective: "sphere".into(),
            episodes_per_candidate: 2,
            episode_seed: 9,
            x0: vec![0.5; 3],
            sigma0: 0.25,
            cma: Options {
                separable: true,
                ..Options::default()
            },
            subspace: None,
        };
        let path = dir.join("run.json");
        std::fs::write(&path, serde_json::to_string(&want).unwrap()).unwrap();
        let parse = |extra: &[&str]| {
            let mut argv = vec![
                "coordinator",
                "serve",
                "--run-config",
                path.to_str().unwrap(),
            ];
            argv.extend_from_slice(extra);
            Cli::try_parse_from(argv)
        };
        let Command::Serve(a) = parse(&[]).unwrap().command else {
            panic!("not serve")
        };
        assert_eq!(run_config(&a).unwrap(), want);
        let e = parse(&["--objective", "rastrigin"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("cannot be used with"), "{e}");
        std::fs::write(&path, "{\"run_id\": 3}").unwrap();
        let Command::Serve(a) = parse(&[]).unwrap().command else {
            panic!("not serve")
        };
        let e = format!("{:#}", run_config(&a).unwrap_err());
        assert!(e.contains("not a run configuration"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_subspace_file_sets_the_searched_and_the_workers_dimensions() {
        let dir = std::env::temp_dir().join(format!("cli-subspace-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = dir.join("good.json");
        // A file as the pipeline writes it: other fields beside the columns are ignored.
        std::fs::write(
            &good,
            r#"{"directions": 1, "columns": [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]}"#,
        )
        .unwrap();
        let run = run_config(&serve_args(&["--subspace", good.to_str().unwrap()])).unwrap();
        assert_eq!((run.x0.len(), run.dimension()), (2, 3));
        assert_eq!(run.candidate(&[2.0, 3.0]), vec![2.0, 0.0, 3.0]);

        let skewed = dir.join("skewed.json");
        std::fs::write(&skewed, r#"{"columns": [[1.0, 1.0]]}"#).unwrap();
        let e = run_config(&serve_args(&["--subspace", skewed.to_str().unwrap()])).unwrap_err();
        let e = format!("{e:#}");
        assert!(
            e.contains("skewed.json") && e.contains("not orthonormal"),
            "{e}"
        );
        let missing = dir.join("missing.json");
        let e = run_config(&serve_args(&["--subspace", missing.to_str().unwrap()])).unwrap_err();
        assert!(format!("{e:#}").contains("reading --subspace"), "{e:#}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
