//! End-to-end tests of the coordinator service over real sockets on 127.0.0.1: solving over gRPC,
//! determinism whatever the workers do, resume, refusals and malformed results.

use coordinator::client::{self, BuiltinEvaluator, ConnectOptions, run_worker};
use coordinator::service::bundle;
use coordinator::{Coordinator, Objective, Termination};
use e2e::*;
use proto::coordinator_message::Kind as FromCoordinator;
use proto::worker_message::Kind as ToCoordinator;
use proto::{CoordinatorMessage, EpisodeStats, Hello, Task, TaskResult, WorkerMessage};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Streaming;

/// A hand-driven worker stream, for behaving badly on purpose.
struct RawWorker {
    tx: mpsc::Sender<WorkerMessage>,
    rx: Streaming<CoordinatorMessage>,
}

impl RawWorker {
    async fn connect(c: &Coordinator, concurrency: u32) -> RawWorker {
        let mut client = client::connect(&ConnectOptions::new(c.url()))
            .await
            .unwrap();
        let (tx, out) = mpsc::channel(64);
        let hello = Hello {
            protocol_version: proto::PROTOCOL_VERSION,
            worker_id: "raw".into(),
            worker_version: "test".into(),
            concurrency,
            bundle_sha256: String::new(),
            prefetch: 0,
        };
        tx.send(WorkerMessage {
            kind: Some(ToCoordinator::Hello(hello)),
        })
        .await
        .unwrap();
        let mut rx = client
            .work(ReceiverStream::new(out))
            .await
            .unwrap()
            .into_inner();
        let first = rx.message().await.unwrap().unwrap();
        assert!(matches!(first.kind, Some(FromCoordinator::Welcome(_))));
        RawWorker { tx, rx }
    }

    async fn next(&mut self) -> FromCoordinator {
        tokio::time::timeout(Duration::from_secs(20), self.rx.message())
            .await
            .expect("coordinator went silent")
            .unwrap()
            .unwrap()
            .kind
            .unwrap()
    }

    async fn task(&mut self) -> Task {
        match self.next().await {
            FromCoordinator::Task(t) => t,
            other => panic!("expected a task, got {other:?}"),
        }
    }

    async fn send(&self, result: TaskResult) {
        self.tx
            .send(WorkerMessage {
                kind: Some(ToCoordinator::Result(result)),
            })
            .await
            .unwrap();
    }
}

/// A correct result for `task` of the sphere objective.
fn sphere_result(task: &Task) -> TaskResult {
    client::constant_result(task, Objective::Sphere.evaluate(&task.parameters))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_workers_solve_rosenbrock_n10() {
    let mut run = run_config(Objective::Rosenbrock, 10, 5_000, 1);
    run.x0 = vec![0.0; 10];
    run.sigma0 = 0.5;
    run.cma.stop.target_fitness = Some(1e-8);
    run.cma.stop.max_evaluations = Some(40_000);
    let c = Coordinator::start(run, service_config()).await.unwrap();
    let workers = spawn_workers(&c, 2, 4);
    let summary = c.wait().await.unwrap();
    join_all(workers).await;
    assert_eq!(
        summary.termination,
        Termination::TargetFitness,
        "{summary:?}"
    );
    assert!(summary.best.unwrap().1 < 1e-8);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_or_four_workers_end_in_the_state_of_a_plain_ask_tell_loop() {
    let run = run_config(Objective::Ellipsoid, 8, 30, 3);
    let expected = state_bytes(&reference_state(&run));
    for (count, concurrency) in [(1, 1), (4, 3)] {
        let c = Coordinator::start(run.clone(), service_config())
            .await
            .unwrap();
        let workers = spawn_workers(&c, count, concurrency);
        let summary = c.wait().await.unwrap();
        join_all(workers).await;
        assert_eq!(summary.generations, 30);
        assert!(
            state_bytes(&summary.state) == expected,
            "{count} workers ended elsewhere"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn workers_cut_or_hung_mid_generation_change_nothing() {
    let run = run_config(Objective::Sphere, 6, 20, 2);
    let expected = state_bytes(&reference_state(&run));
    let mut service = service_config();
    service.lease = Duration::from_millis(300);
    let c = Coordinator::start(run, service).await.unwrap();
    // One worker takes three tasks and vanishes; another takes two and never answers.
    let mut cut = RawWorker::connect(&c, 3).await;
    for _ in 0..3 {
        cut.task().await;
    }
    drop(cut);
    let mut hung = RawWorker::connect(&c, 2).await;
    hung.task().await;
    hung.task().await;
    let workers = spawn_workers(&c, 2, 2);
    let summary = c.wait().await.unwrap();
    join_all(workers).await;
    drop(hung);
    assert!(state_bytes(&summary.state) == expected);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stopped_and_resumed_coordinator_ends_identical() {
    let dir = scratch_dir("resume");
    let run = run_config(Objective::Rosenbrock, 6, 150, 1);
    let expected = state_bytes(&reference_state(&run));
    let mut service = service_config();
    service.checkpoint = Some(dir.join("run.ckpt"));
    service.history = Some(dir.join("history.jsonl"));
    let c = Coordinator::start(run, service.clone()).await.unwrap();
    let workers = spawn_slow_workers(&c, 2, 2, Duration::from_millis(1));
    while c.status().generation < 12 {
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    let stopped = c.shutdown("test stop").await.unwrap();
    assert!(
        stopped.generations < 150,
        "stopped too late to test a resume"
    );
    for w in workers {
        let _ = w.await.unwrap(); // They give up reconnecting or are told to stop: either is fine.
    }
    let c = Coordinator::resume(&dir.join("run.ckpt"), service)
        .await
        .unwrap();
    let resumed = c.status();
    assert_eq!(resumed.generation, stopped.generations);
    assert_eq!(
        resumed.checkpointed_generation, resumed.generation,
        "the shutdown's checkpoint holds every generation completed"
    );
    let workers = spawn_workers(&c, 3, 1);
    let summary = c.wait().await.unwrap();
    join_all(workers).await;
    assert_eq!(summary.termination, Termination::MaxGenerations);
    assert!(state_bytes(&summary.state) == expected);
    let history = coordinator::service::history::read(&dir.join("history.jsonl")).unwrap();
    let generations: Vec<u64> = history.iter().map(|r| r.generation).collect();
    assert_eq!(
        generations,
        (1..=150).collect::<Vec<_>>(),
        "history has each generation once"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_token_or_bundle_is_refused_and_the_bundle_can_be_fetched() {
    let dir = scratch_dir("auth");
    std::fs::create_dir_all(dir.join("bundle")).unwrap();
    std::fs::write(dir.join("bundle/vae.bin"), vec![7u8; 3 << 20]).unwrap();
    std::fs::write(dir.join("bundle/memory.bin"), b"lstm weights").unwrap();
    let mut service = service_config();
    service.token = Some("s3cret".into());
    service.bundle = Some(dir.join("bundle"));
    let c = Coordinator::start(run_config(Objective::Sphere, 4, 5, 1), service)
        .await
        .unwrap();
    let evaluator = Arc::new(BuiltinEvaluator::default());

    let mut w = worker_options(&c, "no-token", 1);
    let err = run_worker(w.clone(), evaluator.clone()).await.unwrap_err();
    assert!(format!("{err:#}").contains("requires a token"), "{err:#}");
    w.connect.token = Some("guess".into());
    let err = run_worker(w.clone(), evaluator.clone()).await.unwrap_err();
    assert!(format!("{err:#}").contains("wrong token"), "{err:#}");
    let err = client::status(&w.connect).await.unwrap_err();
    assert!(format!("{err:#}").contains("wrong token"), "{err:#}");

    w.connect.token = Some("s3cret".into());
    w.bundle_sha256 = "0".repeat(64);
    let err = run_worker(w.clone(), evaluator.clone()).await.unwrap_err();
    assert!(format!("{err:#}").contains("model bundle"), "{err:#}");

    // A worker without the files fetches them; the hash matches the coordinator's own rule.
    let fetched = client::fetch_bundle(&w.connect, &dir.join("fetched"))
        .await
        .unwrap()
        .expect("the coordinator serves a bundle");
    assert_eq!(
        fetched.sha256,
        bundle::hash_path(&dir.join("bundle")).unwrap()
    );
    assert_eq!(fetched.dir, dir.join("fetched").join(&fetched.sha256));
    assert_eq!(
        std::fs::read(fetched.dir.join("vae.bin")).unwrap().len(),
        3 << 20
    );
    assert_eq!(bundle::hash_path(&fetched.dir).unwrap(), fetched.sha256);
    // Workers that share a cache, all at once (the README's recipe raced: one died with "No
    // such file or directory", or left a part file that changed the bundle's hash): each gets
    // the bundle, and the cache holds it once, with nothing else beside it.
    let cache = dir.join("shared-cache");
    let together: Vec<_> = (0..4)
        .map(|_| {
            let (connect, cache) = (w.connect.clone(), cache.clone());
            tokio::spawn(async move { client::fetch_bundle(&connect, &cache).await })
        })
        .collect();
    for f in together {
        assert_eq!(
            f.await.unwrap().unwrap(),
            Some(fetched_in(&cache, &fetched.sha256))
        );
    }
    let names: Vec<_> = std::fs::read_dir(&cache)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(names, vec![fetched.sha256.clone()]);
    assert_eq!(
        bundle::hash_path(&cache.join(&fetched.sha256)).unwrap(),
        fetched.sha256
    );
    w.bundle_sha256 = fetched.sha256;
    let report = run_worker(w.clone(), evaluator).await.unwrap();
    assert_eq!(report.finish_reason, "max_generations");
    assert!(client::status(&w.connect).await.unwrap().finished);

    // Health checks need no token (probes carry none).
    let channel = tonic::transport::Endpoint::from_shared(c.url())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let reply = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap();
    assert_eq!(
        reply.into_inner().status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    c.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_results_are_rejected_and_the_run_completes() {
    let run = run_config(Objective::Sphere, 5, 15, 2);
    let expected = state_bytes(&reference_state(&run));
    let c = Coordinator::start(run, service_config()).await.unwrap();
    let mut bad = RawWorker::connect(&c, 6).await;
    let mut tasks = Vec::new();
    for _ in 0..6 {
        tasks.push(bad.task().await);
    }
    let mut wrong_length = sphere_result(&tasks[0]);
    wrong_length.episodes.pop();
    let mut nan = sphere_result(&tasks[1]);
    nan.episodes[1].episode_return = f64::NAN;
    let mut unknown = sphere_result(&tasks[2]);
    unknown.task_id = 999_999;
    let mut stale = sphere_result(&tasks[3]);
    stale.generation = 0;
    stale.task_id = 999_998;
    let mut wrong_candidate = sphere_result(&tasks[4]);
    wrong_candidate.candidate += 1;
    let mut bad_seed = sphere_result(&tasks[5]);
    bad_seed.episodes[0].seed ^= 1;
    let cases = [
        (wrong_length, "episodes, expected"),
        (nan, "not finite"),
        (unknown, "unknown task"),
        (stale, "unknown task"),
        (wrong_candidate, "result says"),
        (bad_seed, "has seed"),
    ];
    // Five rejections in a row drop a worker: after the fourth, a good result (the first
    // task's, sent again whole) starts the count again.
    let good = sphere_result(&tasks[0]);
    for (i, (result, why)) in cases.into_iter().enumerate() {
        if i == 4 {
            bad.send(good.clone()).await;
        }
        bad.send(result).await;
        // A rejection frees the worker's slot, so a new task may come first.
        loop {
            match bad.next().await {
                FromCoordinator::Rejection(r) => {
                    assert!(r.reason.contains(why), "{} vs {why}", r.reason);
                    break;
                }
                FromCoordinator::Task(_) => {}
                other => panic!("expected a rejection ({why}), got {other:?}"),
            }
        }
    }
    assert_eq!(c.status().results_rejected, 6);
    drop(bad);
    let workers = spawn_workers(&c, 2, 2);
    let summary = c.wait().await.unwrap();
    join_all(workers).await;
    assert!(state_bytes(&summary.state) == expected);
}

fn fetched_in(cache: &std::path::Path, sha256: &str) -> client::FetchedBundle {
    client::FetchedBundle {
        sha256: sha256.to_string(),
        dir: cache.join(sha256),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_result_from_an_older_generation_is_rejected_as_stale() {
    let run = run_config(Objective::Sphere, 3, 4, 1);
    let c = Coordinator::start(run, service_config()).await.unwrap();
    let mut raw = RawWorker::connect(&c, 1).await;
    let lambda = c.status().population;
    let mut first = None;
    for _ in 0..lambda {
        let t = raw.task().await;
        first.get_or_insert_with(|| t.clone());
        raw.send(sphere_result(&t)).await;
    }
    let next = raw.task().await;
    assert_eq!(next.generation, 1);
    raw.send(sphere_result(&first.unwrap())).await;
    match raw.next().await {
        FromCoordinator::Rejection(r) => {
            assert!(r.reason.contains("stale generation"), "{}", r.reason)
        }
        other => panic!("expected a rejection, got {other:?}"),
    }
    c.shutdown("test over").await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_worker_does_not_stall_the_generation() {
    // Leases far longer than the test: only duplicating the generation's tail to idle workers
    // can finish it while one worker sits on its tasks.
    let run = run_config(Objective::Sphere, 6, 10, 1);
    let expected = state_bytes(&reference_state(&run));
    let mut service = service_config();
    service.lease = Duration::from_secs(3600);
    let c = Coordinator::start(run, service).await.unwrap();
    let mut stalled = RawWorker::connect(&c, 2).await;
    stalled.task().await;
    stalled.task().await;
    let workers = spawn_workers(&c, 2, 1);
    c.finished().await;
    assert!(
        c.status().tasks_reissued >= 2,
        "the stalled tasks went to other workers"
    );
    let summary = c.wait().await.unwrap();
    join_all(workers).await;
    drop(stalled);
    assert!(state_bytes(&summary.state) == expected);
}

/// An evaluator that fails, or panics, on every task.
struct Broken {
    panic: bool,
}

impl client::Evaluator for Broken {
    fn evaluate(&self, _: &proto::Welcome, _: &Task) -> anyhow::Result<Vec<EpisodeStats>> {
        if self.panic {
            panic!("deliberate test panic");
        }
        anyhow::bail!("model file is corrupt")
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failing_evaluator_stops_its_worker_with_the_reason_and_others_finish() {
    let run = run_config(Objective::Sphere, 4, 5, 1);
    let expected = state_bytes(&reference_state(&run));
    let c = Coordinator::start(run, service_config()).await.unwrap();
    for (panic, reason) in [
        (false, "model file is corrupt"),
        (true, "evaluator panicked"),
    ] {
        let w = worker_options(&c, "broken", 1);
        let err = run_worker(w, Arc::new(Broken { panic })).await.unwrap_err();
        let text = format!("{err:#}");
        assert!(
            text.contains(reason) && text.contains("generation 0"),
            "{text}"
        );
    }
    let workers = spawn_workers(&c, 1, 1);
    let summary = c.wait().await.unwrap();
    join_all(workers).await;
    assert!(state_bytes(&summary.state) == expected);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ipop_restarts_change_the_population_mid_run_and_stay_deterministic() {
    let mut run = run_config(Objective::Rastrigin, 4, 400, 1);
    run.x0 = vec![3.0; 4];
    run.sigma0 = 1.0;
    run.cma.restarts = 2;
    run.cma.stop.tol_fun = 1e-3;
    let reference = reference_state(&run);
    assert!(reference.restarts() >= 1, "the test needs a restart");
    let c = Coordinator::start(run, service_config()).await.unwrap();
    let workers = spawn_workers(&c, 3, 2);
    let summary = c.wait().await.unwrap();
    join_all(workers).await;
    assert_eq!(summary.state.population_size(), reference.population_size());
    assert!(state_bytes(&summary.state) == state_bytes(&reference));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_in_a_subspace_sends_full_vectors_and_ends_as_the_run_in_its_coordinates() {
    // Coordinates 0, 2 and 4 of 6: the sphere of B theta sums the squares of theta in the same
    // order (and zeros), so the service must end bit for bit where a 3-dimensional run of the
    // sphere ends.
    let small = run_config(Objective::Sphere, 3, 25, 2);
    let expected = state_bytes(&reference_state(&small));
    let unit = |i: usize| (0..6).map(|j| f64::from(i == j)).collect::<Vec<f64>>();
    let subspace = coordinator::subspace::Subspace::new(vec![unit(0), unit(2), unit(4)]).unwrap();
    let run = coordinator::RunConfig {
        subspace: Some(subspace.clone()),
        ..small
    };
    let c = Coordinator::start(run, service_config()).await.unwrap();
    assert_eq!(
        c.status().dimension,
        6,
        "workers are told the full dimension"
    );
    let mut raw = RawWorker::connect(&c, 4).await;
    for _ in 0..4 {
        let task = raw.task().await;
        assert_eq!(task.parameters.len(), 6);
        for j in [1, 3, 5] {
            assert_eq!(
                task.parameters[j], 0.0,
                "coordinate {j} is outside the subspace"
            );
        }
        raw.send(sphere_result(&task)).await;
    }
    let workers = spawn_workers(&c, 2, 2);
    let summary = c.wait().await.unwrap();
    join_all(workers).await;
    drop(raw);
    assert!(state_bytes(&summary.state) == expected);
    assert_eq!(summary.mean, subspace.expand(summary.state.mean()));
    let (best, fitness) = summary.best.unwrap();
    assert_eq!(best.len(), 6);
    assert_eq!(Objective::Sphere.evaluate(&best), fitness);
}

#[test]
fn a_run_whose_start_does_not_fit_its_subspace_is_refused() {
    let unit = |i: usize| (0..4).map(|j| f64::from(i == j)).collect::<Vec<f64>>();
    let run = coordinator::RunConfig {
        subspace: Some(coordinator::subspace::Subspace::new(vec![unit(0), unit(1)]).unwrap()),
        ..run_config(Objective::Sphere, 4, 5, 1)
    };
    let e = run.validate().unwrap_err().to_string();
    assert!(
        e.contains("x0 has 4 numbers but the subspace searched has 2"),
        "{e}"
    );
}
