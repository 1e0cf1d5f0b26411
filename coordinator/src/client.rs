//! The worker side of the protocol, for any kind of worker: implement [`Evaluator`] and call
//! [`run_worker`]. The loop connects, says Hello, evaluates the tasks it receives (up to its
//! concurrency at once, on blocking threads) and sends back results, reconnecting with backoff
//! when the connection breaks, until the coordinator reports the run finished.
//!
//! ```no_run
//! use coordinator::client::{ConnectOptions, Evaluator, WorkerOptions, fetch_bundle, run_worker};
//! use proto::{EpisodeStats, Task, Welcome};
//! use std::sync::Arc;
//!
//! struct Constant;
//! impl Evaluator for Constant {
//!     fn evaluate(&self, _run: &Welcome, task: &Task) -> anyhow::Result<Vec<EpisodeStats>> {
//!         Ok(task.episode_seeds.iter().map(|&seed| EpisodeStats {
//!             seed,
//!             episode_return: 1.0,
//!             steps: 1,
//!             ..Default::default()
//!         }).collect())
//!     }
//! }
//!
//! # async fn demo() -> anyhow::Result<()> {
//! let connect = ConnectOptions::new("http://127.0.0.1:50051");
//! let mut options = WorkerOptions::new(connect.clone(), "worker-1");
//! options.concurrency = 2;
//! if let Some(fetched) = fetch_bundle(&connect, std::path::Path::new("bundle")).await? {
//!     options.bundle_sha256 = fetched.sha256;
//! }
//! let report = run_worker(options, Arc::new(Constant)).await?;
//! println!("{} tasks, run ended by {}", report.tasks_done, report.finish_reason);
//! # Ok(()) }
//! ```
use crate::objectives::Objective;
use crate::service::bundle::{manifest_sha256, safe_name};
use anyhow::{Context, Result, anyhow, bail};
use proto::coordinator_message::Kind as In;
use proto::evolution_client::EvolutionClient;
use proto::worker_message::Kind as Out;
use proto::{
    BundleRequest, EpisodeStats, Hello, StatusReply, StatusRequest, Task, TaskResult, Welcome,
    WorkerMessage,
};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::AsyncWriteExt;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Code, Request, Status};

/// Computes the episodes of a task. Implemented by built-in objective workers here and by
/// driving workers elsewhere; called on a blocking thread, several at once up to the concurrency.
pub trait Evaluator: Send + Sync + 'static {
    /// Called once per connection with the run's description; an error (e.g. an objective this
    /// worker does not know, a wrong dimension) stops the worker with that message.
    fn prepare(&self, run: &Welcome) -> Result<()> {
        let _ = run;
        Ok(())
    }

    /// One [`EpisodeStats`] per seed of `task.episode_seeds`, in that order, with `seed` set.
    /// Must depend only on the task (parameters and seeds), never on timing or the worker.
    /// An error stops the worker: an evaluator that fails once would fail again.
    fn evaluate(&self, run: &Welcome, task: &Task) -> Result<Vec<EpisodeStats>>;
}

/// TLS settings of a client.
#[derive(Clone, Debug)]
pub struct ClientTls {
    /// PEM of the CA (or self-signed certificate) that signed the coordinator's certificate.
    pub ca_pem: PathBuf,
    /// Name to verify the certificate against; defaults to the URL's host.
    pub domain: Option<String>,
}

/// Where the coordinator is and how to talk to it.
#[derive(Clone, Debug)]
pub struct ConnectOptions {
    /// e.g. `http://127.0.0.1:50051` (or `https://...` with TLS).
    pub url: String,
    pub token: Option<String>,
    pub tls: Option<ClientTls>,
    pub max_message_bytes: usize,
}

impl ConnectOptions {
    pub fn new(url: impl Into<String>) -> ConnectOptions {
        ConnectOptions {
            url: url.into(),
            token: None,
            tls: None,
            max_message_bytes: 16 * 1024 * 1024,
        }
    }
}

/// Adds `authorization: Bearer <token>` to every call.
#[derive(Clone)]
pub struct TokenInterceptor(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl Interceptor for TokenInterceptor {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            request
                .metadata_mut()
                .insert(crate::service::auth::AUTHORIZATION, v.clone());
        }
        Ok(request)
    }
}

/// A connected gRPC client of the evolution service.
pub type Client = EvolutionClient<InterceptedService<Channel, TokenInterceptor>>;

/// Where and how to connect, checked without connecting: the URL, the TLS files and the token.
/// Its errors never heal, so a worker reports them at once instead of retrying.
fn endpoint(options: &ConnectOptions) -> Result<(Endpoint, TokenInterceptor)> {
    let mut endpoint = Endpoint::from_shared(options.url.clone())
        .with_context(|| format!("invalid coordinator URL {:?}", options.url))?
        .connect_timeout(Duration::from_secs(10))
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(20));
    let uri = endpoint.uri();
    if uri.host().is_none() || !matches!(uri.scheme_str(), Some("http" | "https")) {
        bail!(
            "invalid coordinator URL {:?}: it needs http:// or https:// and a host, as in \
             http://HOST:PORT",
            options.url
        );
    }
    if let Some(tls) = &options.tls {
        let ca = std::fs::read(&tls.ca_pem)
            .with_context(|| format!("reading CA certificate {}", tls.ca_pem.display()))?;
        let mut config = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca));
        if let Some(d) = &tls.domain {
            config = config.domain_name(d.clone());
        }
        endpoint = endpoint.tls_config(config).context("configuring TLS")?;
    }
    let token = match &options.token {
        Some(t) => Some(
            format!("Bearer {t}")
                .parse()
                .context("the token must be printable ASCII")?,
        ),
        None => None,
    };
    Ok((endpoint, TokenInterceptor(token)))
}

/// Opens a connection.
pub async fn connect(options: &ConnectOptions) -> Result<Client> {
    let (endpoint, token) = endpoint(options)?;
    let channel = endpoint
        .connect()
        .await
        .with_context(|| format!("connecting to coordinator at {}", options.url))?;
    Ok(EvolutionClient::with_interceptor(channel, token)
        .max_decoding_message_size(options.max_message_bytes)
        .max_encoding_message_size(options.max_message_bytes))
}

/// The coordinator's Status RPC.
pub async fn status(options: &ConnectOptions) -> Result<StatusReply> {
    let mut client = connect(options).await?;
    let reply = client
        .status(StatusRequest {})
        .await
        .map_err(|s| anyhow!("status from {}: {}", options.url, s.message()))?;
    Ok(reply.into_inner())
}

/// A bundle in a worker's cache: its hash and the folder that holds its files.
#[derive(Clone, Debug, PartialEq)]
pub struct FetchedBundle {
    pub sha256: String,
    /// `cache/<sha256>`.
    pub dir: PathBuf,
}

/// Downloads the run's model bundle into `cache/<its SHA-256>` (the cache folder is created if
/// needed), checks the hash against the coordinator's, and returns it with the folder; the hash
/// is what the worker then announces in Hello. None when the coordinator serves no bundle (its
/// run needs none: the worker then announces an empty hash). A bundle already in the cache is not fetched
/// again. Safe for workers that share a cache: each writes into a folder of its own, which is
/// renamed into place only once every file checks out, so a bundle's folder is complete or
/// absent, never half written, and holds no temporary files.
pub async fn fetch_bundle(options: &ConnectOptions, cache: &Path) -> Result<Option<FetchedBundle>> {
    let mut client = connect(options).await?;
    let mut stream = match client.fetch_bundle(BundleRequest {}).await {
        Ok(r) => r.into_inner(),
        Err(s) if s.code() == tonic::Code::NotFound => return Ok(None),
        Err(s) => bail!("fetching the bundle from {}: {}", options.url, s.message()),
    };
    let broke = |s: Status| anyhow!("bundle stream broke: {}", s.message());
    let first = stream
        .message()
        .await
        .map_err(broke)?
        .context("the coordinator sent an empty bundle")?;
    let announced = first.sha256.clone();
    if announced.len() != 64 || !announced.bytes().all(|b| b.is_ascii_hexdigit()) {
        bail!("the coordinator announced bundle hash {announced:?}, not a SHA-256");
    }
    let dir = cache.join(&announced);
    if dir.is_dir() {
        return Ok(Some(FetchedBundle {
            sha256: announced,
            dir,
        }));
    }
    tokio::fs::create_dir_all(cache)
        .await
        .with_context(|| format!("creating {}", cache.display()))?;
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    let part = cache.join(format!(".fetch-{}-{nanos}", std::process::id()));
    let fetched = receive_bundle(first, &mut stream, &part).await;
    let outcome = match fetched {
        Ok(sha) if sha != announced => Err(anyhow!(
            "bundle hash mismatch: received data hashes to {sha}, coordinator announced {announced}"
        )),
        Ok(_) => match tokio::fs::rename(&part, &dir).await {
            Ok(()) => Ok(()),
            // Another worker put the same bundle in place first.
            Err(_) if dir.is_dir() => Ok(()),
            Err(e) => Err(anyhow!(e).context(format!("moving the bundle into {}", dir.display()))),
        },
        Err(e) => Err(e),
    };
    let _ = tokio::fs::remove_dir_all(&part).await;
    outcome.map(|()| {
        Some(FetchedBundle {
            sha256: announced,
            dir,
        })
    })
}

/// Writes the bundle's chunks, `first` and the rest of `stream`, into folder `into`; returns
/// the hash of what was received.
async fn receive_bundle(
    first: proto::BundleChunk,
    stream: &mut tonic::Streaming<proto::BundleChunk>,
    into: &Path,
) -> Result<String> {
    tokio::fs::create_dir_all(into)
        .await
        .with_context(|| format!("creating {}", into.display()))?;
    // (name, expected size, hasher, file, written)
    let mut files: Vec<(String, u64, Sha256, tokio::fs::File, u64)> = Vec::new();
    let mut next = Some(first);
    while let Some(chunk) = next {
        let name = safe_name(&chunk.file_name)?.to_string();
        if files.last().is_none_or(|f| f.0 != name) {
            let path = into.join(&name);
            let file = tokio::fs::File::create(&path)
                .await
                .with_context(|| format!("creating {}", path.display()))?;
            files.push((name.clone(), chunk.file_bytes, Sha256::new(), file, 0));
        }
        let entry = files.last_mut().expect("pushed above");
        if chunk.offset != entry.4 {
            bail!(
                "bundle chunk of {name} at offset {} out of order",
                chunk.offset
            );
        }
        entry.2.update(&chunk.data);
        entry.3.write_all(&chunk.data).await?;
        entry.4 += chunk.data.len() as u64;
        next = stream
            .message()
            .await
            .map_err(|s| anyhow!("bundle stream broke: {}", s.message()))?;
    }
    let mut manifest = Vec::new();
    for (name, expected, hasher, file, written) in files {
        file.sync_all().await?;
        if written != expected {
            bail!("bundle file {name}: received {written} bytes, expected {expected}");
        }
        manifest.push((name, written, hex::encode(hasher.finalize())));
    }
    Ok(manifest_sha256(&manifest))
}

/// How a worker connects and behaves.
#[derive(Clone, Debug)]
pub struct WorkerOptions {
    pub connect: ConnectOptions,
    /// Unique per process, used in the coordinator's logs.
    pub worker_id: String,
    /// Tasks evaluated at once.
    pub concurrency: u32,
    /// Tasks queued beyond `concurrency`, so the worker never waits on the network.
    pub prefetch: u32,
    /// The hash of the bundle this worker holds ([`fetch_bundle`]'s result, or
    /// `service::bundle::hash_path` of local files); empty when the run has none.
    pub bundle_sha256: String,
    /// First wait before reconnecting; doubled after each failed attempt up to `backoff_max`.
    pub backoff_initial: Duration,
    pub backoff_max: Duration,
    /// Give up after this many failed connection attempts in a row (None: never).
    pub max_attempts: Option<u32>,
}

impl WorkerOptions {
    pub fn new(connect: ConnectOptions, worker_id: impl Into<String>) -> WorkerOptions {
        WorkerOptions {
            connect,
            worker_id: worker_id.into(),
            concurrency: 1,
            prefetch: 1,
            bundle_sha256: String::new(),
            backoff_initial: Duration::from_millis(200),
            backoff_max: Duration::from_secs(10),
            max_attempts: Some(30),
        }
    }
}

/// What a worker did before the run finished.
#[derive(Clone, Debug, Default)]
pub struct WorkerReport {
    pub tasks_done: u64,
    pub rejections: u64,
    pub sessions: u32,
    /// The run's termination criterion, by name.
    pub finish_reason: String,
}

enum SessionEnd {
    Finished(String),
    /// Worth reconnecting (the connection broke, the coordinator restarts).
    Transient(anyhow::Error),
}

/// Tries before a worker gives up on a host name that does not resolve (about a minute with
/// the default backoff).
pub const UNRESOLVED_ATTEMPTS: u32 = 8;

/// Codes that mean "you will never be let in" rather than "try again".
fn is_permanent(code: Code) -> bool {
    matches!(
        code,
        Code::Unauthenticated
            | Code::PermissionDenied
            | Code::FailedPrecondition
            | Code::InvalidArgument
            | Code::Unimplemented
    )
}

/// Serves the coordinator until the run finishes. Returns an error when the coordinator refuses
/// this worker (wrong token, bundle hash or protocol version: the message says which), when the
/// evaluator fails, or after `max_attempts` failed connections in a row.
pub async fn run_worker(
    options: WorkerOptions,
    evaluator: Arc<dyn Evaluator>,
) -> Result<WorkerReport> {
    endpoint(&options.connect).with_context(|| format!("worker {}", options.worker_id))?;
    let mut report = WorkerReport::default();
    let mut failures = 0u32;
    let mut unresolved = 0u32;
    let mut backoff = options.backoff_initial;
    loop {
        let mut welcomed = false;
        match session(&options, &evaluator, &mut report, &mut welcomed).await? {
            SessionEnd::Finished(reason) => {
                report.finish_reason = reason;
                return Ok(report);
            }
            SessionEnd::Transient(e) => {
                if welcomed {
                    failures = 0;
                    unresolved = 0;
                    backoff = options.backoff_initial;
                }
                failures += 1;
                // A host name that does not resolve is a typo far more often than a coordinator
                // still being created: a few tries, not forever.
                let dns = format!("{e:#}");
                if dns.contains("dns error") || dns.contains("failed to lookup address") {
                    unresolved += 1;
                }
                if unresolved >= UNRESOLVED_ATTEMPTS {
                    return Err(e.context(format!(
                        "worker {}: the coordinator's host in {} does not resolve ({unresolved} \
                         tries)",
                        options.worker_id, options.connect.url
                    )));
                }
                if options.max_attempts.is_some_and(|m| failures >= m) {
                    return Err(e.context(format!(
                        "worker {} gave up after {failures} failed attempts",
                        options.worker_id
                    )));
                }
                tracing::warn!(worker = %options.worker_id, error = %format!("{e:#}"), ?backoff, "reconnecting");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(options.backoff_max);
            }
        }
    }
}

async fn session(
    options: &WorkerOptions,
    evaluator: &Arc<dyn Evaluator>,
    report: &mut WorkerReport,
    welcomed: &mut bool,
) -> Result<SessionEnd> {
    let mut client = match connect(&options.connect).await {
        Ok(c) => c,
        Err(e) => return Ok(SessionEnd::Transient(e)),
    };
    let concurrency = options.concurrency.max(1) as usize;
    let (out_tx, out_rx) = mpsc::channel::<WorkerMessage>(2 * concurrency + 4);
    let hello = Hello {
        protocol_version: proto::PROTOCOL_VERSION,
        worker_id: options.worker_id.clone(),
        worker_version: env!("CARGO_PKG_VERSION").to_string(),
        concurrency: concurrency as u32,
        bundle_sha256: options.bundle_sha256.clone(),
        prefetch: options.prefetch,
    };
    out_tx
        .send(WorkerMessage {
            kind: Some(Out::Hello(hello)),
        })
        .await
        .map_err(|_| anyhow!("outbound stream closed"))?;
    let mut inbound = match client.work(ReceiverStream::new(out_rx)).await {
        Ok(r) => r.into_inner(),
        Err(s) if is_permanent(s.code()) => {
            bail!(
                "coordinator {} refused worker {}: {}",
                options.connect.url,
                options.worker_id,
                s.message()
            )
        }
        Err(s) => {
            return Ok(SessionEnd::Transient(anyhow!(
                "opening the work stream: {}",
                s.message()
            )));
        }
    };
    report.sessions += 1;
    let welcome = match inbound.message().await {
        Ok(Some(proto::CoordinatorMessage {
            kind: Some(In::Welcome(w)),
        })) => w,
        Ok(_) => bail!("coordinator did not start the stream with Welcome"),
        Err(s) => {
            return Ok(SessionEnd::Transient(anyhow!(
                "waiting for Welcome: {}",
                s.message()
            )));
        }
    };
    *welcomed = true;
    if let Err(e) = evaluator.prepare(&welcome) {
        let e = e.context(format!(
            "worker {} cannot serve run {:?}",
            options.worker_id, welcome.run_id
        ));
        return Err(report_failure(out_tx, inbound, e).await);
    }
    let welcome = Arc::new(welcome);
    // `concurrency` evaluation threads share one task queue. A thread that finishes a task
    // takes the next queued (prefetched) one at once, without a round trip through this async
    // task, so a worker that is kept supplied never idles between two tasks.
    let (task_tx, task_rx) = mpsc::unbounded_channel::<Task>();
    let (result_tx, mut result_rx) = mpsc::unbounded_channel::<Result<TaskResult>>();
    let task_rx = Arc::new(std::sync::Mutex::new(task_rx));
    for _ in 0..concurrency {
        let (ev, run, tasks, results) = (
            evaluator.clone(),
            welcome.clone(),
            task_rx.clone(),
            result_tx.clone(),
        );
        tokio::task::spawn_blocking(move || {
            loop {
                // The lock is held only while waiting for the next task.
                let next = tasks
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .blocking_recv();
                let Some(task) = next else { return };
                // A panicking evaluator ends the worker with an error instead of a silent hang.
                let (generation, candidate) = (task.generation, task.candidate);
                let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    evaluate(&*ev, &run, task)
                }))
                .unwrap_or_else(|_| {
                    Err(anyhow!(
                        "the evaluator panicked on generation {generation} candidate {candidate}"
                    ))
                });
                if results.send(outcome).is_err() {
                    return;
                }
            }
        });
    }
    drop(result_tx);
    loop {
        tokio::select! {
            incoming = inbound.message() => match incoming {
                Ok(Some(proto::CoordinatorMessage { kind: Some(kind) })) => match kind {
                    In::Task(task) => {
                        if task_tx.send(task).is_err() {
                            bail!("every evaluation thread of worker {} has stopped", options.worker_id);
                        }
                    }
                    In::Rejection(r) => {
                        report.rejections += 1;
                        tracing::warn!(task = r.task_id, reason = %r.reason, "coordinator rejected a result");
                    }
                    In::Finished(f) => return Ok(SessionEnd::Finished(f.reason)),
                    In::Welcome(_) => bail!("coordinator sent Welcome twice"),
                },
                Ok(Some(_)) => {}
                Ok(None) => return Ok(SessionEnd::Transient(anyhow!("coordinator closed the stream"))),
                Err(s) => return Ok(SessionEnd::Transient(anyhow!("work stream: {}", s.message()))),
            },
            Some(done) = result_rx.recv() => {
                let result = match done {
                    Ok(r) => r,
                    Err(e) => return Err(report_failure(out_tx, inbound, e).await),
                };
                report.tasks_done += 1;
                if out_tx.send(WorkerMessage { kind: Some(Out::Result(result)) }).await.is_err() {
                    return Ok(SessionEnd::Transient(anyhow!("outbound stream closed")));
                }
            }
        }
    }
}

/// Tells the coordinator why this worker stops (so that its log says it, not only the
/// worker's), waits briefly for it to close the stream, and hands the error back.
async fn report_failure(
    out: mpsc::Sender<WorkerMessage>,
    mut inbound: tonic::Streaming<proto::CoordinatorMessage>,
    error: anyhow::Error,
) -> anyhow::Error {
    let failure = proto::WorkerFailure {
        reason: format!("{error:#}"),
    };
    let sent = out
        .send(WorkerMessage {
            kind: Some(Out::Failure(failure)),
        })
        .await;
    drop(out);
    if sent.is_ok() {
        let _ = tokio::time::timeout(Duration::from_secs(2), async {
            while let Ok(Some(_)) = inbound.message().await {}
        })
        .await;
    }
    error
}

fn evaluate(evaluator: &dyn Evaluator, run: &Welcome, task: Task) -> Result<TaskResult> {
    let start = Instant::now();
    let episodes = evaluator.evaluate(run, &task).with_context(|| {
        format!(
            "evaluating generation {} candidate {}",
            task.generation, task.candidate
        )
    })?;
    let mean_return = if episodes.is_empty() {
        f64::NAN
    } else {
        episodes.iter().map(|e| e.episode_return).sum::<f64>() / episodes.len() as f64
    };
    Ok(TaskResult {
        task_id: task.task_id,
        generation: task.generation,
        candidate: task.candidate,
        mean_return,
        episodes,
        wall_seconds: start.elapsed().as_secs_f64(),
    })
}

/// Evaluates the built-in textbook objectives (the run's objective names one of them); every
/// episode returns f(x), so the fitness is f(x). `delay` simulates a costlier evaluation.
#[derive(Clone, Debug, Default)]
pub struct BuiltinEvaluator {
    pub delay: Duration,
}

impl Evaluator for BuiltinEvaluator {
    fn prepare(&self, run: &Welcome) -> Result<()> {
        run.objective.parse::<Objective>().map_err(|e| anyhow!(e))?;
        Ok(())
    }

    fn evaluate(&self, run: &Welcome, task: &Task) -> Result<Vec<EpisodeStats>> {
        let objective: Objective = run.objective.parse().map_err(|e: String| anyhow!(e))?;
        if task.parameters.len() != run.dimension as usize {
            bail!(
                "task has {} parameters, the run's dimension is {}",
                task.parameters.len(),
                run.dimension
            );
        }
        if !self.delay.is_zero() {
            std::thread::sleep(self.delay);
        }
        Ok(constant_episodes(
            task,
            objective.evaluate(&task.parameters),
        ))
    }
}

/// One episode per seed of `task`, each of one step returning `value`: the episodes of a
/// built-in objective, whose fitness does not depend on the seed.
pub fn constant_episodes(task: &Task, value: f64) -> Vec<EpisodeStats> {
    task.episode_seeds
        .iter()
        .map(|&seed| EpisodeStats {
            seed,
            episode_return: value,
            steps: 1,
            ..Default::default()
        })
        .collect()
}

/// A well-formed result for `task` whose every episode returns `value` (what a correct
/// built-in worker sends; tests build good and bad results from it).
pub fn constant_result(task: &Task, value: f64) -> TaskResult {
    TaskResult {
        task_id: task.task_id,
        generation: task.generation,
        candidate: task.candidate,
        mean_return: value,
        episodes: constant_episodes(task, value),
        wall_seconds: 0.0,
    }
}
