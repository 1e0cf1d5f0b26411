//! The gRPC side of the coordinator: one task per worker stream moving tasks out and results in,
//! a lease timer, the bundle and status RPCs, health, and start/stop of the whole service.

use super::bundle::Bundle;
use super::checkpoint::Checkpoint;
use super::config::{RunConfig, ServiceConfig};
use super::generation::WorkerKey;
use super::run::{Outcome, Run};
use super::search::BatchConfig;
use crate::cmaes::{CmaEs, Termination};
use anyhow::{Context, Result, anyhow};
use proto::coordinator_message::Kind as Out;
use proto::evolution_server::{Evolution, EvolutionServer};
use proto::worker_message::Kind as In;
use proto::{
    BundleChunk, BundleRequest, CoordinatorMessage, EpisodeStats, Hello, Rejection, RunFinished,
    StatusReply, StatusRequest, WorkerMessage,
};
use std::net::SocketAddr;
use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use tokio::io::AsyncReadExt;
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic::{Request, Response, Status, Streaming};

/// Bundle chunk size: well below any message limit.
const CHUNK_BYTES: usize = 1 << 20;
/// The longest worker_id (and worker_version) a Hello may carry.
const MAX_ID_BYTES: usize = 128;
/// How long a new stream may take to say Hello.
const HELLO_TIMEOUT: Duration = Duration::from_secs(30);

/// State shared by every stream.
pub(crate) struct Shared {
    run: Mutex<Run>,
    /// Bumped whenever work may have become available (new generation, leases released).
    changed: watch::Sender<u64>,
    /// Set once to stop every stream.
    stopping: watch::Sender<bool>,
    bundle: Option<Bundle>,
    /// A failure that stopped the run (e.g. a checkpoint that could not be written).
    fatal: Mutex<Option<String>>,
    return_linger: Duration,
}

impl Shared {
    pub(crate) fn lock(&self) -> MutexGuard<'_, Run> {
        // A panic while holding the lock is a bug; the state is still the last consistent one.
        self.run.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn bump(&self) {
        self.changed.send_modify(|v| *v += 1);
    }

    fn fail(&self, error: anyhow::Error) {
        tracing::error!(error = %format!("{error:#}"), "run stopped by an error");
        *self.fatal.lock().unwrap_or_else(|e| e.into_inner()) = Some(format!("{error:#}"));
        self.lock().stop("error");
        self.bump();
    }
}

#[derive(Clone)]
struct EvolutionService {
    shared: Arc<Shared>,
}

fn message(kind: Out) -> Result<CoordinatorMessage, Status> {
    Ok(CoordinatorMessage { kind: Some(kind) })
}

impl EvolutionService {
    /// Checks a Hello; returns how many tasks the worker evaluates at once, and how many more
    /// it may hold queued.
    fn check_hello(&self, hello: &Hello) -> Result<(usize, usize), Status> {
        // The id goes into every log line about the worker: short and printable.
        let id = &hello.worker_id;
        if id.is_empty() || id.len() > MAX_ID_BYTES || id.chars().any(char::is_control) {
            let shown: String = id.chars().take(40).collect();
            return Err(Status::invalid_argument(format!(
                "worker_id must be 1 to {MAX_ID_BYTES} bytes without control characters; got \
                 {} bytes starting {shown:?}",
                id.len()
            )));
        }
        if hello.worker_version.len() > MAX_ID_BYTES {
            return Err(Status::invalid_argument(format!(
                "worker_version must be at most {MAX_ID_BYTES} bytes, got {}",
                hello.worker_version.len()
            )));
        }
        if let Some(why) = self.shared.lock().dropped(id) {
            return Err(Status::permission_denied(format!(
                "worker {id:?} was {why}"
            )));
        }
        if hello.protocol_version != proto::PROTOCOL_VERSION {
            return Err(Status::failed_precondition(format!(
                "worker {:?} speaks protocol {}, this coordinator speaks {}",
                hello.worker_id,
                hello.protocol_version,
                proto::PROTOCOL_VERSION
            )));
        }
        let ours = self
            .shared
            .bundle
            .as_ref()
            .map_or("", |b| b.sha256.as_str());
        if hello.bundle_sha256 != ours {
            return Err(Status::failed_precondition(format!(
                "worker {:?} holds model bundle {:?} but this run uses {:?}; fetch it with \
                 FetchBundle",
                hello.worker_id, hello.bundle_sha256, ours
            )));
        }
        if hello.concurrency == 0 || hello.concurrency > 4096 || hello.prefetch > 4096 {
            return Err(Status::invalid_argument(format!(
                "concurrency must be 1..=4096 and prefetch 0..=4096, got {} and {}",
                hello.concurrency, hello.prefetch
            )));
        }
        Ok((hello.concurrency as usize, hello.prefetch as usize))
    }
}

#[tonic::async_trait]
impl Evolution for EvolutionService {
    type WorkStream = ReceiverStream<Result<CoordinatorMessage, Status>>;
    type FetchBundleStream = ReceiverStream<Result<BundleChunk, Status>>;

    async fn work(
        &self,
        request: Request<Streaming<WorkerMessage>>,
    ) -> Result<Response<Self::WorkStream>, Status> {
        let peer = request.remote_addr();
        let mut inbound = request.into_inner();
        let first = tokio::time::timeout(HELLO_TIMEOUT, inbound.message())
            .await
            .map_err(|_| Status::deadline_exceeded("no Hello within 30 s"))??;
        let Some(WorkerMessage {
            kind: Some(In::Hello(hello)),
        }) = first
        else {
            return Err(Status::invalid_argument(
                "the first message of a Work stream must be Hello",
            ));
        };
        // Refusals go to the coordinator's log too (once per attempt, the id cut short): an
        // operator watching it should see a worker with the wrong bundle or version.
        let (concurrency, prefetch) = self.check_hello(&hello).inspect_err(|status| {
            let id: String = hello.worker_id.chars().take(64).collect();
            tracing::warn!(worker = %id, reason = %status.message(), "worker refused");
        })?;
        let (key, welcome) = {
            let mut run = self.shared.lock();
            let key = run
                .join(&hello.worker_id, concurrency, prefetch)
                .map_err(Status::resource_exhausted)?;
            if let Some(peer) = peer {
                run.note_address(&hello.worker_id, peer);
            }
            (key, run.welcome())
        };
        tracing::info!(worker = %hello.worker_id, version = %hello.worker_version, concurrency, "worker joined");
        let (tx, rx) = mpsc::channel(concurrency + 8);
        let _ = tx.send(message(Out::Welcome(welcome))).await;
        let shared = self.shared.clone();
        tokio::spawn(async move {
            serve_worker(&shared, key, inbound, tx).await;
            shared.lock().leave(key);
            shared.bump();
            tracing::info!(worker = %hello.worker_id, "worker stream closed");
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn status(&self, _: Request<StatusRequest>) -> Result<Response<StatusReply>, Status> {
        Ok(Response::new(self.shared.lock().status()))
    }

    async fn fetch_bundle(
        &self,
        _: Request<BundleRequest>,
    ) -> Result<Response<Self::FetchBundleStream>, Status> {
        let Some(bundle) = self.shared.bundle.clone() else {
            return Err(Status::not_found("this run has no model bundle"));
        };
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move {
            if let Err(e) = send_bundle(&bundle, &tx).await {
                let _ = tx.send(Err(Status::internal(format!("{e:#}")))).await;
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }
}

async fn send_bundle(
    bundle: &Bundle,
    tx: &mpsc::Sender<Result<BundleChunk, Status>>,
) -> Result<()> {
    for file in &bundle.files {
        let mut f = tokio::fs::File::open(&file.path)
            .await
            .with_context(|| format!("opening {}", file.path.display()))?;
        let mut offset = 0u64;
        loop {
            let mut data = vec![0u8; CHUNK_BYTES];
            let n = f.read(&mut data).await?;
            data.truncate(n);
            // Empty files still get one (empty) chunk, so the worker creates them.
            if n == 0 && offset > 0 {
                break;
            }
            let chunk = BundleChunk {
                sha256: bundle.sha256.clone(),
                total_bytes: bundle.total_bytes,
                file_name: file.name.clone(),
                offset,
                data,
                file_bytes: file.bytes,
            };
            offset += n as u64;
            if tx.send(Ok(chunk)).await.is_err() {
                return Ok(());
            }
            if n == 0 {
                break;
            }
        }
    }
    Ok(())
}

/// How long a finishing coordinator waits for its streams to deliver RunFinished.
const STREAMS_DRAIN: Duration = Duration::from_secs(2);

/// One worker's stream: keep it supplied with up to `concurrency` tasks, take its results.
/// The stream stays open until the run finishes (so no buffered result is ever dropped).
async fn serve_worker(
    shared: &Shared,
    key: WorkerKey,
    mut inbound: Streaming<WorkerMessage>,
    tx: mpsc::Sender<Result<CoordinatorMessage, Status>>,
) {
    let mut changed = shared.changed.subscribe();
    let mut stopping = shared.stopping.subscribe();
    loop {
        let (tasks, finished, nudge) = {
            let mut run = shared.lock();
            if let Some(why) = run.closed(key) {
                let _ = tx.try_send(Err(Status::permission_denied(why.to_string())));
                return;
            }
            let (tasks, nudge) = run.next_tasks(key);
            (tasks, run.finished().cloned(), nudge)
        };
        if nudge {
            // Every evaluation slot is taken: the others may now prefetch what is left.
            shared.bump();
        }
        for task in tasks {
            if tx.send(message(Out::Task(task))).await.is_err() {
                return;
            }
        }
        if let Some(t) = finished {
            let generations = shared.lock().generations();
            let sent = tx
                .send(message(Out::Finished(RunFinished {
                    generations,
                    reason: t.name().to_string(),
                })))
                .await;
            if sent.is_ok() {
                shared.lock().told_finished(key);
            }
            return;
        }
        tokio::select! {
            incoming = inbound.message() => match incoming {
                Ok(Some(WorkerMessage { kind: Some(In::Result(result)) })) => {
                    let (outcome, advanced) = {
                        let mut run = shared.lock();
                        let before = (run.generations(), run.changes());
                        let outcome = run.submit(key, &result);
                        // A new generation, the end, a stream to close or a candidate reopened.
                        let advanced = (run.generations(), run.changes()) != before
                            || run.finished().is_some();
                        (outcome, advanced)
                    };
                    match outcome {
                        Ok(Outcome::Rejected(reason)) => {
                            // Its candidate is free again, for the other workers.
                            shared.bump();
                            let rejection = Rejection { task_id: result.task_id, reason };
                            if tx.send(message(Out::Rejection(rejection))).await.is_err() {
                                return;
                            }
                        }
                        Ok(Outcome::Dropped(why)) => {
                            let _ = tx.send(Err(Status::permission_denied(why))).await;
                            shared.bump();
                            return;
                        }
                        Ok(_) => {}
                        Err(e) => shared.fail(e),
                    }
                    if advanced {
                        shared.bump();
                    }
                }
                Ok(Some(WorkerMessage { kind: Some(In::Failure(f)) })) => {
                    shared.lock().worker_failed(key, &f.reason);
                    return;
                }
                Ok(Some(_)) => {
                    let _ = tx.send(Err(Status::invalid_argument("only results may follow Hello"))).await;
                    return;
                }
                // The worker closed its side or the connection broke: its leases are released.
                Ok(None) | Err(_) => return,
            },
            _ = changed.changed() => {}
            _ = stopping.changed() => {
                // A finished run tells the worker so (at the loop's top) even now, so that a
                // stream that joined during the drain does not go on retrying.
                if shared.lock().finished().is_some() {
                    continue;
                }
                let _ = tx.send(Err(Status::unavailable("coordinator is shutting down"))).await;
                return;
            }
        }
    }
}

/// Expires leases at their deadlines so their candidates go to other workers.
async fn lease_timer(shared: Arc<Shared>) {
    let mut stopping = shared.stopping.subscribe();
    loop {
        let wake = shared
            .lock()
            .next_deadline()
            .unwrap_or_else(|| Instant::now() + Duration::from_secs(1))
            .min(Instant::now() + Duration::from_secs(1));
        tokio::select! {
            _ = tokio::time::sleep_until(wake.into()) => {}
            _ = stopping.changed() => return,
        }
        if shared.lock().expire_leases(Instant::now()) {
            shared.bump();
        }
    }
}

/// How a run ended.
#[derive(Clone, Debug)]
pub struct RunSummary {
    pub termination: Termination,
    pub generations: u64,
    pub evaluations: u64,
    /// The best candidate ever evaluated, as the workers received it, and its fitness.
    pub best: Option<(Vec<f64>, f64)>,
    /// The final mean, as a vector the workers would receive (the state's own mean is in the
    /// subspace's coordinates when the run searched one).
    pub mean: Vec<f64>,
    /// The final optimiser state (compare two runs bit for bit with `postcard::to_stdvec`).
    pub state: CmaEs,
}

/// A running coordinator service.
pub struct Coordinator {
    shared: Arc<Shared>,
    addr: SocketAddr,
    tls: bool,
    server: JoinHandle<Result<(), tonic::transport::Error>>,
    /// The page, its JSON and the metrics (`--http-listen`), when served.
    http: Option<(JoinHandle<()>, SocketAddr)>,
    health: tonic_health::server::HealthReporter,
}

impl Coordinator {
    /// Starts a fresh run and serves it.
    pub async fn start(run: RunConfig, config: ServiceConfig) -> Result<Coordinator> {
        let bundle = open_bundle(&config)?;
        let run = Run::new(run, config.clone(), bundle_sha256(&bundle))?;
        Coordinator::serve(run, config, bundle).await
    }

    /// Serves a batch: its tasks are evaluated once; [`Coordinator::wait_batch`] returns them.
    pub async fn start_batch(batch: BatchConfig, config: ServiceConfig) -> Result<Coordinator> {
        let bundle = open_bundle(&config)?;
        let run = Run::batch(batch, config.clone())?.with_bundle(bundle_sha256(&bundle));
        Coordinator::serve(run, config, bundle).await
    }

    /// Continues the run saved in `checkpoint`.
    pub async fn resume(checkpoint: &Path, config: ServiceConfig) -> Result<Coordinator> {
        let cp = Checkpoint::load(checkpoint)?;
        tracing::info!(
            path = %checkpoint.display(),
            generation = cp.es.generation(),
            "resuming from checkpoint"
        );
        let bundle = open_bundle(&config)?;
        let run = Run::resume(cp, config.clone(), bundle_sha256(&bundle))
            .with_context(|| format!("resuming from {}", checkpoint.display()))?;
        Coordinator::serve(run, config, bundle).await
    }

    async fn serve(run: Run, config: ServiceConfig, bundle: Option<Bundle>) -> Result<Coordinator> {
        config.create_output_folders()?;
        if let Some(b) = &bundle {
            tracing::info!(sha256 = %b.sha256, bytes = b.total_bytes, files = b.files.len(), "serving model bundle");
        }
        let listener = tokio::net::TcpListener::bind(config.listen)
            .await
            .with_context(|| format!("listening on {}", config.listen))?;
        let addr = listener.local_addr()?;
        let shared = Arc::new(Shared {
            run: Mutex::new(run),
            changed: watch::channel(0).0,
            stopping: watch::channel(false).0,
            bundle,
            fatal: Mutex::new(None),
            return_linger: config.return_linger,
        });

        let (health, health_service) = tonic_health::server::health_reporter();
        health
            .set_serving::<EvolutionServer<EvolutionService>>()
            .await;
        let service = EvolutionServer::new(EvolutionService {
            shared: shared.clone(),
        })
        .max_decoding_message_size(config.max_message_bytes)
        .max_encoding_message_size(config.max_message_bytes);
        let service =
            InterceptedService::new(service, super::auth::check_token(config.token.clone()));

        let mut builder = Server::builder()
            .tcp_nodelay(true)
            .http2_keepalive_interval(Some(Duration::from_secs(20)))
            .max_concurrent_streams(Some(config.max_workers.min(u32::MAX as usize) as u32 + 16));
        let tls = config.tls.is_some();
        if let Some(t) = &config.tls {
            let cert = std::fs::read(&t.cert_pem)
                .with_context(|| format!("reading TLS certificate {}", t.cert_pem.display()))?;
            let key = std::fs::read(&t.key_pem)
                .with_context(|| format!("reading TLS key {}", t.key_pem.display()))?;
            builder = builder
                .tls_config(ServerTlsConfig::new().identity(Identity::from_pem(cert, key)))
                .context("configuring TLS")?;
        }
        let mut stop = shared.stopping.subscribe();
        let server = tokio::spawn(
            builder
                .add_service(health_service)
                .add_service(service)
                .serve_with_incoming_shutdown(TcpListenerStream::new(listener), async move {
                    let _ = stop.wait_for(|s| *s).await;
                }),
        );
        tokio::spawn(lease_timer(shared.clone()));
        let http = match config.http_listen {
            Some(at) => Some(super::http::serve(shared.clone(), at, config.token.clone()).await?),
            None => None,
        };
        tracing::info!(%addr, tls, token = config.token.is_some(), "coordinator listening");
        Ok(Coordinator {
            shared,
            addr,
            tls,
            server,
            http,
            health,
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Where the operator's page, `/api/status` and `/metrics` are served, when they are.
    pub fn http_addr(&self) -> Option<SocketAddr> {
        self.http.as_ref().map(|m| m.1)
    }

    /// The address workers connect to, e.g. `http://127.0.0.1:50051`.
    pub fn url(&self) -> String {
        let scheme = if self.tls { "https" } else { "http" };
        format!("{scheme}://{}", self.addr)
    }

    pub fn status(&self) -> StatusReply {
        self.shared.lock().status()
    }

    /// What the operator's page shows now (the JSON of `/api/status`).
    pub fn dashboard(&self) -> super::run::Dashboard {
        self.shared.lock().dashboard()
    }

    /// A copy of the optimiser's current state (None for a batch).
    pub fn state(&self) -> Option<CmaEs> {
        self.shared.lock().es().cloned()
    }

    /// Waits until the run finishes (a termination criterion, or an error).
    pub async fn finished(&self) {
        let mut changed = self.shared.changed.subscribe();
        while self.shared.lock().finished().is_none() {
            if changed.changed().await.is_err() {
                return;
            }
        }
    }

    /// Waits for the run to finish, then stops serving.
    pub async fn wait(self) -> Result<RunSummary> {
        self.finished().await;
        summary(&*self.close(true).await?)
    }

    /// Waits for a batch to finish, then stops serving; every task's episodes, in task order.
    pub async fn wait_batch(self) -> Result<Vec<Vec<EpisodeStats>>> {
        self.finished().await;
        let shared = self.close(true).await?;
        let run = shared.lock();
        match run.batch_results() {
            Some(r) => Ok(r.to_vec()),
            None if run.es().is_some() => Err(anyhow!("wait_batch called on an evolution run")),
            None => Err(anyhow!(
                "the batch ended before every task had a result ({})",
                run.finished().map_or("stopped", |t| t.name())
            )),
        }
    }

    /// Stops now (as on SIGTERM): checkpoints the last completed generation, closes every
    /// stream and stops serving.
    pub async fn shutdown(self, reason: &str) -> Result<RunSummary> {
        {
            let mut run = self.shared.lock();
            if run.finished().is_none() {
                tracing::info!(%reason, "shutting down; writing checkpoint");
                run.write_checkpoint()?;
                run.stop(reason);
            }
        }
        self.shared.bump();
        summary(&*self.close(false).await?)
    }

    /// Stops serving once every stream has been told the run is over; the run's final state.
    /// A finished run (`told`) also waits, up to `ServiceConfig::return_linger` after they left,
    /// for the workers that took part and are away (reconnecting) to come back and hear it:
    /// gone, they would retry a coordinator that no longer exists.
    async fn close(self, told: bool) -> Result<Arc<Shared>> {
        self.health
            .set_not_serving::<EvolutionServer<EvolutionService>>()
            .await;
        // Let every stream deliver RunFinished (its worker then leaves) before the server goes
        // away; one that does not read its stream is not waited for long.
        let start = tokio::time::Instant::now();
        let mut changed = self.shared.changed.subscribe();
        loop {
            let (connected, away) = {
                let run = self.shared.lock();
                let linger = self.shared.return_linger;
                let away = if told { run.workers_away(linger) } else { 0 };
                (run.worker_count(), away)
            };
            if connected == 0 && away == 0 {
                break;
            }
            if away == 0 && start.elapsed() >= STREAMS_DRAIN {
                break;
            }
            // Woken by a stream that ends or a worker that comes back, or to look again.
            let _ = tokio::time::timeout(Duration::from_millis(250), changed.changed()).await;
        }
        self.shared.stopping.send_replace(true);
        let served = self.server.await;
        if let Some((m, _)) = self.http {
            m.abort();
        }
        if let Some(e) = self
            .shared
            .fatal
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take()
        {
            return Err(anyhow!(e));
        }
        served.context("server task")?.context("serving gRPC")?;
        Ok(self.shared)
    }
}

fn open_bundle(config: &ServiceConfig) -> Result<Option<Bundle>> {
    config.bundle.as_deref().map(Bundle::open).transpose()
}

fn bundle_sha256(bundle: &Option<Bundle>) -> &str {
    bundle.as_ref().map_or("", |b| b.sha256.as_str())
}

/// How an evolution ended.
fn summary(shared: &Shared) -> Result<RunSummary> {
    let run = shared.lock();
    let es = run
        .es()
        .cloned()
        .context("a batch has no evolution summary (use wait_batch)")?;
    let config = run
        .run_config()
        .context("a batch has no evolution summary (use wait_batch)")?;
    Ok(RunSummary {
        termination: run
            .finished()
            .cloned()
            .unwrap_or_else(|| Termination::External("stopped".into())),
        generations: es.generation(),
        evaluations: es.evaluations(),
        best: es.best().map(|(x, f)| (config.candidate(x), f)),
        mean: config.candidate(es.mean()),
        state: es,
    })
}
