//! Shared helpers for the end-to-end tests in this folder (coordinator and workers in one process,
//! real sockets on 127.0.0.1): runs, workers, scratch folders, and the reference run that the
//! service must reproduce bit for bit.

use coordinator::client::{
    BuiltinEvaluator, ConnectOptions, WorkerOptions, WorkerReport, run_worker,
};
use coordinator::{CmaEs, Coordinator, Objective, Options, RunConfig, ServiceConfig};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use tokio::task::JoinHandle;

/// A run of a built-in objective that stops after `generations`.
pub fn run_config(objective: Objective, n: usize, generations: u64, episodes: usize) -> RunConfig {
    let mut cma = Options {
        seed: 11,
        ..Options::default()
    };
    cma.stop.max_generations = Some(generations);
    RunConfig {
        run_id: format!("test-{objective}"),
        objective: objective.name().into(),
        episodes_per_candidate: episodes,
        episode_seed: 5,
        x0: vec![1.5; n],
        sigma0: 0.8,
        cma,
        subspace: None,
    }
}

/// Service settings for tests: a free port on 127.0.0.1, short leases.
pub fn service_config() -> ServiceConfig {
    ServiceConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        lease: Duration::from_secs(5),
        // The tests' workers that leave early do not come back.
        return_linger: Duration::from_secs(1),
        ..ServiceConfig::default()
    }
}

/// What the service must end in: the same run driven by ask/tell in one thread, with the
/// fitness computed exactly as the coordinator does (mean of the episodes' returns).
pub fn reference_state(run: &RunConfig) -> CmaEs {
    let objective: Objective = run.objective.parse().unwrap();
    let mut es = CmaEs::new(run.x0.clone(), run.sigma0, run.cma.clone()).unwrap();
    let k = run.episodes_per_candidate;
    es.optimize(|x| {
        let f = objective.evaluate(x);
        (0..k).map(|_| f).sum::<f64>() / k as f64
    })
    .unwrap();
    es
}

/// The exact bytes of an optimiser state, for bit-identical comparisons.
pub fn state_bytes(es: &CmaEs) -> Vec<u8> {
    postcard::to_stdvec(es).unwrap()
}

pub fn worker_options(c: &Coordinator, id: &str, concurrency: u32) -> WorkerOptions {
    let mut w = WorkerOptions::new(ConnectOptions::new(c.url()), id);
    w.concurrency = concurrency;
    w.backoff_initial = Duration::from_millis(50);
    w.max_attempts = Some(5);
    w
}

/// Starts `count` built-in workers against `c`.
pub fn spawn_workers(
    c: &Coordinator,
    count: usize,
    concurrency: u32,
) -> Vec<JoinHandle<anyhow::Result<WorkerReport>>> {
    spawn_slow_workers(c, count, concurrency, Duration::ZERO)
}

/// Built-in workers that take `delay` per evaluation (so a run lasts long enough to act on).
pub fn spawn_slow_workers(
    c: &Coordinator,
    count: usize,
    concurrency: u32,
    delay: Duration,
) -> Vec<JoinHandle<anyhow::Result<WorkerReport>>> {
    (0..count)
        .map(|i| {
            let options = worker_options(c, &format!("worker-{i}"), concurrency);
            tokio::spawn(run_worker(options, Arc::new(BuiltinEvaluator { delay })))
        })
        .collect()
}

/// A fresh, empty scratch folder under the system temp dir.
pub fn scratch_dir(name: &str) -> PathBuf {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let dir = std::env::temp_dir().join(format!(
        "e2e-{name}-{}-{}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Waits for the workers. A worker that only got to connect after the run had ended (the run
/// can be over in milliseconds) gives up connecting; every other one must end cleanly.
pub async fn join_all(workers: Vec<JoinHandle<anyhow::Result<WorkerReport>>>) {
    let mut finished = 0;
    for w in workers {
        match w.await.unwrap() {
            Ok(report) => {
                assert!(!report.finish_reason.is_empty());
                finished += 1;
            }
            Err(e) => assert!(format!("{e:#}").contains("gave up"), "{e:#}"),
        }
    }
    assert!(finished > 0, "no worker saw the run finish");
}

/// An HTTP response as it came over the socket.
pub struct HttpReply {
    pub status: u16,
    /// The status line, the headers and the body, as sent.
    pub raw: String,
    pub body: String,
}

impl HttpReply {
    /// The first header of that name (case-insensitive).
    pub fn header(&self, name: &str) -> Option<&str> {
        let head = self.raw.split("\r\n\r\n").next().unwrap_or("");
        head.lines().skip(1).find_map(|line| {
            let (k, v) = line.split_once(':')?;
            k.trim().eq_ignore_ascii_case(name).then_some(v.trim())
        })
    }
}

/// One HTTP/1.1 request on a fresh connection (closed after the response).
pub async fn http(
    addr: std::net::SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> HttpReply {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let mut request = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
    for (k, v) in headers {
        request.push_str(&format!("{k}: {v}\r\n"));
    }
    request.push_str(&format!("Content-Length: {}\r\n\r\n{body}", body.len()));
    s.write_all(request.as_bytes()).await.unwrap();
    let mut raw = String::new();
    s.read_to_string(&mut raw).await.unwrap();
    let status = raw
        .split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("not an HTTP response: {raw}"));
    let body = raw
        .split_once("\r\n\r\n")
        .map_or("", |(_, b)| b)
        .to_string();
    HttpReply { status, raw, body }
}
