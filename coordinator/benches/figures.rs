//! The coordinator's headline figures, one `name value` line each (`cargo bench -p coordinator`).
//! FIGURES=cmaes,quality,service,overhead chooses groups (default: all).
//!
//! - cmaes: one ask + tell at n = 1155, lambda = 64 (compare `shared/bench/pycma_overhead.sh`),
//!   and the cost of a checkpoint at that size.
//! - quality: evaluations to f < 1e-8, median of 10 seeds, against pycma 4.6's medians.
//! - service: tasks per second through gRPC with 1, 2, 8, 64 in-process workers (sphere,
//!   n = 1155, lambda = 64): the coordinator's own ceiling, since evaluations cost nothing.
//! - overhead: a generation of 10 ms evaluations through the service (one worker) against the
//!   same ask/evaluate/tell loop in one thread.

use coordinator::client::{BuiltinEvaluator, ConnectOptions, WorkerOptions, run_worker};
use coordinator::service::checkpoint::{Checkpoint, write_atomic};
use coordinator::{CmaEs, Coordinator, Objective, Options, RunConfig, ServiceConfig, Termination};
use std::sync::Arc;
use std::time::{Duration, Instant};

fn wanted(group: &str) -> bool {
    std::env::var("FIGURES").map_or(true, |v| v.split(',').any(|g| g == group))
}

fn options_n1155() -> Options {
    Options {
        population: Some(64),
        ..Options::default()
    }
}

fn cmaes_generation() {
    let n = 1155;
    let generations = 300;
    let mut es = CmaEs::new(vec![0.0; n], 0.1, options_n1155()).unwrap();
    let mut times = Vec::with_capacity(generations);
    for _ in 0..generations {
        let t = Instant::now();
        let xs = es.ask().unwrap();
        let fit: Vec<f64> = xs.iter().map(|x| Objective::Sphere.evaluate(x)).collect();
        es.tell(&fit).unwrap();
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let mean = times.iter().sum::<f64>() / times.len() as f64;
    let mut sorted = times.clone();
    sorted.sort_by(f64::total_cmp);
    println!("cmaes_ms_per_generation_n1155_l64 {mean:.2}");
    println!(
        "cmaes_ms_per_generation_n1155_l64_median {:.2}",
        sorted[generations / 2]
    );
    println!(
        "cmaes_ms_slowest_generation_n1155_l64 {:.2}",
        sorted[generations - 1]
    );
    println!(
        "cmaes_eigen_gap_generations_n1155_l64 {}",
        es.params().eigen_gap
    );

    // What a generation waits for in the service: from the last fitness in to the next
    // candidates out (tell + ask), when evaluations take 10 ms and so leave the background
    // work (sampling ahead, C's update, decompositions) that long to run.
    let mut es = CmaEs::new(vec![0.0; n], 0.1, options_n1155()).unwrap();
    let mut xs = es.ask().unwrap();
    let mut critical = Vec::with_capacity(generations);
    for _ in 0..generations {
        let fit: Vec<f64> = xs.iter().map(|x| Objective::Sphere.evaluate(x)).collect();
        std::thread::sleep(std::time::Duration::from_millis(10));
        let t = Instant::now();
        es.tell(&fit).unwrap();
        xs = es.ask().unwrap();
        critical.push(t.elapsed().as_secs_f64() * 1e3);
    }
    println!(
        "cmaes_critical_path_ms_n1155_l64_10ms {:.2}",
        critical.iter().sum::<f64>() / critical.len() as f64
    );

    let run = RunConfig {
        run_id: "bench".into(),
        objective: "sphere".into(),
        episodes_per_candidate: 1,
        episode_seed: 1,
        x0: vec![0.0; n],
        sigma0: 0.1,
        cma: options_n1155(),
        subspace: None,
    };
    let path = std::env::temp_dir().join(format!("coordinator-bench-{}.ckpt", std::process::id()));
    let t = Instant::now();
    let reps = 5;
    let mut bytes = 0;
    for _ in 0..reps {
        let data = Checkpoint::new(run.clone(), es.clone(), Vec::new(), "")
            .to_bytes()
            .unwrap();
        bytes = data.len();
        write_atomic(&path, &data).unwrap();
    }
    println!(
        "checkpoint_ms_n1155 {:.1}",
        t.elapsed().as_secs_f64() * 1e3 / reps as f64
    );
    println!(
        "checkpoint_mib_n1155 {:.1}",
        bytes as f64 / (1 << 20) as f64
    );
    let _ = std::fs::remove_file(path);
}

fn quality() {
    let reference = [
        (Objective::Sphere, 10, 1445.0),
        (Objective::Ellipsoid, 10, 4275.0),
        (Objective::Rosenbrock, 10, 5190.0),
        (Objective::Sphere, 40, 5302.0),
        (Objective::Ellipsoid, 40, 48555.0),
        (Objective::Rosenbrock, 40, 62430.0),
    ];
    for (objective, n, pycma) in reference {
        let x0 = if objective == Objective::Rosenbrock {
            0.0
        } else {
            3.0
        };
        let mut runs: Vec<f64> = (1..=10)
            .map(|seed| {
                let mut options = Options {
                    seed,
                    ..Options::default()
                };
                options.stop.target_fitness = Some(1e-8);
                options.stop.max_evaluations = Some(1_000_000);
                let mut es = CmaEs::new(vec![x0; n], 2.0, options).unwrap();
                let end = es.optimize(|x| objective.evaluate(x)).unwrap();
                if end == Termination::TargetFitness {
                    es.evaluations() as f64
                } else {
                    f64::INFINITY
                }
            })
            .collect();
        runs.sort_by(f64::total_cmp);
        // Median of 10: mean of the 5th and 6th, as numpy's median.
        let median = (runs[4] + runs[5]) / 2.0;
        println!("cmaes_evals_{objective}_n{n} {median}");
        println!(
            "cmaes_evals_ratio_to_pycma_{objective}_n{n} {:.3}",
            median / pycma
        );
    }
}

fn run_config(generations: u64) -> RunConfig {
    let mut cma = options_n1155();
    cma.stop.max_generations = Some(generations);
    RunConfig {
        run_id: "bench".into(),
        objective: "sphere".into(),
        episodes_per_candidate: 1,
        episode_seed: 1,
        x0: vec![0.0; 1155],
        sigma0: 0.1,
        cma,
        subspace: None,
    }
}

/// How long a run through the service took.
struct Served {
    /// From the moment every worker is connected to the end.
    seconds: f64,
    /// From the end of generation 0 until the last generation is told (the streams' closing
    /// not counted): generation 0 pays one-off costs (each connection's first messages, the
    /// workers' evaluation threads starting) that a long run does not see again.
    steady_seconds: f64,
}

/// Runs `generations` through the service with `workers` in-process workers.
async fn through_service(
    generations: u64,
    workers: usize,
    concurrency: u32,
    delay: Duration,
) -> Served {
    let service = ServiceConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        max_message_bytes: 64 << 20,
        ..ServiceConfig::default()
    };
    let c = Coordinator::start(run_config(generations), service)
        .await
        .unwrap();
    let mut handles = Vec::new();
    for i in 0..workers {
        let mut w = WorkerOptions::new(ConnectOptions::new(c.url()), format!("bench-{i}"));
        w.concurrency = concurrency;
        handles.push(tokio::spawn(run_worker(
            w,
            Arc::new(BuiltinEvaluator { delay }),
        )));
    }
    // Timed from the first connection, so connection set-up is not counted.
    while c.status().workers_connected < workers as u32 {
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    let t = Instant::now();
    while c.status().generation < 1 {
        tokio::time::sleep(Duration::from_micros(200)).await;
    }
    let warm = Instant::now();
    c.finished().await;
    let steady_seconds = warm.elapsed().as_secs_f64();
    let summary = c.wait().await.unwrap();
    let served = Served {
        seconds: t.elapsed().as_secs_f64(),
        steady_seconds,
    };
    assert_eq!(summary.generations, generations);
    for h in handles {
        h.await.unwrap().unwrap();
    }
    served
}

/// CPU seconds (user + system) this process has used so far, from /proc (Linux only).
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name (which may hold spaces) start after the last ')'.
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0) // USER_HZ is 100 on Linux
}

fn service(rt: &tokio::runtime::Runtime) {
    let generations = 40;
    // CPU per task of the service (both ends of the transport, scheduling, validation), without
    // ask/tell: process CPU over an 8-worker run minus the same generations of plain ask/tell.
    if let Some(cpu0) = process_cpu_seconds() {
        rt.block_on(through_service(generations, 8, 1, Duration::ZERO));
        let service_cpu = process_cpu_seconds().unwrap_or(cpu0) - cpu0;
        let t = process_cpu_seconds().unwrap_or(0.0);
        let mut es = CmaEs::new(vec![0.0; 1155], 0.1, run_config(generations).cma).unwrap();
        es.optimize(|x| Objective::Sphere.evaluate(x)).unwrap();
        let plain_cpu = process_cpu_seconds().unwrap_or(t) - t;
        let per_task = (service_cpu - plain_cpu) / (generations as f64 * 64.0) * 1e6;
        println!("coordinator_cpu_us_per_task_w8 {per_task:.0}");
    }
    for workers in [1usize, 2, 8, 64] {
        let seconds = rt
            .block_on(through_service(generations, workers, 1, Duration::ZERO))
            .seconds;
        let tasks = generations as f64 * 64.0;
        println!("coordinator_tasks_per_s_w{workers} {:.0}", tasks / seconds);
    }
    // The same with a deep pipeline per worker (8 tasks in flight each).
    let seconds = rt
        .block_on(through_service(generations, 8, 8, Duration::ZERO))
        .seconds;
    println!(
        "coordinator_tasks_per_s_w8_c8 {:.0}",
        generations as f64 * 64.0 / seconds
    );
}

fn overhead(rt: &tokio::runtime::Runtime) {
    let generations = 4;
    let delay = Duration::from_millis(10);
    let direct = || {
        let mut es = CmaEs::new(vec![0.0; 1155], 0.1, run_config(generations).cma).unwrap();
        let t = Instant::now();
        while es.stopped().is_none() {
            let xs = es.ask().unwrap();
            let fit: Vec<f64> = xs
                .iter()
                .map(|x| {
                    std::thread::sleep(delay);
                    Objective::Sphere.evaluate(x)
                })
                .collect();
            es.tell(&fit).unwrap();
        }
        t.elapsed().as_secs_f64()
    };
    // Alternate the two a few times and keep each one's best, so that a burst of load on the
    // machine does not land on one side only.
    let (mut best_direct, mut best_served) = (f64::MAX, f64::MAX);
    for _ in 0..3 {
        best_direct = best_direct.min(direct());
        let served = rt.block_on(through_service(generations, 1, 1, delay));
        best_served = best_served.min(served.seconds);
    }
    println!(
        "coordinator_overhead_pct_10ms {:.2}",
        (best_served - best_direct) / best_direct * 100.0
    );
    // 64 evaluation slots: how much of the time they spend evaluating, from generation 1 on.
    // As 64 single-slot workers (64 streams), and as 8 workers of 8 slots (8 machines of 8
    // cores). All of them share this machine's cores with the coordinator, so the gap to 100%
    // is the generation barrier (tell, ask, 64 tasks out) plus the simulated workers' own gRPC
    // work. 100 ms tasks (a fraction of one driving episode) show how much of the gap is fixed.
    for (ms, generations) in [(10u64, 41u64), (100, 11)] {
        let delay = Duration::from_millis(ms);
        let mut cases = vec![("w64", 64, 1)];
        if ms == 10 {
            cases.push(("w8c8", 8, 8));
        }
        for (name, workers, slots) in cases {
            let served = rt.block_on(through_service(generations, workers, slots, delay));
            let busy =
                (generations - 1) as f64 * delay.as_secs_f64() / served.steady_seconds * 100.0;
            println!("coordinator_worker_busy_pct_{name}_{ms}ms {busy:.1}");
        }
    }
}

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    if wanted("cmaes") {
        cmaes_generation();
    }
    if wanted("service") {
        service(&rt);
    }
    if wanted("overhead") {
        overhead(&rt);
    }
    if wanted("quality") {
        quality();
    }
}
