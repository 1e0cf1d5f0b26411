//! Fault tests across real processes: a `coordinator serve` process and several
//! `coordinator worker` processes (built-in sphere objective) on 127.0.0.1, hit by the faults an
//! operator meets: `kill -9` of a worker mid-generation, `kill -9` of the coordinator and a
//! restart with `--resume`, a worker frozen with SIGSTOP past its lease and thawed with SIGCONT,
//! workers with a wrong token or a wrong bundle, and a bounded chaos run; and hostile clients
//! speaking the protocol from outside (`hostile_worker.rs`): NaN answerers, silent streams, a
//! 15 MB worker id, returns of 1e308, a forger of bests under verification, and a worker away
//! when the run finishes.
//!
//! Every faulty run must end in the same CMA-ES state as a fault-free run of the same
//! settings, bit for bit: the final checkpoint's `es` (postcard, exact f64 bits) is compared
//! byte for byte, and its FNV-1a digest is printed.
//!
//! The `coordinator` binary is found next to this test's executable (`target/release/deps/..`,
//! so any target dir works). It is built with `cargo build --release -p coordinator` when it is
//! missing or older than `coordinator/src` and `proto/` (`PROCESS_FAULTS_BUILD=1` forces the
//! build, `PROCESS_FAULTS_NO_BUILD=1` skips it). Build it beforehand in CI
//! (`cargo build --release --workspace`), since a nested build resolves other features. Every process a test starts is owned by a
//! guard that kills it on drop, also when the test fails. The tests run one at a time (a
//! global lock): their leases and timings assume they have the machine's cores to themselves.
//!
//! Run: `cargo test --release -p e2e --test process_faults -- --nocapture`

use coordinator::client::{self, ConnectOptions};
use coordinator::service::checkpoint::Checkpoint;
use proto::StatusReply;
use std::collections::HashMap;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

const TOKEN: &str = "process-faults-token";

/// One test at a time: the timings (leases of 2 s) assume an otherwise idle machine.
fn serial() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

struct Bins {
    coordinator: PathBuf,
}

/// The release binaries of this target dir, built when missing or stale (see the crate doc).
fn bins() -> &'static Bins {
    static BINS: OnceLock<Bins> = OnceLock::new();
    BINS.get_or_init(|| {
        let exe = std::env::current_exe().expect("current_exe");
        // target/<profile>/deps/process_faults-HASH -> target/<profile>
        let profile_dir = exe
            .parent()
            .and_then(Path::parent)
            .expect("test executable lives in target/<profile>/deps")
            .to_path_buf();
        let target_dir = profile_dir.parent().expect("target dir").to_path_buf();
        let coordinator = profile_dir.join("coordinator");
        let workspace = Path::new(env!("CARGO_MANIFEST_DIR"))
            .parent()
            .expect("workspace root");
        // Built when missing or older than its sources. (An unconditional nested `cargo build
        // -p coordinator` would resolve other features than the workspace build and recompile
        // much of the dependency tree.)
        let stale = std::fs::metadata(&coordinator)
            .and_then(|m| m.modified())
            .map_or(true, |built| {
                ["coordinator/src", "proto/src", "proto/proto"]
                    .iter()
                    .map(|d| newest_source(&workspace.join(d)))
                    .max()
                    .is_some_and(|newest| newest > built)
            });
        let wanted = std::env::var_os("PROCESS_FAULTS_BUILD").is_some();
        if (stale || wanted) && std::env::var_os("PROCESS_FAULTS_NO_BUILD").is_none() {
            let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
            let status = Command::new(cargo)
                .args(["build", "--release", "-p", "coordinator"])
                .env("CARGO_TARGET_DIR", &target_dir)
                .current_dir(workspace)
                .status()
                .expect("running cargo build for the coordinator binary");
            assert!(
                status.success(),
                "cargo build --release -p coordinator failed"
            );
        }
        assert!(
            coordinator.exists(),
            "{} is missing: run `cargo build --release -p coordinator` with this target dir",
            coordinator.display()
        );
        Bins { coordinator }
    })
}

/// The newest modification time of the files under `dir` (sources, manifests, protos).
fn newest_source(dir: &Path) -> std::time::SystemTime {
    let mut newest = std::time::SystemTime::UNIX_EPOCH;
    let Ok(entries) = std::fs::read_dir(dir) else {
        return newest;
    };
    for e in entries.flatten() {
        let path = e.path();
        let t = if path.is_dir() {
            if path.file_name().is_some_and(|n| n == "target") {
                continue;
            }
            newest_source(&path)
        } else {
            e.metadata()
                .and_then(|m| m.modified())
                .unwrap_or(std::time::SystemTime::UNIX_EPOCH)
        };
        newest = newest.max(t);
    }
    newest
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("binding a free port on 127.0.0.1")
        .port()
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

fn signal(pid: u32, sig: &str) {
    let ok = Command::new("kill")
        .args([format!("-{sig}"), pid.to_string()])
        .status()
        .is_ok_and(|s| s.success());
    assert!(ok, "kill -{sig} {pid} failed");
}

/// A started process, its log file, and what to call it in messages.
struct Proc {
    name: String,
    child: Child,
    log: PathBuf,
    exit: Option<ExitStatus>,
}

impl Proc {
    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn alive(&mut self) -> bool {
        if self.exit.is_none() {
            self.exit = self.child.try_wait().expect("try_wait");
        }
        self.exit.is_none()
    }

    fn kill9(&mut self) {
        if self.alive() {
            let _ = self.child.kill();
            self.exit = self.child.wait().ok();
        }
    }

    /// Waits for the exit, at most `limit`.
    fn wait_for(&mut self, limit: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + limit;
        while self.alive() {
            if Instant::now() > deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        self.exit
    }

    /// The process's output so far, without ANSI colour codes.
    fn log_text(&self) -> String {
        let raw = std::fs::read_to_string(&self.log).unwrap_or_default();
        let mut out = String::with_capacity(raw.len());
        let mut chars = raw.chars();
        while let Some(ch) = chars.next() {
            if ch == '\u{1b}' {
                for c in chars.by_ref() {
                    if c.is_ascii_alphabetic() {
                        break;
                    }
                }
            } else {
                out.push(ch);
            }
        }
        out
    }
}

/// Owns a test's folder and every process it starts; kills them all on drop (also on panic,
/// when it prints the tail of each log).
struct Cluster {
    dir: PathBuf,
    port: u16,
    metrics_port: u16,
    procs: Vec<Proc>,
    next_worker: usize,
    rt: tokio::runtime::Runtime,
}

/// The settings of one evolution; the fault-free reference depends on `generations` and
/// `population` only.
#[derive(Clone, Copy)]
struct RunSpec {
    generations: u64,
    population: usize,
    lease_seconds: f64,
    delay_seconds: f64,
    bundle: bool,
    episodes: usize,
}

impl RunSpec {
    /// 25 generations of 12 candidates, 50 ms each, 3 s leases: long enough to hit mid-run.
    const STANDARD: RunSpec = RunSpec {
        generations: 25,
        population: 12,
        lease_seconds: 3.0,
        delay_seconds: 0.05,
        bundle: false,
        episodes: 1,
    };
}

const DIMENSION: usize = 8;

impl Cluster {
    fn new(name: &str) -> Cluster {
        let dir =
            std::env::temp_dir().join(format!("process-faults-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("creating the test folder");
        Cluster {
            dir,
            port: free_port(),
            metrics_port: free_port(),
            procs: Vec::new(),
            next_worker: 0,
            // A thread of its own drives the Status connections' tasks, so they close as soon
            // as each call is done: an idle open connection would hold up the coordinator's
            // graceful shutdown at the end of the run.
            rt: tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .enable_all()
                .build()
                .expect("tokio runtime"),
        }
    }

    fn url(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    fn checkpoint(&self) -> PathBuf {
        self.dir.join("run.ckpt")
    }

    fn spawn(&mut self, name: &str, args: &[String], token: Option<&str>) -> usize {
        self.spawn_program(&bins().coordinator, name, args, token)
    }

    /// Starts `hostile-worker --mode MODE` (see tests/hostile_worker.rs) with the run's token.
    fn start_hostile(&mut self, mode: &str, streams: usize) -> usize {
        self.start_hostile_with(mode, &["--streams", &streams.to_string()])
    }

    fn start_hostile_with(&mut self, mode: &str, extra: &[&str]) -> usize {
        let mut args = vec![
            "--connect".to_string(),
            self.url(),
            "--mode".into(),
            mode.into(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        let program = PathBuf::from(env!("CARGO_BIN_EXE_hostile-worker"));
        self.spawn_program(&program, &format!("hostile-{mode}"), &args, Some(TOKEN))
    }

    fn spawn_program(
        &mut self,
        program: &Path,
        name: &str,
        args: &[String],
        token: Option<&str>,
    ) -> usize {
        let log = self.dir.join(format!("{name}.log"));
        let file = std::fs::File::create(&log).expect("creating a log file");
        let mut cmd = Command::new(program);
        cmd.args(args)
            .env("RUST_LOG", "info")
            .env_remove("COORDINATOR_TOKEN")
            .stdin(Stdio::null())
            .stdout(file.try_clone().expect("log file"))
            .stderr(file);
        if let Some(t) = token {
            cmd.env("COORDINATOR_TOKEN", t);
        }
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("starting {}: {e}", program.display()));
        self.procs.push(Proc {
            name: name.to_string(),
            child,
            log,
            exit: None,
        });
        self.procs.len() - 1
    }

    /// Starts `coordinator serve` (or resumes it) and waits until it answers Status.
    fn start_coordinator(&mut self, spec: RunSpec, resume: bool) -> usize {
        self.start_coordinator_with(spec, resume, &[])
    }

    fn start_coordinator_with(&mut self, spec: RunSpec, resume: bool, extra: &[&str]) -> usize {
        let mut args: Vec<String> = vec!["serve".into()];
        args.extend(extra.iter().map(|s| s.to_string()));
        if !resume {
            args.extend(
                [
                    "--objective",
                    "sphere",
                    "--x0",
                    "1.5",
                    "--sigma0",
                    "0.5",
                    "--seed",
                    "7",
                ]
                .map(String::from),
            );
            args.extend([
                "--dimension".into(),
                DIMENSION.to_string(),
                "--population".into(),
                spec.population.to_string(),
                "--max-generations".into(),
                spec.generations.to_string(),
                "--episodes".into(),
                spec.episodes.to_string(),
            ]);
        }
        args.extend([
            "--listen".into(),
            format!("127.0.0.1:{}", self.port),
            "--metrics-listen".into(),
            format!("127.0.0.1:{}", self.metrics_port),
            "--lease-seconds".into(),
            spec.lease_seconds.to_string(),
            "--checkpoint".into(),
            self.checkpoint().display().to_string(),
        ]);
        if spec.bundle {
            let bundle = self.dir.join("bundle");
            std::fs::create_dir_all(&bundle).unwrap();
            std::fs::write(
                bundle.join("weights.bin"),
                b"frozen model of the process tests",
            )
            .unwrap();
            args.extend(["--bundle".into(), bundle.display().to_string()]);
        }
        if resume {
            args.push("--resume".into());
        }
        let name = if resume {
            "coordinator-resumed"
        } else {
            "coordinator"
        };
        let i = self.spawn(name, &args, Some(TOKEN));
        let deadline = Instant::now() + Duration::from_secs(20);
        while self.status().is_none() {
            assert!(
                self.procs[i].alive(),
                "{name} exited early:\n{}",
                self.procs[i].log_text()
            );
            assert!(
                Instant::now() < deadline,
                "{name} did not answer within 20 s"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        i
    }

    /// Starts a `coordinator worker` process; `extra` adds flags, `token` its token.
    fn start_worker_with(&mut self, spec: RunSpec, token: Option<&str>, extra: &[&str]) -> usize {
        let name = format!("worker-{}", self.next_worker);
        self.next_worker += 1;
        let mut args: Vec<String> = vec![
            "worker".into(),
            "--connect".into(),
            self.url(),
            "--worker-id".into(),
            name.clone(),
            "--delay-seconds".into(),
            spec.delay_seconds.to_string(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        self.spawn(&name, &args, token)
    }

    fn start_worker(&mut self, spec: RunSpec) -> usize {
        if spec.bundle {
            let cache = self.dir.join(format!("cache-{}", self.next_worker));
            let cache = cache.display().to_string();
            self.start_worker_with(spec, Some(TOKEN), &["--fetch-bundle", &cache])
        } else {
            self.start_worker_with(spec, Some(TOKEN), &[])
        }
    }

    fn status(&self) -> Option<StatusReply> {
        let mut c = ConnectOptions::new(self.url());
        c.token = Some(TOKEN.into());
        self.rt.block_on(async {
            tokio::time::timeout(Duration::from_secs(2), client::status(&c))
                .await
                .ok()?
                .ok()
        })
    }

    /// The standard gRPC health check of the coordinator (no token needed).
    fn health(&self) -> Option<tonic_health::pb::health_check_response::ServingStatus> {
        use tonic_health::pb::health_check_response::ServingStatus;
        self.rt.block_on(async {
            let channel = tonic::transport::Endpoint::from_shared(self.url())
                .ok()?
                .connect()
                .await
                .ok()?;
            let mut client = tonic_health::pb::health_client::HealthClient::new(channel);
            let request = tonic_health::pb::HealthCheckRequest {
                service: "evolution.v1.Evolution".into(),
            };
            let reply = client.check(request).await.ok()?.into_inner();
            ServingStatus::try_from(reply.status).ok()
        })
    }

    /// One counter from the Prometheus endpoint (None when it cannot be read).
    fn metric(&self, name: &str) -> Option<f64> {
        let mut s = TcpStream::connect(("127.0.0.1", self.metrics_port)).ok()?;
        s.set_read_timeout(Some(Duration::from_secs(2))).ok()?;
        s.write_all(b"GET /metrics HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
            .ok()?;
        let mut text = String::new();
        s.read_to_string(&mut text).ok()?;
        text.lines()
            .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
    }

    /// Polls Status until `pred` holds; panics after `limit`.
    fn wait_status(
        &self,
        limit: Duration,
        what: &str,
        pred: impl Fn(&StatusReply) -> bool,
    ) -> StatusReply {
        let deadline = Instant::now() + limit;
        loop {
            if let Some(s) = self.status()
                && pred(&s)
            {
                return s;
            }
            assert!(Instant::now() < deadline, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// A cluster named `name` with its coordinator started on a fresh run of `spec`.
    fn with_coordinator(name: &str, spec: RunSpec) -> (Cluster, usize) {
        let mut c = Cluster::new(name);
        let coord = c.start_coordinator(spec, false);
        (c, coord)
    }

    /// The end of a run: the coordinator exits 0 within `limit`, then the workers.
    fn finish_run(
        &mut self,
        coord: usize,
        limit: Duration,
        workers: impl IntoIterator<Item = usize>,
    ) {
        self.expect_success(coord, limit);
        for w in workers {
            self.finish_worker(w);
        }
    }

    /// Waits for process `i` to exit, asserting it exits 0 within `limit`.
    fn expect_success(&mut self, i: usize, limit: Duration) {
        let name = self.procs[i].name.clone();
        match self.procs[i].wait_for(limit) {
            Some(s) if s.success() => {}
            Some(s) => panic!(
                "{name} exited with {s}:\n{}",
                tail(&self.procs[i].log_text())
            ),
            None => panic!("{name} still running after {limit:?}"),
        }
    }

    /// Waits up to 10 s for a worker to exit 0 once the run is over. A worker that is still
    /// running then has missed RunFinished (its stream broke as the coordinator closed it, and
    /// it went back to reconnecting): that is reported, counted and the worker killed, but it
    /// does not fail the test, which is about the run's outcome. See deploy/README.md.
    fn finish_worker(&mut self, i: usize) -> bool {
        let name = self.procs[i].name.clone();
        match self.procs[i].wait_for(Duration::from_secs(10)) {
            Some(s) if s.success() => true,
            Some(s) => panic!(
                "{name} exited with {s}:\n{}",
                tail(&self.procs[i].log_text())
            ),
            None => {
                println!("worker_missed_run_finished {name}");
                self.procs[i].kill9();
                false
            }
        }
    }

    /// The final CMA-ES state in the checkpoint, as postcard bytes.
    fn final_state(&self) -> (Vec<u8>, u64) {
        let cp = Checkpoint::load(&self.checkpoint()).expect("reading the final checkpoint");
        let bytes = postcard::to_stdvec(&cp.es).expect("serialising the state");
        (bytes, cp.es.generation())
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let failing = std::thread::panicking();
        for p in &mut self.procs {
            p.kill9();
            if failing {
                eprintln!(
                    "--- {} ({}) ---\n{}",
                    p.name,
                    p.log.display(),
                    tail(&p.log_text())
                );
            }
        }
        if !failing {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

fn tail(text: &str) -> String {
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(25)..].join("\n")
}

/// The final state of a fault-free run of these settings (two workers), computed once.
fn reference(of: RunSpec) -> Vec<u8> {
    let key = (of.generations, of.population);
    type States = HashMap<(u64, usize), Vec<u8>>;
    static CACHE: Mutex<Option<States>> = Mutex::new(None);
    if let Some(s) = CACHE
        .lock()
        .unwrap()
        .get_or_insert_with(HashMap::new)
        .get(&key)
    {
        return s.clone();
    }
    let generations = of.generations;
    let spec = RunSpec {
        generations,
        population: of.population,
        lease_seconds: 10.0,
        delay_seconds: 0.0,
        bundle: false,
        episodes: 1,
    };
    let (mut c, coord) =
        Cluster::with_coordinator(&format!("reference-{generations}-{}", of.population), spec);
    let workers = [c.start_worker(spec), c.start_worker(spec)];
    c.finish_run(coord, Duration::from_secs(60), workers);
    let (state, generation) = c.final_state();
    assert_eq!(generation, generations, "the reference run stopped early");
    println!(
        "reference: {generations} generations of {}, state digest {:016x}",
        of.population,
        fnv1a(&state)
    );
    CACHE
        .lock()
        .unwrap()
        .get_or_insert_with(HashMap::new)
        .insert(key, state.clone());
    state
}

/// Asserts that the run in `c` ended in the reference state; prints both digests.
fn assert_identical(c: &Cluster, spec: RunSpec, label: &str) -> bool {
    let want = reference(spec);
    let (got, generation) = c.final_state();
    let same = got == want;
    println!(
        "{label}: generation {generation}, state digest {:016x}, reference {:016x}, identical {same}",
        fnv1a(&got),
        fnv1a(&want)
    );
    same
}

#[test]
fn kill9_worker_mid_generation() {
    let _serial = serial();
    let spec = RunSpec::STANDARD;
    reference(spec);
    let (mut c, coord) = Cluster::with_coordinator("kill-worker", spec);
    let victim = c.start_worker(spec);
    let others = [c.start_worker(spec), c.start_worker(spec)];
    c.wait_status(
        Duration::from_secs(30),
        "generation 5 with tasks in flight",
        |s| s.generation >= 5 && s.tasks_in_flight > 0 && s.workers_connected == 3,
    );
    c.procs[victim].kill9();
    c.finish_run(coord, Duration::from_secs(60), others);
    let log = c.procs[coord].log_text();
    println!(
        "kill9_worker: coordinator logged the victim's release: {}",
        log.contains("worker left; its tasks will be re-issued")
    );
    assert!(
        log.contains("worker stream closed"),
        "the coordinator never saw the killed worker leave"
    );
    assert!(assert_identical(&c, spec, "kill9_worker"));
}

#[test]
fn kill9_coordinator_then_resume() {
    let _serial = serial();
    let spec = RunSpec::STANDARD;
    reference(spec);
    let (mut c, first) = Cluster::with_coordinator("kill-coordinator", spec);
    let workers = [
        c.start_worker(spec),
        c.start_worker(spec),
        c.start_worker(spec),
    ];
    // The checkpoint is written in the background, so what a resume finds is what the
    // coordinator says is on disk, not the generation it has reached.
    let before = c.wait_status(Duration::from_secs(30), "generation 8 on disk", |s| {
        s.checkpointed_generation >= 8
    });
    c.procs[first].kill9();
    std::thread::sleep(Duration::from_millis(500));
    for w in workers {
        assert!(c.procs[w].alive(), "a worker died with the coordinator");
    }
    let resumed = c.start_coordinator(spec, true);
    let after = c.status().expect("status of the resumed coordinator");
    println!(
        "kill9_coordinator: killed with generation {} on disk, resumed at generation {}",
        before.checkpointed_generation, after.generation
    );
    assert!(
        after.generation >= before.checkpointed_generation && after.generation < spec.generations
    );
    assert!(after.checkpointed_generation >= before.checkpointed_generation);
    // The same worker processes reconnect by themselves and finish the run.
    c.wait_status(Duration::from_secs(30), "the workers to reconnect", |s| {
        s.workers_connected == 3 || s.finished
    });
    c.expect_success(resumed, Duration::from_secs(60));
    let log = c.procs[resumed].log_text();
    for w in workers {
        let name = c.procs[w].name.clone();
        assert!(
            log.contains(&format!("worker={name} ")),
            "{name} did not reconnect to the resumed coordinator"
        );
        c.finish_worker(w);
    }
    assert!(assert_identical(&c, spec, "kill9_coordinator"));
}

#[test]
fn sigstop_worker_past_its_lease() {
    let _serial = serial();
    // A generation (32 candidates, 0.25 s each, two live workers) hands out fresh candidates
    // for about 3.2 s, longer than the 2 s lease: the frozen worker's tasks come back through
    // lease expiry, not only through the duplicated tail of the generation.
    let spec = RunSpec {
        generations: 6,
        population: 32,
        lease_seconds: 2.0,
        delay_seconds: 0.25,
        bundle: false,
        episodes: 1,
    };
    reference(spec);
    let (mut c, coord) = Cluster::with_coordinator("sigstop", spec);
    let frozen = c.start_worker(spec);
    let others = [c.start_worker(spec), c.start_worker(spec)];
    c.wait_status(Duration::from_secs(30), "generation 2", |s| {
        s.generation >= 2 && s.workers_connected == 3
    });
    // Freeze it 0.6 s into a generation: it has finished the last generation's work and holds
    // fresh tasks of this one, whose leases end while candidates are still being handed out.
    let g = c.status().expect("status").generation;
    c.wait_status(Duration::from_secs(30), "the next generation", |s| {
        s.generation > g
    });
    std::thread::sleep(Duration::from_millis(600));
    let pid = c.procs[frozen].pid();
    signal(pid, "STOP");
    let stopped = c.status().expect("status");
    // Three leases.
    std::thread::sleep(Duration::from_secs_f64(3.0 * spec.lease_seconds));
    let during = c.status().expect("status");
    let expired = c.metric("coordinator_leases_expired_total");
    signal(pid, "CONT");
    println!(
        "sigstop: generations {} -> {} while stopped, tasks re-issued {} -> {}, leases expired {expired:?}",
        stopped.generation, during.generation, stopped.tasks_reissued, during.tasks_reissued
    );
    assert!(
        during.generation > stopped.generation,
        "the run waited for the stopped worker"
    );
    assert!(during.tasks_reissued > stopped.tasks_reissued);
    assert!(
        expired.is_some_and(|n| n >= 1.0),
        "no lease expired while the worker was stopped: {expired:?}"
    );
    // Its late results arrive now: they are dropped, not counted.
    std::thread::sleep(Duration::from_secs(1));
    if let Some(after) = c.status() {
        println!(
            "sigstop: results dropped as duplicates {} -> {} within 1 s of SIGCONT, rejected {}",
            during.results_duplicate, after.results_duplicate, after.results_rejected
        );
        assert!(after.results_duplicate > during.results_duplicate || after.finished);
    }
    c.finish_run(
        coord,
        Duration::from_secs(60),
        [frozen, others[0], others[1]],
    );
    assert!(assert_identical(&c, spec, "sigstop"));
}

#[test]
fn wrong_token_and_wrong_bundle_are_refused() {
    let _serial = serial();
    let spec = RunSpec {
        bundle: true,
        ..RunSpec::STANDARD
    };
    reference(spec);
    let (mut c, coord) = Cluster::with_coordinator("refused", spec);
    let good = [c.start_worker(spec), c.start_worker(spec)];
    let cache = c.dir.join("cache-bad-token").display().to_string();
    let bad_token = c.start_worker_with(spec, Some("not-the-token"), &["--fetch-bundle", &cache]);
    let no_token = c.start_worker_with(spec, None, &[]);
    // Announces no bundle (the run has one): refused with FAILED_PRECONDITION.
    let wrong_bundle = c.start_worker_with(spec, Some(TOKEN), &[]);
    for (i, what) in [
        (bad_token, "wrong token"),
        (no_token, "no token"),
        (wrong_bundle, "wrong bundle"),
    ] {
        let exit = c.procs[i].wait_for(Duration::from_secs(20));
        let log = c.procs[i].log_text();
        assert!(
            exit.is_some_and(|s| !s.success()),
            "the worker with a {what} was not refused: {exit:?}\n{}",
            tail(&log)
        );
        let line = log.lines().last().unwrap_or("").to_string();
        println!("refused ({what}): {line}");
    }
    let bundle_log = c.procs[wrong_bundle].log_text();
    assert!(bundle_log.contains("bundle"), "{bundle_log}");
    // The coordinator's log names the refused worker and why, too.
    let coord_log = c.procs[coord].log_text();
    assert!(
        coord_log.contains("worker refused") && coord_log.contains("holds model bundle"),
        "{}",
        tail(&coord_log)
    );
    c.finish_run(coord, Duration::from_secs(60), good);
    assert!(assert_identical(&c, spec, "refused"));
}

#[test]
fn chaos_kill_and_replace_workers() {
    let _serial = serial();
    let spec = RunSpec {
        generations: 40,
        population: 12,
        lease_seconds: 2.0,
        delay_seconds: 0.1,
        bundle: false,
        episodes: 1,
    };
    reference(spec);
    let (mut c, coord) = Cluster::with_coordinator("chaos", spec);
    let mut live: Vec<usize> = (0..3).map(|_| c.start_worker(spec)).collect();
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    let mut faults = 0u32;
    let deadline = Instant::now() + Duration::from_secs(90);
    c.wait_status(Duration::from_secs(30), "generation 2", |s| {
        s.generation >= 2
    });
    // Hostile clients join too: one answering NaN (dropped after 5 rejections, then refused
    // under its id) and five streams that take tasks and never answer.
    c.start_hostile("nan", 1);
    c.start_hostile("silent", 5);
    faults += 2;
    // Every 1.5 s: kill -9 a random worker and start a new one, for at most 8 rounds.
    while faults < 10 && c.procs[coord].alive() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(1500));
        match c.status() {
            Some(s) if !s.finished && s.generation + 3 < spec.generations => {}
            _ => break,
        }
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        let victim = live.remove((rng % live.len() as u64) as usize);
        c.procs[victim].kill9();
        faults += 1;
        live.push(c.start_worker(spec));
    }
    c.finish_run(coord, Duration::from_secs(90), live);
    let identical = assert_identical(&c, spec, "chaos");
    println!("faults_survived {faults}");
    println!("final_state_identical {identical}");
    assert!(faults >= 5, "only {faults} faults were injected");
    assert!(identical);
}

#[test]
fn hostile_workers_are_dropped_and_the_run_ends_identical() {
    let _serial = serial();
    let spec = RunSpec::STANDARD;
    reference(spec);
    let (mut c, coord) = Cluster::with_coordinator("hostile", spec);
    // The hostile ones come first, so that they hold the first generation's tasks: 20 streams
    // that take tasks and never answer, a worker that answers NaN at once (and comes back
    // under the same id once dropped), and a Hello with a 15 MB worker id.
    let silent = c.start_hostile("silent", 20);
    let nan = c.start_hostile("nan", 1);
    let long_id = c.start_hostile("long-id", 1);
    c.wait_status(Duration::from_secs(20), "the hostile streams", |s| {
        s.workers_connected >= 20
    });
    let honest = [c.start_worker(spec), c.start_worker(spec)];
    c.finish_run(coord, Duration::from_secs(90), honest);
    for (i, says) in [
        (nan, "dropped from run"),
        (nan, "again: refused: PermissionDenied"),
        (long_id, "worker_id must be 1 to 128 bytes"),
    ] {
        let exit = c.procs[i].wait_for(Duration::from_secs(10));
        let log = c.procs[i].log_text();
        assert!(exit.is_some(), "{} still running", c.procs[i].name);
        assert!(log.contains(says), "{}: {log}", c.procs[i].name);
    }
    c.procs[silent].kill9();
    let log = c.procs[coord].log_text();
    let rejected = log.matches("result rejected").count();
    println!(
        "hostile: {rejected} rejections logged, dropped logged {}, overdue logged {}",
        log.contains("worker dropped"),
        log.matches("no new work until it answers").count()
    );
    // Five rejections, then the worker is out: not 80,000 lines.
    assert_eq!(rejected, 5, "{}", tail(&log));
    assert!(
        log.len() < 1 << 20,
        "the coordinator logged {} bytes",
        log.len()
    );
    let identical = assert_identical(&c, spec, "hostile");
    println!("hostile_faults_survived 3");
    println!("hostile_final_state_identical {identical}");
    assert!(identical);
}

#[test]
fn returns_whose_sum_overflows_do_not_end_the_run() {
    let _serial = serial();
    let spec = RunSpec {
        generations: 10,
        episodes: 2,
        ..RunSpec::STANDARD
    };
    let (mut c, coord) = Cluster::with_coordinator("huge-returns", spec);
    // Its first task comes back as two returns of 1e308, the others as the sphere's value:
    // the first used to end the run with "fitness is not finite (inf)", exit 0.
    let huge = c.start_hostile("huge", 1);
    let honest = c.start_worker(spec);
    c.finish_run(coord, Duration::from_secs(60), [honest]);
    let (_, generation) = c.final_state();
    assert_eq!(generation, spec.generations);
    let log = c.procs[huge].log_text();
    assert!(c.procs[huge].wait_for(Duration::from_secs(10)).is_some());
    assert!(log.contains("finished: max_generations"), "{log}");
    println!("huge_returns: {}", log.lines().next().unwrap_or(""));
}

#[test]
fn a_worker_away_when_the_run_finishes_still_hears_it() {
    let _serial = serial();
    let spec = RunSpec::STANDARD;
    reference(spec);
    let (mut c, coord) = Cluster::with_coordinator("away", spec);
    // It drops its connection two generations before the end and comes back 4 s later, after
    // the others have finished the run: the coordinator waits for it (it took part) rather
    // than leave it retrying a coordinator that is gone (worker_missed_run_finished).
    let leave_at = (spec.generations - 2).to_string();
    let away = c.start_hostile_with("away", &["--leave-at", &leave_at, "--away-seconds", "4"]);
    let honest = c.start_worker(spec);
    // While it waits for the away worker, the finished coordinator says NOT_SERVING.
    c.wait_status(Duration::from_secs(60), "the end of the run", |s| {
        s.finished
    });
    let health = c.health();
    println!("away: health while waiting for the away worker: {health:?}");
    assert_eq!(
        health,
        Some(tonic_health::pb::health_check_response::ServingStatus::NotServing)
    );
    c.finish_run(coord, Duration::from_secs(90), [honest]);
    let exit = c.procs[away].wait_for(Duration::from_secs(10));
    let log = c.procs[away].log_text();
    assert!(exit.is_some_and(|s| s.success()), "{log}");
    assert!(
        log.contains("leaving at generation") && log.contains("finished: max_generations"),
        "{log}"
    );
    assert!(assert_identical(&c, spec, "away"));
}

#[test]
fn a_worker_that_cannot_serve_the_run_says_why_to_the_coordinator() {
    let _serial = serial();
    let mut c = Cluster::new("cannot-serve");
    let args: Vec<String> = [
        "serve",
        "--objective",
        "spheer",
        "--dimension",
        "4",
        "--max-generations",
        "3",
        "--listen",
        &format!("127.0.0.1:{}", c.port),
    ]
    .map(String::from)
    .to_vec();
    let coord = c.spawn("coordinator", &args, Some(TOKEN));
    c.wait_status(Duration::from_secs(20), "the coordinator", |_| true);
    let spec = RunSpec::STANDARD;
    let worker = c.start_worker(spec);
    let exit = c.procs[worker].wait_for(Duration::from_secs(20));
    assert!(exit.is_some_and(|s| !s.success()));
    // The coordinator's own log says which worker stopped and why, and that nobody is left.
    let deadline = Instant::now() + Duration::from_secs(10);
    let log = loop {
        let log = c.procs[coord].log_text();
        if log.contains("no connected worker can serve this run") || Instant::now() > deadline {
            break log;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(
        log.contains("worker stopped: it cannot serve this run"),
        "{log}"
    );
    assert!(log.contains("unknown objective"), "{log}");
    assert!(
        log.contains("no connected worker can serve this run"),
        "{log}"
    );
    println!(
        "cannot_serve: {}",
        log.lines()
            .rev()
            .find(|l| l.contains("no connected"))
            .unwrap_or("")
    );
}

/// The tasks a finished coordinator issued and the results it had verified, from its log.
fn issued_and_verified(log: &str) -> (u64, u64) {
    let field = |name: &str| {
        log.lines()
            .find(|l| l.contains("run finished"))
            .and_then(|l| l.split(&format!("{name}=")).nth(1))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    };
    (field("tasks_issued"), field("results_verified"))
}

/// The verification the two verified runs below use.
const VERIFY: [&str; 4] = ["--verify-fraction", "0.25", "--verify-seed", "3"];

#[test]
fn verification_drops_a_worker_that_forges_a_best_and_the_run_ends_identical() {
    let _serial = serial();
    let spec = RunSpec::STANDARD;
    reference(spec);
    let evaluations = spec.generations * spec.population as u64;
    // The cost, without a liar: a quarter of the candidates and each new best, again; beside
    // the same run unverified.
    let mut c = Cluster::new("verify-baseline");
    let coord = c.start_coordinator(spec, false);
    let honest = [c.start_worker(spec), c.start_worker(spec)];
    let started = Instant::now();
    c.finish_run(coord, Duration::from_secs(90), honest);
    let baseline = started.elapsed().as_secs_f64();
    drop(c);
    let mut c = Cluster::new("verify-cost");
    let coord = c.start_coordinator_with(spec, false, &VERIFY);
    let honest = [c.start_worker(spec), c.start_worker(spec)];
    let started = Instant::now();
    c.finish_run(coord, Duration::from_secs(90), honest);
    let seconds = started.elapsed().as_secs_f64();
    let (issued, verified) = issued_and_verified(&c.procs[coord].log_text());
    println!(
        "verify_cost: {issued} tasks for {evaluations} evaluations ({:.0}% more), {verified} \
         results verified, {seconds:.1} s against {baseline:.1} s unverified",
        100.0 * (issued as f64 / evaluations as f64 - 1.0)
    );
    assert!(verified > 0 && issued > evaluations);
    assert!(assert_identical(&c, spec, "verify-cost"));
    drop(c);

    // A token holder that answers every task with 0, a forged best: its first answer is the
    // generation's best, so a second worker evaluates it, a third decides, and it is out
    // before CMA-ES hears any of it.
    let mut c = Cluster::new("verify-liar");
    let coord = c.start_coordinator_with(spec, false, &VERIFY);
    let liar = c.start_hostile_with("liar", &[]);
    c.wait_status(Duration::from_secs(20), "the liar", |s| {
        s.workers_connected >= 1
    });
    let honest = [c.start_worker(spec), c.start_worker(spec)];
    c.finish_run(coord, Duration::from_secs(90), honest);
    let exit = c.procs[liar].wait_for(Duration::from_secs(10));
    let log = c.procs[liar].log_text();
    assert!(exit.is_some(), "the liar is still connected");
    assert!(
        log.contains("PermissionDenied") && log.contains("differs from"),
        "{log}"
    );
    println!("verify_liar: {}", log.lines().last().unwrap_or(""));
    assert!(assert_identical(&c, spec, "verify-liar"));
}
